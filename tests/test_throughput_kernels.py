"""Batched kernels of issue 18 against SciPy: the doubling discrete Lyapunov solve and
the closed-form per-pair continuous Lyapunov solve of the modal model (written as
elementwise algebra, no LAPACK call), in a vmapped batch.

References: ``scipy.linalg.solve_discrete_lyapunov`` and ``solve_continuous_lyapunov``
called here per matrix.
"""

import jax
import jax.numpy as jnp
import numpy as np
import scipy.linalg as sl

from jbeam.control.arrival import discrete_lyapunov_doubling, modal_lyapunov


def _stable_loops(batch, n, seed, rho_hi=0.999):
    rng = np.random.default_rng(seed)
    M = rng.standard_normal((batch, n, n))
    rho = np.max(np.abs(np.linalg.eigvals(M)), axis=1)
    M *= (rng.uniform(0.5, rho_hi, batch) / rho)[:, None, None]
    G = rng.standard_normal((batch, 2, n, n))
    return M, G @ np.swapaxes(G, -1, -2)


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
