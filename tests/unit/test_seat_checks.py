"""What a member checks in its seat, its shares and its group key before it relies on them, and
how the base station names who stalled a round (issue: a cheating base station cannot pick whom
a member shares with). Seats here are forged with the genuine base station's machinery (so
every Merkle path proves itself), as a cheating base station holding the real key would.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from mpccsas import notice, roster
from mpccsas.basestation import BaseStationMachine, RoundParams, seats
from mpccsas.emissions import TABLE_I
from mpccsas.errors import CodecError, RemoteProtocolError
from mpccsas.events import Refused
from mpccsas.fakelink import FakeLink, make_keyrings
from mpccsas.graph import Digraph
from mpccsas.grid import SpeedGrid
from mpccsas.messages import Aggregate, Announce, GroupKey, MaskMode, Nack, Seat, Share
from mpccsas.policy import Policy
from mpccsas.sharing import numpy_source
from mpccsas.vehicle import DummyMachine, VehicleMachine, seat_problem

GRID = SpeedGrid(5.0, 140.0, 12)
FLEET = [(f"{t}-1", TABLE_I[t]) for t in TABLE_I]
IDS = [v for v, _ in FLEET]
ROLES = {**dict.fromkeys(IDS, "vehicle"), "base": "base", "dummy": "dummy", "bridge": "bridge"}


def _params(mask: MaskMode = MaskMode.GROUP) -> RoundParams:
    return RoundParams(grid=GRID, mask=mask)


def build(mask: MaskMode = MaskMode.GROUP, policy: Policy | None = None, machine=VehicleMachine):  # type: ignore[no-untyped-def]
    rng = np.random.default_rng(5)
    krs = make_keyrings([*IDS, "base", "dummy"], rng)
    policy = policy or Policy(role_of=ROLES.get, masks=frozenset(MaskMode))
    parts = {v: machine(v, "base", m, krs[v], numpy_source(rng), policy=policy) for v, m in FLEET}
    parts["dummy"] = DummyMachine("dummy", "base", krs["dummy"])
    base = BaseStationMachine("base", _params(mask), dummy_id="dummy")
    return FakeLink(base, krs, parts), base, parts


def forge(
    honest: Announce, order: list[str], out: dict[str, tuple[str, ...]], dummy: str | None = None,
    **changes: object,
) -> tuple[Announce, dict[str, Seat]]:  # fmt: skip
    """A roster in any order the cheat likes, with every seat proving itself against it."""
    root, made = seats(tuple(order), out, dummy, honest.round_id, honest.mask is not MaskMode.AFFINE)
    a = dataclasses.replace(
        honest, roster=root, n_members=len(order), n_contributors=len(order) + (dummy is not None), dummy=dummy,
        leader=order[0], members_digest=roster.members_digest(order), **changes,
    )  # fmt: skip
    return a, {s.node: dataclasses.replace(s, announce=a) for s in made}


def honest_announce(base: BaseStationMachine) -> Announce:
    out = base.start_round(IDS, Digraph.ring(IDS), 0.0)
    (a,) = [m for m in out if isinstance(m, Announce)]
    return a


def ring(order: list[str]) -> dict[str, tuple[str, ...]]:
    return {v: (order[(i + 1) % len(order)],) for i, v in enumerate(order)}


def outcome_of(machine: VehicleMachine, seat: Seat) -> str:
    """What a member does with a forged seat: a protocol error, a refusal, or it shares."""
    try:
        outputs = machine.handle(seat, 0.0, "base")
    except RemoteProtocolError as exc:
        return f"error: {exc}"
    refused = [o.reason for o in outputs if isinstance(o, Refused)]
    if refused:
        assert not [o for o in outputs if isinstance(o, (Share, GroupKey, Aggregate))]
        return f"refused: {refused[0]}"
    return "shares" if any(isinstance(o, (Share, GroupKey, Aggregate)) for o in outputs) else "waits"


X, Y = IDS[2], IDS[3]


@pytest.mark.parametrize(
    "name,order,seat_of,expect",
    [
        # the one-round attack: X's ring successor is the base's own place, X hears no one
        ("the base as out-neighbour", ["base", Y, X], X, "the base station is named"),
        ("the base as in-neighbour", [Y, X, "base"], X, "the base station is named"),
        ("the base as leader", ["base", X, Y], X, "the base station is named"),
        ("ids not ascending", [Y, X, IDS[4]], X, "do not ascend"),
        ("a leader that is not the smallest id", [Y, IDS[4], X], IDS[4], "do not ascend"),
    ],
)
def test_a_forged_roster_is_refused_at_the_seat(name: str, order: list[str], seat_of: str, expect: str) -> None:
    _, base, parts = build()
    _a, forged = forge(honest_announce(base), order, ring(order))
    assert expect in outcome_of(parts[seat_of], forged[seat_of]), name


def test_an_in_neighbour_without_a_proved_place_is_a_seat_error() -> None:
    _, base, _parts = build()
    order = sorted(IDS[:4])
    a, forged = forge(honest_announce(base), order, ring(order))
    seat = forged[order[1]]
    (pred,) = seat.ins
    stripped = dataclasses.replace(seat, places=tuple(p for p in seat.places if p.node != pred))
    assert seat_problem(a, seat, order[1]) is None
    assert seat_problem(a, stripped, order[1]) == "an in-neighbour has no place in the roster"


def test_a_vehicle_seated_past_the_member_count_is_a_seat_error() -> None:
    """A roster of four vehicles announced as three members and a dummy: the fourth vehicle
    sits in the dummy's place, where no member is counted."""
    _, base, _parts = build()
    order = sorted(IDS[:4])
    a, forged = forge(honest_announce(base), order, ring(order))
    lied = dataclasses.replace(a, n_members=3, n_contributors=4, dummy="dummy",
                               members_digest=roster.members_digest(order[:3]))  # fmt: skip
    z = order[2]  # its ring successor is the vehicle at index 3
    assert seat_problem(lied, dataclasses.replace(forged[z], announce=lied), z) == (
        "a member's place is outside the member count, or shared"
    )


def test_with_no_policy_at_all_a_member_that_hears_no_one_still_refuses() -> None:
    rng = np.random.default_rng(2)
    krs = make_keyrings([*IDS, "base", "dummy"], rng)
    bare = VehicleMachine(IDS[0], "base", dict(FLEET)[IDS[0]], krs[IDS[0]], numpy_source(rng), policy=None)
    _, base, _parts = build()
    order = [IDS[0], X, Y]
    _a, forged = forge(honest_announce(base), order, {IDS[0]: (X,), X: (Y,), Y: (X,)})
    assert outcome_of(bare, forged[IDS[0]]) == "refused: in_neighbours"


def test_a_share_that_came_before_the_key_is_checked_against_it_when_it_comes() -> None:
    """A member still waiting for the key takes shares and checks each one's key confirmation
    once the key is in: one sealed under another key is dropped, not summed."""
    link, _base, parts = build()
    leader = min(IDS)
    rng = np.random.default_rng(9)
    parts[leader] = SplittingLeader(leader, "base", dict(FLEET)[leader], link.keyrings[leader], numpy_source(rng),
                                    policy=Policy(role_of=ROLES.get))  # fmt: skip
    victim = IDS[3]  # the splitting leader gives it the other key
    held: list[GroupKey] = []

    def hold(to: str, m: object) -> bool:
        if isinstance(m, GroupKey) and to == victim and not held:
            held.append(m)
            return True
        return False

    link.drop = hold
    outcome = link.run_round(IDS, _complete())
    assert held and outcome.decided is None
    mismatched = [r for r in outcome.rejected if r.reason == "share under another group key than ours"]
    assert mismatched and all(r.round_id != -1 for r in mismatched)


def test_emptied_in_neighbours_are_refused_whatever_the_policy() -> None:
    """X shares with Y and hears no one: its aggregate would be its kept share, and kept + the
    share Y gets = X's masked curve. Refused even by a vehicle with no policy of its own."""
    _, base, parts = build(policy=Policy(masks=frozenset(MaskMode)))
    order = [IDS[0], X, Y]
    _a, forged = forge(honest_announce(base), order, {IDS[0]: (X,), X: (Y,), Y: (X,)})
    assert forged[X].ins == (IDS[0], Y) and forged[IDS[0]].ins == ()
    assert outcome_of(parts[IDS[0]], forged[IDS[0]]) == "refused: in_neighbours"


def test_an_undeclared_dummy_or_a_stranger_in_the_roster_is_refused_by_identity() -> None:
    _, base, _parts = build(mask=MaskMode.AFFINE)
    honest = honest_announce(base)
    for stranger in ("dummy", "bridge", "nobody"):  # a dummy as a member, an observer, an id no CA signed
        order = sorted([X, Y, stranger])
        _a, forged = forge(honest, order, ring(order))
        _, _, fresh = build(mask=MaskMode.AFFINE)
        assert outcome_of(fresh[X], forged[X]) == "refused: identity", stranger


def test_a_declared_dummy_that_is_not_a_certified_dummy_is_refused() -> None:
    """The announce may name any id as its dummy: a member shares with it only if its
    certificate says ``dummy`` (here the bridge's, an observer of the road)."""
    _, base, _parts = build(mask=MaskMode.AFFINE)
    order = [X, Y, IDS[4]]
    out = {X: (Y, "bridge"), Y: (IDS[4],), IDS[4]: (X,)}
    _a, forged = forge(honest_announce(base), order, out, dummy="bridge")
    _, _, fresh = build(mask=MaskMode.AFFINE)
    assert outcome_of(fresh[X], forged[X]) == "refused: identity"
    _a, forged = forge(honest_announce(base), order, {**out, X: (Y, "dummy")}, dummy="dummy")
    _, _, fresh = build(mask=MaskMode.AFFINE)
    assert outcome_of(fresh[X], forged[X]) == "shares"


def test_a_zone_can_ask_for_more_in_neighbours() -> None:
    """``[policy] min_in = 2``: a ring member (one in-neighbour) refuses; a complete graph's does not."""
    strict = Policy(role_of=ROLES.get, masks=frozenset(MaskMode), min_in=2)
    _, base, parts = build(MaskMode.AFFINE, policy=strict)
    out = base.start_round(IDS, Digraph.ring(IDS), 0.0)
    seat = next(m for m in out if isinstance(m, Seat) and m.node == X)
    assert outcome_of(parts[X], seat) == "refused: in_neighbours"
    _, base, parts = build(MaskMode.AFFINE, policy=strict)
    out = base.start_round(IDS, _complete(), 0.0)
    seat = next(m for m in out if isinstance(m, Seat) and m.node == X)
    assert outcome_of(parts[X], seat) == "shares"


def test_the_declared_dummy_is_a_sink_only() -> None:
    _, base, _parts = build()
    honest = honest_announce(base)
    order = [X, Y, IDS[4]]
    out = {X: (Y, "dummy"), Y: (IDS[4],), IDS[4]: (X,)}
    a, forged = forge(honest, order, out, dummy="dummy")
    assert seat_problem(a, forged[X], X) is None  # the dummy as one more out-neighbour: fine
    bad = {X: (Y,), Y: (IDS[4],), IDS[4]: (X,), "dummy": (X,)}  # the dummy as someone's in-neighbour
    a, forged = forge(honest, order, bad, dummy="dummy")
    assert seat_problem(a, forged[X], X) == "the dummy is named as a member"


def test_the_leader_checks_its_member_list() -> None:
    """One more id in the leader's list would hand that node the group key."""
    _, base, _parts = build()
    honest = honest_announce(base)
    order = sorted(IDS[:3])
    a, forged = forge(honest, order, ring(order))
    lead = forged[order[0]]
    assert seat_problem(a, lead, order[0]) is None
    longer = (*order, "zz-extra")
    a2 = dataclasses.replace(a, members_digest=roster.members_digest(longer))
    assert "does not list" in (seat_problem(a2, dataclasses.replace(lead, members=longer, announce=a2), order[0]) or "")
    shuffled = (order[0], order[2], order[1])
    a3 = dataclasses.replace(a, members_digest=roster.members_digest(shuffled))
    assert "does not list" in (
        seat_problem(a3, dataclasses.replace(lead, members=shuffled, announce=a3), order[0]) or ""
    )


class SplittingLeader(VehicleMachine):
    """A leader that seals one group key to some members and another to the rest."""

    def _start(self, r):  # type: ignore[no-untyped-def]
        out = super()._start(r)
        keys = {}
        for i, o in enumerate(out):
            if isinstance(o, GroupKey) and o.recipient in (IDS[3], IDS[4]):
                key = keys.setdefault("other", bytes(range(1, 33)))
                from mpccsas.binding import Binding

                bound = Binding("groupkey", self._sealer.zone, o.round_id, self.node_id, o.recipient, r.digest)
                forged = GroupKey(o.round_id, self.node_id, o.recipient, self._sealer.seal(bound, key))
                r.sent[o.recipient] = [forged]
                out[i] = forged
        return out


def _complete() -> Digraph:
    return Digraph.from_edges(IDS, {v: [u for u in IDS if u != v] for v in IDS})


def test_a_leader_that_splits_the_key_gets_no_round_and_is_blamed() -> None:
    """Before, the members adopted different speeds and the round counted ok. The key
    confirmation in every share makes the two camps refuse each other's shares; their notices
    name the leader, and only it."""
    link, base, parts = build()
    leader = min(IDS)
    rng = np.random.default_rng(9)
    krs = link.keyrings
    parts[leader] = SplittingLeader(leader, "base", dict(FLEET)[leader], krs[leader], numpy_source(rng),
                                    policy=Policy(role_of=ROLES.get))  # fmt: skip
    outcome = link.run_round(IDS, _complete())
    assert outcome.decided is None and not outcome.advice
    assert any("another group key" in r.reason for r in outcome.rejected), outcome.rejected
    assert base.suspects() == (leader,)


def test_a_leader_that_withholds_the_key_from_one_member_is_blamed_not_its_victim() -> None:
    link, base, _parts = build()
    leader, victim = min(IDS), IDS[3]
    link.drop = lambda to, m: isinstance(m, GroupKey) and to == victim
    outcome = link.run_round(IDS, Digraph.ring(IDS))
    assert outcome.decided is None
    assert base.suspects() == (leader,)


def test_two_lost_aggregates_name_those_two_members_only() -> None:
    """Before, on a complete graph, every other member was the "common in-neighbour" of the
    two and was named: two drops excluded the whole zone but the two."""
    link, base, _ = build()
    lost = {IDS[1], IDS[4]}
    link.drop = lambda to, m: isinstance(m, Aggregate) and m.sender in lost
    outcome = link.run_round(IDS, _complete())
    assert outcome.decided is None
    assert set(base.suspects()) == lost


def test_the_peer_most_missing_aggregates_lead_to_is_named_not_every_suspect() -> None:
    """A withholder two members wait for, and elsewhere one aggregate lost on the way: the
    withholder (two missing aggregates lead to it) is named, the unlucky member (one) is not."""
    link, base, _ = build()
    withholder, lost = IDS[1], IDS[4]
    out = {v: [IDS[(i + 1) % len(IDS)]] for i, v in enumerate(IDS)}
    out[withholder] = [IDS[2], IDS[3]]
    link.drop = lambda _to, m: (
        (isinstance(m, Share) and m.sender == withholder) or (isinstance(m, Aggregate) and m.sender == lost)
    )
    outcome = link.run_round(IDS, Digraph.from_edges(IDS, out))
    assert outcome.decided is None
    assert base.suspects() == (withholder,)


def test_a_member_that_sat_out_is_not_named_even_where_a_notice_names_it() -> None:
    link, base, _parts = build()
    out = base.start_round(IDS, Digraph.ring(IDS), 0.0)
    (a,) = [m for m in out if isinstance(m, Announce)]
    from mpccsas import codec
    from mpccsas.binding import Binding

    def notice_from(v: str, n: notice.Notice) -> Nack:
        kr = link.keyrings[v]
        bound = Binding("nack", kr.zone, a.round_id, v, "base", codec.announce_digest(a))
        return Nack(a.round_id, v, "base", kr.seal(bound, n.encode()))

    succ = IDS[(IDS.index(X) + 1) % len(IDS)]
    assert base.handle(notice_from(succ, notice.Notice((X,))), 0.0, succ) == []  # it waits for X's share
    assert any(
        getattr(o, "reason", "").startswith("sat out") for o in base.handle(notice_from(X, notice.Notice()), 0.0, X)
    )
    assert X not in base.suspects() and succ not in base.suspects()


def test_the_dummy_is_never_named() -> None:
    """It is the base station's own service: its lost aggregate names nobody."""
    link, base, _ = build(MaskMode.AFFINE, Policy(role_of=ROLES.get, masks=frozenset(MaskMode), min_out=0))
    sinks = {v: [IDS[(i + 1) % len(IDS)]] for i, v in enumerate(IDS)}
    sinks[IDS[2]] = []  # a sink: the base seats the dummy as its out-neighbour
    sinks[IDS[1]] = [IDS[2], IDS[3]]  # (and its successor still hears someone)
    link.drop = lambda _to, m: isinstance(m, Aggregate) and m.sender == "dummy"
    outcome = link.run_round(IDS, Digraph.from_edges(IDS, sinks))
    assert outcome.decided is None and base.plan is not None and base.plan.dummy == "dummy"
    assert base.missing() == ("dummy",) and base.suspects() == ()


def test_a_member_that_sits_out_by_policy_aborts_the_round_at_once_and_is_never_blamed() -> None:
    link, base, parts = build()
    strict = Policy(role_of=ROLES.get, grid=SpeedGrid(5.0, 140.0, 99))  # not the zone's grid: it refuses
    rng = np.random.default_rng(1)
    parts[X] = VehicleMachine(X, "base", dict(FLEET)[X], link.keyrings[X], numpy_source(rng), policy=strict)
    outcome = link.run_round(IDS, Digraph.ring(IDS), now=0.0)
    assert [f.reason for f in outcome.failed if f.reason.startswith("sat out")] == [f"sat out: {X}"]
    assert outcome.ended_at < 0.1  # at once, not at the 2 s deadline
    assert base.sat_out() == (X,) and X not in base.suspects()


def test_a_notice_from_a_stranger_or_about_a_stranger_is_rejected() -> None:
    link, base, parts = build()
    out = base.start_round(IDS, Digraph.ring(IDS), 0.0)
    (a,) = [m for m in out if isinstance(m, Announce)]
    seat = next(m for m in out if isinstance(m, Seat) and m.node == X)
    parts[X].handle(seat, 0.0, "base")
    from mpccsas import codec
    from mpccsas.binding import Binding

    kr = link.keyrings[X]
    bound = Binding("nack", kr.zone, a.round_id, X, "base", codec.announce_digest(a))
    about_stranger = Nack(a.round_id, X, "base", kr.seal(bound, notice.Notice(("nobody",)).encode()))
    with pytest.raises(RemoteProtocolError, match="not a member"):
        base.handle(about_stranger, 0.0, X)
    wrong_round = dataclasses.replace(bound, announce=b"\1" * 32)
    forged = Nack(a.round_id, X, "base", kr.seal(wrong_round, notice.Notice().encode()))
    with pytest.raises(RemoteProtocolError, match="notice rejected"):
        base.handle(forged, 0.0, X)
    assert base.in_progress()


@given(st.lists(st.from_regex(r"[A-Za-z0-9_.\-]{1,64}", fullmatch=True), max_size=8, unique=True), st.booleans())
def test_a_notice_round_trips(ids: list[str], key: bool) -> None:
    sent = notice.Notice(tuple(ids), key)
    assert notice.decode(sent.encode()) == sent
    assert sent.sits_out == (not ids and not key)


@given(st.binary(max_size=80))
def test_any_other_bytes_are_a_codec_error_or_a_valid_notice(data: bytes) -> None:
    try:
        got = notice.decode(data)
    except CodecError:
        return
    assert notice.decode(got.encode()) == got


@pytest.mark.parametrize(
    "payload",
    [b"", b"\x02", b"\x01", b"\x01\x00", b"\x01\x02\x01a", b"\x01\x00\x01a\x01a", b"\x01\x00\x05ab", b"\x01\x00\x01*"],
)
def test_a_notice_that_says_nothing_twice_or_badly_is_a_codec_error(payload: bytes) -> None:
    """Waiting for nobody (a second encoding of "sits out"), an unknown flag, one id twice,
    a truncated or invalid id."""
    with pytest.raises(CodecError, match="notice"):
        notice.decode(payload)


@pytest.mark.parametrize("topology", ["ring", "random-out", "complete"])
def test_in_neighbours_the_topology_does_not_give_are_refused(topology: str) -> None:
    """The same seat with one in-neighbour swapped for another member (with that member's real
    place), or one left out: the configured topology's check refuses it."""
    from nodes.net.zone_config import GraphConfig
    from nodes.roles.topology import build_graph, graph_check

    cfg = GraphConfig(topology, 2, 5)
    ids = sorted(f"v{i:02d}" for i in range(10))
    base = BaseStationMachine("base", _params(), dummy_id="dummy")
    out = base.start_round(ids, build_graph(ids, cfg, base.next_round_id, None), 0.0)
    (a,) = [m for m in out if isinstance(m, Announce)]
    seats_by = {m.node: m for m in out if isinstance(m, Seat)}
    victim = ids[4]
    seat, check = seats_by[victim], graph_check(cfg, victim)
    assert check is not None and check(a, seat) is None
    strangers = [u for u in ids if u != victim and u not in seat.ins]
    if strangers:
        place = next(p for s in seats_by.values() for p in s.places if p.node == strangers[0])
        edited = dataclasses.replace(seat, ins=(strangers[0], *seat.ins[1:]), places=(*seat.places, place))
    else:
        edited = dataclasses.replace(seat, ins=seat.ins[1:])
    assert check(a, edited) == "graph"
