"""Self-describing outputs: what a design was built for, in every file it writes (SPEC §14, §16-17).

``design_description`` (jbeam/io/controller.py) is derived from the configuration; the
references here are the configuration's own values (``[electronics]``, ``[disturbance]``,
``[actuators]``, ``[model]``), the model's output matrix C evaluated by hand from the
element's shear-strain operator, and the files as any JSON / NumPy reader sees them.
The certified design is the session's ``paper_certified`` (tests/conftest.py: the paper's
beam, current amplifier, reduced model only); no design is run here.
"""

import dataclasses
import json

import numpy as np
import pytest

from jbeam.config import config_from_dict, default_config, paper_config
from jbeam.io.controller import (
    controller_dict,
    conventions,
    design_description,
    write_controller,
    write_plant,
)
from jbeam.io.interop import check_pair, load_controller, load_plant


@pytest.fixture(scope="module")
def cd(paper_certified):
    return paper_certified


@pytest.fixture(scope="module")
def charge_cd(cd):
    """The same design with its configuration's amplifier set to charge: its
    controller.json claims a charge chain (K is the current design's, only the
    description differs)."""
    return dataclasses.replace(cd, config=dataclasses.replace(cd.config,
                                                              sensor_amplifier="charge"))


def test_description_follows_the_amplifier():
    """Charge vs current amplifier (the configs' [electronics]): different y formulas,
    gain symbols, values and units; a changed gain shows up; conventions' signs name the
    configured amplifier's y, never the other's."""
    charge = design_description(default_config())["sensor_chain"]
    current = design_description(paper_config())["sensor_chain"]
    assert charge["amplifier"] == "charge" and current["amplifier"] == "current"
    assert charge["gain"] == {"symbol": "Gq", "value": 1e9, "units": "V/C"}
    assert current["gain"] == {"symbol": "Gc", "value": 100.0, "units": "V s/C"}
    assert charge["y"] == "y_j = Gq q_j [V], Gq = 1e9 V/C"
    assert current["y"] == "y_j = Gc dq_j/dt [V], Gc = 100 V s/C"
    assert charge["label"] == "charge amplifier (Gq = 1e9 V/C)"
    assert current["label"] == "current amplifier (Gc = 100 V s/C)"
    assert "strain (" in charge["reads"] and "strain rate" in current["reads"]
    assert charge["filter"].startswith("none")
    other = config_from_dict({"electronics": {"charge_gain": 2.5e8, "signal_gain": 40.0}})
    assert design_description(other)["sensor_chain"]["label"] == \
        "charge amplifier (Gq = 2.5e8 V/C)"
    cur = config_from_dict({"electronics": {"amplifier": "current", "signal_gain": 40.0}})
    assert design_description(cur)["sensor_chain"]["gain"]["value"] == 40.0
    signs = conventions(design_description(default_config()))["signs"]
    assert "Gq q_j" in signs and "Gc" not in signs
    signs = conventions(design_description(paper_config()))["signs"]
    assert "Gc dq_j/dt" in signs and "Gq" not in signs


def test_description_formula_is_the_models_output_matrix():
    """The described y_j = Gq q_j (charge) and y_j = Gc dq_j/dt (current), with
    q_j = e15 b int_patch (theta + w') dx evaluated from each mode's nodal values and the
    element's shear-strain operator, equal the model's C (displacement half for charge,
    velocity half for current): the description says what the plant computes."""
    from jbeam.model.element import shear_strain_operator
    from jbeam.model.laminate import sandwich_laminate
    from jbeam.model.statespace import build_model, state_space

    cfg = default_config()
    assembly, modal, ss = build_model(cfg)
    current = state_space(assembly, modal, cfg.rayleigh_alpha, cfg.rayleigh_beta,
                          amplifier="current")
    T = np.asarray(modal.T)
    r = T.shape[1]
    beam = cfg.beam
    l = float(beam.length) / beam.n_elements
    s_e = np.asarray(shear_strain_operator(sandwich_laminate(beam, 1.0), l))
    nodal = np.vstack([np.zeros((3, r)), T])           # clamp node 0, then nodes 1..n_el
    elements = np.round(np.asarray(cfg.patches.sensor_centres) / l + 0.5).astype(int)
    q = np.array([float(beam.piezo.e15) * float(beam.width) * l
                  * (s_e @ nodal[3 * (e - 1):3 * (e + 1)]) for e in elements])   # (p, r) [C]
    desc = design_description(cfg)["sensor_chain"]
    assert desc["amplifier"] == "charge"
    Gq = desc["gain"]["value"]
    np.testing.assert_allclose(np.asarray(ss.C)[:, :r], Gq * q, rtol=1e-10,
                               atol=1e-12 * np.abs(Gq * q).max())
    assert not np.any(np.asarray(ss.C)[:, r:])
    Gc = design_description(paper_config())["sensor_chain"]["gain"]["value"]
    np.testing.assert_allclose(np.asarray(current.C)[:, r:], Gc * q, rtol=1e-10,
                               atol=1e-12 * np.abs(Gc * q).max())
    assert not np.any(np.asarray(current.C)[:, :r])


def test_description_follows_the_disturbance_model_and_limit():
    """A changed [disturbance] (impulse, duration, timing), [actuators].voltage_limit and
    [model].n_modes appear in the description as the configuration gives them."""
    base = design_description(default_config())
    assert base["disturbance"]["impulse_Ns"] == 1e-4
    assert base["disturbance"]["duration_s"] == 5e-4
    assert base["disturbance"]["timing"] == "any"
    assert "half sine" in base["disturbance"]["shape"]
    assert "tip" in base["disturbance"]["acts"]
    assert base["voltage_limit_V"] == 200.0
    assert base["design_model"]["n_modes"] == 3 and base["design_model"]["n_elements"] == 8
    assert base["design_model"]["full_order_check"]["checked"] is None    # a bare Config
    cfg = config_from_dict({"disturbance": {"impulse": 3e-4, "duration": 0.0,
                                            "timing": "sample"},
                            "actuators": {"voltage_limit": 150.0},
                            "model": {"n_modes": 2}, "beam": {"n_elements": 10}})
    got = design_description(cfg)
    assert got["disturbance"]["impulse_Ns"] == 3e-4 and got["disturbance"]["duration_s"] == 0
    assert got["disturbance"]["timing"] == "sample"
    assert got["disturbance"]["shape"].startswith("ideal impulse")
    assert "sampling instant" in got["disturbance"]["timing_means"]
    assert got["voltage_limit_V"] == 150.0
    assert got["design_model"]["n_modes"] == 2 and got["design_model"]["n_states"] == 4
    assert got["design_model"]["n_elements"] == 10
    assert "30 DOFs, 60 states" in got["design_model"]["full_order_check"]["model"]
    assert got["sensor_chain"] == base["sensor_chain"]


def test_written_files_carry_the_description(cd, tmp_path):
    """controller.json (raw JSON), plant.npz (NumPy, no pickle) and the loaders carry
    design_description(cd) of the design that wrote them: the paper's current amplifier,
    its tap, the full-order check not run (certified on the reduced model only)."""
    want = json.loads(json.dumps(design_description(cd)))
    assert want["sensor_chain"]["amplifier"] == "current"
    assert want["design_model"]["full_order_check"]["checked"] is False
    assert want["disturbance"]["impulse_Ns"] == cd.certificate.impulse
    assert want["disturbance"]["timing"] == cd.certificate.timing == "sample"
    c_path = write_controller(cd, tmp_path / "controller.json")
    p_path = write_plant(cd, tmp_path / "plant.npz")
    raw = json.loads(c_path.read_text())
    assert raw["version"] == 2 and raw["designed_for"] == want
    assert raw["conventions"] == conventions(want)
    assert "Gc dq_j/dt" in raw["conventions"]["signs"]
    with np.load(p_path, allow_pickle=False) as f:
        assert json.loads(str(f["designed_for"])) == want
    assert load_controller(c_path).designed_for == want
    assert load_plant(p_path).designed_for == want


def test_optimize_best_carries_the_description(cd, monkeypatch):
    """optimize.json's "best" (optimize_report._best_dict) holds the controller_dict's
    designed_for and conventions (the LQR references stubbed: not what is checked)."""
    import jbeam.io.optimize_report as rep
    from jbeam.design.objective import calibrated_weights

    monkeypatch.setattr(rep, "lqr_bound", lambda *a, **k: 1.0)
    monkeypatch.setattr(rep, "voltage_limited_lqr_bound", lambda *a, **k: {"cost": 1.0})
    res = type("Res", (), {"weights": calibrated_weights(cd.config), "winner": 0})()
    best = rep._best_dict(cd, res)
    assert best["designed_for"] == design_description(cd)
    assert best["conventions"] == controller_dict(cd)["conventions"]


def test_best_toml_holds_the_sensor_chain_and_disturbance():
    """best.toml, read back as a configuration, describes the same sensor chain and
    disturbance as the design it was written from (a current amplifier, a 3e-4 N s
    ideal tap on a sample: not jbeam's defaults)."""
    import tomllib

    from jbeam.io.optimize_report import best_toml

    cfg = config_from_dict({"electronics": {"amplifier": "current", "signal_gain": 50.0},
                            "disturbance": {"impulse": 3e-4, "duration": 0.0,
                                            "timing": "sample"},
                            "actuators": {"voltage_limit": 150.0}})
    text = best_toml(cfg)
    back = config_from_dict(tomllib.loads(text))
    want, got = design_description(cfg), design_description(back)
    for key in ("sensor_chain", "disturbance", "voltage_limit_V"):
        assert got[key] == want[key]
    assert got["sensor_chain"]["label"] == "current amplifier (Gc = 50 V s/C)"


def test_mismatched_sensor_chains_are_refused(cd, charge_cd, tmp_path):
    """A controller.json written for a charge amplifier and a plant.npz of a current one
    are refused, with one line naming both chains, by load_plant(controller=),
    check_pair, lifted_closed_loop and intersample_response; the same amplifier with
    another gain is refused too; the matching pair passes."""
    c_path = write_controller(charge_cd, tmp_path / "controller.json")
    p_path = write_plant(cd, tmp_path / "plant.npz")
    ctrl, plant = load_controller(c_path), load_plant(p_path)
    msg = ("controller.json was designed for a charge amplifier (Gq = 1e9 V/C) but "
           "plant.npz models a current amplifier (Gc = 100 V s/C)")
    with pytest.raises(ValueError, match=r"^" + msg.replace("(", r"\(").replace(")", r"\)")):
        load_plant(p_path, controller=ctrl)
    with pytest.raises(ValueError) as err:
        check_pair(ctrl, plant)
    assert "\n" not in str(err.value) and msg in str(err.value)
    pytest.importorskip("control")
    from jbeam.io.interop import intersample_response, lifted_closed_loop

    with pytest.raises(ValueError, match="designed for a charge amplifier"):
        lifted_closed_loop(plant, ctrl)
    with pytest.raises(ValueError, match="designed for a charge amplifier"):
        intersample_response(plant, ctrl, n_periods=2, r0=1e-4)
    gc200 = dataclasses.replace(cd, config=dataclasses.replace(cd.config, signal_gain=200.0))
    other = load_controller(write_controller(gc200, tmp_path / "c200.json"))
    with pytest.raises(ValueError, match=r"current amplifier \(Gc = 200 V s/C\) but "
                                         r"plant.npz models a current amplifier \(Gc = 100"):
        check_pair(other, plant)
    same = load_controller(write_controller(cd, tmp_path / "same.json"))
    assert load_plant(p_path, controller=same).designed_for == plant.designed_for
    lifted_closed_loop(plant, same)


def test_files_without_the_description_load_and_skip_the_check(cd, charge_cd, tmp_path):
    """Version 1 files (no designed_for, as written before it existed) load with
    designed_for None, and pairing them with a file of another chain is not refused
    (nothing to compare), as load_controller's docstring says."""
    raw = controller_dict(charge_cd)
    raw.pop("designed_for")
    raw["version"] = 1
    (tmp_path / "old.json").write_text(json.dumps(raw))
    old = load_controller(tmp_path / "old.json")
    assert old.designed_for is None
    new_plant = load_plant(write_plant(cd, tmp_path / "plant.npz"))
    check_pair(old, new_plant)                                   # skipped, no error
    with np.load(tmp_path / "plant.npz") as f:
        arrays = {k: f[k] for k in f.files if k != "designed_for"}
    np.savez(tmp_path / "old.npz", **arrays)
    old_plant = load_plant(tmp_path / "old.npz",
                           controller=load_controller(write_controller(charge_cd,
                                                                       tmp_path / "c.json")))
    assert old_plant.designed_for is None
    np.testing.assert_array_equal(old_plant.ss.C, new_plant.ss.C)


def test_controller_json_says_which_poles_the_design_kept(cd):
    """controller.json carries the POF design's notes (which modes kept their open-loop
    poles because their target is below their own damping - the new-user run read
    "poles" beside target_damping 0.05 where modes 2 and 3 sat at 0.054 and 0.155):
    a planted note comes through, word for word, and so do the design's own notes."""
    kept = "modes 2, 3: targets below their open-loop damping, kept (planted)"
    planted = dataclasses.replace(cd, design=dataclasses.replace(
        cd.design, notes=tuple(cd.design.notes) + (kept,)))
    d = controller_dict(planted)
    assert d["design_notes"][-1] == kept
    assert d["design_notes"][:-1] == [str(n) for n in cd.design.notes]


def test_controller_json_names_the_deployed_poles_apart_from_the_targets(cd):
    """Reference: the certificate's rho (check_loop's spectral radius of the certified
    loop) and the LMI design's own poles. controller.json's ``poles_K`` are the deployed
    loop's (their largest modulus is the certified rho), ``poles`` the injection targets
    G was designed for (the design's ``poles``), which a LMI-refined or optimal K need
    not have."""
    d = controller_dict(cd)
    pk = np.asarray(d["poles_K"])
    assert pk.shape == (cd.design.ss.A.shape[0], 2)
    assert np.hypot(pk[:, 0], pk[:, 1]).max() == pytest.approx(
        d["certificate"]["rho_reduced"], rel=1e-9)
    np.testing.assert_allclose(np.asarray(d["poles"])[:, 0],
                               np.asarray(cd.design.poles).real, rtol=1e-12)
