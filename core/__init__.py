"""doeflow: simulation-based design studies from one TOML file.

This small base package holds what every layer shares: the exception hierarchy, the
registry type and the version.  The layers themselves are the top-level packages
``doe``, ``simulators``, ``surrogates``, ``optimizers``, ``reports`` and ``pipelines``,
each importing only those before it.
"""

from __future__ import annotations

from doeflow.errors import (
    ConfigError,
    DesignError,
    DoeflowError,
    SimulationError,
    StudyError,
    TrackingError,
)


def __getattr__(name: str):
    # The version is read from the installed metadata on first use: importlib.metadata
    # costs the ``doeflow`` command a few tens of milliseconds before it can handle Ctrl-C.
    if name != "__version__":
        raise AttributeError(f"module 'doeflow' has no attribute {name!r}")
    from importlib import metadata

    try:
        version = metadata.version("doeflow")
    except metadata.PackageNotFoundError:  # running from a source tree that is not installed
        version = "0.0.0+unknown"
    globals()["__version__"] = version
    return version

__all__ = [
    "ConfigError",
    "DesignError",
    "DoeflowError",
    "SimulationError",
    "StudyError",
    "TrackingError",
    "__version__",
]
