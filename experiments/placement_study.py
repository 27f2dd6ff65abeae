"""Does the optimizer beat brute force? (issue 9)

1. **Paper's beam, 8 elements.** The default ``jbeam optimize`` run from the paper's
   layout and from ``--seeds`` other seeds, against the certified exhaustive optimum
   (every one of the 420 layouts at the paper's poles, tau and N, ranked by the
   surrogate loss, the best ``certify_top`` certified with the same certify - LMI,
   LQ-optimal refinement, Lyapunov certificate, voltage limit). Same loss, same weights.
2. **References** for each certified answer: its quadratic part against the full-state
   Delta-rate LQR bound on the same layout, tau and N, and the LMI gain against its
   LQ-optimal refinement (LQ-optimal POF, Varga & Pieters 1998).
3. **A problem brute force cannot do**: 40 elements, 4 actuators and 4 sensors
   (patches one element long). The multi-start gradient optimizer against random
   search with the same number of loss evaluations; the best of each certified; the
   best certified loss against evaluations, as a figure.

    python experiments/placement_study.py [--out DIR] [--seeds S] [--steps T] [--quick]
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import time
from pathlib import Path

import jax

jax.config.update("jax_enable_x64", True)

import numpy as np  # noqa: E402

from jbeam.design.certify import certify  # noqa: E402
from jbeam.config import Patches, paper_config  # noqa: E402
from jbeam.io.controller import json_default  # noqa: E402
from jbeam.design.objective import DesignParams, calibrated_weights  # noqa: E402
from jbeam.search.optimize import OptimizeSettings, _stack, optimize  # noqa: E402
from jbeam.io.optimize_report import run_optimize  # noqa: E402
from jbeam.design.references import lqr_bound  # noqa: E402


def _answer(cd, weights) -> dict:
    if cd is None or cd.design is None:
        return {"certified": False, "reasons": [] if cd is None else list(cd.reasons)}
    tau, N = float(cd.config.control.tau), int(cd.config.control.N)
    lqr = lqr_bound(cd.design.ss, tau, N, weights)
    return {"certified": cd.certified, "loss": cd.loss, "gain": cd.gain,
            "lmi_loss": cd.lmi_loss, "quadratic": cd.certificate.terms["quadratic"],
            "lqr_bound": lqr, "quadratic_over_lqr": cd.certificate.terms["quadratic"] / lqr,
            "tau_s": tau, "N": N, "peak_voltage_V": max(cd.certificate.peak_voltage),
            "actuator_centres_m": np.atleast_1d(cd.config.patches.actuator_centres).tolist(),
            "sensor_centres_m": np.atleast_1d(cd.config.patches.sensor_centres).tolist()}


def certified_exhaustive(settings: OptimizeSettings, top: int) -> dict:
    """Brute force with the same certify: the ``top`` best layouts by surrogate loss (all
    420 by default) at the paper's poles, tau and N, each certified (LMI, LQ-optimal
    refinement, Lyapunov certificate, voltage limit)."""
    from jbeam.design.objective import default_space, params_from_config
    from jbeam.search.optimize import batch_loss, exhaustive_search

    base = paper_config()
    weights = calibrated_weights(base)
    space = default_space(base, n_max=settings.n_max)
    evaluate = batch_loss(base, weights, space, settings.block)
    layouts, losses = exhaustive_search(evaluate, params_from_config(base, space), base,
                                        int(base.control.N))
    l = float(base.beam.length) / base.beam.n_elements
    t0 = time.perf_counter()
    rows = []
    for (act, sen), sl in zip(layouts[:top], losses[:top]):
        cfg = dataclasses.replace(
            base, patches=Patches((np.asarray(act) - 0.5) * l, (np.asarray(sen) - 0.5) * l,
                                  l, 0.0),
            control=dataclasses.replace(base.control, injection="parametric",
                                        refine_steps=settings.refine_steps))
        cd = certify(cfg, weights, designed=list(space.designed), n_max=space.n_max)
        rows.append({"actuators": act, "sensors": sen, "surrogate_loss": float(sl),
                     "certified": cd.certified, "loss": cd.loss if cd.certified else None,
                     "reasons": list(cd.reasons)})
    ok = [r for r in rows if r["certified"]]
    return {"n_layouts": len(layouts), "n_certified_tried": len(rows),
            "n_certified": len(ok), "seconds": time.perf_counter() - t0,
            "best": min(ok, key=lambda r: r["loss"]) if ok else None,
            "paper_layout": next((r for r in rows if r["actuators"] == [2, 4]
                                  and r["sensors"] == [6, 8]), None)}


def paper_beam(out: Path, seeds: int, settings: OptimizeSettings, top: int) -> dict:
    """Part 1 and 2: default runs from several seeds against the exhaustive optimum."""
    base = paper_config()
    runs = []
    for seed in range(seeds + 1):
        t0 = time.perf_counter()
        s = dataclasses.replace(settings, seed=seed)
        summary = run_optimize(base, out / f"seed{seed}", settings=s, exhaustive=False,
                               progress=False)
        res_best = summary["best"]
        runs.append({"seed": seed, "seconds": time.perf_counter() - t0,
                     "best": None if res_best is None else {
                         "loss": res_best["certificate"]["loss"],
                         "gain": res_best["gain"], "layout": res_best["layout"],
                         "tau_s": res_best["tau_s"], "N": res_best["N"],
                         "peak_voltage_V": max(res_best["certificate"]["peak_voltage_V"]),
                         "quadratic_over_lqr": res_best["quadratic_over_lqr"],
                         "lmi_loss": res_best["certificate"]["lmi_loss"]}})
    return {"runs": runs, "exhaustive": certified_exhaustive(settings, top)}


def fine_mesh(out: Path, settings: OptimizeSettings, n_el: int = 40) -> dict:
    """Part 3: 4 + 4 patches on a fine mesh; gradient starts vs random search."""
    p = paper_config()
    beam = dataclasses.replace(p.beam, n_elements=n_el)
    l = float(beam.length) / n_el
    act = np.ceil(np.asarray([4, 12, 20, 28]) / 40 * n_el)
    sen = np.ceil(np.asarray([8, 16, 24, 36]) / 40 * n_el)
    base = dataclasses.replace(p, beam=beam, patches=Patches(
        (act - 0.5) * l, (sen - 0.5) * l, l, 0.0))
    weights = calibrated_weights(base)
    t0 = time.perf_counter()
    res = optimize(base, weights=weights, settings=settings, progress=False)
    grad_seconds = time.perf_counter() - t0
    evals = res.evaluations
    # random search: the same number of loss evaluations, in the same batched evaluator
    rng = np.random.default_rng(12345)
    evaluate = res.evaluate
    space = res.space
    m, pp, r = 4, 4, base.n_modes
    best_curve, best, best_item = [], np.inf, None
    done = 0
    t0 = time.perf_counter()
    while done < evals:
        k = min(64, evals - done)
        items = []
        for _ in range(k):
            els = rng.choice(np.arange(1, n_el + 1), size=m + pp, replace=False)
            lo, hi = l / 2, float(beam.length) - l / 2
            frac = np.clip(((els - 0.5) * l - lo) / (hi - lo), 1e-12, 1 - 1e-12)
            raw = np.log(frac) - np.log1p(-frac)
            items.append((els, DesignParams(
                actuator=raw[:m], sensor=raw[m:], damping=rng.normal(-3, 1.5, r),
                log_tau=np.asarray(rng.normal(0, 1)), frequency=rng.normal(0, 0.2, r)),
                int(rng.integers(res.nu, space.n_max + 1))))
        losses = evaluate(_stack([it[1] for it in items]), np.asarray([it[2] for it in items]))[0]
        for it, v in zip(items, losses):
            done += 1
            if np.isfinite(v) and v < best:
                best, best_item = float(v), it
            best_curve.append(best)
    random_seconds = time.perf_counter() - t0
    from jbeam.design.objective import config_from_params

    els, prm, N = best_item
    cfg = config_from_params(prm, base, space, N=N)
    cfg = dataclasses.replace(cfg, patches=Patches((np.sort(els[:m]) - 0.5) * l,
                                                   (np.sort(els[m:]) - 0.5) * l, l, 0.0),
                              control=dataclasses.replace(cfg.control, injection="parametric",
                                                          refine_steps=settings.refine_steps))
    rand_cd = certify(cfg, weights, designed=list(space.designed), n_max=space.n_max)
    grad_curve = np.fmin.accumulate(np.nanmin(res.history, axis=0))
    return {"n_elements": n_el, "evaluations": evals,
            "gradient": {**_answer(res.best, weights), "seconds": grad_seconds,
                         "curve": grad_curve.tolist(),
                         "evaluations_per_step": settings.starts},
            "random": {**_answer(rand_cd, weights), "seconds": random_seconds,
                       "curve_surrogate": best_curve[::max(1, len(best_curve) // 400)],
                       "surrogate_best": best}}


def _figure(res: dict, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fm = res["fine_mesh"]
    fig, ax = plt.subplots(figsize=(6.5, 3.8))
    g = np.asarray(fm["gradient"]["curve"])
    ax.semilogy(np.arange(1, g.size + 1) * fm["gradient"]["evaluations_per_step"], g,
                color="C3", label="multi-start gradient (surrogate, best so far)")
    rc = np.asarray(fm["random"]["curve_surrogate"])
    ax.semilogy(np.linspace(1, fm["evaluations"], rc.size), rc, color="0.4",
                label="random search (surrogate, best so far)")
    for key, colour, name in (("gradient", "C3", "gradient"), ("random", "0.4", "random")):
        if fm[key].get("certified"):
            ax.axhline(fm[key]["loss"], color=colour, ls="--",
                       label=f"{name}: certified loss of its best")
    ax.set_xlabel("loss evaluations")
    ax.set_ylabel("design loss [-]")
    ax.set_title(f"{fm['n_elements']} elements, 4 actuators + 4 sensors", fontsize=10)
    ax.grid(alpha=0.3, which="both")
    ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=130)
    plt.close(fig)


def main(argv=None) -> Path:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", default="results/placement_study")
    parser.add_argument("--seeds", type=int, default=5)
    parser.add_argument("--steps", type=int, default=None)
    parser.add_argument("--quick", action="store_true", help="tiny budgets (tests)")
    parser.add_argument("--exhaustive-top", type=int, default=420,
                        help="layouts certified in the brute force (best surrogate first)")
    args = parser.parse_args(argv)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    s = OptimizeSettings()
    if args.quick:
        s = dataclasses.replace(s, starts=2, steps=3, block=2, certify_top=1, refine_steps=5,
                                local_rounds=1, n_max=4)
    if args.steps is not None:
        s = dataclasses.replace(s, steps=args.steps)
    path = out / "placement_study.json"
    result = {"settings": dataclasses.asdict(s)}
    # finished parts land on disk as they finish (a long run never loses them)
    result["paper_beam"] = paper_beam(out, args.seeds, s,
                                      2 if args.quick else args.exhaustive_top)
    path.write_text(json.dumps(result, indent=1, default=json_default))
    result["fine_mesh"] = fine_mesh(out, s, n_el=12 if args.quick else 40)
    path.write_text(json.dumps(result, indent=1, default=json_default))
    _figure(result, out / "placement_study.png")
    return out / "placement_study.json"


if __name__ == "__main__":
    print(main())
