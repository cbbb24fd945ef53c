"""The highway simulation: one libsumo handle, per-step state, advice, and CO2 bookkeeping.

:class:`HighwaySim` starts SUMO headless on a built scenario and advances it one step at a
time. Each :meth:`HighwaySim.step` returns a :class:`StepState` (positions, lanes, speeds, CO2
rates, who entered and who left) and adds every present car's CO2 of that step to its trip.

Accounting contract. A car's CO2 (g) is the sum, over the steps it moved while on the road, of
SUMO's getCO2Emission (mg/s, the rate over the last step) times the step length; its distance
is its odometer (getDistance) at the last step it was on the road. The insertion step is left
out (the car has not moved yet; SUMO's emissions device leaves it out too). SUMO removes an
arriving car within the step in which it reaches the end of the road, so that step's CO2 is
never readable; the distance stops where the CO2 stops, which keeps g/km unbiased. CO2 totals
come out a few per mille below SUMO's tripinfo (which does count the arrival step). Travel
time is arrival minus departure, both stamped as SUMO stamps them (the start of the step in
which they happen), so it equals tripinfo's duration.

libsumo runs one simulation per process and silently replaces a running one when started
again, so at most one HighwaySim may be open at a time; opening a second raises SumoError.
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass
from types import TracebackType
from typing import ClassVar, Self, TypeVar

import libsumo
import numpy as np
import numpy.typing as npt

from nodes.sumo.env import SumoError, prepare_environment
from nodes.sumo.scenario import ScenarioFiles, sumo_command
from nodes.sumo.summary import GroupSummary, SimSummary, TripRecord, summarise

__all__ = ["GroupSummary", "HighwaySim", "SimSummary", "StepState", "TripRecord"]

FloatArray = npt.NDArray[np.float64]
IntArray = npt.NDArray[np.int64]
_Scalar = TypeVar("_Scalar", bound=np.generic)


def _frozen(array: npt.NDArray[_Scalar]) -> npt.NDArray[_Scalar]:
    """Make ``array`` read-only, so a frozen StepState cannot be changed through it."""
    array.setflags(write=False)
    return array


@dataclass(frozen=True, slots=True)
class StepState:
    """What the road looks like after one step; arrays are read-only and aligned with ``ids``.

    ``ids`` are sorted. ``x_m`` grows along the road from 0 to its length; ``y_m`` is the lateral
    coordinate; ``lane`` counts from 0 at the right. ``co2_mg_s`` is each car's CO2 rate over the
    step just done (for a car that departed in it, SUMO's rate at its insertion speed).
    ``departed`` entered the road in this step (they are in ``ids``); ``arrived`` left it in this
    step (they are not).
    """

    time_s: float
    ids: tuple[str, ...]
    x_m: FloatArray
    y_m: FloatArray
    lane: IntArray
    speed_mps: FloatArray
    co2_mg_s: FloatArray
    type_ids: tuple[str, ...]
    emission_classes: tuple[str, ...]
    departed: tuple[str, ...]
    arrived: tuple[str, ...]

    @property
    def xy_m(self) -> FloatArray:
        """Positions as an (n, 2) array, for :func:`mpccsas.v2v.v2v_graph`."""
        return np.column_stack((self.x_m, self.y_m))


@dataclass(slots=True)
class _Trip:
    """A car's running record (mutable while it drives; published as a TripRecord)."""

    type_id: str
    emission_class: str
    depart_s: float
    opted_in: bool
    compliant: bool
    arrive_s: float | None = None
    co2_g: float = 0.0
    distance_m: float = 0.0
    advised_mps: float | None = None
    limit_mps: float | None = None
    """A static zone limit the car obeys (a compliant car under a VSL sign), or None."""
    smoothed: bool = False
    """Its dawdling (SUMO's sigma) switched off in the zone."""


class HighwaySim:
    """A running SUMO highway. Use as a context manager, or call :meth:`close` (idempotent).

    ``seed`` and ``step_length_s`` default to the scenario's. Each car, when it departs, draws
    from ``rng`` (default: ``numpy.random.default_rng(seed)``) whether it opts in (probability
    ``opt_in_rate``) and, if so, whether it follows advice (``compliance_rate``); two draws are
    made for every car so one rate never shifts the other's stream. Raises SumoError if another
    HighwaySim is open or SUMO fails to start.
    """

    _open_instance: ClassVar[HighwaySim | None] = None

    def __init__(
        self,
        scenario: ScenarioFiles,
        *,
        seed: int | None = None,
        step_length_s: float | None = None,
        opt_in_rate: float = 1.0,
        compliance_rate: float = 1.0,
        rng: np.random.Generator | None = None,
    ) -> None:
        if not (0.0 <= opt_in_rate <= 1.0 and 0.0 <= compliance_rate <= 1.0):
            raise ValueError("opt_in_rate and compliance_rate must be in [0, 1]")
        if HighwaySim._open_instance is not None:
            raise SumoError("libsumo runs one simulation per process: close the open one first")
        self.scenario = scenario
        self.seed = scenario.config.seed if seed is None else seed
        self.step_length_s = scenario.config.step_length_s if step_length_s is None else step_length_s
        self._opt_in_rate = opt_in_rate
        self._compliance_rate = compliance_rate
        self._rng = np.random.default_rng(self.seed) if rng is None else rng
        self._trips: dict[str, _Trip] = {}
        self._time_s = 0.0
        self._open = False
        prepare_environment()
        try:
            libsumo.start(sumo_command(scenario, seed=self.seed, step_length_s=self.step_length_s))
        except (libsumo.TraCIException, libsumo.FatalTraCIError) as exc:
            # E.g. an emission class SUMO does not know; libsumo stays usable for a next start.
            raise SumoError(f"SUMO did not start: {exc}") from exc
        HighwaySim._open_instance = self
        self._open = True

    def __enter__(self) -> Self:
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.close()

    def close(self) -> None:
        """End the simulation. Safe to call more than once; records stay readable."""
        if not self._open:
            return
        self._open = False
        HighwaySim._open_instance = None
        libsumo.close()

    def _require_open(self) -> None:
        if not self._open:
            raise SumoError("the simulation is closed")

    @property
    def time_s(self) -> float:
        """Simulated time after the last step (s)."""
        return self._time_s

    @property
    def finished(self) -> bool:
        """True once the scenario's duration is reached or no vehicle is left to come."""
        if not self._open:
            return True
        end = self.scenario.config.duration_s
        return self._time_s >= end - 1e-9 or libsumo.simulation.getMinExpectedNumber() == 0

    def step(self) -> StepState:
        """Advance one step, update every trip and return the new state."""
        self._require_open()
        libsumo.simulationStep()
        self._time_s = now = libsumo.simulation.getTime()
        departed = tuple(sorted(libsumo.simulation.getDepartedIDList()))
        arrived = tuple(sorted(libsumo.simulation.getArrivedIDList()))
        for vid in departed:
            self._register(vid)
        just_departed = frozenset(departed)
        for vid in arrived:
            trip = self._trips.get(vid)
            if trip is not None:
                # SUMO stamps what happens during the step [t, t + dt) with t (getDeparture
                # does too), while getTime() now says t + dt; stamping arrivals the same way
                # makes travel times equal to SUMO's own tripinfo durations.
                trip.arrive_s = now - self.step_length_s
                trip.advised_mps = None
        ids = tuple(sorted(libsumo.vehicle.getIDList()))
        n = len(ids)
        x, y = np.empty(n), np.empty(n)
        lane = np.empty(n, dtype=np.int64)
        speed, co2 = np.empty(n), np.empty(n)
        types: list[str] = []
        classes: list[str] = []
        vehicle = libsumo.vehicle
        for i, vid in enumerate(ids):
            x[i], y[i] = vehicle.getPosition(vid)
            lane[i] = vehicle.getLaneIndex(vid)
            speed[i] = vehicle.getSpeed(vid)
            co2[i] = rate = vehicle.getCO2Emission(vid)
            # Every car on the road was in some step's departed list, hence registered.
            trip = self._trips[vid]
            if vid not in just_departed:
                # A car inserted in this step has not moved (odometer 0) although SUMO reports
                # a rate at its insertion speed; SUMO's emissions device skips that step too.
                trip.co2_g += rate * self.step_length_s / 1000.0  # mg/s * s -> mg -> g
            trip.distance_m = vehicle.getDistance(vid)
            types.append(trip.type_id)
            classes.append(trip.emission_class)
        return StepState(
            time_s=now,
            ids=ids,
            x_m=_frozen(x),
            y_m=_frozen(y),
            lane=_frozen(lane),
            speed_mps=_frozen(speed),
            co2_mg_s=_frozen(co2),
            type_ids=tuple(types),
            emission_classes=tuple(classes),
            departed=departed,
            arrived=arrived,
        )

    def _register(self, vid: str) -> _Trip:
        opt_draw, comply_draw = self._rng.random(2)
        opted_in = bool(opt_draw < self._opt_in_rate)
        trip = _Trip(
            type_id=libsumo.vehicle.getTypeID(vid),
            emission_class=libsumo.vehicle.getEmissionClass(vid),
            depart_s=libsumo.vehicle.getDeparture(vid),
            opted_in=opted_in,
            compliant=opted_in and bool(comply_draw < self._compliance_rate),
        )
        self._trips[vid] = trip
        return trip

    def _present(self, vid: str) -> _Trip | None:
        trip = self._trips.get(vid)
        return trip if trip is not None and trip.arrive_s is None else None

    def is_opted_in(self, vid: str) -> bool:
        """Whether car ``vid`` opted in (False for a car never seen)."""
        trip = self._trips.get(vid)
        return trip is not None and trip.opted_in

    def is_compliant(self, vid: str) -> bool:
        """Whether car ``vid`` follows advice (False for a car never seen)."""
        trip = self._trips.get(vid)
        return trip is not None and trip.compliant

    def opt_in_flags(self) -> dict[str, bool]:
        """Opt-in flags of the cars on the road now, for :func:`mpccsas.v2v.zone_members`."""
        return {vid: t.opted_in for vid, t in self._trips.items() if t.arrive_s is None}

    def apply_advice(self, vehicle_ids: Iterable[str], speed_mps: float) -> tuple[str, ...]:
        """Make the compliant ones of ``vehicle_ids`` that are on the road hold ``speed_mps``.

        Returns the sorted ids the advice was applied to. Others are skipped: a non-compliant
        car ignores advice, and a car that left between the round and now is simply gone.
        Uses setSpeed under SUMO's default speed mode, so the car still keeps safe gaps, obeys
        its acceleration limits and never exceeds its allowed speed (limit x speed factor).
        Raises ValueError for a negative or non-finite speed.
        """
        self._require_open()
        if not (np.isfinite(speed_mps) and speed_mps >= 0.0):
            raise ValueError(f"advised speed must be finite and >= 0, got {speed_mps}")
        applied = []
        for vid in sorted(set(vehicle_ids)):
            trip = self._present(vid)
            if trip is None or not trip.compliant:
                continue
            libsumo.vehicle.setSpeed(vid, float(speed_mps))
            trip.advised_mps = float(speed_mps)
            applied.append(vid)
        return tuple(applied)

    def apply_limit(self, vehicle_ids: Iterable[str], limit_mps: float) -> tuple[str, ...]:
        """A static zone limit (a variable speed limit sign): the compliant ones of
        ``vehicle_ids`` may not exceed ``limit_mps`` (setMaxSpeed), and otherwise drive as
        they would, dawdling included. Returns the ids it now applies to."""
        self._require_open()
        if not (np.isfinite(limit_mps) and limit_mps > 0.0):
            raise ValueError(f"a speed limit must be finite and > 0, got {limit_mps}")
        applied = []
        for vid in sorted(set(vehicle_ids)):
            trip = self._present(vid)
            if trip is None or not trip.compliant:
                continue
            if trip.limit_mps != limit_mps:
                libsumo.vehicle.setMaxSpeed(vid, float(limit_mps))
                trip.limit_mps = float(limit_mps)
            applied.append(vid)
        return tuple(applied)

    def smooth(self, vehicle_ids: Iterable[str]) -> tuple[str, ...]:
        """Switch off the dawdling (SUMO's sigma) of the compliant ones of ``vehicle_ids``:
        what a car holding an advised speed also stops doing. Returns their ids."""
        self._require_open()
        applied = []
        for vid in sorted(set(vehicle_ids)):
            trip = self._present(vid)
            if trip is None or not trip.compliant:
                continue
            if not trip.smoothed:
                libsumo.vehicle.setImperfection(vid, 0.0)
                trip.smoothed = True
            applied.append(vid)
        return tuple(applied)

    def release(self, vehicle_id: str) -> bool:
        """Hand ``vehicle_id`` back to its own driver if it holds advice (setSpeed -1), a zone
        limit (its type's maximum speed again) or smoothing (its type's sigma again).

        Returns whether anything was released; a car that is gone or was never advised is a
        no-op, so a shell can release every car that leaves the zone without checking first.
        """
        self._require_open()
        trip = self._present(vehicle_id)
        if trip is None or (trip.advised_mps is None and trip.limit_mps is None and not trip.smoothed):
            return False
        if trip.advised_mps is not None:
            libsumo.vehicle.setSpeed(vehicle_id, -1.0)
            trip.advised_mps = None
        if trip.limit_mps is not None:
            libsumo.vehicle.setMaxSpeed(vehicle_id, libsumo.vehicletype.getMaxSpeed(trip.type_id))
            trip.limit_mps = None
        if trip.smoothed:
            libsumo.vehicle.setImperfection(vehicle_id, libsumo.vehicletype.getImperfection(trip.type_id))
            trip.smoothed = False
        return True

    def advised_speed(self, vehicle_id: str) -> float | None:
        """The speed ``vehicle_id`` is holding on advice, or None."""
        trip = self._present(vehicle_id)
        return None if trip is None else trip.advised_mps

    def records(self) -> tuple[TripRecord, ...]:
        """Every car seen so far (arrived or not), sorted by id."""
        return tuple(
            TripRecord(
                vehicle_id=vid,
                type_id=t.type_id,
                emission_class=t.emission_class,
                opted_in=t.opted_in,
                compliant=t.compliant,
                depart_s=t.depart_s,
                arrive_s=t.arrive_s,
                co2_g=t.co2_g,
                distance_m=t.distance_m,
            )
            for vid, t in sorted(self._trips.items())
        )

    def summary(self) -> SimSummary:
        """CO2 per km and travel times by vehicle type, by compliance and in total."""
        return summarise(self.records(), time_s=self._time_s)
