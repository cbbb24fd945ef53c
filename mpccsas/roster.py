"""The round's roster: a Merkle commitment to who takes part and who shares with whom.

The base station's announce is one signed frame of constant size; what each contributor needs
of the member set and the graph (its own out- and in-neighbours) comes in its own *seat*. The
announce carries the Merkle root of the roster, so a seat is authenticated by a path of log2(N)
digests instead of a signature, and the base station commits to one roster for everybody: it
cannot seat a member differently in two copies.

Leaf ``i`` (contributors in ascending id order, the dummy last if the graph uses it) is
``H(b"leaf" | u32 i | id | detail)`` with ``detail = H(b"detail" | out ids | in ids)``, so a seat
can also prove where another contributor sits (its index, id and detail digest) without
revealing that contributor's neighbours: that is how a member checks its out-neighbours against
the zone's configured topology. Interior nodes are ``H(b"node" | left | right)``; an odd node
is carried up unchanged.
"""

from __future__ import annotations

import hashlib
from collections.abc import Sequence

DIGEST_BYTES = 32


def _h(*parts: bytes) -> bytes:
    return hashlib.blake2b(b"".join(parts), digest_size=DIGEST_BYTES).digest()


def _ids(ids: Sequence[str]) -> bytes:
    return b"".join(len(raw).to_bytes(1, "little") + raw for raw in (i.encode("ascii") for i in ids))


def detail(out: Sequence[str], ins: Sequence[str]) -> bytes:
    """The digest of a contributor's out- and in-neighbours (as the seat lists them)."""
    return _h(b"detail\0", len(out).to_bytes(4, "little"), _ids(out), _ids(ins))


def leaf(index: int, node: str, detail_digest: bytes) -> bytes:
    return _h(b"leaf\0", index.to_bytes(4, "little"), _ids([node]), detail_digest)


def members_digest(members: Sequence[str]) -> bytes:
    """The digest of the member list (the group key's leader gets the list and checks it)."""
    return _h(b"members\0", len(members).to_bytes(4, "little"), _ids(members))


def _parent(left: bytes, right: bytes) -> bytes:
    return hashlib.blake2b(b"node\0" + left + right, digest_size=DIGEST_BYTES).digest()


class Tree:
    """The Merkle tree over ``leaves``: its root and each leaf's path."""

    def __init__(self, leaves: Sequence[bytes]) -> None:
        if not leaves:
            raise ValueError("a roster has at least one leaf")
        self.levels: list[list[bytes]] = [list(leaves)]
        while len(self.levels[-1]) > 1:
            row = self.levels[-1]
            up = [_parent(row[k], row[k + 1]) for k in range(0, len(row) - 1, 2)]
            if len(row) % 2:
                up.append(row[-1])
            self.levels.append(up)

    @property
    def root(self) -> bytes:
        return self.levels[-1][0]

    def path(self, index: int) -> tuple[bytes, ...]:
        """The sibling digests from leaf ``index`` up (a carried-up odd node has none)."""
        out = []
        for row in self.levels[:-1]:
            sibling = index ^ 1
            if sibling < len(row):
                out.append(row[sibling])
            index //= 2
        return tuple(out)


def root_from(leaf_digest: bytes, index: int, size: int, path: Sequence[bytes]) -> bytes | None:
    """The root that ``path`` leads to from ``leaf_digest`` at ``index`` of ``size`` leaves, or
    None if the path has the wrong length for that position."""
    if not 0 <= index < size:
        return None
    node, k, width = leaf_digest, index, size
    steps = iter(path)
    while width > 1:
        sibling = k ^ 1
        if sibling < width:
            step = next(steps, None)
            if step is None:
                return None
            node = _parent(step, node) if k % 2 else _parent(node, step)
        k, width = k // 2, (width + 1) // 2
    if next(steps, None) is not None:
        return None
    return node
