"""The paper's route as an optimizer mode (issue 28 item 4): ``[control] gain = "lmi"``.

References: the design loss at the paper's least-norm surrogate gain
(:meth:`DesignProblem.loss` with no K, itself tested against a fine-grid simulation in
test_optimize), central finite differences for the gradient in the poles, and the POF
LMI solved by certify at the answer's own poles.
"""

import dataclasses

import jax.numpy as jnp
import numpy as np
import pytest

import jbeam.search.optimize as opt
from jbeam.config import default_config
from jbeam.design.problem import DesignProblem, stack


@pytest.fixture(scope="module")
def lmi_problem():
    base = default_config()
    base = dataclasses.replace(base, control=dataclasses.replace(base.control, gain="lmi"))
    return DesignProblem.from_config(base)


def test_the_lmi_route_scores_designs_by_the_surrogate_and_trains_the_poles(lmi_problem):
    """On the LMI route ``solve`` gives each design's surrogate loss (the loss with no
    gain, one design at a time) and zero gains, and ``value_and_grad`` the surrogate's
    gradient, whose component in the damping targets matches a central finite difference
    (1e-5 relative) and is not zero: the poles are trained. The deployed route's problem
    does not take this path."""
    pr = lmi_problem
    assert pr.lmi_route and not DesignProblem.from_config(default_config()).lmi_route
    p0 = pr.params()
    a = pr.at_layout(p0, [1, 2], [3, 6])
    b = pr.at_layout(p0, [2, 4], [6, 8])
    batch, N = stack([a, b]), np.asarray([10, 9])
    loss, K = pr.solve(batch, N, block=2)
    for i, (params, n) in enumerate(((a, 10), (b, 9))):
        ref = float(pr.loss(params, n)[0])
        assert loss[i] == pytest.approx(ref, rel=1e-10)
    assert K.shape == (2, pr.space.n_max * 2, 2) and not np.any(K)
    value, grad = pr.value_and_grad(batch, N, None, block=2)
    np.testing.assert_allclose(value, loss, rtol=1e-10)
    g = np.asarray(grad.damping)[0]
    assert np.any(np.abs(g) > 0)
    d = np.zeros_like(np.asarray(a.damping))
    k = int(np.argmax(np.abs(g)))
    d[k] = 1.0
    h = 1e-5
    f = lambda t: float(pr.loss(dataclasses.replace(
        a, damping=jnp.asarray(a.damping) + t * d), 10)[0])
    fd = (f(h) - f(-h)) / (2 * h)
    assert g[k] == pytest.approx(fd, rel=1e-5)


@pytest.mark.slow
@pytest.mark.timeout(1200)
def test_optimize_on_the_lmi_route_certifies_the_lmi_gain_at_its_trained_poles(
        lmi_problem):
    """A short run on the LMI route: its candidates carry the gain "lmi", their poles
    moved from the base's (trained through the parametric G), the stage words say so,
    and each candidate's gain is the POF LMI's at its own configuration (certify of that
    configuration alone gives the same K to 1e-9)."""
    base = lmi_problem.base
    s = opt.OptimizeSettings(starts=2, steps=3, certify_top=1, local_rounds=0,
                             exhaustive_max=0, screen=2)
    res = opt.optimize(base, settings=s, progress=False)
    assert res.candidates and all(c.gain == "lmi" for c in res.candidates)
    c = res.candidates[0]
    assert "poles" in res.provenance[0]
    moved = (np.asarray(c.config.control.target_damping)
             - np.asarray(base.control.target_damping))
    assert np.max(np.abs(moved)) > 1e-6
    again = res.problem.certify(c.config, full_order=False)
    np.testing.assert_allclose(np.asarray(again.K), np.asarray(c.K), rtol=1e-9, atol=1e-12)
