"""`mpccsas fleet` with ``[round] refine``: the paper's case 1 (M = 10 + 10) as real processes over a
real router reaches the refined accuracy, every refinement right after the round it refines."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from tests.integration.conftest import Router
from tests.integration.procs import ProcSet, python_argv

pytestmark = pytest.mark.integration

REPO = Path(__file__).resolve().parents[2]
CASE1 = REPO / "configs" / "paper_case1.toml"


def refine_config(tmp_path: Path, mask: str = "affine") -> Path:
    """Case 1 at M = 10 with a refinement of 10 points, half a step each side (as case 3's)."""
    text = CASE1.read_text().replace("m = 100\n", "m = 10\nrefine = {m = 10, span = 0.5}\n")
    if mask != "affine":
        text = text.replace('mask = "affine"', f'mask = "{mask}"').replace('masks = ["affine"]\n', "")
    assert "refine" in text
    path = tmp_path / "zone.toml"
    path.write_text(text)
    return path


@pytest.mark.timeout(150)
def test_fleet_with_refinement_reaches_the_refined_accuracy(procs: ProcSet, router: Router, tmp_path: Path) -> None:
    out = tmp_path / "fleet"
    argv = python_argv("nodes.cli", "fleet", "--config", str(refine_config(tmp_path)), "--connect",
                       router.endpoint, "--rounds", "6", "--period", "0.2", "--out", str(out))  # fmt: skip
    cli = procs.spawn(argv, "fleet")
    assert cli.wait(120.0) == 0, cli.stderr_tail()
    rounds = json.loads((out / "fleet.json").read_text())["rounds"]
    ok = {r["round"]: r for r in rounds if r["status"] == "ok"}
    refined = [r for r in ok.values() if r["refined"]]
    assert len(refined) >= 2, [(r["round"], r["refined"]) for r in rounds]
    for r in refined:
        first = ok[r["refines"]]  # the round it refines completed, and is the one right before it
        assert not first["refined"] and r["round"] == first["round"] + 1 and r["members"] == first["members"]
        assert r["advised_speed_kmh"] == pytest.approx(r["oracle_speed_kmh"], abs=1e-9) and r["advice_agree"]
        assert r["cost_accuracy"] >= 0.99999 and r["speed_accuracy"] > 0.998
        assert r["speed_accuracy"] > first["speed_accuracy"] + 0.05  # M = 10 alone: 0.9386
        assert set(r["adopted"]) == set(r["members"])


@pytest.mark.timeout(150)
def test_fleet_with_refinement_and_vertex_advises_between_grid_points(procs: ProcSet, router: Router,
                                                                      tmp_path: Path) -> None:  # fmt: skip
    """``[round] vertex = true`` on real processes: both rounds' advice is the vertex of the
    parabola through the members' sum, off the grid, and the refinement reaches the issue's 0.999."""
    path = refine_config(tmp_path, "group")
    path.write_text(path.read_text().replace("m = 10\n", "m = 10\nvertex = true\n", 1))
    out = tmp_path / "fleet"
    argv = python_argv("nodes.cli", "fleet", "--config", str(path), "--connect", router.endpoint,
                       "--rounds", "4", "--period", "0.2", "--out", str(out))  # fmt: skip
    cli = procs.spawn(argv, "fleet")
    assert cli.wait(120.0) == 0, cli.stderr_tail()
    rounds = json.loads((out / "fleet.json").read_text())["rounds"]
    ok = {r["round"]: r for r in rounds if r["status"] == "ok"}
    refined = [r for r in ok.values() if r["refined"]]
    assert refined, [(r["round"], r["status"]) for r in rounds]
    grid = [5.0 + 15.0 * k for k in range(10)]
    for r in ok.values():
        assert r["oracle_tolerance_kmh"] == 1e-3 and r["advice_agree"] and set(r["adopted"]) == set(r["members"])
        assert abs(r["advised_speed_kmh"] - r["oracle_speed_kmh"]) <= 1e-3
    for r in refined:
        first = ok[r["refines"]]
        assert min(abs(first["advised_speed_kmh"] - s) for s in grid) > 0.5  # off the first grid
        assert first["speed_accuracy"] > 0.98  # the grid point alone: 0.9386
        assert r["speed_accuracy"] >= 0.999 and r["cost_accuracy"] >= 0.99999
