"""`mpccsas dpcsas-vehicle`: one car's node in the DP-CSAS baseline (Liu et al. 2015).

It holds its private cost model and its own speed s_i, hears the speeds of the vehicles given
by ``--hears``, and runs :class:`mpccsas.dpcsas_machines.DpVehicleMachine`: each iteration it
puts its speed (``dpcsas/speed/<id>``) and its derivative (``dpcsas/deriv/<id>``), then waits
for the base's sum and its neighbours' speeds. No cryptography (the baseline as the paper has
it); frames that do not fit are counted by reason and dropped.
"""

from __future__ import annotations

import argparse
from pathlib import Path

from mpccsas import dpcsas_wire as wire
from mpccsas.dpcsas_machines import Discarded, DpVehicleMachine, Judge, Output
from mpccsas.errors import ConfigError, CostModelError, RemoteProtocolError
from nodes.net import dpcsas_topics, lifecycle, zconfig
from nodes.net.keys import load
from nodes.net.runtime import Item, NodeRuntime, run_loop
from nodes.roles import dpcsas_frames
from nodes.roles.models import resolve_model

MAX_WAIT_S = 1.0
"""Longest the loop blocks: a stop signal taken by one of zenoh's threads is acted on when the
main thread wakes."""


def add_arguments(parser: argparse.ArgumentParser) -> None:
    zconfig.add_zenoh_arguments(parser, listen=False, default_connect=[zconfig.DEFAULT_ROUTER_ENDPOINT])
    parser.add_argument("--zone", default="zone-0", help="zone id (default zone-0)")
    parser.add_argument("--key", type=Path, required=True, help="this node's key file (its id; nothing is signed)")
    parser.add_argument("--log-level", default="INFO", help="log level of this node (default INFO)")
    parser.add_argument("--model", required=True, help="cost model with a derivative (e.g. R011)")
    parser.add_argument("--hears", action="append", default=[], metavar="ID",
                        help="a vehicle whose speed this one hears (its row of P; repeatable)")  # fmt: skip
    parser.add_argument("--s0", type=float, required=True, help="initial speed s_i(0), km/h")
    parser.add_argument("--lo", type=float, default=5.0, help="lowest speed, km/h (default 5)")
    parser.add_argument("--hi", type=float, default=140.0, help="highest speed, km/h (default 140)")
    parser.add_argument("--target-kmh", type=float, default=None,
                        help="the judge's optimum (the launcher's): flag each derivative whose speed is within "
                        "--band-kmh of it; without it the base stops only at its caps")  # fmt: skip
    parser.add_argument("--band-kmh", type=float, default=0.5, help="the judge's band (default 0.5)")


class DpVehicleNode:
    """Feeds the frames of the base and of the heard vehicles to the machine; puts its outputs."""

    def __init__(self, rt: NodeRuntime, machine: DpVehicleMachine) -> None:
        self.rt = rt
        self.machine = machine
        zone, me = rt.zone, machine.me
        self._speed_key, self._deriv_key = dpcsas_topics.speed(zone, me), dpcsas_topics.deriv(zone, me)
        self._final_key = dpcsas_topics.final(zone, me)

    def on_item(self, item: Item) -> None:
        if item.tag == "dp_speed":
            message = dpcsas_frames.decode(self.rt, item, (wire.DpSpeed,), keyed=True)
        else:
            message = dpcsas_frames.decode(self.rt, item, (wire.DpStart, wire.DpGrad, wire.DpStop), keyed=False)
        if message is None:
            return
        try:
            outputs = self.machine.handle(message)
        except RemoteProtocolError as exc:
            self.rt.count(exc.reason, str(exc), item.payload)
            return
        self.emit(outputs)

    def emit(self, outputs: list[Output]) -> None:
        for o in outputs:
            if isinstance(o, Discarded):
                self.rt.counters.add(o.reason, o.count)
            elif isinstance(o, wire.DpSpeed):
                self.rt.publish(self._speed_key, wire.encode(o))
            elif isinstance(o, wire.DpDeriv):
                self.rt.publish(self._deriv_key, wire.encode(o))
            elif isinstance(o, wire.DpFinal):
                self.rt.publish(self._final_key, wire.encode(o))
                self.rt.log.info("run %d: stopped after %d iterations at %.3f km/h", o.run, o.k, o.speed)


def run(args: argparse.Namespace) -> int:
    log = lifecycle.setup_logging(args.log_level, node="dpcsas-vehicle")
    lifecycle.install_signal_handlers()

    def body() -> int:
        keys = load(args.key)
        if keys.role != "vehicle":
            raise ConfigError(f"--key: {args.key} is a {keys.role} key, not a vehicle key")
        me = keys.identity.node_id
        judge = Judge(args.target_kmh, args.band_kmh) if args.target_kmh is not None else None
        try:
            machine = DpVehicleMachine(
                me, resolve_model(args.model), args.hears, s0=args.s0, lo=args.lo, hi=args.hi, judge=judge
            )
        except CostModelError as exc:
            raise ConfigError(f"--model: {exc}") from exc
        config = zconfig.build_config(zconfig.options_from_args(args, mode="client"))
        with lifecycle.open_session(config) as session:
            rt = NodeRuntime(session, args.zone, keys, log)
            node = DpVehicleNode(rt, machine)
            rt.subscribe(dpcsas_topics.base(args.zone), "dp_base", kind=dpcsas_frames.LIMIT_KIND)
            for j in machine.hears:
                rt.subscribe(dpcsas_topics.speed(args.zone, j), "dp_speed", kind=dpcsas_frames.LIMIT_KIND)
            _token = dpcsas_frames.declare_member(rt)  # held for the life of the loop
            lifecycle.ready("dpcsas-vehicle", id=me, zone=args.zone, hears=list(machine.hears))
            run_loop(rt, node.on_item, lambda: MAX_WAIT_S)
        return 0

    return lifecycle.run_node(body, log=log)
