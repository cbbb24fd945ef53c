"""The highway demo's config (nodes.sumo.highway_config): file, defaults and every rule's error."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import pytest

from mpccsas.errors import ConfigError
from nodes.sumo.highway_config import (
    HighwayConfig,
    ScenarioConfig,
    VehicleTypeConfig,
    highway_config_from_mapping,
    load_highway_config,
)

CONFIG = Path(__file__).resolve().parents[2] / "configs" / "highway.toml"


def test_shipped_file_loads_and_equals_the_defaults() -> None:
    # The file documents the defaults; this keeps the two from drifting apart.
    assert load_highway_config(CONFIG) == HighwayConfig()


def test_empty_mapping_gives_defaults() -> None:
    assert highway_config_from_mapping({}) == HighwayConfig()


def test_values_are_read() -> None:
    config = highway_config_from_mapping(
        {
            "road": {"length_m": 1000, "lanes": 2},
            "simulation": {"duration_s": 60, "seed": 7, "demand_end_s": 30.0},
            "vehicle_types": [{"id": "car", "emission_class": "HBEFA3/PC_G_EU4", "veh_per_hour": 90}],
            "coverage": {"start_m": 0, "end_m": 500},
        }
    )
    assert config.scenario.road.length_m == 1000.0
    assert config.scenario.road.lanes == 2
    assert config.scenario.demand_end == 30.0
    assert config.scenario.vehicle_types == (VehicleTypeConfig("car", "HBEFA3/PC_G_EU4", 90.0),)
    assert ScenarioConfig(duration_s=50.0).demand_end == 50.0


@pytest.mark.parametrize(
    ("data", "names"),
    [
        ({"road": {"length_m": 10.0}}, "road.length_m"),
        ({"road": {"lanes": 0}}, "road.lanes"),
        ({"road": {"lanes": 2.0}}, "road.lanes"),  # an int field does not take a float
        ({"road": {"lenght_m": 10.0}}, "road.lenght_m"),  # unknown key
        ({"road": {"length_m": True}}, "road.length_m"),  # a bool is not a number
        ({"road": 3}, "road"),
        ({"simulation": {"duration_s": 0.0}}, "simulation.duration_s"),
        ({"simulation": {"demand_end_s": 900.0}}, "simulation.demand_end_s"),
        ({"simulation": {"step_length_s": 10.0}}, "simulation.step_length_s"),
        ({"simulation": {"seed": -1}}, "simulation.seed"),
        ({"participation": {"opt_in_rate": 1.5}}, "participation.opt_in_rate"),
        ({"coverage": {"start_m": 10.0, "end_m": 5.0}}, "coverage"),
        ({"coverage": {"end_m": 9000.0}}, "coverage.end_m"),
        ({"v2v": {"range_m": 0.0}}, "v2v.range_m"),
        ({"v2v": {"per": [[100.0, 0.1], [50.0, 0.2]]}}, "v2v.per"),
        ({"v2v": {"per": [[0.0, 1.0]]}}, "v2v.per"),
        ({"v2v": {"per": [[0.0]]}}, "v2v.per"),
        ({"v2v": {"per": "lossy"}}, "v2v.per"),
        ({"vehicle_types": {"id": "x"}}, "vehicle_types"),
        ({"vehicle_types": []}, "vehicle_types"),
        ({"vehicle_types": [{"id": "a", "emission_class": "X/Y"}]}, "vehicle_types[0].veh_per_hour"),
    ],
)
def test_errors_name_the_field(data: dict[str, Any], names: str) -> None:
    with pytest.raises(ConfigError, match=names.replace("[", r"\[").replace("]", r"\]")):
        highway_config_from_mapping(data)


@pytest.mark.parametrize(
    ("change", "field"),
    [
        ({"id": "a.b"}, "id"),
        ({"id": "two words"}, "id"),
        ({"emission_class": "PC_G_EU4"}, "emission_class"),
        ({"veh_per_hour": 0.0}, "veh_per_hour"),
        ({"veh_per_hour": 4000.0}, "veh_per_hour"),
        ({"vclass": "spaceship"}, "vclass"),
        ({"max_speed_kmh": 5.0}, "max_speed_kmh"),
        ({"speed_factor_dev": 0.9}, "speed_factor_dev"),
        ({"sigma": 1.5}, "sigma"),
    ],
)
def test_vehicle_type_rules(change: dict[str, Any], field: str) -> None:
    values: dict[str, Any] = {"id": "car", "emission_class": "HBEFA3/PC_G_EU4", "veh_per_hour": 60.0}
    values.update(change)
    with pytest.raises(ConfigError, match=rf"vehicle_types\[.*\]\.{field}"):
        VehicleTypeConfig(**values)


def test_duplicate_type_ids_are_rejected() -> None:
    car = VehicleTypeConfig("car", "HBEFA3/PC_G_EU4", 60.0)
    with pytest.raises(ConfigError, match="unique"):
        ScenarioConfig(vehicle_types=(car, car))


def test_broken_toml_names_the_file(tmp_path: Path) -> None:
    path = tmp_path / "bad.toml"
    path.write_text("[road\nlength_m = 1")
    with pytest.raises(ConfigError, match=r"bad\.toml"):
        load_highway_config(path)
