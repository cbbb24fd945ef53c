"""What the DP-CSAS nodes share: decoding a frame for the key it came on, and the liveliness
token of a DP-CSAS vehicle. Any bytes on any key are counted, never raised: ``malformed``
(not a DP-CSAS frame), ``wrong_key`` (a message of a type this key does not carry, or a sender
other than the one the key names), then the machines' own reasons (mpccsas/dpcsas_machines.py)."""

from __future__ import annotations

import time
from typing import Any

import zenoh

from mpccsas import dpcsas_wire as wire
from mpccsas.errors import CodecError
from nodes.net import dpcsas_topics, topics
from nodes.net.runtime import Item, NodeRuntime

LIMIT_KIND = "dpcsas"
"""The key kind whose frame limit (nodes/net/limits.py) every DP-CSAS subscription uses."""


def decode(rt: NodeRuntime, item: Item, kinds: tuple[type, ...], *, keyed: bool) -> wire.DpMessage | None:
    """The message in ``item`` if it is one of ``kinds`` (and, with ``keyed``, its sender is
    the key's last chunk); None after counting why not."""
    try:
        message = wire.decode(item.payload)
    except CodecError as exc:
        rt.count("malformed", f"{item.tag}: {exc}", item.payload)
        return None
    if not isinstance(message, kinds):
        rt.count("wrong_key", f"{type(message).__name__} on {item.tag}", item.payload)
        return None
    if keyed and getattr(message, "sender", None) != topics.last_chunk(item.key):
        rt.count("wrong_key", f"{item.tag} from {getattr(message, 'sender', None)} on another's key", item.payload)
        return None
    return message


def declare_member(rt: NodeRuntime) -> Any:
    """The vehicle's token (hold the returned object: a dropped token is undeclared at once).
    Declare it after the subscriptions: whoever sees it can count on them."""
    return rt.session.liveliness().declare_token(dpcsas_topics.member(rt.zone, rt.keys.identity.node_id))


def watch_members(rt: NodeRuntime, tag: str = "member") -> Any:
    """DP-CSAS vehicles' tokens as control items tagged ``tag`` (present ones included); hold
    the returned subscriber."""
    inbox = rt.inbox

    def on_token(sample: zenoh.Sample) -> None:
        kind = "delete" if sample.kind == zenoh.SampleKind.DELETE else "put"
        inbox.put_control(Item(tag, str(sample.key_expr), b"", time.time(), kind))

    return rt.session.liveliness().declare_subscriber(dpcsas_topics.member(rt.zone), on_token, history=True)
