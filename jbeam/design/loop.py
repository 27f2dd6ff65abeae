"""Loop checks: one gain on one model - stability, the cost and its Lyapunov certificate,
the worst-phase peak voltage over the whole response, and the gates they must pass.

The kernels every layer above shares (the gain solver's exact-limit step, the
references, the family and the certificate): :func:`check_loop` (a :class:`LoopCheck`),
:func:`phase_peaks`, :func:`lyapunov_certificate`, :func:`covariance_sum`, and
:func:`loop_reasons`, the one gate (stable, within the voltage limit, a verified cost
certificate, below the open loop) whose failures are the reasons a design is not
certified. Host side (NumPy / SciPy) except the closed-form sampling and Gramians.
"""

from __future__ import annotations

import dataclasses
from functools import partial

import jax.numpy as jnp
import numpy as np
import scipy.linalg as sl

from jbeam.compilation_cache import quick_jit
from jbeam.control.arrival import (
    PHASES_CERTIFY,
    arrival_covariance,
    open_loop_gramian,
    phase_grid,
    tap_state,
)
from jbeam.control.discretise import equilibrate, modal_sampled_systems
from jbeam.control.injection import spectral_radius
from jbeam.control.tap_loop import (
    delayed_starts,
    inside_samples,
    straddle_nodes,
    straddle_response,
    tap_energy,
    tap_pieces,
)
from jbeam.design.objective import LossWeights, period_cost, tap_starts
from jbeam.model.statespace import StateSpace

__all__ = ["LoopCheck", "check_loop", "covariance_sum", "loop_reasons", "lyapunov_certificate",
           "phase_peaks", "voltage_starts", "PEAK_BLOCK"]

#: periods of the whole-response voltage scan (:func:`phase_peaks`) per host step
PEAK_BLOCK = 16


def _dlyap(M, W):
    """P with ``P = M^T P M + W`` (host; Kronecker for small n, else Bartels-Stewart)."""
    n = M.shape[0]
    if n <= 12:
        X = np.linalg.solve(np.eye(n * n) - np.kron(M.T, M.T), W.reshape(-1)).reshape(n, n)
    else:
        X = sl.solve_discrete_lyapunov(M.T, W)
    return 0.5 * (X + X.T)


def _psd_trace(P, X):
    """``tr(P X)`` for symmetric P and PSD X as a sum of nonnegative terms where P is
    PSD (eigenvalues of P times ``||X^(1/2) v_i||^2``): no cancellation when P spans
    many orders of magnitude. X's round-off negative eigenvalues are clipped to zero,
    which can only raise the value (an upper bound stays one)."""
    lx, vx = np.linalg.eigh(0.5 * (X + X.T))
    L = vx * np.sqrt(np.clip(lx, 0.0, None))
    lp, vp = np.linalg.eigh(0.5 * (P + P.T))
    return float(np.sum(lp * np.sum((L.T @ vp) ** 2, axis=0)))


def covariance_sum(M, X, *, max_doublings: int = 64, rtol: float = 1e-15):
    """``Y = sum_k M^k X M^kT`` (``Y = M Y M^T + X``) by doubling (Smith's iteration):
    every step adds a PSD term, so it is accurate where a Lyapunov solve of a loop
    with a huge gain loses everything to cancellation (host; needs rho(M) < 1)."""
    Y, A = np.array(X, dtype=float), np.array(M, dtype=float)
    for _ in range(max_doublings):
        step = A @ Y @ A.T
        Y = Y + step
        A = A @ A
        if np.abs(step).max() <= rtol * np.abs(Y).max():
            break
    return 0.5 * (Y + Y.T)


def lyapunov_certificate(M, W, X, *, pre: float = 0.0, margin: float = 1e-6
                         ) -> tuple[float | None, float, str]:
    """A verified upper bound on ``pre + E[sum_k x_k^T W x_k]``, ``x_{k+1} = M x_k``, for
    initial states of second moment ``X`` (a vector ``x0`` means ``x0 x0^T``) (host).

    The certificate is built from the exact Lyapunov matrices rather than searched for by
    a conic solver (whose answers failed the NumPy check on badly scaled loops). In the
    coordinates that balance M, with ``P = dlyap(M, W)`` and ``P_I = dlyap(M, I)``,
    ``P_c = (1 + margin) P + eps P_I`` satisfies
    ``P_c - W - M^T P_c M = margin W + eps I > 0`` by construction; it is accepted only
    if NumPy's eigenvalues confirm ``P_c > 0`` and that inequality (then
    ``sum_k x_k^T W x_k <= x_0^T P_c x_0`` for every x_0, and ``rho(M) < 1``). ``eps``
    is chosen so that it adds ``1e-9`` of the cost, or ``1e-13 ||P||`` where round-off
    is larger (raised, with the margin, up to 1e-3 of the cost, until the check passes).
    The exact value is ``pre + tr(W Y)`` with ``Y`` the state covariance summed by
    :func:`covariance_sum`, an independent
    computation the bound must not fall below.

    Returns:
        (bound or None, exact value, status text).
    """
    M, W = np.asarray(M, dtype=float), np.asarray(W, dtype=float)
    X = np.asarray(X, dtype=float)
    X = np.outer(X, X) if X.ndim == 1 else X
    n = M.shape[0]
    if not spectral_radius(M) < 1:
        return None, float("inf"), "unstable"
    s, Ms, _, _ = equilibrate(M)
    Ws = W / s[:, None] / s[None, :]                   # x = S^-1 xs
    Xs = s[:, None] * X * s[None, :]
    w = np.linalg.norm(Ws, 2)
    if not w > 0:
        return float(pre), float(pre), "zero cost"
    We = Ws / w
    # elementwise: an eigendecomposition of W in these coordinates (scales 1e-15..1e3 on
    # the full-order model) loses the small directions where Y is large
    exact = float(pre + w * np.sum(We * covariance_sum(Ms, Xs)))
    P = _dlyap(Ms, We)
    P_I = _dlyap(Ms, np.eye(n))
    cost, cost_I = _psd_trace(P, Xs), _psd_trace(P_I, Xs)
    floor = 1e-13 * np.linalg.norm(P, 2)              # the round-off of the check itself
    for rel in (1e-9, 1e-7, 1e-5, 1e-3):
        mg = max(margin, rel)
        eps = max(rel * cost / cost_I if cost_I > 0 else rel, floor)
        Pc = (1.0 + mg) * P + eps * P_I
        ok = (np.linalg.eigvalsh(Pc).min() > 0
              and np.linalg.eigvalsh(Pc - We - Ms.T @ Pc @ Ms).min() > 0)
        if ok:
            bound = float(pre + w * np.sum(Pc * Xs))
            return bound, exact, f"verified (margin {mg:g}, eps {rel:g} of the cost)"
    return None, exact, "the Lyapunov inequality fails the NumPy check at margin 1e-3"


def _tail_gauge(M, KC):
    """``(P, g)`` for the tail bound of :func:`phase_peaks`, or None.

    In the coordinates that balance M (``x_s = s * x``, ``M_s = S M S^-1``, as
    :func:`lyapunov_certificate`; a loop with a large gain has ``||M|| ~ 1e3 - 1e6``
    unbalanced, and the check below failed there), ``P_s = dlyap(M_s, I)``
    (``P_s = M_s^T P_s M_s + I``); where NumPy's eigenvalues confirm ``P_s > 0`` and
    ``P_s - M_s^T P_s M_s > 0`` for the computed ``P_s``, ``x^T P x`` with
    ``P = S P_s S`` does not increase along ``x_{k+1} = M x_k``, so every later output
    ``|kc_r M^j x|`` is at most ``g_r sqrt(x^T P x)`` with ``g_r = sqrt(kc_r P^-1 kc_r^T)``
    (Cauchy-Schwarz in the P-norm). None where the check fails (then only the tol test
    stops the scan)."""
    n = M.shape[0]
    if not np.all(np.isfinite(M)) or not spectral_radius(M) < 1:
        return None
    try:
        s, Ms, _, _ = equilibrate(M)
        s, Ms = np.asarray(s, dtype=float), np.asarray(Ms, dtype=float)
        Ps = _dlyap(Ms, np.eye(n))
        lp = np.linalg.eigvalsh(Ps)
        D = Ps - Ms.T @ Ps @ Ms
        ld = np.linalg.eigvalsh(0.5 * (D + D.T))
        # the check's own round-off is ~1e-15 ||P_s|| ||M_s||^2: demand a margin above it
        if not (np.all(np.isfinite(lp)) and lp.min() > 0
                and ld.min() > 1e-12 * lp.max() * max(1.0, np.linalg.norm(Ms, 2)) ** 2):
            return None
        L = np.linalg.cholesky(Ps)
        g = np.sqrt(np.sum(sl.solve_triangular(L, (KC / s[None, :]).T, lower=True) ** 2,
                           axis=0))
    except (np.linalg.LinAlgError, ValueError):
        return None
    P = s[:, None] * Ps * s[None, :]
    return (P, g) if np.all(np.isfinite(g)) and np.all(np.isfinite(P)) else None


def phase_peaks(M, KC_blocks, starts, *, max_periods: int = 200_000, tol: float = 1e-9,
                block: int = PEAK_BLOCK):
    """(phases, m) peak |u| [V] of ``u_{k,l} = K_l C x_k``, ``x_{k+1} = M x_k``, from
    each start state (rows of ``starts``, (phases, n)), over the whole response (host,
    exact for held voltages). ``KC_blocks``: (N, m, n).

    The scan stops when nothing later can raise a peak: with the verified Lyapunov
    gauge of :func:`_tail_gauge`, every later ``|u|`` of actuator ``a`` from state
    ``x_k`` is at most ``max_l g_{l,a} sqrt(x_k^T P x_k)``; once that bound (times
    ``1 + 1e-9``) is below the peak found so far for every phase and actuator, the peaks
    are final - the maxima of the whole infinite response, not an approximation. Else
    (no verified gauge, a zero peak) it stops when every ``||x|| < tol ||x_start||``,
    or after ``max_periods``. (The gauge stop saves most of the scan of a slowly
    decaying loop: with rho ~ 0.98 - 0.9999 the tol test alone took 1.8 s per call,
    21 s of a 0.30 m beam's certification.)

    The periods are taken ``block`` at a time: ``u_{k+j} = (K C M^j) x_k`` for
    ``j < block`` from one product with the stacked ``K C M^j``, then
    ``x_{k+block} = M^block x_k`` (one Python step per ``block`` periods instead of per
    period; the stop tests run once per block, so up to ``block - 1`` periods more are
    scanned - they cannot raise the peak). Where a power of M is not finite (a
    divergent loop) the periods are taken one at a time.
    """
    X = np.atleast_2d(np.asarray(starts, dtype=float))
    M = np.asarray(M, dtype=float)            # host arithmetic: no JAX dispatch per period
    peak = np.zeros((X.shape[0], KC_blocks.shape[1]))
    n0 = np.linalg.norm(X, axis=1)
    KC = np.asarray(KC_blocks, dtype=float).reshape(-1, X.shape[1])    # (N m, n)
    m = KC_blocks.shape[1]
    b = max(1, min(int(block), int(max_periods)))
    stack, P = [KC], np.eye(M.shape[0])
    for _ in range(b - 1):
        P = P @ M
        stack.append(KC @ P)
    Mb = P @ M                                                       # M^b
    if not (np.all(np.isfinite(Mb)) and all(np.all(np.isfinite(a)) for a in stack)):
        b, stack, Mb = 1, [KC], M
    KCs = np.concatenate(stack).T                                    # (n, b N m)
    gauge = _tail_gauge(M, KC) if max_periods > b else None
    if gauge is not None:
        P_g, g = gauge
        g_a = g.reshape(-1, m).max(axis=0)                           # (m,) over blocks l
    done = 0
    while done < max_periods:
        if max_periods - done < b:                     # the last, partial block
            b = max_periods - done
            KCs = KCs[:, :b * KC.shape[0]]
            Mb = np.linalg.matrix_power(M, b)
        u = np.abs(X @ KCs).reshape(X.shape[0], -1, m).max(axis=1)
        peak = np.maximum(peak, u)
        X = X @ Mb.T
        done += b
        nx = np.linalg.norm(X, axis=1)
        if not np.all(np.isfinite(nx)) or np.all(nx < tol * n0) or np.any(nx > 1e12 * n0):
            break
        if gauge is not None:
            e = np.sqrt(np.clip(np.einsum("si,ij,sj->s", X, P_g, X), 0.0, None))
            if np.all(e[:, None] * g_a[None, :] * (1.0 + 1e-9) <= peak):
                break
    return peak


@dataclasses.dataclass(frozen=True)
class LoopCheck:
    """The checks of one gain on one model (host side, floats).

    Attributes:
        states: model order 2r.
        rho: spectral radius of ``Phi_tau + Gamma_N K C``.
        quadratic: the cost's quadratic part (tip / J_ref + effort), phase-averaged for
            ``timing = "any"`` (inf when unstable).
        quadratic_bound: its verified Lyapunov bound (None if none).
        open_loop: the same cost of K = 0 on this model.
        peak_voltage: (m,) worst peak |u| [V] over the arrival phases.
        worst_phase: the arrival phase theta [s] (time from the tap's end to the next sample)
            of that peak.
        status: the certificate's status text.
    """

    states: int
    rho: float
    quadratic: float
    quadratic_bound: float | None
    open_loop: float
    peak_voltage: list
    worst_phase: float
    status: str


@partial(quick_jit, static_argnames=("N", "phases"))
def _loop_arrays(ss: StateSpace, tau, K, weights: LossWeights, *, N: int, phases: int):
    """The JAX side of :func:`check_loop` in one compiled call per model size, N and
    phases (op by op it was ~100 small compilations per model size, 6 - 8 s of a
    0.30 m beam's certification at load ~7): the unpadded tau-rate systems, the tap
    state, the open-loop tip Gramian (of ``C_tip / sqrt(J_ref)``), the arrival
    covariance, the start states and phases of the voltage scan, and the per-period
    cost matrices of gain ``K`` (N m, p)."""
    r = ss.omega.shape[0]
    sy = modal_sampled_systems(ss.omega, ss.zeta, ss.B[r:], tau, N)
    x_d = tap_state(ss.omega, ss.zeta, ss.E, weights.r0, weights.tap_duration)
    q = ss.C_tip[0] / jnp.sqrt(weights.tip_reference)
    out = {"Phi_tau": sy.Phi_tau, "Gamma_N": sy.Gamma_N, "x_d": x_d,
           "W_o": open_loop_gramian(ss.omega, ss.zeta, q)}
    if weights.timing != "sample":
        out["Xbar"] = arrival_covariance(ss.omega, ss.zeta, x_d, tau)
        T = float(weights.tap_duration)
        if T > 0:             # the phases no sample of the tap falls in: theta <= tau - T
            lo = jnp.maximum(tau - T, 0.0)
            out["Xbar_clear"] = (lo / tau) * arrival_covariance(
                ss.omega, ss.zeta, x_d, jnp.maximum(lo, 1e-9 * tau))
        out["starts"] = tap_starts(ss, tau, dataclasses.replace(weights, phases=phases))
        out["thetas"] = phase_grid(phases, tau)
    out["W_tip"], out["W_u"] = period_cost(ss, sy, K, weights)
    return out


def _pieces(ss: StateSpace, weights: LossWeights, W_o):
    """The :class:`~jbeam.control.tap_loop.TapPieces` of ``weights``' tap on ``ss``, the
    cost's tip row ``C_tip / sqrt(J_ref)`` and its open-loop Gramian ``W_o``."""
    q = np.asarray(ss.C_tip[0]) / np.sqrt(float(weights.tip_reference))
    return tap_pieces(ss, q, np.asarray(W_o), float(weights.r0),
                      float(weights.tap_duration))


def _tap_model(ss: StateSpace, weights: LossWeights, a: dict):
    """``(TapPieces, open-loop cost)`` of a tap of duration ``T > 0``, the cost counted
    from the tap's start (its tip energy during the tap, then ``x_d^T W_o x_d``)."""
    pieces = _pieces(ss, weights, a["W_o"])
    c_tap, _ = tap_energy(pieces)
    return pieces, c_tap + float(a["x_d"] @ a["W_o"] @ a["x_d"])


def _through_the_tap(pc, open_loop: float, tau: float, N: int, K, weights: LossWeights,
                     a: dict, effort: float):
    """The cost and voltage pieces of a tap of duration ``T > 0`` with the loop acting
    while it pushes (SPEC §17, :mod:`jbeam.control.tap_loop`), the cost counted from the
    tap's start: ``(X, pre, start states, pre-arrival peaks)`` for
    :func:`lyapunov_certificate` and :func:`phase_peaks`.

    Phases with no sample inside the tap (``theta <= tau - T``) are §16's closed form
    over that range (``Xbar_clear``); the others are the loop followed through the tap -
    Gauss-Legendre over theta for the expectation (:func:`straddle_nodes`), and on the
    certification grid for the peaks (the voltages held while the tap pushes, then the
    whole response from the first sample after it)."""
    T = float(weights.tap_duration)
    W_o = a["W_o"]
    X = np.array(a["Xbar_clear"])
    pre = (max(tau - T, 0.0) / tau) * open_loop - _psd_trace(W_o, X)
    thetas, starts = np.asarray(a["thetas"]), np.array(a["starts"])
    inside = inside_samples(thetas, T, tau) >= 1
    th_q, w_q = straddle_nodes(T, tau)
    x0, pre_x, peak_x, _ = straddle_response(pc, tau, N, K,
                                             np.concatenate([th_q, thetas[inside]]),
                                             effort_scale=effort)
    nq = th_q.size
    X = X + np.einsum("s,si,sj->ij", w_q / tau, x0[:nq], x0[:nq])
    pre = pre + float(np.sum(w_q / tau * pre_x[:nq]))
    starts[inside] = x0[nq:]
    pre_peak = np.zeros((thetas.size, peak_x.shape[1]))
    pre_peak[inside] = peak_x[nq:]
    return X, pre, starts, pre_peak


def voltage_starts(ss: StateSpace, tau: float, N: int, weights: LossWeights, *,
                   phases: int = PHASES_CERTIFY) -> np.ndarray:
    """(phases, D, n) delayed start states of the held voltages at the certification
    phases (:func:`jbeam.control.tap_loop.delayed_starts`): ``u_k = K C sum_d M^(k-d)
    X[:, d]``. ``D = 1`` (the arrival states of §16) for an ideal or synchronised tap;
    a tap of duration T > 0 at any instant adds the force's push over the periods whose
    first sample falls inside it (SPEC §17)."""
    # the JAX arrays from check_loop's one compiled call (the same shapes: no new
    # compilation; op by op they were ~100 small compilations per model size)
    K0 = jnp.zeros((int(N) * ss.B.shape[1], ss.C.shape[0]))
    a = _loop_arrays(ss, jnp.asarray(tau, jnp.float64), K0, weights, N=int(N),
                     phases=int(phases))
    if weights.timing == "sample":
        return np.asarray(a["x_d"])[None, None, :]
    clear = np.asarray(a["starts"])
    if not weights.tap_duration > 0:
        return clear[:, None, :]
    return delayed_starts(_pieces(ss, weights, a["W_o"]), float(tau), int(N),
                          np.asarray(a["thetas"]), clear, np.asarray(a["Phi_tau"]))


def check_loop(ss: StateSpace, tau: float, N: int, K, weights: LossWeights, *,
               phases: int = PHASES_CERTIFY) -> LoopCheck:
    """Stability, cost (with its certificate) and worst-phase peak voltage of gain K on
    the model ``ss`` (reduced or full order), for the tap and timing of ``weights``.

    The arrival phases are ``theta_j = j tau / phases`` (``theta`` the time from the
    tap's end to the next sample; ``theta = 0`` included) for ``timing = "any"``;
    ``theta = 0`` alone for ``"sample"``. A tap of duration T > 0 at any instant is
    followed through the loop where samples fall inside it (SPEC §17,
    :func:`_through_the_tap`): the cost is counted from the tap's start (the open loop's
    too), its expectation over theta is exact, and the peak covers the voltages held
    while the tap still pushes. Host side; NumPy/SciPy except the closed-form sampling
    and Gramians.
    """
    K = np.asarray(K, dtype=float)
    r = ss.omega.shape[0]
    m, p = ss.B.shape[1], ss.C.shape[0]
    a = {k: np.asarray(v) for k, v in _loop_arrays(
        ss, jnp.asarray(tau, jnp.float64), jnp.asarray(K), weights, N=int(N),
        phases=int(phases)).items()}
    M = a["Phi_tau"] + a["Gamma_N"] @ K @ np.asarray(ss.C)
    rho = spectral_radius(M)
    J = float(weights.tip_reference)
    V = float(weights.voltage_limit)
    W_o, x_np = a["W_o"], a["x_d"]
    open_loop = float(x_np @ W_o @ x_np)
    pre_peak = None
    W_tip, W_u = a["W_tip"], a["W_u"]
    effort = float(weights.effort_weight) / (V**2 * float(weights.effort_time))
    if weights.timing == "sample":
        X, pre, starts, thetas = np.outer(x_np, x_np), 0.0, x_np[None, :], np.zeros(1)
    elif weights.tap_duration > 0:
        pieces, open_loop = _tap_model(ss, weights, a)
        thetas = a["thetas"]
        if rho < 1:
            X, pre, starts, pre_peak = _through_the_tap(pieces, open_loop, tau, N, K,
                                                        weights, a, effort)
    else:
        X = a["Xbar"]
        pre = open_loop - _psd_trace(W_o, X)      # both PSD: no cancellation
        starts, thetas = a["starts"], a["thetas"]
    if not rho < 1:
        return LoopCheck(states=2 * r, rho=rho, quadratic=float("inf"), quadratic_bound=None,
                         open_loop=open_loop, peak_voltage=[float("inf")] * m,
                         worst_phase=0.0, status="unstable")
    W = W_tip / J + effort * W_u
    bound, exact, status = lyapunov_certificate(M, W, X, pre=pre)
    peaks = phase_peaks(M, K.reshape(N, m, p) @ np.asarray(ss.C), starts)
    if pre_peak is not None:
        peaks = np.maximum(peaks, pre_peak)
    j = int(np.argmax(peaks.max(axis=1)))
    return LoopCheck(states=2 * r, rho=rho, quadratic=exact, quadratic_bound=bound,
                     open_loop=open_loop, peak_voltage=peaks[j].tolist(),
                     worst_phase=float(thetas[j]), status=status)


def tap_words(weights: LossWeights) -> str:
    """The tap of ``weights`` in words (``"a 0.0001 N s tip tap of 0.5 ms"``)."""
    r0 = float(weights.r0)
    return (f"a {r0:g} N s tip tap" + (f" of {1e3 * float(weights.tap_duration):g} ms"
                                        if weights.tap_duration else ""))


def loop_reasons(c: LoopCheck, model: str, weights: LossWeights, *, certificate: bool,
                 below_open_loop: bool, label: str = "") -> list[str]:
    """The one gate of a gain on one model: the reasons it fails (empty: it passes).

    Gates: Schur stable (nothing else is checked on an unstable loop); the worst-phase
    peak |u| over the whole response within ``weights.voltage_limit``; with
    ``below_open_loop`` the exact cost finite, nonnegative and below the open loop's;
    with ``certificate`` a verified Lyapunov bound of the cost not below the exact value.
    ``model`` names the model in the reasons, ``label`` (a family member) prefixes them.
    """
    pre = f"{label}: " if label else ""
    V = float(weights.voltage_limit)
    if not c.rho < 1:
        return [f"{pre}unstable on the {model}: rho = {c.rho:.6g}"]
    out = []
    peak = max(c.peak_voltage)
    if not peak <= V:
        at = (f" when the tap ends {1e3 * c.worst_phase:.4g} ms before a sample"
              if weights.timing == "any" else "")
        out.append(f"{pre}peak actuator voltage {peak:.4g} V on the {model} exceeds the "
                   f"limit {V:g} V for {tap_words(weights)}{at}")
    if below_open_loop:
        when = ("landing at any instant" if weights.timing == "any"
                else "landing on a sampling instant")
        if not 0 <= c.quadratic:
            out.append(f"{pre}the cost on the {model} could not be evaluated reliably "
                       f"(exact {c.quadratic:.4g})")
        elif not c.quadratic < c.open_loop:
            out.append(f"{pre}on the {model} the cost {c.quadratic:.4g} is not below the "
                       f"open loop's {c.open_loop:.4g} ({when})")
    if certificate:
        if c.quadratic_bound is None:
            out.append(f"{pre}no Lyapunov certificate of the cost on the {model} "
                       f"({c.status})")
        elif c.quadratic_bound < c.quadratic * (1 - 1e-9):
            out.append(f"{pre}Lyapunov bound {c.quadratic_bound:.6g} below the exact cost "
                       f"{c.quadratic:.6g} on the {model}")
    return out


def feasible(c: LoopCheck, weights: LossWeights) -> bool:
    """Stable and within the voltage limit over the whole response (the gain solver's
    test of a start; certification gates more)."""
    return bool(c.rho < 1 and max(c.peak_voltage) <= float(weights.voltage_limit))
