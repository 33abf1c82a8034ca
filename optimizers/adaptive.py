"""Adaptive infill: simulations placed where the Gaussian processes expect them to pay.

After the initial design, each round refits the surrogates on every simulated point,
chooses ``batch`` new points by an acquisition function, simulates them and records the
best feasible value.  Acquisitions (all on the constraint-aware, scale-aware terms of the
rest of doeflow):

* ``"ei"``: expected improvement over the best feasible simulated value, times the
  probability that every constraint holds (``lower <= g <= upper`` under each GP); with
  ``exploit``, every second round starts instead with the GP mean's minimum among points
  feasible with probability >= 1/2 (an exploitation step);
* ``"lcb"``: the lower confidence bound ``mu - kappa sigma`` among points whose probability
  of feasibility is at least one half;
* ``"trust-region"``: expected improvement x feasibility inside a box around the best point
  (side ``L`` in coded units, doubled after two successes in a row and halved after two
  failures, down to 1/32 of the range), which keeps the search local in higher dimensions;
* ``"hybrid"``: rounds alternate between ``"ei"`` over the whole box and ``"trust-region"``
  around the best point; the box is sized as in ``"trust-region"`` but starts again at its
  initial side when it shrinks below 1/32 instead of stopping the loop.  Global rounds find
  the basin, local rounds refine within it;
* ``"sego"``: expected improvement maximised subject to every constraint's GP *mean*
  (Sasena, Papalambros & Goovaerts 2002, "super-efficient global optimisation"; Bartoli et
  al. 2019).  The product with a probability of feasibility halves EI on a constraint's
  predicted boundary, where constrained optima sit; SEGO lets the infill land on it, and
  the polish is SLSQP with the mean constraints.  A GP sure of its constraint means leaves
  SEGO nothing to gain outside the region they allow: when a round's best EI falls below
  the collapse threshold (below), the round is chosen again by ``"ei"`` and that choice
  is kept when it expects more (``rounds[i]["fallback"]``).  Wherever ``"sego"`` asks for a
  probability of feasibility (that fallback, the search for a first feasible point), each
  constraint GP's standard deviation is at least ``sego_sd_floor`` (1e-2) of the
  constraint's range: SEGO's points on the boundary are often infeasible by a hair, and a GP
  through them is sure, to many standard deviations, that the boundary lies where it says,
  so the fallback's EI x feasibility is exactly 0 beyond it.  ``"ei"`` trusts its GPs.
  docs/optimisation.md gives what the sample-efficiency benchmark measured of each.

**Collapse check** (EI-based acquisitions).  Maximum likelihood gives a factor whose effect
is small next to the others' a length scale at its bound: the GP then treats the objective as
flat along it, is sure (to many standard deviations) that nothing near the best point
improves, and its expected improvement collapses while the optimum lies along that factor.
So a round whose best acquisition falls below ``max(tolerance, collapse)`` of the objective's
range (``collapse`` 1e-2) is chosen again on the objective's GP refitted with every length
scale at most ``length_scale_cap`` (2: a factor may not be more than nearly flat over its
range), and that choice is kept when it expects more.  The loop stops on ``tolerance`` only when the capped
model agrees; ``rounds[i]["capped"]`` says which model chose.

A batch is chosen by **local penalisation**: after each pick the acquisition is multiplied
by ``1 - exp(-|x - x_k|^2 / (2 r^2))``, ``r`` the objective GP's shortest length scale (coded),
so the points of one batch spread out and several workers stay busy.  The loop stops when the
budget is spent or when the best expected improvement, relative to the objective's range,
falls below ``tolerance``.  The acquisition is maximised over 2048 scrambled Sobol points and
polished from the best three with L-BFGS-B, in units of the objective's range (so the
points do not depend on the objective's units).

A **failed simulation** (a NaN row from ``simulate``) counts as spent and is never chosen
again; the GPs see its missing values at the worst value simulated (for a constraint, the
value furthest on its violated side), which steers the next points away from it.
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass, field
from typing import Any, Callable, Mapping, Sequence

import numpy as np
import pandas as pd

from doeflow.doe import DesignSpace
from doeflow.optimizers.acquisition import Scorer, choose_points

__all__ = ["AdaptiveResult", "adaptive_infill", "ACQUISITIONS"]

ACQUISITIONS = ("ei", "lcb", "trust-region", "sego", "hybrid")


@dataclass(frozen=True)
class AdaptiveResult:
    """The best feasible simulated design and how the loop got there.

    ``history[i]`` is the best feasible objective value (in its own sense) after the
    ``i``-th simulation of the loop (None while none is feasible); ``initial_best`` the
    value before the loop.  ``X``, ``Y``: every point, the ``n_initial`` first, then the infill
    points in simulation order; ``feasible[i]``: the ``i``-th infill point met every constraint.
    """

    x: Mapping[str, float] | None
    value: float | None
    metrics: Mapping[str, float] | None
    history: tuple[float | None, ...]
    initial_best: float | None
    n_initial: int
    n_infill: int
    stopped: str
    rounds: tuple[Mapping[str, Any], ...] = field(default_factory=tuple)
    X: pd.DataFrame | None = None
    Y: pd.DataFrame | None = None
    feasible: tuple[bool, ...] = ()

    def to_dict(self) -> dict[str, Any]:
        return {"x": None if self.x is None else dict(self.x), "value": self.value, "history": list(self.history),
                "initial_best": self.initial_best, "n_initial": self.n_initial, "n_infill": self.n_infill,
                "stopped": self.stopped, "rounds": [dict(r) for r in self.rounds]}


def _imputed(Y: pd.DataFrame, objective: str, sign: float, constraints) -> pd.DataFrame:
    """``Y`` for the GPs: a failed simulation's missing values at the worst value simulated
    (a constraint's: the one furthest on its violated side; see the module docstring)."""
    missing = ~np.isfinite(Y.to_numpy(dtype=float))
    sides = {response: (lo, hi) for response, lo, hi in constraints}
    Y = Y.copy() if missing.any() else Y
    for j in np.flatnonzero(missing.any(axis=0)):
        column = Y.columns[j]
        finite = Y[column].to_numpy(dtype=float)[~missing[:, j]]
        if not finite.size:
            continue
        lo, hi = sides.get(column, (None, None))
        if column == objective:
            worst = finite.max() if sign > 0 else finite.min()
        elif lo is None and hi is None:  # neither objective nor constraint: nothing is worse
            worst = float(np.median(finite))
        elif lo is None or hi is None:  # one bound: the side it is violated on
            worst = finite.max() if hi is not None else finite.min()
        else:  # a band: its end further from the middle
            middle = 0.5 * (lo + hi)
            worst = finite.max() if finite.max() - middle >= middle - finite.min() else finite.min()
        Y.loc[missing[:, j], column] = worst
    return Y


def _feasible(Y: pd.DataFrame, constraints, scales: Mapping[str, float], tolerance: float) -> np.ndarray:
    ok = np.all(np.isfinite(Y.to_numpy(dtype=float)), axis=1)
    for response, lo, hi in constraints:
        g = Y[response].to_numpy(dtype=float)
        size = max(abs(lo) if lo is not None else 0.0, abs(hi) if hi is not None else 0.0)
        scale = max(scales.get(response, 0.0), size, 1e-300)
        if lo is not None:
            ok &= (lo - g) / scale <= tolerance
        if hi is not None:
            ok &= (g - hi) / scale <= tolerance
    return ok


def _capped(model: Any, X: pd.DataFrame, y: pd.Series, cap: float) -> Any | None:
    """``model`` refitted with every length scale at most ``cap`` (units of each factor's range).

    None when the model has no length scales or its own fit is within the cap already.  The
    refit is a clone of ``model``: where it fits on a seeded subset (a GP's ``max_points``),
    the clone fits on the same rows of ``X``.
    """
    from sklearn.base import clone
    from sklearn.exceptions import ConvergenceWarning

    params = model.get_params() if hasattr(model, "get_params") else {}
    fitted = getattr(model, "length_scales_", None)
    # The GP's own parameters, or a wrapper's (a transformed response's: ``estimator__...``).
    key = next((k for k in ("length_scale_bounds", "estimator__length_scale_bounds") if k in params), None)
    if key is None or fitted is None or np.max(fitted) <= cap:
        return None
    prefix = key[: -len("length_scale_bounds")]
    low = min(params[key][0], 0.5 * cap)
    changes = {key: (low, cap), **({f"{prefix}warm_start": False} if f"{prefix}warm_start" in params else {})}
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", ConvergenceWarning)  # a length scale at the cap is the point of the refit
        return clone(model).set_params(**changes).fit(X, y)


def adaptive_infill(
    space: DesignSpace,
    X0: pd.DataFrame,
    Y0: pd.DataFrame,
    objective: str,
    constraints: Sequence[tuple[str, float | None, float | None]],
    fit: Callable[[pd.DataFrame, pd.DataFrame], Mapping[str, Any]],
    simulate: Callable[[pd.DataFrame], pd.DataFrame],
    *,
    sense: str = "min",
    budget: int = 20,
    batch: int = 1,
    acquisition: str = "ei",
    tolerance: float = 1e-3,
    feasibility_tolerance: float = 1e-3,
    scales: Mapping[str, float] | None = None,
    kappa: float = 2.0,
    exploit: bool = False,
    length_scale_cap: float | None = 2.0,
    collapse: float = 1e-2,
    sego_sd_floor: float = 1e-2,
    seed: int | None = 0,
) -> AdaptiveResult:
    """Run the infill loop from the simulated points ``(X0, Y0)`` (natural units).

    Parameters
    ----------
    fit : callable
        ``(X, Y) -> {response: model}`` with ``model.predict(X, return_std=True)``; called
        every round on every point simulated so far.
    simulate : callable
        ``points -> metrics`` (NaN rows for failed points).
    constraints : sequence of (response, lower, upper)
        Bounds in the responses' units (None for a missing side).
    scales : mapping
        Each response's range: the scale of feasibility and of the stopping rule.
    exploit : bool
        ``"ei"`` only: every second round starts with the GP mean's feasible minimum.
    length_scale_cap : float or None
        The collapse check (module docstring): a round whose best acquisition, over the
        objective's range, is below ``max(tolerance, collapse)`` is chosen again on the
        objective's GP refitted with every length scale at most ``length_scale_cap``
        (units of each factor's range).  None turns the check off, as does any cap at or
        above the GP's own upper bound (the study file's way: ``length_scale_cap = 100``,
        since TOML has no None): no fitted length scale then exceeds it.
    collapse : float
        The check's threshold when ``tolerance`` is below it.
    sego_sd_floor : float
        ``"sego"`` only: the least standard deviation of every constraint's GP, in units of
        that constraint's scale, wherever the loop asks for a probability of feasibility
        (module docstring); 0 trusts the GPs entirely.
    """
    if acquisition not in ACQUISITIONS:
        raise ValueError(f"acquisition: unknown value {acquisition!r}; valid: {', '.join(ACQUISITIONS)}")
    if not sego_sd_floor >= 0.0:  # also NaN
        raise ValueError(f"sego_sd_floor: must be >= 0 (a fraction of each constraint's scale), got {sego_sd_floor!r}")
    sd_floor = sego_sd_floor if acquisition == "sego" else 0.0
    names = list(space.names)
    sign = 1.0 if sense == "min" else -1.0
    scales = dict(scales or {})
    X, Y = X0[names].reset_index(drop=True), Y0.reset_index(drop=True)
    rng = np.random.default_rng(seed)
    f_scale = scales.get(objective) or float(np.nanmax(Y[objective]) - np.nanmin(Y[objective])) or 1.0

    def best_of(X_, Y_):
        ok = _feasible(Y_, constraints, scales, feasibility_tolerance)
        if not ok.any():
            return None, None
        values = sign * Y_[objective].to_numpy(dtype=float)
        values = np.where(ok, values, np.inf)
        i = int(np.argmin(values))
        return i, float(values[i])

    _, initial = best_of(X, Y)
    history: list[float | None] = []
    infill_ok: list[bool] = []  # per infill point: every constraint met
    rounds: list[dict[str, Any]] = []
    length, successes, failures = 0.8, 0, 0
    stopped = "budget spent"
    used = 0
    while used < budget:
        Y_fit = _imputed(Y, objective, sign, constraints)
        models = fit(X, Y_fit)
        i_best, f_best = best_of(X, Y)
        U = space.to_coded(X)
        lows, highs = -np.ones(len(names)), np.ones(len(names))
        local = acquisition == "trust-region" or (acquisition == "hybrid" and len(rounds) % 2 == 1)
        if local and i_best is not None:
            lows = np.maximum(U[i_best] - length / 2, -1.0)
            highs = np.minimum(U[i_best] + length / 2, 1.0)

        exploiting = exploit and acquisition == "ei" and f_best is not None and len(rounds) % 2 == 1
        n_points = min(batch, budget - used)

        def choose(models_: Mapping[str, Any], kind: str = acquisition) -> tuple[list[np.ndarray], list[float]]:
            scorer = Scorer(space, models_, objective, tuple(constraints), scales, sign, f_scale, f_best, kind, kappa,
                             sd_floor)
            return choose_points(scorer, U, lows, highs, rng, n_points, exploiting)

        def relative(best_scores: list[float]) -> float | None:
            """The round's best acquisition over the objective's range (None: no stopping rule applies)."""
            return best_scores[0] / f_scale if f_best is not None and best_scores and not exploiting else None

        chosen, best_scores = choose(models)
        capped_chose = False
        first = relative(best_scores)
        if (first is not None and first < max(tolerance, collapse) and acquisition != "lcb"
                and length_scale_cap is not None):
            capped = _capped(models[objective], X, Y_fit[objective], length_scale_cap)
            if capped is not None:
                alternative = choose({**models, objective: capped})
                if alternative[1] and alternative[1][0] > best_scores[0]:
                    (chosen, best_scores), capped_chose = alternative, True
        fallback = False
        if acquisition == "sego" and first is not None and first < max(tolerance, collapse):
            # SEGO's EI is gated by the constraint means: sure of them, it finds nothing to gain
            # (down to exactly 0) and its points are arbitrary.  EI x feasibility looks where the
            # means may be wrong; kept when it expects more.
            alternative = choose({**models, objective: capped} if capped_chose else models, "ei")
            if alternative[1] and alternative[1][0] > best_scores[0]:
                (chosen, best_scores), fallback = alternative, True
        final = relative(best_scores)
        if final is not None and final < tolerance:
            stopped = (f"lower confidence bound within {tolerance:g} of the objective's range of the best value"
                       if acquisition == "lcb" else f"expected improvement below {tolerance:g} of the objective's range")
            break
        points = space.to_natural(np.array(chosen))
        metrics = simulate(points)
        X = pd.concat([X, points[names]], ignore_index=True)
        Y = pd.concat([Y, metrics[Y.columns] if set(Y.columns) <= set(metrics.columns) else metrics],
                      ignore_index=True)
        # The best feasible value after each new simulation: a running minimum from f_best.
        new = Y.iloc[len(Y) - len(points):]
        running = f_best
        ok_new = _feasible(new, constraints, scales, feasibility_tolerance)
        infill_ok.extend(bool(b) for b in ok_new)
        for feasible, value in zip(ok_new, sign * new[objective].to_numpy(dtype=float)):
            if feasible and (running is None or value < running):
                running = float(value)
            history.append(running)
        used += len(points)
        _, f_new = best_of(X, Y)
        improved = f_new is not None and (f_best is None or f_new < f_best - 1e-12 * f_scale)
        successes, failures = (successes + 1, 0) if improved else (0, failures + 1)
        boxed = acquisition in ("trust-region", "hybrid")
        if boxed:
            if successes >= 2:
                length, successes = min(2 * length, 2.0), 0
            elif failures >= 2:
                length, failures = length / 2, 0
        rounds.append({"points": len(points), "acquisition": best_scores[0] if best_scores else None,
                       "exploit": bool(exploiting), "local": bool(local and i_best is not None),
                       "best": None if f_new is None else sign * f_new, "capped": capped_chose, "fallback": fallback,
                       "trust_length": length if boxed else None})
        if boxed and length < 2.0 / 32:
            if acquisition == "trust-region":
                stopped = "trust region shrank below 1/32 of the range"
                break
            length, successes, failures = 0.8, 0, 0  # hybrid: the global rounds go on; the box starts again
    i_best, f_best = best_of(X, Y)
    if i_best is None:
        return AdaptiveResult(None, None, None, tuple(history), initial, len(X0), used, stopped + "; no feasible point",
                              tuple(rounds), X, Y, tuple(infill_ok))
    x = {n: float(X.iloc[i_best][n]) for n in names}
    metrics = {k: float(v) for k, v in Y.iloc[i_best].items()}
    return AdaptiveResult(x, sign * f_best, metrics, tuple(None if h is None else sign * h for h in history),
                          None if initial is None else sign * initial, len(X0), used, stopped, tuple(rounds), X, Y,
                          tuple(infill_ok))
