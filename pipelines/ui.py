"""``doeflow ui``: the MLflow server on the study store, tied to this process.

The server runs in its own process group; SIGTERM, SIGINT and SIGHUP to doeflow stop the
whole group (the server and its workers), so nothing is left holding the port.  The
address is printed once ``/health`` answers.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
import urllib.request
from pathlib import Path

__all__ = ["serve", "LOOPBACK"]

LOOPBACK = ("127.0.0.1", "localhost", "::1")


def _stop_group(process: subprocess.Popen, grace: float = 10.0) -> None:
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


def _healthy(url: str) -> bool:
    try:
        with urllib.request.urlopen(url + "/health", timeout=2) as response:
            return response.status == 200
    except OSError:
        return False


def serve(uri: str, host: str, port: int, startup_timeout: float = 120.0) -> int:
    """Run the MLflow server until it exits or doeflow is told to stop; returns the exit code."""
    command = [sys.executable, "-m", "mlflow", "server", "--host", host, "--port", str(port),
               "--backend-store-uri", uri]
    if not uri.startswith(("http://", "https://")):
        command += ["--default-artifact-root", (Path.cwd() / "mlartifacts").as_uri()]
    env = dict(os.environ, MLFLOW_DISABLE_TELEMETRY="true")
    process = subprocess.Popen(command, start_new_session=True, env=env)
    stopping = []

    def stop(signum, frame):  # noqa: ARG001 - signal handler signature
        stopping.append(signum)
        _stop_group(process)

    previous = {sig: signal.signal(sig, stop) for sig in (signal.SIGTERM, signal.SIGINT, signal.SIGHUP)}
    url = f"http://{'[' + host + ']' if ':' in host else host}:{port}"
    try:
        deadline = time.monotonic() + startup_timeout
        while process.poll() is None and not stopping and time.monotonic() < deadline:
            if _healthy(url):
                print(f"MLflow UI on {url} ({uri}); Ctrl-C stops it", file=sys.stderr, flush=True)
                break
            time.sleep(0.3)
        code = process.wait()
        return 0 if stopping else code
    finally:
        _stop_group(process)
        for sig, handler in previous.items():
            signal.signal(sig, handler)
