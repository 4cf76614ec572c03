"""The column-only read of `sepa analyze` (``read_log(columns=..., records=False)``) gives exactly
what the plain ``read_log`` path gives: the same metrics JSON, the same plotted data, the same
warnings and damage, on an intact log and on damaged ones (a flipped chunk and a cut file; moved
and repeated chunks, where it reads the log again the plain way); and the fast CRC-32 is zlib's.

No timing is asserted (bench/analysis_bench.py and bench/report_bench.py measure it).
"""

from __future__ import annotations

import json
import os
import zlib
from pathlib import Path

import numpy as np
import pytest
from mcap.reader import make_reader

from sepa.analysis import metrics, plots
from sepa.analysis.synth import blank_cycles, write_log
from sepa.recorder import reader as reader_mod
from sepa.recorder.reader import CycleColumns, read_log
from sepa.states import STATE_CODES

FIELDS = tuple(dict.fromkeys(metrics.FIELDS + plots.PLOT_FIELDS))


def _cycles(n: int = 30_000, seed: int = 11) -> np.ndarray:
    rng = np.random.default_rng(seed)
    c = blank_cycles(n)
    t = c["t_s"]
    ref = np.stack([0.8 + 0.3 * np.sin(t), 2.2 - 0.3 * np.sin(t)], axis=1)
    hold = t > 0.7 * t[-1]
    k = int(np.argmax(hold))
    ref[hold] = ref[k] + 0.2 * (np.floor((t[hold] - t[k]) / 3.0) % 2)[:, None]
    c["q_ref_rad"] = ref
    err = 0.002 * rng.standard_normal((n, 2))
    c["q_raw_rad"] = ref - err
    c["error_rad"] = err
    c["error_rate_rad_s"] = 0.01 * rng.standard_normal((n, 2))
    c["tau_ctrl_nm"] = 0.2 * rng.standard_normal((n, 2))
    c["tau_motor_nm"][:, :2] = c["tau_ctrl_nm"]
    c["command_v"][:, :2] = c["tau_ctrl_nm"] / 0.276
    c["saturation_mask"][rng.random(n) < 0.01] = 1
    c["period_s"][1:] = 1e-3 + 1e-6 * rng.standard_normal(n - 1)
    c["latency_s"] = 1e-5 * rng.random(n)
    c["compute_s"] = 6e-5 + 2e-5 * rng.random(n)
    c["missed_deadlines"][rng.choice(n, 5, replace=False)] = 1
    c["guard_mask"][n - 400 :] = 1
    c["state"][n - 400 :] = STATE_CODES["faulted"]
    return c


@pytest.fixture(scope="module")
def logs(tmp_path_factory) -> dict[str, Path]:
    """An intact log and damaged copies of it."""
    d = tmp_path_factory.mktemp("speed")
    intact = write_log(
        d / "run.mcap",
        _cycles(),
        events=[
            {"t_s": 0.0, "kind": "state", "from": "starting", "to": "tracking", "reason": "task"},
            {"t_s": 29.6, "kind": "trip", "guard": "driver", "reason": "timeout"},
        ],
        chunk_records=1000,
        data_crc=True,
    )
    data = intact.read_bytes()
    with open(intact, "rb") as f:
        chunks = sorted(make_reader(f).get_summary().chunk_indexes, key=lambda c: c.chunk_start_offset)
    out = {"intact": intact}
    flipped = bytearray(data)
    a = chunks[5]
    flipped[a.chunk_start_offset + a.chunk_length // 2] ^= 0x5A
    cut = chunks[-4].chunk_start_offset + chunks[-4].chunk_length // 3
    out["flipped-and-cut"] = d / "flipped.mcap"
    out["flipped-and-cut"].write_bytes(bytes(flipped[:cut]))
    a, b, c = chunks[3], chunks[4], chunks[5]
    span_a = data[a.chunk_start_offset : b.chunk_start_offset]
    span_b = data[b.chunk_start_offset : c.chunk_start_offset]
    out["swapped"] = d / "swapped.mcap"
    out["swapped"].write_bytes(data[: a.chunk_start_offset] + span_b + span_a + data[c.chunk_start_offset :])
    out["repeated"] = d / "repeated.mcap"
    out["repeated"].write_bytes(data[: b.chunk_start_offset] + span_a + data[b.chunk_start_offset :])
    return out


def _same_read(plain, fast) -> None:
    assert len(plain.cycles) == len(fast.cycles)
    for f in FIELDS:
        assert np.array_equal(plain.cycles[f], fast.cycles[f], equal_nan=True), f
        assert np.array_equal(plain.columns[f], fast.columns[f], equal_nan=True), f
    assert plain.events == fast.events and plain.status == fast.status
    assert plain.warnings == fast.warnings and plain.damage == fast.damage
    assert (plain.truncated, plain.bytes_lost, plain.records_lost_to_damage, plain.expected_cycles) == (
        fast.truncated,
        fast.bytes_lost,
        fast.records_lost_to_damage,
        fast.expected_cycles,
    )
    assert (plain.duplicates_dropped, plain.reordered) == (fast.duplicates_dropped, fast.reordered)


@pytest.mark.parametrize("name", ["intact", "flipped-and-cut", "swapped", "repeated"])
def test_the_column_only_read_gives_the_plain_reads_metrics(logs, name):
    path = logs[name]
    plain = read_log(path, columns=metrics.FIELDS)
    fast = read_log(path, columns=FIELDS, records=False)
    _same_read(plain, fast)
    if name != "swapped":  # cycle numbers in order: the record array is never built
        assert isinstance(fast.cycles, CycleColumns)
        assert set(fast.cycles.fields) == set(FIELDS)
    else:  # moved chunks: read again the plain way (put in order from the whole records)
        assert isinstance(fast.cycles, np.ndarray) and fast.reordered
    if name == "repeated":  # a chunk repeated byte for byte is recognised as a chunk, read once
        assert any("repeat" in d["what"] for d in fast.damage)
    if name == "flipped-and-cut":
        assert fast.damage and fast.truncated and fast.records_lost_to_damage > 0
    for window in ((None, None), (3.0, 21.5)):
        a = metrics.analyze(plain, *window, progress=False)
        b = metrics.analyze(fast, *window, progress=False)
        assert json.dumps(a, sort_keys=True) == json.dumps(b, sort_keys=True)


def test_the_figures_read_the_same_data_from_the_shared_columns(logs):
    plain = read_log(logs["flipped-and-cut"])
    fast = read_log(logs["flipped-and-cut"], columns=FIELDS, records=False)
    a = plots.columns(metrics.window(plain.cycles, 2.0, 20.0))
    b = plots.columns(metrics.window(fast.cycles, 2.0, 20.0))
    assert isinstance(b, CycleColumns)  # the reader's columns are used as they are: no copy
    assert len(a) == len(b)
    for f in plots.PLOT_FIELDS:
        assert np.array_equal(a[f], b[f], equal_nan=True), f


def test_the_column_only_read_needs_columns(logs):
    with pytest.raises(ValueError, match="needs the columns"):
        read_log(logs["intact"], records=False)


def test_the_fast_crc_is_zlibs_crc():
    data = os.urandom(3 * 1024 * 1024 + 17)
    assert reader_mod._crc32(data) == zlib.crc32(data)
    assert reader_mod._crc32(data[1000:], reader_mod._crc32(data[:1000])) == zlib.crc32(data)
    assert reader_mod._crc32(memoryview(data)[5:99]) == zlib.crc32(data[5:99])


def test_a_flipped_data_section_byte_outside_the_chunks_is_still_caught(logs, tmp_path):
    data = bytearray(logs["intact"].read_bytes())
    with open(logs["intact"], "rb") as f:
        first = min(c.chunk_start_offset for c in make_reader(f).get_summary().chunk_indexes)
    data[first - 20] ^= 0x01  # inside a record before the first chunk (metadata/channel)
    p = tmp_path / "meta-flip.mcap"
    p.write_bytes(bytes(data))
    plain = read_log(p, columns=metrics.FIELDS)
    fast = read_log(p, columns=FIELDS, records=False)
    assert fast.damage  # detected (the data-section CRC, or the record's own parse)
    _same_read(plain, fast)


def test_the_data_section_crc_combined_from_the_chunks_is_the_files(logs, monkeypatch):
    """The prefetch combines the data-section CRC from each chunk record's CRC and the bytes
    between the chunks: it is the CRC of the whole data section read in one pass."""
    if (os.cpu_count() or 1) < 2 or reader_mod._crc32_combine is None:
        pytest.skip("no prefetch threads or no crc32_combine here: the data section is read in one pass")
    seen: list[tuple[int | None, int | None]] = []
    combined = reader_mod._ChunkPrefetch._combined_crc

    def checked(self, data_end):
        value = combined(self, data_end)
        seen.append((value, reader_mod._crc_of(self.fd, data_end)))
        return value

    monkeypatch.setattr(reader_mod._ChunkPrefetch, "_combined_crc", checked)
    log = read_log(logs["intact"], columns=FIELDS, records=False)
    assert not log.damage
    assert len(seen) == 1 and seen[0][0] is not None and seen[0][0] == seen[0][1]


def test_the_figures_rendered_by_forked_workers_are_the_same_bytes(logs, monkeypatch):
    from sepa.analysis import report

    log = read_log(logs["flipped-and-cut"], columns=FIELDS, records=False)
    result = metrics.analyze(log, progress=False)
    monkeypatch.setattr(report, "_render_workers", lambda n: 2)
    forked = report.render_run_figures(log.cycles, result, [4.67, 4.67])
    monkeypatch.setattr(report, "_render_workers", lambda n: 1)
    here = report.render_run_figures(log.cycles, result, [4.67, 4.67])
    assert list(forked) == [fid for fid, _ in report.RUN_FIGURES]
    assert forked == here
    assert all(png.startswith(b"\x89PNG") for png in here.values())


@pytest.mark.parametrize("window", [(None, None), (2.0, 7.5)])
def test_figures_started_before_the_metrics_are_the_same_bytes(logs, monkeypatch, window):
    from sepa.analysis import report
    from sepa.analysis.loading import rate_of

    log = read_log(logs["flipped-and-cut"], columns=metrics.REPORT_FIELDS, records=False)
    cyc = metrics.window(log.cycles, *window)
    monkeypatch.setattr(report, "_render_workers", lambda n: 2)
    renderer = report.FigureRenderer(cyc, log.events, rate_of(log), [4.67, 4.67])
    assert renderer.pool is not None and set(renderer.futures) == set(report._EARLY)
    result = metrics.analyze(log, *window, progress=False)  # while the early figures render
    early = renderer.finish(result)
    assert renderer.pool is None  # the workers are gone
    monkeypatch.setattr(report, "_render_workers", lambda n: 1)
    assert early == report.render_run_figures(cyc, result, [4.67, 4.67])
    alone = report.FigureRenderer(cyc, log.events, rate_of(log), [4.67, 4.67])  # no workers: all here
    assert alone.pool is None and alone.finish(result) == early
