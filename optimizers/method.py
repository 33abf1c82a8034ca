"""The optimiser plug-in: a local method that :func:`~doeflow.optimizers.minimize` runs from
every start.

A method is one class registered in :data:`~doeflow.optimizers.METHODS`.  It sees the
problem in coded units, always with the constraint convention ``g(u) <= 0`` (converted at
the SciPy boundary, never elsewhere), and returns a :class:`LocalRun`; ``minimize`` turns
the best run into the one frozen :class:`~doeflow.optimizers.OptResult` every method
shares (multipliers and KKT residual computed the same way for all).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import ClassVar

import numpy as np

from doeflow.optimizers.problem import Problem

__all__ = ["Method", "LocalRun"]


@dataclass
class LocalRun:
    """One local run from one start (``fun`` and ``violation`` are filled in by ``minimize``)."""

    u: np.ndarray
    fun: float
    violation: float  # relative to the constraint scales
    converged: bool
    nfev: int
    nit: int
    status: int  # 0 converged, 1 iteration limit, 3 failed (OptResult.STATUS)
    message: str
    warnings: tuple[str, ...] = ()  # what the solver warned about (recorded, never silenced)


class Method:
    """Base class of local optimiser methods.

    Parameters
    ----------
    maxiter : int
    tol : float
    """

    name: ClassVar[str] = ""

    def __init__(self, maxiter: int = 200, tol: float = 1e-12):
        self.maxiter = maxiter
        self.tol = tol

    def run(self, problem: Problem, u0: np.ndarray, f_scale: float) -> LocalRun:
        """Minimise ``problem.objective / f_scale`` from ``u0`` within ``[-1, 1]^d``."""
        raise NotImplementedError
