"""The highway demo's configuration: frozen dataclasses, validated once, loaded from TOML.

``configs/highway.toml`` has these tables (every key optional; defaults below):

- ``[road]``: ``length_m``, ``lanes``, ``speed_limit_kmh`` (one straight one-way carriageway).
- ``[simulation]``: ``duration_s``, ``demand_end_s``, ``step_length_s``, ``seed``.
- ``[[vehicle_types]]``: ``id``, ``emission_class``, ``veh_per_hour``, ``vclass``,
  ``max_speed_kmh``, ``speed_factor_dev``, ``sigma`` (one SUMO vType and one flow each).
- ``[participation]``: ``opt_in_rate``, ``compliance_rate`` (per-car Bernoulli draws).
- ``[coverage]``: ``start_m``, ``end_m`` (the stretch of road the base station covers).
- ``[[zones]]`` (a corridor, instead of ``[coverage]``): ``id``, ``start_m``, ``end_m`` of each
  base station's stretch, in order along the road and not overlapping (gaps are allowed).
- ``[v2v]``: ``range_m``, ``range_spread_m`` (radio ranges, different per car), ``per`` (the
  packet error rate of the V2V hop against distance: ``[[metres, rate], ...]``).

Other top-level tables are left to other node configs. Inside the tables above an unknown key,
a wrong type (a bool is not a number) or a broken rule raises :class:`ConfigError` naming the
field and the rule.
"""

from __future__ import annotations

import math
import re
import tomllib
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from mpccsas.errors import ConfigError
from mpccsas.messages import valid_id

_TYPE_ID = re.compile(r"^[A-Za-z][A-Za-z0-9_-]{0,31}$")
#: SUMO road vehicle classes we accept; a typo here would silently change SUMO's defaults.
VCLASSES = frozenset({"passenger", "taxi", "evehicle", "delivery", "truck", "trailer", "bus", "coach", "motorcycle"})


def _require(ok: bool, name: str, rule: str, value: object) -> None:
    if not ok:
        raise ConfigError(f"{name} {rule} (got {value!r})")


@dataclass(frozen=True, slots=True)
class RoadConfig:
    """A straight one-way highway of ``lanes`` lanes, ``length_m`` long."""

    length_m: float = 5000.0
    lanes: int = 3
    speed_limit_kmh: float = 130.0

    def __post_init__(self) -> None:
        _require(100.0 <= self.length_m <= 50_000.0, "road.length_m", "must be in [100, 50000]", self.length_m)
        _require(1 <= self.lanes <= 6, "road.lanes", "must be in [1, 6]", self.lanes)
        _require(
            20.0 <= self.speed_limit_kmh <= 250.0, "road.speed_limit_kmh", "must be in [20, 250]", self.speed_limit_kmh
        )

    @property
    def speed_limit_mps(self) -> float:
        """The speed limit in m/s, as SUMO wants it."""
        return self.speed_limit_kmh / 3.6


@dataclass(frozen=True, slots=True)
class VehicleTypeConfig:
    """One kind of car: a SUMO vType with an emission class, inserted by one random flow.

    ``veh_per_hour`` becomes the flow's per-second insertion probability (so it is at most 3600);
    ``max_speed_kmh`` None keeps SUMO's default for the vClass; ``speed_factor_dev`` is the
    spread of the drivers' desired speed around the limit (SUMO's ``normc(1, dev, 0.2, 2)``);
    ``sigma`` is the Krauss driver imperfection (None: SUMO's default 0.5). Note that a car
    holding an advised speed with setSpeed does not dawdle, so with sigma > 0 part of what it
    saves comes from driving smoothly, not from the speed it was advised.
    """

    id: str
    emission_class: str
    veh_per_hour: float
    vclass: str = "passenger"
    max_speed_kmh: float | None = None
    speed_factor_dev: float = 0.1
    sigma: float | None = None
    begin_s: float = 0.0
    end_s: float | None = None
    """The flow inserts from ``begin_s`` to ``end_s`` (None: the simulation's demand end): a
    type with a window of its own changes the traffic mix for a while (a truck wave)."""

    def __post_init__(self) -> None:
        where = f"vehicle_types[{self.id!r}]"
        _require(
            self.begin_s >= 0.0 and (self.end_s is None or self.begin_s < self.end_s),
            f"{where}.begin_s", "needs 0 <= begin_s < end_s", (self.begin_s, self.end_s),
        )  # fmt: skip
        # Flow vehicles are named "<type id>.<n>", so a dot or a space in the id would be ambiguous.
        _require(
            bool(_TYPE_ID.match(self.id)),
            f"{where}.id",
            "must be a letter then up to 31 letters, digits, '_' or '-'",
            self.id,
        )
        model, _, name = self.emission_class.partition("/")
        _require(
            bool(model) and bool(name),
            f"{where}.emission_class",
            "must look like MODEL/CLASS, e.g. HBEFA4/PC_petrol_Euro-4",
            self.emission_class,
        )
        _require(0.0 < self.veh_per_hour <= 3600.0, f"{where}.veh_per_hour", "must be in (0, 3600]", self.veh_per_hour)
        _require(self.vclass in VCLASSES, f"{where}.vclass", f"must be one of {sorted(VCLASSES)}", self.vclass)
        _require(
            self.max_speed_kmh is None or 20.0 <= self.max_speed_kmh <= 250.0,
            f"{where}.max_speed_kmh",
            "must be in [20, 250]",
            self.max_speed_kmh,
        )
        _require(
            0.0 <= self.speed_factor_dev <= 0.5,
            f"{where}.speed_factor_dev",
            "must be in [0, 0.5]",
            self.speed_factor_dev,
        )
        _require(self.sigma is None or 0.0 <= self.sigma <= 1.0, f"{where}.sigma", "must be in [0, 1]", self.sigma)


#: A mixed fleet: petrol and diesel cars, a 40 t articulated truck, and an electric car.
DEFAULT_VEHICLE_TYPES: tuple[VehicleTypeConfig, ...] = (
    VehicleTypeConfig("petrol", "HBEFA4/PC_petrol_Euro-4", 700.0),
    VehicleTypeConfig("diesel", "HBEFA4/PC_diesel_Euro-6d", 400.0),
    VehicleTypeConfig(
        "hdv",
        "HBEFA4/TT_AT_gt34-40t_Euro-VI_D-E",
        150.0,
        vclass="truck",
        max_speed_kmh=90.0,
        speed_factor_dev=0.05,
    ),
    VehicleTypeConfig("bev", "HBEFA4/PC_BEV", 250.0, vclass="evehicle"),
)


@dataclass(frozen=True, slots=True)
class ScenarioConfig:
    """Everything that determines the SUMO scenario files (and so their cache key).

    Flows insert vehicles from 0 to ``demand_end_s`` (None: to ``duration_s``).
    """

    road: RoadConfig = field(default_factory=RoadConfig)
    vehicle_types: tuple[VehicleTypeConfig, ...] = DEFAULT_VEHICLE_TYPES
    duration_s: float = 600.0
    demand_end_s: float | None = None
    step_length_s: float = 1.0
    seed: int = 42

    def __post_init__(self) -> None:
        _require(len(self.vehicle_types) > 0, "vehicle_types", "must not be empty", self.vehicle_types)
        ids = [t.id for t in self.vehicle_types]
        _require(len(set(ids)) == len(ids), "vehicle_types", "ids must be unique", ids)
        _require(0.0 < self.duration_s <= 86_400.0, "simulation.duration_s", "must be in (0, 86400]", self.duration_s)
        _require(
            self.demand_end_s is None or 0.0 < self.demand_end_s <= self.duration_s,
            "simulation.demand_end_s",
            "must be in (0, duration_s]",
            self.demand_end_s,
        )
        _require(0.0 < self.step_length_s <= 5.0, "simulation.step_length_s", "must be in (0, 5]", self.step_length_s)
        _require(0 <= self.seed < 2**31, "simulation.seed", "must be in [0, 2^31)", self.seed)

    @property
    def demand_end(self) -> float:
        """When the flows stop inserting vehicles (s)."""
        return self.duration_s if self.demand_end_s is None else self.demand_end_s


@dataclass(frozen=True, slots=True)
class ParticipationConfig:
    """Per-car draws: a car opts in with ``opt_in_rate``; an opted-in car follows advice with
    ``compliance_rate``."""

    opt_in_rate: float = 0.8
    compliance_rate: float = 0.7

    def __post_init__(self) -> None:
        for name in ("opt_in_rate", "compliance_rate"):
            value = getattr(self, name)
            _require(0.0 <= value <= 1.0, f"participation.{name}", "must be in [0, 1]", value)


@dataclass(frozen=True, slots=True)
class CoverageConfig:
    """The stretch ``[start_m, end_m)`` of road a base station covers (x along the road)."""

    start_m: float = 1000.0
    end_m: float = 4000.0

    def __post_init__(self) -> None:
        _require(0.0 <= self.start_m < self.end_m, "coverage", "needs 0 <= start_m < end_m", (self.start_m, self.end_m))


@dataclass(frozen=True, slots=True)
class ZoneSpan:
    """One base station's zone of a corridor: its id and the stretch ``[start_m, end_m)`` it covers."""

    id: str
    start_m: float
    end_m: float

    def __post_init__(self) -> None:
        where = f"zones[{self.id!r}]"
        _require(valid_id(self.id), f"{where}.id", "must be 1..64 chars of [A-Za-z0-9_.-]", self.id)
        _require(0.0 <= self.start_m < self.end_m, where, "needs 0 <= start_m < end_m", (self.start_m, self.end_m))


@dataclass(frozen=True, slots=True)
class V2VConfig:
    """Car i hears car j within i's radio range: ``range_m`` plus a per-car offset drawn
    uniformly from [-range_spread_m, +range_spread_m] (ranges differ per vehicle)."""

    range_m: float = 300.0
    range_spread_m: float = 100.0
    per: tuple[tuple[float, float], ...] = ((0.0, 0.0), (250.0, 0.002), (350.0, 0.01), (400.0, 0.03))
    """Packet error rate of a V2V frame against the distance between the cars: (metres, rate)
    points, linear in between, flat beyond the ends; empty: a lossless radio."""

    def __post_init__(self) -> None:
        distances = [d for d, _ in self.per]
        _require(
            all(math.isfinite(d) and d >= 0.0 for d in distances) and distances == sorted(set(distances)),
            "v2v.per", "distances must be finite, >= 0 and strictly increasing", distances,
        )  # fmt: skip
        _require(all(0.0 <= p < 1.0 for _, p in self.per), "v2v.per", "rates must be in [0, 1)", self.per)
        _require(0.0 < self.range_m <= 5000.0, "v2v.range_m", "must be in (0, 5000]", self.range_m)
        _require(
            0.0 <= self.range_spread_m < self.range_m,
            "v2v.range_spread_m",
            "must be in [0, range_m)",
            self.range_spread_m,
        )


@dataclass(frozen=True, slots=True)
class HighwayConfig:
    """The whole highway demo: scenario, participation, the base station's coverage, the radio."""

    scenario: ScenarioConfig = field(default_factory=ScenarioConfig)
    participation: ParticipationConfig = field(default_factory=ParticipationConfig)
    coverage: CoverageConfig = field(default_factory=CoverageConfig)
    v2v: V2VConfig = field(default_factory=V2VConfig)
    zones: tuple[ZoneSpan, ...] = ()
    """A corridor's zones in order along the road (empty: one zone, ``coverage``). With zones,
    ``coverage`` spans from the first zone's start to the last one's end."""

    def __post_init__(self) -> None:
        _require(
            self.coverage.end_m <= self.scenario.road.length_m,
            "coverage.end_m",
            "must not exceed road.length_m",
            self.coverage.end_m,
        )
        ids = [z.id for z in self.zones]
        _require(len(set(ids)) == len(ids), "zones", "ids must be unique", ids)
        for prev, z in zip(self.zones, self.zones[1:], strict=False):
            _require(
                z.start_m >= prev.start_m, f"zones[{z.id!r}].start_m",
                f"zones must be listed in order along the road: it starts before zone {prev.id!r} ({prev.start_m:g} m)",
                z.start_m,
            )  # fmt: skip
            _require(
                z.start_m >= prev.end_m, f"zones[{z.id!r}].start_m",
                f"overlaps zone {prev.id!r}, which covers up to {prev.end_m:g} m (one car, one base station)",
                z.start_m,
            )  # fmt: skip
        if self.zones:
            last = self.zones[-1]
            _require(last.end_m <= self.scenario.road.length_m, f"zones[{last.id!r}].end_m",
                     f"must not exceed road.length_m ({self.scenario.road.length_m:g})", last.end_m)  # fmt: skip

    def spans(self, zone_id: str) -> tuple[ZoneSpan, ...]:
        """The zones along the road: the corridor's, or the one zone ``zone_id`` covering ``coverage``."""
        return self.zones or (ZoneSpan(zone_id, self.coverage.start_m, self.coverage.end_m),)


# Each TOML key's type. "float" accepts a TOML integer too, but never a bool: TOML has real
# booleans, and True silently becoming 1.0 would hide a mistake.
_FLOAT, _INT, _STR = "float", "int", "str"
_KEYS: dict[str, dict[str, str]] = {
    "road": {"length_m": _FLOAT, "lanes": _INT, "speed_limit_kmh": _FLOAT},
    "simulation": {
        "duration_s": _FLOAT,
        "demand_end_s": _FLOAT,
        "step_length_s": _FLOAT,
        "seed": _INT,
    },
    "vehicle_types": {
        "id": _STR,
        "emission_class": _STR,
        "veh_per_hour": _FLOAT,
        "vclass": _STR,
        "max_speed_kmh": _FLOAT,
        "speed_factor_dev": _FLOAT,
        "sigma": _FLOAT,
        "begin_s": _FLOAT,
        "end_s": _FLOAT,
    },
    "participation": {"opt_in_rate": _FLOAT, "compliance_rate": _FLOAT},
    "coverage": {"start_m": _FLOAT, "end_m": _FLOAT},
    "v2v": {"range_m": _FLOAT, "range_spread_m": _FLOAT, "per": "curve"},
    "zones": {"id": _STR, "start_m": _FLOAT, "end_m": _FLOAT},
}


def _check_table(raw: object, kind: str, where: str) -> dict[str, Any]:
    """Check a table of schema ``kind`` for unknown keys and wrong types; return its values."""
    if not isinstance(raw, Mapping):
        raise ConfigError(f"{where} must be a table (got {type(raw).__name__})")
    out: dict[str, Any] = {}
    for key, value in raw.items():
        expected = _KEYS[kind].get(key)
        if expected is None:
            raise ConfigError(f"{where}.{key} is not a known key (known: {sorted(_KEYS[kind])})")
        if expected == _FLOAT and type(value) in (int, float):
            out[key] = float(value)
        elif (expected == _INT and type(value) is int) or (expected == _STR and type(value) is str):
            out[key] = value
        elif expected == "curve" and _is_curve(value):
            out[key] = tuple((float(d), float(p)) for d, p in value)
        else:
            raise ConfigError(f"{where}.{key} must be {expected} (got {type(value).__name__})")
    return out


def _is_curve(value: object) -> bool:
    """A list of [x, y] number pairs."""
    return isinstance(value, list) and all(
        isinstance(pt, list) and len(pt) == 2 and all(type(c) in (int, float) for c in pt) for pt in value
    )


def _section(data: Mapping[str, Any], name: str) -> dict[str, Any]:
    return _check_table(data.get(name, {}), name, name)


def highway_config_from_mapping(data: Mapping[str, Any]) -> HighwayConfig:
    """Build and validate a :class:`HighwayConfig` from parsed TOML (see the module docstring)."""
    types_raw = data.get("vehicle_types")
    vehicle_types = DEFAULT_VEHICLE_TYPES
    if types_raw is not None:
        if not isinstance(types_raw, list):
            raise ConfigError("vehicle_types must be an array of tables ([[vehicle_types]])")
        parsed = []
        for n, item in enumerate(types_raw):
            values = _check_table(item, "vehicle_types", f"vehicle_types[{n}]")
            for required in ("id", "emission_class", "veh_per_hour"):
                if required not in values:
                    raise ConfigError(f"vehicle_types[{n}].{required} is required")
            parsed.append(VehicleTypeConfig(**values))
        vehicle_types = tuple(parsed)
    scenario = ScenarioConfig(
        road=RoadConfig(**_section(data, "road")),
        vehicle_types=vehicle_types,
        **_section(data, "simulation"),
    )
    zones = _zones(data.get("zones"))
    if zones and "coverage" in data:
        raise ConfigError("[coverage] and [[zones]]: a corridor has each zone's stretch in [[zones]]; drop [coverage]")
    # Their span: min/max, so that a misordered list fails on its order (HighwayConfig's check).
    coverage = (CoverageConfig(min(z.start_m for z in zones), max(z.end_m for z in zones)) if zones
                else CoverageConfig(**_section(data, "coverage")))  # fmt: skip
    return HighwayConfig(
        scenario=scenario,
        participation=ParticipationConfig(**_section(data, "participation")),
        coverage=coverage,
        v2v=V2VConfig(**_section(data, "v2v")),
        zones=zones,
    )


def _zones(raw: object) -> tuple[ZoneSpan, ...]:
    """``[[zones]]``: each needs ``id``, ``start_m`` and ``end_m``."""
    if raw is None:
        return ()
    if not isinstance(raw, list) or not raw:
        raise ConfigError("zones must be a non-empty array of tables ([[zones]] with id, start_m, end_m)")
    spans = []
    for n, item in enumerate(raw):
        values = _check_table(item, "zones", f"zones[{n}]")
        for required in ("id", "start_m", "end_m"):
            if required not in values:
                raise ConfigError(f"zones[{n}].{required} is required")
        spans.append(ZoneSpan(**values))
    return tuple(spans)


def load_highway_config(path: Path) -> HighwayConfig:
    """Read ``path`` (TOML) into a :class:`HighwayConfig`; raises :class:`ConfigError`."""
    try:
        with path.open("rb") as fh:
            data = tomllib.load(fh)
    except (OSError, tomllib.TOMLDecodeError) as exc:
        raise ConfigError(f"{path}: {exc}") from exc
    try:
        return highway_config_from_mapping(data)
    except ConfigError as exc:
        raise ConfigError(f"{path}: {exc}") from exc


def require_zone_count(cfg: HighwayConfig, zones: int, path: Path) -> None:
    """``--zones K`` must say what the file holds: K zones in ``[[zones]]`` (or 1, for a file
    with one ``[coverage]``). Raises ConfigError saying which file to take instead."""
    have = len(cfg.zones) or 1
    if zones < 1:
        raise ConfigError(f"--zones: must be >= 1, got {zones}")
    if zones != have:
        other = "configs/highway.toml" if zones == 1 else f"a corridor file with {zones} [[zones]]"
        raise ConfigError(f"--zones {zones}: {path} has {have} zone{'s' if have > 1 else ''}; "
                          f"run it with --zones {have}, or take {other}")  # fmt: skip
