"""Node identities, signatures and end-to-end sealing (PyNaCl / libsodium).

Every node holds one Ed25519 signing key. Its 32-byte verify key is its public identity; the
X25519 key used for sealing is derived from it (libsodium's ed25519 -> curve25519 conversion), so
a node publishes a single key. Shares are sealed with ``crypto_box`` (X25519 + XSalsa20-Poly1305):
authenticated encryption from sender to recipient, so the router and any subscriber learn
nothing and only the named sender could have produced a share. Aggregates, which go to one
party, are sealed to the base station the same way (a verify per aggregate would cost the base
station ~0.1 ms each, N of them per round); announces, results and aborts, broadcasts, are signed
over their body bytes.

A share's plaintext is prefixed with the round id, so a share replayed into another round fails
to open. Nonces come from libsodium's CSPRNG; this is the one place the core does not take its
randomness from the caller, because a crypto nonce must never be reproducible.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field

import nacl.exceptions
import nacl.public
import nacl.signing

from . import codec
from .errors import AuthError, CodecError
from .messages import Aggregate, Kind, Message, Share, kind_of

SIGNATURE_BYTES = 64
KEY_BYTES = 32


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
    """Our identity plus the directory: seals, opens, signs and verifies."""

    identity: Identity
    directory: KeyDirectory
    _boxes: dict[str, nacl.public.Box] = field(default_factory=dict)

    def _box(self, peer: str) -> nacl.public.Box:
        box = self._boxes.get(peer)
        if box is None:
            # Precomputing the shared key once per peer saves an X25519 per message.
            box = nacl.public.Box(self.identity.signing_key.to_curve25519_private_key(), self.directory.get(peer).box)
            self._boxes[peer] = box
        return box

    def forget(self, peer: str) -> None:
        self._boxes.pop(peer, None)

    def seal(self, recipient: str, round_id: int, plaintext: bytes) -> bytes:
        return bytes(self._box(recipient).encrypt(round_id.to_bytes(8, "little") + plaintext))

    def unseal(self, sender: str, round_id: int, sealed: bytes) -> bytes:
        """Open a share sealed by ``sender`` for us in ``round_id``. Raises AuthError."""
        try:
            plain = self._box(sender).decrypt(sealed)
        except (nacl.exceptions.CryptoError, ValueError, TypeError) as exc:
            raise AuthError(f"share from {sender!r} does not open: {exc}") from exc
        if plain[:8] != round_id.to_bytes(8, "little"):
            raise AuthError(f"share from {sender!r} was sealed for another round")
        return plain[8:]

    def pack(self, message: Message) -> bytes:
        """Encode ``message`` in an envelope from us. Broadcasts are signed; a share carries its
        sealed vector; an aggregate's whole body is sealed to the base station, which
        authenticates it at a fraction of a signature's cost (it verifies N per round)."""
        body = codec.encode_body(message)
        if isinstance(message, Share):
            return codec.encode_envelope(Kind.SHARE, self.identity.node_id, body, b"")
        if isinstance(message, Aggregate):
            sealed = bytes(self._box(message.recipient).encrypt(body))
            return codec.encode_envelope(Kind.AGGREGATE, self.identity.node_id, sealed, b"")
        return codec.encode_envelope(kind_of(message), self.identity.node_id, body, self.identity.sign(body))

    def unpack(self, data: bytes) -> tuple[str, Message]:
        """Decode and authenticate a frame: (authenticated sender, message).

        Raises CodecError or AuthError.

        Checks: the signer is known, the signature covers the body (shares are checked when
        opened), and the envelope's sender is the sender the body names.
        """
        env = codec.decode_envelope(data)
        keys = self.directory.get(env.sender)
        body = env.body
        if env.kind in (Kind.SHARE, Kind.AGGREGATE):
            if env.signature:
                raise CodecError(f"{env.kind.value}: unexpected signature")
            if env.kind is Kind.AGGREGATE:
                try:
                    body = self._box(env.sender).decrypt(env.body)
                except (nacl.exceptions.CryptoError, ValueError, TypeError) as exc:
                    raise AuthError(f"aggregate from {env.sender!r} does not open: {exc}") from exc
        else:
            if len(env.signature) != SIGNATURE_BYTES:
                raise AuthError(f"{env.kind.value} from {env.sender!r}: missing or short signature")
            try:
                keys.verify.verify(env.body, env.signature)
            except nacl.exceptions.BadSignatureError as exc:
                raise AuthError(f"{env.kind.value} from {env.sender!r}: bad signature") from exc
        message = codec.decode_body(env.kind, body)
        claimed = getattr(message, "sender", None)
        if claimed is not None and claimed != env.sender:
            raise AuthError(f"{env.kind.value}: envelope sender {env.sender!r} != body sender {claimed!r}")
        if isinstance(message, Aggregate) and message.recipient != self.identity.node_id:
            raise AuthError(f"aggregate from {env.sender!r} is for {message.recipient!r}")
        return env.sender, message

    def sender_of(self, data: bytes) -> str:
        """The envelope's claimed sender, without authenticating (for logging rejections)."""
        return codec.decode_envelope(data).sender
