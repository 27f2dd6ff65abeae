"""What a researcher off the paper's beam reads (issue 19): progress that a log file can
hold, a gradient bar that says which loss it shows, best.toml labels that say where each
value came from, and closing lines that explain their numbers.

References are the inputs themselves (the history a bar is drawn from, the configuration
best.toml was written from and the TOML parser reading it back, the summary the closing
lines are printed from): no pipeline runs here, so the module takes seconds.
"""

import dataclasses
import io
import re
import tomllib

import jax
import numpy as np
import pytest
from conftest import config_labels

from jbeam.config import Patches, config_from_dict, load_config, show_config
from jbeam.io.optimize_report import best_toml, closing_lines
from jbeam.io.summary import _open_loop_scale
from jbeam.progress import ProgressLine
from jbeam.search.optimize import _bar_line

# --- progress lines ----------------------------------------------------------------------


class _Clock:
    def __init__(self):
        self.t = 0.0

    def __call__(self):
        return self.t


class _Terminal(io.StringIO):
    def isatty(self):
        return True


def test_progress_on_a_log_is_one_line_per_update_rate_limited():
    """A stream that is not a TTY gets newline-terminated lines, never a carriage return;
    at most one per interval, the first and the final one always."""
    out, clock = io.StringIO(), _Clock()
    line = ProgressLine(out, interval=10.0, clock=clock)
    for k in range(1, 31):                     # one update a second for 30 s
        clock.t = float(k)
        line.update(f"step {k}/30", final=k == 30)
    line.close()
    text = out.getvalue()
    assert "\r" not in text
    lines = text.splitlines()
    # t = 1 (first), 11, 21 (every 10 s), 30 (final)
    assert lines == ["step 1/30", "step 11/30", "step 21/30", "step 30/30"]
    assert text.endswith("\n")


def test_progress_on_a_terminal_redraws_one_line():
    """On a TTY, ProgressLine redraws one line with carriage returns and ends it once,
    also when the final update ends it - against the exact text expected."""
    out = _Terminal()
    line = ProgressLine(out, interval=10.0, clock=_Clock())
    for k in range(1, 4):
        line.update(f"step {k}/3")
    line.close()
    assert out.getvalue() == "\rstep 1/3\rstep 2/3\rstep 3/3\n"
    out = _Terminal()                          # the final update ends the line itself
    line = ProgressLine(out, interval=10.0, clock=_Clock())
    line.update("step 1/2")
    line.update("step 2/2", final=True)
    line.close()                               # nothing more to end
    assert out.getvalue() == "\rstep 1/2\rstep 2/2\n"


def test_progress_default_stream_is_stderr_at_call_time(capsys):
    """With no stream given, ProgressLine writes to sys.stderr as it is at call time
    (pytest's capture, not a TTY: one line per update)."""
    line = ProgressLine(interval=0.0)
    line.update("first")
    line.update("second")
    line.close()
    err = capsys.readouterr().err        # captured stderr is not a TTY
    assert err.splitlines() == ["first", "second"]


# --- the gradient bar --------------------------------------------------------------------


def test_gradient_bar_shows_this_steps_loss_and_the_lowest_so_far():
    """The loss of a continuation can rise between steps: the bar names this step's loss
    and, apart from it, the lowest of any step so far with its step."""
    history = np.full((3, 6), np.nan)
    history[0, :4] = [0.50, 0.31, 0.35, 0.40]
    history[1, :4] = [0.45, np.nan, 0.36, 0.38]        # frozen at step 2
    history[2, :4] = [0.60, 0.55, 0.52, 0.37]
    text = _bar_line(history, 4, 6, 0.25, 12.0)
    now = min(0.40, 0.38, 0.37)                      # this step (4): the lowest start
    assert f"loss {now:.5g} (lowest start, this step)" in text
    assert f"lowest so far {0.31:.5g} (step 2)" in text
    assert "voltage-penalty weight x0.25 of final" in text
    assert "best start" not in text


# --- best.toml ----------------------------------------------------------------------------

LONG = {"beam": {"length": 0.30, "n_elements": 12},
        "patches": {"actuator_centres": [0.0125, 0.0375],
                    "sensor_centres": [0.0875, 0.1625], "length": 0.025}}


@pytest.fixture
def long_best(tmp_path):
    """The 0.30 m beam's input and a certified design as jbeam optimize builds it: cells
    moved (centres (k - 1/2) l, as DesignProblem.layout_config writes them), tau, N, the
    gain route and the reference set; best.toml written and read back."""
    base = config_from_dict(LONG)
    given = {(s, k) for s, t in LONG.items() for k in t}
    l = 0.30 / 12
    act, sen = np.array([1, 3]), np.array([7, 10])
    best = dataclasses.replace(
        base, patches=Patches((act - 0.5) * l, (sen - 0.5) * l, base.patches.length),
        control=dataclasses.replace(base.control, tau=0.00548, N=7, gain="optimal",
                                    refine_steps=0, tip_reference=2.5e-11,
                                    target_damping=np.array([0.061, 0.12, 0.35])))
    f = tmp_path / "best.toml"
    f.write_text(best_toml(best, given, base))
    return base, best, f


def test_best_toml_labels_say_where_each_value_came_from(long_best):
    """best.toml's labels against how the fixture built the design: moved patches, tau, N,
    "optimized", reference and targets "set by jbeam optimize", the grid "derived" (as
    `config --show` says),
    the input's lengths "from the input config", the rest "default"."""
    base, best, f = long_best
    text = f.read_text()
    labels = config_labels(text)
    assert set(labels.values()) <= {"optimized", "set by jbeam optimize",
                                    "from the input config", "default", "derived"}
    for key in ("actuator_centres", "sensor_centres", "actuators", "sensors"):
        assert labels[("patches", key)] == "optimized", key
    for key in ("tau", "N"):                                  # searched
        assert labels[("control", key)] == "optimized", key
    # changed by the optimizer but not searched (the poles carried to the new layout, the
    # reference of its loss)
    for key in ("tip_reference", "target_damping"):
        assert labels[("control", key)] == "set by jbeam optimize", key
    # the grid follows the input's lengths (0.30 m / 0.025 m = 12 cells), not searched,
    # and not in the input: "derived", as `jbeam config --show` labels it
    assert "layout_elements = 12" in text
    assert labels[("patches", "layout_elements")] == "derived"
    given = {(sec, k) for sec, t in LONG.items() for k in t}
    assert config_labels(show_config(base, given))[("patches", "layout_elements")] == \
        "derived"
    for key in (("beam", "length"), ("beam", "n_elements"), ("patches", "length")):
        assert labels[key] == "from the input config", key
    # not searched, not changed, not given
    for key in (("control", "injection"), ("control", "gain"), ("control", "refine_steps"),
                ("control", "frequency_ratio"), ("beam", "width"), ("piezo", "d15"),
                ("disturbance", "impulse"), ("actuators", "voltage_limit")):
        assert labels[key] == "default", key


def test_best_toml_a_key_the_optimizer_changed_is_labelled_so(tmp_path):
    """A key outside the searched set whose value differs from the input's (here the
    gain route: the input asked for the LMI gain, optimize certifies the optimal one) is
    "(set by jbeam optimize)" - not "(optimized)": it was not searched - even where the
    input gave it; one the input gave and kept "(from the input config)"."""
    base = config_from_dict({"control": {"gain": "lmi"}, "beam": {"width": 0.03}})
    best = dataclasses.replace(base, control=dataclasses.replace(base.control, gain="optimal"))
    labels = config_labels(best_toml(best, {("control", "gain"), ("beam", "width")}, base))
    assert labels[("control", "gain")] == "set by jbeam optimize"
    assert labels[("beam", "width")] == "from the input config"


def test_best_toml_rebuilds_bit_for_bit_and_rounds_ugly_numbers_in_comments(long_best):
    """best.toml read back by load_config gives the written configuration bit for bit;
    its centres are the exact (k - 1/2) l (tomllib), with a rounded mm value only in
    the comment, and a short number gets no annotation."""
    base, best, f = long_best
    again = load_config(f)
    for a, b in zip(jax.tree_util.tree_leaves(best), jax.tree_util.tree_leaves(again),
                    strict=True):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    raw = tomllib.loads(f.read_text())
    lines = f.read_text().splitlines()
    for key, cells in (("actuator_centres", [1, 3]), ("sensor_centres", [7, 10])):
        centres = raw["patches"][key]
        assert centres == list((np.array(cells) - 0.5) * (0.30 / 12))   # exact, not rounded
        assert any(repr(c) != repr(round(c, 10)) for c in centres), "no round-off to show"
        line = next(ln for ln in lines if ln.startswith(f"{key} = "))
        rounded = np.round(centres, 10)
        # millimetres, one unit for every length in the file (the header says so)
        shown = ", ".join(f"{1e3 * c:.10g}" for c in rounded) + "] mm"
        assert f"# [m] (= [{shown}) " in line, line
    assert "its rounded value (mm, ms)" in f.read_text()
    assert not any(re.search(r"\(= \[?[-0-9.e, ]+\]? m\)", ln) for ln in lines)
    # a number that is already short gets no annotation
    tau_line = next(ln for ln in lines if ln.startswith("tau = "))
    assert "(= " not in tau_line


# --- the closing lines and the loss's scale ------------------------------------------------


def _summary(search_loss, certified, own_open_loop):
    cert = {"loss": certified, "rho_reduced": 0.91, "rho_full_order": 0.95,
            "peak_voltage_V": [199.9, 180.0], "peak_voltage_full_order_V": [199.9, 181.0],
            "voltage_limit_V": 200.0, "impulse_Ns": 1e-4, "phases": 256,
            "terms": {"voltage": 2.37},
            "reduced": {"open_loop": own_open_loop, "quadratic": certified},
            "full_order": {"open_loop": 1.0, "quadratic": 0.6}}
    best = {"layout": {"actuators": [1, 2], "sensors": [4, 7]}, "certificate": cert,
            "gain": "optimal (from given)", "tau_s": 0.00548, "N": 7,
            "search_loss": search_loss}
    return {"best": best, "stopped": None, "seconds": 12.0, "provenance": ["brute force #1"],
            "weights": {"voltage_margin": 0.97, "phases": 32, "voltage_periods": 24,
                        "tip_reference": 4.7e-12},
            "tip_reference_source": "the open-loop tip energy of the input config's design"}


def test_closing_lines_explain_search_against_certified_loss():
    """The optimize closing lines, against the summary dict written here: the certified
    cost, the design's own open-loop scale, and why the search's loss differs from the
    certified one (each of the two directions gets its own reason)."""
    text = "\n".join(closing_lines(_summary(0.3194, 0.3391, 1.002)))
    assert "cost 0.3391" in text
    assert "this design's own open loop = 1.002 on that scale (its patches moved" in text
    assert "open loop = 1;" not in text and "open loop = 1)" not in text
    why = next(ln for ln in text.splitlines() if "the search ranked" in ln)
    assert "0.3194" in why and "0.3391" in why
    assert "penalty above 97 % of it on 32 arrival phases" in why
    assert "exact limit on 256 arrival phases" in why
    assert "costs more than the penalty charged" in why
    # the other way round, the other reason
    text = "\n".join(closing_lines(_summary(0.36, 0.34, 1.0)))
    assert "leaving the penalty out saves more" in text
    assert "own open loop = 1 on that scale)" in text


def test_design_loss_line_says_what_its_one_is():
    """The loss-scale line says "open loop = 1" only when the open loop is 1 to round-off,
    else prints the number and names [control].tip_reference (1.0021 and 0.9995)."""
    assert _open_loop_scale({"reduced": {"open_loop": 1.0000000000000002}}).startswith(
        "open loop = 1: the scale is this design's own")
    s = _open_loop_scale({"reduced": {"open_loop": 1.0021}})
    assert s.startswith("open loop = 1.002:") and "[control].tip_reference" in s
    # close to 1 is not 1: the number is printed, with what it is measured against
    s = _open_loop_scale({"reduced": {"open_loop": 0.9995}})
    assert s.startswith("open loop = 0.9995:") and "[control].tip_reference" in s


def test_a_heartbeat_speaks_only_in_a_long_span():
    """Reference: the wall clock. A span longer than the interval gets "still running"
    lines with the elapsed time (at least two in 0.35 s at 0.1 s); a span shorter than
    it, or a disabled heartbeat, prints nothing; the thread stops when the block ends."""
    import io
    import time as _time

    from jbeam.progress import Heartbeat

    out = io.StringIO()
    with Heartbeat("compiling", every=0.1, stream=out) as hb:
        _time.sleep(0.35)
    lines = out.getvalue().splitlines()
    assert len(lines) >= 2 and lines[0].startswith("compiling: still running (")
    after = len(out.getvalue())
    _time.sleep(0.25)
    assert len(out.getvalue()) == after and not hb._thread.is_alive()
    quiet = io.StringIO()
    with Heartbeat("quick", every=5.0, stream=quiet):
        pass
    with Heartbeat("off", every=0.01, stream=quiet, enabled=False):
        _time.sleep(0.05)
    assert quiet.getvalue() == ""
