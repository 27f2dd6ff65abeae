"""The exact two-node Timoshenko element with extension-bending coupling (SPEC §3).

Nodal DOFs ``q_e = (u1, w1, theta1, u2, w2, theta2)`` at x = 0 and x = l. With
``gamma0 = B11/A11`` and ``eta = (D11 - B11^2/A11)/A55`` the interdependent interpolation

    w(x)     = a1 + a2 x + a3 x^2 + a4 x^3
    theta(x) = -a2 - 6 eta a4 - 2 a3 x - 3 a4 x^2
    u(x)     = c1 + c2 x + 3 gamma0 a4 x^2

solves the static homogeneous beam equations exactly, so the element does not lock and
gives exact nodal deflections under nodal loads. Strains ``(u', theta', theta + w')``;
the shear strain ``theta + w' = -6 eta a4`` is constant along the element.
"""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np

from jbeam.laminate import Laminate

__all__ = ["element_matrices", "shear_strain_operator", "shape_functions"]

_GAUSS_X, _GAUSS_W = np.polynomial.legendre.leggauss(5)  # exact to degree 9


def _coefficients_from_nodes(lam: Laminate, l):
    """(6, 6) matrix mapping q_e to a = (c1, c2, a1, a2, a3, a4)."""
    gamma0 = lam.B11 / lam.A11
    eta = (lam.D11 - lam.B11**2 / lam.A11) / lam.A55
    z, o = jnp.zeros_like(l), jnp.ones_like(l)
    nodes_from_coeffs = jnp.array([
        [o, z, z, z, z, z],                                   # u(0)
        [z, z, o, z, z, z],                                   # w(0)
        [z, z, z, -o, z, -6 * eta],                           # theta(0)
        [o, l, z, z, z, 3 * gamma0 * l**2],                   # u(l)
        [z, z, o, l, l**2, l**3],                             # w(l)
        [z, z, z, -o, -2 * l, -6 * eta - 3 * l**2],           # theta(l)
    ])
    return jnp.linalg.inv(nodes_from_coeffs), gamma0, eta


def shape_functions(lam: Laminate, l, x):
    """Shape functions N(x) (3, 6): rows u, w, theta, at a point 0 <= x <= l [m]."""
    T, gamma0, eta = _coefficients_from_nodes(lam, l)
    z = jnp.zeros_like(x)
    basis = jnp.array([
        [1 + z, x, z, z, z, 3 * gamma0 * x**2],
        [z, z, 1 + z, x, x**2, x**3],
        [z, z, z, -1 + z, -2 * x, -6 * eta - 3 * x**2],
    ])
    return basis @ T


def _strain_operator(lam: Laminate, l, x):
    """B(x) (3, 6): rows u', theta', gamma = theta + w'."""
    T, gamma0, eta = _coefficients_from_nodes(lam, l)
    z = jnp.zeros_like(x)
    basis = jnp.array([
        [z, 1 + z, z, z, z, 6 * gamma0 * x],
        [z, z, z, z, -2 + z, -6 * x],
        [z, z, z, z, z, -6 * eta + z],
    ])
    return basis @ T


def shear_strain_operator(lam: Laminate, l):
    """s_e (6,): the constant shear strain gamma_xz = s_e . q_e [1/m for w, 1 for theta].

    Closed form ``6 eta / (l (l^2 + 12 eta)) [0, -2, l, 0, 2, l]`` (SPEC §3).
    """
    eta = (lam.D11 - lam.B11**2 / lam.A11) / lam.A55
    z = jnp.zeros_like(l)
    return 6 * eta / (l * (l**2 + 12 * eta)) * jnp.array([z, -2 + z, l, z, 2 + z, l])


def element_matrices(lam: Laminate, l):
    """Element stiffness and consistent mass.

    Args:
        lam: scalar :class:`Laminate` of the element's section.
        l: element length [m].

    Returns:
        K_e (6, 6) [N/m, N, N m], M_e (6, 6) [kg, kg m, kg m^2], both symmetric.
        Integrated with 5-point Gauss-Legendre (integrands are polynomials of degree <= 6).
    """
    D = jnp.array([[lam.A11, lam.B11, 0.0], [lam.B11, lam.D11, 0.0], [0.0, 0.0, lam.A55]])
    inertia = jnp.array([[lam.I1, 0.0, lam.I2], [0.0, lam.I1, 0.0], [lam.I2, 0.0, lam.I3]])
    K = jnp.zeros((6, 6), D.dtype)
    M = jnp.zeros((6, 6), D.dtype)
    for xi, wi in zip(_GAUSS_X, _GAUSS_W):
        x = 0.5 * l * (xi + 1.0)
        Bx = _strain_operator(lam, l, x)
        Nx = shape_functions(lam, l, x)
        K = K + 0.5 * l * wi * Bx.T @ D @ Bx
        M = M + 0.5 * l * wi * Nx.T @ inertia @ Nx
    return 0.5 * (K + K.T), 0.5 * (M + M.T)
