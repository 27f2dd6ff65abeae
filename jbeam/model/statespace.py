"""Modal state space of the smart beam (SPEC §6).

State ``x = (g, gdot)`` (2r) of mass-normalised modal coordinates g:

    A = [[0, I], [-K*, -C*]],  B = [0; T^T H],  E = [0; T^T f_ext],  C = [0, P^T T],  D = 0

with ``K* = diag(omega^2)`` and Rayleigh damping ``C* = alpha I + beta K*``. Inputs are
actuator voltages [V], outputs sensor voltages [V], the disturbance a tip force [N].
"""

from __future__ import annotations

import dataclasses
from functools import partial
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from jbeam.config import Config, Robust
from jbeam.errors import require_x64
from jbeam.model.assembly import Assembly, assemble, tip_dof
from jbeam.model.modal import ModalModel, check_mode_separation, modal_model
from jbeam.pytree import pytree_dataclass

__all__ = ["StateSpace", "state_space", "sensor_chain", "full_order_state_space",
           "build_state_space", "build_model", "design_models"]


@pytree_dataclass
class StateSpace:
    """Continuous-time modal model ``xdot = A x + B u + E r``, ``y = C x + D u``.

    Attributes:
        A: (2r, 2r) [1/s, 1/s^2].
        B: (2r, m) input matrix [per V].
        C: (p, 2r) output matrix [V per state unit].
        D: (p, m) zero.
        E: (2r, 1) tip-force disturbance matrix [per N].
        C_tip: (1, 2r) tip transverse displacement from the state [m].
        omega: (r,) natural frequencies [rad/s].
        zeta: (r,) open-loop modal damping ratios ``(alpha + beta omega^2) / (2 omega)``.
    """

    A: Any
    B: Any
    C: Any
    D: Any
    E: Any
    C_tip: Any
    omega: Any
    zeta: Any


def sensor_chain(config: Config) -> dict:
    """The measurement-chain keywords of :func:`state_space` for ``config``."""
    return {"amplifier": config.sensor_amplifier,
            "charge_per_current": config.charge_gain / config.signal_gain}


def state_space(assembly: Assembly, modal: ModalModel, alpha, beta, *,
                amplifier: str = "current", charge_per_current=1.0) -> StateSpace:
    """State space from the assembled matrices and a modal basis.

    ``amplifier = "current"`` reads ``y = Gc dq/dt`` (strain rate, the velocity half of
    the state; the paper's); ``"charge"`` reads ``y = Gq q`` (strain, the displacement
    half), ``charge_per_current = Gq / Gc`` [1/s] (``assembly.P`` carries Gc).
    """
    T, omega = modal.T, modal.omega
    r = omega.shape[0]
    n_el = assembly.K.shape[0] // 3
    k_star = omega**2
    c_star = alpha + beta * k_star
    zeros, eye = jnp.zeros((r, r), T.dtype), jnp.eye(r, dtype=T.dtype)
    A = jnp.block([[zeros, eye], [-jnp.diag(k_star), -jnp.diag(c_star)]])
    B = jnp.concatenate([jnp.zeros((r, assembly.H.shape[1]), T.dtype), T.T @ assembly.H])
    E = jnp.concatenate([jnp.zeros(r, T.dtype), T.T @ assembly.f_ext])[:, None]
    sensed = assembly.P.T @ T
    zero = jnp.zeros((assembly.P.shape[1], r), T.dtype)
    if amplifier == "current":
        C = jnp.concatenate([zero, sensed], axis=1)
    elif amplifier == "charge":
        C = jnp.concatenate([charge_per_current * sensed, zero], axis=1)
    else:
        raise ValueError(f"amplifier={amplifier!r}: must be 'current' or 'charge'")
    D = jnp.zeros((C.shape[0], B.shape[1]), T.dtype)
    C_tip = jnp.concatenate([T[tip_dof(n_el)], jnp.zeros(r, T.dtype)])[None, :]
    return StateSpace(A=A, B=B, C=C, D=D, E=E, C_tip=C_tip, omega=omega,
                      zeta=c_star / (2 * omega))


def build_model(config: Config, *, full_order: bool = False, modal_start=None):
    """FE assembly, modal model and state space for ``config`` in one call.

    One compiled function per configuration structure (mesh, patch counts, mode count,
    sensor chain); the numbers are its arguments. Called op by op it took ~11 s the
    first time in a process and ~0.2 s each time after; compiled, ~3 s once and ~2 ms
    (the host-side callers - calibration, the design space, certification, the CLI -
    call it many times per command). Inside a traced function it is inlined.

    Args:
        config: the design.
        full_order: keep every FE mode (for spillover checks) instead of the r lowest
            bending modes.
        modal_start: optional (n, k) warm start of the reduced model's eigensolver
            (:func:`jbeam.model.modal.reference_start`; the sweep passes it).

    Returns:
        (assembly, modal, state_space).
    """
    require_x64()
    return _build_model(_strong(config), None if full_order else modal_start,
                        full_order=full_order)


def _strong(config: Config) -> Config:
    """``config`` as the model sees it, so that every configuration with the same model
    structure shares one compilation of :func:`_build_model` (each distinct signature
    compiled its own, ~2 s, three times in one ``jbeam optimize``): its concrete leaves
    as NumPy arrays (a configuration read from a file has Python floats, weakly typed to
    JAX; one decoded from a design's parameters float64 arrays; traced leaves - a model
    built inside a ``jit``/``vmap`` - are kept), and the control and disturbance settings,
    which the model does not read, at one fixed value (their static fields - N, the gain
    route, the designed modes - are part of the signature)."""
    control = dataclasses.replace(config.control, N=1, injection="robust", gain="optimal",
                                  refine_steps=0, designed_modes=None, tip_reference=None,
                                  frequency_ratio=None)
    config = dataclasses.replace(config, control=control, disturbance_timing="any",
                                 disturbance_duration=5.0e-4, robust=Robust())

    def leaf(x):
        return x if isinstance(x, jax.core.Tracer) else np.asarray(x)

    return jax.tree_util.tree_map(leaf, config)


@partial(jax.jit, static_argnames=("full_order",))
def _build_model(config: Config, modal_start, *, full_order: bool):
    assembly = assemble(config)
    modal = modal_model(assembly, None if full_order else config.n_modes, start=modal_start)
    ss = state_space(assembly, modal, config.rayleigh_alpha, config.rayleigh_beta,
                     **sensor_chain(config))
    return assembly, modal, ss


@jax.jit
def _full_order_from(config: Config, assembly: Assembly) -> StateSpace:
    return state_space(assembly, modal_model(assembly, None), config.rayleigh_alpha,
                       config.rayleigh_beta, **sensor_chain(config))


def full_order_state_space(config: Config, assembly: Assembly | None = None) -> StateSpace:
    """The state space of every FE mode of ``config`` (spillover checks), from
    ``assembly`` if given."""
    if assembly is None:
        return build_model(config, full_order=True)[2]
    return _full_order_from(config, assembly)


def design_models(config: Config, *, full_order: bool = True):
    """The models a design of ``config`` is solved and certified on: ``(reduced,
    full-order or None)`` state spaces, the kept modes' separation checked
    (:func:`jbeam.model.modal.check_mode_separation`; raises where it fails)."""
    assembly, modal, ss = build_model(config)
    check_mode_separation(modal)
    return ss, (full_order_state_space(config, assembly) if full_order else None)


def build_state_space(config: Config, *, full_order: bool = False,
                      modal_start=None) -> StateSpace:
    """The state space of ``config`` (see :func:`build_model`)."""
    return build_model(config, full_order=full_order, modal_start=modal_start)[2]
