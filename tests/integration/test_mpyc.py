"""MPyC's secure sum and arg-min, three party processes over localhost: the advice it opens is
the plaintext arg-min of the same fixed-point vectors, and no party outlives the measurement."""

from __future__ import annotations

from pathlib import Path

import pytest

from nodes.bench import mpyc_bench
from tests.integration.fleet_harness import live_pids_mentioning

pytestmark = pytest.mark.integration


@pytest.mark.timeout(180)
def test_three_mpyc_parties_open_the_plaintext_argmin(tmp_path: Path) -> None:
    why = mpyc_bench.unavailable()
    if why is not None:
        pytest.skip(why)
    got = mpyc_bench.measure(3, tmp_path, timeout_s=120.0)
    assert got["N"] == 3 and got["M"] == 100 and got["correct"] is True, got
    assert got["index"] == got["plain_index"] == mpyc_bench.job(3)["plain_index"]
    assert got["wall_s"] > 0 and got["party_cpu_s"] > 0 and got["bytes_sent_per_party"] > 0
    assert got["run_s"] > got["wall_s"]  # interpreter start and connection set-up are left out of wall_s
    assert live_pids_mentioning(str(tmp_path)) == []
