"""Laminate (stack-integrated) coefficients of a layered beam section (SPEC §2).

For layers k = 1..n bottom -> top with interfaces z_0 < ... < z_n (z = 0 at mid-height),
width c, Q11 = E_k, Q55 = G_k, density rho_k:

    A11 = c sum E_k dz,   B11 = c/2 sum E_k d(z^2),   D11 = c/3 sum E_k d(z^3)
    A55 = kappa c sum G_k dz
    I1  = c sum rho_k dz, I2  = c/2 sum rho_k d(z^2), I3  = c/3 sum rho_k d(z^3)

Units: A11 [N], B11 [N m], D11 [N m^2], A55 [N]; I1 [kg/m], I2 [kg], I3 [kg m].
"""

from __future__ import annotations

from typing import Any

import jax.numpy as jnp

from jbeam.pytree import pytree_dataclass

__all__ = ["Laminate", "laminate_coefficients", "sandwich_laminate"]


@pytree_dataclass
class Laminate:
    """Section coefficients; each leaf a scalar or a batch (e.g. one per element)."""

    A11: Any
    B11: Any
    D11: Any
    A55: Any
    I1: Any
    I2: Any
    I3: Any


def laminate_coefficients(thicknesses, youngs, shear, density, width, shear_correction):
    """Laminate coefficients of a stack of layers, bottom to top.

    Args:
        thicknesses: (n,) layer thicknesses [m].
        youngs, shear, density: (n,) E_k [Pa], G_k [Pa], rho_k [kg/m^3].
        width: c [m].
        shear_correction: kappa.

    Returns:
        :class:`Laminate` with scalar leaves.
    """
    t = jnp.asarray(thicknesses)
    z = jnp.concatenate([jnp.zeros(1, t.dtype), jnp.cumsum(t)]) - 0.5 * jnp.sum(t)
    d1, d2, d3 = z[1:] - z[:-1], z[1:] ** 2 - z[:-1] ** 2, z[1:] ** 3 - z[:-1] ** 3
    E, G, rho = jnp.asarray(youngs), jnp.asarray(shear), jnp.asarray(density)
    return Laminate(
        A11=width * jnp.sum(E * d1), B11=width / 2 * jnp.sum(E * d2),
        D11=width / 3 * jnp.sum(E * d3), A55=shear_correction * width * jnp.sum(G * d1),
        I1=width * jnp.sum(rho * d1), I2=width / 2 * jnp.sum(rho * d2),
        I3=width / 3 * jnp.sum(rho * d3))


def sandwich_laminate(beam, core_fraction):
    """Section of ``beam`` whose core is piezo by ``core_fraction`` and foam by the rest.

    Stiffness and density of the core mix linearly, so every coefficient is affine in
    ``core_fraction`` (SPEC §5).

    Args:
        beam: :class:`jbeam.config.Beam`.
        core_fraction: scalar in [0, 1] (0 = all foam, 1 = all piezo).
    """
    f = jnp.asarray(core_fraction)
    pz, fo = beam.piezo, beam.foam
    core_E = f * pz.youngs_modulus + (1 - f) * fo.youngs_modulus
    core_G = f * pz.shear_modulus + (1 - f) * fo.shear_modulus
    core_rho = f * pz.density + (1 - f) * fo.density
    b, t = beam.bottom_face, beam.top_face
    stack = lambda bottom, core, top: jnp.stack(jnp.broadcast_arrays(bottom, core, top))
    return laminate_coefficients(
        stack(b.thickness, beam.core_thickness, t.thickness),
        stack(b.material.youngs_modulus, core_E, t.material.youngs_modulus),
        stack(b.material.shear_modulus, core_G, t.material.shear_modulus),
        stack(b.material.density, core_rho, t.material.density),
        beam.width, beam.shear_correction)
