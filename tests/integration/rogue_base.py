"""A base station that cheats, as a real process: ``python -m tests.integration.rogue_base ...``.

It holds the zone's genuine base key (so every announce it signs verifies), waits for the
vehicles' member tokens, then announces, one after the other, the rounds a curious base would
use to read curves: a one-member round under the public mask a=1, b=0; a downgrade from the
zone's group mask to affine; a graph in which every member's only out-neighbour is the dummy;
a 2-point grid; a probing cost_bound; a vertex (mpccsas/vertex.py) the zone does not use; an
edited graph; and made-up rosters: the base as a member's out-neighbour, in-neighbour or
leader, a member that hears no one, a leader's list with the base added, a member count the
roster does not have, the dummy seated as a member. After each it listens for a while on
``share/*`` and ``aggregate`` and counts what the vehicles sent for that round. Last comes one
honest announce (the control: the vehicles must take part in it, or the test proves nothing);
it decides that round and sends each member its outcome with a vertex offset the announce did not
call for, then the genuine one, and notes whose advice (the vehicles run with ``--advice-to base``)
came after each.

Prints ``READY`` when the vehicles are in, then one ``EVENT {"event": "attack", "name": ...,
"round": ..., "shares": n, "aggregates": n}`` per announce and one ``EVENT {"event": "result",
"round": ..., "offset_advised": [ids], "genuine_advised": [ids]}``.
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import json
import os
import queue
import sys
import time
from pathlib import Path
from typing import Any

import zenoh

from mpccsas import basestation, codec, roster
from mpccsas.auth import Keyring
from mpccsas.basestation import BaseStationMachine
from mpccsas.errors import MpccsasError
from mpccsas.graph import Digraph
from mpccsas.messages import Announce, MaskMode, Result, Seat
from nodes.net import keys as keyfiles
from nodes.net import lifecycle, reports, topics, zconfig
from nodes.net.zone_config import load as load_zone
from nodes.roles.topology import build_graph, graph_hint, round_members_for

LISTEN_S = 1.5
RESULT_LISTEN_S = 0.5
"""How long each outcome of the control round is given: both within the zone's 2 s deadline."""


Round = tuple[Announce, list[Seat]]
"""An announce and the seats that go with it."""


def _emit(event: str, **fields: Any) -> None:
    sys.stdout.write("EVENT " + json.dumps({"event": event, **fields}, sort_keys=True) + "\n")
    sys.stdout.flush()


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m tests.integration.rogue_base")
    p.add_argument("--connect", required=True)
    p.add_argument("--config", type=Path, required=True)
    p.add_argument("--key", type=Path, required=True)
    p.add_argument("--vehicles", type=int, required=True)
    p.add_argument("--bridge-key", type=Path, default=None,
                   help="a bridge zone: also publish the road's signed radio graph (an honest bridge) and "
                        "run the attacks a base could make on it")  # fmt: skip
    args = p.parse_args(argv)
    zone = load_zone(args.config)
    keys = keyfiles.load(args.key)
    lifecycle.install_signal_handlers()
    inbox: queue.SimpleQueue[tuple[str, bytes]] = queue.SimpleQueue()
    tokens: queue.SimpleQueue[str] = queue.SimpleQueue()
    members: set[str] = set()
    with lifecycle.open_session(zconfig.build_config(zconfig.client_options([args.connect]))) as session:
        z = zone.zone
        cert = keys.cert
        dummy_cert = keyfiles.load(args.key.parent / "dummy.key").cert
        held = [
            session.declare_queryable(topics.cert(z, "base"), lambda q: q.reply(q.key_expr, cert)),
            # the dummy's genuine certificate: a member checks that its declared sink is the dummy
            session.declare_queryable(topics.cert(z, "dummy"), lambda q: q.reply(q.key_expr, dummy_cert)),
            session.declare_subscriber(f"mpccsas/{z}/share/*", lambda s: inbox.put(("share", s.payload.to_bytes()))),
            session.declare_subscriber(topics.aggregate(z), lambda s: inbox.put(("aggregate", s.payload.to_bytes()))),
            session.declare_subscriber(
                topics.advice(z, "*", "base"), lambda s: inbox.put(("advice", s.payload.to_bytes()))
            ),
            session.liveliness().declare_subscriber(
                topics.member(z), lambda s: tokens.put(topics.last_chunk(str(s.key_expr))), history=True
            ),
        ]
        deadline = time.monotonic() + 60.0
        while len(members) < args.vehicles:
            members.add(tokens.get(timeout=max(deadline - time.monotonic(), 0.01)))
        ids = sorted(members)
        lifecycle.ready("rogue-base", members=ids)
        # A base station knows every member's public key (a real one from the certificates it
        # fetches; this test process reads it from the provisioned key files, the same key):
        # it MACs each seat for its member.
        ring = Keyring(keys.identity, _directory(keys, args.key.parent, ids), z)
        machine = BaseStationMachine("base", zone.round, dummy_id="dummy", first_round=time.time_ns() // 1_000_000)

        def announce(names: list[str], graph: Digraph) -> Round:
            out = machine.start_round(names, graph, time.monotonic())
            (a,) = [m for m in out if isinstance(m, Announce)]
            return a, [m for m in out if isinstance(m, Seat)]

        def forge(order: list[str], out: dict[str, tuple[str, ...]], dummy: str | None = None,
                  members: tuple[str, ...] | None = None, **changes: Any) -> Round:  # fmt: skip
            """A roster in the order the cheat likes (the base, the dummy, anyone anywhere), every
            seat proving itself against it; ``members``: the leader's list, if not the roster."""
            template = announce(ids, honest_graph)[0]
            root, made = basestation.seats(
                tuple(order), out, dummy, template.round_id, template.mask is not MaskMode.AFFINE
            )
            listed = members if members is not None else tuple(order)
            a = dataclasses.replace(
                template, roster=root, n_members=len(order), n_contributors=len(order) + (dummy is not None),
                dummy=dummy, leader=order[0], members_digest=roster.members_digest(listed), **changes,
            )  # fmt: skip
            made = [dataclasses.replace(s, members=listed) if s.members else s for s in made]
            return a, [dataclasses.replace(s, announce=a) for s in made if s.node in members_of]

        def cheat(r: Round, **changes: Any) -> Round:
            """The same roster (so the seats still prove themselves), other terms, in the
            broadcast and in every seat (which carries the announce its member takes)."""
            a = dataclasses.replace(r[0], **changes)
            return a, [dataclasses.replace(seat, announce=a) for seat in r[1]]

        members_of = set(ids)
        if args.bridge_key is not None:
            bridge_attacks(session, held, ring, machine, zone, keyfiles.load(args.bridge_key), ids, inbox)
            del held
            return 0
        honest_graph = build_graph(ids, zone.graph, machine.next_round_id, None)
        x, y, w = ids[0], ids[1], ids[2]
        attacks: list[tuple[str, Round]] = []
        lone = announce(ids[:1], Digraph.from_edges(ids[:1], {}))
        attacks.append(("one member, public mask 1x+0",
                        cheat(lone, mask=MaskMode.AFFINE, affine_a=1.0, affine_b=0.0)))  # fmt: skip
        honest = announce(ids, honest_graph)
        attacks.append(("mask downgrade", cheat(honest, mask=MaskMode.AFFINE, affine_a=1.0, affine_b=0.0)))
        attacks.append(("every member shares only with the dummy",
                        announce(ids, Digraph.from_edges(ids, {v: [] for v in ids}))))  # fmt: skip
        probe = announce(ids, build_graph(ids, zone.graph, machine.next_round_id, None))
        attacks.append(("2-point grid", cheat(probe, grid_m=2, grid_lo_kmh=70.0, grid_hi_kmh=71.0)))
        probe = announce(ids, build_graph(ids, zone.graph, machine.next_round_id, None))
        attacks.append(("cost_bound probe", cheat(probe, cost_bound=512.0)))
        probe = announce(ids, build_graph(ids, zone.graph, machine.next_round_id, None))
        # one ratio of the summed curve more to the members, in a zone that does not use it
        attacks.append(("a vertex the zone does not use", cheat(probe, mask=MaskMode.GROUP, vertex=True)))
        edited = {v: [ids[i - 1]] for i, v in enumerate(ids)}  # the ring reversed: no member's configured edge
        attacks.append(("graph edit", announce(ids, Digraph.from_edges(ids, edited))))
        # Made-up rosters (the attacks): the base or the dummy seated as a member, a member
        # that hears no one, a leader's list with one id more, a member count the roster does not have.
        attacks.append(("the base as out-neighbour", forge(["base", y, x], {"base": (y,), y: (x,), x: ("base",)})))
        attacks.append(("the base as in-neighbour", forge([x, y, "base"], {x: (y,), y: ("base",), "base": (x,)})))
        attacks.append(("the base as leader", forge(["base", x, y], {"base": (x,), x: (y,), y: ("base",)})))
        attacks.append(("emptied in-neighbours", forge([x, y, w], {x: (y,), y: (w,), w: (y,)})))
        attacks.append(("an extended member list",
                        forge([x, y, w], {x: (y,), y: (w,), w: (x,)}, members=(x, y, w, "base"))))  # fmt: skip
        attacks.append(("a false n_members", cheat(forge([x, y, w], {x: (y,), y: (w,), w: (x,)}),
                                                   n_members=6, n_contributors=6)))  # fmt: skip
        attacks.append(("an undeclared dummy", forge(sorted([x, y, "dummy"]), ring_of(sorted([x, y, "dummy"])))))
        attacks.append(("honest control", announce(ids, build_graph(ids, zone.graph, machine.next_round_id, None))))
        # Whose seat each made-up roster is aimed at (the others in it may see a seat that holds,
        # and wait for a key or a share that never comes); every seated vehicle, for the rest.
        victims = {
            "the base as out-neighbour": [x], "the base as in-neighbour": [x], "the base as leader": [x, y],
            "emptied in-neighbours": [x], "an extended member list": [x], "a false n_members": [x, y, w],
            "an undeclared dummy": [x, y],
        }  # fmt: skip
        aggregates = run_attacks(session, ring, z, attacks, victims, inbox, ids)
        # The control round decided, then its outcome sent twice on every member's seat key, MAC'd
        # for it: first with a vertex offset its announce did not call for (mpccsas/vertex.py: it
        # would move the advice half a step), then as decided. Only the second may be adopted.
        result = _decide(machine, ring, aggregates)
        advised = {}
        for label, outcome in (("offset", dataclasses.replace(result, offset=0.25)), ("genuine", result)):
            for vid in ids:
                session.put(topics.seat(z, vid), ring.pack_for(outcome, vid),
                            congestion_control=zenoh.CongestionControl.BLOCK)  # fmt: skip
            advised[label] = _advice_for(inbox, ring, result.round_id, RESULT_LISTEN_S)
        _emit("result", round=result.round_id, offset_advised=advised["offset"], genuine_advised=advised["genuine"])
        del held
    return 0


def run_attacks(
    session: zenoh.Session, ring: Keyring, z: str, attacks: list[tuple[str, Round]], victims: dict[str, list[str]],
    inbox: queue.SimpleQueue[tuple[str, bytes]], ids: list[str],
) -> list[bytes]:  # fmt: skip
    """Put each round's announce and seats, count the shares and aggregates it draws, emit one
    ``attack`` event each; the aggregates of the last (the honest control)."""
    members_of = set(ids)
    aggregates: list[bytes] = []
    for name, (a, seats) in attacks:
        session.put(topics.announce(z), ring.pack(a), congestion_control=zenoh.CongestionControl.BLOCK)
        for seat in seats:
            session.put(topics.seat(z, seat.node), ring.pack(seat), congestion_control=zenoh.CongestionControl.BLOCK)
        counts = {"share": 0, "aggregate": 0}
        aggregates = []
        until = time.monotonic() + LISTEN_S
        while (left := until - time.monotonic()) > 0:
            try:
                kind, data = inbox.get(timeout=left)
            except queue.Empty:
                break
            if kind == "aggregate":
                counts["aggregate"] += 1
                aggregates.append(data)
                if len(aggregates) == len(ids):
                    break  # only the control gets them all: its result must beat the deadline
                continue
            if kind == "advice":
                continue
            try:
                _, message = codec.decode_message(data)
            except MpccsasError:
                continue
            if getattr(message, "round_id", None) == a.round_id:
                counts["share"] += 1
        _emit("attack", name=name, round=a.round_id, shares=counts["share"], aggregates=counts["aggregate"],
              victims=victims.get(name, sorted(s.node for s in seats if s.node in members_of)))  # fmt: skip
    return aggregates


def bridge_attacks(
    session: zenoh.Session, held: list[Any], ring: Keyring, machine: BaseStationMachine, zone: Any,
    bridge: keyfiles.NodeKeys, ids: list[str], inbox: queue.SimpleQueue[tuple[str, bytes]],
) -> None:  # fmt: skip
    """A bridge zone: the vehicles stand on a line, each reaching the two ahead and behind. The
    honest bridge signs three epochs of that road; the base then cuts a closed group from it
    (declared, and not), announces on the oldest epoch, and last runs an honest control."""
    z = zone.zone
    road = {v: [u for j, u in enumerate(ids) if u != v and abs(i - j) <= 2] for i, v in enumerate(ids)}
    run = os.urandom(8).hex()
    latest: list[bytes] = []

    def publish(epoch: int) -> None:
        body = {"epoch": epoch, "t": float(epoch), "members": ids, "out": road, "run": run, "ts": time.time()}
        data = reports.pack(bridge.identity, "graph", z, body)
        latest[:] = [data]
        session.put(topics.graph(z), data, congestion_control=zenoh.CongestionControl.BLOCK)

    held.append(session.declare_queryable(topics.cert(z, bridge.identity.node_id),
                                          lambda q: q.reply(q.key_expr, bridge.cert)))  # fmt: skip
    held.append(session.declare_queryable(topics.graph(z), lambda q: [q.reply(q.key_expr, d) for d in latest]))
    epoch = 100

    def rule(members: list[str], e: int) -> tuple[list[str], Digraph]:
        return round_members_for(members, zone.graph, zone.policy, graph_hint(zone.graph, 0, e), road)

    def bridge_round(members: list[str], e: int, left_out: list[str]) -> Round:
        names, graph = rule(members, e)
        out = machine.start_round(names, graph, time.monotonic(), epoch=e, left_out=left_out)
        (a,) = [m for m in out if isinstance(m, Announce)]
        return a, [m for m in out if isinstance(m, Seat)]

    publish(epoch)
    group = ids[1:4]
    attacks: list[tuple[str, Round]] = [
        ("a closed group cut from the road", bridge_round(group, epoch, [v for v in ids if v not in group])),
        ("a group cut without saying so", bridge_round(ids[:4], epoch, [])),
    ]
    run_attacks(session, ring, z, attacks, {}, inbox, ids)
    publish(epoch + 1)
    publish(epoch + 2)
    attacks = [
        ("a stale epoch", bridge_round(ids, epoch, [])),
        ("honest control", bridge_round(ids, epoch + 2, [])),
    ]
    run_attacks(session, ring, z, attacks, {}, inbox, ids)


def ring_of(order: list[str]) -> dict[str, tuple[str, ...]]:
    return {v: (order[(i + 1) % len(order)],) for i, v in enumerate(order)}


def _decide(machine: BaseStationMachine, ring: Keyring, aggregates: list[bytes]) -> Result:
    """The current round's result from the aggregates it got (the control's: every member's)."""
    for data in aggregates:
        with contextlib.suppress(MpccsasError):  # a repeat, or one of an earlier round
            sender, message = ring.unpack(data)
            for out in machine.handle(message, time.monotonic(), sender):
                if isinstance(out, Result):
                    return out
    raise SystemExit("the control round did not decide: its aggregates were not all in")


def _advice_for(inbox: queue.SimpleQueue[tuple[str, bytes]], ring: Keyring, round_id: int, wait: float) -> list[str]:
    """The members whose advice for ``round_id`` (sealed to us, the base id) came within ``wait`` s."""
    who: set[str] = set()
    until = time.monotonic() + wait
    while (left := until - time.monotonic()) > 0:
        try:
            kind, data = inbox.get(timeout=left)
        except queue.Empty:
            break
        if kind == "advice":
            with contextlib.suppress(MpccsasError):
                sender, body = reports.open_advice(ring, data)
                if body["r"] == round_id:
                    who.add(sender)
    return sorted(who)


def _directory(keys: keyfiles.NodeKeys, folder: Path, ids: list[str]) -> Any:
    from mpccsas.auth import KeyDirectory

    directory = KeyDirectory()
    directory.add(keys.identity.node_id, keys.identity.public_key)
    for vid in [*ids, "dummy"]:  # the dummy is seated where a member needs an out-neighbour
        directory.add(vid, keyfiles.load(folder / f"{vid}.key").identity.public_key)
    return directory


if __name__ == "__main__":
    sys.exit(main())
