"""What the new user's screens on a 0.30 m beam said wrong (issue 19, second pass): the
gain solver's starts in words and a failed start said so, a vacuous Lyapunov bound said
to be one, the loss and the certificate's cost named apart, best.toml's labels and units,
the history figure's steps and caption, the response figure's span.

References are the inputs themselves (the results dict a summary is printed from, written
here with the numbers of the recorded 0.30 m screens; the configuration best.toml is
written from; a decaying sinusoid with a known envelope; matplotlib's own layout of the
figure): no pipeline runs here, so the module takes seconds.
"""

import dataclasses
import json
import math

import numpy as np
from conftest import config_labels

from jbeam.config import config_from_dict, show_config
from jbeam.io.optimize_report import best_toml, closing_lines
from jbeam.io.plots import decay_horizon, history_figure
from jbeam.io.summary import bound_words, design_summary, failed_starts, gain_start_words

LONG = {"beam": {"length": 0.30, "n_elements": 12},
        "patches": {"actuator_centres": [0.0125, 0.0375],
                    "sensor_centres": [0.0875, 0.1625], "length": 0.025}}

#: the two starts of `jbeam design --config best.toml` on the 0.30 m beam (screen c)
STARTS = {
    "zero": {"quadratic": 0.35772648627735304, "feasible": True,
             "peak_voltage_V": 199.98, "lbfgs_loss": 0.3595, "lbfgs_peak_u": 193.98,
             "polish": "SLSQP: Optimization terminated successfully", "polished": True,
             "polished_quadratic": 0.3578, "polish_rounds": 3,
             "polish_slsqp_iterations": 17, "polish_max_rows": 331},
    "lmi": {"quadratic": 1032.0, "feasible": False, "peak_voltage_V": 22254.55,
            "lbfgs_loss": 1000.0039946240654, "lbfgs_peak_u": 22254.55,
            "polish": "no feasible point found", "polished": False, "polish_rounds": 4,
            "polish_slsqp_iterations": 227, "polish_max_rows": 137813},
}


def _loop(states, quadratic, bound, open_loop, rho):
    return {"states": states, "rho": rho, "quadratic": quadratic, "quadratic_bound": bound,
            "open_loop": open_loop, "peak_voltage": [199.98, 199.98],
            "worst_phase": 2.8e-4, "status": "verified"}


def _results(starts=STARTS):
    """The results dict of screen c (`jbeam design --config best.toml`), its numbers."""
    terms = {"barrier": 5.378242928134726e-05, "effort": 0.039117000520979474,
             "overlap": 7.703719777548943e-31, "quadratic": 0.3577264862744646,
             "rho": 0.9763656834648222, "tip": 0.3186094857534851,
             "voltage": 2.047647404198819}
    loss = terms["quadratic"] + terms["barrier"] + terms["overlap"]
    cert = {"certified": True, "reasons": [], "gain": "optimal (from zero)",
            "loss": loss, "terms": terms, "surrogate_loss": 4.19e8,
            "quadratic_bound": 0.3577268420893939, "quadratic_exact": 0.35772648627735304,
            "rho_reduced": 0.9760533277444898, "rho_full_order": 0.9866967636680269,
            "peak_voltage_V": [199.98, 199.98], "peak_voltage_full_order_V": [199.98, 199.98],
            "voltage_limit_V": 200.0, "impulse_Ns": 1e-4, "timing": "any",
            "tap_duration_s": 5e-4, "phases": 256,
            "reduced": _loop(6, 0.35772648627735304, 0.3577268420893939, 0.99993, 0.97605),
            "full_order": _loop(72, 0.5753239127279834, 42.511747105117955, 0.99993,
                                0.98670),
            "family": None, "gain_starts": starts}
    case = lambda peak, settle, energy: {"peak_m": peak, "peak_time_s": 0.0068,
                                         "peak_after_2tau_m": peak, "settle_s": settle,
                                         "energy_m2s": energy}
    return {"freqs_hz": [31.28, 193.17, 522.95], "tau": 0.00378, "N": 6, "nu": 3,
            "lmi_status": "optimal", "lmi_solver": "CLARABEL", "lmi_seconds": 0.067,
            "norm_K": 1985.5, "tip_energy_cut": 0.666, "rho_K": 0.9760533277444898,
            "rho_G": 0.9636, "peak_u_K": [178.06, 178.06], "horizon_s": 2.63,
            "n_states_full_order": 72, "notes": [], "r0": 1e-4, "impulse_Ns": 1e-4,
            "voltage_limit_V": 200.0, "certified": True, "reasons": [],
            "certification": cert,
            "tip": {"open": case(2.14e-5, 1.99, 5.32e-11), "G": case(2.06e-5, 0.394, 1.1e-11),
                    "K": case(2.09e-5, 0.607, 1.77e-11)}}


# --- the gain solver's starts in words, and a failed start said so ------------------------


def test_gain_starts_print_as_words_not_a_dict():
    """The design screen prints the gain solver's starts in words, no raw keys or dicts:
    the LMI start's capped loss is said to be the cap, not a cost of 1000 - against the
    recorded screen-c starts (STARTS)."""
    text = "\n".join(design_summary(_results()))
    for raw in ("lbfgs_loss", "lbfgs_peak_u", "polish_max_rows", "polished_quadratic",
                "peak_voltage_V", "{", "family"):
        assert raw not in text, raw
    assert "gain starts      K = 0: " in text
    # the capped L-BFGS loss is said to be the cap, not printed as a loss of 1000
    lmi = gain_start_words("lmi", STARTS["lmi"])
    assert lmi.startswith("the LMI gain: ")
    assert "loss 1000" not in lmi and "cap 1000, not a cost" in lmi
    assert "22.3 kV" in lmi and "not feasible" in lmi
    zero = gain_start_words("zero", STARTS["zero"])
    assert "reached loss 0.3595 at peak 194 V" in zero
    assert "feasible: quadratic cost 0.3577, worst-phase peak 200 V" in zero


def test_a_failed_start_is_said_on_the_design_screen_and_in_optimize_closing_lines():
    """A start that found no gain within the limit is one note on the design screen and in
    optimize's closing lines, and none when every start is feasible - against STARTS."""
    said = failed_starts(STARTS, 200.0)
    assert said == ["the start from the LMI gain found no gain within the voltage limit "
                    "(200 V): 22.3 kV after its L-BFGS"]
    assert failed_starts({"zero": STARTS["zero"]}, 200.0) == []
    text = " ".join(design_summary(_results()))
    assert "note: the start from the LMI gain found no gain within the voltage limit" in text
    assert "the gain is the one from K = 0" in text
    # every start feasible: no such note
    ok = {"zero": STARTS["zero"], "lmi": {**STARTS["zero"], "quadratic": 0.36}}
    assert "found no gain" not in " ".join(design_summary(_results(ok)))

    res = _results()
    best = {"layout": {"actuators": [1, 2], "sensors": [3, 8]},
            "certificate": res["certification"], "gain": "optimal (from given)",
            "tau_s": 0.00378, "N": 6, "search_loss": 0.3554}
    summary = {"best": best, "provenance": ["the base design -> gradient (tau, N)"],
               "seconds": 630.0, "weights": {}, "exhaustive": None}
    lines = closing_lines(summary)
    starts = next(ln for ln in lines if "gain solver's starts" in ln)
    assert "K = 0: quadratic 0.3577, feasible" in starts
    assert "the LMI gain: no gain within the voltage limit (22.3 kV after its L-BFGS)" \
        in starts
    assert any(ln.startswith("  note: the start from the LMI gain found no gain") for ln in lines)



def test_a_failed_start_is_blamed_on_what_failed_not_always_the_limit():
    """An unstable start (the polish's "not run" status; rho >= 1 on the design or the
    full-order model) is said to be unstable, not "no gain within the voltage limit"; a
    start within the limit on both models but still not feasible is not blamed on it; a
    start with no L-BFGS peak recorded gives its end peak, said to be after the polish."""
    from jbeam.io.optimize_report import _start_brief

    not_run = {"feasible": False, "lbfgs_peak_u": 5.1e4, "peak_voltage_V": 3.2e9,
               "polish": "not run: the start is unstable on the design model "
                         "(rho = 1.0213)", "polished": False}
    full = {"feasible": False, "rho": 0.981, "rho_full_order": 1.0021,
            "peak_voltage_V": 199.9, "lbfgs_peak_u": 205.0, "quadratic": 0.41,
            "polish": "SLSQP: Optimization terminated successfully", "polished": True}
    reduced = {**full, "rho": 1.0004, "rho_full_order": None, "peak_voltage_V": 4.0e5}
    said = failed_starts({"lmi": not_run, "zero": full, "given": reduced}, 200.0)
    assert said == [
        "the start from the LMI gain ended unstable on the design model (rho 1.0213), so "
        "it was not polished",
        "the start from K = 0 ended unstable on the full-order model (rho 1.0021)",
        "the start from the optimizer's gain ended unstable on the design model (rho 1.0004)"]
    assert not any("voltage limit" in t for t in said)
    row = gain_start_words("zero", full)
    assert row.endswith("not feasible: unstable, rho 1.0021 on the full-order model")
    # within the limit on both models, not feasible for another reason
    odd = {"feasible": False, "rho": 0.99, "peak_voltage_V": 150.0,
           "peak_voltage_full_order_V": 190.0, "polish": "no feasible point found"}
    assert failed_starts({"zero": odd}, 200.0)[0].startswith(
        "the start from K = 0 found no feasible gain")
    # the optimize closing line's brief: unstable said so; the peak's source named
    assert _start_brief("lmi", not_run, 200.0) == (
        "the LMI gain: ended unstable on the design model (rho 1.0213), so it was not "
        "polished")
    over = {"feasible": False, "rho": 0.99, "peak_voltage_V": 2.2e4}
    assert _start_brief("lmi", over, 200.0) == (
        "the LMI gain: no gain within the voltage limit (worst-phase peak 22 kV after the "
        "polish)")
    assert _start_brief("lmi", {**over, "lbfgs_peak_u": 2.23e4}, 200.0) == (
        "the LMI gain: no gain within the voltage limit (22.3 kV after its L-BFGS)")

# --- the certificate's numbers ----------------------------------------------------------


def test_a_vacuous_lyapunov_bound_is_said_to_be_one():
    # 2.7e4 on a cost of 0.41 (screen a), 42.5 on 0.575 (screen c): > 10 x the value
    """bound_words calls a bound more than 10x the value, or above the open loop's cost,
    "not informative", prints a tight one as is and a missing one as "no certificate" -
    against the recorded screens' numbers - and the design screen's quadratic row
    uses those words."""
    assert bound_words(0.4075, 2.714e4, 1.0) == " (bound 2.7e+04: not informative)"
    assert bound_words(0.5753, 42.51, 0.9999) == " (bound 43: not informative)"
    # above the open loop's cost, even within 10 x: it certifies nothing the open loop
    # does not
    assert "not informative" in bound_words(0.5, 1.2, 1.0)
    assert bound_words(0.4023, 0.40231, 1.0) == " (bound 0.4023)"
    assert bound_words(0.4, None, 1.0) == " (no certificate)"
    text = "\n".join(design_summary(_results()))
    row = next(ln for ln in text.splitlines() if ln.lstrip().startswith("quadratic, phase-avg"))
    assert "0.3577 (bound 0.3577)" in row and "0.5753 (bound 43: not informative)" in row


def test_the_loss_and_the_certificate_cost_are_named_apart():
    """0.3578 (the loss) beside 0.3577 (the certificate's cost) on one screen: two
    quantities - the loss adds the barrier (5.4e-5) to the certificate's exact quadratic
    cost - so the loss line says it (a sum that adds up) and the table calls its row
    "quadratic"."""
    res = _results()
    c = res["certification"]
    t = c["terms"]
    lines = design_summary(res)
    text = " ".join(ln.strip() for ln in lines)
    loss = f"{c['quadratic_exact'] + t['barrier'] + t['overlap']:.4g}"
    quad = f"{c['quadratic_exact']:.4g}"
    assert (loss, quad) == ("0.3578", "0.3577")
    # the sum on the line adds up: the certificate's exact quadratic (the tap followed
    # through the loop) plus the barrier; the gradient path's model of it said apart
    assert t["overlap"] < 1e-20                # touching patches: round-off, not said
    assert (f"loss {loss} (= quadratic {quad} + barrier 5.38e-05; the "
            f"gradient path's model of the quadratic {t['quadratic']:.4g} = tip 0.319 + "
            "effort 0.0391") in " ".join(text.split())
    assert "cost, phase-avg" not in text and "quadratic, phase-avg 0.3577" in text


def test_the_glossary_names_terms_rho_apart_from_rho_reduced():
    """The glossary says terms.rho is not a spectral radius but the loss's smooth upper
    bound on it (>= rho_reduced), and rho_reduced is one; the claim is checked on the
    loss's own smooth_spectral_radius against numpy's eigenvalues of stable matrices
    written here (random, rotation and a Jordan block, where the Frobenius norm is
    loosest): at or above the spectral radius, and within 1 % of it."""
    import jax.numpy as jnp

    from jbeam.design import objective
    from jbeam.design.certify import SUMMARY_GLOSSARY

    assert "not a spectral radius" in SUMMARY_GLOSSARY["terms.rho"]
    assert ">= rho_reduced" in SUMMARY_GLOSSARY["terms.rho"]
    assert "spectral radius" in SUMMARY_GLOSSARY["rho_reduced"]
    rng = np.random.default_rng(4)
    X = rng.standard_normal((6, 6))
    c, s = math.cos(0.3), math.sin(0.3)
    for M in (0.97 * X / np.abs(np.linalg.eigvals(X)).max(),
              0.9 * np.array([[c, -s], [s, c]]), np.array([[0.97, 1.0], [0.0, 0.97]])):
        rho = np.abs(np.linalg.eigvals(M)).max()
        bound = float(objective.smooth_spectral_radius(jnp.asarray(M)))
        assert rho * (1 - 1e-12) <= bound <= 1.01 * rho, (rho, bound)



def test_the_loss_cap_is_one_constant():
    """The loss's value where its stability bound reaches 1 is named once (objective) and
    the screens and the glossary say that number."""
    from jbeam.design import objective
    from jbeam.design.certify import SUMMARY_GLOSSARY
    from jbeam.io import summary

    assert summary.LOSS_CAP is objective.LOSS_CAP
    assert f"lbfgs_loss = {objective.LOSS_CAP:g} is the loss's cap" in \
        SUMMARY_GLOSSARY["gain_starts"]
    words = gain_start_words("lmi", {"lbfgs_loss": objective.LOSS_CAP + 0.004})
    assert f"its cap {objective.LOSS_CAP:g}, not a cost" in words
    assert "reached loss" in gain_start_words("lmi", {"lbfgs_loss": 0.999 * objective.LOSS_CAP})


def test_the_glossary_is_a_copy_and_written_once_per_optimize_json():
    """summary() hands out a copy of the glossary (the module's is read-only), none with
    ``glossary=False``; optimize.json carries it once, at its top level, not in every
    candidate's and brute-force layout's row."""
    from jbeam.design.certify import SUMMARY_GLOSSARY, CertifiedDesign
    from jbeam.io.optimize_report import glossary_once

    cd = CertifiedDesign(config=None, design=None, K=None, gain="lmi", certificate=None,
                         surrogate_loss=None, lmi_loss=None, error="design failed: x",
                         seconds=0.0)
    a, b = cd.summary(), cd.summary()
    assert a["glossary"] == dict(SUMMARY_GLOSSARY) and a["glossary"] is not b["glossary"]
    a["glossary"]["loss"] = "edited"
    assert SUMMARY_GLOSSARY["loss"] != "edited" and cd.summary()["glossary"]["loss"] != "edited"
    try:
        SUMMARY_GLOSSARY["loss"] = "edited"
    except TypeError:
        pass
    assert SUMMARY_GLOSSARY["loss"] != "edited"
    assert "glossary" not in cd.summary(glossary=False)
    summary = {"best": {"certificate": cd.summary()},
               "candidates": [cd.summary(), cd.summary()],
               "exhaustive": {"certified_top": [dict(cd.summary(), actuators=[1])]}}
    out = glossary_once(summary)
    text = json.dumps(out)
    assert text.count('"glossary"') == 1 and out["glossary"] == dict(SUMMARY_GLOSSARY)

# --- best.toml --------------------------------------------------------------------------


def test_best_toml_an_unmoved_patch_is_the_input_float_and_not_optimized():
    """The optimizer's layout_config writes the cell mid-points; a patch left in its cell
    is written as the input's float (0.0125, not 0.012499999999999999) and labelled as the
    input's, a moved one "(optimized)"; the layout grid reads "(derived)" as in
    `jbeam config --show`; the rounded comments are in mm only."""
    from jbeam.design.problem import DesignProblem

    base = config_from_dict(LONG)
    given = {(s, k) for s, t in LONG.items() for k in t}
    problem = DesignProblem.from_config(base, n_max=6)
    cfg = problem.layout_config(problem.params(), [1, 2], [3, 8], N=6)
    assert np.asarray(cfg.patches.actuator_centres).tolist() == [0.0125, 0.0375]
    assert np.asarray(cfg.patches.sensor_centres).tolist() == [0.0625, 0.1875]
    # every cell's mid-point to 1e-12 of an element
    l = 0.30 / 12
    for c, k in zip(np.asarray(cfg.patches.sensor_centres), (3, 8), strict=True):
        assert abs(c - (k - 0.5) * l) <= 1e-12 * l
    text = best_toml(cfg, given, base)
    labels = config_labels(text)
    assert labels[("patches", "actuator_centres")] == "from the input config"
    assert labels[("patches", "sensor_centres")] == "optimized"
    assert labels[("patches", "sensors")] == "optimized"
    assert labels[("patches", "actuators")] == "derived"
    assert labels[("patches", "layout_elements")] == "derived"
    shown = config_labels(show_config(base, given))
    assert shown[("patches", "layout_elements")] == "derived"
    # one set of derived keys for config --show and best.toml
    from jbeam.config import show as config_show
    from jbeam.io import optimize_report

    assert optimize_report.DERIVED_KEYS is config_show.DERIVED_KEYS
    assert not hasattr(optimize_report, "_DERIVED_KEYS") and not hasattr(config_show,
                                                                         "_DERIVED")
    assert "actuator_centres = [0.0125, 0.0375]" in text
    # no "(= ... m)" next to "(= ... mm)": one unit per file
    assert " m) " not in text.replace(" mm) ", "")


# --- figures ----------------------------------------------------------------------------


def test_history_figure_numbers_steps_as_the_screen_and_fits_its_caption():
    """The history figure's x ticks are the steps 1..4 as the screen numbers them (no half
    steps) and its caption and y label lie inside the figure - matplotlib's own layout."""
    h = np.array([[0.40526, 0.431, 0.412, 0.40268], [8.8, 8.8, 8.79, 8.79]])
    fig = history_figure(h, 0, certified_loss=0.3578)
    try:
        fig.canvas.draw()
        ax = fig.axes[0]
        lo, hi = ax.get_xlim()
        ticks = [t for t in ax.get_xticks() if lo <= t <= hi]
        assert ticks == [1, 2, 3, 4]          # steps 1/4 .. 4/4, no half steps
        xs = ax.get_lines()[0].get_xdata()
        assert list(xs) == [1, 2, 3, 4]
        box = fig.bbox
        for text in fig.texts:                # the caption, wrapped inside the figure
            ext = text.get_window_extent()
            assert ext.x0 >= box.x0 and ext.x1 <= box.x1, text.get_text()[:40]
            assert ext.y0 >= box.y0
        assert ax.yaxis.label.get_window_extent().y1 <= box.y1
    finally:
        import matplotlib.pyplot as plt

        plt.close(fig)


def test_response_span_follows_the_closed_loop_decay():
    """A tip e^(-t/T) sin(w t): its envelope is below 2 % of the peak after T ln 50; the
    span ends there (to one period), times the 1.2 margin, capped."""
    T, w = 0.12, 2 * np.pi * 31.3
    t = np.arange(0, 3.0, 1e-4)
    v = np.exp(-t / T) * np.sin(w * t)
    peak = np.abs(v).max()
    # the last time |v| exceeds 2 % of its own peak lies within one period before the
    # envelope's crossing e^(-t/T) = 0.02 peak
    crossing = -T * math.log(0.02 * peak)
    span = decay_horizon(t, [v], level=0.02)
    assert crossing - 2 * np.pi / w <= span / 1.2 <= crossing + 1e-3
    assert span > 0.3                          # longer than the old fixed 300 ms here
    assert decay_horizon(t, [v], level=0.02, cap=0.2) == 0.2
    assert decay_horizon(t, [v * 0]) == 0.0


def test_response_title_says_when_the_span_was_capped():
    """The span cut at the 5 s cap or at the end of the simulation, not by the 2 % decay,
    is said so in optimize_response.png's title (it read "until the certified loop's tip
    stays within 2 %" regardless); the longest title fits the figure's width."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from jbeam.io.optimize_report import RESPONSE_SPAN_MAX, response_title
    from jbeam.io.plots import decay_span

    T, w = 0.12, 2 * np.pi * 31.3
    t = np.arange(0, 3.0, 1e-4)
    v = np.exp(-t / T) * np.sin(w * t)
    span, cut = decay_span(t, [v], level=0.02)
    assert cut is None and span == decay_horizon(t, [v], level=0.02)
    assert decay_span(t, [v], level=0.02, cap=0.2) == (0.2, "cap")
    slow = np.exp(-t / 10.0) * np.sin(w * t)          # still at 74 % at the end
    assert decay_span(t, [slow], level=0.02) == (t[-1], "horizon")
    assert decay_span(t, [slow], level=0.02, cap=1.0) == (1.0, "cap")
    assert "capped" not in response_title(1e-4, span, cut)
    assert f"shown for 5 s (capped at {RESPONSE_SPAN_MAX:g} s): " in response_title(
        1e-4, 5.0, "cap")
    title = response_title(1e-4, 3.0, "horizon")
    assert "shown for 3 s (capped at the end of the simulation): until" in title
    fig = plt.figure(figsize=(9, 4))           # plot_time_response's width and font size
    try:
        text = fig.suptitle(title, fontsize=10)
        fig.canvas.draw()
        ext, box = text.get_window_extent(), fig.bbox
        assert ext.x0 >= box.x0 and ext.x1 <= box.x1
    finally:
        plt.close(fig)


# --- what the starts were -----------------------------------------------------------------


def test_the_starts_are_said_as_base_design_plus_random_ones():
    """optimize's random starts are the base design and n - 1 seeded random ones
    (_random_starts): the screen says so, not "the starts are random"."""
    from jbeam.search.optimize import _starts_words

    assert _starts_words(2) == "the base design + 1 random start"
    assert _starts_words(4) == "the base design + 3 random starts"
    assert _starts_words(1) == "the base design only"


def test_a_gave_up_start_without_a_feasible_gain_gives_the_gist():
    """A start whose polish gave up is said in one sentence: the peak after its L-BFGS and
    the gist of why it gave up, not the whole reason - against the text expected."""
    said = failed_starts({"lmi": {
        "feasible": False, "lbfgs_peak_u": 3420.0, "peak_voltage_V": 3420.0, "rho": 0.99,
        "polish": "gave up in round 1: after its L-BFGS the start's held voltages were "
                  "17.1 x the limit on the design model, and scaled down to the limit 6 "
                  "of them sit near it (more than 5, the cap for a start this far over "
                  "the limit)", "polished": False, "polish_gave_up": True}}, 200.0)
    assert said == ["the start from the LMI gain found no gain within the voltage limit "
                    "(200 V): 3.42 kV after its L-BFGS; its polish gave up in round 1 (the "
                    "cap for a start this far over the limit)"]


# --- a warm compilation cache is not a screen of native log lines ------------------------


def test_a_warm_cache_run_prints_no_native_log_lines(tmp_path):
    """jaxlib 0.9's C++ logs "Assume version compatibility. PjRt-IFRT does not track XLA
    executable versions." for every executable it reads from the persistent cache: a
    second `jbeam modes` printed 146 such lines on stderr (and `jbeam design` hundreds).
    Reference: the stderr of two real runs on one fresh cache folder."""
    import os
    import subprocess
    import sys

    env = {k: v for k, v in os.environ.items()
           if k not in ("JAX_COMPILATION_CACHE_DIR", "TF_CPP_MIN_LOG_LEVEL", "JBEAM_NO_CACHE")}
    env["JBEAM_CACHE_DIR"] = str(tmp_path / "cache")
    runs = [subprocess.run([sys.executable, "-m", "jbeam", "modes"], env=env,
                           capture_output=True, text=True, timeout=300) for _ in range(2)]
    assert [r.returncode for r in runs] == [0, 0], runs[-1].stderr[-2000:]
    assert any((tmp_path / "cache").iterdir())          # the second run read a warm cache
    assert runs[0].stdout == runs[1].stdout
    for r in runs:
        assert "pjrt_executable" not in r.stderr and "PjRt-IFRT" not in r.stderr, \
            r.stderr[:500]


# --- the README's command table names every command and option ---------------------------


def test_the_readme_command_table_names_every_command_and_its_options():
    """A new user reads the Commands table first: `jbeam config` was missing from it, and
    `optimize --screen`, `sweep --distributed/--distributed-timeout` too.
    Reference: the argparse parser itself (every sub-command and option string)."""
    import argparse
    import re
    from pathlib import Path

    from jbeam.cli import _build_parser

    text = (Path(__file__).resolve().parents[1] / "README.md").read_text()
    table = text[text.index("## Commands"):text.index("## The data flow")]
    rows = {m.group(1): m.group(0) for m in
            re.finditer(r"^\| `jbeam (\w+)[^`]*` \|", table, flags=re.M)}
    sub = next(a for a in _build_parser()._actions
               if isinstance(a, argparse._SubParsersAction))
    assert sorted(rows) == sorted(sub.choices)
    for name, parser in sub.choices.items():
        options = {o for a in parser._actions for o in a.option_strings
                   if o.startswith("--") and o not in ("--help", "--debug", "--no-cache")}
        missing = sorted(o for o in options if not re.search(re.escape(o) + r"\b", rows[name]))
        assert not missing, f"README Commands row of jbeam {name} lacks {missing}"


def test_the_peak_note_does_not_rank_by_a_late_peak_that_is_the_same():
    """`jbeam design` on the paper's beam and on a 10-element 0.2 m beam: the t >= tau
    column read 11.6 um (11.8 um) for open loop, G and K alike - the tip at the sample
    t = tau, before K acts - while the note said "the t >= tau peak, the energy and the
    settling rank the cases". The column now starts at 2 tau (test_simulate checks the
    three differ on a real design); where it still agrees the note must not rank by it.
    Reference: the recorded numbers of those screens."""
    res = _results()
    same = {"peak_m": 1.2417503904151558e-05, "peak_time_s": 0.0033,
            "peak_after_2tau_m": 1.1803474572990916e-05}
    res["tau"], res["N"] = 0.004, 10
    res["tip"] = {c: {**same, "settle_s": s, "energy_m2s": e} for c, s, e in (
        ("open", 0.477, 4.764e-12), ("G", 0.1913, 2.196e-12), ("K", 0.1845, 2.147e-12))}
    text = " ".join(" ".join(design_summary(res)).split())
    assert "the peak tip comes at t = 3.3 ms" in text
    assert "the t >= 2 tau peak, the energy" not in text
    assert "the energy and the settling rank the cases" in text
    res["tip"]["K"]["peak_after_2tau_m"] = 0.9e-05             # K acts after tau: it ranks
    text = " ".join(" ".join(design_summary(res)).split())
    assert "the t >= 2 tau peak, the energy and the settling rank the cases" in text


# --- bad input: an undamped beam ---------------------------------------------------------


def test_an_undamped_beam_is_a_user_error_not_an_internal_one(tmp_path, capsys):
    """`[damping] alpha = 0, beta = 0` (each allowed alone, ">= 0") made `jbeam design`
    end in "internal error (LinAlgError: Eigenvalues did not converge); this is a bug in
    jbeam", exit 70, after 50 s: the open-loop tip energy, the cost's scale, is infinite.
    Reference: the definition of the cost (SPEC §16: J_ref = x0' W_o x0, W_o the open
    loop's tip-energy Gramian, finite only for a damped beam)."""
    from jbeam.cli import main

    path = tmp_path / "undamped.toml"
    path.write_text("[damping]\nalpha = 0.0\nbeta = 0.0\n")
    for command in ("design", "sweep"):
        assert main([command, "--config", str(path)]) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and "[damping].alpha=0" in err[0] and "beta" in err[0], err
        assert "internal error" not in err[0]


def test_an_undamped_beam_is_refused_by_the_python_api_too():
    """`certify` and `DesignProblem` from Python on an undamped beam ended in a LinAlgError
    deep in the cost's Gramian (only the CLI refused it); with weights given, certify would
    have gone on to an infinite J_ref. Each now raises the CLI's one-line ConfigError."""
    import pytest

    from jbeam.config import paper_config
    from jbeam.design.certify import certify
    from jbeam.design.objective import LossWeights
    from jbeam.design.problem import DesignProblem
    from jbeam.errors import ConfigError

    undamped = dataclasses.replace(paper_config(), rayleigh_alpha=0.0, rayleigh_beta=0.0)
    for call in (lambda: certify(undamped), lambda: certify(undamped, LossWeights()),
                 lambda: DesignProblem.from_config(undamped)):
        with pytest.raises(ConfigError, match=r"\[damping\]\.alpha=0 and \[damping\]\.beta=0"):
            call()
    damped = dataclasses.replace(undamped, rayleigh_beta=1e-4)      # either one is enough
    assert DesignProblem.from_config(damped).weights.tip_reference > 0


def test_a_certified_gain_that_barely_acts_is_said_to():
    """Reference: the certificate's own cost and open loop. A certified design whose cost
    is within 1 % of the open loop's (a new user's 0.5 V limit: 99.999 %) gets a line
    saying the gain barely acts and what to change; screen c's design (a third of the
    open loop's cost) does not."""
    import copy

    res = _results()
    res["certified"], res["reasons"] = True, []
    text = "\n".join(design_summary(res))
    assert "barely acts" not in text
    weak = copy.deepcopy(res)
    red = weak["certification"]["reduced"]
    red["quadratic"] = 0.99999 * red["open_loop"]
    weak["voltage_limit_V"] = 0.5
    text = "\n".join(design_summary(weak))
    assert "but the gain barely acts: its cost is 100.00 % of the open loop's (the limit " \
           "0.5 V leaves it" in " ".join(text.split())
