"""The DP-CSAS baseline of Liu et al. (2015): consensus plus a shared gradient step.

Every vehicle ``i`` holds a speed ``s_i(k)``. Each iteration it averages the speeds it hears
(the row-stochastic matrix ``P``) and subtracts ``mu`` times the sum of everybody's derivative,
each evaluated at that vehicle's own speed (the base station broadcasts the sum):

    s(k+1) = clip(P s(k) - mu * (sum_i f_i'(s_i(k))) * e, lo, hi)

With ``0 < mu < 2 / sum_i d_max^i`` (``d_max^i`` the largest ``f_i''`` on ``[lo, hi]``) the speeds
reach consensus at a stationary point of ``F = sum_i f_i``, the global optimum when ``F`` is
convex. It needs derivatives, so it refuses any model that is not differentiable; unlike the
protocol's grid arg-min it can stop at a local minimum of a non-convex ``F``.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from mpccsas.emissions import CostModel
from mpccsas.errors import ConfigError, CostModelError

__all__ = [
    "DpcsasResult",
    "curvature_bound",
    "mixing_matrix",
    "mu_bound",
    "run_dpcsas",
    "sweep_mu",
]

Array = NDArray[np.float64]


@dataclass(frozen=True, slots=True)
class DpcsasResult:
    """Outcome of one DP-CSAS run.

    ``iterations`` is the number of updates performed: the first ``k`` at which both
    ``max_i |s_i(k) - s_i(k-1)| < tol`` (the step) and ``max_i s_i(k) - min_i s_i(k) < tol``
    (the consensus spread) hold, with ``converged`` True; or ``max_iter`` with ``converged``
    False. ``speeds`` is the final vector ``s(iterations)``. ``history`` holds the mean speed at
    iterations ``0, stride, 2 stride, ...`` and always ends with the final mean.
    """

    speeds: Array
    iterations: int
    converged: bool
    mu: float
    history: tuple[float, ...]

    @property
    def mean_speed(self) -> float:
        """The mean of the final speeds (the consensus value when converged)."""
        return float(np.mean(self.speeds))


def mixing_matrix(adjacency: NDArray[np.bool_]) -> Array:
    """The row-stochastic ``P`` for a directed "who hears whom" graph.

    ``adjacency[i, j]`` is True when vehicle ``i`` hears vehicle ``j``. Self-loops are added
    (a vehicle always knows its own speed) and each row weights the vehicles it hears, itself
    included, uniformly. Raises :class:`ConfigError` unless ``adjacency`` is a non-empty square
    boolean array.
    """
    adj = np.asarray(adjacency)
    if adj.dtype != np.bool_:
        raise ConfigError(f"adjacency: must be a boolean array, got dtype {adj.dtype}")
    if adj.ndim != 2 or adj.shape[0] != adj.shape[1] or adj.shape[0] == 0:
        raise ConfigError(f"adjacency: must be a non-empty square matrix, got shape {adj.shape}")
    hears = adj | np.eye(adj.shape[0], dtype=np.bool_)
    weights = hears.astype(np.float64)
    return np.asarray(weights / weights.sum(axis=1, keepdims=True), dtype=np.float64)


def curvature_bound(model: CostModel, lo_kmh: float, hi_kmh: float, *, points: int = 2001) -> float:
    """Estimate ``d_max = max f''(s)`` over ``[lo_kmh, hi_kmh]``.

    ``f''`` is taken by second-order finite differences (``np.gradient``, also second order at
    the ends) of the model's analytic ``f'`` on ``points`` evenly spaced speeds. It is an
    estimate: a curvature spike narrower than the spacing is missed, and the error is
    O(spacing^2) elsewhere. Raises :class:`CostModelError` if the model is not differentiable.
    """
    _require_differentiable(model)
    s = np.linspace(lo_kmh, hi_kmh, points)
    second = np.gradient(model.derivative(s), s, edge_order=2)
    return float(np.max(second))


def mu_bound(models: Sequence[CostModel], lo_kmh: float, hi_kmh: float) -> float:
    """The step-size bound ``2 / sum_i d_max^i``; any ``0 < mu < bound`` is admissible.

    Raises :class:`CostModelError` if a model is not differentiable or the curvature sum is not
    positive (then the bound, and the convergence argument behind it, do not apply).
    """
    total = sum(curvature_bound(m, lo_kmh, hi_kmh) for m in models)
    if not total > 0.0:
        raise CostModelError(f"sum of curvature bounds must be > 0 for DP-CSAS, got {total}")
    return 2.0 / total


def _require_differentiable(model: CostModel) -> None:
    if not model.differentiable:
        raise CostModelError(f"DP-CSAS needs derivatives, but cost model {model.name!r} is not differentiable")


def _initial_speeds(s0: Array | float, n: int, lo: float, hi: float) -> Array:
    s = np.array(np.broadcast_to(np.asarray(s0, dtype=np.float64), (n,)))
    if not np.all(np.isfinite(s)) or np.any((s < lo) | (s > hi)):
        raise ConfigError(f"s0: must be finite and within [{lo}, {hi}] km/h")
    return s


def run_dpcsas(
    models: Sequence[CostModel],
    adjacency: NDArray[np.bool_],
    *,
    s0: Array | float,
    lo: float,
    hi: float,
    mu: float | None = None,
    mu_fraction: float = 0.5,
    tol: float = 1e-3,
    max_iter: int = 100_000,
    history_stride: int = 1,
    band: tuple[float, float] | None = None,
) -> DpcsasResult:
    """Run DP-CSAS for vehicle ``i`` with cost ``models[i]`` on the graph ``adjacency``.

    ``s0`` is one speed for all or one per vehicle, within ``[lo, hi]``. ``mu`` defaults to
    ``mu_fraction * mu_bound(...)`` with ``0 < mu_fraction < 1``; an explicit ``mu`` must satisfy
    ``0 < mu < mu_bound``. Speeds are clipped to ``[lo, hi]`` after every update: the cost models
    are only defined there (the polynomial ``a / s`` term has a pole at 0) and an early step from
    a steep region could otherwise leave the range. Stopping is defined in :class:`DpcsasResult`;
    note the step test only bounds ``|F'|`` by about ``tol / mu``, so a small ``mu`` needs a small
    ``tol`` for an accurate speed. ``band = (target, width)`` replaces that test: the run stops,
    converged, at the first ``k`` at which every ``|s_i(k) - target| <= width`` (the networked
    benchmark's judge, :class:`mpccsas.dpcsas_machines.Judge`).

    Raises :class:`CostModelError` naming the first non-differentiable model, and
    :class:`ConfigError` for a bad ``mu``/``mu_fraction``/``tol``/``max_iter``/``s0``/interval or
    an adjacency whose size differs from ``len(models)``.
    """
    if len(models) == 0:
        raise ConfigError("models: need at least one cost model")
    for model in models:
        _require_differentiable(model)
    if not (math.isfinite(lo) and math.isfinite(hi) and 0.0 < lo < hi):
        raise ConfigError(f"lo/hi: need finite 0 < lo < hi, got {lo}, {hi}")
    p = mixing_matrix(adjacency)
    n = len(models)
    if p.shape[0] != n:
        raise ConfigError(f"adjacency: is {p.shape[0]}x{p.shape[0]} for {n} models")
    if not (math.isfinite(tol) and tol > 0.0):
        raise ConfigError(f"tol: must be > 0, got {tol}")
    if max_iter < 1 or history_stride < 1:
        raise ConfigError("max_iter and history_stride: must be >= 1")
    if band is not None and not (all(math.isfinite(x) for x in band) and band[1] > 0.0):
        raise ConfigError(f"band: need a finite target and a width > 0, got {band}")

    bound = mu_bound(models, lo, hi)
    if mu is None:
        if not 0.0 < mu_fraction < 1.0:
            raise ConfigError(f"mu_fraction: must be in (0, 1), got {mu_fraction}")
        mu = mu_fraction * bound
    elif not (math.isfinite(mu) and 0.0 < mu < bound):
        raise ConfigError(f"mu: must be in (0, {bound:.6g}) (2 / sum of max f''), got {mu}")

    s = _initial_speeds(s0, n, lo, hi)
    # Fleets repeat a few model objects; one derivative call per distinct model on all the
    # speeds of the vehicles using it gives the same sum with far fewer calls.
    groups: dict[int, tuple[CostModel, list[int]]] = {}
    for i, model in enumerate(models):
        groups.setdefault(id(model), (model, []))[1].append(i)
    parts = [(model, np.array(idx, dtype=np.intp)) for model, idx in groups.values()]
    lo_v, hi_v = np.float64(lo), np.float64(hi)
    history = [float(np.mean(s))]
    converged = False
    k = 0
    while k < max_iter:
        # Each vehicle evaluates its own derivative at its own speed; the sum is shared by all.
        grad = sum(float(m.derivative(s[idx]).sum()) for m, idx in parts)
        # minimum/maximum rather than np.clip: same result, a fraction of the call overhead
        # in a loop that runs thousands of times on a handful of numbers.
        nxt = np.minimum(np.maximum(p @ s - mu * grad, lo_v), hi_v)
        k += 1
        step = float(np.abs(nxt - s).max())
        s = nxt
        if k % history_stride == 0:
            history.append(float(s.mean()))
        if band is not None:
            if float(np.abs(s - band[0]).max()) <= band[1]:
                converged = True
                break
        elif step < tol and float(s.max() - s.min()) < tol:
            converged = True
            break
    if k % history_stride != 0:
        history.append(float(np.mean(s)))
    s.setflags(write=False)  # the result is frozen; so is its array
    return DpcsasResult(s, k, converged, float(mu), tuple(history))


def sweep_mu(
    models: Sequence[CostModel],
    adjacency: NDArray[np.bool_],
    mu_fractions: Sequence[float],
    *,
    s0: Array | float,
    lo: float,
    hi: float,
    tol: float = 1e-3,
    max_iter: int = 100_000,
) -> tuple[DpcsasResult, ...]:
    """One :func:`run_dpcsas` per fraction of the ``mu`` bound: iterations as a function of mu.

    Each result carries its ``mu`` and ``iterations``; history is thinned to every 100th mean.
    """
    return tuple(
        run_dpcsas(
            models,
            adjacency,
            s0=s0,
            lo=lo,
            hi=hi,
            mu_fraction=frac,
            tol=tol,
            max_iter=max_iter,
            history_stride=100,
        )
        for frac in mu_fractions
    )
