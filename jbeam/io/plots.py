"""Matplotlib figures (Agg backend; files only)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

__all__ = ["plot_layout", "plot_time_response", "plot_frequency_response", "plot_pole_map",
           "plot_history", "design_figures", "length_scale", "voltage_scale",
           "decay_horizon", "decay_span"]

#: one colour and line style per case, the same in every figure
CASE_STYLE = {
    "open": dict(color="0.45", lw=0.9, ls="-"),
    "G": dict(color="C0", lw=1.1, ls="-"),
    "K": dict(color="C3", lw=1.1, ls="-"),
    "K_saturated": dict(color="C2", lw=1.1, ls="-"),
}


def length_scale(peak: float) -> tuple[float, str]:
    """(factor, unit) that shows a deflection of size ``peak`` [m] as m, mm, um or nm."""
    for f, unit in ((1.0, "m"), (1e3, "mm"), (1e6, "um")):
        if peak * f >= 1.0:
            return f, unit
    return 1e9, "nm"


def voltage_scale(peak: float) -> tuple[float, str]:
    """(factor, unit) that shows a voltage of size ``peak`` [V] in uV, mV, V, kV or MV."""
    for f, unit in ((1e-6, "MV"), (1e-3, "kV"), (1.0, "V"), (1e3, "mV")):
        if peak * f >= 1.0:
            return f, unit
    return 1e6, "uV"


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


def plot_layout(beam_length: float, n_elements: int, layouts: dict, path: Path,
                patch_length: float) -> Path:
    """Patch layouts drawn on the beam: one row per named layout, one box per patch.

    Each box is outlined and inset by 4 % of the patch length at either end, so two
    patches in adjacent cells read as two boxes."""
    plt = _plt()
    fig, ax = plt.subplots(figsize=(7, 0.8 + 0.6 * len(layouts)))
    for row, (name, (act, sen)) in enumerate(layouts.items()):
        yb = -row
        ax.plot([0, beam_length], [yb, yb], color="0.5", lw=6, solid_capstyle="butt")
        for kind, xs, colour in (("actuator", act, "C3"), ("sensor", sen, "C0")):
            for i, x in enumerate(xs):
                label = f"{kind} patch" if row == 0 and i == 0 else None  # one entry per kind
                # one box each, outlined and inset, so adjacent patches stay two boxes
                ax.add_patch(plt.Rectangle((x - 0.46 * patch_length, yb - 0.2),
                                           0.92 * patch_length, 0.4, facecolor=colour,
                                           edgecolor="k", lw=0.7, label=label))
        ax.text(-0.01 * beam_length, yb, name, ha="right", va="center", fontsize=8)
    for e in range(n_elements + 1):
        ax.axvline(e * beam_length / n_elements, color="0.85", lw=0.5, zorder=0)
    ax.set_xlim(-0.35 * beam_length, 1.02 * beam_length)   # room on the left for the names
    ax.set_xticks(np.linspace(0.0, beam_length, 5))        # ticks on the beam only: x >= 0
    ax.set_ylim(-len(layouts) + 0.4, 0.8)
    ax.set_yticks([])
    ax.set_xlabel("x from the clamp [m]")
    ax.axvline(0.0, color="k", lw=2.5)                       # the clamp
    ax.legend(loc="upper left", fontsize=8, ncol=1, frameon=False)
    return _save(fig, path)


#: the history figure's caption: what its curves are and why the winner's need not end
#: lowest
HISTORY_CAPTION = (
    "Curves: each start's loss at its deployed gain (re-optimized every step), the voltage "
    "penalty at the step's continuation weight, which grows to its final value: the curves "
    "can rise. The winner is chosen by the certified loss of its answer (layout searched, "
    "K polished to the exact limit), so its curve need not end lowest.")


def plot_history(history, winner, path: Path, *, certified_loss: float | None = None,
                 exhaustive_loss: float | None = None) -> Path:
    """The gradient phase of ``jbeam optimize``: each start's loss against the Adam step.

    Args:
        history: (starts, steps) losses (NaN for a frozen start); step ``k`` (0-based)
            is drawn at ``k + 1``, numbered as the progress bar counts them
            ("step 1/4" .. "step 4/4"), with integer ticks only.
        winner: the winning start's index (None: none certified).
        certified_loss, exhaustive_loss: horizontal lines (None: not drawn).

    The caption (:data:`HISTORY_CAPTION`) is wrapped to the figure's width.
    """
    fig = history_figure(history, winner, certified_loss=certified_loss,
                         exhaustive_loss=exhaustive_loss)
    fig.savefig(path, dpi=130)
    _plt().close(fig)
    return Path(path)


def history_figure(history, winner, *, certified_loss: float | None = None,
                   exhaustive_loss: float | None = None):
    """The :func:`plot_history` figure, laid out and not saved (the caller closes it)."""
    import textwrap

    from matplotlib.ticker import MaxNLocator

    plt = _plt()
    h = np.atleast_2d(np.asarray(history, dtype=float))
    width = 7.0
    fig, ax = plt.subplots(figsize=(width, 4.8))
    steps = np.arange(1, h.shape[1] + 1)
    other = 1 if winner == 0 else 0
    for i, row in enumerate(h):
        ax.semilogy(steps, row, color="C3" if i == winner else "0.7",
                    lw=1.8 if i == winner else 0.8, marker="o" if h.shape[1] < 12 else None,
                    ms=3 if i == winner else 2,
                    label="winning start (search loss; won on certified loss, see below)"
                    if i == winner else ("other starts (search loss)" if i == other
                                         else None))
    if certified_loss is not None:
        ax.axhline(certified_loss, color="C2", ls="--", label="certified loss of the answer")
    if exhaustive_loss is not None:
        ax.axhline(exhaustive_loss, color="k", ls=":",
                   label="brute force's best layout, certified")
    ax.set_xlabel(f"Adam step (1 to {h.shape[1]}, as the progress bar counts them)")
    ax.set_ylabel("design loss at the deployed gain,\nwith the voltage penalty [-]")
    ax.xaxis.set_major_locator(MaxNLocator(integer=True, min_n_ticks=1))
    ax.set_xlim(0.5, h.shape[1] + 0.5)
    ax.grid(alpha=0.3, which="both")
    ax.legend(fontsize=7)
    # ~ 0.55 em per character at 6.5 pt: the caption wrapped to the figure's width
    chars = int(width * 72 / (0.55 * 6.5)) - 4
    caption = "\n".join(textwrap.wrap(HISTORY_CAPTION, chars))
    lines = caption.count("\n") + 1
    fig.text(0.01, 0.01, caption, fontsize=6.5, va="bottom", ha="left")
    fig.tight_layout(rect=(0, 0.03 + 0.025 * lines, 1, 1))
    return fig


def decay_horizon(t, signals, *, level: float = 0.02, cap: float | None = None,
                  margin: float = 1.2) -> float:
    """The time [s] after which every signal in ``signals`` stays within ``level`` of its
    own peak (the envelope has decayed), times ``margin``; at most ``cap`` and at most
    the simulated ``t[-1]`` (:func:`decay_span` also says which one cut it).

    Args:
        t: (T,) times [s]; signals: iterable of (T,) arrays (e.g. the tip deflection of
            the closed loop); a signal that never leaves the band gives ``t[0]``.
    """
    return decay_span(t, signals, level=level, cap=cap, margin=margin)[0]


def decay_span(t, signals, *, level: float = 0.02, cap: float | None = None,
               margin: float = 1.2) -> tuple[float, str | None]:
    """``(span, cut)``: :func:`decay_horizon`'s span and what ended it short of the
    decay's own time x ``margin``: ``"cap"`` (``cap``), ``"horizon"`` (the simulated
    ``t[-1]``) or None (the decay itself)."""
    t = np.asarray(t, dtype=float)
    end = t[0]
    for v in signals:
        a = np.abs(np.asarray(v, dtype=float))
        peak = float(a.max()) if a.size else 0.0
        if not peak > 0:
            continue
        out = np.flatnonzero(a > level * peak)
        end = max(end, t[min(out[-1] + 1, t.size - 1)] if out.size else t[0])
    want = end * margin
    span, cut = want, None
    if span > t[-1]:
        span, cut = float(t[-1]), "horizon"
    if cap is not None and span > cap:
        span, cut = float(cap), "cap"
    return float(span), cut


def _raw(traj, signal):
    kind, i = signal
    if kind == "w_tip":
        return np.asarray(traj.w_tip)
    return np.asarray(traj.y if kind == "y" else traj.u)[:, i]


def _row_scale(cases: dict, signal, voltage_limit=None) -> tuple[float, str]:
    """(factor, unit) of one row: the largest value any case draws there (for drives, at
    least the limit, so the limit lines stay on the axes' scale)."""
    peak = max(float(np.abs(_raw(tr, signal)).max()) for _, tr in cases.values())
    if signal[0] == "w_tip":
        return length_scale(peak)
    if signal[0] == "u" and voltage_limit:
        peak = max(peak, voltage_limit)
    return voltage_scale(peak)


def _label(signal, unit: str) -> str:
    kind, i = signal
    return {"w_tip": f"tip w [{unit}]", "y": f"sensor y{(i or 0) + 1} [{unit}]",
            "u": f"actuator u{(i or 0) + 1} [{unit}]"}[kind]


def plot_time_response(cases: dict, path: Path, *, signals, t_split: float,
                       voltage_limit: float | None = None, title: str | None = None,
                       styles: dict | None = None) -> Path:
    """Time responses of several cases on shared axes: transient | tail.

    Args:
        cases: ``{label: (style key, Trajectory)}``, drawn in order on every row.
        signals: rows, each ``("w_tip", None)``, ``("y", i)`` or ``("u", j)``.
        t_split: end of the transient panel [s]; the right panel shows the rest of the
            horizon on its own vertical scale.
        voltage_limit: drive limit [V], drawn as dashed lines on every ``u`` row; where
            the drive is far above it (the lines would sit on zero) the row also says
            how many times the limit the peak is.

    Each row has its own unit, chosen from the largest value drawn in it: tip deflection
    in m, mm, um or nm, voltages in uV, mV, V, kV or MV.
    """
    plt = _plt()
    styles = {**CASE_STYLE, **(styles or {})}
    rows = len(signals)
    fig, axes = plt.subplots(rows, 2, figsize=(9, 1.9 * rows + 0.8), squeeze=False,
                             gridspec_kw={"width_ratios": [2.2, 1]})
    for r, sig in enumerate(signals):
        factor, unit = _row_scale(cases, sig, voltage_limit)
        for c, (lo, hi) in enumerate(((0.0, t_split), (t_split, np.inf))):
            ax = axes[r, c]
            for label, (key, traj) in cases.items():
                t = np.asarray(traj.t)
                v = _raw(traj, sig) * factor
                if sig[0] == "u" and not np.any(v):
                    continue
                sel = (t >= lo) & (t <= hi)
                ax.plot(t[sel] * 1e3, v[sel], label=label,
                        drawstyle="steps-post" if sig[0] == "u" else "default",
                        **styles[key])
            if sig[0] == "u" and voltage_limit is not None:
                lim = voltage_limit * factor
                for sgn in (1, -1):
                    ax.axhline(sgn * lim, color="k", ls="--", lw=0.8,
                               label=f"drive limit +-{voltage_limit:g} V" if sgn > 0 else None)
                peak_u = max(float(np.abs(np.asarray(tr.u)[:, sig[1]]).max())
                             for _, tr in cases.values())
                if c == 0 and peak_u > 5 * voltage_limit:
                    ax.text(0.99, 0.95, f"peak {peak_u / voltage_limit:.3g} x the "
                            f"+-{voltage_limit:g} V limit (dashed)", transform=ax.transAxes,
                            ha="right", va="top", fontsize=7,
                            bbox=dict(facecolor="w", edgecolor="0.6", lw=0.5))
            ax.grid(alpha=0.3)
            if c == 0:
                ax.set_ylabel(_label(sig, unit))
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


#: marker per case of the pole map
POLE_STYLE = {
    "open": dict(marker="x", color="0.35", s=36, lw=1.2),
    "G": dict(marker="o", facecolors="none", edgecolors="C0", s=46, lw=1.2),
    "K": dict(marker="+", color="C3", s=70, lw=1.4),
    "K_full": dict(marker=".", color="C1", s=18, lw=0.8),
}


def plot_pole_map(poles: dict, path: Path, *, tau: float, title: str | None = None,
                  zoom: bool = True) -> Path:
    """Closed-loop poles in the z-plane of the tau-rate loop, with the unit circle.

    Args:
        poles: ``{label: (style key, (n,) complex eigenvalues)}``; style keys ``"open"``
            (``Phi_tau``), ``"G"`` (``Phi_tau + G C``), ``"K"`` (``Phi_tau + Gamma_N K C``)
            and ``"K_full"`` (the K loop on the full-order model).
        tau: output-sampling interval [s] (the map's sampling period).
        zoom: add a panel zoomed on the slowest (largest |z|) poles of the design model.

    Poles outside the unit circle are labelled "unstable".

    A pole ``z`` stands for ``s = ln(z) / tau``: its radius ``|z| = e^{-zeta omega tau}``
    is the decay per period (stable inside the circle), its angle ``omega_d tau``.
    """
    plt = _plt()
    ncol = 2 if zoom else 1
    fig, axes = plt.subplots(1, ncol, figsize=(5.2 * ncol, 5.6), squeeze=False)
    th = np.linspace(0, 2 * np.pi, 721)
    all_z = np.concatenate([np.atleast_1d(np.asarray(z, complex)) for _, z in poles.values()])
    rho = float(np.max(np.abs(all_z))) if all_z.size else 1.0
    for k, ax in enumerate(axes[0]):
        ax.plot(np.cos(th), np.sin(th), color="k", lw=0.8, label="unit circle |z| = 1")
        for label, (key, z) in poles.items():
            z = np.atleast_1d(np.asarray(z, complex))
            r = float(np.max(np.abs(z))) if z.size else float("nan")
            ax.scatter(z.real, z.imag, label=f"{label} (rho = {r:.4f})" if k == 0 else None,
                       zorder=3, **POLE_STYLE[key])
        ax.axhline(0, color="0.8", lw=0.5, zorder=0)
        ax.axvline(0, color="0.8", lw=0.5, zorder=0)
        ax.set_aspect("equal")
        ax.grid(alpha=0.3)
        ax.set_xlabel("Re z")
        ax.set_ylabel("Im z")
    lim = max(1.05, 1.05 * rho)
    axes[0, 0].set_xlim(-lim, lim)
    axes[0, 0].set_ylim(-lim, lim)
    axes[0, 0].set_title(f"z-plane of the tau-rate loop (tau = {tau * 1e3:g} ms)",
                         fontsize=9)
    design_z = [np.atleast_1d(np.asarray(z, complex)) for key, z in poles.values()
                if key != "K_full"]
    design_z = np.concatenate(design_z) if design_z else all_z
    for z in all_z[np.abs(all_z) > 1]:
        axes[0, 0].annotate("unstable", (z.real, z.imag), textcoords="offset points",
                            xytext=(4, 6), fontsize=7, color="C3")
    if zoom and design_z.size:
        upper = design_z[design_z.imag >= 0]
        c = upper[np.argmax(np.abs(upper))]        # the slowest pole of the design model
        cluster = all_z[np.abs(all_z - c) < 0.25]
        half = max(0.03, 1.4 * float(np.max(np.abs(cluster - c))))
        axes[0, 1].set_xlim(c.real - half, c.real + half)
        axes[0, 1].set_ylim(c.imag - half, c.imag + half)
        axes[0, 1].set_title(f"zoom on the design model's slowest poles (near z = "
                             f"{c.real:.3f} + {c.imag:.3f}j)", fontsize=9)
    handles, labels = axes[0, 0].get_legend_handles_labels()
    fig.legend(handles, labels, loc="lower center", ncol=3 if ncol == 2 else 1, fontsize=8,
               frameon=False)
    if title:
        fig.suptitle(title, fontsize=10)
    fig.tight_layout(rect=(0, 0.1 if ncol == 2 else 0.2, 1, 1))
    fig.savefig(path, dpi=130)
    plt.close(fig)
    return Path(path)


def design_figures(res: dict, trajs: dict, out: Path) -> list[Path]:
    """The figures of ``jbeam design --out``: the pole map and the response, both at the
    design disturbance ``[disturbance].impulse``; returns the paths written.

    Args:
        res: results of :func:`jbeam.design.evaluate.design_config` (``poles_z``, ``tau``,
            ``impulse_Ns``, ``voltage_limit_V``, ``horizon_s``).
        trajs: its trajectories (``"open"``, ``"G_held"``, ``"K"``).
        out: directory.
    """
    out = Path(out)
    labels = {"open": "open loop, Phi_tau", "G": "ideal injection, Phi_tau + G C",
              "K": "POF, Phi_tau + Gamma_N K C", "K_full": "POF on the full-order model"}
    drawn = {labels[k]: (k, np.asarray([complex(a, b) for a, b in v]))
             for k, v in res["poles_z"].items() if k in labels}
    r0, limit = float(res["impulse_Ns"]), float(res["voltage_limit_V"])
    paths = [plot_pole_map(drawn, out / "design_poles.png", tau=float(res["tau"]),
                           title="Poles of the sampled loops (inside the circle: stable)")]
    m = np.asarray(trajs["K"].u).shape[1]
    f1 = float(res["freqs_hz"][0])
    t_split = min(float(res["horizon_s"]) / 2, max(10 * float(res["tau"]), 2.5 / f1))
    paths.append(plot_time_response(
        {"open loop": ("open", trajs["open"]),
         "ideal injection G (held over tau)": ("G", trajs["G_held"]),
         "POF gain K": ("K", trajs["K"])}, out / "design_response.png",
        signals=[("w_tip", None)] + [("u", j) for j in range(m)], t_split=t_split,
        voltage_limit=limit,
        title=f"Response to an ideal tip impulse of {r0:g} N s ([disturbance].impulse) on "
              "a sampling instant\n(not the certified tap: its duration, at any arrival "
              "phase)"))
    return paths
