"""`mpccsas fleet --method dpcsas`: the DP-CSAS baseline as real processes over the router.

The same zone TOML as an MPC-CSAS fleet (``[[fleet]]``, ``[round]`` lo/hi, ``[graph]``): one
``dpcsas-vehicle`` process per vehicle and one ``dpcsas-base``, each its own zenoh client, and
every iteration a real network exchange (mpccsas/dpcsas_machines.py: per iteration each vehicle
puts its speed for the vehicles that hear it and its derivative for the base, the base puts
the sum). What the launcher decides, and nobody else can:

- the graph: the zone's ``[graph]`` over the sorted vehicle ids, as an MPC round builds it;
  vehicle i hears its in-neighbours (on the ring 1 -> 2 -> ... -> n -> 1, its predecessor);
- each vehicle's s_i(0): evenly spread over 30..120 km/h in that order (as ``mpccsas paper``
  and ``mpccsas bench`` start the in-process baseline);
- the step size: ``--mu-fraction`` times the bound 2 / sum_i max f_i'' (mpccsas.dpcsas.mu_bound)
  of the configured models; the base broadcasts it in the run's start;
- the judge: the true optimum (mpccsas.optimum.continuous_optimum of the configured models),
  handed to every vehicle with ``--band-kmh``; the base stops the run at the first iteration
  at which every vehicle's speed is within the band (or at ``--max-iter``/``--max-wall``).

Each run's record: ``iterations`` (updates to the stop), ``wall_s`` (the base's clock, from
its start broadcast to the stop decision), ``messages`` (puts: start, speeds, derivatives,
sums, stop) and ``messages_by_kind``, ``deliveries`` (what the router handed on), iteration
time ``iteration_ms_p50``/``p99``, ``final_speed_kmh`` (the mean of the vehicles' finals: the
consensus speed), ``max_error_kmh`` and ``final_speeds``, ``converged``, ``stop_reason``, and
``in_process_iterations``: the same run in one process (mpccsas.dpcsas.run_dpcsas with the
same band), which a correct network run matches.
"""

from __future__ import annotations

import argparse
import contextlib
import logging
import math
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from mpccsas import dpcsas_wire as wire
from mpccsas.dpcsas import mu_bound, run_dpcsas
from mpccsas.emissions import CostModel
from mpccsas.errors import ConfigError, CostModelError
from mpccsas.graph import Digraph
from mpccsas.optimum import continuous_optimum
from nodes.launch.fleet import BASE_ID, OBSERVER_ID, READY_TIMEOUT_S, Fleet
from nodes.launch.procs import ProcError
from nodes.net import dpcsas_topics, lifecycle, zconfig
from nodes.net.output import console, write_json
from nodes.net.runtime import Item, NodeRuntime
from nodes.net.zone_config import ZoneConfig
from nodes.net.zone_config import load as load_zone
from nodes.roles import dpcsas_frames
from nodes.roles.models import resolve_model
from nodes.roles.topology import CONFIGURED, build_graph

S0_RANGE_KMH = (30.0, 120.0)
BAND_KMH = 0.5
MAX_ITER = 100_000
MAX_WALL_S = 600.0
STALL_S = 10.0
RUN_GRACE_S = 30.0
"""How long after a run's wall cap (plus a stall) the launcher still waits for its stop."""


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """The options of ``--method dpcsas`` (added to ``mpccsas fleet``'s)."""
    parser.add_argument("--mu-fraction", type=float, default=0.9,
                        help="dpcsas: step size as a fraction of the convergence bound (default 0.9)")  # fmt: skip
    parser.add_argument("--band-kmh", type=float, default=BAND_KMH,
                        help=f"dpcsas: stop once every vehicle is this close to the optimum, km/h "
                        f"(default {BAND_KMH})")  # fmt: skip
    parser.add_argument("--max-iter", type=int, default=MAX_ITER, help=f"dpcsas: iteration cap (default {MAX_ITER})")
    parser.add_argument("--max-wall", type=float, default=MAX_WALL_S,
                        help=f"dpcsas: wall-time cap of the run, s (default {MAX_WALL_S:g})")  # fmt: skip


@dataclass(frozen=True)
class Plan:
    """What the launcher decides for a zone's DP-CSAS runs (see the module doc)."""

    members: tuple[str, ...]
    model_names: dict[str, str]
    models: dict[str, CostModel]
    graph: Digraph
    s0: dict[str, float]
    lo: float
    hi: float
    optimum_kmh: float
    mu_bound: float

    def hears_matrix(self) -> np.ndarray:
        """``[i, j]`` True when member i hears member j (members order), for run_dpcsas."""
        index = {v: i for i, v in enumerate(self.members)}
        hears = np.zeros((len(self.members),) * 2, dtype=bool)
        for v in self.members:
            for j in self.graph.in_neighbours(v):
                hears[index[v], index[j]] = True
        return hears


def make_plan(zone: ZoneConfig) -> Plan:
    """Raises ConfigError: no vehicles, a topology DP-CSAS cannot be given here (``bridge``:
    the SUMO bridge's radio graph), or a cost model without a derivative."""
    if not zone.fleet:
        raise ConfigError("[[fleet]]: the zone has no vehicles")
    if zone.graph.topology not in CONFIGURED:
        raise ConfigError(f"graph.topology: dpcsas runs on {', '.join(CONFIGURED)}, not {zone.graph.topology!r}")
    names = dict(sorted(zone.vehicle_ids()))
    members = tuple(names)
    models = {v: resolve_model(m) for v, m in names.items()}
    lo, hi = zone.round.grid.lo_kmh, zone.round.grid.hi_kmh
    try:
        bound = mu_bound(list(models.values()), lo, hi)
    except CostModelError as exc:
        raise ConfigError(f"[[fleet]]: {exc}") from exc
    s0 = dict(zip(members, (float(x) for x in np.linspace(*S0_RANGE_KMH, len(members))), strict=True))
    opt = continuous_optimum(list(models.values()), lo, hi).speed_kmh
    graph = build_graph(list(members), zone.graph, 0, None)
    return Plan(members, names, models, graph, s0, lo, hi, opt, bound)


def in_process_iterations(plan: Plan, mu: float, band_kmh: float, max_iter: int) -> int | None:
    """Updates the same run takes in one process (None: not within ``max_iter``)."""
    res = run_dpcsas([plan.models[v] for v in plan.members], plan.hears_matrix(),
                     s0=np.array([plan.s0[v] for v in plan.members]), lo=plan.lo, hi=plan.hi, mu=mu,
                     max_iter=max_iter, band=(plan.optimum_kmh, band_kmh))  # fmt: skip
    return res.iterations if res.converged else None


def run_record(plan: Plan, fraction: float, mu: float, stop: wire.DpStop, finals: dict[str, wire.DpFinal],
               band_kmh: float) -> dict[str, Any]:  # fmt: skip
    """One run's record (the keys in the module doc) from its stop and every vehicle's final."""
    n = len(plan.members)
    speeds = {v: finals[v].speed for v in plan.members}
    by_kind = {"start": 1, "speed": sum(f.speeds_sent for f in finals.values()),
               "deriv": sum(f.derivs_sent for f in finals.values()), "grad": stop.grads, "stop": 1}  # fmt: skip
    deliveries = (
        sum(finals[v].speeds_sent * plan.graph.out_degree(v) for v in plan.members)
        + by_kind["deriv"]
        + (stop.grads + 2) * n
    )
    errors = [abs(s - plan.optimum_kmh) for s in speeds.values()]
    return {
        "n": n, "mu_fraction": fraction, "mu": mu, "iterations": stop.k, "wall_s": stop.wall_s,
        "converged": stop.converged and max(errors) <= band_kmh, "stop_reason": stop.reason,
        "messages": sum(by_kind.values()), "messages_by_kind": by_kind, "deliveries": deliveries,
        "messages_per_iteration": sum(by_kind.values()) / max(stop.k, 1),
        "iteration_ms_p50": stop.p50_ms, "iteration_ms_p99": stop.p99_ms,
        "final_speed_kmh": float(np.mean(list(speeds.values()))), "max_error_kmh": max(errors),
        "optimum_kmh": plan.optimum_kmh, "final_speeds": speeds, "derivs_at_base": stop.derivs,
    }  # fmt: skip


def run_fleet(
    plan: Plan,
    zone: ZoneConfig,
    config_path: Path,
    connect: list[str],
    out: Path,
    fractions: list[float],
    *,
    band_kmh: float = BAND_KMH,
    max_iter: int = MAX_ITER,
    max_wall_s: float = MAX_WALL_S,
    stall_s: float = STALL_S,
    log_level: str = "WARNING",
    start_method: str = "zygote",
    progress: bool = True,
) -> dict[str, Any]:
    """Start the base and one process per vehicle, run one DP-CSAS run per fraction of the mu
    bound (in order, the same processes), stop every process, return the fleet.json body.

    Every process is stopped however this ends. A run that did not end in time, or a node that
    did not start, is ``error`` (the runs that did end are kept). Raises
    :class:`lifecycle.Terminated` on SIGTERM/SIGINT after stopping the fleet.
    """
    log = logging.getLogger("mpccsas.nodes.fleet")
    t0 = time.monotonic()
    mus = [f * plan.mu_bound for f in fractions]
    fleet = Fleet(zone, config_path, connect, out, 1.0, log_level, start_method=start_method)
    failure = ""
    stops: dict[int, wire.DpStop] = {}
    finals: dict[int, dict[str, wire.DpFinal]] = {}
    start_s: float | None = None
    alive: dict[str, bool] = {}
    rejected_launcher: dict[str, int] = {}
    try:
        with lifecycle.open_session(zconfig.build_config(zconfig.client_options(connect))) as session:
            rt = NodeRuntime(session, zone.zone, fleet.observer_keys(), log)
            rt.subscribe(dpcsas_topics.report(zone.zone), "dp_report", kind=dpcsas_frames.LIMIT_KIND)
            rt.subscribe(dpcsas_topics.final(zone.zone), "dp_final", kind=dpcsas_frames.LIMIT_KIND)
            try:
                procs = [_start_vehicle(fleet, plan, v, band_kmh) for v in plan.members]
                base_key = fleet.provisioner.issue(BASE_ID, "base")
                base_argv = ["--zone", zone.zone,
                             *(a for v in plan.members for a in ("--member", v)),
                             *(a for mu in mus for a in ("--mu", repr(mu))), "--max-iter", str(max_iter),
                             "--max-wall", repr(max_wall_s), "--stall", repr(stall_s)]  # fmt: skip
                procs.append(fleet.start_node(BASE_ID, "dpcsas-base", base_key, base_argv))
                fleet.started_counts["base"] += 1
                with _status(f"starting {len(procs)} processes", progress) as status:
                    for i, proc in enumerate(procs, 1):
                        proc.wait_ready(READY_TIMEOUT_S)
                        status.update(f"processes ready: {i}/{len(procs)}")
                start_s = time.monotonic() - t0
                if progress:
                    console.print(f"{len(procs)} processes READY in {start_s:.1f} s; {len(mus)} DP-CSAS run(s)")
                deadline = time.monotonic() + len(mus) * (max_wall_s + stall_s + RUN_GRACE_S)
                with _status("DP-CSAS iterations", progress) as status:
                    while _done(stops, finals, len(plan.members)) < len(mus):
                        if time.monotonic() > deadline:
                            failure = f"{_done(stops, finals, len(plan.members))} of {len(mus)} runs ended in time"
                            break
                        fleet.watch()
                        if fleet.procs[BASE_ID].returncode is not None:
                            failure = "the base station exited"
                            break
                        item = rt.next_item(0.25)
                        if item is not None:
                            _take(rt, item, stops, finals)
                            status.update(f"runs over: {len(stops)}/{len(mus)}")
            except ProcError as exc:
                failure = str(exc).splitlines()[0]
                fleet.watch()
            alive = fleet.alive()
            rejected_launcher = dict(rt.rejected)
            fleet.stop()
    finally:
        fleet.stop()
    runs = []
    for (rid, stop), fraction, mu in zip(sorted(stops.items()), fractions, mus, strict=False):
        got = finals.get(rid, {})
        if len(got) < len(plan.members):
            failure = failure or f"run {rid}: finals from {len(got)} of {len(plan.members)} vehicles"
            continue
        record = run_record(plan, fraction, mu, stop, got, band_kmh)
        record["in_process_iterations"] = in_process_iterations(plan, mu, band_kmh, max(max_iter, stop.k))
        runs.append(record)
    by_node = {name: stats.get("rejected", {}) for name, stats in fleet.node_stats().items()}
    by_node[OBSERVER_ID] = rejected_launcher
    rejected: dict[str, int] = {}
    for counts in by_node.values():
        for reason, count in counts.items():
            rejected[reason] = rejected.get(reason, 0) + count
    return {
        "method": "dpcsas", "zone": zone.zone, "n": len(plan.members), "graph": zone.graph.topology,
        "optimum_kmh": plan.optimum_kmh, "band_kmh": band_kmh, "mu_bound": plan.mu_bound,
        "s0_kmh": list(S0_RANGE_KMH), "caps": {"max_iter": max_iter, "max_wall_s": max_wall_s, "stall_s": stall_s},
        "runs": runs, "processes": dict(fleet.started_counts), "rejected": dict(sorted(rejected.items())),
        "rejected_by_node": by_node, "alive_at_end": alive, "events": fleet.events, "start_s": start_s,
        "start": {"method": start_method, "forked": fleet.starter.forked, "spawned": fleet.starter.spawned},
        "run_wall_s": time.monotonic() - t0, "error": failure or None,
    }  # fmt: skip


def _start_vehicle(fleet: Fleet, plan: Plan, v: str, band_kmh: float) -> Any:
    key = fleet.provisioner.issue(v, "vehicle")
    argv = ["--zone", fleet.zone.zone, "--model", plan.model_names[v],
            *(a for j in plan.graph.in_neighbours(v) for a in ("--hears", j)), "--s0", repr(plan.s0[v]),
            "--lo", repr(plan.lo), "--hi", repr(plan.hi), "--target-kmh", repr(plan.optimum_kmh),
            "--band-kmh", repr(band_kmh)]  # fmt: skip
    fleet.started_counts["vehicles"] += 1
    return fleet.start_node(v, "dpcsas-vehicle", key, argv)


def _done(stops: dict[int, wire.DpStop], finals: dict[int, dict[str, wire.DpFinal]], n: int) -> int:
    return sum(1 for rid in stops if len(finals.get(rid, {})) >= n)


Finals = dict[int, dict[str, wire.DpFinal]]


class _Quiet:
    def update(self, _text: str) -> None:
        """A status line nobody shows (a caller that prints its own progress)."""


def _status(text: str, progress: bool) -> contextlib.AbstractContextManager[Any]:
    return console.status(text) if progress else contextlib.nullcontext(_Quiet())


def _take(rt: NodeRuntime, item: Item, stops: dict[int, wire.DpStop], finals: Finals) -> None:
    if item.tag == "dp_report":
        stop = dpcsas_frames.decode(rt, item, (wire.DpStop,), keyed=False)
        if isinstance(stop, wire.DpStop):
            stops[stop.run] = stop
    elif item.tag == "dp_final":
        final = dpcsas_frames.decode(rt, item, (wire.DpFinal,), keyed=True)
        if isinstance(final, wire.DpFinal):
            finals.setdefault(final.run, {})[final.sender] = final


def run(args: argparse.Namespace) -> int:
    """``mpccsas fleet --method dpcsas``: one run at ``--mu-fraction``; writes OUT/fleet.json.
    Exit 0 if the run converged (every vehicle within the band), 1 otherwise."""
    lifecycle.setup_logging(args.log_level, node="fleet")
    zone = load_zone(args.config)
    if not 0.0 < args.mu_fraction < 1.0:
        raise ConfigError(f"--mu-fraction: must be in (0, 1), got {args.mu_fraction}")
    if not (math.isfinite(args.band_kmh) and args.band_kmh > 0):
        raise ConfigError(f"--band-kmh: must be > 0, got {args.band_kmh}")
    if args.max_iter < 1 or not (math.isfinite(args.max_wall) and args.max_wall > 0):
        raise ConfigError("--max-iter must be >= 1 and --max-wall > 0")
    connect = args.connect or [zconfig.DEFAULT_ROUTER_ENDPOINT]
    for ep in connect:
        zconfig.validate_endpoint(ep, field="--connect")
    plan = make_plan(zone)
    lifecycle.install_signal_handlers()
    try:
        doc = run_fleet(plan, zone, args.config, connect, args.out, [args.mu_fraction], band_kmh=args.band_kmh,
                        max_iter=args.max_iter, max_wall_s=args.max_wall, log_level=args.log_level,
                        start_method=args.start)  # fmt: skip
    except lifecycle.Terminated:
        console.print("interrupted: stopping the fleet")
        return 130
    doc["config"] = str(args.config)
    first: dict[str, Any] = doc["runs"][0] if doc["runs"] else {}
    for key in ("iterations", "wall_s", "messages", "final_speed_kmh", "converged", "mu", "mu_fraction",
                "stop_reason", "in_process_iterations"):  # fmt: skip
        doc[key] = first.get(key)
    doc["converged"] = bool(first.get("converged"))
    write_json(args.out / "fleet.json", doc)
    if doc["error"] or not first:
        console.print(f"[red]fleet: {doc['error']}[/red]; wrote {args.out / 'fleet.json'}")
        return 1
    console.print(
        f"DP-CSAS, {doc['n']} vehicles, mu = {first['mu_fraction']} x bound: {first['iterations']} iterations "
        f"({first['stop_reason']}) in {first['wall_s']:.2f} s, {first['messages']} messages; "
        f"advice {first['final_speed_kmh']:.3f} km/h (optimum {plan.optimum_kmh:.3f}, max error "
        f"{first['max_error_kmh']:.3f}); in one process {first['in_process_iterations']} iterations"
    )
    console.print(f"wrote {args.out / 'fleet.json'}")
    return 0 if doc["converged"] else 1
