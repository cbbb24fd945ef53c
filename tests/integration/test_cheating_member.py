"""Members that cheat, as real processes (tests/integration/cheating_vehicle.py).

Case 1's six vehicles under the zone's group-permuted mask on a real router, with a real base
station and dummy; one vehicle is a cheater:

- a withholder keeps its member token but sends no share: on the ring its out-neighbour's
  aggregate is missing, and that out-neighbour tells the base station whom it still waits for
  (mpccsas/notice.py), so the base names the withholder alone (before, it could not tell "no
  share came" from "the aggregate was kept back" and named both); after two aborts in a row the
  withholder sits out, and the other five's rounds complete again;
- a liar adds -2^63 at the wire position of 5 km/h: the aggregate's minimum is there, but 5 km/h
  is outside the road's safe band (``[policy] advice_kmh = [30, 130]``), so no honest vehicle
  adopts it (README: a liar can steer the advice only inside the band).
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import pytest

from nodes.launch import keys_cmd
from nodes.net.lifecycle import EVENT_PREFIX
from nodes.net.zone_config import load as load_zone
from tests.integration.conftest import Router
from tests.integration.procs import Proc, ProcSet, python_argv

pytestmark = pytest.mark.integration

REPO = Path(__file__).resolve().parents[2]
CASE1 = REPO / "configs" / "paper_case1.toml"
CHEATER = "R018-1"
WAITING = "R019-1"
"""The cheater's only out-neighbour on the ring: its aggregate is the one missing, never blamed."""


def _config(tmp_path: Path) -> Path:
    text = CASE1.read_text().replace('mask = "affine"', 'mask = "group-permuted"')
    text = text.replace('masks = ["affine"]\n', "advice_kmh = [30.0, 130.0]\n")
    path = tmp_path / "zone.toml"
    path.write_text(text)
    return path


def _events(proc: Proc, name: str) -> list[dict[str, object]]:
    lines = [json.loads(x[len(EVENT_PREFIX) :]) for x in proc.stdout_lines() if x.startswith(EVENT_PREFIX)]
    return [e for e in lines if e.get("event") == name]


def _fleet(
    procs: ProcSet, router: Router, tmp_path: Path, mode: str, cheater: str = CHEATER
) -> tuple[dict[str, Proc], Proc]:
    config = _config(tmp_path)
    zone = load_zone(config)
    keys = tmp_path / "keys"
    plan = keys_cmd.plan(argparse.Namespace(config=[config], node=["watch:observer"], base_id="base",
                                            dummy_id="dummy", no_services=False))  # fmt: skip
    keys_cmd.provision(keys, plan)
    common = ["--connect", router.endpoint, "--log-level", "WARNING"]
    procs.spawn(python_argv("nodes.cli", "dummy", "--key", str(keys / "dummy.key"), *common), "dummy").wait_ready(60)
    base = procs.spawn(python_argv("nodes.cli", "base", "--key", str(keys / "base.key"), "--config", str(config),
                                   "--min-members", "6", "--period", "0.1", *common), "base")  # fmt: skip
    base.wait_ready(60)
    watch = procs.spawn(python_argv("tests.integration.cheating_vehicle", "watch", "--key", str(keys / "watch.key"),
                                    "--connect", router.endpoint), "watch")  # fmt: skip
    watch.wait_ready(60)
    vehicles = {}
    for vid, model in zone.vehicle_ids():
        argv = ["--key", str(keys / f"{vid}.key"), "--model", model, "--zone", zone.zone, "--config", str(config),
                *common]  # fmt: skip
        module = ("tests.integration.cheating_vehicle", "--mode", mode) if vid == cheater else ("nodes.cli", "vehicle")
        vehicles[vid] = procs.spawn(python_argv(*module, *argv), vid)
    for proc in vehicles.values():
        proc.wait_ready(60)
    return vehicles, watch


def _reports(watch: Proc, want_ok: int, timeout: float) -> list[dict[str, object]]:
    for _ in range(want_ok):
        watch.wait_line(lambda line: line.startswith(EVENT_PREFIX) and '"status": "ok"' in line, timeout)
    return _events(watch, "report")


@pytest.mark.timeout(180)
def test_a_withholding_member_is_named_and_sits_out(procs: ProcSet, router: Router, tmp_path: Path) -> None:
    _, watch = _fleet(procs, router, tmp_path, "withhold")
    reports = _reports(watch, 3, 90.0)
    first_ok = next(i for i, r in enumerate(reports) if r["status"] == "ok")
    stalled = [r for r in reports[:first_ok] if r["status"] == "aborted"]
    assert 1 <= len(stalled) <= 2, [(r["status"], r["reason"]) for r in reports[: first_ok + 1]]
    assert all(r["blamed"] == [CHEATER] for r in stalled), stalled
    ok = [r for r in reports if r["status"] == "ok"]
    assert all(CHEATER not in r["members"] and WAITING in r["members"] and len(r["members"]) == 5 for r in ok), ok  # type: ignore[operator,arg-type]
    assert ok[0]["excluded"] == [CHEATER]


LEADER = "R004-1"
"""The smallest id: the member set's leader, which draws the group key."""


@pytest.mark.timeout(180)
@pytest.mark.parametrize("mode", ["split-key", "withhold-key"])
def test_a_leader_that_splits_or_withholds_the_key_is_blamed_not_its_victims(
    procs: ProcSet, router: Router, tmp_path: Path, mode: str
) -> None:
    """Before, a splitting leader's members adopted different speeds and the round counted ok,
    and a withholding leader got its victim and the victim's out-neighbour excluded, never
    itself. Now every share carries the key's confirmation (members under another key refuse
    it) and members still waiting tell the base whom for: the leader is named alone, and after
    two aborts the other five complete rounds."""
    _, watch = _fleet(procs, router, tmp_path, mode, cheater=LEADER)
    reports = _reports(watch, 3, 90.0)
    first_ok = next(i for i, r in enumerate(reports) if r["status"] == "ok")
    stalled = [r for r in reports[:first_ok] if r["status"] == "aborted"]
    assert 1 <= len(stalled) <= 2, [(r["status"], r["reason"], r["blamed"]) for r in reports[: first_ok + 1]]
    assert all(r["blamed"] == [LEADER] for r in stalled), stalled
    ok = [r for r in reports if r["status"] == "ok"]
    assert all(LEADER not in r["members"] and len(r["members"]) == 5 for r in ok), ok  # type: ignore[operator,arg-type]
    assert ok[0]["excluded"] == [LEADER]


@pytest.mark.timeout(180)
def test_a_lying_member_cannot_push_the_advice_out_of_the_safe_band(
    procs: ProcSet, router: Router, tmp_path: Path
) -> None:
    vehicles, watch = _fleet(procs, router, tmp_path, "liar")
    reports = _reports(watch, 8, 90.0)  # 8: a loaded vehicle may still have the last few in flight
    assert len([r for r in reports if r["status"] == "ok"]) >= 8
    for vid, proc in vehicles.items():
        assert proc.stop() == 0, (vid, proc.stderr_tail())
        if vid == CHEATER:
            continue
        (stats,) = _events(proc, "stats")
        refused = stats["rejected"].get("policy_advice_band", 0)  # type: ignore[union-attr]
        # Every ok round's advice was 5 km/h; the last results may still be in flight at the stop.
        assert refused >= 3, (vid, stats)
