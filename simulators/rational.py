"""Real rational functions of the Laplace variable ``s``.

A :class:`Rational` holds numerator and denominator coefficient arrays, highest power
first (numpy's ``polyval`` convention).  It is the admittance algebra of strut networks:
parallel admittances add, series admittances combine as ``Y1 Y2 / (Y1 + Y2)``.
"""

from __future__ import annotations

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


def _cancel_common_roots(num: np.ndarray, den: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Remove common factors of ``num`` and ``den`` (numerically, by pairing roots)."""
    # Exact factors of s first: trailing zeros in both.
    while num.size > 1 and den.size > 1 and num[-1] == 0.0 and den[-1] == 0.0:
        num, den = num[:-1], den[:-1]
    if num.size < 2 or den.size < 2:
        return num, den
    num_roots = list(np.roots(num))
    den_roots = list(np.roots(den))
    kept_num: list[complex] = []
    for r in num_roots:
        match = None
        for i, q in enumerate(den_roots):
            if abs(r - q) <= 1e-6 * max(1.0, abs(r), abs(q)):
                match = i
                break
        if match is None:
            kept_num.append(r)
        else:
            den_roots.pop(match)
    if len(kept_num) == len(num_roots):
        return num, den
    new_num = num[0] * np.real_if_close(np.poly(kept_num)) if kept_num else num[:1].copy()
    new_den = den[0] * np.real_if_close(np.poly(den_roots)) if den_roots else den[:1].copy()
    return np.real(np.atleast_1d(new_num)), np.real(np.atleast_1d(new_den))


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
            n, d = _cancel_common_roots(n, d)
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

    def __add__(self, other: Rational) -> Rational:
        return Rational.make(
            np.polyadd(np.polymul(self.num, other.den), np.polymul(other.num, self.den)),
            np.polymul(self.den, other.den),
        )

    def series(self, other: Rational) -> Rational:
        """Admittance of two admittances in series: ``Y1 Y2 / (Y1 + Y2)``.

        An open element (zero admittance) in series opens the whole branch.
        """
        if self.is_zero() or other.is_zero():
            return Rational.constant(0.0)
        return Rational.make(
            np.polymul(self.num, other.num),
            np.polyadd(np.polymul(self.num, other.den), np.polymul(other.num, self.den)),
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

        Checks, for the reduced function: relative degree in {-1, 0, 1} with a positive
        leading ratio, no pole in the open right half-plane, poles on the imaginary axis
        simple with real positive residues, and ``Re Q(j w) >= 0`` for every real ``w``
        (exactly, through the real roots of the even polynomial ``Re N(jw) D(-jw)``).
        """
        if self.is_zero():
            return True
        num, den = self.num, self.den
        if abs(self.relative_degree) > 1:
            return False
        if self.relative_degree != 0 and num[0] / den[0] <= 0:
            return False
        poles = self.poles()
        scale = max(1.0, float(np.max(np.abs(poles)))) if poles.size else 1.0
        # On the imaginary axis is a relative notion (|Re p| small against |p|): a slow real
        # pole like -3e-4 beside -3e3 is stable, not marginal.  Only poles indistinguishable
        # from the origin use the absolute scale.
        at_origin = np.abs(poles) <= 1e-12 * scale
        on_axis_mask = at_origin | (np.abs(poles.real) <= 1e-7 * np.abs(poles))
        if np.any((poles.real > 0) & ~on_axis_mask):
            return False
        on_axis = poles[on_axis_mask]
        for p in on_axis:
            if np.sum(np.abs(on_axis - p) <= 1e-6 * scale) > 1:
                return False  # a repeated pole on the imaginary axis
            residue = np.polyval(num, p) / np.polyval(np.polyder(den), p)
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
    # Tolerance: the larger of the product's size |N(jw)| |D(jw)| (so a lossless network,
    # Re Q = 0 from rounded coefficients, passes) and the rounding scale of evaluating the
    # expanded polynomial (which matters where N(jw) vanishes).
    magnitude = np.maximum(
        np.abs(np.polyval(n_jw, w)) * np.abs(np.polyval(d_jw, w)),
        np.polyval(np.abs(product), np.abs(w)),
    )
    return bool(np.all(values >= -1e-9 * magnitude))
