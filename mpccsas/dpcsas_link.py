"""An in-memory link that runs one DP-CSAS run through real bytes.

N :class:`~mpccsas.dpcsas_machines.DpVehicleMachine` and one
:class:`~mpccsas.dpcsas_machines.DpBaseMachine`, wired as the nodes wire them over zenoh: a
vehicle's ``speed`` goes to every vehicle that hears it, its ``deriv`` to the base, the base's
``start``/``grad``/``stop`` to every vehicle, ``final`` back to the caller. Every frame is
encoded and decoded on the way. Deliveries are first in, first out, or in a random order drawn
from ``rng`` (arrival order must not change the result). Used by the unit tests and by the
bench as the in-process reference of the networked run (the same iterations, to the bit).
"""

from __future__ import annotations

from collections import Counter
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np

from mpccsas import dpcsas_wire as wire
from mpccsas.dpcsas_machines import Discarded, DpBaseMachine, DpVehicleMachine, Output
from mpccsas.dpcsas_wire import DpDeriv, DpFinal, DpSpeed, DpStop
from mpccsas.errors import LocalProtocolError

__all__ = ["LinkRun", "run_link"]

BASE = "__base__"


@dataclass(frozen=True, slots=True)
class LinkRun:
    """What one run did: the base's stop, each vehicle's final, puts by type, deliveries."""

    stop: DpStop
    finals: dict[str, DpFinal]
    messages: dict[str, int]
    deliveries: int


def run_link(
    vehicles: Sequence[DpVehicleMachine],
    base: DpBaseMachine,
    *,
    run: int,
    mu: float,
    rng: np.random.Generator | None = None,
    clock: Callable[[], float] = lambda: 0.0,
) -> LinkRun:
    """Run ``run`` with step size ``mu`` to its stop and every vehicle's final.

    ``clock`` is the base's ``now`` (default: always 0, so only the iteration cap stops a run
    that never gets into the band).

    Raises:
        LocalProtocolError: the vehicles are not the base's members, or nothing is left to
            deliver while the run is still going (a vehicle waits for a speed nobody sends).
        RemoteProtocolError: a machine refused a frame (a bug in the wiring, never expected).
    """
    by_id = {v.me: v for v in vehicles}
    if sorted(by_id) != sorted(base.members):
        raise LocalProtocolError("vehicles and members differ", round_id=run, sender=None, phase="setup")
    hearers: dict[str, list[str]] = {v: [] for v in by_id}
    for v in vehicles:
        for j in v.hears:
            hearers[j].append(v.me)
    pending: list[tuple[str, bytes]] = []
    messages: Counter[str] = Counter()
    finals: dict[str, DpFinal] = {}
    deliveries = 0

    def put(outputs: Sequence[Output]) -> None:
        for o in outputs:
            if isinstance(o, Discarded):
                continue  # nothing on the wire
            if isinstance(o, DpFinal):
                finals[o.sender] = o
                continue
            data = wire.encode(o)
            messages[type(o).__name__] += 1
            if isinstance(o, DpSpeed):
                pending.extend((h, data) for h in hearers[o.sender])
            elif isinstance(o, DpDeriv):
                pending.append((BASE, data))
            else:  # the base's start, grad and stop: a broadcast
                pending.extend((v, data) for v in by_id)

    put(base.start(run, mu, clock()))
    while base.stopped is None or len(finals) < len(by_id) or pending:
        if not pending:
            stop = base.tick(clock())
            if not stop:
                raise LocalProtocolError("nothing left to deliver", round_id=run, sender=None, phase=f"k={base.k}")
            put(stop)
            continue
        i = int(rng.integers(len(pending))) if rng is not None else 0
        dest, data = pending.pop(i)
        deliveries += 1
        message = wire.decode(data)
        if dest == BASE:
            put(base.handle(message, clock()))
        else:
            put(by_id[dest].handle(message))
    assert base.stopped is not None
    return LinkRun(base.stopped, finals, dict(messages), deliveries)
