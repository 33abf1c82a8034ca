"""Design diagnostics: correlation, D-efficiency, spacing, rank."""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np
from scipy.spatial.distance import pdist

from doe.models import PolynomialModel

__all__ = ["DesignDiagnostics", "diagnose_design", "d_efficiency"]


def d_efficiency(U: np.ndarray, model: PolynomialModel) -> tuple[int, float]:
    """Model-matrix rank and ``det(X'X / N)^(1/p)`` on coded points (0 when deficient).

    1 for an orthogonal two-level design and the linear model; below 1 otherwise.
    """
    X = model.matrix(U)
    sv = np.linalg.svd(X, compute_uv=False)
    tol = sv[0] * max(X.shape) * np.finfo(float).eps if sv.size else 0.0
    rank = int(np.sum(sv > tol))
    if rank < model.n_terms:
        return rank, 0.0
    return rank, float(np.exp((2.0 * np.sum(np.log(sv)) - model.n_terms * np.log(X.shape[0])) / model.n_terms))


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

    @property
    def estimable(self) -> bool | None:
        return None if self.rank is None else self.rank >= (self.n_terms or 0)

    def to_dict(self) -> dict:
        return asdict(self)


def diagnose_design(U: np.ndarray, model: PolynomialModel | None = None) -> DesignDiagnostics:
    """Diagnostics of coded points ``U``; with a model, its rank and D-efficiency."""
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
    rank, d_eff = d_efficiency(U, model)
    return DesignDiagnostics(n, d, max_corr, min_dist, model.form, model.n_terms, rank, d_eff)
