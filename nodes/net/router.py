"""The embedded zenoh router: a Python zenoh session in router mode (no zenohd needed).

It listens on the given endpoints (default ``tcp/127.0.0.1:7447``, loopback only), optionally
connects to other routers to form a mesh, prints one readiness line once its listeners are bound
(``READY {"node": "router", "zid": ..., "listen": [...], "connect": [...], "pid": ...}``), and
routes until SIGTERM or SIGINT, then closes the session and exits 0.

It declares nothing itself (no subscriber, queryable or token), so it has no callback that could
keep the process alive at exit.

Used as ``mpccsas router --listen EP`` (the CLI calls :func:`add_arguments` and :func:`run`) or
``python -m nodes.net.router``. Exit codes: see :mod:`nodes.net.lifecycle`.
"""

from __future__ import annotations

import argparse
import json
import sys
from collections.abc import Sequence
from typing import NoReturn

from nodes.net import zconfig
from nodes.net.lifecycle import (
    LOG_LEVELS,
    install_signal_handlers,
    open_session,
    ready,
    run_node,
    setup_logging,
    wait_for_stop,
)

NODE = "router"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Add the router's options to ``parser`` (a top-level parser or a subcommand's)."""
    zconfig.add_zenoh_arguments(
        parser,
        listen=True,
        connect=True,
        default_listen=(zconfig.DEFAULT_ROUTER_ENDPOINT,),
    )
    parser.add_argument(
        "--log-level",
        default="INFO",
        type=str.upper,
        choices=LOG_LEVELS,
        help="Python log level on stderr (default INFO)",
    )


def run(args: argparse.Namespace) -> int:
    """Run the router with parsed ``args`` until a stop signal; return the exit code.

    Returns 0 after SIGTERM/SIGINT, 2 on a configuration error, 3 if a listen endpoint cannot be
    bound (or a mesh peer cannot be reached within ``--connect-timeout-ms``).
    """
    log = setup_logging(args.log_level, node=NODE)
    return run_node(lambda: _serve(args), log=log)


def _serve(args: argparse.Namespace) -> NoReturn:
    options = zconfig.options_from_args(args, mode="router")
    config = zconfig.build_config(options)
    listen = json.loads(config.get_json("listen/endpoints"))
    connect = json.loads(config.get_json("connect/endpoints"))
    install_signal_handlers()
    with open_session(config) as session:
        # zenoh.open returns only once the listeners are bound (it fails otherwise), so the
        # endpoints accept connections from this point on.
        ready(NODE, zid=str(session.zid()), listen=listen, connect=connect)
        wait_for_stop()  # raises Terminated out of the with block, closing the session


def main(argv: Sequence[str] | None = None) -> int:
    """Parse ``argv`` (default ``sys.argv[1:]``) and run the router; return the exit code."""
    parser = argparse.ArgumentParser(prog="mpccsas router", description=__doc__.split("\n\n")[0])
    add_arguments(parser)
    args = parser.parse_args(argv)
    return run(args)


if __name__ == "__main__":
    sys.exit(main())
