"""Sparse response surfaces: L1 (lasso) term selection along scikit-learn's lasso path.

With few residual degrees of freedom (21 terms on 27 runs) a full polynomial fits noise.
:func:`lasso_select` walks the lasso path ``min |y - Z b|^2 / 2n + lambda |b|_1`` over the
standardised non-constant terms, refits each distinct support by ordinary least squares
(the relaxed lasso) and scores it by its leave-one-out PRESS (exact, hat-matrix form).
The chosen support is the smallest whose PRESS is within one standard error of the best
(Breiman's one-standard-error rule; the error of PRESS comes from the spread of the
squared leave-one-out residuals), so noise does not buy extra terms.  ``heredity`` adds every lower-order term
a kept term contains (``k c^2`` keeps ``k``, ``c``, ``c^2``, ``k c``), which keeps the model
meaningful in natural units.
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass

import numpy as np

from doeflow.doe.polynomial import qr_fit, replicate_groups
from doeflow.surrogates.quadratic import QuadraticSurrogate, RankDeficientWarning

__all__ = ["SparseFit", "lasso_select"]


@dataclass(frozen=True)
class SparseFit:
    form: str
    terms: tuple[str, ...]
    all_terms: tuple[str, ...]
    lam: float
    press: float
    full_press: float
    rmse_holdout: float | None
    full_rmse_holdout: float | None
    model: QuadraticSurrogate
    path: tuple[tuple[float, int, float], ...]  # (lambda, support size, PRESS)

    def to_dict(self) -> dict:
        return {
            "form": self.form,
            "terms": list(self.terms),
            "n_terms": len(self.terms),
            "n_terms_full": len(self.all_terms),
            "lambda": self.lam,
            "press": self.press,
            "full_press": self.full_press,
            "rmse_holdout": self.rmse_holdout,
            "full_rmse_holdout": self.full_rmse_holdout,
        }


def _loo_residuals(A: np.ndarray, y: np.ndarray, groups: tuple[np.ndarray, ...] | None = None) -> np.ndarray | None:
    """Exact leave-one-out residuals ``e_i / (1 - h_ii)``, or None when undefined; the runs of
    each of ``groups`` (a point's replicates; default: ``A``'s identical rows) are left out together."""
    if A.shape[1] >= A.shape[0]:
        return None
    fit = qr_fit(A)
    if fit.rank < A.shape[1]:
        return None
    groups = replicate_groups(A) if groups is None else groups
    if fit.unleavable_runs(groups):
        return None
    return fit.loo_residuals(fit.residuals(y), groups)


def _press(A: np.ndarray, y: np.ndarray) -> float:
    loo = _loo_residuals(A, y)
    return float("inf") if loo is None else float(np.sum(loo**2))


def _closure(selected: set[int], powers: np.ndarray) -> set[int]:
    """Add every term whose exponents are componentwise below a selected one's."""
    if not selected:
        return set()
    powers = np.asarray(powers)
    chosen = powers[sorted(selected)]  # (n_selected, n_vars)
    below = np.all(powers[None, :, :] <= chosen[:, None, :], axis=-1).any(axis=0)
    return set(selected) | {int(j) for j in np.flatnonzero(below)}


def lasso_select(
    X,
    y,
    form: str = "quadratic",
    interaction_features=None,
    input_bounds=None,
    X_holdout=None,
    y_holdout=None,
    n_lambdas: int = 40,
    heredity: bool = True,
) -> SparseFit:
    """Select polynomial terms by the lasso path and leave-one-out PRESS.

    Returns
    -------
    SparseFit
        The selected terms, a :class:`QuadraticSurrogate` fitted on them, and the PRESS and
        hold-out RMSE of the sparse and the full model.
    """
    from sklearn.exceptions import ConvergenceWarning
    from sklearn.linear_model import lasso_path

    y = np.asarray(y, dtype=float)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RankDeficientWarning)
        full = QuadraticSurrogate(form=form, interaction_features=interaction_features,
                                  input_bounds=input_bounds).fit(X, y)
    A = full.model_matrix(X)
    names = list(full.term_names_)
    constant = [i for i, row in enumerate(full.powers_) if not row.any()]
    others = [i for i in range(A.shape[1]) if i not in constant]
    Z = A[:, others]
    mean, std = Z.mean(axis=0), Z.std(axis=0)
    usable = std > 1e-12
    Zs = (Z[:, usable] - mean[usable]) / std[usable]
    yc = y - y.mean()
    n = len(y)
    lam_max = float(np.max(np.abs(Zs.T @ yc)) / n) if Zs.size else 0.0
    grid = lam_max * np.logspace(0, -5, n_lambdas) if lam_max > 0 else np.array([0.0])
    # The same objective |y - Z b|^2 / 2n + lambda |b|_1 on the whole grid, warm-started by
    # coordinate descent along the path.
    if Zs.shape[1] and lam_max > 0:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", ConvergenceWarning)
            _, coefs, _ = lasso_path(Zs, yc, alphas=grid, max_iter=100_000, tol=1e-10)
    else:
        coefs = np.zeros((Zs.shape[1], len(grid)))
    usable_index = [others[k] for k in np.flatnonzero(usable)]
    replicates = replicate_groups(A)  # of the full model's rows: the design's replicated points
    seen: dict[frozenset, tuple[float, float]] = {}  # support -> (PRESS, its standard error)
    path = []
    candidates: dict[frozenset, float] = {}  # support -> first lambda reaching it
    for value, b in zip(grid, coefs.T):
        threshold = 1e-6 * max(np.max(np.abs(b)), 1e-300)
        chosen = {usable_index[k] for k in np.flatnonzero(np.abs(b) > threshold)}
        support = set(constant) | chosen
        if heredity:
            support = _closure(support, full.powers_)
        key = frozenset(support)
        if key not in seen:
            loo = _loo_residuals(A[:, sorted(support)], y, replicates)
            if loo is None:
                seen[key] = (float("inf"), float("inf"))
            else:
                squared = loo**2
                seen[key] = (float(np.sum(squared)), float(np.sqrt(len(squared)) * np.std(squared)))
        candidates.setdefault(key, float(value))
        path.append((float(value), len(support), seen[key][0]))
    finite = [k for k in candidates if np.isfinite(seen[k][0])]
    if not finite:
        raise RuntimeError("the lasso path gave no support with a defined leave-one-out error")
    best_key = min(finite, key=lambda k: seen[k][0])
    threshold = seen[best_key][0] + seen[best_key][1]
    chosen_key = min((k for k in finite if seen[k][0] <= threshold), key=lambda k: (len(k), seen[k][0]))
    best = (seen[chosen_key][0], len(chosen_key), candidates[chosen_key], chosen_key)
    selected = [names[i] for i in sorted(best[3])]
    model = QuadraticSurrogate(form=form, interaction_features=interaction_features,
                               input_bounds=input_bounds, terms=selected).fit(X, y)

    def holdout(est):
        if X_holdout is None or y_holdout is None:
            return None
        err = np.asarray(y_holdout, dtype=float) - est.predict(X_holdout)
        return float(np.sqrt(np.mean(err**2)))

    return SparseFit(
        form=form,
        terms=tuple(selected),
        all_terms=tuple(names),
        lam=best[2],
        press=best[0],
        full_press=_press(A, y),
        rmse_holdout=holdout(model),
        full_rmse_holdout=holdout(full),
        model=model,
        path=tuple(path),
    )
