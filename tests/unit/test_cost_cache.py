"""A vehicle evaluates its (pure) cost once per grid and cost bound, and an affine round's ring
vector once per set of terms (mpccsas/vehicle.py, VehicleMachine): the rounds come out the same."""

from __future__ import annotations

import numpy as np
import pytest

from mpccsas.basestation import RoundParams
from mpccsas.emissions import CallableCost
from mpccsas.graph import Digraph
from mpccsas.grid import SpeedGrid
from mpccsas.messages import MaskMode
from mpccsas.refine import Refine, two_round_oracle
from mpccsas.vehicle import VehicleMachine
from tests.unit.test_rounds import build

GRID = SpeedGrid(5.0, 140.0, 12)


def _counting_fleet(n: int) -> tuple[list[tuple[str, CallableCost]], dict[str, int]]:
    calls: dict[str, int] = {}

    def model(i: int) -> CallableCost:
        def fn(s: np.ndarray) -> np.ndarray:
            calls[f"v{i}"] = calls.get(f"v{i}", 0) + 1
            return 100.0 + (s - 40.0 - 7.0 * i) ** 2 / 10.0

        return CallableCost(f"bowl{i}", fn)

    return [(f"v{i}", model(i)) for i in range(n)], calls


@pytest.mark.parametrize("mask", [MaskMode.AFFINE, MaskMode.GROUP, MaskMode.GROUP_PERMUTED])
@pytest.mark.parametrize("pure", [True, False])
def test_a_pure_cost_is_evaluated_once_per_grid_and_rounds_stay_right(mask: MaskMode, pure: bool) -> None:
    fleet, calls = _counting_fleet(5)
    ids = [v for v, _ in fleet]
    params = RoundParams(grid=GRID, mask=mask, affine_a=2.0, affine_b=10.0, refine=Refine(10, 1.0))
    link, _, parts = build(fleet, params, 3)
    for v in ids:
        parts[v]._pure_cost = pure  # type: ignore[attr-defined]
    want = two_round_oracle([m for _, m in fleet], GRID, Refine(10, 1.0))
    calls.clear()  # the oracle's own evaluations
    rounds = 0
    for _ in range(3):
        first, second = link.run_refined(ids, Digraph.ring(ids))
        assert second is not None and not first.rejected and not second.rejected
        assert {a.speed_kmh for a in first.advice.values()} == {want[0]}
        assert {a.speed_kmh for a in second.advice.values()} == {want[1]}
        rounds += 2
    # cached: the first grid once, the zoomed grid once; otherwise every round
    assert calls == dict.fromkeys(ids, 2 if pure else rounds)


def test_cached_vectors_cannot_be_written_and_the_models_own_array_is_untouched() -> None:
    table = np.linspace(50.0, 150.0, GRID.m)
    fleet = [(f"v{i}", CallableCost(f"t{i}", lambda s, t=table: t)) for i in range(3)]
    ids = [v for v, _ in fleet]
    link, _, parts = build(fleet, RoundParams(grid=GRID, mask=MaskMode.AFFINE, affine_a=2.0, affine_b=1.0), 4)
    for _ in range(2):
        out = link.run_round(ids, Digraph.ring(ids))
        assert len(out.advice) == 3 and not out.rejected
    assert table.flags.writeable
    machine = parts["v0"]
    assert isinstance(machine, VehicleMachine)
    cached = [*machine._costs.values()]  # type: ignore[attr-defined]
    assert cached and all(not v.flags.writeable for v, _ in cached)
    assert all(not v.flags.writeable for v in machine._encoded.values())  # type: ignore[attr-defined]
