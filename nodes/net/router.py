"""The embedded zenoh router: a Python zenoh session in router mode (no zenohd needed).

It listens on the given endpoints (default ``tcp/127.0.0.1:7447``, loopback only), optionally
connects to other routers to form a mesh, prints one readiness line once its listeners are bound
(``READY {"node": "router", "zid": ..., "listen": [...], "connect": [...], "pid": ...}``), and
routes until SIGTERM or SIGINT, then closes the session and exits 0.

It declares nothing itself (no subscriber, queryable or token), so it has no callback that could
keep the process alive at exit.

Before zenoh starts its threads it tunes glibc's allocator (:func:`tune_allocator`; off with
``--no-allocator-tuning``): a router whose clients crash and come back held on to about 45 KiB
per killed client session with glibc's defaults (one malloc arena per thread, freed memory kept
in each), 6-13 KiB with one arena and memory returned as soon as it is freed (the soak, README:
+6 % from round 100 to 1,000 of case 3, was +29 %). What is left is zenoh's own.

Used as ``mpccsas router --listen EP`` (the CLI calls :func:`add_arguments` and :func:`run`) or
``python -m nodes.net.router``. Exit codes: see :mod:`nodes.net.lifecycle`.
"""

from __future__ import annotations

import argparse
import ctypes
import ctypes.util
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

# mallopt(3) parameters (glibc's malloc.h).
_M_TRIM_THRESHOLD, _M_MMAP_THRESHOLD, _M_ARENA_MAX = -1, -3, -8
_ALLOCATOR = ((_M_ARENA_MAX, 1), (_M_TRIM_THRESHOLD, 0), (_M_MMAP_THRESHOLD, 32 * 1024))
"""One arena for every thread, the heap's free top returned at once, and blocks of 32 KiB or more
(zenoh's batches) mapped on their own, so a closed session's buffers go back to the system
rather than staying as fragments of a per-thread arena."""


def tune_allocator() -> bool:
    """Apply :data:`_ALLOCATOR` with mallopt; True if glibc took every setting.

    Only effective before the threads it is meant for exist (arenas are made per thread as they
    first allocate), so the router calls it before it opens its session. Elsewhere than glibc
    (musl, macOS) it does nothing and returns False.
    """
    name = ctypes.util.find_library("c")
    if name is None:
        return False
    try:
        mallopt = ctypes.CDLL(name).mallopt
    except (OSError, AttributeError):
        return False
    mallopt.argtypes, mallopt.restype = (ctypes.c_int, ctypes.c_int), ctypes.c_int
    return all(mallopt(param, value) == 1 for param, value in _ALLOCATOR)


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
    parser.add_argument(
        "--allocator-tuning",
        action=argparse.BooleanOptionalAction,
        default=True,
        help="one malloc arena, memory returned when freed: bounds the router's growth when clients "
        "crash and reconnect (default on; see the module docs)",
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
    tuned = tune_allocator() if args.allocator_tuning else False
    with open_session(config) as session:
        # zenoh.open returns only once the listeners are bound (it fails otherwise), so the
        # endpoints accept connections from this point on.
        ready(NODE, zid=str(session.zid()), listen=listen, connect=connect, allocator_tuned=tuned)
        wait_for_stop()  # raises Terminated out of the with block, closing the session


def main(argv: Sequence[str] | None = None) -> int:
    """Parse ``argv`` (default ``sys.argv[1:]``) and run the router; return the exit code."""
    parser = argparse.ArgumentParser(prog="mpccsas router", description=__doc__.split("\n\n")[0])
    add_arguments(parser)
    args = parser.parse_args(argv)
    return run(args)


if __name__ == "__main__":
    sys.exit(main())
