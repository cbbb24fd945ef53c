"""`mpccsas demo --zones 3` end to end (issue 12) on a small corridor: real SUMO, three real
routers meshed in a chain, each zone's base station and dummy, one vehicle process per car for
the whole corridor; checked only through the files the demo writes, its output and /proc.

The scenario (written to the test's tmp dir): 2.4 km, two lanes, 40 s of demand from two
passenger classes (see tests/integration/test_demo.py for why passenger cars only), three zones
of 700 m one after another, 120 simulated seconds: every car crosses all three zones.
"""

from __future__ import annotations

import json
import re
import uuid
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import pytest

from tests.integration.procs import python_argv, spawn
from tests.integration.test_demo import MARK_ENV, PNG_MAGIC, kill_run, run_processes

pytestmark = [pytest.mark.integration, pytest.mark.sumo]

DURATION_S = 120.0
DEMO_TIMEOUT_S = 150.0  # ~20 s on 2 idle cores
TEST_TIMEOUT_S = 200.0
ZONES = ("z1", "z2", "z3")

SMALL_CORRIDOR = """\
[road]
length_m = 2400.0
lanes = 2
speed_limit_kmh = 130.0

[simulation]
duration_s = 120.0
demand_end_s = 40.0
step_length_s = 1.0
seed = 7

[participation]
opt_in_rate = 0.9
compliance_rate = 0.9

[[zones]]
id = "z1"
start_m = 300.0
end_m = 1000.0

[[zones]]
id = "z2"
start_m = 1000.0
end_m = 1700.0

[[zones]]
id = "z3"
start_m = 1700.0
end_m = 2400.0

[v2v]
per = [[0.0, 0.02], [400.0, 0.05]]

[[vehicle_types]]
id = "petrol"
emission_class = "HBEFA4/PC_petrol_Euro-4"
veh_per_hour = 1000.0

[[vehicle_types]]
id = "diesel"
emission_class = "HBEFA4/PC_diesel_Euro-6d"
veh_per_hour = 600.0

[zone]
period_s = 1.0
timeout_s = 2.0

[round]
m = 136
lo_kmh = 5.0
hi_kmh = 140.0
mask = "group-permuted"

[graph]
topology = "bridge"
out_degree = 3
"""


@dataclass(frozen=True)
class CorridorRun:
    out: Path
    exit_code: int
    stderr_tail: str
    """The end of what it printed (the console writes to stderr): the summary and then some."""
    leftovers: list[str]

    def json(self, name: str) -> dict[str, Any]:
        data: dict[str, Any] = json.loads((self.out / name).read_text())
        return data


@pytest.fixture(scope="module")
def corridor_demo(tmp_path_factory: pytest.TempPathFactory) -> Iterator[CorridorRun]:
    root = tmp_path_factory.mktemp("corridor")
    config = root / "corridor_small.toml"
    config.write_text(SMALL_CORRIDOR)
    out = root / "out"
    token = uuid.uuid4().hex
    argv = python_argv("nodes.cli", "demo", "--zones", "3", "--config", str(config), "--out", str(out),
                       "--duration", str(DURATION_S), "--no-compare", "--log-level", "INFO")  # fmt: skip
    proc = spawn(argv, "demo", {MARK_ENV: token, "COLUMNS": "200"})
    try:
        code = proc.wait(DEMO_TIMEOUT_S)
        leftovers = [f"{pid}: {cmd}" for pid, cmd in sorted(run_processes(token, out).items())]
        yield CorridorRun(out, code, proc.stderr_tail(40), leftovers)
    finally:
        kill_run(proc, token, out)
        assert not run_processes(token, out), "processes of the demo survived the teardown"


@pytest.mark.timeout(TEST_TIMEOUT_S)
def test_corridor_demo_exits_and_leaves_nothing_running(corridor_demo: CorridorRun) -> None:
    assert corridor_demo.exit_code == 0, corridor_demo.stderr_tail
    assert corridor_demo.leftovers == []
    for png in ("advice_over_time.png", "co2_by_class.png", "latency_hist.png", "snapshot.png"):
        data = (corridor_demo.out / png).read_bytes()
        assert data[:8] == PNG_MAGIC and len(data) > 5000, png
    # one summary line per zone
    for zone in ZONES:
        line = rf"zone {zone}\s+\d+-\d+\s+m: rounds \d+ ok"
        assert re.search(line, corridor_demo.stderr_tail), corridor_demo.stderr_tail


@pytest.mark.timeout(TEST_TIMEOUT_S)
def test_every_zone_runs_its_own_rounds_and_reports_them(corridor_demo: CorridorRun) -> None:
    report, advised, baseline = (corridor_demo.json(n) for n in ("report.json", "advised.json", "baseline.json"))
    assert [z["id"] for z in report["zones"]] == list(ZONES)
    for z in report["zones"]:
        assert set(z) >= {"id", "rounds", "members_max", "latency_ms", "co2"}
        assert z["rounds"]["completed"] >= 10 and z["rounds"]["not_matching_grid_oracle"] == 0, z
        assert z["members_max"] >= 3
        assert 0.0 < z["latency_ms"]["p50"] <= z["latency_ms"]["p99"] < 2000.0
        co2 = z["co2"]
        assert co2["baseline_g_per_km"] > 0 and co2["advised_g_per_km"] > 0
        assert co2["saving_pct"] == pytest.approx(100.0 * (1.0 - co2["advised_g_per_km"] / co2["baseline_g_per_km"]))
    assert report["rounds"]["completed"] == sum(z["rounds"]["completed"] for z in report["zones"])
    assert report["rounds"]["not_matching_grid_oracle"] == 0
    # the bridge's per-zone timelines and CO2, in both runs
    for run in (advised, baseline):
        assert [z["id"] for z in run["zones"]] == list(ZONES)
        assert all(len(z["timeline"]) == DURATION_S and z["distance_m"] > 0 for z in run["zones"])
    # each zone's rounds are its own: its base station ran them (its log), its members were there
    logs = corridor_demo.out / "logs"
    for zone in ZONES:
        rows = [r for r in report["rounds_detail"] if r["zone"] == zone and r["status"] == "ok"]
        assert rows and f"base-{zone}" in {p.stem for p in logs.glob("*.log")}
        base_log = (logs / f"base-{zone}.log").read_text()
        assert all(f"member {m} joined" in base_log for r in rows for m in r["member_ids"])


@pytest.mark.timeout(TEST_TIMEOUT_S)
def test_cars_are_handed_over_without_a_new_process(corridor_demo: CorridorRun) -> None:
    report = corridor_demo.json("report.json")
    car_type = report["car_type"]
    assert report["vehicles"]["checked_in"] == len(car_type) >= 8
    # every car's process was one process (its log names one pid) and took part in every zone
    zones_of: dict[str, set[str]] = {}
    for r in report["rounds_detail"]:
        if r["status"] == "ok":
            for m in r["member_ids"]:
                zones_of.setdefault(m, set()).add(r["zone"])
    crossed = [car for car, zones in zones_of.items() if zones == set(ZONES)]
    assert len(crossed) >= len(car_type) // 2, zones_of
    for car in crossed:
        pids = set(re.findall(r"vehicle\[(\d+)\]", (corridor_demo.out / "logs" / f"{car}.log").read_text()))
        assert len(pids) == 1, (car, pids)
    assert report["handovers"] >= 2 * len(crossed)
    assert report["handovers"] == report["handovers_seen"]
    assert set(report["handovers_by_zone"]) <= {"z1->z2", "z2->z3"}
    assert 0 <= report["handovers_lost_round"] <= report["handovers"]
    assert report["handover_ms"]["p50"] > 0
