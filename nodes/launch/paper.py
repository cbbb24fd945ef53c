"""`mpccsas paper`: reproduce the paper's three cases; write paper.json and the figures."""

from __future__ import annotations

import argparse
import time
from pathlib import Path
from typing import Any

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np

from mpccsas.experiments import paper
from nodes.net.output import console, write_json


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--out", type=Path, default=Path("out/paper"), help="output folder (default out/paper)")
    parser.add_argument("--seed", type=int, default=2024, help="seed of the shares and keys (default 2024)")


def _error_figure(case: dict[str, Any], title: str, path: Path) -> None:
    p = case["_plot"]
    speeds = p["speeds"]
    fig, (ax_real, ax_ring, ax_base) = plt.subplots(3, 1, figsize=(8, 10), sharex=True)
    for sender, (looker, est) in sorted(p["views_real"].items()):
        ax_real.plot(speeds, est - p["truth"][sender], label=f"{looker} about {sender}")
    ax_real.axhline(0.0, color="k", lw=0.6)
    ax_real.set_ylabel("estimate - truth (g/km)")
    ax_real.set_title("local estimated error, paper's real-valued splitting")
    ax_real.legend(fontsize=7, ncol=2)
    for sender, (looker, est) in sorted(p["views_ring"].items()):
        ax_ring.semilogy(speeds, np.abs(est - p["truth"][sender]), label=f"{looker} about {sender}")
    ax_ring.set_ylabel("|estimate - truth| (g/km)")
    ax_ring.set_title("local estimated error, ring shares in Z_2^64 (uniform noise)")
    ax_base.plot(speeds, p["total"], "k-", lw=2, label="ground truth sum f_i")
    ax_base.plot(speeds, p["base_curve"], "r--", lw=1.5, label="aggregate seen by the base station")
    s_hat = case["advised_speed_kmh"]
    ax_base.axvline(s_hat, color="g", ls=":", label=f"advised {s_hat:.2f} km/h")
    ax_base.set_xlabel("speed (km/h)")
    ax_base.set_ylabel("cost (g/km)")
    ax_base.set_title("aggregated curve at the base station")
    ax_base.legend(fontsize=8)
    fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def _accuracy_figure(case: dict[str, Any], path: Path) -> None:
    rows = case["accuracy"]
    ms = [r["M"] for r in rows]
    fig, ax = plt.subplots(figsize=(7, 4))
    ax.plot(ms, [100 * r["speed_accuracy"] for r in rows], "o-", label="speed accuracy 1-|s-s*|/s*")
    ax.plot(ms, [100 * r["cost_accuracy"] for r in rows], "s-", label="cost accuracy F(s*)/F(s)")
    ax.set_xlabel("grid points M")
    ax.set_ylabel("accuracy (%)")
    ax.set_title(f"case 3: {case['vehicles']} vehicles, s* = {case['true_optimum_kmh']:.2f} km/h")
    ax.set_ylim(min(90.0, ax.get_ylim()[0]), 100.5)
    ax.grid(alpha=0.3)
    ax.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def run(args: argparse.Namespace) -> int:
    out: Path = args.out
    out.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    with console.status("running the paper's three cases through the role machines"):
        result = paper(seed=args.seed)
    cases = result["cases"]
    _error_figure(cases["1"], "case 1: six vehicles, ring, M=100, g(x)=x", out / "case1_local_error.png")
    _error_figure(cases["2"], "case 2: six vehicles, ring, M=100, g(x)=2x+10", out / "case2_local_error.png")
    _accuracy_figure(cases["3"], out / "case3_accuracy.png")
    for key in ("1", "2"):
        cases[key].pop("_plot")
    result["wall_s"] = time.perf_counter() - t0
    write_json(out / "paper.json", result)
    for key in ("1", "2"):
        c = cases[key]
        console.print(
            f"case {key}: advised {c['advised_speed_kmh']:.2f} km/h, optimum {c['true_optimum_kmh']:.2f}, "
            f"cost accuracy {100 * c['cost_accuracy']:.4f}%, neighbour error real "
            f"{c['local_estimate_error']['real']:.2f} vs ring {c['local_estimate_error']['ring']:.2e}, "
            f"base sees truth: {c['base_station_curve_equals_truth']}"
        )
    worst = min(cases["3"]["accuracy"], key=lambda r: r["speed_accuracy"])
    console.print(
        f"case 3: {cases['3']['vehicles']} vehicles, "
        f"worst speed accuracy {100 * worst['speed_accuracy']:.2f}% at M={worst['M']}"
    )
    console.print(f"wrote {out / 'paper.json'} and 3 figures in {result['wall_s']:.1f} s")
    return 0
