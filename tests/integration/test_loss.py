"""A lossy radio hop, through real processes: `mpccsas fleet --v2v-loss P`.

Every vehicle and the dummy drop each incoming share, group key and nack with probability P
(where a radio would lose them: on the vehicle-to-vehicle hop, not on the link to the base
station). A member still waiting for a share or the group key nacks the peer that owes it and
gets the same sealed bytes again, so the rounds complete; none may advise a wrong speed
(the launcher checks each ok round against its oracle and exits 1 otherwise).
"""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from tests.integration.conftest import Router
from tests.integration.procs import ProcSet, python_argv

N = 12
LOSS = 0.1
ROUNDS = 15


def zone_toml(n: int) -> str:
    """N Table I vehicles, group masks (so group keys cross the lossy hop too), out-degree 2."""
    types = ["R004", "R005", "R011", "R012", "R018", "R019"]
    lines = [
        "[zone]", 'id = "zone-loss"', "period_s = 0.3", "timeout_s = 2.0", "",
        "[round]", "m = 50", "lo_kmh = 5.0", "hi_kmh = 140.0", 'mask = "group"', "",
        "[graph]", 'topology = "random-out"', "out_degree = 2", "",
    ]  # fmt: skip
    for i, model in enumerate(types):
        count = n // len(types) + (1 if i < n % len(types) else 0)
        lines += ["[[fleet]]", f'model = "{model}"', f"count = {count}", ""]
    return "\n".join(lines)


@pytest.mark.timeout(200)
def test_rounds_survive_a_lossy_radio_and_are_never_wrong(procs: ProcSet, router: Router, tmp_path: Path) -> None:
    config = tmp_path / "zone.toml"
    config.write_text(zone_toml(N))
    out = tmp_path / "fleet"
    cli = procs.spawn(
        python_argv("nodes.cli", "fleet", "--config", str(config), "--connect", router.endpoint,
                    "--rounds", str(ROUNDS), "--out", str(out), "--v2v-loss", str(LOSS), "--timeout", "150"),
        "fleet-cli",
    )  # fmt: skip
    code = cli.wait(180.0)
    report = json.loads((out / "fleet.json").read_text())
    assert code == 0, (report.get("error"), cli.stderr_tail())  # 0: every ok round matched the oracle
    rounds = report["rounds"]
    ok = [r for r in rounds if r["status"] == "ok"]
    assert len(ok) >= ROUNDS and all(len(r["members"]) == N for r in ok)
    assert all(abs(r["advised_speed_kmh"] - r["oracle_speed_kmh"]) < 1e-9 for r in ok)
    v2v = report["v2v"]
    lost = sum(v for k, v in v2v.items() if k.startswith("v2v_lost_"))
    # About 10 % of ~40 V2V frames a round were dropped: the test really lost frames, and the
    # nacks got them back (every lost frame needs a nack, answered by a resend).
    assert lost >= 10, v2v
    assert v2v["nacks_sent"] >= v2v.get("v2v_lost_share", 0) and v2v["resent"] > 0, v2v
    # Recovered, not re-run: nearly every round completes (a nack and its resend can both be
    # lost, seven times over, before the deadline: p = 0.1 makes that rare, not impossible).
    assert len(ok) / len(rounds) >= 0.9, [r["status"] for r in rounds]
    # Lost frames are the radio's, not rejections: nothing was refused beyond the start-up races
    # of a fleet that starts in a second (a frame from a peer whose certificate is still on its
    # way; a result for a round a vehicle joined too late to see announced)
    rejected = report["rejected"]
    assert set(rejected) <= {"protocol", "unknown_sender"} and sum(rejected.values()) <= 5, rejected
