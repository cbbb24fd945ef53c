"""Per-car trip records of a highway run and their summary (CO2 per km, travel time).

Pure: :func:`summarise` works on records, so it is tested without SUMO and the demo report can
be rebuilt from saved records.
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import asdict, dataclass
from typing import Any


@dataclass(frozen=True, slots=True)
class TripRecord:
    """One car: who it is, whether it took part, and what it emitted over how far.

    ``arrive_s`` is None while the car is still on the road. ``co2_g`` and ``distance_m`` cover
    the same steps (see nodes.sumo.sim), so their ratio is the car's g/km.
    """

    vehicle_id: str
    type_id: str
    emission_class: str
    opted_in: bool
    compliant: bool
    depart_s: float
    arrive_s: float | None
    co2_g: float
    distance_m: float

    @property
    def travel_time_s(self) -> float | None:
        """Arrival minus departure, or None for a car still on the road."""
        return None if self.arrive_s is None else self.arrive_s - self.depart_s


@dataclass(frozen=True, slots=True)
class GroupSummary:
    """Totals over a group of cars.

    ``vehicles`` counts every car seen, ``completed`` those that arrived. CO2 and distance
    include cars still on the road; ``co2_g_per_km`` is None when the group drove no distance.
    ``mean_travel_time_s`` averages completed trips only (None if there are none), because a
    trip cut off by the end of the run has no travel time yet.
    """

    vehicles: int
    completed: int
    distance_km: float
    co2_g: float
    co2_g_per_km: float | None
    mean_travel_time_s: float | None


@dataclass(frozen=True, slots=True)
class SimSummary:
    """A run's totals: all cars, per vehicle type, and split by compliance."""

    time_s: float
    total: GroupSummary
    by_type: dict[str, GroupSummary]
    emission_class_of_type: dict[str, str]
    compliant: GroupSummary
    non_compliant: GroupSummary

    def as_dict(self) -> dict[str, Any]:
        """Plain JSON-ready dict (for report.json)."""
        return asdict(self)


def summarise_group(records: Iterable[TripRecord]) -> GroupSummary:
    """Totals over ``records`` (see :class:`GroupSummary` for what counts where)."""
    group = list(records)
    distance_km = sum(r.distance_m for r in group) / 1000.0
    co2_g = sum(r.co2_g for r in group)
    times = [t for r in group if (t := r.travel_time_s) is not None]
    return GroupSummary(
        vehicles=len(group),
        completed=len(times),
        distance_km=distance_km,
        co2_g=co2_g,
        co2_g_per_km=co2_g / distance_km if distance_km > 0.0 else None,
        mean_travel_time_s=sum(times) / len(times) if times else None,
    )


def summarise(records: Iterable[TripRecord], *, time_s: float) -> SimSummary:
    """Summarise a run's records at simulated time ``time_s``; types are in sorted order."""
    rows = list(records)
    by_type: dict[str, list[TripRecord]] = {}
    for r in sorted(rows, key=lambda r: r.type_id):
        by_type.setdefault(r.type_id, []).append(r)
    return SimSummary(
        time_s=time_s,
        total=summarise_group(rows),
        by_type={t: summarise_group(group) for t, group in by_type.items()},
        emission_class_of_type={t: group[0].emission_class for t, group in by_type.items()},
        compliant=summarise_group(r for r in rows if r.compliant),
        non_compliant=summarise_group(r for r in rows if not r.compliant),
    )
