"""``jbeam optimize``: the run, the brute-force comparison, and what lands on disk.

Writes ``optimize.json`` (the certified controller in the ``controller.json`` format,
every certified candidate, the histories, the LQR bound and the exhaustive check),
``best.toml`` (``jbeam design --config best.toml`` rebuilds the same design) and three
figures (history, layouts, the final design's response).
"""

from __future__ import annotations

import dataclasses
import sys
import time
from pathlib import Path

import numpy as np

from jbeam.config import Config, show_config
from jbeam.design.references import lqr_bound, voltage_limited_lqr_bound
from jbeam.io.controller import controller_dict, dumps
from jbeam.search.optimize import OptimizeSettings, optimize

__all__ = ["run_optimize", "best_toml", "OPTIMIZED_KEYS"]


def _best_dict(cd, res) -> dict:
    d = controller_dict(cd)
    ss = cd.design.ss
    tau, N = float(cd.config.control.tau), int(cd.config.control.N)
    lqr = lqr_bound(ss, tau, N, res.weights)
    q = cd.certificate.terms["quadratic"]
    d["lqr_bound"] = lqr
    d["quadratic_over_lqr"] = q / lqr
    # the floor that respects the same limit (SPEC §16): LQR with its control weight
    # raised until its worst-phase peak fits
    vl = voltage_limited_lqr_bound(ss, tau, N, res.weights)
    d["voltage_limited_lqr"] = vl
    d["quadratic_over_voltage_limited_lqr"] = q / vl["cost"]
    d["start"] = res.winner
    return d


def run_optimize(base: Config, out: Path, *, settings: OptimizeSettings | None = None,
                 resume: bool = False, exhaustive: bool = True, progress: bool = True,
                 given=frozenset()) -> dict:
    """Run :func:`jbeam.search.optimize.optimize` and write its outputs to ``out``; returns the
    summary written to ``optimize.json``, plus ``"files"``: the paths written (each
    exists). ``given``: the ``(section, key)`` pairs the input file set (the provenance
    labels of ``best.toml``)."""
    settings = settings or OptimizeSettings()
    from jbeam.design.evaluate import closed_loop_results
    from jbeam.io.plots import plot_layout, plot_time_response

    t0 = time.perf_counter()
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    res = optimize(base, settings=settings, out=out, resume=resume, progress=progress)
    summary = {
        "best": None if res.best is None else _best_dict(res.best, res),
        "candidates": [dict(c.summary(), tau_s=float(c.config.control.tau),
                            N=int(c.config.control.N),
                            actuator_centres_m=np.atleast_1d(
                                np.asarray(c.config.patches.actuator_centres)).tolist(),
                            sensor_centres_m=np.atleast_1d(
                                np.asarray(c.config.patches.sensor_centres)).tolist())
                       for c in res.candidates],
        "history": res.history.tolist(), "N_history": res.N_history.tolist(),
        "winner": res.winner, "nu": res.nu, "evaluations": res.evaluations,
        "stopped": res.stopped, "settings": dataclasses.asdict(res.settings),
        "weights": {k: (v if isinstance(v, (int, str)) else float(v))
                    for k, v in dataclasses.asdict(res.weights).items()},
        "design_space": {"tau_min_s": float(res.space.tau_min),
                         "tau_max_s": float(res.space.tau_max),
                         "ratio_max": float(res.space.ratio_max),
                         "designed_modes": [i + 1 for i in res.space.designed],
                         "n_max": res.space.n_max},
        "optimize_seconds": res.seconds,
    }
    summary["provenance"] = res.provenance
    bf = res.brute_force
    if exhaustive and bf is not None and bf.get("kind") == "exhaustive":
        l = float(base.beam.length) / base.beam.n_elements
        certified = []
        for k, top in enumerate(bf["top"][:settings.certify_top]):
            if progress:
                print(f"certifying brute-force layout {k + 1}/{settings.certify_top} ...",
                      file=sys.stderr, flush=True)
            cfg = dataclasses.replace(
                base, patches=dataclasses.replace(
                    base.patches, actuator_centres=(np.asarray(top["actuators"]) - 0.5) * l,
                    sensor_centres=(np.asarray(top["sensors"]) - 0.5) * l),
                control=dataclasses.replace(base.control, gain="optimal", refine_steps=0))
            cd = res.problem.certify(cfg, routes=("zero",))
            certified.append({"actuators": top["actuators"], "sensors": top["sensors"],
                              **cd.summary()})
            if cd.certified:        # the best-ranked layout that certifies is the bar
                break
        ok = [c for c in certified if c["certified"]]
        summary["exhaustive"] = {**bf, "certified_top": certified,
                                 "best_certified": (min(ok, key=lambda c: c["loss"])
                                                    if ok else None)}
    elif bf is not None:
        summary["exhaustive"] = bf
    summary["seconds"] = time.perf_counter() - t0
    (out / "optimize.json").write_text(dumps(summary, indent=1))
    files = [out / "optimize.json"]
    if res.best is None:          # an earlier run's, which this one would seem to have written
        for stale in ("best.toml", "optimize_response.png"):
            (out / stale).unlink(missing_ok=True)
    if res.best is not None:
        best_cfg = dataclasses.replace(res.best.config, control=dataclasses.replace(
            res.best.config.control, tip_reference=float(res.weights.tip_reference)))
        (out / "best.toml").write_text(best_toml(best_cfg, given))
        files.append(out / "best.toml")
    files += _figures(base, res, summary, out, plot_layout, plot_time_response,
                      closed_loop_results)
    summary["files"] = [f for f in files if f.is_file()]     # not in optimize.json
    return summary


#: keys ``jbeam optimize`` chooses: its design variables (patch centres and the cells
#: they are, tau, N, the injection poles) and the route and reference of the design it
#: certified (parametric injection, the LQ refinement, the tip-energy reference, the
#: designed modes of its design space)
OPTIMIZED_KEYS = frozenset({
    ("patches", "actuator_centres"), ("patches", "sensor_centres"),
    ("patches", "actuators"), ("patches", "sensors"), ("patches", "layout_elements"),
    ("control", "tau"), ("control", "N"), ("control", "target_damping"),
    ("control", "frequency_ratio"), ("control", "injection"), ("control", "refine_steps"),
    ("control", "tip_reference"), ("control", "designed_modes")})

#: the provenance labels of ``best.toml``
OPTIMIZED, FROM_INPUT, DEFAULT = "optimized", "from the input config", "default"


def best_toml(config: Config, given=frozenset()) -> str:
    """``best.toml``: :func:`~jbeam.config.show_config` of the certified design, every
    key labelled "(optimized)" (:data:`OPTIMIZED_KEYS`), "(from the input config)" (a key
    ``given`` - ``(section, key)`` pairs of the input file - set) or "(default)"."""
    given = set(given)
    if ("faces", "poisson") in given:        # shear_modulus is written from it
        given.add(("faces", "shear_modulus"))
    sources = {}
    for section, key in OPTIMIZED_KEYS | given:
        sources[(section, key)] = OPTIMIZED if (section, key) in OPTIMIZED_KEYS else FROM_INPUT
    head = ("# jbeam optimize's certified design: `jbeam design --config best.toml` rebuilds "
            "it.\n# (optimized) = chosen by jbeam optimize: a design variable, or the route "
            "and\n# reference of the certified design (injection, refine_steps, tip_reference, "
            "designed_modes);\n# (from the input config) = as your --config file gave it; "
            "(default) = jbeam's default.\n")
    return head + show_config(config, exact=True, sources=sources)


def _figures(base, res, summary, out, plot_layout, plot_time_response, closed_loop_results):
    from jbeam.io.plots import _plt

    plt = _plt()
    fig, ax = plt.subplots(figsize=(7.0, 4.6))
    for i, h in enumerate(res.history):
        ax.semilogy(h, color="C3" if i == res.winner else "0.7",
                    lw=1.8 if i == res.winner else 0.8,
                    label="winning start (surrogate loss; won on certified loss, see below)"
                    if i == res.winner else (
                        "other starts (surrogate loss)" if i == (1 if res.winner == 0 else 0)
                        else None))
    if summary["best"] is not None:
        ax.axhline(summary["best"]["certificate"]["loss"], color="C2", ls="--",
                   label="certified loss of the answer")
    ex = summary.get("exhaustive")
    if ex and ex.get("best"):
        ax.axhline(ex["best"]["loss"], color="k", ls=":", label="certified exhaustive optimum")
    ax.set_xlabel("Adam step")
    ax.set_ylabel("design loss, surrogate gain [-]")
    ax.grid(alpha=0.3, which="both")
    ax.legend(fontsize=7)
    fig.text(0.01, 0.01, "Curves: each start's loss with the surrogate (least-norm) gain, "
             "at its continuous layout. The winner is chosen by the certified loss of its "
             "answer\n(layout snapped to cells and searched, K refined and certified), not "
             "by the surrogate, so its curve need not end lowest.", fontsize=6.5,
             va="bottom")
    fig.tight_layout(rect=(0, 0.07, 1, 1))
    fig.savefig(out / "optimize_history.png", dpi=130)
    plt.close(fig)
    written = [out / "optimize_history.png"]
    lp = float(base.patches.length)
    layouts = {"base": (np.atleast_1d(np.asarray(base.patches.actuator_centres)),
                        np.atleast_1d(np.asarray(base.patches.sensor_centres)))}
    if res.best is not None:
        layouts["optimized"] = (np.atleast_1d(np.asarray(res.best.config.patches.actuator_centres)),
                                np.atleast_1d(np.asarray(res.best.config.patches.sensor_centres)))
    if ex and ex.get("best"):
        l = float(base.beam.length) / base.beam.n_elements
        layouts["exhaustive best"] = ((np.asarray(ex["best"]["actuators"]) - 0.5) * l,
                                      (np.asarray(ex["best"]["sensors"]) - 0.5) * l)
    plot_layout(float(base.beam.length), base.beam.n_elements, layouts,
                out / "optimize_layout.png", lp)
    written.append(out / "optimize_layout.png")
    if res.best is not None:
        d = res.best.proposed_design()
        _, trajs = closed_loop_results(d, r0=float(res.weights.r0), n_periods=min(
            2000, int(0.3 / d.tau)))
        m = d.ss.B.shape[1]
        plot_time_response({"open loop": ("open", trajs["open"]), "K (certified)":
                            ("K", trajs["K"])}, out / "optimize_response.png",
                           signals=[("w_tip", None)] + [("u", j) for j in range(m)],
                           t_split=0.03, voltage_limit=float(res.weights.voltage_limit),
                           title=f"optimized design, {float(res.weights.r0):g} N s tip "
                           "impulse ([disturbance].impulse)")
        written.append(out / "optimize_response.png")
    return written
