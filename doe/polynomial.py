"""The polynomial core: monomials, their derivatives, affine substitution and the hat matrix.

One implementation used by every layer that works with polynomials: the DOE's model
matrices and column assignment (:mod:`doeflow.doe.models`, :mod:`doeflow.doe.assign`),
the quadratic surrogate (evaluation, gradient, Hessian, natural-unit coefficients,
leverages), the optimisers' exact polynomial responses and certificates
(:class:`Polynomial`) and the sparse fits (exact PRESS).

Exponent arrays ``powers`` have shape ``(n_terms, n_vars)``; points ``U`` ``(n, n_vars)``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import cached_property, lru_cache
from itertools import product
from typing import Mapping

import numpy as np

__all__ = [
    "Polynomial",
    "replicate_groups",
    "monomials",
    "monomial_gradient",
    "monomial_hessian",
    "substitute_affine",
    "QRFit",
    "qr_fit",
]


def monomials(U: np.ndarray, powers: np.ndarray) -> np.ndarray:
    """The model matrix ``prod_j U[:, j] ** powers[k, j]``, shape ``(..., n_terms)``.

    Leading axes of ``U`` broadcast: ``(n, d)`` gives ``(n, p)``, ``(n, c, d)`` ``(n, c, p)``.
    """
    U = np.asarray(U, dtype=float)
    powers = np.asarray(powers)
    if U.size * len(powers) < _TABLE_FROM or powers.dtype.kind not in "iu" or not powers.size or powers.min() < 0:
        return np.prod(U[..., None, :] ** powers[(None,) * (U.ndim - 1)], axis=-1)
    # Many points (a column search, a large DOE): the powers of each variable by repeated
    # multiplication, then one product per variable, instead of a float ``pow`` per element.
    table = np.empty((int(powers.max()) + 1, *U.shape))
    table[0] = 1.0
    for exponent in range(1, len(table)):
        table[exponent] = table[exponent - 1] * U
    out = np.ones((*U.shape[:-1], len(powers)))
    for j in range(U.shape[-1]):
        out *= np.moveaxis(table[powers[:, j], ..., j], 0, -1)
    return out


#: Points x terms from which :func:`monomials` uses a table of powers.
_TABLE_FROM = 20_000


def monomial_gradient(U: np.ndarray, powers: np.ndarray, coefficients: np.ndarray) -> np.ndarray:
    """Gradient of ``monomials(U, powers) @ coefficients``, shape ``(n, n_vars)``."""
    U = np.atleast_2d(np.asarray(U, dtype=float))
    powers = np.asarray(powers, dtype=int).reshape(-1, U.shape[1])
    lowered = _lowered(powers.tobytes(), powers.shape)
    n_terms, n_vars = powers.shape
    factors = powers.T * np.asarray(coefficients, dtype=float)  # (n_vars, n_terms)
    values = monomials(U, lowered).reshape(len(U), n_vars, n_terms)
    return (values * factors).sum(axis=-1)


@lru_cache(maxsize=256)
def _lowered(powers_bytes: bytes, shape: tuple[int, int]) -> np.ndarray:
    """Every partial derivative's exponents in one array, ``(n_vars * n_terms, n_vars)``: term k
    of d/du_j is ``powers[k, j] * coef[k] * u^(powers[k] - e_j)``; terms without u_j keep a
    zero power there (their factor is zero), so one evaluation gives the whole gradient."""
    powers = np.frombuffer(powers_bytes, dtype=int).reshape(shape)
    n_terms, n_vars = shape
    lowered = np.maximum(powers[None, :, :] - np.eye(n_vars, dtype=int)[:, None, :], 0)
    lowered = lowered.reshape(n_vars * n_terms, n_vars)
    lowered.flags.writeable = False
    return lowered


def monomial_hessian(U: np.ndarray, powers: np.ndarray, coefficients: np.ndarray) -> np.ndarray:
    """Hessian of ``monomials(U, powers) @ coefficients``, shape ``(n, n_vars, n_vars)``."""
    U = np.atleast_2d(np.asarray(U, dtype=float))
    powers = np.asarray(powers, dtype=int)
    coefficients = np.asarray(coefficients, dtype=float)
    n, d = U.shape
    H = np.zeros((n, d, d))
    for j in range(d):
        for k in range(j, d):
            lowered = powers.copy()
            factor = lowered[:, j].astype(float)
            lowered[:, j] -= 1
            factor = factor * np.where(lowered[:, k] > 0, lowered[:, k], 0)
            mask = factor != 0
            if not mask.any():
                continue
            reduced = lowered[mask]
            reduced[:, k] -= 1
            H[:, j, k] = monomials(U, reduced) @ (coefficients[mask] * factor[mask])
            H[:, k, j] = H[:, j, k]
    return H


def substitute_affine(powers: np.ndarray, coefficients: np.ndarray, shift: np.ndarray,
                      gain: np.ndarray) -> dict[tuple[int, ...], float]:
    """``p(shift + gain * v)`` as exponent -> coefficient in ``v`` (binomial expansion).

    The terms of ``powers`` come first, in their order, then any the expansion adds.
    """
    out: dict[tuple[int, ...], float] = {tuple(int(v) for v in row): 0.0 for row in np.asarray(powers)}
    for row, c in zip(np.asarray(powers, dtype=int), np.asarray(coefficients, dtype=float)):
        for q in product(*[range(int(p) + 1) for p in row]):
            factor = float(c)
            for p, qj, a, b in zip(row, q, shift, gain):
                factor *= math.comb(int(p), qj) * float(a) ** (int(p) - qj) * float(b) ** qj
            if factor != 0.0:
                key = tuple(int(v) for v in q)
                out[key] = out.get(key, 0.0) + factor
    return out


@dataclass(frozen=True)
class QRFit:
    """A least-squares fit by rank-revealing QR (column pivoting).

    Attributes
    ----------
    rank : int
        Numerical rank (``|R_ii| > tol |R_11|``, ``tol = max(n, p) eps``).
    leverage : ndarray, shape (n,)
        Diagonal of the hat matrix ``H = Q_r Q_r'`` on the estimable columns.
    unscaled_cov : ndarray, shape (p, p)
        ``(X'X)^-1`` from the triangular factor (full rank); for a rank-deficient matrix,
        the inverse on the estimable columns with NaN for the others.
    """

    rank: int
    leverage: np.ndarray
    unscaled_cov: np.ndarray
    basis: np.ndarray  # Q_r, an orthonormal basis of the estimable column space

    def residuals(self, y: np.ndarray) -> np.ndarray:
        """Least-squares residuals ``y - Q_r Q_r' y``."""
        y = np.asarray(y, dtype=float)
        return y - self.basis @ (self.basis.T @ y)

    @property
    def unscaled_cov_diag(self) -> np.ndarray:
        return np.diag(self.unscaled_cov)

    @property
    def leverage_one_runs(self) -> tuple[int, ...]:
        """Rows (0-based) of leverage 1, to round-off: the fit passes through them whatever
        their values, and leaving one out loses a term (PRESS is undefined)."""
        return tuple(int(i) for i in np.flatnonzero(self.leverage >= 1 - 1e-10))

    def unleavable_runs(self, groups: tuple[np.ndarray, ...] = ()) -> tuple[int, ...]:
        """Rows (0-based) that cannot be left out without losing a term: a row of leverage 1,
        or the rows of one of ``groups`` (the replicates of a point, left out together) whose
        hat block ``H_GG`` has an eigenvalue 1 (together they fix a term alone)."""
        bad = set(self.leverage_one_runs)
        for group in groups:
            block = self.basis[group]
            if np.linalg.norm(block, 2) ** 2 >= 1 - 1e-10:
                bad.update(int(i) for i in group)
        return tuple(sorted(bad))

    def loo_residuals(self, residuals: np.ndarray, groups: tuple[np.ndarray, ...] = ()) -> np.ndarray:
        """Exact leave-one-point-out residuals from the fit's ``residuals`` ``e``: ``e_i / (1 - h_ii)``
        for a lone run, and ``(I - H_GG)^-1 e_G`` for the runs ``G`` of one of ``groups``, left
        out together (a replicate left in would predict its twin).  Call it only when
        :meth:`unleavable_runs` is empty."""
        residuals = np.asarray(residuals, dtype=float)
        out = residuals / (1 - self.leverage)
        for group in groups:
            block = self.basis[group]
            out[group] = np.linalg.solve(np.eye(len(group)) - block @ block.T, residuals[group])
        return out


def replicate_groups(X: np.ndarray) -> tuple[np.ndarray, ...]:
    """The rows (0-based) of each point that appears more than once in ``X`` (identical rows),
    ordered by their first row: the runs leave-one-out must leave out together."""
    X = np.asarray(X, dtype=float)
    if len(X) < 2:
        return ()
    _, first, inverse, counts = np.unique(X, axis=0, return_index=True, return_inverse=True, return_counts=True)
    inverse = np.asarray(inverse).ravel()
    return tuple(np.flatnonzero(inverse == g) for g in sorted(np.flatnonzero(counts > 1), key=lambda g: first[g]))


def qr_fit(X: np.ndarray) -> QRFit:
    """Rank, leverages and unscaled coefficient variances of the model matrix ``X``."""
    from scipy.linalg import qr, solve_triangular

    X = np.asarray(X, dtype=float)
    n, p = X.shape
    if n == 0 or p == 0:
        return QRFit(0, np.zeros(n), np.full((p, p), np.nan), np.zeros((n, 0)))
    Q, R, perm = qr(X, mode="economic", pivoting=True)
    diag = np.abs(np.diag(R))
    tol = max(n, p) * np.finfo(float).eps * (diag[0] if diag.size else 0.0)
    rank = int(np.sum(diag > tol))
    leverage = np.sum(Q[:, :rank] ** 2, axis=1)
    cov = np.full((p, p), np.nan)
    keep = perm[:rank]
    R_inv = solve_triangular(R[:rank, :rank], np.eye(rank))
    cov[np.ix_(keep, keep)] = R_inv @ R_inv.T  # for a deficient matrix: given the dropped columns
    return QRFit(rank, leverage, cov, Q[:, :rank])


@dataclass(frozen=True, eq=False)
class Polynomial:
    """``sum_a c_a u^a`` over ``n_vars`` variables; ``terms`` maps exponent tuples to coefficients."""

    n_vars: int
    terms: Mapping[tuple[int, ...], float]

    @classmethod
    def from_arrays(cls, powers: np.ndarray, coefficients: np.ndarray) -> Polynomial:
        terms: dict[tuple[int, ...], float] = {}
        for row, c in zip(np.asarray(powers, dtype=int), np.asarray(coefficients, dtype=float)):
            key = tuple(int(p) for p in row)
            terms[key] = terms.get(key, 0.0) + float(c)
        return cls(len(powers[0]) if len(powers) else 0, terms)

    @classmethod
    def constant(cls, n_vars: int, value: float) -> Polynomial:
        return cls(n_vars, {(0,) * n_vars: float(value)})

    @property
    def degree(self) -> int:
        return max((sum(k) for k, c in self.terms.items() if c != 0.0), default=0)

    def __add__(self, other: Polynomial) -> Polynomial:
        terms = dict(self.terms)
        for k, c in other.terms.items():
            terms[k] = terms.get(k, 0.0) + c
        return Polynomial(self.n_vars, terms)

    def scale(self, factor: float, offset: float = 0.0) -> Polynomial:
        """``factor * p + offset``."""
        terms = {k: factor * c for k, c in self.terms.items()}
        zero = (0,) * self.n_vars
        terms[zero] = terms.get(zero, 0.0) + offset
        return Polynomial(self.n_vars, terms)

    def substitute_affine(self, shift: np.ndarray, gain: np.ndarray) -> Polynomial:
        """``p(shift + gain * v)`` as a polynomial in ``v`` (binomial expansion)."""
        if not self.terms:
            return Polynomial(self.n_vars, {})
        keys = list(self.terms)
        out = substitute_affine(np.array(keys, dtype=int), np.array([self.terms[k] for k in keys]), shift, gain)
        return Polynomial(self.n_vars, {k: c for k, c in out.items() if c != 0.0})

    @cached_property
    def _arrays(self) -> tuple[np.ndarray, np.ndarray]:
        keys = [k for k, c in self.terms.items() if c != 0.0]
        if not keys:
            return np.zeros((0, self.n_vars), dtype=int), np.zeros(0)
        return np.array(keys, dtype=int), np.array([self.terms[k] for k in keys])

    def __call__(self, U: np.ndarray) -> np.ndarray:
        U = np.atleast_2d(np.asarray(U, dtype=float))
        powers, coef = self._arrays
        return monomials(U, powers) @ coef

    def gradient(self, U: np.ndarray) -> np.ndarray:
        powers, coef = self._arrays
        return monomial_gradient(U, powers, coef)

    def quadratic_parts(self) -> tuple[float, np.ndarray, np.ndarray]:
        """``(c, g, H)`` with ``p(u) = c + g'u + u'Hu / 2``; only for degree <= 2."""
        if self.degree > 2:
            raise ValueError(f"degree {self.degree} polynomial has no quadratic form")
        d = self.n_vars
        c, g, H = 0.0, np.zeros(d), np.zeros((d, d))
        for key, coef in self.terms.items():
            nz = [i for i, p in enumerate(key) if p]
            if not nz:
                c += coef
            elif len(nz) == 1 and key[nz[0]] == 1:
                g[nz[0]] += coef
            elif len(nz) == 1:
                H[nz[0], nz[0]] += 2 * coef
            else:
                i, j = nz
                H[i, j] += coef
                H[j, i] += coef
        return c, g, H
