"""The exact voltage limit: a gain that is always feasible, and the deployed gain.

The gain solver (:mod:`jbeam.design.gains`) treats the limit as a penalty on the
gradient path's 32 arrival phases; certification demands ``|u| <= V_lim`` for every
held voltage of every arrival phase of :data:`jbeam.control.arrival.PHASES_CERTIFY`,
over the whole response, on the design model and on the full-order model (the beam as
built). This module closes that gap with an iterate that never leaves the feasible set
(SPEC §17, "an always-feasible gain"):

1. **A feasible start by scaling.** ``K = 0`` is feasible (the open loop is stable and
   drives 0 V). The largest ``alpha`` in ``[0, 1]`` (bisection) with the smooth peak of
   ``alpha K`` below the limit is a strictly feasible start: no start can fail.
2. **A log barrier on a smooth upper bound of the worst held voltage.** With ``u`` every
   held voltage of the first ``weights.voltage_periods`` periods at every certification
   phase on every model, ``s_t(K) = max|u| + (V/t) log sum exp(t (+-u - max|u|) / V)``
   is a smooth bound ``s_t >= max |u|`` (tighter as ``t`` grows), and damped Newton
   (L-BFGS past :data:`NEWTON_MAX_VARIABLES` entries) minimises
   ``quadratic(K) - mu log(1 - s_t(K) / V_c)`` in the sensor-scaled gain through the
   stages of :data:`BARRIER_SCHEDULE` (``mu`` falling, ``t`` rising: each stage's answer
   is strictly feasible for the next, since ``s_t`` falls with ``t``), from a start
   :data:`START_SLACK` inside the limit. A step that would leave the feasible set has
   an infinite value and is never taken. Newton's Hessian is the quadratic cost's exact
   one and a Gauss-Newton one of the barrier term (from the Jacobian of the active held
   voltages, :func:`_barrier_path`). Everything is ``jax.numpy``, one compiled call per
   barrier stage (the host sees each stage end: a progress line, never minutes of
   silence).
3. **The whole response.** The barrier sees the first periods; the exact check
   (:func:`jbeam.design.loop.check_loop`: rho and :func:`~jbeam.design.loop.phase_peaks`
   over the whole response, both models) runs on the answer, and where a later period
   exceeds the limit the gain is scaled down (bisection on the exact check) until it
   does not - the feasibility-restoring step; ``alpha = 0`` always passes.

:func:`deployed_gain` runs the gain solver from each start (K = 0, the LMI gain, a given
gain) one compiled call each, then this step, and keeps the best feasible answer. A start whose
L-BFGS could not descend - it stayed where the loss is at its cap (the loss's smooth
bound on rho is >= 1: no gradient) - is not polished while another start did descend
(:data:`SKIPPED_WORDS`): its polish began from the start scaled down to the limit, a
weak, slowly decaying loop with 10 000 - 12 000 (period, phase) pairs near the limit,
and took 25 - 57 s on the paper's beam with target_damping = [0.2, 0.05, 0.05] or
[0.999999, 0.05, 0.05] (to K = 0's optimum) and on a 0.30 m aluminium-faced beam (to
0.4737 against K = 0's 0.4389).
"""

from __future__ import annotations

import dataclasses
import time
from functools import partial

import jax
import jax.numpy as jnp
import numpy as np
from jax.scipy.special import logsumexp

from jbeam.compilation_cache import quick_jit
from jbeam.design.gains import (
    LBFGS_ITERATIONS,
    PENALTY_STAGES,
    gain_scale,
    lbfgs,
    padded_sampled,
    solve_gains,
)
from jbeam.design.loop import LoopCheck, check_loop, feasible, voltage_starts
from jbeam.design.objective import (
    LOSS_CAP,
    LossWeights,
    apply_gain,
    closed_loop_loss,
    loss_precompute,
    output_rows,
)
from jbeam.model.statespace import StateSpace

__all__ = ["enforce_limit", "solve_gain", "deployed_gain", "GainStart", "BARRIER_SCHEDULE",
           "GAIN_START_WORDS", "SKIPPED_WORDS"]

#: the exact-limit step pads the gain to a multiple of this many blocks: one compilation
#: of the barrier per bucket of N (N is traced), the Newton system at most 3 blocks larger
LIMIT_WIDTH_STEP = 4

#: (mu, t) of the barrier's stages: the barrier weight (the cost's units: the open loop
#: is 1) and the smooth peak's sharpness (1/V_lim units)
BARRIER_SCHEDULE = ((1e-2, 1e2), (1e-3, 3e2), (1e-4, 1e3), (1e-5, 3e3), (1e-6, 1e4),
                    (1e-7, 3e4))
#: Newton (or L-BFGS) iterations per barrier stage at most
BARRIER_ITERATIONS = 60
#: Newton's method up to this many scaled gain entries (its Hessian: one forward-over-
#: reverse pass per entry, and the held voltages' Jacobian one tangent per entry on every
#: model - on 40 elements with 4 + 4 patches, 192 entries against the 240-state FE model,
#: one start's barrier ran past 13 minutes), L-BFGS past it
NEWTON_MAX_VARIABLES = 64
#: trial steps of Newton's backtracking line search, tried in turn (the full step passed
#: in 88 of 153 iterations on the paper's beam: one evaluation instead of eight)
LINE_STEPS = (1.0, 0.5, 0.25, 0.1, 0.03, 0.01, 1e-3, 1e-4)
#: a Newton stage stops when half the squared Newton decrement (the predicted decrease
#: of the stage's cost, whose units are the cost's: the open loop is 1) is below this
NEWTON_TOLERANCE = 1e-10
#: (period, phase) pairs with a held voltage at or above this fraction of the limit
#: enter the barrier (the smooth peak's weight of one at 0.8 x the limit is at most e^-20)
ACTIVE_LEVEL = 0.8
#: active pairs are padded to this many times a power of two (one compilation per size:
#: the paper's beam's candidates have 700-1 100 pairs on the design model and 200-500 on
#: the full-order one; multiples of 256 compiled the barrier three times in one
#: ``jbeam optimize``, 4 s each)
ACTIVE_BUCKET = 512
#: active-set rounds at most (a round adds the pairs that rose over the limit)
ACTIVE_ROUNDS = 3
#: the barrier's limit, a hair inside the gate's (round-off of the exact re-check)
LIMIT_MARGIN = 1e-4
#: the barrier starts this fraction of the limit inside it (a start on the limit's edge
#: costs a Newton step per halving of its slack)
START_SLACK = 1e-2
#: bisection steps of the scalings (start, restore): 2^-40 of the gain
BISECTION_STEPS = 40

#: the gain solver's starts (``gain_starts`` keys, ``optimal (from zero)``) in words
GAIN_START_WORDS = {"zero": "K = 0", "lmi": "the LMI gain", "given": "the optimizer's gain"}
#: a start that is not polished (its L-BFGS stayed at the loss cap), a certificate's
#: ``polish`` (module docstring)
SKIPPED_WORDS = ("not run: no descent from this start; the exact-limit step ran from the "
                 "starts that descended")
#: seconds between two progress lines inside one start's exact-limit step (a line per
#: round always; a line per barrier stage once this long has passed since the last)
HEARTBEAT_SECONDS = 5.0


def _models(ss: StateSpace, full: StateSpace | None, tau, N, n_max: int,
            weights: LossWeights, sampled=None):
    """[(model, padded sampled systems, certification start states (phases, D, n))] per
    model (:func:`jbeam.design.loop.voltage_starts`: delayed starts where samples fall
    inside the tap). ``sampled``: the padded sampled systems per model, if computed."""
    out = []
    for i, s_ in enumerate((ss,) if full is None else (ss, full)):
        sy = padded_sampled(s_, tau, N, n_max) if sampled is None else sampled[i]
        out.append((s_, sy, jnp.asarray(voltage_starts(s_, float(tau), int(N), weights))))
    return out


@partial(quick_jit, static_argnames=("n_max",))
def _limit_arrays(ss, full, tau, N, weights, centres, patch_length, *, n_max: int):
    """The start-independent arrays of the exact-limit step in one compiled call (op by
    op they were ~250 small compilations per model size, ~5 s of a first run with
    ``n_modes = 5``): ``(c, [padded sampled systems per model], pre)`` - the gain's
    column scales [V/V], the tau-rate systems and the cost's K-independent terms."""
    sampled = [padded_sampled(s_, tau, N, n_max)
               for s_ in ((ss,) if full is None else (ss, full))]
    c = gain_scale(ss, tau, weights)
    return c, sampled, loss_precompute(ss, sampled[0], weights, centres, patch_length, N)


def _delayed(R, X, k=None):
    """Outputs ``y_k = sum_d R[k - d] X[:, d]`` (terms with ``d > k`` zero) from output
    rows R (periods, p, n) and delayed starts X (phases, D, n): (periods, phases, p);
    with ``k`` (A,) and X (A, D, n), one pair each: (A, p)."""
    D = X.shape[1]
    Rp = jnp.concatenate([jnp.zeros((D - 1,) + R.shape[1:], R.dtype), R]) if D > 1 else R
    if k is None:
        periods = R.shape[0]
        return sum(jnp.einsum("kpn,sn->ksp", Rp[D - 1 - d:D - 1 - d + periods], X[:, d])
                   for d in range(D))
    return sum(jnp.einsum("apn,an->ap", Rp[k + D - 1 - d], X[:, d]) for d in range(D))


def _pad(kt, c, N, n_max: int):
    """Scaled gain (n_max m, p), its blocks past N zero -> the padded gain [V/V]."""
    m = kt.shape[0] // n_max
    active = (jnp.arange(n_max * m) < N * m)[:, None]
    return jnp.where(active, kt, 0.0) * c[None, :]


@partial(quick_jit, static_argnames=("n_max", "periods"))
def _all_held(kt, models, c, N, *, n_max: int, periods: int):
    """[(periods, phases, n_max m)] held voltages [V] of every model at the scaled gain."""
    K = _pad(kt, c, N, n_max)
    out = []
    for s_, y_, x_ in models:
        M = y_.Phi_tau + y_.Gamma_N @ K @ s_.C
        out.append(apply_gain(K, _delayed(output_rows(s_.C, M, periods), x_)))
    return out


def _held(kt, active, c, N, n_max: int, periods: int):
    """``(u, w)``: the held voltages [V] of the active (period, phase) pairs of every
    model, flat, and their weights (1, or 0 for a padded pair or a gain block past N)."""
    K = _pad(kt, c, N, n_max)
    m = K.shape[0] // n_max
    u_all, w_all = [], []
    for s_, y_, X, k, on in active:
        M = y_.Phi_tau + y_.Gamma_N @ K @ s_.C
        R = output_rows(s_.C, M, periods)                          # (periods, p, n)
        u = apply_gain(K, _delayed(R, X, k))                       # (A, n_max m)
        w = jnp.where((jnp.arange(n_max * m) < N * m)[None, :], on[:, None], 0.0)
        u_all.append(u.ravel())
        w_all.append(w.ravel().astype(u.dtype))
    return jnp.concatenate(u_all), jnp.concatenate(w_all)


def _smooth(u, w, t, limit):
    """``(s_t, weights of +u, weights of -u)``: the smooth peak [V] of the held voltages
    ``u`` with weights ``w`` (:func:`_held`) and its gradient's weights (the softmax of
    ``+-t u / V``: ``ds_t = sum (w_plus - w_minus) du``)."""
    a, b = jnp.concatenate([u, -u]), jnp.concatenate([w, w])
    top = jax.lax.stop_gradient(jnp.max(jnp.where(b > 0, a, -jnp.inf)))
    lse = logsumexp(t * (a - top) / limit, b=b)
    soft = b * jnp.exp(t * (a - top) / limit - lse)
    return top + limit / t * lse, soft[:u.size], soft[u.size:]


def smooth_peak(kt, active, c, N, n_max: int, periods: int, t, limit):
    """``s_t >= max |u|`` [V] over the held voltages of the active (period, phase) pairs
    of every model (module docstring). ``active``: per model ``(model, sampled systems,
    start states of the pairs (A, n), their periods (A,), weights (A,) of 1 or 0)``."""
    return _smooth(*_held(kt, active, c, N, n_max, periods), t, limit)[0]


def _newton(phi, derivatives, x, iterations: int):
    """Damped Newton on ``phi`` (value inf outside its domain) from ``x`` (flat), with
    ``derivatives(x) -> (gradient, Hessian)``: the Hessian's eigenvalues taken in
    absolute value and floored (a descent direction where the cost is not convex), a
    backtracking line search on :data:`LINE_STEPS` that never leaves the domain (the
    steps tried one after another, the first Armijo step taken: most iterations take
    the full step, one evaluation; where the cost is not convex, a short one); stops
    when half the squared Newton decrement ``g^T |H|^-1 g / 2`` is below
    :data:`NEWTON_TOLERANCE` or a step no longer lowers the value."""
    steps = jnp.asarray(LINE_STEPS)
    last = len(LINE_STEPS) - 1

    def body(carry):
        x, v, i, _ = carry
        g, H = derivatives(x)
        lam, Q = jnp.linalg.eigh(0.5 * (H + H.T))
        lam = jnp.abs(lam)
        lam = jnp.maximum(lam, 1e-12 * jnp.max(lam) + 1e-300)
        d = -Q @ ((Q.T @ g) / lam)
        decrement = -(d @ g)                        # g^T |H|^-1 g >= 0

        def accepted(j, f):
            return jnp.isfinite(f) & (f <= v - 1e-4 * steps[j] * decrement)

        j, f = jax.lax.while_loop(
            lambda jf: (jf[0] < last) & ~accepted(*jf),
            lambda jf: (jf[0] + 1, phi(x + steps[jf[0] + 1] * d)),
            (jnp.zeros((), jnp.int32), phi(x + steps[0] * d)))
        moved = accepted(j, f) & (f < v)
        x_new = jnp.where(moved, x + steps[j] * d, x)
        v_new = jnp.where(moved, f, v)
        go = (moved & (v - v_new > 1e-14 * jnp.abs(v))
              & (0.5 * decrement > NEWTON_TOLERANCE))
        return x_new, v_new, i + 1, go

    carry = (x, phi(x), jnp.zeros((), jnp.int32), jnp.asarray(True))
    x, v, i, _ = jax.lax.while_loop(lambda c: (c[2] < iterations) & c[3], body, carry)
    return x, i


@partial(jax.jit, static_argnames=("n_max", "periods", "iterations", "newton"))
def _barrier_path(kt, active, c, weights, pre, schedule, N, scale, *, n_max: int,
                  periods: int, iterations: int, newton: bool):
    """One design's barrier stages from the scaled gain ``kt`` (n_max m, p) on the active
    pairs: with ``scale`` (a traced bool: a round's first stage) the feasible start by
    bisection on ``alpha``, then Newton (or L-BFGS) per stage of ``schedule`` (the host
    passes one stage at a time: one compilation, a progress line between stages) on the
    gain's entries (all n_max m p of the padded gain: N is traced, one compilation
    serves every N <= n_max; the blocks past N have zero gradient and curvature and do
    not move). Newton's Hessian: the quadratic cost's exactly at the stage's start (one
    Hessian-vector product per entry; held through the stage, whose steps are short -
    recomputed every iteration it took twice the time, 2.4 and 3.8 s against 1.2 and
    2.2 s for the default design's two starts, to the same optimum within 1e-9), the
    barrier term's from the Jacobian ``J`` of the active held voltages (forward mode,
    one tangent per entry):
    ``mu / (V_c - s)^2 g g^T + mu / (V_c - s) (t / V) (J^T diag(w) J - g g^T)`` with
    ``g = ds_t`` and ``w`` the smooth peak's softmax weights - the held voltages' own
    curvature dropped (a Gauss-Newton term, PSD; it is ``t u / V`` times smaller than
    the kept one). Returns (kt, alpha of the start, smooth peak at the answer [V],
    iterations).

    Compiled at XLA's default options, not :data:`~jbeam.compilation_cache.QUICK_COMPILE`:
    it runs ~100 Newton iterations per start, and at the quick options each took 4x as
    long (31 against 7.7 ms on the paper's beam, 2-core CPU) for no faster compilation
    (17 s either way)."""
    ss, sy = active[0][0], active[0][1]
    V = weights.voltage_limit
    V_c = V * (1.0 - LIMIT_MARGIN)
    V_s = V_c * (1.0 - START_SLACK)
    N_j = jnp.asarray(N)
    full = lambda z: z.reshape(kt.shape)
    held = lambda z: _held(full(z), active, c, N_j, n_max, periods)
    peak = lambda z, t: _smooth(*held(z), t, V)[0]
    t0 = schedule[0, 1]
    x = _pad(kt, jnp.ones(kt.shape[1], kt.dtype), N_j, n_max).ravel()

    def bisect(_, lohi):
        lo, hi = lohi
        mid = 0.5 * (lo + hi)
        ok = peak(mid * x, t0) < V_s
        return jnp.where(ok, mid, lo), jnp.where(ok, hi, mid)

    alpha = jax.lax.cond(
        scale & ~(peak(x, t0) < V_s),
        lambda: jax.lax.fori_loop(0, BISECTION_STEPS, bisect, (0.0, 1.0))[0].astype(x.dtype),
        lambda: jnp.ones((), x.dtype))
    x = alpha * x

    def quadratic(z):
        _, aux = closed_loop_loss(ss, sy, _pad(full(z), c, N_j, n_max), weights, N=N_j,
                                  pre=pre)
        return aux["quadratic"] + aux["barrier"]

    grad_q = jax.grad(quadratic)
    eye = jnp.eye(x.size, dtype=x.dtype)

    def stage(carry, mu_t):
        x, n = carry
        mu, t = mu_t
        H_q = jax.lax.map(lambda e: jax.jvp(grad_q, (x,), (e,))[1], eye)

        def phi(z):
            slack = 1.0 - peak(z, t) / V_c
            safe = jnp.where(slack > 0, slack, 1.0)
            return jnp.where(slack > 0, quadratic(z) - mu * jnp.log(safe), jnp.inf)

        def derivatives(z):
            g_q = grad_q(z)
            J, (u, w) = jax.jacfwd(lambda y: (lambda uw: (uw[0], uw))(held(y)),
                                   has_aux=True)(z)
            s, w_plus, w_minus = _smooth(u, w, t, V)
            g_s = J.T @ (w_plus - w_minus)
            H_s = t / V * (J.T @ ((w_plus + w_minus)[:, None] * J) - jnp.outer(g_s, g_s))
            r = 1.0 / (V_c - s)
            return (g_q + mu * r * g_s,
                    H_q + mu * (r**2 * jnp.outer(g_s, g_s) + r * H_s))

        if newton:
            x, i = _newton(phi, derivatives, x, iterations)
        else:
            x, i = lbfgs(phi, x, iterations)[0], iterations
        return (x, n + i), None

    (x, n), _ = jax.lax.scan(stage, (x, jnp.zeros((), jnp.int32)), schedule)
    return full(x), alpha, peak(x, schedule[-1, 1]), n


def _active_pairs(held, level: float, previous=None):
    """Per model the (period, phase) pairs with some held voltage at or above ``level``
    [V] (union with ``previous``), as boolean masks (periods, phases)."""
    out = []
    for i, u in enumerate(held):
        on = np.abs(np.asarray(u)).max(axis=2) >= level
        if previous is not None:
            on |= previous[i]
        if not on.any():
            on.flat[int(np.argmax(np.abs(np.asarray(u)).max(axis=2)))] = True
        out.append(on)
    return out


def _active_arrays(models, masks):
    """The pairs of ``masks`` as the arrays :func:`smooth_peak` takes, padded (weight 0)
    to :data:`ACTIVE_BUCKET` times a power of two pairs per model: few distinct
    compilations (at most twice the pairs' work)."""
    out = []
    for (s_, y_, x_), on in zip(models, masks):
        k, ph = np.nonzero(on)
        size = ACTIVE_BUCKET * 2 ** max(0, int(np.ceil(np.log2(k.size / ACTIVE_BUCKET))))
        w = np.zeros(size)
        w[:k.size] = 1.0
        kk, pp = np.zeros(size, dtype=np.int32), np.zeros(size, dtype=np.int32)
        kk[:k.size], pp[:k.size] = k, ph
        out.append((s_, y_, jnp.asarray(np.asarray(x_)[pp]), jnp.asarray(kk), jnp.asarray(w)))
    return out


def _exact_checks(ss, full, tau, N, K, weights) -> tuple:
    """``(reduced check, full-order check or None)`` of gain K: the full-order model is
    checked where there is one and the reduced loop passes (:func:`feasible`)."""
    red = check_loop(ss, tau, N, K, weights)
    if not feasible(red, weights) or full is None:
        return red, None
    return red, check_loop(full, tau, N, K, weights)


def _restore(ss, full, tau, N, K, weights) -> tuple[np.ndarray, float, tuple]:
    """``alpha K`` with the largest ``alpha`` in [0, 1] (bisection) feasible on the exact
    check of every model (rho < 1, whole-response worst-phase peak within the limit);
    ``(K, alpha, (reduced check, full check or None))``."""
    def checks(Kx):
        return _exact_checks(ss, full, tau, N, Kx, weights)

    def ok(ch):
        return feasible(ch[0], weights) and (ch[1] is None or feasible(ch[1], weights))

    ch = checks(K)
    if ok(ch):
        return K, 1.0, ch
    lo, hi, best = 0.0, 1.0, checks(0.0 * K)
    for _ in range(BISECTION_STEPS // 2):
        mid = 0.5 * (lo + hi)
        cm = checks(mid * K)
        if ok(cm):
            lo, best = mid, cm
        else:
            hi = mid
    return lo * K, lo, best


class _Heartbeat:
    """Progress lines of one exact-limit step: ``say(text)`` always writes, ``beat(text)``
    only when :data:`HEARTBEAT_SECONDS` have passed since the last line (None: silent)."""

    def __init__(self, progress, clock=time.perf_counter):
        self.progress, self.clock = progress, clock
        self.last = clock()

    def say(self, text: str) -> None:
        if self.progress is not None:
            self.progress(text)
        self.last = self.clock()

    def beat(self, text: str) -> None:
        if self.clock() - self.last >= HEARTBEAT_SECONDS:
            self.say(text)


@dataclasses.dataclass(frozen=True)
class _LimitSetting:
    """What every start of :func:`enforce_limit` shares (host side): the models with their
    padded sampled systems and certification starts, the column scales ``c`` [V/V], the
    cost's K-independent terms, the weights without the voltage penalty (``w_q``), the
    padded width and the schedule."""

    ss: StateSpace
    full: StateSpace | None
    tau: float
    N: int
    weights: LossWeights
    w_q: LossWeights
    models: list
    c: jnp.ndarray
    pre: object
    n_max: int
    schedule: jnp.ndarray
    iterations: int
    newton: bool


def _limit_setting(ss, full, tau, N, weights, centres, patch_length, schedule,
                   iterations) -> _LimitSetting:
    """The shared part of :func:`enforce_limit` (the arrays in one compiled call,
    :func:`_limit_arrays`; the voltage starts on the host)."""
    m, p = ss.B.shape[1], ss.C.shape[0]
    # the step's own padded width: N rounded up to LIMIT_WIDTH_STEP blocks (one
    # compilation serves that many N; the answer does not depend on it)
    n_max = -(-int(N) // LIMIT_WIDTH_STEP) * LIMIT_WIDTH_STEP
    tau_j, N_j = jnp.asarray(tau, jnp.float64), jnp.asarray(int(N))
    cen = jnp.asarray([0.0]) if centres is None else jnp.asarray(centres, jnp.float64)
    lp = jnp.asarray(1.0 if patch_length is None else patch_length, jnp.float64)
    w_q = dataclasses.replace(weights, voltage_weight=0.0)
    c, sampled, pre = _limit_arrays(ss, full, tau_j, N_j, w_q, cen, lp, n_max=n_max)
    models = _models(ss, full, tau_j, N_j, n_max, weights, sampled)
    return _LimitSetting(ss=ss, full=full, tau=float(tau), N=int(N), weights=weights,
                         w_q=w_q, models=models, c=c, pre=pre, n_max=n_max,
                         schedule=jnp.asarray(schedule, jnp.float64),
                         iterations=int(iterations),
                         newton=n_max * m * p <= NEWTON_MAX_VARIABLES)


def _method(st: _LimitSetting) -> str:
    """The barrier's minimiser in words: ``"Newton"`` or ``"L-BFGS"``."""
    return "Newton" if st.newton else "L-BFGS"


def _barrier_round(st: _LimitSetting, kt, masks, hb: _Heartbeat, label: str):
    """One active-set round: the barrier stages one compiled call each (the feasible
    start scaled in the first), a progress line between stages where the last line is
    :data:`HEARTBEAT_SECONDS` old. Returns ``(kt, alpha, smooth peak [V], iterations)``."""
    active = _active_arrays(st.models, masks)
    N_j, n_total = jnp.asarray(st.N), 0
    stages = st.schedule.shape[0]
    for j in range(stages):
        kt, a, s_end, n = _barrier_path(
            kt, active, st.c, st.w_q, st.pre, st.schedule[j:j + 1], N_j,
            jnp.asarray(j == 0), n_max=st.n_max, periods=int(st.weights.voltage_periods),
            iterations=st.iterations, newton=st.newton)
        if j == 0:
            alpha = float(a)
        n_total += int(n)
        hb.beat(f"exact-limit step from {label}: barrier stage {j + 1}/{stages} done "
                f"({n_total} {_method(st)} iterations so far, smooth peak "
                f"{float(s_end):.4g} V)")
    return kt, alpha, s_end, n_total


def _limit_one(st: _LimitSetting, K0, rounds: int, hb: _Heartbeat, label: str):
    """The exact-limit step from one start ``K0`` (N m, p) [V/V]: active-set rounds of
    the barrier, then the exact whole-response check and the restoring scaling.
    Returns ``(K, info, (reduced LoopCheck, full LoopCheck or None))``."""
    t0 = time.perf_counter()
    m, p = st.ss.B.shape[1], st.ss.C.shape[0]
    N, c, V = st.N, st.c, float(st.weights.voltage_limit)
    kt = np.zeros((st.n_max * m, p))
    kt[:N * m] = K0 / np.asarray(c)[None, :]
    kt = jnp.asarray(kt)
    masks, alpha0, n_it = None, None, 0
    held = _all_held(kt, st.models, c, jnp.asarray(N), n_max=st.n_max,
                     periods=int(st.weights.voltage_periods))
    for r in range(rounds):  # noqa: B007 - r is read after the loop
        masks = _active_pairs(held, ACTIVE_LEVEL * V, masks)
        hb.say(f"exact-limit step from {label}: round {r + 1} (at most {rounds}), log "
               f"barrier on {int(sum(int(k.sum()) for k in masks))} (period, phase) pairs "
               f"near the limit, {st.schedule.shape[0]} stages")
        kt, alpha, s_end, n = _barrier_round(st, kt, masks, hb, label)
        alpha0 = alpha if alpha0 is None else alpha0
        n_it += n
        held = _all_held(kt, st.models, c, jnp.asarray(N), n_max=st.n_max,
                         periods=int(st.weights.voltage_periods))
        if max(float(np.abs(np.asarray(u)).max()) for u in held) <= V:
            break
    K = np.asarray(kt)[:N * m] * np.asarray(c)[None, :]
    K, restored, checks = _restore(st.ss, st.full, st.tau, N, K, st.weights)
    info = {"polish": _limit_words(alpha0, restored), "polished": True,
            "start_scaled_by": alpha0, "restored_by": restored,
            "smooth_peak_V": float(s_end), "polished_quadratic": checks[0].quadratic,
            "polish_rounds": r + 1, "polish_iterations": n_it,
            "polish_max_pairs": int(sum(int(k.sum()) for k in masks)),
            "polish_seconds": time.perf_counter() - t0}
    peaks = f"{max(checks[0].peak_voltage):.4g} V on the {checks[0].states // 2}-mode model"
    if checks[1] is not None:
        peaks += f", {max(checks[1].peak_voltage):.4g} V on the full-order model"
    hb.say(f"exact-limit step from {label}: done in {info['polish_seconds']:.1f} s "
           f"({r + 1} round{'s' if r else ''}, {n_it} {_method(st)} iterations): "
           f"quadratic cost {checks[0].quadratic:.4g}, worst-phase peak {peaks}")
    return K, info, checks


def enforce_limit(ss: StateSpace, full: StateSpace | None, tau: float, N: int,
                  weights: LossWeights, K_starts, *, centres=None, patch_length=None,
                  schedule=BARRIER_SCHEDULE,
                  iterations: int = BARRIER_ITERATIONS, rounds: int = ACTIVE_ROUNDS,
                  labels=None, progress=None):
    """The exact-limit step from each start (module docstring), host wrapper.

    The barrier sees the (period, phase) pairs whose held voltages come within
    :data:`ACTIVE_LEVEL` of the limit (the others are far below it; a smooth peak over
    all 500 000 held voltages of the paper's beam took 7 ms an evaluation); after each
    round every held voltage of the first periods is recomputed, and pairs that rose
    over the limit join the set for another round.

    Args:
        ss, full: the design model and the full-order model (None: the design model
            alone).
        tau [s], N: the sampling; weights: the cost's weights (the limit, the tap).
        K_starts: (S, N m, p) starts [V/V] (the gain solver's answers).
        centres, patch_length: for the overlap term.
        schedule: (mu, t) per barrier stage; iterations: Newton (L-BFGS past
            :data:`NEWTON_MAX_VARIABLES` gain entries) iterations per stage at most;
            rounds: active-set rounds at most.
        labels: each start in words, for ``progress`` (default "start 1", ...).
        progress: optional callable taking one line of text: a line per round and per
            start's end, and one per barrier stage where :data:`HEARTBEAT_SECONDS` have
            passed since the last.

    Returns:
        list of S ``(K (N m, p), info, (reduced LoopCheck, full LoopCheck or None))``:
        every K is feasible on the exact check (stable, within the limit over the whole
        response on every model); ``info`` says how it got there.
    """
    m, p = ss.B.shape[1], ss.C.shape[0]
    st = _limit_setting(ss, full, tau, N, weights, centres, patch_length, schedule,
                        iterations)
    starts = np.asarray(K_starts, dtype=float).reshape(-1, N * m, p)
    labels = list(labels) if labels is not None else [f"start {i + 1}"
                                                      for i in range(len(starts))]
    hb = _Heartbeat(progress)
    return [_limit_one(st, K0, rounds, hb, label) for K0, label in zip(starts, labels)]


def _limit_words(alpha: float, restored: float) -> str:
    """How the exact-limit step got its answer, in words (a certificate's ``polish``)."""
    words = "log barrier on the smooth worst-phase peak"
    if alpha < 1:
        words += f", from the start scaled by {alpha:.4g} to within the limit"
    if restored < 1:
        words += (f", then scaled by {restored:.6g} to hold the limit over the whole "
                  "response")
    return words


@dataclasses.dataclass(frozen=True)
class GainStart:
    """One start of the gain solver and where it ended (host side).

    Attributes:
        name: ``"zero"``, ``"lmi"`` or ``"given"``.
        K: (N m, p) the feasible gain it ended at [V/V].
        reduced, full_order: :class:`~jbeam.design.loop.LoopCheck` of K on each model.
        feasible: stable and within the limit over the whole response on both.
        info: the L-BFGS loss and peak, and the limit step's scalings.
    """

    name: str
    K: np.ndarray
    reduced: LoopCheck
    full_order: LoopCheck | None
    feasible: bool
    info: dict

    def summary(self) -> dict:
        """The ``gain_starts`` entry of a certificate."""
        out = {"quadratic": self.reduced.quadratic, "feasible": self.feasible,
               "peak_voltage_V": max(self.reduced.peak_voltage), "rho": self.reduced.rho}
        if self.full_order is not None:
            out.update(rho_full_order=self.full_order.rho,
                       peak_voltage_full_order_V=max(self.full_order.peak_voltage))
        return {**out, **self.info}


def solve_gain(ss: StateSpace, tau: float, N: int, weights: LossWeights, K0=None, *,
               centres=None, patch_length=None, n_max: int | None = None,
               full: StateSpace | None = None, stages=PENALTY_STAGES):
    """K optimized on the cost for one design, then held to the exact limit on ``ss``
    (and ``full``): :func:`solve_starts` with one start. Returns ``(K (N m, p), info)``."""
    start = solve_starts(ss, full, tau, N, weights, {"start": K0}, centres=centres,
                         patch_length=patch_length, n_max=n_max, stages=stages)[0]
    return start.K, start.info


def _descended(loss) -> np.ndarray:
    """(S,) bool: the starts to polish - those whose L-BFGS loss is below the cap, unless
    none is (then every start, as before: a start must be polished to be feasible)."""
    ok = np.asarray(loss, dtype=float) < LOSS_CAP
    return ok if ok.any() else np.ones_like(ok)


def _unpolished(ss, full, tau, N, K, weights):
    """``(K, info, checks)`` of a start that is not polished (:data:`SKIPPED_WORDS`): its
    L-BFGS answer as it is, checked exactly (the full-order model where the reduced
    loop passes, as :func:`_restore` checks)."""
    return (K, {"polish": SKIPPED_WORDS, "polished": False},
            _exact_checks(ss, full, tau, N, K, weights))


def _volts(v: float) -> str:
    """A voltage [V] in words: ``194 V``, ``8.49 kV``."""
    return f"{v / 1e3:.3g} kV" if abs(v) >= 1e4 else f"{v:.4g} V"


def _lbfgs_words(names, loss, peak_u) -> str:
    """Where each start's L-BFGS ended, in words (a progress line)."""
    return "; ".join(
        f"{GAIN_START_WORDS.get(n, n)}: "
        + (f"loss {float(v):.4g}" if v < LOSS_CAP else "no descent (loss at its cap)")
        + f" at peak {_volts(float(u))}" for n, v, u in zip(names, loss, peak_u))


def solve_starts(ss: StateSpace, full: StateSpace | None, tau: float, N: int,
                 weights: LossWeights, starts: dict, *, centres=None, patch_length=None,
                 n_max: int | None = None, stages=PENALTY_STAGES,
                 progress=None) -> list[GainStart]:
    """The gain solver from every start (one compiled L-BFGS call each, then the
    exact-limit step from each start that descended: :func:`_descended`).
    ``starts``: ``{name: K0 (N m, p) or None (zeros)}``; ``progress``: optional callable
    taking one line of text (the L-BFGS batch, then :func:`enforce_limit`'s lines)."""
    say = progress or (lambda text: None)
    m, p = ss.B.shape[1], ss.C.shape[0]
    n_max = max(int(N), n_max or 0)
    names = list(starts)
    K0 = np.zeros((len(names), n_max * m, p))
    for i, name in enumerate(names):
        if starts[name] is not None:
            K0[i, :N * m] = np.asarray(starts[name], dtype=float)[:N * m]
    c = np.asarray([0.0]) if centres is None else np.asarray(centres, dtype=float)
    lp = 1.0 if patch_length is None else float(patch_length)
    S = len(names)
    words = [GAIN_START_WORDS.get(n, n) for n in names]
    say(f"gain solver: L-BFGS from {' and '.join(words)} (the limit as a penalty, "
        f"{len(stages)} stages of {LBFGS_ITERATIONS} iterations)")
    t0 = time.perf_counter()
    # one start per call: every certification (one start or three) runs the one compiled
    # solver (a batch of three compiled its own, ~4 s cold, for 0.3 s of work warm)
    one = jax.tree_util.tree_map(lambda a: jnp.asarray(a)[None], ss)
    solved = [solve_gains(one, [tau], [N], weights, K0[i:i + 1], c[None], lp,
                          n_max=n_max, stages=stages) for i in range(S)]
    K = np.concatenate([np.asarray(k) for k, _, _ in solved])[:, :N * m]
    loss = np.concatenate([np.asarray(v) for _, v, _ in solved])
    peak_u = np.concatenate([np.asarray(a["peak_u"]) for _, _, a in solved])
    say(f"gain solver: L-BFGS done in {time.perf_counter() - t0:.1f} s - "
        + _lbfgs_words(names, loss, peak_u))
    go = _descended(loss)
    for i in np.flatnonzero(~go):
        say(f"exact-limit step: not run from {words[i]} (its L-BFGS could not descend: "
            "the loss's smooth bound on rho is >= 1 there)")
    polished = iter(enforce_limit(ss, full, tau, N, weights, K[go], centres=centres,
                                  patch_length=patch_length,
                                  labels=[w for w, g in zip(words, go) if g],
                                  progress=progress))
    out = []
    for i, name in enumerate(names):
        Kf, info, (red, fo) = (next(polished) if go[i] else
                               _unpolished(ss, full, tau, N, K[i], weights))
        info = {"lbfgs_loss": float(loss[i]), "lbfgs_peak_u": float(peak_u[i]), **info}
        ok = feasible(red, weights) and (fo is None or feasible(fo, weights))
        out.append(GainStart(name=name, K=Kf, reduced=red, full_order=fo, feasible=ok,
                             info=info))
    return out


def deployed_gain(ss: StateSpace, full: StateSpace | None, tau: float, N: int,
                  weights: LossWeights, starts: dict, **kwargs):
    """The deployed gain: every start solved (:func:`solve_starts`; its keywords, e.g.
    ``progress``, pass through), the best feasible one kept (lowest exact quadratic cost
    on the design model).

    Returns:
        ``(best GainStart, {name: GainStart.summary()})``.
    """
    solved = solve_starts(ss, full, tau, N, weights, starts, **kwargs)
    rank = lambda g: (not g.feasible, g.reduced.quadratic)
    best = min(solved, key=rank)
    return best, {g.name: g.summary() for g in solved}
