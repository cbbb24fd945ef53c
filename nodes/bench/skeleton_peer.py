"""One participant of the protocol-skeleton floor (:mod:`nodes.bench.skeleton`): a vehicle's or
the dummy's part of a round's message pattern, with no cryptography and no validation.

``python -m nodes.bench.skeleton_peer --connect EP --zone Z --id ID --plan FILE --to COORD``

It reads its script from the plan file (``peers[ID]``: the frame sizes it sends and to whom),
subscribes to the keys the real participant subscribes to (``base/*``, ``seat/<id>``,
``share/<id>``, ``gkey/<id>``), declares ``member/<id>`` and prints ``READY``. Then, per round:
once it holds the round's announce and its seat (and, in a group-masked round, the leader's group
key, unless it is the leader), it puts its group keys and its shares; once it also holds its
in-neighbours' shares it puts its aggregate; on the result it puts its advice ack, which carries
the wall time (``time.time()`` in zenoh's callback, as the real runtime stamps a frame) at which
the result reached it.

A frame is the round's sequence number (8 bytes, little endian) padded with zeros to the size of
the real frame; an advice ack also carries the result's arrival time (8-byte double) after it.
Publishers are declared as the real runtime declares them (msgpack encoding, BLOCK congestion
control, the express flag from :data:`nodes.net.runtime.EXPRESS_ENV`); frames reach the loop
through a callback that only enqueues, like the real inbox.
"""

from __future__ import annotations

import argparse
import json
import queue
import struct
import sys
import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import zenoh

from nodes.net import lifecycle, topics, zconfig
from nodes.net.runtime import MSGPACK, express_from_env

SEQ = struct.Struct("<Q")
ACK = struct.Struct("<Qd")
SEAT_MARK, RESULT_MARK = b"S", b"R"
"""After the sequence number on a seat key: a member tells its seat from its copy of the result
by the frame's kind, as a real member does from the envelope."""
MAX_WAIT_S = 1.0
"""Longest the loop blocks: a stop signal taken by one of zenoh's threads is acted on when the
main thread wakes (as in the real nodes' loop)."""
KEEP_ROUNDS = 4
"""Round states kept (a straggler of an earlier round must not be counted in the current one)."""


def frame(seq: int, size: int, tail: bytes = b"") -> bytes:
    """``seq`` and ``tail`` padded with zeros to ``size`` bytes (ValueError if they do not fit)."""
    head = SEQ.pack(seq) + tail
    if size < len(head):
        raise ValueError(f"a {size}-byte frame cannot hold {len(head)} bytes of header")
    return head + bytes(size - len(head))


def seq_of(payload: bytes) -> int:
    """The round sequence number a skeleton frame starts with (-1 if it is too short)."""
    return SEQ.unpack_from(payload)[0] if len(payload) >= SEQ.size else -1


@dataclass(slots=True)
class _Round:
    announced: bool = False
    seated: bool = False
    keyed: bool = False
    shares: int = 0
    shared: bool = False
    aggregated: bool = False
    acked: bool = False


class Peer:
    """One participant's script over an open session."""

    def __init__(self, session: zenoh.Session, zone: str, me: str, plan: dict[str, Any], to: str) -> None:
        self.zone, self.me, self.plan = zone, me, plan
        self.inbox: queue.SimpleQueue[tuple[str, bytes, float]] = queue.SimpleQueue()
        self.rounds: dict[int, _Round] = {}
        express = express_from_env()

        def publisher(key: str) -> zenoh.Publisher:
            return session.declare_publisher(
                key, encoding=MSGPACK, congestion_control=zenoh.CongestionControl.BLOCK, express=express
            )

        self.shares = [(publisher(topics.share(zone, r)), int(size)) for r, size in plan["shares"]]
        self.gkeys = [(publisher(topics.groupkey(zone, r)), int(size)) for r, size in plan["gkeys"]]
        self.aggregate = publisher(topics.aggregate(zone))
        self.advice = publisher(topics.advice(zone, me, to)) if plan["advice_bytes"] else None
        self._held: list[Any] = [
            # as a real member: the base's frames for it (seat, then its copy of the result)
            self._subscribe(session, topics.seat(zone, me), "seat"),
            self._subscribe(session, topics.share(zone, me), "share"),
            self._subscribe(session, topics.groupkey(zone, me), "gkey"),
        ]

    def _subscribe(self, session: zenoh.Session, key: str, tag: str) -> zenoh.Subscriber[None]:
        put = self.inbox.put

        def on_sample(sample: zenoh.Sample) -> None:
            # Only enqueue (no zenoh call in a callback); stamped here, as the real runtime does.
            t_wall = time.time()
            payload = sample.payload.to_bytes()
            kind = tag
            if tag == "seat" and payload[SEQ.size : SEQ.size + 1] == RESULT_MARK:
                kind = "result"
            put((kind, payload, t_wall))

        return session.declare_subscriber(key, on_sample)

    def handle(self, kind: str, payload: bytes, t_wall: float) -> None:
        seq = seq_of(payload)
        if seq < 0:
            return
        r = self.rounds.get(seq)
        if r is None:
            if self.rounds and seq < min(self.rounds):
                return  # a straggler of a round already forgotten
            r = self.rounds[seq] = _Round()
            for old in sorted(self.rounds)[:-KEEP_ROUNDS]:
                del self.rounds[old]
        if kind == "seat":
            r.announced = r.seated = True  # the seat carries the announce
        elif kind == "gkey":
            r.keyed = True
        elif kind == "share":
            r.shares += 1
        elif kind == "result" and not r.acked and self.advice is not None:
            r.acked = True
            self.advice.put(frame(seq, int(self.plan["advice_bytes"]), ACK.pack(seq, t_wall)[SEQ.size :]))
            return
        self._progress(seq, r)

    def _progress(self, seq: int, r: _Round) -> None:
        plan = self.plan
        if not r.shared and r.announced and r.seated and (r.keyed or not plan["wait_gkey"]):
            r.shared = True
            for pub, size in (*self.gkeys, *self.shares):
                pub.put(frame(seq, size))
        if r.shared and not r.aggregated and r.shares >= int(plan["ins"]):
            r.aggregated = True
            self.aggregate.put(frame(seq, int(plan["aggregate_bytes"])))

    def undeclare(self) -> None:
        for entity in self._held:
            entity.undeclare()


def _serve(args: argparse.Namespace) -> int:
    plan = json.loads(Path(args.plan).read_text())["peers"][args.id]
    config = zconfig.build_config(zconfig.client_options(args.connect))
    with lifecycle.open_session(config) as session:
        peer = Peer(session, args.zone, args.id, plan, args.to)
        # Last, so that the token seen by the coordinator means our subscriptions are routed; held
        # in a local because a dropped token is undeclared at once.
        _token = session.liveliness().declare_token(topics.member(args.zone, args.id))
        lifecycle.ready("skeleton-peer", id=args.id, zone=args.zone)
        try:
            while True:
                try:
                    item = peer.inbox.get(timeout=MAX_WAIT_S)
                except queue.Empty:
                    continue
                peer.handle(*item)
        finally:
            # Python-callback subscribers must be undeclared, or the session cannot close.
            peer.undeclare()


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m nodes.bench.skeleton_peer", description=__doc__.split("\n")[0])
    parser.add_argument("--connect", action="append", required=True, metavar="ENDPOINT")
    parser.add_argument("--zone", required=True)
    parser.add_argument("--id", required=True)
    parser.add_argument("--plan", type=Path, required=True)
    parser.add_argument("--to", required=True, help="the coordinator's id (advice acks go to advice/<id>/<to>)")
    parser.add_argument("--log-level", default="WARNING")
    args = parser.parse_args(argv)
    log = lifecycle.setup_logging(args.log_level, node=f"skeleton-{args.id}")
    lifecycle.install_signal_handlers()
    return lifecycle.run_node(lambda: _serve(args), log=log)


if __name__ == "__main__":
    sys.exit(main())
