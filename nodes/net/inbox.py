"""A node's inbox: what zenoh's callback threads hand to the node's one loop, bounded.

Three lanes, served in this order: ``ready`` (frames the loop parked earlier and now releases:
their sender's key arrived), ``control`` (liveliness changes and certificate replies: small,
never held up behind bulk traffic) and ``data`` (every subscribed frame). The data lane is
bounded with back-pressure: when it is full a callback waits up to ``block_s`` for room (zenoh's
receive thread then slows the link, and a router drops what a DROP publisher, such as a
flooder, sends) before it drops the frame and counts it. Nothing is dropped in favour of junk
that is already queued: frames are served in arrival order, and a frame that is rejected costs
the loop microseconds.

:class:`Counters` is the thread-safe tally of rejections by reason that every node reports.
"""

from __future__ import annotations

import threading
import time
from collections import Counter, deque
from dataclasses import dataclass

DATA_MAX = 4096
CONTROL_MAX = 8192
BLOCK_S = 0.05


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

    def total(self) -> int:
        with self._lock:
            return sum(self._counts.values())


class Inbox:
    def __init__(self, counters: Counters, *, data_max: int = DATA_MAX, control_max: int = CONTROL_MAX,
                 block_s: float = BLOCK_S) -> None:  # fmt: skip
        self._counters = counters
        self._cond = threading.Condition()
        self._ready: deque[Item] = deque()
        self._control: deque[Item] = deque()
        self._data: deque[Item] = deque()
        self._data_max, self._control_max, self._block_s = data_max, control_max, block_s

    def put_data(self, item: Item) -> bool:
        """From a callback thread: queue a frame, waiting briefly for room. False if dropped."""
        with self._cond:
            if len(self._data) >= self._data_max:
                self._cond.wait_for(lambda: len(self._data) < self._data_max, timeout=self._block_s)
                if len(self._data) >= self._data_max:
                    self._counters.add("inbox_full")
                    return False
            self._data.append(item)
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

    def __len__(self) -> int:
        with self._cond:
            return len(self._ready) + len(self._control) + len(self._data)
