"""Test configuration: float64 on, strict dtype promotion, shared fixtures."""

import jax

jax.config.update("jax_enable_x64", True)
jax.config.update("jax_numpy_dtype_promotion", "strict")

import numpy as np  # noqa: E402
import pytest  # noqa: E402

from jbeam.config import Beam, Layer, Material, PiezoMaterial, paper_config  # noqa: E402


@pytest.fixture
def paper():
    return paper_config()


def uniform_beam(length=0.2, n_elements=8, *, top_thickness=1e-3, top_modulus=193.06e9,
                 foam=None):
    """A patch-free sandwich beam (uniform section); unsymmetric if the top face differs."""
    face = Material.isotropic(193.06e9, 0.3, 8030.0)
    top = Material.isotropic(top_modulus, 0.3, 8030.0)
    foam = foam or Material(0.0, 0.0, 0.0)
    return Beam(length=length, width=0.02, bottom_face=Layer(1e-3, face),
                top_face=Layer(top_thickness, top), core_thickness=1e-3,
                piezo=PiezoMaterial(84.1e9, 23.0e9, 7900.0, 741e-12), foam=foam,
                n_elements=n_elements)


def rel(a, b):
    a, b = np.asarray(a), np.asarray(b)
    return np.max(np.abs(a - b)) / np.max(np.abs(b))
