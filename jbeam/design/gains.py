"""The POF gain K optimized directly on the design cost - the gain that is deployed.

The paper's route (poles -> G -> LMI ``Gamma_N K ~ G``) gives *a* stabilising K; it is
not the best K for the cost, and first-order steps from it stay in its basin (issue 16:
1.46x worse than K optimized directly on the same layout). Here K itself is the
variable:

* **Scaled variables** (PITFALLS 20). The sensor voltages are 1e-5 - 1e-3 V for a small
  tap and good gains are 1e7 - 1e8 V/V, so K is written ``K = Kt * c`` with one column
  scale per sensor, ``c_j = V_lim / max_theta |y_j|`` (``y`` the sensor signals at the
  first sample after the tap, over the arrival phases): a unit of ``Kt`` puts the
  limit on an actuator at the worst sample.
* **Quasi-Newton** (L-BFGS with a parallel backtracking line search) on the cost plus the
  exact-penalty voltage term, with the penalty weight raised in stages
  (``penalty_stages``), from ``K = 0`` - the open loop is stable - or any start.
  Everything is ``jax.numpy``; :func:`solve_gains` vmaps it over a batch of designs
  (layouts, starts) with one compilation.
* **The limit enforced exactly** afterwards by :mod:`jbeam.design.limit` (a log barrier
  on a smooth bound of the worst held voltage from a feasible start, always feasible).

The value a design is ranked by is :func:`jbeam.design.objective.closed_loop_loss` of the gain
this module returns - the same function certification evaluates.
"""

from __future__ import annotations

import dataclasses
from functools import partial

import jax
import jax.numpy as jnp
import numpy as np

from jbeam.compilation_cache import quick_jit
from jbeam.control.discretise import SampledSystems, modal_sampled_systems
from jbeam.design.objective import (
    LossWeights,
    closed_loop_loss,
    loss_precompute,
    tap_starts,
)
from jbeam.model.statespace import StateSpace

__all__ = ["gain_scale", "padded_stages", "padded_sampled", "lbfgs", "solve_gains",
           "solve_gain_traced", "staged_gain", "PENALTY_STAGES", "LBFGS_ITERATIONS"]

#: voltage-penalty weights of the successive L-BFGS stages (times ``voltage_weight``)
PENALTY_STAGES = (0.01, 1.0, 100.0)
#: L-BFGS iterations per stage
LBFGS_ITERATIONS = 60
#: L-BFGS memory (curvature pairs)
LBFGS_MEMORY = 8
#: trial steps of the parallel backtracking line search
LINE_SEARCH_STEPS = (2.0, 1.0, 0.5, 0.25, 0.1, 0.03, 0.01, 0.001)


def padded_stages(stages=PENALTY_STAGES):
    """``stages`` as a float array of the length of :data:`PENALTY_STAGES`, zero-padded
    (a zero stage is skipped): one compiled solver serves every schedule."""
    s = np.zeros(max(len(PENALTY_STAGES), len(stages)))
    s[:len(stages)] = np.asarray(stages, dtype=float)
    if not np.all(s[:len(stages)] > 0):
        raise ValueError(f"stages={tuple(stages)}: every stage weight must be > 0")
    return jnp.asarray(s)


def gain_scale(ss: StateSpace, tau, weights: LossWeights):
    """(p,) column scales ``c_j = V_lim / max_theta |y_j|`` [V/V] of K (traceable)."""
    y = jnp.abs(tap_starts(ss, tau, weights) @ ss.C.T).max(axis=0)
    return weights.voltage_limit / jnp.maximum(y, 1e-300)


def padded_sampled(ss: StateSpace, tau, N, n_max: int) -> SampledSystems:
    """The modal tau-rate systems with ``Gamma_N`` padded to ``n_max`` blocks (N traced)."""
    r = ss.omega.shape[0]
    return modal_sampled_systems(ss.omega, ss.zeta, ss.B[r:], tau, N, n_max=n_max)


def lbfgs(f, x0, iterations: int, *, memory: int = LBFGS_MEMORY,
           steps=LINE_SEARCH_STEPS):
    """``iterations`` of L-BFGS on ``f`` from ``x0``; returns ``(x, f(x))``.

    Written for ``jit``/``vmap`` and a small compile: each iteration is one
    ``value_and_grad`` and one vmapped forward pass over the trial steps ``steps``
    (a parallel backtracking: the largest step meeting Armijo's condition, else the
    best trial, else no move). Curvature pairs with ``s^T y <= 0`` are skipped, so the
    inverse-Hessian estimate stays positive definite; where a step fails the memory is
    reset to a gradient step. The best point met is returned.
    """
    shape = x0.shape
    fx = lambda v: f(v.reshape(shape))
    vg = jax.value_and_grad(fx)
    alphas = jnp.asarray(steps, dtype=x0.dtype)
    d = x0.size

    def direction(g, S, Y, rho, k):
        q = g
        a = []
        for i in range(memory):                      # newest first
            j = (k - 1 - i) % memory
            ai = rho[j] * (S[j] @ q)
            q = q - ai * Y[j]
            a.append((j, ai))
        last = (k - 1) % memory
        # no curvature yet: a gradient step of unit length in the scaled gain
        gamma = jnp.where(rho[last] > 0, (S[last] @ Y[last]) / (Y[last] @ Y[last] + 1e-300),
                          1.0 / jnp.maximum(jnp.sqrt(g @ g), 1e-300))
        r = gamma * q
        for j, ai in reversed(a):
            bi = rho[j] * (Y[j] @ r)
            r = r + S[j] * (ai - bi)
        return -r

    def body(_, carry):
        x, v, g, S, Y, rho, k = carry
        p = direction(g, S, Y, rho, k)
        p = jnp.where(p @ g < 0, p, -g)              # a descent direction or the gradient
        trial = jax.vmap(lambda a: fx(x + a * p))(alphas)
        armijo = jnp.isfinite(trial) & (trial <= v + 1e-4 * alphas * (p @ g))
        pick = jnp.where(jnp.any(armijo), jnp.argmax(armijo),
                         jnp.argmin(jnp.where(jnp.isfinite(trial), trial, jnp.inf)))
        moved = trial[pick] < v
        x_new = jnp.where(moved, x + alphas[pick] * p, x)
        v_new, g_new = vg(x_new)
        s, y = x_new - x, g_new - g
        sy = s @ y
        keep = moved & (sy > 1e-12 * jnp.sqrt((s @ s) * (y @ y)))
        slot = k % memory
        S = jnp.where(keep, S.at[slot].set(s), S)
        Y = jnp.where(keep, Y.at[slot].set(y), Y)
        rho = jnp.where(keep, rho.at[slot].set(1.0 / jnp.where(keep, sy, 1.0)),
                        jnp.where(moved, rho, jnp.zeros_like(rho)))
        return x_new, v_new, g_new, S, Y, rho, k + keep.astype(k.dtype)

    x = x0.ravel()
    v, g = vg(x)
    z = jnp.zeros((memory, d), x.dtype)
    carry = (x, v, g, z, z, jnp.zeros(memory, x.dtype), jnp.zeros((), jnp.int32))
    x, v, *_ = jax.lax.fori_loop(0, iterations, body, carry)
    return x.reshape(shape), v


def solve_gain_traced(ss, tau, N, weights, K0, centres, patch_length, n_max: int,
                      stages, iterations: int = LBFGS_ITERATIONS):
    """K optimized on the cost for one design, traceable (vmapped by :func:`solve_gains`
    and by :class:`jbeam.design.problem.DesignProblem`). ``K0`` (n_max m, p) [V/V];
    ``stages`` the voltage-penalty weights (times ``voltage_weight``) of successive
    L-BFGS runs of ``iterations`` each (weights of 0 are skipped: pad a shorter
    schedule with zeros, :func:`padded_stages`, so that every schedule shares one
    compilation). Returns (K (n_max m, p), loss, terms)."""
    sy = padded_sampled(ss, tau, N, n_max)
    # the K-independent terms (tap states, Xbar, W_o, tip quadrature, overlap) once per
    # design, not at each of the ~1 600 cost evaluations of the L-BFGS below (only the
    # voltage weight changes between stages: the terms do not depend on it)
    pre = loss_precompute(ss, sy, weights, centres, patch_length, N)
    return staged_gain(
        lambda K, w: closed_loop_loss(ss, sy, K, w, centres, patch_length, N, pre=pre),
        K0, gain_scale(ss, tau, weights), N, n_max, weights, stages, iterations)


def staged_gain(loss_of, K0, c, N, n_max: int, weights, stages,
                iterations: int = LBFGS_ITERATIONS):
    """The staged L-BFGS of every traced gain solver (:func:`solve_gain_traced`,
    :func:`jbeam.design.robust.solve_family_gain_traced`): ``loss_of(K, w) -> (loss,
    aux)`` of a gain K (n_max m, p) [V/V] under weights ``w``, minimised in the
    sensor-scaled variables ``K / c`` on the active blocks (the first N of n_max), one
    L-BFGS run of ``iterations`` per stage with the voltage-penalty weight times the
    stage's (a weight of 0 is padding, skipped), from ``K0``. Returns (K, loss, aux) at
    ``weights``."""
    m = K0.shape[0] // n_max
    lim = (jnp.arange(n_max * m) < N * m)[:, None]            # active blocks only

    def f(Kt, stage):
        w = dataclasses.replace(weights, voltage_weight=weights.voltage_weight * stage)
        return loss_of(jnp.where(lim, Kt, 0.0) * c[None, :], w)[0]

    def stage(kt, s):
        # a stage weight of 0 is padding: skipped (``stages`` is shared by a batch, so
        # the ``cond`` stays a branch under vmap and costs nothing)
        return jax.lax.cond(s > 0, lambda k: lbfgs(lambda x: f(x, s), k, iterations)[0],
                            lambda k: k, kt), None

    Kt = jax.lax.scan(stage, jnp.where(lim, K0 / c[None, :], 0.0), stages)[0]
    K = jnp.where(lim, Kt, 0.0) * c[None, :]
    loss, aux = loss_of(K, weights)
    return K, loss, aux


@partial(quick_jit, static_argnames=("n_max",))
def _solve_batch(ss, tau, N, weights, K0, centres, patch_length, stages, *, n_max: int):
    return jax.vmap(lambda s, t, n, k, c: solve_gain_traced(
        s, t, n, weights, k, c, patch_length, n_max, stages, LBFGS_ITERATIONS))(
        ss, tau, N, K0, centres)


def solve_gains(ss: StateSpace, tau, N, weights: LossWeights, K0, centres, patch_length,
                *, n_max: int, stages=PENALTY_STAGES):
    """Optimize K for a batch of designs at once (module docstring).

    Args:
        ss: batched :class:`StateSpace` (leading axis B).
        tau: (B,) [s]; N: (B,) int sub-intervals (``<= n_max``).
        weights: :class:`LossWeights` (shared).
        K0: (B, n_max m, p) start gains [V/V] (zeros: the open loop).
        centres: (B, n_patches) patch centres [m]; patch_length: [m].
        n_max: padded width (static).
        stages: voltage-penalty stage weights (times ``weights.voltage_weight``).

    Returns:
        (K (B, n_max m, p), loss (B,), terms dict of (B,) arrays).
    """
    return _solve_batch(ss, jnp.asarray(tau, jnp.float64), jnp.asarray(N), weights,
                        jnp.asarray(K0, jnp.float64), jnp.asarray(centres, jnp.float64),
                        jnp.asarray(patch_length, jnp.float64),
                        padded_stages(stages), n_max=int(n_max))
