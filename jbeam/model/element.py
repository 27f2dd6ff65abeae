"""The exact two-node Timoshenko element with extension-bending coupling (SPEC §3).

Nodal DOFs ``q_e = (u1, w1, theta1, u2, w2, theta2)`` at x = 0 and x = l. With
``gamma0 = B11/A11`` and ``eta = (D11 - B11^2/A11)/A55`` the interdependent interpolation

    w(x)     = a1 + a2 x + a3 x^2 + a4 x^3
    theta(x) = -a2 - 6 eta a4 - 2 a3 x - 3 a4 x^2
    u(x)     = c1 + c2 x + 3 gamma0 a4 x^2

solves the static homogeneous beam equations exactly, so the element does not lock and
gives exact nodal deflections under nodal loads. Strains ``(u', theta', theta + w')``;
the shear strain ``theta + w' = -6 eta a4`` is constant along the element.

Closed form. Everything below is written out explicitly - no per-element solve or
inverse, only elementwise arithmetic, so it vectorises over elements (leaves of any
common batch shape) and differentiates cleanly; K_e and M_e are built entry by entry
(21 upper-triangle scalars each, then one stack). It was derived symbolically from the
interpolation above; the tests check it against the element obtained by inverting the
6 x 6 nodal matrix and integrating by Gauss-Legendre. Symbols:

    D_hat = D11 - B11^2/A11     bending stiffness about the neutral axis z = gamma0 [N m^2]
    phi   = 12 eta / l^2        shear-flexibility ratio of the element [-]
    psi   = 1 / (1 + phi),      xi = x / l
    J2 = I2 - gamma0 I1,  J3 = I3 - 2 gamma0 I2 + gamma0^2 I1   inertia about z = gamma0

The axial displacement of the neutral axis, ``u_n = u + gamma0 theta``, is linear in x
(the ``3 gamma0 a4 x^2`` terms cancel), so in ``(u_n, w, theta)`` the element is the
uncoupled exact Timoshenko element. With ``u_n(0) = r1 . q_e``, ``u_n(l) = r2 . q_e``,

    r1 = (1, 0, gamma0, 0, 0, 0),   r2 = (0, 0, 0, 1, 0, gamma0)
    N_u = (1 - xi) r1 + xi r2 - gamma0 N_theta
    N_w     = psi (0, (1-xi)(1+phi+xi-2xi^2), l xi(xi-1)(phi+2-2xi)/2,
                   0, xi(phi+3xi-2xi^2), -l xi(xi-1)(phi+2xi)/2)
    N_theta = psi (0, -6 xi(xi-1)/l, (1-xi)(phi+1-3xi), 0, 6 xi(xi-1)/l, xi(phi+3xi-2)).

The membrane energy density ``A11 u'^2 + 2 B11 u' theta' + D11 theta'^2`` equals
``A11 u_n'^2 + D_hat theta'^2``, and the stiffness is a sum of three rank-one terms
(its three zero eigenvalues are explicit):

    K_e = A11/l v v^T + D_hat/l e e^T + 12 D_hat psi / l^3  s s^T,
    v = r1 - r2,   e = (0, 0, 1, 0, 0, -1),   s = (0, 1, -l/2, 0, -1, -l/2).

The kinetic energy density ``I1 (u^2 + w^2) + 2 I2 u theta + I3 theta^2`` equals
``I1 (u_n^2 + w^2) + 2 J2 u_n theta + J3 theta^2``, so

    M_e = I1 l/6 (2 r1 r1^T + r1 r2^T + r2 r1^T + 2 r2 r2^T)
          + J2 (r1 c1^T + c1 r1^T + r2 c2^T + c2 r2^T)
          + I1 int N_w^T N_w dx + J3 int N_theta^T N_theta dx,

with ``c1 = int (1-xi) N_theta dx``, ``c2 = int xi N_theta dx`` and the two bending
integrals given below as integer matrices (``_W``, ``_R``, ``_C1``, ``_C2``) in the
rotation-scaled DOFs ``(u1, w1, l theta1, u2, w2, l theta2)``. For B11 = 0 these are the
classic exact Timoshenko stiffness and consistent mass (translational and rotary).
"""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np

from jbeam.model.laminate import Laminate

__all__ = ["element_matrices", "shear_strain_operator", "shape_functions"]

_E6 = np.eye(6)
_BENDING = [1, 2, 4, 5]  # w1, theta1, w2, theta2


def _embed(*blocks):
    """(k, 6, 6) float64: 4 x 4 bending blocks placed at the (w, theta) DOFs."""
    out = np.zeros((len(blocks), 6, 6))
    for k, b in enumerate(blocks):
        out[k][np.ix_(_BENDING, _BENDING)] = b
    return out


# int N_w^T N_w dx = l psi^2 / 840 * (W0 + phi W1 + phi^2 W2), rotation-scaled DOFs
_W = _embed(
    [[312, -44, 108, 26], [-44, 8, -26, -6], [108, -26, 312, 44], [26, -6, 44, 8]],
    [[588, -77, 252, 63], [-77, 14, -63, -14], [252, -63, 588, 77], [63, -14, 77, 14]],
    [[280, -35, 140, 35], [-35, 7, -35, -7], [140, -35, 280, 35], [35, -7, 35, 7]])
# int N_theta^T N_theta dx = psi^2 / (30 l) * (R0 + phi R1 + phi^2 R2), same scaling
_R = _embed(
    [[36, -3, -36, -3], [-3, 4, 3, -1], [-36, 3, 36, 3], [-3, -1, 3, 4]],
    [[0, 15, 0, 15], [15, 5, -15, -5], [0, -15, 0, -15], [15, -5, -15, 5]],
    [[0, 0, 0, 0], [0, 10, 0, 5], [0, 0, 0, 0], [0, 5, 0, 10]])
# c1, c2 = psi / 12 * (C0 + phi C1), same scaling
_C1 = np.array([[0, 6, 1, 0, -6, -1], [0, 0, 4, 0, 0, 2]], dtype=float)
_C2 = np.array([[0, 6, -1, 0, -6, 1], [0, 0, 2, 0, 0, 4]], dtype=float)


def _row(*entries):
    """Broadcast the entries and stack them along a new last axis."""
    return jnp.stack(jnp.broadcast_arrays(*entries), axis=-1)


def _section(lam: Laminate, l):
    """gamma0 [m], D_hat [N m^2], eta [m^2], phi [-], psi [-] of the element."""
    A11, B11, D11, A55 = (jnp.asarray(a) for a in (lam.A11, lam.B11, lam.D11, lam.A55))
    gamma0 = B11 / A11
    D_hat = D11 - B11**2 / A11
    eta = D_hat / A55
    phi = 12 * eta / l**2
    return gamma0, D_hat, eta, phi, 1 / (1 + phi)


def _neutral_axis_rows(gamma0):
    """r1, r2 (..., 6): u_n at node 1 and node 2 as functions of q_e."""
    g = gamma0[..., None]
    return _E6[0] + g * _E6[2], _E6[3] + g * _E6[5]


def _bending_shape_functions(l, phi, psi, xi):
    """N_w, N_theta (..., 6) at xi = x / l."""
    n_w = psi[..., None] * _row(0.0, (1 - xi) * (1 + phi + xi - 2 * xi**2),
                                l * xi * (xi - 1) * (phi + 2 - 2 * xi) / 2, 0.0,
                                xi * (phi + 3 * xi - 2 * xi**2),
                                -l * xi * (xi - 1) * (phi + 2 * xi) / 2)
    n_theta = psi[..., None] * _row(0.0, -6 * xi * (xi - 1) / l, (1 - xi) * (phi + 1 - 3 * xi),
                                    0.0, 6 * xi * (xi - 1) / l, xi * (phi + 3 * xi - 2))
    return n_w, n_theta


def shape_functions(lam: Laminate, l, x):
    """Shape functions N(x) (3, 6): rows u, w, theta, at a point 0 <= x <= l [m].

    Leaves of ``lam``, ``l`` and ``x`` may carry a common batch shape (...), giving
    (..., 3, 6).
    """
    l, x = jnp.asarray(l), jnp.asarray(x)
    gamma0, _, _, phi, psi = _section(lam, l)
    xi = x / l
    n_w, n_theta = _bending_shape_functions(l, phi, psi, xi)
    r1, r2 = _neutral_axis_rows(gamma0)
    n_u = (1 - xi)[..., None] * r1 + xi[..., None] * r2 - gamma0[..., None] * n_theta
    return jnp.stack(jnp.broadcast_arrays(n_u, n_w, n_theta), axis=-2)


def _strain_operator(lam: Laminate, l, x):
    """B(x) (3, 6): rows u', theta', gamma = theta + w' [1/m, 1/m^2 for w, 1/m for theta]."""
    l, x = jnp.asarray(l), jnp.asarray(x)
    gamma0, _, _, phi, psi = _section(lam, l)
    xi = x / l
    d_theta = (psi / l)[..., None] * _row(0.0, -6 * (2 * xi - 1) / l, -(phi + 4 - 6 * xi), 0.0,
                                          6 * (2 * xi - 1) / l, phi + 6 * xi - 2)
    r1, r2 = _neutral_axis_rows(gamma0)
    d_u = (r2 - r1) / l[..., None] - gamma0[..., None] * d_theta
    gamma = shear_strain_operator(lam, l)
    return jnp.stack(jnp.broadcast_arrays(d_u, d_theta, gamma), axis=-2)


def shear_strain_operator(lam: Laminate, l):
    """s_e (6,): the constant shear strain gamma_xz = s_e . q_e [1/m for w, 1 for theta].

    Closed form ``6 eta / (l (l^2 + 12 eta)) [0, -2, l, 0, 2, l]`` (SPEC §3). Batched
    leaves (...) give (..., 6).
    """
    l = jnp.asarray(l)
    _, _, eta, _, _ = _section(lam, l)
    return (6 * eta / (l * (l**2 + 12 * eta)))[..., None] * _row(0.0, -2.0, l, 0.0, 2.0, l)


def _times(a, b):
    """Product of two vector entries; None is a structural zero."""
    return None if a is None or b is None else a * b


def _plus(a, b):
    return a if b is None else b if a is None else a + b


def _outer_entries(c, a, b=None):
    """Upper-triangle entries {(i, j): x} of ``c a a^T`` (or of ``c (a b^T + b a^T)``) for
    6-vectors given as tuples of entries (None = structural zero, skipped)."""
    out = {}
    for i in range(6):
        for j in range(i, 6):
            t = (_times(a[i], a[j]) if b is None
                 else _plus(_times(a[i], b[j]), _times(b[i], a[j])))
            if t is not None:
                out[i, j] = c * t
    return out


def _sum_entries(*parts):
    out = {}
    for part in parts:
        for ij, x in part.items():
            out[ij] = _plus(out.get(ij), x)
    return out


def _symmetric(entries, shape):
    """(..., 6, 6) from upper-triangle entries; (i, j) and (j, i) are one array, so the
    result is exactly symmetric. One stack of elementwise expressions: no broadcast
    (..., 6, 6) temporaries, which is what keeps large batches fast."""
    zero = jnp.zeros(shape)
    flat = [jnp.broadcast_to(entries.get((min(i, j), max(i, j)), zero), shape)
            for i in range(6) for j in range(6)]
    return jnp.stack(flat, axis=-1).reshape(*shape, 6, 6)


def element_matrices(lam: Laminate, l):
    """Element stiffness and consistent mass, in closed form (module docstring).

    Args:
        lam: :class:`Laminate` of the element's section (scalar leaves, or leaves with a
            common batch shape (...)).
        l: element length [m], scalar or broadcastable to the leaves.

    Returns:
        K_e (6, 6) [N/m, N, N m], M_e (6, 6) [kg, kg m, kg m^2], both exactly symmetric
        ((..., 6, 6) for batched leaves). Equal to ``int B^T D B dx`` and
        ``int N^T I N dx`` of SPEC §3.
    """
    l = jnp.asarray(l)
    g, D_hat, _, phi, psi = _section(lam, l)
    A11, I1, I2, I3 = (jnp.asarray(a) for a in (lam.A11, lam.I1, lam.I2, lam.I3))
    shape = jnp.broadcast_shapes(*(jnp.shape(a) for a in (g, phi, A11, I1, I2, I3)))

    # 6-vectors over q_e = (u1, w1, theta1, u2, w2, theta2); None = structural zero
    r1, r2 = (1.0, None, g, None, None, None), (None, None, None, 1.0, None, g)
    v = (1.0, None, g, -1.0, None, -g)
    e = (None, None, 1.0, None, None, -1.0)
    s = (None, 1.0, -l / 2, None, -1.0, -l / 2)
    K = _sum_entries(_outer_entries(A11 / l, v), _outer_entries(D_hat / l, e),
                     _outer_entries(12 * D_hat * psi / l**3, s))

    J2 = I2 - g * I1
    J3 = I3 - 2 * g * I2 + g**2 * I1
    d = (1.0, 1.0, l, 1.0, 1.0, l)                  # rotation scaling of _W, _R, _C1, _C2
    poly = lambda c: c[0] + phi * (c[1] + phi * c[2])
    w, rot = psi**2 * I1 * l / 840, psi**2 * J3 / (30 * l)
    bending = {(i, j): d[i] * d[j] * (w * poly(_W[:, i, j]) + rot * poly(_R[:, i, j]))
               for i in range(6) for j in range(i, 6) if _W[:, i, j].any() or _R[:, i, j].any()}
    c1, c2 = ([None if not C[:, i].any() else psi / 12 * d[i] * (C[0, i] + phi * C[1, i])
               for i in range(6)] for C in (_C1, _C2))
    M = _sum_entries(bending, _outer_entries(I1 * l / 3, r1), _outer_entries(I1 * l / 3, r2),
                     _outer_entries(I1 * l / 6, r1, r2), _outer_entries(J2, r1, c1),
                     _outer_entries(J2, r2, c2))
    return _symmetric(K, shape), _symmetric(M, shape)
