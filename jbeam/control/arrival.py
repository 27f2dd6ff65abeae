"""When the tap lands: the sampled-data (phase-averaged) cost and the worst arrival phase.

SPEC §16. The tap (a tip impulse, or a half-sine pulse of the same impulse) ends at a
time uniformly distributed over the output period; it ends ``theta`` before the next
output sample (``0 <= theta < tau``), and until that sample the loop holds ``u = 0``
(the beam was at rest, every earlier sample read zero). With ``x_d`` the state the tap
leaves (``E r0`` for an impulse), ``W_o`` the open-loop tip-energy Gramian
(``A^T W_o + W_o A + q q^T = 0``) and ``P`` the loop's Lyapunov matrix of the per-period
cost, the expected cost over the arrival time is::

    J(theta) = x_d^T W_o x_d - x(theta)^T W_o x(theta) + x(theta)^T P x(theta)
    Jbar     = x_d^T W_o x_d + tr((P - W_o) Xbar),
    Xbar     = (1/tau) int_0^tau e^{A s} x_d x_d^T e^{A^T s} ds,

(the first two terms are the open-loop tip energy before the first sample; the form
``x_d^T (W_o - X_o / tau) x_d`` of SPEC §16 is the same number, ``x_d^T X_o x_d =
tau tr(W_o Xbar)``). ``Xbar`` solves the continuous Lyapunov equation
``A X + X A^T = e^{A tau} x_d x_d^T e^{A^T tau} - x_d x_d^T`` (times ``1/tau``); every
Lyapunov equation here is solved per pair of modes in the modal basis (a 4 x 4 system
per pair, state scaled by ``(omega, 1)``): exact, smooth, and it never forms
``e^{-A t}``, which overflows on the full FE model's overdamped modes (PITFALLS 22).

The tap of duration ``T > 0`` is ``f(t) = (pi r0 / 2T) sin(pi t / T)`` on ``[0, T]``
(an impact hammer's half sine, impulse ``r0``). It leaves, per mode, in closed form::

    x_d = (pi^2 r0 / 2 T^2) (A^2 + (pi/T)^2 I)^-1 (I + e^{A T}) E

(-> ``E r0`` as ``T -> 0``). The model takes the loop to act from the first sample
*after* the tap ends, which is exact when no sample falls inside the tap (probability
``1 - T/tau``). It is the gradient path's model; certification
(:func:`jbeam.design.loop.check_loop`) and the exact-limit step follow the tap through
the loop where a sample falls inside it (SPEC §17, :mod:`jbeam.control.tap_loop`).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from jbeam.control.discretise import _modal_blocks_to_state, modal_transition

__all__ = ["modal_lyapunov", "discrete_lyapunov_doubling", "tap_state", "open_loop_gramian",
"arrival_covariance",
           "phase_grid", "arrival_states", "PHASES_GRADIENT", "PHASES_CERTIFY"]

#: arrival phases of the voltage limit on the gradient path (theta = 0 included)
PHASES_GRADIENT = 32
#: arrival phases of the voltage check at certification (theta = 0 included)
PHASES_CERTIFY = 256


def _mode_blocks(omega, zeta):
    """(r, 2, 2) per-mode blocks of A in the scaled state (omega g, gdot)."""
    z = jnp.zeros_like(omega)
    return jnp.stack([jnp.stack([z, omega], -1),
                      jnp.stack([-omega, -2.0 * zeta * omega], -1)], -2)


def _to_blocks(X, r):
    """(2r, 2r) in jbeam's state order (g, gdot) -> (r, r, 2, 2) pair blocks."""
    return X.reshape(2, r, 2, r).transpose(1, 3, 0, 2)


def _from_blocks(Xb):
    r = Xb.shape[0]
    return Xb.transpose(2, 0, 3, 1).reshape(2 * r, 2 * r)


def _mm2(A, B):
    """Batched 2 x 2 products as a broadcast sum (fuses under vmap; no dot call)."""
    return jnp.sum(A[..., :, :, None] * B[..., None, :, :], axis=-2)


def modal_lyapunov(omega, zeta, R, *, transpose: bool = False):
    """X with ``A X + X A^T = R`` (or ``A^T X + X A = R`` with ``transpose``) for the
    modal ``A = [[0, I], [-diag(omega^2), -diag(2 zeta omega)]]`` (traceable).

    Solved per pair of modes (i, j): a 2 x 2 Sylvester equation in the state scaled by
    ``(omega, 1)``, in closed form (Cayley-Hamilton; elementwise, no LAPACK call), so it
    is well conditioned for any omega and exact for any damped modes (zeta > 0).
    ``R``: (2r, 2r) [state units^2 / s]; returns (2r, 2r).
    """
    r = omega.shape[0]
    s = jnp.concatenate([omega, jnp.ones_like(omega)])          # xs = S x
    Ab = _mode_blocks(omega, zeta)                                 # scaled A_i
    if transpose:
        # A^T X + X A = R  <=>  As^T Xs + Xs As = Rs with Xs = S^-1 X S^-1
        Rs = R / s[:, None] / s[None, :]
        Ab = jnp.swapaxes(Ab, -1, -2)
    else:
        Rs = s[:, None] * R * s[None, :]                          # Xs = S X S
    Rb = _to_blocks(Rs, r)                                         # (r, r, 2, 2)
    # A_i X_ij + X_ij B_j = R_ij with B_j = A_j^T, per pair in closed form (no LAPACK
    # call: elementwise 2 x 2 algebra, fused across a vmapped batch). Cayley-Hamilton on
    # B_j (p(s) = s^2 - t s + d, p(B_j) = 0) gives p(-A_i) X = A_i R - R B_j + t R, and
    # p(-A_i) = A_i^2 + t A_i + d I is 2 x 2 (det = prod (lambda_i + mu_j) != 0 for
    # damped modes)
    Ai = Ab[:, None]                                               # (r, 1, 2, 2)
    Bj = jnp.swapaxes(Ab, -1, -2)[None]                            # (1, r, 2, 2)
    t = (Ab[:, 0, 0] + Ab[:, 1, 1])[None, :, None, None]
    d = (Ab[:, 0, 0] * Ab[:, 1, 1] - Ab[:, 0, 1] * Ab[:, 1, 0])[None, :, None, None]
    rhs = _mm2(Ai, Rb) - _mm2(Rb, Bj) + t * Rb
    eye = jnp.eye(2, dtype=omega.dtype)
    Q = _mm2(Ai, Ai) + t * Ai + d * eye                            # (r, r, 2, 2)
    det = Q[..., 0, 0] * Q[..., 1, 1] - Q[..., 0, 1] * Q[..., 1, 0]
    Qinv = jnp.stack([jnp.stack([Q[..., 1, 1], -Q[..., 0, 1]], -1),
                      jnp.stack([-Q[..., 1, 0], Q[..., 0, 0]], -1)], -2) / det[..., None, None]
    Xs = _from_blocks(_mm2(Qinv, rhs))
    if transpose:
        return s[:, None] * Xs * s[None, :]
    return Xs / s[:, None] / s[None, :]


def discrete_lyapunov_doubling(M, W, steps: int = 24):
    """P with ``P = M^T P M + W`` by Smith's doubling (traceable; needs rho(M) < 1).

    ``P_{s+1} = P_s + A_s^T P_s A_s``, ``A_{s+1} = A_s A_s`` sums the first ``2^steps``
    periods ``sum_k (M^k)^T W M^k`` with matmuls only (no factorisation: a vmapped
    batch is plain batched matmuls) and, for PSD W, every added term is PSD (no
    cancellation). The truncation is ``(M^(2^steps))^T P M^(2^steps)``: negligible when
    ``rho(M)^(2^steps)`` is (24 steps: 1.7e7 periods). ``W`` may be (n, n) or a stack
    (k, n, n).
    """
    Mt = jnp.swapaxes(M, -1, -2)

    def step(_, carry):
        P, A, At = carry
        P = P + At @ P @ A
        return P, A @ A, At @ At

    P, _, _ = jax.lax.fori_loop(0, steps, step, (W, M, Mt))
    return P


def tap_state(omega, zeta, E, r0, duration=0.0):
    """(2r,) state the tap leaves: ``E r0`` for an impulse (``duration = 0``), else the
    closed form of the module docstring for a half sine of ``duration`` [s] (traceable
    in omega, zeta, E, r0; ``duration`` a Python float)."""
    x = E[:, 0] * r0
    if not duration:
        return x
    r = omega.shape[0]
    T = float(duration)
    nu = np.pi / T
    phi, _ = modal_transition(omega, zeta, T)                      # (r, 2, 2)
    # per mode: (A_i^2 + nu^2 I)^-1 (I + e^{A_i T}) [0; b_i] with A_i = [[0,1],[-w2,-2zw]]
    w2, c = omega**2, 2.0 * zeta * omega
    a11, a12, a21, a22 = -w2 + nu**2, -c, c * w2, -w2 + c**2 + nu**2      # A^2 + nu^2 I
    det = a11 * a22 - a12 * a21
    v0 = x[:r] * (1 + phi[:, 0, 0]) + x[r:] * phi[:, 0, 1]
    v1 = x[:r] * phi[:, 1, 0] + x[r:] * (1 + phi[:, 1, 1])
    y0 = (a22 * v0 - a12 * v1) / det
    y1 = (-a21 * v0 + a11 * v1) / det
    return (nu**2 / 2.0) * jnp.concatenate([y0, y1])


def open_loop_gramian(omega, zeta, q):
    """``W_o`` with ``A^T W_o + W_o A + q q^T = 0``: ``x^T W_o x`` is the open-loop
    integral of ``(q . x(t))^2`` over ``[0, inf)``. ``q``: (2r,)."""
    return modal_lyapunov(omega, zeta, -jnp.outer(q, q), transpose=True)


def arrival_covariance(omega, zeta, x_d, tau):
    """``Xbar = (1/tau) int_0^tau e^{A s} x_d x_d^T e^{A^T s} ds`` (2r, 2r): the mean
    second moment of the state at the first sample after the tap."""
    Phi = _modal_blocks_to_state(modal_transition(omega, zeta, tau)[0])
    xe = Phi @ x_d
    R = jnp.outer(xe, xe) - jnp.outer(x_d, x_d)
    return modal_lyapunov(omega, zeta, R) / tau


def phase_grid(n: int, tau):
    """``n`` arrival phases ``theta_j = j tau / n`` (j = 0..n-1) [s]; ``theta = 0`` is
    the tap just before a sample (usually the worst)."""
    return tau * jnp.arange(n, dtype=jnp.result_type(tau, jnp.float64)) / n


def arrival_states(omega, zeta, x_d, tau, n: int):
    """(n, 2r) states at the first sample for the arrival phases of :func:`phase_grid`."""
    theta = phase_grid(n, tau)
    phi, _ = modal_transition(omega, zeta, theta)                  # (n, r, 2, 2)
    r = omega.shape[0]
    g, gd = x_d[:r], x_d[r:]
    return jnp.concatenate([phi[..., 0, 0] * g + phi[..., 0, 1] * gd,
                            phi[..., 1, 0] * g + phi[..., 1, 1] * gd], axis=-1)
