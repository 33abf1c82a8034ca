"""Quarter-car physics against independent oracles.

* python-control simulating the source's transfer functions (Eq. 3-9, 3-10, 3-15),
  built in the test from the element laws, not from doeflow's realisation;
* SciPy's ``lsim`` (first- and zero-order hold) and ``quad``;
* closed-form solutions (a single mass on a spring, static equilibrium, steady-state sine);
* the published relative results of docs/flagship.md.
"""

from __future__ import annotations

import math

import control
import numpy as np
import pandas as pd
import pytest
from scipy import integrate, signal

from doeflow.errors import ConfigError
from doeflow.simulators import QuarterCar
from doeflow.simulators.kernel import simulate_batch
from doeflow.simulators.mechanics import ModelBuilder, OutputTerm, reduce_to_state_space

RNG = np.random.default_rng(20261213)
DEFAULTS = dict(ms=63.0, mu=12.0, k=24000.0, c=1200.0, b=20.0, kt=70000.0)


def random_designs(n, layout="parallel"):
    table = pd.DataFrame(
        {
            "ms": RNG.uniform(40, 90, n),
            "mu": RNG.uniform(8, 20, n),
            "k": RNG.uniform(18000, 30000, n),
            "c": RNG.uniform(600, 1800, n),
            "b": RNG.uniform(5, 35, n) if layout != "base" else np.zeros(n),
            "kt": RNG.uniform(50000, 90000, n),
        }
    )
    return table


def source_transfer_functions(p, layout):
    """Road-displacement transfer functions written from Eq. 3-7 to 3-17 with python-control."""
    s = control.tf("s")
    ms, mu, k, c, b, kt = (p[n] for n in ("ms", "mu", "k", "c", "b", "kt"))
    if layout == "parallel":
        Q = k / s + c + b * s
    elif layout == "base":
        Q = k / s + c
    else:
        Q = 1 / (1 / (c + p["k1"] / s) + 1 / (b * s + p["k2"] / s))
    Q = control.minreal(Q, verbose=False)
    den = ms * s * (mu * s**2 + kt) + ((mu + ms) * s**2 + kt) * Q
    zs = control.minreal(kt * Q / den, verbose=False)  # Eq. 3-9
    tire = control.minreal(-(s**2) * (ms * mu * s + (ms + mu) * Q) / den, verbose=False)  # Eq. 3-15
    suspension = control.minreal(-zs * ms * s / Q, verbose=False)  # from Eq. 3-7
    acc = control.minreal(s**2 * zs, verbose=False)  # Eq. 3-10
    inerter = control.minreal(-b * s**2 * suspension, verbose=False) if layout == "parallel" else None
    return {"zs": zs, "zs_acc": acc, "tire_deflection": tire, "suspension_deflection": suspension,
            "inerter_force": inerter}


@pytest.mark.parametrize("layout", ["parallel", "base"])
def test_metrics_match_python_control_on_random_designs(layout):
    car = QuarterCar(layout=layout)
    designs = random_designs(6, layout)
    ours = car.simulate_many(designs)
    t = car.grid.times
    road = car.road_profile()["road"]
    for i, row in designs.iterrows():
        tfs = source_transfer_functions(row, layout)
        expected = {}
        for name, tf in tfs.items():
            if tf is None:
                continue
            y = control.forced_response(tf, T=t, U=road).outputs
            expected[f"rms_{name}"] = math.sqrt(np.mean(y**2))
            if name in ("zs", "suspension_deflection"):
                expected[f"peak_{name}"] = np.max(np.abs(y))
        for metric, value in expected.items():
            assert ours.loc[i, metric] == pytest.approx(value, rel=1e-9), metric


@pytest.mark.parametrize("layout", ["parallel", "series", "parallel(spring(k), damper(c), series(inerter(b), spring(k2)))"])
@pytest.mark.parametrize("road", [None, {"kind": "sine-sweep", "f_end": 15.0}, {"kind": "cosine", "height": 0.03}])
def test_batched_kernel_matches_lsim_per_design(layout, road):
    car = QuarterCar(layout=layout, road=road)
    designs = random_designs(5)
    ours = car.simulate_many(designs)
    t = car.grid.times
    u = car.road_profile()["road"]
    for i, row in designs.iterrows():
        A, B, C, D, names = car.state_space(row.to_dict())
        _, y, _ = signal.lsim((A, B, C, D), u, t)
        for metric, channel in {**car.rms_metrics, **car.peak_metrics}.items():
            trace = y[:, names.index(channel)]
            value = np.max(np.abs(trace)) if metric.startswith("peak") else math.sqrt(np.mean(trace**2))
            assert ours.loc[i, metric] == pytest.approx(value, rel=1e-9), metric


def test_ideal_step_is_exact_against_zero_order_hold():
    # A zero-order hold represents a step at a sample instant exactly; FOH would ramp it.
    car = QuarterCar(road={"kind": "step", "height": 0.08, "start": 0.5}, t_end=3.0)
    row = dict(DEFAULTS, b=12.0)
    result = car.simulate(row)
    A, B, C, D, names = car.state_space(row)
    t = car.grid.times
    _, y, _ = signal.lsim((A, B, C, D), car.road_profile()["road"], t, interp=False)
    for name in ("zs", "zu", "suspension_deflection", "tire_deflection", "zs_acc"):
        np.testing.assert_allclose(result.outputs[name], y[:, names.index(name)], rtol=1e-9, atol=1e-12)


def test_single_mass_on_a_spring_is_exact():
    # x'' = (k/m)(u - x) with u a step of h: x = h (1 - cos w t), w = sqrt(k/m).
    m, k, h = 2.5, 1.0e4, 0.02
    builder = ModelBuilder()
    x = builder.add_coordinate("x", "m")
    road = builder.add_input("road")
    builder.add_tyre(x, "k", road)
    builder.add_output("x", OutputTerm("x", x))
    model = builder.build()
    ((_, ss),) = reduce_to_state_space(model, {"m": np.array([m]), "k": np.array([k])}, 1)
    w = math.sqrt(k / m)
    assert np.sort(np.linalg.eigvals(ss.A[0]).imag) == pytest.approx([-w, w], rel=1e-12)
    dt, n = 1e-3, 3001
    t = np.arange(n) * dt
    u = np.where(t >= 0.1 - 1e-12, h, 0.0)
    u_minus = u.copy()
    u_minus[100] = 0.0  # the left limit at the step
    response = simulate_batch(ss.A, ss.B, ss.C, ss.D, u[:, None], u_minus[:, None], dt, return_series=True)
    expected = np.where(t >= 0.1 - 1e-12, h * (1 - np.cos(w * (t - 0.1))), 0.0)
    np.testing.assert_allclose(response.series[0, :, 0], expected, atol=1e-9 * h, rtol=0)


def test_static_equilibrium_after_a_step():
    h = 0.07
    car = QuarterCar(layout="series", road={"kind": "step", "height": h, "start": 0.2}, t_end=30.0, dt=0.002)
    out = car.simulate({}).outputs
    assert out["zs"][-1] == pytest.approx(h, rel=1e-9)
    assert out["zu"][-1] == pytest.approx(h, rel=1e-9)
    assert abs(out["suspension_deflection"][-1]) < 1e-10
    assert abs(out["tire_deflection"][-1]) < 1e-10


@pytest.mark.parametrize("frequency", [1.5, 2.6, 8.0, 14.0])
def test_steady_state_sine_amplitude_equals_transfer_function(frequency):
    amplitude = 0.01
    car = QuarterCar(
        road={"kind": "sine-sweep", "amplitude": amplitude, "f_start": frequency, "f_end": frequency,
              "start": 0.0, "duration": 8.0},
        t_end=8.0,
    )
    out = car.simulate({}).outputs
    t = car.grid.times
    tail = t > 6.0  # every mode has decayed by e^-30 by then
    basis = np.column_stack([np.sin(2 * np.pi * frequency * t[tail]), np.cos(2 * np.pi * frequency * t[tail])])
    coef, *_ = np.linalg.lstsq(basis, out["zs"][tail], rcond=None)
    s = 2j * np.pi * frequency
    ms, mu, k, c, b, kt = (DEFAULTS[n] for n in ("ms", "mu", "k", "c", "b", "kt"))
    Q = k / s + c + b * s
    T = kt * Q / (ms * s * (mu * s**2 + kt) + ((mu + ms) * s**2 + kt) * Q)  # Eq. 3-9
    # The simulated input is the sampled sine joined linearly (first-order hold), whose
    # fundamental is the sine's scaled by the triangle kernel's transform sinc^2(f dt).
    hold = np.sinc(frequency * car.dt) ** 2
    assert math.hypot(*coef) == pytest.approx(amplitude * abs(T) * hold, rel=1e-7)


def _h2_by_quadrature(p, output, admittance=None):
    """(2 pi sqrt(kappa V)) ||T_w||_2 from Eq. 3-9/3-15 by numerical integration; the strut's
    ``admittance(p, s)`` defaults to the parallel layout's."""
    ms, mu, k, c, b, kt = (p[n] for n in ("ms", "mu", "k", "c", "b", "kt"))

    def T(w):
        s = 1j * w
        Q = k / s + c + b * s if admittance is None else admittance(p, s)
        den = ms * s * (mu * s**2 + kt) + ((mu + ms) * s**2 + kt) * Q
        zs = kt * Q / den
        if output == "zs_acc":
            return s * zs  # road velocity -> acceleration: s^2 T / s
        if output == "tire_load":
            return kt * (-(s**2) * (ms * mu * s + (ms + mu) * Q) / den) / s
        return -zs * ms * s / Q / s

    value = 0.0
    edges = [0, 5, 20, 60, 150, 400, 1000, 1e4, np.inf]
    for lo, hi in zip(edges[:-1], edges[1:]):
        value += integrate.quad(lambda w: abs(T(w)) ** 2, lo, hi, limit=400, epsabs=0, epsrel=1e-11)[0]
    norm = math.sqrt(2 * value / (2 * math.pi))  # two-sided integral over w, divided by 2 pi
    return 2 * math.pi * math.sqrt(5e-7 * 25.0) * norm


def test_h2_indices_match_frequency_domain_integration():
    car = QuarterCar()
    designs = random_designs(4)
    ours = car.simulate_many(designs)
    for i, row in designs.iterrows():
        for metric, output in (("h2_zs_acc", "zs_acc"), ("h2_tire_load", "tire_load"),
                               ("h2_suspension_deflection", "suspension_deflection")):
            assert ours.loc[i, metric] == pytest.approx(_h2_by_quadrature(row, output), rel=1e-6), metric


def test_a_node_with_no_position_at_rest_is_simulated_exactly():
    # A damper in series with an inerter beside the spring: the node between them has no
    # spring, so nothing fixes its position at rest, and A had a zero eigenvalue (b = 26
    # made it exactly singular).  The oracles: python-control on the strut's admittance,
    # and the H2 indices by quadrature.
    layout = "parallel(spring(k), series(damper(c), inerter(b)))"

    def admittance(p, s):  # for python-control's s and for a complex number alike
        return p["k"] / s + 1 / (1 / p["c"] + 1 / (p["b"] * s))

    car = QuarterCar(layout=layout)
    designs = pd.concat([random_designs(3), pd.DataFrame([{**DEFAULTS, "b": 26.0}])], ignore_index=True)
    ours = car.simulate_many(designs)
    t, road = car.grid.times, car.road_profile()["road"]
    s = control.tf("s")
    for i, row in designs.iterrows():
        ms, mu, kt = (row[n] for n in ("ms", "mu", "kt"))
        Q = control.minreal(admittance(row, s), verbose=False)
        den = ms * s * (mu * s**2 + kt) + ((mu + ms) * s**2 + kt) * Q
        zs = control.minreal(kt * Q / den, verbose=False)
        for name, tf in (("zs", zs), ("suspension_deflection", control.minreal(-zs * ms * s / Q, verbose=False))):
            y = control.forced_response(tf, T=t, U=road).outputs
            assert ours.loc[i, f"rms_{name}"] == pytest.approx(math.sqrt(np.mean(y**2)), rel=1e-8)
            assert ours.loc[i, f"peak_{name}"] == pytest.approx(np.max(np.abs(y)), rel=1e-8)
        for metric, output in (("h2_zs_acc", "zs_acc"), ("h2_tire_load", "tire_load")):
            expected = _h2_by_quadrature(row, output, admittance)
            assert ours.loc[i, metric] == pytest.approx(expected, rel=1e-6), metric


@pytest.mark.parametrize("layout", ["base", "parallel", "series"])
def test_an_undamped_strut_has_unbounded_h2_indices_and_exact_time_metrics(layout):
    # c = 0: the modes on the imaginary axis never decay, so under white-noise road velocity
    # every output's variance grows without bound (the Lyapunov equation is singular; SciPy
    # would perturb it and return a meaningless P).  The time window stays exact (lsim).
    car = QuarterCar(layout=layout)
    ours = car.simulate_many(pd.DataFrame([{"c": 0.0}, {"c": 1200.0}]))
    assert np.isinf(ours.loc[0, list(car.h2_metrics)].to_numpy(dtype=float)).all()
    assert np.isfinite(ours.loc[1, list(car.h2_metrics)].to_numpy(dtype=float)).all()
    A, B, C, D, names = car.state_space({"c": 0.0})
    assert np.max(np.linalg.eigvals(A).real) > -1e-9 * np.abs(A).max()  # undamped indeed
    _, y, _ = signal.lsim((A, B, C, D), car.road_profile()["road"], car.grid.times)
    for metric, channel in {**car.rms_metrics, **car.peak_metrics}.items():
        trace = y[:, names.index(channel)]
        value = np.max(np.abs(trace)) if metric.startswith("peak") else math.sqrt(np.mean(trace**2))
        assert ours.loc[0, metric] == pytest.approx(value, rel=1e-9, abs=1e-12), metric


def test_h2_body_acceleration_of_the_default_parallel_car():
    # The reference value for J1 with kappa = 5e-7, V = 25 m/s.
    assert QuarterCar().simulate({}).metrics["h2_zs_acc"] == pytest.approx(2.78, abs=0.01)


@pytest.mark.slow
def test_h2_agrees_with_a_long_iso_random_road_simulation():
    # Class B at 25 m/s; the H2 index uses the class's kappa.  A harmonic road with
    # spacing dn repeats every 1 / (dn V) s; averaging over whole periods after the
    # transient gives the response variance, which the H2 index predicts.
    road = {"kind": "iso8608", "class": "B", "speed": 25.0, "seed": 3, "n_min": 0.02, "n_max": 8.02, "n_waves": 400}
    period = 1.0 / (0.02 * 25.0)  # dn = 0.02 cycle/m
    car = QuarterCar(road=road, t_end=10 + 20 * period, dt=0.0005)
    result = car.simulate({})
    t = car.grid.times
    steady = t >= 10.0
    for metric, output in (("h2_zs_acc", "zs_acc"), ("h2_tire_load", "tire_load"),
                           ("h2_suspension_deflection", "suspension_deflection")):
        rms = math.sqrt(np.mean(result.outputs[output][steady][:-1] ** 2))
        assert rms == pytest.approx(result.metrics[metric], rel=0.01), metric


def test_parallel_against_base_under_the_default_bump():
    # docs/flagship.md: +10.6 % RMS(zs) and -36.1 % RMS(zt) from an independent computation
    # (the source reports 10.32 % and -33.06 % with its unstated bump).
    base = QuarterCar(layout="base").simulate({"b": 0.0}).metrics
    parallel = QuarterCar(layout="parallel").simulate({}).metrics

    def improvement(metric):
        return 100 * (base[metric] - parallel[metric]) / base[metric]

    assert improvement("rms_zs") == pytest.approx(10.6, abs=1.5)
    assert improvement("rms_tire_deflection") == pytest.approx(-36.1, abs=1.5)


def test_parallel_car_inerter_force_and_constraint_scale():
    metrics = QuarterCar().simulate({}).metrics
    # docs/flagship.md: the true RMS inerter force of the parallel car is about 160 N, and
    # RMS suspension deflections are about 0.004-0.007 m (not the source's 0.0223-0.0474).
    assert 140 < metrics["rms_inerter_force"] < 190
    assert 0.004 < metrics["rms_suspension_deflection"] < 0.007


def test_series_layout_is_stable_but_lightly_damped():
    result = QuarterCar(layout="series").simulate({})
    assert result.stable is True
    slowest = max(p.real for p in result.poles)
    assert slowest == pytest.approx(-1.06, abs=0.01)  # docs/flagship.md
    assert len(result.poles) == 6
    assert any("lightly damped" in note for note in result.notes)
    # Conjugate pairs are both listed.
    imags = sorted(p.imag for p in result.poles)
    np.testing.assert_allclose(imags, -np.asarray(imags[::-1]), rtol=1e-12)


def test_poles_report_frequency_and_damping():
    ms, mu, k, c, kt = 63.0, 12.0, 24000.0, 1200.0, 70000.0
    result = QuarterCar(layout="base").simulate({"b": 0.0})
    # Characteristic polynomial of the base car, written out.
    char = np.polymul([ms, c, k], [mu, c, k + kt]) - np.polyadd(np.zeros(5), np.polymul([c, k], [c, k]))
    roots = np.roots(char)
    np.testing.assert_allclose(
        sorted(abs(r) / (2 * np.pi) for r in roots), sorted(p.frequency_hz for p in result.poles), rtol=1e-9
    )
    np.testing.assert_allclose(
        sorted(-r.real / abs(r) for r in roots), sorted(p.damping_ratio for p in result.poles), rtol=1e-9
    )


def test_frequency_response_outputs_follow_the_source_equations():
    car = QuarterCar()
    f = np.linspace(0.1, 30, 300)
    H = car.frequency_response({}, f, ["zs", "zs_acc", "tire_deflection", "suspension_deflection"])
    s = 2j * np.pi * f
    ms, mu, k, c, b, kt = (DEFAULTS[n] for n in ("ms", "mu", "k", "c", "b", "kt"))
    Q = k / s + c + b * s
    den = ms * s * (mu * s**2 + kt) + ((mu + ms) * s**2 + kt) * Q
    zs = kt * Q / den
    np.testing.assert_allclose(H["zs"][:, 0], zs, rtol=1e-9)
    np.testing.assert_allclose(H["zs_acc"][:, 0], s**2 * zs, rtol=1e-9)
    np.testing.assert_allclose(H["tire_deflection"][:, 0], -(s**2) * (ms * mu * s + (ms + mu) * Q) / den, rtol=1e-9)
    np.testing.assert_allclose(H["suspension_deflection"][:, 0], -zs * ms * s / Q, rtol=1e-9)


def test_simulate_many_equals_simulate_row_by_row():
    car = QuarterCar()
    designs = random_designs(7)
    many = car.simulate_many(designs)
    for i, row in designs.iterrows():
        single = car.simulate(row.to_dict()).metrics
        for metric, value in single.items():
            assert many.loc[i, metric] == pytest.approx(value, rel=1e-12)


def test_mixed_structures_in_one_batch():
    # b = 0 removes the series inerter's inertia: a different state dimension.
    car = QuarterCar(layout="series")
    designs = pd.DataFrame({"b": [20.0, 0.0, 5.0], "c": [1200.0, 900.0, 1500.0]})
    many = car.simulate_many(designs)
    for i, row in designs.iterrows():
        assert many.loc[i, "rms_zs"] == pytest.approx(car.simulate(row.to_dict()).metrics["rms_zs"], rel=1e-12)


@pytest.mark.parametrize(
    "params, fragment",
    [
        ({"ms": 0.0}, "ms: must be > 0"),
        ({"mu": -1.0}, "mu: must be > 0"),
        ({"k": -1.0}, "k: must be >= 0"),
        ({"c": -0.1}, "c: must be >= 0"),
        ({"b": -2.0}, "b: must be >= 0"),
        ({"kt": 0.0}, "kt: must be > 0"),
        ({"k": float("nan")}, "k: must be finite"),
        ({"c": float("inf")}, "c: must be finite"),
        ({"c1": 2400.0}, "c1: unknown parameter"),
    ],
)
def test_invalid_parameters_are_input_errors(params, fragment):
    with pytest.raises(ConfigError) as info:
        QuarterCar().simulate(params, path="--set")
    assert fragment in str(info.value) and "--set" in str(info.value)


@pytest.mark.parametrize(
    "settings, fragment",
    [
        ({"layout": "triangle"}, "layout: unknown value 'triangle'"),
        ({"t_end": 1.0005}, "t_end: must be a whole number"),
        ({"dt": -0.001}, "dt: must be > 0"),
        ({"road": {"kind": "half-sine", "duration": 0}}, "road.duration: must be > 0"),
        ({"road": {"kind": "half-sin"}}, "did you mean 'half-sine'"),
        ({"road": {"height": 0.05, "lenght": 1}}, "road.lenght: unknown key"),
        ({"road": {"kind": "step", "side": "right"}}, "half-car only"),
    ],
)
def test_invalid_settings_are_input_errors(settings, fragment):
    with pytest.raises(ConfigError) as info:
        QuarterCar(**settings)
    assert fragment in str(info.value)
