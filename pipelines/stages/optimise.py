"""Stage ``optimise``: per objective, the surrogate optimum with refinement, confirmation
and (where the surrogates can state themselves as polynomials) a global certificate."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Mapping

import pandas as pd

from doeflow.errors import SimulationError, StudyError
from doeflow.optimizers import OptResult, certify, refine
from doeflow.optimizers.refine import bound_scale
from doeflow.optimizers.sqp import FEAS_TOL
from doeflow.pipelines.stages.base import Stage, StageContext, hidden_extrapolation
from doeflow.pipelines.stages.fit import fit_surrogate
from doeflow.results import DesignResult

__all__ = ["Optimum", "OptimiseOutput", "OptimiseStage", "constraint_check"]


@dataclass(frozen=True)
class Optimum:
    """One objective's surrogate optimum: the design, the optimiser's result, the models used."""

    design: DesignResult
    result: OptResult | None
    models: Mapping[str, Any]
    #: Every point the final fit saw (the DOE plus refinement points), natural units and metrics.
    points: tuple[Any, Any] | None = None

    @property
    def success(self) -> bool:
        return bool((self.design.optimizer or {}).get("success"))

    @property
    def infeasible(self) -> bool:
        """No feasible design: on the surrogates, or on the simulator at the optimum."""
        return bool((self.design.optimizer or {}).get("infeasible"))

    @property
    def infeasible_on_surrogates(self) -> bool:
        """No start reached a feasible point of the surrogates' problem."""
        return self.result is not None and self.result.status == 2

    @property
    def confirmed(self) -> bool:
        return self.result is not None and bool(self.design.metrics)


@dataclass(frozen=True)
class OptimiseOutput:
    optima: Mapping[str, Optimum]
    warnings: tuple[str, ...] = ()


def constraint_check(ctx: StageContext, objective, metrics: Mapping[str, float], ranges,
                     extents: Mapping[str, tuple[float, float]], tolerance: float) -> list[dict[str, Any]]:
    """Each bound of ``objective``'s constraints against simulated ``metrics``.

    A violation is measured on the response's span over the runs on the bound's feasible
    side (:func:`~doeflow.optimizers.refine.bound_scale`: a bound of zero is normal, and
    extreme values past the bound do not make the tolerance lax); a bound is satisfied
    within ``tolerance`` of that scale.  ``outside`` marks a value beyond the bound by more
    than the optimisers' feasibility tolerance (``FEAS_TOL`` of the scale: less is
    round-off), satisfied or not.
    """
    out = []
    for c in objective.constraints:
        lo, hi = ctx.bounds_of(c, ranges)
        value = metrics[c.response]
        for side, bound in (("lower", lo), ("upper", hi)):
            if bound is None:
                continue
            excess = (bound - value) if side == "lower" else (value - bound)
            scale = bound_scale(bound, side, extents.get(c.response), value)
            violation = max(excess, 0.0)
            out.append({
                "constraint": f"{c.response} {'>=' if side == 'lower' else '<='} {bound:.6g}",
                "value": value, "bound": bound, "satisfied": violation / scale <= tolerance,
                "absolute": violation, "scale": scale, "relative": violation / scale, "tolerance": tolerance,
                "outside": violation / scale > FEAS_TOL,
            })
    return out


def _optimise(ctx: StageContext, objective, sim, fit, notes: list[str]) -> Optimum:
    study = ctx.study
    kind = fit.kind_of(objective.response)
    use = fit.use(study.surrogates.use)
    X, Y, ranges = sim.doe.X, sim.doe.Y, fit.ranges
    check = [objective.response] + [c.response for c in objective.constraints]
    opt = study.optimizer
    options = {"method": opt.method, "n_starts": opt.n_starts}

    def refit(X_, Y_, weights):
        return {r: (fit_surrogate(ctx, fit.kind_of(r), X_, Y_[r], weights) if r in check else use[r])
                for r in study.responses}

    try:
        refinement = refine(
            ctx.space, X, Y, refit, lambda m: ctx.problem(objective, m, ranges),
            ctx.simulate_fn("refine", strict=not ctx.skipping), check,
            tolerance=opt.refine.tolerance, max_iter=opt.refine.max_iter if opt.refine.enabled else 0,
            n_local=opt.refine.n_local, radius=opt.refine.radius, seed=study.study.seed, optimize_options=options,
            scales=fit.scales,
            violation_of=lambda m: max((v["relative"] for v in constraint_check(
                ctx, objective, m, ranges, fit.extents, 0.0)), default=0.0),
            objective_of=(lambda m, r=objective.response, sign=(1.0 if objective.sense == "min" else -1.0):
                          sign * float(m[r])),
        )
    except (SimulationError, StudyError) as exc:
        if not ctx.skipping:
            raise
        # A result, not a crash: the optimum could not be confirmed.
        message = f"not confirmed: {exc}"
        notes.append(f"optimal-{objective.name}: {message}")
        design = DesignResult(ctx.layout, None, None, optimizer={
            "success": False, "message": message, "refinement": {"points_added": 0}})
        return Optimum(design, None, use)
    result, final_models, confirmation = refinement.result, refinement.models, refinement.confirmation
    for warning in result.extra.get("warnings", ()):
        notes.append(f"optimal-{objective.name}: {warning}")
    problem = ctx.problem(objective, final_models, ranges)
    # Certification eligibility comes from the surrogate (its as_polynomial), not its name.
    certificate = None
    if opt.certify:
        # The optimum came from the final (refined, where refinement added points) fit:
        # that is the model certified.
        refined = refinement.n_added > 0
        certificate = {**certify(problem, result).to_dict(),
                       "model": "refined local fit" if refined else "global fit on the DOE"}
    simulated = dict(confirmation.simulated)
    # Feasibility on the simulator, within the confirmation tolerance of each constraint's scale.
    tolerance = opt.refine.tolerance if opt.refine.enabled else 1e-3
    violations = constraint_check(ctx, objective, simulated, ranges, fit.extents, tolerance)
    success, message = result.success, result.message
    infeasible = [v for v in violations if not v["satisfied"]]
    if result.success and infeasible:
        success = False
        worst = max(infeasible, key=lambda v: v["relative"])
        message = (f"infeasible after simulation: {worst['constraint']} (simulated {worst['value']:.6g}, "
                   f"bound {worst['bound']:.6g}, scale {worst['scale']:.3g}: {100 * worst['relative']:.2g} % "
                   f"of the scale outside, tolerance {100 * tolerance:g} %)")
        notes.append(f"optimal-{objective.name}: {message}")
    elif not result.success:
        notes.append(f"optimal-{objective.name}: {result.message}")
    if not refinement.converged and opt.refine.enabled:
        notes.append(f"optimal-{objective.name}: {refinement.message}")
    point = pd.DataFrame([result.x])
    # The runs the kept models were fitted on (a later, rejected step added more to X).
    seen = refinement.X.iloc[:refinement.kept.n_points] if refinement.kept is not None else refinement.X
    extrapolation = next(iter(hidden_extrapolation(ctx, seen, point, [fit.kind_of(r) for r in check])), None)
    if extrapolation is not None and extrapolation["outside"]:
        notes.append(
            f"optimal-{objective.name}: hidden extrapolation: the optimum is outside the region its surrogates' "
            f"{len(seen)} runs cover for the {extrapolation['model']} (leverage "
            f"{extrapolation['leverage']:.3g} > their largest, {extrapolation['max_design_leverage']:.3g}, as at a "
            "Box-Behnken design's corners): the prediction there rests on the model's form, which the "
            "confirmation run checks")
    predicted = {r: float(final_models[r].predict(point)[0]) for r in study.responses}
    optimizer = {
        **result.to_dict(), "success": success, "message": message, "surrogate": kind,
        "infeasible": result.status == 2 or (result.success and bool(infeasible)),
        "certificate": certificate,
        "extrapolation": extrapolation,
        "confirmation_error": confirmation.relative_error,
        "confirmation_absolute_error": confirmation.absolute_error,
        "confirmation_scale": confirmation.scale,
        "constraint_check": violations,
        "refinement": {
            "enabled": opt.refine.enabled, "converged": refinement.converged, "message": refinement.message,
            "tolerance": opt.refine.tolerance, "points_added": refinement.n_added,
            "iterations": [
                {"iteration": s.iteration, "x": s.x, "predicted": s.predicted, "simulated": s.simulated,
                 "error": s.error, "n_points": s.n_points, "ratio": s.ratio, "radius": s.radius,
                 "accepted": s.accepted, "violation": s.violation} for s in refinement.steps
            ],
        },
    }
    design = DesignResult(ctx.layout, ctx.full_params(result.x), simulated, predicted, optimizer)
    return Optimum(design, result, final_models, (refinement.X, refinement.Y))


class OptimiseStage(Stage):
    name = "optimise"
    timer = "optimise"
    requires = ("simulate", "fit")

    def run(self, ctx: StageContext, inputs: Mapping[str, Any]) -> OptimiseOutput:
        notes: list[str] = []
        optima = {obj.name: _optimise(ctx, obj, inputs["simulate"], inputs["fit"], notes) for obj in ctx.study.objectives}
        return OptimiseOutput(optima, tuple(notes))
