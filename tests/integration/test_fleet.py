"""A static fleet as real processes: base station, dummy and one process per vehicle, a real router.

Two ways in: the ``mpccsas fleet`` command line (``python -m nodes.cli fleet``, the console
script's ``main``), and a driver child (``tests/integration/fleet_harness.py``) that runs
:class:`nodes.launch.fleet.Fleet` and :class:`nodes.roles.observer.Observer` with a scenario: kill a vehicle,
add one, or let a hostile client loose on the nodes' keys. The test process never opens a zenoh
session; it reads what the children print and write (fleet.json, node logs, ``EVENT`` lines)
and scans /proc to check that nothing is left behind.
"""

from __future__ import annotations

import json
import re
import signal
import time
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import pytest

from mpccsas.experiments import small_case
from mpccsas.grid import SpeedGrid
from nodes.net.zone_config import load as load_zone
from tests.integration import fleet_harness as harness
from tests.integration.conftest import Router
from tests.integration.procs import Proc, ProcSet, free_port, python_argv

pytestmark = pytest.mark.integration

REPO = Path(__file__).resolve().parents[2]
CASE1 = REPO / "configs" / "paper_case1.toml"
ZONE = load_zone(CASE1)
GRID: SpeedGrid = ZONE.round.grid
MODELS = {vid: model for vid, model in ZONE.vehicle_ids()}  # the six vehicles of case 1
CASE1_IDS = sorted(MODELS)
PARTICIPANTS = [*CASE1_IDS, harness.DUMMY_ID]
KILLED = "R018-1"  # without it the optimum moves (69.09 -> 67.73 km/h), so its absence shows
ADDED, ADDED_MODEL = "bimodal-1", "bimodal"  # with it the optimum moves (69.09 -> 88.18 km/h)
VICTIM = "R005-1"

FLEET_READY_S = 90.0  # 8 Python processes booting on a busy 2-core machine
DRIVER_TIMEOUT_S = 90.0
CLI_EXIT_S = 30.0


def cli_argv(*args: str) -> list[str]:
    """argv of ``mpccsas ...`` (the console script runs ``nodes.cli:main``)."""
    return python_argv("nodes.cli", *args)


def close(a: float | None, b: float | None) -> bool:
    return a is not None and b is not None and abs(a - b) <= harness.SPEED_TOLERANCE_KMH


@dataclass
class FleetRun:
    """Where a test's fleet writes (``out``) and the process groups its driver reported."""

    out: Path
    pgids: list[int] = field(default_factory=list)


@pytest.fixture
def run(procs: ProcSet, tmp_path: Path) -> Iterator[FleetRun]:
    """A fleet's output folder; at teardown nothing the test started may survive.

    First the ``procs`` children are stopped (SIGTERM: a driver or launcher then stops its fleet
    itself, ``Fleet.stop()`` in a ``finally``); then, as a last resort, whatever is left of the
    reported process groups, and any process whose arguments name this test's folder, is
    SIGKILLed. Tests assert that there was nothing to do.
    """
    fleet_run = FleetRun(tmp_path / "fleet")
    try:
        yield fleet_run
    finally:
        procs.stop_all()
        harness.kill_groups(fleet_run.pgids)
        harness.kill_pids(harness.live_pids_mentioning(str(fleet_run.out)))


def run_driver(procs: ProcSet, run: FleetRun, router: Router, scenario: str, *extra: str) -> Proc:
    """Run a fleet driver to the end; return it (exit code 0 checked, events readable)."""
    argv = harness.driver_argv(router.endpoint, CASE1, run.out, scenario, "--timeout", str(DRIVER_TIMEOUT_S), *extra)
    driver = procs.spawn(argv, f"driver-{scenario}")
    try:
        driver.wait_ready(FLEET_READY_S)
        code = driver.wait(DRIVER_TIMEOUT_S + 30.0)
    finally:
        run.pgids.extend(e["pid"] for e in harness.events(driver, "spawned"))
    assert code == 0, f"driver exited {code}: {harness.events(driver, 'error')}\n{driver.stderr_tail()}"
    return driver


def rounds_of(driver: Proc) -> list[dict[str, Any]]:
    """The driver's round records in round order (a round waiting for late advice ends later)."""
    records = sorted(harness.events(driver, "round"), key=lambda r: int(r["round"]))
    assert len({r["round"] for r in records}) == len(records), "a round was recorded twice"
    return records


def assert_no_wrong_advice(driver: Proc, records: list[dict[str, Any]]) -> None:
    """Every ok round's advice is the grid optimum of exactly its members (computed here, from
    the models the test configured) and every member that adopted advice adopted that speed; no
    vehicle adopted any advice for a round that was not ok (checked on all advice seen, late too).

    A member may miss a round's advice (see :func:`reordered_genuine`: a result overtaken by the
    next announce is dropped as stale), so "every member adopted" is not required: a missing
    recommendation is not a wrong one.
    """
    models = {**MODELS, ADDED: ADDED_MODEL}
    for rec in records:
        if rec["status"] == "ok":
            want = harness.oracle_kmh(rec["members"], models, GRID)
            assert close(rec["advised_speed_kmh"], want), rec
            assert close(rec["oracle_speed_kmh"], want), rec
            assert all(close(speed, want) for speed in rec["adopted"].values()), rec
            assert set(rec["adopted"]) <= set(rec["members"]), rec
        else:
            assert rec["status"] == "aborted", rec
            assert rec["advised_speed_kmh"] is None and not rec["adopted"], rec
    final = harness.one_event(driver, "done")["final"]
    for rid, view in final.items():
        if view["status"] == "ok":
            want = harness.oracle_kmh(view["members"], models, GRID)
            assert all(close(speed, want) for speed in view["adopted"].values()), (rid, view)
        else:
            assert not view["adopted"], f"advice adopted in round {rid}, which was {view['status']}"


def assert_all_stopped(driver: Proc, pgids: list[int], *, killed: tuple[str, ...] = (), restarted: int = 0) -> None:
    """After ``Fleet.stop()``: every child ended (SIGTERM -> exit 0, so none needed SIGKILL except
    those the test killed) and no process of any process group the driver started is running
    (``restarted``: processes the driver replaced, whose groups it also reported)."""
    stopped = harness.one_event(driver, "stopped")["procs"]
    assert set(stopped) >= {harness.BASE_ID, harness.DUMMY_ID, *CASE1_IDS}
    for name, end in stopped.items():
        assert end["code"] == (-signal.SIGKILL if name in killed else 0), (name, end)
        assert not end["alive"], name
    assert not driver.group_alive()
    assert len(pgids) == len(stopped) + restarted
    assert {pgid: harness.live_group_members(pgid) for pgid in pgids} == {pgid: [] for pgid in pgids}


def reordered_genuine(line: str, replayed_round: int | None = None) -> bool:
    """A rejection of a genuine base message that arrived out of order (not of an attack).

    A node's state machine names the sender only for authenticated messages, so a rejection
    with ``sender=base`` is of a message the base really signed: either the injector's replay of
    ``replayed_round`` or a genuine one that arrived out of order. Zenoh orders samples per
    subscriber, not across a node's announce and result subscribers, so a result or abort
    published just before the next announce can arrive after it (and, at the dummy, which takes
    no part in a ring round, a result can even overtake its own round's announce).
    """
    return ", sender=base," in line and (replayed_round is None or f"(round={replayed_round}," not in line)


def after_the_run(line: str, last_round: int) -> bool:
    """A rejection of a genuine node's message while the fleet was being stopped: of a round
    just after the last one the driver saw (members leaving abort the round, the next one
    starts), or a late frame of a member that already left (its key forgotten). The attack's
    frames from members' ids carry keys that are known, so they are never ``unknown_sender``."""
    genuine = (*CASE1_IDS, "base", harness.DUMMY_ID)
    match = re.search(r"\(round=(\d+), sender=([A-Za-z0-9_.-]+),", line)
    if match is not None and last_round < int(match.group(1)) <= last_round + 64 and match.group(2) in genuine:
        return True
    late = re.search(r"unknown_sender .* from ([A-Za-z0-9_.-]+): no valid certificate", line)
    return late is not None and late.group(1) in genuine


def log_lines(out: Path, node: str, needle: str) -> list[str]:
    return [line for line in (out / "logs" / f"{node}.log").read_text().splitlines() if needle in line]


# ------------------------------------------------------------------------------------ tests


@pytest.mark.timeout(150)
def test_case1_as_processes_gives_the_in_process_advice(procs: ProcSet, run: FleetRun, router: Router) -> None:
    out = run.out
    cli = procs.spawn(
        cli_argv("fleet", "--config", str(CASE1), "--connect", router.endpoint, "--rounds", "20",
                 "--period", "0.1", "--out", str(out), "--timeout", "90"),
        "fleet-cli",
    )  # fmt: skip
    code = cli.wait(120.0)
    # The launcher is gone, and so is every process it started (each had --key <out>/keys/...).
    assert harness.live_pids_mentioning(str(out)) == []
    assert (out / "fleet.json").is_file(), cli.stderr_tail()

    report = json.loads((out / "fleet.json").read_text())
    assert report["processes"] == {"vehicles": 6, "base": 1, "dummy": 1}
    assert report["observer_rejected"] == {}
    rounds = report["rounds"]
    assert len(rounds) == 20
    in_process = {small_case((1.0, 0.0), seed)["advised_speed_kmh"] for seed in (0, 1, 2)}
    assert len(in_process) == 1, in_process
    expected = in_process.pop()
    assert close(expected, harness.oracle_kmh(CASE1_IDS, MODELS, GRID))
    assert abs(expected - 69.09) < 0.01  # the paper's case 1
    for rec in rounds:
        assert rec["status"] == "ok", rec
        assert rec["members"] == CASE1_IDS, rec
        assert rec["M"] == GRID.m
        assert close(rec["advised_speed_kmh"], expected), rec
        assert close(rec["oracle_speed_kmh"], expected), rec
        assert rec["dummy_used"] is False  # a ring has no sinks
        # One share per ring edge (counted from the advice of those who adopted it), and on a
        # busy machine a resend or two that a nack asked for; each at least the M ring elements
        # it carries (8 bytes each); one aggregate per member.
        assert 1 <= rec["messages"]["shares"] <= 12 and rec["messages"]["aggregates"] == 6, rec
        assert rec["bytes"]["shares"] / rec["messages"]["shares"] >= 8 * GRID.m, rec
        assert rec["bytes"]["aggregates"] > 0 and rec["bytes"]["control"] > 0, rec
    assert [r["round"] for r in rounds] == sorted(r["round"] for r in rounds)
    # A clean run rejects nothing (so the rejections counted in the injection test are the attack's).
    last = max(r["round"] for r in rounds)
    for log in (out / "logs").glob("*.log"):
        lines = [line for line in log.read_text().splitlines() if "rejected" in line]
        assert [line for line in lines if not reordered_genuine(line) and not after_the_run(line, last)] == [], log.name
    assert code == 0, cli.stderr_tail()  # the launcher's own check against its oracle agrees


@pytest.mark.timeout(150)
def test_killed_vehicle_leaves_only_correct_rounds(procs: ProcSet, run: FleetRun, router: Router) -> None:
    driver = run_driver(procs, run, router, "kill", "--kill", KILLED, "--before", "3", "--after", "5")

    action = harness.one_event(driver, "action")
    assert action["action"] == "kill" and action["id"] == KILLED
    assert action["code"] == -signal.SIGKILL
    records = rounds_of(driver)
    assert_no_wrong_advice(driver, records)
    remaining = [v for v in CASE1_IDS if v != KILLED]
    before = [r for r in records if r["round"] < action["round"]]
    after = [r for r in records if r["round"] > action["round"]]
    assert len([r for r in before if r["status"] == "ok"]) >= 3
    assert all(r["members"] == CASE1_IDS for r in before if r["status"] == "ok")
    # Rounds keep completing, for exactly the vehicles still there; their optimum differs from
    # the full fleet's, so these rounds really were computed without the killed vehicle.
    ok_after = [r for r in after if r["status"] == "ok"]
    assert len(ok_after) >= 5
    assert all(r["members"] == remaining for r in ok_after), [r["members"] for r in ok_after]
    assert not close(harness.oracle_kmh(remaining, MODELS, GRID), harness.oracle_kmh(CASE1_IDS, MODELS, GRID))
    # The round in flight at the kill (usually aborted: "member R018-1 left") gave no advice or
    # the right one; that was checked with every other round above.
    assert_all_stopped(driver, run.pgids, killed=(KILLED,))


@pytest.mark.timeout(150)
def test_a_restarted_base_station_is_back_to_ok_rounds_within_two_rounds(
    procs: ProcSet, run: FleetRun, router: Router
) -> None:
    """Round ids come from the clock, so the running vehicles (which refuse stale rounds)
    accept the restarted base station's first announce: no wait until it passes the old ids."""
    driver = run_driver(procs, run, router, "restart-base", "--before", "3", "--after", "5")
    action = harness.one_event(driver, "action")
    assert action["action"] == "restart-base"
    records = rounds_of(driver)
    assert_no_wrong_advice(driver, records)
    after = [r for r in records if r["round"] > action["round"]]
    assert len([r for r in after if r["status"] == "ok"]) >= 5
    assert any(r["status"] == "ok" for r in after[:2]), [(r["round"], r["status"], r["reason"]) for r in after[:4]]
    assert all(r["members"] == CASE1_IDS for r in after if r["status"] == "ok")
    assert_all_stopped(driver, run.pgids, restarted=1)


@pytest.mark.timeout(150)
def test_vehicle_started_mid_run_joins_the_rounds(procs: ProcSet, run: FleetRun, router: Router) -> None:
    driver = run_driver(procs, run, router, "add", "--add", f"{ADDED}:{ADDED_MODEL}",
                        "--before", "3", "--after", "5")  # fmt: skip

    action = harness.one_event(driver, "action")
    assert action["action"] == "add" and action["id"] == ADDED
    records = rounds_of(driver)
    assert_no_wrong_advice(driver, records)
    grown = sorted([*CASE1_IDS, ADDED])
    assert not close(harness.oracle_kmh(grown, MODELS | {ADDED: ADDED_MODEL}, GRID),
                     harness.oracle_kmh(CASE1_IDS, MODELS, GRID))  # fmt: skip
    assert all(r["members"] == CASE1_IDS for r in records if r["round"] <= action["round"] and r["status"] == "ok")
    # Once it is in, it stays in: every later ok round has exactly the seven, and the new
    # vehicle adopts advice (correct advice: every adoption was checked above).
    first = min(r["round"] for r in records if ADDED in r["members"])
    joined = [r for r in records if r["round"] >= first and r["status"] == "ok"]
    assert len(joined) >= 5
    assert all(r["members"] == grown for r in joined), [r["members"] for r in joined]
    assert any(ADDED in r["adopted"] for r in joined)
    assert_all_stopped(driver, run.pgids)


@pytest.mark.timeout(150)
def test_bad_messages_are_rejected_and_change_no_result(procs: ProcSet, run: FleetRun, router: Router) -> None:
    """Garbage, truncated frames, stale replays, forged keys, a key not in the CA and member
    tokens without a vehicle certificate (see ``fleet_harness._inject``): every one is rejected
    and logged by the node it was addressed to, and no round is lost or changed.

    Not sent: a forged share for a round one to four ahead. The vehicle machine buffers early
    shares by (round, claimed sender) and keeps the first, so if the real share of that round
    also arrives before its announce (zenoh does not order a node's share and announce
    subscribers) it is refused and the round times out: a denial of service in the core
    (``mpccsas/vehicle.py``), outside these tests' remit. It can never give a wrong result.
    """
    out = run.out
    driver = run_driver(procs, run, router, "inject", "--victim", VICTIM, "--before", "2", "--after", "3")

    action = harness.one_event(driver, "action")
    assert action["action"] == "inject" and action["code"] == 0, (action, (out / "logs" / "injector.log").read_text())
    report = action["report"]
    sent = report["sent"]
    assert len(sent) >= 20
    records = rounds_of(driver)
    # Nothing the injector sent changed a result, made a round fail, or got an id admitted.
    assert all(r["status"] == "ok" for r in records), [
        (r["round"], r["reason"]) for r in records if r["status"] != "ok"
    ]
    assert all(r["members"] == CASE1_IDS for r in records)
    assert_no_wrong_advice(driver, records)
    assert len([r for r in records if r["round"] > action["round"]]) >= 3
    assert report["round"] in {r["round"] for r in records}  # the round under attack completed

    # Every payload was rejected, and logged, by every node it was addressed to.
    want = harness.expected_rejections(sent, VICTIM, PARTICIPANTS)
    last = max(r["round"] for r in records)
    lines = {node: [line for line in log_lines(out, node, "rejected (")
                    if not reordered_genuine(line, report["replayed_round"]) and not after_the_run(line, last)]
             for node in want}  # fmt: skip
    got = {node: len(found) for node, found in lines.items()}
    assert got == want, {node: lines[node] for node in want if got[node] != want[node]}
    base_log = (out / "logs" / "base.log").read_text()
    for rogue in harness.TOKEN_IDS:
        assert f"member {rogue}: no valid vehicle certificate; not admitted" in base_log
    # The rogue's certificate was fetched (it was served) and refused as not from the fleet CA.
    assert report["cert_queries"] >= 1
    assert "rejected certificate for mallory" in base_log
    assert log_lines(out, VICTIM, "rejected certificate for mallory")
    # The launcher's observer refused the forged report and advice, and counted the garbage.
    rejected = harness.one_event(driver, "done")["observer_rejected"]
    assert rejected.get("auth", 0) >= 2, rejected  # the forged report and the forged advice
    # garbage and truncated frames on the share and aggregate keys (the seat key it does not read)
    assert rejected.get("malformed", 0) >= 4, rejected
    assert_all_stopped(driver, run.pgids)


@pytest.mark.timeout(120)
def test_interrupted_fleet_cli_leaves_no_process(procs: ProcSet, run: FleetRun, router: Router) -> None:
    out = run.out
    # Readiness from outside: the six vehicles' liveliness tokens.
    members = "mpccsas/zone-0/member/*"
    watch = procs.spawn(python_argv("tests.integration.procs", "probe", "--connect", router.endpoint, "watch", members),
                        "watch")  # fmt: skip
    watch.wait_ready(15.0)
    cli = procs.spawn(
        cli_argv("fleet", "--config", str(CASE1), "--connect", router.endpoint, "--rounds", "100000",
                 "--period", "0.1", "--out", str(out)),
        "fleet-cli",
    )  # fmt: skip
    alive = {watch.wait_event("alive", FLEET_READY_S)["key"] for _ in CASE1_IDS}
    assert alive == {f"mpccsas/zone-0/member/{v}" for v in CASE1_IDS}
    # Base, dummy, six vehicles and the zygote they were forked from are running (so the scan
    # below can see a leftover).
    assert len(set(harness.live_pids_mentioning(str(out))) - {cli.pid}) == 9

    cli.send_signal(signal.SIGTERM)
    assert cli.wait(CLI_EXIT_S) == 130
    assert {watch.wait_event("gone", CLI_EXIT_S)["key"] for _ in CASE1_IDS} == alive
    assert harness.live_pids_mentioning(str(out)) == []
    assert not cli.group_alive()


BAD_CONFIGS = {
    "unknown key": ("[zone]\nid = 'zone-0'\n[round]\nm = 10\nspeed = 3\n[[fleet]]\nmodel = 'R004'\n",
                    "round: unknown keys ['speed']"),
    "bad mapping length": ("[round]\nmapping = [1.0]\n[[fleet]]\nmodel = 'R004'\n",
                           "round.mapping: must be [a, b], got [1.0]"),
    "non-positive mapping": ("[round]\nmapping = [0.0, 1.0]\n[[fleet]]\nmodel = 'R004'\n",
                             "mapping must have finite a > 0"),
    "no fleet": ("[zone]\nid = 'zone-0'\n", "has no [[fleet]] entries"),
}  # fmt: skip


@pytest.mark.timeout(60)
def test_fleet_cli_rejects_bad_configs_with_exit_2(procs: ProcSet, tmp_path: Path) -> None:
    cases: dict[str, tuple[Path, str]] = {"missing file": (tmp_path / "absent.toml", "no such file")}
    for name, (text, message) in BAD_CONFIGS.items():
        path = tmp_path / f"{name.replace(' ', '-')}.toml"
        path.write_text(text)
        cases[name] = (path, message)
    # No router anywhere: a config error must be reported before any connection is tried.
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    running = {
        name: procs.spawn(cli_argv("fleet", "--config", str(path), "--connect", endpoint, "--out",
                                   str(tmp_path / "out" / name.replace(" ", "-"))), name)
        for name, (path, _) in cases.items()
    }  # fmt: skip
    for name, proc in running.items():
        assert proc.wait(CLI_EXIT_S) == 2, (name, proc.stderr_tail())
        err = proc.stderr_tail()
        assert "mpccsas fleet: configuration error:" in err and cases[name][1] in err, (name, err)
        assert "Traceback" not in err, (name, err)


@pytest.mark.timeout(60)
def test_fleet_cli_fails_fast_when_the_router_is_unreachable(procs: ProcSet, run: FleetRun) -> None:
    endpoint = f"tcp/127.0.0.1:{free_port()}"  # nothing listens there
    out = run.out
    cli = procs.spawn(cli_argv("fleet", "--config", str(CASE1), "--connect", endpoint, "--out", str(out)), "fleet-cli")
    # zenoh gives up at once; the bound is Python's start-up on a busy machine, not a wait.
    code = cli.wait(CLI_EXIT_S)
    err = cli.stderr_tail()
    assert code == 3, err  # the documented "cannot reach the router"
    assert f"mpccsas fleet: cannot open the zenoh session: Unable to connect to any of [Single({endpoint})]" in err
    assert "Traceback" not in err, err
    assert harness.live_pids_mentioning(str(out)) == []  # it started nothing


@pytest.mark.timeout(150)
def test_a_vehicle_killed_while_the_fleet_starts_is_an_event_and_restarted(
    procs: ProcSet, run: FleetRun, router: Router
) -> None:
    """SIGKILL a vehicle as soon as its process exists (most likely before its READY line):
    ``mpccsas fleet --restart-dead`` records it in fleet.json ``events``, starts it again, and
    the rounds complete with all six; no traceback."""
    out = run.out
    cli = procs.spawn(cli_argv("fleet", "--config", str(CASE1), "--connect", router.endpoint, "--rounds", "5",
                               "--period", "0.1", "--out", str(out), "--restart-dead"), "fleet-cli")  # fmt: skip
    victim_key = str(out / "keys" / f"{KILLED}.key")
    deadline = time.monotonic() + 60.0
    while not (pids := harness.live_pids_mentioning(victim_key)):
        assert time.monotonic() < deadline and cli.returncode is None, cli.stderr_tail()
        time.sleep(0.01)  # poll: /proc until the child exists; it prints nothing before READY
    harness.kill_pids(pids)
    assert cli.wait(120.0) == 0, cli.stderr_tail()
    assert "Traceback" not in cli.stderr_tail(200)
    report = json.loads((out / "fleet.json").read_text())
    mine = [e for e in report["events"] if e["node"] == KILLED]
    assert [e["what"] for e in mine][:2] == ["exited with code -9", "restarted"], report["events"]
    assert report["restarts"] == {KILLED: 1}
    ok = [r for r in report["rounds"] if r["status"] == "ok"]
    assert len(ok) >= 5 and all(r["members"] == CASE1_IDS for r in ok)
    assert all(close(r["advised_speed_kmh"], r["oracle_speed_kmh"]) for r in ok)


@pytest.mark.timeout(150)
def test_a_second_fleet_with_the_same_ids_in_the_same_zone_ends_with_an_exit_code_not_a_traceback(
    procs: ProcSet, tmp_path: Path, router: Router
) -> None:
    """Issue 12's host-side fleet beside a running one: the same zone, the same node ids, another
    CA. Neither fleet admits the other's nodes, no ok round of the newcomer is wrong, and when it
    cannot get its rounds in time it says so, writes fleet.json and exits 1."""
    first_out, second_out = tmp_path / "first", tmp_path / "second"
    first = procs.spawn(cli_argv("fleet", "--config", str(CASE1), "--connect", router.endpoint, "--rounds", "100000",
                                 "--period", "0.1", "--out", str(first_out)), "fleet-first")  # fmt: skip
    deadline = time.monotonic() + 60.0
    while "processes READY" not in first.stderr_tail():  # the launcher's console is its stderr
        assert time.monotonic() < deadline and first.returncode is None, first.stderr_tail()
        time.sleep(0.05)  # poll
    second_argv = cli_argv("fleet", "--config", str(CASE1), "--connect", router.endpoint, "--rounds", "100000",
                           "--period", "0.1", "--timeout", "8", "--out", str(second_out))  # fmt: skip
    second = procs.spawn(second_argv, "fleet-second")
    assert second.wait(90.0) == 1, second.stderr_tail()
    printed = "\n".join(second.stdout_lines()) + second.stderr_tail(200)
    assert "Traceback" not in printed, printed
    assert "of 100000 ok rounds within 8 s" in printed, printed
    report = json.loads((second_out / "fleet.json").read_text())
    assert report["error"] and "ok rounds within" in report["error"]
    ok = [r for r in report["rounds"] if r["status"] == "ok"]
    assert ok, report["rounds"][-3:]  # two fleets share the zone: the newcomer still completes rounds
    assert all(r["members"] == CASE1_IDS and close(r["advised_speed_kmh"], r["oracle_speed_kmh"]) for r in ok), ok
    # The newcomer's nodes saw the first fleet's certificates and refused them (another CA).
    refused = sum(n.get("unknown_sender", 0) + n.get("auth", 0) + n.get("cert", 0)
                  for n in report["rejected_by_node"].values())  # fmt: skip
    assert refused > 0, report["rejected_by_node"]
    assert first.returncode is None, first.stderr_tail()  # the first fleet is untouched
    assert harness.live_pids_mentioning(str(second_out)) == []


@pytest.mark.timeout(150)
def test_vehicles_killed_at_birth_are_named_and_the_rest_get_their_rounds(
    procs: ProcSet, run: FleetRun, router: Router
) -> None:
    """Issue 20's "a vehicle that dies before it checks in stops a static fleet for good": two
    of the six are SIGKILLed the moment their processes exist and nobody restarts them. The base
    station, which expects all six, starts rounds with the four present once its start grace
    has passed without a new check-in, and names the two in its reports; the launcher records
    them in fleet.json (``never_checked_in`` and an event)."""
    out = run.out
    killed = ("R011-1", "R018-1")
    cli = procs.spawn(cli_argv("fleet", "--config", str(CASE1), "--connect", router.endpoint, "--rounds", "5",
                               "--period", "0.1", "--out", str(out), "--start-grace", "2", "--timeout", "60",
                               *(a for k in killed for a in ("--kill-at-birth", k))), "fleet-cli")  # fmt: skip
    assert cli.wait(120.0) == 0, cli.stderr_tail()
    assert harness.live_pids_mentioning(str(out)) == []
    report = json.loads((out / "fleet.json").read_text())
    assert report["never_checked_in"] == sorted(killed)
    events = [(e["node"], e["what"]) for e in report["events"]]
    for k in killed:
        assert (k, "killed at birth (--kill-at-birth)") in events, events
    assert any(node == "base" and "never checked in: R011-1, R018-1" in what for node, what in events), events
    remaining = [v for v in CASE1_IDS if v not in killed]
    ok = [r for r in report["rounds"] if r["status"] == "ok"]
    assert len(ok) >= 5 and all(r["members"] == remaining for r in ok), [r["members"] for r in ok]
    assert all(close(r["advised_speed_kmh"], r["oracle_speed_kmh"]) for r in ok)
    assert not close(harness.oracle_kmh(remaining, MODELS, GRID), harness.oracle_kmh(CASE1_IDS, MODELS, GRID))
    assert log_lines(out, "base", "start grace of 2.0 s over with 4 of 6 members"), "the base says who never came"
