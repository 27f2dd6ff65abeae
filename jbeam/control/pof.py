"""The periodic-output-feedback gain K with ``Gamma_N K ~ G`` (SPEC §7, paper eqs 117-119).

Two routes:

* :func:`pof_gain_lmi` - host side, cvxpy, at fixed points. The LMIs
  ``[[-rho1 I, K], [K^T, -I]] < 0`` (``||K||^2 < rho1``) and
  ``[[-rho2 I, R], [R^T, -I]] < 0`` (``||R||^2 < rho2``) with R the residual. The raw
  problem mixes magnitudes of 1e-10 and 1e+3 (PITFALLS 5), so it is solved scaled:

  - states equilibrated by the diagonal ``S`` that balances ``Phi_tau``;
  - ``G~ = S G / ||S G||``, ``K = kappa K~`` with kappa the norm of the exact least-norm
    gain ``||pinv(S Gamma_N) S G||`` (so ``||K~|| ~ 1``), ``Gamma~ = S Gamma_N kappa / ||S G||``;
  - the residual is either the paper's ``R = Gamma~ K~ - G~`` (``residual="paper"``,
    relative to ``||S G||``) or, by default, the closed-loop perturbation it causes,
    ``R = S (Gamma_N K - G) C S^-1`` (``residual="closed_loop"``), because C amplifies
    the residual and a small relative residual has given an unstable loop.

  The solver status is checked (Clarabel first, SCS as fallback), both inequalities are
  re-verified in NumPy after unscaling, and the realised spectral radius of
  ``Phi_tau + Gamma_N K C`` is reported (it is a check, not the target).

* :func:`pof_gain_surrogate` - JAX, differentiable: the regularised least-norm
  ``K_mu = Gamma_N^T (Gamma_N Gamma_N^T + mu I)^-1 G`` on row-equilibrated matrices
  (a jnp Cholesky of the n x n Gram, :mod:`jbeam.linalg`). Gradients through it treat
  nothing as fixed.
"""

from __future__ import annotations

import dataclasses
import time
import warnings

import jax.numpy as jnp
import numpy as np

from jbeam.control.discretise import equilibrate
from jbeam.control.injection import spectral_radius
from jbeam.errors import DesignInfeasibleError, check_finite
from jbeam.linalg import small_cholesky, small_lower_inverse

__all__ = ["LmiResult", "pof_gain_lmi", "pof_gain_surrogate", "default_residual_bound"]

_ACCEPTED = ("optimal",)


@dataclasses.dataclass(frozen=True)
class LmiResult:
    """Outcome of the POF LMI (host side, NumPy arrays).

    Attributes:
        K: (N m, p) gain [V/V].
        status: solver status (``"optimal"``).
        solver: the solver that produced it.
        seconds: wall time of the solve [s].
        norm_K: ||K||_2 [V/V].
        residual_norm: ||R|| in the chosen residual measure (scaled, dimensionless).
        residual_bound: sqrt(rho2) used (scaled).
        rho_K: spectral radius of ``Phi_tau + Gamma_N K C``.
        mode: ``"min_norm"`` or ``"min_residual"``.
        residual: ``"closed_loop"`` or ``"paper"``.
        kappa: the gain scale, ``||pinv(S Gamma_N) S G||`` [V/V].
    """

    K: np.ndarray
    status: str
    solver: str
    seconds: float
    norm_K: float
    residual_norm: float
    residual_bound: float
    rho_K: float
    mode: str
    residual: str
    kappa: float


def default_residual_bound(rho_G: float) -> float:
    """sqrt(rho2) for the closed-loop residual: a quarter of G's stability margin."""
    return 0.25 * max(1.0 - rho_G, 1e-6)


def _scaled_problem(Phi_tau, Gamma_N, G, C, residual):
    s, _, _, _ = equilibrate(Phi_tau)
    SG_N = s[:, None] * Gamma_N
    SG = s[:, None] * G
    g = np.linalg.norm(SG, 2)
    if g == 0:
        raise DesignInfeasibleError("G is zero: every mode keeps its open-loop pole, "
                                    "nothing to realise (raise the damping targets)")
    # K = kappa K~ with kappa the norm of the exact least-norm gain, so ||K~|| ~ 1
    kappa = float(np.linalg.norm(np.linalg.pinv(SG_N) @ SG, 2))
    Gt, Gg = SG_N * (kappa / g), SG / g
    W = np.eye(G.shape[1]) if residual == "paper" else g * (C / s[None, :])
    return Gt, Gg, W, kappa


def _solve(problem, solver):
    import cvxpy as cp

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        try:
            if solver == "CLARABEL":
                problem.solve(solver=cp.CLARABEL, max_iter=500, tol_gap_abs=1e-10,
                              tol_gap_rel=1e-10, tol_feas=1e-10)
            else:
                problem.solve(solver=cp.SCS, max_iters=200_000, eps=1e-9)
        except cp.error.SolverError as exc:
            return f"solver_error: {exc}"
    return problem.status


def _checked_arguments(Phi_tau, Gamma_N, G, C, mode, residual, residual_bound, gain_bound):
    """Validate :func:`pof_gain_lmi`'s arguments; returns the four matrices as float
    NumPy arrays and ``residual_bound`` with its default filled in (``min_norm``).

    Raises:
        ValueError: a bad mode, residual measure or bound, naming it.
        NonFiniteError: a matrix with NaN or inf entries.
    """
    if mode not in ("min_norm", "min_residual"):
        raise ValueError(f"mode={mode!r}: must be 'min_norm' or 'min_residual'")
    if residual not in ("closed_loop", "paper"):
        raise ValueError(f"residual={residual!r}: must be 'closed_loop' or 'paper'")
    Phi_tau, Gamma_N, G, C = (np.asarray(a, dtype=float) for a in (Phi_tau, Gamma_N, G, C))
    for name, a in (("Phi_tau", Phi_tau), ("Gamma_N", Gamma_N), ("G", G), ("C", C)):
        check_finite(name, a)
    rho_G = spectral_radius(Phi_tau + G @ C)
    if residual_bound is None and mode == "min_norm":
        residual_bound = default_residual_bound(rho_G) if residual == "closed_loop" else 1e-4
    if mode == "min_residual" and (gain_bound is None or not gain_bound > 0):
        raise ValueError(f"gain_bound={gain_bound!r}: mode='min_residual' needs a ||K|| "
                         "limit > 0 [V/V]")
    if residual_bound is not None and not residual_bound > 0:
        raise ValueError(f"residual_bound={residual_bound!r}: must be > 0")
    return Phi_tau, Gamma_N, G, C, residual_bound


def _lmi_problem(Gt, Gg, W, kappa, mode, residual_bound, gain_bound):
    """The scaled LMIs (117)-(119) as a cvxpy problem in ``dK = K~ - K0``.

    Centred on the exact least-norm solution ``K0`` (``Gamma~ K0 = G~``): the residual is
    then ``Gamma~ dK W``, free of the cancellation ``Gamma~ K~ - G~`` that defeats the
    solvers. Returns ``(problem, dK, K0, rho1, rho2)``; of rho1 = ||K~||^2 and rho2 =
    ||R||^2 one is the variable minimised, the other the constant bound (``mode``).
    """
    import cvxpy as cp

    n, Nm = Gt.shape
    p = Gg.shape[1]
    K0 = np.linalg.pinv(Gt) @ Gg
    dK = cp.Variable((Nm, p))
    Kt = K0 + dK
    R = Gt @ dK @ W + (Gt @ K0 - Gg) @ W
    q = R.shape[1]
    if mode == "min_norm":       # minimise rho1 for the fixed rho2
        rho1, rho2 = cp.Variable(nonneg=True), cp.Constant(residual_bound**2)
        objective = cp.Minimize(rho1)
    else:                        # minimise rho2 for the fixed rho1 (voltage-limited)
        rho1, rho2 = cp.Constant((gain_bound / kappa) ** 2), cp.Variable(nonneg=True)
        objective = cp.Minimize(rho2)
    lmi1 = cp.bmat([[rho1 * np.eye(p), Kt.T], [Kt, np.eye(Nm)]])
    if mode == "min_norm":
        # congruence by diag(I/sqrt(rho2), I): [[I, R/e], [R^T/e, I]] >= 0, e = sqrt(rho2),
        # keeps a tight residual bound (rho2 ~ 1e-10) from wrecking the conditioning
        Re = R / residual_bound
        lmi2 = cp.bmat([[np.eye(n), Re], [Re.T, np.eye(q)]])
    else:
        lmi2 = cp.bmat([[rho2 * np.eye(n), R], [R.T, np.eye(q)]])
    cons = [0.5 * (lmi1 + lmi1.T) >> 0, 0.5 * (lmi2 + lmi2.T) >> 0]
    if mode == "min_residual" and residual_bound is not None:
        cons.append(rho2 <= residual_bound**2)
    return cp.Problem(objective, cons), dK, K0, rho1, rho2


def _verify_in_numpy(K, kappa, Gt, Gg, W, rho1, rho2):
    """Re-check both LMIs for the unscaled gain ``K`` [V/V] in NumPy.

    Returns:
        ``(norm_K, residual_norm, residual_bound, failure)``: ||K|| [V/V], ||R|| and
        sqrt(rho2) (scaled), and None or the reason the solver's answer fails.
    """
    norm_K = float(np.linalg.norm(K, 2))
    Rn = (Gt @ (K / kappa) - Gg) @ W
    res = float(np.linalg.norm(Rn, 2))
    bound_K = np.sqrt(max(float(rho1.value), 0.0)) * kappa
    bound_R = np.sqrt(max(float(rho2.value), 0.0))
    failure = None
    if norm_K > bound_K * (1 + 1e-5) + 1e-12 or res > bound_R * (1 + 1e-5) + 1e-12:
        failure = (f"returned optimal but the LMIs fail in NumPy (||K|| {norm_K:.4g} vs "
                   f"{bound_K:.4g}, residual {res:.3g} vs {bound_R:.3g})")
    return norm_K, res, bound_R, failure


def _relax_hint(failures, mode: str) -> str:
    """Which bound to relax, given every solver's failure."""
    if any("unstable" in f for f in failures):
        return "lower residual_bound (tighter realisation of G)"
    if mode == "min_residual":
        return "raise gain_bound (the ||K|| limit) or relax residual_bound"
    return "relax residual_bound"


def pof_gain_lmi(Phi_tau, Gamma_N, G, C, *, mode: str = "min_norm",
                 residual: str = "closed_loop", residual_bound: float | None = None,
                 gain_bound: float | None = None, solvers=("CLARABEL", "SCS"),
                 require_stable: bool = True) -> LmiResult:
    """Solve the POF LMIs for K (host side; NumPy in, NumPy out). Eqs (117)-(119).

    Args:
        Phi_tau: (n, n) tau-system transition.
        Gamma_N: (n, N m) lifted input matrix.
        G: (n, p) output-injection gain to realise.
        C: (p, n) output matrix.
        mode: ``"min_norm"`` - minimise rho1 = ||K||^2 for ``||R|| <= residual_bound``;
            ``"min_residual"`` - minimise rho2 = ||R||^2 for ``||K|| <= gain_bound``
            (a voltage-limited design); with ``residual_bound`` also given it is a hard
            limit and the problem may be infeasible.
        residual: ``"closed_loop"`` (default) or ``"paper"``, see the module docstring.
        residual_bound: sqrt(rho2) in the scaled residual measure. Default for
            ``min_norm``: :func:`default_residual_bound` of ``rho(Phi_tau + G C)``
            (closed loop) or 1e-4 (paper).
        gain_bound: ||K|| limit [V/V] (required for ``min_residual``).
        solvers: tried in order until one returns ``optimal`` and verifies.
        require_stable: raise if the realised closed loop is not Schur stable.

    Raises:
        DesignInfeasibleError: infeasible, inaccurate, failed verification, or unstable;
            the message says which bound to relax.
    """
    Phi_tau, Gamma_N, G, C, residual_bound = _checked_arguments(
        Phi_tau, Gamma_N, G, C, mode, residual, residual_bound, gain_bound)
    Gt, Gg, W, kappa = _scaled_problem(Phi_tau, Gamma_N, G, C, residual)
    problem, dK, K0, rho1, rho2 = _lmi_problem(Gt, Gg, W, kappa, mode, residual_bound,
                                               gain_bound)
    failures = []
    for solver in solvers:
        t0 = time.perf_counter()
        status = _solve(problem, solver)
        seconds = time.perf_counter() - t0
        if status not in _ACCEPTED or dK.value is None:
            failures.append(f"{solver}: {status}")
            if status in ("infeasible", "infeasible_inaccurate"):
                break
            continue
        K = kappa * (K0 + np.asarray(dK.value))
        norm_K, res, bound_R, failure = _verify_in_numpy(K, kappa, Gt, Gg, W, rho1, rho2)
        if failure is not None:
            failures.append(f"{solver}: {failure}")
            continue
        rho_K = spectral_radius(Phi_tau + Gamma_N @ K @ C)
        if require_stable and not rho_K < 1:
            failures.append(f"{solver}: closed loop unstable, rho(Phi_tau + Gamma_N K C) = "
                            f"{rho_K:.6g}")
            continue
        return LmiResult(K=K, status=status, solver=solver, seconds=seconds, norm_K=norm_K,
                         residual_norm=res, residual_bound=bound_R, rho_K=rho_K, mode=mode,
                         residual=residual, kappa=kappa)
    raise DesignInfeasibleError(f"POF LMI failed ({'; '.join(failures)}); "
                                f"{_relax_hint(failures, mode)}")


def pof_gain_surrogate(Gamma_N, G, mu: float = 1e-12):
    """Differentiable regularised least-norm K (N m, p) in JAX.

    ``K_mu = argmin ||S (Gamma_N K - G)||^2 + mu ||S Gamma_N||^2 ||K||^2`` with S the
    row equilibration of Gamma_N; tends to the exact least-norm ``pinv(Gamma_N) G`` as
    mu -> 0 when Gamma_N has full row rank. Solved on the row side,
    ``K~ = Gamma~^T (Gamma~ Gamma~^T + mu I)^-1 G~`` (an n x n Gram, n the states), by a
    Cholesky in jnp (:func:`jbeam.linalg.small_cholesky`; no LAPACK call per design: in
    a vmapped batch the designs are the vector axis; issue 18). The row-equilibrated
    Gamma_N is well conditioned (cond 2-22 median, 1e4 at most over random layouts of
    the paper's beam at N = 3..20), so the Gram's squared condition costs at most ~8
    digits and typically none. Where Gamma_N lacks full row rank (N m < n, which cannot place
    every pole anyway: PITFALLS 11) the error grows to ~eps / mu (1e-4), where the QR
    route this replaces gave ~1e-10.
    """
    s = 1.0 / jnp.linalg.norm(Gamma_N, axis=1)   # differentiated too: K_mu depends on S
    SG_N, SG = s[:, None] * Gamma_N, s[:, None] * G
    g_n = jnp.linalg.norm(SG_N)
    g = jnp.linalg.norm(SG)
    g = jnp.where(g > 0, g, 1.0)                 # G = 0 gives K = 0
    Gt, Gg = SG_N / g_n, SG / g
    gram = Gt @ Gt.T + mu * jnp.eye(Gt.shape[0], dtype=Gt.dtype)
    Linv = small_lower_inverse(small_cholesky(0.5 * (gram + gram.T)))
    Kt = Gt.T @ (Linv.T @ (Linv @ Gg))
    return Kt * (g / g_n)
