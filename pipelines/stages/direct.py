"""Stage ``direct``: per objective, the optimum found on the simulator itself (finite
differences), started from the surrogate optimum and the best feasible DOE point."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Mapping

import numpy as np

from doeflow.errors import SimulationError, StudyError
from doeflow.optimizers import BatchEvaluator, Constraint, Problem, direct_optimize
from doeflow.pipelines.stages.base import Stage, StageContext, as_target, improvement, objective_scale
from doeflow.results import DesignResult

__all__ = ["DirectOutput", "DirectStage"]


@dataclass(frozen=True)
class DirectOutput:
    designs: Mapping[str, DesignResult]
    warnings: tuple[str, ...] = ()


def _direct(ctx: StageContext, objective, X, Y, ranges, optimum, notes: list[str]) -> DesignResult:
    study = ctx.study
    evaluator = BatchEvaluator(ctx.simulate_fn("direct"), ctx.space)
    target = as_target(evaluator.response(objective.response), objective.sense)
    constraints = tuple(
        Constraint(evaluator.response(c.response), *ctx.bounds_of(c, ranges)) for c in objective.constraints
    )
    problem = Problem(ctx.space, target, constraints, f"direct-{objective.name}", objective_scale(objective, ranges))
    starts = [optimum.result.x] if optimum.result is not None else []
    # The best feasible DOE points as further starts.
    feasible = np.ones(len(X), dtype=bool)
    for c in objective.constraints:
        lo, hi = ctx.bounds_of(c, ranges)
        if lo is not None:
            feasible &= Y[c.response].to_numpy() >= lo
        if hi is not None:
            feasible &= Y[c.response].to_numpy() <= hi
    values = Y[objective.response].to_numpy() * (1 if objective.sense == "min" else -1)
    candidates = np.flatnonzero(feasible) if feasible.any() else np.arange(len(X))
    extra = max(0, study.optimizer.direct.n_starts - len(starts))
    for i in candidates[np.argsort(values[candidates])][:extra]:
        starts.append({k: float(v) for k, v in X.iloc[i].items()})
    try:
        result = direct_optimize(problem, evaluator, starts, method=study.optimizer.method,
                                 maxiter=study.optimizer.direct.maxiter, skip_failed_starts=ctx.skipping)
    except (SimulationError, StudyError) as exc:
        if not ctx.skipping:
            raise
        notes.append(f"direct-{objective.name}: {exc}")
        return DesignResult(ctx.layout, None, None, optimizer={"success": False, "message": str(exc)})
    metrics = evaluator.metrics(np.array(result.x_coded)[None, :])[0]
    confirmed = optimum.confirmed
    surrogate_x = np.array(optimum.result.x_coded) if confirmed else None
    surrogate_fun = optimum.design.metrics[objective.response] if confirmed else None
    gap = improvement(surrogate_fun, metrics[objective.response]) if confirmed and objective.sense == "min" else None
    if not result.success:
        notes.append(f"direct-{objective.name}: {result.message}")
    failed_starts = result.extra.get("failed_starts") or []
    if failed_starts:
        notes.append(f"direct-{objective.name}: {len(failed_starts)} of {len(starts)} start(s) ended at a failed "
                     f"simulation, the others went on (the first: {failed_starts[0]})")
    optimizer = {
        **result.to_dict(),
        "infeasible": result.status == 2,
        "n_simulations": result.extra.get("n_simulations"),
        "distance_to_surrogate_optimum": None if surrogate_x is None else float(
            np.linalg.norm(np.array(result.x_coded) - surrogate_x)),
        "improvement_over_surrogate_optimum_pct": gap,
        "surrogate_optimum_simulations": optimum.design.optimizer["refinement"]["points_added"],
    }
    return DesignResult(ctx.layout, ctx.full_params(result.x), metrics, optimizer=optimizer)


class DirectStage(Stage):
    name = "direct"
    timer = "optimise"
    requires = ("simulate", "fit", "optimise")

    def applies(self, ctx: StageContext) -> bool:
        return ctx.study.optimizer.direct.enabled

    def run(self, ctx: StageContext, inputs: Mapping[str, Any]) -> DirectOutput:
        sim, fit, optima = inputs["simulate"], inputs["fit"], inputs["optimise"].optima
        notes: list[str] = []
        designs = {
            f"direct-{obj.name}": _direct(ctx, obj, sim.doe.X, sim.doe.Y, fit.ranges, optima[obj.name], notes)
            for obj in ctx.study.objectives
        }
        return DirectOutput(designs, tuple(notes))
