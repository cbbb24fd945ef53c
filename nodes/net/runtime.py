"""What every protocol node shares: a session, one inbox, publishing, certificates.

Zenoh callbacks run on zenoh's threads and must not call zenoh, so every callback only puts
``(tag, key, payload, t_wall)`` on one queue; the node's main loop takes items off it, feeds the
core's state machine and publishes what comes back. One loop per process, no locks.
"""

from __future__ import annotations

import logging
import os
import queue
import time
from collections.abc import Callable, Iterable, Mapping
from dataclasses import dataclass
from typing import Any

import zenoh

from mpccsas import certs
from mpccsas.auth import KeyDirectory, Keyring
from mpccsas.errors import ConfigError, MpccsasError
from mpccsas.messages import Abort, Aggregate, Announce, Message, Result, Share
from nodes.net import topics
from nodes.net.keys import NodeKeys

MSGPACK = zenoh.Encoding("application/msgpack")
CERT_FETCH_TIMEOUT_S = 2.0
CERT_RETRY_S = 5.0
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


@dataclass(frozen=True, slots=True)
class Item:
    tag: str
    key: str
    payload: bytes
    t_wall: float
    kind: str = "put"  # "put" or "delete" (liveliness tokens going away)


class NodeRuntime:
    """The shell around one state machine: inbox, publishers, cert exchange."""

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
        self.inbox: queue.SimpleQueue[Item] = queue.SimpleQueue()
        self.directory = KeyDirectory()
        self.directory.add(keys.identity.node_id, keys.identity.public_key)
        self.keyring = Keyring(keys.identity, self.directory)
        self.roles: dict[str, str] = {keys.identity.node_id: keys.role}  # certified role of each known id
        self._publishers: dict[str, zenoh.Publisher] = {}
        self._held: list[Any] = []  # subscribers, queryables, tokens: dropped ones are undeclared
        self.rejected = 0
        self._cert_misses: dict[str, float] = {}  # id -> when a fetch last failed

    # ---------------------------------------------------------------- wiring
    def subscribe(self, key: str, tag: str) -> None:
        inbox = self.inbox

        def on_sample(sample: zenoh.Sample) -> None:
            kind = "delete" if sample.kind == zenoh.SampleKind.DELETE else "put"
            inbox.put(Item(tag, str(sample.key_expr), sample.payload.to_bytes(), time.time(), kind))

        self._held.append(self.session.declare_subscriber(key, on_sample))

    def watch_members(self, tag: str = "member") -> None:
        """Liveliness of vehicles in the zone, including those present before we started."""
        inbox = self.inbox

        def on_token(sample: zenoh.Sample) -> None:
            kind = "delete" if sample.kind == zenoh.SampleKind.DELETE else "put"
            inbox.put(Item(tag, str(sample.key_expr), b"", time.time(), kind))

        self._held.append(
            self.session.liveliness().declare_subscriber(topics.member(self.zone), on_token, history=True)
        )

    def serve_certificate(self) -> None:
        cert = self.keys.cert

        def on_query(query: zenoh.Query) -> None:
            # Replying inside a queryable callback is the documented pattern (not a put/get).
            query.reply(query.key_expr, cert)

        self._held.append(self.session.declare_queryable(topics.cert(self.zone, self.keys.identity.node_id), on_query))

    def declare_member_token(self) -> None:
        token = self.session.liveliness().declare_token(topics.member(self.zone, self.keys.identity.node_id))
        self._held.append(token)

    # ---------------------------------------------------------------- keys
    def ensure_keys(self, ids: Iterable[str]) -> list[str]:
        """Fetch and admit certificates for any of ``ids`` we do not know. Returns the ids
        still unknown afterwards (not reachable, or forged certificates)."""
        missing = [i for i in ids if i not in self.directory]
        for node_id in missing:
            for reply in self.session.get(topics.cert(self.zone, node_id), timeout=CERT_FETCH_TIMEOUT_S):
                if reply.ok is None:
                    continue
                try:
                    cert = certs.admit(
                        self.directory, reply.ok.payload.to_bytes(), self.keys.ca_public_key, expect_id=node_id
                    )
                    self.roles[node_id] = cert.role
                except MpccsasError as exc:
                    self.log.warning("rejected certificate for %s: %s", node_id, exc)
        return [i for i in missing if i not in self.directory]

    def forget(self, node_id: str) -> None:
        self.directory.remove(node_id)
        self.keyring.forget(node_id)
        self.roles.pop(node_id, None)

    # ---------------------------------------------------------------- messages
    def decode(self, item: Item) -> tuple[str, Message] | None:
        """Authenticate a frame, fetching the sender's certificate on first contact.
        A bad frame is logged and dropped (returns None), never raised."""
        try:
            sender = self.keyring.sender_of(item.payload)
            if sender not in self.directory:
                self._fetch_unknown(sender)
            return self.keyring.unpack(item.payload)
        except MpccsasError as exc:
            self.reject(f"{item.key}: {exc}")
            return None

    def _fetch_unknown(self, sender: str) -> None:
        """Fetch a frame sender's certificate, but not again for CERT_RETRY_S after a miss:
        frames claiming ids nobody certified must not stall the loop on one fetch each."""
        now = time.monotonic()
        missed = self._cert_misses.get(sender)
        if missed is not None and now - missed < CERT_RETRY_S:
            return
        if self.ensure_keys([sender]):
            if len(self._cert_misses) > 4096:
                self._cert_misses.clear()
            self._cert_misses[sender] = now

    def reject(self, reason: str) -> None:
        self.rejected += 1
        self.log.warning("rejected: %s", reason)

    def publish(self, key: str, data: bytes) -> None:
        pub = self._publishers.get(key)
        if pub is None:
            pub = self.session.declare_publisher(
                key, encoding=MSGPACK, congestion_control=zenoh.CongestionControl.BLOCK, express=self.express
            )
            self._publishers[key] = pub
        pub.put(data)

    def send(self, message: Message) -> int:
        """Route a core message to its topic; returns the bytes put on the wire."""
        data = self.keyring.pack(message)
        if isinstance(message, Share):
            self.publish(topics.share(self.zone, message.recipient), data)
        elif isinstance(message, Aggregate):
            self.publish(topics.aggregate(self.zone), data)
        elif isinstance(message, Announce):
            self.publish(topics.announce(self.zone), data)
        elif isinstance(message, (Result, Abort)):
            self.publish(topics.result(self.zone), data)
        return len(data)

    def next_item(self, timeout: float | None) -> Item | None:
        try:
            return self.inbox.get(timeout=timeout)
        except queue.Empty:
            return None


def run_loop(rt: NodeRuntime, on_item: Callable[[Item], None], on_tick: Callable[[], float | None]) -> None:
    """The main loop: ``on_tick`` returns how long we may wait for the next item (None: forever)."""
    while True:
        wait = on_tick()
        item = rt.next_item(None if wait is None else max(wait, 0.0))
        if item is not None:
            on_item(item)
