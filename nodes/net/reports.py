"""Signed reports that are not protocol messages: advice (vehicle -> its car), round reports
(base -> observers), the V2V graph and positions (bridge -> base, launcher).

Layout: msgpack ``{"f": sender, "b": bin(msgpack body), "s": bin(sig)}``; the signature covers
``binding.signing_context(kind, zone)`` and then the body bytes, so a report never verifies as
another kind (an advice as a graph) or in another zone. Decoding runs under msgpack limits and
every body is checked against its kind's schema (:data:`SCHEMAS`: required keys and exact types;
extra keys are allowed, so a newer sender may add some) before anyone reads it.
"""

from __future__ import annotations

import math
from typing import Any

import msgpack
import nacl.exceptions

from mpccsas import binding
from mpccsas.auth import Identity, KeyDirectory, Keyring
from mpccsas.binding import NO_DIGEST, Binding
from mpccsas.codec import MAX_STR, Limits, show, unpack_limited
from mpccsas.errors import AuthError, CodecError
from mpccsas.messages import MAX_EPOCH, MAX_MEMBERS, valid_id
from nodes.net.limits import FRAME_LIMITS

OUTER_LIMITS = Limits(max_bin_len=max(FRAME_LIMITS.values()), max_array_len=0, max_map_len=4)
BODY_LIMITS = Limits(max_bin_len=256, max_str_len=MAX_STR, max_array_len=4 * MAX_MEMBERS, max_map_len=MAX_MEMBERS + 64)

_INT, _FLOAT, _STR, _LIST, _MAP = int, float, str, list, dict
SCHEMAS: dict[str, dict[str, type | tuple[type, ...]]] = {
    "advice": {"r": _INT, "speed": _FLOAT, "idx": _INT, "t": _FLOAT},
    "report": {"r": _INT, "status": _STR, "members": _LIST, "reason": _STR, "idx": _INT, "epoch": _INT},
    "graph": {"epoch": _INT, "out": _MAP, "members": _LIST},
    "positions": {"epoch": _INT, "participants": _MAP},
}
"""Required body keys and their exact types, by report kind."""


def pack(identity: Identity, kind: str, zone: str, body: dict[str, Any]) -> bytes:
    raw: bytes = msgpack.packb(body, use_bin_type=True)
    sig = identity.sign(binding.signing_context(kind, zone) + raw)
    return msgpack.packb({"f": identity.node_id, "b": raw, "s": sig}, use_bin_type=True)  # type: ignore[no-any-return]


ADVICE_LIMITS = Limits(max_bin_len=4096, max_array_len=0, max_map_len=4)


def seal_advice(keyring: Keyring, recipient: str, round_id: int, body: dict[str, Any]) -> bytes:
    """A vehicle's advice, sealed to ``recipient`` (its car's driver): nobody else, the router and
    the base station included, reads the speed. Layout: msgpack ``{"f": sender, "t": recipient,
    "b": bin(sealed binding header + msgpack body)}``."""
    bound = Binding("advice", keyring.zone, round_id, keyring.identity.node_id, recipient, NO_DIGEST)
    sealed = keyring.seal(bound, msgpack.packb(body, use_bin_type=True))
    return msgpack.packb({"f": keyring.identity.node_id, "t": recipient, "b": sealed}, use_bin_type=True)  # type: ignore[no-any-return]


def advice_sender(data: bytes, me: str) -> str:
    """Who sealed an advice frame to ``me`` (before opening it). Raises CodecError."""
    outer = unpack_limited(data, "advice", ADVICE_LIMITS)
    if type(outer) is not dict or set(outer) != {"f", "t", "b"} or type(outer["b"]) is not bytes:
        raise CodecError("advice: expected a map with keys f, t, b")
    if not valid_id(outer["f"]) or outer["t"] != me:
        raise CodecError(f"advice: not sealed to us (from {show(outer['f'])} to {show(outer['t'])})")
    return outer["f"]  # type: ignore[no-any-return]


def open_advice(keyring: Keyring, data: bytes) -> tuple[str, dict[str, Any]]:
    """Open an advice frame sealed to us: (vehicle, body). Raises CodecError or AuthError."""
    sender = advice_sender(data, keyring.identity.node_id)
    bound, raw = keyring.open_from("advice", sender, unpack_limited(data, "advice", ADVICE_LIMITS)["b"])
    body = unpack_limited(raw, "advice", BODY_LIMITS)
    if type(body) is not dict:
        raise CodecError("advice: body is not a map")
    check("advice", body)
    if body["r"] != bound.round_id:
        raise AuthError(f"advice from {sender!r}: body and binding disagree on the round")
    return sender, body


def claimed_sender(data: bytes) -> str:
    """Who a report says it is from, before any check (to look up the key). Raises CodecError."""
    return _outer(data)[0]


def _outer(data: bytes) -> tuple[str, bytes, bytes]:
    outer = unpack_limited(data, "report", OUTER_LIMITS)
    if type(outer) is not dict or set(outer) != {"f", "b", "s"}:
        raise CodecError("report: expected a map with keys f, b, s")
    sender, raw, sig = outer["f"], outer["b"], outer["s"]
    if not valid_id(sender) or type(raw) is not bytes or type(sig) is not bytes:
        raise CodecError(f"report: malformed fields (sender {show(sender)})")
    return sender, raw, sig


def unpack(data: bytes, kind: str, zone: str, directory: KeyDirectory) -> tuple[str, dict[str, Any]]:
    """Decode and verify a ``kind`` report of ``zone``: (signer, body).

    Raises CodecError (malformed, or a body that breaks its schema) or AuthError (unknown
    signer, bad signature)."""
    sender, raw, sig = _outer(data)
    keys = directory.get(sender)
    try:
        keys.verify.verify(binding.signing_context(kind, zone) + raw, sig)
    except (nacl.exceptions.BadSignatureError, ValueError, TypeError) as exc:
        raise AuthError(f"{kind} from {sender!r}: bad signature") from exc
    body = unpack_limited(raw, kind, BODY_LIMITS)
    if type(body) is not dict:
        raise CodecError(f"{kind}: body is not a map")
    check(kind, body)
    return sender, body


def check(kind: str, body: dict[str, Any]) -> None:
    """Raise CodecError unless ``body`` has its kind's keys with their exact types (a bool is
    not an int), finite floats, and for graphs valid ids and an epoch in range."""
    for key, typ in SCHEMAS[kind].items():
        value = body.get(key)
        if value is None or type(value) is not typ:
            raise CodecError(f"{kind}.{key}: expected {getattr(typ, '__name__', typ)}")
        if type(value) is float and not math.isfinite(value):
            raise CodecError(f"{kind}.{key}: not finite")
    if kind == "graph":
        if not 0 <= body["epoch"] <= MAX_EPOCH:
            raise CodecError("graph.epoch: out of range")
        out, members = body["out"], body["members"]
        if not all(valid_id(m) for m in members) or len(members) > MAX_MEMBERS:
            raise CodecError("graph.members: expected at most MAX_MEMBERS node ids")
        for v, targets in out.items():
            if not valid_id(v) or type(targets) is not list or not all(valid_id(t) for t in targets):
                raise CodecError("graph.out: expected a map of node id -> list of node ids")
        per = body.get("per", {})
        if type(per) is not dict or not all(
            type(rates) is list
            and len(rates) == len(out.get(v, ()))
            and all(type(p) is float and 0.0 <= p < 1.0 for p in rates)
            for v, rates in per.items()
        ):
            raise CodecError("graph.per: expected a map of node id -> one rate in [0, 1) per out-neighbour")
    if kind == "report" and not all(valid_id(m) for m in body["members"]):
        raise CodecError("report.members: expected node ids")
    if kind == "positions" and not all(valid_id(v) and type(t) is str for v, t in body["participants"].items()):
        raise CodecError("positions.participants: expected a map of node id -> type name")
    lowest = -1 if kind == "report" else 0  # a report of round -1: a step with nobody to advise
    if kind in ("advice", "report") and not lowest <= body["r"] < 2**63:
        raise CodecError(f"{kind}.r: out of range")
