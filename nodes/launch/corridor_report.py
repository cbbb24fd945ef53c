"""The corridor demo's report.json and plots: the demo's, plus one entry per zone and the
handovers.

report.json is the one-zone demo's (nodes/launch/demo_report.py) over every zone's rounds
together, plus ``zones: [{id, start_m, end_m, rounds, members_max, latency_ms, co2}]`` (``rounds``
as the report's own ``{completed, aborted, not_matching_grid_oracle}``, ``latency_ms``
``{p50, p99, max}``, ``co2`` the zone's ``{baseline_g_per_km, advised_g_per_km, saving_pct}``:
what the cars emitted inside the zone over the distance they drove there), and the handovers as
the vehicle processes report them: ``handovers`` (count), ``handovers_lost_round`` (the vehicle
was seated in a round of the zone it left that had not ended: that round aborts, and is re-run
without it), ``handovers_seen`` (the zone changes in the bridge's positions, which the vehicles
should have followed), ``handover_ms`` (closing the old zone's session to the new zone's member
token, p50/p99) and ``handovers_by_zone`` (``"A->B": count``). Every round in
``rounds_detail`` names its ``zone``.
"""

from __future__ import annotations

import json
from collections import Counter
from pathlib import Path
from typing import Any

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np

from mpccsas.emissions import CostModel
from nodes.launch.demo_report import build_report, draw_plots, off_oracle
from nodes.launch.fleet import Fleet
from nodes.net.lifecycle import EVENT_PREFIX
from nodes.net.zone_config import ZoneConfig
from nodes.roles.observer import RoundView
from nodes.sumo.highway_config import HighwayConfig

ZONE_COLOURS = ("tab:blue", "tab:orange", "tab:green", "tab:red", "tab:purple", "tab:brown", "tab:pink")


def _pct(values: list[float], q: float) -> float:
    return float(np.percentile(values, q)) if values else float("nan")


def handover_events(fleet: Fleet) -> list[dict[str, Any]]:
    """Every vehicle process's ``handover`` events, with ``vehicle`` and ``ms`` (from its
    handover event to its ``zone`` event: the old session closed, the new one's token declared)."""
    out: list[dict[str, Any]] = []
    for name, proc in fleet.procs.items():
        if name in fleet.services:
            continue
        pending: dict[str, Any] | None = None
        for line in proc.stdout_lines():
            if not line.startswith(EVENT_PREFIX):
                continue
            try:
                record = json.loads(line[len(EVENT_PREFIX) :])
            except ValueError:
                continue
            if not isinstance(record, dict):
                continue
            if record.get("event") == "handover":
                pending = {"vehicle": name, **{k: record.get(k) for k in ("from", "to", "epoch", "lost_round", "t")}}
                out.append(pending)
            elif record.get("event") == "zone" and pending is not None:
                t0, t1 = pending.get("t"), record.get("t")
                if isinstance(t0, float) and isinstance(t1, float):
                    pending["ms"] = (t1 - t0) * 1e3
                pending = None
    return out


def _zone_co2(baseline: dict[str, Any], advised: dict[str, Any], zone_id: str) -> dict[str, float | None]:
    def per_km(run: dict[str, Any]) -> float | None:
        return next((z["co2_g_per_km"] for z in run.get("zones", []) if z["id"] == zone_id), None)

    b, a = per_km(baseline), per_km(advised)
    saving = 100.0 * (1.0 - a / b) if a is not None and b else None
    return {"baseline_g_per_km": b, "advised_g_per_km": a, "saving_pct": saving}


def build_corridor_report(
    *,
    scenario: str,
    cfg: HighwayConfig,
    zones: list[ZoneConfig],
    seed: int,
    duration: float,
    baseline: dict[str, Any],
    advised: dict[str, Any],
    views: dict[str, dict[int, RoundView]],
    car_type: dict[str, str],
    cost_models: dict[str, CostModel],
    fleet: Fleet,
    wall_s: float,
    handovers: list[dict[str, Any]],
    handovers_seen: int,
) -> dict[str, Any]:
    # Round ids are each base station's own (clock based): zones can share one. The demo's
    # report takes one id space, so the rounds go in under fresh keys and get theirs back after.
    merged: dict[int, RoundView] = {}
    origin: dict[int, tuple[str, int]] = {}
    for zone in zones:
        for rid, view in sorted(views.get(zone.zone, {}).items()):
            origin[len(merged)] = (zone.zone, rid)
            merged[len(merged)] = view
    report = build_report(
        scenario=scenario, cfg=cfg, zone=zones[0], seed=seed, duration=duration, baseline=baseline,
        advised=advised, views=merged, car_type=car_type, cost_models=cost_models, fleet=fleet, wall_s=wall_s,
    )  # fmt: skip
    for row in report["rounds_detail"]:
        row["zone"], row["round"] = origin[row["round"]]
    spans = {s.id: s for s in cfg.zones}
    report["zones"] = []
    for zone in zones:
        rows = [r for r in report["rounds_detail"] if r["zone"] == zone.zone]
        ok = [r for r in rows if r["status"] == "ok"]
        lat = [r["latency_ms"] for r in ok if r.get("latency_ms") is not None]
        wrong = [r for r in ok if off_oracle(r)]
        span = spans[zone.zone]
        report["zones"].append({
            "id": zone.zone, "start_m": span.start_m, "end_m": span.end_m,
            "rounds": {"completed": len(ok), "aborted": sum(1 for r in rows if r["status"] == "aborted"),
                       "not_matching_grid_oracle": len(wrong)},
            "members_max": max((r["members"] for r in ok), default=0),
            "latency_ms": {"p50": _pct(lat, 50), "p99": _pct(lat, 99), "max": max(lat, default=float("nan"))},
            "co2": _zone_co2(baseline, advised, zone.zone),
        })  # fmt: skip
    ms = [h["ms"] for h in handovers if "ms" in h]
    report["handovers"] = len(handovers)
    report["handovers_lost_round"] = sum(1 for h in handovers if h.get("lost_round") is True)
    report["handovers_seen"] = handovers_seen
    report["handover_ms"] = {"p50": _pct(ms, 50), "p99": _pct(ms, 99), "max": max(ms, default=float("nan"))}
    report["handovers_by_zone"] = dict(sorted(Counter(f"{h['from']}->{h['to']}" for h in handovers).items()))
    report["coverage_m"] = [[s.start_m, s.end_m] for s in cfg.zones]
    return report


def draw_corridor_plots(report: dict[str, Any], baseline: dict[str, Any], advised: dict[str, Any],
                        out: Path) -> list[Path]:  # fmt: skip
    """The demo's plots, with the advice over time per zone and the snapshot's zones shaded."""
    flat = {**report, "coverage_m": [report["coverage_m"][0][0], report["coverage_m"][-1][1]]}
    paths = draw_plots(flat, baseline, advised, out)
    zones = {z["id"]: z for z in advised.get("zones", [])}
    colours = {z["id"]: ZONE_COLOURS[i % len(ZONE_COLOURS)] for i, z in enumerate(report["zones"])}

    fig, (ax, ax2) = plt.subplots(2, 1, figsize=(9, 6), sharex=True)
    for z in report["zones"]:
        tl = zones.get(z["id"], {}).get("timeline", [])
        t = [s["t_s"] for s in tl]
        ax.plot(t, [s["advised_kmh"] if s["advised_kmh"] is not None else np.nan for s in tl], "-",
                color=colours[z["id"]], label=f"zone {z['id']}")  # fmt: skip
        ax2.plot(t, [s["members"] for s in tl], "-", color=colours[z["id"]], alpha=0.7)
        ax2.plot(t, [s["in_zone"] for s in tl], ":", color=colours[z["id"]], alpha=0.7)
    ax.set_ylabel("advised speed (km/h)")
    ax.legend(loc="lower right", fontsize=8)
    ax.set_title("advised speed per zone; below, round members (solid) and opted-in cars in the zone (dotted)")
    ax2.set_xlabel("simulated time (s)")
    ax2.set_ylabel("cars")
    fig.tight_layout()
    fig.savefig(paths[0], dpi=110)
    plt.close(fig)

    snap = advised.get("snapshot") or baseline.get("snapshot")
    fig, ax = plt.subplots(figsize=(13, 3.5))
    for z in report["zones"]:
        ax.axvspan(z["start_m"], z["end_m"], alpha=0.12, color=colours[z["id"]], label=f"zone {z['id']}")
    if snap:
        pos = dict(zip(snap["ids"], zip(snap["x_m"], snap["lane"], strict=True), strict=True))
        member_zone = {v: zid for zid, members in snap.get("zones", {}).items() for v in members}
        for src, outs in snap["graph"].items():
            for dst in outs:
                (x0, y0), (x1, y1) = pos[src], pos[dst]
                ax.annotate("", xy=(x1, y1), xytext=(x0, y0),
                            arrowprops={"arrowstyle": "->", "alpha": 0.25, "lw": 0.6})  # fmt: skip
        ax.scatter([p[0] for p in pos.values()], [p[1] for p in pos.values()], s=14, zorder=3,
                   c=[colours.get(member_zone.get(v, ""), "tab:gray") for v in pos])  # fmt: skip
        ax.set_title(f"t = {snap['t_s']:.0f} s: {len(member_zone)} opted-in cars in the zones (coloured by zone) "
                     "and who hears whom")  # fmt: skip
    ax.legend(loc="upper right", fontsize=8)
    ax.set_xlabel("position along the motorway (m)")
    ax.set_yticks(range(report["lanes"]))
    ax.set_ylabel("lane")
    fig.tight_layout()
    fig.savefig(paths[3], dpi=110)
    plt.close(fig)
    return paths
