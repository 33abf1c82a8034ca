"""Multivariate polynomials as exponent -> coefficient maps (for exact certificates)."""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import cached_property
from itertools import product
from typing import Mapping

import numpy as np

__all__ = ["Polynomial"]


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
        out: dict[tuple[int, ...], float] = {}
        for key, c in self.terms.items():
            for q in product(*[range(p + 1) for p in key]):
                factor = c
                for p, qj, a, b in zip(key, q, shift, gain):
                    factor *= math.comb(p, qj) * a ** (p - qj) * b**qj
                if factor != 0.0:
                    out[q] = out.get(q, 0.0) + factor
        return Polynomial(self.n_vars, out)

    @cached_property
    def _arrays(self) -> tuple[np.ndarray, np.ndarray]:
        keys = [k for k, c in self.terms.items() if c != 0.0]
        if not keys:
            return np.zeros((0, self.n_vars), dtype=int), np.zeros(0)
        return np.array(keys, dtype=int), np.array([self.terms[k] for k in keys])

    def __call__(self, U: np.ndarray) -> np.ndarray:
        U = np.atleast_2d(np.asarray(U, dtype=float))
        powers, coef = self._arrays
        return np.prod(U[:, None, :] ** powers[None, :, :], axis=2) @ coef

    def gradient(self, U: np.ndarray) -> np.ndarray:
        U = np.atleast_2d(np.asarray(U, dtype=float))
        powers, coef = self._arrays
        grad = np.zeros_like(U)
        for j in range(self.n_vars):
            mask = powers[:, j] > 0
            if not mask.any():
                continue
            lowered = powers[mask].copy()
            lowered[:, j] -= 1
            grad[:, j] = np.prod(U[:, None, :] ** lowered[None, :, :], axis=2) @ (coef[mask] * powers[mask, j])
        return grad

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
