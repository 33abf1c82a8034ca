"""Stage ``sweep``: the alpha sweep between two objectives on the surrogates, every point
confirmed by simulation."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Mapping

import numpy as np
import pandas as pd

from doeflow.optimizers import SurrogateResponse, alpha_sweep, hypervolume_2d
from doeflow.pipelines.stages.base import Stage, StageContext, as_target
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
        infeasible = [o.name for o in (a, b) if optima[o.name].infeasible]
        if infeasible:
            # A front between designs that do not exist would be a fiction.
            reason = (f"skipped: no feasible design for {', '.join(f'optimal-{n}' for n in infeasible)}, "
                      "so there is no front between the objectives")
            return SweepOutput((), {"objectives": [a.response, b.response], "skipped": reason}, (f"alpha sweep {reason}",))
        constraints, seen = [], set()
        for obj in (a, b):
            for c in obj.constraints:
                key = (c.response, c.lower, c.upper)
                if key not in seen:
                    seen.add(key)
                    constraints.append(c)
        merged = type(a)(a.name, a.response, a.sense, tuple(constraints))
        problem = ctx.problem(merged, use, fit.ranges)
        f2 = as_target(SurrogateResponse(b.response, use[b.response], ctx.space), b.sense)
        sweep = alpha_sweep(problem, f2, study.alpha_sweep.alphas, n_starts=study.alpha_sweep.n_starts,
                            seed=study.study.seed, doe_points=inputs["simulate"].doe.X, method=study.optimizer.method)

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
        summary: dict[str, Any] = {
            "objectives": list(sweep.objectives), "utopia": list(sweep.utopia), "nadir": list(sweep.nadir),
            "reference_point": list(sweep.reference), "hypervolume": sweep.hypervolume,
            "gaps": [list(g) for g in sweep.gaps], "notes": list(sweep.notes),
            "normalisation": "fi~ = (fi - fi(utopia)) / (fi(nadir) - fi(utopia)) from the two single-objective optima",
        }
        # Hypervolume of the simulated (confirmed) points against the same reference.
        names = [a.response, b.response]
        simulated = np.array([[p.metrics[names[0]], p.metrics[names[1]]] for p in points if p.metrics])
        summary["hypervolume_simulated"] = hypervolume_2d(simulated, sweep.reference) if len(simulated) else None
        return SweepOutput(tuple(points), summary)
