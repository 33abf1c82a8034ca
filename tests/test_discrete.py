"""Factors with discrete levels in the optimisers, and the scale a bound is judged on.

The oracle is enumeration: every level of the discrete factors, with the continuous factor
on a fine grid (or, where the optimum is analytic, its formula).
"""

from __future__ import annotations

import itertools

import numpy as np
import pandas as pd
import pytest

from doeflow.doe import DesignSpace, Factor, make_design
from doeflow.optimizers import (
    METHODS,
    BatchEvaluator,
    Constraint,
    FunctionResponse,
    Problem,
    SurrogateResponse,
    direct_optimize,
    minimize,
)
from doeflow.optimizers.refine import BOUND_SCALE_FLOOR, bound_scale
from doeflow.surrogates import QuadraticSurrogate

FINS = (6.0, 9.0, 12.0, 15.0, 18.0, 21.0, 24.0)


def _space(*discrete_levels):
    factors = [Factor(f"n{i}", levels[0], levels[-1], levels=levels) for i, levels in enumerate(discrete_levels)]
    return DesignSpace(tuple(factors) + (Factor("x", 0.0, 1.0),))


def _f(X):
    """A separable bowl whose continuous optimum (n0 = 13.2, x = 0.3) is between levels."""
    return (X[:, 0] - 13.2) ** 2 / 10 + (X[:, -1] - 0.3) ** 2


def _df(X):
    return np.column_stack([(X[:, 0] - 13.2) / 5, 2 * (X[:, -1] - 0.3)])


def _g(X):
    return X[:, 0] / 24 + X[:, -1]


def _dg(X):
    return np.column_stack([np.full(len(X), 1 / 24), np.ones(len(X))])


def _enumerated(space, f, g=None, upper=None):
    """The best feasible (value, point) over every level and x on a grid of 100 001 values."""
    best = (np.inf, None)
    x = np.linspace(0.0, 1.0, 100_001)
    for combo in itertools.product(*(f_.levels for f_ in space.factors if f_.levels)):
        X = np.column_stack([np.full_like(x, v) for v in combo] + [x])
        values = f(X)
        if g is not None:
            values = np.where(g(X) <= upper, values, np.inf)
        i = int(np.argmin(values))
        if values[i] < best[0]:
            best = (float(values[i]), X[i])
    return best


def _response(name, space, fun, grad=None):
    """``fun`` of natural values as a response in coded units (``grad``: its natural gradient)."""
    coded = None if grad is None else (lambda U: grad(space.to_natural_array(U)) * space.half_ranges)
    return FunctionResponse(name, lambda U: fun(space.to_natural_array(U)), coded)


@pytest.mark.parametrize("method", sorted(METHODS))
@pytest.mark.parametrize("upper", [None, 0.8, 0.6])
def test_a_discrete_factor_is_optimised_over_its_levels(method, upper):
    space = _space(FINS)
    constraints = () if upper is None else (Constraint(_response("g", space, _g, _dg), upper=upper),)
    result = minimize(Problem(space, _response("f", space, _f, _df), constraints), method, n_starts=4, seed=0)
    value, point = _enumerated(space, _f, _g if upper else None, upper)
    assert result.success, result.message
    assert result.x["n0"] in FINS
    # trust-constr, an interior-point method, stops ~5e-5 inside an active bound (as it does
    # without discrete factors); SLSQP lands on it.
    tol = 1e-9 if method == "slsqp" else 1e-4
    assert result.fun == pytest.approx(value, abs=tol)
    assert result.x["n0"] == point[0] and result.x["x"] == pytest.approx(point[1], abs=max(tol, 1e-5) * 10)
    # The value reported is the objective at the design reported, not at a point between levels.
    assert result.fun == pytest.approx(float(_f(np.array([[result.x["n0"], result.x["x"]]]))[0]), abs=1e-12)
    # Multipliers belong to the continuous factor and the constraints: no slope along levels.
    assert not any(name.startswith("n0 ") for name in result.multipliers)
    if method == "slsqp":
        assert result.kkt_residual < 1e-6


def test_a_polynomial_surrogate_is_evaluated_at_the_levels_it_reports():
    # The polynomial path evaluates the surrogate without snapping: the optimiser must hold
    # the discrete factor at a level, or it reports the value of a design that does not exist.
    space = _space(FINS)
    X = make_design(space, "full-factorial", levels=[7, 5]).points
    surrogate = QuadraticSurrogate().fit(X, pd.Series(_f(X.to_numpy())))
    result = minimize(Problem(space, SurrogateResponse("f", surrogate, space)), n_starts=4, seed=1)
    assert result.x["n0"] == 12.0 and result.x["x"] == pytest.approx(0.3, abs=1e-6)
    assert result.fun == pytest.approx(float(surrogate.predict(pd.DataFrame([result.x]))[0]), abs=1e-9)
    assert result.fun == pytest.approx((12 - 13.2) ** 2 / 10, abs=1e-9)


def test_a_certificate_bounds_the_relaxation_and_says_so():
    from doeflow.optimizers import certify

    space = _space(FINS)
    X = make_design(space, "full-factorial", levels=[7, 5]).points
    surrogate = QuadraticSurrogate().fit(X, pd.Series(_f(X.to_numpy())))
    problem = Problem(space, SurrogateResponse("f", surrogate, space))
    result = minimize(problem, n_starts=4, seed=1)
    certificate = certify(problem, result)
    # Between the levels the minimum is 0 (n0 = 13.2); at them 0.144 (n0 = 12): a true gap
    # that is the levels', which the certificate bounds and names, and never certifies away.
    assert certificate.lower_bound == pytest.approx(0.0, abs=1e-5)
    assert certificate.lower_bound <= result.fun and certificate.verdict == "gap"
    assert "relaxation in which the discrete factors (n0) vary between their levels" in certificate.message


def test_every_factor_discrete_is_an_enumeration():
    levels = (0.0, 0.25, 0.5, 0.75, 1.0)
    space = DesignSpace((Factor("a", 0, 1, levels=levels), Factor("b", 0, 1, levels=levels)))
    rng = np.random.default_rng(5)
    table = rng.normal(size=(5, 5))

    def fun(X):
        return table[np.rint(4 * X[:, 0]).astype(int), np.rint(4 * X[:, 1]).astype(int)]

    # A lattice with local minima: a local search needs its several starts.
    result = minimize(Problem(space, _response("t", space, fun)), n_starts=12, seed=0)
    i, j = np.unravel_index(np.argmin(table), table.shape)
    assert (result.x["a"], result.x["b"]) == (levels[i], levels[j])
    assert result.fun == table[i, j]
    assert result.multipliers == {} and np.isnan(result.kkt_residual)


def test_two_discrete_factors_and_a_continuous_one():
    space = _space(FINS, (0.5, 1.0, 2.0))

    def fun(X):
        return (X[:, 0] - 13.2) ** 2 / 10 + (X[:, 1] - 1.4) ** 2 + (X[:, 2] - 0.3 * X[:, 1]) ** 2

    result = minimize(Problem(space, _response("f", space, fun)), n_starts=6, seed=2)
    value, point = _enumerated(space, fun)
    assert result.fun == pytest.approx(value, abs=1e-6)
    assert (result.x["n0"], result.x["n1"]) == (point[0], point[1])


def test_the_direct_optimum_asks_the_simulator_only_at_levels():
    space = _space(FINS)
    asked = []

    def simulate(frame):
        asked.extend(frame["n0"].tolist())
        X = frame[["n0", "x"]].to_numpy()
        return pd.DataFrame({"f": _f(X), "g": _g(X)})

    evaluator = BatchEvaluator(simulate, space)
    problem = Problem(space, evaluator.response("f"), (Constraint(evaluator.response("g"), upper=0.8),))
    result = direct_optimize(problem, evaluator, [{"n0": 21.0, "x": 0.9}])
    value, point = _enumerated(space, _f, _g, 0.8)
    assert result.success and result.fun == pytest.approx(value, abs=1e-6) and result.x["n0"] == point[0]
    assert set(asked) <= set(FINS)
    # Finite differences only along x: each gradient costs two simulations, not four.
    assert result.extra["n_simulations"] == evaluator.n_simulations


# ------------------------------------------------------------------ the scale of a bound


@pytest.mark.parametrize("bound, side, extent, expected", [
    (40.0, "upper", (2.0, 12_800.0), 38.0),  # extreme values past the bound leave the scale alone
    (40.0, "lower", (2.0, 12_800.0), 12_760.0),
    (0.0, "upper", (-5.0, 5.0), 5.0),  # a bound of zero: the span below it
    (1e3, "upper", (0.0, 1.0), 1.0),  # a bound beyond every run: at most the range
    (-1.0, "upper", (0.0, 1.0), BOUND_SCALE_FLOOR),  # every run past the bound: the floor
    (0.5, "lower", (0.0, 1.0), 0.5),
])
def test_a_bound_is_judged_on_the_span_of_its_feasible_side(bound, side, extent, expected):
    assert bound_scale(bound, side, extent) == pytest.approx(expected, rel=1e-12)


def test_a_bound_of_a_constant_response_has_a_scale_that_does_not_vanish():
    assert bound_scale(0.0, "upper", (3.0, 3.0), 3.0) == pytest.approx(3.0 * BOUND_SCALE_FLOOR)
    assert bound_scale(0.0, "upper", (0.0, 0.0)) > 0
    with pytest.raises(ValueError, match="side"):
        bound_scale(0.0, "below", (0.0, 1.0))
