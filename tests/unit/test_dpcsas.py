"""DP-CSAS baseline: convergence to the optimum, the mu bound, and what it refuses."""

from __future__ import annotations

import re

import numpy as np
import pytest

from mpccsas.dpcsas import (
    curvature_bound,
    mixing_matrix,
    mu_bound,
    run_dpcsas,
    sweep_mu,
)
from mpccsas.emissions import TABLE_I, CallableCost, ScaledCost, TabulatedCost, get_model
from mpccsas.errors import ConfigError, CostModelError
from mpccsas.optimum import continuous_optimum

CASE_1 = list(TABLE_I.values())
LO, HI = 5.0, 140.0


def ring(n: int) -> np.ndarray:
    """Directed ring: vehicle i hears vehicle i + 1 only (strongly connected, not symmetric)."""
    adj = np.zeros((n, n), dtype=bool)
    adj[np.arange(n), (np.arange(n) + 1) % n] = True
    return adj


def test_mixing_matrix_is_row_stochastic_with_self_loops() -> None:
    adj = np.array([[False, True, True], [False, False, False], [True, False, False]])
    p = mixing_matrix(adj)
    np.testing.assert_allclose(p, np.array([[1 / 3, 1 / 3, 1 / 3], [0, 1, 0], [0.5, 0, 0.5]]))
    np.testing.assert_allclose(p.sum(axis=1), 1.0)


@pytest.mark.parametrize(
    "adj",
    [np.ones((2, 3), dtype=bool), np.zeros((0, 0), dtype=bool), np.eye(3), np.ones(3, dtype=bool)],
)
def test_mixing_matrix_validation(adj: np.ndarray) -> None:
    with pytest.raises(ConfigError, match="adjacency"):
        mixing_matrix(adj)


def test_curvature_bound_matches_the_analytic_maximum() -> None:
    # For a + b s + c s^2 + d s^3 over s: f'' = 2a / s^3 + 2d, largest at the low end.
    total = 0.0
    for m in CASE_1:
        exact = 2 * m.a / LO**3 + 2 * m.d
        assert curvature_bound(m, LO, HI) == pytest.approx(exact, rel=1e-3)
        total += exact
    assert mu_bound(CASE_1, LO, HI) == pytest.approx(2.0 / total, rel=1e-3)


def test_converges_to_the_continuous_optimum_on_table_i() -> None:
    s_star = continuous_optimum(CASE_1, LO, HI).speed_kmh
    s0 = np.array([20.0, 40.0, 60.0, 80.0, 100.0, 120.0])
    res = run_dpcsas(CASE_1, ring(6), s0=s0, lo=LO, hi=HI, mu_fraction=0.9, tol=1e-5)
    assert res.converged
    assert np.max(np.abs(res.speeds - s_star)) < 0.05
    assert np.ptp(res.speeds) < 1e-5
    assert res.mu == pytest.approx(0.9 * mu_bound(CASE_1, LO, HI))
    assert res.history[0] == pytest.approx(70.0)
    assert res.history[-1] == pytest.approx(res.mean_speed)
    assert len(res.history) == res.iterations + 1
    assert not res.speeds.flags.writeable


def test_repeated_model_objects_give_the_same_run_as_distinct_copies() -> None:
    # The run groups vehicles by model object; equal-but-distinct copies must not change it.
    shared = [TABLE_I["R004"]] * 3 + [TABLE_I["R019"]] * 3
    copies = [ScaledCost(m) for m in shared]
    kwargs = {"s0": np.linspace(50.0, 80.0, 6), "lo": LO, "hi": HI, "mu_fraction": 0.9}
    a = run_dpcsas(shared, ring(6), **kwargs)  # type: ignore[arg-type]
    b = run_dpcsas(copies, ring(6), **kwargs)  # type: ignore[arg-type]
    assert a.iterations == b.iterations
    np.testing.assert_allclose(a.speeds, b.speeds, rtol=1e-12)


def test_smaller_mu_needs_more_iterations() -> None:
    models = CASE_1[:3]
    results = sweep_mu(models, ring(3), [0.9, 0.5, 0.2], s0=80.0, lo=LO, hi=HI, tol=1e-3)
    assert all(r.converged for r in results)
    mus = [r.mu for r in results]
    iterations = [r.iterations for r in results]
    assert mus == sorted(mus, reverse=True)
    assert iterations == sorted(iterations)
    assert iterations[0] < iterations[-1]


def test_clipping_keeps_speeds_in_range_and_finds_a_boundary_optimum() -> None:
    # 1000 / s falls all the way to hi, so the constrained optimum is hi itself.
    falling = CallableCost("falling", lambda s: 1000.0 / s, lambda s: -1000.0 / s**2)
    res = run_dpcsas([falling, falling], ring(2), s0=50.0, lo=LO, hi=HI, mu_fraction=0.9)
    assert res.converged
    np.testing.assert_array_equal(res.speeds, [HI, HI])
    assert max(res.history) <= HI


def test_non_convex_cost_can_trap_dpcsas_in_a_local_minimum() -> None:
    # The protocol's arg-min finds the global 95 km/h; gradient descent from 40 stops near 45.
    bimodal = get_model("bimodal")
    res = run_dpcsas([bimodal], ring(1), s0=40.0, lo=LO, hi=HI, mu_fraction=0.9, tol=1e-8)
    assert res.converged
    assert res.speeds[0] == pytest.approx(45.0, abs=0.1)
    assert continuous_optimum([bimodal], LO, HI).speed_kmh == pytest.approx(95.0, abs=1e-3)


def test_disconnected_graph_never_reaches_consensus() -> None:
    adj = np.zeros((2, 2), dtype=bool)  # nobody hears anybody
    res = run_dpcsas(CASE_1[:2], adj, s0=np.array([30.0, 90.0]), lo=LO, hi=HI, mu_fraction=0.9, max_iter=3000)
    assert not res.converged
    assert res.iterations == 3000
    assert np.ptp(res.speeds) > 1.0


def test_history_is_thinned_and_ends_with_the_final_mean() -> None:
    res = run_dpcsas(CASE_1, ring(6), s0=100.0, lo=LO, hi=HI, max_iter=250, history_stride=100)
    assert res.iterations == 250
    assert not res.converged
    assert len(res.history) == 4  # iterations 0, 100, 200 and the final 250
    assert res.history[-1] == pytest.approx(res.mean_speed)


@pytest.mark.parametrize(
    "model",
    [
        TabulatedCost("sumo-table", (5.0, 140.0), (300.0, 200.0)),
        get_model("step-toll"),
        CallableCost("kinked", lambda s: abs(s - 60.0) + 100.0),
        ScaledCost(TabulatedCost("scaled-table", (5.0, 140.0), (300.0, 200.0))),
    ],
)
def test_refuses_non_differentiable_models_by_name(model: object) -> None:
    models = [TABLE_I["R004"], model]
    name = model.name  # type: ignore[attr-defined]
    with pytest.raises(CostModelError, match=re.escape(f"'{name}' is not differentiable")):
        run_dpcsas(models, ring(2), s0=60.0, lo=LO, hi=HI)  # type: ignore[arg-type]
    with pytest.raises(CostModelError, match="not differentiable"):
        curvature_bound(model, LO, HI)  # type: ignore[arg-type]


@pytest.mark.parametrize("factor", [1.0, 1.01, 10.0, 0.0, -0.5])
def test_mu_outside_the_bound_is_rejected(factor: float) -> None:
    bound = mu_bound(CASE_1, LO, HI)
    with pytest.raises(ConfigError, match="mu"):
        run_dpcsas(CASE_1, ring(6), s0=60.0, lo=LO, hi=HI, mu=factor * bound)


def test_mu_inside_the_bound_is_used_as_given() -> None:
    mu = 0.3 * mu_bound(CASE_1, LO, HI)
    res = run_dpcsas(CASE_1, ring(6), s0=60.0, lo=LO, hi=HI, mu=mu, max_iter=5)
    assert res.mu == mu


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"mu_fraction": 1.0}, "mu_fraction"),
        ({"mu_fraction": 0.0}, "mu_fraction"),
        ({"tol": 0.0}, "tol"),
        ({"max_iter": 0}, "max_iter"),
        ({"s0": 200.0}, "s0"),
        ({"s0": np.array([60.0, 60.0])}, "s0|broadcast"),
        ({"lo": 0.0}, "lo"),
    ],
)
def test_argument_validation(kwargs: dict[str, object], match: str) -> None:
    args: dict[str, object] = {"s0": 60.0, "lo": LO, "hi": HI} | kwargs
    with pytest.raises((ConfigError, ValueError), match=match):
        run_dpcsas(CASE_1, ring(6), **args)  # type: ignore[arg-type]


def test_adjacency_must_match_the_fleet() -> None:
    with pytest.raises(ConfigError, match="adjacency"):
        run_dpcsas(CASE_1, ring(5), s0=60.0, lo=LO, hi=HI)
    with pytest.raises(ConfigError, match="models"):
        run_dpcsas([], ring(1), s0=60.0, lo=LO, hi=HI)


def test_concave_sum_has_no_step_bound() -> None:
    concave = CallableCost("concave", lambda s: -(s**2), lambda s: -2.0 * s)
    with pytest.raises(CostModelError, match="curvature"):
        mu_bound([concave], LO, HI)
