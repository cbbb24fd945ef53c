"""The pure parts of the skeleton floor, the MPyC section and the new bench.json sections: the
round pattern against the fake link's own counts, the MPyC inputs, ratios, and the plots."""

from __future__ import annotations

import argparse
import os
import tomllib
from pathlib import Path

import numpy as np
import pytest

from mpccsas import optimum
from mpccsas.grid import SpeedGrid
from nodes.bench import cpu as bench_cpu
from nodes.bench import fleet as bench_fleet
from nodes.bench import micro as bench_micro
from nodes.bench import mpyc_bench as bench_mpyc
from nodes.bench import plots as bench_plots
from nodes.bench import report as bench_report
from nodes.bench import skeleton as bench_skeleton
from nodes.bench import suite as bench_suite
from nodes.bench.skeleton_peer import ACK, SEQ, frame, seq_of
from nodes.launch.fleet import DUMMY_ID
from nodes.net.zone_config import ZoneConfig, parse

ROUND_ID = 1_797_000_000_000  # the magnitude of the base's clock-derived round ids


def _zone(n: int, mask: str = "affine", out_degree: int = 0) -> ZoneConfig:
    text = bench_fleet.zone_toml(bench_fleet.zone_id(n, True), n, 0.2, mask=mask, out_degree=out_degree)
    return parse(tomllib.loads(text))


def test_ring_pattern_has_one_share_per_member_and_an_idle_dummy() -> None:
    pattern = bench_skeleton.round_pattern(_zone(6), ROUND_ID)
    assert pattern.round_id == ROUND_ID and len(pattern.members) == 6
    dummy = pattern.peers[-1]
    assert dummy.node == DUMMY_ID and not dummy.contributor and dummy.seat_bytes == 0
    for p in pattern.contributors:
        assert len(p.shares) == 1 and p.ins == 1 and not p.gkeys and not p.wait_gkey and p.advice_bytes > 0
    # the members take the announce in their seats and their own copies of the result
    assert pattern.messages_by_kind() == {"seat": 6, "groupkey": 0, "share": 6, "aggregate": 6,
                                          "result": 6, "advice": 6}  # fmt: skip
    # A share frame is M=100 uint64 (800 B) plus the codec's and the seal's overhead.
    assert all(s > 800 for p in pattern.peers for _, s in p.shares)


def test_group_pattern_has_the_leaders_keys_and_waits_for_them() -> None:
    pattern = bench_skeleton.round_pattern(_zone(7, mask="group", out_degree=3), ROUND_ID)
    leader = [p for p in pattern.contributors if p.gkeys]
    assert len(leader) == 1 and len(leader[0].gkeys) == 6 and not leader[0].wait_gkey
    others = [p for p in pattern.contributors if p is not leader[0]]
    assert all(p.wait_gkey and len(p.shares) == 3 for p in others)
    assert sum(p.ins for p in pattern.contributors) == sum(len(p.shares) for p in pattern.contributors) == 21


def test_skeleton_frames_carry_their_round_and_are_exactly_the_size_asked() -> None:
    data = frame(42, 999)
    assert len(data) == 999 and seq_of(data) == 42
    ack = frame(7, 226, ACK.pack(7, 123.5)[SEQ.size :])
    assert len(ack) == 226 and ACK.unpack_from(ack) == (7, 123.5)
    with pytest.raises(ValueError):
        frame(1, 4)
    assert seq_of(b"abc") == -1


def test_round_latency_ratio_is_round_over_skeleton_and_none_without_one() -> None:
    floor, skeleton, rnd = (
        {"p50_ms": 1.0, "p99_ms": 2.0},
        {"p50_ms": 5.0, "p99_ms": 8.0},
        {"p50_ms": 10.0, "p99_ms": 24.0},
    )
    e = bench_report.round_latency(6, floor, skeleton, rnd)
    assert (e["N"], e["ratio_p50"], e["ratio_p99"], e["skeleton_over_floor_p50"]) == (6, 2.0, 3.0, 5.0)
    assert {"floor_p50", "floor_p99", "skeleton_p50", "skeleton_p99", "round_p50", "round_p99"} <= set(e)
    missing = bench_report.round_latency(6, floor, None, rnd)
    assert missing["ratio_p50"] is None and missing["skeleton_p50"] is None and missing["round_p50"] == 10.0


def test_mpyc_speedup_is_mpyc_wall_over_the_round_p50_at_the_same_n() -> None:
    entries = [{"N": 3, "wall_s": 0.2}, {"N": 6, "wall_s": 0.5}, bench_mpyc.skipped(10, "not installed")]
    out = bench_report.mpyc_section(entries, {3: {"p50_ms": 20.0}, 6: None})
    assert out[0]["speedup"] == pytest.approx(10.0) and out[0]["round_p50_ms"] == 20.0
    assert out[1]["speedup"] is None and out[2]["speedup"] is None and out[2]["skipped"] == "not installed"


def test_mpyc_inputs_are_the_rounds_fleet_on_the_grid_and_fit_the_bit_length() -> None:
    job = bench_mpyc.job(6)
    grid = SpeedGrid(5.0, 140.0, 100)
    models = [m for _, m in bench_micro.paper_vehicles(6)]
    assert job["models"] == [v for v, _ in bench_micro.paper_vehicles(6)] and len(job["vectors"]) == 6
    assert all(len(v) == 100 for v in job["vectors"])
    # the plaintext arg-min of the encoded sum is the grid optimum the MPC-CSAS round advises
    assert job["speeds_kmh"][job["plain_index"]] == optimum.grid_optimum(models, grid)[1]
    total = np.sum(np.asarray(job["vectors"], dtype=object), axis=0)
    assert max(abs(int(x)) for x in total) < 2 ** (job["bits"] - 1)


def test_mpyc_missing_is_a_skip_with_its_reason_not_a_crash(monkeypatch: pytest.MonkeyPatch, tmp_path: Path) -> None:
    monkeypatch.setattr(bench_mpyc.importlib.util, "find_spec", lambda name: None)
    assert "not installed" in (bench_mpyc.unavailable() or "")
    args = argparse.Namespace(**{k: None for k in bench_suite._DEFAULTS}, out=tmp_path, quick=True, log_level="WARNING",
                              soak=False, soak_config=Path("x"), soak_rounds=1000, soak_kill_every=2.0,
                              soak_period=None)  # fmt: skip
    entries = bench_suite._Run(bench_suite.resolve(args)).mpyc({})
    assert [e["N"] for e in entries] == [3, 6] and all("not installed" in e["skipped"] for e in entries)


def test_share_bytes_lists_the_issues_grid_sizes() -> None:
    rows = bench_micro.share_bytes()
    assert [r["M"] for r in rows] == [10, 20, 50, 100, 136]
    assert all(r["share_payload"] == 8 * r["M"] and r["share_frame"] > r["share_payload"] for r in rows)


def test_cpu_time_of_this_process_grows_and_a_gone_pid_has_none() -> None:
    me = {"me": os.getpid()}
    before = bench_cpu.snapshot(me)
    sum(i * i for i in range(200_000))
    used = bench_cpu.per_round_us(before, bench_cpu.snapshot(me), rounds=2)
    assert used["me"] is not None and used["me"] > 0
    assert bench_cpu.seconds(2**22 + 12345) is None  # above the kernel's pid limit: never a process
    assert bench_cpu.mean([None, 2.0, 4.0]) == 3.0 and bench_cpu.mean([None]) is None


def test_plots_draw_what_is_there_and_dpcsas_only_when_present(tmp_path: Path) -> None:
    def ms(p50: float) -> dict[str, float]:
        return {"p50_ms": p50, "p99_ms": 2 * p50}

    latency = [bench_report.round_latency(n, ms(1.0 * n), ms(3.0 * n), ms(5.0 * n)) for n in (6, 20)]
    doc = {"round_latency": latency, "mpyc": [{"N": 6, "wall_s": 0.5, "round_p50_ms": 30.0}]}
    assert bench_plots.write(doc, tmp_path) == [bench_plots.LATENCY_PNG, bench_plots.ADVICE_PNG]
    assert bench_plots._dpcsas_points(None) == {}
    doc["dpcsas"] = {"6": [{"mu": 0.9, "iterations": 3575, "wall_s": 4.0, "messages": 1}], "speedup": 100.0}
    assert bench_plots._dpcsas_points(doc["dpcsas"]) == {0.9: [(6, 4.0, True)]}
    # by the step size's fraction of its bound; a capped run at its projected time
    capped = {"mu": 0.01, "mu_fraction": 0.5, "wall_s": 60.0, "converged": False, "projected_wall_s": 900.0}
    assert bench_plots._dpcsas_points({"120": [capped]}) == {0.5: [(120, 900.0, False)]}
    assert bench_plots.write(doc, tmp_path / "again") == [bench_plots.LATENCY_PNG, bench_plots.ADVICE_PNG]
    assert (tmp_path / "again" / bench_plots.ADVICE_PNG).stat().st_size > 0
    assert bench_plots.write({}, tmp_path / "none") == []
