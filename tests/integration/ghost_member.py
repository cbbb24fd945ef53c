"""A ghost member, as a real zenoh client: ``python -m tests.integration.ghost_member``.

It declares the member token of a certified vehicle whose process is not running and serves that
vehicle's genuine certificate (public: any node can fetch it), which is all a base station used to
seat a member. What it cannot do is sign with the vehicle's key: it reads the key file only for
the certificate and throws the signing key away.

``--mode forge``: it answers the base's check-in challenges with a signature by a key of its own
(the id's name, not its certified key). ``--mode silent``: it declares no check-in queryable, so
the challenges go unanswered.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import zenoh

from mpccsas import checkin
from mpccsas.auth import Identity, KeyDirectory, Keyring
from nodes.net import keys as keyfiles
from nodes.net import lifecycle, topics, zconfig


def main(argv: list[str]) -> int:
    parser = argparse.ArgumentParser(prog="python -m tests.integration.ghost_member")
    parser.add_argument("--key", type=Path, required=True, help="the absent vehicle's key file (its certificate only)")
    parser.add_argument("--mode", choices=("forge", "silent"), required=True)
    parser.add_argument("--zone", default="zone-0")
    parser.add_argument("--base-id", default="base")
    parser.add_argument("--connect", required=True)
    args = parser.parse_args(argv)
    log = lifecycle.setup_logging("WARNING", node="ghost")
    lifecycle.install_signal_handlers()
    genuine = keyfiles.load(args.key)
    node_id, cert = genuine.identity.node_id, genuine.cert
    del genuine  # the ghost holds the public certificate, never the key
    own = Identity.generate(node_id)
    forger = Keyring(own, KeyDirectory(), args.zone)

    def body() -> int:
        with lifecycle.open_session(zconfig.build_config(zconfig.client_options([args.connect]))) as session:
            held: list[object] = []

            def on_cert(query: zenoh.Query) -> None:
                query.reply(query.key_expr, cert)

            def on_challenge(query: zenoh.Query) -> None:
                nonce = query.payload.to_bytes() if query.payload is not None else b""
                if len(nonce) == checkin.NONCE_BYTES:
                    query.reply(query.key_expr, checkin.answer(forger, args.base_id, nonce))

            held.append(session.declare_queryable(topics.cert(args.zone, node_id), on_cert))
            if args.mode == "forge":
                held.append(session.declare_queryable(topics.checkin(args.zone, node_id), on_challenge))
            held.append(session.liveliness().declare_token(topics.member(args.zone, node_id)))
            lifecycle.ready("ghost", id=node_id, mode=args.mode)
            lifecycle.wait_for_stop()

    return lifecycle.run_node(body, log=log)


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
