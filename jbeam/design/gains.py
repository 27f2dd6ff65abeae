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
* **The limit enforced exactly** at the end (:func:`polish_gain`, host): SLSQP on the
  quadratic cost with ``|u| <= V_lim`` as constraints on the held voltages of every
  arrival phase and period that comes within 10 % of the limit (an active set, grown
  until no held voltage of the whole response exceeds the limit).

The value a design is ranked by is :func:`jbeam.design.objective.closed_loop_loss` of the gain
this module returns - the same function certification evaluates.
"""

from __future__ import annotations

import dataclasses
import warnings
from functools import partial

import jax
import jax.numpy as jnp
import numpy as np

from jbeam.control.discretise import SampledSystems, modal_sampled_systems
from jbeam.design.objective import LossWeights, closed_loop_loss, held_voltages, tap_starts
from jbeam.model.statespace import StateSpace

__all__ = ["gain_scale", "padded_stages", "solve_gains", "solve_gain", "solve_gain_traced",
           "polish_gain", "PENALTY_STAGES", "LBFGS_ITERATIONS"]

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


def _sampled(ss: StateSpace, tau, N, n_max: int) -> SampledSystems:
    r = ss.omega.shape[0]
    return modal_sampled_systems(ss.omega, ss.zeta, ss.B[r:], tau, N, n_max=n_max)


def _lbfgs(f, x0, iterations: int, *, memory: int = LBFGS_MEMORY,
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
    sy = _sampled(ss, tau, N, n_max)
    c = gain_scale(ss, tau, weights)
    m = ss.B.shape[1]
    lim = (jnp.arange(n_max * m) < N * m)[:, None]            # active blocks only

    def f(Kt, stage):
        w = dataclasses.replace(weights, voltage_weight=weights.voltage_weight * stage)
        K = jnp.where(lim, Kt, 0.0) * c[None, :]
        return closed_loop_loss(ss, sy, K, w, centres, patch_length, N)[0]

    Kt = jnp.where(lim, K0 / c[None, :], 0.0)

    def stage(kt, s):
        # a stage weight of 0 is padding: skipped (``stages`` is shared by a batch, so
        # the ``cond`` stays a branch under vmap and costs nothing)
        return jax.lax.cond(s > 0, lambda k: _lbfgs(lambda x: f(x, s), k, iterations)[0],
                            lambda k: k, kt), None

    Kt = jax.lax.scan(stage, Kt, stages)[0]
    K = jnp.where(lim, Kt, 0.0) * c[None, :]
    loss, aux = closed_loop_loss(ss, sy, K, weights, centres, patch_length, N)
    return K, loss, aux


@partial(jax.jit, static_argnames=("n_max",))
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


def solve_gain(ss: StateSpace, tau: float, N: int, weights: LossWeights, K0=None, *,
               centres=None, patch_length=None, n_max: int | None = None,
               polish: bool = True, full: StateSpace | None = None):
    """Optimize K for one design (host wrapper of :func:`solve_gains`, then
    :func:`polish_gain` unless ``polish=False``). Returns ``(K (N m, p), info)``."""
    m, p = ss.B.shape[1], ss.C.shape[0]
    n_max = max(int(N), n_max or 0)
    K0 = np.zeros((N * m, p)) if K0 is None else np.asarray(K0, dtype=float)
    K0p = np.zeros((n_max * m, p))
    K0p[:N * m] = K0
    c = np.asarray([0.0]) if centres is None else np.asarray(centres, dtype=float)
    lp = 1.0 if patch_length is None else float(patch_length)
    batch = jax.tree_util.tree_map(lambda a: jnp.asarray(a)[None], ss)
    K, loss, aux = solve_gains(batch, [tau], [N], weights, K0p[None], c[None], lp,
                               n_max=n_max)
    K = np.asarray(K[0])[:N * m]
    info = {"lbfgs_loss": float(loss[0]), "lbfgs_peak_u": float(aux["peak_u"][0])}
    if polish:
        K, pinfo = polish_gain(ss, tau, N, weights, K, centres=centres,
                               patch_length=patch_length, n_max=n_max, full=full)
        info.update(pinfo)
    return K, info


def polish_gain(ss: StateSpace, tau: float, N: int, weights: LossWeights, K, *,
                centres=None, patch_length=None, n_max: int | None = None,
                rounds: int = 4, maxiter: int = 200, full: StateSpace | None = None):
    """SLSQP on the cost with the voltage limit as exact constraints (host).

    The constraints are ``|u_{k,l,theta}| <= V_lim`` for the held voltages of the first
    ``weights.voltage_periods`` periods at ``weights.phases`` arrival phases that come
    within 10 % of the limit at the current gain (two per entry, by sign); each round
    re-checks every held voltage of the whole response at
    :data:`jbeam.control.arrival.PHASES_CERTIFY` phases
    (:func:`jbeam.design.certify.check_loop`) and adds the violated ones. With ``full``
    (the full-order model) the held voltages of the full-order loop are constrained too,
    so the limit holds on the beam as built, not only on the design model. Returns
    ``(K, info)``; K is returned unchanged if SLSQP does not improve a feasible point.
    """
    from scipy.optimize import minimize

    from jbeam.design.certify import check_loop

    m, p = ss.B.shape[1], ss.C.shape[0]
    K = np.asarray(K, dtype=float)
    n_max = max(int(N), n_max or 0)
    c = np.asarray(gain_scale(ss, tau, weights))
    N_t = jnp.asarray(N)
    sy = _sampled(ss, jnp.asarray(tau, jnp.float64), N_t, n_max)
    w_q = dataclasses.replace(weights, voltage_weight=0.0)
    cen = jnp.asarray([0.0]) if centres is None else jnp.asarray(centres)
    lp = jnp.asarray(1.0 if patch_length is None else patch_length, jnp.float64)
    V = float(weights.voltage_limit)
    from jbeam.control.arrival import PHASES_CERTIFY

    # the constraints use certification's phase grid (a limit held on 32 phases let the
    # peak reach 307 V on 128: SPEC §16), with a hair of margin for the whole response
    w_c = dataclasses.replace(weights, phases=PHASES_CERTIFY)
    starts = tap_starts(ss, sy.tau, w_c)
    V_c = V * (1.0 - 1e-4)
    models = [(ss, sy, starts)]
    if full is not None:                 # the limit holds on the beam as built too
        syf = _sampled(full, jnp.asarray(tau, jnp.float64), N_t, n_max)
        models.append((full, syf, tap_starts(full, sy.tau, w_c)))
    cj = jnp.asarray(c)
    periods = int(weights.voltage_periods)
    f = lambda z: _polish_quadratic(jnp.asarray(z), ss, sy, cj, w_q, cen, lp, N, n_max)
    g = lambda z: _polish_volts(jnp.asarray(z), models, cj, N, n_max, periods)
    gj = lambda z: _polish_volts_jacobian(jnp.asarray(z), models, cj, N, n_max, periods)

    def feasible_at(Kx):
        checks = [check_loop(s_, tau, N, Kx, weights) for s_, _, _ in models]
        return all(c.rho < 1 and max(c.peak_voltage) <= V for c in checks)

    x = (K / c[None, :]).ravel()
    best_x = x if feasible_at(K) else None
    best_f = float(f(x)[0]) if best_x is not None else np.inf
    status = "kept the start"
    active = None
    for _ in range(rounds):
        u0 = np.asarray(g(x)).ravel()
        sel = np.flatnonzero(np.abs(u0) >= 0.8 * V)
        active = sel if active is None else np.union1d(active, sel)
        if active.size == 0:
            active = np.asarray([int(np.argmax(np.abs(u0)))])
        def fun(z, i=active):
            u = np.asarray(g(z)).ravel()[i]
            return np.concatenate([V_c - u, V_c + u])

        def jac(z, i=active):
            J = np.asarray(gj(z)).reshape(-1, z.size)[i]
            return np.concatenate([-J, J])

        cons = [{"type": "ineq", "fun": fun, "jac": jac}]
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            res = minimize(lambda z: tuple(np.asarray(v, float) for v in f(z)), x, jac=True,
                           method="SLSQP", constraints=cons,
                           options={"maxiter": maxiter, "ftol": 1e-10})
        x = res.x
        Kx = x.reshape(N * m, p) * c[None, :]
        feasible = feasible_at(Kx)
        val = float(f(x)[0])
        if feasible and val < best_f:
            best_x, best_f, status = x, val, f"SLSQP: {res.message}"
        if feasible:
            break
    if best_x is None:
        return K, {"polish": "no feasible point found", "polished": False}
    return best_x.reshape(N * m, p) * c[None, :], {"polish": status, "polished": True,
                                                  "polished_quadratic": best_f}


# --- the polish's compiled pieces: module level, so that every design with the same
#     (N, n_max) and model sizes reuses one compilation (they were closures rebuilt on
#     every call: three compilations per certified candidate) ------------------------------

def _pad_scaled(kt, c, N: int, n_max: int):
    """Scaled free entries (N m p,) -> the padded gain (n_max m, p) [V/V]."""
    p = c.shape[0]
    m = kt.size // (N * p)
    K = jnp.zeros((n_max * m, p), jnp.float64)
    return K.at[:N * m].set(kt.reshape(N * m, p) * c[None, :])


def _quadratic(kt, ss, sy, c, w_q, centres, patch_length, N: int, n_max: int):
    _, aux = closed_loop_loss(ss, sy, _pad_scaled(kt, c, N, n_max), w_q, centres,
                              patch_length, jnp.asarray(N))
    return aux["quadratic"] + aux["barrier"]


def _held(kt, models, c, N: int, n_max: int, periods: int):
    """(models, periods, phases, N, m) held voltages of the loops of every model."""
    K = _pad_scaled(kt, c, N, n_max)
    out = []
    for s_, y_, x_ in models:
        M = y_.Phi_tau + y_.Gamma_N @ K @ s_.C
        out.append(held_voltages(s_, M, K, x_, periods)[:, :, :N])
    return jnp.stack(out)


_polish_quadratic = jax.jit(jax.value_and_grad(_quadratic), static_argnums=(7, 8))
_polish_volts = jax.jit(_held, static_argnums=(3, 4, 5))
#: 40-odd inputs, 1e4 outputs: forward mode
_polish_volts_jacobian = jax.jit(jax.jacfwd(_held), static_argnums=(3, 4, 5))
