"""The networked measurements of ``mpccsas bench``: a router of its own, the bare zenoh fan-out
floor and the protocol round latency of a static fleet of real processes.

- :func:`nodes.launch.procs.embedded_router` starts ``python -m nodes.cli router`` on a free loopback port (a new
  port if the one picked was taken meanwhile) and stops it on exit, however the block ends.
- :func:`measure_floor` runs :func:`nodes.bench.fanout.measure`: one put to N responder
  processes, N replies back (its responders share our process group and die with us).
- :func:`measure_rounds` writes a zone TOML for N Table I vehicles on a ring, starts the base
  station, the dummy and N vehicle processes with :class:`nodes.launch.fleet.Fleet`, observes rounds
  with :class:`nodes.roles.observer.Observer` and stops every process in a ``finally``.

A round's latency is :meth:`nodes.launch.fleet.Fleet.record`'s: from the base station's announce put
until the last member received the result (both wall clocks of this host). ``decide_ms`` stops
at the base station's decision instead.
"""

from __future__ import annotations

import itertools
import logging
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from mpccsas.experiments import PAPER_TYPES
from nodes.bench import cpu as bench_cpu
from nodes.bench import fanout as bench_fanout
from nodes.bench.fanout import BenchError
from nodes.launch.fleet import BASE_ID, DUMMY_ID, Fleet, RoundsTimeout, matches_oracle, record_finished
from nodes.launch.procs import ProcError
from nodes.net import zconfig
from nodes.net.lifecycle import open_session
from nodes.net.runtime import EXPRESS_ENV, NodeRuntime
from nodes.net.zone_config import load as load_zone
from nodes.roles.observer import Observer, RoundView

ROUND_TIMEOUT_S = 5.0
"""The zone's round deadline: generous, a round that needs it is an outlier anyway."""
ROUTER = "router"

_log = logging.getLogger("mpccsas.nodes.bench")


def stats_ms(samples_ms: Sequence[float]) -> dict[str, float]:
    """p50, p99, mean, min and max of ``samples_ms`` (ValueError if empty)."""
    if not samples_ms:
        raise ValueError("no samples")
    a = np.asarray(samples_ms, dtype=np.float64)
    return {
        "p50_ms": float(np.percentile(a, 50)),
        "p99_ms": float(np.percentile(a, 99)),
        "mean_ms": float(a.mean()),
        "min_ms": float(a.min()),
        "max_ms": float(a.max()),
    }


def measure_floor(endpoint: str, n: int, *, express: bool, reps: int, warmup: int) -> dict[str, Any]:
    """The bare fan-out/fan-in floor at N over a session of our own (``bench_fanout`` keys).

    Raises:
        BenchError: responders did not come up or no round completed.
    """
    config = zconfig.build_config(zconfig.client_options([endpoint]))
    with open_session(config) as session:
        result = bench_fanout.measure(session, endpoint, n, reps=reps, warmup=warmup, express=express)
    return {**result.to_json(), "express": express}


def zone_id(n: int, express: bool) -> str:
    """The zone id of the bench's fleet of N (the skeleton of that fleet uses the same: ids are
    inside the frames, so its sizes are the same only with the same id)."""
    return f"bench-n{n}-{'express' if express else 'batched'}"


def zone_toml(zone_id: str, n: int, period_s: float, *, mask: str = "affine", out_degree: int = 0) -> str:
    """A zone of N Table I vehicles cycling R004..R019, M=100 on [5, 140]: a ring with the
    paper's g(x) = 2x + 10 (``mask`` affine), or with ``mask`` group a random graph of
    ``out_degree`` shares per vehicle (``out_degree`` 0: a ring)."""
    affine = mask == "affine"
    per_type = [n // len(PAPER_TYPES) + (1 if i < n % len(PAPER_TYPES) else 0) for i in range(len(PAPER_TYPES))]
    lines = [
        f"# written by mpccsas bench: {n} vehicles",
        "[zone]",
        f'id = "{zone_id}"',
        f"period_s = {period_s!r}",
        f"timeout_s = {ROUND_TIMEOUT_S!r}",
        "",
        "[round]",
        "m = 100",
        "lo_kmh = 5.0",
        "hi_kmh = 140.0",
        'arithmetic = "ring"',
        f'mask = "{mask}"',
        *(["mapping = [2.0, 10.0]"] if affine else []),
        "frac_bits = 16",
        "",
        "[graph]",
        *(['topology = "random-out"', f"out_degree = {out_degree}"] if out_degree else ['topology = "ring"']),
        "",
        "[policy]",
        f'masks = ["{mask}"]',
        f"min_members = {min(n, 3)}",
    ]
    for model, count in zip(PAPER_TYPES, per_type, strict=True):
        if count:
            lines += ["", "[[fleet]]", f'model = "{model}"', f"count = {count}"]
    return "\n".join(lines) + "\n"


def measure_rounds(
    endpoint: str,
    n: int,
    *,
    express: bool,
    rounds: int,
    warmup: int,
    period_s: float,
    workdir: Path,
    log_level: str = "WARNING",
    v2v_loss: float = 0.0,
    zone_text: str | None = None,
    router_pid: int | None = None,
) -> dict[str, Any]:
    """Round latency of a static fleet of N vehicle processes with the publishers' express flag.

    The first ``warmup`` ok rounds (certificate fetches, first-contact key agreement) are left
    out. Keys: ``n``, ``express``, ``rounds``, ``aborted_rounds``, ``wrong_rounds`` (advice not
    equal to the grid oracle: must be 0), ``overlapped_rounds`` (see :func:`_overlapped`), the
    round-latency stats (``p50_ms`` ...) and ``samples_ms``, ``decide`` (stats to the base
    station's decision), ``startup_s`` (processes ready), ``wire_bytes_per_share`` (as the
    observer saw them), ``advised_speed_kmh``, ``period_s``, ``wall_s`` and ``v2v`` (the
    nodes' radio counters: frames lost to ``v2v_loss``, nacks, resends) and ``cpu_per_round_us``
    (CPU time, user + system, per measured ok round, of one vehicle process (the mean over
    them), the base station and, with ``router_pid``, the router; read when the warm-up rounds
    are over and when the last round is, so the idle time between rounds is in it).
    ``zone_text``: the zone TOML (default :func:`zone_toml` of N).

    Raises:
        BenchError: if a node does not start or the rounds do not complete in time.
    """
    workdir.mkdir(parents=True, exist_ok=True)
    config_path = workdir / "zone.toml"
    config_path.write_text(zone_text if zone_text is not None else zone_toml(zone_id(n, express), n, period_s))
    zone = load_zone(config_path)
    env = {EXPRESS_ENV: "1" if express else "0"}
    fleet = Fleet(zone, config_path, [endpoint], workdir, period_s, log_level, env=env, v2v_loss=v2v_loss)
    timeout = 120.0 + (rounds + warmup) * (period_s + ROUND_TIMEOUT_S)
    t0 = time.monotonic()
    try:
        with open_session(zconfig.build_config(zconfig.client_options([endpoint]))) as session:
            rt = NodeRuntime(session, zone.zone, fleet.observer_keys(), _log, express=express)
            observer = Observer(rt, BASE_ID)
            fleet.start_services(min_members=n)
            fleet.start_vehicles(zone.vehicle_ids())
            startup_s = time.monotonic() - t0
            pids = {name: proc.pid for name, proc in fleet.procs.items() if name != DUMMY_ID}
            if router_pid is not None:
                pids[ROUTER] = router_pid
            records, cpu_used = _collect_measured(fleet, observer, warmup, rounds, timeout, pids)
            fleet.stop()  # before the session closes, as `mpccsas fleet` does
    except (ProcError, TimeoutError) as exc:
        raise BenchError(f"fleet of {n}: {exc}") from exc
    finally:
        fleet.stop()
    ok = [r for r in records if r["status"] == "ok"][warmup:]
    views = observer.rounds
    decide = []
    for r in ok:
        report = views[r["round"]].report
        assert report is not None  # collect only returns reported rounds
        decide.append((report["t_end"] - report["t_announce"]) * 1e3)
    share_msgs = sum(r["messages"]["shares"] for r in ok)
    v2v: dict[str, int] = {}
    for stats in fleet.node_stats().values():
        for key, count in stats.get("traffic", {}).items():
            v2v[key] = v2v.get(key, 0) + count
    return {
        "n": n,
        "express": express,
        "rounds": len(ok),
        "aborted_rounds": sum(1 for r in records if r["status"] != "ok"),
        "wrong_rounds": sum(1 for r in ok if not matches_oracle(r)),
        "overlapped_rounds": _overlapped(views, [r["round"] for r in ok]),
        **stats_ms([r["latency_ms"] for r in ok]),
        "decide": stats_ms(decide),
        "samples_ms": [round(r["latency_ms"], 3) for r in ok],
        "startup_s": startup_s,
        "wire_bytes_per_share": sum(r["bytes"]["shares"] for r in ok) / share_msgs if share_msgs else None,
        "advised_speed_kmh": ok[-1]["advised_speed_kmh"],
        "period_s": period_s,
        "wall_s": time.monotonic() - t0,
        "v2v": dict(sorted(v2v.items())),
        "cpu_per_round_us": {
            "vehicle": bench_cpu.mean([v for name, v in cpu_used.items() if name not in (BASE_ID, ROUTER)]),
            "base": cpu_used.get(BASE_ID),
            "router": cpu_used.get(ROUTER),
        },
    }


def _collect_measured(
    fleet: Fleet, observer: Observer, warmup: int, rounds: int, timeout: float, pids: dict[str, int]
) -> tuple[list[dict[str, Any]], dict[str, float | None]]:
    """:func:`nodes.launch.fleet.collect` for ``warmup + rounds`` ok rounds, also reading the
    CPU time of ``pids`` when the warm-up is over and when the last round is: (the records, CPU
    microseconds per measured ok round by name).

    Raises:
        RoundsTimeout: not enough ok rounds within ``timeout``.
    """
    done: dict[int, dict[str, Any]] = {}
    deadline = time.monotonic() + timeout
    before: dict[str, float | None] | None = None
    ok_before = 0
    while True:
        ok = sum(1 for r in done.values() if r["status"] == "ok")
        if before is None and ok >= warmup:
            before = bench_cpu.snapshot(pids)
            ok_before = ok
        if ok >= warmup + rounds:
            break
        if time.monotonic() > deadline:
            raise RoundsTimeout(f"only {ok} of {warmup + rounds} ok rounds within {timeout:.0f} s",
                                [done[r] for r in sorted(done)])  # fmt: skip
        fleet.watch()
        observer.poll(0.05)
        record_finished(fleet, observer, done)
    assert before is not None  # taken at the latest when the loop's condition to end held
    used = bench_cpu.per_round_us(before, bench_cpu.snapshot(pids), ok - ok_before)
    last = sorted(r for r, rec in done.items() if rec["status"] == "ok")[warmup + rounds - 1]
    return [done[r] for r in sorted(done) if r <= last], used


def _overlapped(views: dict[int, RoundView], round_ids: Sequence[int]) -> int:
    """How many of these rounds had a member still waiting for its result when the base
    announced the next round (the period was shorter than the round: the figures then include
    queueing behind the next round)."""
    count = 0
    ordered = sorted(views)
    after = dict(itertools.pairwise(ordered))  # round ids follow the clock: the next id, not id + 1
    for rid in round_ids:
        this, following = views.get(rid), views.get(after.get(rid, -1))
        if this is None or following is None or following.report is None or not this.advice:
            continue
        if max(a["t"] for a in this.advice.values()) > following.report["t_announce"]:
            count += 1
    return count
