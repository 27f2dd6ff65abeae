"""jax.grad of frequencies and of B, C entries against central finite differences."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jbeam.config import Patches, paper_config
from jbeam.model.statespace import build_state_space


def _model_outputs(params):
    cfg = paper_config()
    beam = cfg.beam
    face = dataclasses.replace(beam.bottom_face, thickness=params["t_face"])
    piezo = dataclasses.replace(beam.piezo, youngs_modulus=params["E_p"])
    beam = dataclasses.replace(beam, bottom_face=face, piezo=piezo)
    patches = Patches(params["act"], params["sen"], 0.025, smoothing=2e-3)
    ss = build_state_space(dataclasses.replace(cfg, beam=beam, patches=patches))
    return jnp.concatenate([ss.omega / (2 * jnp.pi), ss.B[3:].ravel() * 1e3,
                            ss.C[:, 3:].ravel()])


#: one compilation for the forward values (every finite difference) and one for the
#: reverse-mode jacobian (every parameter), instead of op-by-op dispatch per call
_outputs = jax.jit(_model_outputs)

PARAMS = {"act": jnp.array([0.041, 0.083]), "sen": jnp.array([0.129, 0.171]),
          "t_face": jnp.asarray(1.0e-3), "E_p": jnp.asarray(84.1e9)}


@pytest.fixture(scope="module")
def jacobian():
    return jax.jit(jax.jacrev(_model_outputs))(PARAMS)


@pytest.mark.parametrize("name", sorted(PARAMS))
def test_model_gradients_against_finite_differences(name, jacobian):
    """Reference: central finite differences (step 1e-4 relative) of the same outputs."""
    jac = jacobian[name]
    x0 = np.asarray(PARAMS[name], dtype=float)
    flat = x0.reshape(-1)
    for k in range(flat.size):
        h = 1e-4 * max(abs(flat[k]), 1e-3)
        plus, minus = flat.copy(), flat.copy()
        plus[k] += h
        minus[k] -= h
        fd = (np.asarray(_outputs({**PARAMS, name: jnp.asarray(plus.reshape(x0.shape))}))
              - np.asarray(_outputs({**PARAMS, name: jnp.asarray(minus.reshape(x0.shape))}))
              ) / (2 * h)
        ad = np.asarray(jac).reshape(-1, flat.size)[:, k]
        scale = np.max(np.abs(fd))
        # the outputs do depend on the parameter: the frequencies and B, C entries are
        # O(1e2-1e3), so a derivative below 1e-3 of that per unit change would be none
        # (an all-zero jacobian would pass the comparison below with any tolerance)
        out = np.abs(np.asarray(_outputs(PARAMS))).max()
        assert scale * max(abs(flat[k]), 1e-3) > 1e-3 * out, (name, k, scale)
        np.testing.assert_allclose(ad, fd, rtol=0, atol=2e-5 * scale)
