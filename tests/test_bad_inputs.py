"""Bad inputs through the real CLI, table-driven (issue 12): one line, the right status.

Every case runs ``jbeam.cli.main([...])`` in ONE fresh subprocess (so the CLI starts as
on a user's machine, with its own JAX configuration), which reports each case's exit
status, stderr and stdout as JSON. The reference is the table itself: the exit status,
a pattern the one-line message must match, and no traceback. The memory check is made
deterministic by giving the runner 16 GB of "available" memory.
"""

import json
import subprocess
import sys
import textwrap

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
     "[patches]\nlength = 0.06\n", USER, r"overlap by 10 mm|past the clamp|overhangs"),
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


@pytest.fixture(scope="module")
def results(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("bad")
    (tmp / "plain.txt").write_text("not a directory")
    (tmp / "binary.toml").write_bytes(bytes(range(256)))
    calls = []
    for k, (_, argv, toml, _, _) in enumerate(CASES):
        cfg = tmp / f"case{k}.toml"
        if toml not in (None, "BUG"):
            cfg.write_text(toml)
        fill = {"tmp": str(tmp), "file": str(tmp / "plain.txt"),
                "binary": str(tmp / "binary.toml"), "cfg": str(cfg)}
        calls.append(([a.format(**fill) for a in argv], toml == "BUG"))
    proc = subprocess.run([sys.executable, "-c", RUNNER, json.dumps(calls)],
                          capture_output=True, text=True, timeout=600, cwd=tmp)
    assert proc.returncode == 0, proc.stderr[-3000:]
    return dict(zip([c[0] for c in CASES], json.loads(proc.stdout)))


@pytest.mark.parametrize("name, argv, toml, status, pattern", CASES,
                         ids=[c[0] for c in CASES])
def test_bad_input(results, name, argv, toml, status, pattern):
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


def test_config_show_is_the_effective_configuration(results):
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
