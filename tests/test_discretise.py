"""ZOH, the lifted Gamma_N, the controllability index and observability checks."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import scipy.signal

from jbeam.control.discretise import (
    check_observable,
    controllability_index,
    lifted_input_matrix,
    sampled_systems,
    zoh,
)
from jbeam.errors import SamplingError
from jbeam.model.statespace import build_state_space


@pytest.fixture(scope="module")
def ss():
    from jbeam.config import paper_config

    return build_state_space(paper_config())


@pytest.mark.parametrize("h", [0.004, 0.0004, 0.05])
def test_zoh_against_scipy_cont2discrete(ss, h):
    """Reference: scipy.signal.cont2discrete(..., method='zoh')."""
    A, B = np.asarray(ss.A), np.asarray(ss.B)
    Ad, Bd, *_ = scipy.signal.cont2discrete((A, B, np.asarray(ss.C), np.asarray(ss.D)), h,
                                            method="zoh")
    Phi, Gamma = zoh(ss.A, ss.B, h)
    np.testing.assert_allclose(Phi, Ad, rtol=1e-9, atol=1e-12 * np.abs(Ad).max())
    np.testing.assert_allclose(Gamma, Bd, rtol=1e-8, atol=1e-12 * np.abs(Bd).max())
    assert Phi.dtype == jnp.float64


def test_gamma_N_equals_stepping_the_delta_system(ss):
    """Reference: stepping x <- Phi x + Gamma u_l N times, u_l held per sub-interval."""
    N = 7
    sy = sampled_systems(ss.A, ss.B, 0.004, N)
    rng = np.random.default_rng(0)
    x0 = rng.normal(size=6)
    u = rng.normal(size=(N, 2))
    x = x0.copy()
    for l in range(N):
        x = np.asarray(sy.Phi) @ x + np.asarray(sy.Gamma) @ u[l]
    lifted = np.asarray(sy.Phi_tau) @ x0 + np.asarray(sy.Gamma_N) @ u.reshape(-1)
    np.testing.assert_allclose(lifted, x, rtol=1e-9, atol=1e-12 * np.abs(x).max())
    assert sy.Gamma_N.shape == (6, 2 * N) and sy.N == N


def test_controllability_index_against_explicit_rank(ss):
    """Reference: numpy matrix_rank of the Krylov matrix in omega-scaled modal states
    (x~ = (omega g, gdot)), an independent equilibration."""
    sy = sampled_systems(ss.A, ss.B, 0.004, 10)
    w = np.asarray(ss.omega)
    S = np.concatenate([w, np.ones(3)])
    Phi = S[:, None] * np.asarray(sy.Phi) / S[None, :]
    Gam = S[:, None] * np.asarray(sy.Gamma)
    expect = next(k for k in range(1, 7) if np.linalg.matrix_rank(np.concatenate(
        [np.linalg.matrix_power(Phi, j) @ Gam for j in range(k)], axis=1)) == 6)
    assert controllability_index(np.asarray(sy.Phi), np.asarray(sy.Gamma)) == expect == 3
    # one actuator: nu = n
    assert controllability_index(np.asarray(sy.Phi), np.asarray(sy.Gamma)[:, :1]) == 6


def test_uncontrollable_pair_raises(ss):
    """Zeroing mode 3's rows of Gamma (hand-made unreachable mode) makes
    controllability_index raise "not controllable"."""
    sy = sampled_systems(ss.A, ss.B, 0.004, 10)
    Gam = np.asarray(sy.Gamma).copy()
    Gam[[2, 5]] = 0.0                    # mode 3 unreachable
    with pytest.raises(SamplingError, match="not controllable"):
        controllability_index(np.asarray(sy.Phi), Gam)


def test_unobservable_tau_names_the_mode(ss):
    """omega_d,2 tau = pi: mode 2's sampled pole is a repeated real -e^{-sigma tau}, and
    velocity sensors cannot see both of its states."""
    lam = np.linalg.eigvals(np.asarray(ss.A))
    wd2 = np.sort(np.abs(lam.imag))[2]   # second damped frequency (each appears twice)
    tau = np.pi / wd2
    Phi_tau, _ = zoh(ss.A, ss.B, tau)
    with pytest.raises(SamplingError, match=r"lost mode 2 .*omega\*tau/pi = 1\.0"):
        check_observable(np.asarray(Phi_tau), np.asarray(ss.C), np.asarray(ss.omega), tau)
    Phi_ok, _ = zoh(ss.A, ss.B, 0.004)
    check_observable(np.asarray(Phi_ok), np.asarray(ss.C), np.asarray(ss.omega), 0.004)


def test_zoh_is_differentiable_in_tau(ss):
    """Reference: central finite difference in tau; d Phi / d tau = A Phi."""
    f = lambda t: zoh(ss.A, ss.B, t)[0]
    d = jax.jacfwd(f)(0.004)
    np.testing.assert_allclose(d, np.asarray(ss.A) @ np.asarray(f(0.004)), rtol=1e-8,
                               atol=1e-8 * np.abs(d).max())


def test_lifted_input_matrix_order():
    """Reference: [Phi^2 Gamma, Phi Gamma, Gamma] of a diagonal Phi, worked out by hand
    (the block order of Gamma_N: sub-interval 1 first)."""
    Phi = jnp.array([[0.5, 0.0], [0.0, 2.0]])
    Gamma = jnp.array([[1.0], [1.0]])
    G3 = lifted_input_matrix(Phi, Gamma, 3)
    np.testing.assert_allclose(G3, [[0.25, 0.5, 1.0], [4.0, 2.0, 1.0]])



def test_the_host_call_of_the_modal_sampling_is_its_traced_body():
    """modal_sampled_systems called from the host (one compiled call) gives the traced
    body's matrices, at a Python N and at a traced N padded to n_max."""
    from jbeam.config import default_config
    from jbeam.control.discretise import _modal_sampled_systems, modal_sampled_systems

    ss = build_state_space(default_config())
    r = ss.omega.shape[0]
    for kw in ({}, {"n_max": 6}):
        host = modal_sampled_systems(ss.omega, ss.zeta, ss.B[r:], 0.004, 4, **kw)
        body = jax.jit(lambda t, n, kw=kw: _modal_sampled_systems(
            ss.omega, ss.zeta, ss.B[r:], t, n if kw else 4, **kw))(0.004, 4)
        for a, b in zip(jax.tree_util.tree_leaves(host), jax.tree_util.tree_leaves(body),
                        strict=True):
            np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-13, atol=0)
