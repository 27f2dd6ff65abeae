"""Matplotlib figures (Agg backend; files only)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

__all__ = ["plot_open_vs_injection", "plot_pof_response", "plot_history", "plot_layout"]


def _plt():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _save(fig, path: Path, title: str | None = None) -> Path:
    plt = _plt()
    if title:
        fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=130)
    plt.close(fig)
    return path


def plot_open_vs_injection(trajs: dict, title: str, path: Path) -> Path:
    """Sensor outputs y1, y2: open loop against closed loop with G (paper Figs 3-4)."""
    plt = _plt()
    p = np.asarray(trajs["open"].y).shape[1]
    fig, axes = plt.subplots(p, 1, figsize=(7, 2.4 * p), sharex=True, squeeze=False)
    for i, ax in enumerate(axes[:, 0]):
        ax.plot(trajs["open"].t, trajs["open"].y[:, i], lw=0.8, label="open loop")
        ax.plot(trajs["G"].t, trajs["G"].y[:, i], lw=1.2, label="closed loop, G (at k tau)")
        ax.set_ylabel(f"y{i + 1} [V]")
        ax.grid(alpha=0.3)
        ax.legend(loc="upper right", fontsize=8)
    axes[-1, 0].set_xlabel("time [s]")
    return _save(fig, path, title)


def plot_pof_response(traj, title: str, path: Path) -> Path:
    """Closed loop with the POF gain K: sensor outputs and control efforts (Figs 5-6)."""
    plt = _plt()
    y, u = np.asarray(traj.y), np.asarray(traj.u)
    rows = y.shape[1] + u.shape[1]
    fig, axes = plt.subplots(rows, 1, figsize=(7, 2.0 * rows), sharex=True, squeeze=False)
    for i in range(y.shape[1]):
        axes[i, 0].plot(traj.t, y[:, i], lw=0.8, color="C1")
        axes[i, 0].set_ylabel(f"y{i + 1} [V]")
    for j in range(u.shape[1]):
        ax = axes[y.shape[1] + j, 0]
        ax.plot(traj.t, u[:, j], lw=0.8, color="C2", drawstyle="steps-post")
        ax.set_ylabel(f"u{j + 1} [V]")
    for ax in axes[:, 0]:
        ax.grid(alpha=0.3)
    axes[-1, 0].set_xlabel("time [s]")
    return _save(fig, path, title)


def plot_history(history: dict, path: Path) -> Path:
    """Optimiser history: loss per step (log scale), one curve per stage."""
    plt = _plt()
    fig, ax = plt.subplots(figsize=(6, 3.5))
    for label, losses in history.items():
        ax.semilogy(np.arange(len(losses)), losses, label=label)
    ax.set_xlabel("step")
    ax.set_ylabel("design loss [-]")
    ax.grid(alpha=0.3, which="both")
    ax.legend(fontsize=8)
    return _save(fig, path)


def plot_layout(beam_length: float, n_elements: int, layouts: dict, path: Path,
                patch_length: float) -> Path:
    """Patch layouts drawn on the beam: one row per named layout."""
    plt = _plt()
    fig, ax = plt.subplots(figsize=(7, 0.8 + 0.6 * len(layouts)))
    for row, (name, (act, sen)) in enumerate(layouts.items()):
        yb = -row
        ax.plot([0, beam_length], [yb, yb], color="0.5", lw=6, solid_capstyle="butt")
        for x in act:
            ax.add_patch(plt.Rectangle((x - patch_length / 2, yb - 0.2), patch_length, 0.4,
                                       color="C3", label="actuator" if row == 0 else None))
        for x in sen:
            ax.add_patch(plt.Rectangle((x - patch_length / 2, yb - 0.2), patch_length, 0.4,
                                       color="C0", label="sensor" if row == 0 else None))
        ax.text(-0.01 * beam_length, yb, name, ha="right", va="center", fontsize=8)
    for e in range(n_elements + 1):
        ax.axvline(e * beam_length / n_elements, color="0.85", lw=0.5, zorder=0)
    ax.set_xlim(-0.35 * beam_length, 1.02 * beam_length)
    ax.set_ylim(-len(layouts) + 0.4, 0.8)
    ax.set_yticks([])
    ax.set_xlabel("x from the clamp [m]")
    ax.legend(loc="upper right", fontsize=8, ncol=2)
    return _save(fig, path)
