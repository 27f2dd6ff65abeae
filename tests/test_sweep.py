"""Batched sweeps: one encoder/decoder pair, vmap = loop, chunking, sharding over 4 host
devices, feasibility flags and ranking, progress, certification through ``certify``.

References: the objective's own decoder (round trip), a jitted per-design Python loop,
the unsharded run, hand-built cases with known flags, and the serial ``certify``.
"""

import concurrent.futures
import dataclasses
import json
import os
import subprocess
import sys

import jax
import numpy as np
import pytest

from jbeam.config import paper_config
from jbeam.design.objective import (
    calibrated_weights,
    config_from_params,
    decode,
    default_space,
    design_loss,
    encode,
    params_from_config,
)
from jbeam.model.statespace import build_state_space
from jbeam.search.sweep import (
    _certify_one,
    _host_config,
    batch_evaluator,
    certify_designs,
    evaluate_designs,
    feasibility_flags,
    random_designs,
    run_sweep,
)

CHUNK = 8


@pytest.fixture(scope="module")
def setup():
    """The paper's configuration, its weights and space, and one evaluator on the
    surrogate-gain route (light: the machinery tests) compiled for chunks of ``CHUNK``
    designs that the tests below (the CLI's included) reuse."""
    base = paper_config()
    w = calibrated_weights(base)
    space = default_space(base)
    P = random_designs(base, CHUNK, seed=0, space=space)
    f = batch_evaluator(base, w, space=space, gain="surrogate").lower(P).compile()
    return base, w, space, f


def test_encode_decode_round_trip():
    """encode -> decode returns the configured centres, tau, damping and ratios, and
    config_from_params the configured damping targets; params_from_config encodes the
    same (one encoder/decoder pair)."""
    base = paper_config()
    ctrl = dataclasses.replace(base.control, target_damping=np.array([0.1, 0.3, 0.5]),
                               tau=3e-3)
    patches = dataclasses.replace(base.patches, actuator_centres=np.array([0.04, 0.09]),
                                  sensor_centres=np.array([0.13, 0.17]))
    cfg = dataclasses.replace(base, control=ctrl, patches=patches)
    space = default_space(base)                      # tau in [1, 8] ms
    zo = np.asarray(build_state_space(cfg).zeta)
    zt = np.asarray(ctrl.target_damping)
    frac = (zt - zo) / (1 - zo)
    ratio = np.array([1.2, 0.8, 1.0])
    act, sen = cfg.patches.actuator_centres, cfg.patches.sensor_centres
    P = encode(act, sen, 3e-3, frac, cfg, space, frequency_ratio=ratio)
    patches, tau, frac_back, ratio_back = decode(P, cfg, space)
    np.testing.assert_allclose(float(tau), 3e-3, rtol=1e-12)
    np.testing.assert_allclose(patches.actuator_centres, act, rtol=1e-12)
    np.testing.assert_allclose(patches.sensor_centres, sen, rtol=1e-12)
    np.testing.assert_allclose(frac_back, frac, rtol=1e-10)
    np.testing.assert_allclose(ratio_back, ratio, rtol=1e-10)
    back = config_from_params(P, cfg, space)
    np.testing.assert_allclose(float(back.control.tau), 3e-3, rtol=1e-12)
    np.testing.assert_allclose(back.control.target_damping, zt, rtol=1e-9)
    ref = params_from_config(cfg, space)                   # the config's own encoder
    np.testing.assert_allclose(ref.log_tau, P.log_tau, rtol=1e-12)
    np.testing.assert_allclose(ref.actuator, P.actuator, rtol=1e-12)
    np.testing.assert_allclose(ref.damping, P.damping, rtol=1e-9)
    edge = encode(base.patches.actuator_centres, base.patches.sensor_centres, 8e-3, frac,
                  base, space)                   # 0.1875 m and tau_max: on the bounds
    assert all(np.all(np.isfinite(a)) for a in jax.tree_util.tree_leaves(edge))
    np.testing.assert_allclose(decode(edge, base, space)[0].sensor_centres[1], 0.1875,
                               rtol=1e-5)


def test_random_designs_decode_to_the_configured_tau():
    """Regression: random_designs stored log(tau) where decode expects a logit, so every
    design ran at 1.008 ms instead of 4 ms. Batched decode gives tau, the damping
    fractions in damping_range and centres inside the beam."""
    base = paper_config()
    space = default_space(base)
    P = random_designs(base, 50, seed=2, space=space, damping_range=(0.1, 0.2))
    patches, tau, frac, _ = decode(P, base, space)
    np.testing.assert_allclose(np.asarray(tau), float(base.control.tau), rtol=1e-12)
    assert np.all((frac >= 0.1) & (frac <= 0.2))
    lo, hi = base.patches.length / 2, base.beam.length - base.patches.length / 2
    c = np.concatenate([patches.actuator_centres, patches.sensor_centres], axis=1)
    assert c.shape == (50, 4) and np.all((c > lo) & (c < hi))
    with pytest.raises(ValueError, match="damping_range"):
        random_designs(base, 2, damping_range=(0.0, 0.5))


def test_random_designs_are_buildable_reproducible_and_refuse_what_cannot_fit():
    """Every drawn layout of a batch of 256 fits on the beam without overlap by the
    library's own geometry check (jbeam.config.check_patch_layout, touching allowed) and
    by the sweep's own flag; a seed gives the same draw, another seed another; patches
    that cannot fit on the beam (4 x 60 mm, or 4 x 50 mm exactly filling the 0.2 m
    beam, which the encoding's 1e-6 clip cannot hold) raise a ConfigError naming
    [patches].length; just below the limit the draw works."""
    from jbeam.config import check_patch_layout
    from jbeam.errors import ConfigError
    from jbeam.search.sweep import how_drawn

    base = paper_config()                        # 2 + 2 patches of 25 mm on 0.2 m
    space = default_space(base)
    P = random_designs(base, 256, seed=8, space=space)
    patches = decode(P, base, space)[0]
    act, sen = np.asarray(patches.actuator_centres), np.asarray(patches.sensor_centres)
    assert act.shape == (256, 2) and sen.shape == (256, 2)
    for a, s in zip(act, sen):
        check_patch_layout(base.beam.length, a, s, base.patches.length)   # raises
    ones = {k: np.ones(256) for k in ("peak_u", "rho", "loss")}
    flags = feasibility_flags({**ones, "rho": np.full(256, 0.5)},
                              {"actuator_centres": act, "sensor_centres": sen}, base)
    assert not any("overlap" in f for f in flags)
    c = np.sort(np.concatenate([act, sen], axis=1), axis=1)
    assert np.min(np.diff(c, axis=1)) >= float(base.patches.length)
    assert len({tuple(np.argsort(r)) for r in np.concatenate([act, sen], axis=1)}) == 24
    again = random_designs(base, 256, seed=8, space=space)
    other = random_designs(base, 256, seed=9, space=space)
    for x, y in zip(jax.tree_util.tree_leaves(P), jax.tree_util.tree_leaves(again)):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))
    for key in ("actuator", "sensor", "damping"):          # tau is the configured one
        assert not np.allclose(getattr(P, key), getattr(other, key))
    assert "without overlap" in how_drawn(base) and "25 mm" in how_drawn(base)

    def sized(length):
        return dataclasses.replace(base, patches=dataclasses.replace(
            base.patches, length=length, actuator_centres=np.array([0.04, 0.08]),
            sensor_centres=np.array([0.12, 0.16])))

    for length in (0.06, 0.05):
        with pytest.raises(ConfigError, match=r"\[patches\]\.length = 0\.0[56] m.*at most"):
            random_designs(sized(length), 4, seed=0, space=space)
    tight = sized(0.0499)
    patches = decode(random_designs(tight, 16, seed=0, space=space), tight, space)[0]
    for a, s in zip(np.asarray(patches.actuator_centres), np.asarray(patches.sensor_centres)):
        check_patch_layout(tight.beam.length, a, s, tight.patches.length)


def test_sweep_designs_run_at_the_configured_tau(setup):
    """What the compiled sweep evaluates (the loss's own decoded tau) is the configured
    tau, and vmap equals a Python loop of the jitted single-design loss from the same
    eigensolver warm start (``reference_start``, which the evaluator passes)."""
    base, w, space, f = setup
    P = random_designs(base, 5, seed=3, space=space)
    batched = evaluate_designs(P, base, w, chunk_size=CHUNK, evaluator=f,   # padded
                               gain="surrogate")
    np.testing.assert_allclose(batched["tau"], float(base.control.tau), rtol=1e-12)
    assert np.all(np.isfinite(batched["loss"]))            # else the comparison is vacuous
    from jbeam.model.modal import reference_start

    start = reference_start(base)
    single = jax.jit(lambda p: design_loss(p, base, w, space=space, modal_start=start)[1])
    for i in (0, 4):
        one = single(jax.tree_util.tree_map(lambda a: a[i], P))
        for key in ("loss", "tip", "effort", "rho", "peak_u"):
            np.testing.assert_allclose(batched[key][i], one[key], rtol=1e-10, atol=0)


def test_chunking_equals_one_batch_and_progress(setup, capsys):
    """Three chunks (8 + 8 + 4 padded) equal one chunk per design group; the live bar on
    stderr counts the chunks."""
    base, w, space, f = setup
    P = random_designs(base, 20, seed=4, space=space)
    chunks = evaluate_designs(P, base, w, chunk_size=CHUNK, evaluator=f, progress=True,
                              gain="surrogate")
    err = capsys.readouterr().err
    assert "chunk 3/3" in err and "20/20 designs" in err and "designs/s" in err
    assert "chunk 1/3" in err and "ETA" in err
    first = evaluate_designs(jax.tree_util.tree_map(lambda a: a[8:16], P), base, w,
                             chunk_size=CHUNK, evaluator=f, gain="surrogate")
    for key in first:
        np.testing.assert_allclose(chunks[key][8:16], first[key], rtol=1e-12, atol=0)
    assert chunks["loss"].shape == (20,)


def test_threads_do_not_change_the_results(setup, capsys):
    """Three chunks on three host threads at once equal the same chunks one after the
    other, bit for bit, in order; the bar still counts every chunk. Reference: the
    sequential evaluation (threads=1)."""
    base, w, space, f = setup
    P = random_designs(base, 20, seed=6, space=space)
    one = evaluate_designs(P, base, w, chunk_size=CHUNK, evaluator=f, gain="surrogate",
                           threads=1)
    three = evaluate_designs(P, base, w, chunk_size=CHUNK, evaluator=f, gain="surrogate",
                             threads=3, progress=True)
    assert "chunk 3/3" in capsys.readouterr().err
    assert np.all(np.isfinite(one["loss"]))
    for key in one:
        np.testing.assert_array_equal(three[key], one[key])
    for bad in (0, -1, 1.5, True):
        with pytest.raises(ValueError, match=r"threads=.*integer >= 1"):
            evaluate_designs(P, base, w, chunk_size=CHUNK, evaluator=f,
                             gain="surrogate", threads=bad)
    np.testing.assert_array_equal(
        evaluate_designs(P, base, w, chunk_size=CHUNK, evaluator=f, gain="surrogate",
                         threads=np.int64(2))["loss"], one["loss"])


def test_threads_are_refused_where_devices_already_run_in_parallel(monkeypatch):
    """Several host threads would issue the sharding / gather collectives in a different
    order on each process: more than one is refused with several devices (default 1)."""
    from jbeam.search.sweep import _threads, default_threads

    monkeypatch.setattr(jax, "device_count", lambda: 2)
    assert default_threads() == 1 and _threads(None) == 1 and _threads(1) == 1
    with pytest.raises(ValueError, match=r"threads=2: host threads are for a one-device"):
        _threads(2)


def test_default_threads_are_the_cores_on_one_cpu_device():
    """One host thread per usable core on the one-device CPU backend this suite runs
    on (reference: os.sched_getaffinity), and the per-call split spreads a batch over
    them."""
    from jbeam.search.sweep import _per_call, default_threads

    cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count()
    assert default_threads() == (cores if jax.device_count() == 1 else 1)
    assert _per_call(1024, 1024, 2) == 512 and _per_call(5, 1024, 2) == 3
    assert _per_call(1, 1024, 4) == 1 and _per_call(4096, 1024, 3) == 342


def test_feasibility_flags_by_hand():
    """Hand-built designs with known faults: overlap (actuator/sensor, two actuators),
    peak voltage over the limit (200 V), rho >= 1, NaN, a meaningless -inf peak."""
    base = paper_config()                                   # l_p = 25 mm, 200 V
    ok_a, ok_s = [0.04, 0.10], [0.16, 0.22]
    act = np.array([ok_a, [0.04, 0.10], [0.04, 0.06], ok_a, ok_a, ok_a])
    sen = np.array([ok_s, [0.11, 0.22], ok_s, ok_s, ok_s, ok_s])
    act, sen = np.vstack([act, [ok_a]]), np.vstack([sen, [ok_s]])
    terms = {"peak_u": np.array([150.0, 150.0, 150.0, 4.6e3, 150.0, np.nan, -np.inf]),
             "rho": np.array([0.9, 0.9, 0.9, 0.9, 1.0, np.nan, 0.9]),
             "loss": np.array([0.5, 0.5, 0.5, 0.5, 1e3, np.nan, 0.5])}
    flags = feasibility_flags(terms, {"actuator_centres": act, "sensor_centres": sen}, base)
    assert flags == [[], ["overlap"], ["overlap"], ["voltage"], ["unstable"],
                     ["voltage", "unstable", "non-finite"], ["non-finite"]]


def test_feasibility_flag_full_order():
    """rho_full >= 1 (or infinite) flags the full-order loop; NaN means not checked."""
    base = paper_config()
    act, sen = np.array([[0.04, 0.10]] * 4), np.array([[0.16, 0.22]] * 4)
    terms = {"peak_u": np.full(4, 150.0), "rho": np.full(4, 0.9), "loss": np.full(4, 0.5),
             "rho_full": np.array([0.95, 1.0, np.inf, np.nan])}
    flags = feasibility_flags(terms, {"actuator_centres": act, "sensor_centres": sen}, base)
    assert flags == [[], ["unstable-full"], ["unstable-full"], []]


def _any_timing(base):
    return dataclasses.replace(base, disturbance_timing="any")


@pytest.mark.timeout(600)
def test_lmi_sweep_ranks_by_the_certified_cost(capsys):
    """[control] gain = "lmi" on the phase-averaged cost: the sweep's best design's cost
    is the value jbeam.design.certify.certify reports for it (the same LMI gain, the
    same cost); certify_top certifies it through an executor; live progress for the LMI
    and certification stages on stderr; the full-order flag agrees with certify."""
    from jbeam.design.certify import certify

    base = _any_timing(paper_config())
    assert base.control.gain == "lmi" and base.disturbance_timing == "any"
    w = calibrated_weights(base)
    space = default_space(base)
    with concurrent.futures.ThreadPoolExecutor(max_workers=1) as pool:
        res = run_sweep(base, 6, seed=2, weights=w, chunk_size=CHUNK, top=6, space=space,
                        certify_top=1, executor=pool, progress=True)
    err = capsys.readouterr().err
    assert "LMI gains:" in err and "6/6 designs" in err and "designs/s" in err
    assert "certification:" in err and "1/1 designs" in err
    # captured stderr is not a terminal: the compile line ends before the compilation,
    # so a reader of whole lines (a pipe, a log) sees it while it runs, not after
    lines = err.splitlines()
    at = next(i for i, ln in enumerate(lines) if ln.startswith("compiling the pipeline"))
    assert lines[at].endswith("...") and lines[at + 1].startswith("compiled in ")
    assert res["gain"] == "lmi" and res["timing"] == "any"
    best = res["best"]
    assert np.isfinite(best["cost"]) and best["rho"] < 1     # a real number to compare
    P = random_designs(base, 6, seed=2, space=space)
    direct = certify(_host_config(P, best["index"], base, space), w)
    assert direct.gain == "lmi" and direct.certificate is not None
    assert best["cost"] == pytest.approx(direct.loss, rel=1e-8)
    assert best["certified_cost"] == pytest.approx(direct.loss, rel=1e-12)
    assert best["certified"] == direct.certified
    assert best["certify_reasons"] == list(direct.reasons)
    # the full-order smooth bound against certify's spectral radius of the same loop
    assert (best["rho_full"] >= 1) == (not direct.certificate.rho_full < 1)
    assert best["rho_full"] >= direct.certificate.rho_full * (1 - 1e-9)
    # the sweep's peak (32 phases, 24 periods) is a lower bound of certify's (256, all)
    assert best["peak_u_V"] <= max(direct.certificate.peak_voltage) * (1 + 1e-9)
    for r in res["top"]:
        assert ("unstable-full" in r["flags"]) == (r["rho_full"] >= 1)


@pytest.mark.slow
@pytest.mark.timeout(900)
def test_optimal_sweep_cost_equals_certify_gain():
    """[control] gain = "optimal" (the default problem): each design's K is optimized on
    the phase-averaged cost in the batch; the best design's cost is certification's value
    of that gain on the same model of the tap (jbeam.design.certify.certify_gain's terms:
    SPEC §16's quadratic + overlap + barrier), within 1 % of the certified cost (which
    follows the tap through the loop, SPEC §17: 0.4794 against the sweep's 0.4820 here),
    and K is a descent from the open loop (cost below K = 0's, which is 1 +
    overlap/barrier)."""
    from jbeam.config import default_config
    from jbeam.design.certify import certify_gain
    from jbeam.model.statespace import build_model, full_order_state_space

    base = default_config()
    assert base.control.gain == "optimal" and base.disturbance_timing == "any"
    w = calibrated_weights(base)
    space = default_space(base)
    res = run_sweep(base, 4, seed=3, weights=w, chunk_size=4, top=4, space=space,
                    progress=False)
    assert res["gain"] == "optimal"
    best = res["best"]
    P = random_designs(base, 4, seed=3, space=space)
    cfg = _host_config(P, best["index"], base, space)
    assembly, _, ss = build_model(cfg)
    full = full_order_state_space(cfg, assembly)
    N, m = int(cfg.control.N), cfg.patches.n_actuators
    K = np.asarray(best["K"])[:N * m]
    centres = np.concatenate([cfg.patches.actuator_centres, cfg.patches.sensor_centres])
    cert = certify_gain(ss, full, float(cfg.control.tau), N, K, w, centres=centres,
                        patch_length=cfg.patches.length, design=None)
    t = cert.terms
    assert best["cost"] == pytest.approx(t["quadratic"] + t["overlap"] + t["barrier"],
                                         rel=1e-8)
    assert cert.loss == pytest.approx(best["cost"], rel=1e-2)   # SPEC §17's exact cost
    assert best["quadratic"] < 1.0                            # better than the open loop
    assert (best["rho_full"] >= 1) == (not cert.rho_full < 1)
    assert best["peak_u_V"] <= max(cert.peak_voltage) * (1 + 1e-9)


def test_run_sweep_ranks_feasible_designs_first(setup):
    """Every row says whether it can be built; feasible rows come first, each group by
    loss; the flags agree with the row's own numbers; tau is the configured one."""
    base, w, space, f = setup
    res = run_sweep(base, 16, seed=1, weights=w, chunk_size=CHUNK, top=16, space=space,
                    evaluator=f, progress=False, gain="surrogate")
    rows = res["top"]
    assert len(rows) == 16 and res["best"] == rows[0]
    assert res["n_feasible"] == sum(r["feasible"] for r in rows)
    feas = [r["feasible"] for r in rows]
    assert feas == sorted(feas, reverse=True)
    for group in (True, False):
        costs = [r["cost"] for r in rows if r["feasible"] is group]
        assert costs == sorted(costs)
    lp, V = float(base.patches.length), float(base.voltage_limit)
    tau = float(base.control.tau)
    assert np.all(np.isfinite([r["loss"] for r in rows]))
    for r in rows:
        assert r["tau_s"] == pytest.approx(tau, rel=1e-12)
        assert r["feasible"] == (not r["flags"])
        c = np.array(r["actuator_centres_m"] + r["sensor_centres_m"])
        d = np.abs(c[:, None] - c[None, :])[np.triu_indices(4, 1)]
        assert ("overlap" in r["flags"]) == bool(np.any(d < lp)) == bool(r["overlapping"])
        assert ("voltage" in r["flags"]) == (not r["peak_u_V"] <= V)
        assert ("unstable" in r["flags"]) == (not r["rho"] < 1)
    assert res["tau_s"] == tau and res["voltage_limit_V"] == V


def test_sweep_cli_json(setup, monkeypatch, capsys):
    """``jbeam sweep --json``: the configured tau, feasible/flags on every row, the bar
    on stderr (the command runs on the fixture's configuration and reuses its compiled
    evaluator)."""
    import functools

    import jbeam.cli
    import jbeam.search.sweep
    from jbeam.cli import main

    base, f = setup[0], setup[3]
    tau = float(base.control.tau)
    monkeypatch.setattr(jbeam.cli, "_load", lambda path: base)
    monkeypatch.setattr(jbeam.search.sweep, "run_sweep", functools.partial(
        run_sweep, evaluator=f, chunk_size=CHUNK, gain="surrogate"))
    assert main(["sweep", "--n-designs", "12", "--seed", "1", "--json"]) == 0
    cap = capsys.readouterr()
    res = json.loads(cap.out)
    assert {"n_designs", "n_feasible", "tau_s", "compile_s", "designs_per_s", "best",
            "top"} <= set(res)
    assert res["n_designs"] == 12 and res["designs_per_s"] > 0
    assert "without overlap" in res["drawn"]               # how the designs were drawn
    assert res["tau_s"] == tau == 4e-3                      # the configured 4 ms
    for r in res["top"]:
        assert r["tau_s"] == pytest.approx(tau, rel=1e-12)
        assert isinstance(r["feasible"], bool) and isinstance(r["flags"], list)
    assert "chunk 2/2" in cap.err and "designs/s" in cap.err   # the live bar, on stderr


def test_sweep_cli_table_shows_flags(monkeypatch, capsys):
    """The table prints each row's flags and the feasible count (canned result)."""
    import jbeam.search.sweep
    from jbeam.cli import main

    row = {"rank": 1, "index": 3, "feasible": False, "flags": ["overlap", "voltage"],
           "loss": 0.4, "cost": 0.41, "rho": 0.97, "peak_u_V": 4.6e3, "tip": 0.3, "tau_s": 4e-3,
           "actuator_centres_m": [0.04, 0.1], "sensor_centres_m": [0.105, 0.2],
           "target_damping": [0.1, 0.2, 0.4], "overlapping": ["actuator 2 / sensor 1"]}
    canned = {"n_designs": 10, "n_feasible": 0, "tau_s": 4e-3, "compile_s": 1.0,
              "designs_per_s": 100.0, "best": row, "top": [row], "n_devices": 1,
              "n_threads": 2, "n_processes": 1, "r0": 1e-4, "voltage_limit_V": 200.0,
              "gain": "optimal", "drawn": "layouts drawn without overlap (test)"}
    monkeypatch.setattr(jbeam.search.sweep, "run_sweep", lambda *a, **k: canned)
    assert main(["sweep", "--n-designs", "10"]) == 0
    out = capsys.readouterr().out
    assert "overlap,voltage" in out and "0 of 10" in out and "4 ms" in out
    assert "0.41" in out and "optimal gain" in out and "2 thread(s)" in out
    assert "designs: layouts drawn without overlap (test)" in out


SHARDED = r"""
import jax, json, dataclasses
jax.config.update("jax_enable_x64", True)
import numpy as np
from jbeam.config import paper_config
from jbeam.design.objective import calibrated_weights
from jbeam.search.sweep import evaluate_designs, random_designs
base = paper_config()
w = calibrated_weights(base)
P = random_designs(base, 10, seed=5)
a = evaluate_designs(P, base, w, chunk_size=8, shard=True)
b = evaluate_designs(P, base, w, chunk_size=8, shard=False)
print(json.dumps({"devices": jax.device_count(),
                  "diff": max(float(np.max(np.abs(a[k] - b[k]) / (np.abs(b[k]) + 1e-300)))
                              for k in a)}))
"""


SHARDED_LIGHT = r"""
import jax, json, sys
jax.config.update("jax_enable_x64", True)
sys.path.insert(0, sys.argv[1])
import numpy as np
from test_distributed import fe_designs, fe_evaluator
from jbeam.config import paper_config
from jbeam.search.sweep import evaluate_designs
base = paper_config()
f = fe_evaluator(base)
P = fe_designs(base)                     # 10 designs: chunks of 8, the last one padded
a = evaluate_designs(P, base, None, chunk_size=8, shard=True, evaluator=f)
b = evaluate_designs(P, base, None, chunk_size=8, shard=False, evaluator=f)
print(json.dumps({"devices": jax.device_count(), "n": int(a["loss"].shape[0]),
                  "diff": max(float(np.max(np.abs(a[k] - b[k]) / (np.abs(b[k]) + 1e-300)))
                              for k in a)}))
"""


def _run_sharded(script, *args, xla_defaults: bool = False):
    """``script`` in a fresh process with 4 forced host devices; ``xla_defaults``: at
    XLA's default code generation rather than tests/conftest.py's cheap-compile flags
    (under those the whole pipeline sharded and unsharded differs by 1e-8 relative on
    barrier-dominated designs; the comparison below is at 1e-10)."""
    flags = "" if xla_defaults else os.environ.get("XLA_FLAGS", "")
    env = {**os.environ, "XLA_FLAGS": (flags +
                                       " --xla_force_host_platform_device_count=4").strip()}
    proc = subprocess.run([sys.executable, "-c", script, *args], capture_output=True,
                          text=True, env=env, timeout=280)
    assert proc.returncode == 0, proc.stderr[-3000:]
    return json.loads(proc.stdout.strip().splitlines()[-1])


@pytest.mark.timeout(300)
def test_sharded_equals_unsharded_machinery():
    """In a subprocess with 4 forced host devices, evaluate_designs sharding each chunk
    over the devices (8 rows, 2 per device; the last chunk padded) equals one device, on
    a light per-design function (FE + modes; the whole pipeline is the slow test below)."""
    res = _run_sharded(SHARDED_LIGHT, os.path.dirname(os.path.abspath(__file__)))
    assert res["devices"] == 4 and res["n"] == 10
    assert res["diff"] < 1e-12


@pytest.mark.slow
@pytest.mark.timeout(300)
def test_sharded_equals_unsharded():
    """In a subprocess with 4 forced host devices, the sharded sweep (the whole design
    pipeline per design) equals one device."""
    res = _run_sharded(SHARDED, xla_defaults=True)
    assert res["devices"] == 4
    assert res["diff"] < 1e-10


def _same_certification(a: dict, b: dict):
    """The designs compared here all reach the LMI design step (``ok``), so that their
    numbers, not only their flags, are compared."""
    assert b["ok"], b["reasons"]
    assert a["ok"] == b["ok"] and a["certified"] == b["certified"]
    assert a["reasons"] == b["reasons"]
    assert a["loss"] == pytest.approx(b["loss"], rel=1e-9)
    assert a["norm_K"] == pytest.approx(b["norm_K"], rel=1e-6)
    assert max(a["peak_voltage_V"]) == pytest.approx(max(b["peak_voltage_V"]), rel=1e-6)


@pytest.mark.timeout(300)
def test_certify_designs_goes_through_certify(setup):
    """certify_designs (an executor, the sweep's DesignProblem and _certify_one) against
    certify itself, called here on the design decoded here by config_from_params: the
    verdict, the reasons, the cost, the LMI gain's norm, the cost certificate, the
    full-order spectral radius and the peak voltages."""
    from jbeam.design.certify import certify

    base, w, space, _ = setup
    P = random_designs(base, 1, seed=6, space=space)
    with concurrent.futures.ThreadPoolExecutor(max_workers=1) as pool:
        res = certify_designs(P, base, weights=w, space=space, executor=pool)
    assert len(res) == 1
    got = res[0]
    cfg = config_from_params(jax.tree_util.tree_map(lambda a: a[0], P), base, space)
    cfg = dataclasses.replace(cfg, control=dataclasses.replace(
        cfg.control, tau=float(np.asarray(cfg.control.tau))))
    direct = certify(cfg, w)
    cert = direct.certificate
    assert direct.design is not None and cert is not None   # the numbers exist to compare
    assert got["ok"] and got["certified"] == direct.certified
    assert got["reasons"] == list(direct.reasons)
    assert got["loss"] == pytest.approx(direct.loss, rel=1e-9)
    assert got["norm_K"] == pytest.approx(float(direct.design.lmi.norm_K), rel=1e-6)
    assert cert.quadratic_bound is not None
    assert got["quadratic_bound"] == pytest.approx(cert.quadratic_bound, rel=1e-6)
    assert got["rho_full_order"] == pytest.approx(cert.rho_full, rel=1e-9)
    np.testing.assert_allclose(got["peak_voltage_V"], cert.peak_voltage, rtol=1e-6)


@pytest.mark.slow
@pytest.mark.timeout(300)
def test_default_process_pool_equals_serial(setup):
    """The default spawn-based process pool gives the serial certification."""
    base, w, space, _ = setup
    P = random_designs(base, 2, seed=6, space=space)
    parallel = certify_designs(P, base, weights=w, space=space, max_workers=2)
    for i in range(2):
        with jax.numpy_dtype_promotion("standard"):      # as in the workers
            serial = _certify_one(_host_config(P, i, base, space), weights=w)
        _same_certification(parallel[i], serial)


NO_HANG = r"""
import jax, json, time
jax.config.update("jax_enable_x64", True)
import numpy as np
from jbeam.config import paper_config
from jbeam.design.objective import LossWeights
from jbeam.search.sweep import batch_evaluator, evaluate_designs, needs_blocks, random_designs
base = paper_config()
w = LossWeights()
P = random_designs(base, 1024, seed=7)
f = batch_evaluator(base, w, gain="surrogate")
t0 = time.perf_counter()
out = evaluate_designs(P, base, w, chunk_size=1024, evaluator=f, gain="surrogate")
print(json.dumps({"n": int(out["loss"].shape[0]), "finite": int(np.isfinite(out["loss"]).sum()),
                  "blocks": needs_blocks(), "s": time.perf_counter() - t0}))
"""


@pytest.mark.slow       # ~37 s in a fresh process; the regression of PITFALLS 10, 14
@pytest.mark.timeout(420)
def test_whole_batch_of_1024_does_not_hang():
    """Regression (PITFALLS 10, 14): one compiled call over 1024 designs completes; in a
    subprocess with a timeout, because a deadlocked XLA runtime cannot be interrupted.
    It takes ~25 s on a quiet 2-core machine; the timeout (400 s) leaves room for a
    loaded one (141 s at load 11), where a hang never ends."""
    proc = subprocess.run([sys.executable, "-c", NO_HANG], capture_output=True, text=True,
                          timeout=400)
    assert proc.returncode == 0, proc.stderr[-3000:]
    res = json.loads(proc.stdout.strip().splitlines()[-1])
    assert res["n"] == 1024 and res["finite"] > 512
