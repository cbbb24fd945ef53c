"""The speed grid: the M candidate speeds on which every vehicle evaluates its cost.

All members of a round must evaluate on exactly the same grid, so the grid is a small frozen
value (it travels in the round announce) and ``speeds()`` is the one place that turns it into
numbers.
"""

from __future__ import annotations

import math
import operator
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from mpccsas.errors import ConfigError

__all__ = ["SpeedGrid"]


def _real(field: str, value: object) -> float:
    # A bool is an int in Python, but True km/h is a bug, not a speed.
    if isinstance(value, bool) or not isinstance(value, int | float):
        raise ConfigError(f"{field}: must be a number, got {type(value).__name__}")
    if not math.isfinite(value):
        raise ConfigError(f"{field}: must be finite, got {value!r}")
    return float(value)


@dataclass(frozen=True, slots=True)
class SpeedGrid:
    """``m`` evenly spaced speeds from ``lo_kmh`` to ``hi_kmh`` inclusive (``np.linspace``).

    Validated on construction: ``lo_kmh`` and ``hi_kmh`` finite numbers with
    ``0 < lo_kmh < hi_kmh``, ``m`` an int (not a bool) with ``m >= 2``. A violation raises
    :class:`ConfigError` naming the field. The default is the paper's 5..140 km/h, 100 points.
    """

    lo_kmh: float = 5.0
    hi_kmh: float = 140.0
    m: int = 100

    def __post_init__(self) -> None:
        lo = _real("lo_kmh", self.lo_kmh)
        hi = _real("hi_kmh", self.hi_kmh)
        if isinstance(self.m, bool) or not isinstance(self.m, int):
            raise ConfigError(f"m: must be an int, got {type(self.m).__name__}")
        if self.m < 2:
            raise ConfigError(f"m: must be >= 2, got {self.m}")
        if lo <= 0.0:
            raise ConfigError(f"lo_kmh: must be > 0, got {lo}")
        if hi <= lo:
            raise ConfigError(f"hi_kmh: must be > lo_kmh ({lo}), got {hi}")
        # Store ints as floats so every grid that compares equal also encodes the same.
        object.__setattr__(self, "lo_kmh", lo)
        object.__setattr__(self, "hi_kmh", hi)

    @property
    def step_kmh(self) -> float:
        """Spacing between neighbouring speeds."""
        return (self.hi_kmh - self.lo_kmh) / (self.m - 1)

    def speeds(self) -> NDArray[np.float64]:
        """The grid as a fresh float64 array of length ``m`` (ends exactly ``lo``, ``hi``)."""
        return np.linspace(self.lo_kmh, self.hi_kmh, self.m, dtype=np.float64)

    def speed_at(self, index: int) -> float:
        """The speed at ``index`` (``0 <= index < m``; negative indices are refused).

        Raises :class:`TypeError` for a non-integer (or bool) index and :class:`IndexError`
        outside the range, like a sequence, since an index from elsewhere must never wrap.
        """
        if isinstance(index, bool):
            raise TypeError("index: must be an int, got bool")
        i = operator.index(index)
        if not 0 <= i < self.m:
            raise IndexError(f"index: must be in [0, {self.m}), got {i}")
        return float(self.speeds()[i])

    def nearest_index(self, speed_kmh: float) -> int:
        """Index of the grid speed closest to ``speed_kmh``; ties go to the lower index.

        Speeds outside the grid map to the nearest end. Raises :class:`ValueError` for a
        non-finite speed.
        """
        s = float(speed_kmh)
        if not math.isfinite(s):
            raise ValueError(f"speed_kmh: must be finite, got {speed_kmh!r}")
        # argmin over the actual linspace values (not round((s - lo) / step)) so the answer
        # agrees with speeds() to the last bit; m is small, O(m) is nothing.
        return int(np.argmin(np.abs(self.speeds() - s)))
