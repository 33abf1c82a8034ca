"""Scale-out on an expensive simulator: the mechanism quarter car over an L27 DOE, serial
against a Dask cluster of two workers, timed in the same run.

Each point is one task (as the pipeline sends points of a simulator without a batched
kernel), through the same :func:`~doeflow.pipelines.executors.simulate_chunk` the pipeline
uses.  The cluster is started before the clock runs (its start-up, paid once per study, is
printed as ``dask_startup_s``); the results of both must agree to 1e-12.

``--json`` prints ``{"points", "workers", "serial_s", "dask_s", "speedup", "dask_startup_s",
"max_rel_difference", "seconds_per_point", "process_s", "process_speedup", "confirm_designs",
"confirm_serial_s", "confirm_process_s", "confirm_speedup"}`` (a local process pool of the
same size, for what the machine itself allows).  Target: ``speedup`` >= 1.7 on 2 cores; 27
points on 2 workers cannot exceed 27/14 = 1.93.

``confirm_*`` time a whole study's ``confirm`` stage on the same model (a 3 x 3 factorial over
k and c, three compared designs and the optimum: each simulated, then traced for the
report), serial and on the process pool: the compared designs go in one request and the
traces to the workers, so the stage scales with the workers too.

Usage: ``python benchmarks/executors.py --json [--t-end 5.0]``.
"""

from __future__ import annotations

import argparse
import json
import os
import time

os.environ.setdefault("MLFLOW_DISABLE_TELEMETRY", "true")


STUDY = """
[study]
name = "confirm"
seed = 1

[simulator]
model = "quarter-car-mechanism"
t_end = {t_end}

[factors]
k = {{ low = 18000, high = 30000 }}
c = {{ low = 600, high = 1800 }}

[doe]
kind = "full-factorial"
levels = 3

[surrogates]
kinds = ["quadratic"]

[objectives.rms_zs]

[designs.stiff]
params = {{ k = 30000, c = 1800 }}

[designs.soft]
params = {{ k = 18000, c = 600 }}

[designs.mid]
params = {{ k = 24000, c = 1200 }}

[optimizer.refine]
enabled = false

[optimizer.direct]
enabled = false
"""


def confirm_stage(t_end: float, executor: str, workers: int) -> tuple[float, int]:
    """(the ``confirm`` stage's seconds, its designs) of :data:`STUDY` run on ``executor``."""
    import contextlib
    import io
    import tempfile
    from pathlib import Path

    from doeflow.pipelines.cli import main as doeflow

    with tempfile.TemporaryDirectory() as folder:
        study = Path(folder) / "study.toml"
        study.write_text(STUDY.format(t_end=t_end))
        here = os.getcwd()
        os.chdir(folder)
        try:
            with contextlib.redirect_stdout(io.StringIO()):
                code = doeflow(["run", str(study), "--quiet", "--no-report", "--executor", executor,
                                *(["--workers", str(workers)] if executor != "serial" else [])])
            if code != 0:
                raise SystemExit(f"the {executor} study failed (exit {code})")
            results = json.loads((Path(folder) / "doeflow-out" / "confirm" / "results.json").read_text())
        finally:
            os.chdir(here)
    return results["timings"]["confirm"], len(results["designs"])


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--json", action="store_true", help="print one JSON object")
    parser.add_argument("--t-end", type=float, default=5.0, help="simulated seconds per point (default 5)")
    parser.add_argument("--workers", type=int, default=2)
    args = parser.parse_args()
    if not 0 < args.t_end < float("inf"):
        parser.error(f"--t-end: must be finite and > 0, got {args.t_end}")
    if args.workers < 1:
        parser.error(f"--workers: must be >= 1, got {args.workers}")

    import numpy as np

    from doeflow.doe import DesignSpace, make_design
    from doeflow.doe.models import PolynomialModel
    from doeflow.doe.space import Factor
    from doeflow.pipelines.executors import make_executor, simulate_chunk, simulator_spec
    from doeflow.simulators import QuarterCarMechanism

    space = DesignSpace((Factor("k", 18000, 30000), Factor("c", 600, 1800), Factor("J", 2e-5, 1.2e-4),
                         Factor("kt", 50000, 90000)))
    design = make_design(space, "L27", model=PolynomialModel("linear", 4))
    settings = {"t_end": args.t_end, "dt": 0.001}
    QuarterCarMechanism(**settings)  # fails here, not in a worker, on bad settings
    spec = simulator_spec("quarter-car-mechanism", settings)
    tasks = [(spec, [row], None) for row in design.points.to_dict("records")]

    def run(name: str, executor) -> tuple[float, list]:
        start = time.perf_counter()
        results = [None] * len(tasks)
        for index, result in executor.map(simulate_chunk, tasks):
            results[index] = result
        return time.perf_counter() - start, results

    with make_executor("serial") as serial:
        serial_s, serial_results = run("serial", serial)
    with make_executor("dask", workers=args.workers) as dask:
        start = time.perf_counter()
        dask._ensure()  # the cluster: started once per study, before any point
        startup = time.perf_counter() - start
        dask_s, dask_results = run("dask", dask)

    with make_executor("process", workers=args.workers) as pool:
        list(pool.map(simulate_chunk, tasks[: args.workers]))  # start the pool's processes
        process_s, _ = run("process", pool)

    worst = 0.0
    for a, b in zip(serial_results, dask_results):
        if a.errors[0] or b.errors[0]:
            raise SystemExit(f"a point failed: {a.errors[0] or b.errors[0]}")
        for name, value in a.metrics(0).items():
            worst = max(worst, abs(value - b.metrics(0)[name]) / max(abs(value), 1e-300))
    out = {"points": len(tasks), "workers": args.workers, "serial_s": round(serial_s, 3), "dask_s": round(dask_s, 3),
           "speedup": round(serial_s / dask_s, 3), "dask_startup_s": round(startup, 3),
           "max_rel_difference": worst, "seconds_per_point": round(serial_s / len(tasks), 3),
           "process_s": round(process_s, 3), "process_speedup": round(serial_s / process_s, 3)}
    confirm_serial, n_designs = confirm_stage(args.t_end, "serial", 1)
    confirm_process, _ = confirm_stage(args.t_end, "process", args.workers)
    out.update(confirm_designs=n_designs, confirm_serial_s=round(confirm_serial, 3),
               confirm_process_s=round(confirm_process, 3), confirm_speedup=round(confirm_serial / confirm_process, 3))
    if worst > 1e-12:
        raise SystemExit(f"dask and serial differ by {worst:.3g} (relative): {json.dumps(out)}")
    print(json.dumps(out) if args.json else "\n".join(f"{k}: {v}" for k, v in out.items()))
    return 0 if np.isfinite(out["speedup"]) else 1


if __name__ == "__main__":
    raise SystemExit(main())
