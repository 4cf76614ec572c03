"""Tests of sepa.analysis (metrics, report, plots, compare, export, CLI) against logs with known answers.

Synthetic logs are written as real MCAP files with the real cycle schema (sepa.analysis.synth,
checked here against the mcap library's own reader) or through the real Recorder (rotation). The
expected answers come from outside the code under test: step responses from analytic
first/second-order formulas (crossings found on the continuous function with a root finder),
late cycles and saturation from the indices that were set, truncation from the file's own chunk
index. The run-summary comparison and the report use a real lockstep `sepa run` of the default
configuration.
"""

from __future__ import annotations

import base64
import io
import json
import math
import random
import re
from pathlib import Path

import numpy as np
import pytest
from mcap.reader import make_reader
from scipy.optimize import brentq

from sepa.analysis import metrics, progress, report
from sepa.analysis.compare import compare, format_table, run_labels
from sepa.analysis.export import csv_columns, read_csv
from sepa.analysis.loading import load_run, run_parts
from sepa.analysis.synth import blank_cycles, chunk_ends, write_log
from sepa.cli import main as sepa_main
from sepa.cli._logs import to_json
from sepa.config import load_config
from sepa.errors import UsageError
from sepa.record_layout import CYCLE_FIELDS, CYCLE_N_VALUES, CYCLE_OFFSETS
from sepa.recorder.params import RecorderParams
from sepa.recorder.reader import read_log
from sepa.recorder.recorder import Recorder
from sepa.run import run_task

RATE = 1000.0
DT = 1.0 / RATE


# --- known responses ------------------------------------------------------------------------------


def second_order(tau: np.ndarray, zeta: float, wn: float) -> np.ndarray:
    """Unit step response of an underdamped second-order system (0 for tau < 0)."""
    wd = wn * math.sqrt(1 - zeta * zeta)
    r = 1 - np.exp(-zeta * wn * tau) * (np.cos(wd * tau) + zeta / math.sqrt(1 - zeta * zeta) * np.sin(wd * tau))
    return np.where(tau >= 0, r, 0.0)


def first_order(tau: np.ndarray, T: float) -> np.ndarray:
    return np.where(tau >= 0, 1 - np.exp(-tau / T), 0.0)


def crossing(f, level: float, hi: float) -> float:
    """First time the continuous response f reaches level (found on a fine grid, refined by brentq)."""
    grid = np.linspace(0, hi, 200001)
    i = int(np.argmax(f(grid) >= level))
    return brentq(lambda x: float(f(np.array([x]))[0]) - level, grid[i - 1], grid[i])


def last_outside(f, band: float, hi: float) -> float:
    """Last time |f − 1| > band (continuous, refined by brentq): the 2 % settling time."""
    grid = np.linspace(0, hi, 400001)
    out = np.abs(f(grid) - 1) > band
    i = int(np.nonzero(out)[0][-1])
    g = lambda x: abs(float(f(np.array([x]))[0]) - 1) - band  # noqa: E731
    return brentq(g, grid[i], grid[i + 1])


STEP1_T, STEP2_T, END_T = 0.5, 2.0, 4.0
START = (0.8, 2.2)
TARGET1 = (1.0, 2.2)  # joint 2 does not move: a zero step
TARGET2 = (0.9, 2.5)
Z1, W1 = 0.3, 20.0  # joint 1, step 1: second order
T2 = 0.05  # joint 1, step 2: first order
Z2, W2 = 0.5, 15.0  # joint 2, step 2: second order


def step_log(path: Path, **kw) -> tuple[Path, np.ndarray]:
    """A steps run with known responses: tracking throughout, reference with θ̇d = 0."""
    n = int(END_T * RATE) + 1
    c = blank_cycles(n, RATE)
    t = c["t_s"]
    ref = np.empty((n, 2))
    ref[:] = START
    ref[t >= STEP1_T] = TARGET1
    ref[t >= STEP2_T] = TARGET2
    q = np.empty((n, 2))
    q[:, 0] = START[0] + (TARGET1[0] - START[0]) * second_order(t - STEP1_T, Z1, W1)
    after = t >= STEP2_T
    q1_at_step2 = START[0] + (TARGET1[0] - START[0]) * float(second_order(np.array([STEP2_T - STEP1_T]), Z1, W1)[0])
    q[after, 0] = q1_at_step2 + (TARGET2[0] - q1_at_step2) * first_order(t[after] - STEP2_T, T2)
    q[:, 1] = START[1] + (TARGET2[1] - START[1]) * second_order(t - STEP2_T, Z2, W2)
    c["q_ref_rad"] = ref
    c["q_raw_rad"] = q
    c["q_rad"] = q
    c["error_rad"] = ref - q
    events = [{"t_s": 0.0, "kind": "state", "from": "starting", "to": "tracking", "reason": "test"}]
    return write_log(path, c, rate_hz=RATE, events=events, **kw), c


# --- the synthetic writer itself ---------------------------------------------------------------


def test_synthetic_log_is_valid_mcap_and_reads_back_exactly(tmp_path):
    c = blank_cycles(7000, RATE)
    c["q_raw_rad"] = np.random.default_rng(3).standard_normal((7000, 2))
    events = [{"t_s": 0.1, "kind": "state", "from": "a", "to": "b"}, {"t_s": 6.9, "kind": "warning", "message": "x"}]
    p = write_log(
        tmp_path / "s.mcap",
        c,
        events=events,
        status=[{"t_s": 1.0, "state": "tracking"}],
        chunk_records=1000,
        config_text="schema_version = 1\n",
    )
    with open(p, "rb") as f:
        reader = make_reader(f, validate_crcs=True)
        msgs = list(reader.iter_messages())
        summary = reader.get_summary()
    assert sum(1 for _, ch, _ in msgs if ch.topic == "/sepa/cycle") == 7000
    assert summary.statistics.message_count == 7003 and len(summary.chunk_indexes) == 7
    log = read_log(p)
    assert not log.truncated and log.warnings == []
    assert log.cycles.tobytes() == c.tobytes()
    assert [e["kind"] for e in log.events] == ["state", "warning"] and log.status[0]["state"] == "tracking"
    assert chunk_ends(p)[-1][1] == 7000


# --- step responses ---------------------------------------------------------------------------------


def test_step_overshoot_rise_and_settling_match_the_analytic_responses(tmp_path):
    path, _ = step_log(tmp_path / "steps.mcap")
    r = metrics.analyze(read_log(path))
    assert [s["t_s"] for s in r["steps"]] == [STEP1_T, STEP2_T]
    s1, s2 = r["steps"]
    # sizes, and the zero step of joint 2 at step 1 is null everywhere
    assert s1["size_rad"] == pytest.approx([0.2, 0.0]) and s2["size_rad"] == pytest.approx([-0.1, 0.3])
    assert s1["overshoot_pct"][1] is None and s1["settling_time_s"][1] is None and s1["rise_time_s"][1] is None
    # overshoot: exp(−πζ/√(1−ζ²)) of each second-order response, none for the first-order one
    assert s1["overshoot_pct"][0] == pytest.approx(100 * math.exp(-math.pi * Z1 / math.sqrt(1 - Z1**2)), abs=0.02)
    assert s2["overshoot_pct"][1] == pytest.approx(100 * math.exp(-math.pi * Z2 / math.sqrt(1 - Z2**2)), abs=0.02)
    assert s2["overshoot_pct"][0] == 0.0
    # rise time 10–90 %: T ln 9 for first order; root-found crossings for second order
    assert s2["rise_time_s"][0] == pytest.approx(T2 * math.log(9), abs=2e-5)
    f1 = lambda x: second_order(x, Z1, W1)  # noqa: E731
    f2 = lambda x: second_order(x, Z2, W2)  # noqa: E731
    assert s1["rise_time_s"][0] == pytest.approx(crossing(f1, 0.9, 1.0) - crossing(f1, 0.1, 1.0), abs=2e-5)
    assert s2["rise_time_s"][1] == pytest.approx(crossing(f2, 0.9, 1.0) - crossing(f2, 0.1, 1.0), abs=2e-5)
    # 2 % settling: the first sample after the last exit from the band (within one period of the truth)
    for got, truth in (
        (s1["settling_time_s"][0], last_outside(f1, 0.02, 1.4)),
        (s2["settling_time_s"][1], last_outside(f2, 0.02, 1.9)),
        (s2["settling_time_s"][0], T2 * math.log(50)),
    ):
        assert truth - 1e-9 <= got <= truth + DT + 1e-9
    assert s2["final_error_rad"] == pytest.approx([0.0, 0.0], abs=1e-6)


def test_a_moving_reference_has_no_steps(tmp_path):
    c = blank_cycles(3000, RATE)
    w = 2.0
    c["q_ref_rad"][:, 0] = 1.0 + 0.3 * np.sin(w * c["t_s"])
    c["qd_ref_rad_s"][:, 0] = 0.3 * w * np.cos(w * c["t_s"])
    c["q_ref_rad"][:, 1] = 2.0
    c["q_raw_rad"] = c["q_ref_rad"]
    assert metrics.analyze(read_log(write_log(tmp_path / "sine.mcap", c)))["steps"] == []


def test_window_selects_by_loop_time_and_only_its_steps(tmp_path):
    path, c = step_log(tmp_path / "steps.mcap")
    log = read_log(path)
    r = metrics.analyze(log, 1.0, 3.0)
    assert r["cycles"] == 2001 and r["window"]["t_first_s"] == 1.0 and r["window"]["t_last_s"] == 3.0
    assert [s["t_s"] for s in r["steps"]] == [STEP2_T]
    sel = c[(c["t_s"] >= 1.0) & (c["t_s"] <= 3.0)]
    e = sel["error_rad"]
    assert r["joints"][0]["rms_error_rad"] == pytest.approx(float(np.sqrt(np.mean(e[:, 0] ** 2))), rel=1e-12)
    assert r["joints"][1]["max_error_rad"] == pytest.approx(float(np.max(np.abs(e[:, 1]))), rel=1e-12)
    with pytest.raises(UsageError, match="after --to"):
        metrics.analyze(log, 3.0, 1.0)


# --- timing, saturation, guards, events -------------------------------------------------------------


def test_late_cycles_timing_histograms_saturation_and_guards_are_counted(tmp_path):
    n = 5000
    c = blank_cycles(n, RATE)
    rng = np.random.default_rng(11)
    c["compute_s"] = 50e-6 + 30e-6 * rng.random(n)
    late = np.array([100, 101, 999, 2500, 4321, 4322, 4323])
    missed = np.array([1, 2, 1, 3, 1, 1, 5])
    c["missed_deadlines"][late] = missed
    c["latency_s"][late] = (missed + 0.2) * DT
    c["period_s"][late] = (missed + 1.2) * DT
    sat = np.zeros(n, dtype=bool)
    sat[1000:1250] = True  # motor A: 250 cycles, longest run 250
    sat[3000:3100] = True  # and 100 more
    c["saturation_mask"][sat] = 1
    c["saturation_mask"][2000:2010] |= np.uint64(2)  # motor B: 10 cycles
    c["guard_mask"][4500:] = 1 << 0  # singularity guard tripped from cycle 4500
    c["state"][4500:] = 4
    c["drive_enable"][4500:] = 0
    events = [
        {"t_s": 4.5, "kind": "trip", "guard": "singularity", "reason": "margin"},
        {"t_s": 4.5, "kind": "state", "from": "tracking", "to": "faulted", "reason": "singularity: margin"},
        {"t_s": 1.0, "kind": "recorder.dropped", "dropped_total": 3, "dropped_new": 3},
    ]
    r = metrics.analyze(read_log(write_log(tmp_path / "t.mcap", c, events=events)))
    lo = r["loop"]
    assert lo["late_cycles"] == 7 and lo["missed_deadlines"] == int(missed.sum())
    assert lo["late_cycle_t_s"] == pytest.approx((late * DT).tolist())
    assert lo["period_max_us"] == pytest.approx(6.2 * DT * 1e6)
    for name, total in (("period_us", n - 1), ("latency_us", n), ("compute_us", n)):
        h = lo["histograms"][name]
        assert sum(h["counts"]) + h["above"] == total and len(h["edges_us"]) == len(h["counts"]) + 1
    a, b = r["outputs"][0], r["outputs"][1]
    assert a["saturated_cycles"] == 350 and a["saturated_s"] == pytest.approx(0.35)
    assert a["longest_saturation_s"] == pytest.approx(0.25) and a["saturated_fraction"] == pytest.approx(350 / 4500)
    assert b["saturated_cycles"] == 10 and len(r["outputs"]) == 2
    assert r["state"] == "faulted" and r["trips"] == [{"t_s": 4.5, "guard": "singularity", "reason": "margin"}]
    assert r["guards"]["tripped_at_end"] == ["singularity"] and r["guards"]["changes"][0]["t_s"] == 4.5
    assert r["states"] == {"tracking": 4500, "faulted": 500}
    assert r["recorder"]["dropped"] == 3 and [e["kind"] for e in r["events"]] == ["recorder.dropped", "trip", "state"]


def test_error_statistics_and_control_effort_have_their_known_values(tmp_path):
    n = 4000  # 4 s: whole periods of the 1 Hz and 2 Hz signals below
    c = blank_cycles(n, RATE)
    t = c["t_s"]
    c["error_rad"][:, 0] = 0.01 * np.sin(2 * np.pi * t)  # RMS 0.01/√2, max 0.01 at t = 0.25 s
    c["error_rad"][:, 1] = 0.002 + 0.004 * np.cos(2 * np.pi * 2 * t)
    c["error_rate_rad_s"][:, 0] = 0.3 * np.cos(2 * np.pi * t)
    tau = np.where(np.sin(2 * np.pi * 2 * t) >= 0, 0.4, -0.4)
    c["tau_ctrl_nm"][:, 0] = tau
    c["tau_motor_nm"][:, 0] = tau
    c["command_v"][:, 0] = tau / 0.276
    c["drive_enable"][3000:] = 0  # effort counts the driving cycles only
    c["tau_ctrl_nm"][3000:, 0] = 9.0
    r = metrics.analyze(read_log(write_log(tmp_path / "e.mcap", c)))
    j1, j2 = r["joints"]
    assert j1["rms_error_rad"] == pytest.approx(0.01 / math.sqrt(2), rel=1e-6)
    assert j1["max_error_rad"] == pytest.approx(0.01) and j1["max_error_t_s"] in (0.25, 1.25, 2.25, 3.25)
    assert j1["mean_error_rad"] == pytest.approx(0.0, abs=1e-12)
    assert j2["mean_error_rad"] == pytest.approx(0.002, rel=1e-9)
    assert j1["rms_error_rate_rad_s"] == pytest.approx(0.3 / math.sqrt(2), rel=1e-6)
    assert j1["rms_torque_nm"] == pytest.approx(0.4) and j1["max_abs_torque_nm"] == pytest.approx(0.4)
    a = r["outputs"][0]
    assert a["rms_command_v"] == pytest.approx(0.4 / 0.276) and a["max_abs_command_v"] == pytest.approx(0.4 / 0.276)
    assert a["rms_torque_nm"] == pytest.approx(0.4) and a["saturated_cycles"] == 0


def test_cycle_index_gaps_count_as_dropped_records(tmp_path):
    c = blank_cycles(3000, RATE)
    keep = np.ones(3000, dtype=bool)
    keep[[10, 11, 12, 500]] = False
    r = metrics.analyze(read_log(write_log(tmp_path / "g.mcap", c[keep])))
    assert r["recorder"]["cycle_gaps"] == 2 and r["recorder"]["missing_records"] == 4 and r["recorder"]["dropped"] == 4


# --- damaged logs -----------------------------------------------------------------------------------


def test_truncated_logs_are_analysed_up_to_the_last_complete_chunk_with_a_warning(tmp_path, capsys):
    path, c = step_log(tmp_path / "full.mcap", chunk_records=300)
    data = path.read_bytes()
    ends = chunk_ends(path)
    with open(path, "rb") as f:
        idx = sorted(make_reader(f).get_summary().chunk_indexes, key=lambda ci: ci.chunk_start_offset)
    data_end = data.rfind(b"\x0f\x04\x00\x00\x00\x00\x00\x00\x00")  # the DataEnd record (opcode 0x0F, length 4)
    cuts = [
        5,
        200,
        idx[0].chunk_start_offset + 100,
        ends[4][0],
        idx[7].chunk_start_offset + idx[7].chunk_length // 2,
        data_end + 13 + 40,
        len(data) - 5,
    ]
    for cut in cuts:
        p = tmp_path / f"cut{cut}.mcap"
        p.write_bytes(data[:cut])
        expected = max([n for end, n in ends if end <= cut], default=0)
        assert sepa_main(["analyze", str(p), "--json"]) == 0
        out, err = capsys.readouterr()
        r = json.loads(out)
        assert r["cycles"] == expected, cut
        assert r["recorder"]["truncated"] is True and r["warnings"]
        assert "warning:" in err and str(p) in err
        if cut < data_end:
            assert "truncated at byte" in err or "after a complete record but without a footer" in err
            inside = [ci for ci in idx if ci.chunk_start_offset < cut < ci.chunk_start_offset + ci.chunk_length]
            if inside:
                assert r["recorder"]["bytes_lost"] == cut - inside[0].chunk_start_offset
                assert f"the last {cut - inside[0].chunk_start_offset} bytes" in err
        else:
            assert "no records lost" in err and r["cycles"] == len(c)
        if expected:
            assert r["window"]["t_last_s"] == pytest.approx(c["t_s"][expected - 1])


# --- rotated logs -----------------------------------------------------------------------------------


def flat_values(cycles: np.ndarray) -> list[list]:
    cols = []
    for name, _, count, _ in CYCLE_FIELDS:
        a = cycles[name]
        cols += [a.tolist()] if count == 1 else [a[:, i].tolist() for i in range(count)]
    return [list(row) for row in zip(*cols)]


def test_rotated_parts_from_the_real_recorder_read_as_one_run(tmp_path, capsys):
    _, c = step_log(tmp_path / "ref.mcap")
    rec = Recorder(
        RecorderParams(directory=str(tmp_path), rotate_s=1.0, min_free_bytes=0, chunk_bytes=16384),
        "rot.mcap",
        lockstep=True,
        rate_hz=RATE,
    )
    rec.start()
    assert rec.put_event(0.0, "state", **{"from": "starting", "to": "tracking", "reason": "test"})
    for v in flat_values(c):
        assert len(v) == CYCLE_N_VALUES
        rec.put_cycle(v)
    result = rec.close()
    assert len(result.parts) == 5 and result.dropped == 0
    whole = metrics.analyze(read_log(tmp_path / "ref.mcap"))
    shuffled = list(result.parts)
    random.Random(4).shuffle(shuffled)
    log, notes = load_run(shuffled, progress=False)
    parts = metrics.analyze(log)
    assert parts["log_parts"] == [str(p) for p in result.parts] and parts["cycles"] == len(c)
    for key in ("joints", "steps", "loop", "outputs"):
        assert parts[key] == whole[key], key
    # a first part alone brings its later parts in
    assert sepa_main(["analyze", str(result.parts[0]), "--json"]) == 0
    out, err = capsys.readouterr()
    assert json.loads(out)["cycles"] == len(c) and "first of 5 parts" in err
    # parts of different runs are refused
    other = write_log(tmp_path / "other.mcap", blank_cycles(10))
    with pytest.raises(UsageError, match="different runs"):
        run_parts([result.parts[0], other])


# --- the run summary, the report, the plots ---------------------------------------------------------


@pytest.fixture(scope="module")
def default_run(tmp_path_factory):
    """The default configuration (simulated rig, computed torque, medium sine), 5 s lockstep."""
    d = tmp_path_factory.mktemp("default")
    loaded = load_config(None, ["sim.time_base=lockstep"])
    res = run_task(loaded, log_path=d / "default.mcap", duration_s=5.0)
    return d, res.summary


def test_analysis_is_a_superset_of_the_run_summary_and_agrees_with_it(default_run):
    d, summary = default_run
    r = metrics.analyze(read_log(d / "default.mcap"))
    for key, value in summary.items():
        if key in ("joints", "recorder", "loop"):
            for k, v in value.items() if isinstance(value, dict) else []:
                assert r[key][k] == v, (key, k)
            if key == "joints":
                for mine, theirs in zip(r["joints"], value):
                    assert {k: mine[k] for k in theirs} == theirs
        else:
            assert r[key] == value, key
    assert r["controller"] == "computed-torque" and len(r["outputs"]) == 2


def test_step_run_summary_and_detected_steps_agree(tmp_path):
    loaded = load_config(
        Path("config/rig-steps-phase-plane-pd.toml"), ["sim.time_base=lockstep", "loop.duration_s=3.0"]
    )
    res = run_task(loaded, log_path=tmp_path / "steps.mcap", duration_s=3.0)
    r = metrics.analyze(read_log(tmp_path / "steps.mcap"))
    expected = [s for s in res.summary["steps"] if s["t_s"] < 3.0]
    assert expected, "the config steps within 3 s"
    assert [{k: s[k] for k in expected[0]} for s in r["steps"]] == expected


def _png_from_html(html: str, fig_id: str) -> bytes:
    m = re.search(rf'<figure id="fig-{re.escape(fig_id)}"><img alt="[^"]*" src="data:image/png;base64,([^"]+)"', html)
    assert m, f"figure {fig_id} missing"
    return base64.b64decode(m.group(1))


def test_html_report_of_the_default_run_holds_every_plot_and_is_self_contained(default_run, capsys):
    import matplotlib.image as mpimg

    d, _ = default_run
    html_path, png_path = d / "report.html", d / "main.png"
    assert sepa_main(["analyze", str(d / "default.mcap"), "--report", str(html_path), "--plot", str(png_path)]) == 0
    capsys.readouterr()
    html = html_path.read_text()
    assert "<script" not in html and 'src="http' not in html and "<link" not in html
    for fig_id, _ in report.RUN_FIGURES:
        png = _png_from_html(html, fig_id)
        img = mpimg.imread(io.BytesIO(png))
        assert img.shape[0] > 250 and img.shape[1] > 700, fig_id
        assert float(np.std(img[..., :3])) > 0.02, f"{fig_id} looks blank"
        (d / f"report-{fig_id}.png").write_bytes(png)
    main = mpimg.imread(io.BytesIO(png_path.read_bytes()))
    assert main.shape[0] > 700 and float(np.std(main[..., :3])) > 0.02
    for text in ("Tracking", "Loop timing", "Late cycles", "computed-torque", "tracking → stopping"):
        assert text in html


def test_plots_handle_an_empty_window_and_long_logs(tmp_path):
    from sepa.analysis import plots

    c = blank_cycles(200000, RATE)
    c["q_raw_rad"][:, 0] = np.sin(c["t_s"])
    c["q_raw_rad"][123456, 0] = 5.0  # a one-sample spike must survive the envelope
    t2, y2 = plots.envelope(c["t_s"], c["q_raw_rad"][:, 0])
    assert len(t2) <= plots.MAX_POINTS + 2 and float(y2.max()) == 5.0
    r = metrics.analyze(read_log(write_log(tmp_path / "e.mcap", c)), 1000.0, 2000.0)
    assert r["cycles"] == 0
    figs = report.run_figures(c[:0], r)
    assert set(figs) == {fid for fid, _ in report.RUN_FIGURES}
    assert all(len(plots.png_bytes(f)) > 1000 for f in figs.values())


# --- compare -------------------------------------------------------------------------------------


def test_compare_puts_runs_side_by_side(tmp_path, capsys):
    p1, _ = step_log(tmp_path / "a.mcap")
    c = blank_cycles(2000, 100.0)
    c["error_rad"][:, 0] = 0.01
    p2 = write_log(tmp_path / "b.mcap", c, rate_hz=100.0)
    res = compare([read_log(p1), read_log(p2)], run_labels([p1, p2]))
    assert res["labels"] == ["a", "b"]
    assert res["table"]["rate, Hz"] == [1000.0, 100.0] and res["table"]["steps"] == [2, 0]
    assert res["table"]["joint 1 RMS error, rad"][1] == pytest.approx(0.01)
    assert res["table"]["max overshoot, %"][1] is None
    text = format_table(res)
    assert text.splitlines()[0].split() == ["a", "b"] and "max settling time, s" in text
    html = tmp_path / "c.html"
    assert sepa_main(["compare", str(p1), str(p2), "--report", str(html), "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["labels"] == ["a", "b"] and len(out["runs"]) == 2
    for fid in ("compare-tracking", "compare-commands", "compare-phase", "compare-timing"):
        assert len(_png_from_html(html.read_text(), fid)) > 1000
    assert run_labels([Path("x/run.mcap"), Path("y/run.mcap")]) == ["run #1", "run #2"]
    assert sepa_main(["compare", str(p1)]) == 2


# --- export ---------------------------------------------------------------------------------------


def test_export_csv_flattens_arrays_and_round_trips_exactly(tmp_path, capsys):
    path, c = step_log(tmp_path / "s.mcap")
    c["volts_in"][:, 3] = np.random.default_rng(5).standard_normal(len(c)) / 3.0
    write_log(path, c)
    out = tmp_path / "s.csv"
    assert sepa_main(["export", str(path), "--csv", str(out), "--from", "0.5", "--to", "0.6"]) == 0
    capsys.readouterr()
    cols = csv_columns()
    assert cols[:5] == ["cycle", "t_s", "ref_t_s", "volts_in_0", "volts_in_1"] and "tau_motor_nm_2" in cols
    assert len(cols) == CYCLE_N_VALUES
    back = read_csv(out)
    sel = c[(c["t_s"] >= 0.5) & (c["t_s"] <= 0.6)]
    assert len(back["t_s"]) == len(sel) == 101
    for name, (_start, count) in CYCLE_OFFSETS.items():
        for i in range(count):
            col = name if count == 1 else f"{name}_{i}"
            want = sel[name] if count == 1 else sel[name][:, i]
            assert np.array_equal(back[col], want.astype(float)), col
    buf = io.StringIO()
    from sepa.analysis.export import write_csv

    assert write_csv(c[:3], buf) == 3 and buf.getvalue().count("\n") == 4


# --- CLI errors, JSON, progress, Foxglove layout ----------------------------------------------------


def test_cli_refuses_bad_arguments_with_the_offending_one_named(tmp_path, capsys):
    path, _ = step_log(tmp_path / "s.mcap")
    assert sepa_main(["analyze", str(tmp_path / "nope.mcap")]) == 2
    assert "nope.mcap: no such file" in capsys.readouterr().err
    assert sepa_main(["analyze", str(path), "--from", "3", "--to", "1"]) == 2
    assert "--from 3 s is after --to 1 s" in capsys.readouterr().err
    assert sepa_main(["analyze", str(path), "--report", str(tmp_path / "r.txt")]) == 2
    assert "--report" in capsys.readouterr().err
    bad = tmp_path / "bad.mcap"
    bad.write_bytes(b"not an mcap file at all")
    assert sepa_main(["analyze", str(bad)]) == 1
    assert "not an MCAP file" in capsys.readouterr().err


def test_json_output_has_no_nan():
    assert json.loads(to_json({"a": float("nan"), "b": [1.0, float("inf")], "c": np.float64(2.5)})) == {
        "a": None,
        "b": [1.0, None],
        "c": 2.5,
    }


def test_progress_bar_draws_only_on_a_terminal(monkeypatch):
    class Tty(io.StringIO):
        def isatty(self):
            return True

    assert not progress.enabled(io.StringIO()) and progress.enabled(Tty())
    monkeypatch.setattr(progress, "SHOW_AFTER_S", 0.0)
    tty = Tty()
    with progress.Progress("metrics", total=4, stream=tty) as bar:
        bar.set(2)
    assert "metrics" in tty.getvalue() and "%" in tty.getvalue() and tty.getvalue().endswith("\n")
    quiet = io.StringIO()
    with progress.Progress("metrics", total=4, stream=quiet) as bar:
        bar.set(2)
    assert quiet.getvalue() == ""


def test_foxglove_layout_refers_to_real_fields_and_panels():
    doc = json.loads(Path("foxglove/sepa-layout.json").read_text())
    panels = set(doc["configById"])
    used = set()

    def walk(node):
        if isinstance(node, str):
            used.add(node)
        else:
            walk(node["first"])
            walk(node["second"])

    walk(doc["layout"])
    assert used == panels
    counts = {name: count for name, _, count, _ in CYCLE_FIELDS}
    paths = []
    for cfg in doc["configById"].values():
        paths += [p["value"] for p in cfg.get("paths", [])]
        if "xAxisPath" in cfg:
            paths.append(cfg["xAxisPath"]["value"])
        if "topicPath" in cfg:
            assert cfg["topicPath"] in ("/sepa/events", "/sepa/status")
    assert len(paths) > 20
    for p in paths:
        m = re.fullmatch(r"/sepa/cycle\.(\w+)(?:\[(\d+)\])?", p)
        assert m, p
        name, index = m.group(1), m.group(2)
        assert name in counts, p
        assert (index is None) == (counts[name] == 1) and (index is None or int(index) < counts[name]), p
