"""Certification: the one definition of a *certified* design (SPEC §14-15).

:func:`certify` takes one configuration (layout, tau, N, poles) and returns a
:class:`CertifiedDesign`: the LMI design of :func:`jbeam.design.design_pof` (G, then K
from ``Gamma_N K ~ G`` in cvxpy, re-verified), optionally refined by LQ-optimal POF
(gradient on K itself, :func:`jbeam.references.lq_optimal_gain`), and a
:class:`Certificate` for the gain actually proposed. Certified means all of:

1. the design succeeded - G placed, the POF LMI solved and re-verified in NumPy;
2. the loop ``M = Phi_tau + Gamma_N K C`` is Schur stable on the reduced model *and*
   on the full-order FE model (every mode; spillover);
3. the peak actuator voltage of the loop's response to the design disturbance
   (``config.disturbance_impulse``) on the design (reduced) model, over the whole
   response, is within ``config.voltage_limit``. The full-order peak is reported too
   but not gated: an ideal impulse excites every FE mode, and the strain-rate sensors'
   sample at ``t = 0+`` is dominated by the fast modes (on the paper's beam it is ~3000x
   the reduced model's); a real loop has an anti-aliasing filter there, which jbeam
   does not model yet;
4. a Lyapunov certificate of the quadratic cost: ``P > 0`` with
   ``[[P - W, M^T P], [P M, P]] >= 0`` (``W`` the loss's per-period cost plus
   ``eps I``), found in cvxpy on a scaled problem and verified in NumPy, so that
   ``J = sum_k x_k^T W x_k <= x_0^T P x_0`` and ``rho(M) < 1``; the bound and the exact
   Lyapunov value are both reported.

``jbeam design``, ``jbeam optimize``, sweeps and the reproduction all call this function.
"""

from __future__ import annotations

import dataclasses
import time
import warnings

import jax.numpy as jnp
import numpy as np

from jbeam.config import Config
from jbeam.design import PofDesign, design_pof
from jbeam.discretise import modal_sampled_systems
from jbeam.errors import JBeamError
from jbeam.injection import spectral_radius
from jbeam.modal import check_mode_separation, modal_model
from jbeam.objective import LossWeights, calibrated_weights, gain_loss, period_cost
from jbeam.pof import pof_gain_surrogate
from jbeam.statespace import StateSpace, build_model, state_space

__all__ = ["Certificate", "CertifiedDesign", "certify", "certify_gain", "lyapunov_certificate",
           "peak_voltages", "EXIT_NOT_CERTIFIED"]

#: exit status of ``jbeam design`` when its design is not certified (2 = user mistake)
EXIT_NOT_CERTIFIED = 3
#: gains are padded to at least this many blocks at certification
CANONICAL_WIDTH = 16


@dataclasses.dataclass(frozen=True)
class Certificate:
    """What was checked for one gain, and the numbers (host side, floats).

    Attributes:
        certified: every check passed.
        reasons: the failed checks, one line each (empty when certified).
        loss: the design loss of the gain; terms: its terms.
        quadratic_bound: ``x_0^T P x_0`` of the verified Lyapunov certificate
            (None if none was found).
        quadratic_exact: the exact quadratic cost (discrete Lyapunov equation).
        rho: spectral radius of the reduced loop; rho_full: of the full-order loop.
        peak_voltage: (m,) peak |u| [V] of the reduced (design) loop's impulse response.
        peak_voltage_full: (m,) the same on the full-order loop (not gated, see above).
        voltage_limit: [V]; impulse: the disturbance [N s].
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

    def summary(self) -> dict:
        """JSON-ready numbers: certified, reasons, loss and terms, the gap, the checks."""
        out = {"certified": self.certified, "reasons": list(self.reasons),
               "gain": self.gain, "seconds": self.seconds}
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
                        "voltage_limit_V": c.voltage_limit, "impulse_Ns": c.impulse})
        return out


def _dlyap(M, W):
    n = M.shape[0]
    X = np.linalg.solve(np.eye(n * n) - np.kron(M.T, M.T), W.reshape(-1))
    X = X.reshape(n, n)
    return 0.5 * (X + X.T)


def lyapunov_certificate(M, W, x0, *, eps: float = 1e-9) -> tuple[float | None, float, str]:
    """A verified upper bound on ``sum_k x_k^T W x_k`` for ``x_{k+1} = M x_k`` (host).

    Solves ``min x0^T P x0`` s.t. ``[[P - W_e, M^T P], [P M, P]] >= 0`` in cvxpy
    (``W_e = W + eps ||W|| I``; states scaled by the balancing of M, cost by ``||W_e||``),
    then verifies ``P > 0`` and ``P - W_e - M^T P M >= 0`` in NumPy, inflating P by
    at most 1e-6 relative if the solver's answer misses by round-off.

    Returns:
        (bound or None, exact value ``x0^T dlyap(M, W) x0``, status text).
    """
    import cvxpy as cp

    from jbeam.discretise import equilibrate

    M, W, x0 = (np.asarray(a, dtype=float) for a in (M, W, x0))
    n = M.shape[0]
    exact = float(x0 @ _dlyap(M, W) @ x0) if spectral_radius(M) < 1 else float("inf")
    s, Ms, _, _ = equilibrate(M)
    Si = 1.0 / s
    Ws = Si[:, None] * W * Si[None, :]                 # x = S^-1 xs: W_s = S^-1 W S^-1
    w = np.linalg.norm(Ws, 2)
    if not w > 0:
        return 0.0, exact, "zero cost"
    We = Ws / w + eps * np.eye(n)
    xs = s * x0
    xs_n = xs / np.linalg.norm(xs)
    P = cp.Variable((n, n), symmetric=True)
    lmi = cp.bmat([[P - We, Ms.T @ P], [P @ Ms, P]])
    prob = cp.Problem(cp.Minimize(xs_n @ P @ xs_n), [0.5 * (lmi + lmi.T) >> 0])
    status = "not solved"
    for solver in ("CLARABEL", "SCS"):
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            try:
                prob.solve(solver=solver)
                status = f"{solver}: {prob.status}"
            except cp.error.SolverError as exc:
                status = f"{solver}: solver error {exc}"
                continue
        if prob.status in ("optimal", "optimal_inaccurate") and P.value is not None:
            break
    if P.value is None:
        return None, exact, status
    Pv = 0.5 * (P.value + P.value.T)
    for inflate in (0.0, 1e-12, 1e-10, 1e-8, 1e-6):
        Pt = Pv + inflate * np.linalg.norm(Pv, 2) * np.eye(n)
        ok = (np.linalg.eigvalsh(Pt).min() > 0
              and np.linalg.eigvalsh(Pt - We - Ms.T @ Pt @ Ms).min() >= 0)
        if ok:
            bound = float(xs @ Pt @ xs) * w
            return bound, exact, status + (f" (P inflated {inflate:g})" if inflate else "")
    return None, exact, status + "; P fails the NumPy check"


def peak_voltages(M, KC_blocks, x0, *, max_periods: int = 200_000, tol: float = 1e-9):
    """(m,) peak |u| [V] of ``u_{k,l} = K_l C x_k``, ``x_{k+1} = M x_k``, over the whole
    response (iterated until ||x|| < tol ||x0|| or ``max_periods``; host, exact for
    held voltages). ``KC_blocks``: (N, m, n)."""
    x = np.asarray(x0, dtype=float)
    peak = np.zeros(KC_blocks.shape[1])
    n0 = np.linalg.norm(x)
    for _ in range(max_periods):
        peak = np.maximum(peak, np.abs(KC_blocks @ x).max(axis=0))
        x = M @ x
        nx = np.linalg.norm(x)
        if not np.isfinite(nx) or nx < tol * n0 or nx > 1e12 * n0:
            break
    return peak


def certify_gain(ss: StateSpace, full: StateSpace | None, tau: float, N: int, K,
                 weights: LossWeights, *, centres=None, patch_length=None,
                 design: PofDesign | None = None, n_max: int | None = None) -> Certificate:
    """The :class:`Certificate` of gain ``K`` on ``ss`` (and on the full-order ``full``)."""
    K = np.asarray(K, dtype=float)
    r = ss.omega.shape[0]
    m, p = ss.B.shape[1], ss.C.shape[0]
    sy = modal_sampled_systems(ss.omega, ss.zeta, ss.B[r:], tau, N)
    loss, aux = gain_loss(ss, K, tau, N, weights, centres, patch_length, n_max=n_max)
    terms = {k: float(v) for k, v in aux.items()}
    reasons = []
    if design is None:
        reasons.append("no LMI design")
    M = np.asarray(sy.Phi_tau) + np.asarray(sy.Gamma_N) @ K @ np.asarray(ss.C)
    rho = spectral_radius(M)
    if not rho < 1:
        reasons.append(f"unstable on the {r}-mode model: rho = {rho:.6g}")
    x0_r = np.asarray(ss.E)[:, 0] * float(weights.r0)
    KC = K.reshape(N, m, p) @ np.asarray(ss.C)
    peak_r = peak_voltages(M, KC, x0_r) if rho < 1 else np.full(m, np.inf)
    rho_full, peak = None, peak_r
    if full is not None:
        rf = full.omega.shape[0]     # modal too: the closed form (expm can NaN at 48 states)
        syf = modal_sampled_systems(full.omega, full.zeta, full.B[rf:], tau, N)
        Mf = np.asarray(syf.Phi_tau) + np.asarray(syf.Gamma_N) @ K @ np.asarray(full.C)
        rho_full = spectral_radius(Mf)
        if not rho_full < 1:
            reasons.append(f"unstable on the full-order model ({full.A.shape[0]} states, "
                           f"spillover): rho = {rho_full:.6g}")
            peak = np.full(m, np.inf)
        else:
            peak = peak_voltages(Mf, K.reshape(N, m, p) @ np.asarray(full.C),
                                 np.asarray(full.E)[:, 0] * float(weights.r0))
    V = float(weights.voltage_limit)
    if np.max(peak_r) > V:
        reasons.append(f"peak actuator voltage {np.max(peak_r):.4g} V exceeds the limit "
                       f"{V:g} V for a {float(weights.r0):g} N s tip impulse")
    W_tip, W_u = (np.asarray(a) for a in period_cost(ss, sy, jnp.asarray(K), weights))
    W = W_tip / float(weights.tip_reference) + float(weights.effort_weight) * W_u / (
        V**2 * float(weights.effort_time))
    bound, exact, status = (lyapunov_certificate(M, W, x0_r) if rho < 1
                            else (None, float("inf"), "unstable"))
    if bound is None:
        reasons.append(f"no Lyapunov certificate of the cost ({status})")
    elif bound < exact * (1 - 1e-6):
        reasons.append(f"Lyapunov bound {bound:.6g} below the exact cost {exact:.6g}")
    return Certificate(certified=not reasons, reasons=tuple(reasons), loss=float(loss),
                       terms=terms, quadratic_bound=bound, quadratic_exact=exact, rho=rho,
                       rho_full=rho_full, peak_voltage=peak_r.tolist(),
                       peak_voltage_full=peak.tolist(), voltage_limit=V,
                       impulse=float(weights.r0))


def certify(config: Config, weights: LossWeights | None = None, *, designed=None,
            refine_steps: int | None = None, full_order: bool = True,
            models=None, n_max: int | None = None) -> CertifiedDesign:
    """Design and certify one configuration (see the module docstring).

    Args:
        config: layout, tau, N, poles (``target_damping``, ``frequency_ratio``),
            ``injection`` route, ``refine_steps``.
        weights: loss weights (default :func:`jbeam.objective.calibrated_weights` of
            ``config`` - pass the optimiser's to compare designs on one scale).
        designed: modes whose poles move (default ``config.control.designed_modes`` or
            :func:`jbeam.design.designed_modes`).
        refine_steps: LQ-optimal refinement steps (default ``config.control.refine_steps``);
            the refined gain is proposed only where it lowers the loss.
        full_order: also close the loop around the full-order model.
        models: optional precomputed ``(ss, full)``.
        n_max: pad gains to this many blocks so one compilation serves every N <= n_max.
    """
    t0 = time.perf_counter()
    weights = weights or calibrated_weights(config)
    tau, N = float(config.control.tau), int(config.control.N)
    # one canonical padded width: the same arithmetic (and one compilation) wherever the
    # same configuration is certified - jbeam optimize and jbeam design --config best.toml
    n_max = max(N, n_max or 0, CANONICAL_WIDTH)
    if models is None:
        assembly, modal, ss = build_model(config)
        check_mode_separation(modal)
        full = (state_space(assembly, modal_model(assembly, None), config.rayleigh_alpha,
                            config.rayleigh_beta) if full_order else None)
    else:
        ss, full = models
    if designed is None and getattr(config.control, "designed_modes", None) is not None:
        designed = [i - 1 for i in config.control.designed_modes]
    refine_steps = config.control.refine_steps if refine_steps is None else refine_steps
    centres = jnp.concatenate([jnp.atleast_1d(config.patches.actuator_centres),
                               jnp.atleast_1d(config.patches.sensor_centres)])
    lp = config.patches.length
    try:
        design = design_pof(ss, tau, N, np.asarray(config.control.target_damping),
                            gain=config.control.injection,
                            frequency_ratio=np.asarray(config.frequency_ratio),
                            designed=designed)
    except JBeamError as exc:
        return CertifiedDesign(config=config, design=None, K=None, gain="lmi",
                               certificate=None, surrogate_loss=None, lmi_loss=None,
                               error=f"design failed: {type(exc).__name__}: {exc}",
                               seconds=time.perf_counter() - t0)
    r = ss.omega.shape[0]
    sy = modal_sampled_systems(ss.omega, ss.zeta, ss.B[r:], tau, N)
    K_mu = pof_gain_surrogate(sy.Gamma_N, jnp.asarray(design.G), weights.mu)
    surrogate = float(gain_loss(ss, K_mu, tau, N, weights, centres, lp, n_max=n_max)[0])
    lmi_loss = float(gain_loss(ss, design.K, tau, N, weights, centres, lp, n_max=n_max)[0])
    K, gain = design.K, "lmi"
    if refine_steps > 0:
        from jbeam.references import lq_optimal_gain

        # exact-penalty continuation: while the refined gain's peak voltage (whole
        # response) is over the limit, refine again from it with a 10x voltage weight
        w_ref, K_start = weights, design.K
        m, p = ss.B.shape[1], ss.C.shape[0]
        for _ in range(3):
            K_ref, hist = lq_optimal_gain(ss, tau, N, w_ref, K_start, steps=refine_steps,
                                          centres=centres, patch_length=lp, n_max=n_max)
            if not hist:
                break
            M = np.asarray(sy.Phi_tau) + np.asarray(sy.Gamma_N) @ K_ref @ np.asarray(ss.C)
            if spectral_radius(M) >= 1:
                break
            peak = peak_voltages(M, K_ref.reshape(N, m, p) @ np.asarray(ss.C),
                                 np.asarray(ss.E)[:, 0] * float(weights.r0))
            K, gain = K_ref, "refined"
            if np.max(peak) <= float(weights.voltage_limit):
                break
            w_ref = dataclasses.replace(w_ref, voltage_weight=10 * float(w_ref.voltage_weight))
            K_start = K_ref
        if gain == "refined":
            ref_loss = float(gain_loss(ss, K, tau, N, weights, centres, lp, n_max=n_max)[0])
            if not ref_loss < lmi_loss:
                K, gain = design.K, "lmi"
    cert = certify_gain(ss, full, tau, N, K, weights, centres=centres, patch_length=lp,
                        design=design, n_max=n_max)
    if gain == "refined" and not cert.certified:
        lmi_cert = certify_gain(ss, full, tau, N, design.K, weights, centres=centres,
                                patch_length=lp, design=design, n_max=n_max)
        if lmi_cert.certified:
            K, gain, cert = design.K, "lmi", lmi_cert
    return CertifiedDesign(config=config, design=design, K=np.asarray(K), gain=gain,
                           certificate=cert, surrogate_loss=surrogate, lmi_loss=lmi_loss,
                           error=None, seconds=time.perf_counter() - t0)
