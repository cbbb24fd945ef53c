"""A hostile zenoh client that floods every key of a zone for the length of a fleet run.

    python -m tests.integration.flood --connect EP --zone Z --ids ID,ID,... --per-kind N \\
        --out FILE.json [--base-id base] [--driver launcher] [--duration S] [--wait-s S] [--seed S]
        [--families F,...]

One client session (``nodes.net.zconfig``; signals and the READY line from ``nodes.net.lifecycle``).
Before READY it subscribes to ``mpccsas/<zone>/**`` (remote origin only: not its own frames) and
from then on keeps genuine frames for mutation and replay, and **reflects** every genuine share
the moment it is captured: A -> B is re-wrapped as B -> A (``from``/``to`` swapped in the body,
``f`` in the envelope, ``sealed`` and any other key kept) and put on A's key at real-time
priority, racing B's genuine share to A. It waits (at most ``--wait-s``) until the fleet runs (a
genuine announce after a genuine advice: a round completed, so the members hold each other's
certificates), declares two queryables on ``mpccsas/<zone>/cert/*``, one holding every query open
without a reply (a certificate fetch waits for its whole timeout), one replying junk certificates,
and then for ``--duration`` seconds, evenly paced:

- puts ``--per-kind`` hostile frames on each key kind of :data:`KINDS` (share, seat and nack keys
  of the ``--ids`` and of fresh random ids, nack keys of the base station too: its members'
  notices; advice keys ``advice/<id>/<--driver>``), each of a family of :data:`FAMILIES`, among
  them a few scheduled huge and oversized ones per kind (:data:`SCHEDULED`);
- declares member liveliness tokens for :data:`TOKENS` fresh ids, each undeclared after
  :data:`TOKEN_HOLD_S`.

Frames are built as the nodes expect them, so that they get past the first checks to the ones
behind: protocol envelopes ``{"v", "k", "f", "b", "s"}`` of the current version
(:data:`mpccsas.messages.PROTOCOL_VERSION`, mpccsas/codec.py), signed reports ``{"f", "b", "s"}``
(graph, report, positions) and sealed advice ``{"f", "t", "b"}`` (nodes/net/reports.py), each
within its key kind's frame limit (nodes/net/limits.py ``FRAME_LIMITS``). Only the scheduled
``oversized`` frames are over it (the nodes count them ``oversize`` in the callback; a seat's limit
is zenoh's own, so an oversized seat is dropped by the link); ``huge`` ones reach it. The
well-formed frames (``bad_sig``, and ``huge`` ones with a random body) from fresh ids, never
certified, cost the receiver a park and a certificate fetch that fails (a vehicle refuses a seat
from anyone but the base at once), so they must end ``unknown_sender``: they are tallied by key
kind and the node they are for (``fresh``), for the test to hold the receivers' counters against.

Squatting only once the fleet runs is deliberate: from READY (``--squat-at-ready``), before the
members have each other's certificates, no round ever completes (zenoh's default reply
consolidation keeps one reply per key, and the junk certificate often beats the genuine one).

Every put uses congestion control DROP: on a congested link the attacker, not the victims, loses
frames. At the end (done, or SIGTERM) it writes ``--out``: ``{"sent": {kind: n}, "families":
{family: n}, "to": {kind: {receiver: n}}, "fresh": {kind: {receiver: n}}, "over_limit": n,
"reflections": n, "replays": n, "tokens": n, "squat_queries_seen": n, ...}``, exit 0: ``to`` tallies
every frame put (reflections too) by whom it is for (:meth:`Flood.receiver`), ``fresh`` those of
them that are well-formed and from a fresh id, ``over_limit`` those over their key's limit.
"""

from __future__ import annotations

import argparse
import queue
import random
import sys
import time
from collections import Counter, defaultdict, deque
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import msgpack
import zenoh

from mpccsas.certs import CERT_VERSION
from mpccsas.codec import MAX_STR
from mpccsas.messages import PROTOCOL_VERSION
from nodes.net import lifecycle, limits, topics, zconfig
from nodes.net.output import write_json

KINDS = ("announce", "seat", "result", "share", "nack", "aggregate", "graph", "report", "advice", "positions")
TARGETED = {"share": topics.share, "seat": topics.seat, "nack": topics.nack}
"""Kinds whose key names one node: each hostile frame goes to one of the fleet's ids (a nack to
the base station too: members' notices) or to a fresh id."""
REPORT_KINDS = frozenset({"graph", "report", "positions"})
"""Kinds framed as signed reports ``{"f", "b", "s"}`` (nodes/net/reports.py), not protocol envelopes."""
ADVICE = "advice"
"""Framed as sealed advice ``{"f", "t", "b"}`` (nodes/net/reports.py ``seal_advice``): from a vehicle,
to the driver its key names."""
FAMILIES = {"random": 3, "mixed_keys": 2, "deep": 1, "bad_id": 2, "bad_sig": 3, "bad_body": 2, "mutated": 2,
            "replay": 1}  # fmt: skip
"""Paced families and their weights."""
SCHEDULED = ("huge", "huge", "oversized")
"""Frames of these families per kind, spread over the run: a handful, not thousands."""
ALL_FAMILIES = (*FAMILIES, "huge", "oversized")
SLACK = 256
"""Bytes an envelope, a report or an advice frame adds around its body (a sender id of at most 64
characters, a 64-byte signature): a huge frame's body is its key's limit less this."""
OVER = 1024
"""Bytes an oversized frame is over its key's limit."""
DEPTH = 10_000
"""Deepest nesting of a ``deep`` frame (less where its key's limit is smaller)."""
REPLAY_AGE_S = 3.0
TOKENS = 300
TOKEN_HOLD_S = 2.0
BATCH = 8
"""Frames put between two looks at the inbox, so a captured share is reflected at once."""
BAD_IDS = ("a//b", "*", "$*", "**", "x" * 1024, "véhicule-1", "車両", "\U0001f697", "a b", "", "a?b", "a#b",
           "\x00", "-" * 65, "../base", "a/b")  # fmt: skip
DROP = zenoh.CongestionControl.DROP


def _pack(obj: Any) -> bytes:
    return bytes(msgpack.packb(obj, use_bin_type=True))


def _peek(data: bytes) -> tuple[dict[Any, Any], dict[Any, Any]] | None:
    """A captured frame's outer map and decoded body, or None (a sealed body, or not msgpack)."""
    try:
        outer = msgpack.unpackb(data, raw=False)
        if type(outer) is not dict or type(outer.get("b")) is not bytes:
            return None
        body = msgpack.unpackb(outer["b"], raw=False)
    except (ValueError, TypeError):  # msgpack's decode errors are ValueErrors
        return None
    return (outer, body) if type(body) is dict else None


def limit(kind: str) -> int:
    """The nodes' frame limit on ``kind``'s keys (nodes/net/limits.py)."""
    return limits.FRAME_LIMITS[kind]


def _bomb(size: int, *, array: bool) -> bytes:
    """A map of nil -> nil or an array of nils, of ``size`` bytes: every entry really there, so a
    decoder without container limits builds all of them (the nodes refuse them at the header)."""
    if array:
        return b"\xdd" + (size - 5).to_bytes(4, "big") + b"\xc0" * (size - 5)
    n = (size - 5) // 2
    return b"\xdf" + n.to_bytes(4, "big") + b"\xc0\xc0" * n


class Flood:
    """The attacker's state: captures, counters, held queries and tokens; one main loop drives it
    (zenoh callbacks only put on :attr:`inbox`)."""

    def __init__(self, session: zenoh.Session, args: argparse.Namespace) -> None:
        self.session, self.zone, self.base_id = session, str(args.zone), str(args.base_id)
        self.driver = str(args.driver)
        self.ids: list[str] = [i for i in args.ids.split(",") if i]
        self.rng = random.Random(args.seed)
        self.inbox: queue.SimpleQueue[tuple[str, Any]] = queue.SimpleQueue()
        self.captured: dict[str, deque[tuple[float, str, bytes]]] = {k: deque(maxlen=256) for k in KINDS}
        self.round_id, self.running = 0, False  # running: an announce after an advice
        self.sent, self.families, self.counts, self.seen = (
            Counter[str](),
            Counter[str](),
            Counter[str](),
            Counter[str](),
        )
        self.to: defaultdict[str, Counter[str]] = defaultdict(Counter)  # kind -> receiver -> frames put
        self.fresh: defaultdict[str, Counter[str]] = defaultdict(Counter)  # of them, well-formed from fresh ids
        self.held_queries: deque[zenoh.Query] = deque(maxlen=100_000)
        self.tokens: deque[tuple[float, zenoh.LivelinessToken]] = deque()
        self.publishers: dict[str, zenoh.Publisher] = {}
        z = self.zone
        self.keys = {"announce": topics.announce(z), "result": topics.result(z), "aggregate": topics.aggregate(z),
                     "graph": topics.graph(z), "report": topics.report(z),
                     "positions": topics.positions(z)}  # fmt: skip
        self._held: list[Any] = []  # subscriber and queryables: dropped ones are undeclared
        self.t_flood = (0.0, 0.0)  # wall-clock start and end of the flood proper

    def declare(self, *, squat: bool) -> None:
        """The capturing subscriber, or (``squat``) the two certificate queryables."""
        inbox, certs = self.inbox, topics.cert(self.zone)

        def on_sample(sample: zenoh.Sample) -> None:
            inbox.put(("frame", (str(sample.key_expr), sample.payload.to_bytes())))

        def on_squat(query: zenoh.Query) -> None:
            inbox.put(("squat", query))

        def on_junk(query: zenoh.Query) -> None:
            inbox.put(("junk", query))

        if squat:
            self._held += [
                self.session.declare_queryable(certs, on_squat),
                self.session.declare_queryable(certs, on_junk),
            ]
        else:
            every = f"{topics.zone_root(self.zone)}/**"
            self._held.append(self.session.declare_subscriber(every, on_sample, allowed_origin=zenoh.Locality.REMOTE))

    def release(self) -> None:
        """Let held queries and tokens go (undeclared) while the session is still open."""
        self.held_queries.clear()
        self.tokens.clear()

    # ------------------------------------------------------------ what comes in
    def drain(self, timeout: float) -> None:
        try:
            item = self.inbox.get(timeout=timeout) if timeout > 0 else self.inbox.get_nowait()
            for _ in range(4096):
                self.handle(*item)
                item = self.inbox.get_nowait()
        except queue.Empty:
            return

    def handle(self, tag: str, value: Any) -> None:
        if tag == "squat":
            self.counts["squat_queries_seen"] += 1
            self.held_queries.append(value)  # never answered: the querier waits for its timeout
        elif tag == "junk":
            for _ in range(self.rng.randint(1, 2)):
                try:
                    value.reply(value.key_expr, self.junk_cert(str(value.key_expr).rsplit("/", 1)[-1]))
                    self.counts["junk_cert_replies"] += 1
                except zenoh.ZError:
                    self.counts["reply_errors"] += 1
        else:
            key, data = value
            parts = key.split("/")[2:]
            kind = parts[1] if parts[:1] == ["base"] and len(parts) > 1 else (parts[0] if parts else "")
            if kind in KINDS:
                self.capture(kind, key, data)

    def capture(self, kind: str, key: str, data: bytes) -> None:
        self.seen[kind] += 1
        self.captured[kind].append((time.monotonic(), key, data))
        peeked = _peek(data)
        if kind == "announce" and peeked is not None and type(peeked[1].get("r")) is int:
            self.round_id = max(self.round_id, peeked[1]["r"])
            self.running = self.running or self.seen["advice"] > 0
        elif kind == "share" and peeked is not None:
            env, body = peeked
            a, b = body.get("from"), body.get("to")
            if type(a) is str and type(b) is str:  # A -> B goes back to A as B -> A, as fast as we can
                frame = _pack({**env, "f": b, "b": _pack({**body, "from": b, "to": a})})
                if self.put("share", topics.share(self.zone, a), frame, "reflection", urgent=True):
                    self.counts["reflections"] += 1

    # ------------------------------------------------------------ what goes out
    def put(self, kind: str, key: str, data: bytes, family: str, *, urgent: bool = False) -> bool:
        try:
            if urgent:
                self.session.put(key, data, congestion_control=DROP, priority=zenoh.Priority.REAL_TIME, express=True)
            elif key in self.publishers or len(self.publishers) < 64:
                if key not in self.publishers:
                    self.publishers[key] = self.session.declare_publisher(key, congestion_control=DROP)
                self.publishers[key].put(data)
            else:
                self.session.put(key, data, congestion_control=DROP)
        except zenoh.ZError:  # e.g. a key made of an id that is no key expression
            self.counts["put_errors"] += 1
            return False
        self.sent[kind] += 1
        self.to[kind][self.receiver(kind, key)] += 1
        self.families[family] += 1
        self.counts["bytes"] += len(data)
        return True

    def receiver(self, kind: str, key: str) -> str:
        """Whom a frame of ``kind`` on ``key`` is for, as ``to`` and ``fresh`` tally it: the fleet id
        a targeted key names, the driver an advice key names, ``*`` for the zone-wide key of its
        kind; ``other`` for any other key (a fresh id's, a wildcard, a bad id's)."""
        last = topics.last_chunk(key)
        if kind in TARGETED:
            return last if key == self.key(kind, last) and (last in self.ids or last == self.base_id) else "other"
        if kind == ADVICE:
            return last if last == self.driver and "*" not in key else "other"
        return "*" if key == self.keys[kind] else "other"

    def fresh_id(self) -> str:
        return f"m{self.rng.getrandbits(48):012x}"

    def genuine_id(self) -> str:
        return self.rng.choice([*self.ids, self.base_id])

    def key(self, kind: str, target: str) -> str:
        if kind in TARGETED:
            return TARGETED[kind](self.zone, target)
        if kind == ADVICE:
            return topics.advice(self.zone, target, self.driver)
        return self.keys[kind]

    def body(self, kind: str, sender: str, target: str) -> dict[str, Any]:
        """A plausible body of ``kind``, so decoders get past their first checks."""
        r, ids, now = max(self.round_id + self.rng.randrange(-2, 4), 0), sorted(self.ids), time.time()
        if kind == "announce":
            return {"r": r, "z": self.zone, "base": self.base_id, "n": len(ids), "lead": ids[0],
                    "md": self.rng.randbytes(32), "ro": self.rng.randbytes(32), "nc": len(ids), "dummy": None,
                    "lo": 5.0, "hi": 140.0, "m": 100, "ar": "ring", "fb": 16, "mask": "affine", "a": 1.0,
                    "b": 0.0, "to": 2.0, "ep": 0, "cb": 1e9}  # fmt: skip
        if kind == "seat":
            others = [u for u in ids if u != target]
            return {"r": r, "node": target, "i": 0, "out": others[:1], "in": others[-1:],
                    "path": [self.rng.randbytes(32)], "pl": [[1, others[0], self.rng.randbytes(32), []]] if others
                    else [], "mem": []}  # fmt: skip
        if kind == "nack":
            return {"r": r, "from": sender, "to": target, "sealed": self.rng.randbytes(120)}
        if kind == "result":
            return {"r": r, "why": "flood"} if self.rng.random() < 0.25 else {"r": r, "idx": [0], "ad": bytes(32)}
        if kind == "share":
            return {"r": r, "from": sender, "to": target, "sealed": self.rng.randbytes(840)}
        if kind == "aggregate":
            return {"r": r, "from": sender, "to": self.base_id, "vec": {"dt": "<u8", "n": 100, "d": bytes(800)}}
        if kind == "report":
            return {"r": r, "status": "ok", "members": ids, "reason": "", "idx": 0, "t_announce": now, "t_end": now,
                    "M": 100, "dummy": None, "min_coalition": 1, "exposed_to_base": []}  # fmt: skip
        if kind == "advice":
            return {"r": r, "speed": 5.0, "idx": 0, "t": now, "share_count": 0, "share_bytes": 0}
        if kind == "graph":
            return {"epoch": 2**62, "t": 0.0, "members": ids, "out": {v: ids for v in ids}}
        return {"epoch": 2**62, "t": 0.0, "participants": {v: "car" for v in ids}, "x": {v: 0.0 for v in ids}}

    def wrap(self, kind: str, sender: Any, body: Any) -> bytes:
        """A frame of ``kind`` from ``sender`` in the layout the nodes decode: body bytes (or an
        object, packed) in a current-version envelope with a random signature (none for shares,
        aggregates and nacks, which are sealed, not signed; a seat's is a MAC, here missing), in a
        signed report, or as advice sealed (not really) to the driver."""
        raw = body if isinstance(body, bytes) else _pack(body)
        if kind == ADVICE:
            return _pack({"f": sender, "t": self.driver, "b": raw})
        sig = b"" if kind in ("share", "aggregate", "seat", "nack") else self.rng.randbytes(64)
        if kind in REPORT_KINDS:
            return _pack({"f": sender, "b": raw, "s": sig})
        wire = "abort" if isinstance(body, dict) and "why" in body else kind
        return _pack({"v": PROTOCOL_VERSION, "k": wire, "f": sender, "b": raw, "s": sig})

    def old_frame(self, kind: str, min_age: float) -> tuple[str, str, bytes] | None:
        """(kind, key, bytes) of a genuine frame captured ``min_age`` s ago or more, of ``kind`` if
        any, else of another kind within ``kind``'s limit."""
        now, cap = time.monotonic(), limit(kind)
        for k in (kind, *self.rng.sample(KINDS, len(KINDS))):
            aged = [(key, data) for t, key, data in self.captured[k] if now - t >= min_age and len(data) <= cap]
            if aged:
                return (k, *self.rng.choice(aged))
        return None

    def build(self, kind: str, family: str, key: str, target: str) -> tuple[str, bytes, str, bool]:
        """One paced frame: (key, payload, family actually used, from a fresh id and well-formed)."""
        rng, cap = self.rng, limit(kind)
        if family in ("mutated", "replay"):
            found = self.old_frame(kind, REPLAY_AGE_S if family == "replay" else 0.0)
            if found is None:
                family = "random"  # nothing captured yet
            else:
                own, data = (found[1] if found[0] == kind else key), found[2]
                if family == "replay":
                    self.counts["replays"] += 1
                    return own, data, family, False
                if rng.random() < 0.5 and len(data) > 1:
                    return own, data[: rng.randrange(1, len(data))], family, False
                bit = rng.randrange(8 * len(data))
                flipped = data[: bit // 8] + bytes([data[bit // 8] ^ (1 << bit % 8)]) + data[bit // 8 + 1 :]
                return own, flipped, family, False
        if family == "random":
            return key, rng.randbytes(rng.randrange(0, min(4096, cap))), family, False
        if family == "mixed_keys":
            sender = self.genuine_id()
            if rng.random() < 0.5:
                mixed = {**self.body(kind, sender, target), "zz": 1, b"yy": 2}
                return key, self.wrap(kind, sender, mixed), family, False
            outer: dict[Any, Any] = {"f": sender, "b": b"", "zz": 1, b"yy": 2}
            if kind == ADVICE:
                outer["t"] = self.driver
            else:
                outer["s"] = b""
            bare = kind in REPORT_KINDS or kind == ADVICE  # no protocol envelope around it
            return key, _pack(outer if bare else {"v": PROTOCOL_VERSION, "k": kind, **outer}), family, False
        if family == "deep":
            unit, open_ = rng.choice([(1, b"\x91"), (3, b"\x81\xa1a"), (5, b"\xdd\x00\x00\x00\x01")])
            nest = open_ * min(DEPTH, (cap - SLACK) // unit) + b"\xc0"
            return key, nest if rng.random() < 0.5 else self.wrap(kind, self.genuine_id(), nest), family, False
        if family == "bad_id":
            bad = rng.choice(BAD_IDS)
            frame = self.wrap(kind, bad, self.body(kind, bad, bad if rng.random() < 0.5 else target))
            return (self.key(kind, bad) if rng.random() < 0.3 else key), frame, family, False
        if family == "bad_sig":  # mostly fresh ids (a certificate fetch each), some impersonations
            fresh = rng.random() < 0.7
            sender = self.fresh_id() if fresh else self.impersonated(kind, target)
            if kind == ADVICE:  # sealed bytes that do not open
                body: Any = rng.randbytes(rng.randrange(100, 400))
            else:
                body = rng.randbytes(900) if kind == "aggregate" else self.body(kind, sender, target)
            return key, self.wrap(kind, sender, body), family, fresh
        if family == "bad_body":
            sender = self.genuine_id()
            broken = self.body(kind, sender, target)
            broken[rng.choice(sorted(broken))] = rng.choice(
                [True, None, -1, 2**64 - 1, 1.5, "x", b"x", [], {}, "x" * (4 * MAX_STR)]
            )
            if rng.random() < 0.3:
                broken.pop(rng.choice(sorted(broken)))
            return key, self.wrap(kind, sender, rng.choice([broken, [broken], 7, "body"])), family, False
        if family == "oversized":
            junk = rng.randbytes(cap + OVER)
            return key, junk if rng.random() < 0.5 else self.wrap(kind, self.genuine_id(), junk), family, False
        # huge: a map or array bomb of the key's limit, or a body just under it from a fresh or a
        # genuine id (parked within the byte budget, or a signature or seal over all of it)
        which = rng.randrange(3)
        if which < 2:
            return key, _bomb(cap, array=which == 1), family, False
        fresh = rng.random() < 0.5
        sender = self.fresh_id() if fresh else self.impersonated(kind, target)
        return key, self.wrap(kind, sender, rng.randbytes(cap - SLACK)), family, fresh

    def impersonated(self, kind: str, target: str) -> str:
        """A genuine id to forge a frame of ``kind`` as: advice as the vehicle its key names."""
        return target if kind == ADVICE and target in self.ids else self.genuine_id()

    def junk_cert(self, asked: str) -> bytes:
        rng = self.rng
        pk, sig = rng.randbytes(32), rng.randbytes(64)
        return rng.choice([
            rng.randbytes(200),
            _pack({"v": CERT_VERSION, "id": asked, "role": "vehicle", "pk": pk, "sig": sig}),  # not the CA's
            _pack({"v": CERT_VERSION, "id": "mallory", "role": "vehicle", "pk": pk, "sig": sig}),  # another id
            _pack({"v": CERT_VERSION, "id": asked, b"role": "vehicle", "pk": pk, "sig": sig, "zz": 1}),  # mixed
            _pack({"v": True, "id": asked, "role": "base", "pk": 1, "sig": None}),
            b"\x91" * DEPTH + b"\xc0",
        ])  # fmt: skip

    def send(self, kind: str, family: str) -> None:
        fleet = [*self.ids, self.base_id] if kind == "nack" else self.ids  # the base takes notices
        target = self.rng.choice(fleet) if self.rng.random() < 0.7 else self.fresh_id()
        key = self.key(kind, target)
        own, data, used, fresh = self.build(kind, family, key, target)
        if len(data) > limit(kind):
            self.counts["over_limit"] += 1
        if self.put(kind, own, data, used):
            if fresh:
                self.fresh[kind][self.receiver(kind, own)] += 1
        elif own != key:
            self.put(kind, key, data, used)

    # ------------------------------------------------------------ the run
    def wait_for_rounds(self, wait_s: float) -> None:
        deadline = time.monotonic() + wait_s
        while not self.running and time.monotonic() < deadline:
            self.drain(0.1)

    def plan(self, per_kind: int, allowed: set[str]) -> list[tuple[str, str]]:
        names = [f for f in FAMILIES if f in allowed]
        families = self.rng.choices(names, [FAMILIES[f] for f in names], k=per_kind * len(KINDS))
        plan = [(kind, families[j * len(KINDS) + k]) for j in range(per_kind) for k, kind in enumerate(KINDS)]
        for k, kind in enumerate(KINDS):  # the scheduled frames, spread over the run, kinds staggered
            for s, family in enumerate(SCHEDULED):
                if family in allowed:
                    plan[(per_kind * (s + 1) // (len(SCHEDULED) + 1) + 37 * k) % per_kind * len(KINDS) + k] = (
                        kind,
                        family,
                    )
        return plan

    def tokens_tick(self, elapsed: float, duration: float, declared: int) -> int:
        now = time.monotonic()
        while self.tokens and now - self.tokens[0][0] > TOKEN_HOLD_S:
            self.tokens.popleft()  # dropped: undeclared
        while declared < TOKENS and declared <= TOKENS * elapsed / duration:
            declared += 1
            odd = ["*", "**", f"véhicule-{declared}", "x" * 300, self.base_id, *self.ids]
            node_id = self.rng.choice(odd) if declared % 25 == 0 else self.fresh_id()
            try:
                self.tokens.append((now, self.session.liveliness().declare_token(topics.member(self.zone, node_id))))
                self.counts["tokens"] += 1
            except zenoh.ZError:
                self.counts["token_errors"] += 1
        return declared

    def run(self, per_kind: int, duration: float, allowed: set[str]) -> None:
        plan = self.plan(per_kind, allowed)
        start, t0, i, declared = time.time(), time.monotonic(), 0, 0
        while i < len(plan):
            self.drain(min(max(t0 + duration * i / len(plan) - time.monotonic(), 0.0), 0.02))
            declared = self.tokens_tick(time.monotonic() - t0, duration, declared)
            for _ in range(BATCH):
                if i >= len(plan) or t0 + duration * i / len(plan) > time.monotonic():
                    break
                self.send(*plan[i])
                i += 1
        self.t_flood = (start, time.time())

    def report(self, per_kind: int) -> dict[str, Any]:
        counts = ("reflections", "replays", "tokens", "squat_queries_seen", "junk_cert_replies", "reply_errors",
                  "put_errors", "token_errors", "bytes", "over_limit")  # fmt: skip
        return {"sent": {k: self.sent[k] for k in KINDS}, "families": dict(sorted(self.families.items())),
                "to": {k: dict(sorted(n.items())) for k, n in sorted(self.to.items())},
                "fresh": {k: dict(sorted(n.items())) for k, n in sorted(self.fresh.items())},
                **{c: self.counts[c] for c in counts}, "captured": {k: self.seen[k] for k in KINDS},
                "saw_rounds": self.running, "per_kind": per_kind, "t_flood_start": self.t_flood[0],
                "t_flood_end": self.t_flood[1]}  # fmt: skip


def _run(args: argparse.Namespace) -> int:
    lifecycle.install_signal_handlers()
    config = zconfig.build_config(zconfig.client_options(args.connect))
    flood: Flood | None = None
    try:
        with lifecycle.open_session(config) as session:
            flood = Flood(session, args)
            try:
                flood.declare(squat=False)
                if args.squat_at_ready:
                    flood.declare(squat=True)
                lifecycle.ready("flood", zone=args.zone, ids=flood.ids, per_kind=args.per_kind)
                flood.wait_for_rounds(args.wait_s)
                if not args.squat_at_ready:
                    flood.declare(squat=True)
                flood.run(args.per_kind, args.duration, args.families)
            finally:
                flood.release()
    finally:
        if flood is not None:
            write_json(args.out, flood.report(args.per_kind))
    return 0


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m tests.integration.flood", description=__doc__.split("\n")[0])
    p.add_argument("--connect", action="append", required=True, metavar="EP")
    p.add_argument("--zone", default="zone-0")
    p.add_argument("--ids", required=True, help="comma-separated ids of the nodes' share and advice keys")
    p.add_argument("--base-id", default="base")
    p.add_argument("--driver", default="launcher", help="whom the advice keys name as recipient (default launcher)")
    p.add_argument("--per-kind", type=int, default=10_000, help="hostile frames per key kind (default 10000)")
    p.add_argument("--duration", type=float, default=30.0, help="seconds to spread the flood over (default 30)")
    p.add_argument("--wait-s", type=float, default=120.0, help="longest wait for running rounds (default 120)")
    p.add_argument("--families", type=_families, default=set(ALL_FAMILIES),
                   help="families to use (default: all; shares are reflected regardless)")  # fmt: skip
    p.add_argument("--seed", type=int, default=None, help="seed of the attacker's choices (default: random)")
    p.add_argument("--squat-at-ready", action="store_true", help="squat on cert/* from READY (see the docstring)")
    p.add_argument("--out", type=Path, required=True, help="where to write what was sent (JSON)")
    return p


def _families(text: str) -> set[str]:
    chosen = set(text.split(","))
    if chosen - {*ALL_FAMILIES} or not chosen & {*FAMILIES}:
        raise argparse.ArgumentTypeError(f"a comma-separated list of {ALL_FAMILIES}, at least one paced")
    return chosen


def main(argv: Sequence[str] | None = None) -> int:
    parser = _parser()
    args = parser.parse_args(argv)
    if args.per_kind < len(SCHEDULED) or not args.duration > 0:
        parser.error(f"--per-kind must be at least {len(SCHEDULED)} and --duration positive")
    return lifecycle.run_node(lambda: _run(args), log=lifecycle.setup_logging("INFO", node="flood"))


if __name__ == "__main__":
    sys.exit(main())
