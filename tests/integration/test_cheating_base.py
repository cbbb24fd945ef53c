"""A base station that cheats, against real vehicle processes (the vehicle policy, README threat model).

Six vehicles of the paper's case 1 under the zone's group-permuted mask, each with its zone
config, on a real router; the base station is tests/integration/rogue_base.py, which holds the
genuine base key. Every cheating announce is signed correctly, and every one must leave the
vehicles silent: no share, no aggregate. The honest control announce that follows must get
shares and aggregates (else the silence proves nothing). Each vehicle counts its refusals by
reason (``policy_<reason>``), printed in its stats line when it stops.
"""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from nodes.launch import keys_cmd
from nodes.net.lifecycle import EVENT_PREFIX
from nodes.net.zone_config import load as load_zone
from tests.integration.conftest import Router
from tests.integration.procs import ProcSet, python_argv

pytestmark = pytest.mark.integration

REPO = Path(__file__).resolve().parents[2]
CASE1 = REPO / "configs" / "paper_case1.toml"
ATTACKS = {
    "one member, public mask 1x+0": "policy_mask",
    "mask downgrade": "policy_mask",
    "every member shares only with the dummy": "policy_out_neighbours",
    "2-point grid": "policy_grid",
    "cost_bound probe": "policy_cost_bound",
    "a vertex the zone does not use": "policy_vertex",
    "graph edit": "policy_graph",
    # made-up rosters (seat_problem: a counted protocol rejection, or the policy's identity check)
    "the base as out-neighbour": "protocol",
    "the base as in-neighbour": "protocol",
    "the base as leader": "protocol",
    "emptied in-neighbours": "policy_in_neighbours",
    "an extended member list": "protocol",
    "a false n_members": "protocol",
    "an undeclared dummy": "policy_identity",
}


def _events(lines: list[str], name: str) -> list[dict[str, object]]:
    out = [json.loads(line[len(EVENT_PREFIX) :]) for line in lines if line.startswith(EVENT_PREFIX)]
    return [e for e in out if e.get("event") == name]


@pytest.mark.timeout(180)
def test_every_cheating_announce_leaves_the_vehicles_silent(procs: ProcSet, router: Router, tmp_path: Path) -> None:
    config = tmp_path / "zone.toml"
    text = CASE1.read_text().replace('mask = "affine"', 'mask = "group-permuted"').replace('masks = ["affine"]\n', "")
    config.write_text(text)
    zone = load_zone(config)
    keys = tmp_path / "keys"
    args = keys_cmd.plan(_ns(config))
    keys_cmd.provision(keys, args)
    vehicles = {}
    for vid, model in zone.vehicle_ids():
        argv = python_argv("nodes.cli", "vehicle", "--key", str(keys / f"{vid}.key"), "--model", model,
                           "--zone", zone.zone, "--config", str(config), "--connect", router.endpoint,
                           "--log-level", "WARNING", "--advice-to", "base")  # fmt: skip
        vehicles[vid] = procs.spawn(argv, vid)
    for proc in vehicles.values():
        proc.wait_ready(60.0)
    rogue = procs.spawn(python_argv("tests.integration.rogue_base", "--connect", router.endpoint, "--config",
                                    str(config), "--key", str(keys / "base.key"), "--vehicles", str(len(vehicles))),
                        "rogue")  # fmt: skip
    rogue.wait_ready(60.0)
    assert rogue.wait(120.0) == 0, rogue.stderr_tail()
    results = {e["name"]: e for e in _events(rogue.stdout_lines(), "attack")}
    assert set(results) == {*ATTACKS, "honest control"}, results
    for name in ATTACKS:
        assert results[name]["shares"] == 0 and results[name]["aggregates"] == 0, results[name]
    control = results["honest control"]
    assert control["shares"] >= len(vehicles) and control["aggregates"] >= len(vehicles), control
    # The control's outcome with a vertex offset its announce did not call for moves no advice;
    # the genuine outcome right after it is adopted by every member.
    (outcome,) = _events(rogue.stdout_lines(), "result")
    assert outcome["offset_advised"] == [] and outcome["genuine_advised"] == sorted(vehicles), outcome
    refusals: dict[str, int] = {}
    for vid, proc in vehicles.items():
        assert proc.stop() == 0, (vid, proc.stderr_tail())
        (stats,) = _events(proc.stdout_lines(), "stats")
        assert stats["rejected"].get("protocol", 0) >= 1, (vid, stats)  # type: ignore[union-attr]  # the offset
        for reason, n in stats["rejected"].items():  # type: ignore[union-attr]
            if reason.startswith("policy_") or reason == "protocol":
                refusals[reason] = refusals.get(reason, 0) + n
    # Every vehicle an attack is aimed at counts it under the attack's reason (and each counts
    # the control's forged offset as a protocol rejection).
    expected = {"protocol": len(vehicles)}
    for name, reason in ATTACKS.items():
        victims = results[name]["victims"]
        assert victims, name  # type: ignore[truthy-bool]
        expected[reason] = expected.get(reason, 0) + len(victims)  # type: ignore[arg-type]
    for reason, n in expected.items():
        assert refusals.get(reason, 0) >= n, (reason, n, refusals)


BRIDGE_ATTACKS = {
    "a closed group cut from the road": "policy_left_out",
    "a group cut without saying so": "policy_graph",
    "a stale epoch": "policy_graph_stale",
}


@pytest.mark.timeout(180)
def test_in_a_bridge_zone_the_road_decides_not_the_base(procs: ProcSet, router: Router, tmp_path: Path) -> None:
    """The zone's graph is the bridge's signed radio graph (here published by an honest bridge
    the rogue process also plays, six cars on a line each reaching two ahead and two behind):
    a base that cuts a closed group out of it (declared as left out, or not declared), or
    announces on an old epoch, is refused by every member it seats; the honest rule's round
    right after gets its shares and aggregates."""
    config = tmp_path / "zone.toml"
    text = CASE1.read_text().replace('mask = "affine"', 'mask = "group-permuted"').replace('masks = ["affine"]\n', "")
    config.write_text(text.replace('topology = "ring"', 'topology = "bridge"\nout_degree = 0'))
    zone = load_zone(config)
    keys = tmp_path / "keys"
    keys_cmd.provision(keys, keys_cmd.plan(_ns(config, ["bridge:bridge"])))
    vehicles = {}
    for vid, model in zone.vehicle_ids():
        argv = python_argv("nodes.cli", "vehicle", "--key", str(keys / f"{vid}.key"), "--model", model,
                           "--zone", zone.zone, "--config", str(config), "--connect", router.endpoint,
                           "--log-level", "WARNING")  # fmt: skip
        vehicles[vid] = procs.spawn(argv, vid)
    for proc in vehicles.values():
        proc.wait_ready(60.0)
    rogue = procs.spawn(python_argv("tests.integration.rogue_base", "--connect", router.endpoint, "--config",
                                    str(config), "--key", str(keys / "base.key"), "--vehicles", str(len(vehicles)),
                                    "--bridge-key", str(keys / "bridge.key")), "rogue")  # fmt: skip
    rogue.wait_ready(60.0)
    assert rogue.wait(120.0) == 0, rogue.stderr_tail()
    results = {e["name"]: e for e in _events(rogue.stdout_lines(), "attack")}
    assert set(results) == {*BRIDGE_ATTACKS, "honest control"}, results
    for name in BRIDGE_ATTACKS:
        assert results[name]["shares"] == 0 and results[name]["aggregates"] == 0, results[name]
    control = results["honest control"]
    assert control["shares"] >= len(vehicles) and control["aggregates"] >= len(vehicles), control
    refusals: dict[str, int] = {}
    for vid, proc in vehicles.items():
        assert proc.stop() == 0, (vid, proc.stderr_tail())
        (stats,) = _events(proc.stdout_lines(), "stats")
        for reason, n in stats["rejected"].items():  # type: ignore[union-attr]
            refusals[reason] = refusals.get(reason, 0) + n
    for name, reason in BRIDGE_ATTACKS.items():
        assert refusals.get(reason, 0) >= len(results[name]["victims"]), (name, reason, refusals)  # type: ignore[arg-type]


def _ns(config: Path, nodes: list[str] | None = None) -> object:
    import argparse

    return argparse.Namespace(config=[config], node=nodes or [], base_id="base", dummy_id="dummy", no_services=False)
