"""Running a study: the stages, results.json, tracking and the summary.

Stages, in order (each timed; the names are the benchmark's):

``doe``       the DOE (model-aware columns for orthogonal arrays) and the hold-out design
``simulate``  every DOE and hold-out point (through the point store)
``fit``       surrogates per response and kind, with diagnostics; DOE ranges
``optimise``  per objective: surrogate optimum with refinement and certificate, and the
              direct optimum on the simulator
``sweep``     the alpha sweep on the surrogates
``confirm``   simulation of every sweep point and compared design
``track``     MLflow: parameters, metrics, artifacts, child runs
``report``    the HTML report
"""

from __future__ import annotations

import json
import math
import platform
import subprocess
import sys
import time
import warnings
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Mapping

import numpy as np
import pandas as pd

from doe import DesignSpace, make_design
from doe.diagnostics import d_efficiency
from doe.generators import GENERATORS, OrthogonalArrayGenerator
from doeflow import __version__
from doeflow.serialization import to_jsonable
from doeflow.errors import ConfigError, DesignError, DoeflowError, SimulationError, StudyError
from optimizers import (
    BatchEvaluator,
    Constraint,
    Problem,
    SurrogateResponse,
    WeightedResponse,
    alpha_sweep,
    certify,
    direct_optimize,
    lasso_select,
    refine,
)
from pipelines.config import DOE_RANGE, Study
from pipelines.executors import make_executor
from pipelines.simulation import SimulationService, SimulatorVariant
from pipelines.store import PointStore, RunState, atomic_write
from pipelines.tracking import MlflowTracker, RunInfo, flatten
from surrogates import GaussianProcessSurrogate, QuadraticSurrogate, diagnose

__all__ = ["RunOptions", "StudyOutcome", "plan_designs", "run_study", "default_out_dir"]

STATE_DIR = ".doeflow"


def default_out_dir(study: Study) -> Path:
    return Path("doeflow-out") / study.name


@dataclass
class RunOptions:
    out_dir: Path | None = None
    tracking_uri: str | None = None
    executor: str = "serial"
    workers: int | None = None
    dask_address: str | None = None
    resume: bool = False
    quiet: bool = False
    report: bool = True


@dataclass
class StudyOutcome:
    results: dict[str, Any]
    out_dir: Path
    run: RunInfo
    report_path: Path | None
    summary: str
    timings: dict[str, float]
    warnings: list[str]


# ---------------------------------------------------------------------------- designs


def plan_designs(study: Study):
    """The DOE and hold-out designs, checked against the surrogate model (no simulation).

    Raises
    ------
    DesignError
        When the DOE cannot estimate the polynomial surrogate.
    """
    model = study.surrogate_model()
    doe = study.doe
    cls = GENERATORS.lookup(doe.kind, "doe.kind")
    options = dict(doe.options)
    if issubclass(cls, OrthogonalArrayGenerator):
        options["model"] = model if "quadratic" in study.surrogates.kinds else None
        if options["model"] is None:
            options.pop("model")
    seed = doe.seed if doe.seed is not None else (study.study.seed if cls.seeded else None)
    try:
        design = make_design(study.space, doe.kind, n=doe.n, seed=seed, field="doe", **options)
    except DesignError as exc:
        raise DesignError(f"doe: {exc}") from None
    if "quadratic" in study.surrogates.kinds:
        rank, _ = d_efficiency(design.coded, model)
        if rank < model.n_terms:
            raise DesignError(
                f"doe: the {doe.kind} design ({design.n_runs} runs) cannot estimate the "
                f"{model.description(study.space.names)}: rank {rank} < {model.n_terms} terms"
            )
    holdout = None
    h = study.holdout
    if h is not None and h.enabled:
        hcls = GENERATORS.lookup(h.kind, "holdout.kind")
        hseed = h.seed if h.seed is not None else (study.study.seed + 1 if hcls.seeded else None)
        holdout = make_design(study.space, h.kind, n=h.n, seed=hseed, field="holdout", **h.options)
    return design, holdout


# ---------------------------------------------------------------------------- helpers


def _git_commit(path: Path) -> str | None:
    try:
        out = subprocess.run(["git", "-C", str(path), "rev-parse", "HEAD"], capture_output=True, text=True, timeout=5)
    except (OSError, subprocess.TimeoutExpired):
        return None
    return out.stdout.strip() if out.returncode == 0 else None


def _versions() -> dict[str, str]:
    from importlib import metadata

    out = {"python": platform.python_version()}
    for dist in ("numpy", "scipy", "pandas", "scikit-learn", "pyDOE3", "cvxpy", "mlflow", "matplotlib"):
        try:
            out[dist] = metadata.version(dist)
        except metadata.PackageNotFoundError:
            pass
    return out


def _improvement(base: float, value: float) -> float | None:
    if base is None or value is None or not math.isfinite(base) or base == 0:
        return None
    return 100.0 * (base - value) / abs(base)


def _study_diff(old: Mapping[str, Any], new: Mapping[str, Any]) -> list[str]:
    a, b = flatten(old), flatten(new)
    changes = []
    for key in sorted(set(a) | set(b)):
        if a.get(key) != b.get(key):
            changes.append(f"{key} ({a.get(key, '<absent>')!r} -> {b.get(key, '<absent>')!r})")
    return changes


class _Timer:
    def __init__(self) -> None:
        self.seconds: dict[str, float] = {}

    @contextmanager
    def stage(self, name: str):
        start = time.perf_counter()
        try:
            yield
        finally:
            self.seconds[name] = self.seconds.get(name, 0.0) + time.perf_counter() - start


# ---------------------------------------------------------------------------- the runner


class StudyRunner:
    """Runs the stages of one study into one output folder and one tracked run."""

    def __init__(self, study: Study, options: RunOptions, tracker=None) -> None:
        self.study = study
        self.options = options
        self.out_dir = Path(options.out_dir) if options.out_dir else default_out_dir(study)
        self.state_dir = self.out_dir / STATE_DIR
        self.tracker = tracker if tracker is not None else MlflowTracker(options.tracking_uri)
        self.timer = _Timer()
        self.warnings: list[str] = []
        self.space: DesignSpace = study.space
        self.simulator = study.simulator.build()
        self.fixed = dict(study.simulator.params)
        self.variant = self._variant(self.simulator, study.simulator.kwargs())

    # -- setup

    def _variant(self, simulator, settings) -> SimulatorVariant:
        batch = 1024 if hasattr(simulator, "mechanical_model") else 1
        return SimulatorVariant(simulator.model, settings, batch, tuple(simulator.metric_names), simulator.settings())

    def _prepare(self) -> RunState:
        """Check the output folder and the state for a fresh run or a resume (no side effects on error)."""
        state_file = self.state_dir / "state.json"
        state = RunState.load(state_file)
        has_run = state is not None or (self.state_dir / "points.jsonl").exists()
        if has_run and not self.options.resume:
            run = f" (MLflow run {state.run_id})" if state and state.run_id else ""
            raise ConfigError(
                f"--out: {self.out_dir} holds an earlier run{run}; use --resume to continue it or choose another --out"
            )
        if self.options.resume and state is not None:
            if state.study_digest != self.study.digest:
                import tomllib

                changes = _study_diff(tomllib.loads(state.study_text), self.study.canonical())
                raise ConfigError(
                    "--resume: the study file changed since the run started: " + "; ".join(changes[:8])
                    + ("; ..." if len(changes) > 8 else "") + " (run without --resume into another --out)"
                )
            return state
        return RunState(self.study.name, self.study.digest, self.study.source)

    def _open_run(self, state: RunState) -> RunInfo:
        tags = {
            "doeflow.version": __version__,
            "doeflow.study": self.study.name,
            **{f"version.{k}": v for k, v in _versions().items()},
        }
        if self.study.path:
            commit = _git_commit(Path(self.study.path).resolve().parent)
            if commit:
                tags["git.commit"] = commit
        resume_id = None
        if self.options.resume and state.run_id:
            status = self.tracker.status(state.run_id)
            if status == "RUNNING":
                # Left RUNNING by a hard kill: close it as FAILED before this attempt.
                self.tracker.close(state.run_id, "FAILED")
                self.warnings.append(f"MLflow run {state.run_id} was left RUNNING (killed); closed as FAILED, resuming")
            if status is not None:
                resume_id = state.run_id
        info = self.tracker.open(self.study.experiment, self.study.name, tags, resume_id)
        state.run_id, state.experiment_id, state.tracking_uri = info.run_id, info.experiment_id, info.tracking_uri
        state.status = "RUNNING"
        state.attempts.append({"started": time.strftime("%Y-%m-%dT%H:%M:%S"), "executor": self.options.executor})
        state.save(self.state_dir / "state.json")
        atomic_write(self.state_dir / "study.toml", self.study.source)
        return info

    # -- main

    def run(self) -> StudyOutcome:
        state = self._prepare()
        with self.timer.stage("doe"):
            design, holdout = plan_designs(self.study)
        # Every input is checked before anything is written or tracked (the executor is
        # only configured here; it starts workers on first use).
        executor = make_executor(self.options.executor, self.options.workers, self.options.dask_address)
        with self.timer.stage("track"):
            self.tracker.check()  # an unreachable store fails here, before anything is written
            self.state_dir.mkdir(parents=True, exist_ok=True)
            info = self._open_run(state)
        store = PointStore(self.state_dir / "points.jsonl")
        progress = not self.options.quiet and sys.stderr.isatty()
        self.service = SimulationService(store, executor, self.study.study.on_error, self.study.study.timeout, progress)
        status = "FAILED"
        try:
            with executor:
                results = self._stages(design, holdout, info)
            report_path = self._finish(results, info)
            self.tracker.close(info.run_id, "FINISHED")
            status = "FINISHED"
        except KeyboardInterrupt:
            status = "KILLED"
            raise
        finally:
            state.status = status
            state.save(self.state_dir / "state.json")
            if status != "FINISHED":
                try:
                    self.tracker.close(info.run_id, status)
                except DoeflowError:
                    pass  # the store itself may be what failed; the state file says FAILED
        summary = self._summary(results, info, report_path)
        return StudyOutcome(results, self.out_dir, info, report_path, summary, dict(self.timer.seconds), self.warnings)

    def _simulate_points(self, points: pd.DataFrame, stage: str, variant: SimulatorVariant | None = None):
        rows = [{**self.fixed, **row} for row in points.to_dict("records")]
        return self.service.run(variant or self.variant, rows, stage)

    def _stages(self, design, holdout, info: RunInfo) -> dict[str, Any]:
        study = self.study
        with self.timer.stage("simulate"):
            doe_records = self._simulate_points(design.points, "doe")
            hold_records = self._simulate_points(holdout.points, "holdout") if holdout is not None else []
        metric_names = list(self.variant.metric_names) or sorted(
            {k for r in doe_records if r.ok for k in r.metrics}
        )
        doe_metrics = SimulationService.frame(doe_records, metric_names)
        ok = np.array([r.ok for r in doe_records])
        X, Y = design.points[ok].reset_index(drop=True), doe_metrics[ok].reset_index(drop=True)
        for name in study.responses:
            if name not in Y.columns:
                raise StudyError(f"the simulator returned no metric {name!r}; it returned {', '.join(Y.columns)}")
        if not ok.all():
            self.warnings.append(f"{int((~ok).sum())} DOE point(s) failed and were skipped")
        hold_ok = np.array([r.ok for r in hold_records], dtype=bool)
        Xh = holdout.points[hold_ok].reset_index(drop=True) if holdout is not None else None
        Yh = SimulationService.frame(hold_records, metric_names)[hold_ok].reset_index(drop=True) if holdout is not None else None

        with self.timer.stage("fit"):
            models, diagnostics, sparse = self._fit_all(X, Y, Xh, Yh)
            ranges = {r: (float(Y[r].min()), float(Y[r].max())) for r in study.responses}

        designs: dict[str, Any] = {}
        with self.timer.stage("optimise"):
            optima = {obj.name: self._optimise(obj, models, X, Y, ranges) for obj in study.objectives}
            for obj in study.objectives:
                designs[f"optimal-{obj.name}"] = optima[obj.name]["design"]
            if study.optimizer.direct.enabled:
                for obj in study.objectives:
                    designs[f"direct-{obj.name}"] = self._direct(obj, X, Y, ranges, optima[obj.name])

        sweep_entries, sweep_summary = [], None
        if study.alpha_sweep is not None:
            with self.timer.stage("sweep"):
                sweep = self._sweep(models, X, ranges)
            with self.timer.stage("confirm"):
                sweep_entries, sweep_summary = self._confirm_sweep(sweep, models)
        with self.timer.stage("confirm"):
            for compared in study.designs:
                designs[compared.name] = self._compare(compared, models)

        with self.timer.stage("confirm"):
            self.traces = self._traces(designs)

        base = designs.get("base")
        for name, entry in designs.items():
            if base is not None and entry.get("metrics"):
                entry["improvement_vs_base"] = {
                    m: _improvement(base["metrics"].get(m), v) for m, v in entry["metrics"].items()
                }
        references = self._references(designs)
        doe_table = pd.concat([design.points, doe_metrics], axis=1)
        doe_table.insert(0, "run", np.arange(1, len(doe_table) + 1))
        doe_table["error"] = [r.error or "" for r in doe_records]
        self.doe_table = doe_table
        if holdout is not None:
            hold_table = pd.concat([holdout.points, SimulationService.frame(hold_records, metric_names)], axis=1)
            hold_table["error"] = [r.error or "" for r in hold_records]
            self.holdout_table = hold_table
        else:
            self.holdout_table = None

        results = {
            "study": {
                "name": study.name, "description": study.study.description, "seed": study.study.seed,
                "file": study.path, "digest": study.digest, "doeflow_version": __version__,
            },
            "mlflow": {"tracking_uri": info.tracking_uri, "experiment_id": info.experiment_id, "run_id": info.run_id},
            "simulator": {**self.simulator.settings(), "fixed_params": self.fixed,
                          "parameters": {n: s.default for n, s in self.simulator.parameters.items()}},
            "factors": self.space.to_dict(),
            "doe": {
                **design.settings, "n": design.n_runs, "n_failed": int((~ok).sum()),
                "diagnostics": design.diagnostics(study.surrogate_model()).to_dict(),
            },
            "holdout": None if holdout is None else {**holdout.settings, "n": holdout.n_runs,
                                                     "n_failed": int((~hold_ok).sum())},
            "responses": list(study.responses),
            "doe_range": {r: list(v) for r, v in ranges.items()},
            "surrogates": diagnostics,
            "sparse": sparse,
            "designs": designs,
            "alpha_sweep": sweep_entries,
            "alpha_sweep_summary": sweep_summary,
            "references": references,
            "simulations": {**self.service.counts, "failures": self.service.failures[:50]},
            "warnings": self.warnings,
        }
        return to_jsonable(results)

    # -- fitting

    def _bounds(self) -> np.ndarray:
        return np.column_stack([self.space.lows, self.space.highs])

    def _new_model(self, kind: str):
        s = self.study.surrogates
        if kind == "quadratic":
            return QuadraticSurrogate(
                form=s.quadratic.form, interaction_features=list(s.quadratic.interaction_features)
                if s.quadratic.interaction_features else None,
                on_rank_deficient="raise", input_bounds=self._bounds(),
            )
        return GaussianProcessSurrogate(
            kernel=s.gp.kernel, nu=s.gp.nu, noise=s.gp.noise, n_restarts_optimizer=s.gp.n_restarts_optimizer,
            alpha=s.gp.alpha, input_bounds=self._bounds(), random_state=self.study.study.seed,
        )

    def _fit_one(self, kind: str, X: pd.DataFrame, y: pd.Series, weights=None):
        model = self._new_model(kind)
        if kind == "gp" and len(X) > self.study.surrogates.gp.max_points:
            rng = np.random.default_rng(self.study.study.seed)
            keep = np.sort(rng.choice(len(X), self.study.surrogates.gp.max_points, replace=False))
            X, y = X.iloc[keep], y.iloc[keep]
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # GP optimiser convergence chatter
            try:
                if kind == "quadratic":
                    model.fit(X, y, sample_weight=weights)
                else:
                    model.fit(X, y)
            except DesignError as exc:
                raise StudyError(f"surrogate {kind} for {y.name}: {exc} (after failed points were skipped)") from None
        return model

    def _fit_all(self, X, Y, Xh, Yh):
        models: dict[str, dict[str, Any]] = {}
        diagnostics: dict[str, dict[str, Any]] = {}
        sparse: dict[str, Any] = {}
        for response in self.study.responses:
            models[response], diagnostics[response] = {}, {}
            for kind in self.study.surrogates.kinds:
                model = self._fit_one(kind, X, Y[response])
                models[response][kind] = model
                report = diagnose(model, X, Y[response], Xh, None if Yh is None else Yh[response])
                entry = report.to_dict()
                entry["fitted"] = {"simulated": Y[response].tolist(), "predicted": model.predict(X).tolist()}
                if Xh is not None and len(Xh):
                    entry["holdout"] = {"simulated": Yh[response].tolist(), "predicted": model.predict(Xh).tolist()}
                if kind == "quadratic":
                    entry["equation"] = model.equation(response)
                    entry["coefficients_natural"] = model.coefficients("natural")
                if kind == "gp":
                    entry["length_scales"] = model.length_scales_.tolist()
                    if len(X) > self.study.surrogates.gp.max_points:
                        entry["notes"] = entry["notes"] + [
                            f"fitted on a random subset of {self.study.surrogates.gp.max_points} of {len(X)} points"
                        ]
                diagnostics[response][kind] = entry
            if self.study.surrogates.sparse:
                q = self.study.surrogates.quadratic
                fit = lasso_select(X, Y[response], q.form, list(q.interaction_features) if q.interaction_features else None,
                                   self._bounds(), Xh, None if Yh is None else Yh[response])
                sparse[response] = fit.to_dict()
        return models, diagnostics, sparse

    # -- optimisation

    def _problem(self, objective, models: Mapping[str, Any], ranges, space: DesignSpace | None = None) -> Problem:
        space = space or self.space
        r = SurrogateResponse(objective.response, models[objective.response], space)
        target = r if objective.sense == "min" else WeightedResponse(objective.response, ((-1.0, r, 0.0, 1.0),))
        constraints = [
            Constraint(SurrogateResponse(c.response, models[c.response], space), *self._bounds_of(c, ranges))
            for c in objective.constraints
        ]
        return Problem(space, target, tuple(constraints), objective.name)

    @staticmethod
    def _bounds_of(constraint, ranges) -> tuple[float | None, float | None]:
        lo, hi = constraint.lower, constraint.upper
        lo = ranges[constraint.response][0] if lo == DOE_RANGE else lo
        hi = ranges[constraint.response][1] if hi == DOE_RANGE else hi
        return lo, hi

    def _simulate_fn(self, stage: str, strict: bool = True):
        """``points -> metrics`` for the optimisers; with ``strict=False`` failed points are NaN rows."""

        def simulate(points: pd.DataFrame) -> pd.DataFrame:
            records = self._simulate_points(points[list(self.space.names)], stage)
            bad = [r for r in records if not r.ok]
            if bad and strict:
                raise SimulationError(f"{stage}: simulation failed at {bad[0].params}: {bad[0].error}")
            return SimulationService.frame(records, list(self.variant.metric_names) or None)

        return simulate

    @property
    def skipping(self) -> bool:
        return self.study.study.on_error == "skip"

    def _full_params(self, x: Mapping[str, float], simulator=None) -> dict[str, float]:
        """Every parameter of ``simulator`` (default the study's): defaults, fixed values, then ``x``."""
        specs = (simulator or self.simulator).parameters
        defaults = {n: s.default for n, s in specs.items() if s.default is not None}
        return {**defaults, **self.fixed, **{k: float(v) for k, v in x.items()}}

    def _optimise(self, objective, models, X, Y, ranges) -> dict[str, Any]:
        study = self.study
        kind = study.surrogates.use
        use = {r: models[r][kind] for r in study.responses}
        check = [objective.response] + [c.response for c in objective.constraints]
        opt = study.optimizer
        options = {"method": opt.method, "n_starts": opt.n_starts}

        def fit(X_, Y_, weights):
            return {r: (self._fit_one(kind, X_, Y_[r], weights) if r in check else use[r]) for r in study.responses}

        try:
            refinement = refine(
                self.space, X, Y, fit, lambda m: self._problem(objective, m, ranges),
                self._simulate_fn("refine", strict=not self.skipping), check,
                tolerance=opt.refine.tolerance, max_iter=opt.refine.max_iter if opt.refine.enabled else 0,
                n_local=opt.refine.n_local, radius=opt.refine.radius, seed=study.study.seed, optimize_options=options,
            )
        except (SimulationError, StudyError) as exc:
            if not self.skipping:
                raise
            # A result, not a crash: the optimum could not be confirmed.
            message = f"not confirmed: {exc}"
            self.warnings.append(f"optimal-{objective.name}: {message}")
            return {"design": {"layout": getattr(self.simulator, "layout", None), "params": None, "metrics": None,
                               "optimizer": {"success": False, "message": message, "refinement": {"points_added": 0}}},
                    "result": None, "models": use, "success": False}
        result = refinement.result
        final_models = refinement.models
        confirmation = refinement.confirmation
        problem = self._problem(objective, final_models, ranges)
        certificate = None
        if opt.certify:
            certificate = certify(problem, result) if kind == "quadratic" else None
            if certificate is None:
                certificate_dict = {"applies": False, "method": "none",
                                    "message": "certificates need polynomial surrogates (surrogates.use = \"quadratic\")"}
            else:
                certificate_dict = certificate.to_dict()
        else:
            certificate_dict = None
        simulated = dict(confirmation.simulated)
        violations = self._violations(objective, simulated, ranges)
        tolerance = opt.refine.tolerance if opt.refine.enabled else 1e-3
        success, message = result.success, result.message
        infeasible = [v for v in violations if v["relative"] > tolerance]
        if result.success and infeasible:
            success = False
            worst = max(infeasible, key=lambda v: v["relative"])
            message = (f"infeasible after simulation: {worst['constraint']} (simulated {worst['value']:.6g}, "
                       f"{100 * worst['relative']:.2g} % outside)")
            self.warnings.append(f"optimal-{objective.name}: {message}")
        elif not result.success:
            self.warnings.append(f"optimal-{objective.name}: {result.message}")
        if not refinement.converged and opt.refine.enabled:
            self.warnings.append(f"optimal-{objective.name}: {refinement.message}")
        predicted = {r: float(final_models[r].predict(pd.DataFrame([result.x]))[0]) for r in study.responses}
        optimizer = {
            **result.to_dict(), "success": success, "message": message, "surrogate": kind,
            "certificate": certificate_dict,
            "confirmation_error": confirmation.relative_error,
            "constraint_check": violations,
            "refinement": {
                "enabled": opt.refine.enabled, "converged": refinement.converged, "message": refinement.message,
                "tolerance": opt.refine.tolerance, "points_added": refinement.n_added,
                "iterations": [
                    {"iteration": s.iteration, "x": s.x, "predicted": s.predicted, "simulated": s.simulated,
                     "error": s.error, "n_points": s.n_points} for s in refinement.steps
                ],
            },
        }
        design = {
            "layout": getattr(self.simulator, "layout", None),
            "params": self._full_params(result.x),
            "metrics": simulated,
            "predicted": predicted,
            "optimizer": optimizer,
        }
        return {"design": design, "result": result, "models": final_models, "success": success}

    def _violations(self, objective, metrics, ranges) -> list[dict[str, Any]]:
        out = []
        for c in objective.constraints:
            lo, hi = self._bounds_of(c, ranges)
            value = metrics[c.response]
            for side, bound in (("lower", lo), ("upper", hi)):
                if bound is None:
                    continue
                excess = (bound - value) if side == "lower" else (value - bound)
                out.append({
                    "constraint": f"{c.response} {'>=' if side == 'lower' else '<='} {bound:.6g}",
                    "value": value, "bound": bound, "satisfied": excess <= 0,
                    "relative": max(excess, 0.0) / max(abs(bound), 1e-300),
                })
        return out

    def _direct(self, objective, X, Y, ranges, optimum) -> dict[str, Any]:
        evaluator = BatchEvaluator(self._simulate_fn("direct"), self.space)
        response = evaluator.response(objective.response)
        target = response if objective.sense == "min" else WeightedResponse(objective.response, ((-1.0, response, 0.0, 1.0),))
        constraints = tuple(
            Constraint(evaluator.response(c.response), *self._bounds_of(c, ranges)) for c in objective.constraints
        )
        problem = Problem(self.space, target, constraints, f"direct-{objective.name}")
        starts = [optimum["result"].x] if optimum["result"] is not None else []
        # Best feasible DOE point as a second start.
        feasible = np.ones(len(X), dtype=bool)
        for c in objective.constraints:
            lo, hi = self._bounds_of(c, ranges)
            if lo is not None:
                feasible &= Y[c.response].to_numpy() >= lo
            if hi is not None:
                feasible &= Y[c.response].to_numpy() <= hi
        values = Y[objective.response].to_numpy() * (1 if objective.sense == "min" else -1)
        candidates = np.flatnonzero(feasible) if feasible.any() else np.arange(len(X))
        extra = max(0, self.study.optimizer.direct.n_starts - len(starts))
        for i in candidates[np.argsort(values[candidates])][:extra]:
            starts.append({k: float(v) for k, v in X.iloc[i].items()})
        try:
            result = direct_optimize(problem, evaluator, starts, method=self.study.optimizer.method,
                                     maxiter=self.study.optimizer.direct.maxiter)
        except (SimulationError, StudyError) as exc:
            if not self.skipping:
                raise
            self.warnings.append(f"direct-{objective.name}: {exc}")
            return {"layout": getattr(self.simulator, "layout", None), "params": None, "metrics": None,
                    "optimizer": {"success": False, "message": str(exc)}}
        metrics = evaluator.metrics(np.array(result.x_coded)[None, :])[0]
        confirmed = optimum["result"] is not None and optimum["design"]["metrics"]
        surrogate_x = np.array(optimum["result"].x_coded) if confirmed else None
        surrogate_fun = optimum["design"]["metrics"][objective.response] if confirmed else None
        gap = _improvement(surrogate_fun, metrics[objective.response]) if confirmed and objective.sense == "min" else None
        if not result.success:
            self.warnings.append(f"direct-{objective.name}: {result.message}")
        optimizer = {
            **result.to_dict(),
            "n_simulations": result.extra.get("n_simulations"),
            "distance_to_surrogate_optimum": None if surrogate_x is None else float(
                np.linalg.norm(np.array(result.x_coded) - surrogate_x)),
            "improvement_over_surrogate_optimum_pct": gap,
            "surrogate_optimum_simulations": optimum["design"]["optimizer"]["refinement"]["points_added"],
        }
        return {"layout": getattr(self.simulator, "layout", None), "params": self._full_params(result.x),
                "metrics": metrics, "optimizer": optimizer}

    # -- sweep and comparisons

    def _sweep(self, models, X, ranges):
        study = self.study
        kind = study.surrogates.use
        use = {r: models[r][kind] for r in study.responses}
        a, b = (study.objective(n) for n in study.alpha_sweep.objectives)
        constraints = []
        seen = set()
        for obj in (a, b):
            for c in obj.constraints:
                key = (c.response, c.lower, c.upper)
                if key not in seen:
                    seen.add(key)
                    constraints.append(c)
        merged = type(a)(a.name, a.response, a.sense, tuple(constraints))
        problem = self._problem(merged, use, ranges)
        f2 = SurrogateResponse(b.response, use[b.response], self.space)
        f2 = f2 if b.sense == "min" else WeightedResponse(b.response, ((-1.0, f2, 0.0, 1.0),))
        return alpha_sweep(problem, f2, study.alpha_sweep.alphas, n_starts=study.alpha_sweep.n_starts,
                           seed=study.study.seed, doe_points=X, method=study.optimizer.method), use

    def _confirm_sweep(self, sweep_and_models, models):
        sweep, use = sweep_and_models
        points = pd.DataFrame([p.x for p in sweep.points])[list(self.space.names)]
        records = self._simulate_points(points, "sweep")
        entries = []
        for p, record in zip(sweep.points, records):
            predicted = {r: float(use[r].predict(pd.DataFrame([p.x]))[0]) for r in self.study.responses}
            entries.append({
                "alpha": p.alpha, "params": self._full_params(p.x),
                "metrics": record.metrics if record.ok else None, "predicted": predicted,
                "success": p.success, "dominated": p.dominated, "duplicate_of": p.duplicate_of,
                "error": record.error,
            })
        summary = {
            "objectives": list(sweep.objectives), "utopia": list(sweep.utopia), "nadir": list(sweep.nadir),
            "reference_point": list(sweep.reference), "hypervolume": sweep.hypervolume,
            "gaps": [list(g) for g in sweep.gaps], "notes": list(sweep.notes),
            "normalisation": "fi~ = (fi - fi(utopia)) / (fi(nadir) - fi(utopia)) from the two single-objective optima",
        }
        # Hypervolume of the simulated (confirmed) points against the same reference.
        from optimizers import hypervolume_2d

        names = [self.study.objective(n).response for n in self.study.alpha_sweep.objectives]
        sim = np.array([[e["metrics"][names[0]], e["metrics"][names[1]]] for e in entries if e["metrics"]])
        summary["hypervolume_simulated"] = hypervolume_2d(sim, sweep.reference) if len(sim) else None
        return entries, summary

    def _compare(self, compared, models) -> dict[str, Any]:
        override = {"layout": compared.layout} if compared.layout else {}
        simulator = self.study.simulator.build(**override)
        variant = self._variant(simulator, self.study.simulator.kwargs(**override))
        params = self._full_params(compared.params, simulator)
        records = self.service.run(variant, [params], f"design {compared.name}")
        entry = {"layout": getattr(simulator, "layout", None), "params": params,
                 "metrics": records[0].metrics if records[0].ok else None}
        if records[0].error:
            entry["error"] = records[0].error
        same_model = getattr(simulator, "layout", None) == getattr(self.simulator, "layout", None)
        point = {n: params[n] for n in self.space.names}
        if same_model and self.space.contains(pd.DataFrame([point])).all():
            kind = self.study.surrogates.use
            entry["predicted"] = {r: float(models[r][kind].predict(pd.DataFrame([point]))[0]) for r in self.study.responses}
        return entry

    def _trace_outputs(self, simulator) -> list[str]:
        """Time outputs behind the modelled responses (rms_zs -> zs), for the report."""
        outputs = list(getattr(simulator, "output_names", ()))
        wanted = []
        for response in self.study.responses:
            base = response.split("_", 1)[1] if response.startswith(("rms_", "peak_")) else response
            if base in outputs and base not in wanted:
                wanted.append(base)
        return wanted

    def _traces(self, designs) -> dict[str, pd.DataFrame] | None:
        """Time histories and frequency responses of every design with parameters (LTI models).

        Simulated here, in the pipeline, so the report only reads them.
        """
        if not hasattr(self.simulator, "frequency_response"):
            return None
        time_frames, freq_frames = [], []
        freqs = np.linspace(0.1, 30.0, 300)
        for name, entry in designs.items():
            if not entry.get("params"):
                continue
            layout = entry.get("layout")
            simulator = self.study.simulator.build(**({"layout": layout} if layout and layout != self.simulator.layout else {}))
            outputs = self._trace_outputs(simulator)
            if not outputs:
                continue
            params = {k: v for k, v in entry["params"].items() if k in simulator.parameters}
            result = simulator.simulate(params)
            step = max(1, len(result.time) // 2000)
            frame = pd.DataFrame({"design": name, "time": result.time[::step]})
            for out in outputs:
                frame[out] = result.outputs[out][::step]
            time_frames.append(frame)
            roads = [i for i, r in enumerate(simulator.roads) if r is not None]
            response = simulator.frequency_response(params, freqs, outputs)
            column = roads[0] if roads else 0
            f = pd.DataFrame({"design": name, "frequency_hz": freqs})
            for out in outputs:
                f[f"{out}_gain"] = np.abs(response[out][:, column])
                f[f"{out}_phase_deg"] = np.degrees(np.unwrap(np.angle(response[out][:, column])))
            freq_frames.append(f)
        if not time_frames:
            return None
        return {"timeseries": pd.concat(time_frames, ignore_index=True),
                "frequency": pd.concat(freq_frames, ignore_index=True)}

    def _references(self, designs) -> list[dict[str, Any]]:
        rows = []
        for ref in self.study.references:
            design = designs.get(ref.design) or {}
            value = (design.get("metrics") or {}).get(ref.metric)
            if ref.kind == "improvement":
                base = (designs.get(ref.baseline) or {}).get("metrics") or {}
                ours = _improvement(base.get(ref.metric), value) if value is not None else None
            else:
                ours = value
            rows.append({
                "label": ref.label, "source": ref.source, "kind": ref.kind, "metric": ref.metric,
                "design": ref.design, "baseline": ref.baseline, "published": ref.published, "doeflow": ours,
                "difference": None if ours is None else ours - ref.published,
            })
        return rows

    # -- outputs and tracking

    def _finish(self, results: dict[str, Any], info: RunInfo) -> Path | None:
        out = self.out_dir
        out.mkdir(parents=True, exist_ok=True)
        atomic_write(out / "design.csv", self.doe_table.to_csv(index=False))
        if self.holdout_table is not None:
            atomic_write(out / "holdout.csv", self.holdout_table.to_csv(index=False))
        if getattr(self, "traces", None):
            for name, frame in self.traces.items():
                atomic_write(out / f"{name}.csv", frame.to_csv(index=False))
        results["timings"] = dict(self.timer.seconds)
        atomic_write(out / "results.json", json.dumps(results, indent=2, allow_nan=False))
        report_path = None
        if self.options.report:
            with self.timer.stage("report"):
                from reports import write_report

                report_path = write_report(results, out)
        with self.timer.stage("track"):
            self._track(results, info, report_path)
        # The final timings include tracking and the report.
        results["timings"] = dict(self.timer.seconds)
        atomic_write(out / "results.json", json.dumps(results, indent=2, allow_nan=False))
        return report_path

    def _track(self, results, info: RunInfo, report_path: Path | None) -> None:
        t = self.tracker
        run = info.run_id
        study = self.study
        params: dict[str, Any] = {"study.seed": study.study.seed, "study.on_error": study.study.on_error}
        for name, f in results["factors"].items():
            params[f"factor.{name}.low"] = f["low"]
            params[f"factor.{name}.high"] = f["high"]
        doe = results["doe"]
        params.update({"doe.kind": doe["kind"], "doe.n": doe["n"]})
        for key in ("columns", "array", "criterion", "seed", "levels", "variant"):
            if key in doe:
                params[f"doe.{key}"] = doe[key]
        params.update({f"simulator.{k}": v for k, v in flatten(
            {k: v for k, v in results["simulator"].items() if k != "parameters"}).items()})
        params.update({
            "surrogates.kinds": ",".join(study.surrogates.kinds), "surrogates.use": study.surrogates.use,
            "surrogates.form": study.surrogates.quadratic.form,
            "surrogates.interaction_features": ",".join(study.surrogates.quadratic.interaction_features or ()),
            "optimizer.method": study.optimizer.method, "optimizer.n_starts": study.optimizer.n_starts,
            "optimizer.refine.tolerance": study.optimizer.refine.tolerance,
        })
        t.log_params(run, params)
        metrics: dict[str, float] = {}
        for response, kinds in results["surrogates"].items():
            for kind, d in kinds.items():
                for key in ("r2", "q2_loo", "rmse_holdout", "max_error_holdout", "adj_r2"):
                    if d.get(key) is not None:
                        metrics[f"surrogate.{response}.{kind}.{key}"] = d[key]
        for name, entry in results["designs"].items():
            for m, v in (entry.get("metrics") or {}).items():
                if v is not None:
                    metrics[f"{name}.{m}"] = v
            for m, v in (entry.get("improvement_vs_base") or {}).items():
                if v is not None and m in study.responses:
                    metrics[f"{name}.improvement_pct.{m}"] = v
            opt = entry.get("optimizer")
            if opt and opt.get("kkt_residual") is not None:
                metrics[f"{name}.kkt_residual"] = opt["kkt_residual"]
                cert = opt.get("certificate") or {}
                if cert.get("gap") is not None:
                    metrics[f"{name}.certified_gap"] = cert["gap"]
        for response, fit in (results.get("sparse") or {}).items():
            metrics[f"sparse.{response}.n_terms"] = fit["n_terms"]
            if fit.get("rmse_holdout") is not None:
                metrics[f"sparse.{response}.rmse_holdout"] = fit["rmse_holdout"]
        summary = results.get("alpha_sweep_summary") or {}
        if summary.get("hypervolume") is not None:
            metrics["alpha_sweep.hypervolume"] = summary["hypervolume"]
        t.log_metrics(run, metrics)
        t.set_tags(run, {"doeflow.status": "ok" if not self.warnings else f"{len(self.warnings)} warning(s)"})
        # Artifacts: the study file, tables, results, report, figures.
        for path in [self.state_dir / "study.toml", self.out_dir / "design.csv", self.out_dir / "results.json"]:
            t.log_artifact(run, path)
        for extra in ("holdout.csv", "timeseries.csv", "frequency.csv"):
            if (self.out_dir / extra).exists():
                t.log_artifact(run, self.out_dir / extra)
        if report_path is not None:
            t.log_artifact(run, report_path)
            figures = self.out_dir / "figures"
            if figures.is_dir():
                for fig in sorted(figures.iterdir()):
                    t.log_artifact(run, fig, "figures")
        t.log_table(run, self.doe_table.drop(columns=["error"]), "doe_points.json")
        # Child runs: every compared design, optimum and sweep point (idempotent on resume).
        t.delete_children(info)
        factor_names = list(self.space.names)
        for name, entry in results["designs"].items():
            if not entry.get("params"):
                continue
            kind = "optimum" if name.startswith(("optimal-", "direct-")) else "design"
            child_metrics = dict(entry.get("metrics") or {})
            child_metrics.update({f"predicted.{k}": v for k, v in (entry.get("predicted") or {}).items()})
            t.child(info, name, {**entry["params"], "layout": entry.get("layout")}, child_metrics,
                    {"doeflow.kind": kind, "doeflow.design": name})
        for point in results["alpha_sweep"]:
            child_metrics = dict(point.get("metrics") or {})
            child_metrics.update({f"predicted.{k}": v for k, v in point["predicted"].items()})
            t.child(info, f"alpha={point['alpha']:.2f}", {**point["params"], "alpha": point["alpha"]}, child_metrics,
                    {"doeflow.kind": "sweep"})
        if study.tracking.point_runs:
            for row in self.doe_table.to_dict("records"):
                params_row = {k: row[k] for k in factor_names}
                child_metrics = {k: v for k, v in row.items() if k not in factor_names and k not in ("run", "error")}
                t.child(info, f"doe-{row['run']}", params_row, child_metrics, {"doeflow.kind": "doe-point"})

    def _summary(self, results, info: RunInfo, report_path: Path | None) -> str:
        lines = []
        doe = results["doe"]
        cols = f", columns {', '.join(map(str, doe['columns']))}" if doe.get("columns") else ""
        hold = results.get("holdout")
        lines.append(f"study {self.study.name}: {doe['n']} {doe['kind']} runs{cols}"
                     + (f" + {hold['n']} hold-out" if hold else ""))
        sims = results["simulations"]
        lines.append(f"simulations: {sims['simulated']} new, {sims['cached']} from the store, {sims['failed']} failed")
        lines.append("surrogates (R^2 / Q^2 LOO / hold-out RMSE):")
        for response, kinds in results["surrogates"].items():
            parts = []
            for kind, d in kinds.items():
                def f(v, fmt):
                    return "n/a" if v is None else format(v, fmt)
                parts.append(f"{kind} {f(d.get('r2'), '.4f')} / {f(d.get('q2_loo'), '.4f')} / {f(d.get('rmse_holdout'), '.3g')}")
            lines.append(f"  {response:<28} " + "   ".join(parts))
        lines.append("designs (simulated; % improvement vs base):")
        responses = list(self.study.responses)
        for name, entry in results["designs"].items():
            metrics = entry.get("metrics") or {}
            imp = entry.get("improvement_vs_base") or {}
            cells = []
            for r in responses:
                if r in metrics and metrics[r] is not None:
                    pct = imp.get(r)
                    cells.append(f"{r} {metrics[r]:.5g}" + ("" if pct is None else f" ({pct:+.2f} %)"))
            status = ""
            opt = entry.get("optimizer")
            if opt is not None:
                status = "  ok" if opt.get("success") else f"  FAILED: {opt.get('message')}"
                if name.startswith("optimal-"):
                    err = max((opt.get("confirmation_error") or {}).values(), default=None)
                    if err is not None:
                        status += f", confirmation error {100 * err:.2g} %"
                    gap = (opt.get("certificate") or {}).get("gap")
                    if gap is not None:
                        status += f", certified gap {100 * max(gap, 0.0):.2g} %"
                if name.startswith("direct-") and opt.get("n_simulations") is not None:
                    status += f", {opt['n_simulations']} simulations"
            lines.append(f"  {name:<28} " + "; ".join(cells) + status)
        if results.get("alpha_sweep"):
            s = results["alpha_sweep_summary"]
            lines.append(f"alpha sweep: {len(results['alpha_sweep'])} points, hypervolume {s['hypervolume']:.4g} "
                         f"(reference {', '.join(f'{v:.4g}' for v in s['reference_point'])})")
            for note in s["notes"]:
                lines.append(f"  note: {note}")
        if results["references"]:
            lines.append("beside the source's published numbers (REFERENCE.md section 5):")
            lines.append(f"  {'result':<42} {'source':<10} {'published':>10} {'doeflow':>10}")
            for r in results["references"]:
                unit = " %" if r["kind"] == "improvement" else ""
                ours = "n/a" if r["doeflow"] is None else f"{r['doeflow']:.2f}{unit}"
                lines.append(f"  {r['label']:<42} {r['source']:<10} {r['published']:>8.2f}{unit} {ours:>10}")
        for w in self.warnings:
            lines.append(f"warning: {w}")
        lines.append(f"MLflow run {info.run_id} (experiment {self.study.experiment}, {info.tracking_uri})")
        if report_path is not None:
            lines.append(f"report: {report_path}")
        lines.append(f"results: {self.out_dir / 'results.json'}")
        return "\n".join(lines)


def run_study(study: Study, options: RunOptions, tracker=None) -> StudyOutcome:
    """Run every stage of ``study``; see the module docstring."""
    return StudyRunner(study, options, tracker).run()
