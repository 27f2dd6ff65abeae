"""One configuration to a certified POF design (host-side orchestration of SPEC §7).

Flow: state space -> (drop stable modes that no input reaches or no output sees) ->
tau/delta systems -> controllability index nu (``N >= nu``) -> observability of
``(Phi_tau, C)`` -> injection poles -> G (robust or parametric) -> K by the LMI ->
realised spectral radius. Everything returned is NumPy.
"""

from __future__ import annotations

import dataclasses

import jax.numpy as jnp
import numpy as np

from jbeam.discretise import (
    SampledSystems,
    check_observable,
    controllability_index,
    sampled_systems,
)
from jbeam.errors import SamplingError, check_finite
from jbeam.injection import (
    full_pole_set,
    injection_poles,
    parametric_injection_gain,
    robust_injection_gain,
    spectral_radius,
)
from jbeam.pof import LmiResult, pof_gain_lmi
from jbeam.statespace import StateSpace

__all__ = ["PofDesign", "coupled_modes", "design_pof", "restrict_modes"]


@dataclasses.dataclass(frozen=True)
class PofDesign:
    """A certified periodic-output-feedback design (NumPy arrays).

    Attributes:
        ss: the (full-r) modal state space the design is for.
        tau: output-sampling interval [s]; N: sub-intervals.
        systems: tau/delta systems of ``ss`` (all modes).
        coupled: (r,) bool - modes the design acts on (reachable and visible).
        nu: controllability index of the (coupled) delta system.
        poles: (2 r_c,) injection poles of the coupled modes.
        G: (n, p) output-injection gain (zero rows for uncoupled modes).
        rho_G: spectral radius of ``Phi_tau + G C``.
        lmi: the LMI result (K, status, timing, norms, rho_K).
        notes: what was done that a reader should know.
    """

    ss: StateSpace
    tau: float
    N: int
    systems: SampledSystems
    coupled: np.ndarray
    nu: int
    poles: np.ndarray
    G: np.ndarray
    rho_G: float
    lmi: LmiResult
    notes: tuple[str, ...]

    @property
    def K(self) -> np.ndarray:
        return self.lmi.K

    def summary(self) -> dict:
        """The design keys of ``results.json`` (SPEC §9)."""
        eig_A = np.linalg.eigvals(np.asarray(self.ss.A))
        eig_A = eig_A[np.lexsort((eig_A.imag, np.abs(eig_A)))]
        return {
            "freqs_hz": (np.asarray(self.ss.omega) / (2 * np.pi)).tolist(),
            "eig_A": [[float(z.real), float(z.imag)] for z in eig_A],
            "nu": int(self.nu), "tau": float(self.tau), "N": int(self.N),
            "rho_G": float(self.rho_G), "rho_K": float(self.lmi.rho_K),
            "norm_K": float(self.lmi.norm_K), "lmi_status": self.lmi.status,
            "lmi_solver": self.lmi.solver, "lmi_seconds": float(self.lmi.seconds),
            "lmi_residual": float(self.lmi.residual_norm),
            "coupled_modes": [int(i) + 1 for i in np.flatnonzero(self.coupled)],
            "notes": list(self.notes),
        }


def coupled_modes(ss: StateSpace, *, rtol: float = 1e-9):
    """Per mode: (reached by some input, seen by some output), as two (r,) bool arrays."""
    B, C = np.asarray(ss.B), np.asarray(ss.C)
    r = B.shape[0] // 2
    b_rows = np.linalg.norm(B[r:], axis=1)
    c_cols = np.linalg.norm(C[:, :r], axis=0) + np.linalg.norm(C[:, r:], axis=0)
    reached = b_rows > rtol * max(b_rows.max(), 1e-300)
    seen = c_cols > rtol * max(c_cols.max(), 1e-300)
    return reached, seen


def restrict_modes(ss: StateSpace, keep) -> StateSpace:
    """The modal state space restricted to the modes ``keep`` (bool (r,) or indices)."""
    r = ss.A.shape[0] // 2
    keep = np.asarray(keep)
    idx = np.flatnonzero(keep) if keep.dtype == bool else keep.astype(int)
    states = np.concatenate([idx, r + idx])

    def take(M, rows=True, cols=True):
        M = np.asarray(M)
        M = M[states] if rows else M
        return jnp.asarray(M[:, states] if cols else M)

    return StateSpace(A=take(ss.A), B=take(ss.B, cols=False), C=take(ss.C, rows=False),
                      D=jnp.asarray(ss.D), E=take(ss.E, cols=False),
                      C_tip=take(ss.C_tip, rows=False), omega=jnp.asarray(ss.omega)[idx],
                      zeta=jnp.asarray(ss.zeta)[idx])


def design_pof(ss: StateSpace, tau: float, N: int, target_damping, *,
               gain: str = "robust", **lmi_options) -> PofDesign:
    """Design G and K for ``ss`` sampled at ``tau`` with ``N`` sub-intervals.

    Args:
        ss: modal state space (states ``(g, gdot)``).
        tau: output-sampling interval [s] > 0.
        N: sub-intervals (>= the controllability index nu).
        target_damping: (r,) damping targets of the injection poles, in (0, 1).
        gain: ``"robust"`` (``place_poles``) or ``"parametric"`` (the JAX route with the
            default free vectors).
        **lmi_options: passed to :func:`jbeam.pof.pof_gain_lmi`.

    Raises:
        SamplingError: N < nu, an unobservable tau, or an uncoupled *unstable* mode.
        PoleError, DesignInfeasibleError: from the G and K steps.
    """
    if not (isinstance(tau, (int, float)) and tau > 0 and np.isfinite(tau)):
        raise SamplingError(f"tau={tau!r}: must be a finite number of seconds > 0")
    if isinstance(N, bool) or not isinstance(N, (int, np.integer)) or N < 1:
        raise SamplingError(f"N={N!r}: must be an integer >= 1")
    if gain not in ("robust", "parametric"):
        raise ValueError(f"gain={gain!r}: must be 'robust' or 'parametric'")
    for name in ("A", "B", "C"):
        check_finite(name, getattr(ss, name))
    zeta_t = np.asarray(target_damping, dtype=float)
    r = ss.A.shape[0] // 2
    if zeta_t.shape != (r,) or np.any(zeta_t <= 0) or np.any(zeta_t >= 1):
        raise ValueError(f"target_damping={zeta_t.tolist()}: needs {r} entries in (0, 1)")

    notes = []
    reached, seen = coupled_modes(ss)
    coupled = reached & seen
    zeta_open = np.asarray(ss.zeta)
    for i in np.flatnonzero(~coupled):
        why = ("no actuator reaches it" if not reached[i] else "") + \
              (" and " if not reached[i] and not seen[i] else "") + \
              ("no sensor sees it" if not seen[i] else "")
        if not zeta_open[i] > 0:
            raise SamplingError(f"mode {i + 1} ({float(ss.omega[i]) / (2 * np.pi):.4g} Hz) "
                                f"is unstable and uncoupled ({why}): no output feedback "
                                "can stabilise it")
        notes.append(f"mode {i + 1} ({float(ss.omega[i]) / (2 * np.pi):.4g} Hz) is "
                     f"uncoupled ({why}); it is stable (zeta = {zeta_open[i]:.3g}), so the "
                     "design is done on the coupled modes and it stays open loop")
    if not np.any(coupled):
        raise SamplingError("no mode is both reached by an actuator and seen by a sensor")
    sub = restrict_modes(ss, coupled)
    full_sys = sampled_systems(ss.A, ss.B, tau, int(N))
    # modal A is block diagonal, so the coupled modes' sampled systems are a restriction
    states = np.concatenate([np.flatnonzero(coupled), r + np.flatnonzero(coupled)])
    rows = lambda M: jnp.asarray(np.asarray(M)[states])
    sys_c = SampledSystems(Phi_tau=rows(full_sys.Phi_tau)[:, states],
                           Gamma_tau=rows(full_sys.Gamma_tau), Phi=rows(full_sys.Phi)[:, states],
                           Gamma=rows(full_sys.Gamma), Gamma_N=rows(full_sys.Gamma_N), tau=tau)
    nu = controllability_index(np.asarray(sys_c.Phi), np.asarray(sys_c.Gamma))
    if N < nu:
        raise SamplingError(f"N={N} is below the controllability index nu={nu} of the delta "
                            f"system: Gamma_N K = G is not solvable for every G; use N >= {nu}")
    check_observable(np.asarray(sys_c.Phi_tau), np.asarray(sub.C), np.asarray(sub.omega),
                     tau)

    upper = np.asarray(injection_poles(sub.omega, sub.zeta, zeta_t[coupled], tau))
    poles = full_pole_set(upper)
    if gain == "robust":
        G_c = robust_injection_gain(np.asarray(sys_c.Phi_tau), np.asarray(sub.C), poles)
    else:
        G_c = np.asarray(parametric_injection_gain(
            sys_c.Phi_tau, sub.C, sub.omega, sub.zeta, jnp.asarray(zeta_t[coupled]), tau))
    G = np.zeros((2 * r, ss.C.shape[0]))
    G[states] = G_c
    Phi_tau, Gamma_N, C = (np.asarray(a) for a in (full_sys.Phi_tau, full_sys.Gamma_N, ss.C))
    rho_G = spectral_radius(Phi_tau + G @ C)
    lmi_c = pof_gain_lmi(np.asarray(sys_c.Phi_tau), np.asarray(sys_c.Gamma_N), G_c,
                         np.asarray(sub.C), **lmi_options)
    rho_K = spectral_radius(Phi_tau + Gamma_N @ lmi_c.K @ C)
    lmi = dataclasses.replace(lmi_c, rho_K=rho_K)
    kept = np.flatnonzero(coupled)[zeta_t[coupled] <= zeta_open[coupled]]
    if kept.size:
        notes.append("modes " + ", ".join(str(i + 1) for i in kept) + " already have more "
                     "damping than their target: their open-loop poles are kept")
    return PofDesign(ss=ss, tau=float(tau), N=int(N), systems=full_sys, coupled=coupled,
                     nu=nu, poles=poles, G=G, rho_G=rho_G, lmi=lmi, notes=tuple(notes))
