"""The base station's round state machine (sans-IO).

``start_round`` announces a round for a member set and graph snapshot; ``handle`` takes
aggregates; once every contributor (members plus the dummy, if the graph uses it) has sent one,
it adds them, takes the arg-min and returns the Result. ``member_left`` and ``tick`` abort a
round that can no longer complete correctly, so a round either yields the right answer for its
exact member set or no answer at all.

The base station never sees a cost: only per-contributor partial sums, which are uniform ring
vectors except for their total, the masked aggregate.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from . import codec, notice, ring, roster, vertex
from .binding import Binding
from .errors import AuthError, CodecError, ConfigError, LocalProtocolError, RemoteProtocolError
from .events import Accepted, Decided, Output, Phase, RoundFailed, Sealer
from .graph import Digraph
from .grid import SpeedGrid
from .messages import (
    Abort,
    Aggregate,
    Announce,
    AnyVec,
    Arithmetic,
    MaskMode,
    Message,
    Nack,
    Place,
    Refinement,
    Result,
    Seat,
    kind_of,
)  # fmt: skip
from .refine import Refine
from .vehicle import mask_bound


@dataclass(frozen=True, slots=True)
class RoundParams:
    """Per-zone round parameters, validated once (ConfigError names the field)."""

    zone: str = "zone-0"
    grid: SpeedGrid = field(default_factory=SpeedGrid)
    arithmetic: Arithmetic = Arithmetic.RING
    frac_bits: int = 16
    mask: MaskMode = MaskMode.AFFINE
    affine_a: float = 1.0
    affine_b: float = 0.0
    timeout_s: float = 2.0
    cost_bound: float = 1.0e6
    refine: Refine | None = None
    """A refinement round after every decided round (mpccsas/refine.py), or none."""
    vertex: bool = False
    """Results carry the vertex offset (mpccsas/vertex.py): advice between grid points."""

    def __post_init__(self) -> None:
        ring.FixedPoint(self.frac_bits)
        if not self.zone:
            raise ConfigError("zone must be a non-empty id")
        if not (self.affine_a > 0 and np.isfinite(self.affine_a) and np.isfinite(self.affine_b)):
            raise ConfigError(f"mapping must have finite a > 0 and finite b, got ({self.affine_a}, {self.affine_b})")
        if not (self.timeout_s > 0 and np.isfinite(self.timeout_s)):
            raise ConfigError(f"timeout_s must be > 0, got {self.timeout_s}")
        if not (self.cost_bound > 0 and np.isfinite(self.cost_bound)):
            raise ConfigError(f"cost_bound must be > 0, got {self.cost_bound}")
        if self.mask is MaskMode.GROUP_PERMUTED and self.arithmetic is not Arithmetic.RING:
            raise ConfigError("mask group-permuted needs arithmetic ring (its tie-break is exact integer arithmetic)")
        if self.vertex and self.mask is MaskMode.GROUP_PERMUTED:
            raise ConfigError("round.vertex: needs mask affine or group, not group-permuted (a permuted "
                              "aggregate hides which positions are neighbours)")  # fmt: skip


@dataclass(frozen=True, slots=True)
class RoundPlan:
    """What the base station knows of a round it announced: the member set and the graph
    (restricted to the members, with the dummy if sinks needed it). Vehicles see only their
    seats; the base station keeps this to check aggregates and name suspects."""

    announce: Announce
    members: tuple[str, ...]
    out: dict[str, tuple[str, ...]]
    dummy: str | None

    @property
    def contributors(self) -> tuple[str, ...]:
        """Everyone who sends an aggregate, in roster order: the members, then the dummy."""
        return (*self.members, self.dummy) if self.dummy is not None else self.members

    def out_of(self, node: str) -> tuple[str, ...]:
        return self.out.get(node, ())

    def in_of(self, node: str) -> tuple[str, ...]:
        return tuple(v for v in self.contributors if node in self.out.get(v, ()))


def seats(plan_members: tuple[str, ...], out: dict[str, tuple[str, ...]], dummy: str | None,
          round_id: int, leader_places: bool) -> tuple[bytes, list[Seat]]:  # fmt: skip
    """The roster root and every contributor's seat (its neighbours, the Merkle path proving
    them, the places of its out- and in-neighbours and of the leader; the member list for the
    leader)."""
    contributors = (*plan_members, dummy) if dummy is not None else plan_members
    ins: dict[str, list[str]] = {c: [] for c in contributors}
    for v in contributors:
        for t in out.get(v, ()):
            ins[t].append(v)
    details = {c: roster.detail(out.get(c, ()), ins[c]) for c in contributors}
    index = {c: i for i, c in enumerate(contributors)}
    tree = roster.Tree([roster.leaf(i, c, details[c]) for i, c in enumerate(contributors)])
    paths = {c: tree.path(i) for c, i in index.items()}

    def place(c: str) -> Place:
        return Place(index[c], c, details[c], paths[c])

    lead = plan_members[0]
    out_seats = []
    for c in contributors:
        named = dict.fromkeys((*out.get(c, ()), *ins[c]))
        if leader_places and c != lead:
            named[lead] = None
        places = [place(t) for t in named]
        out_seats.append(Seat(round_id, c, index[c], tuple(out.get(c, ())), tuple(ins[c]), paths[c], tuple(places),
                              plan_members if c == lead and leader_places else ()))  # fmt: skip
    return tree.root, out_seats


@dataclass(slots=True)
class _Collect:
    plan: RoundPlan
    phase: Phase
    deadline: float
    started: float
    digest: bytes
    """codec.announce_digest of the announce: aggregates must carry it, the result does."""
    sums: dict[str, AnyVec] = field(default_factory=dict)
    positions: tuple[int, ...] = ()
    """The result's wire positions, once decided (a refinement's announce repeats them)."""
    offset: float | None = None
    """The result's vertex offset, in a vertex round (a refinement's announce repeats it)."""
    waits: dict[str, notice.Notice] = field(default_factory=dict)
    """Contributor -> what it told us it still waits for (mpccsas/notice.py)."""
    sat_out: set[str] = field(default_factory=set)
    """Contributors whose policy refused the round (they told us; never blamed)."""
    member_gone: bool = False
    """A member left after the round was decided: it is not refined (the refinement would
    need every member of this round and no one else)."""

    @property
    def announce(self) -> Announce:
        return self.plan.announce


class BaseStationMachine:
    """One zone's base station. Round ids increase strictly; the first is ``first_round``."""

    def __init__(
        self, base_id: str, params: RoundParams, *, dummy_id: str | None = None, first_round: int = 1,
        sealer: Sealer | None = None,
    ) -> None:  # fmt: skip
        self.base_id = base_id
        self.sealer = sealer
        """Opens the members' notices (sealed nacks to us); None: notices are refused."""
        self.params = params
        self.dummy_id = dummy_id
        self._next_round = first_round
        self._round: _Collect | None = None
        self._seated: dict[int, tuple[str, ...]] = {}
        """Round -> the contributors seated in it (the last few): who gets its outcome."""
        self.transcript = False
        """When set, every accepted aggregate also yields an :class:`Accepted` event."""

    @property
    def phase(self) -> Phase:
        return Phase.IDLE if self._round is None else self._round.phase

    @property
    def current(self) -> Announce | None:
        return None if self._round is None else self._round.announce

    def seated(self, round_id: int) -> tuple[str, ...]:
        """Who was seated in ``round_id`` (one of the last few): each gets its own copy of the
        round's result or abort, even once a newer round has replaced its plan."""
        return self._seated.get(round_id, ())

    @property
    def plan(self) -> RoundPlan | None:
        """The member set and graph of the current (or last) round."""
        return None if self._round is None else self._round.plan

    @property
    def next_round_id(self) -> int:
        return self._next_round

    def skip_to(self, round_id: int) -> None:
        """Let the next round id be at least ``round_id`` (ids still increase strictly): the
        shell passes its clock in ms, so ids stay near the clock that vehicles with no announce
        yet check them against (mpccsas.vehicle.FRESH_ROUND_MS)."""
        self._next_round = max(self._next_round, round_id)

    def in_progress(self) -> bool:
        return self._round is not None and self._round.phase is Phase.COLLECTING

    def deadline(self) -> float | None:
        """When :meth:`tick` aborts the round in progress (None: no round in progress)."""
        return self._round.deadline if self._round is not None and self.in_progress() else None

    def start_round(
        self, members: Iterable[str], graph: Digraph, now: float, *, epoch: int = 0, left_out: Iterable[str] = ()
    ) -> list[Output]:
        """Announce a round over ``members`` using ``graph`` (restricted to the members).

        Sinks are attached to the dummy; without a dummy a sink is a LocalProtocolError, since
        it could not split its secret. An unfinished round is aborted first.
        """
        names = tuple(sorted(set(members)))
        if not names:
            raise LocalProtocolError("a round needs at least one member", round_id=None, sender=None,
                                     phase=self.phase.value)  # fmt: skip
        return self._open(names, graph, now, epoch, None, tuple(sorted(set(left_out))))

    def refinable(self) -> bool:
        """Whether :meth:`start_refinement` may follow now: the zone refines, and the last round
        was decided and was not itself a refinement."""
        r = self._round
        return (self.params.refine is not None and r is not None and r.phase is Phase.DONE
                and r.announce.refines is None and not r.member_gone)  # fmt: skip

    def start_refinement(
        self, graph: Digraph, now: float, *, epoch: int = 0, left_out: Iterable[str] = ()
    ) -> list[Output]:
        """Announce the refinement of the round just decided: the same members (the shell
        checks they are all still there; a member that left since is a reason not to refine),
        ``graph`` for the new round id, ``refine.m`` points, and in the announce the refined
        round's id, digest and result positions, never the zoomed window (mpccsas/refine.py)."""
        r = self._round
        refine = self.params.refine
        if not self.refinable() or r is None or refine is None:
            raise LocalProtocolError("nothing to refine: no round was just decided, or the zone does not refine",
                                     round_id=None, sender=None, phase=self.phase.value)  # fmt: skip
        refines = Refinement(r.announce.round_id, r.digest, r.positions, refine.span, r.offset)
        return self._open(r.plan.members, graph, now, epoch, refines, tuple(sorted(set(left_out))))

    def _open(self, names: tuple[str, ...], graph: Digraph, now: float, epoch: int,
              refines: Refinement | None, left_out: tuple[str, ...] = ()) -> list[Output]:  # fmt: skip
        sub = Digraph.from_edges(names, {v: [t for t in graph.out.get(v, ()) if t in names] for v in names})
        dummy: str | None = None
        if sub.sinks():
            if self.dummy_id is None:
                raise LocalProtocolError(f"members {list(sub.sinks())} have no out-neighbour and no dummy is set",
                                         round_id=None, sender=None, phase=self.phase.value)  # fmt: skip
            sub = sub.with_dummy(self.dummy_id)
            dummy = self.dummy_id
        p = self.params
        out = {v: tuple(sub.out[v]) for v in names}
        try:
            root, round_seats = seats(names, out, dummy, self._next_round, p.mask is not MaskMode.AFFINE)
            announce = self._announce(names, root, dummy, epoch, refines, left_out)
        except ValueError as exc:  # an epoch or member set a message cannot carry
            raise LocalProtocolError(f"cannot announce: {exc}", round_id=self._next_round, sender=None,
                                     phase=self.phase.value) from exc  # fmt: skip
        if p.arithmetic is Arithmetic.RING:
            try:
                ring.check_capacity(ring.FixedPoint(p.frac_bits), max_abs_value=mask_bound(announce),
                                    parties=announce.n_contributors)  # fmt: skip
            except ConfigError as exc:
                raise LocalProtocolError(str(exc), round_id=announce.round_id, sender=None,
                                         phase=self.phase.value) from exc  # fmt: skip
        output: list[Output] = self._abort("superseded by a newer round") if self.in_progress() else []
        self._next_round += 1
        plan = RoundPlan(announce, names, out, dummy)
        self._seated = {rid: v for rid, v in self._seated.items() if rid >= announce.round_id - 2}
        self._seated[announce.round_id] = plan.contributors
        self._round = _Collect(plan, Phase.COLLECTING, now + p.timeout_s, now, codec.announce_digest(announce))
        output.append(announce)
        # Each seat carries the announce: a member takes the whole invitation from one frame.
        output.extend(dataclasses.replace(seat, announce=announce) for seat in round_seats)
        return output

    def _announce(
        self, names: tuple[str, ...], root: bytes, dummy: str | None, epoch: int, refines: Refinement | None,
        left_out: tuple[str, ...] = (),
    ) -> Announce:  # fmt: skip
        p = self.params
        m = p.grid.m if refines is None or p.refine is None else p.refine.m
        return Announce(
            round_id=self._next_round, zone=p.zone, base=self.base_id, n_members=len(names), leader=names[0],
            members_digest=roster.members_digest(names), roster=root,
            n_contributors=len(names) + (dummy is not None), dummy=dummy,
            grid_lo_kmh=p.grid.lo_kmh, grid_hi_kmh=p.grid.hi_kmh, grid_m=m,
            arithmetic=p.arithmetic, frac_bits=p.frac_bits, mask=p.mask,
            affine_a=p.affine_a, affine_b=p.affine_b, timeout_s=p.timeout_s, epoch=epoch,
            cost_bound=p.cost_bound, refines=refines, vertex=p.vertex, left_out=left_out,
        )  # fmt: skip

    def handle(self, message: Message, now: float, sender: str | None = None) -> list[Output]:
        """Take an authenticated aggregate; anything else is a RemoteProtocolError."""
        r = self._round
        rid = getattr(message, "round_id", None)
        who = sender if sender is not None else getattr(message, "sender", None)

        def error(reason: str) -> RemoteProtocolError:
            return RemoteProtocolError(reason, round_id=rid, sender=who, phase=self.phase.value)

        if isinstance(message, Nack):
            return self._on_notice(message, r, error)
        if not isinstance(message, Aggregate):
            raise error(f"the base station does not accept {kind_of(message).value}")
        if r is None or message.round_id != r.announce.round_id:
            raise error("aggregate for a round that is not the current one")
        if message.announce_digest != r.digest:
            raise error("aggregate answers another announce of this round")
        if message.sender in r.sums:
            if np.array_equal(r.sums[message.sender], message.vector.array()):
                return []  # a repeat, harmless in any phase
            raise error("second, different aggregate from the same sender")
        if r.phase is not Phase.COLLECTING:
            raise error("aggregate after the round ended")
        a = r.announce
        if message.sender not in r.plan.contributors:
            raise error("aggregate from a node that is not a contributor this round")
        vec = message.vector
        if vec.dtype != a.dtype or len(vec) != a.grid_m:
            raise error(f"aggregate is {vec.dtype}[{len(vec)}], round needs {a.dtype}[{a.grid_m}]")
        r.sums[message.sender] = vec.array()
        accepted: list[Output] = (
            [Accepted(a.round_id, "aggregate", message.sender, tuple(vec.array().tolist()))] if self.transcript else []
        )
        if len(r.sums) < a.n_contributors:
            return accepted
        return [*accepted, *self._decide(r)]

    def _on_notice(self, n: Nack, r: _Collect | None, error: Callable[[str], RemoteProtocolError]) -> list[Output]:
        """A member's notice: it sits the round out (the round cannot complete: abort it now, so
        it is re-run without that member), or whom it still waits for (kept for the blame)."""
        if self.sealer is None or n.recipient != self.base_id:
            raise error("nack not for this base station")
        if r is None or n.round_id != r.announce.round_id or n.sender not in r.plan.contributors:
            raise error("notice from a node that is not a contributor this round")
        bound = Binding("nack", self.sealer.zone, n.round_id, n.sender, self.base_id, r.digest)
        try:
            got = notice.decode(self.sealer.unseal(bound, n.sealed))
        except (AuthError, CodecError) as exc:
            raise error(f"notice rejected: {exc}") from exc
        if got.sits_out:
            r.sat_out.add(n.sender)
            if r.phase is Phase.COLLECTING:
                return self._abort(f"sat out: {n.sender}")
            return []
        if any(v not in r.plan.members or v == n.sender for v in got.waits_for):
            raise error("notice names a node that is not a member this round")
        r.waits.setdefault(n.sender, got)
        return []

    def sat_out(self) -> tuple[str, ...]:
        """Who told us they sit the current (or last) round out."""
        return () if self._round is None else tuple(sorted(self._round.sat_out))

    def member_left(self, member: str, now: float) -> list[Output]:
        """A member vanished: the current round cannot complete correctly, so abort it (and a
        decided round it was in is not refined)."""
        r = self._round
        if r is not None and r.phase is Phase.COLLECTING and member in r.plan.members:
            return self._abort(f"member {member} left")
        if r is not None and r.phase is Phase.DONE and member in r.plan.members:
            r.member_gone = True
        return []

    def tick(self, now: float) -> list[Output]:
        r = self._round
        if r is not None and r.phase is Phase.COLLECTING and now > r.deadline:
            missing = sorted(set(r.plan.contributors) - set(r.sums))
            return self._abort(f"deadline passed; missing {', '.join(missing[:5])}")
        return []

    def snapshot(self) -> tuple[object, ...]:
        """A summary of the state (phase, round, who has reported); tests use it."""
        r = self._round
        return (self.phase, self._next_round, () if r is None else tuple(sorted(r.sums)))

    def suspects(self) -> tuple[str, ...]:
        """Who stalled the current round, from whose aggregates are missing and what their
        senders told us (mpccsas/notice.py); never more names than missing aggregates.

        A missing contributor that told us whom it still waits for is not at fault: the blame
        for a group key it lacks (or that did not match a share's) goes to the leader, and for
        shares follows its notice to their senders, and on through any of them that is missing
        and waiting too, to the first that is not (it withheld, or said nothing); where notices
        only lead round in a circle, to whom the member's own notice names. One that said nothing is named
        itself (it kept its aggregate back, or lost it on the way). Of these, the ones most
        missing aggregates lead to are named. One that sat the round out by policy, and the
        dummy (the base station's own service), are never named."""
        r = self._round
        if r is None:
            return ()
        plan = r.plan
        missing = [c for c in plan.contributors if c not in r.sums and c not in r.sat_out]
        waiting = {y: r.waits[y] for y in missing if y in r.waits}
        votes: dict[str, int] = {}
        for y in missing:
            for v in _roots(y, waiting, plan.announce.leader):
                votes[v] = votes.get(v, 0) + 1
        for v in {plan.dummy or "", *r.sat_out}:  # a sat-out member another's notice names, too
            votes.pop(v, None)
        if not votes:
            return ()
        top = max(votes.values())
        return tuple(sorted(v for v, n in votes.items() if n == top)[: len(missing)])

    def missing(self) -> tuple[str, ...]:
        r = self._round
        return () if r is None else tuple(sorted(set(r.plan.contributors) - set(r.sums)))

    @staticmethod
    def _total(r: _Collect) -> AnyVec:
        parts = [r.sums[c] for c in sorted(r.sums)]
        if r.announce.arithmetic is Arithmetic.RING:
            total = np.zeros(r.announce.grid_m, dtype=np.uint64)
            for p in parts:
                total += p  # wraps mod 2^64
            return total
        return np.asarray(np.sum(np.stack(parts), axis=0), dtype=np.float64)

    def _decide(self, r: _Collect) -> list[Output]:
        a = r.announce
        total = self._total(r)
        # In the ring the masked aggregate is a signed (two's complement) fixed-point vector.
        # Every position at the minimum goes back: the vehicles, who know the permutation, apply
        # the highest-speed rule, so the base station breaks no tie and learns no order.
        values = total.view(np.int64) if a.arithmetic is Arithmetic.RING else total
        positions = tuple(int(i) for i in np.flatnonzero(values == values.min()))
        r.phase = Phase.DONE
        r.positions = positions
        # The masks a vertex round may use keep the grid order: the offset is the members' sum's.
        r.offset = vertex.offset(values, positions[-1]) if a.vertex else None
        return [Result(a.round_id, positions, r.digest, r.offset), Decided(a.round_id, positions, r.plan.members)]

    def _abort(self, reason: str) -> list[Output]:
        r = self._round
        assert r is not None
        r.phase = Phase.ABORTED
        reason = reason[:256]
        return [Abort(r.announce.round_id, reason), RoundFailed(r.announce.round_id, reason)]

    def aggregate_curve(self) -> NDArray[np.float64] | None:
        """The decoded masked aggregate of a decided round: what the base station can see."""
        r = self._round
        if r is None or r.phase is not Phase.DONE:
            return None
        total = self._total(r)
        if r.announce.arithmetic is Arithmetic.RING:
            return ring.FixedPoint(r.announce.frac_bits).decode(total.view(np.uint64))
        return np.asarray(total, dtype=np.float64)


def _roots(member: str, waiting: dict[str, notice.Notice], leader: str) -> set[str]:
    """Where the blame for ``member``'s missing aggregate ends: the leader for a member that
    waits for the group key; else follow whom each waiting member said it waits for, through
    members that are waiting too, to those that are not (see BaseStationMachine.suspects);
    ``member`` itself if it said nothing."""
    roots: set[str] = set()
    seen: set[str] = set()
    stack = [member]
    while stack:
        v = stack.pop()
        if v in seen:
            continue
        seen.add(v)
        got = waiting.get(v)
        if got is None:
            roots.add(v)
        elif got.key:
            roots.add(leader)  # a member without the round's key shares with nobody
        else:
            stack.extend(got.waits_for)
    return roots or set(waiting[member].waits_for)
