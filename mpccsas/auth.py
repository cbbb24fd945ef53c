"""Node identities, signatures and end-to-end sealing (PyNaCl / libsodium).

Every node holds one Ed25519 signing key. Its 32-byte verify key is its public identity; the
X25519 key used for sealing is derived from it (libsodium's ed25519 -> curve25519 conversion), so
a node publishes a single key. Shares are sealed with ``crypto_box`` (X25519 + XSalsa20-Poly1305):
authenticated encryption from sender to recipient, so the router and any subscriber learn
nothing and only the named sender could have produced a share. Aggregates, which go to one
party, are sealed to the base station the same way (a verify per aggregate would cost the base
station ~0.1 ms each, N of them per round); announces, results and aborts, broadcasts, are signed
over their body bytes.

Every sealed plaintext starts with a binding header (kind, zone, round, sender, recipient,
announce digest) and every signature covers a kind-and-zone context first (binding.py), so a
share reflected back at its sender, replayed into another round or zone, or re-used as another
kind of message, fails. Nonces come from libsodium's CSPRNG; this is the one place the core does
not take its randomness from the caller, because a crypto nonce must never be reproducible.
"""

from __future__ import annotations

import hashlib
import hmac
from collections.abc import Mapping
from dataclasses import dataclass, field

import nacl.exceptions
import nacl.public
import nacl.signing

from . import binding, codec
from .binding import Binding
from .errors import AuthError, CodecError
from .messages import Abort, Aggregate, GroupKey, Kind, Message, Nack, Result, Seat, Share, kind_of

SIGNATURE_BYTES = 64
KEY_BYTES = 32
MAC_BYTES = 32
MAC_KEY_PERSON = b"mpccsas-mac-key"
"""BLAKE2b personalisation of the MAC key derived from a pair's box key (domain separation)."""


@dataclass(frozen=True, slots=True)
class PublicKeys:
    verify: nacl.signing.VerifyKey
    box: nacl.public.PublicKey

    @classmethod
    def from_bytes(cls, verify_key: bytes) -> PublicKeys:
        if not isinstance(verify_key, bytes) or len(verify_key) != KEY_BYTES:
            raise AuthError(f"a public key is {KEY_BYTES} bytes")
        try:
            vk = nacl.signing.VerifyKey(verify_key)
            return cls(vk, vk.to_curve25519_public_key())
        except (nacl.exceptions.CryptoError, ValueError, TypeError) as exc:
            raise AuthError(f"invalid public key: {exc}") from exc


@dataclass(frozen=True, slots=True)
class Identity:
    """A node's id and private signing key."""

    node_id: str
    signing_key: nacl.signing.SigningKey

    @classmethod
    def generate(cls, node_id: str) -> Identity:
        return cls(node_id, nacl.signing.SigningKey.generate())

    @classmethod
    def from_seed(cls, node_id: str, seed: bytes) -> Identity:
        """Deterministic identity from a 32-byte seed (tests, reproducible experiments)."""
        return cls(node_id, nacl.signing.SigningKey(seed))

    @property
    def public_key(self) -> bytes:
        return bytes(self.signing_key.verify_key)

    def sign(self, body: bytes) -> bytes:
        return self.signing_key.sign(body).signature


@dataclass(slots=True)
class KeyDirectory:
    """Who is who: node id -> public keys. Filled by the shell from check-in records."""

    _keys: dict[str, PublicKeys] = field(default_factory=dict)

    def add(self, node_id: str, verify_key: bytes) -> None:
        """Register a key; re-registering the same key is a no-op, a different one raises."""
        keys = PublicKeys.from_bytes(verify_key)
        known = self._keys.get(node_id)
        if known is not None and bytes(known.verify) != verify_key:
            raise AuthError(f"node {node_id!r} already has a different key")
        self._keys[node_id] = keys

    def remove(self, node_id: str) -> None:
        self._keys.pop(node_id, None)

    def get(self, node_id: str) -> PublicKeys:
        try:
            return self._keys[node_id]
        except KeyError:
            raise AuthError(f"unknown node {node_id!r}") from None

    def __contains__(self, node_id: object) -> bool:
        return node_id in self._keys

    def snapshot(self) -> Mapping[str, bytes]:
        return {k: bytes(v.verify) for k, v in self._keys.items()}


@dataclass(slots=True)
class Keyring:
    """Our identity plus the directory, in one zone: seals, opens, signs and verifies."""

    identity: Identity
    directory: KeyDirectory
    zone: str
    _boxes: dict[str, nacl.public.Box] = field(default_factory=dict)
    _mac_keys: dict[str, bytes] = field(default_factory=dict)

    def _box(self, peer: str) -> nacl.public.Box:
        box = self._boxes.get(peer)
        if box is None:
            # Precomputing the shared key once per peer saves an X25519 per message.
            box = nacl.public.Box(self.identity.signing_key.to_curve25519_private_key(), self.directory.get(peer).box)
            self._boxes[peer] = box
        return box

    def forget(self, peer: str) -> None:
        self._boxes.pop(peer, None)
        self._mac_keys.pop(peer, None)

    def _mac_key(self, peer: str) -> bytes:
        key = self._mac_keys.get(peer)
        if key is None:
            shared = self._box(peer).shared_key()
            key = hashlib.blake2b(shared, digest_size=32, person=MAC_KEY_PERSON).digest()
            self._mac_keys[peer] = key
        return key

    def _tag(self, kind: Kind | str, sender: str, recipient: str, body: bytes) -> bytes:
        peer = recipient if sender == self.identity.node_id else sender
        context = binding.mac_context(str(kind), self.zone, sender, recipient)
        return hashlib.blake2b(context + body, key=self._mac_key(peer), digest_size=MAC_BYTES).digest()

    def mac(self, kind: Kind | str, recipient: str, body: bytes) -> bytes:
        """Our MAC over ``body`` as a ``kind`` for ``recipient`` alone."""
        return self._tag(kind, self.identity.node_id, recipient, body)

    def check_mac(self, sender: str, kind: Kind | str, body: bytes, tag: bytes) -> None:
        """Check that ``sender`` MAC'd ``body`` as a ``kind`` for us. Raises AuthError."""
        if type(tag) is not bytes or len(tag) != MAC_BYTES:
            raise AuthError(f"{kind} from {sender!r}: missing or short MAC")
        if not hmac.compare_digest(self._tag(kind, sender, self.identity.node_id, body), tag):
            raise AuthError(f"{kind} from {sender!r}: bad MAC")

    def seal(self, bound: Binding, plaintext: bytes) -> bytes:
        """Seal ``plaintext`` to ``bound.recipient``, the binding header first."""
        if bound.sender != self.identity.node_id or bound.zone != self.zone:
            raise AuthError("we seal only as ourselves, in our zone")
        return bytes(self._box(bound.recipient).encrypt(bound.encode() + plaintext))

    def unseal(self, expected: Binding, sealed: bytes, *, check_announce: bool = True) -> bytes:
        """Open a payload sealed by ``expected.sender`` for us; its binding must equal
        ``expected`` (the digest too unless ``check_announce`` is False). Raises AuthError."""
        if expected.recipient != self.identity.node_id:
            raise AuthError("we open only what is sealed to us")
        return self._open(expected.kind, expected.sender, sealed, expected, check_announce)[1]

    def open_from(self, kind: str, sender: str, sealed: bytes) -> tuple[Binding, bytes]:
        """Open a payload ``sender`` sealed to us whose round we learn only from it (advice,
        aggregates): (its binding, the rest). The kind, zone, sender and recipient must be as
        expected; the caller checks the round against the body. Raises AuthError."""
        return self._open(kind, sender, sealed, None, True)

    def _open(
        self, kind: str, sender: str, sealed: bytes, expected: Binding | None, check_announce: bool
    ) -> tuple[Binding, bytes]:
        try:
            plain = self._box(sender).decrypt(sealed)
        except (nacl.exceptions.CryptoError, ValueError, TypeError) as exc:
            raise AuthError(f"{kind} from {sender!r} does not open") from exc
        got, rest = binding.split(plain)
        if expected is None:  # any round and announce: the caller checks them against the body
            expected = Binding(kind, self.zone, got.round_id, sender, self.identity.node_id, got.announce)
        wrong = binding.mismatch(got, expected, check_announce=check_announce)
        if wrong is not None:
            raise AuthError(f"{kind} from {sender!r} is bound to another {wrong}")
        return got, rest

    def sign(self, kind: Kind | str, body: bytes) -> bytes:
        return self.identity.sign(binding.signing_context(str(kind), self.zone) + body)

    def verify(self, signer: str, kind: Kind | str, body: bytes, signature: bytes) -> None:
        """Check ``signer``'s signature over ``body`` as a ``kind`` of our zone. Raises AuthError."""
        keys = self.directory.get(signer)
        if type(signature) is not bytes or len(signature) != SIGNATURE_BYTES:
            raise AuthError(f"{kind} from {signer!r}: missing or short signature")
        try:
            keys.verify.verify(binding.signing_context(str(kind), self.zone) + body, signature)
        except (nacl.exceptions.BadSignatureError, ValueError, TypeError) as exc:
            raise AuthError(f"{kind} from {signer!r}: bad signature") from exc

    def pack(self, message: Message) -> bytes:
        """Encode ``message`` in an envelope from us. Broadcasts are signed; a seat is MAC'd for
        its node; a share carries its sealed vector; an aggregate's whole body is sealed to the
        base station, which authenticates it at a fraction of a signature's cost (it verifies N
        per round)."""
        body = codec.encode_body(message)
        me = self.identity.node_id
        if isinstance(message, Seat):
            return codec.encode_envelope(Kind.SEAT, me, body, self.mac(Kind.SEAT, message.node, body))
        if isinstance(message, (Share, GroupKey, Nack)):
            return codec.encode_envelope(kind_of(message), me, body, b"")  # sealed to its recipient
        if isinstance(message, Aggregate):
            bound = Binding("aggregate", self.zone, message.round_id, me, message.recipient, message.announce_digest)
            return codec.encode_envelope(Kind.AGGREGATE, me, self.seal(bound, body), b"")
        kind = kind_of(message)
        return codec.encode_envelope(kind, me, body, self.sign(kind, body))

    def pack_for(self, message: Result | Abort, recipient: str) -> bytes:
        """``message`` in an envelope MAC'd for ``recipient`` alone (a member's copy)."""
        if not isinstance(message, (Result, Abort)):
            raise TypeError(f"only a result or an abort has per-member copies, not {type(message).__name__}")
        body = codec.encode_body(message)
        kind = kind_of(message)
        return codec.encode_envelope(kind, self.identity.node_id, body, self.mac(kind, recipient, body))

    def unpack(self, data: bytes) -> tuple[str, Message]:
        """Decode and authenticate a frame: (authenticated sender, message).

        Raises CodecError or AuthError (AuthError("unknown node ...") if the sender's key is
        not in the directory).

        Checks: the signer is known, the signature (or, on a seat and on a member's copy of a
        result or abort, the MAC for us) covers the kind, zone and body (shares are checked when
        opened, against the round they claim), an aggregate's binding names us, this zone and the
        round and digest its body carries, a seat is ours and its announce is its sender's, and
        the envelope's sender is the sender the body names.
        """
        return self.open_envelope(codec.decode_envelope(data))

    def open_envelope(self, env: codec.Envelope) -> tuple[str, Message]:
        """:meth:`unpack` for an envelope already decoded (a shell that looked at its sender)."""
        self.directory.get(env.sender)
        body = env.body
        bound: Binding | None = None
        if env.kind in (Kind.SHARE, Kind.AGGREGATE, Kind.GROUPKEY, Kind.NACK):
            if env.signature:
                raise CodecError(f"{env.kind.value}: unexpected signature")
            if env.kind is Kind.AGGREGATE:
                bound, body = self.open_from("aggregate", env.sender, env.body)
        elif env.kind is Kind.SEAT or (env.kind in (Kind.RESULT, Kind.ABORT) and len(env.signature) == MAC_BYTES):
            self.check_mac(env.sender, env.kind, env.body, env.signature)
        else:
            self.verify(env.sender, env.kind, env.body, env.signature)
        message = codec.decode_body(env.kind, body)
        claimed = getattr(message, "sender", None)
        if claimed is not None and claimed != env.sender:
            raise AuthError(f"{env.kind.value}: envelope sender {env.sender!r} != body sender {claimed!r}")
        if isinstance(message, Seat):
            if message.node != self.identity.node_id:
                raise AuthError(f"seat from {env.sender!r} is for {message.node!r}")
            if message.announce is not None and message.announce.base != env.sender:
                raise AuthError(f"seat from {env.sender!r} carries an announce of {message.announce.base!r}")
        if isinstance(message, Aggregate):
            if message.recipient != self.identity.node_id:
                raise AuthError(f"aggregate from {env.sender!r} is for {message.recipient!r}")
            if bound is None or (message.round_id, message.announce_digest) != (bound.round_id, bound.announce):
                raise AuthError(f"aggregate from {env.sender!r}: body and binding disagree")
        return env.sender, message
