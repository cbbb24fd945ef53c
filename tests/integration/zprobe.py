"""A probe client that takes every zenoh flag the nodes take (``--zenoh-config``, ``--cfg``, ...).

``tests.integration.procs`` has the plain probe; this one exists for the deployment tests, which
need a client built from a JSON5 config file (TLS, ACL identities) exactly as a node builds it,
through :mod:`nodes.net.zconfig`. Run as ``python -m tests.integration.zprobe ACTION ...``:

- ``sub KEY [KEY ...] [--token T]``: subscribe to every KEY (one subscriber each: samples of
  different subscribers may be printed out of order; use one wildcard KEY where order matters),
  then declare liveliness token T,
  print the ready line, then one ``EVENT {"event": "sample", "key": ..., "payload": ...}`` line
  per sample (binary payloads are decoded with replacement characters; ``size`` is exact),
  until stopped.
- ``pub KEY=PAYLOAD [KEY=PAYLOAD ...] [--wait-token T]``: optionally wait until a liveliness token
  matching T exists, print the ready line, put each payload in order (congestion control BLOCK,
  one session, one link: the router receives them in this order), print ``EVENT sent`` for each,
  then exit 0.
- ``watch KEY``: subscribe to liveliness under KEY (with history), print the ready line, then one
  ``EVENT {"event": "alive" | "gone", "key": ...}`` line per change, until stopped.

Like the nodes, the probe exits 3 when it cannot reach the router (a TLS handshake the router
refuses ends the same way) and 2 on a configuration error.
"""

from __future__ import annotations

import argparse
import json
import queue
import sys
from collections.abc import Sequence
from typing import Any

from nodes.launch.procs import EVENT_PREFIX
from nodes.net import zconfig


def _emit(event: str, **fields: Any) -> None:
    sys.stdout.write(EVENT_PREFIX + json.dumps({"event": event, **fields}, sort_keys=True) + "\n")
    sys.stdout.flush()


def _run(args: argparse.Namespace) -> int:
    import zenoh  # not imported by the test process, which only reads this module's output

    from nodes.net.lifecycle import install_signal_handlers, open_session, ready

    config = zconfig.build_config(zconfig.options_from_args(args, mode="client"))
    install_signal_handlers()
    with open_session(config) as session:
        if args.action == "sub":
            inbox: queue.SimpleQueue[tuple[str, bytes]] = queue.SimpleQueue()

            def on_sample(sample: zenoh.Sample) -> None:
                # No zenoh call in a callback: hand the sample to the main loop.
                inbox.put((str(sample.key_expr), sample.payload.to_bytes()))

            subs = [session.declare_subscriber(key, on_sample) for key in args.keys]
            # Token after the subscriptions: whoever sees it through the same router can publish.
            token = session.liveliness().declare_token(args.token) if args.token else None
            ready("zprobe-sub", keys=args.keys, token=args.token)
            while True:
                try:
                    key, payload = inbox.get(timeout=0.5)
                except queue.Empty:
                    continue
                text = payload.decode("utf-8", errors="replace")  # node payloads are msgpack
                _emit("sample", key=key, payload=text, size=len(payload))
            del subs, token  # unreachable; keeps the declarations referenced for the loop's life
        if args.action == "watch":
            changes = session.liveliness().declare_subscriber(args.key, zenoh.handlers.FifoChannel(1024), history=True)
            ready("zprobe-watch", key=args.key)
            for change in changes:
                _emit("alive" if change.kind == zenoh.SampleKind.PUT else "gone", key=str(change.key_expr))
        puts = [item.partition("=") for item in args.puts]
        if any(not sep or not key for key, sep, _ in puts):
            print(f"zprobe pub: each put is KEY=PAYLOAD, got {args.puts}", file=sys.stderr)
            return 2
        if args.wait_token:
            watch = session.liveliness().declare_subscriber(
                args.wait_token, zenoh.handlers.FifoChannel(64), history=True
            )
            first = watch.recv()
            _emit("token", key=str(first.key_expr))
        ready("zprobe-pub", puts=len(puts))
        for key, _, payload in puts:
            session.put(key, payload.encode(), congestion_control=zenoh.CongestionControl.BLOCK)
            _emit("sent", key=key, payload=payload)
    return 0


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="python -m tests.integration.zprobe")
    actions = parser.add_subparsers(dest="action", required=True)
    sub = actions.add_parser("sub", help="print every sample on the KEYs")
    sub.add_argument("keys", nargs="+", metavar="KEY")
    sub.add_argument("--token", help="liveliness token to declare once subscribed")
    watch = actions.add_parser("watch", help="print liveliness changes under KEY")
    watch.add_argument("key")
    pub = actions.add_parser("pub", help="put each KEY=PAYLOAD in order, then exit")
    pub.add_argument("puts", nargs="+", metavar="KEY=PAYLOAD")
    pub.add_argument("--wait-token", help="first wait for a liveliness token matching this")
    for p in (sub, watch, pub):
        zconfig.add_zenoh_arguments(p, listen=False, default_connect=[zconfig.DEFAULT_ROUTER_ENDPOINT])
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    from nodes.net.lifecycle import run_node, setup_logging

    args = build_parser().parse_args(argv)
    log = setup_logging("INFO", node=f"zprobe-{args.action}")
    return run_node(lambda: _run(args), log=log)


if __name__ == "__main__":
    sys.exit(main())
