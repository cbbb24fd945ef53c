"""The paper's three experiments, run through the real role machines over the fake link.

Nothing here takes a shortcut formula: every advised speed comes out of a full round (announce,
sealed shares, signed aggregates, result) between :class:`VehicleMachine` instances and a
:class:`BaseStationMachine`. The results are plain data; nodes/launch/paper.py writes them and draws
the figures.

Local estimated error (the paper's Fig. 3/4 upper plots): what an out-neighbour would infer
about the sender's cost from the one share it received. It knows the sender's out-degree (the
paper assumes deg+ is public) and the public mapping, so its natural estimate is
``(k * share - b) / a`` with ``k = deg+ + 1``. For the paper's real-valued splitting this is
informative (the share is a random fraction of the value); for ring shares the decoded share is
uniform noise of magnitude ~2^63 / 2^F.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray

from . import codec, optimum
from .auth import Keyring
from .basestation import BaseStationMachine, RoundParams
from .binding import Binding
from .dpcsas import run_dpcsas
from .emissions import TABLE_I, CostModel
from .fakelink import FakeLink, RoundOutcome, make_keyrings
from .graph import Digraph
from .grid import SpeedGrid
from .messages import Arithmetic, MaskMode
from .ring import FixedPoint
from .sharing import numpy_source
from .vehicle import VehicleMachine

F64 = NDArray[np.float64]
BASE_ID = "base"
PAPER_TYPES = tuple(TABLE_I)


@dataclass(slots=True)
class RecordingSealer:
    """A Keyring wrapper that remembers the plaintext of every share it opens (the
    recipient's view), so the experiment can measure what a neighbour could infer."""

    inner: Keyring
    opened: dict[str, bytes] = field(default_factory=dict)

    @property
    def zone(self) -> str:
        return self.inner.zone

    def seal(self, bound: Binding, plaintext: bytes) -> bytes:
        return self.inner.seal(bound, plaintext)

    def unseal(self, expected: Binding, sealed: bytes, *, check_announce: bool = True) -> bytes:
        plain = self.inner.unseal(expected, sealed, check_announce=check_announce)
        self.opened[expected.sender] = plain
        return plain


@dataclass(frozen=True, slots=True)
class RoundRun:
    outcome: RoundOutcome
    advised_speed_kmh: float
    base_curve: F64
    views: dict[str, tuple[str, F64]]
    """sender -> (the out-neighbour that looked, its estimate of the sender's cost curve)."""


def paper_fleet(per_type: int) -> list[tuple[str, CostModel]]:
    """Vehicles ``<type>-<n>`` in the paper's order: all types for n=1, then n=2, ..."""
    return [(f"{t}-{n}", TABLE_I[t]) for n in range(1, per_type + 1) for t in PAPER_TYPES]


def run_round(
    fleet: Sequence[tuple[str, CostModel]],
    graph: Digraph,
    params: RoundParams,
    rng: np.random.Generator,
) -> RoundRun:
    """One full round over the fake link; raises RuntimeError if it did not complete."""
    ids = [v for v, _ in fleet]
    keyrings = make_keyrings([*ids, BASE_ID], rng)
    sealers = {v: RecordingSealer(keyrings[v]) for v in ids}
    draw = numpy_source(rng)
    parts = {v: VehicleMachine(v, BASE_ID, model, sealers[v], draw, real_rng=rng) for v, model in fleet}
    base = BaseStationMachine(BASE_ID, params)
    outcome = FakeLink(base, keyrings, dict(parts), shuffle=rng).run_round(ids, graph)
    if outcome.decided is None or len(outcome.advice) != len(ids) or outcome.rejected:
        raise RuntimeError(f"round did not complete: failed={outcome.failed} rejected={outcome.rejected[:3]}")
    speeds = {a.speed_kmh for a in outcome.advice.values()}
    if len(speeds) != 1:
        raise RuntimeError(f"vehicles disagree on the advice: {sorted(speeds)}")
    curve = base.aggregate_curve()
    assert curve is not None
    fixed = FixedPoint(params.frac_bits)
    views: dict[str, tuple[str, F64]] = {}
    for recipient, sealer in sealers.items():
        for sender, plain in sealer.opened.items():
            vec = codec.decode_vector(plain)
            arr = vec.array()
            value = fixed.decode(arr) if params.arithmetic is Arithmetic.RING else np.asarray(arr, np.float64)
            k = graph.out_degree(sender) + 1
            views[sender] = (recipient, (k * value - params.affine_b) / params.affine_a)
    return RoundRun(outcome, speeds.pop(), curve, views)


def _mean_rel_error(views: dict[str, tuple[str, F64]], truth: dict[str, F64]) -> float:
    errs = [np.mean(np.abs(est - truth[v]) / np.abs(truth[v])) for v, (_, est) in views.items()]
    return float(np.mean(errs))


def small_case(mapping: tuple[float, float], seed: int, m: int = 100) -> dict[str, Any]:
    """Cases 1 and 2: one vehicle per type, ring 1 -> ... -> 6 -> 1, M points on [5, 140]."""
    fleet = paper_fleet(1)
    ids = [v for v, _ in fleet]
    models = [mdl for _, mdl in fleet]
    grid = SpeedGrid(5.0, 140.0, m)
    graph = Digraph.ring(ids)
    a, b = mapping
    speeds = grid.speeds()
    truth = {v: mdl(speeds) for v, mdl in fleet}
    total = np.sum(np.stack(list(truth.values())), axis=0)
    runs: dict[str, RoundRun] = {}
    for ar in (Arithmetic.RING, Arithmetic.REAL):
        params = RoundParams(grid=grid, arithmetic=ar, mask=MaskMode.AFFINE, affine_a=a, affine_b=b)
        runs[ar.value] = run_round(fleet, graph, params, np.random.default_rng(seed))
    ring_run = runs["ring"]
    best = optimum.continuous_optimum(models, grid.lo_kmh, grid.hi_kmh)
    s_hat = ring_run.advised_speed_kmh
    _, oracle_speed = optimum.grid_optimum(models, grid)
    fixed = FixedPoint(16)
    return {
        "vehicles": len(fleet),
        "M": m,
        "mapping": [a, b],
        "graph": "ring",
        "advised_speed_kmh": s_hat,
        "advised_speed_real_splitting_kmh": runs["real"].advised_speed_kmh,
        "grid_optimum_kmh": oracle_speed,
        "true_optimum_kmh": best.speed_kmh,
        "speed_accuracy": optimum.speed_accuracy(s_hat, best.speed_kmh),
        "cost_accuracy": optimum.cost_accuracy(models, s_hat, best.speed_kmh),
        "local_estimate_error": {
            "real": _mean_rel_error(runs["real"].views, truth),
            "ring": _mean_rel_error(ring_run.views, truth),
        },
        "base_station_curve_equals_truth": bool(
            np.allclose(ring_run.base_curve, total, rtol=0.0, atol=len(fleet) * fixed.resolution())
        ),
        "bytes": dict(ring_run.outcome.bytes_by_kind),
        "_plot": {
            "speeds": speeds,
            "truth": truth,
            "total": total,
            "base_curve": ring_run.base_curve,
            "views_real": runs["real"].views,
            "views_ring": ring_run.views,
        },
    }


def accuracy_case(
    ms: Sequence[int], seed: int, per_type: int = 20, mapping: tuple[float, float] = (2.0, 10.0)
) -> dict[str, Any]:
    """Case 3: ``per_type`` vehicles of each type on a ring, accuracy against M."""
    fleet = paper_fleet(per_type)
    ids = [v for v, _ in fleet]
    models = [mdl for _, mdl in fleet]
    graph = Digraph.ring(ids)
    best = optimum.continuous_optimum(models, 5.0, 140.0)
    rows = []
    for m in ms:
        params = RoundParams(grid=SpeedGrid(5.0, 140.0, m), affine_a=mapping[0], affine_b=mapping[1])
        run = run_round(fleet, graph, params, np.random.default_rng(seed + m))
        s_hat = run.advised_speed_kmh
        rows.append(
            {
                "M": m,
                "advised_speed_kmh": s_hat,
                "grid_optimum_kmh": optimum.grid_optimum(models, params.grid)[1],
                "speed_accuracy": optimum.speed_accuracy(s_hat, best.speed_kmh),
                "cost_accuracy": optimum.cost_accuracy(models, s_hat, best.speed_kmh),
                "bytes_per_share": run.outcome.bytes_by_kind["share"] // max(run.outcome.messages_by_kind["share"], 1),
            }
        )
    return {"vehicles": len(fleet), "mapping": list(mapping), "true_optimum_kmh": best.speed_kmh, "accuracy": rows}


def dpcsas_baseline(mu_fractions: Sequence[float] = (0.9, 0.5, 0.25), tol: float = 1e-4) -> dict[str, Any]:
    """DP-CSAS on case 1's fleet and ring: iterations it needs, against MPC-CSAS's one round."""
    fleet = paper_fleet(1)
    ids = [v for v, _ in fleet]
    models = [mdl for _, mdl in fleet]
    # Digraph.adjacency is "i sends to j"; DP-CSAS mixes over "i hears j".
    hears = Digraph.ring(ids).adjacency().T
    best = optimum.continuous_optimum(models, 5.0, 140.0)
    runs = []
    for frac in mu_fractions:
        res = run_dpcsas(
            models, hears, s0=np.linspace(30.0, 120.0, len(ids)), lo=5.0, hi=140.0, mu_fraction=frac, tol=tol
        )
        runs.append(
            {"mu_fraction": frac, "mu": res.mu, "iterations": res.iterations, "converged": res.converged,
             "speed_kmh": res.mean_speed, "error_kmh": abs(res.mean_speed - best.speed_kmh)}
        )  # fmt: skip
    return {"vehicles": len(ids), "tol": tol, "true_optimum_kmh": best.speed_kmh, "runs": runs, "mpc_csas_rounds": 1}


def paper(seed: int = 2024, ms: Sequence[int] = (10, 20, 30, 40, 50, 60, 70, 80, 90, 100)) -> dict[str, Any]:
    """All three cases plus the DP-CSAS baseline. Keys starting with '_' hold plot data."""
    return {
        "seed": seed,
        "cases": {
            "1": small_case((1.0, 0.0), seed),
            "2": small_case((2.0, 10.0), seed),
            "3": accuracy_case(ms, seed),
        },
        "dpcsas": dpcsas_baseline(),
    }
