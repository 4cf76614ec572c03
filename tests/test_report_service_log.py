"""The report of a service log — track, switch the controller, fault, reset, track — tells the truth.

The log is made by the real service task on the real loop in lockstep (the harness of
test_service_task: the test plays the control-socket server), written by the real recorder and
read back; the analysis, the text, the HTML report and the figures are the product's own. What is
checked: the controller segments with their switch time (summary, JSON, text, report title), the
spans left out of the tracking figures (their computation and the figures' shaded patches), the
error traces drawn only over the cycles the metrics use, the numbered event markers with their
legend table, and the state strip reaching the run's end state.
"""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
from matplotlib.patches import Rectangle
from test_service_task import CODE, Harness, events

from sepa import summary
from sepa.analysis import metrics, plots, report

SWITCH_T = 1.6
ESTOP_T = 2.4
RESET_T = 2.8


@pytest.fixture(scope="module")
def service_log(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("service")
    h = Harness(tmp)
    script = [
        (0.1, h.op("arm")),
        (0.2, h.track()),
        (SWITCH_T, h.switch("sliding-mode")),
        (ESTOP_T, h.op("estop", reason="test fault")),
        (RESET_T, h.op("reset")),
        (RESET_T + 0.1, h.op("arm")),
        (RESET_T + 0.2, h.track()),
    ]
    log = h.run(script, end_t_s=4.6)
    assert [r["ok"] for r in h.replies()] == [True] * 7, [r["message"] for r in h.replies()]
    return log


@pytest.fixture(scope="module")
def analysed(service_log):
    return metrics.analyze(service_log, progress=False)


def _switch_t(log) -> float:
    (ev,) = events(log, "controller")
    assert ev["from"] == "computed-torque" and ev["to"] == "sliding-mode"
    return float(ev["t_s"])


def test_the_controller_segments_name_each_law_and_the_switch_time(service_log, analysed):
    ts = _switch_t(service_log)
    t = service_log.cycles["t_s"]
    segs = analysed["controllers"]
    assert [s["controller"] for s in segs] == ["computed-torque", "sliding-mode"]
    assert segs[0]["from_s"] == pytest.approx(t[0]) and segs[0]["switch_t_s"] is None
    assert segs[0]["to_s"] == pytest.approx(ts) and segs[1]["from_s"] == pytest.approx(ts)
    assert segs[1]["switch_t_s"] == pytest.approx(ts) and segs[1]["to_s"] == pytest.approx(t[-1])
    text = summary.segments_text(segs)
    assert text == (
        f"{t[0]:.2f}–{ts:.2f} s computed-torque, {ts:.2f}–{t[-1]:.2f} s sliding-mode (switch at {ts:.2f} s)"
    )
    # the text output, the JSON, the report title and the overview's title say the same
    assert f"control:  {text}" in metrics.format_text(analysed)
    assert json.loads(json.dumps(analysed))["controllers"] == segs
    assert "sliding-mode" in report.run_title(analysed) and "switch at" in report.run_title(analysed)


def test_a_window_after_the_switch_starts_with_the_new_law(service_log):
    ts = _switch_t(service_log)
    r = metrics.analyze(service_log, ts + 0.1, None, progress=False)
    assert [s["controller"] for s in r["controllers"]] == ["sliding-mode"]
    assert r["controllers"][0]["switch_t_s"] is None


def test_the_run_summary_lists_the_segments_too(service_log):
    s = summary.summarize(service_log, ["x.mcap"], 500.0, [], (0.0, 0.0), 0)
    assert [seg["controller"] for seg in s["controllers"]] == ["computed-torque", "sliding-mode"]
    assert "sliding-mode" in summary.format_text(s)


def test_the_untracked_spans_are_exactly_the_cycles_the_metrics_leave_out(service_log, analysed):
    c = service_log.cycles
    spans = analysed["untracked"]
    tracked = summary.tracked_mask(c, service_log.events)
    assert np.array_equal(~summary.span_mask(c["t_s"], spans), tracked)
    assert sum(s["cycles"] for s in spans) == int(np.count_nonzero(~tracked))
    names = [s["state"] for s in spans]
    # disarmed before the arm, idle until the track, the approach moves, the fault and after
    for state in ("disarmed", "idle", "approach", "faulted", "stopping"):
        assert state in names, names
    (fault,) = [s for s in spans if s["state"] == "faulted"]
    trip = events(service_log, "trip")[0]
    assert fault["from_s"] == pytest.approx(trip["t_s"] + 1 / 500.0, abs=1.5 / 500.0)
    assert fault["to_s"] < RESET_T + 0.01
    # each span is one state all through, and spans never overlap
    for s in spans:
        sel = (c["t_s"] >= s["from_s"]) & (c["t_s"] <= s["to_s"])
        assert int(np.count_nonzero(sel)) == s["cycles"]
    assert all(a["to_s"] < b["from_s"] for a, b in zip(spans, spans[1:]))
    text = summary.format_text(analysed)
    assert "untracked: " in text and "faulted " in text


def _shaded(ax) -> list[tuple[float, float, str, str]]:
    """(x from, x to, state, legend label) of the axis' shaded untracked spans."""
    out = []
    for p in ax.patches:
        gid = p.get_gid() or ""
        if gid.startswith("untracked:"):
            xy = np.asarray(p.get_xy()) if not isinstance(p, Rectangle) else None
            x0, x1 = (p.get_x(), p.get_x() + p.get_width()) if xy is None else (xy[:, 0].min(), xy[:, 0].max())
            out.append((float(x0), float(x1), gid.split(":", 1)[1], p.get_label()))
    return out


def test_the_error_figure_shades_the_untracked_spans_and_draws_no_error_there(service_log, analysed):
    c = service_log.cycles
    spans = analysed["untracked"]
    fig = plots.figure_errors(c, analysed["events"], analysed["joints"], spans)
    ax = fig.axes[0]
    shaded = _shaded(ax)
    period = 1 / 500.0
    want = plots.merged_spans(spans, float(c["t_s"][-1] - c["t_s"][0]))
    assert len(shaded) == len(want)
    for (x0, x1, state, _), s in zip(shaded, want):
        assert state == s["state"]
        assert x0 == pytest.approx(s["from_s"]) and x1 == pytest.approx(s["to_s"] + period)
    labels = {lab for *_, lab in shaded if lab and not lab.startswith("_")}
    assert {"not tracked: faulted", "not tracked: approach"} <= labels
    # the error line: finite only at tracked cycles; its extremes are the table's
    (line,) = [ln for ln in ax.lines if ln.get_label() == "e1"]
    x, y = np.asarray(line.get_xdata(), float), np.asarray(line.get_ydata(), float)
    fin = np.isfinite(y)
    inside = summary.span_mask(x[fin], spans)
    assert not inside.any()
    assert np.nanmax(np.abs(y)) == pytest.approx(analysed["joints"][0]["max_error_rad"])
    # while faulted the reference kept moving: the raw error there is larger than anything tracked
    fault = summary.span_mask(c["t_s"], [s for s in spans if s["state"] == "faulted"])
    assert np.abs(c["error_rad"][fault, 0]).max() > analysed["joints"][0]["max_error_rad"]


def test_events_are_numbered_markers_with_a_legend_table(service_log, analysed):
    ev = analysed["events"]
    rows = plots.event_rows(ev)
    assert [r[0] for r in rows] == list(range(1, len(ev) + 1))
    for *_, text in rows:
        assert not text.lstrip().startswith("{"), text  # never raw JSON
        assert "\\u" not in text
    switch = next(r for r in rows if r[2] == "controller")
    assert switch[3].startswith("controller computed-torque → sliding-mode")
    cmd = next(r for r in rows if r[2] == "command")
    assert cmd[3].startswith("arm by tester: accepted")
    fig = plots.figure_main(service_log.cycles, ev, 2, "t", analysed["untracked"], analysed["state"])
    labels = [a.get_text() for a in fig.axes[0].texts]
    numbered = []
    for lab in labels:  # "3" or "3–5": every event once, in order
        a, _, b = lab.partition("–")
        numbered += list(range(int(a), int(b or a) + 1))
    assert numbered == list(range(1, min(len(ev), plots.MAX_NUMBERED) + 1))
    assert all(a.get_rotation() == 0 for a in fig.axes[0].texts)
    assert len(labels) < len(ev)  # the state change and its command at one time share a box
    table = "\n".join(t.get_text() for t in fig.axes[-1].texts)
    assert "sliding-mode" in table and "  1  " in table


def test_the_state_strip_reaches_the_end_state(service_log, analysed):
    assert analysed["state"] == "stopped"
    fig = plots.figure_events(service_log.cycles, analysed["events"], analysed["state"])
    (line,) = fig.axes[0].lines[:1]
    assert float(np.asarray(line.get_ydata())[-1]) == CODE["stopped"]


def test_the_html_report_lists_segments_spans_and_the_numbered_events(service_log, analysed, tmp_path):
    path = report.run_report(tmp_path / "r.html", service_log.cycles, analysed)
    html = path.read_text()
    assert "sliding-mode" in html.split("</title>")[0] and "switch at" in html.split("</h1>")[0]
    assert "Not tracked" in html and "faulted" in html
    events_part = html.split('<h2 id="events">')[1]
    assert "<th class=\"l\">#</th>" in events_part
    assert "controller computed-torque → sliding-mode" in events_part
    assert "{&quot;" not in events_part  # no raw JSON in the table


def test_late_cycles_and_deadlines_missed_are_worded_once(service_log):
    c = service_log.cycles.copy()
    c["missed_deadlines"][[10, 20, 30]] = [1, 5, 2]
    lo = summary.loop_timing(c)
    assert lo["late_cycles"] == 3 and lo["missed_deadlines"] == 8
    text = summary.late_text(lo)
    assert text.startswith("late cycles 3 (") and "deadlines missed 8 (" in text
    fig = plots.figure_timing(c, 500.0, lo)
    assert text in fig.get_suptitle()
    assert not math.isnan(lo["missed_deadlines"])


def test_marker_groups_join_events_closer_than_the_gap_and_keep_the_most_severe_colour():
    ev = [
        {"t_s": 1.0, "kind": "command", "text": "a"},
        {"t_s": 1.001, "kind": "trip", "text": "b"},
        {"t_s": 1.002, "kind": "state", "text": "c"},
        {"t_s": 2.0, "kind": "warning", "text": "d"},
    ]
    assert plots.marker_groups(ev, 0.05) == [(1.0, "1–3", "trip"), (2.0, "4", "warning")]
    assert plots.marker_groups(ev, 0.0005) == [
        (1.0, "1", "command"),
        (1.001, "2", "trip"),
        (1.002, "3", "state"),
        (2.0, "4", "warning"),
    ]


def test_compare_shows_the_switched_runs_segments_and_both_timing_counts(service_log, analysed):
    from sepa.analysis.compare import comparison_rows

    rows = dict(comparison_rows([analysed]))
    ts = _switch_t(service_log)
    assert rows["controller"] == [f"computed-torque → sliding-mode at {ts:.2f} s"]
    assert rows["late cycles"] == [analysed["loop"]["late_cycles"]]
    assert rows["deadlines missed"] == [analysed["loop"]["missed_deadlines"]]


def test_a_window_without_cycles_reports_no_approach_and_no_segments(service_log):
    r = metrics.analyze(service_log, 10.0, 20.0, progress=False)
    assert r["cycles"] == 0 and r["approach"] is None and r["controllers"] == [] and r["untracked"] == []
    text = metrics.format_text(r)
    assert "approach:" not in text and "no cycles recorded" in text


def test_a_window_ending_before_the_log_does_not_claim_the_logs_end_state(service_log):
    r = metrics.analyze(service_log, 1.0, 2.0, progress=False)
    assert report.end_state(r) is None
    fig = plots.figure_events(metrics.window(service_log.cycles, 1.0, 2.0), r["events"], report.end_state(r))
    assert float(np.asarray(fig.axes[0].lines[0].get_ydata())[-1]) == CODE["tracking"]
    whole = metrics.analyze(service_log, 0.0, 100.0, progress=False)
    assert report.end_state(whole) == "stopped"


def test_the_event_table_gives_times_to_the_millisecond_however_long_the_log():
    html = "\n".join(report.events_section([{"t_s": 3599.1234, "kind": "warning", "text": "late"}]))
    assert "<td class=\"l\">3599.123</td>" in html
