"""Provisioning: the fleet CA, per-node key files, and loading them.

A key file is JSON, mode 0600, one per node::

    {"id": str, "role": str, "seed": hex(32), "cert": hex, "ca": hex(32)}

No group secret is provisioned: the members of each round agree on its mask key among
themselves (mpccsas/vehicle.py). A ``group_secret`` field in an older key file is ignored.
"""

from __future__ import annotations

import json
import os
import secrets
from dataclasses import dataclass
from pathlib import Path

from mpccsas import certs
from mpccsas.auth import Identity
from mpccsas.errors import ConfigError, MpccsasError


@dataclass(frozen=True, slots=True)
class NodeKeys:
    identity: Identity
    role: str
    cert: bytes
    ca_public_key: bytes


def _write_private(path: Path, data: dict[str, str]) -> None:
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
    with os.fdopen(fd, "w") as fh:
        json.dump(data, fh)


class Provisioner:
    """Issues key files under ``folder`` from a fresh CA (the CA's private key stays in memory)."""

    def __init__(self, folder: Path) -> None:
        self.folder = folder
        folder.mkdir(parents=True, exist_ok=True)
        os.chmod(folder, 0o700)
        self._ca = Identity("fleet-ca", Identity.generate("fleet-ca").signing_key)

    @property
    def ca_public_key(self) -> bytes:
        return self._ca.public_key

    def issue(self, node_id: str, role: str) -> Path:
        seed = secrets.token_bytes(32)
        ident = Identity.from_seed(node_id, seed)
        record = {
            "id": node_id,
            "role": role,
            "seed": seed.hex(),
            "cert": certs.issue(self._ca, node_id, role, ident.public_key).hex(),
            "ca": self._ca.public_key.hex(),
        }
        path = self.folder / f"{node_id}.key"
        _write_private(path, record)
        return path


def load(path: Path) -> NodeKeys:
    """Read a key file. Raises ConfigError naming the file and what is wrong."""
    try:
        obj = json.loads(path.read_text())
        node_id, role = obj["id"], obj["role"]
        ident = Identity.from_seed(node_id, bytes.fromhex(obj["seed"]))
        cert = bytes.fromhex(obj["cert"])
        ca = bytes.fromhex(obj["ca"])
    except FileNotFoundError:
        raise ConfigError(f"--key: no key file at {path}") from None
    except (OSError, ValueError, KeyError, TypeError) as exc:
        raise ConfigError(f"--key: {path} is not a valid key file ({exc!r})") from exc
    try:
        checked = certs.verify(cert, ca)
    except MpccsasError as exc:
        raise ConfigError(f"--key: the certificate in {path} does not verify: {exc}") from exc
    if checked.node_id != node_id or checked.public_key != ident.public_key or checked.role != role:
        raise ConfigError(f"--key: the certificate in {path} does not match its key")
    return NodeKeys(ident, role, cert, ca)
