"""docker-compose.yml for real, through scripts/compose-check.

The script installs the engine from the distribution's packages if it is missing, starts dockerd
if none runs, makes a base image with no registry (mmdebstrap + docker import), builds the
project image with no network from wheels built on the host, brings the default profile up (the
paper's case 1 on two meshed routers), verifies rounds from a host-side observer until 20 ok
rounds at 69.09 km/h, brings it down, runs the `demo` profile briefly (``--demo``), and writes
what it measured as JSON. This test runs it and checks that JSON against the compose file, and
that nothing is left behind.

Minutes from cold (engine, base image, wheels, image), so it runs only with MPCCSAS_COMPOSE=1
(.ci/run sets it, in a step of its own); where the engine cannot be had (not root, no apt-get,
no network for the packages, dockerd refused) it is skipped with the script's reason.
"""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any

import pytest

from tests.integration.procs import ProcSet

pytestmark = [pytest.mark.integration, pytest.mark.compose]

REPO = Path(__file__).resolve().parents[2]
SCRIPT = REPO / "scripts" / "compose-check"
COMPOSE = REPO / "docker-compose.yml"
RUN_S = 1800.0  # cold on a fresh machine: apt, mmdebstrap, pip wheel, the image build
STOP_S = 180.0  # its trap brings the project down and stops the daemon it started
ROUNDS = 20
EXPECT_KMH = 69.09
TIMINGS = ("engine_install", "daemon_start", "base_image", "wheels", "project_image", "provision", "up",
           "up_to_first_ok_round", "rounds", "down", "total")  # fmt: skip


def default_services() -> set[str]:
    from ruamel.yaml import YAML  # comes with check-jsonschema (pyproject's dev extras)

    services: dict[str, Any] = YAML(typ="safe", pure=True).load(COMPOSE.read_text())["services"]
    return {name for name, spec in services.items() if not spec.get("profiles")}


def daemon_alive(pid: int) -> bool:
    try:
        cmdline = Path(f"/proc/{pid}/cmdline").read_bytes()
    except OSError:
        return False
    return b"dockerd" in cmdline


@pytest.mark.timeout(RUN_S + STOP_S + 60)
def test_compose_check_runs_case1_and_the_demo_and_leaves_nothing(procs: ProcSet, tmp_path: Path) -> None:
    if os.environ.get("MPCCSAS_COMPOSE") != "1":
        pytest.skip("the compose check takes minutes from cold: MPCCSAS_COMPOSE=1 runs it (.ci/run does)")
    out = tmp_path / "compose-check.json"
    proc = procs.spawn([str(SCRIPT), "--rounds", str(ROUNDS), "--demo", "--json", str(out)], "compose-check")
    try:
        code = proc.wait(RUN_S)
    finally:
        # Before the fixture's short stop: SIGTERM lets the script's trap run `down -v`.
        proc.stop(timeout=STOP_S)
    said = "\n".join(proc.stdout_lines()[-30:]) + "\n" + proc.stderr_tail(20)
    assert out.exists(), f"compose-check wrote no JSON (exit {code}):\n{said}"
    data: dict[str, Any] = json.loads(out.read_text())
    if code == 3:
        pytest.skip(f"compose-check cannot run here: {data.get('skipped')}")
    assert code == 0 and data["ok"] is True and data["stage"] == "finished", f"exit {code}:\n{said}"

    timings = data["timings_s"]
    missing = [t for t in TIMINGS if t not in timings]
    assert not missing, f"timings missing: {missing}"
    assert all(timings[t] >= 0 for t in TIMINGS), timings
    assert 0 < timings["up_to_first_ok_round"] <= timings["total"], timings

    observed = data["observe"]
    assert observed["error"] == "" and not observed["counts"].get("wrong"), observed["counts"]
    assert observed["counts"]["ok"] >= ROUNDS
    # Every verified round: all six members adopted the oracle's speed, which is 69.09 km/h.
    assert [round(v, 2) for v in observed["advised_kmh"]] == [EXPECT_KMH]
    assert [round(v, 2) for v in observed["oracle_kmh"]] == [EXPECT_KMH]
    assert observed["members_max"] == 6
    ok = [r for r in observed["rounds"] if r["verdict"] == "ok"]
    assert all(set(r["advice_from"]) == set(r["members"]) and len(r["members"]) == 6 for r in ok)
    assert data["base_log_ok_rounds"] >= ROUNDS, "the base station's log shows the rounds"

    # Every service of the default profile ran and stopped cleanly.
    exits = dict(line.split() for line in data["exit_codes"].splitlines())
    assert set(exits) == default_services()
    assert set(exits.values()) == {"0"}, exits

    demo = data["demo"]
    assert demo["rounds_ok"] > 0 and {"advice_over_time.png", "snapshot.png"} <= set(demo["plots"]), demo

    assert data["leftover"] == "" and data["leftover_links"] == "", (data["leftover"], data["leftover_links"])
    if data["started_daemon"]:
        assert data["daemon_stopped"] is True and not daemon_alive(data["daemon_pid"]), "the daemon it started runs on"
