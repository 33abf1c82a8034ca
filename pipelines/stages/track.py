"""Stage ``track``: the study in MLflow: parameters, metrics, artifacts and child runs.

The driver logs; workers only simulate.  Everything logged comes from the results record
and the files written beside it.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Any, Mapping

import pandas as pd

from doeflow.pipelines.stages.base import Stage, StageContext, bound_text, improvement
from doeflow.pipelines.tracking import flatten, metric_key, sync_children
from doeflow.results import StudyResults, adaptive_steps

__all__ = ["TrackOutput", "TrackStage", "PublishOutput", "PublishStage", "run_params", "run_metrics"]


@dataclass(frozen=True)
class TrackOutput:
    run_id: str
    n_children: int


#: The simulator settings that identify a model's code (each is in every point's key): the
#: run tag each is kept in (a resume may change a tag, never a parameter), and how a resume
#: that finds one changed names it.
MODEL_IDENTITY = {
    "source_sha256": ("doeflow.model_source_sha256",
                      "the source (or a declared data file) of {model} changed since the run started ({old} -> {new})"),
    "fmu_sha256": ("doeflow.model_fmu_sha256", "the FMU file of {model} changed since the run started ({old} -> {new})"),
    "doeflow": ("doeflow.model_version",
                "doeflow changed since the run started ({old} -> {new}), and {model} is doeflow's code"),
    "road_sha256": ("doeflow.model_road_sha256",
                    "the road profile file of {model} changed since the run started ({old} -> {new})"),
}
#: The simulator settings that are run tags rather than parameters, and their tag names.
MODEL_TAGS = {key: tag for key, (tag, _) in MODEL_IDENTITY.items()}


def run_params(ctx: StageContext, results: StudyResults) -> dict[str, Any]:
    """The parent run's parameters."""
    study = ctx.study
    params: dict[str, Any] = {"study.seed": study.study.seed, "study.on_error": study.study.on_error}
    for name, f in results.factors.items():
        params[f"factor.{name}.low"] = f["low"]
        params[f"factor.{name}.high"] = f["high"]
    doe = results.doe
    params.update({"doe.kind": doe["kind"], "doe.n": doe["n"]})
    for key in ("columns", "array", "criterion", "seed", "levels", "variant"):
        if key in doe:
            params[f"doe.{key}"] = doe[key]
    # What identifies the model's code (source or FMU hash, doeflow's version) goes in tags: it
    # changes when a resumed run's model was edited or doeflow upgraded; MLflow parameters cannot.
    params.update({f"simulator.{k}": v for k, v in flatten(
        {k: v for k, v in results.simulator.items() if k not in ("parameters", *MODEL_TAGS)}).items()})
    params.update({
        "surrogates.kinds": ",".join(study.surrogates.kinds), "surrogates.use": study.surrogates.use,
        "surrogates.form": study.surrogates.quadratic.form,
        "surrogates.interaction_features": ",".join(study.surrogates.quadratic.interaction_features or ()),
        "optimizer.method": study.optimizer.method, "optimizer.n_starts": study.optimizer.n_starts,
        "optimizer.refine.tolerance": study.optimizer.refine.tolerance,
    })
    params.update(_choices(study, results))
    return {metric_key(k): v for k, v in params.items()}


def _choices(study, results: StudyResults) -> dict[str, Any]:
    """What a study chose beyond its design and model, to compare runs by in MLflow: each
    objective's sense and bounds (as numbers), and the settings of the routes it ran."""
    params: dict[str, Any] = {}
    for name, objective in results.objectives.items():
        params[f"objective.{name}.sense"] = objective["sense"]
        if objective["response"] != name:
            params[f"objective.{name}.response"] = objective["response"]
        for i, constraint in enumerate(objective["constraints"]):
            params[f"objective.{name}.constraint.{i}"] = bound_text(constraint["response"], constraint.get("lower"),
                                                                    constraint.get("upper"))
    if "gp" in study.surrogates.kinds:
        gp = study.surrogates.options("gp")
        params.update({"surrogates.gp.kernel": gp.kernel, "surrogates.gp.trend": gp.trend, "surrogates.gp.noise": gp.noise})
        if gp.nu is not None:
            params["surrogates.gp.nu"] = gp.nu
    optimizer = study.optimizer
    params.update({"optimizer.certify": optimizer.certify, "optimizer.refine.enabled": optimizer.refine.enabled,
                   "optimizer.direct.enabled": optimizer.direct.enabled,
                   "optimizer.adaptive.enabled": optimizer.adaptive.enabled})
    if optimizer.adaptive.enabled:
        params.update({f"optimizer.adaptive.{k}": v for k, v in dataclasses.asdict(optimizer.adaptive).items()
                       if k != "enabled"})
    if study.alpha_sweep is not None:
        sweep = study.alpha_sweep
        params.update({"alpha_sweep.objectives": ",".join(sweep.objectives), "alpha_sweep.method": sweep.method,
                       "alpha_sweep.alphas": ",".join(f"{a:g}" for a in sweep.alphas)})
    return params


def run_metrics(results: StudyResults) -> dict[str, float]:
    """The parent run's metrics."""
    metrics: dict[str, float] = {}
    for response, kinds in results.surrogates.items():
        for kind, d in kinds.items():
            for key in ("r2", "q2_loo", "rmse_holdout", "max_error_holdout", "adj_r2"):
                if d.get(key) is not None:
                    metrics[f"surrogate.{response}.{kind}.{key}"] = d[key]
    for name, entry in results.designs.items():
        for m, v in (entry.metrics or {}).items():
            if v is not None:
                metrics[f"{name}.{m}"] = v
        for m, v in (entry.improvement_vs_base or {}).items():
            if v is not None and m in results.responses:
                metrics[f"{name}.improvement_pct.{m}"] = v
        opt = entry.optimizer
        if opt and opt.get("kkt_residual") is not None:
            metrics[f"{name}.kkt_residual"] = opt["kkt_residual"]
            cert = opt.get("certificate") or {}
            if cert.get("gap") is not None:
                metrics[f"{name}.certified_gap"] = cert["gap"]
    for response, fit in (results.sparse or {}).items():
        metrics[f"sparse.{response}.n_terms"] = fit["n_terms"]
        if fit.get("rmse_holdout") is not None:
            metrics[f"sparse.{response}.rmse_holdout"] = fit["rmse_holdout"]
    for design, record in (results.verification or {}).items():
        for model in ("ideal", "mechanism"):
            for m, v in (record.get(model) or {}).items():
                if m in ("rms_inerter_force", "rms_zs", "rms_tire_deflection") and v is not None:
                    metrics[f"verification.{design}.{model}.{m}"] = v
        for m, v in (record.get("difference_pct") or {}).items():
            metrics[f"verification.{design}.difference_pct.{m}"] = v
    for objective, info in ((results.adaptive or {}).get("objectives") or {}).items():
        if info.get("value") is not None:
            metrics[f"adaptive.{objective}.n_simulations"] = info.get("n_infill", 0)
    summary = results.alpha_sweep_summary or {}
    if summary.get("hypervolume") is not None:
        metrics["alpha_sweep.hypervolume"] = summary["hypervolume"]
    return metrics


class TrackStage(Stage):
    name = "track"
    uses_run = True
    timer = "track"
    requires = ("results",)

    def run(self, ctx: StageContext, inputs: Mapping[str, Any]) -> TrackOutput:
        t, info, study = ctx.tracker, ctx.run, ctx.study
        results: StudyResults = inputs["results"].results
        run = info.run_id
        t.log_params(run, run_params(ctx, results))
        t.log_metrics(run, run_metrics(results))
        # The loop's convergence as a chart in MLflow: the step is the simulation count.
        for objective, steps in adaptive_steps(results).items():
            t.log_metric_history(run, f"adaptive.{objective}.best_feasible", steps)
        t.set_tags(run, {"doeflow.infeasible": ",".join(results.infeasible) or "none"})
        t.set_tags(run, {tag: str(results.simulator[k]) for k, tag in MODEL_TAGS.items() if results.simulator.get(k)})
        # Artifacts: the study file, tables and results (the report follows in ``publish``).
        out = ctx.out_dir
        t.log_artifact(run, ctx.state_dir / "study.toml")
        for name in inputs["results"].files:
            t.log_artifact(run, out / name)
        doe_table = pd.read_csv(out / "design.csv")
        t.log_table(run, doe_table.drop(columns=["error"]), "doe_points.json")
        datasets = {"doe": (doe_table.drop(columns=["error"]), "training")}
        if (out / "holdout.csv").exists():
            datasets["holdout"] = (pd.read_csv(out / "holdout.csv").drop(columns=["error"]), "evaluation")
        if "adaptive.csv" in inputs["results"].files:  # written by this run (an earlier run's is removed)
            datasets["adaptive"] = (pd.read_csv(out / "adaptive.csv"), "infill")
        t.log_datasets(run, datasets)
        # Child runs: every compared design, optimum and sweep point, once per name per parent.
        children = _children(results)
        if study.tracking.point_runs:
            children.update(_point_runs(ctx, doe_table))
        sync_children(t, info, children)
        return TrackOutput(run, len(children))


@dataclass(frozen=True)
class PublishOutput:
    run_id: str
    n_artifacts: int


class PublishStage(Stage):
    """The report and its figures in the run, and the run's ``doeflow.status`` tag.

    A stage of its own, after the report: ``track`` runs before the report, so the
    tracking process logs the results while the report's figures are drawn.
    """

    name = "publish"
    uses_run = True
    timer = "track"
    requires = ("results", "track", "report")

    def run(self, ctx: StageContext, inputs: Mapping[str, Any]) -> PublishOutput:
        t, run = ctx.tracker, ctx.run.run_id
        results: StudyResults = inputs["results"].results
        report = inputs.get("report")
        n_warnings = len(results.warnings) + (len(report.warnings) if report is not None else 0)
        t.set_tags(run, {"doeflow.status": "ok" if not n_warnings else f"{n_warnings} warning(s)"})
        logged = 0
        if report is not None and report.path is not None:
            t.log_artifact(run, report.path)
            logged += 1
            figures = ctx.out_dir / "figures"
            if figures.is_dir():
                for fig in sorted(figures.iterdir()):
                    t.log_artifact(run, fig, "figures")
                    logged += 1
        return PublishOutput(run, logged)


def _children(results: StudyResults) -> dict[str, tuple[dict, dict, dict]]:
    """``name -> (params, metrics, tags)`` in display order: the baseline, compared designs,
    optima and direct optima, then the sweep points (named ``α=...``, so they also sort
    after every design by name).

    Every child has the same metric names (the simulator's metrics and, with a baseline,
    ``improvement_pct.RESPONSE``), so MLflow's chart and compare views show all of them;
    surrogate predictions, which not every design has, are tags.
    """
    names = sorted({m for d in results.designs.values() for m in (d.metrics or {})}
                   | {m for p in results.alpha_sweep for m in (p.metrics or {})})
    base = (results.designs.get(results.baseline).metrics or {}) if results.baseline in results.designs else None

    def metrics_of(metrics: Mapping[str, float] | None) -> dict[str, float]:
        metrics = metrics or {}
        out = {m: metrics[m] for m in names if metrics.get(m) is not None}
        if base is not None:
            for r in results.responses:
                value = improvement(base.get(r), metrics.get(r))
                if value is not None:
                    out[f"improvement_pct.{r}"] = value
        return out

    def predicted_tags(predicted: Mapping[str, float] | None) -> dict[str, str]:
        return {f"doeflow.predicted.{k}": f"{v:.9g}" for k, v in (predicted or {}).items()}

    wanted: dict[str, tuple[dict, dict, dict]] = {}
    for name, entry in results.designs.items():
        if not entry.params:
            continue
        kind = "optimum" if name.startswith(("optimal-", "direct-", "adaptive-")) else "design"
        role = "direct" if name.startswith("direct-") else "adaptive" if name.startswith("adaptive-") else kind
        wanted[name] = ({**entry.params, "layout": entry.layout}, metrics_of(entry.metrics),
                        {"doeflow.kind": kind, "doeflow.role": role, "doeflow.design": name,
                         **predicted_tags(entry.predicted)})
    for point in results.alpha_sweep:
        wanted[f"α={point.alpha:.2f}"] = ({**point.params, "alpha": point.alpha}, metrics_of(point.metrics),
                                          {"doeflow.kind": "sweep", "doeflow.role": "sweep",
                                           **predicted_tags(point.predicted)})
    return wanted


def _point_runs(ctx: StageContext, doe_table: pd.DataFrame) -> dict[str, tuple[dict, dict, dict]]:
    """One child per DOE point (``[tracking] point_runs``)."""
    factor_names = list(ctx.space.names)
    wanted = {}
    for row in doe_table.to_dict("records"):
        params_row = {k: row[k] for k in factor_names}
        child_metrics = {k: v for k, v in row.items() if k not in factor_names and k not in ("run", "error")}
        wanted[f"doe-{row['run']}"] = (params_row, child_metrics,
                                       {"doeflow.kind": "doe-point", "doeflow.role": "doe-point"})
    return wanted
