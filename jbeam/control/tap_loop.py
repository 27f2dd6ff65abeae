"""The tap while the loop acts (SPEC §17): samples that fall inside a half-sine tap.

SPEC §16 (:mod:`jbeam.control.arrival`) takes the loop to act from the first sample
after the tap ends. A tap of duration ``T`` can straddle samples: the sensors read the
beam mid-tap and the held voltages act while the force still pushes. This module follows
the loop through the tap exactly, for any ``T`` (shorter or longer than tau), and gives
for each arrival phase the state at the first sample after the tap, the cost and the
held voltages before it.

Phase. ``theta`` (``0 <= theta < tau``) is the time from the tap's end to the next
sample, as in §16; with the tap's start uniform over the output period, theta is uniform
too (``start = -theta - T`` modulo tau is a bijection). Samples at ``-j tau`` (the
first sample after the tap at time 0), ``j = 1 .. n_in`` with
``n_in = ceil((theta + T) / tau) - 1``, fall inside the tap; the sample before the tap
reads zero, so ``u = 0`` until the first sample inside it. ``n_in = 0`` (no sample
inside; every theta ``<= tau - T``) is §16's case, in closed form there.

Exact pieces. During the tap the force is ``a sigma`` with ``a = pi r0 / (2 T)``,
``[sigma, gamma] = [sin, cos](omega_p (t - t_start))``, ``omega_p = pi / T``; with the
held voltage ``u`` this is ``v' = S v`` for the exogenous state ``v = [sigma, gamma, u]``
and ``x' = A x + G v``, ``G = [a E, 0, B]``. With ``Pi`` solving ``A Pi - Pi S = -G``
the state is ``x(t) = e^{A t} (x0 - Pi v0) + Pi e^{S t} v0`` and the tip energy of a
piece of length ``h`` is, with ``xt = x0 - Pi v0`` and ``q`` the tip row::

    xt^T (W_o - e^{A^T h} W_o e^{A h}) xt + v0^T Z(h) v0
        + 2 xt^T (Y - e^{A^T h} Y e^{S h}) v0,

``A^T W_o + W_o A = -q q^T``, ``A^T Y + Y S = -q q^T Pi`` (Sylvester; A is stable and S
has eigenvalues 0, +-i omega_p, so both exist) and ``Z(h) = int_0^h e^{S^T t} Pi^T q
q^T Pi e^{S t} dt`` (closed form: ``e^{S t}`` is a rotation of the pulse, u held). Nothing forms
``e^{-A t}`` (it overflows on the full FE model's overdamped modes, PITFALLS 22). The
tap ends inside the last period before time 0: there the sub-interval holding its end
is split and ``sigma = gamma = 0`` from then on.

Host side (NumPy / SciPy), the per-mode transitions from
:func:`jbeam.control.discretise.modal_transition`.
"""

from __future__ import annotations

import dataclasses

import jax.numpy as jnp
import numpy as np
import scipy.linalg as sl

from jbeam.compilation_cache import quick_jit
from jbeam.control.discretise import modal_transition

__all__ = ["TapPieces", "tap_pieces", "tap_energy", "straddle_response", "delayed_starts",
           "inside_samples",
           "straddle_nodes", "STRADDLE_NODES"]

#: Gauss-Legendre nodes per piece of theta where the count of samples inside the tap is
#: constant (the expectation of the cost over the arrival phase)
STRADDLE_NODES = 24

#: lengths per compiled call of the per-mode transitions (padded: few compilations)
_BUCKET = 256


@dataclasses.dataclass(frozen=True)
class TapPieces:
    """The K-independent pieces of one model and tap (see the module docstring).

    Attributes:
        omega, zeta: (r,) the model's modes; C (p, n) sensors; B (n, m) actuators.
        q: (n,) the tip row of the cost (``C_tip / sqrt(J_ref)``).
        W_o: (n, n) its open-loop Gramian. Pi: (n, 2 + m). Y: (n, 2 + m).
        R: (2 + m, 2 + m) ``Pi^T q q^T Pi``. omega_p: pi / T [rad/s]. T: duration [s].
    """

    omega: np.ndarray
    zeta: np.ndarray
    C: np.ndarray
    B: np.ndarray
    q: np.ndarray
    W_o: np.ndarray
    Pi: np.ndarray
    Y: np.ndarray
    R: np.ndarray
    omega_p: float
    T: float


def tap_pieces(ss, q, W_o, r0: float, T: float) -> TapPieces:
    """:class:`TapPieces` of the model ``ss`` for a tap of impulse ``r0`` [N s] and
    duration ``T`` [s] > 0; ``q`` the cost's tip row, ``W_o`` its open-loop Gramian."""
    A = np.asarray(ss.A, dtype=float)
    B = np.asarray(ss.B, dtype=float)
    m = B.shape[1]
    wp = np.pi / float(T)
    S = _exo(wp, m)
    G = np.concatenate([np.pi * float(r0) / (2 * float(T)) * np.asarray(ss.E, float)[:, :1],
                        np.zeros((A.shape[0], 1)), B], axis=1)
    Pi = sl.solve_sylvester(A, -S, -G)
    q = np.asarray(q, dtype=float)
    Y = sl.solve_sylvester(A.T, S, -np.outer(q, q @ Pi))
    return TapPieces(omega=np.asarray(ss.omega, float), zeta=np.asarray(ss.zeta, float),
                     C=np.asarray(ss.C, float), B=B, q=q, W_o=np.asarray(W_o, float),
                     Pi=Pi, Y=Y, R=np.outer(Pi.T @ q, Pi.T @ q), omega_p=wp, T=float(T))


def _exo(wp: float, m: int) -> np.ndarray:
    """S of ``v' = S v``, ``v = [sigma, gamma, u (m)]``."""
    S = np.zeros((2 + m, 2 + m))
    S[0, 1], S[1, 0] = wp, -wp
    return S


@quick_jit
def _blocks(omega, zeta, t):
    return modal_transition(omega, zeta, t)[0]


def _transitions(pc: TapPieces, t) -> np.ndarray:
    """(len(t), r, 2, 2) per-mode ``e^{A t}`` blocks (padded calls of one shape)."""
    t = np.asarray(t, dtype=float).ravel()
    size = max(_BUCKET, -(-t.size // _BUCKET) * _BUCKET)
    tp = np.zeros(size)
    tp[:t.size] = t
    return np.asarray(_blocks(jnp.asarray(pc.omega), jnp.asarray(pc.zeta),
                              jnp.asarray(tp)))[:t.size]


def _apply(phi, x):
    """``e^{A t} x`` from per-mode blocks: phi (B, r, 2, 2), x (B, 2r)."""
    r = phi.shape[1]
    g, gd = x[:, :r], x[:, r:]
    return np.concatenate([phi[:, :, 0, 0] * g + phi[:, :, 0, 1] * gd,
                           phi[:, :, 1, 0] * g + phi[:, :, 1, 1] * gd], axis=1)


def _exo_flow(pc: TapPieces, h):
    """``(e^{S h} (B, d, d), Z(h) (B, d, d))`` for lengths ``h`` (B,), in closed form:
    ``e^{S t} = P_1 + cos(w t) P_c + sin(w t) P_s`` (the pulse's rotation, u held), so
    ``Z(h) = sum_ab (int_0^h f_a f_b dt) P_a^T R P_b`` with ``f = (1, cos, sin)``."""
    m = pc.B.shape[1]
    d = 2 + m
    P1, Pc, Ps = np.zeros((d, d)), np.zeros((d, d)), np.zeros((d, d))
    P1[2:, 2:] = np.eye(m)
    Pc[0, 0] = Pc[1, 1] = 1.0
    Ps[0, 1], Ps[1, 0] = 1.0, -1.0
    w, h = pc.omega_p, np.asarray(h, dtype=float)
    c, s = np.cos(w * h), np.sin(w * h)
    s2 = np.sin(2 * w * h) / (4 * w)
    ints = {(0, 0): h, (0, 1): s / w, (0, 2): (1 - c) / w,
            (1, 1): h / 2 + s2, (2, 2): h / 2 - s2, (1, 2): s**2 / (2 * w)}
    P = (P1, Pc, Ps)
    Z = np.zeros((h.size, d, d))
    for (i, j), f in ints.items():
        blk = P[i].T @ pc.R @ P[j]
        Z += f[:, None, None] * (blk if i == j else blk + blk.T)
    eS = P1[None] + c[:, None, None] * Pc[None] + s[:, None, None] * Ps[None]
    return eS, Z


def _piece(pc: TapPieces, x, v, h):
    """One piece of length ``h`` (B,) from states ``x`` (B, n), ``v`` (B, d):
    ``(x_end, v_end, tip energy (B,))``."""
    xt = x - v @ pc.Pi.T
    xe = _apply(_transitions(pc, h), xt)
    eS, Z = _exo_flow(pc, h)
    ve = np.einsum("bij,bj->bi", eS, v)
    energy = (np.einsum("bi,ij,bj->b", xt, pc.W_o, xt)
              - np.einsum("bi,ij,bj->b", xe, pc.W_o, xe)
              + np.einsum("bi,bij,bj->b", v, Z, v)
              + 2 * (np.einsum("bi,ij,bj->b", xt, pc.Y, v)
                     - np.einsum("bi,ij,bj->b", xe, pc.Y, ve)))
    return xe + ve @ pc.Pi.T, ve, energy


def tap_energy(pc: TapPieces) -> tuple[float, np.ndarray]:
    """``(tip energy during the tap, state at its end)`` of the beam at rest, u = 0
    (the state is :func:`jbeam.control.arrival.tap_state`'s closed form)."""
    v = np.zeros((1, 2 + pc.B.shape[1]))
    v[0, 1] = 1.0
    x, _, e = _piece(pc, np.zeros((1, pc.W_o.shape[0])), v, np.asarray([pc.T]))
    return float(e[0]), x[0]


def inside_samples(theta, T: float, tau: float) -> np.ndarray:
    """Samples inside a tap of duration ``T`` ending ``theta`` before a sample."""
    return np.ceil((np.asarray(theta, dtype=float) + T) / tau - 1e-12).astype(int) - 1


def straddle_response(pc: TapPieces, tau: float, N: int, K, thetas, *,
                      effort_scale: float):
    """The loop through the tap for arrival phases ``thetas`` with at least one sample
    inside the tap (module docstring). ``K`` (N m, p) [V/V]; ``effort_scale`` the
    cost's weight of ``int u^T u dt`` (``effort_weight / (V^2 t_ref)``).

    Returns:
        ``(x0 (B, n), pre (B,), peak (B, m), samples (B, D, n))``: the state at the first
        sample after the tap, the cost from the tap's start to that sample (tip energy
        in the units of ``q``, plus the weighted effort), the largest held |u| [V]
        before it, and the states at every sample from the first inside the tap
        (``samples[b, i]``, ``i = 0 .. n_in``, the last one ``x0``; zero past it;
        ``D = max n_in + 1``).
    """
    thetas = np.asarray(thetas, dtype=float)
    n_in = inside_samples(thetas, pc.T, tau)
    if np.any(n_in < 1):
        raise ValueError("straddle_response: every theta needs a sample inside the tap "
                         f"(theta > tau - T = {tau - pc.T:g} s)")
    m, p = pc.B.shape[1], pc.C.shape[0]
    Kl = np.asarray(K, dtype=float).reshape(N, m, p)
    h = tau / N
    Bn, n = thetas.size, pc.W_o.shape[0]
    x = np.zeros((Bn, n))
    v = np.zeros((Bn, 2 + m))
    v[:, 1] = 1.0                                            # gamma = cos(0) at the start
    # u = 0 from the tap's start to the first sample inside it
    x, v, pre = _piece(pc, x, v, thetas + pc.T - n_in * tau)
    peak = np.zeros((Bn, m))
    D = int(n_in.max()) + 1
    samples = np.zeros((Bn, D, n))
    rows = np.arange(Bn)
    for j in range(D - 1, 0, -1):                           # the period after sample -j tau
        live = n_in >= j                                     # this sample is inside the tap
        samples[rows[live], n_in[live] - j] = x[live]
        y = x @ pc.C.T
        for l in range(N):
            u = np.where(live[:, None], y @ Kl[l].T, 0.0)
            v[:, 2:] = u
            peak = np.maximum(peak, np.abs(u))
            if j == 1:                  # the tap ends in this period, at tau - theta
                on = np.clip(tau - thetas - l * h, 0.0, h)
                x, v, e1 = _piece(pc, x, v, on)
                v[on < h, :2] = 0.0                          # the pulse has stopped
                x, v, e2 = _piece(pc, x, v, h - on)
                e = e1 + e2
            else:
                # a theta with fewer samples inside sits this period out (its first
                # piece already carried it to its own first sample inside the tap)
                xn, vn, e = _piece(pc, x, v, np.full(Bn, h))
                x, v = np.where(live[:, None], xn, x), np.where(live[:, None], vn, v)
            pre = pre + np.where(live, e + effort_scale * h * np.sum(u**2, axis=1), 0.0)
    samples[rows, n_in] = x
    return x, pre, peak, samples


def delayed_starts(pc: TapPieces, tau: float, N: int, thetas, clear, Phi_tau):
    """The held voltages of any gain from every arrival phase as a sum of delayed free
    responses (linearity): ``u_k = K C sum_d M^(k - d) X[:, d]`` (terms with ``d > k``
    left out), ``k`` counted from the first sample that reads the tap, ``M`` the loop's
    period map. ``X[:, 0]`` is the state at that sample (``clear`` (B, n), the §16
    arrival state, where no sample falls inside the tap); ``X[:, d]``, ``d >= 1``, the
    force's push over the d-th period (the open loop's ``x_(d+1) - Phi_tau x_d``).
    ``thetas`` (B,), ``Phi_tau`` (n, n). Returns X (B, D, n), ``D = 1 + max n_in``."""
    thetas = np.asarray(thetas, dtype=float)
    inside = inside_samples(thetas, pc.T, tau) >= 1
    X = np.asarray(clear, dtype=float)[:, None, :]
    if not inside.any():
        return X
    m, p = pc.B.shape[1], pc.C.shape[0]
    *_, samples = straddle_response(pc, tau, N, np.zeros((N * m, p)), thetas[inside],
                                    effort_scale=0.0)
    n_in = inside_samples(thetas[inside], pc.T, tau)
    push = samples[:, 1:] - samples[:, :-1] @ np.asarray(Phi_tau).T
    push[np.arange(push.shape[1])[None, :] >= n_in[:, None]] = 0.0
    out = np.zeros((thetas.size, samples.shape[1], X.shape[2]))
    out[:, 0] = X[:, 0]
    out[inside, 0] = samples[:, 0]
    out[inside, 1:] = push
    return out


def straddle_nodes(T: float, tau: float, nodes: int = STRADDLE_NODES):
    """Gauss-Legendre ``(thetas, weights)`` over the straddling phases
    ``(max(0, tau - T), tau)``, one rule per piece of constant ``n_in``; the weights
    sum to the piece's length [s] (divide by tau for the expectation)."""
    lo = max(0.0, tau - T)
    cuts = [lo] + [j * tau - T for j in range(1, int(np.ceil(T / tau)) + 2)
                   if lo < j * tau - T < tau] + [tau]
    g, w = np.polynomial.legendre.leggauss(int(nodes))
    th, wt = [], []
    for a, b in zip(cuts[:-1], cuts[1:]):
        th.append(0.5 * (b - a) * g + 0.5 * (a + b))
        wt.append(0.5 * (b - a) * w)
    return np.concatenate(th), np.concatenate(wt)
