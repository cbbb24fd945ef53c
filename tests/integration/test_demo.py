"""`mpccsas demo` end to end (issue 4) on a small highway: real SUMO, a real router, one process
per car, the closed loop; checked only through the files the demo writes and /proc.

The scenario (written to the test's tmp dir): 1.8 km, two lanes, 40 s of demand from two
passenger classes, 90 simulated seconds, the base station covering 500..1500 m; about fifteen
cars, most of them opted-in and compliant. It is passenger cars only on purpose: a BEV's cost
curve is all zeros and a truck's curve is flat above its top speed (nodes.launch.demo.type_models caps
it), so a round of only such vehicles has several grid optima; under the permuted group mask
the base station then picks one of them at random, not the lowest one the grid oracle takes,
and "advised == oracle" would not be the right check for such a round.

The demo runs once per module (15 s wall on 2 idle cores, ~50 s under heavy load); every test
reads its outputs. Every process the demo starts inherits a marker variable in its environment,
which is how the test finds (and, in the teardown, kills) whatever it left behind: the demo's
children run in their own process groups, so stopping the demo's group alone would not reach
them.
"""

from __future__ import annotations

import contextlib
import itertools
import json
import os
import re
import select
import signal
import time
import uuid
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from nodes.launch.demo import type_models
from nodes.net.zone_config import ZoneConfig
from nodes.net.zone_config import load as load_zone
from nodes.roles.models import resolve_model
from nodes.sumo.highway_config import HighwayConfig, load_highway_config
from tests.integration.procs import Proc, python_argv, spawn

pytestmark = [pytest.mark.integration, pytest.mark.sumo]

DURATION_S = 90.0
DEMO_TIMEOUT_S = 120.0  # the demo itself takes ~15 s; SUMO, 20 processes and plots on 2 cores
TEST_TIMEOUT_S = 180.0  # pytest-timeout: the module fixture runs inside the first test's budget
MARK_ENV = "MPCCSAS_TEST_DEMO_RUN"
SERVICES = frozenset({"base", "dummy", "router", "bridge", "bridge-baseline", "bridge-static-mean",
                      "bridge-static-fixed", "bridge-smooth", "zygote"})  # fmt: skip
PNG_MAGIC = b"\x89PNG\r\n\x1a\n"
SETTLE_S = 6.0
"""Time a newly advised car needs to reach the advice: from ~140 to 67 km/h at SUMO's default
passenger deceleration (4.5 m/s^2, 16 km/h per s) takes under 5 s."""
SPEED_ERROR_KMH = 5.0

SMALL_HIGHWAY = """\
[road]
length_m = 1800.0
lanes = 2
speed_limit_kmh = 130.0

[simulation]
duration_s = 90.0
demand_end_s = 40.0        # every car departs early enough to reach the zone within the run
step_length_s = 1.0
seed = 7

[participation]
opt_in_rate = 0.9
compliance_rate = 0.9

[coverage]
start_m = 500.0
end_m = 1500.0

[v2v]
range_m = 300.0
range_spread_m = 100.0
per = [[0.0, 0.05], [400.0, 0.1]]  # lossier than the default, so that the run surely loses frames

[[vehicle_types]]
id = "petrol"
emission_class = "HBEFA4/PC_petrol_Euro-4"
veh_per_hour = 1000.0

[[vehicle_types]]
id = "diesel"
emission_class = "HBEFA4/PC_diesel_Euro-6d"
veh_per_hour = 600.0

[zone]
id = "highway"
period_s = 1.0
timeout_s = 2.0

[round]
m = 136
lo_kmh = 5.0
hi_kmh = 140.0
arithmetic = "ring"
mask = "group-permuted"
frac_bits = 16

[graph]
topology = "bridge"
out_degree = 3
"""


@dataclass(frozen=True)
class DemoRun:
    out: Path
    cfg: HighwayConfig
    zone: ZoneConfig
    exit_code: int
    stderr_tail: str
    leftovers: list[str]
    """Processes of this run still alive right after the demo exited (``pid: cmdline``)."""

    def json(self, name: str) -> dict[str, Any]:
        data: dict[str, Any] = json.loads((self.out / name).read_text())
        return data


def _alive(pid: str) -> bool:
    """Running (not a zombie, which is already dead and only waits to be reaped)."""
    try:
        stat = Path(f"/proc/{pid}/stat").read_text()
    except OSError:
        return False
    return stat[stat.rindex(")") + 2 :].split()[0] != "Z"


def run_processes(token: str, out: Path) -> dict[int, str]:
    """Live processes of this run: those carrying the marker, and any ``nodes.cli`` process
    whose command line names the run's output folder (as a vehicle's ``--key`` does)."""
    found: dict[int, str] = {}
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit() or int(entry.name) == os.getpid():
            continue
        try:
            environ = (entry / "environ").read_bytes().split(b"\0")
            cmdline = (entry / "cmdline").read_bytes().replace(b"\0", b" ").decode(errors="replace")
        except OSError:  # exited while we looked, or not ours to read
            continue
        marked = f"{MARK_ENV}={token}".encode() in environ
        if (marked or ("nodes.cli" in cmdline and str(out) in cmdline)) and _alive(entry.name):
            found[int(entry.name)] = cmdline.strip()
    return found


def kill_run(demo: Proc, token: str, out: Path, timeout: float = 10.0) -> None:
    """Stop the demo's group (SIGTERM lets it stop its children), then SIGKILL anything left
    of the run and wait (on pidfds, no polling) until it is dead."""
    demo.stop(timeout=15.0)
    pidfds = []
    for pid in run_processes(token, out):
        with contextlib.suppress(ProcessLookupError, PermissionError):
            fd = os.pidfd_open(pid)
            pidfds.append(fd)
            signal.pidfd_send_signal(fd, signal.SIGKILL)
    deadline = time.monotonic() + timeout
    for fd in pidfds:
        select.select([fd], [], [], max(deadline - time.monotonic(), 0.0))  # readable once it exited
        os.close(fd)


@pytest.fixture(scope="module")
def demo(tmp_path_factory: pytest.TempPathFactory) -> Iterator[DemoRun]:
    root = tmp_path_factory.mktemp("demo")
    config = root / "highway_small.toml"
    config.write_text(SMALL_HIGHWAY)
    out = root / "out"
    token = uuid.uuid4().hex
    argv = python_argv("nodes.cli", "demo", "--config", str(config), "--out", str(out),
                       "--duration", str(DURATION_S), "--log-level", "INFO")  # fmt: skip
    proc = spawn(argv, "demo", {MARK_ENV: token})
    try:
        code = proc.wait(DEMO_TIMEOUT_S)
        leftovers = [f"{pid}: {cmd}" for pid, cmd in sorted(run_processes(token, out).items())]
        yield DemoRun(out, load_highway_config(config), load_zone(config), code, proc.stderr_tail(30), leftovers)
    finally:
        kill_run(proc, token, out)
        assert not run_processes(token, out), "processes of the demo survived the teardown"


@pytest.mark.timeout(TEST_TIMEOUT_S)
def test_demo_exits_and_leaves_nothing_running(demo: DemoRun) -> None:
    assert demo.exit_code == 0, demo.stderr_tail
    assert demo.leftovers == []


@pytest.mark.timeout(TEST_TIMEOUT_S)
def test_report_keys_and_plots(demo: DemoRun) -> None:
    report = demo.json("report.json")
    for key in ("scenario", "duration_s", "seed", "vehicles", "rounds", "latency_ms", "accuracy", "co2",
                "travel_time", "wall_s", "rounds_detail", "car_type"):  # fmt: skip
        assert key in report, key
    assert report["duration_s"] == DURATION_S and report["seed"] == 7
    assert set(report["vehicles"]) >= {"checked_in", "checked_out", "max_members"}
    assert set(report["rounds"]) >= {"completed", "aborted", "not_matching_grid_oracle"}
    assert set(report["latency_ms"]) >= {"p50", "p99"}
    assert 0.0 < report["latency_ms"]["p50"] <= report["latency_ms"]["p99"] < 2000.0
    assert set(report["accuracy"]) >= {"mean_cost_accuracy", "min_cost_accuracy"}
    assert report["accuracy"]["min_cost_accuracy"] == pytest.approx(1.0, abs=1e-3)
    co2 = report["co2"]
    assert set(co2) >= {"baseline_g_per_km", "advised_g_per_km", "saving_pct"}
    assert co2["baseline_g_per_km"] > 0.0 and co2["advised_g_per_km"] > 0.0
    assert co2["saving_pct"] == pytest.approx(100.0 * (1.0 - co2["advised_g_per_km"] / co2["baseline_g_per_km"]))
    assert report["travel_time"]["baseline_s"] > 0.0 and report["travel_time"]["advised_s"] > 0.0
    for run, mode in (("baseline.json", "baseline"), ("advised.json", "lockstep")):
        data = demo.json(run)
        assert data["mode"] == mode and len(data["timeline"]) == DURATION_S and data["cars"]
    assert all(s["compliant_speed_error_kmh"] is None for s in demo.json("baseline.json")["timeline"])
    pngs = sorted(demo.out.glob("*.png"))
    assert len(pngs) == 5 and demo.out / "compare.png" in pngs, pngs
    for png in pngs:
        head = png.read_bytes()[:8]
        assert head == PNG_MAGIC and png.stat().st_size > 5000, png


@pytest.mark.timeout(TEST_TIMEOUT_S)
def test_cars_check_in_with_their_own_process_and_check_out(demo: DemoRun) -> None:
    report, advised = demo.json("report.json"), demo.json("advised.json")
    vehicles, car_type = report["vehicles"], report["car_type"]
    opted_in = {c["id"] for c in advised["cars"] if c["opted_in"]}
    # Every opted-in car of the run (all of them depart early enough) got a vehicle process.
    assert vehicles["checked_in"] == len(car_type) == len(opted_in) >= 10
    assert set(car_type) == opted_in
    assert {c["id"]: c["type"] for c in advised["cars"] if c["opted_in"]} == car_type
    # One process per car: its own key, its own log, its own pid (nodes log as vehicle[pid]).
    logs = {p.stem for p in (demo.out / "logs").glob("*.log")}
    assert logs - SERVICES == set(car_type)
    assert {p.stem for p in (demo.out / "keys").glob("*.key")} >= set(car_type)
    # Every check-in was forked from the pre-imported zygote (no fresh interpreter per car).
    assert report["start"]["method"] == "zygote"
    assert report["start"]["forked"] >= vehicles["checked_in"] and report["start"]["spawned"] == 0
    pids = {}
    for car in car_type:
        found = set(re.findall(r"vehicle\[(\d+)\]", (demo.out / "logs" / f"{car}.log").read_text()))
        assert len(found) == 1, (car, found)
        pids[car] = found.pop()
    assert len(set(pids.values())) == len(pids)
    base_log = (demo.out / "logs" / "base.log").read_text()
    assert {car for car in car_type if f"member {car} joined" in base_log} == set(car_type)
    # Checked out when it passed the zone: at least every opted-in car that finished its trip.
    arrived = {c["id"] for c in advised["cars"] if c["opted_in"] and c["travel_time_s"] is not None}
    assert 0 < len(arrived) <= vehicles["checked_out"] < vehicles["checked_in"]
    # Every checked-in car was a member of some completed round; several at once.
    members = {m for r in report["rounds_detail"] if r["status"] == "ok" for m in r["member_ids"]}
    assert members == set(car_type)
    assert vehicles["max_members"] >= 8


@pytest.mark.timeout(TEST_TIMEOUT_S)
def test_every_round_advises_the_grid_optimum_of_its_members(demo: DemoRun) -> None:
    report, advised = demo.json("report.json"), demo.json("advised.json")
    car_type = report["car_type"]
    speeds = demo.zone.round.grid.speeds()
    curves = {t: resolve_model(m)(speeds) for t, m in type_models(demo.cfg).items()}
    ok = [r for r in report["rounds_detail"] if r["status"] == "ok"]
    assert report["rounds"]["completed"] == len(ok) >= 50
    assert report["rounds"]["not_matching_grid_oracle"] == 0
    # The emulated radio lost V2V frames by distance, and the nacks recovered them: the rounds
    # below are complete and right all the same.
    v2v = report["v2v"]
    assert sum(n for k, n in v2v.items() if k.startswith("v2v_lost_")) > 0 and v2v["resent"] > 0, v2v
    for row in ok:
        ids = row["member_ids"]
        assert len(ids) == row["members"] == len(set(ids)) > 0 and set(ids) <= set(car_type), row
        assert row["advice_complete"], row  # every member adopted the advice, and the same one
        total = np.sum([curves[car_type[m]] for m in ids], axis=0)
        best = np.flatnonzero(total == total.min())
        assert best.size == 1, f"round {row['round']}: several grid optima {speeds[best]}"
        assert row["advised_kmh"] == float(speeds[best[0]]), row
    # The bridge applied, at each step, the speed of that step's round.
    by_round = {r["round"]: r["advised_kmh"] for r in ok}
    steps = [s for s in advised["timeline"] if s["status"] == "ok"]
    assert len(steps) >= 50
    for s in steps:
        assert s["applied"] > 0 and s["advised_kmh"] == by_round[s["round_id"]], s


@pytest.mark.timeout(TEST_TIMEOUT_S)
def test_compliant_cars_approach_the_advised_speed(demo: DemoRun) -> None:
    report, advised = demo.json("report.json"), demo.json("advised.json")
    compliant = {c["id"] for c in advised["cars"] if c["compliant"]}
    # When each compliant car first got advice: the epoch (= step) of its first completed round.
    first_advised: dict[str, int] = {}
    for row in sorted(report["rounds_detail"], key=lambda r: r["epoch"]):
        if row["status"] == "ok":
            for m in set(row["member_ids"]) & compliant:
                first_advised.setdefault(m, row["epoch"])
    assert len(first_advised) >= 8
    timeline = {s["epoch"]: s for s in advised["timeline"]}
    held = [s for s in advised["timeline"] if s["compliant_speed_error_kmh"] is not None]
    assert held and all(timeline[s["epoch"] - 1]["applied"] > 0 for s in held)
    # The first advised cars start far from the advice (cars desire ~130 km/h, the advice is
    # ~67) and close the gap, step by step, until the next car is first advised (advice set
    # at step e is held from step e + 1).
    epochs = sorted(set(first_advised.values()))
    start = epochs[0] + 1
    assert held[0]["epoch"] == start
    end = min(epochs[1] + 1, start + int(SETTLE_S)) if len(epochs) > 1 else start + int(SETTLE_S)
    first = [timeline[e]["compliant_speed_error_kmh"] for e in range(start, end)]
    assert first[0] > 20.0, first
    assert all(b < a for a, b in itertools.pairwise(first) if a > 0.5), first
    # After every car holding advice has had time to decelerate (no car was first advised in
    # the last SETTLE_S steps), the compliant cars drive at the advised speed.
    settled = [
        s for s in held
        if not any(s["epoch"] - SETTLE_S <= e < s["epoch"] for e in first_advised.values())
    ]  # fmt: skip
    assert len(settled) >= 20
    errors = [s["compliant_speed_error_kmh"] for s in settled]
    assert max(errors) < SPEED_ERROR_KMH, errors
    assert float(np.median(errors)) < 0.5, errors


@pytest.mark.timeout(TEST_TIMEOUT_S)
def test_the_advice_is_compared_with_static_limits_and_smooth_driving(demo: DemoRun) -> None:
    """Same seed and demand: a static limit at the advised run's mean advice, one at 100 km/h,
    and smooth driving alone, each a run of its own whose limit the compliant cars obeyed."""
    report, advised, baseline = demo.json("report.json"), demo.json("advised.json"), demo.json("baseline.json")
    rows = {r["name"].split(" (")[0] if r["name"].startswith("static") else r["name"]: r for r in report["compare"]}
    names = [r["name"] for r in report["compare"]]
    assert names[:2] == ["no advice", "advised"] and len(names) == 5, names
    speeds = [s["advised_kmh"] for s in advised["timeline"] if s["advised_kmh"] is not None and s["applied"]]
    mean = float(np.mean(speeds))
    static = [r for r in report["compare"] if r["mode"] == "static-limit"]
    assert [r["static_limit_kmh"] for r in static] == [pytest.approx(mean, abs=0.05), 100.0]
    assert rows["no advice"]["co2_saving_pct"] == 0.0 and rows["no advice"]["travel_time_cost_pct"] == 0.0
    assert rows["advised"]["co2_g_per_km"] == report["co2"]["advised_g_per_km"]
    assert rows["no advice"]["co2_g_per_km"] == baseline["summary"]["total"]["co2_g_per_km"]
    for row in report["compare"]:
        assert row["co2_g_per_km"] > 0.0 and row["travel_time_s"] > 0.0 and row["throughput_veh_per_h"] > 0.0, row
        assert set(row["by_class"]) == set(baseline["summary"]["by_type"]), row
    # the limit was really applied: compliant cars under it in the zone, every step with cars there
    limited = demo.json("compare-static-fixed.json")
    assert limited["mode"] == "static-limit" and sum(s["applied"] for s in limited["timeline"]) > 0
    assert demo.json("compare-smooth.json")["mode"] == "smooth-compliant"
