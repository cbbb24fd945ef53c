"""DP-CSAS over a network: one sans-IO state machine per vehicle and one for the base station.

The iteration is the paper's (:mod:`mpccsas.dpcsas` runs it in one process):

    s(k+1) = clip(P s(k) - mu * (sum_i f_i'(s_i(k))) * e, lo, hi)

Vehicle i holds only s_i and its private f_i'. Row i of P weights s_i and the speeds of the
vehicles i hears uniformly (:func:`mpccsas.dpcsas.mixing_matrix`). So iteration k needs exactly
this exchange, and nothing else:

1. as soon as vehicle i knows s_i(k) it puts two messages at once:
   ``speed`` s_i(k) on the radio, for the vehicles that hear it (their row of P), and
   ``deriv`` f_i'(s_i(k)) to the base station;
2. once all N derivatives of k are in, the base puts one ``grad`` G(k) = sum_i f_i'(s_i(k)),
   broadcast to every vehicle;
3. vehicle i, holding G(k) and s_j(k) of every j it hears, computes s_i(k+1) and goes to 1.

Messages per iteration: 2N + 1 puts (N speeds, N derivatives, one broadcast); deliveries
sum_i outdeg(i) + 2N (on a ring 3N). Critical path: two hops, vehicle -> base -> vehicle; the
speeds travel beside the derivatives. A run adds a ``start`` (the base: run id and mu; every
vehicle restarts from its own s_i(0)) and a ``stop``; each vehicle then reports its final speed
(``final``, to whoever drives the car: not part of DP-CSAS). The base never sees a speed (pairs
s_i(k), f_i'(s_i(k)) would sample vehicle i's private curve) and no vehicle sees another's
derivative, only their sum: the baseline's privacy argument. No frame is signed or sealed.

When to stop: nobody sees every speed, so DP-CSAS has no stop test a node could evaluate
alone. The benchmark's question is "how long until every vehicle's advice is within a band of
the true optimum", so a launcher that knows the optimum (it computes it from the configured
models, as it computes the MPC oracle) hands each vehicle a :class:`Judge`; the vehicle adds
one flag to its derivative, and the base stops the run at the first k at which all N flags
hold. Otherwise the base stops at an iteration cap, a wall-time cap, or when an iteration
stalls (a lost frame: the links are reliable, so a lost frame is a fault, not a retry).

Frames are buffered by (run, iteration) so that arrival order never matters: a neighbour's
speed of iteration k+1 can come before our G(k), and a neighbour's first speed of a new run
before the base's start. Everything else out of place raises :class:`RemoteProtocolError`
whose ``reason`` the shell counts: ``stale`` (an older run or iteration), ``ahead`` (an
iteration that cannot have happened yet), ``duplicate``, ``not_neighbour`` / ``not_member``
(a sender we do not take this message from), ``out_of_range`` (a speed outside [lo, hi], which
no genuine vehicle sends), ``wrong_kind`` (a message this role never receives). Frames of a
run that just ended that were legitimately in flight are dropped silently.
"""

from __future__ import annotations

import math
from collections import deque
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from mpccsas.dpcsas_wire import DpDeriv, DpFinal, DpGrad, DpMessage, DpSpeed, DpStart, DpStop
from mpccsas.emissions import CostModel
from mpccsas.errors import ConfigError, CostModelError, LocalProtocolError, RemoteProtocolError
from mpccsas.messages import valid_id

__all__ = ["Discarded", "DpBaseMachine", "DpVehicleMachine", "Judge"]

KEEP_FINISHED = 4
"""Recent finished runs whose in-flight frames are dropped silently (older ones count stale)."""


@dataclass(frozen=True, slots=True)
class Judge:
    """The benchmark's stop test: is a speed within ``band_kmh`` of ``target_kmh``?"""

    target_kmh: float
    band_kmh: float

    def __post_init__(self) -> None:
        if not (math.isfinite(self.target_kmh) and math.isfinite(self.band_kmh) and self.band_kmh > 0.0):
            raise ConfigError(f"judge: need a finite target and a band > 0, got {self.target_kmh}, {self.band_kmh}")

    def holds(self, speed_kmh: float) -> bool:
        return abs(speed_kmh - self.target_kmh) <= self.band_kmh


@dataclass(frozen=True, slots=True)
class Discarded:
    """``count`` frames a machine buffered and then dropped unused (the shell counts ``reason``)."""

    count: int
    reason: str


Output = DpMessage | Discarded


class DpVehicleMachine:
    """One vehicle's side of DP-CSAS: feed it the base's start/grad/stop and the speeds of the
    vehicles it hears; it returns what to put (speed, deriv, final) and :class:`Discarded`.

    Raises :class:`ConfigError` on a bad setup (an id, a duplicate or self in ``hears``, s0
    outside [lo, hi]) and :class:`CostModelError` for a model without a derivative.
    """

    def __init__(
        self,
        me: str,
        model: CostModel,
        hears: Sequence[str],
        *,
        s0: float,
        lo: float,
        hi: float,
        judge: Judge | None = None,
    ) -> None:
        if not model.differentiable:
            raise CostModelError(f"DP-CSAS needs derivatives, but cost model {model.name!r} is not differentiable")
        if not valid_id(me) or any(not valid_id(j) for j in hears):
            raise ConfigError("ids: me and every heard vehicle must be valid node ids")
        if me in hears or len(set(hears)) != len(hears):
            raise ConfigError(f"hears: must list distinct vehicles other than {me}, got {list(hears)}")
        if not (math.isfinite(lo) and math.isfinite(hi) and 0.0 < lo < hi):
            raise ConfigError(f"lo/hi: need finite 0 < lo < hi, got {lo}, {hi}")
        if not (math.isfinite(s0) and lo <= s0 <= hi):
            raise ConfigError(f"s0: must be within [{lo}, {hi}] km/h, got {s0}")
        self.me, self.model, self.hears = me, model, tuple(hears)
        self.s0, self.lo, self.hi, self.judge = float(s0), float(lo), float(hi), judge
        self._weight = 1.0 / (1 + len(self.hears))
        self.run: int | None = None
        self.mu = 0.0
        self.k = 0
        self.speed = self.s0
        self.stopped = False
        self.speeds_sent = 0
        self.derivs_sent = 0
        self._speeds: dict[int, dict[str, float]] = {}
        self._grad: float | None = None
        self._early: tuple[int, dict[str, float]] | None = None
        """A newer run's first speeds that came before its start: (run, sender -> speed)."""
        self._finished: deque[int] = deque(maxlen=KEEP_FINISHED)

    def _phase(self) -> str:
        return "idle" if self.run is None else ("stopped" if self.stopped else f"iteration {self.k}")

    def _reject(self, reason: str, run: int, sender: str | None) -> RemoteProtocolError:
        return RemoteProtocolError(reason, round_id=run, sender=sender, phase=self._phase())

    def handle(self, message: DpMessage) -> list[Output]:
        """Take one decoded frame; what to put next. Raises :class:`RemoteProtocolError`."""
        if isinstance(message, DpSpeed):
            return self._on_speed(message)
        if isinstance(message, DpGrad):
            return self._on_grad(message)
        if isinstance(message, DpStart):
            return self._on_start(message)
        if isinstance(message, DpStop):
            return self._on_stop(message)
        raise self._reject("wrong_kind", message.run, getattr(message, "sender", None))

    def _on_start(self, m: DpStart) -> list[Output]:
        if self.run is not None and m.run <= self.run:
            raise self._reject("duplicate" if m.run == self.run else "stale", m.run, None)
        outputs: list[Output] = []
        if self.run is not None and not self.stopped:
            self._finished.append(self.run)  # superseded (a restarted base): its frames are moot
        self.run, self.mu, self.k, self.speed, self.stopped = m.run, m.mu, 0, self.s0, False
        self.speeds_sent = self.derivs_sent = 0
        self._speeds, self._grad = {}, None
        if self._early is not None:
            early_run, early = self._early
            self._early = None
            if early_run == m.run:
                self._speeds[0] = early
            else:
                outputs.append(Discarded(len(early), "stale"))
        outputs += self._emit()
        return outputs

    def _on_speed(self, m: DpSpeed) -> list[Output]:
        if m.sender not in self.hears:
            raise self._reject("not_neighbour", m.run, m.sender)
        if not self.lo <= m.speed <= self.hi:
            raise self._reject("out_of_range", m.run, m.sender)
        if self.run is None or m.run > self.run:
            return self._on_early_speed(m)
        if m.run < self.run or self.stopped:
            if m.run in self._finished or (self.stopped and m.run == self.run):
                return []  # in flight when the run ended
            raise self._reject("stale", m.run, m.sender)
        if m.k < self.k:
            raise self._reject("stale", m.run, m.sender)
        if m.k > self.k + 1:
            # A hearer cannot be two iterations ahead: reaching k + 2 takes G(k + 1), which
            # takes our derivative of k + 1.
            raise self._reject("ahead", m.run, m.sender)
        heard = self._speeds.setdefault(m.k, {})
        if m.sender in heard:
            raise self._reject("duplicate", m.run, m.sender)
        heard[m.sender] = m.speed
        return self._advance()

    def _on_early_speed(self, m: DpSpeed) -> list[Output]:
        """A speed of a run we have not seen start: only its first iteration can exist yet."""
        if m.k != 0:
            raise self._reject("ahead", m.run, m.sender)
        outputs: list[Output] = []
        if self._early is None or m.run > self._early[0]:
            if self._early is not None:
                outputs.append(Discarded(len(self._early[1]), "stale"))
            self._early = (m.run, {})
        elif m.run < self._early[0]:
            raise self._reject("stale", m.run, m.sender)
        early = self._early[1]
        if m.sender in early:
            raise self._reject("duplicate", m.run, m.sender)
        early[m.sender] = m.speed
        return outputs

    def _on_grad(self, m: DpGrad) -> list[Output]:
        if self.run is None or m.run > self.run:
            raise self._reject("ahead", m.run, None)
        if m.run < self.run or self.stopped or m.k < self.k:
            raise self._reject("stale", m.run, None)
        if m.k > self.k:
            raise self._reject("ahead", m.run, None)  # G(k) needs our derivative of k first
        if self._grad is not None:
            raise self._reject("duplicate", m.run, None)
        self._grad = m.total
        return self._advance()

    def _on_stop(self, m: DpStop) -> list[Output]:
        if self.run is None or m.run > self.run:
            raise self._reject("ahead", m.run, None)
        if m.run < self.run:
            raise self._reject("stale", m.run, None)
        if self.stopped:
            raise self._reject("duplicate", m.run, None)
        self.stopped = True
        self._finished.append(m.run)
        self._speeds, self._grad = {}, None
        return [DpFinal(m.run, self.k, self.me, self.speed, self.speeds_sent, self.derivs_sent)]

    def _advance(self) -> list[Output]:
        heard = self._speeds.get(self.k, {})
        if self._grad is None or len(heard) < len(self.hears):
            return []
        del self._speeds[self.k]
        # Row i of P: uniform weights over s_i and the speeds i hears (mixing_matrix).
        mixed = self._weight * self.speed + sum(self._weight * heard[j] for j in self.hears)
        self.speed = min(max(mixed - self.mu * self._grad, self.lo), self.hi)
        self.k += 1
        self._grad = None
        return self._emit()

    def _emit(self) -> list[Output]:
        assert self.run is not None
        deriv = float(self.model.derivative(np.array([self.speed], dtype=np.float64))[0])
        in_band = self.judge is not None and self.judge.holds(self.speed)
        self.speeds_sent += 1
        self.derivs_sent += 1
        return [DpSpeed(self.run, self.k, self.me, self.speed), DpDeriv(self.run, self.k, self.me, deriv, in_band)]


class DpBaseMachine:
    """The base station's side: sums the N derivatives of each iteration and broadcasts the sum,
    or stops the run (every judge flag up, iteration cap, wall-time cap, a stalled iteration).

    ``now`` is any monotonic clock in seconds, passed in. Raises :class:`ConfigError` on a bad
    setup, :class:`LocalProtocolError` for a start while a run is going.
    """

    def __init__(self, members: Sequence[str], *, max_iter: int, max_wall_s: float, stall_s: float) -> None:
        if not members or any(not valid_id(v) for v in members) or len(set(members)) != len(members):
            raise ConfigError("members: need at least one vehicle, distinct valid ids")
        if max_iter < 1:
            raise ConfigError(f"max_iter: must be >= 1, got {max_iter}")
        if not (math.isfinite(max_wall_s) and max_wall_s > 0 and math.isfinite(stall_s) and stall_s > 0):
            raise ConfigError(f"max_wall_s and stall_s: must be > 0, got {max_wall_s}, {stall_s}")
        self.members = tuple(members)
        self._known = frozenset(self.members)
        self.max_iter, self.max_wall_s, self.stall_s = max_iter, max_wall_s, stall_s
        self.run: int | None = None
        self.k = 0
        self.stopped: DpStop | None = None
        self.grads = 0
        self.derivs = 0
        self._derivs: dict[str, float] = {}
        self._in_band = 0
        self._started = self._iter_started = 0.0
        self._iter_ms: list[float] = []
        self._finished: dict[int, int] = {}
        """Recent runs that ended -> the iteration they ended at (its derivatives may be in flight)."""

    @property
    def running(self) -> bool:
        return self.run is not None and self.stopped is None

    def start(self, run: int, mu: float, now: float) -> list[DpMessage]:
        """Begin run ``run`` with step size ``mu``: the start broadcast."""
        if self.running:
            raise LocalProtocolError("a run is going", round_id=self.run, sender=None, phase=f"iteration {self.k}")
        if self.run is not None and run <= self.run:
            raise LocalProtocolError("run ids must grow", round_id=run, sender=None, phase="stopped")
        message = DpStart(run, mu)
        self.run, self.k, self.stopped, self.grads, self.derivs = run, 0, None, 0, 0
        self._derivs, self._in_band, self._iter_ms = {}, 0, []
        self._started = self._iter_started = now
        return [message]

    def handle(self, message: DpMessage, now: float) -> list[DpMessage]:
        """Take one decoded frame. Raises :class:`RemoteProtocolError` (see the module doc)."""
        phase = "idle" if self.run is None else ("stopped" if self.stopped else f"iteration {self.k}")
        sender = getattr(message, "sender", None)
        if not isinstance(message, DpDeriv):
            raise RemoteProtocolError("wrong_kind", round_id=message.run, sender=sender, phase=phase)
        if message.sender not in self._known:
            raise RemoteProtocolError("not_member", round_id=message.run, sender=sender, phase=phase)
        if self.run is None or message.run > self.run:
            raise RemoteProtocolError("ahead", round_id=message.run, sender=sender, phase=phase)
        if self._finished.get(message.run) == message.k:
            return []  # in flight when a cap stopped the run (the next one may have started since)
        if message.run < self.run or self.stopped is not None or message.k < self.k:
            raise RemoteProtocolError("stale", round_id=message.run, sender=sender, phase=phase)
        if message.k > self.k:
            raise RemoteProtocolError("ahead", round_id=message.run, sender=sender, phase=phase)
        if message.sender in self._derivs:
            raise RemoteProtocolError("duplicate", round_id=message.run, sender=sender, phase=phase)
        self._derivs[message.sender] = message.deriv
        self._in_band += message.in_band
        self.derivs += 1
        if len(self._derivs) < len(self.members):
            return []
        return [self._complete(now)]

    def _complete(self, now: float) -> DpMessage:
        assert self.run is not None
        self._iter_ms.append((now - self._iter_started) * 1e3)
        if self._in_band == len(self.members):
            return self._stop(now, True, "in band")
        if self.k >= self.max_iter:
            return self._stop(now, False, "iteration cap")
        # Summed in member order, not arrival order: the same G(k) whatever the network did.
        total = math.fsum(self._derivs[v] for v in self.members)
        grad = DpGrad(self.run, self.k, total)
        self.grads += 1
        self.k += 1
        self._derivs, self._in_band = {}, 0
        self._iter_started = now
        return grad

    def tick(self, now: float) -> list[DpMessage]:
        """The stop a cap or a stall calls for at ``now``, if any."""
        if not self.running:
            return []
        if now - self._started >= self.max_wall_s:
            return [self._stop(now, False, "wall cap")]
        if now - self._iter_started >= self.stall_s:
            return [self._stop(now, False, f"stalled: {len(self._derivs)} of {len(self.members)} derivatives")]
        return []

    def deadline(self) -> float | None:
        """When :meth:`tick` next has something to do (None: no run is going)."""
        if not self.running:
            return None
        return min(self._started + self.max_wall_s, self._iter_started + self.stall_s)

    def _stop(self, now: float, converged: bool, reason: str) -> DpStop:
        assert self.run is not None
        self._finished[self.run] = self.k
        while len(self._finished) > KEEP_FINISHED:
            del self._finished[min(self._finished)]
        ms = np.asarray(self._iter_ms or [0.0], dtype=np.float64)
        self.stopped = DpStop(
            self.run, self.k, converged, reason, float(now - self._started), self.grads, self.derivs,
            float(np.percentile(ms, 50)), float(np.percentile(ms, 99)),
        )  # fmt: skip
        return self.stopped
