"""Surrogates of a log-transformed response, against exact functions and brute-force refits."""

from __future__ import annotations

import json
import math
import typing
import warnings

import numpy as np
import pandas as pd
import pytest
from sklearn.preprocessing import PolynomialFeatures

from doeflow.doe import DesignSpace, make_design
from doeflow.pipelines.cli import main
from doeflow.pipelines.schema import SurrogatesConfig
from doeflow.surrogates import TRANSFORMS, GaussianProcessSurrogate, QuadraticSurrogate, TransformedSurrogate
from doeflow.surrogates.transform import OutsideDomainError
from tests.conftest import square_study, write_study

SPACE = DesignSpace.from_bounds({"a": (0.0, 2.0), "b": (-1.0, 1.0)})


def _log_quadratic(X):
    a, b = X["a"].to_numpy(), X["b"].to_numpy()
    return 0.3 + 1.5 * a - 0.7 * b + 0.4 * a * b - 0.2 * a**2 + 0.9 * b**2


def _log_quadratic_gradient(X):
    a, b = X["a"].to_numpy(), X["b"].to_numpy()
    return np.column_stack([1.5 + 0.4 * b - 0.4 * a, -0.7 + 0.4 * a + 1.8 * b])


def test_the_log_of_an_exact_quadratic_is_reproduced_with_its_gradient():
    X = make_design(SPACE, "full-factorial", levels=3).points
    y = pd.Series(np.exp(_log_quadratic(X)), name="y")
    model = TransformedSurrogate(QuadraticSurrogate()).fit(X, y)
    new = make_design(SPACE, "lhs", n=15, seed=4).points
    np.testing.assert_allclose(model.predict(new), np.exp(_log_quadratic(new)), rtol=1e-10)
    np.testing.assert_allclose(model.predict_gradient(new),
                               np.exp(_log_quadratic(new))[:, None] * _log_quadratic_gradient(new), rtol=1e-9)
    # The plain-array fast paths exist where the inner model has them (the GP's, not this one's).
    assert not hasattr(model, "predict_array") and not hasattr(model, "predict_gradient_array")
    assert model.as_polynomial() is None  # exp of a polynomial: no certificate
    found = model.diagnose(X, y)
    assert found.r2 == pytest.approx(1.0, abs=1e-12) and found.q2_loo == pytest.approx(1.0, abs=1e-12)
    assert "fitted to log(y)" in found.notes[0]
    # Without the transform the quadratic cannot follow exp(...): the point of the transform.
    assert QuadraticSurrogate().fit(X, y).diagnose(X, y).q2_loo < 0.99


def test_leave_one_out_is_the_back_transformed_refit_without_each_run():
    X = make_design(SPACE, "lhs", n=14, seed=2).points
    y = pd.Series(np.exp(_log_quadratic(X) + np.random.default_rng(1).normal(0, 0.2, len(X))), name="y")
    Xh = make_design(SPACE, "lhs", n=6, seed=9).points
    yh = pd.Series(np.exp(_log_quadratic(Xh)), name="y")
    model = TransformedSurrogate(QuadraticSurrogate()).fit(X, y)
    found = model.diagnose(X, y, Xh, yh)
    # The oracle: least squares on log(y) with NumPy, each run left out, predicted in y.
    basis = PolynomialFeatures(2).fit_transform(X.to_numpy())
    loo = []
    for i in range(len(X)):
        keep = np.arange(len(X)) != i
        coef, *_ = np.linalg.lstsq(basis[keep], np.log(y.to_numpy()[keep]), rcond=None)
        loo.append(y.iloc[i] - math.exp(basis[i] @ coef))
    np.testing.assert_allclose(found.loo_residuals, loo, rtol=1e-8, atol=1e-12)
    total = float(np.sum((y - y.mean()) ** 2))
    assert found.press == pytest.approx(float(np.sum(np.square(loo))), rel=1e-8)
    assert found.q2_loo == pytest.approx(1 - found.press / total, rel=1e-12)
    fitted = np.exp(basis @ np.linalg.lstsq(basis, np.log(y.to_numpy()), rcond=None)[0])
    assert found.r2 == pytest.approx(1 - float(np.sum((y - fitted) ** 2)) / total, rel=1e-9)
    error = yh.to_numpy() - np.exp(PolynomialFeatures(2).fit_transform(Xh.to_numpy())
                                   @ np.linalg.lstsq(basis, np.log(y.to_numpy()), rcond=None)[0])
    assert found.rmse_holdout == pytest.approx(float(np.sqrt(np.mean(error**2))), rel=1e-8)


def test_a_log_gp_predicts_its_deviation_by_the_delta_method_and_its_exact_gradient():
    X = make_design(SPACE, "lhs", n=20, seed=3).points
    y = pd.Series(np.exp(np.sin(2 * X["a"]) + X["b"] ** 2), name="y")
    model = TransformedSurrogate(GaussianProcessSurrogate(n_restarts_optimizer=1, random_state=0)).fit(X, y)
    inner = model.estimator_
    new = make_design(SPACE, "lhs", n=7, seed=8).points
    mean, sd = model.predict(new, return_std=True)
    inner_mean, inner_sd = inner.predict(new, return_std=True)
    np.testing.assert_allclose(mean, np.exp(inner_mean), rtol=1e-12)
    np.testing.assert_allclose(sd, np.exp(inner_mean) * inner_sd, rtol=1e-12)
    fast_mean, fast_sd = model.predict_array(new.to_numpy(), return_std=True)
    np.testing.assert_allclose(fast_mean, mean, rtol=1e-12)
    np.testing.assert_allclose(fast_sd, sd, rtol=1e-12)
    np.testing.assert_allclose(model.predict_gradient_array(new.to_numpy()), model.predict_gradient(new), rtol=1e-12)
    # A fourth-order central difference on 1e-3 of each half-range (as for the GP's own
    # gradient: a smaller step drowns in the round-off of its prediction).
    grad = model.predict_gradient(new)
    for j, name in enumerate(new.columns):
        h = 1e-3 * SPACE.half_ranges[j]

        def at(offset, name=name):
            moved = new.copy()
            moved[name] += offset
            return model.predict(moved)

        numeric = (8 * (at(h) - at(-h)) - (at(2 * h) - at(-2 * h))) / (12 * h)
        np.testing.assert_allclose(grad[:, j], numeric, rtol=1e-4, atol=1e-6 * np.max(np.abs(grad)))
    np.testing.assert_array_equal(model.length_scales_, inner.length_scales_)


def test_a_value_outside_the_logarithms_domain_names_the_run():
    X = make_design(SPACE, "full-factorial", levels=3).points
    y = pd.Series(np.exp(_log_quadratic(X)))
    y.iloc[4] = 0.0
    with pytest.raises(OutsideDomainError, match="run 5 has 0"):
        TransformedSurrogate(QuadraticSurrogate()).fit(X, y)


def test_the_study_files_choices_are_the_transforms():
    annotation = typing.get_type_hints(SurrogatesConfig)["transform"]
    assert typing.get_args(typing.get_args(annotation)[1]) == TRANSFORMS


STEEP_STUDY = square_study("steep", "steep", """[surrogates]
responses = ["f", "p"]
kinds = ["quadratic"]
TRANSFORM

[objectives.f]
constraints = [{ response = "p", upper = 5.0 }]

[optimizer.refine]
enabled = false

[optimizer.direct]
enabled = false
""")


@pytest.mark.parametrize("transformed", [True, False])
def test_a_log_transformed_constraint_gives_the_exact_optimum(workdir, capsys, transformed):
    text = STEEP_STUDY.replace("TRANSFORM", 'transform = { p = "log" }' if transformed else "")
    assert main(["run", str(write_study(workdir, text))]) == 0
    summary = capsys.readouterr().out
    results = json.loads((workdir / "doeflow-out" / "steep" / "results.json").read_text())
    optimum = results["designs"]["optimal-f"]
    x = optimum["params"]["x"]
    html = (workdir / "doeflow-out" / "steep" / "report.html").read_text()
    assert ("  p (log) " in summary) is transformed and ("quadratic (quadratic), fitted to log(y)" in html) is transformed
    if transformed:
        # log p = 3x + y^2 is the quadratic fitted exactly on the 3-level factorial.
        assert x == pytest.approx(math.log(5) / 3, abs=1e-6) and optimum["params"]["y"] == pytest.approx(0, abs=1e-6)
        assert optimum["metrics"]["p"] == pytest.approx(5.0, rel=1e-6) and optimum["optimizer"]["success"]
        p_fit = results["surrogates"]["p"]["quadratic"]
        assert p_fit["transform"] == "log" and p_fit["q2_loo"] == pytest.approx(1.0, abs=1e-9)
        assert any("fitted to log(y)" in n for n in p_fit["notes"])
        assert optimum["optimizer"]["certificate"]["method"] == "none"
    else:
        # The quadratic of p itself puts the bound elsewhere.
        assert abs(x - math.log(5) / 3) > 1e-2


def test_a_log_transform_of_a_response_that_is_not_positive_stops_the_study(workdir, capsys):
    text = STEEP_STUDY.replace('responses = ["f", "p"]', 'responses = ["f", "p", "q"]').replace(
        "TRANSFORM", 'transform = { q = "log" }')
    assert main(["run", str(write_study(workdir, text)), "--quiet"]) == 1
    err = capsys.readouterr().err
    assert "surrogate quadratic for q: the log transform needs positive values" in err
    assert "[surrogates] transform.q = 'log'" in err and "Traceback" not in err


def test_the_adaptive_loop_runs_on_transformed_gps(workdir):
    text = STEEP_STUDY.replace("TRANSFORM", 'transform = { p = "log" }').replace('kinds = ["quadratic"]', 'kinds = ["gp"]')
    text += "\n[optimizer.adaptive]\nenabled = true\nbudget = 8\n"
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        assert main(["run", str(write_study(workdir, text)), "--quiet", "--no-report"]) == 0
    results = json.loads((workdir / "doeflow-out" / "steep" / "results.json").read_text())
    adaptive = results["designs"]["adaptive-f"]
    # Its best feasible simulation meets p <= 5 and is near the optimum, -ln(5) / 3 = -0.536
    # (the best DOE run that meets the bound has f = 0).
    assert adaptive["metrics"]["p"] <= 5.0
    assert adaptive["metrics"]["f"] < -0.5


def test_a_warm_start_refits_the_inner_gp_from_its_hyperparameters():
    X = make_design(SPACE, "lhs", n=16, seed=5).points
    y = pd.Series(np.exp(np.sin(2 * X["a"]) + X["b"] ** 2), name="y")
    model = TransformedSurrogate(GaussianProcessSurrogate(n_restarts_optimizer=0, random_state=0)).fit(X, y)
    first = model.estimator_
    kernels = dict(first.candidate_kernels_)
    more = make_design(SPACE, "lhs", n=20, seed=6).points
    y_more = pd.Series(np.exp(np.sin(2 * more["a"]) + more["b"] ** 2), name="y")
    model.set_params(estimator__warm_start=True).fit(more, y_more)
    # The same inner model, refitted from the kernels it had (its warm start's first start).
    assert model.estimator_ is first and first.warm_start
    assert kernels.keys() == first.candidate_kernels_.keys()
    cold = TransformedSurrogate(GaussianProcessSurrogate(n_restarts_optimizer=0, random_state=0)).fit(X, y)
    cold_first = cold.estimator_
    cold.fit(more, y_more)
    assert cold.estimator_ is not cold_first  # without a warm start, a fresh clone
