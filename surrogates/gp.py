"""Gaussian-process surrogate on scikit-learn's ``GaussianProcessRegressor``."""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, Literal

import numpy as np
from scipy.linalg import cho_solve
from sklearn.base import BaseEstimator, RegressorMixin
from sklearn.gaussian_process import GaussianProcessRegressor
from sklearn.gaussian_process.kernels import RBF, ConstantKernel, Matern, WhiteKernel
from sklearn.utils.validation import check_is_fitted, validate_data

from doeflow.surrogates.base import Surrogate
from doeflow.surrogates.diagnostics import SurrogateDiagnostics, fit_statistics
from doeflow.validation import FieldError, setting

__all__ = ["GaussianProcessSurrogate", "GPOptions"]


@dataclass(frozen=True)
class GPOptions:
    """The Gaussian process: kernel and fitting."""

    kernel: Literal["auto", "matern", "rbf"] = setting(
        "auto", doc="ARD kernel: auto (the lowest leave-one-out error of Matern 3/2, Matern 5/2 and RBF), matern or rbf")
    nu: float | None = setting(None, exclusive_minimum=0.0,
                               doc="Matern smoothness: 0.5, 1.5 or 2.5 (kernel = \"matern\" only; default 2.5)")
    noise: bool = setting(False, doc="fit a white-noise term (noisy simulators)")
    n_restarts_optimizer: int = setting(3, minimum=0, doc="restarts of the marginal-likelihood optimiser")
    alpha: float = setting(1e-10, exclusive_minimum=0.0, doc="jitter added to the kernel diagonal")
    max_points: int = setting(1000, minimum=2, doc="fit on a random subset of at most this many points (cost ~ n^3)")

    def __post_init__(self) -> None:
        if self.nu is not None and self.nu not in (0.5, 1.5, 2.5):
            raise FieldError("nu", "must be 0.5, 1.5 or 2.5 for the Matern kernel (or use kernel = \"rbf\")")
        if self.nu is not None and self.kernel != "matern":
            raise FieldError("nu", f"applies only with kernel = \"matern\" (kernel is {self.kernel!r})")

_NUS = (0.5, 1.5, 2.5, math.inf)


class GaussianProcessSurrogate(Surrogate, RegressorMixin, BaseEstimator):
    """Gaussian process with an ARD Matern or RBF kernel.

    Inputs are scaled to ``[0, 1]`` (by ``input_bounds`` or the training range) and
    targets normalised to zero mean and unit variance, so the length-scale bounds are in
    fractions of each factor's range.  The kernel is ``C * k(l_1..l_d) [+ White]``.

    Parameters
    ----------
    kernel : {"matern", "rbf", "auto"}, default="matern"
        ``auto`` fits the ARD Matern 3/2, Matern 5/2 and RBF kernels and keeps the one with
        the smallest exact leave-one-out RMSE (``kernel_choice_``; every candidate's in
        ``kernel_scores_``).
    nu : float, default=2.5
        Matern smoothness: 0.5, 1.5, 2.5 or inf (inf is the RBF).
    noise : bool, default=False
        Add a fitted white-noise term (for noisy simulators); deterministic simulators
        interpolate with only the ``alpha`` jitter.
    noise_level : float, default=1e-6
        Initial noise variance (normalised units) when ``noise`` is on.
    noise_level_bounds : tuple, default=(1e-12, 1e-1)
    length_scale_bounds : tuple, default=(1e-2, 1e2)
    constant_bounds : tuple, default=(1e-3, 1e3)
    n_restarts_optimizer : int, default=5
    alpha : float, default=1e-10
        Jitter added to the kernel diagonal.
    input_bounds : array-like of shape (n_features, 2), default=None
    random_state : int, default=None
    warm_start : bool, default=False
        Start the marginal-likelihood optimiser from the hyperparameters of the previous
        call to ``fit`` (of each ``auto`` candidate), as in scikit-learn's other
        ``warm_start`` estimators; the random restarts still run.  For refits on growing
        data (adaptive infill), where the optimum moves little.

    Attributes
    ----------
    gpr_ : GaussianProcessRegressor
    kernel_ : kernel with the fitted hyperparameters
    length_scales_ : ndarray of shape (n_features_in_,)
        In fractions of each factor's range.
    candidate_kernels_ : dict
        The fitted kernel of each candidate (one unless ``kernel="auto"``): where a warm
        start begins.
    y_mean_, y_scale_ : float
    lower_, span_ : ndarray
        Input scaling ``s = (x - lower_) / span_``.
    """

    Options = GPOptions

    def __init__(
        self,
        kernel: str = "matern",
        nu: float = 2.5,
        noise: bool = False,
        noise_level: float = 1e-6,
        noise_level_bounds=(1e-12, 1e-1),
        length_scale_bounds=(1e-2, 1e2),
        constant_bounds=(1e-3, 1e3),
        n_restarts_optimizer: int = 5,
        alpha: float = 1e-10,
        input_bounds=None,
        random_state=None,
        warm_start: bool = False,
    ):
        self.kernel = kernel
        self.nu = nu
        self.noise = noise
        self.noise_level = noise_level
        self.noise_level_bounds = noise_level_bounds
        self.length_scale_bounds = length_scale_bounds
        self.constant_bounds = constant_bounds
        self.n_restarts_optimizer = n_restarts_optimizer
        self.alpha = alpha
        self.input_bounds = input_bounds
        self.random_state = random_state
        self.warm_start = warm_start

    #: The candidates of ``kernel = "auto"``: (label, kernel, nu).
    AUTO_CANDIDATES = (("matern-1.5", "matern", 1.5), ("matern-2.5", "matern", 2.5), ("rbf", "rbf", math.inf))

    def _kernel(self, d: int, kernel: str | None = None, nu: float | None = None):
        kernel = self.kernel if kernel is None else kernel
        nu = self.nu if nu is None else nu
        if kernel not in ("matern", "rbf"):
            raise ValueError(f"kernel: unknown value {kernel!r}; valid: matern, rbf, auto")
        if kernel == "matern" and nu not in _NUS:
            raise ValueError(f"nu: must be one of 0.5, 1.5, 2.5, inf; got {nu!r}")
        if kernel == "rbf" or nu == math.inf:
            base = RBF(length_scale=np.full(d, 0.5), length_scale_bounds=self.length_scale_bounds)
        else:
            base = Matern(length_scale=np.full(d, 0.5), length_scale_bounds=self.length_scale_bounds, nu=nu)
        k = ConstantKernel(1.0, self.constant_bounds) * base
        if self.noise:
            k = k + WhiteKernel(self.noise_level, self.noise_level_bounds)
        return k

    def fit(self, X, y):
        """Fit the hyperparameters by maximum marginal likelihood.  Returns ``self``."""
        previous = getattr(self, "candidate_kernels_", {}) if self.warm_start else {}
        previous_features = getattr(self, "n_features_in_", None)
        X, y = validate_data(self, X, y, y_numeric=True)
        if previous_features != X.shape[1]:
            previous = {}
        if self.input_bounds is not None:
            b = np.asarray(self.input_bounds, dtype=float)
            if b.shape != (X.shape[1], 2) or not np.all(b[:, 1] > b[:, 0]):
                raise ValueError("input_bounds must be (n_features, 2) with low < high")
            self.lower_, span = b[:, 0], b[:, 1] - b[:, 0]
        else:
            self.lower_, span = X.min(axis=0), np.ptp(X, axis=0)
        self.span_ = np.where(span > 0, span, 1.0)
        S = (X - self.lower_) / self.span_
        self.y_mean_ = float(np.mean(y))
        scale = float(np.std(y))
        self.y_scale_ = scale if scale > 0 else 1.0
        target = (y - self.y_mean_) / self.y_scale_
        self.X_train_scaled_ = S

        def start(label: str, kernel: str | None = None, nu: float | None = None):
            # A fitted kernel keeps the bounds; its hyperparameters are the optimiser's first start.
            fitted = previous.get(label)
            return fitted if fitted is not None else self._kernel(X.shape[1], kernel, nu)

        if self.kernel == "auto":
            fits = {}
            for label, kernel, nu in self.AUTO_CANDIDATES:
                self.gpr_ = self._regressor(start(label, kernel, nu)).fit(S, target)
                self.kernel_ = self.gpr_.kernel_
                fits[label] = (float(np.sqrt(np.mean(self.loo_residuals() ** 2))), self.gpr_)
            self.kernel_scores_ = {label: score for label, (score, _) in fits.items()}
            self.kernel_choice_ = min(self.kernel_scores_, key=self.kernel_scores_.get)
            self.gpr_ = fits[self.kernel_choice_][1]
            self.candidate_kernels_ = {label: gpr.kernel_ for label, (_, gpr) in fits.items()}
        else:
            self.kernel_choice_ = "rbf" if self.kernel == "rbf" or self.nu == math.inf else f"matern-{self.nu:g}"
            self.gpr_ = self._regressor(start(self.kernel_choice_)).fit(S, target)
            self.kernel_scores_ = {}
            self.candidate_kernels_ = {self.kernel_choice_: self.gpr_.kernel_}
        self.kernel_ = self.gpr_.kernel_
        self._alpha_vector = np.asarray(self.gpr_.alpha_).ravel()
        return self

    def _regressor(self, kernel) -> GaussianProcessRegressor:
        return GaussianProcessRegressor(kernel=kernel, alpha=self.alpha, normalize_y=False,
                                        n_restarts_optimizer=self.n_restarts_optimizer, random_state=self.random_state)

    def predict_array(self, X: np.ndarray) -> np.ndarray:
        """Posterior mean at many points given as a plain array in the training columns' order.

        The optimisers call this thousands of times with a few points each: it skips
        scikit-learn's input validation and evaluates the fitted kernel directly.
        """
        S = (np.atleast_2d(np.asarray(X, dtype=float)) - self.lower_) / self.span_
        return self.y_mean_ + self.y_scale_ * (self.kernel_(S, self.X_train_scaled_) @ self._alpha_vector)

    # ------------------------------------------------------------------ kernel parts

    def _parts(self):
        """(signal variance, length scales, nu or inf) of the fitted kernel."""
        k = self.kernel_
        product_kernel = k.k1 if isinstance(k.k2, WhiteKernel) else k
        constant, base = product_kernel.k1, product_kernel.k2
        nu = math.inf if isinstance(base, RBF) and not isinstance(base, Matern) else base.nu
        return float(constant.constant_value), np.atleast_1d(base.length_scale).astype(float), nu

    @property
    def length_scales_(self) -> np.ndarray:
        check_is_fitted(self)
        return self._parts()[1]

    def _scaled(self, X) -> np.ndarray:
        check_is_fitted(self)
        X = validate_data(self, X, reset=False)
        return (X - self.lower_) / self.span_

    def predict(self, X, return_std: bool = False):
        """Posterior mean (and standard deviation) in the target's units."""
        S = self._scaled(X)
        if return_std:
            mean, std = self.gpr_.predict(S, return_std=True)
            return self.y_mean_ + self.y_scale_ * mean, self.y_scale_ * std
        return self.y_mean_ + self.y_scale_ * self.gpr_.predict(S)

    def predict_gradient(self, X) -> np.ndarray:
        """Analytic gradient of the posterior mean in natural units, ``(n, n_features)``.

        ``mu(x) = m + s sum_i alpha_i k(x, x_i)``; for the stationary kernels
        ``dk/dx_d = -sigma^2 g(r) (x_d - x_id) / l_d^2`` with ``g = exp(-r^2/2)`` (RBF),
        ``3 exp(-sqrt3 r)`` (nu 1.5), ``5/3 (1 + sqrt5 r) exp(-sqrt5 r)`` (nu 2.5) and
        ``exp(-r) / r`` (nu 0.5, zero at a training point where it is not differentiable).
        """
        return self._gradient_scaled(self._scaled(X))

    def predict_gradient_array(self, X: np.ndarray) -> np.ndarray:
        """:meth:`predict_gradient` for a plain array, without input validation (optimisers)."""
        return self._gradient_scaled((np.atleast_2d(np.asarray(X, dtype=float)) - self.lower_) / self.span_)

    def _gradient_scaled(self, S: np.ndarray) -> np.ndarray:
        sigma2, ell, nu = self._parts()
        diff = (S[:, None, :] - self.X_train_scaled_[None, :, :]) / ell  # (n, m, d) in length scales
        r = np.sqrt(np.sum(diff**2, axis=2))
        if nu == math.inf:
            g = np.exp(-0.5 * r**2)
        elif nu == 2.5:
            g = (5.0 / 3.0) * (1 + math.sqrt(5) * r) * np.exp(-math.sqrt(5) * r)
        elif nu == 1.5:
            g = 3.0 * np.exp(-math.sqrt(3) * r)
        else:
            with np.errstate(divide="ignore", invalid="ignore"):
                g = np.where(r > 0, np.exp(-r) / r, 0.0)
        dk = -sigma2 * g[:, :, None] * diff / ell  # d k / d s, (n, m, d)
        alpha = np.asarray(self.gpr_.alpha_).ravel()
        grad_scaled = np.einsum("nmd,m->nd", dk, alpha)
        return self.y_scale_ * grad_scaled / self.span_

    def loo_residuals(self) -> np.ndarray:
        """Exact leave-one-out residuals ``y_i - mu_-i(x_i)`` at fixed hyperparameters.

        Rasmussen & Williams (2006), Eq. 5.12: ``r_i = alpha_i / [K^-1]_ii``.
        """
        check_is_fitted(self)
        L = self.gpr_.L_
        K_inv = cho_solve((L, True), np.eye(L.shape[0]))
        alpha = np.asarray(self.gpr_.alpha_).ravel()
        return self.y_scale_ * alpha / np.diag(K_inv)

    # ------------------------------------------------------------------ plug-in protocol

    @classmethod
    def from_options(cls, options: GPOptions, *, input_bounds, random_state=None) -> GaussianProcessSurrogate:
        return cls(kernel=options.kernel, nu=2.5 if options.nu is None else options.nu, noise=options.noise,
                   n_restarts_optimizer=options.n_restarts_optimizer, alpha=options.alpha,
                   input_bounds=input_bounds, random_state=random_state)

    def diagnose(self, X, y, X_holdout=None, y_holdout=None) -> SurrogateDiagnostics:
        stats = fit_statistics(self, X, y, X_holdout, y_holdout)
        press = float(np.sum(self.loo_residuals() ** 2))
        total = stats["total"]
        q2 = 1.0 - press / total if total > 0 else float("nan")
        notes = ("leave-one-out at the fitted hyperparameters (not refitted per point)",)
        return SurrogateDiagnostics(self.name, stats["n"], stats["r2"], press, q2, stats["rmse"], stats["max_error"],
                                    stats["n_holdout"], notes=notes)

    def describe(self, response: str) -> dict[str, Any]:
        return {"length_scales": self.length_scales_.tolist(), "kernel_choice": self.kernel_choice_,
                "kernel_scores_loo_rmse": dict(self.kernel_scores_)}

    def __sklearn_tags__(self):
        tags = super().__sklearn_tags__()
        tags.target_tags.single_output = True
        tags.target_tags.multi_output = False
        return tags
