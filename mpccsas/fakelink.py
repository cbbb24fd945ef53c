"""An in-memory link that runs whole rounds between role machines, through real bytes.

Every message is packed (codec + signature, MAC or sealing) by its sender's keyring and unpacked by
the receiver's, exactly as over zenoh, so the unit tests and the paper experiment exercise the
full stack without a network. Delivery order can be shuffled by an injected Generator to show
that arrival order does not matter, and the vehicle-to-vehicle hop (shares, group keys, nacks)
can lose frames at a given rate; time then advances from one machine deadline to the next, so
the nacks and resends that recover a lost frame run as they would on a real clock.
"""

from __future__ import annotations

from collections import Counter, deque
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field

import numpy as np

from .auth import Identity, KeyDirectory, Keyring
from .basestation import BaseStationMachine
from .errors import MpccsasError
from .events import Accepted, Advice, Clipped, Decided, Output, Refused, Rejected, RoundFailed
from .graph import Digraph
from .messages import Abort, Aggregate, Announce, GroupKey, Message, Nack, Result, Seat, Share, kind_of
from .vehicle import ParticipantMachine


@dataclass(slots=True)
class RoundOutcome:
    decided: Decided | None = None
    advice: dict[str, Advice] = field(default_factory=dict)
    failed: list[RoundFailed] = field(default_factory=list)
    rejected: list[Rejected] = field(default_factory=list)
    refused: dict[str, Refused] = field(default_factory=dict)
    clipped: dict[str, int] = field(default_factory=dict)
    transcripts: dict[str, list[Accepted]] = field(default_factory=dict)
    """Per party, what it accepted (machines with ``transcript`` set)."""
    bytes_by_kind: Counter[str] = field(default_factory=Counter)
    messages_by_kind: Counter[str] = field(default_factory=Counter)
    lost_by_kind: Counter[str] = field(default_factory=Counter)
    """Frames the lossy V2V hop dropped (``loss``), by kind."""
    ended_at: float = 0.0
    """The link's clock when the round ended (its start plus the waits for nacks)."""


def make_keyrings(ids: Iterable[str], rng: np.random.Generator, zone: str = "zone-0") -> dict[str, Keyring]:
    """Keyrings for ``ids`` in ``zone`` that all know each other (seeded, for tests and experiments)."""
    directory = KeyDirectory()
    identities = {i: Identity.from_seed(i, rng.bytes(32)) for i in ids}
    for i, ident in identities.items():
        directory.add(i, ident.public_key)
    return {i: Keyring(ident, directory, zone) for i, ident in identities.items()}


class FakeLink:
    """Routes packed messages between a base station and participants (vehicles, dummy)."""

    def __init__(
        self,
        base: BaseStationMachine,
        keyrings: dict[str, Keyring],
        participants: dict[str, ParticipantMachine],
        *,
        shuffle: np.random.Generator | None = None,
        loss: float = 0.0,
        loss_rng: np.random.Generator | None = None,
        drop: Callable[[str, Message], bool] | None = None,
    ) -> None:
        if not 0.0 <= loss < 1.0 or (loss and loss_rng is None):
            raise ValueError("loss must be in [0, 1) and a loss needs a loss_rng")
        self.base = base
        if base.sealer is None:  # the base station's own key opens its members' notices
            base.sealer = keyrings[base.base_id]
        self.keyrings = keyrings
        self.participants = participants
        self._shuffle = shuffle
        self._loss = loss
        self._loss_rng = loss_rng
        self.drop = drop
        """Frames for which ``drop(recipient, message)`` holds are lost (tests: a missed result)."""
        self._queue: deque[tuple[str, bytes]] = deque()

    def _post(self, sender: str, message: Message, outcome: RoundOutcome) -> None:
        kind = kind_of(message).value
        if isinstance(message, Announce):
            return  # the members take it from their seats; the broadcast is for observers
        if isinstance(message, (Result, Abort)):
            # Each seated node gets its own MAC'd copy, as over the network.
            for t in self.base.seated(message.round_id):
                data = self.keyrings[sender].pack_for(message, t)
                outcome.bytes_by_kind[kind] += len(data)
                outcome.messages_by_kind[kind] += 1
                if self.drop is not None and self.drop(t, message):
                    outcome.lost_by_kind[kind] += 1
                    continue
                self._queue.append((t, data))
            return
        data = self.keyrings[sender].pack(message)
        if isinstance(message, (Share, GroupKey, Nack)):
            targets = [message.recipient]
        elif isinstance(message, Seat):
            targets = [message.node]
        elif isinstance(message, Aggregate):
            targets = [self.base.base_id]
        v2v = isinstance(message, (Share, GroupKey, Nack))
        for t in targets:
            outcome.bytes_by_kind[kind] += len(data)
            outcome.messages_by_kind[kind] += 1
            lost = v2v and self._loss and self._loss_rng is not None and self._loss_rng.random() < self._loss
            if lost or (self.drop is not None and self.drop(t, message)):
                outcome.lost_by_kind[kind] += 1
                continue
            self._queue.append((t, data))

    def _emit(self, sender: str, outputs: list[Output], outcome: RoundOutcome) -> None:
        for o in outputs:
            if isinstance(o, Advice):
                outcome.advice[sender] = o
            elif isinstance(o, Decided):
                outcome.decided = o
            elif isinstance(o, RoundFailed):
                outcome.failed.append(o)
            elif isinstance(o, Rejected):
                outcome.rejected.append(o)
            elif isinstance(o, Refused):
                outcome.refused[sender] = o
            elif isinstance(o, Clipped):
                outcome.clipped[sender] = o.points
            elif isinstance(o, Accepted):
                outcome.transcripts.setdefault(sender, []).append(o)
            else:
                self._post(sender, o, outcome)

    def inject(self, recipient: str, data: bytes) -> None:
        """Queue raw bytes for ``recipient`` (tests use it for malformed and forged frames)."""
        self._queue.append((recipient, data))

    def run_round(self, members: Iterable[str], graph: Digraph, now: float = 0.0, epoch: int = 0) -> RoundOutcome:
        """One round to its end: delivered at ``now`` while nothing is lost; otherwise the clock
        moves to each next deadline (nacks, then the timeout) until the base station decides
        or aborts."""
        outcome = RoundOutcome()
        self._emit(self.base.base_id, self.base.start_round(members, graph, now, epoch=epoch), outcome)
        return self._finish(now, outcome)

    def run_refined(
        self, members: Iterable[str], graph: Digraph, now: float = 0.0, epoch: int = 0, *,
        refine_graph: Digraph | None = None, between: Callable[[], None] | None = None,
    ) -> tuple[RoundOutcome, RoundOutcome | None]:  # fmt: skip
        """A round and, if it was decided and the zone refines, its refinement round (over
        ``refine_graph``, default ``graph``). ``between`` runs in between (tests use it to lose a
        result or drop a member). Returns both outcomes (None: no refinement was started)."""
        first = self.run_round(members, graph, now, epoch)
        if between is not None:
            between()
        if not self.base.refinable():
            return first, None
        second = RoundOutcome()
        now = first.ended_at
        outputs = self.base.start_refinement(refine_graph or graph, now, epoch=epoch)
        self._emit(self.base.base_id, outputs, second)
        return first, self._finish(now, second)

    def _finish(self, now: float, outcome: RoundOutcome) -> RoundOutcome:
        self.drain(now, outcome)
        while self.base.in_progress():
            waits = [d for p in self.participants.values() if (d := p.deadline()) is not None]
            base_deadline = self.base.deadline()
            if base_deadline is not None:
                waits.append(base_deadline)
            # Just past the earliest deadline: a deadline passes strictly after its instant.
            now = max(now, min(waits)) + 1e-6
            for pid, machine in self.participants.items():
                self._emit(pid, machine.tick(now), outcome)
            self._emit(self.base.base_id, self.base.tick(now), outcome)
            self.drain(now, outcome)
        outcome.ended_at = now
        return outcome

    def drain(self, now: float, outcome: RoundOutcome) -> None:
        """Deliver until the queue is empty; rejections become Rejected entries, never raise."""
        while self._queue:
            if self._shuffle is not None and len(self._queue) > 1:
                self._queue.rotate(-int(self._shuffle.integers(len(self._queue))))
            recipient, data = self._queue.popleft()
            try:
                sender, message = self.keyrings[recipient].unpack(data)
                if recipient == self.base.base_id:
                    outputs = self.base.handle(message, now, sender)
                else:
                    outputs = self.participants[recipient].handle(message, now, sender)
            except MpccsasError as exc:
                # Round and sender of a frame that failed to decode are unknown: -1 and "?".
                outcome.rejected.append(Rejected(-1, "?", f"at {recipient}: {exc}"))
                continue
            self._emit(recipient, outputs, outcome)
