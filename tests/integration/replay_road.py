"""A stand-in for the SUMO bridge that also replays: ``python -m tests.integration.replay_road``.

    python -m tests.integration.replay_road --connect EP --key BRIDGE.key --zones z1,z2
        --vehicles a,b,c [--period S]

One session, one runtime per zone. Every ``--period`` s it signs, as one bridge run (a fresh
run id, wall-clock ``ts``), the first zone's radio graph (every car hears every other) and each
zone's positions (the platoon in the first zone). It observes the first zone's rounds like the
launcher does (nodes/roles/observer.py: it is the vehicles' ``--advice-to`` driver) and prints
``READY``, then ``EVENT report`` (r, status, members, epoch) lines. Commands on stdin:

- ``replay``: reports of an *earlier* run, signed with the genuine bridge key an hour ago
  (``ts``) with epochs far ahead: a graph on the first zone's key (taken by its epoch it would
  make every genuine graph stale and stop a lockstep zone) and positions placing the platoon in
  the second zone (taken, they would strand it there). ``EVENT replayed``.
- ``replay-advice``: the oldest genuine sealed advice it received, put again on its own key;
  ``EVENT advice_replayed`` once the observer counted it (``stale_advice``), or after 10 s.
"""

from __future__ import annotations

import argparse
import os
import select
import sys
import time
from collections import deque
from pathlib import Path

import zenoh

from nodes.net import lifecycle, topics, zconfig
from nodes.net.freshness import new_run_id
from nodes.net.keys import load
from nodes.net.runtime import NodeRuntime
from nodes.roles.observer import Observer

EARLIER_S = 3600.0
AHEAD = 1000
ADVICE_WAIT_S = 10.0


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m tests.integration.replay_road")
    parser.add_argument("--connect", required=True)
    parser.add_argument("--key", type=Path, required=True, help="the bridge's key file")
    parser.add_argument("--zones", required=True)
    parser.add_argument("--vehicles", required=True)
    parser.add_argument("--period", type=float, default=0.3)
    args = parser.parse_args(argv)
    log = lifecycle.setup_logging("WARNING", node="replay-road")
    lifecycle.install_signal_handlers()
    zones, platoon = args.zones.split(","), args.vehicles.split(",")
    keys = load(args.key)

    def body() -> int:
        with lifecycle.open_session(zconfig.build_config(zconfig.client_options([args.connect]))) as session:
            rts = {z: NodeRuntime(session, z, keys, log) for z in zones}
            for rt in list(rts.values())[1:]:
                rt.serve_certificate()
            first = zones[0]
            observer = Observer(rts[first], f"base-{first}")  # serves our certificate in the first zone
            advice: deque[tuple[str, bytes]] = deque(maxlen=64)
            me = keys.identity.node_id
            held = session.declare_subscriber(
                topics.advice(first, "*", me), lambda s: advice.append((str(s.key_expr), s.payload.to_bytes()))
            )
            lifecycle.ready("replay-road", zones=zones)
            _loop(session, rts, observer, advice, zones, platoon, args.period)
            del held
        return 0

    return lifecycle.run_node(body, log=log)


def _loop(session: zenoh.Session, rts: dict[str, NodeRuntime], observer: Observer,
          advice: deque[tuple[str, bytes]], zones: list[str], platoon: list[str], period: float) -> None:  # fmt: skip
    first, run, epoch, next_put = zones[0], new_run_id(), 0, 0.0
    seen: set[int] = set()
    radio = {v: [u for u in platoon if u != v] for v in platoon}
    while True:
        now = time.monotonic()
        if now >= next_put:
            epoch += 1
            next_put = now + period
            fresh = {"run": run, "ts": time.time()}
            for z, rt in rts.items():
                cars = {v: "car" for v in platoon} if z == first else {}
                rt.publish_report(topics.positions(z), "positions",
                                  {"epoch": epoch, "t": float(epoch), "participants": cars, **fresh})  # fmt: skip
            graph = {"epoch": epoch, "t": float(epoch), "members": platoon, "out": radio, **fresh}
            rts[first].publish_report(topics.graph(first), "graph", graph)
        if select.select([sys.stdin], [], [], 0.0)[0]:
            line = sys.stdin.readline()
            if not line:
                return
            command = line.strip()
            if command == "replay":
                earlier = {"run": new_run_id(), "ts": time.time() - EARLIER_S}
                rts[first].publish_report(topics.graph(first), "graph",
                                          {"epoch": epoch + AHEAD, "t": 0.0, "members": platoon, "out": radio,
                                           **earlier})  # fmt: skip
                second = zones[1]
                rts[second].publish_report(topics.positions(second), "positions",
                                           {"epoch": epoch + AHEAD, "t": 0.0,
                                            "participants": {v: "car" for v in platoon}, **earlier})  # fmt: skip
                lifecycle.event("replayed", epoch=epoch + AHEAD, at_epoch=epoch)
            elif command == "replay-advice" and advice:
                key, data = advice[0]
                before = observer.rejected.get("stale_advice", 0)
                session.put(key, data, congestion_control=zenoh.CongestionControl.BLOCK)
                until = time.monotonic() + ADVICE_WAIT_S
                while observer.rejected.get("stale_advice", 0) == before and time.monotonic() < until:
                    observer.poll(0.05)
                lifecycle.event("advice_replayed", key=key, stale=observer.rejected.get("stale_advice", 0))
        observer.poll(0.01)
        for rid, view in observer.rounds.items():
            rep = view.report
            if rep is not None and rid not in seen:
                seen.add(rid)
                lifecycle.event("report", r=rid, status=rep["status"], members=list(rep["members"]),
                                epoch=rep["epoch"])  # fmt: skip


if __name__ == "__main__":
    os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
    sys.exit(main())
