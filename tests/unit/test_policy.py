"""A vehicle's policy against a base station that cheats (mpccsas/policy.py), over the fake link.

Each cheat of the issue is tried on real machines and real bytes: the vehicle must send nothing
(no share leaves it), and say why only to its own shell (a Refused event).
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from mpccsas.basestation import BaseStationMachine, RoundParams
from mpccsas.emissions import TABLE_I, CallableCost
from mpccsas.events import Refused
from mpccsas.fakelink import FakeLink, make_keyrings
from mpccsas.graph import Digraph
from mpccsas.grid import SpeedGrid
from mpccsas.messages import Announce, Arithmetic, MaskMode, Nack, Seat, Share
from mpccsas.optimum import grid_optimum
from mpccsas.policy import Policy
from mpccsas.sharing import numpy_source
from mpccsas.vehicle import DummyMachine, VehicleMachine

SECRET = bytes(range(32))
GRID = SpeedGrid(5.0, 140.0, 28)
HONEST = RoundParams(grid=GRID, mask=MaskMode.GROUP_PERMUTED, cost_bound=1.0e6)
POLICY = Policy(zone="zone-0", grid=GRID, cost_bound=1.0e6, arithmetic=Arithmetic.RING, advice_kmh=(5.0, 140.0))
FLEET = [(f"{t}-1", TABLE_I[t]) for t in TABLE_I]
IDS = [v for v, _ in FLEET]


def build(params: RoundParams, policy: Policy = POLICY, fleet=FLEET):  # type: ignore[no-untyped-def]
    rng = np.random.default_rng(3)
    ids = [v for v, _ in fleet]
    krs = make_keyrings([*ids, "base", "dummy"], rng)
    parts = {v: VehicleMachine(v, "base", m, krs[v], numpy_source(rng), policy=policy)
             for v, m in fleet}  # fmt: skip
    parts["dummy"] = DummyMachine("dummy", "base", krs["dummy"])  # type: ignore[assignment]
    base = BaseStationMachine("base", params, dummy_id="dummy")
    return FakeLink(base, krs, parts), parts  # type: ignore[arg-type]


def start(base: BaseStationMachine, ids: list[str], graph: Digraph, epoch: int = 0) -> tuple[Announce, dict[str, Seat]]:
    out = base.start_round(ids, graph, 0.0, epoch=epoch)
    (a,) = [m for m in out if isinstance(m, Announce)]
    return a, {m.node: m for m in out if isinstance(m, Seat)}


def shares_sent(parts, announce: Announce, seats: dict[str, Seat]) -> dict[str, object]:  # type: ignore[no-untyped-def]
    """What each vehicle does with ``announce`` and its seat: its Refused reason, or the shares
    it sends."""
    out = {}
    for v in IDS:
        # the announce travels in the seat (the base station's one frame for the member)
        outputs = parts[v].handle(dataclasses.replace(seats[v], announce=announce), 0.0, "base")
        refused = [o for o in outputs if isinstance(o, Refused)]
        out[v] = refused[0].reason if refused else [o for o in outputs if isinstance(o, Share)]
    return out


def test_an_honest_round_passes_the_policy() -> None:
    link, _ = build(HONEST)
    outcome = link.run_round(IDS, Digraph.ring(IDS))
    assert not outcome.refused
    assert {a.grid_index for a in outcome.advice.values()} == {grid_optimum([m for _, m in FLEET], GRID)[0]}


@pytest.mark.parametrize(
    "cheat,reason",
    [
        ({"mask": MaskMode.AFFINE, "affine_a": 1.0, "affine_b": 0.0}, "mask"),  # the curve in clear
        ({"grid_m": 2, "grid_lo_kmh": 70.0, "grid_hi_kmh": 71.0}, "grid"),  # a two-point probe
        ({"cost_bound": 512.0}, "cost_bound"),  # bisecting f(s) on the bound
        ({"arithmetic": Arithmetic.REAL}, "arithmetic"),  # the paper's leaky splitting
    ],
)
def test_a_cheating_announce_is_refused_by_every_member(cheat: dict[str, object], reason: str) -> None:
    link, parts = build(HONEST)
    honest, seats = start(link.base, IDS, Digraph.ring(IDS))
    cheating = dataclasses.replace(honest, **cheat)  # type: ignore[arg-type]
    assert shares_sent(parts, cheating, seats) == dict.fromkeys(IDS, reason)


def test_a_one_member_round_is_refused() -> None:
    link, parts = build(HONEST)
    a, seats = start(link.base, IDS[:1], Digraph.from_edges(IDS[:1], {}))
    assert a.n_members == 1 and seats[IDS[0]].out == ("dummy",)
    assert parts[IDS[0]].handle(a, 0.0, "base") == []
    outputs = parts[IDS[0]].handle(seats[IDS[0]], 0.0, "base")
    assert outputs[0] == Refused(a.round_id, "members")
    # and one notice to the base station, the same whatever the reason: "I sit this one out"
    assert [type(o) for o in outputs[1:]] == [Nack] and outputs[1].recipient == "base"


def test_a_graph_where_every_member_shares_only_with_the_dummy_is_refused() -> None:
    link, parts = build(HONEST)
    sinks = Digraph.from_edges(IDS, {v: [] for v in IDS})  # the base attaches the dummy to every sink
    a, seats = start(link.base, IDS, sinks)
    assert all(seats[v].out == ("dummy",) for v in IDS)
    assert shares_sent(parts, a, seats) == dict.fromkeys(IDS, "out_neighbours")


def test_a_graph_the_members_source_does_not_confirm_is_refused() -> None:
    """The base edits the graph: the vehicle's own source of truth (here: the ring the zone's
    configuration implies) disagrees, so it refuses."""

    from nodes.net.zone_config import GraphConfig
    from nodes.roles.topology import graph_check

    checks = {v: graph_check(GraphConfig("ring"), v) for v in IDS}

    def ring_check(a: Announce, seat: Seat) -> str | None:
        check = checks[seat.node]
        assert check is not None
        return check(a, seat)

    link, parts = build(HONEST, dataclasses.replace(POLICY, graph_check=ring_check))
    edited = Digraph.from_edges(IDS, {v: [u for u in IDS if u != v][:1] for v in IDS})
    a, seats = start(link.base, IDS, edited)
    assert "graph" in shares_sent(parts, a, seats).values()
    outcome = link.run_round(IDS, Digraph.ring(IDS))
    assert not outcome.refused and outcome.decided is not None


def test_a_cost_above_the_bound_is_clipped_not_a_reason_to_sit_out() -> None:
    spiky = CallableCost("spiky", lambda s: np.where(s > 100, 5.0e6, 100.0 + s))
    fleet = [*FLEET[:2], ("spiky-1", spiky)]
    link, _ = build(HONEST, fleet=fleet)
    ids = [v for v, _ in fleet]
    outcome = link.run_round(ids, Digraph.ring(ids))
    assert outcome.decided is not None and set(outcome.advice) == set(ids)
    assert outcome.clipped == {"spiky-1": int(np.count_nonzero(GRID.speeds() > 100))}


def test_advice_outside_the_safe_band_is_never_adopted() -> None:
    band = dataclasses.replace(POLICY, advice_kmh=(80.0, 130.0))  # the group optimum (~69 km/h) is below it
    link, _ = build(HONEST, band)
    outcome = link.run_round(IDS, Digraph.ring(IDS))
    assert outcome.decided is not None and not outcome.advice
    assert {r.reason for r in outcome.refused.values()} == {"advice_band"}


def test_in_the_bridge_topology_a_vehicle_shares_only_with_cars_the_bridge_says_it_hears() -> None:
    from nodes.roles.topology import RadioTruth

    radio = RadioTruth(IDS[0])
    link, _ = build(HONEST)
    a, seats = start(link.base, IDS, Digraph.ring(IDS), epoch=7)
    seat = seats[IDS[0]]
    assert radio.check(a, seat) == "graph_unknown"  # no signed graph of epoch 7 yet
    pred = IDS[-1]  # its ring predecessor, which shares with it
    radio.add(7, {IDS[0]: [IDS[2]], pred: [IDS[0]]})  # the bridge: IDS[0] reaches only IDS[2], not its successor
    assert radio.check(a, seat) == "graph"
    radio.add(7, {IDS[0]: [IDS[1], IDS[2]]})  # it reaches its successor, but its predecessor does not reach it
    assert radio.check(a, seat) == "graph"
    radio.add(7, {IDS[0]: [IDS[1], IDS[2]], pred: [IDS[0]]})
    assert radio.check(a, seat) is None
    radio.add(8, {})
    assert radio.check(a, seat) is None  # the graph before the newest still counts
    radio.add(9, {})
    assert radio.check(a, seat) == "graph_stale"  # an older one does not: the base picks no old road


@pytest.mark.parametrize("topology", ["ring", "random-out", "complete"])
def test_every_honest_seat_passes_its_topology_check_and_an_edited_one_does_not(topology: str) -> None:
    """A member checks its seat's out-neighbours against the zone's topology by the roster
    places its seat proves, without the member list."""
    from nodes.net.zone_config import GraphConfig
    from nodes.roles.topology import build_graph, graph_check

    cfg = GraphConfig(topology, 3, 5)
    ids = sorted(f"v{i:02d}" for i in range(12))
    base = BaseStationMachine("base", HONEST, dummy_id="dummy")
    a, seats = start(base, ids, build_graph(ids, cfg, base.next_round_id, None))
    for v in ids:
        check = graph_check(cfg, v)
        assert check is not None and check(a, seats[v]) is None, v
    # the base swaps one member's out-neighbour for another member (with that one's real
    # place), or in a complete graph leaves one out
    victim, seat = ids[4], seats[ids[4]]
    strangers = [u for u in ids if u != victim and u not in seat.out]
    if strangers:
        place = next(p for s in seats.values() for p in s.places if p.node == strangers[0])
        edited = dataclasses.replace(seat, out=(strangers[0], *seat.out[1:]), places=(place, *seat.places[1:]))
    else:
        edited = dataclasses.replace(seat, out=seat.out[1:])
    check = graph_check(cfg, victim)
    assert check is not None and check(a, edited) == "graph"
