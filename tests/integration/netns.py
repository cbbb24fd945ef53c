"""Network namespaces as separate hosts, joined by veth links (private /30s that exist only
between the two namespaces they join): no route anywhere else, so traffic between two
namespaces that share no link can only go through a process that is in both, such as a chain of
meshed zenoh routers.

:func:`netns_lab` skips the test, with the reason, where namespaces cannot be had (no iproute2,
not root, a kernel or container that refuses ``ip netns add``), stops every process of the
test's :class:`ProcSet` before it deletes the namespaces (deleting one removes its veth ends),
also when the test fails.
"""

from __future__ import annotations

import contextlib
import os
import shutil
import subprocess
from collections.abc import Iterator
from dataclasses import dataclass, field

import pytest

from tests.integration.procs import ProcSet


def ip(*args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run(["ip", *args], capture_output=True, text=True, timeout=30)


@dataclass
class NetnsLab:
    """Namespaces named ``<tag>-<name>`` and the veth links between them."""

    tag: str
    namespaces: list[str] = field(default_factory=list)
    _links: int = 0

    def add(self, name: str) -> str:
        """Create namespace ``<tag>-<name>`` with its loopback up; skip the test if refused."""
        ns = f"{self.tag}-{name}"
        res = ip("netns", "add", ns)
        if res.returncode != 0:
            pytest.skip(f"cannot create a network namespace: {res.stderr.strip()}")
        self.namespaces.append(ns)
        self._run("-n", ns, "link", "set", "lo", "up")
        return ns

    def link(self, ns_a: str, ip_a: str, ns_b: str, ip_b: str) -> None:
        """A veth pair between two namespaces, ``ip_a``/30 on ``ns_a``'s end, ``ip_b``/30 on ``ns_b``'s."""
        self._links += 1
        end_a, end_b = f"{self.tag}{self._links}a", f"{self.tag}{self._links}b"  # <= 15 characters
        for step in (
            ("link", "add", end_a, "type", "veth", "peer", "name", end_b),
            ("link", "set", end_a, "netns", ns_a),
            ("link", "set", end_b, "netns", ns_b),
            ("-n", ns_a, "addr", "add", f"{ip_a}/30", "dev", end_a),
            ("-n", ns_b, "addr", "add", f"{ip_b}/30", "dev", end_b),
            ("-n", ns_a, "link", "set", end_a, "up"),
            ("-n", ns_b, "link", "set", end_b, "up"),
        ):
            self._run(*step)

    @staticmethod
    def exec(ns: str, argv: list[str]) -> list[str]:
        return ["ip", "netns", "exec", ns, *argv]

    @staticmethod
    def _run(*step: str) -> None:
        res = ip(*step)
        assert res.returncode == 0, f"ip {' '.join(step)}: {res.stderr}"


@contextlib.contextmanager
def netns_lab(procs: ProcSet, prefix: str) -> Iterator[NetnsLab]:
    """A :class:`NetnsLab` whose namespaces are removed at the end, after ``procs`` are stopped.
    ``prefix`` (a few letters) and this process's id name it, so parallel runs do not collide."""
    if shutil.which("ip") is None:
        pytest.skip("the ip command (iproute2) is not installed")
    if os.geteuid() != 0:
        pytest.skip("network namespaces need root")
    lab = NetnsLab(f"{prefix}{os.getpid() % 100000}")
    try:
        yield lab
    finally:
        procs.stop_all()
        for ns in lab.namespaces:
            ip("netns", "del", ns)
