"""`mpccsas demo --zones K`: the closed-loop demo on a motorway corridor of K zones.

Each zone of the config's ``[[zones]]`` (configs/corridor.toml) is a roadside unit: its own
router, base station ``base-<zone>`` and dummy ``dummy-<zone>``, its own rounds, masks and group
keys on ``mpccsas/<zone>/``. Router k connects to router k-1 (a chain: zone traffic between
non-neighbours crosses every router between them). Each zone's base and dummy are clients of
their zone's router; the SUMO bridge and this launcher are clients of the first zone's router and
reach the others through the mesh.

A car gets one vehicle process, with one key, for the whole corridor: the launcher starts it
when the car first becomes a participant of any zone, in that zone, with every zone's route
(``--route ZONE=BASE@EP``), and stops it when the car is a participant of none. In between the
vehicle moves by itself, from the bridge's signed positions (nodes/roles/handover.py): it
closes its session on zone A's router and opens one on zone B's. The launcher decides
nothing about zones after the start; it only counts, from the same positions, the handovers
that should happen, and reads the vehicles' own ``handover`` events.
"""

from __future__ import annotations

import argparse
import contextlib
import logging
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from rich.progress import BarColumn, Progress, TextColumn, TimeElapsedColumn

from mpccsas.errors import ConfigError
from nodes.launch.corridor_report import build_corridor_report, draw_corridor_plots, handover_events
from nodes.launch.demo import (
    BRIDGE_ID,
    bridge_done,
    finish,
    fmt,
    prepare,
    print_compare_and_files,
    run_baseline,
    start_bridge,
)
from nodes.launch.fleet import OBSERVER_ID, Fleet
from nodes.launch.procs import Proc, embedded_router
from nodes.net import lifecycle, topics, zconfig
from nodes.net.freshness import BridgeRuns
from nodes.net.output import console
from nodes.net.runtime import Item, NodeRuntime
from nodes.net.zone_config import ZoneConfig, station_ids
from nodes.net.zone_config import load as load_zone
from nodes.roles.observer import Observer, RoundView
from nodes.sumo.highway_config import HighwayConfig

IDLE_WAIT_S = 0.05
"""How long the loop blocks on the first zone's inbox when no zone had anything."""


@dataclass
class ZoneLink:
    """One zone as the launcher sees it: its config, router, station ids and observer."""

    config: ZoneConfig
    endpoint: str
    rt: NodeRuntime | None = None
    observer: Observer | None = None

    @property
    def id(self) -> str:
        return self.config.zone

    @property
    def base_id(self) -> str:
        return station_ids(self.id)[0]

    @property
    def route(self) -> str:
        return f"{self.id}={self.base_id}@{self.endpoint}"


@dataclass
class CorridorLauncher:
    """One vehicle process per participating car for the whole corridor, from the positions
    of every zone of one epoch at a time (a car moving from A to B leaves A's list and enters
    B's in the same epoch: decided per zone, it would be stopped and started again)."""

    fleet: Fleet
    models: dict[str, str]
    zones: list[ZoneLink]
    running: set[str] = field(default_factory=set)
    car_type: dict[str, str] = field(default_factory=dict)
    car_zone: dict[str, str] = field(default_factory=dict)
    handovers_seen: int = 0
    """Zone changes of running cars in the bridge's positions: what the vehicles should do."""
    epoch: int = 0
    runs: BridgeRuns = field(default_factory=BridgeRuns)
    """The bridge run whose positions we follow (one bridge signs every zone's)."""
    sim_t: float = 0.0
    _pending: dict[int, dict[str, dict[str, str]]] = field(default_factory=dict)

    def on_positions(self, link: ZoneLink, item: Item) -> None:
        assert link.rt is not None
        fresh = link.rt.decode_fresh_bridge_report(item, "positions", self.runs)
        if fresh is None:
            return
        body, new_run = fresh
        if new_run:
            self.epoch = 0  # a new run's epochs start again
            self._pending.clear()
        epoch = body["epoch"]
        if epoch <= self.epoch:
            return
        self.sim_t = max(self.sim_t, float(body.get("t", self.sim_t)))
        got = self._pending.setdefault(epoch, {})
        got[link.id] = {v: t for v, t in body["participants"].items() if t in self.models}
        if len(got) == len(self.zones):
            placed = self._pending.pop(epoch)
            for older in [e for e in self._pending if e < epoch]:
                del self._pending[older]  # an epoch a zone's frame never completed: superseded
            self._apply(epoch, placed)

    def _apply(self, epoch: int, placed: dict[str, dict[str, str]]) -> None:
        self.epoch = epoch
        where = {v: z.id for z in self.zones for v in placed.get(z.id, {})}
        types = {v: t for per_zone in placed.values() for v, t in per_zone.items()}
        for vid in sorted(set(where) - self.running):
            link = next(z for z in self.zones if z.id == where[vid])
            self.car_type[vid] = types[vid]
            self.fleet.add_vehicle(vid, self.models[types[vid]], wait=False, zone=link.id, base_id=link.base_id,
                                   connect=[link.endpoint], routes=tuple(z.route for z in self.zones))  # fmt: skip
            self.running.add(vid)
        for vid in sorted(self.running - set(where)):
            self.fleet.retire_vehicle(vid)
            self.running.discard(vid)
            self.car_zone.pop(vid, None)
        for vid, zone in where.items():
            if self.car_zone.get(vid, zone) != zone:
                self.handovers_seen += 1
            self.car_zone[vid] = zone


def run(args: argparse.Namespace, cfg: HighwayConfig, log: logging.Logger) -> int:
    """The corridor demo (``args`` as parsed by nodes.launch.demo, ``cfg`` with ``[[zones]]``)."""
    zones = [load_zone(args.config, span.id) for span in cfg.zones]
    if zones[0].graph.topology != "bridge":
        raise ConfigError(f"{args.config}: graph.topology must be 'bridge' for the demo")
    seed, out, logs, t0, models, cost_models, steps, common = prepare(args, cfg)
    lifecycle.install_signal_handlers()
    try:
        with contextlib.ExitStack() as stack:  # unwinds last-started first: bridge, fleet, routers
            run_baseline(args, common, logs)
            links: list[ZoneLink] = []
            with console.status(f"starting {len(zones)} meshed routers"):
                for zone in zones:
                    mesh = [links[-1].endpoint] if links else []
                    endpoint, _ = stack.enter_context(embedded_router(logs, name=f"router-{zone.zone}", connect=mesh))
                    links.append(ZoneLink(zone, endpoint))
            fleet = Fleet(zones[0], args.config, [links[0].endpoint], out, zones[0].period_s, args.log_level,
                          advice_to=(BRIDGE_ID, OBSERVER_ID), start_method=args.start, services=set())  # fmt: skip
            stack.callback(fleet.stop)
            schedule = ("--schedule", "period") if args.realtime else ("--schedule", "step")
            with console.status("starting each zone's base station and dummy"):
                for link in links:
                    fleet.start_services(min_members=1, extra_base_args=schedule, zone=link.config,
                                         ids=station_ids(link.id), connect=[link.endpoint])  # fmt: skip
            bridge_key = fleet.provisioner.issue(BRIDGE_ID, "bridge")
            session = stack.enter_context(
                lifecycle.open_session(zconfig.build_config(zconfig.client_options([links[0].endpoint])))
            )
            observer_keys = fleet.observer_keys()
            for link in links:  # one runtime per zone on the one session: each zone's keys and reports
                link.rt = NodeRuntime(session, link.id, observer_keys, log)
                link.observer = Observer(link.rt, link.base_id)
                link.rt.subscribe(topics.positions(link.id), "positions")
                link.rt.ensure_keys(station_ids(link.id))
            launcher = CorridorLauncher(fleet, models, links)
            bridge = start_bridge(stack, args, common, bridge_key, links[0].endpoint, logs)
            for link in links:
                assert link.rt is not None
                link.rt.ensure_keys([BRIDGE_ID])
            _drive(launcher, bridge, steps)
            bridge_done(bridge, logs)
            views: dict[str, dict[int, RoundView]] = {
                link.id: dict(link.observer.rounds) for link in links if link.observer is not None
            }
            car_type = dict(launcher.car_type)
    except lifecycle.Terminated:
        console.print("interrupted: stopping every process")
        return 130

    def build(baseline: dict[str, Any], advised: dict[str, Any]) -> dict[str, Any]:
        return build_corridor_report(
            scenario=str(args.config), cfg=cfg, zones=zones, seed=seed, duration=args.duration, baseline=baseline,
            advised=advised, views=views, car_type=car_type, cost_models=cost_models, fleet=fleet,
            wall_s=time.monotonic() - t0, handovers=handover_events(fleet), handovers_seen=launcher.handovers_seen,
        )  # fmt: skip

    return finish(args, common, fleet, build, draw_corridor_plots, _print_summary)


def _drive(launcher: CorridorLauncher, bridge: Proc, steps: int) -> None:
    """Start/stop vehicles, account every zone's rounds, show progress, until the bridge ends."""
    links = launcher.zones
    with Progress(TextColumn("{task.description}"), BarColumn(), TextColumn("{task.fields[info]}"),
                  TimeElapsedColumn(), console=console) as progress:  # fmt: skip
        task = progress.add_task("corridor", total=steps, info="")
        while bridge.returncode is None:
            launcher.fleet.watch()  # a vehicle process that dies is an event, not the demo's end
            got, epoch = False, launcher.epoch
            for link in links:
                while (item := _next(link, 0.0)) is not None:
                    got = True
                    _handle(launcher, link, item)
            if not got and (item := _next(links[0], IDLE_WAIT_S)) is not None:
                _handle(launcher, links[0], item)
            if launcher.epoch == epoch:
                continue  # the progress line moves with the bridge's steps
            ok = [sum(1 for v in link.observer.rounds.values() if v.report and v.report["status"] == "ok")
                  for link in links if link.observer is not None]  # fmt: skip
            info = (f"t={launcher.sim_t:.0f}s vehicles={len(launcher.running)} rounds ok "
                    f"{'/'.join(map(str, ok))} handovers={launcher.handovers_seen}")  # fmt: skip
            progress.update(task, completed=launcher.epoch, info=info)


def _next(link: ZoneLink, timeout: float) -> Item | None:
    assert link.rt is not None
    return link.rt.next_item(timeout)


def _handle(launcher: CorridorLauncher, link: ZoneLink, item: Item) -> None:
    if item.tag == "positions":
        launcher.on_positions(link, item)
    elif link.observer is not None:
        link.observer.handle(item)


def _print_summary(report: dict[str, Any], out: Path, plots: list[Path]) -> None:
    co2, tt, lat = report["co2"], report["travel_time"], report["latency_ms"]
    console.print(
        f"[bold]CO2[/bold] {fmt(co2['baseline_g_per_km'], '.1f')} -> {fmt(co2['advised_g_per_km'], '.1f')} g/km "
        f"({fmt(co2['saving_pct'], '.1f')}% saved) over the corridor; mean travel time of completed trips "
        f"{fmt(tt['baseline_s'], '.0f')} -> {fmt(tt['advised_s'], '.0f')} s"
    )
    console.print(
        f"rounds {report['rounds']['completed']} ok / {report['rounds']['aborted']} aborted in "
        f"{len(report['zones'])} zones, latency p50 {lat['p50']:.1f} ms p99 {lat['p99']:.1f} ms; vehicles checked "
        f"in {report['vehicles']['checked_in']}; handovers {report['handovers']} "
        f"({report['handovers_lost_round']} left a round unfinished; {report['handovers_seen']} in the positions)"
    )
    for z in report["zones"]:
        zl, zc = z["latency_ms"], z["co2"]
        console.print(
            f"  zone {z['id']:<8} {z['start_m']:>6.0f}-{z['end_m']:<6.0f} m: rounds {z['rounds']['completed']} ok / "
            f"{z['rounds']['aborted']} aborted, members max {z['members_max']}, latency p50 {zl['p50']:.1f} ms "
            f"p99 {zl['p99']:.1f} ms, CO2 {fmt(zc['baseline_g_per_km'], '.1f')} -> "
            f"{fmt(zc['advised_g_per_km'], '.1f')} g/km ({fmt(zc['saving_pct'], '.1f')}% saved)"
        )
    print_compare_and_files(report, out, plots)
