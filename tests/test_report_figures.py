"""Figures a control engineer reads at a glance, each point of issue 15's list with its own test.

Logs are synthetic (sepa.analysis.synth: real MCAP with the real schema, seeded noise) where the
answer must be known exactly, or a lockstep `sepa run` where the real loop's ending matters (the
state strip reaching `completed`, the validate-model plot). The figures are the product's own;
their artists (lines, patches, texts, tick labels) are inspected after drawing.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from matplotlib.patches import StepPatch

from sepa import summary
from sepa.analysis import metrics, plots, report
from sepa.analysis.synth import blank_cycles, write_log
from sepa.cli import main as sepa_main
from sepa.config import load_config
from sepa.recorder.reader import read_log
from sepa.run import run_task
from sepa.states import STATE_CODES

RATE = 1000.0


def _log(tmp_path: Path, cycles: np.ndarray, events=(), name: str = "run.mcap"):
    path = write_log(tmp_path / name, cycles, events=list(events), rate_hz=RATE)
    return read_log(path)


def _tracked_then_stopping(n_track: int = 3000, n_stop: int = 400, seed: int = 3) -> np.ndarray:
    """A run tracking with a small error, then stopping with a large one (the reference ran on
    while the arm was held): the stopping cycles' error is no tracking error."""
    rng = np.random.default_rng(seed)
    c = blank_cycles(n_track + n_stop, RATE)
    c["error_rad"][:n_track] = 0.01 * np.sin(np.linspace(0, 6, n_track))[:, None] + 1e-4 * rng.standard_normal(
        (n_track, 2)
    )
    c["error_rad"][n_track:] = -0.022
    c["state"][n_track:] = STATE_CODES["stopping"]
    return c


# --- metrics and plots over the same cycles -----------------------------------------------------


def test_the_error_plot_and_the_table_cover_the_same_cycles(tmp_path):
    log = _log(
        tmp_path, _tracked_then_stopping(), [{"t_s": 3.0, "kind": "state", "from": "tracking", "to": "stopping"}]
    )
    r = metrics.analyze(log, progress=False)
    fig = plots.figure_errors(log.cycles, r["events"], r["joints"], r["untracked"])
    for j, ax in enumerate(fig.axes[:2]):
        (line,) = [ln for ln in ax.lines if ln.get_label() == f"e{j + 1}"]
        y = np.asarray(line.get_ydata(), float)
        assert np.nanmax(np.abs(y)) == pytest.approx(r["joints"][j]["max_error_rad"])  # not the −0.022 of stopping
        assert np.nanmin(y) > -0.0105
    assert r["untracked"] == [{"state": "stopping", "from_s": 3.0, "to_s": 3.399, "cycles": 400}]
    patches = [p for p in fig.axes[0].patches if (p.get_gid() or "").startswith("untracked:")]
    assert [p.get_gid() for p in patches] == ["untracked:stopping"]
    # the overview PNG too
    main = plots.figure_main(log.cycles, r["events"], 2, "", r["untracked"], r["state"], r["joints"])
    err_lines = [ln for ln in main.axes[1].lines if ln.get_label().startswith("e1")]
    assert np.nanmin(np.asarray(err_lines[0].get_ydata(), float)) > -0.0105


def test_span_mask_inverts_untracked_spans_for_any_state_sequence():
    rng = np.random.default_rng(11)
    c = blank_cycles(5000, RATE)
    codes = np.array(list(STATE_CODES.values()))
    c["state"] = np.repeat(rng.choice(codes, 100), 50)
    ev = [{"t_s": 1.0, "kind": "motion", "phase": "approach", "t0_s": 1.0}, {"t_s": 1.5, "kind": "motion", "t0_s": 1.5}]
    spans = summary.untracked_spans(c, ev)
    assert np.array_equal(~summary.span_mask(c["t_s"], spans), summary.tracked_mask(c, ev))
    approach = [s for s in spans if s["state"] == summary.APPROACH]
    assert all(1.0 <= s["from_s"] and s["to_s"] < 1.5 for s in approach)


def test_the_service_approach_is_left_out_like_the_run_approach():
    c = blank_cycles(1000, RATE)
    c["state"][:100] = STATE_CODES["idle"]
    ev = [
        {"t_s": 0.099, "kind": "state", "from": "idle", "to": "tracking"},
        {"t_s": 0.499, "kind": "motion", "phase": "reference", "name": "sine", "note": "approach complete"},
    ]
    spans = summary.untracked_spans(c, ev)
    assert spans == [
        {"state": "idle", "from_s": 0.0, "to_s": 0.099, "cycles": 100},
        {"state": "approach", "from_s": 0.1, "to_s": 0.499, "cycles": 400},
    ]


# --- envelopes: no spike disappears ------------------------------------------------------------


@pytest.mark.parametrize("n", [10_001, 123_457, 1_000_000])
def test_envelope_keeps_every_extreme_even_in_the_last_partial_bucket(n):
    rng = np.random.default_rng(n)
    t = np.arange(n) / RATE
    y = rng.standard_normal(n) * 0.01
    spikes = rng.choice(n, 5, replace=False).tolist() + [n - 1]
    y[spikes] = np.linspace(1.0, 2.0, len(spikes))
    tt, yy = plots.envelope(t, y)
    assert len(tt) <= plots.MAX_POINTS + 2
    for k in spikes:
        hit = np.nonzero(yy == y[k])[0]
        assert len(hit) and tt[hit[0]] == t[k]
    assert yy.min() == y.min() and np.all(np.diff(tt) >= 0)


def test_envelope_with_a_validity_mask_draws_only_valid_samples():
    t = np.arange(100_000) / RATE
    y = np.sin(t)
    valid = t < 50.0
    y_bad = y.copy()
    y_bad[~valid] = 100.0
    tt, yy = plots.envelope(t, y_bad, valid=valid)
    assert np.nanmax(yy) <= 1.0 and np.isnan(yy[tt > 50.1]).all()


def test_envelope_xy_keeps_the_extremes_on_both_axes():
    rng = np.random.default_rng(5)
    x, y = rng.standard_normal(200_000), rng.standard_normal(200_000)
    xx, yy = plots.envelope_xy(x, y)
    assert len(xx) <= 2 * plots.MAX_POINTS + 4
    assert xx.max() == x.max() and xx.min() == x.min() and yy.max() == y.max() and yy.min() == y.min()


def test_saturation_shading_keeps_a_single_saturated_cycle_in_an_hour():
    c = blank_cycles(3_600_000 // 20, RATE)
    c["saturation_mask"][123_456] = 0b10
    fig = plots.new_figure(10, 3)
    ax = fig.subplots()
    plots.shade_saturation(ax, c, 2)
    (coll,) = ax.collections
    xs = np.concatenate([p.vertices[:, 0] for p in coll.get_paths()])
    assert xs.min() <= c["t_s"][123_456] <= xs.max()
    assert xs.max() - xs.min() < 0.01 * c["t_s"][-1]


def test_the_timing_histograms_count_every_cycle(tmp_path):
    c = blank_cycles(20_000, RATE)
    c["compute_s"] = 50e-6
    c["compute_s"][7] = 0.02  # one stall: still counted, the rest not flattened away
    fig = plots.figure_timing(c, RATE, summary.loop_timing(c))
    steps = [p for p in fig.axes[2].patches if isinstance(p, StepPatch)]
    counts = steps[0].get_data().values
    assert counts.sum() == len(c) and counts[-1] == 1


# --- events: numbered, plain text ----------------------------------------------------------------


def test_event_text_is_plain_never_escaped_json(tmp_path, capsys):
    c = blank_cycles(2000, RATE)
    ev = [
        {"t_s": 0.5, "kind": "warning", "message": "near the singularity θ2 − θ1 = π"},
        {"t_s": 0.6, "kind": "link_check", "round_trip_s": 0.000123456, "ok": True, "channels": [1, 2]},
        {"t_s": 0.7, "kind": "recorder.dropped", "dropped_total": 3},
    ]
    log = _log(tmp_path, c, ev)
    r = metrics.analyze(log, progress=False)
    texts = [e["text"] for e in r["events"]]
    assert texts[0] == "near the singularity θ2 − θ1 = π"
    assert texts[1] == "round_trip_s 0.0001235, ok True, channels (1, 2)"
    assert sepa_main(["analyze", str(log.paths[0])]) == 0
    out = capsys.readouterr().out
    assert "θ2 − θ1" in out and "\\u" not in out and '{"' not in out


def test_event_text_of_every_kind_is_bounded():
    long = {"t_s": 0.0, "kind": "command", "op": "track", "user": "u", "result": "accepted", "message": "x" * 500}
    assert len(summary.event_text(long)) == summary.EVENT_TEXT_MAX


def test_the_png_overview_carries_the_event_table(tmp_path):
    c = blank_cycles(3000, RATE)
    ev = [{"t_s": 0.1 * k, "kind": "warning", "message": f"w{k}"} for k in range(1, 25)]
    log = _log(tmp_path, c, ev)
    r = metrics.analyze(log, progress=False)
    fig = plots.figure_main(log.cycles, r["events"], 2, "", r["untracked"], r["state"])
    table = "\n".join(t.get_text() for t in fig.axes[-1].texts)
    for k in range(1, 25):
        assert f"{k:>3}  " in table and f"w{k}" in table
    fig.canvas.draw()
    ax_box = fig.axes[3].get_window_extent()
    assert fig.axes[-1].get_window_extent().y1 <= ax_box.y0  # under the figure's axes


# --- phase planes ---------------------------------------------------------------------------------


def test_phase_planes_are_smoothed_zero_phase_and_their_ticks_do_not_overlap():
    rng = np.random.default_rng(9)
    n = 20_000
    c = blank_cycles(n, RATE)
    t = c["t_s"]
    e = 0.004 * np.sin(2 * np.pi * 0.5 * t)
    ed = 0.004 * 2 * np.pi * 0.5 * np.cos(2 * np.pi * 0.5 * t)
    c["error_rad"] = (e + 2e-4 * rng.standard_normal(n))[:, None]
    c["error_rate_rad_s"] = (ed + 0.05 * rng.standard_normal(n))[:, None]  # tachometer noise ≫ signal
    fig = plots.figure_phase_planes(c, None, RATE)
    line = fig.axes[0].lines[0]
    y = np.asarray(line.get_ydata(), float)
    # the drawn ė follows the true one with the noise mostly gone, and without lag
    tt, ys = plots.smooth_zero_phase(t, c["error_rate_rad_s"][:, 0], RATE)
    true = 0.004 * 2 * np.pi * 0.5 * np.cos(2 * np.pi * 0.5 * tt)
    inner = slice(20, -20)
    assert np.std(ys[inner] - true[inner]) < 0.15 * 0.05
    # zero phase: a clean 2 Hz signal comes back unshifted (best alignment at no shift) and hardly damped
    sig = np.sin(2 * np.pi * 2.0 * t)
    ts, ss = plots.smooth_zero_phase(t, sig, RATE)
    ref = np.sin(2 * np.pi * 2.0 * ts)
    res = [np.std(np.roll(ss, k)[inner] - ref[inner]) for k in range(-5, 6)]
    assert int(np.argmin(res)) == 5
    assert 0.85 < np.ptp(ss[inner]) / np.ptp(ref[inner]) <= 1.0
    assert np.abs(y).max() < 0.5 * np.abs(c["error_rate_rad_s"]).max()
    assert "zero-phase" in fig.get_suptitle()
    fig.canvas.draw()
    renderer = fig.canvas.get_renderer()
    for ax in fig.axes:
        for axis in (ax.xaxis, ax.yaxis):
            boxes = [
                lab.get_window_extent(renderer) for lab in axis.get_ticklabels() if lab.get_visible() and lab.get_text()
            ]
            assert 2 <= len(boxes) <= 7
            for a, b in zip(boxes, boxes[1:]):
                assert not a.overlaps(b), (a, b)


# --- state strip ------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def completed_run(tmp_path_factory):
    d = tmp_path_factory.mktemp("run")
    run_task(load_config(None, ["sim.time_base=lockstep"]), d / "run.mcap", 1.0)
    return read_log(d / "run.mcap")


def test_the_state_strip_shows_completed(completed_run):
    r = metrics.analyze(completed_run, progress=False)
    assert r["state"] == "completed"
    t = completed_run.cycles["t_s"]
    for fig, ax_index in (
        (plots.figure_events(completed_run.cycles, r["events"], r["state"]), 0),
        (plots.figure_main(completed_run.cycles, r["events"], 2, "", r["untracked"], r["state"]), 3),
    ):
        line = fig.axes[ax_index].lines[0]
        y = np.asarray(line.get_ydata())
        x = np.asarray(line.get_xdata())
        # the end state has a step of its own, wide enough to see (the last cycle alone has no width)
        assert y[-1] == y[-2] == STATE_CODES["completed"] and x[-1] - x[-2] >= 0.009 * (t[-1] - t[0])
        assert "completed" in [lab.get_text() for lab in fig.axes[ax_index].get_yticklabels()]


def test_the_report_and_plot_of_a_run_say_its_one_controller(completed_run, tmp_path):
    r = metrics.analyze(completed_run, progress=False)
    assert [s["controller"] for s in r["controllers"]] == ["computed-torque"]
    assert report.run_title(r).endswith("s computed-torque")
    assert json.loads(json.dumps(r["controllers"]))[0]["switch_t_s"] is None


# --- validate-model ---------------------------------------------------------------------------------


def test_the_validate_model_plot_second_axis_has_its_legend_and_hides_nothing(tmp_path):
    from sepa.analysis.validate import figure_validation, validate_model

    cfg = load_config(Path("config/sepa-normal.toml"), ["sim.time_base=lockstep", 'controller.model={form="nominal"}'])
    run_task(cfg, tmp_path / "v.mcap", 1.0)
    result, replay = validate_model(read_log(tmp_path / "v.mcap"), progress=False)
    fig = figure_validation(replay, result)
    by_pos: dict[tuple, list] = {}
    for ax in fig.axes:
        by_pos.setdefault(tuple(np.round(ax.get_position().bounds, 4)), []).append(ax)
    twins = [axes for axes in by_pos.values() if len(axes) == 2]
    assert len(twins) == 2  # the model − logged panel of each joint
    for first, second in twins:
        front, back = sorted((first, second), key=lambda a: -a.get_zorder())
        assert not front.patch.get_visible()  # the axis in front does not hide the one behind
        labels = [t.get_text() for t in front.get_legend().get_texts()]
        assert any("angle" in lab for lab in labels) and any("speed" in lab for lab in labels)
        assert front.get_lines() and back.get_lines()


def test_columns_copies_every_plotted_field_exactly():
    rng = np.random.default_rng(2)
    c = blank_cycles(plots.Columns.BLOCK * 2 + 17, RATE)
    for f in ("error_rad", "command_v", "q_ref_rad", "compute_s"):
        c[f] = rng.standard_normal(c[f].shape)
    cols = plots.columns(c)
    assert len(cols) == len(c) and plots.columns(cols) is cols
    for f in plots.PLOT_FIELDS:
        assert np.array_equal(cols[f], c[f]) and cols[f].flags.c_contiguous


def test_compared_errors_leave_out_each_runs_untracked_cycles(tmp_path):
    a = _log(tmp_path, _tracked_then_stopping(), name="a.mcap")
    b = _log(tmp_path, _tracked_then_stopping(seed=4), name="b.mcap")
    results = [metrics.analyze(x, progress=False) for x in (a, b)]
    fig = plots.figure_compare_tracking([("a", a.cycles), ("b", b.cycles)], [r["untracked"] for r in results])
    for ax in fig.axes[2:]:
        for line in ax.lines:
            assert np.nanmin(np.asarray(line.get_ydata(), float)) > -0.0105  # not the stopping cycles' −0.022
