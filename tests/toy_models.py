"""Toy simulators for the ``python:`` backend in tests."""

from __future__ import annotations

import math

PARAMETERS = {"x1": 2.5, "x2": 7.5}


def branin(params):
    """The Branin function (global minimum 0.397887 at three points) and a second response."""
    x1, x2 = params["x1"], params["x2"]
    a, b, c, r, s, t = 1.0, 5.1 / (4 * math.pi**2), 5 / math.pi, 6.0, 10.0, 1 / (8 * math.pi)
    value = a * (x2 - b * x1**2 + c * x1 - r) ** 2 + s * (1 - t) * math.cos(x1) + s
    return {"branin": value, "distance": math.hypot(x1 - 2.5, x2 - 7.5)}


branin.METRICS = ("branin", "distance")


def quadratic(params):
    """A smooth bowl with a known minimum at (1, -2): for pipeline tests."""
    x, y = params["x"], params["y"]
    return {"f": (x - 1.0) ** 2 + 2.0 * (y + 2.0) ** 2 + 0.5 * x * y, "g": x + y}


def flaky(params):
    """Fails for x1 > 8 (an exception) and returns NaN for x2 > 13."""
    if params["x1"] > 8:
        raise RuntimeError("solver diverged")
    result = branin(params)
    if params["x2"] > 13:
        result["branin"] = float("nan")
    return result
