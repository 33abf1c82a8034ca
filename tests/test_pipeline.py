"""The study pipeline end to end: results, MLflow, executors, resume, faults, bad input."""

from __future__ import annotations

import io
import itertools
import json
import math
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
from mlflow.tracking import MlflowClient

from doeflow.pipelines.cli import main
from tests.conftest import BRANIN_STUDY, ROOT, SMALL_STUDY, free_port, quarter_car_study, run_doeflow, write_study

FLAGSHIP = ROOT / "studies" / "quarter_car_inerter.toml"
PINNED_RESULTS = {"study", "mlflow", "simulator", "factors", "doe", "surrogates", "designs", "alpha_sweep"}


def read_results(folder: Path) -> dict:
    return json.loads((folder / "results.json").read_text())


def sqlite_client(folder: Path) -> MlflowClient:
    return MlflowClient(tracking_uri=f"sqlite:///{folder / 'mlflow.db'}")


def artifact_paths(client: MlflowClient, run_id: str, path: str | None = None) -> set[str]:
    out = set()
    for item in client.list_artifacts(run_id, path):
        if item.is_dir:
            out |= artifact_paths(client, run_id, item.path)
        else:
            out.add(item.path)
    return out


# ---------------------------------------------------------------------------- flagship


@pytest.mark.slow
def test_flagship_study_end_to_end_into_sqlite(workdir, capsys):
    assert main(["run", str(FLAGSHIP)]) == 0
    out = capsys.readouterr().out
    folder = workdir / "doeflow-out" / "quarter_car_inerter"
    results = read_results(folder)
    assert PINNED_RESULTS <= set(results)
    assert set(results["mlflow"]) == {"tracking_uri", "experiment_id", "run_id"}
    run_id = results["mlflow"]["run_id"]
    assert f"MLflow run {run_id}" in out and "report: " in out
    # The summary's table beside the published numbers keeps its columns whatever the labels' lengths.
    from doeflow.pipelines.summary import summarize
    from doeflow.results import StudyResults

    longer = dict(results, references=[dict(results["references"][0], label="a label longer than the others " * 2),
                                       *results["references"][1:]])
    for text in (out, summarize(StudyResults.from_dict(longer), "x", folder, None)):
        table = text.split("beside the published numbers:\n", 1)[1].splitlines()
        rows = [line for line in table if "Table " in line]
        assert len(rows) == len(results["references"]) and len({line.index("Table ") for line in rows}) == 1, table
        assert len({len(line) for line in rows}) == 1, table  # the numbers end in one column

    # DOE: L27 on the columns the interaction form needs.
    assert results["doe"]["kind"] == "L27" and results["doe"]["n"] == 27
    assert results["doe"]["columns"] == [1, 2, 5, 9]
    design = pd.read_csv(folder / "design.csv")
    assert len(design) == 27 and {"k", "c", "b", "kt", "rms_zs", "rms_tire_deflection"} <= set(design.columns)
    assert sorted(design["b"].unique()) == [5.0, 20.0, 35.0]
    # The alias matrix of the left-out k*kt, from NumPy's least squares on the runs (coded).
    coded = 2 * (design[["k", "c", "b", "kt"]] - [18000, 600, 5, 50000]) / [12000, 1200, 30, 40000] - 1
    k, c, b, kt = coded.to_numpy().T
    terms = {"1": 1 + 0 * k, "k": k, "c": c, "b": b, "kt": kt, "k^2": k**2, "c^2": c**2, "b^2": b**2, "kt^2": kt**2}
    for (x, xn), (y, yn) in itertools.combinations(((k, "k"), (c, "c"), (b, "b")), 2):
        terms |= {f"{xn}*{yn}": x * y, f"{xn}*{yn}^2": x * y**2, f"{xn}^2*{yn}": x**2 * y, f"{xn}^2*{yn}^2": x**2 * y**2}
    alias = np.linalg.lstsq(np.column_stack(list(terms.values())), k * kt, rcond=None)[0]
    expected = {name: a for name, a in zip(terms, alias) if abs(a) >= 0.1}
    reported = results["doe"]["diagnostics"]["aliases"]["k*kt"]
    assert set(reported) == set(expected) and all(abs(reported[n] - expected[n]) < 1e-4 for n in expected)
    assert "c*b^2" in reported and 'id="alias-table"' in (folder / "report.html").read_text()

    # Surrogates for every response and kind, with the pinned diagnostics keys.
    for response in ("rms_zs", "rms_tire_deflection", "rms_suspension_deflection"):
        for kind in ("quadratic", "gp"):
            d = results["surrogates"][response][kind]
            assert {"r2", "q2_loo", "rmse_holdout"} <= set(d)
            assert d["r2"] > 0.95
        assert results["surrogates"][response]["quadratic"]["form"] == "interaction"
        assert results["surrogates"][response]["quadratic"]["n_terms"] == 21

    # Sparse fits: fewer terms than the 21 of the full form, with their hold-out error.
    for response in ("rms_zs", "rms_tire_deflection", "rms_suspension_deflection"):
        fit = results["sparse"][response]
        assert fit["n_terms_full"] == 21 and 1 < fit["n_terms"] <= 21
        assert fit["rmse_holdout"] is not None and fit["rmse_holdout"] < 3 * fit["full_rmse_holdout"]

    designs = results["designs"]
    assert {"base", "parallel", "optimal-rms_zs", "optimal-rms_tire_deflection",
            "direct-rms_zs", "direct-rms_tire_deflection"} <= set(designs)
    for name in ("optimal-rms_zs", "optimal-rms_tire_deflection"):
        d = designs[name]
        assert set(d["params"]) >= {"ms", "mu", "k", "c", "b", "kt"}
        assert d["optimizer"]["success"], d["optimizer"]["message"]
        assert d["optimizer"]["kkt_residual"] < 1e-4
        # metrics come from the confirmation simulation, predicted from the surrogate
        error = abs(d["predicted"][name[8:]] - d["metrics"][name[8:]]) / d["metrics"][name[8:]]
        assert error <= 0.01 + 1e-9
        # the stroke constraint: within the range the L27 runs saw
        lo, hi = results["doe_range"]["rms_suspension_deflection"]
        assert lo * (1 - 0.01) <= d["metrics"]["rms_suspension_deflection"] <= hi * (1 + 0.01)
    # The parallel inerter beats the base on ride (docs/flagship.md: about +10.6 %), the
    # optimum beats the parallel layout; the direct optimum is at least as good.
    base = designs["base"]["metrics"]["rms_zs"]
    assert designs["parallel"]["improvement_vs_base"]["rms_zs"] == pytest.approx(10.6, abs=1.5)
    assert designs["optimal-rms_zs"]["metrics"]["rms_zs"] < designs["parallel"]["metrics"]["rms_zs"] < base
    assert designs["direct-rms_zs"]["metrics"]["rms_zs"] <= designs["optimal-rms_zs"]["metrics"]["rms_zs"] * (1 + 1e-3)
    # The source's own optima simulated by doeflow land near its published improvements.
    refs = {(r["design"], r["metric"]): r for r in results["references"]}
    assert refs[("source-optimum-zs", "rms_zs")]["doeflow"] == pytest.approx(18.00, abs=1.5)
    assert refs[("source-optimum-mix", "rms_zs")]["doeflow"] == pytest.approx(7.84, abs=1.5)
    assert refs[("source-optimum-mix", "rms_tire_deflection")]["doeflow"] == pytest.approx(11.94, abs=1.5)

    sweep = results["alpha_sweep"]
    assert [p["alpha"] for p in sweep] == pytest.approx(np.linspace(0, 1, 11))
    for p in sweep:
        assert {"alpha", "params", "metrics", "predicted"} <= set(p)
        assert p["metrics"] is not None and "rms_zs" in p["predicted"]
    assert (folder / "report.html").exists()
    # The report: at least 8 figures, each a non-empty image in a <figure> with a caption.
    import re

    html = (folder / "report.html").read_text()
    figures = re.findall(r"<figure><img src=\"data:image/png;base64,([A-Za-z0-9+/=]+)\"[^>]*><figcaption>([^<]+)"
                         r"</figcaption></figure>", html)
    assert len(figures) >= 8 and all(len(data) > 1000 and caption.strip() for data, caption in figures)
    assert html.count("<figure>") == len(figures)
    # Units in the comparison table's headers, and the baseline first.
    header = re.search(r'<table id="design-table">\s*<thead>(.*?)</thead>', html, re.S).group(1)
    assert "<th>k [N/m]</th>" in header and "<th>b [kg]</th>" in header and "<th>rms_zs [m]</th>" in header
    assert list(designs)[0] == "base"
    # Confirmed sweep points: none dominated by a confirmed optimum beyond the tolerance.
    tol = 0.01
    scales = {r: results["surrogates"][r]["quadratic"]["fitted"] for r in ("rms_zs", "rms_tire_deflection")}
    margin = {r: tol * (max(v["simulated"]) - min(v["simulated"])) for r, v in scales.items()}
    for name in ("optimal-rms_zs", "optimal-rms_tire_deflection"):
        o = designs[name]["metrics"]
        for p in sweep:
            m = p["metrics"]
            dominated = all(o[r] <= m[r] + margin[r] for r in margin) and any(o[r] < m[r] - 2 * margin[r] for r in margin)
            assert not dominated or p["dominated"], (name, p["alpha"])

    # Read everything back from the store.
    client = sqlite_client(workdir)
    experiment = client.get_experiment_by_name("quarter_car_inerter")
    assert experiment.artifact_location.startswith("file://") and experiment.artifact_location.endswith("mlartifacts")
    run = client.get_run(run_id)
    assert run.info.status == "FINISHED"
    params = run.data.params
    assert params["factor.k.low"] == "18000.0" and params["factor.kt.high"] == "90000.0"
    assert params["doe.kind"] == "L27" and params["doe.columns"] == "[1, 2, 5, 9]"
    assert params["study.seed"] == "1" and params["simulator.road.kind"] == "half-sine"
    # What the study chose, to compare runs by: senses, bounds as numbers, the routes' settings.
    (stroke,) = results["objectives"]["rms_zs"]["constraints"]
    assert params["objective.rms_zs.sense"] == "min"
    assert params["objective.rms_zs.constraint.0"] == (
        f"{stroke['lower']:.10g} <= rms_suspension_deflection <= {stroke['upper']:.10g}")
    assert float(params["objective.rms_zs.constraint.0"].split()[0]) == pytest.approx(
        design["rms_suspension_deflection"].min(), rel=1e-9)  # "doe-range": the L27 runs' least value
    assert params["alpha_sweep.method"] == "weighted" and params["alpha_sweep.alphas"].count(",") == 10
    assert params["optimizer.direct.enabled"] == "True" and params["optimizer.adaptive.enabled"] == "False"
    assert params["surrogates.gp.kernel"] == "matern"
    assert "doeflow.version" in run.data.tags and "version.mlflow" in run.data.tags
    metrics = run.data.metrics
    assert metrics["surrogate.rms_zs.quadratic.r2"] == pytest.approx(results["surrogates"]["rms_zs"]["quadratic"]["r2"])
    assert metrics["optimal-rms_zs.rms_zs"] == pytest.approx(designs["optimal-rms_zs"]["metrics"]["rms_zs"])
    assert metrics["optimal-rms_zs.improvement_pct.rms_zs"] == pytest.approx(
        designs["optimal-rms_zs"]["improvement_vs_base"]["rms_zs"])
    artifacts = artifact_paths(client, run_id)
    assert {"study.toml", "design.csv", "results.json", "report.html", "doe_points.json"} <= artifacts
    assert any(a.startswith("figures/") for a in artifacts)
    children = client.search_runs([experiment.experiment_id], f"tags.mlflow.parentRunId = '{run_id}'")
    names = {c.info.run_name for c in children}
    assert {"base", "parallel", "optimal-rms_zs", "direct-rms_tire_deflection"} <= names
    assert sum(1 for c in children if c.data.tags.get("doeflow.kind") == "sweep") == 11
    optimum = next(c for c in children if c.info.run_name == "optimal-rms_zs")
    assert float(optimum.data.params["k"]) == pytest.approx(designs["optimal-rms_zs"]["params"]["k"])
    assert optimum.data.metrics["rms_zs"] == pytest.approx(designs["optimal-rms_zs"]["metrics"]["rms_zs"])
    assert float(optimum.data.tags["doeflow.predicted.rms_zs"]) == pytest.approx(designs["optimal-rms_zs"]["predicted"]["rms_zs"], rel=1e-8)


# ---------------------------------------------------------------------------- server


@pytest.mark.slow
def test_against_a_real_mlflow_server(workdir, mlflow_server, capsys):
    study = write_study(workdir, SMALL_STUDY.replace('name = "small"', 'name = "served"'))
    assert main(["run", str(study), "--tracking-uri", mlflow_server, "--quiet"]) == 0
    results = read_results(workdir / "doeflow-out" / "served")
    assert results["mlflow"]["tracking_uri"] == mlflow_server
    client = MlflowClient(tracking_uri=mlflow_server)
    run = client.get_run(results["mlflow"]["run_id"])
    assert run.info.status == "FINISHED"
    assert run.data.params["doe.kind"] == "full-factorial"
    assert "optimal-rms_zs.rms_zs" in run.data.metrics
    assert {"results.json", "design.csv", "report.html"} <= artifact_paths(client, run.info.run_id)
    children = client.search_runs([run.info.experiment_id], f"tags.mlflow.parentRunId = '{run.info.run_id}'")
    assert {"base", "parallel", "optimal-rms_zs"} <= {c.info.run_name for c in children}
    assert not (workdir / "mlflow.db").exists()  # nothing went to the local default store


# ---------------------------------------------------------------------------- executors


@pytest.mark.slow
def test_executors_give_identical_results(workdir):
    study = write_study(workdir, SMALL_STUDY)
    outcomes = {}
    for executor in ("serial", "process", "dask"):
        out = workdir / executor
        workers = [] if executor == "serial" else ["--workers", "2"]
        assert main(["run", str(study), "--out", str(out), "--executor", executor, *workers,
                     "--quiet", "--no-report"]) == 0
        outcomes[executor] = (read_results(out), pd.read_csv(out / "design.csv"))
    reference, ref_design = outcomes["serial"]
    for executor in ("process", "dask"):
        results, design = outcomes[executor]
        np.testing.assert_allclose(design.drop(columns=["error"]).to_numpy(dtype=float),
                                   ref_design.drop(columns=["error"]).to_numpy(dtype=float), rtol=1e-12)
        for name, entry in reference["designs"].items():
            for metric, value in entry["metrics"].items():
                assert results["designs"][name]["metrics"][metric] == pytest.approx(value, rel=1e-12), (executor, name)


@pytest.mark.slow
def test_dask_address_of_an_existing_scheduler(workdir):
    from distributed import LocalCluster

    study = write_study(workdir, SMALL_STUDY)
    assert main(["run", str(study), "--out", "serial", "--quiet", "--no-report"]) == 0
    with LocalCluster(n_workers=1, threads_per_worker=1, processes=True, host="127.0.0.1",
                      dashboard_address=None) as cluster:
        assert main(["run", str(study), "--out", "remote", "--executor", "dask", "--dask-address",
                     cluster.scheduler_address, "--quiet", "--no-report"]) == 0
    serial, remote = read_results(workdir / "serial"), read_results(workdir / "remote")
    for name, entry in serial["designs"].items():
        for metric, value in entry["metrics"].items():
            assert remote["designs"][name]["metrics"][metric] == pytest.approx(value, rel=1e-12)


@pytest.mark.parametrize("address, code, fragment", [
    (None, 1, "--dask-address: no Dask scheduler answers at tcp://127.0.0.1:{port} (Connection refused)"),
    ("tcp://:x", 2, "--dask-address: expected tcp://HOST:PORT, got 'tcp://:x'"),
])
def test_a_dask_address_that_does_not_answer_fails_before_anything_is_written(workdir, capsys, address, code,
                                                                               fragment):
    study = write_study(workdir, SMALL_STUDY)
    port = free_port()  # nothing listens there
    address = address or f"tcp://127.0.0.1:{port}"
    assert main(["run", str(study), "--executor", "dask", "--dask-address", address, "--quiet"]) == code
    lines = [line for line in capsys.readouterr().err.splitlines() if line.strip()]
    assert lines == [f"doeflow: error: {fragment.format(port=port)}"]
    assert not (workdir / "doeflow-out").exists() and not (workdir / "mlflow.db").exists()


def test_an_interrupted_study_exits_130_and_gives_the_caller_back_its_handlers_and_logging(workdir, capsys):
    import logging

    (workdir / "selfterm.py").write_text(
        "import os, signal\n\ndef solve(params):\n    os.kill(os.getpid(), signal.SIGTERM)\n    return {'f': 1.0}\n")
    text = BRANIN_STUDY.replace("python:tests.toy_models:branin", "python:selfterm:solve")
    mine = lambda signum, frame: None  # noqa: E731 - a caller's own handler
    previous = signal.signal(signal.SIGTERM, mine)
    sigint = signal.getsignal(signal.SIGINT)
    try:
        assert main(["run", str(write_study(workdir, text)), "--quiet", "--no-report"]) == 130
        assert signal.getsignal(signal.SIGTERM) is mine and signal.getsignal(signal.SIGINT) is sigint
        assert logging.root.manager.disable == logging.NOTSET  # muted while interrupted, not after
    finally:
        signal.signal(signal.SIGTERM, previous)
    assert capsys.readouterr().err.strip() == "doeflow: interrupted"
    state = json.loads((workdir / "doeflow-out" / "branin" / ".doeflow" / "state.json").read_text())
    assert state["status"] == "KILLED"


def test_an_interrupt_that_a_library_swallows_still_ends_the_study_at_the_next_stage(workdir, capsys):
    # A KeyboardInterrupt raised inside library code can be caught there (one raised while
    # a compiled module loads may come out as an ImportError that is retried).
    (workdir / "swallowing.py").write_text(
        "import os, signal, time\nfrom tests.toy_models import branin\n\n"
        "def solve(params):\n"
        "    if not os.path.exists('signalled'):\n"
        "        open('signalled', 'w').close()\n"
        "        try:\n"
        "            os.kill(os.getpid(), signal.SIGTERM)\n"
        "            time.sleep(1)  # the handler raises KeyboardInterrupt here\n"
        "        except KeyboardInterrupt:\n"
        "            pass  # ... and the library drops it\n"
        "    return branin(params)\n")
    text = BRANIN_STUDY.replace("python:tests.toy_models:branin", "python:swallowing:solve")
    assert main(["run", str(write_study(workdir, text)), "--quiet", "--no-report"]) == 130
    assert capsys.readouterr().err.strip() == "doeflow: interrupted"
    state = workdir / "doeflow-out" / "branin" / ".doeflow"
    assert json.loads((state / "state.json").read_text())["status"] == "KILLED"
    assert not (workdir / "doeflow-out" / "branin" / "results.json").exists()
    # The simulate stage (40 DOE and 10 hold-out runs) finished; the study ended before the next.
    assert len((state / "points.jsonl").read_text().splitlines()) == 50


def test_an_interrupt_that_compiled_code_turns_into_its_own_error_still_ends_the_study_as_interrupted(workdir, capsys):
    # A KeyboardInterrupt raised while compiled code runs can come out as that code's own
    # error: NumPy's structured-array comparison gives "TypeError: Cannot compare structured
    # arrays ...", which once ended a SIGTERM-ed study as an internal error (exit 1, FAILED).
    (workdir / "replacing.py").write_text(
        "import json, os, signal, time\nfrom tests.toy_models import branin\n\n"
        "def solve(params):\n"
        "    if not os.path.exists('signalled'):\n"
        "        open('signalled', 'w').write(json.dumps(params))\n"
        "        try:\n"
        "            os.kill(os.getpid(), signal.SIGTERM)\n"
        "            time.sleep(1)  # the handler raises KeyboardInterrupt here\n"
        "        except KeyboardInterrupt:\n"
        "            pass\n"
        "    if json.loads(open('signalled').read()) == params:  # this point fails every time it is tried\n"
        "        raise TypeError('Cannot compare structured arrays unless they have a common dtype')\n"
        "    return branin(params)\n")
    text = BRANIN_STUDY.replace("python:tests.toy_models:branin", "python:replacing:solve")
    assert main(["run", str(write_study(workdir, text)), "--quiet", "--no-report"]) == 130
    assert capsys.readouterr().err.strip() == "doeflow: interrupted"
    state = workdir / "doeflow-out" / "branin" / ".doeflow"
    assert json.loads((state / "state.json").read_text())["status"] == "KILLED"
    assert not (workdir / "doeflow-out" / "branin" / "results.json").exists()
    # The next command in the same process is not taken for interrupted.
    assert main(["validate", str(workdir / "study.toml")]) == 0


def test_an_interrupt_that_python_cannot_raise_is_not_printed_and_ends_the_study(workdir):
    # A signal while a finaliser runs: Python reports the KeyboardInterrupt as "Exception
    # ignored in ..." and goes on (an import lock's weakref callback did so in CI).
    (workdir / "finalising.py").write_text(
        "import os, signal, time\nfrom tests.toy_models import branin\n\n"
        "class Handle:\n"
        "    def __del__(self):\n"
        "        os.kill(os.getpid(), signal.SIGTERM)\n"
        "        time.sleep(1)  # the handler raises KeyboardInterrupt here, which cannot propagate\n\n"
        "def solve(params):\n"
        "    if not os.path.exists('signalled'):\n"
        "        open('signalled', 'w').close()\n"
        "        Handle()\n"
        "    return branin(params)\n")
    text = BRANIN_STUDY.replace("python:tests.toy_models:branin", "python:finalising:solve")
    study = write_study(workdir, text)
    env = dict(os.environ, PYTHONPATH=str(ROOT), MLFLOW_DISABLE_TELEMETRY="true")
    env.pop("MLFLOW_TRACKING_URI", None)
    # In a process of its own: pytest replaces the hook that prints "Exception ignored".
    done = subprocess.run([sys.executable, "-m", "doeflow.pipelines.cli", "run", str(study), "--quiet", "--no-report"],
                          cwd=workdir, env=env, capture_output=True, text=True, timeout=300)
    assert done.returncode == 130 and done.stderr.strip() == "doeflow: interrupted", done.stderr
    hook = sys.unraisablehook
    assert main(["validate", str(study)]) == 0 and sys.unraisablehook is hook  # main() gives the caller's back
    state = workdir / "doeflow-out" / "branin" / ".doeflow"
    assert json.loads((state / "state.json").read_text())["status"] == "KILLED"


# ---------------------------------------------------------------------------- faults and resume


def test_a_study_whose_every_doe_point_fails_says_why(workdir, capsys):
    (workdir / "unlicensed.py").write_text("def solve(params):\n    raise RuntimeError('no licence')\n")
    text = BRANIN_STUDY.replace("python:tests.toy_models:branin", "python:unlicensed:solve").replace(
        "seed = 5", 'seed = 5\non_error = "skip"')
    assert main(["run", str(write_study(workdir, text)), "--quiet", "--no-report"]) == 1
    lines = [line for line in capsys.readouterr().err.splitlines() if line.strip()]
    assert len(lines) == 1 and lines[0].startswith("doeflow: error: every DOE point failed (40 of 40); the first: "
                                                   "python:unlicensed:solve failed at {'x1': "), lines
    assert lines[0].endswith("RuntimeError: no licence"), lines
    state = workdir / "doeflow-out" / "branin" / ".doeflow"
    assert json.loads((state / "state.json").read_text())["status"] == "FAILED"
    assert len((state / "points.jsonl").read_text().splitlines()) == 40  # kept, errors and all


def crash_study(folder: Path, on_error: str = "stop") -> Path:
    text = BRANIN_STUDY.replace("python:tests.toy_models:branin", "python:tests.toy_models:counting_branin")
    text = text.replace('seed = 5', f'seed = 5\non_error = "{on_error}"')
    return write_study(folder, text)


def logged_calls(log: Path) -> list[str]:
    return log.read_text().splitlines() if log.exists() else []


def test_resume_after_an_injected_crash_recomputes_nothing_finished(workdir, monkeypatch, capsys):
    log = workdir / "calls.jsonl"
    study = crash_study(workdir)
    monkeypatch.setenv("DOEFLOW_TEST_LOG", str(log))
    monkeypatch.setenv("DOEFLOW_TEST_CRASH_AFTER", "25")
    assert main(["run", str(study), "--quiet", "--no-report"]) == 130  # interrupted mid-DOE
    first = logged_calls(log)
    assert len(first) == 25
    folder = workdir / "doeflow-out" / "branin"
    state = json.loads((folder / ".doeflow" / "state.json").read_text())
    assert state["status"] == "KILLED"
    assert sqlite_client(workdir).get_run(state["run_id"]).info.status == "KILLED"
    stored = [json.loads(line) for line in (folder / ".doeflow" / "points.jsonl").read_text().splitlines()]
    assert len(stored) == 24 and all(r["error"] is None for r in stored)  # the 25th call was the crash

    monkeypatch.delenv("DOEFLOW_TEST_CRASH_AFTER")
    log.write_text("")
    assert main(["run", str(study), "--resume", "--quiet", "--no-report"]) == 0
    second = {json.dumps(json.loads(line), sort_keys=True) for line in logged_calls(log)}
    finished = {json.dumps(r["params"], sort_keys=True) for r in stored}
    assert not (finished & second), "a finished point was simulated again"
    results = read_results(folder)
    assert results["mlflow"]["run_id"] == state["run_id"]  # the same MLflow run
    assert sqlite_client(workdir).get_run(state["run_id"]).info.status == "FINISHED"
    assert results["simulations"]["cached"] >= 24


@pytest.mark.slow
@pytest.mark.parametrize("killed", ["study", "group"])
def test_a_hard_kill_is_closed_as_failed_and_resumed(workdir, killed):
    """SIGKILL of the study's process: its tracking process closes the run as FAILED; SIGKILL
    of both (the process group): the run stays RUNNING and the resume closes it."""
    log = workdir / "calls.jsonl"
    study = crash_study(workdir)
    env = dict(os.environ, PYTHONPATH=str(ROOT), MLFLOW_DISABLE_TELEMETRY="true",
               DOEFLOW_TEST_LOG=str(log), DOEFLOW_TEST_SLEEP="0.05")
    env.pop("MLFLOW_TRACKING_URI", None)
    process = subprocess.Popen([sys.executable, "-m", "doeflow.pipelines.cli", "run", str(study), "--quiet", "--no-report"],
                               cwd=workdir, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                               start_new_session=True)
    points = workdir / "doeflow-out" / "branin" / ".doeflow" / "points.jsonl"
    state_file = points.parent / "state.json"
    deadline = time.time() + 120
    while time.time() < deadline and (not points.exists() or len(points.read_text().splitlines()) < 10
                                      or not json.loads(state_file.read_text()).get("run_id")):
        time.sleep(0.1)
    if killed == "study":
        os.kill(process.pid, signal.SIGKILL)
    else:
        os.killpg(process.pid, signal.SIGKILL)
    process.wait()
    state = json.loads(state_file.read_text())
    client = sqlite_client(workdir)
    if killed == "study":
        deadline = time.time() + 60  # the tracking process sees its pipe close
        while time.time() < deadline and client.get_run(state["run_id"]).info.status == "RUNNING":
            time.sleep(0.2)
        run = client.get_run(state["run_id"])
        assert run.info.status == "FAILED" and "without closing the run" in run.data.tags["doeflow.error"]
    else:
        assert client.get_run(state["run_id"]).info.status == "RUNNING"  # nobody closed it
    finished = {json.dumps(json.loads(line)["params"], sort_keys=True) for line in points.read_text().splitlines()}
    log.write_text("")
    env.pop("DOEFLOW_TEST_SLEEP")
    result = subprocess.run([sys.executable, "-m", "doeflow.pipelines.cli", "run", str(study), "--resume", "--quiet", "--no-report"],
                            cwd=workdir, env=env, capture_output=True, text=True, timeout=600)
    assert result.returncode == 0, result.stderr
    again = {json.dumps(json.loads(line), sort_keys=True) for line in logged_calls(log)}
    assert not (finished & again)
    results = read_results(points.parent.parent)
    assert results["mlflow"]["run_id"] == state["run_id"]  # the same run, resumed
    assert any("left RUNNING" in w and "FAILED" in w for w in results["warnings"]) == (killed == "group")
    assert client.get_run(state["run_id"]).info.status == "FINISHED"
    assert len(json.loads(state_file.read_text())["attempts"]) == 2


def test_a_fit_that_skipped_points_left_unestimable_names_them(workdir, capsys):
    # A 3-level factorial of the flaky model: x1 = 10 raises and x2 = 15 is NaN, which leaves
    # two levels of each factor: no square can be estimated, and the runs that failed are named.
    text = BRANIN_STUDY.replace("python:tests.toy_models:branin", "python:tests.toy_models:flaky").replace(
        'kind = "lhs"\nn = 40\ncriterion = "maximin"', 'kind = "full-factorial"\nlevels = 3').replace(
        'kinds = ["gp", "quadratic"]\nuse = "gp"', 'kinds = ["quadratic"]').replace("seed = 5", 'seed = 5\non_error = "skip"')
    assert main(["run", str(write_study(workdir, text)), "--quiet", "--no-report"]) == 1
    err = capsys.readouterr().err.strip()
    assert main(["doe", "--study", str(workdir / "study.toml")]) == 0
    design = pd.read_csv(io.StringIO(capsys.readouterr().out))
    failed = (design.index[(design["x1"] > 8) | (design["x2"] > 13)] + 1).tolist()
    assert len(failed) == 5
    assert f"(after 5 of the 9 DOE runs failed and were skipped: run(s) {', '.join(map(str, failed))}; the first: " in err
    assert "solver diverged" in err or "is nan" in err


def test_failed_points_are_skipped_or_stop_the_study(workdir, capsys):
    text = BRANIN_STUDY.replace("python:tests.toy_models:branin", "python:tests.toy_models:flaky")
    stop = write_study(workdir, text, "stop.toml")
    assert main(["run", str(stop), "--out", "stop", "--quiet", "--no-report"]) == 1
    err = capsys.readouterr().err
    assert "point(s) failed" in err and len(err.strip().splitlines()) == 1
    assert "solver diverged" in err or "is nan" in err  # the two faults of the flaky model
    kept = (workdir / "stop" / ".doeflow" / "points.jsonl").read_text().splitlines()
    assert sum(1 for line in kept if json.loads(line)["error"] is None) > 20  # finished points are on disk

    skip = write_study(workdir, text.replace("seed = 5", 'seed = 5\non_error = "skip"'), "skip.toml")
    assert main(["run", str(skip), "--out", "skip", "--quiet", "--no-report"]) == 0
    results = read_results(workdir / "skip")
    design = pd.read_csv(workdir / "skip" / "design.csv", keep_default_na=False)
    failed = design[design["error"] != ""]
    assert len(failed) == results["doe"]["n_failed"] > 0
    # Exactly the points where the flaky model fails (x1 > 8 raises, x2 > 13 gives NaN) failed.
    faulty = (design["x1"] > 8) | (design["x2"] > 13)
    assert (faulty == (design["error"] != "")).all()
    # The warning gives the reason: the error most failed points gave, and that there were others.
    # The warning gives the reason most failed points share (the point each error names left
    # out), and that there was one other: the model raises where x1 > 8, else is NaN where x2 > 13.
    (warning,) = [w for w in results["warnings"] if "DOE point(s) failed and were skipped" in w]
    raised = int((design["x1"] > 8).sum())
    nan = int(((design["x2"] > 13) & (design["x1"] <= 8)).sum())
    top = "RuntimeError: solver diverged" if raised >= nan else "metric 'branin' is nan"
    assert warning.startswith(f"{len(failed)} DOE point(s) failed and were skipped ({max(raised, nan)} of them: ")
    assert top in warning and "{" not in warning
    assert warning.endswith("; 1 other error(s); each point's error: design.csv, column error)")


def test_the_optimisers_simulate_function_stores_the_same_points_and_names_a_failure(workdir):
    from doeflow.errors import SimulationError
    from doeflow.pipelines.config import load_study
    from doeflow.pipelines.executors import make_executor
    from doeflow.pipelines.simulation import SimulationService
    from doeflow.pipelines.stages.base import StageContext, variant_of
    from doeflow.pipelines.store import PointStore
    from tests.toy_models import flaky

    text = BRANIN_STUDY.replace("python:tests.toy_models:branin", "python:tests.toy_models:flaky").replace(
        "seed = 5", 'seed = 5\non_error = "skip"')
    study = load_study(write_study(workdir, text))
    simulator = study.simulator.build()
    points = pd.DataFrame({"x2": [1.0, 2.0, 3.0], "x1": [0.5, 9.0, -2.0]})  # x1 > 8: the model raises
    with make_executor("serial") as executor:
        service = SimulationService(PointStore(workdir / "points.jsonl"), executor, "skip")
        ctx = StageContext(study, workdir, workdir, simulator, {}, variant_of(simulator, study.simulator.kwargs()),
                           None, service=service)
        with pytest.raises(SimulationError, match=r"^direct: simulation failed at \{'x1': 9.0, 'x2': 2.0\}: .*"
                                                  r"RuntimeError: solver diverged$"):
            ctx.simulate_fn("direct")(points)
        metrics = ctx.simulate_fn("refine", strict=False)(points)  # the columns in any order
        # The finished points are not simulated again; the failed one is tried again.
        assert service.counts == {"simulated": 2, "cached": 0, "reused": 2, "failed": 2}
        assert list(metrics.columns) == ["branin", "distance"] and metrics.iloc[1].isna().all()
        for i in (0, 2):
            expected = flaky({"x1": points["x1"][i], "x2": points["x2"][i]})
            assert metrics.iloc[i].to_dict() == pytest.approx(expected, rel=1e-15)
        # The points are those a stage simulating parameter dicts would find in the store.
        records = ctx.simulate_points(points.iloc[[0, 2]], "confirm")
        assert service.counts["simulated"] == 2 and service.counts["reused"] == 4 and [r.metrics for r in records] == [
            metrics.iloc[i].to_dict() for i in (0, 2)]


def test_a_point_that_hangs_times_out_and_is_recorded(workdir):
    import threading

    from tests.conftest import descendants

    threads_before = threading.active_count()
    processes_before = set(descendants(os.getpid(), include_helpers=False))
    text = BRANIN_STUDY.replace("python:tests.toy_models:branin", "python:tests.toy_models:sluggish")
    text = text.replace("seed = 5", 'seed = 5\non_error = "skip"\ntimeout = 0.5')
    text = text.replace("[optimizer.direct]\nmaxiter = 60", "[optimizer.direct]\nenabled = false\nmaxiter = 60")
    study = write_study(workdir, text)
    start = time.perf_counter()
    assert main(["run", str(study), "--quiet", "--no-report"]) == 0
    assert time.perf_counter() - start < 60  # no 30 s hang per point
    results = read_results(workdir / "doeflow-out" / "branin")
    design = pd.read_csv(workdir / "doeflow-out" / "branin" / "design.csv", keep_default_na=False)
    timed_out = design[design["error"].str.contains("no result within 0.5 s")]
    assert len(timed_out) == results["doe"]["n_failed"] > 0
    assert (timed_out["x1"] > 8).all() and (design[design["error"] == ""]["x1"] <= 8).all()
    # The hung points were stopped, not left running (in a thread or a process).
    assert threading.active_count() <= threads_before
    assert not set(descendants(os.getpid(), include_helpers=False)) - processes_before


def test_a_failed_batch_says_once_why_it_falls_back_to_single_points():
    from doeflow.pipelines.executors import simulate_chunk, simulator_spec

    spec = simulator_spec("python:tests.toy_models:flaky", {})
    rows = [{"x1": 1.0, "x2": 2.0}, {"x1": 9.0, "x2": 2.0}, {"x1": 2.0, "x2": 3.0}]
    out = simulate_chunk(spec, rows)
    assert out.errors[1] is not None and "solver diverged" in out.errors[1] and out.metrics(1) is None
    assert out.errors[0] is None and out.errors[2] is None
    from tests.toy_models import flaky

    for i in (0, 2):  # the points that did not fail keep their own values
        assert out.metrics(i) == pytest.approx({k: float(v) for k, v in flaky(dict(rows[i])).items()}, rel=1e-12)
    assert "one at a time" in out.note and "solver diverged" in out.note


@pytest.mark.parametrize("finite", [None, ("rms_zs", "h2_tire_load"), ("rms_zs",)])
def test_a_batch_with_an_infinite_metric_fails_only_that_point_where_it_counts(finite):
    # An undamped base strut (c = 0): its H2 indices are infinite (the variance of an
    # undamped mode under white noise), its time-domain metrics finite.  The batch comes
    # back whole, the point's H2 indices infinite; it fails, naming the metric, only where
    # one of the metrics that must be finite is infinite (None: every metric). The others
    # keep the values a single simulation gives.
    from doeflow.pipelines.executors import simulate_chunk, simulator_spec
    from doeflow.simulators import QuarterCar

    spec = simulator_spec("quarter-car", {"layout": "base"})
    rows = [{"k": 24000.0, "c": 1200.0}, {"k": 24000.0, "c": 0.0}, {"k": 20000.0, "c": 900.0}]
    raw = simulate_chunk(spec, rows)
    assert raw.note is None and raw.errors == (None, None, None)  # no fall-back to single points
    assert raw.metrics(1)["h2_tire_load"] == math.inf and math.isfinite(raw.metrics(1)["rms_zs"])
    out = raw.refusing_undefined(finite)
    if finite == ("rms_zs",):
        assert out.errors[1] is None and out.metrics(1) == raw.metrics(1)
    else:
        assert out.errors[1].startswith("non-finite metric h2_") and out.errors[1].endswith(" = inf")
        assert out.metrics(1) is None
    car = QuarterCar(layout="base")
    for i in (0, 2):
        assert out.errors[i] is None
        assert out.metrics(i) == pytest.approx(car.simulate(rows[i]).metrics, rel=1e-9)


@pytest.mark.parametrize("response", ["rms_zs", "h2_tire_load"])
def test_a_damper_range_down_to_zero_keeps_its_points_unless_the_study_models_an_h2_index(workdir, response):
    import pandas as pd

    from doeflow.simulators import QuarterCar

    study = write_study(workdir, quarter_car_study("undamped", response, study='on_error = "skip"', c_low=0,
                                                   doe='kind = "full-factorial"\nlevels = 4'))
    assert main(["run", str(study), "--quiet", "--no-report"]) == 0
    folder = workdir / "doeflow-out" / "undamped"
    design = pd.read_csv(folder / "design.csv")
    undamped = design["c"] == 0
    assert undamped.sum() == 4
    results = read_results(folder)
    if response == "rms_zs":  # the time-domain metrics are exact; the H2 indices are infinite
        assert results["simulations"]["failed"] == 0 and design["error"].isna().all()
        assert np.isinf(design.loc[undamped, "h2_tire_load"]).all()
        assert np.isfinite(design.loc[~undamped, "h2_tire_load"]).all()
        expected = QuarterCar(t_end=1.5).simulate_many(design.loc[undamped, ["k", "c"]].reset_index(drop=True))
        np.testing.assert_allclose(design.loc[undamped, "rms_zs"], expected["rms_zs"], rtol=1e-12)
    else:  # the study models an H2 index: those points fail, naming it, and the rest go on
        assert results["simulations"]["failed"] == 4
        assert design.loc[undamped, "error"].eq("non-finite metric h2_tire_load = inf").all()
        assert design.loc[~undamped, "error"].isna().all() and np.isfinite(design.loc[~undamped, response]).all()
    assert results["designs"][f"optimal-{response}"]["params"]["c"] > 0


@pytest.mark.parametrize("constrained", [False, True])
@pytest.mark.parametrize("model", ["unbounded_beyond", "silent_beyond"])
def test_a_python_models_infinite_or_missing_metric_counts_only_where_the_study_models_it(workdir, constrained,
                                                                                        model):
    from tests.conftest import square_study

    rest = ('[surrogates]\nkinds = ["quadratic"]\n\n[objectives.f]\n'
            + ('constraints = [{ response = "gain", upper = 0.25 }]\n' if constrained else "")
            + '\n[optimizer.refine]\nenabled = false\n\n[optimizer.direct]\nenabled = false\n')
    text = square_study("unbounded", model, rest).replace(
        'name = "unbounded"', 'name = "unbounded"\non_error = "skip"').replace("levels = 3", "levels = 4")
    assert main(["run", str(write_study(workdir, text)), "--quiet", "--no-report"]) == 0
    folder = workdir / "doeflow-out" / "unbounded"
    design = pd.read_csv(folder / "design.csv")
    beyond = design["x"] > 0.5
    assert beyond.sum() == 4
    results = read_results(folder)
    if constrained:  # a constraint on gain needs it, and finite: those runs fail, naming it
        assert results["simulations"]["failed"] == 4
        expected = ("non-finite metric gain = inf" if model == "unbounded_beyond"
                    else "no metric gain: the model did not return it at this point")
        assert design.loc[beyond, "error"].eq(expected).all()
    else:  # gain is not modelled: the runs count, with gain recorded as infinite (or as missing)
        assert results["simulations"]["failed"] == 0 and design["error"].isna().all()
        recorded = np.isinf if model == "unbounded_beyond" else np.isnan
        assert recorded(design.loc[beyond, "gain"]).all() and (design.loc[~beyond, "gain"] == design.loc[~beyond, "x"]).all()
    assert results["designs"]["optimal-f"]["params"]["x"] == pytest.approx(0.0, abs=1e-6)


def test_running_into_a_folder_with_a_run_needs_resume(workdir, capsys):
    study = write_study(workdir, BRANIN_STUDY)
    assert main(["run", str(study), "--quiet", "--no-report"]) == 0
    assert main(["run", str(study), "--quiet", "--no-report"]) == 2
    err = capsys.readouterr().err
    assert "holds an earlier run" in err and "use --resume" in err and "--overwrite" in err
    changed = write_study(workdir, BRANIN_STUDY.replace("n = 40", "n = 41"))
    assert main(["run", str(changed), "--resume", "--quiet", "--no-report"]) == 2
    err = capsys.readouterr().err
    assert "study file changed" in err and "doe.n (40 -> 41)" in err


# ---------------------------------------------------------------------------- the python backend


def test_branin_through_the_python_backend(workdir):
    study = write_study(workdir, BRANIN_STUDY)
    assert main(["run", str(study), "--quiet"]) == 0
    results = read_results(workdir / "doeflow-out" / "branin")
    assert results["simulator"]["model"] == "python:tests.toy_models:branin"
    assert results["surrogates"]["branin"]["gp"]["q2_loo"] > 0.9
    direct = results["designs"]["direct-branin"]
    # Branin's global minimum is 0.397887 (three minimisers, all within distance 9 of (2.5, 7.5)).
    assert direct["metrics"]["branin"] == pytest.approx(0.397887, abs=1e-4)
    assert direct["optimizer"]["success"]
    optimum = results["designs"]["optimal-branin"]
    assert optimum["metrics"]["branin"] < 0.5
    assert optimum["optimizer"]["kkt_residual"] < 1e-3  # stationary on the GP
    assert optimum["optimizer"]["certificate"]["method"] == "none"  # a GP: no certificate claimed
    assert optimum["metrics"]["distance"] <= 9.0 * (1 + 0.05)
    assert (workdir / "doeflow-out" / "branin" / "report.html").exists()


# ---------------------------------------------------------------------------- bad input

BAD_INPUTS = [
    ("[study\nname = 'x'", "malformed TOML"),
    (SMALL_STUDY + "\n[studdy]\nname = 'x'\n", "studdy: unknown key (did you mean 'study'?)"),
    (SMALL_STUDY.replace('name = "small"', 'nmae = "small"'), "study.nmae: unknown key"),
    (SMALL_STUDY.replace('name = "small"', 'name = "my study!"'), "study.name: use ASCII letters"),
    (SMALL_STUDY.replace('name = "small"', 'name = ".small"'), "starting with a letter or digit, got '.small'"),
    (SMALL_STUDY.replace('seed = 3', 'seed = -3'), "study.seed: must be >= 0"),
    (SMALL_STUDY.replace('seed = 3', 'seed = 3\non_error = "ignore"'), "study.on_error: unknown value 'ignore'"),
    (SMALL_STUDY.replace('model = "quarter-car"', 'model = "quarter_car"'), "simulator.model: unknown value 'quarter_car'"),
    (SMALL_STUDY.replace('layout = "parallel"', 'layout = "paralel"'), "simulator.layout: unknown value 'paralel'"),
    (SMALL_STUDY.replace('layout = "parallel"', 'layout = "parallel(spring(k), magnet(c))"'), "unknown element 'magnet'"),
    (SMALL_STUDY.replace('kind = "half-sine"', 'kind = "hump"'), "simulator.road.kind: unknown value 'hump'"),
    (SMALL_STUDY.replace("height = 0.05", "heigth = 0.05"), "simulator.road.heigth: unknown key"),
    (SMALL_STUDY.replace("duration = 0.09", "duration = -0.09"), "simulator.road.duration: must be > 0"),
    (SMALL_STUDY.replace("height = 0.05", "height = nan"), "simulator.road.height: must be finite"),
    (SMALL_STUDY.replace("dt = 0.002", "dt = 0.0007"), "simulator.t_end: must be a whole number of dt steps"),
    (SMALL_STUDY.replace("t_end = 3.0", "t_end = -3.0"), "simulator.t_end: must be > 0"),
    (SMALL_STUDY.replace("low = 18000, high = 30000", "low = 30000, high = 18000"), "factors.k.low: must be < high"),
    (SMALL_STUDY.replace("low = 18000, high = 30000", "low = 30000, high = 30000"), "factors.k.low: must be < high"),
    (SMALL_STUDY.replace("low = 18000, high = 30000", "low = nan, high = 30000"), "factors.k.low: must be finite"),
    (SMALL_STUDY.replace("low = 18000, high = 30000", "lo = 18000, high = 30000"), "factors.k.lo: unknown key (did you mean 'low'?)"),
    (SMALL_STUDY.replace('kind = "lhs"', 'kind = "LHS"'), "holdout.kind: unknown value 'LHS' (did you mean 'lhs'?)"),
    (SMALL_STUDY.replace("levels = 3", "levels = [3, 3, 2]"), "rank 9 < 10 terms (b takes 2 value(s) (5, 35): a "
     'square needs three; give the factor a third level, or fit the linear form, [surrogates.quadratic] form = "linear")'),
    (SMALL_STUDY.replace("dt = 0.002", "dt = 0.002\nms = 63"),
     "simulator.ms: unknown key (a parameter's value belongs in simulator.params: ms = 63)"),
    (SMALL_STUDY + "\n[designs.other]\nb = 0\n", "designs.other.b: unknown key (a parameter's value belongs in "
     "designs.other.params: b = 0)"),
    (SMALL_STUDY.replace("k = { low = 18000", "zeta = { low = 18000"), "factors.zeta: not a parameter of quarter-car"),
    (SMALL_STUDY.replace("low = 5, high = 35", "low = -5, high = 35"), "factors.b.low: must be >= 0"),
    (SMALL_STUDY.replace("[simulator.road]", "[simulator.params]\nms = -63\n\n[simulator.road]"), "simulator.params.ms: must be > 0"),
    (SMALL_STUDY.replace("[simulator.road]", "[simulator.params]\nfoo = 1\n\n[simulator.road]"), "simulator.params.foo: unknown parameter"),
    (SMALL_STUDY.replace('kind = "full-factorial"', 'kind = "L28"'), "doe.kind: unknown value 'L28'"),
    (SMALL_STUDY.replace('kind = "full-factorial"\nlevels = 3', 'kind = "L27"\nn = 10'), "doe.n: does not apply to L27"),
    (SMALL_STUDY.replace('kind = "full-factorial"\nlevels = 3', 'kind = "lhs"'), "doe.n: lhs needs the number of points"),
    (SMALL_STUDY.replace('kind = "full-factorial"\nlevels = 3', 'kind = "lhs"\nn = 20\ncriterion = "best"'), "doe.criterion: unknown value 'best'"),
    (SMALL_STUDY.replace('kind = "full-factorial"\nlevels = 3', 'kind = "lhs"\nn = 12').replace(
        'use = "quadratic"', 'use = "quadratic"\n\n[surrogates.quadratic]\nform = "interaction"'), "cannot estimate"),
    (SMALL_STUDY.replace('kind = "full-factorial"\nlevels = 3', 'kind = "full-factorial"\nlevels = 2'), "cannot estimate"),
    (SMALL_STUDY.replace('kinds = ["quadratic", "gp"]', 'kinds = ["quadratic", "kriging"]'), "surrogates.kinds: unknown value 'kriging'"),
    (SMALL_STUDY.replace('kinds = ["quadratic", "gp"]', 'kinds = ["gp"]'), "surrogates.use: unknown value 'quadratic'"),
    (SMALL_STUDY.replace('responses = ["rms_zs",', 'responses = ["rms_zz",'), "surrogates.responses[0]: unknown response 'rms_zz'"),
    (SMALL_STUDY.replace("[objectives.rms_zs]", "[objectives.rms_zs]\nresponse = \"peak_zz\""), "objectives.rms_zs.response: unknown response 'peak_zz'"),
    (SMALL_STUDY.replace('constraints = [{ response = "rms_suspension_deflection", upper = "doe-range" }]',
                         'constraints = [{ response = "rms_suspension_deflection" }]'), "give lower and/or upper"),
    (SMALL_STUDY.replace('constraints = [{ response = "rms_suspension_deflection", upper = "doe-range" }]',
                         'constraints = [{ response = "rms_suspension_deflection", lower = 0.01, upper = 0.001 }]'), "empty range"),
    (SMALL_STUDY.replace('constraints = [{ response = "rms_suspension_deflection", upper = "doe-range" }]',
                         'constraints = [{ response = "rms_roll", upper = 1.0 }]'), "unknown response 'rms_roll'"),
    (SMALL_STUDY.replace('constraints = [{ response = "rms_suspension_deflection", upper = "doe-range" }]',
                         'constraints = [{ response = "rms_suspension_deflection", upper = "doe-max" }]'), "unknown value 'doe-max'"),
    (SMALL_STUDY.replace('objectives = ["rms_zs", "rms_tire_deflection"]', 'objectives = ["rms_zs", "comfort"]'), "alpha_sweep.objectives[1]: unknown objective 'comfort'"),
    (SMALL_STUDY.replace("alphas = 5", "alphas = 1"), "alpha_sweep.alphas: must be >= 2"),
    (SMALL_STUDY.replace("alphas = 5", "alphas = [0, 0.5, 0.5, 1]"), "alpha_sweep.alphas: 0.5 given twice"),
    (SMALL_STUDY.replace("params = { b = 0 }", "params = { bee = 0 }"), "designs.base.params.bee: unknown parameter"),
    (SMALL_STUDY.replace('layout = "base"', 'layout = "triangle"'), "designs.base.layout"),
    (SMALL_STUDY.replace("n_starts = 3\n", 'n_starts = 3\nmethod = "bfgs"\n', 1), "optimizer.method: unknown value 'bfgs'"),
    (SMALL_STUDY.replace('kind = "lhs"\nn = 8', 'kind = "sobol"\nn = 8'), "holdout.kind: unknown value 'sobol'"),
    (SMALL_STUDY.replace("n_restarts_optimizer = 0", "n_restarts_optimizer = 0\nnu = 1.0"), "surrogates.gp.nu: must be 0.5, 1.5 or 2.5"),
    (SMALL_STUDY.replace('use = "quadratic"', 'use = "quadratic"\n\n[surrogates.quadratic]\nform = "interaction"\ninteraction_features = ["k", "kt"]'),
     "interaction_features: 'kt' is not a factor"),
    (SMALL_STUDY.replace("max_iter = 1", "max_iter = 1\ntolerance = -0.01"), "optimizer.refine.tolerance: must be > 0"),
    (SMALL_STUDY + '\n[[reference]]\nlabel = "x"\nmetric = "rms_zs"\ndesign = "optimum"\nbaseline = "base"\npublished = 1.0\n',
     "reference[0].design: unknown design 'optimum'"),
    (SMALL_STUDY.replace("[factors]", "[simulator.params]\nk = 24000\n\n[factors]"), "factors.k: also fixed in simulator.params"),
    # The loop is off: no adaptive optimum to compare with.
    (SMALL_STUDY + '\n[[reference]]\nlabel = "x"\nmetric = "rms_zs"\ndesign = "adaptive-rms_zs"\nbaseline = "base"\npublished = 1.0\n',
     "reference[0].design: unknown design 'adaptive-rms_zs' (made only with [optimizer.adaptive] enabled = true)"),
    (BRANIN_STUDY.replace("[optimizer.direct]", "[optimizer.adaptive]\nenabled = true\nbudget = 6\nbatch = 8\n\n"
                                                  "[optimizer.direct]"),
     "optimizer.adaptive.batch: must be at most budget (6), got 8"),
    (SMALL_STUDY.replace("start = 0.5", "start = 3.0"),
     "simulator.road.start: 3 s is not before simulator.t_end = 3 s: the half-sine road stays level"),
    (BRANIN_STUDY.replace('kind = "lhs"\nn = 40\ncriterion = "maximin"', 'kind = "box-behnken"'),
     "doe.kind: box-behnken needs at least 3 factors, got 2"),
    # design.csv keeps its own run and error columns: no factor or metric may take those names.
    (SMALL_STUDY.replace("k = { low = 18000", "run = { low = 18000"), "factors.run: the name is reserved (reserved: error, run"),
    (BRANIN_STUDY.replace("toy_models:branin", "toy_models:tracking_error"),
     "simulator.model: python:tests.toy_models:tracking_error has a metric named 'error', which is reserved"),
    (BRANIN_STUDY.replace("toy_models:branin", "toy_models:echoing_branin"),
     "factors.x1: python:tests.toy_models:echoing_branin also has a metric named 'x1'"),
    (SMALL_STUDY.replace('use = "quadratic"', 'use = "quadratic"\ntransform = { rms_zs = "sqrt" }'),
     "surrogates.transform.rms_zs: unknown value 'sqrt'; valid: log"),
    # A factor the layout does not read would spend a dimension of every run on nothing.
    (SMALL_STUDY.replace('layout = "parallel"', 'layout = "base"', 1),
     "factors.b: the layout base does not read b; it reads ms, mu, k, c, kt"),
    # A strut without a spring holds no steady load: at k = 0 the body has no equilibrium.
    (SMALL_STUDY.replace("k = { low = 18000", "k = { low = 0"),
     "factors (each at its low): with k = 0 the strut parallel(spring(k), damper(c), inerter(b)) carries no steady load"),
    (SMALL_STUDY.replace('layout = "parallel"', 'layout = "series(parallel(spring(k), damper(c)), inerter(b))"'),
     "simulator.layout: the strut series(parallel(spring(k), damper(c)), inerter(b)) carries no steady load"),
    (SMALL_STUDY.replace("params = { b = 0 }", "params = { b = 0, k = 0 }"),
     "designs.base.params: with k = 0 the strut parallel(spring(k), damper(c)) carries no steady load"),
    (SMALL_STUDY.replace('use = "quadratic"', 'use = "quadratic"\ntransform = { rms_sprung_accel = "log" }'),
     "surrogates.transform.rms_sprung_accel: 'rms_sprung_accel' is not a modelled response; modelled: rms_zs, "),
    # A function of the factors themselves would fail every point at run time.
    (BRANIN_STUDY.replace("toy_models:branin", "toy_models:spread_arguments"),
     "simulator.model: spread_arguments(x1, x2) cannot be called with one dict of parameter values"),
    # A python: model's metrics are known only when it runs, its factors now.
    (BRANIN_STUDY.replace('{ response = "distance", upper = 9.0 }', '{ response = "x2", upper = 9.0 }'),
     "objectives.branin.constraints[0].response: 'x2' is a factor, not a response of the model"),
    # Metrics computed on request (ISO 2631-1 weighted accelerations): of the linear cars only.
    (SMALL_STUDY.replace("dt = 0.002", 'dt = 0.002\nextra_metrics = ["rms_zs_acc_w"]'),
     "simulator.extra_metrics: 'rms_zs_acc_w' is not a metric computed on request; valid: rms_zs_acc_wk, vdv_zs_acc_wk, h2_zs_acc_wk"),
    (BRANIN_STUDY.replace("[simulator]", '[simulator]\nextra_metrics = ["rms_zs_acc_wk"]'),
     "simulator.extra_metrics: does not apply to a python: model"),
    (SMALL_STUDY.replace('responses = ["rms_zs",', 'responses = ["rms_z2_acc_wk",'),
     "surrogates.responses[0]: unknown response 'rms_z2_acc_wk'; valid: rms_zs, "),
]


@pytest.mark.parametrize("text, fragment", BAD_INPUTS, ids=[f"bad{i:02d}" for i in range(len(BAD_INPUTS))])
def test_bad_study_files_exit_2_naming_the_field(workdir, capsys, text, fragment):
    study = write_study(workdir, text)
    assert main(["run", str(study), "--quiet"]) == 2
    err = capsys.readouterr().err
    lines = [line for line in err.splitlines() if line.strip()]
    assert len(lines) == 1 and fragment in lines[0], err
    assert "Traceback" not in err
    # Nothing half-written: no store, no run, no output folder.
    assert not (workdir / "mlflow.db").exists()
    assert not (workdir / "doeflow-out").exists()


def test_a_metric_name_mlflow_refuses_is_logged_with_underscores(workdir):
    text = BRANIN_STUDY.replace("toy_models:branin", "toy_models:branin_with_odd_names").replace(
        "[optimizer.direct]\nmaxiter = 60\nn_starts = 3", "[optimizer.direct]\nenabled = false")
    assert main(["run", str(write_study(workdir, text)), "--quiet", "--no-report"]) == 0
    results = json.loads((workdir / "doeflow-out" / "branin" / "results.json").read_text())
    optimum = results["designs"]["optimal-branin"]
    assert optimum["metrics"]["peak(der[x1])"] == pytest.approx(abs(optimum["params"]["x1"]))  # kept as named
    logged = sqlite_client(workdir).get_run(results["mlflow"]["run_id"]).data.metrics
    assert logged["optimal-branin.peak_der_x1__"] == pytest.approx(abs(optimum["params"]["x1"]))
    assert not [k for k in logged if "(" in k or "[" in k]


def test_a_folder_another_run_works_in_is_refused_and_left_as_it_is(workdir, capsys):
    from doeflow.pipelines.store import FolderLock

    study = write_study(workdir, BRANIN_STUDY)
    state_dir = workdir / "doeflow-out" / "branin" / ".doeflow"
    state_dir.mkdir(parents=True)
    other = FolderLock.take(state_dir)  # as a run started a moment earlier holds it
    assert isinstance(other, FolderLock)
    try:
        assert main(["run", str(study), "--quiet", "--no-report"]) == 2
        err = capsys.readouterr().err
        assert f"is in use by another doeflow run (process {os.getpid()})" in err and "Traceback" not in err
        assert sorted(p.name for p in state_dir.iterdir()) == ["lock"]  # no state, no points
        # Nor may --overwrite delete the folder under the run that works in it.
        assert main(["run", str(study), "--quiet", "--no-report", "--overwrite"]) == 2
        err = capsys.readouterr().err
        assert f"--overwrite: {Path('doeflow-out') / 'branin'} is in use by another doeflow run (process {os.getpid()})" in err
        assert sorted(p.name for p in state_dir.iterdir()) == ["lock"]
        if (workdir / "mlflow.db").exists():
            assert not sqlite_client(workdir).search_runs([e.experiment_id for e in
                                                          sqlite_client(workdir).search_experiments()])
    finally:
        other.release()
    assert main(["run", str(study), "--quiet", "--no-report"]) == 0  # free again
    assert json.loads((state_dir / "state.json").read_text())["status"] == "FINISHED"
    # The lock went with the run that held it.
    again = FolderLock.take(state_dir)
    assert isinstance(again, FolderLock)
    # A forked child (a worker) holds no copy: the folder is free once this process lets go.
    ready, started = os.pipe()
    child = os.fork()
    if child == 0:  # its fork hooks have run once its own code runs
        os.write(started, b"1")
        time.sleep(30)
        os._exit(0)
    try:
        assert os.read(ready, 1) == b"1"
        again.release()
        free = FolderLock.take(state_dir)
        assert isinstance(free, FolderLock), free
        free.release()
    finally:
        os.kill(child, signal.SIGKILL)
        os.waitpid(child, 0)
        os.close(ready)
        os.close(started)


@pytest.mark.parametrize("model, fragment", [
    ("undeclared_error", "a metric may not be named 'error'"),
    ("undeclared_echo", "returned a metric with the name of a factor (x1)"),
])
def test_a_metric_named_like_a_table_column_fails_the_study_saying_so(workdir, capsys, model, fragment):
    # Undeclared metrics are known only once the model runs.
    study = write_study(workdir, BRANIN_STUDY.replace("toy_models:branin", f"toy_models:{model}"))
    assert main(["run", str(study), "--quiet"]) == 1
    err = capsys.readouterr().err
    assert fragment in err and "Traceback" not in err
    assert not (workdir / "doeflow-out" / "branin" / "results.json").exists()


@pytest.mark.parametrize(
    "args, fragment",
    [
        (["--executor", "spark"], "--executor: unknown value 'spark'"),
        (["--workers", "0"], "--workers: must be >= 1"),
        (["--dask-address", "tcp://127.0.0.1:8786"], "--dask-address: applies only with --executor dask"),
        (["--workers", "2"], "--workers: applies only with --executor process or dask"),
    ],
)
def test_bad_flags_exit_2(workdir, capsys, args, fragment):
    study = write_study(workdir, SMALL_STUDY)
    assert main(["run", str(study), "--quiet", *args]) == 2
    assert fragment in capsys.readouterr().err
    assert not (workdir / "mlflow.db").exists()


def test_missing_study_file_and_subprocess_exit_code(workdir, capsys):
    result = run_doeflow("run", "no-such.toml", cwd=workdir)
    assert result.returncode == 2 and "no-such.toml: no such study file" in result.stderr
    assert "Traceback" not in result.stderr
    (workdir / "studies").mkdir()
    write_study(workdir / "studies", SMALL_STUDY, "small.toml")
    assert main(["run", str(workdir / "studies")]) == 2  # a folder: say so, and what it holds
    assert main(["validate", str(workdir / "studies")]) == 2
    assert capsys.readouterr().err.count("studies: is a folder, not a study file; it holds small.toml") == 2
    assert not (workdir / "doeflow-out").exists()


def test_unreachable_tracking_server_fails_before_any_simulation(workdir):
    study = write_study(workdir, SMALL_STUDY)
    port = free_port()  # nothing listens there
    result = run_doeflow("run", str(study), "--tracking-uri", f"http://127.0.0.1:{port}", cwd=workdir)
    assert result.returncode == 1
    lines = [line for line in result.stderr.splitlines() if line.strip()]
    assert len(lines) == 1 and "unreachable" in lines[0] and str(port) in lines[0]
    assert not (workdir / "doeflow-out").exists()  # nothing written, nothing simulated


@pytest.mark.parametrize("uri, field", [("bogus://somewhere", "--tracking-uri"), ("mlfow:x", "MLFLOW_TRACKING_URI")])
def test_a_tracking_uri_of_no_known_store_is_an_input_error_before_anything_is_written(workdir, uri, field):
    study = write_study(workdir, SMALL_STUDY)
    args, env = (["--tracking-uri", uri], {}) if field == "--tracking-uri" else ([], {"MLFLOW_TRACKING_URI": uri})
    result = run_doeflow("run", str(study), *args, cwd=workdir, env=env)
    assert result.returncode == 2
    lines = [line for line in result.stderr.splitlines() if line.strip()]
    assert len(lines) == 1 and lines[0].startswith(f"doeflow: error: {field}: unknown store scheme"), lines
    assert "sqlite, postgresql" in lines[0]
    assert not (workdir / "doeflow-out").exists() and not any(workdir.glob("*.db"))


def _missing_database_driver() -> str:
    """A SQLAlchemy database URI whose Python driver is not installed here."""
    import importlib.util

    for uri, module in (("postgresql+pg8000", "pg8000"), ("mysql+pymysql", "pymysql"),
                        ("postgresql+psycopg2", "psycopg2"), ("mssql+pymssql", "pymssql")):
        if importlib.util.find_spec(module) is None:
            return f"{uri}://user@127.0.0.1:1/db"
    raise AssertionError("every candidate database driver is installed: add one that is not")


def test_a_database_store_without_its_driver_fails_before_anything_is_written(workdir):
    study = write_study(workdir, SMALL_STUDY)
    uri = _missing_database_driver()
    result = run_doeflow("run", str(study), "--tracking-uri", uri, cwd=workdir)
    assert result.returncode == 1
    lines = [line for line in result.stderr.splitlines() if line.strip()]
    driver = uri.split("+", 1)[1].split(":", 1)[0]
    assert len(lines) == 1 and lines[0].startswith("doeflow: error: --tracking-uri: the "), lines
    assert f"needs the Python driver '{driver}', which is not installed" in lines[0]
    assert not (workdir / "doeflow-out").exists() and not any(workdir.glob("*.db"))
    # A driver SQLAlchemy does not know is bad input.
    result = run_doeflow("run", str(study), "--tracking-uri", "postgresql+nonsense://x/db", cwd=workdir)
    assert result.returncode == 2 and "no database driver 'postgresql+nonsense'" in result.stderr


@pytest.mark.parametrize("out", ["a-file", "a-file/inside"])
def test_an_output_folder_that_cannot_be_made_is_an_input_error_before_anything_is_written(workdir, capsys, out):
    study = write_study(workdir, SMALL_STUDY)
    (workdir / "a-file").write_text("not a folder")
    assert main(["run", str(study), "--quiet", "--out", out]) == 2
    lines = [line for line in capsys.readouterr().err.splitlines() if line.strip()]
    assert lines == [f"doeflow: error: --out: {workdir / 'a-file'} is a file, not a folder; choose another --out"]
    assert not (workdir / "mlflow.db").exists() and (workdir / "a-file").read_text() == "not a folder"


# ---------------------------------------------------------------------------- other commands


def test_validate_and_simulate_with_a_study(workdir, capsys):
    assert main(["validate", str(FLAGSHIP)]) == 0
    out = capsys.readouterr().out
    assert "valid" in out and "columns 1, 2, 5, 9" in out
    assert main(["simulate", "--study", str(FLAGSHIP), "--set", "b=20", "--json"]) == 0
    payload = json.loads(capsys.readouterr().out)
    assert payload["layout"] == "parallel" and payload["road"]["kind"] == "half-sine"
    assert payload["params"]["ms"] == 63.0
    # The study's parallel design through simulate equals the pipeline's model.
    assert payload["metrics"]["rms_zs"] == pytest.approx(0.005371065, rel=1e-6)
    assert not any("outside" in note for note in payload["notes"])
    # A point the study could not choose is simulated as asked, and said to be one.
    assert main(["simulate", "--study", str(FLAGSHIP), "--set", "b=40", "--json"]) == 0
    payload = json.loads(capsys.readouterr().out)
    assert payload["params"]["b"] == 40.0
    assert "b = 40 is outside the study's range [5, 35]" in payload["notes"]
    assert not (workdir / "mlflow.db").exists()


def test_point_runs_log_one_child_per_doe_point(workdir):
    study = write_study(workdir, BRANIN_STUDY.replace("[optimizer]", "[tracking]\npoint_runs = true\n\n[optimizer]"))
    assert main(["run", str(study), "--quiet", "--no-report"]) == 0
    results = read_results(workdir / "doeflow-out" / "branin")
    client = sqlite_client(workdir)
    children = client.search_runs([results["mlflow"]["experiment_id"]],
                                  f"tags.mlflow.parentRunId = '{results['mlflow']['run_id']}'")
    points = [c for c in children if c.data.tags.get("doeflow.kind") == "doe-point"]
    assert len(points) == 40
    assert all("branin" in c.data.metrics for c in points)


def test_the_summary_says_when_a_surrogate_is_saturated(workdir, capsys):
    # Six runs for the six terms of a quadratic in two factors: R^2 = 1 by construction, no Q^2.
    text = BRANIN_STUDY.replace("n = 40", "n = 6").replace('kinds = ["gp", "quadratic"]\nuse = "gp"',
                                                           'kinds = ["quadratic"]').replace(
        "[optimizer.direct]\nmaxiter = 60\nn_starts = 3", "[optimizer.direct]\nenabled = false")
    assert main(["run", str(write_study(workdir, text)), "--no-report"]) == 0
    lines = [line for line in capsys.readouterr().out.splitlines() if line.strip().startswith(("branin ", "distance "))]
    assert len(lines) == 2 and all(line.endswith("(saturated: 6 terms on 6 runs)") for line in lines), lines
    assert all(" / n/a / " in line for line in lines)
    text = text.replace("n = 6\ncriterion", "n = 9\ncriterion")
    assert main(["run", str(write_study(workdir, text)), "--no-report", "--out", "nine"]) == 0
    assert "saturated" not in capsys.readouterr().out


@pytest.mark.parametrize("args, fragment", [
    (["--workers", "0"], "--workers: must be >= 1, got 0"),
    (["--port", "0"], "--port: must be between 1 and 65535, got 0"),
])
def test_bad_ui_flags_exit_2_before_any_server_starts(workdir, capsys, args, fragment):
    assert main(["ui", *args]) == 2
    assert fragment in capsys.readouterr().err
    assert not (workdir / "mlflow.db").exists()


def test_ui_on_a_port_another_program_listens_on_exits_2_at_once(workdir, capsys):
    import socket

    with socket.socket() as other:
        other.bind(("127.0.0.1", 0))
        other.listen()
        port = other.getsockname()[1]
        start = time.monotonic()
        assert main(["ui", "--port", str(port)]) == 2
        assert time.monotonic() - start < 5  # not after the server's start-up
    assert f"--port: {port} on 127.0.0.1 is in use by another program" in capsys.readouterr().err
    assert not (workdir / "mlflow.db").exists()


@pytest.mark.slow
def test_ui_serves_the_default_store_on_loopback_and_stops_on_sigterm(workdir):
    import signal
    import socket
    import urllib.request

    from tests.conftest import descendants, living

    study = write_study(workdir, BRANIN_STUDY)
    assert main(["run", str(study), "--quiet", "--no-report"]) == 0
    experiment_id = read_results(workdir / "doeflow-out" / "branin")["mlflow"]["experiment_id"]
    port = free_port()
    env = dict(os.environ, PYTHONPATH=str(ROOT), MLFLOW_DISABLE_TELEMETRY="true")
    process = subprocess.Popen([sys.executable, "-m", "doeflow.pipelines.cli", "ui", "--port", str(port)], cwd=workdir,
                               env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    import threading

    lines: list[str] = []
    reader = threading.Thread(target=lambda: lines.extend(iter(process.stderr.readline, "")), daemon=True)
    reader.start()
    try:
        deadline = time.time() + 120
        status = None
        while time.time() < deadline and status != 200:
            try:
                with urllib.request.urlopen(f"http://127.0.0.1:{port}/health", timeout=2) as r:
                    status = r.status
            except OSError:
                time.sleep(0.5)
        assert status == 200
        address = f"MLflow UI on http://127.0.0.1:{port}"
        deadline = time.time() + 30
        while time.time() < deadline and not any(address in line for line in lines):
            time.sleep(0.2)
        assert any(address in line for line in lines), "the address is printed once /health answers"
        # With the study's runs page: a new browser would open the experiment in MLflow's GenAI view.
        deadline = time.time() + 10
        page = f"http://127.0.0.1:{port}/#/experiments/{experiment_id}/runs"
        while time.time() < deadline and not any(line.split() == ["branin", page] for line in lines):
            time.sleep(0.2)
        assert any(line.split() == ["branin", page] for line in lines), lines
        server = descendants(process.pid)
        assert server, "the MLflow server runs as a child of doeflow ui"
        # One request worker and no job runner: the server and uvicorn, not MLflow's default
        # sixteen processes (four workers, eight job consumers and their parents).
        assert len(server) <= 3, server
        process.send_signal(signal.SIGTERM)
        signalled = time.monotonic()
        assert process.wait(timeout=30) == 0
        # As soon as the server has shut down (about a second), not after the kill's grace.
        assert time.monotonic() - signalled < 8, time.monotonic() - signalled
        # The server and its workers are gone, and the port is free again.
        deadline = time.time() + 15
        while time.time() < deadline and living(server):
            time.sleep(0.2)
        assert not living(server)
        with socket.socket() as s:
            # SO_REUSEADDR: connections of the /health probe may linger in TIME_WAIT on this
            # port for a minute; a server still listening on it makes the bind fail all the same.
            s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
            s.bind(("127.0.0.1", port))
            s.listen()
    finally:
        if process.poll() is None:
            process.kill()
            process.wait(timeout=30)
