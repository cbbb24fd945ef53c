"""Recovery from faults, measured on real processes: the router restarted, the base station
restarted, one vehicle cut off by the network (``mpccsas bench`` section ``faults``; the
integration tests in tests/integration/test_faults.py run the same driver and check more).

``python -m nodes.bench.faults drive --scenario S ...`` is the driver, a child of whoever
measures (it opens zenoh sessions; the caller need not). It starts its own router (so it can
SIGKILL it and start it again on the same endpoint), a :class:`nodes.launch.fleet.Fleet` with
transcripts, and an :class:`nodes.roles.observer.Observer` that also watches the member tokens.
It waits for ``--before`` ok rounds, injects the fault just after an announce (so a round is
most likely in flight), waits for ``--after`` ok rounds with the expected members, and prints
``EVENT`` lines: every child it spawned (pid = process group), every finished round, the fault's
timeline (wall-clock times, comparable with the base station's ``t_announce``/``t_end``), and how
every child ended.

Scenarios:

- ``router``: SIGKILL the router, keep it away ``--down-s``, start it again on the same
  endpoint (``t_fault``, ``t_ready`` = its READY line).
- ``base``: SIGKILL the base station, start it again with the same key and arguments.
- ``partition``: one vehicle (``--cut``) runs in the network namespace ``--netns`` and reaches
  the router over a veth pair (``--netns-router-ip`` is the router's end, ``--host-veth`` the
  root namespace's device) with a ``--lease-ms`` link lease; the driver sets ``--host-veth``
  down (``t_fault``) and the vehicle's process keeps running, silent, until the end.

Whoever starts the driver creates and removes the namespace (:func:`netns_setup`,
:func:`netns_cleanup`); the driver only cuts the link. :func:`measure` runs all three and
returns bench.json's ``faults`` section.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import shutil
import subprocess
import sys
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

from nodes.launch.procs import ProcError, free_port, python_argv, spawn
from nodes.net.lifecycle import EVENT_PREFIX

if TYPE_CHECKING:
    from nodes.launch.fleet import Fleet
    from nodes.launch.procs import Proc
    from nodes.roles.observer import Observer

MODULE = "nodes.bench.faults"
SCENARIOS = ("router", "base", "partition")
ROUTER_READY_S = 30.0
ROUTER_START_ATTEMPTS = 3
ROUTER_DOWN_S = 6.0
"""How long the router stays away in :func:`measure`: long enough for zenoh's default reconnect
back-off (one try every 4 s) to show, which nodes/net/zconfig.py's client retry schedule removes."""
LEASE_MS = 2000
CUT = "R018-1"
"""The vehicle cut off: without it case 1's optimum moves (69.09 -> 67.73 km/h)."""
DRIVER_TIMEOUT_S = 150.0


def driver_argv(config: Path, out: Path, scenario: str, *extra: str) -> list[str]:
    """argv of a fault driver child (see :func:`_parser` for the options)."""
    return python_argv(MODULE, "drive", "--config", str(config), "--out", str(out), "--scenario", scenario, *extra)


# ------------------------------------------------------------------------------- namespaces


def _ip(*args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run(["ip", *args], capture_output=True, text=True, timeout=30.0, check=False)


def netns_unavailable() -> str | None:
    """Why network namespaces cannot be used here (None: they may; :func:`netns_setup` tells)."""
    if os.geteuid() != 0:
        return f"network namespaces need root (ip netns add); running as uid {os.geteuid()}"
    if shutil.which("ip") is None:
        return "no `ip` command (iproute2) on this machine"
    return None


def netns_setup(ns: str, host_veth: str, ns_veth: str, host_ip: str, ns_ip: str) -> str | None:
    """Create namespace ``ns`` and a veth pair (``host_veth`` here at ``host_ip``/30, ``ns_veth``
    in ``ns`` at ``ns_ip``/30), both up; returns why not (None: done). Undo with
    :func:`netns_cleanup` in every case, also after a failure half-way."""
    steps = [
        ("netns", "add", ns),
        ("link", "add", host_veth, "type", "veth", "peer", "name", ns_veth),
        ("link", "set", ns_veth, "netns", ns),
        ("addr", "add", f"{host_ip}/30", "dev", host_veth),
        ("link", "set", host_veth, "up"),
        ("-n", ns, "addr", "add", f"{ns_ip}/30", "dev", ns_veth),
        ("-n", ns, "link", "set", ns_veth, "up"),
        ("-n", ns, "link", "set", "lo", "up"),
    ]
    for step in steps:
        done = _ip(*step)
        if done.returncode != 0:
            return f"`ip {' '.join(step)}` failed: {done.stderr.strip() or done.returncode}"
    return None


def netns_cleanup(ns: str, host_veth: str) -> None:
    """Remove the namespace (its veth end goes with it, and with it the pair) and, should it
    remain, the root namespace's end. Never raises: this runs in teardowns."""
    with contextlib.suppress(OSError, subprocess.SubprocessError):
        _ip("netns", "del", ns)
    with contextlib.suppress(OSError, subprocess.SubprocessError):
        if _ip("link", "show", host_veth).returncode == 0:
            _ip("link", "del", host_veth)


def netns_names(tag: int) -> tuple[str, str, str, str, str]:
    """(namespace, root-side veth, namespace-side veth, root-side ip, namespace-side ip) for a
    run tagged ``tag`` (e.g. a pid): names within 15 characters, a /30 of 10.213.0.0/16."""
    subnet = 16 + tag % 200
    return (
        f"mpf{tag % 100_000}",
        f"mpfh{tag % 100_000}",
        f"mpfv{tag % 100_000}",
        f"10.213.{subnet}.1",
        f"10.213.{subnet}.2",
    )


def netns_exists(ns: str) -> bool:
    return ns in _ip("netns", "list").stdout.split()


def link_exists(dev: str) -> bool:
    return _ip("link", "show", dev).returncode == 0


# ------------------------------------------------------------------------------- measuring


def child_events(proc: Proc, event: str | None = None) -> list[dict[str, Any]]:
    """The ``EVENT`` records a driver printed so far, optionally only those of one kind."""
    out = []
    for line in proc.stdout_lines():
        if line.startswith(EVENT_PREFIX):
            record = json.loads(line[len(EVENT_PREFIX) :])
            if event is None or record.get("event") == event:
                out.append(record)
    return out


def _run_driver(config: Path, out: Path, scenario: str, *extra: str) -> dict[str, Any]:
    """Run one driver to its end; its fault timeline (RuntimeError if it failed)."""
    proc = spawn(driver_argv(config, out, scenario, "--timeout", str(DRIVER_TIMEOUT_S), *extra), f"faults-{scenario}",
                 stderr_path=out.parent / f"faults-{scenario}.log")  # fmt: skip
    try:
        code = proc.wait(DRIVER_TIMEOUT_S + 60.0)
    finally:
        proc.stop()
        for child in child_events(proc, "spawned"):  # a driver killed half-way leaves its children
            with contextlib.suppress(ProcessLookupError, PermissionError):
                os.killpg(child["pid"], 9)
    done = child_events(proc, "done")
    if code != 0 or not done:
        raise RuntimeError(f"fault driver {scenario} exited {code}: {child_events(proc, 'error')}")
    timeline: dict[str, Any] = done[0]["timeline"]
    return timeline


def measure(config: Path, workdir: Path) -> dict[str, Any]:
    """bench.json's ``faults``: seconds from the router's (base station's) READY after its
    restart to the end of the first ok round announced after it, and from cutting a vehicle's
    link to the announce of the first ok round without it (None, with ``partition_skipped``,
    where namespaces are unavailable). Raises RuntimeError or ProcError if a driver fails."""
    section: dict[str, Any] = {"config": str(config), "router_down_s": ROUTER_DOWN_S, "lease_ms": LEASE_MS}
    router = _run_driver(config, workdir / "router", "router", "--down-s", str(ROUTER_DOWN_S))
    section["router_restart_s"] = router["first_ok"]["t_end"] - router["t_ready"]
    base = _run_driver(config, workdir / "base", "base")
    section["base_restart_s"] = base["first_ok"]["t_end"] - base["t_ready"]
    section["base_restart_from_kill_s"] = base["first_ok"]["t_end"] - base["t_fault"]
    section["partition_excluded_s"] = None
    why = netns_unavailable()
    if why is None:
        ns, host_veth, ns_veth, host_ip, ns_ip = netns_names(os.getpid())
        try:
            why = netns_setup(ns, host_veth, ns_veth, host_ip, ns_ip)
            if why is None:
                cut = _run_driver(config, workdir / "partition", "partition", "--netns", ns, "--netns-router-ip",
                                  host_ip, "--host-veth", host_veth, "--lease-ms", str(LEASE_MS))  # fmt: skip
                section["partition_excluded_s"] = cut["first_ok"]["t_announce"] - cut["t_fault"]
                gone = cut.get("t_token_gone")
                section["partition_token_gone_s"] = None if gone is None else gone - cut["t_fault"]
        finally:
            netns_cleanup(ns, host_veth)
    if why is not None:
        section["partition_skipped"] = why
    return section


# ------------------------------------------------------------------------------- driver (child)
def _emit(event: str, **fields: Any) -> None:
    sys.stdout.write(EVENT_PREFIX + json.dumps({"event": event, **fields}, sort_keys=True) + "\n")
    sys.stdout.flush()


class _Router:
    """The driver's own router child, started again on the same endpoints after a kill."""

    def __init__(self, logs: Path, hosts: Sequence[str]) -> None:
        self.logs = logs
        self.hosts = list(hosts)
        self.port = 0
        self.starts = 0
        self.proc: Proc | None = None

    @property
    def endpoints(self) -> list[str]:
        return [f"tcp/{host}:{self.port}" for host in self.hosts]

    def start(self, *, same_port: bool = False) -> float:
        """Start the router and wait for READY; returns the wall time READY was read. A fresh
        port is tried again if the one picked was taken meanwhile (exit 3), unless ``same_port``
        (a restart must come back where its clients look for it)."""
        for _ in range(ROUTER_START_ATTEMPTS):
            if not same_port:
                self.port = free_port()
            self.starts += 1
            argv = python_argv("nodes.net.router", *[a for ep in self.endpoints for a in ("--listen", ep)])
            self.proc = spawn(argv, f"router-{self.starts}", stderr_path=self.logs / f"router-{self.starts}.log")
            _emit("spawned", name=f"router-{self.starts}", pid=self.proc.pid)
            try:
                self.proc.wait_ready(ROUTER_READY_S)
                return time.time()
            except ProcError:
                if self.proc.stop() != 3:
                    raise
        raise RuntimeError(f"the router did not start on {self.endpoints}")

    def kill(self) -> None:
        assert self.proc is not None
        self.proc.kill()
        self.proc.wait(10.0)

    def stop(self) -> None:
        if self.proc is not None:
            self.proc.stop(timeout=5.0)


class _Tracker:
    """Finished rounds (fleet.json records, printed as they end) and member-token changes."""

    def __init__(self, fleet: Fleet, observer: Observer, deadline: float) -> None:
        self.fleet = fleet
        self.observer = observer
        self.deadline = deadline
        self.done: dict[int, dict[str, Any]] = {}
        self.tokens: list[tuple[float, str, str]] = []  # (wall time, id, "put"|"delete")

    def pump(self) -> None:
        from nodes.launch.fleet import record_finished
        from nodes.net import topics

        item = self.observer.rt.next_item(0.05)
        while item is not None:
            if item.tag == "member":
                self.tokens.append((item.t_wall, topics.last_chunk(item.key), item.kind))
            else:
                self.observer.handle(item)
            item = self.observer.rt.next_item(0.0)
        for record in record_finished(self.fleet, self.observer, self.done):
            _emit("round", **record)

    def wait_for(self, condition: Callable[[], bool], what: str) -> None:
        while not condition():
            if time.monotonic() > self.deadline:
                raise TimeoutError(f"timed out waiting for {what}")
            self.pump()

    def pump_for(self, seconds: float) -> None:
        """Keep observing for ``seconds`` (the length of an outage the driver imposes)."""
        until = time.monotonic() + seconds
        while time.monotonic() < until:  # poll: observe until the outage is over
            self.pump()

    def wait_for_announce(self) -> None:
        """Until a round is announced that has not ended yet (sniffed announces)."""

        def in_flight() -> bool:
            return any(v.report is None and v.messages["control"] for v in self.observer.rounds.values())

        self.wait_for(in_flight, "an announce")

    def ok_since(self, t_wall: float, members: list[str] | None = None) -> list[dict[str, Any]]:
        """Ok rounds announced at or after ``t_wall`` (with exactly ``members``, if given)."""
        return [
            rec for _, rec in sorted(self.done.items())
            if rec["status"] == "ok" and rec["t_announce"] >= t_wall and (members is None or rec["members"] == members)
        ]  # fmt: skip

    def final(self) -> dict[str, Any]:
        return {
            str(r): {"status": v.report["status"] if v.report else None, "members": v.members,
                     "adopted": {m: a["speed"] for m, a in v.advice.items()}}
            for r, v in sorted(self.observer.rounds.items())
        }  # fmt: skip


def _netns_argv(argv: list[str], ns: str, endpoint: str, lease_ms: int) -> list[str]:
    """A node's command run inside namespace ``ns``, connecting to ``endpoint`` with the lease."""
    rewired: list[str] = []
    skip = False
    for i, arg in enumerate(argv):
        if skip:
            skip = False
            continue
        if arg == "--connect" and i + 1 < len(argv):
            skip = True
            continue
        rewired.append(arg)
    return ["ip", "netns", "exec", ns, sys.executable, "-m", "nodes.cli", *rewired, "--connect", endpoint,
            "--lease-ms", str(lease_ms)]  # fmt: skip


def _drive(args: argparse.Namespace) -> int:
    # Imported here: tests import this module for its helpers, and their process needs no zenoh.
    from nodes.launch import fleet as fleet_mod
    from nodes.net import lifecycle, zconfig
    from nodes.net.runtime import NodeRuntime
    from nodes.net.zone_config import load as load_zone
    from nodes.roles.observer import Observer

    netns = args.scenario == "partition"

    class FaultFleet(fleet_mod.Fleet):
        """Reports every child it spawns; the ``--cut`` vehicle runs in the namespace."""

        def _spawn(self, name: str, argv: list[str], log: str | None = None) -> Proc:
            if netns and name == args.cut:
                endpoint = f"tcp/{args.netns_router_ip}:{router.port}"
                command = _netns_argv(argv, args.netns, endpoint, args.lease_ms)
                proc = spawn(command, name, self.env, stderr_path=self.logs / f"{log or name}.log")
                self.procs[name], self.argvs[name] = proc, argv
            else:
                proc = super()._spawn(name, argv, log)
            _emit("spawned", name=name, pid=proc.pid)
            return proc

    log = lifecycle.setup_logging("INFO", node="faults-driver")
    zone = load_zone(args.config)
    vehicles = zone.vehicle_ids()
    ids = sorted(v for v, _ in vehicles)
    (args.out / "logs").mkdir(parents=True, exist_ok=True)
    router = _Router(args.out / "logs", ["127.0.0.1", *([args.netns_router_ip] if netns else [])])
    lifecycle.install_signal_handlers()
    fleet: FaultFleet | None = None
    try:
        router.start()
        loopback = router.endpoints[:1]
        fleet = FaultFleet(zone, args.config, loopback, args.out, args.period, "INFO", transcripts=True)
        with lifecycle.open_session(zconfig.build_config(zconfig.client_options(loopback))) as session:
            rt = NodeRuntime(session, zone.zone, fleet.observer_keys(), log)
            # Sniffing, to fault just after an announce (a round in flight).
            observer = Observer(rt, fleet_mod.BASE_ID, sniff=True)
            rt.watch_members()
            fleet.start_services(min_members=len(vehicles))
            fleet.start_vehicles(vehicles)
            lifecycle.ready("faults-driver", vehicles=ids, endpoints=router.endpoints)
            track = _Tracker(fleet, observer, time.monotonic() + args.timeout)
            track.wait_for(lambda: len(track.ok_since(0.0, ids)) >= args.before, f"{args.before} ok rounds")
            track.wait_for_announce()
            timeline: dict[str, Any] = {"scenario": args.scenario}
            timeline["t_fault"] = time.time()
            if args.scenario == "router":
                router.kill()
                # The outage itself (a fault parameter, not a wait for anything): keep observing.
                track.pump_for(args.down_s)
                timeline["t_ready"] = router.start(same_port=True)
                want = ids
            elif args.scenario == "base":
                fleet.restart(fleet_mod.BASE_ID)
                timeline["t_ready"] = time.time()
                want = ids
            else:
                cut = subprocess.run(["ip", "link", "set", args.host_veth, "down"], capture_output=True, text=True,
                                     timeout=30.0, check=False)  # fmt: skip
                if cut.returncode != 0:
                    raise RuntimeError(f"cannot cut {args.host_veth}: {cut.stderr.strip()}")
                want = [v for v in ids if v != args.cut]
            _emit("fault", **timeline)
            since = timeline.get("t_ready", timeline["t_fault"])
            track.wait_for(lambda: len(track.ok_since(since, want)) >= args.after, f"{args.after} ok rounds after")
            first = track.ok_since(since, want)[0]
            timeline["first_ok"] = {"round": first["round"], "t_announce": first["t_announce"], "t_end": first["t_end"]}
            if netns:
                gone = [t for t, v, kind in track.tokens if v == args.cut and kind == "delete" and t >= since]
                timeline["t_token_gone"] = gone[0] if gone else None
                timeline["cut_alive"] = fleet.procs[args.cut].returncode is None
            _emit("done", timeline=timeline, observer_rejected=dict(observer.rejected), final=track.final())
    except TimeoutError as exc:
        _emit("error", reason=str(exc))
        return 1
    finally:
        if fleet is not None:
            fleet.stop()
            _emit("stopped", procs={p.name: {"code": p.returncode, "alive": p.group_alive()}
                                    for p in fleet.procs.values()})  # fmt: skip
        router.stop()
    return 0


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog=f"python -m {MODULE} drive")
    p.add_argument("--config", type=Path, required=True)
    p.add_argument("--out", type=Path, required=True)
    p.add_argument("--scenario", choices=SCENARIOS, required=True)
    p.add_argument("--period", type=float, default=0.1)
    p.add_argument("--before", type=int, default=3, help="ok rounds before the fault")
    p.add_argument("--after", type=int, default=3, help="ok rounds after it")
    p.add_argument("--timeout", type=float, default=120.0, help="give up (exit 1) after this many seconds")
    p.add_argument("--down-s", type=float, default=0.0, help="router: how long it stays down before it restarts")
    p.add_argument("--cut", default="R018-1", help="partition: the vehicle in the namespace")
    p.add_argument("--netns", help="partition: the namespace it runs in")
    p.add_argument("--netns-router-ip", help="partition: the router's address on the veth")
    p.add_argument("--host-veth", help="partition: the veth end in the root namespace, set down to cut")
    p.add_argument("--lease-ms", type=int, default=2000, help="partition: the cut vehicle's link lease")
    return p


def main(argv: Sequence[str] | None = None) -> int:
    from nodes.net.lifecycle import run_node, setup_logging

    args = list(sys.argv[1:] if argv is None else argv)
    if not args or args[0] != "drive":
        print(f"usage: python -m {MODULE} drive ...", file=sys.stderr)
        return 2
    parsed = _parser().parse_args(args[1:])
    if parsed.scenario == "partition" and not (parsed.netns and parsed.netns_router_ip and parsed.host_veth):
        print("partition needs --netns, --netns-router-ip and --host-veth", file=sys.stderr)
        return 2
    log = setup_logging("INFO", node="faults-driver")
    return run_node(lambda: _drive(parsed), log=log)


if __name__ == "__main__":
    sys.exit(main())
