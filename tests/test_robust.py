"""The beam as built (issue 15 item 4, SPEC §16): the [robust] section, the family's
members, the family cost and its gradient, and certification over every member.

References, none of them the code under test: the members' models built independently
through the TOML route (``config_from_dict`` with the perturbed values written out);
per-member losses from :func:`jbeam.design.objective.gain_loss` combined in NumPy;
central finite differences for the gradients; and a NumPy/SciPy (``expm``) simulation
of the held voltages of one member's loop for the certificate's voltage.
"""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import scipy.linalg as sl

from jbeam.config import ROBUST_SPREADS, Robust, config_from_dict, load_config, show_config
from jbeam.design.objective import (
    calibrated_weights,
    default_space,
    gain_loss,
    pad_gain,
    params_from_config,
)
from jbeam.design.robust import (
    family_design_loss,
    family_gain_loss,
    family_offsets,
    family_state_space,
    model_family,
)
from jbeam.errors import ConfigError
from jbeam.model.statespace import build_state_space

E_FACE, RHO_P, D15, BETA, T_FACE = 193.06e9, 7900.0, 741e-12, 1e-4, 1e-3


# --- [robust]: keys, validation, members --------------------------------------------


def test_robust_is_off_by_default_and_parses():
    """[robust] is off for an empty config; given spreads, members, seed and aggregate
    parse to those values, the nonzero spreads the active ones."""
    assert not config_from_dict({}).robust.enabled
    cfg = config_from_dict({"robust": {"face_modulus": 0.1, "beta": 0.5, "members": 8,
                                       "seed": 3, "aggregate": "worst"}})
    r = cfg.robust
    assert r.enabled and r.active == ("face_modulus", "beta")
    assert (r.members, r.seed, r.aggregate) == (8, 3, "worst")


@pytest.mark.parametrize("data, match", [
    ({"face_modulus": 1.0}, r"^\[robust\]\.face_modulus=1\.0: must be in \[0, 1\)$"),
    ({"d15": -0.1}, r"^\[robust\]\.d15=-0\.1: must be in \[0, 1\)$"),
    ({"beta": 1.5}, r"^\[robust\]\.beta=1\.5: must be in \[0, 1\]$"),
    ({"face_modulus": 0.1, "members": 2}, r"^\[robust\]\.members=2: must be an integer "
     r"in \[3, 1024\]$"),
    ({"face_modulus": 0.1, "members": 8.0}, r"members=8\.0: must be an integer"),
    ({"face_modulus": 0.1, "seed": -1}, r"seed=-1: must be an integer"),
    ({"face_modulus": 0.1, "aggregate": "max"}, r"aggregate='max': must be one of "
     r"'mean' \| 'worst'"),
    ({"face_modulus": "10%"}, r"face_modulus='10%': must be a number"),
    ({"members": 8}, r"^\[robust\]\.members=8 has no effect: every \[robust\] spread is 0"),
    ({"modulus": 0.1}, r"unknown key \[robust\]\.modulus; allowed in \[robust\]: "
     r"face_modulus"),
])
def test_bad_robust_values_are_one_line_errors(data, match):
    """Each bad [robust] value is a ConfigError whose whole message is the table's line
    (key, value and the allowed range or choices)."""
    with pytest.raises(ConfigError, match=match):
        config_from_dict({"robust": data})


def test_robust_settings_round_trip_through_show_config(tmp_path):
    """show_config -> load_config gives back the same [robust] settings; the defaults'
    file leaves the family off."""
    cfg = config_from_dict({"robust": {"d15": 0.05, "members": 5, "aggregate": "worst"}})
    f = tmp_path / "c.toml"
    f.write_text(show_config(cfg))
    assert load_config(f).robust == cfg.robust
    f.write_text(show_config(config_from_dict({})))      # defaults shown, family off
    assert not load_config(f).robust.enabled


def test_members_are_nominal_plus_an_end_to_end_latin_hypercube():
    """Reference: the definition - row 0 zeros; every column of the other rows is a
    permutation of linspace(-1, 1, M - 1) (so both ends of every spread are members);
    fixed by the seed."""
    for M, k in ((3, 1), (16, 8), (9, 3)):
        Z = family_offsets(M, k, seed=7)
        assert Z.shape == (M, k) and np.all(Z[0] == 0)
        for j in range(k):
            np.testing.assert_allclose(np.sort(Z[1:, j]), np.linspace(-1, 1, M - 1),
                                       atol=1e-15)
        np.testing.assert_array_equal(Z, family_offsets(M, k, seed=7))
    assert not np.array_equal(family_offsets(16, 4, seed=0), family_offsets(16, 4, seed=1))
    fam = model_family(Robust(face_modulus=0.1, members=3))
    assert [fam.describe(i) for i in range(3)] == [
        "member 0 (nominal)", "member 1 (face_modulus -10 %)", "member 2 (face_modulus +10 %)"]
    assert model_family(Robust()) is None
    with pytest.raises(ConfigError, match="members=2: must be an integer >= 3"):
        family_offsets(2, 1)


# --- the family's models and cost ----------------------------------------------------


@pytest.fixture(scope="module")
def family4():
    """The default configuration with four spreads, 5 members, and its stacked models."""
    cfg = config_from_dict({"robust": {"face_modulus": 0.1, "piezo_density": 0.05,
                                       "d15": 0.1, "beta": 0.5, "face_thickness": 0.05,
                                       "members": 5, "seed": 2}})
    fam = model_family(cfg.robust)
    return cfg, fam, family_state_space(cfg, fam)


def _independent_member(fam, i):
    """Member i built through the TOML route, the perturbed values written out."""
    f = dict(zip(ROBUST_SPREADS, fam.factors()[i]))
    return config_from_dict({
        "faces": {"youngs_modulus": E_FACE * f["face_modulus"],
                  "thickness": T_FACE * f["face_thickness"]},
        "piezo": {"density": RHO_P * f["piezo_density"], "d15": D15 * f["d15"]},
        "damping": {"beta": BETA * f["beta"]}})


def test_member_models_match_independently_built_configs(family4):
    """Reference: each member's state space built from its own TOML-route config (the
    perturbed values written out, _independent_member) to 1e-8; the members' first
    frequencies spread by > 5 %, so the comparison is not of copies of the nominal."""
    cfg, fam, ss = family4
    assert ss.A.shape == (fam.size, 6, 6)
    for i in range(fam.size):
        ref = build_state_space(_independent_member(fam, i))
        for name in ("omega", "zeta", "A", "B", "C", "E", "C_tip"):
            a, b = np.asarray(getattr(ss, name)[i]), np.asarray(getattr(ref, name))
            np.testing.assert_allclose(a, b, rtol=1e-8, atol=1e-10 * np.abs(b).max(),
                                       err_msg=f"member {i} {name}")
    # the perturbations are real: the members differ from the nominal
    assert np.ptp(np.asarray(ss.omega[:, 0])) > 0.05 * float(ss.omega[0, 0])


@pytest.fixture(scope="module")
def lmi_gain():
    """The LMI gain of the paper's layout on the default configuration (tau 4 ms, N 10),
    scaled by 0.5 (well inside the voltage margin: a smooth point of the loss)."""
    from jbeam.control.pof_design import design_pof

    cfg = config_from_dict({})
    ss = build_state_space(cfg)
    return 0.5 * np.asarray(design_pof(ss, 0.004, 10, [0.05, 0.05, 0.05]).K)


@pytest.mark.parametrize("aggregate", [
    "mean", pytest.param("worst", marks=pytest.mark.slow)])   # worst: a second compile
def test_family_loss_is_the_members_losses_combined(family4, lmi_gain, aggregate):
    """Reference: gain_loss on each independently built member, combined in NumPy as
    agg(quadratic) + sum(voltage) + max(barrier) + overlap."""
    cfg, fam, ss = family4
    w = calibrated_weights(cfg)
    w = dataclasses.replace(w, voltage_limit=60.0)      # make the voltage term active
    centres = np.concatenate([cfg.patches.actuator_centres, cfg.patches.sensor_centres])
    lp = float(cfg.patches.length)
    loss, aux = family_gain_loss(ss, lmi_gain, 0.004, 10, w, centres, lp,
                                 aggregate=aggregate, n_max=16)
    per = [gain_loss(build_state_space(_independent_member(fam, i)), lmi_gain, 0.004, 10,
                     w, centres, lp, n_max=16)[1] for i in range(fam.size)]
    quad = np.array([float(a["quadratic"]) for a in per])
    volt = np.array([float(a["voltage"]) for a in per])
    assert volt.sum() > 0 and np.all(np.array([float(a["rho"]) for a in per]) < 1)
    agg = quad.mean() if aggregate == "mean" else quad.max()
    expect = agg + volt.sum() + max(float(a["barrier"]) for a in per) + float(
        per[0]["overlap"])
    np.testing.assert_allclose(float(loss), expect, rtol=1e-9)
    np.testing.assert_allclose(np.asarray(aux["members"]["quadratic"]), quad, rtol=1e-9)
    np.testing.assert_allclose(float(aux["peak_u"]),
                               max(float(a["peak_u"]) for a in per), rtol=1e-9)
    assert np.ptp(quad) > 1e-3 * quad.mean()              # the members do differ


def test_family_loss_gradients_match_central_differences(family4, lmi_gain):
    """d/d(design variables) at a held gain through the whole family pipeline (models
    rebuilt per member; the aggregated quadratic cost, smooth - the voltage penalty is
    only C1), and d/dK of the whole family loss on the stacked family (voltage term
    active), against central differences."""
    cfg, fam, ss = family4
    w = dataclasses.replace(calibrated_weights(cfg), voltage_limit=60.0)
    space = default_space(cfg)
    K = pad_gain(jnp.asarray(lmi_gain), 10, space.n_max, 2)
    params = params_from_config(cfg, space)
    # off the element boundaries: exact patch coverage has a kink where a patch edge
    # meets one (the paper's layout), so the derivative there is one-sided
    params = dataclasses.replace(params, actuator=params.actuator + 0.1,
                                 sensor=jnp.asarray([1.0, 2.0]))
    vg = jax.jit(jax.value_and_grad(
        lambda p: family_design_loss(p, cfg, w, fam, space=space, K=K)[1]["quadratic"]))
    f = lambda p: vg(p)[0]
    f0, g = vg(params)
    f0 = float(f0)
    for field, j, h in (("actuator", 0, 1e-5), ("actuator", 1, 1e-5), ("sensor", 0, 1e-5),
                        ("sensor", 1, 1e-5), ("log_tau", None, 1e-5)):
        def at(d):
            leaf = getattr(params, field)
            leaf = leaf + d if j is None else leaf.at[j].add(d)
            return float(f(dataclasses.replace(params, **{field: leaf})))
        fd = (at(h) - at(-h)) / (2 * h)
        ad = float(getattr(g, field) if j is None else getattr(g, field)[j])
        assert abs(fd) > 1e-6, (field, fd)
        # atol: the difference quotient's round-off, 1e-11 of the value over the step
        np.testing.assert_allclose(ad, fd, rtol=1e-4, atol=1e-11 * abs(f0) / h,
                                   err_msg=f"{field} {j}")

    centres = np.concatenate([cfg.patches.actuator_centres, cfg.patches.sensor_centres])
    # one compilation serves the gradient and every difference (op by op, each call
    # re-traces the whole family pipeline)
    vgK = jax.jit(jax.value_and_grad(lambda Kx: family_gain_loss(
        ss, Kx, 0.004, 10, w, centres, 0.025, n_max=16)[0]))
    loss_K = lambda Kx: vgK(jnp.asarray(Kx))[0]
    gK = np.asarray(vgK(jnp.asarray(lmi_gain))[1])
    rng = np.random.default_rng(0)
    for _ in range(3):
        i, jj = rng.integers(lmi_gain.shape[0]), rng.integers(lmi_gain.shape[1])
        h = 1e-5 * abs(lmi_gain[i, jj])
        Kp, Km = lmi_gain.copy(), lmi_gain.copy()
        Kp[i, jj] += h
        Km[i, jj] -= h
        fd = (float(loss_K(Kp)) - float(loss_K(Km))) / (2 * h)
        np.testing.assert_allclose(gK[i, jj], fd, rtol=1e-4, atol=1e-9 * abs(fd) + 1e-30)


# --- certification over the family ---------------------------------------------------


def _peak_by_simulation(ss, K, tau, N, r0, duration, phases):
    """Worst-phase peak |u| [V] of the held voltages, by SciPy expm and a NumPy loop:
    the tap's half sine integrated by an augmented exponential (a sine generator), the
    arrival phase by e^{A theta}, the loop by ZOH over each sub-interval."""
    A, B, C, E = (np.asarray(x) for x in (ss.A, ss.B, ss.C, ss.E))
    n, m = B.shape
    nu = np.pi / duration
    Z = np.zeros((n + 2, n + 2))
    Z[:n, :n], Z[:n, n] = A, E[:, 0] * (np.pi * r0 / (2 * duration))
    Z[n, n + 1], Z[n + 1, n] = nu, -nu                  # (sin, cos)' = nu (cos, -sin)
    x_d = (sl.expm(Z * duration) @ np.r_[np.zeros(n), 0.0, 1.0])[:n]
    D = tau / N
    F = sl.expm(np.block([[A, B], [np.zeros((m, n + m))]]) * D)
    Phi, Gam = F[:n, :n], F[:n, n:]
    Kl = np.asarray(K).reshape(N, m, -1)
    M = np.linalg.matrix_power(Phi, N) + sum(
        np.linalg.matrix_power(Phi, N - 1 - l) @ Gam @ Kl[l] @ C for l in range(N))
    peak = 0.0
    for th in tau * np.arange(phases) / phases:
        x = sl.expm(A * th) @ x_d
        x0 = np.linalg.norm(x)
        for _ in range(20000):
            peak = max(peak, np.abs(np.einsum("lmp,p->lm", Kl, C @ x)).max())
            x = M @ x
            if np.linalg.norm(x) < 1e-9 * x0:
                break
    return peak


@pytest.fixture(scope="module")
def nominal_certified():
    """The paper's layout, LMI gain, default tap and amplifier, at a 580 V limit: its
    worst-phase peak is 562 V (3-mode) / 568 V (full order) - certified at the nominal."""
    from jbeam.design.certify import certify

    cfg = config_from_dict({"control": {"gain": "lmi"},
                            "actuators": {"voltage_limit": 580.0}})
    return cfg, certify(cfg)


@pytest.mark.slow       # 65 s: two full certifications; [robust] is off by default
def test_a_design_certified_at_the_nominal_fails_on_a_face_modulus_member(
        nominal_certified):
    """The nominal certificate passes; on the -10 % face-modulus member the same gain
    peaks above 580 V (reference: an expm simulation of that member's loop), and the
    family gate rejects the design with a reason naming that member."""
    from jbeam.design.certify import with_family
    from jbeam.design.robust import certify_family

    cfg, cd = nominal_certified
    assert cd.certified, cd.reasons
    robust = dataclasses.replace(cfg, robust=Robust(face_modulus=0.1, members=3))
    fc = certify_family(robust, cd.K)
    assert not fc.certified
    bad = [m for m in fc.members if m.reasons]
    assert [m.label for m in bad] == ["member 1 (face_modulus -10 %)"]
    assert all(r.startswith("member 1 (face_modulus -10 %): peak actuator voltage")
               for r in fc.reasons), fc.reasons
    assert any("on the 3-mode model exceeds the limit 580 V" in r for r in fc.reasons)
    assert any("on the full-order model (48 states) exceeds" in r for r in fc.reasons)
    # the member's peak by an independent simulation (a coarser phase grid: a lower
    # bound of the 256-phase value, already over the limit)
    member = config_from_dict({"faces": {"youngs_modulus": 0.9 * E_FACE}})
    sim = _peak_by_simulation(build_state_space(member), cd.K, 0.004, 10, 1e-4, 5e-4, 32)
    assert sim > 580.0
    assert sim <= max(fc.members[1].reduced.peak_voltage) * (1 + 1e-9)
    np.testing.assert_allclose(max(fc.members[0].reduced.peak_voltage),
                               max(cd.certificate.peak_voltage), rtol=1e-12)
    # the hook certify() uses: the nominal certificate with the family gated on top
    cert = with_family(cd.certificate, robust, cd.K, calibrated_weights(robust))
    assert not cert.certified and cert.reasons == fc.reasons
    assert cert.family["worst_member"] == 1
    assert with_family(cd.certificate, cfg, cd.K, calibrated_weights(cfg)) is cd.certificate


@pytest.mark.slow
def test_family_gain_solver_improves_on_every_start(family4):
    """solve_family_gain from K = 0 lowers the family loss below the open loop's
    (reference: family_gain_loss at K = 0, and the members' own open-loop costs), and
    is stable on every member."""
    from jbeam.design.robust import solve_family_gain

    cfg, fam, ss = family4
    w = calibrated_weights(cfg)
    centres = np.concatenate([cfg.patches.actuator_centres, cfg.patches.sensor_centres])
    K, info = solve_family_gain(ss, 0.004, 10, w, None, centres=centres,
                                patch_length=0.025, n_max=16, maxiter=100)
    loss0 = float(family_gain_loss(ss, np.zeros((20, 2)), 0.004, 10, w, centres, 0.025,
                                   n_max=16)[0])
    loss, aux = family_gain_loss(ss, K, 0.004, 10, w, centres, 0.025, n_max=16)
    assert float(loss) < 0.95 * loss0
    np.testing.assert_allclose(info["loss"], float(loss), rtol=1e-12)
    assert np.all(np.asarray(aux["members"]["rho"]) < 1)
