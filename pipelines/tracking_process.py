"""The study's MLflow tracker in a process of its own, opened while the study computes.

Setting MLflow up costs about two seconds of one core before the first thing is logged:
importing it (1.2 s) and building its SQLAlchemy store (0.8 s, the ORM's mappers).  A cheap
study spends about as long on its own DOE, fits and optimisation.  :class:`TrackingProcess`
starts one process (a fresh interpreter, safe next to any threads of the study) when the
study checks its store; that process opens the store and the run while the study
runs its stages, then performs every tracking call the study makes, in order.  It is the
only process that writes to the store: the study's process logs through it, and simulation
workers never do.

* The process starts with the ``doeflow run`` command and imports MLflow at once; it creates
  or opens nothing until the study checks its store, so a study that fails to load leaves
  no store behind.
* Calls that return something (``status``, ``children``, ``close``) wait for the answer;
  the others are posted and the study goes on (the results are logged while the report is
  drawn); a posted call's failure is raised by the next call that waits, at the latest when
  the run is closed.  The run is opened with :meth:`TrackingProcess.open_later`, which
  returns at once.
* Every error comes back as the :class:`~doeflow.errors.TrackingError` (or other
  :class:`~doeflow.errors.DoeflowError`) the same call raises in :class:`MlflowTracker`.
* The process ignores SIGINT and SIGTERM: an interrupted study closes its run as KILLED
  through it and then stops it.  When the study's process dies without stopping it (a
  hard kill), the process sees its pipe close, closes the run it opened as FAILED (a
  ``--resume`` continues that run), and exits.
"""

from __future__ import annotations

import itertools
import os
import signal
import socket
import subprocess
import sys
from multiprocessing.connection import Connection
from pathlib import Path
from typing import Any

from doeflow import errors
from doeflow.errors import DoeflowError, TrackingError
from doeflow.pipelines.tracking import (MlflowTracker, RunInfo, check_server, default_tracking_uri, open_study_run,
                                       sync_children)
from doeflow.runtime import release_held_signals, signals_held, tune_collector

__all__ = ["TrackingProcess", "PendingRun", "default_tracker"]

#: The tag a run gets when the study's process died without closing it.
_ORPHAN = "killed: the study's process ended without closing the run (closed by its tracking process)"


def _portable(exc: BaseException) -> tuple[str, str]:
    """An exception as (class name, message): a DoeflowError keeps its class, anything else is a TrackingError."""
    if isinstance(exc, DoeflowError):
        return type(exc).__name__, str(exc)
    return "TrackingError", f"MLflow failed: {type(exc).__name__}: {exc}"


def _rebuilt(name: str, message: str) -> DoeflowError:
    cls = getattr(errors, name, TrackingError)
    if not (isinstance(cls, type) and issubclass(cls, DoeflowError)):
        cls = TrackingError
    return cls(message)


def _warm(tracking_uri: str) -> None:
    """Import what the first request needs (MLflow's client and, for a local store, its ORM)."""
    try:
        import mlflow.entities  # noqa: F401
        import mlflow.tracking  # noqa: F401

        if not tracking_uri.startswith(("http://", "https://")):
            import mlflow.store.tracking.sqlalchemy_store  # noqa: F401
    except Exception:  # noqa: BLE001 - the first request that needs it says what is wrong
        pass


def _serve(conn, tracking_uri: str, artifact_root: str) -> None:
    """The tracking process: import MLflow at once, then answer requests until told to stop."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # the study decides when tracking ends
    signal.signal(signal.SIGTERM, signal.SIG_IGN)
    release_held_signals()  # held by the study while this interpreter started (start)
    tune_collector()  # MLflow's import: the collector runs 1/14 as often (doeflow.runtime)
    _warm(tracking_uri)  # while the study loads and plans; nothing is created before ``check``
    tune_collector(freeze=True)  # MLflow's modules, imported for good
    tracker = MlflowTracker(tracking_uri, Path(artifact_root))
    opened: set[str] = set()

    def close_orphans() -> None:
        """The study's process is gone without stopping us: close the runs it left open."""
        for run_id in opened:
            try:
                tracker.set_tags(run_id, {"doeflow.error": _ORPHAN})
                tracker.close(run_id, "FAILED")
            except Exception:  # noqa: BLE001 - nobody is left to tell
                pass

    while True:
        try:
            message = conn.recv()
        except (EOFError, OSError):
            close_orphans()
            return
        if message is None:
            return
        request_id, method, args = message
        try:
            if method == "open_study_run":
                value: Any = open_study_run(tracker, *args)
                opened.add(value.run_id)
            elif method == "sync_children":
                value = sync_children(tracker, *args)
            else:
                value = getattr(tracker, method)(*args)
                if method == "close":
                    opened.discard(args[0])
            reply = (request_id, True, value)
        except Exception as exc:  # noqa: BLE001 - every failure goes back to the study
            reply = (request_id, False, _portable(exc))
        try:
            conn.send(reply)
        except OSError:  # a broken pipe: the study's process is gone
            close_orphans()
            return


class PendingRun:
    """A run the tracking process is opening: :meth:`ready` asks, :meth:`get` waits for it."""

    def __init__(self, tracker: "TrackingProcess", request_id: int) -> None:
        self._tracker, self._request_id = tracker, request_id

    def ready(self) -> bool:
        return self._tracker._answered(self._request_id)

    def get(self) -> RunInfo:
        return self._tracker._result(self._request_id)


class TrackingProcess:
    """A :class:`~doeflow.pipelines.tracking.Tracker` whose MLflow calls run in another process.

    Parameters
    ----------
    tracking_uri : str, optional
        As for :class:`MlflowTracker` (default :func:`default_tracking_uri`).
    artifact_root : Path, optional
        Where a new experiment of a local store keeps its artifacts (default ``./mlartifacts``).
    """

    def __init__(self, tracking_uri: str | None = None, artifact_root: Path | None = None) -> None:
        self.tracking_uri = tracking_uri or default_tracking_uri()
        self.artifact_root = artifact_root or Path.cwd() / "mlartifacts"
        self._process = None
        self._conn = None
        self._ids = itertools.count()
        self._answers: dict[int, tuple[bool, Any]] = {}
        self._posted: list[int] = []  # requests nobody waits for; their errors come with the next answer
        self._asked = False

    # -- the process

    def start(self) -> None:
        """Start the tracking process (it imports MLflow at once, and opens nothing); idempotent."""
        if self._process is not None:
            return
        # A new interpreter running this module (not multiprocessing's spawn, which would
        # import the caller's main script again), talking over a socket pair.
        ours, theirs = socket.socketpair()
        # Started with Ctrl-C and SIGTERM held: one that came during the interpreter's
        # start-up would stop it with "Fatal Python error" before it ignores them.  A held
        # signal is raised when the block ends, once the process is ours to stop.
        with signals_held():
            try:
                process = subprocess.Popen(
                    # -P: the study's folder is not put on the child's module path.
                    [sys.executable, "-P", "-m", __name__, str(theirs.fileno()), self.tracking_uri,
                     str(self.artifact_root)],
                    pass_fds=(theirs.fileno(),), stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL)
            except OSError as exc:
                ours.close()
                raise TrackingError(f"cannot start the tracking process: {exc}") from None
            finally:
                theirs.close()
            self._process, self._conn = process, Connection(ours.detach())

    def stop(self, timeout: float = 60.0) -> None:
        """Let the process finish what it was asked, then end it (terminated after ``timeout`` s)."""
        process, conn = self._process, self._conn
        if process is None:
            return
        self._process = self._conn = None
        if not self._asked:
            # Never asked anything (a study that failed to load, a finished one resumed): it
            # has only imported MLflow, so it ends now instead of after its imports.
            process.kill()
        else:
            try:
                conn.send(None)
            except (BrokenPipeError, OSError):
                pass
        try:
            process.wait(timeout)
        except subprocess.TimeoutExpired:
            process.kill()
            process.wait(10)
        finally:
            conn.close()

    def _submit(self, method: str, *args: Any) -> int:
        if self._process is None:
            self.start()
        request_id = next(self._ids)
        self._asked = True
        try:
            self._conn.send((request_id, method, args))
        except (BrokenPipeError, OSError):
            raise self._died() from None
        return request_id

    def _died(self) -> TrackingError:
        code = self._process.poll() if self._process is not None else None
        return TrackingError(f"the tracking process ended unexpectedly (exit code {code}); "
                             f"nothing more was logged to {self.tracking_uri}")

    def _read(self) -> None:
        try:
            request_id, ok, value = self._conn.recv()
        except (EOFError, OSError):
            raise self._died() from None
        self._answers[request_id] = (ok, value)

    def _answered(self, request_id: int) -> bool:
        while request_id not in self._answers and self._conn is not None and self._conn.poll(0):
            self._read()
        return request_id in self._answers

    def _result(self, request_id: int) -> Any:
        while request_id not in self._answers:
            if self._conn is None:
                raise TrackingError("the tracking process was stopped")
            self._read()
        # Answers come in order: every request posted before this one has its answer too,
        # and the first that failed is the error of this call.
        earlier = [posted for posted in self._posted if posted < request_id]
        self._posted = [posted for posted in self._posted if posted > request_id]
        for posted in earlier:
            ok, value = self._answers.pop(posted)
            if not ok:
                raise _rebuilt(*value)
        ok, value = self._answers[request_id]  # kept: a PendingRun may be asked again
        if not ok:
            raise _rebuilt(*value)
        return value

    def _call(self, method: str, *args: Any) -> Any:
        return self._result(self._submit(method, *args))

    def _post(self, method: str, *args: Any) -> None:
        """Ask without waiting: a failure is raised by the next call that waits (or :meth:`flush`)."""
        self._posted.append(self._submit(method, *args))

    def flush(self) -> None:
        """Wait until every request so far is done; raise the first that failed."""
        if self._posted:
            last = self._posted.pop()
            self._result(last)
            self._answers.pop(last, None)

    # -- the Tracker protocol

    def check(self) -> None:
        """A tracking server must answer now; a local store is opened by the process, in the background."""
        check_server(self.tracking_uri)
        self._post("check")  # its failure is the failure of the run's opening

    def open_later(self, experiment: str, run_name: str, tags, resume_run_id: str | None,
                   description: str | None) -> PendingRun:
        """Open (or resume) the study's run and describe its experiment, without waiting."""
        return PendingRun(self, self._submit("open_study_run", experiment, run_name, dict(tags), resume_run_id,
                                             description))

    def open(self, experiment, run_name, tags, resume_run_id=None):
        return self._call("open", experiment, run_name, dict(tags), resume_run_id)

    def status(self, run_id):
        return self._call("status", run_id)

    def children(self, parent):
        return self._call("children", parent)

    def child(self, parent, name, params, metrics, tags):
        return self._call("child", parent, name, dict(params), dict(metrics), dict(tags))

    def close(self, run_id, status):
        return self._call("close", run_id, status)

    # What returns nothing is posted: the study goes on while the process logs.

    def log_params(self, run_id, params):
        self._post("log_params", run_id, dict(params))

    def log_metrics(self, run_id, metrics):
        self._post("log_metrics", run_id, dict(metrics))

    def log_metric_history(self, run_id, key, points):
        self._post("log_metric_history", run_id, key, [(int(s), v) for s, v in points])

    def set_tags(self, run_id, tags):
        self._post("set_tags", run_id, dict(tags))

    def log_artifact(self, run_id, path, artifact_path=None):
        self._post("log_artifact", run_id, Path(path).resolve(), artifact_path)

    def log_table(self, run_id, table, artifact_file):
        self._post("log_table", run_id, table, artifact_file)

    def describe_experiment(self, experiment_id, description):
        self._post("describe_experiment", experiment_id, description)

    def log_datasets(self, run_id, tables):
        self._post("log_datasets", run_id, dict(tables))

    def delete_run(self, run_id):
        self._post("delete_run", run_id)

    def sync_children(self, parent, wanted):
        """:func:`~doeflow.pipelines.tracking.sync_children` as one request (posted)."""
        self._post("sync_children", parent, dict(wanted))


def default_tracker(tracking_uri: str | None = None):
    """A study's tracker: a :class:`TrackingProcess`, or an in-process :class:`MlflowTracker`
    where file descriptors cannot be handed to a child (not POSIX)."""
    return TrackingProcess(tracking_uri) if os.name == "posix" else MlflowTracker(tracking_uri)


if __name__ == "__main__":  # the tracking process: python -m doeflow.pipelines.tracking_process FD URI ROOT
    _serve(Connection(int(sys.argv[1])), sys.argv[2], sys.argv[3])
    sys.stdout.flush()
    sys.stderr.flush()
    # Every call was committed before it was answered: skip tearing MLflow's modules down.
    os._exit(0)
