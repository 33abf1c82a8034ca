"""Design diagnostics: correlation, D-efficiency, spacing, rank, aliases."""

from __future__ import annotations

from dataclasses import asdict, dataclass
from typing import Sequence

import numpy as np
from scipy.spatial.distance import pdist

from doeflow.doe.models import PolynomialModel, term_name
from doeflow.doe.polynomial import monomials, qr_fit, replicate_groups

__all__ = ["DesignDiagnostics", "diagnose_design", "d_efficiency", "rank_and_d_efficiency", "prediction_leverage",
           "alias_matrix", "ALIAS_THRESHOLD"]

#: Aliases reported: an omitted term that moves a fitted coefficient by at least this
#: fraction of its own coefficient (coded units); at most ALIAS_MAX_TERMS omitted terms
#: (those that move a coefficient most) and ALIAS_MAX_MOVED coefficients each, so that a
#: Latin hypercube in many factors, which aliases a little of everything, stays readable.
ALIAS_THRESHOLD = 0.1
ALIAS_MAX_TERMS, ALIAS_MAX_MOVED = 100, 10


def rank_and_d_efficiency(X: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Rank and ``det(X'X / N)^(1/p)`` (0 when rank-deficient) of model matrices.

    ``X`` is one matrix ``(N, p)`` or a stack ``(..., N, p)`` (one singular value
    decomposition for the whole stack, as the column search needs).
    """
    X = np.asarray(X, dtype=float)
    n_rows, n_terms = X.shape[-2:]
    sv = np.linalg.svd(X, compute_uv=False)
    tol = sv[..., :1] * max(n_rows, n_terms) * np.finfo(float).eps
    ranks = np.sum(sv > tol, axis=-1)
    with np.errstate(divide="ignore"):
        log_det = 2.0 * np.sum(np.log(sv), axis=-1) - n_terms * np.log(n_rows)
    return ranks, np.where(ranks >= n_terms, np.exp(log_det / n_terms), 0.0)


def d_efficiency(U: np.ndarray, model: PolynomialModel) -> tuple[int, float]:
    """Model-matrix rank and ``det(X'X / N)^(1/p)`` on coded points (0 when deficient).

    1 for an orthogonal two-level design and the linear model; below 1 otherwise.
    """
    rank, value = rank_and_d_efficiency(model.matrix(U))
    return int(rank), float(value)


@dataclass(frozen=True)
class DesignDiagnostics:
    """Summary of a design in coded units."""

    n_runs: int
    n_factors: int
    max_abs_correlation: float
    min_distance: float
    model: str | None = None
    n_terms: int | None = None
    rank: int | None = None
    d_efficiency: float | None = None
    #: Runs (0-based) of leverage 1 for the model, alone or with the replicates of their point
    #: (left out together): its fit passes through them (their mean) whatever their values,
    #: and leave-one-out (PRESS, Q^2) is undefined.
    leverage_one_runs: tuple[int, ...] | None = None
    #: ``{omitted term: {model term: a}}``: a term the model leaves out, of coefficient
    #: ``beta``, moves the fitted coefficient of each model term by ``a beta`` (the alias
    #: matrix; only ``|a| >= ALIAS_THRESHOLD``, omitted terms that move none are left out;
    #: the terms that move a coefficient most first).
    aliases: dict[str, dict[str, float]] | None = None

    @property
    def estimable(self) -> bool | None:
        return None if self.rank is None else self.rank >= (self.n_terms or 0)

    def to_dict(self) -> dict:
        return asdict(self)


def alias_matrix(U: np.ndarray, model: PolynomialModel) -> tuple[np.ndarray, np.ndarray]:
    """The omitted terms a fit of ``model`` on coded points ``U`` can misread, and how.

    The candidates are every monomial of degree 2 up to one above the model's highest
    (at most 3) that the model leaves out: the interactions and curvature of a linear
    model, the third-order terms of a quadratic one, the missing pairs and triples of the
    interaction form.  A factor run at ``m`` levels enters with powers below ``m`` only (on
    ``m`` levels ``x^m`` is a lower polynomial in ``x`` for every design alike).  If the
    response holds such a term ``beta z``, least squares returns ``b + A beta`` instead of
    the model's coefficients ``b``, with ``A = (X'X)^+ X' Z`` (Montgomery, *Design and
    Analysis of Experiments*, the alias matrix).

    Returns
    -------
    powers : ndarray, shape (n_candidates, n_factors)
    A : ndarray, shape (n_terms, n_candidates)
    """
    U = np.asarray(U, dtype=float)
    top = min(3, int(model.powers.sum(axis=1).max()) + 1)
    powers = model.left_out(range(2, top + 1), [len(np.unique(column)) - 1 for column in U.T])
    if not len(powers):
        return powers, np.zeros((model.n_terms, 0))
    return powers, np.linalg.pinv(model.matrix(U)) @ monomials(U, powers)


def _aliases(U: np.ndarray, model: PolynomialModel, names: Sequence[str]) -> dict[str, dict[str, float]]:
    powers, A = alias_matrix(U, model)
    terms = model.term_names(names)
    out = {}
    strongest = np.max(np.abs(A), axis=0) if A.size else np.zeros(0)
    for j in np.argsort(-strongest, kind="stable")[:ALIAS_MAX_TERMS]:
        order = np.argsort(-np.abs(A[:, j]), kind="stable")[:ALIAS_MAX_MOVED]
        moved = {terms[i]: round(float(A[i, j]), 4) for i in order if abs(A[i, j]) >= ALIAS_THRESHOLD}
        if moved:
            out[term_name(powers[j], names)] = moved
    return out


def diagnose_design(U: np.ndarray, model: PolynomialModel | None = None,
                    names: Sequence[str] | None = None) -> DesignDiagnostics:
    """Diagnostics of coded points ``U``; with a model, its rank, D-efficiency and aliases
    (terms named after ``names``, the factors' names; default ``x0, x1, ...``)."""
    U = np.asarray(U, dtype=float)
    n, d = U.shape
    if d > 1 and n > 1:
        with np.errstate(invalid="ignore", divide="ignore"):
            corr = np.corrcoef(U, rowvar=False)
        off = np.abs(corr[~np.eye(d, dtype=bool)])
        max_corr = float(np.nanmax(off)) if np.isfinite(off).any() else 0.0
    else:
        max_corr = 0.0
    min_dist = float(np.min(pdist(U))) if n > 1 else float("nan")
    if model is None:
        return DesignDiagnostics(n, d, max_corr, min_dist)
    X = model.matrix(U)
    rank, d_eff = rank_and_d_efficiency(X)
    leverage_one = qr_fit(X).unleavable_runs(replicate_groups(X)) if n > rank else None  # saturated: every run
    names = list(names) if names is not None else [f"x{i}" for i in range(d)]
    aliases = _aliases(U, model, names) if rank >= model.n_terms else None  # a deficient model is refused anyway
    return DesignDiagnostics(n, d, max_corr, min_dist, model.form, model.n_terms, int(rank), float(d_eff), leverage_one,
                             aliases)


def prediction_leverage(U_design: np.ndarray, U_points: np.ndarray, model: PolynomialModel) -> tuple[np.ndarray, float]:
    """The leverage ``h_00 = x_0' (X'X)^+ x_0`` of each of ``U_points`` for ``model`` fitted on
    ``U_design`` (coded), and the largest leverage of a design run, ``h_max``.

    ``h_00`` is the prediction variance at ``x_0`` in units of the error variance; a point
    with ``h_00 > h_max`` lies outside the region the design covers for the model (hidden
    extrapolation: Montgomery, Peck & Vining, *Introduction to Linear Regression
    Analysis*, 5th ed., Section 3.8), even inside the factors' bounds, as the corners of a
    Box-Behnken design are.
    """
    X = model.matrix(np.asarray(U_design, dtype=float))
    points = model.matrix(np.atleast_2d(np.asarray(U_points, dtype=float)))
    inverse = np.linalg.pinv(X)  # (X'X)^+ = X^+ X^+', so h_00 = |x_0' X^+|^2 (and h_ii for the runs)
    leverage = np.sum((points @ inverse) ** 2, axis=1)
    return leverage, float(np.max(np.sum((X @ inverse) ** 2, axis=1))) if len(X) else 0.0
