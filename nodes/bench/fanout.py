"""Bare zenoh fan-out/fan-in benchmark: one ping to N client processes, N pongs back.

What one round measures (the shape of a protocol round: announce to all, every member answers):
the publisher (this process, a zenoh client) puts a ping on ``bench/ping``; each of N responder
processes (each its own zenoh client of the same router) replies once on ``bench/pong/<i>``
with BLOCK congestion control; the round time is from the put until the N-th pong is in.

Procedure, for each N:

1. open a client session; declare the pong subscriber and a liveliness subscriber on
   ``bench/ready/*``;
2. start N responders with ``subprocess`` (exec, never fork, after a session is open); each
   declares its ping subscriber and pong publisher, then the token ``bench/ready/<i>``, so a
   token seen through the router means the responder's subscription is routed;
3. wait for the N tokens; run warm-up rounds (the first pongs may race the pong publishers'
   discovery of our subscriber), then R measured rounds, one at a time;
4. stop the responders (SIGTERM, then SIGKILL) and wait for their tokens to go, so the next N
   starts from a clean router.

Without ``--connect`` it starts its own router (``python -m nodes.net.router``) on a free loopback
port. Prints one JSON document on stdout (and writes it to ``--out``). Keys: ``bench``,
``config`` (n values, reps, warmup, recv, express, router), ``host``, ``results`` (one object
per N: ``n``, ``rounds``, ``lost_rounds``, ``p50_ms``, ``p99_ms``, ``mean_ms``, ``min_ms``,
``max_ms``, ``startup_s``).

Receive paths (``--recv``), because zenoh's ``Handler.recv()`` has no timeout:

- ``queue`` (default): the subscriber's handler is a Python ``(callback, queue)`` pair; zenoh's
  thread only does ``queue.put`` (no zenoh call inside the callback) and the loop does
  ``queue.get(timeout=...)``.
- ``fifo``: a Rust ``FifoChannel`` and a blocking ``recv()``, with the round deadline enforced by
  ``SIGALRM`` (``recv()`` checks for signals, so the alarm's exception interrupts it).

Also ``python -m nodes.bench.fanout responder --connect EP --index I``: one responder (internal).
"""

from __future__ import annotations

import argparse
import contextlib
import ctypes
import json
import logging
import os
import platform
import queue
import signal
import subprocess
import sys
import tempfile
import time
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from types import FrameType
from typing import Any

import numpy as np
import zenoh

from nodes.launch.procs import embedded_router
from nodes.net import zconfig
from nodes.net.lifecycle import (
    LOG_LEVELS,
    ExitCode,
    install_signal_handlers,
    open_session,
    ready,
    run_node,
    setup_logging,
)

NODE = "bench-fanout"
PING_KEY = "bench/ping"
PONG_KEY = "bench/pong/{index}"
PONG_ALL = "bench/pong/*"
READY_KEY = "bench/ready/{index}"
READY_ALL = "bench/ready/*"
DEFAULT_NS = (6, 50, 120)
SEQ_BYTES = 8

_log = logging.getLogger(f"mpccsas.nodes.{NODE}")


@dataclass(frozen=True, slots=True)
class FanoutResult:
    """Round-time statistics for one N (milliseconds, over the rounds that completed)."""

    n: int
    rounds: int
    lost_rounds: int
    p50_ms: float
    p99_ms: float
    mean_ms: float
    min_ms: float
    max_ms: float
    startup_s: float

    def to_json(self) -> dict[str, Any]:
        """The result as a JSON-ready dict (the keys listed in the module docstring)."""
        return {
            "n": self.n,
            "rounds": self.rounds,
            "lost_rounds": self.lost_rounds,
            "p50_ms": round(self.p50_ms, 3),
            "p99_ms": round(self.p99_ms, 3),
            "mean_ms": round(self.mean_ms, 3),
            "min_ms": round(self.min_ms, 3),
            "max_ms": round(self.max_ms, 3),
            "startup_s": round(self.startup_s, 3),
        }


class BenchError(RuntimeError):
    """The benchmark could not run (responders did not come up, the router did not start)."""


class _RoundTimeout(Exception):
    """Raised by the SIGALRM handler to end a ``recv()`` that waits past the round deadline."""


# --- receiving with a deadline ------------------------------------------------------------------


class _QueueInbox:
    """Pongs through a Python (callback, queue) handler: ``get`` takes a timeout."""

    def __init__(self, session: zenoh.Session) -> None:
        self._queue: queue.SimpleQueue[zenoh.Sample] = queue.SimpleQueue()
        # The callback only enqueues: zenoh calls inside callbacks risk a deadlock.
        self._sub = session.declare_subscriber(PONG_ALL, (self._queue.put, self._queue))

    def get(self, timeout: float) -> zenoh.Sample:
        """The next pong; raises :class:`_RoundTimeout` after ``timeout`` s."""
        try:
            return self._queue.get(timeout=max(timeout, 0.0))
        except queue.Empty:
            raise _RoundTimeout from None

    def drain(self) -> None:
        """Drop pongs already received (stragglers of a timed-out round)."""
        with contextlib.suppress(queue.Empty):
            while True:
                self._queue.get_nowait()

    def undeclare(self) -> None:
        """Undeclare the subscriber (a Python-callback one would otherwise live on)."""
        _undeclare(self._sub)


class _FifoInbox:
    """Pongs through a Rust FifoChannel: blocking ``recv()``, the deadline enforced by SIGALRM."""

    def __init__(self, session: zenoh.Session) -> None:
        self._sub = session.declare_subscriber(PONG_ALL, zenoh.handlers.FifoChannel(4096))
        signal.signal(signal.SIGALRM, self._on_alarm)

    @staticmethod
    def _on_alarm(_signum: int, _frame: FrameType | None) -> None:
        raise _RoundTimeout

    def get(self, timeout: float) -> zenoh.Sample:
        """The next pong; raises :class:`_RoundTimeout` after ``timeout`` s."""
        if timeout <= 0:
            raise _RoundTimeout
        signal.setitimer(signal.ITIMER_REAL, timeout)
        try:
            sample: zenoh.Sample = self._sub.recv()
            return sample
        finally:
            signal.setitimer(signal.ITIMER_REAL, 0)

    def drain(self) -> None:
        """Drop pongs already received (stragglers of a timed-out round)."""
        while self._sub.try_recv() is not None:
            pass

    def undeclare(self) -> None:
        """Undeclare the subscriber and restore the default SIGALRM disposition."""
        _undeclare(self._sub)
        signal.signal(signal.SIGALRM, signal.SIG_DFL)


_Inbox = _QueueInbox | _FifoInbox


def _undeclare(entity: Any) -> None:
    # zenoh's stubs leave undeclare() unannotated, which mypy --strict rejects at typed call sites.
    entity.undeclare()


# --- the publisher side -------------------------------------------------------------------------


def _responder_argv(endpoint: str, index: int, express: bool) -> list[str]:
    argv = [sys.executable, "-m", "nodes.bench.fanout", "responder"]
    argv += ["--connect", endpoint, "--index", str(index), "--parent-pid", str(os.getpid())]
    return argv + (["--express"] if express else [])


def _child_env() -> dict[str, str]:
    env = dict(os.environ)
    root = str(Path(__file__).resolve().parents[2])
    env["PYTHONPATH"] = os.pathsep.join([root, *filter(None, [env.get("PYTHONPATH")])])
    return env


@contextlib.contextmanager
def _responders(endpoint: str, n: int, express: bool) -> Iterator[list[subprocess.Popen[bytes]]]:
    """Start N responders; on exit SIGTERM them all, then SIGKILL any left after 10 s.

    They stay in our process group, so whoever stops this benchmark's group stops them too.
    """
    env = _child_env()
    procs: list[subprocess.Popen[bytes]] = []
    try:
        for index in range(n):
            procs.append(
                subprocess.Popen(
                    _responder_argv(endpoint, index, express),
                    stdin=subprocess.DEVNULL,
                    stdout=subprocess.DEVNULL,
                    env=env,
                )
            )
        yield procs
    finally:
        for proc in procs:
            if proc.poll() is None:
                proc.terminate()
        deadline = time.monotonic() + 10.0
        for proc in procs:
            try:
                proc.wait(timeout=max(0.1, deadline - time.monotonic()))
            except subprocess.TimeoutExpired:
                _log.warning("responder pid %d ignored SIGTERM; killing it", proc.pid)
                proc.kill()
                proc.wait()


def _await_tokens(
    tokens: zenoh.Subscriber[queue.SimpleQueue[zenoh.Sample]],
    alive: set[str],
    want: int,
    timeout: float,
    procs: Sequence[subprocess.Popen[bytes]] = (),
) -> None:
    """Track liveliness samples into ``alive`` until it has ``want`` keys.

    Raises:
        BenchError: on timeout, or if a responder exits first.
    """
    deadline = time.monotonic() + timeout
    while len(alive) != want:
        try:
            sample = tokens.handler.get(timeout=min(1.0, max(0.0, deadline - time.monotonic())))
        except queue.Empty:
            dead = [p.pid for p in procs if p.poll() is not None]
            if dead:
                raise BenchError(f"responders exited early: pids {dead}") from None
            if time.monotonic() >= deadline:
                raise BenchError(f"{len(alive)} of {want} expected responder tokens after {timeout:.0f} s") from None
            continue
        if sample.kind == zenoh.SampleKind.PUT:
            alive.add(str(sample.key_expr))
        else:
            alive.discard(str(sample.key_expr))


def _round(pub: zenoh.Publisher, inbox: _Inbox, seq: int, n: int, timeout: float) -> float | None:
    """One ping and its N pongs: the round time in seconds, or None if it timed out."""
    payload = seq.to_bytes(SEQ_BYTES, "little")
    seen: set[str] = set()
    start = time.perf_counter()
    deadline = start + timeout
    pub.put(payload)
    try:
        while len(seen) < n:
            sample = inbox.get(deadline - time.perf_counter())
            if sample.payload.to_bytes() == payload:  # pongs of an earlier, timed-out round: skip
                seen.add(str(sample.key_expr))
    except _RoundTimeout:
        _log.warning("round %d: %d of %d pongs within %.1f s", seq, len(seen), n, timeout)
        return None
    return time.perf_counter() - start


def measure(
    session: zenoh.Session,
    endpoint: str,
    n: int,
    *,
    reps: int,
    warmup: int,
    recv: str = "queue",
    express: bool = False,
    round_timeout: float = 5.0,
    startup_timeout: float = 120.0,
) -> FanoutResult:
    """Run the benchmark for one N over ``session`` (a client of the router at ``endpoint``).

    Raises:
        BenchError: if the responders do not come up, or no warm-up round completes.
        ValueError: on a non-positive n or reps, or an unknown ``recv``.
    """
    if n < 1 or reps < 1 or warmup < 0:
        raise ValueError(f"need n >= 1, reps >= 1, warmup >= 0; got {n}, {reps}, {warmup}")
    if recv not in ("queue", "fifo"):
        raise ValueError(f"recv must be 'queue' or 'fifo', got {recv!r}")
    inbox: _Inbox = _QueueInbox(session) if recv == "queue" else _FifoInbox(session)
    token_queue: queue.SimpleQueue[zenoh.Sample] = queue.SimpleQueue()
    tokens = session.liveliness().declare_subscriber(READY_ALL, (token_queue.put, token_queue), history=True)
    pub = session.declare_publisher(PING_KEY, congestion_control=zenoh.CongestionControl.BLOCK, express=express)
    alive: set[str] = set()
    try:
        with _responders(endpoint, n, express) as procs:
            started = time.perf_counter()
            _await_tokens(tokens, alive, n, startup_timeout, procs)
            startup_s = time.perf_counter() - started
            _log.info("n=%d: responders ready in %.1f s", n, startup_s)
            times, lost = _run_rounds(pub, inbox, n, reps, warmup, round_timeout)
        # The next N must start from a router that has forgotten these responders.
        _await_tokens(tokens, alive, 0, 30.0)
    finally:
        # Python-callback subscribers run in the background until undeclared explicitly.
        inbox.undeclare()
        _undeclare(tokens)
        _undeclare(pub)
    if not times:
        raise BenchError(f"n={n}: every measured round timed out")
    ms = np.asarray(times) * 1e3
    return FanoutResult(
        n=n,
        rounds=len(times),
        lost_rounds=lost,
        p50_ms=float(np.percentile(ms, 50)),
        p99_ms=float(np.percentile(ms, 99)),
        mean_ms=float(ms.mean()),
        min_ms=float(ms.min()),
        max_ms=float(ms.max()),
        startup_s=startup_s,
    )


def _run_rounds(
    pub: zenoh.Publisher, inbox: _Inbox, n: int, reps: int, warmup: int, round_timeout: float
) -> tuple[list[float], int]:
    """Warm up, then ``reps`` measured rounds: (round times in s, number of timed-out rounds).

    Raises:
        BenchError: if none of 10 first attempts completes.
    """
    seq = 0
    # Until one round completes (a pong publisher may not have discovered our subscriber yet
    # when its token arrives), then the requested warm-up rounds.
    for _ in range(10):
        seq += 1
        if _round(pub, inbox, seq, n, round_timeout) is not None:
            break
        inbox.drain()
    else:
        raise BenchError(f"n={n}: no complete round in 10 warm-up attempts")
    for _ in range(warmup):
        seq += 1
        if _round(pub, inbox, seq, n, round_timeout) is None:
            inbox.drain()
    times: list[float] = []
    lost = 0
    for _ in range(reps):
        seq += 1
        elapsed = _round(pub, inbox, seq, n, round_timeout)
        if elapsed is None:
            lost += 1
            inbox.drain()
        else:
            times.append(elapsed)
    return times, lost


def run_bench(
    ns: Sequence[int] = DEFAULT_NS,
    *,
    reps: int = 200,
    warmup: int = 20,
    connect: str | None = None,
    recv: str = "queue",
    express: bool = False,
    round_timeout: float = 5.0,
) -> dict[str, Any]:
    """Run the benchmark for every N in ``ns`` and return the JSON document.

    Uses the router at ``connect``, or starts one of its own when ``connect`` is None.

    Raises:
        BenchError, ValueError: as :func:`measure`.
        CannotConnectError: if the router cannot be reached.
        ConfigError: if ``connect`` is not a valid endpoint.
    """
    with contextlib.ExitStack() as stack:
        if connect is None:
            logs = Path(stack.enter_context(tempfile.TemporaryDirectory(prefix="mpccsas-fanout-")))
            connect, _router = stack.enter_context(embedded_router(logs))
        endpoint = connect
        config = zconfig.build_config(zconfig.client_options([endpoint]))
        session = stack.enter_context(open_session(config))
        results = [
            measure(
                session,
                endpoint,
                n,
                reps=reps,
                warmup=warmup,
                recv=recv,
                express=express,
                round_timeout=round_timeout,
            ).to_json()
            for n in ns
        ]
    return {
        "bench": "fanout",
        "config": {
            "ns": list(ns),
            "reps": reps,
            "warmup": warmup,
            "recv": recv,
            "express": express,
            "congestion_control": "BLOCK",
            "router": "external" if connect is not None else "embedded",
        },
        "host": {
            "cpus": os.cpu_count(),
            "python": platform.python_version(),
            "platform": platform.platform(),
        },
        "results": results,
    }


# --- the responder ------------------------------------------------------------------------------


def _die_with_parent(parent_pid: int) -> None:
    """Ask Linux to SIGTERM us when the benchmark dies, so no responder outlives it."""
    pr_set_pdeathsig = 1
    with contextlib.suppress(OSError, AttributeError):
        libc = ctypes.CDLL(None, use_errno=True)
        libc.prctl(pr_set_pdeathsig, signal.SIGTERM)
    if os.getppid() != parent_pid:  # the parent died before prctl took effect
        raise SystemExit(ExitCode.OK)


def _respond(args: argparse.Namespace) -> int:
    if args.parent_pid is not None:
        _die_with_parent(args.parent_pid)
    config = zconfig.build_config(zconfig.client_options(args.connect))
    install_signal_handlers()
    with open_session(config) as session:
        pings = session.declare_subscriber(PING_KEY, zenoh.handlers.FifoChannel(1024))
        pong = session.declare_publisher(
            PONG_KEY.format(index=args.index),
            congestion_control=zenoh.CongestionControl.BLOCK,
            express=args.express,
        )
        # Last, so that a token seen by the benchmark implies our subscription is routed; held in
        # a local because a dropped token is undeclared at once.
        _token = session.liveliness().declare_token(READY_KEY.format(index=args.index))
        ready("bench-responder", index=args.index)
        for ping in pings:  # recv() in a loop; a stop signal raises out of it
            pong.put(ping.payload.to_bytes())
    return ExitCode.OK


# --- command line -------------------------------------------------------------------------------


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Add the benchmark's options to ``parser`` (a top-level parser or a subcommand's)."""
    parser.add_argument("--n", type=int, nargs="+", default=list(DEFAULT_NS), help="responder counts to measure")
    parser.add_argument("--reps", type=int, default=200, help="measured rounds per N")
    parser.add_argument("--warmup", type=int, default=20, help="unmeasured rounds per N")
    parser.add_argument(
        "--connect",
        metavar="ENDPOINT",
        help="use the router at ENDPOINT (default: start one on a free loopback port)",
    )
    parser.add_argument("--recv", choices=("queue", "fifo"), default="queue")
    parser.add_argument("--express", action="store_true", help="send without batching")
    parser.add_argument("--round-timeout", type=float, default=5.0, metavar="S")
    parser.add_argument("--out", type=Path, help="also write the JSON document to this file")
    parser.add_argument("--log-level", default="INFO", type=str.upper, choices=LOG_LEVELS)


def run(args: argparse.Namespace) -> int:
    """Run the benchmark with parsed ``args``; print the JSON document; return the exit code."""
    log = setup_logging(args.log_level, node=NODE)

    def body() -> int:
        if args.connect is not None:
            zconfig.validate_endpoint(args.connect, field="--connect")
        install_signal_handlers()
        document = run_bench(
            args.n,
            reps=args.reps,
            warmup=args.warmup,
            connect=args.connect,
            recv=args.recv,
            express=args.express,
            round_timeout=args.round_timeout,
        )
        text = json.dumps(document, indent=2)
        if args.out is not None:
            args.out.parent.mkdir(parents=True, exist_ok=True)
            args.out.write_text(text + "\n")
        print(text, flush=True)
        return ExitCode.OK

    return run_node(body, log=log)


def _responder_main(argv: Sequence[str]) -> int:
    parser = argparse.ArgumentParser(prog="python -m nodes.bench.fanout responder")
    parser.add_argument("--connect", action="append", required=True, metavar="ENDPOINT")
    parser.add_argument("--index", type=int, required=True)
    parser.add_argument("--parent-pid", type=int)
    parser.add_argument("--express", action="store_true")
    args = parser.parse_args(argv)
    log = setup_logging("WARNING", node=f"bench-responder-{args.index}")
    return run_node(lambda: _respond(args), log=log)


def main(argv: Sequence[str] | None = None) -> int:
    """``python -m nodes.bench.fanout [options]`` (or ``responder ...``); return the exit code."""
    args = list(sys.argv[1:] if argv is None else argv)
    if args[:1] == ["responder"]:
        return _responder_main(args[1:])
    parser = argparse.ArgumentParser(prog="mpccsas bench fanout", description=__doc__.split("\n")[0])
    add_arguments(parser)
    return run(parser.parse_args(args))


if __name__ == "__main__":
    sys.exit(main())
