"""A live flood through real processes (issue 8, point 5): no frame changes an advice or kills a node.

A real router, then ``mpccsas fleet`` (base station, dummy and six vehicle processes) on the paper's
case 1 with a complete graph (every pair of vehicles exchanges shares both ways, so reflecting a
share has somewhere to go) twice: once alone (the baseline), once with the hostile client of
:mod:`tests.integration.flood` alongside, started with the fleet; the flood itself waits until
rounds are running. The test process never opens a zenoh session: it reads fleet.json, the flood's
JSON and the node logs.

Pass criteria, on the flooded run's fleet.json: (a) every ok round's advice is its oracle;
(b) ok rounds per second (ok rounds over the span of the rounds' ``t_end``) are at least half the
baseline's; (c) every node is alive at the end; (d) the nodes counted rejections; (e) the flood's
frames reached the checks behind the version, size and layout checks: for each group of
receivers (:data:`RECEIVERS`: the vehicles and the dummy, the base station, the launcher's
observer) the well-formed frames from fresh, never certified ids ended ``unknown_sender`` (their
certificate fetch failed, or a seat from anyone but the base) or ``park_full``, in at least
:data:`MIN_FRESH_RATIO` of their share of what the flood sent the group (:func:`fresh_view`);
for the launcher that is the advice frames, sealed to it, getting past the advice layout check;
(f) no frame but the scheduled ``oversized`` ones was over its key's limit. A summary
(frames sent per kind, rejections per reason, (e)'s figures per group, rounds with and without
the flood, the rate ratio, node crashes found in the logs) goes to ``tmp_path/flood_summary.json``,
stdout (``pytest -s``) and, when ``MPCCSAS_RESULTS_DIR`` is set, ``$MPCCSAS_RESULTS_DIR/flood.json``.
It is written before the checks, so a failing run still leaves its figures.

Run: ``.venv/bin/python -m pytest -s tests/integration/test_flood.py`` (about a minute on 2 cores:
~30 s of baseline rounds, then the 30 s flood).
"""

from __future__ import annotations

import json
import os
import shutil
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest

from nodes.launch.fleet import OBSERVER_ID
from nodes.net.zone_config import load as load_zone
from tests.integration import fleet_harness as harness
from tests.integration.conftest import Router, start_router
from tests.integration.procs import Proc, ProcError, ProcSet, python_argv

pytestmark = pytest.mark.integration

REPO = Path(__file__).resolve().parents[2]
CASE1 = REPO / "configs" / "paper_case1.toml"
ZONE = load_zone(CASE1)
VEHICLES = sorted(vid for vid, _ in ZONE.vehicle_ids())

ROUNDS = 100
PERIOD_S = 0.25
"""100 rounds 0.25 s apart take ~28 s on a 2-core machine: about as long as the flood."""
PER_KIND = 10_000
FLOOD_S = 30.0
FLOOD_READY_S = 30.0
FLOOD_WAIT_S = 90.0
"""How long the flood waits for running rounds before flooding anyway."""
FLEET_TIMEOUT_S = 90.0
"""The launcher's own limit on its round phase (it then exits 1 without fleet.json): twice the
baseline's ~28 s plus slack, so a run at half the baseline rate still finishes."""
FLEET_EXIT_S = FLEET_TIMEOUT_S + 60.0  # + booting 8 processes and stopping them
FLOOD_EXIT_S = FLOOD_S + 30.0
"""After the fleet is done: the flood finishes its paced run, or is stopped (it still reports)."""
MIN_RATE_RATIO = 0.5
SPEED_TOLERANCE_KMH = 1e-6
RECEIVERS: dict[str, tuple[tuple[str, ...], dict[str, tuple[str, ...]]]] = {
    "vehicles": ((*VEHICLES, harness.DUMMY_ID),
                 {k: (*VEHICLES, harness.DUMMY_ID) for k in ("share", "seat", "nack")}),
    "base": ((harness.BASE_ID,), {"aggregate": ("*",), "graph": ("*",), "nack": (harness.BASE_ID,)}),
    "launcher": ((OBSERVER_ID,), {"report": ("*",), "advice": (OBSERVER_ID,)}),
}  # fmt: skip
"""Who in this fleet takes which of the flood's frames: group -> (its nodes, {kind: receivers as the
flood tallies them}). Nobody subscribes to the announce, result and positions keys (vehicles get
the announce on their seat key; no bridge runs)."""
NOT_FLOOD_FRAMES = frozenset({"cert_invalid", "fetch_queue_full", "wildcard_key"})
"""Counters that are not the flood's frames to a group's keys: certificate replies (the flood's
junk), fetches not queued, and frames on wildcard keys (counted by every subscriber they match)."""
FRESH_OUTCOMES = ("unknown_sender", "park_full")
"""Where a well-formed frame from a never-certified id ends: its fetch fails (or its key's senders
are known in advance), or the parking budget refuses it. ``auth`` needs a known key: it is not a
fresh id's outcome (and reflections, forged signatures and mutated frames end there too)."""
MIN_FRESH_RATIO = 0.75
"""(e): fresh-id frames' share of a group's counted rejections over their share of what the flood
sent the group. About 1 when they get past the first checks (the flood's own losses under DROP
hit every family alike); about 0 for the vehicles and 0.5 for the base station and the launcher
when the envelopes (or the advice) are of another layout: only their signed reports get through."""


@pytest.fixture
def cleanup(procs: ProcSet, tmp_path: Path) -> Iterator[None]:
    """At teardown stop the test's children (``procs``: SIGTERM, then SIGKILL, per process group),
    then SIGKILL anything left that names ``tmp_path`` (the fleet's nodes are in their own groups)."""
    try:
        yield
    finally:
        procs.stop_all()
        harness.kill_pids(harness.live_pids_mentioning(str(tmp_path)))


def complete_graph_config(tmp_path: Path) -> Path:
    text = CASE1.read_text()
    assert 'topology = "ring"' in text
    path = tmp_path / "case1-complete.toml"
    path.write_text(text.replace('topology = "ring"', 'topology = "complete"'))
    return path


def start_fleet(procs: ProcSet, router: Router, config: Path, out: Path) -> Proc:
    return procs.spawn(
        python_argv("nodes.cli", "fleet", "--config", str(config), "--connect", router.endpoint,
                    "--rounds", str(ROUNDS), "--period", str(PERIOD_S), "--timeout", str(FLEET_TIMEOUT_S),
                    "--out", str(out)),
        f"fleet-{out.name}",
    )  # fmt: skip


def crashes(out: Path, launcher: Proc) -> dict[str, str]:
    """Node (log name, or "launcher") -> the exception line of the last traceback it logged."""
    texts = {log.stem: log.read_text(errors="replace") for log in sorted((out / "logs").glob("*.log"))}
    texts["launcher"] = launcher.stderr_tail(400)
    found = {}
    for name, text in texts.items():
        if "Traceback" in text:
            lines = text[text.rindex("Traceback") :].splitlines()
            found[name] = next((line for line in lines[1:] if line and not line[0].isspace()), lines[-1])[:300]
    return found


def rounds_view(out: Path, launcher: Proc, code: int, window: tuple[float, float] | None = None) -> dict[str, Any]:
    """What a fleet run gave: its rounds, ok rate, wrong advice and the new fleet.json keys."""
    path = out / "fleet.json"
    view: dict[str, Any] = {"fleet_exit": code, "fleet_json": path.is_file(), "crashes": crashes(out, launcher)}
    if not path.is_file():
        return view
    report = json.loads(path.read_text())
    rounds = report["rounds"]
    ok = [r for r in rounds if r["status"] == "ok"]
    ends = sorted(r["t_end"] for r in rounds if isinstance(r.get("t_end"), float))
    span = ends[-1] - ends[0] if len(ends) == len(rounds) and len(ends) > 1 else None
    view |= {
        "rounds_ok": len(ok), "rounds_aborted": len(rounds) - len(ok),
        "abort_reasons": sorted({r["reason"] for r in rounds if r["status"] != "ok"})[:10],
        "span_s": span, "rate_per_s": len(ok) / span if span else None,
        "wrong_advice": [{"round": r["round"], "advised": r["advised_speed_kmh"], "oracle": r["oracle_speed_kmh"]}
                         for r in ok if not close(r["advised_speed_kmh"], r["oracle_speed_kmh"])],
        "alive_at_end": report.get("alive_at_end"), "rejected": report.get("rejected"),
        "rejected_by_node": report.get("rejected_by_node"), "observer_rejected": report.get("observer_rejected"),
        "wall_s": report.get("wall_s"),
    }  # fmt: skip
    if window is not None and span is not None:
        during = [r for r in ok if window[0] <= r["t_end"] <= window[1]]
        view["rate_during_flood_per_s"] = len(during) / (window[1] - window[0])
    return view


def close(advised: float | None, oracle: float | None) -> bool:
    """Advice matches the oracle. None (the members adopted different speeds, or none reported
    one in time) is not a match: it may hide a wrong one."""
    return advised is not None and oracle is not None and abs(advised - oracle) <= SPEED_TOLERANCE_KMH


def fresh_view(flooded: dict[str, Any], flood: dict[str, Any]) -> dict[str, dict[str, Any]]:
    """Per group of :data:`RECEIVERS`: frames the flood put on its keys (``sent``) and how many of
    them were well-formed from fresh ids (``fresh``); what its nodes counted (``counted``, every
    reason but :data:`NOT_FLOOD_FRAMES`) and how many ended in :data:`FRESH_OUTCOMES`
    (``fresh_outcomes``); at the base station both less one per member token the flood declared, as
    it counts a token it cannot certify ``unknown_sender``; ``ratio``, the outcomes' share of what
    was counted over the fresh frames' share of what was sent (None without figures)."""
    by_node: dict[str, dict[str, int]] = flooded.get("rejected_by_node") or {}
    view = {}
    for group, (nodes, keys) in RECEIVERS.items():
        sent, fresh = _tally(flood.get("to", {}), keys), _tally(flood.get("fresh", {}), keys)
        counts = [by_node.get(n, {}) for n in nodes]
        counted = sum(n for c in counts for reason, n in c.items() if reason not in NOT_FLOOD_FRAMES)
        outcomes = sum(c.get(reason, 0) for c in counts for reason in FRESH_OUTCOMES)
        if group == "base":
            outcomes, counted = max(outcomes - flood.get("tokens", 0), 0), max(counted - flood.get("tokens", 0), 0)
        ratio = (outcomes / counted) / (fresh / sent) if counted and fresh and sent else None
        view[group] = {"sent": sent, "fresh": fresh, "counted": counted, "fresh_outcomes": outcomes, "ratio": ratio}
    return view


def _tally(table: dict[str, dict[str, int]], keys: dict[str, tuple[str, ...]]) -> int:
    """Frames of a flood tally (kind -> receiver -> n) on ``keys`` (kind -> receivers)."""
    return sum(table.get(kind, {}).get(r, 0) for kind, receivers in keys.items() for r in receivers)


def checks(base: dict[str, Any], flooded: dict[str, Any], flood: dict[str, Any]) -> list[str]:
    """The pass criteria, each failure as a sentence (all of them, not only the first)."""
    failures = []
    if not flood or any(flood["sent"].get(k, 0) < PER_KIND for k in flood.get("sent", {})) or not flood["reflections"]:
        failures.append(f"the flood did not run in full: {flood.get('sent')}, reflections {flood.get('reflections')}")
    if not flooded["fleet_json"]:
        crashed = flooded["crashes"] or "no traceback in the logs"
        return [*failures, f"flooded fleet wrote no fleet.json (exit {flooded['fleet_exit']}); crashes: {crashed}"]
    if flooded["wrong_advice"]:
        failures.append(f"(a) wrong or missing advice in ok rounds: {flooded['wrong_advice'][:10]}")
    if base.get("rate_per_s") is None or flooded["rate_per_s"] is None:
        failures.append("(b) rounds lack t_end: no rate (fleet.json predates t_announce/t_end)")
    elif flooded["rate_per_s"] < MIN_RATE_RATIO * base["rate_per_s"]:
        failures.append(f"(b) ok rounds/s {flooded['rate_per_s']:.2f} with the flood < {MIN_RATE_RATIO} x "
                        f"{base['rate_per_s']:.2f} without")  # fmt: skip
    alive = flooded["alive_at_end"]
    if not isinstance(alive, dict) or not alive or not all(alive.values()):
        failures.append(f"(c) not every node alive at the end: {alive}; crashes: {flooded['crashes']}")
    rejected = flooded["rejected"]
    if not isinstance(rejected, dict) or not sum(rejected.values()) > 0:
        failures.append(f"(d) no rejection counted: rejected = {rejected}")
    for group, figures in fresh_view(flooded, flood).items():
        if figures["ratio"] is None or figures["ratio"] < MIN_FRESH_RATIO:
            failures.append(f"(e) {group}: well-formed frames from fresh ids did not end {'/'.join(FRESH_OUTCOMES)} "
                            f"(ratio {figures['ratio']} < {MIN_FRESH_RATIO}): {figures}")  # fmt: skip
    over, oversized = flood.get("over_limit"), flood.get("families", {}).get("oversized", 0)
    if over is None or over > oversized:
        failures.append(f"(f) {over} frames over their key's limit, of which {oversized} scheduled oversized")
    return failures


def finish(proc: Proc, timeout: float) -> int:
    """The child's exit code once it ends by itself within ``timeout`` s, else once stopped
    (SIGTERM: the launcher then exits 130 without fleet.json, the flood still reports)."""
    try:
        return proc.wait(timeout)
    except ProcError:
        return proc.stop()


@pytest.mark.timeout(300)
def test_flood_changes_no_advice_and_kills_no_node(procs: ProcSet, tmp_path: Path, cleanup: None) -> None:
    config = complete_graph_config(tmp_path)
    router = start_router(procs)

    baseline_out = tmp_path / "baseline"
    launcher = start_fleet(procs, router, config, baseline_out)
    code = launcher.wait(FLEET_EXIT_S)
    base = rounds_view(baseline_out, launcher, code)
    assert code == 0 and base.get("rounds_ok") == ROUNDS, f"the baseline run failed: {base}"

    flooded_out, flood_json = tmp_path / "flooded", tmp_path / "flood.json"
    fleet = start_fleet(procs, router, config, flooded_out)
    flood = procs.spawn(
        python_argv("tests.integration.flood", "--connect", router.endpoint, "--zone", ZONE.zone,
                    "--ids", ",".join([*VEHICLES, harness.DUMMY_ID]), "--base-id", harness.BASE_ID,
                    "--driver", OBSERVER_ID,
                    "--per-kind", str(PER_KIND), "--duration", str(FLOOD_S), "--wait-s", str(FLOOD_WAIT_S),
                    "--out", str(flood_json)),
        "flood",
    )  # fmt: skip
    flood.wait_ready(FLOOD_READY_S)
    fleet_code, flood_code = finish(fleet, FLEET_EXIT_S), finish(flood, FLOOD_EXIT_S)
    attack: dict[str, Any] = json.loads(flood_json.read_text()) if flood_json.is_file() else {}
    window = (attack["t_flood_start"], attack["t_flood_end"]) if attack.get("t_flood_end") else None
    flooded = rounds_view(flooded_out, fleet, fleet_code, window)

    base_rate, flood_rate = base.get("rate_per_s"), flooded.get("rate_per_s")
    summary = {
        "rounds": ROUNDS, "period_s": PERIOD_S, "per_kind": PER_KIND, "flood_duration_s": FLOOD_S,
        "flood_exit": flood_code, "sent": attack.get("sent"), "flood": attack,
        "rejected": flooded.get("rejected"), "rejected_by_node": flooded.get("rejected_by_node"),
        "fresh_by_group": fresh_view(flooded, attack),
        "baseline": base, "flooded": flooded,
        "rate_ratio": flood_rate / base_rate if base_rate and flood_rate is not None else None,
    }  # fmt: skip
    summary["failures"] = failures = checks(base, flooded, attack)
    text = json.dumps(summary, indent=2, sort_keys=True)
    (tmp_path / "flood_summary.json").write_text(text + "\n")
    print(text)
    if results := os.environ.get("MPCCSAS_RESULTS_DIR"):
        Path(results).mkdir(parents=True, exist_ok=True)
        shutil.copyfile(tmp_path / "flood_summary.json", Path(results) / "flood.json")
    assert flood_code == 0, f"the flood exited {flood_code}: {flood.stderr_tail()}"
    assert not failures, "\n".join(failures)
