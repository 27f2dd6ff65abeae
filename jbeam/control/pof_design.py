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

from jbeam.control.discretise import (
    SampledSystems,
    check_observable,
    controllability_index,
    modal_sampled_systems,
)
from jbeam.control.injection import (
    default_free_vectors,
    eigenstructure_gain,
    full_pole_set,
    injection_poles,
    open_loop_left_vectors,
    robust_injection_gain,
    spectral_radius,
)
from jbeam.control.pof import LmiResult, pof_gain_lmi
from jbeam.errors import SamplingError, check_finite
from jbeam.model.statespace import StateSpace

__all__ = ["PofDesign", "coupled_modes", "undesignable_reason", "designed_modes",
           "delta_controllability_index",
           "placeable_modes", "design_pof", "restrict_modes", "FAST_DECAY", "VANISHED_DECAY"]

#: a mode that decays by more than this factor within tau is a *fast stable mode*
#: (PITFALLS 16): its poles are not moved - it keeps its open-loop pole in the placement
FAST_DECAY = 1e-3
#: below this decay within tau the sampled pole pair is numerically 0 (and coincident):
#: such a mode, like an overdamped one, is left out of the placement (zero rows of G).
#: It sits above the observability test's tolerance (``check_observable``, rtol 1e-8):
#: a mode decaying by 1e-10..1e-8 within tau was placed and then failed that test
#: (tau = 8 ms on the paper's beam: "mode 3 is not observable")
VANISHED_DECAY = 1e-7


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


def _restrict_systems(sy: SampledSystems, states, tau) -> SampledSystems:
    rows = lambda M: jnp.asarray(np.asarray(M)[states])
    return SampledSystems(Phi_tau=rows(sy.Phi_tau)[:, states], Gamma_tau=rows(sy.Gamma_tau),
                          Phi=rows(sy.Phi)[:, states], Gamma=rows(sy.Gamma),
                          Gamma_N=rows(sy.Gamma_N), tau=tau)


def placeable_modes(ss: StateSpace, tau: float) -> np.ndarray:
    """(r,) bool: modes that take part in the pole placement - coupled (reached and
    seen), underdamped and not vanished within tau (``exp(-zeta omega tau) >
    VANISHED_DECAY``). The others get zero rows of G and keep their open-loop poles."""
    reached, seen = coupled_modes(ss)
    zeta, omega = np.asarray(ss.zeta), np.asarray(ss.omega)
    return reached & seen & (zeta < 1) & (zeta * omega * tau < -np.log(VANISHED_DECAY))


def delta_controllability_index(ss: StateSpace, tau: float, N: int) -> int:
    """Controllability index nu of the delta system (Delta = tau / N) restricted to the
    modes an actuator reaches (host); ``N >= nu`` is needed for ``Gamma_N K = G``."""
    reached, _ = coupled_modes(ss)
    r = ss.omega.shape[0]
    sy = modal_sampled_systems(ss.omega, ss.zeta, ss.B[r:], tau, int(N))
    states = np.concatenate([np.flatnonzero(reached), r + np.flatnonzero(reached)])
    sub = _restrict_systems(sy, states, tau)
    return controllability_index(np.asarray(sub.Phi), np.asarray(sub.Gamma))


def designed_modes(ss: StateSpace, tau: float) -> np.ndarray:
    """(r,) bool: the modes whose poles a design moves - placeable and slow
    (``exp(-zeta omega tau) > FAST_DECAY``). Placeable modes that are not designed keep
    their open-loop poles in the placement (host)."""
    zeta, omega = np.asarray(ss.zeta), np.asarray(ss.omega)
    return placeable_modes(ss, tau) & (zeta * omega * tau < -np.log(FAST_DECAY))


def undesignable_reason(ss: StateSpace, tau: float, *,
                        decay: float = VANISHED_DECAY, tau_name: str = "tau") -> str | None:
    """Why no retained mode of ``ss`` can be designed at ``tau`` (one line naming the
    cause and what to change), or None when some mode is coupled, underdamped and decays
    by less than ``decay`` within ``tau`` (:data:`VANISHED_DECAY`: placeable;
    :data:`FAST_DECAY`: designable)."""
    reached, seen = coupled_modes(ss)
    zeta, omega = np.asarray(ss.zeta), np.asarray(ss.omega)
    if (reached & seen & (zeta < 1) & (zeta * omega * tau < -np.log(decay))).any():
        return None
    return _why_nothing_placeable(reached, seen, zeta, omega, tau, decay, tau_name)


def _why_nothing_placeable(reached, seen, zeta, omega, tau, decay=VANISHED_DECAY,
                           tau_name="tau") -> str:
    """The reason no retained mode can be placed, with what to change (one line)."""
    hz = omega / (2 * np.pi)
    modes = ", ".join(f"{h:.4g} Hz" for h in hz)
    if not reached.any() or not seen.any() or not (reached & seen).any():
        who = ("no retained mode is reached by an actuator" if not reached.any() else
               "no retained mode is seen by a sensor" if not seen.any() else
               "no retained mode is both reached by an actuator and seen by a sensor")
        return f"{who} (modes at {modes}): move the patches or check [piezo].d15"
    c = reached & seen
    zs = ", ".join(f"{z:.3g}" for z in zeta)
    if not (c & (zeta < 1)).any():
        return (f"every coupled mode is overdamped (damping ratios {zs} at {modes}; "
                "Rayleigh damping alpha/(2 omega) + beta omega/2 >= 1): nothing oscillates "
                "to control - lower [damping].beta/alpha, or check the stiffness and "
                "thickness values and their units")
    i = int(np.argmin(np.where(c & (zeta < 1), zeta * omega, np.inf)))
    t_max = -np.log(decay) / (zeta[i] * omega[i])
    return (f"every coupled mode decays by more than {1 / decay:.3g}x within {tau_name} = "
            f"{tau:g} s (the slowest, mode {i + 1} at {hz[i]:.4g} Hz with zeta = "
            f"{zeta[i]:.3g}, by exp(-{zeta[i] * omega[i] * tau:.3g})): the samples see "
            f"nothing to control - sample at a fraction of mode {i + 1}'s period "
            f"{1 / hz[i]:.3g} s ([control].tau; the paper: 4 ms for 62.6 Hz), at least well "
            f"below {t_max:.3g} s")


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


def _mode_states(modes, r: int) -> np.ndarray:
    """The state indices ``(g, gdot)`` of the modes ``modes`` ((r,) bool)."""
    return np.concatenate([np.flatnonzero(modes), r + np.flatnonzero(modes)])


def _checked_targets(ss: StateSpace, tau, N, target_damping, gain, frequency_ratio):
    """Validate :func:`design_pof`'s arguments; returns the (r,) damping targets and
    frequency ratios as float arrays (the ratios default to 1).

    Raises:
        SamplingError: a bad tau or N. ValueError: a bad gain, targets or ratios.
        NonFiniteError: A, B or C with NaN or inf entries.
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
    ratio = np.ones(r) if frequency_ratio is None else np.asarray(frequency_ratio, float)
    if ratio.shape != (r,) or not np.all(ratio > 0):
        raise ValueError(f"frequency_ratio={ratio.tolist()}: needs {r} entries > 0")
    return zeta_t, ratio


def _moved_modes(ss: StateSpace, tau: float, designed, coupled) -> np.ndarray:
    """(r,) bool: the modes whose poles the design moves - ``designed`` (flags or
    0-based indices) or, without it, :func:`designed_modes`.

    Raises:
        ValueError: ``designed`` of the wrong length.
        SamplingError: a designed mode that is not placeable (``coupled``).
    """
    if designed is None:
        return designed_modes(ss, tau)
    r = ss.A.shape[0] // 2
    designed = np.asarray(designed)
    moved = designed if designed.dtype == bool else np.isin(np.arange(r), designed)
    if moved.shape != (r,):
        raise ValueError(f"designed={designed.tolist()}: needs {r} flags or indices")
    bad = np.flatnonzero(moved & ~coupled)
    if bad.size:
        hz = np.asarray(ss.omega) / (2 * np.pi)
        raise SamplingError(f"designed mode {bad[0] + 1} ({hz[bad[0]]:.4g} Hz) cannot be "
                            "placed: it must be reached by an actuator, seen by a sensor, "
                            "underdamped and not vanish within tau")
    return moved


def _open_loop_notes(ss: StateSpace, tau: float, coupled, moved) -> list[str]:
    """One note per mode that keeps its open-loop pole, saying why: placeable but not
    moved, uncoupled (stable), or overdamped / gone within tau.

    Raises:
        SamplingError: an uncoupled mode that is unstable.
    """
    reached, seen = coupled_modes(ss)
    zeta_open, omega = np.asarray(ss.zeta), np.asarray(ss.omega)
    hz = omega / (2 * np.pi)
    notes = []
    for i in np.flatnonzero(coupled & ~moved):
        decay = np.exp(-zeta_open[i] * omega[i] * tau)
        notes.append(f"mode {i + 1} ({hz[i]:.4g} Hz, zeta = {zeta_open[i]:.3g}) keeps its "
                     f"open-loop pole" + (f": a fast stable mode, it decays by a factor "
                                          f"{decay:.2g} within tau = {tau:g} s"
                                          if decay < FAST_DECAY else ""))
    for i in np.flatnonzero(~coupled):
        if not (reached[i] and seen[i]):
            why = ("no actuator reaches it" if not reached[i] else "") + \
                  (" and " if not reached[i] and not seen[i] else "") + \
                  ("no sensor sees it" if not seen[i] else "")
            if not zeta_open[i] > 0:
                raise SamplingError(f"mode {i + 1} ({hz[i]:.4g} Hz) is unstable and "
                                    f"uncoupled ({why}): no output feedback can stabilise it")
            notes.append(f"mode {i + 1} ({hz[i]:.4g} Hz) is uncoupled ({why}); it is stable "
                         f"(zeta = {zeta_open[i]:.3g}), so the design is done on the other "
                         "modes and it stays open loop")
        else:
            decay = np.exp(-zeta_open[i] * omega[i] * tau)
            kind = "overdamped" if zeta_open[i] >= 1 else f"gone (decays by {decay:.2g})"
            notes.append(f"mode {i + 1} ({hz[i]:.4g} Hz, zeta = {zeta_open[i]:.3g}) is a fast "
                         f"stable mode, {kind} within tau = {tau:g} s: it is left out of the "
                         "placement (zero rows of G) and keeps its open-loop pole")
    return notes


def _checked_sampled_systems(ss: StateSpace, sub: StateSpace, tau: float, N: int,
                             coupled, reached):
    """The sampled systems of all modes, of the placed (``coupled``) and of the
    ``reached`` modes, and nu, after the ``N >= nu`` and observability tests.

    Modal A is block diagonal, so a set of modes' sampled systems is a restriction:
    "coupled" (placeable) modes get poles; every *reached* mode enters Gamma_N K = G (an
    overdamped or vanished mode is reached: K must not drive it, so its zero rows of G
    are realised too).

    Returns:
        ``(full_sys, sys_c, sys_r, nu)``.

    Raises:
        SamplingError: N < nu, or ``(Phi_tau, C)`` of the placed modes not observable.
    """
    r = ss.A.shape[0] // 2
    full_sys = modal_sampled_systems(ss.omega, ss.zeta, ss.B[r:], tau, int(N))
    sys_c = _restrict_systems(full_sys, _mode_states(coupled, r), tau)
    sys_r = _restrict_systems(full_sys, _mode_states(reached, r), tau)
    nu = controllability_index(np.asarray(sys_r.Phi), np.asarray(sys_r.Gamma))
    if N < nu:
        raise SamplingError(f"N={N} is below the controllability index nu={nu} of the delta "
                            f"system: Gamma_N K = G is not solvable for every G; use N >= {nu}")
    check_observable(np.asarray(sys_c.Phi_tau), np.asarray(sub.C), np.asarray(sub.omega),
                     tau)
    return full_sys, sys_c, sys_r, nu


def _placed_gain(gain: str, sys_c: SampledSystems, sub: StateSpace, tau: float, zeta_t,
                 ratio):
    """The injection poles of the placed modes ``sub`` and their gain G_c (robust or
    parametric); ``zeta_t`` and ``ratio`` are those modes' targets. Returns
    ``(poles, G_c)``."""
    upper = np.asarray(injection_poles(sub.omega, sub.zeta, zeta_t, tau, ratio))
    poles = full_pole_set(upper)
    if gain == "robust":
        return poles, robust_injection_gain(np.asarray(sys_c.Phi_tau), np.asarray(sub.C),
                                            poles)
    r_c = sub.omega.shape[0]
    # a kept open-loop pole: its left eigenvector, f_i = 0 (G leaves it alone)
    kept_c = (zeta_t <= np.asarray(sub.zeta)) & (ratio == 1)
    G_c = np.asarray(eigenstructure_gain(
        sys_c.Phi_tau, sub.C, jnp.asarray(upper), default_free_vectors(sub.C, r_c),
        keep=kept_c,
        kept_vectors=open_loop_left_vectors(sub.omega, sub.zeta)))
    return poles, G_c


def _kept_note(kept) -> str:
    """The note for the moved modes ``kept`` (0-based) whose targets G meets by keeping
    their open-loop poles - about G only: the POF gain K (the LMI's fit of G, or the gain
    optimized on the cost) has poles of its own."""
    one = kept.size == 1
    return (("mode " if one else "modes ") + ", ".join(str(i + 1) for i in kept)
            + (" already has" if one else " already have") + " more damping than "
            + ("its target" if one else "their targets") + ": for the ideal "
            "injection G " + ("its" if one else "their") + " open-loop poles are "
            "kept (G leaves " + ("it" if one else "them") + " where "
            + ("it is" if one else "they are") + "); the gain K has poles of its "
            "own (rho K, the pole map)")


def design_pof(ss: StateSpace, tau: float, N: int, target_damping, *,
               gain: str = "robust", frequency_ratio=None, designed=None,
               **lmi_options) -> PofDesign:
    """Design G and K for ``ss`` sampled at ``tau`` with ``N`` sub-intervals.

    Args:
        ss: modal state space (states ``(g, gdot)``).
        tau: output-sampling interval [s] > 0.
        N: sub-intervals (>= the controllability index nu).
        target_damping: (r,) damping targets of the injection poles, in (0, 1).
        gain: ``"robust"`` (``place_poles``) or ``"parametric"`` (the JAX route with the
            default free vectors).
        frequency_ratio: (r,) pole frequency over the open-loop frequency (default 1).
        designed: (r,) bool or 0-based indices of the modes whose poles are moved
            (default :func:`designed_modes`); the others keep their open-loop poles.
        **lmi_options: passed to :func:`jbeam.control.pof.pof_gain_lmi`.

    Raises:
        SamplingError: N < nu, an unobservable tau, or an uncoupled *unstable* mode.
        PoleError, DesignInfeasibleError: from the G and K steps.
    """
    zeta_t, ratio = _checked_targets(ss, tau, N, target_damping, gain, frequency_ratio)
    r = ss.A.shape[0] // 2
    reached, seen = coupled_modes(ss)
    zeta_open = np.asarray(ss.zeta)
    coupled = placeable_modes(ss, tau)
    moved = _moved_modes(ss, tau, designed, coupled)
    # a mode that is not moved keeps its open-loop pole: target = open loop, ratio 1
    zeta_t = np.where(moved, zeta_t, 0.0)
    ratio = np.where(moved, ratio, 1.0)
    notes = _open_loop_notes(ss, tau, coupled, moved)
    if not np.any(coupled):
        raise SamplingError(_why_nothing_placeable(reached, seen, zeta_open,
                                                   np.asarray(ss.omega), tau))
    sub = restrict_modes(ss, coupled)
    full_sys, sys_c, sys_r, nu = _checked_sampled_systems(ss, sub, tau, N, coupled, reached)
    poles, G_c = _placed_gain(gain, sys_c, sub, tau, zeta_t[coupled], ratio[coupled])
    G = np.zeros((2 * r, ss.C.shape[0]))
    G[_mode_states(coupled, r)] = G_c
    Phi_tau, Gamma_N, C = (np.asarray(a) for a in (full_sys.Phi_tau, full_sys.Gamma_N, ss.C))
    rho_G = spectral_radius(Phi_tau + G @ C)
    states_r = _mode_states(reached, r)
    lmi_r = pof_gain_lmi(np.asarray(sys_r.Phi_tau), np.asarray(sys_r.Gamma_N), G[states_r],
                         np.asarray(ss.C)[:, states_r], **lmi_options)
    rho_K = spectral_radius(Phi_tau + Gamma_N @ lmi_r.K @ C)
    lmi = dataclasses.replace(lmi_r, rho_K=rho_K)
    kept = np.flatnonzero(moved & (zeta_t <= zeta_open) & (ratio == 1))
    if kept.size:
        notes.append(_kept_note(kept))
    return PofDesign(ss=ss, tau=float(tau), N=int(N), systems=full_sys, coupled=coupled,
                     nu=nu, poles=poles, G=G, rho_G=rho_G, lmi=lmi, notes=tuple(notes))
