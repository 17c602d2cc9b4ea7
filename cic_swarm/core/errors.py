"""Typed errors of cic_swarm. Each subclasses the builtin a caller would expect.

They live in the core (which imports nothing else of the project); :mod:`cic_swarm.errors` re-exports them."""

from __future__ import annotations


class CicError(Exception):
    """Base of every error raised on purpose by cic_swarm."""


class ConfigError(CicError, ValueError):
    """A scenario or configuration value is wrong. The message names the field (and the file)."""


class DecodeError(CicError, ValueError):
    """A wire message could not be decoded or failed validation."""


class EstimatorError(CicError, ArithmeticError):
    """The estimator met a non-finite value or lost positive definiteness."""


class FusionError(CicError, ArithmeticError):
    """A fusion problem is malformed or the solver failed."""


class RunError(CicError, RuntimeError):
    """A distributed run could not be started or completed (missing peers, timeouts)."""
