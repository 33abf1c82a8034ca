"""Global certificates for polynomial surrogate problems (cvxpy).

SLSQP finds local optima.  For problems whose objective and constraints are polynomials
in the coded variables ``u`` in ``[-1, 1]^d`` this module says how far from the global
optimum a local one can be:

* **Convex quadratic problems** (PSD objective Hessian, convex constraint rows): solved
  exactly as a QP/QCQP; the report carries the optimum and its duality gap, computed from
  the returned multipliers by minimising the Lagrangian in closed form.
* **Non-convex quadratic problems** (e.g. a two-sided ``doe-range`` constraint): the Shor
  semidefinite relaxation over the box and every quadratic constraint, strengthened with
  the RLT products of the box bounds ``(1 +/- u_i)(1 +/- u_j) >= 0``.  Its optimum is a
  global lower bound; the certified gap of a local optimum is
  ``(f_local - lower_bound) / |f_local|``.
* **Higher degrees** (the source's 21-term quartic form): the Lasserre moment relaxation
  of order ``ceil(degree / 2)`` (order 2 for quartics) with the box as localising
  constraints ``1 - u_i^2 >= 0`` and the same RLT cuts.  This is a valid lower bound
  (the order-1 case is exactly Shor's relaxation), documented as such.

No constraint is dropped to make a problem convex; a solver failure is reported as such,
never as a certificate.

**Scaling.** The variables are already coded (``u`` in ``[-1, 1]``); the objective is
normalised to ``(f - f(0)) / s`` with ``s`` the sum of its non-constant coefficients' sizes
(a bound on its variation over the box, so it cannot vanish for a non-constant objective),
and each constraint row by the sum of its coefficients' sizes.  Interior-point solvers then
work on numbers of order one, where their tolerances mean what they say.  The bound holds
to ``tolerance = s * eps * (1 + |bound~|)`` in the objective's units, with ``eps`` the
solver's (``CLARABEL`` 1e-7, ``SCS`` 1e-4, ten times more for an inaccurate solution).
The verdict compares the local value ``f_local`` with the bound ``L``:

* ``certified``: ``L >= f_local - tolerance``: the local optimum is global within the tolerance;
* ``gap``: ``L < f_local - tolerance``: a valid bound; the local optimum is within ``gap``;
* ``failed``: ``L > f_local + tolerance``: a bound above a value that is attained cannot be
  right (a solver or scaling failure), reported as a failed certificate.

``gap = (f_local - L) / s`` is reported unclamped (negative when the bound lies above).
"""

from __future__ import annotations

import itertools
import math
import warnings
from dataclasses import asdict, dataclass, replace
from typing import Any

import numpy as np

from doeflow.optimizers.discrete import discrete_columns
from doeflow.optimizers.polynomial import Polynomial
from doeflow.optimizers.problem import Problem
from doeflow.optimizers.result import OptResult

__all__ = ["Certificate", "certify", "moment_relaxation"]


@dataclass(frozen=True)
class Certificate:
    """What is known about the global optimum of a problem."""

    applies: bool
    method: str  # "convex", "shor", "moment-<order>" or "none"
    status: str
    message: str
    lower_bound: float | None = None
    upper_bound: float | None = None  # the local optimum being certified
    gap: float | None = None  # (upper - lower) / scale, unclamped
    duality_gap: float | None = None  # convex problems
    x: dict[str, float] | None = None  # convex optimum, or the relaxation's point when exact
    fun: float | None = None
    exact: bool | None = None  # relaxation rank one: the bound is attained
    solver: str | None = None
    tolerance: float | None = None  # the accuracy the bound holds to (objective units)
    scale: float | None = None  # the objective's normalisation s (gap = (upper - lower) / s)
    verdict: str | None = None  # "certified", "gap" or "failed" (None without a local optimum)
    model: str | None = None  # which surrogates were certified (set by the caller)

    @property
    def certified(self) -> bool:
        return self.verdict == "certified"

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


def _rows(problem: Problem) -> list[tuple[str, Polynomial, bool]] | str:
    """Constraint rows ``g(u) <= 0`` (or ``== 0``) as polynomials, or why not."""
    rows = []
    for c in problem.constraints:
        poly = c.response.polynomial()
        if poly is None:
            return c.response.name
        for name, sign, bound in c.parts():
            rows.append((name, poly.scale(sign, -sign * bound), c.is_equality))
    return rows


def _solve(prob, solver: str | None):
    import cvxpy as cp

    order = [solver] if solver else ["CLARABEL", "SCS"]
    last = None
    for name in order:
        if name not in cp.installed_solvers():
            continue
        try:
            with warnings.catch_warnings():
                # "Solution may be inaccurate" is the status optimal_inaccurate, which the
                # certificate reports (with a ten times looser tolerance); not console noise.
                warnings.filterwarnings("ignore", message="Solution may be inaccurate")
                prob.solve(solver=name)
        except cp.error.SolverError as exc:
            last = exc
            continue
        if prob.status in ("optimal", "optimal_inaccurate"):
            return name
        last = prob.status
    return f"failed ({last})"


_SOLVER_EPS = {"CLARABEL": 1e-7, "SCS": 1e-4}


def _size(poly: Polynomial, constant: bool = True) -> float:
    return float(sum(abs(c) for k, c in poly.terms.items() if constant or any(k)))


def certify(problem: Problem, local: OptResult | None = None, solver: str | None = None) -> Certificate:
    """A global bound for ``problem``; with ``local``, the verdict on that optimum.

    The relaxations are solved on the normalised problem (see the module docstring) and
    every number is reported in the objective's own units.
    """
    objective = problem.objective.polynomial()
    if objective is None:
        return Certificate(False, "none", "not-applicable",
                           f"the objective {problem.objective.name!r} is not a polynomial surrogate")
    rows = _rows(problem)
    if isinstance(rows, str):
        return Certificate(False, "none", "not-applicable", f"the constraint on {rows!r} is not a polynomial surrogate")
    degree = max([objective.degree] + [p.degree for _, p, _ in rows])
    upper = local.fun if local is not None and local.success else None
    zero = (0,) * objective.n_vars
    offset = float(objective.terms.get(zero, 0.0))
    scale = _size(objective, constant=False) or 1.0  # a constant objective: any scale will do
    normalised = objective.scale(1.0 / scale, -offset / scale)
    rows_n = [(name, poly.scale(1.0 / (_size(poly) or 1.0)), equality) for name, poly, equality in rows]
    upper_n = None if upper is None else (upper - offset) / scale
    if degree <= 2 and _convex(normalised, rows_n):
        raw = _convex_certificate(problem, normalised, rows_n, upper_n, solver)
    else:
        raw = moment_relaxation(problem, normalised, rows_n, max(1, math.ceil(degree / 2)), upper_n, solver)
    certificate = _in_objective_units(raw, offset, scale, upper)
    discrete = [problem.space.factors[j].name for j in discrete_columns(problem.space)]
    if discrete and certificate.lower_bound is not None:
        # The relaxation lets every factor vary continuously: its bound still holds for the
        # levels, so a certificate stands, but a gap may be the levels' and not the optimiser's.
        certificate = replace(certificate, message=certificate.message + (
            f"; the bound is of the relaxation in which the discrete factors ({', '.join(discrete)}) vary between their levels"))
    return certificate


def _in_objective_units(raw: Certificate, offset: float, scale: float, upper: float | None) -> Certificate:
    """The normalised certificate back in the objective's units, with its tolerance and verdict."""
    if raw.lower_bound is None:
        return Certificate(**{**raw.__dict__, "scale": scale, "upper_bound": upper})
    lower = offset + scale * raw.lower_bound
    eps = _SOLVER_EPS.get(str(raw.solver), 1e-6) * (10.0 if raw.status == "optimal_inaccurate" else 1.0)
    tolerance = scale * eps * (1.0 + abs(raw.lower_bound))
    fun = None if raw.fun is None else offset + scale * raw.fun
    duality = None if raw.duality_gap is None else scale * raw.duality_gap
    what = {"convex": "convex problem solved exactly", "shor": "Shor relaxation (with RLT box cuts)"}.get(
        raw.method, f"order-{raw.method.removeprefix('moment-')} moment relaxation")
    message = f"{what}: global lower bound {lower:.8g} (holds to {tolerance:.2g})"
    if duality is not None:
        message += f", duality gap {duality:.2g}"
    gap = verdict = None
    if upper is not None:
        gap = (upper - lower) / scale
        if lower > upper + tolerance:
            verdict = "failed"
            message += (f"; FAILED: the bound lies {lower - upper:.2g} above the local optimum {upper:.8g}, "
                        f"beyond its tolerance (a solver or scaling failure, not a certificate)")
        elif lower >= upper - tolerance:
            verdict = "certified"
            message += f"; the local optimum {upper:.8g} is certified global within the tolerance"
        else:
            verdict = "gap"
            message += f"; the local optimum {upper:.8g} is within {upper - lower:.3g} ({100 * gap:.3g} % of the objective's scale {scale:.3g}) of the global one"
    if raw.exact:
        message += "; the relaxation is exact (rank one)"
    if raw.status == "optimal_inaccurate":
        message += "; solver reported limited accuracy"
    return Certificate(raw.applies, raw.method, raw.status, message, lower_bound=lower, upper_bound=upper, gap=gap,
                       duality_gap=duality, x=raw.x, fun=fun, exact=raw.exact, solver=raw.solver,
                       tolerance=tolerance, scale=scale, verdict=verdict)


def _min_eig(H: np.ndarray) -> float:
    return float(np.min(np.linalg.eigvalsh(0.5 * (H + H.T)))) if H.size else 0.0


def _convex(objective: Polynomial, rows) -> bool:
    _, _, H = objective.quadratic_parts()
    scale = max(1.0, float(np.max(np.abs(H)))) if H.size else 1.0
    if _min_eig(H) < -1e-9 * scale:
        return False
    for _, poly, equality in rows:
        _, _, Hg = poly.quadratic_parts()
        s = max(1.0, float(np.max(np.abs(Hg)))) if Hg.size else 1.0
        if equality and np.max(np.abs(Hg), initial=0.0) > 1e-12 * s:
            return False  # a non-affine equality is never convex
        if not equality and _min_eig(Hg) < -1e-9 * s:
            return False
    return True


def _psd_part(H: np.ndarray) -> np.ndarray:
    w, V = np.linalg.eigh(0.5 * (H + H.T))
    return (V * np.maximum(w, 0.0)) @ V.T


def _convex_certificate(problem, objective, rows, upper, solver) -> Certificate:
    import cvxpy as cp

    d = problem.dim
    c0, g0, H0 = objective.quadratic_parts()
    u = cp.Variable(d)
    expr = c0 + g0 @ u + 0.5 * cp.quad_form(u, cp.psd_wrap(_psd_part(H0)))
    constraints, parts = [], []
    for name, poly, equality in rows:
        c, g, H = poly.quadratic_parts()
        if equality:
            # _convex let it through as affine: its quadratic part is rounding (a fitted
            # quadratic of a linear response), and cvxpy refuses any quad_form in an equality.
            H = np.zeros_like(H)
        row = c + g @ u + (0.5 * cp.quad_form(u, cp.psd_wrap(_psd_part(H))) if np.any(H) else 0)
        constraints.append(row == 0 if equality else row <= 0)
        parts.append((c, g, H))
    box_hi, box_lo = u <= 1, u >= -1
    prob = cp.Problem(cp.Minimize(expr), constraints + [box_hi, box_lo])
    used = _solve(prob, solver)
    if prob.status not in ("optimal", "optimal_inaccurate"):
        return Certificate(True, "convex", "solver-failed", f"the convex problem was not solved: {used}", solver=used)
    u_star = np.clip(np.asarray(u.value, dtype=float), -1, 1)
    primal = float(objective(u_star[None, :])[0])
    # Dual bound: minimise the Lagrangian over all u (closed form for a convex quadratic).
    lam = [float(np.atleast_1d(con.dual_value)[0]) if con.dual_value is not None else 0.0 for con in constraints]
    mu_hi = np.asarray(box_hi.dual_value, dtype=float)
    mu_lo = np.asarray(box_lo.dual_value, dtype=float)
    cL, gL, HL = c0, g0.copy(), H0.copy()
    for (c, g, H), value in zip(parts, lam):
        cL, gL, HL = cL + value * c, gL + value * g, HL + value * H
    gL = gL + mu_hi - mu_lo
    cL = cL - np.sum(mu_hi) - np.sum(mu_lo)
    v, *_ = np.linalg.lstsq(HL, -gL, rcond=None)
    if np.max(np.abs(HL @ v + gL)) > 1e-6 * max(1.0, np.max(np.abs(gL))):
        dual = -math.inf  # the Lagrangian is unbounded below along a null direction of H
    else:
        dual = float(cL + gL @ v + 0.5 * v @ HL @ v)
    gap_dual = primal - dual
    x = {k: float(val) for k, val in problem.space.to_natural(u_star[None, :]).iloc[0].items()}
    gap = None if upper is None else (upper - dual) / max(abs(upper), 1e-300)
    message = (
        f"convex problem solved exactly: optimum {primal:.6g}, duality gap {gap_dual:.2g}"
        + ("" if upper is None else f"; the local optimum {upper:.6g} is within {max(gap, 0.0):.2g} (relative)")
    )
    return Certificate(True, "convex", prob.status, message, lower_bound=dual, upper_bound=upper, gap=gap,
                       duality_gap=gap_dual, x=x, fun=primal, exact=True, solver=used)


def _monomials(d: int, degree: int) -> list[tuple[int, ...]]:
    out = []
    for total in range(degree + 1):
        for combo in itertools.combinations_with_replacement(range(d), total):
            e = [0] * d
            for i in combo:
                e[i] += 1
            out.append(tuple(e))
    return out


def _add(a, b):
    return tuple(x + y for x, y in zip(a, b))


def moment_relaxation(problem: Problem, objective: Polynomial, rows, order: int,
                      upper: float | None = None, solver: str | None = None) -> Certificate:
    """Lasserre relaxation of the given order (order 1 with RLT cuts is Shor's)."""
    import cvxpy as cp

    d = problem.dim
    moments = _monomials(d, 2 * order)
    index = {m: i for i, m in enumerate(moments)}
    y = cp.Variable(len(moments))
    zero = (0,) * d
    constraints = [y[index[zero]] == 1]

    def coefficients(poly: Polynomial | None, shift=zero) -> np.ndarray:
        """Row vector a with a @ y = L_y(poly * u^shift) (poly None: the monomial itself)."""
        a = np.zeros(len(moments))
        if poly is None:
            a[index[shift]] = 1.0
            return a
        for k, c in poly.terms.items():
            if c != 0.0:
                a[index[_add(k, shift)]] += c
        return a

    # The scalar rows (a @ y >= 0, a @ y == 0) are stacked into two constraints: cvxpy
    # compiles per constraint object, and fifty one-row ones cost a third of a quartic
    # certificate's time (the same bound to the last digit).
    at_least_zero: list[np.ndarray] = []
    equal_zero: list[np.ndarray] = []

    def matrix(poly: Polynomial | None, basis):
        """The localising (or, for ``None``, moment) matrix: vec = A @ y, A built in numpy."""
        n = len(basis)
        A = np.array([coefficients(poly, _add(basis[i], basis[j])) for i in range(n) for j in range(n)])
        return cp.reshape(A @ y, (n, n), order="C")

    basis = _monomials(d, order)
    M = matrix(None, basis)
    constraints.append(0.5 * (M + M.T) >> 0)
    # The box as localising constraints 1 - u_i^2 >= 0.
    for i in range(d):
        e = [0] * d
        e[i] = 2
        box = Polynomial(d, {zero: 1.0, tuple(e): -1.0})
        lower_basis = _monomials(d, order - 1)
        if len(lower_basis) == 1:
            at_least_zero.append(coefficients(box))
        else:
            L = matrix(box, lower_basis)
            constraints.append(0.5 * (L + L.T) >> 0)
    # RLT: products of bound factors are non-negative on the box.
    for i, j in itertools.combinations_with_replacement(range(d), 2):
        for si, sj in itertools.product((1.0, -1.0), repeat=2):
            terms: dict[tuple[int, ...], float] = {zero: 1.0}
            ei = tuple(1 if k == i else 0 for k in range(d))
            ej = tuple(1 if k == j else 0 for k in range(d))
            terms[ei] = terms.get(ei, 0.0) - si
            terms[ej] = terms.get(ej, 0.0) - sj
            eij = _add(ei, ej)
            terms[eij] = terms.get(eij, 0.0) + si * sj
            at_least_zero.append(coefficients(Polynomial(d, terms)))
    # Problem constraints g <= 0 (or == 0), localised as far as the order allows.
    for _, poly, equality in rows:
        r = order - math.ceil(poly.degree / 2)
        neg = poly.scale(-1.0)
        if r <= 0:
            (equal_zero if equality else at_least_zero).append(coefficients(poly if equality else neg))
        elif equality:
            equal_zero += [coefficients(poly, shift) for shift in _monomials(d, 2 * r)]
        else:
            L = matrix(neg, _monomials(d, r))
            constraints.append(0.5 * (L + L.T) >> 0)
    if at_least_zero:
        constraints.append(np.array(at_least_zero) @ y >= 0)
    if equal_zero:
        constraints.append(np.array(equal_zero) @ y == 0)
    prob = cp.Problem(cp.Minimize(coefficients(objective) @ y), constraints)
    used = _solve(prob, solver)
    method = "shor" if order == 1 else f"moment-{order}"
    if prob.status not in ("optimal", "optimal_inaccurate"):
        return Certificate(True, method, "solver-failed", f"the relaxation was not solved: {used}", solver=used)
    bound = float(prob.value)
    first = np.array([float(y.value[index[tuple(1 if k == i else 0 for k in range(d))]]) for i in range(d)])
    Mv = np.array([[float(y.value[index[_add(a, b)]]) for b in basis] for a in basis])
    eig = np.linalg.eigvalsh(0.5 * (Mv + Mv.T))
    exact = bool(eig[-2] <= 1e-6 * max(eig[-1], 1.0)) if len(eig) > 1 else True
    x = None
    if exact:
        u_star = np.clip(first, -1, 1)
        x = {k: float(v) for k, v in problem.space.to_natural(u_star[None, :]).iloc[0].items()}
    gap = None if upper is None else (upper - bound) / max(abs(upper), 1e-300)
    what = "Shor relaxation (with RLT box cuts)" if order == 1 else f"order-{order} moment relaxation"
    message = f"{what}: global lower bound {bound:.6g}"
    if gap is not None:
        message += f"; the local optimum {upper:.6g} is within {max(gap, 0.0):.3g} (relative) of the global one"
    if exact:
        message += "; the relaxation is exact (rank one)"
    if prob.status == "optimal_inaccurate":
        message += "; solver reported limited accuracy"
    return Certificate(True, method, prob.status, message, lower_bound=bound, upper_bound=upper, gap=gap,
                       x=x, fun=bound if exact else None, exact=exact, solver=used)
