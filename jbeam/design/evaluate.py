"""A certified design's closed-loop numbers: the three cases of SPEC §8 and spillover.

Host-side glue between :mod:`jbeam.control.pof_design` and :mod:`jbeam.control.simulate`: it
simulates the
open loop, the ideal output injection G and the POF gain K, computes the metrics, and
closes the POF loop around the full-order FE model.
"""

from __future__ import annotations

import math

import jax.numpy as jnp
import numpy as np

from jbeam.config import Config
from jbeam.control.discretise import modal_sampled_systems
from jbeam.control.injection import spectral_radius
from jbeam.control.pof_design import PofDesign
from jbeam.control.simulate import (
    Trajectory,
    finite_or_none,
    response_metrics,
    saturation_summary,
    simulate_injection,
    simulate_injection_held,
    simulate_pof,
)
from jbeam.design.problem import DesignProblem
from jbeam.errors import DesignFailedError, check_finite
from jbeam.model.statespace import StateSpace

__all__ = ["default_periods", "closed_loop_results", "design_config",
           "full_order_spectral_radius", "closed_loop_poles", "DETAIL"]

#: the prefix of :func:`design_config`'s detail lines (a step within a stage)
DETAIL = "  "


def default_periods(ss: StateSpace, tau: float, *, max_periods: int = 20_000) -> int:
    """Enough tau periods for the slowest open-loop mode to settle to 2 % (x 1.3)."""
    decay = float(np.min(np.asarray(ss.zeta) * np.asarray(ss.omega)))
    horizon = 1.3 * math.log(50.0) / max(decay, 1e-12)
    return int(min(max_periods, max(50, math.ceil(horizon / tau))))


def _full_order_loop(full: StateSpace, K, tau: float, N: int) -> np.ndarray:
    r = full.omega.shape[0]          # modal: the closed form (expm can NaN at 48 states)
    sy = modal_sampled_systems(full.omega, full.zeta, full.B[r:], tau, N)
    M = np.asarray(sy.Phi_tau) + np.asarray(sy.Gamma_N) @ np.asarray(K) @ np.asarray(full.C)
    check_finite("full-order closed loop", M)
    return M


def full_order_spectral_radius(full: StateSpace, K, tau: float, N: int) -> float:
    """rho(Phi_tau + Gamma_N K C) of the POF loop closed around the full-order model."""
    return spectral_radius(_full_order_loop(full, K, tau, N))


def closed_loop_poles(design: PofDesign, full: StateSpace | None = None) -> dict:
    """z-plane poles of the tau-rate loops (host, NumPy), for the pole map.

    Returns:
        ``{"open": eig(Phi_tau), "G": eig(Phi_tau + G C), "K": eig(Phi_tau + Gamma_N K C)}``
        on the design model, and ``"K_full"``: the K loop on ``full`` (when given) -
        each a (n,) complex array.
    """
    sy, C = design.systems, np.asarray(design.ss.C)
    Phi = np.asarray(sy.Phi_tau)
    out = {"open": np.linalg.eigvals(Phi),
           "G": np.linalg.eigvals(Phi + np.asarray(design.G) @ C),
           "K": np.linalg.eigvals(Phi + np.asarray(sy.Gamma_N) @ np.asarray(design.K) @ C)}
    if full is not None:
        out["K_full"] = np.linalg.eigvals(_full_order_loop(full, design.K, design.tau,
                                                           design.N))
    return out


def closed_loop_results(design: PofDesign, *, n_periods: int | None = None,
                        max_periods: int = 20_000, substeps: int = 4, r0: float = 1.0,
                        full_order: StateSpace | None = None
                        ) -> tuple[dict, dict[str, Trajectory]]:
    """Simulate open loop, G and K for ``design``; return (results dict, trajectories).

    ``n_periods`` defaults to :func:`default_periods` capped at ``max_periods``.
    The dict has the SPEC §9 keys (``settle_s``, ``peak_y``, ``peak_u_K``,
    ``rho_full_order``) plus energies, the horizon and ``substeps``, and ``"tip"``: per
    case the numbers a design is ranked by - ``peak_m`` (peak |w_tip| [m]), ``settle_s``
    (when the tip deflection enters and stays in 2 % of its own peak,
    :func:`jbeam.control.simulate.settling_time`; None = not settled within ``horizon_s``) and
    ``energy_m2s`` (int w_tip^2 dt), ``peak_time_s`` (when the peak occurs [s]) and
    ``peak_after_2tau_m`` (peak |w_tip| from t = 2 tau on, after the first full period in
    which a gain can act: when the sensors read zero at t = 0+ no gain acts before the
    sample at tau, so a peak up to and including t = tau - the tip at that sample - is the
    same in every case) - with the G case realised on the fine grid
    (:func:`jbeam.control.simulate.simulate_injection_held`: the paper's G case exists only at
    the tau instants, whose samples miss the intersample peak); ``tip_energy_cut``
    (1 - K's tip energy / the open loop's). Tip entries are None for a plant without a
    tip output (``C_tip = 0``, the printed plant). Sensor settling (``settle_s``) is
    measured against each sensor's own peak, which for strain-rate sensors is the sample
    at ``t = 0+`` (``C E r0``, the same in every case), so ``peak_y`` rows agree; rank
    designs by the tip.

    Trajectories: ``"open"``, ``"G"`` (tau instants), ``"K"`` and ``"G_held"``.
    """
    ss, tau, N = design.ss, design.tau, design.N
    n_periods = n_periods or default_periods(ss, tau, max_periods=max_periods)
    K = jnp.asarray(design.K)
    trajs = {
        "open": simulate_pof(ss, jnp.zeros_like(K), tau, N=N, n_periods=n_periods,
                             substeps=substeps, r0=r0),
        "G": simulate_injection(ss, jnp.asarray(design.G), tau, n_periods=n_periods, r0=r0),
        "K": simulate_pof(ss, K, tau, N=N, n_periods=n_periods, substeps=substeps, r0=r0),
    }
    metrics = {}
    for case, traj in trajs.items():
        check_finite(f"simulated response ({case})", traj.y)
        metrics[case] = {k: np.asarray(v) for k, v in response_metrics(traj).items()}
    trajs["G_held"] = simulate_injection_held(ss, jnp.asarray(design.G), tau, N=N,
                                              n_periods=n_periods, substeps=substeps, r0=r0)
    has_tip = bool(np.any(np.asarray(ss.C_tip)))
    tip = {}
    for case, key in (("open", "open"), ("G", "G_held"), ("K", "K")):
        m = response_metrics(trajs[key])
        t, w = np.asarray(trajs[key].t), np.abs(np.asarray(trajs[key].w_tip))
        late = t >= 2 * tau * (1 - 1e-9)
        tip[case] = ({"peak_m": float(m["peak_tip"]), "peak_time_s": float(t[np.argmax(w)]),
                      "peak_after_2tau_m": float(w[late].max()) if late.any() else None,
                      "settle_s": finite_or_none(m["settle_tip_s"][0]),
                      "energy_m2s": float(m["tip_energy"])} if has_tip else
                     dict.fromkeys(("peak_m", "peak_time_s", "peak_after_2tau_m", "settle_s",
                                    "energy_m2s")))
    out = {
        "settle_s": {c: [finite_or_none(v) for v in metrics[c]["settle_s"]] for c in metrics},
        "peak_y": {c: metrics[c]["peak_y"].tolist() for c in metrics},
        "peak_u_K": metrics["K"]["peak_u"].tolist(),
        "control_energy_K": float(metrics["K"]["control_energy"]),
        "tip_energy": {c: float(metrics[c]["tip_energy"]) if has_tip else None
                       for c in metrics},
        "tip": tip,
        "tip_energy_cut": (1.0 - tip["K"]["energy_m2s"] / tip["open"]["energy_m2s"]
                           if has_tip and tip["open"]["energy_m2s"] > 0 else None),
        "horizon_s": n_periods * tau, "substeps": substeps, "r0": r0,
        "rho_full_order": (None if full_order is None else
                           full_order_spectral_radius(full_order, design.K, tau, N)),
        "n_states_full_order": (None if full_order is None
                                else int(full_order.A.shape[0])),
    }
    return out, trajs


def design_config(config: Config, *, n_periods: int | None = None,
                  max_periods: int = 20_000, substeps: int = 4,
                  saturate: bool | float = False, weights=None, r0: float | None = None,
                  with_certificate: bool = False, progress=None):
    """Model, certified POF design and closed-loop results of one configuration.

    The design goes through :func:`jbeam.design.certify.certify` (the one definition of
    certified); the returned design carries the gain it proposes. ``results`` has the
    SPEC §9 keys, ``"certified"``, ``"reasons"``, ``"certification"`` (the
    certificate's numbers), the tip numbers of :func:`closed_loop_results` and
    ``"poles_z"`` (:func:`closed_loop_poles` as ``[re, im]`` pairs). The simulated
    impulse is ``r0`` (default ``config.disturbance_impulse``).

    ``saturate``: False (linear drive only), True (also simulate the K loop with every
    held voltage clipped at ``config.voltage_limit``) or a limit in V. The saturated run
    adds ``results["saturation"]`` (:func:`jbeam.control.simulate.saturation_summary`) and
    ``trajs["K_saturated"]``.

    ``progress``: optional callable taking one line of text, called as each stage starts
    (model, design and certification, simulations) and, within the design, as its slow
    steps start and end (the gain solver's L-BFGS batch, each start's exact-limit step
    by round and barrier stage: :func:`jbeam.design.certify.certify`); those detail
    lines begin with :data:`DETAIL` (two spaces) - the CLI prints every line on stderr.

    Returns:
        ``(results, design, trajectories)``, plus the
        :class:`~jbeam.design.certify.CertifiedDesign` with ``with_certificate=True``.

    Raises:
        JBeamError: the design step itself failed (no G or no K).
    """
    say = progress or (lambda text: None)
    say("FE model and modes (reduced and full order)")
    ss, full = DesignProblem.models(config)
    route = ("gain solver from K = 0 and the LMI gain" if config.control.gain == "optimal"
             else "the LMI gain")
    say(f"POF design and certification ({route}, exact voltage limit on every arrival "
        "phase, full-order check, Lyapunov certificate)")
    problem = DesignProblem.for_config(config, weights=weights, ss=ss)
    cd = problem.certify(config, models=(ss, full),
                         progress=None if progress is None else
                         (lambda text: progress(DETAIL + text)))
    if cd.design is None:
        raise DesignFailedError(cd.error)
    design = cd.proposed_design()
    r0 = float(config.disturbance_impulse) if r0 is None else float(r0)
    say("closed-loop simulations: open loop, G, K")
    results, trajs = closed_loop_results(design, n_periods=n_periods,
                                         max_periods=max_periods, substeps=substeps,
                                         full_order=full, r0=r0)
    results["peak_tip_m"] = {c: results["tip"][c]["peak_m"] for c in ("open", "G", "K")}
    results["poles_z"] = {k: [[float(z.real), float(z.imag)] for z in v]
                          for k, v in closed_loop_poles(design, full).items()}
    results.update({"certified": cd.certified, "reasons": list(cd.reasons),
                    "certification": cd.summary(), "impulse_Ns": r0,
                    "voltage_limit_V": float(config.voltage_limit),
                    "over_voltage_limit": bool(max(results["peak_u_K"])
                                               > float(config.voltage_limit))})
    # --- saturated drive (issue 11 item 3; owned by jbeam.control.simulate) ---------------------
    if saturate:
        limit = float(config.voltage_limit) if saturate is True else float(saturate)
        results["saturation"], trajs["K_saturated"], _ = saturation_summary(
            design.ss, jnp.asarray(design.K), design.tau, N=design.N,
            n_periods=round(results["horizon_s"] / design.tau), voltage_limit=limit,
            substeps=substeps, r0=results["r0"])
    # --- end saturated drive -----------------------------------------------------------
    res = {**design.summary(), **results}
    return (res, design, trajs, cd) if with_certificate else (res, design, trajs)
