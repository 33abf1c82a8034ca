"""Simulators: the protocol, the inerter suspension models, roads, networks, backends.

Registry :data:`MODELS` maps model names to classes; :func:`make_simulator` also accepts
``python:package.module:function`` addresses.
"""

from __future__ import annotations

from typing import Any

from doeflow.registry import Registry
from doeflow.simulators.base import ParameterSpec, Pole, SimResult, Simulator, validate_parameter_table
from doeflow.simulators.networks import LAYOUTS, Damper, Inerter, Network, Parallel, Series, Spring, parse_network, resolve_layout
from doeflow.simulators.python_backend import PythonSimulator
from doeflow.simulators.roads import ROADS, Road, iso8608_kappa, make_road
from doeflow.simulators.vehicles import HalfCar, LinearVehicle, QuarterCar

MODELS = Registry("simulator model")
MODELS["quarter-car"] = QuarterCar
MODELS["half-car"] = HalfCar

__all__ = [
    "MODELS",
    "make_simulator",
    "Simulator",
    "SimResult",
    "ParameterSpec",
    "Pole",
    "validate_parameter_table",
    "QuarterCar",
    "HalfCar",
    "LinearVehicle",
    "PythonSimulator",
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


def make_simulator(model: str, field: str = "simulator.model", **settings: Any):
    """Build a simulator by registry name or backend address.

    Parameters
    ----------
    model : str
        ``quarter-car``, ``half-car`` or ``python:package.module:function``.
    settings
        Model settings (``layout``, ``road``, ``t_end``, ``dt``, ...).
    """
    if isinstance(model, str) and model.startswith("python:"):
        if settings:
            from doeflow.errors import ConfigError

            raise ConfigError(
                f"simulator.{next(iter(settings))}: does not apply to a python: model"
            )
        return PythonSimulator(model[len("python:"):])
    cls = MODELS.lookup(model, field)
    return cls(**settings)
