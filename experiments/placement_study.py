"""Where should the patches go? Exhaustive search against gradients (SPEC §10, issue 5).

1. The surrogate design loss of every discrete placement of two actuators and two
   sensors on the paper's 8-element mesh (420 layouts), and the rank of the paper's
   layout (actuators 2, 4; sensors 6, 8) - as a figure.
2. Gradient runs on the patch centres (damping targets fixed) from several starts, each
   snapped to the nearest discrete layout; loss evaluations against exhaustive search.
3. Continuous positions on a 40-element mesh (same patch length) started from the best
   8-element layout.
4. Reference controllers on the same loss: the full-state LQR bound (quadratic part) and
   an LQ-optimal POF found by gradient directly on K (Varga & Pieters 1998).

    python experiments/placement_study.py [--out DIR] [--starts S] [--steps T]
"""

from __future__ import annotations

import argparse
import dataclasses
import json
from pathlib import Path

import jax

jax.config.update("jax_enable_x64", True)

import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402
import optax  # noqa: E402

from jbeam.config import Patches, paper_config  # noqa: E402
from jbeam.design import design_pof  # noqa: E402
from jbeam.discretise import sampled_systems  # noqa: E402
from jbeam.objective import (  # noqa: E402
    calibrated_weights,
    closed_loop_loss,
    config_from_params,
    design_loss,
    params_from_config,
)
from jbeam.optimise import (  # noqa: E402
    _optax_promotion,
    exhaustive_search,
    layout_params,
    lqr_bound,
    optimal_pof_gain,
    snap_patches,
)
from jbeam.statespace import build_state_space  # noqa: E402


def descend(base, weights, p0, steps, lr=0.05):
    """Adam on the patch centres only; returns (best params, best loss, evaluations)."""
    def loss(p):
        p = dataclasses.replace(p, damping=jax.lax.stop_gradient(p.damping))
        return design_loss(p, base, weights)[0]

    vg = jax.jit(jax.value_and_grad(loss))
    opt = optax.adam(lr)
    with _optax_promotion():
        st = opt.init(p0)
    p, best, best_p, n = p0, np.inf, p0, 0
    for _ in range(steps):
        val, g = vg(p)
        n += 1
        if not np.isfinite(float(val)):
            break
        if float(val) < best:
            best, best_p = float(val), p
        with _optax_promotion():
            up, st = opt.update(g, st, p)
            p = optax.apply_updates(p, up)
    return best_p, best, n


def _surrogate(base, weights, act, sen):
    exact = dataclasses.replace(base, patches=dataclasses.replace(base.patches, smoothing=0.0))
    return float(design_loss(layout_params(exact, act, sen), exact, weights)[0])


def main(argv=None) -> Path:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", default="results/placement", help="output directory")
    ap.add_argument("--starts", type=int, default=4, help="random starts (+ the paper's)")
    ap.add_argument("--steps", type=int, default=60, help="Adam steps per start")
    ap.add_argument("--fine-elements", type=int, default=40)
    ap.add_argument("--kgrad-steps", type=int, default=200)
    args = ap.parse_args(argv)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)

    base = paper_config()
    l = float(base.beam.length) / base.beam.n_elements
    smooth = dataclasses.replace(base, patches=dataclasses.replace(base.patches,
                                                                   smoothing=0.25 * l))
    weights = calibrated_weights(base)
    print("[1/4] exhaustive search over the 8-element mesh", flush=True)
    ex = exhaustive_search(base, weights)
    order = ex["order"]
    keys = [(tuple(a), tuple(s)) for a, s in ex["layouts"]]
    paper_key = ((2, 4), (6, 8))
    paper_rank = int(np.flatnonzero(order == keys.index(paper_key))[0]) + 1
    best_i = int(order[0])
    best_layout = ex["layouts"][best_i]
    best_loss = float(ex["loss"][best_i])
    paper_loss = float(ex["loss"][keys.index(paper_key)])

    print("[2/4] gradient runs from several starts", flush=True)
    rng = np.random.default_rng(0)
    starts = [("paper layout", params_from_config(smooth))]
    lo, hi = l / 2, float(base.beam.length) - l / 2
    for k in range(args.starts):
        x = rng.uniform(lo, hi, 4)
        raw = np.log((x - lo) / (hi - x))
        starts.append((f"random {k + 1}", dataclasses.replace(
            params_from_config(smooth), actuator=jnp.asarray(raw[:2]),
            sensor=jnp.asarray(raw[2:]))))
    runs = []
    for name, p0 in starts:
        p, val, n = descend(smooth, weights, p0, args.steps)
        cfg = config_from_params(p, smooth)
        c = np.concatenate([np.asarray(cfg.patches.actuator_centres),
                            np.asarray(cfg.patches.sensor_centres)])
        act, sen = (sorted(e) for e in snap_patches(cfg.patches, base.beam))
        snapped_loss = _surrogate(base, weights, act, sen)
        rank = int(np.flatnonzero(order == keys.index((tuple(act), tuple(sen))))[0]) + 1
        runs.append({"start": name, "evaluations": n, "continuous_loss": val,
                     "centres_m": c.tolist(), "snapped": [act, sen],
                     "snapped_loss": snapped_loss, "snapped_rank": rank})
        print(f"  {name}: {n} evaluations, continuous {val:.4g}, snapped {act}/{sen} "
              f"loss {snapped_loss:.4g} (rank {rank})", flush=True)

    print(f"[3/4] continuous positions on a {args.fine_elements}-element mesh", flush=True)
    fine_beam = dataclasses.replace(base.beam, n_elements=args.fine_elements)
    cen = lambda els: (np.asarray(els, float) - 0.5) * l
    fine = dataclasses.replace(base, beam=fine_beam, patches=Patches(
        cen(best_layout[0]), cen(best_layout[1]), l, smoothing=0.25 * l))
    w_fine = weights   # same reference (8-element open loop of the paper's beam)
    p_f0 = params_from_config(fine)
    start_fine = float(design_loss(p_f0, fine, w_fine)[0])
    p_f, val_f, n_f = descend(fine, w_fine, p_f0, args.steps)
    cfg_f = config_from_params(p_f, fine)
    fine_res = {"n_elements": args.fine_elements, "start_loss": start_fine,
                "loss": val_f, "evaluations": n_f,
                "actuator_centres_m": np.asarray(cfg_f.patches.actuator_centres).tolist(),
                "sensor_centres_m": np.asarray(cfg_f.patches.sensor_centres).tolist()}

    print("[4/4] reference controllers (LQR bound, gradient-optimal POF)", flush=True)
    refs = {}
    for name, (act, sen) in (("paper layout", ([2, 4], [6, 8])), ("exhaustive best",
                                                                  best_layout)):
        cfg = dataclasses.replace(base, patches=Patches.from_elements(base.beam, act, sen))
        ss = build_state_space(cfg)
        sy = sampled_systems(ss.A, ss.B, 0.004, 10)
        d = design_pof(ss, 0.004, 10, np.asarray(base.control.target_damping),
                       gain="parametric")
        lqr = lqr_bound(ss, 0.004, 10, weights)
        _, aux = closed_loop_loss(ss, sy, jnp.asarray(d.K), weights)
        K_opt, hist = optimal_pof_gain(ss, 0.004, 10, weights, d.K, steps=args.kgrad_steps)
        _, aux_opt = closed_loop_loss(ss, sy, jnp.asarray(K_opt), weights)
        quad = lambda a: float(a["tip"] + a["effort"])
        refs[name] = {"lqr_bound": lqr, "pof_lmi_loss": float(aux["loss"]),
                      "pof_lmi_quadratic": quad(aux), "ratio_lmi_to_lqr": quad(aux) / lqr,
                      "pof_kgrad_loss": float(aux_opt["loss"]),
                      "pof_kgrad_quadratic": quad(aux_opt),
                      "ratio_kgrad_to_lqr": quad(aux_opt) / lqr,
                      "kgrad_evaluations": len(hist), "peak_u_lmi_V": float(aux["peak_u"]),
                      "peak_u_kgrad_V": float(aux_opt["peak_u"])}

    results = {"weights": {k: (float(v) if not isinstance(v, int) else v)
                           for k, v in dataclasses.asdict(weights).items()},
               "exhaustive": {"n_layouts": len(keys), "evaluations": len(keys),
                              "best": {"layout": best_layout, "loss": best_loss},
                              "paper": {"rank": paper_rank, "loss": paper_loss},
                              "top10": [{"layout": ex["layouts"][int(i)],
                                         "loss": float(ex["loss"][int(i)])}
                                        for i in order[:10]]},
               "gradient_runs": runs, "fine_mesh": fine_res, "reference_controllers": refs}
    (out / "placement_study.json").write_text(json.dumps(results, indent=1))

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7, 4))
    sorted_loss = ex["loss"][order]
    ax.semilogy(np.arange(1, len(order) + 1), sorted_loss, ".", ms=3, color="0.4",
                label="every layout (2 actuators, 2 sensors)")
    ax.semilogy([paper_rank], [paper_loss], "o", color="C3", ms=8,
                label=f"paper: A 2,4 / S 6,8 (rank {paper_rank})")
    ax.semilogy([1], [best_loss], "*", color="C2", ms=12,
                label=f"best: A {best_layout[0]} / S {best_layout[1]}")
    for r in runs:
        ax.semilogy([r["snapped_rank"]], [r["snapped_loss"]], "x", color="C0", ms=7)
    ax.plot([], [], "x", color="C0", label="gradient runs, snapped")
    ax.axhline(fine_res["loss"], color="C1", lw=1, ls="--",
               label=f"continuous, {args.fine_elements}-element mesh")
    ax.set_xlabel("rank among all discrete layouts")
    ax.set_ylabel("design loss [-] (1 = open-loop tip energy)")
    ax.set_title("Patch placement on the 8-element mesh: exhaustive vs gradient")
    ax.grid(alpha=0.3, which="both")
    ax.legend(fontsize=8)
    fig.tight_layout()
    png = out / "placement_study.png"
    fig.savefig(png, dpi=140)
    plt.close(fig)
    print(f"wrote {out / 'placement_study.json'} and {png}")
    return out / "placement_study.json"


if __name__ == "__main__":
    main()
