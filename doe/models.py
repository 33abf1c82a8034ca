"""Polynomial response-surface models: which terms a form has.

A model is an exponent table (one row per term, one column per factor).  The design side
uses it to build model matrices (rank, D-efficiency, column assignment) and the surrogate
side to pick the matching columns of ``PolynomialFeatures``; both read the same table.

Forms
-----
``linear``
    ``1, x_i``.
``quadratic``
    ``1, x_i, x_i^2, x_i x_j`` (the full second-order model: 15 terms for 4 factors).
``interaction``
    The source's form (docs/flagship.md): ``1, x_i, x_i^2`` for every factor and,
    for each pair among the interacting factors, ``x_i x_j, x_i x_j^2, x_i^2 x_j,
    x_i^2 x_j^2`` (21 terms for 4 factors with k, c, b interacting and kt not).
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass
from functools import cached_property
from typing import Sequence

import numpy as np

from doeflow.errors import ConfigError

from doeflow.doe.polynomial import monomials  # noqa: E402  (the one monomial evaluation)

__all__ = ["FORMS", "PolynomialModel", "term_name"]

FORMS = ("linear", "quadratic", "interaction")


def term_name(powers: Sequence[int], names: Sequence[str]) -> str:
    """``k*c^2`` for the exponents ``(1, 2)`` of ``(k, c)``; ``1`` for the constant."""
    parts = [name if power == 1 else f"{name}^{power}" for name, power in zip(names, powers) if power]
    return "*".join(parts) or "1"


@dataclass(frozen=True)
class PolynomialModel:
    """The terms of a polynomial form over ``n_features`` factors.

    Parameters
    ----------
    form : {"linear", "quadratic", "interaction"}
    n_features : int
    interaction_features : tuple of int, optional
        Indices of the factors that interact (``interaction`` form); default all.
    """

    form: str
    n_features: int
    interaction_features: tuple[int, ...] | None = None

    def __post_init__(self) -> None:
        if self.form not in FORMS:
            raise ConfigError(f"form: unknown value {self.form!r}; valid: {', '.join(FORMS)}")
        if self.n_features < 1:
            raise ConfigError("form: the model needs at least one factor")
        if self.interaction_features is not None:
            feats = tuple(int(i) for i in self.interaction_features)
            if len(set(feats)) != len(feats) or any(i < 0 or i >= self.n_features for i in feats):
                raise ConfigError(f"interaction_features: invalid indices {feats} for {self.n_features} factors")
            object.__setattr__(self, "interaction_features", tuple(sorted(feats)))

    @property
    def degree(self) -> int:
        return {"linear": 1, "quadratic": 2, "interaction": 4}[self.form]

    @cached_property
    def powers(self) -> np.ndarray:
        """Exponents, shape ``(n_terms, n_features)``, in the documented term order."""
        d = self.n_features
        rows = [np.zeros(d, dtype=int)]

        def term(**exponents) -> np.ndarray:
            row = np.zeros(d, dtype=int)
            for index, power in exponents.items():
                row[int(index[1:])] += power
            return row

        rows += [term(**{f"i{i}": 1}) for i in range(d)]
        if self.form == "linear":
            return np.array(rows)
        rows += [term(**{f"i{i}": 2}) for i in range(d)]
        if self.form == "quadratic":
            for i, j in itertools.combinations(range(d), 2):
                rows.append(term(**{f"i{i}": 1, f"i{j}": 1}))
            return np.array(rows)
        feats = self.interaction_features if self.interaction_features is not None else tuple(range(d))
        for i, j in itertools.combinations(feats, 2):
            for pi, pj in ((1, 1), (1, 2), (2, 1), (2, 2)):
                rows.append(term(**{f"i{i}": pi, f"i{j}": pj}))
        return np.array(rows)

    def left_out(self, degrees: Sequence[int], max_powers: Sequence[int]) -> np.ndarray:
        """Exponent rows, shape ``(n, n_features)``, of the products of total degree in
        ``degrees`` that the model does not have, factor ``j`` to at most ``max_powers[j]``
        (the candidates of an alias matrix)."""
        have = {tuple(row) for row in self.powers}
        rows = []
        for degree in degrees:
            for combo in itertools.combinations_with_replacement(range(self.n_features), degree):
                powers = np.bincount(combo, minlength=self.n_features)
                if tuple(powers) not in have and np.all(powers <= np.asarray(max_powers)):
                    rows.append(powers)
        return np.array(rows, dtype=int).reshape(len(rows), self.n_features)

    @property
    def n_terms(self) -> int:
        return int(self.powers.shape[0])

    def term_names(self, feature_names: Sequence[str] | None = None) -> list[str]:
        """``["1", "k", "k^2", "k*c", "k*c^2", ...]``."""
        names = list(feature_names) if feature_names is not None else [f"x{i}" for i in range(self.n_features)]
        return [term_name(row, names) for row in self.powers]

    def matrix(self, U: np.ndarray) -> np.ndarray:
        """Model matrix ``(n_samples, n_terms)`` at coded points ``U``."""
        return monomials(U, self.powers)

    def description(self, feature_names: Sequence[str] | None = None) -> str:
        if self.form != "interaction":
            return f"{self.form} ({self.n_terms} terms)"
        names = list(feature_names) if feature_names else [f"x{i}" for i in range(self.n_features)]
        feats = self.interaction_features if self.interaction_features is not None else range(self.n_features)
        return f"interaction among {', '.join(names[i] for i in feats)} ({self.n_terms} terms)"
