"""Cost models: private functions from speed (km/h) to cost (g CO2/km, or any cost).

A vehicle's cost model is a plug-in (DESIGN section 8). The protocol only ever *evaluates* a model
on the speed grid, so nothing here needs convexity or continuity; only the DP-CSAS baseline asks
for a derivative, and a model without one says so through ``differentiable`` and a
:class:`~mpccsas.errors.CostModelError` from ``derivative``.

Every model takes a float64 array of speeds and returns a float64 array of the same shape. Models
are frozen dataclasses, so a model can be shared between rounds and threads without copying.

Models by name (see :func:`get_model`): the six Table I types of the paper (``R004`` ...
``R019``), ``"step-toll"`` (discontinuous) and ``"bimodal"`` (non-convex, two local minima).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from types import MappingProxyType
from typing import Any, Protocol

import numpy as np
from numpy.typing import ArrayLike, NDArray

from mpccsas.errors import ConfigError, CostModelError

Array = NDArray[np.float64]

__all__ = [
    "CO2_G_PER_WHEEL_JOULE",
    "TABLE_I",
    "CallableCost",
    "CostModel",
    "GaussianWellsCost",
    "PolynomialCost",
    "ScaledCost",
    "StepCost",
    "TabulatedCost",
    "get_model",
    "model_names",
    "register",
]


class CostModel(Protocol):
    """What the rest of the core needs from a cost model.

    ``model(speeds)`` returns the cost at each speed (same shape, float64, finite) or raises
    :class:`CostModelError` for speeds outside the model's domain. ``derivative(speeds)`` returns
    d cost / d speed, or raises :class:`CostModelError` when ``differentiable`` is False.
    """

    @property
    def name(self) -> str: ...

    @property
    def differentiable(self) -> bool: ...

    def __call__(self, speeds: Array) -> Array: ...

    def derivative(self, speeds: Array) -> Array: ...


def _as_speeds(speeds: Array, model: str) -> Array:
    """Return ``speeds`` as a float64 array, refusing NaN and infinities."""
    arr = np.asarray(speeds, dtype=np.float64)
    if not np.isfinite(arr).all():
        raise CostModelError(f"{model}: speeds must be finite")
    return arr


def _no_derivative(model: str) -> CostModelError:
    return CostModelError(f"{model}: this cost model has no derivative")


def _require_finite(model: str, **values: float) -> None:
    for field, value in values.items():
        if not math.isfinite(value):
            raise CostModelError(f"{model}: {field} must be finite, got {value!r}")


@dataclass(frozen=True, slots=True)
class PolynomialCost:
    """The paper's average-speed model ``f(s) = k (a + b s + c s^2 + ... + g s^6) / s``.

    Speeds must be strictly positive (the ``a / s`` term has a pole at 0); a non-positive or
    non-finite speed raises :class:`CostModelError`. The derivative is analytic.
    """

    name: str
    a: float
    b: float
    c: float
    d: float
    e: float = 0.0
    f: float = 0.0
    g: float = 0.0
    k: float = 1.0

    def __post_init__(self) -> None:
        _require_finite(
            self.name,
            a=self.a,
            b=self.b,
            c=self.c,
            d=self.d,
            e=self.e,
            f=self.f,
            g=self.g,
            k=self.k,
        )

    @property
    def differentiable(self) -> bool:
        return True

    def _positive(self, speeds: Array) -> Array:
        s = _as_speeds(speeds, self.name)
        if not (s > 0.0).all():
            raise CostModelError(f"{self.name}: speeds must be > 0 km/h")
        return s

    def __call__(self, speeds: Array) -> Array:
        s = self._positive(speeds)
        # Divide the constant term and keep the rest as a polynomial in s: the same function,
        # but Horner's scheme avoids the cancellation of forming s^6 and dividing it back.
        poly = self.b + s * (self.c + s * (self.d + s * (self.e + s * (self.f + s * self.g))))
        return np.asarray(self.k * (self.a / s + poly), dtype=np.float64)

    def derivative(self, speeds: Array) -> Array:
        s = self._positive(speeds)
        dpoly = self.c + s * (2 * self.d + s * (3 * self.e + s * (4 * self.f + s * 5 * self.g)))
        return np.asarray(self.k * (-self.a / (s * s) + dpoly), dtype=np.float64)


def _table_i() -> Mapping[str, PolynomialCost]:
    rows = {
        "R004": (2.2606e3, 7.0183e1, 2.9263e-1, 3.0199e-3),
        "R005": (2.2606e3, 5.9444e1, 2.9263e-1, 3.0199e-3),
        "R011": (2.5324e3, 1.1834e2, -4.3167e-1, 6.6776e-3),
        "R012": (2.5324e3, 1.0340e2, -4.3167e-1, 6.6776e-3),
        "R018": (3.7473e3, 1.6774e2, -8.5270e-1, 1.0318e-2),
        "R019": (3.7473e3, 1.5599e2, -8.5270e-1, 1.0318e-2),
    }
    return MappingProxyType({n: PolynomialCost(n, *coef) for n, coef in rows.items()})


TABLE_I: Mapping[str, PolynomialCost] = _table_i()
"""The paper's Table I vehicle types (k = 1, e = f = g = 0), read-only."""


@dataclass(frozen=True, slots=True)
class TabulatedCost:
    """Piecewise-linear interpolation of a sampled cost curve (e.g. a SUMO emission class).

    Construction requires at least two knots, strictly increasing finite speeds and finite costs
    of the same length. Evaluating outside ``[speeds_kmh[0], speeds_kmh[-1]]`` raises
    :class:`CostModelError`: a table says nothing beyond its range, so it is never extrapolated.
    Not differentiable (a kinked curve has no derivative at the knots).
    """

    name: str
    speeds_kmh: tuple[float, ...]
    costs: tuple[float, ...]

    def __post_init__(self) -> None:
        if len(self.speeds_kmh) != len(self.costs):
            raise CostModelError(f"{self.name}: speeds_kmh and costs differ in length")
        if len(self.speeds_kmh) < 2:
            raise CostModelError(f"{self.name}: a table needs at least 2 points")
        s = np.asarray(self.speeds_kmh, dtype=np.float64)
        c = np.asarray(self.costs, dtype=np.float64)
        if not (np.all(np.isfinite(s)) and np.all(np.isfinite(c))):
            raise CostModelError(f"{self.name}: table values must be finite")
        if np.any(np.diff(s) <= 0.0):
            raise CostModelError(f"{self.name}: speeds_kmh must be strictly increasing")

    @classmethod
    def from_arrays(cls, name: str, speeds_kmh: ArrayLike, costs: ArrayLike) -> TabulatedCost:
        """Build a table from two 1-D array-likes (validated as in the constructor)."""
        s = np.asarray(speeds_kmh, dtype=np.float64)
        c = np.asarray(costs, dtype=np.float64)
        if s.ndim != 1 or c.ndim != 1:
            raise CostModelError(f"{name}: speeds_kmh and costs must be 1-D")
        return cls(name, tuple(float(x) for x in s), tuple(float(x) for x in c))

    @property
    def breakpoints(self) -> tuple[float, ...]:
        """Where the curve may bend: a piecewise-linear sum attains its minimum at one of these."""
        return self.speeds_kmh

    @property
    def differentiable(self) -> bool:
        return False

    def __call__(self, speeds: Array) -> Array:
        s = _as_speeds(speeds, self.name)
        lo, hi = self.speeds_kmh[0], self.speeds_kmh[-1]
        if np.any((s < lo) | (s > hi)):
            raise CostModelError(f"{self.name}: speeds outside the table range [{lo}, {hi}] km/h")
        return np.asarray(np.interp(s, self.speeds_kmh, self.costs), dtype=np.float64)

    def derivative(self, speeds: Array) -> Array:
        raise _no_derivative(self.name)


@dataclass(frozen=True, slots=True)
class CallableCost:
    """An arbitrary user function of speed, vectorised or scalar-only.

    ``fn`` is first called on the whole array; if that raises or returns the wrong shape (a
    scalar-only function, e.g. one using ``math`` or ``if s > x``), it is applied element-wise.
    The result must have the input's shape and be finite, else :class:`CostModelError`.
    ``derivative_fn`` is treated the same way; the model is differentiable iff it is given.
    """

    name: str
    fn: Callable[[Any], Any]
    derivative_fn: Callable[[Any], Any] | None = None

    @property
    def differentiable(self) -> bool:
        return self.derivative_fn is not None

    def _apply(self, fn: Callable[[Any], Any], speeds: Array) -> Array:
        s = _as_speeds(speeds, self.name)
        try:
            out = np.asarray(fn(s), dtype=np.float64)
        except Exception:  # why: a scalar-only fn can fail on arrays in any way; retry per element
            out = None
        if out is None or out.shape != s.shape:
            # np.vectorize returns the input's shape or raises (e.g. on a non-scalar per element).
            try:
                out = np.asarray(np.vectorize(fn, otypes=[np.float64])(s), dtype=np.float64)
            except Exception as exc:  # why: surface a user fn's failure as a cost-model error
                raise CostModelError(f"{self.name}: evaluation failed: {exc}") from exc
        if not np.all(np.isfinite(out)):
            raise CostModelError(f"{self.name}: returned a non-finite cost")
        return out

    def __call__(self, speeds: Array) -> Array:
        return self._apply(self.fn, speeds)

    def derivative(self, speeds: Array) -> Array:
        if self.derivative_fn is None:
            raise _no_derivative(self.name)
        return self._apply(self.derivative_fn, speeds)


CO2_G_PER_WHEEL_JOULE = 2.7e-4
"""g CO2 per joule of extra work at the wheels: petrol emits about 2.31 kg CO2 per litre and holds
about 34.2 MJ per litre, i.e. 67.5 g CO2 per MJ of fuel; at a 25 % tank-to-wheel efficiency that is
270 g CO2 per MJ at the wheels. A round figure for a petrol car, not a calibrated constant."""

_G = 9.81  # m/s^2


@dataclass(frozen=True, slots=True)
class ScaledCost:
    """A load- and grade-dependent variant of a base model (deliberately simple).

    ``cost(s) = load_factor * base(s) + grade_term``, with ``grade_term = mass_kg * 9.81 *
    max(grade_pct, 0) / 100 * 1000 * CO2_G_PER_WHEEL_JOULE`` g/km: the potential energy gained per
    km of climbing, converted to CO2 at a fixed efficiency. Downhill contributes nothing (no
    energy recovery is modelled). The grade term does not depend on speed, so it raises the cost
    but does not move this model's own optimum; the load factor scales the whole curve, which
    changes its weight in a sum. Differentiable iff the base is. Load factor and mass must be > 0.
    """

    base: CostModel
    load_factor: float = 1.0
    grade_pct: float = 0.0
    mass_kg: float = 1500.0

    def __post_init__(self) -> None:
        _require_finite(self.name, load_factor=self.load_factor, grade_pct=self.grade_pct, mass_kg=self.mass_kg)
        if self.load_factor <= 0.0 or self.mass_kg <= 0.0:
            raise CostModelError(f"{self.name}: load_factor and mass_kg must be > 0")

    @property
    def name(self) -> str:
        return f"{self.base.name}*{self.load_factor:g}@{self.grade_pct:g}%"

    @property
    def differentiable(self) -> bool:
        return self.base.differentiable

    @property
    def grade_term(self) -> float:
        """The speed-independent climbing cost in g CO2/km."""
        joules_per_km = self.mass_kg * _G * max(self.grade_pct, 0.0) / 100.0 * 1000.0
        return joules_per_km * CO2_G_PER_WHEEL_JOULE

    def __call__(self, speeds: Array) -> Array:
        return np.asarray(self.load_factor * self.base(speeds) + self.grade_term, dtype=np.float64)

    def derivative(self, speeds: Array) -> Array:
        return np.asarray(self.load_factor * self.base.derivative(speeds), dtype=np.float64)


@dataclass(frozen=True, slots=True)
class StepCost:
    """A discontinuous cost: ``base(s) + jump`` for ``s > threshold_kmh``, ``base(s)`` otherwise.

    Models a per-km charge that applies only above a speed (a speed-dependent toll or fine). Not
    differentiable: the jump has no derivative and DP-CSAS must not be given this model.
    """

    name: str
    base: CostModel
    threshold_kmh: float
    jump: float

    def __post_init__(self) -> None:
        _require_finite(self.name, threshold_kmh=self.threshold_kmh, jump=self.jump)

    @property
    def breakpoints(self) -> tuple[float, ...]:
        """The jump: the cheap side of it is a candidate minimum."""
        return (self.threshold_kmh,)

    @property
    def differentiable(self) -> bool:
        return False

    def __call__(self, speeds: Array) -> Array:
        s = _as_speeds(speeds, self.name)
        return np.asarray(self.base(s) + np.where(s > self.threshold_kmh, self.jump, 0.0))

    def derivative(self, speeds: Array) -> Array:
        raise _no_derivative(self.name)


@dataclass(frozen=True, slots=True)
class GaussianWellsCost:
    """A smooth non-convex cost: ``baseline - sum_j depth_j exp(-(s - centre_j)^2 / (2 w_j^2))``.

    ``wells`` holds ``(centre_kmh, depth, width_kmh)`` triples (widths > 0). Several wells give
    several local minima, the case where a gradient method such as DP-CSAS can get stuck while
    the grid arg-min cannot. Differentiable (analytic derivative).
    """

    name: str
    baseline: float
    wells: tuple[tuple[float, float, float], ...]

    def __post_init__(self) -> None:
        _require_finite(self.name, baseline=self.baseline)
        for centre, depth, width in self.wells:
            _require_finite(self.name, centre=centre, depth=depth, width=width)
            if width <= 0.0:
                raise CostModelError(f"{self.name}: well width must be > 0")

    @property
    def differentiable(self) -> bool:
        return True

    def __call__(self, speeds: Array) -> Array:
        s = _as_speeds(speeds, self.name)
        out = np.full(s.shape, self.baseline, dtype=np.float64)
        for centre, depth, width in self.wells:
            out -= depth * np.exp(-0.5 * ((s - centre) / width) ** 2)
        return out

    def derivative(self, speeds: Array) -> Array:
        s = _as_speeds(speeds, self.name)
        out = np.zeros(s.shape, dtype=np.float64)
        for centre, depth, width in self.wells:
            z = (s - centre) / width
            out += depth * z / width * np.exp(-0.5 * z**2)
        return out


def _constant(model: CostModel) -> Callable[[], CostModel]:
    return lambda: model


def _step_toll() -> CostModel:
    # R004 has its optimum near 59 km/h; a 30 g/km jump above 50 km/h moves the optimum onto the
    # discontinuity itself (s = 50, where the jump does not yet apply).
    return StepCost("step-toll", TABLE_I["R004"], threshold_kmh=50.0, jump=30.0)


def _bimodal() -> CostModel:
    # Local minimum near 45 km/h, deeper (global) minimum near 95 km/h; stays positive (> 100).
    return GaussianWellsCost("bimodal", 200.0, ((45.0, 40.0, 8.0), (95.0, 50.0, 10.0)))


_REGISTRY: dict[str, Callable[[], CostModel]] = {
    **{name: _constant(model) for name, model in TABLE_I.items()},
    "step-toll": _step_toll,
    "bimodal": _bimodal,
}


def register(name: str, factory: Callable[[], CostModel], *, replace: bool = False) -> None:
    """Make ``factory`` available as ``get_model(name)``.

    Raises :class:`ConfigError` if ``name`` is empty, or already registered and ``replace`` is
    False (so a typo cannot silently shadow a Table I type).
    """
    if not name:
        raise ConfigError("cost model name: must not be empty")
    if name in _REGISTRY and not replace:
        raise ConfigError(f"cost model name: {name!r} is already registered")
    _REGISTRY[name] = factory


def get_model(name: str) -> CostModel:
    """Return the model registered as ``name``; :class:`ConfigError` lists the known names."""
    try:
        factory = _REGISTRY[name]
    except KeyError:
        known = ", ".join(model_names())
        raise ConfigError(f"cost model name: unknown {name!r}; known: {known}") from None
    return factory()


def model_names() -> tuple[str, ...]:
    """The registered names, sorted."""
    return tuple(sorted(_REGISTRY))
