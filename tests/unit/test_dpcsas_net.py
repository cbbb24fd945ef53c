"""DP-CSAS as network machines: the same iterations as in one process, whatever the arrival
order; what each iteration puts on the wire; every out-of-place frame refused by reason."""

from __future__ import annotations

import math

import msgpack
import numpy as np
import pytest

from mpccsas import dpcsas_wire as wire
from mpccsas.dpcsas import mu_bound, run_dpcsas
from mpccsas.dpcsas_link import run_link
from mpccsas.dpcsas_machines import Discarded, DpBaseMachine, DpVehicleMachine, Judge
from mpccsas.dpcsas_wire import DpDeriv, DpFinal, DpGrad, DpSpeed, DpStart, DpStop
from mpccsas.emissions import TABLE_I, get_model
from mpccsas.errors import CodecError, ConfigError, CostModelError, LocalProtocolError, RemoteProtocolError
from mpccsas.graph import Digraph
from mpccsas.optimum import continuous_optimum

LO, HI = 5.0, 140.0
IDS = [f"{name}-1" for name in TABLE_I]
MODELS = list(TABLE_I.values())
RING = Digraph.ring(IDS)  # i -> i + 1: vehicle i hears i - 1
S0 = np.linspace(30.0, 120.0, len(IDS))
OPT = continuous_optimum(MODELS, LO, HI).speed_kmh
MU = 0.9 * mu_bound(MODELS, LO, HI)
BAND = 0.5
JUDGE = Judge(OPT, BAND)


def fleet(judge: Judge | None = JUDGE) -> list[DpVehicleMachine]:
    return [
        DpVehicleMachine(v, m, RING.in_neighbours(v), s0=float(s0), lo=LO, hi=HI, judge=judge)
        for v, m, s0 in zip(IDS, MODELS, S0, strict=True)
    ]


def base(max_iter: int = 100_000) -> DpBaseMachine:
    return DpBaseMachine(IDS, max_iter=max_iter, max_wall_s=1e9, stall_s=1e9)


def reference(mu: float = MU) -> tuple[int, np.ndarray]:
    res = run_dpcsas(MODELS, RING.adjacency().T, s0=S0, lo=LO, hi=HI, mu=mu, band=(OPT, BAND))
    assert res.converged
    return res.iterations, res.speeds


def test_the_link_run_takes_the_in_process_iterations_and_ends_in_the_band() -> None:
    iterations, speeds = reference()
    assert iterations > 1000  # the baseline's thousands of iterations (case 1, mu at 0.9 of the bound)
    got = run_link(fleet(), base(), run=1, mu=MU)
    assert got.stop.converged and got.stop.reason == "in band"
    assert got.stop.k == iterations
    finals = np.array([got.finals[v].speed for v in IDS])
    np.testing.assert_allclose(finals, speeds, rtol=0, atol=1e-9)
    assert np.all(np.abs(finals - OPT) <= BAND)


def test_arrival_order_does_not_change_the_run() -> None:
    fifo = run_link(fleet(), base(), run=1, mu=MU)
    shuffled = run_link(fleet(), base(), run=1, mu=MU, rng=np.random.default_rng(7))
    assert shuffled.stop.k == fifo.stop.k
    assert {v: f.speed for v, f in shuffled.finals.items()} == {v: f.speed for v, f in fifo.finals.items()}


def test_messages_per_iteration_are_2n_plus_1_puts_and_3n_deliveries_on_a_ring() -> None:
    got = run_link(fleet(), base(), run=1, mu=MU)
    k, n = got.stop.k, len(IDS)
    # Speed and derivative of s(0) .. s(k), a sum for each of the k updates, a start, a stop.
    assert got.messages == {"DpStart": 1, "DpSpeed": n * (k + 1), "DpDeriv": n * (k + 1), "DpGrad": k, "DpStop": 1}
    assert got.deliveries == n * (k + 1) * 2 + n * (k + 2)
    assert all(f.speeds_sent == k + 1 and f.derivs_sent == k + 1 for f in got.finals.values())
    assert got.stop.grads == k and got.stop.derivs == n * (k + 1)


def test_without_a_judge_the_iteration_cap_stops_the_run() -> None:
    got = run_link(fleet(judge=None), base(max_iter=50), run=1, mu=MU)
    assert not got.stop.converged and got.stop.reason == "iteration cap" and got.stop.k == 50
    assert all(f.k == 50 for f in got.finals.values())


def test_wall_cap_and_stall_stop_a_run_through_tick() -> None:
    b = DpBaseMachine(IDS, max_iter=10, max_wall_s=5.0, stall_s=2.0)
    b.start(1, MU, now=100.0)
    assert b.deadline() == 102.0 and b.tick(101.0) == []
    (stop,) = b.tick(102.0)
    assert isinstance(stop, DpStop) and not stop.converged and stop.reason.startswith("stalled: 0 of 6")
    assert b.tick(103.0) == [] and b.deadline() is None
    b.start(2, MU, now=200.0)
    for k in range(3):  # iterations that keep coming: no stall, but the wall cap
        for v in IDS:
            b.handle(DpDeriv(2, k, v, 1.0, False), now=200.0 + 1.6 * (k + 1))
    (stop,) = b.tick(205.0)
    assert isinstance(stop, DpStop) and stop.reason == "wall cap" and stop.k == 3 and stop.wall_s == 5.0
    # What was in flight when a cap stopped the run is dropped without a word, also once the
    # next run has started; anything else of a finished run is stale.
    assert b.handle(DpDeriv(2, 3, IDS[0], 1.0, False), now=205.1) == []
    b.start(3, MU, now=206.0)
    assert b.handle(DpDeriv(2, 3, IDS[1], 1.0, False), now=206.1) == []
    with pytest.raises(RemoteProtocolError, match="stale"):
        b.handle(DpDeriv(2, 2, IDS[1], 1.0, False), now=206.1)


def test_a_second_run_restarts_every_vehicle_from_its_own_s0() -> None:
    vehicles, b = fleet(), base()
    first = run_link(vehicles, b, run=1, mu=MU)
    second = run_link(vehicles, b, run=2, mu=0.5 * mu_bound(MODELS, LO, HI))
    assert second.stop.k == reference(0.5 * mu_bound(MODELS, LO, HI))[0] > first.stop.k
    with pytest.raises(LocalProtocolError, match="run ids must grow"):
        b.start(2, MU, now=0.0)


def _started() -> DpVehicleMachine:
    v = DpVehicleMachine("B", get_model("R004"), ["A"], s0=60.0, lo=LO, hi=HI)
    out = v.handle(DpStart(5, 0.01))
    assert [type(o) for o in out] == [DpSpeed, DpDeriv]
    return v


@pytest.mark.parametrize(
    ("frame", "reason"),
    [
        (DpSpeed(5, 0, "C", 60.0), "not_neighbour"),
        (DpSpeed(5, 0, "A", 200.0), "out_of_range"),
        (DpSpeed(5, 2, "A", 60.0), "ahead"),
        (DpSpeed(4, 0, "A", 60.0), "stale"),
        (DpSpeed(6, 1, "A", 60.0), "ahead"),
        (DpGrad(5, 1, 1.0), "ahead"),
        (DpGrad(4, 0, 1.0), "stale"),
        (DpGrad(6, 0, 1.0), "ahead"),
        (DpStart(4, 0.01), "stale"),
        (DpStart(5, 0.01), "duplicate"),
        (DpStop(6, 0, True, "x", 0.0, 0, 0, 0.0, 0.0), "ahead"),
        (DpDeriv(5, 0, "A", 1.0, False), "wrong_kind"),
        (DpFinal(5, 0, "A", 60.0, 1, 1), "wrong_kind"),
    ],
)
def test_vehicle_refuses_out_of_place_frames_by_reason(frame: wire.DpMessage, reason: str) -> None:
    v = _started()
    with pytest.raises(RemoteProtocolError) as err:
        v.handle(frame)
    assert err.value.reason == reason
    assert v.k == 0 and v.speed == 60.0  # nothing moved


def test_vehicle_buffers_by_iteration_and_refuses_duplicates() -> None:
    v = _started()
    assert v.handle(DpSpeed(5, 1, "A", 70.0)) == []  # a neighbour one iteration ahead: kept
    assert v.handle(DpSpeed(5, 0, "A", 80.0)) == []
    with pytest.raises(RemoteProtocolError, match="duplicate"):
        v.handle(DpSpeed(5, 0, "A", 81.0))
    out = v.handle(DpGrad(5, 0, 0.0))  # G(0) = 0: s(1) is the plain average
    assert v.k == 1 and v.speed == 70.0 and [type(o) for o in out] == [DpSpeed, DpDeriv]
    with pytest.raises(RemoteProtocolError, match="duplicate"):
        v.handle(DpSpeed(5, 1, "A", 70.0))
    out = v.handle(DpGrad(5, 1, 0.0))  # the speed of iteration 1 was already there
    assert v.k == 2 and v.speed == 70.0
    (final,) = v.handle(DpStop(5, 2, False, "wall cap", 1.0, 2, 12, 0.1, 0.2))
    assert isinstance(final, DpFinal) and final.k == 2 and final.speed == 70.0 and final.speeds_sent == 3
    assert v.handle(DpSpeed(5, 2, "A", 70.0)) == []  # in flight when the run ended
    with pytest.raises(RemoteProtocolError, match="duplicate"):
        v.handle(DpStop(5, 2, False, "wall cap", 1.0, 2, 12, 0.1, 0.2))


def test_a_neighbours_first_speed_before_the_start_is_kept_and_a_superseded_one_counted() -> None:
    v = DpVehicleMachine("B", get_model("R004"), ["A"], s0=60.0, lo=LO, hi=HI)
    assert v.handle(DpSpeed(7, 0, "A", 90.0)) == []  # before any start
    assert v.handle(DpSpeed(8, 0, "A", 90.0)) == [Discarded(1, "stale")]  # a newer run replaces it
    with pytest.raises(RemoteProtocolError, match="stale"):
        v.handle(DpSpeed(7, 0, "A", 90.0))
    out = v.handle(DpStart(8, 0.01))
    assert [type(o) for o in out] == [DpSpeed, DpDeriv]
    v.handle(DpGrad(8, 0, 0.0))
    assert v.k == 1 and v.speed == 75.0  # the early speed took part


@pytest.mark.parametrize(
    ("frame", "reason"),
    [
        (DpDeriv(5, 0, "stranger", 1.0, True), "not_member"),
        (DpDeriv(5, 1, IDS[0], 1.0, True), "ahead"),
        (DpDeriv(4, 0, IDS[0], 1.0, True), "stale"),
        (DpDeriv(6, 0, IDS[0], 1.0, True), "ahead"),
        (DpSpeed(5, 0, IDS[0], 60.0), "wrong_kind"),
        (DpGrad(5, 0, 1.0), "wrong_kind"),
    ],
)
def test_base_refuses_out_of_place_frames_by_reason(frame: wire.DpMessage, reason: str) -> None:
    b = base()
    b.start(5, MU, now=0.0)
    with pytest.raises(RemoteProtocolError) as err:
        b.handle(frame, now=0.0)
    assert err.value.reason == reason


def test_base_sums_each_member_once_in_member_order() -> None:
    b = base()
    b.start(5, MU, now=0.0)
    values = [1e16, 1.0, -1e16, 1.0, 0.5, 0.25]
    for v, d in reversed(list(zip(IDS, values, strict=True))):
        out = b.handle(DpDeriv(5, 0, v, d, False), now=0.0)
        if v == IDS[-1]:
            with pytest.raises(RemoteProtocolError, match="duplicate"):
                b.handle(DpDeriv(5, 0, v, d, False), now=0.0)
    (grad,) = out
    assert isinstance(grad, DpGrad) and grad.total == math.fsum(values) == 2.75


def test_setup_errors() -> None:
    with pytest.raises(CostModelError, match="not differentiable"):
        DpVehicleMachine("A", get_model("step-toll"), ["B"], s0=60.0, lo=LO, hi=HI)
    with pytest.raises(ConfigError, match="s0"):
        DpVehicleMachine("A", get_model("R004"), ["B"], s0=200.0, lo=LO, hi=HI)
    with pytest.raises(ConfigError, match="hears"):
        DpVehicleMachine("A", get_model("R004"), ["A"], s0=60.0, lo=LO, hi=HI)
    with pytest.raises(ConfigError, match="members"):
        DpBaseMachine(["A", "A"], max_iter=1, max_wall_s=1.0, stall_s=1.0)
    with pytest.raises(ConfigError, match="judge"):
        Judge(60.0, 0.0)
    b = base()
    b.start(1, MU, now=0.0)
    with pytest.raises(LocalProtocolError, match="a run is going"):
        b.start(2, MU, now=0.0)


# ---------------------------------------------------------------- codec

SAMPLES: list[wire.DpMessage] = [
    DpStart(1, 0.25),
    DpSpeed(2**62, 7, "R004-1", 69.25),
    DpDeriv(3, 0, "R005-1", -0.125, True),
    DpGrad(3, 2**31 - 1, 1e-9),
    DpStop(3, 2082, True, "in band", 3.5, 2082, 12498, 1.25, 4.5),
    DpFinal(3, 2082, "R019-1", 69.3, 2083, 2083),
]


@pytest.mark.parametrize("message", SAMPLES, ids=lambda m: type(m).__name__)
def test_codec_round_trip(message: wire.DpMessage) -> None:
    data = wire.encode(message)
    assert len(data) <= wire.MAX_DP_FRAME
    assert wire.decode(data) == message


def _frame(**fields: object) -> bytes:
    base_fields: dict[str, object] = {"v": 1, "t": "speed", "r": 1, "k": 0, "from": "A", "s": 60.0}
    base_fields.update(fields)
    return msgpack.packb({k: v for k, v in base_fields.items() if v is not None})  # type: ignore[no-any-return]


@pytest.mark.parametrize(
    ("data", "match"),
    [
        (b"", "not valid msgpack"),
        (b"\xc1", "not valid msgpack"),
        (b"\x93\x01\x02\x03", "max_array_len"),
        (b"\x01", "expected a map"),
        (b"x" * 600, "exceeds"),
        (_frame(t="share"), "unknown type"),
        (_frame(v=2), "protocol version"),
        (_frame(v=True), "protocol version"),
        (_frame(s=60), "expected a finite float"),
        (_frame(s=float("nan")), "expected a finite float"),
        (_frame(k=True), "k: expected an int"),
        (_frame(k=-1), "k: expected an int"),
        (_frame(r=2**63), "run: expected an int"),
        (_frame(**{"from": "a/b"}), "not a node id"),
        (_frame(extra=1), "wrong keys"),
        (_frame(s=None), "wrong keys"),
        (msgpack.packb({"v": 1, "t": "deriv", "r": 1, "k": 0, "from": "A", "d": 1.0, "ok": 1}), "in_band"),
        (msgpack.packb({1: 2}), "not valid msgpack"),
    ],
)
def test_codec_refuses_bad_frames(data: bytes, match: str) -> None:
    with pytest.raises(CodecError, match=match):
        wire.decode(data)


def test_run_dpcsas_band_is_validated_and_stops_at_the_first_k_in_it() -> None:
    with pytest.raises(ConfigError, match="band"):
        run_dpcsas(MODELS, RING.adjacency().T, s0=S0, lo=LO, hi=HI, mu=MU, band=(OPT, 0.0))
    k, _ = reference()
    before = run_dpcsas(MODELS, RING.adjacency().T, s0=S0, lo=LO, hi=HI, mu=MU, max_iter=k - 1)
    assert np.abs(np.asarray(before.speeds) - OPT).max() > BAND  # one update earlier, still out of it


def test_the_nodes_frame_limit_is_the_codecs() -> None:
    from nodes.net import limits

    assert limits.FRAME_LIMITS["dpcsas"] == wire.MAX_DP_FRAME
