"""Inertance from a mechanism, against the source's numbers and an energy balance."""

from __future__ import annotations

import json
import math

import pytest

from doeflow.errors import ConfigError
from doeflow.pipelines.cli import main
from doeflow.simulators.inertance import inertance


def test_the_source_gear_train_gives_10_kg(capsys):
    # J 0.04 g m^2, rack pinion 10 mm, gear 50 mm, flywheel pinion 10 mm: the source's 10 kg.
    params = {"J": 4e-5, "r1": 0.01, "r2": 0.05, "r3": 0.01}
    assert inertance("gear", params) == pytest.approx(10.0, rel=1e-12)
    flags = sum((["--set", f"{k}={v}"] for k, v in params.items()), [])
    assert main(["inertance", "gear", *flags, "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out == {"kind": "gear", "params": params, "b": pytest.approx(10.0, rel=1e-12)}


@pytest.mark.parametrize(
    "kind, params, ratio",
    [
        # Flywheel rotation per metre of strut travel, from the kinematics of each mechanism.
        ("gear", {"J": 2e-4, "r1": 0.012, "r2": 0.04, "r3": 0.008}, 0.04 / 0.012 / 0.008),
        ("screw", {"J": 1e-4, "P": 0.01}, 2 * math.pi / 0.01),
        ("hydraulic", {"J": 3e-5, "A": 1.2e-3, "D": 2e-6}, 1.2e-3 / 2e-6),
    ],
)
def test_inertance_stores_the_flywheel_energy(kind, params, ratio):
    # At strut speed v the flywheel turns at ratio * v; its kinetic energy J w^2 / 2 must be
    # b v^2 / 2 for the inerter to be equivalent.
    v = 0.7
    energy = 0.5 * params["J"] * (ratio * v) ** 2
    assert 0.5 * inertance(kind, params) * v**2 == pytest.approx(energy, rel=1e-12)


@pytest.mark.parametrize(
    "args, fragment",
    [
        (["screw", "--set", "J=1e-4", "--set", "P=0"], "--set P: must be > 0"),
        (["screw", "--set", "J=-1e-4", "--set", "P=0.01"], "--set J: must be > 0"),
        (["gear", "--set", "J=1e-4"], "--set r1: required for gear"),
        (["hydraulic", "--set", "J=1", "--set", "A=1", "--set", "D=1", "--set", "Q=1"], "--set Q: not a parameter"),
        (["worm", "--set", "J=1"], "KIND: unknown value 'worm'"),
    ],
)
def test_bad_inertance_input_exits_2_naming_the_parameter(capsys, args, fragment):
    assert main(["inertance", *args]) == 2
    err = capsys.readouterr().err
    assert fragment in err and len(err.strip().splitlines()) == 1


def test_the_api_raises_for_non_positive_values():
    with pytest.raises(ConfigError, match="r3: must be > 0"):
        inertance("gear", {"J": 1e-4, "r1": 0.01, "r2": 0.05, "r3": 0.0})
