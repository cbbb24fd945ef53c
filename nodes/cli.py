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

# subcommand -> (module under nodes/, one-line help); modules expose add_arguments and run
COMMANDS: dict[str, tuple[str, str]] = {
    "demo": ("demo", "closed-loop SUMO highway demo (the main job)"),
    "paper": ("paper", "reproduce the paper's three cases: paper.json and figures"),
    "bench": ("bench", "benchmarks: bench.json"),
    "fleet": ("fleet", "launch a static fleet (base, dummy, vehicles) against a router"),
    "router": ("router", "run an embedded zenoh router"),
    "base": ("base", "run a base-station node"),
    "vehicle": ("vehicle", "run a vehicle node"),
    "dummy": ("dummy", "run the dummy-vehicle node"),
    "bridge": ("bridge", "run the SUMO bridge node"),
}

EXIT_OK, EXIT_FAILURE, EXIT_USAGE, EXIT_UNREACHABLE, EXIT_INTERRUPTED = 0, 1, 2, 3, 130


def _available() -> dict[str, object]:
    mods: dict[str, object] = {}
    for name, (module, _) in COMMANDS.items():
        try:
            mods[name] = importlib.import_module(f"nodes.{module}")
        except ModuleNotFoundError as exc:
            if exc.name != f"nodes.{module}":
                raise
    return mods


def build_parser() -> tuple[argparse.ArgumentParser, dict[str, object]]:
    parser = argparse.ArgumentParser(
        prog="mpccsas", description="Privacy-preserving consensus speed advisory (MPC-CSAS)"
    )
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    mods = _available()
    for name, mod in mods.items():
        p = sub.add_parser(name, help=COMMANDS[name][1], description=COMMANDS[name][1])
        mod.add_arguments(p)  # type: ignore[attr-defined]
    return parser, mods


def main(argv: Sequence[str] | None = None) -> int:
    parser, mods = build_parser()
    args = parser.parse_args(argv)
    logging.basicConfig(
        level=getattr(logging, str(getattr(args, "log_level", "WARNING")).upper(), logging.WARNING),
        format="%(asctime)s %(levelname)s %(name)s: %(message)s",
        stream=sys.stderr,
    )
    try:
        code: int = mods[args.command].run(args)  # type: ignore[attr-defined]
    except ConfigError as exc:
        print(f"mpccsas {args.command}: configuration error: {exc}", file=sys.stderr)
        return EXIT_USAGE
    except KeyboardInterrupt:
        return EXIT_INTERRUPTED
    return code


if __name__ == "__main__":
    sys.exit(main())
