"""What a sealed payload or a signature is for: domain separation of every authenticated byte.

crypto_box's key is the same in both directions (X25519 of A's secret and B's public equals that
of B's secret and A's public), so a box alone does not say who sealed it for whom: a share from
A to B, re-wrapped by the router as a share "from B" and put on A's key, opens at A. Every
sealed plaintext therefore starts with a :class:`Binding` header naming the kind, zone, round,
sender, recipient and the digest of the announce it answers, and the opener compares each
field with what it expects. Reflection, cross-round, cross-zone and cross-kind replays fail.

Every Ed25519 signature is taken over :func:`signing_context` (kind and zone) followed by the
body, so a signature over one kind of message never verifies as another. A MAC (what the base
station puts on the frames it sends one member alone) is taken over :func:`mac_context` (kind,
zone, sender and recipient) followed by the body: its key is shared by the two ends, so the
context names the direction, and a frame reflected back at its sender fails.

Header layout (ids are ASCII from messages.ID_PATTERN, at most 64 bytes)::

    DOMAIN (b"mpccsas/2\\0") | u8 len | kind | u8 len | zone | u64le round |
    u8 len | sender | u8 len | recipient | 32-byte announce digest
"""

from __future__ import annotations

import functools
import hashlib
from dataclasses import dataclass

from .errors import AuthError

DOMAIN = b"mpccsas/2\0"
DIGEST_BYTES = 32
NO_DIGEST = b"\0" * DIGEST_BYTES
"""The digest of a payload that answers no announce (none so far: every sealed kind does)."""

SEAL_KINDS = frozenset({"share", "aggregate", "advice", "groupkey", "nack"})
SIGN_KINDS = frozenset({"announce", "result", "abort", "advice", "report", "graph", "positions", "checkin"})
MAC_KINDS = frozenset({"seat", "result", "abort"})


@dataclass(frozen=True, slots=True)
class Binding:
    """What a sealed payload is for. ``announce`` is the 32-byte digest of the round's announce."""

    kind: str
    zone: str
    round_id: int
    sender: str
    recipient: str
    announce: bytes

    def encode(self) -> bytes:
        if self.kind not in SEAL_KINDS:
            raise ValueError(f"not a sealed kind: {self.kind!r}")
        if len(self.announce) != DIGEST_BYTES or not 0 <= self.round_id < 2**63:
            raise ValueError("a binding needs a 32-byte announce digest and a round id in [0, 2^63)")
        return b"".join(
            (
                DOMAIN,
                _field(self.kind),
                _field(self.zone),
                self.round_id.to_bytes(8, "little"),
                _field(self.sender),
                _field(self.recipient),
                self.announce,
            )
        )


@functools.lru_cache(maxsize=4096)
def _field(text: str) -> bytes:
    # Memoised: every sealed frame and every MAC names the same few kinds, zones and ids.
    raw = text.encode("ascii")
    if not 0 < len(raw) < 256:
        raise ValueError("binding fields are 1..255 ASCII bytes")
    return bytes((len(raw),)) + raw


def encode_field(text: str) -> bytes:
    """``text`` as a length-prefixed header field (u8 length, ASCII bytes): how a signed body
    names ids unambiguously (checkin.py). Raises ValueError outside 1..255 ASCII bytes."""
    return _field(text)


def split(plaintext: bytes) -> tuple[Binding, bytes]:
    """Parse the header off an opened payload: (binding, the rest). Raises AuthError if the
    header is malformed (an opened box that was not sealed by this protocol version)."""
    if not plaintext.startswith(DOMAIN):
        raise AuthError("sealed payload has no binding header of this protocol version")
    reader = _Reader(plaintext, len(DOMAIN))
    kind, zone = reader.text(), reader.text()
    round_id = int.from_bytes(reader.take(8), "little")
    sender, recipient = reader.text(), reader.text()
    announce = reader.take(DIGEST_BYTES)
    return Binding(kind, zone, round_id, sender, recipient, announce), plaintext[reader.pos :]


class _Reader:
    def __init__(self, data: bytes, pos: int) -> None:
        self.data, self.pos = data, pos

    def take(self, n: int) -> bytes:
        raw = self.data[self.pos : self.pos + n]
        if len(raw) != n:
            raise AuthError("sealed payload: truncated binding header")
        self.pos += n
        return raw

    def text(self) -> str:
        n = self.take(1)[0]
        if not n:
            raise AuthError("sealed payload: empty field in the binding header")
        try:
            return self.take(n).decode("ascii")
        except UnicodeDecodeError:
            raise AuthError("sealed payload: non-ASCII binding header") from None


def mismatch(got: Binding, want: Binding, *, check_announce: bool = True) -> str | None:
    """The first field in which ``got`` differs from ``want`` (None if it is what we expect).

    ``check_announce=False`` skips the digest: an early share is opened before its round's
    announce is known, and checked in full once it is."""
    for name in ("kind", "zone", "round_id", "sender", "recipient"):
        if getattr(got, name) != getattr(want, name):
            return name
    if check_announce and got.announce != want.announce:
        return "announce"
    return None


def signing_context(kind: str, zone: str) -> bytes:
    """The prefix every signature covers: a signature over one kind or zone verifies for no other."""
    if kind not in SIGN_KINDS:
        raise ValueError(f"not a signed kind: {kind!r}")
    return DOMAIN + b"sig\0" + _field(kind) + _field(zone)


def mac_context(kind: str, zone: str, sender: str, recipient: str) -> bytes:
    """The prefix every MAC covers: a MAC verifies for no other kind, zone or direction."""
    if kind not in MAC_KINDS:
        raise ValueError(f"not a MAC'd kind: {kind!r}")
    return DOMAIN + b"mac\0" + _field(kind) + _field(zone) + _field(sender) + _field(recipient)


def digest(data: bytes) -> bytes:
    """The 32-byte BLAKE2b digest the bindings use (of an announce's canonical body)."""
    return hashlib.blake2b(data, digest_size=DIGEST_BYTES).digest()
