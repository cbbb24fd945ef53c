"""The check-in challenge (mpccsas/checkin.py): what verifies, what does not, and the base's book."""

from __future__ import annotations

import pytest

from mpccsas import checkin
from mpccsas.auth import Identity, KeyDirectory, Keyring
from mpccsas.checkin import CheckIns, Verdict
from mpccsas.errors import AuthError

ZONE = "zone-0"
NONCE = bytes(range(32))
OTHER_NONCE = bytes(32)


def _ring(identity: Identity, *peers: Identity, zone: str = ZONE) -> Keyring:
    directory = KeyDirectory()
    for p in (identity, *peers):
        directory.add(p.node_id, p.public_key)
    return Keyring(identity, directory, zone)


@pytest.fixture
def parties() -> tuple[Keyring, Keyring, Identity]:
    base = Identity.from_seed("base", b"b" * 32)
    vehicle = Identity.from_seed("R004-1", b"v" * 32)
    return _ring(base, vehicle), _ring(vehicle, base), vehicle


def test_the_members_answer_verifies(parties: tuple[Keyring, Keyring, Identity]) -> None:
    base, vehicle, _ = parties
    checkin.verify(base, "R004-1", NONCE, checkin.answer(vehicle, "base", NONCE))


@pytest.mark.parametrize("what", ["nonce", "base", "zone", "member", "key"])
def test_an_answer_bound_to_anything_else_fails(parties: tuple[Keyring, Keyring, Identity], what: str) -> None:
    """Each field the context binds: another nonce (a replay), base, zone, member, or a key that
    is not the certified one (a ghost that holds only the public certificate)."""
    base, vehicle, identity = parties
    if what == "nonce":
        sig = checkin.answer(vehicle, "base", OTHER_NONCE)
    elif what == "base":
        sig = checkin.answer(vehicle, "base-2", NONCE)
    elif what == "zone":
        sig = checkin.answer(_ring(identity, zone="zone-1"), "base", NONCE)
    elif what == "member":  # R005-1's genuine answer offered as R004-1's
        other = Identity.from_seed("R005-1", b"w" * 32)
        base.directory.add(other.node_id, other.public_key)
        sig = checkin.answer(_ring(other), "base", NONCE)
    else:
        sig = checkin.answer(_ring(Identity.from_seed("R004-1", b"g" * 32)), "base", NONCE)
    with pytest.raises(AuthError):
        checkin.verify(base, "R004-1", NONCE, sig)


def test_a_nonce_of_the_wrong_size_is_refused() -> None:
    with pytest.raises(ValueError):
        checkin.challenge_body("base", "R004-1", b"short")


def test_the_book_admits_a_valid_answer_once(parties: tuple[Keyring, Keyring, Identity]) -> None:
    base, vehicle, _ = parties
    book = CheckIns(base)
    assert book.start("R004-1", NONCE, 0.0)
    assert not book.start("R004-1", OTHER_NONCE, 0.1)  # one open challenge per id
    assert book.answer("R004-1", b"\0" * 64) is Verdict.INVALID
    assert book.answer("R004-1", checkin.answer(vehicle, "base", NONCE)) is Verdict.ADMIT
    assert book.answer("R004-1", checkin.answer(vehicle, "base", NONCE)) is Verdict.IGNORED  # closed
    assert book.expire(10.0) == []


def test_unanswered_challenges_back_off_and_give_up(parties: tuple[Keyring, Keyring, Identity]) -> None:
    base, _, _ = parties
    book = CheckIns(base, timeout_s=0.5, retry_s=(0.25, 1.0), max_misses=3)
    now = 0.0
    pauses = []
    for _ in range(3):
        assert book.start("R004-1", NONCE, now)
        assert book.expire(now + 0.4) == []
        now += 0.5
        assert book.expire(now) == ["R004-1"]
        assert not book.start("R004-1", NONCE, now)  # backing off
        t = now
        while not book.may_start("R004-1", t) and t < now + 10:
            t += 0.05
        pauses.append(round(t - now, 2))
        now = t
    assert pauses[:2] == [0.25, 0.5]
    assert not book.start("R004-1", NONCE, now + 100.0)  # given up after max_misses
    book.forget("R004-1")  # its token went and came again: a fresh start
    assert book.start("R004-1", NONCE, now + 100.0)


def test_answers_per_challenge_are_bounded(parties: tuple[Keyring, Keyring, Identity]) -> None:
    base, vehicle, _ = parties
    book = CheckIns(base, max_answers=2)
    book.start("R004-1", NONCE, 0.0)
    assert [book.answer("R004-1", b"\0" * 64) for _ in range(3)] == [Verdict.INVALID, Verdict.INVALID, Verdict.IGNORED]
    assert book.answer("R004-1", checkin.answer(vehicle, "base", NONCE)) is Verdict.IGNORED
