"""The driver's side of simulation: cache, chunk, dispatch, store, report failures.

Every simulation of a study (DOE, hold-out, confirmations, refinement, the direct
optimiser, sweep points, compared designs) goes through :class:`SimulationService`, so
each finished point is on disk the moment its batch completes and a resumed run never
simulates it again.
"""

from __future__ import annotations

import sys
import time
from dataclasses import dataclass, field
from typing import Any, Callable, Mapping, Sequence

import numpy as np
import pandas as pd

from doeflow.errors import StudyError
from doeflow.pipelines.executors import Executor, file_digests, simulator_spec, simulate_chunk
from doeflow.pipelines.store import PointRecord, PointStore, matrix_keys, point_key, point_keys

__all__ = ["SimulationService", "SimulatorVariant", "empty_counts"]


def empty_counts() -> dict[str, int]:
    """Simulation counts: ``cached`` the points finished by an earlier attempt (each once),
    ``reused`` the requests for points this run already has."""
    return {"simulated": 0, "cached": 0, "reused": 0, "failed": 0}


@dataclass(frozen=True)
class SimulatorVariant:
    """A simulator as workers rebuild it: model + settings (layout, road, times)."""

    model: str
    settings: dict[str, Any]
    batch_size: int
    metric_names: tuple[str, ...]
    cache_settings: dict[str, Any]
    #: The metrics a point must have finite to count as finished (None: every metric); an
    #: infinite other one (an undamped mode's H2 index) is kept as the model's answer.
    finite: tuple[str, ...] | None = None

    @property
    def spec(self) -> str:
        return simulator_spec(self.model, self.settings, self.cache_settings)


@dataclass
class SimulationService:
    store: PointStore
    executor: Executor
    on_error: str = "stop"
    timeout: float | None = None
    progress: bool = False
    counts: dict[str, int] = field(default_factory=empty_counts)
    failures: list[dict[str, Any]] = field(default_factory=list)
    seconds: float = 0.0
    notes: list[str] = field(default_factory=list)  # e.g. why a batch fell back to single points
    #: Called after each stored task (the runner notes an MLflow run opened meanwhile).
    on_stored: Callable[[], Any] | None = None
    #: The digests of the files the study's model read as the study started
    #: (:func:`file_digests`): a model built later from files changed since is refused, so
    #: one run never mixes two models.
    files: Mapping[str, str] = field(default_factory=dict)

    def run(self, variant: SimulatorVariant, rows: Sequence[Mapping[str, float]], stage: str,
            replicates: bool = False) -> list[PointRecord]:
        """Simulate ``rows`` (full parameter dicts); records in the same order.

        See :meth:`run_keys`.
        """
        return [self.store.get(k) for k in self.run_keys(variant, rows, stage, replicates)]  # type: ignore[misc]

    def run_keys(self, variant: SimulatorVariant, rows: Sequence[Mapping[str, float]], stage: str,
                 replicates: bool = False) -> list[str]:
        """Simulate ``rows`` (full parameter dicts) that the store does not hold; their keys in order.

        With ``replicates=True`` (a design's runs) the n-th repeat of an identical row is a
        run of its own, keyed by its replicate index, so replicated runs are simulated and
        stored separately; otherwise identical rows share one simulation.
        With ``on_error = "stop"`` a failed point raises :class:`StudyError` after every
        finished point is stored; with ``"skip"`` failed points come back with their error.
        """
        rows = [{k: float(v) for k, v in row.items()} for row in rows]
        texts: list[str] = []
        keys = point_keys(variant.cache_settings, rows, texts)
        return self._run(variant, keys, texts, lambda index: [rows[i] for i in index], rows.__getitem__,
                         stage, {} if replicates else None)

    def run_table(self, variant: SimulatorVariant, points: pd.DataFrame, fixed: Mapping[str, float], stage: str,
                  replicates: bool = False, chunk: int = 32768) -> tuple[pd.DataFrame, tuple[str | None, ...]]:
        """Every row of ``points`` (plus ``fixed``), streamed in chunks: metrics (NaN rows where
        a point failed) and each row's error.

        Rows stay rows of a float matrix from the design to the store (keys, tasks and
        results included): a million-point design costs its metric matrix, not a million
        dicts; each chunk is on disk before the next is simulated.
        """
        names = list(variant.metric_names) or None
        seen: dict[str, int] | None = {} if replicates else None
        frames, errors = [], []
        fixed = {k: float(v) for k, v in fixed.items() if k not in points.columns}
        columns = [str(c) for c in points.columns] + list(fixed)
        values = points.to_numpy(dtype=float)
        for start in range(0, len(points), chunk):
            block = np.empty((min(chunk, len(points) - start), len(columns)))
            block[:, :values.shape[1]] = values[start:start + chunk]
            block[:, values.shape[1]:] = list(fixed.values())
            if np.isfinite(block).all():
                keys, texts = matrix_keys(variant.cache_settings, columns, block)
            else:  # non-finite parameters have their own canonical form
                texts = []
                keys = point_keys(variant.cache_settings, [dict(zip(columns, row)) for row in block.tolist()], texts)
            keys = self._run(variant, keys, texts, lambda index, b=block: pd.DataFrame(b[index], columns=columns),
                             lambda i, b=block: dict(zip(columns, b[i].tolist())), stage, seen)
            if names is None:
                first = next((self.store.get(k) for k in keys if self.store.finished(k)), None)
                names = list(first.metrics) if first is not None else []
            frames.append(pd.DataFrame(self.store.metrics(keys, names), columns=names))
            for key in keys:
                if self.store.finished(key):
                    errors.append(None)
                else:
                    record = self.store.get(key)
                    errors.append((record.error if record is not None else None) or "failed")
        metrics = pd.concat(frames, ignore_index=True) if frames else pd.DataFrame(columns=names or [])
        return metrics, tuple(errors)

    def _run(self, variant: SimulatorVariant, keys: list[str], texts: list[str], payload: Callable[[list[int]], Any],
             row_of: Callable[[int], dict[str, float]], stage: str, seen: dict[str, int] | None) -> list[str]:
        """Simulate the points ``keys`` the store does not hold; ``payload(indices)`` is a task's
        parameters, ``row_of(i)`` point ``i``'s; ``seen`` counts replicates (None: no replicates)."""
        start = time.perf_counter()
        changed = [(key, now) for key, now in file_digests(variant.cache_settings).items()
                   if key in self.files and now != self.files[key]]
        if changed:
            key, now = changed[0]
            raise StudyError(f"{stage}: a file {variant.model} reads changed while the study ran ({key} "
                             f"{self.files[key]} -> {now}); its points would mix two models: run the study again "
                             "with --resume")
        if seen is not None:
            for i, key in enumerate(keys):
                index = seen.get(key, 0)
                seen[key] = index + 1
                if index:  # the first run of a point is shared with every other stage
                    keys[i] = point_key(variant.cache_settings, {**row_of(i), "__replicate__": index})
        finished = self.store.finished
        todo: dict[str, int] = {}  # key -> its first row
        for i, key in enumerate(keys):
            if key not in todo and not finished(key):
                todo[key] = i
        done = [k for k in keys if finished(k)]
        # A point an earlier attempt finished counts once, where this run first takes it;
        # asked for again, it is reused like any point this run simulated itself.
        earlier = {k for k in done if k in self._initial}
        self._initial -= earlier
        self.counts["cached"] += len(earlier)
        self.counts["reused"] += len(done) - len(earlier)
        if todo:
            self._simulate(variant, list(todo), [texts[i] for i in todo.values()], list(todo.values()),
                           payload, row_of, stage)
        self.seconds += time.perf_counter() - start
        failed = [self.store.get(k) for k in keys if not finished(k)]
        failed = [r for r in failed if r is not None]
        if failed and self.on_error == "stop":
            first = failed[0]
            raise StudyError(
                f"{stage}: {len(set(r.key for r in failed))} point(s) failed; first {first.params}: {first.error} "
                "(finished points are kept; set study.on_error = \"skip\" to go on without them, or fix and --resume)"
            )
        return keys

    def _simulate(self, variant: SimulatorVariant, keys: list[str], texts: list[str], rows: list[int],
                  payload: Callable[[list[int]], Any], row_of: Callable[[int], dict[str, float]], stage: str) -> None:
        size = max(1, variant.batch_size)
        chunks = [range(i, min(i + size, len(keys))) for i in range(0, len(keys), size)]
        tasks = [(variant.spec, payload([rows[j] for j in chunk]), self.timeout) for chunk in chunks]
        bar = None
        if self.progress and len(keys) > 1:
            from tqdm import tqdm

            bar = tqdm(total=len(keys), desc=f"simulate {stage}", unit="pt", file=sys.stderr, leave=False)
        try:
            for index, result in self.executor.map(simulate_chunk, tasks):
                result = result.refusing_undefined(variant.finite)
                chunk = chunks[index]
                if result.note:
                    self._note(f"{stage}: {result.note}")
                params_of = lambda i, c=chunk: row_of(rows[c[i]])  # noqa: E731
                self.store.add_chunk([keys[j] for j in chunk], [texts[j] for j in chunk], result, params_of)
                n_failed = 0
                for i, error in enumerate(result.errors):
                    if error is not None:
                        n_failed += 1
                        self.failures.append({"stage": stage, "params": params_of(i), "error": error})
                self.counts["failed"] += n_failed
                self.counts["simulated"] += len(result) - n_failed
                if bar is not None:
                    bar.update(len(result))
                if self.on_stored is not None:
                    self.on_stored()
        finally:
            if bar is not None:
                bar.close()

    def __post_init__(self) -> None:
        self._initial = self.store.keys()  # what earlier attempts left in the store, until this run takes it

    def _note(self, message: str) -> None:
        """Say ``message`` once: on stderr now, and in the results' warnings."""
        generic = message.split(" (", 1)[0]
        if any(n.split(" (", 1)[0] == generic for n in self.notes):
            return
        self.notes.append(message)
        print(f"doeflow: warning: {message}", file=sys.stderr)

    @staticmethod
    def frame(records: Sequence[PointRecord], metric_names: Sequence[str] | None = None) -> pd.DataFrame:
        """Metrics as a DataFrame (NaN rows for failed points)."""
        names = list(metric_names) if metric_names else sorted({k for r in records if r.ok for k in r.metrics})
        data = [[(r.metrics or {}).get(n, np.nan) if r.ok else np.nan for n in names] for r in records]
        return pd.DataFrame(data, columns=names)
