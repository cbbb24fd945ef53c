"""What every protocol node shares: a session, one inbox, publishing, certificates, rejections.

Zenoh callbacks run on zenoh's threads and must not call zenoh, so every callback only checks a
frame's size against its key kind's limit (nodes/net/limits.py) and puts ``(tag, key, payload,
t_wall)`` in the bounded inbox (nodes/net/inbox.py); the node's main loop takes items off it,
feeds the core's state machine and publishes what comes back. One loop per process.

Any bytes on any key: a frame is either accepted or counted as rejected by reason
(:attr:`NodeRuntime.rejected`), and the loop goes on. An exception that escapes a handler is a
bug: :func:`run_loop` logs it with the frame's digest, counts it as ``internal`` and goes on.

Certificates: a frame from a sender whose key we lack is parked (bounded in frames per sender,
senders and bytes: :data:`PARK_MAX_BYTES` over all) and the certificate is fetched in the
background, rate-limited, the first valid reply winning (a squatting queryable on ``cert/<id>``
that never answers, or answers junk, cannot hold the fetch up while the real node answers);
parked frames are released once the key is in (a named peer's survive fetches that
miss for :data:`PARK_HOLD_S`). Only :meth:`NodeRuntime.ensure_keys` waits, and only as long as its caller
says (vehicles start the fetches for the peers a verified announce names without waiting, and
hold the announce until they are in; a launcher waits at most :data:`CERT_FETCH_TIMEOUT_S`).
Frames on keys whose senders are known in advance (a vehicle's seat: only its base station) are
never parked for anyone else (:meth:`NodeRuntime.only_from`), and a sample whose key expression
is not concrete (a put on ``seat/*`` reaches every ``seat/<id>`` subscriber) is dropped in the
callback (``wildcard_key``).
"""

from __future__ import annotations

import hashlib
import logging
import os
import time
from collections import OrderedDict, deque
from collections.abc import Callable, Iterable, Mapping
from typing import Any

import zenoh

from mpccsas import certs, checkin, codec
from mpccsas.auth import KeyDirectory, Keyring
from mpccsas.errors import AuthError, CodecError, ConfigError, MpccsasError
from mpccsas.messages import Abort, Aggregate, Announce, GroupKey, Message, Nack, Result, Seat, Share, valid_id
from nodes.net import freshness, lifecycle, limits, reports, topics
from nodes.net.inbox import Counters, Inbox, Item
from nodes.net.keys import NodeKeys

MSGPACK = zenoh.Encoding("application/msgpack")
CERT_FETCH_TIMEOUT_S = 0.5
"""How long a certificate query runs; the genuine node answers a loopback query in ~1 ms."""
CERT_RETRY_S = (0.25, 5.0)
"""After a fetch that found no valid certificate the same id is not asked for again for the
first figure, doubling with each miss up to the second (a node that starts late is found
quickly; an id nobody certified costs one fetch per 5 s at most)."""
FETCH_RATE_PER_S = 100.0
FETCH_BURST = 200
MAX_INFLIGHT = 256
MAX_WANTED = 1024
MAX_CERT_REPLIES = 64
"""Replies examined per fetch (each costs a signature check); a squatter's flood stops there."""
PARK_SENDERS = 256
PARK_PER_SENDER = 8
PARK_MAX_BYTES = 4 * 1024 * 1024
"""Payload bytes parked at once over every sender. Frames from fresh ids cost nothing to make,
so without it 256 senders x 8 frames of a share's limit held 170 MB (of a seat's, 8 GiB). Over
it the oldest sender's frames go first (counted ``park_full``), strangers' before those of peers
a verified announce named; a stranger's frame that would evict only named peers is refused."""
PARK_HOLD_S = 2.5
"""How long the parked frames of a sender that :meth:`NodeRuntime.ensure_keys` was asked for (a
peer a verified announce names) survive fetches of its certificate that miss; then they are
dropped and counted ``unknown_sender``, as a stranger's are at the first miss."""
LOG_FIRST = 20
"""Rejections of one reason logged one by one; after that one line in every LOG_EVERY."""
LOG_EVERY = 1000
EXPRESS_ENV = "MPCCSAS_ZENOH_EXPRESS"
"""Environment variable that sets the ``express`` flag of every publisher a node declares:
``1``/``true``/``yes``/``on`` (the default when unset: send each message at once, no batching)
or ``0``/``false``/``no``/``off``. An environment variable rather than a flag so that every node
kind, and the launchers that start them, pick it up without new options (``mpccsas bench``
compares the two)."""
_TRUE, _FALSE = frozenset({"1", "true", "yes", "on"}), frozenset({"0", "false", "no", "off"})


def express_from_env(environ: Mapping[str, str] = os.environ) -> bool:
    """The publishers' express flag from :data:`EXPRESS_ENV` in ``environ`` (True when unset).

    Raises:
        ConfigError: the variable is set to anything but one of the accepted spellings.
    """
    raw = environ.get(EXPRESS_ENV)
    if raw is None or raw.strip().lower() in _TRUE:
        return True
    if raw.strip().lower() in _FALSE:
        return False
    raise ConfigError(f"{EXPRESS_ENV}: must be 1/true/yes/on or 0/false/no/off, got {raw!r}")


__all__ = ["Item", "NodeRuntime", "run_loop"]


class NodeRuntime:
    """The shell around one state machine: inbox, publishers, certificates, rejections."""

    def __init__(
        self, session: zenoh.Session, zone: str, keys: NodeKeys, log: logging.Logger, *, express: bool | None = None
    ) -> None:
        """``express``: the publishers' express flag; None reads :data:`EXPRESS_ENV` (ConfigError
        if it is malformed)."""
        self.session = session
        self.express = express_from_env() if express is None else express
        self.zone = zone
        self.keys = keys
        self.log = log
        self.counters = Counters()
        self.traffic = Counters()
        """What the node did on the radio hop (nacks, resends, emulated losses): not rejections."""
        self.inbox = Inbox(self.counters)
        self.directory = KeyDirectory()
        self.directory.add(keys.identity.node_id, keys.identity.public_key)
        self.keyring = Keyring(keys.identity, self.directory, zone)
        self.roles: dict[str, str] = {keys.identity.node_id: keys.role}  # certified role of each known id
        self.on_admitted: Callable[[str, str], None] | None = None
        """Called as ``(node_id, role)`` whenever a fetched certificate is admitted."""
        self.on_missing: Callable[[str], None] | None = None
        """Called with the id whenever a fetch ends with no valid certificate."""
        self._publishers: dict[str, zenoh.Publisher] = {}
        self._held: list[Any] = []  # subscribers, queryables, tokens: dropped ones are undeclared
        self._inflight: dict[str, float] = {}  # id -> when its fetch gives up
        self._replies: dict[str, int] = {}
        self._wanted: deque[str] = deque()
        self._misses: dict[str, tuple[float, float]] = {}  # id -> (no fetch before, last pause)
        self._tokens, self._tokens_at = float(FETCH_BURST), time.monotonic()
        self._parked_checked = 0.0
        self._parked: OrderedDict[str, list[Item]] = OrderedDict()
        self._parked_bytes = 0
        self._parked_peak = 0  # the most bytes parked at once (stats: the budget held)
        self._only_from: dict[str, Callable[[str, str], bool]] = {}
        self._expected: dict[str, float] = {}  # id a verified message named -> keep its frames until

    @property
    def rejected(self) -> dict[str, int]:
        """Frames rejected so far, by reason (see README, threat model)."""
        return self.counters.snapshot()

    # ---------------------------------------------------------------- wiring
    def subscribe(self, key: str, tag: str, kind: str | None = None) -> None:
        """Frames on ``key`` arrive as items tagged ``tag``; larger than ``kind``'s limit
        (default: the tag's; the largest limit for a kind not in the table) they are counted
        and dropped in the callback."""
        inbox, counters = self.inbox, self.counters
        cap = limits.FRAME_LIMITS.get(kind or tag, limits.ZENOH_MAX_MESSAGE_BYTES)
        concrete = "*" not in key

        def on_sample(sample: zenoh.Sample) -> None:
            if len(sample.payload) > cap:
                counters.add("oversize")
                return
            got = str(sample.key_expr)
            # The sample carries the publisher's key expression: a put on ``seat/*`` matches every
            # vehicle's ``seat/<id>``, so one frame would cost a whole zone a decode (and a park).
            if "*" in got or (concrete and got != key):
                counters.add("wildcard_key")
                return
            kind_ = "delete" if sample.kind == zenoh.SampleKind.DELETE else "put"
            inbox.put_data(Item(tag, got, sample.payload.to_bytes(), time.time(), kind_))

        self._held.append(self.session.declare_subscriber(key, on_sample))

    def only_from(self, tag: str, allowed: Callable[[str, str], bool]) -> None:
        """Frames tagged ``tag`` come only from senders known in advance: one whose key we lack is
        parked only if ``allowed(key, sender)`` holds, else refused at once (``unknown_sender``,
        no certificate fetch). A vehicle's seat key: its base station alone."""
        self._only_from[tag] = allowed

    def watch_members(self, tag: str = "member") -> None:
        """Liveliness of vehicles in the zone, including those present before we started."""
        inbox = self.inbox

        def on_token(sample: zenoh.Sample) -> None:
            kind = "delete" if sample.kind == zenoh.SampleKind.DELETE else "put"
            inbox.put_control(Item(tag, str(sample.key_expr), b"", time.time(), kind))

        self._held.append(
            self.session.liveliness().declare_subscriber(topics.member(self.zone), on_token, history=True)
        )

    def serve_certificate(self, zone: str | None = None) -> None:
        """Answer ``cert/<id>`` queries in our zone (or ``zone``: a certificate names no zone,
        and a corridor vehicle serves its own in every zone it may be in or has left)."""
        cert = self.keys.cert

        def on_query(query: zenoh.Query) -> None:
            # Replying inside a queryable callback is the documented pattern (not a put/get).
            query.reply(query.key_expr, cert)

        key = topics.cert(self.zone if zone is None else zone, self.keys.identity.node_id)
        self._held.append(self.session.declare_queryable(key, on_query))

    def declare_member_token(self, base_id: str) -> None:
        """Check in with ``base_id``: answer its check-in challenges (mpccsas/checkin.py) on
        ``checkin/<id>``, then declare our member token (after the queryable: whoever sees the
        token can challenge us at once)."""
        me, keyring, cap = self.keys.identity.node_id, self.keyring, limits.FRAME_LIMITS["checkin"]

        def on_query(query: zenoh.Query) -> None:
            # Signing and replying on zenoh's thread, as serve_certificate replies: no put/get.
            payload = query.payload
            nonce = payload.to_bytes() if payload is not None and len(payload) <= cap else b""
            if len(nonce) == checkin.NONCE_BYTES:
                query.reply(query.key_expr, checkin.answer(keyring, base_id, nonce))

        self._held.append(self.session.declare_queryable(topics.checkin(self.zone, me), on_query))
        self._held.append(self.session.liveliness().declare_token(topics.member(self.zone, me)))

    def challenge(self, node_id: str, nonce: bytes, timeout: float = checkin.CHALLENGE_TIMEOUT_S) -> None:
        """Send ``nonce`` to ``node_id``'s check-in queryable in the background; each answer
        (within the ``checkin`` frame limit) comes back through :meth:`next_item` as an item
        tagged ``checkin`` whose key is ``node_id`` (whom we asked, not what a reply claims)."""
        inbox, cap = self.inbox, limits.FRAME_LIMITS["checkin"]

        def on_reply(reply: zenoh.Reply) -> None:
            ok = reply.ok
            if ok is not None and len(ok.payload) <= cap:
                inbox.put_control(Item("checkin", node_id, ok.payload.to_bytes(), time.time()))

        try:
            self.session.get(topics.checkin(self.zone, node_id), on_reply, payload=nonce, timeout=timeout,
                             consolidation=zenoh.ConsolidationMode.NONE)  # fmt: skip
        except zenoh.ZError as exc:  # ids are validated first: this is not the peer's doing
            self.log.error("check-in challenge of %s failed: %s", node_id, exc)

    # ---------------------------------------------------------------- keys
    def knows(self, node_id: str) -> bool:
        return node_id in self.directory

    def ensure_keys(self, ids: Iterable[str], timeout: float = CERT_FETCH_TIMEOUT_S) -> list[str]:
        """Fetch the certificates of those of ``ids`` we lack, all at once, waiting up to
        ``timeout`` s (0: start the fetches and return); a fetch that ends without a valid reply
        is started again while time remains. Returns the ids still unknown (not reachable,
        invalid ids, or forged certificates). For ids a verified message (or the node's own
        configuration) names: it bypasses the fetch rate limit and the back-off."""
        missing = [i for i in dict.fromkeys(ids) if i not in self.directory and valid_id(i)]
        now = time.monotonic()
        if len(self._expected) > MAX_WANTED:
            self._expected = {i: t for i, t in self._expected.items() if t > now}
        for node_id in missing:
            self._expected.setdefault(node_id, now + PARK_HOLD_S)
        deadline = now + timeout
        while True:
            pending = [i for i in missing if i not in self.directory]
            now = time.monotonic()
            for node_id in pending:
                if self._inflight.get(node_id, 0.0) <= now:  # none yet, or over without a valid reply
                    self._inflight.pop(node_id, None)
                    self._start_fetch(node_id)
            if not pending or now >= deadline:
                break
            item = self.inbox.get_control(min(deadline - now, CERT_FETCH_TIMEOUT_S), accept="_cert")
            if item is not None:
                self._on_cert_reply(item)
        return [i for i in dict.fromkeys(ids) if i not in self.directory]

    def request_keys(self, ids: Iterable[str]) -> None:
        """Fetch in the background (rate-limited) the certificates of those of ``ids`` we lack."""
        for node_id in ids:
            if node_id in self.directory or node_id in self._inflight or not valid_id(node_id):
                continue
            if self._misses.get(node_id, (0.0, 0.0))[0] > time.monotonic():
                continue
            if node_id in self._wanted:
                continue
            if len(self._wanted) >= MAX_WANTED:
                self.counters.add("fetch_queue_full")
                continue
            self._wanted.append(node_id)
        self._pump_fetches()

    def _pump_fetches(self) -> None:
        now = time.monotonic()
        for node_id in [i for i, t in self._inflight.items() if t <= now]:
            del self._inflight[node_id]
            self._replies.pop(node_id, None)
            if node_id not in self.directory:
                if self._expected.get(node_id, 0.0) <= now:
                    # A peer a verified announce named keeps its frames through the first misses
                    # (a loaded node can answer later than one fetch); a stranger's go at once.
                    self._expected.pop(node_id, None)
                    for item in self._unpark(node_id):
                        self.count("unknown_sender", f"{item.tag} from {node_id}: no valid certificate", item.payload)
                if self.on_missing is not None:
                    self.on_missing(node_id)
                pause = min(CERT_RETRY_S[1], 2 * self._misses.get(node_id, (0.0, CERT_RETRY_S[0] / 2))[1])
                self._misses[node_id] = (now + pause, pause)
                if len(self._misses) > 4 * MAX_WANTED:
                    self._misses = {i: m for i, m in self._misses.items() if m[0] > now}
        if self._parked and now - self._parked_checked > 0.1:
            # Senders of parked frames whose last fetch missed are asked for again after the pause.
            self._parked_checked = now
            for sender in self._parked:
                idle = sender not in self._inflight and sender not in self._wanted
                if idle and self._misses.get(sender, (0.0, 0.0))[0] <= now and len(self._wanted) < MAX_WANTED:
                    self._wanted.append(sender)
        self._tokens = min(float(FETCH_BURST), self._tokens + (now - self._tokens_at) * FETCH_RATE_PER_S)
        self._tokens_at = now
        while self._wanted and len(self._inflight) < MAX_INFLIGHT and self._tokens >= 1.0:
            node_id = self._wanted.popleft()
            if node_id in self.directory or node_id in self._inflight:
                continue
            self._tokens -= 1.0
            self._start_fetch(node_id)

    def _start_fetch(self, node_id: str) -> None:
        inbox, cap = self.inbox, limits.FRAME_LIMITS["cert"]

        def on_reply(reply: zenoh.Reply) -> None:
            ok = reply.ok
            if ok is not None and len(ok.payload) <= cap:
                inbox.put_control(Item("_cert", node_id, ok.payload.to_bytes(), time.time()))

        self._inflight[node_id] = time.monotonic() + CERT_FETCH_TIMEOUT_S
        try:
            self.session.get(topics.cert(self.zone, node_id), on_reply, timeout=CERT_FETCH_TIMEOUT_S,
                             consolidation=zenoh.ConsolidationMode.NONE)  # fmt: skip
        except zenoh.ZError as exc:  # ids are validated first: this is not the peer's doing
            self._inflight.pop(node_id, None)
            self.log.error("certificate query for %s failed: %s", node_id, exc)

    def _on_cert_reply(self, item: Item) -> None:
        node_id = item.key
        if node_id in self.directory or node_id not in self._inflight:
            return  # an extra reply to a fetch that is over: nothing to check
        seen = self._replies[node_id] = self._replies.get(node_id, 0) + 1
        if seen > MAX_CERT_REPLIES:
            return
        try:
            cert = certs.admit(self.directory, item.payload, self.keys.ca_public_key, expect_id=node_id)
        except MpccsasError as exc:
            n = self.counters.add("cert_invalid")
            if n <= LOG_FIRST or n % LOG_EVERY == 0:
                self.log.warning("rejected certificate for %s (#%d): %s", node_id, n, codec.show(str(exc), 120))
            return
        del self._inflight[node_id]
        self._replies.pop(node_id, None)
        self.roles[node_id] = cert.role
        parked = self._unpark(node_id)
        self._expected.pop(node_id, None)
        if parked:
            self.inbox.release(parked)
        if self.on_admitted is not None:
            self.on_admitted(node_id, cert.role)

    def known_certificates(self) -> dict[str, tuple[bytes, str]]:
        """Every key admitted so far (CA-verified certificates, and our own): id -> (key, role)."""
        return {i: (key, self.roles[i]) for i, key in self.directory.snapshot().items() if i in self.roles}

    def admit_known(self, known: Mapping[str, tuple[bytes, str]]) -> None:
        """Take keys another runtime of this node already verified (``known_certificates``):
        a certificate binds id, role and key, not a zone, so a vehicle handed over to the next
        zone need not fetch again the certificates of its drivers and of the peers it meets."""
        for node_id, (key, role) in known.items():
            if node_id not in self.directory:
                self.directory.add(node_id, key)
                self.roles[node_id] = role

    def forget(self, node_id: str) -> None:
        self.directory.remove(node_id)
        self.keyring.forget(node_id)
        self.roles.pop(node_id, None)

    def _park(self, sender: str, item: Item) -> None:
        """Hold a frame from a sender whose key we lack until the key comes, within
        :data:`PARK_SENDERS`, :data:`PARK_PER_SENDER` and :data:`PARK_MAX_BYTES` (see there
        for who goes first); a frame on a key with known senders (:meth:`only_from`) from anyone
        else is refused, not parked."""
        allowed = self._only_from.get(item.tag)
        if allowed is not None and not allowed(item.key, sender):
            self.count("unknown_sender", f"{item.tag} from {sender}: not a sender of {item.key}", item.payload)
            return
        held = self._parked.get(sender)
        if held is not None and len(held) >= PARK_PER_SENDER:
            self.counters.add("unknown_sender")
            return
        size = len(item.payload)
        if not self._room_to_park(sender, size):
            self.count("park_full", f"{item.tag} from {sender}: {self._parked_bytes} B parked", item.payload)
            return
        self._parked.setdefault(sender, []).append(item)
        self._parked_bytes += size
        self._parked_peak = max(self._parked_peak, self._parked_bytes)
        self.request_keys([sender])

    def _room_to_park(self, sender: str, size: int) -> bool:
        """Make room for ``size`` more bytes from ``sender`` by dropping other senders' frames,
        oldest first, strangers' before named peers' (a stranger never evicts a named peer)."""
        if size > PARK_MAX_BYTES:
            return False
        stranger = sender not in self._expected
        while self._parked_bytes + size > PARK_MAX_BYTES or (
            sender not in self._parked and len(self._parked) >= PARK_SENDERS
        ):
            others = [s for s in self._parked if s != sender]
            victim = next((s for s in others if s not in self._expected), None)
            if victim is None and not stranger:
                victim = next(iter(others), None)
            if victim is None:
                return False
            self.counters.add("park_full", len(self._unpark(victim)))
        return True

    def _unpark(self, sender: str) -> list[Item]:
        """Take ``sender``'s parked frames out (to release or to drop them)."""
        items = self._parked.pop(sender, [])
        self._parked_bytes -= sum(len(i.payload) for i in items)
        return items

    # ---------------------------------------------------------------- frames
    def decode(self, item: Item) -> tuple[str, Message] | None:
        """Authenticate a protocol frame: (sender, message), or None if it was rejected
        (counted by reason) or parked until its sender's certificate arrives."""
        try:
            env = codec.decode_envelope(item.payload)
        except CodecError as exc:
            self.count("malformed", f"{item.tag}: {exc}", item.payload)
            return None
        if env.sender not in self.directory:
            self._park(env.sender, item)
            return None
        try:
            return self.keyring.open_envelope(env)
        except CodecError as exc:
            self.count("malformed", f"{item.tag} from {env.sender}: {exc}", item.payload)
        except AuthError as exc:
            self.count("auth", f"{item.tag} from {env.sender}: {exc}", item.payload)
        return None

    def decode_report(self, item: Item, kind: str, zone: str | None = None) -> tuple[str, dict[str, Any]] | None:
        """Verify a signed report of ``kind`` (nodes/net/reports.py) like :meth:`decode`; one
        of another ``zone`` than ours (a corridor's next zone) verifies only as that zone's."""
        bound = self.zone if zone is None else zone
        return self._decode_body(
            item, kind, reports.claimed_sender, lambda data: reports.unpack(data, kind, bound, self.directory)
        )

    def decode_bridge_report(self, item: Item, kind: str, zone: str | None = None) -> dict[str, Any] | None:
        """The body of a signed report of ``kind`` from a certified SUMO bridge (role ``bridge``:
        positions, radio graphs), verified as :meth:`decode_report` does; None once counted
        (a bad frame as there, a report signed by a node of another role as ``role``)."""
        decoded = self.decode_report(item, kind, zone)
        if decoded is None:
            return None
        sender, body = decoded
        role = self.roles.get(sender)
        if role != "bridge":
            self.count("role", f"{kind} from {sender}, a {role} node")
            return None
        return body

    def decode_fresh_bridge_report(
        self, item: Item, kind: str, runs: freshness.BridgeRuns, zone: str | None = None
    ) -> tuple[dict[str, Any], bool] | None:
        """A bridge report as :meth:`decode_bridge_report` gives it, of the bridge run ``runs``
        follows or a fresh new one (nodes/net/freshness.py): (body, whether a new run began),
        or None once counted (an earlier run's replay as ``stale``)."""
        body = self.decode_bridge_report(item, kind, zone)
        if body is None:
            return None
        verdict = runs.check(body, time.time())
        if verdict is freshness.Verdict.STALE:
            # Epochs restart at 1 every run: one replayed report of an earlier run, taken by its
            # epoch, would make every genuine one stale (a lockstep zone stops, a car is stranded).
            self.count("stale", f"{kind} of bridge run {codec.show(body.get('run'))}, not a fresh one")
            return None
        return body, verdict is freshness.Verdict.NEW

    def decode_advice(self, item: Item) -> tuple[str, dict[str, Any]] | None:
        """Open an advice frame sealed to us (nodes/net/reports.py) like :meth:`decode`."""
        me = self.keys.identity.node_id
        return self._decode_body(
            item, "advice", lambda data: reports.advice_sender(data, me),
            lambda data: reports.open_advice(self.keyring, data),
        )  # fmt: skip

    def _decode_body(
        self,
        item: Item,
        kind: str,
        claimed_sender: Callable[[bytes], str],
        open_frame: Callable[[bytes], tuple[str, dict[str, Any]]],
    ) -> tuple[str, dict[str, Any]] | None:
        """Who the frame claims to be from; park it if we lack that key; else open or verify it.
        Rejections are counted by reason; nothing is raised."""
        try:
            claimed = claimed_sender(item.payload)
        except CodecError as exc:
            self.count("malformed", f"{kind}: {exc}", item.payload)
            return None
        if claimed not in self.directory:
            self._park(claimed, item)
            return None
        try:
            return open_frame(item.payload)
        except CodecError as exc:
            self.count("malformed", f"{kind} from {claimed}: {exc}", item.payload)
        except AuthError as exc:
            self.count("auth", f"{kind} from {claimed}: {exc}", item.payload)
        return None

    def query(self, key: str, tag: str, kind: str) -> None:
        """Ask the queryables on ``key`` in the background; replies (within ``kind``'s frame
        limit) come back through :meth:`next_item` as items tagged ``tag``."""
        inbox, cap = self.inbox, limits.FRAME_LIMITS[kind]

        def on_reply(reply: zenoh.Reply) -> None:
            ok = reply.ok
            if ok is not None and len(ok.payload) <= cap:
                inbox.put_control(Item(tag, str(ok.key_expr), ok.payload.to_bytes(), time.time()))

        try:
            self.session.get(key, on_reply, timeout=CERT_FETCH_TIMEOUT_S, consolidation=zenoh.ConsolidationMode.NONE)
        except zenoh.ZError as exc:
            self.log.error("query on %s failed: %s", key, exc)

    def serve_latest(self, key: str) -> Callable[[bytes], None]:
        """Answer queries on ``key`` with the last bytes given to the returned setter (a late
        joiner asks for what it missed; the reply runs on zenoh's thread, the loop may be busy)."""
        latest: list[bytes] = []

        def on_query(query: zenoh.Query) -> None:
            if latest:
                query.reply(query.key_expr, latest[-1])

        self._held.append(self.session.declare_queryable(key, on_query))

        def set_latest(data: bytes) -> None:
            latest[:] = [data]

        return set_latest

    def count(self, reason: str, detail: str = "", payload: bytes | None = None) -> None:
        """Count a rejection; log the first few of each reason, then one in LOG_EVERY (a flood
        must not become a flood of log lines). ``detail`` is cut to 200 characters."""
        n = self.counters.add(reason)
        if n <= LOG_FIRST or n % LOG_EVERY == 0:
            digest = "" if payload is None else f" frame {frame_digest(payload)} ({len(payload)} B)"
            self.log.warning("rejected (%s #%d):%s %s", reason, n, digest, codec.show(detail, 200))

    def reject(self, detail: str, reason: str = "protocol") -> None:
        """Count a message the core or a role refused (``reason`` defaults to ``protocol``)."""
        self.count(reason, detail)

    def stats(self) -> dict[str, Any]:
        return {"rejected": self.rejected, "traffic": self.traffic.snapshot(),
                "known_keys": len(self.directory.snapshot()), "parked": len(self._parked),
                "parked_bytes": self._parked_bytes, "parked_peak_bytes": self._parked_peak}  # fmt: skip

    # ---------------------------------------------------------------- sending
    def publish(self, key: str, data: bytes) -> None:
        pub = self._publishers.get(key)
        if pub is None:
            pub = self.session.declare_publisher(
                key, encoding=MSGPACK, congestion_control=zenoh.CongestionControl.BLOCK, express=self.express
            )
            self._publishers[key] = pub
        pub.put(data)

    def publish_report(self, key: str, kind: str, body: dict[str, Any]) -> None:
        self.publish(key, reports.pack(self.keys.identity, kind, self.zone, body))

    def send_to(self, message: Result | Abort, node: str) -> int:
        """A member's own MAC'd copy of a round's outcome, on its seat key; bytes put."""
        data = self.keyring.pack_for(message, node)
        self.publish(topics.seat(self.zone, node), data)
        return len(data)

    def send(self, message: Message) -> int:
        """Route a core message to its topic; returns the bytes put on the wire."""
        data = self.keyring.pack(message)
        if isinstance(message, Share):
            self.publish(topics.share(self.zone, message.recipient), data)
        elif isinstance(message, GroupKey):
            self.publish(topics.groupkey(self.zone, message.recipient), data)
        elif isinstance(message, Nack):
            self.publish(topics.nack(self.zone, message.recipient), data)
        elif isinstance(message, Seat):
            self.publish(topics.seat(self.zone, message.node), data)
        elif isinstance(message, Aggregate):
            self.publish(topics.aggregate(self.zone), data)
        elif isinstance(message, Announce):
            self.publish(topics.announce(self.zone), data)
        elif isinstance(message, (Result, Abort)):
            self.publish(topics.result(self.zone), data)
        return len(data)

    def next_item(self, timeout: float | None) -> Item | None:
        """The next frame for the node (certificate replies are handled here, not returned)."""
        deadline = None if timeout is None else time.monotonic() + timeout
        while True:
            self._pump_fetches()
            wait = None if deadline is None else max(deadline - time.monotonic(), 0.0)
            if self._inflight or self._wanted:
                wait = CERT_FETCH_TIMEOUT_S if wait is None else min(wait, CERT_FETCH_TIMEOUT_S)
            item = self.inbox.get(wait)
            if item is None:
                if deadline is None or time.monotonic() < deadline:
                    continue
                return None
            if item.tag == "_cert":
                self._on_cert_reply(item)
                continue
            return item


def frame_digest(payload: bytes) -> str:
    """A short hex digest that names a frame in logs without printing it."""
    return hashlib.blake2b(payload, digest_size=6).hexdigest()


def run_loop(
    rt: NodeRuntime,
    on_item: Callable[[Item], None],
    on_tick: Callable[[], float | None],
    *,
    until: Callable[[], bool] | None = None,
    stats: bool = True,
) -> None:
    """The main loop: ``on_tick`` returns how long we may wait for the next item (None: forever).

    A handler that raises anything but a stop (SystemExit, KeyboardInterrupt) is a bug: it is
    logged with the frame's digest, counted as ``internal``, and the loop goes on. The loop ends
    on a stop signal, or when ``until()`` turns true (checked after every item and tick: a
    vehicle's handover). Then, with ``stats``, the node prints its counters as an
    ``EVENT {"event": "stats", ...}`` line (a node that outlives its runtime prints its own).
    """
    try:
        while until is None or not until():
            item: Item | None = None
            try:
                wait = on_tick()
                item = rt.next_item(None if wait is None else max(wait, 0.0))
                if item is not None:
                    on_item(item)
            except Exception:
                n = rt.counters.add("internal")
                where = f"{item.tag} frame {frame_digest(item.payload)}" if item is not None else "tick"
                if n <= LOG_FIRST or n % LOG_EVERY == 0:
                    rt.log.exception("internal error #%d handling %s; going on", n, where)
    finally:
        if stats:
            lifecycle.event("stats", **rt.stats())
