"""Assembled beam: static deflection, frequencies and modes against independent references."""

import dataclasses

import jax.numpy as jnp
import numpy as np
import pytest
import scipy.linalg as sl
from conftest import rel, uniform_beam
from scipy.optimize import brentq

from jbeam.config import Patches, paper_config
from jbeam.errors import NearDegenerateModesError
from jbeam.model.assembly import assemble, dof_kinds, tip_dof
from jbeam.model.element import shear_strain_operator
from jbeam.model.laminate import sandwich_laminate
from jbeam.model.modal import check_mode_separation, generalised_eigh, modal_model


def _config(beam, actuators=(), sensors=()):
    cfg = paper_config()
    return dataclasses.replace(cfg, beam=beam,
                               patches=Patches.from_elements(beam, actuators, sensors))


@pytest.mark.parametrize("n_el", [1, 3, 8, 17])
def test_static_tip_deflection_symmetric(n_el):
    """Reference: PL^3/(3EI) + PL/(kappa G A) (exact at the nodes on any mesh)."""
    beam = uniform_beam(n_elements=n_el)
    asm = assemble(_config(beam))
    lam = sandwich_laminate(beam, jnp.asarray(0.0))
    P, L = 3.0, 0.2
    q = np.linalg.solve(np.asarray(asm.K), P * np.asarray(asm.f_ext))
    expect = P * L**3 / (3 * float(lam.D11)) + P * L / float(lam.A55)
    assert abs(q[tip_dof(n_el)] - expect) < 1e-9 * expect


@pytest.mark.parametrize("n_el", [2, 8])
def test_static_tip_deflection_unsymmetric(n_el):
    """Reference: with B11 != 0 and a free axial end the section bends with the reduced
    stiffness D11 - B11^2/A11 (N = 0): PL^3/(3 Dbar) + PL/A55; the axial tip displacement
    follows from u0' = -(B11/A11) theta', i.e. u_tip = -(B11/A11) theta_tip."""
    beam = uniform_beam(n_elements=n_el, top_thickness=2e-3, top_modulus=70e9)
    lam = sandwich_laminate(beam, jnp.asarray(0.0))
    A11, B11, D11, A55 = (float(v) for v in (lam.A11, lam.B11, lam.D11, lam.A55))
    assert abs(B11) > 1e3
    asm = assemble(_config(beam))
    P, L = 3.0, 0.2
    q = np.linalg.solve(np.asarray(asm.K), P * np.asarray(asm.f_ext))
    Dbar = D11 - B11**2 / A11
    expect = P * L**3 / (3 * Dbar) + P * L / A55
    t = tip_dof(n_el)
    assert abs(q[t] - expect) < 1e-9 * expect
    theta_tip = -P * L**2 / (2 * Dbar)        # theta' = M/Dbar, M = -P (L - x)
    assert abs(q[t + 1] - theta_tip) < 1e-9 * abs(theta_tip)
    assert abs(q[t - 1] - (-B11 / A11) * theta_tip) < 1e-9 * abs(B11 / A11 * theta_tip)


def _timoshenko_cantilever_frequencies(D, A55, rhoA, rhoI, L, n_roots, w_max):
    """Exact clamped-free Timoshenko frequencies [rad/s] solved with SciPy.

    Free vibration: A55 (theta' + w'') + rhoA w^2 w = 0, D theta'' = A55 (theta + w')
    - rhoI w^2 theta; clamped: w = theta = 0; free: theta + w' = 0, theta' = 0. Written
    as a first-order system z' = S(w) z, z = (w, theta, w', theta'), transferred with
    scipy.linalg.expm; the frequency equation is the 2x2 determinant of the free-end
    conditions.
    """

    def det(om):
        S = np.zeros((4, 4))
        S[0, 2] = S[1, 3] = 1
        S[2, 0], S[2, 3] = -rhoA * om**2 / A55, -1
        S[3, 1], S[3, 2] = (A55 - rhoI * om**2) / D, A55 / D
        Z = sl.expm(S * L)[:, 2:]          # columns for z(0) = e3, e4
        rows = np.array([Z[1] + Z[2], Z[3]])
        return np.linalg.det(rows / np.abs(rows).max())

    # 400 points bracket the (simple, well separated) roots below w_max; expm of the
    # slender beam's large-norm S L costs ~2 ms, so a finer grid only costs time
    grid = np.linspace(1.0, w_max, 400)
    vals = np.array([det(w) for w in grid])
    roots = [brentq(det, a, b, xtol=1e-13, rtol=1e-14)
             for a, b, fa, fb in zip(grid[:-1], grid[1:], vals[:-1], vals[1:]) if fa * fb < 0]
    assert len(roots) >= n_roots
    return np.array(roots[:n_roots])


@pytest.mark.parametrize("slenderness", [100.0, 5.0])
def test_frequencies_against_exact_timoshenko(slenderness):
    """Reference: the exact Timoshenko frequency equation (SciPy expm + brentq), for a
    slender (L/h = 100) and a thick (L/h = 5) beam; the FE error falls as the mesh refines."""
    h = 3e-3
    L = slenderness * h
    lam = sandwich_laminate(uniform_beam(length=L), jnp.asarray(0.0))
    D, A55, rhoA, rhoI = (float(v) for v in (lam.D11, lam.A55, lam.I1, lam.I3))
    errors = []
    for n_el in (4, 8, 16, 32):
        cfg = _config(uniform_beam(length=L, n_elements=n_el))
        asm = assemble(cfg)              # the element under test; SciPy's eigh, not jbeam's
        K, M = np.asarray(asm.K), np.asarray(asm.M)
        lam, Phi = sl.eigh(K, M)
        is_u = dof_kinds(n_el) == "u"    # the three lowest bending (not axial) modes
        bending = np.einsum("ik,ik->k", Phi[~is_u], (M @ Phi)[~is_u]) > 0.5
        w = np.sqrt(lam[bending][:3])
        if n_el == 4:
            exact = _timoshenko_cantilever_frequencies(D, A55, rhoA, rhoI, L, 3, 1.3 * w[2])
        errors.append(np.abs(w - exact) / exact)
    errors = np.array(errors)
    assert np.all(errors[1:] < errors[:-1])            # monotone convergence per mode
    # at least second order in the element length (fourth order when slender)
    order = np.log2(errors[1] / errors[2])
    assert np.all(order > 1.8), order
    assert errors[-1].max() < (2e-5 if slenderness > 10 else 2e-3)


def test_modal_against_scipy_eigh(paper):
    """Reference: scipy.linalg.eigh(K, M): eigenvalues, mass normalisation, shapes +-."""
    asm = assemble(paper)
    K, M = np.asarray(asm.K), np.asarray(asm.M)
    lam_ref, Phi_ref = sl.eigh(K, M)
    lam, Phi = generalised_eigh(asm.K, asm.M)
    assert rel(lam, lam_ref) < 1e-10
    Phi = np.asarray(Phi)
    assert np.allclose(Phi.T @ M @ Phi, np.eye(K.shape[0]), atol=1e-9)
    for k in range(6):
        s = np.sign(Phi[:, k] @ M @ Phi_ref[:, k])
        assert rel(s * Phi[:, k], Phi_ref[:, k]) < 1e-7


def test_mode_selection_signs_and_kinds(paper):
    """Reference: invariants - kept modes are bending, tip component positive, ordered."""
    modal = modal_model(assemble(paper), 3)
    T = np.asarray(modal.T)
    assert np.all(T[tip_dof(8)] > 0)
    assert not np.any(np.asarray(modal.is_axial))
    assert np.all(np.diff(np.asarray(modal.omega)) > 0)
    full = modal_model(assemble(paper), None)
    assert np.any(np.asarray(full.is_axial))      # the symmetric stack has axial modes
    check_mode_separation(modal)
    degenerate = dataclasses.replace(modal, relative_gap=jnp.asarray(1e-9))
    with pytest.raises(NearDegenerateModesError, match="gap"):
        check_mode_separation(degenerate)


def test_relaxed_coverage_reproduces_discrete_layout(paper):
    """Reference: a discrete layout built by hand - piezo core exactly on patched elements,
    actuator/sensor vectors kappa c e15 l s_e and Gc e15 c l s_e scattered into their DOFs."""
    beam = paper.beam
    asm = assemble(paper)
    expect = np.zeros(8)
    expect[[1, 3, 5, 7]] = 1.0
    assert np.allclose(np.asarray(asm.core_fraction), expect, rtol=0, atol=1e-14)
    l = 0.025
    lam = sandwich_laminate(beam, jnp.asarray(1.0))
    s = np.asarray(shear_strain_operator(lam, jnp.asarray(l)))
    e15 = 741e-12 * 23.0e9
    for j, e in enumerate([2, 4]):
        full = np.zeros(27)
        full[3 * (e - 1): 3 * (e - 1) + 6] = 5 / 6 * 0.02 * e15 * l * s
        assert rel(np.asarray(asm.H)[:, j], full[3:]) < 1e-14
    for j, e in enumerate([6, 8]):
        full = np.zeros(27)
        full[3 * (e - 1): 3 * (e - 1) + 6] = 100.0 * e15 * 0.02 * l * s
        assert rel(np.asarray(asm.P)[:, j], full[3:]) < 1e-14
    # continuous centres at the mid-points give the same matrices to round-off
    relaxed = dataclasses.replace(paper, patches=Patches(
        jnp.array([0.0375, 0.0875]), jnp.array([0.1375, 0.1875]), 0.025))
    asm2 = assemble(relaxed)
    for a, b in ((asm.K, asm2.K), (asm.M, asm2.M), (asm.H, asm2.H), (asm.P, asm2.P)):
        assert rel(a, b) < 1e-14


def test_smoothed_coverage_tends_to_exact(paper):
    """Reference: the exact overlap; the Gaussian-smoothed coverage converges to it."""
    from jbeam.model.assembly import patch_coverage

    x = jnp.array([0.031, 0.1])
    exact = patch_coverage(x, 0.025, 0.2, 8)
    errs = [float(jnp.max(jnp.abs(patch_coverage(x, 0.025, 0.2, 8, s) - exact)))
            for s in (5e-3, 3e-3, 2e-3, 1e-3, 1e-4, 1e-5)]
    # it falls with the width until round-off (~1e-15 by 1e-4 here), then stays there:
    # below that the order of two round-off values is the erf's, not the smoothing's
    assert errs[3] < errs[2] < errs[1] < errs[0] < 0.05
    assert errs[3] < 1e-9 and errs[4] < 1e-13 and errs[5] < 1e-13
    total = patch_coverage(x, 0.025, 0.2, 8, 2e-3).sum(1) * 0.025
    assert np.allclose(total, 0.025, rtol=1e-6)
