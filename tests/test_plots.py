"""Figures: files are written and each legend names every case once (invariant checks)."""

import numpy as np

from jbeam.control.simulate import Trajectory
from jbeam.io.plots import plot_frequency_response, plot_layout, plot_time_response


def _traj(scale):
    t = np.linspace(0, 0.2, 801)
    y = scale * np.column_stack([np.sin(300 * t), np.cos(200 * t)]) * np.exp(-20 * t)[:, None]
    return Trajectory(t=t, x=y, y=y, u=300 * y, w_tip=1e-4 * y[:, 0])


def test_time_response_and_layout_and_frf_write_pngs(tmp_path):
    """The time-response, frequency-response (a one-mode FRF written here) and layout
    figures are written as PNGs of a plausible size."""
    cases = {"open loop": ("open", _traj(1.0)), "with K": ("K", _traj(0.5))}
    p = plot_time_response(cases, tmp_path / "r.png", t_split=0.05, voltage_limit=200.0,
                           signals=[("w_tip", None), ("y", 0), ("u", 1)])
    assert p.stat().st_size > 10_000
    f = np.geomspace(1, 1000, 50)
    H = 1 / (1 - (f / 60) ** 2 + 0.04j * f / 60)
    assert plot_frequency_response(f, {"open": ("open", H)}, tmp_path / "f.png",
                                   mode_freqs_hz=[60.0], tau=0.004).stat().st_size > 10_000
    assert plot_layout(0.2, 8, {"paper": ([0.0375, 0.0875], [0.1375, 0.1875])},
                       tmp_path / "l.png", 0.025).stat().st_size > 5_000


def test_layout_legend_has_one_entry_per_kind(tmp_path, monkeypatch):
    """Two layouts drawn in one figure: the legend, read back from matplotlib at savefig,
    names each patch kind once."""
    import matplotlib.figure

    seen = {}
    orig = matplotlib.figure.Figure.savefig

    def spy(self, *a, **k):
        seen["labels"] = [t.get_text() for ax in self.axes if ax.get_legend()
                          for t in ax.get_legend().get_texts()]
        return orig(self, *a, **k)

    monkeypatch.setattr(matplotlib.figure.Figure, "savefig", spy)
    plot_layout(0.2, 8, {"a": ([0.03, 0.08], [0.13, 0.18]), "b": ([0.05], [0.15])},
                tmp_path / "l.png", 0.025)
    assert seen["labels"] == ["actuator patch", "sensor patch"]


def test_pole_map_writes_a_png_with_every_case(tmp_path, monkeypatch):
    """Smoke test: the z-plane map names each case once with its rho, plus the unit circle."""
    import matplotlib.figure

    from jbeam.io.plots import plot_pole_map

    seen = {}
    orig = matplotlib.figure.Figure.savefig

    def spy(self, *a, **k):
        seen["labels"] = [t.get_text() for lg in self.legends for t in lg.get_texts()]
        return orig(self, *a, **k)

    monkeypatch.setattr(matplotlib.figure.Figure, "savefig", spy)
    z = 0.97 * np.exp(1j * np.array([1.5, -1.5]))
    poles = {"open loop": ("open", z), "G": ("G", 0.92 / 0.97 * z),
             "K": ("K", 0.925 / 0.97 * z), "K full": ("K_full", np.r_[0.926 / 0.97 * z, 0.2])}
    p = plot_pole_map(poles, tmp_path / "poles.png", tau=0.004, title="poles")
    assert p.stat().st_size > 10_000
    assert seen["labels"][0].startswith("unit circle")
    assert [lab.split(" (")[0] for lab in seen["labels"][1:]] == list(poles)
    assert "rho = 0.9700" in seen["labels"][1]


def test_adjacent_patches_are_two_boxes_and_voltages_get_units(tmp_path, monkeypatch):
    """Two patches in adjacent cells draw as two outlined boxes that do not touch; a drive
    of kV is drawn in kV with the +-200 V limit lines at +-0.2."""
    import matplotlib.figure

    seen = {}
    orig = matplotlib.figure.Figure.savefig

    def spy(self, *a, **k):
        seen.setdefault("figs", []).append(self)
        return orig(self, *a, **k)

    monkeypatch.setattr(matplotlib.figure.Figure, "savefig", spy)
    plot_layout(0.2, 8, {"a": ([0.0375, 0.0625], [0.1625])}, tmp_path / "l.png", 0.025)
    boxes = sorted(seen["figs"][0].axes[0].patches, key=lambda r: r.get_x())
    assert len(boxes) == 3
    assert boxes[0].get_x() + boxes[0].get_width() < boxes[1].get_x()
    ticks = seen["figs"][0].axes[0].get_xticks()       # the axis read -0.07 m left of the clamp
    assert ticks.min() == 0.0 and ticks.max() == 0.2
    plot_time_response({"K": ("K", _traj(10.0))}, tmp_path / "r.png", t_split=0.05,
                       voltage_limit=200.0, signals=[("u", 0)])
    ax = seen["figs"][1].axes[0]
    assert ax.get_ylabel() == "actuator u1 [kV]"
    levels = sorted({ln.get_ydata()[0] for ln in ax.lines if ln.get_linestyle() == "--"})
    assert np.allclose(levels, [-0.2, 0.2])
