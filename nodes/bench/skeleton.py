"""The protocol-skeleton floor: a round's exact message pattern and frame sizes over the same
router, with no cryptography and no validation.

The bare floor (:mod:`nodes.bench.fanout`: one ping, N pongs) has two phases and two messages
per vehicle; a round has more. The skeleton is the honest floor for a round: everything the
round puts on the network, nothing it computes.

What it sends, and how the sizes are found (:func:`round_pattern`): one round of the zone is run
through :class:`mpccsas.fakelink.FakeLink` with the real role machines, the zone's round
parameters, the same member ids, base, dummy and observer ids, a round id of the same magnitude
(the base takes its ids from the clock in ms) and the graph the base station would announce
(:func:`nodes.roles.topology.round_members_for`, i.e. the config's topology and out-degree).
Every frame the real codec packs is noted: its kind, sender, recipient and length. The advice a
vehicle seals to its driver is sized with :func:`nodes.net.reports.seal_advice`. The skeleton
puts frames of exactly those lengths, one for one:

1. the coordinator (this process, in the base station's and the launcher's place) puts the
   announce on ``base/announce`` (for observers) and each contributor's seat, which carries the
   announce, on ``seat/<id>``;
2. each peer process (:mod:`nodes.bench.skeleton_peer`: one per vehicle, and the dummy, which
   the fleet always runs and which takes part only if the graph uses it) holding its seat (and,
   in a group-masked round, the leader's group key) puts the group keys it owes (the leader) and
   its shares on ``share/<recipient>``;
3. once it has its in-neighbours' shares it puts its aggregate on ``aggregate``;
4. when every aggregate is in, the coordinator puts the result on ``base/result`` (for
   observers) and each contributor's copy of it on ``seat/<id>``;
5. each vehicle puts its advice ack on ``advice/<id>/launcher``.

Keys, encoding and QoS are the real nodes' (nodes/net/topics.py; msgpack encoding, BLOCK
congestion control, the express flag of :data:`nodes.net.runtime.EXPRESS_ENV`), the peers are
forked from a pre-imported parent as the fleet's vehicles are (:class:`nodes.launch.starter.Starter`),
and receiving is a callback that only enqueues plus one loop, like the real nodes' inbox. Left
out: the base's round report to observers and certificate fetches (neither is on a round's
path once a fleet is warm); nacks (no loss). For a ``random-out`` topology the graph of one
round id is used for every round (the degrees and sizes are those of any round).

A round's time is measured as :mod:`nodes.bench.fleet` measures a real one
(:meth:`nodes.roles.observer.RoundView.adopted`): from the base station's wall clock just before
it puts the announce (``t_announce``) to the latest wall time at which a member's result frame
reached that member's zenoh callback (each advice ack carries it). ``decide`` stops when the
last aggregate reached the coordinator.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import logging
import queue
import sys
import tempfile
import time
from collections import Counter
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import zenoh

from mpccsas.basestation import BaseStationMachine
from mpccsas.errors import ConfigError
from mpccsas.fakelink import FakeLink, RoundOutcome, make_keyrings
from mpccsas.messages import Aggregate, Announce, GroupKey, MaskMode, Message, Result, Seat, Share, kind_of
from mpccsas.sharing import numpy_source
from mpccsas.vehicle import DummyMachine, ParticipantMachine, VehicleMachine
from nodes.bench import cpu
from nodes.bench.fanout import BenchError
from nodes.bench.fleet import stats_ms, zone_id, zone_toml
from nodes.bench.skeleton_peer import ACK, RESULT_MARK, SEAT_MARK, frame, seq_of
from nodes.launch.fleet import BASE_ID, DUMMY_ID, OBSERVER_ID
from nodes.launch.procs import Proc, ProcError, embedded_router
from nodes.launch.starter import Starter
from nodes.net import reports, topics, zconfig
from nodes.net.lifecycle import LOG_LEVELS, ExitCode, install_signal_handlers, open_session, run_node, setup_logging
from nodes.net.output import write_json
from nodes.net.runtime import EXPRESS_ENV, MSGPACK, express_from_env
from nodes.net.zone_config import ZoneConfig
from nodes.net.zone_config import load as load_zone
from nodes.roles.models import resolve_model
from nodes.roles.topology import graph_check, round_members_for

PEER_MODULE = "nodes.bench.skeleton_peer"
READY_TIMEOUT_S = 120.0
SEED = 2024

_log = logging.getLogger("mpccsas.nodes.bench.skeleton")


@dataclass(frozen=True, slots=True)
class PeerPlan:
    """One contributor's part of a round: what it puts (frame bytes) and what it waits for."""

    node: str
    seat_bytes: int
    shares: tuple[tuple[str, int], ...]
    gkeys: tuple[tuple[str, int], ...]
    wait_gkey: bool
    ins: int
    aggregate_bytes: int
    advice_bytes: int
    """0 for the dummy, which adopts no advice."""
    contributor: bool = True
    """False for a dummy the graph does not use: it only receives the broadcasts, as the fleet's
    dummy process does (seat, share and aggregate sizes 0)."""

    def to_json(self) -> dict[str, Any]:
        return {"seat_bytes": self.seat_bytes, "shares": [list(s) for s in self.shares],
                "gkeys": [list(g) for g in self.gkeys], "wait_gkey": self.wait_gkey, "ins": self.ins,
                "aggregate_bytes": self.aggregate_bytes, "advice_bytes": self.advice_bytes,
                "contributor": self.contributor}  # fmt: skip


@dataclass(frozen=True, slots=True)
class RoundPattern:
    """Every frame of one real round of a zone, by sender, as sizes."""

    zone: str
    round_id: int
    announce_bytes: int
    result_bytes: int
    """The signed broadcasts (for observers; the members take their own copies)."""
    result_copy_bytes: int
    """A member's MAC'd copy of the result, on its seat key."""
    members: tuple[str, ...]
    peers: tuple[PeerPlan, ...]
    """The members, then the dummy (a contributor only if the graph uses it)."""

    @property
    def contributors(self) -> tuple[PeerPlan, ...]:
        return tuple(p for p in self.peers if p.contributor)

    def bytes_by_kind(self) -> dict[str, int]:
        """Bytes members receive per round, by kind, as :class:`mpccsas.fakelink.FakeLink` counts
        them (``result``: the members' copies; the broadcasts, for observers, are not counted;
        ``advice``: the acks to the launcher)."""
        c = len(self.contributors)
        return {
            "seat": sum(p.seat_bytes for p in self.peers),
            "groupkey": sum(s for p in self.peers for _, s in p.gkeys),
            "share": sum(s for p in self.peers for _, s in p.shares),
            "aggregate": sum(p.aggregate_bytes for p in self.peers), "result": self.result_copy_bytes * c,
            "advice": sum(p.advice_bytes for p in self.peers),
        }  # fmt: skip

    def messages_by_kind(self) -> dict[str, int]:
        """Frames per round, by kind, counted as :meth:`bytes_by_kind`."""
        c = len(self.contributors)
        return {
            "seat": c, "groupkey": sum(len(p.gkeys) for p in self.peers),
            "share": sum(len(p.shares) for p in self.peers), "aggregate": c, "result": c,
            "advice": sum(1 for p in self.peers if p.advice_bytes),
        }  # fmt: skip

    def to_json(self) -> dict[str, Any]:
        return {"zone": self.zone, "round_id": self.round_id, "announce_bytes": self.announce_bytes,
                "result_bytes": self.result_bytes, "result_copy_bytes": self.result_copy_bytes,
                "members": list(self.members),
                "peers": {p.node: p.to_json() for p in self.peers}}  # fmt: skip


class _RecordingLink(FakeLink):
    """The fake link, noting every frame it carries: (sender, message, bytes packed)."""

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        super().__init__(*args, **kwargs)
        self.frames: list[tuple[str, Message, int]] = []

        self.copy_bytes = 0
        """A member's copy of the result (MAC'd for it: every member's is the same size)."""

    def _post(self, sender: str, message: Message, outcome: RoundOutcome) -> None:
        # Packed again here only for its length: signatures, MACs and seals have fixed sizes.
        self.frames.append((sender, message, len(self.keyrings[sender].pack(message))))
        if isinstance(message, Result):
            self.copy_bytes = len(self.keyrings[sender].pack_for(message, self.base.seated(message.round_id)[0]))
        super()._post(sender, message, outcome)


def round_pattern(zone: ZoneConfig, round_id: int) -> RoundPattern:
    """The frames of round ``round_id`` of ``zone``'s static fleet (see the module docstring).

    Raises:
        BenchError: the fake-link round did not complete with every member's advice.
        ConfigError: a model of the fleet is unknown.
    """
    fleet = [(vid, resolve_model(model)) for vid, model in zone.vehicle_ids()]
    ids = [v for v, _ in fleet]
    keyrings = make_keyrings([*ids, BASE_ID, DUMMY_ID, OBSERVER_ID], np.random.default_rng(SEED), zone=zone.zone)
    draw = numpy_source(np.random.default_rng(SEED))
    machines: dict[str, ParticipantMachine] = {}
    for v, model in fleet:
        policy = zone.vehicle_policy(graph_check(zone.graph, v))
        machines[v] = VehicleMachine(v, BASE_ID, model, keyrings[v], draw, policy=policy)
    machines[DUMMY_ID] = DummyMachine(DUMMY_ID, BASE_ID, keyrings[DUMMY_ID])
    base = BaseStationMachine(BASE_ID, zone.round, dummy_id=DUMMY_ID, first_round=round_id)
    link = _RecordingLink(base, keyrings, machines)
    members, graph = round_members_for(ids, zone.graph, zone.policy, round_id, None)
    if not members:
        raise BenchError(f"zone {zone.zone}: the policy leaves no round to run")
    outcome = link.run_round(members, graph)
    if outcome.decided is None or set(outcome.advice) != set(members) or outcome.rejected or outcome.refused:
        raise BenchError(f"zone {zone.zone}: the real round did not complete ({outcome.failed}, {outcome.refused})")
    return _pattern(zone, round_id, tuple(members), link.frames, outcome, keyrings, link.copy_bytes)


def _pattern(
    zone: ZoneConfig, round_id: int, members: tuple[str, ...], frames: list[tuple[str, Message, int]],
    outcome: RoundOutcome, keyrings: dict[str, Any], copy_bytes: int,
) -> RoundPattern:  # fmt: skip
    sizes: dict[str, int] = {}
    seats: dict[str, int] = {}
    aggregates: dict[str, int] = {}
    shares: dict[str, list[tuple[str, int]]] = {}
    gkeys: dict[str, list[tuple[str, int]]] = {}
    ins: Counter[str] = Counter()
    keyed: set[str] = set()
    for sender, message, size in frames:
        if isinstance(message, (Announce, Result)):
            sizes[kind_of(message).value] = size
        elif isinstance(message, Seat):
            seats[message.node] = size
        elif isinstance(message, Share):
            shares.setdefault(sender, []).append((message.recipient, size))
            ins[message.recipient] += 1
        elif isinstance(message, GroupKey):
            gkeys.setdefault(sender, []).append((message.recipient, size))
            keyed.add(message.recipient)
        elif isinstance(message, Aggregate):
            aggregates[sender] = size
        else:
            raise BenchError(f"unexpected {type(message).__name__} in a lossless round")
    group = zone.round.mask in (MaskMode.GROUP, MaskMode.GROUP_PERMUTED)
    peers = []
    for node in [*seats, *([] if DUMMY_ID in seats else [DUMMY_ID])]:  # roster order, then an idle dummy
        if node not in seats:
            peers.append(PeerPlan(node, 0, (), (), False, 0, 0, 0, contributor=False))
            continue
        advice = outcome.advice.get(node)
        advice_bytes = 0
        if advice is not None:
            put = shares.get(node, [])
            body = {"r": round_id, "speed": advice.speed_kmh, "idx": advice.grid_index, "t": time.time(),
                    "share_count": len(put), "share_bytes": sum(s for _, s in put)}  # fmt: skip
            advice_bytes = len(reports.seal_advice(keyrings[node], OBSERVER_ID, round_id, body))
        peers.append(PeerPlan(node, seats[node], tuple(shares.get(node, ())), tuple(gkeys.get(node, ())),
                              group and node in keyed, ins[node], aggregates[node], advice_bytes))  # fmt: skip
    return RoundPattern(zone.zone, round_id, sizes["announce"], sizes["result"], copy_bytes, members, tuple(peers))


# ---------------------------------------------------------------- the coordinator


class _Coordinator:
    """The base station's and the launcher's part, over an open session."""

    def __init__(self, session: zenoh.Session, pattern: RoundPattern, express: bool) -> None:
        self.pattern = pattern
        zone = pattern.zone
        self.inbox: queue.SimpleQueue[tuple[str, bytes, float]] = queue.SimpleQueue()
        self.tokens: queue.SimpleQueue[zenoh.Sample] = queue.SimpleQueue()

        def publisher(key: str) -> zenoh.Publisher:
            return session.declare_publisher(
                key, encoding=MSGPACK, congestion_control=zenoh.CongestionControl.BLOCK, express=express
            )

        self.announce = publisher(topics.announce(zone))
        self.result = publisher(topics.result(zone))
        self.seats = [(publisher(topics.seat(zone, p.node)), p.seat_bytes) for p in pattern.contributors]
        put = self.inbox.put

        def on_aggregate(sample: zenoh.Sample) -> None:
            put(("aggregate", sample.payload.to_bytes(), time.time()))

        def on_advice(sample: zenoh.Sample) -> None:
            put(("advice", sample.payload.to_bytes(), time.time()))

        self._held: list[Any] = [
            session.declare_subscriber(topics.aggregate(zone), on_aggregate),
            session.declare_subscriber(topics.advice(zone, "*", OBSERVER_ID), on_advice),
            session.liveliness().declare_subscriber(topics.member(zone), (self.tokens.put, self.tokens), history=True),
            self.announce, self.result, *(pub for pub, _ in self.seats),
        ]  # fmt: skip

    def await_tokens(self, want: int, timeout: float, procs: list[Proc]) -> None:
        """Until ``want`` peers' member tokens are seen (their subscriptions are routed).

        Raises:
            BenchError: on timeout, or if a peer exits first.
        """
        alive: set[str] = set()
        deadline = time.monotonic() + timeout
        while len(alive) < want:
            try:
                sample = self.tokens.get(timeout=min(1.0, max(0.0, deadline - time.monotonic())))
            except queue.Empty:
                dead = [p.name for p in procs if p.returncode is not None]
                if dead or time.monotonic() >= deadline:
                    raise BenchError(f"skeleton: {len(alive)} of {want} peer tokens; exited: {dead}") from None
                continue
            if sample.kind == zenoh.SampleKind.PUT:
                alive.add(str(sample.key_expr))
            else:
                alive.discard(str(sample.key_expr))

    def round(self, seq: int, timeout: float) -> tuple[float, float] | None:
        """One round: (seconds to the last member's result, seconds to the last aggregate), or
        None if it did not complete within ``timeout``."""
        p = self.pattern
        aggregates, acks = 0, 0
        arrivals: list[float] = []
        t_decide = 0.0
        t_announce = time.time()
        self.announce.put(frame(seq, p.announce_bytes))
        for pub, size in self.seats:
            pub.put(frame(seq, size, SEAT_MARK))
        deadline = time.monotonic() + timeout
        members = len(p.members)
        while acks < members:
            try:
                kind, payload, t_wall = self.inbox.get(timeout=max(0.0, deadline - time.monotonic()))
            except queue.Empty:
                _log.warning("skeleton round %d: %d aggregates, %d acks within %.1f s", seq, aggregates, acks, timeout)
                return None
            if seq_of(payload) != seq:
                continue  # a straggler of a round that timed out
            if kind == "aggregate":
                aggregates += 1
                if aggregates == len(p.contributors):
                    t_decide = t_wall
                    self.result.put(frame(seq, p.result_bytes))
                    for pub, _ in self.seats:
                        pub.put(frame(seq, p.result_copy_bytes, RESULT_MARK))
            elif len(payload) >= ACK.size:
                acks += 1
                arrivals.append(ACK.unpack_from(payload)[1])
        return max(arrivals) - t_announce, t_decide - t_announce

    def drain_until(self, t_mono: float) -> None:
        """Drop stragglers while waiting for the next round's start (the period, as the base
        station keeps it)."""
        while (left := t_mono - time.monotonic()) > 0:
            with contextlib.suppress(queue.Empty):
                self.inbox.get(timeout=left)

    def undeclare(self) -> None:
        for entity in self._held:
            entity.undeclare()


@contextlib.contextmanager
def _peers(endpoint: str, pattern: RoundPattern, plan: Path, workdir: Path, express: bool) -> Iterator[list[Proc]]:
    """Start one peer process per contributor (forked from a pre-imported parent, as the fleet's
    vehicles are); on exit SIGTERM them all, then stop (SIGKILL) what is left."""
    logs = workdir / "logs"
    env = {EXPRESS_ENV: "1" if express else "0"}
    starter = Starter(logs / "zygote.log", preload=(PEER_MODULE,), label=str(workdir), env=env)
    procs: list[Proc] = []
    try:
        for p in pattern.peers:
            argv = [sys.executable, "-m", PEER_MODULE, "--connect", endpoint, "--zone", pattern.zone, "--id", p.node,
                    "--plan", str(plan), "--to", OBSERVER_ID]  # fmt: skip
            procs.append(starter.spawn(argv, p.node, env, stderr_path=logs / f"{p.node}.log"))
        yield procs
    finally:
        for proc in procs:
            proc.terminate()  # all at once: they exit in parallel, then each is reaped
        for proc in procs:
            proc.stop(timeout=5.0)
        starter.close()


def measure(
    endpoint: str,
    zone_text: str,
    *,
    express: bool,
    rounds: int,
    warmup: int,
    period_s: float,
    workdir: Path,
    round_timeout: float = 5.0,
    router_pid: int | None = None,
) -> dict[str, Any]:
    """The skeleton's round latency for the zone ``zone_text`` (a zone TOML with a static fleet).

    Keys: ``n`` (members), ``contributors``, ``express``, ``rounds``, ``lost_rounds``, the
    round-time stats (``p50_ms`` ...; see the module docstring) and ``samples_ms``, ``decide``,
    ``startup_s``, ``period_s``, ``frame_bytes`` (the sizes put, by kind: announce, result and
    per contributor seat, share, group key, aggregate, advice), ``bytes_per_round`` and
    ``messages_per_round`` by kind, ``round_id`` (whose real round gave the sizes),
    ``cpu_per_round_us`` (``vehicle``: mean over the member peers; ``router`` when
    ``router_pid`` is given) and ``wall_s``.

    Raises:
        BenchError: the peers did not come up, or no round completed.
        ConfigError: ``zone_text`` is not a valid zone.
    """
    t0 = time.monotonic()
    workdir.mkdir(parents=True, exist_ok=True)
    config_path = workdir / "zone.toml"
    config_path.write_text(zone_text)
    zone = load_zone(config_path)
    pattern = round_pattern(zone, round_id=max(1, time.time_ns() // 1_000_000))
    plan = workdir / "skeleton-plan.json"
    plan.write_text(json.dumps(pattern.to_json()))
    config = zconfig.build_config(zconfig.client_options([endpoint]))
    try:
        with open_session(config) as session:
            coordinator = _Coordinator(session, pattern, express)
            try:
                with _peers(endpoint, pattern, plan, workdir, express) as procs:
                    for proc in procs:
                        proc.wait_ready(READY_TIMEOUT_S)
                    coordinator.await_tokens(len(procs), READY_TIMEOUT_S, procs)
                    startup_s = time.monotonic() - t0
                    times, decide, lost, cpu_used = _run(coordinator, procs, pattern, rounds, warmup, period_s,
                                                         round_timeout, router_pid)  # fmt: skip
            finally:
                coordinator.undeclare()
    except ProcError as exc:
        raise BenchError(f"skeleton of {len(pattern.members)}: {str(exc).splitlines()[0]}") from exc
    if not times:
        raise BenchError(f"skeleton of {len(pattern.members)}: every measured round timed out")
    return {
        "n": len(pattern.members),
        "contributors": len(pattern.contributors),
        "express": express,
        "rounds": len(times),
        "lost_rounds": lost,
        **stats_ms(times),
        "decide": stats_ms(decide),
        "samples_ms": [round(t, 3) for t in times],
        "startup_s": startup_s,
        "period_s": period_s,
        "frame_bytes": _frame_sizes(pattern),
        "bytes_per_round": pattern.bytes_by_kind(),
        "messages_per_round": pattern.messages_by_kind(),
        "round_id": pattern.round_id,
        "cpu_per_round_us": cpu_used,
        "wall_s": time.monotonic() - t0,
    }


def _run(
    coordinator: _Coordinator, procs: list[Proc], pattern: RoundPattern, rounds: int, warmup: int, period_s: float,
    round_timeout: float, router_pid: int | None,
) -> tuple[list[float], list[float], int, dict[str, float | None]]:  # fmt: skip
    """Warm up (until a round completes, then ``warmup`` more), then the measured rounds, one
    every ``period_s``: (round ms, decide ms, lost rounds, CPU per measured round in us)."""
    seq = 0
    for _ in range(10):  # a peer's publishers may not have met our subscribers at its token
        seq += 1
        started = time.monotonic()
        if coordinator.round(seq, round_timeout) is not None:
            break
        coordinator.drain_until(started + period_s)
    else:
        raise BenchError(f"skeleton of {len(pattern.members)}: no round completed in 10 attempts")
    members = {p.node for p in pattern.peers if p.advice_bytes}
    pids = {proc.name: proc.pid for proc in procs if proc.name in members}
    if router_pid is not None:
        pids["router"] = router_pid
    times: list[float] = []
    decide: list[float] = []
    lost = 0
    before: dict[str, float | None] = {}
    for k in range(warmup + rounds):
        coordinator.drain_until(started + period_s)
        if k == warmup:
            before = cpu.snapshot(pids)
        seq += 1
        started = time.monotonic()
        got = coordinator.round(seq, round_timeout)
        if k < warmup:
            continue
        if got is None:
            lost += 1
        else:
            times.append(got[0] * 1e3)
            decide.append(got[1] * 1e3)
    used = cpu.per_round_us(before, cpu.snapshot(pids), rounds)
    vehicles = [used[name] for name in pids if name != "router"]
    return (
        times,
        decide,
        lost,
        {
            "vehicle": cpu.mean(vehicles),
            "router": used.get("router"),
        },
    )


def _frame_sizes(pattern: RoundPattern) -> dict[str, Any]:
    """The distinct frame sizes the skeleton puts, by kind (bytes)."""

    def distinct(values: list[int]) -> list[int]:
        return sorted(set(values))

    peers = pattern.peers
    return {
        "announce": pattern.announce_bytes,
        "result": pattern.result_bytes,
        "seat": distinct([p.seat_bytes for p in pattern.contributors]),
        "share": distinct([s for p in peers for _, s in p.shares]),
        "groupkey": distinct([s for p in peers for _, s in p.gkeys]),
        "aggregate": distinct([p.aggregate_bytes for p in pattern.contributors]),
        "advice": distinct([p.advice_bytes for p in peers if p.advice_bytes]),
    }


# ---------------------------------------------------------------- command line


def main(argv: Sequence[str] | None = None) -> int:
    """``python -m nodes.bench.skeleton``: the skeleton of the bench fleet of N on its own (the
    JSON of :func:`measure` on stdout and in ``--out``); exit codes as ``mpccsas`` nodes'."""
    parser = argparse.ArgumentParser(prog="python -m nodes.bench.skeleton", description=__doc__.split("\n")[0])
    parser.add_argument("--connect", metavar="ENDPOINT", help="the router (default: start one on a free port)")
    parser.add_argument("--n", type=int, default=6, help="vehicles (default 6)")
    parser.add_argument("--mask", choices=("affine", "group", "group-permuted"), default="affine")
    parser.add_argument("--out-degree", type=int, default=0, help="random-out graph of this degree (0: a ring)")
    parser.add_argument("--rounds", type=int, default=30)
    parser.add_argument("--warmup", type=int, default=3)
    parser.add_argument("--period", type=float, default=0.2, metavar="S")
    parser.add_argument("--out", type=Path, help="also write the JSON document to this file")
    parser.add_argument("--log-level", default="WARNING", type=str.upper, choices=LOG_LEVELS)
    args = parser.parse_args(argv)
    log = setup_logging(args.log_level, node="bench-skeleton")

    def body() -> int:
        if args.n < 3 or args.rounds < 1 or args.warmup < 0 or not args.period > 0 or args.out_degree < 0:
            raise ConfigError(
                "need --n >= 3 (the policy), --rounds >= 1, --warmup >= 0, --period > 0, --out-degree >= 0"
            )
        if args.connect is not None:
            zconfig.validate_endpoint(args.connect, field="--connect")
        install_signal_handlers()
        express = express_from_env()
        zone = zone_toml(zone_id(args.n, express), args.n, args.period, mask=args.mask, out_degree=args.out_degree)
        with tempfile.TemporaryDirectory(prefix="mpccsas-skeleton-") as tmp, contextlib.ExitStack() as stack:
            endpoint, router_pid = args.connect, None
            if endpoint is None:
                endpoint, router = stack.enter_context(embedded_router(Path(tmp)))
                router_pid = router.pid
            document = measure(endpoint, zone, express=express, rounds=args.rounds, warmup=args.warmup,
                               period_s=args.period, workdir=Path(tmp) / "skeleton", router_pid=router_pid)  # fmt: skip
        text = json.dumps(document, indent=2)
        if args.out is not None:
            write_json(args.out, document)
        print(text, flush=True)
        return ExitCode.OK

    return run_node(body, log=log)


if __name__ == "__main__":
    sys.exit(main())
