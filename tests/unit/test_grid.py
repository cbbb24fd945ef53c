"""SpeedGrid: validation naming the field, exact end points, index look-ups."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from mpccsas.errors import ConfigError
from mpccsas.grid import SpeedGrid


def test_default_is_the_papers_grid() -> None:
    g = SpeedGrid()
    s = g.speeds()
    assert (g.lo_kmh, g.hi_kmh, g.m) == (5.0, 140.0, 100)
    assert s.dtype == np.float64
    assert len(s) == 100
    assert s[0] == 5.0
    assert s[-1] == 140.0
    np.testing.assert_allclose(np.diff(s), 135.0 / 99.0)
    assert g.step_kmh == pytest.approx(135.0 / 99.0)
    # The paper's case-1 optimum sits at index 47 of this grid: 5 + 47 * 135 / 99.
    assert g.speed_at(47) == pytest.approx(69.0909, abs=1e-4)


def test_frozen_and_slotted() -> None:
    g = SpeedGrid()
    with pytest.raises(dataclasses.FrozenInstanceError):
        g.m = 3  # type: ignore[misc]
    assert not hasattr(g, "__dict__")


def test_speeds_returns_a_fresh_array() -> None:
    g = SpeedGrid(10.0, 20.0, 3)
    a = g.speeds()
    a[0] = -1.0
    np.testing.assert_array_equal(g.speeds(), [10.0, 15.0, 20.0])


@pytest.mark.parametrize(
    ("kwargs", "field"),
    [
        ({"m": 1}, "m"),
        ({"m": 0}, "m"),
        ({"m": True}, "m"),
        ({"m": 10.0}, "m"),
        ({"lo_kmh": 0.0}, "lo_kmh"),
        ({"lo_kmh": -5.0}, "lo_kmh"),
        ({"lo_kmh": math.nan}, "lo_kmh"),
        ({"lo_kmh": "5"}, "lo_kmh"),
        ({"hi_kmh": math.inf}, "hi_kmh"),
        ({"hi_kmh": 5.0}, "hi_kmh"),
        ({"lo_kmh": 50.0, "hi_kmh": 40.0}, "hi_kmh"),
        ({"hi_kmh": False}, "hi_kmh"),
    ],
)
def test_validation_names_the_field(kwargs: dict[str, object], field: str) -> None:
    with pytest.raises(ConfigError, match=rf"^{field}:"):
        SpeedGrid(**kwargs)  # type: ignore[arg-type]


def test_int_bounds_are_accepted() -> None:
    g = SpeedGrid(10, 30, 3)
    assert type(g.lo_kmh) is float
    assert type(g.hi_kmh) is float
    np.testing.assert_array_equal(g.speeds(), [10.0, 20.0, 30.0])


def test_speed_at_bounds() -> None:
    g = SpeedGrid(10.0, 20.0, 11)
    assert g.speed_at(0) == 10.0
    assert g.speed_at(10) == 20.0
    assert g.speed_at(np.int64(3)) == pytest.approx(13.0)  # type: ignore[arg-type]
    for bad in (-1, 11, 100):
        with pytest.raises(IndexError):
            g.speed_at(bad)
    with pytest.raises(TypeError):
        g.speed_at(True)
    with pytest.raises(TypeError):
        g.speed_at(2.0)  # type: ignore[arg-type]


def test_nearest_index_clamps_and_breaks_ties_low() -> None:
    g = SpeedGrid(10.0, 20.0, 3)  # 10, 15, 20
    assert g.nearest_index(-100.0) == 0
    assert g.nearest_index(1e9) == 2
    assert g.nearest_index(12.4) == 0
    assert g.nearest_index(12.5) == 0  # exactly between 10 and 15
    assert g.nearest_index(12.6) == 1
    assert g.nearest_index(17.5) == 1
    with pytest.raises(ValueError):
        g.nearest_index(math.nan)


@given(
    lo=st.floats(1.0, 100.0),
    width=st.floats(1.0, 200.0),
    m=st.integers(2, 300),
    data=st.data(),
)
def test_nearest_index_inverts_speed_at(lo: float, width: float, m: int, data: st.DataObject) -> None:
    g = SpeedGrid(lo, lo + width, m)
    i = data.draw(st.integers(0, m - 1))
    assert g.nearest_index(g.speed_at(i)) == i


@given(speed=st.floats(-50.0, 300.0))
def test_nearest_index_is_nearest(speed: float) -> None:
    g = SpeedGrid()
    s = g.speeds()
    i = g.nearest_index(speed)
    assert abs(s[i] - speed) <= np.min(np.abs(s - speed))
