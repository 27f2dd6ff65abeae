"""Modal analysis: the clamped generalised eigenproblem, mode kinds, selection, signs.

``K phi = omega^2 M phi`` is reduced with the Cholesky factor ``M = L L^T`` to the
standard symmetric problem ``(L^-1 K L^-T) v = omega^2 v``, ``phi = L^-T v``, because
``jax.scipy.linalg.eigh`` has no generalised form. Modes are mass-normalised
(``Phi^T M Phi = I``).

Sign convention: each mode's tip transverse component is positive; where that component
is negligible (< 1e-8 of the mode's largest |w|), the largest-|w| component is positive.
The sign factor is a stop-gradient, so gradients are smooth.
"""

from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp
import jax.scipy.linalg as jsl

from jbeam.assembly import Assembly, dof_kinds, tip_dof
from jbeam.errors import NearDegenerateModesError
from jbeam.pytree import pytree_dataclass

__all__ = ["ModalModel", "generalised_eigh", "modal_model", "axial_fraction",
           "check_mode_separation"]


@pytree_dataclass
class ModalModel:
    """A reduced modal model.

    Attributes:
        omega: (r,) natural frequencies [rad/s] of the kept modes, ascending.
        T: (n, r) mass-normalised mode shapes.
        is_axial: (r,) bool, the kinetic energy of the mode lies mostly in u DOFs.
        indices: (r,) positions of the kept modes in the full ascending spectrum.
        relative_gap: smallest ``(omega_j^2 - omega_i^2) / omega_i^2`` between consecutive
            eigenvalues up to and including the first one not kept.
    """

    omega: Any
    T: Any
    is_axial: Any
    indices: Any
    relative_gap: Any


def generalised_eigh(K, M):
    """Eigenpairs of ``K phi = lambda M phi`` through Cholesky reduction.

    Args:
        K: (n, n) symmetric stiffness.
        M: (n, n) symmetric positive-definite mass.

    Returns:
        lam (n,) ascending [rad^2/s^2], Phi (n, n) with ``Phi^T M Phi = I``.
    """
    Lc = jnp.linalg.cholesky(M)
    X = jsl.solve_triangular(Lc, K, lower=True)                 # L^-1 K
    A = jsl.solve_triangular(Lc, X.T, lower=True)               # L^-1 K L^-T (sym)
    lam, V = jnp.linalg.eigh(0.5 * (A + A.T))
    Phi = jsl.solve_triangular(Lc.T, V, lower=False)
    return lam, Phi


def axial_fraction(Phi, M, n_elements: int):
    """(k,) share of each mode's kinetic energy in the u DOFs (diagonal blocks of M)."""
    is_u = jnp.asarray(dof_kinds(n_elements) == "u")
    Mu = jnp.where(is_u[:, None] & is_u[None, :], M, 0.0)
    Mb = jnp.where(~is_u[:, None] & ~is_u[None, :], M, 0.0)
    eu = jnp.einsum("ik,ij,jk->k", Phi, Mu, Phi)
    eb = jnp.einsum("ik,ij,jk->k", Phi, Mb, Phi)
    return eu / (eu + eb)


def _canonical_signs(Phi, n_elements: int):
    w_rows = jnp.asarray(dof_kinds(n_elements) == "w")
    tip = Phi[tip_dof(n_elements)]
    w_abs = jnp.where(w_rows[:, None], jnp.abs(Phi), 0.0)
    largest = Phi[jnp.argmax(w_abs, axis=0), jnp.arange(Phi.shape[1])]
    use_tip = jnp.abs(tip) > 1e-8 * jnp.max(w_abs, axis=0)
    sign = jnp.where(use_tip, jnp.sign(tip), jnp.sign(largest))
    sign = jnp.where(sign == 0, 1.0, sign)
    return Phi * jax.lax.stop_gradient(sign)[None, :]


def modal_model(assembly: Assembly, n_modes: int | None, *, bending_only: bool = True
                ) -> ModalModel:
    """Keep the ``n_modes`` lowest bending modes (or all modes with ``n_modes=None``).

    Args:
        assembly: global matrices.
        n_modes: r (static) or ``None`` for the full-order model (every mode).
        bending_only: count only bending modes (SPEC §6); ignored for the full model.
    """
    n = assembly.K.shape[0]
    n_el = n // 3
    lam, Phi = generalised_eigh(assembly.K, assembly.M)
    Phi = _canonical_signs(Phi, n_el)
    axial = axial_fraction(Phi, assembly.M, n_el) > 0.5
    if n_modes is None:
        idx = jnp.arange(n)
    else:
        key = jnp.arange(n) + (jnp.where(axial, n, 0) if bending_only else 0)
        idx = jnp.argsort(jax.lax.stop_gradient(key))[:n_modes]
    lam_k = lam[idx]
    # gaps between consecutive eigenvalues up to the first not kept
    last = jnp.max(idx) + 1
    lam_s = jax.lax.stop_gradient(lam)
    gaps = (lam_s[1:] - lam_s[:-1]) / jnp.abs(lam_s[:-1])
    gaps = jnp.where(jnp.arange(n - 1) < jnp.minimum(last, n - 1), gaps, jnp.inf)
    return ModalModel(omega=jnp.sqrt(lam_k), T=Phi[:, idx], is_axial=axial[idx],
                      indices=idx, relative_gap=jnp.min(gaps) if n > 1 else jnp.inf)


def check_mode_separation(modal: ModalModel, tol: float = 1e-6) -> None:
    """Raise :class:`NearDegenerateModesError` if kept modes are nearly repeated.

    Eigenvector gradients scale with ``1 / (lambda_i - lambda_j)``; below ``tol`` they
    are meaningless (SPEC §6, PITFALLS 3).
    """
    gap = float(modal.relative_gap)
    if not gap > tol:
        raise NearDegenerateModesError(
            f"kept modes (or the first dropped one) are nearly repeated: relative "
            f"eigenvalue gap {gap:.3g} <= {tol:g}; gradients would be NaN or huge. Move "
            "patches or change the stack so that bending and axial modes separate.")
