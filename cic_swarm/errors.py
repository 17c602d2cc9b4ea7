"""Typed errors of cic_swarm (defined in :mod:`cic_swarm.core.errors`, so that the core imports nothing else
of the project; every other layer imports them from here)."""

from cic_swarm.core.errors import CicError, ConfigError, DecodeError, EstimatorError, FusionError, RunError

__all__ = ["CicError", "ConfigError", "DecodeError", "EstimatorError", "FusionError", "RunError"]
