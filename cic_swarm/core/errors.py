"""Typed errors of cic_swarm. Each subclasses the builtin a caller would expect.

They live in the core (which imports nothing else of the project); :mod:`cic_swarm.errors` re-exports them."""

from __future__ import annotations

from collections.abc import Mapping
from typing import Final, Literal, get_args


class CicError(Exception):
    """Base of every error raised on purpose by cic_swarm."""


class ConfigError(CicError, ValueError):
    """A scenario or configuration value is wrong. The message names the field (and the file).

    A scenario loader that found several problems raises one ConfigError with one line per problem;
    ``problems`` holds them as (field, message) pairs (empty when the error was not built from a list).
    """

    def __init__(self, message: str, problems: tuple[tuple[str, str], ...] = ()) -> None:
        super().__init__(message)
        self.problems = problems

    def __reduce__(self) -> tuple[type[ConfigError], tuple[str, tuple[tuple[str, str], ...]]]:
        return type(self), (str(self), self.problems)


RejectReason = Literal["payload", "version", "type", "run", "field", "limits", "identity", "implausible"]
"""Why a wire message was rejected: the :attr:`DecodeError.reason` slugs (meanings in :data:`REASON_MEANINGS`)."""

REASON_MEANINGS: Final[Mapping[RejectReason, str]] = {
    "payload": "not bytes, empty, oversize, not msgpack, or not a map",
    "version": "the version field `v` is missing, not an integer, or not this schema's",
    "type": "an unknown message type, or not the type the key carries",
    "run": "the message is for another run",
    "field": "a field is missing, unknown, ill-typed, of a bad shape, non-finite, out of range or inconsistent",
    "limits": "the message does not fit the scenario (sizes, herder ids, entity indices)",
    "identity": "the herder id in the key and in the message differ (one herder speaking for another)",
    "implausible": "well-formed and on the right key, but impossible in the run's state: a tick far ahead of "
    "the step the world can have reached, a 'done' stop before the end, a second pair or measurement "
    "for one round",
}
REJECT_REASONS: Final[tuple[RejectReason, ...]] = get_args(RejectReason)
"""Every rejection reason, in a fixed order (e.g. to count rejections by reason)."""


class DecodeError(CicError, ValueError):
    """A wire message could not be decoded or failed validation.

    ``reason`` is a short slug from :data:`REJECT_REASONS` saying which rule the message broke: ``payload``,
    ``version``, ``type``, ``run``, ``field`` (the default), ``limits`` or ``identity`` (see
    :data:`REASON_MEANINGS`; ``identity`` is checked by the receiver against the key, not by :func:`decode`).
    """

    def __init__(self, message: str, reason: RejectReason = "field") -> None:
        if reason not in REASON_MEANINGS:
            raise ValueError(f"DecodeError reason must be one of {REJECT_REASONS}, got {reason!r}")
        super().__init__(message)
        self.reason: RejectReason = reason

    def __reduce__(self) -> tuple[type[DecodeError], tuple[str, RejectReason]]:
        return type(self), (str(self), self.reason)


class EstimatorError(CicError, ArithmeticError):
    """The estimator met a non-finite value or lost positive definiteness."""


class FusionError(CicError, ArithmeticError):
    """A fusion problem is malformed or the solver failed."""


class RunError(CicError, RuntimeError):
    """A distributed run could not be started or completed (missing peers, timeouts)."""
