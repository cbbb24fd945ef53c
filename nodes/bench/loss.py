"""The ``loss`` section of ``mpccsas bench``: rounds on a lossy radio hop, real processes.

For each loss rate p a fleet of N vehicle processes (group masks, a random graph of out-degree
3, M=100) runs with ``--v2v-loss p``: every vehicle and the dummy drop each incoming share,
group key and nack with probability p, and the nacks get them back. Per p: how many rounds
completed (``complete_pct``), how many ok rounds advised a speed other than the oracle's
(``wrong``: must be 0), the latency and what the nodes counted on the radio hop.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

from nodes.bench import fleet as bench_fleet

OUT_DEGREE = 3


def entry(p: float, n: int, got: dict[str, Any]) -> dict[str, Any]:
    """One bench.json ``loss`` entry from :func:`nodes.bench.fleet.measure_rounds`'s result."""
    ok, aborted = got["rounds"], got["aborted_rounds"]
    v2v = got["v2v"]
    return {
        "p": p, "n": n, "rounds": ok + aborted, "ok": ok, "aborted": aborted,
        "complete_pct": round(100.0 * ok / (ok + aborted), 2) if ok + aborted else None,
        "wrong": got["wrong_rounds"], "p50_ms": got["p50_ms"], "p99_ms": got["p99_ms"],
        "lost_frames": sum(v for k, v in v2v.items() if k.startswith("v2v_lost_")),
        "nacks_sent": v2v.get("nacks_sent", 0), "resent": v2v.get("resent", 0),
        "startup_s": got["startup_s"], "wall_s": got["wall_s"],
    }  # fmt: skip


def measure(
    endpoint: str,
    n: int,
    ps: Sequence[float],
    *,
    rounds: int,
    period_s: float,
    workdir: Path,
    log_level: str,
    attempt: Callable[[str, Callable[[], dict[str, Any]]], dict[str, Any] | None],
    step: Callable[[str], None],
) -> list[dict[str, Any]]:
    """The ``loss`` entries, one per p (a p whose fleet failed is left out; ``attempt`` records why)."""
    entries = []
    for i, p in enumerate(ps):
        step(f"lossy radio: {n} vehicle processes, --v2v-loss {p:g}, {rounds} rounds")
        zone = bench_fleet.zone_toml(f"bench-loss-{i}", n, period_s, mask="group", out_degree=OUT_DEGREE)

        def run(p: float = p, zone: str = zone, i: int = i) -> dict[str, Any]:
            return bench_fleet.measure_rounds(
                endpoint, n, express=True, rounds=rounds, warmup=0, period_s=period_s,
                workdir=workdir / f"loss-{i}", log_level=log_level, v2v_loss=p, zone_text=zone,
            )  # fmt: skip

        got = attempt(f"loss p={p:g} n={n}", run)
        if got is not None:
            e = entry(p, n, got)
            step(f"  {e['complete_pct']}% of {e['rounds']} rounds complete, {e['wrong']} wrong, "
                 f"p50 {e['p50_ms']:.0f} ms, {e['lost_frames']} frames lost, {e['resent']} resent")  # fmt: skip
            entries.append(e)
    return entries
