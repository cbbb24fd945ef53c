"""`mpccsas base`: a zone's base station node.

Membership comes from liveliness tokens (``mpccsas/<zone>/member/*``): a vehicle whose token
appears, whose certificate verifies and who answers a fresh check-in challenge with that
certificate's key (mpccsas/checkin.py: anyone can declare a token and serve a public
certificate) joins the next round; one whose token disappears
mid-round makes the round abort and re-run without it. Rounds run every ``period_s`` and at once
after a membership change; each carries the graph snapshot it uses. After every round the base
publishes a signed report on ``mpccsas/<zone>/report``.
"""

from __future__ import annotations

import argparse
import os
import time
from dataclasses import dataclass, field
from pathlib import Path

from mpccsas import checkin, codec
from mpccsas.basestation import BaseStationMachine
from mpccsas.checkin import CheckIns, Verdict
from mpccsas.errors import ConfigError, MpccsasError
from mpccsas.events import Accepted, Decided, Output, RoundFailed
from mpccsas.graph import Digraph
from mpccsas.messages import MESSAGE_TYPES, Abort, Announce, Result, valid_id
from nodes.net import lifecycle, topics, transcript, zconfig
from nodes.net.freshness import BridgeRuns
from nodes.net.keys import load
from nodes.net.runtime import Item, NodeRuntime, run_loop
from nodes.net.transcript import Transcript
from nodes.net.zone_config import ZoneConfig
from nodes.net.zone_config import load as load_zone
from nodes.roles.topology import graph_hint, left_out_allowed, left_out_for, round_members_for

DEFAULT_DUMMY = "dummy"
EXCLUDE_AFTER = 2
EXCLUDE_S = 30.0
MAX_PENDING = 4096
CERT_RETRY_PASS_S = 0.25
CERT_MISSES = 5
"""Fetches of a token holder's certificate before it is given up (0.25 + 0.5 + 1 + 2 s of back-off:
a vehicle slow to answer on a loaded machine is still found)."""
START_GRACE_S = 5.0
"""Default ``--start-grace``: how long after the newest first check-in (or the start) a base still
short of ``--min-members`` waits before it runs rounds with the members present. Each first join
restarts it, so a fleet still booting on a loaded machine is waited for; a vehicle that died before
it checked in is not waited for for ever."""


def add_arguments(parser: argparse.ArgumentParser) -> None:
    zconfig.add_zenoh_arguments(parser, listen=False, default_connect=[zconfig.DEFAULT_ROUTER_ENDPOINT])
    parser.add_argument("--config", type=Path, required=True, help="zone TOML ([zone], [round], [graph])")
    parser.add_argument("--key", type=Path, required=True, help="the base station's key file")
    parser.add_argument("--zone", default=None, help="which zone of a corridor file (configs/corridor.toml) this is")
    parser.add_argument("--dummy-id", default=DEFAULT_DUMMY, help="id of the dummy vehicle node (default dummy)")
    parser.add_argument("--period", type=float, default=None, help="seconds between rounds (default: config)")
    parser.add_argument("--min-members", type=int, default=None,
                        help="members needed before the first round (default: the --expect ids, else 1)")  # fmt: skip
    parser.add_argument(
        "--expect",
        action="append",
        default=[],
        metavar="ID[,ID...]",
        help="a vehicle this zone expects (repeatable, or comma-separated): the first round waits for them "
        "(up to --start-grace) and reports those that never checked in as 'absent'",
    )
    parser.add_argument(
        "--start-grace",
        type=float,
        default=START_GRACE_S,
        metavar="S",
        help="seconds without a new check-in after which a base short of --min-members starts rounds with "
        f"the members present, the zone's policy permitting (default {START_GRACE_S:g})",
    )
    parser.add_argument(
        "--checkin-timeout",
        type=float,
        default=3.0,
        help="lockstep: how long a step's round waits for zone cars whose node has not checked in",
    )
    parser.add_argument(
        "--schedule",
        choices=("period", "step"),
        default="period",
        help="period: a round every period and on membership change; step: one round per graph "
        "snapshot the SUMO bridge publishes (lockstep with the simulation)",
    )
    parser.add_argument("--log-level", default="INFO", help="log level of this node (default INFO)")
    transcript.add_argument(parser, "every aggregate this base station accepts")


@dataclass(slots=True)
class _Timing:
    """Per-round bookkeeping for the report: when it was announced, bytes in and out."""

    announce_wall: float = 0.0
    epoch: int = 0
    aggregate_bytes: int = 0
    control_bytes: int = 0
    round_id: int = -1
    coalitions: dict[str, int] = field(default_factory=dict)


@dataclass(slots=True)
class BaseNode:
    rt: NodeRuntime
    machine: BaseStationMachine
    zone: ZoneConfig
    period_s: float
    min_members: int
    dummy_id: str
    checkins: CheckIns
    """Open check-in challenges: a certified token holder is seated only once it answers one."""
    members: set[str] = field(default_factory=set)
    tokens: set[str] = field(default_factory=set)
    """Ids whose member token is present (members once their vehicle certificate is in)."""
    pending: set[str] = field(default_factory=set)
    """Token ids whose certificate is being fetched (a rejection is counted if none comes)."""
    next_round_at: float = 0.0
    started: bool = False
    schedule: str = "period"
    bridge_graph: dict[str, list[str]] | None = None
    bridge_members: set[str] | None = None
    bridge_epoch: int = 0
    bridge_runs: BridgeRuns = field(default_factory=BridgeRuns)
    """The bridge run whose epochs we follow (a replayed graph of an earlier run is stale)."""
    step_pending: bool = False
    step_since: float = 0.0
    checkin_timeout_s: float = 3.0
    timing: _Timing = field(default_factory=_Timing)
    strikes: dict[str, int] = field(default_factory=dict)
    """Member -> aborts in a row it was named for (see :meth:`_blame`)."""
    excluded_until: dict[str, float] = field(default_factory=dict)
    transcript: Transcript | None = None
    retry_at: float = 0.0
    cert_misses: dict[str, int] = field(default_factory=dict)
    """Token holder -> certificate fetches that ended without a valid certificate."""
    """When :meth:`_retry_uncertified` next looks at the token holders still without a certificate."""
    sat_out: int = 0
    """Member-rounds left out because the vehicles' policy would refuse them (no vehicle to
    share with, or too few members)."""
    refine_due: bool = False
    """A round was just decided and the zone refines: its refinement round goes next."""
    sit_out_next: set[str] = field(default_factory=set)
    """Members that sat the last round out by their policy (they told us): the re-run goes
    without them, the round after with them again."""
    expected: frozenset[str] = frozenset()
    """The vehicles this zone expects (``--expect``): who never checked in is reported as absent."""
    start_grace_s: float = START_GRACE_S
    joined: set[str] = field(default_factory=set)
    """Every id that was ever a member (only a first join restarts the start grace)."""
    last_join: float = field(default_factory=time.monotonic)
    """When the newest first join happened (at first: when the node started)."""
    short_start_logged: bool = False

    def on_item(self, item: Item) -> None:
        if item.tag == "member":
            self._on_member(topics.last_chunk(item.key), joined=item.kind == "put")
        elif item.tag in ("aggregate", "notice"):
            decoded = self.rt.decode(item)
            if decoded is not None:
                if getattr(decoded[1], "round_id", None) == self.timing.round_id:
                    self.timing.aggregate_bytes += len(item.payload)
                sender, message = decoded
                t0 = time.time()
                try:
                    self._emit(self.machine.handle(message, time.monotonic(), sender))
                except MpccsasError as exc:
                    self.rt.reject(str(exc))
                self.rt.log.debug(
                    "aggregate from %s: queued %.2f ms after announce, picked up %.2f ms later, handled in %.2f ms",
                    sender, (item.t_wall - self.timing.announce_wall) * 1e3, (t0 - item.t_wall) * 1e3,
                    (time.time() - t0) * 1e3,
                )  # fmt: skip
        elif item.tag == "graph":
            self._on_graph(item)
        elif item.tag == "checkin":
            self._on_checkin(item.key, item.payload)

    def _on_member(self, node_id: str, *, joined: bool) -> None:
        if not valid_id(node_id):
            self.rt.count("bad_id", f"member token {codec.show(node_id)}")
            return
        if joined:
            self.tokens.add(node_id)
            if self.rt.knows(node_id):
                self._admit(node_id, self.rt.roles.get(node_id, ""))
            else:
                # In the background: a token for an id nobody certified must not stall the loop.
                if len(self.pending) < MAX_PENDING:
                    self.pending.add(node_id)
                self.rt.request_keys([node_id])
            return
        self.tokens.discard(node_id)
        self.cert_misses.pop(node_id, None)
        self.checkins.forget(node_id)
        if node_id not in self.members:
            return  # a token we never admitted went away: membership did not change
        self.members.discard(node_id)
        self.rt.forget(node_id)
        self.rt.log.info("member %s left (%d members)", node_id, len(self.members))
        self._emit(self.machine.member_left(node_id, time.monotonic()))
        self._membership_changed()

    def _admit(self, node_id: str, role: str) -> None:
        """A certificate came in: a token holder with a vehicle certificate is challenged to
        prove its key (:meth:`_on_checkin` seats it)."""
        self.pending.discard(node_id)
        self.cert_misses.pop(node_id, None)
        if node_id not in self.tokens or node_id in self.members:
            return
        # Only vehicles are members: anyone may declare a token, and one for the dummy, the
        # base or an observer (valid certificates, other roles) would stall every round.
        if role != "vehicle":
            self.rt.count("role", f"member {node_id}: no valid vehicle certificate; not admitted (a {role} node)")
            return
        self._challenge(node_id, time.monotonic())

    def _challenge(self, node_id: str, now: float) -> None:
        """Send a fresh nonce to the token holder, unless a challenge is open or backing off."""
        nonce = os.urandom(checkin.NONCE_BYTES)  # unpredictable: an answer cannot be prepared
        if self.checkins.start(node_id, nonce, now):
            self.rt.challenge(node_id, nonce)

    def _on_checkin(self, node_id: str, signature: bytes) -> None:
        """An answer to our challenge of ``node_id``: seated if it verifies, else counted."""
        if node_id not in self.tokens or node_id in self.members or not self.rt.knows(node_id):
            return  # its token or its key went meanwhile: nothing to seat
        verdict = self.checkins.answer(node_id, signature)
        if verdict is Verdict.INVALID:
            self.rt.count("auth", f"member {node_id}: the check-in answer is not its key's signature of our nonce")
        elif verdict is Verdict.ADMIT:
            self._seat(node_id)

    def _expire_checkins(self, now: float) -> None:
        for node_id in self.checkins.expire(now):
            self.rt.count("unknown_sender", f"member {node_id}: no valid answer to the check-in challenge")

    def _seat(self, node_id: str) -> None:
        self.members.add(node_id)
        if node_id not in self.joined:
            self.joined.add(node_id)
            self.last_join = time.monotonic()
        self.rt.log.info("member %s joined (%d members)", node_id, len(self.members))
        self._membership_changed()

    def _uncertified(self, node_id: str) -> None:
        if node_id in self.tokens:
            self.cert_misses[node_id] = self.cert_misses.get(node_id, 0) + 1
        if node_id in self.pending:
            self.pending.discard(node_id)
            self.rt.count("unknown_sender", f"member {node_id}: no valid vehicle certificate; not admitted")

    def _retry_uncertified(self, now: float) -> None:
        """Ask again for the certificates of token holders not admitted yet: a fetch misses when
        a loaded vehicle answers late, and that vehicle must not stay out for good. The
        runtime's per-id back-off (0.25 s, doubling) and rate limit, and at most CERT_MISSES
        fetches per id, bound what a stranger's token costs."""
        if now < self.retry_at:
            return
        self.retry_at = now + CERT_RETRY_PASS_S
        waiting = [i for i in self.tokens if i not in self.members and not self.rt.knows(i)
                   and self.cert_misses.get(i, 0) < CERT_MISSES]  # fmt: skip
        self.rt.request_keys(waiting[:MAX_PENDING])
        # Certified token holders whose challenge went unanswered: asked again after the
        # back-off (CheckIns counts the misses and gives an id up after checkin.MAX_MISSES).
        for node_id in [i for i in self.tokens if i not in self.members and self.rt.roles.get(i) == "vehicle"]:
            self._challenge(node_id, now)

    def _membership_changed(self) -> None:
        if self.schedule == "period":
            self.next_round_at = time.monotonic()  # membership changed: a round at once

    def _on_graph(self, item: Item) -> None:
        """A V2V graph snapshot, signed by the zone's SUMO bridge (role ``bridge``)."""
        fresh = self.rt.decode_fresh_bridge_report(item, "graph", self.bridge_runs)
        if fresh is None:
            return
        body, new_run = fresh
        if new_run:
            self.bridge_graph, self.bridge_epoch = None, 0  # a new run's epochs start again
        epoch = body["epoch"]
        if epoch <= self.bridge_epoch and self.bridge_graph is not None:
            self.rt.count("stale", f"graph: epoch {epoch} (have {self.bridge_epoch})")
            return
        self.bridge_graph = {k: list(v) for k, v in body["out"].items()}
        self.bridge_members = set(body["members"])
        self.bridge_epoch = epoch
        if self.schedule == "step":
            self.step_pending = True
            self.step_since = time.monotonic()

    def round_members(self) -> list[str]:
        """Who a round can include: checked-in members not excluded for stalling, and in
        lockstep only those the bridge still sees in the zone (a car that left is being
        stopped: no point waiting for it)."""
        present = self.members - self.excluded() - self.sit_out_next
        if (self.schedule == "step" or self.zone.graph.topology == "bridge") and self.bridge_members is not None:
            return sorted(present & self.bridge_members)
        return sorted(present)

    def _left_out(self, present: list[str]) -> tuple[list[str], list[str]] | None:
        """Bridge topology: (left out, present) of the round, as every member recomputes them
        (nodes/roles/topology.py); None if more are left out than the vehicles' policy lets
        a round leave out (no round: they would refuse it). Other topologies: ([], present)."""
        if self.zone.graph.topology != "bridge" or self.bridge_members is None:
            return [], present
        left, kept = left_out_for(self.bridge_members, set(present), self.bridge_graph or {}, self.zone.policy)
        if len(left) > left_out_allowed(self.zone.policy, len(self.bridge_members)):
            return None
        return left, kept

    def on_tick(self) -> float:
        now = time.monotonic()
        self._emit(self.machine.tick(now))
        self._expire_checkins(now)
        self._retry_uncertified(now)
        if self.machine.in_progress():
            return 0.02
        if self.refine_due:
            self.refine_due = False
            self._start_refinement(now)
            return 0.02
        if self.schedule == "step":
            if self.step_pending:
                absent = (self.bridge_members or set()) - self.members
                if absent and now - self.step_since < self.checkin_timeout_s:
                    return 0.01  # zone cars still booting their node: wait for their check-in
                self.step_pending = False
                self._start_round(now)
            return 0.05
        if not self.started and len(self.members) < self.min_members and not self._grace_passed(now):
            return 0.1
        if now >= self.next_round_at and self.members:
            self._start_round(now)
            return 0.02
        return max(self.next_round_at - now, 0.0)

    def absent(self) -> list[str]:
        """The expected vehicles that have never been members (none expected: none absent)."""
        return sorted(self.expected - self.joined)

    def _grace_passed(self, now: float) -> bool:
        """Whether the start grace is over: ``start_grace_s`` since the newest first join (or
        the start). Not latched: a first join after it restarts the wait (a fleet whose first
        vehicle booted late is still waited for in full)."""
        return now - self.last_join >= self.start_grace_s

    def _start_round(self, now: float) -> None:
        if not self.started and len(self.members) < self.min_members and not self.short_start_logged:
            self.short_start_logged = True
            self.rt.log.warning(
                "start grace of %.1f s over with %d of %d members: starting rounds; never checked in: %s",
                self.start_grace_s, len(self.members), self.min_members, ", ".join(self.absent()) or "(none known)",
            )  # fmt: skip
        present = self.round_members()
        self.sit_out_next = set()
        # Round ids follow the clock (ms), not only the count of rounds: a vehicle with no
        # announce yet takes only ids near its own clock.
        self.machine.skip_to(time.time_ns() // 1_000_000)
        rid = self.machine.next_round_id
        chosen = self._left_out(present)
        left_out, kept = chosen if chosen is not None else ([], [])
        # Only rounds the vehicles' policy accepts: members without a vehicle to share with sit
        # out, and too small a group gets no round (its members would be exposed).
        hint = graph_hint(self.zone.graph, rid, self.bridge_epoch)
        members, graph = round_members_for(kept, self.zone.graph, self.zone.policy, hint, self.bridge_graph)
        self.sat_out += len(present) - len(members)
        if not members:
            # Nobody to advise this step: say so, so a lockstep bridge does not wait.
            self.timing = _Timing(time.time(), self.bridge_epoch)
            reason = "no members" if not present else f"{len(present)} present, too few for the policy"
            if chosen is None:
                reason = (f"{len(self.bridge_members or ())} zone cars, too many of them not checked in for the "
                          f"policy's max_left_out")  # fmt: skip
            self._report(-1, "empty", (), reason=reason, wire_index=-1)
            if self.schedule == "period":
                self.next_round_at = now + self.period_s
            return
        self.started = True
        self.next_round_at = now + self.period_s
        try:
            outputs = self.machine.start_round(members, graph, now, epoch=self.bridge_epoch, left_out=left_out)
        except MpccsasError as exc:
            self.rt.log.error("cannot start a round: %s", codec.show(str(exc), 200))
            return
        self.timing = _Timing(time.time(), self.bridge_epoch, round_id=rid, coalitions=self._coalitions())
        self._emit(outputs)

    def _start_refinement(self, now: float) -> None:
        """The refinement of the round just decided, over exactly its members (mpccsas/refine.py):
        if one of them left or would sit out now, there is none, and the members keep the
        decided round's advice."""
        plan = self.machine.plan
        if plan is None or not self.machine.refinable():
            return
        members = list(plan.members)
        rid = self.machine.next_round_id
        present = self.round_members()
        if not set(members) <= set(present):
            self.rt.log.info("round %d not refined: a member left", plan.announce.round_id)
            return
        chosen = self._left_out(present)
        left_out, kept = chosen if chosen is not None else ([], [])
        if self.zone.graph.topology != "bridge":
            kept = members
        hint = graph_hint(self.zone.graph, rid, self.bridge_epoch)
        seated, graph = round_members_for(kept, self.zone.graph, self.zone.policy, hint, self.bridge_graph)
        if sorted(seated) != sorted(members):
            self.rt.log.info("round %d not refined: a member would sit out", plan.announce.round_id)
            return
        try:
            outputs = self.machine.start_refinement(graph, now, epoch=self.bridge_epoch, left_out=left_out)
        except MpccsasError as exc:
            self.rt.log.error("cannot start a refinement: %s", codec.show(str(exc), 200))
            return
        self.timing = _Timing(time.time(), self.bridge_epoch, round_id=rid, coalitions=self._coalitions())
        self._emit(outputs)

    def _coalitions(self) -> dict[str, int]:
        """The round's exposure coalition size per member (DESIGN §6): the graph it announced,
        with the dummy counted as part of the base station."""
        plan = self.machine.plan
        if plan is None:
            return {}
        graph = Digraph.from_edges(list(plan.contributors), {v: list(plan.out_of(v)) for v in plan.contributors})
        return graph.coalition_sizes(base_side=[plan.dummy] if plan.dummy else [])

    def _blame(self, failed: RoundFailed) -> tuple[str, ...]:
        """Name who stalled a round that ran out of time; a member named in EXCLUDE_AFTER
        aborts in a row sits out for EXCLUDE_S, so no single vehicle stops rounds for longer."""
        if not failed.reason.startswith("deadline passed"):
            return ()  # a member left, or a newer round: nobody to blame
        named = self.machine.suspects()
        now = time.monotonic()
        for v in named:
            self.strikes[v] = self.strikes.get(v, 0) + 1
            if self.strikes[v] >= EXCLUDE_AFTER:
                self.excluded_until[v] = now + EXCLUDE_S
                self.strikes.pop(v)
                self.rt.log.warning("member %s stalled %d rounds in a row: excluded for %.0f s", v,
                                    EXCLUDE_AFTER, EXCLUDE_S)  # fmt: skip
        return named

    def excluded(self) -> set[str]:
        now = time.monotonic()
        return {v for v, until in self.excluded_until.items() if until > now}

    def _emit(self, outputs: list[Output]) -> None:
        for o in outputs:
            if isinstance(o, Accepted):
                if self.transcript is not None:
                    self.transcript.write(o)
            elif isinstance(o, Decided):
                self.strikes.clear()  # "in a row": an ok round wipes the slate
                self._report(
                    o.round_id, "ok", o.members, reason="", wire_index=o.wire_indices[0], ties=len(o.wire_indices)
                )
                self.refine_due = self.machine.refinable()
            elif isinstance(o, RoundFailed):
                plan = self.machine.plan
                members = plan.members if plan is not None and plan.announce.round_id == o.round_id else ()
                blamed = self._blame(o)
                self.sit_out_next = set(self.machine.sat_out()) if o.reason.startswith("sat out") else set()
                self._report(o.round_id, "aborted", members, reason=o.reason, wire_index=-1, blamed=blamed)
                # Re-run at once with who is still present (in lockstep: for the same step).
                self.next_round_at = time.monotonic()
                self.step_pending = self.schedule == "step"
            elif isinstance(o, MESSAGE_TYPES):
                if isinstance(o, Announce):
                    self.timing.announce_wall = time.time()
                self.timing.control_bytes += self.rt.send(o)
                if isinstance(o, (Result, Abort)):
                    # The members take the outcome from their own MAC'd copy (no signature to
                    # verify); the signed broadcast is for observers.
                    for node in self.machine.seated(o.round_id):
                        if self.rt.knows(node):  # not one that left (its key is forgotten)
                            self.timing.control_bytes += self.rt.send_to(o, node)

    def _report(
        self,
        round_id: int,
        status: str,
        members: tuple[str, ...],
        *,
        reason: str,
        wire_index: int,
        ties: int = 0,
        blamed: tuple[str, ...] = (),
    ) -> None:
        a = self.machine.current
        refines = a.refines.round_id if a is not None and a.round_id == round_id and a.refines is not None else -1
        body = {
            "r": round_id, "status": status, "members": list(members), "reason": reason, "idx": wire_index,
            "ties": ties, "blamed": list(blamed), "excluded": sorted(self.excluded()),
            "t_announce": self.timing.announce_wall, "t_end": time.time(), "epoch": self.timing.epoch,
            "M": a.grid_m if a is not None else 0, "dummy": a.dummy if a is not None else None,
            "aggregate_bytes": self.timing.aggregate_bytes, "control_bytes": self.timing.control_bytes,
            "min_coalition": min(self.timing.coalitions.values(), default=0), "sat_out": self.sat_out,
            "exposed_to_base": sorted(v for v, n in self.timing.coalitions.items() if n <= 1),
            "refines": refines, "absent": self.absent(),
        }  # fmt: skip
        self.rt.publish_report(topics.report(self.rt.zone), "report", body)
        if status != "empty":  # empty steps come every period while nobody is in the zone
            # Round progress for whoever tails this node's log (`docker compose logs -f base`).
            took_ms = (time.time() - self.timing.announce_wall) * 1e3 if self.timing.announce_wall else 0.0
            self.rt.log.info("round %d %s: %d members, position %d, %.0f ms%s", round_id, status, len(members),
                             wire_index, took_ms, f" ({reason})" if reason else "")  # fmt: skip


def run(args: argparse.Namespace) -> int:
    log = lifecycle.setup_logging(args.log_level, node="base")
    lifecycle.install_signal_handlers()

    def body() -> int:
        zone = load_zone(args.config, args.zone)
        keys = load(args.key)
        if keys.role != "base":
            raise ConfigError(f"--key: {args.key} is a {keys.role} key, not a base key")
        if args.period is not None and not args.period > 0:
            raise ConfigError(f"--period: must be > 0, got {args.period}")
        if not args.start_grace >= 0:
            raise ConfigError(f"--start-grace: must be >= 0, got {args.start_grace}")
        bad = [i for arg in args.expect for i in arg.split(",") if i and not valid_id(i)]
        if bad:
            raise ConfigError(f"--expect: not a node id: {codec.show(bad[0])}")
        config = zconfig.build_config(zconfig.options_from_args(args, mode="client"))
        with lifecycle.open_session(config) as session:
            rt = NodeRuntime(session, zone.zone, keys, log)
            # Round ids from the clock (ms): a restarted base station starts above every id it
            # issued before (it issues far fewer than one per ms), so running vehicles, which
            # refuse stale rounds, accept its first announce.
            first = max(1, time.time_ns() // 1_000_000)
            machine = BaseStationMachine(keys.identity.node_id, zone.round, dummy_id=args.dummy_id, first_round=first,
                                         sealer=rt.keyring)  # fmt: skip
            expected = frozenset(i for arg in args.expect for i in arg.split(",") if i)
            min_members = args.min_members if args.min_members is not None else max(1, len(expected))
            node = BaseNode(
                rt, machine, zone, args.period or zone.period_s, min_members, args.dummy_id, CheckIns(rt.keyring),
                schedule=args.schedule, checkin_timeout_s=args.checkin_timeout, expected=expected,
                start_grace_s=args.start_grace,
            )  # fmt: skip
            rt.subscribe(topics.aggregate(zone.zone), "aggregate")
            # Members' notices (mpccsas/notice.py): sealed nacks to us.
            rt.subscribe(topics.nack(zone.zone, keys.identity.node_id), "notice", "nack")
            rt.subscribe(topics.graph(zone.zone), "graph")
            if args.transcript is not None:
                node.transcript = Transcript(args.transcript)
                machine.transcript = True
            rt.on_admitted = node._admit
            rt.on_missing = node._uncertified
            rt.request_keys([args.dummy_id])
            rt.serve_certificate()
            rt.watch_members()
            lifecycle.ready("base", id=keys.identity.node_id, zone=zone.zone)
            run_loop(rt, node.on_item, node.on_tick)
        return 0

    return lifecycle.run_node(body, log=log)
