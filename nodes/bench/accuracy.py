"""bench.json ``accuracy``: the paper's case 3 (20 vehicles of each Table I type on a ring)
against the true continuous optimum, one round at M = 10, 20, ..., 100 beside a round at M = 10
and its refinement (mpccsas/refine.py) at m = 10: what the second round buys and costs; and the
vertex advice (mpccsas/vertex.py) at the smallest and largest M and at 10 + 10.

Every row runs over the fake link with the real codec, signatures and sealing, all machines in
this process. Rows: ``{M, refine, vertex, speed_accuracy, cost_accuracy, bytes}`` (``bytes``: every frame
of the round, or of both rounds, as sent), plus ``mask``, ``advised_speed_kmh``, ``messages``,
``wall_ms`` (the round or both rounds run in this process on one core, the deployment's first
round, which pays the key agreements, left out), ``true_optimum_kmh`` and, in refined rows,
``refine_m``, ``span`` and ``bytes_vs_m100``, ``wall_vs_m100`` (over the M = 100 row's).
"""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence
from typing import Any

import numpy as np

from mpccsas import optimum
from mpccsas.basestation import BaseStationMachine, RoundParams
from mpccsas.experiments import BASE_ID, paper_fleet
from mpccsas.fakelink import FakeLink, RoundOutcome, make_keyrings
from mpccsas.graph import Digraph
from mpccsas.grid import SpeedGrid
from mpccsas.messages import MaskMode
from mpccsas.refine import Refine
from mpccsas.sharing import numpy_source
from mpccsas.vehicle import VehicleMachine

MS = (10, 20, 30, 40, 50, 60, 70, 80, 90, 100)
REFINE = Refine(10, 0.5)
"""Half a first-grid step each side (configs/paper_case3_refine.toml's terms)."""
MAPPING = (2.0, 10.0)
SEED = 2024


def _deploy(per_type: int, params: RoundParams, seed: int) -> tuple[FakeLink, list[str]]:
    fleet = paper_fleet(per_type)
    ids = [v for v, _ in fleet]
    rng = np.random.default_rng(seed)
    keyrings = make_keyrings([*ids, BASE_ID], rng)
    draw = numpy_source(rng)
    machines = {v: VehicleMachine(v, BASE_ID, model, keyrings[v], draw) for v, model in fleet}
    return FakeLink(BaseStationMachine(BASE_ID, params), keyrings, dict(machines)), ids


def _speed(outcome: RoundOutcome, n: int) -> float:
    """The one advice of a complete round; RuntimeError otherwise (never a wrong figure)."""
    speeds = {a.speed_kmh for a in outcome.advice.values()}
    if outcome.decided is None or len(outcome.advice) != n or outcome.rejected or len(speeds) != 1:
        raise RuntimeError(f"fake-link round did not complete: failed={outcome.failed} rejected={outcome.rejected}")
    return speeds.pop()


def _row(per_type: int, m: int, mask: MaskMode, refine: Refine | None, vertex: bool, best: float) -> dict[str, Any]:
    params = RoundParams(grid=SpeedGrid(5.0, 140.0, m), mask=mask, affine_a=MAPPING[0], affine_b=MAPPING[1],
                         refine=refine, vertex=vertex)  # fmt: skip
    link, ids = _deploy(per_type, params, SEED + m)
    graph = Digraph.ring(ids)
    models = [mdl for _, mdl in paper_fleet(per_type)]
    outcomes: list[RoundOutcome] = []
    wall = 0.0
    for _ in range(2):  # the first run pays the one-off key agreements: timed is the second
        t0 = time.perf_counter()
        first, second = link.run_refined(ids, graph)
        wall = time.perf_counter() - t0
        outcomes = [first] if second is None else [first, second]
    if refine is not None and len(outcomes) != 2:
        raise RuntimeError("the refinement round was not started")
    speed = _speed(outcomes[-1], len(ids))
    row: dict[str, Any] = {
        "M": m, "refine": refine is not None, "vertex": vertex, "mask": mask.value, "advised_speed_kmh": speed,
        "speed_accuracy": optimum.speed_accuracy(speed, best),
        "cost_accuracy": optimum.cost_accuracy(models, speed, best),
        "bytes": sum(sum(o.bytes_by_kind.values()) for o in outcomes),
        "messages": sum(sum(o.messages_by_kind.values()) for o in outcomes), "wall_ms": wall * 1e3,
    }  # fmt: skip
    if refine is not None:
        row.update(refine_m=refine.m, span=refine.span)
    return row


def measure(
    per_type: int = 20, ms: Sequence[int] = MS, progress: Callable[[str], object] | None = None
) -> list[dict[str, Any]]:
    """The ``accuracy`` rows (see the module docstring). ``per_type``: vehicles per type."""
    models = [mdl for _, mdl in paper_fleet(per_type)]
    best = optimum.continuous_optimum(models, 5.0, 140.0).speed_kmh
    plans: list[tuple[int, MaskMode, Refine | None, bool]] = [(m, MaskMode.AFFINE, None, False) for m in ms]
    plans += [(REFINE.m, MaskMode.AFFINE, REFINE, False), (REFINE.m, MaskMode.GROUP_PERMUTED, REFINE, False)]
    # The vertex (mpccsas/vertex.py) beside the grid: the smallest and largest grids, and 10 + 10.
    plans += [(min(ms), MaskMode.AFFINE, None, True), (max(ms), MaskMode.AFFINE, None, True),
              (REFINE.m, MaskMode.AFFINE, REFINE, True)]  # fmt: skip
    rows = []
    for m, mask, refine, vertex in plans:
        if progress is not None:
            what = f"M={m}{f' + {refine.m}' if refine else ''} ({mask.value}{', vertex' if vertex else ''})"
            progress(f"accuracy: {what}")
        rows.append({**_row(per_type, m, mask, refine, vertex, best), "true_optimum_kmh": best})
    widest = next((r for r in rows if r["M"] == max(ms) and not r["refine"] and not r["vertex"]), None)
    for r in rows:
        if r["refine"] and widest is not None:
            r["bytes_vs_m100"] = r["bytes"] / widest["bytes"]
            r["wall_vs_m100"] = r["wall_ms"] / widest["wall_ms"]
    return rows
