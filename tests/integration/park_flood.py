"""A hostile zenoh client that tries to make one vehicle park frames: ``python -m tests.integration.park_flood``.

    python -m tests.integration.park_flood --connect EP --zone Z --target ID --out FILE.json
        [--senders N] [--per-sender K] [--size BYTES] [--seat-senders N] [--seat-size BYTES]
        [--wildcards N] [--base-id base]

Every frame is a current-version envelope (``mpccsas.messages.PROTOCOL_VERSION``) within the
target key's frame limit (nodes/net/limits.py), so it gets past the size and version checks to
the point where the vehicle looks up its sender's key:

1. ``--senders`` fresh ids x ``--per-sender`` shares of ``--size`` bytes on ``share/<target>``
   (each a sender the vehicle has no key for: parked, and its certificate fetched);
2. ``--seat-senders`` fresh ids, one ``--seat-size`` seat each on ``seat/<target>`` (only the
   base station sends seats: refused, never parked, never fetched);
3. ``--wildcards`` seats claiming the base station on ``seat/*`` (a put every vehicle's seat
   subscriber receives; dropped, whoever it names);
4. one share from a marker id, last. The vehicle asks for the marker's certificate only once
   its loop has taken every frame before it off the inbox (one FIFO lane), so that query is the
   sign that the flood is through: ``EVENT {"event": "drained"}``.

A queryable on ``cert/*`` records which ids the vehicle asked for (it never replies). Every put
uses BLOCK, so the target, not the attacker's link, decides how fast frames go. At the end it
writes ``--out``: ``{"sent": {...}, "bytes": n, "asked": [ids], "share_senders": [...],
"seat_senders": [...]}`` and exits 0.
"""

from __future__ import annotations

import argparse
import os
import queue
import sys
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import msgpack
import zenoh

from mpccsas.messages import PROTOCOL_VERSION
from nodes.net import lifecycle, limits, topics, zconfig
from nodes.net.output import write_json

BLOCK = zenoh.CongestionControl.BLOCK
DRAIN_WAIT_S = 60.0
"""Longest wait for the vehicle to ask for the marker's certificate (it is rate-limited)."""
ENVELOPE_SLACK = 64
"""Bytes of an envelope around its body (version, kind, sender, signature)."""


def envelope(kind: str, sender: str, body: bytes) -> bytes:
    """A current-version envelope that decodes, from ``sender``, with ``body`` (never opened)."""
    frame = {"v": PROTOCOL_VERSION, "k": kind, "f": sender, "b": body, "s": b""}
    return bytes(msgpack.packb(frame, use_bin_type=True))


def fresh(prefix: str, i: int) -> str:
    return f"{prefix}{os.getpid():x}x{i:05d}"


def main(argv: Sequence[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m tests.integration.park_flood", description=__doc__.split("\n")[0])
    p.add_argument("--connect", action="append", required=True, metavar="EP")
    p.add_argument("--zone", default="zone-0")
    p.add_argument("--target", required=True)
    p.add_argument("--base-id", default="base")
    p.add_argument("--senders", type=int, default=400)
    p.add_argument("--per-sender", type=int, default=8)
    p.add_argument("--size", type=int, default=limits.FRAME_LIMITS["share"] - ENVELOPE_SLACK)
    p.add_argument("--seat-senders", type=int, default=16)
    p.add_argument("--seat-size", type=int, default=1 << 20)
    p.add_argument("--wildcards", type=int, default=16)
    p.add_argument("--out", type=Path, required=True)
    args = p.parse_args(argv)
    if args.size + ENVELOPE_SLACK > limits.FRAME_LIMITS["share"] or args.seat_size + ENVELOPE_SLACK > limits.limit(
        "seat"
    ):
        p.error("--size and --seat-size must keep frames within the nodes' limits (nodes/net/limits.py)")
    return lifecycle.run_node(lambda: _run(args), log=lifecycle.setup_logging("INFO", node="park-flood"))


def _run(args: argparse.Namespace) -> int:
    lifecycle.install_signal_handlers()
    z, target = args.zone, args.target
    asked: queue.SimpleQueue[str] = queue.SimpleQueue()
    report: dict[str, Any] = {"sent": {}, "bytes": 0}
    try:
        with lifecycle.open_session(zconfig.build_config(zconfig.client_options(args.connect))) as session:
            # Never answered: the vehicle's fetch ends with no certificate (the query is dropped).
            held = [session.declare_queryable(topics.cert(z), lambda q: asked.put(topics.last_chunk(str(q.key_expr))))]
            lifecycle.ready("park-flood", target=target)

            def put(kind: str, key: str, data: bytes) -> None:
                session.put(key, data, congestion_control=BLOCK)
                report["sent"][kind] = report["sent"].get(kind, 0) + 1
                report["bytes"] += len(data)

            shares = [fresh("s", i) for i in range(args.senders)]
            body = os.urandom(args.size)
            for sender in shares:
                for _ in range(args.per_sender):
                    put("share", topics.share(z, target), envelope("share", sender, body))
            seats = [fresh("t", i) for i in range(args.seat_senders)]
            seat_body = os.urandom(args.seat_size)
            for sender in seats:
                put("seat", topics.seat(z, target), envelope("seat", sender, seat_body))
            for _ in range(args.wildcards):
                put("wildcard", topics.seat(z, "*"), envelope("seat", args.base_id, seat_body))
            marker = fresh("marker", 0)
            put("marker", topics.share(z, target), envelope("share", marker, b"\x00" * 32))
            seen: list[str] = []
            deadline = time.monotonic() + DRAIN_WAIT_S
            while marker not in seen:
                try:
                    seen.append(asked.get(timeout=max(deadline - time.monotonic(), 0.01)))
                except queue.Empty:
                    break
            while not asked.empty():
                seen.append(asked.get_nowait())
            report |= {"drained": marker in seen, "asked": sorted(set(seen)), "share_senders": shares,
                       "seat_senders": seats}  # fmt: skip
            lifecycle.event("drained", ok=marker in seen)
            del held
    finally:
        write_json(args.out, report)
    return 0


if __name__ == "__main__":
    sys.exit(main())
