"""The codec rejects anything malformed; authentication rejects forgeries and replays."""

from __future__ import annotations

import contextlib
import dataclasses

import msgpack
import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from mpccsas import binding, codec
from mpccsas.auth import Identity, KeyDirectory, Keyring
from mpccsas.binding import Binding
from mpccsas.errors import AuthError, CodecError
from mpccsas.messages import (
    PROTOCOL_VERSION,
    Abort,
    Aggregate,
    Announce,
    Arithmetic,
    Kind,
    MaskMode,
    Message,
    Place,
    Result,
    Seat,
    Share,
    Vector,
)


def announce(**over: object) -> Announce:
    fields: dict[str, object] = dict(
        round_id=3, zone="z", base="base", n_members=2, leader="a", members_digest=bytes(32),
        roster=bytes(range(32)), n_contributors=2, dummy=None, grid_lo_kmh=5.0, grid_hi_kmh=140.0, grid_m=10,
        arithmetic=Arithmetic.RING, frac_bits=16, mask=MaskMode.AFFINE, affine_a=2.0, affine_b=10.0, timeout_s=1.0,
        epoch=0, cost_bound=1e6,
    )  # fmt: skip
    fields.update(over)
    return Announce(**fields)  # type: ignore[arg-type]


AD = codec.announce_digest(announce())

SAMPLES: list[Message] = [
    announce(),
    Share(3, "a", "b", b"\x01" * 40),
    Aggregate(3, "a", Vector.of(np.arange(10, dtype=np.uint64)), "base", AD),
    Aggregate(3, "a", Vector.of(np.linspace(0, 1, 10)), "base", AD),
    Result(3, (4,), AD),
    Abort(3, "member left"),
    Seat(3, "a", 0, ("b",), ("b",), (bytes(32),), (Place(1, "b", bytes(32), (bytes(32),)),), ("a", "b")),
    Seat(3, "a", 0, ("b",), ("b",), (bytes(32),), (), (), announce()),
]


@pytest.mark.parametrize("msg", SAMPLES, ids=lambda m: type(m).__name__)
def test_round_trip(msg: Message) -> None:
    env, back = codec.decode_message(codec.encode_message(msg, "a"))
    assert back == msg and env.sender == "a"


def _body(msg: Message) -> dict[str, object]:
    return msgpack.unpackb(codec.encode_body(msg))  # type: ignore[no-any-return]


def _frame(kind: str, body: dict[str, object], version: int = PROTOCOL_VERSION) -> bytes:
    return msgpack.packb({"v": version, "k": kind, "f": "a", "b": msgpack.packb(body), "s": b""})  # type: ignore[no-any-return]


def test_rejects_wrong_version() -> None:
    with pytest.raises(CodecError, match="version"):
        codec.decode_message(_frame("result", _body(SAMPLES[4]), version=1))


def test_rejects_unknown_kind_and_garbage() -> None:
    with pytest.raises(CodecError):
        codec.decode_message(_frame("hello", {}))
    for junk in (b"", b"\xc1", b"\x93\x01\x02", b"not msgpack at all", codec.encode_message(SAMPLES[0], "a")[:-3]):
        with pytest.raises(CodecError):
            codec.decode_message(junk)


@pytest.mark.parametrize("msg", SAMPLES, ids=lambda m: type(m).__name__)
def test_rejects_missing_and_extra_keys(msg: Message) -> None:
    body = _body(msg)
    kind = codec.decode_envelope(codec.encode_message(msg, "a")).kind.value
    for key in body:
        short = {k: v for k, v in body.items() if k != key}
        with pytest.raises(CodecError, match=f"missing .*{key}"):
            codec.decode_message(_frame(kind, short))
    with pytest.raises(CodecError, match="wrong keys"):
        codec.decode_message(_frame(kind, {**body, "zz": 1}))


def test_rejects_bool_for_int_and_int_for_float() -> None:
    body = _body(SAMPLES[4])
    with pytest.raises(CodecError, match="expected int"):
        codec.decode_message(_frame("result", {**body, "r": True}))
    a = _body(SAMPLES[0])
    with pytest.raises(CodecError, match="expected float"):
        codec.decode_message(_frame("announce", {**a, "lo": 5}))
    with pytest.raises(CodecError, match="expected int"):
        codec.decode_message(_frame("announce", {**a, "m": 10.0}))


def test_rejects_wrong_dtype_and_length() -> None:
    body = _body(SAMPLES[2])
    vec = dict(body["vec"])  # type: ignore[call-overload]
    with pytest.raises(CodecError, match="dtype"):
        codec.decode_message(_frame("aggregate", {**body, "vec": {**vec, "dt": "<i8"}}))
    with pytest.raises(CodecError, match="length"):
        codec.decode_message(_frame("aggregate", {**body, "vec": {**vec, "n": 11}}))
    with pytest.raises(CodecError, match="length"):
        codec.decode_message(_frame("aggregate", {**body, "vec": {**vec, "d": vec["d"][:-1]}}))


def test_rejects_semantically_invalid_announce() -> None:
    a = _body(SAMPLES[0])
    with pytest.raises(CodecError, match="contributors"):
        codec.decode_message(_frame("announce", {**a, "nc": 5}))
    with pytest.raises(CodecError, match="32 bytes"):
        codec.decode_message(_frame("announce", {**a, "ro": b"short"}))
    seat = _body(SAMPLES[-1])
    with pytest.raises(CodecError, match="digests"):
        codec.decode_message(_frame("seat", {**seat, "path": [b"x"] * 3}))
    with pytest.raises(CodecError, match="own neighbour"):
        codec.decode_message(_frame("seat", {**seat, "out": ["a"]}))
    with pytest.raises(CodecError, match="index, node"):
        codec.decode_message(_frame("seat", {**seat, "pl": [[1, "b"]]}))
    with pytest.raises(CodecError, match=r"a > 0"):
        codec.decode_message(_frame("announce", {**a, "a": -1.0}))


@given(st.binary(max_size=200))
def test_arbitrary_bytes_never_raise_anything_but_codec_error(data: bytes) -> None:
    with contextlib.suppress(CodecError):
        codec.decode_message(data)


def _keyrings() -> dict[str, Keyring]:
    d = KeyDirectory()
    ids = {n: Identity.generate(n) for n in ("a", "b", "base")}
    for n, i in ids.items():
        d.add(n, i.public_key)
    return {n: Keyring(i, d, "z") for n, i in ids.items()}


def test_signatures_and_sealing() -> None:
    k = _keyrings()
    # broadcasts are signed: a flipped byte breaks the signature, b cannot speak for the base
    res = SAMPLES[4]
    sender, back = k["a"].unpack(k["base"].pack(res))
    assert sender == "base" and back == res
    env = codec.decode_envelope(k["base"].pack(res))
    forged = codec.encode_envelope(env.kind, env.sender, env.body[:-1] + bytes([env.body[-1] ^ 1]), env.signature)
    with pytest.raises(AuthError, match="bad signature"):
        k["a"].unpack(forged)
    impostor = codec.encode_envelope(Kind.RESULT, "base", env.body, k["b"].sign(Kind.RESULT, env.body))
    with pytest.raises(AuthError, match="bad signature"):
        k["a"].unpack(impostor)
    # the base's signature over the same bytes as another kind, or in another zone, is refused
    as_abort = codec.encode_envelope(Kind.ABORT, "base", env.body, env.signature)
    with pytest.raises((AuthError, CodecError)):
        k["a"].unpack(as_abort)
    other_zone = Keyring(k["a"].identity, k["a"].directory, "y")
    with pytest.raises(AuthError, match="bad signature"):
        other_zone.unpack(k["base"].pack(res))
    bare = codec.encode_envelope(Kind.RESULT, "base", env.body, k["base"].identity.sign(env.body))
    with pytest.raises(AuthError, match="bad signature"):
        k["a"].unpack(bare)  # a signature without the kind-and-zone context
    # an aggregate is sealed to the base station: opaque on the wire, only the base opens it
    agg = SAMPLES[2]
    frame = k["a"].pack(agg)
    assert agg.vector.data not in frame
    assert k["base"].unpack(frame) == ("a", agg)
    with pytest.raises(AuthError, match="does not open"):
        k["b"].unpack(frame)  # not the recipient
    env = codec.decode_envelope(frame)
    with pytest.raises(AuthError, match="does not open"):
        k["base"].unpack(codec.encode_envelope(Kind.AGGREGATE, "b", env.body, b""))  # b cannot pose as a
    with pytest.raises(CodecError, match="unexpected signature"):
        k["base"].unpack(codec.encode_envelope(Kind.AGGREGATE, "a", env.body, b"x" * 64))
    # b seals an aggregate that claims to come from a
    claims_a = dataclasses.replace(agg, sender="a")
    body = codec.encode_body(claims_a)
    bound = Binding("aggregate", "z", 3, "b", "base", AD)
    sealed_by_b = k["b"].seal(bound, body)
    with pytest.raises(AuthError, match="body sender"):
        k["base"].unpack(codec.encode_envelope(Kind.AGGREGATE, "b", sealed_by_b, b""))
    # an aggregate whose binding names another round than its body
    wrong_round = k["a"].seal(Binding("aggregate", "z", 4, "a", "base", AD), body)
    with pytest.raises(AuthError, match="disagree"):
        k["base"].unpack(codec.encode_envelope(Kind.AGGREGATE, "a", wrong_round, b""))
    # unknown sender
    stranger = Keyring(Identity.generate("zed"), KeyDirectory(), "z")
    with pytest.raises(AuthError, match="unknown"):
        k["base"].unpack(stranger.pack(dataclasses.replace(SAMPLES[5])))


SEAT = dataclasses.replace(SAMPLES[7], announce=announce())


def test_a_seat_is_macd_for_its_node_alone() -> None:
    k = _keyrings()
    frame = k["base"].pack(SEAT)
    assert k["a"].unpack(frame) == ("base", SEAT)
    env = codec.decode_envelope(frame)
    flipped = codec.encode_envelope(env.kind, env.sender, env.body[:-1] + bytes([env.body[-1] ^ 1]), env.signature)
    with pytest.raises(AuthError, match="bad MAC"):
        k["a"].unpack(flipped)
    with pytest.raises(AuthError, match="bad MAC"):
        k["b"].unpack(frame)  # a's seat delivered to b: b's key with the base is another
    with pytest.raises(AuthError, match="MAC"):
        k["a"].unpack(codec.encode_envelope(Kind.SEAT, "base", env.body, b""))  # unauthenticated
    with pytest.raises(AuthError, match="MAC"):
        k["a"].unpack(codec.encode_envelope(Kind.SEAT, "base", env.body, k["base"].sign(Kind.ANNOUNCE, env.body)))
    # b, who shares a key with the base too, cannot pose as the base to a
    with pytest.raises(AuthError, match="bad MAC"):
        k["a"].unpack(codec.encode_envelope(Kind.SEAT, "base", env.body, k["b"].mac(Kind.SEAT, "a", env.body)))
    # reflection: the MAC key is the same both ways, the direction in the context is not
    mine = k["a"].mac(Kind.SEAT, "base", env.body)
    with pytest.raises(AuthError, match="bad MAC"):
        k["a"].unpack(codec.encode_envelope(Kind.SEAT, "base", env.body, mine))
    with pytest.raises(AuthError, match="bad MAC"):
        Keyring(k["a"].identity, k["a"].directory, "y").unpack(frame)  # another zone


def test_a_seat_for_another_node_or_with_another_base_announce_is_refused() -> None:
    k = _keyrings()
    for_b = dataclasses.replace(SEAT, node="b", out=("a",), ins=("a",))
    body = codec.encode_body(for_b)
    with pytest.raises(AuthError, match="is for 'b'"):
        k["a"].unpack(codec.encode_envelope(Kind.SEAT, "base", body, k["base"].mac(Kind.SEAT, "a", body)))
    foreign = dataclasses.replace(SEAT, announce=announce(base="b"))
    with pytest.raises(AuthError, match="announce of 'b'"):
        k["a"].unpack(k["base"].pack(foreign))


@pytest.mark.parametrize("outcome", [SAMPLES[4], SAMPLES[5]], ids=["result", "abort"])
def test_a_members_copy_of_the_outcome_is_macd_and_the_broadcast_stays_signed(outcome: Message) -> None:
    k = _keyrings()
    assert k["a"].unpack(k["base"].pack_for(outcome, "a")) == ("base", outcome)  # type: ignore[arg-type]
    assert k["a"].unpack(k["base"].pack(outcome)) == ("base", outcome)  # the signed broadcast
    with pytest.raises(AuthError, match="bad MAC"):
        k["b"].unpack(k["base"].pack_for(outcome, "a"))  # type: ignore[arg-type]
    env = codec.decode_envelope(k["base"].pack_for(outcome, "a"))  # type: ignore[arg-type]
    as_other = Kind.ABORT if env.kind is Kind.RESULT else Kind.RESULT
    with pytest.raises((AuthError, CodecError)):
        k["a"].unpack(codec.encode_envelope(as_other, "base", env.body, env.signature))
    with pytest.raises(AuthError, match="bad MAC"):
        k["a"].unpack(codec.encode_envelope(env.kind, "base", env.body, k["b"].mac(env.kind, "a", env.body)))
    with pytest.raises(TypeError):
        k["base"].pack_for(SEAT, "a")  # type: ignore[arg-type]


def _share(round_id: int = 7, sender: str = "a", recipient: str = "b", zone: str = "z") -> Binding:
    return Binding("share", zone, round_id, sender, recipient, AD)


def test_sealed_share_opens_only_for_recipient_round_zone_and_announce() -> None:
    k = _keyrings()
    sealed = k["a"].seal(_share(), b"secret vector")
    assert b"secret vector" not in sealed
    assert k["b"].unseal(_share(), sealed) == b"secret vector"
    with pytest.raises(AuthError, match="another round_id"):
        k["b"].unseal(_share(round_id=8), sealed)
    with pytest.raises(AuthError, match="another announce"):
        k["b"].unseal(dataclasses.replace(_share(), announce=b"\x07" * 32), sealed)
    assert k["b"].unseal(dataclasses.replace(_share(), announce=b"\x07" * 32), sealed, check_announce=False)
    with pytest.raises(AuthError, match="another zone"):
        Keyring(k["b"].identity, k["b"].directory, "y").unseal(_share(zone="y"), sealed)
    with pytest.raises(AuthError, match="another kind"):
        k["b"].unseal(dataclasses.replace(_share(), kind="aggregate"), sealed)
    with pytest.raises(AuthError):
        k["base"].unseal(_share(recipient="base"), sealed)  # not the recipient
    with pytest.raises(AuthError):
        k["b"].unseal(_share(sender="base"), sealed)  # wrong claimed sender
    with pytest.raises(AuthError, match="only as ourselves"):
        k["a"].seal(_share(sender="b", recipient="a"), b"x")


def test_reflected_share_does_not_open_at_its_sender() -> None:
    """crypto_box(a, b) == crypto_box(b, a): the header, not the key, says who sealed for whom."""
    k = _keyrings()
    sealed = k["a"].seal(_share(sender="a", recipient="b"), b"a's share for b")
    assert k["a"]._box("b").decrypt(sealed)  # the box alone opens at a: the attack's premise
    with pytest.raises(AuthError, match="another sender"):
        k["a"].unseal(_share(sender="b", recipient="a"), sealed)


@given(st.binary(max_size=300))
def test_binding_split_takes_any_bytes(data: bytes) -> None:
    try:
        bound, rest = binding.split(binding.DOMAIN + data)
    except AuthError:
        return
    if bound.kind in binding.SEAL_KINDS and all(0 < len(f) < 256 for f in (bound.zone, bound.sender, bound.recipient)):
        assert bound.encode() + rest == binding.DOMAIN + data


def test_key_directory_refuses_key_change() -> None:
    d = KeyDirectory()
    d.add("a", Identity.generate("a").public_key)
    with pytest.raises(AuthError, match="different key"):
        d.add("a", Identity.generate("a").public_key)
