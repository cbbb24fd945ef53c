"""Transcripts for audits (``mpccsas fleet --transcripts``), and an attack replayed over them.

A group-permuted fleet of case 1 through real processes writes what the base station and each
vehicle accepted. The base station's transcript is exactly what it learnt: the aggregates. The
old tie-break attack (``j = M-1 - (V mod K)/N`` at every wire position) run over it recovers no
more of the permutation than chance (checked against the round's group key, which a member's
transcript holds: the members agreed on it among themselves); a vehicle's
transcript holds the decrypted shares it got, which look nothing like a cost curve (uniform
ring elements).
"""

from __future__ import annotations

import json
from collections import defaultdict
from pathlib import Path

import numpy as np
import pytest

from mpccsas import masks
from tests.integration.conftest import Router
from tests.integration.procs import ProcSet, python_argv

pytestmark = pytest.mark.integration

REPO = Path(__file__).resolve().parents[2]
CASE1 = REPO / "configs" / "paper_case1.toml"
M = 100


@pytest.mark.timeout(150)
def test_transcripts_hold_what_each_party_learnt_and_the_tie_break_attack_fails(
    procs: ProcSet, router: Router, tmp_path: Path
) -> None:
    config = tmp_path / "zone.toml"
    config.write_text(CASE1.read_text().replace('mask = "affine"', 'mask = "group-permuted"')
                      .replace('masks = ["affine"]\n', ""))  # fmt: skip
    out = tmp_path / "fleet"
    argv = python_argv("nodes.cli", "fleet", "--config", str(config), "--connect", router.endpoint,
                       "--rounds", "5", "--period", "0.1", "--out", str(out), "--transcripts")  # fmt: skip
    cli = procs.spawn(argv, "fleet")
    assert cli.wait(120.0) == 0, cli.stderr_tail()
    folder = out / "transcripts"
    assert {p.stem for p in folder.glob("*.jsonl")} == {"base", "R004-1", "R005-1", "R011-1", "R012-1", "R018-1",
                                                        "R019-1"}  # fmt: skip
    base = [json.loads(line) for line in (folder / "base.jsonl").read_text().splitlines()]
    assert base and {r["kind"] for r in base} == {"aggregate"}
    by_round: dict[int, list[list[int]]] = defaultdict(list)
    for r in base:
        assert len(r["values"]) == M and all(0 <= v < 2**64 for v in r["values"])
        by_round[r["round"]].append(r["values"])
    vehicle = [json.loads(line) for line in (folder / "R004-1.jsonl").read_text().splitlines()]
    kinds = {r["kind"] for r in vehicle}
    assert {"announce", "share", "result"} <= kinds, kinds
    results = {r["round"]: r["index"] for r in vehicle if r["kind"] == "result"}
    shares = [r["values"] for r in vehicle if r["kind"] == "share"]
    # A decrypted share is uniform in Z_2^64: its mean is near 2^63, nothing like costs of ~10^2.
    assert shares and abs(np.mean(np.asarray(shares, dtype=np.float64)) / 2.0**63 - 1.0) < 0.2
    # The tie-break attack over the base station's transcript: no round's order comes back.
    n, k = 6, np.uint64(6 * M)
    # The truth: each round's group key, which R005-1 received from the leader R004-1 (its transcript).
    r005 = [json.loads(line) for line in (folder / "R005-1.jsonl").read_text().splitlines()]
    keys_by_round = {r["round"]: bytes(r["values"]) for r in r005 if r["kind"] == "groupkey"}
    complete = [rid for rid, vecs in by_round.items() if len(vecs) == n and rid in results]
    assert complete
    for rid in complete:
        total = np.zeros(M, dtype=np.uint64)
        for vec in by_round[rid]:
            total += np.asarray(vec, dtype=np.uint64)
        guess = (M - 1) - ((total % k) // np.uint64(n)).astype(np.int64)
        truth = masks.derive_mask(keys_by_round[rid], rid, M, permute=True).permutation
        assert truth is not None
        assert int(np.sum(guess == truth)) <= 5, (rid, int(np.sum(guess == truth)))
