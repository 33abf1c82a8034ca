"""A surrogate of a transformed response: fitted to ``log(y)``, predicting ``y``.

Responses that span orders of magnitude over a design (a pressure drop that grows a
hundredfold as a gap closes, a fatigue life, a stiffness ratio) are poorly fitted by a
quadratic or a stationary GP on their own scale: the few large values dominate the fit
and the small ones, often where the optimum lies, are left to the residuals.  Their
logarithm is usually smooth.  :class:`TransformedSurrogate` fits any surrogate kind to the
transformed response and back-transforms its predictions, so every consumer (optimisers,
refinement, sweep, adaptive loop, report) sees the response in its own units.

* ``predict`` is ``exp(h(x))``, ``h`` the inner model: for a log-normal error the median.
* ``predict_gradient`` is ``exp(h) grad h``, exact.
* ``predict(..., return_std=True)`` gives ``exp(h) sd_h`` (the delta method), for the
  adaptive loop's expected improvement and probability of feasibility.
* The diagnostics are on ``y``: R^2, leave-one-out (the inner model's leave-one-out
  predictions of ``log y``, back-transformed: exact, not approximated), PRESS, Q^2 and the
  hold-out errors.  The coefficient table and the ANOVA are the inner model's, of ``log y``.
* It is not a polynomial in ``x`` (``as_polynomial`` is None), so no global certificate.
"""

from __future__ import annotations

import dataclasses
from typing import Any

import numpy as np
from sklearn.base import BaseEstimator, RegressorMixin, clone
from sklearn.utils.metaestimators import available_if
from sklearn.utils.validation import check_is_fitted, validate_data

from doeflow.surrogates.base import Surrogate
from doeflow.surrogates.diagnostics import SurrogateDiagnostics, fit_statistics

__all__ = ["TRANSFORMS", "TransformedSurrogate", "OutsideDomainError"]

#: Response transforms by name, for ``[surrogates] transform``.
TRANSFORMS = ("log",)


class OutsideDomainError(ValueError):
    """A response value the transform is not defined for (``log`` of a value <= 0)."""


class TransformedSurrogate(Surrogate, RegressorMixin, BaseEstimator):
    """``estimator`` fitted to ``log(y)``; predictions in the units of ``y``.

    Parameters
    ----------
    estimator : Surrogate
        The surrogate of the transformed response (cloned at fit, or refitted in place when
        its ``warm_start`` is set and it was fitted before, as the adaptive loop's GPs are).
    target_transform : {"log"}
        The natural logarithm; every ``y`` must be positive.  (Not ``transform``: scikit-learn
        takes an estimator with a ``transform`` attribute for a transformer.)

    Attributes
    ----------
    estimator_ : Surrogate
        The fitted inner model, of ``log(y)``.
    """

    name = "transformed"

    def __init__(self, estimator=None, target_transform: str = "log"):
        self.estimator = estimator
        self.target_transform = target_transform

    @property
    def supports_sample_weight(self) -> bool:  # type: ignore[override]
        return bool(getattr(self.estimator, "supports_sample_weight", False))

    def fit(self, X, y, **fit_params):
        """Fit the inner estimator to ``log(y)``; ``fit_params`` (``sample_weight``, where the
        inner estimator takes it) go to its ``fit``.  Returns ``self``."""
        if self.target_transform not in TRANSFORMS:
            raise ValueError(f"target_transform: unknown value {self.target_transform!r}; "
                             f"valid: {', '.join(TRANSFORMS)}")
        if self.estimator is None:
            raise ValueError("estimator: give the surrogate of the transformed response")
        _, y_checked = validate_data(self, X, y, y_numeric=True)
        bad = np.flatnonzero(~(y_checked > 0))
        if len(bad):
            raise OutsideDomainError(
                f"the log transform needs positive values; run {bad[0] + 1} has {y_checked[bad[0]]:g}"
                + (f" ({len(bad)} runs in all)" if len(bad) > 1 else ""))
        target = np.log(y_checked)
        reuse = getattr(self.estimator, "warm_start", False) and hasattr(self, "estimator_")
        self.estimator_ = self.estimator_ if reuse else clone(self.estimator)
        if reuse:  # the settings now asked for (warm_start, bounds) with the fitted state kept
            self.estimator_.set_params(**self.estimator.get_params(deep=False))
        # A frame keeps its column names for the inner model; anything else goes as an array.
        frame = X if hasattr(X, "columns") else np.asarray(X, dtype=float)
        self.estimator_.fit(frame, target, **fit_params)
        return self

    # ------------------------------------------------------------------ predictions in y

    def predict(self, X, return_std: bool = False):
        """``exp(h(X))``, and with ``return_std`` the delta method's ``exp(h) sd_h``."""
        check_is_fitted(self)
        if return_std:
            mean, std = self.estimator_.predict(X, return_std=True)
            value = np.exp(mean)
            return value, value * std
        return np.exp(self.estimator_.predict(X))

    @available_if(lambda self: hasattr(self.estimator, "predict_array"))
    def predict_array(self, X: np.ndarray, return_std: bool = False):
        """:meth:`predict` for a plain array (the inner model's fast path)."""
        inner = self.estimator_.predict_array(X, return_std=return_std)
        if return_std:
            value = np.exp(inner[0])
            return value, value * inner[1]
        return np.exp(inner)

    def predict_gradient(self, X) -> np.ndarray:
        """``exp(h) grad h`` in natural units, ``(n, n_features)``."""
        check_is_fitted(self)
        return np.exp(self.estimator_.predict(X))[:, None] * self.estimator_.predict_gradient(X)

    @available_if(lambda self: hasattr(self.estimator, "predict_gradient_array"))
    def predict_gradient_array(self, X: np.ndarray) -> np.ndarray:
        value = np.exp(self.estimator_.predict_array(X))
        return value[:, None] * self.estimator_.predict_gradient_array(X)

    # What the pipeline reads off a fitted model is the inner model's.

    @property
    def training_rows_(self) -> np.ndarray:
        return self.estimator_.training_rows_

    @property
    def length_scales_(self) -> np.ndarray:
        return self.estimator_.length_scales_

    def hyperparameter_label(self, name: str, dimension: int = 0) -> str:
        return self.estimator_.hyperparameter_label(name, dimension)

    # ------------------------------------------------------------------ diagnostics on y

    def diagnose(self, X, y, X_holdout=None, y_holdout=None) -> SurrogateDiagnostics:
        check_is_fitted(self)
        inner = self.estimator_.diagnose(X, np.log(np.asarray(y, dtype=float)))
        stats = fit_statistics(self, X, y, X_holdout, y_holdout)
        y = stats["y"]
        replaced: dict[str, Any] = {"r2": stats["r2"], "rmse_holdout": stats["rmse"],
                                    "max_error_holdout": stats["max_error"], "n_holdout": stats["n_holdout"]}
        if len(inner.loo_residuals) == len(y):
            # log y_i minus its residual is the prediction without run i; its exp is that of y_i.
            loo = y - np.exp(np.log(y) - np.asarray(inner.loo_residuals))
            press = float(np.sum(loo**2))
            replaced.update(press=press, q2_loo=1.0 - press / stats["total"] if stats["total"] > 0 else float("nan"),
                            loo_residuals=tuple(float(v) for v in loo))
        else:
            replaced.update(press=float("nan"), q2_loo=float("nan"), loo_residuals=())
        if inner.adj_r2 is not None and inner.n_terms is not None and len(y) > inner.n_terms:
            replaced["adj_r2"] = 1.0 - (1.0 - stats["r2"]) * (len(y) - 1) / (len(y) - inner.n_terms)
        note = ("fitted to log(y): R^2, Q^2 and the hold-out errors are of y; the coefficients and the ANOVA "
                "are of log(y)")
        return dataclasses.replace(inner, notes=(note,) + tuple(inner.notes), **replaced)

    def describe(self, response: str) -> dict[str, Any]:
        check_is_fitted(self)
        return {**self.estimator_.describe(f"log({response})"), "transform": self.target_transform}

    def as_polynomial(self):
        return None

    def __sklearn_tags__(self):
        tags = super().__sklearn_tags__()
        tags.target_tags.single_output = True
        tags.target_tags.multi_output = False
        tags.target_tags.positive_only = True
        return tags
