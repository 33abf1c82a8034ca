"""The project's exception hierarchy.

Every error doeflow raises on purpose derives from :class:`DoeflowError`.  Each class
carries the process exit code the CLI turns it into, so the mapping lives in one place:
bad input exits 2, runtime failures exit 1.
"""

from __future__ import annotations

__all__ = [
    "DoeflowError",
    "ConfigError",
    "DesignError",
    "SimulationError",
    "TrackingError",
    "StudyError",
]


class DoeflowError(Exception):
    """Base class of every error raised by doeflow."""

    exit_code: int = 1


class ConfigError(DoeflowError, ValueError):
    """Bad input: a study file, a CLI flag, a parameter value.  Exit code 2.

    The message names the field (``factors.k.low``, ``--layout``) and, where a choice is
    involved, the allowed values.
    """

    exit_code = 2


class DesignError(DoeflowError, ValueError):
    """A design cannot estimate the requested model (rank below the term count). Exit 2."""

    exit_code = 2


class SimulationError(DoeflowError):
    """A simulation failed (an exception, a NaN, a timeout, an unstable system)."""


class TrackingError(DoeflowError):
    """The tracking store is unreachable or refused an operation."""


class StudyError(DoeflowError):
    """A study could not go on at runtime (e.g. too many failed points to fit a model)."""
