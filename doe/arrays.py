"""Orthogonal arrays from pyDOE3, verified and correctly labelled.

pyDOE3 ships Taguchi's arrays, but some labels are wrong and one array is corrupt:
its "L27(2^1 3^12)" is really L27(3^13), its "L36(3^23)" is really L36(2^11 3^12) and its
"L64(2^31)" fails strength 2 on many column pairs.  Every array is therefore checked at
load: strength-2 orthogonality (every pair of columns shows every level combination
equally often) and level balance.  Arrays that fail are refused; the rest get labels
computed from their contents.
"""

from __future__ import annotations

import itertools
from collections import Counter
from dataclasses import dataclass
from functools import lru_cache

import numpy as np

from doeflow.errors import DesignError

__all__ = ["OrthogonalArray", "strength2_violations", "array_label", "orthogonal_arrays", "refused_arrays"]


def strength2_violations(array: np.ndarray) -> list[tuple[int, int]]:
    """Column pairs (0-based) whose level combinations are not all equally frequent."""
    a = np.asarray(array)
    n, m = a.shape
    levels = [np.unique(a[:, j]) for j in range(m)]
    bad = []
    for i, j in itertools.combinations(range(m), 2):
        si, sj = len(levels[i]), len(levels[j])
        if n % (si * sj):
            bad.append((i, j))
            continue
        counts = Counter(zip(a[:, i].tolist(), a[:, j].tolist()))
        if len(counts) != si * sj or len(set(counts.values())) != 1:
            bad.append((i, j))
    return bad


def _balanced(array: np.ndarray) -> bool:
    for j in range(array.shape[1]):
        counts = Counter(array[:, j].tolist())
        if len(set(counts.values())) != 1:
            return False
    return True


def array_label(array: np.ndarray) -> str:
    """Taguchi-style label from the contents: ``L36(2^11 3^12)``."""
    a = np.asarray(array)
    counts = Counter(len(np.unique(a[:, j])) for j in range(a.shape[1]))
    parts = " ".join(f"{s}^{counts[s]}" for s in sorted(counts))
    return f"L{a.shape[0]}({parts})"


@dataclass(frozen=True)
class OrthogonalArray:
    """A verified orthogonal array with levels ``0..s-1`` per column."""

    label: str
    array: np.ndarray
    source_label: str

    @property
    def n_runs(self) -> int:
        return int(self.array.shape[0])

    @property
    def n_columns(self) -> int:
        return int(self.array.shape[1])

    @property
    def levels(self) -> tuple[int, ...]:
        return tuple(int(len(np.unique(self.array[:, j]))) for j in range(self.n_columns))

    @property
    def short_name(self) -> str:
        return self.label.split("(")[0]

    def coded(self, columns: tuple[int, ...]) -> np.ndarray:
        """Coded points of the given 1-based columns: levels spread evenly over [-1, 1]."""
        out = np.empty((self.n_runs, len(columns)))
        for k, col in enumerate(columns):
            values = self.array[:, col - 1].astype(float)
            s = self.levels[col - 1]
            out[:, k] = -1.0 + 2.0 * values / (s - 1)
        return out


@lru_cache(maxsize=1)
def _load() -> tuple[dict[str, OrthogonalArray], dict[str, str]]:
    import pyDOE3

    accepted: dict[str, OrthogonalArray] = {}
    refused: dict[str, str] = {}
    for source in pyDOE3.list_orthogonal_arrays():
        raw = np.asarray(pyDOE3.get_orthogonal_array(source))
        raw = raw - raw.min(axis=0)  # levels from 0, whatever the table's convention
        violations = strength2_violations(raw)
        if violations or not _balanced(raw):
            refused[source] = f"fails strength 2 on {len(violations)} column pairs"
            continue
        label = array_label(raw)
        accepted[label] = OrthogonalArray(label, raw.astype(int), source)
    return accepted, refused


def orthogonal_arrays() -> dict[str, OrthogonalArray]:
    """Every verified array by its true label (``L27(3^13)``)."""
    return dict(_load()[0])


def refused_arrays() -> dict[str, str]:
    """pyDOE3 arrays refused at load, by pyDOE3's label, with the reason."""
    return dict(_load()[1])


def verify(array: np.ndarray, label: str = "array") -> None:
    """Raise :class:`DesignError` if ``array`` is not a strength-2 orthogonal array."""
    violations = strength2_violations(array)
    if violations:
        i, j = violations[0]
        raise DesignError(
            f"{label} is not orthogonal: {len(violations)} column pairs fail strength 2 "
            f"(first: columns {i + 1} and {j + 1})"
        )
