"""The adaptive loop's acquisitions and their maximisation (:mod:`doeflow.optimizers.adaptive`
describes each acquisition, the local penalisation of a batch and the polish).

A round's :class:`Scorer` holds its fitted models; :func:`choose_points` maximises its score over
scrambled Sobol candidates, polished from the best three, one point of the batch at a time.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property
from typing import Any, Mapping, Sequence

import numpy as np
import pandas as pd
from scipy import stats
from scipy.optimize import minimize as scipy_minimize

from doeflow.doe import DesignSpace

__all__ = ["Scorer", "choose_points", "EXCLUDED"]

#: The acquisition of a point that must not be chosen (finite, so the polish's finite
#: differences stay defined).
EXCLUDED = -1e30


def mean_minimum(terms, lows, highs, sobol, U) -> np.ndarray | None:
    """The GP mean's minimum among points that are feasible with probability >= 1/2 (coded)."""
    candidates = lows + (highs - lows) * sobol.random(1024)
    mu, _, _ = terms(candidates)
    scale = max(float(np.ptp(mu)), 1e-300)  # the mean's spread over the box: penalty and polish units

    def merit(Uc):
        mu, _, pof = terms(Uc)
        return mu + 1e3 * scale * np.maximum(0.5 - pof, 0.0)

    values = merit(candidates)
    start = candidates[int(np.argmin(values))]
    res = scipy_minimize(lambda u: float(merit(u[None])[0]) / scale, start, method="L-BFGS-B",
                         bounds=list(zip(lows, highs)), options={"maxiter": 100})
    x = np.clip(res.x, -1, 1)
    if terms(x[None])[2][0] < 0.5 or np.min(np.sum((U - x) ** 2, axis=1)) < 1e-8:
        return None  # not feasible on the models, or already simulated
    return x


@dataclass(frozen=True)
class Scorer:
    """One round's acquisition on its fitted models: coded points in, scores out (larger is better)."""

    space: DesignSpace
    models: Mapping[str, Any]
    objective: str
    constraints: tuple[tuple[str, float | None, float | None], ...]
    scales: Mapping[str, float]
    sign: float  # 1 to minimise, -1 to maximise: every value below is minimised
    f_scale: float  # the objective's range
    f_best: float | None  # the best feasible simulated value (signed), None while none is
    acquisition: str
    kappa: float
    sd_floor: float = 0.0  # the constraint GPs' least standard deviation, in units of each one's scale

    @cached_property
    def _arrays(self) -> bool:
        """Every model predicts from plain arrays, skipping input validation (most of a GP's
        prediction time)."""
        return all(hasattr(m, "predict_array") for m in self.models.values())

    def _frame(self, Uc: np.ndarray) -> pd.DataFrame | np.ndarray:
        """Coded points in the models' inputs: natural units (snapped to a factor's levels), as
        an array or a frame with the same numbers."""
        Uc = np.clip(Uc, -1, 1)
        return self.space.to_natural_array(Uc) if self._arrays else self.space.to_natural(Uc)

    def _predict(self, response: str, frame, return_std: bool = False):
        model = self.models[response]
        if self._arrays:
            return model.predict_array(frame, return_std=return_std)
        return model.predict(frame, return_std=True) if return_std else model.predict(frame)

    def _objective(self, frame) -> tuple[np.ndarray, np.ndarray]:
        """The objective GP's signed mean and standard deviation."""
        mu, sd = self._predict(self.objective, frame, return_std=True)
        return self.sign * np.asarray(mu, dtype=float), np.maximum(np.asarray(sd, dtype=float), 1e-12 * self.f_scale)

    def _feasibility(self, frame) -> np.ndarray:
        """The probability that every constraint holds under its GP."""
        pof = np.ones(len(frame))
        for response, lo, hi in self.constraints:
            m, s = self._predict(response, frame, return_std=True)
            floor = max(self.sd_floor, 1e-12) * max(self.scales.get(response, 1.0), 1e-300)
            s = np.maximum(np.asarray(s, dtype=float), floor)
            upper = stats.norm.cdf((hi - m) / s) if hi is not None else 1.0
            lower = stats.norm.cdf((lo - m) / s) if lo is not None else 0.0
            pof = pof * np.clip(upper - lower, 0.0, 1.0)
        return pof

    def _margins(self, frame) -> np.ndarray:
        out = []
        for response, lo, hi in self.constraints:
            m = np.asarray(self._predict(response, frame), dtype=float)
            scale = max(self.scales.get(response, 0.0), 1e-300)
            if hi is not None:
                out.append((hi - m) / scale)
            if lo is not None:
                out.append((m - lo) / scale)
        return np.column_stack(out) if out else np.zeros((len(frame), 0))

    def terms(self, Uc: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The objective GP's signed mean and standard deviation, and the probability that
        every constraint holds, at the coded points ``Uc``."""
        frame = self._frame(Uc)
        return (*self._objective(frame), self._feasibility(frame))

    def margins(self, Uc: np.ndarray) -> np.ndarray:
        """Each bound's slack under the constraint GPs' means, on the response's scale
        (>= 0 where the mean satisfies it); shape (n, n_bounds)."""
        return self._margins(self._frame(Uc))

    def score(self, Uc: np.ndarray, gate: bool, sego: bool) -> np.ndarray:
        """The acquisition; with ``sego`` expected improvement alone, and with ``gate`` too
        :data:`EXCLUDED` where the constraint means are violated.  Each term is predicted
        only where it is used: SEGO's rounds ask the constraint GPs for their means alone."""
        frame = self._frame(Uc)
        if self.f_best is None:
            return self._feasibility(frame)  # nothing feasible yet: look for feasibility first
        mu, sd = self._objective(frame)
        if self.acquisition == "lcb":
            pof = self._feasibility(frame)
            gain = self.f_best - (mu - self.kappa * sd)
            # A slight preference for feasibility, in the objective's units like the gain.
            return np.where(pof >= 0.5, gain, EXCLUDED) + 1e-9 * self.f_scale * pof
        z = (self.f_best - mu) / sd
        ei = (self.f_best - mu) * stats.norm.cdf(z) + sd * stats.norm.pdf(z)
        if sego:
            if not gate:
                return ei
            slack = self._margins(frame)  # 1e-9: SLSQP ends on the boundary to round-off
            return np.where(slack.min(axis=1, initial=np.inf) >= -1e-9, ei, EXCLUDED)
        return ei * self._feasibility(frame)


def penalised(scorer: Scorer, Uc: np.ndarray, chosen: Sequence[np.ndarray], radius: float, U: np.ndarray,
               sego: bool, gate: bool = True) -> np.ndarray:
    """The score with local penalisation around the points already chosen this round, and
    :data:`EXCLUDED` at points already simulated (``U``, coded)."""
    s = scorer.score(Uc, gate, sego)
    for x in chosen:
        s = s * (1.0 - np.exp(-np.sum((Uc - x) ** 2, axis=1) / (2 * radius**2)))
    near = np.min(np.sum((Uc[:, None, :] - U[None, :, :]) ** 2, axis=2), axis=1) < 1e-12
    return np.where(near, EXCLUDED, s)


def choose_points(scorer: Scorer, U: np.ndarray, lows: np.ndarray, highs: np.ndarray, rng: np.random.Generator,
                  n_points: int, exploiting: bool) -> tuple[list[np.ndarray], list[float]]:
    """A round's ``n_points`` coded points within ``[lows, highs]`` and the score of each
    (the first of them the GP mean's feasible minimum when ``exploiting``, unscored)."""
    ls = getattr(scorer.models[scorer.objective], "length_scales_", None)
    # The penalisation radius: the shortest length scale, [0, 1] units -> coded.
    radius = 0.2 if ls is None else float(np.clip(2.0 * np.min(np.atleast_1d(ls)), 0.05, 0.5))
    chosen: list[np.ndarray] = []
    best_scores: list[float] = []
    sobol = stats.qmc.Sobol(len(lows), scramble=True, seed=rng)
    if exploiting:
        # Every second round starts with the GP mean's feasible minimum (pure exploitation).
        x_mean = mean_minimum(scorer.terms, lows, highs, sobol, U)
        if x_mean is not None:
            chosen.append(x_mean)
    sego = scorer.acquisition == "sego" and scorer.f_best is not None and bool(scorer.constraints)
    # The polish works in units of the objective's range, as the stopping rule: SciPy's
    # tolerances are absolute, so in the objective's own units an EI of 1e-5 (a response in
    # metres) would stop L-BFGS-B where it starts.  (Units of each start's value polish late
    # rounds further: 91 simulations against 75 over benchmarks/sample_efficiency.py's five
    # problems.)  Before anything is feasible the score is a probability: unscaled.
    unit = scorer.f_scale if scorer.f_best is not None else 1.0
    bounds = list(zip(lows, highs))
    for _ in range(n_points - len(chosen)):
        def value_at(u: np.ndarray, gate: bool = True, picked=tuple(chosen)) -> float:
            return float(penalised(scorer, u[None], picked, radius, U, sego, gate)[0])

        candidates = lows + (highs - lows) * sobol.random(2048)
        values = penalised(scorer, candidates, chosen, radius, U, sego)
        if sego and values.max() <= EXCLUDED:
            sego = False  # no candidate satisfies the mean constraints: EI x feasibility
            values = penalised(scorer, candidates, chosen, radius, U, sego)
        order = np.argsort(values)[::-1][:3]
        best_u, best_value = candidates[order[0]], float(values[order[0]])
        for start in candidates[order]:
            if value_at(start) <= EXCLUDED:
                continue
            if sego:
                res = scipy_minimize(lambda u: -value_at(u, gate=False) / unit, start, method="SLSQP", bounds=bounds,
                                     constraints=[{"type": "ineq", "fun": lambda u: scorer.margins(u[None])[0]}],
                                     options={"maxiter": 60, "ftol": 1e-12})
            else:
                res = scipy_minimize(lambda u: -value_at(u) / unit, start, method="L-BFGS-B", bounds=bounds,
                                     options={"maxiter": 60})
            u = np.clip(res.x, lows, highs)
            value = value_at(u)  # with sego gated again: feasible on the means
            if value > best_value:
                best_u, best_value = u, value
        chosen.append(np.clip(best_u, -1, 1))
        best_scores.append(best_value)
    return chosen, best_scores
