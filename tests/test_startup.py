"""The start-up record of a run (the ``startup`` event) and docs/PERFORMANCE.md's generator.

No timing is asserted: the event's times are checked for what they mean (when they were taken,
what they add up to), and the generator for what it shows of given figures.
"""

from __future__ import annotations

import time

import pytest

from bench import performance
from sepa.config import load_config
from sepa.recorder import read_log
from sepa.run import STARTUP_EVENT, build_runtime, process_age_s, run_task


def test_a_lockstep_run_records_when_it_was_ready(tmp_path):
    before = time.time_ns()
    result = run_task(load_config(None, ["sim.time_base=lockstep"]), log_path=tmp_path / "a.mcap", duration_s=0.05)
    after = time.time_ns()
    log = read_log(tmp_path / "a.mcap")
    (event,) = log.events_of(STARTUP_EVENT)
    assert before < int(event["wall_time_ns"]) < after
    assert event["t_s"] == 0.0
    phases = event["phases_s"]
    assert list(phases) == ["build", "between", "recorder", "driver", "motion", "event"]  # no realtime step
    assert all(v >= 0 for v in phases.values())
    assert event["process_age_s"] >= event["process_age_at_build_s"] > 0
    assert result.summary["cycles"] > 0


def test_a_real_time_start_records_its_realtime_step(tmp_path):
    overrides = ["loop.realtime.fifo_priority=0", "loop.realtime.lock_memory=false"]
    rt = build_runtime(load_config(None, overrides), log_path=tmp_path / "b.mcap", duration_s=0.01)
    rt.start()
    result = rt.finish()
    (event,) = read_log(result.parts).events_of(STARTUP_EVENT)
    assert "realtime" in event["phases_s"]


def test_process_age_counts_from_this_process_start():
    age = process_age_s()
    assert age is not None and age > 0
    time.sleep(0.05)
    assert process_age_s() >= age


# --- docs/PERFORMANCE.md ------------------------------------------------------------------------


def _results(**over) -> dict:
    res = {
        "machine": {
            "cpu": "Test CPU",
            "cpus": 2,
            "kernel": "6.0",
            "python": "3.11.7",
            "time_utc": "2026-01-01T00:00:00Z",
        },
        "argv": [],
        "quick": False,
        "sections": {
            "controllers": {"laws": {"computed-torque": {"cycle": {"compute_p50_us": 20.0, "compute_p99_us": 55.0}}}},
            "lockstep": {
                "whole_cycle": {"p50_us": 24.0, "p99_us": 61.0, "compute_p50_us": 20.0, "compute_p99_us": 55.0}
            },
            "latency": {
                "sepa": {"p50_us": 8.0, "p99_us": 30.0, "compute_p50_us": 40.0, "compute_p99_us": 90.0},
                "cyclictest": None,
                "cyclictest_status": "cyclictest is not installed and installing rt-tests needs root",
            },
        },
        "external": {
            "cli_bench": {
                "status": "ok",
                "figures": {"status_daemon": {"median_s": 0.1, "x_bare": 4.0}, "bare": {"median_s": 0.025}},
            },
            "startup_bench": {
                "status": "ok",
                "figures": {
                    "n": 9,
                    "figures": {
                        "bare_first_statement": {"median_s": 0.02},
                        "run_first_cycle": {"median_s": 0.61, "x_bare": 30.5, "command": "sepa run --duration 0.01"},
                    },
                    "phases_s": {"run": {"before the runtime": 0.4, "recorder": 0.1}},
                },
            },
            "analysis_bench": {"status": "failed", "return": "ValueError: boom", "figures": None},
        },
        "errors": {},
        "baseline": {
            "ref": "v0.1",
            "commit": "0123456789abcdef",
            "subject": "the last release",
            "whole_command": "sepa run --lockstep --duration 60 --json",
            "new": {
                "compute_p50_us": 21.0,
                "compute_p99_us": 50.0,
                "whole_run_x_real_time": 31.0,
                "whole_run_wall_s": 1.9,
            },
            "old": {
                "compute_p50_us": 60.0,
                "compute_p99_us": 300.0,
                "whole_run_x_real_time": 9.0,
                "whole_run_wall_s": 6.7,
            },
        },
        "load_average_at_start": "1.00/1.00/1.00",
    }
    res.update(over)
    return res


def _row(doc: str, text: str) -> str:
    (line,) = [ln for ln in doc.splitlines() if ln.startswith("| ") and text in ln]
    return line


def test_the_document_shows_each_goal_met_or_not_with_its_peer():
    doc = performance.render(_results())
    assert "do not edit" in doc and "Test CPU, 2 CPUs" in doc and "1.00/1.00/1.00" in doc
    assert "| yes |" in _row(doc, "`sepa status --json` against a running daemon")
    run = _row(doc, "`sepa run` (embedded default, real time)")
    assert "610 ms" in run and "| **no** |" in run and "20 ms" in run  # the bare interpreter beside it
    assert "| yes |" in _row(doc, "whole cycle incl. simulated driver and record packing, p50")
    assert "| **no** |" in _row(doc, "whole cycle incl. simulated driver and record packing, p99")
    p50 = _row(doc, "record packing, p50")
    assert "24.0 µs (the log's compute_s: 20.0 µs)" in p50
    assert "previous release v0.1 (0123456789): 60.0 µs" in p50
    assert "| yes |" in _row(doc, "× real time") and "9.0×" in _row(doc, "× real time")
    assert "| yes |" in _row(doc, "real-time cycle compute")
    assert "| before the runtime | recorder |" in doc and "| 400 | 100 |" in doc


def test_what_a_run_did_not_measure_is_said_never_made_up():
    res = _results(sections={}, baseline=None, baseline_error="RuntimeError: no such ref")
    res["errors"] = {"latency": "OSError: nope"}
    doc = performance.render(res)
    assert "section lockstep was not run" in _row(doc, "record packing, p50")
    assert "section latency failed: OSError: nope" in _row(doc, "real-time cycle compute")
    assert "RuntimeError: no such ref" in _row(doc, "× real time")
    assert "bench/analysis_bench.py: failed (ValueError: boom)" in _row(doc, "`sepa analyze --json`")
    assert "## Failures in this run" in doc


def test_an_unavailable_cyclictest_is_named():
    doc = performance.render(_results())
    assert "cyclictest not available in this run: cyclictest is not installed" in _row(
        doc, "wake-up latency of the 1 kHz loop (SCHED_FIFO 80, mlockall), p99"
    )


def test_another_benchs_goals_get_a_table():
    res = _results()
    res["external"]["live_bench"] = {
        "status": "ok",
        "figures": {"goals": [{"figure": "live latency p99", "goal": "≤ 5 ms", "measured": "3 ms", "met": "yes"}]},
    }
    doc = performance.render(res)
    assert "### bench/live_bench.py" in doc and "| live latency p99 | ≤ 5 ms | 3 ms | yes |" in doc


@pytest.mark.parametrize("quick", [True, False])
def test_a_quick_run_is_marked_as_not_of_record(quick):
    doc = performance.render(_results(quick=quick))
    assert ("not the figures of record" in doc) is quick


@pytest.mark.parametrize("load,marked", [("0.40/0.3/0.2", False), ("5.54/5.90/4.72", True)])
def test_a_run_on_a_loaded_machine_is_marked(load, marked):
    doc = performance.render(_results(load_average_at_start=load))
    assert ("Measured on a loaded machine" in doc) is marked
