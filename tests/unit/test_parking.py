"""Parking of frames from senders whose key a node lacks (nodes/net/runtime.py), with no network.

A stand-in session records the certificate fetches the runtime starts; frames are handed to
:meth:`NodeRuntime.decode` as the loop would. What a real flood does to a real vehicle's memory
is tests/integration/test_parking.py.
"""

from __future__ import annotations

import logging
from pathlib import Path
from typing import Any

import pytest

from mpccsas import codec
from mpccsas.messages import Kind
from nodes.net import keys, runtime
from nodes.net.inbox import Item
from nodes.net.runtime import PARK_MAX_BYTES, NodeRuntime


class FakeSession:
    """Only what parking touches: ``get`` (a certificate fetch) is recorded, never answered."""

    def __init__(self) -> None:
        self.asked: list[str] = []

    def get(self, key: str, *_args: Any, **_kwargs: Any) -> None:
        self.asked.append(key)


@pytest.fixture
def rt(tmp_path: Path) -> NodeRuntime:
    path = keys.Provisioner(tmp_path / "keys").issue("car-1", "vehicle")
    return NodeRuntime(FakeSession(), "z", keys.load(path), logging.getLogger("test"), express=True)  # type: ignore[arg-type]


def frame(sender: str, size: int, tag: str = "share") -> Item:
    """An envelope from ``sender`` whose body is ``size`` bytes (it is never opened)."""
    return Item(tag, f"mpccsas/z/{tag}/car-1", codec.encode_envelope(Kind.SHARE, sender, b"\x00" * size, b""), 0.0)


def test_parked_bytes_stay_within_the_budget_and_the_excess_is_counted(rt: NodeRuntime) -> None:
    size = 80_000  # about a share's frame limit
    for i in range(200):
        for _ in range(runtime.PARK_PER_SENDER):
            assert rt.decode(frame(f"m{i:04d}", size)) is None
        assert rt.stats()["parked_bytes"] <= PARK_MAX_BYTES
    # A sender's frames go together: at most one sender's worth short of the budget.
    assert PARK_MAX_BYTES - runtime.PARK_PER_SENDER * (size + 200) < rt.stats()["parked_bytes"] <= PARK_MAX_BYTES
    # Every frame is parked or counted: the budget keeps the newest senders, the oldest went.
    parked = sum(len(items) for items in rt._parked.values())
    assert parked + rt.rejected["park_full"] == 200 * runtime.PARK_PER_SENDER
    assert "m0199" in rt._parked and "m0000" not in rt._parked


def test_a_frame_of_the_largest_kind_is_parked_alone(rt: NodeRuntime) -> None:
    assert rt.decode(frame("m1", 1000)) is None
    assert rt.decode(frame("m2", PARK_MAX_BYTES - 100, tag="seat")) is None  # a seat's limit is the codec's
    assert list(rt._parked) == ["m2"] and rt.rejected == {"park_full": 1}
    assert rt.decode(frame("m2", 1000)) is None  # nobody else left to evict: refused
    assert rt.stats()["parked"] == 1 and rt.rejected == {"park_full": 2}


def test_a_stranger_never_evicts_a_peer_an_announce_named(rt: NodeRuntime) -> None:
    rt.ensure_keys(["peer"], timeout=0.0)  # named by a verified announce: its frames are kept
    half = PARK_MAX_BYTES // 2
    assert rt.decode(frame("peer", half)) is None
    assert rt.decode(frame("peer", half - 1000)) is None
    assert rt.decode(frame("stranger", 10_000)) is None
    assert rt.rejected == {"park_full": 1} and list(rt._parked) == ["peer"]
    # Once the peer's frames are let go (released or dropped) the bytes are free again.
    rt._unpark("peer")
    assert rt.stats()["parked_bytes"] == 0


def test_frames_on_a_key_with_known_senders_are_not_parked_for_anyone_else(rt: NodeRuntime) -> None:
    rt.only_from("seat", lambda _key, sender: sender == "base")
    fake = rt.session  # type: ignore[attr-defined]
    assert rt.decode(frame("m1", 1000, tag="seat")) is None
    assert rt.rejected == {"unknown_sender": 1} and rt.stats()["parked"] == 0
    assert not any(k.endswith("/m1") for k in fake.asked)  # no certificate fetch for it either
    assert rt.decode(frame("base", 1000, tag="seat")) is None  # the base's seat waits for its key
    assert rt.stats()["parked"] == 1 and any(k.endswith("/base") for k in fake.asked)
