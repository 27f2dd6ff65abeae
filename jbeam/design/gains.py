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

from jbeam.compilation_cache import quick_jit
from jbeam.control.discretise import SampledSystems, modal_sampled_systems
from jbeam.design.objective import (
    LossWeights,
    closed_loop_loss,
    held_voltages,
    loss_precompute,
    output_rows,
    tap_starts,
)
from jbeam.model.statespace import StateSpace

__all__ = ["gain_scale", "padded_stages", "solve_gains", "solve_gain", "solve_gain_traced",
           "polish_gain", "PENALTY_STAGES", "LBFGS_ITERATIONS"]

#: voltage-penalty weights of the successive L-BFGS stages (times ``voltage_weight``)
PENALTY_STAGES = (0.01, 1.0, 100.0)
#: L-BFGS iterations per stage
LBFGS_ITERATIONS = 60
#: the polish constrains the held voltages of at least this fraction of the limit
POLISH_LEVEL = 0.8
POLISH_SCREENED_LEVEL = 0.8
#: SLSQP in coordinates that whiten the cost's Hessian at each round's start
POLISH_PRECONDITION = True
#: ... where the round's start has no held voltage above this multiple of the limit; a
#: start further over it is first scaled down to the limit. The paper's beam: the gain
#: solver's starts reach 1.9 and 2.0 x the limit on the full-order model (whitened: 5 -
#: 19 SLSQP iterations per round); the 0.30 m beam's LMI start 128 x (whitened without
#: the scaling, minutes per round)
POLISH_PRECONDITION_MAX = 10.0
#: ... at or within this many arrival phases of a local maximum over the phase
POLISH_REACH = 1
#: a start still more than :data:`POLISH_PRECONDITION_MAX` x the limit after its L-BFGS
#: (scaled down to the limit before the polish) gives up - with the reason in its info -
#: once the polish's set of held voltages near the limit outgrows this many rows.
#: Measured (``polish_max_rows`` of every polish that found a feasible gain): the paper's
#: beam 2 078 (K = 0) and 2 107 (LMI gain); the 0.30 m beam 5 019 and 331 (K = 0) and
#: 6 131 (its LMI start at 25.7 kV, 128 x the limit, scaled down: feasible). The LMI start
#: of the 0.30 m beam's optimized design (22.3 kV, 111 x) grew to 137 813 rows in 4 rounds
#: and 227 SLSQP iterations (7 minutes at load ~4, 13 at load ~7, on 2 cores) and found no
#: feasible point: nearly every arrival phase and period of the scaled gain sits at the
#: limit. With this cap the same kind of start gave up in round 4 (146 109 and 218 447
#: rows) after 59 s and 60 s (load ~3-4).
POLISH_FAR_MAX_ROWS = 20_000
#: ... and gives up after this many seconds of polishing in any case (a safety net under
#: the row cap, which bounds the rows, not the SLSQP iterations on them). Measured: the
#: one far start that polished to a feasible gain (the 0.30 m beam's LMI start, 25.7 kV)
#: did so within the 42 s its whole certification took (load ~3); with the row cap the
#: hopeless ones give up after ~60 s (load ~3-4): 180 s leaves a 3x slower machine room
POLISH_FAR_SECONDS = 180.0
#: a polish running longer than this [s] shows a progress line on stderr
POLISH_PROGRESS_AFTER = 5.0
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
    # the K-independent terms (tap states, Xbar, W_o, tip quadrature, overlap) once per
    # design, not at each of the ~1 600 cost evaluations of the L-BFGS below (only the
    # voltage weight changes between stages: the terms do not depend on it)
    pre = loss_precompute(ss, sy, weights, centres, patch_length, N)

    def f(Kt, stage):
        w = dataclasses.replace(weights, voltage_weight=weights.voltage_weight * stage)
        K = jnp.where(lim, Kt, 0.0) * c[None, :]
        return closed_loop_loss(ss, sy, K, w, centres, patch_length, N, pre=pre)[0]

    Kt = jnp.where(lim, K0 / c[None, :], 0.0)

    def stage(kt, s):
        # a stage weight of 0 is padding: skipped (``stages`` is shared by a batch, so
        # the ``cond`` stays a branch under vmap and costs nothing)
        return jax.lax.cond(s > 0, lambda k: _lbfgs(lambda x: f(x, s), k, iterations)[0],
                            lambda k: k, kt), None

    Kt = jax.lax.scan(stage, Kt, stages)[0]
    K = jnp.where(lim, Kt, 0.0) * c[None, :]
    loss, aux = closed_loop_loss(ss, sy, K, weights, centres, patch_length, N, pre=pre)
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


def solve_gain(ss: StateSpace, tau: float, N: int, weights: LossWeights, K0=None, *,
               centres=None, patch_length=None, n_max: int | None = None,
               polish: bool = True, full: StateSpace | None = None,
               label: str = "the start"):
    """Optimize K for one design (host wrapper of :func:`solve_gains`, then
    :func:`polish_gain` unless ``polish=False``; ``label`` names the start in the polish's
    progress line). Returns ``(K (N m, p), info)``."""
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
                               patch_length=patch_length, n_max=n_max, full=full,
                               label=label)
        info.update(pinfo)
    return K, info


def polish_gain(ss: StateSpace, tau: float, N: int, weights: LossWeights, K, *,
                centres=None, patch_length=None, n_max: int | None = None,
                rounds: int = 4, maxiter: int = 200, full: StateSpace | None = None,
                screen: bool = True, label: str = "the start",
                max_far_rows: int = POLISH_FAR_MAX_ROWS,
                max_far_seconds: float = POLISH_FAR_SECONDS):
    """SLSQP on the cost with the voltage limit as exact constraints (host).

    The constraints are ``|u_{k,l,theta}| <= V_lim`` for the held voltages of the first
    ``weights.voltage_periods`` periods at :data:`jbeam.control.arrival.PHASES_CERTIFY`
    arrival phases that come within 20 % of the limit at the current gain (on the side
    of the limit each is near). Each round re-checks every held voltage of the whole
    response at those phases (rho and the worst-phase peak, as
    :func:`jbeam.design.certify.check_loop` computes them; the cost certificate is
    certification's, once, after the polish) and goes again with the rows near the limit
    at its answer while any is over it. With ``full`` (the full-order model) the held
    voltages of the full-order loop are constrained too, so the limit holds on the beam
    as built, not only on the design model. Returns ``(K, info)``; K is returned
    unchanged if SLSQP does not improve a feasible point, and without a polish if the
    start is unstable on the design model.

    Cost: the constraint values and their Jacobian are computed only for the arrival
    phases that hold an active constraint, from one compiled call per model that gives
    the output rows ``C M^k`` and their Jacobian (:class:`_ActiveRows`; the Jacobian of
    every held voltage - models x periods x 256 phases x N x m rows - is what made a
    72-state full-order model take more than 12 minutes), and SciPy's SLSQP
    subproblem, whose time grows with the number of constraints, gets one row per held
    voltage (the side of the limit it is near) and, with ``screen``, only the phases at
    or next to a local maximum of ``|u|`` over the arrival phase (the neighbouring
    phases of a smooth response give nearly parallel rows). A round whose answer puts a
    held voltage of the first periods outside the set over the limit adds it and goes
    again (the last round takes every row near the limit), so the answer satisfies the
    same constraints as with every row near the limit in the set.

    A start more than :data:`POLISH_PRECONDITION_MAX` x the limit after its L-BFGS is
    scaled down to the limit first; if its set of rows near the limit then grows past
    ``max_far_rows`` (:data:`POLISH_FAR_MAX_ROWS`, from measurements), or its polish runs
    past ``max_far_seconds`` (:data:`POLISH_FAR_SECONDS`), the polish gives up
    (``info["polish"]`` says why, ``info["polish_gave_up"]`` is True) and keeps the best
    feasible point met, if any - the scaled start itself where it is stable and within the
    limit over the whole response. ``info["polish_rounds"]``, ``["polish_slsqp_iterations"]``
    and ``["polish_max_rows"]`` are the rounds SLSQP ran, its iterations and the most
    constraint rows it saw; ``info["polish_stop_rows"]`` (only on a give-up at the row
    cap) the rows near the limit that stopped it, never handed to SLSQP. The time cap is
    wall-clock: for such a start (only one more than 10 x over the limit) the result
    depends on the machine's speed and load. Neither cap touches a start within 10 x the
    limit (the paper's beam: every start is at ~194 V after its L-BFGS). A polish that runs
    longer than :data:`POLISH_PROGRESS_AFTER` seconds shows a progress line on stderr
    (:class:`jbeam.progress.ProgressLine`) naming ``label``, the round, the rows and the
    SLSQP iterations; ``info["polish_seconds"]`` is its wall time.
    """
    import time

    from scipy.optimize import minimize

    from jbeam.control.arrival import PHASES_CERTIFY
    from jbeam.control.injection import spectral_radius
    from jbeam.design.certify import phase_peaks
    from jbeam.progress import ProgressLine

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
    shape = (len(models), periods, int(starts.shape[0]), int(N), m)
    f = lambda z: _polish_quadratic(jnp.asarray(z), ss, sy, cj, w_q, cen, lp, N, n_max)
    g = lambda z: _polish_volts(jnp.asarray(z), models, cj, N, n_max, periods)

    # the feasibility test of each round: rho < 1 and the worst-phase peak of the whole
    # response within the limit on every model, with check_loop's own arithmetic (the
    # unpadded sampled systems, the same phases and phase_peaks)
    hosts = []
    for s_, _, _ in models:
        r_ = s_.omega.shape[0]
        y0 = modal_sampled_systems(s_.omega, s_.zeta, s_.B[r_:], tau, N)
        hosts.append((np.asarray(y0.Phi_tau), np.asarray(y0.Gamma_N), np.asarray(s_.C),
                      np.asarray(tap_starts(s_, tau, w_c))))

    def feasible_at(Kx):
        for Phi, Gam, Cm, X0 in hosts:
            M = Phi + Gam @ Kx @ Cm
            if not spectral_radius(M) < 1:
                return False
            if not phase_peaks(M, Kx.reshape(N, m, p) @ Cm, X0).max() <= V:
                return False
        return True

    Phi0, Gam0, C0, _ = hosts[0]
    rho0 = spectral_radius(Phi0 + Gam0 @ K @ C0)
    if not rho0 < 1:
        # an unstable start (the gain solver could not stabilise the loop from it): its
        # held voltages grow over the periods, nearly every row is near the limit, and
        # the quadratic of an unstable loop is not the cost - nothing to polish
        return K, {"polish": f"not run: the start is unstable on the design model "
                             f"(rho = {rho0:.6g})", "polished": False}
    t_start = time.perf_counter()
    bar = ProgressLine()
    shown = [False]

    def show(text, final=False):
        # only a polish that takes a while says so (most take a second or two)
        if shown[0] or time.perf_counter() - t_start >= POLISH_PROGRESS_AFTER:
            bar.update(f"polishing the gain from {label} to the exact voltage limit: {text} "
                       f"({time.perf_counter() - t_start:.0f} s)", final=final)
            shown[0] = not final

    x = (K / c[None, :]).ravel()
    best_x = x if feasible_at(K) else None
    scaled = None
    u_all = np.abs(np.asarray(g(x)))
    u_max = float(np.max(u_all))
    # the start's multiple of the limit on each model (held voltages of the first periods)
    over = [float(np.max(u)) / V for u in u_all]
    far = best_x is None and max(over) > POLISH_PRECONDITION_MAX
    over_words = " and ".join(f"{o:.3g} x the limit on the {name}" for o, name in zip(
        over, ("design model", "full-order model"), strict=False))

    def out_of_time(round_):
        # the time cap's give-up, in one place (checked before a round, after each SLSQP
        # iteration and after the last round)
        found = (f"{max_far_seconds:g} s of polishing found no feasible gain"
                 if best_x is None else f"its polish stopped after {max_far_seconds:g} s")
        return (f"gave up in round {round_}: after its L-BFGS the start's held voltages "
                f"were {over_words}, and {found} (the budget for a start this far over the "
                "limit)")

    if best_x is None and u_max > POLISH_PRECONDITION_MAX * V:
        # a start far over the limit (the gain solver did not bring it down): SLSQP's
        # subproblems from there have thousands of violated rows (63 s for 16 iterations
        # on 10 400 rows, the 0.30 m beam's LMI start at 25.7 kV, then 128 more): start
        # instead from the largest fraction of it (bisection) whose held voltages of the
        # first periods are within the limit - feasible there, and the rounds below
        # polish it on the same constraints as any other start
        lo, hi = 0.0, 1.0
        for _ in range(40):
            mid = 0.5 * (lo + hi)
            if float(np.max(np.abs(np.asarray(g(mid * x))))) <= V_c:
                lo = mid
            else:
                hi = mid
        if lo > 0:
            x, scaled = lo * x, lo
            # within the limit on the first periods; if also over the whole response
            # (and stable), the best feasible point met so far: a give-up keeps it
            if feasible_at(x.reshape(N * m, p) * c[None, :]):
                best_x = x
    best_f = float(f(x)[0]) if best_x is not None else np.inf
    fallback = None                      # feasible, but a held voltage outside the set > V_c
    status = ("kept the start" if scaled is None
              else f"kept the start scaled by {scaled:.6g} to the limit")
    gave_up, stop_rows = None, None
    timed_out = [False]                  # SLSQP stopped by the time cap
    active = np.zeros(0, dtype=np.int64)
    log = []                    # (rows, SLSQP iterations, feasible, missed, cost) per round
    for r in range(rounds):
        u0 = np.asarray(g(x))
        # one constraint per held voltage near the limit, on the side it is near (key
        # ``2 row + 1`` for the negative side: ``-V_c <= u`` is 1.8 V away from an
        # entry at 0.8 V); with ``screen``, only the arrival phases at or next to a local
        # maximum over the phase (the SLSQP subproblem's time grows with the rows; the
        # last round takes every row near the limit)
        scr = screen and r < rounds - 1
        keys = _near_limit(u0, (POLISH_SCREENED_LEVEL if scr else POLISH_LEVEL) * V,
                           screen=scr, reach=POLISH_REACH)
        active = np.union1d(active, keys)
        if active.size == 0:
            i = int(np.argmax(np.abs(u0)))
            active = np.asarray([2 * i + int(u0.ravel()[i] < 0)])
        if far and (timed_out[0] or time.perf_counter() - t_start > max_far_seconds):
            # before this round, or SLSQP of the last one stopped by the cap (that round)
            gave_up = out_of_time(r if timed_out[0] else r + 1)
            break
        if far and active.size > max_far_rows:
            # a start far over the limit whose scaled gain sits at the limit on more rows
            # than any polish that succeeded needed (POLISH_FAR_MAX_ROWS): give up
            gave_up = (f"gave up in round {r + 1}: after its L-BFGS the start's held "
                       f"voltages were {over_words}, and scaled down to the limit "
                       f"{active.size} of them sit near it (more than {max_far_rows}, the "
                       "cap for a start this far over the limit)")
            stop_rows = int(active.size)
            break
        show(f"round {r + 1}/{rounds}, {active.size} constraint rows")
        neg = active % 2 == 1
        order = np.concatenate([np.flatnonzero(~neg), np.flatnonzero(neg)])
        sign = np.where(neg[order], -1.0, 1.0)
        rows = _ActiveRows(active[order] // 2, shape, models)

        def fun(z, rows=rows, sign=sign):
            return V_c - sign * rows.values(z, cj, N, n_max, periods)

        def jac(z, rows=rows, sign=sign):
            return -sign[:, None] * rows.jacobian(z, cj, N, n_max, periods)

        # whitened only from a start near the limit: from a far infeasible one (the LMI
        # start of the 0.30 m beam after L-BFGS, 25.7 kV against 200 V) the whitened
        # SLSQP's subproblems on 11 000 rows ran for minutes
        T = (_preconditioner(f, x) if POLISH_PRECONDITION
             and np.max(np.abs(u0)) <= POLISH_PRECONDITION_MAX * V else np.eye(x.size))

        def fy(y, T=T):
            v, gr = f(T @ y)
            return float(v), T.T @ np.asarray(gr, float)

        cons = [{"type": "ineq", "fun": lambda y, T=T: fun(T @ y),
                 "jac": lambda y, T=T: jac(T @ y) @ T}]
        its = [0]

        def step(_y, r=r, n=active.size, its=its):
            its[0] += 1
            show(f"round {r + 1}/{rounds}, {n} constraint rows, SLSQP iteration {its[0]}")
            if far and time.perf_counter() - t_start > max_far_seconds:
                timed_out[0] = True
                raise StopIteration          # SciPy ends the run (said below)

        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            res = minimize(fy, np.linalg.solve(T, x), jac=True, method="SLSQP",
                           constraints=cons, callback=step,
                           options={"maxiter": maxiter, "ftol": 1e-10})
        x = T @ res.x
        Kx = x.reshape(N * m, p) * c[None, :]
        feasible = feasible_at(Kx)
        val = float(f(x)[0])
        # a held voltage of the first periods over V_c that the set left out: go again
        # (the next round's set has the local maxima over the phase at this answer, the
        # last round every row near the limit), so that the answer is the one the whole
        # set near the limit gives
        missed = np.setdiff1d(_near_limit(np.asarray(g(x)), V_c * (1 + 1e-9)), active)
        log.append((int(active.size), int(res.nit), bool(feasible), int(missed.size), val))
        if feasible and missed.size and (fallback is None or val < fallback[1]):
            fallback = (x, val, f"SLSQP: {res.message}")
        if feasible and not missed.size and val < best_f:
            best_x, best_f, status = x, val, f"SLSQP: {res.message}"
        if feasible and not missed.size:
            break
    if best_x is None and fallback is not None:
        best_x, best_f, status = fallback
    seconds = time.perf_counter() - t_start
    if far and gave_up is None and (timed_out[0] or (best_x is None
                                                     and seconds > max_far_seconds)):
        gave_up = out_of_time(len(log))
    effort = _rounds_info(log)           # the rounds SLSQP ran, the rows SLSQP saw
    if stop_rows is not None:            # the rows near the limit that stopped it (never
        effort["polish_stop_rows"] = stop_rows      # given to SLSQP)
    if best_x is None:
        if gave_up is not None:
            show(f"{gave_up.split(':')[0]}, no feasible point", final=True)
        else:
            show("no feasible point found", final=True)
        why = gave_up or "no feasible point found"
        return K, {"polish": why, "polished": False, "polish_gave_up": gave_up is not None,
                   "polish_seconds": seconds, **effort}
    if scaled is not None and not status.startswith("kept"):
        status += f" (from the start scaled by {scaled:.6g} to the limit)"
    if gave_up is not None:
        status += f"; then {gave_up}"
    show("done", final=True)
    return best_x.reshape(N * m, p) * c[None, :], {"polish": status, "polished": True,
                                                  "polished_quadratic": best_f,
                                                  "polish_gave_up": gave_up is not None,
                                                  "polish_seconds": seconds, **effort}


def _rounds_info(log) -> dict:
    """The polish's effort in two numbers (the per-round log stays out of the report)."""
    return {"polish_rounds": len(log),
            "polish_slsqp_iterations": int(sum(r[1] for r in log)),
            "polish_max_rows": int(max((r[0] for r in log), default=0))}


def _preconditioner(f, x, *, rel: float = 1e-5):
    """T with ``T^T H T ~ I``, H the Hessian of ``f`` (value and gradient) at ``x`` by
    forward differences of the gradient (no compilation; |eigenvalues|, clipped at
    1e-10 of the largest): SLSQP's quasi-Newton matrix starts at the identity, so in
    ``x = T y`` its first steps are Newton steps rather than gradient steps."""
    x = np.asarray(x, dtype=float)
    g0 = np.asarray(f(x)[1], dtype=float)
    h = rel * (1.0 + np.abs(x))
    H = np.empty((x.size, x.size))
    for j in range(x.size):
        e = np.zeros_like(x)
        e[j] = h[j]
        H[:, j] = (np.asarray(f(x + e)[1], dtype=float) - g0) / h[j]
    H = 0.5 * (H + H.T)
    if not np.all(np.isfinite(H)):
        return np.eye(x.size)
    lam, Q = np.linalg.eigh(H)
    lam = np.abs(lam)
    if not lam.max() > 0:
        return np.eye(x.size)
    lam = np.maximum(lam, 1e-10 * lam.max())
    return Q / np.sqrt(lam)[None, :]


def _near_limit(u, level, *, screen: bool = False, reach: int = 1):
    """Keys ``2 row + (u < 0)`` of the held voltages ``u`` (models, periods, phases, N, m)
    with ``|u| >= level``; with ``screen`` only those at or within ``reach`` phases of a
    local maximum of ``|u|`` over the arrival phase (same sign, axis 2)."""
    u = np.asarray(u, dtype=float)
    a = np.abs(u)
    near = a >= level
    if screen and u.shape[2] > 2:
        v = np.where(u >= 0, u, -np.inf), np.where(u < 0, -u, -np.inf)
        keep = np.zeros_like(near)
        for w in v:                       # each side of the limit on its own
            lo = np.concatenate([np.full_like(w[:, :, :1], -np.inf), w[:, :, :-1]], axis=2)
            hi = np.concatenate([w[:, :, 1:], np.full_like(w[:, :, :1], -np.inf)], axis=2)
            peak = (w >= lo) & (w >= hi) & np.isfinite(w)
            nb = peak.copy()
            for d in range(1, int(reach) + 1):
                nb[:, :, d:] |= peak[:, :, :-d]
                nb[:, :, :-d] |= peak[:, :, d:]
            keep |= nb & np.isfinite(w)
        near &= keep
    idx = np.flatnonzero(near.ravel())
    return 2 * idx + (u.ravel()[idx] < 0)


class _ActiveRows:
    """The active constraint rows of the polish, by model and arrival phase.

    ``active`` are flat indices into the (models, periods, phases, N, m) held voltages
    ``u_{k,s,l} = K_l C M^k x_s``; the rows are returned in the order of ``active``.

    One compiled call per model and gain gives the output rows ``R_k = C M^k`` of the
    first periods and their forward-mode Jacobian in the scaled gain (a few
    ``periods x p x n x N m p`` numbers: they do not depend on the arrival phase); the
    values and the Jacobian of the active rows are then contracted on the host with the
    start states of the phases that hold one. The Jacobian of the voltages themselves,
    chunk by chunk of phases, took 37 s of a 113 s ``jbeam design`` on the paper's beam
    (450 calls, load ~4); the rows and their Jacobian are the same for every phase, and
    one call serves ``values`` and ``jacobian`` at the same gain (SLSQP asks for both).
    """

    def __init__(self, active, shape, models):
        self.n = int(np.size(active))
        mod, k, s, l, a = np.unravel_index(np.asarray(active), shape)
        self.parts = []                  # (model, start states of the phases, row picks)
        for i, (s_, y_, x_) in enumerate(models):
            on = np.flatnonzero(mod == i)
            if on.size == 0:
                continue
            ph = np.unique(s[on])
            X = np.asarray(x_)[ph]                                   # (phases, n)
            pos = np.searchsorted(ph, s[on])
            self.parts.append((s_, y_, X, on, (k[on], pos, l[on], a[on])))
        self._memo = (None, None)

    def _rows(self, z, c, N, n_max, periods):
        """[(R (periods, p, n), dR (periods, p, n, d))] per part at the scaled gain z."""
        key = (np.asarray(z, dtype=float).tobytes(), N, n_max, periods)
        if self._memo[0] != key:
            kt = jnp.asarray(z)
            self._memo = (key, [tuple(np.asarray(v) for v in _polish_rows_jacobian(
                kt, s_, y_, c, N, n_max, periods)) for s_, y_, *_ in self.parts])
        return self._memo[1]

    def _gain(self, z, c, N):
        c = np.asarray(c, dtype=float)
        p = c.shape[0]
        m = np.size(z) // (N * p)
        return (np.asarray(z, dtype=float).reshape(N * m, p) * c[None, :]).reshape(
            N, m, p), c, m, p

    def values(self, z, c, N, n_max, periods):
        out = np.empty(self.n)
        Kb, *_ = self._gain(z, c, N)
        for (_s, _y, X, on, (k, pos, l, a)), (R, _) in zip(self.parts,
                                                          self._rows(z, c, N, n_max,
                                                                     periods)):
            Y = R @ X.T                                              # (periods, p, S)
            out[on] = np.einsum("rp,rp->r", Kb[l, a], Y[k, :, pos])
        return out

    def jacobian(self, z, c, N, n_max, periods):
        out = np.empty((self.n, np.size(z)))
        Kb, c, m, p = self._gain(z, c, N)
        for (_s, _y, X, on, (k, pos, l, a)), (R, dR) in zip(self.parts,
                                                           self._rows(z, c, N, n_max,
                                                                      periods)):
            Y = R @ X.T                                              # (periods, p, S)
            Z = np.swapaxes(dR, 2, 3) @ X.T                          # (periods, p, d, S)
            J = np.einsum("rp,rpd->rd", Kb[l, a], Z[k, :, :, pos])
            # the gain's own entries: u = sum_q K[l m + a, q] y_q, K = z c
            cols = ((l * m + a) * p)[:, None] + np.arange(p)[None, :]
            J[np.arange(on.size)[:, None], cols] += c[None, :] * Y[k, :, pos]
            out[on] = J
        return out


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


_polish_quadratic = quick_jit(jax.value_and_grad(_quadratic), static_argnums=(7, 8))
_polish_volts = quick_jit(_held, static_argnums=(3, 4, 5))


def _rows_one(kt, s_, y_, c, N: int, n_max: int, periods: int):
    """(periods, p, n) output rows ``C M^k`` of one model's loop
    (:func:`jbeam.design.objective.output_rows`, as ``held_voltages`` chains them),
    twice: forward-mode Jacobian and aux."""
    K = _pad_scaled(kt, c, N, n_max)
    R = output_rows(s_.C, y_.Phi_tau + y_.Gamma_N @ K @ s_.C, periods)
    return R, R


def _rows_jacobian(kt, s_, y_, c, N: int, n_max: int, periods: int):
    """``(R, dR/dkt)``: rows (periods, p, n) and their Jacobian (periods, p, n, N m p)."""
    dR, R = jax.jacfwd(_rows_one, has_aux=True)(kt, s_, y_, c, N, n_max, periods)
    return R, dR


#: a few dozen inputs, periods x p x n outputs: forward mode
_polish_rows_jacobian = quick_jit(_rows_jacobian, static_argnums=(4, 5, 6))
