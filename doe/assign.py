"""Model-aware assignment of factors to orthogonal-array columns.

Given the model to fit, every assignment of factors to columns is scored by the rank and
D-efficiency of the model matrix; the best full-rank one wins.  Ties go to the assignment
whose fit is least biased by the two-factor interactions the model leaves out (the sum of
squares of their alias-matrix entries: by effect hierarchy the likeliest terms a model
misses), then to the one whose left-out interactions are least correlated with each other,
then to the lexicographically smallest column tuple (in factor order, 1-based as in
Taguchi's tables).  So three factors on L8 get columns 1, 2 and 4, the full factorial, not
1, 2 and 3, where column 3 is the interaction of 1 and 2; four get 1, 2, 4 and 7, a
resolution IV fraction, whose main effects no two-factor interaction biases; five on L16
get the resolution V half fraction.

Only assignments that differ for the model are enumerated: factors with the same role in
the model (all of them for the linear and quadratic forms; the interacting and the
non-interacting ones for the interaction form) are interchangeable, so within a role the
columns are taken in ascending order.  For 4 factors on L27 that is 715 x 4 candidates.

Beyond :data:`EXHAUSTIVE_LIMIT` assignments (4 factors on L81 are 91 390, 6 are 3.8 million), a
deterministic column-exchange search takes over: from a few spread-out starts, each step
scores every assignment one column change (or one swap between roles) away, in one batch,
and moves to the best while it improves.  It reaches a good assignment, not a proven best
one; ``ColumnAssignment.search`` says which search chose the columns.
"""

from __future__ import annotations

import itertools
import math
from dataclasses import dataclass

import numpy as np

from doeflow.doe.arrays import OrthogonalArray
from doeflow.doe.diagnostics import d_efficiency, rank_and_d_efficiency
from doeflow.doe.models import PolynomialModel
from doeflow.doe.polynomial import monomials
from doeflow.errors import DesignError

__all__ = ["ColumnAssignment", "assign_columns", "score_columns"]


@dataclass(frozen=True)
class ColumnAssignment:
    """The chosen columns (1-based, in factor order) and how well they estimate the model."""

    columns: tuple[int, ...]
    rank: int
    n_terms: int
    d_efficiency: float
    candidates: int  # assignments scored
    search: str = "exhaustive"  # "exchange" (beyond EXHAUSTIVE_LIMIT assignments) or "given" (doe.columns)


#: The most model-distinct assignments scored one by one; beyond, a column-exchange search.
EXHAUSTIVE_LIMIT = 20_000


def score_columns(oa: OrthogonalArray, columns: tuple[int, ...], model: PolynomialModel) -> tuple[int, float]:
    """Rank of the model matrix and its D-efficiency ``det(X'X / N)^(1/p)`` (0 if deficient)."""
    return d_efficiency(oa.coded(columns), model)


def _role_groups(model: PolynomialModel) -> list[list[int]]:
    """Factor indices grouped by interchangeable role in the model."""
    d = model.n_features
    if model.form == "interaction" and model.interaction_features is not None:
        inside = list(model.interaction_features)
        outside = [i for i in range(d) if i not in inside]
        return [g for g in (inside, outside) if g]
    return [list(range(d))]


def _count_assignments(n_columns: int, groups: list[list[int]], d: int) -> int:
    """How many assignments :func:`_assignments` yields: column sets times their splits over the roles."""
    total, rest = math.comb(n_columns, d), d
    for group in groups:
        total *= math.comb(rest, len(group))
        rest -= len(group)
    return total


def _canonical(columns: list[int], groups: list[list[int]]) -> tuple[int, ...]:
    """Columns in factor order, ascending within each role (the form :func:`_assignments` yields)."""
    out = list(columns)
    for group in groups:
        for factor, col in zip(group, sorted(columns[f] for f in group)):
            out[factor] = col
    return tuple(out)


def _exchange(oa: OrthogonalArray, model: PolynomialModel, groups: list[list[int]], d: int):
    """A column-exchange search: ``(candidates scored, their ranks, D-efficiencies)``."""
    n = oa.n_columns
    starts = {_canonical(list(range(1, d + 1)), groups), _canonical(list(range(n - d + 1, n + 1)), groups),
              _canonical(sorted({int(round(v)) for v in np.linspace(1, n, d)}) if d > 1 else [1], groups)}
    starts = sorted(start for start in starts if len(set(start)) == d)
    seen: dict[tuple[int, ...], tuple[int, float]] = {}

    def score(candidates):
        new = [c for c in dict.fromkeys(candidates) if c not in seen]
        for lo in range(0, len(new), 4096):
            ranks, values = _score_many(oa, new[lo:lo + 4096], model)
            seen.update(zip(new[lo:lo + 4096], zip(ranks.tolist(), values.tolist())))

    def key(columns):  # more rank, then more D-efficiency, then the smaller tuple
        rank, value = seen[columns]
        return (rank, value, tuple(-c for c in columns))

    role = {factor: g for g, group in enumerate(groups) for factor in group}
    for current in starts:
        score([current])
        while True:
            unused = [c for c in range(1, n + 1) if c not in current]
            moves = [list(current[:f]) + [c] + list(current[f + 1:]) for f in range(d) for c in unused]
            moves += [[current[j] if k == i else current[i] if k == j else current[k] for k in range(d)]
                      for i in range(d) for j in range(i + 1, d) if role[i] != role[j]]
            neighbours = [_canonical(m, groups) for m in moves]
            score(neighbours)
            best = max(neighbours, key=key, default=current)
            if key(best) <= key(current):
                break
            current = best
    candidates = list(seen)
    ranks = np.array([seen[c][0] for c in candidates], dtype=int)
    values = np.array([seen[c][1] for c in candidates])
    return candidates, ranks, values


def _assignments(n_columns: int, groups: list[list[int]], d: int):
    """Column tuples in factor order, one per model-distinct assignment."""
    for combo in itertools.combinations(range(1, n_columns + 1), d):
        remaining = list(combo)

        def split(group_index: int, pool: list[int], chosen: dict[int, list[int]]):
            if group_index == len(groups):
                yield chosen
                return
            size = len(groups[group_index])
            for cols in itertools.combinations(pool, size):
                rest = [c for c in pool if c not in cols]
                yield from split(group_index + 1, rest, {**chosen, group_index: list(cols)})

        for chosen in split(0, remaining, {}):
            tuple_by_factor = [0] * d
            for g, factors in enumerate(groups):
                for factor, col in zip(factors, chosen[g]):
                    tuple_by_factor[factor] = col
            yield tuple(tuple_by_factor)


def _score_many(oa: OrthogonalArray, candidates: list[tuple[int, ...]], model: PolynomialModel):
    """Ranks and D-efficiencies of many assignments in one batched computation."""
    coded = oa.coded(tuple(range(1, oa.n_columns + 1)))  # (N, n_columns)
    U = coded[:, np.asarray(candidates) - 1]  # (N, C, d)
    X = monomials(U, model.powers)  # (N, C, p)
    return rank_and_d_efficiency(np.moveaxis(X, 1, 0))


def _two_factor_aliasing(oa: OrthogonalArray, candidates: list[tuple[int, ...]], model: PolynomialModel) -> np.ndarray:
    """Per assignment, how much the two-factor interactions ``Z`` that ``model`` leaves out
    confound: ``(bias, overlap)``, shape ``(n_candidates, 2)``.

    ``bias`` is the sum of squares of their alias matrix ``(X'X)^+ X' Z`` (how they move
    the model's coefficients); ``overlap`` that of the correlations between two of them
    (how far the runs could tell them apart in a later fit), the criterion that prefers 5
    factors in 16 runs at resolution V to resolution IV.  Zero where none is left out.
    """
    pairs = model.left_out((2,), [1] * model.n_features)  # x_i x_j, i != j
    if not len(pairs) or len(candidates) < 2:
        return np.zeros((len(candidates), 2))
    coded = oa.coded(tuple(range(1, oa.n_columns + 1)))
    out = np.empty((len(candidates), 2))
    for lo in range(0, len(candidates), 4096):
        U = np.moveaxis(coded[:, np.asarray(candidates[lo:lo + 4096]) - 1], 1, 0)  # (C, N, d)
        X, Z = monomials(U, model.powers), monomials(U, pairs)
        Xt = np.swapaxes(X, 1, 2)
        alias = np.linalg.solve(Xt @ X, Xt @ Z)  # every tied assignment has full rank
        out[lo:lo + 4096, 0] = np.sum(alias**2, axis=(1, 2))
        centred = Z - Z.mean(axis=1, keepdims=True)
        norms = np.linalg.norm(centred, axis=1, keepdims=True)
        unit = np.divide(centred, norms, out=np.zeros_like(centred), where=norms > 1e-12)
        gram = np.swapaxes(unit, 1, 2) @ unit
        out[lo:lo + 4096, 1] = (np.sum(gram**2, axis=(1, 2)) - np.sum(np.diagonal(gram, axis1=1, axis2=2)**2, axis=1)) / 2
    return out


def assign_columns(oa: OrthogonalArray, model: PolynomialModel) -> ColumnAssignment:
    """The best column assignment of ``model``'s factors on ``oa``.

    Raises
    ------
    DesignError
        When the array has fewer columns than factors, or no assignment gives the model
        matrix full rank (the message names the best rank and the model's term count).
    """
    d = model.n_features
    if d > oa.n_columns:
        raise DesignError(f"{oa.label} has {oa.n_columns} columns, fewer than the {d} factors")
    if model.n_terms > oa.n_runs:
        raise DesignError(
            f"{oa.label} cannot estimate the {model.form} model: {model.n_terms} terms but only {oa.n_runs} runs "
            f"(rank at most {oa.n_runs} < {model.n_terms} terms)"
        )
    groups = _role_groups(model)
    search = "exhaustive" if _count_assignments(oa.n_columns, groups, d) <= EXHAUSTIVE_LIMIT else "exchange"
    if search == "exchange":
        candidates, ranks, d_eff = _exchange(oa, model, groups, d)
    else:
        candidates = list(_assignments(oa.n_columns, groups, d))
        ranks = np.zeros(len(candidates), dtype=int)
        d_eff = np.zeros(len(candidates))
        for lo in range(0, len(candidates), 4096):  # bounded memory for wide arrays
            ranks[lo:lo + 4096], d_eff[lo:lo + 4096] = _score_many(oa, candidates[lo:lo + 4096], model)
    full = np.flatnonzero(ranks >= model.n_terms)
    if full.size == 0:
        raise DesignError(
            f"{oa.label} cannot estimate the {model.form} model ({model.n_terms} terms): "
            f"the best column assignment has rank {int(ranks.max())} < {model.n_terms} terms"
        )
    best_value = d_eff[full].max()
    tied = [candidates[i] for i in full if d_eff[i] >= best_value * (1 - 1e-9)]  # equal to rounding
    aliasing = np.round(_two_factor_aliasing(oa, tied, model), 9)
    columns = min(zip(map(tuple, aliasing.tolist()), tied))[1]
    i = candidates.index(columns)
    return ColumnAssignment(columns, int(ranks[i]), model.n_terms, float(d_eff[i]), len(candidates), search)
