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
from types import MappingProxyType

import jax.numpy as jnp
import numpy as np

from jbeam.compilation_cache import quick_jit
from jbeam.config import Config
from jbeam.control.arrival import PHASES_CERTIFY
from jbeam.control.discretise import SampledSystems, modal_sampled_systems
from jbeam.control.injection import spectral_radius
from jbeam.control.pof import pof_gain_surrogate
from jbeam.control.pof_design import PofDesign, design_pof
from jbeam.design.limit import GAIN_START_WORDS, deployed_gain
from jbeam.design.loop import check_loop, loop_reasons
from jbeam.design.objective import (
    LOSS_CAP,
    LossWeights,
    calibrated_weights,
    gain_loss,
    require_damped,
)
from jbeam.design.references import lq_optimal_gain
from jbeam.design.robust import certify_family, member_models, model_family
from jbeam.errors import JBeamError
from jbeam.model.statespace import StateSpace, design_models

__all__ = ["Certificate", "CertifiedDesign", "certify", "certify_gain", "lmi_design", "with_family",
           "EXIT_NOT_CERTIFIED", "GAIN_START_WORDS", "SUMMARY_GLOSSARY"]

#: exit status of ``jbeam design`` when its design is not certified (2 = user mistake)
EXIT_NOT_CERTIFIED = 3
#: gains are padded to at least this many blocks at certification
CANONICAL_WIDTH = 16

#: what the keys of :meth:`CertifiedDesign.summary` that look alike are (read-only; a copy
#: is written once per file: design.json's ``certification.glossary``, controller.json's
#: ``certificate.glossary``, optimize.json's top-level ``glossary``)
SUMMARY_GLOSSARY = MappingProxyType({
    "loss": "the design cost of the certified gain: quadratic_exact + terms.barrier + "
            "terms.overlap (the voltage limit is a gate here, terms.voltage is not in it)",
    "quadratic_exact": "the quadratic cost (tip + effort from the tap's start, expected "
                       "over its arrival time, the tap followed through the loop where "
                       "samples fall inside it) of the reduced loop by an exact "
                       "covariance sum: reduced.quadratic; loss minus the barrier and "
                       "overlap terms",
    "terms": "the gradient path's loss terms at the certified gain (the tap's model of "
             "SPEC 16: the loop acts from the first sample after the tap; terms.quadratic "
             "differs from quadratic_exact by the samples inside the tap)",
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
    reasons = [] if design is not None else ["no LMI design"]
    red, fo = checks if checks is not None else (None, None)
    red = red if red is not None else check_loop(ss, tau, N, K, weights, phases=phases)
    reasons += loop_reasons(red, f"{red.states // 2}-mode model", weights, certificate=True,
                            below_open_loop=False)
    if full is None:
        fo = None
    else:
        fo = fo if fo is not None else check_loop(full, tau, N, K, weights, phases=phases)
        # full order: stability, worst-phase voltage and the exact cost (covariance
        # doubling) are gated; its Lyapunov bound is reported (on 48 states with
        # overdamped fast modes it is valid but loose: round-off forces a large eps)
        reasons += loop_reasons(fo, f"full-order model ({fo.states} states)", weights,
                                certificate=False, below_open_loop=True)
    # the design cost of a certified gain: the exact cost of the loop as built on the
    # design model (check_loop: the tap followed through the loop where samples fall
    # inside it, SPEC §17) - the gradient path's quadratic is §16's model of it; the
    # voltage limit is a constraint here (gated above), so its penalty term is not part
    # of the value designs are ranked by
    value = red.quadratic + terms["overlap"] + terms["barrier"]
    return Certificate(certified=not reasons, reasons=tuple(reasons), loss=value,
                       terms=terms, quadratic_bound=red.quadratic_bound,
                       quadratic_exact=red.quadratic, rho=red.rho,
                       rho_full=None if fo is None else fo.rho,
                       peak_voltage=red.peak_voltage,
                       peak_voltage_full=(red.peak_voltage if fo is None
                                          else fo.peak_voltage),
                       voltage_limit=float(weights.voltage_limit), impulse=float(weights.r0),
                       timing=weights.timing, tap_duration=float(weights.tap_duration),
                       phases=phases, reduced=dataclasses.asdict(red),
                       full_order=None if fo is None else dataclasses.asdict(fo))


@dataclasses.dataclass(frozen=True)
class _Setting:
    """What every stage of :func:`certify` shares: the configuration's models, sampling
    (``sy``: the unpadded tau-rate systems of ``ss``), weights, patch geometry and padded
    width."""

    config: Config
    weights: LossWeights
    ss: StateSpace
    full: StateSpace | None
    tau: float
    N: int
    sy: SampledSystems
    n_max: int
    centres: jnp.ndarray
    patch_length: float

    def loss(self, K) -> float:
        return float(gain_loss(self.ss, K, self.tau, self.N, self.weights, self.centres,
                               self.patch_length, n_max=self.n_max)[0])

    def certificate(self, K, design, checks=None, *, family=None,
                    members=None) -> Certificate:
        """The certificate of gain K (the family's too: its ``members``' models where
        already built, :func:`with_family`)."""
        cert = certify_gain(self.ss, self.full, self.tau, self.N, K, self.weights,
                            centres=self.centres, patch_length=self.patch_length,
                            design=design, n_max=self.n_max, checks=checks)
        return with_family(cert, self.config, K, self.weights,
                           full_order=self.full is not None, family=family,
                           models=members)


def _setting(config: Config, weights, *, full_order: bool, models, n_max) -> _Setting:
    """The shared part of :func:`certify` (models built here unless given)."""
    tau, N = float(config.control.tau), int(config.control.N)
    ss, full = design_models(config, full_order=full_order) if models is None else models
    centres = config.patches.centres
    # one canonical padded width: the same arithmetic (and one compilation) wherever the
    # same configuration is certified - jbeam optimize and jbeam design --config best.toml
    sy = modal_sampled_systems(ss.omega, ss.zeta, ss.B[ss.omega.shape[0]:], tau, N)
    return _Setting(config=config, weights=weights, ss=ss, full=full, tau=tau, N=N, sy=sy,
                    n_max=max(N, n_max or 0, CANONICAL_WIDTH), centres=centres,
                    patch_length=config.patches.length)


def _refined_gain(st: _Setting, design: PofDesign, steps: int, lmi_loss: float):
    """The LMI gain refined on the cost (``[control] refine_steps``, the paper's route):
    an exact-penalty continuation - while the refined gain's whole-response peak is over
    the limit, refine again from it with a 10x voltage weight. ``(K, "refined")`` where
    that lowers the loss below ``lmi_loss`` (the LMI gain's), else the LMI gain."""
    sy = st.sy
    w_ref, K_start, K, gain = st.weights, design.K, design.K, "lmi"
    for _ in range(3):
        K_ref, hist = lq_optimal_gain(st.ss, st.tau, st.N, w_ref, K_start, steps=steps,
                                      centres=st.centres, patch_length=st.patch_length,
                                      n_max=st.n_max)
        if not hist:
            break
        M = np.asarray(sy.Phi_tau) + np.asarray(sy.Gamma_N) @ K_ref @ np.asarray(st.ss.C)
        if spectral_radius(M) >= 1:
            break
        K, gain = K_ref, "refined"
        peak = check_loop(st.ss, st.tau, st.N, K_ref, st.weights,
                          phases=st.weights.phases).peak_voltage
        if np.max(peak) <= float(st.weights.voltage_limit):
            break
        w_ref = dataclasses.replace(w_ref, voltage_weight=10 * float(w_ref.voltage_weight))
        K_start = K_ref
    if gain == "refined" and not st.loss(K) < lmi_loss:
        return design.K, "lmi"
    return K, gain


def _optimal_gain(st: _Setting, design: PofDesign, gain_start, gain_routes, progress=None):
    """The deployed gain (:func:`jbeam.design.limit.deployed_gain`) from K = 0 (the open
    loop is stable), the LMI gain (the paper's route) and a given gain: ``(K, gain
    words, {start: summary}, (reduced, full) checks of K)``. ``progress``: optional
    callable taking a line of text (the gain solver's lines)."""
    tried = {"zero": None, "lmi": design.K}
    if gain_start is not None:
        tried = {"given": np.asarray(gain_start)[:st.N * st.ss.B.shape[1]], **tried}
    tried = {k: v for k, v in tried.items() if k in gain_routes} or tried
    best, starts = deployed_gain(st.ss, st.full, st.tau, st.N, st.weights, tried,
                                 centres=st.centres, patch_length=st.patch_length,
                                 n_max=st.n_max, progress=progress)
    return best.K, f"optimal (from {best.name})", starts, (best.reduced, best.full_order)


#: the paper's route's least-norm K, compiled (op by op its Cholesky loop compiled its
#: body on every certification: ~0.3 s of a warm one)
_surrogate_gain = quick_jit(pof_gain_surrogate)


def lmi_design(config: Config, ss: StateSpace, designed=None) -> PofDesign:
    """The paper's POF design of ``config`` on its reduced model ``ss``: G at the
    configuration's poles, then the LMI gain (:func:`jbeam.control.pof_design.design_pof`).
    ``designed``: 0-based modes whose poles move (default ``[control] designed_modes``,
    else those the POF design can move at tau). Raises where the design step fails."""
    if designed is None and getattr(config.control, "designed_modes", None) is not None:
        designed = [i - 1 for i in config.control.designed_modes]
    return design_pof(ss, float(config.control.tau), int(config.control.N),
                      np.asarray(config.control.target_damping),
                      gain=config.control.injection,
                      frequency_ratio=np.asarray(config.frequency_ratio), designed=designed)


def certify(config: Config, weights: LossWeights | None = None, *, designed=None,
            refine_steps: int | None = None, full_order: bool = True,
            models=None, n_max: int | None = None, gain_start=None,
            gain_routes=("given", "zero", "lmi"), progress=None) -> CertifiedDesign:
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
        progress: optional callable taking one line of text, called as the slow steps
            start and end (the gain solver's L-BFGS batch, each start's exact-limit step
            by round and barrier stage, the certificate's checks).
    """
    t0 = time.perf_counter()
    require_damped(config)                  # also where weights are given: J_ref is infinite
    st = _setting(config, weights or calibrated_weights(config), full_order=full_order,
                  models=models, n_max=n_max)
    try:
        design = lmi_design(config, st.ss, designed)
    except (JBeamError, np.linalg.LinAlgError) as exc:
        return CertifiedDesign(config=config, design=None, K=None, gain="lmi",
                               certificate=None, surrogate_loss=None, lmi_loss=None,
                               error=f"design failed: {type(exc).__name__}: {exc}",
                               seconds=time.perf_counter() - t0)
    surrogate = st.loss(_surrogate_gain(st.sy.Gamma_N, jnp.asarray(design.G),
                                           st.weights.mu))
    lmi_loss = st.loss(design.K)
    K, gain, starts, checks = design.K, "lmi", None, None
    refine_steps = config.control.refine_steps if refine_steps is None else refine_steps
    if config.control.gain == "optimal" or gain_start is not None:
        K, gain, starts, checks = _optimal_gain(st, design, gain_start, gain_routes,
                                                progress)
    elif refine_steps > 0:
        K, gain = _refined_gain(st, design, refine_steps, lmi_loss)
    # the winning start's checks (the same function, gain and phases) are not repeated
    if progress is not None and checks is None:
        progress("certificate: the gain's checks on the design and the full-order model")
    cert = st.certificate(K, design, checks)
    K, cert, alpha = _family_restore(st, K, design, cert, progress)
    if alpha < 1.0:
        gain = f"{gain}, scaled by {alpha:.4g} to hold the limit on every family member"
    if gain != "lmi" and not cert.certified:
        if progress is not None:
            progress("certificate: the optimized gain failed; checking the LMI gain")
        lmi_cert = st.certificate(design.K, design)
        if lmi_cert.certified:
            K, gain, cert = design.K, "lmi", lmi_cert
    return CertifiedDesign(config=config, design=design, K=np.asarray(K), gain=gain,
                           certificate=cert, surrogate_loss=surrogate,
                           lmi_loss=lmi_loss, error=None,
                           seconds=time.perf_counter() - t0, gain_starts=starts)


#: rounds of the family's feasibility-restoring scaling at most (:func:`_family_restore`)
FAMILY_RESTORE_ROUNDS = 6
#: each round aims this fraction inside the limit (the peak is nearly linear in the scale)
FAMILY_RESTORE_MARGIN = 1e-3
#: bisections between the certified scale and the failed one above it (each one check of
#: the nominal and every member): the certified gain closer to the family's limit
FAMILY_BISECTIONS = 4


def _family_restore(st: _Setting, K, design, cert: Certificate, progress=None):
    """The family's feasibility-restoring step: where a gain fails on members of the
    ``[robust]`` family because a member's peak voltage exceeds the limit (the exact
    limit is polished on the nominal's models only), scale it, ``K -> alpha K``, by the
    limit over the worst member's peak (a hair inside), re-checked on the nominal and
    every member, at most :data:`FAMILY_RESTORE_ROUNDS` times, until it is certified;
    then :data:`FAMILY_BISECTIONS` bisections towards the failed scale above it keep the
    certified scale of lowest cost. Returns ``(K, certificate, alpha)``: unchanged
    (``alpha = 1``) where that is not the failure or no scale passes."""
    fam, V = cert.family, float(st.weights.voltage_limit)
    if cert.certified or fam is None or not (np.isfinite(fam["worst_peak_voltage"])
                                             and fam["worst_peak_voltage"] > V):
        return K, cert, 1.0
    family = model_family(st.config.robust)
    if progress is not None:
        progress(f"certificate: a member of the model family drives "
                 f"{fam['worst_peak_voltage']:.1f} V; scaling the gain to hold the limit on "
                 "every member")
    models = member_models(st.config, family, full_order=st.full is not None)

    def check(a):
        return st.certificate(a * np.asarray(K), design, family=family, members=models)

    alpha, hi, peak, ok = 1.0, 1.0, float(fam["worst_peak_voltage"]), None
    for _ in range(FAMILY_RESTORE_ROUNDS):        # the limit over the worst peak
        alpha *= (1 - FAMILY_RESTORE_MARGIN) * V / peak
        new = check(alpha)
        if new.certified:
            ok = (alpha, new)
            break
        hi, peak = alpha, float(new.family["worst_peak_voltage"])
        if not (np.isfinite(peak) and peak > V):
            return K, cert, 1.0                     # it fails for another reason
    if ok is None:
        return K, cert, 1.0
    for _ in range(FAMILY_BISECTIONS):            # closer to the limit: a lower cost
        mid = 0.5 * (ok[0] + hi)
        new = check(mid)
        if new.certified and new.loss <= ok[1].loss:
            ok = (mid, new)
        else:
            hi = mid
    return ok[0] * np.asarray(K), ok[1], ok[0]


def with_family(cert: Certificate, config: Config, K, weights: LossWeights, *,
                full_order: bool = True, family=None, models=None) -> Certificate:
    """``cert`` with the model family of ``config.robust`` gated too (unchanged when the
    family is off): certified only if every member passes
    (:func:`jbeam.design.robust.certify_family`; ``family`` and the members' ``models``
    where already built); the members' reasons are appended and the family's checks
    stored in ``cert.family``."""
    if not config.robust.enabled:
        return cert
    fam = certify_family(config, K, weights, family=family, full_order=full_order,
                         phases=cert.phases, models=models)
    return dataclasses.replace(cert, certified=cert.certified and fam.certified,
                               reasons=cert.reasons + fam.reasons, family=fam.to_dict())
