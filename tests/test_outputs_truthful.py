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

import numpy as np
import pytest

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
