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

import functools
import math
from collections import Counter
from dataclasses import dataclass

import numpy as np

from mpccsas import roster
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
    # all), a fresh pick every epoch; then every car that a radio neighbour could reach but
    # none picked gets one of them (so it has an in-neighbour, and its policy takes part).
    # Every member recomputes this each round (nodes/roles/topology.py RadioTruth): one draw of
    # random keys for every candidate edge, each car keeping its out_degree lowest, costs a
    # fraction of a numpy call per car.
    rng = np.random.default_rng([cfg.seed, round_hint])
    known = set(members)
    reach = {v: [u for u in (bridge or {}).get(v, []) if u in known and u != v] for v in members}
    keys = rng.random(sum(len(c) for c in reach.values()) + len(members)).tolist()
    out: dict[str, list[str]] = {}
    pos = 0
    for v in members:
        candidates = reach[v]
        k = len(candidates)
        if cfg.out_degree and k > cfg.out_degree:
            mine = keys[pos : pos + k]
            ranked = sorted(range(k), key=mine.__getitem__)[: cfg.out_degree]
            out[v] = [candidates[j] for j in sorted(ranked)]
        else:
            out[v] = list(candidates)
        pos += k
    picked = {t for targets in out.values() for t in targets}
    heard_by: dict[str, list[str]] = {v: [] for v in members}
    for u in members:
        for t in reach[u]:
            heard_by[t].append(u)
    for v in members:
        if v not in picked and heard_by[v]:
            senders = heard_by[v]
            out[senders[int(keys[pos] * len(senders))]].append(v)
        pos += 1
    return Digraph.from_edges(members, out)


@functools.lru_cache(maxsize=8)
def _cycle(seed: int, round_id: int, n: int) -> tuple[int, ...]:
    """Each roster index's successor on the round's random cycle through all n members."""
    order = np.random.default_rng([seed, round_id, n]).permutation(n).tolist()
    succ = [0] * n
    for k, i in enumerate(order):
        succ[i] = order[(k + 1) % n]
    return tuple(succ)


def random_out(seed: int, round_id: int, index: int, n: int, degree: int) -> list[int]:
    """The roster indices member ``index`` of ``n`` shares with in a random-out round: its
    successor on a random cycle through every member (so each member has an in-neighbour too)
    and ``degree - 1`` distinct others (all if fewer), drawn from (seed, round, index) alone, so
    the member can check its seat without the member list."""
    k = min(degree, n - 1)
    if k <= 0:
        return []
    succ = _cycle(seed, round_id, n)[index]
    others = [j for j in range(n) if j not in (index, succ)]
    picks = np.random.default_rng([seed, round_id, index]).choice(len(others), size=k - 1, replace=False)
    return sorted([succ, *(others[int(j)] for j in picks)])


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


def left_out_allowed(policy: PolicyConfig, participants: int) -> int:
    """How many of an epoch's ``participants`` an announce may leave out (at least one)."""
    return max(1, math.floor(policy.max_left_out * participants))


def graph_hint(cfg: GraphConfig, round_id: int, epoch: int) -> int:
    """What seeds a round's random picks: the bridge's epoch in the bridge topology (so the base
    cannot draw round ids until the picks suit it; a re-run in one epoch has the same graph),
    else the round id (ring, complete and random-out, which members recompute from it)."""
    return epoch if cfg.topology == "bridge" else round_id


def left_out_for(
    participants: set[str], present: set[str], out: dict[str, list[str]], policy: PolicyConfig
) -> tuple[list[str], list[str]]:
    """What an honest base station leaves out of a bridge round: the participants not
    ``present`` and, until none is left, every present car more than half of whose radio
    neighbours are left out (it would refuse: :meth:`RadioTruth.check`). Returns (left out,
    present); the caller refuses a round whose list is longer than :func:`left_out_allowed`."""
    heard_by: dict[str, set[str]] = {v: set() for v in participants}
    for v, targets in out.items():
        for t in targets:
            if t in heard_by:
                heard_by[t].add(v)
    near = {v: (set(out.get(v, ())) | heard_by[v]) & participants for v in participants}
    keep = set(present) & participants
    while True:
        left = participants - keep
        refusing = {v for v in keep if len(left & near[v]) > max(1, len(near[v]) // 2)}
        if not refusing:
            return sorted(left), sorted(keep)
        keep -= refusing


@dataclass(frozen=True, slots=True)
class _View:
    """One epoch of the bridge's signed radio graph: the zone's participants and who reaches whom."""

    members: tuple[str, ...]
    out: dict[str, list[str]]


class RadioTruth:
    """The bridge's signed radio graphs of the last KEEP_EPOCHS epochs, as one vehicle sees them.

    With the zone's ``[graph]`` and ``[policy]`` (:meth:`follow`), a seat must be exactly what
    the public rule gives: the members are the epoch's participants less the announce's
    ``left_out`` (bounded: :func:`left_out_allowed`, and at most half of our own radio
    neighbours) less those the policy seats out (:func:`round_members_for`), and every
    member's out- and in-neighbours are :func:`build_graph`'s over them, seeded by the epoch.
    The vehicle recomputes the member list (its digest, count and leader), its own index and
    both its neighbour lists, so the base chooses nothing but ``left_out``. Without the
    zone's config, only the edges are checked against the radio graph."""

    def __init__(self, me: str) -> None:
        self.me = me
        self._views: dict[int, _View] = {}
        self._rule: tuple[GraphConfig, PolicyConfig] | None = None
        self._last: tuple[tuple[int, tuple[str, ...]], tuple[list[str], Digraph]] | None = None
        """The last recomputed round (a re-run or refinement in one epoch needs it again)."""

    def follow(self, cfg: GraphConfig, policy: PolicyConfig) -> None:
        """Check seats against the zone's public rule, not only against the radio graph."""
        self._rule = (cfg, policy)

    def add(self, epoch: int, out: dict[str, list[str]], members: list[str] | None = None) -> None:
        self._views[epoch] = _View(tuple(sorted(members if members is not None else out)), out)
        while len(self._views) > KEEP_EPOCHS:
            del self._views[min(self._views)]

    def reset(self) -> None:
        """A new bridge run: its epochs start again, the old run's graphs say nothing of it."""
        self._views.clear()
        self._last = None

    def knows(self, epoch: int) -> bool:
        return epoch in self._views

    def check(self, a: Announce, seat: Seat) -> str | None:
        """Why ``me``'s seat does not follow the radio graph of the announce's epoch (which must
        be the newest we hold or the one before), or None."""
        view = self._views.get(a.epoch)
        if view is None:
            return "graph_unknown"
        if a.epoch not in sorted(self._views)[-2:]:
            return "graph_stale"  # a base must not pick an old road to cut a group from
        reach = set(view.out.get(self.me, ()))
        heard_by = {v for v, targets in view.out.items() if self.me in targets}
        if not all(t in reach for t in seat.out if t != a.dummy) or not all(v in heard_by for v in seat.ins):
            return "graph"
        if self._rule is None:
            return None
        cfg, policy = self._rule
        left = set(a.left_out)
        if not left <= set(view.members):
            return "graph"  # leaves out someone who is not there: not the bridge's view
        neighbours = (reach | heard_by) & set(view.members)
        if len(left) > left_out_allowed(policy, len(view.members)) or len(left & neighbours) > max(
            1, len(neighbours) // 2
        ):
            return "left_out"
        members, graph = self._recompute(a.epoch, view, tuple(sorted(left)), cfg, policy)
        if self.me not in members:
            return "graph"
        expect = (members.index(self.me), len(members), members[0], roster.members_digest(members))
        if (seat.index, a.n_members, a.leader, a.members_digest) != expect:
            return "graph"
        outs = sorted(graph.out.get(self.me, ()))
        ins = sorted(v for v in members if self.me in graph.out.get(v, ()))
        if (sorted(t for t in seat.out if t != a.dummy), sorted(seat.ins)) != (outs, ins):
            return "graph"
        return None

    def _recompute(
        self, epoch: int, view: _View, left: tuple[str, ...], cfg: GraphConfig, policy: PolicyConfig
    ) -> tuple[list[str], Digraph]:
        key = (epoch, left)
        if self._last is None or self._last[0] != key:
            present = [v for v in view.members if v not in left]
            self._last = (key, round_members_for(present, cfg, policy, epoch, view.out))
        return self._last[1]
