"""Numbers a user can trust: scale-aware errors, reports that never abort a study."""

from __future__ import annotations

import json

import pytest

from doeflow.pipelines.cli import main
from tests.conftest import write_study

BOWL_STUDY = """
[study]
name = "bowl"
seed = 2

[simulator]
model = "python:tests.toy_models:bowl"

[factors]
x = { low = -2, high = 3 }
y = { low = -4, high = 1 }

[doe]
kind = "full-factorial"
levels = 4

[surrogates]
responses = ["f", "g"]
kinds = ["quadratic"]

[objectives.f]
constraints = [{ response = "g", lower = 0.0 }]

[optimizer]
n_starts = 4

[optimizer.refine]
max_iter = 2
tolerance = 0.001

[optimizer.direct]
enabled = false
"""


def _results(workdir):
    return json.loads((workdir / "doeflow-out" / "bowl" / "results.json").read_text())


def test_an_optimum_of_zero_with_an_active_constraint_is_confirmed(workdir, capsys):
    assert main(["run", str(write_study(workdir, BOWL_STUDY)), "--quiet"]) == 0
    results = _results(workdir)
    optimum = results["designs"]["optimal-f"]
    opt = optimum["optimizer"]
    assert opt["success"], opt["message"]
    assert optimum["metrics"]["f"] == pytest.approx(0.0, abs=1e-9)
    # Errors on the response's range (f spans ~0..25 over the DOE), never on the value 0.
    assert opt["confirmation_scale"]["f"] > 1.0
    assert opt["confirmation_error"]["f"] < 1e-6 and opt["confirmation_absolute_error"]["f"] < 1e-6
    assert opt["refinement"]["converged"] and opt["refinement"]["points_added"] == 0
    (check,) = opt["constraint_check"]
    assert check["satisfied"] and check["relative"] <= check["tolerance"]
    assert check["scale"] >= 1.0 and check["absolute"] < 1e-9
    assert (workdir / "doeflow-out" / "bowl" / "report.html").exists()


def test_an_infeasible_optimum_names_the_worst_constraint_with_its_scale(workdir):
    text = BOWL_STUDY.replace('constraints = [{ response = "g", lower = 0.0 }]',
                              'constraints = [{ response = "g", lower = 0.0 }, { response = "f", lower = 100.0 }]')
    assert main(["run", str(write_study(workdir, text)), "--quiet", "--no-report"]) == 0
    opt = _results(workdir)["designs"]["optimal-f"]["optimizer"]
    assert not opt["success"]
    assert "f >= 100" in opt["message"] and "scale" in opt["message"]


def test_a_failing_figure_is_left_out_and_the_study_finishes(workdir, monkeypatch):
    from doeflow import reports

    def broken(results, tables):
        raise RuntimeError("injected figure failure")

    monkeypatch.setitem(reports.FIGURES, "parity", broken)
    assert main(["run", str(write_study(workdir, BOWL_STUDY)), "--quiet"]) == 0
    results = _results(workdir)
    assert any("figure parity left out" in w and "injected" in w for w in results["warnings"])
    html = (workdir / "doeflow-out" / "bowl" / "report.html").read_text()
    assert "figure parity left out" in html
    state = json.loads((workdir / "doeflow-out" / "bowl" / ".doeflow" / "state.json").read_text())
    assert state["status"] == "FINISHED"
    from mlflow.tracking import MlflowClient

    client = MlflowClient(f"sqlite:///{workdir / 'mlflow.db'}")
    assert client.get_run(state["run_id"]).info.status == "FINISHED"


def test_an_unexpected_error_is_one_line_exit_1_and_a_failed_run_with_its_reason(workdir, monkeypatch, capsys):
    from mlflow.tracking import MlflowClient

    from doeflow.pipelines.stages.fit import FitStage

    def broken(self, ctx, inputs):
        raise RuntimeError("the lasso path gave no support\nwith a defined leave-one-out error")

    monkeypatch.setattr(FitStage, "run", broken)
    monkeypatch.delenv("DOEFLOW_DEBUG", raising=False)
    assert main(["run", str(write_study(workdir, BOWL_STUDY)), "--quiet"]) == 1
    err = capsys.readouterr().err
    lines = [line for line in err.splitlines() if line.strip()]
    assert len(lines) == 1 and "Traceback" not in err
    assert lines[0].startswith("doeflow: internal error: RuntimeError: the lasso path")
    assert "DOEFLOW_DEBUG=1 shows the traceback" in lines[0]
    state = json.loads((workdir / "doeflow-out" / "bowl" / ".doeflow" / "state.json").read_text())
    run = MlflowClient(f"sqlite:///{workdir / 'mlflow.db'}").get_run(state["run_id"])
    assert run.info.status == "FAILED" and state["status"] == "FAILED"
    assert run.data.tags["doeflow.error"].startswith("RuntimeError: the lasso path")
