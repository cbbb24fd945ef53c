"""Vertex advice (mpccsas/vertex.py): the offset maths, the config, the terms on the wire, and
vertex rounds over the fake link: the advice, the refinement that reaches paper case 3's targets,
and results whose offset does not match the announce."""

from __future__ import annotations

import dataclasses

import msgpack
import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from mpccsas import codec, optimum, vertex
from mpccsas.basestation import BaseStationMachine, RoundParams
from mpccsas.errors import CodecError, ConfigError
from mpccsas.experiments import paper_fleet
from mpccsas.fakelink import RoundOutcome
from mpccsas.graph import Digraph
from mpccsas.grid import SpeedGrid
from mpccsas.messages import Arithmetic, MaskMode, Refinement, Result
from mpccsas.refine import Refine, two_round_oracle
from nodes.net.zone_config import parse
from tests.unit.test_codec_auth import announce
from tests.unit.test_rounds import build, random_fleet

GRID = SpeedGrid(5.0, 140.0, 10)
CASE3_BEST = 69.25512583340027  # the continuous optimum of paper case 3 (test_optimum checks it)


# ---------------------------------------------------------------- the maths


@pytest.mark.parametrize("centre", [3.0, 3.2, 3.5, 2.6, 4.49])
def test_the_offset_of_a_parabola_sampled_on_the_grid_is_its_vertex(centre: float) -> None:
    x = np.arange(8, dtype=np.float64)
    y = 3.0 * (x - centre) ** 2 + 7.0
    index = optimum.argmin_highest(y)
    assert index + vertex.offset(y, index) == pytest.approx(centre, abs=1e-12)


@given(st.lists(st.integers(-(2**40), 2**40), min_size=3, max_size=40),
       st.floats(1.0, 16.0), st.floats(-1e4, 1e4))  # fmt: skip
def test_the_offset_is_within_half_a_step_and_unchanged_by_the_mask(values: list[int], a: float, b: float) -> None:
    y = np.asarray(values, dtype=np.int64)
    index = optimum.argmin_highest(y)
    t = vertex.offset(y, index)
    assert -0.5 <= t <= 0.5
    # what the base station sees: the same curve under g(x) = a x + b, rounded to fixed point
    masked = np.rint(a * y.astype(np.float64) + b).astype(np.int64)
    if optimum.argmin_highest(masked) == index and len({*values}) == len(values):
        lo, mid, hi = (float(y[index + k]) for k in (-1, 0, 1)) if 0 < index < len(y) - 1 else (0.0, 0.0, 0.0)
        if min(lo - mid, hi - mid) > 1e6:  # far above the rounding of the mask
            assert vertex.offset(masked, index) == pytest.approx(t, abs=1e-4)


def test_the_offset_is_zero_at_either_end_and_on_a_flat_minimum() -> None:
    assert vertex.offset(np.array([1, 2, 3], dtype=np.int64), 0) == 0.0
    assert vertex.offset(np.array([3, 2, 1], dtype=np.int64), 2) == 0.0
    assert vertex.offset(np.array([5, 5, 5, 9], dtype=np.int64), 1) == 0.0


def test_ring_values_near_the_int64_limits_are_differenced_exactly() -> None:
    big = 2**62
    y = np.array([big, -big, big - 2], dtype=np.int64)
    assert vertex.offset(y, 1) == pytest.approx(2 / (2 * (4 * big - 2)))


def test_an_index_that_is_not_a_minimum_is_refused() -> None:
    with pytest.raises(ValueError, match="not a minimum"):
        vertex.offset(np.array([1.0, 2.0, 3.0]), 1)
    with pytest.raises(IndexError):
        vertex.offset(np.array([1.0, 2.0, 3.0]), 3)


def test_the_vertex_oracle_of_paper_case_3_is_within_a_tenth_of_a_permille() -> None:
    models = [m for _, m in paper_fleet(20)]
    for m in (10, 100):
        grid = SpeedGrid(5.0, 140.0, m)
        index, speed = vertex.grid_vertex(models, grid)
        assert index == optimum.grid_optimum(models, grid)[0]
        assert abs(speed - grid.speed_at(index)) <= 0.5 * grid.step_kmh
    assert optimum.speed_accuracy(vertex.grid_vertex(models, SpeedGrid(5.0, 140.0, 100))[1], CASE3_BEST) > 0.9998


# ---------------------------------------------------------------- the config

ZONE = {"round": {"m": 10, "mask": "affine", "mapping": [2.0, 10.0]}, "policy": {"masks": ["affine"]}}


def test_zone_config_reads_vertex() -> None:
    assert parse({"round": {**ZONE["round"], "vertex": True}, "policy": ZONE["policy"]}).round.vertex is True
    assert parse(ZONE).round.vertex is False


@pytest.mark.parametrize(
    "rnd,match",
    [({"vertex": "yes"}, "round.vertex"), ({"vertex": 1}, "round.vertex"),
     ({"vertex": True, "mask": "group-permuted"}, "group-permuted")],
)  # fmt: skip
def test_zone_config_refuses_a_bad_vertex(rnd: dict, match: str) -> None:  # type: ignore[type-arg]
    with pytest.raises(ConfigError, match=match):
        parse({"round": {**ZONE["round"], **rnd}})


# ---------------------------------------------------------------- the wire


def test_vertex_terms_round_trip_and_other_messages_keep_their_bytes() -> None:
    a = announce(vertex=True)
    assert codec.decode_message(codec.encode_message(a, "base"))[1] == a
    assert b"vx" not in codec.encode_body(announce())
    res = Result(3, (4,), bytes(32), -0.25)
    assert codec.decode_body(codec.Kind.RESULT, codec.encode_body(res)) == res
    assert b"vo" not in codec.encode_body(Result(3, (4,), bytes(32)))
    rf = announce(refines=Refinement(2, bytes(32), (3,), 0.5, 0.125), round_id=3)
    assert codec.decode_message(codec.encode_message(rf, "base"))[1] == rf


@pytest.mark.parametrize("vx", [False, 1, "true", None])
def test_a_vertex_flag_other_than_true_is_a_codec_error(vx: object) -> None:
    body = msgpack.unpackb(codec.encode_body(announce()))
    body["vx"] = vx
    with pytest.raises(CodecError, match="vx"):
        codec.decode_body(codec.Kind.ANNOUNCE, msgpack.packb(body))


@pytest.mark.parametrize("vo", [0.51, -0.5000001, float("nan"), float("inf"), 0, True, "0.1", None])
def test_an_offset_out_of_range_or_of_another_type_is_a_codec_error(vo: object) -> None:
    body = msgpack.unpackb(codec.encode_body(Result(3, (4,), bytes(32))))
    body["vo"] = vo
    with pytest.raises(CodecError):
        codec.decode_body(codec.Kind.RESULT, msgpack.packb(body))
    rf = msgpack.unpackb(codec.encode_body(announce(refines=Refinement(2, bytes(32), (3,), 0.5))))
    rf["rf"].append(vo)
    with pytest.raises(CodecError):
        codec.decode_body(codec.Kind.ANNOUNCE, msgpack.packb(rf))


def test_a_vertex_announce_with_a_permuted_mask_cannot_be_built() -> None:
    with pytest.raises(ValueError, match="group-permuted"):
        announce(vertex=True, mask=MaskMode.GROUP_PERMUTED)
    with pytest.raises(ConfigError, match=r"round\.vertex"):
        RoundParams(grid=GRID, mask=MaskMode.GROUP_PERMUTED, vertex=True)


# ---------------------------------------------------------------- rounds over the fake link


def _params(mask: MaskMode, *, refine: Refine | None = None, arithmetic: Arithmetic = Arithmetic.RING,
            grid: SpeedGrid = GRID) -> RoundParams:  # fmt: skip
    return RoundParams(grid=grid, mask=mask, arithmetic=arithmetic, affine_a=2.0, affine_b=10.0, refine=refine,
                       vertex=True)  # fmt: skip


@pytest.mark.parametrize(
    "mask,arithmetic", [(MaskMode.AFFINE, Arithmetic.RING), (MaskMode.GROUP, Arithmetic.RING),
                        (MaskMode.AFFINE, Arithmetic.REAL)],
)  # fmt: skip
@pytest.mark.parametrize("seed", range(4))
def test_a_vertex_round_advises_the_vertex_of_the_members_sum(mask: MaskMode, arithmetic: Arithmetic,
                                                              seed: int) -> None:  # fmt: skip
    rng = np.random.default_rng(seed)
    fleet = random_fleet(rng, 6)
    ids = [v for v, _ in fleet]
    grid = SpeedGrid(5.0, 140.0, int(rng.integers(5, 60)))
    link, _, _ = build(fleet, _params(mask, arithmetic=arithmetic, grid=grid), seed)
    out = link.run_round(ids, Digraph.ring(ids))
    assert not out.rejected and set(out.advice) == set(ids)
    (speed,) = {a.speed_kmh for a in out.advice.values()}
    index, want = vertex.grid_vertex([m for _, m in fleet], grid)
    assert abs(speed - want) <= vertex.ORACLE_TOLERANCE_KMH
    assert {a.grid_index for a in out.advice.values()} == {index}


def test_ten_plus_ten_with_the_vertex_reaches_paper_case_3s_targets() -> None:
    fleet = paper_fleet(20)
    ids = [v for v, _ in fleet]
    models = [m for _, m in fleet]
    link, _, _ = build(fleet, _params(MaskMode.GROUP, refine=Refine(10, 0.5)), dummy=False)
    _, second = link.run_refined(ids, Digraph.ring(ids))
    assert second is not None and len(second.advice) == len(ids) and not second.rejected
    (speed,) = {a.speed_kmh for a in second.advice.values()}
    want = two_round_oracle(models, GRID, Refine(10, 0.5), vertex=True)[1]
    assert abs(speed - want) <= vertex.ORACLE_TOLERANCE_KMH
    assert optimum.speed_accuracy(speed, CASE3_BEST) >= 0.999  # the target; the grid alone: 0.99872
    assert optimum.cost_accuracy(models, speed, CASE3_BEST) >= 0.99999


def test_a_member_that_missed_a_vertex_result_takes_the_offset_from_the_refinement_announce() -> None:
    fleet = random_fleet(np.random.default_rng(11), 6)
    ids = [v for v, _ in fleet]
    link, _, parts = build(fleet, _params(MaskMode.GROUP, refine=Refine(10, 1.0)), 11)
    victim = ids[2]
    parts[victim].transcript = True
    link.drop = lambda to, msg: to == victim and isinstance(msg, Result)
    first = link.run_round(ids, Digraph.ring(ids))
    link.drop = None
    second = RoundOutcome()
    link._emit("base", link.base.start_refinement(Digraph.ring(ids), 1.0), second)
    link._finish(1.0, second)
    assert set(second.advice) == set(ids) and not second.rejected
    # the round it refines: the victim adopted that round's vertex advice from the announce
    took = [t for t in second.transcripts[victim] if t.kind == "result"]
    assert first.decided is not None and took[0].round_id == first.decided.round_id
    assert all(t.offset is not None and t.to_json()["offset"] == t.offset for t in took)  # what the member learnt
    assert len({a.speed_kmh for a in second.advice.values()}) == 1


class _OffsetBase(BaseStationMachine):
    """A base station (genuine keys) whose results carry an offset the announce does not call for,
    or lack the one it does."""

    def _decide(self, r):  # type: ignore[no-untyped-def]
        out = super()._decide(r)
        res = out[0]
        assert isinstance(res, Result)
        return [dataclasses.replace(res, offset=None if res.offset is not None else 0.25), *out[1:]]


@pytest.mark.parametrize("announced", [True, False])
def test_a_result_whose_offset_does_not_match_the_announce_gives_no_advice(announced: bool) -> None:
    fleet = random_fleet(np.random.default_rng(5), 5)
    ids = [v for v, _ in fleet]
    link, _, _ = build(fleet, dataclasses.replace(_params(MaskMode.AFFINE), vertex=announced), 5)
    link.base = _OffsetBase("base", link.base.params, dummy_id="dummy")
    out = link.run_round(ids, Digraph.ring(ids))
    assert not out.advice
    assert len(out.rejected) == len(ids) and all("vertex offset" in r.reason for r in out.rejected)


@pytest.mark.parametrize("zone_vertex,announced,refused", [(True, True, None), (True, False, "vertex"),
                                                           (False, True, "vertex"), (None, True, None)])  # fmt: skip
def test_the_vehicle_policy_holds_the_zones_vertex_term(zone_vertex: bool | None, announced: bool,
                                                        refused: str | None) -> None:  # fmt: skip
    from mpccsas.messages import Seat
    from mpccsas.policy import Policy

    seat = Seat(3, "a", 0, ("b",), ("b",), (), (), ())
    a = announce(vertex=announced, n_members=3, n_contributors=3)
    assert Policy(masks=frozenset(MaskMode), vertex=zone_vertex).refusal(a, seat) == refused
