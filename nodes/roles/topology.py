"""The V2V graph a round uses, and who can take part: one place for the base station and the
vehicles, so a vehicle can recompute what an honest base station would announce.

For the configured topologies (ring, complete, random-out seeded by the round id) a member's
out- and in-neighbours are a function of its roster index, the member count and the round id
alone, so each vehicle checks both lists of its seat against it (:func:`graph_check`), by the
roster places its seat proves: a base station that edits the graph, or empties a member's
in-neighbours so that its aggregate is its kept share alone, is refused. For the ``bridge``
topology the truth is the SUMO bridge's signed radio graph of the announce's epoch
(:class:`RadioTruth`), which must be the newest the vehicle holds or the one before: a vehicle
shares only with cars the bridge says it can hear, and takes shares only from cars that hear
it.
"""

from __future__ import annotations

from collections import Counter

import numpy as np

from mpccsas.graph import Digraph
from mpccsas.messages import Announce, Seat
from mpccsas.policy import GraphCheck
from nodes.net.zone_config import GraphConfig, PolicyConfig

CONFIGURED = ("ring", "complete", "random-out")
KEEP_EPOCHS = 64


def build_graph(members: list[str], cfg: GraphConfig, round_hint: int, bridge: dict[str, list[str]] | None) -> Digraph:
    """The graph snapshot a round uses over ``members`` (sorted ids)."""
    if cfg.topology == "ring":
        return Digraph.ring(members)
    if cfg.topology == "complete":
        return Digraph.from_edges(members, {v: [u for u in members if u != v] for v in members})
    if cfg.topology == "random-out":
        n = len(members)
        return Digraph.from_edges(
            members, {v: [members[j] for j in random_out(cfg.seed, round_hint, i, n, cfg.out_degree)]
                      for i, v in enumerate(members)},
        )  # fmt: skip
    # bridge: the radio neighbours the SUMO bridge published, at most out_degree of them (0:
    # all). A fresh pick every round.
    rng = np.random.default_rng([cfg.seed, round_hint])
    known = set(members)
    out: dict[str, list[str]] = {}
    for v in members:
        candidates = [u for u in (bridge or {}).get(v, []) if u in known and u != v]
        if cfg.out_degree and len(candidates) > cfg.out_degree:
            candidates = [str(u) for u in rng.choice(candidates, size=cfg.out_degree, replace=False)]
        out[v] = candidates
    return Digraph.from_edges(members, out)


def random_out(seed: int, round_id: int, index: int, n: int, degree: int) -> list[int]:
    """The roster indices member ``index`` of ``n`` shares with in a random-out round: ``degree``
    distinct others (all if fewer), drawn from (seed, round, index) alone, so the member can
    check its seat without the member list."""
    k = min(degree, n - 1)
    if k <= 0:
        return []
    picks = np.random.default_rng([seed, round_id, index]).choice(n - 1, size=k, replace=False)
    return sorted(int(j) + (1 if j >= index else 0) for j in picks)


def random_in(seed: int, round_id: int, index: int, n: int, degree: int) -> list[int]:
    """The roster indices that share with member ``index`` of ``n`` in a random-out round (each
    member's :func:`random_out` recomputed: n draws)."""
    return [j for j in range(n) if j != index and index in random_out(seed, round_id, j, n, degree)]


def graph_check(cfg: GraphConfig, me: str) -> GraphCheck | None:
    """For a configured topology, a check that the out- and in-neighbours of ``me``'s seat are
    the roster places the topology gives for its index, the member count and the round (None
    for ``bridge``). The places are Merkle-proved against the announce (vehicle.seat_problem),
    and the dummy is never an in-neighbour there."""
    if cfg.topology not in CONFIGURED:
        return None

    def check(a: Announce, seat: Seat) -> str | None:
        n, i = a.n_members, seat.index
        if cfg.topology == "ring":
            outs = [(i + 1) % n] if n > 1 else []
            ins = [(i - 1) % n] if n > 1 else []
        elif cfg.topology == "complete":
            outs = ins = [j for j in range(n) if j != i]
        else:
            outs = random_out(cfg.seed, a.round_id, i, n, cfg.out_degree)
            ins = random_in(cfg.seed, a.round_id, i, n, cfg.out_degree)
        places = {p.node: p.index for p in seat.places}
        got_out = sorted(places.get(t, -1) for t in seat.out if t != a.dummy)
        got_in = sorted(places.get(t, -1) for t in seat.ins)
        return None if (got_out, got_in) == (sorted(outs), sorted(ins)) and i < n else "graph"

    return check


def round_members_for(
    members: list[str], cfg: GraphConfig, policy: PolicyConfig, round_id: int, bridge: dict[str, list[str]] | None
) -> tuple[list[str], Digraph]:
    """Who an honest base station includes, and the graph: members with fewer than
    ``policy.min_out`` vehicle out-neighbours or ``policy.min_in`` in-neighbours sit the round
    out (recomputed until none is left), and a round with fewer than ``policy.min_members`` has
    nobody (returns ``[]``)."""
    current = sorted(members)
    while True:
        graph = build_graph(current, cfg, round_id, bridge)
        heard = Counter(t for v in current for t in graph.out.get(v, ()))
        keep = [v for v in current if len(graph.out.get(v, ())) >= policy.min_out and heard[v] >= policy.min_in]
        if keep == current:
            break
        current = keep
    if len(current) < policy.min_members:
        return [], graph
    return current, graph


class RadioTruth:
    """The bridge's signed radio graphs of the last KEEP_EPOCHS epochs, as one vehicle sees them:
    whom it can reach, and who can reach it."""

    def __init__(self, me: str) -> None:
        self.me = me
        self._out: dict[int, frozenset[str]] = {}
        self._in: dict[int, frozenset[str]] = {}

    def add(self, epoch: int, out: dict[str, list[str]]) -> None:
        self._out[epoch] = frozenset(out.get(self.me, ()))
        self._in[epoch] = frozenset(v for v, targets in out.items() if self.me in targets)
        while len(self._out) > KEEP_EPOCHS:
            oldest = min(self._out)
            del self._out[oldest], self._in[oldest]

    def knows(self, epoch: int) -> bool:
        return epoch in self._out

    def check(self, a: Announce, seat: Seat) -> str | None:
        """``me``'s seated out-neighbours must be cars it reaches, and its in-neighbours cars
        that reach it, at the announce's epoch, which must be the newest graph we hold or the
        one before (a base station must not pick an old road to cut a group from)."""
        heard = self._out.get(a.epoch)
        if heard is None:
            return "graph_unknown"
        recent = sorted(self._out)[-2:]
        if a.epoch not in recent:
            return "graph_stale"
        if not all(t in heard for t in seat.out if t != a.dummy):
            return "graph"
        return None if all(v in self._in[a.epoch] for v in seat.ins) else "graph"
