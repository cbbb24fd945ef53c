"""Refinement: an optional second round on a zoomed grid around the first round's answer.

A zone's ``[round] refine = {m = 10, span = 1.0}`` makes every decided round (round r) followed
at once by a refinement round over the same members, under the same group key (the mask is
derived from it with the refinement's own round id, so the base station sees one more masked
aggregate of the same kind). Its grid is :func:`zoom` of round r's grid around round r's
decoded answer: ``m`` points over ``[s - w, s + w]`` with ``w = span * step`` of round r's grid,
shifted (never shrunk) to stay inside round r's range.

``span`` is the half-width in steps of the first grid. ``span = 1`` brackets the continuous
optimum of any sum whose cost is convex (it lies strictly within one step of the grid arg-min);
``span = 0.5`` halves the window, and so the second grid's step, and still brackets it when the
sum is locally symmetric about its optimum (a smooth minimum), but not for a skewed one.

Who computes the zoomed grid: every member, from round r's result and its own copy of round r's
mask (in ``group-permuted`` rounds nobody else can: the base station knows only a permuted
position). The refinement's announce names round r, its announce digest, its result's wire
positions and the span, never the window; see mpccsas/vehicle.py.

Pure: no I/O. Depends on grid, optimum and vertex only.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

from .emissions import CostModel
from .errors import ConfigError
from .grid import SpeedGrid
from .optimum import grid_optimum
from .vertex import grid_vertex

__all__ = ["MAX_SPAN", "Refine", "two_round_oracle", "zoom"]

MAX_SPAN = 1.0e3
"""The largest span (in first-grid steps) a zone may set: any wider window is the whole grid."""


@dataclass(frozen=True, slots=True)
class Refine:
    """``[round] refine``: ``m`` points in the second round, over a window of half-width ``span``
    steps of the first grid. Validated on construction (ConfigError naming the field)."""

    m: int = 10
    span: float = 1.0

    def __post_init__(self) -> None:
        if isinstance(self.m, bool) or not isinstance(self.m, int) or not 2 <= self.m <= 10_000:
            raise ConfigError(f"round.refine.m: must be an int in [2, 10000], got {self.m!r}")
        span = self.span
        if isinstance(span, bool) or not isinstance(span, int | float) or not math.isfinite(span):
            raise ConfigError(f"round.refine.span: must be a finite number, got {span!r}")
        if not 0.0 < span <= MAX_SPAN:
            raise ConfigError(f"round.refine.span: must be in (0, {MAX_SPAN:g}] steps of the first grid, got {span}")
        object.__setattr__(self, "span", float(span))


def zoom(grid: SpeedGrid, index: int, span: float, m: int) -> SpeedGrid:
    """The refinement grid: ``m`` speeds over ``[s - w, s + w]``, ``s = grid.speed_at(index)``,
    ``w = span * grid.step_kmh``; a window past either end of ``grid`` is shifted inside it (so
    its resolution stays), one wider than ``grid`` is ``grid``'s range.

    Every member computes it from the same floats in the same order, so all agree to the bit.
    Raises IndexError for an index outside ``grid`` and ConfigError for a bad ``span`` or ``m``.
    """
    Refine(m, span)
    centre = grid.speed_at(index)
    half = span * grid.step_kmh
    lo, hi = centre - half, centre + half
    if hi - lo >= grid.hi_kmh - grid.lo_kmh:
        lo, hi = grid.lo_kmh, grid.hi_kmh
    elif lo < grid.lo_kmh:
        lo, hi = grid.lo_kmh, grid.lo_kmh + 2.0 * half
    elif hi > grid.hi_kmh:
        lo, hi = grid.hi_kmh - 2.0 * half, grid.hi_kmh
    return SpeedGrid(lo, hi, m)


def two_round_oracle(
    models: Sequence[CostModel], grid: SpeedGrid, refine: Refine, *, vertex: bool = False
) -> tuple[float, float]:
    """What rounds r and r+1 must advise for these members: (the grid arg-min, the arg-min on the
    grid zoomed around it); ties go to the highest speed in both, as in the protocol. With
    ``vertex`` each is moved to its vertex (mpccsas/vertex.py); the zoom stays centred on round
    r's grid arg-min, which is what the members know for sure."""
    best = grid_vertex if vertex else grid_optimum
    index, first = best(models, grid)
    _, second = best(models, zoom(grid, index, refine.span, refine.m))
    return first, second
