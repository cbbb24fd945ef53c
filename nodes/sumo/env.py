"""Where SUMO lives, which version it is, and how its command-line tools are run.

Everything that touches SUMO (scenario building, emission tables, the libsumo simulation) finds
the installation through this module, so there is one answer to "which SUMO?": the eclipse-sumo
wheel pinned in pyproject.toml. Nothing here runs at import time; callers call
:func:`prepare_environment` (or a function that does) when they are about to use SUMO.
"""

from __future__ import annotations

import os
import subprocess
from collections.abc import Sequence
from pathlib import Path

from mpccsas.errors import MpccsasError

#: Seconds a SUMO tool may run before we give up on it. Our tools (netgenerate on a two-node
#: grid, emissionsMap on a few hundred points) finish in well under a second.
TOOL_TIMEOUT_S = 120.0


class SumoError(MpccsasError):
    """SUMO is missing, a SUMO tool failed, or the simulation was used against its contract."""


def sumo_home() -> Path:
    """Return the eclipse-sumo wheel's SUMO_HOME (the folder holding bin/, data/ and tools/).

    Raises :class:`SumoError` if the wheel is not installed or has no bin/ folder.
    """
    try:
        import sumo
    except ImportError as exc:
        raise SumoError("the eclipse-sumo wheel is not installed (pip install eclipse-sumo)") from exc
    home = Path(str(sumo.SUMO_HOME))
    if not (home / "bin").is_dir():
        raise SumoError(f"eclipse-sumo at {home} has no bin/ folder")
    return home


def sumo_version() -> str:
    """Return the version of the eclipse-sumo wheel, e.g. ``"1.28.0"`` (part of cache keys)."""
    import sumo

    return str(sumo.__version__)


def prepare_environment() -> Path:
    """Point ``SUMO_HOME`` at the eclipse-sumo wheel and return that folder.

    Why overwrite rather than respect an existing value: importing ``libsumo`` sets SUMO_HOME to
    the sumo-data wheel, which has data/ but no tools/ and no bin/, and SUMO's tools print a
    warning and disable XML validation when SUMO_HOME does not hold the schemas. We always run
    the wheel's binaries, so SUMO_HOME must describe the same installation.
    """
    home = sumo_home()
    os.environ["SUMO_HOME"] = str(home)
    return home


def binary(name: str) -> Path:
    """Return the path of the SUMO executable ``name`` (e.g. ``"sumo"``, ``"netgenerate"``).

    Raises :class:`SumoError` if the wheel does not ship it.
    """
    path = sumo_home() / "bin" / name
    if not path.is_file():
        raise SumoError(f"SUMO tool {name!r} not found at {path}")
    return path


def run_tool(name: str, args: Sequence[str], *, cwd: Path | None = None) -> subprocess.CompletedProcess[str]:
    """Run the SUMO tool ``name`` with ``args`` and return the finished process.

    The tool gets SUMO_HOME pointing at the wheel (see :func:`prepare_environment`). Raises
    :class:`SumoError` carrying the tool's own error text if it exits non-zero or times out.
    """
    home = prepare_environment()
    command = [str(binary(name)), *args]
    env = dict(os.environ, SUMO_HOME=str(home))
    try:
        done = subprocess.run(
            command,
            cwd=cwd,
            env=env,
            capture_output=True,
            text=True,
            timeout=TOOL_TIMEOUT_S,
            check=False,
        )
    except subprocess.TimeoutExpired as exc:
        raise SumoError(f"{name} did not finish within {TOOL_TIMEOUT_S} s") from exc
    if done.returncode != 0:
        # SUMO tools write "Error: ..." to stderr (sometimes stdout); keep both for the message.
        detail = (done.stderr.strip() or done.stdout.strip()).replace("\n", " | ")
        raise SumoError(f"{name} failed with exit code {done.returncode}: {detail}")
    return done
