"""A vehicle's own policy: what it accepts in an announce the base station signed.

The base station signs every announce, so a signature says only that the base sent it. A base
that cheats could name a one-member round with the public mask ``a = 1, b = 0`` (the member's
curve in clear), make every member's only out-neighbour the dummy (every curve exposed to the
base), or probe with a 2-point grid and a tight cost bound. A vehicle therefore checks each
announce against its own configuration and takes part only if all of it holds; otherwise it
sends nothing for that round (the same silence whatever the reason, so the base reads nothing
from the content or the timing of a refusal) and the round times out at the base.

Pure: the shell builds a :class:`Policy` from the zone TOML's ``[round]`` and ``[policy]``.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field

from .errors import ConfigError
from .grid import SpeedGrid
from .messages import Announce, Arithmetic, MaskMode, Seat
from .refine import Refine

DEFAULT_MASKS = frozenset({MaskMode.GROUP, MaskMode.GROUP_PERMUTED})
GraphCheck = Callable[[Announce, Seat], str | None]
"""Confirms a member's out- and in-neighbours (its seat) from a source the base station does
not control; returns a reason to refuse, or None."""
RoleOf = Callable[[str], str | None]
"""The role an id's CA-signed certificate gives it (``vehicle``, ``dummy``, ``base``, ...), or
None if no certificate of it is known: the shell's key directory, not the base's word."""


@dataclass(frozen=True, slots=True)
class Policy:
    """``grid``, ``cost_bound``, ``arithmetic`` and ``mapping`` None: not checked (no zone
    configuration given). ``advice_kmh``: the road's safe band; advice outside it is never
    adopted."""

    masks: frozenset[MaskMode] = DEFAULT_MASKS
    min_members: int = 3
    min_out: int = 1
    min_in: int = 1
    """In-neighbours that are vehicles: shares from others in our aggregate (at least 1)."""
    advice_kmh: tuple[float, float] = (0.0, math.inf)
    zone: str | None = None
    grid: SpeedGrid | None = None
    cost_bound: float | None = None
    arithmetic: Arithmetic | None = None
    mapping: tuple[float, float] | None = None
    graph_check: GraphCheck | None = field(default=None, compare=False)
    role_of: RoleOf | None = field(default=None, compare=False)
    """Every id a seat names must be a certified ``vehicle`` (the declared dummy a ``dummy``);
    None: not checked (no certificates, as in the core's own tests)."""
    refine: Refine | None = None
    """The zone's ``[round] refine``: a refinement round must repeat its m and span (None, with a
    zone grid given: refinement rounds are refused)."""
    vertex: bool | None = None
    """The zone's ``[round] vertex``: an announce must say the same (None: not checked). A vertex
    tells the members one more ratio of the summed curve (mpccsas/vertex.py)."""

    def __post_init__(self) -> None:
        if not self.masks:
            raise ConfigError("policy.masks: allow at least one mask mode")
        if self.min_members < 1 or self.min_out < 0 or self.min_in < 1:
            raise ConfigError("policy: min_members must be >= 1, min_out >= 0 and min_in >= 1")
        lo, hi = self.advice_kmh
        if not lo < hi:
            raise ConfigError(f"policy.advice_kmh: need lo < hi, got {self.advice_kmh}")

    def refusal(self, a: Announce, seat: Seat) -> str | None:
        """Why ``seat.node`` must not take part in ``a``'s round (a short reason), or None. The
        seat has been proved against the announce's roster (vehicle.seat_problem)."""
        if a.mask not in self.masks:
            return "mask"
        if self.zone is not None and a.zone != self.zone:
            return "zone"
        m = None if self.grid is None else self.grid.m
        if a.refines is not None and self.grid is not None:
            # A refinement's window is the members' own work (refine.zoom); what the base may
            # choose, the number of points and the span, must be the zone's.
            if self.refine is None or a.refines.span != self.refine.span:
                return "refine"
            m = self.refine.m
        if self.grid is not None and (a.grid_lo_kmh, a.grid_hi_kmh, a.grid_m) != (
            self.grid.lo_kmh, self.grid.hi_kmh, m,
        ):  # fmt: skip
            return "grid"
        if self.cost_bound is not None and a.cost_bound != self.cost_bound:
            return "cost_bound"
        if self.arithmetic is not None and a.arithmetic is not self.arithmetic:
            return "arithmetic"
        if self.vertex is not None and a.vertex is not self.vertex:
            return "vertex"
        if a.mask is MaskMode.AFFINE and self.mapping is not None and (a.affine_a, a.affine_b) != self.mapping:
            return "mapping"
        if a.n_members < self.min_members:
            return "members"
        if self.role_of is not None and self._stranger(a, seat):
            return "identity"
        real = [t for t in seat.out if t != a.dummy]
        if len(real) < self.min_out:
            return "out_neighbours"
        if len(seat.ins) < self.min_in:  # all vehicles: the dummy sends no shares (seat_problem)
            return "in_neighbours"
        if self.graph_check is not None:
            return self.graph_check(a, seat)
        return None

    def _stranger(self, a: Announce, seat: Seat) -> bool:
        """Whether the seat names anyone who is not a certified vehicle: the base, an observer,
        an undeclared dummy or an id nobody certified (the declared dummy only as a sink)."""
        assert self.role_of is not None
        named = {*seat.out, *seat.ins, *seat.members, *(p.node for p in seat.places)}
        if a.mask is not MaskMode.AFFINE:
            named.add(a.leader)
        if a.dummy is not None and a.dummy in named:
            named.discard(a.dummy)
            if self.role_of(a.dummy) != "dummy":
                return True
        return any(self.role_of(v) != "vehicle" for v in named)

    def advice_allowed(self, speed_kmh: float) -> bool:
        lo, hi = self.advice_kmh
        return lo <= speed_kmh <= hi
