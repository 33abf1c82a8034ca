"""A plate-fin heat sink in forced air, as a doeflow ``python:`` model (a non-vehicle example).

``n_fins`` parallel plate fins of height ``fin_height`` and thickness ``fin_thickness``
stand on a base of ``width`` x ``length``; air enters the channels between them at
``velocity``.  Each channel is a duct between parallel plates:

* hydraulic diameter ``Dh = 2 s H / (s + H)`` with the gap ``s = (W - n t) / (n - 1)``; the
  air speeds up into the channels by ``(s + t) / s``;
* heat transfer: the developing-flow Nusselt number for parallel plates,
  ``Nu = 7.54 + 0.03 Gz / (1 + 0.016 Gz^(2/3))`` with ``Gz = (Dh / L) Re Pr`` (Stephan's
  correlation, in Shah and London, *Laminar Flow Forced Convection in Ducts*, 1978);
* each fin is a straight fin with an adiabatic tip, efficiency ``tanh(m H) / (m H)``,
  ``m = sqrt(2 h / (k t))``;
* thermal resistance ``R = 1 / (h (eta A_fins + A_base))`` [K/W];
* pressure drop ``dp = (f L / Dh + 1.5) rho V_channel^2 / 2`` with the laminar friction
  factor of parallel plates ``f = 96 / Re`` and 1.5 for the entrance and exit losses [Pa];
* mass of the aluminium [g], and the fan power ``dp V W H`` [W].

Laminar flow is assumed throughout.  Over the study's box Re runs from about 230 to 5200:
the widest gaps at the highest speeds are past the transition (about 2300 in a duct), where
the model underestimates both the heat transfer and the pressure drop.  Fins
that do not fit on the base (``n t >= W``) are a failed point: the study's ``on_error =
"skip"`` records it and goes on.  The pressure drop grows a hundredfold as the gap closes,
which is why ``studies/heat_sink.toml`` fits it on its logarithm.
"""

import math

#: Parameter names and defaults (mm, m/s): doeflow checks factors and fixed values against them.
PARAMETERS = {"n_fins": 12, "fin_height": 30.0, "fin_thickness": 1.5, "velocity": 3.0,
              "width": 50.0, "length": 50.0, "base": 4.0}

NU_AIR = 1.6e-5     # kinematic viscosity of air at about 30 C [m^2/s]
K_AIR = 0.026       # thermal conductivity of air [W/(m K)]
PRANDTL = 0.71
RHO_AIR = 1.16      # [kg/m^3]
K_ALUMINIUM = 200.0  # [W/(m K)]
RHO_ALUMINIUM = 2700.0  # [kg/m^3]


def heat_sink(params):
    """``params`` holds every factor and fixed parameter by name; returns metrics by name."""
    n = int(round(params["n_fins"]))
    height, thickness = params["fin_height"] / 1e3, params["fin_thickness"] / 1e3
    width, length, base = params["width"] / 1e3, params["length"] / 1e3, params["base"] / 1e3
    velocity = params["velocity"]
    gap = (width - n * thickness) / (n - 1)
    if gap <= 0:
        raise ValueError(f"{n} fins of {thickness * 1e3:g} mm do not fit on {width * 1e3:g} mm")
    diameter = 2 * gap * height / (gap + height)
    channel_velocity = velocity * (gap + thickness) / gap
    reynolds = channel_velocity * diameter / NU_AIR
    graetz = diameter / length * reynolds * PRANDTL
    nusselt = 7.54 + 0.03 * graetz / (1 + 0.016 * graetz ** (2 / 3))
    h = nusselt * K_AIR / diameter
    m = math.sqrt(2 * h / (K_ALUMINIUM * thickness))
    efficiency = math.tanh(m * height) / (m * height)
    fin_area, base_area = 2 * n * height * length, (width - n * thickness) * length
    resistance = 1 / (h * (efficiency * fin_area + base_area))
    pressure_drop = (96 / reynolds * length / diameter + 1.5) * 0.5 * RHO_AIR * channel_velocity**2
    mass = RHO_ALUMINIUM * (width * length * base + n * thickness * height * length) * 1e3
    return {"resistance": resistance, "mass": mass, "pressure_drop": pressure_drop,
            "fan_power": pressure_drop * velocity * width * height}


#: The metric names, so a study's responses are checked before anything runs.
heat_sink.METRICS = ("resistance", "mass", "pressure_drop", "fan_power")
