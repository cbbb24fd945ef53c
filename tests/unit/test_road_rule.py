"""Bridge zones: the road decides who shares with whom, not the base station.

Every member recomputes the round's member list and its own out- and in-neighbours from the
bridge's signed radio graph of the announce's epoch and the announce's ``left_out`` list
(nodes/roles/topology.py ``RadioTruth``), so a base station that holds the genuine key can
choose nothing but that list, which is published and bounded.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from mpccsas.basestation import BaseStationMachine, RoundParams
from mpccsas.errors import CodecError
from mpccsas.graph import Digraph
from mpccsas.messages import Announce, MaskMode, Seat
from nodes.net.zone_config import GraphConfig, PolicyConfig
from nodes.roles.topology import RadioTruth, graph_hint, left_out_allowed, left_out_for, round_members_for

CFG = GraphConfig("bridge", out_degree=3, seed=5)
POLICY = PolicyConfig()
CARS = [f"car{i:02d}" for i in range(16)]
EPOCH = 40


def road(cars: list[str] = CARS, reach: int = 3) -> dict[str, list[str]]:
    """Cars on a line: each reaches the cars up to ``reach`` places ahead and behind."""
    return {v: [u for j, u in enumerate(cars) if u != v and abs(i - j) <= reach] for i, v in enumerate(cars)}


def truths(out: dict[str, list[str]], epochs: tuple[int, ...] = (EPOCH,)) -> dict[str, RadioTruth]:
    made = {}
    for v in CARS:
        t = RadioTruth(v)
        t.follow(CFG, POLICY)
        for e in epochs:
            t.add(e, out, CARS)
        made[v] = t
    return made


def announce(
    members: list[str], graph: Digraph, left_out: list[str], epoch: int = EPOCH
) -> tuple[Announce, dict[str, Seat]]:
    base = BaseStationMachine("base", RoundParams(mask=MaskMode.GROUP), dummy_id="dummy")
    out = base.start_round(members, graph, 0.0, epoch=epoch, left_out=left_out)
    (a,) = [m for m in out if isinstance(m, Announce)]
    return a, {m.node: m for m in out if isinstance(m, Seat)}


def honest(out: dict[str, list[str]], present: set[str]) -> tuple[Announce, dict[str, Seat]]:
    left, kept = left_out_for(set(CARS), present, out, POLICY)
    assert len(left) <= left_out_allowed(POLICY, len(CARS))
    members, graph = round_members_for(kept, CFG, POLICY, graph_hint(CFG, 1, EPOCH), out)
    return announce(members, graph, left)


def test_every_member_of_an_honest_round_recomputes_its_seat() -> None:
    out = road()
    booting = {CARS[5], CARS[11]}  # zone cars whose node has not checked in yet
    a, seats = honest(out, set(CARS) - booting)
    assert a.left_out == tuple(sorted(booting)) and a.n_members == len(CARS) - 2
    checks = truths(out)
    for v, seat in seats.items():
        if v != "dummy":
            assert checks[v].check(a, seat) is None, v


def test_a_closed_group_cut_from_the_road_is_refused() -> None:
    """Three neighbours, the rest declared left out (the issue's attack: round 1 over {X, Y, Z},
    round 2 over {X, Y} gives f_Z): more left out than the policy allows."""
    out = road()
    group = CARS[6:9]
    members, graph = round_members_for(group, CFG, POLICY, EPOCH, out)
    a, seats = announce(members, graph, [v for v in CARS if v not in group])
    checks = truths(out)
    assert {checks[v].check(a, seats[v]) for v in members} == {"left_out"}


def test_a_group_cut_without_saying_so_is_refused() -> None:
    """The same group with an empty left_out: the member list is not the road's."""
    out = road()
    group = CARS[6:12]
    members, graph = round_members_for(group, CFG, POLICY, EPOCH, out)
    a, seats = announce(members, graph, [])
    checks = truths(out)
    assert {checks[v].check(a, seats[v]) for v in members} == {"graph"}


def test_a_neighbourhood_cut_in_half_is_refused_by_the_member_whose_it_is() -> None:
    """Two left out (within the zone's 25 %), both neighbours of one car on a sparse road."""
    out = road(reach=1)
    victim = CARS[8]
    left = [CARS[7], CARS[9]]  # all its radio neighbours
    kept = [v for v in CARS if v not in left]
    members, graph = round_members_for(kept, CFG, POLICY, EPOCH, out)
    a, seats = announce(members, graph, left)
    if victim in seats:  # its only neighbours gone, the rule seats it out anyway (no in/out-neighbour)
        assert truths(out)[victim].check(a, seats[victim]) == "left_out"
    assert victim not in members


def test_edges_the_rule_does_not_give_are_refused() -> None:
    out = road()
    members, graph = round_members_for(CARS, CFG, POLICY, EPOCH, out)
    v = members[4]
    edited = Digraph.from_edges(members, {**graph.out, v: [u for u in out[v] if u not in graph.out[v]][:2]})
    a, seats = announce(members, edited, [])
    assert truths(out)[v].check(a, seats[v]) == "graph"


def test_an_old_epoch_is_refused_and_the_one_before_the_newest_is_not() -> None:
    out = road()
    checks = truths(out, epochs=(EPOCH, EPOCH + 1, EPOCH + 2))
    members, graph = round_members_for(CARS, CFG, POLICY, EPOCH, out)
    a, seats = announce(members, graph, [], epoch=EPOCH)
    assert checks[CARS[3]].check(a, seats[CARS[3]]) == "graph_stale"
    members, graph = round_members_for(CARS, CFG, POLICY, EPOCH + 1, out)
    a, seats = announce(members, graph, [], epoch=EPOCH + 1)
    assert checks[CARS[3]].check(a, seats[CARS[3]]) is None


def test_what_the_base_still_chooses_one_car_left_out_passes() -> None:
    """README: leaving out one checked-in car is within the bound, so two rounds one car apart
    are possible (member-set differencing: tests/unit/test_differencing.py)."""
    out = road()
    left = [CARS[10]]
    members, graph = round_members_for([v for v in CARS if v not in left], CFG, POLICY, EPOCH, out)
    a, seats = announce(members, graph, left)
    checks = truths(out)
    assert all(checks[v].check(a, seats[v]) is None for v in members)


def test_a_new_bridge_run_forgets_the_old_runs_graphs() -> None:
    t = RadioTruth(CARS[0])
    t.add(7, road(), CARS)
    t.reset()
    assert not t.knows(7)


def test_the_picks_follow_the_epoch_not_the_round_id() -> None:
    """So a base cannot draw round ids until the random picks suit it."""
    out = road(reach=5)
    rng = np.random.default_rng(0)
    graphs = {round_members_for(CARS, CFG, POLICY, graph_hint(CFG, int(rng.integers(1 << 40)), EPOCH), out)[1].out
              .__repr__() for _ in range(5)}  # fmt: skip
    assert len(graphs) == 1
    assert dataclasses.replace(CFG, topology="ring").topology == "ring" and graph_hint(
        dataclasses.replace(CFG, topology="ring"), 9, EPOCH) == 9  # fmt: skip


# ---------------------------------------------------------------- the announce's left_out on the wire


def test_left_out_round_trips_and_other_announces_keep_their_bytes() -> None:
    import msgpack

    from mpccsas import codec
    from tests.unit.test_codec_auth import announce as make

    a = make(left_out=("car01", "car07"))
    assert codec.decode_message(codec.encode_message(a, "base"))[1] == a
    assert b"lx" not in codec.encode_body(make())
    body = msgpack.unpackb(codec.encode_body(make()))
    for bad in ([], ["car07", "car01"], ["a"], ["base"], [1], "car01", ["x" * 65]):
        body["lx"] = bad
        with pytest.raises(CodecError, match=r"lx|left_out"):
            codec.decode_body(codec.Kind.ANNOUNCE, msgpack.packb(body))


def test_more_left_out_than_the_zone_allows_is_refused_even_far_from_a_member() -> None:
    """Five of sixteen (the zone allows 25 %: four), none of them near car00."""
    out = road()
    left = CARS[-5:]
    members, graph = round_members_for([v for v in CARS if v not in left], CFG, POLICY, EPOCH, out)
    a, seats = announce(members, graph, left)
    assert truths(out)[CARS[0]].check(a, seats[CARS[0]]) == "left_out"
    fewer = CARS[-4:]
    members, graph = round_members_for([v for v in CARS if v not in fewer], CFG, POLICY, EPOCH, out)
    a, seats = announce(members, graph, fewer)
    assert truths(out)[CARS[0]].check(a, seats[CARS[0]]) is None


def test_leaving_out_a_car_the_bridge_does_not_list_is_refused() -> None:
    out = road()
    members, graph = round_members_for(CARS, CFG, POLICY, EPOCH, out)
    a, seats = announce(members, graph, ["nobody"])
    assert truths(out)[CARS[3]].check(a, seats[CARS[3]]) == "graph"


def test_a_member_list_that_is_not_the_road_s_is_refused_even_where_a_member_s_edges_are() -> None:
    """One more car in the roster, far from car02, sharing with the far end of the road: car02's
    own edges are the rule's, but the member list (its count and digest) is not."""
    out = road()
    members, graph = round_members_for(CARS, CFG, POLICY, EPOCH, out)
    extra = "zz-stranger"
    edges = {**{v: list(graph.out[v]) for v in members}, extra: [CARS[-1]]}
    edges[CARS[-1]] = [*edges[CARS[-1]], extra]
    a, seats = announce([*members, extra], Digraph.from_edges([*members, extra], edges), [])
    v = CARS[2]
    assert sorted(seats[v].out) == sorted(graph.out[v])
    assert truths(out)[v].check(a, seats[v]) == "graph"
