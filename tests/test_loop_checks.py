"""The fast paths of the loop checks (:mod:`jbeam.design.loop`), against references
written here in NumPy/SciPy:

* the whole-response voltage scan (``phase_peaks``, periods taken a block at a time,
  stopped by the Lyapunov gauge) against a plain period-by-period loop, and the gauge's
  tail bound against the outputs of a long NumPy run;
* the host discrete Lyapunov solve (Bartels-Stewart above 12 states) against a dense
  Kronecker solve.
"""


import numpy as np
import pytest

from jbeam.design.loop import _dlyap, _tail_gauge, phase_peaks


def _stable(n, rho, seed):
    """A random non-normal matrix with spectral radius ``rho``."""
    rng = np.random.default_rng(seed)
    A = rng.standard_normal((n, n))
    A = A / np.max(np.abs(np.linalg.eigvals(A))) * rho
    T = np.eye(n) + 0.5 * rng.standard_normal((n, n))        # non-normal similarity
    return T @ A @ np.linalg.inv(T)


def _peaks_reference(M, KC_blocks, starts, max_periods, tol=1e-9):
    """The period-by-period loop: peak |K_l C x_k| until every ||x_k|| < tol ||x_0||."""
    X = np.array(starts, dtype=float)
    KC = KC_blocks.reshape(-1, X.shape[1])
    m = KC_blocks.shape[1]
    n0 = np.linalg.norm(X, axis=1)
    peak = np.zeros((X.shape[0], m))
    for _ in range(max_periods):
        peak = np.maximum(peak, np.abs(X @ KC.T).reshape(X.shape[0], -1, m).max(axis=1))
        X = X @ M.T
        if np.all(np.linalg.norm(X, axis=1) < tol * n0):
            break
    return peak


@pytest.mark.parametrize("n, rho, block, max_periods", [
    (6, 0.95, 16, 200_000), (20, 0.99, 16, 200_000), (20, 0.999, 7, 1000),
    (5, 0.5, 16, 3), (8, 0.9, 1, 200_000)])
def test_phase_peaks_in_blocks_equal_the_period_by_period_scan(n, rho, block, max_periods):
    """phase_peaks taken ``block`` periods at a time (blocks of 1, 7 and 16, a cap of 3
    periods) against the period-by-period NumPy loop _peaks_reference, to 1e-11."""
    rng = np.random.default_rng(n)
    M = _stable(n, rho, seed=n)
    KC = rng.standard_normal((3, 2, n))                      # N = 3 blocks, m = 2
    starts = rng.standard_normal((5, n))
    ours = phase_peaks(M, KC, starts, block=block, max_periods=max_periods)
    ref = _peaks_reference(M, KC, starts, max_periods)
    np.testing.assert_allclose(ours, ref, rtol=1e-11, atol=0)


@pytest.mark.parametrize("n, rho, seed", [(6, 0.999, 1), (12, 0.9995, 2), (30, 0.995, 3)])
def test_phase_peaks_stopped_by_the_gauge_equal_the_long_scan(n, rho, seed):
    """Slowly decaying loops (the tol test alone scans ~10^4 - 10^5 periods): the peaks
    equal the period-by-period loop run until every ||x|| < 1e-9 ||x_0||."""
    rng = np.random.default_rng(seed)
    M = _stable(n, rho, seed=seed)
    KC = rng.standard_normal((4, 2, n))
    starts = rng.standard_normal((7, n))
    assert _tail_gauge(M, KC.reshape(-1, n)) is not None
    ours = phase_peaks(M, KC, starts)
    ref = _peaks_reference(M, KC, starts, 200_000)
    np.testing.assert_allclose(ours, ref, rtol=1e-12, atol=0)


@pytest.mark.parametrize("n, rho, seed, spread", [(6, 0.99, 4, 0), (20, 0.97, 5, 0),
                                                  (12, 0.98, 6, 5)])
def test_tail_gauge_bounds_every_later_output(n, rho, seed, spread):
    """|kc_r M^j x| <= g_r sqrt(x^T P x) for every j of a long NumPy run and random x,
    and x^T P x never increases - also for a loop whose states are scaled over
    ``2 spread`` decades (||M|| ~ 1e10: a large gain's loop, balanced inside)."""
    rng = np.random.default_rng(seed)
    d = np.logspace(-spread, spread, n)
    M = d[:, None] * _stable(n, rho, seed=seed) / d[None, :]
    KC = rng.standard_normal((5, n))
    P, g = _tail_gauge(M, KC)
    assert np.linalg.eigvalsh(P - M.T @ P @ M).min() > 0
    for x in rng.standard_normal((20, n)):
        e0 = np.sqrt(x @ P @ x)
        prev = e0
        for _ in range(3000):
            assert np.all(np.abs(KC @ x) <= g * e0 * (1 + 1e-12))
            x = M @ x
            e = np.sqrt(x @ P @ x)
            assert e <= prev * (1 + 1e-12)
            prev = e


def test_tail_gauge_refused_for_an_unstable_loop():
    """_tail_gauge gives no gauge (None) for a loop of spectral radius 1.01."""
    assert _tail_gauge(np.diag([1.01, 0.5]), np.ones((1, 2))) is None


def test_phase_peaks_of_a_divergent_loop_stay_finite():
    """For a divergent loop (an eigenvalue 1.5) phase_peaks stops before overflow: the
    peaks are finite and above 1e10."""
    M = np.diag([1.5, 0.3])
    KC = np.ones((1, 1, 2))
    peak = phase_peaks(M, KC, np.ones((1, 2)))
    assert np.all(np.isfinite(peak)) and peak.max() > 1e10


@pytest.mark.parametrize("n", [4, 12, 13, 30])
def test_host_dlyap_matches_a_dense_kronecker_solve(n):
    """Kronecker for n <= 12, Bartels-Stewart (scipy) above: both against a Kronecker
    solve written here, and the residual of P = M^T P M + W."""
    M = _stable(n, 0.97, seed=100 + n)
    rng = np.random.default_rng(n)
    L = rng.standard_normal((n, n))
    W = L @ L.T
    P = _dlyap(M, W)
    ref = np.linalg.solve(np.eye(n * n) - np.kron(M.T, M.T), W.reshape(-1)).reshape(n, n)
    np.testing.assert_allclose(P, 0.5 * (ref + ref.T), rtol=1e-8,
                               atol=1e-10 * np.abs(ref).max())
    assert np.abs(P - M.T @ P @ M - W).max() <= 1e-9 * np.abs(P).max()


def _held_numpy(M, KC_blocks, starts, periods):
    """(periods, phases, N, m) held voltages K_l C M^k x_s, in NumPy."""
    X, out = np.asarray(starts), []
    for _ in range(periods):
        out.append(np.einsum("lmn,sn->slm", KC_blocks, X))
        X = X @ M.T
    return np.stack(out)
