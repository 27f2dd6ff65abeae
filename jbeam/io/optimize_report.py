"""``jbeam optimize``: the run, the brute-force comparison, and what lands on disk.

Writes ``optimize.json`` (the certified controller in the ``controller.json`` format,
every certified candidate, the histories, the LQR bound and the exhaustive check),
``best.toml`` (``jbeam design --config best.toml`` rebuilds the same design) and three
figures (history, layouts, the final design's response).

What the answer was designed for is in both: ``optimize.json["best"]["designed_for"]`` is
:func:`jbeam.io.controller.design_description` of the certified design (sensor chain,
disturbance, design model, voltage limit; from :func:`~jbeam.io.controller.controller_dict`),
and ``best.toml`` writes every key of its configuration, ``[electronics]`` and
``[disturbance]`` included (uncommented), so it rebuilds that chain and that tap.
"""

from __future__ import annotations

import dataclasses
import re
import sys
import time
from pathlib import Path

import numpy as np

from jbeam.config import Config, config_to_dict, element_centres, show_config
from jbeam.config.show import DERIVED_KEYS, POISSON, poisson_is_derived
from jbeam.control.simulate import Trajectory
from jbeam.design.certify import GAIN_START_WORDS, SUMMARY_GLOSSARY
from jbeam.design.evaluate import closed_loop_results, default_periods
from jbeam.design.references import lqr_bound, voltage_limited_lqr_bound
from jbeam.io.controller import controller_dict, dumps
from jbeam.io.plots import decay_span, plot_history, plot_layout, plot_time_response
from jbeam.io.summary import failed_starts, format_voltage, start_failure
from jbeam.search.optimize import (
    BRUTE_BEST_STAGE,
    BRUTE_FORCE_FILE,
    CERTIFIED_FILE,
    OptimizeSettings,
    optimize,
    snap_layout,
)

__all__ = ["run_optimize", "best_toml", "certify_brute_force", "closing_lines",
           "glossary_once", "winner_candidate", "OPTIMIZED_KEYS", "OPTIMIZE_KEYS_GLOSSARY"]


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


#: what optimize.json's keys a reader could misread are (its "about_keys"; the
#: certificate's own are in "glossary")
OPTIMIZE_KEYS_GLOSSARY = {
    "winner": "the index of the search's start (0-based, of settings.starts) the best "
              "certified design came from - not an index into candidates",
    "winner_candidate": "the index into candidates of the best certified design (the one "
                        "in best); null when none certified",
    "candidates": "every candidate that went through certification (certified or not), "
                  "lowest loss first (0-based); "
                  "certified.jsonl and the progress lines number them 1, 2, ... in the "
                  "order they were certified instead - match them by their centres, tau "
                  "and N",
    "best.start": "the same start index as winner",
}


def winner_candidate(res) -> int | None:
    """The index into ``res.candidates`` of ``res.best`` (None when none certified)."""
    if res.best is None:
        return None
    return next((k for k, c in enumerate(res.candidates) if c is res.best), None)


def run_optimize(base: Config, out: Path, *, settings: OptimizeSettings | None = None,
                 resume: bool = False, exhaustive: bool = True, progress: bool = True,
                 given=frozenset(), executor=None) -> dict:
    """Run :func:`jbeam.search.optimize.optimize` and write its outputs to ``out``; returns the
    summary written to ``optimize.json``, plus ``"files"``: the paths written (each
    exists). ``given``: the ``(section, key)`` pairs the input file set (the provenance
    labels of ``best.toml``); ``executor``: where the brute force and the screen run."""
    settings = settings or OptimizeSettings()

    t0, started = time.perf_counter(), time.time()
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    res = optimize(base, settings=settings, out=out, resume=resume, progress=progress,
                   executor=executor)
    search = dict(zip(map(id, res.candidates), res.search_losses))
    summary = {
        "best": None if res.best is None else {**_best_dict(res.best, res),
                                               "search_loss": search.get(id(res.best))},
        "candidates": [dict(c.summary(glossary=False), search_loss=search.get(id(c)),
                            tau_s=float(c.config.control.tau),
                            N=int(c.config.control.N),
                            actuator_centres_m=np.atleast_1d(
                                np.asarray(c.config.patches.actuator_centres)).tolist(),
                            sensor_centres_m=np.atleast_1d(
                                np.asarray(c.config.patches.sensor_centres)).tolist())
                       for c in res.candidates],
        "history": res.history.tolist(), "N_history": res.N_history.tolist(),
        "winner": res.winner, "winner_candidate": winner_candidate(res),
        "about_keys": dict(OPTIMIZE_KEYS_GLOSSARY),
        "nu": res.nu, "evaluations": res.evaluations,
        "stopped": res.stopped, "settings": dataclasses.asdict(res.settings),
        "weights": {k: (v if isinstance(v, (int, str)) else float(v))
                    for k, v in dataclasses.asdict(res.weights).items()},
        # what the losses are normalised by (1 = J_ref)
        "tip_reference_source": ("[control].tip_reference of the input config"
                                 if getattr(base.control, "tip_reference", None) is not None
                                 else "the open-loop tip energy of the input config's design"),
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
        certified = certify_brute_force(res.problem, bf["top"], settings.certify_top,
                                        progress=progress, done=_brute_best_certified(res))
        ok = [c for c in certified if c["certified"]]
        summary["exhaustive"] = {**bf, "certified_top": certified,
                                 "best_certified": (min(ok, key=lambda c: c["loss"])
                                                    if ok else None)}
    elif bf is not None:
        summary["exhaustive"] = bf
    summary["seconds"] = time.perf_counter() - t0
    glossary_once(summary)
    (out / "optimize.json").write_text(dumps(summary, indent=1))
    files = [out / "optimize.json"]
    if res.best is None:          # an earlier run's, which this one would seem to have written
        for stale in ("best.toml", "optimize_response.png"):
            (out / stale).unlink(missing_ok=True)
    if res.best is not None:
        best_cfg = dataclasses.replace(res.best.config, control=dataclasses.replace(
            res.best.config.control, tip_reference=float(res.weights.tip_reference)))
        (out / "best.toml").write_text(best_toml(best_cfg, given, base))
        files.append(out / "best.toml")
    files += _figures(base, res, summary, out, plot_layout, plot_time_response,
                      closed_loop_results)
    # what the search itself wrote in this run: its checkpoint and the brute force's
    # finished chunks (a file left from an earlier run and only read is not listed)
    files += [f for f in (out / "checkpoint.json", out / "checkpoint.npz",
                          out / BRUTE_FORCE_FILE, out / CERTIFIED_FILE)
              if f.is_file() and f.stat().st_mtime >= started]
    summary["files"] = [f for f in files if f.is_file()]     # not in optimize.json
    return summary


def _brute_best_certified(res) -> dict:
    """``{(actuators, sensors): CertifiedDesign}`` of the optimizer's candidate that is the
    brute force's best at the base tau and N from K = 0 (:func:`certify_brute_force`'s
    ``done``), keyed by its 1-based cells."""
    done = {}
    for cd, stage in zip(res.candidates, res.provenance, strict=True):
        if stage == BRUTE_BEST_STAGE:
            p, L = cd.config.patches, float(cd.config.beam.length)
            key = tuple(tuple(snap_layout(np.atleast_1d(c), res.problem.cells, L))
                        for c in (p.actuator_centres, p.sensor_centres))
            done[key] = cd
    return done


def certify_brute_force(problem, top: list, certify_top: int, *, progress: bool = True,
                        file=None, done=None) -> list[dict]:
    """Certify the brute force's best-ranked layouts ``top`` (rows with ``actuators`` and
    ``sensors``), best first, up to ``certify_top`` of them, until one certifies (that one
    is the bar the optimizer is compared with); returns one row per layout certified.

    Each is the base's configuration with the patches on those cells, at the base's tau
    and N, the gain solved from K = 0 only (``routes=("zero",)``) - not the design a search
    candidate on the same cells is (its own tau, N and gain start), so such a one is not
    reused. ``done``: ``{(actuators, sensors): CertifiedDesign}`` of layouts already
    certified exactly so (the optimizer's brute-force candidate,
    :data:`jbeam.search.optimize.BRUTE_BEST_STAGE`): their certificate is taken, not
    computed twice. With ``progress``, says so up front on ``file`` (default stderr) and
    prints each layout's result: certified and its cost, or the first reason it is not."""
    file = file if file is not None else sys.stderr
    rows = list(top)[:certify_top]

    def say(text):
        if progress:
            print(text, file=file, flush=True)

    say(f"certifying the brute force's best layouts, best-ranked first, until one "
        f"certifies (at most {len(rows)}; the input's tau and N, the gain from K = 0):")
    certified = []
    for k, row in enumerate(rows):
        act, sen = list(row["actuators"]), list(row["sensors"])
        cd = (done or {}).get((tuple(act), tuple(sen)))
        again = "" if cd is None else " (its certificate as a candidate above)"
        if cd is None:
            cd = problem.certify(problem.deployed(problem.layout(act, sen)),
                                 routes=("zero",))
        out = {"actuators": row["actuators"], "sensors": row["sensors"],
               **cd.summary(glossary=False)}
        certified.append(out)
        what = f"  layout {k + 1}/{len(rows)}: actuators {act} / sensors {sen}{again}: "
        if cd.certified:        # the best-ranked layout that certifies is the bar
            say(what + f"certified, cost {out['loss']:.4g}"
                + (f" (the {len(rows) - k - 1} ranked below it not tried)"
                   if k + 1 < len(rows) else ""))
            break
        reasons = list(out.get("reasons") or [])
        say(what + "not certified" + (f" ({reasons[0]})" if reasons else "")
            + ("; trying the next" if k + 1 < len(rows) else "; none of them certified"))
    return certified


def glossary_once(summary: dict) -> dict:
    """``summary`` (optimize.json) with the certificate glossary once, at its top level
    (``glossary``, a copy of :data:`jbeam.design.certify.SUMMARY_GLOSSARY`), not in the best
    design's certificate and each candidate's and brute-force layout's row."""

    best = summary.get("best") or {}
    rows = [best.get("certificate") or {}, *(summary.get("candidates") or []),
            *((summary.get("exhaustive") or {}).get("certified_top") or [])]
    for row in rows:
        row.pop("glossary", None)
    summary["glossary"] = dict(SUMMARY_GLOSSARY)
    return summary


def _loss_scale(summary: dict, cert: dict) -> str:
    """What the certified cost's 1 is, and this design's own open loop on that scale."""
    red = cert.get("reduced") or {}
    own = red.get("open_loop")
    src = summary.get("tip_reference_source", "the input config's open-loop tip energy")
    J = (summary.get("weights") or {}).get("tip_reference")
    text = f"1 = {src}" + (f", J_ref = {J:.4g} m^2 s" if J is not None else "")
    if own is not None:
        text += f"; this design's own open loop = {own:.4g} on that scale"
        if abs(own - 1.0) > 1e-9 and "tip_reference" not in src:
            text += " (its patches moved, and with them its open-loop tip energy)"
    return text


def _search_vs_certified(summary: dict, best: dict) -> str | None:
    """Why the search's loss of the winner differs from its certified cost (one line)."""
    sl = best.get("search_loss")
    c = best["certificate"]
    if sl is None or c.get("loss") is None:
        return None
    w = summary.get("weights") or {}
    margin, phases, periods = (w.get("voltage_margin"), w.get("phases"),
                               w.get("voltage_periods"))
    soft = ("the voltage limit as a penalty"
            + (f" above {100 * margin:.3g} % of it" if margin is not None else "")
            + (f" on {phases} arrival phases" if phases is not None else "")
            + (f" and the first {periods} periods" if periods is not None else ""))
    pen = (c.get("terms") or {}).get("voltage")
    return (f"  the search ranked this design at loss {sl:.4g}: the gain solver's gain with "
            f"{soft}, the penalty included; the certified cost {c['loss']:.4g} is of the "
            f"gain polished to the exact limit on {c.get('phases', '?')} arrival phases over "
            "the whole response (reduced and full-order models), the penalty left out"
            + (f" (at the certified gain it would be {pen:.3g})" if pen else "")
            + ("; the exact limit costs more than the penalty charged" if c["loss"] > sl
               else "; leaving the penalty out saves more than the exact limit costs"))


def _start_brief(name: str, start: dict, limit: float | None = None) -> str:
    """One start of the gain solver in a few words: its quadratic cost if feasible, else
    why not (:func:`jbeam.io.summary.start_failure`: unstable, or over the limit) and its
    peak - after its L-BFGS where recorded, else where the start ended (after the polish)."""
    who = GAIN_START_WORDS.get(name, name)
    if start.get("feasible"):
        return f"{who}: quadratic {start.get('quadratic', float('nan')):.4g}, feasible"
    why = start_failure(start, limit, say_limit=False).removeprefix("found ")
    if why.startswith("ended unstable"):
        return f"{who}: {why}"
    if start.get("lbfgs_peak_u") is not None:
        peak = f"{format_voltage(start['lbfgs_peak_u'])} after its L-BFGS"
    elif start.get("peak_voltage_V") is not None:
        peak = f"worst-phase peak {format_voltage(start['peak_voltage_V'])} after the polish"
    else:
        return f"{who}: {why}"
    return f"{who}: {why} ({peak})"


def closing_lines(summary: dict) -> list[str]:
    """The lines ``jbeam optimize`` ends with (stdout), from its ``summary``
    (:func:`run_optimize`): the certified design, its cost and what the cost's 1 is, why the
    search's loss differs, the brute-force comparison and the time."""
    lines = []
    add = lines.append
    best = summary["best"]
    if summary.get("stopped"):
        add(f"stopped early: {summary['stopped']}")
    if best:
        lay = best["layout"]
        where = (f"actuators {lay['actuators']}, sensors {lay['sensors']}" if "actuators" in lay
                 else f"actuators at {lay['actuator_centres_m']} m, sensors at "
                      f"{lay['sensor_centres_m']} m")
        c = best["certificate"]
        gain = str(best["gain"])          # certify's label, its start said in words
        for start, words in GAIN_START_WORDS.items():
            gain = gain.replace(f"(from {start})", f"(from {words})")
        add(f"best certified design: {where}, tau = {best['tau_s'] * 1e3:.3g} ms, "
            f"N = {best['N']}, K {gain}")
        fo = c.get("full_order") or {}
        add(f"  cost {c['loss']:.4g} (tap at any instant: phase-averaged; "
            f"{_loss_scale(summary, c)}), rho {c['rho_reduced']:.4f} (full order "
            f"{c['rho_full_order']:.4f}), worst-phase peak voltage "
            f"{max(c['peak_voltage_V']):.4g} V (full order "
            f"{max(c['peak_voltage_full_order_V']):.4g} V) <= {c['voltage_limit_V']:g} V "
            f"for a {c['impulse_Ns']:g} N s tip tap"
            + (f"; full-order cost {fo['quadratic']:.4g}" if fo else ""))
        why = _search_vs_certified(summary, best)
        if why:
            add(why)
        if summary.get("provenance"):
            add(f"  found by: {summary['provenance'][0]}")
        starts = c.get("gain_starts") or {}
        if starts:
            add("  gain solver's starts (the winner certified again from each; the "
                "quadratic cost, the cost less its barrier and overlap terms): "
                + "; ".join(_start_brief(n, st, c.get("voltage_limit_V"))
                            for n, st in starts.items()))
        for text in failed_starts(starts, c.get("voltage_limit_V")):
            add(f"  note: {text}")
    else:
        add("no candidate was certified (see optimize.json)")
    ex = summary.get("exhaustive")
    if ex and ex.get("kind") == "exhaustive":
        bc = ex.get("best_certified")
        ours = f"{best['certificate']['loss']:.4g}" if best else "none certified"
        add(f"brute force ({ex['layouts']} layouts at tau = {1e3 * ex['tau_s']:g} ms, "
            f"N = {ex['N']}, every gain optimized): best actuators "
            f"{ex['best']['actuators']} / sensors {ex['best']['sensors']}, search loss "
            f"{ex['best']['loss']:.4g} (the voltage limit as a penalty, before the "
            "exact-limit polish); best certified cost "
            + (f"{bc['loss']:.4g} (actuators {bc['actuators']}, sensors {bc['sensors']})"
               if bc else "none of the top ones" if "certified_top" in ex
               else "not checked")
            + f"; the optimizer's certified cost {ours}")
    elif ex:
        add(f"brute force: {ex.get('note', 'not run')}")
    add(f"done in {summary['seconds']:.0f} s")
    return lines


#: keys ``jbeam optimize`` searches: the patch centres and the cells they are, tau, N.
#: With the input design ``base`` to compare with, any key - searched or not - is
#: labelled "(optimized)" where jbeam optimize wrote a value that differs from the input
#: design's (the searched keys, the injection poles carried to the new layout, the
#: designed modes of its design space, the optimal-gain route with no LQ refinement, the
#: tip-energy reference of its loss) - and only then: a patch left in its cell keeps the
#: input's value (:meth:`jbeam.design.problem.DesignProblem.layout_config` writes it as
#: the input's float) and is not "optimized".
OPTIMIZED_KEYS = frozenset({
    ("patches", "actuator_centres"), ("patches", "sensor_centres"),
    ("patches", "actuators"), ("patches", "sensors"),
    ("control", "tau"), ("control", "N")})

#: keys jbeam optimize always writes itself (labelled "(optimized)", with the searched
#: keys, when no ``base`` is given to compare with)
_WRITTEN_KEYS = frozenset({
    ("control", "target_damping"), ("control", "frequency_ratio"), ("control", "gain"),
    ("control", "refine_steps"), ("control", "tip_reference"), ("control", "designed_modes")})


# keys computed from other keys where the input does not set them (the layout grid, which
# jbeam optimize never changes, and the cells of unmoved patches) are labelled "(derived)",
# as `jbeam config --show` labels them: jbeam.config.show.DERIVED_KEYS, one set for both

#: the provenance labels of ``best.toml`` (``derived`` as ``jbeam config --show`` says it)
OPTIMIZED, SET, FROM_INPUT, DEFAULT, DERIVED = ("optimized", "set by jbeam optimize",
                                                "from the input config", "default", "derived")

#: the header of best.toml: what its labels and its "(= ...)" comments mean
BEST_TOML_HEAD = (
    "# jbeam optimize's certified design: `jbeam design --config best.toml` rebuilds it.\n"
    "# (optimized) = a searched variable (patch centres and cells, tau, N) the search moved\n"
    "# from the input's value; (set by jbeam optimize) = not searched, but written by it to\n"
    "# build the certified design (the injection poles a start carried - the deployed gain\n"
    "# does not use them -, designed modes, gain route, refine_steps, tip_reference);\n"
    "# (from the input config) = as your --config file gave it;\n"
    "# (default) = jbeam's default; (derived) = computed from other keys, as\n"
    "# `jbeam config --show` says (layout_elements = [beam].length / [patches].length; the\n"
    "# cells of patch centres the input gave; shear_modulus from E and the poisson the\n"
    "# input gave, or poisson from E and its shear_modulus). Numbers are exact to the\n"
    "# last bit; one that is a\n"
    "# short decimal plus round-off gets \"(= ...)\", its rounded value (mm, ms).\n")



def best_toml(config: Config, given=frozenset(), base: Config | None = None) -> str:
    """``best.toml``: :func:`~jbeam.config.show_config` of the certified design, every
    key labelled "(optimized)" (a value that differs from the input design ``base``'s; with
    no ``base``, the searched keys :data:`OPTIMIZED_KEYS` and those optimize writes),
    "(from the input config)" (a key ``given`` - ``(section, key)`` pairs of the input
    file - set), "(derived)" (``layout_elements``, computed from the beam and patch
    lengths unless given; the cells of unmoved patches; a ``shear_modulus`` computed from
    the ``poisson`` the input set; a ``poisson`` computed from E and G, by
    :func:`~jbeam.config.show.poisson_is_derived`) or "(default)". Every float is
    written to the last bit (the file rebuilds the design bit for bit); one whose
    shortest form is a short decimal plus round-off (``0.08750000000000001``) gets its
    rounded value in the comment, in mm for lengths and ms for times (:data:`BEST_TOML_HEAD`)."""

    given = set(given)
    # poisson computed from E and G (the input gave shear_modulus): "(derived)", by the
    # rule `jbeam config --show` labels it with
    poisson_derived = poisson_is_derived(config, given)
    # a shear_modulus computed from the poisson the input gave: "(derived)", as
    # `jbeam config --show` labels it
    shear_derived = (("faces", "poisson") in given
                     and ("faces", "shear_modulus") not in given)
    now = config_to_dict(config)
    was = config_to_dict(base) if base is not None else None
    if was is not None:
        # a derived default (None: "1 per mode") compares as the values it stands for
        for cfg, d in ((config, now), (base, was)):
            d["control"]["frequency_ratio"] = np.asarray(cfg.frequency_ratio,
                                                         dtype=float).tolist()
    sources = {}
    for section, keys in now.items():
        for key, value in keys.items():
            k = (section, key)
            if k == ("patches", "layout_elements"):      # the grid is never moved
                changed = False
            elif was is None:
                changed = k in OPTIMIZED_KEYS or k in _WRITTEN_KEYS
            else:
                changed = was.get(section, {}).get(key, None) != value
            if changed:
                sources[k] = OPTIMIZED if k in OPTIMIZED_KEYS else SET
            elif k in given:
                sources[k] = FROM_INPUT
            elif k in DERIVED_KEYS:
                sources[k] = DERIVED
    for k in given:
        sources.setdefault(k, FROM_INPUT)
    if poisson_derived:
        sources[POISSON] = DERIVED
    if shear_derived:
        sources[("faces", "shear_modulus")] = DERIVED
    text = show_config(config, exact=True, sources=sources)
    return BEST_TOML_HEAD + "\n".join(_readable(line) for line in text.split("\n"))


_LINE = re.compile(r"^(?P<lead>(?:# )?(?P<key>\w+) = (?P<value>.*?)\s+# )"
                   r"(?P<unit>\[[^]]*\] )?(?P<rest>.*)$")


def _short(v: float) -> str | None:
    """The rounded form of a float whose repr is a short decimal plus round-off
    (``0.08750000000000001`` -> ``"0.0875"``), else None."""
    if not isinstance(v, float) or not np.isfinite(v) or v == 0:
        return None
    r = f"{v:.12g}"
    digits = r.split("e")[0].replace("-", "").replace(".", "").strip("0")
    return r if float(r) != v and len(digits) <= 8 else None


def _readable(line: str) -> str:
    """``line`` of best.toml with ``(= 87.5 mm)`` after the unit where a number is ugly."""
    import tomllib

    m = _LINE.match(line)
    if not m:
        return line
    try:
        value = tomllib.loads(f"x = {m['value']}")["x"]
    except (tomllib.TOMLDecodeError, ValueError):
        return line
    values = value if isinstance(value, list) else [value]
    if not values or not all(isinstance(v, (int, float)) and not isinstance(v, bool)
                             for v in values):
        return line
    if not any(_short(float(v)) for v in values if isinstance(v, float)):
        return line
    unit = (m["unit"] or "").strip()[1:-1]
    scale, shown = 1.0, unit
    if unit in ("m", "s"):                   # one unit per quantity in the file: mm, ms
        scale, shown = 1e3, "m" + unit
    parts = [f"{float(v) * scale:.10g}" for v in values]
    rounded = (f"[{', '.join(parts)}]" if isinstance(value, list) else parts[0])
    return (f"{m['lead']}{m['unit'] or ''}(= {rounded}{' ' + shown if shown else ''}) "
            f"{m['rest']}")


#: optimize_response.png runs until the certified loop's tip stays within this fraction
#: of its peak (x 1.2) ...
RESPONSE_LEVEL = 0.02
#: ... and at most this long [s]
RESPONSE_SPAN_MAX = 5.0


def response_title(r0: float, span: float, cut_by: str | None = None) -> str:
    """optimize_response.png's title: the tap and the span shown - until the certified
    loop's tip stays within :data:`RESPONSE_LEVEL` of its peak (x 1.2), or where
    :func:`jbeam.io.plots.decay_span` cut it short of that (``cut_by``: ``"cap"``, at
    :data:`RESPONSE_SPAN_MAX`; ``"horizon"``, at the end of the simulation)."""
    capped = {"cap": f" (capped at {RESPONSE_SPAN_MAX:g} s)",
              "horizon": " (capped at the end of the simulation)"}.get(cut_by, "")
    return (f"optimized design, an ideal {r0:g} N s tip impulse ([disturbance].impulse) on "
            "a sampling instant (not the certified tap)\nshown for "
            f"{span:.3g} s{capped}: until the certified loop's tip stays within "
            f"{100 * RESPONSE_LEVEL:g} % of its peak (x 1.2)")


def _figures(base, res, summary, out, plot_layout, plot_time_response, closed_loop_results):

    ex = summary.get("exhaustive")
    plot_history(res.history, res.winner, out / "optimize_history.png",
                 certified_loss=(None if summary["best"] is None
                                 else summary["best"]["certificate"]["loss"]),
                 # the brute force's best *certified* cost (its search loss is not one)
                 exhaustive_loss=(ex["best_certified"]["loss"]
                                  if ex and ex.get("best_certified") else None))
    written = [out / "optimize_history.png"]
    lp = float(base.patches.length)
    layouts = {"base": (np.atleast_1d(np.asarray(base.patches.actuator_centres)),
                        np.atleast_1d(np.asarray(base.patches.sensor_centres)))}
    if res.best is not None:
        layouts["optimized"] = (np.atleast_1d(np.asarray(res.best.config.patches.actuator_centres)),
                                np.atleast_1d(np.asarray(res.best.config.patches.sensor_centres)))
    if ex and ex.get("best"):
        layouts["exhaustive best"] = (element_centres(base.beam, ex["best"]["actuators"]),
                                      element_centres(base.beam, ex["best"]["sensors"]))
    plot_layout(float(base.beam.length), base.beam.n_elements, layouts,
                out / "optimize_layout.png", lp)
    written.append(out / "optimize_layout.png")
    if res.best is not None:

        d = res.best.proposed_design()
        # the horizon jbeam design simulates (the open loop's 2 % settling, x 1.3), then
        # the figure's span from the certified loop's own decay: until its tip stays
        # within RESPONSE_LEVEL of its peak (x 1.2), at most RESPONSE_SPAN_MAX
        _, trajs = closed_loop_results(d, r0=float(res.weights.r0),
                                       n_periods=default_periods(d.ss, d.tau))
        tK = np.asarray(trajs["K"].t)
        span, cut_by = decay_span(tK, [trajs["K"].w_tip], level=RESPONSE_LEVEL,
                                  cap=RESPONSE_SPAN_MAX)
        n = int(np.searchsorted(tK, span, side="right"))
        cut = lambda tr: Trajectory(*(np.asarray(a)[:n] for a in (tr.t, tr.x, tr.y, tr.u,
                                                                  tr.w_tip)))
        m = d.ss.B.shape[1]
        plot_time_response({"open loop": ("open", cut(trajs["open"])), "K (certified)":
                            ("K", cut(trajs["K"]))}, out / "optimize_response.png",
                           signals=[("w_tip", None)] + [("u", j) for j in range(m)],
                           t_split=min(0.03, span / 3),
                           voltage_limit=float(res.weights.voltage_limit),
                           title=response_title(float(res.weights.r0), span, cut_by))
        written.append(out / "optimize_response.png")
    return written
