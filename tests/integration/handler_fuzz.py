"""Property test of every node's frame handler, run as a child: ``python -m tests.integration.handler_fuzz``.

Each handler (base station, vehicle, dummy, observer, SUMO bridge, demo launcher) is built
round a real NodeRuntime on a real zenoh session (a lone peer, no router, nothing listening),
with real keys from a provisioned folder, and hypothesis feeds it random and mutated frames on
every tag it subscribes to. Whatever a handler raises is caught here and reported; the test
(test_frame_handlers.py) requires that nothing escapes and that every frame was accounted for.
The test process itself opens no zenoh session (it could hang at exit).

Prints one ``EVENT {"event": "fuzzed", "frames": {...}, "escaped": [...], "rejected": {...}}``.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import tempfile
import time
import traceback
from collections.abc import Callable
from pathlib import Path
from typing import Any

import msgpack
import numpy as np
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from mpccsas import codec
from mpccsas.auth import Keyring
from mpccsas.basestation import BaseStationMachine
from mpccsas.binding import Binding
from mpccsas.checkin import CheckIns
from mpccsas.graph import Digraph
from mpccsas.messages import Abort, Aggregate, Announce, GroupKey, Nack, Result, Seat, Share, Vector
from mpccsas.notice import Notice
from mpccsas.sharing import bytes_source
from mpccsas.vehicle import DummyMachine, VehicleMachine
from nodes.net import keys as keyfiles
from nodes.net import lifecycle, reports, zconfig
from nodes.net.inbox import Item
from nodes.net.runtime import NodeRuntime
from nodes.net.zone_config import parse
from nodes.roles.base import BaseNode
from nodes.roles.observer import Observer
from nodes.roles.vehicle import ParticipantNode
from nodes.sumo.bridge import Bridge

ZONE = "zone-0"
IDS = ["R004-1", "R005-1", "R011-1"]
HANDLERS = ("base", "vehicle", "dummy", "observer", "bridge")


def _zone_config() -> Any:
    return parse({"zone": {"id": ZONE, "period_s": 0.5, "timeout_s": 1.0},
                  "round": {"m": 8, "lo_kmh": 5.0, "hi_kmh": 140.0, "mask": "affine", "mapping": [1.0, 0.0]},
                  "policy": {"masks": ["affine"], "min_members": 1},
                  "graph": {"topology": "ring"}, "fleet": [{"model": "R004", "count": 1}]})  # fmt: skip


class Targets:
    """Every handler, on one session; ``feed`` gives a frame to one and reports what escaped."""

    def __init__(self, session: Any, folder: Path) -> None:
        provisioner = keyfiles.Provisioner(folder)
        self.keys = {n: keyfiles.load(provisioner.issue(n, r)) for n, r in
                     [("base", "base"), ("dummy", "dummy"), ("launcher", "observer"), ("bridge", "bridge"),
                      *((v, "vehicle") for v in IDS)]}  # fmt: skip
        log = lifecycle.setup_logging("ERROR", node="fuzz")
        self.rts = {name: NodeRuntime(session, ZONE, self.keys[key], log, express=True)
                    for name, key in [("base", "base"), ("vehicle", IDS[1]), ("dummy", "dummy"),
                                      ("observer", "launcher"), ("bridge", "bridge")]}  # fmt: skip
        for rt in self.rts.values():  # every handler knows every key: frames reach the checks
            for k in self.keys.values():
                rt.directory.add(k.identity.node_id, k.identity.public_key)
                rt.roles[k.identity.node_id] = k.role
        zone = _zone_config()
        base_rt = self.rts["base"]
        machine = BaseStationMachine("base", zone.round, dummy_id="dummy", sealer=base_rt.keyring)
        self.base = BaseNode(base_rt, machine, zone, 0.5, 1, "dummy", CheckIns(base_rt.keyring))
        vrt = self.rts["vehicle"]
        vehicle = VehicleMachine(IDS[1], "base", lambda s: 100.0 + s, vrt.keyring, bytes_source(np.random.bytes))
        self.vehicle = ParticipantNode(vrt, vehicle, "base")
        self.dummy = ParticipantNode(
            self.rts["dummy"], DummyMachine("dummy", "base", self.rts["dummy"].keyring), "base"
        )
        self.observer = Observer(self.rts["observer"], "base")
        self.bridge = Bridge(sim=None, cfg=None, seed=0, rt=self.rts["bridge"])  # type: ignore[arg-type]
        self.handlers: dict[str, Callable[[Item], None]] = {
            "base": self.base.on_item, "vehicle": self.vehicle.on_item, "dummy": self.dummy.on_item,
            "observer": self.observer.handle, "bridge": self.bridge._on_item,
        }  # fmt: skip
        self.tags = {
            "base": ("aggregate", "graph", "member", "notice"),
            "vehicle": ("base", "share", "groupkey", "nack", "seat"),
            "dummy": ("base", "share", "nack", "seat"),
            "observer": ("report", "advice"),
            "bridge": ("report", "advice"),
        }
        self.frames: dict[str, int] = dict.fromkeys(HANDLERS, 0)
        self.escaped: list[str] = []
        self.genuine = self._genuine()

    def _genuine(self) -> list[bytes]:
        started = BaseStationMachine("base", _zone_config().round, dummy_id="dummy").start_round(
            IDS, Digraph.ring(IDS), 0.0)  # fmt: skip
        (a,) = [m for m in started if isinstance(m, Announce)]
        seats = [m for m in started if isinstance(m, Seat)]
        ad = codec.announce_digest(a)
        rings = {n: Keyring(k.identity, self.rts["vehicle"].directory, ZONE) for n, k in self.keys.items()}
        vec = Vector.of(np.arange(8, dtype=np.uint64))
        sealed = rings[IDS[0]].seal(Binding("share", ZONE, 1, IDS[0], IDS[1], ad), codec.encode_vector(vec))
        return [
            rings["base"].pack(a), rings[IDS[0]].pack(Share(1, IDS[0], IDS[1], sealed)),
            rings[IDS[0]].pack(GroupKey(1, IDS[0], IDS[1], rings[IDS[0]].seal(
                Binding("groupkey", ZONE, 1, IDS[0], IDS[1], ad), bytes(32)))),
            rings[IDS[0]].pack(Nack(1, IDS[0], IDS[1], rings[IDS[0]].seal(
                Binding("nack", ZONE, 1, IDS[0], IDS[1], ad), b""))),
            rings[IDS[0]].pack(Aggregate(1, IDS[0], vec, "base", ad)),
            # members' notices to the base station (mpccsas/notice.py): "I sit out", "I wait for"
            *(rings[IDS[0]].pack(Nack(1, IDS[0], "base", rings[IDS[0]].seal(
                Binding("nack", ZONE, 1, IDS[0], "base", ad), n.encode())))
              for n in (Notice(), Notice((IDS[1],)))),
            rings["base"].pack(Result(1, (2,), ad)), rings["base"].pack(Abort(1, "x")),
            rings["base"].pack(Result(1, (2,), ad, 0.25)),  # a vertex result (mpccsas/vertex.py)
            rings["base"].pack(dataclasses.replace(a, vertex=True)),
            *(rings["base"].pack(seat) for seat in seats),
            reports.seal_advice(rings[IDS[0]], "launcher", 1, {"r": 1, "speed": 50.0, "idx": 2, "t": 0.0}),
            reports.seal_advice(rings[IDS[0]], "bridge", 1, {"r": 1, "speed": 50.0, "idx": 2, "t": 0.0}),
            reports.pack(self.keys["base"].identity, "report", ZONE,
                         {"r": 1, "status": "ok", "members": IDS, "reason": "", "idx": 2, "epoch": 1}),
            reports.pack(self.keys["bridge"].identity, "graph", ZONE, {"epoch": 5, "out": {}, "members": IDS}),
            reports.pack(self.keys[IDS[2]].identity, "graph", ZONE, {"epoch": 6, "out": {}, "members": []}),
        ]  # fmt: skip

    def feed(self, handler: str, tag: str, key: str, payload: bytes) -> None:
        self.frames[handler] += 1
        item = Item(tag, key, payload, time.time(), "put")
        try:
            self.handlers[handler](item)
            # what a handler parked is released to its runtime's inbox: handle that too
            rt = self.rts[handler]
            while (more := rt.inbox.get(0.0, lanes=("ready",))) is not None:
                self.handlers[handler](more)
        except Exception:
            if len(self.escaped) < 20:
                self.escaped.append(f"{handler}/{tag}: {traceback.format_exc(limit=4)}")


def _key(tag: str, suffix: str) -> str:
    kind = {
        "base": "base/announce",
        "share": f"share/{IDS[1]}",
        "groupkey": f"gkey/{IDS[1]}",
        "nack": f"nack/{IDS[1]}",
        "notice": "nack/base",
        "seat": f"seat/{IDS[1]}",
        "member": f"member/{suffix}",
        "aggregate": "aggregate",
        "graph": "graph",
        "report": "report",
        "advice": f"advice/{suffix}",
    }[tag]
    return f"mpccsas/{ZONE}/{kind}"


scalars = st.one_of(
    st.none(),
    st.booleans(),
    st.integers(-(2**63), 2**64 - 1),
    st.floats(),
    st.text(max_size=20),
    st.binary(max_size=40),
    st.sampled_from(["a//b", "*", "**", "$*", "R004-1", "base", "x" * 300]),
)
values = st.recursive(scalars, lambda inner: st.lists(inner, max_size=5) |
                      st.dictionaries(st.one_of(st.text(max_size=6), st.binary(max_size=6)), inner, max_size=5),
                      max_leaves=25)  # fmt: skip


def _packed(obj: Any) -> bytes:
    try:
        return msgpack.packb(obj, use_bin_type=True)  # type: ignore[no-any-return]
    except (TypeError, ValueError, OverflowError):
        return b"\xc1"


def run(examples: int) -> dict[str, Any]:
    with tempfile.TemporaryDirectory() as tmp:
        cfg = zconfig.build_config(zconfig.ZenohOptions(mode="peer", listen=(), connect=()))
        with lifecycle.open_session(cfg) as session:
            targets = Targets(session, Path(tmp))

            @settings(max_examples=examples, deadline=None, suppress_health_check=list(HealthCheck), database=None)
            @given(st.data())
            def fuzz(data: st.DataObject) -> None:
                handler = data.draw(st.sampled_from(HANDLERS))
                tag = data.draw(st.sampled_from(targets.tags[handler]))
                how = data.draw(
                    st.sampled_from(["random", "value", "envelope", "flip", "truncate", "genuine", "rewrap"])
                )
                base = data.draw(st.sampled_from(targets.genuine))
                if how == "random":
                    payload = data.draw(st.binary(max_size=300))
                elif how == "value":
                    payload = _packed(data.draw(values))
                elif how == "envelope":
                    payload = _packed({"v": data.draw(st.sampled_from([2, 1, True])), "k": data.draw(
                        st.sampled_from(["announce", "share", "aggregate", "result", "abort", "?"])),
                        "f": data.draw(st.sampled_from([*IDS, "base", "bridge", "a//b", "fresh-1"])),
                        "b": _packed(data.draw(values)), "s": data.draw(st.binary(max_size=70))})  # fmt: skip
                elif how == "flip":
                    i = data.draw(st.integers(0, len(base) - 1))
                    payload = base[:i] + bytes([base[i] ^ (1 << data.draw(st.integers(0, 7)))]) + base[i + 1 :]
                elif how == "truncate":
                    payload = base[: data.draw(st.integers(0, len(base) - 1))]
                elif how == "genuine":
                    payload = base  # replays, and frames of one kind on another kind's key
                else:
                    outer = msgpack.unpackb(base, raw=False)
                    outer["f"] = data.draw(st.sampled_from([*IDS, "base", "dummy", "bridge"]))
                    payload = _packed(outer)
                suffix = data.draw(st.sampled_from([*IDS, "base", "fresh-2", "a b", "é"]))
                targets.feed(handler, tag, _key(tag, suffix), payload)

            fuzz()
            rejected = {name: rt.rejected for name, rt in targets.rts.items()}
            return {"frames": targets.frames, "escaped": targets.escaped, "rejected": rejected}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m tests.integration.handler_fuzz")
    parser.add_argument("--examples", type=int, default=3000)
    args = parser.parse_args(argv)
    result = run(args.examples)
    sys.stdout.write("EVENT " + json.dumps({"event": "fuzzed", **result}, sort_keys=True) + "\n")
    sys.stdout.flush()
    return 0


if __name__ == "__main__":
    sys.exit(main())
