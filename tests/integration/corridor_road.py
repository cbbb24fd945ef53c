"""The road of the corridor test: a stand-in for the SUMO bridge that moves a platoon of cars
from zone to zone, and the observer of every zone's rounds.

``python -m tests.integration.corridor_road --connect EP --key BRIDGE.key --intruder-key K
--zones z1,z2,z3 --vehicles a,b,c,d`` opens one session on the first zone's router (the others
are reached through the router mesh) with one runtime per zone, and every ``--period`` s puts
each zone's signed positions: the platoon is the participants of its current zone (at first the
first zone) and of no other. It prints ``READY``, then one ``EVENT`` line per verified thing:
``report`` (a base station's round report: zone, r, status, members, t_announce, t_end) and
``advice`` (a vehicle's adopted speed, sealed to us: zone, r, vehicle, speed). Commands on stdin:

- ``move ZONE``: from the next epoch on, the platoon is in ZONE (``EVENT moved``);
- ``forge ZONE``: two frames that must not move anybody, on ZONE's positions key: positions
  listing the platoon signed by the intruder (a certified node that is no bridge), and the
  bridge's genuine positions of another zone replayed there (``EVENT forged``).
"""

from __future__ import annotations

import argparse
import os
import select
import sys
import time
from pathlib import Path

from nodes.net import lifecycle, reports, topics, zconfig
from nodes.net.freshness import new_run_id
from nodes.net.keys import NodeKeys, load
from nodes.net.runtime import NodeRuntime
from nodes.roles.observer import Observer


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m tests.integration.corridor_road")
    parser.add_argument("--connect", required=True)
    parser.add_argument("--key", type=Path, required=True, help="the bridge's key file")
    parser.add_argument("--intruder-key", type=Path, required=True, help="a certified node that is no bridge")
    parser.add_argument("--zones", required=True, help="zone ids in order, comma-separated")
    parser.add_argument("--vehicles", required=True, help="the platoon's vehicle ids, comma-separated")
    parser.add_argument("--period", type=float, default=0.1)
    args = parser.parse_args(argv)
    log = lifecycle.setup_logging("WARNING", node="road")
    lifecycle.install_signal_handlers()
    zones, platoon = args.zones.split(","), args.vehicles.split(",")
    keys, intruder = load(args.key), load(args.intruder_key)

    def body() -> int:
        config = zconfig.build_config(zconfig.client_options([args.connect]))
        with lifecycle.open_session(config) as session:
            rts = {z: NodeRuntime(session, z, keys, log) for z in zones}
            observers = {z: Observer(rt, f"base-{z}") for z, rt in rts.items()}  # serves our certificate too
            for z in zones:  # the intruder's certificate is genuine: its frames fail on its role
                NodeRuntime(session, z, intruder, log).serve_certificate()
            lifecycle.ready("road", zones=zones)
            _loop(rts, observers, zones, platoon, intruder, args.period)
        return 0

    return lifecycle.run_node(body, log=log)


def _loop(rts: dict[str, NodeRuntime], observers: dict[str, Observer], zones: list[str], platoon: list[str],
          intruder: NodeKeys, period: float) -> None:  # fmt: skip
    here, epoch, next_put, run = zones[0], 0, 0.0, new_run_id()
    seen: set[tuple[str, int, str]] = set()
    while True:
        now = time.monotonic()
        if now >= next_put:
            epoch += 1
            next_put = now + period
            for z, rt in rts.items():
                cars = {v: "car" for v in platoon} if z == here else {}
                body = {"epoch": epoch, "t": float(epoch), "participants": cars, "run": run, "ts": time.time()}
                rt.publish_report(topics.positions(z), "positions", body)
        if select.select([sys.stdin], [], [], 0.0)[0]:
            line = sys.stdin.readline()
            if not line:
                return
            command, _, zone = line.strip().partition(" ")
            if command == "move" and zone in rts:
                here = zone
                lifecycle.event("moved", zone=zone, epoch=epoch + 1)
            elif command == "forge" and zone in rts:
                body = {"epoch": epoch + 1000, "t": 0.0, "participants": {v: "car" for v in platoon}, "run": run,
                        "ts": time.time()}  # fmt: skip
                key, other = topics.positions(zone), next(z for z in zones if z != zone)
                rts[zone].publish(key, reports.pack(intruder.identity, "positions", zone, body))
                rts[zone].publish(key, reports.pack(rts[zone].keys.identity, "positions", other, body))
                lifecycle.event("forged", zone=zone, epoch=epoch + 1000)
        for z, obs in observers.items():
            obs.poll(0.01)
            for rid, view in obs.rounds.items():
                rep = view.report
                if rep is not None and (z, rid, "") not in seen:
                    seen.add((z, rid, ""))
                    lifecycle.event("report", zone=z, r=rid, status=rep["status"], members=list(rep["members"]),
                                    t_announce=rep.get("t_announce"), t_end=rep.get("t_end"))  # fmt: skip
                for vid, advice in view.advice.items():
                    if (z, rid, vid) not in seen:
                        seen.add((z, rid, vid))
                        lifecycle.event("advice", zone=z, r=rid, vehicle=vid, speed=advice["speed"])


if __name__ == "__main__":
    os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
    sys.exit(main())
