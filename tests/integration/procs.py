"""Real processes for integration tests: spawn, wait for readiness, stop, and a probe client.

Harness (nodes/launch/procs.py, shared with the launcher; no zenoh in the test process):

- :func:`spawn` starts a child in its own process group (``start_new_session=True``) with stdout
  and stderr on pipes, each drained by a reader thread, so a chatty child never blocks and the
  test can wait on what it printed.
- :meth:`Proc.wait_ready` / :meth:`Proc.wait_line` block on a condition variable fed by the
  reader thread, with a deadline: no sleeps. They fail with :class:`ProcError`, carrying the
  child's stderr tail, as soon as the child closes stdout (it exited) or the deadline passes.
- :meth:`Proc.stop` sends SIGTERM to the whole group, waits, then SIGKILLs the group.
- :class:`ProcSet` remembers what it spawned so a fixture can stop everything at teardown.

Probe (``python -m tests.integration.procs probe ...``): a minimal zenoh client the tests drive
from outside, so the test process itself never opens a zenoh session (a session in the pytest
process would risk the exit hang, and forking after opening one hangs the child). Each probe
prints the readiness line of :mod:`nodes.net.lifecycle` and then one ``EVENT {json}`` line per thing
it observes.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from collections.abc import Sequence
from typing import Any

from nodes.launch.procs import (  # re-exported: the harness lives in nodes/ (the launcher uses it too)
    EVENT_PREFIX,
    Proc,
    ProcError,
    ProcSet,
    free_port,
    python_argv,
    spawn,
)

__all__ = ["EVENT_PREFIX", "Proc", "ProcError", "ProcSet", "free_port", "python_argv", "spawn"]


def _emit(event: str, **fields: Any) -> None:
    sys.stdout.write(EVENT_PREFIX + json.dumps({"event": event, **fields}, sort_keys=True) + "\n")
    sys.stdout.flush()


def _probe(args: argparse.Namespace) -> int:
    # Imported here so the test process, which imports this module, does not need a session.
    import zenoh

    from nodes.net import zconfig
    from nodes.net.lifecycle import install_signal_handlers, open_session, ready, wait_for_stop

    options = zconfig.client_options(args.connect, connect_timeout_ms=args.connect_timeout_ms)
    config = zconfig.build_config(options)
    install_signal_handlers()
    with open_session(config) as session:
        liveliness = session.liveliness()
        if args.action == "sub":
            sub = session.declare_subscriber(args.key, zenoh.handlers.FifoChannel(1024))
            # Token after subscriber: whoever sees the token, through the same router, already
            # has the subscription routed.
            # Held in a local for the life of the loop: a dropped token is undeclared at once.
            _token = liveliness.declare_token(args.token) if args.token else None
            ready("probe-sub", key=args.key, token=args.token)
            for sample in sub:
                if args.sizes:  # binary frames: their size and first 8 bytes, not the payload
                    data = sample.payload.to_bytes()
                    _emit("sample", key=str(sample.key_expr), size=len(data), head=data[:8].hex())
                else:
                    _emit("sample", key=str(sample.key_expr), payload=sample.payload.to_string())
        elif args.action == "pub":
            pub = session.declare_publisher(args.key, congestion_control=zenoh.CongestionControl.BLOCK)
            if args.wait_token:
                watch = liveliness.declare_subscriber(args.wait_token, zenoh.handlers.FifoChannel(64), history=True)
                first = watch.recv()
                _emit("token", key=str(first.key_expr), kind=str(first.kind))
            ready("probe-pub", key=args.key)
            pub.put(args.payload.encode(), encoding=zenoh.Encoding("text/plain"))
            _emit("sent", key=args.key, payload=args.payload)
        elif args.action == "token":
            _token = liveliness.declare_token(args.key)
            ready("probe-token", key=args.key)
            wait_for_stop()
        elif args.action == "watch":
            watch = liveliness.declare_subscriber(args.key, zenoh.handlers.FifoChannel(1024), history=True)
            ready("probe-watch", key=args.key)
            for sample in watch:
                alive = sample.kind == zenoh.SampleKind.PUT
                _emit("alive" if alive else "gone", key=str(sample.key_expr), t=time.time())
    return 0


def _probe_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="python -m tests.integration.procs probe")
    parser.add_argument("--connect", action="append", required=True, metavar="ENDPOINT")
    parser.add_argument("--connect-timeout-ms", type=int, default=None)
    actions = parser.add_subparsers(dest="action", required=True)
    sub = actions.add_parser("sub", help="print every sample on KEY")
    sub.add_argument("key")
    sub.add_argument("--token", help="liveliness token to declare once subscribed")
    sub.add_argument("--sizes", action="store_true", help="print each sample's size and first 8 bytes (hex)")
    pub = actions.add_parser("pub", help="put PAYLOAD on KEY once (BLOCK), then exit")
    pub.add_argument("key")
    pub.add_argument("payload")
    pub.add_argument("--wait-token", help="first wait for a liveliness token matching this")
    token = actions.add_parser("token", help="hold a liveliness token on KEY until stopped")
    token.add_argument("key")
    watch = actions.add_parser("watch", help="print liveliness changes under KEY")
    watch.add_argument("key")
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """``probe ...``: run the probe client (see :func:`_probe_parser`); returns the exit code."""
    from nodes.net.lifecycle import run_node, setup_logging

    args = list(sys.argv[1:] if argv is None else argv)
    if not args or args[0] != "probe":
        print("usage: python -m tests.integration.procs probe ...", file=sys.stderr)
        return 2
    parsed = _probe_parser().parse_args(args[1:])
    log = setup_logging("INFO", node=f"probe-{parsed.action}")
    return run_node(lambda: _probe(parsed), log=log)


if __name__ == "__main__":
    sys.exit(main())
