"""Multirate closed-loop simulation in JAX (SPEC §8).

The plant is stepped exactly with ZOH matrices on a grid of ``delta = Delta / s``
(``s`` substeps per sub-interval, ``Delta = tau / N``). The output is sampled at
``t = k tau``; on ``[k tau + l Delta, k tau + (l + 1) Delta)`` the actuators hold
``u = K_l y(k tau)``, optionally clipped to ``+-saturate`` [V] (a saturating amplifier).
The disturbance is an impulse ``r0`` [N s] at the tip: ``x(0+) = E r0``.

The ideal output injection ``x_{k+1} = (Phi_tau + G C) x_k`` exists only at the tau
instants; :func:`simulate_injection_held` realises it on the fine grid as a generalised
force ``v_k = Psi_tau^{-1} G y(k tau)`` held over each tau, with
``Psi_h = int_0^h e^{A s} ds`` (so the tau instants are exactly the G recursion).

All simulators are pure, jit-compiled (shapes static: ``N``, ``substeps``,
``n_periods``), differentiable and vmappable.
"""

from __future__ import annotations

from functools import partial
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from jbeam.control.discretise import sampled_systems, zoh
from jbeam.model.statespace import StateSpace
from jbeam.pytree import pytree_dataclass

__all__ = ["Trajectory", "simulate_pof", "simulate_injection", "simulate_injection_held",
           "settling_time", "finite_or_none", "response_metrics", "saturation_summary",
           "tip_frequency_response"]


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
                 r0=1.0, saturate=None) -> Trajectory:
    """Impulse response under periodic output feedback ``u = K_l y(k tau)``.

    Args:
        ss: continuous modal state space.
        K: (N m, p) POF gain [V/V]; zeros for the open loop.
        tau: output-sampling interval [s].
        N: sub-intervals per tau (static).
        n_periods: number of tau periods simulated (static).
        substeps: grid points per sub-interval (static).
        r0: tip impulse [N s].
        saturate: None (linear drive) or the amplifier limit [V] > 0: every held voltage
            is clipped to ``[-saturate, saturate]``, as a saturating amplifier does. The
            loop is then nonlinear: its response no longer scales with ``r0``.

    Returns:
        :class:`Trajectory` on ``t = j tau / (N substeps)``, ``j = 0 .. n_periods N s - 1``;
        ``u`` holds the voltages actually applied (clipped when ``saturate`` is given).
    """
    m, p = ss.B.shape[1], ss.C.shape[0]
    dt = tau / (N * substeps)
    Phi_d, Gamma_d = zoh(ss.A, ss.B, dt)
    K_l = K.reshape(N, m, p)

    def period(x, _):
        u = K_l @ (ss.C @ x)                                           # (N, m)
        if saturate is not None:
            u = jnp.clip(u, -saturate, saturate)
        u = jnp.repeat(u, substeps, axis=0)                            # (N s, m)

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


@partial(jax.jit, static_argnames=("N", "n_periods", "substeps"))
def simulate_injection_held(ss: StateSpace, G, tau, *, N: int, n_periods: int,
                            substeps: int = 4, r0=1.0) -> Trajectory:
    """The G loop on the fine grid of :func:`simulate_pof`, with the injection held.

    Between samples the plant runs free plus the generalised force
    ``v_k = Psi_tau^{-1} G y(k tau)`` (one entry per state equation), held over
    ``[k tau, (k + 1) tau)``; ``Psi_h = int_0^h e^{A s} ds``. At ``t = k tau`` this is
    exactly ``x_{k+1} = (Phi_tau + G C) x_k``; in between it is one continuous
    realisation of the ideal injection (no actuator voltage exists, so ``u = 0``).

    Args:
        ss: continuous modal state space; G: (n, p) injection gain; tau: [s].
        N, substeps: the grid ``dt = tau / (N substeps)`` (static), as in simulate_pof.
        n_periods: tau periods (static); r0: tip impulse [N s].
    """
    n = ss.A.shape[0]
    steps = N * substeps
    dt = tau / steps
    eye = jnp.eye(n, dtype=ss.A.dtype)
    Phi_d, Psi_d = zoh(ss.A, eye, dt)
    _, Psi_tau = zoh(ss.A, eye, tau)
    injection = jnp.linalg.solve(Psi_tau, G)                          # (n, p)

    def period(x, _):
        v = injection @ (ss.C @ x)

        def sub(xc, _):
            return Phi_d @ xc + Psi_d @ v, xc

        return jax.lax.scan(sub, x, None, length=steps)

    _, xs = jax.lax.scan(period, ss.E[:, 0] * r0, None, length=n_periods)
    xs = xs.reshape(-1, n)
    return _trajectory(ss, xs, jnp.zeros((xs.shape[0], ss.B.shape[1]), xs.dtype), dt)


def settling_time(t, y, fraction: float = 0.02, *, hold_fraction: float = 0.05):
    """When ``|y|`` enters and stays in a band of ``fraction`` of its own peak, per column [s].

    The band is ``fraction * max |y|`` (2 % of the signal's own peak); the settling time is
    the first time the peak envelope ``e(t) = max_{s >= t} |y(s)|`` is inside it (the last
    time ``|y|`` is outside it). A signal counts as settled only if it then stays inside
    the band for at least the last ``hold_fraction`` of the record: a signal still outside
    within that final stretch is *not settled within T* and gives ``inf`` (never the end
    of the record, never 0). A signal that is zero throughout has nothing to settle:
    ``nan``.

    Args:
        t: (T,) times [s], uniform; y: (T,) or (T, q) signal.
        fraction: the band, relative to the peak (default 2 %).
        hold_fraction: the final share of the record that must lie inside the band.

    Returns:
        (q,) settling times [s]; ``inf`` = not settled within ``t[-1]``; ``nan`` = zero
        signal.
    """
    y = jnp.abs(y if y.ndim > 1 else y[:, None])
    n = y.shape[0]
    peak = jnp.max(y, axis=0)
    above = y > fraction * peak
    idx = jnp.max(jnp.where(above, jnp.arange(n)[:, None], 0), axis=0)
    hold = max(1, int(round(hold_fraction * n)))
    settle = jnp.where(idx >= n - hold, jnp.inf, t[idx])
    return jnp.where(peak > 0, settle, jnp.nan)


def finite_or_none(v) -> float | None:
    """``float(v)``, or None where it is not finite (a settling time that is not one)."""
    v = float(v)
    return v if np.isfinite(v) else None


def response_metrics(traj: Trajectory, fraction: float = 0.02, *,
                     voltage_limit=None) -> dict:
    """Settling times, peaks and energies of a trajectory (SPEC §8).

    Settling times are those of :func:`settling_time` (2 % of each signal's own peak;
    ``inf`` = not settled within the record, ``nan`` = zero signal).

    Returns a dict of arrays: ``settle_s`` (p,), ``settle_tip_s`` (1,) [s], ``peak_y`` (p,)
    [V], ``peak_u`` (m,) [V], ``peak_tip`` [m], ``control_energy`` [V^2 s] = int u^T u dt,
    ``tip_energy`` [m^2 s] = int w_tip^2 dt; with ``voltage_limit`` [V] also
    ``saturated_s`` (m,) [s]: the time each actuator's held voltage is at or beyond the
    limit (for a clipped run, the time it saturated; for a linear run, the time it would).
    """
    dt = traj.t[1] - traj.t[0]
    extra = {}
    if voltage_limit is not None:
        at_limit = jnp.abs(traj.u) >= voltage_limit * (1 - 1e-12)
        extra["saturated_s"] = jnp.sum(at_limit, axis=0, dtype=dt.dtype) * dt
    return {
        **extra,
        "settle_tip_s": settling_time(traj.t, traj.w_tip, fraction),
        "peak_tip": jnp.max(jnp.abs(traj.w_tip)),
        "settle_s": settling_time(traj.t, traj.y, fraction),
        "peak_y": jnp.max(jnp.abs(traj.y), axis=0),
        "peak_u": jnp.max(jnp.abs(traj.u), axis=0),
        "control_energy": jnp.sum(traj.u**2) * dt,
        "tip_energy": jnp.sum(traj.w_tip**2) * dt,
    }


def saturation_summary(ss: StateSpace, K, tau, *, N: int, n_periods: int, voltage_limit,
                       substeps: int = 4, r0=1.0) -> tuple[dict, Trajectory, Trajectory]:
    """The POF loop with and without the drive clipped at ``voltage_limit`` (host side).

    Args:
        ss, K, tau, N, n_periods, substeps, r0: as :func:`simulate_pof`.
        voltage_limit: amplifier limit [V].

    Returns:
        (summary, saturated trajectory, linear trajectory). ``summary`` has plain floats
        and lists: ``voltage_limit`` [V], ``r0`` [N s], ``saturated_s`` (m,) [s] - time
        each actuator sat at the limit; ``demand_over_limit_s`` (m,) [s] - time the linear
        loop's demand exceeds it; ``peak_u_demand`` (m,) [V]; and for ``"saturated"`` and
        ``"linear"``: ``tip_energy`` [m^2 s], ``peak_tip`` [m], ``settle_s`` (p,),
        ``settle_tip_s`` [s] (None: not settled within the horizon), ``peak_y`` (p,) [V].
    """
    lim = jnp.asarray(voltage_limit, dtype=jnp.result_type(float))
    sat = simulate_pof(ss, K, tau, N=N, n_periods=n_periods, substeps=substeps, r0=r0,
                       saturate=lim)
    lin = simulate_pof(ss, K, tau, N=N, n_periods=n_periods, substeps=substeps, r0=r0)
    m_sat = response_metrics(sat, voltage_limit=lim)
    m_lin = response_metrics(lin, voltage_limit=lim)

    def cases(m):
        return {"tip_energy": float(m["tip_energy"]), "peak_tip": float(m["peak_tip"]),
                "settle_s": [finite_or_none(v) for v in m["settle_s"]],
                "settle_tip_s": finite_or_none(m["settle_tip_s"][0]),
                "peak_y": [float(v) for v in m["peak_y"]]}

    summary = {
        "voltage_limit": float(voltage_limit), "r0": float(r0),
        "horizon_s": float(n_periods * tau),
        "saturated_s": [float(v) for v in m_sat["saturated_s"]],
        "demand_over_limit_s": [float(v) for v in m_lin["saturated_s"]],
        "peak_u_demand": [float(v) for v in m_lin["peak_u"]],
        "saturated": cases(m_sat), "linear": cases(m_lin),
    }
    return summary, sat, lin


def tip_frequency_response(ss: StateSpace, K, tau: float, N: int, freqs_hz):
    """Tip displacement per unit tip force [m/N] of the POF loop, from the lifted tau model.

    Host side (NumPy). The force is held over each sub-interval Delta = tau / N (ZOH) and
    the tip is sampled at the Delta instants, so the loop is an N-periodic Delta-rate system.
    Lifted over one tau period (N force samples in, N tip samples out) it is time-invariant:
    ``H_L(z) = C_L (z I - M)^{-1} B_L + D_L`` with ``M = Phi_tau + Gamma_N K C``. A force
    ``e^{j w t}`` then gives a tip response at ``w`` plus aliases at ``w + 2 pi q / tau``;
    the returned value is the component at ``w`` (the fundamental harmonic):
    ``H_0(w) = v^H H_L(e^{j w tau}) v / N``, ``v_i = e^{j w i Delta}``. With ``K = 0`` it is
    the Delta-sampled plant's transfer function. Valid up to the Delta Nyquist frequency
    ``1 / (2 Delta)``.

    Args:
        ss: modal state space; K: (N m, p) POF gain [V/V] (zeros: open loop);
        tau: [s]; N: sub-intervals; freqs_hz: (F,) frequencies [Hz] below 1 / (2 Delta).

    Returns:
        (F,) complex tip receptance [m/N].
    """
    B = np.asarray(ss.B, float)
    C, C_tip = np.asarray(ss.C, float), np.asarray(ss.C_tip, float)[0]
    n, m = B.shape
    delta = tau / N
    f = np.asarray(freqs_hz, float)
    if np.any(f >= 0.5 / delta):
        raise ValueError(f"freqs_hz up to {f.max():g} Hz: must lie below the Delta Nyquist "
                         f"frequency 1 / (2 Delta) = {0.5 / delta:g} Hz")
    sy = sampled_systems(ss.A, jnp.concatenate([ss.B, ss.E], axis=1), tau, N)
    Phi, Gam = np.asarray(sy.Phi, float), np.asarray(sy.Gamma, float)
    Gam_u, Gam_f = Gam[:, :m], Gam[:, m]
    K_l = np.asarray(K, float).reshape(N, m, C.shape[0])
    X = np.eye(n)                     # x_{k,l} = X_l x_k + sum_i F_{l,i} f_{k,i}
    F = np.zeros((n, N))
    C_L, D_L = np.zeros((N, n)), np.zeros((N, N))
    for l in range(N):
        C_L[l], D_L[l] = C_tip @ X, C_tip @ F
        X = Phi @ X + Gam_u @ K_l[l] @ C
        F = Phi @ F
        F[:, l] += Gam_f
    M, B_L = X, F
    w = 2 * np.pi * f
    z = np.exp(1j * w * tau)
    v = np.exp(1j * np.outer(w, np.arange(N) * delta))                    # (F, N)
    resolvent = np.linalg.solve(z[:, None, None] * np.eye(n) - M, (B_L @ v.T).T[..., None])
    Hv = np.einsum("ln,fn->fl", C_L, resolvent[..., 0]) + v @ D_L.T        # (F, N)
    return np.einsum("fl,fl->f", v.conj(), Hv) / N
