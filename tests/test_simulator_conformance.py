"""Shared behaviour of every simulator backend (one test body, every registry entry)."""

from __future__ import annotations

import re

import numpy as np
import pandas as pd
import pytest

from doeflow.errors import ConfigError
from doeflow.simulators import MODELS, Simulator, make_simulator

BACKENDS = {name: (name, {"x": "k"} if name == "quarter-car" else {}) for name in MODELS}
BACKENDS["python"] = ("python:tests.toy_models:branin", {})

DESIGNS = {
    "quarter-car": pd.DataFrame({"k": [18000.0, 24000.0, 30000.0], "b": [5.0, 20.0, 35.0]}),
    "half-car": pd.DataFrame({"k": [20000.0, 28000.0], "b": [10.0, 30.0], "kt": [60000.0, 80000.0]}),
    "python": pd.DataFrame({"x1": [-5.0, 0.0, 10.0], "x2": [0.0, 7.5, 15.0]}),
    "quarter-car-mechanism": pd.DataFrame({"k": [20000.0, 28000.0], "J": [2e-5, 5e-5], "backlash": [0.0, 1e-4]}),
}


@pytest.fixture(params=sorted(BACKENDS))
def backend(request):
    model, _ = BACKENDS[request.param]
    return request.param, make_simulator(model)


def test_implements_the_protocol(backend):
    _, sim = backend
    assert isinstance(sim, Simulator)
    assert isinstance(sim.settings(), dict) and sim.settings()["model"] == sim.model


def test_simulate_many_equals_simulate(backend):
    name, sim = backend
    designs = DESIGNS[name]
    many = sim.simulate_many(designs)
    assert list(many.index) == list(designs.index)
    if sim.metric_names:
        assert set(sim.metric_names) <= set(many.columns)
    for i, row in designs.iterrows():
        single = sim.simulate(row.to_dict()).metrics
        for metric, value in single.items():
            assert many.loc[i, metric] == pytest.approx(value, rel=1e-12)


def test_deterministic(backend):
    name, sim = backend
    first = sim.simulate_many(DESIGNS[name])
    second = make_simulator(sim.model).simulate_many(DESIGNS[name])
    pd.testing.assert_frame_equal(first, second, rtol=0, atol=0)


def test_unknown_parameter_is_an_input_error(backend):
    _, sim = backend
    if not sim.parameters:
        pytest.fail("every shipped backend declares its parameters")
    with pytest.raises(ConfigError, match="unknown parameter"):
        sim.simulate({"no_such_parameter": 1.0}, path="--set")


def test_unknown_model_lists_the_registry():
    with pytest.raises(ConfigError) as info:
        make_simulator("full-car")
    assert "quarter-car" in str(info.value) and "half-car" in str(info.value)


@pytest.mark.parametrize(
    "model, fragment",
    [
        ("python:tests.toy_models", "expected 'python:package.module:function'"),
        ("python:no_such_module_xyz:f", "cannot import module"),
        ("python:tests.toy_models:nope", "has no attribute 'nope'"),
        ("python:tests.toy_models:PARAMETERS", "is not callable"),
    ],
)
def test_python_backend_address_errors(model, fragment):
    with pytest.raises(ConfigError, match=fragment) as info:
        make_simulator(model)
    assert str(info.value).startswith("simulator.model: ")
    # Each caller names the field its user wrote: the CLI's MODEL argument, for one.
    with pytest.raises(ConfigError, match=fragment) as info:
        make_simulator(model, field="MODEL")
    assert str(info.value).startswith("MODEL: ")


def test_python_backend_reports_failures_as_simulation_errors():
    from doeflow.errors import SimulationError

    sim = make_simulator("python:tests.toy_models:flaky")
    with pytest.raises(SimulationError, match="solver diverged"):
        sim.simulate({"x1": 9.0, "x2": 1.0})
    with pytest.raises(SimulationError, match="nan"):
        sim.simulate({"x1": 1.0, "x2": 14.0})
    assert np.isfinite(sim.simulate({"x1": 1.0, "x2": 1.0}).metrics["branin"])


@pytest.mark.parametrize("kind, fragment", [(1, "returned float, expected a dict of metrics"),
                                            (2, "metric 'f' is not a number ('0.5')"),
                                            (3, "metric 'f' is not a number ([0.5])")])
def test_python_backend_refuses_what_is_not_a_dict_of_numbers(kind, fragment):
    from doeflow.errors import SimulationError

    sim = make_simulator("python:tests.toy_models:returns")
    assert sim.simulate({"kind": 0.0, "x": 0.5}).metrics == {"f": 0.5}
    with pytest.raises(SimulationError, match=re.escape(fragment)):
        sim.simulate({"kind": float(kind), "x": 0.5})


def test_a_python_model_edited_after_this_process_imported_it_runs_its_new_code(tmp_path, monkeypatch):
    # A long-lived process (an external Dask cluster's worker, a second study in one
    # interpreter) that builds the model again after an edit must run the edited code, not the
    # module it imported before: the edit keeps the file's size, and is made within the second
    # (Python's bytecode cache, checked by mtime and size, would pass for current).
    (tmp_path / "edited_model.py").write_text("from helper_of_edited import scale\n"
                                              "def model(params):\n    return {'y': scale * params['x']}\n")
    (tmp_path / "helper_of_edited.py").write_text("scale = 1.0\n")
    monkeypatch.syspath_prepend(str(tmp_path))
    for name in ("edited_model", "helper_of_edited"):
        monkeypatch.delitem(__import__("sys").modules, name, raising=False)
    first = make_simulator("python:edited_model:model")
    assert first.simulate({"x": 3.0}).metrics == {"y": 3.0}
    (tmp_path / "helper_of_edited.py").write_text("scale = 2.0\n")  # a helper the model imports
    second = make_simulator("python:edited_model:model")
    assert second.settings()["source_sha256"] != first.settings()["source_sha256"]
    assert second.simulate({"x": 3.0}).metrics == {"y": 6.0}
    (tmp_path / "edited_model.py").write_text("from helper_of_edited import scale\n"
                                              "def model(params):\n    return {'y': scale - params['x']}\n")
    assert make_simulator("python:edited_model:model").simulate({"x": 3.0}).metrics == {"y": -1.0}
    for name in ("edited_model", "helper_of_edited"):
        __import__("sys").modules.pop(name, None)
