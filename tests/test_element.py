"""The exact Timoshenko element against invariants, closed forms and the Hermite element."""

import jax.numpy as jnp
import numpy as np
import pytest
from conftest import rel, uniform_beam

from jbeam.element import _strain_operator, element_matrices, shear_strain_operator
from jbeam.laminate import Laminate, laminate_coefficients, sandwich_laminate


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
    """Reference: s_e of SPEC §3 against the shear row of the strain operator (any x)."""
    lam, l = _lam(B11), jnp.asarray(0.025)
    s = shear_strain_operator(lam, l)
    for x in (0.0, 0.01, 0.025):
        assert rel(_strain_operator(lam, l, jnp.asarray(x))[2], s) < 1e-12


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
