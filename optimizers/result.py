"""The one result type every optimiser returns."""

from __future__ import annotations

from dataclasses import asdict, dataclass, field
from typing import Any

__all__ = ["OptResult", "StartSpread", "STATUS"]

#: Status codes shared by every method.
STATUS = {
    0: "converged to a feasible point",
    1: "iteration limit reached",
    2: "infeasible: no start reached a feasible point",
    3: "numerical failure",
}


@dataclass(frozen=True)
class StartSpread:
    """How the local optima from different starts compare."""

    n_starts: int
    n_converged: int
    n_feasible: int
    n_distinct: int
    fun_best: float
    fun_worst: float
    max_distance: float  # between distinct local optima, coded units


@dataclass(frozen=True)
class OptResult:
    """The same fields for every method (unlike SciPy's ``OptimizeResult``).

    Attributes
    ----------
    x : dict
        Optimum in natural units, by factor name.
    fun : float
        Objective at ``x``.
    success : bool
        Converged to a point that satisfies every constraint.
    status : int
        See :data:`STATUS`.
    message : str
        What happened; for infeasible problems it names the violated constraint.
    nfev, nit : int
        Objective evaluations and iterations summed over starts.
    max_constraint_violation : float
        Largest ``g(x) > 0`` in the constraint's units (0 when feasible).
    multipliers : dict
        Lagrange multipliers by constraint and bound name (0 when inactive), for
        ``grad f + sum l_i grad g_i = 0`` with ``g_i <= 0`` written as ``r - upper`` or
        ``lower - r``.  Inequality multipliers are >= 0 and give the sensitivity of the
        optimum to the bound: ``df*/d(upper) = -l``, ``df*/d(lower) = +l``; an equality's
        multiplier has either sign, ``df*/d(value) = -l``.
    active_constraints : tuple of str
    kkt_residual : float
        Relative stationarity residual ``|grad f + sum l grad g|_inf / max(|grad f|_inf, f_scale)``
        with ``f_scale`` the objective's size at the starts (per coded unit).
    x_coded : tuple of float
    constraint_values : dict
        ``g(x)`` of every inequality (``<= 0`` is satisfied).
    method : str
    spread : StartSpread
    """

    x: dict[str, float]
    fun: float
    success: bool
    status: int
    message: str
    nfev: int
    nit: int
    max_constraint_violation: float
    multipliers: dict[str, float]
    active_constraints: tuple[str, ...]
    kkt_residual: float
    x_coded: tuple[float, ...]
    constraint_values: dict[str, float]
    method: str
    spread: StartSpread
    extra: dict[str, Any] = field(default_factory=dict)

    def to_dict(self) -> dict[str, Any]:
        data = asdict(self)
        data["active_constraints"] = list(self.active_constraints)
        data["x_coded"] = list(self.x_coded)
        return data
