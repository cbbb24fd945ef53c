"""A hostile zenoh client against a DP-CSAS fleet: ``python -m tests.integration.dpcsas_injector``.

It waits for the base station's first start broadcast (so every node is subscribed and a run
is going), then puts one frame of each kind below on the DP-CSAS keys, prints one
``EVENT {"event": "sent", "expected": {node: {reason: count}}}`` line and exits. The frames are
those a node must count and drop; none is a well-formed frame a node would take (the baseline
has no authentication, so a forged start or sum for the current run would be taken: README).
"""

from __future__ import annotations

import argparse
import json
import sys
from collections.abc import Sequence

RUN_STALE = 1
"""A run id older than any real one (real ids are the base's clock in ms)."""
RUN_FUTURE = 2**62


def frames(victim: str, victim_hearer: str, other: str) -> list[tuple[str, bytes, dict[str, dict[str, int]]]]:
    """(key suffix under dpcsas/, payload, {node: {reason: count}} it must cause; node
    ``*vehicles`` is every vehicle)."""
    from mpccsas import dpcsas_wire as wire

    junk = b"\x00\xffnot msgpack"
    forged_stop = wire.DpStop(RUN_FUTURE, 0, True, "forged", 0.0, 0, 0, 0.0, 0.0)
    return [
        ("base", junk, {"*vehicles": {"malformed": 1}}),
        ("base", wire.encode(forged_stop), {"*vehicles": {"ahead": 1}}),
        (f"deriv/{victim}", junk, {"base": {"malformed": 1}}),
        ("deriv/stranger", wire.encode(wire.DpDeriv(RUN_STALE, 0, "stranger", 1.0, True)), {"base": {"not_member": 1}}),
        (f"deriv/{victim}", wire.encode(wire.DpDeriv(RUN_STALE, 0, other, 1.0, True)), {"base": {"wrong_key": 1}}),
        (f"speed/{victim}", wire.encode(wire.DpSpeed(RUN_STALE, 0, victim, 60.0)), {victim_hearer: {"stale": 1}}),
        (f"speed/{victim}", wire.encode(wire.DpGrad(RUN_STALE, 0, 1.0)), {victim_hearer: {"wrong_key": 1}}),
        (f"speed/{victim}", b"\x00" * (wire.MAX_DP_FRAME + 1), {victim_hearer: {"oversize": 1}}),
        (f"final/{victim}", junk, {"launcher": {"malformed": 1}}),
    ]  # fmt: skip


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m tests.integration.dpcsas_injector")
    parser.add_argument("--connect", required=True)
    parser.add_argument("--zone", default="zone-0")
    parser.add_argument("--victim", required=True, help="a vehicle whose keys are attacked")
    parser.add_argument("--hearer", required=True, help="the vehicle that hears the victim")
    parser.add_argument("--other", required=True, help="another vehicle, named in a frame on the victim's key")
    args = parser.parse_args(argv)

    import zenoh

    from mpccsas import dpcsas_wire as wire
    from mpccsas.errors import CodecError
    from nodes.net import dpcsas_topics, zconfig
    from nodes.net.lifecycle import install_signal_handlers, open_session, ready

    install_signal_handlers()
    root = dpcsas_topics.base(args.zone).removesuffix("/base")
    with open_session(zconfig.build_config(zconfig.client_options([args.connect]))) as session:
        sub = session.declare_subscriber(dpcsas_topics.base(args.zone), zenoh.handlers.FifoChannel(4096))
        ready("dpcsas-injector")
        started = False
        while not started:
            sample = sub.recv()  # it polls Python's signal flag: a SIGTERM ends the wait
            try:
                started = isinstance(wire.decode(sample.payload.to_bytes()), wire.DpStart)
            except CodecError:
                continue
        expected: dict[str, dict[str, int]] = {}
        for suffix, payload, effects in frames(args.victim, args.hearer, args.other):
            session.put(f"{root}/{suffix}", payload, congestion_control=zenoh.CongestionControl.BLOCK)
            for node, counts in effects.items():
                for reason, count in counts.items():
                    mine = expected.setdefault(node, {})
                    mine[reason] = mine.get(reason, 0) + count
        sys.stdout.write("EVENT " + json.dumps({"event": "sent", "expected": expected}, sort_keys=True) + "\n")
        sys.stdout.flush()
    return 0


if __name__ == "__main__":
    sys.exit(main())
