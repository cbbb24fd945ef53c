"""`mpccsas keys`: provision a fleet's key files into a folder, for nodes started by hand or
by a container orchestrator (docker-compose's one-shot ``provision`` service).

One fresh fleet CA signs a key file per node (nodes/net/keys.py: JSON, mode 0600); the CA's private
key is never written, so a provisioned set cannot be extended later: provision every node that
will run, or re-provision all of them with ``--force``. The nodes are::

    the base station (--base-id, default "base") and the dummy vehicle (--dummy-id, "dummy"),
        unless --no-services
    every vehicle of each --config's [[fleet]] (ids <model>-<n>, as `mpccsas fleet` names them)
    any --node ID:ROLE (role: vehicle, base, dummy, bridge, observer)

``DIR/<id>.key`` per node and ``DIR/manifest.json`` (``{"ca": hex, "nodes": {id: role}}``) are
written. Running it again with the same node set on a folder whose key files are intact does
nothing (exit 0), so a compose stack can run it on every ``up`` without invalidating the keys
of nodes that are already running; a different node set is refused unless ``--force``.
"""

from __future__ import annotations

import argparse
import json
import sys
from collections.abc import Sequence
from pathlib import Path

from mpccsas.certs import ROLES
from mpccsas.errors import ConfigError
from mpccsas.messages import valid_id
from nodes.net import keys as keyfiles
from nodes.net.output import console, write_json
from nodes.net.zone_config import load as load_zone

MANIFEST = "manifest.json"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--out", type=Path, required=True, metavar="DIR", help="folder for the key files")
    parser.add_argument(
        "--config",
        type=Path,
        action="append",
        default=[],
        metavar="FILE",
        help="zone TOML whose [[fleet]] vehicles get keys (repeatable)",
    )
    parser.add_argument(
        "--node",
        action="append",
        default=[],
        metavar="ID:ROLE",
        help=f"one more node, ROLE one of {', '.join(sorted(ROLES))} (repeatable)",
    )
    parser.add_argument("--base-id", default="base", help="id of the base station (default base)")
    parser.add_argument("--dummy-id", default="dummy", help="id of the dummy vehicle (default dummy)")
    parser.add_argument("--no-services", action="store_true", help="no base-station and dummy keys")
    parser.add_argument(
        "--force",
        action="store_true",
        help="re-provision with a fresh CA even if DIR already holds keys (invalidates them all)",
    )
    parser.add_argument("--log-level", default="WARNING", help="log level (default WARNING)")


def plan(args: argparse.Namespace) -> dict[str, str]:
    """The nodes to provision, ``{id: role}`` in a stable order. Raises ConfigError on a bad
    id or role, or an id asked for twice."""
    nodes: dict[str, str] = {}

    def add(node_id: str, role: str, where: str) -> None:
        if not valid_id(node_id):
            raise ConfigError(f"{where}: node id {node_id!r} must be 1..64 chars of [A-Za-z0-9_.-]")
        if role not in ROLES:
            raise ConfigError(f"{where}: role {role!r} must be one of {', '.join(sorted(ROLES))}")
        if node_id in nodes:
            raise ConfigError(f"{where}: node id {node_id!r} is given twice")
        nodes[node_id] = role

    if not args.no_services:
        add(args.base_id, "base", "--base-id")
        add(args.dummy_id, "dummy", "--dummy-id")
    for path in args.config:
        for vehicle_id, _model in load_zone(path).vehicle_ids():
            add(vehicle_id, "vehicle", f"--config {path}")
    for text in args.node:
        node_id, sep, role = text.partition(":")
        if not sep:
            raise ConfigError(f"--node: {text!r} is not ID:ROLE, e.g. bridge:bridge")
        add(node_id, role, "--node")
    if not nodes:
        raise ConfigError("nothing to provision: give --config or --node, or drop --no-services")
    return nodes


def _intact(folder: Path, nodes: dict[str, str]) -> bool:
    """Whether ``folder`` already holds exactly ``nodes``, each key file valid under one CA."""
    try:
        manifest = json.loads((folder / MANIFEST).read_text())
        ca = bytes.fromhex(manifest["ca"])
        if manifest["nodes"] != nodes:
            raise ConfigError(
                f"--out: {folder} holds the keys of another node set; --force re-provisions them all "
                "(every running node then needs its new key file)"
            )
    except FileNotFoundError:
        return False
    except (OSError, ValueError, KeyError, TypeError) as exc:
        raise ConfigError(f"--out: {folder / MANIFEST} is not a valid manifest ({exc!r}); --force replaces it") from exc
    for node_id, role in nodes.items():
        try:
            loaded = keyfiles.load(folder / f"{node_id}.key")
        except ConfigError as exc:
            raise ConfigError(f"--out: {exc}; --force re-provisions the folder") from exc
        if loaded.role != role or loaded.ca_public_key != ca:
            raise ConfigError(f"--out: {folder / node_id}.key does not belong to this manifest; --force replaces it")
    return True


def provision(folder: Path, nodes: dict[str, str], *, force: bool = False) -> bool:
    """Write a key file per node and the manifest into ``folder``.

    Returns False (and writes nothing) if ``folder`` already holds exactly these nodes, True if
    it provisioned them. Raises ConfigError if ``folder`` holds another set and not ``force``.
    """
    if not force and _intact(folder, nodes):
        return False
    provisioner = keyfiles.Provisioner(folder)
    for node_id, role in nodes.items():
        provisioner.issue(node_id, role)
    write_json(folder / MANIFEST, {"ca": provisioner.ca_public_key.hex(), "nodes": nodes})
    return True


def run(args: argparse.Namespace) -> int:
    """Provision; 0 on success (also when nothing needed doing). A ConfigError propagates (the
    CLI turns it into exit 2)."""
    nodes = plan(args)
    if provision(args.out, nodes, force=args.force):
        roles = sorted(set(nodes.values()))
        counts = ", ".join(f"{sum(r == role for r in nodes.values())} {role}" for role in roles)
        console.print(f"provisioned {len(nodes)} key files in {args.out} ({counts})")
    else:
        console.print(f"{args.out} already holds valid keys for these {len(nodes)} nodes; nothing to do")
    return 0


def main(argv: Sequence[str] | None = None) -> int:
    """``python -m nodes.launch.keys_cmd ...``: the same as ``mpccsas keys ...``."""
    parser = argparse.ArgumentParser(prog="mpccsas keys", description=__doc__.split("\n\n")[0])
    add_arguments(parser)
    args = parser.parse_args(argv)
    try:
        return run(args)
    except ConfigError as exc:
        print(f"mpccsas keys: configuration error: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
