"""Figures: files are written and each legend names every case once (invariant checks)."""

import numpy as np

from jbeam.plots import plot_frequency_response, plot_layout, plot_time_response
from jbeam.simulate import Trajectory


def _traj(scale):
    t = np.linspace(0, 0.2, 801)
    y = scale * np.column_stack([np.sin(300 * t), np.cos(200 * t)]) * np.exp(-20 * t)[:, None]
    return Trajectory(t=t, x=y, y=y, u=300 * y, w_tip=1e-4 * y[:, 0])


def test_time_response_and_layout_and_frf_write_pngs(tmp_path):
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
