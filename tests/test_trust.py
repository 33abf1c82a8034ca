"""Numbers a user can trust: scale-aware errors, reports that never abort a study."""

from __future__ import annotations

import json

import numpy as np
import pandas as pd
import pytest

from doeflow.pipelines.cli import main
from tests.conftest import quarter_car_study, square_study, write_study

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
    anova = {row["term"]: row for row in results["surrogates"]["f"]["quadratic"]["anova"]}
    assert {"Model", "Residual", "Total"} <= set(anova) and "Type III" in results["surrogates"]["f"]["quadratic"]["anova_type"]
    assert anova["Model"]["sum_sq"] == pytest.approx(anova["Total"]["sum_sq"], rel=1e-9)  # f is exactly quadratic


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


def test_a_response_constant_over_the_runs_draws_every_figure(workdir):
    # A base strut has no inerter: its force is 0 at every run, so every coefficient of its
    # polynomial is 0 with a standard error of 0, and no t exists (null in the results).
    text = quarter_car_study("constant", simulator='layout = "base"', doe='kind = "ccd"', surrogates="",
                             constraints='[{ response = "rms_inerter_force", upper = 10 }]')
    assert main(["run", str(write_study(workdir, text)), "--quiet"]) == 0
    results = json.loads((workdir / "doeflow-out" / "constant" / "results.json").read_text())
    rows = results["surrogates"]["rms_inerter_force"]["quadratic"]["coefficients"]
    assert rows and all(r["estimate"] == 0 and r["t_value"] is None for r in rows)
    assert not [w for w in results["warnings"] if "left out" in w], results["warnings"]
    # Said once, instead of the GP's hyperparameters at their bounds, which follow from it.
    assert "rms_inerter_force is constant over the runs (0): every surrogate of it is that constant" in results["warnings"]
    assert not [w for w in results["warnings"] if "for rms_inerter_force" in w or "rms_inerter_force:" in w]
    assert results["surrogates"]["rms_inerter_force"]["gp"]["fitted"]["predicted"] == pytest.approx([0.0] * 9, abs=1e-9)
    html = (workdir / "doeflow-out" / "constant" / "report.html").read_text()
    assert 'alt="effects_pareto"' in html and "left out" not in html


MODEL_V1 = '''
PARAMETERS = {"x": 0.0, "y": 0.0}


def f(params):
    return {"f": (params["x"] - 0.5) ** 2 + params["y"] ** 2, "g": params["x"] + params["y"]}


f.METRICS = ("f", "g")
'''

EDITED_STUDY = """
[study]
name = "edited"

[simulator]
model = "python:edited_model:f"

[factors]
x = { low = -1, high = 1 }
y = { low = -1, high = 1 }

[doe]
kind = "full-factorial"
levels = 3

[surrogates]
kinds = ["quadratic"]

[objectives.f]
constraints = [{ response = "g", upper = 1.0 }]

[optimizer.refine]
enabled = false

[optimizer.direct]
enabled = false
"""


def _cli(workdir, *args):
    import os
    import subprocess
    import sys

    from tests.conftest import ROOT

    env = dict(os.environ, PYTHONPATH=os.pathsep.join([str(ROOT), str(workdir)]), MLFLOW_DISABLE_TELEMETRY="true")
    env.pop("MLFLOW_TRACKING_URI", None)
    return subprocess.run([sys.executable, "-m", "doeflow.pipelines.cli", *args], cwd=workdir, env=env,
                          capture_output=True, text=True, timeout=300)


@pytest.mark.parametrize("edited", ["edited_model.py", "edited_helper.py", "offset.txt"])
def test_resume_after_editing_a_python_model_never_mixes_its_results(workdir, edited):
    import pandas as pd

    # The model imports a module of its own folder (inside the function, as some do) and
    # reads a data file it declares: an edit of any of them is an edit of the model.
    files = {"edited_model.py": MODEL_V1.replace('params["y"] ** 2,', 'params["y"] ** 2 + _offset(),') + (
                 "\n\ndef _offset():\n    from pathlib import Path\n\n    from edited_helper import OFFSET\n\n"
                 "    return OFFSET + float(Path(__file__).with_name('offset.txt').read_text())\n\n\n"
                 "f.DATA_FILES = ['offset.txt']\n"),
             "edited_helper.py": "OFFSET = 0.0\n", "offset.txt": "0.0\n"}
    for name, text in files.items():
        (workdir / name).write_text(text)
    study = write_study(workdir, EDITED_STUDY)
    first = _cli(workdir, "run", str(study), "--quiet", "--no-report")
    assert first.returncode == 0, first.stderr
    out = workdir / "doeflow-out" / "edited"
    before = pd.read_csv(out / "design.csv")
    if edited == "edited_model.py":
        (workdir / edited).write_text(files[edited].replace("+ _offset(),", "+ _offset() + 1.0,"))
    elif edited == "edited_helper.py":
        (workdir / edited).write_text("OFFSET = 1.0\n")
    else:
        (workdir / edited).write_text("1.0\n")
    second = _cli(workdir, "run", str(study), "--quiet", "--no-report", "--resume")
    assert second.returncode == 0, second.stderr
    assert "changed since the run started" in second.stderr and "stored point(s) are not reused" in second.stderr
    after = pd.read_csv(out / "design.csv")
    # Every point comes from the edited model: f is larger by exactly 1 everywhere.
    assert len(after) == len(before) == 9
    assert (after["f"] - before["f"]).round(12).eq(1.0).all()
    results = json.loads((out / "results.json").read_text())
    assert results["simulations"]["cached"] == 0 and results["simulations"]["simulated"] >= 9
    assert any("changed since the run started" in w for w in results["warnings"])


def test_a_declared_data_file_that_cannot_be_read_is_an_input_error(workdir):
    # In a process of its own: a module imported here would stay imported for later tests.
    (workdir / "mapped_model.py").write_text(MODEL_V1 + "\nf.DATA_FILES = ['tables/tyre_map.csv']\n")
    study = write_study(workdir, EDITED_STUDY.replace("python:edited_model:f", "python:mapped_model:f"))
    run = _cli(workdir, "run", str(study), "--quiet", "--no-report")
    assert run.returncode == 2, run.stderr
    assert ("simulator.model: the data file 'tables/tyre_map.csv' the model declares (DATA_FILES) cannot be read"
            in run.stderr) and "Traceback" not in run.stderr
    assert not (workdir / "doeflow-out" / "edited").exists()


@pytest.mark.parametrize("declared", ["'tyre_map.csv'", "3", "['tyre_map.csv', 7]"])
def test_data_files_must_be_a_list_of_paths(workdir, monkeypatch, declared):
    from doeflow.errors import ConfigError
    from doeflow.simulators import make_simulator

    name = f"declared_{abs(hash(declared))}_model"  # a module of its own per case
    (workdir / f"{name}.py").write_text(MODEL_V1 + f"\nf.DATA_FILES = {declared}\n")
    monkeypatch.syspath_prepend(str(workdir))
    with pytest.raises(ConfigError, match=r"simulator\.model: DATA_FILES must be a list of file paths"):
        make_simulator(f"python:{name}:f")


@pytest.mark.parametrize("model", ["built-in", "python"])
def test_resume_after_a_doeflow_upgrade_simulates_a_built_in_model_again(workdir, monkeypatch, capsys, model):
    import doeflow
    import doeflow.pipelines.runner as runner

    # A built-in model is doeflow's code, so a new version may compute it differently; a
    # python: model is the user's, whose own source hash says whether it changed.
    (workdir / "edited_model.py").write_text(MODEL_V1)
    study = write_study(workdir, quarter_car_study("upgraded") if model == "built-in" else EDITED_STUDY)
    monkeypatch.syspath_prepend(str(workdir))
    assert main(["run", str(study), "--quiet", "--no-report"]) == 0
    out = workdir / "doeflow-out" / ("upgraded" if model == "built-in" else "edited")
    first = json.loads((out / "results.json").read_text())["simulations"]
    capsys.readouterr()
    upgraded = f"{doeflow.__version__}.post1"
    monkeypatch.setattr(doeflow, "__version__", upgraded, raising=False)
    monkeypatch.setattr(runner, "__version__", upgraded)
    assert main(["run", str(study), "--quiet", "--no-report", "--resume"]) == 0
    err = capsys.readouterr().err
    second = json.loads((out / "results.json").read_text())["simulations"]
    if model == "built-in":
        assert f"-> {upgraded}), and quarter-car is doeflow's code" in err and "are not reused" in err
        assert second["cached"] == 0 and second["simulated"] == first["simulated"] >= 9
    else:
        assert "not reused" not in err
        assert second["simulated"] == 0 and second["cached"] >= 9


def _write_bump(path, height: float, bom: bool = False) -> None:
    time = np.arange(0.0, 2.0, 0.01)
    profile = np.where((time > 0.5) & (time < 0.6), height * np.sin(np.pi * (time - 0.5) / 0.1), 0.0)
    text = "time,height\n" + "".join(f"{t:.2f},{h:.9f}\n" for t, h in zip(time, profile))
    path.write_text(("\ufeff" if bom else "") + text, encoding="utf-8")


def test_resume_after_the_road_file_changed_simulates_again(workdir, capsys):
    # A measured profile is part of the model: its file's digest is in every point's key.
    _write_bump(workdir / "road.csv", 0.04)
    study = write_study(workdir, quarter_car_study("measured", simulator='[simulator.road]\nkind = "csv"\n'
                                                   'path = "road.csv"'))
    assert main(["run", str(study), "--quiet", "--no-report"]) == 0
    out = workdir / "doeflow-out" / "measured"
    first = pd.read_csv(out / "design.csv")
    capsys.readouterr()
    _write_bump(workdir / "road.csv", 0.08, bom=True)  # twice as high, saved with a byte-order mark
    assert main(["run", str(study), "--quiet", "--no-report", "--resume"]) == 0
    err = capsys.readouterr().err
    assert "the road profile file of quarter-car changed since the run started" in err and "not reused" in err
    results = json.loads((out / "results.json").read_text())
    assert results["simulations"]["cached"] == 0 and results["simulations"]["simulated"] >= 9
    # A linear model from rest: twice the road, twice every RMS value (the file's heights
    # are rounded to 1e-9 m).
    second = pd.read_csv(out / "design.csv")
    for metric in ("rms_zs", "rms_tire_deflection", "rms_suspension_deflection"):
        np.testing.assert_allclose(second[metric], 2 * first[metric], rtol=1e-6)


def test_a_measured_road_is_found_beside_its_study_file(workdir, capsys):
    from doeflow.simulators import QuarterCar

    folder = workdir / "project"  # the study is run from another folder
    folder.mkdir()
    _write_bump(folder / "road.csv", 0.04)
    road = '[simulator.road]\nkind = "csv"\npath = "{}"'
    study = write_study(folder, quarter_car_study("beside", simulator=road.format("road.csv")))
    assert main(["run", str(study), "--quiet", "--no-report"]) == 0
    design = pd.read_csv(workdir / "doeflow-out" / "beside" / "design.csv")
    car = QuarterCar(road={"kind": "csv", "path": str(folder / "road.csv")}, t_end=1.5)
    np.testing.assert_allclose(design["rms_zs"], car.simulate_many(design[["k", "c"]])["rms_zs"], rtol=1e-12)
    capsys.readouterr()
    missing = write_study(folder, quarter_car_study("missing", simulator=road.format("nowhere.csv")), "missing.toml")
    assert main(["validate", str(missing)]) == 2
    assert "simulator.road.path: no such file: nowhere.csv" in capsys.readouterr().err


def test_a_worker_refuses_a_road_file_that_changed_under_the_study(workdir):
    from doeflow.errors import SimulationError
    from doeflow.pipelines import executors
    from doeflow.simulators import make_simulator

    _write_bump(workdir / "road.csv", 0.04)
    settings = {"road": {"kind": "csv", "path": str(workdir / "road.csv")}, "t_end": 1.5}
    spec = executors.simulator_spec("quarter-car", settings, make_simulator("quarter-car", **settings).settings())
    rows = [{"k": 24000.0, "c": 1200.0}]
    before = executors.simulate_chunk(spec, rows)
    assert before.errors == (None,)
    _write_bump(workdir / "road.csv", 0.05)  # edited while the study runs
    # A worker's model holds the profile it read, the one the points' keys name ...
    np.testing.assert_array_equal(executors.simulate_chunk(spec, rows).values, before.values)
    # ... and a worker started now would read another: it refuses.
    executors._simulator.cache_clear()  # noqa: SLF001 - a fresh worker process
    with pytest.raises(SimulationError, match="a file it reads changed while the study ran"):
        executors.simulate_chunk(spec, rows)
    # The next study reads the new file: a new spec, a new model in a long-lived worker.
    spec = executors.simulator_spec("quarter-car", settings, make_simulator("quarter-car", **settings).settings())
    after = executors.simulate_chunk(spec, rows)
    timed = [i for i, name in enumerate(before.names) if name.startswith(("rms_", "peak_"))]  # h2_*: not the profile's
    np.testing.assert_allclose(after.values[:, timed], before.values[:, timed] * 1.25, rtol=1e-6)


def test_a_study_refuses_points_of_a_road_file_that_changed_while_it_ran(workdir):
    from doeflow.errors import StudyError
    from doeflow.pipelines.executors import file_digests, make_executor
    from doeflow.pipelines.simulation import SimulationService
    from doeflow.pipelines.stages.base import variant_of
    from doeflow.pipelines.store import PointStore
    from doeflow.simulators import make_simulator

    _write_bump(workdir / "road.csv", 0.04)
    settings = {"road": {"kind": "csv", "path": str(workdir / "road.csv")}, "t_end": 1.5}
    started = make_simulator("quarter-car", **settings)  # the model as the study started
    rows = [{"k": 24000.0, "c": 1200.0, "b": 20.0, "kt": 70000.0, "ms": 63.0, "mu": 12.0, "k1": 48000.0,
             "k2": 48000.0}]
    with make_executor("serial") as executor:
        service = SimulationService(PointStore(workdir / "points.jsonl"), executor,
                                    files=file_digests(started.settings()))
        (first,) = service.run(variant_of(started, settings), rows, "doe")
        assert first.ok
        _write_bump(workdir / "road.csv", 0.05)
        # A later stage builds the model again (another layout, the compared designs): from
        # the edited file it is another model, refused before anything is simulated.
        rebuilt = make_simulator("quarter-car", **settings)
        with pytest.raises(StudyError, match=r"compare: a file quarter-car reads changed while the study ran "
                                             r"\(road_sha256 "):
            service.run(variant_of(rebuilt, settings), rows, "compare")
        assert service.counts["simulated"] == 1


TILTED_STUDY = """
[study]
name = "tilted"

[simulator]
model = "python:tests.toy_models:tilted"

[factors]
x = { low = -1, high = 1 }
y = { low = -1, high = 1 }
z = { low = -1, high = 1 }

[doe]
DOE

[surrogates]
kinds = ["quadratic"]

[objectives.f]

[optimizer.refine]
enabled = false

[optimizer.direct]
enabled = false
"""


@pytest.mark.parametrize("doe", ['kind = "box-behnken"\ncenter = 3', 'kind = "full-factorial"\nlevels = 3'])
def test_an_optimum_where_the_design_has_no_run_is_named_hidden_extrapolation(workdir, capsys, doe):
    from doeflow.doe import DesignSpace, PolynomialModel, make_design

    # min x + y + z: the corner (-1, -1, -1), which a 3-level factorial has as a run and a
    # Box-Behnken design has not. The leverage's oracle: NumPy's (X'X)^-1 of the quadratic.
    assert main(["run", str(write_study(workdir, TILTED_STUDY.replace("DOE", doe))), "--no-report"]) == 0
    out = capsys.readouterr().out
    results = json.loads((workdir / "doeflow-out" / "tilted" / "results.json").read_text())
    optimum = results["designs"]["optimal-f"]
    assert [optimum["params"][n] for n in "xyz"] == pytest.approx([-1, -1, -1], abs=1e-6)
    space = DesignSpace.from_bounds({n: (-1, 1) for n in "xyz"})
    kind, _, option = doe.partition("\n")
    U = make_design(space, kind.split('"')[1], **{option.split(" = ")[0]: int(option.split(" = ")[1])}).coded
    M = PolynomialModel("quadratic", 3).matrix(U)
    corner = PolynomialModel("quadratic", 3).matrix(-np.ones((1, 3)))[0]
    inverse = np.linalg.inv(M.T @ M)
    runs = np.einsum("ij,jk,ik->i", M, inverse, M)
    extrapolation = optimum["optimizer"]["extrapolation"]
    assert extrapolation["leverage"] == pytest.approx(corner @ inverse @ corner, rel=1e-6)
    assert extrapolation["max_design_leverage"] == pytest.approx(runs.max(), rel=1e-9)
    named = any("optimal-f: hidden extrapolation" in w for w in results["warnings"])
    outside = "box-behnken" in doe
    assert extrapolation["outside"] is outside and named is outside and ("hidden extrapolation" in out) is outside


def test_front_points_where_the_design_has_no_run_are_named_hidden_extrapolation(workdir):
    from doeflow.doe import DesignSpace, PolynomialModel, make_design

    text = TILTED_STUDY.replace("DOE", 'kind = "box-behnken"\ncenter = 3').replace(
        "[objectives.f]", '[objectives.f]\n\n[objectives.far]\n\n[alpha_sweep]\nobjectives = ["f", "far"]\nalphas = 5')
    assert main(["run", str(write_study(workdir, text)), "--quiet", "--no-report"]) == 0
    results = json.loads((workdir / "doeflow-out" / "tilted" / "results.json").read_text())
    space = DesignSpace.from_bounds({n: (-1, 1) for n in "xyz"})
    model = PolynomialModel("quadratic", 3)
    M = model.matrix(make_design(space, "box-behnken", center=3).coded)
    inverse = np.linalg.inv(M.T @ M)
    largest = np.einsum("ij,jk,ik->i", M, inverse, M).max()
    front = [p for p in results["alpha_sweep"] if p["success"] and not p["dominated"] and p["duplicate_of"] is None]
    rows = model.matrix(np.array([[p["params"][n] for n in "xyz"] for p in front]))
    outside = [p["alpha"] for p, h in zip(front, np.einsum("ij,jk,ik->i", rows, inverse, rows)) if h > largest]
    assert 0.0 in outside and 1.0 in outside  # the two corners
    (note,) = [n for n in results["alpha_sweep_summary"]["notes"] if n.startswith("hidden extrapolation")]
    assert f"alpha {', '.join(f'{v:g}' for v in outside)} lie outside" in note


@pytest.mark.slow
def test_a_resumed_run_logs_each_child_run_once(workdir):
    from mlflow.entities import ViewType
    from mlflow.tracking import MlflowClient

    (workdir / "edited_model.py").write_text(MODEL_V1)
    text = EDITED_STUDY + '\n[designs.centre]\nparams = { x = 0, y = 0 }\n\n[designs.corner]\nparams = { x = 1, y = 1 }\n'
    study = write_study(workdir, text)
    assert _cli(workdir, "run", str(study), "--quiet", "--no-report").returncode == 0
    state = json.loads((workdir / "doeflow-out" / "edited" / ".doeflow" / "state.json").read_text())
    # Force the tracking stage to run again, as after a crash between logging and finishing.
    (workdir / "doeflow-out" / "edited" / ".doeflow" / "stages" / "track.pkl").unlink()
    resumed = _cli(workdir, "run", str(study), "--quiet", "--no-report", "--resume")
    assert resumed.returncode == 0, resumed.stderr
    client = MlflowClient(f"sqlite:///{workdir / 'mlflow.db'}")
    run = client.get_run(state["run_id"])
    every = client.search_runs([run.info.experiment_id], f"tags.mlflow.parentRunId = '{run.info.run_id}'",
                               run_view_type=ViewType.ALL)
    names = [r.info.run_name for r in every]
    assert sorted(names) == sorted(set(names)) == ["centre", "corner", "optimal-f"]
    assert run.info.status == "FINISHED"


INFEASIBLE_STUDY = BOWL_STUDY.replace('[objectives.f]\nconstraints = [{ response = "g", lower = 0.0 }]', '''[objectives.f]
constraints = [{ response = "g", lower = 100.0 }]

[objectives.g]

[alpha_sweep]
objectives = ["f", "g"]
alphas = 3

[designs.base]
params = { x = 0, y = 0 }

[[reference]]
label = "f at the optimum vs base"
metric = "f"
design = "optimal-f"
baseline = "base"
published = 50.0''')


def test_an_infeasible_study_says_so_everywhere_and_still_exits_0(workdir, capsys):
    from mlflow.tracking import MlflowClient

    assert main(["run", str(write_study(workdir, INFEASIBLE_STUDY))]) == 0
    summary = capsys.readouterr().out
    results = _results(workdir)
    assert results["infeasible"] == ["optimal-f"]
    assert results["alpha_sweep"] == []
    assert "optimal-f" in results["alpha_sweep_summary"]["skipped"]
    assert "do not conflict" not in json.dumps(results["alpha_sweep_summary"])
    (row,) = results["references"]
    assert row["infeasible"] is True
    assert "INFEASIBLE: optimal-f" in summary and "(uses an infeasible optimum)" in summary
    html = (workdir / "doeflow-out" / "bowl" / "report.html").read_text()
    assert 'class="banner infeasible"' in html and "uses an infeasible optimum" in html
    state = json.loads((workdir / "doeflow-out" / "bowl" / ".doeflow" / "state.json").read_text())
    run = MlflowClient(f"sqlite:///{workdir / 'mlflow.db'}").get_run(state["run_id"])
    assert run.data.tags["doeflow.infeasible"] == "optimal-f" and run.info.status == "FINISHED"


def test_a_feasible_study_lists_no_infeasible_optimum(workdir):
    assert main(["run", str(write_study(workdir, BOWL_STUDY)), "--quiet", "--no-report"]) == 0
    assert _results(workdir)["infeasible"] == []


def test_gp_q2_on_a_subset_is_computed_on_that_subset(workdir):
    import numpy as np
    import pandas as pd
    from sklearn.gaussian_process import GaussianProcessRegressor

    from doeflow.pipelines.config import load_study
    from doeflow.pipelines.study import RunOptions, run_study
    from doeflow.pipelines.tracking import MemoryTracker
    from tests.conftest import BRANIN_STUDY

    # trend = "auto": the study's options reach the GP (the rebuilt GP below must match it).
    text = BRANIN_STUDY.replace("[objectives.branin]", "[surrogates.gp]\nmax_points = 15\nn_restarts_optimizer = 0\n"
                                "trend = \"auto\"\n\n"
                                "[objectives.branin]").replace("[optimizer.direct]\nmaxiter = 60\nn_starts = 3",
                                                               "[optimizer.direct]\nenabled = false")
    outcome = run_study(load_study(write_study(workdir, text)), RunOptions(quiet=True, report=False), MemoryTracker())
    entry = outcome.results["surrogates"]["branin"]["gp"]
    assert entry["n_samples"] == 15 and entry["left_out"]["n"] == 25
    # Independent leave-one-out: refit the GP's posterior without each point (kernel fixed).
    design = pd.read_csv(outcome.out_dir / "design.csv")
    keep = np.sort(np.random.default_rng(5).choice(40, 15, replace=False))
    X, y = design[["x1", "x2"]].to_numpy()[keep], design["branin"].to_numpy()[keep]
    from doeflow.surrogates import GaussianProcessSurrogate  # rebuilt as the fit stage builds it

    gp = GaussianProcessSurrogate(kernel="auto", trend="auto", n_restarts_optimizer=0, input_bounds=[[-5, 10], [0, 15]],
                                  random_state=5)
    gp.fit(pd.DataFrame(X, columns=["x1", "x2"]), y)
    assert entry["trend_choice"] == gp.trend_choice_ and entry["kernel_choice"] == gp.kernel_choice_
    assert len(entry["kernel_scores_loo_rmse"]) == 6  # three kernels x (constant, quadratic)
    S = (X - gp.lower_) / gp.span_
    t = (y - gp.y_mean_) / gp.y_scale_
    loo = []
    for i in range(15):
        rest = np.arange(15) != i
        g = GaussianProcessRegressor(kernel=gp.kernel_, optimizer=None, alpha=gp.alpha).fit(S[rest], t[rest])
        loo.append(gp.y_scale_ * (t[i] - g.predict(S[i:i + 1])[0]))
    q2 = 1.0 - np.sum(np.square(loo)) / np.sum((y - y.mean()) ** 2)
    assert entry["q2_loo"] == pytest.approx(q2, abs=1e-6)


def test_gp_fit_warnings_are_recorded_not_silenced(workdir):
    text = BOWL_STUDY.replace('kinds = ["quadratic"]', 'kinds = ["quadratic", "gp"]').replace(
        "[objectives.f]", '[surrogates.gp]\nkernel = "rbf"\n\n[objectives.f]')
    assert main(["run", str(write_study(workdir, text)), "--quiet"]) == 0
    results = _results(workdir)
    recorded = [w for w in results["warnings"] if w.startswith("surrogate gp for ")]
    # A noiseless quadratic drives the GP's signal variance to its bound: sklearn warns, and
    # the warning names the hyperparameter as a user knows it.
    # One line names every response whose GP warns the same (f, and here g too).
    variance = ": the signal variance (in units of the response's variance) is at its upper bound, 1000.0"
    assert any(w.startswith(("surrogate gp for f:", "surrogate gp for f and")) and w.endswith(variance)
               for w in recorded), recorded
    assert len(recorded) == len(set(recorded))
    html = (workdir / "doeflow-out" / "bowl" / "report.html").read_text()
    assert "the signal variance (in units of the response&#39;s variance) is at its upper bound" in html


def test_surrogate_warnings_shared_by_responses_are_one_line_each():
    from doeflow.pipelines.stages.fit import merge_surrogate_warnings

    def at(response, factor, side="upper", bound="100.0"):
        return f"surrogate gp for {response}: the length scale of {factor} (in units of its range) is at its {side} " \
               f"bound, {bound}"

    variance = "the signal variance (in units of the response's variance) is at its upper bound, 1000.0"
    messages = [at("zt", "c"), "simulation of 2 points failed", at("stroke", "k"), at("zt", "k"), at("zt", "c"),
                f"surrogate gp for zs: {variance}", at("zs", "b", "lower", "0.01"), f"surrogate gp for zt: {variance}",
                f"surrogate quadratic for zt: {variance}", f"surrogate gp for stroke: {variance}"]
    assert merge_surrogate_warnings(messages) == [
        "surrogate gp: length scales at their upper bound (100.0, in units of each factor's range), where the "
        "response hardly changes along that factor over these runs: zt: c, k; stroke: k",
        "simulation of 2 points failed",
        f"surrogate gp for zs, zt and stroke: {variance}",
        at("zs", "b", "lower", "0.01"),  # alone: as it was
        f"surrogate quadratic for zt: {variance}",  # another kind
    ]


def test_a_warning_of_several_stages_is_listed_once(workdir):
    # The fit stage and every round of the adaptive loop fit GPs on the same noiseless
    # quadratic, and each warns that the signal variance sits at its bound.
    text = BOWL_STUDY.replace('kinds = ["quadratic"]', 'kinds = ["quadratic", "gp"]').replace(
        "[optimizer.direct]", "[optimizer.adaptive]\nenabled = true\nbudget = 4\n\n[optimizer.direct]")
    assert main(["run", str(write_study(workdir, text)), "--quiet", "--no-report"]) == 0
    recorded = _results(workdir)["warnings"]
    assert any("is at its upper bound" in w for w in recorded)
    assert len(recorded) == len(set(recorded))


def test_only_the_kept_start_of_the_hyperparameter_search_is_worth_a_warning():
    from doeflow.pipelines.stages.fit import _plain
    from doeflow.surrogates.gp import GaussianProcessSurrogate, LikelihoodSearch

    def bowl(offset, sign):
        # L-BFGS-B converges on x'x + offset; with the gradient's sign flipped its line search
        # fails at the start (status 2, ABNORMAL), as on a likelihood with a wrong slope.
        return lambda x: (float(x @ x) + offset, sign * 2 * x)

    bounds = [(-2.0, 2.0)] * 2
    search = LikelihoodSearch()
    search(bowl(0.0, 1), np.array([1.0, 1.0]), bounds)  # converges to 0: kept
    search(bowl(0.0, -1), np.array([0.5, 0.5]), bounds)  # stops at 0.5
    assert [status for _, status, _, _ in search.starts] == [0, 2]
    assert search.kept_start_warning() is None  # scikit-learn itself would have warned here
    search = LikelihoodSearch()
    search(bowl(1.0, 1), np.array([1.0, 1.0]), bounds)  # converges to 1
    search(bowl(0.0, -1), np.array([0.5, 0.5]), bounds)  # stops at 0.5, the lower value: kept
    message = search.kept_start_warning()
    assert _plain(message) == message == ("the hyperparameter search (L-BFGS-B) ended without converging (status 2, ABNORMAL) at the "
                       "hyperparameters the fit keeps, which may fall short of the likelihood's maximum (more starts: "
                       "[surrogates.gp] n_restarts_optimizer)")
    # Two starts from other hyperparameters that stop at the same likelihood (to 0.01 nats)
    # have found its top, as on noise-free data, where every line search ends ABNORMAL.
    search = LikelihoodSearch()
    search(bowl(0.0, -1), np.array([0.5, 0.5]), bounds)  # stops at 0.5
    search(bowl(0.0, -1), np.array([-0.5, 0.5]), bounds)  # stops at 0.5 too
    assert [status for _, status, _, _ in search.starts] == [2, 2]
    assert search.kept_start_warning() is None
    search(bowl(0.0, -1), np.array([0.3, 0.3]), bounds)  # stops at 0.18, alone: kept
    assert search.kept_start_warning() == message
    # In a fit, the starts recorded are scikit-learn's, and the one it kept is the lowest.
    rng = np.random.default_rng(4)
    X = rng.uniform(size=(12, 2))
    gp = GaussianProcessSurrogate(n_restarts_optimizer=2, random_state=0).fit(X, np.sin(3 * X[:, 0]) + X[:, 1])
    starts = gp.gpr_.optimizer.starts
    assert len(starts) == 3
    assert -gp.gpr_.log_marginal_likelihood_value_ == min(value for value, _, _, _ in starts)
    other = "The optimal value found for dimension 0 of parameter k1__constant_value is close to the bound."
    assert _plain(other) == other


# The bowl's study with the bulge model on [-1, 1]^2 and the default refinement (1 %).
BULGE_STUDY = BOWL_STUDY.replace('name = "bowl"\nseed = 2', 'name = "bulge"').replace(
    'toy_models:bowl"', 'toy_models:bulge"\n\n[simulator.params]\nbulge = BULGE').replace(
    "x = { low = -2, high = 3 }\ny = { low = -4, high = 1 }", "x = { low = -1, high = 1 }\ny = { low = -1, high = 1 }").replace(
    "levels = 4", "levels = 3").replace('{ response = "g", lower = 0.0 }', '{ response = "g", upper = 0.25 }').replace(
    "[optimizer]\nn_starts = 4\n\n[optimizer.refine]\nmax_iter = 2\ntolerance = 0.001\n\n", "")


@pytest.mark.parametrize("bulge", [0.0, 0.012])
def test_an_optimum_outside_a_bound_within_the_tolerance_says_by_how_much(workdir, capsys, bulge):
    # The quadratic of g is x^2 on the DOE, so the optimum is x = 0.5; there the simulator
    # gives g = 0.25 + bulge * 0.1875.  The bound's scale is g's span on its feasible side,
    # 0.25 - min(g) = 0.25, so the 1 % tolerance accepts up to 0.0025 (a bulge of 0.012: 0.00225).
    assert main(["run", str(write_study(workdir, BULGE_STUDY.replace("BULGE", str(bulge))))]) == 0
    summary = capsys.readouterr().out
    results = json.loads((workdir / "doeflow-out" / "bulge" / "results.json").read_text())
    optimum = results["designs"]["optimal-f"]
    assert optimum["params"]["x"] == pytest.approx(0.5, abs=1e-6)
    (check,) = optimum["optimizer"]["constraint_check"]
    excess = bulge * (0.25 - 0.0625)
    assert check["value"] == pytest.approx(0.25 + excess, abs=1e-6) and check["satisfied"]
    assert check["scale"] == pytest.approx(0.25, rel=1e-9)
    assert check["outside"] is (bulge > 0)
    html = (workdir / "doeflow-out" / "bulge" / "report.html").read_text()
    line = f"g <= 0.25 exceeded by {excess:.3g} ({100 * excess / 0.25:.2g} % of its scale, within the 1 % tolerance)"
    if bulge:
        assert line in summary and "within the 1 % tolerance</td>" in html
        assert f"{excess:.3g} ({100 * excess / 0.25:.2g} % of 0.25)" in html
    else:
        assert "exceeded by" not in summary and "within the 1 % tolerance" not in html


def test_refinement_goes_on_while_the_simulated_optimum_is_past_a_bound(workdir):
    # A bulge of 0.02 puts the first optimum (x = 0.5) 0.00375 past g <= 0.25: 1.5 % of the
    # bound's scale (0.25), above the 1 % tolerance, though only 0.375 % of g's range (1),
    # where the predictions agree.  Refinement must go on until the bound holds.
    assert main(["run", str(write_study(workdir, BULGE_STUDY.replace("BULGE", "0.02"))), "--quiet", "--no-report"]) == 0
    optimum = json.loads((workdir / "doeflow-out" / "bulge" / "results.json").read_text())["designs"]["optimal-f"]
    refinement = optimum["optimizer"]["refinement"]
    first = refinement["iterations"][0]
    assert first["x"]["x"] == pytest.approx(0.5, abs=1e-6)
    assert first["violation"] == pytest.approx(0.02 * 0.1875 / 0.25, rel=1e-6)
    assert first["error"] < 0.01  # on the range the predictions were good enough
    assert refinement["converged"] and refinement["points_added"] > 0
    (check,) = optimum["optimizer"]["constraint_check"]
    assert check["satisfied"] and check["relative"] <= 0.01
    x = optimum["params"]["x"]
    assert check["value"] == pytest.approx(x**2 + 0.02 * (x**2 - x**4), abs=1e-9) and x < 0.5


@pytest.mark.parametrize("use", [None, "quadratic", "auto"])
def test_the_default_kind_is_questioned_where_another_predicts_clearly_better(workdir, use):
    from tests.conftest import BRANIN_STUDY

    # Branin is a quartic in x2 with a cosine in x1: on 40 runs a quadratic misses it, a GP
    # does not. Only the kind the study did not choose (the first of kinds) gets a warning.
    text = BRANIN_STUDY.replace('kinds = ["gp", "quadratic"]\nuse = "gp"', 'kinds = ["quadratic", "gp"]'
                                + (f'\nuse = "{use}"' if use else "")).replace(
        "[optimizer.direct]", "[optimizer.direct]\nenabled = false")
    assert main(["run", str(write_study(workdir, text)), "--quiet", "--no-report"]) == 0
    results = json.loads((workdir / "doeflow-out" / "branin" / "results.json").read_text())
    hints = [w for w in results["warnings"] if "the first of [surrogates] kinds" in w]
    q2 = {kind: d["q2_loo"] for kind, d in results["surrogates"]["branin"].items()}
    rmse = {kind: d["rmse_holdout"] for kind, d in results["surrogates"]["branin"].items()}
    assert q2["gp"] > 0.99 > q2["quadratic"] and rmse["gp"] < 0.5 * rmse["quadratic"]
    # The parity figure's leave-one-out predictions: the quadratic refitted without each run
    # (NumPy's least squares on the coded full quadratic) predicts it.
    runs = pd.read_csv(workdir / "doeflow-out" / "branin" / "design.csv")
    U = 2 * (runs[["x1", "x2"]].to_numpy() - [-5, 0]) / 15 - 1
    M = np.column_stack([np.ones(len(U)), U, U**2, U[:, 0] * U[:, 1]])
    expected = []
    for i in range(len(U)):
        keep = np.arange(len(U)) != i
        beta, *_ = np.linalg.lstsq(M[keep], runs["branin"].to_numpy()[keep], rcond=None)
        expected.append(M[i] @ beta)
    loo = results["surrogates"]["branin"]["quadratic"]["leave_one_out"]
    np.testing.assert_allclose(loo["simulated"], runs["branin"])
    np.testing.assert_allclose(loo["predicted"], expected, rtol=1e-8, atol=1e-8 * np.ptp(runs["branin"]))
    if use is None:
        (hint,) = hints
        assert f"branin: gp's hold-out RMSE {rmse['gp']:.3g} against {rmse['quadratic']:.3g}" in hint
        assert 'use = "auto"' in hint
    else:
        assert hints == []


@pytest.mark.parametrize("center", [1, 3])
def test_the_summary_says_why_a_quadratic_has_no_q2(workdir, capsys, center):
    # Box-Behnken in three factors: 12 edge runs and the centre runs; a lone centre run
    # (the 13th) has leverage 1 for the quadratic, so leave-one-out is undefined; so have
    # three centre runs together, which leave-one-out leaves out together (replicates).
    text = BULGE_STUDY.replace("[simulator.params]\nbulge = BULGE\n", "").replace(
        "y = { low = -1, high = 1 }", "y = { low = -1, high = 1 }\nbulge = { low = 0, high = 0.02 }").replace(
        'kind = "full-factorial"\nlevels = 3', f'kind = "box-behnken"\ncenter = {center}')
    assert main(["run", str(write_study(workdir, text))]) == 0
    lines = [line for line in capsys.readouterr().out.splitlines() if line.strip().startswith(("f ", "g "))]
    assert len(lines) == 2
    results = json.loads((workdir / "doeflow-out" / "bulge" / "results.json").read_text())
    html = (workdir / "doeflow-out" / "bulge" / "report.html").read_text()
    runs = list(range(12, 12 + center))
    assert results["doe"]["diagnostics"]["leverage_one_runs"] == runs
    named = ", ".join(str(i + 1) for i in runs)
    assert f"Run(s) {named} have leverage 1 for that model" in html
    of = "run 13" if center == 1 else "runs 13, 14, 15"
    assert all(line.endswith(f" / n/a / n/a (no Q^2: {of} of leverage 1)") for line in lines), lines


@pytest.mark.parametrize("model", ["bowl", "branin"])
def test_the_sweep_says_when_its_surrogate_front_is_off_the_simulations(workdir, capsys, model):
    # The bowl's f and g are a quadratic and a plane: the quadratic surrogates are exact, and
    # so is their front. Branin is no quadratic: its surrogate front is off the simulations.
    from tests.conftest import BRANIN_STUDY

    if model == "bowl":
        text = BOWL_STUDY + '\n[objectives.g]\n\n[alpha_sweep]\nobjectives = ["f", "g"]\nalphas = 5\n'
    else:
        text = BRANIN_STUDY.replace('kinds = ["gp", "quadratic"]\nuse = "gp"', 'kinds = ["quadratic"]').replace(
            "[optimizer]", '[objectives.distance]\n\n[alpha_sweep]\nobjectives = ["branin", "distance"]\nalphas = 5\n\n'
            "[optimizer.refine]\nenabled = false\n\n[optimizer]").replace(
            "[optimizer.refine]\nmax_iter = 2\ntolerance = 0.0005  # of the range of branin over the DOE (~300): ~0.15\n",
            "").replace("[optimizer.direct]\nmaxiter = 60\nn_starts = 3", "[optimizer.direct]\nenabled = false")
    assert main(["run", str(write_study(workdir, text)), "--no-report"]) == 0
    notes = [line for line in capsys.readouterr().out.splitlines() if "front is off its simulations" in line]
    if model == "bowl":
        assert notes == []
    else:
        (note,) = notes
        assert "% of branin's range" in note or "% of distance's range" in note
        assert "tolerance 0.1 %)" in note  # refinement off: the optima's 0.1 %
        assert float(note.split("by up to ")[1].split(" %")[0]) > 0.1


CANTILEVER_STUDY = """
[study]
name = "cantilever"

[simulator]
model = "python:tests.toy_models:cantilever"

[factors]
width = { low = 0.02, high = 0.1 }
height = { low = 0.05, high = 0.3 }

[doe]
kind = "lhs"
n = 12

[surrogates.gp]
trend = "auto"

[objectives.mass]
constraints = [{ response = "deflection", upper = 5.0 }, { response = "stress", upper = 150.0 }]

[optimizer.direct]
enabled = false

[optimizer.adaptive]
enabled = true
budget = 15
"""


def test_the_adaptive_loop_counts_only_simulations_that_meet_the_bounds_as_feasible(workdir):
    # The least mass lies on deflection = 5 mm. The loop's points near that bound are
    # simulations: one 0.3 mm over it (0.5 % of deflection's range) is not feasible, whatever
    # tolerance the surrogate optima's confirmation is allowed (1 % here).
    assert main(["run", str(write_study(workdir, CANTILEVER_STUDY)), "--no-report", "--quiet"]) == 0
    out = workdir / "doeflow-out" / "cantilever"
    results = json.loads((out / "results.json").read_text())
    infill = pd.read_csv(out / "adaptive.csv")
    doe = pd.read_csv(out / "design.csv")
    every = pd.concat([doe, infill], ignore_index=True)
    # Each bound's scale: the larger of its size and the response's range over the DOE.
    scale = {r: max(np.ptp(doe[r]), bound) for r, bound in (("deflection", 5.0), ("stress", 150.0))}
    meets = (every["deflection"] <= 5.0 + 1e-6 * scale["deflection"]) & (every["stress"] <= 150.0 + 1e-6 * scale["stress"])
    assert len(infill) > 0 and (infill["feasible"] == meets[len(doe):].to_numpy()).all()
    best = results["designs"]["adaptive-mass"]["metrics"]
    assert best["deflection"] <= 5.0 + 1e-6 * scale["deflection"] and best["stress"] <= 150.0
    assert best["mass"] == pytest.approx(every.loc[meets, "mass"].min(), rel=1e-12)


RING_STUDY = square_study("ring", "ring", """[surrogates]
responses = ["f1", "f2", "g"]
kinds = ["quadratic"]

[objectives.f1]
constraints = [{ response = "g", lower = 0.25 }]

[objectives.f2]
constraints = [{ response = "g", lower = 0.25 }]

[alpha_sweep]
objectives = ["f1", "f2"]
alphas = [0.0, 0.25, 0.75, 1.0]

[optimizer.direct]
enabled = false
""", simulator="params = { bulge = 0.2 }\n")


def _hypervolume(points, reference):
    """The area the points dominate below ``reference`` (minimisation), by slabs in f1."""
    front = sorted(p for p in points if p[0] < reference[0] and p[1] < reference[1])
    area, best = 0.0, reference[1]
    for i, (f1, f2) in enumerate(front):
        best = min(best, f2)
        right = front[i + 1][0] if i + 1 < len(front) else reference[0]
        area += (right - f1) * (reference[1] - best)
    return area


def test_a_sweep_point_the_simulator_puts_past_a_bound_is_flagged_and_left_out(workdir, capsys):
    assert main(["run", str(write_study(workdir, RING_STUDY))]) == 0
    summary = capsys.readouterr().out
    results = json.loads((workdir / "doeflow-out" / "ring" / "results.json").read_text())
    points = {p["alpha"]: p for p in results["alpha_sweep"]}
    # g's scale for g >= 0.25: its span above the bound over the runs, 2 - 0.25.
    for alpha, x in ((0.25, 0.5), (0.75, -0.5)):
        point = points[alpha]
        assert point["params"]["x"] == pytest.approx(x, abs=1e-6) and point["params"]["y"] == pytest.approx(0, abs=1e-6)
        (check,) = point["constraint_check"]
        assert check["value"] == pytest.approx(0.25 - 0.2 * 0.1875, abs=1e-6)
        assert check["scale"] == pytest.approx(1.75) and not check["satisfied"] and point["feasible"] is False
    for alpha in (0.0, 1.0):
        assert points[alpha]["feasible"] is True
    summary_block = results["alpha_sweep_summary"]
    assert any("2 of 4 simulated sweep point(s) break a bound" in n for n in summary_block["notes"])
    assert "2 of 4 simulated sweep point(s) break a bound" in summary
    kept = [(p["metrics"]["f1"], p["metrics"]["f2"]) for p in points.values() if p["feasible"]]
    assert summary_block["hypervolume_simulated"] == pytest.approx(
        _hypervolume(kept, summary_block["reference_point"]), rel=1e-12)
    html = (workdir / "doeflow-out" / "ring" / "report.html").read_text()
    assert html.count('<span class="bad">breaks g &gt;= 0.25</span>') == 2


def _two_objective_ring(name: str, second: str, sense: str, method: str) -> str:
    """The ring model's f1 against ``second`` (f2, or closeness = -f2 maximised), unconstrained."""
    return square_study(name, "ring", f"""[surrogates]
responses = ["f1", "{second}"]
kinds = ["quadratic"]

[objectives.f1]

[objectives.{second}]
sense = "{sense}"

[alpha_sweep]
objectives = ["f1", "{second}"]
alphas = 5
method = "{method}"

[optimizer.refine]
enabled = false

[optimizer.direct]
enabled = false
""")


@pytest.mark.parametrize("method", ["weighted", "epsilon"])
def test_a_maximised_objective_gets_the_same_front_and_hypervolume_in_its_own_units(workdir, method):
    # min f1 = (x-1)^2 + y^2 against f2 = (x+1)^2 + y^2, minimised or maximised as
    # closeness = -f2: the same trade-off.  The payoff table in each objective's units:
    # f1 from 0 to 4, f2 from 4 to 0 (closeness from -4 to 0); the reference point is the
    # nadir plus 10 % of each range.
    runs = {}
    for second, sense in (("f2", "min"), ("closeness", "max")):
        name = f"ring_{sense}"
        assert main(["run", str(write_study(workdir, _two_objective_ring(name, second, sense, method), f"{name}.toml")),
                     "--no-report", "--quiet"]) == 0
        runs[sense] = json.loads((workdir / "doeflow-out" / name / "results.json").read_text())
    low, high = runs["min"]["alpha_sweep_summary"], runs["max"]["alpha_sweep_summary"]
    assert low["utopia"] == pytest.approx([0.0, 0.0], abs=1e-9) and low["nadir"] == pytest.approx([4.0, 4.0])
    assert high["utopia"] == pytest.approx([0.0, 0.0], abs=1e-9) and high["nadir"] == pytest.approx([4.0, -4.0])
    assert low["reference_point"] == pytest.approx([4.4, 4.4]) and high["reference_point"] == pytest.approx([4.4, -4.4])
    assert high["senses"] == ["min", "max"]
    for sense, second in (("min", "f2"), ("max", "closeness")):
        points = runs[sense]["alpha_sweep"]
        sign = 1.0 if sense == "min" else -1.0
        front = [(p["metrics"]["f1"], sign * p["metrics"][second]) for p in points]
        for p in points:  # on the line y = 0 between the two optima
            assert p["params"]["y"] == pytest.approx(0.0, abs=1e-6) and -1 - 1e-6 <= p["params"]["x"] <= 1 + 1e-6
        summary = runs[sense]["alpha_sweep_summary"]
        expected = _hypervolume(front, (4.4, 4.4))
        assert summary["hypervolume_simulated"] == pytest.approx(expected, rel=1e-9)
        assert summary["hypervolume"] == pytest.approx(expected, rel=1e-6)  # the quadratics are exact
    assert high["hypervolume_simulated"] == pytest.approx(low["hypervolume_simulated"], rel=1e-9)


# min f under g <= 0.25 and min g: the bulge model's front, x from 0.5 to 0, refinement off.
BULGE_SWEEP_STUDY = square_study("bulge_sweep", "bulge", """[surrogates]
responses = ["f", "g"]
kinds = ["quadratic"]

[objectives.f]
constraints = [{ response = "g", upper = 0.25 }]

[objectives.g]

[alpha_sweep]
objectives = ["f", "g"]
alphas = 3

[optimizer.refine]
enabled = false

[optimizer.direct]
enabled = false
""", simulator="params = { bulge = 0.02 }\n")


def test_an_optimum_past_a_bound_on_the_simulator_still_anchors_a_checked_front(workdir, capsys):
    # optimal-f is x = 0.5 on the surrogates, where the simulator puts g at 0.25375: past the
    # bound by 1.5 % of its scale (0.25), beyond the 0.1 % of a study without refinement.
    assert main(["run", str(write_study(workdir, BULGE_SWEEP_STUDY)), "--no-report"]) == 0
    summary = capsys.readouterr().out
    results = json.loads((workdir / "doeflow-out" / "bulge_sweep" / "results.json").read_text())
    assert results["infeasible"] == ["optimal-f"]
    assert not results["alpha_sweep_summary"].get("skipped")
    points = {p["alpha"]: p for p in results["alpha_sweep"]}
    assert sorted(points) == [0.0, 0.5, 1.0]
    end = points[0.0]
    assert end["params"]["x"] == pytest.approx(0.5, abs=1e-6) and end["feasible"] is False
    assert end["constraint_check"][0]["value"] == pytest.approx(0.25 + 0.02 * 0.1875, abs=1e-6)
    assert points[1.0]["feasible"] is True and points[1.0]["metrics"]["g"] == pytest.approx(0.0, abs=1e-9)
    assert "optimal-f is past a bound on the simulator: the front's end at alpha 0" in summary


def _disc_trade_study(f_bounds: str) -> str:
    """min f (with ``f_bounds`` on h) against max g with f <= 0.05: bounds the two objectives
    do not share, which every point of the front between them must meet together."""
    return square_study("disc_trade", "disc_trade", f"""[surrogates]
responses = ["f", "g", "h"]
kinds = ["quadratic"]

[objectives.f]
constraints = [{f_bounds}]

[objectives.g]
sense = "max"
constraints = [{{ response = "f", upper = 0.05 }}]

[alpha_sweep]
objectives = ["f", "g"]
alphas = 3
method = "epsilon"

[optimizer.refine]
enabled = false

[optimizer.direct]
enabled = false
""")


def test_the_fronts_ends_meet_the_bounds_of_both_objectives(workdir):
    from scipy.optimize import minimize as scipy_minimize

    study = _disc_trade_study('{ response = "h", lower = 0 }')
    assert main(["run", str(write_study(workdir, study)), "--quiet", "--no-report"]) == 0
    results = json.loads((workdir / "doeflow-out" / "disc_trade" / "results.json").read_text())
    # optimal-g meets its own bound only: it lies where x < y, past f's bound h >= 0.
    assert results["designs"]["optimal-g"]["metrics"]["h"] < -0.2
    # The oracle: max x y subject to both bounds, by SciPy on the functions themselves.
    oracle = scipy_minimize(lambda v: -v[0] * v[1], [0.45, 0.45], method="SLSQP", bounds=[(-1, 1)] * 2,
                            constraints=[{"type": "ineq", "fun": lambda v: 0.05 - (v[0] - 0.3) ** 2 - (v[1] - 0.6) ** 2},
                                         {"type": "ineq", "fun": lambda v: v[0] - v[1]}], tol=1e-12)
    end = {p["alpha"]: p for p in results["alpha_sweep"]}[1.0]
    assert end["metrics"]["g"] == pytest.approx(-oracle.fun, abs=1e-5)
    assert end["metrics"]["h"] >= -1e-6 and end["feasible"] is True
    assert all(p["feasible"] for p in results["alpha_sweep"])
    assert ("alpha 1: optimal-g is past f's bounds (h >= 0) on the surrogates, so the front ends at g's optimum "
            "under both objectives' bounds") in results["alpha_sweep_summary"]["notes"]


def test_a_sweep_whose_objectives_bounds_exclude_each_other_is_skipped_naming_them(workdir, capsys):
    # h = 0.1 puts f at 0.08 at least, past g's bound f <= 0.05: no design meets both.
    study = _disc_trade_study('{ response = "h", lower = 0.1, upper = 0.1 }')
    assert main(["run", str(write_study(workdir, study)), "--no-report"]) == 0
    results = json.loads((workdir / "doeflow-out" / "disc_trade" / "results.json").read_text())
    assert results["alpha_sweep"] == []
    assert results["alpha_sweep_summary"]["skipped"] == (
        "skipped: no design meets the bounds of f and g together on the surrogates (h = 0.1; f <= 0.05), "
        "so there is no front between the objectives")
    # Each objective on its own still has its optimum, with its equality bound met.
    assert results["designs"]["optimal-f"]["metrics"]["f"] == pytest.approx(0.08, abs=1e-6)
    assert results["designs"]["optimal-f"]["metrics"]["h"] == pytest.approx(0.1, abs=1e-6)
    assert "alpha sweep skipped: no design meets the bounds of f and g" in capsys.readouterr().out
