"""The demo's evaluation (report.json) and plots, from the runs' JSON and the observed rounds.

Accuracy is computed here, after the run, from the vehicles' own models (the same ones their
processes used): for each completed round, the true continuous optimum s* of its member set
against the advised speed s_hat: cost accuracy F(s*)/F(s_hat). Rounds whose members all have a
zero curve (electric cars) have no meaningful ratio and are left out of it.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np

from mpccsas.emissions import CostModel
from mpccsas.optimum import continuous_optimum, cost_accuracy, grid_optimum, total_cost
from mpccsas.vertex import grid_vertex
from nodes.launch.fleet import Fleet, oracle_tolerance
from nodes.net.zone_config import ZoneConfig
from nodes.roles.observer import RoundView
from nodes.sumo.highway_config import HighwayConfig


def off_oracle(row: dict[str, Any]) -> bool:
    """Whether an ok round's advice lies further from its oracle than the zone allows."""
    oracle = row.get("oracle_kmh")
    return oracle is not None and abs(row["advised_kmh"] - oracle) > row["oracle_tolerance_kmh"]


def _pct(values: list[float], q: float) -> float:
    return float(np.percentile(values, q)) if values else float("nan")


def _round_rows(views: dict[int, RoundView], car_type: dict[str, str], models: dict[str, CostModel],
                zone: ZoneConfig) -> list[dict[str, Any]]:  # fmt: skip
    rows = []
    grid = zone.round.grid
    for rid, v in sorted(views.items()):
        rep = v.report
        if rep is None or rep["status"] not in ("ok", "aborted"):
            continue
        members = list(rep["members"])
        row: dict[str, Any] = {"round": rid, "status": rep["status"], "members": len(members),
                               "member_ids": members, "epoch": rep["epoch"]}  # fmt: skip
        if rep["status"] == "ok":
            row["min_coalition"] = rep.get("min_coalition")
            row["exposed_to_base"] = list(rep.get("exposed_to_base", []))
            s_hat, _, row["latency_ms"] = v.adopted()
            row["advice_complete"] = set(v.advice) >= set(members)
            row["advised_kmh"] = s_hat
            ms = [models[car_type[m]] for m in members if m in car_type]
            if s_hat is not None and len(ms) == len(members):
                row["oracle_kmh"] = (grid_vertex if zone.round.vertex else grid_optimum)(ms, grid)[1]
                row["oracle_tolerance_kmh"] = oracle_tolerance(zone.round.vertex)
                best = continuous_optimum(ms, grid.lo_kmh, grid.hi_kmh)
                row["optimum_kmh"] = best.speed_kmh
                if float(total_cost(ms, np.array([best.speed_kmh]))[0]) > 0:
                    row["cost_accuracy"] = cost_accuracy(ms, s_hat, best.speed_kmh)
            row["bytes"] = dict(v.bytes)
        rows.append(row)
    return rows


def _co2_by_class(run: dict[str, Any]) -> dict[str, float | None]:
    return {t: g["co2_g_per_km"] for t, g in run["summary"]["by_type"].items()}


def build_report(*, scenario: str, cfg: HighwayConfig, zone: ZoneConfig, seed: int, duration: float,
                 baseline: dict[str, Any], advised: dict[str, Any], views: dict[int, RoundView],
                 car_type: dict[str, str], cost_models: dict[str, CostModel], fleet: Fleet,
                 wall_s: float) -> dict[str, Any]:  # fmt: skip
    rows = _round_rows(views, car_type, cost_models, zone)
    ok = [r for r in rows if r["status"] == "ok"]
    lat = [r["latency_ms"] for r in ok if r.get("latency_ms") is not None]
    accs = [r["cost_accuracy"] for r in ok if "cost_accuracy" in r]
    wrong = [r["round"] for r in ok if off_oracle(r)]
    b, a = baseline["summary"]["total"], advised["summary"]["total"]
    saving = 100.0 * (1.0 - a["co2_g_per_km"] / b["co2_g_per_km"]) if b["co2_g_per_km"] else float("nan")
    return {
        "scenario": scenario,
        "duration_s": duration,
        "seed": seed,
        "mode": advised["mode"],
        "vehicles": {
            "checked_in": fleet.started_counts["vehicles"],
            "checked_out": fleet.checked_out,
            "max_members": max((r["members"] for r in ok), default=0),
            "on_road_max": max((s["on_road"] for s in advised["timeline"]), default=0),
        },
        "rounds": {
            "completed": len(ok),
            "aborted": sum(1 for r in rows if r["status"] == "aborted"),
            "not_matching_grid_oracle": len(wrong),
        },
        "latency_ms": {"p50": _pct(lat, 50), "p99": _pct(lat, 99), "max": max(lat, default=float("nan"))},
        "accuracy": {
            "mean_cost_accuracy": float(np.mean(accs)) if accs else float("nan"),
            "min_cost_accuracy": float(np.min(accs)) if accs else float("nan"),
            "rounds": len(accs),
        },
        "co2": {
            "baseline_g_per_km": b["co2_g_per_km"],
            "advised_g_per_km": a["co2_g_per_km"],
            "saving_pct": saving,
            "baseline_by_class": _co2_by_class(baseline),
            "advised_by_class": _co2_by_class(advised),
            "compliant_advised_g_per_km": advised["summary"]["compliant"]["co2_g_per_km"],
        },
        "travel_time": {"baseline_s": b["mean_travel_time_s"], "advised_s": a["mean_travel_time_s"]},
        "bytes_per_round": {
            k: float(np.mean([r["bytes"][k] for r in ok])) if ok else 0.0 for k in ("shares", "aggregates", "control")
        },
        "privacy": {
            # the smallest coalition (base station + neighbours) that could expose a member
            "min_coalition": min((r["min_coalition"] for r in ok if r.get("min_coalition")), default=None),
            "rounds_with_a_member_exposed_to_the_base_alone": sum(1 for r in ok if r.get("exposed_to_base")),
            # member-rounds the base left out because the vehicles' policy would refuse them
            # (no vehicle to share with, or too few members): the base's own running count
            "member_rounds_sat_out": max((_int(v.report, "sat_out") for v in views.values() if v.report), default=0),
        },
        "mask": zone.round.mask.value,
        "coverage_m": [cfg.coverage.start_m, cfg.coverage.end_m],
        "lanes": cfg.scenario.road.lanes,
        "wall_s": wall_s,
        "car_type": dict(sorted(car_type.items())),
        "rounds_detail": rows,
    }


def draw_plots(report: dict[str, Any], baseline: dict[str, Any], advised: dict[str, Any], out: Path) -> list[Path]:
    paths = [out / "advice_over_time.png", out / "co2_by_class.png", out / "latency_hist.png", out / "snapshot.png"]
    tl = advised["timeline"]
    t = [s["t_s"] for s in tl]
    fig, ax = plt.subplots(figsize=(9, 4))
    ax.plot(t, [s["advised_kmh"] if s["advised_kmh"] is not None else np.nan for s in tl], "b-", label="advised speed")
    ax.set_xlabel("simulated time (s)")
    ax.set_ylabel("advised speed (km/h)", color="b")
    ax2 = ax.twinx()
    ax2.plot(t, [s["members"] for s in tl], "g-", alpha=0.6, label="round members")
    ax2.plot(t, [s["in_zone"] for s in tl], "g:", alpha=0.6, label="opted-in cars in zone")
    ax2.set_ylabel("cars", color="g")
    ax2.legend(loc="lower right", fontsize=8)
    ax.set_title("advised speed and members over time")
    fig.tight_layout()
    fig.savefig(paths[0], dpi=110)
    plt.close(fig)

    classes = sorted(report["co2"]["baseline_by_class"])
    base = [report["co2"]["baseline_by_class"][c] or 0.0 for c in classes]
    adv = [report["co2"]["advised_by_class"].get(c) or 0.0 for c in classes]
    x = np.arange(len(classes))
    fig, ax = plt.subplots(figsize=(8, 4.5))
    ax.bar(x - 0.2, base, 0.4, label="baseline (no advice)")
    ax.bar(x + 0.2, adv, 0.4, label="advised")
    for i, (b0, a0) in enumerate(zip(base, adv, strict=True)):
        label = f"{100 * (a0 / b0 - 1):+.1f}%" if b0 > 0 else "0 g/km"
        ax.text(i, max(b0, a0) * 1.02 + 5, label, ha="center", fontsize=9)
    ax.set_xticks(x, classes)
    ax.set_ylabel("CO2 (g/km), measured by SUMO")
    ax.set_title(f"CO2 per km by vehicle class: {report['co2']['saving_pct']:.1f}% saved over all cars")
    ax.legend(loc="upper left")
    fig.tight_layout()
    fig.savefig(paths[1], dpi=110)
    plt.close(fig)

    lat = [r["latency_ms"] for r in report["rounds_detail"] if r.get("latency_ms") is not None]
    fig, ax = plt.subplots(figsize=(7, 4))
    ax.hist(lat, bins=40, color="tab:purple")
    ax.axvline(report["latency_ms"]["p50"], color="k", ls="--", label=f"p50 {report['latency_ms']['p50']:.1f} ms")
    ax.set_xlabel("round latency: announce to the last member's advice (ms)")
    ax.set_ylabel("rounds")
    ax.legend()
    fig.tight_layout()
    fig.savefig(paths[2], dpi=110)
    plt.close(fig)

    snap = advised.get("snapshot") or baseline.get("snapshot")
    fig, ax = plt.subplots(figsize=(11, 3.5))
    if snap:
        pos = dict(zip(snap["ids"], zip(snap["x_m"], snap["lane"], strict=True), strict=True))
        zone = set(snap["zone"])
        for src, outs in snap["graph"].items():
            for dst in outs:
                (x0, y0), (x1, y1) = pos[src], pos[dst]
                ax.annotate("", xy=(x1, y1), xytext=(x0, y0),
                            arrowprops={"arrowstyle": "->", "alpha": 0.25, "lw": 0.6})  # fmt: skip
        xs = [p[0] for p in pos.values()]
        ys = [p[1] for p in pos.values()]
        colours = ["tab:red" if v in zone else "tab:gray" for v in pos]
        ax.scatter(xs, ys, c=colours, s=14, zorder=3)
        ax.axvspan(report["coverage_m"][0], report["coverage_m"][1], alpha=0.06, label="base station zone")
        ax.set_title(f"t = {snap['t_s']:.0f} s: {len(zone)} opted-in cars in the zone (red) and who hears whom")
        ax.legend(loc="upper right", fontsize=8)
    ax.set_xlabel("position along the highway (m)")
    ax.set_yticks(range(report["lanes"]))
    ax.set_ylabel("lane")
    fig.tight_layout()
    fig.savefig(paths[3], dpi=110)
    plt.close(fig)
    return paths


def _int(report: dict[str, Any], key: str) -> int:
    value = report.get(key, 0)
    return value if type(value) is int else 0
