"""bench.json's comparison sections, assembled from the measurements, and the summary tables
``mpccsas bench`` prints over the finished document."""

from __future__ import annotations

from typing import Any

from rich.table import Table

from nodes.bench import fleet as bench_fleet
from nodes.net.output import console
from nodes.net.runtime import EXPRESS_ENV

TARGET_RATIO = 2.0
TARGET_CASE1_MS = 3.0
CASE1_N = 6


def compare(n: int, floor: dict[str, Any] | None, rnd: dict[str, Any] | None) -> dict[str, Any]:
    entry: dict[str, Any] = {"n": n, "floor": floor, "round": rnd}
    if floor is not None and rnd is not None:
        entry["ratio_p50"] = rnd["p50_ms"] / floor["p50_ms"]
        entry["ratio_p99"] = rnd["p99_ms"] / floor["p99_ms"]
        entry["within_2x"] = entry["ratio_p50"] <= TARGET_RATIO
    return entry


def _p(entry: dict[str, Any] | None, key: str) -> float | None:
    return None if entry is None else entry[key]


def round_latency(
    n: int, floor: dict[str, Any] | None, skeleton: dict[str, Any] | None, rnd: dict[str, Any] | None
) -> dict[str, Any]:
    """One bench.json ``round_latency`` entry (ms; None where a measurement failed): the bare
    floor, the protocol skeleton and the round side by side, ``ratio_p50`` = round / skeleton."""
    e: dict[str, Any] = {
        "N": n,
        "floor_p50": _p(floor, "p50_ms"), "floor_p99": _p(floor, "p99_ms"),
        "skeleton_p50": _p(skeleton, "p50_ms"), "skeleton_p99": _p(skeleton, "p99_ms"),
        "round_p50": _p(rnd, "p50_ms"), "round_p99": _p(rnd, "p99_ms"),
    }  # fmt: skip
    both = e["skeleton_p50"] is not None and e["round_p50"] is not None
    e["ratio_p50"] = e["round_p50"] / e["skeleton_p50"] if both else None
    e["ratio_p99"] = e["round_p99"] / e["skeleton_p99"] if both else None
    e["skeleton_over_floor_p50"] = (
        e["skeleton_p50"] / e["floor_p50"] if e["skeleton_p50"] is not None and e["floor_p50"] is not None else None
    )
    return e


def cpu_entry(n: int, rnd: dict[str, Any] | None, skeleton: dict[str, Any] | None) -> dict[str, Any]:
    """One bench.json ``cpu_per_round_us`` entry: CPU (user + system) per round of one vehicle
    process (mean over the vehicles), the base station and the router, over the measured rounds
    of the round-latency fleet of N; the skeleton's peers and router beside them."""
    used = rnd["cpu_per_round_us"] if rnd is not None else {}
    sk = skeleton["cpu_per_round_us"] if skeleton is not None else {}
    return {"N": n, "vehicle": used.get("vehicle"), "base": used.get("base"), "router": used.get("router"),
            "skeleton_vehicle": sk.get("vehicle"), "skeleton_router": sk.get("router")}  # fmt: skip


def mpyc_section(entries: list[dict[str, Any]], rounds: dict[int, dict[str, Any] | None]) -> list[dict[str, Any]]:
    """Fill each ``mpyc`` entry's ``speedup`` = MPyC wall / MPC-CSAS round p50 at the same N
    (``round_p50_ms`` beside it; None where either is missing)."""
    for e in entries:
        rnd = rounds.get(e["N"])
        e["round_p50_ms"] = None if rnd is None else rnd["p50_ms"]
        wall = e.get("wall_s")
        e["speedup"] = wall / (e["round_p50_ms"] / 1e3) if wall is not None and e["round_p50_ms"] else None
    return entries


def fanout_section(entries: list[dict[str, Any]], express: bool) -> dict[str, Any]:
    ratios = [e["within_2x"] for e in entries if "within_2x" in e]
    case1 = next((e["round"] for e in entries if e["n"] == CASE1_N and e["round"] is not None), None)
    holds = {
        "round_p50_within_2x_floor_all_n": bool(ratios) and all(ratios) and len(ratios) == len(entries),
        "case1_round_p50_within_3ms": None if case1 is None else case1["p50_ms"] <= TARGET_CASE1_MS,
    }
    return {
        "express": express,
        "target": {"ratio_p50_max": TARGET_RATIO, "case1_n": CASE1_N, "case1_p50_ms_max": TARGET_CASE1_MS},
        "holds": holds,
        "results": entries,
    }


def _pool(express: bool, runs: list[dict[str, Any]]) -> dict[str, Any] | None:
    """One express arm: stats over the rounds of all its fleets, and each fleet's figures."""
    samples = [x for r in runs for x in r["samples_ms"]]
    if not samples:
        return None
    return {
        "express": express,
        "fleets": len(runs),
        "rounds": len(samples),
        **bench_fleet.stats_ms(samples),
        "fleet_p50_ms": [r["p50_ms"] for r in runs],
        "runs": runs,
    }


def express_section(arms: dict[int, dict[bool, list[dict[str, Any]]]], default: bool, reps: int) -> dict[str, Any]:
    results = []
    for n, runs in arms.items():
        on, off = _pool(True, runs[True]), _pool(False, runs[False])
        entry: dict[str, Any] = {"n": n, "on": on, "off": off}
        if on is not None and off is not None:
            entry["off_over_on_p50"] = off["p50_ms"] / on["p50_ms"]
            entry["off_over_on_p99"] = off["p99_ms"] / on["p99_ms"]
            entry["faster"] = "on" if on["p50_ms"] <= off["p50_ms"] else "off"
        results.append(entry)
    order = "per N: the nodes' default first, then the other; with more reps the order alternates"
    return {"default": default, "env": EXPRESS_ENV, "reps": reps, "order": order, "results": results}


def network_estimates(mpc: dict[str, Any], fanout: dict[str, Any]) -> None:
    """Add, per N with a measured floor and round, DP-CSAS's time over the network if every
    iteration cost only one fan-out floor, next to MPC-CSAS's measured round."""
    by_n = {e["n"]: e for e in fanout["results"]}
    for case in mpc["cases"]:
        e = by_n.get(case["n"])
        if e is None or e["floor"] is None:
            continue
        floor_s = e["floor"]["p50_ms"] / 1e3
        case["dpcsas_network_estimate_s"] = {str(r["mu_fraction"]): r["iterations"] * floor_s for r in case["dpcsas"]}
        if e["round"] is not None:
            case["mpc_network_round_s"] = e["round"]["p50_ms"] / 1e3


KEY_OPS = ("seal", "unseal", "sign", "verify", "pack_share", "unpack_share", "pack_aggregate", "unpack_aggregate")


def _ms(entry: dict[str, Any] | None, key: str = "p50_ms") -> str:
    return "-" if entry is None else f"{entry[key]:.2f}"


def _fanout(doc: dict[str, Any]) -> Table:
    section = doc["fanout_vs_round"]
    t = Table(title=f"floor vs round (express {'on' if section['express'] else 'off'}), ms")
    for col in ("N", "floor p50", "floor p99", "round p50", "round p99", "round/floor p50", "<= 2x"):
        t.add_column(col, justify="right")
    for e in section["results"]:
        ratio = f"{e['ratio_p50']:.2f}" if "ratio_p50" in e else "-"
        within = str(e.get("within_2x", "-"))
        t.add_row(str(e["n"]), _ms(e["floor"]), _ms(e["floor"], "p99_ms"), _ms(e["round"]),
                  _ms(e["round"], "p99_ms"), ratio, within)  # fmt: skip
    return t


def _express(doc: dict[str, Any]) -> Table:
    t = Table(title="round latency, express on vs off, ms")
    for col in ("N", "on p50", "on p99", "off p50", "off p99", "off/on p50", "faster"):
        t.add_column(col, justify="right")
    for e in doc["express"]["results"]:
        ratio = f"{e['off_over_on_p50']:.2f}" if "off_over_on_p50" in e else "-"
        t.add_row(str(e["n"]), _ms(e["on"]), _ms(e["on"], "p99_ms"), _ms(e["off"]), _ms(e["off"], "p99_ms"),
                  ratio, e.get("faster", "-"))  # fmt: skip
    return t


def _mpc(doc: dict[str, Any]) -> Table:
    t = Table(title="MPC-CSAS (1 round, fake link) vs DP-CSAS, in-process")
    for col in ("N", "method", "iterations", "wall s", "speed km/h", "error km/h", "time / MPC"):
        t.add_column(col, justify="right")
    for case in doc["mpc_vs_dpcsas"]["cases"]:
        m = case["mpc"]
        t.add_row(str(case["n"]), "MPC-CSAS", "1", f"{m['wall_s']:.4f}", f"{m['speed_kmh']:.2f}",
                  f"{m['error_kmh']:.3f}", "1")  # fmt: skip
        for r in case["dpcsas"]:
            ratio = case["time_ratio_dpcsas_over_mpc"][str(r["mu_fraction"])]
            t.add_row("", f"DP-CSAS mu={r['mu_fraction']}", str(r["iterations"]), f"{r['wall_s']:.3f}",
                      f"{r['speed_kmh']:.2f}", f"{r['error_kmh']:.3f}", f"{ratio:.0f}")  # fmt: skip
    return t


def _bytes_and_ops(doc: dict[str, Any]) -> Table:
    t = Table(title="share frame bytes and per-operation costs")
    t.add_column("item")
    t.add_column("value", justify="right")
    for s in doc["bytes"]:
        t.add_row(f"share M={s['M']}: payload + overhead = frame",
                  f"{s['share_payload']} + {s['overhead_bytes']} = {s['share_frame']} B")  # fmt: skip
    ops = doc["crypto_codec"]["ops"]
    for name in KEY_OPS:
        t.add_row(name, f"{ops[name]['us']:.1f} us")
    for n, path in doc["crypto_codec"]["vehicle_round_cpu_us"].items():
        t.add_row(f"one vehicle's CPU per round, N={n} (hot loop)", f"{path['us']:.0f} us")
        handle = ops.get(f"vehicle_handle_announce_n{n}", {})
        if "us_cold" in handle:
            t.add_row(f"  its seat handled after a {1000 * handle['cold_pause_s']:.0f} ms pause, N={n}",
                      f"{handle['us_cold']:.0f} us (hot {handle['us']:.0f})")  # fmt: skip
    return t


def _round_latency(doc: dict[str, Any]) -> Table:
    t = Table(title="round latency: bare floor, protocol skeleton, round (ms)")
    for col in ("N", "floor p50", "floor p99", "skeleton p50", "skeleton p99", "round p50", "round p99",
                "round/skeleton p50"):  # fmt: skip
        t.add_column(col, justify="right")

    def ms(x: float | None) -> str:
        return "-" if x is None else f"{x:.2f}"

    for e in doc["round_latency"]:
        t.add_row(str(e["N"]), ms(e["floor_p50"]), ms(e["floor_p99"]), ms(e["skeleton_p50"]), ms(e["skeleton_p99"]),
                  ms(e["round_p50"]), ms(e["round_p99"]), ms(e["ratio_p50"]))  # fmt: skip
    return t


def _us(x: float | None) -> str:
    return "-" if x is None else f"{x:.0f} us"


def summary(doc: dict[str, Any]) -> None:
    """Print the summary tables of whatever sections ``doc`` holds."""
    if doc.get("round_latency"):
        console.print(_round_latency(doc))
    for e in doc.get("cpu_per_round_us") or []:
        console.print(f"cpu per round N={e['N']}: vehicle {_us(e['vehicle'])}, base {_us(e['base'])}, "
                      f"router {_us(e['router'])}; skeleton vehicle {_us(e['skeleton_vehicle'])}, "
                      f"router {_us(e['skeleton_router'])}")  # fmt: skip
    for e in doc.get("mpyc") or []:
        if e.get("wall_s") is None:
            console.print(f"mpyc N={e['N']}: skipped ({e.get('skipped', 'failed')})")
            continue
        speedup = "-" if e["speedup"] is None else f"{e['speedup']:.0f}x"
        round_ms = e["round_p50_ms"] or float("nan")
        console.print(f"mpyc N={e['N']}: {e['wall_s']:.3f} s per advice (correct: {e['correct']}), "
                      f"MPC-CSAS round p50 {round_ms:.1f} ms: MPyC/MPC-CSAS {speedup}")  # fmt: skip
    if doc.get("bytes"):
        console.print("share bytes (payload / frame): " + ", ".join(
            f"M={b['M']} {b['share_payload']}/{b['share_frame']}" for b in doc["bytes"]))  # fmt: skip
    console.print(_fanout(doc))
    holds = doc["fanout_vs_round"]["holds"]
    console.print(
        f"target round p50 <= 2x floor at every N: {holds['round_p50_within_2x_floor_all_n']}; "
        f"case 1 round p50 <= 3 ms: {holds['case1_round_p50_within_3ms']}"
    )
    console.print(_express(doc))
    if doc.get("mpc_vs_dpcsas") is not None:
        console.print(_mpc(doc))
    console.print(_bytes_and_ops(doc))
    for e in doc.get("scale") or []:
        console.print(f"scale: N={e['n']} fake-link round {e['round_s']:.3f} s, "
                      f"{e['bytes_per_vehicle']:.0f} B received per vehicle")  # fmt: skip
    for e in doc.get("loss") or []:
        console.print(f"loss p={e['p']:g} N={e['n']}: {e['complete_pct']}% of {e['rounds']} rounds complete, "
                      f"{e['wrong']} wrong, p50 {e['p50_ms']:.0f} ms, {e['lost_frames']} frames lost")  # fmt: skip
