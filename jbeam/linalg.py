"""Small dense kernels written for vmapped batches on XLA's CPU backend.

Inside ``vmap`` every (n, n) matrix of a design becomes a (batch, n, n) array, and XLA
runs a ``dot_general`` of such tiny matrices as a batched GEMM call whose overhead
dwarfs its few hundred multiply-adds. Written as a broadcast product and a sum, the same
product is a loop fusion over the batch: 14 squarings of a 6 x 6 matrix took 4.9 us per
design as ``@`` and 1.2 us this way (batch 1 024, 2-core CPU; issue 18). A factorisation
of a few rows written out entry by entry likewise replaces one LAPACK call per matrix.
Use these where matrices have a few dozen rows at most; ``@`` elsewhere.
"""

from __future__ import annotations

import jax.numpy as jnp

__all__ = ["small_matmul", "cholesky_unrolled", "lower_inverse_unrolled"]


def small_matmul(a, b):
    """``a @ b`` for (..., i, k) and (..., k, j) as a broadcast product summed over k."""
    return jnp.sum(a[..., :, :, None] * b[..., None, :, :], axis=-2)


def cholesky_unrolled(G):
    """Lower Cholesky factor of a small (k, k) SPD matrix, column by column in jnp (no
    LAPACK call: a vmapped batch is the vector axis)."""
    k = G.shape[-1]
    cols = []
    for j in range(k):
        c = G[:, j]
        if j:
            Lp = jnp.stack(cols, axis=1)                       # (k, j)
            c = c - Lp @ Lp[j]
        d = jnp.sqrt(c[j])
        c = jnp.where(jnp.arange(k) >= j, c / d, 0.0)
        cols.append(c)
    return jnp.stack(cols, axis=1)


def lower_inverse_unrolled(L):
    """Inverse of a small lower-triangular matrix by forward substitution in jnp."""
    k = L.shape[-1]
    eye = jnp.eye(k, dtype=L.dtype)
    rows = []
    for i in range(k):
        r = eye[i]
        if i:
            r = r - L[i, :i] @ jnp.stack(rows)
        rows.append(r / L[i, i])
    return jnp.stack(rows)
