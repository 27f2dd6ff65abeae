"""Configuration: TOML defaults, and every bad input of SPEC §12 that applies here."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from conftest import config_labels

from jbeam.config import (
    Beam,
    Control,
    Layer,
    Material,
    Patches,
    config_from_dict,
    default_config,
    load_config,
    paper_config,
)
from jbeam.errors import ConfigError, JBeamError


def test_empty_file_is_the_default_on_the_papers_beam(tmp_path):
    """An empty file is default_config() (static fields included, through the treedef):
    the paper's beam, layout and controller numbers; it differs from paper_config() only
    in static settings (the tap's timing and duration, the amplifier, the gain route;
    SPEC §16), not in any number of the beam or the controller."""
    f = tmp_path / "empty.toml"
    f.write_text("")
    a, b, paper = load_config(f), default_config(), paper_config()
    assert jax.tree_util.tree_structure(a) == jax.tree_util.tree_structure(b)
    la, lb = jax.tree_util.tree_leaves(a), jax.tree_util.tree_leaves(b)
    assert len(la) == len(lb) and all(np.array_equal(x, y) for x, y in zip(la, lb))
    assert (a.disturbance_timing, a.sensor_amplifier) == ("any", "charge")
    assert (paper.disturbance_timing, paper.sensor_amplifier) == ("sample", "current")
    lp = jax.tree_util.tree_leaves(paper)
    assert len(lp) == len(lb) and all(np.array_equal(x, y) for x, y in zip(lp, lb))
    assert b.beam.n_elements == 8 and b.n_modes == 3 and b.control.N == 10
    assert np.allclose(b.patches.actuator_centres, [0.0375, 0.0875])
    assert np.allclose(b.patches.sensor_centres, [0.1375, 0.1875])
    assert abs(float(b.beam.piezo.e15) - 17.043) < 1e-3


def test_config_is_a_pytree_with_static_shapes(paper):
    """Invariant: flattening and unflattening the paper's config keeps its static fields
    (8 elements, N = 10), and a traced config goes through jax.jit without tripping
    validation (0.2 m length doubled, against the paper's number)."""
    leaves, tree = jax.tree_util.tree_flatten(paper)
    again = jax.tree_util.tree_unflatten(tree, leaves)
    assert again.beam.n_elements == 8 and again.control.N == 10
    # a traced config goes through jit without tripping validation
    f = jax.jit(lambda c: c.beam.length * 2.0)
    assert float(f(paper)) == pytest.approx(0.4)


@pytest.mark.parametrize("data, match", [
    ({"beam": {"lenght": 0.2}}, r"\[beam\]\.lenght"),
    ({"beams": {}}, r"\[beams\]"),
    ({"beam": {"length": -0.2}}, r"\[beam\]\.length=-0.2.*> 0"),
    ({"beam": {"width": 0.0}}, r"\[beam\]\.width=0.0"),
    ({"beam": {"n_elements": 0}}, r"\[beam\]\.n_elements"),
    ({"beam": {"n_elements": 2.5}}, r"\[beam\]\.n_elements"),
    ({"faces": {"thickness": -1e-3}}, r"\[faces\]\.thickness"),
    ({"faces": {"youngs_modulus": 0.0}}, r"\[faces\]\.youngs_modulus"),
    ({"faces": {"density": -1.0}}, r"\[faces\]\.density"),
    ({"faces": {"poisson": 0.7}}, r"\[faces\]\.poisson"),
    ({"piezo": {"thickness": 0.0}}, r"\[piezo\]\.thickness"),
    ({"foam": {"density": -1.0}}, r"\[foam\]\.density=-1.0.*>= 0"),
    ({"patches": {"actuators": [0, 4]}}, r"\[patches\]\.actuators=\[0, 4\].*>= 1"),
    ({"patches": {"sensors": [6, 9]}}, r"\[patches\]\.sensors=\[6, 9\]: entry 9.*1\.\.8"),
    ({"patches": {"actuators": [2, 6]}}, r"actuator 2 \(x=0.1375 m\) and sensor 1 "
     r"\(x=0.1375 m\) overlap by 25 mm"),
    ({"model": {"n_modes": 30}}, r"n_modes=30.*1\.\.24"),
    ({"control": {"tau": 0.0}}, r"\[control\]\.tau=0.0"),
    ({"control": {"target_damping": [0.1, 1.2, 0.1]}}, r"target_damping"),
    ({"control": {"target_damping": [0.1]}}, r"target_damping has 1"),
    ({"damping": {"alpha": "x"}}, r"\[damping\]\.alpha='x'.*number"),
])
def test_bad_toml_values_name_the_key(data, match):
    """Each bad value of a dict config (unknown key or section, out of range, wrong type,
    overlapping patches) raises ConfigError naming ``[section].key``, checked against
    the message pattern written in this table."""
    with pytest.raises(ConfigError, match=match):
        config_from_dict(data)


def test_bad_files(tmp_path):
    """A missing file and a file that is not valid TOML raise ConfigError saying so
    (checked against the expected message text)."""
    with pytest.raises(ConfigError, match="does not exist"):
        load_config(tmp_path / "missing.toml")
    bad = tmp_path / "bad.toml"
    bad.write_text("[beam\nlength = ")
    with pytest.raises(ConfigError, match="not valid TOML"):
        load_config(bad)


def test_programmatic_validation(paper):
    """Configs built in code (Patches, Material, Layer, Control, dataclasses.replace) are
    validated like TOML input: each bad value raises ConfigError with the message pattern
    written here; ConfigError is a ValueError and a JBeamError."""
    with pytest.raises(ConfigError, match=r"actuator 1 at x=0.3 m overhangs the free end"):
        dataclasses.replace(paper, patches=Patches(jnp.array([0.3]), jnp.array([]), 0.025))
    with pytest.raises(ConfigError, match="density"):
        Material(1.0, 1.0, -5.0)
    with pytest.raises(ConfigError, match="layer thickness"):
        Layer(-1.0, Material(1.0, 1.0, 1.0))
    with pytest.raises(ConfigError, match=r"control\]\.N=0"):
        Control(0.004, np.array([0.05]), N=0)
    with pytest.raises(ConfigError, match="smoothing"):
        Patches(jnp.array([0.1]), jnp.array([]), 0.025, smoothing=-1.0)
    with pytest.raises(ConfigError, match=r"\[beam\]\.length=-1.0 m: must be > 0"):
        dataclasses.replace(paper.beam, length=-1.0)
    assert issubclass(ConfigError, ValueError) and issubclass(ConfigError, JBeamError)
    assert isinstance(paper.beam, Beam)


def test_float32_is_refused():
    """Without jax_enable_x64 the library refuses to compute (checked in a fresh process)."""
    import subprocess
    import sys

    code = ("from jbeam import build_state_space, paper_config\n"
            "build_state_space(paper_config())")
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert proc.returncode != 0
    assert "jax_enable_x64" in proc.stderr


# --- patches in metres (SPEC §14), geometry, the schema -------------------------------


def _bending_hz(cfg):
    """First three natural frequencies [Hz] by scipy.linalg.eigh on the assembled K, M
    (the paper's beam: modes 1-3 are bending; the first axial mode is the 7th)."""
    import scipy.linalg

    from jbeam.model.assembly import assemble

    asm = assemble(cfg)
    lam = scipy.linalg.eigh(np.asarray(asm.K), np.asarray(asm.M), eigvals_only=True,
                            subset_by_index=[0, 2])
    return np.sqrt(lam) / (2 * np.pi)


def test_refining_the_mesh_keeps_the_patches_and_the_frequencies():
    """Reference: the paper's 8-element model. The shorthand [2, 4] / [6, 8] numbers the
    8-cell layout grid, not the mesh, so 64 elements keep the patches at the paper's
    positions and the first three frequencies agree to 0.5 % (SPEC §14, issue 11)."""
    coarse = config_from_dict({})
    fine = config_from_dict({"beam": {"n_elements": 64}})
    for cfg in (coarse, fine):
        np.testing.assert_allclose(cfg.patches.actuator_centres, [0.0375, 0.0875])
        np.testing.assert_allclose(cfg.patches.sensor_centres, [0.1375, 0.1875])
        assert float(cfg.patches.length) == pytest.approx(0.025)
    f8, f64 = _bending_hz(coarse), _bending_hz(fine)
    assert np.all(np.abs(f64 / f8 - 1) < 5e-3), (f8, f64)
    # metres give the same beam as the shorthand
    metres = config_from_dict({"beam": {"n_elements": 64}, "patches": {
        "actuator_centres": [0.0375, 0.0875], "sensor_centres": [0.1375, 0.1875],
        "length": 0.025}})
    np.testing.assert_allclose(_bending_hz(metres), f64, rtol=1e-7)


def test_patch_spanning_several_elements_is_covered_exactly():
    """Invariant: a 0.025 m patch on a 64-element mesh covers exactly 8 whole elements
    (coverage 1 each, 0 elsewhere); its actuator vector is the sum of theirs."""
    from jbeam.model.assembly import assemble, patch_coverage

    phi = np.asarray(patch_coverage(jnp.array([0.0375, 0.1375]), 0.025, 0.2, 64))
    e = np.arange(64)
    np.testing.assert_allclose(phi[0], (e >= 8) & (e < 16), atol=1e-12)
    np.testing.assert_allclose(phi[1], (e >= 40) & (e < 48), atol=1e-12)
    asm = assemble(config_from_dict({"beam": {"n_elements": 64}}))
    covered = np.asarray(asm.core_fraction)
    np.testing.assert_allclose(covered, (e // 8) % 2 == 1, atol=1e-12)


def test_layout_grid_and_patch_length():
    """Reference: cell centres (k - 1/2) L / cells computed by hand: on a 16-cell grid
    cells 3 and 16 are at 0.03125 and 0.19375 m with patch length 0.0125 m; an explicit
    0.04 m length is kept, the shorthand sensor 7 on the 8-cell grid is at 0.1625 m."""
    cfg = config_from_dict({"patches": {"layout_elements": 16, "actuators": [3],
                                        "sensors": [16]}})
    np.testing.assert_allclose(cfg.patches.actuator_centres, [0.03125])
    np.testing.assert_allclose(cfg.patches.sensor_centres, [0.19375])
    assert float(cfg.patches.length) == pytest.approx(0.0125)
    cfg = config_from_dict({"patches": {"actuator_centres": [0.05], "length": 0.04,
                                        "sensors": [7]}})
    np.testing.assert_allclose(cfg.patches.sensor_centres, [0.1625])
    assert float(cfg.patches.length) == 0.04


@pytest.mark.parametrize("patches, match", [
    ({"actuators": [2], "actuator_centres": [0.05]},
     r"\[patches\]\.actuators=\[2\] and \[patches\]\.actuator_centres=\[0.05\] both given"),
    ({"sensors": [6], "sensor_centres": [0.15]}, r"sensors=\[6\] and .*sensor_centres"),
    ({"actuator_centres": [0.05], "sensor_centres": [0.15], "layout_elements": 16},
     r"layout_elements=16 has no effect"),
    ({"actuator_centres": [0.05, 0.07]}, r"actuator 1 \(x=0.05 m\) and actuator 2 "
     r"\(x=0.07 m\) overlap by 5 mm"),
    ({"actuator_centres": [0.13]}, r"actuator 1 \(x=0.13 m\) and sensor 1 \(x=0.1375 m\) "
     r"overlap by 17.5 mm"),
    ({"length": 0.1, "actuators": [2], "sensors": [6]},
     r"actuator 1 at x=0.0375 m extends 12.5 mm past the clamp"),
    ({"length": 0.1}, r"4 patches of 100 mm need 0.4 m side by side, more than the "
     r"0.2 m beam"),
    ({"length": 0.03, "actuators": [3, 5]}, r"sensor 2 at x=0.1875 m overhangs the free "
     r"end by 2.5 mm"),
    ({"actuator_centres": [0.01]}, r"actuator 1 at x=0.01 m extends 2.5 mm past the clamp"),
    ({"sensor_centres": [0.21]}, r"overhangs the free end by 22.5 mm"),
    ({"length": 0.3}, r"the patch length 0.3 m is longer than the beam \(0.2 m\)"),
    ({"actuator_centres": ["a"]}, r"actuator_centres=\['a'\] m: must be a list of numbers"),
    ({"actuators": 2}, r"\[patches\]\.actuators=2: must be a list"),
])
def test_patch_geometry_is_checked_as_geometry(patches, match):
    """Patch input is checked in metres: both shorthand and centres given, overlaps,
    extending past the clamp, overhanging the free end, too long for the beam and bad
    types each raise ConfigError with the distances in the pattern written here."""
    with pytest.raises(ConfigError, match=match):
        config_from_dict({"patches": patches})


def test_touching_patches_are_allowed():
    """Patches that only touch (edge to edge, at the clamp and at the free end) are not an
    overlap: the config loads with both actuators."""
    cfg = config_from_dict({"patches": {"actuator_centres": [0.0125, 0.0375],
                                        "sensor_centres": [0.0625, 0.1875]}})
    assert cfg.patches.n_actuators == 2


@pytest.mark.parametrize("data, match", [
    ({"faces": {"poisson": 0.3, "shear_modulus": 7e10}}, r"poisson=0.3 and .*shear_modulus"),
    ({"control": {"frequency_ratio": [1.0, 1.0]}}, r"frequency_ratio has 2 entries"),
    ({"control": {"designed_modes": [1, 1]}}, r"designed_modes=\[1, 1\]: must be distinct"),
    ({"control": {"designed_modes": [4]}}, r"designed_modes=\[4\]: .*1\.\.3"),
    ({"control": {"injection": "fast"}}, r"injection='fast': must be one of 'robust'"),
    ({"control": {"refine_steps": -1}}, r"refine_steps=-1: must be an integer in \[0, "),
    ({"control": {"N": 0}}, r"\[control\]\.N=0: must be an integer in \[1, 10000\]"),
    ({"disturbance": {"impulse": 0.0}}, r"\[disturbance\]\.impulse=0.0 N s: must be > 0"),
    ({"actuators": {"voltage_limit": -5}}, r"voltage_limit=-5.0 V: must be > 0"),
    ({"beam": {"length": float("inf")}}, r"\[beam\]\.length=inf m: must be finite"),
    ({"beam": {"n_elements": True}}, r"n_elements=True: must be an integer"),
    ({"beam": {"n_elements": 10**6}}, r"n_elements=1000000: must be an integer in \[1, "),
    ({"beam": []}, r"\[beam\] must be a table"),
    ({"control": {"target_damping": ["a", 0.1, 0.1]}}, r"must be a list of numbers"),
])
def test_contradicting_and_bad_keys(data, match):
    """Contradicting key pairs and bad values (duplicated or out-of-range designed modes,
    unknown choices, inf, bool for int, a list for a table) raise ConfigError naming the
    key, checked against the message pattern written in this table."""
    with pytest.raises(ConfigError, match=match):
        config_from_dict(data)


def test_designed_modes_are_sorted():
    """``designed_modes = [3, 1]`` is stored sorted as (1, 3)."""
    assert config_from_dict({"control": {"designed_modes": [3, 1]}}).control \
        .designed_modes == (1, 3)


def test_one_schema_drives_defaults_show_and_readme(tmp_path):
    """Invariants: every default is a schema row; `show_config` is TOML that loads back
    as the same beam; the README's key list is the generated table."""
    from pathlib import Path

    from jbeam.config import DEFAULTS, SCHEMA, schema_markdown, show_config

    assert {(s, k) for s in DEFAULTS for k in DEFAULTS[s]} == set(SCHEMA)
    for row in SCHEMA.values():
        if row.default is not None:
            row.check(row.default)           # every default is inside its own range
    cfg = config_from_dict({"beam": {"n_elements": 16}, "control": {"N": 12}})
    f = tmp_path / "shown.toml"
    f.write_text(show_config(cfg))
    again = load_config(f)
    assert again.beam.n_elements == 16 and again.control.N == 12
    for a, b in zip(jax.tree_util.tree_leaves(cfg), jax.tree_util.tree_leaves(again)):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-15)
    readme = (Path(__file__).resolve().parents[1] / "README.md").read_text()
    assert schema_markdown() in readme, "README key list is stale: jbeam config --keys"


def test_undecodable_and_directory_files(tmp_path):
    """A file of non-UTF-8 bytes and a directory given as the config path raise ConfigError
    saying so (checked against the expected message text)."""
    binary = tmp_path / "bin.toml"
    binary.write_bytes(b"\x00\xff\xfe\x80")
    with pytest.raises(ConfigError, match="not UTF-8 text"):
        load_config(binary)
    with pytest.raises(ConfigError, match="is a directory"):
        load_config(tmp_path)


# --- plausibility, the byte-order mark, best.toml provenance (issue 19) ---------------


@pytest.mark.parametrize("data, match", [
    ({"piezo": {"d15": 741}}, r"\[piezo\]\.d15=741 m/V is implausible: the plausible range "
     r"is 1e-13\.\.1e-07 m/V .*did you mean 7\.41e-10 m/V \(741 x 1e-12"),
    ({"beam": {"width": 20}}, r"\[beam\]\.width=20 m is implausible.*did you mean 0\.02 m"),
    ({"beam": {"length": 200.0}}, r"\[beam\]\.length=200 m .*did you mean 0\.2 m"),
    ({"faces": {"youngs_modulus": 193.06}}, r"youngs_modulus=193\.06 Pa .*did you mean "
     r"1\.9306e\+11 Pa"),
    ({"faces": {"density": 8.03}}, r"\[faces\]\.density=8\.03 kg/m\^3 .*did you mean 8030"),
    ({"piezo": {"thickness": 1.0e3}}, r"\[piezo\]\.thickness=1000 m .*did you mean 0\.001 m"),
    ({"beam": {"shear_correction": 1e-300}}, r"shear_correction=1e-300 is implausible: the "
     r"plausible range is 0\.01\.\.1 \([^)]*\)$"),
    ({"beam": {"width": 1e300}}, r"\[beam\]\.width=1e\+300 m is implausible"),
    ({"actuators": {"voltage_limit": 1e300}}, r"voltage_limit=1e\+300 V is implausible"),
    ({"disturbance": {"impulse": 1e-300}}, r"\[disturbance\]\.impulse=1e-300 N s is "
     r"implausible"),
])
def test_unit_slips_are_refused_with_the_likely_value(data, match):
    """Reference: the plausibility table of jbeam.config.plausibility (every real material);
    the suggested value is the given one times a power of 1000."""
    with pytest.raises(ConfigError, match=match):
        config_from_dict(data)


def test_plausible_values_pass():
    """The paper's values, zero foam and a non-piezoelectric core (d15 = 0) are
    plausible: the table never refuses a deliberate choice."""
    from jbeam.config import DEFAULTS
    from jbeam.config.plausibility import PLAUSIBLE, check_plausible

    check_plausible(DEFAULTS)
    for (section, key), (lo, hi, _, _) in PLAUSIBLE.items():
        d = DEFAULTS[section][key]
        assert d is None or d == 0 or lo <= abs(d) <= hi, (section, key)
    config_from_dict({"piezo": {"d15": 0.0}, "foam": {"density": 0.0}})
    config_from_dict({"foam": {"youngs_modulus": 5e6, "shear_modulus": 2e6,
                               "density": 40.0}, "piezo": {"d15": -3.9e-12}})


def test_a_utf8_byte_order_mark_is_accepted(tmp_path):
    """A TOML file starting with a UTF-8 byte-order mark loads (its ``n_elements = 16`` is
    read back)."""
    f = tmp_path / "bom.toml"
    f.write_bytes(b"\xef\xbb\xbf[beam]\nn_elements = 16\n")
    assert load_config(f).beam.n_elements == 16


def test_best_toml_says_where_each_key_came_from(tmp_path):
    """best.toml written by jbeam optimize's writer and read back: searched keys it moved
    say "(optimized)" (even one the input also gave), keys it set without searching them
    (the poles, the reference) "(set by jbeam optimize)", the input's keys "(from the
    input config)", the rest "(default)"; it loads back as the same design."""
    from jbeam.io.optimize_report import best_toml

    given = {("beam", "width"), ("control", "tau"), ("faces", "poisson")}
    base = config_from_dict({"beam": {"width": 0.03}, "control": {"tau": 0.005},
                             "faces": {"poisson": 0.31}})
    best = dataclasses.replace(
        base, patches=Patches(np.array([0.0125, 0.0625]), np.array([0.1375, 0.1875]),
                              0.025),
        control=dataclasses.replace(base.control, tau=0.00548, injection="parametric",
                                    refine_steps=300, N=9, tip_reference=1.5e-9,
                                    target_damping=np.array([0.06, 0.12, 0.35])))
    f = tmp_path / "best.toml"
    f.write_text(best_toml(best, given, base))
    labels = config_labels(f.read_text())
    assert set(labels.values()) <= {"optimized", "set by jbeam optimize",
                                    "from the input config", "default", "derived"}
    for key in ("tau", "N"):                                  # searched
        assert labels[("control", key)] == "optimized", key
    for key in ("injection", "refine_steps", "tip_reference", "target_damping"):
        assert labels[("control", key)] == "set by jbeam optimize", key    # not searched
    for key in ("actuator_centres", "actuators"):
        assert labels[("patches", key)] == "optimized", key
    # searched but left where the input had them (the default sensors): not "optimized"
    assert labels[("patches", "sensor_centres")] == "default"
    assert labels[("patches", "sensors")] == "derived"
    assert labels[("beam", "width")] == "from the input config"
    assert labels[("faces", "poisson")] == "from the input config"
    assert labels[("faces", "shear_modulus")] == "derived"     # from the poisson given
    assert labels[("beam", "length")] == "default"
    assert labels[("piezo", "d15")] == "default"
    again = load_config(f)
    assert again.control.injection == "parametric" and again.control.refine_steps == 300
    for a, b in zip(jax.tree_util.tree_leaves(best), jax.tree_util.tree_leaves(again)):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))


def test_the_dataclass_defaults_are_the_schemas():
    """Every dataclass field a schema row names (its ``attr``) defaults to that row's
    default - code that builds a Config by hand gets what an empty file gives (the
    amplifier was "current" in the dataclass, "charge" in the schema)."""
    import typing

    from jbeam.config import SCHEMA, Config

    checked = 0
    for row in SCHEMA.values():
        if row.default is None or not row.attr:
            continue
        *owners, name = row.attr.split(".")
        cls = Config
        for owner in owners:
            cls = typing.get_type_hints(cls)[owner]
        field = {f.name: f for f in dataclasses.fields(cls)}[name]
        if field.default is dataclasses.MISSING:
            continue
        np.testing.assert_array_equal(np.asarray(field.default), np.asarray(row.default),
                                      err_msg=row.name)
        checked += 1
    assert checked >= 20
