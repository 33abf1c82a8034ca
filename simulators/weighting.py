"""ISO 2631-1 frequency weighting of whole-body vibration, for ride-comfort metrics.

ISO 2631-1:1997 rates vertical whole-body vibration by the RMS of the acceleration
filtered with the weighting ``Wk`` (or, where shocks dominate, by its vibration dose value
``(int a_w^4 dt)^(1/4)``).  ``Wk`` (Annex A) is the product of a band limit (a
second-order Butterworth high-pass at ``f1`` and low-pass at ``f2``), an
acceleration-velocity transition and an upward step,

    Hh(s) = s^2 / (s^2 + w1 s / Q1 + w1^2),          Hl(s) = w2^2 / (s^2 + w2 s / Q2 + w2^2),
    Ht(s) = (1 + s / w3) / (1 + s / (Q4 w4) + s^2 / w4^2),
    Hs(s) = (w5 / w6)^2 (1 + s / (Q5 w5) + s^2 / w5^2) / (1 + s / (Q6 w6) + s^2 / w6^2),

with ``w_i = 2 pi f_i``.  Its gain is about 0.5 below 2 Hz, 1.05 at 5-8 Hz (where the body
is most sensitive) and falls as 1/f above.  The filter is realised as four cascaded
second-order sections (eight states, strictly proper), each in controllable form, so the
0.4 Hz and 100 Hz corners do not meet in one badly scaled polynomial.

A weighted metric is the vehicle's output passed through the filter: the filter's states
join the model's (:func:`weighted_system`), and the same exact kernel gives the time RMS,
the dose and the H2 (random-road) index of the filtered signal.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

__all__ = ["Weighting", "WEIGHTINGS", "WK", "metrics_on_request", "weighted_system", "weighted_metrics",
           "weighted_series"]


@dataclass(frozen=True)
class Weighting:
    """An ISO 2631-1 weighting by its parameters (frequencies in Hz)."""

    name: str
    f1: float
    f2: float
    f3: float
    f4: float
    q4: float
    f5: float
    q5: float
    f6: float
    q6: float

    def gain(self, frequencies_hz) -> np.ndarray:
        """``|W(j 2 pi f)|`` from the standard's formulas (not from the realisation)."""
        return np.abs(self.response(frequencies_hz))

    def response(self, frequencies_hz) -> np.ndarray:
        """``W(j 2 pi f)``, complex, from the standard's formulas."""
        s = 2j * np.pi * np.asarray(frequencies_hz, dtype=float)
        w1, w2, w3, w4, w5, w6 = (2 * np.pi * f for f in (self.f1, self.f2, self.f3, self.f4, self.f5, self.f6))
        q = 1 / math.sqrt(2)
        high = s**2 / (s**2 + w1 * s / q + w1**2)
        low = w2**2 / (s**2 + w2 * s / q + w2**2)
        transition = (1 + s / w3) / (1 + s / (self.q4 * w4) + (s / w4) ** 2)
        step = (w5 / w6) ** 2 * (1 + s / (self.q5 * w5) + (s / w5) ** 2) / (1 + s / (self.q6 * w6) + (s / w6) ** 2)
        return high * low * transition * step

    def sections(self) -> list[tuple[float, float, float, float, float]]:
        """Second-order sections ``(b2, b1, b0, a1, a0)`` of ``(b2 s^2 + b1 s + b0) / (s^2 + a1 s + a0)``."""
        w1, w2, w3, w4, w5, w6 = (2 * np.pi * f for f in (self.f1, self.f2, self.f3, self.f4, self.f5, self.f6))
        q = 1 / math.sqrt(2)
        return [
            (1.0, 0.0, 0.0, w1 / q, w1**2),                                  # high-pass
            (0.0, 0.0, w2**2, w2 / q, w2**2),                                # low-pass
            (0.0, w4**2 / w3, w4**2, w4 / self.q4, w4**2),                   # a-v transition
            (1.0, w5 / self.q5, w5**2, w6 / self.q6, w6**2),                 # upward step
        ]

    def state_space(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """``(A, B, C, D)`` of the filter, shapes ``(8, 8), (8, 1), (1, 8), (1, 1)``."""
        A = np.zeros((0, 0))
        B = np.zeros((0, 1))
        C = np.zeros((1, 0))
        D = np.ones((1, 1))
        for b2, b1, b0, a1, a0 in self.sections():
            # Controllable form x1' = x2, x2' = -a0 x1 - a1 x2 + u, with its states scaled by
            # w0^2 and w0 (w0^2 = a0) so that a 100 Hz corner's entries stay near w0, not w0^2;
            # y = (b0 - a0 b2) x1 + (b1 - a1 b2) x2 + b2 u.  In series after the sections so far.
            w0 = math.sqrt(a0)
            As = np.array([[0.0, w0], [-w0, -a1]])
            Bs = np.array([[0.0], [w0]])
            Cs = np.array([[(b0 - a0 * b2) / a0, (b1 - a1 * b2) / w0]])
            Ds = np.array([[b2]])
            n = A.shape[0]
            A = np.block([[A, np.zeros((n, 2))], [Bs @ C, As]])
            B = np.vstack([B, Bs @ D])
            C = np.hstack([Ds @ C, Cs])
            D = Ds @ D
        return A, B, C, D


#: ISO 2631-1:1997 Table A.2: ``Wk``, vertical acceleration (z-axis), seated, standing or recumbent.
WK = Weighting("wk", f1=0.4, f2=100.0, f3=12.5, f4=12.5, q4=0.63, f5=2.37, q5=0.91, f6=3.35, q6=0.91)

#: Weightings by the suffix their metrics carry (``rms_zs_acc_wk``).
WEIGHTINGS = {"wk": WK}


def metrics_on_request(signal: str, weighting: str = "wk") -> dict[str, tuple[str, str, str]]:
    """A model's weighted metrics of ``signal``: ``{rms|vdv|h2}_<signal>_<weighting>`` -> (kind,
    signal, weighting), the table a vehicle model keeps as ``weighted_metrics``."""
    return {f"{kind}_{signal}_{weighting}": (kind, signal, weighting) for kind in ("rms", "vdv", "h2")}


def weighted_system(A: np.ndarray, B: np.ndarray, C: np.ndarray, D: np.ndarray,
                    weighting: Weighting) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """A batch of models with each output passed through ``weighting``.

    ``A, B, C, D`` have shapes ``(N, n, n), (N, n, m), (N, p, n), (N, p, m)``; the result
    has ``n + 8 p`` states, the ``p`` weighted outputs, and no feedthrough (the filter is
    strictly proper).  The filters start at rest, as the model does at its equilibrium.
    """
    Af, Bf, Cf, Df = weighting.state_space()
    N, n, m = B.shape
    p = C.shape[1]
    nf = Af.shape[0]
    size = n + nf * p
    A_out = np.zeros((N, size, size))
    B_out = np.zeros((N, size, m))
    C_out = np.zeros((N, p, size))
    A_out[:, :n, :n] = A
    B_out[:, :n] = B
    for i in range(p):
        rows = slice(n + nf * i, n + nf * (i + 1))
        A_out[:, rows, :n] = Bf @ C[:, i:i + 1, :]
        A_out[:, rows, rows] = Af
        B_out[:, rows] = Bf @ D[:, i:i + 1, :]
        C_out[:, i, :n] = Df[0, 0] * C[:, i]  # Df is 0 for every ISO weighting
        C_out[:, i, rows] = Cf[0]
    return A_out, B_out, C_out, Df[0, 0] * D


def weighted_series(ss, outputs, weighting: Weighting, u_plus: np.ndarray, u_minus: np.ndarray,
                    dt: float) -> np.ndarray:
    """Every sample of the ``outputs`` passed through ``weighting``: ``(N, n_samples, p)``."""
    from doeflow.simulators.kernel import simulate_batch

    C, D = ss.select(list(outputs))
    return simulate_batch(*weighted_system(ss.A, ss.B, C, D, weighting), u_plus, u_minus, dt, return_series=True).series


#: Samples x designs held at once for a vibration dose value (its fourth powers need the series).
_SERIES_BUDGET = 20_000_000


def weighted_metrics(ss, specs, u_plus: np.ndarray, u_minus: np.ndarray, dt: float,
                     h2_scale: float) -> dict[str, np.ndarray]:
    """Weighted metrics of a batch of one structure (a ``StateSpaceBatch``).

    ``specs`` maps each metric to ``(kind, output, weighting)``: ``rms`` is the time RMS of
    the weighted output under the road samples ``u_plus, u_minus`` (as the unweighted
    ``rms_`` metrics), ``vdv`` its vibration dose value ``(dt sum a_w^4)^(1/4)`` over the same
    samples, ``h2`` its random-road index (the H2 norm times ``h2_scale``, as the ``h2_``
    metrics).  One augmented model per weighting for the time metrics, one for the H2 ones.
    """
    from doeflow.simulators.kernel import h2_norms, simulate_batch

    out: dict[str, np.ndarray] = {}
    for name, weighting in WEIGHTINGS.items():
        mine = {metric: (kind, output) for metric, (kind, output, w) in specs.items() if w == name}
        timed = {metric: spec for metric, spec in mine.items() if spec[0] in ("rms", "vdv")}
        if timed:
            outputs = list(dict.fromkeys(output for _, output in timed.values()))
            C, D = ss.select(outputs)
            A, B, C, D = weighted_system(ss.A, ss.B, C, D, weighting)
            doses = any(kind == "vdv" for kind, _ in timed.values())
            # A dose needs every sample: designs in groups whose series fit the budget.
            step = max(1, _SERIES_BUDGET // (len(u_plus) * len(outputs))) if doses else len(A)
            rms, vdv = np.empty((len(A), len(outputs))), np.empty((len(A), len(outputs)))
            for lo in range(0, len(A), step):
                part = slice(lo, lo + step)
                response = simulate_batch(A[part], B[part], C[part], D[part], u_plus, u_minus, dt, return_series=doses)
                rms[part] = response.rms
                if doses:
                    vdv[part] = (dt * np.sum(response.series**4, axis=1)) ** 0.25
            for metric, (kind, output) in timed.items():
                out[metric] = (rms if kind == "rms" else vdv)[:, outputs.index(output)]
        h2 = {metric: output for metric, (kind, output) in mine.items() if kind == "h2"}
        if h2:
            C, D = ss.select(list(h2.values()))

            # The filter on y = C z~ (zero static gain: an acceleration), after the kernel's
            # change to equilibrium coordinates, where the road velocity is the input.
            def augment(A, Bw, C, weighting=weighting):
                return weighted_system(A, Bw, C, np.zeros(C.shape[:2] + Bw.shape[2:]), weighting)[:3]

            values = h2_norms(ss.A, ss.B, C, D, augment=augment) * h2_scale
            out.update({metric: values[:, i] for i, metric in enumerate(h2)})
    return out
