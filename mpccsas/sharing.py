"""Additive secret sharing of ring vectors, and the paper's real-valued splitting.

Ring sharing (what the system uses): ``k - 1`` shares are uniformly random vectors of Z_2^64 and
the last is ``secret - sum(others)``; any ``k - 1`` of them are jointly uniform and independent
of the secret, and all ``k`` add (mod 2^64) to it.

Real-valued splitting (kept only to reproduce the paper's figures): the secret is split into
``k`` non-negative parts that add to it in the reals. A part is bounded by the secret, so a
neighbour holding one learns a lower bound on the value and its order of magnitude.

Randomness is injected. :class:`RingRandom` is any callable that returns ``n`` uniform uint64
values; tests and the paper experiment pass a seeded numpy Generator through
:func:`numpy_source`, node programs pass a CSPRNG (see nodes/).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence

import numpy as np
from numpy.typing import NDArray

from .errors import ConfigError

U64 = NDArray[np.uint64]
F64 = NDArray[np.float64]

RingRandom = Callable[[int], U64]
"""Returns ``n`` independent uniform elements of Z_2^64."""


def numpy_source(rng: np.random.Generator) -> RingRandom:
    """A RingRandom drawing from a numpy Generator: reproducible, NOT cryptographically secure."""

    def draw(n: int) -> U64:
        return rng.integers(0, 2**64, size=n, dtype=np.uint64, endpoint=False)

    return draw


def bytes_source(random_bytes: Callable[[int], bytes]) -> RingRandom:
    """A RingRandom over a byte source such as ``os.urandom`` or ``nacl.utils.random``."""

    def draw(n: int) -> U64:
        return np.frombuffer(random_bytes(8 * n), dtype="<u8").astype(np.uint64)

    return draw


def _check_k(k: int) -> None:
    if isinstance(k, bool) or not isinstance(k, int) or k < 1:
        raise ConfigError(f"number of shares must be an int >= 1, got {k!r}")


def split(secret: U64, k: int, draw: RingRandom) -> list[U64]:
    """Split a ring vector into ``k`` additive shares; ``recombine`` of all of them is ``secret``.

    The first ``k - 1`` shares are fresh uniform vectors; the last absorbs the secret.
    """
    _check_k(k)
    s = np.asarray(secret, dtype=np.uint64)
    shares = [draw(s.size).reshape(s.shape) for _ in range(k - 1)]
    last = s.copy()
    for share in shares:
        last -= share  # wraps mod 2^64 by construction
    shares.append(last)
    return shares


def recombine(shares: Sequence[U64]) -> U64:
    """Add ring shares (mod 2^64). Raises ConfigError on no shares or mismatched shapes."""
    if not shares:
        raise ConfigError("recombine needs at least one share")
    total = np.array(shares[0], dtype=np.uint64, copy=True)
    for share in shares[1:]:
        arr = np.asarray(share, dtype=np.uint64)
        if arr.shape != total.shape:
            raise ConfigError(f"share shapes differ: {arr.shape} vs {total.shape}")
        total += arr
    return total


def split_real(secret: F64, k: int, rng: np.random.Generator) -> list[F64]:
    """The paper's real-valued splitting: ``k`` parts with random proportions adding to ``secret``.

    Proportions are drawn from a flat Dirichlet per grid point, so each part lies between 0
    and the secret: this leaks magnitude and is for reproducing the paper only.
    """
    _check_k(k)
    s = np.asarray(secret, dtype=np.float64)
    weights = rng.dirichlet(np.ones(k), size=s.size).T  # shape (k, M)
    return [s * w.reshape(s.shape) for w in weights]


def recombine_real(shares: Sequence[F64]) -> F64:
    """Add real-valued parts."""
    if not shares:
        raise ConfigError("recombine needs at least one share")
    total: F64 = np.sum(np.stack([np.asarray(s, dtype=np.float64) for s in shares]), axis=0)
    return total
