"""``mpccsas bench --soak``: many rounds while vehicles crash and come back.

A static fleet (default the paper's case 3, 122 processes) runs against a router with
``restart_dead`` on; every ``kill_every_s`` a random live vehicle is SIGKILLed (a crash, or a
car gone from radio range without a goodbye) and the launcher starts it again. The soak counts
ok, aborted and wrong rounds (an ok round whose advice is not the oracle's for its member set:
must be 0), the kills and restarts, and the resident memory (VmRSS) of the base station and of
the router every ``memory_at`` ok rounds (``rss_series``): a leak shows as growth that goes on with
the kills, a high-water mark as growth that stops.
"""

from __future__ import annotations

import logging
import random
import threading
import time
from pathlib import Path
from typing import Any

from nodes.bench.fanout import BenchError
from nodes.bench.fleet import stats_ms
from nodes.launch.fleet import BASE_ID, Fleet, RoundsTimeout, collect, matches_oracle
from nodes.net import zconfig
from nodes.net.lifecycle import open_session
from nodes.net.runtime import NodeRuntime
from nodes.net.zone_config import load as load_zone
from nodes.roles.observer import Observer

_log = logging.getLogger("mpccsas.nodes.bench")


def rss_kib(pid: int) -> int | None:
    """Resident memory of ``pid`` in KiB (``VmRSS`` of /proc), None if it is gone."""
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                return int(line.split()[1])
    except (OSError, ValueError, IndexError):
        return None
    return None


class Killer(threading.Thread):
    """SIGKILLs a random live vehicle of ``fleet`` every ``every_s`` seconds until stopped."""

    def __init__(self, fleet: Fleet, every_s: float, seed: int) -> None:
        super().__init__(name="soak-killer", daemon=True)
        self.fleet, self.every_s = fleet, every_s
        self.rng = random.Random(seed)
        self.kills: list[str] = []
        self._done = threading.Event()

    def run(self) -> None:
        while not self._done.wait(self.every_s):  # the schedule of the load, not a synchronisation
            live = sorted(n for n, p in list(self.fleet.procs.items())
                          if n in self.fleet.models and p.returncode is None)  # fmt: skip
            if live:
                victim = self.rng.choice(live)
                self.fleet.procs[victim].kill()
                self.kills.append(victim)

    def stop(self) -> None:
        self._done.set()
        if self.is_alive():
            self.join(timeout=5.0)


def soak(
    endpoint: str,
    router_pid: int | None,
    config: Path,
    *,
    rounds: int,
    memory_at: int,
    kill_every_s: float,
    workdir: Path,
    period_s: float | None = None,
    seed: int = 0,
    log_level: str = "WARNING",
) -> dict[str, Any]:
    """Run the soak; returns the bench.json ``soak`` section.

    Raises:
        ProcError: the base station or the dummy did not start.
        BenchError: the rounds did not complete in time.
    """
    zone = load_zone(config)
    period = period_s if period_s is not None else zone.period_s
    fleet = Fleet(zone, config, [endpoint], workdir, period, log_level, restart_dead=True)
    vehicles = zone.vehicle_ids()
    per_round = period + zone.round.timeout_s
    t0 = time.monotonic()
    series: list[dict[str, Any]] = []

    def sample(ok_rounds: int, kills: int) -> None:
        router = rss_kib(router_pid) if router_pid is not None else None
        series.append({"ok_rounds": ok_rounds, "kills": kills, "base": rss_kib(fleet.procs[BASE_ID].pid),
                       "router": router})  # fmt: skip

    killer = Killer(fleet, kill_every_s, seed)
    try:
        with open_session(zconfig.build_config(zconfig.client_options([endpoint]))) as session:
            observer = Observer(NodeRuntime(session, zone.zone, fleet.observer_keys(), _log), BASE_ID)
            fleet.start_services(min_members=len(vehicles))
            fleet.start_vehicles(vehicles)
            startup_s = time.monotonic() - t0
            killer.start()
            try:
                # Every memory_at ok rounds a sample: the series tells a leak (growth that goes on
                # with the kills) from a high-water mark that is reached once and then kept.
                for target in [*range(memory_at, rounds, memory_at), rounds]:
                    records = collect(fleet, observer, target, 120.0 + target * per_round)
                    sample(target, len(killer.kills))
            except RoundsTimeout as exc:
                raise BenchError(f"soak: {exc} ({len(killer.kills)} kills so far)") from exc
            killer.stop()
            fleet.stop()
    finally:
        try:
            killer.stop()
        finally:
            fleet.stop()  # whatever the killer did, no process of the soak outlives it
    ok = [r for r in records if r["status"] == "ok"]
    memory = {who: [series[0][who], series[-1][who]] for who in ("base", "router")}
    growth = {
        who: round(100.0 * (m[1] - m[0]) / m[0], 1) if len(m) == 2 and m[0] and m[1] else None
        for who, m in memory.items()
    }
    return {
        "config": str(config), "vehicles": len(vehicles), "period_s": period, "kill_every_s": kill_every_s,
        "rounds": len(records), "ok": len(ok), "aborted": len(records) - len(ok),
        "wrong": sum(1 for r in ok if not matches_oracle(r)), "kills": len(killer.kills),
        "restarts": sum(fleet.restarts.values()), "memory_at": memory_at,
        "rss_kib": memory, "rss_growth_pct": growth, "rss_series": series,
        "latency": stats_ms([r["latency_ms"] for r in ok]),
        "startup_s": startup_s, "wall_s": time.monotonic() - t0,
    }  # fmt: skip
