"""The embedded router, with real processes over 127.0.0.1.

Every process is a separate OS process and zenoh session (the router, and probe clients from
``tests.integration.procs``); the test process only reads their output. Synchronisation is by
ready lines and observed events, never by sleeping.
"""

from __future__ import annotations

import ctypes.util
import platform
import signal
import time
from pathlib import Path

import pytest

from tests.integration.conftest import Router, start_router
from tests.integration.procs import ProcSet, python_argv

pytestmark = pytest.mark.integration

PROBE = "tests.integration.procs"
READY_S = 15.0
EVENT_S = 10.0


def probe(router: Router, *args: str) -> list[str]:
    """argv of a probe client of ``router`` running ``args`` (see ``procs.py``)."""
    return python_argv(PROBE, "probe", "--connect", router.endpoint, *args)


@pytest.mark.timeout(30)
def test_router_announces_readiness_with_its_endpoint(router: Router) -> None:
    assert router.ready["node"] == "router"
    assert router.ready["listen"] == [router.endpoint]
    assert router.ready["pid"] == router.proc.pid
    assert len(router.ready["zid"]) >= 16


@pytest.mark.timeout(60)
def test_two_clients_exchange_a_message_through_the_router(procs: ProcSet, router: Router) -> None:
    sub = procs.spawn(probe(router, "sub", "test/chat", "--token", "test/ready/sub"), "sub")
    sub.wait_ready(READY_S)
    # The publisher waits for the subscriber's token, declared after its subscription, so the
    # router already routes test/chat to it when the put happens.
    pub = procs.spawn(
        probe(router, "pub", "test/chat", "hello", "--wait-token", "test/ready/*"),
        "pub",
    )
    assert pub.wait_event("token", EVENT_S)["key"] == "test/ready/sub"
    sample = sub.wait_event("sample", EVENT_S)
    assert sample == {"event": "sample", "key": "test/chat", "payload": "hello"}
    assert pub.wait(EVENT_S) == 0


@pytest.mark.timeout(60)
def test_token_of_a_killed_client_disappears(procs: ProcSet, router: Router) -> None:
    watch = procs.spawn(probe(router, "watch", "test/alive/**"), "watch")
    watch.wait_ready(READY_S)
    holder = procs.spawn(probe(router, "token", "test/alive/v1"), "holder")
    holder.wait_ready(READY_S)
    watch.wait_event("alive", EVENT_S, key="test/alive/v1")

    killed_at = time.time()
    holder.kill()
    gone = watch.wait_event("gone", EVENT_S, key="test/alive/v1")

    assert holder.wait(EVENT_S) == -9
    # The socket closes with the process, so the router drops the token at once rather than
    # after the 10 s link lease; measured ~2 ms. The bound leaves room for a loaded machine.
    assert gone["t"] - killed_at < 2.0


@pytest.mark.timeout(60)
def test_router_stops_cleanly_on_sigterm_with_a_client_attached(procs: ProcSet) -> None:
    router = start_router(procs)
    client = procs.spawn(probe(router, "sub", "test/x", "--token", "test/ready/c"), "client")
    client.wait_ready(READY_S)

    router.proc.send_signal(signal.SIGTERM)

    assert router.proc.wait(10.0) == 0
    assert not router.proc.group_alive()
    # The client survives its router going away (it keeps trying to reconnect) and still stops
    # cleanly on request.
    assert client.returncode is None
    assert client.stop() == 0


@pytest.mark.timeout(30)
def test_router_exit_codes_for_bad_endpoint_and_taken_port(procs: ProcSet, router: Router) -> None:
    bad = procs.spawn(python_argv("nodes.net.router", "--listen", "tcp/127.0.0.1:99999"), "bad")
    assert bad.wait(READY_S) == 2
    assert "port must be in 0..65535" in bad.stderr_tail()

    taken = procs.spawn(python_argv("nodes.net.router", "--listen", router.endpoint), "taken")
    assert taken.wait(READY_S) == 3
    assert "Address already in use" in taken.stderr_tail()


@pytest.mark.timeout(30)
def test_zenoh_threads_of_the_router_block_stop_signals(router: Router) -> None:
    # A SIGTERM taken by one of zenoh's threads would only set Python's flag and could leave the
    # main thread asleep (seen under load before open_session masked the signals).
    stop_bits = (1 << (signal.SIGTERM - 1)) | (1 << (signal.SIGINT - 1))
    tasks = Path(f"/proc/{router.proc.pid}/task")
    if not tasks.is_dir():
        pytest.skip("needs Linux /proc")
    blocked = {}
    for task in tasks.iterdir():
        if int(task.name) == router.proc.pid:
            continue
        status = (task / "status").read_text()
        name = (task / "comm").read_text().strip()
        mask = int(next(line for line in status.splitlines() if line.startswith("SigBlk:")).split()[1], 16)
        blocked[name] = mask & stop_bits == stop_bits
    assert blocked, "expected zenoh's threads in the router"
    assert all(blocked.values()), blocked


@pytest.mark.timeout(60)
def test_router_tunes_glibc_malloc_before_zenoh_starts_unless_told_not_to(procs: ProcSet) -> None:
    glibc = platform.system() == "Linux" and platform.libc_ver()[0] == "glibc"
    if not glibc or not ctypes.util.find_library("c"):
        pytest.skip("the tuning is glibc's mallopt")
    assert start_router(procs).ready["allocator_tuned"] is True
    assert start_router(procs, "--no-allocator-tuning").ready["allocator_tuned"] is False
