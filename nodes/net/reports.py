"""Signed reports that are not protocol messages: advice (vehicle -> its car) and round reports
(base -> observers). Layout: msgpack ``{"f": sender, "b": bin(msgpack body), "s": bin(sig)}``."""

from __future__ import annotations

from typing import Any

import msgpack
import nacl.exceptions

from mpccsas.auth import Identity, KeyDirectory
from mpccsas.errors import AuthError, CodecError


def pack(identity: Identity, body: dict[str, Any]) -> bytes:
    raw = msgpack.packb(body, use_bin_type=True)
    return msgpack.packb({"f": identity.node_id, "b": raw, "s": identity.sign(raw)}, use_bin_type=True)  # type: ignore[no-any-return]


def unpack(data: bytes, directory: KeyDirectory | None = None) -> tuple[str, dict[str, Any]]:
    """Decode a report; with ``directory``, also verify its signature (AuthError if bad)."""
    try:
        outer = msgpack.unpackb(data, raw=False)
        sender, raw, sig = outer["f"], outer["b"], outer["s"]
        body = msgpack.unpackb(raw, raw=False)
    except (ValueError, TypeError, KeyError, msgpack.ExtraData, msgpack.FormatError, msgpack.StackError) as exc:
        raise CodecError(f"report: malformed ({exc!r})") from exc
    if type(sender) is not str or type(body) is not dict or type(sig) is not bytes:
        raise CodecError("report: malformed fields")
    if directory is not None:
        try:
            directory.get(sender).verify.verify(raw, sig)
        except nacl.exceptions.BadSignatureError as exc:
            raise AuthError(f"report from {sender!r}: bad signature") from exc
    return sender, body
