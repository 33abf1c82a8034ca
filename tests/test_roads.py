"""Road profiles: shapes, spectra and input errors."""

from __future__ import annotations

import math

import numpy as np
import pytest

from doeflow.errors import ConfigError
from doeflow.simulators.roads import ROADS, Iso8608, iso8608_kappa, make_road

T = np.arange(0, 5.0 + 5e-4, 1e-3)


def test_half_sine_shape_and_area():
    road = make_road({"kind": "half-sine", "height": 0.05, "duration": 0.09, "start": 1.0})
    h = road.height_at(T)
    assert h.max() == pytest.approx(0.05, rel=1e-3)
    assert np.all(h[(T < 1.0) | (T > 1.09 + 1e-9)] == 0)
    assert np.trapezoid(h, T) == pytest.approx(2 * 0.05 * 0.09 / math.pi, rel=1e-3)


def test_cosine_bump_is_smooth_and_peaks_at_height():
    h = make_road({"kind": "cosine", "height": 0.03, "duration": 0.2, "start": 0.5}).height_at(T)
    assert h.max() == pytest.approx(0.03, rel=1e-6)
    assert np.max(np.abs(np.diff(h))) < 0.03 * 2 * math.pi / 0.2 * 1e-3 * 0.51


def test_ideal_step_has_a_left_limit_and_a_ramp_is_continuous():
    plus, minus = make_road({"kind": "step", "height": 0.1, "start": 1.0}).sample(T)
    k = int(np.argmax(plus > 0))
    assert T[k] == pytest.approx(1.0)
    assert plus[k] == 0.1 and minus[k] == 0.0
    assert np.array_equal(plus[k + 1:], minus[k + 1:])
    plus, minus = make_road({"kind": "step", "height": 0.1, "start": 1.0, "ramp": 0.05}).sample(T)
    assert np.array_equal(plus, minus)
    assert plus[np.searchsorted(T, 1.025)] == pytest.approx(0.05, rel=1e-6)


@pytest.mark.parametrize("law", ["linear", "log"])
def test_sine_sweep_covers_its_band(law):
    road = make_road({"kind": "sine-sweep", "amplitude": 0.01, "f_start": 1.0, "f_end": 10.0,
                      "start": 0.0, "duration": 5.0, "law": law})
    t = np.linspace(0, 5, 200001)
    h = road.height_at(t)
    crossings = np.count_nonzero(np.diff(np.signbit(h)))
    # Zero crossings = 2 x the number of cycles = 2 * integral of f(t) dt.
    cycles = (1.0 + 10.0) / 2 * 5.0 if law == "linear" else 1.0 * 5.0 * (10.0 - 1) / math.log(10.0)
    assert crossings == pytest.approx(2 * cycles, abs=2)
    assert np.max(np.abs(h)) == pytest.approx(0.01, rel=1e-4)


def test_iso8608_kappa_and_variance():
    # Class values: Gd(n0) = 16e-6 * 4^i m^3; kappa = Gd(n0) n0^2 / 2.
    assert iso8608_kappa("A") == pytest.approx(16e-6 * 0.01 / 2)
    assert iso8608_kappa("C") == pytest.approx(256e-6 * 0.01 / 2)
    road = Iso8608(road_class="D", speed=20.0, seed=1, n_min=0.05, n_max=2.0, n_waves=3000)
    n, amplitude, _ = road.harmonics()
    # Variance = integral of Gd over the band: Gd0 n0^2 (1/n_min - 1/n_max).
    expected = 1024e-6 * 0.01 * (1 / 0.05 - 1 / 2.0)
    assert np.sum(amplitude**2 / 2) == pytest.approx(expected, rel=1e-3)
    # With n_min a multiple of dn, every harmonic and every cross term completes whole
    # (half-)cycles in 1 / (dn V) s, so the sample mean square equals the sum of the
    # harmonics' mean squares (to rounding; the samples alias no harmonic).
    short = Iso8608(road_class="D", speed=20.0, seed=1, n_min=0.02, n_max=2.0, n_waves=396)
    _, amplitude, _ = short.harmonics()
    period = 1.0 / (0.005 * 20.0)
    t = np.linspace(0, period, 20000, endpoint=False)
    h = short.height_at(t)
    assert np.mean(h**2) == pytest.approx(np.sum(amplitude**2 / 2), rel=1e-9)


def test_iso8608_is_seeded():
    a = make_road({"kind": "iso8608", "class": "B", "seed": 7}).height_at(T)
    b = make_road({"kind": "iso8608", "class": "B", "seed": 7}).height_at(T)
    c = make_road({"kind": "iso8608", "class": "B", "seed": 8}).height_at(T)
    assert np.array_equal(a, b)
    assert not np.allclose(a, c)


def test_csv_road(tmp_path):
    path = tmp_path / "road.csv"
    path.write_text("time,height\n0,0\n1,0.02\n2,0\n")
    road = make_road({"kind": "csv", "path": str(path)})
    assert road.height_at(np.array([0.5, 1.0, 1.5, 3.0])).tolist() == pytest.approx([0.01, 0.02, 0.01, 0.0])


@pytest.mark.parametrize(
    "content, fragment",
    [
        (None, "no such file"),
        ("t,h\n0,0\n1,1\n", "needs the columns time, height"),
        ("time,height\n0,0\n0,1\n", "time must increase"),
        ("time,height\n0,0\n1,abc\n", "non-numeric"),
        ("time,height\n0,0\n", "at least two rows"),
    ],
)
def test_csv_errors(tmp_path, content, fragment):
    path = tmp_path / "road.csv"
    if content is not None:
        path.write_text(content)
    with pytest.raises(ConfigError) as info:
        make_road({"kind": "csv", "path": str(path)}, "simulator.road")
    assert "simulator.road.path" in str(info.value) and fragment in str(info.value)


@pytest.mark.parametrize(
    "settings, fragment",
    [
        ({"kind": "bump"}, "simulator.road.kind: unknown value 'bump'"),
        ({"kind": "half-sine", "height": float("nan")}, "simulator.road.height: must be finite"),
        ({"kind": "half-sine", "duration": -1.0}, "simulator.road.duration: must be > 0"),
        ({"kind": "sine-sweep", "law": "cubic"}, "simulator.road.law: unknown value 'cubic'"),
        ({"kind": "iso8608", "class": "J"}, "simulator.road.class: unknown value 'J'"),
        ({"kind": "iso8608", "n_min": 1.0, "n_max": 0.5}, "simulator.road.n_max: must be > n_min"),
        ({"kind": "step", "height": "high"}, "simulator.road.height: expected a number"),
    ],
)
def test_road_errors_name_the_field(settings, fragment):
    with pytest.raises(ConfigError) as info:
        make_road(settings, "simulator.road")
    assert fragment in str(info.value)


def test_registry_lists_every_kind():
    assert {"half-sine", "cosine", "step", "sine-sweep", "iso8608", "csv", "flat"} <= set(ROADS)


@pytest.mark.parametrize(
    "model, settings, fragment",
    [
        ("quarter-car", {"road": {"kind": "half-sine", "start": 2.0}, "t_end": 2.0},
         "simulator.road.start: 2 s is not before simulator.t_end = 2 s"),
        ("quarter-car", {"road": {"kind": "step", "start": 3.0}, "t_end": 2.0}, "simulator.road.start: 3 s"),
        ("quarter-car", {"road": {"kind": "sine-sweep", "start": 2.5}, "t_end": 2.0}, "simulator.road.start: 2.5 s"),
        ("quarter-car", {"road": {"kind": "cosine", "height": 0.0}}, "simulator.road.height: must not be 0"),
        ("quarter-car-mechanism", {"road": {"kind": "half-sine", "start": 1.0}, "t_end": 0.5},
         "simulator.road.start: 1 s is not before simulator.t_end = 0.5 s"),
        ("half-car", {"road_left": {"kind": "step", "start": 9.0}, "road_right": {"kind": "step"}},
         "simulator.road_left.start: 9 s"),
        ("half-car", {"road": {"kind": "step", "start": 6.0, "side": "both"}}, "simulator.road.start: 6 s"),
    ],
)
def test_a_road_level_over_the_whole_window_is_refused(model, settings, fragment):
    # Every time-domain metric of such a study would be exactly 0: refused with the field.
    from doeflow.simulators import make_simulator

    names = {key: f"simulator.{key}" for key in ("road", "road_left", "road_right", "t_end", "dt")}
    with pytest.raises(ConfigError) as info:
        make_simulator(model, names=names, **settings)
    assert fragment in str(info.value) and 'kind = "flat"' in str(info.value)


@pytest.mark.parametrize(
    "model, settings, at_rest",
    [
        ("quarter-car", {"road": {"kind": "flat"}, "t_end": 0.5}, True),
        ("quarter-car", {"road": {"kind": "half-sine", "start": 1.998}, "t_end": 2.0}, False),
        ("quarter-car", {"road": {"kind": "step", "start": 2.0}, "t_end": 2.0}, False),  # jumps at the last sample
        ("half-car", {"road_left": {"kind": "flat"}, "road_right": {"kind": "step", "start": 1.0}}, False),
    ],
)
def test_a_road_that_is_meant_level_or_moves_inside_the_window_is_simulated(model, settings, at_rest):
    from doeflow.simulators import make_simulator

    metrics = make_simulator(model, **settings).simulate({}).metrics
    largest_rms = max(abs(v) for name, v in metrics.items() if name.startswith("rms_"))
    assert (largest_rms == 0.0) == at_rest, metrics
