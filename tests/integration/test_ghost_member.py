"""The ghost member (issue 20, item 5), as real processes: a hostile zenoh client declares the
member token of a certified vehicle whose process is not running and serves that vehicle's genuine
certificate (tests/integration/ghost_member.py). Before check-in proved the key, the base seated
it: every round aborted on its missing aggregate and the blame rule excluded its honest ring
successor. Now the base challenges every token holder with a fresh nonce and seats only one that
answers with the certified key: the ghost is never in a round, the five honest vehicles complete
ok rounds, and the failed challenge is counted (``auth`` for a forged answer, ``unknown_sender``
for none).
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
GHOST = "R018-1"
READY_S = 60.0


def _events(proc: Proc, name: str) -> list[dict[str, object]]:
    lines = [json.loads(x[len(EVENT_PREFIX) :]) for x in proc.stdout_lines() if x.startswith(EVENT_PREFIX)]
    return [e for e in lines if e.get("event") == name]


@pytest.mark.timeout(180)
@pytest.mark.parametrize(("mode", "counted"), [("forge", "auth"), ("silent", "unknown_sender")])
def test_a_ghost_member_is_never_seated(
    procs: ProcSet, router: Router, tmp_path: Path, mode: str, counted: str
) -> None:
    zone = load_zone(CASE1)
    keys = tmp_path / "keys"
    plan = keys_cmd.plan(argparse.Namespace(config=[CASE1], node=["watch:observer"], base_id="base",
                                            dummy_id="dummy", no_services=False))  # fmt: skip
    keys_cmd.provision(keys, plan)
    common = ["--connect", router.endpoint, "--log-level", "WARNING"]
    procs.spawn(python_argv("nodes.cli", "dummy", "--key", str(keys / "dummy.key"), *common), "dummy").wait_ready(
        READY_S
    )
    # The ghost first: the base sees its token (liveliness history) before any honest one.
    ghost = procs.spawn(python_argv("tests.integration.ghost_member", "--key", str(keys / f"{GHOST}.key"),
                                    "--mode", mode, "--connect", router.endpoint), "ghost")  # fmt: skip
    ghost.wait_ready(READY_S)
    honest = [(vid, model) for vid, model in zone.vehicle_ids() if vid != GHOST]
    base = procs.spawn(python_argv("nodes.cli", "base", "--key", str(keys / "base.key"), "--config", str(CASE1),
                                   "--expect", ",".join(v for v, _ in honest), "--period", "0.1", *common),
                       "base")  # fmt: skip
    base.wait_ready(READY_S)
    watch = procs.spawn(python_argv("tests.integration.cheating_vehicle", "watch", "--key", str(keys / "watch.key"),
                                    "--connect", router.endpoint), "watch")  # fmt: skip
    watch.wait_ready(READY_S)
    vehicles = []
    for vid, model in honest:
        argv = python_argv("nodes.cli", "vehicle", "--key", str(keys / f"{vid}.key"), "--model", model,
                           "--zone", zone.zone, "--config", str(CASE1), *common)  # fmt: skip
        vehicles.append(procs.spawn(argv, vid))
    for proc in vehicles:
        proc.wait_ready(READY_S)
    for _ in range(3):
        watch.wait_line(lambda line: line.startswith(EVENT_PREFIX) and '"status": "ok"' in line, 90.0)
    reports = _events(watch, "report")
    assert all(GHOST not in r["members"] for r in reports), reports  # type: ignore[operator]
    ok = [r for r in reports if r["status"] == "ok"]
    assert len(ok) >= 3 and all(r["members"] == sorted(v for v, _ in honest) for r in ok), ok
    assert all(not r["blamed"] and not r["excluded"] for r in reports), reports
    assert base.stop() == 0, base.stderr_tail()
    (stats,) = _events(base, "stats")
    rejected = stats["rejected"]
    assert isinstance(rejected, dict) and rejected.get(counted, 0) >= 1, stats
    assert ghost.returncode is None  # it held its token throughout
