"""MCAP log times are wall-clock Unix ns (the run's start + the loop time); the loop time stays a
field of every record, and every reader (read_log, salvage, the synthetic-log helper) takes the loop
time from that field. Logs of log_schema_version 1 (log time = loop time) still read.

The files are checked with the mcap library's own reader (its summary statistics are what
``mcap info`` prints). Lockstep recordings pin their start wall time, so they are deterministic.
"""

from __future__ import annotations

import json
from datetime import datetime, timezone
from pathlib import Path

import numpy as np
from mcap.reader import make_reader

from sepa import LOG_SCHEMA_VERSION
from sepa.analysis.synth import blank_cycles, write_log
from sepa.record_layout import CYCLE_FIELDS, CYCLE_N_VALUES, CYCLE_OFFSETS
from sepa.recorder.channels import WALL_CLOCK_LOG_TIMES_SINCE, log_time_base_ns
from sepa.recorder.params import RecorderParams
from sepa.recorder.reader import read_log
from sepa.recorder.recorder import Recorder
from sepa.recorder.salvage import salvage

#: 2026-12-18T06:00:00Z, Unix ns
WALL0_NS = int(datetime(2026, 12, 18, 6, 0, tzinfo=timezone.utc).timestamp()) * 1_000_000_000
T_SLOT = CYCLE_OFFSETS["t_s"][0]
UINT_SLOTS = [CYCLE_OFFSETS[name][0] for name, typ, _, _ in CYCLE_FIELDS if typ == "uint64"]


def _record(tmp_path: Path, name: str, n: int = 2500, wall_ns: int = WALL0_NS) -> Path:
    """n cycles at 1 kHz (lockstep) with two events and three status messages; returns the file."""
    rec = Recorder(
        RecorderParams(directory=str(tmp_path), min_free_bytes=0, chunk_bytes=16384),
        name,
        lockstep=True,
        rate_hz=1000.0,
    )
    rec.start(wall_time_ns=wall_ns)
    for k in range(n):
        t = k / 1000.0
        if k == 500:
            rec.put_event(t, "state", **{"from": "idle", "to": "tracking", "reason": "test"})
        if k == 1500:
            rec.put_event(t, "warning", message="a warning")
        if k % 1000 == 0:
            rec.put_status(t, {"state": "tracking", "cycles": k})
        v: list = [0.0] * CYCLE_N_VALUES
        for slot in UINT_SLOTS:
            v[slot] = 0
        v[0] = k
        v[T_SLOT] = t
        rec.put_cycle(v)
    result = rec.close()
    assert result.errors == [] and result.records == n
    return result.parts[0]


def _messages(path: Path):
    with open(path, "rb") as f:
        return [(c.topic, m) for _, c, m in make_reader(f).iter_messages(log_time_order=False)]


def test_log_times_are_the_wall_clock_start_plus_the_loop_time(tmp_path):
    path = _record(tmp_path, "run.mcap")
    msgs = _messages(path)
    cyc = [m for topic, m in msgs if topic == "/sepa/cycle"]
    loop_ns = np.arange(len(cyc), dtype=np.int64) * 1_000_000
    assert np.array_equal([m.log_time for m in cyc], WALL0_NS + loop_ns)
    assert all(m.publish_time == m.log_time for m in cyc)
    for topic in ("/sepa/events", "/sepa/status"):
        got = [(m.log_time, json.loads(m.data)["t_s"]) for t, m in msgs if t == topic]
        assert got, topic
        for log_time, t_s in got:  # the loop time stays the message's own field
            assert log_time == WALL0_NS + round(t_s * 1e9)
    # the summary statistics (`mcap info`'s start and end) are wall-clock dates of the run
    with open(path, "rb") as f:
        stats = make_reader(f).get_summary().statistics
    start = datetime.fromtimestamp(stats.message_start_time / 1e9, tz=timezone.utc)
    end = datetime.fromtimestamp(stats.message_end_time / 1e9, tz=timezone.utc)
    assert start == datetime(2026, 12, 18, 6, 0, tzinfo=timezone.utc)
    assert (end - start).total_seconds() == 2.499

    # read_log gives the loop time, never the wall clock
    log = read_log(path)
    assert log.metadata["sepa"]["log_schema_version"] == str(LOG_SCHEMA_VERSION) == "2"
    assert log.start_wall_time_ns == WALL0_NS
    assert np.array_equal(log.cycles["t_s"], loop_ns / 1e9)
    assert [(e["kind"], e["t_s"]) for e in log.events] == [("state", 0.5), ("warning", 1.5)]
    assert [s["t_s"] for s in log.status] == [0.0, 1.0, 2.0]
    assert not any("log_schema_version" in w for w in log.warnings)


def test_lockstep_logs_with_the_same_start_wall_time_have_the_same_log_times(tmp_path):
    def by_topic(path):  # the two rings interleave in the file as the writer drains them: per topic
        out: dict[str, list] = {}
        for t, m in _messages(path):
            out.setdefault(t, []).append((m.log_time, m.data))
        return out

    a = by_topic(_record(tmp_path, "a.mcap", n=1200))
    b = by_topic(_record(tmp_path, "b.mcap", n=1200))
    assert a == b and set(a) == {"/sepa/cycle", "/sepa/events", "/sepa/status"}
    c = by_topic(_record(tmp_path, "c.mcap", n=1200, wall_ns=WALL0_NS + 5_000_000_000))
    assert c == {t: [(lt + 5_000_000_000, d) for lt, d in ms] for t, ms in a.items()}


def test_salvage_of_a_cut_wall_clock_log_reports_the_loop_time(tmp_path):
    path = _record(tmp_path, "run.mcap", n=5000)
    data = path.read_bytes()
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[: len(data) * 2 // 3])
    report = salvage(cut, tmp_path / "fixed.mcap")
    assert 0 < report.cycles_recovered < 5000
    assert report.last_t_s == (report.cycles_recovered - 1) / 1000.0  # loop time, not ~1.8e9 s
    fixed = read_log(tmp_path / "fixed.mcap")
    assert fixed.cycles["t_s"][-1] == report.last_t_s
    with open(tmp_path / "fixed.mcap", "rb") as f:
        stats = make_reader(f).get_summary().statistics
    assert stats.message_start_time == WALL0_NS  # the salvaged summary keeps the wall-clock times


def test_synthetic_logs_are_written_with_wall_clock_log_times(tmp_path):
    cycles = blank_cycles(3000)
    path = write_log(
        tmp_path / "s.mcap",
        cycles,
        events=[{"t_s": 1.0, "kind": "warning", "message": "m"}],
        start_wall_time_ns=WALL0_NS,
    )
    msgs = _messages(path)
    cyc = [m.log_time for t, m in msgs if t == "/sepa/cycle"]
    assert cyc[0] == WALL0_NS and cyc[-1] == WALL0_NS + 2_999_000_000
    assert [m.log_time for t, m in msgs if t == "/sepa/events"] == [WALL0_NS + 1_000_000_000]
    log = read_log(path)
    assert log.events[0]["t_s"] == 1.0 and log.cycles["t_s"][-1] == 2.999


def test_old_logs_whose_log_time_is_the_loop_time_still_read(tmp_path):
    cycles = blank_cycles(3000)
    # one event lacks its t_s field: its loop time comes from the log time, per version
    events = [{"t_s": 0.25, "kind": "warning", "message": "has t_s"}]
    old = write_log(tmp_path / "v1.mcap", cycles, events=events, log_schema_version=1, start_wall_time_ns=WALL0_NS)
    new = write_log(tmp_path / "v2.mcap", cycles, events=events, start_wall_time_ns=WALL0_NS)
    old_times = [m.log_time for t, m in _messages(old) if t == "/sepa/cycle"]
    assert old_times[:3] == [0, 1_000_000, 2_000_000]  # how sepa wrote logs before version 2
    for path in (old, new):
        log = read_log(path)
        assert not any("log_schema_version" in w for w in log.warnings), log.warnings
        assert log.cycles["t_s"][-1] == 2.999
        assert log.events[0]["t_s"] == 0.25


def test_a_json_message_without_t_s_gets_its_loop_time_from_the_log_time(tmp_path, monkeypatch):
    from sepa.analysis import synth

    orig = synth._json_message

    def without_t_s(channel, seq, msg, base_ns):
        m = orig(channel, seq, msg, base_ns)
        body = json.loads(m.data)
        del body["t_s"]
        m.data = json.dumps(body).encode()
        return m

    monkeypatch.setattr(synth, "_json_message", without_t_s)
    for version in (1, 2):
        path = write_log(
            tmp_path / f"v{version}.mcap",
            blank_cycles(2000),
            events=[{"t_s": 1.5, "kind": "warning", "message": "no t_s"}],
            log_schema_version=version,
            start_wall_time_ns=WALL0_NS,
        )
        assert [json.loads(m.data) for t, m in _messages(path) if t == "/sepa/events"] == [
            {"kind": "warning", "message": "no t_s"}
        ]
        assert read_log(path).events == [{"kind": "warning", "message": "no t_s", "t_s": 1.5}], version


def test_log_time_base_by_version():
    assert WALL_CLOCK_LOG_TIMES_SINCE == LOG_SCHEMA_VERSION
    assert log_time_base_ns({"log_schema_version": "1", "start_wall_time_ns": str(WALL0_NS)}) == 0
    assert log_time_base_ns({"log_schema_version": "2", "start_wall_time_ns": str(WALL0_NS)}) == WALL0_NS
    assert log_time_base_ns({"log_schema_version": "2", "start_wall_time_ns": "garbled"}) == 0
    assert log_time_base_ns({}) == 0
