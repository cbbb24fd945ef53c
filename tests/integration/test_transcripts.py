"""Transcripts for audits (``mpccsas fleet --transcripts``), and an attack replayed over them.

A group-permuted fleet of case 1 through real processes writes what the base station and each
vehicle accepted. The base station's transcript is exactly what it learnt: the aggregates. The
old tie-break attack (``j = M-1 - (V mod K)/N`` at every wire position) run over it recovers no
more of the permutation than chance (checked against the round's group key, which a member's
transcript holds: the members agreed on it among themselves); a vehicle's
transcript holds the decrypted shares it got, which look nothing like a cost curve (uniform
ring elements).

The zone refines (``[round] refine``): every decided round is followed by a refinement round of
10 points zoomed around its answer, under the same group key. The base station's transcript of
those rounds is one more masked aggregate each, the attack fails on them too, and nothing the base
station holds names the zoomed window's centre or bounds (only the members worked them out).
"""

from __future__ import annotations

import json
from collections import defaultdict
from pathlib import Path

import numpy as np
import pytest

from mpccsas import masks
from mpccsas.grid import SpeedGrid
from mpccsas.refine import zoom
from tests.integration.conftest import Router
from tests.integration.procs import ProcSet, python_argv

pytestmark = pytest.mark.integration

REPO = Path(__file__).resolve().parents[2]
CASE1 = REPO / "configs" / "paper_case1.toml"
M = 100
REFINE_M = 10


@pytest.mark.timeout(150)
def test_transcripts_hold_what_each_party_learnt_and_the_tie_break_attack_fails(
    procs: ProcSet, router: Router, tmp_path: Path
) -> None:
    config = tmp_path / "zone.toml"
    config.write_text(CASE1.read_text().replace('mask = "affine"', 'mask = "group-permuted"')
                      .replace('masks = ["affine"]\n', "")
                      .replace("m = 100\n", f"m = 100\nrefine = {{m = {REFINE_M}, span = 0.5}}\n"))  # fmt: skip
    out = tmp_path / "fleet"
    argv = python_argv("nodes.cli", "fleet", "--config", str(config), "--connect", router.endpoint,
                       "--rounds", "5", "--period", "0.1", "--out", str(out), "--transcripts")  # fmt: skip
    cli = procs.spawn(argv, "fleet")
    assert cli.wait(120.0) == 0, cli.stderr_tail()
    folder = out / "transcripts"
    assert {p.stem for p in folder.glob("*.jsonl")} == {"base", "R004-1", "R005-1", "R011-1", "R012-1", "R018-1",
                                                        "R019-1"}  # fmt: skip
    records = {r["round"]: r for r in json.loads((out / "fleet.json").read_text())["rounds"]}
    refines = {rid: r["refines"] for rid, r in records.items() if r["refined"]}
    assert refines, "no refinement round completed"
    base_text = (folder / "base.jsonl").read_text()
    base = [json.loads(line) for line in base_text.splitlines()]
    assert base and {r["kind"] for r in base} == {"aggregate"}
    assert all(set(r) == {"round", "kind", "sender", "values"} for r in base)
    by_round: dict[int, list[list[int]]] = defaultdict(list)
    for r in base:
        assert all(0 <= v < 2**64 for v in r["values"])
        if r["round"] not in records:
            assert len(r["values"]) in (M, REFINE_M)  # a round after the launcher stopped looking
            continue
        assert len(r["values"]) == (REFINE_M if r["round"] in refines else M)
        by_round[r["round"]].append(r["values"])
    vehicle = [json.loads(line) for line in (folder / "R004-1.jsonl").read_text().splitlines()]
    kinds = {r["kind"] for r in vehicle}
    assert {"announce", "share", "result"} <= kinds, kinds
    results = {r["round"]: r["index"] for r in vehicle if r["kind"] == "result"}
    shares = [v for r in vehicle if r["kind"] == "share" for v in r["values"]]
    # A decrypted share is uniform in Z_2^64: its mean is near 2^63, nothing like costs of ~10^2.
    assert shares and abs(np.mean(np.asarray(shares, dtype=np.float64)) / 2.0**63 - 1.0) < 0.2
    # The tie-break attack over the base station's transcript: no round's order comes back.
    n = 6
    # The truth: each round's group key, which R005-1 received from the leader R004-1 (its transcript).
    r005 = [json.loads(line) for line in (folder / "R005-1.jsonl").read_text().splitlines()]
    keys_by_round = {r["round"]: bytes(r["values"]) for r in r005 if r["kind"] == "groupkey"}
    complete = [rid for rid, vecs in by_round.items() if len(vecs) == n and rid in results]
    assert complete and set(complete) & set(refines)
    for rid in complete:
        m = len(by_round[rid][0])
        total = np.zeros(m, dtype=np.uint64)
        for vec in by_round[rid]:
            total += np.asarray(vec, dtype=np.uint64)
        guess = (m - 1) - ((total % np.uint64(n * m)) // np.uint64(n)).astype(np.int64)
        # a refinement's mask comes from the group key of the round it refines (no new key)
        key = keys_by_round[refines.get(rid, rid)]
        truth = masks.derive_mask(key, rid, m, permute=True).permutation
        assert truth is not None
        assert int(np.sum(guess == truth)) <= 5, (rid, int(np.sum(guess == truth)))
    # The zoomed window: its centre is the refined round's advice, which the members adopted and
    # sealed to their driver; the base station's transcript and log name neither it nor the bounds.
    base_log = (out / "logs" / "base.log").read_text()
    grid = SpeedGrid(5.0, 140.0, M)
    for rid, first in refines.items():
        centre = records[first]["advised_speed_kmh"]
        assert centre is not None and records[rid]["M"] == REFINE_M
        window = zoom(grid, grid.nearest_index(centre), 0.5, REFINE_M)
        for value in (centre, window.lo_kmh, window.hi_kmh):
            for text in (repr(value), f"{value:.6f}", f"{value:.3f}"):
                assert text not in base_text and text not in base_log, (rid, text)
