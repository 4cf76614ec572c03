"""Figures of a recorded run (matplotlib, Agg canvas: no display, no pyplot global state).

Each ``figure_*`` function returns a :class:`matplotlib.figure.Figure`; :func:`png_bytes` renders
one. Long logs are drawn through a min/max envelope per pixel column (:func:`envelope`), so an
hour at 1 kHz keeps its peaks and draws in a moment. Events are marked on every time axis:
trips red, state changes grey dashed, other events (warnings, commands, recorder notices) orange
dotted; saturated output spans are shaded.
"""

from __future__ import annotations

import io
from typing import Sequence

import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure

from sepa.states import STATE_CODES, STATE_NAMES

#: line points per series at most (min/max pairs beyond that)
MAX_POINTS = 4000
TRACKING = STATE_CODES["tracking"]
JOINT_COLORS = ("tab:blue", "tab:orange")
CHANNEL_COLORS = ("tab:blue", "tab:orange", "tab:green")
RUN_COLORS = ("tab:blue", "tab:orange", "tab:green", "tab:red", "tab:purple", "tab:brown", "tab:pink", "tab:olive")


def new_figure(width_in: float, height_in: float) -> Figure:
    fig = Figure(figsize=(width_in, height_in), layout="constrained")
    FigureCanvasAgg(fig)
    return fig


def png_bytes(fig: Figure, dpi: int = 100) -> bytes:
    """The figure as PNG bytes."""
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=dpi)
    return buf.getvalue()


def envelope(t: np.ndarray, y: np.ndarray, max_points: int = MAX_POINTS) -> tuple[np.ndarray, np.ndarray]:
    """(t, y) reduced to at most ~max_points points keeping each bucket's minimum and maximum."""
    n = len(t)
    if n <= max_points:
        return t, y
    b = int(np.ceil(2 * n / max_points))
    m = n // b
    tb = t[: m * b].reshape(m, b)
    yb = y[: m * b].reshape(m, b)
    lo, hi = yb.min(axis=1), yb.max(axis=1)
    t2 = np.empty(2 * m)
    y2 = np.empty(2 * m)
    t2[0::2] = tb[:, 0]
    t2[1::2] = tb[:, b // 2]
    first_is_min = yb.argmin(axis=1) <= yb.argmax(axis=1)
    y2[0::2] = np.where(first_is_min, lo, hi)
    y2[1::2] = np.where(first_is_min, hi, lo)
    return t2, y2


def _plot(ax, t, y, **kw) -> None:
    tt, yy = envelope(np.asarray(t, float), np.asarray(y, float))
    ax.plot(tt, yy, **kw)


def mark_events(ax, events: Sequence[dict], label: bool = False) -> None:
    """Vertical lines at the events' times (see the module docstring for the styles)."""
    shown = 0
    for e in events[:400]:
        kind = e["kind"]
        if kind == "trip":
            style = dict(color="tab:red", lw=1.2, ls="-")
        elif kind == "state":
            style = dict(color="0.45", lw=0.8, ls="--")
        else:
            style = dict(color="tab:orange", lw=0.8, ls=":")
        ax.axvline(e["t_s"], **style, zorder=0.5)
        if label and shown < 12:
            ax.annotate(
                e["text"][:40],
                xy=(e["t_s"], 1.0),
                xycoords=("data", "axes fraction"),
                rotation=90,
                va="top",
                ha="right",
                fontsize=6,
                color=style["color"],
            )
            shown += 1


def runs_of(flag: np.ndarray) -> list[tuple[int, int]]:
    """[start, end) index ranges where flag is True."""
    if not len(flag) or not flag.any():
        return []
    d = np.diff(np.r_[False, flag, False].astype(np.int8))
    return list(zip(np.nonzero(d == 1)[0].tolist(), np.nonzero(d == -1)[0].tolist()))


def shade_saturation(ax, cycles: np.ndarray, n_outputs: int) -> None:
    t = cycles["t_s"]
    mask = cycles["saturation_mask"]
    for i in range(n_outputs):
        flag = ((mask >> np.uint64(i)) & np.uint64(1)).astype(bool)
        spans = runs_of(flag)
        if len(spans) > 300:  # merge: one span per bucket keeps the picture honest and cheap
            edges = np.linspace(0, len(t), 301).astype(int)
            spans = [(a, b) for a, b in zip(edges[:-1], edges[1:]) if flag[a:b].any()]
        for a, b in spans:
            ax.axvspan(t[a], t[min(b, len(t) - 1)], color=CHANNEL_COLORS[i], alpha=0.15, lw=0)


def _legend(ax, **kw) -> None:
    """A legend only when something is labelled (an empty window has nothing to label)."""
    if ax.get_legend_handles_labels()[0]:
        ax.legend(**kw)


def _no_data(ax, what: str = "no cycles in the window") -> None:
    ax.text(0.5, 0.5, what, transform=ax.transAxes, ha="center", va="center", color="0.5")


# --- single-run figures ---------------------------------------------------------------------------


def figure_tracking(cycles: np.ndarray, events: Sequence[dict], steps: Sequence[dict] = ()) -> Figure:
    """Joint angles (potentiometer) against the reference, one panel per joint."""
    fig = new_figure(10, 5.5)
    axes = fig.subplots(2, 1, sharex=True)
    t = cycles["t_s"]
    for j, ax in enumerate(axes):
        if len(t):
            _plot(ax, t, cycles["q_ref_rad"][:, j], color="k", lw=1.0, ls="--", label="reference θd")
            _plot(ax, t, cycles["q_raw_rad"][:, j], color=JOINT_COLORS[j], lw=1.0, label="measured θ (pot)")
        else:
            _no_data(ax)
        mark_events(ax, events, label=j == 0)
        for s in steps:
            ax.axvline(s.get("loop_t_s", s["t_s"]), color="tab:green", lw=0.6, alpha=0.6)
        ax.set_ylabel(f"θ{j + 1}, rad")
        ax.grid(alpha=0.3)
        _legend(ax, loc="lower right", fontsize=8)
    axes[0].set_title("Joint angles against the reference")
    axes[-1].set_xlabel("t, s")
    return fig


def figure_errors(cycles: np.ndarray, events: Sequence[dict], joints: Sequence[dict] = ()) -> Figure:
    """Tracking errors e = θd − θ per joint, with their RMS band."""
    fig = new_figure(10, 5)
    axes = fig.subplots(2, 1, sharex=True)
    t = cycles["t_s"]
    for j, ax in enumerate(axes):
        if len(t):
            _plot(ax, t, cycles["error_rad"][:, j], color=JOINT_COLORS[j], lw=0.9, label=f"e{j + 1}")
            if j < len(joints):
                r = joints[j]["rms_error_rad"]
                ax.axhspan(-r, r, color=JOINT_COLORS[j], alpha=0.1, label=f"±RMS {r:.3g} rad")
        else:
            _no_data(ax)
        mark_events(ax, events)
        ax.axhline(0.0, color="k", lw=0.5)
        ax.set_ylabel(f"e{j + 1}, rad")
        ax.grid(alpha=0.3)
        _legend(ax, loc="upper right", fontsize=8)
    axes[0].set_title("Tracking errors (reference − measured angle)")
    axes[-1].set_xlabel("t, s")
    return fig


def figure_commands(
    cycles: np.ndarray, events: Sequence[dict], n_outputs: int, limits_v: Sequence[float] = ()
) -> Figure:
    """Controller torques (generalised) and motor commands (V), saturated spans shaded."""
    fig = new_figure(10, 5.5)
    ax1, ax2 = fig.subplots(2, 1, sharex=True)
    t = cycles["t_s"]
    if len(t):
        for j in range(2):
            _plot(ax1, t, cycles["tau_ctrl_nm"][:, j], color=JOINT_COLORS[j], lw=0.9, label=f"τ{j + 1}")
        for i in range(n_outputs):
            _plot(ax2, t, cycles["command_v"][:, i], color=CHANNEL_COLORS[i], lw=0.9, label=f"motor {'ABC'[i]}")
        shade_saturation(ax2, cycles, n_outputs)
        for i, lim in enumerate(limits_v[:n_outputs]):
            for s in (-1, 1):
                ax2.axhline(s * lim, color=CHANNEL_COLORS[i], lw=0.6, ls="--")
    else:
        _no_data(ax1)
    for ax in (ax1, ax2):
        mark_events(ax, events)
        ax.grid(alpha=0.3)
        _legend(ax, loc="upper right", fontsize=8)
    ax1.set_ylabel("controller τ, N·m")
    ax2.set_ylabel("command, V")
    ax1.set_title("Control effort: controller torques and amplifier commands (shaded: saturated)")
    ax2.set_xlabel("t, s")
    return fig


def figure_phase_planes(cycles: np.ndarray) -> Figure:
    """Error against error rate per joint over the tracking cycles (start ○, end ×)."""
    fig = new_figure(10, 4.5)
    axes = fig.subplots(1, 2)
    trk = cycles["state"] == TRACKING
    for j, ax in enumerate(axes):
        e = cycles["error_rad"][:, j][trk]
        ed = cycles["error_rate_rad_s"][:, j][trk]
        if len(e):
            stride = max(1, len(e) // 20000)
            ax.plot(e[::stride], ed[::stride], color=JOINT_COLORS[j], lw=0.6, alpha=0.8)
            ax.plot(e[0], ed[0], "o", color="k", mfc="none", label="start")
            ax.plot(e[-1], ed[-1], "x", color="k", label="end")
            _legend(ax, fontsize=8)
        else:
            _no_data(ax, "no tracking cycles")
        ax.axhline(0.0, color="k", lw=0.5)
        ax.axvline(0.0, color="k", lw=0.5)
        ax.set_xlabel(f"e{j + 1}, rad")
        ax.set_ylabel(f"ė{j + 1}, rad/s")
        ax.set_title(f"Phase plane, joint {j + 1}")
        ax.grid(alpha=0.3)
    return fig


def _hist_panel(
    ax, x_us: np.ndarray, title: str, nominal_us: float | None = None, color: str = "tab:blue", label: str | None = None
) -> None:
    if len(x_us) == 0:
        _no_data(ax)
        ax.set_title(title)
        return
    lo, hi = float(np.min(x_us)), float(np.max(x_us))
    if hi <= lo:
        lo, hi = lo - 0.5, hi + 0.5
    ax.hist(x_us, bins=80, range=(lo, hi), color=color, alpha=0.75, log=True, label=label, histtype="stepfilled")
    if nominal_us:
        ax.axvline(nominal_us, color="k", lw=0.8, ls="--")
    ax.set_title(title, fontsize=10)
    ax.ticklabel_format(axis="x", useOffset=False, style="plain")
    ax.set_xlabel("µs")
    ax.grid(alpha=0.3)


def figure_timing(cycles: np.ndarray, rate_hz: float, late_cycles: int) -> Figure:
    """Histograms of the loop period, the latency and the compute time (log counts)."""
    fig = new_figure(11, 3.8)
    axes = fig.subplots(1, 3)
    period = cycles["period_s"][1:] * 1e6 if len(cycles) > 1 else np.zeros(0)
    _hist_panel(axes[0], period, "period", 1e6 / rate_hz)
    _hist_panel(axes[1], cycles["latency_s"] * 1e6, "latency (start − deadline)")
    _hist_panel(axes[2], cycles["compute_s"] * 1e6, "compute (start → output written)", 1e6 / rate_hz, "tab:green")
    axes[0].set_ylabel("cycles")
    fig.suptitle(f"Loop timing at {rate_hz:g} Hz: {late_cycles} late cycles (dashed: nominal period)")
    return fig


def figure_events(cycles: np.ndarray, events: Sequence[dict]) -> Figure:
    """The daemon state and the guard mask over time, with every event marked and labelled."""
    fig = new_figure(10, 3.6)
    ax1, ax2 = fig.subplots(2, 1, sharex=True, height_ratios=(2, 1))
    t = cycles["t_s"]
    if len(t):
        _plot(ax1, t, cycles["state"].astype(float), color="k", lw=1.2, drawstyle="steps-post")
        _plot(ax2, t, (cycles["guard_mask"] != 0).astype(float), color="tab:red", lw=1.0, drawstyle="steps-post")
        _plot(
            ax2,
            t,
            (cycles["saturation_mask"] != 0).astype(float) * 0.5,
            color="tab:purple",
            lw=0.8,
            drawstyle="steps-post",
        )
    else:
        _no_data(ax1)
    codes = sorted(STATE_NAMES)
    ax1.set_yticks(codes, [STATE_NAMES[c] for c in codes], fontsize=7)
    ax1.set_ylim(-0.5, max(codes) + 0.5)
    ax2.set_yticks([0, 0.5, 1], ["ok", "saturated", "tripped"], fontsize=7)
    ax2.set_ylim(-0.2, 1.2)
    for ax in (ax1, ax2):
        mark_events(ax, events, label=ax is ax1)
        ax.grid(alpha=0.3)
    ax1.set_title("State, guards and events")
    ax2.set_xlabel("t, s")
    return fig


def figure_main(cycles: np.ndarray, events: Sequence[dict], n_outputs: int, title: str = "") -> Figure:
    """The one-page overview (``--plot``): angles against the reference, errors, motor commands, state."""
    fig = new_figure(11, 9)
    axes = fig.subplots(4, 1, sharex=True, height_ratios=(3, 2, 2, 1))
    t = cycles["t_s"]
    if len(t):
        for j in range(2):
            _plot(axes[0], t, cycles["q_ref_rad"][:, j], color="k", lw=0.9, ls="--", label="θd" if j == 0 else None)
            _plot(axes[0], t, cycles["q_raw_rad"][:, j], color=JOINT_COLORS[j], lw=1.0, label=f"θ{j + 1}")
            _plot(axes[1], t, cycles["error_rad"][:, j], color=JOINT_COLORS[j], lw=0.8, label=f"e{j + 1}")
        for i in range(n_outputs):
            _plot(axes[2], t, cycles["command_v"][:, i], color=CHANNEL_COLORS[i], lw=0.8, label=f"motor {'ABC'[i]}")
        shade_saturation(axes[2], cycles, n_outputs)
        _plot(axes[3], t, cycles["state"].astype(float), color="k", lw=1.0, drawstyle="steps-post")
    else:
        _no_data(axes[0])
    for ax, lab in zip(axes, ("angle, rad", "error, rad", "command, V", "state")):
        mark_events(ax, events, label=ax is axes[0])
        ax.set_ylabel(lab)
        ax.grid(alpha=0.3)
    for ax in axes[:3]:
        _legend(ax, loc="upper right", fontsize=8, ncol=3)
    codes = sorted(STATE_NAMES)
    axes[3].set_yticks(codes, [STATE_NAMES[c] for c in codes], fontsize=6)
    axes[-1].set_xlabel("t, s")
    axes[0].set_title(title or "Run overview")
    return fig


# --- several runs -----------------------------------------------------------------------------------


def figure_compare_tracking(runs: Sequence[tuple[str, np.ndarray]]) -> Figure:
    """Overlaid angles (with the first run's reference) and errors of several runs, per joint."""
    fig = new_figure(11, 8)
    axes = fig.subplots(4, 1, sharex=True)
    for k, (label, c) in enumerate(runs):
        color = RUN_COLORS[k % len(RUN_COLORS)]
        t = c["t_s"]
        if not len(t):
            continue
        for j in range(2):
            if k == 0:
                _plot(axes[j], t, c["q_ref_rad"][:, j], color="k", lw=0.9, ls="--", label="θd (first run)")
            _plot(axes[j], t, c["q_raw_rad"][:, j], color=color, lw=0.9, label=label)
            _plot(axes[2 + j], t, c["error_rad"][:, j], color=color, lw=0.8, label=label)
    for j in range(2):
        axes[j].set_ylabel(f"θ{j + 1}, rad")
        axes[2 + j].set_ylabel(f"e{j + 1}, rad")
    for ax in axes:
        ax.grid(alpha=0.3)
        _legend(ax, loc="upper right", fontsize=7)
    axes[0].set_title("Runs compared: angles and tracking errors")
    axes[-1].set_xlabel("t, s")
    return fig


def figure_compare_commands(runs: Sequence[tuple[str, np.ndarray]]) -> Figure:
    """Overlaid controller torques of several runs, per joint."""
    fig = new_figure(11, 5)
    axes = fig.subplots(2, 1, sharex=True)
    for k, (label, c) in enumerate(runs):
        color = RUN_COLORS[k % len(RUN_COLORS)]
        for j in range(2):
            if len(c):
                _plot(axes[j], c["t_s"], c["tau_ctrl_nm"][:, j], color=color, lw=0.8, label=label)
    for j, ax in enumerate(axes):
        ax.set_ylabel(f"τ{j + 1}, N·m")
        ax.grid(alpha=0.3)
        _legend(ax, loc="upper right", fontsize=7)
    axes[0].set_title("Runs compared: controller torques")
    axes[-1].set_xlabel("t, s")
    return fig


def figure_compare_phase(runs: Sequence[tuple[str, np.ndarray]]) -> Figure:
    fig = new_figure(10, 4.5)
    axes = fig.subplots(1, 2)
    for k, (label, c) in enumerate(runs):
        trk = c["state"] == TRACKING
        for j, ax in enumerate(axes):
            e, ed = c["error_rad"][:, j][trk], c["error_rate_rad_s"][:, j][trk]
            stride = max(1, len(e) // 20000)
            ax.plot(e[::stride], ed[::stride], color=RUN_COLORS[k % len(RUN_COLORS)], lw=0.6, alpha=0.7, label=label)
    for j, ax in enumerate(axes):
        ax.set_xlabel(f"e{j + 1}, rad")
        ax.set_ylabel(f"ė{j + 1}, rad/s")
        ax.set_title(f"Phase planes compared, joint {j + 1}")
        ax.grid(alpha=0.3)
        _legend(ax, fontsize=7)
    return fig


def figure_compare_timing(runs: Sequence[tuple[str, np.ndarray]]) -> Figure:
    fig = new_figure(11, 3.8)
    axes = fig.subplots(1, 2)
    for k, (label, c) in enumerate(runs):
        color = RUN_COLORS[k % len(RUN_COLORS)]
        if len(c) > 1:
            axes[0].hist(c["period_s"][1:] * 1e6, bins=80, log=True, histtype="step", color=color, label=label)
        if len(c):
            axes[1].hist(c["compute_s"] * 1e6, bins=80, log=True, histtype="step", color=color, label=label)
    for ax, title in zip(axes, ("period", "compute")):
        ax.set_title(title)
        ax.set_xlabel("µs")
        ax.grid(alpha=0.3)
        _legend(ax, fontsize=7)
    axes[0].set_ylabel("cycles")
    return fig
