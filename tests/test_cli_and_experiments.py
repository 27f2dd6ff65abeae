"""The command line and the experiments' main() on tiny settings."""

import importlib.util
import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from jbeam.cli import main

ROOT = Path(__file__).resolve().parents[1]


def load_experiment(name):
    spec = importlib.util.spec_from_file_location(name, ROOT / "experiments" / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_modes_json(capsys):
    """`jbeam modes --json --n-modes 8`: the default 8-element mesh's 24 free DOF (9 nodes
    x 3, one clamped), 8 strictly ascending frequencies, bending and axial kinds."""
    assert main(["modes", "--json", "--n-modes", "8"]) == 0
    data = json.loads(capsys.readouterr().out)
    assert data["n_dof"] == 24 and len(data["freqs_hz"]) == 8
    assert set(data["kinds"]) == {"bending", "axial"}
    assert np.all(np.diff(data["freqs_hz"]) > 0)


def test_modes_table(capsys):
    """`jbeam modes` prints a table with its frequency column header and a bending row."""
    assert main(["modes"]) == 0
    out = capsys.readouterr().out
    assert "bending" in out and "f [Hz]" in out


def test_user_error_from_a_fresh_process_is_one_line(tmp_path):
    """The console entry point itself (``python -m jbeam``): status 2, one line, no
    traceback. The full table of bad inputs is tests/test_bad_inputs.py."""
    bad = tmp_path / "bad.toml"
    bad.write_text("[beam]\nlength = -1.0\n")
    proc = subprocess.run([sys.executable, "-m", "jbeam", "modes", "--config", str(bad)],
                          capture_output=True, text=True)
    assert proc.returncode == 2, proc.stderr
    assert "Traceback" not in proc.stderr
    assert proc.stderr.strip() == ("jbeam modes: error: [beam].length=-1.0 m: must be > 0")


def test_config_command(capsys):
    """`jbeam config --keys` lists the documented keys; `jbeam config` shows the default
    tau = 0.004 with its unit [s] (default_config's value)."""
    assert main(["config", "--keys"]) == 0
    keys = capsys.readouterr().out
    assert "`[patches].actuator_centres`" in keys and "`[control].N`" in keys
    assert main(["config"]) == 0
    shown = capsys.readouterr().out
    assert "tau = 0.004" in shown and "[s]" in shown


def test_mesh_convergence_experiment(tmp_path):
    """Fixed physical patches: refining 8 -> 16 elements changes no patch and moves the
    first three frequencies by well under 0.5 % (the 8 -> 64 check is in test_config)."""
    exp = load_experiment("mesh_convergence")
    path = exp.main(["--out", str(tmp_path), "--elements", "8", "16"])
    rows = json.loads(path.read_text())["rows"]
    assert [r["n_elements"] for r in rows] == [8, 16]
    for r in rows:
        assert r["actuator_centres_m"] == pytest.approx([0.0375, 0.0875])
        assert r["sensor_centres_m"] == pytest.approx([0.1375, 0.1875])
        assert r["patch_length_m"] == pytest.approx(0.025)
    assert np.max(np.abs(rows[0]["relative_to_finest"])) < 5e-3


def test_timoshenko_vs_euler_bernoulli_experiment(tmp_path):
    """The experiment's main() on 3 slendernesses: against the analytic Euler-Bernoulli
    frequencies, EB over-estimates every mode, more for higher modes and thicker beams,
    < 0.1 % at L/h = 100 and > 5 % for mode 1 at L/h = 3 (shear deformation theory)."""
    exp = load_experiment("timoshenko_vs_euler_bernoulli")
    png = exp.main(["--out", str(tmp_path), "--points", "3", "--n-elements", "8"])
    assert png.exists() and png.stat().st_size > 10_000
    err = np.array(json.loads((tmp_path / "timoshenko_vs_euler_bernoulli.json").read_text())
                   ["relative_error"])
    # EB is stiffer: it over-estimates, more for higher modes and thicker beams
    assert np.all(err > 0)
    assert np.all(np.diff(err, axis=0) > 0) and np.all(np.diff(err, axis=1) > 0)
    assert err[0, 0] < 1e-3 and err[-1, 0] > 0.05


DESIGN_KEYS = ("freqs_hz", "eig_A", "nu", "tau", "N", "rho_G", "rho_K", "norm_K",
               "lmi_status", "lmi_seconds", "settle_s", "peak_y", "peak_u_K",
               "rho_full_order", "certified", "reasons", "impulse_Ns", "peak_tip_m")


def _paper_toml(tmp_path, name, **control):
    """paper_config() (synchronised tap, current amplifier, LMI gain) as a --config file,
    written by show_config so that every key of the paper's setting is explicit."""
    import dataclasses

    from jbeam.config import paper_config, show_config

    cfg = paper_config()
    cfg = dataclasses.replace(cfg, control=dataclasses.replace(cfg.control, **control))
    path = tmp_path / name
    path.write_text(show_config(cfg))
    return str(path)


def test_design_json_and_the_certification_gate(capsys, tmp_path):
    """jbeam design --json on the paper's setting: the SPEC §9 keys always; exit 3 (not
    2) with "certified": false and the reason when the design is not certified - the
    paper's K drives kV for the design tap, and a 0.2 target on mode 1 destabilises the
    full-order beam (PITFALLS 17: rho 1.49 there, stable on the 3-mode model)."""
    assert main(["design", "--json", "--config", _paper_toml(tmp_path, "paper.toml")]) == 3
    res = json.loads(capsys.readouterr().out)
    for key in DESIGN_KEYS:
        assert key in res
    assert res["rho_K"] < 1 and res["lmi_status"] == "optimal"
    assert res["certified"] is False and any("exceeds the limit" in r for r in res["reasons"])
    spill = _paper_toml(tmp_path, "spill.toml", target_damping=np.array([0.2, 0.05, 0.05]))
    assert main(["design", "--json", "--config", spill]) == 3
    res = json.loads(capsys.readouterr().out)
    assert res["rho_full_order"] > 1
    assert any("full-order" in r for r in res["reasons"])


@pytest.mark.slow
@pytest.mark.timeout(1800)
def test_design_json_on_the_default_configuration(capsys):
    """jbeam design --json without --config (default_config: any tap timing, charge
    amplifier, K optimized on the cost): the keys, and the default design certifies -
    exit 0, "certified": true, no reasons, and the certificate's worst-phase peak
    voltages on both models within the limit it names; and its numbers pinned (the
    README's default design, measured at eef15a9 with the tap followed through the
    loop, SPEC §17): the exact cost 0.45877 on the 3-mode model (rel 1e-3: a changed
    cost model, tap or limit step moves it by more), rho 0.920 and 0.949 (full order),
    the limit active on the full-order model (within 0.5 V of 200 V)."""
    status = main(["design", "--json"])
    res = json.loads(capsys.readouterr().out)
    for key in DESIGN_KEYS:
        assert key in res
    assert res["certified"] is True and res["reasons"] == [], res["reasons"]
    assert status == 0
    cert = res["certification"]
    limit = cert["voltage_limit_V"]
    assert limit == 200.0
    assert max(cert["peak_voltage_V"]) <= limit
    assert max(cert["peak_voltage_full_order_V"]) <= limit
    assert cert["loss"] == pytest.approx(0.458766, rel=1e-3)
    assert cert["rho_reduced"] == pytest.approx(0.91989, abs=2e-3)
    assert cert["rho_full_order"] == pytest.approx(0.94917, abs=2e-3)
    assert max(cert["peak_voltage_full_order_V"]) >= limit - 0.5


KEYS = ("freqs_hz", "eig_A", "nu", "tau", "N", "rho_G", "rho_K", "norm_K", "lmi_status",
        "settle_s", "peak_y", "peak_u_K", "rho_full_order")


def test_reproduce_writes_every_file(tmp_path, capsys):
    """The CLI on a short horizon: report, JSON with every key for both tracks, figures.
    In-process through main() (the fresh-process entry point is the test above)."""
    out = tmp_path / "paper"
    assert main(["reproduce", "--out", str(out), "--max-periods", "60"]) == 0
    cap = capsys.readouterr()
    # the `wrote` line of every command: the report, the JSON and each figure, each there
    last = cap.out.strip().splitlines()[-1]
    assert last.startswith("wrote "), last
    wrote = last[len("wrote "):].split(", ")
    assert wrote[:2] == [str(out / "report.md"), str(out / "results.json")]
    assert sorted(wrote[2:]) == sorted(str(p) for p in out.glob("*.png"))
    assert all(Path(p).is_file() for p in wrote)
    assert "[1/5]" in cap.err
    res = json.loads((out / "results.json").read_text())
    for track in ("physical", "printed_plant"):
        for key in KEYS:
            assert key in res[track], (track, key)
        assert set(res[track]["settle_s"]) == {"open", "G", "K"}
    assert res["printed_plant"]["coupled_modes"] == [1, 3]
    report = (out / "report.md").read_text()
    for heading in ("Table 3", "Table 4", "eq 121", "Spillover"):
        assert heading in report
    pngs = sorted(p.name for p in out.glob("*.png"))
    assert len(pngs) == 6 and all((out / p).stat().st_size > 10_000 for p in pngs)


@pytest.mark.slow
@pytest.mark.timeout(3000)
def test_placement_study_quick(tmp_path):
    """The study's main() on tiny budgets: every part present and consistent."""
    exp = load_experiment("placement_study")
    path = exp.main(["--out", str(tmp_path), "--seeds", "1", "--quick", "--polish-top", "1",
                     "--fine-seeds", "1"])
    res = json.loads(path.read_text())
    assert len(res["seeds"]) == 1 and res["seeds"][0]["best"] is not None
    sb = res["scipy_brute_force"][0]
    assert sb["layouts"] == 11 and sb["tau_s"] == 4e-3 and sb["N"] == 10
    assert list(res["ablation"]) == list(exp.ABLATION)
    for row in res["ablation"].values():
        assert row["provenance"] and row["seconds"] > 0
    fm = res["fine_mesh"]
    run = fm["runs"][0]
    assert run["gain_solves"] > 0 and fm["methods"] == list(exp.FINE_METHODS)
    for name in ("random", "cma", "local"):          # the optimizer's budget, no more
        assert len(run[name]["curve"]) == run["gain_solves"]
        assert np.all(np.diff(run[name]["curve"]) <= 0)
    assert [row["method"] for row in fm["table"]] == list(exp.FINE_METHODS)
    assert (tmp_path / "placement_study.png").stat().st_size > 20_000
    assert "| cma |" in (tmp_path / "placement_study.md").read_text()
    lmi = res["routes"]["paper's beam"]["lmi"]
    assert lmi["provenance"] is None or "poles" in lmi["provenance"]
