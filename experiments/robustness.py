"""Robustness of the answer (issue 15, "Measured, in your closing note"; SPEC §16).

Every number is for the tap of jbeam's default design problem (``default_config()``: a
1e-4 N s tip tap, a 0.5 ms half sine landing at any instant of the output period, read
by charge amplifiers; 200 V limit) unless a row says otherwise. The weights are those of
``jbeam optimize`` (``calibrated_weights(default_config())``: tip energy over the paper's
layout's open loop, plus 0.01 x effort); each reported cost is then divided by the
open loop of the *same* model (1 = no control).

1. **Designs side by side, nominal and perturbed.** (a) the default answer of
   ``jbeam optimize`` (actuators on elements 1, 2 / sensors on 3, 6, tau = 4.2153 ms,
   N = 10, the optimal gain); (b) the second-round answer's layout and timing
   (A5,6 / S2,4, tau = 5.48 ms, N = 10) with the optimal gain; (c) the paper's layout
   (A2,4 / S6,8, tau = 4 ms, N = 10) with the LMI gain and with the optimal gain. Each
   gain is designed once, at nominal, by :func:`jbeam.design.certify.certify`; it is then
   held fixed and closed around the perturbed beam: face modulus (E and G of both faces)
   +-10 %, face thickness (both faces) +-5 %, Rayleigh beta x 0.5 and x 2. For each
   plant, on the reduced (3-mode) and on the full-order FE model
   (:func:`jbeam.design.loop.check_loop`, 256 arrival phases, theta = 0 included,
   peak over the whole response): the phase-averaged tip energy left and cost
   (tip + effort), both over that model's open loop, the worst-phase peak voltage and rho.
2. **Full-order peak voltage against the arrival phase** for design (a): as designed
   (charge amplifier, 0.5 ms tap); the same gain with an ideal impulse; and without the
   measurement chain - current amplifier (strain rate) and an ideal impulse, the gain
   re-optimised for that problem on the 3-mode model (:meth:`DesignProblem.gain` from
   K = 0: its penalty L-BFGS stages, then the exact limit on that model; a
   charge-amplifier gain in V/V means nothing on strain-rate signals). 256 uniform
   phases plus theta / tau = 1e-6 .. 1e-2.
3. **Design modes.** Design (a)'s layout, tau and N with ``n_modes`` = 3..6: the gain
   re-optimised on each design model alone (:meth:`DesignProblem.gain` from K = 0, the
   exact limit held on that model only - no full-order constraint, so the comparison is
   the design model's own prediction), then its phase-averaged cost and worst-phase
   peak on that model against the full-order model; agreement within 10 % on both is the criterion.
4. **Time per loss-and-gradient evaluation** (``jax.value_and_grad``, compiled, median
   of repeats) of the design loss at design (a) with its gain held (the optimizer's
   tau/placement path, :func:`jbeam.design.objective.design_loss`) and of the gain cost
   in K (the gain solver's path): the synchronised tap (``timing = "sample"``) against
   the phase-averaged cost with 1 and with 32 voltage phases, and the latter vmapped
   over a family of 8 perturbed beams.

Writes ``report.md``, ``robustness.json``, ``phase_peak.png`` and ``robustness.png``
under ``--out`` (default ``reports/robustness``) and prints the tables. Deterministic
(no random numbers); the JAX compilation cache of the ``jbeam`` command is used, so a
second run skips most compilation.

    python experiments/robustness.py [--out DIR] [--answer optimize.json] [--quick]
    python experiments/robustness.py --replot [--out DIR]      # report from the JSON

``--answer``: also the optimizer's own gain of design (a), read from the
``optimize.json`` of a ``jbeam optimize`` run (certification from K = 0 here finds a
different local optimum of the gain on the same layout, tau and N).

``--quick`` (the smoke test): design (a) only, nominal and one perturbation, 32 phases,
n_modes 3..4, fewer timing repeats.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import os
import time
from pathlib import Path

import jax

jax.config.update("jax_enable_x64", True)

import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

from jbeam.compilation_cache import enable_compilation_cache  # noqa: E402
from jbeam.config import Config, Patches, default_config  # noqa: E402
from jbeam.control.arrival import PHASES_CERTIFY, PHASES_GRADIENT, tap_state  # noqa: E402
from jbeam.control.discretise import modal_sampled_systems, modal_transition  # noqa: E402
from jbeam.design.loop import check_loop, phase_peaks  # noqa: E402
from jbeam.design.objective import (  # noqa: E402
    LossWeights,
    calibrated_weights,
    closed_loop_loss,
    default_space,
    design_loss,
    pad_gain,
    params_from_config,
)
from jbeam.design.problem import DesignProblem  # noqa: E402

#: tau of the default ``jbeam optimize`` answer [s] (its optimize.json: 4.215346725921193e-3)
TAU_DEFAULT_ANSWER = 4.215346725921193e-3

#: (key, label, actuator cells, sensor cells, tau [s], N, gain route)
DESIGNS = (
    ("a", "default answer A1,2/S3,6", (1, 2), (3, 6), TAU_DEFAULT_ANSWER, 10, "optimal"),
    ("b", "second-round A5,6/S2,4", (5, 6), (2, 4), 5.48e-3, 10, "optimal"),
    ("c_lmi", "paper A2,4/S6,8, LMI gain", (2, 4), (6, 8), 4.0e-3, 10, "lmi"),
    ("c_opt", "paper A2,4/S6,8, optimal gain", (2, 4), (6, 8), 4.0e-3, 10, "optimal"),
)

#: (key, label, face-modulus factor, face-thickness factor, beta factor)
PERTURBATIONS = (
    ("nominal", "nominal", 1.0, 1.0, 1.0),
    ("E+10", "E_f +10 %", 1.10, 1.0, 1.0),
    ("E-10", "E_f -10 %", 0.90, 1.0, 1.0),
    ("t+5", "t_f +5 %", 1.0, 1.05, 1.0),
    ("t-5", "t_f -5 %", 1.0, 0.95, 1.0),
    ("b/2", "beta x 0.5", 1.0, 1.0, 0.5),
    ("bx2", "beta x 2", 1.0, 1.0, 2.0),
)

#: agreement of the design model with the full-order model asked for (issue 15 item 3)
AGREEMENT = 0.10


# --- the pieces -----------------------------------------------------------------------


def design_config(base: Config, actuators, sensors, tau: float, N: int, gain: str) -> Config:
    """``base`` with a discrete layout (1-based cells of the beam's mesh), tau, N, gain."""
    return dataclasses.replace(
        base, patches=Patches.from_elements(base.beam, list(actuators), list(sensors)),
        control=dataclasses.replace(base.control, tau=float(tau), N=int(N), gain=gain))


def perturbed(config: Config, *, face_modulus: float = 1.0, face_thickness: float = 1.0,
              beta: float = 1.0) -> Config:
    """The beam as built: both faces' E and G times ``face_modulus`` (the Poisson ratio
    kept), both faces' thickness times ``face_thickness``, Rayleigh beta times ``beta``;
    everything else (patches, controller, tap) unchanged."""
    for name, v in (("face_modulus", face_modulus), ("face_thickness", face_thickness),
                    ("beta", beta)):
        if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
            raise ValueError(f"perturbed: {name}={v!r}: must be a finite factor > 0")

    def face(layer):
        mat = layer.material
        return dataclasses.replace(
            layer, thickness=layer.thickness * face_thickness,
            material=dataclasses.replace(mat, youngs_modulus=mat.youngs_modulus * face_modulus,
                                         shear_modulus=mat.shear_modulus * face_modulus))

    beam = dataclasses.replace(config.beam, bottom_face=face(config.beam.bottom_face),
                               top_face=face(config.beam.top_face))
    return dataclasses.replace(config, beam=beam,
                               rayleigh_beta=config.rayleigh_beta * beta)


def models(config: Config):
    """(reduced, full-order) state spaces of ``config`` (:meth:`DesignProblem.models`)."""
    return DesignProblem.models(config)


def loop_numbers(ss, tau: float, N: int, K, weights: LossWeights, phases: int) -> dict:
    """Gain K closed around ``ss``: rho, the phase-averaged cost (tip + effort) and the
    tip energy alone, each over the open loop of ``ss``, and the worst-phase peak |u|
    over ``phases`` arrival phases (:func:`check_loop`; the tip part is the same check
    with the effort weight zero)."""
    chk = check_loop(ss, tau, N, K, weights, phases=phases)
    tip = check_loop(ss, tau, N, K, dataclasses.replace(weights, effort_weight=0.0),
                     phases=1)
    return {"states": chk.states, "rho": chk.rho, "cost": chk.quadratic,
            "open_loop": chk.open_loop, "cost_rel": chk.quadratic / chk.open_loop,
            "tip_rel": tip.quadratic / tip.open_loop, "peak_V": float(max(chk.peak_voltage)),
            "worst_phase_s": chk.worst_phase, "status": chk.status}


def arrival_states_at(ss, x_d, thetas):
    """(len(thetas), 2r) states ``e^{A theta} x_d`` at the first sample after a tap that
    ends ``theta`` before it (the loop holds u = 0 until then)."""
    r = ss.omega.shape[0]
    phi, _ = modal_transition(ss.omega, ss.zeta, jnp.asarray(thetas, dtype=jnp.float64))
    x_d = jnp.asarray(x_d)
    g, gd = x_d[:r], x_d[r:]
    return np.asarray(jnp.concatenate([phi[..., 0, 0] * g + phi[..., 0, 1] * gd,
                                       phi[..., 1, 0] * g + phi[..., 1, 1] * gd], axis=-1))


def phase_curve(ss, tau: float, N: int, K, r0: float, duration: float, thetas) -> np.ndarray:
    """(len(thetas),) peak |u| [V] over the whole response (every actuator) of the loop
    ``Phi_tau + Gamma_N K C`` on ``ss`` for a tap of impulse ``r0`` [N s] and half-sine
    ``duration`` [s] ending ``theta`` before a sample, per theta in ``thetas`` [s]."""
    K = np.asarray(K, dtype=float)
    r = ss.omega.shape[0]
    m, p = ss.B.shape[1], ss.C.shape[0]
    x_d = tap_state(ss.omega, ss.zeta, ss.E, r0, duration)
    starts = arrival_states_at(ss, x_d, thetas)
    sy = modal_sampled_systems(ss.omega, ss.zeta, ss.B[r:], tau, N)
    C = np.asarray(ss.C)
    M = np.asarray(sy.Phi_tau) + np.asarray(sy.Gamma_N) @ K @ C
    return phase_peaks(M, K.reshape(N, m, p) @ C, starts).max(axis=1)


def _median_time(f, *args, repeats: int) -> tuple[float, float, float]:
    """(first call incl. compilation [s], median and minimum of ``repeats`` later
    calls [s]; on a shared machine the minimum is the least disturbed)."""
    t0 = time.perf_counter()
    jax.block_until_ready(f(*args))
    first = time.perf_counter() - t0
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        jax.block_until_ready(f(*args))
        times.append(time.perf_counter() - t0)
    return first, float(np.median(times)), float(np.min(times))


def _unchecked_unflatten(treedef, leaves):
    """``treedef.unflatten(leaves)`` with the dataclasses' ``__post_init__`` checks off
    (they refuse batched leaves)."""
    import jbeam.config as jc

    saved = {}
    for name in ("Material", "PiezoMaterial", "Layer", "Beam", "Patches", "Control",
                 "Config"):
        cls = getattr(jc, name)
        if "__post_init__" in cls.__dict__:
            saved[cls] = cls.__post_init__
            cls.__post_init__ = lambda self: None
    try:
        return treedef.unflatten(leaves)
    finally:
        for cls, f in saved.items():
            cls.__post_init__ = f


def _git() -> str:
    """The checkout's commit (and ``+dirty`` when tracked files differ), or n/a."""
    import subprocess

    root = Path(__file__).resolve().parents[1]
    try:
        head = subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=root,
                              capture_output=True, text=True, timeout=10).stdout.strip()
        dirty = subprocess.run(["git", "status", "--porcelain", "--untracked-files=no"],
                               cwd=root, capture_output=True, text=True,
                               timeout=10).stdout.strip()
    except (OSError, subprocess.SubprocessError):
        return "n/a"
    return (head or "n/a") + ("+dirty" if dirty else "")


def _load() -> str:
    try:
        return " ".join(f"{x:.2f}" for x in os.getloadavg())
    except OSError:
        return "n/a"


# --- the four parts -------------------------------------------------------------------


def _plant_rows(cfg: Config, K, weights: LossWeights, perturbations, phases: int) -> dict:
    tau, N = float(cfg.control.tau), int(cfg.control.N)
    rows = {}
    for pkey, plabel, fe, ft, fb in perturbations:
        pc = perturbed(cfg, face_modulus=fe, face_thickness=ft, beta=fb)
        ss, full = models(pc)
        rows[pkey] = {"label": plabel, "factors": {"face_modulus": fe,
                                                   "face_thickness": ft, "beta": fb},
                      "reduced": loop_numbers(ss, tau, N, K, weights, phases),
                      "full_order": loop_numbers(full, tau, N, K, weights, phases)}
    return rows


def load_answer(path: Path, base: Config) -> tuple[Config, np.ndarray, dict]:
    """Design (a) as ``jbeam optimize`` left it: layout, tau, N and its deployed gain
    from ``optimize.json`` (``best``), on ``base``'s beam and tap."""
    data = json.loads(Path(path).read_text())
    best = data.get("best")
    if not isinstance(best, dict) or "K_blocks_V_per_V" not in best:
        raise ValueError(f"--answer {path}: no 'best' controller with K_blocks_V_per_V "
                         "(a jbeam optimize optimize.json is expected)")
    lay = best["layout"]
    N = int(best["N"])
    cfg = dataclasses.replace(
        base, patches=Patches(np.asarray(lay["actuator_centres_m"], float),
                              np.asarray(lay["sensor_centres_m"], float),
                              float(lay["patch_length_m"]), 0.0),
        control=dataclasses.replace(base.control, tau=float(best["tau_s"]), N=N))
    K = np.asarray(best["K_blocks_V_per_V"], float).reshape(N * int(best["m_actuators"]),
                                                             int(best["p_sensors"]))
    cert = best.get("certificate") or {}
    return cfg, K, {"gain": best.get("gain"), "loss": cert.get("loss"),
                    "certified": cert.get("certified")}


def part_designs(base: Config, designs, perturbations, phases: int, log, *,
                 answer: Path | None = None, save=None) -> tuple[dict, dict]:
    """Part 1: each design certified at nominal (:meth:`DesignProblem.certify`; the
    optimal-gain route
    from K = 0), its gain then closed around every perturbed beam (reduced and full
    order). With ``answer`` (an optimize.json) also the optimizer's own gain of design
    (a). Returns (rows by design, the designed pieces)."""
    out, pieces = {}, {}
    # one scale for every design, as jbeam optimize has: J_ref = the open-loop tip energy
    # of the base configuration (the paper's layout); each row is then divided by the
    # open loop of its own model
    weights = calibrated_weights(base)
    problem = DesignProblem.from_config(base, weights=weights)
    for key, label, act, sen, tau, N, gain in designs:
        cfg = design_config(base, act, sen, tau, N, gain)
        t0 = time.perf_counter()
        cd = problem.certify(cfg, routes=("zero",), designed=None)
        if cd.K is None:
            out[key] = {"label": label, "error": cd.error}
            log(f"[{key}] {label}: design failed: {cd.error}")
            continue
        K = np.asarray(cd.K)
        t_design = time.perf_counter() - t0
        pieces[key] = {"config": cfg, "weights": weights, "K": K, "base": base}
        rows = _plant_rows(cfg, K, weights, perturbations, phases)
        out[key] = {"label": label, "actuators": list(act), "sensors": list(sen),
                    "tau_s": tau, "N": N, "gain_route": gain, "gain": cd.gain,
                    "certified": cd.certified, "reasons": list(cd.reasons),
                    "certified_cost": cd.loss, "max_abs_K_V_per_V": float(np.abs(K).max()),
                    "K_V_per_V": K.tolist(), "design_seconds": t_design,
                    "seconds": time.perf_counter() - t0, "plants": rows}
        _log_design(log, key, out[key])
        if save is not None:
            save(out)
    if answer is not None:
        cfg, K, meta = load_answer(answer, base)
        t0 = time.perf_counter()
        rows = _plant_rows(cfg, K, weights, perturbations, phases)
        out["a_opt"] = {"label": "default answer, the optimizer's own gain",
                        "source": str(answer), "tau_s": float(cfg.control.tau),
                        "N": int(cfg.control.N), "gain": f"{meta['gain']} (optimize.json)",
                        "certified": meta["certified"], "certified_cost": meta["loss"],
                        "max_abs_K_V_per_V": float(np.abs(K).max()), "K_V_per_V": K.tolist(),
                        "seconds": time.perf_counter() - t0, "plants": rows}
        pieces["a_opt"] = {"config": cfg, "weights": weights, "K": K, "base": base}
        _log_design(log, "a_opt", out["a_opt"])
    return out, pieces


def _log_design(log, key: str, d: dict) -> None:
    nom = d["plants"]["nominal"]
    log(f"[{key}] {d['label']}: {d['gain']}, certified {d['certified']}; nominal cost "
        f"{nom['reduced']['cost_rel']:.4f} / {nom['full_order']['cost_rel']:.4f} (full), "
        f"peak {nom['reduced']['peak_V']:.4g} / {nom['full_order']['peak_V']:.4g} V "
        f"({d['seconds']:.0f} s)")


def phase_thetas(tau: float, uniform: int) -> np.ndarray:
    """The arrival phases of part 2: ``j tau / uniform`` and ``tau * 10^(-6..-2)``."""
    return np.unique(np.concatenate([tau * np.arange(uniform) / uniform,
                                     tau * np.logspace(-6, -2, 13)]))


def part_phase(piece: dict, uniform: int, log, *, extra: dict | None = None) -> dict:
    """Part 2: design (a)'s full-order (and reduced) peak voltage against the phase
    (``extra``: the optimizer's own gain of (a), as designed, too)."""
    cfg, K = piece["config"], piece["K"]
    tau, N = float(cfg.control.tau), int(cfg.control.N)
    r0 = float(cfg.disturbance_impulse)
    thetas = phase_thetas(tau, uniform)
    ss, full = models(cfg)
    cases = {}
    for key, label, s_, f_, Kc, dur in (
            ("chain", f"charge amplifier, {1e3 * cfg.disturbance_duration:g} ms tap "
                      "(as designed)", ss, full, K, float(cfg.disturbance_duration)),
            ("ideal_tap", "charge amplifier, ideal impulse (same gain)", ss, full, K, 0.0)):
        cases[key] = {"label": label, "gain": "design (a)'s",
                      "reduced_V": phase_curve(s_, tau, N, Kc, r0, dur, thetas).tolist(),
                      "full_order_V": phase_curve(f_, tau, N, Kc, r0, dur, thetas).tolist()}
    if extra is not None:
        Ke = extra["K"]
        cases["chain_optimizer"] = {
            "label": "charge amplifier, 0.5 ms tap, the optimizer's own gain",
            "gain": "optimize.json",
            "reduced_V": phase_curve(ss, tau, N, Ke, r0, float(cfg.disturbance_duration),
                                     thetas).tolist(),
            "full_order_V": phase_curve(full, tau, N, Ke, r0, float(cfg.disturbance_duration),
                                        thetas).tolist()}
    # without the chain: strain-rate sensors, ideal impulse; the gain re-optimised there
    bare = dataclasses.replace(cfg, sensor_amplifier="current", disturbance_duration=0.0)
    bare_problem = DesignProblem.from_config(dataclasses.replace(
        piece["base"], sensor_amplifier="current", disturbance_duration=0.0))
    sb, fb = models(bare)
    t0 = time.perf_counter()
    Kb, info = bare_problem.gain(bare, models=(sb, None))
    wb = bare_problem.weights
    cases["no_chain"] = {
        "label": "current amplifier, ideal impulse (gain re-optimised on the 3-mode model)",
        "gain": "optimal on that problem, from K = 0", "solve": info,
        "reduced_V": phase_curve(sb, tau, N, Kb, r0, 0.0, thetas).tolist(),
        "full_order_V": phase_curve(fb, tau, N, Kb, r0, 0.0, thetas).tolist(),
        "reduced": loop_numbers(sb, tau, N, Kb, wb, PHASES_CERTIFY),
        "seconds": time.perf_counter() - t0}
    for c in cases.values():
        f = np.asarray(c["full_order_V"])
        c["full_order_max_V"] = float(f.max())
        c["full_order_theta0_V"] = float(f[0])
        c["full_order_worst_theta_s"] = float(thetas[int(np.argmax(f))])
        c["full_order_median_V"] = float(np.median(f))
        c["reduced_max_V"] = float(np.max(c["reduced_V"]))
        log(f"[phase] {c['label']}: full-order peak max {c['full_order_max_V']:.4g} V "
            f"(theta = 0: {c['full_order_theta0_V']:.4g} V, median "
            f"{c['full_order_median_V']:.4g} V); reduced max {c['reduced_max_V']:.4g} V")
    return {"tau_s": tau, "thetas_s": thetas.tolist(),
            "voltage_limit_V": float(cfg.voltage_limit), "cases": cases}


def part_modes(piece: dict, n_modes, phases: int, log) -> dict:
    """Part 3: the gain re-optimised on n-mode design models, each against the full order."""
    cfg, weights = piece["config"], piece["weights"]
    tau, N = float(cfg.control.tau), int(cfg.control.N)
    full = models(cfg)[1]
    problem = DesignProblem.from_config(piece["base"], weights=weights)
    rows = []
    for n in n_modes:
        cn = dataclasses.replace(cfg, n_modes=int(n), control=dataclasses.replace(
            cfg.control, target_damping=np.full(int(n), 0.05), frequency_ratio=None,
            designed_modes=None))
        ss = models(cn)[0]
        t0 = time.perf_counter()
        K, info = problem.gain(cn, models=(ss, None))
        red = loop_numbers(ss, tau, N, K, weights, phases)
        fo = loop_numbers(full, tau, N, K, weights, phases)
        d_cost = abs(red["cost_rel"] - fo["cost_rel"]) / fo["cost_rel"]
        d_peak = abs(red["peak_V"] - fo["peak_V"]) / fo["peak_V"]
        rows.append({"n_modes": int(n), "reduced": red, "full_order": fo,
                     "cost_rel_diff": d_cost, "peak_rel_diff": d_peak,
                     "agree": bool(d_cost <= AGREEMENT and d_peak <= AGREEMENT),
                     "solve": info, "seconds": time.perf_counter() - t0})
        log(f"[modes] n_modes {n}: cost {red['cost_rel']:.4f} vs {fo['cost_rel']:.4f} full "
            f"({100 * d_cost:.1f} %), peak {red['peak_V']:.4g} vs {fo['peak_V']:.4g} V "
            f"({100 * d_peak:.1f} %) ({time.perf_counter() - t0:.0f} s)")
    first = next((r["n_modes"] for r in rows if r["agree"]), None)
    return {"rows": rows, "criterion": AGREEMENT, "first_agreeing_n_modes": first}


def part_timing(piece: dict, repeats: int, family: int, log) -> dict:
    """Part 4: compiled value_and_grad time, synchronised vs phase-averaged."""
    cfg, weights, K = piece["config"], piece["weights"], piece["K"]
    N = int(cfg.control.N)
    space = default_space(cfg)
    params = params_from_config(cfg, space)
    m = int(np.atleast_1d(cfg.patches.actuator_centres).size)
    Kp = pad_gain(jnp.asarray(K), N, space.n_max, m)
    ss = models(cfg)[0]
    r = ss.omega.shape[0]
    sy = modal_sampled_systems(ss.omega, ss.zeta, ss.B[r:], float(cfg.control.tau), N)
    centres = cfg.patches.centres
    lp = jnp.asarray(float(cfg.patches.length))
    variants = (("sample", "synchronised tap (timing = sample)",
                 dataclasses.replace(weights, timing="sample")),
                ("any_1", "phase-averaged, voltage on 1 phase",
                 dataclasses.replace(weights, timing="any", phases=1)),
                ("any_32", f"phase-averaged, voltage on {PHASES_GRADIENT} phases",
                 dataclasses.replace(weights, timing="any", phases=PHASES_GRADIENT)))
    rows = []
    for key, label, w in variants:
        f_design = jax.jit(jax.value_and_grad(
            lambda p, w=w: design_loss(p, cfg, w, space=space, K=Kp)[0]))
        f_gain = jax.jit(jax.value_and_grad(
            lambda k, w=w: closed_loop_loss(ss, sy, k, w, centres, lp)[0]))
        c_d, t_d, m_d = _median_time(f_design, params, repeats=repeats)
        c_g, t_g, m_g = _median_time(f_gain, jnp.asarray(K), repeats=repeats)
        rows.append({"key": key, "label": label, "design_path_s": t_d,
                     "design_path_min_s": m_d, "design_path_first_call_s": c_d,
                     "gain_path_s": t_g, "gain_path_min_s": m_g,
                     "gain_path_first_call_s": c_g,
                     "loss": float(f_design(params)[0])})
        log(f"[timing] {label}: design path {1e3 * t_d:.3g} ms (min {1e3 * m_d:.3g}), gain "
            f"path {1e3 * t_g:.3g} ms (min {1e3 * m_g:.3g}) (first calls {c_d:.1f} s, "
            f"{c_g:.1f} s)")
    fam = None
    if family:
        # a family of beams as one more vmapped axis: the face modulus spread over +-10 %
        factors = np.linspace(0.9, 1.1, family)
        w = variants[-1][2]

        def mean_loss(p, base_batch):
            return jnp.mean(jax.vmap(
                lambda b: design_loss(p, b, w, space=space, K=Kp)[0])(base_batch))

        try:
            # the members' leaves stacked; the config's own checks want scalars, so the
            # stacked pytree is rebuilt without them (its treedef, no __init__)
            members = [perturbed(cfg, face_modulus=float(f)) for f in factors]
            leaves = [jax.tree_util.tree_leaves(mb) for mb in members]
            treedef = jax.tree_util.tree_structure(members[0])
            stacked = _unchecked_unflatten(
                treedef, [jnp.stack([jnp.asarray(x) for x in col]) for col in zip(*leaves)])
            f_fam = jax.jit(jax.value_and_grad(mean_loss))
            c_f, t_f, m_f = _median_time(f_fam, params, stacked,
                                         repeats=max(1, repeats // 2))
            fam = {"members": family, "face_modulus_factors": factors.tolist(),
                   "design_path_s": t_f, "design_path_min_s": m_f, "first_call_s": c_f,
                   "per_member_s": t_f / family}
            log(f"[timing] family of {family} (vmapped): {1e3 * t_f:.3g} ms "
                f"({1e3 * t_f / family:.3g} ms per member)")
        except Exception as exc:  # noqa: BLE001 - reported, not hidden
            fam = {"members": family, "error": f"{type(exc).__name__}: {exc}"[:400]}
            log(f"[timing] family vmap failed: {fam['error']}")
    return {"rows": rows, "family": fam, "repeats": repeats, "load": _load()}


# --- the report -----------------------------------------------------------------------


def _f(x, fmt="{:.3f}"):
    return "-" if x is None or not np.isfinite(x) else fmt.format(x)


def _v(x):
    if x is None or not np.isfinite(x):
        return "unbounded"
    return f"{x:.0f}" if x < 1e4 else f"{x:.2e}"


def designs_table(designs: dict) -> str:
    lines = ["| design | plant | tip left (red / full) | cost (red / full) | "
             "worst-phase peak V (red / full) | rho (red / full) |",
             "|---|---|---|---|---|---|"]
    for d in designs.values():
        if "plants" not in d:
            lines.append(f"| {d['label']} | - | design failed: {d.get('error')} | | | |")
            continue
        for i, row in enumerate(d["plants"].values()):
            a, b = row["reduced"], row["full_order"]
            name = (f"{d['label']} ({d['gain']}, τ {1e3 * d['tau_s']:.4g} ms)" if i == 0
                    else "")
            lines.append(f"| {name} | {row['label']} | {_f(a['tip_rel'])} / {_f(b['tip_rel'])} "
                         f"| {_f(a['cost_rel'])} / {_f(b['cost_rel'])} | {_v(a['peak_V'])} / "
                         f"{_v(b['peak_V'])} | {_f(a['rho'])} / {_f(b['rho'])} |")
    return "\n".join(lines)


def phase_table(phase: dict) -> str:
    lines = ["| case | full-order peak, worst (θ) | at θ = 0 | median over θ | "
             "reduced worst |", "|---|---|---|---|---|"]
    for c in phase["cases"].values():
        lines.append(f"| {c['label']} | {_v(c['full_order_max_V'])} V "
                     f"({1e3 * c['full_order_worst_theta_s']:.3g} ms) | "
                     f"{_v(c['full_order_theta0_V'])} V | {_v(c['full_order_median_V'])} V | "
                     f"{_v(c['reduced_max_V'])} V |")
    return "\n".join(lines)


def modes_table(modes: dict) -> str:
    lines = ["| n_modes | cost red / full (diff) | peak V red / full (diff) | within 10 % |",
             "|---|---|---|---|"]
    for r in modes["rows"]:
        a, b = r["reduced"], r["full_order"]
        lines.append(f"| {r['n_modes']} | {_f(a['cost_rel'], '{:.4f}')} / "
                     f"{_f(b['cost_rel'], '{:.4f}')} ({100 * r['cost_rel_diff']:.1f} %) | "
                     f"{_v(a['peak_V'])} / {_v(b['peak_V'])} ({100 * r['peak_rel_diff']:.1f} %)"
                     f" | {'yes' if r['agree'] else 'no'} |")
    return "\n".join(lines)


def timing_table(timing: dict) -> str:
    lines = ["| loss | design path (params, K held): median (min) | gain path (K): median (min) |",
             "|---|---|---|"]
    for r in timing["rows"]:
        lines.append(f"| {r['label']} | {1e3 * r['design_path_s']:.3g} "
                     f"({1e3 * r['design_path_min_s']:.3g}) ms | {1e3 * r['gain_path_s']:.3g} "
                     f"({1e3 * r['gain_path_min_s']:.3g}) ms |")
    fam = timing.get("family")
    if fam and "design_path_s" in fam:
        lines.append(f"| phase-averaged, 32 phases, family of {fam['members']} beams (vmap) | "
                     f"{1e3 * fam['design_path_s']:.3g} ({1e3 * fam['design_path_min_s']:.3g})"
                     f" ms | - |")
    elif fam:
        lines.append(f"| family of {fam['members']} (vmap) | failed: {fam.get('error')} | - |")
    return "\n".join(lines)


def plot_phase(phase: dict, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    tau = phase["tau_s"]
    th = np.asarray(phase["thetas_s"]) / tau
    fig, axes = plt.subplots(1, 2, figsize=(11, 5.2), sharey=True)
    styles = {"chain": "C0", "ideal_tap": "C1", "no_chain": "C3", "chain_optimizer": "C2"}
    for ax, logx in zip(axes, (False, True)):
        sel = th > 0 if logx else np.ones_like(th, bool)
        for key, c in phase["cases"].items():
            wide = {"lw": 4, "alpha": 0.35, "zorder": 1} if key == "chain_optimizer" else {}
            ax.plot(th[sel], np.asarray(c["full_order_V"])[sel], color=styles.get(key),
                    label=c["label"], **wide)
            ax.plot(th[sel], np.asarray(c["reduced_V"])[sel], color=styles.get(key), ls=":")
        ax.axhline(phase["voltage_limit_V"], color="k", ls="--", lw=1,
                   label=f"limit {phase['voltage_limit_V']:g} V")
        ax.set_yscale("log")
        if logx:
            ax.set_xscale("log")
        ax.set_xlabel("arrival phase θ / τ (time from the tap's end to the next sample)")
        ax.grid(True, which="both", alpha=0.3)
    axes[0].set_ylabel("peak |u| over the whole response [V]")
    axes[0].set_title("uniform phases")
    axes[1].set_title("the tap just before a sample (log θ)")
    fig.legend(*axes[0].get_legend_handles_labels(), loc="lower center", ncol=2, fontsize=8)
    fig.suptitle(f"design (a): peak actuator voltage against the arrival phase "
                 f"(τ = {1e3 * tau:.4g} ms; solid: full-order FE model, dotted: 3-mode model)")
    fig.tight_layout(rect=(0, 0.14, 1, 1))
    fig.savefig(path, dpi=120)
    plt.close(fig)


def plot_designs(designs: dict, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    ds = [d for d in designs.values() if "plants" in d]
    if not ds:
        return
    fig, axes = plt.subplots(1, 2, figsize=(12, 4.6))
    pk = list(ds[0]["plants"])
    x = np.arange(len(pk))
    off = (np.arange(len(ds)) - (len(ds) - 1) / 2) * 0.12
    for i, d in enumerate(ds):
        for ax, q in zip(axes, ("cost_rel", "peak_V")):
            red = [d["plants"][k]["reduced"][q] for k in pk]
            full = [d["plants"][k]["full_order"][q] for k in pk]
            ax.plot(x + off[i], full, "o", color=f"C{i}", label=f"{d['label']}")
            ax.plot(x + off[i], red, "o", mfc="none", color=f"C{i}")
    axes[0].axhline(1.0, color="k", lw=1, ls="--")
    axes[0].set_ylabel("phase-averaged cost / open loop")
    axes[1].axhline(200.0, color="k", lw=1, ls="--")
    axes[1].set_yscale("log")
    axes[1].set_ylabel("worst-phase peak |u| [V]")
    for ax in axes:
        ax.set_xticks(x, [ds[0]["plants"][k]["label"] for k in pk], rotation=30, fontsize=8)
        ax.grid(True, alpha=0.3)
    fig.legend(*axes[0].get_legend_handles_labels(), loc="lower center", ncol=3, fontsize=8)
    fig.suptitle("gain designed at nominal, closed around the perturbed beam "
                 "(filled: full order; open: 3-mode model)")
    fig.tight_layout(rect=(0, 0.1, 1, 1))
    fig.savefig(path, dpi=120)
    plt.close(fig)


def _clean(x):
    """JSON-ready: numpy -> Python, non-finite -> None."""
    if isinstance(x, dict):
        return {str(k): _clean(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_clean(v) for v in x]
    if isinstance(x, np.ndarray):
        return _clean(x.tolist())
    if isinstance(x, (np.floating, float)):
        return float(x) if np.isfinite(x) else None
    if isinstance(x, (np.integer,)):
        return int(x)
    if isinstance(x, (np.bool_,)):
        return bool(x)
    return x


def report_markdown(res: dict) -> str:
    meta = res["meta"]
    parts = [
        "# Robustness of the answer (issue 15)",
        "",
        f"`{meta['command']}` - {meta['seconds']:.0f} s wall ({meta['cpu_seconds']:.0f} s CPU "
        f"of this process) on {meta['cpus']} CPU cores, "
        f"load average at the end {meta['load_end']} (start {meta['load_start']}); "
        "shared machine, so times are inflated. Checkout: "
        f"{meta.get('commit', 'n/a')}.",
        "",
        "Tap: 1e-4 N s, 0.5 ms half sine, any arrival time; charge amplifiers; limit 200 V. "
        "'tip left' and 'cost' are the phase-averaged tip energy and cost (tip + effort) "
        "over the open loop of the same model; peaks are the worst over "
        f"{meta['phases']} arrival phases (θ = 0 included) over the whole response. "
        "The gain is designed at nominal and held fixed.",
        "",
        "## 1. Designs, nominal and perturbed",
        "",
        designs_table(res["designs"]),
        "",
    ]
    if "phase" in res:
        parts += ["## 2. Design (a): full-order peak voltage against the arrival phase", "",
                  phase_table(res["phase"]), "", "![phase](phase_peak.png)", ""]
    if "modes" in res:
        first = res["modes"]["first_agreeing_n_modes"]
        parts += ["## 3. Design modes needed (design (a)'s layout, τ, N; gain re-optimised "
                  "per model)", "", modes_table(res["modes"]), "",
                  (f"First n_modes within 10 % on both: {first}" if first
                   else "No n_modes tried agrees within 10 % on both."), ""]
    if "timing" in res:
        parts += ["## 4. Time per loss-and-gradient evaluation (compiled, median)", "",
                  timing_table(res["timing"]), "",
                  f"Load during the timing: {res['timing']['load']}.", ""]
    return "\n".join(parts)


def run(out: Path, *, quick: bool = False, answer: Path | None = None, parts=(1, 2, 3, 4),
        only=None, log=print) -> dict:
    parts = {int(i) for i in parts}
    t_start, cpu_start = time.perf_counter(), time.process_time()
    load_start, commit = _load(), _git()
    enable_compilation_cache()
    base = default_config()
    designs = DESIGNS[:1] if quick else DESIGNS
    if only is not None:
        designs = tuple(d for d in DESIGNS if d[0] in only)
    perts = PERTURBATIONS[:2] if quick else PERTURBATIONS
    phases = 32 if quick else PHASES_CERTIFY
    res = {}
    out.mkdir(parents=True, exist_ok=True)

    def meta(done: bool) -> dict:
        return {"command": "python experiments/robustness.py" + (" --quick" if quick else "")
                   + ("" if parts == {1, 2, 3, 4} else
                      " --parts " + ",".join(str(i) for i in sorted(parts)))
                   + ("" if only is None else " --designs " + ",".join(sorted(only)))
                   + (f" --out {out}" if str(out) != "reports/robustness" else "")
                   + (f" --answer {answer}" if answer is not None else ""),
                   "seconds": time.perf_counter() - t_start,
                   "cpu_seconds": time.process_time() - cpu_start, "cpus": os.cpu_count(),
                   "load_start": load_start, "load_end": _load(), "phases": phases,
                   "quick": quick, "tau_default_answer_s": TAU_DEFAULT_ANSWER,
                   "jax": jax.__version__, "commit": commit, "parts": sorted(parts),
                   "complete": done}

    def save(done: bool = False) -> None:     # after every step: a crash keeps the rest
        res["meta"] = meta(done)
        (out / "robustness.json").write_text(json.dumps(_clean(res), indent=1,
                                                        allow_nan=False))

    if 1 in parts:
        res["designs"], pieces = part_designs(base, designs, perts, phases, log,
                                              answer=answer, save=lambda d: (
                                                  res.__setitem__("designs", d), save()))
    else:
        res["designs"], pieces = part_designs(base, designs[:1], perts[:1], phases, log)
    save()
    if "a" not in pieces and parts - {1}:
        raise RuntimeError("design (a) failed or was not run; parts 2-4 need it")
    if 2 in parts:
        res["phase"] = part_phase(pieces["a"], 32 if quick else 256, log,
                                  extra=pieces.get("a_opt"))
        save()
    if 3 in parts:
        res["modes"] = part_modes(pieces["a"], (3, 4) if quick else (3, 4, 5, 6), phases,
                                  log)
        save()
    if 4 in parts:
        res["timing"] = part_timing(pieces["a"], 3 if quick else 30, 0 if quick else 8, log)
    save(done=True)
    write_report(res, out, log)
    return res


def write_report(res: dict, out: Path, log=print) -> None:
    """The figures and report.md from the results (``--replot``: from robustness.json)."""
    if "phase" in res:
        plot_phase(res["phase"], out / "phase_peak.png")
    plot_designs(res["designs"], out / "robustness.png")
    md = report_markdown(res)
    (out / "report.md").write_text(md)
    log(md)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--out", type=Path, default=Path("reports/robustness"),
                    help="output folder (default reports/robustness)")
    ap.add_argument("--quick", action="store_true",
                    help="design (a) only, one perturbation, 32 phases (smoke test)")
    ap.add_argument("--answer", type=Path, default=None,
                    help="optimize.json of a jbeam optimize run: also its own gain of (a)")
    ap.add_argument("--parts", default="1,2,3,4",
                    help="comma-separated parts to run (default 1,2,3,4; design (a) is "
                         "always designed)")
    ap.add_argument("--designs", default=None,
                    help="comma-separated subset of " + ",".join(d[0] for d in DESIGNS)
                         + " (default all)")
    ap.add_argument("--replot", action="store_true",
                    help="only rewrite report.md and the figures from OUT/robustness.json")
    args = ap.parse_args(argv)
    if args.replot:
        path = args.out / "robustness.json"
        if not path.is_file():
            ap.error(f"--replot: {path} does not exist (run the experiment first)")
        write_report(json.loads(path.read_text()), args.out)
        return 0
    if args.answer is not None and not args.answer.is_file():
        ap.error(f"--answer {args.answer}: no such file (an optimize.json is expected)")
    try:
        parts = {int(i) for i in args.parts.split(",") if i.strip()}
    except ValueError:
        parts = set()
    if not parts or not parts <= {1, 2, 3, 4}:
        ap.error(f"--parts {args.parts!r}: must be a comma-separated subset of 1,2,3,4")
    only = None
    if args.designs is not None:
        only = {x.strip() for x in args.designs.split(",") if x.strip()}
        if not only or not only <= {d[0] for d in DESIGNS}:
            ap.error(f"--designs {args.designs!r}: must be a comma-separated subset of "
                     + ",".join(d[0] for d in DESIGNS))
    run(args.out, quick=args.quick, answer=args.answer, parts=parts, only=only,
        log=lambda s: print(s, flush=True))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
