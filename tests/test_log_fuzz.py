"""Fuzzing the log reader and salvage: a log made by the real recorder, damaged at random.

Each example damages a copy of one recorded run (zstd-compressed chunks, then uncompressed
ones) with real byte edits — a cut at a random offset,
1-3 bit flips, a chunk repeated, two chunks swapped, a chunk or a random range zeroed — then reads
it with ``read_log``, salvages it and reads the salvaged file (also with the mcap library's own
reader). Whatever the damage:

* no crash (only LogReadError/SalvageError, naming the file), no hang (an alarm per example);
* no silently wrong figure: every cycle record read is byte for byte the recorded one with that
  cycle number, in cycle order, each once; the events read are recorded ones;
* a damaged chunk loses that chunk only: the cycles missing all belong to chunks whose bytes were
  touched (for a cut: the chunks the cut runs through or after; for flips in both the first chunk
  and the summary, which hold the only two copies of the channels, any); a repeat or a swap loses
  nothing;
* anything lost, repeated or reordered is reported (``truncated`` or ``damaged``);
* salvage keeps exactly what the reader read, and the salvaged file still says what was wrong;
* every fifth example is also analysed (``analyze``, its text): no crash, no records "dropped"
  that damage lost, a cut log never reads "stopped".

Hypothesis is derandomized (same examples every run). ``SEPA_FUZZ_EXAMPLES`` sets the number of
examples per compression (default 200 for ``make test``; tens of thousands for a long run). The counts of what
was tried and found are printed at the end of the module (past pytest's capture, so they show
without ``-s``).
"""

from __future__ import annotations

import collections
import os
import signal
import struct
import sys
from contextlib import contextmanager
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from mcap.reader import make_reader

from sepa.analysis import metrics
from sepa.config import load_config
from sepa.recorder.reader import LogReadError, read_log
from sepa.recorder.salvage import SalvageError, salvage
from sepa.run import run_task

EXAMPLES = int(os.environ.get("SEPA_FUZZ_EXAMPLES", "200"))
#: an example that takes longer than this is a hang, s
HANG_S = 30
COUNTS: collections.Counter = collections.Counter()


class Base:
    """One recorded run: its bytes, the territory [start, end) of each chunk (the chunk record
    and its message indexes), the cycle numbers each chunk holds, and the log read intact."""

    def __init__(self, path: Path):
        self.path = path
        self.data = path.read_bytes()
        self.log = read_log(path)
        with open(path, "rb") as f:
            summary = make_reader(f).get_summary()
        idx = sorted(summary.chunk_indexes, key=lambda c: c.chunk_start_offset)
        summary_start = struct.unpack_from("<Q", self.data, len(self.data) - 8 - 20)[0]  # the footer's
        data_end = summary_start - 13  # the DataEnd record (9 + 4 bytes) comes before the summary
        self.starts = [c.chunk_start_offset for c in idx]
        self.ends = self.starts[1:] + [data_end]
        self.data_end = data_end
        # the cycles of each chunk: read the file cut after each chunk
        self.chunk_cycles: list[set[int]] = []
        before = 0
        for k, e in enumerate(self.ends):
            cut = path.with_name(f"prefix{k}.mcap")
            cut.write_bytes(self.data[:e])
            n = len(read_log(cut).cycles)
            self.chunk_cycles.append(set(int(x) for x in self.log.cycles["cycle"][before:n]))
            before = n
        assert before == len(self.log.cycles)
        self.by_cycle = {int(c): i for i, c in enumerate(self.log.cycles["cycle"])}
        self.raw = self.log.cycles.view(np.uint8).reshape(len(self.log.cycles), -1)

    def chunks_touching(self, lo: int, hi: int) -> set[int]:
        """Chunks whose territory overlaps the byte range [lo, hi)."""
        return {k for k, (a, b) in enumerate(zip(self.starts, self.ends)) if a < hi and lo < b}


@pytest.fixture(scope="module", params=["zstd", "none"])
def base(tmp_path_factory, request) -> Base:
    """The recorded run, with zstd-compressed chunks and with uncompressed ones (where a flip in
    the data is caught by the CRC alone)."""
    d = tmp_path_factory.mktemp("fuzzbase")
    loaded = load_config(
        None, ["sim.time_base=lockstep", "recorder.chunk_bytes=32768", f"recorder.compression={request.param}"]
    )
    run_task(loaded, log_path=d / "run.mcap", duration_s=1.0)
    b = Base(d / "run.mcap")
    assert len(b.starts) >= 8
    yield b
    line = ", ".join(f"{k} {v}" for k, v in sorted(COUNTS.items()) if not k.startswith("_"))
    text = f"[log fuzz, {request.param} chunks] {EXAMPLES} examples: {line}"
    COUNTS.clear()
    capture = request.config.pluginmanager.get_plugin("capturemanager")
    if capture is not None:
        with capture.global_and_fixture_disabled():
            print(f"\n{text}", file=sys.stderr)
    else:
        print(text, file=sys.stderr)


@contextmanager
def no_hang(what: str):
    def alarm(*_):
        raise TimeoutError(f"{what}: no result within {HANG_S} s (a hang)")

    old = signal.signal(signal.SIGALRM, alarm)
    signal.alarm(HANG_S)
    try:
        yield
    finally:
        signal.alarm(0)
        signal.signal(signal.SIGALRM, old)


# -- the damage ----------------------------------------------------------------------------------


def damage(base: Base, op: tuple) -> tuple[bytes, set[int] | None, str]:
    """(damaged bytes, chunks allowed to be lost (None: any from the cut on), kind)."""
    d = base.data
    kind = op[0]
    n = len(base.starts)
    if kind == "cut":
        at = op[1] % len(d)
        return d[:at], None, kind
    if kind == "flip":
        b = bytearray(d)
        touched: set[int] = set()
        for pos, bit in op[1]:
            pos %= len(d)
            b[pos] ^= 1 << bit
            touched |= base.chunks_touching(pos, pos + 1)
        if 0 in touched and any(pos % len(d) >= base.data_end for pos, _ in op[1]):
            # the first chunk holds the schemas and channels, the summary their only other copy:
            # with both damaged, the other chunks' messages cannot be attributed (and are reported lost)
            touched = set(range(n))
        return bytes(b), touched, kind
    if kind == "zero":
        _, k, off, length, whole = op
        k %= n
        a, e = base.starts[k], base.ends[k]
        lo, hi = (a, e) if whole else (a + off % (e - a), min(len(d), a + off % (e - a) + length))
        b = bytearray(d)
        b[lo:hi] = bytes(hi - lo)
        return bytes(b), base.chunks_touching(lo, hi), kind
    if kind == "repeat":
        _, k, j = op
        k, j = k % n, j % n
        a, e = base.starts[k], base.ends[k]
        at = base.ends[j]  # after chunk j's territory
        return d[:at] + d[a:e] + d[at:], set(), kind
    if kind == "swap":
        _, i, j = op
        i, j = sorted((i % n, j % n))
        if i == j:
            j = (i + 1) % n
            i, j = sorted((i, j))
        ai, ei, aj, ej = base.starts[i], base.ends[i], base.starts[j], base.ends[j]
        return d[:ai] + d[aj:ej] + d[ei:aj] + d[ai:ei] + d[ej:], set(), kind
    raise AssertionError(kind)


OPS = st.one_of(
    st.tuples(st.just("cut"), st.integers(0, 1 << 30)),
    st.tuples(st.just("flip"), st.lists(st.tuples(st.integers(0, 1 << 30), st.integers(0, 7)), min_size=1, max_size=3)),
    st.tuples(st.just("zero"), st.integers(0, 999), st.integers(0, 1 << 30), st.integers(1, 4096), st.booleans()),
    st.tuples(st.just("repeat"), st.integers(0, 999), st.integers(0, 999)),
    st.tuples(st.just("swap"), st.integers(0, 999), st.integers(0, 999)),
)


# -- the checks ----------------------------------------------------------------------------------


def check_log(base: Base, log, allowed: set[int] | None, cut_at: int | None) -> None:
    """No silently wrong figure, loss bounded to the damaged chunks, loss reported."""
    c = log.cycles
    nums = c["cycle"].astype(np.int64)
    assert np.all(np.diff(nums) > 0), "cycle records out of order or repeated"
    idx = np.array([base.by_cycle.get(int(x), -1) for x in nums], dtype=np.int64)
    assert np.all(idx >= 0), "a cycle number that was never recorded"
    raw = c.view(np.uint8).reshape(len(c), base.raw.shape[1])
    assert np.array_equal(raw, base.raw[idx]), "a cycle record that differs from the recorded one"
    steps = np.diff(nums)
    in_gaps = int(np.sum(steps[steps > 1] - 1))
    assert in_gaps == log.records_lost_to_damage, "records missing in gaps not put down to the damage (false drops)"
    missing = set(base.by_cycle) - set(int(x) for x in nums)
    if cut_at is not None:
        gone = {k for k, a in enumerate(base.starts) if base.ends[k] > cut_at}
    else:
        gone = allowed
    may_lose = set().union(*(base.chunk_cycles[k] for k in gone)) if gone else set()
    assert missing <= may_lose, f"lost cycles outside the damaged chunks: {sorted(missing - may_lose)[:5]}"
    if missing:
        assert log.truncated or log.damaged, "cycles lost without a word"
        COUNTS["cycles lost (reported)"] += len(missing)
    for e in log.events:
        assert e in base.log.events, f"an event that was never recorded: {e}"
    if len(log.events) != len(base.log.events):
        assert log.truncated or log.damaged, "events lost without a word"


def check_salvage(base: Base, log, src: Path) -> None:
    out = src.with_name(src.stem + ".salvaged.mcap")
    try:
        report = salvage(src, out, overwrite=True)
    except (SalvageError, LogReadError) as exc:
        assert str(src) in str(exc)
        COUNTS["salvage refused (clear error)"] += 1
        return
    fixed = read_log(out)
    assert fixed.cycles.tobytes() == log.cycles.tobytes(), "salvage kept other cycles than the reader read"
    assert report.cycles_recovered >= len(fixed.cycles)
    assert fixed.truncated == log.truncated or (log.truncated and fixed.truncated), "salvage hid a truncation"
    if log.truncated:
        assert fixed.truncated
    if log.damage:
        assert fixed.damaged, "salvage hid the damage"
    with open(out, "rb") as f:
        n = sum(1 for _ in make_reader(f, validate_crcs=True).iter_messages(log_time_order=False))
    assert n == report.messages_recovered, "the mcap library reads another message count"
    COUNTS["salvaged"] += 1


@settings(
    max_examples=EXAMPLES,
    derandomize=True,
    deadline=None,
    database=None,
    suppress_health_check=[HealthCheck.too_slow, HealthCheck.function_scoped_fixture, HealthCheck.data_too_large],
)
@given(op=OPS)
def test_damaged_logs_lose_only_the_damaged_chunks_and_say_so(base, tmp_path_factory, op):
    data, allowed, kind = damage(base, op)
    COUNTS[kind] += 1
    d = tmp_path_factory.mktemp("fz", numbered=True)
    p = d / "bad.mcap"
    p.write_bytes(data)
    with no_hang(f"{kind} {op}"):
        try:
            log = read_log(p)
        except LogReadError as exc:
            assert str(p) in str(exc) or "MCAP" in str(exc), exc
            COUNTS["read refused (clear error)"] += 1
            return
        cut_at = len(data) if kind == "cut" else None
        if kind == "cut":
            assert log.truncated or len(data) == len(base.data), "a cut log read as complete"
        if data != base.data:
            COUNTS["damage reported" if (log.truncated or log.damaged) else "damage unnoticed (no loss)"] += 1
        if kind in ("repeat", "swap"):
            assert log.cycles.tobytes() == base.log.cycles.tobytes(), f"{kind}: cycles differ"
            assert log.damaged
        check_log(base, log, allowed, cut_at)
        if log.metadata != base.log.metadata:
            # metadata records carry no CRC and the writer does not write the data-section CRC:
            # a flip inside one cannot be detected (see docs/analysis.md)
            flagged = log.damaged or log.truncated
            COUNTS["metadata changed (reported)" if flagged else "metadata changed undetected"] += 1
        check_salvage(base, log, p)
        COUNTS["_n"] += 1
        if COUNTS["_n"] % 5 == 0:  # the analysis of a damaged log: no crash, no false drops
            r = metrics.analyze(log, progress=False)
            metrics.format_text(r)
            assert r["recorder"]["dropped"] == 0, "records lost to damage counted as dropped by the recorder"
            assert r["recorder"]["damaged"] == log.damaged and r["recorder"]["truncated"] == log.truncated
            if log.truncated:
                assert r["state"] not in ("stopped",), "a cut log read as stopped"
            COUNTS["analysed"] += 1
    for f in d.iterdir():
        f.unlink()
    d.rmdir()
