"""Who can hear whom: the directed V2V graph from positions and radio ranges, and zone members.

Pure numpy: the SUMO bridge feeds it positions each step, tests feed it made-up ones.

The graph is directed because ranges differ per vehicle: there is an edge i -> j when j lies
within i's range (distance <= range_i), i.e. i can send to j. An out-neighbour list is whom a
vehicle can send shares to. Distances are Euclidean, in metres, on 1-D positions (along the
road) or 2-D ones (x, y). All outputs are in sorted id order, so two nodes that build the graph
from the same snapshot get identical results and identical wire messages.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence

import numpy as np
import numpy.typing as npt

Graph = dict[str, tuple[str, ...]]


def _check_ids(ids: Sequence[str]) -> None:
    if len(set(ids)) != len(ids):
        raise ValueError("vehicle ids must be unique")


def _as_points(positions: npt.ArrayLike, n: int) -> npt.NDArray[np.float64]:
    """Positions as an (n, d) float array, d in {1, 2}; raises ValueError otherwise."""
    points = np.asarray(positions, dtype=np.float64)
    if points.ndim == 1:
        points = points[:, np.newaxis]
    if points.ndim != 2 or points.shape[0] != n or points.shape[1] not in (1, 2):
        raise ValueError(f"positions must have shape ({n},) or ({n}, 2), got {np.shape(positions)}")
    if not np.all(np.isfinite(points)):
        raise ValueError("positions must be finite")
    return points


def _as_ranges(ranges: npt.ArrayLike, n: int) -> npt.NDArray[np.float64]:
    """Ranges as an (n,) float array (a scalar applies to all); raises ValueError otherwise."""
    r = np.asarray(ranges, dtype=np.float64)
    if r.ndim == 0:
        r = np.full(n, float(r))
    if r.shape != (n,):
        raise ValueError(f"ranges must be a scalar or have shape ({n},), got {r.shape}")
    if not np.all(np.isfinite(r)) or np.any(r < 0.0):
        raise ValueError("ranges must be finite and non-negative")
    return r


def adjacency(positions: npt.ArrayLike, ranges: npt.ArrayLike) -> npt.NDArray[np.bool_]:
    """The (n, n) matrix A with A[i, j] true iff i != j and dist(i, j) <= ranges[i].

    ``positions`` has shape (n,) or (n, 2) in metres; ``ranges`` is a scalar or shape (n,).
    Rows are in the order given. Raises ValueError for bad shapes, non-finite positions or
    negative ranges.
    """
    n = np.shape(positions)[0] if np.ndim(positions) > 0 else -1
    points = _as_points(positions, n)
    r = _as_ranges(ranges, n)
    # Squared distances against squared ranges: no square roots, and broadcasting r**2 along
    # rows makes the test asymmetric exactly where ranges differ. Summed one coordinate at a
    # time, which avoids an (n, n, d) temporary and is about 3x faster than broadcasting it.
    dist2 = np.zeros((n, n))
    for k in range(points.shape[1]):
        delta = points[:, k, np.newaxis] - points[np.newaxis, :, k]
        dist2 += delta * delta
    adj: npt.NDArray[np.bool_] = dist2 <= (r * r)[:, np.newaxis]
    np.fill_diagonal(adj, False)
    return adj


def v2v_graph(ids: Sequence[str], positions: npt.ArrayLike, ranges: npt.ArrayLike) -> Graph:
    """The directed V2V graph: each id -> its out-neighbours (ids within its range), sorted.

    Every id is a key, also one with no neighbour (an empty tuple), and keys are inserted in
    sorted order. ``positions`` and ``ranges`` are aligned with ``ids`` (see :func:`adjacency`).
    Raises ValueError for duplicate ids or misaligned inputs.
    """
    _check_ids(ids)
    n = len(ids)
    if n == 0:
        return {}
    if np.shape(positions)[:1] != (n,):
        raise ValueError(f"positions must have {n} rows, got shape {np.shape(positions)}")
    order = sorted(range(n), key=ids.__getitem__)
    points = np.asarray(positions, dtype=np.float64)[order]
    r = _as_ranges(ranges, n)[order]
    adj = adjacency(points, r)
    sorted_ids = [ids[k] for k in order]
    # np.nonzero walks rows in order and columns ascending within a row, so slicing the flat
    # column list by each row's count yields every out-neighbour list already sorted.
    cols = [sorted_ids[j] for j in np.nonzero(adj)[1].tolist()]
    ends = np.cumsum(adj.sum(axis=1)).tolist()
    starts = [0, *ends[:-1]]
    return {sorted_ids[i]: tuple(cols[starts[i] : ends[i]]) for i in range(n)}


def packet_error_rates(
    graph: Graph, x_m: Mapping[str, float], curve: Sequence[tuple[float, float]]
) -> dict[str, list[float]]:
    """For each sender, the packet error rate towards each of its out-neighbours (in
    ``graph``'s order), from the distance between them along the road and ``curve``'s
    (metres, rate) points (linear in between, flat beyond the ends). Empty ``curve``: {}."""
    if not curve:
        return {}
    xs = np.asarray([d for d, _ in curve], dtype=np.float64)
    ps = np.asarray([p for _, p in curve], dtype=np.float64)
    out: dict[str, list[float]] = {}
    for v, targets in graph.items():
        dist = np.abs(np.asarray([x_m[t] for t in targets], dtype=np.float64) - x_m[v])
        out[v] = np.interp(dist, xs, ps).tolist() if targets else []
    return out


def zone_members(
    ids: Sequence[str],
    x_positions: npt.ArrayLike,
    zone_start: float,
    zone_end: float,
    opted_in: Mapping[str, bool],
) -> tuple[str, ...]:
    """The sorted ids with ``zone_start <= x < zone_end`` that opted in.

    The interval is half-open so adjacent zones [a, b) and [b, c) never both claim a car. A car
    absent from ``opted_in`` has not opted in: participation is never assumed. Raises ValueError
    if ``zone_start > zone_end``, ids repeat, or ``x_positions`` is not finite and aligned
    with ``ids``.
    """
    _check_ids(ids)
    if not zone_start <= zone_end:
        raise ValueError(f"zone_start {zone_start} is after zone_end {zone_end}")
    x = np.asarray(x_positions, dtype=np.float64)
    if x.shape != (len(ids),):
        raise ValueError(f"x_positions must have shape ({len(ids)},), got {x.shape}")
    if not np.all(np.isfinite(x)):
        raise ValueError("x_positions must be finite")
    inside = (x >= zone_start) & (x < zone_end)
    candidates = (ids[k] for k in np.flatnonzero(inside).tolist())
    return tuple(sorted(vid for vid in candidates if opted_in.get(vid, False)))
