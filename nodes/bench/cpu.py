"""CPU time (user + system) that other processes of this host have consumed, by pid.

Read from the process's CPU-time clock (``clock_gettime`` on Linux's per-process clock id, the
scheduler's nanosecond sum over every thread the process ever ran), which is what
``/proc/<pid>/stat``'s utime + stime count in ticks of 10 ms; where that clock cannot be read,
from ``/proc/<pid>/stat``. A round costs a vehicle about a millisecond, so ticks alone would
need hundreds of rounds to say anything.
"""

from __future__ import annotations

import os
import time
from collections.abc import Mapping, Sequence
from pathlib import Path

_CPUCLOCK_SCHED = 2
"""Linux's process CPU clock ids are ``(~pid << 3) | CPUCLOCK_SCHED`` (``clock_getcpuclockid``)."""


def seconds(pid: int) -> float | None:
    """CPU seconds process ``pid`` has used so far, or None if it is gone (or not readable)."""
    try:
        return time.clock_gettime(((~pid) << 3) | _CPUCLOCK_SCHED)
    except (OSError, OverflowError):
        pass
    try:
        stat = Path(f"/proc/{pid}/stat").read_text()
    except OSError:
        return None
    # Fields after "pid (comm)": state is field 3, utime and stime are 14 and 15.
    fields = stat[stat.rindex(")") + 2 :].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def snapshot(pids: Mapping[str, int]) -> dict[str, float | None]:
    """:func:`seconds` for each named pid."""
    return {name: seconds(pid) for name, pid in pids.items()}


def per_round_us(
    before: Mapping[str, float | None], after: Mapping[str, float | None], rounds: int
) -> dict[str, float | None]:
    """Microseconds of CPU per round between two snapshots (None where either is missing)."""
    out: dict[str, float | None] = {}
    for name, t0 in before.items():
        t1 = after.get(name)
        out[name] = None if t0 is None or t1 is None or rounds < 1 else (t1 - t0) / rounds * 1e6
    return out


def mean(values: Sequence[float | None]) -> float | None:
    """The mean of the values that are known (None if none is)."""
    known = [v for v in values if v is not None]
    return sum(known) / len(known) if known else None
