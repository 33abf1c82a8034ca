"""The inerter as a mechanism: the limit of an ideal inerter, backlash, convergence, and the
verification stage that puts the two models side by side."""

from __future__ import annotations

import json
import math

import control
import numpy as np
import pytest

from doeflow.pipelines.cli import main
from doeflow.simulators import QuarterCarMechanism
from doeflow.simulators.inertance import gear_inertance
from doeflow.simulators.mechanism import train_inertance
from tests.conftest import SMALL_STUDY, write_study
from tests.test_quarter_car import source_transfer_functions

#: The mechanism reduced to an ideal inerter: no friction, backlash or parasitic inertia.
IDEAL_LIMIT = {"m_rack": 0.0, "J_pinion": 0.0, "J_gear": 0.0, "mu_static": 0.0, "mu_sliding": 0.0,
               "c_viscous": 0.0, "backlash": 0.0, "efficiency": 1.0, "k_mesh": 1e9, "c_mesh": 1e6}


@pytest.mark.parametrize("J, k, c", [(4e-5, 24000.0, 1200.0), (1.2e-4, 19000.0, 800.0)])
def test_limit_of_an_ideal_inerter_matches_python_control_within_half_a_percent(J, k, c):
    car = QuarterCarMechanism(t_end=3.0, dt=0.001)
    params = {**IDEAL_LIMIT, "J": J, "k": k, "c": c}
    b = gear_inertance(J=J, r1=0.01, r2=0.05, r3=0.01)
    result = car.simulate(params)
    design = {"ms": 63.0, "mu": 12.0, "k": k, "c": c, "b": b, "kt": 70000.0}
    tfs = source_transfer_functions(design, "parallel")
    t = car.grid.times
    road = car.linear.road_profile()["road"]
    for name in ("zs", "tire_deflection", "suspension_deflection", "inerter_force"):
        expected = control.forced_response(tfs[name], T=t, U=road).outputs
        rms = math.sqrt(np.mean(expected**2))
        assert result.metrics[f"rms_{name}"] == pytest.approx(rms, rel=5e-3), name
    acc = control.forced_response(tfs["zs_acc"], T=t, U=road).outputs
    assert result.metrics["rms_zs_acc"] == pytest.approx(math.sqrt(np.mean(acc**2)), rel=5e-3)
    assert result.metrics["effective_inertance"] == pytest.approx(b, rel=1e-12)


def test_the_default_mechanism_is_the_sources_gear_train_plus_its_own_parts():
    car = QuarterCarMechanism()
    p = car.defaults()
    # The source's flywheel through its gear train: 10 kg; the steel gear wheel and pinion add theirs.
    assert gear_inertance(J=p["J"], r1=p["r1"], r2=p["r2"], r3=p["r3"]) == pytest.approx(10.0)
    solid_disc = 0.5 * 7850 * math.pi * 0.05**4 * 0.015
    assert train_inertance(p) == pytest.approx(10.0 + (solid_disc + 0.5 * 7850 * math.pi * 0.01**4 * 0.015) / 1e-4)


def test_no_force_crosses_the_backlash_gap():
    car = QuarterCarMechanism(t_end=2.0, dt=0.001)
    gap = 1e-3
    result = car.simulate({"backlash": gap, "mu_static": 0.0, "mu_sliding": 0.0})
    delta, mesh = result.outputs["mesh_deflection"], result.outputs["mesh_force"]
    inside = np.abs(delta) < 0.45 * gap
    assert inside.sum() > 50
    # Inside the gap only the smoothing (0.1 % of the gap) can pass force: k_mesh * 1e-6 m at most.
    assert np.max(np.abs(mesh[inside])) <= 1e9 * 1e-3 * gap
    assert np.max(np.abs(mesh)) > 10.0


def test_friction_only_dissipates():
    car = QuarterCarMechanism(t_end=2.0, dt=0.001)
    result = car.simulate({"mu_static": 0.3, "mu_sliding": 0.2, "c_viscous": 50.0, "efficiency": 0.9})
    assert result.metrics["mean_friction_power"] > 0
    assert result.metrics["rms_friction_force"] > 0


def test_calculation_verification_shows_the_error_following_the_tolerance():
    car = QuarterCarMechanism(t_end=2.0, dt=0.001)
    study = car.convergence(tolerances=(1e-3, 1e-4, 1e-5, 1e-6), reference_rtol=1e-9)
    errors = [level["max_error"] for level in study["levels"]]
    assert errors[0] > errors[-1] and errors[-1] < 1e-4
    assert 0.5 <= study["observed_order"] <= 2.0
    assert [level["n_rhs"] for level in study["levels"]] == sorted(level["n_rhs"] for level in study["levels"])


@pytest.mark.parametrize("executor", ["serial", "process"])
def test_the_convergence_levels_run_by_an_executor_give_the_same_study(executor):
    from doeflow.pipelines.executors import make_executor

    car = QuarterCarMechanism(t_end=1.5, dt=0.001)
    levels = {"tolerances": (1e-3, 1e-4, 1e-5), "reference_rtol": 1e-8}
    here = car.convergence(**levels)
    with make_executor(executor, workers=2 if executor != "serial" else None) as pool:
        there = car.convergence(**levels, map_levels=pool.map)  # the levels in whatever order they finish
    assert there == here
    assert [level["rtol"] for level in there["levels"]] == [1e-3, 1e-4, 1e-5]


def test_bad_mechanism_input_exits_2_naming_the_parameter(workdir, capsys):
    assert main(["simulate", "quarter-car-mechanism", "--set", "efficiency=1.5", "--json"]) == 2
    assert "efficiency" in capsys.readouterr().err
    # A tolerance means nothing to the exactly solved linear models.
    text = SMALL_STUDY.replace("dt = 0.002", "dt = 0.002\nrtol = 1e-6")
    assert main(["validate", str(write_study(workdir, text))]) == 2
    assert "simulator.rtol: applies to quarter-car-mechanism only" in capsys.readouterr().err


VERIFY = """
[verification]
models = ["ideal", "mechanism"]
calibrate = true
convergence = false

[verification.params]
m_rack = 0.0
J_pinion = 0.0
J_gear = 0.0
mu_static = 0.0
mu_sliding = 0.0
backlash = 0.0

[[reference]]
label = "parallel: force, mechanism vs ideal"
kind = "model-difference"
metric = "rms_inerter_force"
design = "parallel"
published = 11.8

[[reference]]
label = "parallel vs base, mechanism"
metric = "rms_zs"
design = "parallel"
baseline = "base"
model = "mechanism"
published = 1.83
"""


def test_verification_stage_puts_both_models_side_by_side(workdir):
    text = SMALL_STUDY.replace("[optimizer.direct]\nmaxiter = 15", "[optimizer.direct]\nenabled = false\nmaxiter = 15")
    text = text.replace("t_end = 3.0", "t_end = 2.0") + VERIFY
    assert main(["run", str(write_study(workdir, text)), "--quiet"]) == 0
    results = json.loads((workdir / "doeflow-out" / "small" / "results.json").read_text())
    verification = results["verification"]
    designs = results["designs"]
    assert set(verification) == {"base", "parallel", "optimal-rms_zs", "optimal-rms_tire_deflection"}
    assert "mechanism" not in verification["base"]  # no inerter to build
    for name, record in verification.items():
        # The ideal model is the study's own simulator: the same numbers as the design's.
        for metric, value in designs[name]["metrics"].items():
            assert record["ideal"][metric] == pytest.approx(value, rel=1e-12)
        if name == "base":
            continue
        # Friction, backlash and parasitic inertia off: the mechanism is the ideal inerter.
        J = designs[name]["params"]["b"] * 0.01**2 * (0.01 / 0.05) ** 2
        assert record["mechanism_J"] == pytest.approx(J, rel=1e-12)
        for metric in ("rms_zs", "rms_tire_deflection", "rms_inerter_force"):
            assert abs(record["difference_pct"][metric]) < 0.5
            expected = 100 * (record["mechanism"][metric] - record["ideal"][metric]) / record["ideal"][metric]
            assert record["difference_pct"][metric] == pytest.approx(expected, rel=1e-12)
    calibration = results["verification_summary"]["calibration"]
    start = verification[calibration["design"]]["mechanism_J"]
    assert calibration["J_fitted"] == pytest.approx(start, rel=0.02)
    rows = {r["label"]: r for r in results["references"]}
    parallel = verification["parallel"]
    assert rows["parallel: force, mechanism vs ideal"]["doeflow"] == pytest.approx(
        parallel["difference_pct"]["rms_inerter_force"])
    base = verification["base"]["ideal"]["rms_zs"]
    assert rows["parallel vs base, mechanism"]["doeflow"] == pytest.approx(
        100 * (base - parallel["mechanism"]["rms_zs"]) / base)
    html = (workdir / "doeflow-out" / "small" / "report.html").read_text()
    assert 'id="verification-table"' in html and "Calibration" in html


def test_the_calibration_and_the_convergence_levels_run_on_the_studys_workers(workdir, monkeypatch):
    # Both are the verification's longest work: a 1-D search (about ten integrations) and the
    # tolerance levels, each integration the mechanism's own. Refused in the driver here.
    import os

    text = SMALL_STUDY.replace("[optimizer.direct]\nmaxiter = 15", "[optimizer.direct]\nenabled = false\nmaxiter = 15")
    text = text.replace("t_end = 3.0", "t_end = 1.0") + VERIFY.replace("convergence = false", "convergence = true\n"
                                                                      "tolerances = [1e-3, 1e-4]\nreference_rtol = 1e-7")
    serial, pooled = workdir / "serial", workdir / "pooled"  # each its own store and points
    for folder in (serial, pooled):
        folder.mkdir()
    monkeypatch.chdir(serial)
    assert main(["run", str(write_study(serial, text)), "--quiet", "--no-report"]) == 0
    driver, original = os.getpid(), QuarterCarMechanism._integrate

    def integrate(self, *args, **kwargs):
        if os.getpid() == driver:
            raise RuntimeError("integrated in the driver")
        return original(self, *args, **kwargs)

    monkeypatch.setattr(QuarterCarMechanism, "_integrate", integrate)
    monkeypatch.chdir(pooled)
    assert main(["run", str(write_study(pooled, text)), "--quiet", "--no-report",
                 "--executor", "process", "--workers", "2"]) == 0
    here, there = (json.loads((folder / "doeflow-out" / "small" / "results.json").read_text())
                   for folder in (serial, pooled))
    summary = there["verification_summary"]
    calibration = summary["calibration"]
    # The ideal inerter's mechanism: the fitted J stays at the one that matches b.
    start = there["verification"][calibration["design"]]["mechanism_J"]
    assert calibration["J_start"] == start and calibration["J_fitted"] == pytest.approx(start, rel=0.02)
    assert calibration["n_simulations"] >= 3 and calibration["rms_misfit"] < 0.05
    assert [level["rtol"] for level in summary["convergence"]["levels"]] == [1e-3, 1e-4]
    assert summary["convergence"]["design"] == calibration["design"]
    # The same search and the same levels as in the driver, one after another.
    assert summary["calibration"] == here["verification_summary"]["calibration"]
    assert summary["convergence"] == here["verification_summary"]["convergence"]
