"""Does the optimizer find the optimum? (issue 16)

Everything on the default design problem (SPEC §16: the tap lands at any instant, the
phase-averaged cost, the worst-phase voltage limit, the deployed gain optimized on the
cost, certification of the loop as built).

1. **Seeds** (``--parts seeds``). ``jbeam optimize`` of the paper's beam from
   ``--seeds`` seeds: the certified answer of each (cost, layout, tau, N, peak voltage,
   full-order cost, the stages that produced it, wall time and load) and its quadratic
   part against the full-state LQR floor of the same cost, and the spread against the
   best of them. ``--seed-starts brute`` (the default run): the starts are the brute
   force's best layouts and the seed does not enter, so every seed gives the same answer
   by construction; ``--seed-starts random``: the brute force off
   (``exhaustive_max = 0``), the base design and the best of a screen of random
   layouts drawn from the seed (``OptimizeSettings.screen``) - the seed's real effect.
2. **A plain SciPy brute force** (``--parts scipy``) - the bar an optimizer must clear:
   every one of the 420 layouts at tau = 4 ms, N = 10, K optimized from K = 0 by SciPy's
   L-BFGS-B on the cost with the voltage penalty (in sensor-scaled variables, written
   here), then the best ``--polish-top`` layouts with the voltage limit as an exact
   constraint by SciPy's SLSQP on 256 arrival phases, and certified. The same at the
   answer's tau and N (seed 0's, or ``--answer optimize.json``'s). The cost and held
   voltages are jbeam's (tested against NumPy/SciPy references in ``tests/``); the
   optimizers are SciPy's, not jbeam's.
3. **Ablation** (``--parts ablation``) on one seed, the optimizer's stages added in
   turn (:data:`ABLATION`), each answer certified with its provenance string.
4. **A problem brute force cannot do** (``--parts fine``): 40 elements, 4 actuators and
   4 sensors (5.4e9 layouts). Per seed (``--fine-seeds``, 3): the optimizer (a random
   screen, the gradient on tau and the relaxed centres, rounding, the local search)
   against random search, CMA-ES (pycma) and the local search alone, each with the
   optimizer's number of gain solves; each method's best certified from its own gain.
   Best cost against gain solves (figure ``placement_study.png``), the table
   (``placement_study.md``).
5. **The paper's route as an optimizer mode** (``--parts routes``): ``jbeam optimize``
   with ``[control] gain = "lmi"`` (the poles trained through the parametric G, the POF
   LMI at the fixed points) beside the default optimal-gain route, on the paper's beam
   and on the 40-element problem: the value of optimizing K directly.

    python experiments/placement_study.py [--out DIR] [--parts seeds,scipy,ablation,fine,routes]
        [--seeds 5] [--seed-starts brute,random] [--answer optimize.json] [--quick]
        [--fine-certify-top 1] [--fine-seeds 3] [--fine-methods optimizer,random,cma,local]
        [--fine-skip-baseline-certification]

Finished parts are written to ``placement_study.json`` as they finish.
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import sys
import time
import warnings
from pathlib import Path

import jax

jax.config.update("jax_enable_x64", True)

import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

from jbeam.config import Patches, default_config  # noqa: E402
from jbeam.control.arrival import PHASES_CERTIFY  # noqa: E402
from jbeam.design.objective import gain_loss, held_voltages, tap_starts  # noqa: E402
from jbeam.design.problem import DesignProblem, stack, take  # noqa: E402
from jbeam.design.references import (  # noqa: E402
    lqr_bound,
    voltage_limited_lqr_bound,
)
from jbeam.io.controller import dumps  # noqa: E402
from jbeam.io.optimize_report import run_optimize  # noqa: E402
from jbeam.model.statespace import build_state_space  # noqa: E402
from jbeam.search.optimize import (  # noqa: E402
    OptimizeSettings,
    local_search,
    optimize,
    random_layouts,
    snap_layout,
)


def _log(text: str) -> None:
    print(f"[{time.strftime('%H:%M:%S')}] {text}", file=sys.stderr, flush=True)


def _load() -> str:
    """The 1-, 5- and 15-minute load averages (every wall time is reported beside them)."""
    return " ".join(f"{v:.2f}" for v in os.getloadavg())


def _result_provenance(r):
    """The provenance string of an :class:`OptimizeResult`'s best (None if none)."""
    for c, prov in zip(r.candidates, r.provenance, strict=False):
        if c is r.best:
            return prov
    return None


def _answer(cd, weights) -> dict:
    """The numbers of one certified design (or why it is not)."""
    if cd is None or cd.design is None or cd.certificate is None:
        return {"certified": False, "reasons": [] if cd is None else list(cd.reasons)}
    tau, N = float(cd.config.control.tau), int(cd.config.control.N)
    q = cd.certificate.terms["quadratic"]
    lqr = lqr_bound(cd.design.ss, tau, N, weights)
    vl = voltage_limited_lqr_bound(cd.design.ss, tau, N, weights)["cost"]
    full = cd.certificate.full_order or {}
    return {"certified": cd.certified, "loss": cd.loss, "gain": cd.gain,
            "quadratic": q, "lqr_bound": lqr, "quadratic_over_lqr": q / lqr,
            "voltage_limited_lqr": vl, "quadratic_over_voltage_limited_lqr": q / vl,
            "tau_s": tau, "N": N, "peak_voltage_V": max(cd.certificate.peak_voltage),
            "full_order": full,
            "actuator_centres_m": np.atleast_1d(cd.config.patches.actuator_centres).tolist(),
            "sensor_centres_m": np.atleast_1d(cd.config.patches.sensor_centres).tolist(),
            "reasons": list(cd.reasons), "certify_seconds": cd.seconds}


# --- 1. seeds --------------------------------------------------------------------------

def _winner_provenance(summary: dict):
    """The provenance string of ``summary["best"]`` (``optimize.json``'s candidates and
    provenance are in the same order; the best is the lowest-cost certified one)."""
    best = summary.get("best")
    if best is None:
        return None
    for c, prov in zip(summary.get("candidates", []), summary.get("provenance", []),
                       strict=False):
        if c.get("certified") and c.get("loss") == best["certificate"]["loss"]:
            return prov
    return None


def seed_runs(out: Path, seeds: int, settings: OptimizeSettings) -> list[dict]:
    """``jbeam optimize`` (``run_optimize``, as the CLI) from each seed 0..seeds-1.

    With the default settings on the paper's beam the starts are the brute force's best
    layouts and the seed never enters the run (``OptimizeSettings.seed`` is read only by
    the random starts, which run only where there is no brute force): every seed gives
    the same answer by construction. ``settings.exhaustive_max = 0`` (``--seed-starts
    random``) turns the brute force off, so that the starts are the base design and
    the best ``starts - 1`` of ``settings.screen`` random layouts drawn from the seed:
    the seed's real effect."""
    base = default_config()
    runs = []
    for seed in range(seeds):
        _log(f"seed {seed}: jbeam optimize (exhaustive_max = {settings.exhaustive_max})")
        t0 = time.perf_counter()
        summary = run_optimize(base, out / f"seed{seed}",
                               settings=dataclasses.replace(settings, seed=seed),
                               progress=False)
        best = summary["best"]
        ex = summary.get("exhaustive") or {}
        runs.append({
            "seed": seed, "seconds": time.perf_counter() - t0, "load": _load(),
            "best": None if best is None else {
                "loss": best["certificate"]["loss"], "gain": best["gain"],
                "layout": best["layout"], "tau_s": best["tau_s"], "N": best["N"],
                "peak_voltage_V": max(best["certificate"]["peak_voltage_V"]),
                "full_order": best["certificate"].get("full_order"),
                "quadratic_over_lqr": best["quadratic_over_lqr"],
                "quadratic_over_voltage_limited_lqr":
                    best.get("quadratic_over_voltage_limited_lqr")},
            "provenance": _winner_provenance(summary),
            "evaluations": summary.get("evaluations"),
            "brute_force_best_certified": (ex.get("best_certified") or {}).get("loss")})
        _log(f"seed {seed}: {runs[-1]['best']} ({runs[-1]['seconds']:.0f} s, load "
             f"{_load()})")
    return runs


def seed_spread(runs: list[dict]) -> dict:
    """Each seed's certified cost against the best of them: ``(loss / best - 1)``."""
    losses = [r["best"]["loss"] if r["best"] is not None else np.inf for r in runs]
    best = min(losses)
    return {"best": best, "worst": max(losses),
            "over_best": [v / best - 1 for v in losses],
            "max_over_best": max(losses) / best - 1, "target": 0.02}


# --- 2. the plain SciPy brute force ------------------------------------------------------

#: the SciPy brute force's (tau [s], N): the paper's
SCIPY_TAU, SCIPY_N = 4e-3, 10


def _gain(z, ss, scale):
    """``K = z.reshape(N m, p) * scale`` [V/V] and N, from the flat scaled variables."""
    m, p = ss.B.shape[1], ss.C.shape[0]
    N = z.shape[0] // (m * p)
    return z.reshape(N * m, p) * scale, N


def _scaled_loss(z, ss, tau, weights, scale, centres, lp):
    """The cost + voltage penalty of the gain :func:`_gain` makes of ``z``.

    Every model enters as an argument, so one compilation serves all 420 layouts (a closure
    over each layout's model recompiled per layout: ~10 s each, hours for the sweep)."""
    K, N = _gain(z, ss, scale)
    return gain_loss(ss, K, tau, N, weights, centres, lp)[0]


_scaled_loss_vg = jax.jit(jax.value_and_grad(_scaled_loss))


def _scaled_volts(z, ss, sy, starts, scale, periods):
    """Held voltages (flat) of the gain :func:`_gain` makes of ``z``, from ``starts``."""
    K, _ = _gain(z, ss, scale)
    M = sy.Phi_tau + sy.Gamma_N @ K @ ss.C
    return held_voltages(ss, M, K, starts, periods).ravel()


_scaled_volts_jit = jax.jit(_scaled_volts, static_argnums=5)
_scaled_volts_jac = jax.jit(jax.jacfwd(_scaled_volts), static_argnums=5)


def _scipy_gain(problem: DesignProblem, cfg, N: int, *, polish: bool, maxiter: int = 300):
    """K for one layout by SciPy: L-BFGS-B on the cost + voltage penalty from K = 0
    (columns scaled by V_lim over each sensor's worst first-sample signal), then,
    with ``polish``, SLSQP on the quadratic cost with ``|u| <= V_lim`` on every held
    voltage of 256 arrival phases x ``voltage_periods`` periods. Returns (K, loss): the
    penalised loss of L-BFGS-B, or with ``polish`` the quadratic cost."""
    from scipy.optimize import minimize

    w = problem.weights
    ss = build_state_space(cfg)
    tau = jnp.asarray(float(cfg.control.tau))
    m, p = ss.B.shape[1], ss.C.shape[0]
    centres = cfg.patches.centres
    lp = jnp.asarray(float(cfg.patches.length))
    y = np.abs(np.asarray(tap_starts(ss, tau, w)) @ np.asarray(ss.C).T).max(axis=0)
    scale = jnp.asarray(float(w.voltage_limit) / np.maximum(y, 1e-300))

    def fun(z, ww=w):
        v, g = _scaled_loss_vg(jnp.asarray(z), ss, tau, ww, scale, centres, lp)
        return float(v), np.asarray(g, float)

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        res = minimize(fun, np.zeros(N * m * p), jac=True, method="L-BFGS-B",
                       options={"maxiter": maxiter})
    z = res.x
    if polish:
        from jbeam.control.discretise import modal_sampled_systems

        r = ss.omega.shape[0]
        sy = modal_sampled_systems(ss.omega, ss.zeta, ss.B[r:], tau, N)
        starts = tap_starts(ss, tau, dataclasses.replace(w, phases=PHASES_CERTIFY))
        V = float(w.voltage_limit)
        w_q = dataclasses.replace(w, voltage_weight=0.0)
        args = (ss, sy, starts, scale, int(w.voltage_periods))
        g = lambda zz: np.asarray(_scaled_volts_jit(jnp.asarray(zz), *args))
        gj = lambda zz: np.asarray(_scaled_volts_jac(jnp.asarray(zz), *args))
        cons = [{"type": "ineq", "fun": lambda zz: np.concatenate([V - g(zz), V + g(zz)]),
                 "jac": lambda zz: np.concatenate([-gj(zz), gj(zz)])}]
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            res = minimize(lambda zz: fun(zz, w_q), z, jac=True, method="SLSQP",
                           constraints=cons, options={"maxiter": 200, "ftol": 1e-10})
        z = res.x
    K = np.asarray(_gain(jnp.asarray(z), ss, scale)[0])
    # polished: the quadratic cost (the limit is a constraint there; the penalty, which
    # acts above 0.97 V_lim, would count a gain at the limit as infeasible)
    return K, float(gain_loss(ss, jnp.asarray(K), tau, N, w_q if polish else w, centres,
                              lp)[0])


def scipy_brute_force(problem: DesignProblem, tau: float, N: int, polish_top: int,
                      layouts=None) -> dict:
    """Every layout (or ``layouts``) at (tau, N) by SciPy; the best ``polish_top`` polished
    to the exact limit and certified from the SciPy gain."""
    t0 = time.perf_counter()
    base = dataclasses.replace(problem.base, control=dataclasses.replace(
        problem.base.control, tau=tau, N=N))
    layouts = layouts if layouts is not None else problem.layouts()

    def cfg_of(a, s_):
        return problem.layout(a, s_, base)

    rows = []
    for k, (a, s_) in enumerate(layouts):
        _, loss = _scipy_gain(problem, cfg_of(a, s_), N, polish=False)
        rows.append({"actuators": list(a), "sensors": list(s_), "lbfgsb_loss": loss})
        if (k + 1) % 50 == 0:
            _log(f"SciPy brute force at tau = {1e3 * tau:g} ms, N = {N}: {k + 1}/"
                 f"{len(layouts)} layouts ({time.perf_counter() - t0:.0f} s)")
    rows.sort(key=lambda r: r["lbfgsb_loss"] if np.isfinite(r["lbfgsb_loss"]) else np.inf)
    for r in rows[:polish_top]:
        cfg = cfg_of(r["actuators"], r["sensors"])
        K, loss = _scipy_gain(problem, cfg, N, polish=True)
        cd = problem.certify(problem.deployed(cfg), K, routes=("given",))
        r.update({"slsqp_loss": loss, "certified": cd.certified,
                  "certified_loss": cd.loss if cd.certified else None,
                  "reasons": list(cd.reasons)})
    ok = [r for r in rows[:polish_top] if r.get("certified")]
    return {"tau_s": tau, "N": N, "layouts": len(layouts), "polished": polish_top,
            "seconds": time.perf_counter() - t0, "top": rows[:max(polish_top, 10)],
            "best_certified": min(ok, key=lambda r: r["certified_loss"]) if ok else None}


# --- 3. ablation --------------------------------------------------------------------------

#: the ablation's rows: name -> (what differs from the default settings, its stages)
ABLATION = {
    "brute force -> certified": None,
    "brute force -> gradient (tau, N) -> certified": {"local_rounds": 0},
    "brute force -> gradient (tau, N) -> local search -> certified": {},
}


def ablation(out: Path, settings: OptimizeSettings) -> dict:
    """Each stage of the optimizer added in turn on seed 0, each answer certified.

    The optimizer's stages on the paper's beam: the brute force (every layout at the
    base tau and N, gain from K = 0), the gradient on tau and N from its best layouts,
    the local search (one-element moves, swaps, N +- 1) around the best start, then
    certification (the exact voltage limit on every arrival phase, the full-order loop;
    the winner's gain re-solved from K = 0 and the LMI gain too). The gradient cannot be
    switched off (``steps >= 1``); the row without it certifies the brute force's best
    layout directly, its gain solved from K = 0 and from the LMI gain as the winner's is.
    Each row keeps the provenance string of its answer."""
    base = default_config()
    res = {}
    for name, change in ABLATION.items():
        if change is None:
            continue
        _log(f"ablation: {name}")
        r = optimize(base, settings=dataclasses.replace(settings, **change), progress=False)
        res[name] = {**_answer(r.best, r.weights),
                     "provenance": _result_provenance(r),
                     "seconds": r.seconds, "load": _load(),
                     "settings_changed": change, "evaluations": r.evaluations}
        _log(f"ablation: {name}: {res[name].get('loss')} ({r.seconds:.0f} s, load "
             f"{_load()})")
        first = next(iter(ABLATION))
        if first not in res and r.brute_force and r.brute_force.get("best"):
            b = r.brute_force["best"]
            problem = r.problem
            cfg = problem.layout_config(problem.params(), b["actuators"], b["sensors"])
            cfg = dataclasses.replace(cfg, control=dataclasses.replace(cfg.control,
                                                                       gain="optimal"))
            t0 = time.perf_counter()
            cd = problem.certify(cfg, routes=("zero", "lmi"))
            res[first] = {**_answer(cd, r.weights),
                          "provenance": f"brute force #1 (loss {b['loss']:.6g} at tau = "
                                        f"{1e3 * float(base.control.tau):g} ms, N = "
                                        f"{int(base.control.N)}) -> certified from K = 0 "
                                        "and the LMI gain",
                          "seconds": r.brute_force["seconds"] + time.perf_counter() - t0,
                          "load": _load()}
    return {k: res[k] for k in ABLATION if k in res}


# --- 5. the paper's route as an optimizer mode ---------------------------------------------

def routes(settings: OptimizeSettings, bases: dict) -> dict:
    """``jbeam optimize`` on both gain routes for each problem in ``bases`` (name ->
    config): the deployed gain (K optimized on the cost, the default) and the paper's
    route (``[control] gain = "lmi"``: the poles trained through the parametric G, the
    POF LMI solved in cvxpy at the fixed points, that gain certified). The certified
    answers side by side: the value of optimizing K directly, as a number."""
    res = {}
    for name, base in bases.items():
        row = {}
        for route in ("optimal", "lmi"):
            cfg = dataclasses.replace(base, control=dataclasses.replace(base.control,
                                                                        gain=route))
            _log(f"routes: {name}, gain = {route!r}")
            r = optimize(cfg, settings=settings, progress=False)
            row[route] = {**_answer(r.best, r.weights), "provenance": _result_provenance(r),
                          "seconds": r.seconds, "load": _load(),
                          "evaluations": r.evaluations,
                          "candidates": [{"certified": c.certified, "loss": c.loss,
                                          "reasons": list(c.reasons)[:2]}
                                         for c in r.candidates]}
            if r.best is not None and route == "lmi":
                row[route]["target_damping"] = np.asarray(
                    r.best.config.control.target_damping).tolist()
                row[route]["frequency_ratio"] = np.asarray(
                    r.best.config.control.frequency_ratio).tolist()
            _log(f"routes: {name}, {route}: {row[route].get('loss')} ({r.seconds:.0f} s)")
        o, l_ = row["optimal"].get("loss"), row["lmi"].get("loss")
        row["lmi_over_optimal"] = (l_ / o if o and l_ and row["optimal"]["certified"]
                                   and row["lmi"]["certified"] else None)
        res[name] = row
    return res


# --- 4. the 40-element problem -------------------------------------------------------------

#: the methods of the fine part: the optimizer and what a user would try instead
FINE_METHODS = ("optimizer", "random", "cma", "local")


class _Spent(Exception):
    """The method's budget of gain solves is used up."""


class _Tally:
    """A gain-solve evaluator ``(params, N, K0=None) -> (loss, K)`` with a budget: it
    counts every design solved, keeps the best-so-far curve (one point per solve) and
    the best design (params, N, gain), solves only what is left of the budget and
    raises :class:`_Spent` once nothing is (rows past the budget come back as inf)."""

    def __init__(self, problem: DesignProblem, budget: int, block: int):
        self.problem, self.budget, self.block = problem, int(budget), block
        self.curve: list[float] = []
        self.best, self.best_design = np.inf, None

    def __call__(self, params, N, K0=None):
        left = self.budget - len(self.curve)
        if left <= 0:
            raise _Spent
        N = np.asarray(N)
        n = min(left, int(N.shape[0]))
        part = take(params, slice(0, n))
        losses, Ks = self.problem.solve(part, N[:n], None if K0 is None else
                                        np.asarray(K0)[:n], block=self.block)
        for j, v in enumerate(np.where(np.isfinite(losses), losses, np.inf)):
            if v < self.best:
                self.best = float(v)
                self.best_design = (take(part, j), int(N[j]), np.asarray(Ks[j]))
            self.curve.append(self.best)
        pad = int(N.shape[0]) - n
        return (np.concatenate([losses, np.full(pad, np.inf)]),
                np.concatenate([Ks, np.zeros((pad,) + Ks.shape[1:])]))


def _unit_design(problem: DesignProblem, p0, u):
    """The design a point ``u`` of the unit cube makes (random search and CMA-ES): the
    first m + p coordinates place the patch centres uniformly on the beam, rounded to
    distinct elements (:func:`~jbeam.search.optimize.snap_layout`); the last is tau,
    log-uniform within the search's bounds."""
    base = problem.base
    L, lp = float(base.beam.length), float(base.patches.length)
    m = base.patches.n_actuators
    both = snap_layout(lp / 2 + np.asarray(u[:-1]) * (L - lp), base.beam.n_elements, L)
    t = float(np.clip(u[-1], 1e-9, 1 - 1e-9))
    params = dataclasses.replace(p0, log_tau=jnp.asarray(np.log(t) - np.log1p(-t)))
    return problem.at_layout(params, sorted(both[:m]), sorted(both[m:]))


def _random_search(problem, tally, seed: int, N0: int) -> None:
    """Random layouts and log-uniform tau (seeded), 64 a batch, until the budget ends."""
    rng = np.random.default_rng(seed)
    p0 = problem.params()
    dim = problem.base.patches.n_actuators + problem.base.patches.n_sensors + 1
    while True:
        u = rng.uniform(size=(64, dim))
        tally(stack([_unit_design(problem, p0, x) for x in u]), np.full(64, N0))


def _cma_search(problem, tally, seed: int, N0: int) -> None:
    """CMA-ES as users run it (pycma, its default population, sigma0 = 0.3 on the unit
    cube, bounds [0, 1]) from the base design's centres and tau; each population solved
    in one batched call; a design whose loss is not finite reads as 10 (the open loop
    is 1)."""
    try:
        import cma
    except ImportError as exc:
        raise SystemExit("the fine part's CMA-ES needs pycma: pip install cma (or "
                         "pip install -e '.[test]')") from exc
    base = problem.base
    L, lp = float(base.beam.length), float(base.patches.length)
    lo, hi = float(problem.space.tau_min), float(problem.space.tau_max)
    x0 = np.concatenate([(np.asarray(base.patches.centres) - lp / 2) / (L - lp),
                         [np.log(float(base.control.tau) / lo) / np.log(hi / lo)]])
    es = cma.CMAEvolutionStrategy(np.clip(x0, 0.0, 1.0), 0.3,
                                  {"bounds": [0.0, 1.0], "seed": seed + 1, "verbose": -9})
    p0 = problem.params()
    while True:
        X = es.ask()
        losses, _ = tally(stack([_unit_design(problem, p0, x) for x in X]),
                          np.full(len(X), N0))
        es.tell(X, [float(v) if np.isfinite(v) else 10.0 for v in losses])


def _local_only(problem, tally, seed: int, N0: int, nu: int, n_max: int,
                settings: OptimizeSettings) -> None:
    """The local search alone (:func:`~jbeam.search.optimize.local_search`: moves within
    ``settings.local_reach``, swaps, N +- 1, then jumps (``settings.local_jumps``), at
    the base tau) from the base layout, then
    from random layouts (seeded) each time it stops, until the budget ends."""
    base = problem.base
    m, p = base.patches.n_actuators, base.patches.n_sensors
    n_el = base.beam.n_elements
    cells = snap_layout(np.asarray(base.patches.centres), n_el, float(base.beam.length))
    act, sen = sorted(cells[:m]), sorted(cells[m:])
    p0 = problem.params()
    for k in range(10 ** 6):
        local_search(tally, problem, p0, act, sen, N0, nu, n_max, 10 ** 6,
                     settings.local_reach, settings.local_jumps)
        (act, sen), = random_layouts(n_el, m, p, 1, seed * 10 ** 6 + k)
        act, sen = list(act), list(sen)


def _optimizer_curve(res, settings: OptimizeSettings) -> dict:
    """Where each gradient step's best loss falls on the count of gain solves
    (optimize's own accounting: the starts' gains, then S losses + S re-solved gains a
    step, 3 S at each N move), and the count when the gradient phase ends."""
    S, steps = res.history.shape
    screen = (res.brute_force or {}).get("screen") or {}
    at = int(screen["designs"]) + 1 if screen else S         # the starts' gains
    x = []
    for k in range(1, steps + 1):
        at += S
        x.append(at)
        at += S + (3 * S if k % settings.n_every == 0 and k < steps else 0)
    hist = np.where(np.isfinite(res.history), res.history, np.nan)
    return {"gradient_steps_at": x, "gradient_steps_loss": np.nanmin(hist, axis=0).tolist(),
            "gradient_phase_solves": at}


def _fine_base(n_el: int):
    """The fine problem: 4 + 4 element-sized patches on ``n_el`` elements of the paper's
    beam, spread along it."""
    p = default_config()
    beam = dataclasses.replace(p.beam, n_elements=n_el)
    l = float(beam.length) / n_el
    act = np.ceil(np.asarray([4, 12, 20, 28]) / 40 * n_el)
    sen = np.ceil(np.asarray([8, 16, 24, 36]) / 40 * n_el)
    return dataclasses.replace(p, beam=beam, patches=Patches(
        (act - 0.5) * l, (sen - 0.5) * l, l, 0.0))


def _certified_row(problem, weights, design, certify: bool) -> dict:
    """A baseline's best design: its layout, tau and N, and its certificate from its own
    gain (``certify``; else its search loss only)."""
    params, N, K = design
    cfg = problem.config(params, N=N)
    base = problem.base
    m = base.patches.n_actuators
    both = snap_layout(np.asarray(cfg.patches.centres), base.beam.n_elements,
                       float(base.beam.length))
    act, sen = sorted(both[:m]), sorted(both[m:])
    cfg = problem.layout_config(params, act, sen, N=N)
    row = {"layout": [act, sen], "tau_s": float(cfg.control.tau), "N": int(N)}
    if not certify:
        return {**row, "certified": False, "certification": "skipped"}
    t0 = time.perf_counter()
    cd = problem.certify(problem.deployed(cfg), K, routes=("given",))
    return {**row, **_answer(cd, weights), "certification_seconds": time.perf_counter() - t0}


def fine_mesh(settings: OptimizeSettings, n_el: int = 40, seeds: int = 3, *,
              methods=FINE_METHODS, certify_baselines: bool = True,
              first_seed: int = 0) -> dict:
    """4 + 4 patches on ``n_el`` elements (5.4e9 layouts on 40): per seed, the optimizer
    (a random screen, the gradient on tau and the relaxed centres, rounding, the local
    search, certification of its best candidate from its own gain) against random
    search, CMA-ES and the local search alone, each with the optimizer's number of gain
    solves; each method's best certified from its own gain (the winner's re-solve from
    K = 0 and the LMI gain is skipped: ``recertify_winner = False``). Seeds
    ``first_seed .. first_seed + seeds - 1`` (away from the seeds the optimizer's
    defaults were tried on)."""
    base = _fine_base(n_el)
    N0 = int(base.control.N)
    out = {"n_elements": n_el, "seeds": seeds, "methods": list(methods), "runs": []}
    for seed in range(first_seed, first_seed + seeds):
        s = dataclasses.replace(settings, seed=seed, recertify_winner=False)
        _log(f"{n_el} elements, seed {seed}: optimizer ({s.starts} starts, {s.steps} "
             f"steps, certify_top = {s.certify_top})")
        t0 = time.perf_counter()
        res = optimize(base, settings=s, progress=False)
        problem, budget = res.problem, int(res.evaluations)
        win = (res.search_losses[res.candidates.index(res.best)]
               if res.best is not None else None)
        run = {"seed": seed, "gain_solves": budget, "load": _load(), "optimizer": {
            **_answer(res.best, res.weights), "seconds": time.perf_counter() - t0,
            "search_loss": win, "provenance": _result_provenance(res),
            **_optimizer_curve(res, s)}}
        _log(f"  optimizer: {budget} gain solves, certified "
             f"{run['optimizer'].get('loss')} ({run['optimizer']['seconds']:.0f} s)")
        nu = res.nu
        n_max = problem.space.n_max
        for name in [m for m in methods if m != "optimizer"]:
            tally = _Tally(problem, budget, s.block)
            t0 = time.perf_counter()
            try:
                if name == "random":
                    _random_search(problem, tally, seed, N0)
                elif name == "cma":
                    _cma_search(problem, tally, seed, N0)
                else:
                    _local_only(problem, tally, seed, N0, nu, n_max, s)
            except _Spent:
                pass
            searched = time.perf_counter() - t0
            row = ({"certified": False, "reasons": ["no finite design"]}
                   if tally.best_design is None else
                   _certified_row(problem, res.weights, tally.best_design,
                                  certify_baselines))
            run[name] = {**row, "search_loss": tally.best, "seconds": searched,
                         "curve_at": list(range(1, len(tally.curve) + 1)),
                         "curve": tally.curve}
            _log(f"  {name}: best search loss {tally.best:.4g}, certified "
                 f"{run[name].get('loss')} ({searched:.0f} s search)")
        out["runs"].append(run)
    out["table"] = fine_table(out)
    return out


def fine_table(fm: dict) -> list[dict]:
    """Per method: the certified cost and the search loss of each seed, their best and
    mean, and the seconds (the numbers of the study's table)."""
    rows = []
    for name in fm["methods"]:
        got = [r[name] for r in fm["runs"] if name in r]
        cert = [g["loss"] if g.get("certified") else np.inf for g in got]
        rows.append({"method": name, "certified": cert,
                     "search_loss": [g.get("search_loss") for g in got],
                     "best_certified": float(np.min(cert)) if cert else None,
                     "mean_certified": float(np.mean(cert)) if cert else None,
                     "seconds": [g.get("seconds") for g in got]})
    return rows


def _table_markdown(fm: dict) -> str:
    """The fine part's table in Markdown (one row per method)."""
    f = lambda v: "-" if v is None or not np.isfinite(v) else f"{v:.4f}"
    lines = [f"{fm['n_elements']} elements, 4 + 4 patches; gain solves per seed: "
             + ", ".join(str(r["gain_solves"]) for r in fm["runs"]), "",
             "| method | certified cost per seed | best | mean | search loss per seed "
             "| seconds per seed |", "|---|---|---|---|---|---|"]
    for row in fm["table"]:
        lines.append(f"| {row['method']} | {' / '.join(f(v) for v in row['certified'])} | "
                     f"{f(row['best_certified'])} | {f(row['mean_certified'])} | "
                     f"{' / '.join(f(v) for v in row['search_loss'])} | "
                     f"{' / '.join(f'{v:.0f}' for v in row['seconds'])} |")
    return "\n".join(lines) + "\n"


_COLOURS = {"optimizer": "C3", "random": "0.35", "cma": "C0", "local": "C2"}
_LABELS = {"optimizer": "optimizer (screen, gradient, rounding, local search)",
           "random": "random search", "cma": "CMA-ES (pycma)",
           "local": "local search alone"}


def _figure(fm: dict, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7.6, 5.0))
    styles = ["-", "--", ":", "-."]
    n = max(r["gain_solves"] for r in fm["runs"])
    for k, run in enumerate(fm["runs"]):
        ls = styles[k % len(styles)]
        for name in fm["methods"]:
            d = run.get(name)
            if d is None:
                continue
            c = _COLOURS[name]
            lab = f"{_LABELS[name]}" if k == 0 else None
            if name == "optimizer":
                ax.plot(d["gradient_steps_at"], d["gradient_steps_loss"], ls, lw=0.9,
                        color=c, alpha=0.7, label=lab)
                if d.get("search_loss") is not None:
                    ax.plot([run["gain_solves"]], [d["search_loss"]], "s", color=c, ms=5)
            else:
                ax.step(d["curve_at"], d["curve"], ls, where="post", lw=0.9, color=c,
                        label=lab)
            if d.get("certified"):
                ax.plot([run["gain_solves"]], [d["loss"]], "*", color=c, ms=12, mec="k",
                        mew=0.5)
    ax.plot([], [], "*", color="w", mec="k", ms=10, label="certified best (each seed)")
    ax.plot([], [], "s", color="C3", ms=5,
            label="optimizer after the local search (search loss)")
    ax.set_xlabel("gain solves")
    ax.set_ylabel("phase-averaged cost  (open loop = 1)")
    ax.set_xlim(0, n * 1.05)
    ax.set_title(f"{fm['n_elements']} elements, 4 actuators + 4 sensors: best cost against "
                 f"gain solves, {len(fm['runs'])} seeds (line styles)", fontsize=10)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7.5, loc="upper right")
    fig.text(0.01, 0.01, "A gain solve is one design (layout, tau, N) with its gain K "
             "optimized on the cost, the voltage limit a penalty (curves: search loss, "
             "best so far;\nthe optimizer's gradient steps: the best start's loss, its "
             "voltage-penalty weight growing over the steps). Certified: the exact limit "
             "on every\narrival phase, the reduced and the full-order loop, from the "
             "method's own gain.", fontsize=7, va="bottom")
    fig.tight_layout(rect=(0, 0.1, 1, 1))
    fig.savefig(path, dpi=130)
    plt.close(fig)


def main(argv=None) -> Path:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", default="results/placement_study")
    parser.add_argument("--seeds", type=int, default=5)
    parser.add_argument("--polish-top", type=int, default=5,
                        help="SciPy brute force: layouts polished to the exact limit")
    parser.add_argument("--parts", default="seeds,scipy,ablation,fine,routes",
                        help="comma-separated parts to run (seeds, scipy, ablation, fine, "
                             "routes)")
    parser.add_argument("--seed-starts", default="brute",
                        help="seeds part, comma-separated: 'brute' (the default run: "
                             "the brute force's best layouts are the starts, the seed "
                             "does not enter) and/or 'random' (the brute force off, "
                             "exhaustive_max = 0: the base design and the best of a "
                             "screen of random layouts drawn from the seed)")
    parser.add_argument("--answer", default=None,
                        help="scipy part: an optimize.json whose certified answer's tau "
                             "and N the second SciPy brute force uses (default: seed 0's "
                             "answer of this run's seeds part; none: that brute force is "
                             "skipped)")
    parser.add_argument("--fine-certify-top", type=int, default=1,
                        help="fine part: candidates the optimizer certifies (the "
                             "baselines certify their best one)")
    parser.add_argument("--fine-skip-baseline-certification", action="store_true",
                        help="fine part: compare the baselines' (random search, CMA-ES, "
                             "local search) best by their search loss only")
    parser.add_argument("--fine-seeds", type=int, default=3,
                        help="fine part: seeds of every method")
    parser.add_argument("--fine-first-seed", type=int, default=10,
                        help="fine part: the first seed (default 10: the optimizer's "
                             "defaults were tried on seeds 0 and 1)")
    parser.add_argument("--fine-methods", default=",".join(FINE_METHODS),
                        help="fine part, comma-separated: optimizer (always run: its gain "
                             "solves are every method's budget), random, cma, local")
    parser.add_argument("--quick", action="store_true",
                        help="tiny budgets: a smoke test, not a measurement")
    args = parser.parse_args(argv)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    parts = set(args.parts.split(","))
    bad = parts - {"seeds", "scipy", "ablation", "fine", "routes"}
    if bad:
        parser.error(f"--parts {args.parts!r}: unknown {sorted(bad)}; allowed: seeds, "
                     "scipy, ablation, fine, routes")
    bad = set(args.seed_starts.split(",")) - {"brute", "random"}
    if bad:
        parser.error(f"--seed-starts {args.seed_starts!r}: unknown {sorted(bad)}; "
                     "allowed: brute, random")
    if args.seeds < 1:
        parser.error(f"--seeds {args.seeds}: must be an integer >= 1")
    if args.fine_certify_top < 1:
        parser.error(f"--fine-certify-top {args.fine_certify_top}: must be an integer >= 1")
    bad = set(args.fine_methods.split(",")) - set(FINE_METHODS)
    if bad:
        parser.error(f"--fine-methods {args.fine_methods!r}: unknown {sorted(bad)}; "
                     f"allowed: {', '.join(FINE_METHODS)}")
    if args.fine_seeds < 1:
        parser.error(f"--fine-seeds {args.fine_seeds}: must be an integer >= 1")
    if args.fine_first_seed < 0:
        parser.error(f"--fine-first-seed {args.fine_first_seed}: must be an integer >= 0")
    if args.polish_top < 1:
        parser.error(f"--polish-top {args.polish_top}: must be an integer >= 1")
    s = OptimizeSettings()
    if args.quick:
        s = dataclasses.replace(s, starts=2, steps=2, certify_top=1, local_rounds=1)
    path = out / "placement_study.json"
    result = {"settings": dataclasses.asdict(s), "quick": args.quick}
    save = lambda: path.write_text(dumps(result, indent=1))
    problem = DesignProblem.from_config(default_config())
    if "seeds" in parts:
        for mode in args.seed_starts.split(","):
            key = "seeds" if mode == "brute" else "seeds_random_starts"
            result[key] = seed_runs(out / key, args.seeds, s if mode == "brute" else
                                    dataclasses.replace(s, exhaustive_max=0))
            result[key + "_spread"] = seed_spread(result[key])
            save()
    if "scipy" in parts:
        some = problem.layouts()[:: 40] if args.quick else None
        result["scipy_brute_force"] = [scipy_brute_force(problem, SCIPY_TAU, SCIPY_N,
                                                         args.polish_top,
                                                         layouts=some)]
        save()
        best = (result.get("seeds") or [{}])[0].get("best")
        if args.answer is not None:
            import json

            ans = json.loads(Path(args.answer).read_text())["best"]
            best = None if ans is None else {"tau_s": ans["tau_s"], "N": ans["N"]}
        if best is not None and (abs(best["tau_s"] - SCIPY_TAU) <= 1e-9
                                 and best["N"] == SCIPY_N):
            result["scipy_brute_force_at_answer"] = ("the answer is at tau = 4 ms, N = 10: "
                                                     "the brute force above")
        elif best is not None:
            result["scipy_brute_force"].append(scipy_brute_force(
                problem, best["tau_s"], best["N"], args.polish_top, layouts=some))
            save()
    if "ablation" in parts:
        result["ablation"] = ablation(out, s)
        save()
    if "routes" in parts:
        bases = {"paper's beam": default_config()}
        if not args.quick:
            bases["40 elements, 4 + 4"] = _fine_base(40)
        result["routes"] = routes(dataclasses.replace(s, recertify_winner=False), bases)
        save()
    if "fine" in parts:
        methods = tuple(args.fine_methods.split(","))
        result["fine_mesh"] = fine_mesh(
            dataclasses.replace(s, certify_top=min(s.certify_top, args.fine_certify_top)),
            n_el=12 if args.quick else 40, seeds=args.fine_seeds, methods=methods,
            certify_baselines=not args.fine_skip_baseline_certification,
            first_seed=args.fine_first_seed)
        save()
        (out / "placement_study.md").write_text(_table_markdown(result["fine_mesh"]))
        _figure(result["fine_mesh"], out / "placement_study.png")
    return path


if __name__ == "__main__":
    print(main())
