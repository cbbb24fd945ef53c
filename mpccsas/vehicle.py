"""The vehicle's and the dummy vehicle's round state machines (sans-IO).

``handle(message, now)`` returns the messages to send and events for the shell; ``tick(now)``
enforces the deadline. Both are tolerant of arrival order (a share that arrives before its
round's announce is buffered), of exact duplicates (ignored) and reject stale rounds, unknown
senders, wrong lengths and illegal (phase, message) pairs with a RemoteProtocolError.

Per round a vehicle: evaluates its cost on the announced grid, applies the round's mask,
encodes it in the ring (or keeps reals in the paper mode), splits it into deg+ + 1 shares, keeps
one, seals one to each out-neighbour; once every in-neighbour's share is in it sends the sum of
what it kept and received to the base station; the result's index maps back to a speed.
The dummy does the same with no secret of its own: it only sums what its in-neighbours sent.

Lost shares (a radio hop drops packets): a member still waiting for a share or the group key
``resend_s`` after the round began sends a :class:`Nack` to each peer that owes it one, and
again every ``resend_s`` (by default adapted to how long shares have been taking to arrive);
the peer answers with the very same sealed bytes (at most ``MAX_RESENDS`` times per peer and
round). Nothing is recomputed, so a resend reveals nothing and a round never mixes two
versions of a share.
"""

from __future__ import annotations

import functools
import itertools
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray

from . import codec, masks, refine, ring, roster, sharing, vertex
from .binding import NO_DIGEST, Binding, digest
from .errors import AuthError, CodecError, LocalProtocolError, MpccsasError, RemoteProtocolError
from .events import Accepted, Advice, Clipped, Output, Phase, Refused, Rejected, RoundFailed, Sealer
from .grid import SpeedGrid
from .messages import (
    Abort,
    Aggregate,
    Announce,
    AnyVec,
    Arithmetic,
    GroupKey,
    Kind,
    MaskMode,
    Message,
    Nack,
    Result,
    Seat,
    Share,
    Vector,
    kind_of,
)
from .notice import Notice
from .policy import Policy

F64 = NDArray[np.float64]
CostFn = Callable[[F64], F64]

MAX_BUFFERED = 1024
IN_PROGRESS = (Phase.AWAITING_KEY, Phase.SHARING, Phase.AWAITING_RESULT)
WAITING = (Phase.AWAITING_KEY, Phase.SHARING)
"""Phases in which a member waits for its peers' shares or key (and nacks them when late)."""
RESEND_FRACTION = 0.125
"""Default ``resend_s`` as a fraction of the announced timeout: seven nacks fit in a round."""
RESEND_MIN_S = 0.05
WAIT_SAMPLES = 16
MAX_EARLY_SEATS = 4
"""Seats kept per round before its announce, and rounds kept (a forged one must not take the
genuine one's slot: every candidate is checked once the roster root is known)."""
MAX_RESENDS = 8
"""Resends a member owes one peer per round: a peer that nacks more is rejected, so a
misbehaving member cannot make another flood the radio."""
COMPLAIN_AT = 0.75
"""How far into its round (a fraction of the timeout) a member still waiting for a peer tells
the base station whom it waits for (mpccsas/notice.py): before the base station's deadline."""
CONFIRM_BYTES = 32
MAX_ROUNDS_AHEAD = 2**20
"""How far past the last announced round an early seat may be (ids come from the base
station's clock in ms, so a restarted base jumps ahead by its downtime)."""
EARLY_AHEAD_MS = 5_000
"""How far past the last announced round an early share or key may be: a peer is at most a
round or two ahead of us, and round ids are the base's clock in ms."""
MAX_EARLY_ROUNDS_PER_SENDER = 4
"""Rounds one sender may hold early shares or keys for: every early share is opened first, so
only a genuine member fills the buffer, but one member must not squat everyone's slots."""
FRESH_ROUND_MS = 10_000
"""With no announce yet, a round id more than this below or ahead of the shell's clock hint
(``clock_ms``) is refused: a fresh machine (a restart, each corridor zone) must not adopt a
replayed old round."""


def round_mask(announce: Announce, group_key: bytes | None) -> masks.Mask:
    """The mask a member applies in ``announce``'s round (``group_key``: the member set's key,
    for the group masks)."""
    if announce.mask is MaskMode.AFFINE:
        return masks.Mask(masks.AffineMap(announce.affine_a, announce.affine_b))
    if group_key is None:
        raise LocalProtocolError(
            "round uses a group mask but no group key is known",
            round_id=announce.round_id, sender=announce.base, phase=Phase.IDLE.value,
        )  # fmt: skip
    return masks.derive_mask(
        group_key, announce.round_id, announce.grid_m, permute=announce.mask is MaskMode.GROUP_PERMUTED
    )


def key_confirmation(announce_digest: bytes, key: bytes) -> bytes:
    """What every share of a group-masked round carries of the round's group key: a member under
    another key (a leader that split the key, or a member that lies about it) refuses the share
    instead of summing vectors under two masks. One-way, bound to the round's announce."""
    return digest(b"mpccsas/groupkey-confirm\0" + announce_digest + key)


def seat_problem(a: Announce, seat: Seat, me: str) -> str | None:
    """Why ``seat`` is not ``me``'s place in ``a``'s roster (None: it is).

    Checks the Merkle path of the seat and of every place it names; that every out- and
    in-neighbour has a place; that the base station sits nowhere in it and the dummy only where
    the announce declares it (last, as a sink that sends no shares); that the ids of every place
    the seat proves, ours included, ascend with their indices (the roster is sorted, so the
    leader at index 0 is the smallest id); and, in group-masked rounds, the leader's place and
    the leader's own member list (sorted, itself first, as long as the announce says)."""
    if seat.node != me or seat.round_id != a.round_id:
        return "seat for another node or round"
    own = roster.leaf(seat.index, me, roster.detail(seat.out, seat.ins))
    if roster.root_from(own, seat.index, a.n_contributors, seat.path) != a.roster:
        return "seat does not prove itself against the announce's roster"
    places: dict[str, int] = {}
    for place in seat.places:
        leaf = roster.leaf(place.index, place.node, place.detail)
        if roster.root_from(leaf, place.index, a.n_contributors, place.path) != a.roster:
            return f"place of {place.node} does not prove itself against the roster"
        places[place.node] = place.index
    if any(t not in places for t in seat.out):
        return "an out-neighbour has no place in the roster"
    if any(t not in places for t in seat.ins):
        return "an in-neighbour has no place in the roster"
    named = {*seat.out, *seat.ins, *seat.members, *places, a.leader}
    if a.base in named or me == a.base:
        return "the base station is named in the seat"
    if a.dummy is not None:
        if a.dummy in seat.ins or a.dummy in seat.members or a.dummy == a.leader:
            return "the dummy is named as a member"
        if (me == a.dummy and seat.index != a.n_contributors - 1) or places.get(a.dummy, a.n_contributors - 1) != (
            a.n_contributors - 1
        ):
            return "the dummy sits last in the roster"
    held = {v: i for v, i in places.items() if v != a.dummy}
    if me != a.dummy:
        held[me] = seat.index
    ordered = sorted(held.items(), key=lambda item: item[1])
    if any(i >= a.n_members for _, i in ordered) or len({i for _, i in ordered}) != len(ordered):
        return "a member's place is outside the member count, or shared"
    if any(u >= v for (u, _), (v, _) in itertools.pairwise(ordered)):
        return "the roster's ids do not ascend with their places"
    if a.mask is not MaskMode.AFFINE and me != a.dummy:
        if me == a.leader:
            members = seat.members
            if (seat.index != 0 or len(members) != a.n_members or members[:1] != (me,)
                    or any(u >= v for u, v in itertools.pairwise(members))
                    or roster.members_digest(members) != a.members_digest):  # fmt: skip
                return "the leader's seat does not list the announced members"
        elif places.get(a.leader) != 0:  # and its id below ours: the ids ascend (above)
            return "the leader has no place at the roster's head"
    return None


@functools.lru_cache(maxsize=16)
def grid_speeds(lo_kmh: float, hi_kmh: float, m: int) -> F64:
    """A round's grid, read-only and shared: the same few grids come round after round."""
    speeds = np.linspace(lo_kmh, hi_kmh, m)
    speeds.flags.writeable = False
    return speeds


def mask_bound(announce: Announce) -> float:
    """The largest |masked cost| any member may contribute in this round, in cost units."""
    if announce.mask is MaskMode.AFFINE:
        return masks.AffineMap(announce.affine_a, announce.affine_b).bound(announce.cost_bound)
    return masks.max_mask_bound(announce.cost_bound)


def encode_masked(announce: Announce, mask: masks.Mask, values: F64) -> NDArray[np.uint64]:
    """A member's ring vector for the round: mask (affine, then the permutation if any) and
    fixed-point encode."""
    return ring.FixedPoint(announce.frac_bits).encode(mask.apply(values))


@dataclass(slots=True)
class _Round:
    announce: Announce
    phase: Phase
    deadline: float
    expected: frozenset[str]
    digest: bytes = NO_DIGEST
    """codec.announce_digest of the announce: every share, aggregate and result is bound to it."""
    kept: AnyVec | None = None
    received: dict[str, bytes] = field(default_factory=dict)  # sender -> sealed (for dup checks)
    vectors: dict[str, AnyVec] = field(default_factory=dict)
    mask: masks.Mask | None = None
    ended_by: Message | None = None
    values: F64 | None = None
    """Our cost on the round's grid (clipped), kept while we wait for the group key."""
    key_from: bytes | None = None
    """The sealed group key we took this round (a repeat is harmless, another one is not)."""
    seat: Seat | None = None
    """Our place in the round (None until it came, and for a round we only observe)."""
    sent: dict[str, list[Share | GroupKey]] = field(default_factory=dict)
    """What we sent each peer this round, kept as sent: a nack gets the same bytes again."""
    resent: dict[str, int] = field(default_factory=dict)
    nack_at: float = float("inf")
    """When we next nack the peers we still wait for."""
    started: float = 0.0
    nacks: int = 0
    """Nack rounds so far (a round that needed none measures how long shares take)."""
    group_key: bytes | None = None
    """The group key our mask came from (a refinement of this round reuses it)."""
    speeds: F64 | None = None
    """A refinement round's zoomed grid, which we worked out ourselves (None: the announced grid)."""
    refine_problem: str | None = None
    """Why we cannot take part in this refinement round (we sit it out), or None."""
    confirm: bytes | None = None
    """key_confirmation of our group key (group masks), once we hold the key."""
    unconfirmed: dict[str, bytes] = field(default_factory=dict)
    """Sender -> the key confirmation its share carried, while we wait for the key ourselves."""
    other_key: set[str] = field(default_factory=set)
    """Senders whose shares came under another group key than ours (refused)."""
    complain_at: float = float("inf")
    """When we tell the base station whom we still wait for (once)."""


class ParticipantMachine:
    """Shared machinery of vehicles and the dummy: round tracking, buffering, aggregation."""

    def __init__(
        self,
        node_id: str,
        base_id: str,
        sealer: Sealer,
        *,
        resend_s: float | None = None,
        clock_ms: Callable[[], int] | None = None,
    ) -> None:
        """``clock_ms``: the shell's wall clock in ms (round ids are the base's); until the
        first announce only round ids within FRESH_ROUND_MS of it are taken (None: any)."""
        if resend_s is not None and not resend_s > 0:
            raise ValueError(f"resend_s must be > 0, got {resend_s}")
        self.node_id = node_id
        self.base_id = base_id
        self.resend_s = resend_s
        """How long a member waits for a peer's share or key before it nacks (None: a fraction
        of the announced timeout)."""
        self.transcript = False
        """When set, every accepted message also yields an :class:`Accepted` event."""
        self._sealer = sealer
        self._clock_ms = clock_ms
        self._round: _Round | None = None
        self._last_round_id = -1
        self._buffer: dict[tuple[int, str, str], Share | GroupKey] = {}
        self._early_seats: dict[int, list[Seat]] = {}
        self._waits: deque[float] = deque(maxlen=WAIT_SAMPLES)
        """How long the shares of our last rounds took to arrive (those that needed no nack)."""

    # ------------------------------------------------------------ introspection
    @property
    def phase(self) -> Phase:
        return Phase.IDLE if self._round is None else self._round.phase

    @property
    def round_id(self) -> int | None:
        return None if self._round is None else self._round.announce.round_id

    def _error(self, reason: str, message: Message | None = None, sender: str | None = None) -> RemoteProtocolError:
        rid = getattr(message, "round_id", None) if message is not None else self.round_id
        who = sender if sender is not None else getattr(message, "sender", None)
        return RemoteProtocolError(reason, round_id=rid, sender=who, phase=self.phase.value)

    # ------------------------------------------------------------ entry points
    def handle(self, message: Message, now: float, sender: str | None = None) -> list[Output]:
        """Feed one authenticated message. ``sender`` is the envelope's authenticated signer
        (the shell passes it; base-station messages must come from the base)."""
        if isinstance(message, (Announce, Seat, Result, Abort)) and sender is not None and sender != self.base_id:
            raise self._error(f"{kind_of(message).value} not from the base station", message, sender)
        rid = message.round_id
        if isinstance(message, Announce):
            return self._on_announce(message, now)
        if isinstance(message, Seat) and message.announce is not None:
            current = self._round
            if current is None or rid >= current.announce.round_id:
                # The seat brings its round's announce (a repeat of the current one is a no-op).
                return [*self._on_announce(message.announce, now), *self._handle(message, now, sender)]
        return self._handle(message, now, sender)

    def _handle(self, message: Message, now: float, sender: str | None) -> list[Output]:
        rid = message.round_id
        if isinstance(message, Seat) and (self._round is None or rid > self._round.announce.round_id):
            if rid <= self._last_round_id:
                raise self._error("stale seat", message, sender)
            return self._buffer_seat(message)
        if rid <= self._last_round_id and (self._round is None or rid != self._round.announce.round_id):
            raise self._error("stale round", message, sender)
        if self._round is None or rid > self._round.announce.round_id:
            if isinstance(message, (Share, GroupKey, Nack)):
                return self._buffer_early(message)
            raise self._error(f"{kind_of(message).value} for a round not announced", message, sender)
        handler = _TABLE.get((self._round.phase, kind_of(message)))
        if handler is None:
            raise self._error(f"{kind_of(message).value} is illegal in this phase", message, sender)
        return handler(self, message, now)

    def deadline(self) -> float | None:
        """When :meth:`tick` next has something to do (None: nothing pending)."""
        r = self._round
        if r is not None and r.phase in WAITING:
            return min(r.deadline, r.nack_at, r.complain_at)
        if r is not None and r.phase in IN_PROGRESS:
            return r.deadline
        return None

    def tick(self, now: float) -> list[Output]:
        r = self._round
        if r is not None and r.phase in IN_PROGRESS and now > r.deadline:
            r.phase = Phase.ABORTED
            return [RoundFailed(r.announce.round_id, "deadline passed")]
        out: list[Output] = []
        if r is not None and r.phase in WAITING and now >= r.complain_at:
            r.complain_at = float("inf")
            out.append(self._notice(r, self._waits_for(r)))
        if r is not None and r.phase in WAITING and now >= r.nack_at:
            r.nack_at = now + self._resend_after(r.announce)
            r.nacks += 1
            out.extend(self._nack(r, peer) for peer in self._owed(r))
        return out

    def _resend_after(self, a: Announce) -> float:
        """``resend_s`` if set; else twice the longest of our recent rounds' waits for their
        shares (those that needed no nack), within [RESEND_MIN_S, timeout / 8]. The longest,
        not a typical one: in a group-masked round the leader seals the key to one member after
        another, so the last ones wait several times the median, and a nack sent on a late but
        not lost frame only adds load where it is already slow."""
        if self.resend_s is not None:
            return self.resend_s
        cap = a.timeout_s * RESEND_FRACTION
        if len(self._waits) < 3:
            return cap
        return min(max(2.0 * max(self._waits), RESEND_MIN_S), cap)

    def _owed(self, r: _Round) -> list[str]:
        """Who still owes us a share (or, while we wait for it, the group key)."""
        if r.phase is Phase.AWAITING_KEY:
            return [r.announce.leader]
        return sorted(r.expected - set(r.vectors) - r.other_key)

    def _waits_for(self, r: _Round) -> Notice:
        """What we tell the base station we still wait for: the group key (we lack it, or a
        share came under another key than ours: the leader's doing, unless its sender lied),
        and the senders of shares that are missing. The leader itself names the senders whose
        key did not match its own."""
        lead = r.announce.leader
        key = lead != self.node_id and (r.phase is Phase.AWAITING_KEY or bool(r.other_key))
        who = set(r.expected - set(r.vectors))
        if key:
            who -= r.other_key
        return Notice(tuple(sorted(who - {self.node_id})), key)

    def _notice(self, r: _Round, notice: Notice) -> Nack:
        """A notice to the base station (mpccsas/notice.py), sealed to it like a nack."""
        a = r.announce
        bound = Binding("nack", self._sealer.zone, a.round_id, self.node_id, a.base, r.digest)
        return Nack(a.round_id, self.node_id, a.base, self._sealer.seal(bound, notice.encode()))

    def _nack(self, r: _Round, peer: str) -> Nack:
        bound = Binding("nack", self._sealer.zone, r.announce.round_id, self.node_id, peer, r.digest)
        return Nack(r.announce.round_id, self.node_id, peer, self._sealer.seal(bound, b""))

    # ------------------------------------------------------------ handlers
    def _on_announce(self, a: Announce, now: float) -> list[Output]:
        current = self._round
        if current is not None and a.round_id == current.announce.round_id:
            if a == current.announce:
                return []
            raise self._error("conflicting announce for the current round", a)
        if a.round_id <= self._last_round_id or self._far_from_clock(a.round_id):
            raise self._error("stale announce", a)
        if a.base != self.base_id:
            raise self._error(f"announce names base {a.base!r}", a)
        if a.zone != self._sealer.zone:
            raise self._error(f"announce is for zone {a.zone!r}", a)
        self._last_round_id = a.round_id
        out: list[Output] = [Accepted(a.round_id, "announce", a.base)] if self.transcript else []
        fresh = _Round(a, Phase.AWAITING_SEAT, now + a.timeout_s, frozenset(), codec.announce_digest(a))
        out.extend(self._carry(current, fresh, now))
        if current is not None and current.phase in IN_PROGRESS:
            out.append(RoundFailed(current.announce.round_id, "superseded by a newer round"))
        self._drop_buffer_below(a.round_id)
        self._round = fresh
        for seat in self._early_seats.pop(a.round_id, []):
            if seat_problem(a, seat, self.node_id) is None:
                out.extend(self._on_seat(seat, now))
                break
        self._early_seats = {rid: v for rid, v in self._early_seats.items() if rid > a.round_id}
        return out

    def _on_seat(self, seat: Seat, now: float) -> list[Output]:
        r = self._current()
        a = r.announce
        problem = seat_problem(a, seat, self.node_id)
        if problem is not None:
            raise self._error(problem, seat, a.base)
        out: list[Output] = [Accepted(a.round_id, "seat", a.base)] if self.transcript else []
        refusal = self._refusal(a, seat)
        if refusal is not None:
            # Refused rounds are followed as an observer. The base station is told only that we
            # sit it out: the same notice at the same moment whatever the reason.
            r.phase = Phase.IDLE
            return [*out, Refused(a.round_id, refusal), self._notice(r, Notice())]
        r.seat, r.expected, r.phase = seat, frozenset(seat.ins), Phase.SHARING
        r.started, r.nack_at = now, now + self._resend_after(a)
        r.complain_at = r.deadline - (1.0 - COMPLAIN_AT) * a.timeout_s
        out.extend(self._start(r))
        for key in sorted(k for k in self._buffer if k[0] == a.round_id):
            share = self._buffer.pop(key)
            try:
                out.extend(self.handle(share, now))
            except MpccsasError as exc:
                out.append(Rejected(share.round_id, share.sender, str(exc)))
        out.extend(self._maybe_aggregate(r, now))
        return out

    def _on_repeat_seat(self, seat: Seat, now: float) -> list[Output]:
        r = self._current()
        if r.seat == seat:
            return []
        raise self._error("a second, different seat this round", seat, r.announce.base)

    def _buffer_seat(self, seat: Seat) -> list[Output]:
        """A seat before its announce (they travel on separate keys): kept, a few per round,
        until the announce says which one proves itself."""
        if seat.node != self.node_id:
            raise self._error("seat for another node", seat, self.base_id)
        if self._last_round_id >= 0 and seat.round_id > self._last_round_id + MAX_ROUNDS_AHEAD:
            raise self._error("seat for a round too far ahead", seat, self.base_id)
        if self._far_from_clock(seat.round_id):
            raise self._error("seat for a round far from this node's clock", seat, self.base_id)
        held = self._early_seats.setdefault(seat.round_id, [])
        if seat not in held:
            if len(held) >= MAX_EARLY_SEATS or len(self._early_seats) > MAX_EARLY_SEATS:
                raise self._error("early-seat buffer full", seat, self.base_id)
            held.append(seat)
        return []

    def _on_share(self, s: Share, now: float) -> list[Output]:
        r = self._current()
        if s.recipient != self.node_id:
            raise self._error("share addressed to another node", s)
        if s.sender not in r.expected:
            raise self._error("share from a node that is not an in-neighbour this round", s)
        if s.sender in r.received:
            if r.received[s.sender] == s.sealed:
                return []
            raise self._error("second, different share from the same sender", s)
        a = r.announce
        try:
            plain = self._sealer.unseal(self._share_binding(s, r.digest), s.sealed)
            confirm = b""
            if a.mask is not MaskMode.AFFINE:
                confirm, plain = plain[:CONFIRM_BYTES], plain[CONFIRM_BYTES:]
                if len(confirm) != CONFIRM_BYTES:
                    raise CodecError("share carries no group key confirmation")
            vec = codec.decode_vector(plain)
        except (AuthError, CodecError) as exc:
            raise self._error(f"share rejected: {exc}", s) from exc
        if vec.dtype != a.dtype or len(vec) != a.grid_m:
            raise self._error(f"share is {vec.dtype}[{len(vec)}], round needs {a.dtype}[{a.grid_m}]", s)
        r.received[s.sender] = s.sealed
        if confirm and not self._key_matches(r, s.sender, confirm):
            r.other_key.add(s.sender)
            raise self._error("share under another group key than ours", s)
        r.vectors[s.sender] = vec.array()
        accepted = [Accepted(s.round_id, "share", s.sender, tuple(vec.array().tolist()))] if self.transcript else []
        return [*accepted, *self._maybe_aggregate(r, now)]

    def _on_group_key(self, g: GroupKey, now: float) -> list[Output]:
        r = self._current()
        if r.key_from is not None:
            if r.key_from == g.sealed:
                return []  # a repeat
            raise self._error("second, different group key this round", g)
        if g.recipient != self.node_id or g.sender != r.announce.leader:
            raise self._error("group key not from the member set's leader", g)
        try:
            key = self._sealer.unseal(self._share_binding(g, r.digest), g.sealed)
        except AuthError as exc:
            raise self._error(f"group key rejected: {exc}", g) from exc
        if len(key) != masks.GROUP_SECRET_BYTES:
            raise self._error("group key of the wrong length", g)
        r.key_from = g.sealed
        accepted = [Accepted(g.round_id, "groupkey", g.sender, tuple(key))] if self.transcript else []
        return [*accepted, *self._take_key(r, key, now)]

    def _take_key(self, r: _Round, key: bytes, now: float) -> list[Output]:
        raise self._error("this node takes no group key")

    def _key_matches(self, r: _Round, sender: str, confirm: bytes) -> bool:
        """Whether a share's group key confirmation is our key's (or, while we wait for the
        key, kept to be checked when it comes). The dummy holds no key: it checks nothing."""
        return True

    def _on_nack(self, n: Nack, now: float) -> list[Output]:
        r = self._current()
        seat = r.seat
        owes = set(seat.out) if seat is not None else set()
        if seat is not None and seat.members:  # the leader owes every member the group key
            owes |= set(seat.members) - {self.node_id}
        if n.recipient != self.node_id or n.sender not in owes:
            raise self._error("nack from a node we owe nothing this round", n)
        try:
            self._sealer.unseal(self._share_binding(n, r.digest), n.sealed)
        except AuthError as exc:
            raise self._error(f"nack rejected: {exc}", n) from exc
        sent = r.sent.get(n.sender)
        if not sent:
            return []  # not sent yet (we wait for the group key ourselves): it comes when we can
        if r.resent.get(n.sender, 0) >= MAX_RESENDS:
            raise self._error("too many nacks from this node this round", n)
        r.resent[n.sender] = r.resent.get(n.sender, 0) + 1
        return list(sent)

    def _buffer_current(self, s: Share | GroupKey, now: float) -> list[Output]:
        """A share or key of this round before our seat: kept until the seat is in."""
        return self._buffer_early(s)

    def _on_late_nack(self, n: Nack, now: float) -> list[Output]:
        """A nack once the round ended: the peer's copy of the end is on its way."""
        return []

    def _on_duplicate_share(self, s: Share, now: float) -> list[Output]:
        r = self._current()
        if r.received.get(s.sender) == s.sealed:
            return []
        raise self._error("share after this node already aggregated", s)

    def _on_result(self, res: Result, now: float) -> list[Output]:
        r = self._current()
        if res.announce_digest != r.digest:
            raise self._error("result does not answer this round's announce", res)
        if res.wire_indices[-1] >= r.announce.grid_m:
            raise self._error("result index outside the grid", res)
        if (res.offset is not None) != r.announce.vertex:
            raise self._error("result's vertex offset does not match the announce", res)
        r.phase = Phase.DONE
        r.ended_by = res
        accepted = ([Accepted(res.round_id, "result", self.base_id, index=res.wire_indices, offset=res.offset)]
                    if self.transcript else [])  # fmt: skip
        return [*accepted, *self._advice(r, res)]

    def _on_abort(self, ab: Abort, now: float) -> list[Output]:
        r = self._current()
        r.phase = Phase.ABORTED
        r.ended_by = ab
        accepted = [Accepted(ab.round_id, "abort", self.base_id)] if self.transcript else []
        return [*accepted, RoundFailed(ab.round_id, f"aborted by base: {ab.reason}")]

    def _on_repeat(self, msg: Message, now: float) -> list[Output]:
        """A result or abort after the round ended: only an exact repeat is harmless, and the
        base station's abort of a round our own deadline already ended is its confirmation."""
        r = self._current()
        if r.ended_by == msg:
            return []
        if isinstance(msg, Abort) and r.ended_by is None:
            r.ended_by = msg
            return []
        raise self._error(f"{kind_of(msg).value} conflicts with how the round ended", msg)

    def _on_observed(self, msg: Message, now: float) -> list[Output]:
        """The end of a round we only observed (not a member): nothing to do."""
        return []

    def snapshot(self) -> tuple[object, ...]:
        """A summary of the state (phase, round, progress, buffer); tests use it."""
        r = self._round
        progress = () if r is None else (r.announce.round_id, r.phase, tuple(sorted(r.vectors)))
        return (self.phase, self._last_round_id, progress, tuple(sorted(self._buffer)))

    # ------------------------------------------------------------ helpers
    def _current(self) -> _Round:
        assert self._round is not None
        return self._round

    def _buffer_early(self, s: Share | GroupKey | Nack) -> list[Output]:
        if isinstance(s, Nack):
            raise self._error("nack for a round not announced", s)
        what = kind_of(s).value
        if self._last_round_id >= 0 and s.round_id > self._last_round_id + EARLY_AHEAD_MS:
            raise self._error(f"{what} for a round too far ahead", s)
        if self._far_from_clock(s.round_id):
            raise self._error(f"{what} for a round far from this node's clock", s)
        if s.recipient != self.node_id:
            raise self._error(f"{what} addressed to another node", s)
        # Open it now: a forged share must not take the (round, sender) slot of the real one.
        # Its announce digest is checked when the round starts and it is handled for real.
        try:
            self._sealer.unseal(self._share_binding(s, NO_DIGEST), s.sealed, check_announce=False)
        except AuthError as exc:
            raise self._error(f"early {what} rejected: {exc}", s) from exc
        key = (s.round_id, s.sender, what)
        if key in self._buffer:
            if self._buffer[key] == s:
                return []
            raise self._error("second, different early share from the same sender", s)
        if len(self._buffer) >= MAX_BUFFERED:
            raise self._error("early-share buffer full", s)
        rounds = {k[0] for k in self._buffer if k[1] == s.sender}
        if s.round_id not in rounds and len(rounds) >= MAX_EARLY_ROUNDS_PER_SENDER:
            raise self._error("early-share buffer full for this sender", s)
        self._buffer[key] = s
        return []

    def _far_from_clock(self, round_id: int) -> bool:
        """Before any announce: whether ``round_id`` lies more than FRESH_ROUND_MS from the
        shell's clock hint (False without one, and once an announce set the stale line)."""
        if self._last_round_id >= 0 or self._clock_ms is None:
            return False
        return abs(round_id - self._clock_ms()) > FRESH_ROUND_MS

    def _share_binding(self, s: Share | GroupKey | Nack, digest: bytes) -> Binding:
        return Binding(kind_of(s).value, self._sealer.zone, s.round_id, s.sender, self.node_id, digest)

    def _drop_buffer_below(self, round_id: int) -> None:
        for key in [k for k in self._buffer if k[0] < round_id]:
            del self._buffer[key]

    def _maybe_aggregate(self, r: _Round, now: float) -> list[Output]:
        if r.phase is not Phase.SHARING or set(r.vectors) != r.expected:
            return []
        if r.expected and r.nacks == 0:
            self._waits.append(now - r.started)
        a = r.announce
        parts = [r.vectors[s] for s in sorted(r.vectors)]
        if r.kept is not None:
            parts.append(r.kept)
        if a.arithmetic is Arithmetic.RING:
            total: AnyVec = sharing.recombine(parts) if parts else np.zeros(a.grid_m, np.uint64)
        else:
            total = sharing.recombine_real(parts) if parts else np.zeros(a.grid_m)
        r.phase = Phase.AWAITING_RESULT
        return [Aggregate(a.round_id, self.node_id, Vector.of(total), a.base, r.digest)]

    def _refusal(self, a: Announce, seat: Seat) -> str | None:
        """Why this node takes no part in ``a`` seated at ``seat`` (its policy), or None."""
        return None

    def _carry(self, prev: _Round | None, fresh: _Round, now: float) -> list[Output]:
        """What a new round takes over from the one it follows (a refinement: the zoomed grid
        and the group key); may end ``prev`` first. Nothing, for the dummy."""
        return []

    def _start(self, r: _Round) -> list[Output]:
        return []

    def _advice(self, r: _Round, res: Result) -> list[Output]:
        return []


# Any: each handler takes the one message kind its table entry is keyed by.
_Handler = Callable[[ParticipantMachine, Any, float], list[Output]]
_TABLE: dict[tuple[Phase, Kind], _Handler] = {
    (Phase.SHARING, Kind.SHARE): ParticipantMachine._on_share,
    (Phase.AWAITING_KEY, Kind.SHARE): ParticipantMachine._on_share,
    (Phase.AWAITING_KEY, Kind.GROUPKEY): ParticipantMachine._on_group_key,
    (Phase.SHARING, Kind.GROUPKEY): ParticipantMachine._on_group_key,
    (Phase.AWAITING_RESULT, Kind.GROUPKEY): ParticipantMachine._on_group_key,
    (Phase.DONE, Kind.GROUPKEY): ParticipantMachine._on_group_key,
    (Phase.AWAITING_KEY, Kind.ABORT): ParticipantMachine._on_abort,
    (Phase.AWAITING_RESULT, Kind.SHARE): ParticipantMachine._on_duplicate_share,
    (Phase.DONE, Kind.SHARE): ParticipantMachine._on_duplicate_share,
    (Phase.AWAITING_RESULT, Kind.RESULT): ParticipantMachine._on_result,
    (Phase.DONE, Kind.RESULT): ParticipantMachine._on_repeat,
    (Phase.SHARING, Kind.ABORT): ParticipantMachine._on_abort,
    (Phase.AWAITING_RESULT, Kind.ABORT): ParticipantMachine._on_abort,
    (Phase.AWAITING_SEAT, Kind.SEAT): ParticipantMachine._on_seat,
    (Phase.AWAITING_SEAT, Kind.SHARE): ParticipantMachine._buffer_current,
    (Phase.AWAITING_SEAT, Kind.GROUPKEY): ParticipantMachine._buffer_current,
    (Phase.AWAITING_SEAT, Kind.NACK): ParticipantMachine._on_late_nack,
    (Phase.AWAITING_SEAT, Kind.RESULT): ParticipantMachine._on_observed,
    (Phase.AWAITING_SEAT, Kind.ABORT): ParticipantMachine._on_observed,
    (Phase.SHARING, Kind.SEAT): ParticipantMachine._on_repeat_seat,
    (Phase.AWAITING_KEY, Kind.SEAT): ParticipantMachine._on_repeat_seat,
    (Phase.AWAITING_RESULT, Kind.SEAT): ParticipantMachine._on_repeat_seat,
    (Phase.DONE, Kind.SEAT): ParticipantMachine._on_repeat_seat,
    (Phase.ABORTED, Kind.SEAT): ParticipantMachine._on_repeat_seat,
    (Phase.IDLE, Kind.RESULT): ParticipantMachine._on_observed,
    (Phase.IDLE, Kind.ABORT): ParticipantMachine._on_observed,
    (Phase.ABORTED, Kind.ABORT): ParticipantMachine._on_repeat,
    (Phase.AWAITING_KEY, Kind.NACK): ParticipantMachine._on_nack,
    (Phase.SHARING, Kind.NACK): ParticipantMachine._on_nack,
    (Phase.AWAITING_RESULT, Kind.NACK): ParticipantMachine._on_nack,
    (Phase.DONE, Kind.NACK): ParticipantMachine._on_late_nack,
    (Phase.ABORTED, Kind.NACK): ParticipantMachine._on_late_nack,
}
"""Legal (phase, kind) pairs for the current round; any other pair raises."""


class VehicleMachine(ParticipantMachine):
    """A member vehicle. ``cost`` maps grid speeds (km/h) to its private cost.

    ``draw`` supplies uniform ring elements (a CSPRNG in production); ``real_rng`` is only used
    by the paper's real-valued splitting.

    Group masks: the members agree on the round's key without the base station. The member
    set's leader (its smallest id) draws 32 fresh random bytes every round and seals them to
    every other member, bound to the round's announce, which the others wait for before they
    share. A key is never reused, so a vehicle that left cannot compute any later round's mask
    (the cost: one sealed message per member and one hop per round).

    ``cost`` is taken to be a pure function of speed (every model in mpccsas.emissions is): its
    checked vector is kept per grid and cost bound, and in affine rounds, whose mask is public
    and fixed, so is the encoded ring vector, since a member pays 10-20 us of CPU for each small
    numpy call when it wakes cold for a frame. ``pure_cost=False`` evaluates it every round.
    """

    def __init__(
        self,
        node_id: str,
        base_id: str,
        cost: CostFn,
        sealer: Sealer,
        draw: sharing.RingRandom,
        *,
        real_rng: np.random.Generator | None = None,
        policy: Policy | None = None,
        resend_s: float | None = None,
        pure_cost: bool = True,
        clock_ms: Callable[[], int] | None = None,
    ) -> None:
        super().__init__(node_id, base_id, sealer, resend_s=resend_s, clock_ms=clock_ms)
        self._cost = cost
        self._draw = draw
        self._real_rng = real_rng
        self._policy = policy
        self._pure_cost = pure_cost
        self._costs: dict[tuple[bytes, float], tuple[F64, int]] = {}
        """(grid bytes, cost bound) -> the checked, clipped vector and how many points were clipped."""
        self._encoded: dict[tuple[bytes, float, float, float, int], NDArray[np.uint64]] = {}
        """(grid bytes, cost bound, a, b, frac bits) -> an affine round's ring vector."""

    def _refusal(self, a: Announce, seat: Seat) -> str | None:
        policy = None if self._policy is None else self._policy.refusal(a, seat)
        if policy is not None:
            return policy
        if not seat.ins:  # (the dummy is never one: seat_problem)
            return "in_neighbours"  # whatever the policy: our aggregate would be our kept share alone
        return self._current().refine_problem

    # ------------------------------------------------------------ refinement (refine.py)
    def _carry(self, prev: _Round | None, fresh: _Round, now: float) -> list[Output]:
        """A refinement round: work out its zoomed grid from the refined round's answer and
        keep that round's group key. A member whose copy of the refined round's result got
        lost takes it from the announce (which came in its seat, MAC'd by the base like the result), adopting that
        round's advice first. Anything that does not add up (we did not share in that round,
        another member set, mask or grid, a result that differs from the one we got) makes
        us sit the refinement out, like a policy refusal."""
        ref = fresh.announce.refines
        if ref is None:
            return []
        problem = _refine_problem(prev, fresh.announce)
        if problem is not None or prev is None or prev.mask is None:
            fresh.refine_problem = problem or "refine_member"
            return []
        out: list[Output] = []
        if prev.phase is Phase.AWAITING_RESULT:
            out = self._on_result(Result(ref.round_id, ref.wire_indices, ref.announce_digest, ref.offset), now)
        index = max(prev.mask.grid_index(i) for i in ref.wire_indices)
        first = prev.announce
        grid = SpeedGrid(first.grid_lo_kmh, first.grid_hi_kmh, first.grid_m)
        fresh.speeds = refine.zoom(grid, index, ref.span, fresh.announce.grid_m).speeds()
        fresh.group_key = prev.group_key
        return out

    def _start(self, r: _Round) -> list[Output]:
        a = r.announce
        values, over = self._checked_cost(r)
        out: list[Output] = [Clipped(a.round_id, over)] if over else []
        r.values = values
        if a.mask is MaskMode.AFFINE:
            return [*out, *self._share(r, None)]
        if a.refines is not None:
            # The same members as the refined round, under the same group key: no key exchange.
            return [*out, *self._share(r, r.group_key)]
        if a.leader != self.node_id:
            r.phase = Phase.AWAITING_KEY  # the leader's key is on its way (or buffered)
            return out
        key = b"".join(int(x).to_bytes(8, "little") for x in self._draw(4))
        assert r.seat is not None
        for member in r.seat.members:
            if member != self.node_id:
                bound = Binding("groupkey", self._sealer.zone, a.round_id, self.node_id, member, r.digest)
                gk = GroupKey(a.round_id, self.node_id, member, self._sealer.seal(bound, key))
                r.sent.setdefault(member, []).append(gk)
                out.append(gk)
        return [*out, *self._share(r, key)]

    def _checked_cost(self, r: _Round) -> tuple[F64, int]:
        """Our cost on the round's grid, clipped to its bound, and the number of points clipped."""
        a = r.announce
        speeds = _speeds(r)
        key = (speeds.tobytes(), a.cost_bound)
        known = self._costs.get(key) if self._pure_cost else None
        if known is not None:
            return known
        values = np.asarray(self._cost(speeds), dtype=np.float64)
        if values.shape != speeds.shape or not np.all(np.isfinite(values)):
            raise LocalProtocolError("cost model returned a malformed vector", round_id=a.round_id,
                                     sender=self.node_id, phase=r.phase.value)  # fmt: skip
        over = int(np.count_nonzero(np.abs(values) > a.cost_bound))
        if over:
            # Clipped, never a reason to sit out: skipping rounds whose bound the cost exceeds
            # would let a base station bisect on cost_bound and read f(s) point by point.
            values = np.clip(values, -a.cost_bound, a.cost_bound)
        if self._pure_cost:
            values = values.copy()  # ours alone: the model may hand out an array it keeps
            values.flags.writeable = False
            if len(self._costs) >= _CACHED_GRIDS:
                self._costs.clear()  # a zone uses one grid (two with a refinement): rarely reached
            self._costs[key] = (values, over)
        return values, over

    def _encoded_masked(self, r: _Round, mask: masks.Mask) -> NDArray[np.uint64]:
        """Our masked ring vector; an affine round's is the same every round on the same terms."""
        a = r.announce
        assert r.values is not None
        if a.mask is not MaskMode.AFFINE or not self._pure_cost:
            return encode_masked(a, mask, r.values)
        key = (_speeds(r).tobytes(), a.cost_bound, a.affine_a, a.affine_b, a.frac_bits)
        vec = self._encoded.get(key)
        if vec is None:
            vec = encode_masked(a, mask, r.values)
            vec.flags.writeable = False
            if len(self._encoded) >= _CACHED_GRIDS:
                self._encoded.clear()
            self._encoded[key] = vec
        return vec

    def _take_key(self, r: _Round, key: bytes, now: float) -> list[Output]:
        if r.phase is not Phase.AWAITING_KEY:
            raise self._error("group key after this node already shared", None, r.announce.leader)
        r.phase = Phase.SHARING
        out = self._share(r, key)
        # Shares that came before the key: each must have been sealed under this very key.
        for sender, confirm in sorted(r.unconfirmed.items()):
            if confirm != r.confirm:
                r.other_key.add(sender)
                r.vectors.pop(sender, None)
                out.append(Rejected(r.announce.round_id, sender, "share under another group key than ours"))
        r.unconfirmed.clear()
        return [*out, *self._maybe_aggregate(r, now)]

    def _key_matches(self, r: _Round, sender: str, confirm: bytes) -> bool:
        if r.confirm is None:
            r.unconfirmed[sender] = confirm  # checked when the key comes (_take_key)
            return True
        return confirm == r.confirm

    def _share(self, r: _Round, key: bytes | None) -> list[Output]:
        """Mask our cost, split it into deg+ + 1 shares, keep one, seal one to each out-neighbour."""
        a = r.announce
        assert r.values is not None
        values = r.values
        r.mask = round_mask(a, key)
        r.group_key = key
        prefix = b""
        if key is not None:
            r.confirm = prefix = key_confirmation(r.digest, key)
        assert r.seat is not None
        outs = r.seat.out
        k = len(outs) + 1
        shares: list[AnyVec]
        if a.arithmetic is Arithmetic.RING:
            ring.check_capacity(ring.FixedPoint(a.frac_bits), max_abs_value=mask_bound(a), parties=a.n_contributors)
            shares = sharing.split(self._encoded_masked(r, r.mask), k, self._draw)
        else:
            masked = r.mask.apply(values)
            if self._real_rng is None:
                raise LocalProtocolError("real-valued splitting needs real_rng", round_id=a.round_id,
                                         sender=self.node_id, phase=r.phase.value)  # fmt: skip
            shares = sharing.split_real(masked, k, self._real_rng)
        r.kept = shares[0]
        out: list[Output] = []
        for recipient, share in zip(outs, shares[1:], strict=True):
            bound = Binding("share", self._sealer.zone, a.round_id, self.node_id, recipient, r.digest)
            sealed = self._sealer.seal(bound, prefix + codec.encode_vector(Vector.of(share)))
            msg = Share(a.round_id, self.node_id, recipient, sealed)
            r.sent.setdefault(recipient, []).append(msg)
            out.append(msg)
        return out

    def _advice(self, r: _Round, res: Result) -> list[Output]:
        assert r.mask is not None
        a = r.announce
        # The highest speed among the tied minima: the oracle's rule (optimum.argmin_highest).
        index = max(r.mask.grid_index(i) for i in res.wire_indices)
        speed = vertex.advised_speed(_speeds(r), index, res.offset or 0.0)
        if self._policy is not None and not self._policy.advice_allowed(speed):
            return [Refused(a.round_id, "advice_band")]
        return [Advice(a.round_id, speed, index, None if a.refines is None else a.refines.round_id)]


_CACHED_GRIDS = 8
"""Grids a vehicle keeps its cost vector for (see VehicleMachine)."""


def _speeds(r: _Round) -> F64:
    """The round's grid: a refinement's zoomed one, which we worked out ourselves, or the announced."""
    if r.speeds is not None:
        return r.speeds
    a = r.announce
    return grid_speeds(a.grid_lo_kmh, a.grid_hi_kmh, a.grid_m)


def _refine_problem(prev: _Round | None, a: Announce) -> str | None:
    """Why a member cannot take part in refinement ``a`` after its round ``prev`` (None: it can)."""
    ref = a.refines
    assert ref is not None
    if prev is None or prev.announce.round_id != ref.round_id or prev.digest != ref.announce_digest:
        return "refine_member"  # not in the refined round, or another announce of it
    first = prev.announce
    if first.refines is not None:
        return "refine_chain"  # one refinement per round, not a zoom into a zoom
    if (a.members_digest, a.n_members, a.leader) != (first.members_digest, first.n_members, first.leader):
        return "refine_members"  # round 1's key must not reach anyone new, nor be missing
    if (a.mask, a.arithmetic, a.grid_lo_kmh, a.grid_hi_kmh) != (first.mask, first.arithmetic, first.grid_lo_kmh,
                                                                first.grid_hi_kmh):  # fmt: skip
        return "refine_terms"
    if prev.phase is Phase.DONE:
        got = prev.ended_by
        if not isinstance(got, Result) or (got.wire_indices, got.offset) != (ref.wire_indices, ref.offset):
            return "refine_result"  # the announce contradicts the result we took
    elif prev.phase is not Phase.AWAITING_RESULT:
        return "refine_member"  # we did not share in it, or it ended without a result for us
    if ref.wire_indices[-1] >= first.grid_m or (ref.offset is not None) != first.vertex:
        return "refine_result"
    return None


class DummyMachine(ParticipantMachine):
    """The base station's dummy vehicle: out-neighbour of members that have none.

    It holds no secret (contributes zero) and never sees a result's meaning.
    """
