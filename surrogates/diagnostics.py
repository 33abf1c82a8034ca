"""Surrogate diagnostics as frozen records, so the report and the tracker read one set.

* R^2 on the training data, adjusted R^2 for the polynomial;
* PRESS and Q^2 from leave-one-out residuals: exact hat-matrix form ``e_i / (1 - h_ii)``
  for the polynomial, the closed form of Rasmussen & Williams (Eq. 5.12) for the GP at its
  fitted hyperparameters; the replicates of a point are left out together (a replicate left
  in would predict its twin, exactly so for a deterministic simulator);
* RMSE and maximum absolute error on an independent hold-out set;
* for the polynomial, a coefficient table (estimate, standard error, t, p) when residual
  degrees of freedom exist, and a plain statement when the model is saturated.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field

import numpy as np
from scipy import stats

from doeflow.doe.polynomial import qr_fit, replicate_groups
from doeflow.surrogates.anova import ANOVA_TYPE, anova_table

__all__ = ["CoefficientRow", "SurrogateDiagnostics", "diagnose", "fit_statistics", "polynomial_diagnostics"]


@dataclass(frozen=True)
class CoefficientRow:
    term: str
    estimate: float
    std_error: float
    t_value: float
    p_value: float


@dataclass(frozen=True)
class SurrogateDiagnostics:
    """Goodness of fit and prediction of one surrogate for one response."""

    kind: str
    n_samples: int
    r2: float
    press: float
    q2_loo: float
    rmse_holdout: float | None = None
    max_error_holdout: float | None = None
    n_holdout: int = 0
    form: str | None = None
    n_terms: int | None = None
    rank: int | None = None
    residual_dof: int | None = None
    adj_r2: float | None = None
    saturated: bool = False
    #: Runs (0-based) the polynomial passes through whatever their value (leverage 1): with
    #: any, leave-one-out is undefined.
    leverage_one_runs: tuple[int, ...] = ()
    coefficients: tuple[CoefficientRow, ...] = ()
    notes: tuple[str, ...] = field(default_factory=tuple)
    anova: tuple[dict, ...] | None = None  # polynomial surrogates (see doeflow.surrogates.anova)
    anova_type: str | None = None
    #: Leave-one-out residuals ``y_i - prediction without run i`` (and its replicates) in training order (what
    #: PRESS sums the squares of); empty where leave-one-out is undefined. Not in
    #: :meth:`to_dict`: the pipeline records them as predictions beside the fitted ones.
    loo_residuals: tuple[float, ...] = ()

    def to_dict(self) -> dict:
        data = asdict(self)
        data.pop("loo_residuals")
        data["coefficients"] = [asdict(row) for row in self.coefficients]
        data["notes"] = list(self.notes)
        if self.anova is None:
            data.pop("anova")
            data.pop("anova_type")
        else:
            data["anova"] = [dict(row) for row in self.anova]
        return data


def replicates_note(groups: tuple[np.ndarray, ...]) -> str:
    """Says that leave-one-out left each replicated point's runs out together."""
    runs = sum(len(g) for g in groups)
    return (f"leave-one-out leaves each point's replicates out together ({runs} runs at {len(groups)} "
            "replicated point(s)): a replicate left in would predict its twin")


def _r2(y, fitted) -> float:
    total = float(np.sum((y - np.mean(y)) ** 2))
    return 1.0 - float(np.sum((y - fitted) ** 2)) / total if total > 0 else float("nan")


def _holdout(estimator, X_holdout, y_holdout):
    if X_holdout is None or y_holdout is None or len(y_holdout) == 0:
        return None, None, 0
    error = np.asarray(y_holdout, dtype=float) - estimator.predict(X_holdout)
    return float(np.sqrt(np.mean(error**2))), float(np.max(np.abs(error))), int(len(error))


def fit_statistics(estimator, X, y, X_holdout=None, y_holdout=None) -> dict:
    """What every surrogate's diagnostics share: R^2, the total sum of squares, hold-out errors."""
    y = np.asarray(y, dtype=float)
    fitted = estimator.predict(X)
    rmse, max_err, n_hold = _holdout(estimator, X_holdout, y_holdout)
    return {"n": len(y), "y": y, "fitted": fitted, "r2": _r2(y, fitted),
            "total": float(np.sum((y - np.mean(y)) ** 2)), "rmse": rmse, "max_error": max_err, "n_holdout": n_hold}


def diagnose(estimator, X, y, X_holdout=None, y_holdout=None) -> SurrogateDiagnostics:
    """Diagnostics of a fitted surrogate on its training data and a hold-out set.

    Each surrogate kind states its own (:meth:`~doeflow.surrogates.base.Surrogate.diagnose`).
    """
    method = getattr(estimator, "diagnose", None)
    if method is None:
        raise TypeError(f"no diagnostics for {type(estimator).__name__}: it is not a doeflow Surrogate")
    return method(X, y, X_holdout, y_holdout)


def polynomial_diagnostics(est, X, y, X_holdout=None, y_holdout=None) -> SurrogateDiagnostics:
    """Diagnostics of a fitted polynomial: exact PRESS by the hat matrix, coefficient table."""
    stats_ = fit_statistics(est, X, y, X_holdout, y_holdout)
    return _diagnose_polynomial(est, X, stats_["y"], stats_["fitted"], stats_["r2"], stats_["total"],
                                stats_["rmse"], stats_["max_error"], stats_["n_holdout"])


def _diagnose_polynomial(est, X, y, fitted, r2, total, rmse, max_err, n_hold) -> SurrogateDiagnostics:
    design = est.model_matrix(X)
    n, p = design.shape
    dof = n - est.rank_
    residuals = y - fitted
    qr = qr_fit(design)
    notes = []
    saturated = dof <= 0
    leverage_one_runs: tuple[int, ...] = ()
    loo = np.empty(0)
    if saturated:
        press, q2, adj = float("nan"), float("nan"), None
        notes.append(
            f"saturated: {p} terms on {n} runs leaves no residual degrees of freedom; "
            "R^2 is 1 by construction and leave-one-out is undefined"
        )
        rows: tuple[CoefficientRow, ...] = ()
    else:
        groups = replicate_groups(design)
        leverage_one_runs = qr.unleavable_runs(groups)
        if groups:
            notes.append(replicates_note(groups))
        if leverage_one_runs:
            press, q2 = float("inf"), float("-inf")
            runs = ", ".join(str(i + 1) for i in leverage_one_runs)
            notes.append(f"run(s) {runs} have leverage 1 (the fit passes through them whatever their values, as "
                         "through a lone centre run of a Box-Behnken design, or a centre run and its replicates): "
                         "leaving them out loses a term, so PRESS and Q^2 are undefined")
        else:
            loo = qr.loo_residuals(residuals, groups)
            press = float(np.sum(loo**2))
            q2 = 1.0 - press / total if total > 0 else float("nan")
        adj = 1.0 - (1.0 - r2) * (n - 1) / dof if np.isfinite(r2) and n > 1 else None
        sigma2 = float(residuals @ residuals) / dof
        variance = np.diag(est.gram_pinv_) if est.rank_ < p else est.qr_.unscaled_cov_diag
        se = np.sqrt(np.maximum(variance * sigma2, 0.0))
        with np.errstate(divide="ignore", invalid="ignore"):
            t = np.where(se > 0, est.coef_ / se, np.inf * np.sign(est.coef_))
        pvals = 2 * stats.t.sf(np.abs(t), dof)
        rows = tuple(
            CoefficientRow(name, float(b), float(s), float(tv), float(pv))
            for name, b, s, tv, pv in zip(est.term_names_, est.coef_, se, t, pvals)
        )
        if est.rank_ < p:
            notes.append(f"rank {est.rank_} < {p} terms: minimum-norm fit, coefficients not unique")
    table = tuple(anova_table(design, est.powers_, list(est.term_names_), y, np.asarray(X, dtype=float)))
    return SurrogateDiagnostics(
        kind=getattr(est, "name", "quadratic"),
        n_samples=n,
        r2=r2,
        press=press,
        q2_loo=q2,
        rmse_holdout=rmse,
        max_error_holdout=max_err,
        n_holdout=n_hold,
        form=est.form,
        n_terms=p,
        rank=est.rank_,
        residual_dof=dof,
        adj_r2=adj,
        saturated=saturated,
        leverage_one_runs=leverage_one_runs,
        loo_residuals=tuple(float(v) for v in loo),
        coefficients=rows,
        notes=tuple(notes),
        anova=table,
        anova_type=ANOVA_TYPE,
    )
