"""What a road operator would do instead of the advice, on the same seed and demand.

Besides the no-advice baseline and the advised run, ``mpccsas demo`` runs (``--compare``, the
default) three bridge runs without any protocol:

- a static zone limit at the advised run's time-weighted mean advised speed, obeyed by the same
  compliant cars (a variable speed limit sign: a limit, below which they drive as they like);
- a static limit at ``--static-limit`` (default 100 km/h);
- no limit at all, but the compliant cars stop dawdling in the zone (SUMO's sigma 0): the part
  of the advice's saving that comes from driving smoothly rather than from the speed.

:func:`entries` turns each run's summary into report.json's ``compare`` rows; :func:`plot`
draws CO2 saving against travel-time cost (one labelled point each) and the per-class bars.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np

DEFAULT_STATIC_LIMIT_KMH = 100.0


def mean_advised_kmh(advised: dict[str, Any]) -> float | None:
    """The advised run's mean advised speed over the steps that applied advice (every step is
    one step length, so this is the time-weighted mean); None if none did."""
    speeds = [s["advised_kmh"] for s in advised["timeline"] if s.get("advised_kmh") is not None and s["applied"]]
    return float(np.mean(speeds)) if speeds else None


def variants(mean_kmh: float | None, static_kmh: float) -> list[tuple[str, str, list[str]]]:
    """(name, file stem, extra bridge arguments) of each comparison run."""
    runs = []
    if mean_kmh is not None:
        runs.append((f"static limit {mean_kmh:.0f} km/h (the mean advice)", "static-mean",
                     ["--static-limit", f"{mean_kmh:.1f}"]))  # fmt: skip
    runs.append((f"static limit {static_kmh:.0f} km/h", "static-fixed", ["--static-limit", repr(static_kmh)]))
    runs.append(("no advice, compliant cars smooth (sigma 0)", "smooth", ["--smooth-compliant"]))
    return runs


def entry(name: str, run: dict[str, Any], baseline: dict[str, Any]) -> dict[str, Any]:
    """One ``compare`` row: CO2 per km (total and by class), mean travel time of completed
    trips, throughput (completed trips per hour), and both against the baseline in percent."""
    total, base = run["summary"]["total"], baseline["summary"]["total"]
    duration_h = run["duration_s"] / 3600.0

    def change(a: float | None, b: float | None) -> float | None:
        if a is None or b is None or not b or math.isnan(a) or math.isnan(b):
            return None
        return 100.0 * (a - b) / b

    saving = change(total["co2_g_per_km"], base["co2_g_per_km"])
    return {
        "name": name,
        "mode": run["mode"],
        "static_limit_kmh": run.get("static_limit_kmh"),
        "co2_g_per_km": total["co2_g_per_km"],
        "by_class": {t: g["co2_g_per_km"] for t, g in run["summary"]["by_type"].items()},
        "travel_time_s": total["mean_travel_time_s"],
        "throughput_veh_per_h": total["completed"] / duration_h if duration_h else None,
        "co2_saving_pct": None if saving is None else 0.0 - saving,
        "travel_time_cost_pct": change(total["mean_travel_time_s"], base["mean_travel_time_s"]),
    }


def plot(rows: list[dict[str, Any]], path: Path) -> Path:
    """CO2 saving against travel-time cost, one labelled point per variant; per-class bars."""
    fig, (ax, bars) = plt.subplots(1, 2, figsize=(13, 4.8), gridspec_kw={"width_ratios": [1, 1.3]})
    for k, row in enumerate(rows):
        x, y = row["travel_time_cost_pct"], row["co2_saving_pct"]
        if x is None or y is None:
            continue
        ax.scatter([x], [y], s=40, color=f"C{k}")
        ax.annotate(row["name"], (x, y), textcoords="offset points", xytext=(5, 4), fontsize=7)
    ax.margins(x=0.35, y=0.15)  # room for the labels
    ax.axhline(0.0, color="grey", lw=0.6)
    ax.axvline(0.0, color="grey", lw=0.6)
    ax.set_xlabel("mean travel time of completed trips vs no advice (%)")
    ax.set_ylabel("CO2 saved per km vs no advice (%)")
    ax.set_title("what each option buys, and what it costs")
    classes = sorted({c for row in rows for c in row["by_class"]})
    width = 0.8 / max(len(rows), 1)
    xs = np.arange(len(classes))
    for k, row in enumerate(rows):
        heights = [row["by_class"].get(c) or 0.0 for c in classes]
        bars.bar(xs + (k - (len(rows) - 1) / 2) * width, heights, width, label=row["name"], color=f"C{k}")
    bars.set_xticks(xs, classes)
    bars.set_ylabel("CO2 (g/km, SUMO)")
    bars.set_title("CO2 per km by vehicle class")
    top = max((v or 0.0 for row in rows for v in row["by_class"].values()), default=1.0)
    bars.set_ylim(0.0, 1.45 * top if top > 0 else 1.0)  # the legend sits above the bars
    bars.legend(fontsize=7, loc="upper left", ncol=2)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path
