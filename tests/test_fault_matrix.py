"""A short subset of the fault matrix (bench/faults.py, `make faults`): its fast lockstep rows.

Each row runs the real loop on the seeded simulated rig in lockstep with the real recorder and
reads the real MCAP log back; the row passes when the expected guard tripped, the safe state
was written in the detecting cycle and stayed, and the log holds every cycle the loop ran. The
whole matrix, with its real-time and multi-process rows, runs in `make faults`.
"""

from __future__ import annotations

import sys

import pytest
from _loop_helpers import REPO

if str(REPO) not in sys.path:  # bench/ is a folder of the checkout, not an installed package
    sys.path.insert(0, str(REPO))

from bench import faults  # noqa: E402

FAST = {s.name: s for s in faults.fast_scenarios()}
#: fast rows that show a defect today (the row fails in docs/RELIABILITY.md too); strict: a fix flips it
KNOWN_DEFECTS: dict[str, str] = {}


def test_the_matrix_covers_what_the_issue_lists():
    all_rows = faults.scenarios()
    names = [s.name for s in all_rows]
    assert len(names) >= 25 and len(set(names)) == len(names)
    groups = {s.group for s in all_rows}
    assert groups == {"sim", "recorder", "process", "commands", "config", "ad512", "canbridge"}
    kinds = " ".join(s.injected for s in all_rows)
    for kind in (
        "stale",
        "open_wiper",
        "open_tach",
        "noise_burst",
        "read_timeout",
        "write_timeout",
        "disturbance",
        "payload",
        "output_reversed",
        "output_dead",
        "SIGSTOP",
        "SIGTERM",
        "SIGKILL",
        "ENOSPC",
    ):
        assert kind in kinds, kind
    assert 5 <= len(FAST) <= 8


@pytest.mark.parametrize("name", sorted(FAST))
def test_a_fast_row_passes(tmp_path, name):
    row = faults.run_scenario(faults.Ctx(tmp_path), FAST[name])
    if name in KNOWN_DEFECTS:
        assert row.detected and row.safe_cycle == 0, row  # the outputs are safe all the same
        assert not row.passed, f"{name} passes now: remove it from KNOWN_DEFECTS"
        return
    assert row.passed, row
    assert row.detected and row.detect_cycles is not None and row.detect_cycles >= 0
    assert row.safe_cycle == 0 and row.records == row.cycles_run > 0
    assert row.reason


def test_a_row_fails_when_another_guard_trips(tmp_path):
    # an open wiper trips the sensor guard; a scenario expecting a joint-limit trip must not pass
    sc = faults.Scenario(
        "wrong expectation",
        "sim",
        "open wiper",
        "joint_limit trips",
        faults.sim_fault(faults._spec("open_wiper", channel=0, rail="high"), ("joint_limit",)),
    )
    row = faults.run_scenario(faults.Ctx(tmp_path), sc)
    assert row.detected and not row.passed
    assert "tripped sensor, expected joint_limit" in row.note


def test_the_report_has_a_row_per_scenario_and_names_the_failing_ones():
    rows = [
        faults.Row(
            "a",
            "sim",
            "x",
            "y",
            detected=True,
            detect_cycles=3,
            safe_cycle=0,
            reason="sensor: r",
            records=10,
            cycles_run=10,
            state="faulted",
            passed=True,
        ),
        faults.Row("b|c", "config", "x", "y", detected=False, passed=False, note="why"),
    ]
    text = faults.report(
        rows,
        {
            "command": "SEPA_FUZZ_EXAMPLES=1 pytest",
            "rc": 5,
            "wall_s": 0.1,
            "tests": [],
            "summary": "no fuzz tests found",
        },
        {
            "time_utc": "t",
            "hostname": "h",
            "cpu": "c",
            "cpus": 2,
            "kernel": "k",
            "implementation": "CPython",
            "python": "3",
            "euid": 0,
        },
        "make faults",
        1.0,
    )
    assert "**1 of 2 scenarios pass.** Failing: b|c." in text
    table = [ln for ln in text.splitlines() if ln.startswith("| ") and ln[2].isdigit()]
    assert len(table) == 2 and "**FAIL**" in table[1] and "b\\|c" in table[1] and "10/10" in table[0]
    assert "no fuzz tests found" in text and "Written by `make faults`" in text
