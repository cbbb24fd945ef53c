"""The fault section's plumbing (nodes/bench/faults.py, nodes/bench/suite.py); no network."""

from __future__ import annotations

import argparse
import sys

import pytest

from nodes.bench import faults, suite


def _settings(*argv: str) -> suite.Settings:
    parser = argparse.ArgumentParser()
    suite.add_arguments(parser)
    return suite.resolve(parser.parse_args(list(argv)))


@pytest.mark.parametrize(
    ("argv", "expected"),
    [((), True), (("--quick",), False), (("--quick", "--faults"), True), (("--no-faults",), False)],
)
def test_the_fault_section_runs_in_the_full_bench_and_on_request(argv: tuple[str, ...], expected: bool) -> None:
    assert _settings(*argv).faults is expected


def test_namespace_names_fit_linux_interface_names_and_a_30() -> None:
    for tag in (1, 99_999, 4_194_303):
        ns, host, inner, host_ip, ns_ip = faults.netns_names(tag)
        assert all(len(name) <= 15 for name in (ns, host, inner)), (ns, host, inner)
        assert host_ip.rsplit(".", 1)[0] == ns_ip.rsplit(".", 1)[0] and host_ip.endswith(".1") and ns_ip.endswith(".2")


def test_the_cut_vehicle_runs_in_its_namespace_with_one_endpoint_and_the_lease() -> None:
    argv = ["vehicle", "--key", "k", "--connect", "tcp/127.0.0.1:1", "--connect", "tcp/127.0.0.1:2", "--zone", "z"]
    command = faults._netns_argv(argv, "ns1", "tcp/10.213.20.1:7447", 2000)
    assert command[:4] == ["ip", "netns", "exec", "ns1"] and command[4] == sys.executable
    assert command[5:] == ["-m", "nodes.cli", "vehicle", "--key", "k", "--zone", "z",
                           "--connect", "tcp/10.213.20.1:7447", "--lease-ms", "2000"]  # fmt: skip
