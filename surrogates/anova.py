"""Analysis of variance of a fitted polynomial surrogate.

Rows, each ``{"term", "df", "sum_sq", "mean_sq", "F", "p"}``:

* one per model term (Type III, partial: a term's sum of squares is the increase in the
  residual sum of squares when that term alone is dropped from the full model), then the
  groups ``main effects``, ``quadratic`` and ``interactions`` (all their terms dropped
  together);
* ``Model`` (the whole regression, about the mean), ``Residual``, and, where the design has
  replicated points, ``Lack of fit`` and ``Pure error`` (the residual split into the
  variation between the replicate-group means and the model, and within the groups);
* ``Total`` (about the mean).

Every F is a mean square over the residual mean square, except ``Lack of fit``'s, which is
over the pure-error mean square.  Fits without residual degrees of freedom get no F or p.
"""

from __future__ import annotations

import numpy as np
from scipy import stats

from doeflow.doe.polynomial import qr_fit

__all__ = ["ANOVA_TYPE", "anova_table"]

ANOVA_TYPE = ("Type III (partial) sums of squares: each term's is the increase in the residual sum of "
              "squares when that term alone is dropped from the full model; groups drop all their terms")


def _rss(A: np.ndarray, y: np.ndarray) -> tuple[float, int]:
    fit = qr_fit(A)
    r = fit.residuals(y) if A.shape[1] else y
    return float(r @ r), fit.rank


def _row(term: str, df: int, ss: float, ms_error: float | None, df_error: int) -> dict:
    mean_sq = ss / df if df > 0 else None
    F = p = None
    if mean_sq is not None and ms_error is not None and ms_error > 0 and df_error > 0:
        F = mean_sq / ms_error
        p = float(stats.f.sf(F, df, df_error))
    return {"term": term, "df": int(df), "sum_sq": float(ss), "mean_sq": mean_sq, "F": F, "p": p}


def anova_table(design: np.ndarray, powers: np.ndarray, names: list[str], y: np.ndarray,
                X: np.ndarray | None = None) -> list[dict]:
    """The ANOVA rows of the least-squares fit of ``y`` on the model matrix ``design``.

    Parameters
    ----------
    design : ndarray (n, p)
        The model matrix, one column per term (``powers`` rows, ``names``).
    X : ndarray (n, d), optional
        The design points, to find replicates (identical rows) for lack of fit.
    """
    y = np.asarray(y, dtype=float)
    n, p = design.shape
    rss, rank = _rss(design, y)
    df_res = n - rank
    ms_res = rss / df_res if df_res > 0 else None
    constant = [i for i, row in enumerate(powers) if not np.any(row)]
    total = float(np.sum((y - y.mean()) ** 2)) if constant else float(y @ y)
    rows = []

    def dropped(columns: list[int]) -> tuple[float, int]:
        keep = [i for i in range(p) if i not in columns]
        rss_r, rank_r = _rss(design[:, keep], y)
        return max(rss_r - rss, 0.0), rank - rank_r

    for i, name in enumerate(names):
        if i in constant:
            continue
        ss, df = dropped([i])
        rows.append(_row(name, df, ss, ms_res, df_res))
    order = np.asarray(powers)
    groups = {
        "main effects": [i for i, r in enumerate(order) if r.sum() == 1],
        "quadratic": [i for i, r in enumerate(order) if np.count_nonzero(r) == 1 and r.sum() >= 2],
        "interactions": [i for i, r in enumerate(order) if np.count_nonzero(r) >= 2],
    }
    for label, columns in groups.items():
        if columns:
            ss, df = dropped(columns)
            rows.append(_row(label, df, ss, ms_res, df_res))
    rows.append(_row("Model", rank - len(constant), total - rss, ms_res, df_res))
    rows.append(_row("Residual", df_res, rss, None, df_res))
    if X is not None:
        _, group, counts = np.unique(np.round(np.asarray(X, dtype=float), 12), axis=0, return_inverse=True,
                                     return_counts=True)
        df_pe = int(n - len(counts))
        if df_pe > 0:
            means = np.bincount(group.ravel(), weights=y) / counts
            pure = float(np.sum((y - means[group.ravel()]) ** 2))
            df_lof = df_res - df_pe
            ms_pe = pure / df_pe
            lof = _row("Lack of fit", df_lof, max(rss - pure, 0.0), ms_pe if pure > 0 else None, df_pe)
            rows.append(lof)
            rows.append(_row("Pure error", df_pe, pure, None, df_pe))
    rows.append({"term": "Total", "df": n - len(constant), "sum_sq": total, "mean_sq": None, "F": None, "p": None})
    return rows
