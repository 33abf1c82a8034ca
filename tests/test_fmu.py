"""The fmu: backend: a quarter car exported as an FMU (built offline with pythonfmu), run
through FMPy on its own, from the CLI and in a study, against the built-in model."""

from __future__ import annotations

import json
import re
import subprocess
import sys
import zipfile
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from doeflow.pipelines.cli import main
from doeflow.errors import ConfigError
from doeflow.simulators import QuarterCar, make_simulator
from doeflow.simulators.fmu_backend import metric_base
from tests.conftest import write_study

SOURCE = Path(__file__).parent / "fmu" / "QuarterCarFmu.py"
#: The FMU integrates with RK4 on the exact half-sine; the built-in model takes the road as
#: piecewise linear between its 2 ms samples (first-order hold): ~4e-4 apart.
ACCURACY = 2e-3


@pytest.fixture(scope="module")
def fmu_file(tmp_path_factory) -> Path:
    folder = tmp_path_factory.mktemp("fmu")
    subprocess.run([sys.executable, "-m", "pythonfmu", "build", "-f", str(SOURCE), "-d", str(folder)],
                   check=True, capture_output=True, cwd=folder, timeout=120)
    path = folder / "QuarterCarFmu.fmu"
    assert path.is_file()
    return path


def builtin() -> QuarterCar:
    return QuarterCar(layout="parallel", road={"kind": "half-sine", "start": 0.5}, t_end=2.0, dt=0.002)


def test_the_fmu_matches_the_built_in_model(fmu_file):
    fmu = make_simulator(f"fmu:{fmu_file}", t_end=2.0, dt=0.002, fmu={"parameters": {"k": "spring.k"}})
    assert set(fmu.parameters) == {"k", "ms", "mu", "c", "b", "kt"}
    assert fmu.metric_names == ("rms_body_zs", "peak_body_zs", "final_body_zs",
                                "rms_tyre_deflection", "peak_tyre_deflection", "final_tyre_deflection")
    car = builtin()
    designs = pd.DataFrame({"k": [18000.0, 30000.0], "c": [700.0, 1700.0], "b": [5.0, 35.0]})
    ours = car.simulate_many(designs)
    theirs = fmu.simulate_many(designs)
    for metric, mine in (("rms_body_zs", "rms_zs"), ("peak_body_zs", "peak_zs"),
                         ("rms_tyre_deflection", "rms_tire_deflection")):
        np.testing.assert_allclose(theirs[metric], ours[mine], rtol=ACCURACY)
    one = fmu.simulate({"k": 18000.0, "c": 700.0, "b": 5.0})
    np.testing.assert_allclose(one.outputs["body.zs"], car.simulate({"k": 18000.0, "c": 700.0, "b": 5.0}).outputs["zs"],
                               atol=ACCURACY * 0.05)


def test_simulate_an_fmu_from_the_cli(fmu_file, capsys):
    assert main(["simulate", f"fmu:{fmu_file}", "--set", "spring_k=20000", "--t-end", "2", "--dt", "0.002",
                 "--json"]) == 0
    payload = json.loads(capsys.readouterr().out)
    expected = builtin().simulate({"k": 20000.0}).metrics
    assert payload["metrics"]["rms_body_zs"] == pytest.approx(expected["rms_zs"], rel=ACCURACY)
    assert payload["params"]["spring_k"] == 20000.0


def test_bad_fmu_input_exits_2(fmu_file, tmp_path, capsys):
    assert main(["simulate", f"fmu:{tmp_path / 'missing.fmu'}"]) == 2
    assert "no such FMU file" in capsys.readouterr().err
    junk = tmp_path / "junk.fmu"
    with zipfile.ZipFile(junk, "w") as archive:
        archive.writestr("readme.txt", "not a model")
    assert main(["simulate", f"fmu:{junk}"]) == 2
    assert "is not an FMU" in capsys.readouterr().err
    assert main(["simulate", f"fmu:{fmu_file}", "--set", "spring.q=1"]) == 2
    assert "spring.q" in capsys.readouterr().err
    # Two outputs whose metrics would share a name, or one listed twice.
    for outputs, fragment in ((["body.zs", "body_zs"], "'body.zs' and 'body_zs' would both give the metrics *_body_zs"),
                              (["tyre.deflection", "tyre.deflection"], "'tyre.deflection' is listed twice")):
        with pytest.raises(ConfigError, match=re.escape(fragment)):
            make_simulator(f"fmu:{fmu_file}", t_end=2.0, dt=0.002, fmu={"outputs": outputs})


@pytest.mark.parametrize("variable, stem", [("body.zs", "body_zs"), ("body.r[1]", "body_r_1"),
                                            ("der(body.v)", "der_body_v"), ("x", "x"), ("a,b c", "a_b_c")])
def test_an_fmu_variable_gives_a_metric_stem_that_is_an_identifier(variable, stem):
    assert metric_base(variable) == stem and stem.isidentifier()


FMU_STUDY = """
[study]
name = "fmu_car"
seed = 4

[simulator]
model = "fmu:QuarterCarFmu.fmu"
t_end = 2.0
dt = 0.002

[simulator.fmu]
parameters = { k = "spring.k" }

[factors]
k = { low = 18000, high = 30000, unit = "N/m" }
c = { low = 600, high = 1800, unit = "N s/m" }

[doe]
kind = "full-factorial"
levels = 3

[surrogates]
responses = ["rms_body_zs"]
kinds = ["quadratic"]
[surrogates.quadratic]
form = "quadratic"

[objectives.rms_body_zs]

[optimizer]
n_starts = 2
[optimizer.refine]
max_iter = 1
[optimizer.direct]
enabled = false
"""


def test_a_study_through_an_fmu(fmu_file, workdir, capsys):
    (workdir / "QuarterCarFmu.fmu").write_bytes(fmu_file.read_bytes())
    study = write_study(workdir, FMU_STUDY)
    assert main(["run", str(study), "--quiet", "--no-report", "--executor", "process", "--workers", "2"]) == 0
    folder = workdir / "doeflow-out" / "fmu_car"
    design = pd.read_csv(folder / "design.csv")
    assert len(design) == 9
    expected = builtin().simulate_many(design[["k", "c"]])
    np.testing.assert_allclose(design["rms_body_zs"], expected["rms_zs"], rtol=ACCURACY)
    results = json.loads((folder / "results.json").read_text())
    optimum = results["designs"]["optimal-rms_body_zs"]
    assert optimum["metrics"]["rms_body_zs"] <= design["rms_body_zs"].min() * (1 + 1e-3)
    assert results["simulator"]["fmu_sha256"]
    # The FMU is found beside the study file, and workers get its absolute path.
    assert results["simulator"]["model"] == f"fmu:{workdir / 'QuarterCarFmu.fmu'}"
    # A re-exported FMU (here: the same model with a file more in its archive) is another
    # model: a resume simulates every point again and says why.
    with zipfile.ZipFile(workdir / "QuarterCarFmu.fmu", "a") as archive:
        archive.writestr("documentation/notes.txt", "re-exported")
    assert main(["run", str(study), "--quiet", "--no-report", "--resume"]) == 0
    err = capsys.readouterr().err
    assert "the FMU file of fmu:" in err and "stored point(s) are not reused" in err
    resumed = json.loads((folder / "results.json").read_text())
    assert resumed["simulations"]["cached"] == 0 and resumed["simulations"]["simulated"] >= 9
    assert resumed["simulator"]["fmu_sha256"] != results["simulator"]["fmu_sha256"]
    np.testing.assert_allclose(pd.read_csv(folder / "design.csv")["rms_body_zs"], design["rms_body_zs"], rtol=1e-12)


@pytest.mark.parametrize("executor", [(), ("--executor", "process", "--workers", "2")], ids=["serial", "process"])
def test_an_fmu_studys_report_plots_the_designs_time_histories(fmu_file, workdir, executor):
    # With a process pool the traces are simulated in its workers, each loading the FMU itself.
    (workdir / "QuarterCarFmu.fmu").write_bytes(fmu_file.read_bytes())
    study = write_study(workdir, FMU_STUDY + "\n[designs.soft]\nparams = { k = 18000, c = 700 }\n")
    assert main(["run", str(study), "--quiet", *executor]) == 0
    folder = workdir / "doeflow-out" / "fmu_car"
    traces = pd.read_csv(folder / "timeseries.csv")
    assert set(traces["design"]) == {"soft", "optimal-rms_body_zs"}
    # The traced output is the FMU's own variable behind the response, against the built-in model.
    soft = traces[traces["design"] == "soft"]
    expected = builtin().simulate({"k": 18000.0, "c": 700.0})
    np.testing.assert_allclose(soft["body.zs"], np.interp(soft["time"], expected.time, expected.outputs["zs"]),
                               atol=ACCURACY * 0.05)
    # An FMU has no frequency response: the time histories are drawn, the gains are not.
    assert not (folder / "frequency.csv").exists()
    figures = {path.stem for path in (folder / "figures").glob("*.png")}
    assert "time_histories" in figures and "frequency_responses" not in figures
