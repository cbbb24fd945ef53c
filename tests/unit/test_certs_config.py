"""Certificates, key files, signed reports, zone configs and round graphs (no network)."""

from __future__ import annotations

import json
import os
from pathlib import Path

import pytest

from mpccsas import certs
from mpccsas.auth import Identity, KeyDirectory
from mpccsas.errors import AuthError, CodecError, ConfigError
from nodes.net import keys, reports
from nodes.net.zone_config import GraphConfig, load, parse
from nodes.roles.topology import build_graph


def test_certificate_round_trip_and_forgeries() -> None:
    ca, other_ca = Identity.generate("ca"), Identity.generate("ca2")
    node = Identity.generate("R004-1")
    cert = certs.issue(ca, "R004-1", "vehicle", node.public_key)
    assert certs.verify(cert, ca.public_key) == certs.Certificate("R004-1", "vehicle", node.public_key)
    with pytest.raises(AuthError, match="not signed by the fleet CA"):
        certs.verify(cert, other_ca.public_key)
    forged = certs.issue(other_ca, "R004-1", "vehicle", Identity.generate("x").public_key)
    with pytest.raises(AuthError):
        certs.verify(forged, ca.public_key)
    with pytest.raises(CodecError):
        certs.verify(b"\x81\xa1v\x01", ca.public_key)
    d = KeyDirectory()
    with pytest.raises(AuthError, match="expected"):
        certs.admit(d, cert, ca.public_key, expect_id="R005-1")
    certs.admit(d, cert, ca.public_key, expect_id="R004-1")
    assert "R004-1" in d


def test_key_files_are_private_and_load(tmp_path: Path) -> None:
    prov = keys.Provisioner(tmp_path / "keys")
    path = prov.issue("R011-2", "vehicle")
    assert os.stat(path).st_mode & 0o077 == 0
    loaded = keys.load(path)
    assert loaded.identity.node_id == "R011-2" and loaded.role == "vehicle"
    # No group secret is provisioned to anyone (the members agree on each round's key).
    assert "group_secret" not in json.loads(path.read_text())
    tampered = json.loads(path.read_text())
    tampered["seed"] = "00" * 32
    bad = tmp_path / "bad.key"
    bad.write_text(json.dumps(tampered))
    with pytest.raises(ConfigError, match="does not match"):
        keys.load(bad)
    with pytest.raises(ConfigError, match="no key file"):
        keys.load(tmp_path / "missing.key")


ADVICE = {"r": 3, "speed": 69.5, "idx": 40, "t": 1.5}


def test_signed_reports_reject_tampering_and_other_kinds_or_zones() -> None:
    ident = Identity.generate("base")
    d = KeyDirectory()
    d.add("base", ident.public_key)
    data = reports.pack(ident, "advice", "z", ADVICE)
    assert reports.unpack(data, "advice", "z", d) == ("base", ADVICE)
    tampered = data.replace(b"speed", b"spEed")
    with pytest.raises(AuthError):
        reports.unpack(tampered, "advice", "z", d)
    with pytest.raises(AuthError, match="bad signature"):
        reports.unpack(data, "graph", "z", d)  # an advice never verifies as a graph
    with pytest.raises(AuthError, match="bad signature"):
        reports.unpack(data, "advice", "y", d)  # nor in another zone
    with pytest.raises(CodecError):
        reports.unpack(b"garbage", "advice", "z", d)


@pytest.mark.parametrize(
    "body",
    [{}, {"speed": 69.5, "idx": 40, "t": 1.5}, {**ADVICE, "r": True}, {**ADVICE, "r": -1}, {**ADVICE, "speed": "x"},
     {**ADVICE, "speed": float("nan")}, {**ADVICE, "idx": 2.0}],
)  # fmt: skip
def test_a_signed_report_that_breaks_its_schema_is_refused(body: dict[str, object]) -> None:
    """A signer's bad body is refused at decoding, so no reader meets a KeyError or a wrong type."""
    ident = Identity.generate("R004-1")
    d = KeyDirectory()
    d.add("R004-1", ident.public_key)
    with pytest.raises(CodecError):
        reports.unpack(reports.pack(ident, "advice", "z", body), "advice", "z", d)


def test_graph_reports_check_epochs_and_ids() -> None:
    ident = Identity.generate("bridge")
    d = KeyDirectory()
    d.add("bridge", ident.public_key)
    good = {"epoch": 3, "out": {"a": ["b"]}, "members": ["a", "b"]}
    assert reports.unpack(reports.pack(ident, "graph", "z", good), "graph", "z", d)[1] == good
    lossy = {**good, "per": {"a": [0.05]}}
    assert reports.unpack(reports.pack(ident, "graph", "z", lossy), "graph", "z", d)[1] == lossy
    for bad in ({**good, "epoch": -1}, {**good, "epoch": 2**63}, {**good, "members": ["a//b"]},
                {**good, "out": {"a": "b"}}, {**good, "out": {"*": ["b"]}},
                {**good, "per": {"a": [1.0]}}, {**good, "per": {"a": [0.1, 0.2]}}, {**good, "per": {"a": [1]}},
                {**good, "per": ["a"]}):  # fmt: skip
        with pytest.raises(CodecError):
            reports.unpack(reports.pack(ident, "graph", "z", bad), "graph", "z", d)


def test_shipped_configs_load() -> None:
    root = Path(__file__).resolve().parents[2] / "configs"
    case1 = load(root / "paper_case1.toml")
    assert [v for v, _ in case1.vehicle_ids()] == ["R004-1", "R005-1", "R011-1", "R012-1", "R018-1", "R019-1"]
    assert (case1.round.affine_a, case1.round.affine_b) == (1.0, 0.0)
    assert load(root / "paper_case2.toml").round.affine_a == 2.0
    assert len(load(root / "paper_case3.toml").vehicle_ids()) == 120
    assert load(root / "highway.toml").graph.topology == "bridge"


@pytest.mark.parametrize(
    "data,match",
    [
        ({"zone": {"period_s": 0}}, "period_s"),
        ({"round": {"mapping": [1.0]}}, "mapping"),
        ({"round": {"mapping": [-1.0, 0.0]}}, "a > 0"),
        ({"round": {"mask": "xor"}}, "round"),
        ({"round": {"m": True}}, "round.m"),
        ({"graph": {"topology": "star"}}, "topology"),
        ({"fleet": [{"model": "R004", "count": 0}]}, "count"),
        ({"round": {"colour": "red"}}, "unknown keys"),
        ({"surprise": {}}, "unknown keys"),
        ({"zone": {"id": "a/b"}}, "zone.id"),
    ],
)
def test_bad_zone_configs_name_the_field(data: dict[str, object], match: str) -> None:
    with pytest.raises(ConfigError, match=match):
        parse(data)


def test_round_graphs_respect_topology_and_out_degree() -> None:
    members = [f"v{i}" for i in range(8)]
    ring = build_graph(members, GraphConfig("ring"), 1, None)
    assert ring.is_strongly_connected() and all(ring.out_degree(v) == 1 for v in members)
    rnd = build_graph(members, GraphConfig("random-out", out_degree=3), 1, None)
    assert all(rnd.out_degree(v) == 3 for v in members)
    radio = {v: [u for u in members if u != v] + ["stranger"] for v in members}
    bounded = build_graph(members, GraphConfig("bridge", out_degree=2), 5, radio)
    # out_degree picks, plus one edge to a car no pick reached (so every car has an in-neighbour)
    assert all(2 <= bounded.out_degree(v) <= 3 for v in members)
    assert sum(bounded.out_degree(v) for v in members) <= 2 * len(members) + len(members) // 2
    assert all(any(v in bounded.out[u] for u in members) for v in members)
    assert all("stranger" not in bounded.out[v] for v in members)
    everyone = build_graph(members, GraphConfig("bridge", out_degree=0), 5, radio)
    assert all(everyone.out_degree(v) == 7 for v in members)
    lonely = build_graph(members, GraphConfig("bridge", out_degree=2), 5, {})
    assert lonely.sinks() == tuple(members)  # the base station attaches the dummy to them
