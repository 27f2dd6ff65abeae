"""Modal analysis: the clamped generalised eigenproblem, mode kinds, selection, signs.

``K phi = omega^2 M phi`` is reduced with the Cholesky factor ``M = L L^T`` to the
standard symmetric problem ``(L^-1 K L^-T) v = omega^2 v``, ``phi = L^-T v``, because
``jax.scipy.linalg.eigh`` has no generalised form. Modes are mass-normalised
(``Phi^T M Phi = I``).

Sign convention: each mode's tip transverse component is positive; where that component
is negligible (< 1e-8 of the mode's largest |w|), the largest-|w| component is positive.
The sign factor is a stop-gradient, so gradients are smooth.

Solvers (``modal_model(..., method=...)``):

* ``"subspace"`` (default for the r lowest modes): K and M are block-tridiagonal (3 x 3
  blocks, one per free node), so K is factorised once by a block Cholesky in O(n_el)
  (closed-form 3 x 3 blocks, written elementwise so that a vmapped batch is the vector
  axis) and a block of ``k`` vectors is iterated ``X <- orth_M(K^-1 M X)`` (inverse
  subspace iteration; each step O(n_el k)), followed by one Rayleigh-Ritz solve of
  size k. Mode i converges as ``(lambda_i / lambda_{k+1})^t``; the residual of every
  kept mode is returned so that callers can check it. Gradients are those of the
  iteration itself (a fixed number of steps, reverse-differentiable): the Ritz values
  and the span of the converged subspace are smooth functions of K and M, and their
  derivatives converge at the same rate as the values.
* ``"dense"``: the Cholesky-reduced dense ``eigh`` of every mode (O(n^3)); used for the
  full spectrum (``n_modes=None``, spillover checks).
* ``"auto"`` (the default): the banded iteration from ``SUBSPACE_MIN_DOFS`` DOFs up; below
  it the same iteration on the dense K, M (one LAPACK Cholesky of K, then products;
  LAPACK's ``eigh`` of the paper's 24 DOFs costs ~80 us per matrix on the CI CPU),
  differentiated as ``eigh`` is (a custom JVP), while the subspace is at most half the
  DOFs; ``eigh`` otherwise. The sweep starts that iteration from the modes of the same
  beam with a uniform core (:func:`reference_start`) and takes fewer steps.
"""

from __future__ import annotations

from functools import partial
from typing import Any

import jax
import jax.numpy as jnp
import jax.scipy.linalg as jsl
import numpy as np

from jbeam.errors import NearDegenerateModesError
from jbeam.linalg import small_cholesky, small_lower_inverse
from jbeam.model.assembly import (
    Assembly,
    BlockTridiagonal,
    dof_kinds,
    tip_dof,
    uniform_core_matrices,
)
from jbeam.pytree import pytree_dataclass

__all__ = ["ModalModel", "generalised_eigh", "modal_model", "axial_fraction",
           "check_mode_separation", "block_cholesky", "block_cholesky_solve",
           "subspace_eigh", "SUBSPACE_MIN_DOFS",
           "DENSE_SUBSPACE_ITERATIONS", "DENSE_WARM_ITERATIONS", "SUBSPACE_ITERATIONS",
           "reference_start"]


@pytree_dataclass
class ModalModel:
    """A reduced modal model.

    Attributes:
        omega: (r,) natural frequencies [rad/s] of the kept modes, ascending.
        T: (n, r) mass-normalised mode shapes.
        is_axial: (r,) bool, the kinetic energy of the mode lies mostly in u DOFs.
        indices: (r,) positions of the kept modes in the full ascending spectrum.
        relative_gap: smallest ``(omega_j^2 - omega_i^2) / omega_i^2`` between consecutive
            eigenvalues up to and including the first one not kept; NaN if the subspace
            solver did not hold enough converged bending modes.
        residual: largest relative residual ``||K phi - lambda M phi|| / ||lambda M phi||``
            of the kept modes (0 for the dense solver, which is exact to round-off).
    """

    omega: Any
    T: Any
    is_axial: Any
    indices: Any
    relative_gap: Any
    residual: Any = 0.0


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


# ---- block-tridiagonal Cholesky (3 x 3 blocks, written elementwise) -------------------

def _mm(A, B):
    """A @ B for small trailing matrices, as a broadcast sum (fuses under vmap)."""
    return jnp.sum(A[..., :, :, None] * B[..., None, :, :], axis=-2)


def _tmm(A, B):
    """A^T @ B for small trailing matrices."""
    return jnp.sum(A[..., :, :, None] * B[..., :, None, :], axis=-3)


def _chol3_inverse(S):
    """L^-1 for the Cholesky factor L of a (3, 3) SPD block (closed form)."""
    l00 = jnp.sqrt(S[0, 0])
    l10, l20 = S[1, 0] / l00, S[2, 0] / l00
    l11 = jnp.sqrt(S[1, 1] - l10**2)
    l21 = (S[2, 1] - l20 * l10) / l11
    l22 = jnp.sqrt(S[2, 2] - l20**2 - l21**2)
    i00, i11, i22 = 1 / l00, 1 / l11, 1 / l22
    i10 = -l10 * i00 * i11
    i21 = -l21 * i11 * i22
    i20 = -(l20 * i00 + l21 * i10) * i22
    z = jnp.zeros_like(l00)
    return jnp.stack([jnp.stack([i00, z, z]), jnp.stack([i10, i11, z]),
                      jnp.stack([i20, i21, i22])])


def block_cholesky(A: BlockTridiagonal):
    """Block Cholesky ``A = L L^T`` of an SPD block-tridiagonal matrix, O(b).

    Returns ``(Linv, W)``: the inverses of the diagonal factor blocks (b, 3, 3), and
    ``W_j = L_j^-1 A[j, j+1]`` (b - 1, 3, 3), so that ``L[j+1, j] = W_j^T``.
    """
    Linv0 = _chol3_inverse(A.diag[0])
    if A.n_blocks == 1:
        return Linv0[None], A.off

    def step(Linv_prev, xs):
        D, U = xs
        W = _mm(Linv_prev, U)
        Linv = _chol3_inverse(D - _tmm(W, W))
        return Linv, (Linv, W)

    _, (Linv, W) = jax.lax.scan(step, Linv0, (A.diag[1:], A.off))
    return jnp.concatenate([Linv0[None], Linv]), W


def block_cholesky_solve(factor, B, *, unroll=8):
    """``A^-1 B`` for B (3 b, k) from :func:`block_cholesky`'s factor, O(b k)."""
    Linv, W = factor
    b = Linv.shape[0]
    Bb = B.reshape(b, 3, -1)
    unroll = 1
    y0 = _mm(Linv[0], Bb[0])
    if b == 1:
        return _tmm(Linv[0], y0).reshape(B.shape)

    def forward(y_prev, xs):                    # y_j = L_j^-1 (b_j - W_{j-1}^T y_{j-1})
        Li, Wp, bj = xs
        y = _mm(Li, bj - _tmm(Wp, y_prev))
        return y, y

    _, y = jax.lax.scan(forward, y0, (Linv[1:], W, Bb[1:]), unroll=unroll)
    y = jnp.concatenate([y0[None], y])
    x_last = _tmm(Linv[-1], y[-1])

    def backward(x_next, xs):                   # x_j = L_j^-T (y_j - W_j x_{j+1})
        Li, Wj, yj = xs
        x = _tmm(Li, yj - _mm(Wj, x_next))
        return x, x

    _, x = jax.lax.scan(backward, x_last, (Linv[:-1], W, y[:-1]), reverse=True,
                        unroll=unroll)
    return jnp.concatenate([x, x_last[None]]).reshape(B.shape)


def _m_orthonormalise(X, M_matmul, passes: int = 2):
    """An M-orthonormal basis of span(X), in column order (Cholesky QR, twice: the
    second pass restores orthogonality lost to cond(X)^2 in the first). ``M_matmul(X)``
    is ``M @ X``. Inside the iteration one pass per step suffices (only the span is
    carried on); the last step takes both."""
    for _ in range(passes):
        G = X.T @ M_matmul(X)
        X = X @ small_lower_inverse(small_cholesky(0.5 * (G + G.T))).T
    return X


def _start_basis(n: int, k: int, dtype):
    """A fixed, deterministic (n, k) starting block (seeded normal numbers)."""
    return jnp.asarray(np.random.default_rng(20261213).standard_normal((n, k)), dtype)


#: steps of the banded iteration (:func:`subspace_eigh`'s default)
SUBSPACE_ITERATIONS = 6


def _operators(K, M):
    """``(n, K_matmul, M_matmul, K_solve)`` for block-tridiagonal or dense (n, n) K, M.

    Block-tridiagonal: the O(n_el) block Cholesky of K. Dense: one LAPACK Cholesky of K
    and ``D = K^-1 M`` formed once, so that each step of the iteration is one product
    (``@``: :func:`jbeam.linalg.small_matmul` measured 2x slower on these 24 x 24 x 8
    products, whose broadcast temporaries XLA reduces along a strided axis)."""
    if isinstance(K, BlockTridiagonal):
        factor = block_cholesky(K)
        return (3 * K.n_blocks, K.matmul, M.matmul,
                lambda X: block_cholesky_solve(factor, M.matmul(X)))
    # K and M are symmetric by construction: no symmetrising copy before LAPACK's
    # Cholesky, and LAPACK gets their transposes (the same values in the column-major
    # layout it needs): in a trace the copies feeding it took 2.3-2.5 us per design
    # instead of 3-4, though XLA still forms each matrix in both layouts
    Kt, Mt = jnp.swapaxes(K, -1, -2), jnp.swapaxes(M, -1, -2)
    D = jsl.cho_solve((jnp.linalg.cholesky(Kt, symmetrize_input=False), True), Mt)
    return K.shape[0], (lambda X: K @ X), (lambda X: M @ X), (lambda X: D @ X)


def subspace_eigh(K, M, k: int, *, iterations: int = SUBSPACE_ITERATIONS, start=None):
    """The k lowest eigenpairs of ``K phi = lambda M phi`` by inverse subspace iteration.

    Args:
        K, M: SPD stiffness and mass, both :class:`BlockTridiagonal` (3 b DOFs; each
            step O(b k)) or both dense (n, n) (``K^-1 M`` formed once by a Cholesky of
            K; each step one (n, n) x (n, k) product - for the few dozen DOFs of a
            coarse mesh, where it beats LAPACK's dense ``eigh``: module docstring).
        k: subspace size (static); the lowest pairs are accurate first.
        iterations: number of ``K^-1 M`` steps (static, at least 1).
        start: optional (n, j <= k) starting vectors (e.g. a base design's modes, a warm
            start); the remaining columns are the fixed deterministic start block.

    Returns:
        lam (k,) ascending Ritz values [rad^2/s^2], Phi (n, k) with ``Phi^T M Phi = I``,
        and the relative residuals (k,) ``||K phi - lambda M phi|| / ||lambda M phi||``.
    """
    n, K_matmul, M_matmul, step = _operators(K, M)
    dtype = jnp.result_type(K.diag if isinstance(K, BlockTridiagonal) else K)
    Q = _start_basis(n, k, dtype)
    if start is not None:
        j = start.shape[1]
        Q = jnp.concatenate([jnp.asarray(start, dtype), Q[:, j:]], axis=1)
    # the start block need not be M-orthonormal: the first step normalises it. One
    # Cholesky-QR pass per step carries the span (1.3x faster at 24 DOFs, the same
    # residuals), two on the last one make the Rayleigh-Ritz basis M-orthonormal.
    Q = jax.lax.fori_loop(0, max(iterations, 1) - 1,
                          lambda _, Q: _m_orthonormalise(step(Q), M_matmul, passes=1), Q)
    Q = _m_orthonormalise(step(Q), M_matmul)
    KQ = K_matmul(Q)
    reduced = Q.T @ KQ
    lam, V = jnp.linalg.eigh(0.5 * (reduced + reduced.T))
    Phi = Q @ V
    MPhi = M_matmul(Phi)
    R = KQ @ V - MPhi * lam[None, :]
    residual = jnp.linalg.norm(R, axis=0) / (jnp.abs(lam) * jnp.linalg.norm(MPhi, axis=0))
    return lam, Phi, residual


@partial(jax.custom_jvp, nondiff_argnums=(3, 4))
def _dense_subspace_eigh(K, M, start, k: int, iterations: int):
    """:func:`subspace_eigh` on dense (n, n) K, M (from ``start`` if not None),
    differentiated as LAPACK's eigh is.

    The forward pass is the iteration (1.8x faster than ``eigh`` at the paper's 24 DOFs
    in a batch); reverse-differentiating its ``fori_loop``s made value_and_grad of the
    whole pipeline 1.2-1.5x slower than through ``eigh``, whose derivative is a closed
    form. So the tangents are those of the Cholesky-reduced dense ``eigh``
    (:func:`generalised_eigh`) of the same K, M, restricted to the k lowest pairs and
    aligned in sign with the iteration's vectors (equal values up to round-off: the
    iteration's pairs are converged, ``tests/test_eigensolve.py``). The residuals and
    the starting block get a zero tangent (a diagnostic; a guess)."""
    return subspace_eigh(K, M, k, iterations=iterations, start=start)


@_dense_subspace_eigh.defjvp
def _dense_subspace_eigh_jvp(k, iterations, primals, tangents):
    K, M, start = primals
    dK, dM, _ = tangents
    lam, Phi, res = _dense_subspace_eigh(K, M, start, k, iterations)
    (_, Phi_ref), (dlam, dPhi) = jax.jvp(generalised_eigh, (K, M), (dK, dM))
    sign = jnp.sign(jnp.sum(Phi * (M @ Phi_ref[:, :k]), axis=0))
    return (lam, Phi, res), (dlam[:k], dPhi[:, :k] * sign, jnp.zeros_like(res))


def reference_start(config, k: int | None = None):
    """(n, k) starting block for the dense-matrix iteration of ``config``'s designs: the
    lowest modes of the same beam with a uniform foam core (no patches), computed
    eagerly (outside any traced batch) and returned as a NumPy array.

    Patches move the modes of a design, not this far: on 1 024 random layouts of the
    paper's beam the kept modes reach round-off in 5-6 steps from it against 7 from the
    fixed random start (:data:`DENSE_WARM_ITERATIONS`; a base layout's own modes, or a
    uniform core of another fraction, do no better; issue 18).
    ``k`` defaults to the subspace size of ``config.n_modes``. None where
    :func:`modal_model`'s ``auto`` route is not that iteration (a mesh of
    :data:`SUBSPACE_MIN_DOFS` DOFs or more, a subspace over half the DOFs)."""
    n = 3 * config.beam.n_elements
    k = _subspace_size(config.n_modes, n) if k is None else k
    if _auto_solver(n, k) != "dense iteration":
        return None
    return np.asarray(_uniform_core_modes(config.beam)[:, :k])


@jax.jit
def _uniform_core_modes(beam):
    # compiled: op by op the first call took 2.4 s in a fresh process
    return generalised_eigh(*uniform_core_matrices(beam, 0.0))[1]


def axial_fraction(Phi, M, n_elements: int):
    """(k,) share of each mode's kinetic energy in the u DOFs (diagonal blocks of M)."""
    is_u = np.asarray(dof_kinds(n_elements) == "u")
    # the masks on the rows of Phi rather than on M: no masked copies of M (under vmap
    # they were two (batch, n, n) select fusions)
    Pu = Phi * jnp.asarray(is_u, Phi.dtype)[:, None]
    Pb = Phi - Pu
    eu = jnp.sum(Pu * (M @ Pu), axis=0)
    eb = jnp.sum(Pb * (M @ Pb), axis=0)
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


def _banded_axial_fraction(Phi, M: BlockTridiagonal):
    is_u = np.array([True, False, False])
    eu = jnp.sum(Phi * M.masked(is_u).matmul(Phi), axis=0)
    eb = jnp.sum(Phi * M.masked(~is_u).matmul(Phi), axis=0)
    return eu / (eu + eb)


def _gap_up_to(lam, last, count):
    """Smallest relative gap between consecutive entries of lam[:count] up to index last."""
    lam_s = jax.lax.stop_gradient(lam[:count])
    if count < 2:
        return jnp.asarray(jnp.inf, lam.dtype)
    gaps = (lam_s[1:] - lam_s[:-1]) / jnp.abs(lam_s[:-1])
    gaps = jnp.where(jnp.arange(count - 1) < jnp.minimum(last, count - 1), gaps, jnp.inf)
    return jnp.min(gaps)


def _subspace_size(n_modes: int, n: int) -> int:
    return min(n, 2 * n_modes + 2)


#: ``method="auto"`` iterates on the banded matrices from this many DOFs up. Measured on
#: the 2-core CI CPU (FE + modes, one design, r = 3): n_el = 8 dense 0.49 ms / banded
#: subspace 1.07 ms, n_el = 32 dense 8.0 ms / banded 1.4 ms, n_el = 128 258 ms / 4.3 ms.
#: Below it the iteration runs on the dense matrices (:func:`subspace_eigh`).
SUBSPACE_MIN_DOFS = 60

def _auto_solver(n: int, k: int, bands: bool = True) -> str:
    """What ``method="auto"`` runs for a subspace of k of n DOFs: ``"banded"`` (from
    :data:`SUBSPACE_MIN_DOFS` DOFs up, where the assembly has bands), ``"dense
    iteration"`` or ``"eigh"``. The iteration runs on dense matrices only for a subspace
    of at most half the DOFs: ``K^-1 M Q`` from the start block is too ill-conditioned
    for the Cholesky QR when k nears n (k = 20 of 24 gave NaN), and LAPACK's eigh is as
    cheap there."""
    if bands and k < n and n >= SUBSPACE_MIN_DOFS:
        return "banded"
    return "dense iteration" if 2 * k <= n else "eigh"


#: steps of the iteration on dense matrices (below :data:`SUBSPACE_MIN_DOFS`) from the
#: fixed random start: on 1 024 random layouts of the paper's beam (k = 8) the largest
#: residual of the four lowest Ritz pairs (the first dropped mode among them) is 6e-7
#: after 6 steps, 1e-9 after 8, 3e-12 after 10 (issue 18); each step is one 24 x 8
#: product, so the default path runs to round-off.
DENSE_SUBSPACE_ITERATIONS = 10

#: the same from a warm start (:func:`reference_start`, what the sweep passes). On the
#: same 1 024 layouts the largest residual of the modes :func:`modal_model` keeps (the
#: three bending modes, which is what it reports; not the four lowest pairs above) is
#: 8e-12 after 5 warm steps and 2.6e-12 after 6 (cold: 4e-9 after 5, 5e-11 after 6,
#: 2.4e-12 after 7; the shapes equal the dense eigh's to 9e-13 from there); 6 keeps a
#: step in hand (issue 18)
DENSE_WARM_ITERATIONS = 6


def modal_model(assembly: Assembly, n_modes: int | None, *, bending_only: bool = True,
                method: str = "auto", subspace: int | None = None,
                iterations: int | None = None, start=None) -> ModalModel:
    """Keep the ``n_modes`` lowest bending modes (or all modes with ``n_modes=None``).

    Args:
        assembly: global matrices.
        n_modes: r (static) or ``None`` for the full-order model (every mode).
        bending_only: count only bending modes (SPEC §6); ignored for the full model.
        method: ``"subspace"`` (banded inverse subspace iteration, O(n_el)), ``"dense"``
            (LAPACK's ``eigh`` of every mode, O(n^3)) or ``"auto"``: the iteration for
            ``n_modes`` modes - banded from ``SUBSPACE_MIN_DOFS`` DOFs up, on the dense
            matrices below (one Cholesky, then products: 1.8x faster than ``eigh`` at
            the paper's 24 DOFs, batch 1 024) while the subspace is at most half the
            DOFs - and ``"dense"`` otherwise (and for ``n_modes=None``).
        subspace: k, the subspace size of the iterative solver (default ``2 r + 2``);
            the kept bending modes and the first dropped mode must lie in its lowest
            ``k - 2`` Ritz pairs, else ``omega`` and ``relative_gap`` are NaN.
        iterations: inverse-iteration steps of the subspace solver (static; default 6
            (:data:`SUBSPACE_ITERATIONS`) banded; on dense matrices
            :data:`DENSE_SUBSPACE_ITERATIONS`, or :data:`DENSE_WARM_ITERATIONS` from a
            ``start``).
        start: optional (n, j) warm-start vectors for the subspace solver (e.g.
            :func:`reference_start`, which the sweep passes; with j = k the dense
            iteration defaults to :data:`DENSE_WARM_ITERATIONS` steps).
    """
    n = assembly.K.shape[0]
    n_el = n // 3
    if method not in ("auto", "subspace", "dense"):
        raise ValueError(f"method={method!r}: must be 'auto', 'subspace' or 'dense'")
    k = None if n_modes is None else (subspace or _subspace_size(n_modes, n))
    if k is not None and not n_modes <= k <= n:
        raise ValueError(f"subspace={k}: must lie in [n_modes={n_modes}, n={n}]")
    if method == "subspace" and (n_modes is None or assembly.K_bands is None):
        raise ValueError("method='subspace' needs n_modes and an assembly with K_bands")
    solver = ("eigh" if n_modes is None or method == "dense" else
              "banded" if method == "subspace" else
              _auto_solver(n, k, bands=assembly.K_bands is not None))
    banded, use_subspace = solver == "banded", solver != "eigh"
    if not use_subspace:
        lam, Phi = generalised_eigh(assembly.K, assembly.M)
    elif banded:
        lam, Phi, res = subspace_eigh(
            assembly.K_bands, assembly.M_bands, k, start=start,
            iterations=SUBSPACE_ITERATIONS if iterations is None else iterations)
    else:
        # the warm default only for a whole starting block (reference_start's): a
        # partial one is filled with the cold start's columns
        warm = start is not None and start.shape[1] == k
        its = iterations if iterations is not None else (
            DENSE_WARM_ITERATIONS if warm else DENSE_SUBSPACE_ITERATIONS)
        lam, Phi, res = _dense_subspace_eigh(
            assembly.K, assembly.M, None if start is None else jnp.asarray(start), k, its)
    count = k if use_subspace else n
    Phi = _canonical_signs(Phi, n_el)
    axial = (_banded_axial_fraction(Phi, assembly.M_bands) if banded
             else axial_fraction(Phi, assembly.M, n_el)) > 0.5
    residual = jnp.zeros((), lam.dtype)
    if n_modes is None:
        idx = jnp.arange(n)
    else:
        key = jnp.arange(count) + (jnp.where(axial, count, 0) if bending_only else 0)
        idx = jnp.argsort(jax.lax.stop_gradient(key))[:n_modes]
    last = jnp.max(idx) + 1                       # the first mode not kept
    gap = _gap_up_to(lam, last, count)
    omega = jnp.sqrt(lam[idx])
    if use_subspace:
        # the kept modes and the first dropped one must be among the well-converged
        # Ritz pairs (the top two of the subspace converge slowest)
        valid = last <= count - 2
        residual = jnp.max(res[idx])
        omega = jnp.where(valid, omega, jnp.nan)
        gap = jnp.where(valid, gap, jnp.nan)
    return ModalModel(omega=omega, T=Phi[:, idx], is_axial=axial[idx], indices=idx,
                      relative_gap=gap, residual=residual)


def check_mode_separation(modal: ModalModel, tol: float = 1e-6) -> None:
    """Raise :class:`NearDegenerateModesError` if kept modes are nearly repeated.

    Eigenvector gradients scale with ``1 / (lambda_i - lambda_j)``; below ``tol`` they
    are meaningless (SPEC §6, PITFALLS 3).
    """
    gap = float(modal.relative_gap)
    if np.isnan(gap):
        raise NearDegenerateModesError(
            "the subspace eigensolver did not hold the kept bending modes and the first "
            "dropped one among its converged Ritz pairs (axial modes among the lowest): "
            "call modal_model with a larger subspace=k or method='dense'.")
    if not gap > tol:
        raise NearDegenerateModesError(
            f"kept modes (or the first dropped one) are nearly repeated: relative "
            f"eigenvalue gap {gap:.3g} <= {tol:g}; gradients would be NaN or huge. Move "
            "patches or change the stack so that bending and axial modes separate.")
