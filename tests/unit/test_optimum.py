"""Optima of summed costs: the paper's case 1, non-convex and discontinuous sums, metrics."""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from mpccsas.emissions import (
    TABLE_I,
    CallableCost,
    CostModel,
    GaussianWellsCost,
    StepCost,
    get_model,
)
from mpccsas.errors import ConfigError, CostModelError
from mpccsas.grid import SpeedGrid
from mpccsas.optimum import (
    Optimum,
    continuous_optimum,
    cost_accuracy,
    grid_optimum,
    speed_accuracy,
    total_cost,
)

CASE_1 = list(TABLE_I.values())


def brute_force(models: Sequence[CostModel], lo: float, hi: float, n: int = 400_001) -> float:
    """The arg-min on a very fine scan: independent of the solver's scan-and-refine."""
    s = np.linspace(lo, hi, n)
    f = sum(m(s) for m in models)
    return float(s[int(np.argmin(f))])


def test_case_1_grid_optimum_is_the_papers_69_09() -> None:
    index, speed = grid_optimum(CASE_1, SpeedGrid(5.0, 140.0, 100))
    assert index == 47
    assert speed == pytest.approx(69.09, abs=0.005)


def test_case_1_continuous_optimum_is_stationary_and_beats_the_grid() -> None:
    opt = continuous_optimum(CASE_1, 5.0, 140.0)
    grid_speed = grid_optimum(CASE_1, SpeedGrid())[1]
    # Within one grid step of the grid optimum, and F' = sum f_i' vanishes there.
    assert abs(opt.speed_kmh - grid_speed) < 135.0 / 99.0
    slope = sum(float(m.derivative(np.array([opt.speed_kmh]))[0]) for m in CASE_1)
    assert abs(slope) < 1e-6
    assert opt.cost <= float(total_cost(CASE_1, np.array([grid_speed]))[0])
    assert opt.cost == pytest.approx(float(total_cost(CASE_1, np.array([opt.speed_kmh]))[0]))
    assert opt.speed_kmh == pytest.approx(brute_force(CASE_1, 5.0, 140.0), abs=1e-3)


def test_known_minimiser_of_a_parabola() -> None:
    m = CallableCost("parabola", lambda s: (s - 73.3) ** 2 + 10.0)
    opt = continuous_optimum([m], 5.0, 140.0)
    assert opt.speed_kmh == pytest.approx(73.3, abs=1e-6)
    assert opt.cost == pytest.approx(10.0, abs=1e-9)
    assert isinstance(opt, Optimum)


def test_discontinuous_optimum_sits_on_the_jump() -> None:
    # R004 decreases up to ~59 km/h, and the toll applies strictly above 50, so the minimum is 50.
    opt = continuous_optimum([get_model("step-toll")], 5.0, 140.0)
    assert opt.speed_kmh == pytest.approx(50.0, abs=1e-4)
    assert opt.speed_kmh <= 50.0  # on the cheap side of the jump
    assert opt.cost == pytest.approx(float(TABLE_I["R004"](np.array([50.0]))[0]))


def test_non_convex_optimum_is_global() -> None:
    opt = continuous_optimum([get_model("bimodal")], 5.0, 140.0)
    assert opt.speed_kmh == pytest.approx(95.0, abs=1e-3)  # the deeper well, not 45


def test_narrow_deep_well_beats_a_wide_shallow_one() -> None:
    # A local method started in the wide basin would stay there; the scan must not.
    m = GaussianWellsCost("narrow", 100.0, ((40.0, 20.0, 15.0), (120.0, 30.0, 0.5)))
    opt = continuous_optimum([m], 5.0, 140.0)
    assert opt.speed_kmh == pytest.approx(brute_force([m], 5.0, 140.0), abs=1e-3)
    assert opt.speed_kmh == pytest.approx(120.0, abs=0.05)


def test_mixed_sum_of_smooth_discontinuous_and_non_convex() -> None:
    toll = StepCost("toll-80", TABLE_I["R018"], threshold_kmh=80.0, jump=15.0)
    models: list[CostModel] = [*CASE_1, toll, get_model("bimodal")]
    opt = continuous_optimum(models, 5.0, 140.0)
    assert opt.speed_kmh == pytest.approx(brute_force(models, 5.0, 140.0), abs=1e-3)


def test_boundary_optima_and_ties() -> None:
    falling = CallableCost("falling", lambda s: 1000.0 / s)
    assert continuous_optimum([falling], 5.0, 140.0).speed_kmh == pytest.approx(140.0)
    rising = CallableCost("rising", lambda s: s)
    assert continuous_optimum([rising], 5.0, 140.0).speed_kmh == pytest.approx(5.0)
    flat = CallableCost("flat", lambda s: np.full_like(s, 3.0))
    assert continuous_optimum([flat], 5.0, 140.0).speed_kmh == 5.0
    # on the grid the protocol's tie rule applies: the highest speed among equals
    assert grid_optimum([flat], SpeedGrid()) == (99, 140.0)


def test_grid_optimum_matches_a_direct_argmin() -> None:
    rng = np.random.default_rng(7)
    grid = SpeedGrid(20.0, 130.0, 23)
    for _ in range(20):
        picks = [CASE_1[i] for i in rng.integers(0, len(CASE_1), size=rng.integers(1, 10))]
        s = grid.speeds()
        expected = int(np.argmin(np.sum([m(s) for m in picks], axis=0)))
        assert grid_optimum(picks, grid) == (expected, float(s[expected]))


def test_errors() -> None:
    with pytest.raises(ConfigError, match="models"):
        continuous_optimum([], 5.0, 140.0)
    with pytest.raises(ConfigError, match="hi_kmh"):
        continuous_optimum(CASE_1, 50.0, 50.0)
    with pytest.raises(ConfigError, match="scan_points"):
        continuous_optimum(CASE_1, 5.0, 140.0, scan_points=2)
    with pytest.raises(ConfigError, match="refine"):
        continuous_optimum(CASE_1, 5.0, 140.0, refine=0)
    with pytest.raises(CostModelError):  # the polynomial's pole at 0 is outside its domain
        continuous_optimum(CASE_1, 0.0, 140.0)


# --- metrics -----------------------------------------------------------------------------------


def test_speed_accuracy_values() -> None:
    assert speed_accuracy(69.09, 69.09) == 1.0
    assert speed_accuracy(60.0, 80.0) == pytest.approx(0.75)
    assert speed_accuracy(100.0, 80.0) == pytest.approx(0.75)
    assert speed_accuracy(200.0, 50.0) == pytest.approx(-2.0)  # not clipped
    for bad in ((1.0, 0.0), (1.0, -3.0), (math.nan, 1.0), (1.0, math.inf)):
        with pytest.raises(ValueError):
            speed_accuracy(*bad)


@given(s_star=st.floats(0.1, 500.0), frac=st.floats(0.0, 2.0))
def test_speed_accuracy_in_unit_interval_within_twice_the_optimum(s_star: float, frac: float) -> None:
    acc = speed_accuracy(frac * s_star, s_star)
    assert -1e-12 <= acc <= 1.0
    assert (acc == 1.0) == (frac * s_star == s_star)


@given(s_hat=st.floats(5.0, 140.0))
def test_cost_accuracy_at_most_one_against_the_true_optimum(s_hat: float) -> None:
    s_star = continuous_optimum(CASE_1, 5.0, 140.0).speed_kmh
    acc = cost_accuracy(CASE_1, s_hat, s_star)
    assert 0.0 < acc <= 1.0 + 1e-12


def test_cost_accuracy_values_and_non_positive_costs() -> None:
    assert cost_accuracy(CASE_1, 69.0, 69.0) == 1.0
    f = CallableCost("lin", lambda s: s)
    assert cost_accuracy([f], 40.0, 10.0) == pytest.approx(0.25)
    signed = CallableCost("signed", lambda s: s - 50.0)
    with pytest.raises(CostModelError, match="positive"):
        cost_accuracy([signed], 60.0, 40.0)
    with pytest.raises(CostModelError, match="positive"):
        cost_accuracy([signed], 40.0, 60.0)
