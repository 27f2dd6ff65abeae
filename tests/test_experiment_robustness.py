"""Smoke tests of experiments/robustness.py's own pieces, against NumPy/SciPy written here.

The experiment itself (certification of four designs, minutes) is not run here; its
helpers are: the perturbed beam, the arrival states, the per-phase peak voltage (against
a brute-force ZOH simulation with ``scipy.linalg.expm``) and the phase-averaged tip
energy (against a midpoint average over arrival phases of exact Van Loan integrals).
"""

from __future__ import annotations

import importlib.util
import sys
from pathlib import Path

import jax

jax.config.update("jax_enable_x64", True)

import numpy as np  # noqa: E402
import pytest  # noqa: E402
import scipy.linalg as sl  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def rob():
    spec = importlib.util.spec_from_file_location("robustness_experiment",
                                                  ROOT / "experiments" / "robustness.py")
    mod = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = mod
    spec.loader.exec_module(mod)
    return mod


@pytest.fixture(scope="module")
def setup(rob):
    """Design (a)'s configuration, its 3-mode model and a small stabilising gain."""
    from jbeam.config import default_config
    from jbeam.design.objective import LossWeights

    cfg = rob.design_config(default_config(), (1, 2), (3, 6), rob.TAU_DEFAULT_ANSWER, 10,
                            "optimal")
    ss, _ = rob.models(cfg)
    A, B, C = (np.asarray(a) for a in (ss.A, ss.B, ss.C))
    N, m, p = 10, B.shape[1], C.shape[0]
    tau = float(cfg.control.tau)
    x_d = np.asarray(ss.E)[:, 0] * float(cfg.disturbance_impulse)
    # charge amplifiers read strain: nothing at the impulse itself, so scale K on the
    # signal half a period later (a unit of K puts roughly the limit on an actuator)
    c = 200.0 / np.abs(C @ sl.expm(A * tau / 2) @ x_d).max()
    K = 0.3 * c * np.random.default_rng(0).standard_normal((N * m, p))
    # an impulse tap landing at any time; J_ref an arbitrary fixed scale (not the code's)
    weights = LossWeights(r0=float(cfg.disturbance_impulse), voltage_limit=200.0,
                          tip_reference=5e-12, timing="any", tap_duration=0.0)
    return {"cfg": cfg, "ss": ss, "A": A, "B": B, "C": C, "K": K, "tau": tau, "N": N,
            "x_d": x_d, "weights": weights}


def _zoh(A, B, h):
    n, m = B.shape
    F = sl.expm(np.block([[A, B], [np.zeros((m, n + m))]]) * h)
    return F[:n, :n], F[:n, n:]


def _loop(s):
    A, B, C, K, N, tau = s["A"], s["B"], s["C"], s["K"], s["N"], s["tau"]
    m, p = B.shape[1], C.shape[0]
    Phi, Gam = _zoh(A, B, tau / N)
    return Phi, Gam, K.reshape(N, m, p)


def test_perturbed_scales_only_what_it_names(rob, setup):
    """perturbed() scales the face moduli (E and G), the face thickness and beta by the
    given factors and leaves density, alpha, the core and the patches alone - against
    the unperturbed configuration's values; a negative factor is refused."""
    cfg = setup["cfg"]
    pc = rob.perturbed(cfg, face_modulus=1.1, face_thickness=0.95, beta=2.0)
    for side in ("bottom_face", "top_face"):
        a, b = getattr(cfg.beam, side), getattr(pc.beam, side)
        assert float(b.material.youngs_modulus) == pytest.approx(
            1.1 * float(a.material.youngs_modulus), rel=1e-15)
        assert float(b.material.shear_modulus) == pytest.approx(
            1.1 * float(a.material.shear_modulus), rel=1e-15)
        assert float(b.material.density) == float(a.material.density)
        assert float(b.thickness) == pytest.approx(0.95 * float(a.thickness), rel=1e-15)
    assert float(pc.rayleigh_beta) == pytest.approx(2 * float(cfg.rayleigh_beta))
    assert float(pc.rayleigh_alpha) == float(cfg.rayleigh_alpha)
    assert float(pc.beam.core_thickness) == float(cfg.beam.core_thickness)
    np.testing.assert_array_equal(pc.patches.actuator_centres, cfg.patches.actuator_centres)
    with pytest.raises(ValueError, match="face_modulus=-1"):
        rob.perturbed(cfg, face_modulus=-1.0)


def test_arrival_states_are_the_open_loop_flow(rob, setup):
    """``e^{A theta} x_d`` against scipy.linalg.expm."""
    thetas = setup["tau"] * np.array([0.0, 1e-4, 0.3, 0.999])
    got = rob.arrival_states_at(setup["ss"], setup["x_d"], thetas)
    want = np.stack([sl.expm(setup["A"] * t) @ setup["x_d"] for t in thetas])
    np.testing.assert_allclose(got, want, rtol=1e-9, atol=1e-12 * np.abs(want).max())


def test_phase_curve_against_a_zoh_simulation(rob, setup):
    """Peak |u| over the whole response per arrival phase, against held voltages of a
    ZOH simulation (``expm`` of the augmented matrix per sub-interval) run 400 periods."""
    s = setup
    Phi, Gam, Kl = _loop(s)
    rho = max(abs(np.linalg.eigvals(
        sl.expm(s["A"] * s["tau"]) + sum(np.linalg.matrix_power(Phi, s["N"] - 1 - l)
                                         @ Gam @ Kl[l] @ s["C"] for l in range(s["N"])))))
    assert rho < 0.999
    thetas = s["tau"] * np.array([0.0, 0.25, 0.5, 0.9])
    got = rob.phase_curve(s["ss"], s["tau"], s["N"], s["K"],
                          float(s["cfg"].disturbance_impulse), 0.0, thetas)
    X = np.stack([sl.expm(s["A"] * t) @ s["x_d"] for t in thetas])
    want = np.zeros(len(thetas))
    for _ in range(400):
        Y = X @ s["C"].T
        for l in range(s["N"]):
            U = Y @ Kl[l].T
            want = np.maximum(want, np.abs(U).max(axis=1))
            X = X @ Phi.T + U @ Gam.T
    np.testing.assert_allclose(got, want, rtol=1e-8)
    assert np.all(np.asarray(got) > 0)


def test_tip_energy_left_against_a_phase_average(rob, setup):
    """The phase-averaged tip energy over the open loop's, against a 256-point midpoint
    average over arrival phases of the exact tip energy (Van Loan integrals of the
    held-input system per sub-interval, 600 periods), the open loop by SciPy's
    continuous Lyapunov solver. Impulse tap, so x_d = E r0 is independent of the code."""
    s = setup
    w = s["weights"]
    got = rob.loop_numbers(s["ss"], s["tau"], s["N"], s["K"], w, phases=8)
    A, B, C = s["A"], s["B"], s["C"]
    n, m = B.shape
    q = np.asarray(s["ss"].C_tip)[0]
    Phi, Gam, Kl = _loop(s)

    def energy(h):
        """Q with int_0^h (q x(t))^2 dt = z^T Q z, z = [x; u], u held (Van Loan)."""
        Az = np.block([[A, B], [np.zeros((m, n + m))]])
        qz = np.concatenate([q, np.zeros(m)])
        k = n + m
        F = sl.expm(np.block([[-Az.T, np.outer(qz, qz)], [np.zeros((k, k)), Az]]) * h)
        return F[k:, k:].T @ F[:k, k:]

    Q_d = energy(s["tau"] / s["N"])
    W_o = sl.solve_continuous_lyapunov(A.T, -np.outer(q, q))
    open_tip = s["x_d"] @ W_o @ s["x_d"]
    t = s["tau"] * (np.arange(256) + 0.5) / 256
    X = np.stack([sl.expm(A * ti) @ s["x_d"] for ti in t])            # (256, n)
    J = np.array([s["x_d"] @ energy(ti)[:n, :n] @ s["x_d"] for ti in t])   # before the sample
    for _ in range(600):
        Y = X @ C.T
        for l in range(s["N"]):
            Z = np.concatenate([X, Y @ Kl[l].T], axis=1)
            J += np.einsum("si,ij,sj->s", Z, Q_d, Z)
            X = X @ Phi.T + Z[:, n:] @ Gam.T
    assert np.abs(X).max() < 1e-8 * np.abs(s["x_d"]).max()          # the response is over
    np.testing.assert_allclose(got["tip_rel"], np.mean(J) / open_tip, rtol=2e-4)
    assert got["open_loop"] == pytest.approx(open_tip / float(w.tip_reference), rel=1e-8)
