"""`mpccsas dpcsas-base`: the base station of the DP-CSAS baseline.

Once every ``--member`` holds its DP-CSAS token it runs one DP-CSAS run per ``--mu``, in order,
with :class:`mpccsas.dpcsas_machines.DpBaseMachine`: it broadcasts the start, sums the N
derivatives of each iteration and broadcasts the sum, and ends each run with a stop (also put
on ``dpcsas/report`` for the launcher). Then it idles until stopped. Frames that do not fit
are counted by reason and dropped.
"""

from __future__ import annotations

import argparse
import math
import time
from pathlib import Path

from mpccsas import dpcsas_wire as wire
from mpccsas.dpcsas_machines import DpBaseMachine
from mpccsas.errors import ConfigError, RemoteProtocolError
from nodes.net import dpcsas_topics, lifecycle, topics, zconfig
from nodes.net.keys import load
from nodes.net.runtime import Item, NodeRuntime, run_loop
from nodes.roles import dpcsas_frames

MAX_WAIT_S = 1.0


def add_arguments(parser: argparse.ArgumentParser) -> None:
    zconfig.add_zenoh_arguments(parser, listen=False, default_connect=[zconfig.DEFAULT_ROUTER_ENDPOINT])
    parser.add_argument("--zone", default="zone-0", help="zone id (default zone-0)")
    parser.add_argument("--key", type=Path, required=True, help="this node's key file (its id; nothing is signed)")
    parser.add_argument("--log-level", default="INFO", help="log level of this node (default INFO)")
    parser.add_argument("--member", action="append", required=True, metavar="ID",
                        help="a vehicle of the run (repeatable; the derivatives are summed in this order)")  # fmt: skip
    parser.add_argument("--mu", action="append", type=float, required=True,
                        help="step size of a run (repeatable: one run per value, in order)")  # fmt: skip
    parser.add_argument("--max-iter", type=int, default=100_000, help="iteration cap per run (default 100000)")
    parser.add_argument("--max-wall", type=float, default=600.0, help="wall-time cap per run, s (default 600)")
    parser.add_argument("--stall", type=float, default=10.0,
                        help="stop a run whose iteration waits this long for a derivative, s (default 10)")  # fmt: skip


class DpBaseNode:
    """Starts the runs once the members are present; routes derivatives to the machine."""

    def __init__(self, rt: NodeRuntime, machine: DpBaseMachine, mus: list[float]) -> None:
        self.rt = rt
        self.machine = machine
        self.mus = list(mus)
        self.present: set[str] = set()
        self._last_run = 0
        self._key, self._report = dpcsas_topics.base(rt.zone), dpcsas_topics.report(rt.zone)

    def on_item(self, item: Item) -> None:
        if item.tag == "member":
            node = topics.last_chunk(item.key)
            (self.present.discard if item.kind == "delete" else self.present.add)(node)
            self._maybe_start()
            return
        message = dpcsas_frames.decode(self.rt, item, (wire.DpDeriv,), keyed=True)
        if message is None:
            return
        try:
            self.emit(self.machine.handle(message, time.monotonic()))
        except RemoteProtocolError as exc:
            self.rt.count(exc.reason, str(exc), item.payload)

    def _maybe_start(self) -> None:
        if self.machine.running or not self.mus or not self.present.issuperset(self.machine.members):
            return
        # Run ids from the clock (ms): a restarted base's runs are newer than the last one seen.
        run = max(self._last_run + 1, int(time.time() * 1e3))
        self._last_run = run
        self.emit(self.machine.start(run, self.mus.pop(0), time.monotonic()))

    def emit(self, outputs: list[wire.DpMessage]) -> None:
        for o in outputs:
            data = wire.encode(o)
            self.rt.publish(self._key, data)
            if isinstance(o, wire.DpStop):
                self.rt.publish(self._report, data)
                self.rt.log.info("run %d stopped after %d iterations (%s) in %.3f s", o.run, o.k, o.reason, o.wall_s)
                self._maybe_start()

    def on_tick(self) -> float:
        now = time.monotonic()
        self.emit(self.machine.tick(now))
        deadline = self.machine.deadline()
        return MAX_WAIT_S if deadline is None else min(max(deadline - now, 0.0) + 1e-3, MAX_WAIT_S)


def run(args: argparse.Namespace) -> int:
    log = lifecycle.setup_logging(args.log_level, node="dpcsas-base")
    lifecycle.install_signal_handlers()

    def body() -> int:
        keys = load(args.key)
        if keys.role != "base":
            raise ConfigError(f"--key: {args.key} is a {keys.role} key, not a base key")
        if any(not (math.isfinite(mu) and mu > 0) for mu in args.mu):
            raise ConfigError(f"--mu: every step size must be > 0, got {args.mu}")
        machine = DpBaseMachine(args.member, max_iter=args.max_iter, max_wall_s=args.max_wall, stall_s=args.stall)
        config = zconfig.build_config(zconfig.options_from_args(args, mode="client"))
        with lifecycle.open_session(config) as session:
            rt = NodeRuntime(session, args.zone, keys, log)
            node = DpBaseNode(rt, machine, args.mu)
            rt.subscribe(dpcsas_topics.deriv(args.zone), "dp_deriv", kind=dpcsas_frames.LIMIT_KIND)
            _watch = dpcsas_frames.watch_members(rt)  # held for the life of the loop
            lifecycle.ready("dpcsas-base", id=keys.identity.node_id, zone=args.zone, members=len(machine.members))
            run_loop(rt, node.on_item, node.on_tick)
        return 0

    return lifecycle.run_node(body, log=log)
