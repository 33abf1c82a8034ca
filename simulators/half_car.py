"""Half-car roll model: body heave and roll, a wheel and a strut network on each side.

``ms z2'' = F_L + F_R,  i_roll phi'' = a (F_R - F_L)``, with each strut between a wheel and
the body point ``z2 -/+ a phi`` (the body equations the source leaves out, docs/models.md).
"""

from __future__ import annotations

from typing import Mapping

from doeflow.errors import ConfigError
from doeflow.simulators.base import ParameterSpec
from doeflow.simulators.mechanics import ModelBuilder, OutputTerm, Term, difference
from doeflow.simulators.roads import Step, make_road
from doeflow.simulators.vehicles import STRUT_AND_TYRE, LinearVehicle, _mass
from doeflow.simulators.weighting import metrics_on_request
from doeflow.validation import as_choice, join_path

__all__ = ["HalfCar"]


class HalfCar(LinearVehicle):
    """Half-car roll model: body heave and roll, two wheels, one strut per side."""

    model = "half-car"
    base_parameters = (
        _mass("ms", 126.0, "body mass"),
        ParameterSpec("i_roll", 15.1, "kg m^2", "roll moment of inertia", exclusive_minimum=0.0),
        _mass("mu", 12.0, "wheel mass (each side)"),
        ParameterSpec("a", 0.6, "m", "half track", exclusive_minimum=0.0),
    ) + STRUT_AND_TYRE
    rms_metrics = {
        "rms_roll": "roll",
        "rms_z2": "z2",
        "rms_tire_deflection_left": "tire_deflection_left",
        "rms_tire_deflection_right": "tire_deflection_right",
        "rms_suspension_deflection_left": "suspension_deflection_left",
        "rms_suspension_deflection_right": "suspension_deflection_right",
    }
    peak_metrics = {"peak_roll": "roll", "peak_z2": "z2"}
    # Random road under both wheels: two independent tracks of the same roughness.
    h2_metrics = {
        "h2_z2_acc": "z2_acc",
        "h2_roll_acc": "roll_acc",
        "h2_suspension_deflection_left": "suspension_deflection_left",
        "h2_suspension_deflection_right": "suspension_deflection_right",
        "h2_tire_load_left": "tire_load_left",
        "h2_tire_load_right": "tire_load_right",
    }
    weighted_metrics = metrics_on_request("z2_acc")

    def _build(self, network):
        b = ModelBuilder()
        z2 = b.add_coordinate("z2", "ms")
        roll = b.add_coordinate("roll", "i_roll")
        wheels = {"left": b.add_coordinate("z1_left", "mu"), "right": b.add_coordinate("z1_right", "mu")}
        sign = {"left": -1.0, "right": 1.0}
        b.add_output("z2", OutputTerm("x", z2), unit="m")
        b.add_output("roll", OutputTerm("x", roll), unit="rad")
        b.add_output("z2_acc", OutputTerm("a", z2), unit="m/s^2")
        b.add_output("roll_acc", OutputTerm("a", roll), unit="rad/s^2")
        for side in ("left", "right"):
            body = (Term(z2[0].coordinate), Term(roll[0].coordinate, sign[side], "a"))
            first_element = len(b.elements)
            forces = network.realise(b, body, wheels[side], prefix=f"{side}_node")
            road = b.add_input(side)
            b.add_tyre(wheels[side], "kt", road)
            wheel = wheels[side]
            b.add_output(f"z1_{side}", OutputTerm("x", wheel), unit="m")
            b.add_output(
                f"tire_deflection_{side}", OutputTerm("x", wheel), OutputTerm("u", input=road, scale=-1.0), unit="m"
            )
            b.add_output(f"suspension_deflection_{side}", OutputTerm("x", difference(body, wheel)), unit="m")
            inerters = [i for i in range(first_element, len(b.elements)) if b.elements[i].kind == "inerter"]
            b.add_output(f"inerter_force_{side}", *b.element_force_terms(inerters[:1]), unit="N")
            b.add_output(f"strut_force_{side}", *b.element_force_terms(forces), unit="N")
            b.add_output(f"tire_load_{side}", OutputTerm("u", input=road, param="kt"),
                         OutputTerm("x", wheel, scale=-1.0, param="kt"), unit="N")
        return b.build()

    def _resolve_roads(self, road, road_left, road_right):
        name = self.names
        if road_left is not None or road_right is not None:
            if road is not None:
                raise ConfigError(
                    f"{name['road']}: give either {name['road']} (with side) or "
                    f"{name['road_left']}/{name['road_right']}, not both"
                )
            sides = []
            for key, value in (("road_left", road_left), ("road_right", road_right)):
                if value is None:
                    sides.append(None)
                    continue
                if isinstance(value, Mapping) and "side" in value:
                    raise ConfigError(f"{join_path(name[key], 'side')}: not used with {name[key]}")
                sides.append(make_road(value, name[key], Step()))
            return tuple(sides)
        if road is None:
            return (None, Step())  # docs/models.md: right-side step, left flat
        side = "right"
        if isinstance(road, Mapping):
            data = dict(road)
            side = as_choice(data.pop("side", "right"), join_path(name["road"], "side"), ("left", "right", "both"))
            road = make_road(data, name["road"], Step())
        else:
            road = make_road(road, name["road"], Step())
        return (road if side in ("left", "both") else None, road if side in ("right", "both") else None)

    def _road_settings(self):
        left, right = (road.settings() if road is not None else {"kind": "flat"} for road in self.roads)
        return {"road_left": left, "road_right": right}
