"""The corridor (issue 12) across real network namespaces: three zones, each its own host with
its own router, base station and dummy; router k meshed with router k-1; a road host with a
veth link to each zone's router and nothing else.

A platoon of four vehicle processes starts in zone z1 and is moved z1 -> z2 -> z3 by the
bridge's signed positions (tests/integration/corridor_road.py stands in for the SUMO bridge and
observes every zone; it is a client of z1's router only, so z2's and z3's reports, advice and
positions cross the mesh). Each vehicle keeps its one process and key file, takes part in ok
rounds of every zone, adopts only the grid oracle's speed, and is never in two zones' ok rounds
at once. Positions that no bridge signed, or the bridge's positions of another zone replayed on
a zone's key, move nobody and are counted.
"""

from __future__ import annotations

import json
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import pytest

from mpccsas.optimum import grid_optimum
from nodes.net import keys as keyfiles
from nodes.net.zone_config import load as load_zone
from nodes.net.zone_config import station_ids
from nodes.roles.models import resolve_model
from tests.integration.netns import NetnsLab, netns_lab
from tests.integration.procs import EVENT_PREFIX, Proc, ProcSet, python_argv

pytestmark = pytest.mark.integration

ZONES = ("z1", "z2", "z3")
PLATOON = {"car-1": "R004", "car-2": "R005", "car-3": "R011", "car-4": "R012"}
OK_ROUNDS_PER_ZONE = 3
READY_S = 60.0
ROUNDS_S = 40.0
PORT = 7447

CORRIDOR_TOML = """\
[zone]
period_s = 0.3
timeout_s = 2.0

[round]
m = 40
lo_kmh = 40.0
hi_kmh = 130.0
mask = "group"

[graph]
topology = "ring"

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

[[zones]]
id = "z3"
start_m = 2000.0
end_m = 3000.0
"""


def road_ip(k: int) -> tuple[str, str]:
    """(zone k's end, the road's end) of the link between the road and zone k."""
    return f"10.251.{10 + k}.1", f"10.251.{10 + k}.2"


def mesh_ip(k: int) -> tuple[str, str]:
    """(zone k's end, zone k-1's end) of the mesh link between them."""
    return f"10.251.{20 + k}.1", f"10.251.{20 + k}.2"


@dataclass
class Corridor:
    lab: NetnsLab
    road: str
    zone_ns: dict[str, str]
    config: Path
    keys: Path
    procs: ProcSet
    vehicles: dict[str, Proc] = field(default_factory=dict)

    def endpoint(self, zone: str) -> str:
        return f"tcp/{road_ip(ZONES.index(zone) + 1)[0]}:{PORT}"

    def spawn(self, ns: str, name: str, *argv: str) -> Proc:
        return self.procs.spawn(self.lab.exec(ns, python_argv("nodes.cli", *argv)), name)


@pytest.fixture
def corridor(procs: ProcSet, tmp_path: Path) -> Iterator[Corridor]:
    with netns_lab(procs, "mpc") as lab:
        road = lab.add("road")
        zone_ns = {z: lab.add(z) for z in ZONES}
        for k, z in enumerate(ZONES, 1):
            lab.link(zone_ns[z], road_ip(k)[0], road, road_ip(k)[1])
            if k > 1:
                lab.link(zone_ns[z], mesh_ip(k)[0], zone_ns[ZONES[k - 2]], mesh_ip(k)[1])
        config = tmp_path / "corridor.toml"
        config.write_text(CORRIDOR_TOML)
        provisioner = keyfiles.Provisioner(tmp_path / "keys")
        for z in ZONES:
            base_id, dummy_id = station_ids(z)
            provisioner.issue(base_id, "base")
            provisioner.issue(dummy_id, "dummy")
        for vid in PLATOON:
            provisioner.issue(vid, "vehicle")
        provisioner.issue("bridge", "bridge")
        provisioner.issue("intruder", "observer")
        yield Corridor(lab, road, zone_ns, config, tmp_path / "keys", procs)


def events(proc: Proc, name: str) -> list[dict[str, Any]]:
    out = []
    for line in proc.stdout_lines():
        if line.startswith(EVENT_PREFIX):
            record = json.loads(line[len(EVENT_PREFIX) :])
            if record.get("event") == name:
                out.append(record)
    return out


@pytest.mark.timeout(150)
def test_a_platoon_is_handed_over_along_three_zones_across_the_router_mesh(corridor: Corridor) -> None:
    c = corridor
    key = lambda node: str(c.keys / f"{node}.key")  # noqa: E731
    for k, z in enumerate(ZONES, 1):
        mesh = ["--connect", f"tcp/{mesh_ip(k)[1]}:{PORT}"] if k > 1 else []
        argv = python_argv("nodes.net.router", "--listen", f"tcp/0.0.0.0:{PORT}", *mesh)
        c.procs.spawn(c.lab.exec(c.zone_ns[z], argv), f"router-{z}").wait_ready(READY_S)
    for z in ZONES:
        base_id, dummy_id = station_ids(z)
        local = ["--connect", f"tcp/127.0.0.1:{PORT}", "--log-level", "WARNING"]
        c.spawn(c.zone_ns[z], dummy_id, "dummy", "--zone", z, "--base-id", base_id, "--key", key(dummy_id), *local)
        c.spawn(c.zone_ns[z], base_id, "base", "--config", str(c.config), "--zone", z, "--key", key(base_id),
                "--dummy-id", dummy_id, "--min-members", "3", *local)  # fmt: skip
    road = c.procs.spawn(
        c.lab.exec(c.road, python_argv("tests.integration.corridor_road", "--connect", c.endpoint(ZONES[0]),
                                       "--key", key("bridge"), "--intruder-key", key("intruder"),
                                       "--zones", ",".join(ZONES), "--vehicles", ",".join(PLATOON))),
        "road", stdin=True,
    )  # fmt: skip
    routes = [arg for z in ZONES for arg in ("--route", f"{z}={station_ids(z)[0]}@{c.endpoint(z)}")]
    for vid, model in PLATOON.items():
        c.vehicles[vid] = c.spawn(
            c.road, vid, "vehicle", "--key", key(vid), "--zone", ZONES[0], "--base-id", station_ids(ZONES[0])[0],
            "--connect", c.endpoint(ZONES[0]), "--model", model, "--config", str(c.config), "--advice-to", "bridge",
            *routes, "--log-level", "WARNING",
        )  # fmt: skip
    for proc in c.procs:
        if proc.name.startswith(("base", "dummy", "car", "road")):
            proc.wait_ready(READY_S)
    pids = {vid: proc.pid for vid, proc in c.vehicles.items()}

    grid = load_zone(c.config, ZONES[0]).round.grid

    def oracle(members: list[str]) -> float:
        return grid_optimum([resolve_model(PLATOON[m]) for m in members], grid)[1]

    def ok_rounds(zone: str) -> list[dict[str, Any]]:
        """The zone's ok rounds of the whole platoon whose four advices are all in."""
        reports = [r for r in events(road, "report") if r["zone"] == zone and r["status"] == "ok"
                   and sorted(r["members"]) == sorted(PLATOON)]  # fmt: skip
        advice = events(road, "advice")
        return [r for r in reports if {a["vehicle"] for a in advice if a["zone"] == zone and a["r"] == r["r"]}
                == set(PLATOON)]  # fmt: skip

    for k, zone in enumerate(ZONES):
        if k == 1:
            # Before the real move: positions that must move nobody (a non-bridge signer on z3's
            # key; the bridge's z1 positions replayed on z3's key).
            road.send_line("forge z3")
            road.wait_event("forged", 15.0)
        if k > 0:
            road.send_line(f"move {zone}")
            road.wait_event("moved", 15.0)
        road.wait_line(lambda _line, z=zone: len(ok_rounds(z)) >= OK_ROUNDS_PER_ZONE, ROUNDS_S)  # type: ignore[misc]

    reports = events(road, "report")
    advice = events(road, "advice")
    for proc in c.vehicles.values():
        proc.terminate()
    for proc in c.vehicles.values():
        assert proc.wait(15.0) == 0, proc.stderr_tail()

    # One process and one key per car all along: no restart, one READY, two handovers in order.
    for vid, proc in c.vehicles.items():
        assert proc.pid == pids[vid]
        assert sum(1 for line in proc.stdout_lines() if line.startswith("READY ")) == 1
        hops = [(h["from"], h["to"]) for h in events(proc, "handover")]
        assert hops == [("z1", "z2"), ("z2", "z3")], (vid, hops)
        assert [e["zone"] for e in events(proc, "zone")] == ["z2", "z3"]
        stats = events(proc, "stats")[-1]
        assert stats["handovers"] == 2 and stats["zone"] == "z3"
        # the forged frames were seen and refused: the replay (auth) and the intruder's (role;
        # unknown_sender if its certificate fetch missed on a loaded machine: refused all the same)
        rejected = stats["rejected"]
        assert rejected.get("auth", 0) >= 1, stats
        assert rejected.get("role", 0) + rejected.get("unknown_sender", 0) >= 1, stats

    # Rounds in every zone, every advice the grid oracle's, no car in two zones' rounds at once.
    for zone in ZONES:
        assert len(ok_rounds(zone)) >= OK_ROUNDS_PER_ZONE, zone
    ok = [r for r in reports if r["status"] == "ok"]
    members = {(r["zone"], r["r"]): r["members"] for r in ok}
    checked = [a for a in advice if (a["zone"], a["r"]) in members]
    wrong = [a for a in checked if abs(a["speed"] - oracle(members[a["zone"], a["r"]])) > 1e-9]
    assert len(checked) >= 4 * OK_ROUNDS_PER_ZONE * len(ZONES) and wrong == []
    for vid in PLATOON:
        # An ok round had the car from its announce to its decision (its aggregate was in).
        spans = [(r["t_announce"], r["t_end"], r["zone"]) for r in ok if vid in r["members"]]
        assert {z for _, _, z in spans} == set(ZONES)
        for a0, a1, za in spans:
            for b0, b1, zb in spans:
                assert za == zb or a1 <= b0 or b1 <= a0, f"{vid} in rounds of {za} ({a0}-{a1}) and {zb} ({b0}-{b1})"
