"""A member that cheats, as a real vehicle process: ``python -m tests.integration.cheating_vehicle``.

``--mode withhold``: keeps its member token and takes every announce, but never sends a share
(its out-neighbours wait in vain, and nack it in vain). ``--mode liar``: takes part, but adds ``-2^63`` to the ring
vector it keeps at the wire position of the slowest speed (it knows the group secret, so it
knows the permutation): the aggregate's minimum lands there and the round's advice is 5 km/h.
``--mode split-key`` (as the member set's leader, the smallest id): seals one group key to half
the members and another to the rest. ``--mode withhold-key`` (as the leader): seals the key to
every member but the last, and answers that one's nacks with nothing.
Everything else is the real vehicle node (nodes/roles/vehicle.py), options included.

``python -m tests.integration.cheating_vehicle watch --key K --zone Z --connect EP``: a signed
round-report reader that prints ``EVENT {"event": "report", ...}`` per verified report.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path

import numpy as np

from mpccsas.binding import Binding
from mpccsas.events import Output
from mpccsas.messages import GroupKey, Share
from mpccsas.sharing import bytes_source
from mpccsas.vehicle import VehicleMachine, _Round
from nodes.net import keys as keyfiles
from nodes.net import lifecycle, topics, zconfig
from nodes.net.runtime import NodeRuntime
from nodes.roles import vehicle
from nodes.roles.models import resolve_model


class Withholder(VehicleMachine):
    def _share(self, r: _Round, key: bytes | None) -> list[Output]:
        out = [o for o in super()._share(r, key) if not isinstance(o, Share)]
        r.sent.clear()  # and it answers no nack either
        return out


class Liar(VehicleMachine):
    def _share(self, r: _Round, key: bytes | None) -> list[Output]:
        out = super()._share(r, key)
        assert r.mask is not None and r.kept is not None
        position = 0 if r.mask.permutation is None else int(np.flatnonzero(r.mask.permutation == 0)[0])
        kept = r.kept.copy()
        kept[position] -= np.uint64(2**63)  # wraps in Z_2^64: the most negative value there
        r.kept = kept
        return out


class SplittingLeader(VehicleMachine):
    def _start(self, r: _Round) -> list[Output]:
        out = super()._start(r)
        other = os.urandom(32)
        for i, o in enumerate(out):
            if isinstance(o, GroupKey) and i % 2:
                bound = Binding("groupkey", self._sealer.zone, o.round_id, self.node_id, o.recipient, r.digest)
                forged = GroupKey(o.round_id, self.node_id, o.recipient, self._sealer.seal(bound, other))
                r.sent[o.recipient] = [forged]  # a nack gets the other key again
                out[i] = forged
        return out


class KeyWithholdingLeader(VehicleMachine):
    def _start(self, r: _Round) -> list[Output]:
        out = super()._start(r)
        keys = [o for o in out if isinstance(o, GroupKey)]
        if keys:
            victim = keys[-1].recipient
            r.sent.pop(victim, None)  # its nacks get nothing
            out = [o for o in out if not (isinstance(o, GroupKey) and o.recipient == victim)]
        return out


MODES = {"withhold": Withholder, "liar": Liar, "split-key": SplittingLeader, "withhold-key": KeyWithholdingLeader}


def _cheat(argv: list[str]) -> int:
    parser = argparse.ArgumentParser(prog="python -m tests.integration.cheating_vehicle")
    parser.add_argument("--mode", choices=sorted(MODES), required=True)
    vehicle.add_arguments(parser)
    args = parser.parse_args(argv)
    model = resolve_model(args.model)
    cls = MODES[args.mode]

    def make(rt: NodeRuntime, a: argparse.Namespace, _radio: object) -> VehicleMachine:
        return cls(rt.keys.identity.node_id, a.base_id, model, rt.keyring, bytes_source(os.urandom))

    return vehicle.serve(args, "vehicle", make)


def _watch(argv: list[str]) -> int:
    parser = argparse.ArgumentParser(prog="python -m tests.integration.cheating_vehicle watch")
    parser.add_argument("--key", required=True)
    parser.add_argument("--zone", default="zone-0")
    parser.add_argument("--connect", required=True)
    args = parser.parse_args(argv)
    log = lifecycle.setup_logging("WARNING", node="watch")
    lifecycle.install_signal_handlers()

    def body() -> int:
        keys = keyfiles.load(Path(args.key))
        with lifecycle.open_session(zconfig.build_config(zconfig.client_options([args.connect]))) as session:
            rt = NodeRuntime(session, args.zone, keys, log)
            rt.subscribe(topics.report(args.zone), "report")
            rt.request_keys(["base"])
            lifecycle.ready("watch")
            while True:
                item = rt.next_item(1.0)
                decoded = rt.decode_report(item, "report") if item is not None else None
                if decoded is not None and decoded[0] == "base":
                    b = decoded[1]
                    fields = {k: b.get(k) for k in ("r", "status", "members", "reason", "blamed", "excluded")}
                    sys.stdout.write("EVENT " + json.dumps({"event": "report", **fields}) + "\n")
                    sys.stdout.flush()

    return lifecycle.run_node(body, log=log)


if __name__ == "__main__":
    if sys.argv[1:2] == ["watch"]:
        sys.exit(_watch(sys.argv[2:]))
    sys.exit(_cheat(sys.argv[1:]))
