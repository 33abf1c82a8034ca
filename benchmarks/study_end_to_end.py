"""Whole studies, cold: a fresh process, a fresh folder and a fresh MLflow store.

``--json`` prints ``{"total_s", "stages": {NAME: seconds}}`` for the flagship study.
``total_s`` is the wall time of the ``doeflow`` console script itself (``doeflow run STUDY
--quiet``), from the new process to its exit.  Stages: import (what ``doeflow run`` imports
for a study, timed in a process of its own: in the study it overlaps the tracking process's
start; MLflow, cvxpy and matplotlib are imported where they are used and counted there),
doe, simulate, fit, optimise, sweep, confirm, track, report), and the same for the
10,000-point LHS study under ``"lhs_10000"`` (quadratic surrogate; the GP on a random
subset of 600 points).  Each study runs in a new process, folder and MLflow store.
``first_on_machine_s`` is the flagship with an empty doeflow cache, as on a machine's first
study: MLflow migrates its new store (``first_on_machine_track_s``) and doeflow keeps an
empty copy that ``total_s`` and every later new store start from.
``baseline_s`` is a fixed pure-Python job on one core in a process of its own, timed
before, between and after the studies (the median): ``total_vs_baseline`` is
``total_s / baseline_s``, the flagship's time in units of this machine's speed at the time,
which compares runs on machines (or moments) of different speed.
``cpu_s`` is the CPU time (user + system) of the ``doeflow`` process and of every process
it started (its tracking process, figure server and workers), and ``busy_cores`` is
``cpu_s / total_s``: at 2 on 2 cores, only less work, not more overlap, shortens the study.
Targets: flagship <= 5 s, 10,000 points <= 60 s on 2 cores.

Usage: ``python benchmarks/study_end_to_end.py --json [--skip-large]``.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import subprocess
import sys
import tempfile
import time
import tomllib
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]

_CHILD = r"""
import json, sys, time, tomllib
from pathlib import Path
t0 = time.perf_counter()
import doeflow.pipelines.config, doeflow.pipelines.study  # what `doeflow run` imports
imported = time.perf_counter() - t0
print(json.dumps({"import": imported}))
"""

# Exactly the console script: `doeflow run` starts its tracking process before it imports
# the study's modules (the two then load at once).
_STUDY = r"""
import sys
from doeflow.pipelines.console import console
sys.argv = ["doeflow", "run", sys.argv[1], "--quiet"]
code = console()
sys.stdout.flush()
raise SystemExit(code)
"""


# The machine's speed at the time: interpreter work (calls, dicts, integer arithmetic), like
# most of a cheap study's (imports, matplotlib's artists, SciPy's wrappers), on one core.
_BASELINE = r"""
import time
start = time.perf_counter()
table = {}
for i in range(1_500_000):
    table[i % 1024] = table.get(i % 1024, 0) + (i * i) % 7
print(time.perf_counter() - start)
"""


def baseline() -> float:
    done = subprocess.run([sys.executable, "-c", _BASELINE], capture_output=True, text=True, check=True)
    return float(done.stdout.strip())


def _children_cpu() -> float:
    """User + system CPU seconds of this process's ended (and waited-for) descendants."""
    usage = resource.getrusage(resource.RUSAGE_CHILDREN)
    return usage.ru_utime + usage.ru_stime


def run_cold(study: Path, cache: str) -> dict:
    with tempfile.TemporaryDirectory(prefix="doeflow-bench-") as folder:
        env = dict(os.environ, MLFLOW_DISABLE_TELEMETRY="true", DOEFLOW_CACHE_DIR=cache)
        env.pop("MLFLOW_TRACKING_URI", None)
        used = _children_cpu()
        start = time.perf_counter()
        done = subprocess.run([sys.executable, "-c", _STUDY, str(study)], cwd=folder, env=env,
                              capture_output=True, text=True, check=False)
        total = time.perf_counter() - start
        # Every process of the study's tree is waited for by its parent, so its CPU is here.
        cpu = _children_cpu() - used
        if done.returncode != 0:
            raise SystemExit(f"study {study.name} failed:\n{done.stderr}")
        name = tomllib.loads(study.read_text())["study"]["name"]
        results = json.loads((Path(folder) / "doeflow-out" / name / "results.json").read_text())
        # The imports on their own, in a process of their own (the study's overlap its tracking process's).
        imports = subprocess.run([sys.executable, "-c", _CHILD], cwd=folder, env=env,
                                 capture_output=True, text=True, check=True)
    timings = {**json.loads(imports.stdout.strip().splitlines()[-1]), **results["timings"]}
    order = ["import", "doe", "simulate", "fit", "optimise", "sweep", "confirm", "track", "report"]
    stages = {name: round(timings.get(name, 0.0), 3) for name in order}
    return {"total_s": round(total, 2), "stages": stages, "doe_points": results["doe"]["n"],
            "cpu_s": round(cpu, 2), "busy_cores": round(cpu / total, 2)}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--json", action="store_true")
    parser.add_argument("--skip-large", action="store_true", help="only the flagship study")
    args = parser.parse_args()
    flagship_file = ROOT / "studies" / "quarter_car_inerter.toml"
    with tempfile.TemporaryDirectory(prefix="doeflow-bench-cache-") as cache:
        # The first study on a machine migrates a new MLflow store and keeps an empty copy in
        # doeflow's cache; every later new store (another folder, another study) is that copy.
        speed = [baseline()]
        first = run_cold(flagship_file, cache)
        speed.append(baseline())
        flagship = run_cold(flagship_file, cache)
        speed.append(baseline())
        large = None if args.skip_large else run_cold(ROOT / "studies" / "quarter_car_lhs_10000.toml", cache)
    baseline_s = sorted(speed)[1]
    result = {"total_s": flagship["total_s"], "stages": flagship["stages"],
              "first_on_machine_s": first["total_s"], "first_on_machine_track_s": first["stages"]["track"],
              "baseline_s": round(baseline_s, 3), "total_vs_baseline": round(flagship["total_s"] / baseline_s, 2),
              "cpu_s": flagship["cpu_s"], "busy_cores": flagship["busy_cores"]}
    if large is not None:
        result["lhs_10000"] = {**large, "gp": "fitted on a random subset of 600 points (surrogates.gp.max_points)"}
    if args.json:
        print(json.dumps(result))
    else:
        print(json.dumps(result, indent=2))


if __name__ == "__main__":
    main()
