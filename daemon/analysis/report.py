"""Self-contained HTML reports: one file, every figure embedded as a base64 PNG, no external links.

:func:`run_report` (``sepa analyze --report``) shows a run's metrics and the figures a control
engineer looks at first (:data:`RUN_FIGURES`); :func:`compare_report` (``sepa compare --report``)
puts several runs side by side.
"""

from __future__ import annotations

import base64
import html
import json
from pathlib import Path
from typing import Callable, Sequence

import numpy as np

from sepa.summary import late_text, segments_text, spans_text

from . import plots

#: (id, caption) of the figures of a run report, in order
RUN_FIGURES = (
    (
        "tracking",
        "Joint angles (potentiometer) against the reference; steps green; shaded: not tracked (by state); "
        "numbers: the events of the table below the figures",
    ),
    (
        "errors",
        "Tracking errors e = θd − θ with their RMS band, over the cycles the tables use; the spans not tracked "
        "(faulted, stopping, idle, approach …) shaded with their state instead of drawn as error",
    ),
    ("commands", "Controller torques and amplifier commands; saturated spans shaded, dashed: amplifier limits"),
    (
        "phase-planes",
        "Phase planes: error against error rate over the tracked cycles; the error rate from the loop's "
        f"filtered speeds, both {plots.PHASE_SMOOTHING_TEXT}, each run of tracked cycles on its own",
    ),
    ("timing", "Loop timing: period, latency and compute-time histograms (every cycle counted)"),
    ("events", "Daemon state to the run's end state, guard trips and saturation; every event a numbered marker"),
)

_CSS = """
body { font-family: system-ui, sans-serif; margin: 2em auto; max-width: 1150px; color: #222; }
h1 { font-size: 1.5em; } h2 { font-size: 1.15em; margin-top: 1.6em; border-bottom: 1px solid #ccc; }
table { border-collapse: collapse; margin: 0.5em 0; font-size: 0.9em; }
td, th { border: 1px solid #ccc; padding: 0.2em 0.6em; text-align: right; }
th { background: #f3f3f3; } td.l, th.l { text-align: left; }
.warn { background: #fff3cd; border: 1px solid #e0c36a; padding: 0.5em 1em; }
figure { margin: 1em 0; } figure img { max-width: 100%; border: 1px solid #eee; }
figcaption { font-size: 0.85em; color: #555; }
code { font-size: 0.9em; }
"""


def _esc(x) -> str:
    return html.escape(str(x))


def _fmt(x, digits: int = 4) -> str:
    if x is None:
        return "—"
    if isinstance(x, bool):
        return "yes" if x else "no"
    if isinstance(x, float):
        return f"{x:.{digits}g}"
    if isinstance(x, (list, tuple)):
        return " / ".join(_fmt(v, digits) for v in x)
    return _esc(x)


def table(header: Sequence[str], rows: Sequence[Sequence], left_cols: int = 1) -> str:
    out = ["<table><tr>"]
    out += [f'<th class="{"l" if i < left_cols else ""}">{_esc(h)}</th>' for i, h in enumerate(header)]
    out.append("</tr>")
    for r in rows:
        out.append(
            "<tr>"
            + "".join(f'<td class="{"l" if i < left_cols else ""}">{_fmt(v)}</td>' for i, v in enumerate(r))
            + "</tr>"
        )
    out.append("</table>")
    return "".join(out)


def figure_html(fig_id: str, caption: str, fig) -> str:
    return png_html(fig_id, caption, plots.png_bytes(fig))


def png_html(fig_id: str, caption: str, png: bytes) -> str:
    data = base64.b64encode(png).decode("ascii")
    return (
        f'<figure id="fig-{_esc(fig_id)}"><img alt="{_esc(fig_id)}" src="data:image/png;base64,{data}">'
        f"<figcaption>{_esc(caption)}</figcaption></figure>"
    )


def page(title: str, body: Sequence[str]) -> str:
    return (
        "<!DOCTYPE html><html><head><meta charset=\"utf-8\"><title>"
        + _esc(title)
        + "</title><style>"
        + _CSS
        + "</style></head><body>"
        + "\n".join(body)
        + "</body></html>\n"
    )


def warnings_html(warnings: Sequence[str]) -> str:
    if not warnings:
        return ""
    return '<div class="warn"><b>Warnings</b><ul>' + "".join(f"<li>{_esc(w)}</li>" for w in warnings) + "</ul></div>"


def end_state(result: dict) -> str | None:
    """The state the run ended in, when the analysed window reaches the log's end (the state strip
    ends in it); None for a window that ends earlier (its strip ends in its last cycle's state)."""
    w = result.get("window") or {}
    to_s, last = w.get("to_s"), w.get("t_last_s")
    if to_s is None or last is None:
        return result.get("state")
    return result.get("state") if to_s > last + 1.5 / result["rate_hz"] else None


def run_figures_one(fig_id: str, cycles: plots.Cycles, result: dict, limits_v: Sequence[float] = ()):
    """One figure of :data:`RUN_FIGURES` for the analysed window."""
    cycles = plots.columns(cycles)
    # each figure reads only its own keys of the result (the phase planes', _EARLY_KEYS, are
    # known before the metrics are computed: see FigureRenderer)
    makers: dict[str, Callable[[], object]] = {
        "tracking": lambda: plots.figure_tracking(cycles, result["events"], result["steps"], result.get("untracked")),
        "errors": lambda: plots.figure_errors(cycles, result["events"], result["joints"], result.get("untracked")),
        "commands": lambda: plots.figure_commands(cycles, result["events"], len(result["outputs"]), limits_v),
        "phase-planes": lambda: plots.figure_phase_planes(cycles, result.get("untracked"), result["rate_hz"]),
        "timing": lambda: plots.figure_timing(cycles, result["rate_hz"], result["loop"]),
        "events": lambda: plots.figure_events(cycles, result["events"], end_state(result)),
    }
    return makers[fig_id]()


#: the figures' rough rendering costs on an hour's log, heaviest first (the order they are handed to
#: the worker processes: the heaviest starts first)
_FIGURE_COST = ("phase-planes", "commands", "tracking", "errors", "timing", "events")
#: what the forked renderers read (set before the fork, inherited copy-on-write: nothing pickled)
_SHARED: tuple | None = None


def _render(fig_id: str, cols, result: dict, limits_v: Sequence[float]) -> bytes:
    fig = run_figures_one(fig_id, cols, result, limits_v)
    data = plots.png_bytes(fig)
    fig.clear()  # its arrays are freed before the next figure is drawn
    return data


def _render_shared(fig_id: str) -> bytes:
    assert _SHARED is not None
    return _render(fig_id, *_SHARED)


def _render_workers(n_figures: int) -> int:
    """Processes the figures are rendered in: one per CPU this process may use, forked (so the
    columns are shared, not copied or re-read, and nothing is imported again); 1 (in this process)
    where fork is not available, there is one CPU, or the process runs other threads (a fork
    copies only this one: a lock another thread holds would stay held in the child)."""
    import multiprocessing
    import os
    import threading

    if "fork" not in multiprocessing.get_all_start_methods() or threading.active_count() > 1:
        return 1
    try:
        cpus = len(os.sched_getaffinity(0))
    except (AttributeError, OSError):
        cpus = os.cpu_count() or 1
    return max(1, min(cpus, n_figures))


def render_run_figures(cycles: plots.Cycles, result: dict, limits_v: Sequence[float] = ()) -> dict[str, bytes]:
    """The PNG bytes of every figure of :data:`RUN_FIGURES`, by id: rendered in parallel by forked
    worker processes (Agg holds the GIL, so threads would not help), each figure the same bytes as
    when rendered here; in this process when there is one CPU or a worker fails."""
    global _SHARED
    cols = plots.columns(cycles)  # each field copied once for all the figures (none for the reader's)
    ids = [fid for fid, _ in RUN_FIGURES]
    workers = _render_workers(len(ids))
    if workers > 1:
        import multiprocessing
        from concurrent.futures import ProcessPoolExecutor
        from concurrent.futures.process import BrokenProcessPool

        order = sorted(ids, key=lambda f: _FIGURE_COST.index(f) if f in _FIGURE_COST else len(_FIGURE_COST))
        _SHARED = (cols, result, tuple(limits_v))
        try:
            with ProcessPoolExecutor(workers, mp_context=multiprocessing.get_context("fork")) as pool:
                futures = {fid: pool.submit(_render_shared, fid) for fid in order}
                return {fid: futures[fid].result() for fid in ids}
        except (BrokenProcessPool, OSError):  # a worker killed or not forked: rendered here instead
            pass
        finally:
            _SHARED = None
    return {fid: _render(fid, cols, result, limits_v) for fid in ids}


#: figures that need of the metrics only :data:`_EARLY_KEYS`, computed from the cycles and the
#: events: rendered while the metrics are computed (FigureRenderer), the heaviest of them first
_EARLY = ("phase-planes",)
_EARLY_KEYS = ("untracked", "rate_hz")


def _render_early(fig_id: str) -> bytes:
    """A figure of :data:`_EARLY` in a forked worker: its keys of the result computed here, as
    metrics.analyze computes them (run_summary.untracked_spans of the window's cycles and events)."""
    from sepa import summary as run_summary

    assert _SHARED is not None
    cols, partial, limits_v = _SHARED
    result = dict(partial, untracked=run_summary.untracked_spans(cols, partial["events"]))
    return _render(fig_id, cols, result, limits_v)


def _render_with(fig_id: str, result: dict) -> bytes:
    assert _SHARED is not None
    return _render(fig_id, _SHARED[0], result, _SHARED[2])


class FigureRenderer:
    """The report's figures rendered by forked workers, the :data:`_EARLY` ones started at once —
    before the metrics are computed, so they render while the metrics run — the rest handed the
    metrics when :meth:`finish` gets them. Each figure the same bytes as from
    :func:`render_run_figures`. Create it while this is the process's only thread (the workers are
    forked then); without workers everything is rendered in :meth:`finish`, here.

    ``cycles``: the analysed window's; ``events``: the log's; ``rate_hz``: the result's rate."""

    def __init__(self, cycles: plots.Cycles, events: list[dict], rate_hz: float, limits_v: Sequence[float] = ()):
        global _SHARED
        self.cols = plots.columns(cycles)
        self.limits_v = tuple(limits_v)
        self.pool = None
        self.futures: dict = {}
        workers = _render_workers(len(RUN_FIGURES))
        if workers < 2:
            return
        import multiprocessing
        from concurrent.futures import ProcessPoolExecutor

        _SHARED = (self.cols, {"events": events, "rate_hz": float(rate_hz)}, self.limits_v)
        try:
            self.pool = ProcessPoolExecutor(workers, mp_context=multiprocessing.get_context("fork"))
            for fid in _EARLY:  # the first submit forks every worker (they inherit _SHARED)
                self.futures[fid] = self.pool.submit(_render_early, fid)
        except OSError:
            self.close()
        finally:
            _SHARED = None

    def finish(self, result: dict) -> dict[str, bytes]:
        """The PNG bytes of every figure of :data:`RUN_FIGURES`, by id, for ``result``."""
        from concurrent.futures.process import BrokenProcessPool

        ids = [fid for fid, _ in RUN_FIGURES]
        if self.pool is not None:
            try:
                order = sorted(ids, key=lambda f: _FIGURE_COST.index(f) if f in _FIGURE_COST else len(_FIGURE_COST))
                for fid in order:
                    if fid not in self.futures:
                        self.futures[fid] = self.pool.submit(_render_with, fid, result)
                return {fid: self.futures[fid].result() for fid in ids}
            except (BrokenProcessPool, OSError):  # a worker killed: rendered here instead
                pass
            finally:
                self.close()
        return {fid: _render(fid, self.cols, result, self.limits_v) for fid in ids}

    def close(self) -> None:
        if self.pool is not None:
            self.pool.shutdown(wait=True, cancel_futures=True)
            self.pool = None


def run_figures(cycles: np.ndarray, result: dict, limits_v: Sequence[float] = ()) -> dict[str, object]:
    """The figures of :data:`RUN_FIGURES` for the analysed window, by id."""
    cols = plots.columns(cycles)
    return {fid: run_figures_one(fid, cols, result, limits_v) for fid, _ in RUN_FIGURES}


def _metrics_sections(r: dict) -> list[str]:
    body = []
    body.append("<h2>Tracking</h2>")
    body.append(
        table(
            [
                "joint",
                "RMS error, rad",
                "max |error|, rad",
                "at t, s",
                "mean error, rad",
                "RMS error rate, rad/s",
                "RMS τ, N·m",
                "max |τ|, N·m",
            ],
            [
                [
                    j + 1,
                    m["rms_error_rad"],
                    m["max_error_rad"],
                    m["max_error_t_s"],
                    m["mean_error_rad"],
                    m["rms_error_rate_rad_s"],
                    m["rms_torque_nm"],
                    m["max_abs_torque_nm"],
                ]
                for j, m in enumerate(r["joints"])
            ],
        )
    )
    if r["steps"]:
        body.append("<h2>Steps</h2>")
        body.append(
            table(
                ["t, s", "size, rad", "overshoot, %", "rise time 10–90 %, s", "settling 2 %, s", "final error, rad"],
                [
                    [
                        s["t_s"],
                        s["size_rad"],
                        s["overshoot_pct"],
                        s["rise_time_s"],
                        s["settling_time_s"],
                        s["final_error_rad"],
                    ]
                    for s in r["steps"]
                ],
            )
        )
    body.append("<h2>Outputs</h2>")
    body.append(
        table(
            [
                "motor",
                "RMS command, V",
                "max |command|, V",
                "RMS torque, N·m",
                "saturated, s",
                "saturated, %",
                "longest saturation, s",
            ],
            [
                [
                    o["channel"],
                    o["rms_command_v"],
                    o["max_abs_command_v"],
                    o["rms_torque_nm"],
                    o["saturated_s"],
                    100 * o["saturated_fraction"],
                    o["longest_saturation_s"],
                ]
                for o in r["outputs"]
            ],
        )
    )
    lo = r["loop"]
    body.append("<h2>Loop timing</h2>")
    body.append(
        table(
            ["", "p50, µs", "p99, µs", "max, µs"],
            [
                ["period", lo["period_p50_us"], lo["period_p99_us"], lo["period_max_us"]],
                ["latency", lo["latency_p50_us"], lo["latency_p99_us"], lo["latency_max_us"]],
                ["compute", lo["compute_p50_us"], lo["compute_p99_us"], lo["compute_max_us"]],
                ["driver", lo["driver_p50_us"], lo["driver_p99_us"], None],
            ],
        )
    )
    body.append(f"<p>{_esc(late_text(lo).capitalize())}.</p>")
    rec = r["recorder"]
    body.append("<h2>Recorder</h2>")
    body.append(
        table(
            [
                "records",
                "dropped",
                "gaps in window",
                "records missing",
                "events dropped",
                "truncated",
                "bytes lost",
                "parts",
            ],
            [
                [
                    rec["records"],
                    rec["dropped"],
                    rec["cycle_gaps"],
                    rec["missing_records"],
                    rec["events_dropped"],
                    rec["truncated"],
                    rec["bytes_lost"],
                    rec["parts"],
                ]
            ],
            left_cols=0,
        )
    )
    return body


def events_section(events: Sequence[dict], limit: int = 500) -> list[str]:
    """The event table: the numbers are those of the figures' markers (plots.event_rows)."""
    body = ['<h2 id="events">Events</h2>']
    if not events:
        return body + ["<p>No events in the window.</p>"]
    body.append(
        f"<p>The numbered markers on the figures' time axes (the first {plots.MAX_NUMBERED} events are numbered "
        "there).</p>"
    )
    rows = [[n, f"{t:.3f}", kind, text] for n, t, kind, text in plots.event_rows(events, limit)]  # ms, not 4 digits
    body.append(table(["#", "t, s", "kind", "what"], rows, left_cols=4))
    if len(events) > limit:
        body.append(f"<p>… {len(events) - limit} more events (<code>sepa analyze LOG</code> lists them all).</p>")
    return body


def segments_html(result: dict) -> str:
    """The controller segments and the spans left out of the tracking figures, as a paragraph."""
    out = []
    segs = result.get("controllers") or []
    if segs:
        out.append(f"Controller: <b>{_esc(segments_text(segs))}</b>")
    else:
        out.append(f"Controller: <b>{_esc(result.get('controller') or '?')}</b>")
    spans = result.get("untracked") or []
    if spans:
        out.append(
            f"Not tracked (shaded on the figures, left out of the tracking figures): {_esc(spans_text(spans, 20))}"
        )
    return "<p>" + "<br>".join(out) + "</p>"


def run_title(result: dict) -> str:
    """The report's title: the log's name and the controller segments."""
    name = Path(result["log"]).name if result.get("log") else "log"
    segs = result.get("controllers") or []
    ctrl = segments_text(segs) if segs else (result.get("controller") or "")
    return f"sepa run report: {name}" + (f" — {ctrl}" if ctrl else "")


def run_report(
    path: Path | str,
    cycles: np.ndarray,
    result: dict,
    limits_v: Sequence[float] = (),
    renderer: FigureRenderer | None = None,
) -> Path:
    """Write the HTML report of one analysed run (``result`` from metrics.analyze, ``cycles`` the
    same window). ``renderer``: the figures' FigureRenderer, started before the metrics (made
    for the same cycles and limits); else they are rendered now. Returns the path."""
    path = Path(path)
    w = result["window"]
    title = run_title(result)
    body = [
        f"<h1>{_esc(title)}</h1>",
        f"<p>Log: <code>{_esc(', '.join(result['log_parts']))}</code><br>"
        f"{result['rate_hz']:g} Hz; final state "
        f"<b>{_esc(result['state'])}</b>; window {_fmt(w['t_first_s'])} … {_fmt(w['t_last_s'])} s, "
        f"{result['cycles']} of {w['log_cycles']} cycles.</p>",
        segments_html(result),
        warnings_html(result["warnings"]),
    ]
    body += _metrics_sections(result)
    body.append("<h2>Figures</h2>")
    pngs = renderer.finish(result) if renderer is not None else render_run_figures(cycles, result, limits_v)
    for fid, caption in RUN_FIGURES:
        body.append(png_html(fid, caption, pngs[fid]))
    body += events_section(result["events"])
    body.append(
        "<h2>All metrics (JSON)</h2><details><summary>show</summary><pre>"
        + _esc(json.dumps(result, indent=1))
        + "</pre></details>"
    )
    path.write_text(page(title, body), encoding="utf-8")
    return path


def compare_report(
    path: Path | str,
    labels: Sequence[str],
    results: Sequence[dict],
    cycles: Sequence[np.ndarray],
    rows: Sequence[tuple[str, Sequence]],
) -> Path:
    """Several runs side by side: the comparison table (rows: (metric, values per run)) and overlays."""
    path = Path(path)
    title = "sepa comparison: " + ", ".join(labels)
    warns = [f"{lab}: {w}" for lab, r in zip(labels, results) for w in r["warnings"]]
    body = [
        f"<h1>{_esc(title)}</h1>",
        warnings_html(warns),
        "<h2>Metrics</h2>",
        table(["metric", *labels], [[name, *vals] for name, vals in rows]),
    ]
    runs = list(zip(labels, cycles))
    body.append("<h2>Figures</h2>")
    body.append(
        figure_html(
            "compare-tracking",
            "Angles (first run's reference dashed) and tracking errors over each run's tracked cycles",
            plots.figure_compare_tracking(runs, [r.get("untracked") for r in results]),
        )
    )
    body.append(figure_html("compare-commands", "Controller torques", plots.figure_compare_commands(runs)))
    body.append(figure_html("compare-phase", "Phase planes", plots.figure_compare_phase(runs)))
    body.append(figure_html("compare-timing", "Loop period and compute time", plots.figure_compare_timing(runs)))
    path.write_text(page(title, body), encoding="utf-8")
    return path
