"""Factors and design spaces: natural units <-> coded units in [-1, 1]."""

from __future__ import annotations

import math
import re
from dataclasses import dataclass
from typing import Any, Mapping, Sequence

import numpy as np
import pandas as pd

from doeflow.errors import ConfigError
from doeflow.validation import FieldError, from_mapping, setting

__all__ = ["Factor", "DesignSpace"]

_NAME = re.compile(r"^[A-Za-z_][A-Za-z0-9_]*$")


@dataclass(frozen=True)
class Factor:
    """A design variable with bounds in natural units.

    Parameters
    ----------
    name : str
        A parameter name of the simulator (an identifier).
    low, high : float
        Bounds, ``low < high``; with ``levels``, by default the lowest and highest level.
    unit : str, optional
    levels : tuple of float, optional
        Discrete settings (sorted, within the bounds): a factor with levels only takes
        those values; natural values snap to the nearest level.
    """

    name: str
    low: float = setting(None, doc="lower bound, natural units (required, or the lowest of levels)")
    high: float = setting(None, doc="upper bound, natural units (required, or the highest of levels)")
    unit: str | None = setting(None, doc="unit, for tables and axes (e.g. N/m)")
    levels: tuple[float, ...] | None = setting(
        None, doc="discrete settings; the factor takes only these (in the DOE and every optimiser)")

    #: In a study file the factor's name is its key: ``[factors] k = { low = 1, high = 2 }``.
    key_field = "name"

    def __post_init__(self) -> None:
        if not isinstance(self.name, str) or not _NAME.match(self.name):
            raise FieldError("name", f"a factor name must be an identifier, got {self.name!r}")
        for field, pick in (("low", min), ("high", max)):
            value = getattr(self, field)
            if value is None:
                if not isinstance(self.levels, (list, tuple)) or not self.levels:
                    raise FieldError(field, "required (or give levels: the bounds are then the lowest and highest)")
                if not all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in self.levels):
                    raise FieldError("levels", f"expected numbers, got {list(self.levels)!r}")
                value = pick(self.levels)
                object.__setattr__(self, field, value)
            if isinstance(value, bool) or not isinstance(value, (int, float)):
                raise FieldError(field, f"expected a number, got {value!r}")
            if not math.isfinite(value):
                raise FieldError(field, f"must be finite, got {value!r}")
        if not self.low < self.high:
            raise FieldError("low", f"must be < high (low = {self.low:g}, high = {self.high:g})")
        if self.levels is not None:
            levels = tuple(float(v) for v in self.levels)
            if len(levels) < 2:
                raise FieldError("levels", "needs at least two values")
            if any(not math.isfinite(v) for v in levels):
                raise FieldError("levels", "must be finite")
            if list(levels) != sorted(set(levels)):
                raise FieldError("levels", "must increase strictly")
            if levels[0] < self.low or levels[-1] > self.high:
                raise FieldError("levels", f"must lie within [{self.low:g}, {self.high:g}]")
            object.__setattr__(self, "levels", levels)
        object.__setattr__(self, "low", float(self.low))
        object.__setattr__(self, "high", float(self.high))

    @property
    def center(self) -> float:
        return 0.5 * (self.low + self.high)

    @property
    def half_range(self) -> float:
        return 0.5 * (self.high - self.low)

    def to_coded(self, x):
        x = np.asarray(x, dtype=float)
        # The bounds code to -1 and 1 exactly ((0.05 - 0.175) / 0.125 is -0.9999999999999999).
        return np.where(x == self.low, -1.0, np.where(x == self.high, 1.0, (x - self.center) / self.half_range))[()]

    def to_natural(self, u):
        u = np.asarray(u, dtype=float)
        # The bounds are the study file's numbers, not centre -/+ half range (0.175 - 0.125
        # is 0.04999999999999999): a design's runs at the bounds carry them exactly.
        x = np.where(u == -1.0, self.low, np.where(u == 1.0, self.high, self.center + self.half_range * u))[()]
        if self.levels is not None:
            levels = np.asarray(self.levels)
            x = levels[np.argmin(np.abs(np.subtract.outer(x, levels)), axis=-1)]
        return x

    @classmethod
    def from_mapping(cls, name: str, data: Mapping[str, Any], path: str) -> Factor:
        """``k = { low = 18000, high = 30000, unit = "N/m" }`` from a study file."""
        return from_mapping(cls, data, path, name=name)


@dataclass(frozen=True)
class DesignSpace:
    """An ordered set of factors; maps whole designs between natural and coded units."""

    factors: tuple[Factor, ...]

    def __post_init__(self) -> None:
        factors = tuple(self.factors)
        if not factors:
            raise FieldError("factors", "at least one factor is needed")
        seen = set()
        for f in factors:
            if f.name in seen:
                raise FieldError("factors", f"duplicate factor name {f.name!r}")
            seen.add(f.name)
        object.__setattr__(self, "factors", factors)

    @classmethod
    def from_bounds(cls, bounds: Mapping[str, tuple[float, float]]) -> DesignSpace:
        return cls(tuple(Factor(name, lo, hi) for name, (lo, hi) in bounds.items()))

    @property
    def names(self) -> tuple[str, ...]:
        return tuple(f.name for f in self.factors)

    @property
    def dim(self) -> int:
        return len(self.factors)

    @property
    def lows(self) -> np.ndarray:
        return np.array([f.low for f in self.factors])

    @property
    def highs(self) -> np.ndarray:
        return np.array([f.high for f in self.factors])

    @property
    def centers(self) -> np.ndarray:
        return np.array([f.center for f in self.factors])

    @property
    def half_ranges(self) -> np.ndarray:
        return np.array([f.half_range for f in self.factors])

    def __getitem__(self, name: str) -> Factor:
        for f in self.factors:
            if f.name == name:
                return f
        raise KeyError(name)

    def _matrix(self, X) -> np.ndarray:
        if isinstance(X, pd.DataFrame):
            missing = [n for n in self.names if n not in X.columns]
            if missing:
                raise ConfigError(f"design: missing factor columns {', '.join(missing)}")
            return X[list(self.names)].to_numpy(dtype=float)
        if isinstance(X, Mapping):
            return np.column_stack([np.atleast_1d(np.asarray(X[n], dtype=float)) for n in self.names])
        arr = np.asarray(X, dtype=float)
        arr = arr.reshape(1, -1) if arr.ndim == 1 else arr
        if arr.shape[1] != self.dim:
            raise ConfigError(f"design: expected {self.dim} columns ({', '.join(self.names)}), got {arr.shape[1]}")
        return arr

    def to_coded(self, X) -> np.ndarray:
        """Natural units (array, DataFrame or mapping by name) -> coded array ``(n, dim)``."""
        X = self._matrix(X)
        return np.column_stack([f.to_coded(X[:, i]) for i, f in enumerate(self.factors)])

    def _coded(self, U: Sequence | np.ndarray) -> np.ndarray:
        U = np.asarray(U, dtype=float)
        U = U.reshape(1, -1) if U.ndim == 1 else U
        if U.shape[1] != self.dim:
            raise ConfigError(f"design: expected {self.dim} coded columns, got {U.shape[1]}")
        return U

    def to_natural(self, U: Sequence | np.ndarray) -> pd.DataFrame:
        """Coded array ``(n, dim)`` -> DataFrame in natural units with factor columns."""
        U = self._coded(U)
        return pd.DataFrame({f.name: f.to_natural(U[:, i]) for i, f in enumerate(self.factors)})

    def to_natural_array(self, U: Sequence | np.ndarray) -> np.ndarray:
        """:meth:`to_natural`'s numbers as an array ``(n, dim)``, for optimisers' many small calls."""
        U = self._coded(U)
        return np.column_stack([f.to_natural(U[:, i]) for i, f in enumerate(self.factors)])

    def contains(self, X, tol: float = 1e-9) -> np.ndarray:
        """Which rows lie within the bounds (coded |u| <= 1 + tol)."""
        return np.all(np.abs(self.to_coded(X)) <= 1 + tol, axis=1)

    def to_dict(self) -> dict[str, dict[str, Any]]:
        out = {}
        for f in self.factors:
            entry: dict[str, Any] = {"low": f.low, "high": f.high}
            if f.unit:
                entry["unit"] = f.unit
            if f.levels:
                entry["levels"] = list(f.levels)
            out[f.name] = entry
        return out
