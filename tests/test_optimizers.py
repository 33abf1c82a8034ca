"""Optimisers on problems with known answers."""

from __future__ import annotations

import itertools
import math

import numpy as np
import pandas as pd
import pytest

from doeflow.doe import DesignSpace, Factor, make_design
from doeflow.optimizers import (
    METHODS,
    BatchEvaluator,
    Constraint,
    FunctionResponse,
    Polynomial,
    OptResult,
    Problem,
    SurrogateResponse,
    WeightedResponse,
    alpha_sweep,
    certify,
    direct_optimize,
    hypervolume_2d,
    lasso_select,
    minimize,
    refine,
)
from doeflow.surrogates import QuadraticSurrogate


def natural(space):
    return lambda U: space.to_natural(np.atleast_2d(U)).to_numpy()


def poly_response(name, poly):
    return FunctionResponse(name, lambda U: poly(U), lambda U: poly.gradient(U), poly=poly)


def quadratic_poly(H, g, c=0.0):
    d = len(g)
    terms = {(0,) * d: c}
    for i in range(d):
        e = [0] * d
        e[i] = 1
        terms[tuple(e)] = g[i]
        e[i] = 2
        terms[tuple(e)] = H[i][i] / 2
    for i, j in itertools.combinations(range(d), 2):
        e = [0] * d
        e[i] = e[j] = 1
        terms[tuple(e)] = H[i][j]
    return Polynomial(d, terms)


# ------------------------------------------------------------------ Hock-Schittkowski


def hs071():
    space = DesignSpace.from_bounds({f"x{i}": (1, 5) for i in range(1, 5)})
    X = natural(space)
    f = FunctionResponse("f", lambda U: (lambda x: x[:, 0] * x[:, 3] * (x[:, 0] + x[:, 1] + x[:, 2]) + x[:, 2])(X(U)))
    product = FunctionResponse("product", lambda U: np.prod(X(U), axis=1))
    squares = FunctionResponse("squares", lambda U: np.sum(X(U) ** 2, axis=1))
    problem = Problem(space, f, (Constraint(product, lower=25.0), Constraint(squares, lower=40.0, upper=40.0)))
    return problem, 17.0140172891519, [1.0, 4.74299963, 3.82114998, 1.37940829]


def hs035():
    # x >= 0 in the original; an inactive upper bound of 3 makes the box finite.
    space = DesignSpace.from_bounds({f"x{i}": (0, 3) for i in range(1, 4)})
    X = natural(space)

    def f(U):
        x1, x2, x3 = X(U).T
        return 9 - 8 * x1 - 6 * x2 - 4 * x3 + 2 * x1**2 + 2 * x2**2 + x3**2 + 2 * x1 * x2 + 2 * x1 * x3

    g = FunctionResponse("x1 + x2 + 2 x3", lambda U: (lambda x: x[:, 0] + x[:, 1] + 2 * x[:, 2])(X(U)))
    return Problem(space, FunctionResponse("f", f), (Constraint(g, upper=3.0),)), 1.0 / 9.0, [4 / 3, 7 / 9, 4 / 9]


@pytest.mark.parametrize("method", sorted(METHODS))
@pytest.mark.parametrize("case", [hs071, hs035], ids=["HS071", "HS035"])
def test_hock_schittkowski(method, case):
    problem, f_star, x_star = case()
    result = minimize(problem, method, n_starts=4, seed=1)
    assert result.success, result.message
    assert result.fun == pytest.approx(f_star, abs=1e-6)
    np.testing.assert_allclose(list(result.x.values()), x_star, atol=1e-5)
    assert result.max_constraint_violation < 1e-8
    assert result.kkt_residual < 1e-5
    # The same fields whatever the method.
    assert set(result.to_dict()) >= {"x", "fun", "success", "status", "message", "nfev", "nit",
                                     "max_constraint_violation", "multipliers", "active_constraints",
                                     "kkt_residual", "spread"}


@pytest.mark.parametrize("method", sorted(METHODS))
def test_a_start_at_an_optimum_of_value_zero_on_a_bound_converges(method):
    # min (x - 0.3)^2 + y^2 on [0, 1]^2, started at its optimum (0.3, 0): every value at the
    # starts is ~1e-32, so only the objective's own size keeps its normalisation finite.
    space = DesignSpace.from_bounds({"x": (0, 1), "y": (0, 1)})
    X = natural(space)
    f = FunctionResponse("f", lambda U: (lambda x: (x[:, 0] - 0.3) ** 2 + x[:, 1] ** 2)(X(U)))
    problem = Problem(space, f, (), "zero", objective_scale=1.0)
    result = minimize(problem, method, x0={"x": 0.3 + 1e-16, "y": 0.0}, n_starts=0)
    assert result.success, result.message
    # Within 1e-6 of the range 1 (an interior-point method stops just inside the bound y = 0).
    assert result.x["x"] == pytest.approx(0.3, abs=1e-3) and 0.0 <= result.x["y"] <= 1e-3
    assert result.fun <= 1e-6


def test_an_optimum_on_a_bound_is_on_it_exactly():
    # SLSQP stops on an active bound up to rounding (u = -0.9999999999999978): with a lower
    # bound of 0 that read as b = 3.9e-14 kg in a report. Random convex-plus-sine problems put
    # some coordinates on bounds; each of those must be the bound itself.
    rng = np.random.default_rng(7)
    space = DesignSpace.from_bounds({"k": (18000.0, 30000.0), "c": (600.0, 1800.0), "b": (0.0, 35.0)})
    on_bounds = 0
    for _ in range(10):
        a, M = rng.normal(size=3), rng.normal(size=(3, 3))
        Q = M @ M.T + np.eye(3)
        f = FunctionResponse("f", lambda U, Q=Q, a=a: 0.5 * np.einsum("ni,ij,nj->n", U, Q, U) + U @ (3 * a)
                             + np.sin(U).sum(axis=1))
        result = minimize(Problem(space, f), "slsqp", n_starts=2, seed=1)
        for factor in space.factors:
            value = result.x[factor.name]
            if min(value - factor.low, factor.high - value) < 1e-6 * (factor.high - factor.low):
                assert value in (factor.low, factor.high), (factor.name, value)
                on_bounds += 1
    assert on_bounds >= 5


def test_an_equality_on_a_gp_that_slsqps_own_test_cannot_pass_is_judged_by_its_kkt_conditions():
    # On this 8-run LHS, every SLSQP start ends at its iteration limit on one point: the GP's
    # equality holds to ~1e-12 only, short of SLSQP's ftol.  The point is still the optimum.
    from scipy.optimize import NonlinearConstraint
    from scipy.optimize import minimize as scipy_minimize

    from doeflow.surrogates import GaussianProcessSurrogate

    space = DesignSpace.from_bounds({"x": (0, 1), "y": (0, 1)})
    X = make_design(space, "lhs", n=8, seed=1).points
    gp_f = GaussianProcessSurrogate(kernel="matern", random_state=1).fit(X, (X["x"] - 0.3) ** 2 + (X["y"] - 0.6) ** 2)
    gp_h = GaussianProcessSurrogate(kernel="matern", random_state=1).fit(X, X["x"] - X["y"])
    problem = Problem(space, SurrogateResponse("f", gp_f, space),
                      (Constraint(SurrogateResponse("h", gp_h, space), 0.1, 0.1),), "equality")
    result = minimize(problem, "slsqp", n_starts=3, seed=0, doe_points=X)
    assert result.success and "iteration limit" in result.message, result.message
    assert result.kkt_residual <= 1e-6

    def on(gp, v):
        return float(gp.predict(pd.DataFrame([v], columns=["x", "y"]))[0])

    # The oracle: SciPy's interior-point method on the same two GPs, from the point found.
    oracle = scipy_minimize(lambda v: on(gp_f, v), list(result.x.values()), method="trust-constr",
                            bounds=[(0, 1), (0, 1)], constraints=[NonlinearConstraint(lambda v: on(gp_h, v), 0.1, 0.1)])
    assert abs(oracle.constr_violation) < 1e-8
    assert result.fun == pytest.approx(oracle.fun, abs=1e-7)


def test_hs071_multipliers():
    problem, *_ = hs071()
    result = minimize(problem, "slsqp", n_starts=4, seed=1)
    # Published multipliers of HS071 (e.g. the IPOPT tutorial): 0.55229366, 0.16146857 in
    # magnitude, and the bound x1 >= 1 active.
    assert result.multipliers["product >= 25"] == pytest.approx(0.55229366, rel=1e-5)
    assert abs(result.multipliers["squares == 40"]) == pytest.approx(0.16146857, rel=1e-5)
    assert "x1 >= 1" in result.active_constraints and result.multipliers["x1 >= 1"] > 0


# ------------------------------------------------------------------ convex and non-convex certificates


def test_convex_quadratic_slsqp_and_cvxpy_agree():
    # min |u - a|^2 s.t. u1 + u2 + u3 <= 1: the projection u* = a - (sum(a) - 1) / 3.
    a = np.array([0.8, 0.8, 0.2])
    space = DesignSpace.from_bounds({f"u{i}": (-1, 1) for i in range(3)})
    f = poly_response("distance", quadratic_poly(2 * np.eye(3), -2 * a, float(a @ a)))
    s = poly_response("sum", Polynomial(3, {(1, 0, 0): 1.0, (0, 1, 0): 1.0, (0, 0, 1): 1.0}))
    problem = Problem(space, f, (Constraint(s, upper=1.0),))
    u_star = a - (a.sum() - 1) / 3
    f_star = float(np.sum((u_star - a) ** 2))
    local = minimize(problem, n_starts=3)
    certificate = certify(problem, local)
    assert local.fun == pytest.approx(f_star, abs=1e-9)
    assert certificate.method == "convex" and certificate.applies
    assert certificate.fun == pytest.approx(f_star, abs=1e-7)
    np.testing.assert_allclose(list(certificate.x.values()), u_star, atol=1e-6)
    np.testing.assert_allclose(list(local.x.values()), u_star, atol=1e-7)
    assert 0 <= certificate.duality_gap < 1e-6
    assert certificate.lower_bound <= f_star + 1e-7
    assert abs(certificate.gap) < 1e-6
    assert local.multipliers["sum <= 1"] == pytest.approx(2 * (a.sum() - 1) / 3, rel=1e-6)


def test_nonconvex_box_quadratic_shor_bound_and_certified_gap():
    rng = np.random.default_rng(5)
    d = 4
    Q = rng.normal(size=(d, d))
    H = -(Q @ Q.T) - np.eye(d)  # concave: the global minimum is at a vertex of the box
    g = rng.normal(size=d)
    poly = quadratic_poly(H, g)
    space = DesignSpace.from_bounds({f"u{i}": (-1, 1) for i in range(d)})
    problem = Problem(space, poly_response("f", poly))
    vertices = np.array(list(itertools.product([-1.0, 1.0], repeat=d)))
    global_min = float(np.min(poly(vertices)))
    local = minimize(problem, n_starts=1, seed=3)  # few starts: may be a local vertex
    certificate = certify(problem, local)
    assert certificate.method == "shor"
    assert certificate.lower_bound <= global_min + 1e-7 * abs(global_min)
    # The gap is measured on the objective's scale (the sum of its non-constant coefficients).
    scale = sum(abs(c) for k, c in poly.terms.items() if any(k))
    assert certificate.scale == pytest.approx(scale)
    assert certificate.gap == pytest.approx((local.fun - certificate.lower_bound) / scale)
    assert certificate.gap >= -certificate.tolerance / scale
    assert local.fun >= global_min - 1e-9
    expected = "certified" if local.fun <= certificate.lower_bound + certificate.tolerance else "gap"
    assert certificate.verdict == expected


def test_certificates_hold_on_badly_scaled_objectives():
    # The flagship's responses are ~3e-3 with variations ~1e-5: a relaxation in raw units
    # meets the solver's tolerance before it meets the optimum.  Normalised, the bound holds
    # to its stated tolerance, which is small against the objective's variation.
    space = DesignSpace.from_bounds({"u0": (-1, 1), "u1": (-1, 1)})
    f = poly_response("f", Polynomial(2, {(0, 0): 2.6888e-3, (2, 0): 1e-6, (0, 2): 2e-6, (1, 1): -0.5e-6,
                                          (1, 0): -0.3e-6, (0, 1): 0.8e-6}))
    r = poly_response("radius2", Polynomial(2, {(2, 0): 1.0, (0, 2): 1.0}))
    problem = Problem(space, f, (Constraint(r, lower=0.09, upper=0.81),))  # non-convex: Shor
    local = minimize(problem, n_starts=8, seed=1)
    certificate = certify(problem, local)
    grid = np.array(list(itertools.product(np.linspace(-1, 1, 801), repeat=2)))
    keep = (0.09 <= (grid**2).sum(axis=1)) & ((grid**2).sum(axis=1) <= 0.81)
    global_min = float(np.min(f.values(grid[keep])))
    assert certificate.tolerance < 1e-3 * certificate.scale
    assert certificate.lower_bound <= global_min + certificate.tolerance
    assert certificate.lower_bound <= local.fun + certificate.tolerance
    assert certificate.verdict in ("certified", "gap")


def test_a_bound_above_the_local_value_is_a_failed_certificate():
    # Hand the certifier a "local optimum" below the true global minimum: the valid lower
    # bound then lies above it, which no correct certificate can say; it must fail, not clamp.
    space = DesignSpace.from_bounds({"u0": (-1, 1), "u1": (-1, 1)})
    poly = Polynomial(2, {(0, 0): 1.0, (2, 0): 1.0, (0, 2): 1.0})  # global minimum 1 at 0
    problem = Problem(space, poly_response("f", poly))
    local = minimize(problem, n_starts=2)
    fake = OptResult(**{**local.__dict__, "fun": 0.9})
    certificate = certify(problem, fake)
    assert certificate.verdict == "failed" and not certificate.certified
    assert certificate.gap == pytest.approx((0.9 - certificate.lower_bound) / 2.0)  # negative, unclamped
    assert certificate.gap < 0 and "FAILED" in certificate.message
    honest = certify(problem, local)
    assert honest.verdict == "certified" and abs(honest.lower_bound - 1.0) <= honest.tolerance


def test_doe_range_constraint_is_kept_in_the_relaxation():
    # A two-sided range on a convex response is a non-convex constraint set.
    space = DesignSpace.from_bounds({"u0": (-1, 1), "u1": (-1, 1)})
    f = poly_response("f", Polynomial(2, {(1, 0): 1.0, (0, 1): 0.5}))
    r = poly_response("radius2", Polynomial(2, {(2, 0): 1.0, (0, 2): 1.0}))
    problem = Problem(space, f, (Constraint(r, lower=0.25, upper=0.81),))
    local = minimize(problem, n_starts=6, seed=0)
    # The global optimum on the annulus: the point of radius 0.9 opposite the gradient.
    direction = -np.array([1.0, 0.5]) / math.hypot(1.0, 0.5)
    f_star = float(np.array([1.0, 0.5]) @ (0.9 * direction))
    assert local.fun == pytest.approx(f_star, abs=1e-7)
    certificate = certify(problem, local)
    assert certificate.method == "shor" and certificate.lower_bound <= f_star + 1e-7
    # Dropping the lower side would give the same optimum here; the relaxation keeps it:
    # removing the upper side instead leaves an unbounded-to-the-box problem (lower bound -1.5).
    assert certificate.lower_bound > -1.5 + 0.1


def test_quartic_interaction_form_gets_a_moment_relaxation():
    space = DesignSpace.from_bounds({"k": (0, 1), "c": (0, 1), "b": (0, 1)})
    X = make_design(space, "full-factorial", levels=4).points
    rng = np.random.default_rng(0)
    y = rng.normal(size=len(X))
    est = QuadraticSurrogate(form="interaction").fit(X, y)
    problem = Problem(space, SurrogateResponse("y", est, space))
    local = minimize(problem, n_starts=6, seed=0)
    certificate = certify(problem, local)
    assert certificate.method == "moment-2"
    grid = make_design(space, "full-factorial", levels=41).points
    assert certificate.lower_bound <= float(np.min(est.predict(grid))) + 1e-6
    assert certificate.gap is not None and certificate.gap >= -1e-6


def test_certificate_is_not_invented_for_non_polynomial_problems():
    problem, *_ = hs071()
    local = minimize(problem, n_starts=2)
    certificate = certify(problem, local)
    assert not certificate.applies and certificate.lower_bound is None and certificate.gap is None
    assert "not a polynomial" in certificate.message


# ------------------------------------------------------------------ infeasible, KKT, determinism


def test_infeasible_problem_is_reported_with_the_constraint():
    space = DesignSpace.from_bounds({"x": (0, 1), "y": (0, 1)})
    f = FunctionResponse("f", lambda U: np.sum(U**2, axis=1))
    s = FunctionResponse("x + y", lambda U: np.sum(natural(space)(U), axis=1))
    result = minimize(Problem(space, f, (Constraint(s, lower=2.5),)), n_starts=4)
    assert not result.success and result.status == 2
    assert "infeasible" in result.message and "x + y >= 2.5" in result.message
    assert result.max_constraint_violation == pytest.approx(0.5, abs=1e-6)


def test_seed_determinism():
    problem, *_ = hs071()
    a = minimize(problem, n_starts=5, seed=42)
    b = minimize(problem, n_starts=5, seed=42)
    assert a.to_dict() == b.to_dict()


def test_start_spread_counts_distinct_local_optima():
    # Two separated minima of a double well; enough starts find both.
    space = DesignSpace.from_bounds({"x": (-2, 2), "y": (-1, 1)})
    f = FunctionResponse("well", lambda U: (lambda x: (x[:, 0] ** 2 - 1) ** 2 + 0.1 * x[:, 0] + x[:, 1] ** 2)(
        natural(space)(U)))
    result = minimize(Problem(space, f), n_starts=8, seed=0)
    assert result.spread.n_distinct >= 2
    assert result.x["x"] == pytest.approx(-1.0, abs=0.03)
    assert result.spread.fun_worst > result.spread.fun_best


# ------------------------------------------------------------------ alpha sweep


def test_sweep_points_lie_on_the_analytic_front():
    a, b = np.array([-0.5, 0.3]), np.array([0.6, -0.4])
    space = DesignSpace.from_bounds({"u0": (-1, 1), "u1": (-1, 1)})
    f1 = poly_response("f1", quadratic_poly(2 * np.eye(2), -2 * a, float(a @ a)))
    f2 = poly_response("f2", quadratic_poly(2 * np.eye(2), -2 * b, float(b @ b)))
    sweep = alpha_sweep(Problem(space, f1), f2, n_starts=2)
    distance = float(np.linalg.norm(a - b))
    assert len(sweep.points) == 11 and [p.alpha for p in sweep.points] == pytest.approx(np.linspace(0, 1, 11))
    for p in sweep.points:
        assert p.success and not p.dominated
        # The Pareto set is the segment [a, b]: sqrt(f1) + sqrt(f2) = |a - b|.
        assert math.sqrt(max(p.f1, 0.0)) + math.sqrt(max(p.f2, 0.0)) == pytest.approx(distance, abs=1e-6)
    assert sweep.utopia == pytest.approx((0.0, 0.0), abs=1e-9)
    assert sweep.nadir == pytest.approx((distance**2, distance**2), rel=1e-6)
    assert sweep.points[0].f1 == pytest.approx(0.0, abs=1e-9) and sweep.points[-1].f2 == pytest.approx(0.0, abs=1e-9)
    assert not sweep.gaps
    # Hypervolume of the found points against the stated reference, checked by brute force.
    ref = np.array(sweep.reference)
    F = np.array([[p.f1, p.f2] for p in sweep.points])
    grid = np.stack(np.meshgrid(np.linspace(0, ref[0], 600), np.linspace(0, ref[1], 600)), -1).reshape(-1, 2)
    covered = np.any(np.all(grid[:, None, :] >= F[None, :, :], axis=2), axis=1)
    assert sweep.hypervolume == pytest.approx(covered.mean() * ref[0] * ref[1], rel=0.01)


def concave_front():
    """f1 = u, f2 = 1 - u^2 on [0, 1]: every point is Pareto optimal but the front is concave,
    so weighted sums only reach its ends."""
    space = DesignSpace.from_bounds({"u": (0, 1)})
    X = natural(space)
    f1 = FunctionResponse("f1", lambda U: X(U)[:, 0], lambda U: np.full((len(U), 1), 0.5))
    f2 = FunctionResponse("f2", lambda U: 1 - X(U)[:, 0] ** 2, lambda U: (-2 * X(U)[:, 0] * 0.5)[:, None])
    return Problem(space, f1), f2


def test_sweep_flags_a_concave_front():
    sweep = alpha_sweep(*concave_front(), n_starts=3)
    ends = {round(p.f1, 6) for p in sweep.points if p.success}
    assert ends <= {0.0, 1.0}
    assert any(p.duplicate_of is not None for p in sweep.points)
    assert sweep.gaps and any("non-convex" in note for note in sweep.notes)
    # The evidence: a Pareto point of the analytic front f2 = 1 - f1^2 inside the gap.
    (a_alpha, b_alpha, v1, v2), *_ = sweep.nonconvex
    assert 0.0 < v1 < 1.0 and v2 == pytest.approx(1 - v1**2, abs=1e-6)
    # Duplicates are not also dominated (one tolerance for both).
    assert not any(p.dominated and p.duplicate_of is not None for p in sweep.points)


def test_epsilon_constraint_finds_the_concave_part_that_weighted_sums_miss():
    # The same concave front f2 = 1 - f1^2: the weighted sum only finds its two ends; the
    # epsilon-constraint sweep puts a point at every bound, on the analytic front.
    weighted = alpha_sweep(*concave_front(), n_starts=3)
    epsilon = alpha_sweep(*concave_front(), n_starts=3, scalarisation="epsilon")
    assert {round(p.f1, 6) for p in weighted.points if p.success} <= {0.0, 1.0}
    interior = [p for p in epsilon.points if p.success and 1e-6 < p.f1 < 1 - 1e-6]
    assert len(interior) == 9
    for p in epsilon.points:
        assert p.success and p.f2 == pytest.approx(1 - p.f1**2, abs=1e-6)
        assert p.f2 <= 1 - p.alpha + 1e-6  # the bound: f2(opt1) = 1, range 1
    assert not any(p.dominated or p.duplicate_of is not None for p in epsilon.points)
    assert epsilon.hypervolume > weighted.hypervolume
    assert not any("non-convex" in note for note in epsilon.notes)


def test_an_unevenly_spaced_convex_front_is_not_called_non_convex():
    # f1 = u, f2 = 1 - u + 0.02 u^2: a convex but nearly straight front.  Every weight below
    # 0.5 gives one end and above 0.51 the other, so the sweep jumps across the whole front.
    space = DesignSpace.from_bounds({"u": (0, 1)})
    X = natural(space)
    f1 = FunctionResponse("f1", lambda U: X(U)[:, 0], lambda U: np.full((len(U), 1), 0.5))
    f2 = FunctionResponse("f2", lambda U: 1 - X(U)[:, 0] + 0.02 * X(U)[:, 0] ** 2,
                          lambda U: ((-1 + 0.04 * X(U)[:, 0]) * 0.5)[:, None])
    sweep = alpha_sweep(Problem(space, f1), f2, n_starts=3)
    assert sweep.gaps  # a big jump between neighbouring alphas ...
    assert not sweep.nonconvex and not any("non-convex" in note for note in sweep.notes)  # ... but convex


def test_the_sweep_does_not_re_solve_a_maximised_endpoint_for_nothing(monkeypatch):
    # With sense = "max" the objective is -f; its endpoint value is not in the weighted
    # sum's units, and comparing the two used to re-solve every endpoint.
    from doeflow.optimizers import sweep as sweep_module

    space = DesignSpace.from_bounds({"u0": (-1, 1), "u1": (-1, 1)})
    a, b = np.array([-0.5, 0.3]), np.array([0.6, -0.4])
    f1 = poly_response("f1", quadratic_poly(2 * np.eye(2), -2 * a, float(a @ a) + 5.0))
    neg = WeightedResponse("f2", ((-1.0, poly_response("g", quadratic_poly(-2 * np.eye(2), 2 * b, 3.0 - b @ b)),
                                   0.0, 1.0),))
    calls = []
    original = sweep_module.minimize

    def counting(problem, *args, **kwargs):
        calls.append(kwargs.get("n_starts"))
        return original(problem, *args, **kwargs)

    monkeypatch.setattr(sweep_module, "minimize", counting)
    sweep = alpha_sweep(Problem(space, f1), neg, alphas=[0.0, 0.5, 1.0], n_starts=2)
    assert all(p.success for p in sweep.points)
    assert calls.count(0) == 0  # no endpoint re-solve: the sweep's own endpoints are as good


def test_hypervolume_2d_simple_cases():
    assert hypervolume_2d(np.array([[1.0, 1.0]]), (2.0, 3.0)) == pytest.approx(2.0)
    # Two rectangles of area 3 overlapping in a unit square.
    assert hypervolume_2d(np.array([[0.0, 2.0], [2.0, 0.0]]), (3.0, 3.0)) == pytest.approx(5.0)
    assert hypervolume_2d(np.array([[0.0, 2.0], [2.0, 0.0], [1.0, 1.0]]), (3.0, 3.0)) == pytest.approx(6.0)


# ------------------------------------------------------------------ sparse fits


def test_lasso_recovers_the_support_of_a_sparse_polynomial():
    space = DesignSpace.from_bounds({"a": (0, 10), "b": (-5, 5), "c": (100, 200), "d": (0, 1)})
    X = make_design(space, "lhs", n=45, seed=4).points
    U = space.to_coded(X)
    true = {"1": 2.0, "a": 1.5, "c": -1.0, "a^2": 0.8, "a*c": 0.6}
    y = 2.0 + 1.5 * U[:, 0] - 1.0 * U[:, 2] + 0.8 * U[:, 0] ** 2 + 0.6 * U[:, 0] * U[:, 2]
    y = y + np.random.default_rng(0).normal(0, 1e-3, len(y))
    hold = make_design(space, "lhs", n=20, seed=5).points
    Uh = space.to_coded(hold)
    yh = 2.0 + 1.5 * Uh[:, 0] - 1.0 * Uh[:, 2] + 0.8 * Uh[:, 0] ** 2 + 0.6 * Uh[:, 0] * Uh[:, 2]
    bounds = np.column_stack([space.lows, space.highs])
    fit = lasso_select(X, y, "quadratic", input_bounds=bounds, X_holdout=hold, y_holdout=yh, heredity=False)
    assert set(fit.terms) == set(true)
    coef = fit.model.coefficients("coded")
    for term, value in true.items():
        assert coef[term] == pytest.approx(value, abs=5e-3)
    assert fit.rmse_holdout < fit.full_rmse_holdout
    assert len(fit.all_terms) == 15


def test_lasso_with_heredity_keeps_parents():
    space = DesignSpace.from_bounds({"a": (0, 1), "b": (0, 1), "c": (0, 1)})
    X = make_design(space, "lhs", n=30, seed=6).points
    U = space.to_coded(X)
    y = 1.0 + U[:, 0] * U[:, 1]
    fit = lasso_select(X, y, "quadratic", input_bounds=np.column_stack([space.lows, space.highs]))
    assert {"a*b", "a", "b", "1"} <= set(fit.terms)
    assert "c^2" not in fit.terms


# ------------------------------------------------------------------ confirmation, refinement, direct


def _toy_simulator(points: pd.DataFrame) -> pd.DataFrame:
    """A smooth non-quadratic response with a known optimum at (0.3, -0.2)."""
    x, y = points["x"].to_numpy(), points["y"].to_numpy()
    # Offset by 1 so relative confirmation errors mean something (like an RMS response).
    f = 1.0 + (x - 0.3) ** 2 + 0.5 * (y + 0.2) ** 2 + 0.3 * (x - 0.3) ** 3 + 0.2 * np.sin(3 * y + 0.6) ** 2
    return pd.DataFrame({"f": f, "g": x + y})


def test_refinement_reaches_the_confirmation_tolerance():
    space = DesignSpace((Factor("x", -1.0, 1.0), Factor("y", -1.0, 1.0)))
    X = make_design(space, "full-factorial", levels=3).points
    Y = _toy_simulator(X)
    bounds = np.column_stack([space.lows, space.highs])

    def fit(X_, Y_, weights):
        return {"f": QuadraticSurrogate(input_bounds=bounds).fit(X_, Y_["f"], sample_weight=weights)}

    def problem_for(models):
        return Problem(space, SurrogateResponse("f", models["f"], space))

    out = refine(space, X, Y, fit, problem_for, _toy_simulator, ["f"], tolerance=0.005, max_iter=6, n_local=4)
    errors = [s.error for s in out.steps]
    assert out.converged and errors[-1] <= 0.005
    assert errors[0] > 0.005  # the 3x3 factorial alone is not good enough
    assert len(out.X) > 9 and out.n_added == len(out.X) - 9
    assert out.result.x["x"] == pytest.approx(0.3, abs=0.05)


def test_direct_optimisation_on_the_simulator():
    space = DesignSpace((Factor("x", -1.0, 1.0), Factor("y", -1.0, 1.0)))
    evaluator = BatchEvaluator(_toy_simulator, space)
    problem = Problem(space, evaluator.response("f"), (Constraint(evaluator.response("g"), upper=0.0),))
    result = direct_optimize(problem, evaluator, [{"x": 0.0, "y": 0.0}, {"x": -0.5, "y": 0.5}])
    assert result.success
    # The unconstrained optimum near (0.3, -0.2) has x + y = 0.1 > 0: the constraint is active.
    assert result.x["x"] + result.x["y"] == pytest.approx(0.0, abs=1e-6)
    assert result.extra["n_simulations"] == evaluator.n_simulations > 0
    assert result.kkt_residual < 1e-4


def test_a_start_that_hits_a_failing_simulation_ends_alone_when_failures_are_skipped():
    from doeflow.errors import SimulationError

    # The simulator fails where x < -0.6: the first start lies there, the second reaches the
    # optimum; so does one of the constraint's probe points, (-1, 0), which is left out.
    def fragile(points):
        if (points["x"] < -0.6).any():
            raise SimulationError("solver diverged")
        return _toy_simulator(points)

    space = DesignSpace((Factor("x", -1.0, 1.0), Factor("y", -1.0, 1.0)))
    starts = [{"x": -0.9, "y": 0.0}, {"x": 0.0, "y": 0.0}]

    def problem_of(evaluator):
        return Problem(space, evaluator.response("f"), (Constraint(evaluator.response("g"), upper=0.0),))

    evaluator = BatchEvaluator(fragile, space)
    with pytest.raises(SimulationError, match="solver diverged"):  # the default: a failure ends the search
        direct_optimize(problem_of(evaluator), evaluator, starts)
    evaluator = BatchEvaluator(fragile, space)
    result = direct_optimize(problem_of(evaluator), evaluator, starts, skip_failed_starts=True)
    reference = direct_optimize(problem_of(BatchEvaluator(_toy_simulator, space)),
                                BatchEvaluator(_toy_simulator, space), starts[1:])
    assert result.success and result.x == pytest.approx(reference.x, abs=1e-9)
    assert result.extra["failed_starts"] == ["solver diverged"] and result.extra["n_starts"] == 2
    evaluator = BatchEvaluator(fragile, space)
    with pytest.raises(SimulationError):  # every start failed: the first one's error
        direct_optimize(problem_of(evaluator), evaluator, [starts[0], {"x": -0.8, "y": 0.5}], skip_failed_starts=True)


@pytest.mark.parametrize("u0, expected", [(1.0, 3.0 + 2.0), (-1.0, 3.0 - 2.0), (0.3, 3.0 + 0.6)])
def test_finite_differences_on_the_simulator_keep_the_slope_at_a_bound(u0, expected):
    # f = 3 u0 + u0^2 + u1: the derivative in u0 is 3 + 2 u0, also at the bounds u0 = +/-1,
    # where a central difference evaluates a clipped point and halves it.
    space = DesignSpace.from_bounds({"a": (-1, 1), "b": (-1, 1)})

    def evaluate(points):
        return pd.DataFrame({"f": 3 * points["a"] + points["a"] ** 2 + points["b"]})

    response = BatchEvaluator(evaluate, space).response("f", step=1e-4)
    grad = response.gradients(np.array([[u0, 0.2]]))[0]
    assert grad[0] == pytest.approx(expected, rel=1e-7)
    assert grad[1] == pytest.approx(1.0, rel=1e-7)


class _ScriptedModel:
    """A 'surrogate' that predicts a given function of x: one per refinement iteration."""

    def __init__(self, fn):
        self.fn = fn

    def predict(self, frame):
        return self.fn(np.asarray(frame["x"], dtype=float))


def _scripted_refinement(shapes, max_iter):
    """Refinement of f = (x - 0.5)^2 + 1 with the models of ``shapes``, one per fit."""
    space = DesignSpace((Factor("x", -1.0, 1.0), Factor("y", -1.0, 1.0)))
    X = make_design(space, "full-factorial", levels=3).points

    def simulate(points):
        return pd.DataFrame({"f": (points["x"].to_numpy() - 0.5) ** 2 + 1.0})

    fits = []

    def fit(X_, Y_, weights):
        fits.append(len(X_))
        return {"f": _ScriptedModel(shapes[min(len(fits), len(shapes)) - 1])}

    def problem_for(models):
        m = models["f"]
        return Problem(space, FunctionResponse("f", lambda U: m.fn(natural(space)(U)[:, 0])))

    out = refine(space, X, simulate(X), fit, problem_for, simulate, ["f"], tolerance=1e-6, max_iter=max_iter,
                 n_local=3, radius=0.5, scales={"f": 2.25})
    return out, fits


def test_refinement_rejects_a_step_the_simulator_does_not_confirm():
    # Iteration 0's model puts the optimum at x = 0.5; iteration 1's model promises a drop
    # of 1 by moving to x = -0.5, where the simulator is worse.  The ratio of actual to
    # predicted improvement is -1: the step is rejected, the centre stays at 0.5 and the
    # trust radius halves (the old rule halved it whatever happened and moved on).
    shapes = [lambda x: (x - 0.5) ** 2, lambda x: (x + 0.5) ** 2 - 5.0, lambda x: (x - 0.5) ** 2 + 1.0]
    out, fits = _scripted_refinement(shapes, max_iter=2)
    first, second, third = out.steps
    assert first.x["x"] == pytest.approx(0.5, abs=1e-3)
    assert second.x["x"] == pytest.approx(-0.5, abs=1e-3)
    assert second.ratio == pytest.approx(-1.0, abs=1e-3) and not second.accepted and second.radius == 0.5
    assert third.radius == 0.25
    # The points added after the rejected step surround the kept centre (x = 0.5), not x = -0.5.
    added = out.X.iloc[fits[1] + 1:fits[2]]
    assert (added["x"] - 0.5).abs().max() <= 0.25 + 1e-9


def test_a_rejected_last_step_is_not_reported_as_the_optimum():
    # As above, but the refinement ends on the rejected step: the optimum it reports is the
    # last accepted design (x = 0.5, simulated 1), not the worse point it rejected.
    out, _ = _scripted_refinement([lambda x: (x - 0.5) ** 2, lambda x: (x + 0.5) ** 2 - 5.0], max_iter=1)
    assert not out.steps[-1].accepted
    assert out.result.x["x"] == pytest.approx(0.5, abs=1e-3)
    assert out.confirmation.simulated["f"] == pytest.approx(1.0, abs=1e-6)
    assert "rejected" in out.message
    # The kept step is the first: its models saw only the initial points, not the ones added after.
    assert out.kept is out.steps[0] and out.kept.x == out.result.x and out.kept.n_points < len(out.X)
