"""The simulator protocol every backend implements, and its result type."""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any, Mapping, Protocol, runtime_checkable

import numpy as np
import pandas as pd

from doeflow.errors import ConfigError
from doeflow.validation import join_path

__all__ = ["ParameterSpec", "Pole", "SimResult", "Simulator", "validate_parameter_table", "pole_notes", "RESERVED_NAMES",
           "reserved_reason", "doeflow_version"]

#: Names no parameter or metric may have: a study's point tables (``design.csv``,
#: ``holdout.csv``) keep their own ``run`` number and ``error`` message beside them.
RESERVED_NAMES = frozenset({"run", "error"})


def doeflow_version() -> str:
    """doeflow's version, for the settings (and so the point keys) of the models whose results
    are doeflow's code: a resume after an upgrade simulates their points again."""
    import doeflow

    return str(doeflow.__version__)


def reserved_reason() -> str:
    """Why a name in :data:`RESERVED_NAMES` is refused, for the end of an error message."""
    return f"(reserved: {', '.join(sorted(RESERVED_NAMES))}, the point tables' own columns)"


@dataclass(frozen=True)
class ParameterSpec:
    """A model parameter: its default, unit and validity.

    ``minimum`` is inclusive and ``exclusive_minimum`` exclusive; ``None`` means unbounded.
    """

    name: str
    default: float | None
    unit: str = ""
    description: str = ""
    minimum: float | None = None
    exclusive_minimum: float | None = None

    def rule(self) -> str:
        if self.exclusive_minimum is not None:
            return f"> {self.exclusive_minimum:g}"
        if self.minimum is not None:
            return f">= {self.minimum:g}"
        return "finite"

    def problem(self, value: float) -> str | None:
        """Why ``value`` is invalid, or ``None``."""
        if not math.isfinite(value):
            return f"must be finite, got {value!r}"
        if self.exclusive_minimum is not None and not value > self.exclusive_minimum:
            return f"must be > {self.exclusive_minimum:g} ({self.description or self.name}), got {value:g}"
        if self.minimum is not None and not value >= self.minimum:
            return f"must be >= {self.minimum:g} ({self.description or self.name}), got {value:g}"
        return None


@dataclass(frozen=True)
class Pole:
    """A pole with its natural frequency ``|p| / 2 pi`` and damping ratio ``-Re p / |p|``."""

    real: float
    imag: float

    @property
    def frequency_hz(self) -> float:
        return abs(complex(self.real, self.imag)) / (2 * math.pi)

    @property
    def damping_ratio(self) -> float:
        magnitude = abs(complex(self.real, self.imag))
        return -self.real / magnitude if magnitude > 0 else 1.0

    def to_dict(self) -> dict[str, float]:
        return {
            "real": self.real,
            "imag": self.imag,
            "frequency_hz": self.frequency_hz,
            "damping_ratio": self.damping_ratio,
        }


@dataclass(frozen=True)
class SimResult:
    """One simulation: parameters, metrics, time series and (for LTI models) poles."""

    params: dict[str, float]
    metrics: dict[str, float]
    time: np.ndarray | None = None
    outputs: dict[str, np.ndarray] = field(default_factory=dict)
    poles: tuple[Pole, ...] | None = None
    notes: tuple[str, ...] = ()

    @property
    def stable(self) -> bool | None:
        if self.poles is None:
            return None
        scale = max([abs(complex(p.real, p.imag)) for p in self.poles] + [1.0])
        return all(p.real < -1e-9 * scale for p in self.poles)


@runtime_checkable
class Simulator(Protocol):
    """What the pipeline needs from a backend.

    Attributes
    ----------
    model : str
        The registry name (``quarter-car``) or the backend address (``python:pkg.mod:fn``).
    """

    model: str

    @property
    def parameters(self) -> dict[str, ParameterSpec]:
        """Every valid parameter name with its spec (an empty dict accepts any name)."""

    @property
    def metric_names(self) -> tuple[str, ...]:
        """The metrics :meth:`simulate_many` returns (may be empty if unknown up front)."""

    def settings(self) -> dict[str, Any]:
        """Everything besides the parameters that determines a result (for cache keys)."""

    def simulate(self, params: Mapping[str, float]) -> SimResult:
        """One design with time series."""

    def simulate_many(self, table: pd.DataFrame) -> pd.DataFrame:
        """Metrics of every row of ``table`` (columns are parameter names)."""


def validate_parameter_table(
    table: Mapping[str, Any],
    specs: Mapping[str, ParameterSpec],
    path: str = "params",
) -> dict[str, np.ndarray]:
    """Complete and check a table of parameter values against ``specs``.

    Parameters
    ----------
    table : mapping of name -> scalar or array
        Values given; missing names take their defaults.
    specs : mapping of name -> ParameterSpec
    path : str
        Prefix for error messages (``--set``, ``simulator.params``, ``designs.base.params``).

    Returns
    -------
    dict of name -> float array (all of one length)
    """
    for name in table:
        if name not in specs:
            raise ConfigError(
                f"{join_path(path, name)}: unknown parameter; valid: {', '.join(specs)}"
            )
    arrays = {}
    lengths = set()
    for name, value in table.items():
        try:
            arr = np.atleast_1d(np.asarray(value, dtype=float))
        except (TypeError, ValueError):
            raise ConfigError(f"{join_path(path, name)}: expected a number, got {value!r}") from None
        arrays[name] = arr
        if arr.size != 1:
            lengths.add(arr.size)
    if len(lengths) > 1:
        raise ConfigError(f"{path}: parameter columns differ in length")
    n = lengths.pop() if lengths else 1
    full = {}
    for name, spec in specs.items():
        if name in arrays:
            values = np.broadcast_to(arrays[name], (n,)).astype(float)
        elif spec.default is None:
            raise ConfigError(f"{join_path(path, name)}: no default; give a value (it is used by the layout)")
        else:
            values = np.full(n, float(spec.default))
        valid = np.isfinite(values)
        if spec.exclusive_minimum is not None:
            valid &= values > spec.exclusive_minimum
        if spec.minimum is not None:
            valid &= values >= spec.minimum
        if not valid.all():
            i = int(np.argmin(valid))
            where = "" if n == 1 else f" (row {i})"
            raise ConfigError(f"{join_path(path, name)}: {spec.problem(float(values[i]))}{where}")
        full[name] = values
    return full


def pole_notes(pole_list: tuple[Pole, ...]) -> list[str]:
    """Stable, lightly damped or unstable, in words, from an LTI model's poles."""
    if not pole_list:
        return []
    scale = max(abs(complex(p.real, p.imag)) for p in pole_list)
    if not all(p.real < -1e-9 * scale for p in pole_list):
        return ["unstable: a pole has a non-negative real part"]
    slowest = max(pole_list, key=lambda p: p.real)
    least = min(pole_list, key=lambda p: p.damping_ratio)
    notes = []
    if least.damping_ratio < 0.1:
        notes.append(
            f"stable but lightly damped: damping ratio {least.damping_ratio:.3f} at "
            f"{least.frequency_hz:.2f} Hz, slowest decay rate {-slowest.real:.3g} 1/s "
            "(a passive strut cannot destabilise the car)"
        )
    else:
        notes.append(
            f"stable: least damping ratio {least.damping_ratio:.3f} at {least.frequency_hz:.2f} Hz"
        )
    return notes
