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
    assert main(["modes", "--json", "--n-modes", "8"]) == 0
    data = json.loads(capsys.readouterr().out)
    assert data["n_dof"] == 24 and len(data["freqs_hz"]) == 8
    assert set(data["kinds"]) == {"bending", "axial"}
    assert np.all(np.diff(data["freqs_hz"]) > 0)


def test_modes_table(capsys):
    assert main(["modes"]) == 0
    out = capsys.readouterr().out
    assert "bending" in out and "f [Hz]" in out


def test_user_errors_are_one_line_no_traceback(tmp_path):
    bad = tmp_path / "bad.toml"
    bad.write_text("[beam]\nlength = -1.0\n")
    for args in (["modes", "--config", str(bad)], ["modes", "--n-modes", "99"],
                 ["modes", "--config", str(tmp_path / "none.toml")]):
        proc = subprocess.run([sys.executable, "-m", "jbeam", *args], capture_output=True,
                              text=True)
        assert proc.returncode == 2, proc.stderr
        assert "Traceback" not in proc.stderr
        assert len(proc.stderr.strip().splitlines()) == 1
        assert proc.stderr.startswith("jbeam modes: error:")


def test_timoshenko_vs_euler_bernoulli_experiment(tmp_path):
    exp = load_experiment("timoshenko_vs_euler_bernoulli")
    png = exp.main(["--out", str(tmp_path), "--points", "3", "--n-elements", "8"])
    assert png.exists() and png.stat().st_size > 10_000
    err = np.array(json.loads((tmp_path / "timoshenko_vs_euler_bernoulli.json").read_text())
                   ["relative_error"])
    # EB is stiffer: it over-estimates, more for higher modes and thicker beams
    assert np.all(err > 0)
    assert np.all(np.diff(err, axis=0) > 0) and np.all(np.diff(err, axis=1) > 0)
    assert err[0, 0] < 1e-3 and err[-1, 0] > 0.05
