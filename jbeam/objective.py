"""The differentiable design loss, documented in one place (SPEC §10).

For a design (patch centres, injection-pole damping targets, optionally log tau) the
pipeline is FE -> modes -> state space -> tau/delta systems -> parametric G -> surrogate
K_mu -> closed loop ``M = Phi_tau + Gamma_N K C`` -> loss. The same closed-loop loss is
evaluated with a certified (LMI) K and a robust G at fixed points.

Quadratic costs have closed forms, so nothing is time-stepped. With ``x_k = x(k tau)``
and every grid state of a period linear in ``x_k`` (``x_{k,l,q} = T_{l,q} x_k`` on the
grid ``delta = Delta / s``), an impulse ``x_0 = E r0`` gives

    J = sum_k x_k^T W x_k = x_0^T P x_0,   P = M^T P M + W   (discrete Lyapunov)

which is the infinite-horizon limit of the simulated sums of :mod:`jbeam.simulate`
(same grid). The loss, every term dimensionless::

    loss = J_tip / J_ref                                  tip-displacement energy
         + effort_weight  * J_u / (V_lim^2 tau)            control energy
         + voltage_weight * mean(relu(|u| / V_lim - 1)^2)  soft voltage limit
         + overlap_weight * sum_{i<j} (overlap_ij / l_p)^2 patch overlap
         + rho_weight * softplus(k (rho - rho_max)) / k    spectral-radius barrier

``J_ref`` is the open-loop tip energy of the reference design (so 1 = no better than
open loop). ``|u|`` are the held voltages of the first ``voltage_periods`` periods
(where the impulse response peaks). ``rho`` is estimated smoothly and GPU-friendly as
``||M^(2^j)||^(1/2^j)`` by repeated normalised squaring (an upper bound that converges
to the spectral radius). Where ``rho >= 1`` the Lyapunov sum diverges and the loss is
the barrier plus a constant.

Defaults (:class:`LossWeights`): a light tap ``r0 = 1e-4 N s``; ``V_lim = 200 V`` (a
common PZT drive limit); ``effort_weight = 1e-2`` and ``voltage_weight = 1`` so that
effort matters but tip energy leads within the limit; ``overlap_weight = 10`` (two
fully overlapping patches cost 10, more than any performance gain); barrier at
``rho_max = 0.999`` with sharpness ``k = 200``.
"""

from __future__ import annotations

import dataclasses
from typing import Any

import jax
import jax.numpy as jnp

from jbeam.config import Config, Patches
from jbeam.discretise import SampledSystems, sampled_systems, zoh
from jbeam.injection import parametric_injection_gain
from jbeam.pof import pof_gain_surrogate
from jbeam.pytree import pytree_dataclass, static_field
from jbeam.statespace import StateSpace, build_state_space

__all__ = ["LossWeights", "DesignParams", "closed_loop_loss", "design_loss",
           "params_from_config", "config_from_params", "smooth_spectral_radius",
           "lyapunov_sum", "grid_weight", "overlap_penalty", "calibrated_weights"]


@pytree_dataclass
class LossWeights:
    """Weights and limits of the design loss (see the module docstring)."""

    r0: Any = 1e-4
    voltage_limit: Any = 200.0
    effort_weight: Any = 1e-2
    voltage_weight: Any = 1.0
    overlap_weight: Any = 10.0
    rho_weight: Any = 1.0
    rho_max: Any = 0.999
    rho_sharpness: Any = 200.0
    tip_reference: Any = 1.0
    substeps: int = static_field(default=2)
    voltage_periods: int = static_field(default=4)
    mu: float = static_field(default=1e-12)


@pytree_dataclass
class DesignParams:
    """What the optimiser trains, unconstrained (optax keeps params apart from state).

    Attributes:
        actuator: (m,) raw actuator positions; centre = lo + (hi - lo) sigmoid(raw).
        sensor: (p,) raw sensor positions, same squashing.
        damping: (r,) raw damping targets; zeta = sigmoid(raw) in (0, 1).
        log_tau: log of the sampling interval [log s].
    """

    actuator: Any
    sensor: Any
    damping: Any
    log_tau: Any


def _bounds(config: Config):
    lp = config.patches.length
    return lp / 2, config.beam.length - lp / 2


def params_from_config(config: Config) -> DesignParams:
    """The unconstrained parameters that reproduce ``config``'s centres, targets and tau."""
    lo, hi = _bounds(config)
    logit = lambda p: jnp.log(p) - jnp.log1p(-p)
    frac = lambda x: jnp.clip((jnp.asarray(x, float) - lo) / (hi - lo), 1e-6, 1 - 1e-6)
    return DesignParams(actuator=logit(frac(config.patches.actuator_centres)),
                        sensor=logit(frac(config.patches.sensor_centres)),
                        damping=logit(jnp.asarray(config.control.target_damping, float)),
                        log_tau=jnp.log(jnp.asarray(config.control.tau, float)))


def config_from_params(params: DesignParams, base: Config, *, smoothing: float | None = None
                       ) -> Config:
    """``base`` with the centres, targets and tau that ``params`` encode (traceable)."""
    lo, hi = _bounds(base)
    sq = lambda raw: lo + (hi - lo) * jax.nn.sigmoid(raw)
    patches = Patches(sq(params.actuator), sq(params.sensor), base.patches.length,
                      base.patches.smoothing if smoothing is None else smoothing)
    control = dataclasses.replace(base.control, tau=jnp.exp(params.log_tau),
                                  target_damping=jax.nn.sigmoid(params.damping))
    return dataclasses.replace(base, patches=patches, control=control)


def smooth_spectral_radius(M, squarings: int = 14):
    """``||M^(2^j)||_F^(1/2^j)``, j = ``squarings``: a smooth upper bound on rho(M)."""
    A = M
    log_scale = jnp.zeros((), M.dtype)
    for _ in range(squarings):
        nrm = jnp.linalg.norm(A)
        A = A / nrm
        log_scale = 2.0 * (log_scale + jnp.log(nrm))
        A = A @ A
    return jnp.exp((log_scale + jnp.log(jnp.linalg.norm(A))) / 2.0**squarings)


def lyapunov_sum(M, W):
    """P with ``P = M^T P M + W`` (Kronecker solve; n is small). Needs rho(M) < 1.

    ``W`` may be (n, n) or a stack (k, n, n) solved with one factorisation.
    """
    n = M.shape[0]
    lhs = jnp.eye(n * n, dtype=M.dtype) - jnp.kron(M.T, M.T)
    rhs = W.reshape(-1, n * n).T
    return jnp.linalg.solve(lhs, rhs).T.reshape(W.shape)


def grid_weight(ss: StateSpace, sy: SampledSystems, K, Q, substeps: int):
    """W with ``sum_{l,q} delta x_{k,l,q}^T Q x_{k,l,q} = x_k^T W x_k`` over one period.

    ``x_{k,l,q}`` is the state at ``k tau + l Delta + q delta`` under POF gain K;
    the grid and sums match :func:`jbeam.simulate.simulate_pof` with ``substeps``.
    """
    N = sy.N
    m, p = ss.B.shape[1], ss.C.shape[0]
    K_l = K.reshape(N, m, p)
    delta = sy.tau / (N * substeps)
    Phi_d, Gam_d = zoh(ss.A, ss.B, delta)
    n = ss.A.shape[0]
    T = jnp.eye(n, dtype=ss.A.dtype)
    W = jnp.zeros((n, n), ss.A.dtype)
    for l in range(N):
        KC = K_l[l] @ ss.C
        Tq, Gq = T, jnp.zeros_like(Gam_d)
        for _ in range(substeps):
            X = Tq + Gq @ KC
            W = W + X.T @ Q @ X
            Tq, Gq = Phi_d @ Tq, Phi_d @ Gq + Gam_d
        T = sy.Phi @ T + sy.Gamma @ KC
    return W * delta


def overlap_penalty(centres, length):
    """sum over pairs of (overlap / l_p)^2 for patches of one length (any count)."""
    c = jnp.atleast_1d(centres)
    d = jnp.abs(c[:, None] - c[None, :])
    o = jax.nn.relu(length - d) / length
    iu = jnp.triu_indices(c.shape[0], 1)
    return jnp.sum(o[iu] ** 2)


def closed_loop_loss(ss: StateSpace, sy: SampledSystems, K, weights: LossWeights,
                     centres=None, patch_length=None):
    """The design loss for a given gain K; returns (loss, dict of its terms).

    Args:
        ss: modal state space; sy: its tau/delta systems (with ``tau`` attached).
        K: (N m, p) POF gain [V/V] (surrogate or certified).
        weights: :class:`LossWeights`.
        centres, patch_length: all patch centres [m] and l_p for the overlap term.
    """
    M = sy.Phi_tau + sy.Gamma_N @ K @ ss.C
    rho = smooth_spectral_radius(M)
    x0 = ss.E[:, 0] * weights.r0
    Q_tip = ss.C_tip.T @ ss.C_tip
    W_tip = grid_weight(ss, sy, K, Q_tip, weights.substeps)
    Delta = sy.tau / sy.N
    W_u = Delta * ss.C.T @ K.T @ K @ ss.C
    stable = rho < 1.0
    M_safe = jnp.where(stable, M, 0.5 * M / rho)
    # one factorisation for both sums (two batched solves in one graph have hung the
    # XLA CPU runtime at batch >= 160 where one did not)
    P_tip, P_u = lyapunov_sum(M_safe, jnp.stack([W_tip, W_u]))
    J_tip, J_u = x0 @ P_tip @ x0, x0 @ P_u @ x0
    # held voltages over the first periods
    N = sy.N
    m, p = ss.B.shape[1], ss.C.shape[0]
    xs = [x0]
    for _ in range(weights.voltage_periods - 1):
        xs.append(M @ xs[-1])
    u = jnp.stack([(K.reshape(N, m, p) @ (ss.C @ x)) for x in xs])     # (P, N, m)
    volt = jnp.mean(jax.nn.relu(jnp.abs(u) / weights.voltage_limit - 1.0) ** 2)
    k = weights.rho_sharpness
    barrier = jax.nn.softplus(k * (rho - weights.rho_max)) / k
    overlap = (jnp.zeros((), M.dtype) if centres is None
               else overlap_penalty(centres, patch_length))
    terms = {
        "tip": J_tip / weights.tip_reference,
        "effort": weights.effort_weight * J_u / (weights.voltage_limit**2 * sy.tau),
        "voltage": weights.voltage_weight * volt,
        "overlap": weights.overlap_weight * overlap,
        "barrier": weights.rho_weight * barrier,
    }
    total = terms["tip"] + terms["effort"] + terms["voltage"] + terms["overlap"] \
        + terms["barrier"]
    total = jnp.where(stable, total, 1e3 + terms["barrier"] + terms["overlap"])
    aux = {**terms, "rho": rho, "J_tip": J_tip, "J_u": J_u,
           "peak_u": jnp.max(jnp.abs(u)), "loss": total}
    return total, aux


def design_loss(params: DesignParams, base: Config, weights: LossWeights, *,
                free_vectors=None, train_tau: bool = False):
    """The full differentiable pipeline: params -> loss (and its terms).

    Args:
        params: :class:`DesignParams`.
        base: the fixed part of the design (materials, mesh, N, patch length, smoothing).
        weights: :class:`LossWeights`.
        free_vectors: optional (p, r) f_i of the parametric G (trained or fixed).
        train_tau: if False, tau is ``base.control.tau`` and ``params.log_tau`` is ignored.
    """
    config = config_from_params(params, base)
    if not train_tau:
        config = dataclasses.replace(config, control=dataclasses.replace(
            config.control, tau=base.control.tau))
    ss = build_state_space(config)
    tau = config.control.tau
    sy = sampled_systems(ss.A, ss.B, tau, config.control.N)
    G = parametric_injection_gain(sy.Phi_tau, ss.C, ss.omega, ss.zeta,
                                  config.control.target_damping, tau, free_vectors)
    K = pof_gain_surrogate(sy.Gamma_N, G, weights.mu)
    centres = jnp.concatenate([config.patches.actuator_centres,
                               config.patches.sensor_centres])
    return closed_loop_loss(ss, sy, K, weights, centres, config.patches.length)


def calibrated_weights(base: Config, weights: LossWeights | None = None) -> LossWeights:
    """``weights`` with ``tip_reference`` = the open-loop tip energy of ``base`` (host)."""
    weights = weights or LossWeights()
    ss = build_state_space(base)
    sy = sampled_systems(ss.A, ss.B, base.control.tau, base.control.N)
    K0 = jnp.zeros((base.control.N * ss.B.shape[1], ss.C.shape[0]), ss.A.dtype)
    _, aux = closed_loop_loss(ss, sy, K0, dataclasses.replace(weights, tip_reference=1.0))
    return dataclasses.replace(weights, tip_reference=float(aux["J_tip"]))
