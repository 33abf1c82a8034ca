"""Gaussian-process surrogate on scikit-learn's ``GaussianProcessRegressor``."""

from __future__ import annotations

import math
import typing
import warnings
from dataclasses import dataclass
from typing import Any, Literal

import numpy as np
from scipy.linalg import cho_solve, solve_triangular
from sklearn.base import BaseEstimator, RegressorMixin
from sklearn.exceptions import ConvergenceWarning
from sklearn.gaussian_process import GaussianProcessRegressor
from sklearn.gaussian_process.kernels import RBF, ConstantKernel, DotProduct, Exponentiation, Matern, Sum, WhiteKernel
from sklearn.utils import check_random_state
from sklearn.utils.validation import check_is_fitted, validate_data

from doeflow.doe.polynomial import replicate_groups
from doeflow.surrogates.base import Surrogate
from doeflow.surrogates.diagnostics import SurrogateDiagnostics, fit_statistics
from doeflow.surrogates.likelihood import LikelihoodSearch, is_signal_variance, prior_layout
from doeflow.validation import FieldError, as_choice, setting

__all__ = ["GaussianProcessSurrogate", "GPOptions", "LikelihoodSearch"]

Trend = Literal["constant", "linear", "quadratic", "auto"]
TRENDS: tuple[str, ...] = typing.get_args(Trend)


@dataclass(frozen=True)
class GPOptions:
    """The Gaussian process: kernel and fitting."""

    kernel: Literal["auto", "matern", "rbf"] = setting(
        "auto", doc="ARD kernel: auto (the lowest leave-one-out error of Matern 3/2, Matern 5/2 and RBF), matern or rbf")
    nu: float | None = setting(None, exclusive_minimum=0.0,
                               doc="Matern smoothness: 0.5, 1.5 or 2.5 (kernel = \"matern\" only; default 2.5)")
    trend: Trend = setting(
        "constant", doc="the GP's mean: constant (ordinary kriging), linear or quadratic (a Bayesian polynomial "
                        "added to the kernel, as universal kriging), or auto (constant or quadratic, the lower "
                        "leave-one-out error)")
    noise: bool = setting(False, doc="fit a white-noise term (noisy simulators)")
    n_restarts_optimizer: int = setting(3, minimum=0, doc="restarts of the marginal-likelihood optimiser")
    alpha: float = setting(1e-10, exclusive_minimum=0.0, doc="jitter added to the kernel diagonal")
    max_points: int = setting(1000, minimum=2, doc="fit on a random subset (drawn from study.seed) of at most this "
                                                     "many points (cost ~ n^3); the other points are an extra hold-out")
    prior: float = setting(0.0, minimum=0.0, doc="weight of a prior on the length scales (near the box's size) and "
                                                 "the signal variance, Optuna's GP sampler's; 0: maximum likelihood")

    def __post_init__(self) -> None:
        as_choice(self.trend, "trend", TRENDS)
        if self.nu is not None and self.nu not in (0.5, 1.5, 2.5):
            raise FieldError("nu", "must be 0.5, 1.5 or 2.5 for the Matern kernel (or use kernel = \"rbf\")")
        if self.nu is not None and self.kernel != "matern":
            raise FieldError("nu", f"applies only with kernel = \"matern\" (kernel is {self.kernel!r})")

_NUS = (0.5, 1.5, 2.5, math.inf)
#: The candidates of ``trend = "auto"``.
_AUTO_TRENDS = ("constant", "quadratic")
#: Bounds of the trend's amplitude (normalised targets: low enough to switch it off) and of
#: its dot product's offset (the weight of the lower-order terms).
_TREND_AMPLITUDE_BOUNDS, _TREND_OFFSET_BOUNDS = (1e-6, 1e3), (1e-2, 1e2)


class _CentredDotProduct(DotProduct):
    """``sigma_0^2 + (s - 1/2) . (s' - 1/2)``: the dot product about the box's centre.

    The scaled inputs lie in ``[0, 1]``; about the centre the polynomial prior treats every
    corner alike instead of favouring the box's lower corner.
    """

    def __call__(self, X, Y=None, eval_gradient=False):
        return super().__call__(np.asarray(X) - 0.5, None if Y is None else np.asarray(Y) - 0.5, eval_gradient)

    def diag(self, X):
        return super().diag(np.asarray(X) - 0.5)


class GaussianProcessSurrogate(Surrogate, RegressorMixin, BaseEstimator):
    """Gaussian process with an ARD Matern or RBF kernel.

    Inputs are scaled to ``[0, 1]`` (by ``input_bounds`` or the training range) and
    targets normalised to zero mean and unit variance, so the length-scale bounds are in
    fractions of each factor's range.  The kernel is ``C * k(l_1..l_d) [+ C_t * T] [+ White]``,
    ``T`` the trend's polynomial kernel (``trend``).

    Parameters
    ----------
    kernel : {"matern", "rbf", "auto"}, default="matern"
        ``auto`` fits the ARD Matern 3/2, Matern 5/2 and RBF kernels and keeps the one with
        the smallest exact leave-one-out RMSE (``kernel_choice_``; every candidate's in
        ``kernel_scores_``).
    trend : {"constant", "linear", "quadratic", "auto"}, default="constant"
        The prior mean.  ``constant`` is ordinary kriging (the normalised targets' zero
        mean).  ``linear`` and ``quadratic`` add ``C_t (sigma_0^2 + u . u')^p`` (``p`` = 1
        or 2, ``u`` the inputs about the box's centre) to the kernel: a Bayesian polynomial
        whose coefficients are integrated out, the kernel form of universal kriging (DACE's
        and SMT's ``regr``/``poly`` = linear, quadratic).  Unlike a least-squares trend it
        needs no more points than terms, and the marginal likelihood sets its weight.
        ``auto`` fits ``constant`` and ``quadratic`` and keeps the one with the smaller
        leave-one-out RMSE (``trend_choice_``; with ``kernel="auto"`` every pair is a
        candidate).  On responses that are nearly quadratic over the box (many
        simulators' over a design range) the quadratic trend extrapolates between sparse
        points where a stationary kernel reverts to the mean.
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
    prior : float, default=0.0
        The weight of a prior on the length scales and the signal variance (Optuna's GP
        sampler's, :mod:`doeflow.surrogates.likelihood`): the fit maximises the log marginal
        likelihood plus ``prior`` times the log prior, which keeps length scales near the
        box's size on a handful of points.  0 is maximum likelihood.
    max_points : int, default=None
        Fit on a random subset of at most this many of the points given (a GP's fit costs
        ~ n^3).  With an integer ``random_state`` the subset depends only on it and on the
        number of points, so a clone fitted on the same data (a refit with other bounds)
        sees the same rows.
        None fits on every point.

    Attributes
    ----------
    gpr_ : GaussianProcessRegressor
    training_rows_ : ndarray of shape (n_fitted,)
        The rows of ``X`` fitted on, ascending: all of them unless ``max_points`` is smaller.
    kernel_ : kernel with the fitted hyperparameters
    length_scales_ : ndarray of shape (n_features_in_,)
        In fractions of each factor's range.
    kernel_choice_, trend_choice_ : str
        The kernel (``"matern-2.5"``, ...) and trend kept.
    kernel_scores_ : dict
        Leave-one-out RMSE (the target's units) of each candidate, by label (``"rbf"``,
        ``"matern-2.5+quadratic"``, ...); empty with a single candidate.
    candidate_kernels_ : dict
        The fitted kernel of each candidate (one unless ``kernel`` or ``trend`` is
        ``"auto"``): where a warm start begins.
    y_mean_, y_scale_ : float
    lower_, span_ : ndarray
        Input scaling ``s = (x - lower_) / span_``.
    """

    Options = GPOptions

    def __init__(
        self,
        kernel: str = "matern",
        nu: float = 2.5,
        trend: str = "constant",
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
        max_points: int | None = None,
        prior: float = 0.0,
    ):
        self.kernel = kernel
        self.nu = nu
        self.trend = trend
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
        self.max_points = max_points
        self.prior = prior

    #: The candidates of ``kernel = "auto"``: (label, kernel, nu).
    AUTO_CANDIDATES = (("matern-1.5", "matern", 1.5), ("matern-2.5", "matern", 2.5), ("rbf", "rbf", math.inf))

    def _kernel(self, d: int, kernel: str | None = None, nu: float | None = None, trend: str | None = None):
        kernel = self.kernel if kernel is None else kernel
        trend = self.trend if trend is None else trend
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
        if trend in ("linear", "quadratic"):
            dot = _CentredDotProduct(1.0, _TREND_OFFSET_BOUNDS)
            polynomial = dot if trend == "linear" else Exponentiation(dot, 2)
            k = k + ConstantKernel(0.1, _TREND_AMPLITUDE_BOUNDS) * polynomial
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
        self.training_rows_ = self._training_rows(len(X))
        X, y = X[self.training_rows_], y[self.training_rows_]
        self.span_ = np.where(span > 0, span, 1.0)
        S = (X - self.lower_) / self.span_
        self.y_mean_ = float(np.mean(y))
        scale = float(np.std(y))
        self.y_scale_ = scale if scale > 0 else 1.0
        target = (y - self.y_mean_) / self.y_scale_
        self.X_train_scaled_ = S

        as_choice(self.trend, "trend", TRENDS)  # a ConfigError: a ValueError, as scikit-learn expects
        if not (isinstance(self.prior, (int, float, np.number)) and 0.0 <= float(self.prior) < math.inf):
            raise FieldError("prior", f"must be a finite number >= 0 (0: maximum likelihood), got {self.prior!r}")
        if self.kernel == "auto":
            kernels = self.AUTO_CANDIDATES
        else:
            label = "rbf" if self.kernel == "rbf" or self.nu == math.inf else f"matern-{self.nu:g}"
            kernels = ((label, self.kernel, self.nu),)
        trends = _AUTO_TRENDS if self.trend == "auto" else (self.trend,)
        several = len(kernels) * len(trends) > 1
        fits = {}  # label -> (leave-one-out RMSE, regressor, kernel label, trend)
        for kernel_label, kernel, nu in kernels:
            for trend in trends:
                label = kernel_label if trend == "constant" else f"{kernel_label}+{trend}"
                # A fitted kernel keeps the bounds; its hyperparameters are the optimiser's first start.
                first = previous.get(label)
                self.gpr_ = self._regressor(first if first is not None else self._kernel(X.shape[1], kernel, nu, trend))
                self.gpr_.fit(S, target)
                if self.prior > 0:  # scikit-learn keeps the search's value: the log posterior's
                    self.gpr_.log_marginal_likelihood_value_ = float(
                        self.gpr_.log_marginal_likelihood(self.gpr_.kernel_.theta))
                score = float(np.sqrt(np.mean(self.loo_residuals() ** 2))) if several else 0.0
                fits[label] = (score, self.gpr_, kernel_label, trend)
        self.kernel_scores_ = {label: fit[0] for label, fit in fits.items()} if several else {}
        _, self.gpr_, self.kernel_choice_, self.trend_choice_ = min(fits.values(), key=lambda fit: fit[0])
        stopped = self.gpr_.optimizer.kept_start_warning()  # of the candidate kept, as of its start kept
        if stopped is not None:
            warnings.warn(stopped, ConvergenceWarning, stacklevel=2)
        self.candidate_kernels_ = {label: fit[1].kernel_ for label, fit in fits.items()}
        self.kernel_ = self.gpr_.kernel_
        self._alpha_vector = np.asarray(self.gpr_.alpha_).ravel()
        return self

    def _training_rows(self, n: int) -> np.ndarray:
        """The rows to fit on: all ``n``, or a seeded subset of ``max_points`` of them."""
        if self.max_points is not None and (not isinstance(self.max_points, (int, np.integer)) or self.max_points < 2):
            raise ValueError(f"max_points: must be an integer >= 2 or None, got {self.max_points!r}")
        if self.max_points is None or n <= self.max_points:
            return np.arange(n)
        seed = self.random_state
        if not (seed is None or isinstance(seed, (int, np.integer))):
            seed = int(check_random_state(seed).randint(2**31 - 1))  # a RandomState: one draw of it
        return np.sort(np.random.default_rng(seed).choice(n, int(self.max_points), replace=False))

    def _regressor(self, kernel) -> GaussianProcessRegressor:
        search = LikelihoodSearch(self.prior, prior_layout(kernel))
        return GaussianProcessRegressor(kernel=kernel, alpha=self.alpha, normalize_y=False, optimizer=search,
                                        n_restarts_optimizer=self.n_restarts_optimizer, random_state=self.random_state)

    def predict_array(self, X: np.ndarray, return_std: bool = False):
        """:meth:`predict` for a plain array in the training columns' order.

        The optimisers call this thousands of times with a few points each: it skips
        scikit-learn's input validation, most of a prediction's time, and evaluates the
        fitted kernel directly, with the same operations as
        :meth:`sklearn.gaussian_process.GaussianProcessRegressor.predict`.
        """
        S = (np.atleast_2d(np.asarray(X, dtype=float)) - self.lower_) / self.span_
        K_trans = self.kernel_(S, self.X_train_scaled_)
        mean = self.y_mean_ + self.y_scale_ * (K_trans @ self._alpha_vector)
        if not return_std:
            return mean
        V = solve_triangular(self.gpr_.L_, K_trans.T, lower=True, check_finite=False)
        variance = self.kernel_.diag(S) - np.einsum("ij,ji->i", V.T, V)
        return mean, self.y_scale_ * np.sqrt(np.maximum(variance, 0.0))

    # ------------------------------------------------------------------ kernel parts

    def _split(self):
        """(the stationary part ``C * k``, the trend's ``C_t * T`` or None) of the fitted kernel."""
        k = self.kernel_
        if isinstance(k, Sum) and isinstance(k.k2, WhiteKernel):
            k = k.k1
        if getattr(self, "trend_choice_", "constant") != "constant":
            return k.k1, k.k2
        return k, None

    def _parts(self):
        """(signal variance, length scales, nu or inf) of the fitted kernel's stationary part."""
        stationary = self._split()[0]
        constant, base = stationary.k1, stationary.k2
        nu = math.inf if isinstance(base, RBF) and not isinstance(base, Matern) else base.nu
        return float(constant.constant_value), np.atleast_1d(base.length_scale).astype(float), nu

    def hyperparameter_label(self, name: str, dimension: int = 0) -> str:
        """What the kernel hyperparameter ``name`` (scikit-learn's, e.g. ``k1__k2__length_scale``)
        is, in a user's words: "the length scale of x2 (in units of its range)", ...

        Named from the path alone, since a fit with ``kernel`` or ``trend = "auto"`` warns about
        candidates other than the kernel it keeps: the stationary part is always the first
        operand of every sum (``k1`` all the way), the trend's amplitude is not.
        """
        parts = name.split("__")
        if parts[-1] == "length_scale":
            features = getattr(self, "feature_names_in_", None)
            known = features is not None and dimension < len(features)
            factor = str(features[dimension]) if known else f"input {dimension}"
            return f"the length scale of {factor} (in units of its range)"
        if parts[-1] == "constant_value":
            kind = "signal variance" if is_signal_variance(name) else "trend amplitude"
            return f"the {kind} (in units of the response's variance)"
        return {"noise_level": "the noise level (in units of the response's variance)",
                "sigma_0": "the trend's offset"}.get(parts[-1], f"the kernel parameter {name}")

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
        trend = self._split()[1]
        if trend is not None:
            # C_t (sigma_0^2 + u . u_i)^p, u = s - 1/2: d/ds = C_t p (sigma_0^2 + u . u_i)^(p-1) u_i.
            amplitude, polynomial = float(trend.k1.constant_value), trend.k2
            power, dot = (2, polynomial.kernel) if isinstance(polynomial, Exponentiation) else (1, polynomial)
            U, U_train = S - 0.5, self.X_train_scaled_ - 0.5
            inner = dot.sigma_0**2 + U @ U_train.T  # (n, m)
            dk = dk + (amplitude * power * inner ** (power - 1))[:, :, None] * U_train[None, :, :]
        alpha = np.asarray(self.gpr_.alpha_).ravel()
        grad_scaled = np.einsum("nmd,m->nd", dk, alpha)
        return self.y_scale_ * grad_scaled / self.span_

    def loo_residuals(self) -> np.ndarray:
        """Exact leave-one-out residuals ``y_i - mu_-i(x_i)`` at fixed hyperparameters.

        Rasmussen & Williams (2006), Eq. 5.12: ``r_i = alpha_i / [K^-1]_ii``; the replicates
        ``G`` of one point are left out together, ``r_G = ([K^-1]_GG)^-1 alpha_G`` (a replicate
        left in would predict its twin).
        """
        check_is_fitted(self)
        L = self.gpr_.L_
        K_inv = cho_solve((L, True), np.eye(L.shape[0]))
        alpha = np.asarray(self.gpr_.alpha_).ravel()
        out = alpha / np.diag(K_inv)
        for group in replicate_groups(self.gpr_.X_train_):
            out[group] = np.linalg.lstsq(K_inv[np.ix_(group, group)], alpha[group], rcond=None)[0]
        return self.y_scale_ * out

    # ------------------------------------------------------------------ plug-in protocol

    @classmethod
    def from_options(cls, options: GPOptions, *, input_bounds, random_state=None) -> GaussianProcessSurrogate:
        return cls(kernel=options.kernel, nu=2.5 if options.nu is None else options.nu, trend=options.trend,
                   noise=options.noise,
                   n_restarts_optimizer=options.n_restarts_optimizer, alpha=options.alpha,
                   input_bounds=input_bounds, random_state=random_state, max_points=options.max_points,
                   prior=options.prior)

    def diagnose(self, X, y, X_holdout=None, y_holdout=None) -> SurrogateDiagnostics:
        stats = fit_statistics(self, X, y, X_holdout, y_holdout)
        loo = self.loo_residuals()
        press = float(np.sum(loo**2))
        total = stats["total"]
        q2 = 1.0 - press / total if total > 0 else float("nan")
        notes = ("leave-one-out at the fitted hyperparameters (not refitted per point)",)
        return SurrogateDiagnostics(self.name, stats["n"], stats["r2"], press, q2, stats["rmse"], stats["max_error"],
                                    stats["n_holdout"], notes=notes,
                                    loo_residuals=tuple(float(v) for v in loo) if len(loo) == stats["n"] else ())

    def describe(self, response: str) -> dict[str, Any]:
        return {"length_scales": self.length_scales_.tolist(), "kernel_choice": self.kernel_choice_,
                "trend_choice": self.trend_choice_,
                "kernel_scores_loo_rmse": dict(self.kernel_scores_)}

    def __sklearn_tags__(self):
        tags = super().__sklearn_tags__()
        tags.target_tags.single_output = True
        tags.target_tags.multi_output = False
        return tags
