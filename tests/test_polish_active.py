"""The fast paths of certification and of the exact-limit polish, against references
written here in NumPy/SciPy:

* the whole-response voltage scan (``phase_peaks``, periods taken a block at a time,
  stopped by the Lyapunov gauge) against a plain period-by-period loop, and the gauge's
  tail bound against the outputs of a long NumPy run;
* the host discrete Lyapunov solve (Bartels-Stewart above 12 states) against a dense
  Kronecker solve;
* the polish's active-row constraint values and Jacobian (only the arrival phases that
  hold an active row, in chunks) against held voltages computed here in NumPy and their
  central finite differences.
"""

import dataclasses

import jax.numpy as jnp
import numpy as np
import pytest

from jbeam.config import default_config
from jbeam.control.arrival import PHASES_CERTIFY
from jbeam.control.discretise import modal_sampled_systems
from jbeam.design import gains
from jbeam.design.certify import _dlyap, _tail_gauge, phase_peaks
from jbeam.design.objective import calibrated_weights, tap_starts
from jbeam.model.statespace import build_state_space, full_order_state_space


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
    assert _tail_gauge(np.diag([1.01, 0.5]), np.ones((1, 2))) is None


def test_phase_peaks_of_a_divergent_loop_stay_finite():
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


def test_active_rows_values_and_jacobian_against_numpy():
    """Active rows on the design model and the full-order model (random rows over every
    axis, phases in several chunks): values equal NumPy's held voltages, the Jacobian
    its central differences."""
    cfg = default_config()
    ss = build_state_space(cfg)
    full = full_order_state_space(cfg)
    w = calibrated_weights(cfg)
    tau, N, n_max, periods = 0.004, 3, 5, 6
    m, p = ss.B.shape[1], ss.C.shape[0]
    wc = dataclasses.replace(w, phases=PHASES_CERTIFY)
    models = []
    for s_ in (ss, full):
        r = s_.omega.shape[0]
        sy = modal_sampled_systems(s_.omega, s_.zeta, s_.B[r:], jnp.asarray(tau),
                                   jnp.asarray(N), n_max=n_max)
        models.append((s_, sy, tap_starts(s_, sy.tau, wc)))
    c = np.asarray(gains.gain_scale(ss, tau, w))
    rng = np.random.default_rng(7)
    z = 0.3 * rng.standard_normal(N * m * p)
    shape = (2, periods, PHASES_CERTIFY, N, m)
    active = np.unique(rng.integers(0, np.prod(shape), 400))
    rows = gains._ActiveRows(active, shape, models)
    cj = jnp.asarray(c)

    def reference(zz):
        K = zz.reshape(N * m, p) * c[None, :]
        out = []
        for s_, _, x_ in models:
            r = s_.omega.shape[0]
            y0 = modal_sampled_systems(s_.omega, s_.zeta, s_.B[r:], tau, N)
            Cm = np.asarray(s_.C)
            M = np.asarray(y0.Phi_tau) + np.asarray(y0.Gamma_N) @ K @ Cm
            out.append(_held_numpy(M, K.reshape(N, m, p) @ Cm, np.asarray(x_), periods))
        return np.stack(out).ravel()[active]

    u = rows.values(z, cj, N, n_max, periods)
    ref = reference(z)
    np.testing.assert_allclose(u, ref, rtol=1e-9, atol=1e-9 * np.abs(ref).max())
    J = rows.jacobian(z, cj, N, n_max, periods)
    h = 1e-6
    J_fd = np.stack([(reference(z + h * e) - reference(z - h * e)) / (2 * h)
                     for e in np.eye(z.size)], axis=1)
    np.testing.assert_allclose(J, J_fd, rtol=1e-5, atol=1e-6 * np.abs(J_fd).max())


def test_near_limit_keys_and_the_phase_screen():
    """Keys 2 row + (u < 0) of |u| >= level; the screen keeps, per side of the limit,
    the phases at or next to a local maximum over the phase axis - checked against a
    loop over every row written here."""
    rng = np.random.default_rng(11)
    shape = (2, 3, 40, 2, 2)
    th = np.linspace(0, 1, shape[2])[None, None, :, None, None]
    u = (np.sin(2 * np.pi * (3 * th + rng.random((2, 3, 1, 2, 2))))
         * (1 + 0.1 * rng.standard_normal(shape)))
    level = 0.6
    flat = u.ravel()
    every = np.flatnonzero(np.abs(flat) >= level)
    np.testing.assert_array_equal(gains._near_limit(u, level),
                                  2 * every + (flat[every] < 0))
    ref = []
    for idx in every:
        i, k, s, l, a = np.unravel_index(idx, shape)
        sg = np.sign(u[i, k, s, l, a])
        side = lambda j: (sg * u[i, k, j, l, a] if 0 <= j < shape[2]
                          and np.sign(u[i, k, j, l, a]) == sg else -np.inf)
        is_peak = lambda j: side(j) > -np.inf and side(j) >= side(j - 1) and side(j) >= side(j + 1)
        if is_peak(s) or is_peak(s - 1) or is_peak(s + 1):
            ref.append(2 * idx + int(sg < 0))
    got = gains._near_limit(u, level, screen=True)
    np.testing.assert_array_equal(got, np.asarray(ref))
    assert 0 < got.size < every.size


@pytest.fixture(scope="module")
def tau_N_systems(default_plant):
    """The default beam at tau = 4 ms, N = 2: (ss, weights, tau, N, sampled systems, the
    gain scale)."""
    _, ss, w = default_plant
    tau, N = 0.004, 2
    r = ss.omega.shape[0]
    sy = modal_sampled_systems(ss.omega, ss.zeta, ss.B[r:], tau, N)
    return ss, w, tau, N, sy, np.asarray(gains.gain_scale(ss, tau, w))


def test_polish_returns_an_unstable_start_unpolished(tau_N_systems):
    """A start the loop is unstable with (rho checked here with NumPy's eigenvalues) is
    returned as it is, flagged not polished."""
    ss, w, tau, N, sy, c = tau_N_systems
    K = 50.0 * np.ones((N * 2, 2)) * c[None, :]
    M = np.asarray(sy.Phi_tau) + np.asarray(sy.Gamma_N) @ K @ np.asarray(ss.C)
    assert np.max(np.abs(np.linalg.eigvals(M))) > 1
    K_out, info = gains.polish_gain(ss, tau, N, w, K)
    assert info["polished"] is False and "unstable" in info["polish"]
    np.testing.assert_array_equal(K_out, K)


def test_preconditioner_whitens_the_hessian_of_a_quadratic():
    """T^T A T = I for f = x^T A x / 2 + b^T x (A SPD, condition 1e8, written here; the
    forward differences' round-off, ~1e-7 of the largest eigenvalue, is 1e-4 of the
    smallest), and an indefinite A is whitened by |eigenvalues|."""
    rng = np.random.default_rng(3)
    Q, _ = np.linalg.qr(rng.standard_normal((12, 12)))
    lam = np.logspace(-4, 4, 12)
    A = (Q * lam) @ Q.T
    b = rng.standard_normal(12)
    f = lambda x: (0.5 * x @ A @ x + b @ x, A @ x + b)
    T = gains._preconditioner(f, rng.standard_normal(12))
    np.testing.assert_allclose(T.T @ A @ T, np.eye(12), atol=1e-4)
    A2 = (Q * (lam * np.where(np.arange(12) % 2, -1.0, 1.0))) @ Q.T
    T2 = gains._preconditioner(lambda x: (0.5 * x @ A2 @ x, A2 @ x), np.zeros(12))
    np.testing.assert_allclose(T2.T @ ((Q * lam) @ Q.T) @ T2, np.eye(12), atol=1e-4)


def test_polish_time_cap_met_inside_slsqp_stops_it_and_gives_up(tau_N_systems, monkeypatch):
    """The wall-clock cap reached during SLSQP (a clock faked to jump by 10^4 s once
    SLSQP has started; the cap 60 s): the iteration callback stops SLSQP after its first
    iteration, the polish gives up in round 1 with the time cap's reason, once, and
    returns a gain that is stable and within the limit at the first sample's held
    voltages (NumPy eigenvalues and X0 C^T K^T here) or the start scaled to the limit."""
    import time as time_module

    import scipy.optimize

    ss, w, tau, N, sy, c = tau_N_systems
    Kt = np.array([[-1.64, 7.719], [14.212, 2.441], [-0.539, -0.74], [-6.312, -3.15]])
    K = Kt * c[None, :]             # stable, ~17 x over the limit (test_screens._far_start)
    Phi, Gam, C = (np.asarray(a) for a in (sy.Phi_tau, sy.Gamma_N, ss.C))
    X0 = np.asarray(tap_starts(ss, tau, w))
    assert np.abs(X0 @ C.T @ K.T).max() > gains.POLISH_PRECONDITION_MAX * w.voltage_limit
    real_clock, real_minimize = time_module.perf_counter, scipy.optimize.minimize
    inside = {"slsqp": False, "iterations": 0}

    def clock():
        return real_clock() + (1e4 if inside["slsqp"] else 0.0)

    def minimize(*args, callback=None, **kw):
        def counted(y):
            inside["iterations"] += 1
            return callback(y)
        inside["slsqp"] = True
        try:
            return real_minimize(*args, callback=counted, **kw)
        finally:
            inside["slsqp"] = False

    monkeypatch.setattr(time_module, "perf_counter", clock)
    monkeypatch.setattr(scipy.optimize, "minimize", minimize)
    K_out, info = gains.polish_gain(ss, tau, N, w, K, max_far_seconds=60.0)
    assert inside["iterations"] == 1                  # stopped by its first callback
    assert info["polish_gave_up"] is True and info["polish"].count("gave up") == 1
    assert "gave up in round 1" in info["polish"]
    assert "(the budget for a start this far over the limit)" in info["polish"]
    assert info["polish_slsqp_iterations"] <= 1
    M = Phi + Gam @ K_out @ C
    assert np.max(np.abs(np.linalg.eigvals(M))) < 1
    assert np.abs(X0 @ C.T @ K_out.T).max() <= w.voltage_limit * (1 + 1e-9)

