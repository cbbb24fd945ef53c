"""Resolve a cost-model name given on a command line or in a config.

``R004``..``R019``, ``step-toll``, ``bimodal`` ... come from the core registry;
``sumo:<emission class>[@<max km/h>]`` is the steady-speed CO2 curve of a SUMO emission class,
computed once with SUMO's emissionsMap and cached (nodes/emission_tables.py).
"""

from __future__ import annotations

from mpccsas.emissions import CostModel, TabulatedCost, get_model
from mpccsas.errors import ConfigError, MpccsasError

SUMO_PREFIX = "sumo:"


def resolve_model(name: str) -> CostModel:
    """A cost model by name. Raises ConfigError naming the model on anything unknown."""
    if not name.startswith(SUMO_PREFIX):
        return get_model(name)
    from nodes.sumo.emission_tables import cap_speed, co2_curve, default_cache_dir

    spec = name[len(SUMO_PREFIX) :]
    cls, _, cap = spec.partition("@")
    try:
        curve = co2_curve(cls, cache_dir=default_cache_dir())
        if cap:
            curve = cap_speed(curve, float(cap))
        return TabulatedCost.from_arrays(name, curve[0], curve[1])
    except (MpccsasError, ValueError) as exc:
        raise ConfigError(f"model {name!r}: {exc}") from exc
