"""The in-process sections of ``mpccsas bench``: no network, no child processes.

- :func:`mpc_vs_dpcsas`: one MPC-CSAS round through the fake link (real codec, sealing and
  signatures) against the DP-CSAS baseline on the same fleet and ring, both timed here, both
  compared with the exact continuous optimum.
- :func:`wire_bytes`: what one share costs on the wire, split into the vector payload and the
  overhead of the codec and the sealing, plus the sizes of the other frames; :func:`share_bytes`
  the same per grid size M.
- :func:`crypto_codec`: per-operation costs of the primitives a round is made of.

Times are wall clock (``time.perf_counter``) on whatever else the machine is doing; the callers
report them next to figures measured in the same run, never against fixed thresholds.
"""

from __future__ import annotations

import dataclasses
import statistics
import time
from collections.abc import Callable, Sequence
from typing import Any

import numpy as np

from mpccsas import codec, optimum
from mpccsas.auth import Keyring
from mpccsas.basestation import BaseStationMachine, RoundParams
from mpccsas.binding import NO_DIGEST, Binding
from mpccsas.dpcsas import run_dpcsas
from mpccsas.emissions import CostModel
from mpccsas.experiments import BASE_ID, paper_fleet
from mpccsas.fakelink import FakeLink, RoundOutcome, make_keyrings
from mpccsas.graph import Digraph
from mpccsas.grid import SpeedGrid
from mpccsas.messages import Aggregate, Announce, MaskMode, Message, Result, Seat, Share, Vector
from mpccsas.sharing import numpy_source
from mpccsas.vehicle import VehicleMachine
from nodes.net.zone_config import GraphConfig
from nodes.roles.topology import build_graph

PAPER_TYPE_COUNT = 6
MAPPING = (2.0, 10.0)
"""g(x) = 2x + 10, the paper's cases 2 and 3."""
S0_RANGE_KMH = (30.0, 120.0)
"""DP-CSAS starts from speeds spread evenly over this range, as in mpccsas.experiments."""
SEED = 2024


def paper_vehicles(n: int) -> list[tuple[str, CostModel]]:
    """``n`` Table I vehicles cycling the six types (R004, R005, ..., R019, R004, ...).

    Raises:
        ValueError: if ``n < 2`` (a ring needs two members).
    """
    if n < 2:
        raise ValueError(f"need at least 2 vehicles, got {n}")
    per_type = -(-n // PAPER_TYPE_COUNT)
    return paper_fleet(per_type)[:n]


def _params(m: int = 100) -> RoundParams:
    return RoundParams(grid=SpeedGrid(5.0, 140.0, m), affine_a=MAPPING[0], affine_b=MAPPING[1])


@dataclasses.dataclass(slots=True)
class _Link:
    """One fake-link deployment (keys, machines) reused across rounds, as nodes reuse theirs."""

    ids: list[str]
    graph: Digraph
    link: FakeLink
    keyrings: dict[str, Keyring]


def _fake_link(fleet: Sequence[tuple[str, CostModel]], params: RoundParams, rng: np.random.Generator) -> _Link:
    ids = [v for v, _ in fleet]
    keyrings = make_keyrings([*ids, BASE_ID], rng)
    draw = numpy_source(rng)
    machines = {v: VehicleMachine(v, BASE_ID, model, keyrings[v], draw) for v, model in fleet}
    base = BaseStationMachine(BASE_ID, params)
    return _Link(ids, Digraph.ring(ids), FakeLink(base, keyrings, dict(machines)), keyrings)


def _complete(outcome: RoundOutcome, n: int) -> float:
    """The one advised speed of a complete round; RuntimeError otherwise (never a wrong figure)."""
    speeds = {a.speed_kmh for a in outcome.advice.values()}
    if outcome.decided is None or len(outcome.advice) != n or outcome.rejected or len(speeds) != 1:
        raise RuntimeError(f"fake-link round did not complete: failed={outcome.failed} rejected={outcome.rejected}")
    return speeds.pop()


def _mpc(fleet: Sequence[tuple[str, CostModel]], rounds: int, best_kmh: float) -> dict[str, Any]:
    params = _params()
    deployment = _fake_link(fleet, params, np.random.default_rng(SEED))
    times: list[float] = []
    speed = 0.0
    outcome = RoundOutcome()
    # Round 0 pays the one-off X25519 precomputation per peer (cached in the keyring, as in a
    # node); it is reported apart, the answer time is the median of the rounds after it.
    for _ in range(rounds + 1):
        t0 = time.perf_counter()
        outcome = deployment.link.run_round(deployment.ids, deployment.graph)
        times.append(time.perf_counter() - t0)
        speed = _complete(outcome, len(fleet))
    return {
        "protocol_rounds": 1,
        "wall_s": statistics.median(times[1:]),
        "first_round_wall_s": times[0],
        "timed_rounds": rounds,
        "speed_kmh": speed,
        "error_kmh": abs(speed - best_kmh),
        "grid_optimum_kmh": optimum.grid_optimum([m for _, m in fleet], params.grid)[1],
        "grid_step_kmh": params.grid.step_kmh,
        "round_bytes_by_kind": dict(outcome.bytes_by_kind),
        "round_messages_by_kind": dict(outcome.messages_by_kind),
    }


def mpc_vs_dpcsas(
    ns: Sequence[int],
    *,
    mu_fractions: Sequence[float] = (0.9, 0.5, 0.25),
    tol: float = 1e-4,
    mpc_rounds: int = 5,
    progress: Callable[[str], None] = lambda _: None,
) -> dict[str, Any]:
    """MPC-CSAS (M=100, g(x)=2x+10, ring) against DP-CSAS on the same fleet and ring, per N.

    For each N: ``mpc`` (one round; ``wall_s`` the median of ``mpc_rounds`` fake-link rounds after
    a first one), ``dpcsas`` (one entry per mu fraction: iterations, convergence, wall time, the
    consensus speed and its error) and ``time_ratio_dpcsas_over_mpc`` per mu fraction. Errors are
    against :func:`mpccsas.optimum.continuous_optimum`. ``progress`` gets a line per step.

    Raises:
        RuntimeError: if a fake-link round does not complete with one agreed speed.
        ValueError, ConfigError: on a bad N, mu fraction or tol.
    """
    out: dict[str, Any] = {"mu_fractions": list(mu_fractions), "tol": tol, "M": 100, "mapping": list(MAPPING)}
    cases: list[dict[str, Any]] = []
    for n in ns:
        fleet = paper_vehicles(n)
        models = [m for _, m in fleet]
        best = optimum.continuous_optimum(models, 5.0, 140.0)
        progress(f"MPC-CSAS fake-link rounds, N={n}")
        mpc = _mpc(fleet, mpc_rounds, best.speed_kmh)
        # Digraph.adjacency is "i sends to j"; DP-CSAS mixes over "i hears j".
        # The adjacency is in sorted-id order; the models and s0 are in the fleet's order.
        ids = [v for v, _ in fleet]
        ring = Digraph.ring(ids)
        order = [ring.nodes.index(v) for v in ids]
        hears = ring.adjacency().T[np.ix_(order, order)]
        runs = []
        for frac in mu_fractions:
            progress(f"DP-CSAS N={n}, mu = {frac} x bound")
            t0 = time.perf_counter()
            res = run_dpcsas(
                models, hears, s0=np.linspace(*S0_RANGE_KMH, n), lo=5.0, hi=140.0, mu_fraction=frac, tol=tol
            )
            wall = time.perf_counter() - t0
            runs.append(
                {"mu_fraction": frac, "mu": res.mu, "iterations": res.iterations, "converged": res.converged,
                 "wall_s": wall, "speed_kmh": res.mean_speed, "error_kmh": abs(res.mean_speed - best.speed_kmh)}
            )  # fmt: skip
        ratios = {str(r["mu_fraction"]): r["wall_s"] / mpc["wall_s"] for r in runs}
        cases.append(
            {"n": n, "true_optimum_kmh": best.speed_kmh, "mpc": mpc, "dpcsas": runs,
             "time_ratio_dpcsas_over_mpc": ratios}
        )  # fmt: skip
    out["cases"] = cases
    return out


# ---------------------------------------------------------------- bytes on the wire


def _keyrings(ids: Sequence[str]) -> dict[str, Keyring]:
    return make_keyrings([*ids, BASE_ID], np.random.default_rng(SEED))


def _announce(n: int, m: int = 100) -> tuple[Announce, dict[str, Keyring], list[tuple[str, CostModel]]]:
    fleet = paper_vehicles(n)
    ids = [v for v, _ in fleet]
    base = BaseStationMachine(BASE_ID, _params(m))
    announce = base.start_round(ids, Digraph.ring(ids), 0.0)[0]
    assert isinstance(announce, Announce)
    return announce, _keyrings(ids), fleet


def _share_binding(ring: Keyring, sender: str, recipient: str) -> Binding:
    """Round 1 of the keyrings' zone; the digest's value does not change any size or cost."""
    return Binding("share", ring.zone, 1, sender, recipient, NO_DIGEST)


def _share_parts(m: int, rng: np.random.Generator) -> dict[str, int]:
    sender, recipient = "R004-1", "R005-1"
    keyrings = _keyrings([sender, recipient, BASE_ID])
    vector = Vector.of(rng.integers(0, 2**64, size=m, dtype=np.uint64))
    vec_map = codec.encode_vector(vector)
    sealed = keyrings[sender].seal(_share_binding(keyrings[sender], sender, recipient), vec_map)
    share = Share(1, sender, recipient, sealed)
    body = codec.encode_body(share)
    frame = keyrings[sender].pack(share)
    aggregate = keyrings[sender].pack(Aggregate(1, sender, vector, BASE_ID, NO_DIGEST))
    payload = len(vector.data)
    return {
        "M": m,
        "payload_bytes": payload,
        "vector_codec_bytes": len(vec_map) - payload,
        "sealing_bytes": len(sealed) - len(vec_map),
        "share_body_codec_bytes": len(body) - len(sealed),
        "envelope_bytes": len(frame) - len(body),
        "frame_bytes": len(frame),
        "overhead_bytes": len(frame) - payload,
        "aggregate_frame_bytes": len(aggregate),
    }


def wire_bytes(ms: Sequence[int] = (19, 100), announce_ns: Sequence[int] = (6, 120)) -> dict[str, Any]:
    """Bytes of one Share frame per grid size M, split as the codec builds it, and frame sizes.

    ``payload_bytes`` is the vector (8 M); the rest of ``frame_bytes`` is, in order of wrapping,
    ``vector_codec_bytes`` (the VEC map), ``sealing_bytes`` (binding header, nonce and MAC of
    crypto_box), ``share_body_codec_bytes`` (the share body map) and ``envelope_bytes`` (the
    envelope map). Ids are the paper's ``R004-1`` -> ``R005-1``, round id 1 (a longer id or a
    larger round id adds a few bytes). ``announce_frame_bytes`` is per fleet size on a ring.
    """
    rng = np.random.default_rng(SEED)
    announces = {}
    for n in announce_ns:
        announce, keyrings, _ = _announce(n)
        announces[str(n)] = len(keyrings[BASE_ID].pack(announce))
    return {
        "share": [_share_parts(m, rng) for m in ms],
        "announce_frame_bytes": announces,
        "ids": ["R004-1", "R005-1"],
        "round_id": 1,
    }


SHARE_MS = (10, 20, 50, 100, 136)


def share_bytes(ms: Sequence[int] = SHARE_MS) -> list[dict[str, Any]]:
    """bench.json ``bytes``: per grid size M, ``share_payload`` (the vector, 8 M bytes) and
    ``share_frame`` (the whole Share frame as the codec packs it), then the parts as in
    :func:`wire_bytes` (same ids and round id)."""
    rng = np.random.default_rng(SEED)
    out = []
    for m in ms:
        parts = _share_parts(m, rng)
        out.append({"M": m, "share_payload": parts["payload_bytes"], "share_frame": parts["frame_bytes"],
                    **{k: v for k, v in parts.items() if k != "M"}})  # fmt: skip
    return out


# ---------------------------------------------------------------- per-operation costs


def time_op(fn: Callable[[], object], *, batch_s: float = 0.02, repeats: int = 5) -> dict[str, float]:
    """Microseconds per call of ``fn``: ``us`` the median over ``repeats`` batches, ``us_min`` the
    best batch. A batch is as many calls as take about ``batch_s`` (found by doubling)."""
    number = 1
    while True:
        t0 = time.perf_counter()
        for _ in range(number):
            fn()
        if time.perf_counter() - t0 >= batch_s / 4 or number >= 1 << 20:
            break
        number *= 2
    number = max(1, int(number * batch_s / max(time.perf_counter() - t0, 1e-9)))
    per_call = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        for _ in range(number):
            fn()
        per_call.append((time.perf_counter() - t0) / number * 1e6)
    return {"us": statistics.median(per_call), "us_min": min(per_call), "calls": number * repeats}


COLD_CALLS = 30
COLD_PAUSE_S = 0.02
"""A node handles a frame after tens of milliseconds of other work or sleep, never in a tight
loop: ``us_cold`` is the CPU time (``time.thread_time``) of one call after such a pause. Measured
here it is 5-10x ``us`` (106 -> 1,155 us for the seat at N=6): the interpreter's caches and
branch history are someone else's by then. Per-frame costs in a real node are of that order,
which is why a member's CPU per round in the fleet is milliseconds, not the sum of the hot
figures (``vehicle_round_cpu_us``)."""


def _handle_announce_us(n: int, repeats: int) -> dict[str, float]:
    """VehicleMachine.handle(its seat, which carries the announce) for the first vehicle: take
    the announce, check the seat, evaluate, mask, encode, split and seal its share. Each call
    gets a fresh round id (a repeat of the same seat is a no-op)."""
    fleet = paper_vehicles(n)
    ids = [v for v, _ in fleet]
    me, model = fleet[0]
    out = BaseStationMachine(BASE_ID, _params()).start_round(ids, Digraph.ring(ids), 0.0)
    announce = out[0]
    (seat,) = [o for o in out if isinstance(o, Seat) and o.node == me]
    assert isinstance(announce, Announce)
    keyrings = _keyrings(ids)
    machine = VehicleMachine(me, BASE_ID, model, keyrings[me], numpy_source(np.random.default_rng(SEED)))
    per_batch = 200
    pending = iter([dataclasses.replace(seat, round_id=r, announce=dataclasses.replace(announce, round_id=r))
                    for r in range(1, per_batch * repeats + COLD_CALLS + 2)])  # fmt: skip

    def call() -> None:
        machine.handle(next(pending), 0.0, BASE_ID)

    call()  # the first pays the X25519 precomputation
    per_call = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        for _ in range(per_batch):
            call()
        per_call.append((time.perf_counter() - t0) / per_batch * 1e6)
    cold = []
    for _ in range(COLD_CALLS):
        time.sleep(COLD_PAUSE_S)  # the pause between a node's frames, not a synchronisation
        t0 = time.thread_time()
        call()
        cold.append((time.thread_time() - t0) * 1e6)
    return {"us": statistics.median(per_call), "us_min": min(per_call), "calls": per_batch * repeats,
            "us_cold": statistics.median(cold), "cold_calls": COLD_CALLS, "cold_pause_s": COLD_PAUSE_S}  # fmt: skip


def _codec_ops(
    name: str, message: Message, keyring: Keyring, peer: Keyring, repeats: int
) -> dict[str, dict[str, float]]:
    """encode/decode (codec only) and pack/unpack (codec + signature, what a node does)."""
    sender = keyring.identity.node_id
    frame = codec.encode_message(message, sender)
    packed = keyring.pack(message)
    return {
        f"encode_{name}": time_op(lambda: codec.encode_message(message, sender), repeats=repeats),
        f"decode_{name}": time_op(lambda: codec.decode_message(frame), repeats=repeats),
        f"pack_{name}": time_op(lambda: keyring.pack(message), repeats=repeats),
        f"unpack_{name}": time_op(lambda: peer.unpack(packed), repeats=repeats),
    }


def crypto_codec(m: int = 100, announce_ns: Sequence[int] = (6, 120), repeats: int = 5) -> dict[str, Any]:
    """Per-operation costs in microseconds (``{"us", "us_min", "calls"}`` per operation).

    Operations: ``seal``/``unseal`` of a share's VEC map for M points; ``sign``/``verify`` of an
    aggregate body; ``encode_*``/``decode_*`` (msgpack codec only) and ``pack_*``/``unpack_*``
    (codec plus signature, as a node sends and receives) of a share, an aggregate, and an
    announce and a result per fleet size; ``vehicle_handle_announce_n<N>`` (in-process, see
    :func:`_handle_announce_us`); ``unpack_seat_n<N>`` and ``unpack_result_copy_n<N>`` (a member's
    MAC'd frames). ``vehicle_round_cpu_us`` adds up, per N, one ring member's part of a round
    (``us`` from the medians, ``us_min`` from the best batches): unpack its seat, handle it, pack
    its share, unpack and unseal one share, pack its aggregate, unpack its copy of the result.
    What a round takes beyond that is the network, the base station and scheduling.
    """
    rng = np.random.default_rng(SEED)
    sender, recipient = "R004-1", "R005-1"
    keyrings = _keyrings([sender, recipient, BASE_ID])
    me, peer = keyrings[sender], keyrings[recipient]
    vector = Vector.of(rng.integers(0, 2**64, size=m, dtype=np.uint64))
    vec_map = codec.encode_vector(vector)
    bound = _share_binding(me, sender, recipient)
    sealed = me.seal(bound, vec_map)
    share = Share(1, sender, recipient, sealed)
    aggregate = Aggregate(1, sender, vector, BASE_ID, NO_DIGEST)
    body = codec.encode_body(aggregate)
    signature = me.sign("result", body)
    ops: dict[str, dict[str, float]] = {
        "seal": time_op(lambda: me.seal(bound, vec_map), repeats=repeats),
        "unseal": time_op(lambda: peer.unseal(bound, sealed), repeats=repeats),
        "sign": time_op(lambda: me.sign("result", body), repeats=repeats),
        "verify": time_op(lambda: peer.verify(sender, "result", body, signature), repeats=repeats),
        "decode_vector": time_op(lambda: codec.decode_vector(vec_map), repeats=repeats),
    }
    ops |= _codec_ops("share", share, me, peer, repeats)
    ops |= _codec_ops("aggregate", aggregate, me, keyrings[BASE_ID], repeats)
    for n in announce_ns:
        announce, rings, fleet = _announce(n, m)
        ops |= _codec_ops(f"announce_n{n}", announce, rings[BASE_ID], rings[fleet[0][0]], repeats)
        result = Result(announce.round_id, (0,), codec.announce_digest(announce))
        ops |= _codec_ops(f"result_n{n}", result, rings[BASE_ID], rings[fleet[0][0]], repeats)
        ops |= _member_frames(n, [v for v, _ in fleet], result, rings, repeats)
        ops[f"vehicle_handle_announce_n{n}"] = _handle_announce_us(n, repeats)
    paths = {n: _vehicle_path(n) for n in announce_ns}
    return {
        "M": m,
        "ops": ops,
        "vehicle_round_cpu_us": {
            str(n): {"us": sum(ops[k]["us"] for k in path), "us_min": sum(ops[k]["us_min"] for k in path), "ops": path}
            for n, path in paths.items()
        },
    }


def _member_frames(
    n: int, ids: list[str], result: Result, rings: dict[str, Keyring], repeats: int
) -> dict[str, dict[str, float]]:
    """What a member unpacks from its own key: its seat (announce inside, MAC'd) and its copy of
    the result (MAC'd), where it used to verify the signed broadcasts (observers still do)."""
    me = ids[0]
    out = BaseStationMachine(BASE_ID, _params()).start_round(ids, Digraph.ring(ids), 0.0)
    seat_frame = rings[BASE_ID].pack(next(o for o in out if isinstance(o, Seat) and o.node == me))
    copy = rings[BASE_ID].pack_for(result, me)
    return {
        f"unpack_seat_n{n}": time_op(lambda: rings[me].unpack(seat_frame), repeats=repeats),
        f"unpack_result_copy_n{n}": time_op(lambda: rings[me].unpack(copy), repeats=repeats),
    }


def _vehicle_path(n: int) -> list[str]:
    """The operations one ring member performs in a round of N (see :func:`crypto_codec`): its
    seat and its copy of the result come MAC'd on its own key (no broadcast to verify)."""
    return [f"unpack_seat_n{n}", f"vehicle_handle_announce_n{n}", "pack_share", "unpack_share",
            "unseal", "decode_vector", "pack_aggregate", f"unpack_result_copy_n{n}"]  # fmt: skip


def scale(
    ns: Sequence[int], *, out_degree: int = 3, m: int = 100, rounds: int = 3,
    progress: Callable[[str], None] = lambda _: None,
) -> list[dict[str, Any]]:  # fmt: skip
    """How a round's cost grows with the zone: fake-link rounds of N Table I vehicles, group
    masks, a random graph of ``out_degree`` shares per vehicle, M = ``m``, every signature and
    seal included (one process: the sum of what N vehicles and the base station compute).

    Per N: ``round_s`` (median of ``rounds`` rounds after a first one that pays the one-off key
    agreements), ``first_round_s``, ``bytes_per_vehicle`` (what one vehicle receives in a
    round, on average: announce, result, its shares and group key) and those bytes by kind.

    Raises:
        RuntimeError: if a round does not complete with one agreed speed.
    """
    entries = []
    for n in ns:
        progress(f"fake-link round of {n} vehicles")
        params = dataclasses.replace(_params(m), mask=MaskMode.GROUP)
        deployment = _fake_link(paper_vehicles(n), params, np.random.default_rng(SEED))
        ids, link = deployment.ids, deployment.link
        graph = build_graph(sorted(ids), GraphConfig("random-out", out_degree, SEED), 1, None)
        times: list[float] = []
        outcome = RoundOutcome()
        for k in range(rounds + 1):
            t0 = time.perf_counter()
            outcome = link.run_round(ids, graph, now=10.0 * k)
            times.append(time.perf_counter() - t0)
            _complete(outcome, n)
        received = {k: v for k, v in outcome.bytes_by_kind.items() if k != "aggregate"}
        entries.append({
            "n": n, "out_degree": out_degree, "M": m, "round_s": statistics.median(times[1:]),
            "first_round_s": times[0], "bytes_per_vehicle": sum(received.values()) / n,
            "bytes_per_vehicle_by_kind": {k: v / n for k, v in sorted(received.items())},
        })  # fmt: skip
    return entries
