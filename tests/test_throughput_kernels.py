"""Batched kernels of issue 18 against SciPy: the doubling discrete Lyapunov solve and
the closed-form per-pair continuous Lyapunov solve of the modal model (written as
elementwise algebra, no LAPACK call), in a vmapped batch.

References: ``scipy.linalg.solve_discrete_lyapunov`` and ``solve_continuous_lyapunov``
called here per matrix. The design loss with its K-independent terms precomputed once per
design (``loss_precompute``, what the gain solver's L-BFGS uses) against the loss as it
was written before (every term recomputed per gain) and against finite differences.
"""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import scipy.linalg as sl

from jbeam.control.arrival import discrete_lyapunov_doubling, modal_lyapunov


def _stable_loops(batch, n, seed, rho_hi=0.999):
    rng = np.random.default_rng(seed)
    M = rng.standard_normal((batch, n, n))
    rho = np.max(np.abs(np.linalg.eigvals(M)), axis=1)
    M *= (rng.uniform(0.5, rho_hi, batch) / rho)[:, None, None]
    G = rng.standard_normal((batch, 2, n, n))
    return M, G @ np.swapaxes(G, -1, -2)


def test_small_kernels_match_numpy_in_a_batch():
    """jbeam.linalg's batch kernels (broadcast matmul, fori_loop Cholesky and triangular
    inverse) vmapped over 16 random SPD 8 x 8 matrices. Reference: numpy.linalg per
    matrix; the Cholesky's gradient against central differences."""
    from jax.test_util import check_grads

    from jbeam.linalg import small_cholesky, small_lower_inverse, small_matmul

    rng = np.random.default_rng(5)
    X = rng.standard_normal((16, 8, 8))
    S = X @ np.swapaxes(X, -1, -2) + 8 * np.eye(8)
    Y = rng.standard_normal((16, 8, 3))
    L = np.asarray(jax.jit(jax.vmap(small_cholesky))(S))
    Li = np.asarray(jax.jit(jax.vmap(small_lower_inverse))(L))
    XY = np.asarray(jax.jit(jax.vmap(small_matmul))(X, Y))
    for i in range(16):
        np.testing.assert_allclose(L[i], np.linalg.cholesky(S[i]), rtol=1e-12, atol=1e-13)
        np.testing.assert_allclose(Li[i], np.linalg.inv(L[i]), rtol=1e-12, atol=1e-13)
        np.testing.assert_allclose(XY[i], X[i] @ Y[i], rtol=1e-12, atol=1e-13)
    check_grads(lambda s: small_cholesky(0.5 * (s + s.T)), (jnp.asarray(S[0]),), order=1,
                modes=("rev",), eps=1e-6)


@pytest.mark.parametrize("n", [1, 2, 6])
def test_symmetric_lyapunov_solve_matches_scipy_in_a_batch(n):
    """``lyapunov_sum`` (the solve on the n (n + 1) / 2 unknowns of the symmetric P) for
    64 random stable loops (rho up to 0.999, a stack of two PSD right-hand sides, and
    one (n, n) W) equals SciPy per matrix; its gradient in M and W equals central
    differences."""
    from jax.test_util import check_grads

    from jbeam.design.objective import lyapunov_sum

    M, W = _stable_loops(64, n, 1)
    P = np.asarray(jax.jit(jax.vmap(lyapunov_sum))(M, W))
    one = np.asarray(jax.jit(lyapunov_sum)(M[3], W[3, 0]))
    np.testing.assert_allclose(one, P[3, 0], rtol=1e-12, atol=0)
    for i in range(64):
        for k in range(2):
            ref = sl.solve_discrete_lyapunov(M[i].T, W[i, k])
            np.testing.assert_allclose(P[i, k], ref, rtol=1e-9, atol=1e-9 * np.abs(ref).max())
    check_grads(lambda m, w: lyapunov_sum(m, 0.5 * (w + jnp.swapaxes(w, -1, -2))),
                (jnp.asarray(M[5] * 0.9), jnp.asarray(W[5])), order=1, modes=("rev",),
                eps=1e-6)


def test_doubling_lyapunov_matches_scipy_in_a_batch():
    """P = M^T P M + W for 64 random stable 6 x 6 loops (rho up to 0.999, two PSD
    right-hand sides each) by 24 doublings, vmapped, equals SciPy per matrix."""
    M, W = _stable_loops(64, 6, 0)
    P = np.asarray(jax.jit(jax.vmap(discrete_lyapunov_doubling))(M, W))
    for i in range(64):
        for k in range(2):
            ref = sl.solve_discrete_lyapunov(M[i].T, W[i, k])
            np.testing.assert_allclose(P[i, k], ref, rtol=1e-9, atol=1e-9 * np.abs(ref).max())


def test_doubling_truncation_shows_when_too_few_steps():
    """The doubling sums 2^steps periods: with rho = 0.9999 and 8 steps (256 periods) it
    falls short of SciPy's value (the test can fail), with 24 it matches."""
    rng = np.random.default_rng(3)
    Q, _ = np.linalg.qr(rng.standard_normal((4, 4)))
    M = Q @ np.diag([0.9999, 0.5, -0.3, 0.1]) @ Q.T
    W = np.eye(4)
    ref = sl.solve_discrete_lyapunov(M.T, W)
    short = np.asarray(discrete_lyapunov_doubling(jnp.asarray(M), jnp.asarray(W), steps=8))
    full = np.asarray(discrete_lyapunov_doubling(jnp.asarray(M), jnp.asarray(W), steps=24))
    assert np.abs(short - ref).max() > 0.1 * np.abs(ref).max()
    np.testing.assert_allclose(full, ref, rtol=1e-9)


def test_modal_lyapunov_closed_form_in_a_vmapped_batch():
    """The per-pair closed form vmapped over 32 random modal models (lightly, near
    critically and overdamped modes) equals SciPy's dense solve of A X + X A^T = R and of
    A^T X + X A = R where SciPy is well conditioned (omega 10..1e3 rad/s); over omega
    10..1e5 (where SciPy's Bartels-Stewart perturbs near-zero eigenvalue sums) its
    residual is at round-off in the (omega, 1)-scaled state."""
    rng = np.random.default_rng(7)
    B, r = 32, 4
    zeta = rng.choice([0.003, 0.05, 0.7, 1.3, 4.0], (B, r))
    R = rng.standard_normal((B, 2 * r, 2 * r))
    R = R + np.swapaxes(R, -1, -2)
    solve = jax.jit(jax.vmap(modal_lyapunov))
    solve_t = jax.jit(jax.vmap(lambda o, z, q: modal_lyapunov(o, z, q, transpose=True)))

    def A_of(om, z):
        return np.block([[np.zeros((r, r)), np.eye(r)],
                         [-np.diag(om ** 2), -np.diag(2 * z * om)]])

    omega = np.sort(10 ** rng.uniform(1, 3, (B, r)), axis=1)
    X, Xt = np.asarray(solve(omega, zeta, R)), np.asarray(solve_t(omega, zeta, R))
    for i in range(B):
        A = A_of(omega[i], zeta[i])
        for got, ref in ((X[i], sl.solve_continuous_lyapunov(A, R[i])),
                         (Xt[i], sl.solve_continuous_lyapunov(A.T, R[i]))):
            np.testing.assert_allclose(got, ref, rtol=1e-7, atol=1e-10 * np.abs(ref).max())
    omega = np.sort(10 ** rng.uniform(1, 5, (B, r)), axis=1)
    X, Xt = np.asarray(solve(omega, zeta, R)), np.asarray(solve_t(omega, zeta, R))
    for i in range(B):
        A = A_of(omega[i], zeta[i])
        s = np.concatenate([omega[i], np.ones(r)])
        S, Si = np.diag(s), np.diag(1 / s)
        As = S @ A @ Si                                   # the scaled state xs = S x
        for Xs, Rs, Ak in ((S @ X[i] @ S, S @ R[i] @ S, As),
                           (Si @ Xt[i] @ Si, Si @ R[i] @ Si, As.T)):
            res = Ak @ Xs + Xs @ Ak.T - Rs
            assert np.abs(res).max() <= 1e-9 * np.abs(Rs).max() * (1 + np.abs(Ak).max())


# --- the K-independent terms of the loss, hoisted out of the gain solver's L-BFGS ---------

def _loop_models(timing, seed):
    """(ss, sy, weights, centres, l_p, N, n_max, gain scale) of a random layout of the
    default beam (tau 4 ms, N = 3 padded to 5: padding blocks exercised)."""
    from jbeam.config import default_config
    from jbeam.control.discretise import modal_sampled_systems
    from jbeam.design.gains import gain_scale
    from jbeam.design.objective import calibrated_weights
    from jbeam.model.statespace import build_state_space

    rng = np.random.default_rng(seed)
    base = dataclasses.replace(default_config(), disturbance_timing=timing)
    p = base.patches
    lo, hi = p.length / 2, base.beam.length - p.length / 2
    act = np.sort(rng.uniform(lo, hi, np.shape(p.actuator_centres)))
    sen = np.sort(rng.uniform(lo, hi, np.shape(p.sensor_centres)))
    cfg = dataclasses.replace(base, patches=dataclasses.replace(
        p, actuator_centres=act, sensor_centres=sen))
    ss = build_state_space(cfg)
    w = calibrated_weights(cfg)
    tau, N, n_max = 0.004, 3, 5
    r = ss.omega.shape[0]
    sy = modal_sampled_systems(ss.omega, ss.zeta, ss.B[r:], tau, jnp.asarray(N),
                               n_max=n_max)
    centres = jnp.asarray(np.concatenate([act, sen]))
    # one gain scale for both timings (the phase-averaged one: the start over all phases)
    c = gain_scale(ss, tau, dataclasses.replace(w, timing="any"))
    return ss, sy, w, centres, p.length, N, n_max, np.asarray(c)


def _loss_before_hoist(ss, sy, K, w, centres, lp, N):
    """closed_loop_loss as written before the hoist (commit c9a0945), from the public
    pieces: every K-independent term recomputed inside, the held voltages by the chain
    of states ``M^k x_0`` (held_voltages now chains the output rows ``C M^k``)."""
    from jbeam.design.objective import (
        arrival_cost,
        held_voltages,
        lyapunov_sum,
        overlap_penalty,
        period_cost,
        smooth_spectral_radius,
    )

    M = sy.Phi_tau + sy.Gamma_N @ K @ ss.C
    rho = smooth_spectral_radius(M)
    W_tip, W_u = period_cost(ss, sy, K, w, N)
    stable = rho < 1.0
    P_tip, P_u = lyapunov_sum(jnp.where(stable, M, 0.5 * M / rho),
                              jnp.stack([W_tip, W_u]))
    J_tip, J_u, starts = arrival_cost(ss, sy.tau, P_tip, P_u, w)
    xs = [starts]                         # the held voltages by the chain of states
    for _ in range(w.voltage_periods - 1):
        xs.append(xs[-1] @ M.T)
    m, p = ss.B.shape[1], ss.C.shape[0]
    KC = jnp.einsum("lmp,pn->lmn", K.reshape(-1, m, p), ss.C)
    u = jnp.einsum("lmn,ksn->kslm", KC, jnp.stack(xs))
    assert u.shape == held_voltages(ss, M, K, starts, w.voltage_periods).shape
    V = w.voltage_limit
    volt = jnp.sum(jax.nn.relu(jnp.abs(u) / (w.voltage_margin * V) - 1.0) ** 2)
    s = w.rho_sharpness
    total = (J_tip / w.tip_reference + w.effort_weight * J_u / (V**2 * w.effort_time)
             + w.voltage_weight * volt + w.overlap_weight * overlap_penalty(centres, lp)
             + w.rho_weight * jax.nn.softplus(s * (rho - w.rho_max)) / s)
    return jnp.where(stable, total, jnp.nan)


def test_period_cost_equals_the_chain_of_sub_intervals_in_numpy():
    """The period cost as three products (:func:`period_quadrature`'s powers of Phi and
    input responses) equals the sub-interval chain ``T <- Phi T + Gamma K_l C`` written
    here in NumPy from the same sampled systems and Gauss nodes; padded (N = 3 of 5
    blocks, traced N) and unpadded alike. Reference: the NumPy chain."""
    from jbeam.control.discretise import modal_sampled_systems
    from jbeam.design.objective import period_cost, tip_quadrature

    ss, sy, w, _, _, N, n_max, c = _loop_models("any", 3)
    m, p = ss.B.shape[1], ss.C.shape[0]
    K = np.random.default_rng(4).standard_normal((n_max * m, p)) * c
    K[N * m:] = 0.0
    Delta = float(sy.tau) / N
    a, g, wq = (np.asarray(v) for v in tip_quadrature(ss, Delta, w.quadrature))
    Phi, Gam, C = np.asarray(sy.Phi), np.asarray(sy.Gamma), np.asarray(ss.C)
    T, W_tip, W_u = np.eye(Phi.shape[0]), 0.0, 0.0
    for l in range(N):
        KC = K[l * m:(l + 1) * m] @ C
        H = a @ T + g @ KC
        W_tip = W_tip + (H.T * wq) @ H
        W_u = W_u + Delta * KC.T @ KC
        T = Phi @ T + Gam @ KC
    padded = jax.jit(period_cost, static_argnums=3)(ss, sy, jnp.asarray(K), w,
                                                    jnp.asarray(N))
    r = ss.omega.shape[0]
    sy_n = modal_sampled_systems(ss.omega, ss.zeta, ss.B[r:], sy.tau, N)
    exact = period_cost(ss, sy_n, jnp.asarray(K[:N * m]), w)
    for got in (padded, exact):
        for x, ref in zip(got, (W_tip, W_u)):
            np.testing.assert_allclose(np.asarray(x), ref, rtol=1e-10,
                                       atol=1e-12 * np.abs(ref).max())


@pytest.mark.parametrize("timing", ["any", "sample"])
def test_precomputed_loss_equals_the_loss_before_the_hoist(timing):
    """closed_loop_loss with the K-independent terms built once (loss_precompute) and
    reused for 6 random gains of each of 3 random layouts - under jit and vmap over the
    gains, with a stage-scaled voltage weight as the gain solver uses - equals the loss
    written from the public pieces (everything recomputed per gain) to 1e-12 relative,
    and equals closed_loop_loss without ``pre``; the voltage term is active in some."""
    from jbeam.design.objective import closed_loop_loss, loss_precompute

    Nt = jnp.asarray(3)

    @jax.jit
    def losses(ss, sy, w, centres, lp, K):
        # a stage's voltage weight; a low margin so that the voltage term is active
        w2 = dataclasses.replace(w, voltage_weight=w.voltage_weight * 0.01,
                                 voltage_margin=0.3)
        pre = loss_precompute(ss, sy, w, centres, lp, Nt)     # once, for every gain
        hoisted = jax.vmap(lambda k: closed_loop_loss(ss, sy, k, w2, centres, lp, Nt,
                                                      pre=pre)[1])(K)
        plain = jax.vmap(lambda k: closed_loop_loss(ss, sy, k, w2, centres, lp, Nt)[0])(K)
        ref = jax.vmap(lambda k: _loss_before_hoist(ss, sy, k, w2, centres, lp, Nt))(K)
        return hoisted, plain, ref

    n_active = 0
    for seed in range(3):
        ss, sy, w, centres, lp, N, n_max, c = _loop_models(timing, seed)
        assert N == 3
        m, p = ss.B.shape[1], ss.C.shape[0]
        rng = np.random.default_rng(100 + seed)
        lim = (np.arange(n_max * m) < N * m)[:, None]
        K = jnp.asarray(rng.uniform(-0.6, 0.6, (6, n_max * m, p)) * c * lim)
        got, plain, ref = losses(ss, sy, w, centres, jnp.asarray(lp), K)
        ref = np.asarray(ref)
        ok = np.isfinite(ref)
        assert ok.sum() >= 4                                 # mostly stable loops
        np.testing.assert_allclose(np.asarray(got["loss"])[ok], ref[ok], rtol=1e-12)
        np.testing.assert_allclose(np.asarray(got["loss"]), np.asarray(plain), rtol=1e-12)
        n_active += int(np.sum(np.asarray(got["voltage"])[ok] > 0))
    assert n_active >= 2                                     # the voltage term is tested


def test_precomputed_loss_gradient_matches_finite_differences():
    """The hoisted loss's gradient in K (the L-BFGS's) and in tau with the precomputed
    terms built inside the differentiated function (the design gradient flows through
    them) match central differences along random directions. The precomputed terms do
    not depend on K, so the K-gradient is the L-BFGS's whether they are built inside or
    passed in; one compiled function serves both gradients and every difference."""
    from jbeam.control.discretise import modal_sampled_systems
    from jbeam.design.objective import closed_loop_loss, loss_precompute

    ss, _, w, centres, lp, N, n_max, c = _loop_models("any", 5)
    m, p = ss.B.shape[1], ss.C.shape[0]
    rng = np.random.default_rng(9)
    lim = (np.arange(n_max * m) < N * m)[:, None]
    Kt = rng.uniform(-0.5, 0.5, (n_max * m, p)) * lim
    r = ss.omega.shape[0]

    def loss(kt, tau):
        s_ = modal_sampled_systems(ss.omega, ss.zeta, ss.B[r:], tau, jnp.asarray(N),
                                   n_max=n_max)
        pr = loss_precompute(ss, s_, w, centres, lp, jnp.asarray(N))
        return closed_loop_loss(ss, s_, kt * c, w, centres, lp, jnp.asarray(N), pre=pr)[0]

    vg = jax.jit(jax.value_and_grad(loss, argnums=(0, 1)))          # one compilation
    tau = 0.004
    f = lambda kt, t=tau: float(vg(jnp.asarray(kt), jnp.asarray(t, jnp.float64))[0])
    assert np.isfinite(f(Kt)) and f(Kt) < 1e3
    _, (g, g_tau) = vg(jnp.asarray(Kt), jnp.asarray(tau, jnp.float64))
    g = np.asarray(g)
    for _ in range(3):
        d = rng.standard_normal(Kt.shape) * lim
        h = 1e-6
        fd = (f(Kt + h * d) - f(Kt - h * d)) / (2 * h)
        np.testing.assert_allclose(np.sum(g * d), fd, rtol=1e-5)

    # the barrier's curvature in tau is large (rho near rho_max): Richardson-extrapolated
    # central differences
    h = 4e-9
    d = [(f(Kt, tau + a) - f(Kt, tau - a)) / (2 * a) for a in (h, h / 2)]
    fd = (4 * d[1] - d[0]) / 3
    np.testing.assert_allclose(float(g_tau), fd, rtol=1e-5)
