"""Masks that hide the aggregate curve from the base station without moving its arg-min.

- :class:`AffineMap` is the paper's g(x) = a x + b with a > 0 applied by every vehicle: the
  aggregate becomes a F + N b, whose arg-min is F's.
- :func:`derive_mask` draws a, b and optionally a permutation of the M grid positions per round
  from a group key that the round's members share and the base station does not (the members'
  leader draws it and seals it to them: vehicle.py). The derivation is a keyed BLAKE2b PRF
  (stdlib), so every member computes the same mask and nobody without the key can predict or
  invert it. With the permutation the base station picks the smallest entries of a shuffled
  vector and never learns which speed they belong to.
"""

from __future__ import annotations

import hashlib
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from .errors import ConfigError

F64 = NDArray[np.float64]
I64 = NDArray[np.int64]

GROUP_SECRET_BYTES = 32
# Ranges for per-round mask coefficients: a wide enough spread that the scale carries no
# information, small enough that masked costs stay far inside the ring (see ring.check_capacity).
A_RANGE = (1.0, 16.0)
B_RANGE = (-1.0e4, 1.0e4)


@dataclass(frozen=True, slots=True)
class AffineMap:
    """g(x) = a x + b with a > 0 (a <= 0 would move or flip the arg-min)."""

    a: float = 1.0
    b: float = 0.0

    def __post_init__(self) -> None:
        if not (np.isfinite(self.a) and np.isfinite(self.b)):
            raise ConfigError(f"mapping coefficients must be finite, got a={self.a}, b={self.b}")
        if self.a <= 0:
            raise ConfigError(f"mapping slope a must be > 0 (it preserves the arg-min), got {self.a}")

    def apply(self, values: F64) -> F64:
        return self.a * np.asarray(values, dtype=np.float64) + self.b

    def bound(self, max_abs_value: float) -> float:
        """The largest |g(x)| for |x| <= max_abs_value."""
        return abs(self.a) * max_abs_value + abs(self.b)


@dataclass(frozen=True, slots=True)
class Mask:
    """A per-round mask: the affine map, then a permutation of grid positions.

    ``permutation[j]`` is the grid index whose value lands at wire position j; ``None`` means
    the identity.
    """

    affine: AffineMap = field(default_factory=AffineMap)
    permutation: I64 | None = None

    def apply(self, values: F64) -> F64:
        masked = self.affine.apply(values)
        return masked if self.permutation is None else masked[self.permutation]

    def grid_index(self, wire_index: int) -> int:
        """Map the arg-min position the base station reports back to a grid index."""
        if self.permutation is None:
            return wire_index
        if not 0 <= wire_index < self.permutation.size:
            raise ConfigError(f"wire index {wire_index} outside 0..{self.permutation.size - 1}")
        return int(self.permutation[wire_index])


def _prf(secret: bytes, round_id: int, label: bytes, n: int = 1) -> NDArray[np.uint64]:
    out = np.empty(n, dtype=np.uint64)
    for i in range(n):
        h = hashlib.blake2b(
            label + round_id.to_bytes(8, "little", signed=False) + i.to_bytes(4, "little"),
            key=secret,
            digest_size=8,
        )
        out[i] = int.from_bytes(h.digest(), "little")
    return out


def _unit(x: np.uint64) -> float:
    return float(x >> np.uint64(11)) / float(2**53)


def derive_mask(group_secret: bytes, round_id: int, m: int, *, permute: bool) -> Mask:
    """The mask every holder of ``group_secret`` uses in round ``round_id`` on an M-point grid."""
    if len(group_secret) != GROUP_SECRET_BYTES:
        raise ConfigError(f"group secret must be {GROUP_SECRET_BYTES} bytes, got {len(group_secret)}")
    if round_id < 0:
        raise ConfigError(f"round id must be >= 0, got {round_id}")
    ua, ub = _prf(group_secret, round_id, b"affine", 2)
    a = A_RANGE[0] + (A_RANGE[1] - A_RANGE[0]) * _unit(ua)
    b = B_RANGE[0] + (B_RANGE[1] - B_RANGE[0]) * _unit(ub)
    perm = None
    if permute:
        # Sorting by PRF values gives a uniformly random permutation (ties have negligible odds).
        perm = np.argsort(_prf(group_secret, round_id, b"perm", m), kind="stable").astype(np.int64)
    return Mask(AffineMap(a, b), perm)


def max_mask_bound(max_abs_value: float) -> float:
    """The largest |g(x)| any derived mask can produce for |x| <= max_abs_value."""
    return A_RANGE[1] * max_abs_value + max(abs(B_RANGE[0]), abs(B_RANGE[1]))
