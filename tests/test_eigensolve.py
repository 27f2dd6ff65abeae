"""Banded assembly and the structured (block-tridiagonal) eigensolve.

References: a per-element scatter-add assembly written here in NumPy,
``numpy.linalg.solve`` for the block Cholesky solve, ``scipy.linalg.eigh(K, M)`` for the
eigenpairs, and central finite differences for the gradients.
"""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import scipy.linalg as sl
from conftest import rel, uniform_beam

from jbeam.config import Patches, paper_config
from jbeam.errors import NearDegenerateModesError
from jbeam.model.assembly import assemble as _assemble
from jbeam.model.modal import (
    block_cholesky,
    block_cholesky_solve,
    check_mode_separation,
    subspace_eigh,
)
from jbeam.model.modal import modal_model as _modal_model

assemble = jax.jit(_assemble)
# jitted once per static signature: eager dispatch of the many small ops costs more
modal_model = jax.jit(_modal_model, static_argnums=1,
                      static_argnames=("method", "subspace", "iterations"))


def _relaxed(n_el=8, centres=((0.031, 0.09), (0.12, 0.17)), smoothing=2e-3, beam=None):
    cfg = paper_config()
    beam = beam or dataclasses.replace(cfg.beam, n_elements=n_el)
    return dataclasses.replace(cfg, beam=beam, patches=Patches(
        jnp.array(centres[0]), jnp.array(centres[1]), 0.025, smoothing))


def _aligned(Phi, Phi_ref, M):
    s = np.sign(np.einsum("ik,ij,jk->k", Phi, M, Phi_ref))
    return Phi * s


@pytest.mark.parametrize("n_el", [1, 5])
def test_banded_assembly_equals_scatter_reference(n_el):
    """Reference: per-element scatter-add of the element matrices in NumPy (the textbook
    assembly), clamped node dropped; and a dense product for BlockTridiagonal.matmul."""
    from jbeam.model.element import element_matrices
    from jbeam.model.laminate import sandwich_laminate

    cfg = _relaxed(n_el)
    asm = assemble(cfg)
    l = float(cfg.beam.length) / n_el
    f = np.asarray(asm.core_fraction)
    n_full = 3 * (n_el + 1)
    K = np.zeros((n_full, n_full))
    M = np.zeros((n_full, n_full))
    elem = jax.jit(jax.vmap(lambda f: element_matrices(sandwich_laminate(cfg.beam, f),
                                                        jnp.asarray(l))))
    K_e, M_e = (np.asarray(a) for a in elem(jnp.asarray(f)))
    for e in range(n_el):
        K[3 * e:3 * e + 6, 3 * e:3 * e + 6] += K_e[e]
        M[3 * e:3 * e + 6, 3 * e:3 * e + 6] += M_e[e]
    assert rel(asm.K, K[3:, 3:]) < 1e-14 and rel(asm.M, M[3:, 3:]) < 1e-14
    assert rel(asm.K_bands.dense(), K[3:, 3:]) < 1e-14
    X = np.random.default_rng(0).normal(size=(3 * n_el, 4))
    assert rel(asm.M_bands.matmul(jnp.asarray(X)), M[3:, 3:] @ X) < 1e-13


@pytest.mark.parametrize("n_el", [1, 8, 40])
def test_block_cholesky_solve_against_numpy(n_el):
    """Reference: numpy.linalg.solve on the dense K."""
    asm = assemble(_relaxed(n_el))
    B = np.random.default_rng(1).normal(size=(3 * n_el, 3))
    x = jax.jit(lambda K, B: block_cholesky_solve(block_cholesky(K), B))(asm.K_bands,
                                                                      jnp.asarray(B))
    assert rel(x, np.linalg.solve(np.asarray(asm.K), B)) < 1e-9


@pytest.mark.parametrize("case", ["paper", "relaxed", "unsymmetric_fine"])
def test_subspace_modes_against_scipy_eigh(case):
    """Reference: scipy.linalg.eigh(K, M) - eigenvalues, shapes (sign-aligned), mass
    normalisation, mode selection and the gap, for the lowest r bending modes."""
    if case == "paper":
        cfg = paper_config()
    elif case == "relaxed":
        cfg = _relaxed(8)
    else:
        cfg = _relaxed(beam=uniform_beam(n_elements=60, top_thickness=2e-3,
                                         top_modulus=70e9))
    asm = assemble(cfg)
    K, M = np.asarray(asm.K), np.asarray(asm.M)
    lam_ref, Phi_ref = sl.eigh(K, M)
    sub = modal_model(asm, 3, method="subspace")
    dense = modal_model(asm, 3, method="dense")
    np.testing.assert_array_equal(np.asarray(sub.indices), np.asarray(dense.indices))
    idx = np.asarray(dense.indices)
    assert rel(np.asarray(sub.omega) ** 2, lam_ref[idx]) < 1e-10
    T = np.asarray(sub.T)
    assert np.allclose(T.T @ M @ T, np.eye(3), atol=1e-10)
    assert rel(_aligned(T, Phi_ref[:, idx], M), Phi_ref[:, idx]) < 1e-8
    assert rel(T, np.asarray(dense.T)) < 1e-8              # same sign convention
    assert abs(float(sub.relative_gap) - float(dense.relative_gap)) < 1e-8
    assert float(sub.residual) < 1e-9


def test_default_solve_of_a_coarse_mesh_iterates_on_dense_matrices():
    """The default (``auto``) route at the paper's 24 DOFs is the subspace iteration on
    the dense K, M (one Cholesky of K, then products). Reference: scipy.linalg.eigh(K, M)
    per design on 32 random patch layouts, vmapped: eigenvalues to 1e-11 (the lowest one
    more accurately than the Cholesky-reduced dense eigh, whose error there is ~eps
    lambda_max / lambda_1), shapes, mass normalisation, selection and a residual at
    round-off; the iteration's own residual is reported."""
    from jbeam.design.objective import decode, default_space
    from jbeam.search.sweep import random_designs

    base = paper_config()
    space = default_space(base)
    P = random_designs(base, 32, seed=7, space=space)
    asm = jax.jit(jax.vmap(lambda p: _assemble(dataclasses.replace(
        base, patches=decode(p, base, space)[0]))))(P)
    auto = jax.jit(jax.vmap(lambda a: _modal_model(a, 3)))(asm)
    dense = jax.jit(jax.vmap(lambda a: _modal_model(a, 3, method="dense")))(asm)
    assert float(jnp.max(auto.residual)) < 1e-10
    np.testing.assert_array_equal(np.asarray(auto.indices), np.asarray(dense.indices))
    for i in range(32):
        K, M = np.asarray(asm.K[i]), np.asarray(asm.M[i])
        lam_ref, Phi_ref = sl.eigh(K, M)
        idx = np.asarray(auto.indices[i])
        assert rel(np.asarray(auto.omega[i]) ** 2, lam_ref[idx]) < 1e-11
        T = np.asarray(auto.T[i])
        assert np.allclose(T.T @ M @ T, np.eye(3), atol=1e-11)
        assert rel(_aligned(T, Phi_ref[:, idx], M), Phi_ref[:, idx]) < 1e-8
        assert rel(T, np.asarray(dense.T[i])) < 1e-8            # same sign convention
        assert abs(float(auto.relative_gap[i]) - float(dense.relative_gap[i])) < 1e-8


def test_warm_started_coarse_mesh_iteration_reaches_round_off_in_fewer_steps():
    """The sweep's warm start (``reference_start``: the lowest modes of the same beam
    with a uniform foam core) and its 6 steps (``DENSE_WARM_ITERATIONS``) against the
    cold start's 10. Reference: scipy.linalg.eigh(K, M) per design on 32 random layouts:
    eigenvalues to 1e-11 and shapes to 1e-8 (the same tolerances as the cold default);
    the warm start's residual after 6 steps is at round-off, and 6 cold steps stay
    further from it (the test can fail); the gradient through the warm start is the
    dense eigh's."""
    from jbeam.design.objective import decode, default_space
    from jbeam.model.assembly import uniform_core_matrices
    from jbeam.model.modal import (
        DENSE_SUBSPACE_ITERATIONS,
        DENSE_WARM_ITERATIONS,
        reference_start,
    )
    from jbeam.search.sweep import random_designs

    base = paper_config()
    start = reference_start(base)
    assert start.shape == (24, 8) and DENSE_WARM_ITERATIONS < DENSE_SUBSPACE_ITERATIONS
    Ku, Mu = (np.asarray(a) for a in uniform_core_matrices(base.beam, 0.0))
    np.testing.assert_allclose(start.T @ Mu @ start, np.eye(8), atol=1e-10)
    # no mesh where the auto route is not the dense iteration
    big = dataclasses.replace(base, beam=dataclasses.replace(base.beam, n_elements=20))
    assert reference_start(big) is None
    space = default_space(base)
    P = random_designs(base, 32, seed=11, space=space)
    asm = jax.jit(jax.vmap(lambda p: _assemble(dataclasses.replace(
        base, patches=decode(p, base, space)[0]))))(P)
    solve = jax.jit(jax.vmap(lambda a, its, warm: _modal_model(
        a, 3, iterations=its, start=start if warm else None), in_axes=(0, None, None)),
        static_argnums=(1, 2))
    warm = solve(asm, DENSE_WARM_ITERATIONS, True)
    cold = solve(asm, DENSE_SUBSPACE_ITERATIONS, False)
    cold_short = solve(asm, DENSE_WARM_ITERATIONS, False)
    assert float(jnp.max(warm.residual)) < 1e-11 and float(jnp.max(cold.residual)) < 1e-11
    assert float(jnp.max(cold_short.residual)) > 3 * float(jnp.max(warm.residual))
    for i in range(32):
        lam_ref, Phi_ref = sl.eigh(np.asarray(asm.K[i]), np.asarray(asm.M[i]))
        idx = np.asarray(warm.indices[i])
        np.testing.assert_array_equal(idx, np.asarray(cold.indices[i]))
        assert rel(np.asarray(warm.omega[i]) ** 2, lam_ref[idx]) < 1e-11
        T = np.asarray(warm.T[i])
        assert rel(_aligned(T, Phi_ref[:, idx], np.asarray(asm.M[i])), Phi_ref[:, idx]) < 1e-8
        assert rel(T, np.asarray(cold.T[i])) < 1e-8              # same sign convention
    cfg = _relaxed(8)

    def f(scale, warm):
        asm = _assemble(dataclasses.replace(cfg, beam=dataclasses.replace(
            cfg.beam, core_thickness=cfg.beam.core_thickness * scale)))
        mm = _modal_model(asm, 3, start=start if warm else None)
        return jnp.sum(jnp.log(mm.omega)) + jnp.sum(mm.T[-3:] * jnp.arange(1.0, 4.0))

    one = jnp.asarray(1.0)
    g_warm, g_cold = (float(jax.jit(jax.grad(lambda s, w=w: f(s, w)))(one)) for w in (1, 0))
    assert abs(g_warm / g_cold - 1) < 1e-8


def test_the_warm_start_reaches_the_sweep_and_sets_the_step_count(monkeypatch):
    """``modal_model`` with a whole starting block defaults to DENSE_WARM_ITERATIONS
    steps (equal to them bit for bit; a partial block keeps the cold count);
    ``build_state_space(modal_start=)`` hands it on (a zero block there gives NaN
    frequencies); and ``batch_evaluator`` really passes
    ``reference_start``'s block: a block of zeros put in its place (Cholesky QR of a zero
    Gram matrix) turns every output NaN, the real one leaves them finite."""
    import jbeam.search.sweep as sweep
    from jbeam.design.objective import calibrated_weights, default_space
    from jbeam.model.modal import DENSE_SUBSPACE_ITERATIONS, DENSE_WARM_ITERATIONS
    from jbeam.model.modal import reference_start as real_start
    from jbeam.model.statespace import build_state_space

    cfg = _relaxed(8)
    start = real_start(cfg)
    asm = assemble(cfg)
    same = lambda a, b: np.testing.assert_array_equal(np.asarray(a.T), np.asarray(b.T))
    same(modal_model(asm, 3, start=start),
         modal_model(asm, 3, start=start, iterations=DENSE_WARM_ITERATIONS))
    same(modal_model(asm, 3, start=start[:, :4]),
         modal_model(asm, 3, start=start[:, :4], iterations=DENSE_SUBSPACE_ITERATIONS))
    warm = modal_model(asm, 3, start=start)
    ss = build_state_space(cfg, modal_start=start)
    np.testing.assert_allclose(np.asarray(ss.omega), np.asarray(warm.omega), rtol=1e-13)
    assert np.all(np.isnan(np.asarray(build_state_space(cfg, modal_start=0 * start).omega)))
    base = paper_config()
    w, space = calibrated_weights(base), default_space(base)
    P = sweep.random_designs(base, 2, seed=3, space=space)
    ok = sweep.batch_evaluator(base, w, space=space, gain="surrogate")(P)
    assert np.all(np.isfinite(np.asarray(ok["loss"])))
    monkeypatch.setattr(sweep, "reference_start", lambda c: np.zeros_like(real_start(c)))
    bad = sweep.batch_evaluator(base, w, space=space, gain="surrogate")(P)
    assert np.all(np.isnan(np.asarray(bad["rho"])))


def test_coarse_mesh_iteration_differentiates_as_dense_eigh():
    """The dense-matrix iteration's tangents (a custom JVP) are those of the dense eigh
    it replaces. References: the same pipeline with ``method="dense"``, and central
    differences of the iteration's own forward pass."""
    from jax.test_util import check_grads

    cfg = _relaxed(8)

    def f(scale, method):
        asm = _assemble(dataclasses.replace(cfg, beam=dataclasses.replace(
            cfg.beam, core_thickness=cfg.beam.core_thickness * scale)))
        mm = _modal_model(asm, 3, method=method)
        return jnp.sum(jnp.log(mm.omega)) + jnp.sum(mm.T[-3:] * jnp.arange(1.0, 4.0))

    one = jnp.asarray(1.0)
    g_auto = jax.jit(jax.grad(lambda s: f(s, "auto")))(one)
    g_dense = jax.jit(jax.grad(lambda s: f(s, "dense")))(one)
    assert abs(float(g_auto) / float(g_dense) - 1) < 1e-8
    check_grads(lambda s: f(s, "auto"), (one,), order=1, modes=("rev",), eps=1e-6)


def test_a_subspace_near_the_model_size_falls_back_to_dense_eigh():
    """9 modes of the 24-DOF model ask for a subspace of 20: the dense iteration's
    Cholesky QR broke down there (NaN), so ``auto`` uses LAPACK's eigh. Reference:
    scipy.linalg.eigh(K, M)."""
    asm = assemble(_relaxed(8))
    lam_ref = sl.eigh(np.asarray(asm.K), np.asarray(asm.M), eigvals_only=True)
    mm = modal_model(asm, 9)
    idx = np.asarray(mm.indices)
    assert np.all(np.isfinite(np.asarray(mm.omega))) and np.isfinite(float(mm.relative_gap))
    assert rel(np.asarray(mm.omega) ** 2, lam_ref[idx]) < 1e-10


def test_full_spectrum_still_available():
    """Reference: scipy.linalg.eigh(K, M) over every mode (spillover checks)."""
    asm = assemble(_relaxed(8))
    full = modal_model(asm, None)
    lam_ref = sl.eigh(np.asarray(asm.K), np.asarray(asm.M), eigvals_only=True)
    assert full.omega.shape == (24,)
    assert rel(np.asarray(full.omega) ** 2, lam_ref) < 1e-10


def test_warm_start_converges_in_fewer_steps():
    """Reference: scipy.linalg.eigh(K, M); a base design's modes as the starting block
    reach round-off in 2 steps where the cold start needs more."""
    base = modal_model(assemble(paper_config()), 6, method="dense")
    asm = assemble(_relaxed(8))
    lam_ref = sl.eigh(np.asarray(asm.K), np.asarray(asm.M), eigvals_only=True)
    solve = jax.jit(subspace_eigh, static_argnums=2, static_argnames="iterations")
    warm, _, _ = solve(asm.K_bands, asm.M_bands, 10, iterations=2, start=base.T)
    cold, _, _ = solve(asm.K_bands, asm.M_bands, 10, iterations=2)
    err = lambda lam: rel(np.asarray(lam)[:4], lam_ref[:4])
    assert err(warm) < 1e-11 and err(warm) < err(cold)


def test_subspace_too_small_is_flagged():
    """Reference: the invariant that a subspace holding too few converged modes gives
    NaN (flag) rather than wrong modes, and the separation check refuses it."""
    asm = assemble(_relaxed(8))
    bad = modal_model(asm, 3, method="subspace", subspace=4)
    assert np.isnan(float(bad.relative_gap)) and np.all(np.isnan(np.asarray(bad.omega)))
    with pytest.raises(NearDegenerateModesError, match="larger subspace"):
        check_mode_separation(bad)


def _modal_scalar(x, method):
    cfg = _relaxed(8, centres=((x[0], 0.09), (0.12, x[1])), smoothing=4e-3)
    asm = assemble(cfg)
    mm = modal_model(asm, 3, method=method)
    B = mm.T.T @ asm.H                               # modal input, sign-canonical
    C = asm.P.T @ mm.T
    return jnp.sum(jnp.log(mm.omega)) + jnp.sum(B * 1e3) + jnp.sum(C ** 2)


def test_subspace_gradient_against_finite_differences():
    """Reference: central finite differences (h = 1e-6 m) of a scalar of omega and of
    the mode shapes (through B = T^T H, C = P^T T) in two patch centres."""
    x0 = jnp.array([0.033, 0.168])
    vg = jax.jit(jax.value_and_grad(lambda x: _modal_scalar(x, "subspace")))  # one compile
    g = np.asarray(vg(x0)[1])
    h = 1e-6
    fd = np.array([(float(vg(x0.at[i].add(h))[0]) - float(vg(x0.at[i].add(-h))[0]))
                   / (2 * h) for i in range(2)])
    assert np.all(np.isfinite(g))
    assert rel(g, fd) < 1e-5


def test_vmapped_subspace_equals_loop():
    """Reference: the unbatched solver; a vmapped batch (batch as the vector axis) is
    the same computation."""
    xs = jnp.array([[0.03, 0.17], [0.05, 0.15], [0.07, 0.13]])
    one = lambda x: _modal_model(assemble(_relaxed(8, centres=((x[0], 0.09), (0.12, x[1])))),
                                 3, method="subspace").omega
    batched = jax.jit(jax.vmap(one))(xs)
    single = jax.jit(one)
    for i in range(3):
        assert rel(batched[i], single(xs[i])) < 1e-13
