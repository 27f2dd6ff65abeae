"""Multirate simulation against SciPy and the lifted recursion; metrics; gradients; vmap."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import scipy.linalg
import scipy.signal

from jbeam.control.discretise import sampled_systems
from jbeam.control.injection import parametric_injection_gain
from jbeam.control.pof import pof_gain_surrogate
from jbeam.control.simulate import (
    response_metrics,
    saturation_summary,
    settling_time,
    simulate_injection,
    simulate_injection_held,
    simulate_pof,
    tip_frequency_response,
)
from jbeam.model.statespace import StateSpace

TAU, N, S = 0.004, 10, 2
#: one grid for every simulation here (the simulators compile once per static
#: (N, n_periods, substeps)): 12 periods of 48 ms at 2 substeps per sub-interval
PERIODS = 12


@pytest.fixture(scope="module")
def plant(paper_plant):
    """The session's paper plant and its LMI design at tau = 4 ms, N = 10 (conftest)."""
    ss, d = paper_plant
    assert float(d.tau) == TAU and d.N == N
    return ss, d


def test_open_loop_against_scipy_dlsim(plant):
    """Reference: scipy.signal.cont2discrete + dlsim of the same plant from x(0+) = E r0."""
    ss, _ = plant
    dt = TAU / (N * S)
    sysd = scipy.signal.cont2discrete((np.asarray(ss.A), np.asarray(ss.B), np.asarray(ss.C),
                                       np.asarray(ss.D)), dt, method="zoh")
    n_periods = PERIODS
    T = n_periods * N * S
    _, y_ref, x_ref = scipy.signal.dlsim(sysd, np.zeros((T, 2)), x0=2.0 * np.asarray(ss.E)[:, 0])
    traj = simulate_pof(ss, jnp.zeros((2 * N, 2)), TAU, N=N, n_periods=n_periods, substeps=S,
                        r0=2.0)
    np.testing.assert_allclose(traj.y, y_ref, rtol=0, atol=1e-9 * np.abs(y_ref).max())
    np.testing.assert_allclose(traj.t, np.arange(T) * dt, rtol=1e-12)
    assert traj.y.dtype == jnp.float64


def test_pof_loop_at_sampling_instants_is_the_lifted_recursion(plant):
    """Reference: (Phi_tau + Gamma_N K C)^k x0, the closed loop at t = k tau."""
    ss, d = plant
    traj = simulate_pof(ss, jnp.asarray(d.K), TAU, N=N, n_periods=PERIODS, substeps=S)
    M = np.asarray(d.systems.Phi_tau) + np.asarray(d.systems.Gamma_N) @ d.K @ np.asarray(ss.C)
    x = np.asarray(ss.E)[:, 0]
    xs = traj.x[:: N * S]
    for k in range(PERIODS):
        np.testing.assert_allclose(xs[k], x, rtol=0, atol=1e-8 * np.abs(x).max() + 1e-14)
        x = M @ x
    # the held control is K_l y(k tau)
    y0 = np.asarray(ss.C) @ np.asarray(ss.E)[:, 0]
    np.testing.assert_allclose(traj.u[S], d.K[2:4] @ y0, rtol=1e-10)


def test_injection_case_is_the_G_recursion(plant):
    """Reference: numpy matrix_power (Phi_tau + G C)^4 E, the ideal-injection loop at
    t = 4 tau."""
    ss, d = plant
    traj = simulate_injection(ss, jnp.asarray(d.G), TAU, n_periods=PERIODS)
    M = np.asarray(d.systems.Phi_tau) + d.G @ np.asarray(ss.C)
    np.testing.assert_allclose(traj.x[4], np.linalg.matrix_power(M, 4) @ np.asarray(ss.E)[:, 0],
                               rtol=1e-10, atol=1e-16)


def test_settling_time_known_answers():
    """Reference: e^{-t} crosses 2 % at ln 50; a step that ends at 3 s settles at 3 s."""
    t = jnp.linspace(0, 10, 100001)
    st = settling_time(t, jnp.exp(-t))
    assert abs(float(st[0]) - np.log(50)) < 2e-4
    y = jnp.stack([jnp.where(t < 3.0, 1.0, 0.0), -jnp.exp(-2 * t) * jnp.cos(40 * t)], axis=1)
    st = np.asarray(settling_time(t, y))
    assert abs(st[0] - 3.0) < 2e-4
    assert np.log(50) / 2 - np.pi / 40 < st[1] <= np.log(50) / 2 + 1e-3   # within a half-period


def test_settling_time_of_a_damped_sinusoid_against_the_analytic_crossing():
    """Reference: y = e^{-s t} sin(w t) peaks at t* = atan(w / s) / w (value
    e^{-s t*} sin(w t*)); it leaves the 2 % band for the last time on the half period
    before its envelope e^{-s t} meets the band, at the root of |y| = 0.02 peak there
    (scipy.optimize.brentq on the analytic signal)."""
    import scipy.optimize

    s_, w = 3.0, 2 * np.pi * 7.0
    t_star = np.arctan(w / s_) / w
    peak = np.exp(-s_ * t_star) * np.sin(w * t_star)
    band = 0.02 * peak
    t_env = np.log(1 / band) / s_                       # envelope = band
    k = np.floor(t_env * w / np.pi)                     # the half period holding it
    f = lambda t: np.exp(-s_ * t) * abs(np.sin(w * t)) - band
    lo = k * np.pi / w + 0.5 * np.pi / w                # |sin| = 1 there: above the band
    lo = lo if f(lo) > 0 else lo - np.pi / w
    exact = scipy.optimize.brentq(f, lo, lo + 0.5 * np.pi / w, xtol=1e-12)
    t = jnp.linspace(0.0, 3.0, 300_001)
    st = float(settling_time(t, jnp.exp(-s_ * t) * jnp.sin(w * t))[0])
    assert abs(st - exact) < 2e-5
    assert t_env - np.pi / w < st <= t_env


def test_settling_time_says_not_settled_and_never_zero():
    """A sustained sine, a growing one and a decay that reaches the band only in the last
    5 % of the record are not settled (inf); a zero signal has none (nan); a signal that
    settles is reported at its crossing, not 0."""
    t = jnp.linspace(0.0, 1.0, 10_001)
    y = jnp.stack([jnp.sin(40 * t), jnp.exp(2 * t) * jnp.sin(40 * t),
                   jnp.exp(-np.log(50) / 0.98 * t), jnp.zeros_like(t),
                   jnp.exp(-10 * t)], axis=1)
    st = np.asarray(settling_time(t, y))
    assert np.isinf(st[0]) and np.isinf(st[1]) and np.isinf(st[2])
    assert np.isnan(st[3])
    assert abs(st[4] - np.log(50) / 10) < 2e-4


def test_design_summary_rows_differ_per_case(plant):
    """The summary's open-loop, G and K rows print different tip numbers (the sensor
    peak at t = 0+, C E r0, is the same in every case and is not what is ranked);
    not-settled reads as such, never 0."""
    from jbeam.design.evaluate import closed_loop_results
    from jbeam.io.summary import design_summary

    _, d = plant
    res, _ = closed_loop_results(d, n_periods=120, substeps=S, r0=1e-4)
    assert res["peak_y"]["open"][1] == res["peak_y"]["K"][1]    # why peaks printed alike
    res = {**d.summary(), **res, "certified": False, "impulse_Ns": 1e-4,
           "voltage_limit_V": 200.0, "reasons": ["peak actuator voltage 5159 V on the "
                                                 "3-mode model exceeds the limit 200 V"]}
    lines = design_summary(res)
    rows = {ln.split("  ")[0]: ln for ln in lines
            if ln.startswith(("open loop ", "G (ideal", "K (POF)"))}
    assert len(rows) == 3
    cells = [r[20:].split() for r in rows.values()]              # the numbers of each row
    assert len({tuple(c[:4]) for c in cells}) == 3               # peak tip, t >= 2 tau differ
    for key in ("peak_m", "peak_after_2tau_m", "energy_m2s"):
        assert len({res["tip"][c][key] for c in ("open", "G", "K")}) == 3, key
    assert not any(" 0 s" in r for r in rows.values())
    text = " ".join(" ".join(lines).split())
    assert "tip-energy cut" in text and "try:" in text and "2 % band" in text
    # 48 ms (the grid of the other tests here, compiled once): nothing settles
    short, _ = closed_loop_results(d, n_periods=PERIODS, substeps=S, r0=1e-4)
    assert short["tip"]["open"]["settle_s"] is None
    res["tip"], res["horizon_s"] = short["tip"], short["horizon_s"]
    assert "not settled within 0.048 s" in " ".join(design_summary(res))


def _loss(ss, K):
    traj = simulate_pof(ss, K, TAU, N=N, n_periods=PERIODS, substeps=S)
    return jnp.sum(traj.w_tip**2) * 1e6 + 1e-14 * jnp.sum(traj.u**2)


def test_grad_of_simulation_loss_wrt_K(plant):
    """Reference: central finite differences along random directions in K."""
    ss, d = plant
    K0 = jnp.asarray(d.K)
    vg = jax.jit(jax.value_and_grad(lambda K: _loss(ss, K)))   # one compilation for all
    g = vg(K0)[1]
    rng = np.random.default_rng(1)
    for _ in range(3):
        v = rng.normal(size=K0.shape) * np.abs(d.K).max() * 1e-3
        h = 1e-3
        fd = (vg(K0 + h * v)[0] - vg(K0 - h * v)[0]) / (2 * h)
        assert abs(float(jnp.sum(g * v)) - float(fd)) < 1e-6 * abs(float(fd)) + 1e-12


def test_grad_wrt_damping_target_through_G_and_surrogate(plant):
    """Reference: central finite difference; the path is zeta -> G -> K_mu -> simulation."""
    ss, _ = plant
    sy = sampled_systems(ss.A, ss.B, TAU, N)

    def loss(zeta):
        G = parametric_injection_gain(sy.Phi_tau, ss.C, ss.omega, ss.zeta, zeta, TAU)
        return _loss(ss, pof_gain_surrogate(sy.Gamma_N, G))

    z0 = jnp.array([0.1, 0.2, 0.4])
    vg = jax.jit(jax.value_and_grad(loss))          # one compilation for all
    g = np.asarray(vg(z0)[1])
    for k in range(3):
        e = np.zeros(3)
        e[k] = 1e-5
        fd = (float(vg(z0 + e)[0]) - float(vg(z0 - e)[0])) / 2e-5
        assert abs(g[k] - fd) < 1e-4 * abs(fd) + 1e-10, (k, g[k], fd)


def test_vmap_equals_loop(plant):
    """jax.vmap of simulate_pof + response_metrics over three gains equals a Python loop of
    the same function, to 1e-12."""
    ss, d = plant
    Ks = jnp.stack([jnp.asarray(d.K) * a for a in (0.0, 0.5, 1.0)])
    f = lambda K: response_metrics(simulate_pof(ss, K, TAU, N=N, n_periods=PERIODS, substeps=S))
    batched = jax.vmap(f)(Ks)
    for i in range(3):
        single = f(Ks[i])
        for key in single:
            np.testing.assert_allclose(batched[key][i], single[key], rtol=1e-12, atol=0)


def test_saturation_clips_and_counts(plant):
    """Reference: an explicit NumPy loop of the clipped law u_l = clip(K_l y(k tau), +-L)
    stepped with scipy's ZOH of the plant; a limit above the peak demand is the linear loop."""
    ss, d = plant
    r0, lim, n_periods, s = 1e-4, 200.0, PERIODS, S
    traj = simulate_pof(ss, jnp.asarray(d.K), TAU, N=N, n_periods=n_periods, substeps=s,
                        r0=r0, saturate=lim)
    dt = TAU / (N * s)
    xs, us = _numpy_loop(ss, d.K, r0, lim, n_periods, s)
    np.testing.assert_allclose(traj.u, us, rtol=1e-9, atol=1e-9 * lim)
    np.testing.assert_allclose(traj.x, xs, rtol=0, atol=1e-8 * np.abs(xs).max())
    assert np.abs(us).max() == lim                 # this case does saturate
    m = response_metrics(traj, voltage_limit=lim)
    np.testing.assert_allclose(m["saturated_s"], (np.abs(us) >= lim).sum(0) * dt, rtol=1e-12)
    lin = simulate_pof(ss, jnp.asarray(d.K), TAU, N=N, n_periods=n_periods, substeps=s, r0=r0)
    big = simulate_pof(ss, jnp.asarray(d.K), TAU, N=N, n_periods=n_periods, substeps=s, r0=r0,
                       saturate=2 * float(jnp.abs(lin.u).max()))
    np.testing.assert_allclose(big.x, lin.x, rtol=0, atol=0)
    assert float(response_metrics(big, voltage_limit=1e30)["saturated_s"].max()) == 0.0


def _numpy_loop(ss, K, r0, lim, n_periods, s):
    """The POF loop u_l = clip(K_l y(k tau), +-lim) (lim=None: linear) stepped in NumPy
    with scipy's ZOH of the plant on the Delta / s grid: the states and held inputs at
    the start of every step."""
    dt = TAU / (N * s)
    Phi, Gam, *_ = scipy.signal.cont2discrete((np.asarray(ss.A), np.asarray(ss.B),
                                              np.asarray(ss.C), np.asarray(ss.D)), dt)
    x, C, K_l = r0 * np.asarray(ss.E)[:, 0], np.asarray(ss.C), np.asarray(K).reshape(N, 2, 2)
    xs, us = [], []
    for _ in range(n_periods):
        y = C @ x
        for l in range(N):
            u = K_l[l] @ y if lim is None else np.clip(K_l[l] @ y, -lim, lim)
            for _ in range(s):
                xs.append(x)
                us.append(u)
                x = Phi @ x + Gam @ u
    return np.array(xs), np.array(us)


def test_saturation_summary_keys_and_consistency(plant):
    """Reference: the NumPy loop, linear and clipped: the summary's tip energies, peak
    demand, time at the limit and time over it are those of the stepped loops."""
    ss, d = plant
    r0, lim, n_periods, s = 1e-4, 200.0, PERIODS, S
    summ, sat, lin = saturation_summary(ss, jnp.asarray(d.K), TAU, N=N, n_periods=n_periods,
                                        voltage_limit=lim, substeps=s, r0=r0)
    dt, c_tip = TAU / (N * s), np.asarray(ss.C_tip)[0]
    xl, ul = _numpy_loop(ss, d.K, r0, None, n_periods, s)
    xc, uc = _numpy_loop(ss, d.K, r0, lim, n_periods, s)
    assert float(jnp.abs(sat.u).max()) <= lim
    for case, x in (("linear", xl), ("saturated", xc)):
        energy = np.sum((x @ c_tip) ** 2) * dt
        assert summ[case]["tip_energy"] == pytest.approx(energy, rel=1e-8), case
        assert summ[case]["peak_tip"] == pytest.approx(np.abs(x @ c_tip).max(), rel=1e-8)
    assert summ["saturated"]["tip_energy"] != pytest.approx(summ["linear"]["tip_energy"])
    assert summ["peak_u_demand"] == pytest.approx(np.abs(ul).max(0).tolist(), rel=1e-8)
    assert max(summ["peak_u_demand"]) > lim                    # the clip is active
    np.testing.assert_allclose(summ["saturated_s"], (np.abs(uc) >= lim * (1 - 1e-9)).sum(0)
                               * dt, rtol=1e-12)
    np.testing.assert_allclose(summ["demand_over_limit_s"], (np.abs(ul) >= lim).sum(0) * dt,
                               rtol=1e-12)
    assert all(0 < v <= summ["horizon_s"] for v in summ["saturated_s"])
    assert summ["horizon_s"] == pytest.approx(n_periods * TAU, rel=1e-12)


def test_held_injection_matches_the_G_recursion_at_tau(plant):
    """Reference: (Phi_tau + G C)^k x0 (simulate_injection) at t = k tau; in between the
    free plant plus a held generalised force, checked against one scipy expm step."""
    ss, d = plant
    n_periods, s = PERIODS, S
    held = simulate_injection_held(ss, jnp.asarray(d.G), TAU, N=N, n_periods=n_periods,
                                   substeps=s)
    ref = simulate_injection(ss, jnp.asarray(d.G), TAU, n_periods=n_periods)
    xs = np.asarray(held.x[:: N * s])
    np.testing.assert_allclose(xs, ref.x, rtol=0, atol=1e-9 * np.abs(ref.x).max())
    A = np.asarray(ss.A)
    n = A.shape[0]
    dt = TAU / (N * s)
    aug = np.zeros((2 * n, 2 * n))
    aug[:n, :n], aug[:n, n:] = A * TAU, np.eye(n) * TAU
    Psi_tau = scipy.linalg.expm(aug)[:n, n:]
    v = np.linalg.solve(Psi_tau, d.G @ np.asarray(ss.C) @ xs[1])
    aug[:n, :n], aug[:n, n:] = A * dt, np.eye(n) * dt
    E = scipy.linalg.expm(aug)
    x_next = E[:n, :n] @ xs[1] + E[:n, n:] @ v
    np.testing.assert_allclose(held.x[N * s + 1], x_next, rtol=0,
                               atol=1e-9 * np.abs(x_next).max())
    assert float(jnp.abs(held.u).max()) == 0.0


def _two_mode_plant():
    rng = np.random.default_rng(3)
    omega, zeta = np.array([2 * np.pi * 60, 2 * np.pi * 400]), np.array([0.02, 0.05])
    A = np.block([[np.zeros((2, 2)), np.eye(2)],
                  [-np.diag(omega**2), -np.diag(2 * zeta * omega)]])
    ss = StateSpace(A=jnp.asarray(A), B=jnp.asarray(np.vstack([np.zeros((2, 2)),
                                                               rng.normal(size=(2, 2))])),
                    C=jnp.asarray(np.hstack([rng.normal(size=(2, 2)), np.zeros((2, 2))])),
                    D=jnp.zeros((2, 2)), E=jnp.asarray([[0.0], [0.0], [1.0], [-0.5]]),
                    C_tip=jnp.asarray([[1.0, 0.3, 0.0, 0.0]]), omega=jnp.asarray(omega),
                    zeta=jnp.asarray(zeta))
    return ss, rng.normal(size=(2 * N, 2)) * 1e3


def test_tip_frequency_response_open_loop_is_the_sampled_plant():
    """Reference: the resolvent C_tip (z I - Phi)^-1 Gamma of scipy's
    cont2discrete((A, E, C_tip), Delta, 'zoh'), z = e^{j w Delta}. (Not dfreqresp: it goes
    through a transfer function whose badly conditioned numerator alone is 2e-7 off at
    1100 Hz, 1e-8 elsewhere.)"""
    ss, _ = _two_mode_plant()
    f = np.array([5.0, 60.0, 133.0, 400.0, 1100.0])
    H = tip_frequency_response(ss, np.zeros((2 * N, 2)), TAU, N, f)
    delta = TAU / N
    Phi, Gam, Ct, *_ = scipy.signal.cont2discrete((np.asarray(ss.A), np.asarray(ss.E),
                                                  np.asarray(ss.C_tip), np.zeros((1, 1))),
                                                 delta)
    z = np.exp(2j * np.pi * f * delta)
    ref = np.array([(Ct @ np.linalg.solve(zk * np.eye(4) - Phi, Gam))[0, 0] for zk in z])
    np.testing.assert_allclose(H, ref, rtol=1e-10)
    with pytest.raises(ValueError, match="Nyquist"):
        tip_frequency_response(ss, np.zeros((2 * N, 2)), TAU, N, [1300.0])


def test_tip_frequency_response_closed_loop_against_time_domain_lock_in():
    """Reference: the N-periodic Delta-rate loop stepped in NumPy under a held complex
    force e^{j w t}; in steady state the mean of w_tip e^{-j w t} over one tau period is
    the fundamental harmonic."""
    ss, K = _two_mode_plant()
    delta = TAU / N
    Ab = np.asarray(ss.A)
    Bf = np.hstack([np.asarray(ss.B), np.asarray(ss.E)])
    Phi, Gam, *_ = scipy.signal.cont2discrete((Ab, Bf, np.eye(4), np.zeros((4, 3))), delta)
    C, c_tip, K_l = np.asarray(ss.C), np.asarray(ss.C_tip)[0], K.reshape(N, 2, 2)
    sy = sampled_systems(ss.A, ss.B, TAU, N)
    M = np.asarray(sy.Phi_tau) + np.asarray(sy.Gamma_N) @ K @ C
    rho = max(abs(np.linalg.eigvals(M)))
    assert 0.5 < rho < 0.99                              # a stable loop
    for f in (30.0, 75.0, 400.0):
        w = 2 * np.pi * f
        x = np.zeros(4, complex)
        n_per = int(np.ceil(np.log(1e-13) / np.log(rho))) + 1
        for _ in range(n_per):
            y = C @ x
            acc = 0
            for l in range(N):
                j = _ * N + l
                acc += (c_tip @ x) * np.exp(-1j * w * j * delta) / N
                x = Phi @ x + Gam @ np.concatenate([K_l[l] @ y, [np.exp(1j * w * j * delta)]])
        H = tip_frequency_response(ss, K, TAU, N, [f])[0]
        assert abs(H - acc) < 1e-8 * abs(acc), (f, H, acc)
    H_open, H_K = (tip_frequency_response(ss, k, TAU, N, [60.0])[0] for k in (0 * K, K))
    assert abs(H_K - H_open) > 0.1 * abs(H_open)        # K changes the response
