"""Certification: the one definition of a *certified* design (SPEC §14-16).

:func:`certify` takes one configuration (layout, tau, N, poles) and returns a
:class:`CertifiedDesign`: the LMI design of :func:`jbeam.control.pof_design.design_pof` (G, then K
from ``Gamma_N K ~ G`` in cvxpy, re-verified), optionally refined on the design cost,
and a :class:`Certificate` for the gain actually proposed. Every number is for the tap
of the configuration (``[disturbance]``: impulse, duration, ``timing``); with
``timing = "any"`` (the default) the cost is the expectation over the tap's arrival
time and the voltage is the worst over ``PHASES_CERTIFY`` arrival phases (``theta = 0``,
the tap just before a sample, included). Certified means all of, on the reduced
(design) model *and* on the full-order FE model (every mode; the loop as built, with
the configured sensor amplifier):

1. the design succeeded - G placed, the POF LMI solved and re-verified in NumPy;
2. the loop ``M = Phi_tau + Gamma_N K C`` is Schur stable;
3. the worst-phase peak actuator voltage over the whole response is within
   ``config.voltage_limit`` (the reason names the model, the phase and the voltage);
4. on the design model, a Lyapunov certificate of the quadratic cost
   (:func:`lyapunov_certificate`: built from the exact Lyapunov matrix with a margin
   and verified in NumPy, so that the cost is at most the bound and ``rho(M) < 1``);
   the bound and the exact value are both reported (on the full-order model too, not
   gated there: with its overdamped fast modes the verified bound is loose);
5. on the full-order model, the exact cost (a covariance sum, every term PSD) is below
   the open loop's (the controller helps the beam as built, not only its model).

``jbeam design``, ``jbeam optimize`` and the reproduction call this function.
"""

from __future__ import annotations

import dataclasses
import time
from functools import partial
from types import MappingProxyType

import jax.numpy as jnp
import numpy as np
import scipy.linalg as sl

from jbeam.compilation_cache import quick_jit
from jbeam.config import Config
from jbeam.control.arrival import (
    PHASES_CERTIFY,
    arrival_covariance,
    open_loop_gramian,
    phase_grid,
    tap_state,
)
from jbeam.control.discretise import modal_sampled_systems
from jbeam.control.injection import spectral_radius
from jbeam.control.pof import pof_gain_surrogate
from jbeam.control.pof_design import PofDesign, design_pof
from jbeam.design.objective import (
    LOSS_CAP,
    LossWeights,
    calibrated_weights,
    gain_loss,
    period_cost,
    require_damped,
    tap_starts,
)
from jbeam.errors import JBeamError
from jbeam.model.modal import check_mode_separation
from jbeam.model.statespace import StateSpace, build_model, full_order_state_space

__all__ = ["Certificate", "CertifiedDesign", "LoopCheck", "certify", "certify_gain",
           "MemberCheck", "FamilyCertificate", "certify_family", "with_family",
           "check_loop", "covariance_sum", "lyapunov_certificate", "phase_peaks", "peak_voltages",
           "EXIT_NOT_CERTIFIED", "GAIN_START_WORDS", "SUMMARY_GLOSSARY"]

#: exit status of ``jbeam design`` when its design is not certified (2 = user mistake)
EXIT_NOT_CERTIFIED = 3
#: gains are padded to at least this many blocks at certification
CANONICAL_WIDTH = 16
#: periods of the whole-response voltage scan (:func:`phase_peaks`) per host step
PEAK_BLOCK = 16


#: the gain solver's starts (``gain_starts`` keys, ``optimal (from zero)``) in words
GAIN_START_WORDS = {"zero": "K = 0", "lmi": "the LMI gain", "given": "the optimizer's gain"}

#: what the keys of :meth:`CertifiedDesign.summary` that look alike are (read-only; a copy
#: is written once per file: design.json's ``certification.glossary``, controller.json's
#: ``certificate.glossary``, optimize.json's top-level ``glossary``)
SUMMARY_GLOSSARY = MappingProxyType({
    "loss": "the design cost of the certified gain: terms.quadratic + terms.barrier + "
            "terms.overlap (the voltage limit is a gate here, terms.voltage is not in it)",
    "quadratic_exact": "the quadratic cost (tip + effort, phase-averaged) of the reduced "
                       "loop by an exact covariance sum: reduced.quadratic; loss minus the "
                       "barrier and overlap terms",
    "quadratic_bound": "the verified Lyapunov bound of quadratic_exact (reduced model)",
    "rho_reduced": "the spectral radius of the tau-rate loop Phi_tau + Gamma_N K C on the "
                   "reduced (design) model (= reduced.rho)",
    "rho_full_order": "the same on the full-order FE model (= full_order.rho)",
    "terms.rho": "not a spectral radius: the loss's smooth upper bound "
                 "||M^(2^j)||_F^(1/2^j) on it (the stability barrier's argument), "
                 ">= rho_reduced",
    "gain_starts": "each start of the gain solver: lbfgs_loss / lbfgs_peak_u after its "
                   f"L-BFGS with the limit as a penalty (lbfgs_loss = {LOSS_CAP:g} is the "
                   "loss's cap where terms.rho >= 1, not a cost), then the polish to the "
                   "exact limit; quadratic, peak_voltage_V, rho, feasible (and "
                   "rho_full_order, peak_voltage_full_order_V where the reduced loop "
                   "passed): where the start ended",
})


@dataclasses.dataclass(frozen=True)
class Certificate:
    """What was checked for one gain, and the numbers (host side, floats).

    Attributes:
        certified: every check passed.
        reasons: the failed checks, one line each (empty when certified).
        loss: the design cost of the gain - quadratic (tip + effort) plus the overlap and
            stability terms; the voltage limit is a gate here, not a penalty;
            terms: every term of :func:`jbeam.design.objective.closed_loop_loss`.
        quadratic_bound: ``x_0^T P x_0`` of the verified Lyapunov certificate
            (None if none was found).
        quadratic_exact: the exact quadratic cost (discrete Lyapunov equation).
        rho: spectral radius of the reduced loop; rho_full: of the full-order loop.
        peak_voltage: (m,) worst-phase peak |u| [V] of the reduced (design) loop.
        peak_voltage_full: (m,) the same on the full-order loop (gated).
        voltage_limit: [V]; impulse: the disturbance [N s].
        timing, tap_duration: the tap (``"any"`` or ``"sample"``; half-sine duration [s]).
        phases: arrival phases checked.
        reduced, full_order: :class:`LoopCheck` of each model as a dict (rho, quadratic
            cost and its bound, the open loop's cost, worst-phase peak and its phase).
        family: with a ``[robust]`` model family, :meth:`FamilyCertificate.to_dict` of
            the same gain on every member (its reasons are among ``reasons``).
    """

    certified: bool
    reasons: tuple[str, ...]
    loss: float
    terms: dict
    quadratic_bound: float | None
    quadratic_exact: float
    rho: float
    rho_full: float | None
    peak_voltage: list
    peak_voltage_full: list
    voltage_limit: float
    impulse: float
    timing: str = "any"
    tap_duration: float = 0.0
    phases: int = 1
    reduced: dict | None = None
    full_order: dict | None = None
    family: dict | None = None

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)


@dataclasses.dataclass(frozen=True)
class CertifiedDesign:
    """A configuration's design and the certificate of its proposed gain.

    Attributes:
        config: the configuration certified.
        design: the LMI design (None if the design step failed).
        K: (N m, p) the proposed gain [V/V] (the LMI's or its refinement; None on failure).
        gain: ``"lmi"`` or ``"refined"``.
        certificate: :class:`Certificate` of ``K`` (None on failure).
        surrogate_loss: the loss of the least-norm gain at the same design - what the
            gradient path sees; ``gap = certificate.loss - surrogate_loss``.
        lmi_loss: the loss of the LMI gain (equal to the certified one when gain="lmi").
        error: why the design step failed (None otherwise).
        seconds: wall time [s].
        gain_starts: with the ``"optimal"`` gain route, each start of the gain solver
            (``zero``, ``lmi``, ``given``) and its polished cost, peak and feasibility.
    """

    config: Config
    design: PofDesign | None
    K: np.ndarray | None
    gain: str
    certificate: Certificate | None
    surrogate_loss: float | None
    lmi_loss: float | None
    error: str | None
    seconds: float
    gain_starts: dict | None = None

    @property
    def certified(self) -> bool:
        return self.certificate is not None and self.certificate.certified

    @property
    def loss(self) -> float:
        return self.certificate.loss if self.certificate is not None else float("inf")

    @property
    def reasons(self) -> tuple[str, ...]:
        if self.error is not None:
            return (self.error,)
        return self.certificate.reasons

    def proposed_design(self) -> PofDesign:
        """The LMI design with its gain replaced by the proposed one (for simulation)."""
        return dataclasses.replace(self.design, lmi=dataclasses.replace(
            self.design.lmi, K=np.asarray(self.K), rho_K=self.certificate.rho,
            norm_K=float(np.linalg.norm(self.K, 2))))

    def summary(self, *, glossary: bool = True) -> dict:
        """JSON-ready numbers: certified, reasons, loss and terms, the gap, the checks, and
        with ``glossary`` a copy of :data:`SUMMARY_GLOSSARY` (what the keys a reader could
        confuse are; ``glossary=False`` for a row of a file that writes it once)."""
        out = {"certified": self.certified, "reasons": list(self.reasons),
               "gain": self.gain, "seconds": self.seconds, "gain_starts": self.gain_starts}
        if glossary:
            out["glossary"] = dict(SUMMARY_GLOSSARY)
        if self.certificate is not None:
            c = self.certificate
            out.update({"loss": c.loss, "terms": c.terms, "surrogate_loss": self.surrogate_loss,
                        "lmi_loss": self.lmi_loss,
                        "surrogate_gap": (None if self.surrogate_loss is None
                                          else c.loss - self.surrogate_loss),
                        "quadratic_bound": c.quadratic_bound,
                        "quadratic_exact": c.quadratic_exact, "rho_reduced": c.rho,
                        "rho_full_order": c.rho_full, "peak_voltage_V": c.peak_voltage,
                        "peak_voltage_full_order_V": c.peak_voltage_full,
                        "voltage_limit_V": c.voltage_limit, "impulse_Ns": c.impulse,
                        "timing": c.timing, "tap_duration_s": c.tap_duration,
                        "phases": c.phases, "reduced": c.reduced,
                        "full_order": c.full_order, "family": c.family})
        return out


def _dlyap(M, W):
    """P with ``P = M^T P M + W`` (host; Kronecker for small n, else Bartels-Stewart)."""
    n = M.shape[0]
    if n <= 12:
        X = np.linalg.solve(np.eye(n * n) - np.kron(M.T, M.T), W.reshape(-1)).reshape(n, n)
    else:
        X = sl.solve_discrete_lyapunov(M.T, W)
    return 0.5 * (X + X.T)


def _psd_trace(P, X):
    """``tr(P X)`` for symmetric P and PSD X as a sum of nonnegative terms where P is
    PSD (eigenvalues of P times ``||X^(1/2) v_i||^2``): no cancellation when P spans
    many orders of magnitude. X's round-off negative eigenvalues are clipped to zero,
    which can only raise the value (an upper bound stays one)."""
    lx, vx = np.linalg.eigh(0.5 * (X + X.T))
    L = vx * np.sqrt(np.clip(lx, 0.0, None))
    lp, vp = np.linalg.eigh(0.5 * (P + P.T))
    return float(np.sum(lp * np.sum((L.T @ vp) ** 2, axis=0)))


def covariance_sum(M, X, *, max_doublings: int = 64, rtol: float = 1e-15):
    """``Y = sum_k M^k X M^kT`` (``Y = M Y M^T + X``) by doubling (Smith's iteration):
    every step adds a PSD term, so it is accurate where a Lyapunov solve of a loop
    with a huge gain loses everything to cancellation (host; needs rho(M) < 1)."""
    Y, A = np.array(X, dtype=float), np.array(M, dtype=float)
    for _ in range(max_doublings):
        step = A @ Y @ A.T
        Y = Y + step
        A = A @ A
        if np.abs(step).max() <= rtol * np.abs(Y).max():
            break
    return 0.5 * (Y + Y.T)


def lyapunov_certificate(M, W, X, *, pre: float = 0.0, margin: float = 1e-6
                         ) -> tuple[float | None, float, str]:
    """A verified upper bound on ``pre + E[sum_k x_k^T W x_k]``, ``x_{k+1} = M x_k``, for
    initial states of second moment ``X`` (a vector ``x0`` means ``x0 x0^T``) (host).

    The certificate is built from the exact Lyapunov matrices rather than searched for by
    a conic solver (whose answers failed the NumPy check on badly scaled loops). In the
    coordinates that balance M, with ``P = dlyap(M, W)`` and ``P_I = dlyap(M, I)``,
    ``P_c = (1 + margin) P + eps P_I`` satisfies
    ``P_c - W - M^T P_c M = margin W + eps I > 0`` by construction; it is accepted only
    if NumPy's eigenvalues confirm ``P_c > 0`` and that inequality (then
    ``sum_k x_k^T W x_k <= x_0^T P_c x_0`` for every x_0, and ``rho(M) < 1``). ``eps``
    is chosen so that it adds ``1e-9`` of the cost, or ``1e-13 ||P||`` where round-off
    is larger (raised, with the margin, up to 1e-3 of the cost, until the check passes).
    The exact value is ``pre + tr(W Y)`` with ``Y`` the state covariance summed by
    :func:`covariance_sum`, an independent
    computation the bound must not fall below.

    Returns:
        (bound or None, exact value, status text).
    """
    from jbeam.control.discretise import equilibrate

    M, W = np.asarray(M, dtype=float), np.asarray(W, dtype=float)
    X = np.asarray(X, dtype=float)
    X = np.outer(X, X) if X.ndim == 1 else X
    n = M.shape[0]
    if not spectral_radius(M) < 1:
        return None, float("inf"), "unstable"
    s, Ms, _, _ = equilibrate(M)
    Ws = W / s[:, None] / s[None, :]                   # x = S^-1 xs
    Xs = s[:, None] * X * s[None, :]
    w = np.linalg.norm(Ws, 2)
    if not w > 0:
        return float(pre), float(pre), "zero cost"
    We = Ws / w
    # elementwise: an eigendecomposition of W in these coordinates (scales 1e-15..1e3 on
    # the full-order model) loses the small directions where Y is large
    exact = float(pre + w * np.sum(We * covariance_sum(Ms, Xs)))
    P = _dlyap(Ms, We)
    P_I = _dlyap(Ms, np.eye(n))
    cost, cost_I = _psd_trace(P, Xs), _psd_trace(P_I, Xs)
    floor = 1e-13 * np.linalg.norm(P, 2)              # the round-off of the check itself
    for rel in (1e-9, 1e-7, 1e-5, 1e-3):
        mg = max(margin, rel)
        eps = max(rel * cost / cost_I if cost_I > 0 else rel, floor)
        Pc = (1.0 + mg) * P + eps * P_I
        ok = (np.linalg.eigvalsh(Pc).min() > 0
              and np.linalg.eigvalsh(Pc - We - Ms.T @ Pc @ Ms).min() > 0)
        if ok:
            bound = float(pre + w * np.sum(Pc * Xs))
            return bound, exact, f"verified (margin {mg:g}, eps {rel:g} of the cost)"
    return None, exact, "the Lyapunov inequality fails the NumPy check at margin 1e-3"


def _tail_gauge(M, KC):
    """``(P, g)`` for the tail bound of :func:`phase_peaks`, or None.

    In the coordinates that balance M (``x_s = s * x``, ``M_s = S M S^-1``, as
    :func:`lyapunov_certificate`; a loop with a large gain has ``||M|| ~ 1e3 - 1e6``
    unbalanced, and the check below failed there), ``P_s = dlyap(M_s, I)``
    (``P_s = M_s^T P_s M_s + I``); where NumPy's eigenvalues confirm ``P_s > 0`` and
    ``P_s - M_s^T P_s M_s > 0`` for the computed ``P_s``, ``x^T P x`` with
    ``P = S P_s S`` does not increase along ``x_{k+1} = M x_k``, so every later output
    ``|kc_r M^j x|`` is at most ``g_r sqrt(x^T P x)`` with ``g_r = sqrt(kc_r P^-1 kc_r^T)``
    (Cauchy-Schwarz in the P-norm). None where the check fails (then only the tol test
    stops the scan)."""
    from jbeam.control.discretise import equilibrate

    n = M.shape[0]
    if not np.all(np.isfinite(M)) or not spectral_radius(M) < 1:
        return None
    try:
        s, Ms, _, _ = equilibrate(M)
        s, Ms = np.asarray(s, dtype=float), np.asarray(Ms, dtype=float)
        Ps = _dlyap(Ms, np.eye(n))
        lp = np.linalg.eigvalsh(Ps)
        D = Ps - Ms.T @ Ps @ Ms
        ld = np.linalg.eigvalsh(0.5 * (D + D.T))
        # the check's own round-off is ~1e-15 ||P_s|| ||M_s||^2: demand a margin above it
        if not (np.all(np.isfinite(lp)) and lp.min() > 0
                and ld.min() > 1e-12 * lp.max() * max(1.0, np.linalg.norm(Ms, 2)) ** 2):
            return None
        L = np.linalg.cholesky(Ps)
        g = np.sqrt(np.sum(sl.solve_triangular(L, (KC / s[None, :]).T, lower=True) ** 2,
                           axis=0))
    except (np.linalg.LinAlgError, ValueError):
        return None
    P = s[:, None] * Ps * s[None, :]
    return (P, g) if np.all(np.isfinite(g)) and np.all(np.isfinite(P)) else None


def phase_peaks(M, KC_blocks, starts, *, max_periods: int = 200_000, tol: float = 1e-9,
                block: int = PEAK_BLOCK):
    """(phases, m) peak |u| [V] of ``u_{k,l} = K_l C x_k``, ``x_{k+1} = M x_k``, from
    each start state (rows of ``starts``, (phases, n)), over the whole response (host,
    exact for held voltages). ``KC_blocks``: (N, m, n).

    The scan stops when nothing later can raise a peak: with the verified Lyapunov
    gauge of :func:`_tail_gauge`, every later ``|u|`` of actuator ``a`` from state
    ``x_k`` is at most ``max_l g_{l,a} sqrt(x_k^T P x_k)``; once that bound (times
    ``1 + 1e-9``) is below the peak found so far for every phase and actuator, the peaks
    are final - the maxima of the whole infinite response, not an approximation. Else
    (no verified gauge, a zero peak) it stops when every ``||x|| < tol ||x_start||``,
    or after ``max_periods``. (The gauge stop saves most of the scan of a slowly
    decaying loop: with rho ~ 0.98 - 0.9999 the tol test alone took 1.8 s per call,
    21 s of a 0.30 m beam's certification.)

    The periods are taken ``block`` at a time: ``u_{k+j} = (K C M^j) x_k`` for
    ``j < block`` from one product with the stacked ``K C M^j``, then
    ``x_{k+block} = M^block x_k`` (one Python step per ``block`` periods instead of per
    period; the stop tests run once per block, so up to ``block - 1`` periods more are
    scanned - they cannot raise the peak). Where a power of M is not finite (a
    divergent loop) the periods are taken one at a time.
    """
    X = np.atleast_2d(np.asarray(starts, dtype=float))
    M = np.asarray(M, dtype=float)            # host arithmetic: no JAX dispatch per period
    peak = np.zeros((X.shape[0], KC_blocks.shape[1]))
    n0 = np.linalg.norm(X, axis=1)
    KC = np.asarray(KC_blocks, dtype=float).reshape(-1, X.shape[1])    # (N m, n)
    m = KC_blocks.shape[1]
    b = max(1, min(int(block), int(max_periods)))
    stack, P = [KC], np.eye(M.shape[0])
    for _ in range(b - 1):
        P = P @ M
        stack.append(KC @ P)
    Mb = P @ M                                                       # M^b
    if not (np.all(np.isfinite(Mb)) and all(np.all(np.isfinite(a)) for a in stack)):
        b, stack, Mb = 1, [KC], M
    KCs = np.concatenate(stack).T                                    # (n, b N m)
    gauge = _tail_gauge(M, KC) if max_periods > b else None
    if gauge is not None:
        P_g, g = gauge
        g_a = g.reshape(-1, m).max(axis=0)                           # (m,) over blocks l
    done = 0
    while done < max_periods:
        if max_periods - done < b:                     # the last, partial block
            b = max_periods - done
            KCs = KCs[:, :b * KC.shape[0]]
            Mb = np.linalg.matrix_power(M, b)
        u = np.abs(X @ KCs).reshape(X.shape[0], -1, m).max(axis=1)
        peak = np.maximum(peak, u)
        X = X @ Mb.T
        done += b
        nx = np.linalg.norm(X, axis=1)
        if not np.all(np.isfinite(nx)) or np.all(nx < tol * n0) or np.any(nx > 1e12 * n0):
            break
        if gauge is not None:
            e = np.sqrt(np.clip(np.einsum("si,ij,sj->s", X, P_g, X), 0.0, None))
            if np.all(e[:, None] * g_a[None, :] * (1.0 + 1e-9) <= peak):
                break
    return peak


def peak_voltages(M, KC_blocks, x0, **kw):
    """(m,) peak |u| [V] of the response from one state ``x0`` (:func:`phase_peaks`)."""
    return phase_peaks(M, KC_blocks, np.asarray(x0)[None, :], **kw)[0]


@dataclasses.dataclass(frozen=True)
class LoopCheck:
    """The checks of one gain on one model (host side, floats).

    Attributes:
        states: model order 2r.
        rho: spectral radius of ``Phi_tau + Gamma_N K C``.
        quadratic: the cost's quadratic part (tip / J_ref + effort), phase-averaged for
            ``timing = "any"`` (inf when unstable).
        quadratic_bound: its verified Lyapunov bound (None if none).
        open_loop: the same cost of K = 0 on this model.
        peak_voltage: (m,) worst peak |u| [V] over the arrival phases.
        worst_phase: the arrival phase theta [s] (time from the tap to the next sample)
            of that peak.
        status: the certificate's status text.
    """

    states: int
    rho: float
    quadratic: float
    quadratic_bound: float | None
    open_loop: float
    peak_voltage: list
    worst_phase: float
    status: str


@partial(quick_jit, static_argnames=("N", "phases"))
def _loop_arrays(ss: StateSpace, tau, K, weights: LossWeights, *, N: int, phases: int):
    """The JAX side of :func:`check_loop` in one compiled call per model size, N and
    phases (op by op it was ~100 small compilations per model size, 6 - 8 s of a
    0.30 m beam's certification at load ~7): the unpadded tau-rate systems, the tap
    state, the open-loop tip Gramian (of ``C_tip / sqrt(J_ref)``), the arrival
    covariance, the start states and phases of the voltage scan, and the per-period
    cost matrices of gain ``K`` (N m, p)."""
    r = ss.omega.shape[0]
    sy = modal_sampled_systems(ss.omega, ss.zeta, ss.B[r:], tau, N)
    x_d = tap_state(ss.omega, ss.zeta, ss.E, weights.r0, weights.tap_duration)
    q = ss.C_tip[0] / jnp.sqrt(weights.tip_reference)
    out = {"Phi_tau": sy.Phi_tau, "Gamma_N": sy.Gamma_N, "x_d": x_d,
           "W_o": open_loop_gramian(ss.omega, ss.zeta, q)}
    if weights.timing != "sample":
        out["Xbar"] = arrival_covariance(ss.omega, ss.zeta, x_d, tau)
        out["starts"] = tap_starts(ss, tau, dataclasses.replace(weights, phases=phases))
        out["thetas"] = phase_grid(phases, tau)
    out["W_tip"], out["W_u"] = period_cost(ss, sy, K, weights)
    return out


def check_loop(ss: StateSpace, tau: float, N: int, K, weights: LossWeights, *,
               phases: int = PHASES_CERTIFY) -> LoopCheck:
    """Stability, cost (with its certificate) and worst-phase peak voltage of gain K on
    the model ``ss`` (reduced or full order), for the tap and timing of ``weights``.

    The arrival phases are ``theta_j = j tau / phases`` (``theta = 0``, the tap just
    before a sample, included) for ``timing = "any"``; ``theta = 0`` alone for
    ``"sample"``. Host side; NumPy/SciPy except the closed-form sampling and Gramians.
    """
    K = np.asarray(K, dtype=float)
    r = ss.omega.shape[0]
    m, p = ss.B.shape[1], ss.C.shape[0]
    a = {k: np.asarray(v) for k, v in _loop_arrays(
        ss, jnp.asarray(tau, jnp.float64), jnp.asarray(K), weights, N=int(N),
        phases=int(phases)).items()}
    M = a["Phi_tau"] + a["Gamma_N"] @ K @ np.asarray(ss.C)
    rho = spectral_radius(M)
    J = float(weights.tip_reference)
    V = float(weights.voltage_limit)
    W_o, x_np = a["W_o"], a["x_d"]
    open_loop = float(x_np @ W_o @ x_np)
    if weights.timing == "sample":
        X, pre, starts, thetas = np.outer(x_np, x_np), 0.0, x_np[None, :], np.zeros(1)
    else:
        X = a["Xbar"]
        pre = open_loop - _psd_trace(W_o, X)      # both PSD: no cancellation
        starts, thetas = a["starts"], a["thetas"]
    if not rho < 1:
        return LoopCheck(states=2 * r, rho=rho, quadratic=float("inf"), quadratic_bound=None,
                         open_loop=open_loop, peak_voltage=[float("inf")] * m,
                         worst_phase=0.0, status="unstable")
    W_tip, W_u = a["W_tip"], a["W_u"]
    W = W_tip / J + float(weights.effort_weight) * W_u / (V**2 * float(weights.effort_time))
    bound, exact, status = lyapunov_certificate(M, W, X, pre=pre)
    peaks = phase_peaks(M, K.reshape(N, m, p) @ np.asarray(ss.C), starts)
    j = int(np.argmax(peaks.max(axis=1)))
    return LoopCheck(states=2 * r, rho=rho, quadratic=exact, quadratic_bound=bound,
                     open_loop=open_loop, peak_voltage=peaks[j].tolist(),
                     worst_phase=float(thetas[j]), status=status)


def certify_gain(ss: StateSpace, full: StateSpace | None, tau: float, N: int, K,
                 weights: LossWeights, *, centres=None, patch_length=None,
                 design: PofDesign | None = None, n_max: int | None = None,
                 phases: int = PHASES_CERTIFY, checks=None) -> Certificate:
    """The :class:`Certificate` of gain ``K`` on ``ss`` and on the full-order ``full``.

    ``checks``: optional ``(reduced, full_order)`` :class:`LoopCheck` of this very gain
    by :func:`check_loop` at ``phases`` (either may be None: computed here)."""
    K = np.asarray(K, dtype=float)
    loss, aux = gain_loss(ss, K, tau, N, weights, centres, patch_length, n_max=n_max)
    terms = {k: float(v) for k, v in aux.items()}
    reasons = []
    if design is None:
        reasons.append("no LMI design")
    V, r0 = float(weights.voltage_limit), float(weights.r0)
    tap = (f"a {r0:g} N s tip tap" + (f" of {1e3 * float(weights.tap_duration):g} ms"
                                        if weights.tap_duration else ""))
    when = ("landing at any instant" if weights.timing == "any"
            else "landing on a sampling instant")

    def gate(c: LoopCheck, model: str, certificate: bool = True):
        if not c.rho < 1:
            reasons.append(f"unstable on the {model}: rho = {c.rho:.6g}")
            return
        peak = max(c.peak_voltage)
        if not peak <= V:
            at = (f" when the tap lands {1e3 * c.worst_phase:.4g} ms before a sample"
                  if weights.timing == "any" else "")
            reasons.append(f"peak actuator voltage {peak:.4g} V on the {model} exceeds the "
                           f"limit {V:g} V for {tap}{at}")
        if not certificate:
            return
        if c.quadratic_bound is None:
            reasons.append(f"no Lyapunov certificate of the cost on the {model} "
                           f"({c.status})")
        elif c.quadratic_bound < c.quadratic * (1 - 1e-9):
            reasons.append(f"Lyapunov bound {c.quadratic_bound:.6g} below the exact cost "
                           f"{c.quadratic:.6g} on the {model}")

    red, fo = checks if checks is not None else (None, None)
    red = red if red is not None else check_loop(ss, tau, N, K, weights, phases=phases)
    gate(red, f"{red.states // 2}-mode model")
    if full is None:
        fo = None
    else:
        fo = fo if fo is not None else check_loop(full, tau, N, K, weights, phases=phases)
        # full order: stability, worst-phase voltage and the exact cost (covariance
        # doubling) are gated; its Lyapunov bound is reported (on 48 states with
        # overdamped fast modes it is valid but loose: round-off forces a large eps)
        gate(fo, f"full-order model ({fo.states} states)", certificate=False)
        if fo.rho < 1 and not 0 <= fo.quadratic:
            reasons.append(f"the full-order cost could not be evaluated reliably (exact "
                           f"{fo.quadratic:.4g})")
        elif fo.rho < 1 and not fo.quadratic < fo.open_loop:
            reasons.append(f"on the full-order model the cost {fo.quadratic:.4g} is not "
                           f"below the open loop's {fo.open_loop:.4g} ({when})")
    # the design cost of a certified gain: the voltage limit is a constraint here (gated
    # above), so its penalty term is not part of the value designs are ranked by
    value = terms["quadratic"] + terms["overlap"] + terms["barrier"]
    return Certificate(certified=not reasons, reasons=tuple(reasons), loss=value,
                       terms=terms, quadratic_bound=red.quadratic_bound,
                       quadratic_exact=red.quadratic, rho=red.rho,
                       rho_full=None if fo is None else fo.rho,
                       peak_voltage=red.peak_voltage,
                       peak_voltage_full=(red.peak_voltage if fo is None
                                          else fo.peak_voltage),
                       voltage_limit=V, impulse=r0, timing=weights.timing,
                       tap_duration=float(weights.tap_duration), phases=phases,
                       reduced=dataclasses.asdict(red),
                       full_order=None if fo is None else dataclasses.asdict(fo))


def certify(config: Config, weights: LossWeights | None = None, *, designed=None,
            refine_steps: int | None = None, full_order: bool = True,
            models=None, n_max: int | None = None, gain_start=None,
            gain_routes=("given", "zero", "lmi")) -> CertifiedDesign:
    """Design and certify one configuration (see the module docstring).

    Args:
        config: layout, tau, N, poles (``target_damping``, ``frequency_ratio``),
            ``injection`` route, ``refine_steps``.
        weights: loss weights (default :func:`jbeam.design.objective.calibrated_weights` of
            ``config`` - pass the optimizer's to compare designs on one scale).
        designed: modes whose poles move (default ``config.control.designed_modes`` or
            :func:`jbeam.control.pof_design.designed_modes`).
        refine_steps: LQ-optimal refinement steps (default ``config.control.refine_steps``);
            the refined gain is proposed only where it lowers the loss.
        full_order: also close the loop around the full-order model.
        models: optional precomputed ``(ss, full)``.
        n_max: pad gains to this many blocks so one compilation serves every N <= n_max.
        gain_start: a gain (N m, p) [V/V] to start the direct gain solver from too (the
            optimizer's); implies the ``"optimal"`` gain route.
        gain_routes: the starts of the gain solver to try (``"given"``, ``"zero"``,
            ``"lmi"``); the best feasible is proposed.
    """
    t0 = time.perf_counter()
    require_damped(config)                  # also where weights are given: J_ref is infinite
    weights = weights or calibrated_weights(config)
    tau, N = float(config.control.tau), int(config.control.N)
    # one canonical padded width: the same arithmetic (and one compilation) wherever the
    # same configuration is certified - jbeam optimize and jbeam design --config best.toml
    n_max = max(N, n_max or 0, CANONICAL_WIDTH)
    if models is None:
        assembly, modal, ss = build_model(config)
        check_mode_separation(modal)
        full = (full_order_state_space(config, assembly) if full_order else None)
    else:
        ss, full = models
    if designed is None and getattr(config.control, "designed_modes", None) is not None:
        designed = [i - 1 for i in config.control.designed_modes]
    refine_steps = config.control.refine_steps if refine_steps is None else refine_steps
    checks = None
    centres = jnp.concatenate([jnp.atleast_1d(config.patches.actuator_centres),
                               jnp.atleast_1d(config.patches.sensor_centres)])
    lp = config.patches.length
    try:
        design = design_pof(ss, tau, N, np.asarray(config.control.target_damping),
                            gain=config.control.injection,
                            frequency_ratio=np.asarray(config.frequency_ratio),
                            designed=designed)
    except (JBeamError, np.linalg.LinAlgError) as exc:
        return CertifiedDesign(config=config, design=None, K=None, gain="lmi",
                               certificate=None, surrogate_loss=None, lmi_loss=None,
                               error=f"design failed: {type(exc).__name__}: {exc}",
                               seconds=time.perf_counter() - t0)
    r = ss.omega.shape[0]
    sy = modal_sampled_systems(ss.omega, ss.zeta, ss.B[r:], tau, N)
    K_mu = pof_gain_surrogate(sy.Gamma_N, jnp.asarray(design.G), weights.mu)
    surrogate = float(gain_loss(ss, K_mu, tau, N, weights, centres, lp, n_max=n_max)[0])
    lmi_loss = float(gain_loss(ss, design.K, tau, N, weights, centres, lp, n_max=n_max)[0])
    K, gain, starts = design.K, "lmi", None
    if config.control.gain == "optimal" or gain_start is not None:
        from jbeam.design.gains import solve_gain

        # the deployed gain: optimized directly on the cost from K = 0 (the open loop is
        # stable), from the LMI gain (the paper's route) and from a given gain; the best
        # feasible one is kept and every start's cost is reported
        tried = {"zero": None, "lmi": design.K}
        if gain_start is not None:
            tried = {"given": np.asarray(gain_start)[:N * ss.B.shape[1]], **tried}
        tried = {k: v for k, v in tried.items() if k in gain_routes} or tried
        starts = {}
        best = None
        for name, K0 in tried.items():
            Kc, info = solve_gain(ss, tau, N, weights, K0, centres=centres, patch_length=lp,
                                  n_max=n_max, full=full,
                                  label=GAIN_START_WORDS.get(name, name))
            chk = check_loop(ss, tau, N, Kc, weights)
            fchk = None
            feasible = chk.rho < 1 and max(chk.peak_voltage) <= float(weights.voltage_limit)
            if full is not None and feasible:
                fchk = check_loop(full, tau, N, Kc, weights)
                feasible = fchk.rho < 1 and max(fchk.peak_voltage) <= float(
                    weights.voltage_limit)
            starts[name] = {"quadratic": chk.quadratic, "feasible": bool(feasible),
                            "peak_voltage_V": max(chk.peak_voltage), "rho": chk.rho,
                            **({} if fchk is None else {
                                "rho_full_order": fchk.rho,
                                "peak_voltage_full_order_V": max(fchk.peak_voltage)}),
                            **info}
            rank = (not feasible, chk.quadratic)
            if best is None or rank < best[0]:
                best = (rank, Kc, name, (chk, fchk))
        K, gain = best[1], f"optimal (from {best[2]})"
        checks = best[3]
    elif refine_steps > 0:
        from jbeam.design.references import lq_optimal_gain

        # exact-penalty continuation: while the refined gain's peak voltage (whole
        # response) is over the limit, refine again from it with a 10x voltage weight
        w_ref, K_start = weights, design.K
        for _ in range(3):
            K_ref, hist = lq_optimal_gain(ss, tau, N, w_ref, K_start, steps=refine_steps,
                                          centres=centres, patch_length=lp, n_max=n_max)
            if not hist:
                break
            M = np.asarray(sy.Phi_tau) + np.asarray(sy.Gamma_N) @ K_ref @ np.asarray(ss.C)
            if spectral_radius(M) >= 1:
                break
            peak = check_loop(ss, tau, N, K_ref, weights, phases=weights.phases).peak_voltage
            K, gain = K_ref, "refined"
            if np.max(peak) <= float(weights.voltage_limit):
                break
            w_ref = dataclasses.replace(w_ref, voltage_weight=10 * float(w_ref.voltage_weight))
            K_start = K_ref
        if gain == "refined":
            ref_loss = float(gain_loss(ss, K, tau, N, weights, centres, lp, n_max=n_max)[0])
            if not ref_loss < lmi_loss:
                K, gain = design.K, "lmi"
    # the winning start's checks (the same function, gain and phases) are not repeated
    cert = certify_gain(ss, full, tau, N, K, weights, centres=centres, patch_length=lp,
                        design=design, n_max=n_max, checks=checks)
    cert = with_family(cert, config, K, weights, full_order=full is not None)
    if gain != "lmi" and not cert.certified:
        lmi_cert = certify_gain(ss, full, tau, N, design.K, weights, centres=centres,
                                patch_length=lp, design=design, n_max=n_max)
        lmi_cert = with_family(lmi_cert, config, design.K, weights,
                               full_order=full is not None)
        if lmi_cert.certified:
            K, gain, cert = design.K, "lmi", lmi_cert
    return CertifiedDesign(config=config, design=design, K=np.asarray(K), gain=gain,
                           certificate=cert, surrogate_loss=surrogate, lmi_loss=lmi_loss,
                           error=None, seconds=time.perf_counter() - t0, gain_starts=starts)


# --- the beam as built: every member of a [robust] model family ------------------------


@dataclasses.dataclass(frozen=True)
class MemberCheck:
    """One member's checks of a gain (host side).

    Attributes:
        member: its index (0 = the nominal beam).
        label: the member and its perturbation (``"member 2 (face_modulus +10 %)"``).
        reduced: :class:`LoopCheck` on the member's reduced (design) model.
        full_order: :class:`LoopCheck` on its full-order model (None if not checked).
        reasons: the failed gates, each naming the member (empty when it passes).
    """

    member: int
    label: str
    reduced: LoopCheck
    full_order: LoopCheck | None
    reasons: tuple[str, ...]


@dataclasses.dataclass(frozen=True)
class FamilyCertificate:
    """One gain on every member of a model family (host side).

    Attributes:
        certified: every member passed every gate.
        reasons: the failed gates, one line each, naming the member and its perturbation.
        members: :class:`MemberCheck` of every member.
        aggregate: ``"mean"`` or ``"worst"``: how ``quadratic`` combines the members.
        quadratic: the members' phase-averaged costs (reduced model), aggregated
            (inf if a member is unstable).
        quadratic_full: the same on the full-order models (None if not checked).
        worst_peak_voltage: the largest worst-phase peak |u| [V] of any member and model.
        worst_member: the index of that member.
    """

    certified: bool
    reasons: tuple[str, ...]
    members: tuple[MemberCheck, ...]
    aggregate: str
    quadratic: float
    quadratic_full: float | None
    worst_peak_voltage: float
    worst_member: int

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)


def _member_gates(c: LoopCheck, model: str, label: str, weights: LossWeights, *,
                  certificate: bool) -> list[str]:
    """The gates of one member on one model: stable, worst-phase peak within the limit,
    the phase-averaged cost below that member's open loop, and (``certificate``) a
    verified Lyapunov bound of the cost."""
    V = float(weights.voltage_limit)
    if not c.rho < 1:
        return [f"{label}: unstable on the {model}: rho = {c.rho:.6g}"]
    out = []
    peak = max(c.peak_voltage)
    if not peak <= V:
        at = (f" when the tap lands {1e3 * c.worst_phase:.4g} ms before a sample"
              if weights.timing == "any" else "")
        out.append(f"{label}: peak actuator voltage {peak:.4g} V on the {model} exceeds "
                   f"the limit {V:g} V{at}")
    if not 0 <= c.quadratic:
        out.append(f"{label}: the cost on the {model} could not be evaluated reliably "
                   f"(exact {c.quadratic:.4g})")
    elif not c.quadratic < c.open_loop:
        out.append(f"{label}: on the {model} the cost {c.quadratic:.4g} is not below the "
                   f"open loop's {c.open_loop:.4g}")
    if certificate:
        if c.quadratic_bound is None:
            out.append(f"{label}: no Lyapunov certificate of the cost on the {model} "
                       f"({c.status})")
        elif c.quadratic_bound < c.quadratic * (1 - 1e-9):
            out.append(f"{label}: Lyapunov bound {c.quadratic_bound:.6g} below the exact "
                       f"cost {c.quadratic:.6g} on the {model}")
    return out


def certify_family(config: Config, K, weights: LossWeights | None = None, *, family=None,
                   full_order: bool = True, phases: int = PHASES_CERTIFY,
                   models=None) -> FamilyCertificate:
    """Gate one gain on every member of a model family (SPEC §16, the beam as built).

    Every member (:mod:`jbeam.design.robust`) must pass, on its reduced model and (with
    ``full_order``) on its full-order FE model: Schur stability of the loop, the
    worst-phase peak voltage over ``phases`` arrival phases (``theta = 0`` included) and
    the whole response within ``weights.voltage_limit``, and the phase-averaged cost
    below that member's open loop; on the reduced model also a verified Lyapunov bound
    of the cost (:func:`lyapunov_certificate`), as :func:`certify_gain` gates the
    nominal. Each reason names the member and its perturbation.

    Args:
        config: the nominal design (layout, tau, N; ``config.robust`` the family unless
            ``family`` is given).
        K: (N m, p) the gain [V/V] - one controller for every member.
        weights: loss weights (default :func:`calibrated_weights` of ``config``: the
            nominal's ``J_ref`` for every member).
        family: a :class:`jbeam.design.robust.Family` (default ``model_family(config.robust)``).
        full_order: also check every member's full-order model.
        phases: arrival phases of the voltage check.
        models: optional precomputed ``[(reduced, full or None), ...]`` per member.

    Raises:
        ConfigError: no family (every ``[robust]`` spread is 0 and none given).
    """
    from jbeam.design.robust import member_config, model_family
    from jbeam.errors import ConfigError

    family = family if family is not None else model_family(config.robust)
    if family is None:
        raise ConfigError("no model family: every [robust] spread is 0 (set one, e.g. "
                          "[robust].face_modulus = 0.1)")
    weights = weights or calibrated_weights(config)
    tau, N = float(config.control.tau), int(config.control.N)
    K = np.asarray(K, dtype=float)
    checks, reasons = [], []
    for i, f in enumerate(family.factors()):
        label = family.describe(i)
        if models is not None:
            ss, full = models[i]
        else:
            cfg = member_config(config, jnp.asarray(f))
            assembly, _, ss = build_model(cfg)
            full = full_order_state_space(cfg, assembly) if full_order else None
        red = check_loop(ss, tau, N, K, weights, phases=phases)
        why = _member_gates(red, f"{red.states // 2}-mode model", label, weights,
                            certificate=True)
        fo = None
        if full is not None:
            fo = check_loop(full, tau, N, K, weights, phases=phases)
            why += _member_gates(fo, f"full-order model ({fo.states} states)", label,
                                 weights, certificate=False)
        checks.append(MemberCheck(member=i, label=label, reduced=red, full_order=fo,
                                  reasons=tuple(why)))
        reasons += why
    agg = np.mean if family.aggregate == "mean" else np.max
    q = agg([c.reduced.quadratic for c in checks])
    q_full = (None if any(c.full_order is None for c in checks)
              else float(agg([c.full_order.quadratic for c in checks])))
    peaks = [max([max(c.reduced.peak_voltage)]
                 + ([max(c.full_order.peak_voltage)] if c.full_order is not None else []))
             for c in checks]
    worst = int(np.argmax(peaks))
    return FamilyCertificate(certified=not reasons, reasons=tuple(reasons),
                             members=tuple(checks), aggregate=family.aggregate,
                             quadratic=float(q), quadratic_full=q_full,
                             worst_peak_voltage=float(peaks[worst]), worst_member=worst)


def with_family(cert: Certificate, config: Config, K, weights: LossWeights, *,
                full_order: bool = True) -> Certificate:
    """``cert`` with the model family of ``config.robust`` gated too (unchanged when the
    family is off): certified only if every member passes (:func:`certify_family`); the
    members' reasons are appended and the family's checks stored in ``cert.family``."""
    if not config.robust.enabled:
        return cert
    fam = certify_family(config, K, weights, full_order=full_order, phases=cert.phases)
    return dataclasses.replace(cert, certified=cert.certified and fam.certified,
                               reasons=cert.reasons + fam.reasons, family=fam.to_dict())
