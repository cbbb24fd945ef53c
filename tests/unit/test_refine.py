"""Refinement (mpccsas/refine.py): the zoom maths, the config, the announce on the wire, and the
two-round flow over the fake link in every mask mode, with the failures it must survive."""

from __future__ import annotations

import dataclasses
import struct

import msgpack
import numpy as np
import pytest

from mpccsas import codec, optimum
from mpccsas.basestation import RoundParams
from mpccsas.errors import CodecError, ConfigError, LocalProtocolError
from mpccsas.events import Advice
from mpccsas.fakelink import RoundOutcome
from mpccsas.graph import Digraph
from mpccsas.grid import SpeedGrid
from mpccsas.messages import Announce, MaskMode, Message, Refinement, Result, Seat
from mpccsas.policy import Policy
from mpccsas.refine import Refine, two_round_oracle, zoom
from mpccsas.vehicle import VehicleMachine
from nodes.net.zone_config import parse
from tests.unit.test_codec_auth import announce
from tests.unit.test_rounds import build, random_fleet, random_graph

GRID = SpeedGrid(5.0, 140.0, 10)  # step 15 km/h


# ---------------------------------------------------------------- zoom maths


def test_zoom_is_centred_on_the_answer_with_span_steps_each_side() -> None:
    z = zoom(GRID, 4, 0.5, 10)  # centre 65 km/h, half-width 7.5 km/h
    assert (z.lo_kmh, z.hi_kmh, z.m) == (57.5, 72.5, 10)
    assert z.step_kmh == pytest.approx(15.0 / 9)
    wide = zoom(GRID, 4, 2.0, 7)
    assert (wide.lo_kmh, wide.hi_kmh, wide.m) == (35.0, 95.0, 7)


@pytest.mark.parametrize("index,lo,hi", [(0, 5.0, 35.0), (9, 110.0, 140.0), (1, 5.0, 35.0)])
def test_zoom_past_an_end_is_shifted_inside_and_keeps_its_width(index: int, lo: float, hi: float) -> None:
    z = zoom(GRID, index, 1.0, 10)
    assert (z.lo_kmh, z.hi_kmh) == (lo, hi)
    assert GRID.lo_kmh <= z.lo_kmh < z.hi_kmh <= GRID.hi_kmh


def test_zoom_wider_than_the_grid_is_the_grid() -> None:
    z = zoom(GRID, 3, 9.0, 12)
    assert (z.lo_kmh, z.hi_kmh, z.m) == (5.0, 140.0, 12)


def test_span_one_brackets_a_convex_optimum() -> None:
    # Any convex sum has its continuous optimum within one step of its grid arg-min.
    rng = np.random.default_rng(7)
    for _ in range(50):
        centre, left, right = rng.uniform(5, 140), rng.uniform(0.01, 2), rng.uniform(0.01, 2)

        def f(s: np.ndarray, c: float = centre, k1: float = left, k2: float = right) -> np.ndarray:
            d = s - c  # convex, and as lopsided as two different curvatures make it
            return np.where(d < 0, k1 * d**2, k2 * d**2)

        index = int(np.argmin(f(GRID.speeds())))
        z = zoom(GRID, index, 1.0, 10)
        assert z.lo_kmh - 1e-9 <= centre <= z.hi_kmh + 1e-9


def test_zoom_refuses_bad_arguments() -> None:
    with pytest.raises(IndexError):
        zoom(GRID, 10, 1.0, 10)
    with pytest.raises(ConfigError, match="span"):
        zoom(GRID, 2, 0.0, 10)


@pytest.mark.parametrize(
    "m,span,match",
    [(1, 1.0, "refine.m"), (True, 1.0, "refine.m"), ("10", 1.0, "refine.m"), (10, 0.0, "span"),
     (10, -1.0, "span"), (10, float("inf"), "span"), (10, "0.5", "span"), (10, True, "span"), (10, 1e4, "span")],
)  # fmt: skip
def test_refine_terms_are_validated(m: object, span: object, match: str) -> None:
    with pytest.raises(ConfigError, match=match):
        Refine(m, span)  # type: ignore[arg-type]


ZONE = {"round": {"m": 10, "mask": "group"}}


def test_zone_config_reads_refine() -> None:
    zone = parse({"round": {**ZONE["round"], "refine": {"m": 10, "span": 1}}})
    assert zone.round.refine == Refine(10, 1.0)
    assert zone.vehicle_policy().refine == Refine(10, 1.0)
    assert parse(ZONE).round.refine is None


@pytest.mark.parametrize(
    "value,match",
    [(10, "must be a table"), ({"m": 10}, "needs both"), ({"m": 10, "span": 1, "x": 1}, "unknown keys"),
     ({"m": 0, "span": 1}, "refine.m"), ({"m": 10, "span": "wide"}, "span")],
)  # fmt: skip
def test_zone_config_refuses_bad_refine(value: object, match: str) -> None:
    with pytest.raises(ConfigError, match=match):
        parse({"round": {**ZONE["round"], "refine": value}})


def test_two_round_oracle_zooms_around_the_grid_optimum() -> None:
    models = [m for _, m in random_fleet(np.random.default_rng(3), 5)]
    first, second = two_round_oracle(models, GRID, Refine(10, 1.0))
    index, speed = optimum.grid_optimum(models, GRID)
    assert first == speed
    assert second == optimum.grid_optimum(models, zoom(GRID, index, 1.0, 10))[1]


# ---------------------------------------------------------------- the announce on the wire

REFINES = Refinement(2, bytes(range(32)), (3, 7), 0.5)


def test_a_refinement_announce_round_trips_and_others_keep_their_bytes() -> None:
    a = announce(refines=REFINES)
    assert codec.decode_message(codec.encode_message(a, "base"))[1] == a
    assert b"rf" not in codec.encode_body(announce())


@pytest.mark.parametrize(
    "rf",
    [[2, bytes(32)], [2, bytes(31), [3], 0.5], [2, bytes(32), [3], 1], [2, bytes(32), [7, 3], 0.5],
     [2, bytes(32), [], 0.5], [2, bytes(32), [True], 0.5], [3, bytes(32), [1], 0.5], [2, bytes(32), [1], -0.5],
     "rf"],
)  # fmt: skip
def test_a_malformed_refinement_is_a_codec_error(rf: object) -> None:
    body = msgpack.unpackb(codec.encode_body(announce()))
    body["rf"] = rf
    with pytest.raises(CodecError):
        codec.decode_body(codec.Kind.ANNOUNCE, msgpack.packb(body))


# ---------------------------------------------------------------- two rounds over the fake link


def _fleet(seed: int, n: int = 6) -> list:  # type: ignore[type-arg]
    return random_fleet(np.random.default_rng(seed), n)


SPAN_1 = Refine(10, 1.0)


def _params(mask: MaskMode, refine: Refine = SPAN_1) -> RoundParams:
    return RoundParams(grid=GRID, mask=mask, affine_a=2.0, affine_b=10.0, refine=refine)


def _sent(outcome: RoundOutcome, kind: str) -> int:
    return outcome.messages_by_kind[kind]


@pytest.mark.parametrize("mask", list(MaskMode))
@pytest.mark.parametrize("seed", range(4))
def test_refinement_advises_the_zoomed_arg_min_in_every_mask_mode(mask: MaskMode, seed: int) -> None:
    fleet = _fleet(seed)
    ids = [v for v, _ in fleet]
    rng = np.random.default_rng(seed)
    # some members are sinks: the dummy takes part in both rounds
    graph = random_graph(rng, ids, 0.4)
    link, base, _ = build(fleet, _params(mask), seed)
    first, second = link.run_refined(ids, graph)
    assert second is not None and not second.failed and not second.rejected and not first.rejected
    want1, want2 = two_round_oracle([m for _, m in fleet], GRID, Refine(10, 1.0))
    assert {a.speed_kmh for a in first.advice.values()} == {want1}
    assert {a.speed_kmh for a in second.advice.values()} == {want2} and set(second.advice) == set(ids)
    r1 = first.decided
    assert r1 is not None and all(a.refines == r1.round_id for a in second.advice.values())
    # one more masked aggregate per contributor; no group key exchange (the first round's key)
    assert _sent(second, "aggregate") == _sent(first, "aggregate") and _sent(second, "groupkey") == 0
    assert base.current is not None and base.current.refines is not None
    assert base.current.refines.wire_indices == r1.wire_indices and base.current.grid_m == 10


def test_refinement_reaches_the_paper_case_3_targets_in_group_permuted_mode() -> None:
    from mpccsas.experiments import paper_fleet

    fleet = paper_fleet(20)
    ids = [v for v, _ in fleet]
    models = [m for _, m in fleet]
    link, _, _ = build(fleet, _params(MaskMode.GROUP_PERMUTED, Refine(10, 0.5)), dummy=False)
    _, second = link.run_refined(ids, Digraph.ring(ids))
    assert second is not None and len(second.advice) == len(ids)
    best = optimum.continuous_optimum(models, 5.0, 140.0).speed_kmh
    (speed,) = {a.speed_kmh for a in second.advice.values()}
    assert optimum.cost_accuracy(models, speed, best) >= 0.99999
    assert optimum.speed_accuracy(speed, best) >= 0.998  # the 10-point grid's reach: README


@pytest.mark.parametrize("mask", list(MaskMode))
def test_a_member_that_missed_the_result_takes_it_from_the_refinement_announce(mask: MaskMode) -> None:
    fleet = _fleet(11)
    ids = [v for v, _ in fleet]
    link, _, parts = build(fleet, _params(mask), 11)
    victim = ids[2]
    parts[victim].transcript = True
    link.drop = lambda to, msg: to == victim and isinstance(msg, Result)
    first = link.run_round(ids, Digraph.ring(ids))
    assert victim not in first.advice and set(first.advice) == set(ids) - {victim}
    link.drop = None
    second = RoundOutcome()
    link._emit("base", link.base.start_refinement(Digraph.ring(ids), 1.0), second)
    link._finish(1.0, second)
    assert first.decided is not None and set(second.advice) == set(ids) and not second.rejected
    took = [t for t in second.transcripts[victim] if t.kind == "result"]
    assert [t.round_id for t in took] == [first.decided.round_id, first.decided.round_id + 1]
    assert {a.speed_kmh for a in second.advice.values()} == {
        two_round_oracle([m for _, m in fleet], GRID, Refine(10, 1.0))[1]
    }


def test_a_member_leaving_after_the_decision_cancels_the_refinement() -> None:
    fleet = _fleet(5)
    ids = [v for v, _ in fleet]
    link, base, _ = build(fleet, _params(MaskMode.GROUP), 5)
    first, second = link.run_refined(ids, Digraph.ring(ids), between=lambda: base.member_left(ids[0], 0.5))
    assert second is None and first.decided is not None and len(first.advice) == len(ids)
    with pytest.raises(LocalProtocolError, match="nothing to refine"):
        base.start_refinement(Digraph.ring(ids), 1.0)


def test_a_member_lost_during_the_refinement_aborts_it_and_round_one_advice_stands() -> None:
    fleet = _fleet(6)
    ids = [v for v, _ in fleet]
    link, _, _ = build(fleet, _params(MaskMode.GROUP_PERMUTED), 6)
    gone = ids[3]
    first = link.run_round(ids, Digraph.ring(ids))
    assert first.decided is not None
    link.drop = lambda to, msg: to == gone  # its process died: nothing reaches it any more
    second = RoundOutcome()
    link._emit("base", link.base.start_refinement(Digraph.ring(ids), 1.0), second)
    link._finish(1.0, second)
    assert second.decided is None and second.failed and not second.advice
    # what the others adopted last is still round 1's advice (the shells keep it)
    assert {a.round_id for a in first.advice.values()} == {first.decided.round_id}


def _refinement_announce(link, base, ids, **change) -> tuple[Announce, list[Message]]:  # type: ignore[no-untyped-def]
    out = base.start_refinement(Digraph.ring(ids), 1.0)
    a = next(m for m in out if isinstance(m, Announce))
    assert a.refines is not None
    forged = dataclasses.replace(a, refines=dataclasses.replace(a.refines, **change)) if change else a
    # the members take the announce from their seats
    return forged, [forged if isinstance(m, Announce) else dataclasses.replace(m, announce=forged)
                    if isinstance(m, Seat) else m for m in out]  # fmt: skip


@pytest.mark.parametrize(
    "change,reason",
    [({"wire_indices": (0,)}, "refine_result"), ({"round_id": 0}, "refine_member"),
     ({"announce_digest": bytes(32)}, "refine_member")],
)  # fmt: skip
def test_a_refinement_announce_that_contradicts_the_refined_round_is_refused(change: dict, reason: str) -> None:  # type: ignore[type-arg]
    fleet = _fleet(8)
    ids = [v for v, _ in fleet]
    link, base, _ = build(fleet, _params(MaskMode.GROUP), 8, dummy=False)
    first = link.run_round(ids, Digraph.ring(ids), now=10.0)
    assert first.decided is not None
    if change.get("wire_indices") == first.decided.wire_indices:
        change = {"wire_indices": (1,)}
    _, outputs = _refinement_announce(link, base, ids, **change)
    second = RoundOutcome()
    link._emit("base", outputs, second)
    link._finish(11.0, second)
    assert {r.reason for r in second.refused.values()} == {reason} and set(second.refused) == set(ids)
    assert second.decided is None and not second.advice  # nobody shared: the round timed out


def test_a_new_member_in_the_refinement_is_refused() -> None:
    fleet = _fleet(9, 7)
    ids = [v for v, _ in fleet]
    link, base, _ = build(fleet, _params(MaskMode.GROUP), 9, dummy=False)
    first = link.run_round(ids[:6], Digraph.ring(ids[:6]))
    assert first.decided is not None
    refines = Refinement(first.decided.round_id, codec.announce_digest(base.current), first.decided.wire_indices, 1.0)  # type: ignore[arg-type]
    # a base that seats a 7th vehicle in round 1's refinement (it never had round 1's key)
    out = base._open(tuple(sorted(ids)), Digraph.ring(ids), 1.0, 0, refines)
    second = RoundOutcome()
    link._emit("base", out, second)
    link._finish(1.0, second)
    assert set(second.refused) == set(ids)
    # round 1's members see a member set that is not theirs; the newcomer was not in round 1
    assert {v: r.reason for v, r in second.refused.items()} == {
        **{v: "refine_members" for v in ids[:6]},
        ids[6]: "refine_member",
    }
    assert second.decided is None and not second.advice


@pytest.mark.parametrize("policy_refine,refused", [(None, "refine"), (Refine(10, 2.0), "refine"),
                                                   (Refine(12, 1.0), "grid"), (Refine(10, 1.0), None)])  # fmt: skip
def test_the_vehicle_policy_holds_the_zones_refine_terms(policy_refine: Refine | None, refused: str | None) -> None:
    fleet = _fleet(4)
    ids = [v for v, _ in fleet]
    link, _, parts = build(fleet, _params(MaskMode.GROUP), 4, dummy=False)
    policy = Policy(grid=GRID, min_members=1, refine=policy_refine)
    for v in ids:
        machine = parts[v]
        assert isinstance(machine, VehicleMachine)
        machine._policy = policy
    first, second = link.run_refined(ids, Digraph.ring(ids))
    assert first.decided is not None and second is not None
    if refused is None:
        assert set(second.advice) == set(ids)
    else:
        assert {r.reason for r in second.refused.values()} == {refused} and not second.advice


def test_no_refinement_of_a_refinement_and_none_without_refine() -> None:
    fleet = _fleet(2)
    ids = [v for v, _ in fleet]
    link, base, _ = build(fleet, _params(MaskMode.AFFINE), 2)
    _, second = link.run_refined(ids, Digraph.ring(ids))
    assert second is not None and second.decided is not None and not base.refinable()
    plain, plain_base, _ = build(fleet, RoundParams(grid=GRID, mask=MaskMode.GROUP), 2)
    only, none = plain.run_refined(ids, Digraph.ring(ids))
    assert none is None and not plain_base.refinable()
    assert all(isinstance(a, Advice) and a.refines is None for a in only.advice.values())


def test_the_accuracy_bench_rows() -> None:
    from nodes.bench import accuracy

    rows = accuracy.measure(per_type=1, ms=(10, 100))
    assert [(r["M"], r["refine"], r["vertex"], r["mask"]) for r in rows] == [
        (10, False, False, "affine"), (100, False, False, "affine"), (10, True, False, "affine"),
        (10, True, False, "group-permuted"), (10, False, True, "affine"), (100, False, True, "affine"),
        (10, True, True, "affine"),
    ]  # fmt: skip
    plain10, plain100, refined, permuted, vertex10, vertex100, vertex_refined = rows
    for grid_row, vertex_row in ((plain10, vertex10), (plain100, vertex100), (refined, vertex_refined)):
        assert vertex_row["speed_accuracy"] > grid_row["speed_accuracy"]
    assert vertex_refined["bytes_vs_m100"] == vertex_refined["bytes"] / plain100["bytes"]
    assert refined["speed_accuracy"] > plain10["speed_accuracy"] and refined["cost_accuracy"] > 0.99999
    assert refined["advised_speed_kmh"] == permuted["advised_speed_kmh"]
    assert refined["messages"] == 2 * plain10["messages"] and refined["bytes"] > plain10["bytes"]
    assert refined["bytes_vs_m100"] == refined["bytes"] / plain100["bytes"]


def test_the_refinement_announce_does_not_carry_the_window() -> None:
    fleet = _fleet(12)
    ids = [v for v, _ in fleet]
    link, base, parts = build(fleet, _params(MaskMode.GROUP_PERMUTED), 12)
    first, second = link.run_refined(ids, Digraph.ring(ids))
    assert second is not None and base.current is not None
    a = base.current
    (centre,) = {adv.speed_kmh for adv in first.advice.values()}
    window = zoom(GRID, GRID.nearest_index(centre), 1.0, 10)
    assert (a.grid_lo_kmh, a.grid_hi_kmh) == (GRID.lo_kmh, GRID.hi_kmh)
    body = codec.encode_body(a)
    for value in (centre, window.lo_kmh, window.hi_kmh):
        assert struct.pack(">d", value) not in body
    # what the members worked out is that window
    assert {float(p.speeds[0]) for p in (parts[v]._round for v in ids)} == {window.lo_kmh}  # type: ignore[union-attr]
