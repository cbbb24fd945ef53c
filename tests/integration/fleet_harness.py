"""Drive a real fleet from a child process, and attack one; helpers for the tests that read them.

The test process never opens a zenoh session (it could hang at exit, and a fork after opening
one hangs the child). Everything that speaks zenoh runs here, as a child:

- ``python -m tests.integration.fleet_harness drive ...`` starts a :class:`nodes.launch.fleet.Fleet`
  (base station, dummy, one process per vehicle) against a router, observes it with
  :class:`nodes.roles.observer.Observer`, runs a scenario (kill a vehicle, add one, or run the
  injector below) and stops the fleet in a ``finally``. It prints one ``EVENT {json}`` line per
  thing the tests check: every child it spawned (so a test can check, and clean up, each process
  group), every finished round, the scenario's action, and how every child ended.
- ``python -m tests.integration.fleet_harness inject ...`` is a hostile zenoh client: it watches
  one genuine round, then publishes garbage, truncated frames, stale replays, frames signed with
  forged keys and frames from a node whose certificate is not signed by the fleet CA at the
  nodes' keys, holds member liveliness tokens for ids without a vehicle certificate, and
  reports what it sent (with which nodes must reject each payload).

The helpers at the top (event parsing, process scans) are for the test process and use no zenoh.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import signal
import sys
import time
from collections.abc import Callable, Sequence
from dataclasses import replace
from pathlib import Path
from typing import TYPE_CHECKING, Any

from mpccsas.emissions import get_model
from mpccsas.grid import SpeedGrid
from mpccsas.optimum import grid_optimum
from tests.integration.procs import EVENT_PREFIX, Proc, python_argv

if TYPE_CHECKING:
    from nodes.launch.fleet import Fleet
    from nodes.launch.procs import Proc as NodeProc
    from nodes.roles.observer import Observer

MODULE = "tests.integration.fleet_harness"
BASE_ID = "base"
DUMMY_ID = "dummy"
ROGUE_ID = "mallory"
"""Id the injector certifies with its own CA (not the fleet's): must never be admitted."""
GHOST_ID = "ghost"
"""Id the injector holds a member token for without any certificate: must never be admitted."""
TOKEN_IDS = (ROGUE_ID, GHOST_ID, DUMMY_ID, BASE_ID)
"""Member tokens the injector holds: none may be admitted (the last two have certificates, but
not vehicle ones: a round with either as a member could never complete)."""
SPEED_TOLERANCE_KMH = 1e-6
"""fleet.json rounds advised speeds to 9 decimals; the oracle is exact."""

# Which nodes must reject a payload, by the topic it was put on (see ``expected_rejections``).
TARGET_BASE, TARGET_VICTIM, TARGET_PARTICIPANTS, TARGET_OBSERVER = "base", "victim", "participants", "observer"


# ------------------------------------------------------------------------------- test side


def driver_argv(endpoint: str, config: Path, out: Path, scenario: str, *extra: str) -> list[str]:
    """argv of a fleet driver child (see :func:`_drive_parser` for the options)."""
    return python_argv(MODULE, "drive", "--connect", endpoint, "--config", str(config), "--out", str(out),
                       "--scenario", scenario, *extra)  # fmt: skip


def events(proc: Proc, event: str | None = None) -> list[dict[str, Any]]:
    """The ``EVENT`` records a child printed so far, optionally only those of one kind."""
    out = []
    for line in proc.stdout_lines():
        if line.startswith(EVENT_PREFIX):
            record = json.loads(line[len(EVENT_PREFIX) :])
            if event is None or record.get("event") == event:
                out.append(record)
    return out


def one_event(proc: Proc, event: str) -> dict[str, Any]:
    """The single ``EVENT`` of kind ``event``; AssertionError (with the list) if not exactly one."""
    found = events(proc, event)
    assert len(found) == 1, f"expected one {event!r} event, got {found}"
    return found[0]


def _stat_fields(pid_dir: Path) -> list[str] | None:
    try:
        stat = (pid_dir / "stat").read_text()
    except OSError:  # exited while we looked
        return None
    # Fields after "pid (comm)": state ppid pgrp ...; comm may hold spaces and parentheses.
    return stat[stat.rindex(")") + 2 :].split()


def live_group_members(pgid: int) -> list[int]:
    """Pids of the running (not zombie) processes whose process group is ``pgid`` (Linux /proc)."""
    members = []
    for entry in Path("/proc").iterdir():
        if entry.name.isdigit():
            fields = _stat_fields(entry)
            if fields is not None and int(fields[2]) == pgid and fields[0] != "Z":
                members.append(int(entry.name))
    return members


def live_pids_mentioning(text: str) -> list[int]:
    """Pids of running (not zombie) processes with ``text`` in one of their arguments.

    Every child of a fleet gets ``--key <out>/keys/<id>.key``, so the fleet's output folder
    finds all of them, even those of a launcher whose pids we never saw.
    """
    found = []
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit() or int(entry.name) == os.getpid():
            continue
        try:
            args = (entry / "cmdline").read_bytes().split(b"\0")
        except OSError:
            continue
        fields = _stat_fields(entry)
        if fields is not None and fields[0] != "Z" and any(text.encode() in a for a in args):
            found.append(int(entry.name))
    return found


def kill_groups(pgids: Sequence[int]) -> None:
    """SIGKILL whatever is left of these process groups (teardown of last resort)."""
    for pgid in pgids:
        with contextlib.suppress(ProcessLookupError, PermissionError):
            os.killpg(pgid, signal.SIGKILL)


def kill_pids(pids: Sequence[int]) -> None:
    """SIGKILL these processes (teardown of last resort)."""
    for pid in pids:
        with contextlib.suppress(ProcessLookupError, PermissionError):
            os.kill(pid, signal.SIGKILL)


def oracle_kmh(members: Sequence[str], models: dict[str, str], grid: SpeedGrid) -> float:
    """The grid optimum of exactly ``members`` (id -> model name in ``models``), computed here."""
    return grid_optimum([get_model(models[m]) for m in members], grid)[1]


def expected_rejections(sent: Sequence[dict[str, Any]], victim: str, participants: Sequence[str]) -> dict[str, int]:
    """Node (log name) -> how many of the injector's payloads it must reject."""
    counts = {name: 0 for name in (BASE_ID, *participants)}
    for payload in sent:
        target = payload["target"]
        if target == TARGET_BASE:
            counts[BASE_ID] += 1
        elif target == TARGET_VICTIM:
            counts[victim] += 1
        elif target == TARGET_PARTICIPANTS:
            for name in participants:
                counts[name] += 1
    return counts


# ------------------------------------------------------------------------------- child side


def _emit(event: str, **fields: Any) -> None:
    sys.stdout.write(EVENT_PREFIX + json.dumps({"event": event, **fields}, sort_keys=True) + "\n")
    sys.stdout.flush()


def _drive(args: argparse.Namespace) -> int:
    from nodes.launch import fleet as fleet_mod
    from nodes.launch.procs import spawn
    from nodes.net import lifecycle, zconfig
    from nodes.net.runtime import NodeRuntime
    from nodes.net.zone_config import load as load_zone
    from nodes.roles.observer import Observer

    class ReportingFleet(fleet_mod.Fleet):
        """A Fleet that reports every child as it spawns it, so tests know every process group."""

        def _spawn(self, name: str, argv: list[str], log: str | None = None) -> NodeProc:
            proc = super()._spawn(name, argv, log)
            _emit("spawned", name=name, pid=proc.pid)
            return proc

    log = lifecycle.setup_logging("INFO", node="fleet-driver")
    zone = load_zone(args.config)
    vehicles = zone.vehicle_ids()
    fleet = ReportingFleet(zone, args.config, list(args.connect), args.out, args.period)
    lifecycle.install_signal_handlers()
    extra: list[NodeProc] = []
    try:
        with lifecycle.open_session(zconfig.build_config(zconfig.client_options(args.connect))) as session:
            rt = NodeRuntime(session, zone.zone, fleet.observer_keys(), log)
            # Sniffing: the kill is timed on the announces, and the injector's garbage is counted.
            observer = Observer(rt, fleet_mod.BASE_ID, sniff=True)
            fleet.start_services(min_members=len(vehicles))
            fleet.start_vehicles(vehicles)
            lifecycle.ready("fleet-driver", vehicles=[v for v, _ in vehicles])
            rounds = _Rounds(fleet, observer, time.monotonic() + args.timeout)
            rounds.wait_for(lambda: rounds.ok_after(0) >= args.before, f"{args.before} ok rounds")
            if args.scenario == "kill":
                # Kill as soon as a round is announced, so it is most likely in progress.
                announced = rounds.wait_for_announce()
                fleet.kill_vehicle(args.kill)
                _emit("action", action="kill", id=args.kill, round=announced, code=fleet.procs[args.kill].returncode)
                rounds.wait_for(lambda: rounds.ok_after(announced) >= args.after, f"{args.after} ok rounds after kill")
            elif args.scenario == "restart-base":
                before = rounds.last_reported()
                fleet.restart(BASE_ID)
                _emit("action", action="restart-base", round=before)
                rounds.wait_for(lambda: rounds.ok_after(before) >= args.after, f"{args.after} ok rounds after restart")
            elif args.scenario == "add":
                new_id, model = args.add.split(":", 1)
                before_start = rounds.last_reported()  # announced before the new process existed
                fleet.add_vehicle(new_id, model)
                _emit("action", action="add", id=new_id, model=model, round=before_start)
                rounds.wait_for(lambda: rounds.ok_with(new_id) >= args.after, f"{args.after} ok rounds with {new_id}")
            else:  # inject
                argv = python_argv(MODULE, "inject", *[a for ep in args.connect for a in ("--connect", ep)],
                                   "--zone", zone.zone, "--victim", args.victim)  # fmt: skip
                injector = spawn(argv, "injector", stderr_path=fleet.logs / "injector.log")
                extra.append(injector)
                _emit("spawned", name="injector", pid=injector.pid)
                rounds.wait_for(lambda: injector.returncode is not None, "the injector to finish")
                injected = [r for r in _child_events(injector) if r["event"] == "injected"]
                last = rounds.last_reported()
                _emit("action", action="inject", code=injector.returncode, round=last,
                      report=injected[0] if injected else None)  # fmt: skip
                rounds.wait_for(lambda: rounds.ok_after(last) >= args.after, f"{args.after} ok rounds after injection")
            _emit("done", observer_rejected=dict(observer.rejected), final=rounds.final())
    except TimeoutError as exc:
        _emit("error", reason=str(exc))
        return 1
    finally:
        for proc in extra:
            proc.stop(timeout=5.0)
        fleet.stop()
        stopped = {p.name: {"code": p.returncode, "alive": p.group_alive()} for p in [*fleet.procs.values(), *extra]}
        _emit("stopped", procs=stopped)
    return 0


def _child_events(proc: NodeProc) -> list[dict[str, Any]]:
    proc.wait(10.0)
    return [json.loads(line[len(EVENT_PREFIX) :]) for line in proc.stdout_lines() if line.startswith(EVENT_PREFIX)]


class _Rounds:
    """Finished rounds as the launcher records them (fleet.json's records), printed as they end."""

    def __init__(self, fleet: Fleet, observer: Observer, deadline: float) -> None:
        self.fleet = fleet
        self.observer = observer
        self.deadline = deadline
        self.done: dict[int, dict[str, Any]] = {}

    def pump(self) -> None:
        from nodes.launch.fleet import record_finished

        self.observer.poll(0.05)
        for record in record_finished(self.fleet, self.observer, self.done):
            _emit("round", **record)

    def wait_for(self, condition: Callable[[], bool], what: str) -> None:
        while not condition():
            if time.monotonic() > self.deadline:
                raise TimeoutError(f"timed out waiting for {what}")
            self.pump()

    def wait_for_announce(self) -> int:
        """Wait until a round is announced that has not ended yet; return its id.

        One item at a time: a whole round takes a few milliseconds, less than one ``pump``.
        """
        while time.monotonic() < self.deadline:
            item = self.observer.rt.next_item(0.05)
            if item is None:
                continue
            self.observer.handle(item)
            open_rounds = [r for r, v in self.observer.rounds.items() if v.report is None and v.messages["control"]]
            if open_rounds:
                return max(open_rounds)
        raise TimeoutError("timed out waiting for an announce")

    def ok_after(self, round_id: int) -> int:
        return sum(1 for r, rec in self.done.items() if r > round_id and rec["status"] == "ok")

    def ok_with(self, member: str) -> int:
        return sum(1 for rec in self.done.values() if rec["status"] == "ok" and member in rec["members"])

    def last_reported(self) -> int:
        """The newest round the base has reported (signed; a sniffed frame can name any round)."""
        return max((r for r, v in self.observer.rounds.items() if v.report is not None), default=0)

    def final(self) -> dict[str, Any]:
        """Every round's report status and all advice seen for it, up to now (late advice too)."""
        return {
            str(r): {"status": v.report["status"] if v.report else None, "members": v.members,
                     "adopted": {m: a["speed"] for m, a in v.advice.items()}}
            for r, v in sorted(self.observer.rounds.items())
        }  # fmt: skip


def _drive_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog=f"python -m {MODULE} drive")
    p.add_argument("--connect", action="append", required=True)
    p.add_argument("--config", type=Path, required=True)
    p.add_argument("--out", type=Path, required=True)
    p.add_argument("--scenario", choices=("kill", "add", "inject", "restart-base"), required=True)
    p.add_argument("--period", type=float, default=0.1)
    p.add_argument("--before", type=int, default=3, help="ok rounds before the action")
    p.add_argument("--after", type=int, default=5, help="ok rounds after the action")
    p.add_argument("--kill", default="R018-1", help="kill: the vehicle to SIGKILL")
    p.add_argument("--add", default="bimodal-1:bimodal", help="add: ID:MODEL of the vehicle to start")
    p.add_argument("--victim", default="R005-1", help="inject: the vehicle whose share key is attacked")
    p.add_argument("--timeout", type=float, default=90.0, help="give up (exit 1) after this many seconds")
    return p


# ------------------------------------------------------------------------------- injector


def _inject(args: argparse.Namespace) -> int:
    import msgpack
    import numpy as np
    import zenoh

    from mpccsas import certs, codec
    from mpccsas.auth import Identity, KeyDirectory, Keyring
    from mpccsas.binding import Binding
    from mpccsas.errors import MpccsasError
    from mpccsas.messages import Abort, Aggregate, Announce, Kind, Result, Seat, Share, Vector
    from nodes.net import lifecycle, reports, topics, zconfig

    zone, victim = args.zone, args.victim
    fake_ca = Identity.generate("fake-ca")
    rogue = Identity.generate(ROGUE_ID)
    rogue_cert = certs.issue(fake_ca, ROGUE_ID, "vehicle", rogue.public_key)
    fake_base = Identity.generate(BASE_ID)  # claims the base's id, with a key the CA never certified
    queries = [0]
    lifecycle.install_signal_handlers()
    config = zconfig.build_config(zconfig.client_options(args.connect))
    with lifecycle.open_session(config) as session:

        def on_query(query: zenoh.Query) -> None:
            queries[0] += 1
            query.reply(query.key_expr, rogue_cert)

        # Held in locals for the whole block: dropped ones are undeclared at once.
        _queryable = session.declare_queryable(topics.cert(zone, ROGUE_ID), on_query)
        sub = session.declare_subscriber(f"{topics.zone_root(zone)}/**", zenoh.handlers.FifoChannel(4096))
        _tokens = [session.liveliness().declare_token(topics.member(zone, i)) for i in TOKEN_IDS]
        lifecycle.ready("injector", zone=zone, victim=victim)

        # Watch until one round has been seen whole (announce, a share to the victim, an aggregate,
        # the result) and a later round has been announced: its frames become stale replays.
        seen: dict[int, dict[Kind, tuple[bytes, Any]]] = {}
        victim_seats: dict[int, Any] = {}
        victim_seat_frames: dict[int, bytes] = {}
        sent_payloads: set[bytes] = set()

        def frames() -> Any:
            for sample in sub:
                key, data = str(sample.key_expr), sample.payload.to_bytes()
                if data in sent_payloads:
                    continue
                if key not in (
                    topics.announce(zone),
                    topics.result(zone),
                    topics.aggregate(zone),
                    topics.share(zone, victim),
                    topics.seat(zone, victim),
                ):
                    continue
                try:
                    if key == topics.aggregate(zone):
                        # sealed to the base station: only its envelope is readable; it belongs
                        # to the latest announced round
                        codec.decode_envelope(data)
                        if seen:
                            seen[max(seen)][Kind.AGGREGATE] = (data, None)
                        continue
                    env, message = codec.decode_message(data)
                except MpccsasError:
                    continue
                if env.kind is Kind.SEAT:
                    victim_seats[message.round_id] = message  # its in-neighbours: whom to impersonate
                    victim_seat_frames[message.round_id] = data
                    continue
                seen.setdefault(message.round_id, {})[env.kind] = (data, message)
                yield message

        whole = {Kind.ANNOUNCE, Kind.SHARE, Kind.AGGREGATE, Kind.RESULT}
        old = new = -1
        for message in frames():
            if isinstance(message, Announce):
                done = [r for r, kinds in seen.items() if whole <= set(kinds) and r < message.round_id]
                if done:
                    old, new = max(done), message.round_id
                    break
        stale = seen[old]
        current: Announce = seen[new][Kind.ANNOUNCE][1]
        if new not in victim_seats:  # the victim's seat of the new round may trail its announce
            for _ in frames():
                if new in victim_seats:
                    break
        in_neighbour = victim_seats[new].ins[0]
        impostor = Identity.generate(in_neighbour)  # a real member's id, a key the CA never certified

        # The victim's real key, from its certificate, to seal to it.
        victim_key = b""
        for reply in session.get(topics.cert(zone, victim), timeout=5.0):
            if reply.ok is not None:
                victim_key = msgpack.unpackb(reply.ok.payload.to_bytes())["pk"]
        base_key = b""
        for reply in session.get(topics.cert(zone, BASE_ID), timeout=5.0):
            if reply.ok is not None:
                base_key = msgpack.unpackb(reply.ok.payload.to_bytes())["pk"]
        directory = KeyDirectory()
        directory.add(victim, victim_key)
        directory.add(BASE_ID, base_key)
        zeros = Vector.of(np.zeros(current.grid_m, dtype=np.uint64))

        ad = codec.announce_digest(current)

        def sealed_share(identity: Identity, round_id: int) -> bytes:
            ring = Keyring(identity, directory, zone)
            sealed = ring.seal(
                Binding("share", zone, round_id, identity.node_id, victim, ad), codec.encode_vector(zeros)
            )
            return ring.pack(Share(round_id, identity.node_id, victim, sealed))

        def signed(identity: Identity, message: Any) -> bytes:
            return Keyring(identity, directory, zone).pack(message)

        def macd(identity: Identity, message: Any) -> bytes:
            """Seats and a member's copy of an outcome are MAC'd for the victim alone."""
            ring = Keyring(identity, directory, zone)
            return ring.pack(message) if isinstance(message, Seat) else ring.pack_for(message, victim)

        share_key, agg_key = topics.share(zone, victim), topics.aggregate(zone)
        # A member takes the announce (in its seat) and the outcome from its own seat key.
        seat_key = topics.seat(zone, victim)
        stale_seat = victim_seat_frames[old]
        next_seat = replace(victim_seats[new], round_id=new + 1, announce=replace(current, round_id=new + 1))
        garbage = b"\x92\xc4\x03not\xa5a frame"  # valid msgpack ([bin, str]), not an envelope
        r = new
        payloads: list[tuple[str, str, str, bytes]] = [
            # (label, key, who must reject it, payload)
            ("share garbage", share_key, TARGET_VICTIM, garbage),
            ("aggregate garbage", agg_key, TARGET_BASE, b"\xff\x00\x13garbage"),
            ("seat garbage", seat_key, TARGET_VICTIM, garbage),
            ("result garbage", seat_key, TARGET_VICTIM, b"\xc1"),
            ("share truncated", share_key, TARGET_VICTIM, stale[Kind.SHARE][0][:-7]),
            ("aggregate truncated", agg_key, TARGET_BASE, stale[Kind.AGGREGATE][0][:-100]),
            ("seat truncated", seat_key, TARGET_VICTIM, stale_seat[: len(stale_seat) // 2]),
            ("result truncated", seat_key, TARGET_VICTIM, stale[Kind.RESULT][0][:-1]),
            ("share stale round", share_key, TARGET_VICTIM, stale[Kind.SHARE][0]),
            ("aggregate stale round", agg_key, TARGET_BASE, stale[Kind.AGGREGATE][0]),
            ("seat stale round", seat_key, TARGET_VICTIM, stale_seat),
            ("result stale round", seat_key, TARGET_VICTIM, stale[Kind.RESULT][0]),
            ("share forged key", share_key, TARGET_VICTIM, sealed_share(impostor, r)),
            # Far ahead, so it is refused at once. (One a round or two ahead is buffered until its
            # round and only then refused; see the test module for why the tests do not send one.)
            ("share forged key, far future round", share_key, TARGET_VICTIM, sealed_share(impostor, r + 100)),
            ("aggregate forged key", agg_key, TARGET_BASE,
             signed(impostor, Aggregate(r, in_neighbour, zeros, BASE_ID, ad))),
            ("seat forged key", seat_key, TARGET_VICTIM, macd(fake_base, next_seat)),
            ("result forged key", seat_key, TARGET_VICTIM, macd(fake_base, Result(r, (0,), ad))),
            ("result forged signature", seat_key, TARGET_VICTIM, signed(fake_base, Result(r, (0,), ad))),
            ("abort forged key", seat_key, TARGET_VICTIM, macd(fake_base, Abort(r, "forged"))),
            ("share from a key not in the CA", share_key, TARGET_VICTIM, sealed_share(rogue, r)),
            ("aggregate from a key not in the CA", agg_key, TARGET_BASE,
             signed(rogue, Aggregate(r, ROGUE_ID, zeros, BASE_ID, ad))),
            ("seat from a key not in the CA", seat_key, TARGET_VICTIM, macd(rogue, next_seat)),
            ("report forged key", topics.report(zone), TARGET_OBSERVER,
             reports.pack(fake_base, "report", zone,
                          {"r": r, "status": "ok", "members": [], "reason": "", "idx": 0, "epoch": 0})),
            ("advice forged key", topics.advice(zone, in_neighbour, "launcher"), TARGET_OBSERVER,
             msgpack.packb({"f": in_neighbour, "t": "launcher", "b": bytes(Keyring(impostor, directory, zone)
                           ._box(BASE_ID).encrypt(b"forged advice"))}, use_bin_type=True)),
        ]  # fmt: skip
        for _, key, _, data in payloads:
            sent_payloads.add(data)
            session.put(key, data, congestion_control=zenoh.CongestionControl.BLOCK)
        # Stay (serving the rogue certificate, holding the tokens) while the next rounds run, so
        # every node has handled what we sent, and fetched the rogue certificate, before we go.
        later: set[int] = set()
        for message in frames():
            # Three more rounds (counted: round ids follow the base's clock, not one another).
            if isinstance(message, Announce) and message.round_id > r:
                later.add(message.round_id)
                if len(later) >= 3:
                    break
        sent = [{"label": label, "key": key, "target": target} for label, key, target, _ in payloads]
        sent += [{"label": "member token without a vehicle certificate", "key": topics.member(zone, i),
                  "target": TARGET_BASE} for i in TOKEN_IDS]  # fmt: skip
        _emit("injected", replayed_round=old, round=r, in_neighbour=in_neighbour, cert_queries=queries[0], sent=sent)
    return 0


def _inject_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog=f"python -m {MODULE} inject")
    p.add_argument("--connect", action="append", required=True)
    p.add_argument("--zone", default="zone-0")
    p.add_argument("--victim", required=True, help="the vehicle whose share key is attacked")
    return p


def main(argv: Sequence[str] | None = None) -> int:
    from nodes.net.lifecycle import run_node, setup_logging

    args = list(sys.argv[1:] if argv is None else argv)
    commands = {"drive": (_drive_parser, _drive), "inject": (_inject_parser, _inject)}
    if not args or args[0] not in commands:
        print(f"usage: python -m {MODULE} drive|inject ...", file=sys.stderr)
        return 2
    make_parser, body = commands[args[0]]
    parsed = make_parser().parse_args(args[1:])
    log = setup_logging("INFO", node=args[0])
    return run_node(lambda: body(parsed), log=log)


if __name__ == "__main__":
    sys.exit(main())
