"""Figures of a recorded run (matplotlib, Agg canvas: no display, no pyplot global state).

Each ``figure_*`` function returns a :class:`matplotlib.figure.Figure`; :func:`png_bytes` renders
one. Every trace goes through :func:`envelope` (the minimum and maximum of each pixel column's
cycles, in their order), so an hour at 1 kHz keeps every spike and draws in a moment; the phase
planes through :func:`envelope_xy` (each bucket's extremes on both axes), the histograms are
binned with numpy once and drawn as steps.

What a figure shows and what it leaves out agree with the metrics: the tracking errors are drawn
over the cycles the tables use (:func:`sepa.summary.tracked_mask`), and the other spans — faulted,
stopping, idle, an approach move … — are shaded with their state's name instead of drawn as
error. Events are numbered markers on every time axis (trips red, state changes grey dashed,
controller switches blue, other events orange dotted); the numbers are those of the event table
(:func:`event_rows`, drawn under the overview PNG by :func:`events_table`, listed under the
figures in the HTML report). Saturated output spans are shaded on the command panels.
"""

from __future__ import annotations

import io
from typing import Sequence, Union, cast

import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.collections import PolyCollection
from matplotlib.figure import Figure
from matplotlib.ticker import FuncFormatter, LogLocator, MaxNLocator, NullLocator

from sepa import summary
from sepa.analysis.metrics import PLOT_FIELDS as _PLOT_FIELDS
from sepa.states import STATE_CODES, STATE_NAMES

#: line points per series at most (a min/max pair per pixel column of a 1000-pixel-wide axis)
MAX_POINTS = 2000
TRACKING = STATE_CODES["tracking"]
JOINT_COLORS = ("tab:blue", "tab:orange")
CHANNEL_COLORS = ("tab:blue", "tab:orange", "tab:green")
RUN_COLORS = ("tab:blue", "tab:orange", "tab:green", "tab:red", "tab:purple", "tab:brown", "tab:pink", "tab:olive")
#: shade of each non-tracking span, by state name (:func:`sepa.summary.untracked_spans`)
SPAN_COLORS = {
    "faulted": "tab:red",
    "stopping": "tab:purple",
    summary.APPROACH: "tab:green",
    "idle": "0.55",
    "disarmed": "0.7",
    "starting": "0.8",
    "stopped": "0.6",
    "completed": "0.6",
}
#: events numbered on the time axes at most (the HTML report's table lists them all)
MAX_NUMBERED = 60
#: event lines drawn per axis at most
MAX_EVENT_LINES = 400
#: rows of the event table under a PNG at most
MAX_TABLE_ROWS = 40
#: zero-phase smoothing of the phase planes: a centred moving average this long, applied twice, s
PHASE_SMOOTHING_S = 0.05
#: how the phase planes' smoothing is described in titles and captions
PHASE_SMOOTHING_TEXT = (
    f"zero-phase smoothed: centred {PHASE_SMOOTHING_S * 1000:g} ms moving average applied twice "
    f"(−3 dB near {0.32 / PHASE_SMOOTHING_S:.0f} Hz)"
)


#: the cycle fields the figures read (defined with the metrics' fields, so that the reader can be
#: asked for both without importing matplotlib)
PLOT_FIELDS = _PLOT_FIELDS


class Columns:
    """The fields of a cycle array the figures read, each copied once into its own contiguous
    array: a log's record is ~400 bytes, so every read of one field from the record array streams
    the whole log through the cache, and the figures read each field several times. Indexed like
    the record array (``c["error_rad"][:, 0]``, ``len(c)``)."""

    #: records copied per block: a block (~3 MB) stays in the cache while all its fields are copied
    BLOCK = 8192

    def __init__(self, cycles: np.ndarray, fields: Sequence[str] = PLOT_FIELDS):
        names = cycles.dtype.names or ()
        fields = [f for f in fields if f in names]
        self._cols = {f: np.empty(cycles[f].shape, cycles[f].dtype) for f in fields}
        # block by block: the log streams through memory once instead of once per field (3-4× faster)
        for a in range(0, len(cycles), self.BLOCK):
            block = cycles[a : a + self.BLOCK]
            for f in fields:
                self._cols[f][a : a + self.BLOCK] = block[f]
        self._n = len(cycles)

    def __getitem__(self, field: str) -> np.ndarray:
        return self._cols[field]

    def __len__(self) -> int:
        return self._n


#: what the figure functions accept: a cycle record array or its :class:`Columns`
Cycles = Union[np.ndarray, Columns]


def columns(cycles: Cycles) -> Columns:
    """``cycles`` as :class:`Columns` (as it is when it is already, or when it is the reader's
    :class:`sepa.recorder.reader.CycleColumns` with every plotted field: no copy)."""
    from sepa.recorder.reader import CycleColumns

    if isinstance(cycles, Columns):
        return cycles
    if isinstance(cycles, CycleColumns) and all(f in cycles.fields for f in PLOT_FIELDS):
        return cast(Columns, cycles)  # indexed the same way (fields, len)
    return Columns(cycles)


def new_figure(width_in: float, height_in: float) -> Figure:
    fig = Figure(figsize=(width_in, height_in), layout="constrained")
    FigureCanvasAgg(fig)
    return fig


def png_bytes(fig: Figure, dpi: int = 100) -> bytes:
    """The figure as PNG bytes, drawn once by its Agg canvas (``savefig`` draws a constrained-layout
    figure twice: once to lay it out, once to render; the bytes are the same)."""
    import matplotlib
    from matplotlib.image import imsave

    canvas = fig.canvas if isinstance(fig.canvas, FigureCanvasAgg) else FigureCanvasAgg(fig)
    fig.set_dpi(dpi)
    buf = io.BytesIO()
    # long paths drawn in chunks: Agg strokes a dense self-crossing line (a phase plane) much faster so
    with matplotlib.rc_context({"agg.path.chunksize": 2000}):
        canvas.draw()
    imsave(
        buf,
        canvas.buffer_rgba(),
        format="png",
        origin="upper",
        dpi=dpi,
        metadata={"Software": f"Matplotlib version{matplotlib.__version__}, https://matplotlib.org/"},
        pil_kwargs={"compress_level": 1},  # line art: level 1 is ~15 % larger, faster
    )
    return buf.getvalue()


def envelope(
    t: np.ndarray, y: np.ndarray, max_points: int = MAX_POINTS, valid: np.ndarray | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """(t, y) reduced to at most ~max_points points: each bucket of consecutive samples gives its
    minimum and maximum, in the order they occur, so no spike disappears. ``valid``: only those
    samples count; a bucket with none is NaN (a gap in the line)."""
    t = np.asarray(t, float)
    y = np.array(y, dtype=float)  # one contiguous copy: reducing a strided record column is slow
    if valid is not None:
        y[~np.asarray(valid, bool)] = np.nan
    n = len(t)
    if n <= max_points:
        return t, y
    b = int(np.ceil(2 * n / max_points))
    m = -(-n // b)
    if m * b > n:  # the last bucket is short: pad with its own last value (changes neither extreme)
        y = np.concatenate([y, np.full(m * b - n, y[-1])])
    yb = y.reshape(m, b)
    if valid is None:
        i_lo, i_hi = yb.argmin(axis=1), yb.argmax(axis=1)
    else:
        i_lo = np.where(np.isnan(yb), np.inf, yb).argmin(axis=1)
        i_hi = np.where(np.isnan(yb), -np.inf, yb).argmax(axis=1)
    rows = np.arange(m)
    lo, hi = yb[rows, i_lo], yb[rows, i_hi]
    first_is_min = i_lo <= i_hi
    y2 = np.empty(2 * m)
    y2[0::2] = np.where(first_is_min, lo, hi)
    y2[1::2] = np.where(first_is_min, hi, lo)
    base = rows * b
    t2 = np.empty(2 * m)
    t2[0::2] = t[np.minimum(base + np.minimum(i_lo, i_hi), n - 1)]
    t2[1::2] = t[np.minimum(base + np.maximum(i_lo, i_hi), n - 1)]
    return t2, y2


def envelope_xy(x: np.ndarray, y: np.ndarray, max_points: int = 2 * MAX_POINTS) -> tuple[np.ndarray, np.ndarray]:
    """A curve (x, y) reduced to at most ~max_points points, for the phase planes: each bucket of
    consecutive samples keeps the samples of its minimum and maximum x and y, in their order
    (NaN separators are kept as gaps)."""
    x = np.asarray(x, float)
    y = np.asarray(y, float)
    n = len(x)
    if n <= max_points:
        return x, y
    b = int(np.ceil(4 * n / max_points))
    m = n // b
    xb, yb = x[: m * b].reshape(m, b), y[: m * b].reshape(m, b)
    xs = np.where(np.isnan(xb), np.inf, xb)
    ys = np.where(np.isnan(yb), np.inf, yb)
    picks = np.stack(
        [
            xs.argmin(axis=1),
            np.where(np.isnan(xb), -np.inf, xb).argmax(axis=1),
            ys.argmin(axis=1),
            np.where(np.isnan(yb), -np.inf, yb).argmax(axis=1),
        ],
        axis=1,
    )
    picks.sort(axis=1)
    idx = (picks + (np.arange(m) * b)[:, None]).ravel()
    gaps = np.nonzero(np.isnan(x) | np.isnan(y))[0]  # keep every break between separate runs
    idx = np.union1d(np.r_[idx, np.arange(m * b, n)], gaps)
    return x[idx], y[idx]


def _plot(ax, t, y, valid=None, **kw) -> None:
    tt, yy = envelope(np.asarray(t, float), y, valid=valid)
    ax.plot(tt, yy, **kw)


# --- events -------------------------------------------------------------------------------------


def _event_style(kind: str) -> dict:
    if kind == "trip":
        return dict(color="tab:red", lw=1.2, ls="-")
    if kind == "state":
        return dict(color="0.45", lw=0.8, ls="--")
    if kind == "controller":
        return dict(color="tab:blue", lw=1.0, ls="-.")
    return dict(color="tab:orange", lw=0.8, ls=":")


def event_rows(events: Sequence[dict], limit: int | None = None) -> list[tuple[int, float, str, str]]:
    """(number, t s, kind, short text) of the events — the numbers on the figures' markers."""
    rows = [(k + 1, float(e["t_s"]), str(e["kind"]), str(e.get("text", ""))) for k, e in enumerate(events)]
    return rows if limit is None else rows[:limit]


def marker_groups(events: Sequence[dict], min_gap: float, limit: int = MAX_NUMBERED) -> list[tuple[float, str, str]]:
    """The numbered labels of the first ``limit`` events: events closer than ``min_gap`` (s) to
    the first of a group share one label ("3–5"); (t s, label, kind of the group's most severe
    event — trip, then controller, then state)."""
    rank = {"trip": 0, "controller": 1, "state": 2}
    groups: list[list[tuple[int, float, str]]] = []
    for n, t, kind, _ in event_rows(events, limit):
        if groups and t - groups[-1][0][1] < min_gap:
            groups[-1].append((n, t, kind))
        else:
            groups.append([(n, t, kind)])
    out = []
    for g in groups:
        label = str(g[0][0]) if len(g) == 1 else f"{g[0][0]}–{g[-1][0]}"
        kind = min((k for _, _, k in g), key=lambda k: rank.get(k, 3))
        out.append((g[0][1], label, kind))
    return out


def mark_events(ax, events: Sequence[dict], numbers: bool = False) -> None:
    """A vertical line at each event's time (styles: module docstring); with ``numbers``, the
    events' numbers (:func:`event_rows`) in boxes at the top of the axis — events close together
    share a box ("3–5"), boxes that would overlap alternate between two rows."""
    by_kind: dict[str, list[float]] = {}
    for e in events[:MAX_EVENT_LINES]:
        key = e["kind"] if e["kind"] in ("trip", "state", "controller") else "other"
        by_kind.setdefault(key, []).append(float(e["t_s"]))
    for key, ts in by_kind.items():  # one collection per style: cheap to draw however many events
        st = _event_style(key)
        ax.vlines(
            ts,
            0,
            1,
            transform=ax.get_xaxis_transform(),
            colors=st["color"],
            lw=st["lw"],
            linestyles=st["ls"],
            zorder=0.5,
        )
    if not numbers or not len(events):
        return
    x0, x1 = ax.get_xlim()
    width = (x1 - x0) or 1.0
    last = [-np.inf, -np.inf]  # right end of the last box in each row, data units
    for t, label, kind in marker_groups(events, 0.012 * width):
        half = (0.006 + 0.0045 * len(label)) * width  # box half-width at 7 pt on a 10-inch axis
        row = 0 if t - half > last[0] else 1 if t - half > last[1] else int(np.argmin(last))
        last[row] = t + half
        color = _event_style(kind)["color"]
        ax.annotate(
            label,
            xy=(t, 0.98 - 0.12 * row),
            xycoords=("data", "axes fraction"),
            ha="center",
            va="top",
            fontsize=7,
            color=color,
            bbox=dict(boxstyle="round,pad=0.15", fc="white", ec=color, lw=0.6, alpha=0.9),
            annotation_clip=False,
            zorder=5,
        )


def events_table(ax, events: Sequence[dict], max_rows: int = MAX_TABLE_ROWS) -> None:
    """The legend of the numbered markers, drawn as a table in ``ax`` (its frame and ticks off):
    number, time, kind and short text, in one or two columns."""
    ax.set_axis_off()
    rows = event_rows(events, max_rows)
    if not rows:
        ax.text(0.0, 1.0, "no events in the window", va="top", fontsize=8, color="0.4", transform=ax.transAxes)
        return
    two = len(rows) > max_rows // 2
    width = 44 if two else 110  # characters of text per row: two columns fit side by side at 6 pt
    lines = [f"{n:>3}  {t:9.3f} s  {kind[:12]:<12} {text[:width]}" for n, t, kind, text in rows]
    if len(events) > len(rows):
        lines.append(f"     … {len(events) - len(rows)} more events (sepa analyze LOG lists them all)")
    cols = [lines[: (len(lines) + 1) // 2], lines[(len(lines) + 1) // 2 :]] if two else [lines]
    for k, col in enumerate(cols):
        ax.text(
            0.5 * k,
            1.0,
            "\n".join(col),
            va="top",
            ha="left",
            family="monospace",
            fontsize=6,
            transform=ax.transAxes,
        )


def table_height_in(events: Sequence[dict], max_rows: int = MAX_TABLE_ROWS) -> float:
    """The height the event table under a figure needs, in."""
    rows = min(len(events), max_rows) + (1 if len(events) > max_rows else 0)
    if rows > max_rows // 2:
        rows = (rows + 1) // 2
    return 0.3 + 0.115 * max(rows, 1)


# --- spans ----------------------------------------------------------------------------------------


def runs_of(flag: np.ndarray) -> list[tuple[int, int]]:
    """[start, end) index ranges where flag is True."""
    if not len(flag) or not flag.any():
        return []
    d = np.diff(np.r_[False, flag, False].astype(np.int8))
    return list(zip(np.nonzero(d == 1)[0].tolist(), np.nonzero(d == -1)[0].tolist()))


def _period(t: np.ndarray) -> float:
    return float(np.median(np.diff(t[:1000]))) if len(t) > 1 else 0.0


def merged_spans(spans: Sequence[dict], t_range: float, max_spans: int = 300) -> list[dict]:
    """The spans to shade: those of one state closer than 1/600 of the time range merged, then, if
    still more than ``max_spans``, neighbours of any state merged (shown as "several states")."""
    tol = t_range / 600.0
    out: list[dict] = []
    for s in sorted(spans, key=lambda s: s["from_s"]):
        if out and out[-1]["state"] == s["state"] and s["from_s"] - out[-1]["to_s"] <= tol:
            out[-1] = {**out[-1], "to_s": s["to_s"], "cycles": out[-1]["cycles"] + s["cycles"]}
        else:
            out.append(dict(s))
    while len(out) > max_spans:
        tol *= 2
        merged: list[dict] = []
        for s in out:
            if merged and s["from_s"] - merged[-1]["to_s"] <= tol:
                prev = merged[-1]
                state = prev["state"] if prev["state"] == s["state"] else "several states"
                merged[-1] = {
                    "state": state,
                    "from_s": prev["from_s"],
                    "to_s": s["to_s"],
                    "cycles": prev["cycles"] + s["cycles"],
                }
            else:
                merged.append(s)
        out = merged
    return out


def shade_spans(ax, spans: Sequence[dict], period_s: float, t_range: float, label: bool = True) -> list:
    """Shade the non-tracking spans (each from its first cycle to one period after its last),
    coloured by state; returns the patches (gid ``untracked:STATE``; one legend entry per state
    when ``label``)."""
    seen: set[str] = set()
    patches = []
    for s in merged_spans(spans, t_range):
        name = s["state"]
        lab = f"not tracked: {name}" if label and name not in seen else None
        seen.add(name)
        patch = ax.axvspan(
            s["from_s"],
            s["to_s"] + period_s,
            color=SPAN_COLORS.get(name, "0.5"),
            alpha=0.18,
            lw=0,
            label=lab,
            zorder=0.2,
        )
        patch.set_gid(f"untracked:{name}")  # tells the shaded spans from other patches
        patches.append(patch)
    return patches


def shade_saturation(ax, cycles: Cycles, n_outputs: int, buckets: int = MAX_POINTS // 2) -> None:
    """Shade where each output channel was clamped: one filled collection per channel over
    ``buckets`` time buckets, a bucket shaded when any of its cycles saturated (none is lost)."""
    t = cycles["t_s"]
    if not len(t):
        return
    mask = np.asarray(cycles["saturation_mask"])
    edges = np.linspace(0, len(t), min(buckets, len(t)) + 1).astype(int)
    x = np.r_[t[edges[:-1]], t[-1]]
    for i in range(n_outputs):
        flag = ((mask >> np.uint64(i)) & np.uint64(1)).astype(bool)
        if not flag.any():
            continue
        hit = np.maximum.reduceat(flag, edges[:-1])
        verts = [[(x[a], 0.0), (x[a], 1.0), (x[b], 1.0), (x[b], 0.0)] for a, b in runs_of(hit)]
        ax.add_collection(
            PolyCollection(
                verts, transform=ax.get_xaxis_transform(), facecolors=CHANNEL_COLORS[i], alpha=0.15, linewidths=0
            ),
            autolim=False,
        )


def _spans_of(cycles: Cycles, spans: Sequence[dict] | None) -> list[dict]:
    """The given spans, or (none given) the cycles not in the tracking state."""
    return list(spans) if spans is not None else summary.untracked_spans(cast(np.ndarray, cycles))


def _legend(ax, **kw) -> None:
    """A legend only when something is labelled (an empty window has nothing to label)."""
    if ax.get_legend_handles_labels()[0]:
        ax.legend(**kw)


def twin_legend(ax, twin, **kw) -> None:
    """One legend for an axis and its second (twinx) axis, with the first axis drawn on top of
    the second's (its background made transparent) so the second never hides it."""
    ax.set_zorder(twin.get_zorder() + 1)
    ax.patch.set_visible(False)
    h1, l1 = ax.get_legend_handles_labels()
    h2, l2 = twin.get_legend_handles_labels()
    if h1 or h2:
        ax.legend(h1 + h2, l1 + l2, **kw)


def _no_data(ax, what: str = "no cycles in the window") -> None:
    ax.text(0.5, 0.5, what, transform=ax.transAxes, ha="center", va="center", color="0.5")


def _state_strip(ax, cycles: Cycles, final_state: str | None, events: Sequence[dict] = (), **kw) -> None:
    """The state per cycle as a step line, ending in a visible step for the end state the run
    reached (``completed``, ``stopped`` … are entered at the last recorded cycle or after it; the
    last sample of a plain step line has no width)."""
    codes = sorted(STATE_NAMES)
    ax.set_yticks(codes, [STATE_NAMES[c] for c in codes], fontsize=6)
    ax.set_ylim(-0.5, max(codes) + 0.5)
    t = cycles["t_s"]
    st = cycles["state"].astype(float)
    tt, yy = envelope(t, st)
    code = STATE_CODES.get(final_state or "")
    if not len(t):
        return
    if code is None:
        code = int(cycles["state"][-1])
    # the end state is entered at (or after) the last cycle: give it a visible step of its own
    t_end = max([float(t[-1]) + _period(t)] + [float(e["t_s"]) for e in events if e.get("kind") == "state"])
    tail = max(_period(t), 0.01 * (t_end - float(t[0])))
    tt = np.r_[tt, t_end, t_end + tail]
    yy = np.r_[yy, code, code]
    ax.plot(tt, yy, drawstyle="steps-post", **kw)


# --- single-run figures ---------------------------------------------------------------------------


def _tracked(cycles: Cycles, spans: Sequence[dict]) -> np.ndarray:
    return ~summary.span_mask(cycles["t_s"], spans)


def _t_range(t: np.ndarray) -> float:
    return float(t[-1] - t[0]) if len(t) > 1 else 1.0


def figure_tracking(
    cycles: Cycles, events: Sequence[dict], steps: Sequence[dict] = (), spans: Sequence[dict] | None = None
) -> Figure:
    """Joint angles (potentiometer) against the reference, one panel per joint; the spans not
    tracked shaded."""
    fig = new_figure(10, 5.5)
    axes = fig.subplots(2, 1, sharex=True)
    t = cycles["t_s"]
    spans = _spans_of(cycles, spans)
    for j, ax in enumerate(axes):
        if len(t):
            _plot(ax, t, cycles["q_ref_rad"][:, j], color="k", lw=1.0, ls="--", label="reference θd")
            _plot(ax, t, cycles["q_raw_rad"][:, j], color=JOINT_COLORS[j], lw=1.0, label="measured θ (pot)")
            shade_spans(ax, spans, _period(t), _t_range(t), label=j == 0)
        else:
            _no_data(ax)
        for s in steps:
            ax.axvline(s.get("loop_t_s", s["t_s"]), color="tab:green", lw=0.6, alpha=0.6)
        mark_events(ax, events, numbers=j == 0)
        ax.set_ylabel(f"θ{j + 1}, rad")
        ax.grid(alpha=0.3)
        _legend(ax, loc="upper left", bbox_to_anchor=(1.01, 1.0), fontsize=7)  # outside: never over the data
    axes[0].set_title("Joint angles against the reference (numbered: events; shaded: not tracked)")
    axes[-1].set_xlabel("t, s")
    return fig


def figure_errors(
    cycles: Cycles, events: Sequence[dict], joints: Sequence[dict] = (), spans: Sequence[dict] | None = None
) -> Figure:
    """Tracking errors e = θd − θ per joint with their RMS band, over the cycles the metrics use;
    the other spans shaded with their state, not drawn as error."""
    fig = new_figure(10, 5)
    axes = fig.subplots(2, 1, sharex=True)
    t = cycles["t_s"]
    spans = _spans_of(cycles, spans)
    tracked = _tracked(cycles, spans) if len(t) else np.zeros(0, bool)
    for j, ax in enumerate(axes):
        if tracked.any():
            _plot(ax, t, cycles["error_rad"][:, j], valid=tracked, color=JOINT_COLORS[j], lw=0.9, label=f"e{j + 1}")
            if j < len(joints):
                r = joints[j]["rms_error_rad"]
                ax.axhspan(-r, r, color=JOINT_COLORS[j], alpha=0.1, label=f"±RMS {r:.3g} rad")
        else:
            _no_data(ax, "no tracked cycles in the window" if len(t) else "no cycles in the window")
        if len(t):
            ax.set_xlim(float(t[0]), float(t[-1]) + _period(t))
            shade_spans(ax, spans, _period(t), _t_range(t), label=j == 0)
        mark_events(ax, events, numbers=j == 0)
        ax.axhline(0.0, color="k", lw=0.5)
        ax.set_ylabel(f"e{j + 1}, rad")
        ax.grid(alpha=0.3)
        _legend(ax, loc="upper left", bbox_to_anchor=(1.01, 1.0), fontsize=7)  # outside: never over the data
    axes[0].set_title("Tracking errors (reference − measured angle) over the tracked cycles")
    axes[-1].set_xlabel("t, s")
    return fig


def figure_commands(cycles: Cycles, events: Sequence[dict], n_outputs: int, limits_v: Sequence[float] = ()) -> Figure:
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
        mark_events(ax, events, numbers=ax is ax1)
        ax.grid(alpha=0.3)
        _legend(ax, loc="upper right", fontsize=8)
    ax1.set_ylabel("controller τ, N·m")
    ax2.set_ylabel("command, V")
    ax1.set_title("Control effort: controller torques and amplifier commands (shaded: saturated)")
    ax2.set_xlabel("t, s")
    return fig


def centred_mean(x: np.ndarray, half: int) -> np.ndarray:
    """The mean of x over a centred window of 2·half + 1 samples (narrower at the ends): a
    zero-phase smoother, O(n) with one cumulative sum."""
    n = len(x)
    if half < 1 or n < 3:
        return np.asarray(x, float)
    cs = np.empty(n + 1)
    cs[0] = 0.0
    np.cumsum(x, dtype=float, out=cs[1:])
    out = np.empty(n)
    w = 2 * half + 1
    if n >= w:  # the full windows [i - half, i + half], as slices (no index arrays)
        np.subtract(cs[w:], cs[: n + 1 - w], out=out[half : n - half])
        out[half : n - half] /= float(w)
        ends = np.r_[0:half, n - half : n]
    else:
        ends = np.arange(n)
    lo = np.maximum(ends - half, 0)
    hi = np.minimum(ends + half + 1, n)
    out[ends] = (cs[hi] - cs[lo]) / (hi - lo)
    return out


def smooth_zero_phase(
    t: np.ndarray, x: np.ndarray, rate_hz: float, window_s: float = PHASE_SMOOTHING_S
) -> tuple[np.ndarray, np.ndarray]:
    """x(t) (one run of consecutive cycles) smoothed without phase lag: averaged over blocks of
    cycles down to about 10 samples per ``window_s`` first, then a centred moving average over
    ``window_s`` applied twice (a triangular window of 2 × window_s; −3 dB near 0.32/window_s Hz).
    Returns (t, x) at the reduced rate."""
    t = np.asarray(t, float)
    x = np.array(x, dtype=float)  # contiguous: reducing a strided record column is slow
    k = max(1, int(rate_hz * window_s / 10.0))
    m = len(x) // k
    if m < 2:
        return t, x
    cs = np.cumsum(x[: m * k])[k - 1 :: k]  # block sums from one cumulative sum (a reshape-mean is slower)
    xb = np.diff(cs, prepend=0.0) / k
    tb = 0.5 * (t[0 : m * k : k] + t[k - 1 : m * k : k])
    half = int(round(rate_hz / k * window_s / 2.0))
    return tb, centred_mean(centred_mean(xb, half), half)


def phase_curve(
    cycles: Cycles, j: int, tracked: np.ndarray, rate_hz: float, window_s: float = PHASE_SMOOTHING_S
) -> tuple[np.ndarray, np.ndarray]:
    """Joint j's (e, ė) over the tracked cycles, each run of consecutive tracked cycles smoothed
    on its own (:func:`smooth_zero_phase`) and the runs joined by NaN gaps."""
    xs: list[np.ndarray] = []
    ys: list[np.ndarray] = []
    t = cycles["t_s"]
    for a, b in runs_of(tracked):
        _, e = smooth_zero_phase(t[a:b], cycles["error_rad"][a:b, j], rate_hz, window_s)
        _, ed = smooth_zero_phase(t[a:b], cycles["error_rate_rad_s"][a:b, j], rate_hz, window_s)
        xs += [e, np.array([np.nan])]
        ys += [ed, np.array([np.nan])]
    if not xs:
        return np.zeros(0), np.zeros(0)
    return np.concatenate(xs[:-1]), np.concatenate(ys[:-1])


def _readable_ticks(ax) -> None:
    """At most 5 ticks per axis, in scientific notation beyond 1e-2 … 1e3 (no overlapping labels)."""
    ax.xaxis.set_major_locator(MaxNLocator(nbins=5))
    ax.yaxis.set_major_locator(MaxNLocator(nbins=6))
    ax.ticklabel_format(style="sci", scilimits=(-2, 3))


def figure_phase_planes(cycles: Cycles, spans: Sequence[dict] | None = None, rate_hz: float | None = None) -> Figure:
    """Error against error rate per joint over the tracked cycles (start ○, end ×), from the
    loop's filtered speeds, zero-phase smoothed (:func:`phase_curve`)."""
    fig = new_figure(10, 4.5)
    axes = fig.subplots(1, 2)
    t = cycles["t_s"]
    rate = rate_hz or (1.0 / _period(t) if _period(t) > 0 else 1000.0)
    tracked = _tracked(cycles, _spans_of(cycles, spans)) if len(t) else np.zeros(0, bool)
    for j, ax in enumerate(axes):
        e, ed = phase_curve(cycles, j, tracked, rate)
        if len(e):
            ee, eed = envelope_xy(e, ed)
            ax.plot(ee, eed, color=JOINT_COLORS[j], lw=0.7)
            ax.plot(e[0], ed[0], "o", color="k", mfc="none", label="start")
            ax.plot(e[-1], ed[-1], "x", color="k", label="end")
            _legend(ax, fontsize=8)
        else:
            _no_data(ax, "no tracked cycles")
        ax.axhline(0.0, color="k", lw=0.5)
        ax.axvline(0.0, color="k", lw=0.5)
        _readable_ticks(ax)
        ax.set_xlabel(f"e{j + 1}, rad")
        ax.set_ylabel(f"ė{j + 1}, rad/s")
        ax.set_title(f"Phase plane, joint {j + 1}")
        ax.grid(alpha=0.3)
    fig.suptitle(f"Tracked cycles; ė from the loop's filtered speeds; both {PHASE_SMOOTHING_TEXT}", fontsize=9)
    return fig


def hist_counts(x: np.ndarray, bins: int = 80) -> tuple[np.ndarray, np.ndarray]:
    """(counts, edges) of x over its whole range (every sample counted, no tail cut off)."""
    x = np.asarray(x, float)
    lo, hi = float(np.min(x)), float(np.max(x))
    if hi <= lo:
        lo, hi = lo - 0.5, hi + 0.5
    return np.histogram(x, bins=bins, range=(lo, hi))


def _log_counts(ax) -> None:
    """A log count axis with a few plain tick labels (the default log ticks cost more than the plot)."""
    ax.set_yscale("log")
    ax.set_ylim(0.7, None)
    ax.yaxis.set_major_locator(LogLocator(numticks=6))
    ax.yaxis.set_minor_locator(NullLocator())
    ax.yaxis.set_major_formatter(FuncFormatter(lambda v, _: f"{v:.0f}" if v < 1e4 else f"{v:.0e}"))


def _hist_panel(
    ax, x_us: np.ndarray, title: str, nominal_us: float | None = None, color: str = "tab:blue", label: str | None = None
) -> None:
    if len(x_us) == 0:
        _no_data(ax)
        ax.set_title(title)
        return
    counts, edges = hist_counts(x_us)
    ax.stairs(counts, edges, fill=True, color=color, alpha=0.75, label=label)
    _log_counts(ax)
    if nominal_us:
        ax.axvline(nominal_us, color="k", lw=0.8, ls="--")
    ax.set_title(title, fontsize=10)
    ax.xaxis.set_major_locator(MaxNLocator(nbins=5))
    ax.ticklabel_format(axis="x", useOffset=False, style="plain")
    ax.set_xlabel("µs")
    ax.grid(alpha=0.3)


def figure_timing(cycles: Cycles, rate_hz: float, loop: dict | int) -> Figure:
    """Histograms of the loop period, the latency and the compute time (log counts). ``loop``:
    the summary's loop dict (its late cycles and deadlines missed go in the title)."""
    fig = new_figure(11, 3.8)
    axes = fig.subplots(1, 3)
    period = cycles["period_s"][1:] * 1e6 if len(cycles) > 1 else np.zeros(0)
    _hist_panel(axes[0], period, "period", 1e6 / rate_hz)
    _hist_panel(axes[1], cycles["latency_s"] * 1e6, "latency (start − deadline)")
    _hist_panel(axes[2], cycles["compute_s"] * 1e6, "compute (start → output written)", 1e6 / rate_hz, "tab:green")
    axes[0].set_ylabel("cycles")
    counts = summary.late_text(loop) if isinstance(loop, dict) else f"late cycles {loop}"
    fig.suptitle(f"Loop timing at {rate_hz:g} Hz: {counts} (dashed: nominal period)", fontsize=10)
    return fig


def figure_events(cycles: Cycles, events: Sequence[dict], final_state: str | None = None) -> Figure:
    """The daemon state (to the end state the run reached) and the guard mask over time, with
    every event a numbered marker."""
    fig = new_figure(10, 3.6)
    ax1, ax2 = fig.subplots(2, 1, sharex=True, height_ratios=(2, 1))
    t = cycles["t_s"]
    if len(t):
        _state_strip(ax1, cycles, final_state, events, color="k", lw=1.2)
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
        ax1.set_yticks(codes, [STATE_NAMES[c] for c in codes], fontsize=6)
    ax2.set_yticks([0, 0.5, 1], ["ok", "saturated", "tripped"], fontsize=7)
    ax2.set_ylim(-0.2, 1.2)
    for ax in (ax1, ax2):
        mark_events(ax, events, numbers=ax is ax1)
        ax.grid(alpha=0.3)
    ax1.set_title("State, guards and events (numbered as in the event table)")
    ax2.set_xlabel("t, s")
    return fig


def figure_main(
    cycles: Cycles,
    events: Sequence[dict],
    n_outputs: int,
    title: str = "",
    spans: Sequence[dict] | None = None,
    final_state: str | None = None,
    joints: Sequence[dict] = (),
) -> Figure:
    """The one-page overview (``--plot``): angles against the reference, errors over the tracked
    cycles (the rest shaded by state), motor commands, state; the event table under it."""
    table_h = table_height_in(events)
    fig = new_figure(11, 9 + table_h)
    grid = fig.add_gridspec(5, 1, height_ratios=(3, 2, 2, 1, table_h * 9 / 8))
    axes = [fig.add_subplot(grid[0])]
    axes += [fig.add_subplot(grid[k], sharex=axes[0]) for k in range(1, 4)]
    t = cycles["t_s"]
    spans = _spans_of(cycles, spans)
    if len(t):
        tracked = _tracked(cycles, spans)
        for j in range(2):
            _plot(axes[0], t, cycles["q_ref_rad"][:, j], color="k", lw=0.9, ls="--", label="θd" if j == 0 else None)
            _plot(axes[0], t, cycles["q_raw_rad"][:, j], color=JOINT_COLORS[j], lw=1.0, label=f"θ{j + 1}")
            if tracked.any():
                lab = f"e{j + 1}" + (f" (RMS {joints[j]['rms_error_rad']:.3g} rad)" if j < len(joints) else "")
                _plot(axes[1], t, cycles["error_rad"][:, j], valid=tracked, color=JOINT_COLORS[j], lw=0.8, label=lab)
        for i in range(n_outputs):
            _plot(axes[2], t, cycles["command_v"][:, i], color=CHANNEL_COLORS[i], lw=0.8, label=f"motor {'ABC'[i]}")
        shade_saturation(axes[2], cycles, n_outputs)
        for ax in axes[:2]:
            shade_spans(ax, spans, _period(t), _t_range(t), label=ax is axes[1])
        _state_strip(axes[3], cycles, final_state, events, color="k", lw=1.0)
    else:
        _no_data(axes[0])
    for ax, lab in zip(axes, ("angle, rad", "error, rad", "command, V", "state")):
        mark_events(ax, events, numbers=ax is axes[0])
        ax.set_ylabel(lab)
        ax.grid(alpha=0.3)
    for ax in axes[:3]:
        _legend(ax, loc="upper left", bbox_to_anchor=(1.01, 1.0), fontsize=7)  # outside: never over the data
        ax.tick_params(labelbottom=False)
    axes[3].set_xlabel("t, s")
    axes[0].set_title(title or "Run overview")
    events_table(fig.add_subplot(grid[4]), events)
    return fig


# --- several runs -----------------------------------------------------------------------------------


def figure_compare_tracking(
    runs: Sequence[tuple[str, np.ndarray]], spans: Sequence[Sequence[dict] | None] = ()
) -> Figure:
    """Overlaid angles (with the first run's reference) and errors of several runs, per joint; each
    run's errors over its tracked cycles only (``spans``: each run's untracked spans; by state
    when not given)."""
    fig = new_figure(11, 8)
    axes = fig.subplots(4, 1, sharex=True)
    for k, (label, c) in enumerate(runs):
        color = RUN_COLORS[k % len(RUN_COLORS)]
        t = c["t_s"]
        if not len(t):
            continue
        tracked = _tracked(c, _spans_of(c, spans[k] if k < len(spans) else None))
        for j in range(2):
            if k == 0:
                _plot(axes[j], t, c["q_ref_rad"][:, j], color="k", lw=0.9, ls="--", label="θd (first run)")
            _plot(axes[j], t, c["q_raw_rad"][:, j], color=color, lw=0.9, label=label)
            _plot(axes[2 + j], t, c["error_rad"][:, j], valid=tracked, color=color, lw=0.8, label=label)
    for j in range(2):
        axes[j].set_ylabel(f"θ{j + 1}, rad")
        axes[2 + j].set_ylabel(f"e{j + 1}, rad")
    for ax in axes:
        ax.grid(alpha=0.3)
        _legend(ax, loc="upper right", fontsize=7)
    axes[0].set_title("Runs compared: angles, and tracking errors over each run's tracked cycles")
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
    """Phase planes of several runs over their tracking cycles, smoothed as :func:`figure_phase_planes`."""
    fig = new_figure(10, 4.5)
    axes = fig.subplots(1, 2)
    for k, (label, c) in enumerate(runs):
        if not len(c):
            continue
        tracked = _tracked(c, summary.untracked_spans(c))
        p = _period(c["t_s"])
        for j, ax in enumerate(axes):
            e, ed = phase_curve(c, j, tracked, 1.0 / p if p > 0 else 1000.0)
            if len(e):
                ee, eed = envelope_xy(e, ed)
                ax.plot(ee, eed, color=RUN_COLORS[k % len(RUN_COLORS)], lw=0.6, alpha=0.7, label=label)
    for j, ax in enumerate(axes):
        _readable_ticks(ax)
        ax.set_xlabel(f"e{j + 1}, rad")
        ax.set_ylabel(f"ė{j + 1}, rad/s")
        ax.set_title(f"Phase planes compared, joint {j + 1}")
        ax.grid(alpha=0.3)
        _legend(ax, fontsize=7)
    fig.suptitle(f"Tracked cycles, {PHASE_SMOOTHING_TEXT}", fontsize=9)
    return fig


def figure_compare_timing(runs: Sequence[tuple[str, np.ndarray]]) -> Figure:
    fig = new_figure(11, 3.8)
    axes = fig.subplots(1, 2)
    for k, (label, c) in enumerate(runs):
        color = RUN_COLORS[k % len(RUN_COLORS)]
        if len(c) > 1:
            axes[0].stairs(*hist_counts(c["period_s"][1:] * 1e6), color=color, label=label)
        if len(c):
            axes[1].stairs(*hist_counts(c["compute_s"] * 1e6), color=color, label=label)
    for ax, title in zip(axes, ("period", "compute")):
        if ax.has_data():
            _log_counts(ax)
        ax.set_title(title)
        ax.set_xlabel("µs")
        ax.grid(alpha=0.3)
        _legend(ax, fontsize=7)
    axes[0].set_ylabel("cycles")
    return fig
