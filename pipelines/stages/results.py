"""Stage ``results``: the one :class:`~doeflow.results.StudyResults` every output is made
from, written as ``results.json`` beside the DOE, hold-out and trace tables."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any, Mapping

from doeflow import __version__
from doeflow.pipelines.simulation import empty_counts
from doeflow.pipelines.store import atomic_write
from doeflow.pipelines.stages.base import Stage, StageContext
from doeflow.pipelines.stages.fit import merge_surrogate_warnings
from doeflow.results import StudyResults

__all__ = ["ResultsOutput", "ResultsStage", "design_csv", "simulator_record", "write_results"]

#: Stages whose outputs carry warnings, in the order they are reported.
_WARNING_STAGES = ("simulate", "fit", "optimise", "adaptive", "direct", "sweep", "compare", "verification", "analysis")


@dataclass(frozen=True)
class ResultsOutput:
    results: StudyResults
    files: tuple[str, ...]


def simulator_record(ctx: StageContext) -> dict[str, Any]:
    """``results.json`` ``simulator``: its settings, fixed values, defaults and units."""
    return {**ctx.simulator.settings(), "fixed_params": dict(ctx.fixed),
            "parameters": {n: s.default for n, s in ctx.simulator.parameters.items()},
            "parameter_units": {n: s.unit for n, s in ctx.simulator.parameters.items() if s.unit},
            "metric_units": dict(getattr(ctx.simulator, "metric_units", {}))}


def design_csv(simulated) -> str:
    """``design.csv``: the DOE's points, metrics and errors, with a run number."""
    return simulated.doe.table(run_column=True).to_csv(index=False)


def write_results(out_dir: Path, results: StudyResults) -> Path:
    """Write ``results.json`` atomically (readers never see half of it)."""
    path = out_dir / "results.json"
    atomic_write(path, results.to_json())
    return path


class ResultsStage(Stage):
    name = "results"
    uses_run = True
    timer = "confirm"
    requires = ("design", "simulate", "fit", "sweep", "compare", "optimise", "adaptive", "direct", "verification",
                "analysis")

    def key_data(self, ctx: StageContext) -> Mapping[str, Any]:
        return {"run": None if ctx.run is None else ctx.run.run_id}

    def run(self, ctx: StageContext, inputs: Mapping[str, Any]) -> ResultsOutput:
        study, info = ctx.study, ctx.run
        design, holdout = inputs["design"].design, inputs["design"].holdout
        sim, fit, compare, sweep = inputs["simulate"], inputs["fit"], inputs["compare"], inputs.get("sweep")
        analysis, verification = inputs.get("analysis"), inputs.get("verification")
        references = list(compare.references) + (list(verification.references) if verification is not None else [])
        order = {ref.label: i for i, ref in enumerate(study.references)}
        references.sort(key=lambda row: order.get(row.label, len(order)))
        warnings = list(ctx.notes) + (list(ctx.service.notes) if ctx.service is not None else [])
        for name in _WARNING_STAGES:
            if inputs.get(name) is not None:
                warnings += list(inputs[name].warnings)
        counts = empty_counts()
        failures: list[dict[str, Any]] = []
        for record in inputs.get("_simulations", ()):
            for key in counts:
                counts[key] += record["counts"].get(key, 0)
            failures += record["failures"]
        results = StudyResults(
            study={"name": study.name, "description": study.study.description, "seed": study.study.seed,
                   "file": study.path, "digest": study.digest, "doeflow_version": __version__},
            mlflow={"tracking_uri": info.tracking_uri, "experiment_id": info.experiment_id, "run_id": info.run_id},
            simulator=simulator_record(ctx),
            factors=ctx.space.to_dict(),
            doe={**design.settings, "n": design.n_runs, "n_failed": sim.doe.n_failed,
                 "diagnostics": design.diagnostics(study.surrogate_model()).to_dict()},
            holdout=None if holdout is None else {**holdout.settings, "n": holdout.n_runs,
                                                  "n_failed": sim.holdout.n_failed},
            responses=tuple(study.responses),
            doe_range=dict(fit.ranges),
            surrogates=fit.diagnostics,
            sparse=fit.sparse,
            designs=compare.designs,
            alpha_sweep=sweep.points if sweep is not None else (),  # [] when the sweep was skipped
            alpha_sweep_summary=sweep.summary if sweep is not None else None,
            references=tuple(references),
            simulations={**counts, "failures": failures[:50]},
            warnings=tuple(merge_surrogate_warnings(dict.fromkeys(warnings))),  # stages refit the same models: each once
            timings=dict(inputs.get("_timings", {})),
            infeasible=tuple(name for name, d in compare.designs.items() if (d.optimizer or {}).get("infeasible")),
            baseline=study.baseline if study.baseline in compare.designs else None,
            surrogate_choice=dict(fit.choice),
            poles=dict(analysis.poles) if analysis is not None else {},
            contours=dict(analysis.contours) if analysis is not None else {},
            verification=dict(verification.designs) if verification is not None else {},
            adaptive=dict(inputs["adaptive"].record) if inputs.get("adaptive") is not None else {},
            verification_summary=dict(verification.summary) if verification is not None else {},
            objectives={o.name: {"response": o.response, "sense": o.sense, "constraints": [
                dict(zip(("response", "lower", "upper"), (c.response, *ctx.bounds_of(c, fit.ranges))))
                for c in o.constraints]} for o in study.objectives},
        )
        # Plain data from here on: a round trip makes the record equal to what is on disk.
        results = StudyResults.from_dict(results.to_dict())
        out = ctx.out_dir
        files = ["design.csv"]
        atomic_write(out / "design.csv", design_csv(sim))
        if sim.holdout is not None:
            atomic_write(out / "holdout.csv", sim.holdout.table().to_csv(index=False))
            files.append("holdout.csv")
        tables = dict(compare.traces or {})
        points = getattr(inputs.get("adaptive"), "points", None)  # None too from a cache written before it
        if points is not None and len(points):
            tables["adaptive"] = points
        else:  # an earlier run's infill points are not this run's
            (out / "adaptive.csv").unlink(missing_ok=True)
        if analysis is not None and analysis.family is not None:
            tables["frequency_family"] = analysis.family
        for name, frame in tables.items():
            atomic_write(out / f"{name}.csv", frame.to_csv(index=False))
            files.append(f"{name}.csv")
        write_results(out, results)
        files.append("results.json")
        return ResultsOutput(results, tuple(files))
