"""A client's reconnect schedule (nodes/net/zconfig.py): set by default, a config file's wins."""

from __future__ import annotations

import json
from pathlib import Path

from nodes.net import zconfig


def _retry(options: zconfig.ZenohOptions) -> object:
    return json.loads(zconfig.build_config(options).get_json(zconfig.CLIENT_RETRY_KEY))


def test_clients_retry_a_lost_router_every_second_at_most() -> None:
    retry = _retry(zconfig.client_options(["tcp/127.0.0.1:7447"]))
    assert retry == {"period_init_ms": 250, "period_max_ms": 1000, "period_increase_factor": 2.0}


def test_a_config_file_keeps_its_own_retry_schedule_and_routers_keep_zenohs(tmp_path: Path) -> None:
    path = tmp_path / "client.json5"
    path.write_text("{connect: {retry: {period_init_ms: 500, period_max_ms: 8000, period_increase_factor: 2}}}")
    own = _retry(zconfig.ZenohOptions(mode="client", connect=("tcp/127.0.0.1:7447",), config_file=path))
    assert own == {"period_init_ms": 500, "period_max_ms": 8000, "period_increase_factor": 2.0}
    assert _retry(zconfig.ZenohOptions(mode="router", listen=("tcp/127.0.0.1:0",))) is None
