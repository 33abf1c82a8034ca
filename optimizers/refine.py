"""Confirmation, sequential refinement and direct optimisation on the simulator.

These work with callables, not with a simulator type: ``simulate(points) -> metrics``
(natural units in, one row of metrics per point out), ``fit(X, Y) -> models`` and
``problem_for(models) -> Problem``.  The pipeline supplies them.

* :func:`confirm`: re-simulate an optimum and compare with the prediction.
* :func:`refine`: the sequential RSM / trust-region loop.  While the confirmation error
  of the objective or a constraint response exceeds the tolerance, add the confirmed
  point and a few space-filling points in a box around it, refit locally, re-optimise.
  The refit is a moving least-squares one: iteration ``k`` weights each point by
  ``exp(-d^2 / 2 r_k^2)`` (``d`` its coded distance to the trust centre, floor ``1e-3`` so
  every term stays estimable), which is what makes a polynomial accurate where it matters.
  The trust radius ``r_k`` follows the ratio of actual to predicted improvement of the
  objective, ``rho = (f(c) - f(x)) / (m(c) - m(x))`` between the centre ``c`` and the new
  optimum ``x`` (``f`` simulated, ``m`` the local model).  ``rho < 0.25`` rejects the step (the
  centre stays) and halves the radius.  An accepted step moves the centre; the radius
  doubles (up to the first radius) when the model predicted the change well
  (``|rho - 1| <= 0.25``) and halves when it did not (the refinement is after an accurate
  model, and a model that under-predicts a gain is as inaccurate as one that over-predicts
  it).  Every iteration is recorded with its error, ratio, radius and verdict.
* :func:`direct_optimize`: the constrained optimum of the simulator itself (finite
  differences in one batch per gradient), the comparison users ask for, with its cost in
  simulations.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Callable, Mapping, Sequence

import numpy as np
import pandas as pd

from doeflow.doe.design import make_design
from doeflow.doe.space import DesignSpace, Factor
from doeflow.errors import SimulationError
from doeflow.optimizers.problem import BatchEvaluator, Problem
from doeflow.optimizers.result import OptResult
from doeflow.optimizers.sqp import minimize

__all__ = [
    "Confirmation", "RefinementStep", "Refinement", "confirm", "refine", "direct_optimize", "relative_error",
    "error_scale", "bound_scale", "BOUND_SCALE_FLOOR",
]


def error_scale(scale: float | None, *values: float) -> float:
    """A scale that cannot vanish: ``scale`` (a response's range) if positive, else the
    largest magnitude among ``values``, else 1 (a constant, zero response)."""
    if scale is not None and np.isfinite(scale) and scale > 0:
        return float(scale)
    magnitude = max((abs(v) for v in values if np.isfinite(v)), default=0.0)
    return magnitude if magnitude > 0 else 1.0


#: A bound's scale is at least this share of the response's range (see :func:`bound_scale`).
BOUND_SCALE_FLOOR = 1e-3


def bound_scale(bound: float, side: str, extent: tuple[float, float] | None, *values: float) -> float:
    """The scale a bound's violation is measured on: the response's span on the bound's feasible side.

    From the bound to the furthest value the runs reached on its feasible side (``extent``
    is the response's ``(min, max)`` over the runs), at most the response's range and at
    least :data:`BOUND_SCALE_FLOOR` of it.  The range alone is lax where the runs' extreme
    values lie on the infeasible side: a pressure drop that grows a hundredfold as a gap
    closes gives a range of 12 800 Pa beside a limit of 40 Pa, and 1 % of that range would
    accept 128 Pa over the limit.  The bound's own size is no scale either: zero is arbitrary
    in most units (an offset, degrees Celsius), and ``g <= 0`` is normal.

    Parameters
    ----------
    bound : float
    side : {"lower", "upper"}
        Which side the bound limits: ``value >= bound`` or ``value <= bound``.
    extent : (float, float) or None
        The response's least and largest value over the runs; without it, the scale is
        :func:`error_scale` of ``bound`` and ``values``.
    *values : float
        Further values (the simulated one) for the scale of a constant response.
    """
    if side not in ("lower", "upper"):
        raise ValueError(f"side must be 'lower' or 'upper', got {side!r}")
    if extent is None:
        return error_scale(None, bound, *values)
    low, high = extent
    span = error_scale(high - low, bound, *values)
    feasible = (bound - low) if side == "upper" else (high - bound)
    return float(min(span, max(feasible, BOUND_SCALE_FLOOR * span)))


def relative_error(predicted: float, simulated: float, scale: float | None = None) -> float:
    """``|predicted - simulated|`` on the response's scale (see :func:`error_scale`).

    Values near zero are normal for responses (an optimum of 0, an active ``g >= 0``), so the
    error is never divided by the value itself; give ``scale`` (the response's range over
    the design) wherever it is known.
    """
    return abs(predicted - simulated) / error_scale(scale, simulated, predicted)


@dataclass(frozen=True)
class Confirmation:
    """An optimum re-simulated: predictions, simulations and their errors per response.

    ``relative_error`` is on each response's scale (``scale``); ``absolute_error`` in its units.
    """

    x: dict[str, float]
    predicted: dict[str, float]
    simulated: dict[str, float]
    relative_error: dict[str, float]
    absolute_error: dict[str, float] = field(default_factory=dict)
    scale: dict[str, float] = field(default_factory=dict)

    @property
    def max_error(self) -> float:
        return max(self.relative_error.values(), default=0.0)


def confirm(
    x: Mapping[str, float],
    models: Mapping[str, Any],
    simulate: Callable[[pd.DataFrame], pd.DataFrame],
    responses: Sequence[str] | None = None,
    scales: Mapping[str, float] | None = None,
) -> Confirmation:
    """Simulate ``x`` and compare each surrogate's prediction with the simulation.

    ``scales`` gives each response's scale (its range over the design); see :func:`relative_error`.
    """
    point = pd.DataFrame([dict(x)])
    metrics = simulate(point).iloc[0]
    names = list(responses) if responses is not None else list(models)
    missing = [r for r in names if r not in metrics or not np.isfinite(metrics[r])]
    if missing:
        raise SimulationError(f"the confirmation simulation at {dict(x)} gave no value for {', '.join(missing)}")
    predicted = {r: float(models[r].predict(point)[0]) for r in names}
    simulated = {k: float(v) for k, v in metrics.items()}
    scale = {r: error_scale((scales or {}).get(r), simulated[r], predicted[r]) for r in names}
    absolute = {r: abs(predicted[r] - simulated[r]) for r in names}
    errors = {r: absolute[r] / scale[r] for r in names}
    return Confirmation(dict(x), predicted, simulated, errors, absolute, scale)


@dataclass(frozen=True)
class RefinementStep:
    iteration: int
    x: dict[str, float]
    predicted: dict[str, float]
    simulated: dict[str, float]
    error: float  # largest relative error over the checked responses
    n_points: int  # design points the surrogates were fitted on
    success: bool
    ratio: float | None = None  # actual / predicted improvement from the trust centre
    radius: float | None = None  # trust radius the step was taken in (coded units)
    accepted: bool = True
    violation: float | None = None  # the simulated optimum's largest bound violation, relative to its scale


@dataclass(frozen=True)
class Refinement:
    steps: tuple[RefinementStep, ...]
    converged: bool
    result: OptResult
    models: dict[str, Any]
    X: pd.DataFrame
    Y: pd.DataFrame
    message: str
    confirmation: Confirmation = field(repr=False, default=None)  # type: ignore[assignment]
    #: The step whose optimum is ``result`` (a rejected last step leaves an earlier one);
    #: its models were fitted on the first ``kept.n_points`` rows of ``X``.
    kept: RefinementStep | None = None

    @property
    def n_added(self) -> int:
        return len(self.X) - self.steps[0].n_points if self.steps else 0


def _confirmed(step: RefinementStep, tolerance: float) -> bool:
    """Predictions within ``tolerance`` of the simulation, and no bound broken by more."""
    return step.error <= tolerance and (step.violation is None or step.violation <= tolerance)


def _local_points(space: DesignSpace, center: np.ndarray, radius: float, n: int, seed: int) -> pd.DataFrame:
    """``n`` maximin LHS points in the box ``center +/- radius`` (coded), clipped to the space."""
    if not radius > 0:
        raise ValueError(f"radius must be > 0, got {radius}")
    lo = np.clip(center - radius, -1, 1)  # a box of width >= radius even at a bound
    hi = np.clip(center + radius, -1, 1)
    box = DesignSpace(tuple(Factor(f"u{i}", float(a), float(b)) for i, (a, b) in enumerate(zip(lo, hi))))
    coded = make_design(box, "lhs", n=max(n, 2), seed=seed, criterion="maximin").points.to_numpy()[:n]
    return space.to_natural(coded)


def refine(
    space: DesignSpace,
    X: pd.DataFrame,
    Y: pd.DataFrame,
    fit: Callable[..., dict[str, Any]],
    problem_for: Callable[[dict[str, Any]], Problem],
    simulate: Callable[[pd.DataFrame], pd.DataFrame],
    check: Sequence[str],
    *,
    tolerance: float = 0.01,
    max_iter: int = 4,
    n_local: int = 3,
    radius: float = 0.5,
    seed: int = 0,
    optimize_options: Mapping[str, Any] | None = None,
    scales: Mapping[str, float] | None = None,
    objective_of: Callable[[Mapping[str, float]], float] | None = None,
    violation_of: Callable[[Mapping[str, float]], float] | None = None,
) -> Refinement:
    """Optimise on surrogates, confirm, and refine until the confirmation error is small.

    Parameters
    ----------
    X, Y : DataFrame
        Design points (factor columns) and their simulated metrics.
    check : sequence of str
        Responses whose confirmation error must be within ``tolerance`` (the objective and
        the constrained responses).
    fit : callable
        ``fit(X, Y, weights) -> models``; ``weights`` is None for the first fit, then the
        local weights of each point.
    max_iter : int
        Refinement iterations after the first optimum (0 = confirm only).
    radius : float
        Trust radius (coded units) of the first refinement; it halves each iteration.
    scales : mapping, optional
        Each checked response's scale (its range over the design): the confirmation error
        and ``tolerance`` are measured on it, never on the value itself.
    objective_of : callable, optional
        The minimised objective from simulated metrics (default ``metrics[check[0]]``; the
        pipeline negates it for ``sense = "max"``), for the trust-region ratio.
    violation_of : callable, optional
        The largest violation of a bound by simulated metrics, relative to that bound's
        scale (0 when every bound holds).  Refinement also goes on while it exceeds
        ``tolerance``: an optimum the simulator puts past a bound is not confirmed, even
        where the error is small on the response's range.
    """
    options = dict(optimize_options or {})
    objective_of = objective_of or (lambda metrics: float(metrics[check[0]]))
    X, Y = X.reset_index(drop=True), Y.reset_index(drop=True)
    steps: list[RefinementStep] = []
    center: np.ndarray | None = None
    center_value = None  # the simulated objective at the trust centre
    trust = radius
    for iteration in range(max_iter + 1):
        weights = None
        if center is not None:
            distance = np.linalg.norm(space.to_coded(X) - center, axis=1)
            weights = np.maximum(np.exp(-0.5 * (distance / trust) ** 2), 1e-3)
        models = fit(X, Y, weights)
        problem = problem_for(models)
        result = minimize(problem, doe_points=X, seed=seed + iteration, **options)
        confirmation = confirm(result.x, models, simulate, check, scales)
        error = confirmation.max_error
        violation = None if violation_of is None else float(violation_of(confirmation.simulated))
        value = objective_of(confirmation.simulated)
        ratio, accepted, step_radius = None, True, (trust if center is not None else None)
        if center is not None:
            predicted_drop = float(problem.objective.values(center[None, :])[0] - result.fun)
            actual_drop = center_value - value
            floor = 1e-12 * max(abs(center_value), abs(value), 1e-300)
            ratio = actual_drop / predicted_drop if abs(predicted_drop) > floor else (1.0 if abs(actual_drop) <= floor else 0.0)
            # Changes below what the confirmation tolerance resolves carry no signal: such a
            # step is accepted unless it is worse by more than that resolution.
            resolution = tolerance * confirmation.scale.get(check[0], error_scale(None, value))
            if abs(predicted_drop) <= resolution and abs(actual_drop) <= resolution:
                accepted = actual_drop >= -resolution
            else:
                accepted = ratio >= 0.25
        steps.append(RefinementStep(iteration, result.x, confirmation.predicted, confirmation.simulated,
                                    error, len(X), result.success, ratio, step_radius, accepted, violation))
        if accepted:
            kept = (result, models, confirmation, steps[-1])  # the design the refinement stands on
        if _confirmed(steps[-1], tolerance) or iteration == max_iter:
            break
        if ratio is not None:
            trust = min(2.0 * trust, radius) if accepted and abs(ratio - 1.0) <= 0.25 else 0.5 * trust
        if center is None or accepted:
            center, center_value = np.array(result.x_coded), value
        new = pd.concat([pd.DataFrame([result.x]), _local_points(space, center, trust, n_local, seed + 101 * iteration)],
                        ignore_index=True)[list(space.names)]
        metrics = pd.concat([pd.DataFrame([confirmation.simulated]),
                             simulate(new.iloc[1:].reset_index(drop=True))], ignore_index=True)
        usable = metrics[list(check)].notna().all(axis=1).to_numpy()  # failed local points are dropped
        X = pd.concat([X, new[usable]], ignore_index=True)
        Y = pd.concat([Y, metrics[usable][Y.columns]], ignore_index=True)
    # A last step the simulator did not confirm is not the answer: the last accepted design
    # is, with the models it came from and its own confirmation.
    result, models, confirmation, final = kept
    error = final.error
    converged = _confirmed(final, tolerance)
    of = "of each response's range" if scales else "of the simulated value's size"
    if converged:
        message = f"confirmed within {100 * tolerance:g} % {of} after {len(steps) - 1} refinement iteration(s)"
    elif error > tolerance:
        message = (f"confirmation error {100 * error:.3g} % ({of}) still above "
                   f"{100 * tolerance:g} % after {len(steps) - 1} iteration(s)")
    else:
        message = (f"the simulated optimum is still past a bound by {100 * final.violation:.3g} % of its scale, "
                   f"above {100 * tolerance:g} %, after {len(steps) - 1} iteration(s)")
    if final is not steps[-1]:
        message += f"; the last step was rejected, so the optimum is that of iteration {final.iteration}"
    return Refinement(tuple(steps), converged, result, models, X, Y, message, confirmation, final)


def direct_optimize(
    problem: Problem,
    evaluator: BatchEvaluator,
    starts: Sequence[Mapping[str, float]],
    *,
    method: str = "slsqp",
    maxiter: int = 60,
    skip_failed_starts: bool = False,
) -> OptResult:
    """Optimise the simulator itself from the given starts (natural units).

    The problem's responses should be :class:`~optimizers.problem.EvaluatorResponse` of
    ``evaluator``; the result's ``extra`` records how many simulations it cost.

    A simulation that fails (:class:`~doeflow.errors.SimulationError`) ends the search; with
    ``skip_failed_starts`` it ends only the start it happened in, and the others go on (a
    simulator that fails in one corner of the box need not cost the route), and a failed
    point of the constraints' probe (:meth:`Problem.constraint_scales`) is left out of it.
    The starts that ended so are in ``extra["failed_starts"]`` (their errors); when every
    start failed, the first one's error is raised.
    """
    if not starts:
        raise ValueError("direct_optimize needs at least one start")
    before = evaluator.n_simulations
    best: OptResult | None = None
    total_nfev = total_nit = 0
    failed: list[SimulationError] = []
    problem.constraint_scales(skip_failed=skip_failed_starts)  # probed once here: a failed probe point is no start's
    for start in starts:
        try:
            result = minimize(problem, method, x0=dict(start), n_starts=0, maxiter=maxiter)
        except SimulationError as exc:
            if not skip_failed_starts:
                raise
            failed.append(exc)
            continue
        total_nfev += result.nfev
        total_nit += result.nit
        better = best is None or (result.success and (not best.success or result.fun < best.fun)) or (
            not best.success and not result.success and result.max_constraint_violation < best.max_constraint_violation
        )
        if better:
            best = result
    if best is None:
        raise failed[0]
    extra = dict(best.extra, n_simulations=evaluator.n_simulations - before, n_starts=len(starts))
    if failed:
        extra["failed_starts"] = [str(exc) for exc in failed]
    return OptResult(**{**best.__dict__, "nfev": total_nfev, "nit": total_nit, "extra": extra})
