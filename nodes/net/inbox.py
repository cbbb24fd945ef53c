"""A node's inbox: what zenoh's callback threads hand to the node's one loop, bounded.

Three lanes, served in this order: ``ready`` (frames the loop parked earlier and now releases:
their sender's key arrived), ``control`` (liveliness changes and certificate replies: small,
never held up behind bulk traffic) and ``data`` (every subscribed frame). The data lane is
bounded in items and bytes, with back-pressure: when it is full the callback waits for room, so
zenoh's receive thread stops reading the link and the router holds what is sent to this node
(our publishers use BLOCK, so the router waits for room rather than dropping a genuine frame; a
flooder that publishes with DROP loses its own frames). Only after ``block_s`` without room is a
frame dropped and counted (``inbox_full``): a loop that is stuck, not one that is busy. Nothing
already queued is dropped in favour of junk: frames are served in arrival order, and a frame
that is rejected costs the loop microseconds.

:class:`Counters` is the thread-safe tally of rejections by reason that every node reports.
"""

from __future__ import annotations

import threading
import time
from collections import Counter, deque
from dataclasses import dataclass

DATA_MAX = 4096
DATA_MAX_BYTES = 16 * 1024 * 1024
"""Bytes the data lane holds (four of the largest frames; one frame always fits). Back-pressure
keeps the rest in the router, not in this process: at 64 MiB a flood of share-sized frames from
fresh ids grew a vehicle by ~130 MiB with parking already within its budget, at 16 MiB by ~85."""
CONTROL_MAX = 8192
BLOCK_S = 5.0


@dataclass(frozen=True, slots=True)
class Item:
    tag: str
    key: str
    payload: bytes
    t_wall: float
    kind: str = "put"  # "put" or "delete" (liveliness tokens going away)


class Counters:
    """Rejections (and other events) by reason; callbacks and the loop both count."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._counts: Counter[str] = Counter()

    def add(self, reason: str, n: int = 1) -> int:
        """Count ``reason`` and return its new total."""
        with self._lock:
            self._counts[reason] += n
            return self._counts[reason]

    def snapshot(self) -> dict[str, int]:
        with self._lock:
            return dict(self._counts)


class Inbox:
    def __init__(self, counters: Counters, *, data_max: int = DATA_MAX, data_max_bytes: int = DATA_MAX_BYTES,
                 control_max: int = CONTROL_MAX, block_s: float = BLOCK_S) -> None:  # fmt: skip
        self._counters = counters
        self._cond = threading.Condition()
        self._ready: deque[Item] = deque()
        self._control: deque[Item] = deque()
        self._data: deque[Item] = deque()
        self._data_bytes = 0
        self._data_max, self._data_max_bytes = data_max, data_max_bytes
        self._control_max, self._block_s = control_max, block_s

    def _room(self, size: int) -> bool:
        if not self._data:
            return True  # one frame always fits (each is within its kind's limit)
        return len(self._data) < self._data_max and self._data_bytes + size <= self._data_max_bytes

    def put_data(self, item: Item) -> bool:
        """From a callback thread: queue a frame, waiting for room (back-pressure). False if
        there was none for ``block_s`` and the frame was dropped."""
        size = len(item.payload)
        with self._cond:
            if not self._room(size) and not self._cond.wait_for(lambda: self._room(size), timeout=self._block_s):
                self._counters.add("inbox_full")
                return False
            self._data.append(item)
            self._data_bytes += size
            self._cond.notify_all()
        return True

    def put_control(self, item: Item) -> bool:
        """From a callback thread: queue a control item without waiting. False if dropped."""
        with self._cond:
            if len(self._control) >= self._control_max:
                self._counters.add("control_full")
                return False
            self._control.append(item)
            self._cond.notify_all()
        return True

    def release(self, items: list[Item]) -> None:
        """From the loop: serve ``items`` (parked frames) before anything else."""
        with self._cond:
            self._ready.extend(items)
            self._cond.notify_all()

    def get(self, timeout: float | None, *, lanes: tuple[str, ...] = ("ready", "control", "data")) -> Item | None:
        """The next item from the first non-empty lane of ``lanes``, waiting up to ``timeout``
        seconds (None: forever); None if nothing came."""
        deadline = None if timeout is None else time.monotonic() + max(timeout, 0.0)
        queues = [getattr(self, f"_{lane}") for lane in lanes]
        with self._cond:
            while True:
                for q in queues:
                    if q:
                        item: Item = q.popleft()
                        if q is self._data:
                            self._data_bytes -= len(item.payload)
                            self._cond.notify_all()  # room for a waiting callback
                        return item
                remaining = None if deadline is None else deadline - time.monotonic()
                if remaining is not None and remaining <= 0:
                    return None
                self._cond.wait(remaining)

    def get_control(self, timeout: float, accept: str) -> Item | None:
        """The next control item tagged ``accept`` (others stay queued, in order)."""
        deadline = time.monotonic() + max(timeout, 0.0)
        with self._cond:
            while True:
                for i, item in enumerate(self._control):
                    if item.tag == accept:
                        del self._control[i]
                        return item
                remaining = deadline - time.monotonic()
                if remaining <= 0:
                    return None
                self._cond.wait(remaining)
