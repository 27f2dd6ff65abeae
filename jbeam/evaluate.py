"""A certified design's closed-loop numbers: the three cases of SPEC §8 and spillover.

Host-side glue between :mod:`jbeam.design` and :mod:`jbeam.simulate`: it simulates the
open loop, the ideal output injection G and the POF gain K, computes the metrics, and
closes the POF loop around the full-order FE model.
"""

from __future__ import annotations

import math

import jax.numpy as jnp
import numpy as np

from jbeam.config import Config
from jbeam.design import PofDesign
from jbeam.discretise import modal_sampled_systems
from jbeam.errors import DesignFailedError, check_finite
from jbeam.injection import spectral_radius
from jbeam.modal import check_mode_separation, modal_model
from jbeam.simulate import (
    Trajectory,
    response_metrics,
    saturation_summary,
    simulate_injection,
    simulate_pof,
)
from jbeam.statespace import StateSpace, build_model, state_space

__all__ = ["default_periods", "closed_loop_results", "design_config",
           "full_order_spectral_radius"]


def default_periods(ss: StateSpace, tau: float, *, max_periods: int = 20_000) -> int:
    """Enough tau periods for the slowest open-loop mode to settle to 2 % (x 1.3)."""
    decay = float(np.min(np.asarray(ss.zeta) * np.asarray(ss.omega)))
    horizon = 1.3 * math.log(50.0) / max(decay, 1e-12)
    return int(min(max_periods, max(50, math.ceil(horizon / tau))))


def full_order_spectral_radius(full: StateSpace, K, tau: float, N: int) -> float:
    """rho(Phi_tau + Gamma_N K C) of the POF loop closed around the full-order model."""
    r = full.omega.shape[0]          # modal: the closed form (expm can NaN at 48 states)
    sy = modal_sampled_systems(full.omega, full.zeta, full.B[r:], tau, N)
    M = np.asarray(sy.Phi_tau) + np.asarray(sy.Gamma_N) @ np.asarray(K) @ np.asarray(full.C)
    check_finite("full-order closed loop", M)
    return spectral_radius(M)


def closed_loop_results(design: PofDesign, *, n_periods: int | None = None,
                        max_periods: int = 20_000, substeps: int = 4, r0: float = 1.0,
                        full_order: StateSpace | None = None
                        ) -> tuple[dict, dict[str, Trajectory]]:
    """Simulate open loop, G and K for ``design``; return (results dict, trajectories).

    ``n_periods`` defaults to :func:`default_periods` capped at ``max_periods``.
    The dict has the SPEC §9 keys (``settle_s``, ``peak_y``, ``peak_u_K``,
    ``rho_full_order``) plus energies, the horizon and ``substeps``.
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
    out = {
        "settle_s": {c: metrics[c]["settle_s"].tolist() for c in trajs},
        "peak_y": {c: metrics[c]["peak_y"].tolist() for c in trajs},
        "peak_u_K": metrics["K"]["peak_u"].tolist(),
        "control_energy_K": float(metrics["K"]["control_energy"]),
        "tip_energy": {c: float(metrics[c]["tip_energy"]) for c in trajs},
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
                  with_certificate: bool = False):
    """Model, certified POF design and closed-loop results of one configuration.

    The design goes through :func:`jbeam.certify.certify` (the one definition of
    certified); the returned design carries the gain it proposes. ``results`` has the
    SPEC §9 keys, ``"certified"``, ``"reasons"`` and ``"certification"`` (the
    certificate's numbers). The simulated impulse is ``r0`` (default
    ``config.disturbance_impulse``).

    ``saturate``: False (linear drive only), True (also simulate the K loop with every
    held voltage clipped at ``config.voltage_limit``) or a limit in V. The saturated run
    adds ``results["saturation"]`` (:func:`jbeam.simulate.saturation_summary`) and
    ``trajs["K_saturated"]``.

    Returns:
        ``(results, design, trajectories)``, plus the
        :class:`~jbeam.certify.CertifiedDesign` with ``with_certificate=True``.

    Raises:
        JBeamError: the design step itself failed (no G or no K).
    """
    from jbeam.certify import certify

    assembly, modal, ss = build_model(config)
    check_mode_separation(modal)
    full = state_space(assembly, modal_model(assembly, None), config.rayleigh_alpha,
                       config.rayleigh_beta)
    cd = certify(config, weights, models=(ss, full))
    if cd.design is None:
        raise DesignFailedError(cd.error)
    design = cd.proposed_design()
    r0 = float(config.disturbance_impulse) if r0 is None else float(r0)
    results, trajs = closed_loop_results(design, n_periods=n_periods,
                                         max_periods=max_periods, substeps=substeps,
                                         full_order=full, r0=r0)
    results["peak_tip_m"] = {c: float(np.max(np.abs(np.asarray(t.w_tip))))
                             for c, t in trajs.items()}
    results.update({"certified": cd.certified, "reasons": list(cd.reasons),
                    "certification": cd.summary(), "impulse_Ns": r0,
                    "voltage_limit_V": float(config.voltage_limit),
                    "over_voltage_limit": bool(max(results["peak_u_K"])
                                               > float(config.voltage_limit))})
    # --- saturated drive (issue 11 item 3; owned by jbeam.simulate) ---------------------
    if saturate:
        limit = float(config.voltage_limit) if saturate is True else float(saturate)
        results["saturation"], trajs["K_saturated"], _ = saturation_summary(
            design.ss, jnp.asarray(design.K), design.tau, N=design.N,
            n_periods=round(results["horizon_s"] / design.tau), voltage_limit=limit,
            substeps=substeps, r0=results["r0"])
    # --- end saturated drive -----------------------------------------------------------
    res = {**design.summary(), **results}
    return (res, design, trajs, cd) if with_certificate else (res, design, trajs)
