"""Check-in certificates: how a node learns another node's key and why it can trust it.

The fleet operator holds a CA signing key (Ed25519). Provisioning a node means issuing a
certificate: the CA's signature over (node id, role, public key). Nodes publish their
certificate when they check in; every receiver verifies it against the CA public key it was
configured with before adding the key to its directory. The router, which sees every payload,
therefore cannot substitute a key without the CA's private key.

Layout: a msgpack map ``{"v": int, "id": str, "role": str, "pk": bin(32), "sig": bin(64)}``, the
signature covering the msgpack encoding of ``[v, id, role, pk]``.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import msgpack
import nacl.exceptions
import nacl.signing

from .auth import KEY_BYTES, SIGNATURE_BYTES, Identity, KeyDirectory
from .errors import AuthError, CodecError
from .messages import MAX_ID_LEN

CERT_VERSION = 1
ROLES = frozenset({"vehicle", "base", "dummy", "bridge", "observer"})
_KEYS = frozenset({"v", "id", "role", "pk", "sig"})


@dataclass(frozen=True, slots=True)
class Certificate:
    node_id: str
    role: str
    public_key: bytes


def _signed_part(node_id: str, role: str, public_key: bytes) -> bytes:
    return msgpack.packb([CERT_VERSION, node_id, role, public_key], use_bin_type=True)  # type: ignore[no-any-return]


def issue(ca: Identity, node_id: str, role: str, public_key: bytes) -> bytes:
    """The CA signs ``node_id``'s key for ``role``; returns the encoded certificate."""
    if role not in ROLES:
        raise ValueError(f"role must be one of {sorted(ROLES)}, got {role!r}")
    if not 0 < len(node_id) <= MAX_ID_LEN:
        raise ValueError(f"node id must have 1..{MAX_ID_LEN} chars")
    sig = ca.sign(_signed_part(node_id, role, public_key))
    return msgpack.packb(  # type: ignore[no-any-return]
        {"v": CERT_VERSION, "id": node_id, "role": role, "pk": public_key, "sig": sig}, use_bin_type=True
    )


def verify(data: bytes, ca_public_key: bytes) -> Certificate:
    """Decode and check a certificate. Raises CodecError (malformed) or AuthError (forged)."""
    try:
        obj: Any = msgpack.unpackb(data, raw=False, strict_map_key=True)
    except (ValueError, TypeError, msgpack.ExtraData, msgpack.FormatError, msgpack.StackError) as exc:
        raise CodecError(f"certificate: not valid msgpack ({exc})") from exc
    if type(obj) is not dict or set(obj) != _KEYS:
        raise CodecError("certificate: wrong keys")
    v, node_id, role, pk, sig = (obj[k] for k in ("v", "id", "role", "pk", "sig"))
    if type(v) is not int or v != CERT_VERSION:
        raise CodecError(f"certificate: version {v!r}, expected {CERT_VERSION}")
    if type(node_id) is not str or not 0 < len(node_id) <= MAX_ID_LEN or type(role) is not str or role not in ROLES:
        raise CodecError("certificate: bad id or role")
    if type(pk) is not bytes or len(pk) != KEY_BYTES or type(sig) is not bytes or len(sig) != SIGNATURE_BYTES:
        raise CodecError("certificate: bad key or signature length")
    try:
        nacl.signing.VerifyKey(ca_public_key).verify(_signed_part(node_id, role, pk), sig)
    except (nacl.exceptions.BadSignatureError, nacl.exceptions.CryptoError, ValueError, TypeError) as exc:
        raise AuthError(f"certificate of {node_id!r} is not signed by the fleet CA") from exc
    return Certificate(node_id, role, pk)


def admit(directory: KeyDirectory, data: bytes, ca_public_key: bytes, *, expect_id: str | None = None) -> Certificate:
    """Verify a certificate and add its key to ``directory``. Raises CodecError/AuthError."""
    cert = verify(data, ca_public_key)
    if expect_id is not None and cert.node_id != expect_id:
        raise AuthError(f"certificate names {cert.node_id!r}, expected {expect_id!r}")
    directory.add(cert.node_id, cert.public_key)
    return cert
