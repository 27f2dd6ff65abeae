"""Small dense kernels written for vmapped batches on XLA's CPU backend.

Inside ``vmap`` every (n, n) matrix of a design becomes a (batch, n, n) array, and XLA
runs a ``dot_general`` of such tiny matrices as a batched GEMM call whose overhead
dwarfs its few hundred multiply-adds. Written as a broadcast product and a sum, the same
product is a loop fusion over the batch: 14 squarings of a 6 x 6 matrix took 4.9 us per
design as ``@`` and 1.2 us this way (batch 1 024, 2-core CPU; issue 18). A factorisation
of a few rows written in jnp likewise replaces one LAPACK call per matrix.
Use these where matrices have a few dozen rows at most; ``@`` elsewhere.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

__all__ = ["small_matmul", "small_cholesky", "small_lower_inverse"]


def small_matmul(a, b):
    """``a @ b`` for (..., i, k) and (..., k, j) as a broadcast product summed over k."""
    return jnp.sum(a[..., :, :, None] * b[..., None, :, :], axis=-2)


def small_cholesky(G):
    """Lower Cholesky factor of a small (k, k) SPD matrix in jnp, one column per step
    of a ``fori_loop`` (no LAPACK call: a vmapped batch is the vector axis). Written out
    column by column instead, the iteration of :func:`jbeam.model.modal.subspace_eigh`
    compiled in 2.3 s rather than 1.0 s and ran no faster."""
    G = jnp.asarray(G)
    k = G.shape[-1]
    below = jnp.arange(k)

    def column(j, L):                      # L's columns >= j are still zero
        c = G[:, j] - L @ L[j]
        return L.at[:, j].set(jnp.where(below >= j, c / jnp.sqrt(c[j]), 0.0))

    return jax.lax.fori_loop(0, k, column, jnp.zeros_like(G))


def small_lower_inverse(L):
    """Inverse of a small (k, k) lower-triangular matrix by forward substitution in jnp,
    one row per step of a ``fori_loop``."""
    L = jnp.asarray(L)
    k = L.shape[-1]
    eye = jnp.eye(k, dtype=L.dtype)

    def row(i, inv):                       # inv's rows >= i are still zero
        return inv.at[i].set((eye[i] - L[i] @ inv) / L[i, i])

    return jax.lax.fori_loop(0, k, row, jnp.zeros_like(L))
