"""The output-injection gain G: ``eig(Phi_tau + G C)`` at chosen poles (SPEC §7).

Poles: each mode keeps its natural frequency omega_i and gets damping
``max(zeta_target_i, zeta_open_i)`` - a mode is never made less damped than it is -
so ``s_i = -zeta_i omega_i +- j omega_i sqrt(1 - zeta_i^2)`` and ``z_i = exp(s_i tau)``.

Two routes to G:

* :func:`robust_injection_gain` - fixed points, host side: robust pole placement on the
  dual pair ``(Phi_tau^T, C^T)`` with ``scipy.signal.place_poles`` (not differentiable).
* :func:`parametric_injection_gain` - JAX, differentiable: parametric eigenstructure
  assignment. For pole z_i and free vector ``f_i in C^p``,
  ``v_i = (z_i I - Phi_tau^T)^-1 C^T f_i`` and ``G^T = F V^-1`` (conjugate f for
  conjugate poles, so G is real). A mode that keeps its open-loop pole uses the limit of
  that formula: its left eigenvector with ``f_i = 0`` (G does not touch it).

States are modal, ``x = (g, gdot)``: mode i owns states i and r + i.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import scipy.signal

from jbeam.control.discretise import equilibrate
from jbeam.errors import PoleError, check_finite

__all__ = ["pole_damping", "injection_poles", "validate_poles", "robust_injection_gain",
           "parametric_injection_gain", "default_free_vectors", "free_vectors_from_gain",
           "eigenstructure_gain", "open_loop_left_vectors",
           "full_pole_set",
           "spectral_radius"]


def pole_damping(zeta_open, zeta_target):
    """Damping ratio of each injection pole: ``max(target, open loop)``."""
    return jnp.maximum(jnp.asarray(zeta_target), jnp.asarray(zeta_open))


def injection_poles(omega, zeta_open, zeta_target, tau, frequency_ratio=None):
    """(r,) upper-half-plane discrete poles ``z_i = exp(s_i tau)`` (complex).

    ``s_i = a_i omega_i (-zeta_i + j sqrt(1 - zeta_i^2))`` with
    ``zeta_i = max(target, open)`` and ``a_i`` the frequency ratio (1 by default).

    Args:
        omega: (r,) natural frequencies [rad/s].
        zeta_open: (r,) open-loop damping ratios.
        zeta_target: (r,) target damping ratios in (0, 1).
        tau: sampling interval [s].
        frequency_ratio: (r,) pole frequency over the open-loop frequency (> 0).
    """
    zeta = pole_damping(zeta_open, zeta_target)
    w = omega if frequency_ratio is None else omega * frequency_ratio
    wt = w * tau
    return jnp.exp(jax.lax.complex(-zeta * wt, wt * jnp.sqrt(1.0 - zeta**2)))


def eigenstructure_gain(Phi_tau, C, poles_upper, F, keep=None, kept_vectors=None):
    """Differentiable G (n, p) with ``eig(Phi_tau + G C) = {z_i, conj(z_i)}`` (JAX).

    Parametric eigenstructure assignment: ``v_i = (z_i I - Phi_tau^T)^-1 C^T f_i``,
    ``G^T = F V^-1``. Each pair (v_i, f_i) is normalised by ``||v_i||``, which leaves G
    unchanged and makes a pole approaching an open-loop pole tend smoothly to "G leaves
    that pole alone" (``f_i / ||v_i|| -> 0``). Needs ``n = 2 len(poles_upper)``.

    Args:
        Phi_tau: (n, n); C: (p, n); poles_upper: (n/2,) complex, Im >= 0, distinct;
        F: (p, n/2) free vectors (real or complex).
        keep: optional (n/2,) bool (may be traced) - poles that stay open loop: their
            v_i is the given left eigenvector of Phi_tau (``kept_vectors[:, i]``) and
            f_i = 0, the exact limit of the formula (G does not touch that pole); their
            solve is shifted off the pole so no NaN enters values or gradients.
    """
    n = Phi_tau.shape[0]
    cplx = lambda a: a if jnp.iscomplexobj(a) else jax.lax.complex(a, jnp.zeros_like(a))
    Ft = cplx(F)
    rhs = cplx(C.T) @ Ft                                              # (n, r)
    if keep is not None:                  # never singular; those columns are replaced
        keep = jnp.asarray(keep)
        poles_upper = jnp.where(keep, poles_upper * (1 - 1e-3) + 1e-3, poles_upper)
    Mz = poles_upper[:, None, None] * cplx(jnp.eye(n, dtype=Phi_tau.dtype)) \
        - cplx(Phi_tau.T)[None]
    v = jnp.linalg.solve(Mz, rhs.T[:, :, None])[..., 0].T             # (n, r)
    scale = cplx(jnp.linalg.norm(v, axis=0))
    v, Ft = v / scale, Ft / scale
    if keep is not None:
        v = jnp.where(keep[None, :], kept_vectors, v)
        Ft = jnp.where(keep[None, :], jnp.zeros_like(Ft), Ft)
    V = jnp.concatenate([v, jnp.conj(v)], axis=1)
    Fc = jnp.concatenate([Ft, jnp.conj(Ft)], axis=1)
    return jnp.real(jnp.linalg.solve(V.T, Fc.T))


def validate_poles(poles, *, name: str = "poles") -> np.ndarray:
    """Check a full pole set: inside the unit circle, self-conjugate, distinct.

    Raises:
        PoleError: naming the offending pole.
    """
    poles = np.asarray(poles, dtype=complex).ravel()
    check_finite(name, poles)
    for z in poles:
        if abs(z) >= 1:
            raise PoleError(f"{name}: pole {z:.6g} has |z| = {abs(z):.6g} >= 1; discrete "
                            "poles must lie strictly inside the unit circle")
        if abs(z.imag) > 1e-12 * max(1.0, abs(z)):
            partners = np.abs(poles - np.conj(z)) <= 1e-10 * max(1.0, abs(z))
            if not np.any(partners):
                raise PoleError(f"{name}: pole {z:.6g} has no complex-conjugate partner; "
                                "the set must be self-conjugate for a real gain")
    d = np.abs(poles[:, None] - poles[None, :]) + np.eye(poles.size)
    i, j = np.unravel_index(np.argmin(d), d.shape)
    if poles.size > 1 and d[i, j] < 1e-9:
        raise PoleError(f"{name}: poles {poles[i]:.6g} and {poles[j]:.6g} coincide; keep the "
                        "targets distinct (two modes aliased to one pole at this tau?)")
    return poles


def full_pole_set(upper) -> np.ndarray:
    """Upper-half-plane poles plus their conjugates (host side)."""
    upper = np.asarray(upper, dtype=complex)
    return np.concatenate([upper, np.conj(upper)])


def spectral_radius(M) -> float:
    """max |eig(M)| (host side)."""
    return float(np.max(np.abs(np.linalg.eigvals(np.asarray(M)))))


def robust_injection_gain(Phi_tau, C, poles) -> np.ndarray:
    """G (n, p) with ``eig(Phi_tau + G C) = poles`` by robust placement (fixed points).

    Uses ``scipy.signal.place_poles`` (Kautz-Nichols-Van Dooren) on the dual pair of the
    equilibrated system and maps back, ``G = -F^T``.

    Raises:
        PoleError: invalid poles; or placement failed to reach them to 1e-6.
    """
    poles = validate_poles(poles)
    C = np.asarray(C, dtype=float)
    U, sv, _ = np.linalg.svd(C, full_matrices=False)
    q = int(np.sum(sv > 1e-12 * sv[0])) if sv.size and sv[0] > 0 else 0
    if 0 < q < C.shape[0]:
        # sensors that repeat each other (e.g. two charge sensors and one mode: C has
        # rank 1): KNV needs independent outputs - place on C's row space, G = G_q U_q^T
        U_q = U[:, :q]
        return robust_injection_gain(Phi_tau, U_q.T @ C, poles) @ U_q.T
    s, Phi_s, _, C_s = equilibrate(Phi_tau, C=C)
    c_scale = np.abs(C_s).max()
    try:
        result = scipy.signal.place_poles(Phi_s.T, (C_s / c_scale).T, poles, maxiter=100,
                                          rtol=1e-6)
    except ValueError as exc:
        raise PoleError(f"robust placement failed: {exc}") from None
    G = -(result.gain_matrix.T / c_scale) / s[:, None]
    achieved = np.linalg.eigvals(np.asarray(Phi_tau) + G @ np.asarray(C))
    err = max(np.min(np.abs(achieved - z)) for z in poles)
    if not err < 1e-6:
        raise PoleError(f"robust placement missed the poles by {err:.3g}; the sampled pair "
                        "may be nearly unobservable")
    return G


def default_free_vectors(C, r: int):
    """Free vectors f_i (p, r): mode i's output column, ``C[:, i] + C[:, r + i]`` (the
    velocity column for rate sensors, the displacement column for charge amplifiers;
    one of the two is zero).

    That is the output direction in which mode i is seen; it keeps V well conditioned
    for the usual layouts and is real, so conjugate poles share it.
    """
    return C[:, :r] + C[:, r:2 * r]


def free_vectors_from_gain(Phi_tau, C, G, poles_upper) -> np.ndarray:
    """f_i (p, r) complex that reproduce a given G: ``f_i = G^T v_i`` with v_i the
    eigenvector of ``(Phi_tau + G C)^T`` at each upper pole (host side)."""
    Acl_T = (np.asarray(Phi_tau) + np.asarray(G) @ np.asarray(C)).T
    w, V = np.linalg.eig(Acl_T)
    F = []
    for z in np.asarray(poles_upper):
        k = np.argmin(np.abs(w - z))
        F.append(np.asarray(G).T @ V[:, k])
    return np.stack(F, axis=1)


def open_loop_left_vectors(omega, zeta_open):
    """(2r, r) complex: column i is the left eigenvector of a modal ``Phi_tau`` for mode
    i's upper open-loop pole, ``(lambda_i + 2 zeta_i omega_i) e_i + e_{r+i}`` (underdamped
    modes; the eigenvectors of ``e^{A tau}`` are those of A)."""
    lam_plus_2sigma = jax.lax.complex(zeta_open * omega,
                                      omega * jnp.sqrt(1.0 - zeta_open**2))
    eye = jnp.eye(omega.shape[0], dtype=lam_plus_2sigma.dtype)
    return jnp.concatenate([lam_plus_2sigma * eye, eye], axis=0)


def parametric_injection_gain(Phi_tau, C, omega, zeta_open, zeta_target, tau, F=None):
    """Differentiable G (n, p) by parametric eigenstructure assignment (JAX).

    :func:`eigenstructure_gain` at :func:`injection_poles`; a mode whose target is at or
    below its open-loop damping keeps its pole (its left eigenvector, f_i = 0).

    Args:
        Phi_tau: (n, n) modal-state transition over tau (n = 2r).
        C: (p, n) output matrix.
        omega: (r,) natural frequencies [rad/s].
        zeta_open: (r,) open-loop damping ratios (``(alpha + beta omega^2) / (2 omega)``).
        zeta_target: (r,) target damping ratios.
        tau: sampling interval [s].
        F: (p, r) free vectors (real or complex); default :func:`default_free_vectors`.

    Returns:
        G (n, p) real, with ``eig(Phi_tau + G C)`` the injection poles.
    """
    r = omega.shape[0]
    F = default_free_vectors(C, r) if F is None else F
    return eigenstructure_gain(Phi_tau, C, injection_poles(omega, zeta_open, zeta_target, tau),
                               F, keep=zeta_target <= zeta_open,
                               kept_vectors=open_loop_left_vectors(omega, zeta_open))
