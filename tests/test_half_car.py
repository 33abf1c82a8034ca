"""Half-car roll model against a hand-written model and docs/models.md and 5."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy import signal

from doeflow.errors import ConfigError
from doeflow.simulators import HalfCar

P = dict(ms=126.0, i_roll=15.1, mu=12.0, a=0.6, k=24000.0, c=1200.0, b=20.0, kt=70000.0)


def hand_written_half_car(p):
    """Eq. 4-4 to 4-13 with M z2'' = F_L + F_R and I phi'' = a (F_R - F_L).

    Coordinates (z2, phi, z1L, z1R); strut forces F = k (z1 - p) + c (z1' - p') + b (z1'' - p'')
    with the body points p = z2 -/+ a phi.  Returns (A, B, C, D) with outputs
    (z2, phi, tire_L, tire_R, susp_L, susp_R) and inputs (z0L, z0R).
    """
    a, k, c, b, kt = p["a"], p["k"], p["c"], p["b"], p["kt"]
    r = {"L": np.array([-1.0, a, 1.0, 0.0]), "R": np.array([-1.0, -a, 0.0, 1.0])}  # z1 - body point
    M = np.diag([p["ms"], p["i_roll"], p["mu"], p["mu"]])
    C = np.zeros((4, 4))
    K = np.diag([0.0, 0.0, kt, kt])
    for side in "LR":
        M = M + b * np.outer(r[side], r[side])
        C = C + c * np.outer(r[side], r[side])
        K = K + k * np.outer(r[side], r[side])
    F = np.zeros((4, 2))
    F[2, 0] = F[3, 1] = kt
    Minv = np.linalg.inv(M)
    A = np.block([[np.zeros((4, 4)), np.eye(4)], [-Minv @ K, -Minv @ C]])
    B = np.vstack([np.zeros((4, 2)), Minv @ F])
    Cout = np.zeros((6, 8))
    Dout = np.zeros((6, 2))
    Cout[0, 0] = 1.0
    Cout[1, 1] = 1.0
    Cout[2, 2], Dout[2, 0] = 1.0, -1.0
    Cout[3, 3], Dout[3, 1] = 1.0, -1.0
    Cout[4, :4] = [1.0, -a, -1.0, 0.0]
    Cout[5, :4] = [1.0, a, 0.0, -1.0]
    return A, B, Cout, Dout


@pytest.mark.parametrize("b", [20.0, 0.0, 13.63])
def test_matches_the_hand_written_model(b):
    params = dict(P, b=b)
    car = HalfCar(layout="parallel")
    result = car.simulate(params)
    A, B, C, D = hand_written_half_car(params)
    t = car.grid.times
    road = car.road_profile()
    U = np.column_stack([road["left"], road["right"]])
    _, y, _ = signal.lsim((A, B, C, D), U, t, interp=False)  # exact for an ideal step
    names = ["z2", "roll", "tire_deflection_left", "tire_deflection_right",
             "suspension_deflection_left", "suspension_deflection_right"]
    for i, name in enumerate(names):
        np.testing.assert_allclose(result.outputs[name], y[:, i], rtol=1e-9, atol=1e-12)
    assert result.metrics["peak_roll"] == pytest.approx(np.max(np.abs(y[:, 1])), rel=1e-9)
    assert result.metrics["peak_z2"] == pytest.approx(np.max(np.abs(y[:, 0])), rel=1e-9)
    assert result.metrics["rms_roll"] == pytest.approx(math.sqrt(np.mean(y[:, 1] ** 2)), rel=1e-9)


def test_reference_roll_values_for_a_right_step():
    # docs/flagship.md: a 0.1 m right step gives 0.1405 -> 0.1327 rad (5.6 %).
    base = HalfCar(layout="base").simulate({"b": 0.0}).metrics["peak_roll"]
    parallel = HalfCar(layout="parallel").simulate({}).metrics["peak_roll"]
    assert base == pytest.approx(0.1405, abs=5e-4)
    assert parallel == pytest.approx(0.1327, abs=5e-4)
    assert 100 * (base - parallel) / base == pytest.approx(5.6, abs=0.1)


def test_static_roll_after_a_step():
    h = 0.1
    out = HalfCar(road={"kind": "step", "height": h, "side": "right", "start": 0.5}, t_end=20.0).simulate({}).outputs
    assert out["z2"][-1] == pytest.approx(h / 2, rel=1e-8)
    assert out["roll"][-1] == pytest.approx(h / (2 * P["a"]), rel=1e-8)  # linearised: phi = h / (2 a)


def test_symmetric_input_gives_no_roll():
    result = HalfCar(road={"kind": "half-sine", "height": 0.05, "side": "both"}).simulate({})
    assert np.max(np.abs(result.outputs["roll"])) < 1e-12
    np.testing.assert_allclose(
        result.outputs["tire_deflection_left"], result.outputs["tire_deflection_right"], rtol=1e-12, atol=1e-15
    )


@pytest.mark.parametrize("layout", ["parallel", "series"])
def test_a_symmetric_road_heaves_the_body_as_two_quarter_cars(layout):
    # The same road under both wheels: no roll, and each half of the body (M / 2) rides on
    # its own strut and wheel as a quarter car does, with the layout's default values.
    from doeflow.simulators import QuarterCar

    road = {"kind": "half-sine", "height": 0.05, "side": "both"}
    half = HalfCar(layout=layout, road=road).simulate({})
    quarter = QuarterCar(layout=layout, road={"kind": "half-sine", "height": 0.05}).simulate({"ms": 63.0})
    np.testing.assert_allclose(half.outputs["z2"], quarter.outputs["zs"], rtol=1e-9, atol=1e-12)
    assert np.max(np.abs(half.outputs["roll"])) < 1e-12


def test_left_and_right_roads_mirror_the_roll():
    right = HalfCar(road_right={"kind": "cosine", "height": 0.04}).simulate({})
    left = HalfCar(road_left={"kind": "cosine", "height": 0.04}).simulate({})
    np.testing.assert_allclose(left.outputs["roll"], -right.outputs["roll"], rtol=1e-12, atol=1e-15)
    assert left.metrics["rms_tire_deflection_left"] == pytest.approx(right.metrics["rms_tire_deflection_right"], rel=1e-12)


def test_metric_keys():
    metrics = HalfCar().simulate({}).metrics
    assert set(metrics) == {
        "peak_roll", "peak_z2", "rms_roll", "rms_z2",
        "rms_tire_deflection_left", "rms_tire_deflection_right",
        "rms_suspension_deflection_left", "rms_suspension_deflection_right",
        "h2_z2_acc", "h2_roll_acc", "h2_suspension_deflection_left", "h2_suspension_deflection_right",
        "h2_tire_load_left", "h2_tire_load_right",
    }


@pytest.mark.parametrize("b", [20.0, 0.0])
def test_h2_indices_on_two_independent_random_tracks(b):
    """Against a frequency integral of the hand-written model: road velocity w on each wheel a
    white noise of intensity (2 pi)^2 kappa v, the two tracks independent, so
    H2^2 = (2 pi)^2 kappa v / pi * sum over wheels of the integral over w > 0 of |H(jw) / jw|^2."""
    from scipy.integrate import quad

    params = dict(P, b=b)
    car = HalfCar(layout="parallel")
    metrics = car.simulate(params).metrics
    A, B, C, D = hand_written_half_car(params)
    acc = A[4:6]  # z2'' and phi'' rows
    outputs = {
        "h2_z2_acc": (acc[0], B[4]), "h2_roll_acc": (acc[1], B[5]),
        "h2_suspension_deflection_left": (C[4], D[4]), "h2_suspension_deflection_right": (C[5], D[5]),
        "h2_tire_load_left": (-params["kt"] * np.eye(8)[2], params["kt"] * np.array([1.0, 0.0])),
        "h2_tire_load_right": (-params["kt"] * np.eye(8)[3], params["kt"] * np.array([0.0, 1.0])),
    }
    intensity = (2 * math.pi) ** 2 * car.kappa * car.speed
    for name, (c, d) in outputs.items():
        def power(w):
            H = c @ np.linalg.solve(1j * w * np.eye(8) - A, B) + d
            return float(np.sum(np.abs(H / (1j * w)) ** 2))

        total = sum(quad(power, lo, hi, limit=400)[0] for lo, hi in ((1e-6, 1.0), (1.0, 200.0), (200.0, np.inf)))
        assert metrics[name] == pytest.approx(math.sqrt(intensity * total / math.pi), rel=1e-5), name


@pytest.mark.parametrize(
    "settings, fragment",
    [
        ({"road": {"kind": "step", "side": "middle"}}, "road.side: unknown value 'middle'"),
        ({"road": {"kind": "step"}, "road_left": {"kind": "step"}}, "not both"),
        ({"road_left": {"kind": "step", "side": "left"}}, "road_left.side"),
    ],
)
def test_road_errors(settings, fragment):
    with pytest.raises(ConfigError) as info:
        HalfCar(**settings)
    assert fragment in str(info.value)


@pytest.mark.parametrize("name, value, fragment", [("a", 0.0, "a: must be > 0"), ("i_roll", -1.0, "i_roll: must be > 0")])
def test_parameter_errors(name, value, fragment):
    with pytest.raises(ConfigError, match=fragment):
        HalfCar().simulate({name: value})
