"""What the round state machines return besides messages: events for the shell to act on."""

from __future__ import annotations

from dataclasses import dataclass
from enum import StrEnum
from typing import Protocol

from .binding import Binding
from .messages import Message


class Phase(StrEnum):
    IDLE = "idle"
    """No round, or a round we are not a member of."""
    SHARING = "sharing"
    """Vehicle/dummy: shares sent, waiting for in-neighbours' shares."""
    AWAITING_SEAT = "awaiting-seat"
    """Vehicle/dummy: the announce is in, our seat (if we have one) not yet."""
    AWAITING_KEY = "awaiting-key"
    """Vehicle: a group-masked round whose group key the member set's leader has not sent yet."""
    AWAITING_RESULT = "awaiting-result"
    """Vehicle/dummy: aggregate sent."""
    COLLECTING = "collecting"
    """Base station: announce sent, waiting for aggregates."""
    DONE = "done"
    ABORTED = "aborted"


@dataclass(frozen=True, slots=True)
class Advice:
    """A vehicle learnt the round's advised speed."""

    round_id: int
    speed_kmh: float
    grid_index: int
    refines: int | None = None
    """Set for a refinement round's advice: the round it refined (whose advice stands if this
    round fails)."""


@dataclass(frozen=True, slots=True)
class Decided:
    """The base station decided a round (it knows only the wire index)."""

    round_id: int
    wire_indices: tuple[int, ...]
    members: tuple[str, ...]


@dataclass(frozen=True, slots=True)
class RoundFailed:
    """The round ended without a result (abort, deadline, member left)."""

    round_id: int
    reason: str


@dataclass(frozen=True, slots=True)
class Rejected:
    """A buffered message that failed once its round started (direct messages raise instead)."""

    round_id: int
    sender: str
    reason: str


@dataclass(frozen=True, slots=True)
class Refused:
    """A vehicle's policy (mpccsas/policy.py) refused an announce, or advice outside its band."""

    round_id: int
    reason: str


@dataclass(frozen=True, slots=True)
class Clipped:
    """A vehicle clipped ``points`` of its cost curve to the round's public bound."""

    round_id: int
    points: int


@dataclass(frozen=True, slots=True)
class Accepted:
    """What a party received and accepted (decrypted, for a share): one transcript record.

    ``values``: the vector (ring elements as unsigned ints, or reals) of a share or aggregate,
    or the bytes of a group key;
    ``index``: the wire positions of a result; ``offset``: a vertex result's offset."""

    round_id: int
    kind: str
    sender: str
    values: tuple[int | float, ...] = ()
    index: tuple[int, ...] = ()
    offset: float | None = None

    def to_json(self) -> dict[str, object]:
        record: dict[str, object] = {"round": self.round_id, "kind": self.kind, "sender": self.sender}
        if self.kind in ("share", "aggregate", "groupkey"):
            record["values"] = list(self.values)
        if self.kind == "result":
            record["index"] = list(self.index)
            if self.offset is not None:
                record["offset"] = self.offset
        return record


Event = Advice | Decided | RoundFailed | Rejected | Refused | Clipped | Accepted
Output = Message | Event


class Sealer(Protocol):
    """End-to-end sealing of share payloads, bound to what they are for (auth.Keyring)."""

    @property
    def zone(self) -> str: ...

    def seal(self, bound: Binding, plaintext: bytes) -> bytes: ...

    def unseal(self, expected: Binding, sealed: bytes, *, check_announce: bool = True) -> bytes: ...
