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


def bulge(params):
    """``f = -x + 0.1 y^2`` and ``g = x^2 + bulge (x^2 - x^4)``.

    The bulge vanishes on the levels -1, 0 and 1 of x, so a quadratic fitted to g on a
    3-level factorial is exactly x^2: the surrogate optimum of ``min f, g <= 0.25`` is
    x = 0.5, where the simulated g lies above the bound by ``bulge * (0.25 - 0.0625)``.
    """
    x, y = params["x"], params["y"]
    return {"f": -x + 0.1 * y**2, "g": x**2 + params["bulge"] * (x**2 - x**4)}


bulge.PARAMETERS = {"x": 0.0, "y": 0.0, "bulge": 0.0}
bulge.METRICS = ("f", "g")


def flaky(params):
    """Fails for x1 > 8 (an exception) and returns NaN for x2 > 13."""
    if params["x1"] > 8:
        raise RuntimeError("solver diverged")
    result = branin(params)
    if params["x2"] > 13:
        result["branin"] = float("nan")
    return result


def counting_branin(params):
    """Branin that logs each call (``DOEFLOW_TEST_LOG``), can sleep (``DOEFLOW_TEST_SLEEP``)
    and interrupts itself after ``DOEFLOW_TEST_CRASH_AFTER`` logged calls: an injected crash."""
    import json
    import os
    import time

    log = os.environ.get("DOEFLOW_TEST_LOG")
    calls = 0
    if log:
        with open(log, "a") as fh:
            fh.write(json.dumps(params, sort_keys=True) + "\n")
        with open(log) as fh:
            calls = sum(1 for _ in fh)
    crash = int(os.environ.get("DOEFLOW_TEST_CRASH_AFTER", "0") or 0)
    if crash and calls >= crash:
        raise KeyboardInterrupt("injected crash")
    time.sleep(float(os.environ.get("DOEFLOW_TEST_SLEEP", "0") or 0))
    return branin(params)


counting_branin.METRICS = ("branin", "distance")
flaky.METRICS = ("branin", "distance")


def sluggish(params):
    """Branin that hangs (sleeps 30 s) for x1 > 8: for the per-point timeout."""
    import time

    if params["x1"] > 8:
        time.sleep(30)
    return branin(params)


sluggish.METRICS = ("branin", "distance")


def bowl(params):
    """A bowl whose minimum is 0 at (1, -2), where ``g = x + y + 1`` is exactly 0.

    Responses near zero are normal: the optimum's value and an active ``g >= 0``.
    """
    x, y = params["x"], params["y"]
    return {"f": (x - 1.0) ** 2 + (y + 2.0) ** 2, "g": x + y + 1.0}


bowl.METRICS = ("f", "g")
bowl.PARAMETERS = {"x": 0.0, "y": 0.0}


_NOISE = __import__("random").Random(11)


def noisy_cubic(params):
    """A cubic with measurement noise (sd 0.05): every call differs, so replicated runs give
    pure error, and a quadratic fitted to it shows lack of fit."""
    x, y = params["x"], params["y"]
    return {"f": x**3 + (y - 0.5) ** 2 + 0.5 * x * y + _NOISE.gauss(0.0, 0.05)}


noisy_cubic.METRICS = ("f",)
noisy_cubic.PARAMETERS = {"x": 0.0, "y": 0.0}


def tracking_error(params):
    """Branin with its value under a name the point tables keep for themselves (``error``)."""
    values = branin(params)
    return {"error": values["branin"], "distance": values["distance"]}


tracking_error.METRICS = ("error", "distance")


def undeclared_error(params):
    """:func:`tracking_error` without declared metrics: the clash shows only when it runs."""
    return tracking_error(params)


def branin_with_odd_names(params):
    """Branin plus a metric named as an FMU might name it, with characters MLflow refuses."""
    return {**branin(params), "peak(der[x1])": abs(params["x1"])}


branin_with_odd_names.METRICS = ("branin", "distance", "peak(der[x1])")


def echoing_branin(params):
    """Branin that also returns one of its inputs under the input's own name."""
    return {**branin(params), "x1": params["x1"]}


echoing_branin.METRICS = ("branin", "distance", "x1")


def undeclared_echo(params):
    """:func:`echoing_branin` without declared metrics."""
    return echoing_branin(params)


def cantilever(params):
    """A steel cantilever of width x height under a tip load: mass [kg], tip deflection [mm]
    and root stress [MPa] (Euler-Bernoulli). Deflection goes as 1 / (b h^3): no quadratic."""
    b, h, length, load = params["width"], params["height"], 2.0, 5000.0
    inertia = b * h**3 / 12
    return {"mass": 7850 * b * h * length, "deflection": 1e3 * load * length**3 / (3 * 210e9 * inertia),
            "stress": 1e-6 * load * length * (h / 2) / inertia}


cantilever.PARAMETERS = {"width": 0.05, "height": 0.1}
cantilever.METRICS = ("mass", "deflection", "stress")


def ring(params):
    """Two objectives ``(x - 1)^2 + y^2`` and ``(x + 1)^2 + y^2`` and a ring ``g``.

    ``g = x^2 + y^2 - bulge (x^2 - x^4)``: the bulge vanishes on the levels -1, 0 and 1 of
    x, so a quadratic fitted to g on a 3-level factorial is exactly ``x^2 + y^2``.  With
    ``g >= 0.25`` the weighted sum ``(1 - a) f1 + a f2`` has its optimum on the fitted
    circle at ``(0.5, 0)`` for a = 0.25 and ``(-0.5, 0)`` for a = 0.75, where the simulated
    g is ``0.25 - bulge * 0.1875``: past the bound.  The anchors (x = 1, x = -1) are exact.
    ``closeness = -f2`` is ``f2`` as an objective to maximise.
    """
    x, y = params["x"], params["y"]
    f2 = (x + 1) ** 2 + y**2
    return {"f1": (x - 1) ** 2 + y**2, "f2": f2, "closeness": -f2,
            "g": x**2 + y**2 - params["bulge"] * (x**2 - x**4)}


ring.PARAMETERS = {"x": 0.0, "y": 0.0, "bulge": 0.0}
ring.METRICS = ("f1", "f2", "closeness", "g")


def steep(params):
    """``f = -x + 0.1 y^2`` and ``p = exp(3 x + y^2)``: ``log p`` is a quadratic, ``p`` is not.

    Under ``p <= 5`` the optimum is ``x = ln(5) / 3``, ``y = 0``.  ``q = p - 2`` takes
    values of both signs (no log).
    """
    x, y = params["x"], params["y"]
    p = math.exp(3 * x + y**2)
    return {"f": -x + 0.1 * y**2, "p": p, "q": p - 2.0}


steep.PARAMETERS = {"x": 0.0, "y": 0.0}
steep.METRICS = ("f", "p", "q")


def tilted(params):
    """``f = x + y + z``: its minimum over a box is the corner (-1, -1, -1), where a
    Box-Behnken design has no run; ``far``, the squared distance from (1, 1, 1), is least at
    the opposite corner, and the front between the two runs along the diagonal."""
    x, y, z = params["x"], params["y"], params["z"]
    return {"f": x + y + z, "far": (x - 1) ** 2 + (y - 1) ** 2 + (z - 1) ** 2}


tilted.PARAMETERS = {"x": 0.0, "y": 0.0, "z": 0.0}
tilted.METRICS = ("f", "far")


def unbounded_beyond(params):
    """``f = x^2 + y^2``; ``gain`` is infinite for x > 0.5 (a quantity without bound there,
    as an undamped mode's variance), ``x`` otherwise."""
    x, y = params["x"], params["y"]
    return {"f": x**2 + y**2, "gain": math.inf if x > 0.5 else x}


unbounded_beyond.PARAMETERS = {"x": 0.0, "y": 0.0}
unbounded_beyond.METRICS = ("f", "gain")


def silent_beyond(params):
    """``f = x^2 + y^2``; ``gain = x`` where x <= 0.5, left out of the result beyond (a
    model with nothing to say there)."""
    x, y = params["x"], params["y"]
    return {"f": x**2 + y**2, **({"gain": x} if x <= 0.5 else {})}


silent_beyond.PARAMETERS = {"x": 0.0, "y": 0.0}


def returns(params):
    """What a model returns, chosen by ``kind``: 0 a dict of numbers, 1 a bare number, 2 a
    number as text, 3 a dict whose value is not a number."""
    kind, x = int(params["kind"]), params["x"]
    return [{"f": x}, x, {"f": str(x)}, {"f": [x]}][kind]


returns.PARAMETERS = {"kind": 0.0, "x": 0.5}


def spread_arguments(x1, x2):
    """A model written as f(x1, x2) instead of f(params): the study must refuse it up front."""
    return {"branin": x1 + x2}


def disc_trade(params):
    """Distance to (0.3, 0.6), the product x y and the difference x - y: quadratics, so the
    quadratic surrogates are exact and every optimum is the function's own."""
    x, y = params["x"], params["y"]
    return {"f": (x - 0.3) ** 2 + (y - 0.6) ** 2, "g": x * y, "h": x - y}


disc_trade.PARAMETERS = {"x": 0.0, "y": 0.0}


def parabola(params):
    """(x - 0.3)^2 and x itself, over one factor: the quadratic surrogate is exact."""
    x = params["x"]
    return {"f": (x - 0.3) ** 2, "g": x}


parabola.PARAMETERS = {"x": 0.0}
