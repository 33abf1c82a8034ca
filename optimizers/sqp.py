"""Multi-start sequential quadratic programming (SciPy SLSQP, trust-constr).

Each start runs SciPy with the objective and constraints scaled to order one; the best
feasible local optimum wins.  Multipliers and the KKT residual are computed the same way
for every method, from the gradients at the optimum (non-negative least squares on the
active set), so they mean the same thing whatever SciPy reports.
"""

from __future__ import annotations

import math
import warnings

import numpy as np
from scipy import optimize

from doeflow.doe.design import make_design
from doeflow.registry import Registry
from doeflow.optimizers.discrete import continuous_columns, discrete_columns, fixed_levels, level_search
from doeflow.optimizers.method import LocalRun, Method
from doeflow.optimizers.problem import Problem
from doeflow.optimizers.result import STATUS, OptResult, StartSpread

__all__ = ["METHODS", "minimize", "kkt", "SLSQP", "TrustConstr"]

#: Local optimiser methods by name: the plug-in point (see :class:`~doeflow.optimizers.method.Method`).
METHODS = Registry("optimizer method")

#: A constraint counts as satisfied when ``g <= FEAS_TOL * scale``.
FEAS_TOL = 1e-6
ACTIVE_TOL = 1e-5
#: A feasible point that ended a run at the iteration limit counts as converged when its
#: relative KKT residual (:func:`kkt`) is at most this.
KKT_TOL = 1e-6
BOUND_TOL = 1e-7


def kkt(problem: Problem, u: np.ndarray, f_scale: float | None = None) -> tuple[dict[str, float], tuple[str, ...], float]:
    """Multipliers, active constraints and relative stationarity residual at ``u``.

    Solves ``min |grad f + sum_i l_i grad g_i|`` with ``l >= 0`` over the active
    inequalities and bounds (coded units; multipliers are invariant to that scaling).
    The residual is relative to ``max(|grad f|, f_scale)``: ``f_scale`` is the objective's
    size over the domain (per coded unit), which does not vanish at a stationary point
    the way ``|grad f|`` does.
    """
    d = problem.dim
    grad_f = problem.objective.gradients(u[None, :])[0]
    g = problem.inequalities(u[None, :])[0]
    J = problem.inequality_jacobian(u)
    scales = problem.constraint_scales()
    names = problem.inequality_names()
    equality = problem.equality_mask()
    columns, labels = [], []
    for i, name in enumerate(names):
        if equality[i]:
            # A free-sign multiplier: both directions, the net value is reported.
            columns += [J[i], -J[i]]
            labels += [name, name + " (-)"]
        elif g[i] >= -ACTIVE_TOL * scales[i]:
            columns.append(J[i])
            labels.append(name)
    bound_names = []
    for j, f in enumerate(problem.space.factors):
        if u[j] >= 1 - BOUND_TOL:
            columns.append(np.eye(d)[j])
            labels.append(f"{f.name} <= {f.high:.6g}")
        elif u[j] <= -1 + BOUND_TOL:
            columns.append(-np.eye(d)[j])
            labels.append(f"{f.name} >= {f.low:.6g}")
        bound_names += [f"{f.name} >= {f.low:.6g}", f"{f.name} <= {f.high:.6g}"]
    multipliers = {name: 0.0 for name in names + bound_names}
    if columns:
        A = np.column_stack(columns)
        lam, _ = optimize.nnls(A, -grad_f)
        residual_vec = grad_f + A @ lam
        for label, value in zip(labels, lam):
            if label.endswith(" (-)"):
                multipliers[label[:-4]] -= float(value)
            else:
                multipliers[label] += float(value)
    else:
        residual_vec = grad_f
    scale = max(float(np.max(np.abs(grad_f))), abs(f_scale or 0.0), 1e-300)
    active = tuple(dict.fromkeys(label.removesuffix(" (-)") for label in labels))
    return multipliers, active, float(np.max(np.abs(residual_vec)) / scale)


def _scaled_functions(problem: Problem, f_scale: float):
    scales = problem.constraint_scales()
    equality = problem.equality_mask()

    def fun(u):
        return float(problem.objective.values(u[None, :])[0]) / f_scale

    def jac(u):
        return problem.objective.gradients(u[None, :])[0] / f_scale

    def cons(u):
        return problem.inequalities(u[None, :])[0] / scales

    def cons_jac(u):
        return problem.inequality_jacobian(u) / scales[:, None]

    return fun, jac, cons, cons_jac, equality


def _on_bounds(u: np.ndarray) -> np.ndarray:
    """``u`` in the coded box, a coordinate within 1e-12 of a bound put on it: a method stops
    there up to rounding, and ``b = -0.9999999999999978`` would read as 3.9e-14 kg for ``b >= 0``."""
    u = np.clip(u, -1.0, 1.0)
    return np.where(np.abs(u) > 1.0 - 1e-12, np.sign(u), u)


@METHODS.register("slsqp")
class SLSQP(Method):
    """SciPy SLSQP; SciPy wants ``c(u) >= 0``, so it gets ``-g``."""

    def run(self, problem, u0, f_scale):
        fun, jac, cons, cons_jac, eq = _scaled_functions(problem, f_scale)
        constraints = []
        if (~eq).any():
            constraints.append({"type": "ineq", "fun": lambda u: -cons(u)[~eq], "jac": lambda u: -cons_jac(u)[~eq]})
        if eq.any():
            constraints.append({"type": "eq", "fun": lambda u: cons(u)[eq], "jac": lambda u: cons_jac(u)[eq]})
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)
            res = optimize.minimize(
                fun, u0, jac=jac, method="SLSQP", bounds=[(-1.0, 1.0)] * problem.dim,
                constraints=constraints, options={"maxiter": self.maxiter, "ftol": self.tol},
            )
        u = _on_bounds(res.x)
        status = 0 if res.success else (1 if res.status == 9 else 3)
        return LocalRun(u, float("nan"), float("nan"), bool(res.success), int(res.nfev), int(res.nit), status, str(res.message))


@METHODS.register("trust-constr")
class TrustConstr(Method):
    """SciPy trust-constr (interior point); constraints as ``g(u) <= 0`` directly."""

    def run(self, problem, u0, f_scale):
        fun, jac, cons, cons_jac, eq = _scaled_functions(problem, f_scale)
        constraints = []
        if problem.constraints:
            lower = np.where(eq, 0.0, -np.inf)
            constraints = [optimize.NonlinearConstraint(cons, lower, 0.0, jac=cons_jac)]
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            res = optimize.minimize(
                fun, np.clip(u0, -1 + 1e-9, 1 - 1e-9), jac=jac, hess=optimize.BFGS(), method="trust-constr",
                bounds=optimize.Bounds(-np.ones(problem.dim), np.ones(problem.dim)), constraints=constraints,
                options={"maxiter": max(self.maxiter, 1000), "gtol": 1e-10, "xtol": 1e-12},
            )
        u = _on_bounds(res.x)
        converged = res.status in (1, 2)
        status = 0 if converged else (1 if res.status == 0 else 3)
        noted = tuple(dict.fromkeys(f"trust-constr: {w.category.__name__}: {w.message}" for w in caught))
        return LocalRun(u, float("nan"), float("nan"), converged, int(res.nfev), int(res.nit), status, str(res.message),
                        noted)


def _starts(problem: Problem, x0, doe_points, n_starts: int, seed: int | None, n_doe: int) -> list[np.ndarray]:
    starts: list[np.ndarray] = []
    if x0 is not None:
        starts.append(np.clip(problem.space.to_coded(x0)[0], -1, 1))
    if doe_points is not None and len(doe_points):
        U = np.clip(problem.space.to_coded(doe_points), -1, 1)
        f = problem.objective.values(U)
        order = np.lexsort((f, problem.relative_violation(U) > FEAS_TOL))  # feasible first, then by objective
        starts += [U[i] for i in order[:n_doe]]
    if n_starts > 0:
        lhs = make_design(problem.space, "lhs", n=max(n_starts, 2), seed=seed, criterion="maximin").coded
        starts += list(lhs[:n_starts])
    if not starts:
        starts.append(np.zeros(problem.dim))
    unique: list[np.ndarray] = []
    for s in starts:
        if all(np.max(np.abs(s - t)) > 1e-9 for t in unique):
            unique.append(s)
    return unique


def minimize(
    problem: Problem,
    method: str = "slsqp",
    *,
    x0=None,
    doe_points=None,
    n_starts: int = 8,
    n_doe_starts: int = 3,
    seed: int | None = 0,
    maxiter: int = 200,
) -> OptResult:
    """Minimise ``problem`` from several starts; return the best feasible local optimum.

    Parameters
    ----------
    problem : Problem
    method : {"slsqp", "trust-constr"}
    x0 : mapping or DataFrame, optional
        A start in natural units (e.g. the neighbour's optimum in a sweep).
    doe_points : DataFrame, optional
        Evaluated design points; the best ``n_doe_starts`` (feasible first) are starts.
    n_starts : int
        Seeded space-filling (maximin LHS) starts.
    seed : int
    maxiter : int
        Iterations per start.

    Notes
    -----
    Factors with discrete ``levels`` are never moved continuously: each start searches the
    lattice of levels, the continuous factors optimised at each (:mod:`~doeflow.optimizers.discrete`).
    Multipliers and the KKT residual are then those of the continuous factors at the
    levels found (NaN when every factor is discrete).
    """
    solver = METHODS.lookup(method, "optimizer.method")(maxiter=maxiter)
    starts = _starts(problem, x0, doe_points, n_starts, seed, n_doe_starts)
    f_start = problem.objective.values(np.vstack(starts))
    f_scale = float(np.max(np.abs(f_start))) if np.all(np.isfinite(f_start)) else 1.0
    f_scale = max(f_scale, problem.objective_scale or 0.0) or 1.0
    scales = problem.constraint_scales()

    def judged(run: LocalRun) -> LocalRun:
        run.fun = float(problem.objective.values(run.u[None, :])[0])
        run.violation = float(problem.relative_violation(run.u[None, :])[0])
        return run

    discrete = discrete_columns(problem.space)
    free = continuous_columns(problem.space)

    def at_levels(u: np.ndarray) -> LocalRun:
        """The continuous factors optimised from ``u``, the discrete ones held at its levels."""
        if not len(free):  # nothing continuous: the point itself
            return judged(LocalRun(np.array(u), float("nan"), float("nan"), True, 1, 0, 0, "every factor is discrete"))
        sub = solver.run(fixed_levels(problem, u), u[free], f_scale)
        full = np.array(u, dtype=float)
        full[free] = sub.u
        sub.u = full
        return judged(sub)

    runs: list[LocalRun] = []
    solved: dict = {}  # the best run at each combination of levels, shared by the starts
    for u0 in starts:
        if discrete:
            runs.append(level_search(u0, at_levels, problem.space, FEAS_TOL, solved))
        else:
            runs.append(judged(solver.run(problem, u0, f_scale)))
    feasible = [r for r in runs if r.violation <= FEAS_TOL and math.isfinite(r.fun)]
    nfev = sum(r.nfev for r in runs)
    nit = sum(r.nit for r in runs)
    if feasible:
        converged = [r for r in feasible if r.converged] or feasible
        best = min(converged, key=lambda r: r.fun)
        success = best.converged
        status = best.status if not success else 0
        message = STATUS[status] if success else f"{STATUS[status]} ({best.message})"
    else:
        best = min(runs, key=lambda r: r.violation)
        success, status = False, 2
        v = problem.violations(best.u[None, :])[0]
        names = problem.inequality_names()
        worst = int(np.argmax(v / scales))
        row = 0
        for c in problem.constraints:  # the response value behind the worst row
            for _, sign, bound in c.parts():
                if row == worst:
                    value = float(c.response.values(best.u[None, :])[0])
                    worst_bound = bound
                row += 1
        message = (
            f"infeasible: no start reached a feasible point; most violated: {names[worst]} "
            f"(value {value:.6g}, bound {worst_bound:.6g}, scale {scales[worst]:.3g}: "
            f"{100 * v[worst] / scales[worst]:.2g} % of the scale outside)"
        )
    g_best = problem.inequalities(best.u[None, :])[0]
    names = problem.inequality_names()
    if not discrete:
        multipliers, active, residual = kkt(problem, best.u, f_scale)
    elif len(free):  # stationarity along the continuous factors: the levels are held
        multipliers, active, residual = kkt(fixed_levels(problem, best.u), best.u[free], f_scale)
    else:
        multipliers, active, residual = {}, (), float("nan")
    if feasible and status == 1 and residual <= KKT_TOL:
        # SLSQP's own test also asks every equality (and active bound) to hold to its ftol,
        # 1e-12, which a GP's rounding may never allow: every start then ends at the
        # iteration limit on the same point.  A feasible point whose first-order conditions
        # hold, checked here independently, is the optimum they converged to.
        success, status = True, 0
        message = (f"{STATUS[0]} (first-order conditions hold to {residual:.1e}; {method} itself stopped at its "
                   "iteration limit)")
    spread = _spread(runs, len(starts))
    return OptResult(
        x={k: float(v) for k, v in problem.space.to_natural(best.u[None, :]).iloc[0].items()},
        fun=best.fun,
        success=success,
        status=status,
        message=message,
        nfev=nfev,
        nit=nit,
        max_constraint_violation=float(np.max(problem.violations(best.u[None, :])[0])) if g_best.size else 0.0,
        multipliers=multipliers,
        active_constraints=active,
        kkt_residual=residual,
        x_coded=tuple(float(v) for v in best.u),
        constraint_values={n: float(v) for n, v in zip(names, g_best)},
        method=method,
        spread=spread,
        extra={"warnings": list(dict.fromkeys(w for r in runs for w in r.warnings))} if any(r.warnings for r in runs)
        else {},
    )


def _spread(runs: list[LocalRun], n_starts: int) -> StartSpread:
    good = [r for r in runs if r.violation <= FEAS_TOL and math.isfinite(r.fun)]
    converged = [r for r in runs if r.converged]
    distinct: list[np.ndarray] = []
    for r in good:
        if all(np.max(np.abs(r.u - v)) > 1e-3 for v in distinct):
            distinct.append(r.u)
    distance = 0.0
    for i in range(len(distinct)):
        for j in range(i + 1, len(distinct)):
            distance = max(distance, float(np.linalg.norm(distinct[i] - distinct[j])))
    funs = [r.fun for r in good]
    return StartSpread(
        n_starts=n_starts,
        n_converged=len(converged),
        n_feasible=len(good),
        n_distinct=len(distinct),
        fun_best=min(funs) if funs else float("nan"),
        fun_worst=max(funs) if funs else float("nan"),
        max_distance=distance,
    )
