"""Factors with discrete levels in the optimisers.

A factor with ``levels`` takes only those values.  A surrogate may be defined between
them, but no design exists there, and a simulator may not accept such a value (a fin
count, a layout).  Moving such a factor continuously also breaks SQP: the responses,
evaluated at the snapped point, are flat between levels and jump at their midpoints.

So :func:`~doeflow.optimizers.minimize` never moves a discrete factor continuously.  From
each start, its discrete factors snapped to their nearest levels, :func:`level_search`
optimises the continuous factors with the levels fixed.  It then tries each discrete
factor one level up and one level down, the continuous factors optimised again from
where they were, and moves to the best of those neighbours when it is better (feasible
before infeasible, then the lower objective, or the smaller violation while infeasible).
It stops where no neighbour is better.  The starts spread over the levels, so the search
is a multi-start local search over the lattice of levels.  A combination of levels that
one start has solved is not solved again when another start's search reaches it as a
neighbour: its best run so far stands for it.
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from typing import Callable

import numpy as np

from doeflow.doe.space import DesignSpace
from doeflow.optimizers.method import LocalRun
from doeflow.optimizers.problem import Problem, Response

__all__ = ["discrete_columns", "continuous_columns", "snap_levels", "fixed_levels", "level_neighbours", "level_search", "FixedLevels"]


def discrete_columns(space: DesignSpace) -> list[int]:
    """Indices of the factors with discrete levels."""
    return [j for j, f in enumerate(space.factors) if f.levels is not None]


def continuous_columns(space: DesignSpace) -> np.ndarray:
    """Indices of the factors without levels (the ones SQP moves)."""
    return np.array([j for j, f in enumerate(space.factors) if f.levels is None], dtype=int)


def _coded_levels(space: DesignSpace, j: int) -> np.ndarray:
    factor = space.factors[j]
    return np.asarray(factor.to_coded(np.asarray(factor.levels)), dtype=float)


def snap_levels(space: DesignSpace, u: np.ndarray) -> np.ndarray:
    """``u`` (coded) with each discrete factor at its nearest level."""
    out = np.array(u, dtype=float)
    for j in discrete_columns(space):
        levels = _coded_levels(space, j)
        out[j] = levels[int(np.argmin(np.abs(levels - out[j])))]
    return out


def level_neighbours(space: DesignSpace, u: np.ndarray) -> list[np.ndarray]:
    """``u`` with one discrete factor moved one level down or up (``u`` at levels)."""
    out = []
    for j in discrete_columns(space):
        levels = _coded_levels(space, j)
        at = int(np.argmin(np.abs(levels - u[j])))
        for step in (-1, 1):
            if 0 <= at + step < len(levels):
                v = np.array(u, dtype=float)
                v[j] = levels[at + step]
                out.append(v)
    return out


@dataclass
class FixedLevels(Response):
    """A response of the continuous factors alone, the discrete ones held at fixed values.

    ``free`` are the continuous factors' indices in the full space and ``fixed`` a full
    coded point whose other coordinates are the levels held.
    """

    name: str
    response: Response
    free: np.ndarray
    fixed: np.ndarray

    def full(self, U: np.ndarray) -> np.ndarray:
        U = np.atleast_2d(U)
        out = np.repeat(self.fixed[None, :], len(U), axis=0)
        out[:, self.free] = U
        return out

    def values(self, U):
        return self.response.values(self.full(U))

    def gradients(self, U):
        # Only along the continuous factors: a simulator differenced along a discrete one
        # would cost simulations for a slope that does not exist.
        return self.response.gradients_along(self.full(U), self.free)


def fixed_levels(problem: Problem, u: np.ndarray) -> Problem:
    """``problem`` over its continuous factors, the discrete ones held at ``u``'s levels.

    The constraint scales are the full problem's (the same rows, judged alike).
    """
    space = problem.space
    free = continuous_columns(space)
    if not len(free):
        raise ValueError("every factor is discrete: there is no continuous problem")
    sub_space = DesignSpace(tuple(space.factors[j] for j in free))

    def held(response: Response) -> Response:
        return FixedLevels(response.name, response, free, np.array(u, dtype=float))

    sub = Problem(sub_space, held(problem.objective),
                  tuple(replace(c, response=held(c.response)) for c in problem.constraints), problem.name,
                  problem.objective_scale)
    sub._scales = problem.constraint_scales()
    return sub


def _rank(run: LocalRun, feasible_tol: float) -> tuple[int, float]:
    if run.violation <= feasible_tol and np.isfinite(run.fun):
        return 0, run.fun
    return 1, run.violation


def level_search(u0: np.ndarray, solve: Callable[[np.ndarray], LocalRun], space: DesignSpace,
                 feasible_tol: float, solved: dict[tuple, LocalRun] | None = None) -> LocalRun:
    """The local search over levels from ``u0`` (see the module's description).

    ``solve(u)`` optimises the continuous factors from ``u`` (its discrete factors at
    levels) and returns the run with ``fun`` and ``violation`` filled in.  ``solved``, shared
    by the starts of one minimisation, keeps the best run found at each combination of
    levels: a neighbour another start has solved is taken from it, not solved again (each
    start still solves its own first combination from its own continuous point, which is
    where the starts' diversity lies).  The run returned counts the evaluations and
    iterations of the solves this search made.
    """
    solved = {} if solved is None else solved
    columns = discrete_columns(space)

    def key(u: np.ndarray) -> tuple:
        return tuple(np.round(u[columns], 12))

    def keep(run: LocalRun) -> None:
        known = solved.get(key(run.u))
        if known is None or _rank(run, feasible_tol) < _rank(known, feasible_tol):
            solved[key(run.u)] = run

    current = solve(snap_levels(space, u0))
    keep(current)
    seen = {key(current.u)}
    nfev, nit = current.nfev, current.nit
    while True:
        candidates = []
        for v in level_neighbours(space, current.u):
            if key(v) in seen:
                continue
            seen.add(key(v))
            run = solved.get(key(v))
            if run is None:
                run = solve(v)
                nfev, nit = nfev + run.nfev, nit + run.nit
                keep(run)
            candidates.append(run)
        if not candidates:
            break
        best = min(candidates, key=lambda r: _rank(r, feasible_tol))
        if _rank(best, feasible_tol) >= _rank(current, feasible_tol):
            break
        current = best
    return replace(current, nfev=nfev, nit=nit)
