"""How large a frame on each key kind may be: one table, checked before anything is decoded.

Every subscriber callback looks up its key kind here and drops (and counts) a larger frame
before it is copied into the node's inbox; zenoh's own receive limit
(``transport/link/rx/max_message_size``) is set to :data:`ZENOH_MAX_MESSAGE_BYTES` so a frame
larger than any kind's limit never leaves the link layer. The figures follow from the core's
maxima (messages.MAX_MEMBERS ids, MAX_GRID grid points, codec.MAX_FRAME_BYTES); they are
written out rather than imported so that the router, which needs only this table, does not
import numpy (whose threads start at import, before the router masks its stop signals).
tests/unit/test_layers.py checks them against the core.
"""

from __future__ import annotations

_KIB = 1024
_MIB = 1024 * _KIB
MAX_FRAME_BYTES = 4 * _MIB
"""= mpccsas.codec.MAX_FRAME_BYTES."""
MAX_VECTOR_BYTES = 8 * 10_000
"""= mpccsas.codec.MAX_VECTOR_BYTES (8 bytes per grid point, messages.MAX_GRID points)."""

FRAME_LIMITS: dict[str, int] = {
    # protocol frames (codec envelopes)
    "announce": 4 * _KIB,  # the round's terms and the roster root: constant size
    "seat": MAX_FRAME_BYTES,  # a leader's member list, or a complete graph's places
    "result": 64 * _KIB,  # the tied positions (at most MAX_GRID)
    "share": MAX_VECTOR_BYTES + 4 * _KIB,  # one sealed vector, its header and envelope
    "aggregate": MAX_VECTOR_BYTES + 4 * _KIB,
    "groupkey": 4 * _KIB,  # 32 sealed bytes, a binding header and an envelope
    "nack": 4 * _KIB,  # a sealed binding header and an envelope
    "dpcsas": 512,  # = mpccsas.dpcsas_wire.MAX_DP_FRAME: the DP-CSAS baseline's plain frames
    # signed reports (nodes/net/reports.py)
    "graph": 2 * _MIB,
    "positions": 2 * _MIB,
    "report": 64 * _KIB,
    "advice": 4 * _KIB,
    # certificates (mpccsas/certs.py: id, role, 32-byte key, 64-byte signature)
    "cert": 1 * _KIB,
    # check-in (mpccsas/checkin.py): a 32-byte nonce in the query, a 64-byte signature in the reply
    "checkin": 256,
}
"""Largest accepted frame, in bytes, by key kind."""

ZENOH_MAX_MESSAGE_BYTES = max(FRAME_LIMITS.values())
"""zenoh's per-message receive limit on every node's links (zenoh's default is 1 GiB)."""


def limit(kind: str) -> int:
    """The frame limit of ``kind`` (KeyError for a kind nobody subscribes to: a bug)."""
    return FRAME_LIMITS[kind]
