"""A corridor vehicle's zones: the routes it may take and where the bridge last placed it.

A car on a corridor is handed from one roadside unit to the next. Its vehicle process learns
where it is only from the SUMO bridge's signed positions (``mpccsas/<zone>/positions``, role
``bridge``, verified as that zone's): the zone whose positions list the car among its
participants is its zone. Its launcher gives it, on its command line, the only zones it may go
to, each with that zone's base station and router (``--route ZONE=BASE@ENDPOINT``): positions
naming a zone that is not a route are refused and counted, and no frame can point a car at a
router or a base station its launcher did not name.

:class:`Placement` is the decision, with no I/O: it takes verified positions and says when to
move. It moves only forward in the bridge's epochs: positions older than the ones that last
placed the car (a late frame of the zone it just left) never move it back. Epochs restart with
every bridge run, so positions are first checked to be of the run the car follows, or of a new,
fresh run (:meth:`Placement.follow`, nodes/net/freshness.py): a replayed frame of an earlier run
moves nobody.
"""

from __future__ import annotations

from collections.abc import Collection, Sequence
from dataclasses import dataclass
from typing import Any

from mpccsas.errors import ConfigError
from mpccsas.messages import valid_id
from nodes.net import zconfig
from nodes.net.freshness import BridgeRuns, Verdict


@dataclass(frozen=True, slots=True)
class Route:
    """A zone a vehicle may check in to: its id, its base station's id, its router's endpoint."""

    zone: str
    base_id: str
    endpoint: str


def parse_route(text: str) -> Route:
    """``ZONE=BASE@ENDPOINT`` (e.g. ``rsu2=base-rsu2@tcp/10.0.2.1:7447``). Raises ConfigError."""
    zone, eq, rest = text.partition("=")
    base_id, at, endpoint = rest.partition("@")
    if not (eq and at and valid_id(zone) and valid_id(base_id)):
        raise ConfigError(f"--route: expected ZONE=BASE@ENDPOINT with ids of [A-Za-z0-9_.-], got {text!r}")
    zconfig.validate_endpoint(endpoint, field="--route")
    return Route(zone, base_id, endpoint)


def routes_by_zone(routes: Sequence[Route], first: str) -> dict[str, Route]:
    """The routes by zone id; ConfigError if a zone repeats or ``first`` is not among them."""
    out: dict[str, Route] = {}
    for r in routes:
        if r.zone in out:
            raise ConfigError(f"--route: zone {r.zone!r} given twice")
        out[r.zone] = r
    if first not in out:
        raise ConfigError(f"--zone: {first!r} has no --route (routes: {sorted(out)})")
    return out


class Placement:
    """Where the bridge last placed one car, and whether that means moving."""

    def __init__(self, me: str, zones: Collection[str], current: str) -> None:
        self.me = me
        self.zones = frozenset(zones)
        self.current = current
        self.epoch = -1
        """The epoch of the positions that last placed us (in ``current``)."""
        self.runs = BridgeRuns()
        """The bridge run whose positions we follow (every zone's: one bridge signs them all)."""

    def follow(self, body: dict[str, Any], now: float) -> bool:
        """Whether verified positions ``body`` are of the run we follow, or of a new, fresh run
        (then its epochs count from scratch); False: stale, the caller counts it and moves nowhere."""
        verdict = self.runs.check(body, now)
        if verdict is Verdict.NEW:
            self.epoch = -1
        return verdict is not Verdict.STALE

    def observe(self, zone: str, epoch: int, participants: Collection[str]) -> str | None:
        """Verified positions of ``zone`` at ``epoch``: the zone to move to now, or None.

        Raises:
            ValueError: ``zone`` is none of our routes (the caller counts it and moves nowhere).
        """
        if zone not in self.zones:
            raise ValueError(f"positions of zone {zone!r}, which is not one of this vehicle's routes")
        if self.me not in participants or epoch <= self.epoch:
            return None
        self.epoch = epoch
        if zone == self.current:
            return None
        self.current = zone
        return zone
