"""Robust design inside the optimizer (issue 28 item 5): ``[robust]`` enters DesignProblem.

References: :func:`jbeam.design.robust.family_gain_loss` (the family cost of one gain on
every member, tested against per-member losses in test_robust), central finite
differences for the gradient, and :func:`jbeam.design.robust.certify_family` (every
member's exact checks) for the certificate.
"""

import dataclasses

import jax.numpy as jnp
import numpy as np
import pytest

from jbeam.config import config_from_dict
from jbeam.design.problem import DesignProblem, stack
from jbeam.design.robust import family_gain_loss, family_state_space


@pytest.fixture(scope="module")
def robust_problem():
    cfg = config_from_dict({"robust": {"face_modulus": 0.1, "face_thickness": 0.05,
                                       "members": 3}})
    return DesignProblem.from_config(cfg)


def test_the_search_scores_one_gain_on_every_member(robust_problem):
    """With a family the batched gain solve optimizes one gain on the family cost: its
    loss is the family cost of the gain it returns (1e-10), lower than the open loop's
    (K = 0) on the same family; the gradient at the held gain is the family loss's
    (central finite difference in tau, 1e-5 relative)."""
    pr = robust_problem
    assert pr.family is not None and pr.family.size == 3
    a = pr.at_layout(pr.params(), [1, 2], [3, 6])
    loss, K = pr.solve(stack([a]), np.asarray([10]), block=1)
    cfg = pr.config(a, N=10)
    ss = family_state_space(cfg, pr.family)
    centres = np.asarray(cfg.patches.centres)
    lp = float(cfg.patches.length)
    ref = float(family_gain_loss(ss, K[0][:20], float(cfg.control.tau), 10, pr.weights,
                                 centres, lp, aggregate=pr.family.aggregate,
                                 n_max=pr.space.n_max)[0])
    assert loss[0] == pytest.approx(ref, rel=1e-10)
    zero = float(family_gain_loss(ss, np.zeros((20, 2)), float(cfg.control.tau), 10,
                                  pr.weights, centres, lp, aggregate=pr.family.aggregate,
                                  n_max=pr.space.n_max)[0])
    assert loss[0] < 0.5 * zero
    value = pr.value_and_grad(stack([a]), np.asarray([10]), K, block=1)[0]
    assert value[0] == pytest.approx(loss[0], rel=1e-10)
    # the gradient where the voltage penalty is off (0.8 K: well inside the limit on
    # every member), so that the finite difference sees no kink of its relu
    K8 = 0.8 * K
    grad = pr.value_and_grad(stack([a]), np.asarray([10]), K8, block=1)[1]
    h = 1e-5
    f = lambda t: float(pr.loss(dataclasses.replace(a, log_tau=a.log_tau + t), 10,
                                jnp.asarray(K8[0]))[0])
    assert float(pr.loss(a, 10, jnp.asarray(K8[0]))[1]["voltage"]) == 0.0
    fd = (f(h) - f(-h)) / (2 * h)
    assert float(np.asarray(grad.log_tau)[0]) == pytest.approx(fd, rel=1e-5, abs=1e-9)


@pytest.mark.slow
@pytest.mark.timeout(1800)
def test_a_robust_certificate_holds_on_every_member(robust_problem):
    """The family's gain, polished to the exact limit on the nominal, drives a member
    over the limit; certification scales it (the family's feasibility-restoring step)
    until every member passes: certified, every member's worst-phase peak at most the
    limit on both models (certify_family's own checks), the scale said in the gain's
    label, and the cost above the nominal-only design's (robustness has a price)."""
    pr = robust_problem
    a = pr.at_layout(pr.params(), [1, 2], [3, 6])
    _, K = pr.solve(stack([a]), np.asarray([10]), block=1)
    cfg = pr.deployed(pr.layout_config(a, [1, 2], [3, 6], N=10))
    cd = pr.certify(cfg, K[0], routes=("given",))
    assert cd.certified, cd.reasons
    fam = cd.certificate.family
    V = float(pr.weights.voltage_limit)
    assert fam["certified"] and fam["worst_peak_voltage"] <= V
    for m in fam["members"]:
        assert max(m["reduced"]["peak_voltage"]) <= V
        assert max(m["full_order"]["peak_voltage"]) <= V
    assert "scaled by" in cd.gain and "every family member" in cd.gain
    plain_cfg = dataclasses.replace(cfg, robust=dataclasses.replace(
        cfg.robust, face_modulus=0.0, face_thickness=0.0))
    nominal = DesignProblem.from_config(plain_cfg)
    assert nominal.family is None
    plain = nominal.certify(plain_cfg, K[0], routes=("given",))
    assert plain.certified and plain.loss < cd.loss
