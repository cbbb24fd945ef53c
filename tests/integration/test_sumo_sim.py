"""Real SUMO: scenario building, the libsumo simulation, advice, and emission tables.

A 1 km two-lane highway with about two dozen cars in 30 s of demand, run to the end (90 s of
simulated time). libsumo runs one simulation per process, so each test opens and closes its
own HighwaySim; a run takes a few tens of milliseconds.
"""

from __future__ import annotations

import subprocess
import time
import xml.etree.ElementTree as ET
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from mpccsas.v2v import v2v_graph, zone_members
from nodes.sumo import emission_tables
from nodes.sumo.emission_tables import SpeedRange, co2_curve, steady_speed_curve
from nodes.sumo.env import SumoError, prepare_environment
from nodes.sumo.highway_config import DEFAULT_VEHICLE_TYPES, RoadConfig, ScenarioConfig
from nodes.sumo.scenario import ScenarioFiles, build_scenario, sumo_command
from nodes.sumo.sim import HighwaySim

pytestmark = pytest.mark.sumo

ICE = ("petrol", "diesel", "hdv")
ADVICE_MPS = 20.0  # 72 km/h: below every car's desired speed, so advised cars must slow down


@pytest.fixture(scope="module")
def cache(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return tmp_path_factory.mktemp("sumo-cache")


@pytest.fixture(scope="module")
def scenario(cache: Path) -> ScenarioFiles:
    # The default fleet, denser: 720 veh/h per type (0.2 insertions per second each).
    types = tuple(replace(t, veh_per_hour=720.0) for t in DEFAULT_VEHICLE_TYPES)
    config = ScenarioConfig(
        road=RoadConfig(length_m=1000.0, lanes=2),
        vehicle_types=types,
        duration_s=90.0,
        demand_end_s=30.0,
        seed=7,
    )
    return build_scenario(config, cache)


def _run(
    scenario: ScenarioFiles,
    *,
    seed: int | None = None,
    opt_in_rate: float = 1.0,
    compliance_rate: float = 1.0,
) -> HighwaySim:
    """Run a whole simulation and return it, closed (its records stay readable)."""
    with HighwaySim(scenario, seed=seed, opt_in_rate=opt_in_rate, compliance_rate=compliance_rate) as sim:
        while not sim.finished:
            sim.step()
    return sim


def test_scenario_is_cached(scenario: ScenarioFiles, cache: Path) -> None:
    stamp = scenario.net.stat().st_mtime_ns
    again = build_scenario(scenario.config, cache)
    assert again == scenario and again.net.stat().st_mtime_ns == stamp
    assert "A0B0" in scenario.net.read_text()


def test_cars_depart_arrive_and_emit(scenario: ScenarioFiles) -> None:
    sim = _run(scenario)
    records = sim.records()
    summary = sim.summary()
    assert 15 <= len(records) <= 40
    assert {r.type_id for r in records} == {"petrol", "diesel", "hdv", "bev"}
    # Every car that departed also arrived, after a plausible 1 km trip.
    assert all(r.arrive_s is not None for r in records)
    assert summary.total.completed == summary.total.vehicles == len(records)
    for r in records:
        assert r.travel_time_s is not None and 20.0 < r.travel_time_s < 80.0
        # The odometer stops one step before the end of the road (see nodes.sumo.sim).
        assert 900.0 < r.distance_m <= 1000.0
        if r.type_id in ICE:
            assert r.co2_g > 0.0
        else:
            assert r.co2_g == 0.0
    petrol = summary.by_type["petrol"].co2_g_per_km
    assert petrol is not None and 100.0 < petrol < 400.0
    assert summary.by_type["bev"].co2_g_per_km == 0.0


def test_accounting_agrees_with_sumo_tripinfo(scenario: ScenarioFiles, tmp_path: Path) -> None:
    """SUMO's own per-trip output, from the sumo binary on the same scenario and seed."""
    records = {r.vehicle_id: r for r in _run(scenario).records()}
    tripinfo = tmp_path / "tripinfo.xml"
    prepare_environment()
    subprocess.run(
        [*sumo_command(scenario), "--tripinfo-output", str(tripinfo), "--device.emissions.probability", "1"],
        check=True,
        capture_output=True,
        timeout=60,
    )
    trips = list(ET.parse(tripinfo).getroot().iter("tripinfo"))
    assert {t.get("id") for t in trips} == set(records)
    ours_total = theirs_total = 0.0
    for trip in trips:
        ours = records[str(trip.get("id"))]
        assert ours.travel_time_s == pytest.approx(float(str(trip.get("duration"))), abs=1e-6)
        emissions = trip.find("emissions")
        assert emissions is not None
        theirs = float(str(emissions.get("CO2_abs"))) / 1000.0
        # Ours misses only the arrival step, which SUMO removes the car in.
        assert ours.co2_g <= theirs + 1e-3  # tripinfo rounds to a few decimals
        ours_total += ours.co2_g
        theirs_total += theirs
    assert ours_total == pytest.approx(theirs_total, rel=0.05)


def test_step_state_feeds_the_v2v_graph(scenario: ScenarioFiles) -> None:
    with HighwaySim(scenario, opt_in_rate=0.5) as sim:
        states = [sim.step() for _ in range(20)]
        opted = sim.opt_in_flags()
    state = states[-1]
    assert state.ids == tuple(sorted(state.ids)) and len(state.ids) > 3
    assert np.all((state.x_m >= 0.0) & (state.x_m <= 1000.0))
    assert set(state.lane.tolist()) <= {0, 1}
    assert not state.x_m.flags.writeable
    graph = v2v_graph(state.ids, state.xy_m, 300.0)
    assert set(graph) == set(state.ids)
    members = zone_members(state.ids, state.x_m, 0.0, 1000.0, opted)
    assert set(members) == {v for v in state.ids if opted[v]}
    entered = {v for s in states for v in s.departed}
    assert set(state.ids) <= entered


def test_same_seed_same_run(scenario: ScenarioFiles) -> None:
    first = _run(scenario, opt_in_rate=0.5, compliance_rate=0.5).records()
    second = _run(scenario, opt_in_rate=0.5, compliance_rate=0.5).records()
    assert first == second
    assert _run(scenario, seed=8).records() != first


def test_advice_is_followed_and_released(scenario: ScenarioFiles) -> None:
    with HighwaySim(scenario, compliance_rate=1.0, opt_in_rate=1.0) as sim:
        state = sim.step()
        while not state.ids:
            state = sim.step()
        car = state.ids[0]
        assert sim.apply_advice([car, "no-such-car"], ADVICE_MPS) == (car,)
        speeds = []
        for _ in range(10):
            state = sim.step()
            speeds.append(float(state.speed_mps[state.ids.index(car)]))
        assert speeds[-1] == pytest.approx(ADVICE_MPS, abs=1e-6)
        assert sim.advised_speed(car) == ADVICE_MPS
        assert sim.release(car) and not sim.release(car)
        for _ in range(3):
            state = sim.step()
        assert float(state.speed_mps[state.ids.index(car)]) > ADVICE_MPS + 1.0


def test_non_compliant_cars_ignore_advice(scenario: ScenarioFiles) -> None:
    with HighwaySim(scenario, compliance_rate=0.0) as sim:
        state = sim.step()
        while not state.ids:
            state = sim.step()
        assert sim.apply_advice(state.ids, ADVICE_MPS) == ()
        with pytest.raises(ValueError):
            sim.apply_advice(state.ids, -1.0)


def test_one_simulation_per_process_and_close_twice(scenario: ScenarioFiles) -> None:
    sim = HighwaySim(scenario)
    try:
        with pytest.raises(SumoError, match="one simulation"):
            HighwaySim(scenario)
    finally:
        sim.close()
    sim.close()
    assert sim.finished
    with pytest.raises(SumoError):
        sim.step()


def test_tables_match_libsumo_at_constant_speed(scenario: ScenarioFiles, cache: Path) -> None:
    """Every car is advised 72 km/h; once it holds it, its CO2 rate is the table's value."""
    kmh = ADVICE_MPS * 3.6
    table = {}
    for vtype in scenario.config.vehicle_types:
        speeds, per_km = co2_curve(vtype.emission_class, cache_dir=cache)
        table[vtype.id] = per_km[speeds.index(kmh)]
    checked: set[str] = set()
    with HighwaySim(scenario, compliance_rate=1.0) as sim:
        previous: dict[str, float] = {}
        while not sim.finished:
            state = sim.step()
            sim.apply_advice(state.departed, ADVICE_MPS)
            for vid, type_id, v, co2 in zip(state.ids, state.type_ids, state.speed_mps, state.co2_mg_s, strict=True):
                steady = abs(v - ADVICE_MPS) < 1e-9 and abs(previous.get(vid, 0.0) - v) < 1e-9
                if steady:
                    assert co2 / v == pytest.approx(table[type_id], rel=0.02, abs=1e-9)
                    checked.add(type_id)
                previous[vid] = float(v)
    assert checked == {"petrol", "diesel", "hdv", "bev"}


def test_emission_tables_are_plausible(cache: Path) -> None:
    curves = {t.id: co2_curve(t.emission_class, cache_dir=cache) for t in DEFAULT_VEHICLE_TYPES}
    for type_id, (speeds, per_km) in curves.items():
        assert speeds == SpeedRange().speeds_kmh()
        values = dict(zip(speeds, per_km, strict=True))
        if type_id == "bev":
            assert set(per_km) == {0.0}
        elif type_id == "hdv":
            assert all(500.0 < values[v] < 2000.0 for v in (50.0, 70.0, 90.0))
        else:
            assert all(100.0 < values[v] < 300.0 for v in (50.0, 70.0, 100.0))
            # A car's curve is U-shaped: its minimum lies well inside the range.
            assert 40.0 < speeds[int(np.argmin(per_km))] < 100.0
    _, bev_energy = steady_speed_curve("HBEFA4/PC_BEV", pollutant="electricity")
    assert all(50.0 < e < 400.0 for e in bev_energy[45:])  # Wh/km from 50 km/h on


def test_emission_tables_are_cached(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    t0 = time.perf_counter()
    cold = co2_curve("HBEFA4/PC_petrol_Euro-4", cache_dir=tmp_path)
    t1 = time.perf_counter()

    def no_sumo(*_: object, **__: object) -> None:
        raise AssertionError("the cached table must not run SUMO")

    monkeypatch.setattr(emission_tables, "run_tool", no_sumo)
    assert co2_curve("HBEFA4/PC_petrol_Euro-4", cache_dir=tmp_path) == cold
    assert time.perf_counter() - t1 < t1 - t0
    assert len(list(tmp_path.glob("*.json"))) == 1


def test_unknown_emission_class_is_a_sumo_error() -> None:
    with pytest.raises(SumoError, match="emissionsMap"):
        co2_curve("HBEFA4/No_such_class", SpeedRange(10.0, 20.0, 5.0))
