"""Reproduce Manjunath & Bandyopadhyay number by number, on two tracks (SPEC §9).

1. *Physical track*: the beam of the paper's Tables 1-2 through jbeam's FE model.
2. *Printed-plant track*: the paper's own state space (eq 106) through jbeam's
   discretisation and POF design, at the printed tau = 0.004 s and at tau = 0.05 s,
   which reproduces its eq (121).

Writes ``report.md``, ``results.json`` and PNG figures into one directory.
"""

from __future__ import annotations

import dataclasses
import sys
import time
from pathlib import Path

import jax.numpy as jnp
import numpy as np
import scipy.linalg as sl

from jbeam.config import paper_config
from jbeam.control.pof_design import design_pof
from jbeam.control.simulate import saturation_summary, tip_frequency_response
from jbeam.design.evaluate import closed_loop_results, design_config
from jbeam.design.loop import check_loop
from jbeam.design.objective import calibrated_weights
from jbeam.io.controller import dumps
from jbeam.io.plots import plot_frequency_response, plot_layout, plot_time_response
from jbeam.model.paper import printed_plant, printed_plant_state_space
from jbeam.model.statespace import full_order_state_space

__all__ = ["reproduce"]

TARGET_DAMPING = [0.05, 0.05, 0.05]
#: the tip impulse [N s] of Table 4 and of the printed-plant figures, which reproduce the
#: paper's Figs 3-6 and Table 4. The paper does not state its impulse size; 1 N s is
#: SPEC §8's default ``r0``. The physical-track figures and the saturation study use the
#: configuration's design impulse ``[disturbance].impulse``.
PAPER_IMPULSE = 1.0


def _progress(step: int, total: int, text: str, t0: float) -> None:
    """``[step/total] text (at t s)`` on stderr, t the time since ``t0`` [s]."""
    print(f"[{step}/{total}] {text} (at {time.perf_counter() - t0:.1f} s)", file=sys.stderr,
          flush=True)


def _settle(v) -> str:
    """A settling time [s], or "not settled" (None: still outside the band at the end)."""
    return "not settled" if v is None else f"{v:.3g} s"


def _fmt(v, digits=4):
    """A number, or a comma-separated sequence of them, to ``digits`` significant digits
    ("n/a" for None)."""
    if v is None:
        return "n/a"
    if isinstance(v, (list, tuple, np.ndarray)):
        return ", ".join(_fmt(x, digits) for x in v)
    return f"{v:.{digits}g}"


def _table(header, rows) -> str:
    """A Markdown table of ``rows`` under ``header``."""
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    lines += ["| " + " | ".join(str(c) for c in r) + " |" for r in rows]
    return "\n".join(lines)


def _printed_track(tau: float, N: int, max_periods: int):
    """The paper's printed plant through jbeam's POF design at ``tau`` [s] and ``N``, its
    closed loops simulated at :data:`PAPER_IMPULSE`: ``(results, design, trajectories)``."""
    design = design_pof(printed_plant_state_space(), tau, N, TARGET_DAMPING)
    res, trajs = closed_loop_results(design, max_periods=max_periods, r0=PAPER_IMPULSE)
    return {**design.summary(), **res}, design, trajs


def _t_split(design, res) -> float:
    """End of the transient panel: 2.5 periods of mode 1, at least 10 tau."""
    f1 = float(np.asarray(design.ss.omega)[0]) / (2 * np.pi)
    return min(res["horizon_s"] / 2, max(10 * design.tau, 2.5 / f1))


def reproduce(out: str | Path = "results/paper", *, max_periods: int | None = None) -> Path:
    """Run both tracks and write the report, JSON and figures into ``out``.

    Args:
        out: output directory (created).
        max_periods: cap on the simulated tau periods (for quick runs; None = settle).

    Returns:
        Path of ``report.md``.
    """
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    total = 5
    paper = printed_plant()

    _progress(1, total, "physical track: FE model, POF design, simulations", t0)
    cap = max_periods or 20_000
    config = paper_config()
    phys, d_phys, n_per = _physical_track(config, cap)
    limit, r0_design = float(config.voltage_limit), float(config.disturbance_impulse)
    sat, sat_trajs, open_design, tr_design = _saturation_runs(d_phys, phys, n_per, limit,
                                                              r0_design)
    freqs, H = _frequency_response(d_phys, phys)
    phys = {**phys, "arrival": _arrival_numbers(config, d_phys)}

    _progress(2, total, "printed-plant track at the printed tau = 0.004 s", t0)
    prn, d_prn, tr_prn = _printed_track(0.004, 10, cap)
    _progress(3, total, "printed-plant track at tau = 0.05 s (reproduces eq 121)", t0)
    prn5, d_prn5, tr_prn5 = _printed_track(0.05, 10, cap)

    _progress(4, total, "figures", t0)
    runs = (("physical", d_phys, {**phys, "r0": r0_design,
                                  "peak_u_K": open_design["peak_u_K"]}, tr_design,
             "physical track (jbeam FE beam)"),
            ("printed_tau0.004", d_prn, prn, tr_prn, "printed plant, tau = 0.004 s"),
            ("printed_tau0.05", d_prn5, prn5, tr_prn5, "printed plant, tau = 0.05 s"))
    figs = [_layout_figure(config, out)]
    figs += [_response_figure(out, *run, limit) for run in runs]
    figs.append(_saturation_figure(out, d_phys, phys, tr_design, sat_trajs, sat, limit,
                                   r0_design))
    figs.append(_frequency_figure(out, freqs, H, d_phys, phys))

    _progress(5, total, "report", t0)
    phys = _physical_results(phys, sat, freqs, H, limit, r0_design)
    results = {"physical": phys, "printed_plant": {**prn, "tau_0.05": prn5},
               "assumptions": paper_config.__doc__.strip().splitlines(),
               "target_damping": TARGET_DAMPING, "paper_impulse": PAPER_IMPULSE,
               "figures": {Path(f).name: c for f, c in figs}}
    (out / "results.json").write_text(dumps(results, indent=1))      # strict JSON
    report = _report(paper, paper["table3"], paper["table4"]["peak_V_and_settle_s"],
                     paper["printed"], phys, prn, prn5, d_prn, d_prn5, figs, config, d_phys)
    path = out / "report.md"
    path.write_text(report)
    written = [path, out / "results.json", *(Path(f) for f, _ in figs)]
    print("wrote " + ", ".join(str(p) for p in written), flush=True)
    return path


def _physical_track(config, cap: int):
    """The paper's beam through jbeam's FE model and POF design: the results dict (its
    Table 4 numbers at :data:`PAPER_IMPULSE`), the design, and the number of tau periods
    simulated (``cap`` at most)."""
    phys, d_phys, _ = design_config(config, max_periods=cap)
    n_per = round(phys["horizon_s"] / d_phys.tau)
    if phys["r0"] != PAPER_IMPULSE:            # Table 4 is compared at PAPER_IMPULSE
        res_p, _ = closed_loop_results(d_phys, n_periods=n_per, r0=PAPER_IMPULSE)
        phys = {**phys, **{k: v for k, v in res_p.items()
                           if k not in ("rho_full_order", "n_states_full_order")}}
    return phys, d_phys, n_per


def _saturation_runs(d_phys, phys, n_per: int, limit: float, r0_design: float):
    """The physical track's K with the drive clipped at ``limit`` [V], at the design
    impulse ``r0_design`` and at :data:`PAPER_IMPULSE` [N s], and the open loop, G and K
    at the design impulse.

    Returns:
        ``(sat, sat_trajs, open_design, tr_design)``: the saturation summaries by
        ``"design"`` / ``"paper"`` (the design one with its open-loop numbers), the
        saturated and linear trajectories at the design impulse, and the closed-loop
        results and trajectories at the design impulse.
    """
    sat = {}
    for tag, r0 in (("design", r0_design), ("paper", PAPER_IMPULSE)):
        sat[tag], tr_sat, tr_lin = saturation_summary(
            d_phys.ss, jnp.asarray(d_phys.K), d_phys.tau, N=d_phys.N, n_periods=n_per,
            voltage_limit=limit, substeps=phys["substeps"], r0=r0)
        if tag == "design":
            sat_trajs = (tr_sat, tr_lin)
            open_design, tr_design = closed_loop_results(d_phys, n_periods=n_per, r0=r0)
            sat[tag]["open"] = {"tip_energy": open_design["tip_energy"]["open"],
                                "settle_s": open_design["settle_s"]["open"]}
    return sat, sat_trajs, open_design, tr_design


def _frequency_response(d_phys, phys):
    """The tip receptance [m/N] of the open loop and of K on the physical track, up to
    the Delta Nyquist frequency: ``(freqs, H)``, ``freqs`` [Hz] a log grid merged with the
    natural frequencies, ``H`` by ``"open"`` / ``"K"``."""
    f_nyq = 0.5 * d_phys.N / d_phys.tau
    freqs = np.unique(np.concatenate([np.geomspace(5.0, 0.999 * f_nyq, 1500),
                                      np.asarray(phys["freqs_hz"])]))
    freqs = freqs[freqs < f_nyq]
    H = {"open": tip_frequency_response(d_phys.ss, 0 * d_phys.K, d_phys.tau, d_phys.N, freqs),
         "K": tip_frequency_response(d_phys.ss, d_phys.K, d_phys.tau, d_phys.N, freqs)}
    return freqs, H


def _physical_results(phys, sat, freqs, H, limit: float, r0_design: float) -> dict:
    """The physical track's results dict as written to ``results.json``: ``phys`` with
    the peak tips, the worst tip-receptance ratio of K against the open loop, the
    saturation study, the peak receptances, the voltage limit and the design impulse."""
    H_peak = {k: float(np.abs(v).max()) for k, v in H.items()}
    ratio = np.abs(H["K"]) / np.abs(H["open"])
    phys = {**phys, "peak_tip": {c: phys["tip"][c]["peak_m"] for c in ("open", "G", "K")},
            "tip_receptance_worst_hz": float(freqs[np.argmax(ratio)]),
            "tip_receptance_worst_ratio": float(ratio.max())}
    return {**phys, "saturation": sat, "tip_receptance_peak_m_per_N": H_peak,
            "voltage_limit": limit, "design_impulse": r0_design}


def _layout_figure(config, out: Path):
    """The layout figure of the paper's beam: ``(path, caption)``."""
    pc = config.patches
    path = plot_layout(float(config.beam.length), config.beam.n_elements,
                       {"paper": (np.asarray(pc.actuator_centres),
                                  np.asarray(pc.sensor_centres))},
                       out / "fig_layout.png", float(pc.length))
    return (path,
            f"Layout of the paper's beam: {config.beam.length:g} m cantilever (clamp at "
            f"x = 0, tip at x = {config.beam.length:g} m, grey lines: the "
            f"{config.beam.n_elements} elements), shear-mode actuator patches at x = "
            f"{_fmt(np.asarray(pc.actuator_centres))} m and sensor patches at x = "
            f"{_fmt(np.asarray(pc.sensor_centres))} m, each {pc.length:g} m long.")


def _response_figure(out: Path, tag: str, design, res, trajs, label: str, limit: float):
    """The impulse-response figure of one track (``tag``): open loop, G and K on the
    same axes, ``(path, caption)``."""
    physical = tag == "physical"
    sigs = ([("w_tip", None), ("y", 0), ("y", 1), ("u", 0), ("u", 1)] if physical else
            [("y", 0), ("y", 1), ("u", 0), ("u", 1)])
    ts = _t_split(design, res)
    cases = {"open loop": ("open", trajs["open"]),
             "closed loop with G (injection held over tau)": ("G", trajs["G_held"]),
             "closed loop with POF gain K": ("K", trajs["K"])}
    which = ("the design impulse, [disturbance].impulse" if physical else
             "as the paper's Figs 3-6; the paper does not state its impulse size")
    path = plot_time_response(cases, out / f"fig_response_{tag}.png", signals=sigs,
                              t_split=ts, voltage_limit=limit,
                              title=f"Tip impulse {res['r0']:g} N s ({which}): {label}")
    return (path, f"{label}: response to a {res['r0']:g} N s tip impulse ("
            + ("the configuration's design impulse `[disturbance].impulse`"
               if physical else
               f"reproducing the paper's Figs 3-6 at {PAPER_IMPULSE:g} N s, SPEC's "
               "default: the paper does not state its impulse size")
            + "), open loop, closed loop with G and with K on the same axes"
            + ("; tip displacement, sensor voltages, actuator voltages" if
               physical else "; sensor and actuator voltages (the printed "
               "plant has no tip output)")
            + f". Left: the first {ts * 1e3:.0f} ms; right: the rest of the "
            f"{res['horizon_s']:g} s horizon on its own scale. The G case is the "
            "ideal output injection realised as a generalised force held over each "
            "tau (exact at t = k tau), simulated on the same grid of "
            f"Delta / {res['substeps']} as K. Dashed: the drive limit +-{limit:g} V "
            f"(peak demand with K: {_fmt(res['peak_u_K'], 3)} V).")


def _saturation_figure(out: Path, d_phys, phys, tr_design, sat_trajs, sat, limit: float,
                       r0_design: float):
    """The saturating-drive figure of the physical track at the design impulse: the open
    loop, K with a linear drive and K clipped at ``limit`` [V], ``(path, caption)``."""
    tr_sat, tr_lin = sat_trajs
    ts = _t_split(d_phys, phys)
    path = plot_time_response(
        {"open loop": ("open", tr_design["open"]), "K, linear drive": ("K", tr_lin),
         f"K, drive saturating at +-{limit:g} V": ("K_saturated", tr_sat)},
        out / "fig_saturation_physical.png",
        signals=[("w_tip", None), ("u", 0), ("u", 1)], t_split=ts, voltage_limit=limit,
        title=f"Saturating drive, design impulse {r0_design:g} N s: physical track")
    return (path, f"Physical track, design impulse {r0_design:g} N s "
            "([disturbance].impulse): the POF loop with a linear drive against the same "
            f"loop with every held voltage clipped at +-{limit:g} V "
            "([actuators].voltage_limit), and the open loop at the same impulse. "
            "Time at the limit: "
            f"{_fmt(sat['design']['saturated_s'], 3)} s (u1, u2).")


def _frequency_figure(out: Path, freqs, H, d_phys, phys):
    """The tip-receptance figure of the physical track, open loop and K, ``(path,
    caption)``."""
    f_nyq = 0.5 * d_phys.N / d_phys.tau
    path = plot_frequency_response(
        freqs, {"open loop": ("open", H["open"]), "closed loop with POF gain K": ("K", H["K"])},
        out / "fig_frequency_response_physical.png", mode_freqs_hz=phys["freqs_hz"],
        tau=d_phys.tau, title="Tip receptance, physical track")
    return (path, "Tip displacement per unit tip force [m/N], open loop and closed loop "
            "with K, from the lifted tau-rate model: the force is held over each "
            f"Delta = {d_phys.tau / d_phys.N:g} s and the tip sampled at the Delta "
            "instants, so the loop is N-periodic; the curve is the response at the "
            "forcing frequency (the fundamental harmonic v^H H_L(e^{j w tau}) v / N of "
            "the lifted transfer matrix H_L). Aliases at w + 2 pi q / tau are not drawn. "
            f"Up to the Delta Nyquist frequency {f_nyq:g} Hz; dotted: the open-loop "
            "natural frequencies; dashed: the tau Nyquist frequency.")


#: roots beta_n L of the clamped-free Euler-Bernoulli frequency equation cos cosh = -1
_EB_ROOTS = (1.8751040687, 4.6940911330, 7.8547574382)


def _assumptions(config, d_phys) -> str:
    """The report's table of the physical track's numbers, each with its source."""
    b, pc = config.beam, config.patches
    face, pz = b.bottom_face.material, b.piezo
    rows = [
        ["beam length L", f"{b.length:g} m", "paper"],
        ["width c", f"{b.width:g} m", "paper"],
        ["elements", f"{b.n_elements}", "paper"],
        ["face thickness (each)", f"{b.bottom_face.thickness * 1e3:g} mm", "paper"],
        ["face E, density", f"{face.youngs_modulus / 1e9:.5g} GPa, {face.density:g} kg/m^3",
         "paper (steel's numbers, though the table says aluminium)"],
        ["face shear modulus", f"{face.shear_modulus / 1e9:.4g} GPa",
         f"assumed: Poisson ratio {face.youngs_modulus / (2 * face.shear_modulus) - 1:.2g}"],
        ["core thickness", f"{b.core_thickness * 1e3:g} mm", "paper"],
        ["PZT E_p, density", f"{pz.youngs_modulus / 1e9:g} GPa, {pz.density:g} kg/m^3",
         "paper"],
        ["PZT shear modulus G_p", f"{pz.shear_modulus / 1e9:g} GPa", "assumed (PZT-5H)"],
        ["PZT d15", f"{pz.d15:.3g} m/V", "assumed (PZT-5H; the paper prints d31)"],
        ["foam between patches", f"E = {b.foam.youngs_modulus:g}, density "
         f"{b.foam.density:g}", "paper's text (zero stiffness and mass)"],
        ["shear correction kappa", f"{b.shear_correction:.4g}", "assumed"],
        ["actuator centres", f"{_fmt(np.asarray(pc.actuator_centres))} m", "paper (elements)"],
        ["sensor centres", f"{_fmt(np.asarray(pc.sensor_centres))} m", "paper (elements)"],
        ["patch length", f"{pc.length:g} m", "paper (one element)"],
        ["signal gain Gc", f"{config.signal_gain:g}", "paper"],
        ["Rayleigh alpha, beta", f"{config.rayleigh_alpha:g} 1/s, {config.rayleigh_beta:g} s",
         "paper, Table 1"],
        ["retained bending modes", f"{config.n_modes}", "paper"],
        ["tau, N", f"{d_phys.tau:g} s, {d_phys.N}", "paper"],
        ["injection-pole damping targets", _fmt(TARGET_DAMPING), "assumed (the paper "
         "does not state its poles)"],
        ["tip impulse of Table 4 and the printed-plant figures", f"{PAPER_IMPULSE:g} N s",
         "assumed (SPEC's default; the paper does not state its impulse size)"],
        ["design impulse ([disturbance].impulse)", f"{config.disturbance_impulse:g} N s",
         "jbeam default (small-deflection range)"],
        ["drive voltage limit", f"{config.voltage_limit:g} V", "jbeam default "
         "([actuators].voltage_limit)"],
    ]
    return _table(["quantity", "value", "source"], rows)


def _arrival_numbers(config, d_phys) -> dict:
    """The paper's design (its LMI K) held to SPEC §16: the cost (tip energy + effort,
    open loop = 1) and the worst-phase peak voltage with the tap on a sampling instant
    and landing at any instant, on the 3-mode and the full-order model."""
    full = full_order_state_space(config)
    out = {}
    for timing in ("sample", "any"):
        w = dataclasses.replace(calibrated_weights(config), timing=timing)
        for name, model in (("reduced", d_phys.ss), ("full_order", full)):
            c = check_loop(model, d_phys.tau, d_phys.N, np.asarray(d_phys.K), w)
            out[f"{timing}_{name}"] = {"cost": c.quadratic, "rho": c.rho,
                                       "peak_voltage_V": max(c.peak_voltage),
                                       "worst_phase_s": c.worst_phase, "states": c.states}
    return out

def _report(paper, t3, t4, pr, phys, prn, prn5, d_prn, d_prn5, figs, config, d_phys) -> str:
    """The text of ``report.md``: the paper's numbers against both tracks, section by
    section, then the figures and the assumptions."""
    s = []
    s += _intro_section(phys, d_prn, d_prn5)
    s += _disturbance_section(phys, float(config.beam.length))
    s += _table3_section(paper, t3, phys, prn)
    s += _sampled_plant_section(paper, pr, d_prn, d_prn5)
    s += _gains_section(pr, phys, prn, prn5, d_prn, d_prn5)
    s += _table4_section(paper, t4, phys, prn, prn5)
    s += _spillover_section(phys)
    s += _arrival_section(phys, config)
    s += _raised_peaks_section(phys)
    s += _voltage_section(phys, prn, prn5, d_prn, d_prn5)
    s += _saturation_section(phys)
    s += _frequency_section(phys, d_phys)
    s.append("## Figures\n")
    s += [f"- `{Path(f).name}`: {caption}" for f, caption in figs]
    s.append("\n## Assumptions\n")
    s.append(_assumptions(config, d_phys) + "\n")
    return "\n".join(s) + "\n"


def _intro_section(phys, d_prn, d_prn5) -> list[str]:
    """The report's title and its paragraph on the two tracks."""
    return [
        "# Reproduction of Manjunath & Bandyopadhyay (POF control of a smart "
        "Timoshenko beam)\n",
        "Two tracks. **Physical**: the beam of the paper's Tables 1-2 "
        "through jbeam's exact Timoshenko FE model. **Printed plant**: the paper's own "
        "state space (eq 106, decoded and shipped in `jbeam/data/printed_plant.json`) "
        "through jbeam's discretisation and POF design, at the printed tau = "
        f"{d_prn.tau:g} s and at tau = {d_prn5.tau:g} s. Injection-pole damping targets: "
        f"{TARGET_DAMPING} (the paper does not state its poles; a mode already more "
        "damped keeps its open-loop pole). Simulation grid: "
        f"{phys['substeps']} substeps per sub-interval Delta. Every number below is "
        "computed in this run; the assumptions are tabulated at the end.\n"]


def _disturbance_section(phys, L: float) -> list[str]:
    """The impulse Table 4 is computed for, and the peak tip deflections it gives on the
    ``L`` [m] beam, at that impulse and at the design impulse."""
    pk = {c: phys["peak_tip"][c] for c in ("open", "G", "K")}
    r0d = phys["design_impulse"]
    lo, hi = 100 * min(pk.values()) / L, 100 * max(pk.values()) / L
    # small-deflection theory wants the tip well under a tenth of the span
    where = ("all far outside small-deflection theory" if lo > 10 else
             "the largest far outside small-deflection theory" if hi > 10 else
             "within reach of small-deflection theory")
    return [
        "## The disturbance\n",
        f"Table 4 and the printed-plant figures (the paper's Figs 3-6) are computed "
        f"for a tip impulse of **{PAPER_IMPULSE:g} N s**: the paper does not state its "
        "impulse size, and 1 N s is SPEC's default. This is *not* the configuration's "
        f"design impulse `[disturbance].impulse` = {r0d:g} N s, which the physical-track "
        f"figures and the saturation study use. With {PAPER_IMPULSE:g} N s the peak tip "
        "deflection is "
        f"{pk['open'] * 1e3:.4g} mm open loop, {pk['G'] * 1e3:.4g} mm with G and "
        f"{pk['K'] * 1e3:.4g} mm with K: {lo:.0f} % to {hi:.0f} % of the {L:g} m "
        f"beam, {where}. The model is linear, so every response scales with "
        f"the impulse: at {r0d:g} N s the same peaks are {pk['open'] * r0d * 1e6:.3g}, "
        f"{pk['G'] * r0d * 1e6:.3g} and {pk['K'] * r0d * 1e6:.3g} um. Settling times "
        "do not depend on the impulse.\n"]


def _table3_section(paper, t3, phys, prn) -> list[str]:
    """Table 3 (natural frequencies and eigenvalues) against both tracks, and why the
    paper's frequencies cannot come from its beam."""
    f_paper = t3["natural_freq_hz"]
    f_phys = phys["freqs_hz"]
    eig_paper = t3["eigenvalues"]
    eig_prn = [e for e in prn["eig_A"] if e[1] > 0]
    eig_phys = [e for e in phys["eig_A"] if e[1] > 0]
    beta_imp = paper["beta_implied"]
    ratios = np.asarray(f_paper) / f_paper[0]
    eb = (np.asarray(_EB_ROOTS) / _EB_ROOTS[0]) ** 2
    return [
        "## Table 3: natural frequencies and eigenvalues\n",
        _table(["mode", "paper f [Hz]", "physical f [Hz]", "diff", "paper eig",
                "printed-plant eig (jbeam)", "physical eig (jbeam)"],
               [[i + 1, _fmt(f_paper[i]), _fmt(f_phys[i]),
                 f"{100 * (f_phys[i] / f_paper[i] - 1):+.0f} %",
                 f"{eig_paper[i][0]:g} ± {eig_paper[i][1]:g}j",
                 f"{eig_prn[i][0]:.3g} ± {eig_prn[i][1]:.5g}j",
                 f"{eig_phys[i][0]:.4g} ± {eig_phys[i][1]:.5g}j"] for i in range(3)]),
        f"\n*Why they differ.* The paper's frequency ratios are 1 : {ratios[1]:.2f} : "
        f"{ratios[2]:.2f}; bending modes of any cantilever are spaced at least "
        "1 : 3 : 5 (Euler-Bernoulli 1 : "
        f"{eb[1]:.2f} : {eb[2]:.1f}; shear lowers the higher ones but not to "
        f"{ratios[1]:.2f}). So Table 3 cannot come from the beam that Tables 1-2 describe; "
        f"jbeam's physical track gives 1 : {f_phys[1] / f_phys[0]:.2f} : "
        f"{f_phys[2] / f_phys[0]:.2f}. The paper's eigenvalue real parts imply "
        f"Rayleigh beta = {beta_imp:g}, not Table 1's {paper['beta_printed']:g}; with "
        "Table 1's beta the physical track has open-loop damping ratios "
        f"{_fmt(phys_zeta(phys))}. Physics wins: the physical track keeps Table 1's "
        "beta and reports what the beam does.\n"]


def _sampled_plant_section(paper, pr, d_prn, d_prn5) -> list[str]:
    """Eqs (121)-(125), the printed sampled matrices, against jbeam's at both tau, and
    why they match the tau = 0.05 s system."""
    rows = []
    for name, key, attr in (("Phi_tau (eq 121)", "Phi_tau_eq121", "Phi_tau"),
                            ("Gamma_tau (eq 122)", "Gamma_tau_eq122", "Gamma_tau"),
                            ("Phi_Delta (eq 124)", "Phi_delta_eq124", "Phi"),
                            ("Gamma_Delta (eq 125)", "Gamma_delta_eq125", "Gamma")):
        P = np.abs(np.asarray(pr[key]))
        a = np.abs(np.asarray(getattr(d_prn.systems, attr)))
        b = np.abs(np.asarray(getattr(d_prn5.systems, attr)))
        rows.append([name, _fmt(P.max()), _fmt(np.max(np.abs(a - P))),
                     _fmt(np.max(np.abs(b - P)))])
    return [
        "## Eqs (121)-(125): the sampled printed plant\n",
        _table(["matrix", "max |printed|", "max abs diff, jbeam tau=0.004",
                "max abs diff, jbeam tau=0.05"], rows),
        "\n(Magnitudes compared: the PDF extraction loses minus signs.) *Why.* The "
        "printed Phi_tau and Gamma_tau are the plant sampled at tau = 0.05 s, not the "
        "stated 0.004 s; at 0.05 s every mode aliases (omega tau = "
        f"{_fmt(np.asarray(paper['omega_rad_s']) * 0.05, 3)} rad). The printed "
        "Phi_Delta, Gamma_Delta match neither Delta = 0.0004 s nor Delta = 0.005 s: "
        "they are the aliased 0.05 s system resampled through a matrix logarithm: "
        "|expm(logm(Phi_tau(0.05 s)) / N)| differs from the printed |Phi_Delta| by "
        f"at most {_logm_resample_gap(d_prn5, pr):.2g}.\n"]


def _gains_section(pr, phys, prn, prn5, d_prn, d_prn5) -> list[str]:
    """Eqs (123) and (126), the printed G and K, against jbeam's gains on both tracks,
    why the printed K cannot realise the printed G, and the printed-plant design notes."""
    Gp = np.abs(np.asarray(pr["G_eq123"]))
    Kp = np.abs(np.asarray(pr["K_abs_eq126"]))
    GN5 = np.abs(np.asarray(d_prn5.systems.Gamma_N))
    realised = GN5 @ Kp   # an upper bound on |Gamma_N K| entrywise, whatever the signs
    notes = sorted(set(prn["notes"]) | set(prn5["notes"]))
    return [
        "## Eqs (123), (126): the gains\n",
        _table(["quantity", "paper", "jbeam, printed plant tau=0.004",
                "jbeam, printed plant tau=0.05", "jbeam, physical"], [
            ["max abs G", _fmt(Gp.max()), _fmt(np.abs(d_prn.G).max()),
             _fmt(np.abs(d_prn5.G).max()), "-"],
            ["rho(Phi_tau + G C)", "-", _fmt(prn["rho_G"], 6), _fmt(prn5["rho_G"], 6),
             _fmt(phys["rho_G"], 6)],
            ["norm K [V/V]", _fmt(np.linalg.norm(Kp, 2)) + " (of abs K)",
             _fmt(prn["norm_K"]), _fmt(prn5["norm_K"]), _fmt(phys["norm_K"])],
            ["rho(Phi_tau + Gamma_N K C)", "-", _fmt(prn["rho_K"], 6),
             _fmt(prn5["rho_K"], 6), _fmt(phys["rho_K"], 6)],
            ["LMI status / solve [s]", "-", f"{prn['lmi_status']} / {prn['lmi_seconds']:.3f}",
             f"{prn5['lmi_status']} / {prn5['lmi_seconds']:.3f}",
             f"{phys['lmi_status']} / {phys['lmi_seconds']:.3f}"],
            ["nu (controllability index)", "-", prn["nu"], prn5["nu"], phys["nu"]],
        ]),
        f"\n*Why.* The printed K cannot realise the printed G: with the tau = 0.05 s "
        f"Gamma_N, |Gamma_N| |K| (an entrywise upper bound on |Gamma_N K| whatever the "
        f"signs) is at most {realised.max():.2g}, while |G| reaches {Gp.max():.4g} - "
        f"{np.log10(Gp.max() / realised.max()):.1f} orders of magnitude apart. With the "
        "printed K the closed loop is the open loop. The gain that does realise G has "
        f"norm {prn5['norm_K']:.2g} V/V at tau = {d_prn5.tau:g} s (above): huge gains "
        "are physics here, because Gamma_N is tiny (a patch moves the beam little per "
        "volt) while G asks for state corrections of order one. G itself is not unique "
        "- it depends on the poles and on the "
        "placement algorithm - so only its scale is compared.\n",
        "Printed-plant design notes: " + " ".join(f"- {n}." for n in notes) + "\n"]


def _table4_section(paper, t4, phys, prn, prn5) -> list[str]:
    """Table 4 (peaks and settling times) against both tracks, and why its closed-loop
    rows cannot be reproduced."""
    rows = []
    for case, pkey in (("open", "open_loop"), ("G", "closed_loop_G"), ("K", "closed_loop_K")):
        for i in range(2):
            pv, ps = t4[pkey][f"y{i + 1}"]
            rows.append([f"{case}: y{i + 1}", f"{pv:g} V / {ps:g} s",
                         f"{prn['peak_y'][case][i]:.3g} V / {_settle(prn['settle_s'][case][i])}",
                         f"{prn5['peak_y'][case][i]:.3g} V / "
                         f"{_settle(prn5['settle_s'][case][i])}",
                         f"{phys['peak_y'][case][i]:.3g} V / "
                         f"{_settle(phys['settle_s'][case][i])}"])
    pu = paper["table4"]["peak_u_V"]
    rows.append(["K: peak u1, u2", f"{pu['u1']:g}, {pu['u2']:g} V",
                 _fmt(prn["peak_u_K"], 3) + " V", _fmt(prn5["peak_u_K"], 3) + " V",
                 _fmt(phys["peak_u_K"], 3) + " V"])
    return [
        "## Table 4: peaks and settling times (2 % of peak)\n",
        _table(["case", "paper", "printed plant tau=0.004", "printed plant tau=0.05",
                "physical"], rows),
        "\n*Why.* The paper does not state the impulse size, its poles or its "
        "simulation grid, and its printed K does not close the loop it claims (above), "
        "so its closed-loop rows cannot be reproduced from its own numbers. jbeam's "
        "closed loops realise G to the LMI's residual bound; the voltages that takes "
        f"for a {PAPER_IMPULSE:g} N s tap on the tip are what they are: the paper's "
        f"{pu['u1']:g} V and {pu['u2']:g} V come from a K that does nothing. "
        "Settling times with G are on the tau grid.\n\n"
        "Settling times do not depend on the impulse size; peaks do. The printed "
        "plant's C (one significant digit, decoded with low confidence) and E give "
        f"{prn['peak_y']['open'][0]:.2g} V on y1 for a {PAPER_IMPULSE:g} N s impulse, "
        f"against the paper's {t4['open_loop']['y1'][0]:g} V: the paper's impulse, or "
        f"its C and E, differ by about "
        f"{t4['open_loop']['y1'][0] / prn['peak_y']['open'][0]:.0e} and it does not "
        "say which. The "
        "printed-plant spectral radii are set by the uncoupled mode 2, whose pole "
        "no feedback can move.\n"]


def _spillover_section(phys) -> list[str]:
    """The 3-mode POF loop closed around the full-order FE model: stable or not."""
    return [
        "## Spillover\n",
        f"The POF loop designed on 3 modes, closed around the full-order FE model "
        f"({len(phys['eig_A'])} states in the design model, "
        f"{phys['n_states_full_order']} in the full-order check): "
        f"rho = {phys['rho_full_order']:.6f} (reduced model: {phys['rho_K']:.6f}). "
        + ("No spillover instability." if phys["rho_full_order"] < 1 else
           "**The full-order loop is unstable: spillover.**") + "\n"]


def _arrival_section(phys, config) -> list[str]:
    """The paper's design with the tap landing at any instant (SPEC §16), on the 3-mode
    and the full-order model; empty without ``phys["arrival"]``."""
    # ---- the honest numbers: any arrival time, the beam as built
    a = phys.get("arrival")
    if not a:
        return []
    rows = []
    for key, label in (("sample_reduced", "on a sample, 3-mode model"),
                       ("any_reduced", "any instant, 3-mode model"),
                       ("sample_full_order", "on a sample, full-order model"),
                       ("any_full_order", "any instant, full-order model")):
        v = a[key]
        rows.append([label, f"{v['cost']:.4g}", f"{1 - v['cost']:+.1%}",
                     f"{v['peak_voltage_V']:.4g}", f"{v['rho']:.4f}"])
    return [
        "## The paper's design when the tap lands at any instant (SPEC §16)\n",
        "The paper scores one tap landing exactly on a sampling instant. Averaged "
        "over the tap's arrival time (uniform over tau) and checked on the "
        "full-order FE model, with the paper's current amplifier and an ideal "
        f"{float(config.disturbance_impulse):g} N s tap (cost = tip energy + "
        "effort, open loop = 1; peak = worst arrival phase):\n",
        _table(["tap", "cost", "cut vs open loop", "peak |u| [V]", "rho"], rows),
        "\njbeam's own design problem (`jbeam optimize`) uses the phase-averaged "
        "cost, a 0.5 ms tap and a charge amplifier (README, *The design problem*); "
        "its certified answer is in `optimize.json`.\n"]


def _raised_peaks_section(phys) -> list[str]:
    """Where K raises a peak on the physical track (sensor and tip peaks against the
    open loop at :data:`PAPER_IMPULSE`), and why."""
    pk = phys["peak_tip"]
    rows = []
    for i in range(len(phys["peak_y"]["open"])):
        po, pkk = phys["peak_y"]["open"][i], phys["peak_y"]["K"][i]
        rows.append([f"sensor y{i + 1} [V]", f"{po:.4g}", f"{pkk:.4g}", f"{pkk / po:.3g}"])
    rows.append(["tip w [mm]", f"{pk['open'] * 1e3:.4g}", f"{pk['K'] * 1e3:.4g}",
                 f"{pk['K'] / pk['open']:.3g}"])
    s = ["## Where K raises a peak, and the voltages it needs\n",
         _table([f"physical, {PAPER_IMPULSE:g} N s", "open loop", "with K", "K / open"],
                rows), ""]
    raised = [r[0] for r in rows if float(r[3]) > 1.0 + 1e-6]
    pu_K = np.asarray(phys["peak_u_K"])
    if raised:
        s.append("**K raises the peak of " + ", ".join(raised) + ".** Why: K realises the "
                 "injection G only at the sampling instants t = k tau (Gamma_N K = G to the "
                 f"LMI residual {phys['lmi_residual']:.2g}); in between, the actuators hold "
                 f"voltages of up to {pu_K.max():.3g} V (||K|| = {phys['norm_K']:.3g} V/V), "
                 "which drive the beam harder than the impulse did before the next sample "
                 "corrects it. A peak that no sample sees is free for the LMI.\n")
    else:
        s.append("K raises no peak on the physical track.\n")
    return s


def _voltage_section(phys, prn, prn5, d_prn, d_prn5) -> list[str]:
    """The peak drive K needs at :data:`PAPER_IMPULSE` and at the design impulse against
    the voltage limit, and the largest impulse it rejects within the limit."""
    limit, r0d = phys["voltage_limit"], phys["design_impulse"]
    pu_K = np.asarray(phys["peak_u_K"])
    r0_max = limit / pu_K.max() * PAPER_IMPULSE
    return [
        f"**Voltage.** With K the peak drive is {_fmt(pu_K, 3)} V for "
        f"{PAPER_IMPULSE:g} N s and {_fmt(pu_K * r0d / PAPER_IMPULSE, 3)} V for the "
        f"design impulse {r0d:g} N s, against a {limit:g} V drive "
        f"([actuators].voltage_limit): {pu_K.max() / limit:.2g} and "
        f"{pu_K.max() * r0d / PAPER_IMPULSE / limit:.2g} times the limit, and beyond "
        "any piezo drive (patches depole at a few hundred to a few thousand volts). "
        "The largest tip impulse this K rejects within the limit is "
        f"**{r0_max:.2g} N s**. Why: the patches' authority is small (Gamma_N, "
        "the state change per volt, is tiny), and a gain that places the sampled "
        "poles where G puts them must be large. Printed-plant voltages: "
        f"{_fmt(prn['peak_u_K'], 3)} V (tau = {d_prn.tau:g} s), "
        f"{_fmt(prn5['peak_u_K'], 3)} V (tau = {d_prn5.tau:g} s).\n"]


def _saturation_section(phys) -> list[str]:
    """The same K with the drive clipped at the voltage limit, at the design impulse and
    at :data:`PAPER_IMPULSE`: demand, time saturated, tip energy, peaks and settling."""
    limit, r0d = phys["voltage_limit"], phys["design_impulse"]
    sat = phys["saturation"]
    rows = []
    for tag, r0 in (("design", r0d), ("paper", PAPER_IMPULSE)):
        z = sat[tag]
        rows.append([f"{r0:g} N s", _fmt(z["peak_u_demand"], 3),
                     _fmt(z["demand_over_limit_s"], 3), _fmt(z["saturated_s"], 3),
                     f"{z['linear']['tip_energy']:.3g} / {z['saturated']['tip_energy']:.3g}",
                     f"{z['linear']['peak_tip'] * 1e3:.3g} / "
                     f"{z['saturated']['peak_tip'] * 1e3:.3g}",
                     f"{_settle(z['linear']['settle_tip_s'])} / "
                     f"{_settle(z['saturated']['settle_tip_s'])}",
                     f"{_fmt(z['linear']['settle_s'], 3)} / {_fmt(z['saturated']['settle_s'], 3)}"])
    zd = sat["design"]
    red_lin = 1 - zd["linear"]["tip_energy"] / zd["open"]["tip_energy"]
    red_sat = 1 - zd["saturated"]["tip_energy"] / zd["open"]["tip_energy"]
    return [
        "## A saturating drive\n",
        f"The same K with every held voltage clipped at +-{limit:g} V (a saturating "
        "amplifier), physical track. The loop is then nonlinear, so the impulse "
        "matters; both are shown.\n",
        _table(["impulse", "peak demand [V]", "demand over limit [s]",
                "time saturated [s]", "tip energy [m^2 s] linear / saturated",
                "peak tip [mm] lin / sat", "tip settling [s] lin / sat",
                "sensor settling y1, y2 [s] lin / sat"], rows),
        f"\nOpen loop at {r0d:g} N s: tip energy {zd['open']['tip_energy']:.3g} m^2 s, "
        f"sensor settling {_fmt(zd['open']['settle_s'], 3)} s. Horizon "
        f"{zd['horizon_s']:g} s; settling = when the signal enters a band of 2 % of "
        "the run's own peak and stays in it through the last 5 % of the horizon "
        "(else \"not settled\").",
        f"At the design impulse K with a linear drive removes {100 * red_lin:.0f} % of "
        f"the open-loop tip energy; clipped at {limit:g} V it removes "
        f"{100 * red_sat:.0f} %; its tip settling time (2 % of its own peak) is "
        f"{_settle(zd['saturated']['settle_tip_s'])}, against "
        f"{_settle(zd['linear']['settle_tip_s'])} with the linear drive.\n"]


def _frequency_section(phys, d_phys) -> list[str]:
    """The peak tip receptance, open loop and with K, and where K amplifies most."""
    Hp = phys["tip_receptance_peak_m_per_N"]
    return [
        "## Frequency response\n",
        f"Peak tip receptance up to the Delta Nyquist frequency: {Hp['open']:.3g} m/N "
        f"open loop, {Hp['K']:.3g} m/N with K ({Hp['K'] / Hp['open']:.2g} x). "
        "Computed from the lifted tau-rate model (see the figure's caption). "
        f"K amplifies the tip response most at {phys['tip_receptance_worst_hz']:.4g} Hz, "
        f"by {phys['tip_receptance_worst_ratio']:.3g} x the open loop: above the tau "
        f"Nyquist frequency {0.5 / d_phys.tau:g} Hz the sampled loop cannot tell a "
        "vibration from its aliases.\n"]


def _logm_resample_gap(d5, pr) -> float:
    """Max entrywise gap between ``|expm(logm(Phi_tau) / N)|`` of the tau = 0.05 s design
    ``d5`` and the printed ``|Phi_Delta|`` (eq 124)."""
    Phi = np.asarray(d5.systems.Phi_tau)
    res = np.real(sl.expm(sl.logm(Phi) / d5.N))
    return float(np.max(np.abs(np.abs(res) - np.abs(np.asarray(pr["Phi_delta_eq124"])))))


def phys_zeta(phys) -> list[float]:
    """The open-loop damping ratios of the design model's modes, from ``phys["eig_A"]``."""
    eig = np.asarray([e for e in phys["eig_A"] if e[1] > 0])
    return (-eig[:, 0] / np.hypot(eig[:, 0], eig[:, 1])).tolist()
