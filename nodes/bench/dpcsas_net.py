"""bench.json ``dpcsas``: the DP-CSAS baseline over the network against one MPC-CSAS round.

For each N (default 6 and 120; ``--quick``: 6) a fleet of real processes on the bench's router
(nodes/launch/dpcsas_fleet.py: one ``dpcsas-vehicle`` per vehicle, one ``dpcsas-base``; N
Table I vehicles cycling R004..R019 on a ring, as the other fleet sections) runs DP-CSAS once
per step size (default 0.9, 0.5 and 0.25 of the bound; ``--quick``: 0.9), each until every
vehicle's speed is within 0.5 km/h of the true optimum. Every iteration is a network exchange
(per vehicle a speed to the vehicle that hears it and a derivative to the base; one sum back).
A run that needs longer than ``--dpcsas-max-wall`` stops there: ``converged`` is then false,
``iterations`` is what it did, and ``projected_wall_s`` is the in-process iteration count of
the same run (``in_process_iterations``) at the run's mean iteration time.

Keys: ``{"6": [{mu, mu_fraction, iterations, wall_s, messages, converged, ...}], "120": [...],
"speedup", "mpc_round", ...}``. ``speedup`` = the DP-CSAS wall time at N=6, mu 0.9, over one
MPC-CSAS round's at N=6: the round's p50 from this run's ``fanout_vs_round`` if it has N=6,
otherwise a fleet of 6 measured here, right after (``mpc_round.source`` says which). A capped
run makes ``speedup`` a lower bound (``speedup_lower_bound``); ``speedup_projected`` uses its
``projected_wall_s`` instead (the same as ``speedup`` for a run that converged).
"""

from __future__ import annotations

import argparse
import functools
import math
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from mpccsas.errors import ConfigError
from nodes.bench import fleet as bench_fleet
from nodes.bench.fanout import BenchError
from nodes.launch import dpcsas_fleet
from nodes.net.runtime import express_from_env
from nodes.net.zone_config import load as load_zone

SPEEDUP_N = 6
SPEEDUP_MU = 0.9
MPC_ROUNDS = 5
MPC_WARMUP = 2
MPC_PERIOD_S = 0.2

# name: (default, --quick default)
_DEFAULTS: dict[str, tuple[Any, Any]] = {
    "dpcsas_n": ((6, 120), (6,)),
    "dpcsas_mu": ((0.9, 0.5, 0.25), (0.9,)),
    "dpcsas_max_wall": (60.0, 30.0),
}


@dataclass(frozen=True, slots=True)
class Settings:
    ns: tuple[int, ...]
    mu_fractions: tuple[float, ...]
    max_wall_s: float
    band_kmh: float = dpcsas_fleet.BAND_KMH


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--dpcsas-n", type=int, nargs="+", help="fleet sizes of the DP-CSAS section (6 120)")
    parser.add_argument("--dpcsas-mu", type=float, nargs="+",
                        help="its step sizes, as fractions of the bound (0.9 0.5 0.25; --quick 0.9)")  # fmt: skip
    parser.add_argument("--dpcsas-max-wall", type=float,
                        help="wall-time cap of one DP-CSAS run, s (60; --quick 30): a longer run stops "
                        "unconverged")  # fmt: skip


def resolve(args: argparse.Namespace) -> Settings:
    """The section's settings (``--quick`` defaults where unset). Raises ConfigError."""
    pick = 1 if getattr(args, "quick", False) else 0
    v = {k: getattr(args, k) if getattr(args, k, None) is not None else d[pick] for k, d in _DEFAULTS.items()}
    if any(n < 3 for n in v["dpcsas_n"]):
        raise ConfigError(f"--dpcsas-n: fleet sizes must be >= 3, got {v['dpcsas_n']}")
    if any(not 0.0 < f < 1.0 for f in v["dpcsas_mu"]):
        raise ConfigError(f"--dpcsas-mu: fractions of the bound must be in (0, 1), got {v['dpcsas_mu']}")
    if not (math.isfinite(v["dpcsas_max_wall"]) and v["dpcsas_max_wall"] > 0):
        raise ConfigError(f"--dpcsas-max-wall: must be > 0, got {v['dpcsas_max_wall']}")
    return Settings(tuple(v["dpcsas_n"]), tuple(v["dpcsas_mu"]), float(v["dpcsas_max_wall"]))


def _entry(run: dict[str, Any]) -> dict[str, Any]:
    keep = ("mu", "mu_fraction", "iterations", "wall_s", "messages", "converged", "stop_reason",
            "in_process_iterations", "messages_per_iteration", "deliveries", "iteration_ms_p50",
            "iteration_ms_p99", "final_speed_kmh", "max_error_kmh")  # fmt: skip
    entry = {k: run[k] for k in keep}
    mean_s = run["wall_s"] / max(run["iterations"], 1)
    needed = run["in_process_iterations"]
    entry["projected_wall_s"] = run["wall_s"] if run["converged"] else (None if needed is None else needed * mean_s)
    return entry


def fleet_runs(
    endpoint: str, n: int, s: Settings, *, workdir: Path, log_level: str, step: Callable[[str], None]
) -> dict[str, Any]:
    """One fleet of N, one run per step size; ``{"runs": [entries], "startup_s", "rejected", ...}``.

    Raises:
        BenchError: a node did not start, a run did not end in time, or a node rejected frames
            (a clean run rejects none).
    """
    workdir.mkdir(parents=True, exist_ok=True)
    config = workdir / "zone.toml"
    config.write_text(bench_fleet.zone_toml(f"dpcsas-n{n}", n, 1.0))
    zone = load_zone(config)
    plan = dpcsas_fleet.make_plan(zone)
    doc = dpcsas_fleet.run_fleet(
        plan, zone, config, [endpoint], workdir, list(s.mu_fractions), band_kmh=s.band_kmh,
        max_wall_s=s.max_wall_s, log_level=log_level, progress=False,
    )  # fmt: skip
    if doc["error"]:
        raise BenchError(f"dpcsas fleet of {n}: {doc['error']}")
    if doc["rejected"]:
        raise BenchError(f"dpcsas fleet of {n}: frames rejected in a clean run: {doc['rejected']}")
    entries = [_entry(r) for r in doc["runs"]]
    for e in entries:
        how = "converged" if e["converged"] else f"{e['stop_reason']}, in one process {e['in_process_iterations']}"
        step(f"  mu {e['mu_fraction']} x bound: {e['iterations']} iterations ({how}) in {e['wall_s']:.2f} s, "
             f"{e['messages']} messages, iteration p50 {e['iteration_ms_p50']:.2f} ms")  # fmt: skip
    return {"runs": entries, "startup_s": doc["start_s"], "optimum_kmh": plan.optimum_kmh}


def mpc_round(
    doc: dict[str, Any], endpoint: str, *, workdir: Path, log_level: str, attempt: Callable[..., Any]
) -> dict[str, Any] | None:
    """One MPC-CSAS round at N=6: this run's ``fanout_vs_round`` p50, else a small fleet of 6."""
    for entry in (doc.get("fanout_vs_round") or {}).get("results", []):
        if entry.get("n") == SPEEDUP_N and entry.get("round") is not None:
            rnd = entry["round"]
            return {"n": SPEEDUP_N, "wall_s": rnd["p50_ms"] / 1e3, "source": "fanout_vs_round", "rounds": rnd["rounds"]}
    measure = functools.partial(
        bench_fleet.measure_rounds, endpoint, SPEEDUP_N, express=express_from_env(), rounds=MPC_ROUNDS,
        warmup=MPC_WARMUP, period_s=MPC_PERIOD_S, workdir=workdir / "mpc-n6", log_level=log_level,
    )  # fmt: skip
    got = attempt("dpcsas: MPC-CSAS round n=6", measure)
    if got is None:
        return None
    return {"n": SPEEDUP_N, "wall_s": got["p50_ms"] / 1e3, "source": "measured", "rounds": got["rounds"]}


def measure(
    endpoint: str,
    s: Settings,
    doc: dict[str, Any],
    *,
    workdir: Path,
    log_level: str,
    attempt: Callable[..., Any],
    step: Callable[[str], None],
) -> dict[str, Any]:
    """The ``dpcsas`` section (see the module doc); a failed N is ``null`` and in the errors."""
    section: dict[str, Any] = {"band_kmh": s.band_kmh, "max_wall_s": s.max_wall_s, "mu_fractions": list(s.mu_fractions)}
    extra: dict[str, Any] = {}
    for n in s.ns:
        step(f"DP-CSAS over the network, {n} vehicle processes, mu {' '.join(map(str, s.mu_fractions))} x bound")
        measure_n = functools.partial(fleet_runs, endpoint, n, s, workdir=workdir / f"dpcsas-n{n}",
                                      log_level=log_level, step=step)  # fmt: skip
        got = attempt(f"dpcsas n={n}", measure_n)
        section[str(n)] = None if got is None else got["runs"]
        if got is not None:
            extra[str(n)] = {"startup_s": got["startup_s"], "optimum_kmh": got["optimum_kmh"]}
    section["fleets"] = extra
    section["mpc_round"] = mpc_round(doc, endpoint, workdir=workdir, log_level=log_level, attempt=attempt)
    base = next((r for r in section.get(str(SPEEDUP_N)) or [] if r["mu_fraction"] == SPEEDUP_MU), None)
    mpc = section["mpc_round"]
    section["speedup"] = None if base is None or mpc is None else base["wall_s"] / mpc["wall_s"]
    section["speedup_lower_bound"] = base is not None and not base["converged"]
    projected = None if base is None else base["projected_wall_s"]
    section["speedup_projected"] = None if projected is None or mpc is None else projected / mpc["wall_s"]
    if base is not None and mpc is not None:
        step(f"  DP-CSAS at N={SPEEDUP_N}, mu {SPEEDUP_MU}: {base['wall_s']:.2f} s vs one MPC-CSAS round "
             f"{mpc['wall_s'] * 1e3:.1f} ms: {section['speedup']:.0f}x")  # fmt: skip
    return section
