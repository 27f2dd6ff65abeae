"""The real cause, not a neighbour's (issue 19, item 7: messages that name the wrong
cause). Each failure class the CLI table (``tests/test_bad_inputs.py``) reports in one
line is checked here where it is decided, against a reference that is not the code:
NumPy's eigenvalues of the placed loop, the analytic damping and decay of each mode
(``zeta = alpha / (2 omega) + beta omega / 2``, ``exp(-zeta omega tau)``) and the analytic
half period ``pi / omega_d``.
"""

import numpy as np
import pytest

from jbeam.config import config_from_dict, default_config
from jbeam.control.pof_design import (
    FAST_DECAY,
    VANISHED_DECAY,
    delta_controllability_index,
    design_pof,
    undesignable_reason,
)
from jbeam.errors import ConfigError, SamplingError
from jbeam.model.statespace import build_state_space


def test_robust_placement_with_sensors_that_repeat_each_other():
    """Two sensors reading the same state (C of rank 1, as two charge sensors on a
    1-mode model): scipy's KNV refused ("check the controllability matrix"); placed on
    C's row space, eig(Phi + G C) are the poles (NumPy eigvals)."""
    from jbeam.control.injection import robust_injection_gain

    Phi = np.array([[0.9, 0.1], [-0.5, 0.85]])
    C = np.array([[2.0, 0.0], [3.0, 0.0]])
    poles = np.array([0.5 + 0.2j, 0.5 - 0.2j])
    G = robust_injection_gain(Phi, C, poles)
    got = np.sort_complex(np.linalg.eigvals(Phi + G @ C))
    np.testing.assert_allclose(got, np.sort_complex(poles), atol=1e-9)


@pytest.mark.parametrize("route", ["robust", "parametric"])
def test_one_mode_designs_on_both_routes(route):
    """[model] n_modes = 1 on the paper's beam (two charge sensors): both routes place
    mode 1's injection poles (NumPy eigvals of Phi_tau + G C) and K is stabilising; the
    parametric route failed with NaN for every charge-amplifier model (its free vectors
    were the zero velocity columns of C)."""
    config = config_from_dict({"model": {"n_modes": 1}, "control": {"injection": route}})
    ss = build_state_space(config)
    d = design_pof(ss, 0.004, 10, [0.05], gain=route)
    Phi = np.asarray(d.systems.Phi_tau)
    got = np.sort_complex(np.linalg.eigvals(Phi + d.G @ np.asarray(ss.C)))
    np.testing.assert_allclose(got, np.sort_complex(d.poles), atol=1e-8)
    assert d.rho_G < 1 and d.lmi.rho_K < 1


def test_a_mode_gone_within_tau_is_left_out_not_reported_unobservable():
    """tau = 8.5 ms: mode 3 decays by exp(-zeta omega tau) ~ 1e-9 (analytic) - below
    VANISHED_DECAY, so it keeps its pole (a note says so) instead of failing the
    observability test as "mode 3 is not observable"."""
    ss = build_state_space(default_config())
    zeta, omega = np.asarray(ss.zeta), np.asarray(ss.omega)
    decay = np.exp(-zeta * omega * 0.0085)
    assert decay[2] < VANISHED_DECAY < decay[1]
    d = design_pof(ss, 0.0085, 10, [0.05] * 3)
    assert not d.coupled[2] and any("mode 3" in n and "left out" in n for n in d.notes)


def test_half_mode_1_period_names_mode_1():
    """tau = pi / omega_d1 (analytic): mode 1's sampled poles coincide; the error names
    mode 1 and omega_d tau = pi, not mode 3."""
    ss = build_state_space(default_config())
    w, z = float(ss.omega[0]), float(ss.zeta[0])
    tau = np.pi / (w * np.sqrt(1 - z * z))
    with pytest.raises(SamplingError, match=r"lost mode 1 .*omega_d\*tau = 1 pi") as info:
        design_pof(ss, tau, 10, [0.05] * 3)
    assert "mode 3" not in str(info.value)


def test_delta_far_shorter_than_the_periods_says_so():
    """tau = 1 us, N = 10: omega Delta <= 7e-4 for every mode; the rank test fails and says
    Delta is too short, not "omega Delta near a multiple of pi"."""
    ss = build_state_space(default_config())
    with pytest.raises(SamplingError, match="far shorter than the modes' periods") as info:
        delta_controllability_index(ss, 1e-6, 10)
    assert "multiple of pi" not in str(info.value)
    assert delta_controllability_index(ss, 0.004, 10) == 3


def test_undesignable_reasons():
    """The reason follows the analytic zeta and decay: tau = 4 s leaves mode 1 with
    exp(-31); beta = 1 s makes every mode overdamped (zeta = beta omega / 2 > 1); d15 = 0
    reaches nothing; the default beam is designable."""
    ss = build_state_space(default_config())
    assert undesignable_reason(ss, 0.004) is None
    why = undesignable_reason(ss, 4.0)
    w, z = float(ss.omega[0]), float(ss.zeta[0])
    assert f"exp(-{z * w * 4.0:.3g})" in why and "mode 1" in why and "tau" in why
    over = build_state_space(config_from_dict({"damping": {"beta": 1.0}}))
    assert np.all(np.asarray(over.zeta) > 1)
    assert "overdamped" in undesignable_reason(over, 0.004)
    none = build_state_space(config_from_dict({"piezo": {"d15": 0.0}}))
    assert "reached by an actuator" in undesignable_reason(none, 0.004, decay=FAST_DECAY)


@pytest.mark.parametrize("data, match", [
    ({"patches": {"length": 0.3}}, r"patch length 0\.3 m is longer than the beam \(0\.2 m\)"),
    ({"patches": {"length": 0.06}}, r"4 patches of 60 mm need 0\.24 m side by side"),
    ({"faces": {"thickness": 1.0}}, r"2\.001 m thick on a 0\.2 m beam .*did you mean 0\.001"),
    ({"piezo": {"thickness": 0.5}}, r"\[piezo\]\.thickness=0\.5 m is implausible"),
])
def test_geometry_that_cannot_be_a_beam(data, match):
    """Geometry that cannot be a beam (a patch longer than it, patches that do not fit,
    faces or piezo metres thick) is a ConfigError naming that cause and the numbers."""
    with pytest.raises(ConfigError, match=match):
        config_from_dict(data)


def test_a_utf16_file_is_named_as_such(tmp_path):
    """A UTF-16 TOML file is a ConfigError naming UTF-16 (little-endian), its FF FE mark
    and the fix; a UTF-8 file with a byte-order mark loads."""
    from jbeam.config import load_config

    f = tmp_path / "c.toml"
    f.write_text("[beam]\nn_elements = 16\n", encoding="utf-16")
    with pytest.raises(ConfigError, match=r"UTF-16 \(little-endian\) .*FF FE.*save it as "
                                          r"UTF-8"):
        load_config(f)
    f.write_text("\ufeff[beam]\nn_elements = 16\n", encoding="utf-8")     # UTF-8 BOM: fine
    assert load_config(f).beam.n_elements == 16
