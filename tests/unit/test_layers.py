"""Imports run one way: cli -> bench -> launch -> roles -> sumo -> net -> mpccsas/ (see nodes/README.md).

Every import statement of every module is read with ``ast`` (function-level, lazy imports
included, relative ones resolved), so a module that reaches back up fails here by name.
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]

# A layer may import only layers of a strictly lower rank, and modules of its own layer.
RANKS: dict[str, int] = {"mpccsas": 0, "net": 1, "sumo": 2, "roles": 3, "launch": 4, "bench": 5, "cli": 6}

# Libraries that the pure core must never import (it does no I/O and reads no clock).
CORE_FORBIDDEN = ("nodes", "zenoh", "libsumo", "sumolib", "sumo", "traci", "matplotlib", "rich")


def _layer(module: str) -> str:
    """``nodes.roles.base`` -> ``roles``; ``nodes.cli`` -> ``cli``; ``mpccsas.x`` -> ``mpccsas``."""
    parts = module.split(".")
    if parts[0] == "mpccsas":
        return "mpccsas"
    if parts[0] != "nodes" or len(parts) < 2:
        raise ValueError(f"not a project module: {module}")
    return parts[1]


def _module_name(path: Path) -> str:
    rel = path.relative_to(ROOT).with_suffix("")
    parts = list(rel.parts)
    if parts[-1] == "__init__":
        parts.pop()
    return ".".join(parts)


def _imports(path: Path) -> list[tuple[int, str]]:
    """(line, absolute module) for every import in ``path`` that names a project module."""
    module = _module_name(path)
    package = module if path.name == "__init__.py" else module.rpartition(".")[0]
    return _imports_in(path.read_text(), package)


def _imports_in(source: str, package: str) -> list[tuple[int, str]]:
    found: list[tuple[int, str]] = []
    for node in ast.walk(ast.parse(source)):
        if isinstance(node, ast.Import):
            found += [(node.lineno, alias.name) for alias in node.names]
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = package.split(".")[: len(package.split(".")) - (node.level - 1)]
                target = ".".join([*base, *([node.module] if node.module else [])])
            else:
                target = node.module or ""
            # ``from nodes.net import keys`` imports the module nodes.net.keys
            found += [(node.lineno, f"{target}.{alias.name}") for alias in node.names]
            found.append((node.lineno, target))
    return [(line, name) for line, name in found if name.split(".")[0] in ("nodes", "mpccsas")]


def _sources(top: str) -> list[Path]:
    return sorted((ROOT / top).rglob("*.py"))


def test_every_nodes_module_is_in_a_known_layer() -> None:
    top = ROOT / "nodes" / "__init__.py"
    stray = [p for p in _sources("nodes") if p != top and _layer(_module_name(p)) not in RANKS]
    assert not stray, f"modules outside the layers {sorted(RANKS)}: {stray}"


@pytest.mark.parametrize("path", _sources("nodes"), ids=lambda p: str(p.relative_to(ROOT)))
def test_nodes_module_imports_only_lower_layers(path: Path) -> None:
    module = _module_name(path)
    own = "cli" if module in ("nodes", "nodes.cli") else _layer(module)
    upward = []
    for line, target in _imports(path):
        if target in ("nodes",):
            continue
        layer = _layer(target)
        if layer != own and RANKS[layer] >= RANKS[own]:
            upward.append(f"line {line}: {target} ({layer}) from a {own} module")
    assert not upward, "imports that run back up or sideways:\n" + "\n".join(upward)


@pytest.mark.parametrize("path", _sources("mpccsas"), ids=lambda p: str(p.relative_to(ROOT)))
def test_core_imports_no_shell_or_io_library(path: Path) -> None:
    bad = []
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        names: list[str] = []
        if isinstance(node, ast.Import):
            names = [alias.name for alias in node.names]
        elif isinstance(node, ast.ImportFrom) and not node.level and node.module:
            names = [node.module]
        bad += [f"line {node.lineno}: {n}" for n in names if n.split(".")[0] in CORE_FORBIDDEN]
    assert not bad, f"{path.name} imports what the pure core must not: {bad}"


def test_the_checker_sees_relative_and_lazy_imports() -> None:
    source = "from ..launch import fleet\nfrom . import topics\n\ndef f():\n    from nodes.roles.base import run\n"
    targets = {t for _, t in _imports_in(source, "nodes.net")}
    assert "nodes.launch.fleet" in targets
    assert "nodes.roles.base.run" in targets
    assert "nodes.net.topics" in targets


def test_frame_limits_match_the_core() -> None:
    from mpccsas import codec
    from nodes.net import limits

    assert limits.MAX_FRAME_BYTES == codec.MAX_FRAME_BYTES
    assert limits.MAX_VECTOR_BYTES == codec.MAX_VECTOR_BYTES
    assert max(limits.FRAME_LIMITS.values()) <= limits.ZENOH_MAX_MESSAGE_BYTES
