"""Polynomial response surfaces (the source's RSM) as a scikit-learn estimator."""

from __future__ import annotations

import warnings
from dataclasses import dataclass
from typing import Any, Literal, Sequence

import numpy as np
from sklearn.base import BaseEstimator, RegressorMixin
from sklearn.linear_model import LinearRegression
from sklearn.utils.validation import _check_sample_weight, check_is_fitted, validate_data

from doeflow.doe.models import FORMS, PolynomialModel
from doeflow.doe.polynomial import monomial_gradient, monomial_hessian, monomials, qr_fit, substitute_affine
from doeflow.errors import DesignError
from doeflow.surrogates.base import PolynomialForm, Surrogate
from doeflow.surrogates.diagnostics import SurrogateDiagnostics, polynomial_diagnostics
from doeflow.validation import setting

__all__ = ["QuadraticSurrogate", "QuadraticOptions", "RankDeficientWarning"]


@dataclass(frozen=True)
class QuadraticOptions:
    """The quadratic (polynomial) surrogate's form."""

    form: Literal["linear", "quadratic", "interaction"] = setting(
        "quadratic", doc="polynomial form: quadratic (1, x, x^2, x_i x_j), interaction (the source's form) or linear")
    interaction_features: tuple[str, ...] | None = setting(
        None, doc="factors that interact in the interaction form (default: all)")


class RankDeficientWarning(UserWarning):
    """The model matrix has lower rank than the model has terms."""


def _input_scaling(X: np.ndarray, bounds) -> tuple[np.ndarray, np.ndarray]:
    """Centre and half-range per feature: from ``bounds`` or the training data."""
    if bounds is not None:
        b = np.asarray(bounds, dtype=float)
        if b.shape != (X.shape[1], 2) or not np.all(b[:, 1] > b[:, 0]):
            raise ValueError(f"input_bounds must be (n_features, 2) with low < high, got shape {b.shape}")
        lo, hi = b[:, 0], b[:, 1]
    else:
        lo, hi = X.min(axis=0), X.max(axis=0)
    center = 0.5 * (lo + hi)
    half = 0.5 * (hi - lo)
    half = np.where(half > 0, half, 1.0)  # a constant feature: any scale will do
    return center, half


class QuadraticSurrogate(Surrogate, RegressorMixin, BaseEstimator):
    """Polynomial least-squares surrogate in one of three forms.

    Parameters
    ----------
    form : {"quadratic", "interaction", "linear"}, default="quadratic"
        ``quadratic``: ``1, x_i, x_i^2, x_i x_j``.  ``interaction``: the source's form,
        ``1, x_i, x_i^2`` plus ``x_i x_j, x_i x_j^2, x_i^2 x_j, x_i^2 x_j^2`` for each pair
        among ``interaction_features``.  ``linear``: ``1, x_i``.
    interaction_features : sequence of str or int, default=None
        Factors that interact (names when fitted on a DataFrame, else column indices);
        ``None`` means all.
    on_rank_deficient : {"warn", "raise"}, default="warn"
        ``warn`` fits the minimum-norm least-squares solution and warns with the rank and
        the term count; ``raise`` refuses with :class:`~doeflow.errors.DesignError`.
    input_bounds : array-like of shape (n_features, 2), default=None
        Bounds for the internal scaling to ``[-1, 1]`` (the design space's); ``None``
        uses the training range.
    terms : sequence of str, default=None
        Keep only these terms (names as in :attr:`term_names_`), e.g. from a sparse fit.

    Attributes
    ----------
    coef_ : ndarray of shape (n_terms,)
        Coefficients in coded units, in the order of :attr:`term_names_`.
    intercept_ : float
        The constant term (also ``coef_[0]`` when the constant is kept).
    term_names_ : list of str
    powers_ : ndarray of shape (n_terms, n_features_in_)
    rank_ : int
        Rank of the model matrix.
    center_, half_range_ : ndarray of shape (n_features_in_,)
        The internal scaling ``u = (x - center_) / half_range_``.
    n_features_in_, feature_names_in_
    """

    Options = QuadraticOptions
    polynomial = True  # certifiable; the DOE is checked against its model's rank
    supports_sample_weight = True

    def __init__(
        self,
        form: str = "quadratic",
        interaction_features: Sequence[str | int] | None = None,
        on_rank_deficient: str = "warn",
        input_bounds=None,
        terms: Sequence[str] | None = None,
    ):
        self.form = form
        self.interaction_features = interaction_features
        self.on_rank_deficient = on_rank_deficient
        self.input_bounds = input_bounds
        self.terms = terms

    # ------------------------------------------------------------------ fitting

    def _model(self, n_features: int) -> PolynomialModel:
        if self.form not in FORMS:
            raise ValueError(f"form: unknown value {self.form!r}; valid: {', '.join(FORMS)}")
        feats = None
        if self.form == "interaction" and self.interaction_features is not None:
            names = list(getattr(self, "feature_names_in_", []))
            feats = []
            for f in self.interaction_features:
                if isinstance(f, (int, np.integer)) and not isinstance(f, bool):
                    if not 0 <= f < n_features:
                        raise ValueError(f"interaction_features: index {f} out of range for {n_features} features")
                    feats.append(int(f))
                elif isinstance(f, str) and f in names:
                    feats.append(names.index(f))
                else:
                    valid = ", ".join(names) if names else f"indices 0..{n_features - 1}"
                    raise ValueError(f"interaction_features: unknown feature {f!r}; valid: {valid}")
            feats = tuple(feats)
        return PolynomialModel(self.form, n_features, feats)

    def _feature_labels(self) -> list[str]:
        if hasattr(self, "feature_names_in_"):
            return [str(n) for n in self.feature_names_in_]
        return [f"x{i}" for i in range(self.n_features_in_)]

    def fit(self, X, y, sample_weight=None):
        """(Weighted) least squares on the model matrix in coded units.  Returns ``self``.

        ``sample_weight`` gives a local (moving least squares) fit, as the sequential
        refinement uses; zero weights drop points.
        """
        if self.on_rank_deficient not in ("warn", "raise"):
            raise ValueError(f"on_rank_deficient: unknown value {self.on_rank_deficient!r}; valid: warn, raise")
        X, y = validate_data(self, X, y, y_numeric=True)
        weights = _check_sample_weight(sample_weight, X)
        model = self._model(X.shape[1])
        # Scale from the points that count: zero weight is the same as leaving a point out.
        self.center_, self.half_range_ = _input_scaling(X[weights > 0] if np.any(weights > 0) else X, self.input_bounds)
        U = (X - self.center_) / self.half_range_
        powers = model.powers
        names = model.term_names(self._feature_labels())
        if self.terms is not None:
            keep = [names.index(t) for t in self.terms if t in names]
            unknown = [t for t in self.terms if t not in names]
            if unknown:
                raise ValueError(f"terms: unknown term {unknown[0]!r}; the {self.form} form has {', '.join(names)}")
            powers, names = powers[keep], [names[i] for i in keep]
        self.powers_ = powers
        self.term_names_ = names
        design = self._design_matrix(U)
        root = np.sqrt(weights)
        weighted = design * root[:, None]
        # One rank-revealing QR gives the rank, the leverages and the standard errors.
        self.qr_ = qr_fit(weighted)
        self.rank_ = self.qr_.rank
        n_terms = len(names)
        n_used = int(np.count_nonzero(weights))
        if self.rank_ < n_terms:
            message = (
                f"the design estimates {self.rank_} of the model's {n_terms} terms "
                f"(rank {self.rank_} < {n_terms} terms, {n_used} samples)"
            )
            if self.on_rank_deficient == "raise":
                raise DesignError(message)
            warnings.warn(message + "; fitting the minimum-norm least-squares solution", RankDeficientWarning, stacklevel=2)
        self.regressor_ = LinearRegression(fit_intercept=False).fit(design, y, sample_weight=weights)
        self.coef_ = np.asarray(self.regressor_.coef_, dtype=float).ravel()
        constant = [i for i, row in enumerate(powers) if not row.any()]
        self.intercept_ = float(self.coef_[constant[0]]) if constant else 0.0
        residuals = (y - design @ self.coef_) * root
        self.n_samples_fit_ = n_used
        self.residual_dof_ = n_used - self.rank_
        self.sigma2_ = float(residuals @ residuals / self.residual_dof_) if self.residual_dof_ > 0 else float("nan")
        self.gram_pinv_ = self.qr_.unscaled_cov if self.rank_ == n_terms else np.linalg.pinv(weighted.T @ weighted)
        return self

    # ------------------------------------------------------------------ evaluation

    def _coded(self, X) -> np.ndarray:
        check_is_fitted(self)
        X = validate_data(self, X, reset=False)
        return (X - self.center_) / self.half_range_

    def _design_matrix(self, U: np.ndarray) -> np.ndarray:
        return monomials(U, self.powers_)

    def predict(self, X, return_std: bool = False):
        """Predictions; with ``return_std`` also the standard error of the fitted mean.

        The standard error is ``sqrt(s^2 x' (X'X)^+ x)`` with ``s^2`` the residual mean
        square; it is NaN when the model is saturated (no residual degrees of freedom).
        """
        U = self._coded(X)
        design = self._design_matrix(U)
        mean = design @ self.coef_
        if not return_std:
            return mean
        var = np.einsum("ij,jk,ik->i", design, self.gram_pinv_, design) * self.sigma2_
        return mean, np.sqrt(np.maximum(var, 0.0))

    def model_matrix(self, X) -> np.ndarray:
        """The fitted form's model matrix at ``X`` (coded units inside)."""
        return self._design_matrix(self._coded(X))

    def predict_gradient(self, X) -> np.ndarray:
        """Analytic gradient of the prediction in natural units, ``(n_samples, n_features)``."""
        return monomial_gradient(self._coded(X), self.powers_, self.coef_) / self.half_range_

    def predict_hessian(self, X) -> np.ndarray:
        """Analytic Hessian in natural units, ``(n_samples, n_features, n_features)``."""
        H = monomial_hessian(self._coded(X), self.powers_, self.coef_)
        return H / np.outer(self.half_range_, self.half_range_)

    # ------------------------------------------------------------------ reporting

    def coefficients(self, units: str = "coded") -> dict[str, float]:
        """Coefficients by term name, in ``coded`` or ``natural`` units.

        Natural-unit coefficients multiply monomials of the raw factors.  The full forms
        are closed under the affine change of variables, so both use the same terms; a
        sparse term set may gain lower-order terms in natural units.
        """
        check_is_fitted(self)
        if units == "coded":
            return dict(zip(self.term_names_, self.coef_.tolist()))
        if units != "natural":
            raise ValueError("units: valid values are coded, natural")
        return {self._term_name(key): value for key, value in self._natural_coefficients().items()}

    def _term_name(self, key: tuple[int, ...]) -> str:
        parts = []
        for name, power in zip(self._feature_labels(), key):
            if power == 1:
                parts.append(name)
            elif power > 1:
                parts.append(f"{name}^{power}")
        return "*".join(parts) or "1"

    def _natural_coefficients(self) -> dict[tuple[int, ...], float]:
        # u = (x - m) / h = -m / h + x / h: an affine substitution.
        return substitute_affine(self.powers_, self.coef_, -self.center_ / self.half_range_, 1.0 / self.half_range_)

    def equation(self, response: str = "y", digits: int = 3) -> str:
        """The fitted polynomial in natural units, written like the source's Eq. 6-2."""
        parts = []
        for i, (name, value) in enumerate(self.coefficients("natural").items()):
            text = f"{abs(value):.{digits - 1}e}"
            term = text if name == "1" else f"{text}*{name}"
            sign = "-" if value < 0 else "+"
            parts.append((f"-{term}" if value < 0 else term) if i == 0 else f" {sign} {term}")
        return f"{response} = " + "".join(parts)

    # ------------------------------------------------------------------ plug-in protocol

    @classmethod
    def from_options(cls, options: QuadraticOptions, *, input_bounds, random_state=None) -> QuadraticSurrogate:
        features = list(options.interaction_features) if options.interaction_features else None
        return cls(form=options.form, interaction_features=features, on_rank_deficient="raise",
                   input_bounds=input_bounds)

    def diagnose(self, X, y, X_holdout=None, y_holdout=None) -> SurrogateDiagnostics:
        return polynomial_diagnostics(self, X, y, X_holdout, y_holdout)

    def describe(self, response: str) -> dict[str, Any]:
        return {"equation": self.equation(response), "coefficients_natural": self.coefficients("natural")}

    def as_polynomial(self) -> PolynomialForm:
        check_is_fitted(self)
        return PolynomialForm(self.powers_, self.coef_, self.center_, self.half_range_)

    def __sklearn_tags__(self):
        tags = super().__sklearn_tags__()
        tags.target_tags.single_output = True
        tags.target_tags.multi_output = False
        return tags
