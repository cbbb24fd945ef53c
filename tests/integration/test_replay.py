"""Replays of an earlier bridge run and of old advice, into a running lockstep zone (issue 20, item 7).

A real router, a real base station (``--schedule step``: a round per graph epoch, as with the
SUMO bridge) and three corridor vehicle processes (routes z1 and z2, bridge topology) in zone z1;
tests/integration/replay_road.py stands in for the bridge (one run: graphs and positions signed
with the bridge's key, run id and timestamp) and is the vehicles' driver. Once rounds run it
replays reports of an earlier run, genuinely signed, an hour old, with epochs 1000 ahead: a graph
(taken by its epoch, it made every later genuine graph stale and the lockstep zone stopped) and
positions placing the platoon in z2 (taken, they moved every car out of z1's rounds). Then it
replays the oldest genuine sealed advice it got.

Checked: ok rounds of the whole platoon go on after the replay, at genuine epochs; no vehicle
hands over; the base and every vehicle counted the replay ``stale``; the driver counted the old
advice ``stale_advice``.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import pytest

from nodes.net import keys as keyfiles
from nodes.net.zone_config import station_ids
from tests.integration.conftest import Router
from tests.integration.procs import EVENT_PREFIX, Proc, ProcSet, python_argv

pytestmark = pytest.mark.integration

ZONES = ("z1", "z2")
PLATOON = {"car-1": "R004", "car-2": "R005", "car-3": "R011"}
READY_S = 60.0
ROUNDS_S = 60.0
OK_ROUNDS = 3

CONFIG = """\
[zone]
period_s = 0.3
timeout_s = 2.0

[round]
m = 20
lo_kmh = 40.0
hi_kmh = 130.0
mask = "group"

[graph]
topology = "bridge"

[policy]
min_members = 3

[[zones]]
id = "z1"
start_m = 0.0
end_m = 1000.0

[[zones]]
id = "z2"
start_m = 1000.0
end_m = 2000.0
"""


def events(proc: Proc, name: str) -> list[dict[str, Any]]:
    out = []
    for line in proc.stdout_lines():
        if line.startswith(EVENT_PREFIX):
            record = json.loads(line[len(EVENT_PREFIX) :])
            if record.get("event") == name:
                out.append(record)
    return out


@pytest.mark.timeout(200)
def test_replayed_reports_of_an_earlier_run_and_old_advice_change_nothing(
    procs: ProcSet, router: Router, tmp_path: Path
) -> None:
    config = tmp_path / "corridor.toml"
    config.write_text(CONFIG)
    provisioner = keyfiles.Provisioner(tmp_path / "keys")
    base_id, dummy_id = station_ids(ZONES[0])
    for node, role in [(base_id, "base"), (dummy_id, "dummy"), ("bridge", "bridge"),
                       *((v, "vehicle") for v in PLATOON)]:  # fmt: skip
        provisioner.issue(node, role)
    key = lambda node: str(tmp_path / "keys" / f"{node}.key")  # noqa: E731
    local = ["--connect", router.endpoint, "--log-level", "WARNING"]
    base = procs.spawn(python_argv("nodes.cli", "base", "--config", str(config), "--zone", ZONES[0], "--key",
                                   key(base_id), "--dummy-id", dummy_id, "--min-members", "3", "--schedule", "step",
                                   *local), base_id)  # fmt: skip
    road_argv = python_argv("tests.integration.replay_road", "--connect", router.endpoint, "--key", key("bridge"),
                            "--zones", ",".join(ZONES), "--vehicles", ",".join(PLATOON))  # fmt: skip
    road = procs.spawn(road_argv, "road", stdin=True)
    routes = [arg for z in ZONES for arg in ("--route", f"{z}={station_ids(z)[0]}@{router.endpoint}")]
    vehicles = {}
    for vid, model in PLATOON.items():
        argv = python_argv("nodes.cli", "vehicle", "--key", key(vid), "--zone", ZONES[0], "--base-id", base_id,
                           "--model", model, "--config", str(config), "--advice-to", "bridge",
                           *routes, *local)  # fmt: skip
        vehicles[vid] = procs.spawn(argv, vid)
    for proc in [base, road, *vehicles.values()]:
        proc.wait_ready(READY_S)

    def ok_rounds(after_epoch: int = 0) -> list[dict[str, Any]]:
        return [r for r in events(road, "report") if r["status"] == "ok" and sorted(r["members"]) == sorted(PLATOON)
                and r["epoch"] > after_epoch]  # fmt: skip

    road.wait_line(lambda _line: len(ok_rounds()) >= OK_ROUNDS, ROUNDS_S)
    road.send_line("replay")
    replayed = road.wait_event("replayed", 15.0)
    road.wait_line(lambda _line: len(ok_rounds(replayed["at_epoch"])) >= OK_ROUNDS, ROUNDS_S)
    road.send_line("replay-advice")
    stale_advice = road.wait_event("advice_replayed", 30.0)["stale"]

    after = ok_rounds(replayed["at_epoch"])
    assert all(r["epoch"] < replayed["epoch"] for r in after), after  # the genuine run's epochs
    assert stale_advice >= 1, "the driver applied an older round's advice"
    assert base.stop() == 0, base.stderr_tail()
    (base_stats,) = events(base, "stats")
    assert base_stats["rejected"].get("stale", 0) >= 1, base_stats
    for vid, proc in vehicles.items():
        assert proc.stop() == 0, proc.stderr_tail()
        assert events(proc, "handover") == [], (vid, events(proc, "handover"))
        stats = events(proc, "stats")[-1]
        assert stats["rejected"].get("stale", 0) >= 2, (vid, stats)  # the graph and the positions
