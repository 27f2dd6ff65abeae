"""The design loss - the one quantity the optimizer descends and certification bounds.

Pipeline (all ``jax.numpy``, differentiable): design variables -> FE -> modes -> modal
state space -> closed-form tau/delta systems
(:func:`jbeam.control.discretise.modal_sampled_systems`)
-> gain K -> closed loop ``M = Phi_tau + Gamma_N K C`` -> loss. The gain is an argument:

* the **deployed gain** (``design_loss(..., K=K)``): K optimized directly on this loss
  by :mod:`jbeam.design.gains`, held with its gradient stopped. At a K stationary for
  the loss the gradient in the design variables is that of the optimized loss (the
  envelope theorem), so what :class:`jbeam.design.problem.DesignProblem` and the
  optimizer descend is the value :func:`jbeam.design.certify.certify` computes for the
  same design, up to the voltage limit (a penalty here, an exact constraint there);
* the paper's route (``K=None``): the injection gain G by eigenstructure assignment at
  the trained poles and the least-norm ``Gamma_N K = G``
  (:func:`jbeam.control.pof.pof_gain_surrogate`) - kept for studies of that route; the
  LMI gain is one start of the gain solver at certification.

The loss. A tip impulse ``r0`` [N s] gives ``x_0 = E r0``; the POF loop holds
``u(t) = K_l y(k tau)`` on sub-interval l of period k. With ``J_ref`` the open-loop tip
energy of the *reference* design (exact, from the continuous Lyapunov equation; a fixed
number per run), ``V_lim`` the drive limit and ``t_ref`` a fixed time::

    loss = int w_tip(t)^2 dt / J_ref                           tip energy      [1]
         + effort_weight * int u^T u dt / (V_lim^2 t_ref)       control energy  [1]
         + voltage_weight * sum_{k,l,j} relu(|u_klj| / (margin V_lim) - 1)^2
         + overlap_weight * sum_{i<j} (overlap_ij / l_p)^2      patch overlap
         + rho_weight * softplus(s (rho - rho_max)) / s          stability barrier

Both integrals run over ``[0, inf)`` and are exact up to a Gauss-Legendre rule with
``quadrature`` nodes on every sub-interval (the state at a node is the closed-form ZOH
response, so no time step enters): ``int = x_0^T P x_0`` with ``P = M^T P M + W`` (a
discrete Lyapunov equation) and ``W`` the per-period cost of the state at the sampling
instant - for a tap on a sampling instant (``timing = "sample"``, the paper's); for a
tap at any instant (``timing = "any"``, the default) the expectation over the arrival
phase, ``x_d^T W_o x_d + tr((P - W_o) Xbar)`` (:func:`arrival_cost`, SPEC §16), and the
voltage term takes the worst of ``phases`` arrival phases. Nothing is normalised by tau, N or
the mesh, so the loss compares designs with
different tau, N and meshes on one scale. The voltage term is the exact-penalty form of
the constraint ``|u| <= V_lim`` on the held voltages of the first ``voltage_periods``
periods (24 by default: with velocity sensors the voltage can peak several periods
after the impulse); ``margin < 1`` keeps the certified peak,
checked over the whole response, inside the limit. ``rho`` is a smooth upper bound of the
spectral radius (:func:`smooth_spectral_radius`); where ``rho >= 1`` the integrals
diverge and the loss is :data:`LOSS_CAP` (``1e3``) plus the barrier. The quadratic part
(tip + effort) is what :func:`jbeam.design.references.lqr_bound` bounds from below.

Design variables (:class:`DesignParams`, unconstrained; bounds in :class:`DesignSpace`):
patch centres squashed into the beam; for each *designed* mode (see
:func:`jbeam.control.pof_design.designed_modes`; the others keep their open-loop poles) the damping
``zeta = zeta_open + (1 - zeta_open) sigmoid(raw)`` - never below the open loop - and the
frequency ratio ``exp(log(ratio_max) tanh(raw))``; ``tau`` log-uniformly squashed into
``[tau_min, tau_max]``. N is an integer argument (traced, ``<= n_max``), not a parameter.
The free vectors f_i of the eigenstructure assignment are the default ones (each mode's
velocity output column) and are not trained.
"""

from __future__ import annotations

import dataclasses
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
import scipy.linalg as sl

from jbeam.compilation_cache import quick_jit
from jbeam.config import Config, Patches
from jbeam.control.arrival import (
    PHASES_GRADIENT,
    arrival_covariance,
    arrival_states,
    open_loop_gramian,
    tap_state,
)
from jbeam.control.discretise import SampledSystems, modal_sampled_systems, modal_transition
from jbeam.control.injection import eigenstructure_gain, injection_poles, open_loop_left_vectors
from jbeam.control.pof import pof_gain_surrogate
from jbeam.control.pof_design import designed_modes, placeable_modes
from jbeam.errors import ConfigError
from jbeam.linalg import small_matmul
from jbeam.model.statespace import StateSpace, build_state_space
from jbeam.pytree import pytree_dataclass, static_field

__all__ = ["LossWeights", "DesignParams", "DesignSpace", "closed_loop_loss", "design_loss",
           "gain_loss", "pad_gain",
           "params_from_config", "config_from_params", "smooth_spectral_radius",
           "lyapunov_sum", "period_cost", "period_quadrature", "PeriodQuadrature",
           "tip_quadrature", "overlap_penalty",
           "calibrated_weights", "open_loop_tip_energy", "arrival_cost",
           "held_voltages", "held_outputs", "apply_gain", "voltage_penalty", "output_rows",
           "tap_starts", "default_space",
           "decode", "candidate_config", "surrogate_gain", "LossPrecomputed", "loss_precompute",
           "LOSS_CAP"]

#: the loss of :func:`closed_loop_loss` where its smooth bound on rho reaches 1 (plus the
#: barrier and overlap terms): the loss's cap, not a cost
LOSS_CAP = 1e3


@pytree_dataclass
class LossWeights:
    """Weights, limits and references of the design loss (see the module docstring).

    Attributes:
        r0: tip impulse [N s] (``config.disturbance_impulse``).
        voltage_limit: V_lim [V] (``config.voltage_limit``).
        tip_reference: J_ref [m^2 s], open-loop tip energy of the reference design.
        effort_weight: weight of the control energy.
        effort_time: t_ref [s] of the control-energy normalisation (fixed).
        voltage_weight: weight of the voltage-limit penalty.
        voltage_margin: the penalty acts above ``margin * V_lim``.
        overlap_weight, rho_weight, rho_max, rho_sharpness: see the module docstring.
        quadrature: Gauss-Legendre nodes per sub-interval (static).
        voltage_periods: periods whose held voltages enter the penalty (static).
        mu: regularisation of the least-norm surrogate K (static).
        timing: ``"any"`` (the tap lands at a uniformly distributed instant of the output
            period: phase-averaged cost, voltage over ``phases`` arrival phases) or
            ``"sample"`` (exactly on a sampling instant, the paper's) (static).
        tap_duration: half-sine tap duration [s], 0 = ideal impulse (static).
        phases: arrival phases ``j tau / phases`` of the voltage term (static).
    """

    r0: Any = 1e-4
    voltage_limit: Any = 200.0
    tip_reference: Any = 1.0
    effort_weight: Any = 1e-2
    effort_time: Any = 0.01
    voltage_weight: Any = 100.0
    voltage_margin: Any = 0.97
    overlap_weight: Any = 10.0
    rho_weight: Any = 1.0
    rho_max: Any = 0.999
    rho_sharpness: Any = 200.0
    quadrature: int = static_field(default=8)
    voltage_periods: int = static_field(default=24)
    mu: float = static_field(default=1e-12)
    timing: str = static_field(default="any")
    tap_duration: float = static_field(default=0.0)
    phases: int = static_field(default=PHASES_GRADIENT)


@pytree_dataclass
class DesignParams:
    """What the optimizer trains, unconstrained (optax keeps params apart from state).

    Attributes:
        actuator: (m,) raw actuator positions; centre = lo + (hi - lo) sigmoid(raw).
        sensor: (p,) raw sensor positions, same squashing.
        damping: (r,) raw pole damping; zeta = zeta_open + (1 - zeta_open) sigmoid(raw).
        log_tau: raw sampling interval; tau log-uniform in [tau_min, tau_max].
        frequency: (r,) raw pole frequency ratios (None = 1).
    """

    actuator: Any
    sensor: Any
    damping: Any
    log_tau: Any
    frequency: Any = None


@pytree_dataclass
class DesignSpace:
    """Bounds and static choices of the design variables.

    Attributes:
        tau_min, tau_max: bounds of tau [s].
        ratio_max: pole frequency ratios lie in [1/ratio_max, ratio_max].
        designed: 0-based designed modes (static tuple): their poles are trained.
        placed: 0-based modes in the pole placement (static, a superset of ``designed``);
            placed modes that are not designed keep their open-loop poles, the others
            (overdamped, vanished) get zero rows of G.
        n_max: width of the padded Gamma_N (static): N may be any integer <= n_max.
    """

    tau_min: Any
    tau_max: Any
    ratio_max: Any = 2.0
    designed: tuple[int, ...] = static_field(default=(0,))
    placed: tuple[int, ...] = static_field(default=(0,))
    n_max: int = static_field(default=10)


def default_space(base: Config, *, tau_bounds=None, n_max: int | None = None,
                  ratio_max: float = 2.0, designed=None) -> DesignSpace:
    """The design space around ``base`` (host): tau in ``tau_bounds`` (default
    ``[tau / 4, 2 tau]``), N up to ``n_max`` (default ``base.control.N``), designed modes
    by :func:`jbeam.control.pof_design.designed_modes` at ``tau_min`` unless given (0-based)."""
    tau = float(base.control.tau)
    lo, hi = tau_bounds if tau_bounds is not None else (tau / 4, 2 * tau)
    if not 0 < lo <= tau <= hi:
        raise ValueError(f"tau_bounds=({lo}, {hi}) s: need 0 < tau_min <= tau={tau} <= "
                         "tau_max")
    with jax.ensure_compile_time_eval():              # host work, also when called in jit
        ss = build_state_space(base)
        placed = tuple(int(i) for i in np.flatnonzero(placeable_modes(ss, hi)))
        if designed is None:
            dm = getattr(base.control, "designed_modes", None)
            designed = (tuple(i - 1 for i in dm) if dm is not None else
                        tuple(int(i) for i in np.flatnonzero(designed_modes(ss, lo))))
    placed = tuple(sorted(set(placed) | set(designed)))
    if not designed:
        raise ValueError("no mode can be designed (none is coupled, underdamped and slow)")
    return DesignSpace(tau_min=lo, tau_max=hi, ratio_max=ratio_max,
                       designed=tuple(int(i) for i in designed), placed=placed,
                       n_max=int(n_max if n_max is not None else base.control.N))


def _bounds(config: Config):
    lp = config.patches.length
    return lp / 2, config.beam.length - lp / 2


def _logit(p):
    return jnp.log(p) - jnp.log1p(-p)


def params_from_config(config: Config, space: DesignSpace | None = None,
                       zeta_open=None) -> DesignParams:
    """The unconstrained parameters closest to ``config``'s centres, poles and tau.

    A target at or below a mode's open-loop damping maps to 0.1 % above it (the trained
    damping never falls below the open loop); ``zeta_open`` defaults to ``config``'s own.
    """
    space = space or default_space(config)
    lo, hi = _bounds(config)
    frac = lambda x, a, b: jnp.clip((jnp.asarray(x, float) - a) / (b - a), 1e-6, 1 - 1e-6)
    if zeta_open is None:
        zeta_open = build_state_space(config).zeta
    zeta_open = jnp.asarray(zeta_open)
    zt = jnp.asarray(config.control.target_damping, float)
    damping = _logit(frac(zt, zeta_open, 1.0).clip(1e-3, 1 - 1e-6))
    ratio = jnp.asarray(config.frequency_ratio, float)
    t = jnp.clip(jnp.log(ratio) / jnp.log(space.ratio_max), -1 + 1e-9, 1 - 1e-9)
    tau = jnp.asarray(config.control.tau, float)
    ft = jnp.clip((jnp.log(tau) - jnp.log(space.tau_min))
                  / (jnp.log(space.tau_max) - jnp.log(space.tau_min)), 1e-6, 1 - 1e-6)
    return DesignParams(actuator=_logit(frac(config.patches.actuator_centres, lo, hi)),
                        sensor=_logit(frac(config.patches.sensor_centres, lo, hi)),
                        damping=damping, log_tau=_logit(ft), frequency=jnp.arctanh(t))


def decode(params: DesignParams, base: Config, space: DesignSpace):
    """Physical variables of ``params``: (patches, tau [s], damping fraction (r,),
    frequency ratio (r,)). Traceable."""
    lo, hi = _bounds(base)
    sq = lambda raw: lo + (hi - lo) * jax.nn.sigmoid(raw)
    patches = Patches(sq(params.actuator), sq(params.sensor), base.patches.length,
                      base.patches.smoothing)
    log_lo, log_hi = jnp.log(space.tau_min), jnp.log(space.tau_max)
    tau = jnp.exp(log_lo + (log_hi - log_lo) * jax.nn.sigmoid(params.log_tau))
    ratio = (jnp.ones_like(params.damping) if params.frequency is None
             else jnp.exp(jnp.log(space.ratio_max) * jnp.tanh(params.frequency)))
    return patches, tau, jax.nn.sigmoid(params.damping), ratio


def candidate_config(params: DesignParams, base: Config, space: DesignSpace):
    """The one path from parameters to a candidate (traceable): ``(config, centres,
    damping fraction, frequency ratio)`` - ``base`` with the decoded patches and tau,
    every patch centre [m] (actuators then sensors), and the decoded pole parameters.
    Every search, loss, sweep and family builds its designs' models from this."""
    patches, tau, frac, ratio = decode(params, base, space)
    config = dataclasses.replace(base, patches=patches,
                                 control=dataclasses.replace(base.control, tau=tau))
    centres = jnp.concatenate([patches.actuator_centres, patches.sensor_centres])
    return config, centres, frac, ratio


def surrogate_gain(ss: StateSpace, sy: SampledSystems, space: DesignSpace, frac, ratio,
                   tau, weights: LossWeights):
    """The paper's route at the trained poles (traceable): the injection gain G placing
    the designed modes' poles (damping fraction ``frac``, frequency ratio ``ratio``)
    and the least-norm ``Gamma_N K = G`` (:func:`jbeam.control.pof.pof_gain_surrogate`);
    returns K (n_max m, p) [V/V]."""
    r = ss.omega.shape[0]
    d = np.asarray(space.placed)
    moved = np.isin(d, space.designed)
    states = np.concatenate([d, r + d])
    zo, w = ss.zeta[d], ss.omega[d]
    zeta = jnp.where(moved, zo + (1.0 - zo) * frac[d], zo)
    poles = injection_poles(w * jnp.where(moved, ratio[d], 1.0), zeta, zeta, tau)
    G_d = eigenstructure_gain(sy.Phi_tau[np.ix_(states, states)], ss.C[:, states], poles,
                              ss.C[:, d] + ss.C[:, r + d], keep=~moved,
                              kept_vectors=open_loop_left_vectors(w, zo))
    G = jnp.zeros((2 * r, ss.C.shape[0]), G_d.dtype).at[states].set(G_d)
    return pof_gain_surrogate(sy.Gamma_N, G, weights.mu)


def encode(actuator_centres, sensor_centres, tau, damping, base: Config, space: DesignSpace,
           frequency_ratio=None) -> DesignParams:
    """The inverse of :func:`decode`: unconstrained params of physical variables (traceable).

    Args:
        actuator_centres: (..., m) actuator centres [m]; sensor_centres: (..., p) [m].
        tau: (...) sampling interval [s], in ``[space.tau_min, space.tau_max]``.
        damping: (..., r) damping *fraction* ``(zeta - zeta_open) / (1 - zeta_open)`` in
            (0, 1), the quantity :func:`decode` returns.
        base, space: as in :func:`decode` (the centre bounds and the tau bounds).
        frequency_ratio: (..., r) pole frequency ratios in ``(1/ratio_max, ratio_max)``;
            None keeps ``frequency=None`` (ratio 1).

    Values on or outside a bound are clipped to 1e-6 inside it (relative to the range),
    so that the raw values stay finite; ``decode(encode(...))`` returns the inputs
    otherwise. Leading batch axes are allowed.
    """
    lo, hi = _bounds(base)
    unit = lambda x, a, b: jnp.clip((jnp.asarray(x, float) - a) / (b - a), 1e-6, 1 - 1e-6)
    log_lo, log_hi = jnp.log(space.tau_min), jnp.log(space.tau_max)
    ft = unit(jnp.log(jnp.asarray(tau, float)), log_lo, log_hi)
    frequency = None
    if frequency_ratio is not None:
        t = jnp.log(jnp.asarray(frequency_ratio, float)) / jnp.log(space.ratio_max)
        frequency = jnp.arctanh(jnp.clip(t, -1 + 1e-9, 1 - 1e-9))
    return DesignParams(actuator=_logit(unit(actuator_centres, lo, hi)),
                        sensor=_logit(unit(sensor_centres, lo, hi)),
                        damping=_logit(unit(damping, 0.0, 1.0)), log_tau=_logit(ft),
                        frequency=frequency)


def config_from_params(params: DesignParams, base: Config, space: DesignSpace | None = None,
                       N: int | None = None) -> Config:
    """``base`` with the centres, tau, poles (and N) that ``params`` encode (traceable).

    Modes outside ``space.designed`` keep ``base``'s targets (placed but not designed
    ones a target below their open-loop damping, so they keep their poles); designed
    modes get ``zeta = zeta_open + (1 - zeta_open) sigmoid(raw)`` of the decoded design.
    """
    space = space or default_space(base)
    cfg, _, frac, ratio = candidate_config(params, base, space)
    zeta_open = build_state_space(cfg).zeta
    d = np.asarray(space.designed, dtype=int)
    kept = np.asarray([i for i in space.placed if i not in space.designed], dtype=int)
    zt = jnp.asarray(base.control.target_damping, dtype=zeta_open.dtype)
    zt = zt.at[kept].set(1e-6)
    zt = zt.at[d].set(zeta_open[d] + (1 - zeta_open[d]) * frac[d])
    fr = jnp.asarray(base.frequency_ratio, dtype=zeta_open.dtype).at[d].set(ratio[d])
    extra = ({"designed_modes": tuple(int(i) + 1 for i in d)}
             if hasattr(cfg.control, "designed_modes") else {})
    control = dataclasses.replace(
        cfg.control, target_damping=zt, frequency_ratio=fr,
        N=int(N if N is not None else base.control.N), **extra)
    return dataclasses.replace(cfg, control=control)


def smooth_spectral_radius(M, squarings: int = 14):
    """``||M^(2^j)||_F^(1/2^j)``, j = ``squarings``: a smooth upper bound on rho(M)."""
    A = M
    log_scale = jnp.zeros((), M.dtype)
    for _ in range(squarings):
        nrm = jnp.linalg.norm(A)
        A = A / nrm
        log_scale = 2.0 * (log_scale + jnp.log(nrm))
        A = small_matmul(A, A)
    return jnp.exp((log_scale + jnp.log(jnp.linalg.norm(A))) / 2.0**squarings)


def lyapunov_sum(M, W):
    """P with ``P = M^T P M + W`` for symmetric W (n small). Needs rho(M) < 1.

    ``W`` may be (n, n) or a stack (k, n, n) solved with one factorisation. P is
    symmetric, so the solve runs on its ``n (n + 1) / 2`` upper-triangle unknowns (the
    Kronecker system ``(I - M^T (x) M^T) vec P = vec W`` with the columns of ``P_ij`` and
    ``P_ji`` summed and the lower rows dropped; formed entrywise from M): 21 x 21
    instead of 36 x 36 for the 3-mode model: 2.9x faster forward (7.3 against 20.9 us per
    design at batch 1 024) and as fast in value_and_grad (``benchmarks/lyapunov_batch.py``,
    issue 18). Only the upper triangle of W is read.
    """
    n = M.shape[0]
    i, j = np.triu_indices(n)                       # unknown (and equation) q = P_ij
    off = jnp.asarray(i != j, M.dtype)
    # (E L D)[(i,j),(k,l)] = delta - M_ki M_lj - [k != l] M_li M_kj
    Mi, Mj = M.T[i], M.T[j]                         # (q, n): columns i and j of M
    A = (jnp.eye(i.size, dtype=M.dtype) - Mi[:, i] * Mj[:, j]
         - Mi[:, j] * Mj[:, i] * off[None, :])
    rhs = W.reshape(-1, n * n)[:, i * n + j].T      # (q, k)
    dup = np.zeros((n * n, i.size))                 # vec P = dup @ p (both triangles)
    dup[i * n + j, np.arange(i.size)] = dup[j * n + i, np.arange(i.size)] = 1.0
    P = jnp.asarray(dup, M.dtype) @ jnp.linalg.solve(A, rhs)
    return P.T.reshape(W.shape)


def tip_quadrature(ss: StateSpace, Delta, nodes: int):
    """Tip displacement at Gauss-Legendre nodes of a sub-interval, in closed form.

    Returns ``(a, g, w)``: ``w_tip(t_q) = a_q x + g_q u`` for the state x at the start
    of a sub-interval and the held input u; a (nodes, n), g (nodes, m), w (nodes,)
    weights summing to ``Delta`` [s].
    """
    xi, wq = np.polynomial.legendre.leggauss(nodes)
    t = Delta * (xi + 1) / 2                                          # (q,)
    r = ss.omega.shape[0]
    phi, gam = modal_transition(ss.omega, ss.zeta, t)               # (q, r, 2, 2), (q, r, 2)
    ct = ss.C_tip[0, :r]
    a = jnp.concatenate([ct * phi[:, :, 0, 0], ct * phi[:, :, 0, 1]], axis=1)
    g = (ct * gam[:, :, 0]) @ ss.B[r:]
    return a, g, Delta * jnp.asarray(wq / 2)


def _sub_interval(ss: StateSpace, sy: SampledSystems, cols: int, N=None):
    """Delta = tau / N [s] (N = ``cols`` when not given)."""
    N_act = cols if N is None else jnp.asarray(N).astype(ss.A.dtype)
    return sy.tau / N_act


@pytree_dataclass
class PeriodQuadrature:
    """The K-independent part of :func:`period_cost` (a frozen pytree; build it with
    :func:`period_quadrature`). With ``cols`` sub-intervals, q nodes, n states, m inputs:

    Attributes:
        A: (cols, q, n) ``a Phi^l``: the tip at the nodes of sub-interval l from the state
            at the sampling instant, open loop.
        Psi: (cols, cols, q, m) ``Psi[l, j]``: the tip at the nodes of sub-interval l per
            unit input held on sub-interval j (``a Phi^(l-1-j) Gamma`` for j < l, ``g``
            for j = l, 0 after).
        w: (q,) Gauss weights [s] summing to ``Delta``.
        on: (cols,) 1 for the active sub-intervals (l < N), 0 for the padding.
        Delta: the sub-interval [s].
    """

    A: Any
    Psi: Any
    w: Any
    on: Any
    Delta: Any


def period_quadrature(ss: StateSpace, sy: SampledSystems, cols: int, nodes: int,
                      N=None) -> PeriodQuadrature:
    """:class:`PeriodQuadrature` of ``cols`` sub-intervals of ``Delta = tau / N`` (N =
    ``cols`` when not given; traced N: the sub-intervals ``l >= N`` are padding).

    The state at the start of sub-interval l is ``T_l x_k`` with
    ``T_l = Phi^l + sum_(j<l) Phi^(l-1-j) Gamma K_j C``, so the tip at its nodes is
    ``(A_l + sum_j Psi[l, j] K_j C) x_k``: linear in K, with every power of Phi here
    (issue 18: the period cost becomes three products instead of a chain of ``cols``
    steps)."""
    Delta = _sub_interval(ss, sy, cols, N)
    a, g, wq = tip_quadrature(ss, Delta, nodes)
    powers = [jnp.eye(ss.A.shape[0], dtype=ss.A.dtype)]
    for _ in range(cols - 1):
        powers.append(small_matmul(sy.Phi, powers[-1]))
    P = jnp.stack(powers)                                             # (cols, n, n)
    A = jnp.einsum("qn,lnk->lqk", a, P)
    psi = jnp.einsum("lqn,nm->lqm", A, sy.Gamma)                       # a Phi^k Gamma
    l, j = np.meshgrid(np.arange(cols), np.arange(cols), indexing="ij")
    Psi = jnp.where((j < l)[:, :, None, None], psi[np.maximum(l - 1 - j, 0)], 0.0)
    Psi = jnp.where((j == l)[:, :, None, None], g[None, None], Psi)
    on = (jnp.ones((cols,), ss.A.dtype) if N is None
          else (jnp.arange(cols) < N).astype(ss.A.dtype))
    return PeriodQuadrature(A=A, Psi=Psi, w=wq, on=on, Delta=Delta)


def period_cost(ss: StateSpace, sy: SampledSystems, K, weights: LossWeights, N=None, *,
                quadrature: PeriodQuadrature | None = None):
    """Per-period cost matrices ``(W_tip [m^2 s], W_u [V^2 s])`` of the state x_k at a
    sampling instant: ``int_period w_tip^2 dt = x_k^T W_tip x_k`` (Gauss rule on each
    sub-interval) and ``int_period u^T u dt = x_k^T W_u x_k`` (exact).

    ``K`` is (n_cols m, p); with ``N`` given (traced), sub-intervals ``l >= N`` are padding.
    ``quadrature``: :func:`period_quadrature` of the same ``ss``, ``sy``, ``N`` if already
    computed (it does not depend on K).
    """
    m, p = ss.B.shape[1], ss.C.shape[0]
    cols = K.shape[0] // m
    pq = (period_quadrature(ss, sy, cols, weights.quadrature, N) if quadrature is None
          else quadrature)
    K_l = K.reshape(cols, m, p)
    E = jnp.einsum("ljqm,jmp->lqp", pq.Psi, K_l)                      # (cols, q, p)
    H = pq.A + jnp.einsum("lqp,pn->lqn", E, ss.C)                     # tip rows at nodes
    W_tip = jnp.einsum("lqi,lq,lqj->ij", H, pq.on[:, None] * pq.w[None, :], H)
    KC = jnp.einsum("lmp,pn->lmn", K_l, ss.C)
    W_u = pq.Delta * jnp.einsum("lmi,l,lmj->ij", KC, pq.on, KC)
    return W_tip, W_u


def overlap_penalty(centres, length):
    """sum over pairs of (overlap / l_p)^2 for patches of one length (any count)."""
    c = jnp.atleast_1d(centres)
    d = jnp.abs(c[:, None] - c[None, :])
    o = jax.nn.relu(length - d) / length
    iu = jnp.triu_indices(c.shape[0], 1)
    return jnp.sum(o[iu] ** 2)


@pytree_dataclass
class LossPrecomputed:
    """The K-independent part of :func:`closed_loop_loss` for one design (a frozen
    pytree; build it with :func:`loss_precompute`).

    Computed once per design and passed to every evaluation of the loss at a new gain
    (the L-BFGS of :func:`jbeam.design.gains.solve_gain_traced` evaluates it ~1 600
    times per design): the tap state, the arrival-phase start states, the
    phase-averaged open-loop pieces ``Xbar``, ``W_o`` (SPEC §16), the tip quadrature of a
    sub-interval and the overlap penalty. Valid for the ``ss``, ``sy``, ``N``, patch
    centres and for every :class:`LossWeights` with the same ``r0``, ``timing``,
    ``tap_duration``, ``phases`` and ``quadrature`` as the weights it was built with
    (the other weights - voltage, effort, barrier - may differ).

    Attributes:
        x_d: (n,) state the tap leaves.
        starts: (phases, n) states at the first sample, one per arrival phase (one row
            for ``timing = "sample"``).
        Xbar: (n, n) mean second moment of the state at the first sample, or None
            (``timing = "sample"``).
        W_o: (n, n) open-loop tip Gramian, or None (``timing = "sample"``).
        open_tip: ``x_d^T W_o x_d`` [m^2 s] (0 for ``timing = "sample"``).
        period: :func:`period_quadrature` of the period cost.
        overlap: the patch-overlap penalty (unweighted; 0 without centres).
    """

    x_d: Any
    starts: Any
    Xbar: Any
    W_o: Any
    open_tip: Any
    period: PeriodQuadrature
    overlap: Any


def loss_precompute(ss: StateSpace, sy: SampledSystems, weights: LossWeights,
                    centres=None, patch_length=None, N=None) -> LossPrecomputed:
    """The K-independent terms of :func:`closed_loop_loss` (traceable, differentiable in
    the design through ``ss`` and ``sy``). Arguments as in :func:`closed_loop_loss`;
    the gain's width comes from ``sy.Gamma_N``."""
    m = ss.B.shape[1]
    cols = sy.Gamma_N.shape[-1] // m
    x_d = tap_state(ss.omega, ss.zeta, ss.E, weights.r0, weights.tap_duration)
    starts = tap_starts(ss, sy.tau, weights)
    if weights.timing == "sample":
        Xbar = W_o = None
        open_tip = jnp.zeros((), ss.A.dtype)
    else:
        Xbar = arrival_covariance(ss.omega, ss.zeta, x_d, sy.tau)
        W_o = open_loop_gramian(ss.omega, ss.zeta, ss.C_tip[0])
        open_tip = x_d @ W_o @ x_d
    period = period_quadrature(ss, sy, cols, weights.quadrature, N)
    overlap = (jnp.zeros((), ss.A.dtype) if centres is None
               else overlap_penalty(centres, patch_length))
    return LossPrecomputed(x_d=x_d, starts=starts, Xbar=Xbar, W_o=W_o, open_tip=open_tip,
                           period=period, overlap=overlap)


def _arrival_energies(pre: LossPrecomputed, P_tip, P_u, weights: LossWeights):
    """(J_tip, J_u) of :func:`arrival_cost` from the precomputed terms."""
    if weights.timing == "sample":
        return pre.x_d @ P_tip @ pre.x_d, pre.x_d @ P_u @ pre.x_d
    return (pre.open_tip + jnp.sum((P_tip - pre.W_o) * pre.Xbar),
            jnp.sum(P_u * pre.Xbar))


def closed_loop_loss(ss: StateSpace, sy: SampledSystems, K, weights: LossWeights,
                     centres=None, patch_length=None, N=None, *,
                     pre: LossPrecomputed | None = None):
    """The design loss for a given gain K; returns (loss, dict of its terms).

    Args:
        ss: modal state space; sy: its tau/delta systems (``Gamma_N`` padded if N given).
        K: (N m, p) POF gain [V/V] (surrogate, LMI or refined); block l on sub-interval l.
        weights: :class:`LossWeights`.
        centres, patch_length: all patch centres [m] and l_p for the overlap term.
        N: active sub-intervals when ``K``/``Gamma_N`` are padded (traced int).
        pre: the K-independent terms, :func:`loss_precompute` of the same ``ss``, ``sy``,
            ``centres``, ``patch_length``, ``N`` (computed here when None): pass them
            when the loss is evaluated at many gains for one design. ``centres`` and
            ``patch_length`` are then not used.
    """
    if pre is None:
        pre = loss_precompute(ss, sy, weights, centres, patch_length, N)
    M = sy.Phi_tau + small_matmul(small_matmul(sy.Gamma_N, K), ss.C)
    rho = smooth_spectral_radius(M)
    W_tip, W_u = period_cost(ss, sy, K, weights, N, quadrature=pre.period)
    stable = rho < 1.0
    M_safe = jnp.where(stable, M, 0.5 * M / rho)
    P_tip, P_u = lyapunov_sum(M_safe, jnp.stack([W_tip, W_u]))
    J_tip, J_u = _arrival_energies(pre, P_tip, P_u, weights)
    y = held_outputs(ss, M, pre.starts, weights.voltage_periods)
    V = weights.voltage_limit
    volt = voltage_penalty(K, y, weights.voltage_margin * V)
    s = weights.rho_sharpness
    barrier = jax.nn.softplus(s * (rho - weights.rho_max)) / s
    terms = {
        "tip": J_tip / weights.tip_reference,
        "effort": weights.effort_weight * J_u / (V**2 * weights.effort_time),
        "voltage": weights.voltage_weight * volt,
        "overlap": weights.overlap_weight * pre.overlap,
        "barrier": weights.rho_weight * barrier,
    }
    quadratic = terms["tip"] + terms["effort"]
    total = quadratic + terms["voltage"] + terms["overlap"] + terms["barrier"]
    total = jnp.where(stable, total, LOSS_CAP + terms["barrier"] + terms["overlap"])
    aux = {**terms, "quadratic": quadratic, "rho": rho, "J_tip": J_tip, "J_u": J_u,
           "peak_u": jnp.max(jnp.abs(apply_gain(K, y))), "loss": total}
    return total, aux


def held_voltages(ss: StateSpace, M, K, starts, periods: int):
    """(periods, phases, cols, m) held voltages ``u_{k,l} = K_l C M^k x_0`` [V] of the
    first ``periods`` periods from each start state (rows of ``starts``, (phases, n)):
    :func:`apply_gain` to :func:`held_outputs`."""
    u = apply_gain(K, held_outputs(ss, M, starts, periods))
    return u.reshape(*u.shape[:2], -1, ss.B.shape[1])


def held_outputs(ss: StateSpace, M, starts, periods: int):
    """(periods, phases, p) sensor outputs ``y_k = C M^k x_0`` at the first ``periods``
    output samples from each start state (rows of ``starts``, (phases, n)).

    The chain runs on the output rows ``C M^k`` ((p, n): p sensors, fewer than the
    phases) rather than on the states ``M^k x_0`` of every phase: 2.4x less time in the
    gain solver's value_and_grad of the cost, 4x in the forward (issue 18,
    ``benchmarks/sweep_phase_averaged.py --sections 5``); the same values up to
    round-off."""
    return jnp.einsum("kpn,sn->ksp", output_rows(ss.C, M, periods), starts)


def apply_gain(K, y):
    """(..., cols m) held voltages ``K y`` of outputs y (..., p) for the (cols m, p) gain.

    Written as ``p`` broadcast products summed (p = 2 sensors), not as an einsum: a dot
    contracting over 2 lowered to a batched GEMM whose (768, 20) output the penalty then
    re-read three times; elementwise, XLA fuses it into the penalty's reductions - 33 ->
    18-21 us per design forward and 146 -> 50-61 us in reverse at batch 512 (session
    micro-benchmark, issue 18)."""
    p = y.shape[-1]
    Kq = K.reshape(-1, p)
    return sum(y[..., q, None] * Kq[:, q] for q in range(p))


@jax.checkpoint
def voltage_penalty(K, y, limit):
    """``sum relu(|u| / limit - 1)^2`` over the held voltages ``u = K y``
    (:func:`apply_gain`). Rematerialised: the reverse pass recomputes the 15 360
    voltages of a design from y and K instead of storing them and their relu masks for
    every vmapped block (which made that storage the largest cost of value_and_grad)."""
    return jnp.sum(jax.nn.relu(jnp.abs(apply_gain(K, y)) / limit - 1.0) ** 2)


def output_rows(C, M, periods: int):
    """(periods, p, n) output rows ``C M^k``, k = 0 .. periods - 1, of the loop
    ``x_{k+1} = M x_k``: the sensor outputs of period k from any start are ``C M^k x_0``
    (:func:`held_voltages`; the polish's active constraints)."""
    rows = [C]
    for _ in range(periods - 1):
        rows.append(small_matmul(rows[-1], M))
    return jnp.stack(rows)


def tap_starts(ss: StateSpace, tau, weights: LossWeights):
    """(phases, n) states at the first sample after the tap, one per arrival phase of the
    voltage term (one row, the tap's own state, for ``timing = "sample"``)."""
    x_d = tap_state(ss.omega, ss.zeta, ss.E, weights.r0, weights.tap_duration)
    if weights.timing == "sample":
        return x_d[None, :]
    return arrival_states(ss.omega, ss.zeta, x_d, tau, weights.phases)


def arrival_cost(ss: StateSpace, tau, P_tip, P_u, weights: LossWeights):
    """Tip and effort energies ``(J_tip [m^2 s], J_u [V^2 s])`` of the loop with
    Lyapunov matrices ``P_tip``, ``P_u`` (of the state at a sampling instant) for the tap
    of ``weights``, and the states at the first sample the voltage term starts from.

    ``timing = "sample"``: ``x_d^T P x_d`` from the state ``x_d`` the tap leaves.
    ``timing = "any"``: the expectation over the arrival phase (SPEC §16,
    :mod:`jbeam.control.arrival`), ``J_tip = x_d^T W_o x_d + tr((P_tip - W_o) Xbar)``,
    ``J_u = tr(P_u Xbar)``; the starts are the ``weights.phases`` arrival phases.
    """
    x_d = tap_state(ss.omega, ss.zeta, ss.E, weights.r0, weights.tap_duration)
    starts = tap_starts(ss, tau, weights)
    if weights.timing == "sample":
        return x_d @ P_tip @ x_d, x_d @ P_u @ x_d, starts
    Xbar = arrival_covariance(ss.omega, ss.zeta, x_d, tau)
    W_o = open_loop_gramian(ss.omega, ss.zeta, ss.C_tip[0])
    J_tip = x_d @ W_o @ x_d + jnp.sum((P_tip - W_o) * Xbar)
    J_u = jnp.sum(P_u * Xbar)
    return J_tip, J_u, starts


def pad_gain(K, N: int, n_max: int, m: int):
    """(N m, p) gain -> (n_max m, p) with zero blocks for the sub-intervals >= N."""
    K = jnp.asarray(K)
    return jnp.concatenate([K, jnp.zeros(((n_max - N) * m, K.shape[1]), K.dtype)])


@quick_jit
def _gain_loss(ss, K_padded, tau, N, weights, centres, patch_length):
    r = ss.omega.shape[0]
    n_max = K_padded.shape[0] // ss.B.shape[1]
    sy = modal_sampled_systems(ss.omega, ss.zeta, ss.B[r:], tau, N, n_max=n_max)
    return closed_loop_loss(ss, sy, K_padded, weights, centres, patch_length, N)


def gain_loss(ss: StateSpace, K, tau, N: int, weights: LossWeights, centres=None,
              patch_length=None, *, n_max: int | None = None):
    """:func:`closed_loop_loss` of gain K on ``ss`` at (tau, N), jitted once per
    ``n_max`` (K padded): the evaluation every fixed point uses. Returns (loss, terms)."""
    m = ss.B.shape[1]
    n_max = N if n_max is None else max(n_max, N)
    c = jnp.asarray([0.0]) if centres is None else jnp.asarray(centres)
    lp = jnp.asarray(1.0 if patch_length is None else patch_length, dtype=jnp.float64)
    return _gain_loss(ss, pad_gain(K, N, n_max, m), jnp.asarray(tau, dtype=jnp.float64),
                      jnp.asarray(N), weights, c, lp)


def design_loss(params: DesignParams, base: Config, weights: LossWeights, *,
                space: DesignSpace | None = None, N=None, K=None, modal_start=None):
    """The whole differentiable pipeline: params (and N) -> (loss, terms).

    Args:
        params: :class:`DesignParams`.
        base: the fixed part of the design (materials, mesh, patch length, smoothing).
        weights: :class:`LossWeights`.
        space: :class:`DesignSpace` (default :func:`default_space` of ``base``, host).
        N: sub-intervals, a traced integer ``<= space.n_max`` (default ``base.control.N``).
        K: a gain (n_max m, p) [V/V] to use as it is - the deployed gain the optimizer
            holds (:mod:`jbeam.design.gains`). Its gradient is stopped: at a K that is
            stationary for the design cost, ``d J*/d params = d J / d params`` with K
            held (the envelope theorem), so the gradient is that of the optimized cost.
            None: the least-norm surrogate ``Gamma_N K = G`` of the injection gain G at
            the trained poles (the paper's route).
        modal_start: optional warm start of the eigensolver
            (:func:`jbeam.model.modal.reference_start` of ``base``: 6 steps,
            :data:`~jbeam.model.modal.DENSE_WARM_ITERATIONS`, instead of 10 on the
            paper's mesh, the same modes to round-off).
    """
    space = space or default_space(base)
    N = jnp.asarray(base.control.N if N is None else N)
    config, centres, frac, ratio = candidate_config(params, base, space)
    tau = config.control.tau
    ss = build_state_space(config, modal_start=modal_start)
    r = ss.omega.shape[0]
    sy = modal_sampled_systems(ss.omega, ss.zeta, ss.B[r:], tau, N, n_max=space.n_max)
    if K is not None:
        K = jax.lax.stop_gradient(jnp.asarray(K))
    else:
        K = surrogate_gain(ss, sy, space, frac, ratio, tau, weights)
    loss, aux = closed_loop_loss(ss, sy, K, weights, centres, config.patches.length, N)
    return loss, {**aux, "tau": tau, "N": N}


def open_loop_tip_energy(ss: StateSpace, r0: float, duration: float = 0.0) -> float:
    """``int w_tip^2 dt`` [m^2 s] of the open-loop response after the tap (impulse
    ``r0`` [N s], half sine of ``duration`` [s]) (host, exact: continuous Lyapunov
    equation ``A^T P + P A + C_tip^T C_tip = 0``, checked against SciPy's in the tests).
    With any arrival timing this is also the phase-averaged cost of K = 0."""
    A, Ct = np.asarray(ss.A), np.asarray(ss.C_tip)
    P = sl.solve_continuous_lyapunov(A.T, -Ct.T @ Ct)
    x0 = np.asarray(tap_state(ss.omega, ss.zeta, ss.E, r0, duration))
    return float(x0 @ P @ x0)


def require_damped(config: Config) -> None:
    """Refuse an undamped beam (``[damping]`` alpha = beta = 0).

    The cost's scale, the open-loop tip energy after a tap, is infinite without damping,
    so no cost can be calibrated or certified (SPEC §16).

    Raises:
        ConfigError: one line naming both keys and what is allowed.
    """
    if float(config.rayleigh_alpha) == 0 and float(config.rayleigh_beta) == 0:
        raise ConfigError(
            "[damping].alpha=0 and [damping].beta=0: every mode is undamped, so the open-loop "
            "tip energy after a tap (the scale of the design cost) is infinite and no cost "
            "can be certified; give [damping].alpha or [damping].beta > 0 (the paper: "
            "alpha = 0.001 1/s, beta = 1e-4 s)")


def calibrated_weights(base: Config, weights: LossWeights | None = None) -> LossWeights:
    """``weights`` with the disturbance and voltage limit of ``base`` and ``tip_reference``
    = ``[control].tip_reference`` if set, else its open-loop tip energy (host).

    Raises:
        ConfigError: ``base`` is undamped (:func:`require_damped`).
    """
    require_damped(base)
    weights = weights or LossWeights()
    r0 = float(base.disturbance_impulse)
    given = getattr(base.control, "tip_reference", None)
    duration = float(base.disturbance_duration)
    J = (float(given) if given is not None
         else open_loop_tip_energy(build_state_space(base), r0, duration))
    return dataclasses.replace(weights, r0=r0, voltage_limit=float(base.voltage_limit),
                               tip_reference=J, timing=base.disturbance_timing,
                               tap_duration=duration)
