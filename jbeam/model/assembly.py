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
from jbeam.model.element import element_matrices, shear_strain_operator
from jbeam.model.laminate import sandwich_laminate
from jbeam.pytree import pytree_dataclass

__all__ = ["Assembly", "BlockTridiagonal", "assemble", "patch_coverage", "tip_dof", "dof_kinds",
           "uniform_core_matrices"]


@pytree_dataclass
class BlockTridiagonal:
    """A symmetric block-tridiagonal matrix of ``b`` blocks of 3 x 3 (one per free node).

    Attributes:
        diag: (b, 3, 3) diagonal blocks A[j, j].
        off: (b - 1, 3, 3) super-diagonal blocks A[j, j + 1] (A[j + 1, j] = off[j]^T).
    """

    diag: Any
    off: Any

    @property
    def n_blocks(self) -> int:
        return self.diag.shape[-3]

    def dense(self):
        """(3 b, 3 b) dense matrix, by a fixed einsum pattern (no scatter)."""
        b = self.n_blocks
        eye = jnp.asarray(np.eye(b), self.diag.dtype)
        shift = jnp.asarray(np.eye(b, k=1), self.diag.dtype)          # (j, j + 1)
        off = jnp.concatenate([self.off, jnp.zeros_like(self.diag[:1])])  # row j -> j + 1
        blocks = (jnp.einsum("ij,iab->iajb", eye, self.diag)
                  + jnp.einsum("ij,iab->iajb", shift, off)
                  + jnp.einsum("ji,jba->iajb", shift, off))
        return blocks.reshape(3 * b, 3 * b)

    def matmul(self, X):
        """``A @ X`` for X (3 b, k) in O(b k) work."""
        b = self.n_blocks
        Xb = X.reshape(b, 3, -1)
        # broadcast sums rather than tiny batched dots: under vmap they fuse
        mm = lambda A, B: jnp.sum(A[..., :, :, None] * B[..., None, :, :], axis=-2)
        tmm = lambda A, B: jnp.sum(A[..., :, :, None] * B[..., :, None, :], axis=-3)
        Y = mm(self.diag, Xb)
        if b > 1:
            up = mm(self.off, Xb[1:])                                    # A[j, j+1] x_{j+1}
            down = tmm(self.off, Xb[:-1])                                # A[j+1, j] x_j
            zero = jnp.zeros_like(Y[:1])
            Y = Y + jnp.concatenate([up, zero]) + jnp.concatenate([zero, down])
        return Y.reshape(X.shape)

    def masked(self, mask):
        """The matrix with only the entries whose row and column DOF kinds are in the
        (3,) bool ``mask`` (e.g. the u-u entries)."""
        m = jnp.asarray(np.outer(mask, mask), self.diag.dtype)
        return BlockTridiagonal(diag=self.diag * m, off=self.off * m)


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
        K_bands, M_bands: K and M in :class:`BlockTridiagonal` storage.
    """

    K: Any
    M: Any
    H: Any
    P: Any
    f_ext: Any
    core_fraction: Any
    K_bands: Any = None
    M_bands: Any = None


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


def _tridiagonal_blocks(elem):
    """Block-tridiagonal storage of the clamped global matrix from (n_el, 6, 6) element
    matrices, by slicing and one shifted add (no scatter).

    Free node i = 1..n_el is block row i - 1. Element e joins nodes e and e + 1, so block
    row j gets the lower-right block of element j and the upper-left block of element
    j + 1, and the coupling of rows j and j + 1 is element j + 1's upper-right block.
    """
    upper_left, coupling, lower_right = elem[:, :3, :3], elem[:, :3, 3:], elem[:, 3:, 3:]
    pad = jnp.zeros_like(upper_left[:1])
    diag = lower_right + jnp.concatenate([upper_left[1:], pad])
    return BlockTridiagonal(diag=diag, off=coupling[1:])


def _node_vectors(per_patch):
    """(P, n_el, 6) element vectors -> (P, 3 n_el) clamped nodal vectors (no scatter)."""
    pad = jnp.zeros_like(per_patch[:, :1, :3])
    nodes = per_patch[:, :, 3:] + jnp.concatenate([per_patch[:, 1:, :3], pad], axis=1)
    return nodes.reshape(per_patch.shape[0], 3 * per_patch.shape[1])


def uniform_core_matrices(beam, core_fraction):
    """Dense clamped (K, M) of ``beam`` with the same core fraction in every element (no
    patches; traceable): the reference beam of :func:`jbeam.model.modal.reference_start`."""
    n_el = beam.n_elements
    lam = sandwich_laminate(beam, jnp.asarray(core_fraction, dtype=jnp.float64))
    K_e, M_e = element_matrices(lam, jnp.asarray(beam.length / n_el, dtype=jnp.float64))
    K_e, M_e = (jnp.broadcast_to(a, (n_el, 6, 6)) for a in (K_e, M_e))
    return _tridiagonal_blocks(K_e).dense(), _tridiagonal_blocks(M_e).dense()


def assemble(config: Config) -> Assembly:
    """Assemble K, M, H, P and f_ext of the clamped beam with relaxed patch coverage.

    Each element's core is piezo by ``min(1, sum_j phi_je)`` over all patches (actuators
    and sensors), foam otherwise; patch j's vector is ``sum_e phi_je h_e`` (or ``p_e``).
    K and M are built in block-tridiagonal storage (:class:`BlockTridiagonal`, which
    the modal solver uses) and expanded to dense by a fixed pattern; nothing is
    scattered, and under ``jit`` the dense copies cost nothing unless used.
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
    K_bands, M_bands = _tridiagonal_blocks(K_e), _tridiagonal_blocks(M_e)

    e15 = beam.piezo.e15
    h_e = beam.shear_correction * beam.width * e15 * l * s_e    # (n_el, 6) [N/V]
    p_e = config.signal_gain * e15 * beam.width * l * s_e       # (n_el, 6)
    H = _node_vectors(act[:, :, None] * h_e[None]).T            # (n, m)
    P = _node_vectors(sen[:, :, None] * p_e[None]).T            # (n, p)
    f_ext = np.zeros(3 * n_el)
    f_ext[tip_dof(n_el)] = 1.0
    return Assembly(K=K_bands.dense(), M=M_bands.dense(), H=H, P=P,
                    f_ext=jnp.asarray(f_ext, K_e.dtype), core_fraction=fraction,
                    K_bands=K_bands, M_bands=M_bands)
