"""A corridor's config (corridor.toml): [[zones]] in the highway and the zone config,
and every rule's error (overlapping or unordered coverage, duplicate ids, --zones mismatch)."""

from __future__ import annotations

import copy
import re
import tomllib
from pathlib import Path
from typing import Any

import pytest

from mpccsas.errors import ConfigError
from nodes.net.zone_config import parse, station_ids
from nodes.sumo.highway_config import ZoneSpan, highway_config_from_mapping, load_highway_config, require_zone_count

CONFIGS = Path(__file__).resolve().parents[2] / "configs"
CORRIDOR = CONFIGS / "corridor.toml"
HIGHWAY = CONFIGS / "highway.toml"


def corridor_data() -> dict[str, Any]:
    return tomllib.loads(CORRIDOR.read_text())


def with_zones(*zones: tuple[str, float, float]) -> dict[str, Any]:
    data = corridor_data()
    data["zones"] = [{"id": z, "start_m": a, "end_m": b} for z, a, b in zones]
    return data


def test_shipped_corridor_has_three_zones_one_after_another() -> None:
    cfg = load_highway_config(CORRIDOR)
    assert [z.id for z in cfg.zones] == ["rsu1", "rsu2", "rsu3"]
    assert all(a.end_m <= b.start_m for a, b in zip(cfg.zones, cfg.zones[1:], strict=False))
    assert (cfg.coverage.start_m, cfg.coverage.end_m) == (cfg.zones[0].start_m, cfg.zones[-1].end_m)
    assert cfg.spans("ignored") == cfg.zones
    require_zone_count(cfg, 3, CORRIDOR)


def test_each_zone_of_the_corridor_is_its_own_zone_config() -> None:
    data = corridor_data()
    zones = [parse(data, "corridor", z) for z in ("rsu1", "rsu2", "rsu3")]
    assert [z.zone for z in zones] == ["rsu1", "rsu2", "rsu3"]
    assert all(z.corridor == ("rsu1", "rsu2", "rsu3") for z in zones)
    assert len({z.round.grid for z in zones}) == 1  # the same [round] everywhere
    assert station_ids("rsu2") == ("base-rsu2", "dummy-rsu2")


def test_one_zone_files_stay_one_zone() -> None:
    cfg = load_highway_config(HIGHWAY)
    assert cfg.zones == ()
    assert cfg.spans("highway") == (ZoneSpan("highway", cfg.coverage.start_m, cfg.coverage.end_m),)
    require_zone_count(cfg, 1, HIGHWAY)
    data = tomllib.loads(HIGHWAY.read_text())
    assert parse(data, "highway").corridor == ()
    assert parse(data, "highway", "highway").zone == "highway"


@pytest.mark.parametrize(
    ("zones", "message"),
    [
        ((("a", 1000, 4000), ("b", 3000, 6000)), "overlaps zone 'a'"),
        ((("a", 4000, 6000), ("b", 1000, 3000)), "in order along the road"),
        ((("a", 1000, 3000), ("a", 3000, 6000)), "ids must be unique"),
        ((("a", 3000, 3000),), "start_m < end_m"),
        ((("a", 1000, 3000), ("b", 3000, 9500)), "must not exceed road.length_m"),
        ((("a b", 1000, 3000),), "zones['a b'].id"),
    ],
)
def test_bad_zones_are_config_errors_naming_the_rule(zones: tuple[tuple[str, float, float], ...], message: str) -> None:
    with pytest.raises(ConfigError, match=re.escape(message)):
        highway_config_from_mapping(with_zones(*zones))


@pytest.mark.parametrize(
    ("edit", "message"),
    [
        (lambda d: d.update(coverage={"start_m": 0.0, "end_m": 100.0}), r"\[coverage\] and \[\[zones\]\]"),
        (lambda d: d.update(zones=[]), "non-empty array"),
        (lambda d: d["zones"][0].pop("end_m"), r"zones\[0\].end_m is required"),
        (lambda d: d["zones"][1].update(radius_m=5.0), r"zones\[1\].radius_m is not a known key"),
        (lambda d: d["zones"][0].update(start_m=True), r"zones\[0\].start_m must be float"),
    ],
)
def test_malformed_zone_tables_are_config_errors(edit: Any, message: str) -> None:
    data = copy.deepcopy(corridor_data())
    edit(data)
    with pytest.raises(ConfigError, match=message):
        highway_config_from_mapping(data)


def test_zone_config_needs_a_zone_of_the_corridor() -> None:
    data = corridor_data()
    with pytest.raises(ConfigError, match=r"corridor of zones \['rsu1', 'rsu2', 'rsu3'\]: name one"):
        parse(data, "corridor")
    with pytest.raises(ConfigError, match="'rsu9' is not a zone of corridor"):
        parse(data, "corridor", "rsu9")
    data["zone"]["id"] = "rsu1"
    with pytest.raises(ConfigError, match="a corridor names its zones in"):
        parse(data, "corridor", "rsu1")
    dup = corridor_data()
    dup["zones"][2]["id"] = "rsu1"
    with pytest.raises(ConfigError, match="ids must be unique"):
        parse(dup, "corridor", "rsu1")


def test_zone_count_must_match_the_file() -> None:
    corridor, highway = load_highway_config(CORRIDOR), load_highway_config(HIGHWAY)
    with pytest.raises(ConfigError, match=r"--zones 2: .* has 3 zones"):
        require_zone_count(corridor, 2, CORRIDOR)
    with pytest.raises(ConfigError, match=r"has 3 zones; run it with --zones 3, or take configs/highway.toml"):
        require_zone_count(corridor, 1, CORRIDOR)
    with pytest.raises(ConfigError, match=r"has 1 zone; run it with --zones 1, or take a corridor file with 3"):
        require_zone_count(highway, 3, HIGHWAY)
    with pytest.raises(ConfigError, match="--zones: must be >= 1"):
        require_zone_count(highway, 0, HIGHWAY)
