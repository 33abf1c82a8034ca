"""Batched exact simulation against a per-design ``scipy.signal.lsim`` loop.

Both paths compute every quarter-car metric (time RMS and peaks, H2 indices) for the same
designs, timed in the same run so the ratio is meaningful on a noisy machine.
``random_road_peak_rss_mb`` and ``random_road_designs_per_s``: 2,048 designs (one batch of
``simulate_many``) on a 20 s ISO 8608 road sampled at 500 Hz, which moves over the whole
window, in a fresh process.
``weighted_cost_ratio`` is the time for every metric plus the ISO 2631-1 weighted ones
(``weighted_metrics``, computed only on request) over the time for every metric, on the
same designs.

``--designs N`` also times the pipeline's simulation service (point store, chunks, the
executor; what the ``simulate`` stage runs) against the bare kernel on the same N designs,
each in a fresh process so that each one's peak memory is its own:
``kernel_designs_per_s``, ``service_designs_per_s``, ``service_ratio`` (service over kernel)
and ``service_peak_rss_mb`` / ``kernel_peak_rss_mb``.  Targets at N = 1e6: ratio >= 0.67,
service peak <= 1 GB.  The lsim baseline always uses ``--lsim-designs`` (default 1000).

Usage: ``python benchmarks/simulate_batch.py --json [--designs 1000000] [--lsim-designs 1000]``.
"""

from __future__ import annotations

import argparse
import json
import math
import subprocess
import sys
import time

import numpy as np
import pandas as pd
from scipy import linalg, signal

from doeflow.simulators import QuarterCar


def lsim_metrics(car: QuarterCar, row: dict, t: np.ndarray, u: np.ndarray) -> dict[str, float]:
    """Every metric of one design the straightforward way: lsim + Lyapunov."""
    A, B, C, D, names = car.state_space(row)
    _, y, _ = signal.lsim((A, B, C, D), u, t)
    out = {}
    for metric, channel in car.rms_metrics.items():
        out[metric] = math.sqrt(np.mean(y[:, names.index(channel)] ** 2))
    for metric, channel in car.peak_metrics.items():
        out[metric] = float(np.max(np.abs(y[:, names.index(channel)])))
    Bw = np.linalg.solve(A, B)
    P = linalg.solve_continuous_lyapunov(A, -Bw @ Bw.T)
    scale = 2 * math.pi * math.sqrt(car.kappa * car.speed)
    for metric, channel in car.h2_metrics.items():
        c = C[names.index(channel)]
        out[metric] = scale * math.sqrt(c @ P @ c)
    return out


_CHILD = r"""
import json, resource, sys, tempfile, time
from pathlib import Path
import numpy as np, pandas as pd
from doeflow.simulators import QuarterCar
mode, n, seed = sys.argv[1], int(sys.argv[2]), int(sys.argv[3])
rng = np.random.default_rng(seed)
table = pd.DataFrame({"k": rng.uniform(18000, 30000, n), "c": rng.uniform(600, 1800, n),
                      "b": rng.uniform(5, 35, n), "kt": rng.uniform(50000, 90000, n)})
car = QuarterCar(layout="parallel", t_end=5.0, dt=0.001)
if mode == "random-road":  # a road that moves over the whole window: 20 s of ISO 8608 class C at 500 Hz
    car = QuarterCar(layout="parallel", t_end=20.0, dt=0.002,
                     road={"kind": "iso8608", "class": "C", "speed": 25.0, "seed": 3})
car.simulate_many(table.iloc[:8])
start = time.perf_counter()
if mode in ("kernel", "random-road"):
    for i in range(0, n, 65536):
        car.simulate_many(table.iloc[i:i + 65536])
else:
    from doeflow.pipelines.executors import make_executor
    from doeflow.pipelines.simulation import SimulationService
    from doeflow.pipelines.stages.base import variant_of
    from doeflow.pipelines.store import PointStore
    with tempfile.TemporaryDirectory() as folder, make_executor("serial") as executor:
        service = SimulationService(PointStore(Path(folder) / "points.jsonl"), executor)
        variant = variant_of(car, {"layout": "parallel", "t_end": 5.0, "dt": 0.001})
        metrics, errors = service.run_table(variant, table, {"ms": 63.0, "mu": 12.0}, "benchmark")
        assert len(metrics) == n and not any(errors)
seconds = time.perf_counter() - start
peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024  # KiB -> MiB on Linux
print(json.dumps({"seconds": seconds, "peak_rss_mb": peak}))
"""


def _child(mode: str, n: int, seed: int) -> dict:
    out = subprocess.run([sys.executable, "-c", _CHILD, mode, str(n), str(seed)], check=True,
                         capture_output=True, text=True)
    return json.loads(out.stdout.strip().splitlines()[-1])


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--json", action="store_true", help="print one JSON object")
    parser.add_argument("--designs", type=int, default=None, help="also time the service on N designs")
    parser.add_argument("--lsim-designs", type=int, default=1000)
    parser.add_argument("--h2-designs", type=int, default=20000)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    for flag, value in (("--designs", args.designs), ("--lsim-designs", args.lsim_designs),
                        ("--h2-designs", args.h2_designs)):
        if value is not None and value < 1:
            parser.error(f"{flag}: must be >= 1, got {value}")

    rng = np.random.default_rng(args.seed)
    n = args.lsim_designs
    # Table 6-1 bounds of the flagship study.
    table = pd.DataFrame({
        "k": rng.uniform(18000, 30000, n), "c": rng.uniform(600, 1800, n),
        "b": rng.uniform(5, 35, n), "kt": rng.uniform(50000, 90000, n),
    })
    car = QuarterCar(layout="parallel", t_end=5.0, dt=0.001)
    car.simulate_many(table.iloc[:8])  # warm caches (road samples, imports)

    t = car.grid.times
    u = car.road_profile()["road"]
    start = time.perf_counter()
    reference = pd.DataFrame([lsim_metrics(car, row, t, u) for row in table.to_dict("records")])
    lsim_s = time.perf_counter() - start

    batched_runs = []
    for _ in range(5):
        start = time.perf_counter()
        batched = car.simulate_many(table)
        batched_runs.append(time.perf_counter() - start)
    batched_s = min(batched_runs)

    columns = list(reference.columns)
    rel = np.abs(batched[columns].to_numpy() - reference.to_numpy()) / np.abs(reference.to_numpy())
    max_rel_error = float(np.max(rel))

    big = pd.DataFrame({
        "k": rng.uniform(18000, 30000, args.h2_designs), "c": rng.uniform(600, 1800, args.h2_designs),
        "b": rng.uniform(5, 35, args.h2_designs), "kt": rng.uniform(50000, 90000, args.h2_designs),
    })
    h2_runs = []
    for _ in range(3):
        start = time.perf_counter()
        car.simulate_many(big, metrics=list(car.h2_metrics))
        h2_runs.append(time.perf_counter() - start)
    h2_rate = args.h2_designs / min(h2_runs)

    # The ISO 2631-1 weighted accelerations, computed only on request: what asking for them
    # costs on top of every other metric (each adds the filter's eight states to the model).
    weighted = list(car.weighted_metrics)
    plain_runs, weighted_runs = [], []
    for _ in range(3):
        start = time.perf_counter()
        car.simulate_many(table)
        plain_runs.append(time.perf_counter() - start)
        start = time.perf_counter()
        car.simulate_many(table, metrics=list(car.metric_names) + weighted)
        weighted_runs.append(time.perf_counter() - start)

    result = {
        "designs": n,
        "lsim_s": round(lsim_s, 4),
        "batched_s": round(batched_s, 5),
        "speedup_vs_lsim": round(lsim_s / batched_s, 1),
        "max_rel_error": max_rel_error,
        "h2_designs_per_s": round(h2_rate),
        "weighted_metrics": weighted,
        "weighted_cost_ratio": round(min(weighted_runs) / min(plain_runs), 2),
    }
    if args.designs:
        kernel = _child("kernel", args.designs, args.seed)
        service = _child("service", args.designs, args.seed)
        result.update({
            "service_designs": args.designs,
            "kernel_designs_per_s": round(args.designs / kernel["seconds"]),
            "service_designs_per_s": round(args.designs / service["seconds"]),
            "service_ratio": round(kernel["seconds"] / service["seconds"], 3),
            "kernel_peak_rss_mb": round(kernel["peak_rss_mb"]),
            "service_peak_rss_mb": round(service["peak_rss_mb"]),
        })
    # One kernel batch of 2,048 designs on a road that moves over all 10,001 samples.
    road = _child("random-road", 2048, args.seed)
    result.update({"random_road_designs_per_s": round(2048 / road["seconds"]),
                   "random_road_peak_rss_mb": round(road["peak_rss_mb"])})
    if args.json:
        print(json.dumps(result))
    else:
        for key, value in result.items():
            print(f"{key:>18}: {value}")


if __name__ == "__main__":
    main()
