"""Issue 18: sweep throughput on the phase-averaged cost, every gain route, against NumPy.

(The NumPy loop runs with one BLAS thread, set here before NumPy loads.)

The paper's beam with the tap landing at any instant of the output period
(``[disturbance] timing = "any"``: the phase-averaged cost of SPEC §16 and the voltage
over 32 arrival phases; ideal impulse, current amplifier - what the NumPy reference
implements). Sections, each printed as a table:

0. the synchronised tap against the phase-averaged cost, surrogate route, batch 1024,
   alternating in one process.
1. **surrogate route** (least-norm ``Gamma_N K = G``: the paper's gradient path, the work
   the earlier 4 590 designs/s figure measured, now on the phase-averaged cost): designs/s
   at each batch size against the plain NumPy/SciPy loop of the same work
   (``numpy_reference.py``: ``scipy.linalg.eigh``, ``solve_discrete_lyapunov``, Van Loan
   ``expm``, ``solve_continuous_lyapunov``), ratio, largest relative loss difference,
   compile time, XLA's memory per design.
2. **deployed routes** (``jbeam.search.sweep``): ``lmi`` - the POF LMI per design (cvxpy,
   host) then the batched cost, against the NumPy loop of the same cost with the same K;
   ``optimal`` - K optimized on the cost per design by the batched L-BFGS
   (``solve_gain_traced``: 3 penalty stages x 60 iterations, each one value_and_grad
   and 8 line-search trials). No NumPy loop of the optimal route: a SciPy optimizer per
   design on the NumPy cost needs finite-difference gradients (40 gains) - not run.
3. value_and_grad / forward at one batch: the surrogate loss, and the loss at a held K
   (the optimizer's envelope gradient).
4. growth with n_el (surrogate route), per design, against NumPy at a few sizes.
5. the cost at a held K, stage by stage (the body of the L-BFGS loop), with and
   without its K-independent terms precomputed.
6. (only when asked) the optimal route alone at ``--optimal-sizes``.
7. (only when asked) the optimal route's gain solve before / after the hoist of the
   cost's K-independent terms and the row chain of the held voltages (the old loss and
   solver copied here), alternating in one process, batch ``--ab-batch``.

    python benchmarks/sweep_phase_averaged.py [--sizes 1 64 1024 16384] [--numpy-max 1024]
        [--deployed 64] [--grad-batch 1024] [--n-el 8 32 128 512] [--sections 0 1 2 3 4 5]
        [--optimal-sizes 1 64 1024] [--ab-batch 64] [--ab-repeats 3] [--threads T]
"""

import argparse
import dataclasses
import os
import sys
import time
from pathlib import Path

# the NumPy loop works on matrices of a few dozen rows: one BLAS thread is its fastest
# setting (threaded BLAS contends with XLA's thread pool)
for _v in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_v, "1")

import jax  # noqa: E402

jax.config.update("jax_enable_x64", True)

import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

sys.path.insert(0, str(Path(__file__).parent))
from numpy_reference import beam_dict, design_loss, weights_dict  # noqa: E402

from jbeam.config import paper_config  # noqa: E402
from jbeam.design.objective import calibrated_weights, decode, default_space  # noqa: E402
from jbeam.search.sweep import (  # noqa: E402
    VMAP_BLOCK,
    batch_evaluator,
    default_threads,
    evaluate_designs,
    lmi_gains,
    needs_blocks,
    random_designs,
)


def problem(n_el: int = 8):
    base = paper_config()
    base = dataclasses.replace(base, disturbance_timing="any",
                               beam=dataclasses.replace(base.beam, n_elements=n_el))
    assert base.disturbance_duration == 0 and base.sensor_amplifier == "current"
    w = calibrated_weights(base)
    return base, w, default_space(base)


def physical(P, base, space):
    def one(p):
        patches, tau, frac, ratio = decode(p, base, space)
        return {"act": patches.actuator_centres, "sen": patches.sensor_centres,
                "tau": tau, "frac": frac, "ratio": ratio}

    return {k: np.asarray(v) for k, v in jax.vmap(one)(P).items()}


def numpy_loop(P, base, w, space, K=None):
    ph, bd, wd = physical(P, base, space), beam_dict(base), weights_dict(w)
    N = int(base.control.N)
    n = ph["tau"].shape[0]
    t0 = time.perf_counter()
    out = [design_loss(bd, ph["act"][i], ph["sen"][i], ph["frac"][i], ph["ratio"][i],
                       float(ph["tau"][i]), N, wd, space.designed, space.placed,
                       gain=None if K is None else K[i]) for i in range(n)]
    return time.perf_counter() - t0, np.array([o["loss"] for o in out])


def compiled(base, w, space, gain, first):
    t0 = time.perf_counter()
    c = batch_evaluator(base, w, space=space, gain=gain).lower(first).compile()
    t_c = time.perf_counter() - t0
    try:
        m = c.memory_analysis()
        mem = m.temp_size_in_bytes + m.argument_size_in_bytes + m.output_size_in_bytes
    except Exception:  # not every backend reports it
        mem = float("nan")
    return c, t_c, mem


def rate(run, n, min_s=2.0):
    run()                                                     # warm-up
    reps, t = 0, 0.0
    while t < min_s or reps < 1:
        t0 = time.perf_counter()
        run()
        t += time.perf_counter() - t0
        reps += 1
    return n * reps / t


def rel(a, b):
    a, b = np.asarray(a), np.asarray(b)
    ok = np.isfinite(b) & (np.abs(b) > 0)
    return float(np.max(np.abs(a[ok] - b[ok]) / np.abs(b[ok]))) if ok.any() else float("nan")


def section_timing(args):
    """Synchronised tap vs phase-averaged cost, surrogate route, alternating in one
    process (the same load for both)."""
    print("\n0. synchronised vs phase-averaged cost, surrogate route, batch 1024")
    runs = {}
    for timing in ("sample", "any"):
        base = dataclasses.replace(paper_config(), disturbance_timing=timing)
        w, space = calibrated_weights(base), default_space(base)
        P = random_designs(base, 1024, seed=1024, space=space)
        c, t_c, _ = compiled(base, w, space, "surrogate", P)
        runs[timing] = lambda P=P, base=base, w=w, space=space, c=c: evaluate_designs(
            P, base, w, chunk_size=1024, evaluator=c, space=space, gain="surrogate")
        print(f"{timing}: compile {t_c:.1f} s", flush=True)
    rates = {k: [] for k in runs}
    for _ in range(3):
        for k, run in runs.items():
            t0 = time.perf_counter()
            run()
            rates[k].append(1024 / (time.perf_counter() - t0))
    print("median designs/s: " + ", ".join(f"{k} {np.median(v):.0f}" for k, v in
                                           rates.items()), flush=True)


def section_surrogate(args):
    base, w, space = problem()
    threads = args.threads or default_threads()
    print("\n1. surrogate route, phase-averaged cost (paper's beam, n_el = 8), "
          f"{threads} host thread(s) as jbeam sweep runs it (chunks of "
          f"ceil(min(batch, 1024) / threads))")
    print(f"{'batch':>6} {'compile [s]':>11} {'jbeam [1/s]':>12} {'numpy [1/s]':>12} "
          f"{'ratio':>7} {'max rel diff':>13} {'KiB/design':>11}")
    for n in args.sizes:
        P = random_designs(base, n, seed=n, space=space)
        chunk = -(-min(n, 1024) // threads)
        c, t_c, mem = compiled(base, w, space, "surrogate",
                               jax.tree_util.tree_map(lambda a: a[:chunk], P))
        ev = lambda: evaluate_designs(P, base, w, chunk_size=chunk, evaluator=c,
                                      space=space, gain="surrogate", threads=threads)
        r_j = rate(ev, n)
        if n <= args.numpy_max:
            t_np, ref = numpy_loop(P, base, w, space)
            r_n = n / t_np
            diff = rel(ev()["loss"], ref)
            txt = f"{r_n:12.1f} {r_j / r_n:7.1f} {diff:13.2e}"
        else:
            txt = f"{'-':>12} {'-':>7} {'-':>13}"
        print(f"{n:>6} {t_c:11.1f} {r_j:12.1f} {txt} {mem / chunk / 1024:11.1f}", flush=True)


def section_deployed(args):
    base, w, space = problem()
    n = args.deployed
    P = random_designs(base, n, seed=11, space=space)
    print(f"\n2. deployed gain routes, batch {n} (phase-averaged cost)")
    t0 = time.perf_counter()
    K, why = lmi_gains(P, base, space)
    t_lmi = time.perf_counter() - t0
    c, t_c, mem = compiled(base, w, space, "lmi",
                           (P, jnp.asarray(np.nan_to_num(K))))
    ev = lambda: evaluate_designs(P, base, w, chunk_size=n, evaluator=c, space=space,
                                  gain="lmi", K=K)
    r_cost = rate(ev, n)
    ok = np.array([y is None for y in why])
    t_np, ref = numpy_loop(jax.tree_util.tree_map(lambda a: a[ok], P), base, w, space,
                           K=K[ok][:, :int(base.control.N) * 2])
    diff = rel(ev()["loss"][ok], ref)
    print(f"lmi: LMI stage {n / t_lmi:.2f} designs/s ({ok.sum()} of {n} designed); "
          f"batched cost {r_cost:.0f} designs/s (compile {t_c:.1f} s, "
          f"{mem / n / 1024:.1f} KiB/design) vs NumPy cost loop {ok.sum() / t_np:.1f}/s "
          f"(ratio {r_cost / (ok.sum() / t_np):.1f}, max rel diff {diff:.2e}); whole "
          f"route {n / (t_lmi + n / r_cost):.2f} designs/s", flush=True)
    section_optimal(args, sizes=[n])


def section_optimal(args, sizes=None):
    """The optimal route alone at each of ``sizes`` (default ``--optimal-sizes``): one
    compile per block size (blocks of at most 64, as ``jbeam sweep`` runs it)."""
    base, w, space = problem()
    for n in sizes or args.optimal_sizes:
        P = random_designs(base, n, seed=11, space=space)
        block = min(n, 64)
        c, t_c, mem = compiled(base, w, space, "optimal",
                               jax.tree_util.tree_map(lambda a: a[:block], P))
        ev = lambda: evaluate_designs(P, base, w, chunk_size=block, evaluator=c,
                                      space=space, gain="optimal")
        t0 = time.perf_counter()
        out = ev()
        r_opt = n / (time.perf_counter() - t0)
        print(f"optimal, batch {n}: {r_opt:.2f} designs/s (compile {t_c:.1f} s, "
              f"{mem / block / 1024:.1f} KiB/design); median quadratic cost "
              f"{np.median(out['quadratic']):.3f} (K = 0: 1), "
              f"{np.mean(out['peak_u'] <= float(base.voltage_limit)):.0%} within the limit; "
              f"load {os.getloadavg()[0]:.1f}", flush=True)


def section_grad(args):
    from jbeam.design.objective import design_loss as jl

    base, w, space = problem()
    n = args.grad_batch
    P = random_designs(base, n, seed=1, space=space)
    block = VMAP_BLOCK if needs_blocks() else None
    K = jnp.asarray(np.random.default_rng(0).standard_normal((n, space.n_max * 2, 2)) * 1e2)
    print(f"\n3. value_and_grad / forward at batch {n}")
    for name, fn, args_ in (
            ("surrogate", lambda b: jnp.sum(jax.lax.map(
                lambda p: jl(p, base, w, space=space)[0], b, batch_size=block)), (P,)),
            ("held K", lambda b: jnp.sum(jax.lax.map(
                lambda pk: jl(pk[0], base, w, space=space, K=pk[1])[0], b,
                batch_size=block)), ((P, K),))):
        res = {}
        for kind, g in (("forward", jax.jit(fn)), ("value_and_grad",
                                                   jax.jit(jax.value_and_grad(fn)))):
            t0 = time.perf_counter()
            cg = g.lower(*args_).compile()
            t_c = time.perf_counter() - t0
            res[kind] = (t_c, rate(lambda: jax.block_until_ready(cg(*args_)), n))
        (cf, rf), (cg_, rg) = res["forward"], res["value_and_grad"]
        print(f"{name}: forward {rf:.0f} designs/s (compile {cf:.1f} s), value_and_grad "
              f"{rg:.0f} designs/s (compile {cg_:.1f} s): ratio {rf / rg:.2f}", flush=True)


def section_growth(args):
    print("\n4. growth with n_el (surrogate route, phase-averaged cost), batch 64")
    print(f"{'n_el':>5} {'jbeam [us/design]':>18} {'numpy [us/design]':>18} {'ratio':>7}"
          f" {'compile [s]':>11}")
    for n_el in args.n_el:
        base, w, space = problem(n_el)
        n = 64
        P = random_designs(base, n, seed=2, space=space)
        c, t_c, _ = compiled(base, w, space, "surrogate", P)
        ev = lambda: evaluate_designs(P, base, w, chunk_size=n, evaluator=c, space=space,
                                      gain="surrogate")
        us = 1e6 / rate(ev, n)
        k = 4 if n_el >= 256 else 16
        t_np, _ = numpy_loop(jax.tree_util.tree_map(lambda a: a[:k], P), base, w, space)
        us_np = 1e6 * t_np / k
        print(f"{n_el:>5} {us:18.1f} {us_np:18.1f} {us_np / us:7.1f} {t_c:11.1f}",
              flush=True)


def _modal_lyapunov_lapack(omega, zeta, R, *, transpose=False):
    """jbeam.control.arrival.modal_lyapunov before issue 18 (per pair a 4 x 4 Kronecker
    system through jnp.linalg.solve: one batched LAPACK call), for the before/after row."""
    from jbeam.control.arrival import _from_blocks, _mode_blocks, _to_blocks

    r = omega.shape[0]
    s = jnp.concatenate([omega, jnp.ones_like(omega)])
    Ab = _mode_blocks(omega, zeta)
    if transpose:
        Rs = R / s[:, None] / s[None, :]
        Ab = jnp.swapaxes(Ab, -1, -2)
    else:
        Rs = s[:, None] * R * s[None, :]
    Rb = _to_blocks(Rs, r)
    eye = jnp.eye(2, dtype=omega.dtype)
    L = (jnp.einsum("ab,icd->iacbd", eye, Ab)[:, None]
         + jnp.einsum("jab,cd->jacbd", Ab, eye)[None, :]).reshape(r, r, 4, 4)
    rhs = jnp.swapaxes(Rb, -1, -2).reshape(r, r, 4)
    x = jnp.linalg.solve(L, rhs[..., None])[..., 0]
    Xs = _from_blocks(jnp.swapaxes(x.reshape(r, r, 2, 2), -1, -2))
    return s[:, None] * Xs * s[None, :] if transpose else Xs / s[:, None] / s[None, :]


def _arrival_terms(ss, tau, lyap):
    """Xbar and W_o of the phase-averaged cost with the given modal Lyapunov solver."""
    from jbeam.control.arrival import _modal_blocks_to_state
    from jbeam.control.discretise import modal_transition

    x_d = ss.E[:, 0]
    Phi = _modal_blocks_to_state(modal_transition(ss.omega, ss.zeta, tau)[0])
    xe = Phi @ x_d
    Xbar = lyap(ss.omega, ss.zeta, jnp.outer(xe, xe) - jnp.outer(x_d, x_d)) / tau
    q = ss.C_tip[0]
    W_o = lyap(ss.omega, ss.zeta, -jnp.outer(q, q), transpose=True)
    return jnp.sum(Xbar) + jnp.sum(W_o)


def section_stages(args):
    from jbeam.control.arrival import discrete_lyapunov_doubling, modal_lyapunov
    from jbeam.control.discretise import modal_sampled_systems
    from jbeam.design.objective import (
        arrival_cost,
        closed_loop_loss,
        held_voltages,
        lyapunov_sum,
        period_cost,
        smooth_spectral_radius,
        tap_starts,
    )
    from jbeam.model.statespace import build_state_space

    base, w, space = problem()
    B = 128                     # one vmap below the batched-LAPACK hang (PITFALLS 10)
    P = random_designs(base, B, seed=5, space=space)
    N = jnp.asarray(int(base.control.N))

    def models(p):
        patches, tau, _, _ = decode(p, base, space)
        cfg = dataclasses.replace(base, patches=patches,
                                  control=dataclasses.replace(base.control, tau=tau))
        ss = build_state_space(cfg)
        r = ss.omega.shape[0]
        return ss, modal_sampled_systems(ss.omega, ss.zeta, ss.B[r:], tau, N,
                                         n_max=space.n_max)

    ss, sy = jax.jit(jax.vmap(models))(P)
    K = jnp.asarray(np.random.default_rng(1).standard_normal((B, space.n_max * 2, 2)) * 1e2)

    def loop(ss, sy, K):
        return sy.Phi_tau + sy.Gamma_N @ K @ ss.C

    def volts_powers(ss, M, K, starts, periods):
        """The held voltages with M^k applied by doubling (5 products for 24 periods)."""
        m, p = ss.B.shape[1], ss.C.shape[0]
        X, A = starts[None], M.T                                 # (1, s, n)
        while X.shape[0] < periods:
            X = jnp.concatenate([X, X @ A])
            A = A @ A
        KC = jnp.einsum("lmp,pn->lmn", K.reshape(-1, m, p), ss.C)
        return jnp.einsum("lmn,ksn->kslm", KC, X[:periods])

    stages = {
        "whole cost, c9a0945 (before)":
            lambda ss, sy, K: _loss_before(ss, sy, K, w, jnp.zeros(1), 1.0, N),
        "whole cost (closed_loop_loss)":
            lambda ss, sy, K: closed_loop_loss(ss, sy, K, w, None, None, N)[0],
    }
    try:                                 # the K-independent terms hoisted (issue 18)
        from jbeam.design.objective import loss_precompute

        pre = jax.jit(jax.vmap(lambda ss, sy: loss_precompute(ss, sy, w, None, None, N)))(
            ss, sy)
        stages["whole cost, terms precomputed"] = (
            lambda ss, sy, K, pre: closed_loop_loss(ss, sy, K, w, None, None, N, pre=pre)[0])
    except ImportError:
        pre = None
    stages |= {
        "  smooth spectral radius": lambda ss, sy, K: smooth_spectral_radius(loop(ss, sy, K)),
        "  period cost (W_tip, W_u)":
            lambda ss, sy, K: sum(jnp.sum(a) for a in period_cost(ss, sy, K, w, N)),
        "  Lyapunov, Kronecker solve": lambda ss, sy, K: jnp.sum(lyapunov_sum(
            0.5 * loop(ss, sy, K) / smooth_spectral_radius(loop(ss, sy, K)),
            jnp.stack([jnp.eye(6), jnp.eye(6)]))),
        "  Lyapunov, doubling (24)": lambda ss, sy, K: jnp.sum(discrete_lyapunov_doubling(
            0.5 * loop(ss, sy, K) / smooth_spectral_radius(loop(ss, sy, K)),
            jnp.stack([jnp.eye(6), jnp.eye(6)]))),
        "  arrival terms (K-independent)": lambda ss, sy, K: sum(
            jnp.sum(a) for a in arrival_cost(ss, sy.tau, jnp.eye(6), jnp.eye(6), w)),
        "  Xbar + W_o, LAPACK 4x4 (before)": lambda ss, sy, K: _arrival_terms(
            ss, sy.tau, _modal_lyapunov_lapack),
        "  Xbar + W_o, closed form (after)": lambda ss, sy, K: _arrival_terms(
            ss, sy.tau, modal_lyapunov),
        "  held voltages, states chain": lambda ss, sy, K: jnp.sum(_held_voltages_before(
            ss, loop(ss, sy, K), K, tap_starts(ss, sy.tau, w), w.voltage_periods) ** 2),
        "  held voltages (library)": lambda ss, sy, K: jnp.sum(held_voltages(
            ss, loop(ss, sy, K), K, tap_starts(ss, sy.tau, w), w.voltage_periods) ** 2),
        "  held voltages, by doubling": lambda ss, sy, K: jnp.sum(volts_powers(
            ss, loop(ss, sy, K), K, tap_starts(ss, sy.tau, w), w.voltage_periods) ** 2),
    }
    print(f"\n5. the cost at a held K, stage by stage (batch {B}, us per design)")
    print(f"{'stage':>34} {'forward':>9} {'value_and_grad':>15}")
    for name, f in stages.items():
        res = []
        a = (ss, sy, K, pre) if "precomputed" in name else (ss, sy, K)
        for g in (jax.vmap(f), jax.vmap(jax.value_and_grad(f, argnums=2))):
            c = jax.jit(g).lower(*a).compile()
            res.append(1e6 / rate(lambda: jax.block_until_ready(c(*a)), B, 1.0))
        print(f"{name:>34} {res[0]:9.1f} {res[1]:15.1f}", flush=True)


def _held_voltages_before(ss, M, K, starts, periods: int):
    """jbeam.design.objective.held_voltages before issue 18's rewrite (the chain of the
    states of every arrival phase, c9a0945)."""
    m, p = ss.B.shape[1], ss.C.shape[0]
    xs = [starts]
    for _ in range(periods - 1):
        xs.append(xs[-1] @ M.T)
    KC = jnp.einsum("lmp,pn->lmn", K.reshape(-1, m, p), ss.C)
    return jnp.einsum("lmn,ksn->kslm", KC, jnp.stack(xs))


def _loss_before(ss, sy, K, w, centres, lp, N):
    """jbeam.design.objective.closed_loop_loss's value before the hoist (c9a0945): every
    K-independent term (tap states, Xbar, W_o, tip quadrature, overlap) recomputed at
    each call, the held voltages by the chain of states."""
    from jbeam.design.objective import (
        arrival_cost,
        lyapunov_sum,
        overlap_penalty,
        period_cost,
        smooth_spectral_radius,
    )

    M = sy.Phi_tau + sy.Gamma_N @ K @ ss.C
    rho = smooth_spectral_radius(M)
    W_tip, W_u = period_cost(ss, sy, K, w, N)
    stable = rho < 1.0
    P_tip, P_u = lyapunov_sum(jnp.where(stable, M, 0.5 * M / rho), jnp.stack([W_tip, W_u]))
    J_tip, J_u, starts = arrival_cost(ss, sy.tau, P_tip, P_u, w)
    u = _held_voltages_before(ss, M, K, starts, w.voltage_periods)
    V = w.voltage_limit
    volt = jnp.sum(jax.nn.relu(jnp.abs(u) / (w.voltage_margin * V) - 1.0) ** 2)
    s = w.rho_sharpness
    barrier = w.rho_weight * jax.nn.softplus(s * (rho - w.rho_max)) / s
    overlap = w.overlap_weight * overlap_penalty(centres, lp)
    total = (J_tip / w.tip_reference + w.effort_weight * J_u / (V**2 * w.effort_time)
             + w.voltage_weight * volt + overlap + barrier)
    return jnp.where(stable, total, 1e3 + barrier + overlap)


def _solve_before(ss, tau, N, weights, K0, centres, lp, n_max, stages, iterations):
    """jbeam.design.gains.solve_gain_traced of c9a0945 (the loss above at every
    L-BFGS evaluation); returns (K, loss)."""
    from jbeam.design.gains import gain_scale
    from jbeam.design.gains import lbfgs as _lbfgs
    from jbeam.design.gains import padded_sampled as _sampled

    sy = _sampled(ss, tau, N, n_max)
    c = gain_scale(ss, tau, weights)
    m = ss.B.shape[1]
    lim = (jnp.arange(n_max * m) < N * m)[:, None]

    def f(Kt, stage):
        w = dataclasses.replace(weights, voltage_weight=weights.voltage_weight * stage)
        return _loss_before(ss, sy, jnp.where(lim, Kt, 0.0) * c[None, :], w, centres, lp, N)

    Kt = jnp.where(lim, K0 / c[None, :], 0.0)
    Kt = jax.lax.scan(lambda kt, s: (jax.lax.cond(
        s > 0, lambda k: _lbfgs(lambda x: f(x, s), k, iterations)[0], lambda k: k, kt),
        None), Kt, stages)[0]
    K = jnp.where(lim, Kt, 0.0) * c[None, :]
    return K, _loss_before(ss, sy, K, weights, centres, lp, N)


def section_optimal_ab(args):
    """The optimal route's gain solve before (c9a0945's loss and solver, copied above)
    and after issue 18's hoist and row chain (the library's ``solve_gain_traced``), both
    compiled in this process and run alternately on the same designs (the same load)."""
    from jbeam.control.discretise import modal_sampled_systems
    from jbeam.design.gains import LBFGS_ITERATIONS, PENALTY_STAGES, solve_gain_traced
    from jbeam.design.objective import closed_loop_loss
    from jbeam.model.statespace import build_state_space

    base, w, space = problem()
    n = args.ab_batch
    P = random_designs(base, n, seed=11, space=space)
    stages = jnp.asarray(PENALTY_STAGES, jnp.float64)
    N = jnp.asarray(int(base.control.N))

    def model(p):
        """One design's state space, tau, patch centres and length."""
        patches, tau, _, _ = decode(p, base, space)
        cfg = dataclasses.replace(base, patches=patches,
                                  control=dataclasses.replace(base.control, tau=tau))
        centres = jnp.concatenate([patches.actuator_centres, patches.sensor_centres])
        return build_state_space(cfg), tau, centres, patches.length

    def one(p, solver):
        ss, tau, centres, lp = model(p)
        m, q = ss.B.shape[1], ss.C.shape[0]
        out = solver(ss, tau, N, w, jnp.zeros((space.n_max * m, q)), centres, lp,
                     space.n_max, stages, LBFGS_ITERATIONS)
        return out[0], out[1]

    def one_loss(p, K, which):
        ss, tau, centres, lp = model(p)
        r = ss.omega.shape[0]
        sy = modal_sampled_systems(ss.omega, ss.zeta, ss.B[r:], tau, N, n_max=space.n_max)
        if which == "before":
            return _loss_before(ss, sy, K, w, centres, lp, N)
        return closed_loop_loss(ss, sy, K, w, centres, lp, N)[0]

    runs = {}
    print(f"\n7. optimal route, gain solve before / after the hoist, batch {n} "
          "(alternating in one process)")
    for name, solver in (("before", _solve_before), ("after", solve_gain_traced)):
        fn = jax.jit(jax.vmap(lambda p, solver=solver: one(p, solver)))
        t0 = time.perf_counter()
        c = fn.lower(P).compile()
        print(f"{name}: compile {time.perf_counter() - t0:.1f} s", flush=True)
        runs[name] = c
    res = {k: jax.block_until_ready(c(P)) for k, c in runs.items()}
    Kb, lb = (np.asarray(a) for a in res["before"])
    Ka, la = (np.asarray(a) for a in res["after"])
    # the cost is the same function to round-off, but 180 L-BFGS iterations from K = 0
    # are not converged: round-off moves the path, so the gains differ a little
    d = (la - lb) / np.abs(lb)
    print(f"optimized loss after vs before: relative change median {np.median(d):+.2e}, "
          f"min {d.min():+.2e}, max {d.max():+.2e}, lower after in {np.mean(d < 0):.0%}; "
          f"median loss {np.median(lb):.4f} -> {np.median(la):.4f}; K max rel diff "
          f"{np.max(np.abs(Ka - Kb)) / np.max(np.abs(Kb)):.2e}", flush=True)
    ok = np.isfinite(lb)
    fb = jax.jit(jax.vmap(lambda p, k: one_loss(p, k, "before")))
    fa = jax.jit(jax.vmap(lambda p, k: one_loss(p, k, "after")))
    print(f"the two costs at the same gains (before's K): max rel diff "
          f"{rel(np.asarray(fa(P, Kb))[ok], np.asarray(fb(P, Kb))[ok]):.2e}", flush=True)
    rates = {k: [] for k in runs}
    for _ in range(args.ab_repeats):
        for k, c in runs.items():
            t0 = time.perf_counter()
            jax.block_until_ready(c(P))
            rates[k].append(n / (time.perf_counter() - t0))
            print(f"  {k}: {rates[k][-1]:.2f} designs/s (load {os.getloadavg()[0]:.1f})",
                  flush=True)
    mb, ma = np.median(rates["before"]), np.median(rates["after"])
    print(f"median designs/s: before {mb:.2f}, after {ma:.2f} (x{ma / mb:.2f})", flush=True)


def main(argv=None):
    ap = argparse.ArgumentParser()
    ap.add_argument("--sizes", type=int, nargs="+", default=[1, 64, 1024, 16384])
    ap.add_argument("--numpy-max", type=int, default=1024)
    ap.add_argument("--deployed", type=int, default=64)
    ap.add_argument("--optimal-sizes", type=int, nargs="+", default=[1, 64, 1024])
    ap.add_argument("--ab-batch", type=int, default=64)
    ap.add_argument("--ab-repeats", type=int, default=3)
    ap.add_argument("--grad-batch", type=int, default=1024)
    ap.add_argument("--n-el", type=int, nargs="+", default=[8, 32, 128, 512])
    ap.add_argument("--sections", type=int, nargs="+", default=[0, 1, 2, 3, 4, 5])
    ap.add_argument("--threads", type=int, default=None,
                    help="host threads of section 1 (default: jbeam's default_threads())")
    # sections 6 (the optimal route alone at --optimal-sizes) and 7 (its gain solve
    # before / after issue 18's hoist, alternating) are not in the default run
    args = ap.parse_args(argv)
    print(f"devices: {jax.devices()}; load average {os.getloadavg()}")
    for s in args.sections:
        {0: section_timing, 1: section_surrogate, 2: section_deployed, 3: section_grad, 4:
        section_growth,
         5: section_stages, 6: section_optimal, 7: section_optimal_ab}[s](args)
    print(f"\nload average at the end {os.getloadavg()}")


if __name__ == "__main__":
    main()
