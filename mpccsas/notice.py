"""What a member tells the base station of a round it cannot finish: a notice.

A notice travels as a :class:`~mpccsas.messages.Nack` addressed to the base station, its payload
sealed end to end (bound to the round, the announce, the member and the base like any nack), so
only that member could have sent it and nobody else reads it. Two kinds:

- **sits out**: the member's policy refused the round. The same notice, sent at the same moment
  (when the seat is in), whatever the reason, so the base learns only what a missing aggregate
  would have told it at the deadline, sooner; an honest base re-runs the round without it, and
  never blames it.
- **waits for**: three quarters into the round the member still lacks what some peers owe it:
  the group key (it names the leader), a share under the round's group key (it names the
  leader: the leader's key is the one that did not match), or a share (it names the sender).
  The base then blames the peers a missing aggregate's own member names, not the member.

Payload layout: ``b"\\x00"`` (sits out) or ``b"\\x01"`` followed by the ids it waits for, each
``u8 len | ascii id``, at least one, distinct, at most MAX_WAITS.
"""

from __future__ import annotations

from dataclasses import dataclass

from .errors import CodecError
from .messages import MAX_MEMBERS, valid_id

SITS_OUT = 0
WAITS_FOR = 1
MAX_WAITS = MAX_MEMBERS


@dataclass(frozen=True, slots=True)
class Notice:
    """``waits_for`` empty: the member sits the round out; otherwise whom it still waits for."""

    waits_for: tuple[str, ...] = ()

    @property
    def sits_out(self) -> bool:
        return not self.waits_for

    def encode(self) -> bytes:
        if self.sits_out:
            return bytes((SITS_OUT,))
        return bytes((WAITS_FOR,)) + b"".join(len(v).to_bytes(1, "little") + v.encode("ascii") for v in self.waits_for)


def decode(payload: bytes) -> Notice:
    """The notice in an opened payload. Raises CodecError on anything else."""
    if payload == bytes((SITS_OUT,)):
        return Notice()
    if not payload or payload[0] != WAITS_FOR:
        raise CodecError("notice: unknown kind")
    ids: list[str] = []
    pos = 1
    while pos < len(payload):
        n = payload[pos]
        raw = payload[pos + 1 : pos + 1 + n]
        if len(raw) != n:
            raise CodecError("notice: truncated id")
        try:
            text = raw.decode("ascii")
        except UnicodeDecodeError:
            raise CodecError("notice: non-ASCII id") from None
        if not valid_id(text):
            raise CodecError("notice: invalid id")
        ids.append(text)
        pos += 1 + n
        if len(ids) > MAX_WAITS:
            raise CodecError("notice: too many ids")
    if not ids or len(set(ids)) != len(ids):
        raise CodecError("notice: waits for at least one peer, each once")
    return Notice(tuple(ids))
