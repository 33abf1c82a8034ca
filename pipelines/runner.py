"""The runner: the stages of one study into one output folder and one tracked run.

Each stage's output is persisted in ``OUT/.doeflow/stages/NAME.pkl`` the moment it
completes, under a key made of the stage's name, doeflow's version, the study's digest,
the stage's own inputs and the keys of the stages it depends on.  ``--resume`` loads every
stage whose key is unchanged and runs the rest; a finished study resumes without running
or logging anything.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import os
import pickle
import platform
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from doeflow import __version__
from doeflow.errors import ConfigError, DoeflowError
from doeflow.pipelines.config import Study
from doeflow.pipelines.executors import file_digests, make_executor
from doeflow.pipelines.simulation import SimulationService, empty_counts
from doeflow.pipelines.stages import STAGES, Stage, StageContext
from doeflow.pipelines.stages.base import variant_of
from doeflow.pipelines.stages.results import write_results
from doeflow.pipelines.stages.track import MODEL_IDENTITY
from doeflow.pipelines.store import FolderLock, PointStore, RunState, atomic_write
from doeflow.pipelines.summary import summarize
from doeflow.runtime import interrupted, raise_if_interrupted
from doeflow.pipelines.tracking import RunInfo, flatten, start_study_run
from doeflow.pipelines.tracking_process import default_tracker
from doeflow.results import StudyResults

__all__ = ["RunOptions", "StudyOutcome", "StudyRunner", "default_out_dir", "STATE_DIR"]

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
    record: StudyResults | None = None
    stages_run: tuple[str, ...] = ()


@dataclass(frozen=True)
class _Persisted:
    """A stage's output as kept on disk, with what the results need about how it ran."""

    key: str
    output: Any
    seconds: float
    counts: dict[str, int]
    failures: list[dict[str, Any]]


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


def _study_diff(old: dict[str, Any], new: dict[str, Any]) -> list[str]:
    a, b = flatten(old), flatten(new)
    return [f"{key} ({a.get(key, '<absent>')!r} -> {b.get(key, '<absent>')!r})"
            for key in sorted(set(a) | set(b)) if a.get(key) != b.get(key)]


class StudyRunner:
    """Runs :data:`~doeflow.pipelines.stages.STAGES` for one study."""

    def __init__(self, study: Study, options: RunOptions, tracker=None) -> None:
        self.study = study
        self.options = options
        self.out_dir = Path(options.out_dir) if options.out_dir else default_out_dir(study)
        self.state_dir = self.out_dir / STATE_DIR
        self.stage_dir = self.state_dir / "stages"
        # By default the runner owns its tracker: MLflow in a process of its own, which opens
        # the store and the run while the first stages compute (see tracking_process).
        self._owns_tracker = tracker is None
        self._lock: FolderLock | None = None  # held while the run works in its folder
        self.tracker = tracker if tracker is not None else default_tracker(options.tracking_uri)
        self.stages: list[Stage] = [cls() for cls in STAGES]

    # -- keys and persistence

    def _key(self, stage: Stage, ctx: StageContext, keys: dict[str, str]) -> str:
        payload = {
            "stage": stage.name, "doeflow": __version__, "study": self.study.digest,
            "inputs": stage.key_data(ctx), "requires": {name: keys.get(name) for name in stage.requires},
        }
        return hashlib.sha256(json.dumps(payload, sort_keys=True, default=str).encode()).hexdigest()

    def _load(self, name: str, key: str) -> _Persisted | None:
        path = self.stage_dir / f"{name}.pkl"
        if not self.options.resume or not path.exists():
            return None
        try:
            with path.open("rb") as fh:
                record = pickle.load(fh)
        except Exception:  # a torn or stale file is recomputed, never trusted
            return None
        return record if isinstance(record, _Persisted) and record.key == key else None

    def _save(self, name: str, record: _Persisted) -> None:
        path = self.stage_dir / f"{name}.pkl"
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_name(f".{path.name}.tmp{os.getpid()}")
        try:
            tmp.write_bytes(pickle.dumps(record, protocol=pickle.HIGHEST_PROTOCOL))
        except (pickle.PicklingError, TypeError, AttributeError):
            tmp.unlink(missing_ok=True)  # an output that cannot be kept is recomputed on resume
            return
        os.replace(tmp, path)

    # -- run lifecycle

    def _prepare(self) -> RunState:
        """Check the output folder and the state for a fresh run or a resume (no side effects on error)."""
        existing = self.out_dir.absolute()
        while not existing.exists() and existing != existing.parent:
            existing = existing.parent
        if not existing.is_dir():
            raise ConfigError(f"--out: {existing} is a file, not a folder; choose another --out")
        state = RunState.load(self.state_dir / "state.json")
        has_run = state is not None or (self.state_dir / "points.jsonl").exists()
        if has_run and not self.options.resume:
            run = f" (MLflow run {state.run_id})" if state and state.run_id else ""
            raise ConfigError(
                f"--out: {self.out_dir} holds an earlier run{run}; use --resume to continue it, --overwrite to "
                "replace it, or choose another --out"
            )
        if self.options.resume and state is not None:
            if state.study_digest != self.study.digest:
                import tomllib

                changes = _study_diff(tomllib.loads(state.study_text), self.study.canonical())
                raise ConfigError(
                    "--resume: the study file changed since the run started: " + "; ".join(changes[:8])
                    + ("; ..." if len(changes) > 8 else "") + " (run it without --resume: with --overwrite, or into another --out)"
                )
            return state
        return RunState(self.study.name, self.study.digest, self.study.source)

    def _open_run(self, state: RunState, notes: list[str], simulator):
        """Start opening the run (``ready()``/``get()``; see :func:`start_study_run`) and mark the state RUNNING."""
        description = self.study.study.description or f"doeflow study {self.study.name}"
        tags = {
            "doeflow.version": __version__,
            "doeflow.study": self.study.name,
            "mlflow.note.content": description,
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
                self.tracker.set_tags(state.run_id, {"doeflow.error": "killed: the run was left RUNNING; closed on resume"})
                self.tracker.close(state.run_id, "FAILED")
                notes.append(f"MLflow run {state.run_id} was left RUNNING (killed); closed as FAILED, resuming")
            if status is not None:
                resume_id = state.run_id
        settings = simulator.settings()
        identity = {k: str(settings[k]) for k in MODEL_IDENTITY if k in settings}
        earlier = state.model_identity or ({"source_sha256": state.model_source} if state.model_source else {})
        changed = [k for k in identity if k in earlier and earlier[k] != identity[k]]
        if self.options.resume and changed:
            store = PointStore(self.state_dir / "points.jsonl")
            what = "; ".join(MODEL_IDENTITY[k][1].format(model=self.study.simulator.model, old=earlier[k],
                                                         new=identity[k]) for k in changed)
            message = (f"{what}: its {len(store)} stored point(s) are not reused; "
                       "every point is simulated again with the new model")
            notes.append(message)
            print(f"doeflow: {message}", file=sys.stderr)
        state.model_source = identity.get("source_sha256")
        state.model_identity = identity
        # A readable name that differs between runs of the same study: name and start time.
        run_name = f"{self.study.name} {time.strftime('%Y-%m-%d %H:%M:%S')}"
        pending = start_study_run(self.tracker, self.study.experiment, run_name, tags, resume_id,
                                  self.study.study.description)
        # A new run's id is saved the moment it is known (_resolve); a resumed run keeps its own.
        state.run_id = resume_id
        state.status = "RUNNING"
        state.attempts.append({"started": time.strftime("%Y-%m-%dT%H:%M:%S"), "executor": self.options.executor})
        state.save(self.state_dir / "state.json")
        atomic_write(self.state_dir / "study.toml", self.study.source)
        return pending

    def _resolve(self, pending, state: RunState, timings: dict[str, float]) -> RunInfo:
        """The opened run (waiting for it if need be), saved in the state."""
        start = time.perf_counter()
        info = pending.get()
        timings["track"] = timings.get("track", 0.0) + time.perf_counter() - start
        if (state.run_id, state.experiment_id, state.tracking_uri) != (info.run_id, info.experiment_id, info.tracking_uri):
            state.run_id, state.experiment_id, state.tracking_uri = info.run_id, info.experiment_id, info.tracking_uri
            state.save(self.state_dir / "state.json")
        return info

    def _context(self, **extra: Any) -> StageContext:
        simulator = self.study.simulator.build()
        return StageContext(
            study=self.study, out_dir=self.out_dir, state_dir=self.state_dir, simulator=simulator,
            fixed=dict(self.study.simulator.params),
            variant=variant_of(simulator, self.study.simulator.kwargs(), self.study.responses),
            options=self.options, tracker=self.tracker, **extra,
        )

    def _all_cached(self, ctx: StageContext) -> dict[str, _Persisted] | None:
        """Every applicable stage's persisted output, if all are current (else None)."""
        keys: dict[str, str] = {}
        records = {}
        for stage in self.stages:
            if not stage.applies(ctx):
                continue
            keys[stage.name] = self._key(stage, ctx, keys)
            record = self._load(stage.name, keys[stage.name])
            if record is None:
                return None
            records[stage.name] = record
        return records

    # -- main

    def run(self) -> StudyOutcome:
        state = self._prepare()
        ctx = self._context()
        if self.options.resume and state.status == "FINISHED" and state.run_id:
            info = RunInfo(tracking_uri=state.tracking_uri, experiment_id=state.experiment_id, run_id=state.run_id)
            records = self._all_cached(dataclasses.replace(ctx, run=info))
            if records is not None:
                return self._finished(records, info)
        try:
            return self._run(state, ctx)
        finally:
            if self._owns_tracker and hasattr(self.tracker, "stop"):
                self.tracker.stop()
            if self._lock is not None:
                self._lock.release()
                self._lock = None

    def _run(self, state: RunState, ctx: StageContext) -> StudyOutcome:
        timings: dict[str, float] = {}
        design_stage = self.stages[0]
        keys: dict[str, str] = {}
        keys[design_stage.name] = self._key(design_stage, ctx, keys)
        # The designs are planned before anything is written or tracked: a design that
        # cannot estimate the model fails here with nothing on disk.
        design = self._load(design_stage.name, keys[design_stage.name])
        if design is None:
            start = time.perf_counter()
            output = design_stage.run(ctx, {})
            design = _Persisted(keys[design_stage.name], output, time.perf_counter() - start,
                                empty_counts(), [])
        executor = make_executor(self.options.executor, self.options.workers, self.options.dask_address)
        notes: list[str] = []
        start = time.perf_counter()
        executor.check()  # so does an unreachable Dask scheduler
        self.tracker.check()  # an unreachable server fails here, before anything is written
        try:
            self.state_dir.mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            raise ConfigError(f"--out: cannot create {self.out_dir} ({exc.strerror or exc}); choose another --out") from None
        lock = FolderLock.take(self.state_dir)
        if isinstance(lock, str):
            raise ConfigError(FolderLock.held_elsewhere("--out", self.out_dir, lock))
        self._lock = lock
        state = self._prepare()  # again, holding the lock: another run may have started and ended meanwhile
        pending = self._open_run(state, notes, ctx.simulator)
        timings["track"] = time.perf_counter() - start
        opened: list[RunInfo] = []

        def run_info(wait: bool) -> RunInfo | None:
            """The run once it is open (saved in the state at once); ``wait`` for it or not.

            A store that failed to open raises here: between stages, or between the tasks
            of a long simulation, not only when the run is needed.
            """
            if not opened and (wait or pending.ready()):
                opened.append(self._resolve(pending, state, timings))
            return opened[0] if opened else None

        if self.options.executor != "serial":
            run_info(wait=True)  # the store exists before any simulation worker starts
        self._save(design_stage.name, design)
        store = PointStore(self.state_dir / "points.jsonl")
        progress = not self.options.quiet and sys.stderr.isatty()
        service = SimulationService(store, executor, self.study.study.on_error, self.study.study.timeout, progress,
                                    on_stored=lambda: run_info(wait=False), files=file_digests(ctx.simulator.settings()))
        info = run_info(wait=False)
        ctx = dataclasses.replace(ctx, service=service, run=info, notes=tuple(notes))
        records: dict[str, _Persisted] = {design_stage.name: design}
        ran: list[str] = []
        status, error = "FAILED", None
        prepared: set[str] = set()
        try:
            with executor:
                for position, stage in enumerate(self.stages[1:], start=1):
                    raise_if_interrupted()  # a KeyboardInterrupt a library swallowed
                    if not stage.applies(ctx):
                        continue
                    if ctx.run is None:
                        info = run_info(wait=stage.uses_run)
                        ctx = dataclasses.replace(ctx, run=info)
                    if ctx.run is not None:  # the tracking process is done opening: a core to spare
                        self._prepare_stages(ctx, records, position, prepared)
                    keys[stage.name] = self._key(stage, ctx, keys)
                    record = self._load(stage.name, keys[stage.name])
                    if record is None:
                        record = self._execute(stage, ctx, records, keys[stage.name])
                        self._save(stage.name, record)
                        ran.append(stage.name)
                    records[stage.name] = record
                    self._prepare_stages(ctx, records, position + 1, prepared, after=stage.name)
            info = run_info(wait=True)
            flush = getattr(self.tracker, "flush", None)
            if flush is not None:  # what the tracking process was asked without waiting is done
                start = time.perf_counter()
                flush()
                timings["track"] = timings.get("track", 0.0) + time.perf_counter() - start
            results = records["results"].output.results
            report = records.get("report")
            late = tuple(report.output.warnings) if report is not None else ()
            results = results.replace(timings=self._timings(records, timings),
                                      warnings=tuple(dict.fromkeys(results.warnings + late)))
            write_results(self.out_dir, results)  # the final timings include the report and tracking
            self.tracker.close(info.run_id, "FINISHED")
            status = "FINISHED"
        except KeyboardInterrupt:
            status, error = "KILLED", "interrupted (Ctrl-C or SIGTERM)"
            raise
        except BaseException as exc:
            if interrupted():  # the interrupt came inside compiled code, which raised its own error instead
                status, error = "KILLED", "interrupted (Ctrl-C or SIGTERM)"
                raise KeyboardInterrupt from exc
            error = f"{type(exc).__name__}: {exc}"
            raise
        finally:
            for stage in self.stages:
                stage.release()
            state.status = status
            state.save(self.state_dir / "state.json")
            if status != "FINISHED":
                try:
                    # Every run that did not finish says why.
                    info = run_info(wait=True)
                    self.tracker.set_tags(info.run_id, {"doeflow.error": (error or "unknown")[:5000]})
                    self.tracker.close(info.run_id, status)
                except DoeflowError:
                    pass  # the store itself may be what failed; the state file says FAILED
        return self._outcome(results, info, records, tuple(ran))

    def _prepare_stages(self, ctx: StageContext, records: dict[str, _Persisted], position: int,
                        prepared: set[str], after: str | None = None) -> None:
        """:meth:`Stage.prepare` the stages from ``position`` on (all of them, or with ``after``
        those whose :attr:`Stage.prepare_after` it is), then :meth:`Stage.ahead` the prepared
        ones with the outputs so far."""
        later = [stage for stage in self.stages[position:] if stage.applies(ctx)]
        new = [stage for stage in later if stage.name not in prepared and (after is None or stage.prepare_after == after)]
        for stage in new:
            prepared.add(stage.name)
            stage.prepare(ctx)
        if after is None and not new:
            return  # nothing new since the last stage
        outputs = {name: record.output for name, record in records.items()}
        for stage in later:
            if stage.name in prepared:
                stage.ahead(ctx, outputs)

    def _inputs(self, stage: Stage, records: dict[str, _Persisted]) -> dict[str, Any]:
        inputs: dict[str, Any] = {name: (records[name].output if name in records else None) for name in stage.requires}
        inputs["_simulations"] = [{"counts": r.counts, "failures": r.failures} for r in records.values()]
        inputs["_timings"] = self._timings(records, {})
        return inputs

    def _execute(self, stage: Stage, ctx: StageContext, records: dict[str, _Persisted], key: str) -> _Persisted:
        service = ctx.service
        before, n_failures = dict(service.counts), len(service.failures)
        start = time.perf_counter()
        try:
            output = stage.run(ctx, self._inputs(stage, records))
        finally:
            service.store.sync()  # the stage's points are on disk, also if it failed
        seconds = time.perf_counter() - start
        counts = {k: service.counts[k] - before[k] for k in before}
        return _Persisted(key, output, seconds, counts, list(service.failures[n_failures:]))

    def _timings(self, records: dict[str, _Persisted], extra: dict[str, float]) -> dict[str, float]:
        timings = dict(extra)
        by_name = {stage.name: stage for stage in self.stages}
        for name, record in records.items():
            timer = by_name[name].timer
            timings[timer] = timings.get(timer, 0.0) + record.seconds
        return timings

    def _outcome(self, results: StudyResults, info: RunInfo, records, ran, no_work: bool = False) -> StudyOutcome:
        report = records.get("report")
        report_path = report.output.path if report is not None else None
        # A resumed run: which stages came from the earlier attempt, and what this one simulated.
        restored = tuple(name for name in records if name not in ran and name != self.stages[0].name)
        run_counts = empty_counts()
        for name in ran:
            for key in run_counts:
                run_counts[key] += records[name].counts.get(key, 0)
        summary = summarize(results, self.study.experiment, self.out_dir, report_path, no_work,
                            restored if ran else (), run_counts)
        return StudyOutcome(results.to_dict(), self.out_dir, info, report_path, summary, dict(results.timings),
                            list(results.warnings), results, ran)

    def _finished(self, records: dict[str, _Persisted], info: RunInfo) -> StudyOutcome:
        """A finished study resumed with nothing changed: nothing runs, nothing is logged."""
        path = self.out_dir / "results.json"
        results = StudyResults.read(path) if path.exists() else records["results"].output.results
        return self._outcome(results, info, records, (), no_work=True)
