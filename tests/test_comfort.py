"""ISO 2631-1 Wk-weighted body acceleration against the standard and independent oracles.

* the standard's own table of Wk (ISO 2631-1:1997, Table 3, one-third-octave bands);
* the weighting written here from the standard's formulas, applied with SciPy (``lsim`` on
  the simulated acceleration, ``quad`` over frequency), not through doeflow's realisation;
* the study pipeline: a study that names a weighted metric gets it, one that does not
  never computes it.
"""

from __future__ import annotations

import json
import math

import numpy as np
import pandas as pd
import pytest
from scipy import integrate, signal

from doeflow.errors import ConfigError
from doeflow.pipelines.cli import main
from doeflow.pipelines.config import load_study
from doeflow.simulators import HalfCar, QuarterCar, QuarterCarMechanism
from doeflow.simulators.weighting import WK
from tests.conftest import SMALL_STUDY, write_study

# ISO 2631-1:1997 Table 3, Wk (x 1000) at the nominal band centres, 0.1 Hz to 400 Hz.
ISO_TABLE_WK = {
    0.1: 31.2, 0.125: 48.6, 0.16: 79.0, 0.2: 121, 0.25: 182, 0.315: 263, 0.4: 352, 0.5: 418,
    0.63: 459, 0.8: 477, 1.0: 482, 1.25: 484, 1.6: 494, 2.0: 531, 2.5: 631, 3.15: 804, 4.0: 967,
    5.0: 1039, 6.3: 1054, 8.0: 1036, 10.0: 988, 12.5: 902, 16.0: 768, 20.0: 636, 25.0: 513,
    31.5: 405, 40.0: 314, 50.0: 246, 63.0: 186, 80.0: 132, 100.0: 88.7, 125.0: 54.0, 160.0: 28.5,
    200.0: 15.2, 250.0: 7.9, 315.0: 3.98, 400.0: 1.95,
}


def iso_wk(s):
    """Wk(s) from the standard's Annex A formulas, written here (band limit x a-v transition x upward step)."""
    w1, w2, w3, w4, w5, w6 = (2 * math.pi * f for f in (0.4, 100.0, 12.5, 12.5, 2.37, 3.35))
    q4, q5, q6 = 0.63, 0.91, 0.91
    high = 1 / (1 + math.sqrt(2) * w1 / s + (w1 / s) ** 2)
    low = 1 / (1 + math.sqrt(2) * s / w2 + (s / w2) ** 2)
    transition = (1 + s / w3) / (1 + s / (q4 * w4) + (s / w4) ** 2)
    step = (1 + s / (q5 * w5) + (s / w5) ** 2) / (1 + s / (q6 * w6) + (s / w6) ** 2) * (w5 / w6) ** 2
    return high * low * transition * step


def iso_wk_lti() -> signal.lti:
    """The same weighting as SciPy zeros, poles and gain (from the formulas' factors)."""
    w1, w2, w3, w4, w5, w6 = (2 * math.pi * f for f in (0.4, 100.0, 12.5, 12.5, 2.37, 3.35))
    q4, q5, q6 = 0.63, 0.91, 0.91
    num = np.polymul(np.polymul([1, 0, 0], [w2**2]), np.polymul([w4**2 / w3, w4**2], [1, w5 / q5, w5**2]))
    den = np.polymul(np.polymul([1, math.sqrt(2) * w1, w1**2], [1, math.sqrt(2) * w2, w2**2]),
                     np.polymul([1, w4 / q4, w4**2], [1, w6 / q6, w6**2]))
    return signal.lti(*signal.tf2zpk(num, den))


def test_wk_gain_is_the_standards_table():
    frequencies = np.array(list(ISO_TABLE_WK))
    published = np.array(list(ISO_TABLE_WK.values())) / 1000
    # The table gives three significant digits: 0.3 % covers its rounding (80 Hz: 132 for 132.37).
    assert np.abs(WK.gain(frequencies) / published - 1).max() < 0.003
    A, B, C, D = WK.state_space()
    assert A.shape == (8, 8) and not D.any()  # eight states, strictly proper
    realised = [abs((C @ np.linalg.solve(2j * math.pi * f * np.eye(8) - A, B) + D)[0, 0]) for f in frequencies]
    assert np.abs(np.array(realised) / published - 1).max() < 0.003
    assert np.abs(np.abs(iso_wk(2j * math.pi * frequencies)) / published - 1).max() < 0.003  # the test's own formula


def test_weighted_h2_matches_frequency_domain_integration():
    # sigma^2 = 2 pi kappa V * (1/pi) int_0^inf |Wk(jw) T_acc(jw) / (jw)|^2 dw, road velocity as white noise.
    car = QuarterCar()
    designs = pd.DataFrame({"k": [18000.0, 24000.0, 30000.0], "c": [600.0, 1200.0, 1800.0], "b": [5.0, 20.0, 35.0],
                            "kt": [50000.0, 70000.0, 90000.0]})
    ours = car.simulate_many(designs, metrics=["h2_zs_acc", "h2_zs_acc_wk"])
    for i, row in designs.iterrows():
        p = {"ms": 63.0, "mu": 12.0, **row}

        def T(w, weighted):
            s = 1j * w
            Q = p["k"] / s + p["c"] + p["b"] * s
            acc = s * p["kt"] * Q / (p["ms"] * s * (p["mu"] * s**2 + p["kt"]) + ((p["mu"] + p["ms"]) * s**2 + p["kt"]) * Q)
            return acc * iso_wk(s) if weighted else acc

        for metric, weighted in (("h2_zs_acc", False), ("h2_zs_acc_wk", True)):
            edges = [0, 1, 5, 20, 60, 150, 400, 1000, 1e4, np.inf]
            value = sum(integrate.quad(lambda w: abs(T(w, weighted)) ** 2, lo, hi, limit=400, epsabs=0,
                                       epsrel=1e-11)[0] for lo, hi in zip(edges[:-1], edges[1:]))
            expected = 2 * math.pi * math.sqrt(5e-7 * 25.0) * math.sqrt(value / math.pi)
            assert ours.loc[i, metric] == pytest.approx(expected, rel=1e-6), metric
    # The weighting halves what lies below 2 Hz (the body mode), so comfort reads lower than the raw RMS.
    assert (ours["h2_zs_acc_wk"] < ours["h2_zs_acc"]).all()


@pytest.mark.parametrize("model, metric, output, road", [
    (QuarterCar, "rms_zs_acc_wk", "zs_acc", None),
    (QuarterCar, "rms_zs_acc_wk", "zs_acc", {"kind": "sine-sweep", "amplitude": 0.01, "f_start": 0.5, "f_end": 20.0}),
    (HalfCar, "rms_z2_acc_wk", "z2_acc", {"kind": "cosine", "side": "right"}),
])
def test_weighted_rms_is_the_filtered_acceleration(model, metric, output, road):
    # The oracle filters the simulated acceleration with SciPy (first-order hold between samples);
    # doeflow's filter runs inside the exact kernel on the road itself, so on a smooth road the two
    # differ only by the hold's error on the acceleration, O(dt^2): a 4x finer step cuts it 16x.
    # (A step road makes the acceleration jump, which a hold between samples blurs: O(dt) there.)
    errors = []
    for dt in (1e-3, 2.5e-4):
        car = model(road=road, t_end=3.0, dt=dt, extra_metrics=[metric])
        result = car.simulate({})
        _, filtered, _ = signal.lsim(iso_wk_lti(), result.outputs[output], car.grid.times)
        expected = math.sqrt(np.mean(filtered**2))
        errors.append(abs(result.metrics[metric] / expected - 1))
    assert errors[0] < 5e-4
    assert errors[1] < errors[0] / 10


@pytest.mark.parametrize("model, metric, output", [(QuarterCar, "vdv_zs_acc_wk", "zs_acc"),
                                                   (HalfCar, "vdv_z2_acc_wk", "z2_acc")])
def test_vibration_dose_value_is_the_fourth_power_integral_of_the_filtered_acceleration(model, metric, output):
    # VDV = (int a_w^4 dt)^(1/4), summed over the samples as the RMS is; the oracle filters the
    # simulated acceleration with SciPy, as above (its hold's error O(dt^2) on a smooth road).
    road = {"kind": "cosine", **({"side": "right"} if model is HalfCar else {})}
    errors = []
    for dt in (1e-3, 2.5e-4):
        car = model(road=road, t_end=3.0, dt=dt, extra_metrics=[metric])
        result = car.simulate({})
        _, filtered, _ = signal.lsim(iso_wk_lti(), result.outputs[output], car.grid.times)
        errors.append(abs(result.metrics[metric] / (dt * np.sum(filtered**4)) ** 0.25 - 1))
    assert errors[0] < 5e-4
    assert errors[1] < errors[0] / 10


def test_a_dose_does_not_depend_on_the_window_once_the_car_is_at_rest_and_the_rms_does(monkeypatch):
    # ISO 2631-1 asks for the VDV where a shock dominates (crest factor above 9): a bump's RMS
    # is diluted by the rest of the window, its dose is not.
    from doeflow.simulators import weighting

    designs = pd.DataFrame({"k": [18000.0, 24000.0, 30000.0], "c": [600.0, 1200.0, 1800.0]})
    metrics = ["rms_zs_acc_wk", "vdv_zs_acc_wk"]
    short = QuarterCar(t_end=3.0).simulate_many(designs, metrics=metrics)
    long = QuarterCar(t_end=8.0).simulate_many(designs, metrics=metrics)
    np.testing.assert_allclose(long["vdv_zs_acc_wk"], short["vdv_zs_acc_wk"], rtol=1e-9)
    # The same sum of squares (up to what the lightest-damped design still moves after 3 s,
    # squared) over 8001 samples instead of 3001.
    np.testing.assert_allclose(long["rms_zs_acc_wk"], short["rms_zs_acc_wk"] * math.sqrt(3001 / 8001), rtol=1e-5)
    car = QuarterCar()
    _, weighted, _ = signal.lsim(iso_wk_lti(), car.simulate({}).outputs["zs_acc"], car.grid.times)
    assert np.abs(weighted).max() / math.sqrt(np.mean(weighted**2)) > 9  # the default bump's crest factor
    # A dose needs every sample: designs go in groups that fit a budget, with the same values.
    monkeypatch.setattr(weighting, "_SERIES_BUDGET", 2 * 3001)
    np.testing.assert_array_equal(QuarterCar(t_end=3.0).simulate_many(designs, metrics=metrics).to_numpy(),
                                  short.to_numpy())


@pytest.mark.slow
def test_the_weighted_rms_on_a_long_random_road_is_the_weighted_h2_index():
    # Two computations that share nothing but the model: the time recursion over 50 s of an
    # ISO 8608 road (class B, 25 m/s; its harmonics repeat every 2 s) and the Lyapunov
    # equation of the road's spectrum. The window's first seconds, before the response is
    # stationary, are part of the RMS: 1 % covers them.
    road = {"kind": "iso8608", "class": "B", "speed": 25.0, "seed": 3, "n_min": 0.02, "n_max": 8.02, "n_waves": 400}
    car = QuarterCar(road=road, t_end=50.0, dt=0.0005)
    values = car.simulate_many(pd.DataFrame({"k": [18000.0, 30000.0], "c": [1800.0, 600.0]}),
                               metrics=["rms_zs_acc_wk", "h2_zs_acc_wk"])
    np.testing.assert_allclose(values["rms_zs_acc_wk"], values["h2_zs_acc_wk"], rtol=0.01)


def test_the_weighted_signal_is_an_output_when_a_time_metric_of_it_is_requested():
    plain, car = QuarterCar(), QuarterCar(road={"kind": "cosine"}, extra_metrics=["rms_zs_acc_wk", "vdv_zs_acc_wk"])
    assert "zs_acc_wk" not in plain.output_names and car.output_names == plain.output_names + ("zs_acc_wk",)
    assert car.metric_units["vdv_zs_acc_wk"] == "m/s^1.75"
    result = car.simulate({})
    weighted = result.outputs["zs_acc_wk"]
    # The metrics are the signal's, to rounding; the signal is the oracle's filtered acceleration.
    assert result.metrics["rms_zs_acc_wk"] == pytest.approx(math.sqrt(np.mean(weighted**2)), rel=1e-12)
    assert result.metrics["vdv_zs_acc_wk"] == pytest.approx((car.dt * np.sum(weighted**4)) ** 0.25, rel=1e-12)
    _, filtered, _ = signal.lsim(iso_wk_lti(), result.outputs["zs_acc"], car.grid.times)
    assert np.abs(weighted - filtered).max() < 1e-3 * np.abs(filtered).max()
    # Its frequency response is the acceleration's times the standard's Wk.
    f = np.array([0.5, 2.0, 6.3, 20.0])
    H = car.frequency_response({}, f, ["zs_acc", "zs_acc_wk"])
    np.testing.assert_allclose(H["zs_acc_wk"][:, 0], H["zs_acc"][:, 0] * iso_wk(2j * math.pi * f), rtol=1e-12)


def test_weighted_metrics_are_computed_only_on_request():
    plain, asked = QuarterCar(), QuarterCar(extra_metrics=["h2_zs_acc_wk"])
    assert "rms_zs_acc_wk" not in plain.metric_names and "h2_zs_acc_wk" not in plain.simulate({}).metrics
    assert asked.metric_names == plain.metric_names + ("h2_zs_acc_wk",)
    assert asked.metric_units["h2_zs_acc_wk"] == "m/s^2"
    # The model a request makes is another model for the point store; an unrequested one keeps its digest.
    assert "extra_metrics" not in plain.settings() and asked.settings()["extra_metrics"] == ["h2_zs_acc_wk"]
    table = pd.DataFrame({"k": [20000.0, 26000.0]})
    many = plain.simulate_many(table, metrics=["h2_zs_acc_wk"])  # a library call may ask directly
    assert many["h2_zs_acc_wk"].tolist() == pytest.approx(asked.simulate_many(table)["h2_zs_acc_wk"].tolist(), rel=1e-12)
    assert np.isinf(plain.simulate_many(pd.DataFrame({"c": [0.0]}), metrics=["h2_zs_acc_wk"]).iloc[0, 0])  # undamped


@pytest.mark.parametrize("build, fragment", [
    (lambda: QuarterCar(extra_metrics=["rms_zs_wk"]), "extra_metrics: 'rms_zs_wk' is not a metric computed on request; "
                                                      "valid: rms_zs_acc_wk, vdv_zs_acc_wk, h2_zs_acc_wk"),
    (lambda: QuarterCar(extra_metrics="rms_zs_acc_wk"), "(a list)"),
    (lambda: HalfCar(extra_metrics=["rms_zs_acc_wk"]), "valid: rms_z2_acc_wk, vdv_z2_acc_wk, h2_z2_acc_wk"),
    (lambda: QuarterCarMechanism(extra_metrics=["rms_zs_acc_wk"]), "applies to quarter-car and half-car only"),
])
def test_a_metric_not_on_request_is_refused(build, fragment):
    with pytest.raises(ConfigError, match=None) as caught:
        build()
    assert fragment in str(caught.value)


def test_a_study_that_names_a_weighted_metric_computes_it_and_only_it(workdir):
    comfort = SMALL_STUDY.replace('responses = ["rms_zs",', 'responses = ["rms_zs_acc_wk", "rms_zs",').replace(
        "[objectives.rms_zs]", '[objectives.comfort]\nresponse = "rms_zs_acc_wk"').replace(
        'objectives = ["rms_zs", "rms_tire_deflection"]', 'objectives = ["comfort", "rms_tire_deflection"]')
    study = load_study(write_study(workdir, comfort))
    assert study.simulator.extra_metrics == ("rms_zs_acc_wk",)  # requested for the study, not by hand
    assert load_study(write_study(workdir, SMALL_STUDY, "plain.toml")).simulator.extra_metrics is None
    assert main(["run", str(workdir / "study.toml"), "--quiet", "--no-report"]) == 0
    out = workdir / "doeflow-out" / "small"
    design = pd.read_csv(out / "design.csv")
    assert "h2_zs_acc_wk" not in design  # not named, not computed
    car = QuarterCar(t_end=3.0, dt=0.002, road={"kind": "half-sine", "height": 0.05, "duration": 0.09, "start": 0.5},
                     extra_metrics=["rms_zs_acc_wk"])
    expected = car.simulate_many(design[["k", "c", "b"]])["rms_zs_acc_wk"]
    assert design["rms_zs_acc_wk"].to_numpy() == pytest.approx(expected.to_numpy(), rel=1e-12)
    results = json.loads((out / "results.json").read_text())
    assert results["simulator"]["extra_metrics"] == ["rms_zs_acc_wk"]
    traces = pd.read_csv(out / "timeseries.csv")  # the report plots the weighted signal the metric rates
    assert "zs_acc_wk" in traces
    base = traces[traces["design"] == "base"]
    assert math.sqrt(np.mean(base["zs_acc_wk"] ** 2)) == pytest.approx(results["designs"]["base"]["metrics"]["rms_zs_acc_wk"],
                                                                      rel=0.02)  # the trace is thinned to 2000 samples
    optimum = results["designs"]["optimal-comfort"]
    assert optimum["metrics"]["rms_zs_acc_wk"] <= results["designs"]["parallel"]["metrics"]["rms_zs_acc_wk"]


@pytest.mark.slow
def test_the_comfort_study_finds_the_best_weighted_comfort_a_grid_search_finds(workdir):
    from tests.conftest import ROOT

    path = ROOT / "studies" / "quarter_car_comfort.toml"
    assert main(["run", str(path), "--quiet", "--no-report"]) == 0
    results = json.loads((workdir / "doeflow-out" / "quarter_car_comfort" / "results.json").read_text())
    study = load_study(path)
    # The oracle: every design of a 31^3 grid over the study's box, simulated, the feasible best.
    axes = [np.linspace(f.low, f.high, 31) for f in study.space.factors]
    grid = pd.DataFrame(np.stack(np.meshgrid(*axes, indexing="ij"), -1).reshape(-1, 3), columns=study.space.names)
    car = study.simulator.build()
    values = car.simulate_many(grid.assign(**study.simulator.params), metrics=["h2_zs_acc_wk", "h2_suspension_deflection"])
    feasible = values["h2_suspension_deflection"] <= 0.004
    best = values.loc[feasible, "h2_zs_acc_wk"].min()
    spread = values["h2_zs_acc_wk"].max() - values["h2_zs_acc_wk"].min()
    for route in ("optimal", "direct"):
        design = results["designs"][f"{route}-h2_zs_acc_wk"]
        assert design["metrics"]["h2_suspension_deflection"] <= 0.004 * (1 + 1e-6)
        # At least as good as the grid's best, up to 0.2 % of the response's spread.
        assert design["metrics"]["h2_zs_acc_wk"] <= best + 0.002 * spread, route
    # The stroke bound is what holds comfort back: the optimum is on it.
    assert results["designs"]["optimal-h2_zs_acc_wk"]["metrics"]["h2_suspension_deflection"] == pytest.approx(0.004, rel=1e-3)
