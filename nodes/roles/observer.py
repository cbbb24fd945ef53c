"""The launcher's view of a zone: round reports, the advice vehicles adopted, bytes per round.

The observer is a zenoh client with its own (observer) certificate; it verifies the signatures
of reports and advice before using them. Bytes per round come from the nodes themselves (the
base reports aggregate and control bytes, each vehicle the bytes of the shares it put), so the
observer does not have to receive every share. With ``sniff=True`` it subscribes to
``mpccsas/<zone>/**`` instead and, like the router, sees every payload (sealed shares stay
opaque) and counts the bytes on the wire itself; that doubles the router's traffic, so
latency measurements leave it off.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Any

from mpccsas import codec
from mpccsas.errors import MpccsasError
from mpccsas.messages import Kind
from nodes.net import topics
from nodes.net.freshness import NewestRound
from nodes.net.runtime import Item, NodeRuntime

BYTE_CLASS = {Kind.SHARE: "shares", Kind.AGGREGATE: "aggregates", Kind.ANNOUNCE: "control",
              Kind.RESULT: "control", Kind.ABORT: "control"}  # fmt: skip


@dataclass(slots=True)
class RoundView:
    round_id: int
    report: dict[str, Any] | None = None
    advice: dict[str, dict[str, Any]] = field(default_factory=dict)
    bytes: dict[str, int] = field(default_factory=lambda: {"shares": 0, "aggregates": 0, "control": 0})
    messages: dict[str, int] = field(default_factory=lambda: {"shares": 0, "aggregates": 0, "control": 0})
    reported_at: float = 0.0

    @property
    def members(self) -> list[str]:
        return list(self.report["members"]) if self.report else []

    def adopted(self) -> tuple[float | None, bool, float | None]:
        """What the members adopted: (the common advised speed or None, whether every member
        reported the same one, ms from the announce to the last member's result).

        Speeds are compared to 1e-9 km/h: every member decodes the same grid point."""
        if self.report is None or self.report["status"] != "ok":
            return None, True, None
        members = self.members
        speeds = {round(self.advice[m]["speed"], 9) for m in members if m in self.advice}
        times = [self.advice[m]["t"] for m in members if m in self.advice]
        agree = len(speeds) == 1 and set(self.advice) >= set(members)
        advised = next(iter(speeds)) if len(speeds) == 1 else None
        latency = (max(times) - self.report["t_announce"]) * 1e3 if times else None
        return advised, agree, latency

    def complete(self) -> bool:
        """Reported, and (for an ok round) every member's advice is in."""
        if self.report is None:
            return False
        return self.report["status"] != "ok" or set(self.advice) >= set(self.members)


class Observer:
    def __init__(self, rt: NodeRuntime, base_id: str, *, sniff: bool = False) -> None:
        self.rt = rt
        self.base_id = base_id
        self.sniff = sniff
        self.last_announced = -1
        self.rounds: dict[int, RoundView] = {}
        self.newest = NewestRound()
        """The highest round of advice taken per vehicle: an older round's is refused."""
        # Vehicles seal their advice to us: they fetch our certificate.
        rt.serve_certificate()
        if sniff:
            rt.subscribe(f"{topics.zone_root(rt.zone)}/**", "zone")
        else:
            rt.subscribe(topics.report(rt.zone), "report")
            rt.subscribe(topics.advice(rt.zone, "*", rt.keys.identity.node_id), "advice")
        # ``advice/<vehicle>/<us>`` is that vehicle's alone: nobody else's advice is parked.
        rt.only_from("advice", lambda key, sender: sender == _advice_vehicle(key))

    @property
    def rejected(self) -> dict[str, int]:
        """What the observer refused, by reason (its runtime's counters)."""
        return self.rt.rejected

    def view(self, round_id: int) -> RoundView:
        v = self.rounds.get(round_id)
        if v is None:
            v = self.rounds[round_id] = RoundView(round_id)
        return v

    def poll(self, timeout: float) -> bool:
        """Handle what arrived within ``timeout`` s; True if anything did."""
        deadline = time.monotonic() + timeout
        got = False
        while True:
            item = self.rt.next_item(max(deadline - time.monotonic(), 0.0))
            if item is None:
                return got
            got = True
            try:
                self.handle(item)
            except Exception:  # a bug, not the peer's doing: count it, keep observing
                self.rt.counters.add("internal")
                self.rt.log.exception("observer: internal error on a %s frame", item.tag)
            if time.monotonic() >= deadline:
                return got

    def handle(self, item: Item) -> None:
        """Account for one item seen under the zone (other topics are ignored)."""
        parts = item.key.split("/")
        what = parts[2] if len(parts) > 2 else ""
        if what == "base" and len(parts) > 3:
            what = parts[3]  # announce | result
        if what in ("share", "aggregate", "announce", "result"):
            try:
                env = codec.decode_envelope(item.payload)
                # An aggregate's body is sealed to the base station: count it in the latest round.
                round_id = self.last_announced if env.kind is Kind.AGGREGATE else (
                    codec.decode_body(env.kind, env.body).round_id)  # fmt: skip
            except MpccsasError:
                self.rt.count("malformed")
                return
            if env.kind is Kind.ANNOUNCE:
                self.last_announced = max(self.last_announced, round_id)
            cls = BYTE_CLASS[env.kind]
            v = self.view(round_id)
            v.bytes[cls] += len(item.payload)
            v.messages[cls] += 1
        elif what in ("report", "advice"):
            decoded = self.rt.decode_report(item, what) if what == "report" else self.rt.decode_advice(item)
            if decoded is None:
                return
            sender, body = decoded
            if what == "report" and sender == self.base_id and self.rt.roles.get(sender) == "base":
                v = self.view(body["r"])
                v.report = body
                v.reported_at = time.monotonic()
                if not self.sniff:
                    v.bytes["aggregates"] = _count(body, "aggregate_bytes")
                    v.bytes["control"] = _count(body, "control_bytes")
                    v.messages["aggregates"] = len(body["members"]) + (1 if body.get("dummy") else 0)
                    v.messages["control"] = 2 if body["status"] in ("ok", "aborted") else 0
            elif what == "advice" and sender == _advice_vehicle(item.key) and self.rt.roles.get(sender) == "vehicle":
                if not self.newest.admit(sender, body["r"]):
                    self.rt.count("stale_advice", f"advice of round {body['r']} from {sender}: it had a newer one")
                    return
                v = self.view(body["r"])
                if sender not in v.advice and not self.sniff:
                    v.bytes["shares"] += _count(body, "share_bytes")
                    v.messages["shares"] += _count(body, "share_count")
                v.advice[sender] = body
            else:
                self.rt.count("role", f"{what} from {sender} on {item.key}")


def _advice_vehicle(key: str) -> str:
    """The vehicle an ``advice/<vehicle>/<recipient>`` key names."""
    parts = key.split("/")
    return parts[-2] if len(parts) >= 2 else ""


def _count(body: dict[str, Any], key: str) -> int:
    """An optional non-negative int field of a verified report (0 if absent or malformed)."""
    value = body.get(key, 0)
    return value if type(value) is int and value >= 0 else 0
