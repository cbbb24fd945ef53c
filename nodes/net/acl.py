"""Member tokens bound to the TLS identity: an ACL router config for a known fleet.

configs/zenoh/router-acl.json5 lets every authenticated client declare any ``member/<id>``
liveliness token (its "membership" rule). zenoh 1.x access control matches a subject by its
certificate's common name (``cert_common_names``) but its rules' key expressions are literal: no
rule can say "``member/<the client's CN>``". So the binding is written out per vehicle:
:func:`bind_member_tokens` replaces the open membership rule with one subject (CN = id), one rule
(``liveliness_token`` on ``mpccsas/*/member/<id>``) and one policy per vehicle id. A client may
then declare only its own member token; the base's check-in challenge (mpccsas/checkin.py)
still decides who is seated, with or without this router.

``python -m nodes.net.acl --vehicle ID [--vehicle ID ...] [--config router-acl.json5]`` prints
that config (JSON, which is JSON5) for ``mpccsas router --zenoh-config``; ids may be
comma-separated. A vehicle added later needs a new config and a router restart (zenoh reads its
ACL once).
"""

from __future__ import annotations

import argparse
import json
import sys
from collections.abc import Iterable
from pathlib import Path
from typing import Any

import zenoh

from mpccsas.errors import ConfigError
from mpccsas.messages import valid_id
from nodes.net import topics

MEMBERSHIP_RULE = "membership"
"""The rule of router-acl.json5 that lets anyone declare any member token."""
DEFAULT_CONFIG = Path(__file__).resolve().parents[2] / "configs" / "zenoh" / "router-acl.json5"


def bind_member_tokens(access_control: dict[str, Any], vehicle_ids: Iterable[str]) -> dict[str, Any]:
    """A copy of ``access_control`` in which only the client whose certificate's CN is ``<id>``
    may declare ``mpccsas/*/member/<id>``, for each of ``vehicle_ids``, and nobody any other.

    Raises:
        ConfigError: an id that is not a node id, or no MEMBERSHIP_RULE to replace.
    """
    ids = sorted(set(vehicle_ids))
    bad = [i for i in ids if not valid_id(i)]
    if bad:
        raise ConfigError(f"--vehicle: not a node id: {bad[0]!r}")
    acl: dict[str, Any] = json.loads(json.dumps(access_control))  # a deep copy of plain JSON data
    if not any(r.get("id") == MEMBERSHIP_RULE for r in acl.get("rules", [])):
        raise ConfigError(f"access_control has no rule {MEMBERSHIP_RULE!r} to replace")
    acl["rules"] = [r for r in acl["rules"] if r.get("id") != MEMBERSHIP_RULE]
    for policy in acl.get("policies", []):
        policy["rules"] = [r for r in policy["rules"] if r != MEMBERSHIP_RULE]
    acl["policies"] = [p for p in acl.get("policies", []) if p["rules"]]
    # What the router accepted it may pass on to every watcher (the base among them): the
    # per-id rules below only govern what each client may declare.
    acl["rules"].append({"id": "member tokens delivered", "permission": "allow", "flows": ["egress"],
                         "messages": ["liveliness_token"], "key_exprs": [topics.member("*")]})  # fmt: skip
    acl["subjects"].append({"id": "every client"})
    acl["policies"].append({"id": "member tokens reach everyone", "rules": ["member tokens delivered"],
                            "subjects": ["every client"]})  # fmt: skip
    # In a mesh the other routers (CN "router", as in router-acl.json5) pass on the tokens of
    # their own clients, which they checked.
    acl["rules"].append({"id": "member tokens from routers", "permission": "allow", "flows": ["ingress"],
                         "messages": ["liveliness_token"], "key_exprs": [topics.member("*")]})  # fmt: skip
    acl["subjects"].append({"id": "mesh routers", "cert_common_names": ["router"]})
    acl["policies"].append({"id": "routers relay member tokens", "rules": ["member tokens from routers"],
                            "subjects": ["mesh routers"]})  # fmt: skip
    for node_id in ids:
        # Ingress only: the client's own declaration (delivery is the egress rule above).
        rule, subject = f"member token {node_id}", f"vehicle {node_id}"
        acl["rules"].append({"id": rule, "permission": "allow", "flows": ["ingress"], "messages": ["liveliness_token"],
                             "key_exprs": [topics.member("*", node_id)]})  # fmt: skip
        acl["subjects"].append({"id": subject, "cert_common_names": [node_id]})
        acl["policies"].append({"id": f"only {node_id} checks in as {node_id}", "rules": [rule],
                                "subjects": [subject]})  # fmt: skip
    return acl


def router_config(path: Path, vehicle_ids: Iterable[str]) -> dict[str, Any]:
    """The whole router config at ``path`` (JSON5) with :func:`bind_member_tokens` applied.

    Raises:
        ConfigError: the file does not load, or as :func:`bind_member_tokens`.
    """
    try:
        config = zenoh.Config.from_file(str(path))
    except zenoh.ZError as exc:
        raise ConfigError(f"--config: cannot load {path}: {exc}") from exc
    out: dict[str, Any] = {}
    for key in _COPIED:
        *parents, leaf = key.split("/")
        node = out
        for part in parents:
            node = node.setdefault(part, {})
        node[leaf] = json.loads(config.get_json(key))
    out["access_control"] = bind_member_tokens(out["access_control"], vehicle_ids)
    return out


_COPIED = ("mode", "listen/endpoints", "connect/endpoints", "scouting/delay", "scouting/multicast/enabled",
           "scouting/gossip/enabled", "transport/link/protocols", "transport/link/tls", "access_control")  # fmt: skip
"""What router-acl.json5 sets (zenoh's config has no "dump the whole tree" call)."""


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m nodes.net.acl", description=__doc__.split("\n\n")[0])
    parser.add_argument("--config", type=Path, default=DEFAULT_CONFIG, help="the ACL router config to start from")
    parser.add_argument("--vehicle", action="append", required=True, metavar="ID[,ID...]", help="a vehicle id")
    args = parser.parse_args(argv)
    ids = [i for arg in args.vehicle for i in arg.split(",") if i]
    try:
        print(json.dumps(router_config(args.config, ids), indent=2))
    except ConfigError as exc:
        print(f"python -m nodes.net.acl: {exc}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
