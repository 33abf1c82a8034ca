"""Stage ``adaptive``: per objective, the infill loop on Gaussian processes
(``[optimizer.adaptive]``), every infill point simulated and stored as it is chosen.

The loop starts from the DOE and hold-out runs (everything already simulated) and refits a
GP per response it needs every round: the study's ``[surrogates.gp]`` options with the
loop's own ``kernel`` (default Matern 5/2: ``benchmarks/sample_efficiency.py`` measured
the ``auto`` choice, re-made each round on a handful of points, a worse guide) and ``prior``
(default 1: Optuna's GP prior on the hyperparameters, which needed fewer simulations there
than maximum likelihood).  Its points
go through the point store, and the loop is deterministic given the points, so a study
killed mid-loop replays the finished rounds from the store on ``--resume`` and goes on.
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from typing import Any, Mapping

import pandas as pd

from doeflow.optimizers import adaptive_infill
from doeflow.optimizers.refine import bound_scale
from doeflow.optimizers.sqp import FEAS_TOL
from doeflow.pipelines.stages.base import Stage, StageContext
from doeflow.results import DesignResult

__all__ = ["AdaptiveOutput", "AdaptiveStage", "infill_table"]


@dataclass(frozen=True)
class AdaptiveOutput:
    designs: Mapping[str, DesignResult]
    record: Mapping[str, Any]
    warnings: tuple[str, ...] = ()
    #: Every infill point (``adaptive.csv``): see :func:`infill_table`.
    points: pd.DataFrame | None = None


def infill_table(objective: str, result) -> pd.DataFrame:
    """The loop's infill points for ``objective``, in the order they were simulated.

    Columns: ``objective``, ``step`` (simulations counted from the study's first run, as in
    the loop's history), ``round`` (from 1), the factors, every simulated response,
    ``feasible`` and ``best_feasible`` (the best feasible value after this simulation).  Where
    a factor or response has one of these five names, the loop's column is ``adaptive_<name>``.
    """
    n0, n = result.n_initial, result.n_infill
    rounds = ([i + 1 for i, r in enumerate(result.rounds) for _ in range(int(r["points"]))] + [None] * n)[:n]
    table = pd.concat([result.X.iloc[n0:n0 + n].reset_index(drop=True),
                       result.Y.iloc[n0:n0 + n].reset_index(drop=True)], axis=1)
    taken = set(table.columns)

    def own(name: str) -> str:
        return f"adaptive_{name}" if name in taken else name

    table.insert(0, own("round"), rounds)
    table.insert(0, own("step"), [n0 + i + 1 for i in range(n)])
    table.insert(0, own("objective"), objective)
    table[own("feasible")] = list(result.feasible[:n])
    table[own("best_feasible")] = list(result.history[:n])
    return table


def _loop_bounds(response: str, lower: float | None, upper: float | None, extent, band: float):
    """``(response, lower, upper)`` as the loop takes it: an equality bound (``lower ==
    upper``) widened to ``band`` of its scale on each side.

    No simulation meets an equality exactly, and a GP gives it no probability (the loop would
    find no feasible point, and choose blind): within that band is how the study's optima
    are judged on their confirmation (``constraint_check``, on the same scale).
    """
    if lower is None or lower != upper:
        return response, lower, upper
    return (response, lower - band * bound_scale(lower, "lower", extent),
            upper + band * bound_scale(upper, "upper", extent))


class AdaptiveStage(Stage):
    name = "adaptive"
    timer = "optimise"
    requires = ("simulate", "fit")

    def applies(self, ctx: StageContext) -> bool:
        return ctx.study.optimizer.adaptive.enabled

    def run(self, ctx: StageContext, inputs: Mapping[str, Any]) -> AdaptiveOutput:
        from doeflow.pipelines.stages.fit import fit_surrogate

        options = ctx.study.optimizer.adaptive
        sim, fit = inputs["simulate"], inputs["fit"]
        X, Y = sim.doe.X, sim.doe.Y
        if sim.holdout is not None and len(sim.holdout.X):
            X, Y = pd.concat([X, sim.holdout.X], ignore_index=True), pd.concat([Y, sim.holdout.Y], ignore_index=True)
        ok = Y.notna().all(axis=1).to_numpy()
        X, Y = X[ok].reset_index(drop=True), Y[ok].reset_index(drop=True)
        # The loop's values are simulations, with no surrogate error to allow for: a point is
        # feasible when it meets every bound to the optimisers' round-off (FEAS_TOL of the
        # constraint's scale), not within the confirmation tolerance of the surrogate optima.
        tolerance = FEAS_TOL
        band = ctx.study.optimizer.refine.tolerance
        study_gp = ctx.study.surrogates.options("gp")
        # The study's nu is set only for its own Matern kernel; it carries over to the loop's.
        gp_options = replace(study_gp, kernel=options.kernel, nu=study_gp.nu if options.kernel == "matern" else None,
                             prior=options.prior)
        notes: list[str] = []
        designs: dict[str, DesignResult] = {}
        history: dict[str, list] = {}
        details: dict[str, Any] = {}
        tables: list[pd.DataFrame] = []
        for objective in ctx.study.objectives:
            needed = [objective.response] + [c.response for c in objective.constraints]
            constraints = [_loop_bounds(c.response, *ctx.bounds_of(c, fit.ranges), fit.extents.get(c.response),
                                        band) for c in objective.constraints]

            fitted: dict[str, Any] = {}

            def refit(X_, Y_, needed=tuple(dict.fromkeys(needed)), fitted=fitted):
                # Each round's GP starts from the previous round's hyperparameters.
                for r in needed:
                    fitted[r] = fit_surrogate(ctx, "gp", X_, Y_[r], notes=notes, previous=fitted.get(r),
                                              options=gp_options)
                return dict(fitted)

            simulate = ctx.simulate_fn(f"adaptive {objective.name}", strict=not ctx.skipping)
            result = adaptive_infill(
                ctx.space, X, Y, objective.response, constraints, refit,
                lambda points: simulate(points)[list(Y.columns)],
                sense=objective.sense, budget=options.budget, batch=options.batch,
                acquisition=options.acquisition, tolerance=options.tolerance, feasibility_tolerance=tolerance,
                scales=fit.scales, kappa=options.kappa, exploit=options.exploit,
                length_scale_cap=options.length_scale_cap, sego_sd_floor=options.sego_sd_floor,
                seed=ctx.study.study.seed,
            )
            name = f"adaptive-{objective.name}"
            record = {**result.to_dict(), "response": objective.response, "sense": objective.sense,
                      "acquisition": options.acquisition, "kernel": options.kernel, "prior": options.prior,
                      "batch": options.batch,
                      "budget": options.budget, "success": result.x is not None,
                      "message": result.stopped if result.x is not None else f"no feasible point: {result.stopped}",
                      "n_simulations": result.n_infill}
            if result.x is None:
                notes.append(f"{name}: {record['message']}")
                designs[name] = DesignResult(ctx.layout, None, None, optimizer=record)
            else:
                designs[name] = DesignResult(ctx.layout, ctx.full_params(result.x), dict(result.metrics),
                                             optimizer=record)
            history[objective.name] = list(result.history)
            details[objective.name] = {k: v for k, v in record.items() if k not in ("history", "x")}
            if result.n_infill:
                tables.append(infill_table(objective.name, result))
                failed = int(result.Y.iloc[result.n_initial:].isna().any(axis=1).sum())
                if failed:
                    notes.append(f"{name}: {failed} of {result.n_infill} infill simulation(s) failed (skipped; the "
                                 "loop's GPs saw them at the worst value simulated)")
        points = pd.concat(tables, ignore_index=True) if tables else None
        return AdaptiveOutput(designs, {"history": history, "objectives": details}, tuple(dict.fromkeys(notes)),
                              points)
