"""Configuration: TOML defaults, and every bad input of SPEC §12 that applies here."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jbeam.config import (
    Beam,
    Control,
    Layer,
    Material,
    Patches,
    config_from_dict,
    load_config,
    paper_config,
)
from jbeam.errors import ConfigError, JBeamError


def test_empty_file_is_the_paper(tmp_path):
    f = tmp_path / "empty.toml"
    f.write_text("")
    a, b = load_config(f), paper_config()
    la, lb = jax.tree_util.tree_leaves(a), jax.tree_util.tree_leaves(b)
    assert all(np.array_equal(x, y) for x, y in zip(la, lb))
    assert b.beam.n_elements == 8 and b.n_modes == 3 and b.control.N == 10
    assert np.allclose(b.patches.actuator_centres, [0.0375, 0.0875])
    assert np.allclose(b.patches.sensor_centres, [0.1375, 0.1875])
    assert abs(float(b.beam.piezo.e15) - 17.043) < 1e-3


def test_config_is_a_pytree_with_static_shapes(paper):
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
    ({"patches": {"actuators": [0, 4]}}, r"\[patches\]\.actuators entry 0"),
    ({"patches": {"sensors": [6, 9]}}, r"\[patches\]\.sensors entry 9.*1\.\.8"),
    ({"patches": {"actuators": [2, 6]}}, r"element 6 carries two patches"),
    ({"model": {"n_modes": 30}}, r"n_modes=30.*1\.\.24"),
    ({"control": {"tau": 0.0}}, r"\[control\]\.tau=0.0"),
    ({"control": {"target_damping": [0.1, 1.2, 0.1]}}, r"target_damping"),
    ({"control": {"target_damping": [0.1]}}, r"target_damping has 1"),
    ({"damping": {"alpha": "x"}}, r"\[damping\]\.alpha='x'.*number"),
])
def test_bad_toml_values_name_the_key(data, match):
    with pytest.raises(ConfigError, match=match):
        config_from_dict(data)


def test_bad_files(tmp_path):
    with pytest.raises(ConfigError, match="does not exist"):
        load_config(tmp_path / "missing.toml")
    bad = tmp_path / "bad.toml"
    bad.write_text("[beam\nlength = ")
    with pytest.raises(ConfigError, match="not valid TOML"):
        load_config(bad)


def test_programmatic_validation(paper):
    with pytest.raises(ConfigError, match=r"actuator patch centre x=0.3 m lies outside"):
        dataclasses.replace(paper, patches=Patches(jnp.array([0.3]), jnp.array([]), 0.025))
    with pytest.raises(ConfigError, match="density"):
        Material(1.0, 1.0, -5.0)
    with pytest.raises(ConfigError, match="layer thickness"):
        Layer(-1.0, Material(1.0, 1.0, 1.0))
    with pytest.raises(ConfigError, match=r"control.N=0"):
        Control(0.004, np.array([0.05]), 0)
    with pytest.raises(ConfigError, match="smoothing"):
        Patches(jnp.array([0.1]), jnp.array([]), 0.025, smoothing=-1.0)
    with pytest.raises(ConfigError, match="beam.length"):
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
