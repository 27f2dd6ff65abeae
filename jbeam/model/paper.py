"""The paper's own numbers: its printed plant (eq 106) and its printed results.

``data/printed_plant.json`` is the decoded PDF (see its ``source`` and ``confidence``
fields): the modal state space of eq (106), the matrices of eqs (121)-(126) and
Tables 3-4. :func:`printed_plant_state_space` turns eq (106) into a jbeam
:class:`~jbeam.model.statespace.StateSpace`.
"""

from __future__ import annotations

import json
from functools import lru_cache
from importlib.resources import files

import jax.numpy as jnp
import numpy as np

from jbeam.model.statespace import StateSpace

__all__ = ["printed_plant", "printed_plant_state_space"]


@lru_cache(maxsize=1)
def _load() -> dict:
    return json.loads(files("jbeam").joinpath("data/printed_plant.json").read_text())


def printed_plant() -> dict:
    """The decoded printed numbers (a fresh copy of the JSON)."""
    return json.loads(json.dumps(_load()))


def printed_plant_state_space() -> StateSpace:
    """Eq (106) as a StateSpace: omega and zeta read off the modal A.

    The paper prints no tip-displacement output, so ``C_tip`` is zero.
    """
    data = _load()
    A = np.asarray(data["A"], dtype=float)
    r = A.shape[0] // 2
    k = -np.diag(A[r:, :r])
    c = -np.diag(A[r:, r:])
    omega = np.sqrt(k)
    return StateSpace(A=jnp.asarray(A), B=jnp.asarray(data["B"]), C=jnp.asarray(data["C"]),
                      D=jnp.asarray(data["D"]), E=jnp.asarray(data["E"]),
                      C_tip=jnp.zeros((1, 2 * r)), omega=jnp.asarray(omega),
                      zeta=jnp.asarray(c / (2 * omega)))
