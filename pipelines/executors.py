"""Where simulations run: ``serial``, ``process`` (concurrent.futures) or ``dask``.

Workers only simulate; the driver stores results and logs.  A task is a chunk of points:
many for the batched LTI models (one kernel call), one for expensive simulators.  Each
task returns, per point, its metrics or its error (as matrices: :class:`ChunkResult`),
so one bad point never costs the rest of its chunk.
"""

from __future__ import annotations

import json
import math
import os
import sys
import time
from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
from contextlib import contextmanager
from dataclasses import dataclass
from functools import lru_cache
from typing import Any, Callable, Iterator, Mapping, Sequence

import numpy as np
import pandas as pd

from doeflow.errors import ConfigError, DoeflowError, SimulationError, StudyError
from doeflow.registry import Registry

__all__ = ["EXECUTORS", "FILE_DIGESTS", "ChunkResult", "file_digests", "simulator_spec", "simulate_chunk",
           "trace_point", "make_executor", "run_with_timeout"]

EXECUTORS = Registry("executor")


# ---------------------------------------------------------------------------- the task


#: The settings that identify the files a model reads: a python: model's source, an FMU, a
#: road profile.
FILE_DIGESTS = ("source_sha256", "fmu_sha256", "road_sha256")


def file_digests(settings: Mapping[str, Any] | None) -> dict[str, str]:
    """The :data:`FILE_DIGESTS` a model's ``settings()`` hold, as text."""
    return {key: str(settings[key]) for key in FILE_DIGESTS if settings and settings.get(key)}


def simulator_spec(model: str, settings: dict[str, Any], identity: dict[str, Any] | None = None) -> str:
    """A picklable, hashable description: JSON of model + settings, and the digests of the
    files the driver's model read (from its ``settings()``, ``identity``).

    With them in the spec, a worker that outlives a study (an external Dask cluster's, or
    this process's for the next study) builds the model again after a file changed instead
    of simulating the old one, and refuses to simulate one whose files changed under it.
    """
    return json.dumps({"model": model, "settings": settings, "files": file_digests(identity)}, sort_keys=True,
                      default=str)


@lru_cache(maxsize=16)
def _simulator(spec: str):
    from doeflow.simulators import make_simulator

    data = json.loads(spec)
    simulator = make_simulator(data["model"], **data["settings"])
    built = simulator.settings()
    for key, digest in data.get("files", {}).items():
        if str(built.get(key)) != digest:
            raise SimulationError(f"{data['model']}: a file it reads changed while the study ran ({key} {digest} "
                                  f"-> {built.get(key)}); its points would mix two models: run the study again "
                                  "with --resume")
    return simulator


def _timed_child(fn: Callable[[], Any], connection) -> None:
    try:
        connection.send(("value", fn()))
    except BaseException as exc:  # noqa: BLE001 - sent back and re-raised in the parent
        try:
            connection.send(("error", exc))
        except Exception:  # noqa: BLE001 - an exception that does not pickle
            connection.send(("error", RuntimeError(f"{type(exc).__name__}: {exc}")))
    finally:
        connection.close()


def run_with_timeout(fn: Callable[[], Any], timeout: float | None):
    """Run ``fn`` with a wall-clock limit in a child process that is killed at the deadline.

    The child is forked (it shares the loaded simulator, nothing is pickled on the way in),
    so a point that hangs is stopped, not left running in a thread; the next point gets a
    fresh child.
    """
    if timeout is None:
        return fn()
    import multiprocessing

    context = multiprocessing.get_context("fork")
    receiver, sender = context.Pipe(duplex=False)
    child = context.Process(target=_timed_child, args=(fn, sender), daemon=True)
    child.start()
    sender.close()
    try:
        if not receiver.poll(timeout):
            raise TimeoutError(f"no result within {timeout:g} s (its process was stopped)")
        try:
            kind, value = receiver.recv()
        except EOFError:
            raise RuntimeError(f"the simulation process died (exit code {child.exitcode})") from None
    finally:
        if child.is_alive():
            child.kill()
        child.join(5)
        receiver.close()
    if kind == "error":
        raise value
    return value


def _defined_metrics(row: pd.Series) -> dict[str, float]:
    metrics = {str(k): float(v) for k, v in row.items()}
    bad = [k for k, v in metrics.items() if math.isnan(v)]
    if bad:
        raise ValueError(f"non-finite metric {bad[0]} = nan")
    return metrics


@dataclass(frozen=True)
class ChunkResult:
    """What a task returns: one row per point of its chunk, as matrices (cheap to pickle
    and to store), not one dict per point.

    ``values[i]`` holds point ``i``'s metrics ``names`` (NaN where the point failed, or
    where its model did not report that metric; infinite where the model says so);
    ``errors[i]`` is None or why it failed; ``seconds[i]`` its share of the wall time;
    ``note`` is said once by the driver.
    """

    names: tuple[str, ...]
    values: np.ndarray
    errors: tuple[str | None, ...]
    seconds: np.ndarray
    note: str | None = None

    def __len__(self) -> int:
        return len(self.errors)

    def refusing_undefined(self, names: tuple[str, ...] | None) -> ChunkResult:
        """This result with the points failed where one of ``names`` (None: every metric of
        the chunk) is infinite or missing (a model that returned it for other points, or
        never): the metrics a study models must be numbers at every point."""
        if not self.names:
            return self
        wanted = self.names if names is None else tuple(names)
        columns = [self.names.index(name) if name in self.names else None for name in wanted]
        present = [j for j in columns if j is not None]
        never = [name for name, j in zip(wanted, columns) if j is None]
        ok = np.array([error is None for error in self.errors], dtype=bool)
        undefined = ~np.isfinite(self.values[:, present]).all(axis=1) if present else np.zeros(len(self), dtype=bool)
        bad = ok & (undefined | bool(never))
        if not bad.any():
            return self
        values, errors = self.values.copy(), list(self.errors)
        for i in np.flatnonzero(bad).tolist():
            j = next((j for j in present if not np.isfinite(values[i, j])), None)
            if j is not None and np.isinf(values[i, j]):
                errors[i] = f"non-finite metric {self.names[j]} = {values[i, j]}"
            else:
                name = self.names[j] if j is not None else never[0]
                errors[i] = f"no metric {name}: the model did not return it at this point"
            values[i] = np.nan
        return ChunkResult(self.names, values, tuple(errors), self.seconds, self.note)

    def metrics(self, i: int) -> dict[str, float] | None:
        """Point ``i``'s metrics as a dict (None if it failed)."""
        if self.errors[i] is not None:
            return None
        return {n: v for n, v in zip(self.names, self.values[i].tolist()) if not math.isnan(v)}


def _frame(rows: pd.DataFrame | Sequence[dict[str, float]]) -> pd.DataFrame:
    return rows if isinstance(rows, pd.DataFrame) else pd.DataFrame(list(rows))


def simulate_chunk(spec: str, rows: pd.DataFrame | Sequence[dict[str, float]],
                   timeout: float | None = None) -> ChunkResult:
    """Simulate a chunk of points (a frame, or dicts of parameters): a :class:`ChunkResult`.

    The whole chunk goes to ``simulate_many`` at once (the batched kernel); if that fails
    the points are retried one by one so the failure is pinned to the points that cause it.
    """
    simulator = _simulator(spec)
    frame = _frame(rows)
    n = len(frame)
    start = time.perf_counter()
    note = None
    if n > 1 and timeout is None:
        try:
            result = simulator.simulate_many(frame)
            if len(result) != n:
                raise ValueError(f"{len(result)} rows of metrics for {n} points")
        except Exception as exc:  # noqa: BLE001 - isolate the failing points below
            note = (f"a batch of {n} points failed as a whole ({type(exc).__name__}: {exc}); "
                    "its points were simulated one at a time to find the failing ones (much slower)")
        else:
            names = tuple(str(c) for c in result.columns)
            values = result.to_numpy(dtype=float, copy=True)  # written below; pandas 3 views are read-only
            # NaN is a failed computation; an infinite value (an undamped mode's H2 index) is
            # the model's answer, which the driver refuses only for the metrics a study uses.
            defined = ~np.isnan(values).any(axis=1)
            errors: list[str | None] = [None] * n
            for i in np.flatnonzero(~defined).tolist():
                errors[i] = f"non-finite metric {names[int(np.flatnonzero(np.isnan(values[i]))[0])]} = nan"
                values[i] = np.nan
            return ChunkResult(names, values, tuple(errors), np.full(n, (time.perf_counter() - start) / n))
    points: list[dict[str, float] | None] = []
    errors, seconds = [], []
    for row in frame.to_dict("records"):
        t0 = time.perf_counter()
        try:
            result = run_with_timeout(lambda: simulator.simulate_many(pd.DataFrame([row])), timeout)
            points.append(_defined_metrics(result.iloc[0]))
            errors.append(None)
        except Exception as exc:  # noqa: BLE001 - the user's simulator: record, do not crash
            points.append(None)
            errors.append(str(exc) if isinstance(exc, DoeflowError) else f"{type(exc).__name__}: {exc}")
        seconds.append(time.perf_counter() - t0)
    names = tuple(dict.fromkeys(name for point in points if point for name in point))
    values = np.array([[(point or {}).get(name, np.nan) for name in names] for point in points],
                      dtype=float).reshape(n, len(names))
    return ChunkResult(names, values, tuple(errors), np.array(seconds, dtype=float), note)


def trace_point(spec: str, params: Mapping[str, float], outputs: Sequence[str], timeout: float | None = None,
                max_samples: int = 2000) -> tuple[np.ndarray, dict[str, np.ndarray]] | str:
    """One design's time and ``outputs`` for the report, simulated on a worker and decimated to about
    ``max_samples`` samples, or its error as text (a figure's input: its failure is only a note)."""
    try:
        simulator = _simulator(spec)
        result = run_with_timeout(lambda: simulator.simulate(dict(params)), timeout)
        missing = [out for out in outputs if out not in result.outputs]
        if result.time is None or missing:
            return f"the model gave no time series{f' of {missing[0]}' if missing else ''}"
        step = max(1, len(result.time) // max_samples)
        return (np.asarray(result.time[::step], dtype=float),
                {out: np.asarray(result.outputs[out][::step], dtype=float) for out in outputs})
    except Exception as exc:  # noqa: BLE001 - the user's simulator: reported, not raised
        return f"{type(exc).__name__}: {exc}"


# ---------------------------------------------------------------------------- executors


def _warm_up() -> None:
    """Import what every task needs (run on each new worker)."""
    import doeflow.simulators  # noqa: F401


def _leave_ctrl_c_to_the_study() -> None:
    """On a worker of the study's own LocalCluster: Ctrl-C reaches the study's whole process
    group, and the study closes its cluster itself (the worker would print tracebacks).

    SIGTERM keeps its disposition.  The worker was started with both signals held
    (:func:`doeflow.runtime.signals_held`); they are released here, but a SIGTERM that came
    meanwhile stays blocked: the study got it too and closes the cluster (the nanny stops
    its worker, killing it if need be), and a worker that died now would have the
    scheduler log errors.
    """
    import signal

    from doeflow.runtime import release_held_signals

    try:
        signal.signal(signal.SIGINT, signal.SIG_IGN)
    except ValueError:  # not the worker's main thread: leave it as it is
        return
    release_held_signals(keep_pending_sigterm=True)


class Executor:
    """Runs tasks ``(fn, *args)`` and yields ``(index, result)`` as they complete."""

    name = ""

    def __init__(self, workers: int | None = None, address: str | None = None) -> None:
        self.workers = workers or max(1, os.cpu_count() or 1)
        self.address = address

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()

    def close(self) -> None:
        pass

    def check(self) -> None:
        """Fail before anything is written or simulated when the executor cannot work."""

    def map(self, fn, tasks: Sequence[tuple]) -> Iterator[tuple[int, Any]]:
        raise NotImplementedError


@EXECUTORS.register("serial")
class SerialExecutor(Executor):
    def map(self, fn, tasks):
        for i, args in enumerate(tasks):
            yield i, fn(*args)


@EXECUTORS.register("process")
class ProcessExecutor(Executor):
    def __init__(self, workers=None, address=None):
        super().__init__(workers, address)
        self._pool: ProcessPoolExecutor | None = None

    def _ensure(self) -> ProcessPoolExecutor:
        if self._pool is None:
            from doeflow.runtime import leave_interrupts_to_the_study

            self._pool = ProcessPoolExecutor(max_workers=self.workers, initializer=leave_interrupts_to_the_study,
                                             initargs=(True,))
            from doeflow.runtime import signals_held

            with signals_held():  # forked now (the first task starts every worker), with the signals held
                self._pool.submit(int)
        return self._pool

    def __exit__(self, exc_type, *exc):
        if exc_type is not None and issubclass(exc_type, KeyboardInterrupt) and self._pool is not None:
            # An interrupted study does not wait for the simulations still running.
            from doeflow.runtime import quiet_cancelled_futures

            with quiet_cancelled_futures():  # close() joins the pool's manager thread inside the block
                for process in list(self._pool._processes.values()):  # noqa: SLF001 - no public way before 3.14
                    process.terminate()
                return self.close()
        self.close()

    def map(self, fn, tasks):
        pool = self._ensure()
        futures = {pool.submit(fn, *args): i for i, args in enumerate(tasks)}
        pending = set(futures)
        try:
            while pending:
                done, pending = wait(pending, return_when=FIRST_COMPLETED)
                for future in done:
                    yield futures[future], future.result()
        finally:
            for future in pending:
                future.cancel()

    def close(self):
        if self._pool is not None:
            self._pool.shutdown(wait=True, cancel_futures=True)
            self._pool = None


@contextmanager
def _signals_held():
    """:func:`doeflow.runtime.signals_held` while the study's LocalCluster starts (a second or
    two): its workers start with Ctrl-C and SIGTERM held, and the study closes the cluster
    once it has started.  Without it a group's signal ended the workers in their
    interpreter's start-up, and the worker, the scheduler and Dask's exit handler printed
    tracebacks and errors."""
    from multiprocessing import resource_tracker

    from doeflow.runtime import signals_held

    # Started now, not by the cluster: starting it unblocks SIGINT and SIGTERM in the
    # thread that does (CPython's resource_tracker), which would undo the hold there.
    resource_tracker.ensure_running()
    with signals_held():
        yield


def _local_cluster(workers: int):
    """A LocalCluster of ``workers`` single-threaded processes on 127.0.0.1."""
    from distributed import LocalCluster
    from distributed.deploy.spec import SpecCluster

    before = set(SpecCluster._instances)
    try:
        return LocalCluster(n_workers=workers, threads_per_worker=1, processes=True, host="127.0.0.1",
                            dashboard_address=None, silence_logs=40)
    except BaseException:
        # A cluster that failed to start: close what was made, or Dask's exit handler
        # fails on it with a traceback.
        for cluster in set(SpecCluster._instances) - before:
            _close_quietly(cluster)
            SpecCluster._instances.discard(cluster)
        raise


def _close_quietly(cluster) -> None:
    """Close a cluster that may be half started; its failures are not the study's."""
    try:
        cluster.close(timeout=5)
    except BaseException:  # noqa: BLE001 - workers already gone, a timeout, a second interrupt
        pass


@EXECUTORS.register("dask")
class DaskExecutor(Executor):
    """A ``distributed`` client: a LocalCluster on 127.0.0.1, or ``address`` of a scheduler."""

    def __init__(self, workers=None, address=None):
        super().__init__(workers, address)
        self._client = None
        self._cluster = None

    def check(self):
        """An existing scheduler must accept a connection now (a study with a wrong address
        fails before its run and point store are made, not after the first stage)."""
        if not self.address:
            return
        from urllib.parse import urlsplit

        parts = urlsplit(self.address if "://" in self.address else f"tcp://{self.address}")
        if parts.scheme not in ("tcp", "tls"):
            return  # another transport (ucx, inproc): the client says what is wrong
        try:
            port = parts.port or 8786  # the scheduler's default port, as Dask takes it
        except ValueError:
            port = None
        if not parts.hostname or port is None:
            raise ConfigError(f"--dask-address: expected tcp://HOST:PORT, got {self.address!r}")
        import socket

        try:
            socket.create_connection((parts.hostname, port), timeout=5).close()
        except OSError as exc:
            raise StudyError(f"--dask-address: no Dask scheduler answers at {self.address} "
                             f"({exc.strerror or exc})") from None

    def _ensure(self):
        if self._client is None:
            from distributed import Client

            if self.address:
                self._client = Client(self.address, timeout="10s")
            else:
                with _signals_held():
                    self._cluster = _local_cluster(self.workers)
                    self._client = Client(self._cluster)
                    self._client.run(_leave_ctrl_c_to_the_study)
            # Workers import the simulator's modules the way the driver does, and import
            # doeflow's simulators now, once, rather than inside the first timed task.
            path = list(sys.path)
            self._client.run(lambda: sys.path.extend(p for p in path if p not in sys.path))
            self._client.run(_warm_up)
        return self._client

    def map(self, fn, tasks):
        from distributed import as_completed

        client = self._ensure()
        futures = {client.submit(fn, *args, pure=False): i for i, args in enumerate(tasks)}
        try:
            for future in as_completed(list(futures)):
                yield futures[future], future.result()
        finally:
            for future in futures:
                if not future.done():
                    future.cancel()

    def close(self):
        if self._client is not None:
            self._client.close()
            self._client = None
        if self._cluster is not None:
            self._cluster.close()
            self._cluster = None


def make_executor(name: str, workers: int | None = None, address: str | None = None) -> Executor:
    cls = EXECUTORS.lookup(name, "--executor")
    if address and name != "dask":
        raise ConfigError("--dask-address: applies only with --executor dask")
    if workers is not None and workers < 1:
        raise ConfigError(f"--workers: must be >= 1, got {workers}")
    if workers is not None and name == "serial":
        # Silently serial, a study asked for N workers would run N times slower than asked.
        raise ConfigError("--workers: applies only with --executor process or dask (serial, the default, "
                          "simulates one point at a time)")
    return cls(workers, address)
