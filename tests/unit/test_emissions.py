"""Cost models: values against the paper's formula, derivatives against finite differences."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from mpccsas import emissions
from mpccsas.emissions import (
    CO2_G_PER_WHEEL_JOULE,
    TABLE_I,
    CallableCost,
    CostModel,
    GaussianWellsCost,
    PolynomialCost,
    ScaledCost,
    StepCost,
    TabulatedCost,
    get_model,
    model_names,
    register,
)
from mpccsas.errors import ConfigError, CostModelError

SPEEDS = np.linspace(5.0, 140.0, 271)


def central_difference(model: CostModel, s: np.ndarray, h: float = 1e-4) -> np.ndarray:
    return (model(s + h) - model(s - h)) / (2 * h)


# --- PolynomialCost and Table I --------------------------------------------------------------


def test_table_i_has_the_six_paper_types() -> None:
    assert sorted(TABLE_I) == ["R004", "R005", "R011", "R012", "R018", "R019"]
    r018 = TABLE_I["R018"]
    assert (r018.a, r018.b, r018.c, r018.d) == (3.7473e3, 1.6774e2, -8.5270e-1, 1.0318e-2)
    assert (r018.e, r018.f, r018.g, r018.k) == (0.0, 0.0, 0.0, 1.0)


def test_table_i_is_read_only() -> None:
    with pytest.raises(TypeError):
        TABLE_I["R004"] = TABLE_I["R005"]  # type: ignore[index]


def test_table_i_matches_the_paper_formula() -> None:
    # The paper writes f(s) = (a + b s + c s^2 + d s^3) / s; evaluate it literally.
    a, b, c, d = 2.5324e3, 1.1834e2, -4.3167e-1, 6.6776e-3
    expected = (a + b * SPEEDS + c * SPEEDS**2 + d * SPEEDS**3) / SPEEDS
    np.testing.assert_allclose(TABLE_I["R011"](SPEEDS), expected, rtol=1e-12)


def test_polynomial_with_all_terms_matches_direct_formula() -> None:
    m = PolynomialCost("p", 100.0, 2.0, 0.3, -0.01, 1e-4, -2e-7, 3e-10, k=1.7)
    s = SPEEDS
    direct = 1.7 * (100 + 2 * s + 0.3 * s**2 - 0.01 * s**3 + 1e-4 * s**4 - 2e-7 * s**5) / s
    direct += 1.7 * 3e-10 * s**6 / s
    np.testing.assert_allclose(m(s), direct, rtol=1e-11)


@pytest.mark.parametrize("seed", range(5))
def test_polynomial_derivative_matches_finite_differences(seed: int) -> None:
    rng = np.random.default_rng(seed)
    coef = rng.normal(size=8) * np.array([1e3, 1e2, 1.0, 1e-2, 1e-4, 1e-6, 1e-8, 1.0])
    m = PolynomialCost("p", *coef)
    np.testing.assert_allclose(m.derivative(SPEEDS), central_difference(m, SPEEDS), rtol=1e-5, atol=1e-6)


def test_polynomial_keeps_shape_and_dtype() -> None:
    s = SPEEDS[:12].reshape(3, 4)
    out = TABLE_I["R004"](s)
    assert out.shape == (3, 4)
    assert out.dtype == np.float64
    assert TABLE_I["R004"].derivative(s).shape == (3, 4)


@pytest.mark.parametrize("bad", [0.0, -1.0, math.nan, math.inf])
def test_polynomial_refuses_bad_speeds(bad: float) -> None:
    m = TABLE_I["R004"]
    with pytest.raises(CostModelError):
        m(np.array([50.0, bad]))
    with pytest.raises(CostModelError):
        m.derivative(np.array([bad]))


def test_polynomial_refuses_non_finite_coefficients() -> None:
    with pytest.raises(CostModelError, match="d must be finite"):
        PolynomialCost("p", 1.0, 1.0, 1.0, math.nan)


# --- TabulatedCost -----------------------------------------------------------------------------


def table() -> TabulatedCost:
    return TabulatedCost("t", (10.0, 20.0, 40.0), (300.0, 200.0, 260.0))


def test_table_hits_knots_and_interpolates_linearly() -> None:
    t = table()
    np.testing.assert_array_equal(t(np.array([10.0, 20.0, 40.0])), [300.0, 200.0, 260.0])
    np.testing.assert_allclose(t(np.array([15.0, 30.0, 25.0])), [250.0, 230.0, 215.0])
    assert not t.differentiable
    with pytest.raises(CostModelError, match="no derivative"):
        t.derivative(np.array([15.0]))


@pytest.mark.parametrize("outside", [9.999, 40.001, -5.0])
def test_table_refuses_to_extrapolate(outside: float) -> None:
    with pytest.raises(CostModelError, match="outside the table range"):
        table()(np.array([15.0, outside]))


@pytest.mark.parametrize(
    ("speeds", "costs", "match"),
    [
        ((10.0, 20.0), (1.0,), "differ in length"),
        ((10.0,), (1.0,), "at least 2"),
        ((10.0, 10.0), (1.0, 2.0), "strictly increasing"),
        ((20.0, 10.0), (1.0, 2.0), "strictly increasing"),
        ((10.0, math.inf), (1.0, 2.0), "finite"),
        ((10.0, 20.0), (1.0, math.nan), "finite"),
    ],
)
def test_table_validation(speeds: tuple[float, ...], costs: tuple[float, ...], match: str) -> None:
    with pytest.raises(CostModelError, match=match):
        TabulatedCost("t", speeds, costs)


def test_table_from_arrays() -> None:
    t = TabulatedCost.from_arrays("t", np.array([10, 20, 40]), [300, 200, 260])
    assert t == table()
    assert all(type(x) is float for x in t.speeds_kmh + t.costs)
    with pytest.raises(CostModelError, match="1-D"):
        TabulatedCost.from_arrays("t", np.ones((2, 2)), np.ones((2, 2)))


def test_table_sampled_from_a_polynomial_approximates_it() -> None:
    knots = np.linspace(5.0, 140.0, 136)
    t = TabulatedCost.from_arrays("r004-table", knots, TABLE_I["R004"](knots))
    np.testing.assert_allclose(t(SPEEDS), TABLE_I["R004"](SPEEDS), rtol=1e-2)


# --- CallableCost --------------------------------------------------------------------------------


def test_callable_vectorised() -> None:
    m = CallableCost("sq", lambda s: (s - 60.0) ** 2, lambda s: 2 * (s - 60.0))
    np.testing.assert_allclose(m(np.array([50.0, 60.0])), [100.0, 0.0])
    assert m.differentiable
    np.testing.assert_allclose(m.derivative(np.array([50.0])), [-20.0])


def test_callable_scalar_only_functions_are_applied_elementwise() -> None:
    # math.sqrt rejects arrays; "if s > 50" is ambiguous on arrays. Both must still work.
    root = CallableCost("root", math.sqrt)
    np.testing.assert_allclose(root(np.array([4.0, 9.0])), [2.0, 3.0])

    def toll(s: float) -> float:
        return 100.0 + (25.0 if s > 50 else 0.0)

    m = CallableCost("toll", toll)
    np.testing.assert_array_equal(m(np.array([[40.0, 50.0], [50.5, 90.0]])), [[100, 100], [125, 125]])
    assert not m.differentiable
    with pytest.raises(CostModelError, match="no derivative"):
        m.derivative(np.array([40.0]))


def test_callable_constant_returning_scalar_is_broadcast_elementwise() -> None:
    m = CallableCost("const", lambda s: 7.0)
    np.testing.assert_array_equal(m(np.array([10.0, 20.0, 30.0])), [7.0, 7.0, 7.0])


def test_callable_wrong_shape_or_non_finite_or_failing() -> None:
    with pytest.raises(CostModelError, match="evaluation failed"):
        CallableCost("pair", lambda s: np.array([1.0, 2.0]))(np.array([10.0, 20.0, 30.0]))
    with pytest.raises(CostModelError, match="non-finite"):
        CallableCost("nan", lambda s: s * math.nan)(np.array([10.0]))

    def boom(s: float) -> float:
        raise RuntimeError("sensor offline")

    with pytest.raises(CostModelError, match="sensor offline"):
        CallableCost("boom", boom)(np.array([10.0]))


# --- ScaledCost, StepCost, GaussianWellsCost ---------------------------------------------------


def test_scaled_cost_load_and_grade() -> None:
    base = TABLE_I["R012"]
    m = ScaledCost(base, load_factor=1.2, grade_pct=2.0, mass_kg=1500.0)
    # Climbing 2 % over 1 km lifts 1500 kg by 20 m: 1500 * 9.81 * 20 J = 294.3 kJ.
    climb = 294_300.0 * CO2_G_PER_WHEEL_JOULE
    assert m.grade_term == pytest.approx(climb)
    assert climb == pytest.approx(79.461)
    np.testing.assert_allclose(m(SPEEDS), 1.2 * base(SPEEDS) + climb)
    np.testing.assert_allclose(m.derivative(SPEEDS), 1.2 * base.derivative(SPEEDS))
    assert m.differentiable
    assert "R012" in m.name


def test_scaled_cost_downhill_adds_nothing_and_grade_keeps_the_argmin() -> None:
    base = TABLE_I["R004"]
    np.testing.assert_allclose(ScaledCost(base, grade_pct=-3.0)(SPEEDS), base(SPEEDS))
    assert np.argmin(ScaledCost(base, grade_pct=5.0)(SPEEDS)) == np.argmin(base(SPEEDS))


def test_scaled_cost_validation_and_differentiability() -> None:
    with pytest.raises(CostModelError, match="load_factor"):
        ScaledCost(TABLE_I["R004"], load_factor=0.0)
    with pytest.raises(CostModelError, match="grade_pct must be finite"):
        ScaledCost(TABLE_I["R004"], grade_pct=math.nan)
    assert not ScaledCost(table()).differentiable
    with pytest.raises(CostModelError):
        ScaledCost(table()).derivative(np.array([15.0]))


def test_step_cost_jumps_strictly_above_threshold() -> None:
    base = TABLE_I["R004"]
    m = StepCost("s", base, threshold_kmh=50.0, jump=30.0)
    s = np.array([49.0, 50.0, 50.0001, 80.0])
    np.testing.assert_allclose(m(s) - base(s), [0.0, 0.0, 30.0, 30.0])
    assert not m.differentiable
    with pytest.raises(CostModelError):
        m.derivative(s)


def test_gaussian_wells_derivative_and_two_minima() -> None:
    m = get_model("bimodal")
    assert isinstance(m, GaussianWellsCost)
    np.testing.assert_allclose(m.derivative(SPEEDS), central_difference(m, SPEEDS), atol=1e-6)
    f = m(np.linspace(5.0, 140.0, 2701))
    interior = np.flatnonzero((f[1:-1] < f[:-2]) & (f[1:-1] < f[2:])) + 1
    assert len(interior) == 2
    assert np.all(f > 0)
    with pytest.raises(CostModelError, match="width"):
        GaussianWellsCost("w", 1.0, ((50.0, 1.0, 0.0),))


# --- registry -------------------------------------------------------------------------------


@pytest.fixture
def isolated_registry(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(emissions, "_REGISTRY", dict(emissions._REGISTRY))


def test_registry_names_and_lookup() -> None:
    names = model_names()
    assert set(TABLE_I) | {"step-toll", "bimodal"} <= set(names)
    assert list(names) == sorted(names)
    assert get_model("R019") is TABLE_I["R019"]
    for name in names:
        assert get_model(name).name == name


def test_unknown_name_lists_known_ones() -> None:
    with pytest.raises(ConfigError, match=r"unknown 'R999'.*R004.*bimodal"):
        get_model("R999")


@pytest.mark.usefixtures("isolated_registry")
def test_register_and_refuse_duplicates() -> None:
    mine = CallableCost("mine", lambda s: s)
    register("mine", lambda: mine)
    assert get_model("mine") is mine
    with pytest.raises(ConfigError, match="already registered"):
        register("R004", lambda: mine)
    register("R004", lambda: mine, replace=True)
    assert get_model("R004") is mine
    with pytest.raises(ConfigError, match="empty"):
        register("", lambda: mine)


def test_registry_fixture_did_not_leak() -> None:
    assert "mine" not in model_names()
    assert get_model("R004") is TABLE_I["R004"]


@given(st.floats(min_value=0.1, max_value=500.0))
def test_every_named_model_is_finite_on_positive_speeds(speed: float) -> None:
    for name in model_names():
        assert np.isfinite(get_model(name)(np.array([speed]))).all()
