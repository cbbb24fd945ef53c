"""`mpccsas demo`: the closed-loop highway demo, the project's main job.

Starts an embedded router, the base station (lockstep schedule), the dummy vehicle, the SUMO
bridge and the launcher (this process), which starts one vehicle process per participating car
when it checks in and stops it when it checks out. The same traffic (same seed) runs once
without advice (the baseline) and once with it; SUMO measures the CO2 of both. Writes
DIR/report.json and PNG plots, and prints a short summary.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any, NamedTuple

from rich.progress import BarColumn, Progress, TextColumn, TimeElapsedColumn

from mpccsas.emissions import CostModel
from mpccsas.errors import ConfigError, MpccsasError
from nodes.launch import demo_compare
from nodes.launch.demo_report import build_report, draw_plots
from nodes.launch.fleet import BASE_ID, DUMMY_ID, OBSERVER_ID, Fleet
from nodes.launch.procs import Proc, embedded_router, spawn
from nodes.launch.starter import METHODS
from nodes.net import lifecycle, topics, zconfig
from nodes.net.freshness import BridgeRuns
from nodes.net.output import console, write_json
from nodes.net.runtime import Item, NodeRuntime
from nodes.net.zone_config import load as load_zone
from nodes.roles.models import resolve_model
from nodes.roles.observer import Observer
from nodes.sumo.highway_config import HighwayConfig, load_highway_config, require_zone_count

DEFAULT_DURATION_S = 300.0
BRIDGE_ID = "bridge"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--out", type=Path, default=Path("out/demo"), help="output folder (default out/demo)")
    parser.add_argument("--duration", type=float, default=DEFAULT_DURATION_S,
                        help=f"simulated seconds (default {DEFAULT_DURATION_S:.0f})")  # fmt: skip
    parser.add_argument("--seed", type=int, default=None, help="SUMO and participation seed (default: config)")
    parser.add_argument("--config", type=Path, default=None,
                        help="highway TOML (default configs/highway.toml; --zones 3: corridor.toml)")  # fmt: skip
    parser.add_argument("--zones", type=int, default=1, metavar="K",
                        help="base stations along the road, each with its own router (default 1; the config must "
                        "have as many: configs/corridor.toml has 3)")  # fmt: skip
    parser.add_argument("--realtime", action="store_true", help="step SUMO on the wall clock, not in lockstep")
    parser.add_argument(
        "--compare",
        action=argparse.BooleanOptionalAction,
        default=True,
        help="also run, on the same seed and demand, a static zone limit at the mean advised speed, one at "
        "--static-limit, and smooth driving alone (report.json compare, compare.png; default on)",
    )
    parser.add_argument("--static-limit", type=float, default=demo_compare.DEFAULT_STATIC_LIMIT_KMH, metavar="KMH",
                        help="the fixed static limit the advice is compared with (default 100 km/h)")  # fmt: skip
    parser.add_argument("--log-level", default="WARNING", help="log level of the launcher and the nodes")
    parser.add_argument("--start", choices=METHODS, default="zygote",
                        help="vehicle processes forked from a pre-imported parent (default), or spawned")  # fmt: skip


def type_models(cfg: HighwayConfig) -> dict[str, str]:
    """Cost-model name per vehicle type: the class's SUMO curve, capped at the type's top speed
    (a truck advised 130 km/h drives 90 and emits what it emits at 90)."""
    out = {}
    for t in cfg.scenario.vehicle_types:
        cap = f"@{t.max_speed_kmh:g}" if t.max_speed_kmh is not None else ""
        out[t.id] = f"sumo:{t.emission_class}{cap}"
    return out


class Prepared(NamedTuple):
    """What a demo run (one zone or a corridor) starts from."""

    seed: int
    out: Path
    logs: Path
    t0: float
    models: dict[str, str]
    cost_models: dict[str, CostModel]
    steps: int
    common: list[str]
    """The arguments every bridge run of the demo shares (config, duration, seed, cache)."""


def prepare(args: argparse.Namespace, cfg: HighwayConfig) -> Prepared:
    """The output folder (ConfigError if it cannot be written), the vehicle classes' cost models
    and the bridge's common arguments."""
    seed = cfg.scenario.seed if args.seed is None else args.seed
    out: Path = args.out
    logs = out / "logs"
    try:
        logs.mkdir(parents=True, exist_ok=True)
    except OSError as exc:  # e.g. a bind-mounted folder the container's user may not write
        raise ConfigError(f"--out: cannot write to {out}: {exc.strerror}") from exc
    t0 = time.monotonic()
    models = type_models(cfg)
    with console.status("computing the emission curves of the vehicle classes (SUMO emissionsMap)"):
        cost_models: dict[str, CostModel] = {t: resolve_model(m) for t, m in models.items()}
    steps = round(args.duration / cfg.scenario.step_length_s)
    common = ["--config", str(args.config), "--duration", str(args.duration), "--seed", str(seed),
              "--cache", str(out / "scenario-cache")]  # fmt: skip
    return Prepared(seed, out, logs, t0, models, cost_models, steps, common)


def _run_child(argv: list[str], name: str, logs: Path, timeout: float) -> None:
    proc = spawn([sys.executable, "-m", "nodes.cli", *argv], name, stderr_path=logs / f"{name}.log")
    try:
        code = proc.wait(timeout)
    finally:
        proc.stop()
    if code != 0:
        raise MpccsasError(
            f"{name} failed with exit code {code}; see {logs / (name + '.log')}:\n{proc.stderr_tail(15)}"
        )


class Launcher:
    """Keeps one vehicle process per participating car, from the bridge's positions."""

    def __init__(self, fleet: Fleet, models: dict[str, str], rt: NodeRuntime) -> None:
        self.fleet = fleet
        self.models = models
        self.rt = rt
        self.running: set[str] = set()
        self.epoch = 0
        self.runs = BridgeRuns()
        """The bridge run whose positions start and stop vehicles (a replayed run's do not)."""
        self.sim_t = 0.0
        self.car_type: dict[str, str] = {}
        # Its own subscription: the observer only subscribes to reports and advice.
        rt.subscribe(topics.positions(rt.zone), "positions")

    def on_positions(self, item: Item) -> None:
        fresh = self.rt.decode_fresh_bridge_report(item, "positions", self.runs)
        if fresh is None:
            return
        body, new_run = fresh
        if new_run:
            self.epoch = 0  # a new run's epochs start again
        if body["epoch"] <= self.epoch:
            return
        participants: dict[str, str] = {v: t for v, t in body["participants"].items() if t in self.models}
        self.epoch, self.sim_t = body["epoch"], float(body.get("t", self.sim_t))
        for vid in sorted(set(participants) - self.running):
            self.car_type[vid] = participants[vid]
            self.fleet.add_vehicle(vid, self.models[participants[vid]], wait=False)
            self.running.add(vid)
        for vid in sorted(self.running - set(participants)):
            self.fleet.retire_vehicle(vid)
            self.running.discard(vid)


def run(args: argparse.Namespace) -> int:
    log = lifecycle.setup_logging(args.log_level, node="demo")
    if args.config is None:
        args.config = Path("configs/highway.toml" if args.zones == 1 else "configs/corridor.toml")
    cfg = load_highway_config(args.config)
    require_zone_count(cfg, args.zones, args.config)
    if not args.duration > 0:
        raise ConfigError(f"--duration: must be > 0, got {args.duration}")
    if not 0 < args.static_limit <= 250:
        raise ConfigError(f"--static-limit: must be a speed in (0, 250] km/h, got {args.static_limit}")
    if cfg.zones:
        from nodes.launch import corridor  # here, not at the top: it imports this module

        return corridor.run(args, cfg, log)
    zone = load_zone(args.config)
    if zone.graph.topology != "bridge":
        raise ConfigError(f"{args.config}: graph.topology must be 'bridge' for the demo")
    seed, out, logs, t0, models, cost_models, steps, common = prepare(args, cfg)
    # Before the first child: children run in their own process groups, so a stop signal that
    # killed this process outright would leave them running (the baseline bridge included).
    lifecycle.install_signal_handlers()
    try:
        with contextlib.ExitStack() as stack:  # unwinds last-started first: bridge, fleet, router
            run_baseline(args, common, logs)
            endpoint, _router = stack.enter_context(embedded_router(logs))
            fleet = Fleet(zone, args.config, [endpoint], out, zone.period_s, args.log_level,
                          advice_to=(BRIDGE_ID, OBSERVER_ID), start_method=args.start)  # fmt: skip
            stack.callback(fleet.stop)
            schedule = ("--schedule", "period") if args.realtime else ("--schedule", "step")
            fleet.start_services(min_members=1, extra_base_args=schedule)
            bridge_key = fleet.provisioner.issue(BRIDGE_ID, "bridge")
            session = stack.enter_context(
                lifecycle.open_session(zconfig.build_config(zconfig.client_options([endpoint])))
            )
            rt = NodeRuntime(session, zone.zone, fleet.observer_keys(), log)
            observer = Observer(rt, BASE_ID)
            launcher = Launcher(fleet, models, rt)
            rt.ensure_keys([BASE_ID, DUMMY_ID])
            bridge = start_bridge(stack, args, common, bridge_key, endpoint, logs)
            rt.ensure_keys([BRIDGE_ID])
            _drive(rt, observer, launcher, bridge, steps)
            bridge_done(bridge, logs)
            views = dict(observer.rounds)
            car_type = dict(launcher.car_type)
    except lifecycle.Terminated:
        console.print("interrupted: stopping every process")
        return 130

    def build(baseline: dict[str, Any], advised: dict[str, Any]) -> dict[str, Any]:
        return build_report(
            scenario=str(args.config), cfg=cfg, zone=zone, seed=seed, duration=args.duration, baseline=baseline,
            advised=advised, views=views, car_type=car_type, cost_models=cost_models, fleet=fleet,
            wall_s=time.monotonic() - t0,
        )  # fmt: skip

    return finish(args, common, fleet, build, draw_plots, _print_summary)


def run_baseline(args: argparse.Namespace, common: list[str], logs: Path) -> None:
    """The traffic with no advice (``OUT/baseline.json``), before any node starts."""
    with console.status(f"baseline: {args.duration:.0f} s of traffic with no advice"):
        _run_child(["bridge", *common, "--no-advice", "--out", str(args.out / "baseline.json")],
                   "bridge-baseline", logs, 600)  # fmt: skip


def start_bridge(stack: contextlib.ExitStack, args: argparse.Namespace, common: list[str], key: Path,
                 endpoint: str, logs: Path) -> Proc:  # fmt: skip
    """The closed loop's SUMO bridge (``OUT/advised.json``), READY, stopped when ``stack`` unwinds."""
    argv = ["bridge", *common, "--key", str(key), "--connect", endpoint, "--out", str(args.out / "advised.json"),
            "--log-level", args.log_level, *(["--realtime"] if args.realtime else [])]  # fmt: skip
    bridge = spawn([sys.executable, "-m", "nodes.cli", *argv], BRIDGE_ID, stderr_path=logs / "bridge.log")
    stack.callback(bridge.stop)
    bridge.wait_ready(60)
    return bridge


def bridge_done(bridge: Proc, logs: Path) -> None:
    """Wait for the bridge to end its run; MpccsasError with its log's tail if it failed."""
    code = bridge.wait(30)
    if code != 0:
        raise MpccsasError(f"bridge failed ({code}); see {logs / 'bridge.log'}:\n{bridge.stderr_tail(15)}")


Build = Callable[[dict[str, Any], dict[str, Any]], dict[str, Any]]
Draw = Callable[[dict[str, Any], dict[str, Any], dict[str, Any], Path], list[Path]]
Summary = Callable[[dict[str, Any], Path, list[Path]], None]


def finish(args: argparse.Namespace, common: list[str], fleet: Fleet, build: Build, draw: Draw,
           summary: Summary) -> int:  # fmt: skip
    """After the closed loop (one zone or a corridor): the comparison runs, report.json with the
    fleet's events, radio counters and start path, the plots and the summary; the exit code."""
    out: Path = args.out
    baseline = json.loads((out / "baseline.json").read_text())
    advised = json.loads((out / "advised.json").read_text())
    compare: list[dict[str, Any]] = []
    if args.compare:
        try:
            compare = _compare(common, baseline, advised, args.static_limit, out, out / "logs")
        except lifecycle.Terminated:
            console.print("interrupted: stopping every process")
            return 130
    report = build(baseline, advised)
    report["events"] = fleet.events
    report["v2v"] = fleet.traffic()
    report["compare"] = compare
    report["start"] = {"method": fleet.start_method, "forked": fleet.starter.forked, "spawned": fleet.starter.spawned}
    write_json(out / "report.json", report)
    plots = draw(report, baseline, advised, out)
    if compare:
        plots.append(demo_compare.plot(compare, out / "compare.png"))
    summary(report, out, plots)
    return 0


def _compare(common: list[str], baseline: dict[str, Any], advised: dict[str, Any], static_kmh: float,
             out: Path, logs: Path) -> list[dict[str, Any]]:  # fmt: skip
    """The comparison runs (bridge processes, no protocol), one after another; their rows."""
    runs = [("no advice", baseline), ("advised", advised)]
    plan = demo_compare.variants(demo_compare.mean_advised_kmh(advised), static_kmh)
    with console.status("comparison runs") as status:
        for name, stem, extra in plan:
            status.update(f"comparison run: {name}")
            path = out / f"compare-{stem}.json"
            _run_child(["bridge", *common, "--no-advice", *extra, "--out", str(path)], f"bridge-{stem}", logs, 600)
            runs.append((name, json.loads(path.read_text())))
    return [demo_compare.entry(name, run, baseline) for name, run in runs]


def _drive(rt: NodeRuntime, observer: Observer, launcher: Launcher, bridge: Proc, steps: int) -> None:
    """The launcher's loop: start/stop vehicles, account rounds, show progress, until the bridge ends."""
    with Progress(TextColumn("{task.description}"), BarColumn(), TextColumn("{task.fields[info]}"),
                  TimeElapsedColumn(), console=console) as progress:  # fmt: skip
        task = progress.add_task("closed loop", total=steps, info="")
        while bridge.returncode is None:
            launcher.fleet.watch()  # a vehicle process that dies is an event, not the demo's end
            item = rt.next_item(0.1)
            if item is None:
                continue
            if item.tag == "positions":
                launcher.on_positions(item)
                ok = sum(1 for v in observer.rounds.values() if v.report and v.report["status"] == "ok")
                info = f"t={launcher.sim_t:.0f}s vehicles={len(launcher.running)} rounds ok={ok}"
                progress.update(task, completed=launcher.epoch, info=info)
            else:
                observer.handle(item)


def fmt(value: float | None, spec: str) -> str:
    return "n/a" if value is None else format(value, spec)


def _print_summary(report: dict[str, Any], out: Path, plots: list[Path]) -> None:
    co2, tt, lat, acc = report["co2"], report["travel_time"], report["latency_ms"], report["accuracy"]
    console.print(
        f"[bold]CO2[/bold] {fmt(co2['baseline_g_per_km'], '.1f')} -> {fmt(co2['advised_g_per_km'], '.1f')} g/km "
        f"({fmt(co2['saving_pct'], '.1f')}% saved); mean travel time of completed trips "
        f"{fmt(tt['baseline_s'], '.0f')} -> {fmt(tt['advised_s'], '.0f')} s"
    )
    console.print(
        f"rounds {report['rounds']['completed']} ok / {report['rounds']['aborted']} aborted, "
        f"latency p50 {lat['p50']:.1f} ms p99 {lat['p99']:.1f} ms, cost accuracy mean "
        f"{100 * acc['mean_cost_accuracy']:.3f}% min {100 * acc['min_cost_accuracy']:.3f}%; "
        f"vehicles checked in {report['vehicles']['checked_in']}, max members {report['vehicles']['max_members']}"
    )
    v2v = report.get("v2v", {})
    lost = sum(n for k, n in v2v.items() if k.startswith("v2v_lost_"))
    console.print(f"radio: {lost} V2V frames lost (configs' v2v.per), {v2v.get('nacks_sent', 0)} nacks, "
                  f"{v2v.get('resent', 0)} resent")  # fmt: skip
    print_compare_and_files(report, out, plots)


def print_compare_and_files(report: dict[str, Any], out: Path, plots: list[Path]) -> None:
    """The summary's last lines, one zone or a corridor: the comparison runs and what was written."""
    for row in report.get("compare", []):
        saving, cost = row["co2_saving_pct"], row["travel_time_cost_pct"]
        console.print(
            f"  {row['name']:<46} CO2 {fmt(row['co2_g_per_km'], '.1f')} g/km ({fmt(saving, '+.1f')}% saved), "
            f"travel time {fmt(row['travel_time_s'], '.0f')} s ({fmt(cost, '+.1f')}%), "
            f"{fmt(row['throughput_veh_per_h'], '.0f')} trips/h"
        )
    console.print(f"wrote {out / 'report.json'} and {len(plots)} plots in {report['wall_s']:.0f} s")
