"""Mesh, relaxed patch coverage, and the global clamped matrices (SPEC §4-5).

Node i = 0..n_el carries (u, w, theta); global DOF ``3 i + k``. Node 0 is clamped and its
DOFs are dropped, so the free model has ``n = 3 n_el`` DOFs and DOF ``3 (i - 1) + k``
belongs to node i.

Sign convention (the one place it is stated): a positive actuator voltage V induces a
positive shear-force resultant ``G55 = kappa c e15 V``; its virtual work
``int G55 dgamma dx`` gives the nodal force ``f = h V`` with ``h_e = kappa c e15 l s_e``.
A sensor reads ``y = Gc dq_s/dt`` with charge ``q_s = e15 c l gamma_xz``, i.e.
``y = p^T qdot`` with ``p_e = Gc e15 c l s_e``. The tip load is a force along +w.
"""

from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from jax.scipy.special import erf

from jbeam.config import Config
from jbeam.element import element_matrices, shear_strain_operator
from jbeam.laminate import sandwich_laminate
from jbeam.pytree import pytree_dataclass

__all__ = ["Assembly", "assemble", "patch_coverage", "tip_dof", "dof_kinds"]


@pytree_dataclass
class Assembly:
    """Global clamped FE matrices.

    Attributes:
        K: (n, n) stiffness [N/m, N, N m].
        M: (n, n) consistent mass [kg, kg m, kg m^2].
        H: (n, m) actuator influence: nodal force per volt [N/V, N m/V].
        P: (n, p) sensor vectors: y = P^T qdot [V s/m, V s].
        f_ext: (n,) tip-load vector (1 at the tip w DOF) [-].
        core_fraction: (n_el,) piezo fraction of each element's core.
    """

    K: Any
    M: Any
    H: Any
    P: Any
    f_ext: Any
    core_fraction: Any


def tip_dof(n_elements: int) -> int:
    """Index of the tip transverse DOF (w of node n_el) in the clamped model."""
    return 3 * (n_elements - 1) + 1


def dof_kinds(n_elements: int) -> np.ndarray:
    """(n,) array of 'u', 'w', 't' naming each clamped DOF."""
    return np.array(["u", "w", "t"] * n_elements)


def _erf_antiderivative(u):
    return u * erf(u) + jnp.exp(-(u**2)) / jnp.sqrt(jnp.pi)


def patch_coverage(centres, length, beam_length, n_elements: int, smoothing: float = 0.0):
    """Fraction of each element covered by each patch, phi_je in [0, 1].

    With ``smoothing = 0`` this is the exact overlap
    ``|[x_j - l_p/2, x_j + l_p/2] & element e| / l`` (piecewise linear in x_j). With
    ``smoothing = sigma > 0`` the patch's indicator is convolved with a Gaussian of
    standard deviation sigma [m] before it is integrated over each element, so
    ``phi_je`` is smooth in x_j and its gradient never vanishes (also when the patch lies
    wholly inside one element); the patch's total coverage ``l sum_e phi_je`` stays l_p
    away from the beam ends. With l_p = l, centres at element mid-points and
    ``smoothing = 0`` it reproduces the discrete layout exactly.

    Args:
        centres: (P,) patch centres [m].
        length: patch length l_p [m].
        beam_length: L [m].
        n_elements: n_el.
        smoothing: sigma [m] (static).

    Returns:
        (P, n_el) coverage fractions.
    """
    centres = jnp.atleast_1d(jnp.asarray(centres, dtype=float))
    l = beam_length / n_elements
    e0 = jnp.arange(n_elements, dtype=centres.dtype) * l
    e1 = e0 + l
    a = (centres - 0.5 * length)[:, None]
    b = (centres + 0.5 * length)[:, None]
    if smoothing == 0.0:
        return jnp.clip(jnp.minimum(b, e1) - jnp.maximum(a, e0), 0.0, None) / l
    s = jnp.sqrt(2.0) * smoothing
    F = lambda t, edge: _erf_antiderivative((t - edge) / s)
    return s / (2 * l) * (F(e1, a) - F(e0, a) - F(e1, b) + F(e0, b))


def assemble(config: Config) -> Assembly:
    """Assemble K, M, H, P and f_ext of the clamped beam with relaxed patch coverage.

    Each element's core is piezo by ``min(1, sum_j phi_je)`` over all patches (actuators
    and sensors), foam otherwise; patch j's vector is ``sum_e phi_je h_e`` (or ``p_e``).
    """
    beam, patches = config.beam, config.patches
    n_el = beam.n_elements
    l = beam.length / n_el
    act = patch_coverage(patches.actuator_centres, patches.length, beam.length, n_el,
                         patches.smoothing)
    sen = patch_coverage(patches.sensor_centres, patches.length, beam.length, n_el,
                         patches.smoothing)
    fraction = jnp.minimum(1.0, act.sum(0) + sen.sum(0))
    lam = jax.vmap(lambda f: sandwich_laminate(beam, f))(fraction)
    l_vec = jnp.full((n_el,), l, dtype=fraction.dtype)
    K_e, M_e = jax.vmap(element_matrices)(lam, l_vec)          # (n_el, 6, 6)
    s_e = jax.vmap(shear_strain_operator)(lam, l_vec)           # (n_el, 6)

    n_full = 3 * (n_el + 1)
    dofs = 3 * np.arange(n_el)[:, None] + np.arange(6)[None, :]  # (n_el, 6)
    rows = np.broadcast_to(dofs[:, :, None], (n_el, 6, 6))
    cols = np.broadcast_to(dofs[:, None, :], (n_el, 6, 6))
    K = jnp.zeros((n_full, n_full), K_e.dtype).at[rows, cols].add(K_e)[3:, 3:]
    M = jnp.zeros((n_full, n_full), M_e.dtype).at[rows, cols].add(M_e)[3:, 3:]

    e15 = beam.piezo.e15
    h_e = beam.shear_correction * beam.width * e15 * l * s_e    # (n_el, 6) [N/V]
    p_e = config.signal_gain * e15 * beam.width * l * s_e       # (n_el, 6)

    def patch_vectors(coverage, vec_e):
        per_patch = coverage[:, :, None] * vec_e[None]           # (P, n_el, 6)
        full = jnp.zeros((coverage.shape[0], n_full), vec_e.dtype)
        full = full.at[:, dofs].add(per_patch)
        return full[:, 3:].T                                      # (n, P)

    H = patch_vectors(act, h_e)
    P = patch_vectors(sen, p_e)
    f_ext = jnp.zeros(3 * n_el, K.dtype).at[tip_dof(n_el)].set(1.0)
    return Assembly(K=K, M=M, H=H, P=P, f_ext=f_ext, core_fraction=fraction)
