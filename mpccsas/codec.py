"""The msgpack codec: wire keys, byte layout, exact-type decoding.

Layout. Every message travels as an **envelope**, a msgpack map with exactly these keys::

    {"v": int  protocol version (PROTOCOL_VERSION),
     "k": str  message kind ("announce" | "share" | "aggregate" | "result" | "abort" | "groupkey" |
              "nack" | "seat"),
     "f": str  the sender's node id (whose key signed or sealed it),
     "b": bin  the body: a msgpack map, below,
     "s": bin  Ed25519 signature over "b" (64 bytes), or empty for messages that have one
               recipient and are authenticated by sealing instead: a share's vector is sealed
               inside its body; an aggregate's whole body is sealed to the base station}

Bodies (all keys required, no others allowed)::

    announce : r:int z:str base:str n:int lead:str md:bin(32) ro:bin(32) nc:int dummy:str|nil
               lo:float hi:float m:int ar:str fb:int mask:str a:float b:float to:float ep:int
               cb:float [rf:REFINES, only in a refinement round] [vx:true, only in a vertex round]
               [lx:[str], the bridge participants left out, only when some are]
    REFINES  : [r:int, ad:bin(32), idx:[int], span:float] (the round it refines: refine.py),
               [..., vo:float] if that round was a vertex round
    seat     : r:int node:str i:int out:[str] in:[str] path:[bin(32)] pl:[PLACE] mem:[str]
    PLACE    : [i:int, node:str, detail:bin(32), path:[bin(32)]]
    share    : r:int from:str to:str sealed:bin
    groupkey : r:int from:str to:str sealed:bin   (the 32-byte group key, sealed to "to")
    nack     : r:int from:str to:str sealed:bin   (a binding header only: "resend to me")
    aggregate: r:int from:str to:str vec:VEC ad:bin(32)
    result   : r:int idx:[int] ad:bin(32) [vo:float, only in a vertex round: vertex.py]
    abort    : r:int why:str
    VEC      : {dt:str ("<u8" | "<f8"), n:int, d:bin (n * 8 bytes, little-endian)}

``ad`` is the digest of the announce the message answers (:func:`announce_digest`). A share's
sealed payload is a binding header (binding.py) and the VEC map of its vector; an aggregate's
envelope body is a binding header and its body, sealed to the base station.

Optional keys (``rf``, ``vx``, ``lx``, ``vo``) are left out when unset, so messages without them keep
their bytes. Decoding checks exact types (a bool is not an int, an int is not a float), rejects missing or
extra keys and any size mismatch, and raises :class:`CodecError` on anything malformed; it never
unpickles. msgpack itself is given hard limits per container (:data:`ENVELOPE_LIMITS`,
:data:`BODY_LIMITS`), so a frame declaring a million-key map or a huge string is refused at its
header, before anything is allocated; error messages never echo more than a few bytes of what
the peer sent.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import msgpack

from .binding import digest
from .errors import CodecError
from .messages import (
    DIGEST_BYTES,
    MAX_GRID,
    MAX_MEMBERS,
    MAX_PATH,
    PROTOCOL_VERSION,
    Abort,
    Aggregate,
    Announce,
    Arithmetic,
    GroupKey,
    Kind,
    MaskMode,
    Message,
    Nack,
    Place,
    Refinement,
    Result,
    Seat,
    Share,
    Vector,
    kind_of,
    valid_id,
)

MAX_FRAME_BYTES = 4 * 1024 * 1024
"""No protocol frame is larger (a seat of the complete graph over MAX_MEMBERS stays below it)."""
MAX_STR = 256
"""Longest string anywhere in a frame: ids are at most MAX_ID_LEN, an abort reason 256."""
MAX_VECTOR_BYTES = 8 * MAX_GRID


@dataclass(frozen=True, slots=True)
class Limits:
    """Per-container limits handed to msgpack's unpacker (it refuses a frame at the header)."""

    max_bin_len: int
    max_str_len: int = MAX_STR
    max_array_len: int = MAX_MEMBERS
    max_map_len: int = MAX_MEMBERS + 1
    max_ext_len: int = 0


ENVELOPE_LIMITS = Limits(max_bin_len=MAX_FRAME_BYTES, max_array_len=0, max_map_len=8)
BODY_LIMITS = Limits(max_bin_len=MAX_VECTOR_BYTES + 1024, max_array_len=MAX_MEMBERS + 1)
VECTOR_LIMITS = Limits(max_bin_len=MAX_VECTOR_BYTES, max_array_len=0, max_map_len=4)

ENVELOPE_KEYS = frozenset({"v", "k", "f", "b", "s"})
VECTOR_KEYS = frozenset({"dt", "n", "d"})
BODY_KEYS: dict[Kind, frozenset[str]] = {
    Kind.ANNOUNCE: frozenset(
        {"r", "z", "base", "n", "lead", "md", "ro", "nc", "dummy", "lo", "hi", "m", "ar", "fb", "mask"}
        | {"a", "b", "to", "ep", "cb"}
    ),
    Kind.SEAT: frozenset({"r", "node", "i", "out", "in", "path", "pl", "mem", "an"}),
    Kind.SHARE: frozenset({"r", "from", "to", "sealed"}),
    Kind.GROUPKEY: frozenset({"r", "from", "to", "sealed"}),
    Kind.NACK: frozenset({"r", "from", "to", "sealed"}),
    Kind.AGGREGATE: frozenset({"r", "from", "to", "vec", "ad"}),
    Kind.RESULT: frozenset({"r", "idx", "ad"}),
    Kind.ABORT: frozenset({"r", "why"}),
}


OPTIONAL_KEYS: dict[Kind, frozenset[str]] = {
    Kind.ANNOUNCE: frozenset({"rf", "vx", "lx"}),
    Kind.RESULT: frozenset({"vo"}),
}
"""Keys a body may carry on top of BODY_KEYS: a refinement's ``rf``, a vertex round's ``vx`` and
its result's ``vo``, a bridge round's left-out participants ``lx``. Left out when unset, so other
messages keep their bytes."""


@dataclass(frozen=True, slots=True)
class Envelope:
    """A decoded envelope: the body is still bytes, so a signature can be checked over it."""

    kind: Kind
    sender: str
    body: bytes
    signature: bytes


# ---------------------------------------------------------------- low level


def _pack(obj: Any) -> bytes:
    return msgpack.packb(obj, use_bin_type=True)  # type: ignore[no-any-return]


def show(value: object, limit: int = 32) -> str:
    """A short, printable rendering of peer-supplied ``value`` for error messages and logs."""
    text = repr(value)
    return text if len(text) <= limit else f"{text[:limit]}...({len(text)} chars)"


def unpack_limited(data: bytes, what: str, limits: Limits) -> Any:
    """msgpack-decode ``data`` under ``limits``. Raises CodecError on anything it refuses."""
    if type(data) not in (bytes, bytearray):
        raise CodecError(f"{what}: expected bytes, got {type(data).__name__}")
    if len(data) > MAX_FRAME_BYTES:
        raise CodecError(f"{what}: {len(data)} bytes exceeds the {MAX_FRAME_BYTES}-byte limit")
    try:
        return msgpack.unpackb(
            bytes(data), raw=False, strict_map_key=True, use_list=True,
            max_bin_len=limits.max_bin_len, max_str_len=limits.max_str_len,
            max_array_len=limits.max_array_len, max_map_len=limits.max_map_len, max_ext_len=limits.max_ext_len,
        )  # fmt: skip
    except (msgpack.ExtraData, msgpack.FormatError, msgpack.StackError, ValueError, TypeError) as exc:
        # ValueError covers limits exceeded, bad UTF-8 and truncation; TypeError unhashable keys.
        raise CodecError(f"{what}: not valid msgpack ({show(str(exc), 80)})") from exc
    except RecursionError as exc:
        raise CodecError(f"{what}: nested too deeply") from exc


def _map(obj: Any, keys: frozenset[str], what: str) -> dict[str, Any]:
    if type(obj) is not dict:
        raise CodecError(f"{what}: expected a map, got {type(obj).__name__}")
    if obj.keys() != keys:  # one set comparison in C (a non-str key never equals ours)
        # Never sort or print the peer's keys: they may mix types or be huge.
        missing = sorted(k for k in keys if k not in obj)
        raise CodecError(f"{what}: wrong keys ({len(obj)} given, missing {missing})")
    return obj


def _typed(obj: dict[str, Any], key: str, typ: type, what: str) -> Any:
    value = obj[key]
    if type(value) is not typ:
        raise CodecError(f"{what}.{key}: expected {typ.__name__}, got {type(value).__name__}")
    return value


def _str_list(obj: dict[str, Any], key: str, what: str) -> tuple[str, ...]:
    value = _typed(obj, key, list, what)
    if not all(map(valid_id, value)):  # valid_id refuses anything but a str id
        raise CodecError(f"{what}.{key}: expected a list of node ids")
    return tuple(value)


def _int_list(obj: dict[str, Any], key: str, what: str) -> tuple[int, ...]:
    value = _typed(obj, key, list, what)
    if any(type(x) is not int for x in value):
        raise CodecError(f"{what}.{key}: expected a list of int")
    return tuple(value)


def _digest_field(obj: dict[str, Any], what: str, key: str = "ad") -> bytes:
    value = _typed(obj, key, bytes, what)
    if len(value) != DIGEST_BYTES:
        raise CodecError(f"{what}.{key}: expected {DIGEST_BYTES} bytes, got {len(value)}")
    return value  # type: ignore[no-any-return]


def _digests(value: Any, what: str) -> tuple[bytes, ...]:
    if (
        type(value) is not list
        or len(value) > MAX_PATH
        or any(type(d) is not bytes or len(d) != DIGEST_BYTES for d in value)
    ):
        raise CodecError(f"{what}: expected at most {MAX_PATH} digests of {DIGEST_BYTES} bytes")
    return tuple(value)


def _place(value: Any, what: str) -> Place:
    if type(value) is not list or len(value) != 4:
        raise CodecError(f"{what}: expected [index, node, detail, path]")
    index, node, detail, path = value
    if type(index) is not int or type(node) is not str or type(detail) is not bytes:
        raise CodecError(f"{what}: expected [int, str, bin, [bin]]")
    place: Place = _build(Place, what, index=index, node=node, detail=detail, path=_digests(path, f"{what}.path"))
    return place


def _refinement(value: Any, what: str) -> Refinement:
    if type(value) is not list or len(value) not in (4, 5):
        raise CodecError(f"{what}: expected [round, digest, positions, span] or [..., offset]")
    rid, ad, idx, span = value[:4]
    offset = value[4] if len(value) == 5 else None
    if type(rid) is not int or type(ad) is not bytes or type(idx) is not list or type(span) is not float:
        raise CodecError(f"{what}: expected [int, bin, [int], float]")
    if len(value) == 5 and type(offset) is not float:  # a nil there would be a second encoding
        raise CodecError(f"{what}: expected a float offset")
    if any(type(i) is not int for i in idx):
        raise CodecError(f"{what}: expected a list of int positions")
    rf: Refinement = _build(Refinement, what, round_id=rid, announce_digest=ad, wire_indices=tuple(idx), span=span,
                            offset=offset)  # fmt: skip
    return rf


def _build(cls: type, what: str, **kwargs: Any) -> Any:
    try:
        return cls(**kwargs)
    except ValueError as exc:
        raise CodecError(f"{what}: {show(str(exc), 120)}") from exc


# ---------------------------------------------------------------- vectors


def _vector_obj(vector: Vector) -> dict[str, Any]:
    return {"dt": vector.dtype, "n": len(vector), "d": vector.data}


def _vector_from(obj: Any, what: str) -> Vector:
    m = _map(obj, VECTOR_KEYS, what)
    dt = _typed(m, "dt", str, what)
    n = _typed(m, "n", int, what)
    data = _typed(m, "d", bytes, what)
    if n < 0 or len(data) != 8 * n:
        raise CodecError(f"{what}: length {n} does not match {len(data)} data bytes")
    vec: Vector = _build(Vector, what, dtype=dt, data=data)
    return vec


def encode_vector(vector: Vector) -> bytes:
    """The bytes a share seals: the VEC map."""
    return _pack(_vector_obj(vector))


def decode_vector(data: bytes) -> Vector:
    return _vector_from(unpack_limited(data, "vector", VECTOR_LIMITS), "vector")


# ---------------------------------------------------------------- bodies


def _keys(kind: Kind, raw: Any) -> frozenset[str]:
    """The keys a body of ``kind`` must have: BODY_KEYS plus whichever optional ones it carries."""
    keys = BODY_KEYS[kind]
    optional = OPTIONAL_KEYS.get(kind)
    if optional and type(raw) is dict:
        keys = keys | {k for k in optional if k in raw}
    return keys


def _announce_obj(a: Announce) -> dict[str, Any]:
    obj: dict[str, Any] = {
        "r": a.round_id, "z": a.zone, "base": a.base, "n": a.n_members,
        "lead": a.leader, "md": a.members_digest, "ro": a.roster,
        "nc": a.n_contributors, "dummy": a.dummy,
        "lo": float(a.grid_lo_kmh), "hi": float(a.grid_hi_kmh),
        "m": a.grid_m, "ar": a.arithmetic.value, "fb": a.frac_bits,
        "mask": a.mask.value, "a": float(a.affine_a), "b": float(a.affine_b),
        "to": float(a.timeout_s), "ep": a.epoch, "cb": float(a.cost_bound),
    }  # fmt: skip
    if a.refines is not None:
        rf = a.refines
        obj["rf"] = [rf.round_id, rf.announce_digest, list(rf.wire_indices), float(rf.span)]
        if rf.offset is not None:
            obj["rf"].append(float(rf.offset))
    if a.vertex:
        obj["vx"] = True
    if a.left_out:
        obj["lx"] = list(a.left_out)
    return obj


def _announce_from(m: dict[str, Any], what: str) -> Announce:
    dummy = m["dummy"]
    if dummy is not None and type(dummy) is not str:
        raise CodecError(f"{what}.dummy: expected str or nil")
    return _build(  # type: ignore[no-any-return]
        Announce, what, round_id=_typed(m, "r", int, what), zone=_typed(m, "z", str, what),
        base=_typed(m, "base", str, what), n_members=_typed(m, "n", int, what), leader=_typed(m, "lead", str, what),
        members_digest=_digest_field(m, what, "md"), roster=_digest_field(m, what, "ro"),
        n_contributors=_typed(m, "nc", int, what), dummy=dummy,
        grid_lo_kmh=_typed(m, "lo", float, what), grid_hi_kmh=_typed(m, "hi", float, what),
        grid_m=_typed(m, "m", int, what), arithmetic=_enum(Arithmetic, _typed(m, "ar", str, what), what),
        frac_bits=_typed(m, "fb", int, what), mask=_enum(MaskMode, _typed(m, "mask", str, what), what),
        affine_a=_typed(m, "a", float, what), affine_b=_typed(m, "b", float, what),
        timeout_s=_typed(m, "to", float, what), epoch=_typed(m, "ep", int, what),
        cost_bound=_typed(m, "cb", float, what),
        refines=_refinement(m["rf"], f"{what}.rf") if "rf" in m else None,
        vertex=_flag(m, "vx", what), left_out=_left_out(m, what),
    )  # fmt: skip


def _left_out(m: dict[str, Any], what: str) -> tuple[str, ...]:
    """The optional ``lx``: absent, or a non-empty list of ids (an empty one would be a second
    encoding of none)."""
    if "lx" not in m:
        return ()
    ids = _str_list(m, "lx", what)
    if not ids:
        raise CodecError(f"{what}.lx: expected a non-empty list or no key")
    return ids


def _flag(m: dict[str, Any], key: str, what: str) -> bool:
    """An optional flag: absent, or exactly true (a false one would give a second encoding)."""
    if key not in m:
        return False
    if m[key] is not True:
        raise CodecError(f"{what}.{key}: expected true or no key")
    return True


def encode_body(message: Message) -> bytes:
    """The body bytes of ``message`` (what a signature covers)."""
    obj: dict[str, Any]
    if isinstance(message, Announce):
        obj = _announce_obj(message)
    elif isinstance(message, (Share, GroupKey, Nack)):
        obj = {"r": message.round_id, "from": message.sender, "to": message.recipient, "sealed": message.sealed}
    elif isinstance(message, Aggregate):
        obj = {"r": message.round_id, "from": message.sender, "to": message.recipient,
               "vec": _vector_obj(message.vector), "ad": message.announce_digest}  # fmt: skip
    elif isinstance(message, Seat):
        obj = {"r": message.round_id, "node": message.node, "i": message.index, "out": list(message.out),
               "in": list(message.ins), "path": list(message.path), "mem": list(message.members),
               "pl": [[p.index, p.node, p.detail, list(p.path)] for p in message.places],
               "an": None if message.announce is None else _announce_obj(message.announce)}  # fmt: skip
    elif isinstance(message, Result):
        obj = {"r": message.round_id, "idx": list(message.wire_indices), "ad": message.announce_digest}
        if message.offset is not None:
            obj["vo"] = float(message.offset)
    elif isinstance(message, Abort):
        obj = {"r": message.round_id, "why": message.reason}
    else:
        raise TypeError(f"not a protocol message: {type(message).__name__}")
    return _pack(obj)


def _enum(enum: type, value: str, what: str) -> Any:
    try:
        return enum(value)
    except ValueError as exc:
        raise CodecError(f"{what}: unknown value {show(value)}") from exc


_SEALED_TYPES: dict[Kind, type] = {Kind.SHARE: Share, Kind.GROUPKEY: GroupKey, Kind.NACK: Nack}
"""Kinds whose body is routing fields plus one payload sealed to the recipient."""


def decode_body(kind: Kind, body: bytes) -> Message:
    """Decode a body of a known kind. Raises CodecError on anything malformed."""
    what = kind.value
    raw = unpack_limited(body, what, BODY_LIMITS)
    m = _map(raw, _keys(kind, raw), what)
    r = _typed(m, "r", int, what)
    if kind is Kind.ANNOUNCE:
        return _announce_from(m, what)
    if kind is Kind.SEAT:
        places = tuple(_place(p, f"{what}.pl") for p in _typed(m, "pl", list, what))
        an = m["an"]
        inner = f"{what}.an"
        announce = None if an is None else _announce_from(_map(an, _keys(Kind.ANNOUNCE, an), inner), inner)
        return _build(  # type: ignore[no-any-return]
            Seat, what, round_id=r, node=_typed(m, "node", str, what), index=_typed(m, "i", int, what),
            out=_str_list(m, "out", what), ins=_str_list(m, "in", what), path=_digests(m["path"], f"{what}.path"),
            places=places, members=_str_list(m, "mem", what),
            announce=announce,
        )  # fmt: skip
    if kind in _SEALED_TYPES:
        return _build(  # type: ignore[no-any-return]
            _SEALED_TYPES[kind], what, round_id=r, sender=_typed(m, "from", str, what),
            recipient=_typed(m, "to", str, what), sealed=_typed(m, "sealed", bytes, what),
        )  # fmt: skip
    if kind is Kind.AGGREGATE:
        return _build(  # type: ignore[no-any-return]
            Aggregate, what, round_id=r, sender=_typed(m, "from", str, what),
            vector=_vector_from(m["vec"], f"{what}.vec"), recipient=_typed(m, "to", str, what),
            announce_digest=_digest_field(m, what),
        )  # fmt: skip
    if kind is Kind.RESULT:
        return _build(  # type: ignore[no-any-return]
            Result, what, round_id=r, wire_indices=_int_list(m, "idx", what), announce_digest=_digest_field(m, what),
            offset=_typed(m, "vo", float, what) if "vo" in m else None,
        )  # fmt: skip
    return _build(Abort, what, round_id=r, reason=_typed(m, "why", str, what))  # type: ignore[no-any-return]


# ---------------------------------------------------------------- envelopes


def encode_envelope(kind: Kind, sender: str, body: bytes, signature: bytes) -> bytes:
    return _pack({"v": PROTOCOL_VERSION, "k": kind.value, "f": sender, "b": body, "s": signature})


def decode_envelope(data: bytes) -> Envelope:
    """Decode the outer map; the body stays bytes. Raises CodecError."""
    m = _map(unpack_limited(data, "envelope", ENVELOPE_LIMITS), ENVELOPE_KEYS, "envelope")
    version = _typed(m, "v", int, "envelope")
    if version != PROTOCOL_VERSION:
        raise CodecError(f"envelope: protocol version {version}, expected {PROTOCOL_VERSION}")
    kind = _enum(Kind, _typed(m, "k", str, "envelope"), "envelope.k")
    sender = _typed(m, "f", str, "envelope")
    if not valid_id(sender):
        raise CodecError(f"envelope.f: not a node id: {show(sender)}")
    return Envelope(kind, sender, _typed(m, "b", bytes, "envelope"), _typed(m, "s", bytes, "envelope"))


def encode_message(message: Message, sender: str, signature: bytes = b"") -> bytes:
    """Unsigned convenience: envelope(body(message)). Signing lives in auth.py."""
    return encode_envelope(kind_of(message), sender, encode_body(message), signature)


def announce_digest(announce: Announce) -> bytes:
    """The digest shares, aggregates and results bind to: of the announce's body (which commits
    to the roster, and so to every seat)."""
    return digest(encode_body(announce))


def decode_message(data: bytes) -> tuple[Envelope, Message]:
    """Decode an envelope and its body, without checking the signature."""
    env = decode_envelope(data)
    return env, decode_body(env.kind, env.body)
