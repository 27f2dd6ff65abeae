"""The direct gain solver (jbeam.design.gains) against SciPy's own optimizers on the same cost
(slow: about 2 minutes on 2 cores, most of it SciPy's SLSQP with 2 x 3840 constraints)."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.optimize import minimize

from jbeam.config import default_config
from jbeam.control.discretise import modal_sampled_systems
from jbeam.design.gains import gain_scale
from jbeam.design.limit import solve_gain
from jbeam.design.loop import check_loop
from jbeam.design.objective import calibrated_weights, closed_loop_loss
from jbeam.model.statespace import build_state_space

TAU, N = 0.004, 4


@pytest.mark.slow
@pytest.mark.timeout(900)
def test_gain_solver_matches_scipy_and_keeps_the_limit_on_every_phase():
    """jbeam's L-BFGS + exact-limit polish from K = 0 against SciPy L-BFGS-B (penalty)
    then SLSQP (the limit on 64 phases x 24 periods as constraints) from K = 0 and two
    random starts: within 1 % of the best, and within the limit on 256 phases."""
    cfg = default_config()
    ss = build_state_space(cfg)
    w = calibrated_weights(cfg)
    V = float(w.voltage_limit)
    K, info = solve_gain(ss, TAU, N, w)
    ours = check_loop(ss, TAU, N, K, w)
    assert ours.rho < 1 and max(ours.peak_voltage) <= V * (1 + 1e-9)
    assert ours.quadratic < 1.0                      # better than the open loop

    r = ss.omega.shape[0]
    sy = modal_sampled_systems(ss.omega, ss.zeta, ss.B[r:], TAU, N)
    c = np.asarray(gain_scale(ss, TAU, w))
    w64 = dataclasses.replace(w, phases=64)
    wq = dataclasses.replace(w64, voltage_weight=0.0)
    shape = (N * 2, 2)
    quad = jax.jit(jax.value_and_grad(
        lambda z: closed_loop_loss(ss, sy, z.reshape(shape) * c, wq)[1]["quadratic"]))
    pen = jax.jit(jax.value_and_grad(
        lambda z: closed_loop_loss(ss, sy, z.reshape(shape) * c, w64)[0]))

    def volts(z):
        from jbeam.design.objective import held_voltages, tap_starts
        Kz = z.reshape(shape) * c
        M = sy.Phi_tau + sy.Gamma_N @ Kz @ ss.C
        return held_voltages(ss, M, Kz, tap_starts(ss, TAU, w64), 24).ravel()

    g, gj = jax.jit(volts), jax.jit(jax.jacfwd(volts))
    best = np.inf
    rng = np.random.default_rng(0)
    for z0 in [np.zeros(16)] + [0.1 * rng.standard_normal(16) for _ in range(2)]:
        f = lambda z, fn=pen: tuple(np.asarray(v, float) for v in fn(jnp.asarray(z)))
        z = minimize(f, z0, jac=True, method="L-BFGS-B").x
        cons = {"type": "ineq",
                "fun": lambda z: np.concatenate([V - np.asarray(g(z)), V + np.asarray(g(z))]),
                "jac": lambda z: np.concatenate([-np.asarray(gj(z)), np.asarray(gj(z))])}
        res = minimize(lambda z: tuple(np.asarray(v, float) for v in quad(jnp.asarray(z))),
                       z, jac=True, method="SLSQP", constraints=[cons],
                       options={"maxiter": 300})
        chk = check_loop(ss, TAU, N, res.x.reshape(shape) * c, w)
        if chk.rho < 1 and max(chk.peak_voltage) <= V * 1.02:
            best = min(best, chk.quadratic)
    assert np.isfinite(best)
    assert ours.quadratic <= best * 1.01
