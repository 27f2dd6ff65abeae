"""Test configuration: float64 on, strict dtype promotion, one compilation cache and
shared fixtures for the whole session.

The persistent JAX compilation cache points at a fresh temporary folder (removed at the
end of the session), set before anything compiles and exported through the environment,
so that subprocesses (the CLI's, the sharded and two-process sweeps) and the other
pytest-xdist workers reuse what this process compiled, and nothing is read from or
written to the user's cache (~/.cache/jbeam/jax): the suite's time does not depend on
earlier runs.
"""

import atexit
import os
import shutil
import tempfile

# One folder for the whole run: pytest-xdist's workers are started from the controller
# after this file is imported there, so they inherit JBEAM_TEST_CACHE_DIR and share (and
# never remove) the controller's folder; whoever made the folder removes it.
_CACHE_DIR = os.environ.get("JBEAM_TEST_CACHE_DIR")
if _CACHE_DIR is None:
    _CACHE_DIR = tempfile.mkdtemp(prefix="jbeam-tests-jax-cache-")
    os.environ["JBEAM_TEST_CACHE_DIR"] = _CACHE_DIR
    atexit.register(shutil.rmtree, _CACHE_DIR, ignore_errors=True)
os.environ["JBEAM_CACHE_DIR"] = _CACHE_DIR                 # the CLI's own cache setting
os.environ["JAX_COMPILATION_CACHE_DIR"] = _CACHE_DIR       # plain subprocesses
os.environ["JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS"] = "0"
os.environ.pop("JBEAM_NO_CACHE", None)
# XLA flags that make compilation cheap, for the default run and its subprocesses: the
# suite is compile-bound (~30 whole-pipeline compilations). On the 2-core CI machine, one
# pipeline gradient (design_loss value_and_grad) compiles in 34 s by default, 17 s at
# backend optimisation level 0 and 7.6 s without the fusion emitters too; it runs in
# 13-20 ms either way. The flags change how the code is generated, not what it
# computes. They are the options the CLI gives its few-call kernels
# (jbeam.compilation_cache.QUICK_COMPILE); benchmarks/ and the CLI's runtime-bound
# kernels keep XLA's defaults. The slow tier (-m slow) runs at XLA's defaults: under
# these flags (with the legacy CPU runtime or without, and with single-threaded Eigen,
# PITFALLS 14's cure, or without) the placement-study test hung inside XLA at 0 % CPU in
# its 40-element vmapped value_and_grad, four times; at the defaults it passed in earlier
# sessions. The controller decides and its pytest-xdist workers and subprocesses inherit
# the decision (JBEAM_TEST_FAST_XLA). Unknown flags abort XLA, so the fusion-emitter
# flag is set only on the jaxlib lines known to have it (0.9, 0.10:
# jbeam.compilation_cache.FUSION_EMITTER_LINES, not imported: it would import JAX first).


def _selects_slow(argv) -> bool:
    """True when the command line's ``-m`` expression selects the slow tests."""
    for i, arg in enumerate(argv):
        expr = None
        if arg == "-m" and i + 1 < len(argv):
            expr = argv[i + 1]
        elif arg.startswith("-m") and arg[2:3] not in ("", "-"):
            expr = arg[2:]
        if expr is not None and "slow" in expr and "not slow" not in expr:
            return True
    return False


if "JBEAM_TEST_FAST_XLA" not in os.environ:
    import sys

    os.environ["JBEAM_TEST_FAST_XLA"] = "0" if _selects_slow(sys.argv) else "1"
_flags = os.environ.get("XLA_FLAGS", "")
if (os.environ["JBEAM_TEST_FAST_XLA"] == "1"
        and "xla_backend_optimization_level" not in _flags):
    from importlib.metadata import version as _version

    _fast = ["--xla_backend_optimization_level=0", "--xla_cpu_multi_thread_eigen=false"]
    if _version("jaxlib").startswith(("0.9.", "0.10.")):   # = FUSION_EMITTER_LINES
        _fast += ["--xla_cpu_use_fusion_emitters=false"]
    os.environ["XLA_FLAGS"] = " ".join([_flags, *_fast]).strip()

import jax  # noqa: E402

jax.config.update("jax_enable_x64", True)
jax.config.update("jax_numpy_dtype_promotion", "strict")
jax.config.update("jax_compilation_cache_dir", _CACHE_DIR)
jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)

import numpy as np  # noqa: E402
import pytest  # noqa: E402

from jbeam.config import (  # noqa: E402
    Beam,
    Layer,
    Material,
    PiezoMaterial,
    default_config,
    paper_config,
)


@pytest.fixture
def paper():
    return paper_config()


@pytest.fixture(scope="session")
def paper_certified():
    """``certify(paper_config(), full_order=False)``: the paper's design (LMI gain,
    synchronised tap, current amplifier) through the whole certification pipeline, once
    per session for every module that needs a certified design."""
    from jbeam.design.certify import certify

    return certify(paper_config(), full_order=False)


@pytest.fixture(scope="session")
def paper_plant():
    """The paper's 3-mode state space and its LMI design at tau = 4 ms, N = 10, damping
    targets 0.05 (shared by the design and simulation tests)."""
    from jbeam.control.pof_design import design_pof
    from jbeam.model.statespace import build_state_space

    ss = build_state_space(paper_config())
    return ss, design_pof(ss, 0.004, 10, [0.05, 0.05, 0.05])


@pytest.fixture(scope="session")
def default_plant():
    """jbeam's default configuration (any tap timing, charge amplifier), its 3-mode state
    space and calibrated weights."""
    from jbeam.design.objective import calibrated_weights
    from jbeam.model.statespace import build_state_space

    cfg = default_config()
    return cfg, build_state_space(cfg), calibrated_weights(cfg)


def uniform_beam(length=0.2, n_elements=8, *, top_thickness=1e-3, top_modulus=193.06e9,
                 foam=None):
    """A patch-free sandwich beam (uniform section); unsymmetric if the top face differs."""
    face = Material.isotropic(193.06e9, 0.3, 8030.0)
    top = Material.isotropic(top_modulus, 0.3, 8030.0)
    foam = foam or Material(0.0, 0.0, 0.0)
    return Beam(length=length, width=0.02, bottom_face=Layer(1e-3, face),
                top_face=Layer(top_thickness, top), core_thickness=1e-3,
                piezo=PiezoMaterial(84.1e9, 23.0e9, 7900.0, 741e-12), foam=foam,
                n_elements=n_elements)


def rel(a, b):
    a, b = np.asarray(a), np.asarray(b)
    return np.max(np.abs(a - b)) / np.max(np.abs(b))


def config_labels(text: str) -> dict:
    """{(section, key): label} of every key line of a show_config / best.toml text (the
    trailing "(...)" of each line: "optimized", "from the input config", "default")."""
    import re

    out, section = {}, None
    for line in text.splitlines():
        m = re.match(r"^\[(\w+)\]$", line)
        if m:
            section = m.group(1)
            continue
        m = re.match(r"^(?:# )?(\w+) = .*\(([^()]*)\)$", line)
        if m and section:
            out[(section, m.group(1))] = m.group(2)
    return out
