"""Multirate closed-loop simulation in JAX (SPEC §8).

The plant is stepped exactly with ZOH matrices on a grid of ``delta = Delta / s``
(``s`` substeps per sub-interval, ``Delta = tau / N``). The output is sampled at
``t = k tau``; on ``[k tau + l Delta, k tau + (l + 1) Delta)`` the actuators hold
``u = K_l y(k tau)``. The disturbance is an impulse ``r0`` [N s] at the tip:
``x(0+) = E r0``.

All simulators are pure, jit-compiled (shapes static: ``N``, ``substeps``,
``n_periods``), differentiable and vmappable.
"""

from __future__ import annotations

from functools import partial
from typing import Any

import jax
import jax.numpy as jnp

from jbeam.discretise import zoh
from jbeam.pytree import pytree_dataclass
from jbeam.statespace import StateSpace

__all__ = ["Trajectory", "simulate_pof", "simulate_injection", "settling_time",
           "response_metrics"]


@pytree_dataclass
class Trajectory:
    """A simulated response on a uniform grid.

    Attributes:
        t: (T,) time [s].
        x: (T, n) modal state.
        y: (T, p) sensor voltages [V].
        u: (T, m) actuator voltages [V] (held values).
        w_tip: (T,) tip transverse displacement [m].
    """

    t: Any
    x: Any
    y: Any
    u: Any
    w_tip: Any


def _trajectory(ss: StateSpace, xs, us, dt):
    t = jnp.arange(xs.shape[0], dtype=xs.dtype) * dt
    return Trajectory(t=t, x=xs, y=xs @ ss.C.T, u=us, w_tip=xs @ ss.C_tip[0])


@partial(jax.jit, static_argnames=("N", "n_periods", "substeps"))
def simulate_pof(ss: StateSpace, K, tau, *, N: int, n_periods: int, substeps: int = 4,
                 r0=1.0) -> Trajectory:
    """Impulse response under periodic output feedback ``u = K_l y(k tau)``.

    Args:
        ss: continuous modal state space.
        K: (N m, p) POF gain [V/V]; zeros for the open loop.
        tau: output-sampling interval [s].
        N: sub-intervals per tau (static).
        n_periods: number of tau periods simulated (static).
        substeps: grid points per sub-interval (static).
        r0: tip impulse [N s].

    Returns:
        :class:`Trajectory` on ``t = j tau / (N substeps)``, ``j = 0 .. n_periods N s - 1``.
    """
    m, p = ss.B.shape[1], ss.C.shape[0]
    dt = tau / (N * substeps)
    Phi_d, Gamma_d = zoh(ss.A, ss.B, dt)
    K_l = K.reshape(N, m, p)

    def period(x, _):
        u = jnp.repeat(K_l @ (ss.C @ x), substeps, axis=0)            # (N s, m)

        def sub(xc, ui):
            return Phi_d @ xc + Gamma_d @ ui, xc

        x_end, xs = jax.lax.scan(sub, x, u)
        return x_end, (xs, u)

    x0 = ss.E[:, 0] * r0
    _, (xs, us) = jax.lax.scan(period, x0, None, length=n_periods)
    n = x0.shape[0]
    return _trajectory(ss, xs.reshape(-1, n), us.reshape(-1, m), dt)


@partial(jax.jit, static_argnames=("n_periods",))
def simulate_injection(ss: StateSpace, G, tau, *, n_periods: int, r0=1.0) -> Trajectory:
    """The paper's "closed loop with G": ``x_{k+1} = (Phi_tau + G C) x_k`` at the tau
    instants (an ideal output injection; no actuator voltage exists, so ``u = 0``)."""
    Phi_tau, _ = zoh(ss.A, ss.B, tau)
    M = Phi_tau + G @ ss.C

    def step(x, _):
        return M @ x, x

    _, xs = jax.lax.scan(step, ss.E[:, 0] * r0, None, length=n_periods)
    return _trajectory(ss, xs, jnp.zeros((n_periods, ss.B.shape[1]), xs.dtype), tau)


def settling_time(t, y, fraction: float = 0.02):
    """Last time ``|y|`` exceeds ``fraction`` of its peak, per column [s].

    Args:
        t: (T,) times; y: (T,) or (T, q) signal.
    """
    y = jnp.abs(y if y.ndim > 1 else y[:, None])
    above = y > fraction * jnp.max(y, axis=0)
    idx = jnp.max(jnp.where(above, jnp.arange(y.shape[0])[:, None], 0), axis=0)
    return t[idx]


def response_metrics(traj: Trajectory, fraction: float = 0.02) -> dict:
    """Settling times, peaks and energies of a trajectory (SPEC §8).

    Returns a dict of arrays: ``settle_s`` (p,), ``peak_y`` (p,), ``peak_u`` (m,),
    ``control_energy`` [V^2 s] = int u^T u dt, ``tip_energy`` [m^2 s] = int w_tip^2 dt.
    """
    dt = traj.t[1] - traj.t[0]
    return {
        "settle_s": settling_time(traj.t, traj.y, fraction),
        "peak_y": jnp.max(jnp.abs(traj.y), axis=0),
        "peak_u": jnp.max(jnp.abs(traj.u), axis=0),
        "control_energy": jnp.sum(traj.u**2) * dt,
        "tip_energy": jnp.sum(traj.w_tip**2) * dt,
    }
