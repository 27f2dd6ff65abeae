"""``jbeam design`` fails fast, says why and is never silent (issue 31, item 3).

References: the gain solver's own rule written out here (a start at the loss cap is not
polished while another start descended), a fake clock for the progress heartbeat, the
eager (op-by-op) formulation of the exact-limit step's voltage starts that the compiled
one replaced, and the module's fitted time model of the gain step. The slow tests run
the design whose LMI start sat at the loss cap for 35 - 44 s before (target damping
[0.2, 0.05, 0.05] on the paper's beam) and hold its certified cost to the default
design's.
"""

import dataclasses

import jax.numpy as jnp
import numpy as np
import pytest

from jbeam.config import config_from_dict, default_config
from jbeam.control.arrival import PHASES_CERTIFY, open_loop_gramian, phase_grid
from jbeam.control.discretise import modal_sampled_systems
from jbeam.control.tap_loop import delayed_starts, tap_pieces
from jbeam.design import limit
from jbeam.design.loop import voltage_starts
from jbeam.design.objective import LOSS_CAP, calibrated_weights, tap_starts
from jbeam.limits import ANNOUNCE_SECONDS, design_gain_seconds, estimate
from jbeam.model.statespace import build_state_space


def test_a_start_at_the_loss_cap_is_polished_only_when_no_start_descended():
    """Reference: the rule itself - polish the starts whose L-BFGS loss is below the cap;
    where none is, polish every start (a start must be polished to be feasible)."""
    np.testing.assert_array_equal(limit._descended([0.38, LOSS_CAP + 4e-3]), [True, False])
    np.testing.assert_array_equal(limit._descended([0.38, 0.40]), [True, True])
    np.testing.assert_array_equal(limit._descended([LOSS_CAP, LOSS_CAP + 1]), [True, True])
    np.testing.assert_array_equal(limit._descended([np.inf, 0.5, np.nan]),
                                  [False, True, False])


def test_the_heartbeat_writes_a_stage_line_only_after_a_silence():
    """Reference: a fake clock. ``say`` always writes; ``beat`` writes only once
    HEARTBEAT_SECONDS have passed since the last line, and restarts the wait."""
    now, lines = [0.0], []
    hb = limit._Heartbeat(lines.append, clock=lambda: now[0])
    hb.beat("early")
    now[0] = limit.HEARTBEAT_SECONDS - 0.1
    hb.beat("still early")
    now[0] = limit.HEARTBEAT_SECONDS + 0.1
    hb.beat("late")
    hb.beat("right after")
    hb.say("always")
    assert lines == ["late", "always"]
    limit._Heartbeat(None).say("nobody listens")          # no callable: silent, no error


def test_the_stage_printer_numbers_stages_and_indents_their_steps(capsys):
    """Reference: the line format the README shows - stages ``[i]``, a step within a
    stage (two leading spaces, jbeam.design.evaluate.DETAIL) indented, unnumbered."""
    from jbeam.cli import _stage_printer
    from jbeam.design.evaluate import DETAIL

    say = _stage_printer("design")
    say("FE model")
    say(DETAIL + "gain solver: L-BFGS")
    say("POF design")
    err = capsys.readouterr().err.splitlines()
    assert err[0].startswith("jbeam design: [1] FE model (at ")
    assert err[1].startswith("jbeam design:     gain solver: L-BFGS (at ")
    assert err[2].startswith("jbeam design: [2] POF design (at ")


@pytest.mark.parametrize("tap", [{"duration": 5e-4}, {"duration": 0.01},
                                 {"duration": 0.0}, {"timing": "sample"}])
def test_the_voltage_starts_equal_the_op_by_op_formulation(tap):
    """Reference: the voltage starts as they were computed op by op (tap_starts,
    open_loop_gramian and the sampled systems eagerly, then the host's tap pieces and
    delayed starts); now from check_loop's one compiled call - the same to 1e-12."""
    cfg = config_from_dict({"disturbance": tap})
    ss = build_state_space(cfg)
    w = calibrated_weights(cfg)
    tau, N = float(cfg.control.tau), int(cfg.control.N)
    got = voltage_starts(ss, tau, N, w)
    wp = dataclasses.replace(w, phases=PHASES_CERTIFY)
    clear = np.asarray(tap_starts(ss, jnp.asarray(tau, jnp.float64), wp))
    if w.timing == "sample" or not w.tap_duration > 0:
        ref = clear[:, None, :]
    else:
        q = ss.C_tip[0] / jnp.sqrt(w.tip_reference)
        pc = tap_pieces(ss, q, open_loop_gramian(ss.omega, ss.zeta, q), float(w.r0),
                        float(w.tap_duration))
        sy = modal_sampled_systems(ss.omega, ss.zeta, ss.B[ss.omega.shape[0]:], tau, N)
        ref = delayed_starts(pc, tau, N, np.asarray(phase_grid(PHASES_CERTIFY, tau)), clear,
                             np.asarray(sy.Phi_tau))
    assert got.shape == ref.shape
    np.testing.assert_allclose(got, ref, rtol=1e-12, atol=1e-12 * np.abs(ref).max())


def test_the_design_estimate_counts_the_gain_step():
    """Reference: the module's fitted model (jbeam.limits: GAIN_LBFGS + 2 starts x
    GAIN_LIMIT_START x max(1, n_elements / 8), + GAIN_COMPILE x that factor on a cold
    cache). The LMI route has no gain step; 16 elements take longer and announce
    themselves, naming the gain solver; the default design's ~20 s is what it took
    warm (19 - 22 s on the 2-core machine at load ~3.5)."""
    base = default_config()
    lmi = dataclasses.replace(base, control=dataclasses.replace(base.control, gain="lmi"))
    g = design_gain_seconds(base)
    assert g == pytest.approx(4.0 + 2 * 3.0) and design_gain_seconds(lmi) == 0.0
    assert estimate(base, "design").seconds == pytest.approx(
        estimate(lmi, "design").seconds + g)
    assert 15.0 < estimate(base, "design").seconds < 25.0
    assert estimate(base, "reproduce").seconds == estimate(lmi, "reproduce").seconds
    cold = estimate(base, "design", compiled=False)
    assert cold.seconds == pytest.approx(estimate(base, "design").seconds + 25.0)
    assert "compiling on a first run" in cold.driver
    e16 = estimate(config_from_dict({"beam": {"n_elements": 16}}), "design")
    assert e16.seconds > ANNOUNCE_SECONDS and "the gain solver" in e16.driver
    assert design_gain_seconds(config_from_dict({"beam": {"n_elements": 16}})) == \
        pytest.approx(4.0 + 2 * 3.0 * 2)


@pytest.mark.slow
def test_a_capped_lmi_start_is_not_polished_and_the_design_certifies_as_before():
    """Reference: the default design's certified cost 0.45876623788 (README; K = 0's
    optimum). With target_damping = [0.2, 0.05, 0.05] the LMI gain (||K|| ~ 3e4 V/V)
    sits at the loss cap: its start is reported unpolished (SKIPPED_WORDS, infeasible at
    its kV peak), the design certifies at the same cost to 1e-6, and the progress names
    each step - the L-BFGS batch, the skipped start, K = 0's rounds and its end."""
    from jbeam.design.evaluate import DETAIL, design_config

    cfg = config_from_dict({"control": {"target_damping": [0.2, 0.05, 0.05]}})
    lines = []
    res, _, _ = design_config(cfg, progress=lines.append)
    cert = res["certification"]
    assert cert["certified"] and cert["loss"] == pytest.approx(0.45876623788, rel=1e-6)
    lmi = cert["gain_starts"]["lmi"]
    assert lmi["polish"] == limit.SKIPPED_WORDS and not lmi["polished"]
    assert not lmi["feasible"] and lmi["lbfgs_loss"] >= LOSS_CAP
    assert lmi["peak_voltage_V"] > 10 * cfg.voltage_limit
    assert cert["gain_starts"]["zero"]["feasible"]
    steps = [t[len(DETAIL):] for t in lines if t.startswith(DETAIL)]
    assert steps[0].startswith("gain solver: L-BFGS from K = 0 and the LMI gain")
    assert any(t.startswith("exact-limit step: not run from the LMI gain") for t in steps)
    assert any(t.startswith("exact-limit step from K = 0: round 1") for t in steps)
    assert any(t.startswith("exact-limit step from K = 0: done in") for t in steps)
    assert not any("exact-limit step from the LMI gain" in t for t in steps)


def test_the_barriers_active_pairs_are_padded_to_few_sizes():
    """The exact-limit step pads each model's active (period, phase) pairs to
    ACTIVE_BUCKET times a power of two, the padding weighted 0: 1..512 pairs share one
    compiled barrier, 513..1 024 the next (the paper's beam's candidates, 700-1 100 pairs
    on the design model, compiled it three times when padded to multiples of 256)."""
    phases, n = 8, 4
    model = (None, None, np.arange(phases * n, dtype=float).reshape(phases, n))
    for k, size in ((1, 512), (512, 512), (513, 1024), (768, 1024), (1025, 2048)):
        on = np.zeros((400, phases), dtype=bool)
        on.flat[:k] = True
        (_, _, x, kk, w), = limit._active_arrays([model], [on])
        assert x.shape == (size, n) and kk.shape == w.shape == (size,)
        assert float(np.sum(w)) == k and np.all(np.asarray(w)[k:] == 0)
        kp, ph = np.nonzero(on)
        np.testing.assert_array_equal(np.asarray(kk)[:k], kp)
        np.testing.assert_array_equal(np.asarray(x)[:k], model[2][ph])


def test_every_configuration_of_one_model_structure_shares_one_model_compilation():
    """build_model compiles once per model structure: a configuration read from a file
    (Python floats) and the same design with other control settings (N, gain route,
    designed modes, tip reference) and float64 array leaves reuse the compiled model,
    with the same matrices."""
    from jbeam.model.statespace import _build_model, build_model

    cfg = default_config()
    ss0 = build_model(cfg)[2]
    size = _build_model._cache_size()
    other = dataclasses.replace(cfg, control=dataclasses.replace(
        cfg.control, N=7, gain="lmi", designed_modes=(1, 2), tip_reference=1e-12,
        tau=np.float64(0.003)), disturbance_timing="sample")
    ss1 = build_model(other)[2]
    assert _build_model._cache_size() == size
    np.testing.assert_array_equal(np.asarray(ss0.A), np.asarray(ss1.A))
    np.testing.assert_array_equal(np.asarray(ss0.C), np.asarray(ss1.C))
