"""Directed V2V graphs: neighbours, sinks and the dummy vehicle, connectivity, exposure.

A graph is stored as each member's out-neighbour tuple (who receives its shares). Edges to
non-members are invalid. A member with out-degree 0 cannot split its secret with anyone, so
:meth:`Digraph.with_dummy` points it at the base station's dummy vehicle.
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping
from dataclasses import dataclass

import numpy as np
from scipy.sparse import csr_matrix
from scipy.sparse.csgraph import connected_components

from .errors import ConfigError

BASE_STATION = "<base>"
"""The label :func:`Digraph.exposure` uses for the base station in a coalition."""


@dataclass(frozen=True, slots=True)
class Digraph:
    """A directed graph over named nodes, ``out[v]`` = v's out-neighbours (sorted, no self)."""

    nodes: tuple[str, ...]
    out: Mapping[str, tuple[str, ...]]

    @classmethod
    def from_edges(cls, nodes: Iterable[str], out: Mapping[str, Iterable[str]]) -> Digraph:
        """Build and validate: unique ids, every edge between known nodes, no self-loops."""
        names = tuple(sorted(nodes))
        if len(set(names)) != len(names):
            raise ConfigError("graph node ids must be unique")
        known = set(names)
        unknown_src = set(out) - known
        if unknown_src:
            raise ConfigError(f"graph has edges from unknown nodes: {sorted(unknown_src)}")
        adj: dict[str, tuple[str, ...]] = {}
        for v in names:
            targets = tuple(sorted(set(out.get(v, ()))))
            bad = [t for t in targets if t not in known]
            if bad:
                raise ConfigError(f"graph edge {v} -> {bad[0]} points outside the member set")
            if v in targets:
                raise ConfigError(f"graph has a self-loop at {v}")
            adj[v] = targets
        return cls(names, adj)

    @classmethod
    def ring(cls, nodes: Iterable[str]) -> Digraph:
        """The paper's ring 1 -> 2 -> ... -> n -> 1 in the given order."""
        order = list(nodes)
        n = len(order)
        return cls.from_edges(order, {v: [order[(i + 1) % n]] if n > 1 else [] for i, v in enumerate(order)})

    def out_neighbours(self, v: str) -> tuple[str, ...]:
        return self.out[v]

    def in_neighbours(self, v: str) -> tuple[str, ...]:
        return tuple(u for u in self.nodes if v in self.out[u])

    def out_degree(self, v: str) -> int:
        return len(self.out[v])

    def sinks(self) -> tuple[str, ...]:
        """Nodes with out-degree 0: they would have to reveal their vector unsplit."""
        return tuple(v for v in self.nodes if not self.out[v])

    def with_dummy(self, dummy: str) -> Digraph:
        """Point every sink at ``dummy`` (added as a node with no out-edges).

        The dummy itself is a sink by design: it holds no secret, it only aggregates.
        """
        if dummy in self.out:
            raise ConfigError(f"dummy id {dummy!r} collides with a member")
        sinks = set(self.sinks())
        out = {v: (dummy,) if v in sinks else self.out[v] for v in self.nodes}
        out[dummy] = ()
        return Digraph.from_edges((*self.nodes, dummy), out)

    def adjacency(self) -> np.ndarray:
        """Boolean matrix A with A[i, j] True when i sends to j (node order as ``nodes``)."""
        index = {v: i for i, v in enumerate(self.nodes)}
        a = np.zeros((len(self.nodes), len(self.nodes)), dtype=bool)
        for v, targets in self.out.items():
            for t in targets:
                a[index[v], index[t]] = True
        return a

    def is_strongly_connected(self) -> bool:
        if len(self.nodes) <= 1:
            return True
        n_comp, _ = connected_components(csr_matrix(self.adjacency()), directed=True, connection="strong")
        return bool(n_comp == 1)

    def exposure(self, v: str) -> frozenset[str]:
        """The smallest coalition that can reconstruct v's vector: the base station (which sees
        v's partial sum) plus everyone who sent v a share and everyone v sent one to."""
        return frozenset((BASE_STATION, *self.in_neighbours(v), *self.out[v]))

    def coalition_sizes(self, *, base_side: Iterable[str] = ()) -> dict[str, int]:
        """For every node not on the base station's side: how many parties the smallest
        coalition that can expose it has (the base station, counted once, with every node in
        ``base_side``, e.g. the dummy, which runs at the base station, plus its other in- and
        out-neighbours). 1 means the base station alone could reconstruct that vehicle's vector.
        """
        side = set(base_side)
        sizes: dict[str, int] = {}
        for v in self.nodes:
            if v in side:
                continue
            others = {u for u in self.exposure(v) if u != BASE_STATION and u not in side}
            sizes[v] = 1 + len(others)
        return sizes

    def to_wire(self) -> dict[str, list[str]]:
        return {v: list(self.out[v]) for v in self.nodes}
