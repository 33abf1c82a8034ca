"""Weighted alpha-sweep between two objectives (the source's Eq. 6-11) and its Pareto front.

For each ``alpha`` the problem ``min (1 - alpha) f1~ + alpha f2~`` is solved under the
common constraints, where each objective is normalised by the payoff table of the two
single-objective optima::

    fi~ = (fi - fi_utopia) / (fi_nadir - fi_utopia)

with ``f1_utopia = f1(x1*)``, ``f1_nadir = f1(x2*)`` and likewise for f2 (so both run from
0 to 1 between the two optima).  Each alpha starts from its neighbour's optimum and from
seeded space-filling points.

The output flags what a weighted sum cannot do well: dominated points, duplicates
(several alphas landing on the same design) and gaps (a jump between neighbours).  Both
flags use one tolerance, ``TOLERANCE``, on the normalised objectives.  A gap is only
called non-convex with evidence: an epsilon-constraint solve at the gap's midpoint
(minimise f1 with f2 bounded by the midpoint of the two neighbours) that finds a point
between them that neither dominates, on the far side of the line joining them from the
utopia point, where no weighted sum can reach it.  (A point on the utopia's side would
have been found by some weight: the gap is then only uneven spacing.)  The 2-D hypervolume is
computed against a stated reference point (default: the nadir plus 10 % of each range).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field
from typing import Sequence

import numpy as np

from doeflow.optimizers.problem import Problem, Response, WeightedResponse
from doeflow.optimizers.result import OptResult
from doeflow.optimizers.sqp import minimize

__all__ = ["SweepPoint", "Sweep", "alpha_sweep", "hypervolume_2d", "nondominated", "TOLERANCE"]

#: The one tolerance of dominance and duplicates, on the normalised objectives (0 to 1
#: between the two single-objective optima).
TOLERANCE = 1e-6


@dataclass(frozen=True)
class SweepPoint:
    alpha: float
    x: dict[str, float]
    f1: float
    f2: float
    f1_normalised: float
    f2_normalised: float
    success: bool
    dominated: bool
    duplicate_of: float | None  # the alpha whose point this repeats
    result: OptResult


@dataclass(frozen=True)
class Sweep:
    objectives: tuple[str, str]
    points: tuple[SweepPoint, ...]
    utopia: tuple[float, float]
    nadir: tuple[float, float]
    reference: tuple[float, float]
    hypervolume: float
    gaps: tuple[tuple[float, float], ...]  # alpha pairs between which the front jumps
    notes: tuple[str, ...] = field(default_factory=tuple)
    #: Points found by epsilon-constraint solves inside gaps, beyond the line joining the
    #: neighbours (the evidence of a non-convex front): ``(alpha_a, alpha_b, f1, f2)``.
    nonconvex: tuple[tuple[float, float, float, float], ...] = field(default_factory=tuple)

    def to_dict(self) -> dict:
        data = asdict(self)
        for p, point in zip(data["points"], self.points):
            p["result"] = point.result.to_dict()
        return data


#: How the two objectives are combined: weighted sums, or the epsilon-constraint method.
SCALARISATIONS = ("weighted", "epsilon")


def nondominated(f: np.ndarray, tol: float = 1e-12) -> np.ndarray:
    """Mask of the points of ``f`` (n, 2) that no other point dominates (minimisation)."""
    n = len(f)
    keep = np.ones(n, dtype=bool)
    for i in range(n):
        better_eq = np.all(f <= f[i] + tol, axis=1)
        strictly = np.any(f < f[i] - tol, axis=1)
        if np.any(better_eq & strictly):
            keep[i] = False
    return keep


def hypervolume_2d(f: np.ndarray, reference: Sequence[float]) -> float:
    """Area dominated by the points ``f`` (n, 2) and bounded by ``reference`` (minimisation)."""
    ref = np.asarray(reference, dtype=float)
    pts = np.asarray(f, dtype=float)
    pts = pts[np.all(pts < ref, axis=1)]
    if not len(pts):
        return 0.0
    pts = pts[nondominated(pts)]
    pts = pts[np.argsort(pts[:, 0])]
    area, previous_f2 = 0.0, ref[1]
    for f1, f2 in pts:
        if f2 < previous_f2:
            area += (ref[0] - f1) * (previous_f2 - f2)
            previous_f2 = f2
    return float(area)


def alpha_sweep(
    problem: Problem,
    objective2: Response,
    alphas: Sequence[float] | None = None,
    *,
    n_starts: int = 4,
    seed: int | None = 0,
    doe_points=None,
    reference: Sequence[float] | None = None,
    method: str = "slsqp",
    endpoints: tuple[OptResult, OptResult] | None = None,
    scalarisation: str = "weighted",
) -> Sweep:
    """Sweep ``(1 - alpha) f1~ + alpha f2~`` with ``f1 = problem.objective``, or (``scalarisation =
    "epsilon"``) minimise ``f1`` subject to ``f2 <= f2(opt1) - alpha (f2(opt1) - f2(opt2))``.

    The epsilon-constraint method spreads its bounds over the payoff range of ``f2``, so it
    reaches the non-convex parts of a front that no weighted sum can; ``alpha`` is then the
    position of the bound along that range (0: the optimum of f1, 1: the optimum of f2).

    Parameters
    ----------
    problem : Problem
        Holds the space, ``f1`` and the constraints (shared by every alpha).
    objective2 : Response
        ``f2``.
    alphas : sequence of float
        Default ``0, 0.1, ..., 1``.
    endpoints : (OptResult, OptResult), optional
        Already computed single-objective optima of f1 and f2 (reused, not re-solved).
    reference : (float, float), optional
        Hypervolume reference point in raw objective units.
    """
    alphas = np.linspace(0.0, 1.0, 11) if alphas is None else np.asarray(alphas, dtype=float)
    if np.any(alphas < 0) or np.any(alphas > 1):
        raise ValueError("alphas must lie in [0, 1]")
    if scalarisation not in SCALARISATIONS:
        raise ValueError(f"scalarisation: unknown value {scalarisation!r}; valid: {', '.join(SCALARISATIONS)}")
    f1, f2 = problem.objective, objective2
    p2 = problem.with_objective(f2, problem.name)
    if endpoints is None:
        opt1 = minimize(problem, method, doe_points=doe_points, n_starts=n_starts, seed=seed)
        opt2 = minimize(p2, method, doe_points=doe_points, n_starts=n_starts, seed=seed)
    else:
        opt1, opt2 = endpoints
    u1, u2 = np.array(opt1.x_coded)[None, :], np.array(opt2.x_coded)[None, :]
    utopia = (float(f1.values(u1)[0]), float(f2.values(u2)[0]))
    nadir = (float(f1.values(u2)[0]), float(f2.values(u1)[0]))
    notes = []
    spans = []
    for i, (lo, hi) in enumerate(zip(utopia, nadir)):
        span = hi - lo
        if not span > 1e-12 * max(abs(lo), abs(hi), 1e-300):
            notes.append(f"objective {i + 1} barely changes between the two optima: the objectives do not conflict")
            span = max(abs(lo), 1e-300)
        spans.append(span)
    points = []
    previous_x = None
    for alpha in alphas:
        if scalarisation == "epsilon":
            result = _epsilon_point(problem, f2, float(alpha), opt1, opt2, nadir[1], spans[1], method, previous_x,
                                    doe_points, n_starts, seed)
            u = np.array(result.x_coded)[None, :]
            points.append([alpha, result, float(f1.values(u)[0]), float(f2.values(u)[0])])
            if result.success:
                previous_x = result.x
            continue
        weighted = WeightedResponse(
            f"sweep[{alpha:.3g}]",
            ((1.0 - alpha, f1, utopia[0], spans[0]), (alpha, f2, utopia[1], spans[1])),
        )
        sub = problem.with_objective(weighted, f"alpha={alpha:.3g}")
        starts = previous_x if previous_x is not None else None
        result = minimize(sub, method, x0=starts, doe_points=doe_points, n_starts=n_starts, seed=seed)
        # Keep the endpoints' own optima where they are better (same problem at alpha 0 / 1),
        # compared in the units of the weighted objective (not the endpoint's raw value).
        for end_alpha, end in ((0.0, opt1), (1.0, opt2)):
            if alpha == end_alpha and end.success:
                at_end = float(weighted.values(np.array(end.x_coded)[None, :])[0])
                if not result.success or at_end < result.fun - TOLERANCE:
                    result = minimize(sub, method, x0=end.x, n_starts=0)
        u = np.array(result.x_coded)[None, :]
        v1, v2 = float(f1.values(u)[0]), float(f2.values(u)[0])
        points.append([alpha, result, v1, v2])
        if result.success:
            previous_x = result.x
    values = np.array([[p[2], p[3]] for p in points])
    ok = np.array([p[1].success for p in points])
    norm = (values - np.array(utopia)) / np.array(spans)
    mask = np.zeros(len(points), dtype=bool)
    if ok.any():
        mask[ok] = nondominated(norm[ok], tol=TOLERANCE)  # a duplicate never dominates its twin
    final = []
    duplicate_of: list[float | None] = []
    for i, (alpha, result, v1, v2) in enumerate(points):
        dup = None
        for j in range(i):
            if points[j][1].success and result.success and np.max(np.abs(norm[i] - norm[j])) <= TOLERANCE:
                dup = float(points[j][0])
                break
        duplicate_of.append(dup)
        final.append(SweepPoint(float(alpha), result.x, v1, v2, float(norm[i, 0]), float(norm[i, 1]),
                                bool(result.success), bool(not mask[i]), dup, result))
    # Gaps: a jump between neighbouring distinct points much larger than the even spacing.
    distinct = [i for i in range(len(final)) if final[i].success and duplicate_of[i] is None]
    gaps = []
    if len(distinct) >= 2:
        steps = [np.linalg.norm(norm[b] - norm[a]) for a, b in zip(distinct[:-1], distinct[1:])]
        even = np.sqrt(2.0) / max(len(alphas) - 1, 1)
        for (a, b), step in zip(zip(distinct[:-1], distinct[1:]), steps):
            if step > 3 * even:
                gaps.append((float(final[a].alpha), float(final[b].alpha)))
    nonconvex = []
    for a_alpha, b_alpha in (gaps if scalarisation == "weighted" else ()):
        a = next(p for p in final if p.alpha == a_alpha)
        b = next(p for p in final if p.alpha == b_alpha)
        found = _epsilon_midpoint(problem, f1, f2, a, b, utopia, spans, method, seed)
        if found is not None:
            nonconvex.append((a_alpha, b_alpha, found[0], found[1]))
    for a_alpha, b_alpha, v1, v2 in nonconvex:
        notes.append(
            f"the front is non-convex between alpha {a_alpha:g} and {b_alpha:g}: an epsilon-constraint solve found "
            f"the Pareto point ({v1:.6g}, {v2:.6g}) beyond the line joining them, where no weighted sum reaches; "
            "designs there are missing from this sweep"
        )
    uneven = [g for g in gaps if g not in {(a, b) for a, b, _, _ in nonconvex}]
    if uneven and scalarisation == "weighted":
        pairs = ", ".join(f"alpha {a:g} and {b:g}" for a, b in uneven)
        notes.append(f"the points are spaced unevenly between {pairs}; an epsilon-constraint solve there found no "
                     "point that a weighted sum cannot reach")
    if any(d is not None for d in duplicate_of):
        notes.append("several alphas give the same design (flagged duplicate_of)")
    if reference is None:
        reference = (nadir[0] + 0.1 * spans[0], nadir[1] + 0.1 * spans[1])
    front = values[ok & mask] if ok.any() else np.zeros((0, 2))
    hv = hypervolume_2d(front, reference)
    return Sweep((f1.name, f2.name), tuple(final), utopia, nadir, tuple(float(r) for r in reference), hv,
                 tuple(gaps), tuple(notes), tuple(nonconvex))


def _epsilon_point(problem, f2, alpha, opt1, opt2, f2_at_opt1, span2, method, previous_x, doe_points,
                   n_starts, seed) -> OptResult:
    """``min f1`` subject to ``f2 <= f2(opt1) - alpha span2`` (the ends are the two optima)."""
    from doeflow.optimizers.problem import Constraint

    if alpha == 0.0 and opt1.success:
        return opt1
    if alpha == 1.0 and opt2.success:
        return opt2
    bound = f2_at_opt1 - alpha * span2
    sub = Problem(problem.space, problem.objective, tuple(problem.constraints) + (Constraint(f2, upper=bound),),
                  f"epsilon={alpha:.3g}", problem.objective_scale)
    # Warm start from the previous bound's design, and from the f2 optimum (always feasible).
    starts = previous_x if previous_x is not None else opt2.x
    result = minimize(sub, method, x0=starts, doe_points=doe_points, n_starts=n_starts, seed=seed)
    if not result.success and opt2.success:
        result = minimize(sub, method, x0=opt2.x, n_starts=0)
    return result


def _epsilon_midpoint(problem, f1, f2, a, b, utopia, spans, method, seed) -> tuple[float, float] | None:
    """An epsilon-constraint Pareto point between sweep points ``a`` and ``b`` beyond their chord, or None.

    Minimises f1 with ``f2 <=`` the midpoint of the neighbours' f2 values.  The point is
    evidence of non-convexity if it lies strictly between the two in f1, is dominated by
    neither, and lies on the far side of the straight line joining them from the utopia
    point (by more than :data:`TOLERANCE`, normalised).
    """
    from doeflow.optimizers.problem import Constraint

    bound = 0.5 * (a.f2 + b.f2)
    sub = Problem(problem.space, f1, tuple(problem.constraints) + (Constraint(f2, upper=bound),),
                  f"epsilon[{a.alpha:g},{b.alpha:g}]", problem.objective_scale)
    start = a.x if a.f2 > b.f2 else b.x
    result = minimize(sub, method, x0=start, n_starts=3, seed=seed)
    if not result.success:
        return None
    u = np.array(result.x_coded)[None, :]
    v1, v2 = float(f1.values(u)[0]), float(f2.values(u)[0])
    p = (np.array([v1, v2]) - np.array(utopia)) / np.array(spans)
    pa, pb = np.array([a.f1_normalised, a.f2_normalised]), np.array([b.f1_normalised, b.f2_normalised])
    direction = pb - pa
    normal = np.array([direction[1], -direction[0]])  # points away from the utopia for a front a -> b
    length = np.linalg.norm(direction)
    if length == 0:
        return None
    lo, hi = sorted((a.f1_normalised, b.f1_normalised))
    if not lo + TOLERANCE < p[0] < hi - TOLERANCE:
        return None
    side = float(normal @ (p - pa)) / length
    utopia_side = float(normal @ (np.zeros(2) - pa)) / length
    # Unreachable by any weight: on the other side of the chord from the utopia point.
    if side * np.sign(utopia_side) < -TOLERANCE:
        return v1, v2
    return None
