"""The loss, its gradient, certification and the optimizer (issue 9).

References: scipy.linalg.expm (closed-form sampling), a fine-grid simulation
(jbeam.control.simulate, itself tested against scipy.signal.dlsim) for the loss integrals,
central finite differences for every gradient, scipy's discrete Riccati solver for the
LQR bound, a planted optimum for the local search, and an uninterrupted run for resume.
"""

import dataclasses
import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import scipy.linalg as sl

import jbeam.search.optimize as opt
from jbeam.config import config_from_dict, paper_config
from jbeam.control.discretise import modal_sampled_systems
from jbeam.control.simulate import simulate_pof
from jbeam.design.certify import certify
from jbeam.design.loop import lyapunov_certificate, phase_peaks
from jbeam.design.objective import (
    calibrated_weights,
    closed_loop_loss,
    default_space,
    design_loss,
    params_from_config,
)
from jbeam.design.references import lqr_bound
from jbeam.errors import ConfigError, JBeamError
from jbeam.model.statespace import build_state_space


@pytest.fixture(scope="module")
def base():
    return paper_config()


@pytest.fixture(scope="module")
def weights(base):
    return calibrated_weights(base)


@pytest.fixture(scope="module")
def paper_cd(base, weights):
    """The paper's design through certify (LMI gain, no refinement)."""
    return certify(base, weights, full_order=False)


@pytest.mark.parametrize("zetas", [None, [0.02, 0.999999, 1.0], [0.3, 1.0 + 1e-9, 1.14]])
def test_closed_form_sampling_matches_expm(base, zetas):
    """Closed-form modal ZOH (SPEC §15) vs scipy.linalg.expm of the augmented matrix,
    under-, critically and overdamped, plain and padded Gamma_N."""
    ss = build_state_space(base)
    r = ss.omega.shape[0]
    zeta = ss.zeta if zetas is None else jnp.asarray(zetas)
    A = np.block([[np.zeros((r, r)), np.eye(r)],
                  [-np.diag(ss.omega**2), -np.diag(2 * zeta * ss.omega)]])
    B = np.asarray(ss.B)
    n, m = B.shape
    for tau, N in ((0.004, 10), (0.0004, 3)):
        def ref(h):
            F = sl.expm(np.block([[A, B], [np.zeros((m, n + m))]]) * h)
            return F[:n, :n], F[:n, n:]
        Pt, Gt = ref(tau)
        P, G = ref(tau / N)
        GN = np.concatenate([np.linalg.matrix_power(P, N - 1 - l) @ G for l in range(N)], 1)
        a = modal_sampled_systems(ss.omega, zeta, ss.B[r:], tau, N)
        b = modal_sampled_systems(ss.omega, zeta, ss.B[r:], tau, jnp.asarray(N), n_max=12)
        rel = lambda x, y: np.abs(np.asarray(x) - y).max() / np.abs(y).max()
        for got, want in ((a.Phi_tau, Pt), (a.Gamma_tau, Gt), (a.Phi, P), (a.Gamma, G),
                          (a.Gamma_N, GN), (b.Gamma_N[:, :N * m], GN)):
            assert rel(got, want) < 1e-12
        assert np.all(np.asarray(b.Gamma_N[:, N * m:]) == 0)


def test_loss_integral_equals_fine_simulation(base, weights, paper_cd):
    """The quadrature + Lyapunov tip energy equals a long fine-grid simulation's sum."""
    ss = build_state_space(base)
    cd = paper_cd
    r = ss.omega.shape[0]
    sy = modal_sampled_systems(ss.omega, ss.zeta, ss.B[r:], 0.004, 10)
    _, aux = closed_loop_loss(ss, sy, jnp.asarray(cd.K), weights)
    traj = simulate_pof(ss, jnp.asarray(cd.K), 0.004, N=10, n_periods=1500, substeps=32,
                        r0=float(weights.r0))
    dt = 0.004 / (10 * 32)
    J_sim = float(np.sum(np.asarray(traj.w_tip) ** 2) * dt)
    assert abs(float(aux["J_tip"]) - J_sim) / J_sim < 2e-2


def test_loss_gradient_against_finite_differences(base, weights):
    """jax.grad of the whole pipeline (centres, poles, frequency, tau) vs central FD,
    at N = 5 in a Gamma_N padded to 10."""
    space = default_space(base)
    p0 = params_from_config(base, space)
    # off the element boundaries: exact coverage is piecewise linear in a centre and has
    # a kink where a patch edge meets an element boundary (the paper's layout)
    p0 = dataclasses.replace(p0, damping=p0.damping + 2.0, frequency=p0.frequency + 0.05,
                             actuator=p0.actuator + 0.1, sensor=jnp.asarray([1.0, 2.0]))
    vg = jax.jit(jax.value_and_grad(lambda p: design_loss(p, base, weights, space=space,
                                                          N=5)[1]["quadratic"]))
    f = lambda p: vg(p)[0]                        # one compilation for the value and FD
    g = vg(p0)[1]
    for field in ("actuator", "sensor", "damping", "frequency", "log_tau"):
        x = np.atleast_1d(np.asarray(getattr(p0, field)))
        gi = np.atleast_1d(np.asarray(getattr(g, field)))
        for k in range(x.size):
            h = 1e-5
            def at(d):
                y = x.copy()
                y[k] += d
                return float(f(dataclasses.replace(p0, **{field: jnp.asarray(
                    y.reshape(np.shape(getattr(p0, field))))})))
            fd = (at(h) - at(-h)) / (2 * h)
            assert abs(gi[k] - fd) <= 1e-4 * max(abs(fd), 1e-3 * abs(float(f(p0)))), \
                (field, k, gi[k], fd)


@pytest.mark.slow       # 43 s: a 5-mode pipeline compiled for this test alone; the
# overdamped sampling itself is in test_closed_form_sampling_matches_expm (default run)
def test_overdamped_kept_modes_give_finite_loss_and_gradient():
    """n_modes = 5 on the paper's beam has an overdamped mode: no NaN anywhere."""
    base5 = dataclasses.replace(paper_config(), n_modes=5, control=dataclasses.replace(
        paper_config().control, target_damping=np.full(5, 0.05), frequency_ratio=None))
    ss = build_state_space(base5)
    assert np.max(np.asarray(ss.zeta)) >= 1
    w = calibrated_weights(base5)
    space = default_space(base5)
    p0 = params_from_config(base5, space)
    loss, g = jax.jit(jax.value_and_grad(
        lambda p: design_loss(p, base5, w, space=space)[0]))(p0)
    assert np.isfinite(float(loss))
    assert all(np.all(np.isfinite(np.asarray(x))) for x in jax.tree_util.tree_leaves(g))


def test_certificate_bounds_the_exact_cost_and_lqr_bounds_it(weights, paper_cd):
    """The verified Lyapunov bound is >= the exact Lyapunov value, within tolerance; the
    Delta-rate LQR (scipy solve_discrete_are) is below the POF design's quadratic part."""
    cd = paper_cd
    c = cd.certificate
    assert c.quadratic_bound is not None
    assert c.quadratic_exact * (1 - 1e-6) <= c.quadratic_bound <= c.quadratic_exact * (1 + 1e-4)
    lqr = lqr_bound(cd.design.ss, 0.004, 10, weights)
    assert 0 < lqr < c.terms["quadratic"]
    # an unstable loop has no certificate
    M = np.diag([1.01, 0.5])
    bound, exact, _ = lyapunov_certificate(M, np.eye(2), np.ones(2))
    assert bound is None and exact == np.inf


def test_voltage_violation_is_never_certified(paper_cd):
    """The paper's LMI design drives ~5 kV for the design tap: not certified, and why."""
    cd = paper_cd
    assert max(cd.certificate.peak_voltage) > 200
    assert not cd.certified
    assert any("exceeds the limit" in r for r in cd.reasons)


def test_controller_json_gives_the_reported_rho(paper_cd, tmp_path):
    """controller.json + plant.npz, loaded as plain arrays (any other tool's view):
    rho(Phi_tau + Gamma_N K C) equals the certificate's, K blocks are N x m x p."""
    from jbeam.io.controller import write_controller, write_plant

    write_controller(paper_cd, tmp_path / "controller.json")
    write_plant(paper_cd, tmp_path / "plant.npz")
    ctl = json.loads((tmp_path / "controller.json").read_text())
    K_blocks = np.asarray(ctl["K_blocks_V_per_V"])
    assert K_blocks.shape == (10, 2, 2)
    assert ctl["layout"]["actuators"] == [2, 4] and ctl["layout"]["sensors"] == [6, 8]
    plant = np.load(tmp_path / "plant.npz")
    M = plant["Phi_tau"] + plant["Gamma_N"] @ K_blocks.reshape(20, 2) @ plant["C"]
    assert abs(np.max(np.abs(np.linalg.eigvals(M))) - paper_cd.certificate.rho) < 1e-12


def test_snap_is_an_optimal_assignment():
    """Two centres near one element: greedy gives one the far element; the assignment
    minimises the total squared distance (here, checked by enumeration)."""
    centres = [0.030, 0.036]
    got = opt.snap_layout(centres, 8, 0.2)
    mids = (np.arange(8) + 0.5) * 0.025
    cost = lambda e: sum((c - mids[k - 1]) ** 2 for c, k in zip(centres, e))
    best = min(((a, b) for a in range(1, 9) for b in range(1, 9) if a != b), key=cost)
    assert tuple(got) == best


def test_local_search_finds_a_planted_optimum(base):
    """A separable fake loss with its minimum at actuators 3, 5 / sensors 1, 7, N = 6
    is reached from the paper's layout."""
    target = np.asarray([3, 5, 1, 7]) - 0.5
    l = 0.025
    lo, hi = 0.0125, 0.1875

    def fake(batch, N):
        c = np.concatenate([np.asarray(batch.actuator), np.asarray(batch.sensor)], axis=1)
        x = lo + (hi - lo) / (1 + np.exp(-c))
        return np.sum((x / l - target) ** 2, axis=1) + (np.asarray(N) - 6) ** 2, None

    from jbeam.design.problem import DesignProblem

    problem = DesignProblem.from_config(base)
    act, sen, N, loss, _ = opt.local_search(fake, problem, problem.params(), [2, 4], [6, 8],
                                            10, 3, 10, 20)
    assert (act, sen, N) == ([3, 5], [1, 7], 6)
    assert loss < 1e-9


def _element_loss(target_a, sensor_cost, lo=0.0125, hi=0.1875, l=0.025):
    """A fake batched loss on the 8-element beam: actuators' squared distance from
    ``target_a`` plus ``sensor_cost(element)`` per sensor, plus (N - 6)^2."""
    def fake(batch, N, K0=None):
        a = lo + (hi - lo) / (1 + np.exp(-np.asarray(batch.actuator)))
        s_ = lo + (hi - lo) / (1 + np.exp(-np.asarray(batch.sensor)))
        ea, es = np.rint(a / l + 0.5), np.rint(s_ / l + 0.5)
        loss = (np.sum((ea - np.asarray(target_a)) ** 2, axis=1)
                + np.sum(np.vectorize(sensor_cost)(es), axis=1) + (np.asarray(N) - 6) ** 2)
        return loss.astype(float), np.zeros((len(loss), 3, 2))
    return fake


def test_jumps_carry_a_patch_out_of_a_local_minimum(base):
    """A planted sensor cost with a local minimum at elements 3-4 (20 + (e - 3)^2 up to
    element 5) and the global one at 7-8 ((e - 8)^2 beyond): moves of one element stop
    at sensors 3, 4 (loss 41); with jumps a sensor goes to 8 and the moves then take
    the other to 7 (loss 1, the planted optimum given the occupied elements)."""
    from jbeam.design.problem import DesignProblem

    cost = lambda e: 20 + (e - 3) ** 2 if e <= 5 else (e - 8) ** 2
    fake = _element_loss([1, 2], cost)
    problem = DesignProblem.from_config(base)
    p0 = problem.params()
    stuck = opt.local_search(fake, problem, p0, [1, 2], [3, 4], 6, 3, 10, 10, reach=1)
    assert stuck[:4] == ([1, 2], [3, 4], 6, 41.0)
    seen = {}
    act, sen, N, loss, evals = opt.local_search(fake, problem, p0, [1, 2], [3, 4], 6, 3,
                                                10, 10, reach=1, jumps=2, seen=seen)
    assert (act, sen, N, loss) == ([1, 2], [7, 8], 6, 1.0)
    assert evals > stuck[4] and seen[(((1, 2), (7, 8)), 6)] == 1.0
    assert seen[(((1, 2), (3, 4)), 6)] == 41.0 and min(seen.values()) == 1.0


def test_structured_layouts_pack_a_group_at_the_clamp():
    """Each group packed at the clamp (elements 1..k) with the other beside it, spread
    over the rest or at the tip - actuators first, then sensors: distinct layouts whose
    patches fit on distinct elements; none where they cannot."""
    for n, m, p in ((40, 4, 4), (8, 2, 2), (10, 2, 3), (5, 2, 3)):
        lays = opt.structured_layouts(n, m, p)
        assert lays and len(set(lays)) == len(lays)
        for a, s_ in lays:
            assert len(a) == m and len(s_) == p and not set(a) & set(s_)
            assert all(1 <= e <= n for e in a + s_)
            assert a == tuple(range(1, m + 1)) or s_ == tuple(range(1, p + 1))
        assert lays[0] == (tuple(range(1, m + 1)), tuple(range(m + 1, m + p + 1)))
        assert (tuple(range(p + 1, p + m + 1)), tuple(range(1, p + 1))) in lays
    assert opt.structured_layouts(40, 4, 4)[1] == ((1, 2, 3, 4), (9, 18, 27, 36))
    assert opt.structured_layouts(4, 2, 3) == []


def test_the_warm_up_compiles_in_the_background_and_keeps_its_errors(base, monkeypatch):
    """optimize's warm-up thread: nothing where nothing is certified; otherwise the
    envelope gradient on a block of the base design, then a certification of the
    clamp-side layout (actuators on the first cells, sensors beside them) from K = 0;
    an error in it ends the thread quietly (the stage that meets it reports it)."""
    from jbeam.design.problem import DesignProblem

    problem = DesignProblem.from_config(base)
    assert opt._warm_up(problem, opt.OptimizeSettings(certify_top=0)) is None
    calls = []
    monkeypatch.setattr(DesignProblem, "value_and_grad",
                        lambda self, p, N, K, block=8: calls.append(("vg", len(N), block)))
    monkeypatch.setattr(DesignProblem, "certify",
                        lambda self, cfg, K=None, routes=None: calls.append(
                            ("certify", cfg.patches.actuator_centres.tolist(),
                             cfg.patches.sensor_centres.tolist(), routes)))
    opt._warm_up(problem, opt.OptimizeSettings(block=4)).join()
    routes = None if problem.lmi_route else ("zero",)    # as the candidates are certified
    assert calls == [("vg", 4, 4), ("certify", [0.0125, 0.0375], [0.0625, 0.0875], routes)]

    def broken(self, *a, **k):
        raise RuntimeError("planted")

    monkeypatch.setattr(DesignProblem, "value_and_grad", broken)
    calls.clear()
    thread = opt._warm_up(problem, opt.OptimizeSettings())
    thread.join()
    assert not thread.is_alive() and calls == []


def test_mesh_local_search_finds_a_planted_optimum_with_edges_on_the_mesh():
    """25 mm patches on 64 elements (3.125 mm): a separable fake loss with its minimum
    at left edges 2, 13 / 30, 55 elements (off the 25 mm cell grid) and N = 7 is reached
    from the cell layout A1,2/S3,6, every design it visits has its patch edges on
    element boundaries and no two patches overlap; the shifts against an enumeration of
    one-patch moves (within reach, on the beam, no overlap) and exchanges."""
    from jbeam.design.problem import DesignProblem

    L, n, lp = 0.2, 64, 0.025
    l = L / n
    cfg = config_from_dict({"beam": {"n_elements": n},
                            "patches": {"actuator_centres": [0.0125, 0.0375],
                                        "sensor_centres": [0.0625, 0.1375], "length": lp}})
    problem = DesignProblem.from_config(cfg)
    target = np.asarray([2, 13, 30, 55])
    lo, hi = lp / 2, L - lp / 2
    seen = []

    def fake(batch, N):
        c = np.concatenate([np.asarray(batch.actuator), np.asarray(batch.sensor)], axis=1)
        x = lo + (hi - lo) / (1 + np.exp(-c))
        left = (x - lp / 2) / l
        seen.append(left)
        return np.sum((left - target) ** 2, axis=1) + (np.asarray(N) - 7) ** 2, None

    centres, N, loss, _ = opt.mesh_local_search(fake, problem, problem.params(),
                                                np.asarray(cfg.patches.centres), 10, 3, 10,
                                                200, reach=2)
    assert N == 7 and loss < 1e-9
    np.testing.assert_allclose((centres - lp / 2) / l, target, atol=1e-9)
    left = np.concatenate(seen)
    np.testing.assert_allclose(left, np.round(left), atol=1e-6)
    k = 8
    for row in np.round(left).astype(int):
        s_ = np.sort(row)
        assert s_[0] >= 0 and s_[-1] <= n - k and np.all(np.diff(s_) >= k)
    got = set(opt._shifts((0, 8, 16, 40), 2, k, n, 2))
    ref = set()
    for i, e in enumerate((0, 8, 16, 40)):
        for d in (-2, -1, 1, 2):
            new = list((0, 8, 16, 40))
            new[i] = e + d
            ok = 0 <= new[i] <= n - k and all(abs(new[i] - new[j]) >= k
                                             for j in range(4) if j != i)
            if ok:
                ref.add(tuple(new))
    for i in range(2):
        for j in range(2, 4):
            new = list((0, 8, 16, 40))
            new[i], new[j] = new[j], new[i]
            ref.add(tuple(new))
    assert got == ref


def test_local_search_neighbours_against_an_enumeration():
    """Reference: every layout of 2 actuators and 2 sensors on 8 elements (itertools),
    kept where it is one move from actuators 2, 4 / sensors 5, 8: one patch moved to a
    free element at most ``reach`` away, or one actuator exchanged with one sensor."""
    import itertools

    act, sen = [2, 4], [5, 8]
    every = [(a, s) for a in itertools.combinations(range(1, 9), 2)
             for s in itertools.combinations(sorted(set(range(1, 9)) - set(a)), 2)]

    def one_move(a, s, reach):
        old = [(e, "a") for e in act] + [(e, "s") for e in sen]
        new = [(e, "a") for e in a] + [(e, "s") for e in s]
        gone, came = set(old) - set(new), set(new) - set(old)
        if len(gone) == 1 and len(came) == 1:
            (e0, r0), (e1, r1) = next(iter(gone)), next(iter(came))
            return r0 == r1 and abs(e1 - e0) <= reach
        swapped = {(e, "s" if r == "a" else "a") for e, r in gone}
        return len(gone) == 2 and came == swapped and {r for _, r in gone} == {"a", "s"}

    for reach in (1, 3, 7):
        got = {(tuple(a), tuple(s)) for a, s in opt._neighbours(act, sen, 8, reach)}
        ref = {(a, s) for a, s in every if one_move(a, s, reach)}
        assert got == ref, reach
    assert len(opt._neighbours(act, sen, 8, 1)) < len(opt._neighbours(act, sen, 8, 3))


def test_every_start_gets_a_local_search_where_asked(base):
    """With a planted fake loss (minimum at actuators 3, 5 / sensors 1, 7, N = 6) and two
    starts, ``local_starts = 2`` climbs from both (each candidate's stage says "local
    search" and both reach the planted layout's loss, 0), ``local_starts = 1`` from the
    better start only (the other keeps its snapped layout and its loss)."""
    from jbeam.design.problem import DesignProblem, stack

    problem = DesignProblem.from_config(base)
    target = np.asarray([3, 5, 1, 7]) - 0.5
    lo, hi, l = 0.0125, 0.1875, 0.025

    def fake(batch, N, K0=None):
        c = np.concatenate([np.asarray(batch.actuator), np.asarray(batch.sensor)], axis=1)
        x = lo + (hi - lo) / (1 + np.exp(-c))
        loss = np.sum((x / l - target) ** 2, axis=1) + (np.asarray(N) - 6) ** 2
        return loss, np.zeros((len(loss), 3, 2))

    p0 = problem.params()
    starts = stack([problem.at_layout(p0, [2, 4], [6, 8]), problem.at_layout(p0, [4, 6], [2, 8])])
    N = np.asarray([6, 6])
    final = fake(starts, N)[0]
    s = opt.OptimizeSettings(local_rounds=20, local_reach=1, certify_top=1)
    for k, climbed in ((2, [True, True]), (1, [True, False])):
        chosen, evals = opt._discrete_candidates(
            problem, fake, s, starts, N, np.zeros((2, 3, 2)), final, ["a", "b"], 3, 10,
            False, local_starts=k)
        by_start = {c[2]: c for c in chosen}
        order = np.argsort(final)
        for rank, up in enumerate(climbed):
            c = by_start.get(int(order[rank]))
            if up:      # both climbs end on the planted layout: one candidate, loss 0
                assert any("local search" in d[5] and d[0] < 1e-9 for d in chosen)
            else:
                assert c is not None and "local search" not in c[5]
                assert c[0] == pytest.approx(final[order[rank]])
        # both climbed: one distinct design left; one climbed: two
        assert len(chosen) == (1 if k == 2 else 2) and evals > 0
    # certify_top = 3: the climb's two runner-ups are candidates too - the best it met at
    # another N first (N = 5 or 7: the planted loss 1), distinct, each loss its own
    s3 = dataclasses.replace(s, certify_top=3)
    chosen, _ = opt._discrete_candidates(problem, fake, s3, starts, N, np.zeros((2, 3, 2)),
                                         final, ["a", "b"], 3, 10, False, local_starts=1)
    runners = [c for c in chosen if "runner-up" in c[5]]
    assert [c[5].split("(its ")[1] for c in runners] == ["runner-up #1)", "runner-up #2)"]
    assert runners[0][1][:2] == ((3, 5), (1, 7)) and runners[0][1][2] in (5, 7)
    assert runners[0][0] == pytest.approx(1.0) and runners[1][0] >= 1.0
    assert len({c[1] for c in chosen}) == len(chosen)
    assert chosen[0][0] < 1e-9 and "runner-up" not in chosen[0][5]


def test_random_layouts_are_distinct_seeded_and_all_when_few():
    """Reference: itertools' enumeration of the layouts (m actuators, then p sensors on
    the remaining elements). Random layouts are distinct, valid, the same for a seed and
    different for another; where there are no more than asked, every layout comes."""
    import itertools

    def every(n_el, m, p):
        return {(a, s) for a in itertools.combinations(range(1, n_el + 1), m)
                for s in itertools.combinations(sorted(set(range(1, n_el + 1)) - set(a)), p)}

    full = every(8, 2, 2)
    got = opt.random_layouts(8, 2, 2, 64, seed=3)
    assert len(got) == len(set(got)) == 64 and set(got) <= full
    assert got == opt.random_layouts(8, 2, 2, 64, seed=3)
    assert got != opt.random_layouts(8, 2, 2, 64, seed=4)
    assert set(opt.random_layouts(5, 1, 2, 64, seed=0)) == every(5, 1, 2)   # 30 <= 64
    # the screen's default is one number, written where --help cannot import it
    from jbeam import cli, limits
    assert cli._SCREEN == limits.OPT_SCREEN == opt.OptimizeSettings().screen
    assert cli._MAX_DESIGNS == limits.MAX_DESIGNS


def test_the_screen_keeps_the_base_and_the_best_screened_layouts(base):
    """With a fake gain solver whose loss is planted (the distance of each layout's
    elements from actuators 1, 2 / sensors 3, 6, the base design's loss set apart), the
    starts are the base design first, then the screen's best ``S - 1`` in order - the
    ranking checked against a NumPy sort of the fake losses - each with its gain, and
    the base's own layout is not screened twice."""
    from jbeam.design.problem import DesignProblem

    problem = DesignProblem.from_config(base)
    l = float(base.beam.length) / base.beam.n_elements
    lp = float(base.patches.length)
    lo, hi = lp / 2, float(base.beam.length) - lp / 2
    target = np.asarray([1, 2, 3, 6])

    def cells(batch):
        c = np.concatenate([np.asarray(batch.actuator), np.asarray(batch.sensor)], axis=1)
        return np.rint((lo + (hi - lo) / (1 + np.exp(-c))) / l + 0.5).astype(int)

    def fake(batch, N):
        e = cells(batch)
        loss = np.sum((e - target) ** 2, axis=1).astype(float)
        K = np.repeat(loss[:, None, None], 3, axis=1)
        return loss, K

    s = opt.OptimizeSettings(starts=4, screen=20, seed=5, exhaustive_max=0)
    params, N, K, origin, solves, summary = opt._screened_starts(problem, fake, 4, 3, 10, s)
    got = cells(params)
    base_cells = cells(jax.tree_util.tree_map(lambda a: a[None], problem.params()))[0]
    np.testing.assert_array_equal(got[0], base_cells)
    base_lay = (tuple(base_cells[:2]), tuple(base_cells[2:]))
    fixed = [lay for lay in opt.structured_layouts(8, 2, 2) if lay != base_lay]
    lays = fixed + [lay for lay in opt.random_layouts(8, 2, 2, 21 + len(fixed), seed=5)
                    if lay != base_lay and lay not in fixed][:20 - len(fixed)]
    ref = sorted(float(np.sum((np.concatenate(lay) - target) ** 2)) for lay in lays)[:3]
    np.testing.assert_allclose(np.sum((got[1:] - target) ** 2, axis=1), ref)
    np.testing.assert_allclose(np.asarray(K)[:, 0, 0], np.sum((got - target) ** 2, axis=1))
    assert list(N) == [int(base.control.N)] * 4 and solves == 21
    assert origin[0] == "the base design" and "#1 of 20 in the screen" in origin[1]
    assert summary["designs"] == 20 and summary["best_loss"] == ref[0]
    # n_max below the base N (jbeam optimize --n-max 4 on N = 10): the screen runs at
    # n_max, where the gains fit (it ran at 10 and broke the gain array's shape)
    _, N4, *_ = opt._screened_starts(problem, fake, 4, 3, 4, s)
    assert list(N4) == [4] * 4


@pytest.fixture(scope="module")
def straight_run(base):
    """Small settings (2 starts from a screen of 4 layouts, 5 steps, N +- 1 trials after
    step 4, no certification) and their uninterrupted run: the reference of every resume
    test."""
    s = opt.OptimizeSettings(starts=2, steps=5, block=2, certify_top=0, local_rounds=0,
                             checkpoint_every=2, n_every=4, exhaustive_max=0, screen=4)
    return s, opt.optimize(base, settings=s, progress=False)


def test_resume_equals_uninterrupted_and_refuses_other_settings(base, straight_run,
                                                                 tmp_path):
    """Stop after 3 steps, resume: the same history as a straight run; a checkpoint of
    other settings is refused; a corrupt one is one clear error."""
    s, straight = straight_run
    with pytest.raises(opt.InterruptedRun, match="--resume"):
        opt.optimize(base, settings=s, out=tmp_path, progress=False, _stop_after=3)
    resumed = opt.optimize(base, settings=s, out=tmp_path, resume=True, progress=False)
    np.testing.assert_allclose(resumed.history, straight.history, rtol=1e-10)
    assert json.loads((tmp_path / "checkpoint.json").read_text())["step"] == 5
    with pytest.raises(JBeamError, match="different configuration"):
        opt.optimize(base, settings=dataclasses.replace(s, seed=1), out=tmp_path,
                     resume=True, progress=False)
    (tmp_path / "checkpoint.npz").write_bytes(b"not a zip")
    with pytest.raises(JBeamError, match="corrupt"):
        opt.optimize(base, settings=s, out=tmp_path, resume=True, progress=False)


def test_a_signal_mid_step_checkpoints_the_finished_step_and_resume_is_exact(
        base, straight_run, tmp_path, monkeypatch):
    """Reference: an uninterrupted run. SIGINT or SIGTERM delivered inside a step (in
    the loss evaluation of step 2, and among the N +- 1 trials after step 4) stops the
    run at the end of that step with InterruptedRun(signum); the checkpoint is of that
    finished step, and resuming reaches the uninterrupted history exactly."""
    import os
    import signal

    sigint_before = signal.getsignal(signal.SIGINT)    # SIG_IGN under a background shell
    s, straight = straight_run
    real = opt.envelope_evaluator
    for k, (signum, at_call) in enumerate([(signal.SIGINT, 2), (signal.SIGTERM, 6)]):
        calls = []

        def counting(*a, **kw):
            f = real(*a, **kw)

            def g(*args, **kws):
                calls.append(1)
                if len(calls) == at_call:
                    os.kill(os.getpid(), signum)
                return f(*args, **kws)
            return g

        monkeypatch.setattr(opt, "envelope_evaluator", counting)
        out = tmp_path / f"run{k}"
        with pytest.raises(opt.InterruptedRun) as info:
            opt.optimize(base, settings=s, out=out, progress=False)
        assert info.value.signum == signum
        step = json.loads((out / "checkpoint.json").read_text())["step"]
        assert 1 <= step <= s.steps and np.isnan(np.load(out / "checkpoint.npz")[
            "history"][:, step:]).all()
        monkeypatch.setattr(opt, "envelope_evaluator", real)
        resumed = opt.optimize(base, settings=s, out=out, resume=True, progress=False)
        np.testing.assert_allclose(resumed.history, straight.history, rtol=1e-12)
    assert signal.getsignal(signal.SIGINT) is sigint_before                 # restored


@pytest.mark.slow
@pytest.mark.timeout(900)
def test_optimize_cli_exports_a_controller_that_design_rebuilds(tmp_path):
    """jbeam optimize (tiny budget) writes optimize.json with the certified controller
    and best.toml; jbeam design --config best.toml rebuilds the same K (the other tool's
    view: K loaded from controller.json gives the spectral radius jbeam reports)."""
    from jbeam.cli import main
    from jbeam.io.interop import load_controller

    out = tmp_path / "opt"
    assert main(["optimize", "--out", str(out), "--steps", "4", "--starts", "2",
                 "--n-max", "4", "--no-exhaustive"]) == 0
    res = json.loads((out / "optimize.json").read_text())
    best = res["best"]
    for key in ("layout", "tau_s", "Delta_s", "N", "K_blocks_V_per_V", "G", "poles",
                "units", "conventions", "certificate"):
        assert key in best
    # a candidate over the voltage limit (or otherwise uncertified) is never the answer
    assert best["certificate"]["certified"]
    assert max(best["certificate"]["peak_voltage_V"]) <= best["certificate"]["voltage_limit_V"]
    assert min(c["loss"] for c in res["candidates"] if c["certified"]) == \
        best["certificate"]["loss"]
    for png in ("optimize_history.png", "optimize_layout.png", "optimize_response.png"):
        assert (out / png).stat().st_size > 10_000
    status = main(["design", "--config", str(out / "best.toml"), "--out", str(tmp_path / "d")])
    assert status == 0
    ctl = load_controller(tmp_path / "d" / "controller.json")
    np.testing.assert_allclose(ctl.K_blocks, np.asarray(best["K_blocks_V_per_V"]),
                               rtol=1e-6, atol=1e-9 * np.abs(ctl.K_blocks).max())
    plant = np.load(tmp_path / "d" / "plant.npz")
    M = plant["Phi_tau"] + plant["Gamma_N"] @ ctl.K @ plant["C"]
    rho = np.max(np.abs(np.linalg.eigvals(M)))
    assert abs(rho - ctl.certificate["rho_reduced"]) < 1e-9


def test_voltage_limited_lqr_floor_fits_the_limit_and_sits_above_the_lqr_bound():
    """The default problem at the best layout: the raised-weight LQR's worst-phase peak
    is at the limit (a 5 % smaller weight exceeds it: the bisection is tight), its cost
    lies above the unconstrained Riccati optimum, and at weight 1 its Lyapunov-evaluated
    cost equals that optimum (SciPy's DARE against SciPy's Lyapunov solve)."""
    from jbeam.config import Patches, default_config
    from jbeam.design.references import _lqr_weights, voltage_limited_lqr_bound

    cfg = default_config()
    l = float(cfg.beam.length) / cfg.beam.n_elements
    cfg = dataclasses.replace(cfg, patches=Patches(np.array([0.5, 1.5]) * l,
                                                   np.array([2.5, 5.5]) * l, l, 0.0))
    w = calibrated_weights(cfg)
    ss = build_state_space(cfg)
    vl = voltage_limited_lqr_bound(ss, 4e-3, 10, w, phases=16, bisections=12)
    V = float(w.voltage_limit)
    assert vl["scale"] > 1 and vl["peak_voltage_V"] <= V
    assert vl["cost"] > vl["unlimited"] > 0
    Phi, Gam, Q, S, R = _lqr_weights(ss, 4e-3, 10, w)
    from jbeam.control.arrival import arrival_states, tap_state

    x_d = tap_state(ss.omega, ss.zeta, ss.E, float(w.r0), float(w.tap_duration))
    starts = np.asarray(arrival_states(ss.omega, ss.zeta, x_d, 4e-3 / 10, 16))
    c = vl["scale"] / 1.05
    P = sl.solve_discrete_are(Phi, Gam, Q, c * R, s=S)
    F = np.linalg.solve(c * R + Gam.T @ P @ Gam, Gam.T @ P @ Phi + S.T)
    assert phase_peaks(Phi - Gam @ F, -F[None], starts).max() > V
    P1 = sl.solve_discrete_are(Phi, Gam, Q, R, s=S)
    F1 = np.linalg.solve(R + Gam.T @ P1 @ Gam, Gam.T @ P1 @ Phi + S.T)
    M1 = Phi - Gam @ F1
    P1_lyap = sl.solve_discrete_lyapunov(M1.T, Q - S @ F1 - F1.T @ S.T + F1.T @ R @ F1)
    np.testing.assert_allclose(P1_lyap, P1, rtol=1e-7, atol=1e-9 * np.abs(P1).max())


class _PlantedProblem:
    """A stand-in for DesignProblem in the brute force: 20 layouts, a known loss per
    layout, and a counter of the layouts solved (a planted interruption after ``stop``)."""

    class base:                                             # noqa: N801 - as Config reads
        class control:                                      # noqa: N801
            tau = 0.004

    def __init__(self, stop=None):
        self.solved, self.stop = 0, stop
        self._layouts = [((a,), (a + 1,)) for a in range(20)]

    def layouts(self):
        return self._layouts

    def params(self):
        return jnp.zeros(2)

    def at_layout(self, p0, a, s):
        return p0 + jnp.asarray([a[0], s[0]], dtype=float)

    def solve(self, part, N, stages=None, block=8):
        if self.stop is not None and self.solved >= self.stop:
            raise KeyboardInterrupt
        self.solved += len(N)
        a = np.asarray(part)[:, 0]
        return (a - 7.0) ** 2, np.stack([np.full((2, 2), x) for x in a])


def test_an_interrupted_brute_force_continues_from_its_finished_chunks(tmp_path):
    """Reference: the uninterrupted brute force of a planted problem. Interrupted after
    its first chunk (16 layouts), it says where the finished layouts are, the partial
    file holds those and ``--resume`` accepts it; the rerun solves only the 4 left and
    returns the same ranking, losses and gains; another run's key, or a corrupt file, is
    not trusted (recomputed)."""
    straight = opt.brute_force(_PlantedProblem(), 10, block=2)
    path = tmp_path / opt.BRUTE_FORCE_FILE
    with pytest.raises(ConfigError, match="--resume: no checkpoint"):
        opt.check_checkpoint_files(tmp_path)         # nothing to continue yet
    with pytest.raises(opt.InterruptedRun, match=r"brute force at 16/20 layouts; the 16 "
                       r"finished layouts are in .*brute_force.npz"):
        opt.brute_force(_PlantedProblem(stop=16), 10, block=2, partial=path, key="run")
    with np.load(path) as z:
        assert int(z["done"]) == 16 and str(z["key"]) == "run"
    opt.check_checkpoint_files(tmp_path)             # --resume continues the brute force
    again = _PlantedProblem()
    res = opt.brute_force(again, 10, block=2, partial=path, key="run")
    assert again.solved == 4
    assert res["layouts"] == straight["layouts"] and res["layouts"][0] == ((7,), (8,))
    np.testing.assert_array_equal(res["losses"], straight["losses"])
    np.testing.assert_array_equal(res["K"], straight["K"])
    other = _PlantedProblem()
    opt.brute_force(other, 10, block=2, partial=path, key="another run")
    assert other.solved == 20
    path.write_bytes(b"not a zip")
    spoilt = _PlantedProblem()
    assert opt.brute_force(spoilt, 10, block=2, partial=path, key="run")["layouts"] == \
        straight["layouts"] and spoilt.solved == 20


def test_each_candidate_is_written_as_certified_and_said_with_its_reason(
        paper_certified, tmp_path, capsys):
    """Reference: the CertifiedDesign itself (the paper's design, not certified: its
    reasons are the certificate's). Certification of the candidates appends each one to
    certified.jsonl the moment it is done (layout, tau, N, gain, verdict, reasons, the
    run's key), and the screen's "not certified" line carries the first reason and names
    the candidate's centres, tau and N."""
    cd = paper_certified
    assert not cd.certified and cd.reasons

    class Planted:
        lmi_route = False

        def deployed(self, cfg):
            return cfg

        def certify(self, cfg, K=None, **kw):
            return cd

    cfg = cd.config
    chosen = [(0.5, ("a",), 0, cfg, np.asarray(cd.K), "planted stage")]
    settings = opt.OptimizeSettings(certify_top=1, recertify_winner=False)
    for _ in range(2):
        opt._certify_candidates(Planted(), chosen, settings, True, out=tmp_path,
                                run_key="h1")
    rows = [json.loads(line) for line in
            (tmp_path / opt.CERTIFIED_FILE).read_text().splitlines()]
    assert len(rows) == 2 and rows[0]["run"] == "h1" and rows[0]["stage"] == "planted stage"
    assert rows[0]["certified"] is False and rows[0]["reasons"] == list(cd.reasons)
    np.testing.assert_array_equal(np.asarray(rows[0]["K_V_per_V"]), np.asarray(cd.K))
    assert rows[0]["tau_s"] == float(cfg.control.tau) and rows[0]["N"] == int(cfg.control.N)
    err = capsys.readouterr().err
    assert f"not certified: {cd.reasons[0]}" in err
    assert f"actuators at {1e3 * float(cfg.patches.actuator_centres[0]):.4g}" in err


def test_continuous_candidates_are_snapped_with_edges_on_the_mesh():
    """Reference: the mesh's element boundaries (k L / n_el). On 64 elements of the
    0.2 m beam (3.125 mm) with 25 mm patches (8 elements) every snapped patch starts and
    ends on a boundary, none overlaps (touching allowed), all lie on the beam, a patch far
    from the others moves by at most half an element, and the certified candidate's
    edges are sharp (smoothing 0); a patch of 2.5 elements, or patches that cannot fit,
    are not snapped (None)."""
    from jbeam.config import check_patch_layout

    L, n, lp = 0.2, 64, 0.025
    c = np.array([0.0327, 0.0644, 0.1501, 0.1502, 0.19])
    got = opt.snap_to_mesh(c, lp, n, L)
    l = L / n
    edges = np.concatenate([got - lp / 2, got + lp / 2]) / l
    np.testing.assert_allclose(edges, np.round(edges), atol=1e-9)
    assert got.min() - lp / 2 >= -1e-12 and got.max() + lp / 2 <= L + 1e-12
    s = np.sort(got)
    assert np.all(np.diff(s) >= lp - 1e-12)
    assert abs(got[0] - c[0]) <= l / 2 + 1e-12 and abs(got[1] - c[1]) <= l / 2 + 1e-12
    assert opt.snap_to_mesh(c, 2.5 * l, n, L) is None
    assert opt.snap_to_mesh(np.linspace(0.01, 0.19, 9), lp, n, L) is None
    cfg = config_from_dict({"beam": {"n_elements": n},
                            "patches": {"actuator_centres": [0.0327, 0.0644],
                                        "sensor_centres": [0.1501, 0.185], "length": lp}})
    cfg = dataclasses.replace(cfg, patches=dataclasses.replace(cfg.patches, smoothing=0.2))
    snapped, stage = opt._on_the_mesh(cfg, "start")
    assert stage == "start -> edges on the mesh" and snapped.patches.smoothing == 0.0
    centres = np.concatenate([snapped.patches.actuator_centres, snapped.patches.sensor_centres])
    check_patch_layout(L, snapped.patches.actuator_centres, snapped.patches.sensor_centres, lp)
    left = (centres - lp / 2) / l
    np.testing.assert_allclose(left, np.round(left), atol=1e-9)


def test_the_layout_grid_of_a_fine_mesh_is_its_patch_long_cells():
    """Reference: the cells written by hand. The paper's 0.2 m beam with 25 mm patches
    divides into 8 cells, each 8 elements of a 64-element mesh: the brute force's
    layouts are the 420 of 8 cells (as on the 8-element beam), a layout's centres are
    the cells' mid-points, its patch edges lie on element boundaries, and the time
    estimate counts them; no grid where the patch is no whole fraction of the beam or
    a cell no whole number of elements (0), and the layout calls then say why."""
    from jbeam.config import layout_cells
    from jbeam.design.problem import DesignProblem
    from jbeam.limits import brute_force_layouts

    cfg = config_from_dict({"beam": {"n_elements": 64},
                            "patches": {"actuator_centres": [0.0375, 0.0875],
                                        "sensor_centres": [0.1375, 0.1875],
                                        "length": 0.025}})
    pr = DesignProblem.from_config(cfg)
    assert pr.cells == 8 and not pr.element_sized
    assert len(pr.layouts()) == 420 and brute_force_layouts(cfg) == 420
    got = pr.layout([1, 2], [3, 6])
    np.testing.assert_array_equal(got.patches.actuator_centres, [0.0125, 0.0375])
    np.testing.assert_array_equal(got.patches.sensor_centres, [0.0625, 0.1375])
    left = (np.asarray(got.patches.centres) - 0.0125) / (0.2 / 64)
    np.testing.assert_allclose(left, np.round(left), atol=1e-9)
    dec = pr.config(pr.at_layout(pr.params(), [1, 2], [3, 6]))
    np.testing.assert_allclose(dec.patches.centres, got.patches.centres, atol=1e-12)
    assert layout_cells(cfg.beam, 0.2 / 40) == 0          # 40 cells on 64 elements
    assert layout_cells(cfg.beam, 0.03) == 0              # not a whole fraction
    assert layout_cells(dataclasses.replace(cfg.beam, n_elements=40), 0.005) == 40
    odd = DesignProblem.from_config(dataclasses.replace(
        cfg, patches=dataclasses.replace(cfg.patches, length=0.03,
                                         sensor_centres=np.asarray([0.1375, 0.18]))))
    assert odd.cells == 0 and brute_force_layouts(odd.base) == 0
    with pytest.raises(ValueError, match="patch length 0.03 m .* no discrete layout grid"):
        odd.layouts()


def test_the_gradient_moves_the_centres_unless_every_layout_was_seen(base):
    """The rule written out: patches whose every layout of the layout grid the brute
    force has seen (elements, or 25 mm cells on 64 elements) keep their layout in the
    gradient phase (the local search moves them); with only a random screen (a beam too
    large to enumerate, or no grid) they move their centres."""
    from jbeam.design.problem import DesignProblem

    pr = DesignProblem.from_config(base)
    assert pr.element_sized
    assert not opt.trains_centres(pr, {"kind": "exhaustive"})
    assert opt.trains_centres(pr, {"kind": "random"}) and opt.trains_centres(pr, None)
    fine = DesignProblem.from_config(config_from_dict(
        {"beam": {"n_elements": 64}, "patches": {"actuator_centres": [0.0375, 0.0875],
                                                 "sensor_centres": [0.1375, 0.1875],
                                                 "length": 0.025}}))
    assert not opt.trains_centres(fine, {"kind": "exhaustive"})
    assert opt.trains_centres(fine, {"kind": "random"})
    assert opt._trained_words(True) == "centres, tau, N" and opt._trained_words(False) \
        == "tau, N"


def test_overwrite_starts_afresh(tmp_path):
    """Reference: the files themselves. ``--overwrite`` removes the earlier run's
    checkpoint, brute-force chunks and certified.jsonl (a brute force of the same run
    would otherwise continue from its chunks) and leaves the rest of the folder."""
    import argparse

    from jbeam.cli import _check_checkpoint_use

    names = ("checkpoint.json", "checkpoint.npz", opt.BRUTE_FORCE_FILE, opt.CERTIFIED_FILE,
             "notes.txt")
    for name in names:
        (tmp_path / name).write_text("x")
    _check_checkpoint_use(argparse.Namespace(resume=False, overwrite=True, out=str(tmp_path)))
    assert sorted(p.name for p in tmp_path.iterdir()) == ["notes.txt"]


def test_the_cli_defaults_are_the_optimizer_settings_defaults():
    """``jbeam optimize``'s --steps and --starts defaults (and --screen's) are
    OptimizeSettings' own, so the CLI and the library run the same optimizer, and the
    time estimate's defaults are the same."""
    import inspect

    from jbeam.cli import _build_parser
    from jbeam.limits import optimize_seconds

    args = _build_parser().parse_args(["optimize"])
    d = opt.OptimizeSettings()
    assert (args.steps, args.starts, args.screen) == (d.steps, d.starts, d.screen)
    sig = inspect.signature(optimize_seconds).parameters
    assert (sig["steps"].default, sig["starts"].default) == (d.steps, d.starts)
