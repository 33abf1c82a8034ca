"""Simulators: the protocol, the inerter suspension models, roads, networks, backends.

Two registries, the plug-in points: :data:`MODELS` maps model names to classes
(``quarter-car``), :data:`BACKENDS` maps address prefixes to backend classes
(``python:package.module:function``); a backend builds itself with
``from_address(address, names=..., **settings)``.
"""

from __future__ import annotations

from typing import Any

from doeflow.errors import ConfigError
from doeflow.registry import Registry, unknown_choice
from doeflow.simulators.base import (RESERVED_NAMES, ParameterSpec, Pole, SimResult, Simulator, reserved_reason,
                                    validate_parameter_table)
from doeflow.simulators.networks import LAYOUTS, Damper, Inerter, Network, Parallel, Series, Spring, parse_network, resolve_layout
from doeflow.simulators.python_backend import PythonSimulator
from doeflow.simulators.roads import ROADS, Road, iso8608_kappa, make_road
from doeflow.simulators.fmu_backend import FmuSimulator
from doeflow.simulators.mechanism import QuarterCarMechanism
from doeflow.simulators.vehicles import LinearVehicle, QuarterCar
from doeflow.simulators.half_car import HalfCar

MODELS = Registry("simulator model")
MODELS["quarter-car"] = QuarterCar
MODELS["half-car"] = HalfCar
MODELS["quarter-car-mechanism"] = QuarterCarMechanism

#: Simulator backends by address prefix: ``PREFIX:ADDRESS``.
BACKENDS = Registry("simulator backend")
BACKENDS.register("python")(PythonSimulator)
BACKENDS.register("fmu")(FmuSimulator)

__all__ = [
    "MODELS",
    "BACKENDS",
    "make_simulator",
    "model_forms",
    "Simulator",
    "SimResult",
    "ParameterSpec",
    "Pole",
    "validate_parameter_table",
    "RESERVED_NAMES",
    "reserved_reason",
    "QuarterCar",
    "QuarterCarMechanism",
    "HalfCar",
    "LinearVehicle",
    "PythonSimulator",
    "FmuSimulator",
    "Network",
    "Spring",
    "Damper",
    "Inerter",
    "Series",
    "Parallel",
    "LAYOUTS",
    "parse_network",
    "resolve_layout",
    "ROADS",
    "Road",
    "make_road",
    "iso8608_kappa",
]


def model_forms() -> list[str]:
    """Every valid ``model``: the registered models, then each backend's address form (``python:pkg.module:function``)."""
    return sorted(MODELS) + [f"{name}:{BACKENDS[name].ADDRESS}" for name in BACKENDS]


def make_simulator(model: str, field: str = "simulator.model", **settings: Any):
    """Build a simulator by registry name or backend address.

    Parameters
    ----------
    model : str
        ``quarter-car``, ``half-car``, ``quarter-car-mechanism``, ``python:package.module:function``
        or ``fmu:FILE.fmu``.
    settings
        Model settings (``layout``, ``road``, ``t_end``, ``dt``, ...).
    """
    prefix, separator, address = model.partition(":") if isinstance(model, str) else ("", "", "")
    if separator and prefix in BACKENDS:
        names = {"model": field, **(settings.pop("names", None) or {})}  # how messages name the model's field
        return BACKENDS[prefix].from_address(address, names=names, **settings)
    if not isinstance(model, str) or model not in MODELS:  # the valid names include the backends' address forms
        raise unknown_choice(field, model, model_forms())
    cls = MODELS[model]
    if "fmu" in settings:
        raise ConfigError(f"{(settings.get('names') or {}).get('fmu', 'simulator.fmu')}: applies to fmu: models only")
    return cls(**settings)
