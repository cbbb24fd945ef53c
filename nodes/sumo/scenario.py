"""SUMO scenario files for the highway demo, and the one place that builds the SUMO command.

:func:`build_scenario` turns a :class:`~nodes.sumo.highway_config.ScenarioConfig` into a network
(``netgenerate``), a routes file (one vType and one random flow per vehicle type) and a
``.sumocfg``, in a folder of a cache directory named by a digest of the config and the SUMO
version: the same config reuses the same files, and a changed config can never pick up stale
ones. The files are a pure function of the config (netgenerate is deterministic, the routes are
written in a fixed order, randomness is SUMO's, seeded at run time by :func:`sumo_command`).

The road is a two-node grid: junction A0 at x=0 and B0 at x=length, edges ``A0B0`` (driven,
x grows along it) and ``B0A0`` (the unused opposite carriageway).
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
import tempfile
import xml.etree.ElementTree as ET
from dataclasses import asdict, dataclass
from pathlib import Path

from nodes.sumo.env import binary, run_tool, sumo_version
from nodes.sumo.highway_config import ScenarioConfig, VehicleTypeConfig

#: The edge every vehicle drives, from x=0 to x=road length.
HIGHWAY_EDGE = "A0B0"
ROUTE_ID = "highway"
NET_FILE = "highway.net.xml"
ROUTES_FILE = "highway.rou.xml"
CONFIG_FILE = "highway.sumocfg"
#: Bump when the files written for the same config change, so old cache folders are not reused.
_LAYOUT_VERSION = 1


@dataclass(frozen=True, slots=True)
class ScenarioFiles:
    """A built scenario: its folder, its three files and the config they were built from."""

    directory: Path
    config: ScenarioConfig

    @property
    def net(self) -> Path:
        return self.directory / NET_FILE

    @property
    def routes(self) -> Path:
        return self.directory / ROUTES_FILE

    @property
    def sumocfg(self) -> Path:
        return self.directory / CONFIG_FILE


def scenario_digest(config: ScenarioConfig) -> str:
    """A short digest naming the files built from ``config`` with this SUMO version."""
    key = {"layout": _LAYOUT_VERSION, "sumo": sumo_version(), "config": asdict(config)}
    blob = json.dumps(key, sort_keys=True, separators=(",", ":")).encode()
    return hashlib.sha256(blob).hexdigest()[:16]


def build_scenario(config: ScenarioConfig, cache_dir: Path) -> ScenarioFiles:
    """Return the scenario for ``config`` under ``cache_dir``, building it if it is not there.

    Building happens in a temporary sibling folder that is renamed into place, so a reader never
    sees half-written files and two processes building the same scenario at once both succeed.
    Raises :class:`~nodes.sumo.env.SumoError` if netgenerate fails.
    """
    cache_dir.mkdir(parents=True, exist_ok=True)
    final = cache_dir / f"highway-{scenario_digest(config)}"
    files = ScenarioFiles(final, config)
    if files.sumocfg.is_file():
        return files
    staging = Path(tempfile.mkdtemp(prefix=".building-", dir=cache_dir))
    try:
        _write_network(config, staging / NET_FILE)
        _write_xml(routes_xml(config), staging / ROUTES_FILE)
        _write_xml(sumocfg_xml(config), staging / CONFIG_FILE)
        try:
            os.rename(staging, final)
        except OSError:
            # Another process renamed its identical build into place first; use that one.
            if not files.sumocfg.is_file():
                raise
    finally:
        shutil.rmtree(staging, ignore_errors=True)
    return files


def _write_network(config: ScenarioConfig, path: Path) -> None:
    road = config.road
    run_tool(
        "netgenerate",
        [
            "--grid",
            "--grid.x-number", "2",
            "--grid.y-number", "1",
            "--grid.x-length", repr(road.length_m),
            "--default.lanenumber", str(road.lanes),
            "--default.speed", repr(road.speed_limit_mps),
            "--no-turnarounds", "true",
            "--seed", "0",
            "--output-file", str(path),
        ],
    )  # fmt: skip


def _speed_factor(vtype: VehicleTypeConfig) -> str:
    if vtype.speed_factor_dev == 0.0:
        return "1"
    # SUMO's own default shape (normc(1, 0.1, 0.2, 2)) with our spread: truncated at 0.2 and 2.
    return f"normc(1,{vtype.speed_factor_dev!r},0.2,2)"


def routes_xml(config: ScenarioConfig) -> ET.Element:
    """The routes document: one vType and one flow per vehicle type, on the single route.

    A flow's ``probability`` is SUMO's insertion chance per second (independent of the step
    length), so ``veh_per_hour / 3600`` gives the configured mean rate with random gaps.
    """
    root = ET.Element("routes")
    for vtype in config.vehicle_types:
        attrs = {
            "id": vtype.id,
            "vClass": vtype.vclass,
            "emissionClass": vtype.emission_class,
            "speedFactor": _speed_factor(vtype),
        }
        if vtype.max_speed_kmh is not None:
            attrs["maxSpeed"] = repr(vtype.max_speed_kmh / 3.6)
        if vtype.sigma is not None:
            attrs["sigma"] = repr(vtype.sigma)
        ET.SubElement(root, "vType", attrs)
    ET.SubElement(root, "route", {"id": ROUTE_ID, "edges": HIGHWAY_EDGE})
    for vtype in config.vehicle_types:
        ET.SubElement(
            root,
            "flow",
            {
                "id": vtype.id,
                "type": vtype.id,
                "route": ROUTE_ID,
                "begin": repr(vtype.begin_s),
                "end": repr(min(vtype.end_s, config.demand_end) if vtype.end_s is not None else config.demand_end),
                "probability": repr(vtype.veh_per_hour / 3600.0),
                # "max" inserts at the fastest safe speed up to the desired one; "desired" would
                # hold cars back whenever the gap is too small for full speed.
                "departSpeed": "max",
                "departLane": "random",
            },
        )
    return root


def sumocfg_xml(config: ScenarioConfig) -> ET.Element:
    """The .sumocfg, so ``sumo -c highway.sumocfg`` replays the scenario by hand."""
    root = ET.Element("configuration")
    sections = {
        "input": {"net-file": NET_FILE, "route-files": ROUTES_FILE},
        "time": {"begin": "0", "end": repr(config.duration_s),
                 "step-length": repr(config.step_length_s)},
        "random_number": {"seed": str(config.seed)},
        "report": {"no-step-log": "true", "duration-log.disable": "true"},
    }  # fmt: skip
    for section, options in sections.items():
        element = ET.SubElement(root, section)
        for option, value in options.items():
            ET.SubElement(element, option, {"value": value})
    return root


def _write_xml(root: ET.Element, path: Path) -> None:
    ET.indent(root)
    ET.ElementTree(root).write(path, encoding="utf-8", xml_declaration=True)


def sumo_command(
    files: ScenarioFiles,
    *,
    seed: int | None = None,
    step_length_s: float | None = None,
    gui: bool = False,
) -> list[str]:
    """The command line that runs ``files`` (for libsumo.start, traci.start or a subprocess).

    ``seed`` and ``step_length_s`` override the config's values. ``--no-warnings`` is not set:
    SUMO's warnings (teleports, emergency braking) are what tells a broken run from a good one.
    """
    seed = files.config.seed if seed is None else seed
    step = files.config.step_length_s if step_length_s is None else step_length_s
    return [
        str(binary("sumo-gui" if gui else "sumo")),
        "--configuration-file", str(files.sumocfg),
        "--seed", str(seed),
        "--step-length", repr(step),
        "--no-step-log", "true",
        "--duration-log.disable", "true",
    ]  # fmt: skip
