"""`mpccsas fleet --method dpcsas`: the DP-CSAS baseline as real processes over a real router.

The paper's case 1 (six vehicle processes and a base station process): the run ends with every
vehicle within 0.5 km/h of the true optimum, after exactly the iterations the same run takes in
one process (so every iteration really was a network exchange, in order), with the message
count DP-CSAS needs; a hostile client's frames on the DP-CSAS keys are each counted by the node
they reach and change nothing; bad configurations are exit 2 with a clear message.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import pytest

from mpccsas.emissions import get_model
from mpccsas.optimum import continuous_optimum
from nodes.net.zone_config import load as load_zone
from tests.integration import fleet_harness as harness
from tests.integration.conftest import Router
from tests.integration.procs import ProcSet, free_port, python_argv

pytestmark = pytest.mark.integration

REPO = Path(__file__).resolve().parents[2]
CASE1 = REPO / "configs" / "paper_case1.toml"
ZONE = load_zone(CASE1)
IDS = sorted(v for v, _ in ZONE.vehicle_ids())  # the ring R004-1 -> R005-1 -> ... -> R019-1 -> R004-1
OPTIMUM = continuous_optimum([get_model(m) for _, m in ZONE.vehicle_ids()], 5.0, 140.0).speed_kmh
BAND = 0.5
CLI_EXIT_S = 150.0
KEYS = ("method", "iterations", "wall_s", "messages", "final_speed_kmh", "optimum_kmh", "converged")


def fleet_argv(endpoint: str, out: Path, *extra: str) -> list[str]:
    return python_argv("nodes.cli", "fleet", "--method", "dpcsas", "--config", str(CASE1), "--connect", endpoint,
                       "--out", str(out), "--max-wall", "90", *extra)  # fmt: skip


def check_converged_run(doc: dict[str, Any]) -> None:
    assert set(KEYS) <= set(doc), sorted(doc)
    assert doc["method"] == "dpcsas" and doc["converged"] is True and doc["error"] is None, doc
    assert doc["processes"] == {"vehicles": 6, "base": 1, "dummy": 0}
    assert doc["optimum_kmh"] == pytest.approx(OPTIMUM, abs=1e-6)
    (run,) = doc["runs"]
    assert run["stop_reason"] == "in band"
    assert set(run["final_speeds"]) == set(IDS)
    assert all(abs(s - OPTIMUM) <= BAND for s in run["final_speeds"].values()), run["final_speeds"]
    assert abs(doc["final_speed_kmh"] - OPTIMUM) <= BAND
    # The same run as in one process, iteration for iteration (thousands of them at mu 0.9).
    k = doc["iterations"]
    assert k == doc["in_process_iterations"] > 1000
    # Per iteration a speed and a derivative from each vehicle and one sum from the base.
    assert run["messages_by_kind"] == {"start": 1, "speed": 6 * (k + 1), "deriv": 6 * (k + 1), "grad": k, "stop": 1}
    assert doc["messages"] == sum(run["messages_by_kind"].values())
    assert run["derivs_at_base"] == 6 * (k + 1)  # every derivative put was taken by the base
    assert doc["wall_s"] > 0 and run["iteration_ms_p50"] > 0
    assert all(doc["alive_at_end"].values()) and doc["events"] == [], (doc["alive_at_end"], doc["events"])


@pytest.mark.timeout(CLI_EXIT_S + 30)
def test_case1_converges_within_half_a_kmh_of_the_optimum(procs: ProcSet, router: Router, tmp_path: Path) -> None:
    out = tmp_path / "dp"
    cli = procs.spawn(fleet_argv(router.endpoint, out), "fleet-cli")
    code = cli.wait(CLI_EXIT_S)
    assert harness.live_pids_mentioning(str(out)) == []  # the launcher stopped everything it started
    doc = json.loads((out / "fleet.json").read_text())
    check_converged_run(doc)
    assert doc["mu_fraction"] == 0.9
    assert doc["rejected"] == {}  # a clean run refuses nothing (so the injection test's counts are the attack's)
    assert code == 0, cli.stderr_tail()


@pytest.mark.timeout(CLI_EXIT_S + 30)
def test_garbage_and_crafted_frames_are_counted_and_change_nothing(
    procs: ProcSet, router: Router, tmp_path: Path
) -> None:
    out = tmp_path / "dp"
    victim, hearer, other = IDS[0], IDS[1], IDS[2]
    injector = procs.spawn(
        python_argv("tests.integration.dpcsas_injector", "--connect", router.endpoint, "--victim", victim,
                    "--hearer", hearer, "--other", other),
        "injector",
    )  # fmt: skip
    injector.wait_ready(30.0)
    cli = procs.spawn(fleet_argv(router.endpoint, out), "fleet-cli")
    sent = injector.wait_event("sent", CLI_EXIT_S)
    code = cli.wait(CLI_EXIT_S)
    assert harness.live_pids_mentioning(str(out)) == []
    doc = json.loads((out / "fleet.json").read_text())
    check_converged_run(doc)  # every node alive to the end, the run the in-process one
    expected: dict[str, dict[str, int]] = {}
    for node, counts in sent["expected"].items():
        for name in IDS if node == "*vehicles" else [node]:
            mine = expected.setdefault(name, {})
            for reason, count in counts.items():
                mine[reason] = mine.get(reason, 0) + count
    by_node = {node: counts for node, counts in doc["rejected_by_node"].items() if counts}
    assert by_node == expected
    assert code == 0, cli.stderr_tail()


@pytest.mark.timeout(60)
def test_bad_dpcsas_options_and_configs_exit_2_with_a_message(procs: ProcSet, tmp_path: Path) -> None:
    toll = tmp_path / "toll.toml"
    toll.write_text("[[fleet]]\nmodel = 'step-toll'\ncount = 3\n")
    bridge = tmp_path / "bridge.toml"
    bridge.write_text("[graph]\ntopology = 'bridge'\n[[fleet]]\nmodel = 'R004'\ncount = 3\n")
    endpoint = f"tcp/127.0.0.1:{free_port()}"  # nobody listens: the errors come before any connection
    cases = {
        "not differentiable": (["--config", str(toll)], "DP-CSAS needs derivatives"),
        "bridge graph": (["--config", str(bridge)], "graph.topology: dpcsas runs on"),
        "mu fraction": (["--config", str(CASE1), "--mu-fraction", "1.5"], "--mu-fraction: must be in (0, 1)"),
        "band": (["--config", str(CASE1), "--band-kmh", "0"], "--band-kmh: must be > 0"),
    }
    running = {
        name: procs.spawn(python_argv("nodes.cli", "fleet", "--method", "dpcsas", "--connect", endpoint, "--out",
                                      str(tmp_path / name.replace(" ", "-")), *extra), name)
        for name, (extra, _) in cases.items()
    }  # fmt: skip
    for name, proc in running.items():
        assert proc.wait(30.0) == 2, (name, proc.stderr_tail())
        err = proc.stderr_tail()
        assert "mpccsas fleet: configuration error:" in err and cases[name][1] in err, (name, err)
        assert "Traceback" not in err, (name, err)
