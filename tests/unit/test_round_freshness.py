"""A vehicle machine's freshness rules (mpccsas/vehicle.py): round ids near the shell's clock
before any announce, and an early-share buffer no member can squat."""

from __future__ import annotations

import numpy as np
import pytest

from mpccsas.basestation import BaseStationMachine, RoundParams
from mpccsas.binding import NO_DIGEST, Binding
from mpccsas.emissions import TABLE_I
from mpccsas.errors import RemoteProtocolError
from mpccsas.events import Phase
from mpccsas.fakelink import make_keyrings
from mpccsas.graph import Digraph
from mpccsas.messages import Share
from mpccsas.sharing import numpy_source
from mpccsas.vehicle import EARLY_AHEAD_MS, FRESH_ROUND_MS, MAX_EARLY_ROUNDS_PER_SENDER, VehicleMachine
from tests.unit.test_rounds import SEATS, _start, enter

NOW_MS = 1_800_000_000_000


def machines(clock_ms: int = NOW_MS):  # type: ignore[no-untyped-def]
    rng = np.random.default_rng(0)
    krs = make_keyrings(["a", "b", "base"], rng)
    parts = {v: VehicleMachine(v, "base", TABLE_I["R004"], krs[v], numpy_source(rng), clock_ms=lambda: clock_ms)
             for v in ("a", "b")}  # fmt: skip
    return krs, parts


def early_share(krs, round_id: int, sender: str = "a", to: str = "b") -> Share:  # type: ignore[no-untyped-def]
    """A share of a round nobody announced yet, sealed by ``sender`` as a genuine member would."""
    bound = Binding("share", krs[sender].zone, round_id, sender, to, NO_DIGEST)
    return Share(round_id, sender, to, krs[sender].seal(bound, b"\x00" * 8))


@pytest.mark.parametrize("offset_ms", [-60_000, -FRESH_ROUND_MS - 1, FRESH_ROUND_MS + 1, 3_600_000])
def test_a_fresh_vehicle_refuses_a_round_far_from_its_clock(offset_ms: int) -> None:
    _, parts = machines()
    base = BaseStationMachine("base", RoundParams(), first_round=NOW_MS + offset_ms)
    a = _start(base, ["a", "b"], Digraph.ring(["a", "b"]), 0.0)
    with pytest.raises(RemoteProtocolError, match="stale announce"):
        parts["a"].handle(a, 0.0, "base")
    with pytest.raises(RemoteProtocolError, match="stale announce"):  # the seat brings the announce
        parts["a"].handle(SEATS[a.round_id]["a"], 0.0, "base")
    assert parts["a"].phase is Phase.IDLE and parts["a"].round_id is None


def test_a_fresh_vehicle_takes_a_round_near_its_clock_and_then_any_newer_one() -> None:
    _, parts = machines()
    base = BaseStationMachine("base", RoundParams(), first_round=NOW_MS - FRESH_ROUND_MS + 5)
    a = _start(base, ["a", "b"], Digraph.ring(["a", "b"]), 0.0)
    assert enter(parts["a"], a, 0.0) and parts["a"].round_id == a.round_id
    base.skip_to(NOW_MS + 10 * FRESH_ROUND_MS)  # a base that was down for a while: ids jump
    later = _start(base, ["a", "b"], Digraph.ring(["a", "b"]), 0.0)
    assert enter(parts["a"], later, 0.0) and parts["a"].round_id == later.round_id


def test_before_any_announce_an_early_share_far_from_the_clock_is_refused() -> None:
    krs, parts = machines()
    with pytest.raises(RemoteProtocolError, match="far from this node's clock"):
        parts["b"].handle(early_share(krs, NOW_MS - 60_000), 0.0, "a")
    assert parts["b"].handle(early_share(krs, NOW_MS + 100), 0.0, "a") == []


def test_one_member_cannot_squat_the_early_buffer() -> None:
    krs, parts = machines()
    base = BaseStationMachine("base", RoundParams(), first_round=NOW_MS)
    a = _start(base, ["a", "b"], Digraph.ring(["a", "b"]), 0.0)
    enter(parts["b"], a, 0.0)
    b = parts["b"]
    for k in range(1, MAX_EARLY_ROUNDS_PER_SENDER + 1):
        assert b.handle(early_share(krs, a.round_id + k), 0.0, "a") == []
    with pytest.raises(RemoteProtocolError, match="full for this sender"):
        b.handle(early_share(krs, a.round_id + MAX_EARLY_ROUNDS_PER_SENDER + 1), 0.0, "a")
    with pytest.raises(RemoteProtocolError, match="too far ahead"):
        b.handle(early_share(krs, a.round_id + EARLY_AHEAD_MS + 1, sender="base"), 0.0, "base")
    # Another member's early share still has room.
    assert b.handle(early_share(krs, a.round_id + 1, sender="base"), 0.0, "base") == []
