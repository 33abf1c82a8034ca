"""Inertance from a mechanism: what inerter a gear train, a ball screw or a hydraulic motor makes.

An inerter's inertance ``b`` [kg] is the mass a flywheel appears to have at the strut's
terminals.  For a flywheel of inertia ``J`` [kg m^2] driven through a transmission of ratio
``g`` [rad/m] (flywheel rotation per metre of strut travel), ``b = J g^2``:

* ``gear``: rack and pinion (pinion radius ``r1``), gear wheel ``r2`` on the pinion's shaft,
  flywheel pinion ``r3`` meshing with the gear: ``g = r2 / (r1 r3)``, ``b = J (r2 / (r1 r3))^2``.
* ``screw``: a ball screw of lead ``P`` [m per revolution]: ``g = 2 pi / P``, ``b = J (2 pi / P)^2``.
* ``hydraulic``: a piston of area ``A`` [m^2] driving a motor of displacement ``D`` [m^3 per
  radian]: ``g = A / D``, ``b = J (A / D)^2``.

All inputs in SI units.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Callable, Mapping

from doeflow.errors import ConfigError
from doeflow.registry import unknown_choice

__all__ = ["INERTANCE_KINDS", "InertanceKind", "inertance", "gear_inertance", "screw_inertance", "hydraulic_inertance"]


def gear_inertance(J: float, r1: float, r2: float, r3: float) -> float:
    """Rack, pinion ``r1``, gear ``r2``, flywheel pinion ``r3``, flywheel inertia ``J``."""
    return J * (r2 / (r1 * r3)) ** 2


def screw_inertance(J: float, P: float) -> float:
    """Ball screw of lead ``P`` (m per revolution) driving a flywheel of inertia ``J``."""
    return J * (2.0 * math.pi / P) ** 2


def hydraulic_inertance(J: float, A: float, D: float) -> float:
    """Piston of area ``A`` driving a motor of displacement ``D`` per radian with inertia ``J``."""
    return J * (A / D) ** 2


@dataclass(frozen=True)
class InertanceKind:
    function: Callable[..., float]
    parameters: Mapping[str, str]  # name -> meaning and unit


INERTANCE_KINDS: dict[str, InertanceKind] = {
    "gear": InertanceKind(gear_inertance, {
        "J": "flywheel inertia [kg m^2]", "r1": "rack pinion radius [m]", "r2": "gear wheel radius [m]",
        "r3": "flywheel pinion radius [m]"}),
    "screw": InertanceKind(screw_inertance, {"J": "flywheel inertia [kg m^2]", "P": "lead [m per revolution]"}),
    "hydraulic": InertanceKind(hydraulic_inertance, {
        "J": "motor and flywheel inertia [kg m^2]", "A": "piston area [m^2]", "D": "motor displacement [m^3/rad]"}),
}


def inertance(kind: str, params: Mapping[str, float], field: str = "--set") -> float:
    """The inertance [kg] of mechanism ``kind`` with ``params`` (every one required, all > 0).

    Raises
    ------
    ConfigError
        Naming the kind or parameter and what is allowed.
    """
    if kind not in INERTANCE_KINDS:
        raise unknown_choice("KIND", kind, sorted(INERTANCE_KINDS))
    spec = INERTANCE_KINDS[kind]
    for name in params:
        if name not in spec.parameters:
            raise ConfigError(f"{field} {name}: not a parameter of {kind}; valid: {', '.join(spec.parameters)}")
    values = {}
    for name, meaning in spec.parameters.items():
        if name not in params:
            raise ConfigError(f"{field} {name}: required for {kind} ({meaning})")
        value = params[name]
        if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
            raise ConfigError(f"{field} {name}: expected a finite number, got {value!r}")
        if not value > 0:
            raise ConfigError(f"{field} {name}: must be > 0 ({meaning}), got {value:g}")
        values[name] = float(value)
    return spec.function(**values)
