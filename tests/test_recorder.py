"""Tests of sepa.recorder: MCAP round trip, back-pressure and drops, rotation, retention,
disk full, parent/writer death, truncated logs and salvage.

Every log is checked through the mcap library's own reader (``mcap.reader.make_reader``) as well
as through ``read_log``. Records carry seeded random values; their bytes must come back exactly.
Nothing here asserts timing: where a test needs the writer held up it stops it with SIGSTOP and
waits for the kernel to report it stopped.
"""

from __future__ import annotations

import json
import os
import random
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import numpy as np
import pytest
from mcap.reader import make_reader
from pydantic import ValidationError

from sepa import LOG_SCHEMA_VERSION, __version__
from sepa.cli import log as recorder_cli
from sepa.record_layout import (
    CYCLE_DTYPE,
    CYCLE_FIELDS,
    CYCLE_N_VALUES,
    CYCLE_OFFSETS,
    CYCLE_SCHEMA_NAME,
    CYCLE_SCHEMA_TEXT,
    decode_cycles,
    encode_cycle,
)
from sepa.recorder.params import RecorderParams
from sepa.recorder.reader import LogReadError, find_parts, read_log
from sepa.recorder.recorder import Recorder, RecorderError
from sepa.recorder.salvage import SalvageError, salvage
from sepa.recorder.writer import FAULT_ENV, FAULT_LOW_FREE_ENV

SEED = 20240611
DT_S = 0.001
UINT_SLOTS = [CYCLE_OFFSETS[name][0] for name, typ, _, _ in CYCLE_FIELDS if typ == "uint64"]
T_SLOT = CYCLE_OFFSETS["t_s"][0]
CONFIG_TOML = 'schema_version = 1\n[loop]\nrate_hz = 1000.0\n'


def make_values(n: int, seed: int = SEED, start: int = 0) -> list[list]:
    """n flat cycle-value lists: random floats, cycle = index, t_s = index * DT_S, uint fields ints."""
    rng = np.random.default_rng(seed)
    floats = rng.standard_normal((n, CYCLE_N_VALUES)).tolist()
    ints = rng.integers(0, 2**63, (n, len(UINT_SLOTS)), dtype=np.int64).tolist()
    out = []
    for k in range(n):
        v = floats[k]
        for j, slot in enumerate(UINT_SLOTS):
            v[slot] = ints[k][j]
        i = start + k
        v[0] = i
        v[T_SLOT] = i * DT_S
        out.append(v)
    return out


def expected_cycles(values: list[list]) -> np.ndarray:
    return decode_cycles(b"".join(encode_cycle(v) for v in values))


def params(tmp_path: Path, **kw) -> RecorderParams:
    kw.setdefault("min_free_bytes", 0)
    return RecorderParams(directory=str(tmp_path), **kw)


def record(tmp_path, values, *, lockstep=True, name="run.mcap", events=(), status=(), **kw):
    """Record values (plus events (t, kind, fields) and status (t, dict)) and close."""
    rec = Recorder(
        params(tmp_path, **kw),
        name,
        lockstep=lockstep,
        metadata={"robot": "rig", "sepa.config": '{"loop": {"rate_hz": 1000.0}}'},
        config_text=CONFIG_TOML,
        config_name="rig.toml",
        rate_hz=1000.0,
    )
    rec.start(wall_time_ns=1_700_000_000_000_000_000)
    ev = sorted(events, key=lambda e: e[0])
    st = sorted(status, key=lambda s: s[0])
    for v in values:
        t = v[T_SLOT]
        while ev and ev[0][0] <= t:
            te, kind, fields = ev.pop(0)
            assert rec.put_event(te, kind, **fields)
        while st and st[0][0] <= t:
            ts, d = st.pop(0)
            assert rec.put_status(ts, d)
        rec.put_cycle(v)
    result = rec.close()
    return rec, result


def mcap_messages(path: Path):
    """All (schema, channel, message) of a file through the mcap library, in file order."""
    with open(path, "rb") as f:
        reader = make_reader(f, validate_crcs=True)
        return list(reader.iter_messages(log_time_order=False))


def mcap_summary(path: Path):
    with open(path, "rb") as f:
        return make_reader(f).get_summary()


def cycles_via_mcap(path: Path) -> np.ndarray:
    payload = b"".join(m.data for _, c, m in mcap_messages(path) if c.topic == "/sepa/cycle")
    return decode_cycles(payload)


def wait_for(cond, timeout_s=30.0, what="condition"):
    deadline = time.monotonic() + timeout_s
    while not cond():
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out waiting for {what}")
        time.sleep(0.005)


def proc_state(pid: int) -> str | None:
    """Kernel state letter of a process (R, S, T, Z ...) or None once it is gone."""
    try:
        with open(f"/proc/{pid}/stat") as f:
            return f.read().rsplit(")", 1)[1].split()[0]
    except (FileNotFoundError, ProcessLookupError):
        return None


# -- round trip ---------------------------------------------------------------------------------


def test_round_trip_through_mcap_library_and_read_log(tmp_path):
    values = make_values(3000)
    events = [
        (0.5, "state", {"from": "idle", "to": "run"}),
        (1.25, "trip", {"guard": "singularity", "reason": "margin 0.01 < 0.05"}),
        (2.0, "command", {"command": "hold", "uid": 1000, "pid": 4242}),
    ]
    status = [(float(t), {"state": "run", "late_cycles": t * 3}) for t in (0.0, 1.0, 2.0)]
    rec, result = record(tmp_path, values, events=events, status=status)
    assert result.errors == []
    assert result.records == 3000 and result.dropped == 0
    assert result.events == 3 and result.status == 3
    assert result.parts == [tmp_path / "run.mcap"]
    path = result.parts[0]
    want = expected_cycles(values)

    # -- the mcap library's view ---
    msgs = mcap_messages(path)
    cyc = [(s, c, m) for s, c, m in msgs if c.topic == "/sepa/cycle"]
    assert len(cyc) == 3000
    schema, channel, _ = cyc[0]
    assert schema.encoding == "ros2msg" and schema.name == CYCLE_SCHEMA_NAME
    assert schema.data.decode() == CYCLE_SCHEMA_TEXT
    assert channel.message_encoding == "cdr"
    got = decode_cycles(b"".join(m.data for _, _, m in cyc))
    assert got.tobytes() == want.tobytes()
    assert all(m.data[:4] == b"\x00\x01\x00\x00" for _, _, m in cyc[:10])
    log_times = np.array([m.log_time for _, _, m in cyc])
    # log times are wall clock: the run's start (pinned above) + the loop time (log_schema_version 2)
    assert np.array_equal(log_times, 1_700_000_000_000_000_000 + np.round(want["t_s"] * 1e9).astype(np.int64))
    assert all(m.publish_time == m.log_time for _, _, m in cyc[:100])
    ev = [(s, c, m) for s, c, m in msgs if c.topic == "/sepa/events"]
    assert [json.loads(m.data)["kind"] for _, _, m in ev] == ["state", "trip", "command"]
    s_ev = ev[0][0]
    assert s_ev.encoding == "jsonschema" and ev[0][1].message_encoding == "json"
    assert json.loads(s_ev.data)["required"] == ["t_s", "kind"]
    st = [json.loads(m.data) for s, c, m in msgs if c.topic == "/sepa/status"]
    assert st == [{"t_s": t, **d} for t, d in status]
    with open(path, "rb") as f:
        reader = make_reader(f)
        meta = {m.name: m.metadata for m in reader.iter_metadata()}
        atts = list(reader.iter_attachments())
    sepa = meta["sepa"]
    assert sepa["log_schema_version"] == str(LOG_SCHEMA_VERSION)
    assert sepa["sepa_version"] == __version__
    assert sepa["start_wall_time_ns"] == "1700000000000000000"
    assert float(sepa["rate_hz"]) == 1000.0 and sepa["robot"] == "rig" and sepa["part_index"] == "0"
    assert sepa["run_id"] == rec.run_id and sepa["lockstep"] == "true"
    assert json.loads(meta["sepa.config"]["json"]) == {"loop": {"rate_hz": 1000.0}}
    assert [(a.name, a.media_type, a.data) for a in atts] == [("rig.toml", "application/toml", CONFIG_TOML.encode())]
    summary = mcap_summary(path)
    assert summary.statistics.message_count == 3006

    # -- read_log's view ---
    log = read_log(path)
    assert log.cycles.dtype == CYCLE_DTYPE
    assert log.cycles.tobytes() == want.tobytes()
    assert [e["kind"] for e in log.events] == ["state", "trip", "command"]
    assert log.events[1] == {"t_s": 1.25, "kind": "trip", "guard": "singularity", "reason": "margin 0.01 < 0.05"}
    assert log.status == [{"t_s": t, **d} for t, d in status]
    assert log.metadata["sepa"] == sepa and log.rate_hz == 1000.0
    assert log.start_wall_time_ns == 1_700_000_000_000_000_000
    assert [(a.name, a.text) for a in log.attachments] == [("rig.toml", CONFIG_TOML)]
    assert not log.truncated and log.warnings == [] and log.bytes_lost == 0


@pytest.mark.parametrize("compression", ["lz4", "none"])
def test_other_compressions_round_trip(tmp_path, compression):
    values = make_values(700, seed=3)
    _, result = record(tmp_path, values, compression=compression, chunk_bytes=16384)
    assert result.records == 700
    assert cycles_via_mcap(result.parts[0]).tobytes() == expected_cycles(values).tobytes()
    assert read_log(result.parts[0]).cycles.tobytes() == expected_cycles(values).tobytes()


def test_lockstep_runs_are_identical(tmp_path):
    values = make_values(1500, seed=11)
    _, r1 = record(tmp_path / "a", values, ring_records=8)
    _, r2 = record(tmp_path / "b", values, ring_records=8)
    assert read_log(r1.parts).cycles.tobytes() == read_log(r2.parts).cycles.tobytes()


# -- back-pressure and drops --------------------------------------------------------------------


def test_lockstep_backpressure_tiny_ring_loses_nothing(tmp_path):
    values = make_values(20000, seed=5)
    events = [(i * 0.05, "tick", {"i": i}) for i in range(300)]
    rec = Recorder(params(tmp_path, ring_records=8, event_ring_slots=4), "bp.mcap", lockstep=True)
    rec.start()
    accepted = 0
    for v in values:
        t = v[T_SLOT]
        while events and events[0][0] <= t:
            te, kind, fields = events.pop(0)
            assert rec.put_event(te, kind, **fields)
        accepted += rec.put_cycle(v)
    result = rec.close()
    assert accepted == 20000
    assert result.records == 20000 and result.dropped == 0 and result.ring_full_drops == 0
    assert result.events == 300 and result.events_dropped == 0 and result.errors == []
    log = read_log(result.parts)
    assert log.cycles.tobytes() == expected_cycles(values).tobytes()
    assert [e["i"] for e in log.events] == list(range(300))


def test_realtime_drops_are_counted_reported_and_kept_records_in_order(tmp_path):
    rec = Recorder(params(tmp_path, ring_records=16, event_ring_slots=4), "rt.mcap", lockstep=False)
    rec.start()
    values = make_values(1010, seed=9)
    pid = rec.writer_pid
    os.kill(pid, signal.SIGSTOP)
    try:
        wait_for(lambda: proc_state(pid) == "T", what="writer stopped")
        kept = [rec.put_cycle(v) for v in values[:1000]]
        ev_kept = [rec.put_event(0.5, "warning", n=i) for i in range(10)]
        st = rec.stats()
    finally:
        os.kill(pid, signal.SIGCONT)
    assert kept == [True] * 16 + [False] * 984  # the ring was empty when the writer stopped
    assert ev_kept == [True] * 4 + [False] * 6
    assert st.dropped == 984 and st.queued == 16 and st.events_dropped == 6
    wait_for(lambda: rec.stats().queued == 0, what="ring drained")
    assert all(rec.put_cycle(v) for v in values[1000:])  # 10 fit in the empty ring
    result = rec.close()
    assert result.records == 26 and result.dropped == 984 and result.ring_full_drops == 984
    assert result.events_dropped == 6
    log = read_log(result.parts)
    assert list(log.cycles["cycle"]) == list(range(16)) + list(range(1000, 1010))
    want = expected_cycles(values)
    assert log.cycles.tobytes() == np.concatenate([want[:16], want[1000:]]).tobytes()
    drops = log.events_of("recorder.dropped")
    assert drops and drops[-1]["dropped_total"] == 984
    assert log.events_of("recorder.events_dropped")[-1]["dropped_total"] == 6
    assert [e["n"] for e in log.events_of("warning")] == [0, 1, 2, 3]


# -- rotation and retention ---------------------------------------------------------------------


def test_rotation_by_size_gives_valid_parts_that_read_as_one_run(tmp_path):
    values = make_values(1200, seed=21)
    _, result = record(
        tmp_path,
        values,
        compression="none",
        chunk_bytes=8192,
        rotate_bytes=32768,
        events=[(0.3, "state", {"to": "run"})],
    )
    parts = result.parts
    assert len(parts) >= 10
    assert parts[0] == tmp_path / "run.mcap" and parts[1] == tmp_path / "run.001.mcap"
    assert find_parts(tmp_path / "run.mcap") == parts
    total = 0
    for i, p in enumerate(parts):
        size = p.stat().st_size
        assert size < 32768 + 16384  # at most one chunk past the limit, plus the summary
        summary = mcap_summary(p)  # a complete file: summary present
        n = summary.statistics.channel_message_counts.get(1, 0)
        total += n
        with open(p, "rb") as f:
            reader = make_reader(f)
            meta = {m.name: m.metadata for m in reader.iter_metadata()}
            assert meta["sepa"]["part_index"] == str(i)
            assert [a.name for a in reader.iter_attachments()] == ["rig.toml"]
        assert len(cycles_via_mcap(p)) == n
    assert total == 1200
    shuffled = list(parts)
    random.Random(1).shuffle(shuffled)
    log = read_log(shuffled)
    assert log.paths == parts
    assert log.cycles.tobytes() == expected_cycles(values).tobytes()
    assert log.warnings == [] and [e["kind"] for e in log.events] == ["state"]


def test_rotation_by_time_splits_at_cycle_time_boundaries(tmp_path):
    values = make_values(1000, seed=22)  # t_s = 0 .. 0.999
    _, result = record(tmp_path, values, rotate_s=0.25)
    assert len(result.parts) == 4
    for k, p in enumerate(result.parts):
        t = cycles_via_mcap(p)["t_s"]
        assert t.min() >= k * 0.25 - 1e-12 and t.max() < (k + 1) * 0.25
    assert read_log(result.parts).cycles.tobytes() == expected_cycles(values).tobytes()


def test_retention_keep_parts_deletes_oldest(tmp_path):
    values = make_values(1500, seed=23)
    _, result = record(tmp_path, values, compression="none", chunk_bytes=8192, rotate_bytes=32768, keep_parts=3)
    assert len(result.parts) == 3 and len(result.deleted_parts) >= 8
    assert all(not p.exists() for p in result.deleted_parts)
    assert result.deleted_parts[0] == tmp_path / "run.mcap"
    assert sorted(tmp_path.glob("*.mcap")) == sorted(result.parts)
    log = read_log(result.parts)
    assert any("not among the files read" in w for w in log.warnings)
    want = expected_cycles(values)
    assert log.cycles.tobytes() == want[-len(log.cycles) :].tobytes()  # the newest records
    deleted = {e["path"] for e in log.events_of("recorder.part_deleted")}
    assert deleted and deleted <= {str(p) for p in result.deleted_parts}
    assert result.records == 1500  # all were written; retention removed the old parts


def test_retention_max_total_bytes(tmp_path):
    values = make_values(1500, seed=24)
    _, result = record(
        tmp_path, values, compression="none", chunk_bytes=8192, rotate_bytes=32768, max_total_bytes=120_000
    )
    sizes = [p.stat().st_size for p in result.parts]
    assert result.deleted_parts and sum(sizes[:-1]) <= 120_000
    assert all(not p.exists() for p in result.deleted_parts)


# -- disk full ----------------------------------------------------------------------------------


@pytest.mark.parametrize("policy", ["hold", "continue"])
def test_disk_full_enospc_stops_writing_without_crash(tmp_path, monkeypatch, policy):
    monkeypatch.setenv(FAULT_ENV, "60000")
    values = make_values(2000, seed=31)
    rec = Recorder(
        params(tmp_path, compression="none", chunk_bytes=8192, on_disk_full=policy), "full.mcap", lockstep=True
    )
    rec.start()
    for v in values:
        rec.put_cycle(v)
    wait_for(lambda: rec.disk_full, what="disk_full flag")
    rec.put_event(1.9, "after", note="not written")
    assert rec.logging_stopped
    assert rec.hold_requested == (policy == "hold")
    assert rec.stats().disk_full
    result = rec.close()
    assert result.disk_full and any("No space left" in e for e in result.errors)
    assert 0 < result.records < 2000 and result.records + result.dropped == 2000
    assert result.events_dropped == 1
    path = result.parts[0]
    assert path.stat().st_size <= 60000 + 4000  # + the disk-full event and the footer
    log = read_log(path)
    assert not log.truncated  # cut back to its last complete record and closed
    assert len(log.cycles) == result.records
    assert log.cycles.tobytes() == expected_cycles(values)[: result.records].tobytes()
    full = log.events_of("recorder.disk_full")
    assert len(full) == 1 and full[0]["policy"] == policy
    assert len(cycles_via_mcap(path)) == result.records


def test_disk_full_by_min_free_bytes_mid_run(tmp_path, monkeypatch):
    # free space reads as 0 once 200 kB are written (real statvfs: see the start-refusal test)
    monkeypatch.setenv(FAULT_LOW_FREE_ENV, "200000")
    rec = Recorder(
        params(tmp_path, compression="none", chunk_bytes=8192, min_free_bytes=1 << 20), "minfree.mcap", lockstep=True
    )
    rec.start()
    values = make_values(3000, seed=32)  # 1.3 MB
    for v in values:
        rec.put_cycle(v)
    wait_for(lambda: rec.disk_full, what="disk_full flag")
    assert rec.hold_requested
    result = rec.close()
    assert result.disk_full and any("min_free_bytes" in e for e in result.errors)
    assert result.records + result.dropped == 3000 and result.records < 3000
    log = read_log(result.parts)
    assert not log.truncated and log.warnings == [] and len(log.cycles) == result.records
    assert log.cycles.tobytes() == expected_cycles(values)[: result.records].tobytes()
    full = log.events_of("recorder.disk_full")
    assert len(full) == 1 and full[0]["min_free_bytes"] == 1 << 20 and full[0]["free_bytes"] == 0


def test_start_refuses_when_disk_below_min_free(tmp_path):
    rec = Recorder(params(tmp_path, min_free_bytes=1 << 62), "nofree.mcap", lockstep=False)
    with pytest.raises(RecorderError, match="min_free_bytes"):
        rec.start()
    assert list(tmp_path.glob("*.mcap")) == []
    with pytest.raises(RecorderError):
        rec.put_cycle(make_values(1)[0])


# -- process death ------------------------------------------------------------------------------

CHILD = textwrap.dedent("""
    import sys, time
    sys.path.insert(0, {root!r})
    sys.path.insert(0, {tests!r})
    from test_recorder import make_values, T_SLOT
    from sepa.recorder.params import RecorderParams
    from sepa.recorder.recorder import Recorder

    if __name__ == "__main__":
        rec = Recorder(RecorderParams(directory={dir!r}, min_free_bytes=0, chunk_bytes=16384),
                       "orphan.mcap", lockstep=False, rate_hz=1000.0)
        rec.start()
        for v in make_values(3000):
            rec.put_cycle(v)
        rec.put_event(2.999, "last_words", note="about to be killed")
        print(rec.writer_pid, flush=True)
        time.sleep(600)
""")


def test_writer_finishes_the_file_when_the_control_process_is_killed(tmp_path):
    root = str(Path(__file__).resolve().parents[1])
    script = CHILD.format(root=root, tests=str(Path(__file__).parent), dir=str(tmp_path))
    child = subprocess.Popen(
        [sys.executable, "-c", script], stdout=subprocess.PIPE, text=True, stderr=subprocess.DEVNULL
    )  # its resource tracker reports the orphaned ring
    try:
        writer_pid = int(child.stdout.readline())
    finally:
        child.kill()  # SIGKILL: no close(), no atexit
        child.wait()
        child.stdout.close()
    wait_for(lambda: proc_state(writer_pid) in (None, "Z"), timeout_s=60, what="orphaned writer to finish")
    path = tmp_path / "orphan.mcap"
    log = read_log(path)
    assert not log.truncated and log.warnings == []
    assert log.cycles.tobytes() == expected_cycles(make_values(3000)).tobytes()
    assert [e["kind"] for e in log.events] == ["last_words", "recorder.parent_died"]
    assert mcap_summary(path).statistics.channel_message_counts[1] == 3000


def test_killed_writer_leaves_a_truncated_file_that_salvage_repairs(tmp_path):
    rec = Recorder(params(tmp_path, chunk_bytes=8192), "killed.mcap", lockstep=False)
    rec.start()
    values = make_values(3000, seed=41)
    for v in values:
        rec.put_cycle(v)
    wait_for(lambda: rec.stats().records >= 1000, what="chunks on disk")
    os.kill(rec.writer_pid, signal.SIGKILL)
    wait_for(lambda: not rec.stats().writer_alive, what="writer gone")
    assert rec.logging_stopped and rec.hold_requested
    rec.put_cycle(values[-1])  # still cheap and harmless
    rec.put_event(3.0, "after_death")
    result = rec.close()
    assert any("without reporting" in e for e in result.errors)
    assert result.parts == [tmp_path / "killed.mcap"]
    path = result.parts[0]
    log = read_log(path)
    assert log.truncated and log.warnings
    want = expected_cycles(values)
    n = len(log.cycles)
    assert 1000 <= n <= 3000 and log.cycles.tobytes() == want[:n].tobytes()
    out = tmp_path / "killed.fixed.mcap"
    report = salvage(path, out)
    assert report.cycles_recovered == n and report.source_truncated
    assert report.last_t_s == pytest.approx(want["t_s"][n - 1])
    msgs = mcap_messages(out)
    assert len(msgs) == report.messages_recovered
    assert mcap_summary(out).statistics.message_count == report.messages_recovered
    fixed = read_log(out)
    assert fixed.truncated and fixed.salvaged is not None  # a salvaged cut log still says it was cut
    assert fixed.cycles.tobytes() == log.cycles.tobytes()
    assert fixed.metadata["sepa"]["log_schema_version"] == str(LOG_SCHEMA_VERSION)


def test_records_reach_the_disk_within_flush_period_without_close(tmp_path):
    rec = Recorder(params(tmp_path, flush_period_s=0.2), "trickle.mcap", lockstep=False)
    rec.start()
    values = make_values(10, seed=45)
    for v in values:
        rec.put_cycle(v)
    rec.put_event(0.005, "state", to="run")
    # far less than a chunk: only the flush period gets these into a chunk on disk
    wait_for(lambda: rec.stats().records == 10 and rec.stats().events == 1, what="flush")
    copy = tmp_path / "copy.mcap"
    copy.write_bytes((tmp_path / "trickle.mcap").read_bytes())  # what a crash now would leave
    log = read_log(copy)
    assert log.truncated and log.cycles.tobytes() == expected_cycles(values).tobytes()
    assert [e["kind"] for e in log.events] == ["state"]
    rec.close()


def test_lockstep_does_not_hang_when_the_writer_is_gone(tmp_path):
    rec = Recorder(params(tmp_path, ring_records=8), "gone.mcap", lockstep=True)
    rec.start()
    values = make_values(100, seed=42)
    os.kill(rec.writer_pid, signal.SIGKILL)
    wait_for(lambda: not rec.stats().writer_alive, what="writer gone")
    kept = [rec.put_cycle(v) for v in values]
    assert kept == [True] * 8 + [False] * 92  # the ring fills, then drops instead of waiting forever
    result = rec.close()
    assert result.dropped == 100 and result.records == 0 and result.ring_full_drops == 92
    assert any("without reporting" in e for e in result.errors)


def test_close_kills_a_hung_writer_and_says_so(tmp_path):
    rec = Recorder(params(tmp_path), "hung.mcap", lockstep=False)
    rec.start()
    for v in make_values(50, seed=43):
        rec.put_cycle(v)
    pid = rec.writer_pid
    os.kill(pid, signal.SIGSTOP)
    wait_for(lambda: proc_state(pid) == "T", what="writer stopped")
    result = rec.close(timeout_s=0.5)
    assert any("did not finish within 0.5 s and was killed" in e for e in result.errors)
    assert proc_state(pid) is None
    assert rec.close() is result  # idempotent


def test_writer_keeps_logging_after_sigterm_until_closed(tmp_path):
    rec = Recorder(params(tmp_path), "term.mcap", lockstep=True)
    rec.start()
    values = make_values(400, seed=44)
    for v in values[:200]:
        rec.put_cycle(v)
    os.kill(rec.writer_pid, signal.SIGTERM)  # e.g. systemd stopping the whole cgroup
    os.kill(rec.writer_pid, signal.SIGINT)  # e.g. Ctrl-C reaching the process group
    for v in values[200:]:
        rec.put_cycle(v)
    result = rec.close()
    assert result.errors == [] and result.records == 400
    assert read_log(result.parts).cycles.tobytes() == expected_cycles(values).tobytes()


# -- truncated files and salvage ----------------------------------------------------------------


def test_truncated_files_read_their_complete_prefix_and_salvage_to_valid_files(tmp_path):
    values = make_values(3000, seed=51)
    events = [(t, "mark", {"t": t}) for t in (0.1, 1.1, 2.1)]
    _, result = record(tmp_path, values, chunk_bytes=16384, events=events)
    path = result.parts[0]
    data = path.read_bytes()
    full = read_log(path)
    want = expected_cycles(values)
    assert full.cycles.tobytes() == want.tobytes()
    cuts = [
        5,
        30,
        120,
        700,
        len(data) // 5,
        len(data) // 3 + 17,
        len(data) // 2,
        (9 * len(data)) // 10,
        len(data) - 200,
        len(data) - 1,
    ]
    counts = []
    for cut in cuts:
        cut_path = tmp_path / f"cut{cut}.mcap"
        cut_path.write_bytes(data[:cut])
        log = read_log(cut_path)
        assert log.truncated and log.warnings, cut
        n = len(log.cycles)
        assert log.cycles.tobytes() == want[:n].tobytes()
        assert log.events == full.events[: len(log.events)]
        counts.append(n)
        if cut < 200:
            assert n == 0
        try:
            report = salvage(cut_path, tmp_path / f"fixed{cut}.mcap")
        except SalvageError:
            assert cut < 44  # cut inside the MCAP header: nothing to recover
            continue
        fixed_path = tmp_path / f"fixed{cut}.mcap"
        assert report.cycles_recovered == n
        msgs = mcap_messages(fixed_path)
        assert len(msgs) == report.messages_recovered
        assert sum(c.topic == "/sepa/cycle" for _, c, _ in msgs) == n
        summary = mcap_summary(fixed_path)
        assert summary is not None and summary.statistics.message_count == len(msgs)
        fixed = read_log(fixed_path)
        assert fixed.truncated and fixed.cycles.tobytes() == want[:n].tobytes()  # salvaged, still marked cut
        if cut > 700:
            assert [a.name for a in fixed.attachments] == ["rig.toml"]
            assert fixed.metadata["sepa"]["rate_hz"] == "1000.0"
    assert counts == sorted(counts) and counts[-1] == 3000 and 0 < counts[4] < 3000


def test_salvage_refuses_to_overwrite_and_cli_reports(tmp_path, capsys):
    values = make_values(500, seed=61)
    _, result = record(tmp_path, values, chunk_bytes=8192)
    data = result.parts[0].read_bytes()
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[: len(data) // 2])
    with pytest.raises(SalvageError, match="input file"):
        salvage(cut, cut)
    import argparse

    parser = argparse.ArgumentParser(prog="sepa")
    recorder_cli.register(parser.add_subparsers(dest="command"))
    args = parser.parse_args(["log", "salvage", str(cut), "--json"])
    assert args.func(args) == 0
    report = json.loads(capsys.readouterr().out)
    out = tmp_path / "cut.salvaged.mcap"
    assert report["output"] == str(out) and out.exists()
    assert report["cycles_recovered"] == len(read_log(out).cycles) > 0
    with pytest.raises(SalvageError, match="already exists"):
        args.func(args)


# -- bad input ----------------------------------------------------------------------------------


def test_params_refuse_unsafe_or_unknown_settings():
    with pytest.raises(ValidationError, match="extra"):
        RecorderParams(ring_size=5)
    with pytest.raises(ValidationError, match="keep_parts needs rotate"):
        RecorderParams(keep_parts=3)
    with pytest.raises(ValidationError, match="max_total_bytes needs rotate"):
        RecorderParams(max_total_bytes=1 << 30)
    with pytest.raises(ValidationError, match="rotate_bytes"):
        RecorderParams(rotate_bytes=100)
    with pytest.raises(ValidationError):
        RecorderParams(compression="gzip")
    with pytest.raises(ValidationError):
        RecorderParams(on_disk_full="panic")


def test_bad_calls_give_clear_errors(tmp_path):
    with pytest.raises(RecorderError, match="end in .mcap"):
        Recorder(params(tmp_path), "run.log", lockstep=True)
    with pytest.raises(RecorderError, match="written by the recorder"):
        Recorder(params(tmp_path), "a.mcap", lockstep=True, metadata={"run_id": "x"})
    with pytest.raises(RecorderError, match=r"metadata\['m'\]\['k'\]"):
        Recorder(params(tmp_path), "a.mcap", lockstep=True, metadata={"m": {"k": 1}})
    rec = Recorder(params(tmp_path), "a.mcap", lockstep=True)
    with pytest.raises(RecorderError, match="new"):
        rec.put_cycle(make_values(1)[0])
    rec.start()
    try:
        with pytest.raises(ValueError, match=f"expected {CYCLE_N_VALUES} values"):
            rec.put_cycle([0.0] * (CYCLE_N_VALUES - 1))
        bad = make_values(1)[0]
        bad[0] = 1.5  # the uint64 cycle index as a float
        with pytest.raises(ValueError, match="uint64"):
            rec.put_cycle(bad)
        with pytest.raises(ValueError, match="kind"):
            rec.put_event(0.0, "")
        with pytest.raises(ValueError, match="finite"):
            rec.put_event(float("nan"), "x")
        assert rec.put_event(0.0, "big", blob="x" * 100_000, value=np.float64(2.5), arr=np.arange(3))
        assert rec.put_event(0.0, "numpy", value=np.int64(7), arr=np.arange(3), bad=float("inf"))
        assert rec.status_due(0.0)
        rec.put_status(0.0, {"state": "idle"})
        assert not rec.status_due(0.5) and rec.status_due(1.0)
    finally:
        result = rec.close()
    assert result.records == 0 and result.events == 2
    log = read_log(result.parts)
    big, num = log.events
    assert big["truncated"] is True and big["original_bytes"] > 100_000 and big["kind"] == "big"
    assert num == {"t_s": 0.0, "kind": "numpy", "value": 7, "arr": [0, 1, 2], "bad": None}
    with pytest.raises(RecorderError, match="already exists"):
        Recorder(params(tmp_path), "a.mcap", lockstep=True).start()
    with pytest.raises(RecorderError):
        rec.put_cycle(make_values(1)[0])


def test_read_log_refuses_what_is_not_a_log(tmp_path):
    with pytest.raises(LogReadError, match="cannot read"):
        read_log(tmp_path / "missing.mcap")
    junk = tmp_path / "junk.mcap"
    junk.write_bytes(b"this is not mcap at all")
    with pytest.raises(LogReadError, match="not an MCAP file"):
        read_log(junk)
