"""The design loss and the outer optimiser: gradients, resume, NaN stop, overlap penalty."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jbeam.optimise as opt
from jbeam.config import paper_config
from jbeam.design import design_pof
from jbeam.objective import (
    calibrated_weights,
    closed_loop_loss,
    design_loss,
    overlap_penalty,
    params_from_config,
)
from jbeam.simulate import simulate_pof
from jbeam.statespace import build_state_space
from jbeam.sweep import random_designs


@pytest.fixture(scope="module")
def base():
    cfg = paper_config()
    return dataclasses.replace(cfg, patches=dataclasses.replace(cfg.patches,
                                                                smoothing=6.25e-3))


@pytest.fixture(scope="module")
def weights(base):
    return calibrated_weights(base)


def test_closed_form_loss_equals_long_simulation(base, weights):
    """Reference: the simulated sums of w_tip^2 dt and u^T u dt on the same grid, over a
    horizon long enough to settle, equal the Lyapunov closed forms."""
    ss = build_state_space(paper_config())
    d = design_pof(ss, 0.004, 10, [0.05, 0.05, 0.05])
    from jbeam.discretise import sampled_systems

    sy = sampled_systems(ss.A, ss.B, 0.004, 10)
    _, aux = closed_loop_loss(ss, sy, jnp.asarray(d.K), weights)
    tr = simulate_pof(ss, jnp.asarray(d.K), 0.004, N=10, n_periods=600, substeps=2,
                      r0=weights.r0)
    dt = 0.004 / 20
    assert abs(float(jnp.sum(tr.w_tip**2) * dt) / float(aux["J_tip"]) - 1) < 1e-9
    assert abs(float(jnp.sum(tr.u**2) * dt) / float(aux["J_u"]) - 1) < 1e-9
    assert abs(float(jnp.max(jnp.abs(tr.u))) - float(aux["peak_u"])) < 1e-9 * float(
        aux["peak_u"])


def test_loss_gradient_against_finite_differences(base, weights):
    """Reference: central finite differences at random designs, every parameter."""
    P = random_designs(base, 2, seed=11)
    f = jax.jit(lambda p: design_loss(p, base, weights)[0])
    g = jax.jit(jax.grad(lambda p: design_loss(p, base, weights)[0]))
    for i in range(2):
        p0 = jax.tree_util.tree_map(lambda a: a[i], P)
        grad = g(p0)
        for name in ("actuator", "sensor", "damping"):
            x = np.asarray(getattr(p0, name))
            for k in range(x.size):
                def central(h):
                    e = np.zeros_like(x)
                    e[k] = h
                    fp = float(f(dataclasses.replace(p0, **{name: jnp.asarray(x + e)})))
                    fm = float(f(dataclasses.replace(p0, **{name: jnp.asarray(x - e)})))
                    return (fp - fm) / (2 * h), fp

                # Richardson: O(h^4); h large enough to beat the ~1e-11 round-off
                (d1, fp), (d2, _) = central(2e-3), central(1e-3)
                fd = (4 * d2 - d1) / 3
                ad = float(np.asarray(getattr(grad, name))[k])
                # measured agreement ~2e-5 relative: the surrogate's QR solve on Gamma_N
                # (condition number ~1e6) limits both routes
                assert abs(ad - fd) <= 1e-4 * abs(fd) + 1e-8 * (1 + abs(fp)), (name, k, ad, fd)


def test_overlapping_patches_are_penalised(base, weights):
    assert float(overlap_penalty(jnp.array([0.05, 0.1, 0.15]), 0.025)) == 0.0
    assert float(overlap_penalty(jnp.array([0.05, 0.06]), 0.025)) == pytest.approx(0.36)
    p = params_from_config(base)
    apart = design_loss(p, base, weights)[1]["overlap"]
    lo, hi = 0.0125, 0.1875
    logit = lambda x: np.log((x - lo) / (hi - x))
    close = dataclasses.replace(p, actuator=jnp.asarray([logit(0.0375), logit(0.045)]))
    assert float(design_loss(close, base, weights)[1]["overlap"]) > float(apart) + 1.0


SETTINGS = opt.OptimiseSettings(steps=6, n_max=3, checkpoint_every=2, certify_periods=200)


def test_short_run_improves_and_resume_equals_uninterrupted(tmp_path):
    whole = opt.optimise(paper_config(), settings=SETTINGS, out=tmp_path / "a",
                         progress=False)
    hist = whole["history"]["N=3"]
    assert len(hist) == 6 and min(hist) < hist[0]          # improves on the paper layout
    assert whole["best"] is not None and whole["best"]["ok"]
    assert whole["best_surrogate_loss"] < hist[0]
    part = opt.optimise(paper_config(), settings=SETTINGS, out=tmp_path / "b",
                        progress=False, _stop_after=4)
    assert part == {"interrupted": True}
    resumed = opt.optimise(paper_config(), settings=SETTINGS, out=tmp_path / "b",
                           resume=True, progress=False)
    np.testing.assert_allclose(resumed["history"]["N=3"], hist, rtol=1e-12)
    assert resumed["best"]["certified_loss"] == pytest.approx(whole["best"]["certified_loss"],
                                                              rel=1e-9)
    with pytest.raises(Exception, match="no checkpoint"):
        opt.optimise(paper_config(), settings=SETTINGS, out=tmp_path / "c", resume=True,
                     progress=False)


def test_nan_stops_cleanly_with_the_best_design(tmp_path, monkeypatch):
    """A loss that turns NaN once the parameters move stops the run after one step."""
    real = opt.design_loss

    def poisoned(params, base, weights, **kw):
        loss, aux = real(params, base, weights, **kw)
        moved = jnp.abs(params.damping[0] - jnp.log(0.05 / 0.95)) > 1e-9
        return jnp.where(moved, jnp.nan, loss), aux

    monkeypatch.setattr(opt, "design_loss", poisoned)
    res = opt.optimise(paper_config(), settings=SETTINGS, out=tmp_path, progress=False)
    assert res["stopped"] and "non-finite" in res["stopped"]
    assert len(res["history"]["N=3"]) == 1
    assert res["best"] is not None and res["best"]["actuators"] == [2, 4]


def test_lqr_bounds_the_quadratic_part(weights):
    """Reference: no output feedback beats full-state LQR on the same quadratic cost."""
    ss = build_state_space(paper_config())
    d = design_pof(ss, 0.004, 10, [0.05, 0.05, 0.05])
    from jbeam.discretise import sampled_systems

    sy = sampled_systems(ss.A, ss.B, 0.004, 10)
    bound = opt.lqr_bound(ss, 0.004, 10, weights)
    for K in (jnp.zeros_like(jnp.asarray(d.K)), jnp.asarray(d.K)):
        _, aux = closed_loop_loss(ss, sy, K, weights)
        assert float(aux["tip"] + aux["effort"]) > bound > 0
    K_opt, hist = opt.optimal_pof_gain(ss, 0.004, 10, weights, d.K, steps=30)
    assert hist[-1] < hist[0]
