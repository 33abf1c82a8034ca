"""doeflow: simulation-based design studies from one TOML file.

This small base package holds what every layer shares: the exception hierarchy, the
registry type and the version.  The layers themselves are the top-level packages
``doe``, ``simulators``, ``surrogates``, ``optimizers``, ``reports`` and ``pipelines``,
each importing only those before it.
"""

from __future__ import annotations

from importlib import metadata as _metadata

from doeflow.errors import (
    ConfigError,
    DesignError,
    DoeflowError,
    SimulationError,
    StudyError,
    TrackingError,
)

try:
    __version__ = _metadata.version("doeflow")
except _metadata.PackageNotFoundError:  # running from a source tree that is not installed
    __version__ = "0.0.0+unknown"

__all__ = [
    "ConfigError",
    "DesignError",
    "DoeflowError",
    "SimulationError",
    "StudyError",
    "TrackingError",
    "__version__",
]
