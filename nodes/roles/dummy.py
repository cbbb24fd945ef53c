"""`mpccsas dummy`: the base station's dummy vehicle, out-neighbour of members with none.

It holds no cost and no group key; it sums the shares sealed to it and reports the sum.
"""

from __future__ import annotations

import argparse

from mpccsas.vehicle import DummyMachine, ParticipantMachine
from nodes.net.runtime import NodeRuntime
from nodes.roles.topology import RadioTruth
from nodes.roles.vehicle import add_common, serve


def add_arguments(parser: argparse.ArgumentParser) -> None:
    add_common(parser)


def run(args: argparse.Namespace) -> int:
    def make(rt: NodeRuntime, a: argparse.Namespace, _radio: RadioTruth | None) -> ParticipantMachine:
        return DummyMachine(rt.keys.identity.node_id, a.base_id, rt.keyring)

    return serve(args, "dummy", make)
