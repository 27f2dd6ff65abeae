"""python-control interop: its discrete simulation against jbeam's (SPEC §8).

References: python-control's own ``initial_response`` / ``forced_response`` and ``c2d``
(an independent implementation of discrete simulation and ZOH sampling), against
jbeam.simulate.simulate_pof at the sampling instants and on the fine grid.
"""

import jax.numpy as jnp
import numpy as np
import pytest

control = pytest.importorskip("control")

from jbeam.interop import closed_loop_statespace, design_closed_loop, plant_statespace  # noqa: E402
from jbeam.simulate import simulate_pof  # noqa: E402
from jbeam.statespace import StateSpace  # noqa: E402

TAU, N, S, R0 = 0.004, 10, 2, 1e-4


class _Design:
    """A stand-in for PofDesign: the attributes design_closed_loop reads."""

    def __init__(self, ss, K):
        self.ss, self.K, self.tau, self.N = ss, K, TAU, N


@pytest.fixture(scope="module")
def design():
    """A two-mode modal plant (50 Hz, 300 Hz, zeta 2 %) with two inputs and outputs and a
    fixed random POF gain: interop is about agreement, so no FE build and no LMI."""
    rng = np.random.default_rng(7)
    omega, zeta = np.array([2 * np.pi * 50, 2 * np.pi * 300]), np.array([0.02, 0.02])
    r = 2
    A = np.block([[np.zeros((r, r)), np.eye(r)],
                  [-np.diag(omega**2), -np.diag(2 * zeta * omega)]])
    B = np.vstack([np.zeros((r, 2)), rng.normal(size=(r, 2))])
    C = np.hstack([rng.normal(size=(2, r)) * 1e2, np.zeros((2, r))])
    E = np.vstack([np.zeros((r, 1)), rng.normal(size=(r, 1))])
    C_tip = np.hstack([rng.normal(size=(1, r)), np.zeros((1, r))])
    ss = StateSpace(A=jnp.asarray(A), B=jnp.asarray(B), C=jnp.asarray(C),
                    D=jnp.zeros((2, 2)), E=jnp.asarray(E), C_tip=jnp.asarray(C_tip),
                    omega=jnp.asarray(omega), zeta=jnp.asarray(zeta))
    K = rng.normal(size=(N * 2, 2)) * 1e4     # ||Gamma_N K C|| ~ 0.3 ||Phi_tau||, rho 0.97
    return _Design(ss, K)


def test_tau_rate_closed_loop_matches_jbeam_simulation(design):
    """control.initial_response of (Phi_tau + Gamma_N K C, E r0) equals simulate_pof's
    y and w_tip at t = k tau to round-off."""
    ss = design.ss
    n_periods = 15
    sys = design_closed_loop(design)
    assert control.isdtime(sys, strict=True) and sys.dt == TAU
    x0 = R0 * np.asarray(ss.E)[:, 0]
    resp = control.initial_response(sys, T=np.arange(n_periods) * TAU, X0=x0)
    traj = simulate_pof(ss, jnp.asarray(design.K), TAU, N=N, n_periods=n_periods,
                        substeps=S, r0=R0)
    y_jb = np.column_stack([traj.y, traj.w_tip])[:: N * S]
    scale = np.abs(y_jb).max(axis=0)
    np.testing.assert_allclose(resp.outputs.T / scale, y_jb / scale, rtol=0, atol=1e-9)
    open_loop = control.initial_response(closed_loop_statespace(ss, 0 * design.K, TAU, N),
                                         T=np.arange(n_periods) * TAU, X0=x0)
    assert np.abs(open_loop.outputs - resp.outputs).max() > 1e-3 * scale.max()  # K acts
    assert np.abs(resp.outputs[-1]).max() > 0                      # w_tip is not zero


def test_lifted_input_is_the_held_voltage(design):
    """control.forced_response with the lifted input v = K y(0) on period 0 only (zero
    state) equals the designed loop started from the state that input produces."""
    ss = design.ss
    sys = closed_loop_statespace(ss, design.K, TAU, N)
    x0 = R0 * np.asarray(ss.E)[:, 0]
    v0 = design.K @ (np.asarray(ss.C) @ x0)                 # the held voltages of period 0
    U = np.zeros((sys.ninputs, 6))
    U[:, 0] = v0
    forced = control.forced_response(sys, T=np.arange(6) * TAU, U=U)
    # from x0 the free loop gives x1 = Phi_tau x0 + Gamma_N K C x0; forced from 0 gives
    # Gamma_N v0 at k = 1, so (forced + open-loop-propagated x0) = free loop from x0
    free = control.initial_response(sys, T=np.arange(6) * TAU, X0=x0)
    Phi_tau = sys.A - sys.B @ design.K @ np.asarray(ss.C)
    x1_free = Phi_tau @ x0
    rest = control.initial_response(sys, T=np.arange(5) * TAU, X0=x1_free)
    combined = forced.outputs[:, 1:] + rest.outputs
    np.testing.assert_allclose(combined, free.outputs[:, 1:], rtol=0,
                               atol=1e-9 * np.abs(free.outputs).max())


def test_plant_sampled_by_control_matches_open_loop_simulation(design):
    """control.c2d(plant, dt, 'zoh') + initial_response equals simulate_pof with K = 0."""
    ss = design.ss
    plant = plant_statespace(ss)
    assert plant.ninputs == 3 and plant.noutputs == 3 and control.isctime(plant, strict=True)
    dt = TAU / (N * S)
    n_periods = 3
    resp = control.initial_response(control.c2d(plant, dt, "zoh"),
                                    T=np.arange(n_periods * N * S) * dt,
                                    X0=R0 * np.asarray(ss.E)[:, 0])
    traj = simulate_pof(ss, jnp.zeros_like(jnp.asarray(design.K)), TAU, N=N,
                        n_periods=n_periods, substeps=S, r0=R0)
    y_jb = np.column_stack([traj.y, traj.w_tip])
    scale = np.abs(y_jb).max(axis=0)
    np.testing.assert_allclose(resp.outputs.T / scale, y_jb / scale, rtol=0, atol=1e-9)


def test_wrong_K_shape_is_a_clear_error(design):
    with pytest.raises(ValueError, match="expected"):
        closed_loop_statespace(design.ss, design.K[:4], TAU, N)
