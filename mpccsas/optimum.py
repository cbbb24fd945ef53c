"""Reference optima of the summed cost ``F(s) = sum_i f_i(s)`` and accuracy metrics.

Two references are used to judge a recommendation:

* :func:`grid_optimum`: the arg-min of ``F`` on the speed grid, the exact answer the protocol
  must reproduce (the oracle);
* :func:`continuous_optimum`: the minimiser of ``F`` over the whole interval, the best any method
  could do, computed by brute force so it is global for non-convex and discontinuous sums too.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray
from scipy.optimize import minimize_scalar

from mpccsas.emissions import CostModel
from mpccsas.errors import ConfigError, CostModelError
from mpccsas.grid import SpeedGrid

__all__ = [
    "Optimum",
    "continuous_optimum",
    "cost_accuracy",
    "grid_optimum",
    "speed_accuracy",
    "total_cost",
]


@dataclass(frozen=True, slots=True)
class Optimum:
    """A minimiser ``speed_kmh`` of the summed cost and the value ``cost = F(speed_kmh)``."""

    speed_kmh: float
    cost: float


def total_cost(models: Sequence[CostModel], speeds: NDArray[np.float64]) -> NDArray[np.float64]:
    """``F(speeds) = sum_i f_i(speeds)`` element-wise.

    Raises :class:`ConfigError` if ``models`` is empty (an empty sum has no optimum) and
    propagates each model's :class:`CostModelError`.
    """
    if len(models) == 0:
        raise ConfigError("models: need at least one cost model")
    s = np.asarray(speeds, dtype=np.float64)
    out = np.zeros(s.shape, dtype=np.float64)
    for model in models:
        out += model(s)
    return out


def _check_interval(lo_kmh: float, hi_kmh: float) -> None:
    if not (math.isfinite(lo_kmh) and math.isfinite(hi_kmh)):
        raise ConfigError(f"lo_kmh/hi_kmh: must be finite, got {lo_kmh}, {hi_kmh}")
    if not lo_kmh < hi_kmh:
        raise ConfigError(f"hi_kmh: must be > lo_kmh ({lo_kmh}), got {hi_kmh}")


def continuous_optimum(
    models: Sequence[CostModel],
    lo_kmh: float,
    hi_kmh: float,
    *,
    scan_points: int = 20001,
    refine: int = 5,
) -> Optimum:
    """The global minimiser of ``F`` over ``[lo_kmh, hi_kmh]``.

    Method: evaluate ``F`` at ``scan_points`` evenly spaced speeds (plus any ``breakpoints`` the
    models declare: table knots, jumps), take the ``refine`` lowest
    local minima of the scan, and refine each with a bounded Brent search between its two scan
    neighbours. The best point ever evaluated wins, so the result is never worse than the scan,
    and a jump (discontinuous cost) or a second basin (non-convex cost) cannot mislead it beyond
    the scan spacing ``(hi - lo) / (scan_points - 1)``: a basin narrower than that may be missed.
    Ties go to the lower speed.

    Raises :class:`ConfigError` for an empty model list, a bad interval, ``scan_points < 3`` or
    ``refine < 1``; propagates :class:`CostModelError` from the models.
    """
    _check_interval(lo_kmh, hi_kmh)
    if scan_points < 3:
        raise ConfigError(f"scan_points: must be >= 3, got {scan_points}")
    if refine < 1:
        raise ConfigError(f"refine: must be >= 1, got {refine}")
    # Models may name breakpoints (table knots, jumps); scanning them too makes the minimum of a
    # piecewise-linear sum exact instead of a refinement that stops a hair away from the knot.
    knots = [float(k) for m in models for k in getattr(m, "breakpoints", ()) if lo_kmh <= k <= hi_kmh]
    xs = np.union1d(np.linspace(lo_kmh, hi_kmh, scan_points), knots)
    scan_points = xs.size
    fs = total_cost(models, xs)
    if not np.all(np.isfinite(fs)):
        raise CostModelError("the summed cost is not finite on the interval")

    # A scan point is a local minimum if no neighbour is lower; the interval ends count too.
    left = np.concatenate(([np.inf], fs[:-1]))
    right = np.concatenate((fs[1:], [np.inf]))
    minima = np.flatnonzero((fs <= left) & (fs <= right))
    # Stable sort so equal minima keep ascending speed order (the tie rule).
    candidates = minima[np.argsort(fs[minima], kind="stable")][:refine]

    best_i = int(candidates[0])
    best = Optimum(float(xs[best_i]), float(fs[best_i]))
    for i in candidates:
        a = float(xs[max(int(i) - 1, 0)])
        b = float(xs[min(int(i) + 1, scan_points - 1)])
        res = minimize_scalar(
            lambda s: float(total_cost(models, np.array([s]))[0]),
            bounds=(a, b),
            method="bounded",
            options={"xatol": 1e-10},
        )
        x = float(res.x)
        fx = float(total_cost(models, np.array([x]))[0])
        if fx < best.cost or (fx == best.cost and x < best.speed_kmh):
            best = Optimum(x, fx)
    return best


def grid_optimum(models: Sequence[CostModel], grid: SpeedGrid) -> tuple[int, float]:
    """``(index, speed)`` of the arg-min of ``F`` on ``grid.speeds()``.

    This is the answer the protocol must reproduce exactly. On ties the **highest** index wins
    (:func:`argmin_highest`, the base station's rule): when the group is indifferent, as for a
    zero-CO2 electric car or a truck capped below the grid's top, nobody is slowed for nothing.
    """
    speeds = grid.speeds()
    index = argmin_highest(total_cost(models, speeds))
    return index, float(speeds[index])


def argmin_highest(values: NDArray[np.float64] | NDArray[np.int64]) -> int:
    """The index of the minimum, the last one on ties."""
    v = np.asarray(values)
    return int(v.size - 1 - np.argmin(v[::-1]))


def speed_accuracy(s_hat: float, s_star: float) -> float:
    """``1 - |s_hat - s_star| / s_star``: 1 at the optimum, falling linearly with distance.

    It is at most 1 and in ``[0, 1]`` whenever ``0 <= s_hat <= 2 s_star``; further away it goes
    negative (it is not clipped). Raises :class:`ValueError` unless both are finite and
    ``s_star > 0``.
    """
    if not (math.isfinite(s_hat) and math.isfinite(s_star)):
        raise ValueError(f"speeds must be finite, got s_hat={s_hat}, s_star={s_star}")
    if s_star <= 0.0:
        raise ValueError(f"s_star: must be > 0, got {s_star}")
    return 1.0 - abs(s_hat - s_star) / s_star


def cost_accuracy(models: Sequence[CostModel], s_hat: float, s_star: float) -> float:
    """``F(s_star) / F(s_hat)``: 1 at the optimum, below 1 for a worse speed.

    Only meaningful for positive costs: if ``F(s_hat) <= 0`` or ``F(s_star) <= 0`` the ratio
    says nothing about quality (it can flip sign or exceed 1), so :class:`CostModelError` is
    raised instead. A value above 1 means ``s_hat`` beats the claimed optimum ``s_star``.
    """
    values = total_cost(models, np.array([s_star, s_hat], dtype=np.float64))
    f_star, f_hat = float(values[0]), float(values[1])
    if f_star <= 0.0 or f_hat <= 0.0:
        raise CostModelError(f"cost_accuracy needs positive costs, got F(s_star)={f_star}, F(s_hat)={f_hat}")
    return f_star / f_hat
