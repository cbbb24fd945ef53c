"""The `mpccsas` command line: one subcommand per job or node kind.

Exit codes: 0 success, 1 failure at run time, 2 bad usage or configuration, 3 cannot reach the
router, 130 interrupted.
"""

from __future__ import annotations

import argparse
import importlib
import logging
import sys
from collections.abc import Sequence

from mpccsas.errors import ConfigError
from nodes.net.lifecycle import CannotConnectError, ExitCode

# subcommand -> (module under nodes/, one-line help); modules expose add_arguments and run
COMMANDS: dict[str, tuple[str, str]] = {
    "demo": ("launch.demo", "closed-loop SUMO highway demo (the main job)"),
    "paper": ("launch.paper", "reproduce the paper's three cases: paper.json and figures"),
    "bench": ("bench.suite", "benchmarks: bench.json"),
    "fleet": ("launch.fleet", "launch a static fleet (base, dummy, vehicles) against a router"),
    "router": ("net.router", "run an embedded zenoh router"),
    "base": ("roles.base", "run a base-station node"),
    "vehicle": ("roles.vehicle", "run a vehicle node"),
    "dummy": ("roles.dummy", "run the dummy-vehicle node"),
    "bridge": ("sumo.bridge", "run the SUMO bridge node"),
    "dpcsas-base": ("roles.dpcsas_base", "run the base station of the DP-CSAS baseline"),
    "dpcsas-vehicle": ("roles.dpcsas_vehicle", "run a vehicle of the DP-CSAS baseline"),
    "keys": ("launch.keys_cmd", "provision key files for a fleet (CA, base, dummy, vehicles) into a folder"),
}

EXIT_INTERRUPTED = 130  # the shell's convention for SIGINT; the others are lifecycle.ExitCode


def build_parser(argv: Sequence[str]) -> tuple[argparse.ArgumentParser, object | None]:
    """The parser; only the chosen subcommand's module is imported (a vehicle process must not
    pay for matplotlib or SUMO), all of them for plain ``mpccsas -h``."""
    chosen = next((a for a in argv if not a.startswith("-")), None)
    parser = argparse.ArgumentParser(
        prog="mpccsas", description="Privacy-preserving consensus speed advisory (MPC-CSAS)"
    )
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    picked = None
    for name, (module, help_text) in COMMANDS.items():
        p = sub.add_parser(name, help=help_text, description=help_text)
        if chosen == name:
            picked = importlib.import_module(f"nodes.{module}")
            picked.add_arguments(p)
    return parser, picked


def main(argv: Sequence[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    parser, module = build_parser(argv)
    args = parser.parse_args(argv)
    assert module is not None  # argparse exits on a missing or unknown command
    logging.basicConfig(
        level=getattr(logging, str(getattr(args, "log_level", "WARNING")).upper(), logging.WARNING),
        format="%(asctime)s %(levelname)s %(name)s: %(message)s",
        stream=sys.stderr,
    )
    try:
        code: int = module.run(args)  # type: ignore[attr-defined]
    except ConfigError as exc:
        print(f"mpccsas {args.command}: configuration error: {exc}", file=sys.stderr)
        return ExitCode.USAGE
    except CannotConnectError as exc:
        print(f"mpccsas {args.command}: {exc}", file=sys.stderr)
        return ExitCode.CANNOT_CONNECT
    except KeyboardInterrupt:
        return EXIT_INTERRUPTED
    return code


if __name__ == "__main__":
    sys.exit(main())
