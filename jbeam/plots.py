"""Matplotlib figures (Agg backend; files only)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

__all__ = ["plot_open_vs_injection", "plot_pof_response", "plot_history", "plot_layout",
           "plot_time_response", "plot_frequency_response"]

#: one colour and line style per case, the same in every figure
CASE_STYLE = {
    "open": dict(color="0.45", lw=0.9, ls="-"),
    "G": dict(color="C0", lw=1.1, ls="-"),
    "K": dict(color="C3", lw=1.1, ls="-"),
    "K_saturated": dict(color="C2", lw=1.1, ls="-"),
}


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
        for kind, xs, colour in (("actuator", act, "C3"), ("sensor", sen, "C0")):
            for i, x in enumerate(xs):
                label = f"{kind} patch" if row == 0 and i == 0 else None  # one entry per kind
                ax.add_patch(plt.Rectangle((x - patch_length / 2, yb - 0.2), patch_length,
                                           0.4, color=colour, label=label))
        ax.text(-0.01 * beam_length, yb, name, ha="right", va="center", fontsize=8)
    for e in range(n_elements + 1):
        ax.axvline(e * beam_length / n_elements, color="0.85", lw=0.5, zorder=0)
    ax.set_xlim(-0.35 * beam_length, 1.02 * beam_length)
    ax.set_ylim(-len(layouts) + 0.4, 0.8)
    ax.set_yticks([])
    ax.set_xlabel("x from the clamp [m]")
    ax.axvline(0.0, color="k", lw=2.5)                       # the clamp
    ax.legend(loc="upper left", fontsize=8, ncol=1, frameon=False)
    return _save(fig, path)


def _signal(traj, signal, tip_scale=(1e3, "mm")):
    kind, i = signal
    if kind == "w_tip":
        return np.asarray(traj.w_tip) * tip_scale[0], f"tip w [{tip_scale[1]}]"
    if kind == "y":
        return np.asarray(traj.y)[:, i], f"sensor y{i + 1} [V]"
    return np.asarray(traj.u)[:, i], f"actuator u{i + 1} [V]"


def plot_time_response(cases: dict, path: Path, *, signals, t_split: float,
                       voltage_limit: float | None = None, title: str | None = None,
                       styles: dict | None = None) -> Path:
    """Time responses of several cases on shared axes: transient | tail.

    Args:
        cases: ``{label: (style key, Trajectory)}``, drawn in order on every row.
        signals: rows, each ``("w_tip", None)``, ``("y", i)`` or ``("u", j)``.
        t_split: end of the transient panel [s]; the right panel shows the rest of the
            horizon on its own vertical scale.
        voltage_limit: drive limit [V], drawn as dashed lines on every ``u`` row.
    """
    plt = _plt()
    styles = {**CASE_STYLE, **(styles or {})}
    rows = len(signals)
    fig, axes = plt.subplots(rows, 2, figsize=(9, 1.9 * rows + 0.8), squeeze=False,
                             gridspec_kw={"width_ratios": [2.2, 1]})
    w_max = max(float(np.abs(np.asarray(tr.w_tip)).max()) for _, tr in cases.values())
    tip_scale = (1e3, "mm") if w_max >= 1e-3 else (1e6, "um")
    for r, sig in enumerate(signals):
        for c, (lo, hi) in enumerate(((0.0, t_split), (t_split, np.inf))):
            ax = axes[r, c]
            for label, (key, traj) in cases.items():
                t = np.asarray(traj.t)
                v, ylabel = _signal(traj, sig, tip_scale)
                if sig[0] == "u" and not np.any(v):
                    continue
                sel = (t >= lo) & (t <= hi)
                ax.plot(t[sel] * 1e3, v[sel], label=label,
                        drawstyle="steps-post" if sig[0] == "u" else "default",
                        **styles[key])
            if sig[0] == "u" and voltage_limit is not None:
                for sgn in (1, -1):
                    ax.axhline(sgn * voltage_limit, color="k", ls="--", lw=0.8,
                               label=f"drive limit +-{voltage_limit:g} V" if sgn > 0 else None)
            ax.grid(alpha=0.3)
            if c == 0:
                ax.set_ylabel(ylabel)
        axes[r, 1].tick_params(labelsize=7)
    axes[0, 0].set_title("transient", fontsize=9)
    axes[0, 1].set_title("tail (own vertical scale)", fontsize=9)
    for c in range(2):
        axes[-1, c].set_xlabel("time [ms]")
    handles, labels = {}, []
    for ax in axes.ravel():
        for h, lab in zip(*ax.get_legend_handles_labels()):
            if lab not in handles:
                handles[lab] = h
                labels.append(lab)
    fig.legend([handles[lab] for lab in labels], labels, loc="lower center",
               ncol=min(len(labels), 4), fontsize=8, frameon=False)
    if title:
        fig.suptitle(title, fontsize=10)
    fig.tight_layout(rect=(0, 0.035 + 0.05 / rows, 1, 1))
    fig.savefig(path, dpi=130)
    plt.close(fig)
    return Path(path)


def plot_frequency_response(freqs_hz, curves: dict, path: Path, *, mode_freqs_hz=(),
                            tau: float | None = None, title: str | None = None) -> Path:
    """Tip receptance magnitude [m/N] (and phase) against frequency, log axes.

    Args:
        freqs_hz: (F,) frequencies [Hz]; curves: ``{label: (style key, (F,) complex)}``.
        mode_freqs_hz: open-loop natural frequencies, marked; tau: sampling interval [s]
            (its Nyquist frequency 1 / (2 tau) is marked).
    """
    plt = _plt()
    f = np.asarray(freqs_hz)
    fig, (ax, axp) = plt.subplots(2, 1, figsize=(7, 5), sharex=True,
                                  gridspec_kw={"height_ratios": [2.2, 1]})
    for label, (key, H) in curves.items():
        H = np.asarray(H)
        ax.loglog(f, np.abs(H), label=label, **CASE_STYLE[key])
        axp.semilogx(f, np.degrees(np.unwrap(np.angle(H))), **CASE_STYLE[key])
    for i, fm in enumerate(mode_freqs_hz):
        for a in (ax, axp):
            a.axvline(fm, color="0.7", lw=0.6, ls=":",
                      label="open-loop natural frequency" if (i == 0 and a is ax) else None)
    if tau:
        for a in (ax, axp):
            a.axvline(0.5 / tau, color="k", lw=0.7, ls="--",
                      label=f"tau Nyquist 1/(2 tau) = {0.5 / tau:g} Hz" if a is ax else None)
    ax.set_ylabel("|w_tip / F_tip| [m/N]")
    axp.set_ylabel("phase [deg]")
    axp.set_xlabel("frequency [Hz]")
    ax.set_xlim(f[0], f[-1])
    for a in (ax, axp):
        a.grid(alpha=0.3, which="both")
    ax.legend(fontsize=8, loc="lower left")
    return _save(fig, path, title)
