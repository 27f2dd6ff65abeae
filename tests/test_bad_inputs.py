"""Bad inputs through the real CLI, table-driven (issues 12, 19): one line, the right status.

Every case runs ``jbeam.cli.main([...])`` in ONE fresh subprocess (so the CLI starts as
on a user's machine, with its own JAX configuration), which reports each case's exit
status, stderr and stdout as JSON. The reference is the table itself: the exit status,
a pattern the one-line message must match, and no traceback. The memory check is made
deterministic by giving the runner 16 GB of "available" memory. Checkpoint cases
(``CKPT:<how>``) spoil a structurally sound checkpoint and check it is left unchanged.
The tests after the table run ``main`` in-process (a planted optimizer for the exit
statuses and the ``wrote`` line); a signal in the real optimizer's mid-step is tested
in test_optimize.py, beside resume, on the same uninterrupted run.
"""

import dataclasses
import json
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest

GOOD = 0
USER = 2
INTERNAL = 70

# (name, argv (with {files}), TOML written to {cfg} or None, exit status, stderr pattern)
CASES = [
    ("huge sweep", ["sweep", "--n-designs", "1000000000000"], None, USER,
     r"--n-designs: 1000000000000 must be in 1\.\.100000000"),
    ("negative seed", ["sweep", "--seed", "-1"], None, USER,
     r"--seed: -1 must be in 0\.\.4294967295"),
    ("seed not an integer", ["sweep", "--seed", "x"], None, USER, r"'x' is not an integer"),
    ("zero designs", ["sweep", "--n-designs", "0"], None, USER, r"--n-designs: 0 must be in"),
    ("n-max below nu", ["optimize", "--n-max", "1", "--out", "{tmp}/opt"], None, USER,
     r"--n-max=1: below the controllability index nu >= .* = 3"),
    ("zero steps", ["optimize", "--steps", "0"], None, USER, r"--steps: 0 must be in 1\.\."),
    ("out is a file", ["design", "--out", "{file}"], None, USER,
     r"--out '.*plain.txt' is a file, not a directory"),
    ("out under a file", ["reproduce", "--out", "{file}/sub"], None, USER,
     r"a parent of it is a file"),
    ("out unwritable", ["optimize", "--out", "/proc/jbeam-test"], None, USER,
     r"--out '/proc/jbeam-test' cannot be written"),
    ("config is a directory", ["modes", "--config", "{tmp}"], None, USER,
     r"is a directory, not a TOML file"),
    ("config is binary", ["modes", "--config", "{binary}"], None, USER, r"is not UTF-8 text"),
    ("config is a device", ["design", "--config", "/dev/zero"], None, USER,
     r"not a regular file"),
    ("config missing", ["sweep", "--config", "{tmp}/none.toml"], None, USER,
     r"does not exist"),
    ("config not TOML", ["modes", "--config", "{cfg}"], "[beam\nlength = ", USER,
     r"is not valid TOML"),
    ("no actuators (sweep)", ["sweep", "--config", "{cfg}"],
     "[patches]\nactuators = []\n", USER, r"needs at least one actuator and one sensor.*0 "
     r"actuator"),
    ("no sensors (optimize)", ["optimize", "--config", "{cfg}", "--out", "{tmp}/o"],
     "[patches]\nsensors = []\n", USER, r"needs at least one actuator and one sensor"),
    ("N = 1000", ["design", "--config", "{cfg}"], "[control]\nN = 1000\n", USER,
     r"too large for this machine: ~1\d\d GB .*\[control\]\.N=1000"),
    ("N = 1 below nu", ["design", "--config", "{cfg}"], "[control]\nN = 1\n", USER,
     r"\[control\]\.N=1: below the controllability index"),
    ("10000 elements", ["modes", "--config", "{cfg}"], "[beam]\nn_elements = 10000\n",
     USER, r"too large for this machine: ~58.* GB .*\[beam\]\.n_elements=10000"),
    ("a million elements", ["modes", "--config", "{cfg}"], "[beam]\nn_elements = 1000000\n",
     USER, r"\[beam\]\.n_elements=1000000: must be an integer in \[1, 20000\]"),
    ("overlapping actuators", ["modes", "--config", "{cfg}"],
     "[patches]\nactuator_centres = [0.05, 0.06]\n", USER,
     r"actuator 1 \(x=0.05 m\) and actuator 2 \(x=0.06 m\) overlap by 15 mm"),
    ("actuator on a sensor", ["modes", "--config", "{cfg}"],
     "[patches]\nactuators = [6]\n", USER, r"actuator 1 .* and sensor 1 .* overlap by 25 mm"),
    ("long patches overlap", ["modes", "--config", "{cfg}"],
     "[patches]\nlength = 0.06\n", USER,
     r"4 patches of 60 mm need 0\.24 m side by side, more than the 0\.2 m beam: shorten "
     r"\[patches\]\.length to at most 0\.05 m"),
    ("patch on the clamp", ["modes", "--config", "{cfg}"],
     "[patches]\nactuator_centres = [0.005]\n", USER, r"extends 7.5 mm past the clamp"),
    ("patch overhangs", ["modes", "--config", "{cfg}"],
     "[patches]\nsensor_centres = [0.195]\n", USER, r"overhangs the free end by 7.5 mm"),
    ("both forms of a kind", ["modes", "--config", "{cfg}"],
     "[patches]\nactuators = [2]\nactuator_centres = [0.05]\n", USER,
     r"\[patches\]\.actuators=\[2\] and \[patches\]\.actuator_centres=\[0.05\] both given"),
    ("poisson and shear modulus", ["modes", "--config", "{cfg}"],
     "[faces]\npoisson = 0.3\nshear_modulus = 7e10\n", USER, r"poisson=0.3 and .* both"),
    ("layout grid unused", ["modes", "--config", "{cfg}"],
     "[patches]\nactuator_centres = [0.05]\nsensor_centres = [0.15]\nlayout_elements = 16\n",
     USER, r"layout_elements=16 has no effect"),
    ("cell beyond the grid", ["modes", "--config", "{cfg}"], "[patches]\nsensors = [9]\n",
     USER, r"\[patches\]\.sensors=\[9\]: entry 9 must be in 1\.\.8"),
    ("unknown key", ["modes", "--config", "{cfg}"], "[beam]\nlenght = 0.2\n", USER,
     r"unknown key \[beam\]\.lenght"),
    ("negative length", ["modes", "--config", "{cfg}"], "[beam]\nlength = -0.2\n", USER,
     r"\[beam\]\.length=-0.2 m: must be > 0"),
    ("fractional elements", ["modes", "--config", "{cfg}"], "[beam]\nn_elements = 2.5\n",
     USER, r"n_elements=2.5: must be an integer"),
    ("impulse zero", ["design", "--config", "{cfg}"], "[disturbance]\nimpulse = 0.0\n", USER,
     r"\[disturbance\]\.impulse=0.0 N s: must be > 0"),
    ("bad injection", ["design", "--config", "{cfg}"], "[control]\ninjection = 'x'\n", USER,
     r"injection='x': must be one of 'robust' \| 'parametric'"),
    ("damping list short", ["design", "--config", "{cfg}"],
     "[control]\ntarget_damping = [0.1]\n", USER, r"target_damping has 1 entries"),
    ("n-modes above DOFs", ["modes", "--n-modes", "99"], None, USER,
     r"--n-modes=99: must be <= 24"),
    ("n-modes zero", ["modes", "--n-modes", "0"], None, USER, r"--n-modes: 0 must be in"),
    ("max-periods zero", ["reproduce", "--max-periods", "0"], None, USER,
     r"--max-periods: 0 must be in"),
    ("unknown command", ["frobnicate"], None, USER, r"invalid choice: 'frobnicate'"),
    ("no command", [], None, USER, r"required: COMMAND|arguments are required"),
    ("config show", ["config", "--show", "--config", "{cfg}"],
     "[beam]\nn_elements = 16\n", GOOD, r"^$"),
    # issue 19: unit slips, non-finite answers, empty names, a BOM, undesignable beams
    ("d15 in pm/V", ["design", "--config", "{cfg}"], "[piezo]\nd15 = 741\n", USER,
     r"\[piezo\]\.d15=741 m/V is implausible: the plausible range is 1e-13\.\.1e-07 m/V "
     r".*did you mean 7\.41e-10 m/V"),
    ("width in mm", ["modes", "--config", "{cfg}"], "[beam]\nwidth = 20\n", USER,
     r"\[beam\]\.width=20 m is implausible.*did you mean 0\.02 m"),
    ("shear correction 1e-300", ["modes", "--json", "--config", "{cfg}"],
     "[beam]\nshear_correction = 1e-300\n", USER,
     r"\[beam\]\.shear_correction=1e-300 is implausible"),
    ("width 1e300", ["modes", "--json", "--config", "{cfg}"], "[beam]\nwidth = 1e300\n", USER,
     r"\[beam\]\.width=1e\+300 m is implausible"),
    ("impulse 1e-300", ["design", "--json", "--config", "{cfg}"],
     "[disturbance]\nimpulse = 1e-300\n", USER, r"\[disturbance\]\.impulse=1e-300 N s is "
     r"implausible"),
    ("voltage limit 1e300", ["design", "--config", "{cfg}"],
     "[actuators]\nvoltage_limit = 1e300\n", USER,
     r"\[actuators\]\.voltage_limit=1e\+300 V is implausible"),
    ("empty config name", ["modes", "--config", ""], None, USER,
     r"--config '': an empty file name; give a TOML file, or omit --config"),
    ("config with a BOM", ["config", "--show", "--config", "{cfg}"],
     "\ufeff[beam]\nn_elements = 16\n", GOOD, r"^$"),
    ("d15 = 0 (optimize)", ["optimize", "--config", "{cfg}", "--out", "{tmp}/nd"],
     "[piezo]\nd15 = 0.0\n", USER,
     r"no mode can be designed: no retained mode is reached by an actuator"),
    ("d15 = 0 (sweep)", ["sweep", "--config", "{cfg}", "--n-designs", "4"],
     "[piezo]\nd15 = 0.0\n", USER,
     r"no mode can be designed: no retained mode is reached by an actuator"),
    ("beta = 1 (optimize)", ["optimize", "--config", "{cfg}", "--out", "{tmp}/od"],
     "[damping]\nbeta = 1.0\n", USER, r"no mode can be designed: every coupled mode is "
     r"overdamped|no mode can be designed: every coupled, underdamped mode decays"),
    # issue 19: messages that name the real cause (not the patches, not omega Delta = k pi)
    ("tau 4 s", ["design", "--config", "{cfg}"], "[control]\ntau = 4.0\n", USER,
     r"no mode can be designed: every coupled mode decays by more than 1e\+07x within tau "
     r"= 4 s \(the slowest, mode 1 at 62\.63 Hz .*sample at a fraction of mode 1's period "
     r"0\.016 s"),
    ("faces 1 m thick", ["modes", "--config", "{cfg}"], "[faces]\nthickness = 1.0\n", USER,
     r"\[faces\]\.thickness=1 m is implausible: the sandwich .* is 2\.001 m thick on a "
     r"0\.2 m beam .*not a beam; did you mean 0\.001 m"),
    ("tau 1e-6 s", ["design", "--config", "{cfg}"], "[control]\ntau = 1e-6\n", USER,
     r"\[control\]\.tau=1e-06 s with \[control\]\.N=10: .*not controllable .*Delta = tau "
     r"/ N is far shorter than the modes' periods \(omega Delta = 3\.9e-05"),
    ("a 50 m beam", ["design", "--config", "{cfg}"], "[beam]\nlength = 50.0\n", USER,
     r"Delta = tau / N is far shorter than the modes' periods \(omega Delta = 2\.5e-06"),
    ("tau at half mode 1's period", ["design", "--config", "{cfg}"],
     "[control]\ntau = 0.00798535438142753\n", USER,
     r"lost mode 1 \(damped frequency f_d = 62\.61 Hz.*mode 1 has omega_d\*tau = 1 pi: its "
     r"two sampled poles coincide .*change \[control\]\.tau"),
    ("patch longer than the beam", ["modes", "--config", "{cfg}"],
     "[patches]\nlength = 0.3\n", USER,
     r"the patch length 0\.3 m is longer than the beam \(0\.2 m\): no patch fits"),
    ("config in UTF-16", ["modes", "--config", "{utf16}"], None, USER,
     r"is UTF-16 \(little-endian\) text \(it starts with the byte-order mark FF FE\): save "
     r"it as UTF-8"),
    ("distributed spec malformed", ["sweep", "--distributed", "x"], None, USER,
     r"--distributed 'x': expected 'env' or 'HOST:PORT,NUM_PROCESSES,PROCESS_ID'"),
    # checkpoints of jbeam optimize (CKPT:<how the valid one is spoilt>, written to {ck})
    ("checkpoint exists", ["optimize", "--out", "{ck}"], "CKPT:valid", USER,
     r"ck\d+/checkpoint\.json exists \(an earlier run's checkpoint\): pass --resume to "
     r"continue it, --overwrite to replace it"),
    ("resume and overwrite", ["optimize", "--resume", "--overwrite", "--out", "{ck}"],
     "CKPT:valid", USER, r"--resume and --overwrite: give one"),
    ("resume, no checkpoint", ["optimize", "--resume", "--out", "{tmp}/empty"], None, USER,
     r"--resume: no checkpoint in .*empty"),
    ("checkpoint json is a list", ["optimize", "--resume", "--out", "{ck}"], "CKPT:list",
     USER, r"corrupt checkpoint: .*checkpoint\.json must hold a JSON object, not list"),
    ("checkpoint key missing", ["optimize", "--resume", "--out", "{ck}"], "CKPT:nokey",
     USER, r"checkpoint\.json has no key 'evaluations'"),
    ("checkpoint wrong type", ["optimize", "--resume", "--out", "{ck}"], "CKPT:type",
     USER, r"checkpoint\.json: 'step' = '1' must be an integer >= 0"),
    ("checkpoint step -5", ["optimize", "--resume", "--out", "{ck}"], "CKPT:negative",
     USER, r"'step' = -5 must be an integer >= 0"),
    ("checkpoint edited by hand", ["optimize", "--resume", "--out", "{ck}"], "CKPT:edited",
     USER, r"checkpoint\.json does not match checkpoint\.npz"),
    ("checkpoint npz truncated", ["optimize", "--resume", "--out", "{ck}"], "CKPT:truncate",
     USER, r"checkpoint\.npz is not a readable \.npz archive"),
    ("checkpoint npz bit-flipped", ["optimize", "--resume", "--out", "{ck}"], "CKPT:flip",
     USER, r"checkpoint\.npz is not a readable \.npz archive"),
    ("checkpoint NaN parameters", ["optimize", "--resume", "--out", "{ck}"], "CKPT:nan",
     USER, r"array 'p0' has non-finite entries"),
    ("checkpoint wrong shape", ["optimize", "--resume", "--out", "{ck}"], "CKPT:shape",
     USER, r"'N' has shape \(3,\), expected \(1,\)"),
    ("checkpoint npz missing", ["optimize", "--resume", "--out", "{ck}"], "CKPT:nonpz",
     USER, r"checkpoint\.npz is missing: the checkpoint in .* is incomplete"),
    ("internal error", ["modes"], "BUG", INTERNAL,
     r"internal error \(ZeroDivisionError: planted\); this is a bug in jbeam - rerun with "
     r"--debug"),
    ("internal error --debug", ["--debug", "modes"], "BUG", "raised", r"ZeroDivisionError"),
]

RUNNER = textwrap.dedent('''
    import contextlib, io, json, sys
    import jbeam.cli as cli
    import jbeam.limits as limits
    limits.available_memory = lambda: 16e9          # deterministic memory check
    real_modes = cli._cmd_modes
    def planted(args):
        raise ZeroDivisionError("planted")
    out = []
    for argv, bug in json.loads(sys.argv[1]):
        cli._cmd_modes = planted if bug else real_modes
        err, std = io.StringIO(), io.StringIO()
        with contextlib.redirect_stderr(err), contextlib.redirect_stdout(std):
            try:
                status = cli.main(argv)
            except SystemExit as exc:
                status = exc.code
            except BaseException as exc:
                status = "raised"
                err.write(type(exc).__name__ + ": " + str(exc))
        out.append({"status": status, "stderr": err.getvalue(), "stdout": std.getvalue()})
    print(json.dumps(out))
''')


def write_checkpoint(out, how="valid"):
    """A structurally sound checkpoint (1 start, 2 steps) in ``out``, then spoilt ``how``;
    returns {file name: bytes} as written."""
    import numpy as np

    from jbeam.search.optimize import _save_checkpoint

    meta = {"hash": "h", "step": 1, "evaluations": 1, "stopped": None}
    arrays = {"N": np.array([3]), "best_N": np.array([3]),
              "history": np.array([[1.0, np.nan]]), "N_hist": np.array([[3, 0]]),
              "best_loss": np.array([1.0]), "frozen": np.array([False]),
              "p0": np.zeros((1, 2)), "bp0": np.zeros((1, 2)), "o0": np.zeros((1, 2))}
    if how == "nan":
        arrays["p0"] = np.array([[0.0, np.nan]])
    if how == "shape":
        arrays["N"] = np.array([3, 3, 3])
    _save_checkpoint(out, meta, arrays)
    j, z = out / "checkpoint.json", out / "checkpoint.npz"
    spoil = {"list": lambda: j.write_text("[]"),
             "nokey": lambda: j.write_text(json.dumps({k: v for k, v in meta.items()
                                                       if k != "evaluations"})),
             "type": lambda: j.write_text(json.dumps(dict(meta, step="1"))),
             "negative": lambda: j.write_text(json.dumps(dict(meta, step=-5))),
             "edited": lambda: j.write_text(json.dumps(dict(meta, step=2))),
             "truncate": lambda: z.write_bytes(z.read_bytes()[:200]),
             "flip": lambda: z.write_bytes(_flip(z.read_bytes())),
             "nonpz": lambda: z.unlink()}
    spoil.get(how, lambda: None)()
    return {p.name: p.read_bytes() for p in (j, z) if p.exists()}


def _flip(data: bytes) -> bytes:
    """One bit flipped in the stored data of the first array (past its local header)."""
    b = bytearray(data)
    b[len(b) // 3] ^= 0x10
    return bytes(b)


@pytest.fixture(scope="module")
def results(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("bad")
    (tmp / "plain.txt").write_text("not a directory")
    (tmp / "binary.toml").write_bytes(bytes(range(256)))
    (tmp / "utf16.toml").write_text("[beam]\nn_elements = 16\n", encoding="utf-16")
    calls, before = [], {}
    for k, (name, argv, toml, _, _) in enumerate(CASES):
        cfg, ck = tmp / f"case{k}.toml", tmp / f"ck{k}"
        if toml is not None and toml.startswith("CKPT:"):
            before[name] = (ck, write_checkpoint(ck, toml[5:]))
        elif toml not in (None, "BUG"):
            cfg.write_text(toml, encoding="utf-8")
        fill = {"tmp": str(tmp), "file": str(tmp / "plain.txt"),
                "binary": str(tmp / "binary.toml"), "utf16": str(tmp / "utf16.toml"),
                "cfg": str(cfg), "ck": str(ck)}
        calls.append(([a.format(**fill) for a in argv], toml == "BUG"))
    proc = subprocess.run([sys.executable, "-c", RUNNER, json.dumps(calls)],
                          capture_output=True, text=True, timeout=600, cwd=tmp)
    assert proc.returncode == 0, proc.stderr[-3000:]
    out = dict(zip([c[0] for c in CASES], json.loads(proc.stdout)))
    for name, (ck, files) in before.items():     # nothing overwritten
        out[name]["unchanged"] = all((ck / f).read_bytes() == b for f, b in files.items()) \
            and sorted(p.name for p in ck.iterdir() if not p.name.startswith(".")) == \
            sorted(files)
    return out


@pytest.mark.parametrize("name, argv, toml, status, pattern", CASES,
                         ids=[c[0] for c in CASES])
def test_bad_input(results, name, argv, toml, status, pattern):
    """Each row of CASES through the real CLI in one subprocess, against the table itself:
    the exit status, one stderr line starting "jbeam" that matches the row's pattern, no
    traceback, nothing half-printed under --json, a spoiled checkpoint left unchanged;
    the good case prints to stdout only, the --debug internal error raises."""
    import re

    got = results[name]
    assert got["status"] == status, got
    if status == "raised":
        assert re.search(pattern, got["stderr"]), got
        return
    err = got["stderr"]
    assert "Traceback" not in err
    if status == GOOD:
        assert err == "" and got["stdout"]
        return
    assert len(err.strip().splitlines()) == 1, err      # one line
    assert err.startswith("jbeam"), err                 # names the command
    assert re.search(pattern, err), err
    assert got.get("unchanged", True), "a checkpoint was changed"
    if "--json" in argv:
        assert got["stdout"] == "", got["stdout"]       # nothing half-printed


def test_config_show_is_the_effective_configuration(results):
    """`jbeam config --show --config` prints the effective configuration: the file's
    n_elements = 16 labelled "(from file)" and the default actuator centres with their
    unit - against the TOML the case wrote and default_config()."""
    out = results["config show"]["stdout"]
    assert "n_elements = 16" in out and "(from file)" in out
    assert "actuator_centres = [0.0375, 0.0875]" in out and "[m]" in out


def test_estimates_grow_with_the_sizes():
    """Invariant: the estimates grow with n_elements, N and n_designs; a million-design
    sweep announces itself (over 20 s) but fits in memory."""
    from jbeam.config import config_from_dict, paper_config
    from jbeam.limits import ANNOUNCE_SECONDS, check_estimate, estimate

    paper = paper_config()
    e = [estimate(config_from_dict({"beam": {"n_elements": n}}), "modes")
         for n in (8, 512, 4096)]
    assert e[0].bytes < e[1].bytes < e[2].bytes and e[0].seconds < e[2].seconds
    N = [estimate(config_from_dict({"control": {"N": n}}), "design") for n in (10, 200)]
    assert N[1].seconds > N[0].seconds and N[1].bytes > N[0].bytes
    big = estimate(paper, "sweep", n_designs=1_000_000)
    assert big.seconds > ANNOUNCE_SECONDS and big.bytes < 2e9
    check_estimate(big, memory=16e9)
    with pytest.raises(ValueError, match="too large for this machine"):
        check_estimate(estimate(paper, "sweep", n_designs=100_000_000), memory=16e9)


def test_a_checkpoint_of_another_run_shape_is_refused(tmp_path):
    """The checks that need the run: its hash, starts, steps and the parameter shapes
    (a hand-edited checkpoint with the right hash but wrong-shape arrays)."""
    import numpy as np

    from jbeam.errors import ConfigError
    from jbeam.search.optimize import _load_checkpoint

    write_checkpoint(tmp_path)
    like = {"p": [np.zeros((1, 2))], "bp": [np.zeros((1, 2))], "o": [np.zeros((1, 2))]}
    meta, arrays = _load_checkpoint(tmp_path, "h", like=like, starts=1, steps=2)
    assert meta["step"] == 1 and arrays["p0"].shape == (1, 2) and "_meta" not in arrays
    with pytest.raises(ConfigError, match=r"array 'p0' has shape \(1, 2\), expected \(1, 3\)"):
        _load_checkpoint(tmp_path, "h", like=dict(like, p=[np.zeros((1, 3))]), starts=1,
                         steps=2)
    with pytest.raises(ConfigError, match=r"holds 1 starts; this run has 2"):
        _load_checkpoint(tmp_path, "h", like=like, starts=2, steps=2)
    with pytest.raises(ConfigError, match=r"has 1 arrays o0\.\., expected 2"):
        _load_checkpoint(tmp_path, "h", like=dict(like, o=[np.zeros((1, 2))] * 2),
                         starts=1, steps=2)
    with pytest.raises(ConfigError, match="different configuration"):
        _load_checkpoint(tmp_path, "other", like=like, starts=1, steps=2)


def _tiny_result(base, history):
    from jbeam.design.objective import DesignSpace, LossWeights
    from jbeam.search.optimize import OptimizeResult, OptimizeSettings

    tau = float(base.control.tau)
    return OptimizeResult(
        best=None, candidates=[], history=history, N_history=np.full(history.shape, 10),
        winner=None, space=DesignSpace(tau_min=tau / 4, tau_max=2 * tau, n_max=10),
        weights=LossWeights(), settings=OptimizeSettings(starts=1, steps=2), nu=3,
        evaluations=2, stopped=None, seconds=0.1)


def test_optimize_that_certifies_nothing_exits_3_and_lists_only_real_files(
        tmp_path, monkeypatch, capsys):
    """jbeam optimize with an optimizer that certifies nothing (planted): exit 3, the
    reasons on stderr, every path of the 'wrote' line exists, a stale best.toml of an
    earlier run is removed rather than left to pass as this run's, and optimize.json is
    strict JSON (a NaN in the history is null)."""
    import jbeam.io.optimize_report as rep
    from jbeam.cli import main
    from jbeam.design.certify import EXIT_NOT_CERTIFIED

    out = tmp_path / "o"
    out.mkdir()
    (out / "best.toml").write_text("# an earlier run's\n")
    seen = {}
    monkeypatch.setattr(rep, "optimize", lambda base, **kw: seen.update(kw) or _tiny_result(
        base, np.array([[2.0, np.nan]])))
    status = main(["optimize", "--out", str(out), "--steps", "2", "--starts", "1",
                   "--no-exhaustive"])
    captured = capsys.readouterr()
    assert status == EXIT_NOT_CERTIFIED, captured
    assert seen["settings"].exhaustive_max == 0     # --no-exhaustive: no brute force
    assert "jbeam optimize: not certified" in captured.err
    wrote = [line for line in captured.out.splitlines() if line.startswith("wrote ")]
    assert len(wrote) == 1, captured.out
    paths = [p.strip() for p in wrote[0][len("wrote "):].split(",")]
    assert paths and all(Path(p).is_file() for p in paths), paths
    assert str(out / "optimize.json") in paths
    assert not (out / "best.toml").exists() and not (out / "optimize_response.png").exists()
    text = (out / "optimize.json").read_text()
    data = json.loads(text, parse_constant=lambda c: pytest.fail(f"non-strict JSON {c}"))
    assert data["history"] == [[2.0, None]]


def test_signals_give_130_and_143(tmp_path, monkeypatch, capsys):
    """Ctrl-C and SIGTERM through the real CLI: SIGTERM is raised like Ctrl-C (so the
    optimizer saves its checkpoint) and exits 143; an interrupted run exits 130 and
    says how to resume."""
    import os
    import signal
    import time

    import jbeam.io.optimize_report as rep
    from jbeam.cli import main
    from jbeam.search.optimize import InterruptedRun

    def terminated(base, **kw):
        os.kill(os.getpid(), signal.SIGTERM)
        time.sleep(5)           # the handler raises before this ends
        raise AssertionError("SIGTERM was not delivered")

    def interrupted(base, **kw):
        raise InterruptedRun("interrupted at step 1/2; the checkpoint is in x; rerun the "
                             "same command with --resume to continue", signum=signal.SIGINT)

    argv = ["optimize", "--steps", "2", "--starts", "1", "--no-exhaustive", "--out"]
    monkeypatch.setattr(rep, "optimize", terminated)
    assert main(argv + [str(tmp_path / "a")]) == 143
    assert "jbeam optimize: terminated" in capsys.readouterr().err
    assert signal.getsignal(signal.SIGTERM) is signal.SIG_DFL   # restored
    monkeypatch.setattr(rep, "optimize", interrupted)
    assert main(argv + [str(tmp_path / "b")]) == 130
    assert "--resume" in capsys.readouterr().err


def test_optimize_estimate_counts_starts_steps_brute_force_and_certification():
    """The optimize estimate grows by its per-start-step cost for every extra start and
    step, counts every brute-force layout (420 on the paper's beam: an itertools count of
    distinct-element placements here) and every certification, the local search of the
    best start, every gain solve and check once per member of a [robust] family; 4096
    starts is no longer announced as minutes (issue 19: "~3 min" for a ~45 min run)."""
    import itertools

    from jbeam.config import paper_config
    from jbeam.limits import (
        OPT_CERTIFY,
        OPT_CERTIFY_TOP,
        OPT_LAYOUT,
        OPT_SCREEN,
        OPT_START_STEP,
        OPT_STEP,
        brute_force_layouts,
        estimate,
        optimize_seconds,
    )

    paper = paper_config()
    count = sum(1 for a in itertools.combinations(range(8), 2)
                for s in itertools.combinations([e for e in range(8) if e not in a], 2))
    assert brute_force_layouts(paper) == count == 420
    base = estimate(paper, "optimize")
    more = estimate(paper, "optimize", starts=16, steps=60)
    assert more.seconds - base.seconds == pytest.approx(
        OPT_STEP * 40 + OPT_START_STEP * (16 * 60 - 8 * 20))
    lean = estimate(paper, "optimize", exhaustive=False)
    full_phases = optimize_seconds(paper)
    lean_phases = optimize_seconds(paper, exhaustive=False)   # a screen, no brute force
    assert full_phases["brute force"] == pytest.approx(OPT_LAYOUT * 420)
    assert lean_phases["screen"] == pytest.approx(OPT_LAYOUT * (OPT_SCREEN + 1))
    assert lean_phases["brute force"] == full_phases["screen"] == 0
    # the best start gets the local search, with a brute force or without
    assert lean_phases["local search"] == pytest.approx(full_phases["local search"])
    # a [robust] family of 5 members: every gain solve is on 5 members
    fam = dataclasses.replace(paper, robust=dataclasses.replace(
        paper.robust, face_modulus=0.1, members=5))
    fam_phases = optimize_seconds(fam)
    for phase in ("brute force", "gradient steps", "local search", "certification"):
        assert fam_phases[phase] == pytest.approx(5 * full_phases[phase])
    assert "[robust].members=5" in estimate(fam, "optimize").driver
    # the brute force's extra certifications (3 more: its best ones) on top of the phases
    assert full_phases["certification"] - lean_phases["certification"] == pytest.approx(
        OPT_CERTIFY_TOP * OPT_CERTIFY)
    assert base.seconds - lean.seconds > (sum(full_phases.values())
                                          - sum(lean_phases.values()))
    big = estimate(paper, "optimize", starts=4096, steps=30)   # issue 19's ~45 min run
    assert big.seconds > 40 * 60 and "--starts 4096" in big.driver and big.knob == "--starts"
    assert 30 < base.seconds < 150    # the measured default run: 58 s from a cold cache
