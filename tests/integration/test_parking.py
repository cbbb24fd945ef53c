"""Parked frames against a real flood (issue 20, item 6): a vehicle's memory stays bounded.

A real router, one ``mpccsas vehicle`` process and the hostile client of
:mod:`tests.integration.park_flood`, which puts ~270 MB of current-version shares from 400 fresh
ids on the vehicle's share key (each frame within the share limit: without a byte budget the
vehicle parked 256 senders x 8 of them, ~170 MB), 16 one-MiB seats from fresh ids on its seat key
and 16 seats claiming the base station on ``seat/*``. No base station runs, so the vehicle has
nobody's key but its own and every frame reaches the parking decision.

Checked: the vehicle's peak RSS (``VmHWM`` in /proc/<pid>/status, read once the flood is through)
grew by less than :data:`RSS_GROWTH_MAX` over its RSS before the flood; it never held more than
:data:`~nodes.net.runtime.PARK_MAX_BYTES` parked and counted ``park_full``;
no seat sender's certificate was ever asked for (refused, not parked); every ``seat/*`` frame was
dropped as ``wildcard_key``. The figures are printed (``pytest -s``).
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import pytest

from nodes.net import keys
from nodes.net.lifecycle import EVENT_PREFIX
from nodes.net.runtime import PARK_MAX_BYTES
from tests.integration.conftest import Router
from tests.integration.procs import Proc, ProcSet, python_argv

pytestmark = pytest.mark.integration

MIB = 1024 * 1024
RSS_GROWTH_MAX = 128 * MIB
"""Measured on 2 cores: 82-93 MiB with the byte budget (its 4 MiB, the inbox's 16 MiB while the
loop is busy, and zenoh's and the allocator's buffers for ~100 MB/s of frames), 177 MiB without
it. The budget itself is checked exactly by the vehicle's ``parked_peak_bytes``."""
SEAT_SENDERS = WILDCARDS = 16


def status_kib(proc: Proc, field: str) -> int:
    """A ``kB`` field of the process's /proc/<pid>/status (VmRSS, VmHWM)."""
    for line in Path(f"/proc/{proc.pid}/status").read_text().splitlines():
        if line.startswith(field + ":"):
            return int(line.split()[1])
    raise AssertionError(f"no {field} in /proc/{proc.pid}/status")


def stats_of(proc: Proc) -> dict[str, Any]:
    (line,) = [x for x in proc.stdout_lines() if x.startswith(EVENT_PREFIX) and '"event":"stats"' in x]
    record: dict[str, Any] = json.loads(line[len(EVENT_PREFIX) :])
    return record


@pytest.mark.timeout(240)
def test_a_flood_of_fresh_senders_parks_within_the_byte_budget(procs: ProcSet, router: Router, tmp_path: Path) -> None:
    key = keys.Provisioner(tmp_path / "keys").issue("R011-1", "vehicle")
    vehicle = procs.spawn(python_argv("nodes.cli", "vehicle", "--key", str(key), "--model", "R011", "--zone", "zone-0",
                                      "--connect", router.endpoint, "--log-level", "WARNING"), "vehicle")  # fmt: skip
    vehicle.wait_ready(60.0)
    before = status_kib(vehicle, "VmRSS")
    out = tmp_path / "flood.json"
    flood = procs.spawn(python_argv("tests.integration.park_flood", "--connect", router.endpoint, "--zone", "zone-0",
                                    "--target", "R011-1", "--seat-senders", str(SEAT_SENDERS), "--wildcards",
                                    str(WILDCARDS), "--out", str(out)), "park-flood")  # fmt: skip
    flood.wait_ready(30.0)
    drained = flood.wait_event("drained", 180.0)
    peak = status_kib(vehicle, "VmHWM")
    assert flood.wait(30.0) == 0, flood.stderr_tail()
    assert vehicle.stop() == 0, vehicle.stderr_tail()
    attack = json.loads(out.read_text())
    stats = stats_of(vehicle)
    rejected = stats["rejected"]
    growth = (peak - before) * 1024
    print(json.dumps({"rss_before_kib": before, "rss_peak_kib": peak, "growth_mib": growth / MIB,
                      "sent": attack["sent"], "sent_mib": attack["bytes"] / MIB, "rejected": rejected,
                      "parked_peak_bytes": stats["parked_peak_bytes"]}))  # fmt: skip
    assert drained["ok"], "the vehicle never asked for the marker's certificate: the flood is not through"
    asked = set(attack["asked"])
    assert asked & set(attack["share_senders"]), "no share sender was fetched: nothing was parked at all"
    assert not asked & set(attack["seat_senders"]), "a seat from a fresh id was parked (its certificate fetched)"
    assert rejected.get("wildcard_key", 0) == WILDCARDS, rejected
    assert rejected.get("unknown_sender", 0) >= SEAT_SENDERS, rejected
    assert rejected.get("park_full", 0) > 0, rejected
    assert 0 < stats["parked_peak_bytes"] <= PARK_MAX_BYTES, stats
    assert growth < RSS_GROWTH_MAX, f"RSS grew by {growth / MIB:.0f} MiB under the parking flood"
