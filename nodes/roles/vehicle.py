"""`mpccsas vehicle`: one car's node.

It holds its private cost model and keys, checks in with a liveliness token, runs the core's
VehicleMachine, and reports the advice it adopts to its car on ``mpccsas/<zone>/advice/<id>``
(signed). The dummy vehicle (nodes/dummy.py) shares this shell.
"""

from __future__ import annotations

import argparse
import contextlib
import logging
import os
import random
import time
from collections import Counter
from collections.abc import Callable
from pathlib import Path
from typing import Any

from mpccsas import codec
from mpccsas.errors import ConfigError, MpccsasError
from mpccsas.events import Accepted, Advice, Clipped, Output, Phase, Refused, Rejected, RoundFailed
from mpccsas.messages import MESSAGE_TYPES, Abort, Announce, GroupKey, Message, Nack, Result, Seat, Share
from mpccsas.policy import Policy
from mpccsas.sharing import bytes_source
from mpccsas.vehicle import ParticipantMachine, VehicleMachine
from nodes.net import lifecycle, reports, topics, transcript, zconfig
from nodes.net.freshness import BridgeRuns
from nodes.net.keys import NodeKeys, load
from nodes.net.runtime import Item, NodeRuntime, run_loop
from nodes.net.transcript import Transcript
from nodes.net.zone_config import load as load_zone
from nodes.roles.handover import Placement, Route, parse_route, routes_by_zone
from nodes.roles.models import resolve_model
from nodes.roles.topology import RadioTruth, graph_check

GRAPH_WAIT_S = 0.5
"""Longest an announce waits for the bridge's graph of its epoch (bridge topology)."""
KEY_WAIT_S = 2.5
"""Longest an announce waits (at most half its round's timeout) for the certificates of the
peers it names. The loop goes on meanwhile: a fresh fleet's first round has every vehicle ask
for its neighbours' keys at once, and on a loaded machine a reply can take longer than one
fetch (CERT_FETCH_TIMEOUT_S); a fetch that missed is started again until then."""
KEY_RECHECK_S = 0.05
DRIVER_KEYS_S = 3.0
"""Longest a vehicle waits at start-up, before it checks in, for the certificates of the drivers
it seals its advice to (``--advice-to``)."""
MAX_WAIT_S = 1.0
"""Longest the loop blocks without a message; a stop signal delivered to one of zenoh's
threads is only acted on when the main thread wakes."""

MachineFactory = Callable[[NodeRuntime, argparse.Namespace, "RadioTruth | None"], ParticipantMachine]
"""Builds a zone's machine from its runtime, the node's arguments for that zone, and the zone's
radio truth (the bridge's signed graph), if the zone's topology has one."""
V2V_TAGS = frozenset({"share", "groupkey", "nack"})
"""What travels vehicle to vehicle (the radio hop an emulated loss applies to)."""


def _loss(value: str) -> float:
    p = float(value)
    if not 0.0 <= p < 1.0:
        raise argparse.ArgumentTypeError(f"must be in [0, 1), got {value}")
    return p


def add_common(parser: argparse.ArgumentParser) -> None:
    zconfig.add_zenoh_arguments(parser, listen=False, default_connect=[zconfig.DEFAULT_ROUTER_ENDPOINT])
    parser.add_argument("--zone", default="zone-0", help="base-station zone id (default zone-0)")
    parser.add_argument("--key", type=Path, required=True, help="this node's key file (from provisioning)")
    parser.add_argument("--base-id", default="base", help="id of the zone's base station (default base)")
    parser.add_argument("--log-level", default="INFO", help="log level of this node (default INFO)")
    transcript.add_argument(parser, "what this node accepts (decrypted shares, results)")
    parser.add_argument(
        "--v2v-loss",
        type=_loss,
        default=0.0,
        metavar="P",
        help="emulate a lossy radio: drop each incoming share, group key or nack with probability P "
        "(default 0; the round recovers them by nack and resend)",
    )


def add_arguments(parser: argparse.ArgumentParser) -> None:
    add_common(parser)
    parser.add_argument("--model", required=True, help="cost model (e.g. R011, bimodal, sumo:HBEFA4/PC_petrol_Euro-4)")
    parser.add_argument(
        "--advice-to",
        action="append",
        default=[],
        metavar="ID",
        help="who drives this car (the SUMO bridge, a launcher): the adopted advice is sealed to each "
        "(repeatable; none: the advice stays in this node)",
    )
    parser.add_argument(
        "--config",
        type=Path,
        default=None,
        help="the zone TOML: its [round] and [policy] are what this vehicle accepts in an announce "
        "(without it: group masks only, at least 3 members, any grid and bound)",
    )
    parser.add_argument(
        "--route",
        action="append",
        default=[],
        metavar="ZONE=BASE@EP",
        help="a corridor zone this vehicle may be handed over to, its base station and its router "
        "(repeatable; --zone is the first). The vehicle moves when the SUMO bridge's signed positions "
        "place its car in another of these zones, and opens a session on that zone's router",
    )


class ParticipantNode:
    """Feeds authenticated frames to a vehicle or dummy machine and publishes what it returns."""

    def __init__(
        self, rt: NodeRuntime, machine: ParticipantMachine, base_id: str, advice_to: tuple[str, ...] = ()
    ) -> None:
        self.rt = rt
        self.machine = machine
        self.base_id = base_id
        self.advice_to = advice_to
        self.transcript: Transcript | None = None
        self.me = rt.keys.identity.node_id
        self.shares_put: dict[int, tuple[int, int]] = {}  # round -> (shares, bytes) we put
        self.radio: RadioTruth | None = None
        self.v2v_loss = 0.0
        self.per_from: dict[str, float] = {}
        """The emulated radio's packet error rate from each sender to us (the bridge's graph)."""
        self._loss_rng = random.Random(os.urandom(16))  # an emulated radio, not a secret
        self._held: tuple[Seat, str, float, float] | None = None
        """A seat waiting for the bridge graph of its announce's epoch: (seat, sender, t_wall, until)."""
        self._keys_held: tuple[Seat, str, float, float, list[str]] | None = None
        """Our seat, while the certificates of the peers it names are fetched: (seat, sender,
        t_wall, until, peers)."""
        self._timeout_s = 2.0
        """The last announce's round timeout (how long a seat may wait for keys: half of it)."""
        self.placement: Placement | None = None
        """A corridor vehicle's zones (``--route``): where the bridge's positions place its car."""
        self.move_to: str | None = None
        """The zone the bridge's positions just placed us in (the loop ends: a handover)."""
        self.graph_runs = BridgeRuns()
        """The bridge run whose radio graphs we take (a replay of an earlier run's is stale)."""
        rt.on_admitted = self._on_admitted

    def _lost(self, item: Item) -> bool:
        """Whether the emulated radio loses this V2V frame (``--v2v-loss``, or the bridge's
        per-edge rate, by the sender the envelope names: unauthenticated, which an emulation
        may take on trust)."""
        p = self.v2v_loss
        if self.per_from:
            with contextlib.suppress(MpccsasError):  # not a frame at all: the runtime counts it
                p = max(p, self.per_from.get(codec.decode_envelope(item.payload).sender, 0.0))
        return p > 0.0 and self._loss_rng.random() < p

    def on_item(self, item: Item) -> None:
        if item.tag in V2V_TAGS and self._lost(item):
            self.rt.traffic.add(f"v2v_lost_{item.tag}")
            return
        if item.tag == "graph":
            self._on_graph(item)
            return
        if item.tag == "positions":
            self._on_positions(item)
            return
        decoded = self.rt.decode(item)
        if decoded is None:
            return
        sender, message = decoded
        if isinstance(message, (Announce, Seat, Result, Abort)) and self.rt.roles.get(sender) != "base":
            self.rt.count("role", f"{type(message).__name__} from {sender}, a {self.rt.roles.get(sender)} node")
            return
        if isinstance(message, Seat) and sender == self.base_id and message.node == self.me:
            self._on_seat(message, sender, item.t_wall)
            return
        self.feed(message, sender, item.t_wall)

    def _on_seat(self, seat: Seat, sender: str, t_wall: float) -> None:
        a = seat.announce
        if a is not None:
            self._timeout_s = a.timeout_s
            if self.radio is not None and not self.radio.knows(a.epoch):
                # The bridge's graph of this epoch and the seat travel separately: wait a
                # little for the graph (without it the policy refuses the round).
                self._held = (seat, sender, t_wall, time.monotonic() + GRAPH_WAIT_S)
                self.rt.query(topics.graph(self.rt.zone), "graph", "graph")  # a late joiner missed it
                return
        # Keys of everyone we exchange shares with, before the machine needs them (ids our
        # seat names: worth a wait; a stranger's frames never are). The places are our
        # out-neighbours and the leader (its group key); the leader's seat lists them all.
        peers = [*seat.ins, *seat.out, *(p.node for p in seat.places), *seat.members]
        if self.rt.ensure_keys(peers, timeout=0.0):  # fetches started; the loop goes on
            until = time.monotonic() + min(KEY_WAIT_S, self._timeout_s / 2)
            self._keys_held = (seat, sender, t_wall, until, list(dict.fromkeys(peers)))
            return
        self._keys_held = None  # a newer seat replaces one still waiting
        self.feed(seat, sender, t_wall)

    def _on_admitted(self, _node_id: str, _role: str) -> None:
        self._check_keys(time.monotonic())

    def _check_keys(self, now: float) -> None:
        """Release the seat waiting for certificates once they are all in (or its time is up:
        the machine then fails the round on the unknown peer); fetch again what missed."""
        held = self._keys_held
        if held is None:
            return
        seat, sender, t_wall, until, peers = held
        missing = [p for p in peers if not self.rt.knows(p)]
        if missing and now < until:
            self.rt.ensure_keys(missing, timeout=0.0)  # restarts the fetches that are over
            return
        self._keys_held = None
        if missing:
            self.rt.log.warning("round %d: no certificate for %s", seat.round_id, missing[:5])
        self.feed(seat, sender, t_wall)

    def _on_positions(self, item: Item) -> None:
        """Positions of one of our routes' zones, verified as that zone's and only from a
        certified bridge: they may place us in another zone (see nodes.roles.handover)."""
        if self.placement is None or self.move_to is not None:
            return
        zone = item.key.split("/")[1] if item.key.count("/") == 2 else ""
        if zone not in self.placement.zones:
            self.rt.count("handover_zone", f"positions on {item.key}, not one of our routes")
            return
        body = self.rt.decode_bridge_report(item, "positions", zone)
        if body is None:
            return
        if not self.placement.follow(body, time.time()):
            self.rt.count("stale", f"positions of {zone} from bridge run {codec.show(body.get('run'))}: not fresh")
            return
        self.move_to = self.placement.observe(zone, body["epoch"], body["participants"])

    def _on_graph(self, item: Item) -> None:
        if self.radio is None:
            return
        fresh = self.rt.decode_fresh_bridge_report(item, "graph", self.graph_runs)
        if fresh is None:
            return
        body, new_run = fresh
        if new_run:
            self.radio.reset()  # a new bridge run: its epochs start again
        self.radio.add(body["epoch"], body["out"], body["members"])
        per = body.get("per", {})
        self.per_from = {
            v: rates[targets.index(self.me)] for v, rates in per.items()
            if self.me in (targets := body["out"].get(v, []))
        }  # fmt: skip
        held = self._held
        if held is not None and held[0].announce is not None and self.radio.knows(held[0].announce.epoch):
            self._held = None
            self._on_seat(held[0], held[1], held[2])

    def feed(self, message: Message, sender: str, t_wall: float) -> None:
        try:
            outputs = self.machine.handle(message, time.monotonic(), sender)
        except MpccsasError as exc:
            self.rt.reject(str(exc))
            return
        if isinstance(message, Nack):
            self.rt.traffic.add("resent", sum(isinstance(o, (Share, GroupKey)) for o in outputs))
        self.emit(outputs, t_wall)

    def emit(self, outputs: list[Output], t_wall: float) -> None:
        for o in outputs:
            if isinstance(o, Accepted):
                if self.transcript is not None:
                    self.transcript.write(o)
            elif isinstance(o, Advice):
                count, size = self.shares_put.pop(o.round_id, (0, 0))
                body = {"r": o.round_id, "speed": o.speed_kmh, "idx": o.grid_index, "t": t_wall,
                        "share_count": count, "share_bytes": size}  # fmt: skip
                if o.refines is not None:
                    body["refines"] = o.refines  # this advice supersedes that round's
                self._send_advice(o.round_id, body)
            elif isinstance(o, RoundFailed):
                self.rt.log.info("round %d failed: %s", o.round_id, o.reason)
            elif isinstance(o, Rejected):
                self.rt.reject(f"early share from {o.sender}: {o.reason}")
            elif isinstance(o, Refused):
                self.rt.count(f"policy_{o.reason}", f"round {o.round_id}: refused by this vehicle's policy")
            elif isinstance(o, Clipped):
                self.rt.counters.add("clipped_points", o.points)
            elif isinstance(o, MESSAGE_TYPES):
                sent = self.rt.send(o)
                if isinstance(o, Nack):
                    self.rt.traffic.add("nacks_sent")
                if isinstance(o, Share):
                    if len(self.shares_put) > 64:  # rounds that never completed
                        self.shares_put.clear()
                    count, size = self.shares_put.get(o.round_id, (0, 0))
                    self.shares_put[o.round_id] = (count + 1, size + sent)

    def _send_advice(self, round_id: int, body: dict[str, Any]) -> None:
        """Sealed to each driver of this car (never in plaintext: the speed says which grid
        position won, which a permuted round hides from the base station)."""
        for recipient in self.advice_to:
            if not self.rt.knows(recipient):
                # Asked for at start; never waited for on the round's path.
                self.rt.request_keys([recipient])
                self.rt.count("advice_undelivered", f"round {round_id}: no certificate for {recipient} yet")
                continue
            data = reports.seal_advice(self.rt.keyring, recipient, round_id, body)
            self.rt.publish(topics.advice(self.rt.zone, self.me, recipient), data)

    def on_tick(self) -> float:
        now = time.monotonic()
        self._check_keys(now)
        held = self._held
        if held is not None and now >= held[3]:
            self._held = None
            self.feed(held[0], held[1], held[2])  # the policy refuses it: graph_unknown
        self.emit(self.machine.tick(now), time.time())
        deadline = self.machine.deadline()
        wait = MAX_WAIT_S if deadline is None else min(max(deadline - now, 0.0) + 1e-3, MAX_WAIT_S)
        if self._keys_held is not None:
            wait = min(wait, KEY_RECHECK_S)  # a fetch that missed is started again
        return wait


def serve(args: argparse.Namespace, role: str, make_machine: MachineFactory,
          radio: Callable[[], RadioTruth] | None = None) -> int:  # fmt: skip
    """Run a participant node (vehicle or dummy) until SIGTERM/SIGINT. A vehicle with
    ``--route``s runs one zone after another, moving where the bridge's positions place it."""
    log = lifecycle.setup_logging(args.log_level, node=role)
    lifecycle.install_signal_handlers()

    def body() -> int:
        keys = load(args.key)
        if keys.role != role:
            raise ConfigError(f"--key: {args.key} is a {keys.role} key, not a {role} key")
        routes = getattr(args, "route", None) or []
        if not routes:
            _zone_session(args, role, keys, make_machine, radio, log)
            return 0
        by_zone = routes_by_zone([parse_route(r) for r in routes], args.zone)
        _corridor(args, keys, make_machine, radio, log, by_zone)
        return 0

    return lifecycle.run_node(body, log=log)


def _corridor(
    args: argparse.Namespace,
    keys: NodeKeys,
    make_machine: MachineFactory,
    radio: Callable[[], RadioTruth] | None,
    log: logging.Logger,
    routes: dict[str, Route],
) -> None:
    """One zone session after another, the same key throughout. Leaving a zone closes its
    session (our member token goes with it, and every subscription: nothing of that zone
    reaches us any more) and drops the zone's machine, its round included, before the next
    zone's session opens: a vehicle is in one zone's rounds at a time. Counters add up over the
    zones and are printed once, at the end."""
    placement = Placement(keys.identity.node_id, routes, args.zone)
    totals: dict[str, Counter[str]] = {"rejected": Counter(), "traffic": Counter()}
    known: dict[str, tuple[bytes, str]] = {}
    zone, first, handovers = args.zone, True, 0
    try:
        while True:
            route = routes[zone]
            zargs = argparse.Namespace(**{**vars(args), "zone": zone, "base_id": route.base_id,
                                          "connect": [route.endpoint]})  # fmt: skip
            node = _zone_session(zargs, "vehicle", keys, make_machine, radio, log, placement=placement,
                                 first=first, totals=totals, known=known)  # fmt: skip
            if node is None or node.move_to is None:
                return
            closed_at = time.time()
            handovers += 1
            lost = node.machine.phase not in (Phase.IDLE, Phase.DONE, Phase.ABORTED)
            lifecycle.event("handover", **{"from": zone, "to": node.move_to, "epoch": placement.epoch,
                                           "lost_round": lost, "round": node.machine.round_id,
                                           "t": closed_at})  # fmt: skip
            zone, first = node.move_to, False
    finally:
        lifecycle.event("stats", rejected=dict(totals["rejected"]), traffic=dict(totals["traffic"]),
                        handovers=handovers, zone=zone)  # fmt: skip


def _zone_session(
    args: argparse.Namespace,
    role: str,
    keys: NodeKeys,
    make_machine: MachineFactory,
    radio: Callable[[], RadioTruth] | None,
    log: logging.Logger,
    *,
    placement: Placement | None = None,
    first: bool = True,
    totals: dict[str, Counter[str]] | None = None,
    known: dict[str, tuple[bytes, str]] | None = None,
) -> ParticipantNode | None:
    """A session on ``args.connect`` in ``args.zone`` until a stop signal or, with a
    ``placement``, until the bridge's positions place us in another zone (returns the node).
    ``known``: certificates verified in earlier zones, taken in and then updated (only keys
    travel from zone to zone; rounds, masks and group keys stay with their zone's machine)."""
    config = zconfig.build_config(zconfig.options_from_args(args, mode="client"))
    node: ParticipantNode | None = None
    with lifecycle.open_session(config) as session:
        rt = NodeRuntime(session, args.zone, keys, log)
        if known is not None:
            rt.admit_known(known)
        advice_to = tuple(getattr(args, "advice_to", None) or ())
        truth = radio() if radio is not None else None
        node = ParticipantNode(rt, make_machine(rt, args, truth), args.base_id, advice_to)
        if args.transcript is not None:
            node.transcript = Transcript(args.transcript)
            node.machine.transcript = True
        # No broadcast subscription: the base station's frames for us (our seat, which
        # carries the announce, and our copy of the outcome) come MAC'd on our seat key.
        rt.subscribe(topics.share(args.zone, node.me), "share")
        rt.subscribe(topics.groupkey(args.zone, node.me), "groupkey")
        rt.subscribe(topics.nack(args.zone, node.me), "nack")
        rt.subscribe(topics.seat(args.zone, node.me), "seat")
        # Only the base station puts on our seat key: nobody else's seat frame is worth parking
        # (its key is asked for below; a seat that beats it waits for it).
        rt.only_from("seat", lambda _key, sender: sender == args.base_id)
        node.v2v_loss = args.v2v_loss
        if truth is not None:
            node.radio = truth
            rt.subscribe(topics.graph(args.zone), "graph")
        if placement is not None:
            node.placement = placement
            for zone in sorted(placement.zones):
                rt.subscribe(topics.positions(zone), "positions")
                if zone != args.zone:
                    # Our advice of a round in the zone we just left may reach its observers
                    # after we did: they can still fetch our certificate there.
                    rt.serve_certificate(zone)
            rt.request_keys(["bridge"])  # whose positions move us; any certified bridge's count
        rt.serve_certificate()
        rt.request_keys([args.base_id])
        # The drivers' keys before the check-in: a forked vehicle is a member within a
        # fraction of a second, and its first advice must not find the key still missing.
        missing = rt.ensure_keys(advice_to, timeout=DRIVER_KEYS_S)
        if missing:
            log.warning("no certificate yet for %s; asking again in the background", missing)
            rt.request_keys(missing)
        if role == "vehicle":
            # After the certificate queryable: whoever sees the token can fetch our key.
            rt.declare_member_token(args.base_id)
        if first:
            lifecycle.ready(role, id=node.me, zone=args.zone)
        else:
            # In the new zone, token declared: ``t`` against the handover's (the old session closed).
            lifecycle.event("zone", zone=args.zone, base=args.base_id, t=time.time())
        try:
            run_loop(rt, node.on_item, node.on_tick, until=lambda: node is not None and node.move_to is not None,
                     stats=totals is None)  # fmt: skip
        finally:
            if totals is not None:
                totals["rejected"].update(rt.rejected)
                totals["traffic"].update(rt.traffic.snapshot())
            if known is not None:
                known.update(rt.known_certificates())
    return node


def _clock_ms() -> int:
    return time.time_ns() // 1_000_000


def run(args: argparse.Namespace) -> int:
    model = resolve_model(args.model)
    zone = load_zone(args.config, args.zone) if args.config is not None else None
    if args.route:  # every zone a corridor vehicle may reach: checked before it starts
        if args.config is None:
            raise ConfigError("--route: a corridor vehicle needs --config (each zone's [round] and [policy])")
        for route in routes_by_zone([parse_route(r) for r in args.route], args.zone).values():
            try:
                load_zone(args.config, route.zone)
            except ConfigError as exc:
                raise ConfigError(f"--route {route.zone}: {exc}") from None
    me = load(args.key).identity.node_id

    def make(rt: NodeRuntime, a: argparse.Namespace, truth: RadioTruth | None) -> ParticipantMachine:
        # Shares must come from a CSPRNG: os.urandom, not a seeded Generator.
        draw = bytes_source(os.urandom)
        here = load_zone(a.config, a.zone) if a.config is not None else None
        if truth is not None and here is not None:
            truth.follow(here.graph, here.policy)  # the zone's public rule decides the seat, not the base
        check = truth.check if truth is not None else (graph_check(here.graph, me) if here is not None else None)
        # Every id a seat names is checked against the certificates this node verified itself.
        roles = rt.roles.get
        policy = Policy(role_of=roles) if here is None else here.vehicle_policy(check, roles)
        # The wall clock as a hint: round ids are the base's clock in ms, and a machine with no
        # announce yet (a restart, every corridor zone) must not take a replayed old round.
        return VehicleMachine(me, a.base_id, model, rt.keyring, draw, policy=policy, clock_ms=_clock_ms)

    # The bridge topology's truth is the bridge's signed radio graph, a fresh one in every zone
    # (a zone's graph says nothing about the next); the vehicle's id is its key's.
    bridge_topology = zone is not None and zone.graph.topology == "bridge"
    return serve(args, "vehicle", make, (lambda: RadioTruth(me)) if bridge_topology else None)
