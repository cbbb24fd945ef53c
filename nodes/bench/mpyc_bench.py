"""The ``mpyc`` section of ``mpccsas bench``: what a general-purpose MPC framework takes for the
same advice.

MPyC (Shamir secret sharing, honest majority, threshold (N-1)//2) computes the secure sum of N
private cost vectors (M=100) and the secure arg-min of the sum, one OS process per party over
localhost TCP (MPyC's own party launch: ``-M N -I i -B PORT``; party i listens on PORT+i and
connects to localhost; :mod:`nodes.bench.mpyc_party`). The vectors are the MPC-CSAS round's:
the bench fleet's Table I vehicles (:func:`nodes.bench.micro.paper_vehicles`) on the speed grid
5..140 km/h, fixed point with the round's 16 fractional bits, as secure integers of the bit
length that the round's public ``cost_bound`` needs for N parties (what
:func:`mpccsas.ring.check_capacity` proves for the ring). PRSS (pseudorandom secret sharing)
is off: it costs C(N, t) PRF evaluations per random share (infeasible at N=40) and, measured
here, it was 2.7-5.7x slower at 3, 6 and 10 parties.

What is timed (``wall_s``): from the moment every party is connected to every other one (the
latest ``t_connected``, after :meth:`mpc.start`) to the moment every party holds the opened
arg-min (the latest ``t_output``). Interpreter start-up, imports and the TCP connection set-up
are left out. ``correct``: MPyC's arg-min equals the plaintext arg-min of the same integers.
"""

from __future__ import annotations

import contextlib
import importlib.metadata
import importlib.util
import json
import math
import random
import socket
import sys
import time
from collections.abc import Iterator, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from mpccsas.basestation import RoundParams
from nodes.bench.fanout import BenchError
from nodes.bench.micro import paper_vehicles
from nodes.launch.procs import Proc, ProcError, spawn

PARTY_MODULE = "nodes.bench.mpyc_party"
M = 100
PORT_RANGE = (20000, 60000)
PORT_TRIES = 50
INSTALL_HINT = "pip install -e '.[bench]'"


def unavailable() -> str | None:
    """Why MPyC cannot run here (None if it can). MPyC reads ``sys.argv`` when it is imported,
    so this process only looks it up; the parties import it."""
    if importlib.util.find_spec("mpyc") is None:
        return f"mpyc is not installed ({INSTALL_HINT})"
    return None


def version() -> str | None:
    try:
        return importlib.metadata.version("mpyc")
    except importlib.metadata.PackageNotFoundError:
        return None


def job(n: int, params: RoundParams | None = None) -> dict[str, Any]:
    """The parties' inputs for N: ``vectors`` (each vehicle's cost on the grid, fixed point),
    ``bits`` (the secure integers' bit length), ``plain_index`` (the plaintext arg-min, first
    occurrence as MPyC's), the grid's speeds and the models.

    Raises:
        ValueError: ``n < 2``.
    """
    params = params or RoundParams()
    grid = params.grid
    fleet = paper_vehicles(n)
    scale = 2**params.frac_bits
    vectors = [
        [round(float(x) * scale) for x in np.asarray(model(grid.speeds()), dtype=np.float64)] for _, model in fleet
    ]
    # Signed secure integers whose range holds any sum of N costs within the public bound.
    bits = math.ceil(n * params.cost_bound * scale).bit_length() + 1
    total = np.sum(np.asarray(vectors, dtype=object), axis=0)
    return {
        "vectors": vectors,
        "bits": bits,
        "plain_index": int(np.argmin(total)),
        "speeds_kmh": [float(s) for s in grid.speeds()],
        "models": [vid for vid, _ in fleet],
    }


def _free_base_port(n: int) -> int:
    """A port p with p .. p+n-1 all free a moment ago (MPyC binds every interface's port p+i)."""
    for _ in range(PORT_TRIES):
        base = random.randrange(PORT_RANGE[0], PORT_RANGE[1] - n)
        with contextlib.ExitStack() as stack:
            try:
                for port in range(base, base + n):
                    sock = stack.enter_context(socket.socket(socket.AF_INET, socket.SOCK_STREAM))
                    sock.bind(("", port))
            except OSError:
                continue
            return base
    raise BenchError(f"no {n} consecutive free ports after {PORT_TRIES} tries")


@contextlib.contextmanager
def _parties(n: int, job_path: Path, workdir: Path) -> Iterator[list[Proc]]:
    """Start the N party processes (each in its own process group); stop them all on exit."""
    base = _free_base_port(n)
    procs: list[Proc] = []
    try:
        for i in range(n):
            argv = [sys.executable, "-m", PARTY_MODULE, "-M", str(n), "-I", str(i), "-B", str(base), "--no-log",
                    "--no-prss", "--party-job", str(job_path)]  # fmt: skip
            procs.append(spawn(argv, f"mpyc-{n}-{i}", stderr_path=workdir / f"party-{i}.log"))
        yield procs
    finally:
        for proc in procs:
            proc.terminate()
        for proc in procs:
            proc.stop(timeout=5.0)


def measure(n: int, workdir: Path, *, timeout_s: float = 600.0) -> dict[str, Any]:
    """One secure advice by N MPyC parties (keys: see :func:`entry`).

    Raises:
        BenchError: a party failed or the advice did not come within ``timeout_s``.
    """
    workdir.mkdir(parents=True, exist_ok=True)
    inputs = job(n)
    job_path = workdir / f"job-{n}.json"
    job_path.write_text(json.dumps({"vectors": inputs["vectors"], "bits": inputs["bits"]}))
    t0 = time.monotonic()
    try:
        with _parties(n, job_path, workdir) as procs:
            deadline = time.monotonic() + timeout_s
            events = [p.wait_event("mpyc", max(1.0, deadline - time.monotonic())) for p in procs]
    except ProcError as exc:
        raise BenchError(f"mpyc N={n}: {str(exc).splitlines()[0]}") from exc
    return entry(n, inputs, events, time.monotonic() - t0)


def entry(n: int, inputs: dict[str, Any], events: Sequence[dict[str, Any]], run_s: float) -> dict[str, Any]:
    """A bench.json ``mpyc`` entry from the parties' events: ``N``, ``wall_s``, ``correct``,
    ``index`` (MPyC's arg-min, the same at every party or None), ``plain_index``,
    ``speed_kmh``, ``M``, ``bits``, ``prss`` (False), ``party_cpu_s`` (mean CPU time of a
    party over ``wall_s``), ``bytes_sent_per_party`` (mean), ``run_s`` (start to stop,
    interpreters included) and ``speedup`` (None here; see nodes.bench.report.mpyc_section)."""
    indices = {int(e["argmin"]) for e in events}
    index = indices.pop() if len(indices) == 1 else None
    wall = max(e["t_output"] for e in events) - max(e["t_connected"] for e in events)
    return {
        "N": n, "wall_s": wall, "speedup": None, "correct": index is not None and index == inputs["plain_index"],
        "index": index, "plain_index": inputs["plain_index"],
        "speed_kmh": inputs["speeds_kmh"][index] if index is not None else None, "M": M, "bits": inputs["bits"],
        "prss": False, "party_cpu_s": float(np.mean([e["cpu_s"] for e in events])),
        "bytes_sent_per_party": float(np.mean([e["bytes_sent"] for e in events])), "run_s": run_s,
    }  # fmt: skip


def skipped(n: int, reason: str) -> dict[str, Any]:
    """The entry of an N that was not measured, saying why."""
    return {"N": n, "wall_s": None, "speedup": None, "correct": None, "skipped": reason}
