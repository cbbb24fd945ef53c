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
    mask = "affine"         # group (default) | group-permuted | affine (public mapping)
    mapping = [1.0, 0.0]    # g(x) = a x + b for mask = "affine"
    frac_bits = 16
    cost_bound = 1.0e6      # public bound on |f_i(s)|: proves the ring sum cannot overflow
    refine = {m = 10, span = 0.5}  # optional: a second round of m points over [s - w, s + w]
                            # around the first round's answer s, w = span steps of the first grid
    vertex = false          # true: advise the vertex of the parabola through the arg-min and its
                            # neighbours (between grid points; not with mask group-permuted)

    [graph]
    topology = "ring"       # ring | complete | random-out | bridge
    out_degree = 2          # random-out: shares per vehicle; bridge: at most this many (0: all)

    [policy]                # what a vehicle accepts in an announce (mpccsas/policy.py)
    masks = ["affine"]      # default ["group", "group-permuted"]; must include [round] mask
    min_members = 3         # rounds with fewer members are refused (the base skips them)
    min_out = 1             # out-neighbours that are vehicles, not the dummy
    min_in = 1              # in-neighbours (vehicles that share with it); at least 1
    max_left_out = 0.25     # bridge: share of the zone's participants an announce may leave out
    advice_kmh = [5.0, 140.0]  # the road's safe band: advice outside it is never adopted

    [[fleet]]               # static fleets: ids are <model>-<n>, n = 1..count
    model = "R004"
    count = 1

A corridor (configs/corridor.toml) lists its zones instead of ``[zone] id``: ``[[zones]]`` with
``id``, ``start_m``, ``end_m`` (the road stretches are nodes/sumo/highway_config.py's); every zone
shares the file's ``[zone]`` timing, ``[round]``, ``[graph]`` and ``[policy]``, and a node picks
its zone by id (``load(path, zone)``). A corridor zone's base station and dummy are
``base-<zone>`` and ``dummy-<zone>`` (:func:`station_ids`).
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
from mpccsas.policy import DEFAULT_MASKS, GraphCheck, Policy, RoleOf
from mpccsas.refine import Refine

TOPOLOGIES = ("ring", "complete", "random-out", "bridge")
HIGHWAY_TABLES = frozenset({"road", "simulation", "vehicle_types", "participation", "coverage", "v2v", "zones"})


@dataclass(frozen=True, slots=True)
class GraphConfig:
    """``out_degree``: shares per vehicle for random-out; for bridge, the most radio neighbours
    a vehicle shares with in one round (0: all of them). Each share costs a sealed message, and
    the exposure coalition is already base + in + out neighbours with a few."""

    topology: str = "ring"
    out_degree: int = 2
    seed: int = 0


@dataclass(frozen=True, slots=True)
class PolicyConfig:
    """The zone file's ``[policy]``: what its vehicles accept (the base station reads it too, to
    announce only rounds they accept)."""

    masks: frozenset[MaskMode] = DEFAULT_MASKS
    min_members: int = 3
    min_out: int = 1
    min_in: int = 1
    advice_kmh: tuple[float, float] | None = None
    """None: the grid's range."""
    max_left_out: float = 0.25
    """Bridge topology: the share of the epoch's participants an announce may leave out (at
    least one car; nodes/roles/topology.py)."""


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
    policy: PolicyConfig = field(default_factory=PolicyConfig)
    corridor: tuple[str, ...] = ()
    """Every zone id of a corridor file, in order along the road (empty: a one-zone file)."""

    @property
    def zone(self) -> str:
        return self.round.zone

    def vehicle_policy(self, graph_check: GraphCheck | None = None, role_of: RoleOf | None = None) -> Policy:
        """The policy a vehicle of this zone holds: ``[policy]``, and ``[round]``'s public
        parameters (grid, cost bound, arithmetic, mapping, vertex), which an announce must repeat;
        ``role_of``: the certified roles the vehicle knows (every id a seat names is checked)."""
        r, p = self.round, self.policy
        band = p.advice_kmh or (r.grid.lo_kmh, r.grid.hi_kmh)
        return Policy(
            masks=p.masks, min_members=p.min_members, min_out=p.min_out, min_in=p.min_in, advice_kmh=band,
            zone=r.zone, grid=r.grid, cost_bound=r.cost_bound, arithmetic=r.arithmetic,
            mapping=(r.affine_a, r.affine_b), graph_check=graph_check, role_of=role_of, refine=r.refine,
            vertex=r.vertex,
        )  # fmt: skip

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


def station_ids(zone: str) -> tuple[str, str]:
    """The base station's and the dummy's node ids in a corridor zone (one CA issues every
    zone's keys, so the ids must differ from zone to zone)."""
    return f"base-{zone}", f"dummy-{zone}"


def corridor_ids(data: dict[str, Any]) -> tuple[str, ...]:
    """The zone ids of a corridor's ``[[zones]]`` (empty if there is none); ConfigError if an
    entry has no valid id or two share one. The stretches are checked by the highway config."""
    raw = data.get("zones")
    if raw is None:
        return ()
    if not isinstance(raw, list) or not raw or not all(isinstance(z, dict) for z in raw):
        raise ConfigError("zones: must be a non-empty array of tables [[zones]] with id, start_m, end_m")
    ids = tuple(z.get("id") for z in raw)
    for i, zid in enumerate(ids):
        if not isinstance(zid, str) or not valid_id(zid):
            raise ConfigError(f"zones[{i}].id: must be 1..64 chars of [A-Za-z0-9_.-], got {zid!r}")
    if len(set(ids)) != len(ids):
        raise ConfigError(f"zones: ids must be unique, got {list(ids)}")
    return ids


def parse(data: dict[str, Any], name: str = "<config>", zone_id: str | None = None) -> ZoneConfig:
    """The zone config of a one-zone file, or of zone ``zone_id`` of a corridor file.

    Raises:
        ConfigError: a broken field; a corridor without ``zone_id`` or without that zone; a
            one-zone file whose zone is not ``zone_id``.
    """
    # The highway demo keeps its scenario tables (nodes/highway_config.py) in the same file.
    _only(data, {"zone", "round", "graph", "fleet", "policy", *HIGHWAY_TABLES}, name)
    zone = data.get("zone", {})
    rnd = data.get("round", {})
    graph = data.get("graph", {})
    _only(zone, {"id", "period_s", "timeout_s"}, "zone")
    _only(rnd, {"m", "lo_kmh", "hi_kmh", "arithmetic", "mask", "mapping", "frac_bits", "cost_bound", "refine",
                "vertex"}, "round")  # fmt: skip
    _only(graph, {"topology", "out_degree", "seed"}, "graph")
    corridor = corridor_ids(data)
    if corridor:
        if "id" in zone:
            raise ConfigError(f"{name}: zone.id: a corridor names its zones in [[zones]], drop zone.id")
        if zone_id is None:
            raise ConfigError(f"{name} is a corridor of zones {list(corridor)}: name one (--zone)")
        if zone_id not in corridor:
            raise ConfigError(f"--zone: {zone_id!r} is not a zone of {name} (zones: {list(corridor)})")
    else:
        default = _get(zone, "id", str, "zone", "zone-0")
        if zone_id is not None and zone_id != default:
            raise ConfigError(f"--config: {name} is zone {default!r}, --zone is {zone_id!r}")
        zone_id = default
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
        mask = MaskMode(_get(rnd, "mask", str, "round", "group"))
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
        refine=_refine(rnd.get("refine")),
        vertex=_get(rnd, "vertex", bool, "round", False),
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
    policy = _policy(data.get("policy", {}), params)
    return ZoneConfig(
        name,
        params,
        GraphConfig(topology, out_degree, _get(graph, "seed", int, "graph", 0)),
        period,
        tuple(fleet),
        policy,
        corridor,
    )


def _refine(table: object) -> Refine | None:
    """``[round] refine = {m = 10, span = 0.5}`` (absent: no refinement round)."""
    if table is None:
        return None
    if not isinstance(table, dict):
        raise ConfigError(f"round.refine: must be a table {{m = ..., span = ...}}, got {table!r}")
    _only(table, {"m", "span"}, "round.refine")
    if "m" not in table or "span" not in table:
        raise ConfigError("round.refine: needs both m (points of the second round) and span (its half-width in "
                          "steps of the first grid)")  # fmt: skip
    return Refine(table["m"], table["span"])


def _policy(table: dict[str, Any], params: RoundParams) -> PolicyConfig:
    if not isinstance(table, dict):
        raise ConfigError("policy: must be a table")
    _only(table, {"masks", "min_members", "min_out", "min_in", "advice_kmh", "max_left_out"}, "policy")
    names = _get(table, "masks", list, "policy", sorted(m.value for m in DEFAULT_MASKS))
    try:
        masks = frozenset(MaskMode(n) for n in names)
    except (ValueError, TypeError) as exc:
        raise ConfigError(f"policy.masks: {exc}; allowed: {[m.value for m in MaskMode]}") from exc
    if params.mask not in masks:
        raise ConfigError(f"policy.masks: the zone's own mask {params.mask.value!r} must be allowed, got {names}")
    min_members = _get(table, "min_members", int, "policy", 3)
    min_out = _get(table, "min_out", int, "policy", 1)
    min_in = _get(table, "min_in", int, "policy", 1)
    if min_members < 1 or min_out < 0:
        raise ConfigError(f"policy: min_members must be >= 1 and min_out >= 0, got {min_members}, {min_out}")
    if min_in < 1:
        raise ConfigError(f"policy.min_in: must be >= 1 (a member with no in-neighbour would send the base its "
                          f"kept share alone), got {min_in}")  # fmt: skip
    band = table.get("advice_kmh")
    if band is not None:
        ok = isinstance(band, list) and len(band) == 2 and all(
            isinstance(x, (int, float)) and not isinstance(x, bool) for x in band)  # fmt: skip
        if not ok or not 0 <= band[0] < band[1]:
            raise ConfigError(f"policy.advice_kmh: must be [lo, hi] km/h with 0 <= lo < hi, got {band!r}")
        band = (float(band[0]), float(band[1]))
    left = _get(table, "max_left_out", (int, float), "policy", 0.25)
    if not 0 <= left <= 1:
        raise ConfigError(f"policy.max_left_out: must be a share of the zone's participants in [0, 1], got {left!r}")
    return PolicyConfig(masks, min_members, min_out, min_in, band, float(left))


def load(path: Path, zone: str | None = None) -> ZoneConfig:
    """Load and validate a zone/fleet TOML file (zone ``zone`` of a corridor file; see
    :func:`parse`). Raises ConfigError naming the file."""
    try:
        data = tomllib.loads(path.read_text())
    except FileNotFoundError:
        raise ConfigError(f"--config: no such file {path}") from None
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"--config: {path} is not valid TOML: {exc}") from exc
    return parse(data, str(path), zone)
