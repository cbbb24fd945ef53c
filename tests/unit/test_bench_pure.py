"""The pure parts of `mpccsas bench`: the express switch, the generated zone, sections, sizes."""

from __future__ import annotations

import tomllib
from collections import Counter

import pytest

from mpccsas.binding import NO_DIGEST, Binding
from mpccsas.errors import ConfigError
from nodes.bench import fleet as bench_fleet
from nodes.bench import micro as bench_micro
from nodes.bench import report as bench_report
from nodes.net.runtime import EXPRESS_ENV, express_from_env
from nodes.net.zone_config import parse


@pytest.mark.parametrize(("raw", "expected"), [(None, True), ("1", True), ("on", True), ("0", False), ("False", False)])
def test_express_switch_reads_the_environment_and_defaults_to_on(raw: str | None, expected: bool) -> None:
    assert express_from_env({} if raw is None else {EXPRESS_ENV: raw}) is expected


def test_a_malformed_express_switch_is_a_config_error_naming_the_variable() -> None:
    with pytest.raises(ConfigError, match=EXPRESS_ENV):
        express_from_env({EXPRESS_ENV: "maybe"})


@pytest.mark.parametrize("n", [6, 50, 120])
def test_generated_zone_has_n_vehicles_cycling_the_six_types_on_a_ring(n: int) -> None:
    zone = parse(tomllib.loads(bench_fleet.zone_toml("bench-x", n, 0.25)))
    ids = [vid for vid, _ in zone.vehicle_ids()]
    models = Counter(model for _, model in zone.vehicle_ids())
    assert len(set(ids)) == n and zone.graph.topology == "ring" and zone.round.grid.m == 100
    assert (zone.round.affine_a, zone.round.affine_b) == (2.0, 10.0)
    assert max(models.values()) - min(models.values()) <= 1 and len(models) == min(n, 6)
    assert sorted(ids) == sorted(v for v, _ in bench_micro.paper_vehicles(n))


def test_share_frame_payload_is_the_papers_152_bytes_for_m19() -> None:
    by_m = {s["M"]: s for s in bench_micro.wire_bytes()["share"]}
    assert by_m[19]["payload_bytes"] == 152 and by_m[100]["payload_bytes"] == 800
    for s in by_m.values():
        parts = ("vector_codec_bytes", "sealing_bytes", "share_body_codec_bytes", "envelope_bytes")
        assert s["payload_bytes"] + sum(s[p] for p in parts) == s["frame_bytes"]
        header = Binding("share", "zone-0", 1, "R004-1", "R005-1", NO_DIGEST).encode()
        assert s["sealing_bytes"] == len(header) + 24 + 16  # binding header, nonce, MAC


def _round(p50: float, samples: list[float]) -> dict[str, object]:
    return {"p50_ms": p50, "p99_ms": p50 * 1.5, "samples_ms": samples}


def test_targets_hold_only_when_every_ratio_and_case1_do() -> None:
    floor = {"p50_ms": 1.0, "p99_ms": 2.0}
    case1 = bench_report.compare(6, floor, _round(2.5, [2.5]))  # 2.5 ms: within 3 ms, not within 2x
    section = bench_report.fanout_section([case1, bench_report.compare(50, floor, _round(1.5, [1.5]))], True)
    assert case1["within_2x"] is False
    assert section["holds"] == {"round_p50_within_2x_floor_all_n": False, "case1_round_p50_within_3ms": True}
    ok = bench_report.fanout_section([bench_report.compare(6, floor, _round(1.5, [1.5]))], express=True)
    assert ok["holds"]["round_p50_within_2x_floor_all_n"] is True
    missing = bench_report.fanout_section([bench_report.compare(6, None, _round(1.5, [1.5]))], express=True)
    assert missing["holds"]["round_p50_within_2x_floor_all_n"] is False


def test_express_arms_pool_the_rounds_of_their_fleets() -> None:
    arms = {6: {True: [_round(2.0, [1.0, 3.0]), _round(2.0, [2.0])], False: [_round(4.0, [4.0])]}}
    (entry,) = bench_report.express_section(arms, default=True, reps=2)["results"]
    assert entry["on"]["rounds"] == 3 and entry["on"]["p50_ms"] == 2.0 and entry["on"]["fleets"] == 2
    assert entry["faster"] == "on" and entry["off_over_on_p50"] == 2.0
    (none,) = bench_report.express_section({6: {True: [], False: []}}, default=True, reps=1)["results"]
    assert none["on"] is None and "faster" not in none
