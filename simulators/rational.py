"""Real rational functions of the Laplace variable ``s``.

A :class:`Rational` holds numerator and denominator coefficient arrays, highest power
first (numpy's ``polyval`` convention).  It is the admittance algebra of strut networks:
parallel admittances add, series admittances combine as ``Y1 Y2 / (Y1 + Y2)``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

__all__ = ["Rational", "trim"]

#: Relative tolerance used to decide that two roots coincide (common factors) or that a
#: coefficient is zero.  Admittance coefficients of physical networks span many decades
#: (k ~ 1e5, b ~ 10), so comparisons are always relative to the polynomial's scale.
_RTOL = 1e-9


def trim(coefficients: np.ndarray) -> np.ndarray:
    """Drop leading coefficients that are zero relative to the largest one."""
    c = np.atleast_1d(np.asarray(coefficients, dtype=float))
    scale = np.max(np.abs(c)) if c.size else 0.0
    if scale == 0.0:
        return np.zeros(1)
    nonzero = np.flatnonzero(np.abs(c) > _RTOL * 1e-3 * scale)
    return c[nonzero[0]:]


def _close(a: complex, b: complex, scale: float) -> bool:
    """Roots that coincide to the precision ``np.roots`` gives repeated roots (~sqrt(eps))."""
    return abs(a - b) <= 1e-5 * max(abs(a), abs(b)) or max(abs(a), abs(b)) <= 1e-12 * scale


def _cancel_common_roots(num: np.ndarray, den: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Remove common factors of ``num`` and ``den`` (for a tidy representation).

    Exact factors of ``s`` go first.  Other roots are grouped into clusters (a repeated
    root comes back from ``np.roots`` split by ~sqrt(eps), its copies spread around the
    true root, whose mean they recover to rounding); the common multiplicity of matching
    clusters is divided out with ``polydiv``.  Only the display relies on this:
    :meth:`Rational.is_positive_real` is exact on uncancelled polynomials too.
    """
    while num.size > 1 and den.size > 1 and num[-1] == 0.0 and den[-1] == 0.0:
        num, den = num[:-1], den[:-1]
    if num.size < 2 or den.size < 2:
        return num, den
    den_roots, num_roots = np.roots(den), np.roots(num)
    scale = max([1.0] + [abs(r) for r in den_roots])
    den_clusters = _clusters(den_roots, scale)
    common: list[complex] = []
    for cluster in _clusters(num_roots, scale):
        z = complex(np.mean(cluster))
        for other in den_clusters:
            p = complex(np.mean(other))
            if _close(z, p, scale):
                common += [p] * min(len(cluster), len(other))
                break
    if not common:
        return num, den
    factor = np.real(np.poly(common))
    return _chop(np.polydiv(num, factor)[0]), _chop(np.polydiv(den, factor)[0])


def _verified_cancel(num: np.ndarray, den: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Cancel common factors, keeping the reduced form only if it is the same function.

    Checked at frequencies spanning the roots' scale; when roots are too close to tell a
    common factor from two distinct ones, the exact uncancelled form is kept.
    """
    n2, d2 = _cancel_common_roots(num, den)
    if n2.size == num.size and d2.size == den.size:
        return num, den
    roots = np.concatenate([np.roots(num), np.roots(den)]) if num.size > 1 else np.roots(den)
    magnitudes = np.abs(roots[np.abs(roots) > 0])
    lo = float(np.min(magnitudes)) if magnitudes.size else 1.0
    hi = float(np.max(magnitudes)) if magnitudes.size else 1.0
    # Probes in the right half-plane, clear of the imaginary-axis poles of lossless branches.
    s = np.geomspace(lo / 10, hi * 10, 31) * (0.3 + 1j)
    with np.errstate(all="ignore"):
        exact = np.polyval(num, s) / np.polyval(den, s)
        reduced = np.polyval(n2, s) / np.polyval(d2, s)
        error = np.abs(reduced - exact) / np.maximum(np.abs(exact), 1e-300)
    if np.all(np.isfinite(error)) and np.max(error) <= 1e-9:
        return n2, d2
    return num, den


def _chop(c: np.ndarray) -> np.ndarray:
    """Zero coefficients that are rounding noise of a division (below 1e-13 of the largest)."""
    c = np.asarray(c, dtype=float).copy()
    c[np.abs(c) <= 1e-13 * np.max(np.abs(c))] = 0.0
    return trim(c)


def _clusters(roots: np.ndarray, scale: float) -> list[list[complex]]:
    clusters: list[list[complex]] = []
    for r in roots:
        for c in clusters:
            if _close(r, c[0], scale):
                c.append(r)
                break
        else:
            clusters.append([r])
    return clusters


@dataclass(frozen=True)
class Rational:
    """``num(s) / den(s)`` with real coefficients, highest power first.

    Construct with :meth:`make`, which trims and cancels common factors.
    """

    num: np.ndarray
    den: np.ndarray

    @classmethod
    def make(cls, num, den, cancel: bool = True) -> Rational:
        """Build a rational function; ``cancel`` removes common factors."""
        n, d = trim(num), trim(den)
        if not np.any(d):
            raise ZeroDivisionError("rational function with a zero denominator")
        if not np.any(n):
            return cls(np.zeros(1), np.ones(1))
        if cancel:
            n, d = _verified_cancel(n, d)
        # Normalise so the denominator is monic: a unique representation for comparison.
        lead = d[0]
        return cls(n / lead, d / lead)

    @classmethod
    def constant(cls, value: float) -> Rational:
        return cls.make([value], [1.0])

    def is_zero(self) -> bool:
        return not np.any(self.num)

    @property
    def relative_degree(self) -> int:
        """``deg(den) - deg(num)``."""
        return (self.den.size - 1) - (self.num.size - 1)

    def add(self, other: Rational, cancel: bool = True) -> Rational:
        """Parallel connection: admittances add."""
        return Rational.make(
            np.polyadd(np.polymul(self.num, other.den), np.polymul(other.num, self.den)),
            np.polymul(self.den, other.den),
            cancel,
        )

    __add__ = add

    def series(self, other: Rational, cancel: bool = True) -> Rational:
        """Admittance of two admittances in series: ``Y1 Y2 / (Y1 + Y2)``.

        An open element (zero admittance) in series opens the whole branch.
        """
        if self.is_zero() or other.is_zero():
            return Rational.constant(0.0)
        return Rational.make(
            np.polymul(self.num, other.num),
            np.polyadd(np.polymul(self.num, other.den), np.polymul(other.num, self.den)),
            cancel,
        )

    def __call__(self, s):
        """Evaluate at complex frequency ``s`` (scalar or array)."""
        s = np.asarray(s, dtype=complex)
        return np.polyval(self.num, s) / np.polyval(self.den, s)

    def poles(self) -> np.ndarray:
        return np.roots(self.den) if self.den.size > 1 else np.zeros(0, dtype=complex)

    def zeros(self) -> np.ndarray:
        return np.roots(self.num) if self.num.size > 1 else np.zeros(0, dtype=complex)

    def is_positive_real(self) -> bool:
        """Whether the function is positive-real (the admittance of a passive network).

        Checks relative degree in {-1, 0, 1} with a positive leading ratio, no pole in the
        open right half-plane, poles on the imaginary axis simple with real positive
        residues, and ``Re Q(j w) >= 0`` for every real ``w`` (through the real roots of
        the even polynomial ``Re N(jw) D(-jw)``).  None of this needs common factors to
        be cancelled: a factor ``C`` multiplies ``N(jw) conj(D(jw))`` by ``|C(jw)|^2 >= 0``,
        and poles are counted net of the numerator's roots at the same place.
        """
        if self.is_zero():
            return True
        num, den = self.num, self.den
        if abs(self.relative_degree) > 1:
            return False
        if self.relative_degree != 0 and num[0] / den[0] <= 0:
            return False
        den_roots = self.poles()
        num_roots = self.zeros()
        scale = max([1.0] + [abs(r) for r in den_roots])
        for cluster in _clusters(den_roots, scale):
            p = complex(np.mean(cluster))
            order = len(cluster) - sum(1 for z in num_roots if _close(z, p, scale))
            if order <= 0:
                continue  # a common factor, not a pole of Q
            at_origin = abs(p) <= 1e-12 * scale
            on_axis = at_origin or abs(p.real) <= 1e-7 * abs(p)
            if not on_axis:
                if p.real > 0:
                    return False  # a pole in the right half-plane
                continue
            if order > 1:
                return False  # a repeated pole on the imaginary axis
            # Residue of a simple pole behind m common factors (L'Hopital on N/D).
            m = len(cluster) - 1
            p = 0j if at_origin else p
            n_m = np.polyval(np.polyder(num, m), p) / math.factorial(m) if m else np.polyval(num, p)
            d_m = np.polyval(np.polyder(den, m + 1), p) / math.factorial(m + 1)
            residue = n_m / d_m
            if residue.real <= 0 or abs(residue.imag) > 1e-6 * max(1.0, abs(residue)):
                return False
        return _nonnegative_real_part_on_axis(num, den)

    def to_string(self, variable: str = "s", digits: int = 6) -> str:
        """Human-readable ``(n_k s^k + ...) / (d_k s^k + ...)``."""

        def poly(c: np.ndarray) -> str:
            terms = []
            degree = c.size - 1
            for i, value in enumerate(c):
                power = degree - i
                if value == 0:
                    continue
                v = f"{value:.{digits}g}"
                if power == 0:
                    terms.append(v)
                elif power == 1:
                    terms.append(f"{v} {variable}")
                else:
                    terms.append(f"{v} {variable}^{power}")
            return " + ".join(terms).replace("+ -", "- ") or "0"

        if self.den.size == 1 and self.den[0] == 1.0:
            return poly(self.num)
        return f"({poly(self.num)}) / ({poly(self.den)})"


def _nonnegative_real_part_on_axis(num: np.ndarray, den: np.ndarray) -> bool:
    """``Re[N(jw) conj(D(jw))] >= 0`` for every real ``w`` (a polynomial in ``w``)."""

    def at_jw(c: np.ndarray) -> np.ndarray:
        # Coefficients in w of c(j w): multiply the coefficient of s^k by j^k.
        degree = c.size - 1
        return np.array([c[i] * (1j) ** (degree - i) for i in range(c.size)])

    n_jw = at_jw(num)
    d_jw = at_jw(den)
    d_conj = np.conj(d_jw)  # D(-jw) = conj(D(jw)) for real coefficients
    product = np.real(np.polymul(n_jw, d_conj))
    product = trim(product)
    scale = float(np.max(np.abs(product))) if product.size else 0.0
    if scale == 0.0:
        return True  # purely reactive (lossless) network: Re Q = 0
    roots = np.roots(product) if product.size > 1 else np.zeros(0)
    real_roots = np.sort(roots[np.abs(roots.imag) <= 1e-7 * np.maximum(1.0, np.abs(roots))].real)
    # Probe between and beyond the real roots; the sign is constant on each interval.
    probes = [0.0]
    if real_roots.size:
        probes += list(real_roots[:1] - 1.0 - abs(real_roots[0]))
        probes += list(0.5 * (real_roots[1:] + real_roots[:-1]))
        probes += list(real_roots[-1:] + 1.0 + abs(real_roots[-1]))
    probes += [1e-3, 1.0, 1e3, 1e6, -1.0, -1e3]
    w = np.asarray(probes)
    values = np.polyval(product, w)
    # Norm-wise tolerance: rounding in a coefficient is relative to the polynomial's largest
    # one, so compare with max|n| sum|w|^i * max|d| sum|w|^j.  A lossless network
    # (Re Q = 0 from rounded coefficients) passes; a negative element violates by O(1).
    def coefficient_scale(c: np.ndarray, x: np.ndarray) -> np.ndarray:
        return np.max(np.abs(c)) * np.polyval(np.ones(c.size), np.abs(x))

    magnitude = coefficient_scale(num, w) * coefficient_scale(den, w)
    return bool(np.all(values >= -1e-9 * magnitude))
