"""The exception hierarchy of mpccsas.

Every error the core raises derives from :class:`MpccsasError`, so a node shell can catch one
type, log it and carry on. Protocol errors say who broke the protocol: :class:`LocalProtocolError`
means we were asked to do something illegal (a bug in the caller), :class:`RemoteProtocolError`
means a peer sent something we must reject.
"""

from __future__ import annotations


class MpccsasError(Exception):
    """Base of every error raised by mpccsas."""


class ConfigError(MpccsasError):
    """A configuration value breaks a rule; the message names the field and the rule."""


class CodecError(MpccsasError):
    """Bytes that do not decode to a well-formed message of the current protocol version."""


class AuthError(MpccsasError):
    """A signature or a sealed payload did not verify, or the signer is unknown."""


class ProtocolError(MpccsasError):
    """A message that is illegal for the round's current phase.

    Carries the round id, the sender and the phase so a shell can log a useful rejection.
    """

    def __init__(self, reason: str, *, round_id: int | None, sender: str | None, phase: str) -> None:
        super().__init__(f"{reason} (round={round_id}, sender={sender}, phase={phase})")
        self.reason = reason
        self.round_id = round_id
        self.sender = sender
        self.phase = phase


class LocalProtocolError(ProtocolError):
    """We were asked to do something the protocol forbids."""


class RemoteProtocolError(ProtocolError):
    """A peer sent a message the protocol forbids in this phase."""


class CostModelError(MpccsasError):
    """A cost model cannot be built or cannot serve the request (e.g. no derivative)."""
