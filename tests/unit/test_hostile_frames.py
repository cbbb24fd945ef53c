"""Random and mutated frames against the codec and the keyring: only the documented errors.

The codec and ``Keyring.unpack`` may raise CodecError (malformed) or AuthError (not authentic)
and nothing else, whatever the bytes: mixed-type map keys, huge or deep containers, invalid ids,
truncations and bit flips of genuine frames, envelopes re-wrapped around another frame's body.
"""

from __future__ import annotations

import contextlib
import dataclasses
import time
from typing import Any

import msgpack
import numpy as np
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from mpccsas import codec
from mpccsas.auth import Keyring
from mpccsas.basestation import BaseStationMachine, RoundParams
from mpccsas.binding import Binding
from mpccsas.errors import AuthError, CodecError
from mpccsas.fakelink import make_keyrings
from mpccsas.graph import Digraph
from mpccsas.grid import SpeedGrid
from mpccsas.messages import Abort, Aggregate, Announce, Result, Seat, Share, Vector

IDS = ["a", "b", "c"]
RINGS = make_keyrings([*IDS, "base"], np.random.default_rng(7), zone="z")
BASE = BaseStationMachine("base", RoundParams(zone="z", grid=SpeedGrid(5, 140, 8)))
_STARTED = BASE.start_round(IDS, Digraph.ring(IDS), 0.0)
(ANNOUNCE,) = [m for m in _STARTED if isinstance(m, Announce)]
SEAT = next(m for m in _STARTED if isinstance(m, Seat))
AD = codec.announce_digest(ANNOUNCE)
VEC = Vector.of(np.arange(8, dtype=np.uint64))


def _genuine() -> list[bytes]:
    share = Share(1, "a", "b", RINGS["a"].seal(Binding("share", "z", 1, "a", "b", AD), codec.encode_vector(VEC)))
    return [
        RINGS["base"].pack(ANNOUNCE),
        RINGS["a"].pack(share),
        RINGS["a"].pack(Aggregate(1, "a", VEC, "base", AD)),
        RINGS["base"].pack(Result(1, (3,), AD)),
        RINGS["base"].pack(Result(1, (3,), AD, -0.5)),  # a vertex result (mpccsas/vertex.py)
        RINGS["base"].pack(dataclasses.replace(ANNOUNCE, vertex=True)),
        RINGS["base"].pack(SEAT),
        RINGS["base"].pack(Abort(1, "x")),
    ]


GENUINE = _genuine()

keys = st.one_of(st.text(max_size=8), st.binary(max_size=8), st.integers(), st.sampled_from(["v", "k", "f", "b", "s"]))
scalars = st.one_of(
    st.none(), st.booleans(), st.integers(min_value=-(2**63), max_value=2**64 - 1), st.floats(),
    st.text(max_size=40), st.binary(max_size=80), st.sampled_from(["a//b", "*", "$*", "**", "é", "x" * 300]),
)  # fmt: skip
values = st.recursive(
    scalars, lambda inner: st.lists(inner, max_size=6) | st.dictionaries(keys, inner, max_size=6), max_leaves=30
)


def _pack(obj: Any) -> bytes | None:
    try:
        return msgpack.packb(obj, use_bin_type=True, strict_types=False)  # type: ignore[no-any-return]
    except (TypeError, ValueError, OverflowError):
        return None


envelopes = st.fixed_dictionaries(
    {"v": st.sampled_from([2, 1, True, 2.0]), "k": st.sampled_from(["announce", "share", "aggregate", "result",
                                                                     "abort", "x"]),
     "f": st.sampled_from(["a", "b", "base", "a//b", "", "zz"]), "b": st.binary(max_size=200) | values.map(_pack),
     "s": st.binary(max_size=80)},
    optional={"zz": values},
).map(_pack)  # fmt: skip


def _mutations(frame: bytes, data: st.DataObject) -> bytes:
    how = data.draw(st.sampled_from(["flip", "truncate", "splice", "extend"]))
    if how == "flip" and frame:
        i = data.draw(st.integers(0, len(frame) - 1))
        return frame[:i] + bytes([frame[i] ^ (1 << data.draw(st.integers(0, 7)))]) + frame[i + 1 :]
    if how == "truncate":
        return frame[: data.draw(st.integers(0, max(len(frame) - 1, 0)))]
    if how == "splice":
        other = data.draw(st.sampled_from(GENUINE))
        cut = data.draw(st.integers(0, len(frame)))
        return frame[:cut] + other[cut:]
    return frame + data.draw(st.binary(min_size=1, max_size=20))


def _only_documented_errors(frame: bytes | None, ring: Keyring) -> None:
    if frame is None:
        return
    for decode in (codec.decode_message, ring.unpack):
        with contextlib.suppress(CodecError, AuthError):
            decode(frame)


@settings(max_examples=400, suppress_health_check=[HealthCheck.too_slow])
@given(values.map(_pack))
def test_random_msgpack_values(frame: bytes | None) -> None:
    _only_documented_errors(frame, RINGS["b"])


@settings(max_examples=400, suppress_health_check=[HealthCheck.too_slow])
@given(envelopes)
def test_random_envelopes(frame: bytes | None) -> None:
    for ring in RINGS.values():
        _only_documented_errors(frame, ring)


@settings(max_examples=400, suppress_health_check=[HealthCheck.too_slow])
@given(st.data())
def test_mutated_genuine_frames(data: st.DataObject) -> None:
    frame = _mutations(data.draw(st.sampled_from(GENUINE)), data)
    for ring in RINGS.values():
        _only_documented_errors(frame, ring)


def test_the_attacks_of_issue_8_are_refused_quickly() -> None:
    """Mixed key types, a 1.4M-key map, deep nesting and a huge string: refused at the
    header in well under a second each (they cost seconds and crashed nodes before)."""
    mixed = msgpack.packb({"v": 2, "k": "share", "f": "x", "b": b"", "s": b"", "zz": 1, b"yy": 2}, use_bin_type=True)
    huge_map = msgpack.packb({"v": 2, "k": "share", "f": "x", "b": msgpack.packb({str(i): 0 for i in range(1_400_000)}),
                              "s": b""}, use_bin_type=True)  # fmt: skip
    deep = b"\x91" * 100_000 + b"\x00"
    long_id = msgpack.packb({"v": 2, "k": "share", "f": "a" * 5000, "b": b"", "s": b""}, use_bin_type=True)
    for frame in (mixed, huge_map, deep, long_id, b"\xdf\xff\xff\xff\xff"):
        t0 = time.perf_counter()
        try:
            env = codec.decode_envelope(frame)
            codec.decode_body(env.kind, env.body)
        except CodecError as exc:
            assert len(str(exc)) < 300, "error messages must not echo attacker-sized data"
        else:
            raise AssertionError("a hostile frame was accepted")
        assert time.perf_counter() - t0 < 1.0
