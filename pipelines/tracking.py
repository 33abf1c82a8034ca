"""Tracking: a small protocol with an MLflow implementation and an in-memory one.

Stages never import mlflow; they talk to a :class:`Tracker`.  The MLflow tracker works on
explicit run ids through ``MlflowClient`` (child runs carry ``mlflow.parentRunId``) and logs
in batches within MLflow's per-request limits.  A study uses it in its tracking process
(:mod:`doeflow.pipelines.tracking_process`), the one process that writes to the store.

Default store: ``MLFLOW_TRACKING_URI`` if set, else ``sqlite:///./mlflow.db`` in the
current folder (MLflow's own default, so ``mlflow ui`` there finds it), with the
experiment's artifacts in ``./mlartifacts``.
"""

from __future__ import annotations

import logging
import math
import os
import re
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any, Mapping, Protocol, Sequence

from doeflow.errors import TrackingError
from doeflow.pipelines import store_template
from doeflow.pipelines.store_uri import STORE_SCHEMES, check_server, check_uri

if TYPE_CHECKING:  # pandas is imported where a table is logged: the tracking process starts sooner
    import pandas as pd

__all__ = ["Tracker", "MlflowTracker", "MemoryTracker", "default_tracking_uri", "RunInfo", "OpenedRun", "flatten",
           "check_server", "check_uri", "STORE_SCHEMES", "open_study_run", "start_study_run", "sync_children"]

_MAX_PARAMS = 100
_MAX_METRICS = 1000
_MAX_PARAM_LENGTH = 6000


def default_tracking_uri() -> str:
    return os.environ.get("MLFLOW_TRACKING_URI") or f"sqlite:///{Path.cwd() / 'mlflow.db'}"


def flatten(data: Mapping[str, Any], prefix: str = "") -> dict[str, Any]:
    """``{"road": {"height": 0.05}}`` -> ``{"road.height": 0.05}``."""
    out: dict[str, Any] = {}
    for key, value in data.items():
        name = f"{prefix}{key}"
        if isinstance(value, Mapping):
            out.update(flatten(value, name + "."))
        else:
            out[name] = value
    return out


@dataclass(frozen=True)
class RunInfo:
    tracking_uri: str
    experiment_id: str
    run_id: str


class OpenedRun:
    """A run that is open: ``ready()`` is true and ``get()`` gives its :class:`RunInfo`.

    (:class:`~doeflow.pipelines.tracking_process.PendingRun` is the one still being opened.)
    """

    def __init__(self, info: RunInfo) -> None:
        self._info = info

    def ready(self) -> bool:
        return True

    def get(self) -> RunInfo:
        return self._info


#: The stores MLflow opens, by URI scheme (a database's may name its driver: ``postgresql+psycopg``).
def open_study_run(tracker, experiment: str, run_name: str, tags: Mapping[str, str],
                   resume_run_id: str | None, description: str | None) -> RunInfo:
    """Open (or resume) a study's run and describe its experiment."""
    info = tracker.open(experiment, run_name, tags, resume_run_id)
    tracker.describe_experiment(info.experiment_id, description)
    return info


def sync_children(tracker, parent: RunInfo, wanted: Mapping[str, tuple[dict, dict, dict]]) -> None:
    """Make ``parent``'s child runs exactly ``wanted`` (``name -> (params, metrics, tags)``):
    a resumed run never logs one twice.

    Children of an earlier attempt are replaced (their parameters may differ), children no
    longer wanted are deleted.  New children are created last first, so MLflow's default
    newest-first order lists them in ``wanted``'s order.  A tracker with its own
    ``sync_children`` (the tracking process) does it in one request.
    """
    own = getattr(tracker, "sync_children", None)
    if own is not None:
        own(parent, wanted)
        return
    existing = tracker.children(parent)
    for name, run_id in existing.items():
        if name not in wanted:
            tracker.delete_run(run_id)
    for name, (params, metrics, tags) in reversed(list(wanted.items())):
        run_id = existing.get(name)
        if run_id is not None:
            try:
                tracker.log_params(run_id, params)  # refuses parameters that changed
            except TrackingError:
                tracker.delete_run(run_id)
            else:
                tracker.log_metrics(run_id, metrics)
                tracker.set_tags(run_id, tags)
                continue
        tracker.child(parent, name, params, metrics, tags)


def start_study_run(tracker, experiment: str, run_name: str, tags: Mapping[str, str],
                    resume_run_id: str | None, description: str | None):
    """:func:`open_study_run`, in the background where the tracker can (``open_later``).

    Returns an object with ``ready()`` and ``get() -> RunInfo`` (:class:`OpenedRun` when the
    run was opened here).
    """
    later = getattr(tracker, "open_later", None)
    if later is not None:
        return later(experiment, run_name, tags, resume_run_id, description)
    return OpenedRun(open_study_run(tracker, experiment, run_name, tags, resume_run_id, description))


class Tracker(Protocol):
    def open(self, experiment: str, run_name: str, tags: Mapping[str, str], resume_run_id: str | None = None) -> RunInfo: ...
    def status(self, run_id: str) -> str | None: ...
    def log_params(self, run_id: str, params: Mapping[str, Any]) -> None: ...
    def log_metrics(self, run_id: str, metrics: Mapping[str, float]) -> None: ...
    def log_metric_history(self, run_id: str, key: str, points: Sequence[tuple[int, float]]) -> None: ...
    def set_tags(self, run_id: str, tags: Mapping[str, str]) -> None: ...
    def log_artifact(self, run_id: str, path: Path, artifact_path: str | None = None) -> None: ...
    def log_table(self, run_id: str, table: pd.DataFrame, artifact_file: str) -> None: ...
    def child(self, parent: RunInfo, name: str, params: Mapping[str, Any], metrics: Mapping[str, float],
              tags: Mapping[str, str]) -> str: ...
    def children(self, parent: RunInfo) -> dict[str, str]: ...
    def describe_experiment(self, experiment_id: str, description: str) -> None: ...
    def log_datasets(self, run_id: str, tables: Mapping[str, tuple[pd.DataFrame, str]]) -> None: ...
    def delete_run(self, run_id: str) -> None: ...
    def close(self, run_id: str, status: str) -> None: ...


# What MLflow accepts in a metric's name; a simulator's metric may hold anything else (an FMU
# output such as ``der(v)``): each other character is logged as ``_``.
_NOT_IN_A_NAME = re.compile(r"[^\w.\- /:]")


def metric_key(name: str) -> str:
    """``name`` as MLflow can store it: characters it refuses become ``_``."""
    return _NOT_IN_A_NAME.sub("_", name)


def _finite(metrics: Mapping[str, float]) -> dict[str, float]:
    return {metric_key(k): float(v) for k, v in metrics.items() if v is not None and math.isfinite(float(v))}


def _steps(points: Sequence[tuple[int, float]]) -> list[tuple[int, float]]:
    """``(step, value)`` with finite values, one per step (the last given wins), by step."""
    out: dict[int, float] = {}
    for step, value in points:
        if value is not None and math.isfinite(float(value)):
            out[int(step)] = float(value)
    return sorted(out.items())


def _param_value(value: Any) -> str:
    text = str(value)
    return text if len(text) <= _MAX_PARAM_LENGTH else text[: _MAX_PARAM_LENGTH - 3] + "..."


class MlflowTracker:
    """Tracking into an MLflow store (sqlite file or an ``http://`` server)."""

    def __init__(self, tracking_uri: str | None = None, artifact_root: Path | None = None) -> None:
        os.environ.setdefault("MLFLOW_DISABLE_TELEMETRY", "true")
        os.environ.setdefault("MLFLOW_ENABLE_ARTIFACTS_PROGRESS_BAR", "false")
        for name in ("mlflow", "alembic"):
            logging.getLogger(name).setLevel(logging.WARNING)
        self.tracking_uri = tracking_uri or default_tracking_uri()
        self.artifact_root = artifact_root or Path.cwd() / "mlartifacts"
        self._client = None

    def check(self) -> None:
        """Fail fast (before any simulation) when the store is unreachable."""
        check_server(self.tracking_uri)
        self.client  # noqa: B018 - opening the client creates a sqlite store, or asks the server

    @property
    def client(self):
        if self._client is None:
            from mlflow.tracking import MlflowClient

            # mlflow sets its loggers to INFO on import; store migrations are not news.
            for name in ("mlflow", "alembic"):
                logging.getLogger(name).setLevel(logging.WARNING)

            new_store = store_template.new_store_path(self.tracking_uri)
            copied = new_store is not None and store_template.copy_template(new_store)
            try:
                self._client = MlflowClient(tracking_uri=self.tracking_uri)
                self._client.search_experiments(max_results=1)  # opens (or migrates) the store now
            except Exception as exc:  # noqa: BLE001 - any store error is a tracking error
                hint = ""
                if copied:  # not seen: the template is checked against MLflow's head first
                    store_template.discard(new_store)
                    hint = " (it was copied from doeflow's cached empty store, now removed: run again)"
                raise TrackingError(f"cannot open the tracking store {self.tracking_uri}: {exc}{hint}") from None
            if new_store is not None and not copied:
                store_template.keep_template(new_store)
        return self._client

    def _call(self, what: str, fn, *args, **kwargs):
        try:
            return fn(*args, **kwargs)
        except TrackingError:
            raise
        except Exception as exc:  # noqa: BLE001
            raise TrackingError(f"MLflow {what} failed: {type(exc).__name__}: {str(exc).splitlines()[0] if str(exc) else ''}") from None

    def _experiment(self, name: str) -> str:
        existing = self._call("get_experiment_by_name", self.client.get_experiment_by_name, name)
        if existing is not None:
            if existing.lifecycle_stage == "deleted":
                self._call("restore_experiment", self.client.restore_experiment, existing.experiment_id)
            return existing.experiment_id
        location = None
        if not self.tracking_uri.startswith(("http://", "https://")):
            location = self.artifact_root.resolve().as_uri()
        return self._call("create_experiment", self.client.create_experiment, name, artifact_location=location)

    def open(self, experiment, run_name, tags, resume_run_id=None):
        experiment_id = self._experiment(experiment)
        if resume_run_id is not None:
            self._call("update_run", self.client.update_run, resume_run_id, status="RUNNING")
            return RunInfo(self.tracking_uri, experiment_id, resume_run_id)
        run = self._call("create_run", self.client.create_run, experiment_id, run_name=run_name, tags=dict(tags))
        return RunInfo(self.tracking_uri, experiment_id, run.info.run_id)

    def status(self, run_id):
        try:
            return self.client.get_run(run_id).info.status
        except Exception:  # noqa: BLE001 - a missing run
            return None

    def log_params(self, run_id, params):
        from mlflow.entities import Param

        existing = self._call("get_run", self.client.get_run, run_id).data.params
        items = [(k, _param_value(v)) for k, v in params.items()]
        new = [Param(k, v) for k, v in items if k not in existing]
        changed = [k for k, v in items if k in existing and existing[k] != v]
        if changed:
            raise TrackingError(f"MLflow parameter {changed[0]!r} already logged with another value")
        for i in range(0, len(new), _MAX_PARAMS):
            self._call("log_batch", self.client.log_batch, run_id, params=new[i:i + _MAX_PARAMS])

    def log_metrics(self, run_id, metrics):
        from mlflow.entities import Metric

        stamp = int(time.time() * 1000)
        items = [Metric(k, v, stamp, 0) for k, v in _finite(metrics).items()]
        for i in range(0, len(items), _MAX_METRICS):
            self._call("log_batch", self.client.log_batch, run_id, metrics=items[i:i + _MAX_METRICS])

    def log_metric_history(self, run_id, key, points):
        """``key`` at each ``(step, value)``; steps the run already holds are not logged again
        (a resumed study logs its history once)."""
        from mlflow.entities import Metric

        key = metric_key(key)
        have = {m.step for m in self._call("get_metric_history", self.client.get_metric_history, run_id, key)}
        stamp = int(time.time() * 1000)
        items = [Metric(key, value, stamp, step) for step, value in _steps(points) if step not in have]
        for i in range(0, len(items), _MAX_METRICS):
            self._call("log_batch", self.client.log_batch, run_id, metrics=items[i:i + _MAX_METRICS])

    def set_tags(self, run_id, tags):
        from mlflow.entities import RunTag

        items = [RunTag(k, str(v)) for k, v in tags.items()]
        for i in range(0, len(items), _MAX_PARAMS):
            self._call("log_batch", self.client.log_batch, run_id, tags=items[i:i + _MAX_PARAMS])

    def log_artifact(self, run_id, path, artifact_path=None):
        self._call("log_artifact", self.client.log_artifact, run_id, str(path), artifact_path)

    def log_table(self, run_id, table, artifact_file):
        self._call("log_table", self.client.log_table, run_id, table, artifact_file)

    def child(self, parent, name, params, metrics, tags):
        """A finished child run in three calls: create (with its tags), one batch, terminate."""
        from mlflow.entities import Metric, Param

        run = self._call(
            "create_run", self.client.create_run, parent.experiment_id, run_name=name,
            tags={"mlflow.parentRunId": parent.run_id, **{k: str(v) for k, v in tags.items()}},
        )
        run_id = run.info.run_id
        stamp = int(time.time() * 1000)
        param_items = [Param(k, _param_value(v)) for k, v in params.items()]
        metric_items = [Metric(k, v, stamp, 0) for k, v in _finite(metrics).items()]
        if len(param_items) <= _MAX_PARAMS and len(metric_items) <= _MAX_METRICS:
            self._call("log_batch", self.client.log_batch, run_id, metrics=metric_items, params=param_items)
        else:
            self.log_params(run_id, params)
            self.log_metrics(run_id, metrics)
        self._call("set_terminated", self.client.set_terminated, run_id, "FINISHED")
        return run_id

    def describe_experiment(self, experiment_id, description):
        """Open on the runs table (MLflow's model-development kind) with the study's description."""
        tags = {"mlflow.experimentKind": "custom_model_development"}
        if description:
            tags["mlflow.note.content"] = description
        for key, value in tags.items():
            self._call("set_experiment_tag", self.client.set_experiment_tag, experiment_id, key, value)

    def log_datasets(self, run_id, tables):
        """Each ``name -> (table, context)`` as an MLflow dataset input of the run."""
        import mlflow.data
        import pandas as pd
        from mlflow.data.code_dataset_source import CodeDatasetSource
        from mlflow.entities import DatasetInput, InputTag

        # An explicit source: without one MLflow inspects the caller's context, which
        # imports IPython to ask whether this is a notebook (0.4 s).
        source = CodeDatasetSource(tags={"mlflow.source.name": "doeflow", "mlflow.source.type": "LOCAL"})
        inputs = []
        for name, (table, context) in tables.items():
            # Integer columns (the run number) as floats: MLflow warns about integers otherwise.
            table = table.astype({c: float for c in table.columns if pd.api.types.is_integer_dtype(table[c])})
            dataset = mlflow.data.from_pandas(table, name=name, source=source)
            inputs.append(DatasetInput(dataset._to_mlflow_entity(), tags=[InputTag("mlflow.data.context", context)]))
        if inputs:
            self._call("log_inputs", self.client.log_inputs, run_id, datasets=inputs)

    def children(self, parent):
        """Child runs of ``parent`` by name (the first of each name)."""
        runs = self._call(
            "search_runs", self.client.search_runs, [parent.experiment_id],
            filter_string=f"tags.mlflow.parentRunId = '{parent.run_id}'", max_results=50000,
        )
        out: dict[str, str] = {}
        for run in runs:
            out.setdefault(run.info.run_name, run.info.run_id)
        return out

    def delete_run(self, run_id):
        self._call("delete_run", self.client.delete_run, run_id)

    def close(self, run_id, status):
        self._call("set_terminated", self.client.set_terminated, run_id, status)


@dataclass
class _MemoryRun:
    name: str
    experiment: str
    parent: str | None
    status: str = "RUNNING"
    params: dict[str, str] = field(default_factory=dict)
    metrics: dict[str, float] = field(default_factory=dict)
    tags: dict[str, str] = field(default_factory=dict)
    artifacts: list[str] = field(default_factory=list)
    histories: dict[str, dict[int, float]] = field(default_factory=dict)  # key -> {step: value}
    datasets: list[tuple[str, str, int]] = field(default_factory=list)


class MemoryTracker:
    """Keeps everything in dicts: for tests of the stages without a store."""

    def __init__(self) -> None:
        self.tracking_uri = "memory://"
        self.runs: dict[str, _MemoryRun] = {}
        self.experiments: dict[str, str] = {}
        self.experiment_tags: dict[str, dict[str, str]] = {}

    def check(self) -> None:
        pass

    def open(self, experiment, run_name, tags, resume_run_id=None):
        experiment_id = self.experiments.setdefault(experiment, str(len(self.experiments)))
        if resume_run_id is not None and resume_run_id in self.runs:
            self.runs[resume_run_id].status = "RUNNING"
            return RunInfo(self.tracking_uri, experiment_id, resume_run_id)
        run_id = f"run{len(self.runs)}"
        self.runs[run_id] = _MemoryRun(run_name, experiment_id, None, tags=dict(tags))
        return RunInfo(self.tracking_uri, experiment_id, run_id)

    def status(self, run_id):
        return self.runs[run_id].status if run_id in self.runs else None

    def log_params(self, run_id, params):
        for k, v in params.items():
            value = _param_value(v)
            if k in self.runs[run_id].params and self.runs[run_id].params[k] != value:
                raise TrackingError(f"parameter {k!r} already logged with another value")
            self.runs[run_id].params[k] = value

    def log_metrics(self, run_id, metrics):
        self.runs[run_id].metrics.update(_finite(metrics))

    def log_metric_history(self, run_id, key, points):
        history = self.runs[run_id].histories.setdefault(metric_key(key), {})
        for step, value in _steps(points):
            history.setdefault(step, value)

    def set_tags(self, run_id, tags):
        self.runs[run_id].tags.update({k: str(v) for k, v in tags.items()})

    def log_artifact(self, run_id, path, artifact_path=None):
        self.runs[run_id].artifacts.append(f"{artifact_path}/{Path(path).name}" if artifact_path else Path(path).name)

    def log_table(self, run_id, table, artifact_file):
        self.runs[run_id].artifacts.append(artifact_file)

    def child(self, parent, name, params, metrics, tags):
        run_id = f"run{len(self.runs)}"
        while run_id in self.runs:
            run_id += "x"
        run = _MemoryRun(name, parent.experiment_id, parent.run_id, tags=dict(tags))
        self.runs[run_id] = run
        self.log_params(run_id, params)
        self.log_metrics(run_id, metrics)
        run.status = "FINISHED"
        return run_id

    def describe_experiment(self, experiment_id, description):
        self.experiment_tags.setdefault(experiment_id, {}).update(
            {"mlflow.experimentKind": "custom_model_development", **({"mlflow.note.content": description}
                                                                     if description else {})})

    def log_datasets(self, run_id, tables):
        self.runs[run_id].datasets.extend((name, context, len(table)) for name, (table, context) in tables.items())

    def children(self, parent):
        out: dict[str, str] = {}
        for k, r in self.runs.items():
            if r.parent == parent.run_id:
                out.setdefault(r.name, k)
        return out

    def delete_run(self, run_id):
        self.runs.pop(run_id, None)

    def close(self, run_id, status):
        self.runs[run_id].status = status
