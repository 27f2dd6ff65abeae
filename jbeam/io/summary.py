"""The screen summary of one design (``jbeam design``): the numbers a design is ranked by.

Host-side text formatting of the results dict of :func:`jbeam.design.evaluate.design_config`:
the design loss and the certificate's numbers, the tip-energy cut, the peak tip
deflection and the peak voltage against the limit, rho of the reduced and the full-order
loop, one row per case (open loop, G, K) of tip numbers, and the verdict - certified, or
each reason with what to try next.

Settling time here is that of the tip deflection (:func:`jbeam.control.simulate.settling_time`):
when ``|w_tip|`` enters a band of 2 % of its own peak and stays in it; a tip still outside
the band in the last 5 % of the simulated horizon ``T`` reads "not settled within T".
Sensor peaks are not ranked: a strain-rate sensor peaks at ``t = 0+``, where it reads the
impulse itself (``C E r0``, the same with or without control).
"""

from __future__ import annotations

import math
import re
import textwrap

from jbeam.design.certify import GAIN_START_WORDS
from jbeam.design.objective import LOSS_CAP

__all__ = ["design_summary", "next_steps", "format_length", "format_voltage",
           "gain_start_words", "failed_starts", "start_failure", "bound_words",
           "DESIGN_RESULTS_GLOSSARY"]

#: what design.json's result keys a reader could confuse are: two G tip energies that
#: differ (by about a percent) because they are two realisations of the G case
#: (:func:`jbeam.design.evaluate.closed_loop_results`). `jbeam design --out` writes it
#: as design.json's ``glossary`` where the command passes it on (jbeam/cli.py).
DESIGN_RESULTS_GLOSSARY = {
    "tip_energy": "int w_tip^2 dt [m^2 s] per case from the response metrics of each "
                  "case's own simulation; its G is the ideal injection simulated at the tau "
                  "instants only (the paper's G case), so its samples miss the intersample "
                  "motion",
    "tip": "per case the tip numbers a design is ranked by; tip.G (energy_m2s, peak_m, "
           "settle_s, ...) is the G case realised on the fine grid (the injection held "
           "over each sub-interval, simulate_injection_held) - not the tau-instant "
           "simulation of tip_energy.G, so the two G energies differ; open loop and K "
           "are the same simulation in both",
    "tip_energy_cut": "1 - tip.K.energy_m2s / tip.open.energy_m2s",
}

#: certificate keys printed in their own lines (the others are listed generically)
_KNOWN = {"certified", "reasons", "gain", "seconds", "loss", "terms", "surrogate_loss",
          "lmi_loss", "surrogate_gap", "quadratic_bound", "quadratic_exact", "rho_reduced",
          "rho_full_order", "peak_voltage_V", "peak_voltage_full_order_V", "voltage_limit_V",
          "impulse_Ns", "timing", "tap_duration_s", "phases", "reduced", "full_order",
          "gain_starts", "family", "glossary"}

#: a verified Lyapunov bound more than this many times the exact cost (or above the open
#: loop's) is printed as "not informative": it is valid, but says nothing the exact value
#: does not (the full-order model's fast overdamped modes force a large eps into it)
BOUND_INFORMATIVE = 10.0


#: the design loss's terms shown (jbeam.design.objective.gain_loss)
_TERMS = ("tip", "effort", "voltage", "overlap", "barrier")


def format_length(v: float | None) -> str:
    """A deflection [m] in m, mm, um or nm, three significant digits."""
    if v is None or not math.isfinite(v):
        return "n/a"
    a = abs(v)
    for scale, unit in ((1.0, "m"), (1e-3, "mm"), (1e-6, "um"), (1e-9, "nm")):
        if a >= scale or unit == "nm":
            return f"{v / scale:.3g} {unit}"
    return f"{v:.3g} m"


def format_voltage(v: float | None) -> str:
    """A voltage [V] in V, kV or MV (uV, mV below 1 V), three significant digits."""
    if v is None or not math.isfinite(v):
        return "n/a"
    a = abs(v)
    for scale, unit in ((1e6, "MV"), (1e3, "kV"), (1.0, "V"), (1e-3, "mV")):
        if a >= scale:
            return f"{v / scale:.3g} {unit}"
    return f"{v * 1e6:.3g} uV"


def _seconds(v: float | None, horizon: float) -> str:
    if v is None or not math.isfinite(v):
        return f"not settled within {horizon:.3g} s"
    return f"{v:.3g} s"


def _value(v) -> str:
    if v is None:
        return "n/a"
    if isinstance(v, bool):
        return "yes" if v else "no"
    if isinstance(v, (int, float)):
        return f"{v:.4g}"
    if isinstance(v, (list, tuple)):
        return ", ".join(_value(x) for x in v)
    if isinstance(v, dict):
        return ", ".join(f"{k} {_value(x)}" for k, x in v.items())
    return str(v)


def next_steps(reason: str, res: dict) -> list[str]:
    """What to try next for one failed check ``reason`` of a design with results ``res``."""
    cert = res.get("certification", {})
    limit = cert.get("voltage_limit_V", res.get("voltage_limit_V"))
    r0 = cert.get("impulse_Ns", res.get("impulse_Ns", res.get("r0")))
    if "exceeds the limit" in reason or "voltage" in reason:
        tips = ["`jbeam optimize --config F` searches the layout, tau and N with the gain "
                "optimized under the limit",
                "lower [control].target_damping: less added damping asks less voltage"]
        found = re.search(r"voltage ([0-9.eE+-]+) V", reason)
        peak = float(found.group(1)) if found else max(cert.get("peak_voltage_V") or [0.0])
        if limit and r0 and peak > 0 and math.isfinite(peak):
            tips.append(f"this gain stays within {limit:g} V up to a "
                        f"{limit / peak * r0:.2g} N s tip impulse (the loop is linear)")
        if "full-order" in reason:
            tips.append("the full-order loop also feels the modes the design model leaves "
                        "out: retain more ([model].n_modes), model the tap's duration "
                        "([disturbance].duration), or read strain, not strain rate "
                        "([electronics].amplifier = \"charge\")")
        tips.append("raise [actuators].voltage_limit only if the amplifier and the patches "
                    "take it")
        return tips
    if "full-order" in reason or "spillover" in reason:
        return ["lower [control].target_damping of the designed modes",
                "retain more modes ([model].n_modes) so the design sees the mode that "
                "goes unstable", "or try another [control].tau"]
    if "unstable" in reason:
        return ["change [control].tau or [control].N (N >= nu)",
                "lower [control].target_damping"]
    if "Lyapunov" in reason or "certificate" in reason:
        return ["[control].refine_steps = 0 certifies the LMI gain itself",
                "or try another [control].tau"]
    if "open loop" in reason or "open-loop" in reason:
        return ["the controller does not help the beam as built: `jbeam optimize`, or "
                "retain more modes ([model].n_modes)"]
    if "design failed" in reason or "no LMI" in reason:
        return ["check [control].tau against the modes (omega tau near k pi cannot be "
                "placed) and the patch layout (each designed mode must be controllable "
                "and observable)"]
    return ["see README, Certification"]


def gain_start_words(name: str, start: dict, model: str = "design model") -> str:
    """One start of the gain solver (``certification.gain_starts[name]``) in words: what
    its L-BFGS reached (the limit as a penalty) and at which peak voltage, what the polish
    to the exact limit did, and where the start ended - its phase-averaged quadratic cost,
    worst-phase peak voltage on each model (``model``, the design model's name, e.g.
    ``"3-mode model"``, and the full-order model where the start records it: the two
    differ, and `jbeam design`'s progress line gives the larger) and whether it is
    feasible (stable, within the limit on the reduced and the full-order model)."""
    who = GAIN_START_WORDS.get(name, name)
    lb, lbu = start.get("lbfgs_loss"), start.get("lbfgs_peak_u")
    if lb is None:
        first = ""
    elif not lb < LOSS_CAP:
        first = ("L-BFGS (the limit as a penalty) stayed where the loss's smooth bound on "
                 f"rho is >= 1 (the loss there is its cap {LOSS_CAP:g}, not a cost)")
    else:
        first = f"L-BFGS (the limit as a penalty) reached loss {lb:.4g}"
    if first and lbu is not None:
        first += f" at peak {format_voltage(lbu)}"
    status = str(start.get("polish") or "")
    effort = []
    if start.get("polish_rounds") and "polish_iterations" in start:     # the barrier
        effort.append(f"{start['polish_rounds']} active-set rounds, "
                      f"{start['polish_iterations']} Newton iterations on up to "
                      f"{start.get('polish_max_pairs', 0)} (period, phase) pairs")
    elif start.get("polish_rounds"):              # a file written by the SLSQP polish
        effort.append(f"{start['polish_rounds']} SLSQP rounds, "
                      f"{start.get('polish_slsqp_iterations', 0)} iterations")
    if start.get("polish_max_rows"):           # the rows SLSQP ran on
        effort.append(f"up to {start['polish_max_rows']} constraint rows")
    if start.get("polish_stop_rows"):          # the rows that stopped it (SLSQP never saw)
        effort.append(f"stopped at {start['polish_stop_rows']} rows near the limit")
    if start.get("polish_seconds") is not None:
        effort.append(f"{start['polish_seconds']:.0f} s")
    effort = f" ({', '.join(effort)})" if effort else ""
    # the polish's status, then (after a give-up that kept a point) why it stopped
    head, _, then = status.partition("; then ")
    then = f", then {then}" if then else ""
    if head.startswith("kept"):              # polished=True too: the start is returned
        second = ("the polish kept the start"
                  + (" scaled down to the limit" if "scaled" in head else "") + effort + then)
    elif start.get("polished"):
        second = ("polished to the exact limit"
                  + (" from the start scaled down until its smooth bound of the peak (not "
                     "only the peak) is inside the limit" if "scaled" in head else "")
                  + effort + then)
    elif status:
        second = f"polish: {status}{effort}"
    else:
        second = ""
    feasible = start.get("feasible")
    peak = start.get("peak_voltage_V")
    peak_fo = start.get("peak_voltage_full_order_V")
    q = start.get("quadratic")
    unstable = [f"rho {start[k]:.6g} on the {model} model" for k, model in (
        ("rho", "design"), ("rho_full_order", "full-order"))
        if start.get(k) is not None and not start[k] < 1]
    end = ("feasible" if feasible else "not feasible") + (
        f": quadratic cost {q:.4g}" if q is not None and math.isfinite(q) and feasible
        else f": unstable, {' and '.join(unstable)}" if unstable and not feasible
        else "") + (f", worst-phase peak {format_voltage(peak)} on the {model}"
                    + (f", {format_voltage(peak_fo)} on the full-order model"
                       if peak_fo is not None else "")
                    if peak is not None and not unstable else "")
    return f"{who}: " + "; ".join(x for x in (first, second, end) if x)


def _unstable(start: dict) -> str | None:
    """Where a start of the gain solver ended unstable, in words (None if it did not, or
    its record does not say): the polish's "not run: ... unstable" status, else its rho
    on the design model, else on the full-order model."""
    status = str(start.get("polish") or "")
    if status.startswith("not run") and "unstable" in status:
        found = re.search(r"rho = ([^)\s]+)", status)
        return ("ended unstable on the design model"
                + (f" (rho {found.group(1)})" if found else "") + ", so it was not polished")
    for key, model in (("rho", "design"), ("rho_full_order", "full-order")):
        rho = start.get(key)
        if rho is not None and not rho < 1:
            return f"ended unstable on the {model} model (rho {rho:.6g})"
    return None


def start_failure(start: dict, limit: float | None = None, *, say_limit: bool = True) -> str:
    """Why a start of the gain solver (``certification.gain_starts[name]``) ended without
    a feasible gain, as a verb phrase: unstable (the polish's status and rho of the
    reduced and the full-order loop), else over the voltage limit (its worst-phase peak
    on either model against ``limit``; the limit in the words with ``say_limit``), else
    "found no feasible gain"."""
    unstable = _unstable(start)
    if unstable:
        return unstable
    peaks = [start.get(k) for k in ("peak_voltage_V", "peak_voltage_full_order_V")]
    if limit and any(v is not None and not v <= limit for v in peaks):
        return ("found no gain within the voltage limit"
                + (f" ({limit:g} V)" if say_limit else ""))
    return "found no feasible gain"


def failed_starts(starts: dict | None, limit: float | None = None) -> list[str]:
    """One sentence per start of the gain solver that ended without a feasible gain
    (``"the start from the LMI gain found no gain within the voltage limit (200 V):
    22.3 kV after its L-BFGS"``, or that it ended unstable: :func:`start_failure`); empty
    when every start is feasible."""
    out = []
    for name, s in (starts or {}).items():
        if s.get("feasible"):
            continue
        who = GAIN_START_WORDS.get(name, name)
        why = start_failure(s, limit)
        lbu = s.get("lbfgs_peak_u")
        after = (f": {format_voltage(lbu)} after its L-BFGS"
                 if lbu is not None and not why.startswith("ended unstable") else "")
        status = str(s.get("polish") or "")
        if status.startswith("gave up"):
            # the whole reason is on the start's own row (gain starts): its gist here
            after += (f"; its polish {status.split(':')[0]} (the cap for a start this far "
                      "over the limit)")
        out.append(f"the start from {who} {why}{after}")
    return out


def bound_words(value: float | None, bound: float | None, open_loop: float | None) -> str:
    """``" (bound 0.4023)"``, or ``" (bound 2.7e+04: not informative)"`` where the
    verified bound is more than :data:`BOUND_INFORMATIVE` times the value or above the
    open loop's cost (valid, but it certifies no more than the open loop does)."""
    if bound is None:
        return " (no certificate)"
    loose = (value is not None and value > 0 and bound > BOUND_INFORMATIVE * value) or (
        open_loop is not None and bound > open_loop)
    return f" (bound {bound:.2g}: not informative)" if loose else f" (bound {bound:.4g})"


def _open_loop_scale(cert: dict) -> str:
    """The loss's scale in words: the open loop of this design on it. The loss is per
    J_ref, the open-loop tip energy of the design ([control].tip_reference when set - as
    ``jbeam optimize``'s best.toml sets it to the input design's - then this design's
    own open loop is not 1)."""
    own = (cert.get("reduced") or {}).get("open_loop")
    if own is None:
        return "open loop = 1"
    if abs(own - 1.0) <= 1e-9:
        return f"open loop = {own:.4g}: the scale is this design's own open-loop tip energy"
    if cert.get("tap_duration_s") and 0.0 < own - 1.0 <= 1e-3:
        # the cost counts from the tap's start (SPEC 17), the scale from its end
        return (f"open loop = {own:.6g}: the scale is this design's own open-loop tip "
                f"energy after the tap (the tip energy during the tap adds "
                f"{100 * (own - 1.0):.2g} %)")
    return (f"open loop = {own:.4g}: the scale is [control].tip_reference, not this "
            "design's own open-loop tip energy")


def _loops(cert: dict, limit: float) -> list[str]:
    """The certificate's per-model table: rho, the (phase-averaged) cost with its
    verified bound, the worst-phase peak voltage and the phase it occurs at."""
    models = [(name, cert.get(key)) for name, key in (("reduced", "reduced"),
                                                      ("full order", "full_order"))]
    models = [(n, d) for n, d in models if isinstance(d, dict)]
    if not models:
        return []
    timing = cert.get("timing", "sample")
    dur = cert.get("tap_duration_s") or 0.0
    lines = ["tap              " + (
        f"lands at any instant of the output period ({cert.get('phases', 1)} arrival "
        "phases checked)" if timing == "any" else "lands on a sampling instant")
        + (f"; a {dur * 1e3:g} ms half sine" if dur else "; an ideal impulse")]
    w = 26

    def row(label, cells):
        return (f"  {label:<21}" + "".join(f"{c:<{w}}" for c in cells)).rstrip()

    lines.append(row("certificate", [f"{n} ({d.get('states', '?')} states)"
                                     for n, d in models]))

    def unstable(d):
        rho = d.get("rho")
        return rho is None or not rho < 1

    def cost(d):
        if unstable(d):
            return f"unbounded (rho {_value(d.get('rho'))})"
        return _value(d.get("quadratic")) + bound_words(
            d.get("quadratic"), d.get("quadratic_bound"), d.get("open_loop"))

    # the quadratic cost (tip + effort) of the exact Lyapunov / covariance sum: the loss
    # line above adds the barrier and overlap terms to it
    lines.append(row("quadratic" + (", phase-avg" if timing == "any" else ""),
                     [cost(d) for _, d in models]))
    lines.append(row("  open loop", [_value(d.get("open_loop")) for _, d in models]))

    def volts(d):
        if unstable(d):
            return "unbounded (unstable)"
        pv = d.get("peak_voltage") or []
        over = any(v is None or not v <= limit for v in pv)
        return ", ".join(format_voltage(v) for v in pv) + (" OVER" if over else "")

    lines.append(row("worst-phase |u|" if timing == "any" else "peak |u|",
                     [f"{volts(d):<{w}}" for _, d in models]) + f"  limit {limit:g} V")
    if timing == "any":
        lines.append(row("  tap before sample",
                         [("n/a" if d.get("worst_phase") is None or unstable(d) else
                           f"{d['worst_phase'] * 1e3:.3g} ms") for _, d in models]))
    return lines


def design_summary(res: dict) -> list[str]:
    """The screen lines of ``jbeam design`` for the results dict ``res`` of
    :func:`jbeam.design.evaluate.design_config` (see the module docstring)."""
    cert = res.get("certification", {})
    r0 = res.get("impulse_Ns", res["r0"])
    limit = res.get("voltage_limit_V", cert.get("voltage_limit_V"))
    horizon = float(res["horizon_s"])
    gain = cert.get("gain") or "lmi"
    start = _gain_start(gain)
    lines = _plant_lines(res, r0, limit)
    lines.append(_gain_line(res, gain, start))
    if cert.get("loss") is not None:
        lines.append(_loss_line(cert))
    lines += _performance_lines(res, cert)
    lines += _loops(cert, limit) or [_peak_voltage_line(res, cert, limit)]
    lines += _certificate_extra_lines(cert)
    lines.append("")
    lines += _case_table(res, horizon)
    peak_note = _peak_note(res)
    if peak_note:
        lines.append(peak_note)
    lines.append(_rows_note(cert, r0, horizon))
    lines.append("")
    lines += _verdict_lines(res)
    kept = GAIN_START_WORDS.get(start, start) if gain.startswith("optimal") else None
    for text in failed_starts(cert.get("gain_starts") or {}, limit):
        lines.append(f"note: {text}" + (f"; the gain is the one from {kept}" if kept else ""))
    lines += [f"note: {note}" for note in res.get("notes", [])]
    return _wrap(lines)


def _gain_start(gain: str) -> str:
    """The start an optimized gain (``certification.gain``, ``"optimal (from zero)"``)
    came from, in words (:data:`GAIN_START_WORDS`); "" for a gain that was not optimized."""
    if not gain.startswith("optimal"):
        return ""
    start = gain[gain.find("from ") + 5:].rstrip(")") if "from " in gain else ""
    return GAIN_START_WORDS.get(start, start or "K = 0")


def _plant_lines(res: dict, r0: float, limit: float) -> list[str]:
    """The summary's first lines: the disturbance ``r0`` [N s] and the drive limit
    ``limit`` [V], the modes of the design model, tau and N."""
    n_full = res.get("n_states_full_order")
    return [
        f"disturbance      {r0:g} N s tip impulse ([disturbance].impulse); drive limit "
        f"+-{limit:g} V",
        f"modes [Hz]       {', '.join(f'{f:.2f}' for f in res['freqs_hz'])}   "
        f"({len(res['freqs_hz'])}-mode design model"
        + (f"; full order {n_full} states)" if n_full else ")"),
        f"tau, N           {res['tau'] * 1e3:.4g} ms, {res['N']}   (controllability index "
        f"nu = {res['nu']}; Delta = {res['tau'] / res['N'] * 1e3:.4g} ms)"]


def _gain_line(res: dict, gain: str, start: str) -> str:
    """The gain K's line: how it was found (optimized from ``start``, LQ-refined or the
    LMI's), its norm [V/V] and the LMI's status, solver and time."""
    lmi = f"{res['lmi_status']}, {res['lmi_solver']}, {res['lmi_seconds']:.3f} s"
    if gain.startswith("optimal"):
        return (f"gain K           optimized on the design cost (from {start}), ||K|| = "
                f"{res['norm_K']:.4g} V/V   (the LMI start: {lmi})")
    return (f"gain K           {'LQ-refined' if gain == 'refined' else 'LMI'}, ||K|| = "
            f"{res['norm_K']:.4g} V/V   (LMI {lmi})")


def _loss_line(cert: dict) -> str:
    """The certified design loss's line: its terms, its scale, the surrogate gain's loss
    and the voltage penalty it leaves out."""
    extra = []
    given = cert.get("terms") or {}
    if given.get("quadratic") is not None:
        # the loss is the certificate's exact quadratic cost (the table below: the tap
        # followed through the loop) plus the barrier and overlap terms; the gradient
        # path's model of that cost (its tip + effort) is said beside it
        q = cert.get("quadratic_exact")
        q = given["quadratic"] if q is None else q
        parts = [f"{k} {given[k]:.3g}" for k in ("tip", "effort") if k in given]
        extra.append(f"= quadratic {q:.4g}"        # terms below 1e-9 of it left out
                     + "".join(f" + {k} {given[k]:.3g}" for k in ("barrier", "overlap")
                               if abs(given.get(k, 0.0)) > 1e-9 * abs(q))
                     + (f"; the gradient path's model of the quadratic "
                        f"{given['quadratic']:.4g} = {' + '.join(parts)}" if parts else ""))
    else:
        terms = {k: given[k] for k in _TERMS if k in given and k != "voltage"}
        if terms:
            extra.append("terms " + ", ".join(f"{k} {v:.3g}" for k, v in terms.items()))
    extra.append(_open_loop_scale(cert))
    if cert.get("surrogate_loss") is not None:
        extra.append("the paper's route (the least-norm K of G) at this design: loss "
                     f"{cert['surrogate_loss']:.4g}")
    if given.get("voltage") is not None:
        # the certified loss gates the limit instead (certify_gain): the penalty the
        # gradient path sees is not part of it
        extra.append(f"the gradient path's voltage penalty {given['voltage']:.3g} is "
                     "not in it: the limit is a constraint here")
    return f"loss             {cert['loss']:.4g}   (" + "; ".join(extra) + ")"


def _performance_lines(res: dict, cert: dict) -> list[str]:
    """The tip-energy cut, the peak tip deflection with K and open loop, and rho of K
    (reduced and full order) and of the ideal injection G."""
    tip = res["tip"]
    cut = res.get("tip_energy_cut")
    rho_full = cert.get("rho_full_order", res.get("rho_full_order"))
    return [
        "tip-energy cut   " + ("n/a (no tip output)" if cut is None else
                               f"{100 * cut:.1f} % (K against the open loop)"),
        f"peak tip         {format_length(tip['K']['peak_m'])} with K, "
        f"{format_length(tip['open']['peak_m'])} open loop",
        f"rho              K {res['rho_K']:.6f} reduced, "
        + (f"{rho_full:.6f} full order" if rho_full is not None else "full order n/a")
        + f";  G {res['rho_G']:.6f} (ideal injection)"]


def _peak_voltage_line(res: dict, cert: dict, limit: float) -> str:
    """The peak voltage line against ``limit`` [V], for a certificate without its
    per-model table (:func:`_loops`)."""
    peak_v = cert.get("peak_voltage_V") or res["peak_u_K"]
    worst = max(peak_v)
    verdict = (f"> limit {limit:g} V ({worst / limit:.3g} x)" if worst > limit
               else f"<= limit {limit:g} V")
    full_v = cert.get("peak_voltage_full_order_V")
    return (f"peak voltage     {', '.join(format_voltage(v) for v in peak_v)}  {verdict}"
            + (f"   (full order: {', '.join(format_voltage(v) for v in full_v)})"
               if full_v else ""))


def _certificate_extra_lines(cert: dict) -> list[str]:
    """The gain solver's starts in words, the design family, and any certificate key not
    printed elsewhere (:data:`_KNOWN`)."""
    lines = []
    starts = cert.get("gain_starts") or {}
    states = (cert.get("reduced") or {}).get("states")
    model = f"{states // 2}-mode model" if isinstance(states, int) else "design model"
    for i, (name, st) in enumerate(starts.items()):
        # each start of the gain solver in words (a raw dict read "lbfgs_loss 1000" as a
        # loss: it is the loss's cap where its stability bound reaches 1)
        lines.append(f"{'gain starts' if i == 0 else '':<16} "
                     f"{gain_start_words(name, st, model)}")
    if cert.get("family"):
        lines.append(f"{'family':<16} {_value(cert['family'])}")
    other = {k: v for k, v in cert.items() if k not in _KNOWN}
    for k, v in other.items():                  # numbers the certificate gains later
        lines.append(f"{k:<16} {_value(v)}")
    return lines


def _case_table(res: dict, horizon: float) -> list[str]:
    """One row per case (open loop, G, K) of tip numbers: peak, peak after 2 tau,
    settling time within ``horizon`` [s], energy, and K's peak voltage."""
    tip = res["tip"]
    lines = [f"{'case':<20}{'peak tip':>10}{'t >= 2 tau':>12}{'tip settling':>25}"
             f"{'tip energy [m^2 s]':>20}{'peak |u|':>10}"]
    rows = (("open loop", "open", None),
            ("G (ideal injection)", "G", None),
            ("K (POF)", "K", max(res["peak_u_K"])))
    for label, case, pu in rows:
        t = tip[case]
        energy = "n/a" if t["energy_m2s"] is None else f"{t['energy_m2s']:.4g}"
        lines.append(f"{label:<20}{format_length(t['peak_m']):>10}"
                     f"{format_length(t.get('peak_after_2tau_m')):>12}"
                     f"{_seconds(t['settle_s'], horizon):>25}{energy:>20}"
                     f"{(format_voltage(pu) if pu is not None else '-'):>10}")
    return lines


def _peak_note(res: dict) -> str | None:
    """A note when the peak tip is the same in every case because it comes before the
    first sample can act (and whether the t >= 2 tau peak ranks them); else None."""
    tip = res["tip"]
    peaks = [tip[c]["peak_m"] for c in ("open", "G", "K")]
    when = tip["open"].get("peak_time_s")
    if not (None not in peaks and max(peaks) > 0
            and (max(peaks) - min(peaks)) <= 1e-3 * max(peaks)
            and when is not None and when < res["tau"]):
        return None
    late = [tip[c].get("peak_after_2tau_m") for c in ("open", "G", "K")]
    late_same = None not in late and (max(late) - min(late)) <= 1e-3 * max(late)
    return (f"note: the peak tip comes at t = {when * 1e3:.3g} ms, before the first sample "
            f"after the tap can act (tau = {res['tau'] * 1e3:.4g} ms): it is the same with "
            "and without control; "
            + ("so is the t >= 2 tau peak; the energy and the settling rank the cases"
               if late_same else
               "the t >= 2 tau peak, the energy and the settling rank the cases"))


def _rows_note(cert: dict, r0: float, horizon: float) -> str:
    """What the case table's rows are: the impulse ``r0`` [N s], the horizon [s], and
    its columns in words."""
    dur = cert.get("tap_duration_s") or 0.0
    return (f"rows: an ideal {r0:g} N s impulse on a sampling instant"
            + (f" (not the {dur * 1e3:g} ms half sine the certificate checks)" if dur else "")
            + f", simulated for {horizon:.3g} s; t >= 2 tau = the "
            "peak after the first full period in which a gain can act (up to t = tau none "
            "may have acted yet); tip settling = when |w_tip| enters a 2 % band of its own "
            "peak and stays in it (through the last 5 % of the horizon); G = the ideal "
            "injection held over each tau (exact at k tau)")


#: a certified gain whose cost is within this fraction of the open loop's "barely acts"
BARELY = 0.01


def _verdict_lines(res: dict) -> list[str]:
    """The verdict: certified, or each failed check with what to try next (each tip
    once)."""
    if res["certified"]:
        lines = ["certified        yes: stable on the reduced and the full-order model, peak "
                 "voltage within the limit on both, a verified Lyapunov bound of the cost on "
                 "the reduced model, the full-order cost (exact) below the open loop's"]
        red = (res.get("certification") or {}).get("reduced") or {}
        q, ol = red.get("quadratic"), red.get("open_loop")
        if q is not None and ol and q >= (1.0 - BARELY) * ol:
            v = res.get("voltage_limit_V")
            limit = f"the limit {v:g} V" if isinstance(v, (int, float)) else "the limit"
            lines.append(f"                 but the gain barely acts: its cost is "
                         f"{100 * q / ol:.2f} % of the open loop's ({limit} leaves it "
                         "almost nothing to act with: raise [actuators].voltage_limit, or "
                         "move the patches)")
        return lines
    lines = ["certified        no:"]
    said = set()
    for reason in res["reasons"]:
        lines.append(f"  - {reason}")
        for tip_ in next_steps(reason, res):
            if tip_ not in said:
                said.add(tip_)
                lines.append(f"      try: {tip_}")
    return lines


def _wrap(lines: list[str], width: int = 100) -> list[str]:
    """Lines longer than ``width`` wrapped, continuation lines indented under the text."""
    out = []
    for line in lines:
        if len(line) <= width:
            out.append(line)
            continue
        body = line.lstrip()
        lead = line[:len(line) - len(body)]
        if body.startswith(("- ", "try: ", "note: ")):
            more = lead + " " * (body.index(" ") + 1)
        elif body[15:17] == "  ":                        # a padded label
            more = lead + " " * 17                      # under the value column
        elif len(lead) == 17:                           # a row under a label's first
            more = lead
        else:
            more = lead + "  "
        out += textwrap.wrap(line, width, initial_indent="", subsequent_indent=more,
                             break_on_hyphens=False, break_long_words=False)
    return out
