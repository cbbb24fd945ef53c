"""Steady-speed emission curves of SUMO emission classes, from SUMO's own ``emissionsMap`` tool.

For a class (``HBEFA4/PC_petrol_Euro-4``, ...) and a speed range, :func:`co2_curve` returns the
CO2 a vehicle of that class emits per kilometre when it drives at each constant speed on a flat
road (acceleration 0, slope 0), as plain tuples ``(speeds_kmh, g_per_km)`` that
``mpccsas.emissions.TabulatedCost`` consumes. These are the same numbers libsumo's
getCO2Emission gives for a car holding that speed (checked in tests/integration).

Units. emissionsMap takes speeds in m/s and writes ``v;a;slope;pollutant;value`` with mass
pollutants in mg/s and electricity in Wh/s. At speed v (m/s) a rate r (mg/s) is r / v mg per
metre, and 1 mg/m = 1 g/km, so **g/km = (mg/s) / (m/s)** with no other factor (for example
2792 mg/s at 20 m/s = 72 km/h is 139.6 g/km). Likewise Wh/s / (m/s) = Wh/m = 1000 Wh/km.

A battery-electric class emits no CO2: its curve is all zeros, a legitimate cost (it has no
stake in the advised speed) rather than an error.

Curves are cached as JSON files keyed by class, SUMO version and speed range, so a second call
(in this or any later process) reads a file instead of running SUMO.
"""

from __future__ import annotations

import hashlib
import json
import math
import os
import tempfile
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from nodes.sumo.env import SumoError, run_tool, sumo_version

#: Pollutants emissionsMap writes, and the factor from (rate / speed) to the unit we return.
POLLUTANT_UNITS: dict[str, tuple[str, float]] = {
    "CO2": ("g/km", 1.0),
    "CO": ("g/km", 1.0),
    "HC": ("g/km", 1.0),
    "NOx": ("g/km", 1.0),
    "PMx": ("g/km", 1.0),
    "fuel": ("g/km", 1.0),
    "electricity": ("Wh/km", 1000.0),
}
#: Bump when the cached JSON layout changes.
_CACHE_FORMAT = 1
#: emissionsMap prints speeds with 6 significant digits; this tolerates that and nothing more.
_SPEED_RTOL = 1e-5

Curve = tuple[tuple[float, ...], tuple[float, ...]]


@dataclass(frozen=True, slots=True)
class SpeedRange:
    """Speeds ``v_min_kmh, v_min_kmh + step_kmh, ..., v_max_kmh`` (km/h), both ends included.

    Raises ValueError unless 0 < v_min < v_max and the step divides the range exactly: a curve
    sampled up to "about" v_max would silently disagree with the grid the caller asked for.
    """

    v_min_kmh: float = 5.0
    v_max_kmh: float = 140.0
    step_kmh: float = 1.0

    def __post_init__(self) -> None:
        if not 0.0 < self.v_min_kmh < self.v_max_kmh or self.step_kmh <= 0.0:
            raise ValueError(f"need 0 < v_min < v_max and step > 0, got {self}")
        steps = (self.v_max_kmh - self.v_min_kmh) / self.step_kmh
        if abs(steps - round(steps)) > 1e-9 * max(1.0, steps):
            raise ValueError(f"step_kmh must divide v_max_kmh - v_min_kmh exactly, got {self}")

    @property
    def count(self) -> int:
        """How many speeds the range holds."""
        return round((self.v_max_kmh - self.v_min_kmh) / self.step_kmh) + 1

    def speeds_kmh(self) -> tuple[float, ...]:
        """The speeds, computed as ``v_min + k * step`` so no rounding error accumulates."""
        return tuple(self.v_min_kmh + k * self.step_kmh for k in range(self.count))


def rate_per_km(rate_per_s: float, speed_mps: float) -> float:
    """Convert an emission rate (mg/s) at ``speed_mps`` to mg per metre, which is g/km.

    Raises ValueError for a non-positive speed (a standing car's per-km cost is undefined).
    """
    if speed_mps <= 0.0:
        raise ValueError(f"speed must be positive, got {speed_mps}")
    return rate_per_s / speed_mps


def parse_emissions_map(text: str, pollutant: str) -> list[tuple[float, float]]:
    """Return ``(v_mps, rate)`` rows of ``pollutant`` from emissionsMap CSV output.

    Rows with another pollutant are skipped; rows with a non-zero acceleration or slope, a
    malformed line or a non-finite number raise :class:`SumoError` (we only ask for steady
    speed on the flat, so anything else means the tool did not do what we asked).
    """
    rows: list[tuple[float, float]] = []
    for lineno, line in enumerate(text.splitlines(), start=1):
        if not line.strip() or line.startswith("#"):
            continue
        fields = line.split(";")
        if len(fields) != 5:
            raise SumoError(f"emissionsMap line {lineno}: expected 5 fields, got {line!r}")
        if fields[3] != pollutant:
            continue
        try:
            v, accel, slope, value = (float(fields[i]) for i in (0, 1, 2, 4))
        except ValueError as exc:
            raise SumoError(f"emissionsMap line {lineno}: not a number in {line!r}") from exc
        if accel != 0.0 or slope != 0.0 or not (math.isfinite(v) and math.isfinite(value)):
            raise SumoError(f"emissionsMap line {lineno}: not a steady flat point: {line!r}")
        rows.append((v, value))
    return rows


def _run_emissions_map(emission_class: str, speeds: SpeedRange, pollutant: str) -> list[float]:
    """Run emissionsMap once for all speeds and return the raw rates, one per speed."""
    v_min = speeds.v_min_kmh / 3.6
    v_step = speeds.step_kmh / 3.6
    # emissionsMap loops "for v = v_min; v <= v_max; v += v_step"; half a step of headroom on
    # v_max keeps floating-point accumulation from dropping the last speed.
    v_max = (speeds.v_max_kmh + speeds.step_kmh / 2.0) / 3.6
    with tempfile.TemporaryDirectory(prefix="mpccsas-emap-") as tmp:
        out = Path(tmp) / "map.csv"
        run_tool(
            "emissionsMap",
            [
                "--emission-class", emission_class,
                "--v-min", repr(v_min), "--v-max", repr(v_max), "--v-step", repr(v_step),
                "--a-min", "0", "--a-max", "0", "--a-step", "1",
                "--s-min", "0", "--s-max", "0", "--s-step", "1",
                "--output-file", str(out),
            ],
        )  # fmt: skip
        rows = parse_emissions_map(out.read_text(encoding="utf-8"), pollutant)
    expected = speeds.speeds_kmh()
    if len(rows) != len(expected):
        raise SumoError(
            f"emissionsMap gave {len(rows)} {pollutant} points for {emission_class}, expected {len(expected)}"
        )
    for (v, _), kmh in zip(rows, expected, strict=True):
        if not math.isclose(v, kmh / 3.6, rel_tol=_SPEED_RTOL):
            raise SumoError(f"emissionsMap point at {v} m/s where {kmh / 3.6} m/s was expected")
    return [value for _, value in rows]


def _cache_key(emission_class: str, speeds: SpeedRange, pollutant: str) -> dict[str, Any]:
    return {
        "format": _CACHE_FORMAT,
        "sumo": sumo_version(),
        "emission_class": emission_class,
        "pollutant": pollutant,
        "v_min_kmh": speeds.v_min_kmh,
        "v_max_kmh": speeds.v_max_kmh,
        "step_kmh": speeds.step_kmh,
    }


def _cache_path(cache_dir: Path, key: dict[str, Any]) -> Path:
    digest = hashlib.sha256(json.dumps(key, sort_keys=True).encode()).hexdigest()[:16]
    # The class name in the file name is for people browsing the cache; the digest is the key.
    slug = "".join(c if c.isalnum() or c in "-_" else "_" for c in key["emission_class"])
    return cache_dir / f"{slug}-{key['pollutant']}-{digest}.json"


def _read_cache(path: Path, key: dict[str, Any], count: int) -> tuple[float, ...] | None:
    """The cached values, or None if the file is missing, unreadable or for another key."""
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return None
    if not isinstance(data, dict) or data.get("key") != key:
        return None
    values = data.get("per_km")
    if not isinstance(values, list) or len(values) != count or not all(type(x) is float for x in values):
        return None
    return tuple(values)


def _write_cache(path: Path, key: dict[str, Any], speeds_kmh: tuple[float, ...],
                 per_km: tuple[float, ...], unit: str) -> None:  # fmt: skip
    path.parent.mkdir(parents=True, exist_ok=True)
    payload = {"key": key, "unit": unit, "speeds_kmh": list(speeds_kmh), "per_km": list(per_km)}
    # Write-then-rename: a concurrent reader sees the old file or the new one, never half.
    fd, tmp = tempfile.mkstemp(prefix=".tmp-", suffix=".json", dir=path.parent)
    with os.fdopen(fd, "w", encoding="utf-8") as fh:
        json.dump(payload, fh, indent=1)
    os.replace(tmp, path)


def steady_speed_curve(
    emission_class: str,
    speeds: SpeedRange | None = None,
    *,
    pollutant: str = "CO2",
    cache_dir: Path | None = None,
) -> Curve:
    """Return ``(speeds_kmh, per_km)``: ``pollutant`` per km at each constant speed in ``speeds``.

    Units are in :data:`POLLUTANT_UNITS` (g/km; Wh/km for electricity). With ``cache_dir`` the
    curve is read from / written to a JSON file there. Raises ValueError for an unknown pollutant
    and :class:`SumoError` for an emission class SUMO does not know.
    """
    if pollutant not in POLLUTANT_UNITS:
        raise ValueError(f"unknown pollutant {pollutant!r}; known: {sorted(POLLUTANT_UNITS)}")
    speeds = speeds or SpeedRange()
    speeds_kmh = speeds.speeds_kmh()
    key = _cache_key(emission_class, speeds, pollutant)
    path = None if cache_dir is None else _cache_path(cache_dir, key)
    if path is not None:
        cached = _read_cache(path, key, len(speeds_kmh))
        if cached is not None:
            return speeds_kmh, cached
    unit, factor = POLLUTANT_UNITS[pollutant]
    rates = _run_emissions_map(emission_class, speeds, pollutant)
    per_km = tuple(factor * rate_per_km(rate, kmh / 3.6) for rate, kmh in zip(rates, speeds_kmh, strict=True))
    if path is not None:
        _write_cache(path, key, speeds_kmh, per_km, unit)
    return speeds_kmh, per_km


def co2_curve(emission_class: str, speeds: SpeedRange | None = None, *, cache_dir: Path | None = None) -> Curve:
    """Steady-speed CO2 in g/km of ``emission_class``; see :func:`steady_speed_curve`."""
    return steady_speed_curve(emission_class, speeds, pollutant="CO2", cache_dir=cache_dir)


def cap_speed(curve: Curve, max_speed_kmh: float) -> Curve:
    """The cost of a vehicle that cannot go faster than ``max_speed_kmh``.

    Advised a higher speed, such a vehicle drives at its cap (SUMO's setSpeed never exceeds the
    allowed speed), so it emits what it emits at the cap: every point above the cap takes the
    curve's value at the cap (linearly interpolated). This matters for heavy vehicles, whose
    HBEFA steady-speed CO2 keeps falling up to 140 km/h, a speed a 90 km/h truck never reaches.
    Raises ValueError if the cap is below the curve's first speed.
    """
    speeds, values = curve
    if not speeds or max_speed_kmh < speeds[0]:
        raise ValueError(f"cap {max_speed_kmh} km/h is below the curve's range")
    at_cap = float(np.interp(max_speed_kmh, speeds, values))
    return speeds, tuple(at_cap if s > max_speed_kmh else v for s, v in zip(speeds, values, strict=True))


def default_cache_dir() -> Path:
    """``$MPCCSAS_CACHE``, else ``$XDG_CACHE_HOME/mpccsas``, else ``~/.cache/mpccsas``."""
    explicit = os.environ.get("MPCCSAS_CACHE")
    if explicit:
        return Path(explicit)
    xdg = os.environ.get("XDG_CACHE_HOME")
    return (Path(xdg) if xdg else Path.home() / ".cache") / "mpccsas"
