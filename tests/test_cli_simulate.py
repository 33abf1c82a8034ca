"""``doeflow simulate``: JSON contract, readable output and input errors."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from doeflow.pipelines.cli import main

ROOT = Path(__file__).resolve().parents[1]


def run_cli(*args, cwd=None):
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    return subprocess.run(
        [sys.executable, "-m", "doeflow.pipelines.cli", *args], capture_output=True, text=True, cwd=cwd or ROOT, env=env
    )


def test_json_contract(capsys):
    assert main(["simulate", "quarter-car", "--layout", "series", "--set", "b=15", "--json"]) == 0
    payload = json.loads(capsys.readouterr().out)
    assert {"model", "layout", "params", "road", "metrics", "poles", "stable"} <= set(payload)
    assert payload["model"] == "quarter-car" and payload["layout"] == "series"
    assert payload["params"]["b"] == 15.0 and payload["params"]["k1"] == 48000.0
    # series(parallel(damper(c), spring(k1)), parallel(inerter(b), spring(k2))) has no k.
    assert payload["unused"] == ["k"]
    assert payload["road"] == {"kind": "half-sine", "height": 0.05, "duration": 0.09, "start": 1.0}
    assert len(payload["poles"]) == 6
    assert set(payload["poles"][0]) == {"real", "imag", "frequency_hz", "damping_ratio"}
    assert payload["stable"] is True
    for key in ("rms_zs", "rms_zs_acc", "rms_tire_deflection", "rms_suspension_deflection", "peak_zs",
                "peak_suspension_deflection", "rms_inerter_force", "h2_zs_acc", "h2_tire_load",
                "h2_suspension_deflection"):
        assert isinstance(payload["metrics"][key], float)


def test_half_car_road_side(capsys):
    assert main(["simulate", "half-car", "--road", "half-sine", "--road-set", "side=left", "--json"]) == 0
    payload = json.loads(capsys.readouterr().out)
    assert payload["road"]["left"]["kind"] == "half-sine" and payload["road"]["right"] == {"kind": "flat"}


def test_readable_output_lists_metrics_and_poles(capsys):
    assert main(["simulate", "quarter-car", "--layout", "series"]) == 0
    out = capsys.readouterr().out
    assert "rms_zs" in out and "damping" not in out.split("pole")[0]
    assert "lightly damped" in out and "stable: yes" in out
    lines = {line.split()[0]: line for line in out.split("metrics")[0].splitlines()[1:] if line.strip()}
    assert lines["k"].endswith("(the series layout does not read it)")
    assert not lines["k1"].endswith("does not read it)")


def test_the_half_cars_long_metric_names_keep_one_value_column(capsys):
    assert main(["simulate", "half-car"]) == 0
    lines = capsys.readouterr().out.split("metrics\n")[1].split("\n\n")[0].splitlines()
    assert len(lines) == 14 and any(line.split()[0] == "rms_suspension_deflection_right" for line in lines)
    assert len({len(line) for line in lines}) == 1  # the values, right-aligned, end in one column
    assert all(len(line.split()) == 2 for line in lines)


def test_a_metric_on_request_joins_the_others(capsys):
    assert main(["simulate", "half-car", "--metric", "h2_z2_acc_wk", "--json"]) == 0
    metrics = json.loads(capsys.readouterr().out)["metrics"]
    assert "rms_z2_acc_wk" not in metrics
    # The weighting's gain is about 0.5 below 2 Hz (the body's heave), at most 1.05 anywhere.
    assert 0.5 * metrics["h2_z2_acc"] < metrics["h2_z2_acc_wk"] < metrics["h2_z2_acc"]
    assert main(["simulate", "--study", str(ROOT / "studies" / "quarter_car_inerter.toml"), "--metric", "rms_zs_acc_wk", "--json"]) == 0
    assert "rms_zs_acc_wk" in json.loads(capsys.readouterr().out)["metrics"]


def test_user_network_on_the_command_line(capsys):
    expression = "parallel(spring(k), damper(c2), inerter(b))"
    assert main(["simulate", "quarter-car", "--layout", expression, "--set", "c2=1200", "--json"]) == 0
    custom = json.loads(capsys.readouterr().out)["metrics"]
    assert main(["simulate", "quarter-car", "--json"]) == 0
    named = json.loads(capsys.readouterr().out)["metrics"]
    assert custom["rms_zs"] == pytest.approx(named["rms_zs"], rel=1e-12)


@pytest.mark.parametrize(
    "args, fragment",
    [
        (["simulate", "quarter-carr"], "MODEL: unknown value 'quarter-carr'"),
        (["simulate", "quarter-carr"], "valid: half-car, quarter-car, quarter-car-mechanism, "
                                       "python:pkg.module:function, fmu:FILE.fmu"),
        (["simulate", "studies/quarter_car_inerter.toml"], "a study file; give it as --study studies/quarter_car_inerter.toml"),
        (["simulate", "quarter-car", "--set", "k=-1"], "--set k: must be >= 0"),
        (["simulate", "quarter-car", "--set", "k"], "--set: expected NAME=VALUE"),
        (["simulate", "quarter-car", "--set", "zeta=1"], "--set zeta: unknown parameter"),
        (["simulate", "quarter-car-mechanism", "--set", "efficiency=1.5"], "--set efficiency: must lie in (0, 1]"),
        (["simulate", "quarter-car", "--layout", "paralel"], "--layout: unknown value 'paralel'"),
        (["simulate", "quarter-car", "--road", "pothole"], "--road: unknown value 'pothole'"),
        (["simulate", "quarter-car", "--road-set", "height=inf"], "--road-set height: must be finite"),
        (["simulate", "quarter-car", "--t-end", "0"], "--t-end: must be > 0"),
        (["simulate", "quarter-car", "--t-end", "0.5"], "--road-set start: 1 s is not before --t-end = 0.5 s"),
        (["simulate", "quarter-car", "--dt", "abc"], "--dt"),
        (["simulate", "half-car", "--road-set", "side=up"], "--road-set side: unknown value 'up'"),
        (["simulate"], "give MODEL"),
        (["simulate", "quarter-car", "--metric", "rms_zs_wk"],
         "--metric: 'rms_zs_wk' is not a metric quarter-car computes on request; valid: rms_zs_acc_wk, vdv_zs_acc_wk, h2_zs_acc_wk"),
        (["simulate", "quarter-car-mechanism", "--metric", "rms_zs_acc_wk"], "valid: none"),
    ],
)
def test_input_errors_exit_2_with_one_line(args, fragment):
    result = run_cli(*args)
    assert result.returncode == 2, result.stderr
    assert "Traceback" not in result.stderr
    lines = [line for line in result.stderr.splitlines() if line.strip()]
    assert len(lines) == 1 and fragment in lines[0], result.stderr


def test_a_python_model_in_the_current_folder_simulates_without_pythonpath(tmp_path):
    # As run finds a module beside its study file; a new process, so nothing stays imported.
    (tmp_path / "here_only_model.py").write_text(
        "def square(params):\n    return {'f': params['x'] ** 2, 'g': params['x'] + 1.0}\n")
    # -P: as the doeflow console script, python does not put the current folder on the path itself.
    done = subprocess.run([sys.executable, "-P", "-m", "doeflow.pipelines.cli", "simulate", "python:here_only_model:square",
                           "--set", "x=3", "--json"], capture_output=True, text=True, cwd=tmp_path,
                          env=dict(os.environ, PYTHONPATH=os.environ.get("PYTHONPATH", "")))
    assert done.returncode == 0, done.stderr
    assert json.loads(done.stdout)["metrics"] == {"f": 9.0, "g": 4.0}
