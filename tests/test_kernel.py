"""The batched kernel's building blocks against brute force and SciPy."""

from __future__ import annotations

import numpy as np
import pytest
from scipy import linalg

from doeflow.simulators import kernel


def random_stable(n_designs, n, rng):
    """Random stable matrices with eigenvalues spread over decades (like a car)."""
    out = []
    for _ in range(n_designs):
        Q, _ = np.linalg.qr(rng.normal(size=(n, n)))
        eig = -np.exp(rng.uniform(-1, 3, n)) + 1j * 0
        T = rng.normal(size=(n, n)) + 3 * np.eye(n)
        A = T @ np.diag(eig.real) @ np.linalg.inv(T) + 0.5 * (Q - Q.T) * rng.uniform(1, 50)
        # Shift to make sure it is Hurwitz.
        shift = max(0.0, np.max(np.linalg.eigvals(A).real) + 0.5)
        out.append(A - shift * np.eye(n))
    return np.stack(out)


def test_expm_batch_matches_scipy():
    rng = np.random.default_rng(0)
    A = rng.normal(size=(50, 6, 6)) * rng.uniform(0.01, 20, (50, 1, 1))
    ours, reference = kernel.expm_batch(A), linalg.expm(A)
    # Norm-wise relative error, the accuracy measure of expm algorithms (entries of a
    # non-normal exponential carry the matrix's conditioning).
    error = np.linalg.norm(ours - reference, axis=(1, 2)) / np.linalg.norm(reference, axis=(1, 2))
    assert np.max(error) < 1e-11  # both are ~1e-12 methods; ours was 9e-15 from a 40-digit reference on the worst


def test_power_sums_match_brute_force():
    rng = np.random.default_rng(1)
    A = random_stable(4, 4, rng)
    Phi = kernel.expm_batch(A * 0.01)
    Q = rng.normal(size=(4, 4, 4))
    Q = Q @ np.swapaxes(Q, 1, 2)
    for length in (1, 2, 7, 64, 300):
        P_L, R, W = kernel._power_sums(Phi, length, Q)
        _, _, X = kernel._power_sums(Phi, length, Q, transpose=True)
        for i in range(4):
            powers = [np.linalg.matrix_power(Phi[i], j) for j in range(length)]
            np.testing.assert_allclose(P_L[i], np.linalg.matrix_power(Phi[i], length), rtol=1e-10, atol=1e-13)
            np.testing.assert_allclose(R[i], sum(powers), rtol=1e-10, atol=1e-12)
            np.testing.assert_allclose(W[i], sum(p @ Q[i] @ p.T for p in powers), rtol=1e-9, atol=1e-11)
            np.testing.assert_allclose(X[i], sum(p.T @ Q[i] @ p for p in powers), rtol=1e-9, atol=1e-11)


@pytest.mark.parametrize("use_modal", [True, False])
def test_tail_peaks_equal_dense_search(use_modal):
    rng = np.random.default_rng(2)
    A = random_stable(30, 5, rng) * 0.2  # slow, lightly damped decays
    dt = 0.01
    Phi, _, _ = kernel.discretize_foh(A, np.zeros((30, 5, 1)), dt)
    C = rng.normal(size=(30, 2, 5))
    d = rng.normal(size=(30, 5))
    y_end = rng.normal(size=(30, 2)) * 0.1
    start_peak = np.abs(rng.normal(size=(30, 2))) * 0.01
    tail = 2000
    got = kernel._tail_peaks(Phi, C, d, y_end, start_peak, tail, A if use_modal else None, dt)
    dense = y_end[:, None, :] + kernel._free_response(Phi, C, d, tail)
    expected = np.maximum(start_peak, np.max(np.abs(dense), axis=1))
    np.testing.assert_allclose(got, expected, rtol=1e-12)


def test_h2_norm_matches_scipy_lyapunov_and_flags_road_following_outputs():
    rng = np.random.default_rng(3)
    A = random_stable(5, 4, rng)
    B = rng.normal(size=(5, 4, 1))
    C = rng.normal(size=(5, 2, 4))
    # First output: zero static gain (D = C A^-1 B); second: D = 0 (generic static gain).
    D = np.zeros((5, 2, 1))
    D[:, 0] = (C[:, :1] @ np.linalg.solve(A, B))[:, 0]
    norms = kernel.h2_norms(A, B, C, D)
    for i in range(5):
        Bw = np.linalg.solve(A[i], B[i])
        P = linalg.solve_continuous_lyapunov(A[i], -Bw @ Bw.T)
        assert norms[i, 0] == pytest.approx(np.sqrt(C[i, 0] @ P @ C[i, 0]), rel=1e-9)
    assert np.all(np.isinf(norms[:, 1]))


def test_constant_road_leaves_the_car_at_rest():
    rng = np.random.default_rng(4)
    A = random_stable(3, 4, rng)
    B = rng.normal(size=(3, 4, 1))
    C = rng.normal(size=(3, 2, 4))
    D = np.zeros((3, 2, 1))
    u = np.full((101, 1), 0.3)
    response = kernel.simulate_batch(A, B, C, D, u, u, 0.01, np.array([True, True]), return_series=True)
    y_eq = (C @ -np.linalg.solve(A, B) @ np.array([0.3]))
    np.testing.assert_allclose(response.series, np.broadcast_to(y_eq[:, None, :], response.series.shape), rtol=1e-10)
    np.testing.assert_allclose(response.peaks, np.abs(y_eq), rtol=1e-10)


@pytest.mark.parametrize("n_states", [2, 4, 6, 9])
def test_batched_lyapunov_matches_scipy_per_system(n_states):
    # Both branches (Kronecker form for small systems, SciPy's batched solver above) against
    # SciPy's solver called one system at a time.
    from scipy import linalg

    from doeflow.simulators.kernel import _lyapunov

    rng = np.random.default_rng(n_states)
    A = rng.normal(size=(7, n_states, n_states)) - 3.0 * np.eye(n_states)
    B = rng.normal(size=(7, n_states, 2))
    Q = B @ np.swapaxes(B, 1, 2)
    P = _lyapunov(A, Q)
    for i in range(7):
        expected = linalg.solve_continuous_lyapunov(A[i], -Q[i])
        np.testing.assert_allclose(P[i], expected, rtol=1e-9, atol=1e-12 * np.abs(expected).max())


def test_a_long_moving_road_is_simulated_in_groups_of_designs_with_the_same_results(monkeypatch):
    # A random road moves over the whole window: its states for 10,000 samples x 2,048 designs
    # took 2.4 GB at once. Designs go in groups whose window fits the budget, each group
    # simulated as the whole batch would be.
    rng = np.random.default_rng(11)
    A = random_stable(7, 4, rng)
    B, C, D = rng.normal(size=(7, 4, 1)), rng.normal(size=(7, 2, 4)), rng.normal(size=(7, 2, 1))
    t = np.arange(401) * 0.01
    u = (0.01 * np.sin(2 * np.pi * 1.3 * t) + 0.004 * np.sin(2 * np.pi * 7.1 * t))[:, None]
    peaks = np.array([True, False])
    whole = kernel.simulate_batch(A, B, C, D, u, u, 0.01, peaks, return_series=True)
    windows = []
    real = kernel._forced_window
    monkeypatch.setattr(kernel, "_forced_window", lambda *a: windows.append(a[0].shape[0]) or real(*a))
    per_design = 8 * 402 * (3 * 4 + 2 * 2)
    monkeypatch.setattr(kernel, "_WINDOW_BYTES", 3 * per_design)
    grouped = kernel.simulate_batch(A, B, C, D, u, u, 0.01, peaks, return_series=True)
    assert windows == [3, 3, 1]
    np.testing.assert_allclose(grouped.sum_squares, whole.sum_squares, rtol=1e-13)
    np.testing.assert_allclose(grouped.series, whole.series, rtol=1e-13, atol=1e-16)
    np.testing.assert_array_equal(np.isnan(grouped.peaks), np.isnan(whole.peaks))
    np.testing.assert_allclose(grouped.peaks[:, 0], whole.peaks[:, 0], rtol=1e-13)
