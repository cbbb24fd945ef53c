"""Faults a deployment meets: the router restarted, the base station restarted, a vehicle cut off.

Each test runs the paper's case 1 (base, dummy, six vehicle processes) through a driver child
(``python -m nodes.bench.faults drive``, which ``mpccsas bench`` measures with too) that owns the
router and injects the fault just after an announce, so a round is most likely in flight.
What every test checks:

- rounds come back by themselves: ok rounds with the expected members after the fault; the
  recovery time is measured (printed as ``FAULT ...`` and recorded as a test property) and
  asserted with slack for a loaded machine (the targets, 5 s and the 2 s lease, are in README);
- no wrong advice: every ok round the launcher saw gives the grid optimum of exactly its
  members, no advice is adopted in a round that was not ok, and (from the transcripts, which
  also cover rounds the launcher's observer missed while the router was away) every result any
  vehicle accepted names the optimum of the members whose aggregates that round counted;
- nothing is left running: every process group the driver reported is empty at the end.
"""

from __future__ import annotations

import json
import os
import signal
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import pytest

from mpccsas.grid import SpeedGrid
from nodes.bench import faults
from nodes.net.zone_config import load as load_zone
from tests.integration import fleet_harness as harness
from tests.integration.procs import Proc, ProcSet

pytestmark = pytest.mark.integration

REPO = Path(__file__).resolve().parents[2]
CASE1 = REPO / "configs" / "paper_case1.toml"
ZONE = load_zone(CASE1)
GRID = ZONE.round.grid
MODELS = {vid: model for vid, model in ZONE.vehicle_ids()}
CASE1_IDS = sorted(MODELS)
CUT = faults.CUT  # without it the optimum moves (69.09 -> 67.73 km/h), so its absence shows
LEASE_MS = faults.LEASE_MS

DRIVER_TIMEOUT_S = faults.DRIVER_TIMEOUT_S
RECOVERY_TARGET_S = 5.0
RECOVERY_LIMIT_S = 15.0
"""What the tests assert: the 5 s target with slack for a 2-core machine shared with other runs."""
ROUTER_DOWN_S = faults.ROUTER_DOWN_S
EXCLUSION_LIMIT_S = 10.0


@dataclass
class Driven:
    """A finished driver: its events, the fault's timeline, and where its fleet wrote."""

    proc: Proc
    out: Path
    timeline: dict[str, Any]
    rounds: list[dict[str, Any]]
    pgids: list[int]


@pytest.fixture
def drive(procs: ProcSet, tmp_path: Path) -> Iterator[Callable[..., Driven]]:
    """Run a driver to its end. At teardown, whatever it started is SIGKILLed as a last resort
    (every process group it reported, anything naming the test's folder); the tests assert, in
    :func:`assert_all_stopped`, that there was nothing left to do."""
    pgids: list[int] = []
    out = tmp_path / "fleet"

    def run(scenario: str, *extra: str) -> Driven:
        argv = faults.driver_argv(CASE1, out, scenario, "--timeout", str(DRIVER_TIMEOUT_S), *extra)
        proc = procs.spawn(argv, f"faults-{scenario}")
        try:
            code = proc.wait(DRIVER_TIMEOUT_S + 60.0)
        finally:
            pgids.extend(e["pid"] for e in harness.events(proc, "spawned"))
        assert code == 0, f"driver exited {code}: {harness.events(proc, 'error')}\n{proc.stderr_tail()}"
        rounds = sorted(harness.events(proc, "round"), key=lambda r: int(r["round"]))
        assert len({r["round"] for r in rounds}) == len(rounds), "a round was recorded twice"
        return Driven(proc, out, harness.one_event(proc, "done")["timeline"], rounds, list(pgids))

    try:
        yield run
    finally:
        procs.stop_all()
        harness.kill_groups(pgids)
        harness.kill_pids(harness.live_pids_mentioning(str(out)))


def close(a: float | None, b: float | None) -> bool:
    return a is not None and b is not None and abs(a - b) <= harness.SPEED_TOLERANCE_KMH


def assert_no_wrong_advice(run: Driven) -> None:
    for rec in run.rounds:
        if rec["status"] == "ok":
            want = harness.oracle_kmh(rec["members"], MODELS, GRID)
            assert close(rec["advised_speed_kmh"], want), rec
            assert all(close(speed, want) for speed in rec["adopted"].values()), rec
            assert set(rec["adopted"]) <= set(rec["members"]), rec
        else:
            # "empty": no round at all (too few members back yet for the policy's minimum).
            assert rec["status"] in ("aborted", "empty"), rec
            assert not rec["adopted"], rec
    final = harness.one_event(run.proc, "done")["final"]
    for rid, view in final.items():
        if view["status"] == "ok":
            want = harness.oracle_kmh(view["members"], MODELS, GRID)
            assert all(close(speed, want) for speed in view["adopted"].values()), (rid, view)
        else:
            assert not view["adopted"], f"advice adopted in round {rid}, which was {view['status']}"
    accepted = transcript_advice(run.out, GRID, harness.DUMMY_ID)
    assert accepted, "no vehicle transcript holds a result"
    for vehicle, rid, members, speed in accepted:
        assert vehicle in members, (vehicle, rid, members)
        assert close(speed, harness.oracle_kmh(members, MODELS, GRID)), (vehicle, rid, members, speed)


def transcript_advice(out: Path, grid: SpeedGrid, dummy: str) -> list[tuple[str, int, list[str], float]]:
    """Every result a vehicle accepted, from the transcripts: (vehicle, round, the round's
    members, the speed it adopted).

    The members are the senders of the aggregates the base station accepted for that round
    (but the dummy): a round can only be decided with an aggregate from every member, and the
    base accepts none from anyone else. The adopted speed is the highest grid speed the result
    names (ties go to the highest speed; affine masks keep grid positions). This covers the
    rounds the launcher's observer may have missed while the router was away.
    """
    senders: dict[int, set[str]] = {}
    accepted: list[tuple[str, int, list[int]]] = []
    for path in sorted((out / "transcripts").glob("*.jsonl")):
        for line in path.read_text().splitlines():
            rec = json.loads(line)
            if rec["kind"] == "aggregate":
                senders.setdefault(int(rec["round"]), set()).add(rec["sender"])
            elif rec["kind"] == "result":
                accepted.append((path.stem, int(rec["round"]), list(rec["index"])))
    return [
        (node, rid, sorted(senders.get(rid, set()) - {dummy}), max(grid.speed_at(i) for i in index))
        for node, rid, index in accepted
    ]


def assert_all_stopped(run: Driven, *, may_need_kill: tuple[str, ...] = ()) -> None:
    """Every fleet child ended on SIGTERM (exit 0), except those allowed to need SIGKILL, and
    no process of any group the driver started (routers included) is running."""
    stopped = harness.one_event(run.proc, "stopped")["procs"]
    assert set(stopped) >= {harness.BASE_ID, harness.DUMMY_ID, *CASE1_IDS}
    for name, end in stopped.items():
        allowed = (0, -signal.SIGKILL) if name in may_need_kill else (0,)
        assert end["code"] in allowed and not end["alive"], (name, end)
    assert not run.proc.group_alive()
    assert len(run.pgids) >= len(stopped) + 1  # the fleet's children and the router(s)
    assert {g: harness.live_group_members(g) for g in run.pgids} == {g: [] for g in run.pgids}
    assert harness.live_pids_mentioning(str(run.out)) == []


def report(record_property: Callable[[str, object], None], name: str, seconds: float, target: float) -> None:
    print(f"FAULT {name} = {seconds:.3f} s (target {target:g} s)")
    record_property(name, round(seconds, 3))


# ------------------------------------------------------------------------------------ tests


@pytest.mark.timeout(240)
def test_rounds_resume_by_themselves_after_the_router_restarts(
    drive: Callable[..., Driven], record_property: Callable[[str, object], None]
) -> None:
    run = drive("router", "--down-s", str(ROUTER_DOWN_S), "--before", "3", "--after", "5")
    t = run.timeline
    # Nothing completes while the router is away (every frame crosses it).
    assert not [r for r in run.rounds if r["status"] == "ok" and t["t_fault"] < r["t_announce"] < t["t_ready"]]
    recovery = t["first_ok"]["t_end"] - t["t_ready"]
    report(record_property, "router_restart_s", recovery, RECOVERY_TARGET_S)
    assert 0 < recovery <= RECOVERY_LIMIT_S, t
    # Everyone came back: certificates fetched again, members re-learnt from their tokens.
    after = [r for r in run.rounds if r["t_announce"] >= t["t_ready"] and r["status"] == "ok"]
    assert len([r for r in after if r["members"] == CASE1_IDS]) >= 5
    assert {v for r in after for v in r["adopted"]} == set(CASE1_IDS)
    assert_no_wrong_advice(run)
    assert_all_stopped(run)


@pytest.mark.timeout(240)
def test_ok_rounds_come_back_after_the_base_station_restarts(
    drive: Callable[..., Driven], record_property: Callable[[str, object], None]
) -> None:
    run = drive("base", "--before", "3", "--after", "5")
    t = run.timeline
    recovery = t["first_ok"]["t_end"] - t["t_ready"]
    report(record_property, "base_restart_s", recovery, RECOVERY_TARGET_S)
    assert 0 < recovery <= RECOVERY_LIMIT_S, t
    # The new base's rounds have all six: no vehicle is stuck in the round the old base left
    # half done (its shares sent, no result ever coming), and each adopts the new advice.
    after = [r for r in run.rounds if r["t_announce"] >= t["t_ready"] and r["round"] >= 0]
    ok = [r for r in after if r["status"] == "ok"]
    assert len(ok) >= 5 and all(r["members"] == CASE1_IDS for r in ok), [(r["round"], r["members"]) for r in ok]
    assert {v for r in ok for v in r["adopted"]} == set(CASE1_IDS)
    assert min(r["round"] for r in after) > max(r["round"] for r in run.rounds if r["t_announce"] < t["t_fault"])
    assert_no_wrong_advice(run)
    assert_all_stopped(run)


@dataclass(frozen=True)
class Netns:
    name: str
    host_veth: str
    host_ip: str
    ns_ip: str


@pytest.fixture
def netns() -> Iterator[Netns]:
    """A network namespace with a veth pair to the root namespace; removed at teardown.

    Skips (with the reason) where namespaces cannot be made: not root, no ``ip``, or the kernel
    or a container refusing ``ip netns add``/veths."""
    why = faults.netns_unavailable()
    if why is not None:
        pytest.skip(why)
    name, host_veth, ns_veth, host_ip, ns_ip = faults.netns_names(os.getpid())
    ns = Netns(name, host_veth, host_ip, ns_ip)
    try:
        failed = faults.netns_setup(ns.name, ns.host_veth, ns_veth, ns.host_ip, ns.ns_ip)
        if failed is not None:
            pytest.skip(f"network namespaces unavailable here: {failed}")
        yield ns
    finally:
        faults.netns_cleanup(ns.name, ns.host_veth)
        assert not faults.netns_exists(ns.name) and not faults.link_exists(ns.host_veth)


@pytest.mark.timeout(240)
def test_a_vehicle_cut_off_by_the_network_is_excluded_within_its_lease(
    netns: Netns, drive: Callable[..., Driven], record_property: Callable[[str, object], None]
) -> None:
    run = drive("partition", "--cut", CUT, "--netns", netns.name, "--netns-router-ip", netns.host_ip,
                "--host-veth", netns.host_veth, "--lease-ms", str(LEASE_MS),
                "--before", "3", "--after", "5")  # fmt: skip
    t = run.timeline
    remaining = [v for v in CASE1_IDS if v != CUT]
    # Before the cut the vehicle behind the veth was a member like any other.
    before = [r for r in run.rounds if r["status"] == "ok" and r["t_end"] < t["t_fault"]]
    assert len(before) >= 3 and all(r["members"] == CASE1_IDS for r in before)
    assert CUT in {v for r in before for v in r["adopted"]}
    # It was still running (silent, not dead): its token went with the router's link lease.
    assert t["cut_alive"] is True
    assert t["t_token_gone"] is not None, t
    gone = t["t_token_gone"] - t["t_fault"]
    excluded = t["first_ok"]["t_announce"] - t["t_fault"]
    report(record_property, "partition_token_gone_s", gone, LEASE_MS / 1e3)
    report(record_property, "partition_excluded_s", excluded, LEASE_MS / 1e3)
    assert 0 < gone <= EXCLUSION_LIMIT_S and 0 < excluded <= EXCLUSION_LIMIT_S, t
    after = [r for r in run.rounds if r["status"] == "ok" and r["t_announce"] >= t["first_ok"]["t_announce"]]
    assert len(after) >= 5 and all(r["members"] == remaining for r in after), [r["members"] for r in after]
    assert not close(harness.oracle_kmh(remaining, MODELS, GRID), harness.oracle_kmh(CASE1_IDS, MODELS, GRID))
    assert_no_wrong_advice(run)
    # The cut vehicle cannot say goodbye over a dead link: it may need the SIGKILL.
    assert_all_stopped(run, may_need_kill=(CUT,))
