"""`mpccsas fleet`: launch a static fleet (base station, dummy, one process per vehicle)
against an existing router, run K completed rounds, write fleet.json, stop everything.

Every child is its own process group; :class:`Fleet` stops them all on exit, error or Ctrl-C.
fleet.json's round records join three sources: the base's signed round report, the advice each
member adopted (signed by the vehicle), and the payload bytes seen on the wire; the oracle is
computed here from the configured models, never by the base station.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from mpccsas.emissions import CostModel
from mpccsas.errors import ConfigError, CostModelError
from mpccsas.optimum import continuous_optimum, cost_accuracy, grid_optimum, speed_accuracy
from mpccsas.refine import two_round_oracle
from mpccsas.vertex import ORACLE_TOLERANCE_KMH, grid_vertex
from nodes.launch.procs import Proc, ProcError
from nodes.launch.starter import METHODS, Starter
from nodes.net import keys as keyfiles
from nodes.net import lifecycle, zconfig
from nodes.net.lifecycle import EVENT_PREFIX
from nodes.net.output import console, write_json
from nodes.net.runtime import NodeRuntime
from nodes.net.zone_config import ZoneConfig
from nodes.net.zone_config import load as load_zone
from nodes.roles.base import START_GRACE_S
from nodes.roles.models import resolve_model
from nodes.roles.observer import Observer, RoundView

BASE_ID = "base"
DUMMY_ID = "dummy"
OBSERVER_ID = "launcher"
READY_TIMEOUT_S = 120.0
ADVICE_GRACE_S = 2.0


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--config", type=Path, required=True, help="fleet TOML (e.g. configs/paper_case1.toml)")
    parser.add_argument("--connect", action="append", default=None, metavar="EP",
                        help=f"router endpoint (default {zconfig.DEFAULT_ROUTER_ENDPOINT})")  # fmt: skip
    parser.add_argument("--rounds", type=int, default=10, help="completed rounds to run (default 10)")
    parser.add_argument("--period", type=float, default=None, help="seconds between rounds (default: config)")
    parser.add_argument("--out", type=Path, default=Path("out/fleet"), help="output folder (default out/fleet)")
    parser.add_argument("--timeout", type=float, default=None, help="give up after this many seconds")
    parser.add_argument("--log-level", default="WARNING", help="log level of the launcher and nodes")
    parser.add_argument(
        "--restart-dead",
        action="store_true",
        help="start again any node that dies (each death and restart is an event in fleet.json)",
    )
    parser.add_argument(
        "--start-grace",
        type=float,
        default=START_GRACE_S,
        metavar="S",
        help="the base station starts rounds with the vehicles present once S seconds passed without a new "
        f"check-in (default {START_GRACE_S:g}); fleet.json's never_checked_in names the others",
    )
    parser.add_argument(
        "--kill-at-birth",
        action="append",
        default=[],
        metavar="ID",
        help="fault injection: SIGKILL vehicle ID the moment its process exists, before it can check in "
        "(repeatable; each kill is an event in fleet.json)",
    )
    parser.add_argument(
        "--v2v-loss",
        type=float,
        default=0.0,
        metavar="P",
        help="emulate a lossy radio: every vehicle and the dummy drop each incoming share, group key "
        "and nack with probability P (default 0); fleet.json's v2v says what was lost and resent",
    )
    parser.add_argument(
        "--start",
        choices=METHODS,
        default="zygote",
        help="how node processes start: forked from one pre-imported parent (default; a fresh "
        "interpreter if that fails) or each as a fresh interpreter (spawn)",
    )
    parser.add_argument(
        "--transcripts",
        action="store_true",
        help="the base station and every vehicle write what they accept to OUT/transcripts/<id>.jsonl",
    )
    # --method dpcsas: the DP-CSAS baseline's processes instead (nodes/launch/dpcsas_fleet.py)
    parser.add_argument("--method", choices=("mpc", "dpcsas"), default="mpc",
                        help="mpc (default): MPC-CSAS rounds; dpcsas: the DP-CSAS baseline, iterations until "
                        "every vehicle is within --band-kmh of the optimum")  # fmt: skip
    from nodes.launch import dpcsas_fleet  # here, not at the top: it imports this module

    dpcsas_fleet.add_arguments(parser)


@dataclass
class Fleet:
    """The processes of one zone and the launcher's observer session."""

    zone: ZoneConfig
    config_path: Path
    connect: list[str]
    out: Path
    period_s: float
    log_level: str = "WARNING"
    procs: dict[str, Proc] = field(default_factory=dict)
    models: dict[str, CostModel] = field(default_factory=dict)
    _optima: dict[tuple[str, ...], float] = field(default_factory=dict)
    """Member set -> its true continuous optimum (km/h), for the records' accuracies."""
    model_names: dict[str, str] = field(default_factory=dict)
    started_counts: dict[str, int] = field(default_factory=lambda: {"vehicles": 0, "base": 0, "dummy": 0})
    checked_out: int = 0
    env: dict[str, str] = field(default_factory=dict)
    """Extra environment of every child (e.g. ``runtime.EXPRESS_ENV``), over this process's."""
    argvs: dict[str, list[str]] = field(default_factory=dict)
    advice_to: tuple[str, ...] = (OBSERVER_ID,)
    transcripts: bool = False
    """Whether the base station and the vehicles write transcripts under ``out/transcripts``."""
    restart_dead: bool = False
    """Start again any node that dies (at any moment, before its READY line included)."""
    v2v_loss: float = 0.0
    """Emulated loss rate of the radio hop, passed to the vehicles and the dummy (``--v2v-loss``)."""
    events: list[dict[str, Any]] = field(default_factory=list)
    """``{t, node, what}`` for every node that died or was restarted (fleet.json ``events``)."""
    _expected_exit: set[str] = field(default_factory=set)
    _reported: set[int] = field(default_factory=set)
    _t0: float = field(default_factory=time.monotonic)
    """Whom the vehicles seal their advice to: the launcher's observer (and, in the demo, the bridge)."""
    restarts: dict[str, int] = field(default_factory=dict)
    start_method: str = "zygote"
    """``zygote`` (fork each node from one pre-imported parent) or ``spawn`` (see nodes.launch.starter)."""
    services: set[str] = field(default_factory=lambda: {BASE_ID, DUMMY_ID})
    """The base stations and dummies (stopped after the vehicles)."""
    start_grace_s: float | None = None
    """The base station's ``--start-grace`` (None: its default)."""
    kill_at_birth: frozenset[str] = frozenset()
    """Vehicles SIGKILLed the moment their process exists (``--kill-at-birth``: fault injection)."""
    never_checked_in: list[str] | None = None
    """The expected vehicles the base station's first recorded round report names as absent
    (None until a round is recorded)."""

    def __post_init__(self) -> None:
        self.provisioner = keyfiles.Provisioner(self.out / "keys")
        self.logs = self.out / "logs"
        self.logs.mkdir(parents=True, exist_ok=True)
        # Started now: it imports while the launcher provisions keys and opens its session.
        self.starter = Starter(self.logs / "zygote.log", method=self.start_method, label=str(self.out), env=self.env)

    # ---------------------------------------------------------------- processes
    def _common(self, key: Path, connect: list[str] | None = None) -> list[str]:
        args = ["--key", str(key), "--log-level", self.log_level]
        for ep in self.connect if connect is None else connect:
            args += ["--connect", ep]
        return args

    def _radio(self) -> list[str]:
        return ["--v2v-loss", repr(self.v2v_loss)] if self.v2v_loss else []

    def _spawn(self, name: str, argv: list[str], log: str | None = None) -> Proc:
        log_path = self.logs / f"{log or name}.log"
        proc = self.starter.spawn([sys.executable, "-m", "nodes.cli", *argv], name, self.env, stderr_path=log_path)
        self.procs[name] = proc
        self.argvs[name] = argv
        return proc

    def start_node(self, name: str, command: str, key: Path, args: list[str]) -> Proc:
        """Start ``mpccsas <command>`` as node ``name`` with its key, this fleet's endpoints and
        log level, and ``args`` (log ``logs/<name>.log``); not waited for. For node kinds this
        class has no method of its own (the DP-CSAS baseline's)."""
        return self._spawn(name, [command, *self._common(key), *args])

    def restart(self, name: str) -> Proc:
        """SIGKILL one of this fleet's processes (a crash) and start it again with the same
        arguments (its log: ``<name>-restart<k>.log``); returns once the new one is ready."""
        self.procs[name].kill()
        self.procs[name].wait(10.0)
        self._reported.add(self.procs[name].pid)
        proc = self._respawn(name)
        proc.wait_ready(READY_TIMEOUT_S)
        return proc

    def _respawn(self, name: str) -> Proc:
        self.restarts[name] = self.restarts.get(name, 0) + 1
        return self._spawn(name, self.argvs[name], log=f"{name}-restart{self.restarts[name]}")

    def event(self, node: str, what: str) -> None:
        record = {"t": round(time.monotonic() - self._t0, 3), "node": node, "what": what}
        self.events.append(record)
        console.print(f"[yellow]{node}: {what}[/yellow]")

    def watch(self) -> None:
        """Record every node that died since the last call (and restart it with
        ``restart_dead``); never raises for a dead child."""
        for name, proc in list(self.procs.items()):
            code = proc.returncode
            if code is None or name in self._expected_exit or proc.pid in self._reported:
                continue
            self._reported.add(proc.pid)
            self.event(name, f"exited with code {code}")
            if self.restart_dead:
                self._respawn(name)
                self.event(name, "restarted")

    def _transcript(self, node_id: str) -> list[str]:
        return ["--transcript", str(self.out / "transcripts" / f"{node_id}.jsonl")] if self.transcripts else []

    def start_services(
        self,
        min_members: int,
        extra_base_args: tuple[str, ...] = (),
        *,
        zone: ZoneConfig | None = None,
        ids: tuple[str, str] = (BASE_ID, DUMMY_ID),
        connect: list[str] | None = None,
        expect: tuple[str, ...] = (),
    ) -> None:
        """Start the dummy, then the base station, and wait for both. A corridor starts each
        zone's pair this way: that ``zone`` (of the fleet's config file), their ``ids`` (base,
        dummy) and their zone's router (``connect``). ``expect``: the vehicles the base waits
        for (up to its start grace) and reports as absent if they never check in."""
        zone = zone or self.zone
        base_id, dummy_id = ids
        dummy_key = self.provisioner.issue(dummy_id, "dummy")
        base_key = self.provisioner.issue(base_id, "base")
        self._spawn(
            dummy_id,
            ["dummy", *self._common(dummy_key, connect), "--zone", zone.zone, "--base-id", base_id, *self._radio()],
        ).wait_ready(READY_TIMEOUT_S)
        self.started_counts["dummy"] += 1
        which = ("--zone", zone.zone) if zone.corridor else ()
        base_args = ["base", *self._common(base_key, connect), "--config", str(self.config_path), *which,
                     "--dummy-id", dummy_id, "--period", str(self.period_s), "--min-members", str(min_members),
                     *(("--expect", ",".join(expect)) if expect else ()),
                     *(("--start-grace", repr(self.start_grace_s)) if self.start_grace_s is not None else ()),
                     *extra_base_args, *self._transcript(base_id)]  # fmt: skip
        self._spawn(base_id, base_args).wait_ready(READY_TIMEOUT_S)
        self.started_counts["base"] += 1
        self.services.update(ids)

    def add_vehicle(
        self,
        vehicle_id: str,
        model: str,
        *,
        wait: bool = True,
        zone: str | None = None,
        base_id: str = BASE_ID,
        connect: list[str] | None = None,
        routes: tuple[str, ...] = (),
    ) -> Proc:
        """Start one vehicle process (provisioning its key); optionally wait until it is ready.
        A corridor's vehicle starts in ``zone`` (its ``base_id``, its router at ``connect``) and
        may be handed over along ``routes`` (``ZONE=BASE@EP``, see nodes.roles.handover)."""
        if vehicle_id in self.procs and self.procs[vehicle_id].returncode is None:
            raise ConfigError(f"vehicle {vehicle_id} is already running")
        self.models[vehicle_id] = resolve_model(model)
        self.model_names[vehicle_id] = model
        key = self.provisioner.issue(vehicle_id, "vehicle")
        proc = self._spawn(
            vehicle_id,
            [
                "vehicle",
                *self._common(key, connect),
                "--zone",
                zone or self.zone.zone,
                "--base-id",
                base_id,
                *(arg for route in routes for arg in ("--route", route)),
                "--model",
                model,
                "--config",
                str(self.config_path),
                *(arg for recipient in self.advice_to for arg in ("--advice-to", recipient)),
                *self._transcript(vehicle_id),
                *self._radio(),
            ],
        )
        self.started_counts["vehicles"] += 1
        if wait:
            proc.wait_ready(READY_TIMEOUT_S)
        return proc

    def start_vehicles(self, vehicles: list[tuple[str, str]]) -> None:
        """Start all at once (they boot in parallel), then wait for each ready line. A vehicle
        that dies first is an event (and restarted with ``restart_dead``), not an error."""
        procs = []
        for v, m in vehicles:
            procs.append(self.add_vehicle(v, m, wait=False))
            if v in self.kill_at_birth:
                procs[-1].kill()
                self.event(v, "killed at birth (--kill-at-birth)")
        with console.status(f"starting {len(procs)} vehicle processes") as status:
            for i, proc in enumerate(procs, 1):
                try:
                    proc.wait_ready(READY_TIMEOUT_S)
                except ProcError:
                    if proc.returncode is None:
                        raise  # alive but silent: a real failure to start
                    self.watch()
                status.update(f"vehicle processes ready: {i}/{len(procs)}")

    def retire_vehicle(self, vehicle_id: str) -> None:
        """Check a vehicle out: SIGTERM its process (a clean exit withdraws its token) without
        waiting; :meth:`stop` reaps it."""
        self._expected_exit.add(vehicle_id)
        self.procs[vehicle_id].terminate()
        self.checked_out += 1

    def kill_vehicle(self, vehicle_id: str) -> None:
        """SIGKILL a vehicle, as a crash or a car leaving radio range would end it."""
        self.procs[vehicle_id].kill()
        self.procs[vehicle_id].wait(10.0)

    def stop(self) -> None:
        """Stop every process this fleet started (SIGTERM, then SIGKILL). Safe to call twice."""
        self._expected_exit.update(self.procs)
        vehicles = [proc for name, proc in self.procs.items() if name not in self.services]
        for proc in vehicles:
            proc.terminate()  # all at once: they exit in parallel, then each is reaped
        for proc in vehicles:
            proc.stop(timeout=5.0)
        for name in sorted(self.services):
            if name in self.procs:
                self.procs[name].stop(timeout=5.0)
        self.starter.close()

    def alive(self) -> dict[str, bool]:
        """Whether each process this fleet started (and did not retire) is still running."""
        return {name: proc.returncode is None for name, proc in self.procs.items()}

    def node_stats(self) -> dict[str, dict[str, Any]]:
        """The last ``EVENT {"event": "stats", ...}`` line of each stopped node (its rejection
        counters; see nodes.net.runtime.run_loop), by node id."""
        stats: dict[str, dict[str, Any]] = {}
        for name, proc in self.procs.items():
            for line in reversed(proc.stdout_lines()):
                if line.startswith(EVENT_PREFIX):
                    try:
                        record = json.loads(line[len(EVENT_PREFIX) :])
                    except ValueError:
                        continue
                    if isinstance(record, dict) and record.get("event") == "stats":
                        stats[name] = record
                        break
        return stats

    def traffic(self) -> dict[str, int]:
        """The stopped nodes' radio counters summed (frames the emulated radio lost, nacks,
        resends): fleet.json's and report.json's ``v2v``."""
        total: Counter[str] = Counter()
        for stats in self.node_stats().values():
            total.update(stats.get("traffic", {}))
        return dict(sorted(total.items()))

    def observer_keys(self) -> keyfiles.NodeKeys:
        return keyfiles.load(self.provisioner.issue(OBSERVER_ID, "observer"))

    # ---------------------------------------------------------------- records
    def record(self, view: RoundView) -> dict[str, Any]:
        """One fleet.json round record."""
        assert view.report is not None
        rep = view.report
        if self.never_checked_in is None and type(rep["r"]) is int and rep["r"] >= 0:
            absent = rep.get("absent", [])
            well_formed = type(absent) is list and all(type(a) is str for a in absent)
            self.never_checked_in = sorted(absent) if well_formed else []
            if self.never_checked_in:
                self.event(BASE_ID, f"rounds started without {len(self.never_checked_in)} vehicles that never "
                           f"checked in: {', '.join(self.never_checked_in)}")  # fmt: skip
        members = list(rep["members"])
        advised, agree, latency = view.adopted()
        # an aborted round (or one whose advice never came) ends at the base station's report
        latency_ms = latency if latency is not None else (rep["t_end"] - rep["t_announce"]) * 1e3
        oracle = None
        known = [m for m in members if m in self.models]
        refines = rep.get("refines", -1)
        refined = type(refines) is int and refines >= 0 and self.zone.round.refine is not None
        accuracy: dict[str, float] = {}
        if members and len(known) == len(members):
            models = [self.models[m] for m in members]
            refine = self.zone.round.refine
            # A refinement's oracle: the arg-min on the grid zoomed around the refined round's
            # oracle (that round's own record checks that its advice was that oracle).
            vx = self.zone.round.vertex
            oracle = (two_round_oracle(models, self.zone.round.grid, refine, vertex=vx)[1]
                      if refined and refine is not None
                      else (grid_vertex if vx else grid_optimum)(models, self.zone.round.grid)[1])  # fmt: skip
            if advised is not None:
                accuracy = self._accuracy(tuple(sorted(members)), advised)
        return {
            "round": int(rep["r"]), "members": members, "status": rep["status"], "M": int(rep["M"]),
            "advised_speed_kmh": advised, "oracle_speed_kmh": oracle, "latency_ms": latency_ms,
            "bytes": dict(view.bytes), "messages": dict(view.messages), "reason": rep["reason"],
            "advice_agree": agree, "dummy_used": rep["dummy"] is not None,
            "min_coalition": rep.get("min_coalition"), "exposed_to_base": rep.get("exposed_to_base", []),
            "t_announce": rep.get("t_announce"), "t_end": rep.get("t_end"),
            "adopted": {m: a["speed"] for m, a in view.advice.items()},
            "refined": refined, "refines": refines if refined else None, **accuracy,
            "oracle_tolerance_kmh": oracle_tolerance(self.zone.round.vertex),
        }  # fmt: skip

    def _accuracy(self, members: tuple[str, ...], advised: float) -> dict[str, float]:
        """Speed and cost accuracy of ``advised`` against the members' true continuous optimum."""
        best = self._optima.get(members)
        models = [self.models[m] for m in members]
        if best is None:
            grid = self.zone.round.grid
            best = self._optima[members] = continuous_optimum(models, grid.lo_kmh, grid.hi_kmh).speed_kmh
        try:
            return {
                "speed_accuracy": speed_accuracy(advised, best),
                "cost_accuracy": cost_accuracy(models, advised, best),
            }
        except (ValueError, CostModelError):
            return {}  # costs that are not positive: the ratios say nothing


EXACT_KMH = 1e-9
"""How far a grid round's advice may lie from its oracle: they are the same grid point."""


def oracle_tolerance(vertex: bool) -> float:
    """fleet.json's ``oracle_tolerance_kmh``: how far a round's advice may lie from its oracle."""
    return ORACLE_TOLERANCE_KMH if vertex else EXACT_KMH


def matches_oracle(record: dict[str, Any]) -> bool:
    """Whether a fleet.json round record's advice is its oracle's (never, if either is missing)."""
    advised, oracle = record["advised_speed_kmh"], record["oracle_speed_kmh"]
    tolerance = record.get("oracle_tolerance_kmh", EXACT_KMH)
    return advised is not None and oracle is not None and abs(advised - oracle) <= tolerance


def record_finished(fleet: Fleet, observer: Observer, done: dict[int, dict[str, Any]]) -> list[dict[str, Any]]:
    """Record, into ``done``, every observed round that is over: reported, and its advice all in
    or past ADVICE_GRACE_S. Returns the records it added, in round order."""
    now = time.monotonic()
    added = []
    for rid, view in sorted(observer.rounds.items()):
        if rid in done or view.report is None:
            continue
        if view.complete() or now - view.reported_at > ADVICE_GRACE_S:
            done[rid] = fleet.record(view)
            added.append(done[rid])
    return added


def collect(
    fleet: Fleet, observer: Observer, rounds: int, timeout: float, progress: bool = True
) -> list[dict[str, Any]]:
    """Observe until ``rounds`` ok rounds are complete; returns the records, in round order.

    Raises:
        RoundsTimeout: (carrying the records so far) if they are not complete within ``timeout``.
    """
    done: dict[int, dict[str, Any]] = {}
    deadline = time.monotonic() + timeout
    with console.status("waiting for rounds") as status:
        while sum(1 for r in done.values() if r["status"] == "ok") < rounds:
            if time.monotonic() > deadline:
                raise RoundsTimeout(
                    f"only {sum(1 for r in done.values() if r['status'] == 'ok')} of {rounds} ok rounds within "
                    f"{timeout:.0f} s", [done[r] for r in sorted(done)],
                )  # fmt: skip
            fleet.watch()
            observer.poll(0.05)
            record_finished(fleet, observer, done)
            ok = sum(1 for r in done.values() if r["status"] == "ok")
            if progress:
                status.update(f"rounds ok {ok}/{rounds}, aborted {len(done) - ok}")
    ok_ids = sorted(r for r, rec in done.items() if rec["status"] == "ok")[:rounds]
    last = ok_ids[-1]
    return [done[r] for r in sorted(done) if r <= last]


class RoundsTimeout(TimeoutError):
    """Not enough ok rounds in time; ``records`` holds the rounds that did finish."""

    def __init__(self, message: str, records: list[dict[str, Any]]) -> None:
        super().__init__(message)
        self.records = records


def run(args: argparse.Namespace) -> int:
    if args.method == "dpcsas":
        from nodes.launch import dpcsas_fleet

        return dpcsas_fleet.run(args)
    log = lifecycle.setup_logging(args.log_level, node="fleet")
    zone = load_zone(args.config)
    if not zone.fleet:
        raise ConfigError(f"--config: {args.config} has no [[fleet]] entries")
    if args.rounds < 1:
        raise ConfigError(f"--rounds: must be >= 1, got {args.rounds}")
    period = args.period if args.period is not None else zone.period_s
    if not period > 0:
        raise ConfigError(f"--period: must be > 0, got {period}")
    if not 0.0 <= args.v2v_loss < 1.0:
        raise ConfigError(f"--v2v-loss: must be in [0, 1), got {args.v2v_loss}")
    connect = args.connect or [zconfig.DEFAULT_ROUTER_ENDPOINT]
    for ep in connect:
        zconfig.validate_endpoint(ep, field="--connect")
    vehicles = zone.vehicle_ids()
    timeout = args.timeout or (120.0 + args.rounds * (period + zone.round.timeout_s))
    t0 = time.monotonic()
    if not args.start_grace >= 0:
        raise ConfigError(f"--start-grace: must be >= 0, got {args.start_grace}")
    unknown = sorted(set(args.kill_at_birth) - {v for v, _ in vehicles})
    if unknown:
        raise ConfigError(f"--kill-at-birth: {unknown[0]} is not a vehicle of {args.config}")
    fleet = Fleet(zone, args.config, connect, args.out, period, args.log_level, transcripts=args.transcripts,
                  restart_dead=args.restart_dead, v2v_loss=args.v2v_loss, start_method=args.start,
                  start_grace_s=args.start_grace, kill_at_birth=frozenset(args.kill_at_birth))  # fmt: skip
    start_s: float | None = None
    failure = ""
    records: list[dict[str, Any]] = []
    alive: dict[str, bool] = {}
    config = zconfig.build_config(zconfig.client_options(connect))
    lifecycle.install_signal_handlers()
    try:
        with lifecycle.open_session(config) as session:
            rt = NodeRuntime(session, zone.zone, fleet.observer_keys(), log)
            observer = Observer(rt, BASE_ID)
            try:
                fleet.start_services(min_members=len(vehicles), expect=tuple(v for v, _ in vehicles))
                fleet.start_vehicles(vehicles)
                start_s = time.monotonic() - t0
                console.print(
                    f"{len(vehicles) + 2} processes READY in {start_s:.1f} s "
                    f"({fleet.starter.forked} forked from the zygote, {fleet.starter.spawned} spawned)"
                )
                records = collect(fleet, observer, args.rounds, timeout)
            except RoundsTimeout as exc:
                failure, records = str(exc), exc.records
            except ProcError as exc:
                # The base station or the dummy did not come up: nothing to run rounds with.
                failure = str(exc).splitlines()[0]
                fleet.watch()
            alive = fleet.alive()
            fleet.stop()
    except lifecycle.Terminated:
        console.print("interrupted: stopping the fleet")
        return 130
    finally:
        fleet.stop()
    by_node = {name: stats.get("rejected", {}) for name, stats in fleet.node_stats().items()}
    by_node["launcher"] = dict(observer.rejected)
    rejected: Counter[str] = Counter()
    for counts in by_node.values():
        rejected.update(counts)
    result = {
        "method": "mpc", "config": str(args.config), "zone": zone.zone, "period_s": period,
        "processes": dict(fleet.started_counts), "rounds": records,
        "observer_rejected": dict(observer.rejected), "wall_s": time.monotonic() - t0,
        "rejected": dict(sorted(rejected.items())), "rejected_by_node": by_node, "alive_at_end": alive,
        "events": fleet.events, "restarts": dict(fleet.restarts), "error": failure or None,
        "never_checked_in": fleet.never_checked_in or [],
        "v2v": {"loss": args.v2v_loss, **fleet.traffic()},
        "start_s": start_s, "start": {"method": args.start, "forked": fleet.starter.forked,
                                      "spawned": fleet.starter.spawned},
    }  # fmt: skip
    write_json(args.out / "fleet.json", result)
    if failure:
        console.print(f"[red]fleet: {failure}[/red]; wrote {args.out / 'fleet.json'}")
        return 1
    ok = [r for r in records if r["status"] == "ok"]
    lat = sorted(r["latency_ms"] for r in ok)
    wrong = [r for r in ok if not matches_oracle(r)]
    console.print(
        f"{len(ok)} ok rounds, {len(records) - len(ok)} aborted; advised {ok[-1]['advised_speed_kmh']} km/h; "
        f"latency p50 {lat[len(lat) // 2]:.2f} ms, max {lat[-1]:.2f} ms; rounds not matching the oracle: {len(wrong)}"
    )
    console.print(f"wrote {args.out / 'fleet.json'}")
    return 0 if not wrong else 1
