"""Sharing and ring encoding: recombination, uniformity of one share, overflow detection."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy import stats

from mpccsas.errors import ConfigError
from mpccsas.ring import FixedPoint, check_capacity
from mpccsas.sharing import bytes_source, numpy_source, recombine, recombine_real, split, split_real

u64 = st.integers(min_value=0, max_value=2**64 - 1)


@given(st.lists(u64, min_size=1, max_size=30), st.integers(1, 8), st.integers(0, 2**32))
def test_shares_recombine_to_secret(values: list[int], k: int, seed: int) -> None:
    secret = np.array(values, dtype=np.uint64)
    shares = split(secret, k, numpy_source(np.random.default_rng(seed)))
    assert len(shares) == k
    assert np.array_equal(recombine(shares), secret)


@given(st.lists(st.floats(-1e6, 1e6), min_size=1, max_size=30), st.integers(0, 2**32))
def test_fixed_point_round_trip(values: list[float], seed: int) -> None:
    fp = FixedPoint(16)
    x = np.array(values)
    assert np.allclose(fp.decode(fp.encode(x)), x, rtol=0, atol=fp.resolution())


@settings(max_examples=50)
@given(st.lists(st.floats(-1e5, 1e5), min_size=2, max_size=20), st.integers(2, 6), st.integers(0, 2**32))
def test_sum_of_encoded_shares_decodes_to_sum(values: list[float], k: int, seed: int) -> None:
    fp = FixedPoint(20)
    draw = numpy_source(np.random.default_rng(seed))
    x = np.array(values)
    y = -2.5 * x + 7.0  # negative values must wrap and come back
    shares = split(fp.encode(x), k, draw) + split(fp.encode(y), k, draw)
    assert np.allclose(fp.decode(recombine(shares)), x + y, atol=2 * fp.resolution())


def test_one_share_alone_is_secret_independent_and_uniform() -> None:
    """Shares of a tiny and a huge secret must be indistinguishable, and uniform over 2^64."""
    rng = np.random.default_rng(7)
    draw = numpy_source(rng)
    fp = FixedPoint(16)
    n = 4000
    lo = np.array([split(fp.encode(np.array([1.0])), 2, draw)[1][0] for _ in range(n)], dtype=np.uint64)
    hi = np.array([split(fp.encode(np.array([9.9e6])), 2, draw)[1][0] for _ in range(n)], dtype=np.uint64)
    to_unit = lambda a: a.astype(np.float64) / 2.0**64  # noqa: E731
    assert stats.ks_2samp(to_unit(lo), to_unit(hi)).pvalue > 1e-3
    assert stats.kstest(to_unit(lo), "uniform").pvalue > 1e-3
    assert stats.kstest(to_unit(hi), "uniform").pvalue > 1e-3


def test_the_same_test_catches_the_real_valued_splitting() -> None:
    rng = np.random.default_rng(7)
    n = 4000
    lo = np.array([split_real(np.array([1.0]), 2, rng)[1][0] for _ in range(n)])
    hi = np.array([split_real(np.array([9.9e6]), 2, rng)[1][0] for _ in range(n)])
    # The part is bounded by the secret: its distribution reveals the secret's magnitude.
    assert stats.ks_2samp(lo, hi).pvalue < 1e-6
    assert lo.max() <= 1.0 and hi.max() > 1e6
    assert np.allclose(recombine_real(split_real(np.array([3.0, 4.0]), 3, rng)), [3.0, 4.0])


def test_bytes_source_draws_full_width() -> None:
    import os

    draw = bytes_source(os.urandom)
    x = draw(10000)
    assert x.dtype == np.uint64 and x.shape == (10000,)
    assert (x >> np.uint64(63)).mean() == pytest.approx(0.5, abs=0.05)


def test_encode_rejects_out_of_range_and_non_finite() -> None:
    fp = FixedPoint(16)
    with pytest.raises(ConfigError, match="exceeds"):
        fp.encode(np.array([2.0**48]))
    with pytest.raises(ConfigError, match="non-finite"):
        fp.encode(np.array([np.nan]))


def test_capacity_check_raises_before_an_overflow_is_possible() -> None:
    fp = FixedPoint(16)
    check_capacity(fp, max_abs_value=1e6, parties=1000)  # fine: 1e6 * 2^16 * 1000 ~ 6.6e13
    with pytest.raises(ConfigError, match="overflow"):
        check_capacity(fp, max_abs_value=1e12, parties=200)
    # Right at the edge: the check must be conservative, never optimistic.
    n = 2
    limit = (2.0**63) / n / fp.scale
    with pytest.raises(ConfigError):
        check_capacity(fp, max_abs_value=limit, parties=n)
    # and what it accepts really does not overflow
    ok = limit * 0.99
    x = fp.encode(np.array([ok]))
    assert fp.decode(recombine([x, x]))[0] == pytest.approx(2 * ok, rel=1e-9)


@pytest.mark.parametrize("bad", [-1, 53, True, 1.5])
def test_frac_bits_validated(bad: object) -> None:
    with pytest.raises(ConfigError):
        FixedPoint(bad)  # type: ignore[arg-type]


def test_split_validates_k() -> None:
    with pytest.raises(ConfigError):
        split(np.zeros(3, np.uint64), 0, numpy_source(np.random.default_rng()))
    with pytest.raises(ConfigError):
        recombine([])
