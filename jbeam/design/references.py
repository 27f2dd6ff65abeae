"""Reference designs the optimizer is measured against (host side).

* :func:`lqr_bound` - full-state LQR at the Delta rate on the loss's own quadratic
  weights: a lower bound on the quadratic part of the loss of *any* POF gain with the
  same layout, tau and N (POF is a restricted Delta-rate controller);
  :func:`voltage_limited_lqr_bound` - the same with its control weight raised until its
  worst-phase peak voltage fits the limit.
* :func:`lq_optimal_gain` - LQ-optimal periodic output feedback: gradient descent on K
  itself (Varga & Pieters, Automatica 34 (1998) 477-481; cf. PeriodicSystems.jl
  ``pdlqofc``), on jbeam's loss, voltage penalty included.
* :func:`discrete_layouts`, :func:`random_layout_params` - brute force and random search.
"""

from __future__ import annotations

import itertools
from functools import partial

import jax
import jax.numpy as jnp
import numpy as np
import optax
import scipy.linalg as sl

from jbeam.compilation_cache import quick_jit
from jbeam.control.arrival import arrival_covariance, arrival_states, open_loop_gramian, tap_state
from jbeam.control.discretise import modal_sampled_systems
from jbeam.design.loop import phase_peaks
from jbeam.design.objective import LossWeights, closed_loop_loss, pad_gain, tip_quadrature
from jbeam.model.statespace import StateSpace

__all__ = ["lqr_bound", "voltage_limited_lqr_bound", "lq_optimal_gain", "discrete_layouts",
           "optax_promotion"]


def optax_promotion():
    """optax mixes its int32 step count with floats; allow that even under strict
    dtype promotion (which the tests turn on to catch float32 leaks in jbeam itself)."""
    return jax.numpy_dtype_promotion("standard")


def _lqr_weights(ss: StateSpace, tau: float, N: int, weights: LossWeights):
    """Delta-rate systems and the stage weights ``(Phi, Gamma, Q, S, R)`` of the loss's
    quadratic part (tip on its Gauss rule, effort), normalised by ``tip_reference``."""
    r = ss.omega.shape[0]
    Delta = tau / N
    sy = modal_sampled_systems(ss.omega, ss.zeta, ss.B[r:], tau, N)
    a, g, wq = (np.asarray(v) for v in tip_quadrature(ss, Delta, weights.quadrature))
    J = float(weights.tip_reference)
    Q = (a.T * wq) @ a / J
    S = (a.T * wq) @ g / J
    m = g.shape[1]
    R = (g.T * wq) @ g / J + float(weights.effort_weight) * Delta / (
        float(weights.voltage_limit) ** 2 * float(weights.effort_time)) * np.eye(m)
    return np.asarray(sy.Phi), np.asarray(sy.Gamma), Q, S, R


@partial(quick_jit, static_argnames=("duration",))
def _averaging_terms(omega, zeta, E, q, r0, duration, Delta):
    """The tap's state ``x_d``, the open-loop output Gramian ``W_o`` of the tip row ``q``
    and the arrival covariance ``X`` over a Delta step: one compiled call (op by op, the
    first ``lqr_bound`` of a process compiled ~100 small kernels, ~3.5 s)."""
    x_d = tap_state(omega, zeta, E, r0, duration)
    return (x_d, open_loop_gramian(omega, zeta, q),
            arrival_covariance(omega, zeta, x_d, Delta))


def _averaging(ss: StateSpace, tau: float, N: int, weights: LossWeights):
    """``P -> x0^T P x0`` for a tap on a sample, else its phase average within a Delta
    step (the state-feedback loop's own sampling period, SPEC §16); the terms that do
    not depend on P computed once."""
    q = jnp.asarray(ss.C_tip)[0] / np.sqrt(float(weights.tip_reference))
    x_d, W_o, X = (np.asarray(v) for v in _averaging_terms(
        ss.omega, ss.zeta, ss.E, q, float(weights.r0), float(weights.tap_duration),
        tau / N))
    if weights.timing == "sample":
        return lambda P: float(x_d @ P @ x_d)
    return lambda P: float(x_d @ W_o @ x_d + np.sum((P - W_o) * X))


def lqr_bound(ss: StateSpace, tau: float, N: int, weights: LossWeights) -> float:
    """Full-state Delta-rate LQR cost ``x0^T P x0`` with the loss's quadratic weights.

    The stage cost of one held Delta interval is the loss's tip integral on the same
    Gauss rule plus its effort term, ``[x; u]^T [[Q, S], [S^T, R]] [x; u]``; the discrete
    Riccati equation gives the optimum over all Delta-held inputs, so it bounds
    ``terms["quadratic"]`` of every POF design on this layout, tau and N from below.
    With ``timing = "any"`` the tap lands uniformly within a Delta step of that
    state-feedback loop (its own sampling period), the phase-averaged cost of SPEC §16
    with ``Xbar`` over ``[0, Delta]``: a floor for POF, whose first sample can come up to
    tau after the tap. No voltage limit: see :func:`voltage_limited_lqr_bound`.
    """
    Phi, Gam, Q, S, R = _lqr_weights(ss, tau, N, weights)
    P = sl.solve_discrete_are(Phi, Gam, Q, R, s=S)
    return _averaging(ss, tau, N, weights)(P)


def voltage_limited_lqr_bound(ss: StateSpace, tau: float, N: int, weights: LossWeights,
                              *, phases: int = 64, bisections: int = 30) -> dict:
    """The Delta-rate full-state LQR with its control weight raised until its worst-phase
    peak voltage fits the limit (SPEC §16's voltage-limited floor), host.

    The LQR of :func:`lqr_bound` with ``R`` scaled by ``c >= 1`` (bisection on
    ``log c``) gives a gain F_c; its peak ``|u|`` over ``phases`` arrival phases within a
    Delta step and the whole response (:func:`jbeam.design.loop.phase_peaks`) falls
    as c grows. The cost of F_c is evaluated with the *loss's* weights (``c = 1``), by
    a discrete Lyapunov equation. Not a strict bound for every voltage-limited
    controller (a saturating one could do better), but the floor SPEC §16 asks
    ``quadratic_over_lqr`` to be measured against.

    Returns a dict: ``cost`` (phase-averaged quadratic cost of F_c), ``scale`` (c),
    ``peak_voltage_V``, ``unlimited`` (the :func:`lqr_bound` value).
    """
    Phi, Gam, Q, S, R = _lqr_weights(ss, tau, N, weights)
    V = float(weights.voltage_limit)
    averaged = _averaging(ss, tau, N, weights)
    x_d = tap_state(ss.omega, ss.zeta, ss.E, float(weights.r0), float(weights.tap_duration))
    starts = (np.asarray(x_d)[None, :] if weights.timing == "sample" else
              np.asarray(arrival_states(ss.omega, ss.zeta, x_d, tau / N, phases)))

    def design(c):
        P = sl.solve_discrete_are(Phi, Gam, Q, c * R, s=S)
        F = np.linalg.solve(c * R + Gam.T @ P @ Gam, Gam.T @ P @ Phi + S.T)
        Mc = Phi - Gam @ F
        peak = float(phase_peaks(Mc, -F[None], starts).max())
        # the cost of u = -F x with the loss's own weights (c = 1)
        Wc = Q - S @ F - F.T @ S.T + F.T @ R @ F
        Pc = sl.solve_discrete_lyapunov(Mc.T, Wc)
        return peak, averaged(Pc)

    peak, cost = design(1.0)
    out = {"unlimited": lqr_bound(ss, tau, N, weights), "scale": 1.0,
           "peak_voltage_V": peak, "cost": cost}
    if peak <= V:
        return out
    lo, hi = 0.0, 1.0                                   # log10 c: lo infeasible, hi ?
    while design(10.0 ** hi)[0] > V:
        lo, hi = hi, hi + 2.0
        if hi > 40:
            raise ValueError(f"the LQR peak stays above {V:g} V for any control weight")
    for _ in range(bisections):
        mid = 0.5 * (lo + hi)
        if design(10.0 ** mid)[0] > V:
            lo = mid
        else:
            hi = mid
    peak, cost = design(10.0 ** hi)
    return {**out, "scale": 10.0 ** hi, "peak_voltage_V": peak, "cost": cost}


@jax.jit
def _loss_and_grad_K(Kt, scale, ss, sy, N, weights, centres, patch_length):
    f = lambda k: closed_loop_loss(ss, sy, k * scale, weights, centres, patch_length, N)[0]
    return jax.value_and_grad(f)(Kt)


def lq_optimal_gain(ss: StateSpace, tau: float, N: int, weights: LossWeights, K0, *,
                    steps: int = 300, learning_rate: float = 0.03, centres=None,
                    patch_length=None, n_max: int | None = None) -> tuple[np.ndarray, list]:
    """LQ-optimal POF gain by Adam on K (in units of ``max|K0|``), from ``K0``.

    The gain is padded to ``n_max`` blocks (default N) so one compilation serves every
    N <= n_max (padded blocks have zero gradient and stay zero). Returns the best gain
    met, (N m, p), and the loss history.
    """
    r, m = ss.omega.shape[0], ss.B.shape[1]
    n_max = N if n_max is None else max(n_max, N)
    sy = modal_sampled_systems(ss.omega, ss.zeta, ss.B[r:], jnp.asarray(tau, jnp.float64),
                               jnp.asarray(N), n_max=n_max)
    scale = float(np.max(np.abs(K0))) or 1.0
    # a single dummy centre has no overlap: the term vanishes without centres
    c = jnp.asarray([0.0]) if centres is None else jnp.asarray(centres)
    lp = jnp.asarray(1.0 if patch_length is None else patch_length, dtype=jnp.float64)
    opt = optax.adam(learning_rate)
    Kt = pad_gain(np.asarray(K0) / scale, N, n_max, m)
    with optax_promotion():
        st = opt.init(Kt)
    best, best_K, hist = np.inf, np.asarray(K0), []
    for _ in range(steps):
        loss, g = _loss_and_grad_K(Kt, scale, ss, sy, jnp.asarray(N), weights, c, lp)
        loss = float(loss)
        if not np.isfinite(loss):
            break
        hist.append(loss)
        if loss < best:
            best, best_K = loss, np.asarray(Kt)[:N * m] * scale
        with optax_promotion():
            up, st = opt.update(g, st, Kt)
            Kt = optax.apply_updates(Kt, up)
    return best_K, hist


def discrete_layouts(n_elements: int, m: int = 2, p: int = 2):
    """Every placement of m actuators and p sensors on distinct elements (unordered
    within each kind), as ``(actuators, sensors)`` lists of 1-based element numbers."""
    for act in itertools.combinations(range(1, n_elements + 1), m):
        rest = [e for e in range(1, n_elements + 1) if e not in act]
        for sen in itertools.combinations(rest, p):
            yield list(act), list(sen)
