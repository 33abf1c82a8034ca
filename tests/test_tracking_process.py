"""The tracking process: MLflow in a process of its own, opened while the study computes."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
from mlflow.tracking import MlflowClient

from doeflow.errors import TrackingError
from doeflow.pipelines.cli import main
from doeflow.pipelines.tracking_process import TrackingProcess

from .conftest import BRANIN_STUDY, ROOT, descendants, living, write_study


def _tracking_processes(pid: int) -> list[int]:
    """Living tracking processes started by ``pid`` (or its children)."""
    pids = []
    for child in descendants(pid):
        try:
            if b"doeflow.pipelines.tracking_process" in Path(f"/proc/{child}/cmdline").read_bytes():
                pids.append(child)
        except OSError:
            pass
    return pids


def _tracking_children() -> list[int]:
    return _tracking_processes(os.getpid())


def _slow_study_with_an_open_run(workdir: Path, report: bool = False, args: tuple[str, ...] = (),
                                 **popen) -> tuple[subprocess.Popen, Path]:
    """``doeflow run`` on a Branin study of 0.05 s a point, once its run's id is in the state.

    ``report``: with the report, so its figure server and two figure workers start too.
    """
    text = BRANIN_STUDY.replace("python:tests.toy_models:branin", "python:tests.toy_models:counting_branin")
    study = write_study(workdir, text)
    env = dict(os.environ, PYTHONPATH=str(ROOT), MLFLOW_DISABLE_TELEMETRY="true", DOEFLOW_TEST_SLEEP="0.05",
               DOEFLOW_TEST_LOG=str(workdir / "calls.jsonl"), DOEFLOW_REPORT_WORKERS="2")
    env.pop("MLFLOW_TRACKING_URI", None)
    process = subprocess.Popen([sys.executable, "-m", "doeflow.pipelines.cli", "run", str(study), "--quiet",
                                *([] if report else ["--no-report"]), *args], cwd=workdir, env=env,
                               stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True, **popen)
    state = workdir / "doeflow-out" / "branin" / ".doeflow" / "state.json"
    deadline = time.time() + 120
    while time.time() < deadline and not (state.exists() and json.loads(state.read_text()).get("run_id")):
        time.sleep(0.1)
    return process, state


def _signal_the_group(process: subprocess.Popen, sig: int, helpers: list[int]) -> None:
    """Send ``sig`` to the study's whole process group, as a terminal or a scheduler does; the
    study must end with exit code 130 and one line, and ``helpers`` with it."""
    os.killpg(process.pid, sig)
    try:
        code = process.wait(timeout=60)
    finally:
        if process.poll() is None:  # hung: end the group so that the next tests run
            os.killpg(process.pid, signal.SIGKILL)
            process.wait(timeout=30)
    err = process.stderr.read()
    assert code == 130 and [line for line in err.splitlines() if line.strip()] == ["doeflow: interrupted"], err
    deadline = time.time() + 15
    while time.time() < deadline and living(helpers):
        time.sleep(0.2)
    assert not living(helpers)


def _run_status(workdir: Path, state: Path) -> str:
    run_id = json.loads(state.read_text())["run_id"]
    return MlflowClient(tracking_uri=f"sqlite:///{workdir / 'mlflow.db'}").get_run(run_id).info.status


def test_calls_and_errors_cross_the_process(tmp_path):
    tracker = TrackingProcess(f"sqlite:///{tmp_path / 'mlflow.db'}", artifact_root=tmp_path / "mlartifacts")
    tracker.check()
    try:
        pending = tracker.open_later("exp", "run", {"k": "v"}, None, "what the study is")
        info = pending.get()
        assert pending.ready() and pending.get() == info  # asked again: the same run
        assert tracker._process.pid != os.getpid()
        tracker.log_params(info.run_id, {"a": 1})
        tracker.log_metrics(info.run_id, {"m": 2.5})
        # A history logged twice (a resumed study): each step once; steps without a value left out.
        tracker.log_metric_history(info.run_id, "h", [(3, 1.0), (4, None), (5, 0.5)])
        tracker.log_metric_history(info.run_id, "h", [(3, 1.0), (5, 0.5), (6, float("nan")), (7, 0.25)])
        (tmp_path / "note.txt").write_text("hello")
        tracker.log_artifact(info.run_id, tmp_path / "note.txt")
        tracker.log_params(info.run_id, {"a": 2})  # posted: the caller goes on
        with pytest.raises(TrackingError, match="already logged with another value"):
            tracker.status(info.run_id)  # the next call that waits raises it, once
        assert tracker.status(info.run_id) == "RUNNING"
        assert tracker.status("0" * 32) is None
        tracker.close(info.run_id, "FINISHED")
    finally:
        tracker.stop()
    assert not _tracking_children()
    client = MlflowClient(tracking_uri=f"sqlite:///{tmp_path / 'mlflow.db'}")
    run = client.get_run(info.run_id)
    assert run.info.status == "FINISHED" and run.data.params == {"a": "1"}
    assert run.data.metrics == {"m": 2.5, "h": 0.25}  # a history's latest step is the run's value
    assert [(m.step, m.value) for m in client.get_metric_history(info.run_id, "h")] == [(3, 1.0), (5, 0.5), (7, 0.25)]
    assert run.data.tags["k"] == "v"
    assert client.get_experiment(info.experiment_id).tags["mlflow.note.content"] == "what the study is"
    assert [a.path for a in client.list_artifacts(info.run_id)] == ["note.txt"]


def test_a_store_that_cannot_open_is_a_tracking_error(tmp_path):
    (tmp_path / "file").write_text("")  # a file where the store's folder should be
    tracker = TrackingProcess(f"sqlite:///{tmp_path / 'file' / 'mlflow.db'}", artifact_root=tmp_path / "art")
    tracker.check()  # returns at once: the store opens in the background
    try:
        pending = tracker.open_later("exp", "run", {}, None, None)
        with pytest.raises(TrackingError, match="cannot open the tracking store"):
            pending.get()
        with pytest.raises(TrackingError, match="cannot open the tracking store"):
            tracker.close("0" * 32, "FAILED")  # every later call says the same
    finally:
        tracker.stop()
    assert not _tracking_children()


def test_a_study_on_a_store_that_cannot_open_fails_and_keeps_its_points(workdir, capsys):
    study = write_study(workdir, BRANIN_STUDY)
    (workdir / "file").write_text("")
    uri = f"sqlite:///{workdir / 'file' / 'mlflow.db'}"
    assert main(["run", str(study), "--quiet", "--no-report", "--tracking-uri", uri]) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "cannot open the tracking store" in err[0]
    state = workdir / "doeflow-out" / "branin" / ".doeflow"
    assert json.loads((state / "state.json").read_text())["status"] == "FAILED"
    assert not (workdir / "doeflow-out" / "branin" / "results.json").exists()
    # The store fails after MLflow's import (a second or more): the points simulated meanwhile stay.
    kept = [json.loads(line) for line in (state / "points.jsonl").read_text().splitlines()]
    assert kept and all(point["error"] is None for point in kept)
    assert not _tracking_children()


def test_the_driver_never_imports_mlflow(workdir):
    """A study's own process leaves MLflow to the tracking process (about 2 s of imports and ORM setup)."""
    study = write_study(workdir, BRANIN_STUDY)
    script = ("import sys; from doeflow.pipelines.cli import main; code = main(['run', sys.argv[1], '--quiet']); "
              "print(code, 'mlflow' in sys.modules, 'sqlalchemy' in sys.modules)")
    env = dict(os.environ, PYTHONPATH=str(ROOT), MLFLOW_DISABLE_TELEMETRY="true")
    env.pop("MLFLOW_TRACKING_URI", None)
    done = subprocess.run([sys.executable, "-c", script, str(study)], cwd=workdir, env=env, capture_output=True,
                          text=True, timeout=600)
    assert done.stdout.splitlines()[-1].split() == ["0", "False", "False"], done.stdout + done.stderr
    results = json.loads((workdir / "doeflow-out" / "branin" / "results.json").read_text())
    run = MlflowClient(tracking_uri=f"sqlite:///{workdir / 'mlflow.db'}").get_run(results["mlflow"]["run_id"])
    assert run.info.status == "FINISHED"
    assert "report.html" in {a.path for a in MlflowClient(tracking_uri=f"sqlite:///{workdir / 'mlflow.db'}")
                             .list_artifacts(run.info.run_id)}


@pytest.mark.slow
def test_sigterm_closes_the_run_as_killed_through_the_tracking_process(workdir):
    process, state = _slow_study_with_an_open_run(workdir, start_new_session=True)
    helpers = _tracking_processes(process.pid)
    assert helpers, "the tracking process runs beside the study"
    os.killpg(process.pid, signal.SIGTERM)  # the whole group, as a terminal or a scheduler does
    assert process.wait(timeout=120) == 130
    assert "interrupted" in process.stderr.read()
    run_id = json.loads(state.read_text())["run_id"]
    run = MlflowClient(tracking_uri=f"sqlite:///{workdir / 'mlflow.db'}").get_run(run_id)
    assert run.info.status == "KILLED" and "interrupted" in run.data.tags["doeflow.error"]
    assert not living(helpers)


@pytest.mark.slow
@pytest.mark.parametrize("sig, args", [(signal.SIGINT, ()), (signal.SIGTERM, ()),
                                       (signal.SIGINT, ("--executor", "process", "--workers", "2"))],
                         ids=["ctrl-c", "sigterm", "ctrl-c-process-executor"])
def test_a_signal_to_the_whole_group_ends_the_study_and_its_helpers_quietly(workdir, sig, args):
    # A terminal's Ctrl-C reaches every process of its foreground group, the figure server
    # and its workers (forked from the study) included, and the simulation workers; so does
    # a scheduler's SIGTERM.
    process, state = _slow_study_with_an_open_run(workdir, report=True, args=args, start_new_session=True)
    deadline = time.time() + 60
    forked: list[int] = []
    while time.time() < deadline and len(forked) < 3:  # the figure server and its two workers
        tracking = set(_tracking_processes(process.pid))
        forked = [pid for pid in descendants(process.pid) if pid not in tracking]
        time.sleep(0.1)
    assert len(forked) >= 3 and process.poll() is None, "the figure workers start while the study simulates"
    helpers = descendants(process.pid)
    _signal_the_group(process, sig, helpers)
    assert _run_status(workdir, state) == "KILLED"


@pytest.mark.slow
@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM], ids=["ctrl-c", "sigterm"])
@pytest.mark.parametrize("args", [(), ("--executor", "process", "--workers", "2")], ids=["serial", "process"])
def test_a_signal_while_helper_processes_are_forked_ends_the_study_quietly(workdir, sig, args):
    # The moment the study forks its first helper (the simulation pool, or the figure server
    # after the fit): an interrupted fork must neither print tracebacks nor hang the exit.
    process, state = _slow_study_with_an_open_run(workdir, report=True, args=args, start_new_session=True)
    deadline = time.time() + 60
    forked: list[int] = []
    while time.time() < deadline and not forked and process.poll() is None:
        tracking = set(_tracking_processes(process.pid))
        forked = [pid for pid in descendants(process.pid) if pid not in tracking]
        time.sleep(0.002)
    assert forked, "the study forks its helpers while it runs"
    _signal_the_group(process, sig, descendants(process.pid))
    assert _run_status(workdir, state) == "KILLED"


def _cmdline(pid: int) -> str:
    try:
        return Path(f"/proc/{pid}/cmdline").read_bytes().replace(b"\0", b" ").decode(errors="replace")
    except OSError:
        return ""


@pytest.mark.slow
@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGINT], ids=["sigterm", "ctrl-c"])
def test_a_signal_while_the_dask_cluster_starts_ends_the_study_quietly(workdir, sig):
    # The group's signal also ends the Dask workers being started: the scheduler, its event
    # loop and Dask's exit handler would each report that with a log line or a traceback.
    process, state = _slow_study_with_an_open_run(workdir, args=("--executor", "dask", "--workers", "2"),
                                                  start_new_session=True)
    deadline = time.time() + 60
    starting: list[int] = []
    while time.time() < deadline and not starting and process.poll() is None:
        starting = [pid for pid in descendants(process.pid) if "spawn_main" in _cmdline(pid)]
        time.sleep(0.01)
    assert starting, "the LocalCluster starts its worker processes once the run is open"
    helpers = descendants(process.pid)
    _signal_the_group(process, sig, helpers)  # a worker is starting: it has not yet left signals to the study
    assert _run_status(workdir, state) == "KILLED"


# The console script, with the command line's import slowed down and announced on stdout.
_SLOW_IMPORT = r"""
import importlib.abc, sys, time

class Slow(importlib.abc.MetaPathFinder):
    def find_spec(self, name, path, target=None):
        if name == "doeflow.pipelines.cli":
            print("importing", flush=True)
            time.sleep(30)
        return None

sys.meta_path.insert(0, Slow())
from doeflow.pipelines.console import console
sys.exit(console())
"""


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM], ids=["ctrl-c", "sigterm"])
def test_a_signal_while_the_command_loads_ends_it_in_one_line(workdir, sig):
    process = subprocess.Popen([sys.executable, "-c", _SLOW_IMPORT, "--version"], cwd=workdir,
                               stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        assert process.stdout.readline().strip() == "importing"
        process.send_signal(sig)
        code = process.wait(timeout=30)
    finally:
        if process.poll() is None:
            process.kill()
            process.wait(timeout=30)
    err = process.stderr.read()
    assert code == 130 and err.strip() == "doeflow: interrupted", err


@pytest.mark.slow
@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM], ids=["ctrl-c", "sigterm"])
@pytest.mark.parametrize("delay", [0.01, 0.03, 0.05])
def test_a_signal_while_the_tracking_process_starts_ends_the_study_quietly(workdir, sig, delay):
    study = write_study(workdir, BRANIN_STUDY)
    env = dict(os.environ, MLFLOW_DISABLE_TELEMETRY="true")
    env.pop("MLFLOW_TRACKING_URI", None)
    process = subprocess.Popen([sys.executable, "-c", "import sys; from doeflow.pipelines.console import console; "
                                "sys.exit(console())", "run", str(study), "--quiet"], cwd=workdir, env=env,
                               stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True, start_new_session=True)
    deadline = time.time() + 60
    helpers: list[int] = []
    while time.time() < deadline and not helpers and process.poll() is None:
        helpers = _tracking_processes(process.pid)
        time.sleep(0.002)
    assert helpers, "doeflow run starts its tracking process first"
    # ``delay`` after its exec the new interpreter is still starting (its site module, then
    # doeflow's modules): it has not yet ignored the signal.
    time.sleep(delay)
    _signal_the_group(process, sig, helpers)


@pytest.mark.slow
def test_a_tracking_process_that_dies_fails_the_study_in_one_line_and_keeps_its_points(workdir):
    process, state = _slow_study_with_an_open_run(workdir)
    helpers = _tracking_processes(process.pid)
    assert len(helpers) == 1
    os.kill(helpers[0], signal.SIGKILL)  # out of memory, say
    assert process.wait(timeout=120) == 1
    lines = [line for line in process.stderr.read().splitlines() if line.strip()]
    assert len(lines) == 1 and "the tracking process ended unexpectedly" in lines[0], lines
    assert json.loads(state.read_text())["status"] == "FAILED"
    kept = (state.parent / "points.jsonl").read_text().splitlines()
    assert kept and all(json.loads(line)["error"] is None for line in kept)


def test_an_interrupted_process_pool_does_not_print_cpythons_cancelled_future_race(monkeypatch):
    # gh-107219 (fixed in CPython 3.12): terminating a pool's workers makes its manager thread
    # mark its futures broken, and a future the interrupted study had cancelled raises
    # InvalidStateError there; CI saw its traceback before "doeflow: interrupted".
    import threading
    from concurrent.futures import InvalidStateError, process
    from types import SimpleNamespace

    from doeflow.runtime import quiet_cancelled_futures

    printed = []
    monkeypatch.setattr(threading, "excepthook", printed.append)
    manager = object.__new__(process._ExecutorManagerThread)  # noqa: SLF001 - the thread of that race
    race = SimpleNamespace(thread=manager, exc_value=InvalidStateError("CANCELLED: <Future state=cancelled>"))
    other_thread = SimpleNamespace(thread=threading.main_thread(), exc_value=InvalidStateError("elsewhere"))
    other_error = SimpleNamespace(thread=manager, exc_value=RuntimeError("a real failure"))
    with quiet_cancelled_futures():
        for args in (race, other_thread, other_error):
            threading.excepthook(args)
    assert printed == [other_thread, other_error]
    assert threading.excepthook == printed.append  # the hook there was, back after the block
    threading.excepthook(race)
    assert printed[-1] is race  # outside the block nothing is filtered
