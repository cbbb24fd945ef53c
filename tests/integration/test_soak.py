"""The soak's short version: `mpccsas bench --soak` on case 1 for 200 rounds, a vehicle
SIGKILLed every 2 s and restarted by the launcher. No ok round may advise a wrong speed; every
kill is an event and is restarted; the bench stops every process it started."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from tests.integration import fleet_harness as harness
from tests.integration.procs import ProcSet, python_argv

REPO = Path(__file__).resolve().parents[2]
ROUNDS = 200


@pytest.mark.timeout(300)
def test_200_rounds_while_vehicles_are_killed_and_restarted_are_never_wrong(procs: ProcSet, tmp_path: Path) -> None:
    out = tmp_path / "bench"
    cli = procs.spawn(
        python_argv("nodes.cli", "bench", "--soak", "--soak-config", str(REPO / "configs" / "paper_case1.toml"),
                    "--soak-rounds", str(ROUNDS), "--soak-kill-every", "2", "--soak-period", "0.1",
                    "--out", str(out)),
        "bench-soak",
    )  # fmt: skip
    code = cli.wait(280.0)
    doc = json.loads((out / "bench.json").read_text())
    assert doc["errors"] == [], doc["errors"]
    soak = doc["soak"]
    assert code == 0, cli.stderr_tail()
    assert soak["ok"] >= ROUNDS and soak["wrong"] == 0, soak
    # kills really happened, and each killed vehicle was started again
    assert soak["kills"] >= 5 and soak["restarts"] >= soak["kills"] - 1, soak
    assert soak["aborted"] <= soak["kills"] * 3, soak  # a crash costs the rounds it was in, not the run
    assert all(v is not None and v > 0 for m in soak["rss_kib"].values() for v in m), soak["rss_kib"]
    print("soak:", {k: soak[k] for k in ("ok", "aborted", "kills", "restarts", "rss_kib", "rss_growth_pct")})
    assert harness.live_pids_mentioning(str(out)) == []
