"""Fixed-point encoding of real vectors into the ring Z_2^64.

A real value x is encoded as ``round(x * 2**F) mod 2**64`` (``F`` fractional bits). Negative
values wrap, so numpy's uint64 arithmetic, which wraps for free, adds encoded values exactly.
Decoding reads the ring element as a two's-complement int64 and divides by ``2**F``, which is
correct as long as every partial and final sum stays within ``(-2**63, 2**63)``.
:func:`check_capacity` proves that bound for a configuration before a round runs.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from .errors import ConfigError

RING_BITS = 64
_SIGNED_LIMIT = 2.0 ** (RING_BITS - 1)

U64 = NDArray[np.uint64]
F64 = NDArray[np.float64]


@dataclass(frozen=True, slots=True)
class FixedPoint:
    """A fixed-point codec with ``frac_bits`` fractional bits.

    ``frac_bits`` in [0, 52]: beyond 52 a float64 cannot carry the resolution anyway.
    """

    frac_bits: int = 16

    def __post_init__(self) -> None:
        if isinstance(self.frac_bits, bool) or not isinstance(self.frac_bits, int):
            raise ConfigError(f"frac_bits must be an int, got {type(self.frac_bits).__name__}")
        if not 0 <= self.frac_bits <= 52:
            raise ConfigError(f"frac_bits must be in [0, 52], got {self.frac_bits}")

    @property
    def scale(self) -> float:
        return float(2**self.frac_bits)

    @property
    def max_abs(self) -> float:
        """The largest magnitude whose encoding does not wrap past the int64 range."""
        return (_SIGNED_LIMIT - 1.0) / self.scale

    def encode(self, values: F64) -> U64:
        """Encode a finite float vector; raises ConfigError if a value is out of range."""
        x = np.asarray(values, dtype=np.float64)
        if not np.all(np.isfinite(x)):
            raise ConfigError("cannot encode non-finite values")
        scaled = np.rint(x * self.scale)
        if scaled.size and float(np.max(np.abs(scaled))) >= _SIGNED_LIMIT:
            raise ConfigError(
                f"value magnitude {float(np.max(np.abs(x))):.6g} exceeds the fixed-point range "
                f"{self.max_abs:.6g} for frac_bits={self.frac_bits}"
            )
        return scaled.astype(np.int64).view(np.uint64)

    def decode(self, ring: U64) -> F64:
        """Decode ring elements (two's complement) back to floats."""
        r = np.asarray(ring, dtype=np.uint64)
        return r.view(np.int64).astype(np.float64) / self.scale

    def resolution(self) -> float:
        return 1.0 / self.scale


def check_capacity(codec: FixedPoint, *, max_abs_value: float, parties: int) -> None:
    """Raise ConfigError unless the sum of ``parties`` values of magnitude <= ``max_abs_value``
    (after any mask is applied) decodes without overflow.

    Each party's value is rounded to the nearest step, so a sum can exceed the bound by up to
    ``parties / 2`` steps; the check includes that slack.
    """
    if parties < 1:
        raise ConfigError(f"parties must be >= 1, got {parties}")
    if not np.isfinite(max_abs_value) or max_abs_value < 0:
        raise ConfigError(f"max_abs_value must be finite and >= 0, got {max_abs_value}")
    worst = parties * (max_abs_value * codec.scale + 0.5)
    if worst >= _SIGNED_LIMIT:
        headroom_bits = int(np.floor(np.log2(_SIGNED_LIMIT / (parties * (max_abs_value + 1e-300)))))
        raise ConfigError(
            f"the masked sum of {parties} values up to {max_abs_value:.6g} would overflow the "
            f"ring with frac_bits={codec.frac_bits}; use frac_bits <= {max(headroom_bits, 0)} "
            f"or bound the costs"
        )
