"""`mpccsas bridge`: the SUMO bridge node.

It runs libsumo headless on configs/highway.toml. Each step it publishes the cars' positions and
who participates (``mpccsas/<zone>/positions``: the launcher starts a vehicle process per
participating car from it) and the directed V2V graph of the cars inside the base station's zone
with an epoch id (``mpccsas/<zone>/graph``). It applies the speed each compliant car's own node
adopted (``mpccsas/<zone>/advice/<id>``) and hands the car back to its driver when it leaves the
zone. CO2, distance and travel time per car come from SUMO itself.

A corridor (``[[zones]]`` in the config, configs/corridor.toml) is several zones, one after
another: the bridge does all of the above for each zone on that zone's keys (``mpccsas/<zone>/``:
its coverage, its graph, its base station ``base-<zone>``, its cars' advice). A car is a
participant of the zone it is in or heads for next (from the end of the zone before), so the
positions of the zones tell a vehicle process where to check in. Each zone also gets its own
CO2 per km: what the cars emitted while inside it, over the distance they drove there.

Time: by default the simulation runs in lockstep with the protocol: a step waits for that
step's round to finish (or time out) before the next one. ``--realtime`` steps on the wall clock
instead and applies advice whenever it arrives. ``--no-advice`` runs the same traffic with no
protocol at all (the baseline).
"""

from __future__ import annotations

import argparse
import hashlib
import math
import time
from collections import Counter
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from mpccsas.errors import ConfigError
from mpccsas.v2v import packet_error_rates, v2v_graph, zone_members
from nodes.net import lifecycle, reports, topics, zconfig
from nodes.net.freshness import NewestRound, new_run_id
from nodes.net.keys import load
from nodes.net.output import write_json
from nodes.net.runtime import Item, NodeRuntime
from nodes.net.zone_config import load as load_zone
from nodes.net.zone_config import station_ids
from nodes.sumo.highway_config import HighwayConfig, ZoneSpan, load_highway_config
from nodes.sumo.scenario import build_scenario
from nodes.sumo.sim import HighwaySim, StepState

ROUND_WAIT_S = 6.0
"""Longest a lockstep step waits for its round (check-in + timeout + a re-run)."""
ADVICE_GRACE_S = 1.0


def add_arguments(parser: argparse.ArgumentParser) -> None:
    zconfig.add_zenoh_arguments(parser, listen=False, default_connect=[zconfig.DEFAULT_ROUTER_ENDPOINT])
    parser.add_argument("--config", type=Path, default=Path("configs/highway.toml"), help="highway TOML")
    parser.add_argument("--key", type=Path, default=None, help="the bridge's key file (not needed with --no-advice)")
    parser.add_argument("--base-id", default="base")
    parser.add_argument("--out", type=Path, required=True, help="where to write the run's JSON")
    parser.add_argument("--duration", type=float, default=None, help="simulated seconds (default: config)")
    parser.add_argument("--seed", type=int, default=None, help="SUMO and participation seed (default: config)")
    parser.add_argument("--cache", type=Path, default=None, help="scenario cache folder")
    mode = parser.add_mutually_exclusive_group()
    mode.add_argument("--no-advice", action="store_true", help="baseline: no protocol, nobody advised")
    parser.add_argument(
        "--static-limit",
        type=float,
        default=None,
        metavar="KMH",
        help="with --no-advice: compliant cars in the zone obey a static limit of KMH (a VSL sign), no protocol",
    )
    parser.add_argument(
        "--smooth-compliant",
        action="store_true",
        help="with --no-advice: compliant cars in the zone stop dawdling (SUMO sigma 0), nothing else",
    )
    mode.add_argument("--realtime", action="store_true", help="step on the wall clock instead of lockstep")
    parser.add_argument("--log-level", default="INFO")


def radio_ranges(ids: list[str], cfg: HighwayConfig, seed: int) -> np.ndarray:
    """Each car's radio range: fixed per car (a hash of its id and the seed), so it does not
    depend on who else is on the road."""
    spread = cfg.v2v.range_spread_m
    out = np.empty(len(ids))
    for i, vid in enumerate(ids):
        h = hashlib.blake2b(f"{seed}/{vid}".encode(), digest_size=8).digest()
        u = int.from_bytes(h, "little") / 2.0**64
        out[i] = cfg.v2v.range_m + spread * (2.0 * u - 1.0)
    return out


@dataclass(slots=True)
class StepRecord:
    t_s: float
    epoch: int
    on_road: int
    in_zone: int
    round_id: int | None = None
    status: str = "none"
    members: int = 0
    advised_kmh: float | None = None
    applied: int = 0
    wait_ms: float = 0.0
    compliant_speed_error_kmh: float | None = None


@dataclass
class Bridge:
    sim: HighwaySim
    cfg: HighwayConfig
    seed: int
    rt: NodeRuntime | None = None
    base_id: str = "base"
    timeline: list[StepRecord] = field(default_factory=list)
    snapshot: dict[str, Any] | None = None
    advice: dict[str, tuple[int, float]] = field(default_factory=dict)  # car -> (round, km/h)
    reports: dict[int, dict[str, Any]] = field(default_factory=dict)  # epoch -> last report
    in_zone_before: set[str] = field(default_factory=set)
    per: dict[str, list[float]] = field(default_factory=dict)
    """This step's packet error rate of each V2V edge (sender -> its out-neighbours, in order)."""
    set_latest_graph: Callable[[bytes], None] | None = None
    """Keeps the graph a vehicle that checks in mid-step can ask for (it missed the put)."""
    span: ZoneSpan | None = None
    """This zone's stretch of road (None: the config's ``[coverage]``)."""
    checkin_from_m: float | None = None
    """Cars are this zone's participants from here on (a corridor: the previous zone's end;
    None: from the start of the road)."""
    co2_g: float = 0.0
    distance_m: float = 0.0
    """CO2 emitted and distance driven inside this zone, by every car (SUMO's rates)."""
    run: str = ""
    """This start's run id (nodes/net/freshness.py), in every graph and positions it signs."""
    newest: NewestRound = field(default_factory=NewestRound)
    """The highest round of advice applied per car: an older round's advice is refused."""

    @property
    def stretch(self) -> tuple[float, float]:
        if self.span is not None:
            return self.span.start_m, self.span.end_m
        return self.cfg.coverage.start_m, self.cfg.coverage.end_m

    # ---------------------------------------------------------------- per step
    def tally(self, state: StepState) -> None:
        """Add this step's CO2 and distance of the cars inside the zone (rate over the step
        just done times its length; the distance at the speed they now drive)."""
        lo, hi = self.stretch
        inside = (state.x_m >= lo) & (state.x_m < hi)
        dt = self.cfg.scenario.step_length_s
        self.co2_g += float(state.co2_mg_s[inside].sum()) * dt / 1000.0
        self.distance_m += float(state.speed_mps[inside].sum()) * dt

    def zone_record(self, zone_id: str, *, timeline: bool) -> dict[str, Any]:
        """This zone's part of the run's JSON (``zones``), with its own timeline if asked (a
        corridor's; one zone's is the run's ``timeline``)."""
        lo, hi = self.stretch
        per_km = self.co2_g / (self.distance_m / 1000.0) if self.distance_m > 0 else None
        record = {"id": zone_id, "start_m": lo, "end_m": hi, "co2_g": self.co2_g, "distance_m": self.distance_m,
                  "co2_g_per_km": per_km}  # fmt: skip
        if timeline:
            record["timeline"] = [asdict(r) for r in self.timeline]
        return record

    def observe(self, state: StepState, epoch: int) -> tuple[list[str], dict[str, tuple[str, ...]]]:
        flags = self.sim.opt_in_flags()
        lo, hi = self.stretch
        zone = list(zone_members(state.ids, state.x_m, lo, hi, flags))
        index = {v: i for i, v in enumerate(state.ids)}
        xs = np.array([state.x_m[index[v]] for v in zone])
        graph = v2v_graph(zone, xs, radio_ranges(zone, self.cfg, self.seed)) if zone else {}
        self.per = packet_error_rates(graph, dict(zip(zone, xs.tolist(), strict=True)), self.cfg.v2v.per)
        for gone in self.in_zone_before - set(zone):
            self.sim.release(gone)
            self.advice.pop(gone, None)
        self.in_zone_before = set(zone)
        if self.snapshot is None or len(zone) > len(self.snapshot["zone"]):
            self.snapshot = {
                "t_s": state.time_s, "ids": list(state.ids), "x_m": state.x_m.tolist(), "lane": state.lane.tolist(),
                "zone": zone, "graph": {k: list(v) for k, v in graph.items()},
            }  # fmt: skip
        return zone, graph

    def speed_error(self, state: StepState) -> float | None:
        """Mean |speed - advised speed| (km/h) over the cars that held advice during the step
        just done (only compliant cars ever hold it); None if none did. Call it before
        :meth:`observe`, which releases the cars that left the zone."""
        # Only this zone's cars (in a corridor the next zone's are its own); a car holds advice
        # only while in the zone, so for one zone this is every car that holds it.
        errors = [abs(v - a) for vid, v in zip(state.ids, state.speed_mps.tolist(), strict=True)
                  if vid in self.in_zone_before and (a := self.sim.advised_speed(vid)) is not None]  # fmt: skip
        return 3.6 * sum(errors) / len(errors) if errors else None

    def publish(self, state: StepState, epoch: int, zone: list[str], graph: dict[str, tuple[str, ...]]) -> None:
        assert self.rt is not None
        cov_end = self.stretch[1]
        start = -math.inf if self.checkin_from_m is None else self.checkin_from_m
        flags = self.sim.opt_in_flags()
        # Participants: opted-in cars on the road that have not passed the zone yet (checked in),
        # in a corridor only those past the previous zone (the rest are that zone's).
        participants = {v: t for v, t, x in zip(state.ids, state.type_ids, state.x_m, strict=True)
                        if flags.get(v) and start <= x < cov_end}  # fmt: skip
        # run and ts: receivers tell this run's epochs from a replay of an earlier run's.
        fresh = {"run": self.run, "ts": time.time()}
        positions = {"epoch": epoch, "t": state.time_s, "participants": participants,
                     "x": dict(zip(state.ids, state.x_m.tolist(), strict=True)), **fresh}  # fmt: skip
        self.rt.publish_report(topics.positions(self.rt.zone), "positions", positions)
        body = {"epoch": epoch, "t": state.time_s, "members": zone, "out": {k: list(v) for k, v in graph.items()},
                **fresh}  # fmt: skip
        if self.per:
            body["per"] = self.per  # the emulated radio's loss per edge (vehicles drop frames by it)
        data = reports.pack(self.rt.keys.identity, "graph", self.rt.zone, body)
        if self.set_latest_graph is not None:
            self.set_latest_graph(data)  # before the put: whoever asks after seeing it gets it
        self.rt.publish(topics.graph(self.rt.zone), data)

    def pump(self, timeout: float, *, until_first: bool = False) -> None:
        """Take reports and advice off the inbox for up to ``timeout`` s; with ``until_first``,
        return as soon as something arrived (and whatever else is already queued is taken)."""
        assert self.rt is not None
        deadline = time.monotonic() + timeout
        while True:
            item = self.rt.next_item(max(deadline - time.monotonic(), 0.0))
            if item is None:
                return
            self._on_item(item)
            if until_first:
                deadline = 0.0
            if time.monotonic() >= deadline:
                # drain what is already there without waiting
                while (more := self.rt.next_item(0.0)) is not None:
                    self._on_item(more)
                return

    def _on_item(self, item: Item) -> None:
        assert self.rt is not None
        decoded = self.rt.decode_report(item, "report") if item.tag == "report" else self.rt.decode_advice(item)
        if decoded is None:
            return
        sender, body = decoded
        role = self.rt.roles.get(sender)
        if item.tag == "report" and sender == self.base_id and role == "base":
            self.reports[body["epoch"]] = body
        elif item.tag == "advice" and sender == item.key.split("/")[-2] and role == "vehicle":
            if not self.newest.admit(sender, body["r"]):
                self.rt.count("stale_advice", f"advice of round {body['r']} from {sender}: it had a newer one")
                return
            self.advice[sender] = (body["r"], body["speed"])
        else:
            self.rt.count("role", f"{item.tag} from {sender}, a {role} node, on {item.key}")

    def wait_round(self, epoch: int) -> dict[str, Any] | None:
        """Lockstep: wait for this epoch's final report (ok or empty), then its members' advice."""
        deadline = time.monotonic() + ROUND_WAIT_S
        while time.monotonic() < deadline:
            rep = self.reports.get(epoch)
            if rep is not None and rep["status"] in ("ok", "empty"):
                break
            self.pump(min(0.05, max(deadline - time.monotonic(), 0.0)), until_first=True)
        else:
            return self.reports.get(epoch)
        if rep["status"] == "ok":
            members, rid = set(rep["members"]), int(rep["r"])
            grace = time.monotonic() + ADVICE_GRACE_S
            while time.monotonic() < grace and any(self.advice.get(m, (-1, 0.0))[0] != rid for m in members):
                self.pump(0.02, until_first=True)
        return rep

    def apply(self, zone: list[str], rec: StepRecord) -> None:
        by_speed: dict[float, list[str]] = {}
        for vid in zone:
            if vid in self.advice:
                by_speed.setdefault(self.advice[vid][1], []).append(vid)
        for kmh, ids in by_speed.items():
            rec.applied += len(self.sim.apply_advice(ids, kmh / 3.6))
        if by_speed:
            rec.advised_kmh = max(by_speed, key=lambda k: len(by_speed[k]))


def _sender_is(expected: str) -> Callable[[str, str], bool]:
    """A :meth:`NodeRuntime.only_from` rule: frames from ``expected`` alone."""
    return lambda _key, sender: sender == expected


def _summary(sim: HighwaySim) -> dict[str, Any]:
    records = [
        {"id": r.vehicle_id, "type": r.type_id, "class": r.emission_class, "co2_g": r.co2_g, "distance_m": r.distance_m,
         "travel_time_s": r.travel_time_s, "opted_in": r.opted_in, "compliant": r.compliant}
        for r in sim.records()
    ]  # fmt: skip
    return {"summary": sim.summary().as_dict(), "cars": records}


def _baseline_mode(args: argparse.Namespace) -> str:
    if args.static_limit is not None and not (args.static_limit > 0 and math.isfinite(args.static_limit)):
        raise ConfigError(f"--static-limit: must be a speed > 0 km/h, got {args.static_limit}")
    if args.static_limit is not None and args.smooth_compliant:
        raise ConfigError("--static-limit and --smooth-compliant are separate comparisons: pick one")
    if args.static_limit is not None:
        return "static-limit"
    return "smooth-compliant" if args.smooth_compliant else "baseline"


def zone_bridges(sim: HighwaySim, cfg: HighwayConfig, seed: int, config: Path) -> list[tuple[str, Bridge]]:
    """One :class:`Bridge` per zone along the road, sharing the simulation: the corridor's
    ``[[zones]]``, or the one zone of ``[zone]`` over ``[coverage]``."""
    spans = cfg.zones or cfg.spans(load_zone(config).zone)
    out, before = [], None
    for span in spans:
        out.append((span.id, Bridge(sim, cfg, seed, span=span if cfg.zones else None, checkin_from_m=before)))
        before = span.end_m if cfg.zones else None
    return out


def merged_step(recs: list[StepRecord]) -> StepRecord:
    """The whole road's step from its zones' (one zone: that zone's own record)."""
    if len(recs) == 1:
        return recs[0]
    applied = [r for r in recs if r.advised_kmh is not None and r.applied]
    advised = sum(r.advised_kmh * r.applied for r in applied if r.advised_kmh is not None) / sum(
        r.applied for r in applied) if applied else None  # fmt: skip
    errors = [r.compliant_speed_error_kmh for r in recs if r.compliant_speed_error_kmh is not None]
    statuses = {r.status for r in recs}
    return StepRecord(
        recs[0].t_s, recs[0].epoch, recs[0].on_road, sum(r.in_zone for r in recs),
        status="ok" if "ok" in statuses else next(iter(sorted(statuses))), members=sum(r.members for r in recs),
        advised_kmh=advised, applied=sum(r.applied for r in recs), wait_ms=max(r.wait_ms for r in recs),
        compliant_speed_error_kmh=float(np.mean(errors)) if errors else None,
    )  # fmt: skip


def corridor_snapshot(state: StepState, views: list[tuple[str, list[str], dict[str, tuple[str, ...]]]],
                      best: dict[str, Any] | None) -> dict[str, Any] | None:  # fmt: skip
    """The step with the most zone members over all zones: every car, each zone's members
    (``zones``) and the union of the zones' graphs; ``best`` if it had as many."""
    total = sum(len(members) for _, members, _ in views)
    if best is not None and total <= len(best["zone"]):
        return best
    return {
        "t_s": state.time_s, "ids": list(state.ids), "x_m": state.x_m.tolist(), "lane": state.lane.tolist(),
        "zone": [v for _, members, _ in views for v in members], "zones": {z: list(m) for z, m, _ in views},
        "graph": {k: list(v) for _, _, graph in views for k, v in graph.items()},
    }  # fmt: skip


def run(args: argparse.Namespace) -> int:
    log = lifecycle.setup_logging(args.log_level, node="bridge")
    lifecycle.install_signal_handlers()

    def body() -> int:
        cfg = load_highway_config(args.config)
        scen = cfg.scenario
        seed = scen.seed if args.seed is None else args.seed
        duration = scen.duration_s if args.duration is None else args.duration
        if not duration > 0:
            raise ConfigError(f"--duration: must be > 0, got {duration}")
        files = build_scenario(scen, args.cache or args.out.parent / "scenario-cache")
        steps = round(duration / scen.step_length_s)
        t0 = time.monotonic()
        with HighwaySim(files, seed=seed, opt_in_rate=cfg.participation.opt_in_rate,
                        compliance_rate=cfg.participation.compliance_rate) as sim:  # fmt: skip
            zones = zone_bridges(sim, cfg, seed, args.config)
            timeline: list[StepRecord] = []
            snapshot: dict[str, Any] | None = None
            if args.no_advice:
                mode = _baseline_mode(args)
                lifecycle.ready("bridge", mode=mode, steps=steps)
                for epoch in range(1, steps + 1):
                    state = sim.step()
                    recs, views = [], []
                    for zone_id, bridge in zones:
                        bridge.tally(state)
                        members, graph = bridge.observe(state, epoch)
                        rec = StepRecord(state.time_s, epoch, len(state.ids), len(members))
                        if args.static_limit is not None:
                            rec.applied = len(sim.apply_limit(members, args.static_limit / 3.6))
                        if args.smooth_compliant:
                            rec.applied = len(sim.smooth(members))
                        bridge.timeline.append(rec)
                        recs.append(rec)
                        views.append((zone_id, members, graph))
                    timeline.append(merged_step(recs))
                    if len(zones) > 1:
                        snapshot = corridor_snapshot(state, views, snapshot)
                result = {"mode": mode, "static_limit_kmh": args.static_limit, **_summary(sim)}
            else:
                result, timeline, snapshot = _advised(args, zones, steps, log)
        result.update(
            duration_s=duration,
            seed=seed,
            wall_s=time.monotonic() - t0,
            snapshot=snapshot if len(zones) > 1 else zones[0][1].snapshot,
            timeline=[asdict(r) for r in timeline],
            zones=[bridge.zone_record(zone_id, timeline=len(zones) > 1) for zone_id, bridge in zones],
        )
        write_json(args.out, result)
        return 0

    return lifecycle.run_node(body, log=log)


def _advised(
    args: argparse.Namespace, zones: list[tuple[str, Bridge]], steps: int, log: Any
) -> tuple[dict[str, Any], list[StepRecord], dict[str, Any] | None]:
    """The closed loop; (the run's JSON so far, the road's timeline, a corridor's snapshot)."""
    if args.key is None:
        raise ConfigError("--key: the bridge needs its key file unless --no-advice")
    if args.static_limit is not None or args.smooth_compliant:
        raise ConfigError("--static-limit and --smooth-compliant go with --no-advice (they replace the advice)")
    keys = load(args.key)
    corridor = len(zones) > 1
    if not corridor:
        zones = [(load_zone(args.config).zone, zones[0][1])]
    config = zconfig.build_config(zconfig.options_from_args(args, mode="client"))
    timeline: list[StepRecord] = []
    snapshot: dict[str, Any] | None = None
    run = new_run_id()  # one per start, every zone's
    with lifecycle.open_session(config) as session:
        for zone_id, bridge in zones:
            bridge.run = run
            # One runtime per zone on the one session: each zone's keys, signatures and seals.
            rt = NodeRuntime(session, zone_id, keys, log)
            bridge.rt = rt
            bridge.base_id = station_ids(zone_id)[0] if corridor else args.base_id
            rt.subscribe(topics.report(rt.zone), "report")
            rt.subscribe(topics.advice(rt.zone, "*", keys.identity.node_id), "advice")
            # Known senders: a report only from the zone's base, an advice only from the vehicle
            # its key names; anyone else's frames are refused, not parked.
            rt.only_from("report", _sender_is(bridge.base_id))
            rt.only_from("advice", lambda key, sender: sender == key.split("/")[-2])
            rt.serve_certificate()  # the base and the launcher verify our graphs and positions
            bridge.set_latest_graph = rt.serve_latest(topics.graph(rt.zone))
            rt.ensure_keys([bridge.base_id])
        first = zones[0][1]
        lifecycle.ready("bridge", mode="realtime" if args.realtime else "lockstep", steps=steps, zone=zones[0][0],
                        zones=[z for z, _ in zones])  # fmt: skip
        dt = first.cfg.scenario.step_length_s
        next_wall = time.monotonic()
        for epoch in range(1, steps + 1):
            state = first.sim.step()
            recs, views = [], []
            for zone_id, bridge in zones:
                bridge.tally(state)
                error = bridge.speed_error(state)
                members, graph = bridge.observe(state, epoch)
                bridge.publish(state, epoch, members, graph)
                recs.append(StepRecord(state.time_s, epoch, len(state.ids), len(members),
                                       compliant_speed_error_kmh=error))  # fmt: skip
                views.append((zone_id, members, graph))
            w0 = time.monotonic()
            if args.realtime:
                next_wall += dt
                while True:  # at least once, also when the step is late: what came is applied
                    left = max(next_wall - time.monotonic(), 0.0)
                    for _, bridge in zones:
                        bridge.pump(min(left / len(zones), 0.02))
                    if time.monotonic() >= next_wall:
                        break
            else:
                # Every zone's round of this step runs at once; wait for each in turn.
                for (_, bridge), rec, (_, members, _) in zip(zones, recs, views, strict=True):
                    rep = bridge.wait_round(epoch) if members else None
                    if rep is not None:
                        rec.status, rec.round_id, rec.members = rep["status"], int(rep["r"]), len(rep["members"])
            wait_ms = (time.monotonic() - w0) * 1e3
            for (_, bridge), rec, (_, members, _) in zip(zones, recs, views, strict=True):
                rec.wait_ms = wait_ms
                bridge.apply(members, rec)
                bridge.timeline.append(rec)
            timeline.append(merged_step(recs))
            if corridor:
                snapshot = corridor_snapshot(state, views, snapshot)
    rejected: Counter[str] = Counter()
    for _, bridge in zones:
        assert bridge.rt is not None
        rejected.update(bridge.rt.rejected)
    result = {"mode": "realtime" if args.realtime else "lockstep", **_summary(first.sim), "rejected": dict(rejected)}
    return result, timeline, snapshot
