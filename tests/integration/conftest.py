"""Fixtures for integration tests: a process set that is always cleaned up, and a live router.

Every child is spawned through the ``procs`` fixture, whose teardown stops each one's whole
process group (SIGTERM, then SIGKILL) whether the test passed, failed or timed out
(pytest-timeout's default ``signal`` method raises in the test, so teardown still runs).
"""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass
from typing import Any

import pytest

from tests.integration.procs import Proc, ProcError, ProcSet, free_port, python_argv

ROUTER_START_ATTEMPTS = 3
ROUTER_READY_TIMEOUT_S = 15.0


@dataclass(frozen=True)
class Router:
    """A running router: its endpoint (for clients' ``--connect``), process and ready dict."""

    endpoint: str
    proc: Proc
    ready: dict[str, Any]


@pytest.fixture
def procs() -> Iterator[ProcSet]:
    """Spawn children with ``procs.spawn(argv, name)``; all are stopped at teardown."""
    children = ProcSet()
    try:
        yield children
    finally:
        children.stop_all()


def start_router(procs: ProcSet, *extra: str) -> Router:
    """Start ``python -m nodes.net.router`` on a free loopback port and wait for its ready line.

    Retries on a fresh port if the one picked was taken meanwhile (the router exits with 3).

    Raises:
        ProcError: if no attempt becomes ready.
    """
    last: ProcError | None = None
    for attempt in range(ROUTER_START_ATTEMPTS):
        endpoint = f"tcp/127.0.0.1:{free_port()}"
        proc = procs.spawn(python_argv("nodes.net.router", "--listen", endpoint, *extra), f"router-{attempt}")
        try:
            return Router(endpoint, proc, proc.wait_ready(ROUTER_READY_TIMEOUT_S))
        except ProcError as exc:
            last = exc
            if proc.stop() != 3:  # anything but "cannot listen" is not worth a retry
                raise
    assert last is not None
    raise last


@pytest.fixture
def router(procs: ProcSet) -> Router:
    """A router listening on a free port of 127.0.0.1, stopped at teardown."""
    return start_router(procs)
