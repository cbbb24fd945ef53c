"""The plots ``mpccsas bench`` writes next to bench.json, from the finished document.

- ``latency_vs_n.png``: round latency (p50, with the p99 as a thin line above it) by N of the
  bare fan-out floor, the protocol skeleton and the round (``round_latency``), log y.
- ``time_to_advice.png``: seconds to one advice by N on a log axis: one MPC-CSAS round (p50 of
  ``round_latency``, and the rounds ``mpyc`` compared with), MPyC's secure sum and arg-min
  (``mpyc``), and DP-CSAS over the network per step size when bench.json has a ``dpcsas``
  section (``{N: [{mu, iterations, wall_s, messages}], speedup}``); left out when it has none.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
from matplotlib.ticker import NullFormatter, ScalarFormatter

LATENCY_PNG = "latency_vs_n.png"
ADVICE_PNG = "time_to_advice.png"
SERIES = (("floor", "bare fan-out floor", "tab:gray"), ("skeleton", "protocol skeleton", "tab:blue"),
          ("round", "MPC-CSAS round", "tab:red"))  # fmt: skip


def write(doc: dict[str, Any], out: Path) -> list[str]:
    """Draw the plots that ``doc`` has data for into ``out``; the file names written."""
    out.mkdir(parents=True, exist_ok=True)
    written = []
    if any(e.get("round_p50") is not None for e in doc.get("round_latency") or []):
        latency_vs_n(doc["round_latency"], out / LATENCY_PNG)
        written.append(LATENCY_PNG)
    if time_to_advice(doc, out / ADVICE_PNG):
        written.append(ADVICE_PNG)
    return written


def latency_vs_n(entries: list[dict[str, Any]], path: Path) -> None:
    fig, ax = plt.subplots(figsize=(7, 4.5))
    for key, label, color in SERIES:
        points = [(e["N"], e[f"{key}_p50"], e[f"{key}_p99"]) for e in entries if e[f"{key}_p50"] is not None]
        if not points:
            continue
        ns, p50, p99 = zip(*points, strict=True)
        ax.plot(ns, p50, "o-", color=color, label=f"{label} p50")
        ax.plot(ns, p99, ":", color=color, linewidth=1, label=f"{label} p99")
    ax.set_xlabel("vehicles N (one process each)")
    ax.set_ylabel("round latency, ms")
    ax.set_yscale("log")
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=8)
    ax.set_title("announce to the last member's result, same router")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def _dpcsas_points(section: Any) -> dict[float, list[tuple[int, float, bool]]]:
    """``{mu_fraction: [(N, wall_s, converged), ...]}`` from a ``dpcsas`` section: the step size
    as a fraction of its bound (mu itself depends on N); a capped run's ``projected_wall_s``
    where it has one. Entries of other shapes are ignored."""
    out: dict[float, list[tuple[int, float, bool]]] = {}
    if not isinstance(section, dict):
        return out
    for key, runs in section.items():
        if not str(key).isdigit() or not isinstance(runs, list):
            continue
        for r in runs:
            if not isinstance(r, dict) or not isinstance(r.get("wall_s"), (int, float)):
                continue
            frac = r.get("mu_fraction", r.get("mu"))
            if frac is None:
                continue
            converged = r.get("converged", True) is not False
            wall = r["wall_s"] if converged else r.get("projected_wall_s") or r["wall_s"]
            out.setdefault(float(frac), []).append((int(key), float(wall), converged))
    return {frac: sorted(points) for frac, points in out.items()}


def time_to_advice(doc: dict[str, Any], path: Path) -> bool:
    """Draw ``time_to_advice.png``; False (nothing written) if there is no data for it."""
    rounds = {e["N"]: e["round_p50"] / 1e3 for e in doc.get("round_latency") or [] if e.get("round_p50")}
    mpyc = doc.get("mpyc") or []
    for e in mpyc:
        if e.get("round_p50_ms"):
            rounds.setdefault(e["N"], e["round_p50_ms"] / 1e3)
    measured = [(e["N"], e["wall_s"]) for e in mpyc if e.get("wall_s") is not None]
    dpcsas = _dpcsas_points(doc.get("dpcsas"))
    if not rounds and not measured and not dpcsas:
        return False
    fig, ax = plt.subplots(figsize=(7, 4.5))
    if rounds:
        ns = sorted(rounds)
        ax.plot(ns, [rounds[n] for n in ns], "o-", color="tab:red", label="MPC-CSAS: one round (p50)")
    if measured:
        ns_m, walls = zip(*sorted(measured), strict=True)
        ax.plot(ns_m, walls, "s-", color="tab:green", label="MPyC: secure sum + arg-min")
    dp_colours = ["tab:blue", "tab:orange", "tab:purple", "tab:brown", "tab:grey"]  # not MPyC's green
    for i, (frac, points) in enumerate(sorted(dpcsas.items(), reverse=True)):
        ns_d, walls_d, _ = zip(*points, strict=True)
        (line,) = ax.plot(ns_d, walls_d, "^--", color=dp_colours[i % len(dp_colours)],
                          label=f"DP-CSAS over the network, mu = {frac:g} x bound")  # fmt: skip
        for n, wall, ok in points:  # hollow: capped, the wall time projected from its iterations
            if not ok:
                ax.plot([n], [wall], "^", color=line.get_color(), markerfacecolor="white")
    if any(not ok for p in dpcsas.values() for _, _, ok in p):
        ax.plot([], [], "^", color="grey", markerfacecolor="none", label="DP-CSAS capped: projected")
    ax.set_xlabel("vehicles / parties N (one process each)")
    ax.set_ylabel("time to advice, s")
    ax.set_yscale("log")
    ax.set_xscale("log")
    ax.set_xticks(sorted({*rounds, *(n for n, _ in measured), *(n for p in dpcsas.values() for n, _, _ in p)}))
    ax.xaxis.set_major_formatter(ScalarFormatter())
    ax.xaxis.set_minor_formatter(NullFormatter())
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=8)
    ax.set_title("time to one advice, M = 100")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return True
