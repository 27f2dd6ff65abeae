"""Reproduce Manjunath & Bandyopadhyay number by number, on two tracks (SPEC §9).

1. *Physical track*: the beam of the paper's Tables 1-2 through jbeam's FE model.
2. *Printed-plant track*: the paper's own state space (eq 106) through jbeam's
   discretisation and POF design, at the printed tau = 0.004 s and at tau = 0.05 s,
   which reproduces its eq (121).

Writes ``report.md``, ``results.json`` and PNG figures into one directory.
"""

from __future__ import annotations

import json
import sys
import time
from pathlib import Path

import numpy as np

from jbeam.config import paper_config
from jbeam.design import design_pof
from jbeam.evaluate import closed_loop_results, design_config
from jbeam.paper import printed_plant, printed_plant_state_space
from jbeam.plots import plot_open_vs_injection, plot_pof_response

__all__ = ["reproduce"]

TARGET_DAMPING = [0.05, 0.05, 0.05]


def _progress(step: int, total: int, text: str, t0: float) -> None:
    print(f"[{step}/{total}] {text} ({time.perf_counter() - t0:.1f} s)", file=sys.stderr,
          flush=True)


def _fmt(v, digits=4):
    if v is None:
        return "n/a"
    if isinstance(v, (list, tuple, np.ndarray)):
        return ", ".join(_fmt(x, digits) for x in v)
    return f"{v:.{digits}g}"


def _table(header, rows) -> str:
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    lines += ["| " + " | ".join(str(c) for c in r) + " |" for r in rows]
    return "\n".join(lines)


def _printed_track(tau: float, N: int, max_periods: int):
    design = design_pof(printed_plant_state_space(), tau, N, TARGET_DAMPING)
    res, trajs = closed_loop_results(design, max_periods=max_periods)
    return {**design.summary(), **res}, design, trajs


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
    t3, t4 = paper["table3"], paper["table4"]["peak_V_and_settle_s"]
    pr = paper["printed"]

    _progress(1, total, "physical track: FE model, POF design, simulations", t0)
    cap = max_periods or 20_000
    phys, d_phys, tr_phys = design_config(paper_config(), max_periods=cap)

    _progress(2, total, "printed-plant track at the printed tau = 0.004 s", t0)
    prn, d_prn, tr_prn = _printed_track(0.004, 10, cap)
    _progress(3, total, "printed-plant track at tau = 0.05 s (reproduces eq 121)", t0)
    prn5, d_prn5, tr_prn5 = _printed_track(0.05, 10, cap)

    _progress(4, total, "figures", t0)
    figs = []
    for tag, trajs, label in (("physical", tr_phys, "physical track (jbeam FE beam)"),
                              ("printed_tau0.004", tr_prn, "printed plant, tau = 0.004 s"),
                              ("printed_tau0.05", tr_prn5, "printed plant, tau = 0.05 s")):
        figs.append(plot_open_vs_injection(trajs, f"Open loop vs closed loop with G: {label}",
                                           out / f"fig_open_vs_G_{tag}.png"))
        figs.append(plot_pof_response(trajs["K"], f"Closed loop with POF gain K: {label}",
                                      out / f"fig_K_{tag}.png"))

    _progress(5, total, "report", t0)
    results = {"physical": phys, "printed_plant": {**prn, "tau_0.05": prn5},
               "assumptions": paper_config.__doc__.strip().splitlines(),
               "target_damping": TARGET_DAMPING}
    (out / "results.json").write_text(json.dumps(results, indent=1))
    report = _report(paper, t3, t4, pr, phys, prn, prn5, d_prn, d_prn5, figs)
    path = out / "report.md"
    path.write_text(report)
    print(f"report: {path}", flush=True)
    return path


def _report(paper, t3, t4, pr, phys, prn, prn5, d_prn, d_prn5, figs) -> str:
    f_paper = t3["natural_freq_hz"]
    f_phys = phys["freqs_hz"]
    eig_paper = t3["eigenvalues"]
    eig_prn = [e for e in prn["eig_A"] if e[1] > 0]
    eig_phys = [e for e in phys["eig_A"] if e[1] > 0]
    beta_imp = paper["beta_implied"]
    ratios = np.asarray(f_paper) / f_paper[0]
    s = []
    s.append("# Reproduction of Manjunath & Bandyopadhyay (POF control of a smart "
             "Timoshenko beam)\n")
    s.append("Two tracks (SPEC §9). **Physical**: the beam of the paper's Tables 1-2 "
             "through jbeam's exact Timoshenko FE model. **Printed plant**: the paper's own "
             "state space (eq 106, decoded in `jbeam/data/printed_plant.json`) through "
             "jbeam's discretisation and POF design, at the printed tau = 0.004 s and at "
             "tau = 0.05 s. Injection-pole damping targets: "
             f"{TARGET_DAMPING} (the paper does not state its poles; a mode already more "
             "damped keeps its open-loop pole). Tip impulse r0 = 1 N s. Simulation grid: "
             f"{phys['substeps']} substeps per sub-interval.\n")
    s.append("## Table 3: natural frequencies and eigenvalues\n")
    s.append(_table(["mode", "paper f [Hz]", "physical f [Hz]", "diff", "paper eig",
                     "printed-plant eig (jbeam)", "physical eig (jbeam)"],
                    [[i + 1, _fmt(f_paper[i]), _fmt(f_phys[i]),
                      f"{100 * (f_phys[i] / f_paper[i] - 1):+.0f} %",
                      f"{eig_paper[i][0]:g} ± {eig_paper[i][1]:g}j",
                      f"{eig_prn[i][0]:.3g} ± {eig_prn[i][1]:.5g}j",
                      f"{eig_phys[i][0]:.4g} ± {eig_phys[i][1]:.5g}j"] for i in range(3)]))
    s.append(f"\n*Why they differ.* The paper's frequency ratios are 1 : {ratios[1]:.2f} : "
             f"{ratios[2]:.2f}; bending modes of any cantilever are spaced at least "
             "1 : 3 : 5 (Euler-Bernoulli 1 : 6.27 : 17.5; shear lowers the higher ones but "
             "not to 1.9). So Table 3 cannot come from the beam that Tables 1-2 describe; "
             f"jbeam's physical track gives 1 : {f_phys[1] / f_phys[0]:.2f} : "
             f"{f_phys[2] / f_phys[0]:.2f}. The paper's eigenvalue real parts imply "
             f"Rayleigh beta = {beta_imp:g}, not Table 1's {paper['beta_printed']:g}; with "
             "Table 1's beta the physical track has open-loop damping ratios "
             f"{_fmt(phys_zeta(phys))}. Physics wins: the physical track keeps Table 1's "
             "beta and reports what the beam does.\n")

    s.append("## Eqs (121)-(125): the sampled printed plant\n")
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
    s.append(_table(["matrix", "max |printed|", "max abs diff, jbeam tau=0.004",
                     "max abs diff, jbeam tau=0.05"], rows))
    s.append("\n(Magnitudes compared: the PDF extraction loses minus signs.) *Why.* The "
             "printed Phi_tau and Gamma_tau are the plant sampled at tau = 0.05 s, not the "
             "stated 0.004 s; at 0.05 s every mode aliases (omega tau = "
             f"{_fmt(np.asarray(paper['omega_rad_s']) * 0.05, 3)} rad). The printed "
             "Phi_Delta, Gamma_Delta match neither Delta = 0.0004 s nor Delta = 0.005 s: "
             "they are the aliased 0.05 s system resampled through a matrix logarithm "
             "(paper/README item 3).\n")

    Gp = np.abs(np.asarray(pr["G_eq123"]))
    Kp = np.abs(np.asarray(pr["K_abs_eq126"]))
    GN5 = np.abs(np.asarray(d_prn5.systems.Gamma_N))
    realised = GN5 @ Kp   # an upper bound on |Gamma_N K| entrywise, whatever the signs
    s.append("## Eqs (123), (126): the gains\n")
    s.append(_table(["quantity", "paper", "jbeam, printed plant tau=0.004",
                     "jbeam, printed plant tau=0.05", "jbeam, physical"], [
        ["max abs G", _fmt(Gp.max()), _fmt(np.abs(d_prn.G).max()),
         _fmt(np.abs(d_prn5.G).max()), "-"],
        ["rho(Phi_tau + G C)", "-", _fmt(prn["rho_G"], 6), _fmt(prn5["rho_G"], 6),
         _fmt(phys["rho_G"], 6)],
        ["norm K [V/V]", _fmt(np.linalg.norm(Kp, 2)) + " (of abs K)", _fmt(prn["norm_K"]),
         _fmt(prn5["norm_K"]), _fmt(phys["norm_K"])],
        ["rho(Phi_tau + Gamma_N K C)", "-", _fmt(prn["rho_K"], 6), _fmt(prn5["rho_K"], 6),
         _fmt(phys["rho_K"], 6)],
        ["LMI status / solve [s]", "-", f"{prn['lmi_status']} / {prn['lmi_seconds']:.3f}",
         f"{prn5['lmi_status']} / {prn5['lmi_seconds']:.3f}",
         f"{phys['lmi_status']} / {phys['lmi_seconds']:.3f}"],
        ["nu (controllability index)", "-", prn["nu"], prn5["nu"], phys["nu"]],
    ]))
    s.append(f"\n*Why.* The printed K cannot realise the printed G: with the tau = 0.05 s "
             f"Gamma_N, |Gamma_N| |K| (an entrywise upper bound on |Gamma_N K| whatever the "
             f"signs) is at most {realised.max():.2g}, while |G| reaches {Gp.max():.4g} - "
             f"{np.log10(Gp.max() / realised.max()):.1f} orders of magnitude apart. With the "
             "printed K the closed loop is the open loop. The gain that does realise G has "
             "norm ~1e9 (jbeam's numbers above): huge gains are physics here "
             "(PITFALLS 6). G itself is not unique - it depends on the poles and on the "
             "placement algorithm - so only its scale is compared.\n")
    notes = sorted(set(prn["notes"]) | set(prn5["notes"]))
    s.append("Printed-plant design notes: " + " ".join(f"- {n}." for n in notes) + "\n")

    s.append("## Table 4: peaks and settling times (2 % of peak)\n")
    rows = []
    for case, pkey in (("open", "open_loop"), ("G", "closed_loop_G"), ("K", "closed_loop_K")):
        for i in range(2):
            pv, ps = t4[pkey][f"y{i + 1}"]
            rows.append([f"{case}: y{i + 1}", f"{pv:g} V / {ps:g} s",
                         f"{prn['peak_y'][case][i]:.3g} V / {prn['settle_s'][case][i]:.3g} s",
                         f"{prn5['peak_y'][case][i]:.3g} V / {prn5['settle_s'][case][i]:.3g} s",
                         f"{phys['peak_y'][case][i]:.3g} V / {phys['settle_s'][case][i]:.3g} s"])
    pu = paper["table4"]["peak_u_V"]
    rows.append(["K: peak u1, u2", f"{pu['u1']:g}, {pu['u2']:g} V",
                 _fmt(prn["peak_u_K"], 3) + " V", _fmt(prn5["peak_u_K"], 3) + " V",
                 _fmt(phys["peak_u_K"], 3) + " V"])
    s.append(_table(["case", "paper", "printed plant tau=0.004", "printed plant tau=0.05",
                     "physical"], rows))
    s.append("\n*Why.* The paper does not state the impulse size, its poles or its "
             "simulation grid, and its printed K does not close the loop it claims (above), "
             "so its closed-loop rows cannot be reproduced from its own numbers. jbeam's "
             "closed loops realise G to the LMI's residual bound; the voltages that takes "
             "for a 1 N s tap on the tip are what they are: the paper's 18 V and 39 V come "
             "from a K that does nothing. Settling times with G are on the tau grid.\n\n"
             "Settling times do not depend on the impulse size; peaks do. The printed "
             "plant's C (one significant digit, decoded with low confidence) and E give "
             f"{prn['peak_y']['open'][0]:.2g} V on y1 for a 1 N s impulse, against the "
             "paper's 3.6 V: the paper's impulse, or its C and E, differ by about "
             f"{3.6 / prn['peak_y']['open'][0]:.0e} and it does not say which. The "
             "printed-plant spectral radii are set by the uncoupled mode 2, whose pole "
             "no feedback can move.\n")

    s.append("## Spillover\n")
    s.append(f"The POF loop designed on 3 modes, closed around the full-order FE model "
             f"({len(phys['eig_A'])} states in the design model, "
             f"{phys['n_states_full_order']} in the full-order check): "
             f"rho = {phys['rho_full_order']:.6f} (reduced model: {phys['rho_K']:.6f}). "
             + ("No spillover instability." if phys["rho_full_order"] < 1 else
                "**The full-order loop is unstable: spillover.**") + "\n")
    s.append("## Figures\n")
    s += [f"- `{Path(f).name}`" for f in figs]
    s.append("\n## Assumptions\n")
    s.append("```\n" + paper_config.__doc__.strip() + "\n```\n")
    return "\n".join(s) + "\n"


def phys_zeta(phys) -> list[float]:
    eig = np.asarray([e for e in phys["eig_A"] if e[1] > 0])
    return (-eig[:, 0] / np.hypot(eig[:, 0], eig[:, 1])).tolist()
