"""``doeflow ui``: the MLflow server on the study store, tied to this process.

The server runs in its own process group; SIGTERM, SIGINT and SIGHUP to doeflow stop the
whole group (the server and its workers), so nothing is left holding the port.  The
address is printed once ``/health`` answers, with the runs page of each recent study: in
a new browser MLflow 3 opens experiments in its GenAI view (an overview asking for traces),
whatever kind the experiment has, while a study's ``/runs`` page is its table of runs.

A dashboard for one person needs neither MLflow's four request workers nor its job runner
(eight more processes, for GenAI scorer jobs that a design study never submits): on two
cores they made the dashboard answer after about 20 s instead of about 8.  So the server
runs one worker by default (``doeflow ui --workers N``), and without the job runner unless
``MLFLOW_SERVER_ENABLE_JOB_EXECUTION`` says otherwise.
"""

from __future__ import annotations

import errno
import json
import os
import signal
import socket
import subprocess
import sys
import time
import urllib.parse
import urllib.request
from pathlib import Path

__all__ = ["serve", "study_pages", "port_taken", "LOOPBACK", "LISTED_STUDIES"]

LOOPBACK = ("127.0.0.1", "localhost", "::1")


#: Seconds the server has to stop after SIGTERM before its process group is killed.
STOP_GRACE = 10.0


def _stop_group(process: subprocess.Popen, grace: float = STOP_GRACE) -> None:
    """SIGTERM the server's process group, then SIGKILL whatever is left after ``grace`` s."""
    for sig in (signal.SIGTERM, signal.SIGKILL):
        try:
            os.killpg(process.pid, sig)
        except (ProcessLookupError, PermissionError):
            return
        try:
            process.wait(timeout=grace)
        except subprocess.TimeoutExpired:
            continue
        # The leader has exited; its workers may not have: one more signal to the group.
        try:
            os.killpg(process.pid, sig)
        except (ProcessLookupError, PermissionError):
            pass
        return


def port_taken(host: str, port: int) -> bool:
    """Whether another program listens on ``host:port`` (the server would fail to bind, after
    seconds of start-up, with the reason among its log lines)."""
    family = socket.AF_INET6 if ":" in host else socket.AF_INET
    with socket.socket(family, socket.SOCK_STREAM) as probe:
        # As the server binds: a port whose old connections linger (TIME_WAIT) is free.
        probe.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            probe.bind((host, port))
        except OSError as exc:
            return exc.errno == errno.EADDRINUSE
    return False


def _healthy(url: str) -> bool:
    try:
        with urllib.request.urlopen(url + "/health", timeout=2) as response:
            return response.status == 200
    except OSError:
        return False


#: How many studies' runs pages ``doeflow ui`` lists (the most recently updated).
LISTED_STUDIES = 10


def study_pages(url: str, limit: int = LISTED_STUDIES) -> tuple[list[tuple[str, str]], bool]:
    """``([(study, runs page URL)], more)``: the studies (model-development experiments) in the
    server's store, most recently updated first, and whether there are more than ``limit``.

    Empty on any failure: the list is a convenience beside a dashboard that works without it.
    """
    query = urllib.parse.urlencode({"max_results": limit, "order_by": "last_update_time DESC",
                                    "filter": "tags.`mlflow.experimentKind` = 'custom_model_development'"})
    try:
        with urllib.request.urlopen(f"{url}/api/2.0/mlflow/experiments/search?{query}", timeout=10) as response:
            found = json.load(response)
        pages = [(str(e["name"]), f"{url}/#/experiments/{e['experiment_id']}/runs") for e in found.get("experiments", [])]
    except (OSError, ValueError, KeyError, TypeError):
        return [], False
    return pages, bool(found.get("next_page_token"))


def serve(uri: str, host: str, port: int, startup_timeout: float = 120.0, workers: int = 1) -> int:
    """Run the MLflow server until it exits or doeflow is told to stop; returns the exit code."""
    command = [sys.executable, "-m", "mlflow", "server", "--host", host, "--port", str(port),
               "--backend-store-uri", uri, "--workers", str(workers)]
    if not uri.startswith(("http://", "https://")):
        command += ["--default-artifact-root", (Path.cwd() / "mlartifacts").as_uri()]
    env = dict(os.environ, MLFLOW_DISABLE_TELEMETRY="true")
    env.setdefault("MLFLOW_SERVER_ENABLE_JOB_EXECUTION", "false")
    process = subprocess.Popen(command, start_new_session=True, env=env)
    stopping: list[float] = []

    def stop(signum, frame):  # noqa: ARG001 - signal handler signature
        # Only signal here: the main thread may be inside process.wait(), holding the lock a
        # wait in the handler would spin on until its timeout (20 s before doeflow ended).
        if not stopping:
            stopping.append(time.monotonic())
        try:
            os.killpg(process.pid, signal.SIGTERM)
        except (ProcessLookupError, PermissionError):
            pass

    previous = {sig: signal.signal(sig, stop) for sig in (signal.SIGTERM, signal.SIGINT, signal.SIGHUP)}
    url = f"http://{'[' + host + ']' if ':' in host else host}:{port}"
    try:
        deadline = time.monotonic() + startup_timeout
        while process.poll() is None and not stopping and time.monotonic() < deadline:
            if _healthy(url):
                pages, more = study_pages(url)
                lines = [f"MLflow UI on {url} ({uri}); Ctrl-C stops it"]
                if pages:
                    width = max(len(name) for name, _ in pages)
                    lines.append("runs of each study:" if not more else
                                 f"runs of the {len(pages)} studies updated last (the others: Experiments):")
                    lines += [f"  {name:<{width}}  {page}" for name, page in pages]
                print("\n".join(lines), file=sys.stderr, flush=True)
                break
            time.sleep(0.3)
        while True:
            try:
                code = process.wait(timeout=0.25)
                break
            except subprocess.TimeoutExpired:
                if stopping and time.monotonic() - stopping[0] > STOP_GRACE:
                    try:
                        os.killpg(process.pid, signal.SIGKILL)
                    except (ProcessLookupError, PermissionError):
                        pass
        return 0 if stopping else code
    finally:
        _stop_group(process)
        for sig, handler in previous.items():
            signal.signal(sig, handler)
