"""The sampled-data (phase-averaged) cost and the worst arrival phase, against references
written here in NumPy/SciPy (expm, solve_continuous_lyapunov, solve_discrete_lyapunov,
simulation of the multirate loop for many arrival times)."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import scipy.linalg as sl

from jbeam.config import config_from_dict, default_config, paper_config
from jbeam.control import arrival
from jbeam.design.loop import check_loop, covariance_sum, lyapunov_certificate
from jbeam.design.objective import calibrated_weights, gain_loss
from jbeam.model.statespace import build_state_space, full_order_state_space

TAU, N = 0.004, 4


@pytest.fixture(scope="module")
def model():
    # jbeam's defaults with an ideal impulse: the simulated references start from E r0
    cfg = config_from_dict({"disturbance": {"duration": 0.0}})
    ss = build_state_space(cfg)
    w = calibrated_weights(cfg)
    rng = np.random.default_rng(3)
    # a stabilising gain of realistic size: small random blocks in the scaled units
    from jbeam.design.gains import gain_scale
    c = np.asarray(gain_scale(ss, TAU, w))
    K = 0.3 * rng.standard_normal((N * 2, 2)) * c[None, :]
    return cfg, ss, w, K


def _aug(A, B, t):
    n, m = B.shape
    F = sl.expm(np.block([[A, B], [np.zeros((m, n + m))]]) * t)
    return F[:n, :n], F[:n, n:]


def _simulated_cost(ss, K, w, theta, periods=500):
    """Tip and effort energies of the loop when the tap lands theta before a sample:
    open loop until the sample, then the multirate loop (held inputs), integrated with
    an 8-node Gauss rule on every Delta from scipy expm."""
    A, B, C, Ct = (np.asarray(a) for a in (ss.A, ss.B, ss.C, ss.C_tip))
    n, m = B.shape
    x0 = np.asarray(ss.E)[:, 0] * w.r0
    xi, wq = np.polynomial.legendre.leggauss(8)
    D = TAU / N
    Jt = 0.0
    for x_, w_ in zip(xi, wq, strict=True):       # open loop over [0, theta]
        t = theta * (x_ + 1) / 2
        Jt += w_ * theta / 2 * (Ct @ sl.expm(A * t) @ x0)[0] ** 2
    x = sl.expm(A * theta) @ x0
    nodes = [_aug(A, B, D * (x_ + 1) / 2) for x_ in xi]
    PD, GD = _aug(A, B, D)
    Kl = K.reshape(N, m, -1)
    Ju = 0.0
    for _ in range(periods):
        y = C @ x
        for l in range(N):
            u = Kl[l] @ y
            Ju += (u @ u) * D
            Jt += sum(w_ * D / 2 * (Ct @ (P @ x + G @ u))[0] ** 2
                      for (P, G), w_ in zip(nodes, wq, strict=True))
            x = PD @ x + GD @ u
    return Jt, Ju


def test_modal_lyapunov_matches_scipy_on_reduced_and_full_models(model):
    """arrival.modal_lyapunov against scipy.linalg.solve_continuous_lyapunov on the reduced
    (6-state) model, and by the residual of A X + X A^T = R (and of the transposed
    equation), in the scaled state, on the reduced and the full-order default models."""
    _, ss, _, _ = model
    full = full_order_state_space(default_config())
    rng = np.random.default_rng(0)
    for s in (ss, full):
        A = np.asarray(s.A)
        R = rng.standard_normal(A.shape)
        R = R + R.T
        X = np.asarray(arrival.modal_lyapunov(s.omega, s.zeta, jnp.asarray(R)))
        Xt = np.asarray(arrival.modal_lyapunov(s.omega, s.zeta, jnp.asarray(R),
                                               transpose=True))
        if A.shape[0] <= 6:
            ref = sl.solve_continuous_lyapunov(A, R)
            assert np.abs(X - ref).max() <= 1e-10 * np.abs(ref).max()
        # the residual in the scaled state (omega g, gdot), where the equation is O(1)
        sc = np.concatenate([np.asarray(s.omega), np.ones(s.omega.shape[0])])
        res = (A @ X + X @ A.T - R)
        assert np.abs(sc[:, None] * res * sc[None, :]).max() <= 1e-9 * np.abs(
            sc[:, None] * R * sc[None, :]).max()
        res_t = (A.T @ Xt + Xt @ A - R) / sc[:, None] / sc[None, :]
        assert np.abs(res_t).max() <= 1e-9 * np.abs(R / sc[:, None] / sc[None, :]).max()


def test_half_sine_tap_state_matches_a_numerical_convolution(model):
    """arrival.tap_state of a 0.5 ms half-sine tap against a 64-node Gauss-Legendre
    convolution of scipy expm(A (T - s)) E f(s) written here; a zero duration gives
    E r0 exactly."""
    _, ss, _, _ = model
    A, E = np.asarray(ss.A), np.asarray(ss.E)[:, 0]
    T, r0 = 5e-4, 1e-4
    s, wq = np.polynomial.legendre.leggauss(64)
    s = T * (s + 1) / 2
    f = np.pi * r0 / (2 * T) * np.sin(np.pi * s / T)
    ref = sum(w_ * T / 2 * sl.expm(A * (T - si)) @ E * fi
              for si, fi, w_ in zip(s, f, wq, strict=True))
    got = np.asarray(arrival.tap_state(ss.omega, ss.zeta, ss.E, r0, T))
    assert np.abs(got - ref).max() <= 1e-9 * np.abs(ref).max()
    assert np.array_equal(np.asarray(arrival.tap_state(ss.omega, ss.zeta, ss.E, r0, 0.0)),
                          E * r0)


def test_phase_averaged_cost_is_the_mean_over_simulated_arrival_times(model):
    """J-bar of jbeam (closed form) against the average of 32 simulated arrival times
    (composite Gauss-Legendre in theta, 4 panels of 8: J(theta) is smooth on [0, tau]
    but holds mode 3's 2 omega_3 tau / 2 pi ~ 9 oscillations)."""
    _, ss, w, K = model
    _, aux = gain_loss(ss, K, TAU, N, w)
    x, wx = np.polynomial.legendre.leggauss(8)
    th = np.concatenate([TAU / 4 * (k + (x + 1) / 2) for k in range(4)])
    wt = np.tile(wx / 8, 4)                                   # weights of the mean
    sims = np.array([_simulated_cost(ss, K, w, t) for t in th])
    mean = (wt[:, None] * sims).sum(0)
    assert float(aux["J_tip"]) == pytest.approx(mean[0], rel=2e-6)
    assert float(aux["J_u"]) == pytest.approx(mean[1], rel=2e-6)
    # and the synchronised cost is the theta = 0 simulation
    _, aux0 = gain_loss(ss, K, TAU, N, dataclasses.replace(w, timing="sample"))
    J0 = _simulated_cost(ss, K, w, 0.0)
    assert float(aux0["J_tip"]) == pytest.approx(J0[0], rel=2e-6)


def test_open_loop_cost_is_one_for_any_timing(model):
    """With a zero gain the quadratic cost is 1 (rel 1e-7) for timing "any" and "sample":
    calibrated_weights normalise by the open-loop tip energy, which the arrival time
    does not change."""
    _, ss, w, K = model
    for timing in ("any", "sample"):
        _, aux = gain_loss(ss, 0 * K, TAU, N, dataclasses.replace(w, timing=timing))
        assert float(aux["quadratic"]) == pytest.approx(1.0, rel=1e-7)


def test_worst_phase_voltage_includes_the_tap_just_before_a_sample(model):
    """check_loop's peak voltage over 64 arrival phases against a NumPy loop written here
    (open loop for each phase j tau / 64 from scipy expm, then 400 periods of the held
    multirate loop); the worst phase lies in [0, tau)."""
    _, ss, w, K = model
    chk = check_loop(ss, TAU, N, K, w, phases=64)
    # brute force: the held voltages from every phase, iterated by the NumPy loop
    A, B, C = (np.asarray(a) for a in (ss.A, ss.B, ss.C))
    PD, GD = _aug(A, B, TAU / N)
    x0 = np.asarray(ss.E)[:, 0] * w.r0
    Kl = K.reshape(N, 2, 2)
    peak = 0.0
    for j in range(64):
        x = sl.expm(A * j * TAU / 64) @ x0
        for _ in range(400):
            y = C @ x
            for l in range(N):
                u = Kl[l] @ y
                peak = max(peak, np.abs(u).max())
                x = PD @ x + GD @ u
    assert max(chk.peak_voltage) == pytest.approx(peak, rel=1e-9)
    assert 0.0 <= chk.worst_phase < TAU


def test_certificate_bounds_the_scipy_lyapunov_value(model):
    """check_loop's quadratic bound lies within 1e-4 above its cost; on a 3x3 loop
    lyapunov_certificate's exact value and covariance_sum against
    scipy.linalg.solve_discrete_lyapunov, its bound within 1e-5 above; none for an
    unstable M."""
    _, ss, w, K = model
    chk = check_loop(ss, TAU, N, K, w)
    assert chk.quadratic_bound is not None
    assert chk.quadratic <= chk.quadratic_bound <= chk.quadratic * (1 + 1e-4)
    # the exact value by scipy's discrete Lyapunov solver on the same loop
    rng = np.random.default_rng(1)
    M = np.diag([0.9, -0.5, 0.3]) + 0.05 * rng.standard_normal((3, 3))
    W = np.eye(3)
    X = np.outer([1.0, 2.0, -1.0], [1.0, 2.0, -1.0]) + 0.1 * np.eye(3)
    P = sl.solve_discrete_lyapunov(M.T, W)
    bound, exact, _ = lyapunov_certificate(M, W, X, pre=0.5)
    assert exact == pytest.approx(0.5 + np.trace(P @ X), rel=1e-12)
    assert exact <= bound <= exact * (1 + 1e-5)
    assert np.allclose(covariance_sum(M, X), sl.solve_discrete_lyapunov(M, X), rtol=1e-12)
    assert lyapunov_certificate(np.diag([1.01, 0.5]), np.eye(2), np.ones(2))[0] is None


def test_gradient_of_the_phase_averaged_cost_matches_finite_differences(model):
    """d loss / d K (scaled) and d loss / d tau of the phase-averaged cost.

    The stability barrier is off: its smooth spectral radius ||M^(2^14)||_F^(2^-14) is
    smooth but, with two closed-loop eigenvalues of nearly equal modulus, oscillates in
    tau on a 1e-8 s scale (the phase of their ratio turns 2^14 times faster), so a central
    difference of that step measures the wiggle, not the slope (here 0.9 % off; AD agrees
    with a 1e-9 s step). The cost terms, which this test is about, are smooth."""
    from jbeam.control.discretise import modal_sampled_systems
    from jbeam.design.objective import closed_loop_loss

    _, ss, w, K = model
    w = dataclasses.replace(w, voltage_weight=0.0, rho_weight=0.0)
    scale = jnp.asarray(np.abs(K).max())
    r = ss.omega.shape[0]

    def f(kt, tau_ms):
        sy = modal_sampled_systems(ss.omega, ss.zeta, ss.B[r:], tau_ms * 1e-3, N)
        return closed_loop_loss(ss, sy, kt * scale, w)[0]

    # one compilation serves the value, both gradients and every difference
    vg = jax.jit(jax.value_and_grad(f, argnums=(0, 1)))
    at = lambda kt, t: float(vg(kt, jnp.asarray(t, jnp.float64))[0])
    kt0, t0 = jnp.asarray(K) / scale, TAU * 1e3
    _, (g_k, g_t) = vg(kt0, jnp.asarray(t0, jnp.float64))
    rng = np.random.default_rng(3)
    for _ in range(3):                      # d/dK along random directions (scaled gain)
        d = jnp.asarray(rng.standard_normal(kt0.shape))
        h = 1e-6
        fd = (at(kt0 + h * d, t0) - at(kt0 - h * d, t0)) / (2 * h)
        np.testing.assert_allclose(float(jnp.sum(g_k * d)), fd, rtol=1e-5, atol=1e-6)
    h = 1e-5                                # d/dtau [1/ms]
    fd = (at(kt0, t0 + h) - at(kt0, t0 - h)) / (2 * h)
    assert abs(fd) > 1e-3
    np.testing.assert_allclose(float(g_t), fd, rtol=1e-5, atol=1e-6)


def test_paper_config_keeps_the_papers_synchronised_setting():
    """paper_config() keeps the paper's settings (tap at a sample, current amplifier, LMI
    gain) while default_config() has any arrival time, a charge amplifier, a 0.5 ms tap
    and the optimal gain (against the values written here); x64 is on."""
    assert paper_config().disturbance_timing == "sample"
    assert paper_config().sensor_amplifier == "current"
    assert default_config().disturbance_timing == "any"
    assert default_config().sensor_amplifier == "charge"
    assert default_config().disturbance_duration == 5e-4
    assert default_config().control.gain == "optimal" and paper_config().control.gain == "lmi"
    assert calibrated_weights(default_config()).timing == "any"
    assert jax.config.jax_enable_x64
