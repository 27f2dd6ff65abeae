"""The exact-limit step (jbeam.design.limit): always feasible, against references written
here in NumPy - held voltages by a plain loop of periods and NumPy's eigenvalues."""

import dataclasses

import jax.numpy as jnp
import numpy as np
import pytest

from jbeam.config import default_config
from jbeam.control import tap_loop
from jbeam.control.arrival import PHASES_CERTIFY, open_loop_gramian, phase_grid
from jbeam.control.discretise import modal_sampled_systems
from jbeam.design import limit
from jbeam.design.gains import gain_scale
from jbeam.design.loop import check_loop, voltage_starts
from jbeam.design.objective import calibrated_weights, tap_starts
from jbeam.design.problem import DesignProblem
from jbeam.model.statespace import build_state_space

TAU, N = 0.004, 2


@pytest.fixture(scope="module")
def far_start():
    """The default beam at tau = 4 ms, N = 2 and a stable start 17 x over the limit (a
    seeded random search of scaled gains once found it; stability and the multiple are
    checked here with NumPy's eigenvalues and the first sample's held voltages)."""
    cfg = default_config()
    ss = build_state_space(cfg)
    w = calibrated_weights(cfg)
    sy = modal_sampled_systems(ss.omega, ss.zeta, ss.B[ss.omega.shape[0]:], TAU, N)
    c = np.asarray(gain_scale(ss, TAU, w))
    Kt = np.array([[-1.64, 7.719], [14.212, 2.441], [-0.539, -0.74], [-6.312, -3.15]])
    K = Kt * c[None, :]
    mats = tuple(np.asarray(a) for a in (sy.Phi_tau, sy.Gamma_N, ss.C))
    Phi, Gam, C = mats
    X0 = np.asarray(tap_starts(ss, TAU, w))
    over = np.abs(X0 @ C.T @ K.T).max() / float(w.voltage_limit)
    assert np.max(np.abs(np.linalg.eigvals(Phi + Gam @ K @ C))) < 1 and over > 10
    return ss, w, K, mats


def _whole_response(ss, w, K, mats, periods=20_000):
    """rho and the peak held voltage over the whole response at certification's phases,
    by a plain NumPy loop of periods (until every state is 1e-12 of its start)."""
    Phi, Gam, C = mats
    M = Phi + Gam @ K @ C
    X = np.asarray(tap_starts(ss, TAU, dataclasses.replace(w, phases=PHASES_CERTIFY)))
    n0 = np.linalg.norm(X, axis=1)
    peak = 0.0
    for _ in range(periods):
        peak = max(peak, float(np.abs(X @ C.T @ K.T).max()))
        X = X @ M.T
        if np.all(np.linalg.norm(X, axis=1) < 1e-12 * n0):
            break
    return float(np.max(np.abs(np.linalg.eigvals(M)))), peak


def test_a_start_far_over_the_limit_ends_feasible(far_start):
    """A stable start 17 x over the limit and K = 0: both answers are stable and within
    the limit over the whole response (NumPy loop), the far one better than the open
    loop, and its info says the start was scaled to the limit first."""
    ss, w, K, mats = far_start
    out = limit.enforce_limit(ss, None, TAU, N, w, np.stack([K, 0 * K]))
    V = float(w.voltage_limit)
    for Kx, _info, (red, fo) in out:
        rho, peak = _whole_response(ss, w, Kx, mats)
        assert rho < 1 and peak <= V * (1 + 1e-9) and fo is None
        assert red.rho == pytest.approx(rho, rel=1e-9)
        assert max(red.peak_voltage) == pytest.approx(peak, rel=1e-6)
    (K_far, info, (red, _)), (K_zero, info0, (red0, _)) = out
    assert 0 < info["start_scaled_by"] < 1 / 10 and "scaled by" in info["polish"]
    assert red.quadratic < red.open_loop and red0.quadratic < red0.open_loop
    assert not np.allclose(K_far, 0) and not np.allclose(K_zero, 0)


def test_the_smooth_peak_bounds_the_largest_held_voltage(far_start):
    """``smooth_peak`` over every (period, phase) pair is at least the largest |u| of a
    NumPy loop over the same periods and phases, and at most (V/t) log(2 n) above it."""
    ss, w, K, mats = far_start
    Phi, Gam, C = mats
    periods, V = 6, float(w.voltage_limit)
    X = np.asarray(tap_starts(ss, TAU, dataclasses.replace(w, phases=PHASES_CERTIFY)))
    M = Phi + Gam @ K @ C
    top, Xk = 0.0, X.copy()
    for _ in range(periods):
        top = max(top, float(np.abs(Xk @ C.T @ K.T).max()))
        Xk = Xk @ M.T
    n_max = 3
    models = limit._models(ss, None, jnp.asarray(TAU), jnp.asarray(N), n_max, w)
    c = gain_scale(ss, jnp.asarray(TAU), w)
    kt = np.zeros((n_max * 2, 2))
    kt[:N * 2] = K / np.asarray(c)[None, :]
    on = [np.ones((periods, X.shape[0]), dtype=bool)]
    active = limit._active_arrays(models, on)
    n = 2 * periods * X.shape[0] * N * 2
    for t in (1e2, 1e4):
        s = float(limit.smooth_peak(jnp.asarray(kt), active, c, jnp.asarray(N), n_max,
                                    periods, t, V))
        assert top * (1 - 1e-12) <= s <= top + V / t * np.log(n) * (1 + 1e-9)


def test_the_problems_gain_is_feasible_and_beats_the_open_loop(far_start):
    """``DesignProblem.gain`` (the experiments' deployed gain of one configuration): from
    K = 0 it ends stable, within the limit over the whole response (the NumPy loop) and
    below the open loop's cost (``check_loop``, whose quadratic is held against NumPy in
    test_loop_checks)."""
    ss, w, _, mats = far_start
    cfg = default_config()
    cfg = dataclasses.replace(cfg, control=dataclasses.replace(cfg.control, tau=TAU, N=N))
    K, info = DesignProblem.from_config(cfg, weights=w).gain(cfg)
    rho, peak = _whole_response(ss, w, K, mats)
    assert rho < 1 and peak <= float(w.voltage_limit) * (1 + 1e-9)
    chk = check_loop(ss, TAU, N, K, w, phases=PHASES_CERTIFY)
    assert chk.quadratic < 0.9 * chk.open_loop and "lbfgs_loss" in info


def test_delayed_starts_give_the_voltages_held_while_the_tap_pushes(far_start):
    """The exact-limit step's held voltages from the delayed starts (superposition:
    ``u_k = K C sum_d M^(k-d) X_d``) equal those of the tap followed piece by piece
    through the loop (``tap_loop.straddle_response``, held against an expm reference in
    test_upper_references) for the phases with a sample inside a 0.5 ms and a 10 ms
    tap - the first period's voltages and the state the tap leaves."""
    ss, w, K, mats = far_start
    Phi, Gam, C = mats
    M = Phi + Gam @ K @ C
    q = ss.C_tip[0] / jnp.sqrt(w.tip_reference)
    for T in (5e-4, 1e-2):
        wt = dataclasses.replace(w, tap_duration=T)
        X = voltage_starts(ss, TAU, N, wt, phases=64)
        th = np.asarray(phase_grid(64, TAU))
        inside = tap_loop.inside_samples(th, T, TAU) >= 1
        pc = tap_loop.tap_pieces(ss, q, open_loop_gramian(ss.omega, ss.zeta, q),
                                 float(w.r0), T)
        x0, _, peak, samples = tap_loop.straddle_response(pc, TAU, N, K, th[inside],
                                                          effort_scale=0.0)
        n_in = tap_loop.inside_samples(th[inside], T, TAU)
        Xi = X[inside]
        # by superposition: the voltages of every period whose sample reads the tap,
        # then the state at the first sample after it
        xs, top = Xi[:, 0], np.zeros_like(peak)
        for k in range(Xi.shape[1] - 1):
            live = (n_in > k)[:, None]
            u = np.abs(xs @ C.T @ K.T).reshape(-1, N, 2).max(axis=1)
            top = np.where(live, np.maximum(top, u), top)
            xs = np.where(live, xs @ M.T + Xi[:, k + 1], xs)
        np.testing.assert_allclose(top, peak, rtol=1e-9)
        np.testing.assert_allclose(xs, x0, rtol=1e-9, atol=1e-12 * np.abs(x0).max())
        assert peak.max() > 0
