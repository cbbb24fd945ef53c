"""Deployment artefacts, checked as far as this machine allows (no Docker engine here).

- docker-compose.yml and Dockerfile, statically: the compose spec's JSON schema, then the
  semantics a schema cannot see: every service's command parses as an ``mpccsas`` invocation,
  every ``--connect`` names a router service on a shared network and its port, every key file
  is one the provision service writes, every file a command reads is in the image, every volume
  and network exists.
- configs/zenoh/*.json5: each loads, and real processes use them: a plain router, two meshed
  routers (the compose topology), TLS with mutual authentication (certificates made by
  scripts/make-tls-certs.sh into a temporary folder), and the ACL router (only the base station
  may publish announces and results; real rounds still complete through it).
- Two hosts simulated with Linux network namespaces (root only; skipped otherwise).

Every child is spawned through the ``procs`` fixture, so it is stopped however the test ends;
synchronisation is by READY lines and observed events, never by sleeping.
"""

from __future__ import annotations

import argparse
import contextlib
import io
import json
import re
import shlex
import shutil
import subprocess
import sys
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path, PurePosixPath
from typing import Any

import pytest
import zenoh

from nodes import cli
from nodes.launch import keys_cmd
from nodes.net import acl, topics, zconfig
from nodes.net import keys as keyfiles
from nodes.net.zone_config import load as load_zone
from tests.integration.conftest import Router, start_router
from tests.integration.netns import netns_lab
from tests.integration.procs import Proc, ProcError, ProcSet, free_port, python_argv

pytestmark = pytest.mark.integration

REPO = Path(__file__).resolve().parents[2]
COMPOSE = REPO / "docker-compose.yml"
DOCKERFILE = REPO / "Dockerfile"
DOCKERIGNORE = REPO / ".dockerignore"
ZENOH_DIR = REPO / "configs" / "zenoh"
ROUTER_PLAIN = ZENOH_DIR / "router.json5"
ROUTER_TLS = ZENOH_DIR / "router-tls.json5"
CLIENT_TLS = ZENOH_DIR / "client-tls.json5"
ROUTER_ACL = ZENOH_DIR / "router-acl.json5"
CERT_SCRIPT = REPO / "scripts" / "make-tls-certs.sh"
ZPROBE = "tests.integration.zprobe"

READY_S = 20.0
EVENT_S = 15.0
EXIT_S = 20.0
NODE_READY_S = 60.0

# Roles of the node commands, as their --key file must certify them.
KEY_ROLES = {"base": "base", "dummy": "dummy", "vehicle": "vehicle", "bridge": "bridge"}
# What make-tls-certs.sh writes besides one NAME.pem/NAME.key per client name.
SCRIPT_FILES = {"ca.pem", "ca.key", "router.pem", "router.key"}
CERT_NAMES = ("base", "dummy", "observer", "R004-1", "R005-1")


# ================================================================== Dockerfile and compose file


@dataclass
class Dockerfile:
    """One stage of a Dockerfile (``stages`` holds them all, by name; this object is the last)."""

    base: str = ""
    name: str = ""
    workdir: PurePosixPath = field(default_factory=lambda: PurePosixPath("/"))
    entrypoint: list[str] = field(default_factory=list)
    copies: list[tuple[list[str], PurePosixPath]] = field(default_factory=list)  # (sources, dest) from the context
    copies_from: list[tuple[str, list[str], PurePosixPath]] = field(default_factory=list)  # (stage, sources, dest)
    runs: list[str] = field(default_factory=list)
    env: dict[str, str] = field(default_factory=dict)
    args: dict[str, str] = field(default_factory=dict)  # ARG defaults, global ones included
    stages: dict[str, Dockerfile] = field(default_factory=dict)

    def repo_path(self, container_path: str) -> Path | None:
        """The repository file that ends up at ``container_path`` (relative paths start at the
        WORKDIR), or None if no COPY puts anything there."""
        target = self.workdir / container_path
        for sources, dest in self.copies:
            for src in sources:
                # "COPY a b ./" copies each file into the folder; "COPY dir ./dir" the folder.
                placed = dest / PurePosixPath(src).name if len(sources) > 1 else dest
                if target == placed or placed in target.parents:
                    return REPO / src / target.relative_to(placed)
        return None


def _expand(text: str, values: dict[str, str]) -> str:
    """``${NAME}`` and ``$NAME`` replaced by the ARG/ENV values known (unknown ones stay)."""
    return re.sub(r"\$\{(\w+)\}|\$(\w+)", lambda m: values.get(m[1] or m[2], m[0]), text)


def parse_dockerfile(text: str) -> Dockerfile:
    """The Dockerfile's last stage (the image), every stage in its ``stages``; ARG defaults
    expanded as a build without ``--build-arg`` would (an empty one drops out of a COPY)."""
    global_args: dict[str, str] = {}
    df: Dockerfile | None = None
    stages: dict[str, Dockerfile] = {}
    logical = text.replace("\\\n", " ")
    for raw in logical.splitlines():
        line = raw.strip()
        if not line or line.startswith("#"):
            continue
        word, _, rest = line.partition(" ")
        word, rest = word.upper(), rest.strip()
        if word == "ARG":
            name, _, default = rest.partition("=")
            (global_args if df is None else df.args)[name] = default
        elif word == "FROM":
            parts = rest.split()
            df = Dockerfile(base=_expand(parts[0], global_args), args=dict(global_args), stages=stages)
            df.name = parts[2] if len(parts) == 3 and parts[1].upper() == "AS" else str(len(stages))
            stages[df.name] = df
        elif df is None:
            continue
        elif word == "WORKDIR":
            df.workdir = df.workdir / rest
        elif word == "ENV":
            for pair in shlex.split(rest):
                key, _, value = pair.partition("=")
                df.env[key] = _expand(value, {**df.args, **df.env})
        elif word == "COPY":
            words = shlex.split(_expand(rest, {**df.args, **df.env}))
            flags = dict(w[2:].partition("=")[::2] for w in words if w.startswith("--"))
            parts = [p for p in words if not p.startswith("--")]
            if "from" in flags:
                df.copies_from.append((flags["from"], parts[:-1], df.workdir / parts[-1]))
            else:
                df.copies.append((parts[:-1], df.workdir / parts[-1]))
        elif word == "RUN":
            df.runs.append(rest)
        elif word == "ENTRYPOINT":
            df.entrypoint = json.loads(rest)
    assert df is not None, "no FROM in the Dockerfile"
    return df


@dataclass
class Service:
    name: str
    spec: dict[str, Any]
    argv: list[str]
    args: argparse.Namespace
    unresolved: list[str] = field(default_factory=list)  # paths no COPY puts in the image

    @property
    def command(self) -> str:
        return str(self.args.command)

    @property
    def networks(self) -> set[str]:
        nets = self.spec.get("networks", [])
        return set(nets if isinstance(nets, list) else nets.keys())

    def mounts(self) -> dict[PurePosixPath, tuple[str, bool]]:
        """target -> (source, read_only) for every volume of the service."""
        out: dict[PurePosixPath, tuple[str, bool]] = {}
        for vol in self.spec.get("volumes", []):
            if isinstance(vol, str):
                source, target, *mode = vol.split(":")
                out[PurePosixPath(target)] = (source, "ro" in mode)
            else:
                out[PurePosixPath(vol["target"])] = (vol.get("source", ""), bool(vol.get("read_only")))
        return out


@dataclass
class Compose:
    data: dict[str, Any]
    dockerfile: Dockerfile
    services: dict[str, Service]

    def routers(self) -> dict[str, Service]:
        return {n: s for n, s in self.services.items() if s.command == "router"}


def parse_mpccsas(argv: list[str], where: str) -> argparse.Namespace:
    """Parse ``argv`` exactly as ``mpccsas`` would; fail the test with argparse's message."""
    err = io.StringIO()
    try:
        with contextlib.redirect_stderr(err):
            parser, _module = cli.build_parser(argv)
            return parser.parse_args(argv)
    except SystemExit as exc:
        invocation = f"mpccsas {shlex.join(argv)}"
        pytest.fail(f"{where}: `{invocation}` is not a valid invocation (exit {exc.code}):\n{err.getvalue()}")


def yaml_load(path: Path) -> Any:
    try:
        from ruamel.yaml import YAML  # comes with check-jsonschema (pyproject's dev extras)
    except ImportError:  # pragma: no cover - a broken dev environment, not a skip
        pytest.fail("ruamel.yaml is missing: install the dev extras (pip install -e '.[dev]')")
    return YAML(typ="safe", pure=True).load(path.read_text())


@pytest.fixture(scope="module")
def compose() -> Compose:
    assert "keys" in cli.COMMANDS, 'cli.COMMANDS needs "keys" for the provision service'
    dockerfile = parse_dockerfile(DOCKERFILE.read_text())
    data = yaml_load(COMPOSE)
    assert isinstance(data, dict) and isinstance(data.get("services"), dict), "no services in docker-compose.yml"
    services = {}
    for name, spec in data["services"].items():
        entrypoint = spec.get("entrypoint", dockerfile.entrypoint)
        assert entrypoint == ["mpccsas"], f"service {name}: entrypoint {entrypoint!r} is not mpccsas"
        command = spec.get("command")
        assert isinstance(command, list) and all(isinstance(a, str) for a in command), (
            f"service {name}: command must be a list of strings (exec form), got {command!r}"
        )
        service = Service(name, spec, command, parse_mpccsas(command, f"service {name}"))
        # Files a command reads, seen from the image (relative paths start at the WORKDIR),
        # replaced by the repository file the Dockerfile copies there; unresolved ones stay.
        for attr in ("config", "zenoh_config"):
            value = getattr(service.args, attr, None)
            if value is None:
                continue
            paths = value if isinstance(value, list) else [value]
            local = [dockerfile.repo_path(str(p)) for p in paths]
            service.unresolved += [str(p) for p, found in zip(paths, local, strict=True) if found is None]
            resolved = [found or p for p, found in zip(paths, local, strict=True)]
            setattr(service.args, attr, resolved if isinstance(value, list) else resolved[0])
        services[name] = service
    return Compose(data, dockerfile, services)


def check_jsonschema() -> str:
    found = shutil.which("check-jsonschema") or str(Path(sys.executable).parent / "check-jsonschema")
    assert Path(found).exists(), "check-jsonschema is missing: install the dev extras (pip install -e '.[dev]')"
    return found


@pytest.mark.timeout(120)
def test_compose_file_matches_the_compose_spec() -> None:
    proc = subprocess.run(
        [check_jsonschema(), "--builtin-schema", "vendor.compose-spec", str(COMPOSE)],
        capture_output=True,
        text=True,
        timeout=100,
    )
    assert proc.returncode == 0, proc.stdout + proc.stderr


# What SUMO's wheels link against (bridge: libX11.so.6; emissionsMap: libatomic.so.1), as Debian names them.
SUMO_RUNTIME_PACKAGES = {"libx11-6", "libxext6", "libxrender1", "libgl1", "libatomic1"}


@pytest.mark.timeout(30)
def test_dockerfile_installs_the_package_on_python_311_slim() -> None:
    df = parse_dockerfile(DOCKERFILE.read_text())
    # Without --build-arg: python:3.11-slim, and the package index (WHEELS empty).
    assert df.base == "python:3.11-slim"
    assert df.args.get("BASE") == "python:3.11-slim"
    builds = [stage for stage in df.stages.values() if stage is not df]
    assert len(builds) == 1, f"one build stage and the image, got {list(df.stages)}"
    (build,) = builds
    assert build.base == df.base, "the venv is built on the image's own base (same python)"
    assert build.args.get("WHEELS") == "", "WHEELS (a folder of wheels) is a build argument, empty by default"
    install = [run for run in build.runs if re.search(r"pip install\b.*\s\.$", run)]
    assert install, f"the build stage runs no `pip install ... .`: {build.runs}"
    assert "--no-index" in install[0] and "--find-links" in install[0], "wheels given: no package index"
    venv = re.search(r"python3 -m venv (\S+)", " ".join(build.runs))
    assert venv, "the build stage makes a venv (Debian's python is externally managed)"
    assert (build.name, [venv[1]], PurePosixPath(venv[1])) in df.copies_from, "the image takes the venv"
    assert df.env.get("PATH", "").split(":")[0] == f"{venv[1]}/bin", "the venv's mpccsas comes first on PATH"
    assert {"/usr/bin", "/bin"} <= set(df.env["PATH"].split(":")), "PATH keeps the system folders"
    assert df.entrypoint == ["mpccsas"]
    for stage in df.stages.values():
        for sources, _dest in stage.copies:
            for src in sources:
                assert (REPO / src).exists(), f"Dockerfile copies {src}, which is not in the repository"
    # What `pip install .` needs (pyproject's readme included), and what the nodes read.
    for needed in ("pyproject.toml", "README.md", "mpccsas", "nodes"):
        assert build.repo_path(needed) == REPO / needed, f"the build stage has no {build.workdir / needed}"
    assert df.repo_path("configs") == REPO / "configs", "the image has no /app/configs"
    assert df.workdir == PurePosixPath("/app")
    # SUMO's runtime libraries, and a home the image user can write (the emission-curve cache).
    final_runs = " ".join(df.runs)
    missing = {pkg for pkg in SUMO_RUNTIME_PACKAGES if not re.search(rf"(?<![\w.-]){pkg}(?![\w.-])", final_runs)}
    assert not missing, f"the image does not install SUMO's runtime libraries {missing}"
    user = re.search(r"useradd .*--create-home --home-dir (\S+)", final_runs)
    assert user and df.env.get("HOME") == user[1], "the image user needs a home of its own, and HOME set to it"
    ignored = set(DOCKERIGNORE.read_text().split())
    assert {".git", ".venv", "certs"} <= ignored, "local state and private keys stay out of the build context"


@pytest.mark.timeout(60)
def test_every_compose_command_is_a_valid_mpccsas_invocation(compose: Compose) -> None:
    for service in compose.services.values():
        args = service.args
        assert not service.unresolved, f"service {service.name}: not in the image: {service.unresolved}"
        for attr in ("config", "zenoh_config"):
            value = getattr(args, attr, None)
            for path in value if isinstance(value, list) else [value] if value is not None else []:
                assert Path(path).is_file(), f"service {service.name}: {path} does not exist"
        # The zenoh flags build a config zenoh accepts (endpoints, --cfg, the config file).
        if hasattr(args, "zenoh_default_connect"):
            mode: zconfig.Mode = "router" if service.command == "router" else "client"
            zconfig.build_config(zconfig.options_from_args(args, mode=mode))
        # Scenario files load.
        config = getattr(args, "config", None)
        for path in config if isinstance(config, list) else [config] if config is not None else []:
            load_zone(path)


def endpoint_host_port(endpoint: str) -> tuple[str, str, int]:
    proto, _, address = endpoint.partition("/")
    host, _, port = address.split("?", 1)[0].rpartition(":")
    return proto, host.strip("[]"), int(port)


def router_port(service: Service) -> set[tuple[str, int]]:
    """(protocol, port) a router service listens on: its --listen flags, else its config file."""
    listen = service.args.listen
    if listen is None:
        assert service.args.zenoh_config is not None
        listen = json.loads(zenoh.Config.from_file(str(service.args.zenoh_config)).get_json("listen/endpoints"))
    return {(proto, port) for proto, _host, port in map(endpoint_host_port, listen)}


@pytest.mark.timeout(60)
def test_compose_connects_point_at_router_services(compose: Compose) -> None:
    routers = compose.routers()
    assert set(routers) == {"router-a", "router-b"}
    for service in compose.services.values():
        for endpoint in getattr(service.args, "connect", None) or []:
            proto, host, port = endpoint_host_port(endpoint)
            assert host in routers, f"service {service.name}: --connect {endpoint}: {host} is not a router service"
            assert (proto, port) in router_port(routers[host]), (
                f"service {service.name}: --connect {endpoint}: {host} does not listen on {proto} port {port}"
            )
            assert service.networks & routers[host].networks, (
                f"service {service.name} shares no network with {host}, so it cannot reach it"
            )
            deps = service.spec.get("depends_on", {})
            assert deps.get(host, {}).get("condition") == "service_healthy", (
                f"service {service.name} should wait for {host} to be healthy"
            )
        if service.command != "router":
            continue
        health = " ".join(service.spec.get("healthcheck", {}).get("test", []))
        assert any(f", {port})" in health for _proto, port in router_port(service)), (
            f"router {service.name}: the healthcheck does not probe its listen port: {health!r}"
        )
        for published in service.spec.get("ports", []):
            target = int(str(published).rsplit(":", 1)[-1])
            assert ("tcp", target) in router_port(service), f"{service.name} publishes {published}, not its port"
    # The mesh: router-b connects to router-a; vehicles sit on both; base and dummy on router-a.
    assert routers["router-b"].args.connect == ["tcp/router-a:7447"]
    on: dict[str, set[str]] = {"router-a": set(), "router-b": set()}
    for service in compose.services.values():
        if service.command in KEY_ROLES:
            (endpoint,) = service.args.connect
            on[endpoint_host_port(endpoint)[1]].add(service.command)
    assert on["router-a"] >= {"base", "dummy", "vehicle"} and "vehicle" in on["router-b"], on
    # A vehicle on router-b's site cannot reach router-a except through the mesh.
    for service in compose.services.values():
        if service.command == "vehicle" and "router-b" in service.args.connect[0]:
            assert not service.networks & routers["router-a"].networks


@pytest.mark.timeout(60)
def test_compose_volumes_networks_and_dependencies_exist(compose: Compose) -> None:
    volumes = set(compose.data.get("volumes") or {})
    networks = set(compose.data.get("networks") or {})
    for service in compose.services.values():
        for target, (source, _ro) in service.mounts().items():
            assert source in volumes or source.startswith((".", "/")), (
                f"service {service.name}: volume {source!r} (at {target}) is not defined"
            )
        assert service.networks <= networks, f"service {service.name}: undefined networks {service.networks - networks}"
        if service.spec.get("network_mode") != "none":
            assert service.networks, f"service {service.name} is on no network"
        deps = service.spec.get("depends_on", {})
        for dep, how in deps.items() if isinstance(deps, dict) else ((d, {}) for d in deps):
            assert dep in compose.services, f"service {service.name} depends on unknown service {dep}"
            if how.get("condition") == "service_completed_successfully":
                assert compose.services[dep].spec.get("restart") == "no", f"{dep} must be a one-shot"
            if how.get("condition") == "service_healthy":
                assert compose.services[dep].spec.get("healthcheck"), f"{dep} has no healthcheck"


@pytest.mark.timeout(60)
def test_compose_key_files_are_the_ones_provision_writes(compose: Compose, tmp_path: Path) -> None:
    (provision,) = [s for s in compose.services.values() if s.command == "keys"]
    out = PurePosixPath(str(provision.args.out))
    source, read_only = provision.mounts()[out]
    assert not read_only, "the provision service must be able to write its volume"
    plan = keys_cmd.plan(provision.args)
    fleet_models = {}
    for path in provision.args.config:
        fleet_models.update(dict(load_zone(path).vehicle_ids()))
    seen: set[str] = set()
    for service in compose.services.values():
        if service.command not in KEY_ROLES:
            continue
        assert provision.name in service.spec.get("depends_on", {}), f"{service.name} must wait for provisioning"
        key = PurePosixPath(str(service.args.key))
        assert service.mounts().get(key.parent, (None,))[0] == source, (
            f"service {service.name}: {key.parent} is not the provision service's volume {source!r}"
        )
        node_id = key.name.removesuffix(".key")
        assert plan.get(node_id) == KEY_ROLES[service.command], (
            f"service {service.name}: provision writes no {service.command} key {key.name} (plan: {plan})"
        )
        assert node_id not in seen, f"two services use the key of {node_id}"
        seen.add(node_id)
        if service.command == "vehicle":
            assert service.args.model == fleet_models[node_id], f"{service.name}: model differs from the fleet"
        if service.command == "base":
            assert service.args.min_members == len(fleet_models), "the base should wait for the whole fleet"
            assert plan.get(service.args.dummy_id) == "dummy"
    # The rest are for host-side tools (scripts/compose-check's observer), and the vehicles seal
    # their advice to them.
    host_side = set(plan) - seen
    assert {plan[node_id] for node_id in host_side} <= {"observer"}, f"keys provisioned for nobody: {host_side}"
    for service in compose.services.values():
        if service.command == "vehicle":
            assert set(service.args.advice_to or ()) == host_side, f"{service.name} seals its advice to {host_side}"

    # And the command really writes them: run it (into a temporary folder), twice.
    # The service's own arguments, with --out moved to the temporary folder.
    argv = provision.argv[1:]
    argv[argv.index("--out") + 1] = str(tmp_path / "keys")
    run = {"capture_output": True, "text": True, "timeout": 60, "cwd": REPO}
    first = subprocess.run(python_argv("nodes.launch.keys_cmd", *argv), **run)
    assert first.returncode == 0, first.stderr
    for node_id, role in plan.items():
        assert keyfiles.load(tmp_path / "keys" / f"{node_id}.key").role == role
    before = {p.name: p.read_bytes() for p in (tmp_path / "keys").iterdir()}
    again = subprocess.run(python_argv("nodes.launch.keys_cmd", *argv), **run)
    assert again.returncode == 0, again.stderr
    assert {p.name: p.read_bytes() for p in (tmp_path / "keys").iterdir()} == before, "a re-run must keep the keys"
    other = subprocess.run(python_argv("nodes.launch.keys_cmd", *argv, "--node", "extra:observer"), **run)
    assert other.returncode == 2 and "--force" in other.stderr


# ================================================================== zenoh configs


def tls_values(path: Path) -> dict[str, Any]:
    return {k: v for k, v in json.loads(zenoh.Config.from_file(str(path)).get_json("transport/link/tls")).items() if v}


@pytest.mark.timeout(60)
@pytest.mark.parametrize("path", [ROUTER_PLAIN, ROUTER_TLS, CLIENT_TLS, ROUTER_ACL], ids=lambda p: p.name)
def test_zenoh_config_loads(path: Path) -> None:
    config = zenoh.Config.from_file(str(path))
    mode = json.loads(config.get_json("mode"))
    assert mode == ("client" if path == CLIENT_TLS else "router")
    assert json.loads(config.get_json("scouting/multicast/enabled")) is False
    assert json.loads(config.get_json("scouting/gossip/enabled")) is False
    key = "connect/endpoints" if mode == "client" else "listen/endpoints"
    endpoints = json.loads(config.get_json(key))
    assert isinstance(endpoints, list) and endpoints, f"{path.name}: explicit {key}"
    for endpoint in endpoints:
        zconfig.validate_endpoint(endpoint, role="connect" if mode == "client" else "listen")
    # The nodes accept it as --zenoh-config.
    zconfig.build_config(zconfig.ZenohOptions(mode=mode, config_file=path))
    if path != ROUTER_PLAIN:
        assert json.loads(config.get_json("transport/link/protocols")) == ["tls"]
        assert {endpoint_host_port(e)[0] for e in endpoints} == {"tls"}
        # Every certificate path names a file make-tls-certs.sh writes (the tests and the README
        # move them with --cfg to the folder the script wrote).
        names = {Path(v).name for k, v in tls_values(path).items() if isinstance(v, str)}
        assert names <= SCRIPT_FILES | {"client.pem", "client.key"}, names
        assert tls_values(path).get("enable_mtls") is True


@pytest.mark.timeout(30)
def test_acl_config_restricts_round_control_to_the_base_station() -> None:
    acl = json.loads(zenoh.Config.from_file(str(ROUTER_ACL)).get_json("access_control"))
    assert acl["enabled"] is True and acl["default_permission"] == "deny"
    rules = {r["id"]: r for r in acl["rules"]}
    subjects = {s["id"]: s for s in acl["subjects"]}
    grants: dict[str, set[str]] = {}  # rule id -> subject ids
    for policy in acl["policies"]:
        for rule in policy["rules"]:
            assert rule in rules, f"policy names unknown rule {rule}"
            grants.setdefault(rule, set()).update(policy["subjects"])
        assert set(policy["subjects"]) <= set(subjects)
    assert all(r["permission"] == "allow" for r in rules.values()), "deny-by-default: allow rules only"

    def covering(key: str, message: str, flow: str) -> set[str]:
        """Subjects allowed to send ``message`` on ``key`` in ``flow``."""
        who: set[str] = set()
        for rule_id, rule in rules.items():
            flows = rule.get("flows") or ["ingress", "egress"]
            if (
                message in rule["messages"]
                and flow in flows
                and any(zenoh.KeyExpr(k).includes(zenoh.KeyExpr(key)) for k in rule["key_exprs"])
            ):
                who |= grants.get(rule_id, set())
        return who

    base_subjects = {sid for sid, s in subjects.items() if s.get("cert_common_names") == ["base"]}
    assert base_subjects, "a subject matching the base station's certificate (CN base)"
    for key in (topics.announce("zone-0"), topics.result("zone-0")):
        publishers = covering(key, "put", "ingress")
        assert base_subjects <= publishers
        assert all(subjects[s].get("cert_common_names") for s in publishers), f"{key}: a wildcard subject may put"
        assert "anyone" in covering(key, "declare_subscriber", "ingress")
    # Everything else the nodes use stays open to every authenticated node.
    for key in (topics.share("zone-0", "v1"), topics.aggregate("zone-0"), topics.advice("zone-0", "v1", "bridge"),
                topics.report("zone-0"), topics.graph("zone-0"), topics.positions("zone-0")):  # fmt: skip
        assert "anyone" in covering(key, "put", "ingress"), key
    assert "anyone" in covering(topics.member("zone-0", "v1"), "liveliness_token", "ingress")
    assert "anyone" in covering(topics.cert("zone-0", "v1"), "declare_queryable", "ingress")
    assert "anyone" in covering(topics.cert("zone-0", "v1"), "query", "ingress")
    # The check-in challenge: the base queries a member's queryable, which replies.
    for message in ("declare_queryable", "query", "reply"):
        assert "anyone" in covering(topics.checkin("zone-0", "v1"), message, "ingress"), message
    assert "anyone" in covering(f"{topics.zone_root('zone-0')}/**", "declare_subscriber", "ingress")


# ------------------------------------------------------------------ plain router and mesh


def zprobe(*args: str) -> list[str]:
    return python_argv(ZPROBE, *args)


@pytest.mark.timeout(90)
def test_plain_router_config_routes_a_message(procs: ProcSet) -> None:
    router = start_router(procs, "--zenoh-config", str(ROUTER_PLAIN))
    assert router.ready["listen"] == [router.endpoint]  # the flag wins over the file
    sub = procs.spawn(
        zprobe("sub", "mpccsas/z/report", "--token", "mpccsas/z/member/s", "--connect", router.endpoint), "sub"
    )
    sub.wait_ready(READY_S)
    pub = procs.spawn(
        zprobe("pub", "mpccsas/z/report=plain", "--wait-token", "mpccsas/z/member/*", "--connect", router.endpoint),
        "pub",
    )
    assert sub.wait_event("sample", EVENT_S)["payload"] == "plain"
    assert pub.wait(EXIT_S) == 0


@pytest.mark.timeout(120)
def test_two_meshed_routers_route_between_their_clients(procs: ProcSet) -> None:
    """The compose topology on one host: router-b connects to router-a; a client of each
    reaches a client of the other. router-b starts first: it retries until router-a is up."""
    port_a = free_port()
    endpoint_a = f"tcp/127.0.0.1:{port_a}"
    router_b = start_router(procs, "--zenoh-config", str(ROUTER_PLAIN), "--connect", endpoint_a)
    router_a = procs.spawn(
        python_argv("nodes.net.router", "--zenoh-config", str(ROUTER_PLAIN), "--listen", endpoint_a), "a"
    )
    router_a.wait_ready(READY_S)
    # Wait for the mesh link: a token held on router-b becomes visible on router-a. (A client
    # that declared before the link came up may have its token seen on the far side before its
    # subscription is: the routers exchange what they hold in no particular order.)
    holder = procs.spawn(zprobe("sub", "mpccsas/z/none", "--token", "mpccsas/z/member/mesh",
                                "--connect", router_b.endpoint), "mesh-holder")  # fmt: skip
    holder.wait_ready(READY_S)
    seen = procs.spawn(zprobe("pub", "mpccsas/z/none=x", "--wait-token", "mpccsas/z/member/mesh",
                              "--connect", endpoint_a), "mesh-check")  # fmt: skip
    assert seen.wait_event("token", 30.0)["key"] == "mpccsas/z/member/mesh"
    for here, there, name in ((endpoint_a, router_b.endpoint, "a-to-b"), (router_b.endpoint, endpoint_a, "b-to-a")):
        key, token = f"mpccsas/z/{name}", f"mpccsas/z/member/{name}"
        sub = procs.spawn(zprobe("sub", key, "--token", token, "--connect", there), f"sub-{name}")
        sub.wait_ready(READY_S)
        pub = procs.spawn(zprobe("pub", f"{key}={name}", "--wait-token", token, "--connect", here), f"pub-{name}")
        assert sub.wait_event("sample", EVENT_S) == {"event": "sample", "key": key, "payload": name, "size": len(name)}
        assert pub.wait(EXIT_S) == 0


# ------------------------------------------------------------------ TLS and ACL


def make_certs(folder: Path, *names: str) -> Path:
    if shutil.which("openssl") is None:
        pytest.skip("openssl is not installed: scripts/make-tls-certs.sh needs it")
    proc = subprocess.run(["bash", str(CERT_SCRIPT), str(folder), *names], capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr
    return folder


@pytest.fixture(scope="module")
def certs(tmp_path_factory: pytest.TempPathFactory) -> Path:
    folder = make_certs(tmp_path_factory.mktemp("tls") / "certs", *CERT_NAMES)
    assert {p.name for p in folder.iterdir()} == SCRIPT_FILES | {f"{n}.{x}" for n in CERT_NAMES for x in ("pem", "key")}
    assert all(oct(p.stat().st_mode & 0o777) == "0o600" for p in folder.glob("*.key"))
    return folder


def tls_flags(folder: Path, *, router: bool = False, cn: str | None = None) -> list[str]:
    """--cfg flags pointing a config's certificate paths at ``folder`` (same file names)."""
    files = {"root_ca_certificate": "ca.pem"}
    if router:
        files |= {"listen_certificate": "router.pem", "listen_private_key": "router.key",
                  "connect_certificate": "router.pem", "connect_private_key": "router.key"}  # fmt: skip
    if cn is not None:
        files |= {"connect_certificate": f"{cn}.pem", "connect_private_key": f"{cn}.key"}
    return [
        x
        for key, name in files.items()
        for x in ("--cfg", f"transport/link/tls/{key}:{json.dumps(str(folder / name))}")
    ]


def start_tls_router(procs: ProcSet, config: Path, certs: Path) -> Router:
    """A router from ``config`` on a free TLS port of 127.0.0.1 (retried if the port was taken)."""
    last: ProcError | None = None
    for attempt in range(3):
        endpoint = f"tls/127.0.0.1:{free_port()}"
        argv = python_argv(
            "nodes.net.router", "--zenoh-config", str(config), "--listen", endpoint, *tls_flags(certs, router=True)
        )
        proc = procs.spawn(argv, f"tls-router-{attempt}")
        try:
            return Router(endpoint, proc, proc.wait_ready(READY_S))
        except ProcError as exc:
            last = exc
            if proc.stop() != 3:
                raise
    assert last is not None
    raise last


def tls_client(router: Router, certs: Path, cn: str | None) -> list[str]:
    """Flags of a TLS client of ``router`` presenting ``cn``'s certificate."""
    return ["--zenoh-config", str(CLIENT_TLS), "--connect", router.endpoint, *tls_flags(certs, cn=cn)]


@pytest.mark.timeout(120)
def test_tls_router_and_client_configs_complete_a_mutual_tls_handshake(
    procs: ProcSet, certs: Path, tmp_path: Path
) -> None:
    router = start_tls_router(procs, ROUTER_TLS, certs)
    sub = procs.spawn(zprobe("sub", "mpccsas/z/report", "--token", "mpccsas/z/member/R005-1",
                             *tls_client(router, certs, "R005-1")), "sub")  # fmt: skip
    sub.wait_ready(READY_S)
    pub = procs.spawn(zprobe("pub", "mpccsas/z/report=over-tls", "--wait-token", "mpccsas/z/member/*",
                             *tls_client(router, certs, "R004-1")), "pub")  # fmt: skip
    assert sub.wait_event("sample", EVENT_S)["payload"] == "over-tls"
    assert pub.wait(EXIT_S) == 0

    # Refused: no client certificate; a certificate from another CA; plain TCP on the TLS port.
    rogue = make_certs(tmp_path / "rogue", "R004-1")  # a second CA, unknown to the router
    no_cert = [*tls_client(router, certs, None), "--cfg", "transport/link/tls/enable_mtls:false",
               "--cfg", "transport/link/tls/connect_certificate:null",
               "--cfg", "transport/link/tls/connect_private_key:null"]  # fmt: skip
    wrong_ca = [*tls_client(router, certs, None),
                "--cfg", f"transport/link/tls/connect_certificate:{json.dumps(str(rogue / 'R004-1.pem'))}",
                "--cfg", f"transport/link/tls/connect_private_key:{json.dumps(str(rogue / 'R004-1.key'))}"]  # fmt: skip
    plain = ["--connect", router.endpoint.replace("tls/", "tcp/", 1)]
    for name, flags in (("no-cert", no_cert), ("wrong-ca", wrong_ca), ("plain-tcp", plain)):
        refused = procs.spawn(zprobe("pub", "mpccsas/z/report=x", *flags), name)
        assert refused.wait(EXIT_S) == 3, f"{name}: expected 'cannot connect'\n{refused.stderr_tail()}"


def forge_and_publish(procs: ProcSet, router: Router, certs: Path) -> tuple[Proc, list[dict[str, Any]]]:
    """A subscriber (vehicle R005-1) on the zone's keys; then vehicle R004-1 puts a forged
    announce and result followed by a report (a key every node may use), all on one link.
    Returns the subscriber and the samples it got up to and including that report.

    One subscription for all three keys: samples from one link reach one subscriber in the
    order they were put (separate subscribers' callbacks may run in any order), so once the
    report is in, anything put before it that the router let through is in too."""
    zone = "zone-0"
    sub = procs.spawn(
        zprobe("sub", f"{topics.zone_root(zone)}/**", "--token", topics.member(zone, "R005-1"),
               *tls_client(router, certs, "R005-1")),
        "sub",
    )  # fmt: skip
    sub.wait_ready(READY_S)
    forger = procs.spawn(
        zprobe("pub", f"{topics.announce(zone)}=forged", f"{topics.result(zone)}=forged",
               f"{topics.report(zone)}=sentinel", "--wait-token", topics.member(zone),
               *tls_client(router, certs, "R004-1")),
        "forger",
    )  # fmt: skip
    samples = []
    while not samples or samples[-1]["payload"] != "sentinel":
        samples.append(sub.wait_event("sample", EVENT_S))
    assert forger.wait(EXIT_S) == 0  # its own session accepted the puts: the router dropped them
    return sub, samples


@pytest.mark.timeout(120)
def test_acl_router_lets_only_the_base_station_publish_announce_and_result(procs: ProcSet, certs: Path) -> None:
    router = start_tls_router(procs, ROUTER_ACL, certs)
    sub, samples = forge_and_publish(procs, router, certs)
    # Samples from one link arrive in order: the report came through, the forgeries did not.
    assert [s["key"] for s in samples] == [topics.report("zone-0")], samples
    base = procs.spawn(
        zprobe("pub", f"{topics.announce('zone-0')}=genuine", f"{topics.result('zone-0')}=genuine",
               "--wait-token", topics.member("zone-0"), *tls_client(router, certs, "base")),
        "base",
    )  # fmt: skip
    got = [sub.wait_event("sample", EVENT_S), sub.wait_event("sample", EVENT_S)]
    assert [(s["key"], s["payload"]) for s in got] == [
        (topics.announce("zone-0"), "genuine"),
        (topics.result("zone-0"), "genuine"),
    ]
    assert base.wait(EXIT_S) == 0


@pytest.mark.timeout(120)
def test_without_the_acl_the_same_forgery_gets_through(procs: ProcSet, certs: Path) -> None:
    """The control for the test above: the same clients on the TLS router without ACL."""
    router = start_tls_router(procs, ROUTER_TLS, certs)
    _sub, samples = forge_and_publish(procs, router, certs)
    assert [(s["key"], s["payload"]) for s in samples] == [
        (topics.announce("zone-0"), "forged"),
        (topics.result("zone-0"), "forged"),
        (topics.report("zone-0"), "sentinel"),
    ]


@pytest.mark.timeout(150)
def test_behind_the_member_acl_a_client_declares_only_its_own_member_token(
    procs: ProcSet, certs: Path, tmp_path: Path
) -> None:
    """nodes/net/acl.py binds member/<id> to the client whose certificate's CN is <id>: vehicle
    R004-1 declares R005-1's member token (the ghost member's first step) and its own; a watcher
    sees only its own. The control: on router-acl.json5 as shipped, the same squat is seen."""
    bound = tmp_path / "router-members.json5"
    bound.write_text(json.dumps(acl.router_config(ROUTER_ACL, ["R004-1", "R005-1"])))
    zone = "zone-0"
    for config, squat_seen in ((bound, False), (ROUTER_ACL, True)):
        router = start_tls_router(procs, config, certs)
        watch = procs.spawn(zprobe("watch", topics.member(zone), *tls_client(router, certs, "observer")), "watch")
        watch.wait_ready(READY_S)
        squat = procs.spawn(zprobe("sub", f"{topics.zone_root(zone)}/none", "--token", topics.member(zone, "R005-1"),
                                   *tls_client(router, certs, "R004-1")), "squatter")  # fmt: skip
        squat.wait_ready(READY_S)
        if squat_seen:
            assert watch.wait_event("alive", EVENT_S)["key"] == topics.member(zone, "R005-1")
        own = procs.spawn(zprobe("sub", f"{topics.zone_root(zone)}/none", "--token", topics.member(zone, "R004-1"),
                                 *tls_client(router, certs, "R004-1")), "owner")  # fmt: skip
        own.wait_ready(READY_S)
        # The squatter declared first (it was ready before the owner started): had the router
        # let its token through, the watcher would have seen it before the owner's.
        assert watch.wait_event("alive", EVENT_S)["key"] == topics.member(zone, "R004-1")
        for proc in (own, squat, watch, router.proc):
            proc.stop()


ZONE_TOML = """
[zone]
id = "zone-0"
period_s = 0.5
timeout_s = 5.0
[round]
m = 20
mask = "group"
[graph]
topology = "ring"
[policy]
min_members = 2
[[fleet]]
model = "R004"
count = 1
[[fleet]]
model = "R005"
count = 1
"""


@pytest.mark.timeout(240)
def test_real_rounds_complete_through_the_acl_router(procs: ProcSet, certs: Path, tmp_path: Path) -> None:
    """Base station, dummy and two vehicles, each with its own certificate (CN = node id),
    through the ACL router: every protocol message the nodes need is allowed."""
    config = tmp_path / "zone.toml"
    config.write_text(ZONE_TOML)
    keys = tmp_path / "keys"
    keys_cmd.provision(keys, keys_cmd.plan(keys_cmd_args(config)))
    router = start_tls_router(procs, ROUTER_ACL, certs)
    observer = procs.spawn(zprobe("sub", topics.advice("zone-0"), *tls_client(router, certs, "observer")),
                           "observer")  # fmt: skip
    observer.wait_ready(READY_S)

    def node(kind: str, node_id: str, *extra: str) -> Proc:
        argv = python_argv("nodes.cli", kind, "--key", str(keys / f"{node_id}.key"), *extra,
                           *tls_client(router, certs, node_id))  # fmt: skip
        return procs.spawn(argv, node_id)

    node("dummy", "dummy").wait_ready(NODE_READY_S)
    node("base", "base", "--config", str(config), "--min-members", "2").wait_ready(NODE_READY_S)
    # The advice is sealed to a driver; the base station's certificate is served here, so the
    # vehicles seal it to the base (the observer only sees the sealed frames cross the ACL).
    vehicles = [
        node("vehicle", "R004-1", "--model", "R004", "--config", str(config), "--advice-to", "base"),
        node("vehicle", "R005-1", "--model", "R005", "--config", str(config), "--advice-to", "base"),
    ]
    for vehicle in vehicles:
        vehicle.wait_ready(NODE_READY_S)
    advised: set[str] = set()
    while advised != {"R004-1", "R005-1"}:
        advised.add(observer.wait_event("sample", 60.0)["key"].split("/")[-2])


def keys_cmd_args(config: Path) -> argparse.Namespace:
    parser = argparse.ArgumentParser()
    keys_cmd.add_arguments(parser)
    return parser.parse_args(["--out", "unused", "--config", str(config)])


# ================================================================== two hosts: network namespaces


@dataclass
class NetnsPair:
    router_ns: str
    client_ns: str
    router_ip: str
    client_ip: str

    def exec(self, ns: str, argv: list[str]) -> list[str]:
        return ["ip", "netns", "exec", ns, *argv]


@pytest.fixture
def netns_pair(procs: ProcSet) -> Iterator[NetnsPair]:
    """Two network namespaces joined by a veth pair (a private /30 that exists only between
    them). Removed at teardown, after every process started in them is stopped."""
    with netns_lab(procs, "mpx") as lab:
        pair = NetnsPair(lab.add("r"), lab.add("c"), "10.251.7.1", "10.251.7.2")
        lab.link(pair.router_ns, pair.router_ip, pair.client_ns, pair.client_ip)
        yield pair


@pytest.mark.timeout(120)
def test_router_and_client_on_two_hosts(procs: ProcSet, netns_pair: NetnsPair) -> None:
    """The router in one namespace, a subscriber in the other: a message crosses the veth link.
    The client namespace has no route anywhere else, so it can only be through that link."""
    endpoint = f"tcp/{netns_pair.router_ip}:7447"
    router = procs.spawn(
        netns_pair.exec(netns_pair.router_ns, python_argv("nodes.net.router", "--zenoh-config", str(ROUTER_PLAIN),
                                                          "--listen", endpoint)),
        "ns-router",
    )  # fmt: skip
    assert router.wait_ready(READY_S)["listen"] == [endpoint]
    sub = procs.spawn(
        netns_pair.exec(netns_pair.client_ns, zprobe("sub", "mpccsas/z/report", "--token", "mpccsas/z/member/far",
                                                     "--connect", endpoint)),
        "ns-sub",
    )  # fmt: skip
    sub.wait_ready(READY_S)
    pub = procs.spawn(
        netns_pair.exec(netns_pair.router_ns, zprobe("pub", "mpccsas/z/report=across", "--wait-token",
                                                     "mpccsas/z/member/*", "--connect", endpoint)),
        "ns-pub",
    )  # fmt: skip
    assert sub.wait_event("sample", EVENT_S)["payload"] == "across"
    assert pub.wait(EXIT_S) == 0
