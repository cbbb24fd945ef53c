"""Vertex advice: the minimum of the parabola through the grid arg-min and its two neighbours.

A zone's ``[round] vertex = true`` makes the base station return, with a round's arg-min, the
offset ``t`` (in grid steps, ``|t| <= 1/2``) of the vertex of the parabola through the masked
aggregate at the arg-min and at its two neighbours; every member advises
``speed_at(index) + t * step``. On a smooth sum this moves the advice from the grid point to
within a small fraction of a step of the continuous optimum (paper case 3: speed accuracy
0.9999 at M = 100 or at M = 10 plus a refinement of 10, against 0.9976 and 0.9987 on the grid).

Why the base station may compute it: the offset is a ratio of differences,
``(y[i-1] - y[i+1]) / (2 (y[i-1] - 2 y[i] + y[i+1]))``, so any map ``y -> a y + b`` with
``a > 0`` leaves it unchanged. The base station computes it from the masked aggregate it already
holds in the ``affine`` and ``group`` masks, so it learns nothing it could not compute before;
the members learn that ratio of the summed curve, beside the arg-min. The ``group-permuted``
mask hides which positions are neighbours, so it cannot carry a vertex (a ConfigError).

Pure: no I/O.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
from numpy.typing import NDArray

from .emissions import CostModel
from .grid import SpeedGrid
from .optimum import argmin_highest, total_cost

__all__ = ["MAX_OFFSET", "ORACLE_TOLERANCE_KMH", "advised_speed", "grid_vertex", "offset"]

MAX_OFFSET = 0.5
"""The vertex of a parabola through a discrete minimum and its neighbours lies within half a step."""

ORACLE_TOLERANCE_KMH = 1.0e-3
"""How far a vertex round's advice may lie from :func:`grid_vertex` of the float costs: the
members' fixed-point rounding moves the differences a little (measured: at most 3.3e-5 km/h for
the 120 vehicles of paper case 3 at frac_bits 16, over 200 random masks)."""


def offset(values: NDArray[np.int64] | NDArray[np.float64], index: int) -> float:
    """The vertex offset, in steps from ``index``, of the parabola through ``values`` at
    ``index - 1, index, index + 1``; 0 at either end of the grid or where the three are equal.

    ``index`` must be an arg-min with ties going to the highest position (the protocol's rule),
    so both outer differences are >= 0 and the result lies in ``[-1/2, 1/2]``. Integer
    (fixed-point) values are differenced exactly, as Python ints, so no ring value overflows.
    """
    n = len(values)
    if not 0 <= index < n:
        raise IndexError(f"index {index} outside 0..{n - 1}")
    if index == 0 or index == n - 1:
        return 0.0
    exact = np.issubdtype(np.asarray(values).dtype, np.integer)
    lo, mid, hi = (int(values[index + k]) if exact else float(values[index + k]) for k in (-1, 0, 1))
    left, right = lo - mid, hi - mid
    if left < 0 or right < 0:
        raise ValueError(f"index {index} is not a minimum of its neighbours")
    if left + right == 0:
        return 0.0
    t = float(left - right) / (2.0 * float(left + right))
    return min(MAX_OFFSET, max(-MAX_OFFSET, t))  # rounding in the float division only


def advised_speed(speeds: NDArray[np.float64], index: int, t: float) -> float:
    """The speed at ``t`` steps from grid point ``index`` (the grid is evenly spaced)."""
    if len(speeds) < 2 or t == 0.0:
        return float(speeds[index])
    return float(speeds[index] + t * (speeds[1] - speeds[0]))


def grid_vertex(models: Sequence[CostModel], grid: SpeedGrid) -> tuple[int, float]:
    """``(index, speed)`` a vertex round must advise for these members: the grid arg-min
    (ties to the highest speed) moved by the vertex offset of the float sum."""
    speeds = grid.speeds()
    values = total_cost(models, speeds)
    index = argmin_highest(values)
    return index, advised_speed(speeds, index, offset(values, index))
