"""Check-in: a member token is worth nothing until its holder proves the member's key.

Anyone on the router can declare ``member/<id>`` for a vehicle that is not there and serve that
vehicle's public certificate (it is public). So the base station seats a token holder only after a
fresh challenge: it sends a random nonce to the id, and the holder answers with an Ed25519
signature, by the certified key of that id, over::

    signing_context("checkin", zone) | u8 len | base id | u8 len | member id | nonce (32 bytes)

The context binds the zone (a signature for another zone's base is no answer here), the base id
(the member signs for the base it means to join: a base that replays an answer to another fails),
the member id (an answer of another vehicle is no answer for this one) and the nonce (an answer to
an earlier challenge is no answer to this one). A vehicle signs any nonce it is sent; what it
signs says only "I, member, hold my key now and mean to join base in zone", which an honest
vehicle that answers would say anyway.

:class:`CheckIns` is the base station's book of open challenges: one per id at a time, a bounded
number of answers examined each, an unanswered challenge counted as a miss and asked again after a
back-off, an id given up after ``max_misses`` until its token comes again. No I/O and no clock:
nonces and ``now`` come from the caller.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from enum import Enum

from .auth import Keyring
from .binding import encode_field
from .errors import AuthError

NONCE_BYTES = 32
KIND = "checkin"
CHALLENGE_TIMEOUT_S = 0.5
"""How long a challenge waits for a valid answer (a loopback query is answered in ~1 ms)."""
RETRY_S = (0.25, 5.0)
"""Back-off after an unanswered challenge: the first figure, doubling up to the second."""
MAX_MISSES = 5
"""Unanswered challenges of one id before it is given up (0.25 + 0.5 + 1 + 2 s of back-off: a
vehicle slow to answer on a loaded machine is still admitted)."""
MAX_ANSWERS = 64
"""Answers examined per challenge (each costs a signature check); a squatter's flood stops there."""


def challenge_body(base_id: str, member_id: str, nonce: bytes) -> bytes:
    """The bytes a member signs (after the ``checkin`` signing context of its zone).

    Raises:
        ValueError: a nonce that is not NONCE_BYTES bytes, or an id that is not 1..255 ASCII bytes.
    """
    if type(nonce) is not bytes or len(nonce) != NONCE_BYTES:
        raise ValueError(f"a check-in nonce is {NONCE_BYTES} bytes")
    return encode_field(base_id) + encode_field(member_id) + nonce


def answer(keyring: Keyring, base_id: str, nonce: bytes) -> bytes:
    """Our answer to ``base_id``'s challenge ``nonce`` in our keyring's zone: a signature.

    Raises:
        ValueError: as :func:`challenge_body` (a nonce of the wrong size: send no answer).
    """
    return keyring.sign(KIND, challenge_body(base_id, keyring.identity.node_id, nonce))


def verify(keyring: Keyring, member_id: str, nonce: bytes, signature: bytes) -> None:
    """Check that ``signature`` is ``member_id``'s answer to our (the keyring's id is the base's)
    challenge ``nonce`` in our zone, by the key the directory holds for it.

    Raises:
        AuthError: no key for ``member_id``, or a signature that is not its answer.
    """
    base_id = keyring.identity.node_id
    keyring.verify(member_id, KIND, challenge_body(base_id, member_id, nonce), signature)


class Verdict(Enum):
    ADMIT = "admit"
    """The answer verifies: the id may be seated."""
    INVALID = "invalid"
    """An answer to an open challenge that does not verify (count it: ``auth``)."""
    IGNORED = "ignored"
    """No challenge of this id is open, or its answers are used up: nothing to check."""


@dataclass(slots=True)
class _Open:
    nonce: bytes
    until: float
    answers: int = 0


@dataclass(slots=True)
class CheckIns:
    """The base station's open challenges, by member id (see the module docstring)."""

    keyring: Keyring
    timeout_s: float = CHALLENGE_TIMEOUT_S
    retry_s: tuple[float, float] = RETRY_S
    max_misses: int = MAX_MISSES
    max_answers: int = MAX_ANSWERS
    _open: dict[str, _Open] = field(default_factory=dict)
    _misses: dict[str, tuple[int, float]] = field(default_factory=dict)
    """id -> (unanswered challenges, no new challenge before)."""

    def start(self, member_id: str, nonce: bytes, now: float) -> bool:
        """Open a challenge of ``member_id`` with ``nonce`` (fresh from a CSPRNG) unless one is
        open, its back-off is running or it was given up. True: send ``nonce`` to it now."""
        if member_id in self._open or not self.may_start(member_id, now):
            return False
        challenge_body("b", "m", nonce)  # a wrong-sized nonce is the caller's bug: raise now
        self._open[member_id] = _Open(nonce, now + self.timeout_s)
        return True

    def may_start(self, member_id: str, now: float) -> bool:
        """Whether a new challenge of ``member_id`` may be opened at ``now``."""
        misses, not_before = self._misses.get(member_id, (0, 0.0))
        return misses < self.max_misses and now >= not_before

    def answer(self, member_id: str, signature: bytes) -> Verdict:
        """Check one answer to the open challenge of ``member_id``; a valid one closes it."""
        pending = self._open.get(member_id)
        if pending is None or pending.answers >= self.max_answers:
            return Verdict.IGNORED
        pending.answers += 1
        try:
            verify(self.keyring, member_id, pending.nonce, signature)
        except AuthError:
            return Verdict.INVALID
        del self._open[member_id]
        self._misses.pop(member_id, None)
        return Verdict.ADMIT

    def expire(self, now: float) -> list[str]:
        """Close the challenges past their time without a valid answer; each is a miss and starts
        the id's back-off. Returns those ids (count each: ``unknown_sender``)."""
        over = [i for i, c in self._open.items() if c.until <= now]
        for member_id in over:
            del self._open[member_id]
            misses, _ = self._misses.get(member_id, (0, 0.0))
            pause = min(self.retry_s[1], self.retry_s[0] * 2**misses)
            self._misses[member_id] = (misses + 1, now + pause)
        return over

    def is_open(self, member_id: str) -> bool:
        return member_id in self._open

    def forget(self, member_id: str) -> None:
        """Its token went away: drop its challenge and misses (a new token starts afresh)."""
        self._open.pop(member_id, None)
        self._misses.pop(member_id, None)
