"""`mpccsas bench [--out DIR]`: the benchmarks; writes DIR/bench.json and prints a summary.

Everything it needs it starts itself (an embedded router on a free loopback port, fan-out
responders, skeleton peers, fleets of vehicle processes, MPyC parties) and it stops every process it started, also on an
error or Ctrl-C. The machines are shared and noisy, so figures that are compared are measured
side by side in the same run and compared as ratios; nothing here asserts a timing.

Order of the networked part, for each N: the bare fan-out floor, the protocol skeleton of the
fleet of N (nodes.bench.skeleton: the same zone, rounds and period), then the round latency of a
fleet of N with the nodes' default express setting (``MPCCSAS_ZENOH_EXPRESS``, on when unset),
then, for the express comparison, a fleet with the other setting (with ``--express-reps R``,
R fleets per setting in alternating order: default, other, other, default, ...); then a round
fleet for each ``--mpyc-n`` that has none yet. The in-process sections and MPyC run after the
router is stopped.

bench.json keys:

- ``round_latency``: per N ``{N, floor_p50, floor_p99, skeleton_p50, skeleton_p99, round_p50,
  round_p99, ratio_p50}`` in ms, ``ratio_p50`` = round / skeleton (also ``ratio_p99`` and
  ``skeleton_over_floor_p50``); None where a measurement failed.
- ``cpu_per_round_us``: per N ``{N, vehicle, base, router}``: CPU (user + system) per round of
  one vehicle process (the mean over them), the base station and the router over the measured
  rounds of that round fleet; ``skeleton_vehicle`` and ``skeleton_router`` the same for the
  skeleton (see nodes.bench.cpu).
- ``mpyc``: per ``--mpyc-n`` ``{N, wall_s, speedup, correct, ...}`` (nodes.bench.mpyc_bench),
  ``speedup`` = MPyC wall / MPC-CSAS round p50 at that N (``round_p50_ms``); without mpyc
  installed each entry has ``skipped`` (why) and None figures.
- ``bytes``: per M in 10, 20, 50, 100, 136 ``{M, share_payload, share_frame, ...}`` (the codec's
  Share frame); ``wire_bytes`` the M=19/100 breakdown and the announce sizes (nodes.bench.micro).
- ``plots``: the PNGs written next to bench.json (nodes.bench.plots).

- ``fanout_vs_round``: per N the ``floor`` (nodes.bench.fanout), the ``round`` (nodes.bench.fleet)
  and ``ratio_p50`` = round p50 / floor p50 (also ``ratio_p99``); ``target`` and ``holds``: is the
  round p50 within 2x the floor at every N, and within 3 ms for the paper's case 1 (N=6)?
- ``express``: per N the round with publishers' express ``on`` and ``off`` (stats over all the
  rounds of that setting's fleets, and each fleet's figures), ``off_over_on_p50`` and which is
  ``faster``. The ``on`` (default) arm's first fleet is the round of ``fanout_vs_round``.
- ``mpc_vs_dpcsas``, ``crypto_codec``: see nodes.bench.micro. ``mpc_vs_dpcsas`` also
  gets ``dpcsas_network_estimate_s`` per N where the floor was measured: iterations x floor p50,
  since every DP-CSAS iteration needs at least one broadcast and gather.
- ``dpcsas``: the DP-CSAS baseline as real processes, per N and step size, and its ``speedup``
  over one MPC-CSAS round at N=6: see nodes.bench.dpcsas_net.
- ``faults`` (``--faults``; on by default, off with ``--quick``): seconds to the first ok round
  after a router restart (``router_restart_s``), a base station restart (``base_restart_s``),
  and a vehicle cut off by the network (``partition_excluded_s``; None and ``partition_skipped``
  without network namespaces); see nodes.bench.faults.
- ``accuracy``: paper case 3 against its true optimum, one round at M = 10..100 and M = 10 with a
  refinement of 10 (mpccsas/refine.py), with and without the vertex (mpccsas/vertex.py):
  ``[{M, refine, vertex, speed_accuracy, cost_accuracy, bytes, ...}]``;
  see nodes.bench.accuracy.
- ``host``: cpus, versions, load averages at start and end, timestamp. ``config``, ``wall_s``,
  ``errors`` (measurements that failed; the exit code is then 1) and ``router_endpoint``.
"""

from __future__ import annotations

import argparse
import datetime as dt
import functools
import importlib.metadata
import os
import platform
import shutil
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any, TypeVar

from mpccsas.errors import ConfigError, MpccsasError
from nodes.bench import accuracy as bench_accuracy
from nodes.bench import dpcsas_net as bench_dpcsas
from nodes.bench import faults as bench_faults
from nodes.bench import fleet as bench_fleet
from nodes.bench import loss as bench_loss
from nodes.bench import micro as bench_micro
from nodes.bench import mpyc_bench as bench_mpyc
from nodes.bench import plots as bench_plots
from nodes.bench import report as bench_report
from nodes.bench import skeleton as bench_skeleton
from nodes.bench import soak as bench_soak
from nodes.bench.fanout import BenchError
from nodes.launch.procs import REPO_ROOT, ProcError, RouterStartError, embedded_router
from nodes.net import lifecycle
from nodes.net.output import console, write_json
from nodes.net.runtime import express_from_env

T = TypeVar("T")
FAULTS_CONFIG = REPO_ROOT / "configs" / "paper_case1.toml"
PERIOD_MIN_S = 0.2
PERIOD_PER_VEHICLE_S = 0.005
"""Default round period: 5 ms per vehicle (a round of N measured ~2-3 ms per vehicle on 2 busy
cores), at least 0.2 s, so rounds do not queue behind each other."""


@dataclass(frozen=True, slots=True)
class Settings:
    """The resolved options (``--quick`` changes the defaults, explicit flags win)."""

    out: Path
    ns: tuple[int, ...]
    express_ns: tuple[int, ...]
    mpc_ns: tuple[int, ...]
    mpyc_ns: tuple[int, ...]
    rounds: int
    warmup_rounds: int
    period_s: float | None
    express_reps: int
    floor_reps: int
    floor_warmup: int
    mpc_rounds: int
    op_repeats: int
    quick: bool
    log_level: str
    loss_n: int = 50
    loss_ps: tuple[float, ...] = (0.0, 0.01, 0.02, 0.05)
    loss_rounds: int = 100
    scale_ns: tuple[int, ...] = (10, 100, 1000)
    soak: bool = False
    soak_config: Path = Path("configs/paper_case3.toml")
    soak_rounds: int = 1000
    soak_kill_every_s: float = 2.0
    soak_period_s: float | None = None
    faults: bool = False


# name: (default, quick default)
_DEFAULTS: dict[str, tuple[Any, Any]] = {
    "n": ((6, 50, 120), (6, 20)),
    "express_n": ((6, 50), (6,)),
    "mpc_n": ((6, 120), (6,)),
    "mpyc_n": ((3, 6, 10, 40), (3, 6)),
    "rounds": (30, 10),
    "warmup_rounds": (3, 2),
    "period": (None, None),
    "express_reps": (1, 1),
    "floor_reps": (200, 50),
    "floor_warmup": (20, 10),
    "mpc_rounds": (20, 5),
    "op_repeats": (5, 3),
    "loss_n": (50, 6),
    "loss_p": ((0.0, 0.01, 0.02, 0.05), (0.0, 0.05)),
    "loss_rounds": (100, 10),
    "scale_n": ((10, 100, 1000), (10, 100)),
    "faults": (True, False),
}


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """The bench's options; unset ones take the full or the ``--quick`` default (see resolve)."""
    d = {k: " ".join(map(str, v[0])) if isinstance(v[0], tuple) else v[0] for k, v in _DEFAULTS.items()}
    parser.add_argument("--out", type=Path, default=Path("out/bench"), help="output folder (default out/bench)")
    parser.add_argument("--quick", action="store_true", help="a ~1 min smoke run: N=6 and 20, few repetitions")
    parser.add_argument("--n", type=int, nargs="+", help=f"fleet sizes for floor, skeleton and round ({d['n']})")
    parser.add_argument("--express-n", type=int, nargs="+", help=f"fleet sizes for express on/off ({d['express_n']})")
    parser.add_argument("--mpc-n", type=int, nargs="+", help=f"fleet sizes for MPC vs DP-CSAS ({d['mpc_n']})")
    parser.add_argument("--mpyc-n", type=int, nargs="+", help=f"party counts for MPyC ({d['mpyc_n']})")
    parser.add_argument("--rounds", type=int, help=f"measured protocol rounds per fleet ({d['rounds']})")
    parser.add_argument("--warmup-rounds", type=int, help=f"unmeasured first rounds per fleet ({d['warmup_rounds']})")
    parser.add_argument(
        "--period",
        type=float,
        help=f"seconds between rounds (default: the larger of {PERIOD_MIN_S} s and {PERIOD_PER_VEHICLE_S * 1e3:g} ms "
        "per vehicle, so that a round is over before the next starts)",
    )
    parser.add_argument(
        "--express-reps",
        type=int,
        help="fleets per express setting and N; orders alternate (on off, off on, ...) (default 1)",
    )
    parser.add_argument("--floor-reps", type=int, help=f"measured fan-out rounds per N ({d['floor_reps']})")
    parser.add_argument("--floor-warmup", type=int, help=f"unmeasured fan-out rounds per N ({d['floor_warmup']})")
    parser.add_argument("--mpc-rounds", type=int, help=f"timed fake-link rounds per N ({d['mpc_rounds']})")
    parser.add_argument("--op-repeats", type=int, help=f"timed batches per operation ({d['op_repeats']})")
    parser.add_argument("--loss-n", type=int, help=f"fleet size of the lossy-radio section ({d['loss_n']})")
    parser.add_argument("--loss-p", type=float, nargs="+", help=f"V2V loss rates of that section ({d['loss_p']})")
    parser.add_argument("--loss-rounds", type=int, help=f"rounds per loss rate ({d['loss_rounds']})")
    parser.add_argument(
        "--scale-n", type=int, nargs="+", help=f"zone sizes of the fake-link scale section ({d['scale_n']})"
    )
    parser.add_argument(
        "--soak",
        action="store_true",
        help="run only the soak: --soak-rounds rounds of --soak-config while a random vehicle is SIGKILLed "
        "every --soak-kill-every seconds and restarted (bench.json soak: wrong rounds, kills, memory)",
    )
    parser.add_argument("--soak-config", type=Path, default=Path("configs/paper_case3.toml"),
                        help="the soak's fleet TOML (default configs/paper_case3.toml)")  # fmt: skip
    parser.add_argument("--soak-rounds", type=int, default=1000, help="the soak's ok rounds (default 1000)")
    parser.add_argument("--soak-kill-every", type=float, default=2.0, help="seconds between kills (default 2)")
    parser.add_argument("--soak-period", type=float, default=None, help="seconds between rounds (default: config)")
    parser.add_argument("--log-level", default="WARNING", help="log level of the bench and its nodes")
    parser.add_argument(
        "--faults",
        action=argparse.BooleanOptionalAction,
        help="measure recovery from a router restart, a base restart and a cut link (~1 min; default: on, "
        "off with --quick)",
    )
    bench_dpcsas.add_arguments(parser)  # the dpcsas section's options (nodes/bench/dpcsas_net.py)


def resolve(args: argparse.Namespace) -> Settings:
    """Apply the quick or full defaults to unset options and validate them (ConfigError)."""
    pick = 1 if args.quick else 0
    v = {k: getattr(args, k) if getattr(args, k) is not None else d[pick] for k, d in _DEFAULTS.items()}
    for key in ("n", "express_n", "mpc_n", "scale_n", "mpyc_n"):
        if any(x < 2 for x in v[key]):
            raise ConfigError(f"--{key.replace('_', '-')}: fleet sizes must be >= 2, got {v[key]}")
    for key in ("rounds", "floor_reps", "mpc_rounds", "op_repeats", "express_reps"):
        if v[key] < 1:
            raise ConfigError(f"--{key.replace('_', '-')}: must be >= 1, got {v[key]}")
    for key in ("warmup_rounds", "floor_warmup"):
        if v[key] < 0:
            raise ConfigError(f"--{key.replace('_', '-')}: must be >= 0, got {v[key]}")
    if v["period"] is not None and not v["period"] > 0:
        raise ConfigError(f"--period: must be > 0, got {v['period']}")
    if args.soak_rounds < 100 or not args.soak_kill_every > 0 or not (args.soak_period or 1.0) > 0:
        raise ConfigError(
            "--soak-rounds must be >= 100 (memory is sampled at round 100), --soak-kill-every and --soak-period > 0"
        )
    if v["loss_n"] < 3 or v["loss_rounds"] < 1 or any(not 0.0 <= x < 1.0 for x in v["loss_p"]):
        raise ConfigError("--loss-n must be >= 3 (the vehicles' policy), --loss-rounds >= 1, --loss-p in [0, 1)")
    return Settings(
        out=args.out, ns=tuple(v["n"]), express_ns=tuple(v["express_n"]), mpc_ns=tuple(v["mpc_n"]),
        mpyc_ns=tuple(v["mpyc_n"]),
        rounds=v["rounds"], warmup_rounds=v["warmup_rounds"], period_s=v["period"], express_reps=v["express_reps"],
        floor_reps=v["floor_reps"], floor_warmup=v["floor_warmup"], mpc_rounds=v["mpc_rounds"],
        op_repeats=v["op_repeats"], quick=args.quick, log_level=args.log_level, faults=v["faults"],
        loss_n=v["loss_n"], loss_ps=tuple(v["loss_p"]), loss_rounds=v["loss_rounds"], scale_ns=tuple(v["scale_n"]),
        soak=args.soak, soak_config=args.soak_config, soak_rounds=args.soak_rounds,
        soak_kill_every_s=args.soak_kill_every, soak_period_s=args.soak_period,
    )  # fmt: skip


def host_info() -> dict[str, Any]:
    """CPU count, versions, load average and a UTC timestamp."""

    def version(dist: str) -> str | None:
        try:
            return importlib.metadata.version(dist)
        except importlib.metadata.PackageNotFoundError:
            return None

    return {
        "cpus": os.cpu_count(),
        "cpus_usable": len(os.sched_getaffinity(0)),
        "python": platform.python_version(),
        "platform": platform.platform(),
        "zenoh": version("eclipse-zenoh"),
        "numpy": version("numpy"),
        "pynacl": version("pynacl"),
        "msgpack": version("msgpack"),
        "mpyc": bench_mpyc.version(),
        "load_avg_start": list(os.getloadavg()),
        "timestamp": dt.datetime.now(dt.UTC).isoformat(timespec="seconds"),
    }


class _Run:
    """One bench run: the settings, the clock, progress lines and the failures so far."""

    def __init__(self, settings: Settings) -> None:
        self.s = settings
        self.t0 = time.monotonic()
        self.errors: list[dict[str, Any]] = []
        self.work = settings.out / "work"
        self.fleets = 0

    def step(self, what: str) -> None:
        console.print(f"[dim]{time.monotonic() - self.t0:6.1f} s[/] {what}")

    def attempt(self, what: str, fn: Callable[[], T]) -> T | None:
        """``fn()``, or None after recording why it failed (a failed N must not lose the rest)."""
        try:
            return fn()
        except (BenchError, ProcError, MpccsasError, RuntimeError) as exc:
            console.print(f"[red]{what} failed:[/] {str(exc).splitlines()[0]}")
            self.errors.append({"what": what, "error": str(exc)})
            return None

    def rounds(self, endpoint: str, n: int, express: bool, router_pid: int | None = None) -> dict[str, Any] | None:
        s = self.s
        period = self.period(n)
        self.step(f"fleet of {n} vehicle processes, express {'on' if express else 'off'}, a round every {period:g} s")
        self.fleets += 1
        workdir = self.work / f"fleet-{self.fleets}-n{n}-{'on' if express else 'off'}"
        measure = functools.partial(
            bench_fleet.measure_rounds, endpoint, n, express=express, rounds=s.rounds, warmup=s.warmup_rounds,
            period_s=period, workdir=workdir, log_level=s.log_level, router_pid=router_pid,
        )  # fmt: skip
        got = self.attempt(f"round n={n} express={express}", measure)
        if got is not None:
            self.step(f"  round p50 {got['p50_ms']:.2f} ms, p99 {got['p99_ms']:.2f} ms ({got['rounds']} rounds)")
        return got

    def period(self, n: int) -> float:
        return self.s.period_s if self.s.period_s is not None else max(PERIOD_MIN_S, PERIOD_PER_VEHICLE_S * n)

    def skeleton(self, endpoint: str, n: int, express: bool, router_pid: int) -> dict[str, Any] | None:
        """The protocol skeleton of the round fleet of N: the same zone (ids, grid, graph), rounds
        and period."""
        s = self.s
        period = self.period(n)
        self.step(f"protocol skeleton, {n} peer processes, a round every {period:g} s")
        self.fleets += 1
        measure = functools.partial(
            bench_skeleton.measure, endpoint, bench_fleet.zone_toml(bench_fleet.zone_id(n, express), n, period),
            express=express, rounds=s.rounds, warmup=s.warmup_rounds, period_s=period,
            workdir=self.work / f"skeleton-{self.fleets}-n{n}", router_pid=router_pid,
        )  # fmt: skip
        got = self.attempt(f"skeleton n={n}", measure)
        if got is not None:
            self.step(f"  skeleton p50 {got['p50_ms']:.2f} ms, p99 {got['p99_ms']:.2f} ms ({got['rounds']} rounds)")
        return got

    def mpyc(self, rounds: dict[int, dict[str, Any] | None]) -> list[dict[str, Any]]:
        """The ``mpyc`` section: one secure advice per N, against the round p50 at that N."""
        why = bench_mpyc.unavailable()
        if why is not None:
            self.step(f"mpyc skipped: {why}")
            return [bench_mpyc.skipped(n, why) for n in self.s.mpyc_ns]
        entries = []
        for n in self.s.mpyc_ns:
            self.step(f"MPyC: secure sum and arg-min, {n} party processes, M={bench_mpyc.M}")
            with console.status(f"MPyC N={n}"):
                measure = functools.partial(bench_mpyc.measure, n, self.work / f"mpyc-{n}")
                got = self.attempt(f"mpyc n={n}", measure)
            entries.append(got if got is not None else bench_mpyc.skipped(n, "failed: see errors"))
        return bench_report.mpyc_section(entries, rounds)

    def networked(self, endpoint: str, router_pid: int) -> tuple[dict[str, Any], dict[int, dict[str, Any] | None]]:
        """The ``fanout_vs_round``, ``express``, ``round_latency`` and ``cpu_per_round_us``
        sections, N by N (floor, skeleton, round side by side), and the round of every N that
        ``mpyc`` compares with (a fleet of its own where round_latency has none)."""
        s = self.s
        default = express_from_env()
        entries: list[dict[str, Any]] = []
        latency: list[dict[str, Any]] = []
        cpu_used: list[dict[str, Any]] = []
        by_n: dict[int, dict[str, Any] | None] = {}
        arms: dict[int, dict[bool, list[dict[str, Any]]]] = {}
        for n in dict.fromkeys([*s.ns, *s.express_ns]):
            runs: dict[bool, list[dict[str, Any]]] = {True: [], False: []}
            # Express arms in alternating order: default, other; other, default; ...
            pair = (default, not default)
            plan = [x for rep in range(s.express_reps) for x in (pair if rep % 2 == 0 else pair[::-1])]
            if n in s.ns:
                self.step(f"fan-out floor, {n} responder processes")
                with console.status(f"fan-out floor N={n}"):
                    measure = functools.partial(
                        bench_fleet.measure_floor, endpoint, n, express=default, reps=s.floor_reps,
                        warmup=s.floor_warmup,
                    )  # fmt: skip
                    floor = self.attempt(f"floor n={n}", measure)
                if floor is not None:
                    self.step(f"  floor p50 {floor['p50_ms']:.2f} ms, p99 {floor['p99_ms']:.2f} ms")
                skeleton = self.skeleton(endpoint, n, default, router_pid)
                main = self.rounds(endpoint, n, default, router_pid)
                by_n[n] = main
                entries.append(bench_report.compare(n, floor, main))
                latency.append(bench_report.round_latency(n, floor, skeleton, main))
                cpu_used.append(bench_report.cpu_entry(n, main, skeleton))
                runs[default] += [main] if main is not None else []
                plan = plan[1:]  # the round just measured is the express section's first fleet
            if n in s.express_ns:
                for express in plan:
                    got = self.rounds(endpoint, n, express)
                    runs[express] += [got] if got is not None else []
                arms[n] = runs
        if bench_mpyc.unavailable() is None:
            for n in s.mpyc_ns:
                if n not in by_n:
                    by_n[n] = self.rounds(endpoint, n, default, router_pid)
        sections = {
            "fanout_vs_round": bench_report.fanout_section(entries, default),
            "express": bench_report.express_section(arms, default, s.express_reps),
            "round_latency": latency,
            "cpu_per_round_us": cpu_used,
        }
        return sections, by_n


def run(args: argparse.Namespace) -> int:
    """Run the benchmarks, write DIR/bench.json, print the summary.

    Returns 0; 1 if a measurement failed (the others are still written) or the router did not
    start; 130 on SIGINT/SIGTERM (nothing written). Raises ConfigError on bad options.
    """
    lifecycle.setup_logging(args.log_level, node="bench")
    settings = resolve(args)
    dpcsas_settings = bench_dpcsas.resolve(args)
    lifecycle.install_signal_handlers()
    run_ = _Run(settings)
    doc: dict[str, Any] = {"bench": "mpccsas", "host": host_info(), "config": _config(settings)}
    try:
        run_.step(f"starting a router (work folder {run_.work})")
        if settings.soak:
            return _soak(run_, doc)
        with embedded_router(run_.work) as (endpoint, router):
            doc["router_endpoint"] = endpoint
            sections, rounds_by_n = run_.networked(endpoint, router.pid)
            doc.update(sections)
            s = settings
            doc["loss"] = bench_loss.measure(
                endpoint, s.loss_n, s.loss_ps, rounds=s.loss_rounds, period_s=max(PERIOD_MIN_S, 0.01 * s.loss_n),
                workdir=run_.work, log_level=s.log_level, attempt=run_.attempt, step=run_.step,
            )  # fmt: skip
            # DP-CSAS over the network against one MPC-CSAS round (nodes/bench/dpcsas_net.py)
            doc["dpcsas"] = bench_dpcsas.measure(
                endpoint, dpcsas_settings, doc, workdir=run_.work, log_level=s.log_level, attempt=run_.attempt,
                step=run_.step,
            )  # fmt: skip
        run_.step("router stopped; in-process sections")
        with console.status("MPC-CSAS vs DP-CSAS") as status:
            compare = functools.partial(
                bench_micro.mpc_vs_dpcsas, settings.mpc_ns, mpc_rounds=settings.mpc_rounds, progress=status.update
            )
            doc["mpc_vs_dpcsas"] = run_.attempt("mpc_vs_dpcsas", compare)
        if doc["mpc_vs_dpcsas"] is not None:
            bench_report.network_estimates(doc["mpc_vs_dpcsas"], doc["fanout_vs_round"])
        with console.status("fake-link rounds by zone size") as status:
            scaled = functools.partial(bench_micro.scale, settings.scale_ns, progress=status.update)
            doc["scale"] = run_.attempt("scale", scaled)
        with console.status("accuracy: M = 10..100 against 10 + a refinement of 10") as status:
            doc["accuracy"] = run_.attempt(
                "accuracy", functools.partial(bench_accuracy.measure, progress=status.update)
            )
        run_.step("bytes on the wire, per-operation costs")
        doc["bytes"] = bench_micro.share_bytes()
        doc["wire_bytes"] = bench_micro.wire_bytes()
        with console.status("per-operation costs"):
            doc["crypto_codec"] = bench_micro.crypto_codec(announce_ns=settings.ns, repeats=settings.op_repeats)
        doc["mpyc"] = run_.mpyc(rounds_by_n)
        if settings.faults:
            run_.step("faults: router restart, base station restart, a vehicle cut off (case 1)")
            with console.status("faults"):
                measure = functools.partial(bench_faults.measure, FAULTS_CONFIG, run_.work / "faults")
                doc["faults"] = run_.attempt("faults", measure)
            if doc["faults"] is not None:
                f = doc["faults"]
                run_.step(f"  router restart {f['router_restart_s']:.2f} s, base restart {f['base_restart_s']:.2f} s, "
                          f"cut link excluded after {f['partition_excluded_s'] or float('nan'):.2f} s")  # fmt: skip
    except lifecycle.Terminated:
        shutil.rmtree(run_.work, ignore_errors=True)
        console.print("interrupted: every process the bench started has been stopped; no bench.json written")
        return 130
    except (BenchError, ProcError, RouterStartError) as exc:  # no router: nothing to measure
        console.print(f"[red]bench failed:[/] {exc}")
        return 1
    doc["host"]["load_avg_end"] = list(os.getloadavg())
    doc["errors"] = run_.errors
    doc["wall_s"] = time.monotonic() - run_.t0
    doc["plots"] = bench_plots.write(doc, settings.out)
    write_json(settings.out / "bench.json", doc)
    if not run_.errors:
        shutil.rmtree(run_.work, ignore_errors=True)  # keys and logs of the fleets; kept on failure
    bench_report.summary(doc)
    console.print(f"wrote {settings.out / 'bench.json'} in {doc['wall_s']:.0f} s")
    if run_.errors:
        console.print(f"[red]{len(run_.errors)} measurements failed[/]; node logs under {run_.work}")
    return 1 if run_.errors else 0


def _soak(run_: _Run, doc: dict[str, Any]) -> int:
    s = run_.s
    if not s.soak_config.is_file():
        raise ConfigError(f"--soak-config: {s.soak_config} is not a file")
    run_.step(f"soak: {s.soak_rounds} ok rounds of {s.soak_config}, a vehicle killed every {s.soak_kill_every_s:g} s")
    with embedded_router(run_.work) as (endpoint, router):
        measure = functools.partial(
            bench_soak.soak, endpoint, router.pid, s.soak_config, rounds=s.soak_rounds, memory_at=100,
            kill_every_s=s.soak_kill_every_s, workdir=run_.work / "soak", log_level=s.log_level,
            period_s=s.soak_period_s,
        )  # fmt: skip
        doc["soak"] = run_.attempt("soak", measure)
    doc["errors"], doc["wall_s"] = run_.errors, time.monotonic() - run_.t0
    write_json(s.out / "bench.json", doc)
    got = doc["soak"]
    if got is not None:
        console.print(
            f"soak: {got['ok']} ok / {got['aborted']} aborted rounds, {got['wrong']} wrong; {got['kills']} kills, "
            f"{got['restarts']} restarts; RSS growth round {got['memory_at']} -> end: {got['rss_growth_pct']}"
        )
    console.print(f"wrote {s.out / 'bench.json'} in {doc['wall_s']:.0f} s")
    return 1 if run_.errors or (got is not None and got["wrong"]) else 0


def _config(s: Settings) -> dict[str, Any]:
    return {
        "quick": s.quick, "ns": list(s.ns), "express_ns": list(s.express_ns), "mpc_ns": list(s.mpc_ns),
        "mpyc_ns": list(s.mpyc_ns),
        "rounds": s.rounds, "warmup_rounds": s.warmup_rounds, "express_reps": s.express_reps,
        "period_s": s.period_s if s.period_s is not None else f"max({PERIOD_MIN_S}, {PERIOD_PER_VEHICLE_S} x N)",
        "floor_reps": s.floor_reps, "floor_warmup": s.floor_warmup, "mpc_rounds": s.mpc_rounds,
        "op_repeats": s.op_repeats, "scale_ns": list(s.scale_ns), "faults": s.faults,
        "loss_n": s.loss_n, "loss_p": list(s.loss_ps), "loss_rounds": s.loss_rounds,
        "round_config": "ring, M=100 on [5, 140] km/h, g(x) = 2x + 10, ring arithmetic",
    }  # fmt: skip
