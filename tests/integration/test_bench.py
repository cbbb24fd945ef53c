"""`mpccsas bench --quick` end to end: it writes bench.json with every section and leaves no process.

The bench starts its own router, fan-out responders and fleets of vehicle processes; this test
only runs it as a child and reads what it wrote. Figures are checked for presence and sign, never
against timing thresholds (those are reported in bench.json, not asserted).
"""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any

import pytest

from tests.integration.procs import ProcSet, python_argv

pytestmark = pytest.mark.integration

BENCH_EXIT_S = 360.0  # a hang guard (quick takes ~1 min alone, 3 on a machine shared with test suites)
SECTIONS = ("fanout_vs_round", "express", "mpc_vs_dpcsas", "bytes", "wire_bytes", "crypto_codec", "host", "scale",
            "loss", "round_latency", "cpu_per_round_us", "mpyc", "plots", "accuracy", "dpcsas")  # fmt: skip
QUICK_NS = {6, 20}


def live_pids_mentioning(text: str) -> list[int]:
    """Pids of running (not zombie) processes with ``text`` in their command line."""
    found = []
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit() or int(entry.name) == os.getpid():
            continue
        try:
            cmdline = (entry / "cmdline").read_bytes()
            stat = (entry / "stat").read_text()
        except OSError:  # exited while we looked
            continue
        if stat[stat.rindex(")") + 2] != "Z" and text.encode() in cmdline:
            found.append(int(entry.name))
    return found


def positive(value: Any) -> bool:
    return isinstance(value, (int, float)) and not isinstance(value, bool) and value > 0


@pytest.mark.timeout(BENCH_EXIT_S + 60)
def test_quick_bench_writes_every_section_and_leaves_no_process(procs: ProcSet, tmp_path: Path) -> None:
    out = tmp_path / "bench"
    bench = procs.spawn(python_argv("nodes.cli", "bench", "--quick", "--out", str(out)), "bench")
    code = bench.wait(BENCH_EXIT_S)
    assert code == 0, f"bench exited {code}\n{bench.stderr_tail()}"
    doc = json.loads((out / "bench.json").read_text())
    assert set(SECTIONS) <= set(doc), sorted(doc)
    assert doc["errors"] == []

    entries = {e["n"]: e for e in doc["fanout_vs_round"]["results"]}
    assert set(entries) == QUICK_NS
    for entry in entries.values():
        for key in ("p50_ms", "p99_ms"):
            assert positive(entry["floor"][key]) and positive(entry["round"][key])
        assert positive(entry["ratio_p50"])
        assert entry["round"]["wrong_rounds"] == 0 and positive(entry["round"]["rounds"])
    assert isinstance(doc["fanout_vs_round"]["holds"]["case1_round_p50_within_3ms"], bool)

    # floor, skeleton and round side by side; the ratio is round over skeleton
    latency = {e["N"]: e for e in doc["round_latency"]}
    assert set(latency) == QUICK_NS
    for e in latency.values():
        for key in ("floor_p50", "floor_p99", "skeleton_p50", "skeleton_p99", "round_p50", "round_p99"):
            assert positive(e[key]), (key, e)
        assert e["ratio_p50"] == e["round_p50"] / e["skeleton_p50"]
        assert e["round_p50"] == entries[e["N"]]["round"]["p50_ms"]
    cpu = {e["N"]: e for e in doc["cpu_per_round_us"]}
    assert set(cpu) == QUICK_NS
    assert all(positive(e[k]) for e in cpu.values() for k in ("vehicle", "base", "router", "skeleton_vehicle"))
    mpyc = {e["N"]: e for e in doc["mpyc"]}
    assert set(mpyc) == {3, 6}
    assert all(e["correct"] is True and positive(e["wall_s"]) and positive(e["speedup"]) for e in mpyc.values()), mpyc
    assert [b["M"] for b in doc["bytes"]] == [10, 20, 50, 100, 136]
    assert all(b["share_payload"] == 8 * b["M"] and b["share_frame"] > b["share_payload"] for b in doc["bytes"])
    assert set(doc["plots"]) == {"latency_vs_n.png", "time_to_advice.png"}
    assert all((out / name).stat().st_size > 0 for name in doc["plots"])

    (express,) = doc["express"]["results"]
    assert positive(express["on"]["p50_ms"]) and positive(express["off"]["p50_ms"])
    assert express["on"]["express"] is True and express["off"]["express"] is False
    assert express["faster"] in ("on", "off")

    (case,) = doc["mpc_vs_dpcsas"]["cases"]
    assert positive(case["mpc"]["wall_s"]) and case["mpc"]["protocol_rounds"] == 1
    assert [r["mu_fraction"] for r in case["dpcsas"]] == [0.9, 0.5, 0.25]
    assert all(positive(r["iterations"]) and positive(r["wall_s"]) for r in case["dpcsas"])
    assert all(positive(x) for x in case["time_ratio_dpcsas_over_mpc"].values())

    # DP-CSAS over the network, N=6 at mu 0.9 of the bound (--quick), against the round measured above.
    dp = doc["dpcsas"]
    (run,) = dp["6"]
    assert run["mu_fraction"] == 0.9 and positive(run["iterations"]) and positive(run["wall_s"])
    if run["converged"]:  # within --quick's wall cap: the same run as in one process, in the band
        assert run["iterations"] == run["in_process_iterations"] and run["max_error_kmh"] <= dp["band_kmh"]
    # per iteration: a speed and a derivative per vehicle, one sum; plus a start and a stop
    assert run["messages"] == 2 * 6 * (run["iterations"] + 1) + run["iterations"] + 2
    mpc = dp["mpc_round"]
    assert mpc["source"] == "fanout_vs_round" and mpc["wall_s"] == entries[6]["round"]["p50_ms"] / 1e3
    assert dp["speedup"] == pytest.approx(run["wall_s"] / dp["mpc_round"]["wall_s"]) and dp["speedup"] > 1

    shares = {s["M"]: s for s in doc["wire_bytes"]["share"]}
    assert shares[19]["payload_bytes"] == 152  # the paper's figure: 19 uint64 values
    assert all(positive(s["overhead_bytes"]) and s["frame_bytes"] > s["payload_bytes"] for s in shares.values())
    assert all(positive(op["us"]) for op in doc["crypto_codec"]["ops"].values())
    handles = [op for name, op in doc["crypto_codec"]["ops"].items() if name.startswith("vehicle_handle_announce_n")]
    assert handles and all(positive(op["us_cold"]) and op["cold_calls"] > 0 for op in handles), handles
    assert positive(doc["host"]["cpus"])

    scale = {e["n"]: e for e in doc["scale"]}
    assert set(scale) == {10, 100} and all(positive(e["round_s"]) for e in scale.values())
    # one vehicle's shares, announce and result; the broadcasts grow with N
    assert 3 * 8 * 100 < scale[10]["bytes_per_vehicle"] < scale[100]["bytes_per_vehicle"]
    loss = {e["p"]: e for e in doc["loss"]}
    assert set(loss) == {0.0, 0.05} and all(e["wrong"] == 0 and e["n"] == 6 for e in loss.values())
    assert loss[0.0]["lost_frames"] == 0 and loss[0.05]["complete_pct"] >= 80.0, loss

    accuracy = {(r["M"], r["refine"], r["mask"]): r for r in doc["accuracy"]}
    assert {m for m, refined, _ in accuracy if not refined} == set(range(10, 101, 10))
    refined = accuracy[(10, True, "affine")]
    assert refined["speed_accuracy"] > accuracy[(10, False, "affine")]["speed_accuracy"]
    assert all(positive(r["bytes"]) and r["cost_accuracy"] <= 1.0 for r in accuracy.values())

    # Every child had the router's endpoint (router, responders, nodes) or the output folder
    # (the nodes' --key files) in its command line; none may outlive the bench.
    assert live_pids_mentioning(doc["router_endpoint"].removeprefix("tcp/")) == []
    assert live_pids_mentioning(str(out)) == []
    assert bench.group_members() == []
