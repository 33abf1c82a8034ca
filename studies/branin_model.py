"""The Branin function as a doeflow ``python:`` model (a non-vehicle example with a known answer).

Branin (Dixon and Szegő, 1978) has three global minima of 0.397887 at (-pi, 12.275),
(pi, 2.275) and (9.42478, 2.475).  ``studies/branin.toml`` keeps the search near the middle
one with a constraint on the distance from the centre of the box.
"""

import math

#: Parameter names and defaults: doeflow checks factors and fixed values against them.
PARAMETERS = {"x1": 2.5, "x2": 7.5}


def branin(params):
    """``params`` holds every factor and fixed parameter by name; returns metrics by name."""
    x1, x2 = params["x1"], params["x2"]
    b, c, t = 5.1 / (4 * math.pi**2), 5 / math.pi, 1 / (8 * math.pi)
    value = (x2 - b * x1**2 + c * x1 - 6.0) ** 2 + 10.0 * (1 - t) * math.cos(x1) + 10.0
    return {"branin": value, "distance": math.hypot(x1 - 2.5, x2 - 7.5)}


#: The metric names, so a study's responses are checked before anything runs.
branin.METRICS = ("branin", "distance")
