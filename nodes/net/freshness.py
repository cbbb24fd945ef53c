"""Freshness of what a receiver follows: a bridge's runs, and each car's newest advice.

A SUMO bridge numbers its steps (epochs) from 1 at every start, so an epoch alone cannot tell a
replayed report of an earlier run from a new one. Every signed graph and positions report
carries the bridge's ``run`` (random per start, :func:`new_run_id`) and ``ts``, its wall clock
when signed (nodes/sumo/bridge.py). :class:`BridgeRuns` decides, for one receiver, whether a
verified report is of the run it follows (then the receiver orders by epoch as before), of a new
run it should switch to (a recent timestamp, newer than anything the current run signed: the
receiver resets its epoch), or stale (counted, ignored). :class:`NewestRound` is a driver's
rule for advice: the highest round id seen per car, and nothing older.

Pure: the receiver passes its clock (``now``, seconds since the epoch).
"""

from __future__ import annotations

import enum
import math
import secrets
from typing import Any

RUN_FRESH_S = 30.0
"""How far (either way) from the receiver's clock a new run's timestamp may be: a replay of an
earlier run is older than this (or older than what the current run already signed)."""
RUN_ID_HEX = 16


def new_run_id() -> str:
    """A bridge run's id: 16 random hex characters."""
    return secrets.token_hex(RUN_ID_HEX // 2)


def run_of(body: dict[str, Any]) -> tuple[str, float] | None:
    """A verified report body's ``(run, ts)``, or None if it lacks them or they are malformed."""
    run, ts = body.get("run"), body.get("ts")
    if type(run) is not str or not 0 < len(run) <= 64 or type(ts) is not float or not math.isfinite(ts):
        return None
    return run, ts


class Verdict(enum.Enum):
    SAME = "same"  # the run we follow: order by epoch
    NEW = "new"  # a new run: switch, and take its epochs from scratch
    STALE = "stale"  # an earlier run (a replay), or no run at all: counted and ignored


class BridgeRuns:
    """Which bridge run one receiver follows, and the newest timestamp that run signed."""

    def __init__(self, fresh_s: float = RUN_FRESH_S) -> None:
        self.fresh_s = fresh_s
        self.run: str | None = None
        self.latest_ts = -math.inf

    def check(self, body: dict[str, Any], now: float) -> Verdict:
        """Judge a verified graph or positions ``body`` at ``now``; SAME and NEW update the state
        (NEW: the receiver forgets the old run's epochs). A report without a valid run and
        timestamp is STALE (every bridge of this version signs them)."""
        got = run_of(body)
        if got is None:
            return Verdict.STALE
        run, ts = got
        if run == self.run:
            self.latest_ts = max(self.latest_ts, ts)
            return Verdict.SAME
        if abs(now - ts) > self.fresh_s or ts <= self.latest_ts:
            return Verdict.STALE
        self.run, self.latest_ts = run, ts
        return Verdict.NEW


class NewestRound:
    """The highest round id of advice taken per car: a driver refuses older advice (a replayed
    sealed advice of an earlier round is genuine, and would set the car back to its speed)."""

    def __init__(self) -> None:
        self._newest: dict[str, int] = {}

    def admit(self, car: str, round_id: int) -> bool:
        """Whether advice of ``round_id`` for ``car`` may be applied (not older than the newest
        taken); if so it is now the newest."""
        if round_id < self._newest.get(car, -1):
            return False
        self._newest[car] = round_id
        return True
