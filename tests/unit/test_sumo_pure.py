"""The SUMO shells' pure parts, no SUMO run: emissionsMap parsing, units, routes, summaries."""

from __future__ import annotations

import pytest

from nodes.sumo.emission_tables import SpeedRange, cap_speed, parse_emissions_map, rate_per_km
from nodes.sumo.env import SumoError
from nodes.sumo.highway_config import ScenarioConfig, VehicleTypeConfig
from nodes.sumo.scenario import HIGHWAY_EDGE, routes_xml, scenario_digest
from nodes.sumo.summary import TripRecord, summarise

MAP = """\
20;0;0;CO;1.5
20;0;0;CO2;2792
20;0;0;electricity;0
25;0;0;CO2;3500.5
"""


def test_parse_emissions_map_keeps_one_pollutant() -> None:
    assert parse_emissions_map(MAP, "CO2") == [(20.0, 2792.0), (25.0, 3500.5)]
    assert parse_emissions_map(MAP, "electricity") == [(20.0, 0.0)]


@pytest.mark.parametrize("text", ["20;0;0;CO2", "20;1;0;CO2;5", "20;0;2;CO2;5", "x;0;0;CO2;5", "20;0;0;CO2;nan"])
def test_parse_emissions_map_rejects_what_we_did_not_ask_for(text: str) -> None:
    with pytest.raises(SumoError):
        parse_emissions_map(text, "CO2")


def test_mg_per_s_over_m_per_s_is_g_per_km() -> None:
    # 2792 mg/s at 72 km/h: 2.792 g/s * 3600 s/h / 72 km/h = 139.6 g/km.
    assert rate_per_km(2792.0, 20.0) == pytest.approx(2.792 * 3600 / 72)
    with pytest.raises(ValueError):
        rate_per_km(1.0, 0.0)


def test_speed_range() -> None:
    speeds = SpeedRange(5.0, 140.0, 7.5).speeds_kmh()
    assert len(speeds) == 19 and speeds[0] == 5.0 and speeds[-1] == 140.0
    assert SpeedRange().count == 136
    for bad in [(0.0, 10.0, 1.0), (10.0, 5.0, 1.0), (5.0, 140.0, 0.0), (5.0, 140.0, 7.0)]:
        with pytest.raises(ValueError):
            SpeedRange(*bad)


def test_cap_speed_flattens_above_the_cap() -> None:
    curve = ((60.0, 80.0, 100.0, 120.0), (10.0, 8.0, 6.0, 4.0))
    assert cap_speed(curve, 90.0) == ((60.0, 80.0, 100.0, 120.0), (10.0, 8.0, 7.0, 7.0))
    assert cap_speed(curve, 200.0) == curve
    with pytest.raises(ValueError):
        cap_speed(curve, 50.0)


def test_routes_have_one_vtype_and_flow_per_type() -> None:
    config = ScenarioConfig(
        vehicle_types=(
            VehicleTypeConfig("car", "HBEFA3/PC_G_EU4", 360.0),
            VehicleTypeConfig("lorry", "HBEFA3/HDV_D_EU6", 36.0, vclass="truck",
                              max_speed_kmh=90.0, speed_factor_dev=0.0, sigma=0.0),
        ),
        duration_s=120.0,
    )  # fmt: skip
    root = routes_xml(config)
    vtypes = {v.get("id"): v.attrib for v in root.iter("vType")}
    flows = {f.get("id"): f.attrib for f in root.iter("flow")}
    assert vtypes["car"]["emissionClass"] == "HBEFA3/PC_G_EU4"
    assert vtypes["car"]["speedFactor"] == "normc(1,0.1,0.2,2)"
    assert float(vtypes["lorry"]["maxSpeed"]) == pytest.approx(25.0)
    assert vtypes["lorry"]["speedFactor"] == "1"
    assert vtypes["lorry"]["sigma"] == "0.0"
    assert "maxSpeed" not in vtypes["car"] and "sigma" not in vtypes["car"]
    assert float(flows["car"]["probability"]) == pytest.approx(0.1)
    assert float(flows["lorry"]["end"]) == 120.0
    assert [r.get("edges") for r in root.iter("route")] == [HIGHWAY_EDGE]


def test_digest_changes_with_the_config() -> None:
    assert scenario_digest(ScenarioConfig()) == scenario_digest(ScenarioConfig())
    assert scenario_digest(ScenarioConfig()) != scenario_digest(ScenarioConfig(seed=1))


def _trip(vid: str, type_id: str, co2: float, dist: float, arrive: float | None,
          compliant: bool = True) -> TripRecord:  # fmt: skip
    return TripRecord(vid, type_id, f"X/{type_id}", True, compliant, 10.0, arrive, co2, dist)


def test_summary_groups_and_ratios() -> None:
    records = [
        _trip("a", "petrol", 200.0, 1000.0, 50.0),
        _trip("b", "petrol", 100.0, 1000.0, None, compliant=False),
        _trip("c", "bev", 0.0, 500.0, 40.0),
        _trip("d", "bev", 0.0, 0.0, None),
    ]
    summary = summarise(records, time_s=60.0)
    assert summary.total.vehicles == 4 and summary.total.completed == 2
    assert summary.total.co2_g_per_km == pytest.approx(300.0 / 2.5)
    assert summary.total.mean_travel_time_s == pytest.approx((40.0 + 30.0) / 2)
    assert summary.by_type["petrol"].co2_g_per_km == pytest.approx(150.0)
    assert summary.by_type["bev"].co2_g_per_km == 0.0
    assert summary.emission_class_of_type == {"bev": "X/bev", "petrol": "X/petrol"}
    assert summary.non_compliant.vehicles == 1
    assert summary.non_compliant.mean_travel_time_s is None
    empty = summarise([], time_s=0.0)
    assert empty.total.co2_g_per_km is None and empty.by_type == {}
    assert summary.as_dict()["by_type"]["petrol"]["co2_g"] == 300.0
