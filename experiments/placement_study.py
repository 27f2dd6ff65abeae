"""Does the optimizer find the optimum? (issue 16)

Everything on the default design problem (SPEC §16: the tap lands at any instant, the
phase-averaged cost, the worst-phase voltage limit, the deployed gain optimized on the
cost, certification of the loop as built).

1. **Seeds.** The default ``jbeam optimize`` of the paper's beam from ``--seeds`` seeds:
   the certified answer of each (cost, layout, tau, N, peak voltage, full-order cost,
   the stages that produced it, wall time) and its quadratic part against the
   full-state LQR floor of the same cost.
2. **A plain SciPy brute force** - the bar an optimizer must clear: every one of the
   420 layouts at tau = 4 ms, N = 10, K optimized from K = 0 by SciPy's L-BFGS-B on the
   cost with the voltage penalty (in sensor-scaled variables, written here), then the
   best ``--polish-top`` layouts with the voltage limit as an exact constraint by
   SciPy's SLSQP on 256 arrival phases, and certified. The same at the answer's tau
   and N. The cost and held voltages are jbeam's (tested against NumPy/SciPy
   references in ``tests/``); the optimizers are SciPy's, not jbeam's.
3. **Ablation** on one seed: the brute force's best layout certified as it is (no
   gradient, no local search); + the gradient on tau and N (``local_rounds = 0``);
   + the local search (the default). Each certified.
4. **A problem brute force cannot do**: 40 elements, 4 actuators and 4 sensors. The
   optimizer (random starts) against random search with the same number of gain
   solves; best gain-solved cost against solves (figure) and each best certified.

    python experiments/placement_study.py [--out DIR] [--seeds 5] [--quick]

Finished parts are written to ``placement_study.json`` as they finish.
"""

from __future__ import annotations

import argparse
import dataclasses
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
from jbeam.design.problem import DesignProblem, stack  # noqa: E402
from jbeam.design.references import lqr_bound  # noqa: E402
from jbeam.io.controller import dumps  # noqa: E402
from jbeam.io.optimize_report import run_optimize  # noqa: E402
from jbeam.model.statespace import build_state_space  # noqa: E402
from jbeam.search.optimize import OptimizeSettings, optimize  # noqa: E402


def _log(text: str) -> None:
    print(f"[{time.strftime('%H:%M:%S')}] {text}", file=sys.stderr, flush=True)


def _answer(cd, weights) -> dict:
    """The numbers of one certified design (or why it is not)."""
    if cd is None or cd.design is None or cd.certificate is None:
        return {"certified": False, "reasons": [] if cd is None else list(cd.reasons)}
    tau, N = float(cd.config.control.tau), int(cd.config.control.N)
    q = cd.certificate.terms["quadratic"]
    lqr = lqr_bound(cd.design.ss, tau, N, weights)
    full = cd.certificate.full_order or {}
    return {"certified": cd.certified, "loss": cd.loss, "gain": cd.gain,
            "quadratic": q, "lqr_bound": lqr, "quadratic_over_lqr": q / lqr,
            "tau_s": tau, "N": N, "peak_voltage_V": max(cd.certificate.peak_voltage),
            "full_order": full,
            "actuator_centres_m": np.atleast_1d(cd.config.patches.actuator_centres).tolist(),
            "sensor_centres_m": np.atleast_1d(cd.config.patches.sensor_centres).tolist(),
            "reasons": list(cd.reasons)}


# --- 1. seeds --------------------------------------------------------------------------

def seed_runs(out: Path, seeds: int, settings: OptimizeSettings) -> list[dict]:
    """The default ``jbeam optimize`` (``run_optimize``, as the CLI) from each seed."""
    base = default_config()
    runs = []
    for seed in range(seeds):
        _log(f"seed {seed}: jbeam optimize")
        t0 = time.perf_counter()
        summary = run_optimize(base, out / f"seed{seed}",
                               settings=dataclasses.replace(settings, seed=seed),
                               progress=False)
        best = summary["best"]
        ex = summary.get("exhaustive") or {}
        runs.append({
            "seed": seed, "seconds": time.perf_counter() - t0,
            "best": None if best is None else {
                "loss": best["certificate"]["loss"], "gain": best["gain"],
                "layout": best["layout"], "tau_s": best["tau_s"], "N": best["N"],
                "peak_voltage_V": max(best["certificate"]["peak_voltage_V"]),
                "quadratic_over_lqr": best["quadratic_over_lqr"]},
            "provenance": summary.get("provenance", [None])[0],
            "brute_force_best_certified": (ex.get("best_certified") or {}).get("loss")})
        _log(f"seed {seed}: {runs[-1]['best']} ({runs[-1]['seconds']:.0f} s)")
    return runs


# --- 2. the plain SciPy brute force ------------------------------------------------------

def _scipy_gain(problem: DesignProblem, cfg, N: int, *, polish: bool, maxiter: int = 300):
    """K for one layout by SciPy: L-BFGS-B on the cost + voltage penalty from K = 0
    (columns scaled by V_lim over each sensor's worst first-sample signal), then,
    with ``polish``, SLSQP on the quadratic cost with ``|u| <= V_lim`` on every held
    voltage of 256 arrival phases x ``voltage_periods`` periods. Returns (K, loss)."""
    from scipy.optimize import minimize

    w = problem.weights
    ss = build_state_space(cfg)
    tau = float(cfg.control.tau)
    m, p = ss.B.shape[1], ss.C.shape[0]
    centres = np.concatenate([np.atleast_1d(cfg.patches.actuator_centres),
                              np.atleast_1d(cfg.patches.sensor_centres)])
    lp = float(cfg.patches.length)
    y = np.abs(np.asarray(tap_starts(ss, tau, w)) @ np.asarray(ss.C).T).max(axis=0)
    scale = float(w.voltage_limit) / np.maximum(y, 1e-300)
    f = jax.jit(jax.value_and_grad(lambda kt, ww: gain_loss(
        ss, kt.reshape(N * m, p) * scale, tau, N, ww, centres, lp)[0]))
    fun = lambda z, ww=w: tuple(np.asarray(v, float) for v in f(jnp.asarray(z), ww))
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

        def volts(zz):
            K = zz.reshape(N * m, p) * scale
            M = sy.Phi_tau + sy.Gamma_N @ K @ ss.C
            return held_voltages(ss, M, K, starts, w.voltage_periods).ravel()

        g, gj = jax.jit(volts), jax.jit(jax.jacfwd(volts))
        cons = [{"type": "ineq", "fun": lambda zz: np.concatenate(
                    [V - np.asarray(g(jnp.asarray(zz))), V + np.asarray(g(jnp.asarray(zz)))]),
                 "jac": lambda zz: np.concatenate(
                    [-np.asarray(gj(jnp.asarray(zz))), np.asarray(gj(jnp.asarray(zz)))])}]
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            res = minimize(lambda zz: fun(zz, w_q), z, jac=True, method="SLSQP",
                           constraints=cons, options={"maxiter": 200, "ftol": 1e-10})
        z = res.x
    K = z.reshape(N * m, p) * scale
    return K, float(gain_loss(ss, K, tau, N, w, centres, lp)[0])


def scipy_brute_force(problem: DesignProblem, tau: float, N: int, polish_top: int,
                      layouts=None) -> dict:
    """Every layout (or ``layouts``) at (tau, N) by SciPy; the best ``polish_top`` polished
    to the exact limit and certified from the SciPy gain."""
    t0 = time.perf_counter()
    base = dataclasses.replace(problem.base, control=dataclasses.replace(
        problem.base.control, tau=tau, N=N))
    layouts = layouts if layouts is not None else problem.layouts()
    l = float(base.beam.length) / base.beam.n_elements

    def cfg_of(a, s_):
        return dataclasses.replace(base, patches=Patches(
            (np.asarray(a) - 0.5) * l, (np.asarray(s_) - 0.5) * l, base.patches.length,
            base.patches.smoothing))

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
        cfg = dataclasses.replace(cfg, control=dataclasses.replace(cfg.control,
                                                                   gain="optimal"))
        cd = problem.certify(cfg, K, routes=("given",))
        r.update({"slsqp_loss": loss, "certified": cd.certified,
                  "certified_loss": cd.loss if cd.certified else None,
                  "reasons": list(cd.reasons)})
    ok = [r for r in rows[:polish_top] if r.get("certified")]
    return {"tau_s": tau, "N": N, "layouts": len(layouts), "polished": polish_top,
            "seconds": time.perf_counter() - t0, "top": rows[:max(polish_top, 10)],
            "best_certified": min(ok, key=lambda r: r["certified_loss"]) if ok else None}


# --- 3. ablation --------------------------------------------------------------------------

def ablation(out: Path, settings: OptimizeSettings) -> dict:
    """Brute force alone / + gradient / + local search, each certified (seed 0)."""
    base = default_config()
    res = {}
    for name, s in (("gradient", dataclasses.replace(settings, local_rounds=0)),
                    ("gradient + local search", settings)):
        _log(f"ablation: {name}")
        r = optimize(base, settings=s, progress=False)
        res[name] = {**_answer(r.best, r.weights), "provenance": r.provenance[:1],
                     "seconds": r.seconds}
        if "brute force alone" not in res and r.brute_force and r.brute_force.get("best"):
            b = r.brute_force["best"]
            problem = r.problem
            cfg = problem.layout_config(problem.params(), b["actuators"], b["sensors"])
            cfg = dataclasses.replace(cfg, control=dataclasses.replace(cfg.control,
                                                                       gain="optimal"))
            res["brute force alone"] = _answer(problem.certify(cfg, routes=("zero",)),
                                               r.weights)
    return res


# --- 4. the 40-element problem -------------------------------------------------------------

def fine_mesh(settings: OptimizeSettings, n_el: int = 40, seed: int = 12345) -> dict:
    """4 + 4 patches on ``n_el`` elements: the optimizer against random search with the
    same number of gain solves."""
    p = default_config()
    beam = dataclasses.replace(p.beam, n_elements=n_el)
    l = float(beam.length) / n_el
    act = np.ceil(np.asarray([4, 12, 20, 28]) / 40 * n_el)
    sen = np.ceil(np.asarray([8, 16, 24, 36]) / 40 * n_el)
    base = dataclasses.replace(p, beam=beam, patches=Patches(
        (act - 0.5) * l, (sen - 0.5) * l, l, 0.0))
    _log(f"{n_el} elements: optimizer")
    t0 = time.perf_counter()
    res = optimize(base, settings=settings, progress=False)
    grad_seconds = time.perf_counter() - t0
    problem = res.problem
    solves = res.evaluations
    rng = np.random.default_rng(seed)
    p0 = problem.params()
    N0 = int(base.control.N)
    curve, best, best_layout = [], np.inf, None
    _log(f"{n_el} elements: random search, {solves} gain solves")
    t0 = time.perf_counter()
    done = 0
    while done < solves:
        k = min(64, solves - done)
        layouts = []
        for _ in range(k):
            els = rng.choice(np.arange(1, n_el + 1), size=8, replace=False)
            layouts.append((sorted(els[:4].tolist()), sorted(els[4:].tolist())))
        losses, _ = problem.solve(stack([problem.at_layout(p0, a, s_) for a, s_ in layouts]),
                                  np.full(k, N0), block=settings.block)
        for lay, v in zip(layouts, losses, strict=True):
            done += 1
            if np.isfinite(v) and v < best:
                best, best_layout = float(v), lay
            curve.append(best)
    random_seconds = time.perf_counter() - t0
    cfg = problem.layout_config(p0, *best_layout)
    cfg = dataclasses.replace(cfg, control=dataclasses.replace(cfg.control, gain="optimal"))
    rand_cd = problem.certify(cfg, routes=("zero",))
    hist = np.where(np.isfinite(res.history), res.history, np.nan)
    grad_curve = np.fmin.accumulate(np.nanmin(hist, axis=0))
    return {"n_elements": n_el, "gain_solves": solves,
            "optimizer": {**_answer(res.best, res.weights), "seconds": grad_seconds,
                          "curve": grad_curve.tolist(), "solves_per_step": 2 * len(hist),
                          "provenance": res.provenance[:1]},
            "random": {**_answer(rand_cd, res.weights), "seconds": random_seconds,
                       "layout": best_layout, "best_solved": best,
                       "curve": curve[::max(1, len(curve) // 400)]}}


def _figure(fm: dict, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6.5, 3.8))
    g = np.asarray(fm["optimizer"]["curve"], dtype=float)
    start = fm["gain_solves"] - g.size * fm["optimizer"]["solves_per_step"]
    ax.plot(start + np.arange(1, g.size + 1) * fm["optimizer"]["solves_per_step"], g,
            color="C3", label="optimizer: best start's cost (gain solved, with penalty)")
    rc = np.asarray(fm["random"]["curve"], dtype=float)
    ax.plot(np.linspace(1, fm["gain_solves"], rc.size), rc, color="0.4",
            label="random search: best so far (gain solved)")
    for key, colour, name in (("optimizer", "C3", "optimizer"), ("random", "0.4", "random")):
        if fm[key].get("certified"):
            ax.axhline(fm[key]["loss"], color=colour, ls="--",
                       label=f"{name}: its best, certified")
    ax.set_xlabel("gain solves (designs evaluated with their deployed gain)")
    ax.set_ylabel("phase-averaged cost [open loop = 1]")
    ax.set_title(f"{fm['n_elements']} elements, 4 actuators + 4 sensors", fontsize=10)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=130)
    plt.close(fig)


def main(argv=None) -> Path:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", default="results/placement_study")
    parser.add_argument("--seeds", type=int, default=5)
    parser.add_argument("--polish-top", type=int, default=5,
                        help="SciPy brute force: layouts polished to the exact limit")
    parser.add_argument("--parts", default="seeds,scipy,ablation,fine",
                        help="comma-separated parts to run (seeds, scipy, ablation, fine)")
    parser.add_argument("--quick", action="store_true",
                        help="tiny budgets: a smoke test, not a measurement")
    args = parser.parse_args(argv)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    parts = set(args.parts.split(","))
    s = OptimizeSettings()
    if args.quick:
        s = dataclasses.replace(s, starts=2, steps=2, certify_top=1, local_rounds=1)
    path = out / "placement_study.json"
    result = {"settings": dataclasses.asdict(s), "quick": args.quick}
    save = lambda: path.write_text(dumps(result, indent=1))
    problem = DesignProblem.from_config(default_config())
    if "seeds" in parts:
        result["seeds"] = seed_runs(out, args.seeds, s)
        save()
    if "scipy" in parts:
        some = problem.layouts()[:: 40] if args.quick else None
        result["scipy_brute_force"] = [scipy_brute_force(problem, 4e-3, 10, args.polish_top,
                                                         layouts=some)]
        save()
        best = (result.get("seeds") or [{}])[0].get("best")
        if best is not None:
            result["scipy_brute_force"].append(scipy_brute_force(
                problem, best["tau_s"], best["N"], args.polish_top, layouts=some))
            save()
    if "ablation" in parts:
        result["ablation"] = ablation(out, s)
        save()
    if "fine" in parts:
        result["fine_mesh"] = fine_mesh(s, n_el=12 if args.quick else 40)
        save()
        _figure(result["fine_mesh"], out / "placement_study.png")
    return path


if __name__ == "__main__":
    print(main())
