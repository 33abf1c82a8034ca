"""Optimisation problems over a design space.

Everything inside the optimisers works in the space's coded units ``u`` in ``[-1, 1]``
(well scaled whatever the factors' magnitudes); results come back in natural units.

A *response* is a scalar function of ``u`` evaluated for a batch of points, with a
gradient: a fitted surrogate (analytic gradients), a plain function, the simulator itself
through a batched evaluator (finite differences, all perturbed points in one batch), or a
weighted sum.  Polynomial responses also expose their exact polynomial, which the global
certificates use.

Constraints follow one sign convention: each bound becomes ``g(u) <= 0`` with its own
name and multiplier (``lower - r(u) <= 0``, ``r(u) - upper <= 0``); the SciPy adapters
convert at the boundary.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Callable, Sequence

import numpy as np
import pandas as pd

from doeflow.doe.space import DesignSpace
from doeflow.errors import ConfigError, SimulationError
from doeflow.optimizers.polynomial import Polynomial

__all__ = [
    "Response",
    "FunctionResponse",
    "SurrogateResponse",
    "EvaluatorResponse",
    "BatchEvaluator",
    "WeightedResponse",
    "Constraint",
    "Problem",
]


class Response:
    """A scalar response ``r(u)``; subclasses implement :meth:`values` and :meth:`gradients`."""

    name: str

    def values(self, U: np.ndarray) -> np.ndarray:
        raise NotImplementedError

    def gradients(self, U: np.ndarray) -> np.ndarray:
        raise NotImplementedError

    def gradients_along(self, U: np.ndarray, columns: np.ndarray) -> np.ndarray:
        """The gradient's ``columns`` only, shape ``(n, len(columns))`` (finite differences
        then cost only those evaluations)."""
        return self.gradients(U)[:, columns]

    def polynomial(self) -> Polynomial | None:
        """The exact polynomial in coded units, if the response is one."""
        return None


@dataclass
class FunctionResponse(Response):
    """A response given by callables on coded points ``(n, d) -> (n,)`` and ``-> (n, d)``.

    Without ``grad`` the gradient is a central finite difference.
    """

    name: str
    fun: Callable[[np.ndarray], np.ndarray]
    grad: Callable[[np.ndarray], np.ndarray] | None = None
    poly: Polynomial | None = None
    step: float = 1e-6

    def values(self, U):
        return np.asarray(self.fun(np.atleast_2d(U)), dtype=float).reshape(-1)

    def gradients(self, U):
        U = np.atleast_2d(U)
        if self.grad is not None:
            return np.asarray(self.grad(U), dtype=float).reshape(U.shape)
        return _central_difference(self.values, U, self.step)

    def gradients_along(self, U, columns):
        U = np.atleast_2d(U)
        if self.grad is not None:
            return self.gradients(U)[:, columns]
        return _central_difference(self.values, U, self.step, columns)

    def polynomial(self):
        return self.poly


def _central_difference(values: Callable[[np.ndarray], np.ndarray], U: np.ndarray, step: float,
                        columns: Sequence[int] | None = None) -> np.ndarray:
    """Gradients by finite differences in one batch of evaluations, respecting the box.

    Central differences where ``u +/- step`` stays within ``[-1, 1]``; at a bound the
    second-order one-sided formula ``(-3 f(u) + 4 f(u + h) - f(u + 2h)) / 2h`` into the box
    (a central difference there would evaluate a clipped point and halve the slope).
    """
    n, d = U.shape
    columns = range(d) if columns is None else [int(j) for j in columns]
    points, plan = [], []
    for i in range(n):
        for j in columns:
            e = np.zeros(d)
            e[j] = step
            u = U[i]
            if u[j] + step <= 1.0 and u[j] - step >= -1.0:
                plan.append(((1.0, -1.0), 2 * step))
                points += [u + e, u - e]
            else:
                direction = -1.0 if u[j] + step > 1.0 else 1.0
                plan.append(((-3.0, 4.0, -1.0), 2 * step * direction))
                points += [u, u + direction * e, u + 2 * direction * e]
    if not plan:
        return np.zeros((n, len(columns)))
    f = values(np.array(points))
    grad = np.empty(len(plan))
    k = 0
    for index, (weights, denominator) in enumerate(plan):
        grad[index] = sum(w * f[k + m] for m, w in enumerate(weights)) / denominator
        k += len(weights)
    return grad.reshape(n, len(columns))


@dataclass
class SurrogateResponse(Response):
    """A fitted surrogate (``predict``, ``predict_gradient`` in natural units).

    A polynomial surrogate is evaluated through its exact polynomial in the space's coded
    units (the same numbers without a DataFrame and input validation per call, which is
    what an optimiser's thousands of small calls cost).
    """

    name: str
    estimator: object
    space: DesignSpace
    _poly: Polynomial | None = field(default=None, init=False, repr=False)
    _checked: bool = field(default=False, init=False, repr=False)

    def _fast(self) -> Polynomial | None:
        if not self._checked:
            self._poly = self.polynomial()
            self._checked = True
        return self._poly

    def _natural(self, U):
        return self.space.to_natural(np.atleast_2d(U))

    def values(self, U):
        poly = self._fast()
        if poly is not None:
            return poly(U)
        fast = getattr(self.estimator, "predict_array", None)
        if fast is not None:  # no DataFrame and no input validation per call
            return np.asarray(fast(self.space.to_natural_array(U)), dtype=float)
        return np.asarray(self.estimator.predict(self._natural(U)), dtype=float)

    def gradients(self, U):
        poly = self._fast()
        if poly is not None:
            return poly.gradient(U)
        fast = getattr(self.estimator, "predict_gradient_array", None)
        if fast is not None:
            return np.asarray(fast(self.space.to_natural_array(U))) * self.space.half_ranges
        return np.asarray(self.estimator.predict_gradient(self._natural(U))) * self.space.half_ranges

    def polynomial(self):
        # The plug-in protocol: a surrogate that can state itself as a polynomial
        # (doeflow.surrogates.Surrogate.as_polynomial) is evaluated and certified exactly.
        as_polynomial = getattr(self.estimator, "as_polynomial", None)
        form = as_polynomial() if callable(as_polynomial) else None
        if form is None:
            return None
        # The surrogate's own coding s = (x - c_s) / h_s; ours x = c + h u.
        poly = Polynomial.from_arrays(form.powers, form.coefficients)
        shift = (self.space.centers - form.center) / form.half_range
        gain = self.space.half_ranges / form.half_range
        return poly.substitute_affine(shift, gain)


class BatchEvaluator:
    """Evaluates a simulator on batches of coded points, caching and counting calls.

    Parameters
    ----------
    evaluate : callable
        ``DataFrame (natural units, factor columns) -> DataFrame (metrics)``.
    space : DesignSpace
    """

    def __init__(self, evaluate: Callable[[pd.DataFrame], pd.DataFrame], space: DesignSpace) -> None:
        self.evaluate = evaluate
        self.space = space
        self.cache: dict[tuple, dict[str, float]] = {}
        self.n_simulations = 0
        self.n_batches = 0

    def metrics(self, U: np.ndarray) -> list[dict[str, float]]:
        U = np.clip(np.atleast_2d(U), -1.0, 1.0)
        keys = [tuple(np.round(u, 12)) for u in U]
        missing = [i for i, k in enumerate(keys) if k not in self.cache]
        unique: dict[tuple, int] = {}
        for i in missing:
            unique.setdefault(keys[i], i)
        if unique:
            rows = [U[i] for i in unique.values()]
            frame = self.evaluate(self.space.to_natural(np.array(rows)))
            self.n_simulations += len(rows)
            self.n_batches += 1
            names = [str(c) for c in frame.columns]
            for key, row in zip(unique, frame.to_numpy(dtype=float).tolist()):
                self.cache[key] = dict(zip(names, row))
        return [self.cache[k] for k in keys]

    def response(self, metric: str, step: float = 1e-5) -> EvaluatorResponse:
        return EvaluatorResponse(metric, self, step)


@dataclass
class EvaluatorResponse(Response):
    """One metric of a :class:`BatchEvaluator`; gradients by central differences in one batch."""

    name: str
    evaluator: BatchEvaluator
    step: float = 1e-5

    def values(self, U):
        return np.array([m[self.name] for m in self.evaluator.metrics(U)])

    def gradients(self, U):
        return _central_difference(self.values, np.atleast_2d(U), self.step)

    def gradients_along(self, U, columns):
        return _central_difference(self.values, np.atleast_2d(U), self.step, columns)


@dataclass
class WeightedResponse(Response):
    """``sum_i w_i (r_i(u) - offset_i) / scale_i``: the normalised weighted sum of a sweep."""

    name: str
    parts: tuple[tuple[float, Response, float, float], ...]

    def values(self, U):
        return sum(w * (r.values(U) - off) / sc for w, r, off, sc in self.parts)

    def gradients(self, U):
        return sum(w * r.gradients(U) / sc for w, r, off, sc in self.parts)

    def polynomial(self):
        out = None
        for w, r, off, sc in self.parts:
            p = r.polynomial()
            if p is None:
                return None
            term = p.scale(w / sc, -w * off / sc)
            out = term if out is None else out + term
        return out


@dataclass(frozen=True)
class Constraint:
    """``lower <= response(u) <= upper`` (either side may be None)."""

    response: Response
    lower: float | None = None
    upper: float | None = None

    def __post_init__(self) -> None:
        if self.lower is None and self.upper is None:
            raise ConfigError(f"constraint on {self.response.name}: give a lower or an upper bound")
        for side in ("lower", "upper"):
            value = getattr(self, side)
            if value is not None and not math.isfinite(value):
                raise ConfigError(f"constraint on {self.response.name}: {side} bound must be finite")
        if self.lower is not None and self.upper is not None and not self.lower <= self.upper:
            raise ConfigError(
                f"constraint on {self.response.name}: empty range, lower {self.lower:g} > upper {self.upper:g}"
            )

    @property
    def is_equality(self) -> bool:
        return self.lower is not None and self.lower == self.upper

    def parts(self) -> list[tuple[str, float, float]]:
        """``(name, sign, bound)`` of each row ``sign * (r - bound) <= 0`` (``== 0`` for an equality)."""
        if self.is_equality:
            return [(f"{self.response.name} == {self.lower:.6g}", 1.0, self.lower)]
        out = []
        if self.lower is not None:
            out.append((f"{self.response.name} >= {self.lower:.6g}", -1.0, self.lower))
        if self.upper is not None:
            out.append((f"{self.response.name} <= {self.upper:.6g}", 1.0, self.upper))
        return out


@dataclass
class Problem:
    """Minimise ``objective`` over ``space`` subject to ``constraints``.

    ``objective_scale`` is a size of the objective that cannot vanish (its range over the
    runs): the floor of the optimisers' normalisation, which is otherwise the largest
    ``|f|`` at the starts and vanishes where every start sits at a zero of ``f`` (an
    optimum of value 0: SLSQP on ``f / 1e-31`` fails).
    """

    space: DesignSpace
    objective: Response
    constraints: Sequence[Constraint] = field(default_factory=tuple)
    name: str = ""
    objective_scale: float | None = None
    _scales: np.ndarray | None = field(default=None, init=False, repr=False, compare=False)

    @property
    def dim(self) -> int:
        return self.space.dim

    def inequality_names(self) -> list[str]:
        return [name for c in self.constraints for name, _, _ in c.parts()]

    def equality_mask(self) -> np.ndarray:
        """Which rows of :meth:`inequalities` are equalities (``g == 0``)."""
        return np.array([c.is_equality for c in self.constraints for _ in c.parts()], dtype=bool)

    def violations(self, U: np.ndarray) -> np.ndarray:
        """Constraint violation of each row, ``max(g, 0)`` (``|g|`` for equalities)."""
        g = self.inequalities(U)
        return np.where(self.equality_mask()[None, :], np.abs(g), np.maximum(g, 0.0))

    def relative_violation(self, U: np.ndarray) -> np.ndarray:
        """Each point's largest violation relative to its row's scale (:meth:`constraint_scales`),
        shape ``(n,)``; 0 without constraints.  A point is feasible where it is ``<= FEAS_TOL``."""
        v = self.violations(U)
        return np.max(v / self.constraint_scales(), axis=1) if v.shape[1] else np.zeros(len(v))

    def inequalities(self, U: np.ndarray) -> np.ndarray:
        """All constraint rows ``g(u)`` (``<= 0``, or ``== 0`` for equalities), shape ``(n, rows)``."""
        U = np.atleast_2d(U)
        cols = []
        for c in self.constraints:
            r = c.response.values(U)
            for _, sign, bound in c.parts():
                cols.append(sign * (r - bound))
        return np.column_stack(cols) if cols else np.zeros((U.shape[0], 0))

    def inequality_jacobian(self, u: np.ndarray) -> np.ndarray:
        """``dg/du`` at one point, shape ``(n_inequalities, d)``."""
        rows = []
        for c in self.constraints:
            grad = c.response.gradients(np.atleast_2d(u))[0]
            for _, sign, _ in c.parts():
                rows.append(sign * grad)
        return np.vstack(rows) if rows else np.zeros((0, self.dim))

    def constraint_scales(self, skip_failed: bool = False) -> np.ndarray:
        """Typical size of each constraint row, to judge violations and activity relatively.

        The larger of ``|bound|`` and the response's magnitude at the centre and the axis
        points of the space (probed once, then cached), so a bound of zero still has a
        meaningful scale.  On a simulator a probe point may fail
        (:class:`~doeflow.errors.SimulationError`, raised); with ``skip_failed`` it is left out.
        """
        if self._scales is None:
            d = self.dim
            probe = np.vstack([np.zeros(d), np.eye(d), -np.eye(d)])
            scales = []
            for c in self.constraints:
                magnitude = _magnitude(c.response, probe, skip_failed) if c.response is not None else 0.0
                for _, _, bound in c.parts():
                    scale = max(abs(bound), magnitude)
                    scales.append(scale if scale > 0 else 1.0)
            self._scales = np.asarray(scales)
        return self._scales

    def with_objective(self, objective: Response, name: str = "", objective_scale: float | None = None) -> Problem:
        """The same space and constraints (and their scales) with another objective (of size
        ``objective_scale``)."""
        problem = Problem(self.space, objective, tuple(self.constraints), name or self.name, objective_scale)
        problem._scales = self._scales
        return problem


def _magnitude(response: Response, probe: np.ndarray, skip_failed: bool) -> float:
    """The largest ``|value|`` of ``response`` at the probe points: in one batch, or, when a
    simulation in it failed and ``skip_failed``, point by point without the failed ones."""
    try:
        return float(np.max(np.abs(response.values(probe))))
    except SimulationError:
        if not skip_failed:
            raise
    values = []
    for u in probe:
        try:
            values.append(abs(float(response.values(u[None, :])[0])))
        except SimulationError:
            continue
    return max(values, default=0.0)
