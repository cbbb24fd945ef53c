"""The protocol's wire messages: frozen dataclasses validated on construction.

Construction validates every field, so a message object that exists is well formed; the codec
(codec.py) holds the wire keys and the byte layout. Vectors are carried as :class:`Vector` (dtype tag plus raw
little-endian bytes) and checked against the round's announce by the state machines.

Round flow: Announce (base -> all) and a Seat per contributor (base -> it: its neighbours,
proved against the announce's roster root), Share (vehicle -> out-neighbour, sealed), Aggregate
(vehicle/dummy -> base, sealed), Result (base -> all, signed) or Abort (base -> all, signed);
GroupKey (leader -> member, sealed) in group-masked rounds, and Nack (member -> the peer whose
share or key it still waits for, sealed) where the radio lost one.
"""

from __future__ import annotations

import functools
import itertools
import math
import re
from dataclasses import dataclass
from enum import StrEnum
from typing import Any

import numpy as np
from numpy.typing import NDArray

PROTOCOL_VERSION = 2

# Dtype tags allowed on the wire: ring shares and the paper's real-valued parts.
DTYPE_RING = "<u8"
DTYPE_REAL = "<f8"
DTYPES = (DTYPE_RING, DTYPE_REAL)

AnyVec = NDArray[Any]
"""A ring (uint64) or real (float64) vector; which one is fixed by the round's arithmetic."""

MAX_ID_LEN = 64
ID_CACHE = 16384
"""Ids whose validity is remembered (at most 64 characters each: ~2 MB at most)."""
MAX_MEMBERS = 4096
MAX_GRID = 10_000
MAX_EPOCH = 2**63 - 1
DIGEST_BYTES = 32
MAX_PATH = 16
"""Merkle path length of a roster of up to MAX_MEMBERS + 1 leaves (ceil(log2(4097)) = 13)."""


class Kind(StrEnum):
    ANNOUNCE = "announce"
    SHARE = "share"
    AGGREGATE = "aggregate"
    RESULT = "result"
    ABORT = "abort"
    GROUPKEY = "groupkey"
    NACK = "nack"
    SEAT = "seat"


class Arithmetic(StrEnum):
    RING = "ring"
    """Shares in Z_2^64: a single share is uniform (the default)."""
    REAL = "real"
    """The paper's real-valued splitting, for reproducing its figures only."""


class MaskMode(StrEnum):
    AFFINE = "affine"
    """The announce's public (a, b): the paper's g(x) = a x + b."""
    GROUP = "group"
    """a, b derived per round from the group key the round's members agree on."""
    GROUP_PERMUTED = "group-permuted"
    """As GROUP, plus a secret permutation of the grid positions."""


# Ids become key-expression chunks (mpccsas/<zone>/share/<id>): no '/', '*', '$', '?', '#'.
ID_PATTERN = re.compile(rf"[A-Za-z0-9_.\-]{{1,{MAX_ID_LEN}}}")


def valid_id(value: object) -> bool:
    """Whether ``value`` is a node or zone id (see :data:`ID_PATTERN`)."""
    if type(value) is str:
        return len(value) <= MAX_ID_LEN and _valid_id_str(value)
    return isinstance(value, str) and ID_PATTERN.fullmatch(value) is not None


@functools.lru_cache(maxsize=ID_CACHE)
def _valid_id_str(value: str) -> bool:
    # Memoised: every announce and result names every member, and every vehicle checks them
    # all in every round (in the codec and again on construction). Only exact str objects of
    # at most MAX_ID_LEN characters are cached, so the cache stays small whatever arrives.
    return ID_PATTERN.fullmatch(value) is not None


def _check_id(what: str, value: str) -> None:
    if not valid_id(value):
        raise ValueError(f"{what} must be 1..{MAX_ID_LEN} chars of [A-Za-z0-9_.-], got {value!r}")


def _check_round(value: int) -> None:
    if isinstance(value, bool) or not isinstance(value, int) or not 0 <= value < 2**63:
        raise ValueError(f"round id must be an int in [0, 2^63), got {value!r}")


def _check_digest(value: bytes) -> None:
    if not isinstance(value, bytes) or len(value) != DIGEST_BYTES:
        raise ValueError(f"announce digest must be {DIGEST_BYTES} bytes")


def _check_offset(value: float | None) -> None:
    # Half a step: where the vertex through a discrete minimum and its neighbours can lie (vertex.py).
    if value is not None and (isinstance(value, bool) or not isinstance(value, float)
                              or not (math.isfinite(value) and -0.5 <= value <= 0.5)):  # fmt: skip
        raise ValueError("vertex offset must be a float in [-0.5, 0.5]")


@dataclass(frozen=True, slots=True)
class Vector:
    """A numeric vector on the wire: dtype tag and raw little-endian bytes (8 bytes/element)."""

    dtype: str
    data: bytes

    def __post_init__(self) -> None:
        if self.dtype not in DTYPES:
            raise ValueError(f"vector dtype must be one of {DTYPES}, got {self.dtype!r}")
        if not isinstance(self.data, bytes) or len(self.data) % 8:
            raise ValueError("vector data must be bytes of a multiple of 8 length")

    def __len__(self) -> int:
        return len(self.data) // 8

    @classmethod
    def of(cls, array: AnyVec) -> Vector:
        arr = np.asarray(array)
        if arr.dtype == np.uint64:
            return cls(DTYPE_RING, arr.astype("<u8", copy=False).tobytes())
        if arr.dtype == np.float64:
            return cls(DTYPE_REAL, arr.astype("<f8", copy=False).tobytes())
        raise ValueError(f"only uint64 and float64 vectors travel, got {arr.dtype}")

    def array(self) -> AnyVec:
        """A read-only view of the data (np.frombuffer; never pickle)."""
        return np.frombuffer(self.data, dtype=self.dtype)


@dataclass(frozen=True, slots=True)
class Refinement:
    """What an announce of a refinement round (mpccsas/refine.py) says of the round it refines:
    its id, its announce's digest, its result's wire positions (so a member that missed that
    result decodes it from here) and the zoom's half-width in steps of its grid. Never the
    zoomed window: in a permuted round only the members know where it lies."""

    round_id: int
    announce_digest: bytes
    wire_indices: tuple[int, ...]
    span: float
    offset: float | None = None
    """The refined round's vertex offset, if it was a vertex round (its result's ``offset``)."""

    def __post_init__(self) -> None:
        _check_round(self.round_id)
        _check_digest(self.announce_digest)
        _check_offset(self.offset)
        idx = self.wire_indices
        if not isinstance(idx, tuple) or not 0 < len(idx) <= MAX_GRID:
            raise ValueError("refined wire_indices must be a tuple of 1..MAX_GRID positions")
        if any(isinstance(i, bool) or not isinstance(i, int) or not 0 <= i < MAX_GRID for i in idx):
            raise ValueError("refined wire_indices must be positions in range")
        if any(b <= a for a, b in itertools.pairwise(idx)):
            raise ValueError("refined wire_indices must be strictly ascending")
        if (
            isinstance(self.span, bool)
            or not isinstance(self.span, float)
            or not (math.isfinite(self.span) and self.span > 0)
        ):
            raise ValueError("refinement span must be a positive finite float")


@dataclass(frozen=True, slots=True)
class Announce:
    """A round's public terms, the same for everybody and of constant size: who takes part
    comes in each contributor's :class:`Seat`, authenticated by the ``roster`` root."""

    round_id: int
    zone: str
    base: str
    n_members: int
    leader: str
    """The member that draws the round's group key: the smallest member id (seat index 0)."""
    members_digest: bytes
    """roster.members_digest of the member ids (the leader's seat lists them)."""
    roster: bytes
    """Merkle root over the contributors' seats (roster.py): a seat proves itself against it."""
    n_contributors: int
    """Members plus the dummy if the graph uses it (leaves of the roster)."""
    dummy: str | None
    grid_lo_kmh: float
    grid_hi_kmh: float
    grid_m: int
    arithmetic: Arithmetic
    frac_bits: int
    mask: MaskMode
    affine_a: float
    affine_b: float
    timeout_s: float
    epoch: int
    cost_bound: float
    """Public bound on |f_i(s)|; with the mask and N it proves the ring sum cannot overflow."""
    refines: Refinement | None = None
    """Set in a refinement round: the round it zooms into (its grid_m is the refinement's m,
    its grid bounds the refined round's)."""
    vertex: bool = False
    """The result carries the vertex offset (mpccsas/vertex.py); never with a permuted mask."""
    left_out: tuple[str, ...] = ()
    """Bridge topology: the participants of the epoch's signed radio graph that the base station
    leaves out of this round (not checked in, blamed), ascending. The members are the rest (less
    those the zone's policy seats out), so every member recomputes the roster and its own
    neighbourhood from the bridge's graph; this list is all the base chooses (README)."""

    def __post_init__(self) -> None:
        _check_round(self.round_id)
        _check_id("zone", self.zone)
        _check_id("base", self.base)
        _check_id("leader", self.leader)
        for count in (self.n_members, self.n_contributors):
            if isinstance(count, bool) or not isinstance(count, int) or not 0 < count <= MAX_MEMBERS + 1:
                raise ValueError(f"member counts must be in 1..{MAX_MEMBERS}")
        if self.n_members > MAX_MEMBERS:
            raise ValueError(f"a round has 1..{MAX_MEMBERS} members")
        if self.n_contributors != self.n_members + (self.dummy is not None):
            raise ValueError("contributors are the members plus the dummy, if the round uses it")
        _check_digest(self.members_digest)
        _check_digest(self.roster)
        if self.dummy is not None:
            _check_id("dummy", self.dummy)
            if self.dummy == self.leader:
                raise ValueError("the dummy id must not be a member id")
        if not (math.isfinite(self.grid_lo_kmh) and math.isfinite(self.grid_hi_kmh)):
            raise ValueError("grid bounds must be finite")
        if not 0 < self.grid_lo_kmh < self.grid_hi_kmh:
            raise ValueError("grid needs 0 < lo < hi")
        if isinstance(self.grid_m, bool) or not 2 <= self.grid_m <= MAX_GRID:
            raise ValueError(f"grid_m must be in [2, {MAX_GRID}]")
        if isinstance(self.frac_bits, bool) or not 0 <= self.frac_bits <= 52:
            raise ValueError("frac_bits must be in [0, 52]")
        if not (math.isfinite(self.affine_a) and self.affine_a > 0 and math.isfinite(self.affine_b)):
            raise ValueError("affine mapping needs a finite a > 0 and a finite b")
        if not (math.isfinite(self.timeout_s) and self.timeout_s > 0):
            raise ValueError("timeout_s must be a positive number")
        if isinstance(self.epoch, bool) or not isinstance(self.epoch, int) or not 0 <= self.epoch <= MAX_EPOCH:
            raise ValueError("epoch must be an int in [0, 2^63)")
        if not (math.isfinite(self.cost_bound) and self.cost_bound > 0):
            raise ValueError("cost_bound must be a positive number")
        if self.refines is not None and self.refines.round_id >= self.round_id:
            raise ValueError("a refinement refines an earlier round")
        if not isinstance(self.vertex, bool):
            raise ValueError("vertex must be a bool")
        if self.vertex and self.mask is MaskMode.GROUP_PERMUTED:
            raise ValueError("a vertex needs the neighbours' order: not with mask group-permuted")
        left = self.left_out
        if not isinstance(left, tuple) or len(left) > MAX_MEMBERS:
            raise ValueError(f"left_out is a tuple of at most {MAX_MEMBERS} ids")
        for v in left:
            _check_id("left_out", v)
        if any(b <= a for a, b in itertools.pairwise(left)) or {self.base, self.leader} & set(left):
            raise ValueError("left_out ids ascend, and name neither the base station nor the leader")

    @property
    def dtype(self) -> str:
        return DTYPE_RING if self.arithmetic is Arithmetic.RING else DTYPE_REAL


@dataclass(frozen=True, slots=True)
class Place:
    """Where one contributor sits in the roster: its index, id and detail digest (of its
    neighbours, which stay undisclosed) and the Merkle path that proves it."""

    index: int
    node: str
    detail: bytes
    path: tuple[bytes, ...]

    def __post_init__(self) -> None:
        if isinstance(self.index, bool) or not isinstance(self.index, int) or not 0 <= self.index <= MAX_MEMBERS:
            raise ValueError("a roster index is in 0..MAX_MEMBERS")
        _check_id("node", self.node)
        _check_digest(self.detail)
        if len(self.path) > MAX_PATH or any(not isinstance(d, bytes) or len(d) != DIGEST_BYTES for d in self.path):
            raise ValueError("a Merkle path is at most MAX_PATH 32-byte digests")


@dataclass(frozen=True, slots=True)
class Seat:
    """One contributor's part of a round, from the base station to it alone: its roster index,
    out- and in-neighbours, the path proving them against the announce's roster root, and the
    places of its out- and in-neighbours and of the leader (so it can check them against the zone's
    topology). The leader's seat also lists every member (it seals them the group key).

    ``announce`` is the round's announce itself, carried in the seat so that a member gets the
    base station's whole invitation in one frame, authenticated by one MAC (auth.py) instead of
    a broadcast whose signature every member would verify."""

    round_id: int
    node: str
    index: int
    out: tuple[str, ...]
    ins: tuple[str, ...]
    path: tuple[bytes, ...]
    places: tuple[Place, ...]
    members: tuple[str, ...] = ()
    announce: Announce | None = None

    def __post_init__(self) -> None:
        _check_round(self.round_id)
        _check_id("node", self.node)
        if self.announce is not None and self.announce.round_id != self.round_id:
            raise ValueError("a seat carries the announce of its own round")
        if isinstance(self.index, bool) or not isinstance(self.index, int) or not 0 <= self.index <= MAX_MEMBERS:
            raise ValueError("a roster index is in 0..MAX_MEMBERS")
        for group in (self.out, self.ins, self.members):
            if len(group) > MAX_MEMBERS or len(set(group)) != len(group):
                raise ValueError("neighbour and member lists hold distinct ids")
            for v in group:
                _check_id("neighbour", v)
        if self.node in self.out or self.node in self.ins:
            raise ValueError("a contributor is not its own neighbour")
        if len(self.path) > MAX_PATH or any(not isinstance(d, bytes) or len(d) != DIGEST_BYTES for d in self.path):
            raise ValueError("a Merkle path is at most MAX_PATH 32-byte digests")
        if len(self.places) > MAX_MEMBERS + 1:
            raise ValueError("too many places")


@dataclass(frozen=True, slots=True)
class _Sealed:
    """Routing fields and one payload sealed to the recipient: the shape of every message that
    goes from one member to another (each kind its own class, for the state machines' tables)."""

    round_id: int
    sender: str
    recipient: str
    sealed: bytes

    def __post_init__(self) -> None:
        _check_round(self.round_id)
        _check_id("sender", self.sender)
        _check_id("recipient", self.recipient)
        if not isinstance(self.sealed, bytes) or not self.sealed:
            raise ValueError("sealed payload must be non-empty bytes")


@dataclass(frozen=True, slots=True)
class Share(_Sealed):
    """One additive share: its Vector encoding, sealed to the recipient (see codec.encode_vector)."""


@dataclass(frozen=True, slots=True)
class GroupKey(_Sealed):
    """The round's group key, from the member set's leader (its smallest id) to one member,
    sealed to it: the members agree on their masks without the base station."""


@dataclass(frozen=True, slots=True)
class Nack(_Sealed):
    """ "Send me again what you sent me this round": from a member still waiting for a share
    (or the group key) to the one that owes it, sealed to it with an empty payload, so only
    that member could have asked and a router cannot replay it into another round. The answer
    is the very same sealed bytes, so a resend reveals nothing new."""


@dataclass(frozen=True, slots=True)
class Aggregate:
    round_id: int
    sender: str
    vector: Vector
    recipient: str
    """The base station: the whole body is sealed to it (auth.Keyring.pack)."""
    announce_digest: bytes
    """Digest of the announce this sum answers (binding.digest of its canonical body)."""

    def __post_init__(self) -> None:
        _check_round(self.round_id)
        _check_id("sender", self.sender)
        _check_id("recipient", self.recipient)
        _check_digest(self.announce_digest)


@dataclass(frozen=True, slots=True)
class Result:
    round_id: int
    wire_indices: tuple[int, ...]
    """Every position of the (possibly permuted) aggregate that reaches its minimum, ascending;
    vehicles map them to grid speeds and adopt the highest (the base station breaks no tie, so
    in a permuted round it learns nothing of the order)."""
    announce_digest: bytes
    """Digest of the announce this result decides: a result never applies to another round's set
    (the announce's roster fixes the members, so the result need not list them)."""
    offset: float | None = None
    """In a vertex round (Announce.vertex), and only there: the vertex offset in grid steps
    from the highest of ``wire_indices``, in [-1/2, 1/2] (mpccsas/vertex.py)."""

    def __post_init__(self) -> None:
        _check_round(self.round_id)
        _check_offset(self.offset)
        idx = self.wire_indices
        if not isinstance(idx, tuple):
            raise ValueError("wire_indices must be a tuple")
        if not 0 < len(idx) <= MAX_GRID or any(isinstance(i, bool) or not 0 <= i < MAX_GRID for i in idx):
            raise ValueError("wire_indices must be 1..MAX_GRID positions in range")
        if any(b <= a for a, b in itertools.pairwise(idx)):
            raise ValueError("wire_indices must be strictly ascending")
        _check_digest(self.announce_digest)


@dataclass(frozen=True, slots=True)
class Abort:
    round_id: int
    reason: str

    def __post_init__(self) -> None:
        _check_round(self.round_id)
        if not isinstance(self.reason, str) or len(self.reason) > 256:
            raise ValueError("reason must be a str of at most 256 chars")


Message = Announce | Seat | Share | Aggregate | Result | Abort | GroupKey | Nack
MESSAGE_TYPES = (Announce, Seat, Share, Aggregate, Result, Abort, GroupKey, Nack)

KIND_OF: dict[type, Kind] = {
    Announce: Kind.ANNOUNCE,
    Share: Kind.SHARE,
    Aggregate: Kind.AGGREGATE,
    Result: Kind.RESULT,
    Abort: Kind.ABORT,
    GroupKey: Kind.GROUPKEY,
    Nack: Kind.NACK,
    Seat: Kind.SEAT,
}


def kind_of(message: Message) -> Kind:
    return KIND_OF[type(message)]
