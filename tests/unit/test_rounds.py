"""Whole rounds over the fake link, and the (phase, message) matrix of each role machine."""

from __future__ import annotations

import dataclasses
from collections import deque

import numpy as np
import pytest

from mpccsas import codec
from mpccsas.basestation import BaseStationMachine, RoundParams
from mpccsas.binding import NO_DIGEST, Binding
from mpccsas.emissions import TABLE_I, CallableCost
from mpccsas.errors import MpccsasError, RemoteProtocolError
from mpccsas.events import Advice, Phase, RoundFailed
from mpccsas.fakelink import FakeLink, make_keyrings
from mpccsas.graph import Digraph
from mpccsas.grid import SpeedGrid
from mpccsas.messages import (
    Abort,
    Aggregate,
    Announce,
    Arithmetic,
    GroupKey,
    Kind,
    MaskMode,
    Nack,
    Result,
    Seat,
    Share,
    Vector,
)
from mpccsas.optimum import grid_optimum
from mpccsas.sharing import numpy_source
from mpccsas.vehicle import MAX_RESENDS, RESEND_FRACTION, DummyMachine, VehicleMachine

SECRET = bytes(range(32))


def build(fleet, params, seed=0, dummy=True, shuffle=True):  # type: ignore[no-untyped-def]
    rng = np.random.default_rng(seed)
    ids = [v for v, _ in fleet]
    krs = make_keyrings([*ids, "base", "dummy"], rng)
    parts = {v: VehicleMachine(v, "base", m, krs[v], numpy_source(rng), real_rng=rng)
             for v, m in fleet}  # fmt: skip
    if dummy:
        parts["dummy"] = DummyMachine("dummy", "base", krs["dummy"])  # type: ignore[assignment]
    base = BaseStationMachine("base", params, dummy_id="dummy" if dummy else None)
    return FakeLink(base, krs, parts, shuffle=rng if shuffle else None), base, parts  # type: ignore[arg-type]


SEATS: dict[int, dict[str, Seat]] = {}
"""Every seat the tests' base stations handed out, by round: ``enter`` delivers a machine's."""


def _start(base: BaseStationMachine, ids: list[str], graph: Digraph, now: float) -> Announce:
    """Start a round; its announce (the seats are kept in SEATS)."""
    out = base.start_round(ids, graph, now)
    (a,) = [m for m in out if isinstance(m, Announce)]
    SEATS[a.round_id] = {m.node: m for m in out if isinstance(m, Seat)}
    return a


def enter(machine, a: Announce, now: float = 0.0) -> list:  # type: ignore[no-untyped-def]
    """Hand ``machine`` the announce and then its seat (if it has one), as the base station does."""
    out = list(machine.handle(a, now, "base"))
    seat = SEATS.get(a.round_id, {}).get(machine.node_id)
    if seat is not None:
        out += machine.handle(seat, now, "base")
    return out


def random_graph(rng: np.random.Generator, ids: list[str], p: float) -> Digraph:
    """Each edge with probability ``p``, so some members are sinks (they need the dummy); but
    every member hears someone, else its aggregate would be its kept share alone (it refuses)."""
    out = {v: [u for u in ids if u != v and rng.random() < p] for v in ids}
    for i, v in enumerate(ids):
        if not any(v in targets for targets in out.values()):
            out[ids[i - 1]].append(v)
    return Digraph.from_edges(ids, out)


def random_fleet(rng: np.random.Generator, n: int):  # type: ignore[no-untyped-def]
    """Arbitrary (non-convex, discontinuous) costs: random step functions plus noise."""
    fleet = []
    for i in range(n):
        knots = np.sort(rng.uniform(5, 140, 4))
        levels = rng.uniform(50, 500, 5)
        wiggle = rng.uniform(0, 50)
        fleet.append((f"v{i}", CallableCost(f"rand{i}", lambda s, k=knots, lv=levels, w=wiggle:
                                            lv[np.searchsorted(k, s)] + w * np.sin(s / 3.0))))  # fmt: skip
    return fleet


@pytest.mark.parametrize(
    "arithmetic,mask", [(Arithmetic.RING, MaskMode.AFFINE), (Arithmetic.RING, MaskMode.GROUP),
                        (Arithmetic.RING, MaskMode.GROUP_PERMUTED), (Arithmetic.REAL, MaskMode.AFFINE)],
)  # fmt: skip
@pytest.mark.parametrize("seed", range(5))
def test_masked_aggregate_argmin_equals_plain_argmin(arithmetic: Arithmetic, mask: MaskMode, seed: int) -> None:
    rng = np.random.default_rng(seed)
    n = int(rng.integers(2, 12))
    fleet = random_fleet(rng, n)
    grid = SpeedGrid(5.0, 140.0, int(rng.integers(5, 60)))
    ids = [v for v, _ in fleet]
    # a random graph: some members end up as sinks and need the dummy
    graph = random_graph(rng, ids, 0.3)
    params = RoundParams(grid=grid, arithmetic=arithmetic, mask=mask, affine_a=3.0, affine_b=-7.0)
    link, _, _ = build(fleet, params, seed)
    outcome = link.run_round(ids, graph)
    want_index, want_speed = grid_optimum([m for _, m in fleet], grid)
    assert not outcome.rejected and not outcome.failed
    assert set(outcome.advice) == set(ids)
    assert {a.grid_index for a in outcome.advice.values()} == {want_index}
    assert all(a.speed_kmh == pytest.approx(want_speed) for a in outcome.advice.values())


def test_paper_case_1_through_the_machines() -> None:
    fleet = [(f"{t}-1", TABLE_I[t]) for t in TABLE_I]
    ids = [v for v, _ in fleet]
    link, base, _ = build(fleet, RoundParams(), dummy=False)
    outcome = link.run_round(ids, Digraph.ring(ids))
    assert {round(a.speed_kmh, 2) for a in outcome.advice.values()} == {69.09}
    curve = base.aggregate_curve()
    assert curve is not None
    truth = sum(m(SpeedGrid().speeds()) for _, m in fleet)
    assert np.allclose(curve, truth, atol=1e-3)


def test_group_permuted_mask_hides_the_curve_from_the_base() -> None:
    fleet = [(f"{t}-1", TABLE_I[t]) for t in TABLE_I]
    ids = [v for v, _ in fleet]
    link, base, _ = build(fleet, RoundParams(mask=MaskMode.GROUP_PERMUTED), dummy=False)
    outcome = link.run_round(ids, Digraph.ring(ids))
    assert outcome.decided is not None and outcome.decided.wire_indices != (47,)  # permuted position
    assert {a.grid_index for a in outcome.advice.values()} == {47}
    curve = base.aggregate_curve()
    truth = sum(m(SpeedGrid().speeds()) for _, m in fleet)
    assert curve is not None and abs(np.corrcoef(curve, truth)[0, 1]) < 0.9


def test_members_agree_on_a_fresh_group_key_every_round_without_the_base() -> None:
    """The leader (smallest id) seals a fresh key to every other member each round; all members
    mask with it, the base station cannot open it, and no two rounds share a key."""
    fleet = [(f"{t}-1", TABLE_I[t]) for t in TABLE_I]
    ids = [v for v, _ in fleet]
    link, _, parts = build(fleet, RoundParams(mask=MaskMode.GROUP_PERMUTED), dummy=False)
    seen = []
    for _ in range(2):
        outcome = link.run_round(ids, Digraph.ring(ids))
        assert outcome.decided is not None and len(outcome.advice) == len(ids)
        assert outcome.messages_by_kind["groupkey"] == len(ids) - 1
        perms = {tuple(parts[v]._round.mask.permutation) for v in ids}  # type: ignore[union-attr]
        assert len(perms) == 1  # every member masked alike
        seen.append(perms.pop())
    assert seen[0] != seen[1]


def test_a_group_key_from_anyone_but_the_leader_is_refused() -> None:
    fleet = [(f"{t}-1", TABLE_I[t]) for t in list(TABLE_I)[:3]]
    ids = sorted(v for v, _ in fleet)
    link, base, parts = build(fleet, RoundParams(mask=MaskMode.GROUP), dummy=False)
    a = _announce_for(base, ids)
    victim, impostor = ids[2], ids[1]  # ids[0] is the leader
    enter(parts[victim], a, 0.0)
    assert parts[victim].phase is Phase.AWAITING_KEY
    bound = Binding("groupkey", a.zone, a.round_id, impostor, victim, codec.announce_digest(a))
    forged = GroupKey(a.round_id, impostor, victim, link.keyrings[impostor].seal(bound, bytes(32)))
    with pytest.raises(RemoteProtocolError, match="leader"):
        parts[victim].handle(forged, 0.0, impostor)
    with pytest.raises(MpccsasError):
        link.keyrings["base"].unseal(bound, forged.sealed)  # sealed to the victim, not the base


def test_member_left_aborts_and_rerun_without_it_is_correct() -> None:
    fleet = [(f"{t}-1", TABLE_I[t]) for t in TABLE_I]
    ids = [v for v, _ in fleet]
    link, base, _ = build(fleet, RoundParams())
    out = base.start_round(ids, Digraph.ring(ids), 0.0)
    aborted = base.member_left("R004-1", 0.1)
    assert isinstance(aborted[0], Abort) and isinstance(aborted[1], RoundFailed)
    assert base.phase is Phase.ABORTED and out
    rest = ids[1:]
    outcome = link.run_round(rest, Digraph.ring(rest), 0.2)
    want = grid_optimum([m for v, m in fleet if v in rest], SpeedGrid())[0]
    assert {a.grid_index for a in outcome.advice.values()} == {want}
    assert set(outcome.advice) == set(rest)


def test_deadlines_abort_on_both_sides() -> None:
    fleet = [("a", TABLE_I["R004"]), ("b", TABLE_I["R005"])]
    _, base, parts = build(fleet, RoundParams(timeout_s=1.0), dummy=False)
    announce = _start(base, ["a", "b"], Digraph.ring(["a", "b"]), 10.0)
    enter(parts["a"], announce, 10.0)
    assert parts["a"].tick(10.05) == []
    # Half way to the deadline a still waits for b's share: it asks b again, it does not give up.
    [nack] = parts["a"].tick(10.5)
    assert isinstance(nack, Nack) and (nack.sender, nack.recipient) == ("a", "b")
    assert isinstance(parts["a"].tick(11.5)[0], RoundFailed) and parts["a"].phase is Phase.ABORTED
    assert base.tick(10.5) == []
    failed = base.tick(11.01)
    assert isinstance(failed[0], Abort) and "a, b" in failed[0].reason


def _announce_for(base: BaseStationMachine, ids: list[str]) -> Announce:
    return _start(base, ids, Digraph.ring(ids), 0.0)


def test_stale_duplicate_and_foreign_messages() -> None:
    fleet = [("a", TABLE_I["R004"]), ("b", TABLE_I["R005"])]
    _, base, parts = build(fleet, RoundParams(), dummy=False)
    a1 = _announce_for(base, ["a", "b"])
    va = parts["a"]
    out = enter(va, a1, 0.0)
    assert va.handle(a1, 0.0, "base") == []  # exact duplicate ignored
    a2 = _announce_for(base, ["a", "b"])
    enter(va, a2, 0.0)
    with pytest.raises(RemoteProtocolError, match="stale"):
        va.handle(a1, 0.0, "base")
    share = next(m for m in out if isinstance(m, Share))
    enter(parts["b"], a2, 0.0)
    with pytest.raises(RemoteProtocolError, match="stale"):
        parts["b"].handle(share, 0.0, "a")
    with pytest.raises(RemoteProtocolError, match="not from the base"):
        va.handle(Result(a2.round_id, (0,), codec.announce_digest(a2)), 0.0, "b")


def test_early_share_is_buffered_until_its_announce() -> None:
    fleet = [("a", TABLE_I["R004"]), ("b", TABLE_I["R005"])]
    _, base, parts = build(fleet, RoundParams(), dummy=False)
    a = _announce_for(base, ["a", "b"])
    share_from_a = next(m for m in enter(parts["a"], a, 0.0) if isinstance(m, Share))
    assert parts["b"].handle(share_from_a, 0.0, "a") == []  # before b saw the announce
    out_b = enter(parts["b"], a, 0.0)
    assert any(isinstance(m, Aggregate) for m in out_b)


def _drive(machine, phase, a: Announce, krs, *, dummy: bool = False):  # type: ignore[no-untyped-def]
    """Bring ``machine`` to ``phase`` in round ``a``; return a fresh, valid message of each kind."""
    me = machine.node_id
    sender = SEATS[a.round_id][me].ins[0]
    vec = Vector.of(np.zeros(a.grid_m, np.uint64))
    ad = codec.announce_digest(a)

    def share() -> Share:
        bound = Binding("share", a.zone, a.round_id, sender, me, ad)
        return Share(a.round_id, sender, me, krs[sender].seal(bound, codec.encode_vector(vec)))

    if phase is not Phase.IDLE:
        enter(machine, a, 0.0)
    if phase in (Phase.AWAITING_RESULT, Phase.DONE):
        machine.handle(share(), 0.0, sender)
    if phase is Phase.DONE:
        machine.handle(Result(a.round_id, (1,), ad), 0.0, "base")
    if phase is Phase.ABORTED:
        machine.handle(Abort(a.round_id, "x"), 0.0, "base")
    import dataclasses

    # fresh messages: an announce that conflicts with the current one (or the first one in IDLE)
    fresh_announce = a if phase is Phase.IDLE else dataclasses.replace(a, epoch=a.epoch + 1)
    return {
        "announce": fresh_announce,
        "share": share(),
        "aggregate": Aggregate(a.round_id, sender, vec, "base", ad),
        "result": Result(a.round_id, (2,), ad),
        "abort": Abort(a.round_id, "y"),
    }


@pytest.mark.parametrize("role", ["vehicle", "dummy"])
@pytest.mark.parametrize("phase", [Phase.IDLE, Phase.SHARING, Phase.AWAITING_RESULT, Phase.DONE, Phase.ABORTED])
@pytest.mark.parametrize("kind", ["announce", "share", "aggregate", "result", "abort"])
def test_participant_phase_message_matrix(role: str, phase: Phase, kind: str) -> None:
    """Every (phase, message) pair either advances the machine (new phase or output) or raises."""
    ids = ["a", "b", "c"]
    rng = np.random.default_rng(1)
    krs = make_keyrings([*ids, "base", "dummy"], rng)
    base = BaseStationMachine("base", RoundParams(grid=SpeedGrid(5, 140, 8)), dummy_id="dummy")
    # a -> b -> c, c is a sink and gets the dummy
    a = _start(base, ids, Digraph.from_edges(ids, {"a": ["b"], "b": ["c"]}), 0.0)
    machine = (VehicleMachine("b", "base", TABLE_I["R004"], krs["b"], numpy_source(rng)) if role == "vehicle"
               else DummyMachine("dummy", "base", krs["dummy"]))  # fmt: skip
    msgs = _drive(machine, phase, a, krs)
    assert machine.phase is phase
    before = machine.snapshot()
    try:
        out = machine.handle(msgs[kind], 1.0, "base" if kind in ("announce", "result", "abort") else None)
    except RemoteProtocolError:
        return
    assert out or machine.snapshot() != before, f"{kind} in {phase} neither advanced nor raised"


@pytest.mark.parametrize("phase", [Phase.IDLE, Phase.COLLECTING, Phase.DONE, Phase.ABORTED])
@pytest.mark.parametrize("kind", ["announce", "share", "aggregate", "result", "abort"])
def test_base_phase_message_matrix(phase: Phase, kind: str) -> None:
    ids = ["a", "b"]
    base = BaseStationMachine("base", RoundParams(grid=SpeedGrid(5, 140, 8)))
    vec = Vector.of(np.zeros(8, np.uint64))
    a = None
    if phase is not Phase.IDLE:
        a = _announce_for(base, ids)
    ad = codec.announce_digest(a) if a is not None else NO_DIGEST
    if phase is Phase.DONE:
        base.handle(Aggregate(a.round_id, "a", vec, "base", ad), 0.0, "a")  # type: ignore[union-attr]
        base.handle(Aggregate(a.round_id, "b", vec, "base", ad), 0.0, "b")  # type: ignore[union-attr]
    if phase is Phase.ABORTED:
        base.member_left("a", 0.0)
    assert base.phase is phase
    rid = a.round_id if a else 1
    fresh = {
        "announce": a or _announce_for(BaseStationMachine("base", RoundParams()), ids),
        "share": Share(rid, "a", "base", b"x"),
        "aggregate": Aggregate(rid, "a", Vector.of(np.ones(8, np.uint64)), "base", ad),
        "result": Result(rid, (0,), ad),
        "abort": Abort(rid, "x"),
    }
    before = base.snapshot()
    try:
        out = base.handle(fresh[kind], 1.0, "a")  # type: ignore[arg-type]
    except RemoteProtocolError:
        return
    assert out or base.snapshot() != before


class LossyQueue(deque):  # type: ignore[type-arg]
    """Loses the n-th message posted (and remembers what it was)."""

    def __init__(self, lose: int) -> None:
        super().__init__()
        self.lose, self.posted = lose, 0
        self.lost: bytes | None = None

    def append(self, item: tuple[str, bytes]) -> None:
        self.posted += 1
        if self.posted != self.lose + 1:
            super().append(item)
        else:
            self.lost = item[1]


@pytest.mark.parametrize("mask", [MaskMode.AFFINE, MaskMode.GROUP])
def test_a_round_never_yields_a_wrong_answer_under_message_loss(mask: MaskMode) -> None:
    """Drop any one message: a lost share or group key is nacked and resent, so the round
    completes; anything else lost makes it abort at its deadline. Never a wrong advice."""
    fleet = [(f"{t}-1", TABLE_I[t]) for t in TABLE_I]
    ids = [v for v, _ in fleet]
    want = grid_optimum([m for _, m in fleet], SpeedGrid())[0]
    recovered = 0
    for drop in range(40):
        link, base, _ = build(fleet, RoundParams(mask=mask), seed=drop, dummy=False, shuffle=False)
        queue = LossyQueue(drop)
        link._queue = queue  # type: ignore[assignment]
        outcome = link.run_round(ids, Digraph.ring(ids))
        for adv in outcome.advice.values():
            assert isinstance(adv, Advice) and adv.grid_index == want
        if queue.lost is None:
            continue
        kind = codec.decode_envelope(queue.lost).kind
        if kind in (Kind.SHARE, Kind.GROUPKEY, Kind.NACK):
            assert outcome.decided is not None, f"a lost {kind.value} must be recovered (drop {drop})"
            assert set(outcome.advice) == set(ids)
            recovered += 1
        elif kind is Kind.RESULT:  # decided; the one vehicle that missed it times out
            assert outcome.decided is not None and len(outcome.advice) == len(ids) - 1
        else:
            assert outcome.decided is None and outcome.failed, f"a lost {kind.value} must abort the round"
            assert not base.in_progress()
    assert recovered >= 6


def test_nacks_are_bound_to_their_round_and_bounded() -> None:
    """A nack opens only for the round and peer it was sealed for, only a peer we owe a share
    may send one, and a peer gets at most MAX_RESENDS resends per round."""
    fleet = [(f"{t}-1", TABLE_I[t]) for t in list(TABLE_I)[:3]]
    ids = [v for v, _ in fleet]
    link, base, parts = build(fleet, RoundParams(), dummy=False, shuffle=False)
    announce = _start(base, ids, Digraph.ring(ids), 0.0)
    a, b, c = ids  # ring a -> b -> c -> a
    out_a = enter(parts[a], announce, 0.0)
    enter(parts[b], announce, 0.0)
    [share] = [m for m in out_a if isinstance(m, Share)]
    [nack] = [m for m in parts[b].tick(0.3) if isinstance(m, Nack)]
    assert nack.recipient == a
    for _ in range(MAX_RESENDS):
        assert parts[a].handle(nack, 0.4, b) == [share]  # the same sealed bytes again
    with pytest.raises(RemoteProtocolError, match="too many nacks"):
        parts[a].handle(nack, 0.4, b)
    # c is not a's out-neighbour: a owes it nothing, whatever it seals
    bound = Binding("nack", announce.zone, announce.round_id, c, a, codec.announce_digest(announce))
    forged = Nack(announce.round_id, c, a, link.keyrings[c].seal(bound, b""))
    with pytest.raises(RemoteProtocolError, match="owe nothing"):
        parts[a].handle(forged, 0.4, c)
    # b's nack re-addressed by the router as c's does not open
    with pytest.raises(RemoteProtocolError):
        parts[c].handle(Nack(nack.round_id, b, c, nack.sealed), 0.4, b)


def test_lossy_radio_rounds_complete_and_are_right() -> None:
    """A uniform 2 % loss on every V2V frame, 50 members, group masks: nacks recover the lost
    frames; every round completes with the oracle's advice."""
    ids = [f"v{i:02d}" for i in range(50)]
    models = [list(TABLE_I.values())[i % 6] for i in range(50)]
    fleet = list(zip(ids, models, strict=True))
    want = grid_optimum(models, SpeedGrid())[0]
    link, _, _ = build(fleet, RoundParams(mask=MaskMode.GROUP), seed=7, dummy=False, shuffle=False)
    link._loss, link._loss_rng = 0.02, np.random.default_rng(3)
    lost = 0
    for k in range(10):
        outcome = link.run_round(ids, Digraph.ring(ids), now=10.0 * k)
        assert outcome.decided is not None, outcome.failed
        assert {a.grid_index for a in outcome.advice.values()} == {want}
        lost += sum(outcome.lost_by_kind.values())
    assert lost > 0, "the test must actually lose frames"


def test_capacity_is_checked_before_announcing() -> None:
    base = BaseStationMachine("base", RoundParams(frac_bits=40, cost_bound=1e9))
    with pytest.raises(MpccsasError, match="overflow"):
        base.start_round(["a", "b"], Digraph.ring(["a", "b"]), 0.0)


@pytest.mark.parametrize("mask", [MaskMode.AFFINE, MaskMode.GROUP, MaskMode.GROUP_PERMUTED])
@pytest.mark.parametrize("seed", range(4))
def test_ties_go_to_the_highest_speed_in_every_mask_mode(mask: MaskMode, seed: int) -> None:
    """Zero-CO2 cars alone, or trucks whose curve is flat above their cap: the group is
    indifferent, and the advice must be the oracle's (highest tied speed), not a random one."""
    zero = CallableCost("bev", lambda s: np.zeros_like(s))
    capped = CallableCost("truck", lambda s: np.where(s > 90.0, 1000.0, 1000.0 + (90.0 - s)))
    for fleet in ([("bev", zero), ("bev2", zero)], [("t1", capped), ("t2", capped)], [("bev", zero), ("t1", capped)]):
        ids = [v for v, _ in fleet]
        grid = SpeedGrid(5.0, 140.0, 28)
        link, _, _ = build(fleet, RoundParams(grid=grid, mask=mask), seed=seed)
        outcome = link.run_round(ids, Digraph.ring(ids))
        want = grid_optimum([m for _, m in fleet], grid)
        assert want[1] == 140.0
        assert {a.grid_index for a in outcome.advice.values()} == {want[0]}, (mask, ids)


@pytest.mark.parametrize("seed", range(3))
def test_the_tie_break_attack_recovers_no_order_from_a_permuted_round(seed: int) -> None:
    """The attack on the old exact tie-break: members added ``M-1-j`` scaled by ``K = N*M``, so the
    base read ``j = M-1 - (V mod K)/N`` at every wire position and undid the permutation. Now the
    base sees the masked sums alone: the attack's guess of the permutation is no better than
    chance (about one position in M by luck), and the result names every minimum position."""
    fleet = [(f"{t}-1", TABLE_I[t]) for t in TABLE_I]
    ids = [v for v, _ in fleet]
    link, base, parts = build(fleet, RoundParams(mask=MaskMode.GROUP_PERMUTED), seed=seed, dummy=False)
    outcome = link.run_round(ids, Digraph.ring(ids))
    assert outcome.decided is not None
    a = base.current
    assert a is not None
    total = np.zeros(a.grid_m, dtype=np.uint64)
    for vec in base._round.sums.values():  # type: ignore[union-attr]
        total += vec
    n, m = len(ids), a.grid_m
    k = np.uint64(n * m)
    guess = (m - 1) - ((total % k) // np.uint64(n)).astype(np.int64)
    vehicle = parts[ids[0]]
    truth = vehicle._round.mask.permutation  # type: ignore[union-attr]
    assert truth is not None
    assert int(np.sum(guess == truth)) <= 5, "the base recovered the permutation"
    assert {adv.grid_index for adv in outcome.advice.values()} == {grid_optimum([m for _, m in fleet], SpeedGrid())[0]}


def test_a_forged_early_share_cannot_take_the_real_ones_place() -> None:
    fleet = [("a", TABLE_I["R004"]), ("b", TABLE_I["R005"])]
    link, base, parts = build(fleet, RoundParams(), dummy=False)
    a = _announce_for(base, ["a", "b"])
    real = next(m for m in enter(parts["a"], a, 0.0) if isinstance(m, Share))
    bound = Binding("share", a.zone, a.round_id, "dummy", "b", codec.announce_digest(a))
    forged = Share(a.round_id, "a", "b", link.keyrings["dummy"].seal(bound, b"\x00" * 40))
    with pytest.raises(RemoteProtocolError, match="early share rejected"):
        parts["b"].handle(forged, 0.0, "a")  # before b saw the announce
    assert parts["b"].handle(real, 0.0, "a") == []  # the real one is still buffered
    assert any(isinstance(m, Aggregate) for m in enter(parts["b"], a, 0.0))


def test_the_bases_abort_after_our_own_deadline_is_accepted_quietly() -> None:
    fleet = [("a", TABLE_I["R004"]), ("b", TABLE_I["R005"])]
    _, base, parts = build(fleet, RoundParams(timeout_s=1.0), dummy=False)
    a = _announce_for(base, ["a", "b"])
    enter(parts["a"], a, 0.0)
    assert isinstance(parts["a"].tick(2.0)[0], RoundFailed)
    assert parts["a"].handle(Abort(a.round_id, "deadline passed"), 2.1, "base") == []
    assert parts["a"].handle(Abort(a.round_id, "deadline passed"), 2.2, "base") == []  # a repeat
    with pytest.raises(RemoteProtocolError, match="conflicts"):
        parts["a"].handle(Abort(a.round_id, "something else"), 2.3, "base")


def test_reflected_shares_never_change_the_advice() -> None:
    """The router re-wraps every share a -> b as a share "from b" on a's key, ahead of the
    genuine one (crypto_box's key is the same both ways): each is refused, the round is right."""
    fleet = [(f"{t}-1", TABLE_I[t]) for t in TABLE_I]
    ids = [v for v, _ in fleet]
    want = grid_optimum([m for _, m in fleet], SpeedGrid())[0]
    for seed in range(5):
        _, base, parts = build(fleet, RoundParams(), seed=seed, dummy=False, shuffle=False)
        complete = Digraph.from_edges(ids, {v: [u for u in ids if u != v] for v in ids})
        a = _start(base, ids, complete, 0.0)
        shares: list[Share] = []
        for v in ids:
            shares += [m for m in enter(parts[v], a, 0.0) if isinstance(m, Share)]
        refused = 0
        aggregates: list[Aggregate] = []
        for s in shares:
            reflected = Share(s.round_id, s.recipient, s.sender, s.sealed)
            try:
                parts[s.sender].handle(reflected, 0.0, s.recipient)
            except RemoteProtocolError:
                refused += 1
            aggregates += [m for m in parts[s.recipient].handle(s, 0.0, s.sender) if isinstance(m, Aggregate)]
        assert refused == len(shares)
        outputs = [o for agg in aggregates for o in base.handle(agg, 0.0, agg.sender)]
        (result,) = [o for o in outputs if isinstance(o, Result)]
        advice = [o for v in ids for o in parts[v].handle(result, 0.0, "base") if isinstance(o, Advice)]
        assert {adv.grid_index for adv in advice} == {want}


def test_an_early_share_of_the_first_round_is_kept_whatever_its_id() -> None:
    """Round ids come from the base station's clock (ms): before its first announce a vehicle
    must buffer a share of round 1.8e12, not refuse it as too far ahead."""
    fleet = [("a", TABLE_I["R004"]), ("b", TABLE_I["R005"])]
    rng = np.random.default_rng(0)
    krs = make_keyrings(["a", "b", "base"], rng)
    parts = {v: VehicleMachine(v, "base", m, krs[v], numpy_source(rng)) for v, m in fleet}
    base = BaseStationMachine("base", RoundParams(), first_round=1_797_393_084_112)
    a = _start(base, ["a", "b"], Digraph.ring(["a", "b"]), 0.0)
    share = next(m for m in enter(parts["a"], a, 0.0) if isinstance(m, Share))
    assert parts["b"].handle(share, 0.0, "a") == []
    assert any(isinstance(m, Aggregate) for m in enter(parts["b"], a, 0.0))


@pytest.mark.parametrize("topology", ["ring", "complete"])
def test_the_base_names_the_member_that_withheld_its_shares(topology: str) -> None:
    """Its out-neighbours tell the base station whom they still wait for (mpccsas/notice.py):
    the withholder alone is named, never the members it starved (before, on a ring, its
    successor was named with it)."""
    fleet = [(f"{t}-1", TABLE_I[t]) for t in list(TABLE_I)[:4]]
    ids = [v for v, _ in fleet]
    graph = (
        Digraph.ring(ids)
        if topology == "ring"
        else Digraph.from_edges(ids, {v: [u for u in ids if u != v] for v in ids})
    )
    link, base, _ = build(fleet, RoundParams(grid=SpeedGrid(5, 140, 8)), dummy=False)
    withholder = ids[1]
    link.drop = lambda _to, m: isinstance(m, Share) and m.sender == withholder
    outcome = link.run_round(ids, graph)
    assert outcome.decided is None and outcome.failed
    assert base.suspects() == (withholder,)


def test_a_member_that_keeps_its_aggregate_back_cannot_get_others_named() -> None:
    """In a complete graph a member withholding only its own aggregate is named alone (before,
    its every in-neighbour was, and two aborts excluded them all)."""
    ids = ["a", "b", "c", "d"]
    base = BaseStationMachine("base", RoundParams(grid=SpeedGrid(5, 140, 8)))
    everyone = {v: [u for u in ids if u != v] for v in ids}
    a = _start(base, ids, Digraph.from_edges(ids, everyone), 0.0)
    ad = codec.announce_digest(a)
    for v in ("a", "b", "d"):
        base.handle(Aggregate(a.round_id, v, Vector.of(np.zeros(8, np.uint64)), "base", ad), 0.0, v)
    assert base.tick(10.0)
    assert base.suspects() == ("c",)


def test_the_resend_interval_follows_how_long_shares_take() -> None:
    """Before any round the first nack waits timeout / 8; once rounds have shown that shares
    arrive at once, a lost one is nacked after RESEND_MIN_S, not after timeout / 8."""
    fleet = [(f"{t}-1", TABLE_I[t]) for t in TABLE_I]
    ids = [v for v, _ in fleet]
    params = RoundParams(timeout_s=2.0)
    link, _, _ = build(fleet, params, dummy=False, shuffle=False)
    link._loss, link._loss_rng = 0.3, np.random.default_rng(1)
    first = link.run_round(ids, Digraph.ring(ids), now=0.0)
    assert first.decided is not None and sum(first.lost_by_kind.values()) > 0
    assert first.ended_at >= 2.0 * RESEND_FRACTION  # the first nack waited the cap
    link._loss = 0.0
    for k in range(3):
        assert link.run_round(ids, Digraph.ring(ids), now=10.0 + k).decided is not None
    link._loss = 0.3
    start, lost = 20.0, 0
    for k in range(5):
        outcome = link.run_round(ids, Digraph.ring(ids), now=start + k)
        assert outcome.decided is not None
        lost += sum(outcome.lost_by_kind.values())
        assert outcome.ended_at - (start + k) < 2.0 * RESEND_FRACTION
    assert lost > 0


def _seated(mask: MaskMode = MaskMode.AFFINE):  # type: ignore[no-untyped-def]
    fleet = [(f"{t}-1", TABLE_I[t]) for t in list(TABLE_I)[:4]]
    ids = sorted(v for v, _ in fleet)
    link, base, parts = build(fleet, RoundParams(mask=mask), dummy=False, shuffle=False)
    a = _start(base, ids, Digraph.ring(ids), 0.0)
    return link, parts, ids, a, SEATS[a.round_id]


def test_a_seat_proves_itself_against_the_announce_or_is_refused() -> None:
    """The router (or anyone) edits a seat: another out-neighbour, a dropped in-neighbour,
    another index, someone else's seat, a seat of another round. Each is refused; the genuine
    seat still starts the round."""
    _, parts, ids, a, seats = _seated()
    me, other = ids[1], ids[2]
    mine = seats[me]
    forged = [
        dataclasses.replace(mine, out=(ids[3],)),
        dataclasses.replace(mine, ins=()),
        dataclasses.replace(mine, index=mine.index + 1),
        dataclasses.replace(seats[ids[3]], node=me),
        dataclasses.replace(mine, path=mine.path[:-1]),
        dataclasses.replace(mine, places=()),  # its out-neighbour's place left out
    ]
    parts[me].handle(a, 0.0, "base")
    for seat in forged:
        with pytest.raises(RemoteProtocolError):
            parts[me].handle(seat, 0.0, "base")
        assert parts[me].phase is Phase.AWAITING_SEAT
    with pytest.raises(RemoteProtocolError, match="not from the base"):
        parts[me].handle(mine, 0.0, other)
    out = parts[me].handle(mine, 0.0, "base")
    assert [m.recipient for m in out if isinstance(m, Share)] == list(mine.out)
    assert parts[me].handle(mine, 0.0, "base") == []  # a repeat
    with pytest.raises(RemoteProtocolError, match="second, different seat"):
        parts[me].handle(dataclasses.replace(mine, ins=()), 0.0, "base")


def test_an_early_seat_waits_for_its_announce_and_a_forged_one_cannot_take_its_slot() -> None:
    """A seat that does not carry its announce (the machine also takes the broadcast one)."""
    _, parts, ids, a, seats = _seated()
    me = ids[0]
    bare = dataclasses.replace(seats[me], announce=None)
    forged = dataclasses.replace(bare, out=(ids[2],))
    assert parts[me].handle(forged, 0.0, "base") == []  # before the announce: kept, unchecked
    assert parts[me].handle(bare, 0.0, "base") == []
    out = parts[me].handle(a, 0.0, "base")  # the one that proves itself is taken
    assert [m.recipient for m in out if isinstance(m, Share)] == list(seats[me].out)


def test_a_seat_brings_its_announce_and_one_that_conflicts_with_it_is_refused() -> None:
    _, parts, ids, a, seats = _seated()
    me = ids[0]
    out = parts[me].handle(seats[me], 0.0, "base")  # no broadcast announce needed
    assert [m.recipient for m in out if isinstance(m, Share)] == list(seats[me].out)
    assert parts[me].handle(seats[me], 0.0, "base") == []  # a repeat is harmless
    other = ids[1]
    parts[other].handle(a, 0.0, "base")
    rival = dataclasses.replace(a, epoch=a.epoch + 1)  # another announce for the same round
    with pytest.raises(RemoteProtocolError, match="conflicting announce"):
        parts[other].handle(dataclasses.replace(seats[other], announce=rival), 0.0, "base")
    forged_roster = dataclasses.replace(a, roster=bytes(32))
    fresh = _seated()[1][ids[2]]
    with pytest.raises(RemoteProtocolError, match=r"roster|path|prove"):
        fresh.handle(dataclasses.replace(seats[ids[2]], announce=forged_roster), 0.0, "base")


def test_the_leader_is_proved_at_the_head_of_the_roster() -> None:
    """Group masks: a member takes the group key only from the leader its seat proves at index
    0; the leader's seat lists the members, checked against the announce's digest."""
    _, parts, ids, a, seats = _seated(MaskMode.GROUP)
    lead, me = ids[0], ids[2]
    assert a.leader == lead and seats[lead].members == tuple(ids)
    parts[me].handle(a, 0.0, "base")
    stripped = dataclasses.replace(seats[me], places=tuple(p for p in seats[me].places if p.node != lead))
    with pytest.raises(RemoteProtocolError, match="leader"):
        parts[me].handle(stripped, 0.0, "base")
    parts[lead].handle(a, 0.0, "base")
    with pytest.raises(RemoteProtocolError, match="members"):
        parts[lead].handle(dataclasses.replace(seats[lead], members=tuple(ids[:-1])), 0.0, "base")
    out = parts[lead].handle(seats[lead], 0.0, "base")
    assert sorted(m.recipient for m in out if isinstance(m, GroupKey)) == ids[1:]


@pytest.mark.parametrize("n", [1, 2, 7, 64, 513])
def test_every_seat_of_a_roster_proves_itself_and_no_other_position(n: int) -> None:
    from mpccsas import roster

    ids = [f"v{i:04d}" for i in range(n)]
    base = BaseStationMachine("base", RoundParams(), dummy_id="dummy")
    out = base.start_round(ids, Digraph.ring(ids) if n > 1 else Digraph.from_edges(ids, {}), 0.0)
    a = next(m for m in out if isinstance(m, Announce))
    seats = [m for m in out if isinstance(m, Seat)]
    assert len(seats) == a.n_contributors == n + (a.dummy is not None)
    for seat in seats:
        leaf = roster.leaf(seat.index, seat.node, roster.detail(seat.out, seat.ins))
        assert roster.root_from(leaf, seat.index, a.n_contributors, seat.path) == a.roster
        if a.n_contributors > 1:
            wrong = (seat.index + 1) % a.n_contributors
            assert roster.root_from(leaf, wrong, a.n_contributors, seat.path) != a.roster


def test_the_base_station_remembers_who_was_seated_after_a_newer_round_replaces_the_plan() -> None:
    """A superseded round's abort goes to its own contributors, not the new round's."""
    ids = ["a", "b", "c", "d"]
    base = BaseStationMachine("base", RoundParams(), dummy_id="dummy")
    first = base.start_round(ids[:3], Digraph.ring(ids[:3]), 0.0)
    r1 = next(m for m in first if isinstance(m, Announce)).round_id
    second = base.start_round(ids, Digraph.ring(ids), 0.1)
    (abort,) = [m for m in second if isinstance(m, Abort)]
    assert abort.round_id == r1
    assert base.seated(r1) == tuple(ids[:3]) and base.seated(r1 + 1) == tuple(ids)
    assert base.seated(r1 + 7) == ()
