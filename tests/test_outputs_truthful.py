"""Outputs that tell the truth: a controller is paired only with its own plant, a mistyped
option is answered the way command-line tools answer it, and the README's numbers are
printed by something that can fail (issue 31).

References: the configuration's own values (what each file must record), files written by
``write_controller`` / ``write_plant`` from the session's ``paper_certified`` design
(tests/conftest.py; only its configuration is varied, no design is run here), argparse's
own error form (``usage:`` line, ``PROG: error: ...``, exit status 2) and the README's
text.
"""

import dataclasses
import json
import re
import warnings
from pathlib import Path

import numpy as np
import pytest
from conftest import config_labels

from jbeam.config import default_config, paper_config
from jbeam.io.controller import (
    controller_dict,
    design_description,
    plant_fingerprint,
    plant_record,
    write_controller,
    write_plant,
)
from jbeam.io.interop import (
    PairingNotCheckedWarning,
    check_pair,
    load_controller,
    load_plant,
)

# --------------------------------------------------------------------------- item 1: pairing


@pytest.fixture(scope="module")
def cd(paper_certified):
    return paper_certified


def _with(cd, **config_changes):
    """The certified design with its configuration changed (K and the model are cd's:
    only what the written files record differs)."""
    return dataclasses.replace(cd, config=dataclasses.replace(cd.config, **config_changes))


def _two_modes(cd):
    """cd's files claiming a 2-mode design model (the control's per-mode lists cut to two)."""
    c = cd.config
    control = dataclasses.replace(c.control,
                                  target_damping=np.asarray(c.control.target_damping)[:2],
                                  frequency_ratio=None)
    return _with(cd, n_modes=2, control=control)


def _other_plants(cd) -> dict:
    """Designs whose files record another plant than cd's, one field each, with the
    field check_pair must name."""
    c = cd.config
    return {
        "patches.actuator_centres_m": _with(cd, patches=dataclasses.replace(
            c.patches, actuator_centres=np.array([0.0125, 0.0875]))),
        "beam.length_m": _with(cd, beam=dataclasses.replace(c.beam, length=0.3)),
        "beam.n_elements": _with(cd, beam=dataclasses.replace(c.beam, n_elements=16)),
        "design_model.n_modes": _two_modes(cd),
        "damping.rayleigh_beta_s": _with(cd, rayleigh_beta=2e-4),
        "sampling.tau_s": _with(cd, control=dataclasses.replace(c.control, tau=0.005)),
    }


def test_plant_record_holds_the_configuration_it_was_built_from():
    """plant_record reads the configuration: the default config's beam, patch centres,
    n_modes, chain, tau and N; its fingerprint is the same for the same plant (also after
    a last-digit round-off, as a TOML round trip gives), and changes when any one field
    that builds the plant changes; the disturbance and the voltage limit do not change it
    (they change the certificate, not the plant)."""
    cfg = default_config()
    rec = plant_record(cfg)
    assert rec["patches"]["actuator_centres_m"] == [0.0375, 0.0875]
    assert rec["patches"]["sensor_centres_m"] == [0.1375, 0.1875]
    assert rec["beam"]["length_m"] == 0.2 and rec["beam"]["n_elements"] == 8
    assert rec["design_model"]["n_modes"] == 3
    assert rec["sensor_chain"] == {"amplifier": "charge", "gain": 1e9, "gain_units": "V/C"}
    assert rec["sampling"] == {"tau_s": 0.004, "N": 10}
    assert rec["fingerprint"] == plant_fingerprint(rec)
    assert design_description(cfg)["plant"] == rec
    nudged = dataclasses.replace(cfg, patches=dataclasses.replace(
        cfg.patches, actuator_centres=np.array([0.0375, 0.0875]) * (1 + 1e-15)))
    assert plant_record(nudged)["fingerprint"] == rec["fingerprint"]
    same_plant = dataclasses.replace(cfg, voltage_limit=150.0, disturbance_impulse=3e-4)
    assert plant_record(same_plant) == rec
    changed = [
        dataclasses.replace(cfg, beam=dataclasses.replace(cfg.beam, width=0.03)),
        dataclasses.replace(cfg, patches=dataclasses.replace(cfg.patches, length=0.02)),
        dataclasses.replace(cfg, rayleigh_alpha=0.002),
        dataclasses.replace(cfg, sensor_amplifier="current"),
        dataclasses.replace(cfg, control=dataclasses.replace(cfg.control, N=9)),
        dataclasses.replace(cfg, beam=dataclasses.replace(cfg.beam, bottom_face=(
            dataclasses.replace(cfg.beam.bottom_face, thickness=0.0012)))),
    ]
    prints = {plant_record(c)["fingerprint"] for c in changed}
    assert len(prints) == len(changed) and rec["fingerprint"] not in prints
    # the paper's setting differs from the default problem in the sensor amplifier only,
    # as far as the plant goes (its timing, tap and gain route are not the plant's)
    assert plant_record(paper_config()) == plant_record(changed[3])


def test_controller_of_another_plant_is_refused_naming_both_files_and_the_field(cd, tmp_path):
    """controller.json written for another layout, beam, mesh, number of modes, damping
    or tau than plant.npz (the same sensor chain) is refused by load_plant(controller=)
    and check_pair with one line naming both files and the field that differs, the
    controller's and the plant's values; the matching pair passes without a warning."""
    p_path = write_plant(cd, tmp_path / "plant.npz")
    plant = load_plant(p_path)
    for field, other in _other_plants(cd).items():
        c_path = write_controller(other, tmp_path / f"{field}.json")
        ctrl = load_controller(c_path)
        with pytest.raises(ValueError) as err:
            load_plant(p_path, controller=ctrl)
        msg = str(err.value)
        assert "\n" not in msg
        assert msg.startswith(f"{c_path} and {p_path} are not from the same plant: "
                              f"{field} is "), msg
        assert f" in {c_path} but " in msg and f" in {p_path}" in msg
        with pytest.raises(ValueError, match=re.escape(field)):
            check_pair(ctrl, plant)
    moved = load_controller(tmp_path / "patches.actuator_centres_m.json")
    with pytest.raises(ValueError, match=re.escape(
            "patches.actuator_centres_m is [0.0125, 0.0875] in ")):
        check_pair(moved, plant)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        same = load_controller(write_controller(cd, tmp_path / "controller.json"))
        assert load_plant(p_path, controller=same).designed_for == plant.designed_for


def test_the_loop_builders_refuse_another_plants_controller(cd, tmp_path):
    """lifted_closed_loop and intersample_response (python-control) refuse a controller
    of another patch layout, as load_plant(controller=) does."""
    pytest.importorskip("control")
    from jbeam.io.interop import intersample_response, lifted_closed_loop

    plant = load_plant(write_plant(cd, tmp_path / "plant.npz"))
    moved = load_controller(write_controller(
        _other_plants(cd)["patches.actuator_centres_m"], tmp_path / "moved.json"))
    with pytest.raises(ValueError, match="not from the same plant: patches.actuator"):
        lifted_closed_loop(plant, moved)
    with pytest.raises(ValueError, match="not from the same plant: patches.actuator"):
        intersample_response(plant, moved, n_periods=2, r0=1e-4)


def _strip_record(c_path, p_path, tmp_path, *, all_of_it=False):
    """Old-style copies of a controller.json and a plant.npz: without
    designed_for["plant"] (version 2 before the record), or without designed_for at all
    (version 1)."""
    raw = json.loads(c_path.read_text())
    if all_of_it:
        raw.pop("designed_for")
        raw["version"] = 1
    else:
        raw["designed_for"].pop("plant")
    old_c = tmp_path / f"old_{c_path.stem}.json"
    old_c.write_text(json.dumps(raw))
    with np.load(p_path) as f:
        arrays = {k: f[k] for k in f.files}
    described = json.loads(str(arrays.pop("designed_for")))
    if not all_of_it:
        described.pop("plant")
        arrays["designed_for"] = np.array(json.dumps(described))
    old_p = tmp_path / f"old_{p_path.stem}.npz"
    np.savez(old_p, **arrays)
    return old_c, old_p


def test_older_files_pair_on_what_they_carry_and_say_what_was_not_checked(cd, tmp_path):
    """Files written before the plant record (version 2 without designed_for.plant, and
    version 1 without designed_for) load and pair with a PairingNotCheckedWarning naming
    the old file and what was not compared; what every file carries is still compared:
    another n_modes (design_model) or another tau is refused, naming both files and the
    field; another layout cannot be seen and is only warned about, as documented."""
    c_path = write_controller(cd, tmp_path / "controller.json")
    p_path = write_plant(cd, tmp_path / "plant.npz")
    new_ctrl = load_controller(c_path)
    for all_of_it in (False, True):
        old_c, old_p = _strip_record(c_path, p_path, tmp_path, all_of_it=all_of_it)
        old_plant = load_plant(old_p)
        with pytest.warns(PairingNotCheckedWarning, match=re.escape(
                f"{old_p} predates jbeam's plant record (designed_for.plant): "
                "controller.json and old_plant.npz were paired on tau, N and the sizes "
                "only")):
            load_plant(old_p, controller=new_ctrl)
        with pytest.warns(PairingNotCheckedWarning, match=re.escape(f"{old_c} and {old_p} "
                                                                    "predate")):
            check_pair(load_controller(old_c), old_plant)
        others = _other_plants(cd)
        moved_c, _ = _strip_record(write_controller(others["patches.actuator_centres_m"],
                                                    tmp_path / "moved.json"),
                                   p_path, tmp_path, all_of_it=all_of_it)
        with pytest.warns(PairingNotCheckedWarning):
            check_pair(load_controller(moved_c), old_plant)      # not visible: warned
        slow_c, _ = _strip_record(write_controller(others["sampling.tau_s"],
                                                   tmp_path / "slow.json"),
                                  p_path, tmp_path, all_of_it=all_of_it)
        with pytest.raises(ValueError, match=re.escape(
                f"{slow_c} and {old_p} are not from the same plant: sampling.tau_s is "
                f"0.005 in {slow_c} but 0.004 in {old_p}")):
            check_pair(load_controller(slow_c), old_plant)
    modes_c, modes_p = _strip_record(write_controller(_two_modes(cd),
                                                      tmp_path / "modes.json"),
                                     p_path, tmp_path)
    with pytest.raises(ValueError, match=r"design_model\.n_modes is 2 in .* but 3 in "):
        check_pair(load_controller(modes_c), load_plant(modes_p))


def test_controller_json_and_plant_npz_record_the_same_plant(cd, tmp_path):
    """What jbeam writes: controller.json's and plant.npz's designed_for.plant are the
    same record, plant_record of the design's configuration, whose tau and N are the
    file's own tau_s / N (so a file's record is not a stale copy)."""
    raw = controller_dict(cd)
    with np.load(write_plant(cd, tmp_path / "plant.npz")) as f:
        in_plant = json.loads(str(f["designed_for"]))["plant"]
        tau, N = float(f["tau"]), int(f["N"])
    assert raw["designed_for"]["plant"] == in_plant == json.loads(json.dumps(
        plant_record(cd.config)))
    assert in_plant["sampling"] == {"tau_s": raw["tau_s"], "N": raw["N"]} == \
        {"tau_s": tau, "N": N}
    assert in_plant["patches"]["actuator_centres_m"] == raw["layout"]["actuator_centres_m"]


# --------------------------------------------------------------------------- item 2: typos


MISTYPED = [
    (["desing"], "jbeam", "argument COMMAND: invalid choice: 'desing'", "'design'"),
    (["design", "--outt", "x"], "jbeam design", "unrecognized arguments: --outt x", "--out"),
    (["optimize", "--step", "5"], "jbeam optimize", "unrecognized arguments: --step 5",
     "--steps"),
    (["sweep", "--n-design=3"], "jbeam sweep", "unrecognized arguments: --n-design=3",
     "--n-designs"),
    (["design", "--outt", "x", "--jsn"], "jbeam design",
     "unrecognized arguments: --outt x --jsn", "--out (for --outt), --json (for --jsn)"),
    (["design", "--zzzzzz"], "jbeam design", "unrecognized arguments: --zzzzzz", None),
    (["frobnicate"], "jbeam", "argument COMMAND: invalid choice: 'frobnicate'", None),
]


def _argparse_line(prog: str, options: list[str], argv: list[str]) -> str:
    """What a plain argparse parser named ``prog`` with ``options`` says for ``argv``:
    its ``PROG: error: ...`` line (the line after its usage)."""
    import argparse
    import contextlib
    import io

    plain = argparse.ArgumentParser(prog=prog, allow_abbrev=False)
    for o in options:
        plain.add_argument(o)
    err = io.StringIO()
    with contextlib.redirect_stderr(err), pytest.raises(SystemExit) as stop:
        plain.parse_args(argv)
    assert stop.value.code == 2
    usage, line = err.getvalue().strip().splitlines()
    assert usage.startswith(f"usage: {prog}")
    return line


@pytest.mark.parametrize("argv, prog, said, suggestion", MISTYPED,
                         ids=[" ".join(c[0]) for c in MISTYPED])
def test_a_mistyped_command_or_option_is_refused_with_the_closest_name(
        argv, prog, said, suggestion, monkeypatch, capsys):
    """A mistyped command or option (jbeam desing, design --outt x, optimize --step 5:
    before, --step was taken as an abbreviation of --steps and a whole optimize ran)
    exits 2 before any work with argparse's "PROG: error: MESSAGE" line, on one line of
    stderr, naming the command whose options were mistyped, followed by difflib's
    closest accepted name where one is close and nothing where none is; then the pointer
    to that command's --help."""
    import jbeam.cli as cli

    ran = []
    monkeypatch.setattr(cli, "_run", lambda args, prog: ran.append(args) or 0)
    with pytest.raises(SystemExit) as stop:
        cli.main(argv)
    err = capsys.readouterr().err
    assert stop.value.code == 2 and not ran
    assert len(err.strip().splitlines()) == 1, err
    line = err.strip()
    assert line.startswith(f"{prog}: error: {said}"), line
    assert line.endswith(f" (see {prog} --help)")
    if suggestion is None:
        assert "did you mean" not in line
    else:
        assert f"; did you mean {suggestion}?" in line


def test_the_error_line_is_argparses_own(monkeypatch, capsys):
    """Reference: a plain argparse parser's error line for the same mistyped option is
    the start of jbeam's line (jbeam adds the suggestion and the --help pointer; it
    leaves out argparse's usage line, as every one-line user error of jbeam does)."""
    import jbeam.cli as cli

    monkeypatch.setattr(cli, "_run", lambda args, prog: 0)
    with pytest.raises(SystemExit):
        cli.main(["design", "--outt", "x"])
    ours = capsys.readouterr().err.strip()
    theirs = _argparse_line("jbeam design", ["--out", "--config"], ["--outt", "x"])
    assert ours.startswith(theirs + ";"), (ours, theirs)
    args, extras = cli._build_parser().parse_known_args(["design", "--out", "x"])
    assert extras == [] and args.out == "x"          # what is typed right still parses


# --------------------------------------------------------------------------- item 3: README

README = Path(__file__).resolve().parents[1] / "README.md"


def _readme() -> str:
    return README.read_text()


def _section(title: str) -> str:
    """The README's section ``## title`` up to the next ``## `` heading."""
    text = _readme()
    sec = text[text.index(f"## {title}"):]
    return sec[:sec.index("\n## ", 3)]


def _blocks(title: str, lang: str = "python") -> list[str]:
    return re.findall(rf"```{lang}\n(.*?)```", _section(title), re.S)


def _says(*phrases: str) -> None:
    """The README says each phrase (line breaks read as spaces)."""
    flat = " ".join(_readme().split())
    for phrase in phrases:
        assert " ".join(phrase.split()) in flat, phrase


def test_readme_modes_and_the_papers_table_3(capsys):
    """`jbeam modes` (in process) prints the README's 62.63, 392.92, 1102.54 Hz bending
    modes with the first axial mode 7th at 5657 Hz; jbeam/data/printed_plant.json's
    Table 3 holds the README's 39.22, 73.52, 116.86 Hz, whose ratios are 1 : 1.87 : 2.98."""
    from jbeam.cli import main
    from jbeam.model.paper import printed_plant

    assert main(["modes", "--json", "--n-modes", "7"]) == 0
    got = json.loads(capsys.readouterr().out)
    f, kinds = got["freqs_hz"], got["kinds"]
    assert kinds == ["bending"] * 6 + ["axial"]
    bending = ", ".join(f"{x:.2f}" for x in f[:3])
    _says(f"`jbeam modes`: {bending} Hz (bending; the first axial mode is the 7th, at "
          f"{f[6]:.0f} Hz)")
    assert bending == "62.63, 392.92, 1102.54"
    table3 = printed_plant()["table3"]["natural_freq_hz"]
    r = [x / table3[0] for x in table3]
    _says(f"Table 3 prints {', '.join(f'{x:.2f}' for x in table3)} Hz, whose ratios "
          f"(1 : {r[1]:.2f} : {r[2]:.2f})")


def test_readme_size_limits_are_what_jbeam_limits_computes():
    """The Limits paragraph's examples, computed by jbeam.limits (the CLI's estimator):
    1024 elements ~1.2 GB and ~1 min; 10000 elements ~58 GB and ~15 h, refused by the
    6 h limit on any machine; the LMI at N = 160, d = 322: 12 s and 0.8 GB, ~1.4 GB for
    the whole design; N = 1000 ~193 GB, refused below ~240 GB free, not above; a sweep
    2.5e-4 s per design; the 80 % memory, 6 h and 20 s thresholds; the gain step's
    4 s + 3 s per start (+ 25 s on a first run); the CLI's --seed, --n-designs and --steps
    ranges."""
    from jbeam.cli import _build_parser
    from jbeam.config import config_from_dict
    from jbeam.errors import ConfigError
    from jbeam.limits import (
        ANNOUNCE_SECONDS,
        MAX_SECONDS,
        _lmi,
        check_estimate,
        design_gain_seconds,
        estimate,
    )

    e1024 = estimate(config_from_dict({"beam": {"n_elements": 1024}}), "modes")
    assert round(e1024.bytes / 1e9, 1) == 1.2 and round(e1024.seconds / 60) == 1
    e10k = estimate(config_from_dict({"beam": {"n_elements": 10000}}), "modes")
    assert round(e10k.bytes / 1e9) == 58 and round(e10k.seconds / 3600) == 15
    with pytest.raises(ConfigError, match="exceeds the 6 h limit"):
        check_estimate(e10k, memory=1e13)
    n160 = config_from_dict({"control": {"N": 160}})
    b, s = _lmi(n160, 160)
    assert (round(s), round(b / 1e9, 1)) == (12, 0.8)
    assert round(estimate(n160, "design").bytes / 1e9, 1) == 1.4
    e1000 = estimate(config_from_dict({"control": {"N": 1000}}), "design")
    assert round(e1000.bytes / 1e9) == 193
    with pytest.raises(ConfigError, match="memory available"):
        check_estimate(e1000, memory=235e9)
    check_estimate(e1000, memory=245e9)
    base = default_config()
    per = (estimate(base, "sweep", n_designs=20_000).seconds
           - estimate(base, "sweep", n_designs=10_000).seconds) / 10_000
    assert per == pytest.approx(2.5e-4, rel=1e-9)
    assert (MAX_SECONDS, ANNOUNCE_SECONDS) == (6 * 3600.0, 20.0)
    from jbeam.limits import Estimate

    check_estimate(Estimate(0.79e9, 1.0, "x"), memory=1e9)
    with pytest.raises(ConfigError):
        check_estimate(Estimate(0.81e9, 1.0, "x"), memory=1e9)
    assert design_gain_seconds(base) == 4.0 + 2 * 3.0
    assert design_gain_seconds(base, compiled=False) == 4.0 + 2 * 3.0 + 25.0
    _says("1024 elements: ~1.2 GB, ~1 min; 10000 elements: ~58 GB and ~15 h, refused",
          "d = 322: 12 s and 0.8 GB, ~1.4 GB for the whole `jbeam design`; N = 1000: "
          "~193 GB, refused on a machine with less than ~240 GB free",
          "a sweep ~2.5e-4 s per design", "more than 80 % of the available memory or more "
          "than 6 h", "one longer than 20 s", "4 s + 3 s per start, per 8 elements, and "
          "25 s more on a first run", "`--seed` in 0..2^32-1, `--n-designs` in 1..10^8, "
          "`--steps` in 1..10^5")
    parser = _build_parser()
    for argv, ok in ((["optimize", "--seed", str(2**32 - 1)], True),
                     (["optimize", "--seed", str(2**32)], False),
                     (["sweep", "--n-designs", str(10**8)], True),
                     (["sweep", "--n-designs", str(10**8 + 1)], False),
                     (["optimize", "--steps", str(10**5)], True),
                     (["optimize", "--steps", str(10**5 + 1)], False),
                     (["optimize", "--steps", "0"], False)):
        if ok:
            parser.parse_known_args(argv)
        else:
            with pytest.raises(SystemExit):
                parser.parse_known_args(argv)


def test_readme_phases_odds_layouts_and_plausible_ranges():
    """The design-problem numbers the README quotes, against the code that sets them: 32
    arrival phases on the gradient path and 256 at certification
    (jbeam.control.arrival), the voltage penalty's first 24 periods (LossWeights), the
    odds 1 - T/tau = 7 in 8 that no sample falls inside the default 0.5 ms tap at
    tau = 4 ms, 420 brute-force layouts on the paper's beam and the 5000 cap
    (jbeam.limits), and the plausible ranges of a length, d15 and a modulus
    (jbeam.config.plausibility)."""
    from fractions import Fraction

    from jbeam.config import plausibility
    from jbeam.control.arrival import PHASES_CERTIFY, PHASES_GRADIENT
    from jbeam.design.objective import LossWeights
    from jbeam.limits import OPT_EXHAUSTIVE_MAX, brute_force_layouts

    assert (PHASES_GRADIENT, PHASES_CERTIFY) == (32, 256)
    _says("(32 phases on the gradient path, 256 at certification")
    periods = {f.name: f.default for f in dataclasses.fields(LossWeights)}
    assert periods["voltage_periods"] == 24
    _says("where a period past the barrier's first 24 exceeds the limit")
    cfg = default_config()
    odds = 1 - Fraction(cfg.disturbance_duration).limit_denominator(10**6) / \
        Fraction(float(cfg.control.tau)).limit_denominator(10**6)
    assert odds == Fraction(7, 8)
    _says("7 in 8 for the default 0.5 ms against tau = 4 ms")
    assert brute_force_layouts(cfg) == 420 and OPT_EXHAUSTIVE_MAX == 5000
    _says("the paper's 8-element beam, 420 layouts", "more than 5000 layouts")
    ranges = plausibility.PLAUSIBLE
    assert ranges[("beam", "length")][:2] == (1e-3, 100.0)
    assert ranges[("piezo", "d15")][:2] == (1e-13, 1e-7)
    assert {ranges[("faces", k)][:2] for k in ("youngs_modulus", "shear_modulus")} == \
        {(1e8, 1.5e12)}
    _says("a millimetre to 100 m, |d15| from 1e-13 to 1e-7 m/V, moduli from 1e8 Pa to "
          "1.5e12 Pa")


def test_readme_the_papers_lmi_design_read_as_strain_at_its_worst_phase():
    """The design-problem table's amplifier row, read as strain: the paper's LMI design
    with a charge amplifier and the ideal tap at its worst arrival phase peaks at 585 V
    on the full-order model against 584 V on the 3-mode one (certify, 256 phases). The
    row's 1.6e7 V / 5.2 kV in the paper's own setting are the second Python example's,
    checked below."""
    from jbeam.design.certify import certify

    cfg = dataclasses.replace(paper_config(), sensor_amplifier="charge",
                              disturbance_timing="any")
    s = certify(cfg).summary()
    full, reduced = max(s["peak_voltage_full_order_V"]), max(s["peak_voltage_V"])
    assert (round(full), round(reduced)) == (585, 584)
    _says(f"read as strain, with the tap at its worst arrival phase, {round(full)} V vs "
          f"{round(reduced)} V")


def _comment(code: str, statement: str) -> str:
    """The comment the README writes after ``statement`` (what the line prints)."""
    line = next(ln for ln in code.splitlines() if ln.startswith(statement))
    return line.split("#", 1)[1].strip()


def test_readme_python_examples_print_what_they_say(tmp_path, monkeypatch, capsys):
    """The first two blocks of *Using it from Python*, verbatim, in one namespace: the
    paper's state space has 3 bending modes, 2 inputs and 2 outputs; its LMI design's rho
    and ||K|| are the comment's 0.92447 and 1.86e8 V/V; certify says False with the
    comment's 5159 V on the 3-mode model and 1.604e+07 V on the full-order one; the
    controller.json it writes loads."""
    blocks = _blocks("Using it from Python")
    assert len(blocks) == 3
    monkeypatch.chdir(tmp_path)
    ns = {"__name__": "readme"}
    exec(compile(blocks[0], str(README), "exec"), ns)
    printed = capsys.readouterr().out.split()
    rho, norm = float(printed[0]), float(printed[1])
    want = _comment(blocks[0], 'print(design.summary()["rho_K"]')
    assert want == f"{rho:.5f}, {norm:.3g}".replace("e+0", "e") + " V/V", want
    ss = ns["ss"]
    assert ss.A.shape == (6, 6) and ss.B.shape == (6, 2) and ss.C.shape == (2, 6)
    _says("# 3 bending modes, 2 inputs, 2 outputs")
    exec(compile(blocks[1], str(README), "exec"), ns)
    out = capsys.readouterr().out
    assert out.startswith("False (")
    said = _comment(blocks[1], "print(cd.certified, cd.reasons)")
    reduced, full = re.match(r"False: (\S+) V on the 3-mode model, (\S+) V full order",
                             said).groups()
    assert f"peak actuator voltage {reduced} V on the 3-mode model" in out
    assert f"peak actuator voltage {full} V on the full-order model" in out
    assert load_controller(tmp_path / "controller.json").certificate["certified"] is False
    _says(f"drives {float(full):.2g} V on the full-order model ({float(reduced) / 1e3:.1f} "
          "kV on the 3-mode one)".replace("e+07", "e7"))


# --- slow: the README's examples that design (each ~10-60 s) ----------------------------


@pytest.mark.slow
def test_readme_first_design_certifies_as_it_says(tmp_path, monkeypatch, capsys):
    """*A first design on your own beam*: its my_beam.toml, verbatim, through `jbeam
    design --json` (in process) certifies at the README's loss 0.4647 and 200 V (the
    worst-phase peak on both models rounds to the limit and is within it)."""
    from jbeam.cli import main

    (toml,) = _blocks("A first design on your own beam", "toml")
    (tmp_path / "my_beam.toml").write_text(toml)
    monkeypatch.chdir(tmp_path)
    assert main(["design", "--config", "my_beam.toml", "--json"]) == 0
    cert = json.loads(capsys.readouterr().out)["certification"]
    peaks = cert["peak_voltage_V"] + cert["peak_voltage_full_order_V"]
    assert cert["certified"] and max(peaks) <= 200.0 and round(max(peaks)) == 200
    _says(f"On this file it certifies (loss {cert['loss']:.4f}, 200 V")


@pytest.mark.slow
def test_readme_interop_numbers_are_the_default_designs(tmp_path, monkeypatch, capsys):
    """The interop example, verbatim, on `jbeam design --out results/design` of the
    default beam (in process): it prints the comments' numbers (rho 0.91989 from the
    poles and the certificate; the tip peaks 1.16e-05 m at the samples and 1.22e-05 m on
    the fine grid), and the prose's 11.6 um, 12.2 um and 3.6 ms after the tap has ended,
    inside the first period."""
    from jbeam.cli import main

    monkeypatch.chdir(tmp_path)
    assert main(["design", "--out", "results/design"]) == 0
    capsys.readouterr()
    (code,) = _blocks("Interop with python-control")
    ns = {"__name__": "readme"}
    exec(compile(code, str(README), "exec"), ns)
    lines = capsys.readouterr().out.split("\n")
    assert lines[0] == _comment(code, 'print(chain["label"]')
    rho_poles, rho_cert = map(float, lines[1].split())
    assert _comment(code, "print(np.abs(loop.poles()).max()") == \
        f"{rho_poles:.5f} {rho_cert:.5f}"
    at_samples, between = map(float, lines[2].split())
    assert _comment(code, "print(np.abs(samples.outputs[-1]).max()") == \
        f"{at_samples:.3g} {between:.3g} m"
    fine = ns["fine"]
    t_peak = float(fine.time[np.argmax(np.abs(fine.outputs[-1]))])
    assert t_peak < ns["plant"].tau
    _says(f"the tip peaks at {at_samples * 1e6:.1f} um at the sampling instants and "
          f"{between * 1e6:.1f} um between them (the peak comes {t_peak * 1e3:.1f} ms after "
          "the tap has ended, inside the first period)")


@pytest.mark.slow
def test_readme_gradient_example_certifies_as_it_says(tmp_path, monkeypatch, capsys):
    """*Using it from Python*'s first and third blocks, verbatim: the DesignProblem
    example certifies A1,2/S3,6 at the comment's 0.2953, and that certificate's
    full-order cost is the design-problem section's 0.3557 (the gap it quotes)."""
    blocks = _blocks("Using it from Python")
    monkeypatch.chdir(tmp_path)
    ns = {"__name__": "readme"}
    exec(compile(blocks[0], str(README), "exec"), ns)
    capsys.readouterr()
    exec(compile(blocks[2], str(README), "exec"), ns)
    certified, loss = capsys.readouterr().out.split()
    assert certified == "True"
    assert _comment(blocks[2], "print(cd.certified, cd.loss)") == f"True {float(loss):.4f}"
    full = ns["cd"].summary()["full_order"]["quadratic"]
    _says(f"cost {float(loss):.4f} on the 3-mode model vs {full:.4f} on the full-order one "
          "with the 0.5 ms tap")


# ------------------------------------------------- a new user's run: messages that must hold


def test_reproduce_deflection_range_is_the_min_and_max_of_the_three_peaks():
    """report.md's disturbance paragraph: the "% of the beam" range runs from the smallest
    of the open-loop, G and K peak tips to the largest (planted: 120.6, 51.93 and 207.6 mm
    on a 0.2 m beam -> 26 % to 104 %, not the open loop's 60 %), and the small-deflection
    remark follows the numbers (all, the largest, or none of them far outside it)."""
    from jbeam.io.reproduce import _disturbance_section

    phys = {"peak_tip": {"open": 0.1206, "G": 0.05193, "K": 0.2076},
            "design_impulse": 1e-4}
    text = " ".join(_disturbance_section(phys, 0.2))
    assert "26 % to 104 % of the 0.2 m beam" in text
    assert "60 % to" not in text
    assert "all far outside small-deflection theory" in text
    mixed = {**phys, "peak_tip": {"open": 0.1206, "G": 0.005, "K": 0.2076}}
    text = " ".join(_disturbance_section(mixed, 0.2))
    assert "2 % to 104 %" in text and "the largest far outside" in text
    small = {**phys, "peak_tip": {"open": 0.004, "G": 0.001, "K": 0.002}}
    text = " ".join(_disturbance_section(small, 0.2))
    assert "0 % to 2 % of the 0.2 m beam" in text and "far outside" not in text


_labels = config_labels        # {(section, key): label} of a show_config / best.toml text


def test_a_poisson_computed_from_e_and_g_is_labelled_derived(tmp_path):
    """`jbeam config --config X > shown.toml; jbeam config --config shown.toml`: the shown
    file gives shear_modulus, so the poisson shown beside it (0.33 here, the default is
    0.3) is "(derived)" in `config --show` and in best.toml, never "(default)"; with
    neither given it is the default's; a poisson the file gave is the file's."""
    from jbeam.config import config_from_dict, load_config, read_config_file, show_config
    from jbeam.io.optimize_report import best_toml

    first = config_from_dict({"faces": {"shear_modulus": 193.06e9 / (2 * 1.33)}})
    path = tmp_path / "shown.toml"
    given = {("faces", "shear_modulus")}
    path.write_text(show_config(first, given))
    again = load_config(path)
    given2 = {(s, k) for s, t in read_config_file(path).items() for k in t}
    assert ("faces", "shear_modulus") in given2 and ("faces", "poisson") not in given2
    shown = show_config(again, given2)
    assert "# poisson = 0.33 " in shown
    assert _labels(shown)[("faces", "poisson")] == "derived"
    assert _labels(shown)[("faces", "shear_modulus")] == "from file"
    assert _labels(best_toml(again, given2, again))[("faces", "poisson")] == "derived"
    # a hand-built config with another ratio and no file: derived too
    assert _labels(show_config(first))[("faces", "poisson")] == "derived"
    # neither given: the default 0.3 is the default
    plain = config_from_dict({})
    assert _labels(show_config(plain))[("faces", "poisson")] == "default"
    assert _labels(best_toml(plain))[("faces", "poisson")] == "default"
    # poisson given: the file's
    gave = config_from_dict({"faces": {"poisson": 0.31}})
    assert _labels(show_config(gave, {("faces", "poisson")}))[("faces", "poisson")] == \
        "from file"


def test_best_toml_labels_a_shear_modulus_from_poisson_as_config_show_does():
    """A shear_modulus computed from the input's poisson is "(derived)" in best.toml, as
    `jbeam config --show` labels the same value; the poisson itself is the input's; the
    header says what "(derived)" covers."""
    from jbeam.config import config_from_dict, show_config
    from jbeam.io.optimize_report import BEST_TOML_HEAD, best_toml

    cfg = config_from_dict({"faces": {"poisson": 0.31}})
    given = {("faces", "poisson")}
    best = _labels(best_toml(cfg, given, cfg))
    assert best[("faces", "shear_modulus")] == "derived"
    assert best[("faces", "poisson")] == "from the input config"
    assert _labels(show_config(cfg, given))[("faces", "shear_modulus")] == "derived"
    head = " ".join(line.removeprefix("# ") for line in BEST_TOML_HEAD.splitlines())
    assert "shear_modulus from E and the poisson the input gave" in head


class _FakeCertified:
    """A certify() answer: certified or not, with a loss and reasons."""

    def __init__(self, ok: bool, loss: float):
        self.certified, self.loss = ok, loss

    def summary(self, glossary=True):
        return {"certified": self.certified, "loss": self.loss,
                "reasons": [] if self.certified else ["rho 1.2 on the 3-mode model"]}


class _FakeProblem:
    """The DesignProblem calls certify_brute_force makes, recorded; the layouts whose
    first actuator is in ``fails`` do not certify."""

    def __init__(self, fails):
        self.fails, self.calls = set(fails), []

    def layout(self, act, sen):
        return (tuple(act), tuple(sen))

    def deployed(self, cfg):
        return cfg

    def certify(self, cfg, routes=None):
        self.calls.append((cfg, routes))
        return _FakeCertified(cfg[0][0] not in self.fails, 0.5 + cfg[0][0])


def test_brute_force_certification_says_it_stops_at_the_first_that_certifies():
    """certify_brute_force with planted layouts: it says up front that it certifies the
    brute force's best layouts until one certifies, prints each layout's result (not
    certified and why; certified and its cost, the rest not tried), and stops there -
    the first fails, the second certifies, the third is never certified."""
    import io

    from jbeam.io.optimize_report import certify_brute_force

    top = [{"actuators": [1, 2], "sensors": [9, 12], "loss": 0.37},
           {"actuators": [2, 3], "sensors": [9, 12], "loss": 0.38},
           {"actuators": [3, 4], "sensors": [9, 12], "loss": 0.39}]
    problem, err = _FakeProblem(fails={1}), io.StringIO()
    rows = certify_brute_force(problem, top, 3, file=err)
    text = err.getvalue()
    assert [r["actuators"] for r in rows] == [[1, 2], [2, 3]]
    assert [c[1] for c in problem.calls] == [("zero",), ("zero",)]
    assert text.splitlines()[0].startswith(
        "certifying the brute force's best layouts, best-ranked first, until one certifies")
    assert "layout 1/3: actuators [1, 2] / sensors [9, 12]: not certified (rho 1.2" in text
    assert "layout 2/3: actuators [2, 3] / sensors [9, 12]: certified, cost 2.5" in text
    assert "(the 1 ranked below it not tried)" in text and "3/3" not in text
    silent = io.StringIO()
    certify_brute_force(_FakeProblem(fails={1, 2, 3}), top, 2, file=silent, progress=False)
    assert silent.getvalue() == ""
    err = io.StringIO()
    assert len(certify_brute_force(_FakeProblem(fails={1, 2, 3}), top, 2, file=err)) == 2
    assert "none of them certified" in err.getvalue()


def test_brute_force_certification_takes_a_layout_already_certified_the_same_way():
    """A layout the optimizer certified as its brute-force candidate (base tau and N, from
    K = 0: ``done``) is not certified a second time: its certificate is the row, the
    line says where it came from, and the layouts after it are certified as before."""
    import io

    from jbeam.io.optimize_report import certify_brute_force

    top = [{"actuators": [1, 2], "sensors": [9, 12], "loss": 0.37},
           {"actuators": [2, 3], "sensors": [9, 12], "loss": 0.38}]
    problem, err = _FakeProblem(fails={1}), io.StringIO()
    done = {((1, 2), (9, 12)): _FakeCertified(False, 1.5)}
    rows = certify_brute_force(problem, top, 2, file=err, done=done)
    assert [c[0] for c in problem.calls] == [((2, 3), (9, 12))]      # the first not again
    assert [r["actuators"] for r in rows] == [[1, 2], [2, 3]]
    assert ("layout 1/2: actuators [1, 2] / sensors [9, 12] (its certificate as a "
            "candidate above): not certified") in err.getvalue()


def test_optimize_closing_line_calls_the_brute_forces_number_a_search_loss():
    """The brute-force line of jbeam optimize's summary: the brute force's best number is
    its search loss (the voltage limit as a penalty), not a cost; the certified one is a
    cost (planted: 0.3711 and 0.5869)."""
    from jbeam.io.optimize_report import closing_lines

    ex = {"kind": "exhaustive", "layouts": 66, "tau_s": 0.004, "N": 10,
          "best": {"actuators": [1, 2], "sensors": [9, 12], "loss": 0.3711},
          "certified_top": [], "best_certified": {"loss": 0.5869, "actuators": [1, 3],
                                                  "sensors": [9, 12]}}
    lines = closing_lines({"best": None, "exhaustive": ex, "seconds": 1.0})
    line = next(ln for ln in lines if ln.startswith("brute force ("))
    assert "sensors [9, 12], search loss 0.3711 (the voltage limit as a penalty" in line
    assert "cost 0.3711" not in line
    assert "best certified cost 0.5869" in line


def test_optimize_json_names_the_winning_candidate_apart_from_the_winning_start():
    """optimize.json's "winner" is the index of the start the best design came from, not
    of candidates: winner_candidate is the index into candidates (planted: start 4, the
    third candidate), and the file's about_keys say which is which."""
    from types import SimpleNamespace

    from jbeam.io.optimize_report import OPTIMIZE_KEYS_GLOSSARY, winner_candidate

    a, b, c = object(), object(), object()
    res = SimpleNamespace(best=c, candidates=[a, b, c], winner=4)
    assert winner_candidate(res) == 2
    assert winner_candidate(SimpleNamespace(best=None, candidates=[a], winner=None)) is None
    assert "not an index into candidates" in OPTIMIZE_KEYS_GLOSSARY["winner"]
    assert "certified.jsonl" in OPTIMIZE_KEYS_GLOSSARY["candidates"]
    assert "index into candidates" in OPTIMIZE_KEYS_GLOSSARY["winner_candidate"]
    src = (Path(__file__).parents[1] / "jbeam/io/optimize_report.py").read_text()
    assert '"winner_candidate": winner_candidate(res)' in src
    assert '"about_keys": dict(OPTIMIZE_KEYS_GLOSSARY)' in src


def test_gain_starts_row_names_the_model_of_each_peak():
    """The design summary's gain-starts row names the model of each worst-phase peak: the
    design (reduced) model's and the full-order model's differ (planted 198 V and
    199.9 V, the progress line's 199.9 V is the larger), so neither is given bare."""
    from jbeam.io.summary import _certificate_extra_lines, gain_start_words

    start = {"quadratic": 0.35, "feasible": True, "peak_voltage_V": 198.0,
             "peak_voltage_full_order_V": 199.9}
    words = gain_start_words("zero", start, "3-mode model")
    assert "worst-phase peak 198 V on the 3-mode model, 200 V on the full-order model" \
        in words
    line = _certificate_extra_lines({"gain_starts": {"zero": start},
                                     "reduced": {"states": 6}})[0]
    assert line.startswith("gain starts") and "198 V on the 3-mode model" in line
    bare = gain_start_words("zero", {k: v for k, v in start.items()
                                     if k != "peak_voltage_full_order_V"})
    assert bare.endswith("worst-phase peak 198 V on the design model")


def test_design_results_glossary_says_which_g_tip_energy_is_which(monkeypatch):
    """closed_loop_results with planted simulations (the tau-instant G, the held G on
    the fine grid, open loop and K of distinct tip amplitudes): tip_energy.G is the
    tau-instant G's, tip.G the held fine grid's - as DESIGN_RESULTS_GLOSSARY says."""
    import jax.numpy as jnp

    from jbeam.control.simulate import Trajectory
    from jbeam.design import evaluate
    from jbeam.io.summary import DESIGN_RESULTS_GLOSSARY

    def traj(amp):
        t = jnp.arange(8, dtype=jnp.float64) * 0.5
        one = jnp.ones((8, 1), dtype=jnp.float64)
        return Trajectory(t=t, x=one, y=one, u=one, w_tip=amp * jnp.ones(8, jnp.float64))

    monkeypatch.setattr(evaluate, "simulate_pof",
                        lambda ss, K, tau, **kw: traj(1.0 if float(jnp.abs(K).max()) == 0
                                                      else 3.0))
    monkeypatch.setattr(evaluate, "simulate_injection", lambda *a, **kw: traj(2.0))
    monkeypatch.setattr(evaluate, "simulate_injection_held", lambda *a, **kw: traj(5.0))
    ss = type("SS", (), {"C_tip": np.ones((1, 1))})()
    design = type("D", (), {"ss": ss, "tau": 0.5, "N": 2, "K": np.ones((2, 1)),
                            "G": np.ones((1, 1))})()
    res, _ = evaluate.closed_loop_results(design, n_periods=4)
    assert res["tip_energy"]["G"] == pytest.approx(4.0 * 4.0)     # 2^2 * 8 * 0.5
    assert res["tip"]["G"]["energy_m2s"] == pytest.approx(25.0 * 4.0)
    assert res["tip"]["K"]["energy_m2s"] == res["tip_energy"]["K"]
    assert "tau instants" in DESIGN_RESULTS_GLOSSARY["tip_energy"]
    assert "fine grid" in DESIGN_RESULTS_GLOSSARY["tip"]
    assert "held" in DESIGN_RESULTS_GLOSSARY["tip"]


def test_a_cache_is_warm_only_for_the_model_sizes_that_ran(tmp_path):
    """A compilation cache with entries is warm for a command at a model size only once
    that command finished there (new-user run: a design after `jbeam reproduce` was
    announced as warm, estimated 23 s, took 37 s); another mesh or N is not; an empty or
    absent cache is never warm; the marker sits where JAX does not read (no *-cache)."""
    from jbeam.compilation_cache import cache_is_warm, mark_warm

    cache = tmp_path / "jax"
    assert not cache_is_warm(cache) and not cache_is_warm(None, "k")
    cache.mkdir()
    (cache / "abc-cache").write_bytes(b"x")
    assert cache_is_warm(cache)                          # entries, no size asked
    key = "design-el8-modes3-a2-s2-N10"
    assert not cache_is_warm(cache, key)
    mark_warm(cache, key)
    assert cache_is_warm(cache, key)
    assert not cache_is_warm(cache, "design-el12-modes3-a2-s2-N10")
    assert not any(p.name.endswith("-cache") for p in (cache / "jbeam-warm").iterdir())
    mark_warm(None, key)                                 # the cache off: nothing, no error


def test_reproduce_counts_its_compilation_on_a_cold_cache():
    """A first `jbeam reproduce` compiles (new-user run: 36.2 s with an empty cache, 9.7 s
    warm, estimated ~10 s and announced nothing): its estimate on a cold cache adds
    REPRODUCE_COMPILE and passes the announcement threshold; a warm one does not."""
    from jbeam.config import paper_config
    from jbeam.limits import ANNOUNCE_SECONDS, REPRODUCE_COMPILE, estimate

    warm = estimate(paper_config(), "reproduce", compiled=True)
    cold = estimate(paper_config(), "reproduce", compiled=False)
    assert cold.seconds - warm.seconds == pytest.approx(REPRODUCE_COMPILE)
    assert warm.seconds < ANNOUNCE_SECONDS < cold.seconds
    assert "compiling on a first run" in cold.driver and "gain solver" not in cold.driver
    assert 0.33 * 36.2 <= cold.seconds <= 3 * 36.2 and 0.33 * 9.7 <= warm.seconds <= 3 * 9.7
