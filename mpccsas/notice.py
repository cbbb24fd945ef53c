"""What a member tells the base station of a round it cannot finish: a notice.

A notice travels as a :class:`~mpccsas.messages.Nack` addressed to the base station, its payload
sealed end to end (bound to the round, the announce, the member and the base like any nack), so
only that member could have sent it and nobody else reads it. Two kinds:

- **sits out**: the member's policy refused the round. The same notice, sent at the same moment
  (when the seat is in), whatever the reason, so the base learns only what a missing aggregate
  would have told it at the deadline, sooner; an honest base re-runs the round without it, and
  never blames it.
- **waits for**: three quarters into the round the member still lacks what some peers owe it:
  the group key, or a share under the same key as its own (``key``: the leader's doing, unless
  the sender lied), or a share (it names the senders). The base then blames the leader (for a
  key) or the peers named, not the member (BaseStationMachine.suspects).

Payload layout: ``b"\\x00"`` (sits out), or ``b"\\x01"``, a flags byte (bit 0: the key) and the
ids it waits for, each ``u8 len | ascii id``: distinct, at most MAX_WAITS, at least one unless
the key flag is set.
"""

from __future__ import annotations

from dataclasses import dataclass

from .errors import CodecError
from .messages import MAX_MEMBERS, valid_id

SITS_OUT = 0
WAITS_FOR = 1
MAX_WAITS = MAX_MEMBERS


KEY_FLAG = 1


@dataclass(frozen=True, slots=True)
class Notice:
    """Nothing set: the member sits the round out; otherwise whom it still waits for (the
    senders of shares), and whether for the group key (``key``)."""

    waits_for: tuple[str, ...] = ()
    key: bool = False

    @property
    def sits_out(self) -> bool:
        return not self.waits_for and not self.key

    def encode(self) -> bytes:
        if self.sits_out:
            return bytes((SITS_OUT,))
        ids = b"".join(len(v).to_bytes(1, "little") + v.encode("ascii") for v in self.waits_for)
        return bytes((WAITS_FOR, KEY_FLAG if self.key else 0)) + ids


def decode(payload: bytes) -> Notice:
    """The notice in an opened payload. Raises CodecError on anything else."""
    if payload == bytes((SITS_OUT,)):
        return Notice()
    if len(payload) < 2 or payload[0] != WAITS_FOR or payload[1] not in (0, KEY_FLAG):
        raise CodecError("notice: unknown kind or flags")
    key = payload[1] == KEY_FLAG
    ids: list[str] = []
    pos = 2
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
    if (not ids and not key) or len(set(ids)) != len(ids):
        raise CodecError("notice: waits for the key or at least one peer, each once")
    return Notice(tuple(ids), key)
