"""Shared fixtures: an isolated working folder and small study files."""

from __future__ import annotations

import contextlib
import os
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]

#: A quarter-car study small enough for tests (seconds, not tens of seconds).
SMALL_STUDY = """
[study]
name = "small"
seed = 3

[simulator]
model = "quarter-car"
layout = "parallel"
t_end = 3.0
dt = 0.002

[simulator.road]
kind = "half-sine"
height = 0.05
duration = 0.09
start = 0.5

[factors]
k = { low = 18000, high = 30000 }
c = { low = 600, high = 1800 }
b = { low = 5, high = 35 }

[doe]
kind = "full-factorial"
levels = 3

[holdout]
kind = "lhs"
n = 8

[surrogates]
responses = ["rms_zs", "rms_tire_deflection", "rms_suspension_deflection"]
kinds = ["quadratic", "gp"]
use = "quadratic"

[surrogates.gp]
n_restarts_optimizer = 0

[objectives.rms_zs]
constraints = [{ response = "rms_suspension_deflection", lower = "doe-range", upper = "doe-range" }]

[objectives.rms_tire_deflection]
constraints = [{ response = "rms_suspension_deflection", upper = "doe-range" }]

[optimizer]
n_starts = 3

[optimizer.refine]
max_iter = 1

[optimizer.direct]
maxiter = 15
n_starts = 1

[alpha_sweep]
objectives = ["rms_zs", "rms_tire_deflection"]
alphas = 5
n_starts = 1

[designs.base]
layout = "base"
params = { b = 0 }

[designs.parallel]
params = { k = 24000, c = 1200, b = 20 }
"""

BRANIN_STUDY = """
[study]
name = "branin"
seed = 5

[simulator]
model = "python:tests.toy_models:branin"

[factors]
x1 = { low = -5, high = 10 }
x2 = { low = 0, high = 15 }

[doe]
kind = "lhs"
n = 40
criterion = "maximin"

[holdout]
kind = "lhs"
n = 10

[surrogates]
responses = ["branin", "distance"]
kinds = ["gp", "quadratic"]
use = "gp"

[objectives.branin]
constraints = [{ response = "distance", upper = 9.0 }]

[optimizer]
n_starts = 6
certify = true

[optimizer.refine]
max_iter = 2
tolerance = 0.0005  # of the range of branin over the DOE (~300): ~0.15

[optimizer.direct]
maxiter = 60
n_starts = 3
"""


def _process_table() -> dict[int, tuple[int, str]]:
    """pid -> (parent pid, state) of every process, from /proc."""
    table = {}
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit():
            continue
        try:
            fields = (entry / "stat").read_text().rsplit(")", 1)[1].split()
        except OSError:
            continue
        table[int(entry.name)] = (int(fields[1]), fields[0])
    return table


#: Helpers the interpreter itself keeps until it exits (not started by a test).
_INTERPRETER_HELPERS = ("multiprocessing.resource_tracker", "multiprocessing.forkserver")


def _is_helper(pid: int) -> bool:
    try:
        command = Path(f"/proc/{pid}/cmdline").read_bytes().decode(errors="replace")
    except OSError:
        return False
    return any(helper in command for helper in _INTERPRETER_HELPERS)


def descendants(pid: int, include_helpers: bool = True) -> list[int]:
    """Living (not zombie) descendants of ``pid``."""
    table = _process_table()
    children: dict[int, list[int]] = {}
    for child, (parent, _) in table.items():
        children.setdefault(parent, []).append(child)
    out, stack = [], list(children.get(pid, []))
    while stack:
        p = stack.pop()
        if table.get(p, (0, "Z"))[1] != "Z" and (include_helpers or not _is_helper(p)):
            out.append(p)
        stack.extend(children.get(p, []))
    return out


def living(pids) -> list[int]:
    """Those of ``pids`` that are still running (not exited, not zombies)."""
    table = _process_table()
    return [pid for pid in pids if table.get(pid, (0, "Z"))[1] != "Z"]


@pytest.fixture(scope="session", autouse=True)
def no_process_outlives_the_tests():
    """Every process a test starts ends with the tests (servers, workers, clusters)."""
    yield
    deadline = time.time() + 20  # processes that are already shutting down get a moment
    left = descendants(os.getpid(), include_helpers=False)
    while left and time.time() < deadline:
        time.sleep(0.5)
        left = descendants(os.getpid(), include_helpers=False)
    if left:
        described = []
        for pid in left:
            try:
                command = Path(f"/proc/{pid}/cmdline").read_bytes().replace(b"\0", b" ").decode()
                described.append(f"{pid}: {command[:120]}")
            except OSError:
                described.append(str(pid))
        for pid in left:
            try:
                os.kill(pid, 9)
            except OSError:
                pass
        pytest.fail("processes started by the tests are still running: " + "; ".join(described))


@pytest.fixture(scope="session", autouse=True)
def doeflow_cache(tmp_path_factory):
    """One cache folder for the session (the empty MLflow store template), not the user's."""
    folder = tmp_path_factory.mktemp("doeflow-cache")
    previous = os.environ.get("DOEFLOW_CACHE_DIR")
    os.environ["DOEFLOW_CACHE_DIR"] = str(folder)  # inherited by the CLI subprocesses too
    yield folder
    if previous is None:
        os.environ.pop("DOEFLOW_CACHE_DIR", None)
    else:
        os.environ["DOEFLOW_CACHE_DIR"] = previous


@pytest.fixture
def workdir(tmp_path, monkeypatch):
    """Run in a fresh folder: ./mlflow.db, ./mlartifacts and ./doeflow-out land here."""
    monkeypatch.chdir(tmp_path)
    monkeypatch.delenv("MLFLOW_TRACKING_URI", raising=False)
    monkeypatch.setenv("MLFLOW_DISABLE_TELEMETRY", "true")
    monkeypatch.setenv("PYTHONPATH", os.pathsep.join([str(ROOT), os.environ.get("PYTHONPATH", "")]))
    return tmp_path


def quarter_car_study(name: str, objective: str = "rms_zs", *, study: str = "", simulator: str = "",
                      c_low: float = 600, doe: str = 'kind = "full-factorial"\nlevels = 3',
                      surrogates: str = 'kinds = ["quadratic"]', constraints: str = "") -> str:
    """A small, quick quarter-car study over k and c (1.5 s simulated; no refinement, no direct
    optimum): ``study``/``simulator`` add lines to those tables, ``constraints`` is the
    objective's constraint list (TOML)."""
    return (f'[study]\nname = "{name}"\n{study}\n[simulator]\nmodel = "quarter-car"\nt_end = 1.5\n{simulator}\n'
            f"[factors]\nk = {{ low = 18000, high = 30000 }}\nc = {{ low = {c_low:g}, high = 1800 }}\n\n"
            f"[doe]\n{doe}\n\n[surrogates]\n{surrogates}\n\n[objectives.{objective}]\n"
            + (f"constraints = {constraints}\n" if constraints else "")
            + "\n[optimizer.refine]\nenabled = false\n\n[optimizer.direct]\nenabled = false\n")


def square_study(name: str, model: str, rest: str, simulator: str = "") -> str:
    """A study of a ``tests/toy_models`` model over x, y in [-1, 1] on a 3-level factorial;
    ``simulator`` adds lines to its ``[simulator]`` table, ``rest`` the tables after ``[doe]``."""
    return (f'[study]\nname = "{name}"\n\n[simulator]\nmodel = "python:tests.toy_models:{model}"\n{simulator}\n'
            "[factors]\nx = { low = -1, high = 1 }\ny = { low = -1, high = 1 }\n\n"
            '[doe]\nkind = "full-factorial"\nlevels = 3\n\n' + rest)


def write_study(folder: Path, text: str, name: str = "study.toml") -> Path:
    path = folder / name
    path.write_text(text)
    return path


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def run_doeflow(*args, cwd: Path, timeout: float = 600, env=None):
    environment = dict(os.environ, PYTHONPATH=str(ROOT), MLFLOW_DISABLE_TELEMETRY="true")
    environment.pop("MLFLOW_TRACKING_URI", None)  # the default store unless ``env`` names one
    environment.update(env or {})
    return subprocess.run([sys.executable, "-m", "doeflow.pipelines.cli", *args], cwd=cwd, capture_output=True, text=True,
                          timeout=timeout, env=environment)


def _interrupt_on_sigterm(signum, frame):
    raise KeyboardInterrupt(f"signal {signum}")


def pytest_configure(config):
    """A SIGTERM to the test session ends it as Ctrl-C does: the fixtures' teardowns run, so
    the servers and workers the tests started (in process groups of their own, which the
    signal does not reach) end with it instead of outliving it."""
    import signal
    import threading

    if threading.current_thread() is threading.main_thread():
        signal.signal(signal.SIGTERM, _interrupt_on_sigterm)


@pytest.fixture(scope="session")
def mlflow_server(tmp_path_factory):
    """A real ``mlflow server`` on loopback for the session."""
    folder = tmp_path_factory.mktemp("mlflow-server")
    port = free_port()
    env = dict(os.environ, MLFLOW_DISABLE_TELEMETRY="true")
    process = subprocess.Popen(
        [sys.executable, "-m", "mlflow", "server", "--host", "127.0.0.1", "--port", str(port),
         "--backend-store-uri", f"sqlite:///{folder / 'server.db'}",
         "--artifacts-destination", str(folder / "artifacts"), "--workers", "1"],
        cwd=folder, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
        start_new_session=True,  # its own process group: the server and its workers end together
    )
    url = f"http://127.0.0.1:{port}"
    import signal

    from doeflow.pipelines.ui import _healthy  # the same /health check `doeflow ui` waits on

    try:  # the group ends however the session does: a failed start, a Ctrl-C or SIGTERM included
        deadline = time.time() + 120
        while time.time() < deadline:
            if process.poll() is not None:
                raise RuntimeError("mlflow server exited early")
            if _healthy(url):
                break
            time.sleep(0.5)
        else:
            raise RuntimeError("mlflow server did not start")
        yield url
    finally:
        for sig in (signal.SIGTERM, signal.SIGKILL):
            try:
                os.killpg(process.pid, sig)
            except ProcessLookupError:
                break
            try:
                process.wait(timeout=20)
                os.killpg(process.pid, signal.SIGKILL)  # workers the leader left behind
            except (subprocess.TimeoutExpired, ProcessLookupError):
                continue
            break


@contextlib.contextmanager
def report_page(path: Path, viewport: dict | None = None):
    """A page of Debian's Chromium (driven by Playwright) on ``path``, and the console errors it logs."""
    import shutil

    from playwright.sync_api import sync_playwright  # a test extra: always installed

    chromium = shutil.which("chromium") or "/usr/bin/chromium"
    if not Path(chromium).exists():
        pytest.fail("Debian's chromium is required for browser tests (.ci/run installs it)")
    errors: list[str] = []
    with sync_playwright() as p:
        browser = p.chromium.launch(
            executable_path=chromium,
            args=["--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
                  "--disable-background-networking", "--disable-component-update", "--disable-sync"],
        )
        try:
            page = browser.new_page(**({"viewport": viewport} if viewport else {}))
            page.on("console", lambda m: errors.append(m.text) if m.type == "error" else None)
            page.on("pageerror", lambda e: errors.append(str(e)))
            page.goto(path.as_uri())
            yield page, errors
        finally:
            browser.close()


def run_study_in(folder: Path, text: str, name: str) -> tuple[Path, Path, dict]:
    """Run the study ``text`` from inside ``folder`` (its default store and output folder);
    ``(folder, output folder, results)``.  For module-scoped fixtures, which cannot use ``workdir``."""
    import json

    from doeflow.pipelines.cli import main

    cwd = os.getcwd()
    os.chdir(folder)
    try:
        assert main(["run", str(write_study(folder, text)), "--quiet"]) == 0
    finally:
        os.chdir(cwd)
    out = folder / "doeflow-out" / name
    return folder, out, json.loads((out / "results.json").read_text())
