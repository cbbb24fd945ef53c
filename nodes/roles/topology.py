"""The V2V graph a round uses, and who can take part: one place for the base station and the
vehicles, so a vehicle can recompute what an honest base station would announce.

For the configured topologies (ring, complete, random-out seeded by the round id) the graph is
a function of the member list and the round id alone, so each vehicle checks its own
out-neighbours in an announce against it (:func:`graph_check`): a base station that edits the
graph is refused. For the ``bridge`` topology the truth is the SUMO bridge's signed radio graph
of the announce's epoch (:class:`RadioTruth`): a vehicle shares only with cars the bridge says
it can hear.
"""

from __future__ import annotations

import numpy as np

from mpccsas.graph import Digraph
from mpccsas.messages import Announce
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
    # random-out: out_degree picks among all other members; bridge: the radio neighbours the
    # SUMO bridge published, at most out_degree of them (0: all). A fresh pick every round.
    rng = np.random.default_rng([cfg.seed, round_hint])
    known = set(members)
    out: dict[str, list[str]] = {}
    for v in members:
        if cfg.topology == "random-out":
            candidates = [u for u in members if u != v]
        else:
            candidates = [u for u in (bridge or {}).get(v, []) if u in known and u != v]
        if cfg.out_degree and len(candidates) > cfg.out_degree:
            candidates = [str(u) for u in rng.choice(candidates, size=cfg.out_degree, replace=False)]
        out[v] = candidates
    return Digraph.from_edges(members, out)


def graph_check(cfg: GraphConfig, me: str) -> GraphCheck | None:
    """For a configured topology, a check that ``me``'s out-neighbours in an announce are the
    ones the topology gives for its members and round (None for ``bridge``)."""
    if cfg.topology not in CONFIGURED:
        return None

    def check(a: Announce) -> str | None:
        expected = build_graph(list(a.members), cfg, a.round_id, None).out.get(me, ())
        return None if set(a.out_of(me)) == set(expected) else "graph"

    return check


def round_members_for(
    members: list[str], cfg: GraphConfig, policy: PolicyConfig, round_id: int, bridge: dict[str, list[str]] | None
) -> tuple[list[str], Digraph]:
    """Who an honest base station includes, and the graph: members with fewer than
    ``policy.min_out`` vehicle out-neighbours sit the round out (recomputed until none is left),
    and a round with fewer than ``policy.min_members`` has nobody (returns ``[]``)."""
    current = sorted(members)
    while True:
        graph = build_graph(current, cfg, round_id, bridge)
        keep = [v for v in current if len(graph.out.get(v, ())) >= policy.min_out]
        if keep == current:
            break
        current = keep
    if len(current) < policy.min_members:
        return [], graph
    return current, graph


class RadioTruth:
    """The bridge's signed radio graphs of the last KEEP_EPOCHS epochs, as one vehicle sees them."""

    def __init__(self, me: str) -> None:
        self.me = me
        self._out: dict[int, frozenset[str]] = {}

    def add(self, epoch: int, out: dict[str, list[str]]) -> None:
        self._out[epoch] = frozenset(out.get(self.me, ()))
        while len(self._out) > KEEP_EPOCHS:
            del self._out[min(self._out)]

    def knows(self, epoch: int) -> bool:
        return epoch in self._out

    def check(self, a: Announce) -> str | None:
        """``me``'s announced out-neighbours must be radio neighbours at the announce's epoch."""
        heard = self._out.get(a.epoch)
        if heard is None:
            return "graph_unknown"
        members = set(a.members)
        return None if all(t in heard for t in a.out_of(self.me) if t in members) else "graph"
