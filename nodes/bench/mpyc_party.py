"""One MPyC party of :mod:`nodes.bench.mpyc_bench`: secure sum of every party's private cost
vector, then the secure arg-min of the sum, opened to every party.

``python -m nodes.bench.mpyc_party -M N -I i -B PORT --no-log --no-prss --party-job FILE``

MPyC reads its own options (``-M``, ``-I``, ``-B`` ...) from the command line when it is
imported and leaves the rest; ``--party-job`` names a JSON file ``{"vectors": [[int, ...], ...],
"bits": l}`` whose ``vectors[i]`` is this party's input (fixed-point integers). When done the
party prints one ``EVENT {"event": "mpyc", ...}`` line: ``index``, ``t_connected`` (wall clock
when :meth:`mpc.start` returned, i.e. this party is connected to every other one),
``t_output`` (wall clock when the opened arg-min is in), ``cpu_s`` (this process's CPU time
between the two), ``bytes_sent`` (to the other parties, by then) and ``argmin``.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np
from mpyc.runtime import mpc

from nodes.net import lifecycle


async def _advice(vector: list[int], bits: int) -> dict[str, Any]:
    secint = mpc.SecInt(bits)
    await mpc.start()
    t_connected, cpu0 = time.time(), time.process_time()
    shared = mpc.input(secint.array(np.array(vector, dtype=np.int64)))
    total = shared[0]
    for other in shared[1:]:
        total = total + other
    index = int(await mpc.output(mpc.np_argmin(total)))
    t_output, cpu1 = time.time(), time.process_time()
    sent = sum(p.protocol.nbytes_sent for p in mpc.parties if p.pid != mpc.pid)
    await mpc.shutdown()
    return {"index": mpc.pid, "t_connected": t_connected, "t_output": t_output, "cpu_s": cpu1 - cpu0,
            "bytes_sent": sent, "argmin": index}  # fmt: skip


def main() -> int:
    parser = argparse.ArgumentParser(prog="python -m nodes.bench.mpyc_party")
    parser.add_argument("--party-job", type=Path, required=True)
    args = parser.parse_args()
    job = json.loads(args.party_job.read_text())
    lifecycle.event("mpyc", **mpc.run(_advice(job["vectors"][mpc.pid], int(job["bits"]))))
    return 0


if __name__ == "__main__":
    sys.exit(main())
