"""Surrogates on known functions: exact recovery, scikit-learn contract, gradients, diagnostics."""

from __future__ import annotations

import math
import warnings

import numpy as np
import pandas as pd
import pytest
from sklearn.base import clone
from sklearn.utils.estimator_checks import check_estimator

from doeflow.doe import DesignSpace, PolynomialModel, make_design
from doeflow.errors import DesignError
from doeflow.surrogates import (
    SURROGATES,
    GaussianProcessSurrogate,
    QuadraticSurrogate,
    RankDeficientWarning,
    TransformedSurrogate,
    diagnose,
)

SPACE = DesignSpace.from_bounds({"k": (18000, 30000), "c": (600, 1800), "b": (5, 35), "kt": (50000, 90000)})
RNG = np.random.default_rng(7)


def l27(model):
    return make_design(SPACE, "L27", model=model).points


def polynomial(X: pd.DataFrame, model: PolynomialModel, coef: np.ndarray) -> np.ndarray:
    """A known polynomial in natural units, written through the coded variables."""
    U = SPACE.to_coded(X)
    return model.matrix(U) @ coef


@pytest.mark.parametrize(
    "form, features, n_terms",
    [("quadratic", None, 15), ("interaction", ["k", "c", "b"], 21)],
)
def test_exact_recovery_on_l27_columns_1_2_5_9(form, features, n_terms):
    model = PolynomialModel(form, 4, (0, 1, 2) if features else None)
    X = l27(model)
    assert make_design(SPACE, "L27", model=model).columns == (1, 2, 5, 9)
    coef = RNG.normal(size=n_terms)
    y = polynomial(X, model, coef)
    est = QuadraticSurrogate(form=form, interaction_features=features, on_rank_deficient="raise").fit(X, y)
    assert len(est.term_names_) == n_terms
    np.testing.assert_allclose(est.coef_, coef, atol=1e-10)
    test_points = make_design(SPACE, "lhs", n=50, seed=1).points
    np.testing.assert_allclose(est.predict(test_points), polynomial(test_points, model, coef), atol=1e-8)


def test_columns_1_to_4_are_refused_or_warned():
    model = PolynomialModel("quadratic", 4)
    oa = make_design(SPACE, "L27", model=PolynomialModel("linear", 4), columns=(1, 2, 3, 4)).points
    y = polynomial(oa, model, RNG.normal(size=15))
    with pytest.raises(DesignError) as info:
        QuadraticSurrogate(on_rank_deficient="raise").fit(oa, y)
    assert "rank 9 < 15 terms" in str(info.value)
    with pytest.warns(RankDeficientWarning, match="rank 9 < 15 terms"):
        QuadraticSurrogate().fit(oa, y)


def test_all_pairs_interacting_has_33_terms():
    est = QuadraticSurrogate(form="interaction")
    X = make_design(SPACE, "lhs", n=60, seed=2).points
    est.fit(X, RNG.normal(size=60))
    assert len(est.term_names_) == 33


def test_natural_unit_coefficients_and_equation_reproduce_predictions():
    X = make_design(SPACE, "lhs", n=40, seed=3).points
    y = np.sin(X["k"] / 9000.0) + X["c"] * X["b"] / 1e4 + (X["kt"] / 7e4) ** 2
    est = QuadraticSurrogate(form="interaction", interaction_features=["k", "c", "b"]).fit(X, y)
    natural = est.coefficients("natural")
    test = make_design(SPACE, "lhs", n=10, seed=4).points
    by_hand = np.zeros(len(test))
    for term, value in natural.items():
        column = np.ones(len(test))
        if term != "1":
            for factor in term.split("*"):
                name, _, power = factor.partition("^")
                column = column * test[name].to_numpy() ** int(power or 1)
        by_hand += value * column
    np.testing.assert_allclose(by_hand, est.predict(test), rtol=1e-7)
    # The equation, printed with enough digits, evaluates to the same numbers.
    text = est.equation("RMS(Zs)", digits=17).split("=", 1)[1].replace("^", "**")
    for _, row in test.iterrows():
        value = eval(text, {}, row.to_dict())  # noqa: S307 - our own printed polynomial
        assert value == pytest.approx(est.predict(row.to_frame().T)[0], rel=1e-7)
    assert est.equation("RMS(Zs)").startswith("RMS(Zs) = ")


@pytest.mark.parametrize("form", ["quadratic", "interaction", "linear"])
def test_quadratic_gradient_and_hessian_match_finite_differences(form):
    X = make_design(SPACE, "lhs", n=60, seed=5).points
    y = RNG.normal(size=60)
    est = QuadraticSurrogate(form=form).fit(X, y)
    x0 = make_design(SPACE, "lhs", n=4, seed=6).points
    grad = est.predict_gradient(x0)
    hess = est.predict_hessian(x0)
    # Central differences are exact on a quadratic (and on its linear gradient) for any step,
    # so a large one leaves only round-off, far below the tolerances.
    steps = 1e-2 * SPACE.half_ranges
    for j in range(4):
        e = np.zeros(4)
        e[j] = steps[j]
        fd = (est.predict(x0 + e) - est.predict(x0 - e)) / (2 * steps[j])
        np.testing.assert_allclose(grad[:, j], fd, rtol=1e-5, atol=1e-9 * np.max(np.abs(grad)))
        fd_grad = (est.predict_gradient(x0 + e) - est.predict_gradient(x0 - e)) / (2 * steps[j])
        np.testing.assert_allclose(hess[:, :, j], fd_grad, rtol=1e-5, atol=1e-7 * np.max(np.abs(hess)) + 1e-30)


@pytest.mark.parametrize("kernel, nu, trend", [("rbf", 2.5, "constant"), ("matern", 1.5, "constant"),
                                              ("matern", 2.5, "constant"), ("matern", 2.5, "linear"),
                                              ("matern", 1.5, "quadratic")])
def test_gp_gradient_matches_finite_differences(kernel, nu, trend):
    X = make_design(SPACE, "lhs", n=30, seed=8).points
    y = np.cos(X["k"] / 5000.0) + (X["b"] / 20.0) ** 2
    est = GaussianProcessSurrogate(kernel=kernel, nu=nu, trend=trend, n_restarts_optimizer=1, random_state=0).fit(X, y)
    assert est.trend_choice_ == trend
    x0 = make_design(SPACE, "lhs", n=5, seed=9).points
    grad = est.predict_gradient(x0)
    # A fourth-order central difference on a step of 1e-3 of each half-range: a smaller step
    # drowns in the round-off of a GP's prediction (sums of large weights times kernel values:
    # a relative error of 5e-7 at 1e-5 for an RBF kernel with length scales at their bound),
    # a larger one in truncation.  On these fits it is within 7e-9 of the largest gradient.
    steps = 1e-3 * SPACE.half_ranges
    for j in range(4):
        e = np.zeros(4)
        e[j] = steps[j]
        fd = (8 * (est.predict(x0 + e) - est.predict(x0 - e)) - (est.predict(x0 + 2 * e) - est.predict(x0 - 2 * e))) \
            / (12 * steps[j])
        np.testing.assert_allclose(grad[:, j], fd, rtol=1e-4, atol=1e-6 * np.max(np.abs(grad)))


def test_gp_interpolates_and_its_std_shrinks_at_training_points():
    X = make_design(SPACE, "lhs", n=25, seed=10).points
    y = np.sin(X["k"] / 6000.0) * np.cos(X["c"] / 500.0) + X["b"] / 35.0
    est = GaussianProcessSurrogate(random_state=0).fit(X, y)
    mean, std = est.predict(X, return_std=True)
    np.testing.assert_allclose(mean, y, atol=1e-6 * np.ptp(y))
    far = make_design(SPACE, "lhs", n=25, seed=11).points
    _, std_far = est.predict(far, return_std=True)
    assert np.max(std) < 1e-3 * np.median(std_far)


def test_gp_noise_term_smooths():
    X = make_design(SPACE, "lhs", n=40, seed=12).points
    clean = X["k"] / 30000.0
    noisy = clean + np.random.default_rng(0).normal(0, 0.05, 40)
    est = GaussianProcessSurrogate(noise=True, random_state=0).fit(X, noisy)
    mean = est.predict(X)
    assert np.sqrt(np.mean((mean - noisy) ** 2)) > 0.01  # does not chase the noise
    assert np.sqrt(np.mean((mean - clean) ** 2)) < 0.05


@pytest.mark.parametrize(
    "estimator",
    [QuadraticSurrogate(), QuadraticSurrogate(form="interaction"), GaussianProcessSurrogate(n_restarts_optimizer=0),
     GaussianProcessSurrogate(trend="auto", n_restarts_optimizer=0),
     GaussianProcessSurrogate(n_restarts_optimizer=0, max_points=20, random_state=0),
     GaussianProcessSurrogate(n_restarts_optimizer=0, prior=1.0),
     TransformedSurrogate(QuadraticSurrogate()), TransformedSurrogate(GaussianProcessSurrogate(n_restarts_optimizer=0))],
    ids=["quadratic", "interaction", "gp", "gp-auto-trend", "gp-max-points", "gp-prior", "log-quadratic", "log-gp"],
)
def test_scikit_learn_estimator_contract(estimator):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RankDeficientWarning)
        check_estimator(estimator)


def _optuna_log_prior(theta: np.ndarray) -> float:
    """Optuna's GP prior (optuna/_gp/prior.py), written out here: on each inverse squared length
    scale lam, -(0.1 / lam + 0.1 lam); on the kernel scale s, Gamma(2, 1): log s - s."""
    s, lam = np.exp(theta[0]), np.exp(-2.0 * theta[1:])
    return float(-np.sum(0.1 / lam + 0.1 * lam) + np.log(s) - s)


@pytest.mark.parametrize("trend", ["constant", "quadratic"])
def test_gp_prior_fits_the_mode_of_likelihood_times_prior(trend):
    # Six points in four factors, a response of two of them: the likelihood alone takes the
    # other two as flat (length scales at the bound); the prior keeps them near the box's size.
    X = make_design(SPACE, "lhs", n=6, seed=2).points
    y = X["k"] / 3e4 + np.sin(X["c"] / 300.0)
    ml = GaussianProcessSurrogate(n_restarts_optimizer=2, random_state=0, trend=trend).fit(X, y)
    mode = GaussianProcessSurrogate(n_restarts_optimizer=2, random_state=0, trend=trend, prior=1.0).fit(X, y)
    gpr = mode.gpr_
    # theta: the signal variance, the four length scales (then the trend's, without a prior).
    names = [h.name for h in gpr.kernel_.hyperparameters]
    assert names[0].endswith("constant_value") and names[1].endswith("length_scale")

    def posterior(theta):
        return float(gpr.log_marginal_likelihood(theta)) + _optuna_log_prior(theta[:5])

    theta = gpr.kernel_.theta
    bounds = gpr.kernel_.bounds
    best = posterior(theta)
    for i in range(len(theta)):  # no step along any hyperparameter raises the posterior
        for step in (-1e-3, 1e-3):
            moved = theta.copy()
            moved[i] = np.clip(moved[i] + step, *bounds[i])
            assert posterior(moved) <= best + 1e-6
    # The fit's likelihood is the likelihood (scikit-learn would keep the search's value).
    assert gpr.log_marginal_likelihood_value_ == pytest.approx(float(gpr.log_marginal_likelihood(theta)), abs=1e-9)
    # Each is the better of the two at what it maximises.
    ml_theta = ml.gpr_.kernel_.theta
    assert best >= posterior(ml_theta) - 1e-9
    assert ml.gpr_.log_marginal_likelihood_value_ >= gpr.log_marginal_likelihood_value_ - 1e-9
    assert np.max(ml.length_scales_) > 50.0  # the likelihood: a factor taken as flat
    assert np.all((mode.length_scales_ > 0.1) & (mode.length_scales_ < 10.0))
    # Both interpolate the points.
    np.testing.assert_allclose(mode.predict(X), y, atol=1e-5 * np.ptp(y))


@pytest.mark.parametrize("prior", [-1.0, math.nan, math.inf, "optuna"])
def test_gp_prior_must_be_a_finite_number_not_below_zero(prior):
    X = make_design(SPACE, "lhs", n=6, seed=2).points
    with pytest.raises(ValueError, match="prior"):
        GaussianProcessSurrogate(prior=prior).fit(X, X["k"])


def test_gp_max_points_fits_a_seeded_subset_that_a_clone_repeats():
    X = make_design(SPACE, "lhs", n=60, seed=3).points
    y = X["k"] / 3e4 + np.sin(X["c"] / 300.0)
    est = GaussianProcessSurrogate(n_restarts_optimizer=0, max_points=25, random_state=4).fit(X, y)
    rows = est.training_rows_
    assert len(rows) == 25 and np.all(np.diff(rows) > 0) and rows[-1] < 60
    # It interpolates the rows it fitted, not the others.
    np.testing.assert_allclose(est.predict(X.iloc[rows]), y.iloc[rows], atol=1e-6 * np.ptp(y))
    left = np.setdiff1d(np.arange(60), rows)
    assert np.max(np.abs(est.predict(X.iloc[left]) - y.iloc[left])) > 1e-4 * np.ptp(y)
    np.testing.assert_array_equal(clone(est).fit(X, y).training_rows_, rows)
    other = GaussianProcessSurrogate(n_restarts_optimizer=0, max_points=25, random_state=5).fit(X, y)
    assert not np.array_equal(other.training_rows_, rows)
    everything = GaussianProcessSurrogate(n_restarts_optimizer=0, max_points=60).fit(X, y)
    np.testing.assert_array_equal(everything.training_rows_, np.arange(60))
    for bad in (1, 2.5):
        with pytest.raises(ValueError, match="max_points"):
            GaussianProcessSurrogate(max_points=bad).fit(X, y)


def test_registry_and_clone():
    for name, cls in SURROGATES.items():
        est = cls()
        assert clone(est).get_params() == est.get_params(), name


def test_press_and_q2_match_brute_force_leave_one_out():
    X = make_design(SPACE, "lhs", n=30, seed=13).points
    y = (X["k"] / 2e4) ** 2 + X["c"] / 1e3 + np.sin(X["b"] / 5.0)
    est = QuadraticSurrogate().fit(X, y)
    report = diagnose(est, X, y)
    loo = []
    for i in range(len(X)):
        keep = np.arange(len(X)) != i
        refit = QuadraticSurrogate(input_bounds=np.column_stack([SPACE.lows, SPACE.highs])).fit(X[keep], y[keep])
        loo.append(y.iloc[i] - refit.predict(X.iloc[[i]])[0])
    press = float(np.sum(np.square(loo)))
    assert report.press == pytest.approx(press, rel=1e-8)
    np.testing.assert_allclose(report.loo_residuals, loo, rtol=1e-7, atol=1e-12)
    assert report.q2_loo == pytest.approx(1 - press / np.sum((y - y.mean()) ** 2), rel=1e-8)
    # R^2 and adjusted R^2 from their definitions.
    rss = np.sum((y - est.predict(X)) ** 2)
    tss = np.sum((y - y.mean()) ** 2)
    assert report.r2 == pytest.approx(1 - rss / tss)
    assert report.adj_r2 == pytest.approx(1 - (rss / (30 - 15)) / (tss / 29))


def test_coefficient_table_matches_ordinary_least_squares():
    X = make_design(SPACE, "lhs", n=40, seed=14).points
    y = X["k"] / 1e4 + np.random.default_rng(1).normal(0, 0.1, 40)
    est = QuadraticSurrogate(form="linear", input_bounds=np.column_stack([SPACE.lows, SPACE.highs])).fit(X, y)
    report = diagnose(est, X, y)
    U = SPACE.to_coded(X)
    A = np.column_stack([np.ones(40), U])
    beta, *_ = np.linalg.lstsq(A, y, rcond=None)
    sigma2 = np.sum((y - A @ beta) ** 2) / (40 - 5)
    se = np.sqrt(np.diag(np.linalg.inv(A.T @ A)) * sigma2)
    np.testing.assert_allclose([r.estimate for r in report.coefficients], beta, rtol=1e-9)
    np.testing.assert_allclose([r.std_error for r in report.coefficients], se, rtol=1e-9)
    from scipy import stats

    t = beta / se
    np.testing.assert_allclose([r.p_value for r in report.coefficients], 2 * stats.t.sf(np.abs(t), 35), rtol=1e-7)


def test_saturated_model_says_so():
    model = PolynomialModel("quadratic", 2)
    space = DesignSpace.from_bounds({"a": (0, 1), "b": (0, 1)})
    coded = np.array([[-1, -1], [1, -1], [-1, 1], [1, 1], [0, 1], [1, 0]], dtype=float)  # 6 runs, 6 terms
    assert np.linalg.matrix_rank(model.matrix(coded)) == 6
    points = space.to_natural(coded)
    y = RNG.normal(size=6)
    est = QuadraticSurrogate(on_rank_deficient="raise").fit(points, y)
    assert est.rank_ == model.n_terms == 6
    report = diagnose(est, points, y)
    assert report.saturated and report.residual_dof == 0
    assert math.isnan(report.q2_loo) and report.coefficients == ()
    assert "saturated" in report.notes[0]


def test_gp_loo_matches_refits_at_fixed_hyperparameters():
    X = make_design(SPACE, "lhs", n=20, seed=15).points
    y = np.sin(X["k"] / 7000.0) + X["kt"] / 9e4
    bounds = np.column_stack([SPACE.lows, SPACE.highs])
    est = GaussianProcessSurrogate(input_bounds=bounds, random_state=0).fit(X, y)
    residuals = est.loo_residuals()
    from sklearn.gaussian_process import GaussianProcessRegressor

    S = (X.to_numpy() - SPACE.lows) / (SPACE.highs - SPACE.lows)
    target = (y.to_numpy() - est.y_mean_) / est.y_scale_
    for i in range(len(X)):
        keep = np.arange(len(X)) != i
        gpr = GaussianProcessRegressor(kernel=est.kernel_, optimizer=None, alpha=est.alpha).fit(S[keep], target[keep])
        expected = y.iloc[i] - (est.y_mean_ + est.y_scale_ * gpr.predict(S[[i]])[0])
        assert residuals[i] == pytest.approx(expected, rel=1e-5, abs=1e-9)
    np.testing.assert_array_equal(est.diagnose(X, y).loo_residuals, residuals)


def test_holdout_errors():
    X = make_design(SPACE, "lhs", n=30, seed=16).points
    f = lambda d: (d["k"] / 2e4) ** 3 + d["c"] / 1e3  # noqa: E731 - cubic: the quadratic misses
    est = QuadraticSurrogate().fit(X, f(X))
    hold = make_design(SPACE, "lhs", n=15, seed=17).points
    report = diagnose(est, X, f(X), hold, f(hold))
    error = f(hold).to_numpy() - est.predict(hold)
    assert report.rmse_holdout == pytest.approx(np.sqrt(np.mean(error**2)))
    assert report.max_error_holdout == pytest.approx(np.max(np.abs(error)))
    assert report.n_holdout == 15


def test_prediction_std_of_the_polynomial():
    X = make_design(SPACE, "lhs", n=30, seed=18).points
    y = X["k"] / 1e4 + np.random.default_rng(2).normal(0, 0.2, 30)
    est = QuadraticSurrogate(form="linear", input_bounds=np.column_stack([SPACE.lows, SPACE.highs])).fit(X, y)
    _, std = est.predict(X.iloc[:5], return_std=True)
    A = np.column_stack([np.ones(30), SPACE.to_coded(X)])
    sigma2 = np.sum((y - est.predict(X)) ** 2) / (30 - 5)
    expected = np.sqrt(np.einsum("ij,jk,ik->i", A[:5], np.linalg.inv(A.T @ A), A[:5]) * sigma2)
    np.testing.assert_allclose(std, expected, rtol=1e-9)


def test_unknown_interaction_feature_is_refused():
    X = make_design(SPACE, "lhs", n=30, seed=19).points
    with pytest.raises(ValueError, match="unknown feature 'damping'"):
        QuadraticSurrogate(form="interaction", interaction_features=["k", "damping"]).fit(X, np.ones(30))


def test_leverages_come_from_the_same_rank_as_the_fit():
    # A nearly collinear model matrix (condition ~1e10): the hat matrix from pinv(X'X)
    # squares the condition number and disagrees with the rank the fit uses; the QR core
    # gives leverages whose sum (the trace of the hat matrix) is exactly that rank.
    from doeflow.doe.polynomial import qr_fit

    rng = np.random.default_rng(3)
    base = rng.normal(size=(30, 4))
    X = np.column_stack([base, base[:, 0] + 1e-10 * rng.normal(size=30)])
    fit = qr_fit(X)
    assert fit.rank == np.linalg.matrix_rank(X)
    assert fit.leverage.sum() == pytest.approx(fit.rank, abs=1e-9)
    assert np.all((fit.leverage >= -1e-12) & (fit.leverage <= 1 + 1e-12))
    gram_hat = np.einsum("ij,jk,ik->i", X, np.linalg.pinv(X.T @ X), X)
    assert abs(gram_hat.sum() - fit.rank) > 1e-3  # the old computation, for contrast


def test_gp_kernel_auto_picks_by_leave_one_out_and_that_pays_on_a_hold_out():
    # A smooth response: the RBF's leave-one-out error is the smallest, and the RBF also
    # predicts an independent hold-out better than the fixed Matern 5/2 did.
    space = DesignSpace.from_bounds({"a": (0, 2), "b": (-1, 3), "c": (5, 6)})
    X = make_design(space, "lhs", n=40, seed=1).points
    Xh = make_design(space, "lhs", n=200, seed=9).points

    def f(P):
        return np.sin(P["a"]) + P["b"] ** 2 * P["c"]

    bounds = np.column_stack([space.lows, space.highs])
    auto = GaussianProcessSurrogate(kernel="auto", input_bounds=bounds, n_restarts_optimizer=0, random_state=0)
    auto.fit(X, f(X))
    fixed = GaussianProcessSurrogate(kernel="matern", nu=2.5, input_bounds=bounds, n_restarts_optimizer=0,
                                     random_state=0).fit(X, f(X))
    assert set(auto.kernel_scores_) == {"matern-1.5", "matern-2.5", "rbf"}
    assert auto.kernel_choice_ == min(auto.kernel_scores_, key=auto.kernel_scores_.get) == "rbf"
    rmse = {name: float(np.sqrt(np.mean((f(Xh) - m.predict(Xh)) ** 2))) for name, m in (("auto", auto), ("m52", fixed))}
    assert rmse["auto"] < 0.5 * rmse["m52"]
    assert auto.describe("y")["kernel_choice"] == "rbf"


@pytest.mark.parametrize("trend, degree, n_points", [("linear", 1, 6), ("quadratic", 2, 12)])
def test_gp_polynomial_trend_reproduces_a_polynomial_of_its_degree_from_few_points(trend, degree, n_points):
    """A GP whose trend has the response's degree predicts it to round-off away from the
    points (the posterior mean of a Bayesian polynomial that fits them); the stationary
    kernel alone, from the same points, misses by ten times more (a linear response) or
    by percent of the range (a quadratic one)."""
    space = DesignSpace.from_bounds({"a": (-3, 3), "b": (10, 20), "c": (0, 1)})
    bounds = np.column_stack([space.lows, space.highs])
    X = make_design(space, "lhs", n=n_points, seed=3).points
    Xh = make_design(space, "lhs", n=300, seed=4).points

    def f(P):
        linear = 2 * P["a"] - 0.3 * P["b"] + 5 * P["c"]
        return linear if degree == 1 else linear + P["a"] ** 2 - 0.1 * P["a"] * P["b"] + 4 * (P["c"] - 0.3) ** 2

    scale = float(np.ptp(f(Xh)))
    errors = {}
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # length scales at their bounds: the trend explains all
        for t in ("constant", trend):
            gp = GaussianProcessSurrogate(trend=t, input_bounds=bounds, n_restarts_optimizer=2, random_state=0)
            errors[t] = float(np.max(np.abs(gp.fit(X, f(X)).predict(Xh) - f(Xh)))) / scale
    assert errors[trend] < min(1e-4, 0.1 * errors["constant"])
    if degree == 2:
        assert errors["constant"] > 1e-2


def test_gp_trend_auto_keeps_the_candidate_with_the_smaller_leave_one_out_error():
    space = DesignSpace.from_bounds({"a": (0, 1), "b": (0, 1)})
    bounds = np.column_stack([space.lows, space.highs])
    X = make_design(space, "lhs", n=14, seed=5).points
    quadratic = 3 * X["a"] ** 2 - 2 * X["a"] * X["b"] + X["b"]
    wavy = np.sin(9 * X["a"]) * np.cos(7 * X["b"])
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        fits = [GaussianProcessSurrogate(trend="auto", input_bounds=bounds, n_restarts_optimizer=1,
                                         random_state=0).fit(X, y) for y in (quadratic, wavy)]
    for gp in fits:
        assert set(gp.kernel_scores_) == {"matern-2.5", "matern-2.5+quadratic"}
        best = min(gp.kernel_scores_, key=gp.kernel_scores_.get)
        assert best == gp.kernel_choice_ + ("" if gp.trend_choice_ == "constant" else f"+{gp.trend_choice_}")
        assert gp.describe("y")["trend_choice"] == gp.trend_choice_
        # The kept candidate is the one predicting: its leave-one-out residuals are the model's.
        np.testing.assert_allclose(np.sqrt(np.mean(gp.loo_residuals() ** 2)), gp.kernel_scores_[best], rtol=1e-9)
    assert fits[0].trend_choice_ == "quadratic"


def test_gp_trend_names_its_valid_values():
    from doeflow.errors import ConfigError
    from doeflow.surrogates.gp import GPOptions
    from doeflow.validation import from_mapping

    with pytest.raises(ConfigError, match=r"surrogates\.gp\.trend.*constant.*linear.*quadratic.*auto"):
        from_mapping(GPOptions, {"trend": "cubic"}, "surrogates.gp")
    with pytest.raises(ConfigError, match=r"trend: unknown value 'cubic'; valid: constant, linear, quadratic, auto"):
        GPOptions(trend="cubic")
    with pytest.raises(ValueError, match="valid: constant, linear, quadratic, auto"):
        GaussianProcessSurrogate(trend="cubic").fit(np.eye(3), np.arange(3.0))


@pytest.mark.parametrize("trend", ["constant", "linear", "quadratic"])
@pytest.mark.parametrize("noise", [False, True])
def test_gp_hyperparameters_are_named_as_users_know_them(trend, noise):
    from sklearn.gaussian_process.kernels import RBF, ConstantKernel, Matern

    X = pd.DataFrame({"k": np.linspace(0, 1, 8), "c": np.linspace(0, 1, 8)[::-1] ** 2})
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        gp = GaussianProcessSurrogate(trend=trend, noise=noise, n_restarts_optimizer=0, random_state=0).fit(
            X, X["k"] + X["c"] ** 2)
    params = gp.kernel_.get_params()
    labels = set()
    for hyperparameter in gp.kernel_.hyperparameters:
        path, _, leaf = hyperparameter.name.rpartition("__")
        if leaf == "length_scale":
            expected = [f"the length scale of {f} (in units of its range)" for f in ("k", "c")]
            assert [gp.hyperparameter_label(hyperparameter.name, d) for d in range(2)] == expected
            labels.add("length scale")
            continue
        label = gp.hyperparameter_label(hyperparameter.name)
        if leaf == "constant_value":
            # The oracle: the kernel the constant multiplies, found in the fitted kernel itself.
            partner = params[path.rpartition("__")[0] + "__k2" if "__" in path else "k2"]
            kind = "signal variance" if isinstance(partner, (Matern, RBF)) else "trend amplitude"
            assert isinstance(params[path], ConstantKernel)
            assert label == f"the {kind} (in units of the response's variance)"
            labels.add(kind)
        else:
            assert label == {"noise_level": "the noise level (in units of the response's variance)",
                             "sigma_0": "the trend's offset"}[leaf]
            labels.add(leaf)
    assert labels == {"length scale", "signal variance"} | ({"trend amplitude", "sigma_0"} if trend != "constant"
                                                             else set()) | ({"noise_level"} if noise else set())


def test_gp_array_predictions_equal_the_validated_ones():
    from doeflow.optimizers import SurrogateResponse

    space = DesignSpace.from_bounds({"a": (0, 2), "b": (-1, 3)})
    X = make_design(space, "lhs", n=25, seed=2).points
    y = np.cos(X["a"]) * X["b"]
    gp = GaussianProcessSurrogate(input_bounds=np.column_stack([space.lows, space.highs]), n_restarts_optimizer=0,
                                  random_state=0).fit(X, y)
    U = np.random.default_rng(0).uniform(-1, 1, size=(7, 2))
    natural = space.to_natural(U)
    np.testing.assert_allclose(gp.predict_array(natural.to_numpy()), gp.predict(natural), rtol=1e-12, atol=1e-12)
    # With the standard deviation (the adaptive loop's acquisitions): the same numbers to
    # the last bit, also at a training point, where the variance is round-off about 0.
    at = np.vstack([natural.to_numpy(), X.to_numpy()[:3]])
    mean, std = gp.predict_array(at, return_std=True)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", UserWarning)  # scikit-learn's "variances smaller than 0"
        expected_mean, expected_std = gp.predict(pd.DataFrame(at, columns=X.columns), return_std=True)
    np.testing.assert_array_equal(mean, expected_mean)
    np.testing.assert_array_equal(std, expected_std)
    response = SurrogateResponse("y", gp, space)
    np.testing.assert_allclose(response.values(U), gp.predict(natural), rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(response.gradients(U), gp.predict_gradient(natural) * space.half_ranges, rtol=1e-10)


@pytest.mark.parametrize("kernel", ["matern", "auto"])
def test_gp_warm_start_begins_at_the_previous_optimum(kernel):
    """A warm start with no restarts lands on the optimum a restarted fit found (the
    optimiser starts there); a cold start with no restarts does not always."""
    rng = np.random.default_rng(1)
    worse_cold = 0
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # length scales at their bounds on some draws
        for _ in range(6):
            X = rng.uniform(0, 1, (14, 2))
            y = np.sin(9 * X[:, 0]) * np.cos(7 * X[:, 1]) + 0.3 * X[:, 0]
            restarted = GaussianProcessSurrogate(kernel=kernel, n_restarts_optimizer=8, random_state=0).fit(X, y)
            warm = clone(restarted).set_params(warm_start=True).fit(X, y)
            warm.set_params(n_restarts_optimizer=0).fit(X, y)
            cold = GaussianProcessSurrogate(kernel=kernel, n_restarts_optimizer=0, random_state=0).fit(X, y)
            best = restarted.gpr_.log_marginal_likelihood_value_
            assert warm.gpr_.log_marginal_likelihood_value_ == pytest.approx(best, abs=1e-9)
            np.testing.assert_allclose(warm.kernel_.theta, restarted.kernel_.theta, atol=1e-6)
            worse_cold += cold.gpr_.log_marginal_likelihood_value_ < best - 1e-3
            # New data of another width starts cold instead of failing.
            assert warm.set_params(warm_start=True).fit(X[:, :1], y).n_features_in_ == 1
    assert worse_cold >= 1


@pytest.mark.parametrize("center", [1, 2])
def test_runs_of_leverage_one_are_named_and_leave_q2_undefined(center):
    # A Box-Behnken design's centre is the only point that fixes the intercept apart from the
    # squares: the full quadratic passes through its lone run (leverage 1), or through the
    # mean of its replicated runs, which leave-one-out leaves out together. The oracle is
    # NumPy's rank of the model matrix without the run and its replicates, not the surrogate.
    space = DesignSpace.from_bounds({"a": (0, 1), "b": (-2, 2), "c": (10, 20)})
    design = make_design(space, "box-behnken", center=center)
    X = design.points
    y = np.exp(X["a"]) + X["b"] ** 3 + np.sin(X["c"])
    U = design.coded
    columns = [np.ones(len(U))] + [U[:, i] for i in range(3)] + [U[:, i] ** 2 for i in range(3)] + [
        U[:, i] * U[:, j] for i in range(3) for j in range(i + 1, 3)]
    M = np.column_stack(columns)
    rank = np.linalg.matrix_rank(M)
    expected = tuple(i for i in range(len(U))
                     if np.linalg.matrix_rank(M[~np.all(U == U[i], axis=1)]) < rank)
    assert expected == tuple(range(12, 12 + center))  # the centre's runs, however many
    diagnostics = QuadraticSurrogate().fit(X, y).diagnose(X, y)
    assert diagnostics.leverage_one_runs == expected and not np.isfinite(diagnostics.q2_loo)
    assert f"run(s) {', '.join(str(i + 1) for i in expected)} have leverage 1" in " ".join(diagnostics.notes)
    assert ("replicates out together" in " ".join(diagnostics.notes)) is (center == 2)


@pytest.mark.parametrize("replicates", [2, 3])
def test_leave_one_out_leaves_a_points_replicates_out_together(replicates):
    # The oracle is brute force: each point refitted without all of its runs (NumPy's least
    # squares for the quadratic; scikit-learn's GP at the fitted kernel for the GP).
    from sklearn.gaussian_process import GaussianProcessRegressor

    space = DesignSpace.from_bounds({"a": (0, 1), "b": (-2, 2)})
    single = make_design(space, "ccd", variant="face")
    X = pd.concat([single.points] * replicates, ignore_index=True)
    f = lambda X: np.exp(X["a"]) + X["b"] ** 3 + np.sin(3 * X["a"] * X["b"])  # noqa: E731
    y = f(X).to_numpy()
    U = space.to_coded(X)
    M = np.column_stack([np.ones(len(U)), U, U**2, U[:, :1] * U[:, 1:]])
    brute = np.empty(len(U))
    for i in range(len(U)):
        others = ~np.all(U == U[i], axis=1)
        coef = np.linalg.lstsq(M[others], y[others], rcond=None)[0]
        brute[i] = y[i] - M[i] @ coef
    quadratic = QuadraticSurrogate().fit(X, y).diagnose(X, y)
    np.testing.assert_allclose(quadratic.loo_residuals, brute, rtol=1e-9, atol=1e-12 * np.ptp(y))
    # Replicating every point leaves the quadratic's Q^2 as it was on the single design.
    alone = QuadraticSurrogate().fit(single.points, f(single.points)).diagnose(single.points, f(single.points))
    assert quadratic.q2_loo == pytest.approx(alone.q2_loo, rel=1e-9) and quadratic.q2_loo < 0.999

    gp = GaussianProcessSurrogate(kernel="matern", random_state=0).fit(X, y)
    S, target = gp.gpr_.X_train_, gp.gpr_.y_train_
    expected = np.empty(len(S))
    for i in range(len(S)):
        others = ~np.all(S == S[i], axis=1)
        refit = GaussianProcessRegressor(kernel=gp.gpr_.kernel_, alpha=gp.gpr_.alpha, optimizer=None)
        expected[i] = target[i] - refit.fit(S[others], target[others]).predict(S[i:i + 1])[0]
    residuals = np.asarray(gp.diagnose(X, y).loo_residuals)
    np.testing.assert_allclose(residuals, gp.y_scale_ * expected, atol=1e-6 * np.ptp(y))
    assert np.sqrt(np.mean(residuals**2)) > 1e-4 * np.ptp(y)  # not a replicate predicting its twin
