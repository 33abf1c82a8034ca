"""Stage ``sweep``: the alpha sweep between two objectives on the surrogates, every point
confirmed by simulation.

The sweep runs on surrogates refitted on every simulated point the optima saw (the DOE
plus each optimum's refinement points), starting from the confirmed optima.  After
simulation no sweep point may be dominated by a confirmed optimum beyond the confirmation
tolerance: an endpoint that is gets the optimum itself, an interior point is flagged.
Each simulated point's bounds are checked as an optimum's are; a point the simulator puts
past a bound is flagged and left out of the simulated hypervolume.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Mapping

import numpy as np
import pandas as pd

from doeflow.optimizers import SurrogateResponse, alpha_sweep, hypervolume_2d, minimize
from doeflow.optimizers.refine import error_scale
from doeflow.pipelines.stages.base import (Stage, StageContext, as_target, bound_text, hidden_extrapolation,
                                           objective_scale)
from doeflow.results import SweepPoint

__all__ = ["SweepOutput", "SweepStage"]


@dataclass(frozen=True)
class SweepOutput:
    points: tuple[SweepPoint, ...]
    summary: Mapping[str, Any]
    warnings: tuple[str, ...] = ()


class SweepStage(Stage):
    name = "sweep"
    timer = "sweep"
    requires = ("simulate", "fit", "optimise")

    def applies(self, ctx: StageContext) -> bool:
        return ctx.study.alpha_sweep is not None

    def run(self, ctx: StageContext, inputs: Mapping[str, Any]) -> SweepOutput:
        study = ctx.study
        fit = inputs["fit"]
        use = fit.use(study.surrogates.use)
        a, b = (study.objective(n) for n in study.alpha_sweep.objectives)
        optima = inputs["optimise"].optima
        # A front between designs that do not exist, even on the surrogates, would be a fiction.
        # An optimum only the simulator puts past a bound still anchors the surrogates' front,
        # whose simulated points are each checked against the bounds below.
        infeasible = [o.name for o in (a, b) if optima[o.name].infeasible_on_surrogates]
        if infeasible:
            reason = (f"skipped: no feasible design for {', '.join(f'optimal-{n}' for n in infeasible)} on the "
                      "surrogates, so there is no front between the objectives")
            return SweepOutput((), {"objectives": [a.response, b.response], "skipped": reason}, (f"alpha sweep {reason}",))
        constraints, seen = [], set()
        for obj in (a, b):
            for c in obj.constraints:
                key = _bound_key(c)
                if key not in seen:
                    seen.add(key)
                    constraints.append(c)
        merged = type(a)(a.name, a.response, a.sense, tuple(constraints))
        use, refitted, seen = _sweep_models(ctx, inputs, optima[a.name], optima[b.name], use)
        problem = ctx.problem(merged, use, fit.ranges)
        f2 = as_target(SurrogateResponse(b.response, use[b.response], ctx.space), b.sense)
        ends = [optima[a.name].result, optima[b.name].result]
        # Every point of the front meets both objectives' bounds.  An optimum found under its own
        # objective's bounds alone stays an end where it meets the other's too (a subset of
        # its feasible set that holds it has it as optimum); else that end is solved again.
        own = [{_bound_key(c) for c in o.constraints} == {_bound_key(c) for c in constraints}
               or _meets(problem, r) for o, r in zip((a, b), ends)]
        def text(c):
            return bound_text(c.response, *ctx.bounds_of(c, fit.ranges))

        resolved = []
        for i, target in enumerate((problem, problem.with_objective(f2, problem.name, objective_scale(b, fit.ranges)))):
            if not own[i]:
                ends[i] = minimize(target, study.optimizer.method, doe_points=inputs["simulate"].doe.X,
                                   n_starts=study.alpha_sweep.n_starts, seed=study.study.seed)
                mine, other = (a, b) if i == 0 else (b, a)
                extra = [c for c in other.constraints if _bound_key(c) not in {_bound_key(k) for k in mine.constraints}]
                resolved.append(f"alpha {i:g}: optimal-{mine.name} is past {other.name}'s bounds "
                                f"({'; '.join(text(c) for c in extra)}) on the surrogates, so the front ends at "
                                f"{mine.name}'s optimum under both objectives' bounds")
        if any(r is not None and r.status == 2 for r in ends):
            reason = (f"skipped: no design meets the bounds of {a.name} and {b.name} together on the surrogates ("
                      f"{'; '.join(text(c) for c in constraints)}), so there is no front between the objectives")
            return SweepOutput((), {"objectives": [a.response, b.response], "skipped": reason}, (f"alpha sweep {reason}",))
        endpoints = tuple(ends) if all(r is not None and r.success for r in ends) else None
        sweep = alpha_sweep(problem, f2, study.alpha_sweep.alphas, n_starts=study.alpha_sweep.n_starts,
                            seed=study.study.seed, doe_points=inputs["simulate"].doe.X, method=study.optimizer.method,
                            endpoints=endpoints, scalarisation=study.alpha_sweep.method)

        frame = pd.DataFrame([p.x for p in sweep.points])[list(ctx.space.names)]
        records = ctx.simulate_points(frame, "sweep")
        points = []
        for p, record in zip(sweep.points, records):
            predicted = {r: float(use[r].predict(pd.DataFrame([p.x]))[0]) for r in study.responses}
            points.append(SweepPoint(
                alpha=p.alpha, params=ctx.full_params(p.x), metrics=record.metrics if record.ok else None,
                predicted=predicted, success=p.success, dominated=p.dominated, duplicate_of=p.duplicate_of,
                error=record.error,
            ))
        tolerance = study.optimizer.refine.tolerance if study.optimizer.refine.enabled else 1e-3
        # The sweep's own predictions, before a confirmed optimum replaces an endpoint.
        off = _prediction_note(points, (a.response, b.response), fit.scales, tolerance)
        points, notes = _not_dominated_by_optima(ctx, points, (a, b), {o.name: optima[o.name] for o, mine in zip((a, b), own)
                                                                       if mine}, fit.scales, tolerance)
        points, broken = _checked(ctx, merged, points, fit, tolerance)
        notes = resolved + notes + off + broken
        front = [p for p in sweep.points if p.success and not p.dominated and p.duplicate_of is None]
        kinds = [fit.kind_of(r) for r in dict.fromkeys([a.response, b.response] + [c.response for c in constraints])]
        checked = hidden_extrapolation(ctx, seen, pd.DataFrame([p.x for p in front]), kinds) if front else []
        outside = [p.alpha for p, e in zip(front, checked) if e["outside"]]
        if outside:
            notes.append(f"hidden extrapolation: the front's point(s) at alpha {', '.join(f'{v:g}' for v in outside)} lie "
                         f"outside the region the {len(seen)} runs its surrogates saw cover for the {checked[0]['model']} "
                         f"(leverage up to {max(e['leverage'] for e in checked):.3g} > their largest, "
                         f"{checked[0]['max_design_leverage']:.3g}): their predictions rest on the model's form, "
                         "which their simulations check")
        for alpha, o, mine in ((0.0, a, own[0]), (1.0, b, own[1])):
            if mine and optima[o.name].infeasible and optima[o.name].confirmed:
                notes.append(f"optimal-{o.name} is past a bound on the simulator: the front's end at alpha {alpha:g} "
                             "is the surrogates' optimum, not a design that meets the bounds")
        # The sweep minimises a maximised objective's negative; users read each objective in
        # its own units, and the hypervolume (an area) is the same in either.
        sign = np.array([1.0 if o.sense == "min" else -1.0 for o in (a, b)])
        summary: dict[str, Any] = {
            "objectives": list(sweep.objectives), "method": study.alpha_sweep.method,
            "senses": [a.sense, b.sense],
            "utopia": [float(v) for v in sign * sweep.utopia], "nadir": [float(v) for v in sign * sweep.nadir],
            "reference_point": [float(v) for v in sign * sweep.reference], "hypervolume": sweep.hypervolume,
            "gaps": [list(g) for g in sweep.gaps], "notes": list(sweep.notes) + notes,
            "nonconvex_evidence": [list(g) for g in sweep.nonconvex],
            "surrogates": "refitted on the DOE and every refinement point" if refitted else "the DOE fit",
            "normalisation": "fi~ = (fi - fi(utopia)) / (fi(nadir) - fi(utopia)) from the two single-objective optima",
        }
        # Hypervolume of the simulated (confirmed) points against the same reference, in the
        # sweep's minimisation form.
        names = [a.response, b.response]
        simulated = np.array([sign * [p.metrics[names[0]], p.metrics[names[1]]] for p in points
                              if p.metrics and p.feasible])
        summary["hypervolume_simulated"] = hypervolume_2d(simulated, sweep.reference) if len(simulated) else None
        return SweepOutput(tuple(points), summary)


def _prediction_note(points: list[SweepPoint], responses, scales, tolerance: float) -> list[str]:
    """A note when the surrogates' front is off its simulations by more than ``tolerance``
    of an objective's range (the largest such error, and where)."""
    worst = (0.0, None, None)
    for point in points:
        if not point.metrics:
            continue
        for r in responses:
            scale = error_scale(scales.get(r), point.metrics[r])
            error = abs(point.metrics[r] - point.predicted[r]) / scale
            if error > worst[0]:
                worst = (error, r, point.alpha)
    error, response, alpha = worst
    if error <= tolerance:
        return []
    return [f"the surrogates' front is off its simulations by up to {100 * error:.2g} % of {response}'s range "
            f"(alpha {alpha:g}; tolerance {100 * tolerance:g} %): the simulated points are the trade-off"]


def _checked(ctx: StageContext, objective, points: list[SweepPoint], fit, tolerance: float):
    """Each simulated point's bounds, as an optimum's are checked, and a note naming the
    points the simulator puts past a bound by more than ``tolerance`` of its scale."""
    import dataclasses

    from doeflow.pipelines.stages.optimise import constraint_check

    out, broken = [], []
    for point in points:
        if not point.metrics:
            out.append(point)
            continue
        checks = constraint_check(ctx, objective, point.metrics, fit.ranges, fit.extents, tolerance)
        feasible = all(c["satisfied"] for c in checks)
        out.append(dataclasses.replace(point, constraint_check=tuple(checks), feasible=feasible))
        if not feasible:
            worst = max(checks, key=lambda c: c["relative"])
            broken.append((point.alpha, worst))
    if not broken:
        return out, []
    alpha, worst = max(broken, key=lambda item: item[1]["relative"])
    simulated = sum(1 for p in out if p.metrics)
    return out, [f"{len(broken)} of {simulated} simulated sweep point(s) break a bound beyond the "
                 f"{100 * tolerance:g} % tolerance (alpha {', '.join(f'{a:g}' for a, _ in broken)}; worst: "
                 f"{worst['constraint']} at alpha {alpha:g}, simulated {worst['value']:.6g}, "
                 f"{100 * worst['relative']:.2g} % of its scale): the simulated hypervolume leaves them out"]


def _meets(problem, result) -> bool:
    """Whether an optimum meets every bound of ``problem`` on its surrogates, as SLSQP judges it."""
    from doeflow.optimizers.sqp import FEAS_TOL

    if result is None or not result.success:
        return False
    return bool(problem.relative_violation(np.asarray(result.x_coded, dtype=float)[None, :])[0] <= FEAS_TOL)


def _bound_key(constraint) -> tuple:
    return (constraint.response, constraint.lower, constraint.upper)


def _sweep_models(ctx: StageContext, inputs, opt_a, opt_b, use):
    """The sweep's surrogates: refitted on every point the optima saw, when refinement added any;
    ``(models, refitted, the points they were fitted on)``."""
    from doeflow.pipelines.stages.fit import fit_surrogate

    frames = [o.points for o in (opt_a, opt_b) if o.points is not None]
    doe = inputs["simulate"].doe
    if not frames or all(len(X) == len(doe.X) for X, _ in frames):
        return use, False, doe.X
    names = list(ctx.space.names)
    X = pd.concat([doe.X] + [f[0] for f in frames], ignore_index=True)
    Y = pd.concat([doe.Y] + [f[1][doe.Y.columns] for f in frames], ignore_index=True)
    keep = ~X[names].round(12).duplicated().to_numpy()
    X, Y = X[keep].reset_index(drop=True), Y[keep].reset_index(drop=True)
    fit = inputs["fit"]
    return {r: fit_surrogate(ctx, fit.kind_of(r), X, Y[r]) for r in ctx.study.responses}, True, X


def _not_dominated_by_optima(ctx: StageContext, points: list[SweepPoint], objectives, optima, scales, tolerance):
    """Replace endpoints a confirmed optimum dominates by that optimum; flag interior ones."""
    import dataclasses

    a, b = objectives
    sign = {o.response: (1.0 if o.sense == "min" else -1.0) for o in objectives}

    def value(metrics):
        return None if not metrics else np.array([sign[o.response] * metrics[o.response] for o in objectives])

    margin = np.array([tolerance * max(scales.get(o.response, 0.0), 1e-300) for o in objectives])
    notes, out = [], list(points)
    # Only an optimum that meets its bounds on the simulator may replace or dominate a point.
    confirmed = [(f"optimal-{o.name}", optima[o.name]) for o in objectives
                 if o.name in optima and optima[o.name].confirmed and not optima[o.name].infeasible]
    for i, point in enumerate(out):
        mine = value(point.metrics)
        if mine is None:
            continue
        for name, optimum in confirmed:
            theirs = value(optimum.design.metrics)
            if np.all(theirs <= mine + margin) and np.any(theirs < mine - margin):
                if i in (0, len(out) - 1):
                    d = optimum.design
                    out[i] = dataclasses.replace(point, params=dict(d.params), metrics=dict(d.metrics),
                                                 predicted=dict(d.predicted or point.predicted), dominated=False)
                    notes.append(f"alpha {point.alpha:g}: the confirmed {name} dominated the sweep's endpoint "
                                 "and replaces it")
                else:
                    out[i] = dataclasses.replace(point, dominated=True)
                    notes.append(f"alpha {point.alpha:g}: dominated by the confirmed {name} on the simulator")
                break
    return out, notes
