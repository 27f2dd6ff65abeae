"""The exact Timoshenko element against invariants, closed forms, the Hermite element, the
element built by inverting its nodal matrix (the formulation before the closed form), the
exact static tip deflection and finite differences."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from conftest import rel, uniform_beam
from jax.test_util import check_grads

from jbeam.model.element import (
    _strain_operator,
    element_matrices,
    shape_functions,
    shear_strain_operator,
)
from jbeam.model.laminate import Laminate, laminate_coefficients, sandwich_laminate

# ---- reference: the element as first written (jbeam/model/element.py at 39d8e5b) - the 6 x 6
# nodal matrix of the interpolation inverted per element, K_e and M_e by 5-point Gauss.
_GAUSS_X, _GAUSS_W = np.polynomial.legendre.leggauss(5)


def _reference_coefficients(lam, l):
    gamma0 = lam.B11 / lam.A11
    eta = (lam.D11 - lam.B11**2 / lam.A11) / lam.A55
    z, o = jnp.zeros_like(l), jnp.ones_like(l)
    nodes_from_coeffs = jnp.array([
        [o, z, z, z, z, z],
        [z, z, o, z, z, z],
        [z, z, z, -o, z, -6 * eta],
        [o, l, z, z, z, 3 * gamma0 * l**2],
        [z, z, o, l, l**2, l**3],
        [z, z, z, -o, -2 * l, -6 * eta - 3 * l**2],
    ])
    return jnp.linalg.inv(nodes_from_coeffs), gamma0, eta


def _reference_shape_functions(lam, l, x):
    T, gamma0, eta = _reference_coefficients(lam, l)
    z = jnp.zeros_like(x)
    basis = jnp.array([
        [1 + z, x, z, z, z, 3 * gamma0 * x**2],
        [z, z, 1 + z, x, x**2, x**3],
        [z, z, z, -1 + z, -2 * x, -6 * eta - 3 * x**2],
    ])
    return basis @ T


def _reference_strain_operator(lam, l, x):
    T, gamma0, eta = _reference_coefficients(lam, l)
    z = jnp.zeros_like(x)
    basis = jnp.array([
        [z, 1 + z, z, z, z, 6 * gamma0 * x],
        [z, z, z, z, -2 + z, -6 * x],
        [z, z, z, z, z, -6 * eta + z],
    ])
    return basis @ T


def _reference_element_matrices(lam, l):
    D = jnp.array([[lam.A11, lam.B11, 0.0], [lam.B11, lam.D11, 0.0], [0.0, 0.0, lam.A55]])
    inertia = jnp.array([[lam.I1, 0.0, lam.I2], [0.0, lam.I1, 0.0], [lam.I2, 0.0, lam.I3]])
    K = jnp.zeros((6, 6), D.dtype)
    M = jnp.zeros((6, 6), D.dtype)
    for xi, wi in zip(_GAUSS_X, _GAUSS_W):
        x = 0.5 * l * (xi + 1.0)
        Bx = _reference_strain_operator(lam, l, x)
        Nx = _reference_shape_functions(lam, l, x)
        K = K + 0.5 * l * wi * Bx.T @ D @ Bx
        M = M + 0.5 * l * wi * Nx.T @ inertia @ Nx
    return 0.5 * (K + K.T), 0.5 * (M + M.T)


def _scaled_error(A, B):
    """max_ij |A_ij - B_ij| / sqrt(|B_ii B_jj|): the natural entry scale of a (semi-)
    definite matrix whose DOFs carry different units."""
    A, B = np.asarray(A), np.asarray(B)
    d = np.sqrt(np.abs(np.diag(B)))
    return np.max(np.abs(A - B) / np.outer(d, d))


def _sections():
    """Symmetric and unsymmetric sections: hand-made, the paper's sandwich (foam, mixed,
    piezo core) and laminates with unequal faces (B11 != 0, I2 != 0)."""
    out = {"hand B11=0": _lam(), "hand B11>0": Laminate(A11=5e8, B11=3e4, D11=12.0,
                                                       A55=2e6, I1=0.5, I2=2e-4, I3=1e-6),
           "hand B11<0, soft shear": Laminate(A11=5e8, B11=-2e4, D11=12.0, A55=2e3, I1=0.5,
                                              I2=-1e-4, I3=1e-6)}
    for f in (0.0, 0.4, 1.0):
        out[f"sandwich f={f}"] = sandwich_laminate(uniform_beam(), jnp.asarray(f))
    for top_t, top_E in ((0.5e-3, 193.06e9), (1e-3, 70e9), (2e-3, 20e9)):
        beam = uniform_beam(top_thickness=top_t, top_modulus=top_E)
        out[f"unsymmetric t={top_t} E={top_E:.0e}"] = sandwich_laminate(beam,
                                                                       jnp.asarray(0.7))
    return out


def _lam(B11=0.0, A55=2.0e6, I3=1e-6):
    return Laminate(A11=5e8, B11=B11, D11=12.0, A55=A55, I1=0.5, I2=0.0 if B11 == 0 else 2e-4,
                    I3=I3)


@pytest.mark.parametrize("B11", [0.0, 3.0e4])
def test_symmetric_and_three_rigid_modes(B11):
    """Reference: invariants - symmetry, PSD, null space = 2 translations + 1 rotation."""
    K, M = element_matrices(_lam(B11), jnp.asarray(0.025))
    K, M = np.asarray(K), np.asarray(M)
    assert np.allclose(K, K.T, rtol=0, atol=1e-12 * np.abs(K).max())
    assert np.allclose(M, M.T, rtol=0, atol=1e-14 * np.abs(M).max())
    ev = np.linalg.eigvalsh(K)
    assert np.all(ev > -1e-10 * ev.max())
    assert np.sum(np.abs(ev) < 1e-9 * ev.max()) == 3
    assert np.all(np.linalg.eigvalsh(M) > 0)
    l = 0.025
    rigid = [np.array([1, 0, 0, 1, 0, 0.0]), np.array([0, 1, 0, 0, 1, 0.0]),
             np.array([0, 0, -1, 0, l, -1.0])]  # rotation: w = x, theta = -1
    for r in rigid:
        assert np.linalg.norm(K @ r) < 1e-9 * np.abs(K).max()


def test_b11_zero_closed_form():
    """Reference: the classic exact Timoshenko stiffness 12 A55 D11 / (l (A55 l^2 + 12 D11))."""
    lam, l = _lam(), 0.03
    K, _ = element_matrices(lam, jnp.asarray(l))
    expect = 12 * lam.A55 * lam.D11 / (l * (lam.A55 * l**2 + 12 * lam.D11))
    assert abs(float(K[1, 1]) - expect) < 1e-12 * expect


@pytest.mark.parametrize("B11", [0.0, 3.0e4])
def test_shear_strain_closed_form(B11):
    """Reference: s_e of SPEC §3 against the shear row of the strain operator obtained by
    inverting the nodal matrix (any x)."""
    lam, l = _lam(B11), jnp.asarray(0.025)
    s = shear_strain_operator(lam, l)
    for x in (0.0, 0.01, 0.025):
        assert rel(_reference_strain_operator(lam, l, jnp.asarray(x))[2], s) < 1e-12


@pytest.mark.parametrize("l", [5e-4, 0.025, 1.0])   # stubby (phi >> 1), paper, slender
@pytest.mark.parametrize("name", list(_sections()))
def test_closed_form_matches_inverse_reference(name, l):
    """Reference: the element by inverting the 6 x 6 nodal matrix and 5-point Gauss
    (the formulation before the closed form), for symmetric and unsymmetric sections and
    slender to stubby elements; K_e, M_e, s_e to 1e-12, N(x) and B(x) to round-off of
    the inverse."""
    lam, l = _sections()[name], jnp.asarray(l)
    K, M = element_matrices(lam, l)
    K_ref, M_ref = _reference_element_matrices(lam, l)
    assert _scaled_error(K, K_ref) < 1e-12
    assert _scaled_error(M, M_ref) < 1e-12
    assert np.array_equal(K, K.T) and np.array_equal(M, M.T)
    s_ref = _reference_strain_operator(lam, l, 0.5 * l)[2]
    assert rel(shear_strain_operator(lam, l), s_ref) < 1e-12
    for x in (0.0, 0.3 * l, l):
        N, N_ref = shape_functions(lam, l, x), _reference_shape_functions(lam, l, x)
        B, B_ref = _strain_operator(lam, l, x), _reference_strain_operator(lam, l, x)
        assert N.shape == (3, 6) and B.shape == (3, 6)
        assert np.max(np.abs(N - N_ref) / np.max(np.abs(N_ref), axis=1, keepdims=True)) < 1e-10
        assert np.max(np.abs(B - B_ref) / np.max(np.abs(B_ref), axis=1, keepdims=True)) < 1e-10


def test_batched_leaves_equal_vmap_and_loop():
    """Reference: a Python loop over elements; batched leaves, vmap and jit agree."""
    f = jnp.linspace(0.0, 1.0, 5)
    beam = uniform_beam(top_thickness=0.5e-3)
    lam = jax.vmap(lambda f: sandwich_laminate(beam, f))(f)
    l = jnp.linspace(0.01, 0.05, 5)
    K_b, M_b = element_matrices(lam, l)
    K_v, M_v = jax.jit(jax.vmap(element_matrices))(lam, l)
    s_b, s_v = shear_strain_operator(lam, l), jax.vmap(shear_strain_operator)(lam, l)
    assert K_b.shape == (5, 6, 6) and s_b.shape == (5, 6)
    for e in range(5):
        lam_e = jax.tree_util.tree_map(lambda a, e=e: a[e], lam)
        K_e, M_e = element_matrices(lam_e, l[e])
        for batched in (K_b, K_v):
            assert rel(batched[e], K_e) < 1e-15
        for batched in (M_b, M_v):
            assert rel(batched[e], M_e) < 1e-15
        assert rel(s_b[e], shear_strain_operator(lam_e, l[e])) < 1e-15
        assert rel(s_v[e], s_b[e]) < 1e-15
    assert K_b.dtype == M_b.dtype == jnp.float64


@pytest.mark.parametrize("top_t", [1e-3, 0.5e-3])      # symmetric, unsymmetric
@pytest.mark.parametrize("L", [0.2, 0.004])            # slender, stubby (L / h = 1.3)
@pytest.mark.parametrize("n_el", [1, 3])
def test_static_tip_deflection_exact(n_el, L, top_t):
    """Reference: the Timoshenko cantilever under a tip load P, w_tip = P L^3/(3 EI) +
    P L/(kappa G A) with EI = D11 - B11^2/A11 (= D11 when symmetric) and kappa G A = A55,
    exact at the nodes on any mesh; elements assembled by hand here."""
    lam = sandwich_laminate(uniform_beam(top_thickness=top_t), jnp.asarray(1.0))
    K_e, _ = (np.asarray(a) for a in element_matrices(lam, jnp.asarray(L / n_el)))
    K = np.zeros((3 * (n_el + 1), 3 * (n_el + 1)))
    for e in range(n_el):
        K[3 * e:3 * e + 6, 3 * e:3 * e + 6] += K_e
    P = 2.5
    f = np.zeros(3 * n_el)
    f[-2] = P
    q = np.linalg.solve(K[3:, 3:], f)
    EI = float(lam.D11 - lam.B11**2 / lam.A11)
    expect = P * L**3 / (3 * EI) + P * L / float(lam.A55)
    assert abs(q[-2] - expect) < 1e-10 * expect
    assert abs(q[-1] - (-P * L**2 / (2 * EI))) < 1e-10 * P * L**2 / (2 * EI)


@jax.jit
def _scaled_element(p, base, sK, sM, d):
    """The element's K, M (scaled entrywise by sK, sM), shear-strain operator (scaled by
    d) and shape functions at the section coefficients and length ``base * (1 + p)``;
    jitted once for every section (check_grads differentiates it op by op otherwise)."""
    c = base * (1 + p)
    lam = Laminate(*c[:7])
    K, M = element_matrices(lam, c[7])
    s = shear_strain_operator(lam, c[7])
    N = shape_functions(lam, c[7], 0.3 * c[7])
    return K * sK, M * sM, s * d, N


@pytest.mark.parametrize("name", ["hand B11<0, soft shear", "unsymmetric t=0.0005 E=2e+11"])
def test_gradients_against_finite_differences(name):
    """Reference: central finite differences (jax.test_util.check_grads, forward and
    reverse mode, first order) in the relative perturbation of every section coefficient
    and of l; entries scaled by sqrt(X_ii X_jj) of the base point so all weigh alike."""
    lam0, l0 = _sections()[name], 0.02
    base = jnp.array([lam0.A11, lam0.B11, lam0.D11, lam0.A55, lam0.I1, lam0.I2, lam0.I3, l0])
    K_0, M_0 = (np.asarray(a) for a in element_matrices(lam0, jnp.asarray(l0)))
    scale = lambda X: 1 / np.sqrt(np.outer(np.diag(X), np.diag(X)))
    d = np.array([1, l0, 1, 1, l0, 1])   # s_e in [-, 1/m, 1, -, 1/m, 1]

    consts = (base, jnp.asarray(scale(K_0)), jnp.asarray(scale(M_0)), jnp.asarray(d))
    matrices = lambda p: _scaled_element(p, *consts)
    p = jnp.asarray(np.random.default_rng(3).uniform(-0.1, 0.1, 8))
    check_grads(matrices, (p,), order=1, modes=("fwd", "rev"), eps=1e-4, atol=1e-6, rtol=1e-6)
    loss = lambda p: sum(jnp.sum(X**2) for X in matrices(p))
    g = jax.jit(jax.grad(loss))(p)
    assert np.all(np.isfinite(g)) and np.all(g != 0)


def test_total_mass():
    """Reference: r^T M_e r = I1 l for a rigid transverse translation; I1 from rho by hand."""
    beam = uniform_beam()
    for fraction in (0.0, 0.3, 1.0):
        lam = sandwich_laminate(beam, jnp.asarray(fraction))
        _, M = element_matrices(lam, jnp.asarray(0.025))
        r = np.array([0, 1, 0, 0, 1, 0.0])
        rho_A = 0.02 * (2 * 1e-3 * 8030.0 + fraction * 1e-3 * 7900.0)
        assert abs(r @ np.asarray(M) @ r - rho_A * 0.025) < 1e-13


def test_laminate_against_hand_values():
    """Reference: a symmetric three-layer section computed by hand (parallel-axis)."""
    lam = laminate_coefficients(jnp.array([1e-3, 1e-3, 1e-3]), jnp.array([2e11, 0.0, 2e11]),
                                jnp.array([8e10, 0.0, 8e10]), jnp.array([8000.0, 0, 8000]),
                                0.02, 5 / 6)
    I_faces = 2 * (0.02 * 1e-9 / 12 + 0.02 * 1e-3 * 1e-6)
    assert abs(float(lam.D11) - 2e11 * I_faces) < 1e-12 * 2e11 * I_faces
    assert abs(float(lam.B11)) < 1e-6
    assert abs(float(lam.A55) - 5 / 6 * 0.02 * 8e10 * 2e-3) < 1e-3
    assert abs(float(lam.I3) - 8000 * I_faces) < 1e-15


def test_euler_bernoulli_limit():
    """Reference: the Hermite cubic element (stiffness and consistent translational mass).

    DOFs map as theta = -w' (SPEC §1); as A55 -> inf the exact element tends to it.
    """
    EI, rhoA, l = 12.0, 0.5, 0.025
    lam = Laminate(A11=5e8, B11=0.0, D11=EI, A55=1e14, I1=rhoA, I2=0.0, I3=0.0)
    K, M = element_matrices(lam, jnp.asarray(l))
    idx = [1, 2, 4, 5]
    T = np.diag([1.0, -1.0, 1.0, -1.0])
    Kh = EI / l**3 * np.array([[12, 6 * l, -12, 6 * l], [6 * l, 4 * l**2, -6 * l, 2 * l**2],
                               [-12, -6 * l, 12, -6 * l], [6 * l, 2 * l**2, -6 * l, 4 * l**2]])
    Mh = rhoA * l / 420 * np.array([[156, 22 * l, 54, -13 * l],
                                    [22 * l, 4 * l**2, 13 * l, -3 * l**2],
                                    [54, 13 * l, 156, -22 * l],
                                    [-13 * l, -3 * l**2, -22 * l, 4 * l**2]])
    assert rel(np.asarray(K)[np.ix_(idx, idx)], T @ Kh @ T) < 1e-8
    assert rel(np.asarray(M)[np.ix_(idx, idx)], T @ Mh @ T) < 1e-8
