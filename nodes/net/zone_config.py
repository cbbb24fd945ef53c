"""TOML configuration of a zone (round parameters, graph, schedule) and of a static fleet.

Validated once into frozen dataclasses; every error is a ConfigError naming the field and the
rule. Example (configs/paper_case1.toml)::

    [zone]
    id = "zone-0"
    period_s = 0.5          # a round every period, and at once on membership change
    timeout_s = 2.0         # a round not finished by then is aborted and re-run

    [round]
    m = 100
    lo_kmh = 5.0
    hi_kmh = 140.0
    arithmetic = "ring"     # ring | real (the paper's splitting, for figures only)
    mask = "affine"         # affine (public mapping) | group | group-permuted
    mapping = [1.0, 0.0]    # g(x) = a x + b for mask = "affine"
    frac_bits = 16
    cost_bound = 1.0e6      # public bound on |f_i(s)|: proves the ring sum cannot overflow

    [graph]
    topology = "ring"       # ring | complete | random-out | bridge
    out_degree = 2          # random-out: shares per vehicle; bridge: at most this many (0: all)

    [[fleet]]               # static fleets: ids are <model>-<n>, n = 1..count
    model = "R004"
    count = 1
"""

from __future__ import annotations

import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from mpccsas.basestation import RoundParams
from mpccsas.errors import ConfigError
from mpccsas.grid import SpeedGrid
from mpccsas.messages import Arithmetic, MaskMode, valid_id

TOPOLOGIES = ("ring", "complete", "random-out", "bridge")
HIGHWAY_TABLES = frozenset({"road", "simulation", "vehicle_types", "participation", "coverage", "v2v"})


@dataclass(frozen=True, slots=True)
class GraphConfig:
    """``out_degree``: shares per vehicle for random-out; for bridge, the most radio neighbours
    a vehicle shares with in one round (0: all of them). Each share costs a sealed message, and
    the exposure coalition is already base + in + out neighbours with a few."""

    topology: str = "ring"
    out_degree: int = 2
    seed: int = 0


@dataclass(frozen=True, slots=True)
class FleetEntry:
    model: str
    count: int


@dataclass(frozen=True, slots=True)
class ZoneConfig:
    name: str
    round: RoundParams
    graph: GraphConfig = field(default_factory=GraphConfig)
    period_s: float = 1.0
    fleet: tuple[FleetEntry, ...] = ()

    @property
    def zone(self) -> str:
        return self.round.zone

    def vehicle_ids(self) -> list[tuple[str, str]]:
        """``(id, model)`` of the static fleet, ids ``<model>-<n>`` in config order."""
        return [
            (f"{e.model.replace(':', '_').replace('/', '_')}-{n}", e.model)
            for e in self.fleet
            for n in range(1, e.count + 1)
        ]


def _get(table: dict[str, Any], key: str, typ: type | tuple[type, ...], where: str, default: Any) -> Any:
    value = table.get(key, default)
    ok = isinstance(value, typ) and not (isinstance(value, bool) and typ in (int, float, (int, float)))
    if not ok:
        names = typ.__name__ if isinstance(typ, type) else " or ".join(t.__name__ for t in typ)
        raise ConfigError(f"{where}.{key}: must be {names}, got {value!r}")
    return value


def _only(table: dict[str, Any], allowed: set[str], where: str) -> None:
    extra = sorted(set(table) - allowed)
    if extra:
        raise ConfigError(f"{where}: unknown keys {extra}; allowed: {sorted(allowed)}")


def parse(data: dict[str, Any], name: str = "<config>") -> ZoneConfig:
    # The highway demo keeps its scenario tables (nodes/highway_config.py) in the same file.
    _only(data, {"zone", "round", "graph", "fleet", *HIGHWAY_TABLES}, name)
    zone = data.get("zone", {})
    rnd = data.get("round", {})
    graph = data.get("graph", {})
    _only(zone, {"id", "period_s", "timeout_s"}, "zone")
    _only(rnd, {"m", "lo_kmh", "hi_kmh", "arithmetic", "mask", "mapping", "frac_bits", "cost_bound"}, "round")
    _only(graph, {"topology", "out_degree", "seed"}, "graph")
    zone_id = _get(zone, "id", str, "zone", "zone-0")
    if not valid_id(zone_id):
        raise ConfigError(f"zone.id: {zone_id!r} must be 1..64 chars of [A-Za-z0-9_.-]")
    period = float(_get(zone, "period_s", (int, float), "zone", 1.0))
    if not period > 0:
        raise ConfigError(f"zone.period_s: must be > 0, got {period}")
    mapping = _get(rnd, "mapping", list, "round", [1.0, 0.0])
    if len(mapping) != 2 or not all(isinstance(x, (int, float)) and not isinstance(x, bool) for x in mapping):
        raise ConfigError(f"round.mapping: must be [a, b], got {mapping!r}")
    try:
        arithmetic = Arithmetic(_get(rnd, "arithmetic", str, "round", "ring"))
        mask = MaskMode(_get(rnd, "mask", str, "round", "affine"))
    except ValueError as exc:
        raise ConfigError(f"round: {exc}") from exc
    grid = SpeedGrid(
        float(_get(rnd, "lo_kmh", (int, float), "round", 5.0)),
        float(_get(rnd, "hi_kmh", (int, float), "round", 140.0)),
        _get(rnd, "m", int, "round", 100),
    )
    params = RoundParams(
        zone=zone_id, grid=grid, arithmetic=arithmetic, mask=mask,
        affine_a=float(mapping[0]), affine_b=float(mapping[1]),
        frac_bits=_get(rnd, "frac_bits", int, "round", 16),
        timeout_s=float(_get(zone, "timeout_s", (int, float), "zone", 2.0)),
        cost_bound=float(_get(rnd, "cost_bound", (int, float), "round", 1.0e6)),
    )  # fmt: skip
    topology = _get(graph, "topology", str, "graph", "ring")
    if topology not in TOPOLOGIES:
        raise ConfigError(f"graph.topology: must be one of {TOPOLOGIES}, got {topology!r}")
    out_degree = _get(graph, "out_degree", int, "graph", 2)
    if out_degree < (0 if topology == "bridge" else 1):
        raise ConfigError(f"graph.out_degree: must be >= 1 (>= 0 for bridge), got {out_degree}")
    fleet_raw = data.get("fleet", [])
    if not isinstance(fleet_raw, list):
        raise ConfigError("fleet: must be an array of tables [[fleet]]")
    fleet = []
    for i, entry in enumerate(fleet_raw):
        where = f"fleet[{i}]"
        if not isinstance(entry, dict):
            raise ConfigError(f"{where}: must be a table")
        _only(entry, {"model", "count"}, where)
        model = _get(entry, "model", str, where, None)
        count = _get(entry, "count", int, where, 1)
        if count < 1:
            raise ConfigError(f"{where}.count: must be >= 1, got {count}")
        fleet.append(FleetEntry(model, count))
    return ZoneConfig(
        name, params, GraphConfig(topology, out_degree, _get(graph, "seed", int, "graph", 0)), period, tuple(fleet)
    )


def load(path: Path) -> ZoneConfig:
    """Load and validate a zone/fleet TOML file. Raises ConfigError naming the file."""
    try:
        data = tomllib.loads(path.read_text())
    except FileNotFoundError:
        raise ConfigError(f"--config: no such file {path}") from None
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"--config: {path} is not valid TOML: {exc}") from exc
    return parse(data, str(path))
