"""The protocol-skeleton floor against a real router: it completes rounds, and what it puts on
the network is, frame for frame, the size of what the real codec packs for that round.

The skeleton runs as a child (``python -m nodes.bench.skeleton``) with its peers forked from its
zygote; a probe subscribed to the zone's keys records every frame's key and size. The expected
sizes come from an independent run of the same round (same zone, ids and round id) through the
fake link with the real role machines, whose per-kind byte and message counts the core keeps.
"""

from __future__ import annotations

import json
import tomllib
from collections import defaultdict
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from mpccsas.basestation import BaseStationMachine
from mpccsas.fakelink import FakeLink, RoundOutcome, make_keyrings
from mpccsas.messages import Announce, Message, Result, kind_of
from mpccsas.sharing import numpy_source
from mpccsas.vehicle import DummyMachine, ParticipantMachine, VehicleMachine
from nodes.bench import fleet as bench_fleet
from nodes.launch.fleet import BASE_ID, DUMMY_ID, OBSERVER_ID
from nodes.net import reports, topics
from nodes.net.zone_config import ZoneConfig, parse
from nodes.roles.models import resolve_model
from nodes.roles.topology import graph_check, round_members_for
from tests.integration.conftest import Router
from tests.integration.fleet_harness import live_pids_mentioning
from tests.integration.procs import EVENT_PREFIX, ProcSet, python_argv

pytestmark = pytest.mark.integration

N, DEGREE, ROUNDS, WARMUP = 5, 2, 4, 1
RUN_S = 120.0
KIND_OF_KEY = {"announce": "announce", "result": "result", "seat": "seat", "share": "share", "gkey": "groupkey",
               "aggregate": "aggregate", "advice": "advice"}  # fmt: skip


def _kind(zone: str, key: str) -> str:
    parts = key.removeprefix(topics.zone_root(zone) + "/").split("/")
    return KIND_OF_KEY[parts[1] if parts[0] == "base" else parts[0]]


def _real_round(zone: ZoneConfig, round_id: int) -> tuple[dict[str, int], dict[str, int], list[int]]:
    """The same round through the fake link: bytes and frames by kind (a broadcast counted per
    receiver), and the sealed advice each member would send its driver."""
    fleet = [(v, resolve_model(m)) for v, m in zone.vehicle_ids()]
    ids = [v for v, _ in fleet]
    keyrings = make_keyrings([*ids, BASE_ID, DUMMY_ID, OBSERVER_ID], np.random.default_rng(1), zone=zone.zone)
    draw = numpy_source(np.random.default_rng(1))
    machines: dict[str, ParticipantMachine] = {
        v: VehicleMachine(v, BASE_ID, m, keyrings[v], draw, policy=zone.vehicle_policy(graph_check(zone.graph, v)))
        for v, m in fleet
    }
    machines[DUMMY_ID] = DummyMachine(DUMMY_ID, BASE_ID, keyrings[DUMMY_ID])
    base = BaseStationMachine(BASE_ID, zone.round, dummy_id=DUMMY_ID, first_round=round_id)
    members, graph = round_members_for(ids, zone.graph, zone.policy, round_id, None)
    link = _BroadcastSizes(base, keyrings, machines)
    outcome = link.run_round(members, graph)
    assert outcome.decided is not None and set(outcome.advice) == set(members), outcome.failed
    share_size = outcome.bytes_by_kind["share"] // outcome.messages_by_kind["share"]
    advice = []
    for v in members:
        a, sent = outcome.advice[v], len(graph.out[v])
        body = {"r": round_id, "speed": a.speed_kmh, "idx": a.grid_index, "t": 1.0e9, "share_count": sent,
                "share_bytes": sent * share_size}  # fmt: skip
        advice.append(len(reports.seal_advice(keyrings[v], OBSERVER_ID, round_id, body)))
    return dict(outcome.bytes_by_kind) | link.broadcast, dict(outcome.messages_by_kind), sorted(advice)


class _BroadcastSizes(FakeLink):
    """The fake link, noting the sizes of the signed broadcasts (observers', not the members')."""

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        super().__init__(*args, **kwargs)
        self.broadcast: dict[str, int] = {}

    def _post(self, sender: str, message: Message, outcome: RoundOutcome) -> None:
        if isinstance(message, (Announce, Result)):
            self.broadcast[f"{kind_of(message).value}_broadcast"] = len(self.keyrings[sender].pack(message))
        super()._post(sender, message, outcome)


@pytest.mark.timeout(RUN_S + 60)
def test_skeleton_completes_rounds_with_the_real_frame_sizes(procs: ProcSet, router: Router, tmp_path: Path) -> None:
    express = True
    zone_text = bench_fleet.zone_toml(bench_fleet.zone_id(N, express), N, 0.1, mask="group", out_degree=DEGREE)
    zone = parse(tomllib.loads(zone_text))
    sniffer = procs.spawn(
        python_argv("tests.integration.procs", "probe", "--connect", router.endpoint, "sub", "--sizes",
                    f"{topics.zone_root(zone.zone)}/**"), "sniffer",
    )  # fmt: skip
    sniffer.wait_ready(30.0)
    out = tmp_path / "skeleton.json"
    skeleton = procs.spawn(
        python_argv("nodes.bench.skeleton", "--connect", router.endpoint, "--n", str(N), "--mask", "group",
                    "--out-degree", str(DEGREE), "--rounds", str(ROUNDS), "--warmup", str(WARMUP), "--period", "0.1",
                    "--out", str(out)), "skeleton", {"MPCCSAS_ZENOH_EXPRESS": "1"},
    )  # fmt: skip
    assert skeleton.wait(RUN_S) == 0, skeleton.stderr_tail()
    got: dict[str, Any] = json.loads(out.read_text())
    assert got["n"] == N and got["rounds"] == ROUNDS and got["lost_rounds"] == 0, got
    assert all(t > 0 for t in got["samples_ms"]) and got["p50_ms"] <= got["p99_ms"]
    # No peer outlives the skeleton: each had the router's endpoint on its command line.
    assert set(live_pids_mentioning(router.endpoint.removeprefix("tcp/"))) == {sniffer.pid, router.proc.pid}

    # The frames of the last (measured, complete) round, as the router carried them.
    by_seq: dict[int, dict[str, list[int]]] = defaultdict(lambda: defaultdict(list))
    for line in sniffer.stdout_lines():
        if line.startswith(EVENT_PREFIX):
            sample = json.loads(line[len(EVENT_PREFIX) :])
            seq = int.from_bytes(bytes.fromhex(sample["head"]), "little")
            by_seq[seq][_kind(zone.zone, sample["key"])].append(sample["size"])
    frames = by_seq[max(by_seq)]
    bytes_by_kind, messages_by_kind, advice = _real_round(zone, got["round_id"])
    assert frames["announce"] == [bytes_by_kind["announce_broadcast"]]  # one put, for observers
    assert frames["result"] == [bytes_by_kind["result_broadcast"]]
    # on the seat keys: each contributor's seat, then its copy of the result
    seat_key = (messages_by_kind["seat"] + messages_by_kind["result"], bytes_by_kind["seat"] + bytes_by_kind["result"])
    assert (len(frames["seat"]), sum(frames["seat"])) == seat_key
    for kind in ("share", "groupkey", "aggregate"):
        assert (len(frames[kind]), sum(frames[kind])) == (messages_by_kind[kind], bytes_by_kind[kind]), kind
    assert sorted(frames["advice"]) == advice
    assert got["bytes_per_round"]["share"] == bytes_by_kind["share"] and messages_by_kind["groupkey"] == N - 1
