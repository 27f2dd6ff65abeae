"""Injection gain G, the POF gain K (LMI and surrogate) and the design orchestration."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jbeam.control.discretise import sampled_systems
from jbeam.control.injection import (
    free_vectors_from_gain,
    full_pole_set,
    injection_poles,
    parametric_injection_gain,
    robust_injection_gain,
    spectral_radius,
    validate_poles,
)
from jbeam.control.pof import pof_gain_lmi, pof_gain_surrogate
from jbeam.control.pof_design import design_pof
from jbeam.errors import DesignInfeasibleError, PoleError, SamplingError
from jbeam.model.paper import printed_plant_state_space
from jbeam.model.statespace import build_state_space

TAU, N = 0.004, 10
ZETA = np.array([0.2, 0.3, 0.4])          # above every open-loop damping: all poles move


@pytest.fixture(scope="module")
def plant():
    from jbeam.config import paper_config

    ss = build_state_space(paper_config())
    return ss, sampled_systems(ss.A, ss.B, TAU, N)


def _pole_error(M, poles):
    ev = np.linalg.eigvals(np.asarray(M))
    return max(np.min(np.abs(ev - z)) for z in poles)


def test_poles_keep_frequency_and_never_lose_damping(plant):
    """Reference: z = exp(s tau) with s = -zeta omega + j omega sqrt(1 - zeta^2)."""
    ss, _ = plant
    z = np.asarray(injection_poles(ss.omega, ss.zeta, np.array([0.05, 0.05, 0.05]), TAU))
    w, zeta = np.asarray(ss.omega), np.maximum(0.05, np.asarray(ss.zeta))
    s = -zeta * w + 1j * w * np.sqrt(1 - zeta**2)
    np.testing.assert_allclose(z, np.exp(s * TAU), rtol=1e-12)
    assert np.all(np.abs(z) < 1)


@pytest.mark.parametrize("zeta", [ZETA, np.array([0.05, 0.05, 0.05])])
def test_both_routes_place_the_poles(plant, zeta):
    """Reference: numpy eigvals of Phi_tau + G C against the targets, to 1e-8."""
    ss, sy = plant
    poles = full_pole_set(injection_poles(ss.omega, ss.zeta, zeta, TAU))
    G_r = robust_injection_gain(sy.Phi_tau, ss.C, poles)
    G_p = parametric_injection_gain(sy.Phi_tau, ss.C, ss.omega, ss.zeta, jnp.asarray(zeta),
                                    TAU)
    for G in (G_r, G_p):
        assert _pole_error(np.asarray(sy.Phi_tau) + np.asarray(G) @ np.asarray(ss.C),
                           poles) < 1e-8
    # free vectors taken from the robust gain reproduce it through the parametric route
    F = free_vectors_from_gain(sy.Phi_tau, ss.C, G_r, poles[:3])
    G_back = parametric_injection_gain(sy.Phi_tau, ss.C, ss.omega, ss.zeta, jnp.asarray(ZETA),
                                       TAU, jnp.asarray(F)) if zeta is ZETA else None
    if G_back is not None:
        np.testing.assert_allclose(G_back, G_r, rtol=1e-6, atol=1e-8 * np.abs(G_r).max())


def test_parametric_gain_gradient_against_finite_differences(plant):
    """Reference: central finite differences of G with respect to the damping targets."""
    ss, sy = plant
    # jitted: one compilation for the jacobian's and every difference's evaluations
    f = jax.jit(lambda z: parametric_injection_gain(sy.Phi_tau, ss.C, ss.omega, ss.zeta, z,
                                                    TAU))
    z0 = jnp.asarray(ZETA)
    jac = np.asarray(jax.jacfwd(f)(z0))                  # (n, p, r)
    for k in range(3):
        h = 1e-6
        e = np.zeros(3)
        e[k] = h
        fd = (np.asarray(f(z0 + e)) - np.asarray(f(z0 - e))) / (2 * h)
        np.testing.assert_allclose(jac[..., k], fd, rtol=1e-5, atol=1e-6 * np.abs(fd).max())


@pytest.mark.parametrize("poles, match", [
    (np.array([1.2, 0.5]), r"\|z\| = 1.2 >= 1"),
    (np.array([0.5 + 0.2j, 0.3]), "no complex-conjugate partner"),
    (np.array([0.5, 0.5]), "coincide"),
])
def test_bad_poles(poles, match):
    """validate_poles refuses a pole outside the unit disc, a complex pole without its
    conjugate and coinciding poles, each with the message the table names."""
    with pytest.raises(PoleError, match=match):
        validate_poles(poles)


def test_lmi_satisfies_both_inequalities_and_stabilises(plant):
    """Reference: the LMIs re-checked here by eigenvalues of the block matrices, in the
    solver's scaling, and rho(Phi_tau + Gamma_N K C) < 1 on the paper's beam."""
    from jbeam.control.discretise import equilibrate

    ss, sy = plant
    poles = full_pole_set(injection_poles(ss.omega, ss.zeta, ZETA, TAU))
    G = robust_injection_gain(sy.Phi_tau, ss.C, poles)
    res = pof_gain_lmi(sy.Phi_tau, sy.Gamma_N, G, ss.C)
    assert res.status == "optimal" and res.rho_K < 1
    K = res.K
    s = equilibrate(np.asarray(sy.Phi_tau))[0]
    Kt = K / res.kappa
    rho1 = (res.norm_K / res.kappa) ** 2 * (1 + 1e-6)
    lmi1 = np.block([[-rho1 * np.eye(2), Kt.T], [Kt, -np.eye(20)]])
    R = s[:, None] * (np.asarray(sy.Gamma_N) @ K - G) @ np.asarray(ss.C) / s[None, :]
    rho2 = res.residual_bound**2 * (1 + 1e-6)
    lmi2 = np.block([[-rho2 * np.eye(6), R], [R.T, -np.eye(6)]])
    assert np.max(np.linalg.eigvalsh(lmi1)) < 0
    assert np.max(np.linalg.eigvalsh(lmi2)) < 0
    assert abs(spectral_radius(np.asarray(sy.Phi_tau) + np.asarray(sy.Gamma_N) @ K
                               @ np.asarray(ss.C)) - res.rho_K) < 1e-12
    # the paper's residual measure works too
    res_p = pof_gain_lmi(sy.Phi_tau, sy.Gamma_N, G, ss.C, residual="paper",
                         require_stable=False)
    assert res_p.status == "optimal"


def test_voltage_limited_mode_and_infeasible_bound(plant):
    """Reference: the unconstrained LMI gain. The min-residual LMI at half its norm keeps
    the bound and trades residual for it; a gain bound of 1 with the free gain's
    residual is infeasible and DesignInfeasibleError names gain_bound."""
    ss, sy = plant
    poles = full_pole_set(injection_poles(ss.omega, ss.zeta, ZETA, TAU))
    G = robust_injection_gain(sy.Phi_tau, ss.C, poles)
    free = pof_gain_lmi(sy.Phi_tau, sy.Gamma_N, G, ss.C)
    limited = pof_gain_lmi(sy.Phi_tau, sy.Gamma_N, G, ss.C, mode="min_residual",
                           gain_bound=0.5 * free.norm_K, require_stable=False)
    assert limited.norm_K <= 0.5 * free.norm_K * (1 + 1e-5)
    assert limited.residual_norm > free.residual_norm
    with pytest.raises(DesignInfeasibleError, match="gain_bound"):
        pof_gain_lmi(sy.Phi_tau, sy.Gamma_N, G, ss.C, mode="min_residual", gain_bound=1.0,
                     residual_bound=free.residual_bound)


def test_surrogate_tends_to_least_norm(plant):
    """Reference: numpy pinv(Gamma_N) G, the exact least-norm solution."""
    ss, sy = plant
    poles = full_pole_set(injection_poles(ss.omega, ss.zeta, ZETA, TAU))
    G = robust_injection_gain(sy.Phi_tau, ss.C, poles)
    K_exact = np.linalg.pinv(np.asarray(sy.Gamma_N)) @ G
    errs = [np.linalg.norm(np.asarray(pof_gain_surrogate(sy.Gamma_N, jnp.asarray(G), mu))
                           - K_exact) / np.linalg.norm(K_exact) for mu in (1e-4, 1e-7, 1e-12)]
    assert errs[0] > errs[1] > errs[2] and errs[2] < 1e-6


def test_design_errors(plant):
    """design_pof refuses N below the controllability index (nu = 3), the pathological
    tau = pi / omega_d of mode 1 (numpy eigenvalues of A) and a negative tau."""
    ss, _ = plant
    with pytest.raises(SamplingError, match=r"N=2 is below the controllability index nu=3"):
        design_pof(ss, TAU, 2, ZETA)
    lam = np.linalg.eigvals(np.asarray(ss.A))
    tau_bad = np.pi / np.sort(np.abs(lam.imag))[0]
    with pytest.raises(SamplingError, match="lost mode 1"):
        design_pof(ss, float(tau_bad), N, ZETA)
    with pytest.raises(SamplingError, match="tau"):
        design_pof(ss, -1.0, N, ZETA)


def test_design_on_the_paper_beam(plant):
    """design_pof on the paper's beam at 5 % targets: nu = 3, the LMI solves, K and G
    stabilise with spectral radii within 0.01 of each other, and the kept-poles note is
    about G only (issue 19)."""
    ss, _ = plant
    d = design_pof(ss, TAU, N, [0.05, 0.05, 0.05])
    s = d.summary()
    assert s["nu"] == 3 and s["lmi_status"] == "optimal"
    assert s["rho_K"] < 1 and s["rho_G"] < 1 and abs(s["rho_K"] - s["rho_G"]) < 0.01
    assert any("open-loop poles are kept" in n for n in s["notes"])
    # the note is about G only: K's poles are its own (issue 19)
    kept = next(n for n in s["notes"] if "open-loop poles are kept" in n)
    assert "for the ideal injection G" in kept and "the gain K has poles of its own" in kept


def test_printed_plant_uncoupled_mode_is_designed_around():
    """The paper's printed plant: mode 2 is uncoupled, so G leaves its rows zero and K
    still stabilises; |Phi_tau| at 0.05 s against the paper's printed eq. (121) (first
    three rows, to 2e-3); an unstable uncoupled mode is a SamplingError."""
    ss = printed_plant_state_space()
    d = design_pof(ss, 0.05, N, [0.05, 0.05, 0.05])
    assert list(np.flatnonzero(d.coupled)) == [0, 2]
    assert any("mode 2" in n and "uncoupled" in n for n in d.notes)
    assert np.all(d.G[[1, 4]] == 0) and d.lmi.rho_K < 1
    # eq (121): the printed Phi_tau is this plant sampled at 0.05 s
    from jbeam.model.paper import printed_plant

    printed = np.asarray(printed_plant()["printed"]["Phi_tau_eq121"])
    Phi = np.asarray(d.systems.Phi_tau)
    assert np.max(np.abs(np.abs(Phi) - np.abs(printed))[:3]) < 2e-3
    # an uncoupled *unstable* mode is an error
    import dataclasses

    A = np.asarray(ss.A).copy()
    A[4, 4] = +1.0
    bad = dataclasses.replace(ss, A=jnp.asarray(A), zeta=ss.zeta.at[1].set(-0.001))
    with pytest.raises(SamplingError, match="mode 2 .* unstable and uncoupled"):
        design_pof(bad, 0.05, N, [0.05, 0.05, 0.05])


def test_equilibrate_keeps_scipys_cast_warning_off_the_screen(monkeypatch):
    """`jbeam optimize` on a 12-element beam printed SciPy's "RuntimeWarning: invalid
    value encountered in cast" mid-certification: with permute=False, LAPACK's gebal
    leaves matrix_balance's permutation output unset and SciPy casts it to int. Here
    matrix_balance is made to emit that cast itself (the memory is not reliably garbage);
    equilibrate must keep it off the screen and still return SciPy's balancing."""
    import warnings

    import scipy.linalg as sl

    from jbeam.control import discretise

    real = sl.matrix_balance

    def noisy(A, **kw):
        np.asarray([np.nan]).astype(int)            # the RuntimeWarning SciPy emits
        return real(A, **kw)

    monkeypatch.setattr(discretise.sl, "matrix_balance", noisy)
    A = np.diag([1e-3, 1.0, 1e3]) @ np.arange(1.0, 10.0).reshape(3, 3)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        s, A_s, _, _ = discretise.equilibrate(A)
    _, (scale, _) = real(A, permute=False, separate=True)
    np.testing.assert_allclose(s, 1.0 / scale, rtol=0)
    np.testing.assert_allclose(np.sort_complex(np.linalg.eigvals(A_s)),
                               np.sort_complex(np.linalg.eigvals(A)), rtol=1e-10)
