"""Batched exact simulation of linear models under one road: time metrics and H2 norms.

All designs of a batch share the road (the input samples); only the matrices differ.
For ``z' = A z + B u`` sampled every ``dt`` with the input linear between samples
(first-order hold), the exact recursion is::

    z[k+1] = Phi z[k] + G0 u+[k] + G1 u-[k+1]

with ``Phi, G0, G1`` from one block matrix exponential, the same construction
``scipy.signal.lsim`` uses, so results agree with it to rounding.

Three facts make a batch of thousands of designs cost about one simulation:

* before the road first moves the state sits at its static equilibrium (no work);
* while it moves (a bump lasts ~90 samples) the recursion runs, vectorised over designs;
* once the road is constant again the response is a free decay
  ``y[e+j] = y_eq + C Phi^j d``: its sums of squares are closed-form matrix power sums,
  evaluated by binary doubling in ``log2(n_samples)`` batched products, and its peaks are
  searched in chunks only until an exact bound on the remaining energy,
  ``|y| <= |y_eq| + sqrt(z' X z)`` with ``X = sum Phi'^i C' C Phi^i``, rules out a
  larger value.

Random roads that move over the whole window fall back to the plain vectorised recursion.
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass

import numpy as np
from scipy import linalg

__all__ = ["TimeGrid", "expm_batch", "discretize_foh", "simulate_batch", "BatchResponse", "h2_norms",
           "frequency_response", "poles"]

#: Samples per chunk in the free-decay peak search and series expansion.
_CHUNK = 32
#: Bytes the forced window of one call may hold (states, forcing, outputs): a random road
#: moves over the whole window, 10,000 samples x 2,048 designs took 2.4 GB in one piece.
_WINDOW_BYTES = 256 * 2**20


@dataclass(frozen=True)
class TimeGrid:
    """Uniform samples ``0, dt, ..., t_end``."""

    t_end: float
    dt: float

    @property
    def n_intervals(self) -> int:
        return int(round(self.t_end / self.dt))

    @property
    def times(self) -> np.ndarray:
        return np.arange(self.n_intervals + 1) * self.dt


_PADE13 = (
    64764752532480000.0, 32382376266240000.0, 7771770303897600.0, 1187353796428800.0,
    129060195264000.0, 10559470521600.0, 670442572800.0, 33522128640.0, 1323241920.0,
    40840800.0, 960960.0, 16380.0, 182.0, 1.0,
)
_THETA13 = 5.371920351148152


def expm_batch(A: np.ndarray) -> np.ndarray:
    """Matrix exponential of a stack ``(N, n, n)``: Pade 13 with scaling and squaring.

    Higham's (2005) algorithm, vectorised over the stack with one scaling for all (the
    largest any member needs).  ``scipy.linalg.expm`` runs the same method one matrix at a
    time in a Python loop, which dominates a batch of thousands of small matrices.
    """
    N, n, _ = A.shape
    norm = float(np.max(np.sum(np.abs(A), axis=1))) if A.size else 0.0
    squarings = max(0, int(np.ceil(np.log2(norm / _THETA13)))) if norm > _THETA13 else 0
    X = A / 2.0**squarings
    b = _PADE13
    eye = np.eye(n)
    X2 = X @ X
    X4 = X2 @ X2
    X6 = X4 @ X2
    U = X @ (X6 @ (b[13] * X6 + b[11] * X4 + b[9] * X2) + b[7] * X6 + b[5] * X4 + b[3] * X2 + b[1] * eye)
    V = X6 @ (b[12] * X6 + b[10] * X4 + b[8] * X2) + b[6] * X6 + b[4] * X4 + b[2] * X2 + b[0] * eye
    R = np.linalg.solve(V - U, V + U)
    for _ in range(squarings):
        R = R @ R
    return R


def discretize_foh(A: np.ndarray, B: np.ndarray, dt: float):
    """Exact first-order-hold discretisation of a batch ``(N, n, n)``, ``(N, n, m)``.

    Returns ``Phi, G0, G1`` with ``z[k+1] = Phi z[k] + G0 u[k] + G1 u[k+1]``: the block
    exponential ``expm([[A dt, B dt, 0], [0, 0, I], [0, 0, 0]])`` of ``scipy.signal.lsim``.
    """
    N, n, _ = A.shape
    m = B.shape[2]
    block = np.zeros((N, n + 2 * m, n + 2 * m))
    block[:, :n, :n] = A * dt
    block[:, :n, n:n + m] = B * dt
    block[:, n:n + m, n + m:] = np.eye(m)
    E = expm_batch(block)
    Phi = E[:, :n, :n]
    G1 = E[:, :n, n + m:]
    G0 = E[:, :n, n:n + m] - G1
    return Phi, G0, G1


def _power_sums(Phi: np.ndarray, length: int, Q: np.ndarray | None, transpose: bool = False):
    """``Phi^L``, ``R = sum_{i<L} Phi^i`` and ``W = sum_{i<L} Phi^i Q Phi'^i`` by doubling.

    ``Q`` may carry extra batch axes before its last two (one matrix per channel);
    ``transpose=True`` computes ``sum Phi'^i Q Phi^i`` instead.
    """
    N, n, _ = Phi.shape
    eye = np.broadcast_to(np.eye(n), (N, n, n))
    step = np.swapaxes(Phi, 1, 2) if transpose else Phi
    p_acc, r_acc = eye.copy(), np.zeros((N, n, n))
    w_acc = None if Q is None else np.zeros_like(Q)
    p_pow, r_pow, w_pow = step.copy(), eye.copy(), None if Q is None else Q.copy()
    extra = () if Q is None else (slice(None),) + (None,) * (Q.ndim - 3)

    def sandwich(P, W):
        Pb = P[extra] if Q is not None else P
        return Pb @ W @ np.swapaxes(Pb, -1, -2)

    remaining = int(length)
    while remaining:
        if remaining & 1:
            if Q is not None:
                w_acc = w_acc + sandwich(p_acc, w_pow)
            r_acc = r_acc + p_acc @ r_pow
            p_acc = p_acc @ p_pow
        remaining >>= 1
        if remaining:
            if Q is not None:
                w_pow = w_pow + sandwich(p_pow, w_pow)
            r_pow = r_pow + p_pow @ r_pow
            p_pow = p_pow @ p_pow
    if transpose:
        p_acc, r_acc = np.swapaxes(p_acc, 1, 2), np.swapaxes(r_acc, 1, 2)
    return p_acc, r_acc, w_acc


def _active_segments(u_plus: np.ndarray, u_minus: np.ndarray) -> tuple[int, int]:
    """First segment where the input departs from its initial value and one past the last
    where it differs from its final value; ``(0, 0)`` for a constant input."""
    start_value, end_value = u_plus[0], u_plus[-1]
    left, right = u_plus[:-1], u_minus[1:]
    off_start = np.any(left != start_value, axis=1) | np.any(right != start_value, axis=1)
    off_end = np.any(left != end_value, axis=1) | np.any(right != end_value, axis=1)
    if not off_start.any():
        return 0, 0
    first = int(np.argmax(off_start))
    last = int(len(off_end) - np.argmax(off_end[::-1]))
    return first, last


@dataclass(frozen=True)
class BatchResponse:
    """Sums of squares and peaks per design and channel, and optionally the samples."""

    sum_squares: np.ndarray  # (N, p)
    peaks: np.ndarray  # (N, p); NaN for channels whose peak was not requested
    n_samples: int
    series: np.ndarray | None = None  # (N, n_samples, p)

    @property
    def rms(self) -> np.ndarray:
        return np.sqrt(np.maximum(self.sum_squares, 0.0) / self.n_samples)


def simulate_batch(
    A: np.ndarray,
    B: np.ndarray,
    C: np.ndarray,
    D: np.ndarray,
    u_plus: np.ndarray,
    u_minus: np.ndarray,
    dt: float,
    peak_channels: np.ndarray | None = None,
    return_series: bool = False,
) -> BatchResponse:
    """Simulate every design of a batch from static equilibrium under one road.

    Parameters
    ----------
    A, B, C, D : ndarray
        ``(N, n, n)``, ``(N, n, m)``, ``(N, p, n)``, ``(N, p, m)``.
    u_plus, u_minus : ndarray, shape (n_samples, m)
        Right and left limits of the input at each sample.
    dt : float
    peak_channels : bool array (p,), optional
        Channels whose peak ``max |y|`` is wanted (the others cost nothing extra).
    return_series : bool
        Also return every sample of every channel (memory ``N * n_samples * p``).

    Returns
    -------
    BatchResponse
    """
    N, n, _ = A.shape
    p = C.shape[1]
    u_plus = np.asarray(u_plus, dtype=float).reshape(len(u_plus), -1)
    u_minus = np.asarray(u_minus, dtype=float).reshape(len(u_minus), -1)
    K = u_plus.shape[0] - 1
    peak_channels = np.zeros(p, dtype=bool) if peak_channels is None else np.asarray(peak_channels, bool)

    first, last = _active_segments(u_plus, u_minus)
    per_design = 8 * (last - first + 2) * (3 * n + 2 * p)  # the window's states (twice), forcing, outputs
    if N > 1 and N * per_design > _WINDOW_BYTES:  # in groups of designs, to bound the memory
        step = max(1, _WINDOW_BYTES // per_design)
        parts = [simulate_batch(A[i:i + step], B[i:i + step], C[i:i + step], D[i:i + step], u_plus, u_minus, dt,
                                peak_channels, return_series) for i in range(0, N, step)]
        series = np.concatenate([r.series for r in parts]) if return_series else None
        return BatchResponse(np.concatenate([r.sum_squares for r in parts]), np.concatenate([r.peaks for r in parts]),
                             parts[0].n_samples, series)
    Phi, G0, G1 = discretize_foh(A, B, dt)
    Zeq = -np.linalg.solve(A, B)  # (N, n, m): static equilibrium per unit road height
    u0, u_end = u_plus[0], u_plus[-1]

    # Pre-window: equilibrium for the initial road height.
    z = Zeq @ u0
    y_pre = np.einsum("npk,nk->np", C, z) + D @ u0

    # Active window: samples first..last, explicit recursion.
    Z = _forced_window(Phi, G0, G1, z, u_plus[first:last + 1], u_minus[first:last + 1])
    z = Z[:, -1]
    Y_win = Z @ np.swapaxes(C, 1, 2) + np.swapaxes(D @ u_plus[first:last + 1].T, 1, 2)

    # Tail: free decay towards the final equilibrium.
    tail = K - last
    z_eq_end = Zeq @ u_end
    d = z - z_eq_end
    y_end = np.einsum("npk,nk->np", C, z_eq_end) + D @ u_end
    sum_squares = first * y_pre**2 + np.sum(Y_win**2, axis=1)
    if tail:
        Phi_L, R, W = _power_sums(Phi, tail, d[:, :, None] * d[:, None, :])
        CPhi = C @ Phi
        linear = np.einsum("npk,nk->np", CPhi, np.einsum("nij,nj->ni", R, d))
        quadratic = np.einsum("npk,nkl,npl->np", CPhi, W, CPhi)
        sum_squares = sum_squares + tail * y_end**2 + 2 * y_end * linear + quadratic

    peaks = np.full((N, p), np.nan)
    if peak_channels.any():
        pc = np.flatnonzero(peak_channels)
        peak = np.max(np.abs(Y_win[:, :, pc]), axis=1)
        if first:
            peak = np.maximum(peak, np.abs(y_pre[:, pc]))
        if tail:
            peak = _tail_peaks(Phi, C[:, pc], d, y_end[:, pc], peak, tail, A, dt)
        peaks[:, pc] = peak

    series = None
    if return_series:
        series = np.empty((N, K + 1, p))
        series[:, :first] = y_pre[:, None, :]
        series[:, first:last + 1] = Y_win
        if tail:
            series[:, last + 1:] = y_end[:, None, :] + _free_response(Phi, C, d, tail)
    return BatchResponse(sum_squares=sum_squares, peaks=peaks, n_samples=K + 1, series=series)


def _modal_envelope(A, C, d, dt):
    """Coefficients and rates of ``|C Phi^j d| <= sum_i |r_i| exp(Re(lambda_i) dt j)``.

    Exact for a diagonalisable ``A``; designs whose eigenvectors are ill-conditioned get
    an infinite envelope (the caller then relies on the energy bound).
    """
    values, vectors = np.linalg.eig(A)
    ok = np.isfinite(values).all(axis=1)
    with np.errstate(all="ignore"):
        try:
            inverse = np.linalg.inv(vectors)
        except np.linalg.LinAlgError:  # some design is defective: fall back for all
            inverse = np.full(vectors.shape, np.nan, dtype=complex)
        coords = (inverse @ d[:, :, None].astype(complex))[:, :, 0]
        cond = np.linalg.norm(vectors, axis=(1, 2)) * np.linalg.norm(inverse, axis=(1, 2))
    ok &= np.isfinite(cond) & (cond < 1e8)
    weights = np.abs((C.astype(complex) @ vectors) * coords[:, None, :])  # (N, p, n)
    weights *= 1.0 + 1e-6 * np.maximum(cond, 1.0)[:, None, None]  # rounding of eig
    weights[~ok] = np.inf
    return weights, values.real * dt


def _tail_peaks(Phi, C, d, y_end, peak, tail, A=None, dt=None):
    """Largest ``|y_end + C Phi^j d|`` over ``j = 1..tail``, searched only while needed.

    After each chunk the search stops for a design once a bound on every later sample is
    below its running peak: the modal envelope (tight) where the eigenvectors are well
    conditioned, else the exact energy bound ``sqrt(z' X z)``.
    """
    N, n, _ = Phi.shape
    pp = C.shape[1]
    chunk = min(_CHUNK, tail)
    stack = _matrix_powers(Phi, chunk)  # Phi^s for s = 1..chunk
    Phi_chunk = stack[:, -1]
    powers = (C[:, None] @ stack).reshape(N, chunk * pp, n)  # C Phi^s, one matmul per chunk
    if A is not None:
        weights, rates = _modal_envelope(A, C, d, dt)
    else:
        weights, rates = np.full((N, pp, n), np.inf), np.zeros((N, n))
    needs_energy = ~np.isfinite(weights).all(axis=(1, 2))
    X = None
    if needs_energy.any():
        # X_c = sum_{i<tail} Phi'^i c'c Phi^i: any later |c Phi^i z| <= sqrt(z' X_c z).
        _, _, X = _power_sums(Phi, tail, C[:, :, :, None] * C[:, :, None, :], transpose=True)
    z = d.copy()
    peak = peak.copy()
    done = 0

    def bound(idx, state, steps_done):
        with np.errstate(over="ignore", invalid="ignore"):
            modal = np.sum(weights[idx] * np.exp(rates[idx, None, :] * steps_done), axis=2)
        modal = np.where(np.isfinite(modal), modal, np.inf)
        if X is not None:
            energy = np.sqrt(np.maximum(np.einsum("nk,npkl,nl->np", state, X[idx], state), 0.0))
            modal = np.minimum(modal, energy)
        return np.abs(y_end[idx]) + modal

    everyone = np.arange(N)
    active = np.any(bound(everyone, z, 0) > peak, axis=1)
    while done < tail and active.any():
        idx = np.flatnonzero(active)
        steps = min(chunk, tail - done)
        block = (powers[idx, : steps * pp] @ z[idx, :, None])[:, :, 0].reshape(len(idx), steps, pp)
        peak[idx] = np.maximum(peak[idx], np.max(np.abs(y_end[idx, None, :] + block), axis=1))
        done += steps
        if done >= tail:
            break
        z[idx] = (Phi_chunk[idx] @ z[idx, :, None])[:, :, 0]
        active[idx] = np.any(bound(idx, z[idx], done) > peak[idx], axis=1)
    return peak


def _forced_window(Phi, G0, G1, z0, u_plus, u_minus):
    """States ``z[0..W]`` of the recursion over a window where the input moves.

    The loop runs with the design axis last (contiguous), where one step for a thousand
    designs is a single vectorised multiply-add (~5x faster than stacked ``matmul``).

    Returns
    -------
    ndarray, shape (N, W + 1, n)
    """
    N, n, _ = Phi.shape
    window = u_plus.shape[0] - 1
    Z = np.empty((window + 1, n, N))
    Z[0] = z0.T
    if window:
        Phi_last = np.ascontiguousarray(np.moveaxis(Phi, 0, -1))  # (n, n, N)
        # Forcing G0 u+[j] + G1 u-[j+1] of every step: (W, n, N).
        forcing = np.einsum("nim,jm->jin", G0, u_plus[:-1]) + np.einsum("nim,jm->jin", G1, u_minus[1:])
        z = Z[0]
        for j in range(window):
            z = np.einsum("ijn,jn->in", Phi_last, z) + forcing[j]
            Z[j + 1] = z
    return np.ascontiguousarray(np.moveaxis(Z, 2, 0))


def _matrix_powers(Phi: np.ndarray, count: int) -> np.ndarray:
    """``Phi^1 .. Phi^count`` as ``(N, count, n, n)``, by doubling the stack."""
    stack = Phi[:, None].copy()
    while stack.shape[1] < count:
        top = stack[:, -1:]  # Phi^k
        stack = np.concatenate([stack, stack @ top], axis=1)
    return stack[:, :count]


def _free_response(Phi, C, d, length):
    """``C Phi^j d`` for ``j = 1..length``: shape ``(N, length, p)``."""
    N, n, _ = Phi.shape
    p = C.shape[1]
    chunk = min(_CHUNK, length)
    stack = _matrix_powers(Phi, chunk)  # Phi^s for s = 1..chunk
    # C Phi^s, one matmul per chunk: p outputs per step rather than all n states.
    outputs = (C[:, None] @ stack).reshape(N, chunk * p, n)
    last = stack[:, -1]
    out = np.empty((N, length, p))
    z = d.copy()
    for start in range(0, length, chunk):
        steps = min(chunk, length - start)
        out[:, start:start + steps] = (outputs[:, :steps * p] @ z[:, :, None]).reshape(N, steps, p)
        z = (last @ z[:, :, None])[:, :, 0]
    return out


#: Largest state count solved in Kronecker form; above it SciPy's batched Bartels-Stewart.
#: Measured (20,000 systems): n = 4 Kronecker 0.21 s vs SciPy 0.69 s; n = 6 1.16 s vs 0.79 s;
#: n = 10 (2,000 systems) 0.72 s vs 0.10 s.
KRONECKER_MAX_STATES = 4


def _lyapunov(A: np.ndarray, Q: np.ndarray) -> np.ndarray:
    """Batched solution of ``A P + P A' + Q = 0``.

    Small systems (the quarter car's 4 states) as one batched linear solve of the
    Kronecker form, which is fastest there; larger ones by SciPy's batched
    ``solve_continuous_lyapunov`` (Bartels-Stewart, batched since SciPy 1.16).
    """
    n = A.shape[-1]
    if n > KRONECKER_MAX_STATES:
        with warnings.catch_warnings():  # a singular equation is perturbed and warned of: the caller checks P
            warnings.filterwarnings("ignore", message=".*eigenvalue pair whose sum is very close",
                                    category=RuntimeWarning)
            P = linalg.solve_continuous_lyapunov(A, -Q)
        return 0.5 * (P + np.swapaxes(P, -1, -2))
    N = A.shape[0]
    eye = np.eye(n)
    L = np.einsum("nij,kl->nikjl", A, eye).reshape(N, n * n, n * n)
    L += np.einsum("ij,nkl->nikjl", eye, A).reshape(N, n * n, n * n)
    P = np.linalg.solve(L, -Q.reshape(N, n * n, 1)).reshape(N, n, n)
    return 0.5 * (P + np.swapaxes(P, 1, 2))


def _lyapunov_norms(A: np.ndarray, Bw: np.ndarray, C: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``sqrt(c P c')`` per output, with ``A P + P A' + Bw Bw' = 0``, and per design whether
    ``P`` solves it (to 1e-8 of its terms) and is a covariance (no variance below zero beyond
    rounding).  Near a singular equation SciPy's solver perturbs it instead of failing, and
    a Kronecker solve may not notice; either may return a huge ``P`` of no meaning."""
    Q = Bw @ np.swapaxes(Bw, 1, 2)
    P = _lyapunov(A, Q)
    AP = A @ P
    residual = np.abs(AP + np.swapaxes(AP, 1, 2) + Q).max(axis=(1, 2))
    scale = 2 * np.abs(AP).max(axis=(1, 2)) + np.abs(Q).max(axis=(1, 2))
    squared = np.einsum("npi,nij,npj->np", C, P, C)
    size = np.einsum("npi,nij,npj->np", np.abs(C), np.abs(P), np.abs(C))
    diagonal = np.diagonal(P, axis1=1, axis2=2)
    with np.errstate(invalid="ignore"):
        solved = (np.isfinite(residual) & (residual <= 1e-8 * scale) & np.all(squared >= -1e-9 * size, axis=1)
                  & np.all(diagonal >= -1e-9 * np.abs(P).max(axis=(1, 2))[:, None], axis=1))
    return np.sqrt(np.maximum(squared, 0.0)), solved


def h2_norms(A: np.ndarray, B: np.ndarray, C: np.ndarray, D: np.ndarray, augment=None) -> np.ndarray:
    """H2 norms of the transfer functions from road *velocity* to each output.

    With the states written relative to the static equilibrium for the current road
    height, ``z~ = z + A^-1 B u``, the road velocity ``w`` enters through ``A^-1 B`` and
    ``y = C z~ + G(0) u``.  The norm is ``sqrt(c P c')`` with ``A P + P A' + Bw Bw' = 0``;
    it is infinite for outputs with a non-zero static gain ``G(0)`` (e.g. a displacement,
    which follows the road).  Multiple inputs are taken as independent unit white noises.

    ``augment(A, Bw, C) -> (A, Bw, C)``, if given, extends the model in these coordinates
    before the norms are taken (a weighting filter on each output ``C z~``,
    :func:`doeflow.simulators.weighting.weighted_system`): augmenting ``A`` itself would
    leave ``G(0)`` to cancel in a worse-conditioned ``A^-1 B``.

    Returns
    -------
    ndarray, shape (N, p)
    """
    Bw = np.linalg.solve(A, B)
    static_gain = D - C @ Bw
    # Compare G(0) with the size of the terms it sums, so cancellation reads as zero.
    scale = np.abs(D).max(axis=2) + (np.abs(C) @ np.abs(Bw)).max(axis=2)
    unbounded = np.abs(static_gain).max(axis=2) > 1e-9 * np.maximum(scale, 1e-300)  # follows the road
    if augment is not None:
        # The filters' states make the Lyapunov equation of an undamped model look solved more
        # often: its modes are the model's, so they are looked at for every design.
        rates = np.linalg.eigvals(A).real.max(axis=1)
        unbounded |= (rates >= -1e-9 * np.maximum(np.abs(A).reshape(len(A), -1).max(axis=1), 1e-300))[:, None]
        A, Bw, C = augment(A, Bw, C)
    try:
        norms, solved = _lyapunov_norms(A, Bw, C)
    except np.linalg.LinAlgError:
        norms, solved = np.full(static_gain.shape[:2], np.nan), np.zeros(len(A), dtype=bool)
    if not solved.all():
        # A mode on the imaginary axis (an undamped strut, c = 0) never decays: its variance
        # under white noise, and so every norm, is unbounded, and the Lyapunov equation is
        # singular.  Only then are the poles looked at; any other failure is NaN.
        unsolved = np.flatnonzero(~solved)
        rates = np.linalg.eigvals(A[unsolved]).real.max(axis=1)
        undamped = rates >= -1e-9 * np.maximum(np.abs(A[unsolved]).reshape(len(unsolved), -1).max(axis=1), 1e-300)
        norms[unsolved[undamped]] = np.inf
        retry = unsolved[~undamped]
        if retry.size:
            again, ok = _lyapunov_norms(A[retry], Bw[retry], C[retry])
            norms[retry] = np.where(ok[:, None], again, np.nan)
    return np.where(unbounded, np.inf, norms)


def frequency_response(A, B, C, D, frequencies_hz: np.ndarray) -> np.ndarray:
    """``C (j w I - A)^-1 B + D`` on the given frequencies: shape ``(N, F, p, m)``."""
    N, n, _ = A.shape
    s = 2j * np.pi * np.asarray(frequencies_hz, dtype=float)
    lhs = s[None, :, None, None] * np.eye(n) - A[:, None]
    X = np.linalg.solve(lhs, np.broadcast_to(B[:, None], (N, s.size) + B.shape[1:]).astype(complex))
    return np.einsum("npk,nfkm->nfpm", C, X) + D[:, None]


def poles(A: np.ndarray) -> np.ndarray:
    """Eigenvalues of every ``A`` in the batch, sorted by real part then imaginary part."""
    values = np.linalg.eigvals(A)
    order = np.lexsort((values.imag, values.real), axis=-1)
    return np.take_along_axis(values, order, axis=-1)
