"""Freshness rules of nodes/net/freshness.py: a bridge's runs, and each car's newest advice."""

from __future__ import annotations

from nodes.net.freshness import RUN_FRESH_S, BridgeRuns, NewestRound, Verdict, new_run_id
from nodes.roles.handover import Placement

NOW = 1_800_000_000.0


def body(run: str, ts: float, epoch: int = 1) -> dict[str, object]:
    return {"epoch": epoch, "run": run, "ts": ts}


def test_a_receiver_follows_one_run_and_switches_only_to_a_fresh_newer_one() -> None:
    runs = BridgeRuns()
    assert runs.check(body("old", NOW - 3600.0), NOW) is Verdict.STALE  # even the first report must be recent
    assert runs.check(body("a", NOW - 1.0), NOW) is Verdict.NEW
    assert runs.check(body("a", NOW - 0.5, epoch=2), NOW) is Verdict.SAME
    assert runs.check(body("a", NOW - 3600.0, epoch=1), NOW) is Verdict.SAME  # epochs order within a run
    # A replay of an earlier run: old, or (within the window) older than what the current run signed.
    assert runs.check(body("old", NOW - RUN_FRESH_S - 1.0), NOW) is Verdict.STALE
    assert runs.check(body("old", NOW - 2.0), NOW) is Verdict.STALE
    assert runs.check(body("a", NOW + 0.1, epoch=3), NOW + 0.2) is Verdict.SAME
    assert runs.check(body("b", NOW + 0.3), NOW + 0.3) is Verdict.NEW  # the bridge restarted
    assert runs.run == "b"
    assert runs.check(body("a", NOW + 0.2, epoch=9), NOW + 0.4) is Verdict.STALE
    assert runs.check(body("c", NOW + RUN_FRESH_S + 5.0), NOW + 1.0) is Verdict.STALE  # from the future


def test_a_report_without_a_valid_run_and_timestamp_is_stale() -> None:
    runs = BridgeRuns()
    for bad in ({"epoch": 1}, body("", NOW), {"epoch": 1, "run": "a", "ts": 1}, body("a", float("nan")),
                {"epoch": 1, "run": 7, "ts": NOW}):  # fmt: skip
        assert runs.check(bad, NOW) is Verdict.STALE, bad
    assert len(new_run_id()) == 16 and new_run_id() != new_run_id()


def test_a_replayed_positions_frame_of_an_earlier_run_moves_nobody() -> None:
    p = Placement("car", ["z1", "z2"], "z1")
    assert p.follow(body("a", NOW), NOW) and p.observe("z1", 10, ["car"]) is None
    replay = body("old", NOW - 120.0, epoch=10_000)
    assert not p.follow(replay, NOW)  # the caller counts it and never calls observe
    assert p.follow(body("a", NOW + 0.1, epoch=11), NOW + 0.1) and p.observe("z2", 11, ["car"]) == "z2"
    # A new run (the bridge restarted): its epochs count from scratch.
    assert p.follow(body("b", NOW + 1.0, epoch=1), NOW + 1.0) and p.observe("z1", 1, ["car"]) == "z1"


def test_a_driver_refuses_advice_of_an_older_round() -> None:
    newest = NewestRound()
    assert newest.admit("car", 100) and newest.admit("car", 100) and newest.admit("car", 101)
    assert not newest.admit("car", 100)
    assert newest.admit("other", 5)
