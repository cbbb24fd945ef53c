"""The node inbox: lane order, back-pressure instead of loss, bounds in items and bytes."""

from __future__ import annotations

import threading
import time

from nodes.net.inbox import Counters, Inbox, Item


def _item(tag: str = "share", size: int = 10) -> Item:
    return Item(tag, "k", b"x" * size, 0.0)


def test_lanes_are_served_ready_then_control_then_data() -> None:
    inbox = Inbox(Counters())
    inbox.put_data(_item("data"))
    inbox.put_control(_item("control"))
    inbox.release([_item("ready")])
    assert [inbox.get(0.0).tag for _ in range(3)] == ["ready", "control", "data"]  # type: ignore[union-attr]
    assert inbox.get(0.0) is None


def test_a_full_inbox_holds_the_producer_back_instead_of_dropping() -> None:
    counters = Counters()
    inbox = Inbox(counters, data_max=2, block_s=5.0)
    assert inbox.put_data(_item()) and inbox.put_data(_item())
    done = threading.Event()
    threading.Thread(target=lambda: (inbox.put_data(_item("late")), done.set()), daemon=True).start()
    assert not done.wait(0.2), "the third frame must wait for room"
    assert inbox.get(0.0) is not None
    assert done.wait(2.0)
    assert [inbox.get(0.0).tag for _ in range(2)] == ["share", "late"]  # type: ignore[union-attr]
    assert counters.snapshot() == {}


def test_a_stuck_loop_drops_and_counts_after_the_wait() -> None:
    counters = Counters()
    inbox = Inbox(counters, data_max=1, block_s=0.05)
    assert inbox.put_data(_item())
    t0 = time.monotonic()
    assert not inbox.put_data(_item())
    assert time.monotonic() - t0 >= 0.04
    assert counters.snapshot() == {"inbox_full": 1}


def test_bytes_are_bounded_but_one_frame_always_fits() -> None:
    counters = Counters()
    inbox = Inbox(counters, data_max_bytes=100, block_s=0.01)
    assert inbox.put_data(_item(size=1000))  # alone: fits
    assert not inbox.put_data(_item(size=10))  # over the byte bound behind it
    assert inbox.get(0.0) is not None
    assert inbox.put_data(_item(size=60)) and not inbox.put_data(_item(size=60))
