"""Damaged logs never mislead: each defect of issue 12 on a log made by the real recorder.

A short lockstep run (``sepa.run.run_task``, simulated rig, 64 KiB chunks: ~15 chunks) is
damaged with real byte edits — a bit flip in one chunk's compression name, a chunk repeated, two
chunks swapped, the file cut while tracking — and read with the real reader, ``analyze`` and
``salvage``; salvaged files are checked with the mcap library's own reader. Where a chunk is
lost, exactly the cycles of that chunk (found with the mcap library) must be missing.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from mcap.data_stream import ReadDataStream
from mcap.reader import breakup_chunk, make_reader
from mcap.records import Chunk, Message

from sepa.analysis import metrics
from sepa.analysis.synth import blank_cycles, write_log
from sepa.cli import log as recorder_cli
from sepa.config import load_config
from sepa.record_layout import decode_cycles
from sepa.recorder.reader import read_log
from sepa.recorder.salvage import salvage
from sepa.run import run_task
from sepa.states import STATE_CODES


class RunLog:
    """The bytes of one recorded run and, per chunk, where it is and which cycle numbers it holds."""

    def __init__(self, path: Path):
        self.path = path
        self.data = path.read_bytes()
        with open(path, "rb") as f:
            reader = make_reader(f, validate_crcs=True)
            summary = reader.get_summary()
            cycle_ch = next(c.id for c in summary.channels.values() if c.topic == "/sepa/cycle")
            self.chunks = sorted(summary.chunk_indexes, key=lambda c: c.chunk_start_offset)
            self.chunk_cycles: list[np.ndarray] = []
            for ci in self.chunks:
                f.seek(ci.chunk_start_offset + 9)
                chunk = Chunk.read(ReadDataStream(f))
                payload = b"".join(
                    r.data
                    for r in breakup_chunk(chunk, validate_crc=True)
                    if isinstance(r, Message) and r.channel_id == cycle_ch
                )
                self.chunk_cycles.append(decode_cycles(payload)["cycle"].copy())
        self.full = read_log(path)

    def chunk_span(self, k: int) -> tuple[int, int]:
        """[start, end) of chunk k's record and its message indexes (up to the next chunk)."""
        start = self.chunks[k].chunk_start_offset
        end = self.chunks[k + 1].chunk_start_offset if k + 1 < len(self.chunks) else None
        assert end is not None
        return start, end


@pytest.fixture(scope="module")
def run(tmp_path_factory) -> RunLog:
    d = tmp_path_factory.mktemp("damage")
    loaded = load_config(None, ["sim.time_base=lockstep", "recorder.chunk_bytes=65536"])
    res = run_task(loaded, log_path=d / "run.mcap", duration_s=2.0)
    assert res.summary["state"] == "completed"
    r = RunLog(d / "run.mcap")
    assert len(r.chunks) >= 8 and not getattr(r.full, "damaged", False) and not r.full.truncated
    assert sum(len(c) for c in r.chunk_cycles) == len(r.full.cycles) == res.summary["cycles"]
    return r


def mcap_message_count(path: Path) -> int:
    with open(path, "rb") as f:
        return sum(1 for _ in make_reader(f, validate_crcs=True).iter_messages(log_time_order=False))


def salvage_cli(src: Path, capsys) -> dict:
    import argparse

    parser = argparse.ArgumentParser(prog="sepa")
    recorder_cli.register(parser.add_subparsers(dest="command"))
    args = parser.parse_args(["log", "salvage", str(src), "--json"])
    assert args.func(args) == 0
    return json.loads(capsys.readouterr().out)


def test_a_bit_flip_in_one_chunks_compression_name_loses_that_chunk_only(run, tmp_path, capsys):
    k = 4
    at = run.chunks[k].chunk_start_offset + 9 + 8 + 8 + 8 + 4 + 4  # the compression string
    assert run.data[at : at + 4] == b"zstd"
    bad = bytearray(run.data)
    bad[at + 2] ^= 0x10  # 't' -> 'd': "zsdd"
    p = tmp_path / "flip.mcap"
    p.write_bytes(bytes(bad))

    log = read_log(p)
    lost = run.chunk_cycles[k]
    want = run.full.cycles[~np.isin(run.full.cycles["cycle"], lost)]
    assert log.cycles.tobytes() == want.tobytes()  # every other chunk read, byte for byte
    assert len(log.damage) == 1 and log.damage[0]["offset"] == run.chunks[k].chunk_start_offset
    assert any("unknown compression 'zsdd'" in w for w in log.warnings)
    assert any(f"counts {len(run.full.cycles)} cycle records; {len(want)} were read" in w for w in log.warnings)

    r = metrics.analyze(log)
    rec = r["recorder"]
    assert rec["damaged"] and rec["damaged_ranges"] == 1 and rec["records_lost"] == len(lost)
    assert rec["missing_records"] == len(lost) and rec["cycle_gaps"] == 1
    assert rec["records_lost_to_damage"] == len(lost) and rec["dropped"] == 0  # lost, not dropped
    assert r["state"] == "completed"  # the end-state event is in a later chunk
    assert "DAMAGED" in metrics.format_text(r)

    report = salvage_cli(p, capsys)
    assert report["cycles_recovered"] == len(want) and report["bytes_damaged"] > 0
    out = Path(report["output"])
    assert mcap_message_count(out) == report["messages_recovered"]  # the mcap library reads it all
    fixed = read_log(out)
    assert fixed.cycles.tobytes() == want.tobytes() and fixed.salvaged is not None
    assert fixed.damaged and "before salvage" in fixed.damage[0]["what"] and not fixed.truncated
    assert fixed.records_lost_to_damage == len(lost) and fixed.expected_cycles == len(run.full.cycles)


def test_a_repeated_chunk_is_read_once_and_reported(run, tmp_path):
    a, b = run.chunk_span(3)
    p = tmp_path / "dup.mcap"
    p.write_bytes(run.data[:b] + run.data[a:b] + run.data[b:])  # chunk 3 and its indexes twice
    log = read_log(p)
    assert log.cycles.tobytes() == run.full.cycles.tobytes()
    assert len(log.events) == len(run.full.events) and len(log.status) == len(run.full.status)
    assert log.damaged and any("repeat" in d["what"] and d["offset"] == b for d in log.damage)
    assert any("repeats an earlier chunk" in w for w in log.warnings)
    r = metrics.analyze(log)
    assert r["cycles"] == len(run.full.cycles) and r["recorder"]["damaged"]
    assert r["recorder"]["dropped"] == 0 and r["recorder"]["missing_records"] == 0


def test_records_with_a_cycle_number_already_read_are_dropped_and_counted(tmp_path):
    c = blank_cycles(3000)
    c["q_raw_rad"][:, 0] = np.arange(3000) * 1e-3
    again = c[1000:1500].copy()
    again["q_raw_rad"][:10, 0] += 1.0  # ten of the repeats differ from the first copy
    p = write_log(tmp_path / "rep.mcap", np.concatenate([c[:2000], again, c[2000:]]), chunk_records=500)
    log = read_log(p)
    assert log.cycles.tobytes() == c.tobytes() and log.duplicates_dropped == 500 and log.damaged
    note = next(w for w in log.warnings if "repeat a cycle number" in w)
    assert "cycles 1000…1499" in note and "10 of the repeats differ" in note
    r = metrics.analyze(log)
    assert r["cycles"] == 3000 and r["recorder"]["duplicates_dropped"] == 500


def test_swapped_chunks_are_put_back_in_cycle_order_with_nothing_missing(run, tmp_path):
    a, b = run.chunk_span(5)
    _, c = run.chunk_span(6)
    p = tmp_path / "swap.mcap"
    p.write_bytes(run.data[:a] + run.data[b:c] + run.data[a:b] + run.data[c:])
    log = read_log(p)
    assert log.cycles.tobytes() == run.full.cycles.tobytes()
    assert log.reordered > 0 and any("out of cycle-number order" in w for w in log.warnings)
    assert [e["t_s"] for e in log.events] == sorted(e["t_s"] for e in log.events)
    r = metrics.analyze(log)
    rec = r["recorder"]
    assert rec["missing_records"] == 0 and rec["cycle_gaps"] == 0 and rec["dropped"] == 0
    assert rec["damaged"] and rec["reordered_records"] == log.reordered and r["state"] == "completed"


def test_a_log_cut_while_tracking_says_so_and_salvage_keeps_it_cut(run, tmp_path, capsys):
    k = 6
    cut = run.chunks[k].chunk_start_offset + run.chunks[k].chunk_length // 2
    p = tmp_path / "cut.mcap"
    p.write_bytes(run.data[:cut])
    log = read_log(p)
    assert log.truncated and int(log.cycles["state"][-1]) == STATE_CODES["tracking"]
    assert len(log.cycles) == sum(len(x) for x in run.chunk_cycles[:k])
    r = metrics.analyze(log)
    assert r["state"] == "truncated while tracking" and r["recorder"]["truncated"]

    report = salvage_cli(p, capsys)
    assert report["source_truncated"] and report["bytes_lost"] > 0
    out = Path(report["output"])
    assert mcap_message_count(out) == report["messages_recovered"]
    fixed = read_log(out)
    assert fixed.truncated, "a salvaged cut log must still read truncated"
    assert fixed.bytes_lost == report["bytes_lost"] and fixed.cycles.tobytes() == log.cycles.tobytes()
    assert any("which was truncated" in w for w in fixed.warnings)
    r2 = metrics.analyze(fixed)
    assert r2["state"] == "truncated while tracking" and r2["recorder"]["salvaged"]
    # salvaging the salvaged file again keeps the mark (and does not stack two)
    again = salvage(out, tmp_path / "again.mcap")
    twice = read_log(tmp_path / "again.mcap")
    assert twice.truncated and twice.bytes_lost == fixed.bytes_lost and again.cycles_recovered == len(log.cycles)


def test_a_log_closed_without_an_end_state_does_not_read_stopped(tmp_path):
    p = write_log(
        tmp_path / "open.mcap",
        blank_cycles(500),
        events=[{"t_s": 0.0, "kind": "state", "from": "starting", "to": "tracking"}],
    )
    r = metrics.analyze(read_log(p))
    assert r["state"] == "ended while tracking"


def test_damage_outside_the_chunks_is_caught_by_the_data_section_crc_when_written(tmp_path):
    """Metadata records carry no CRC of their own; a writer that records the data-section CRC
    (mcap's enable_data_crcs) makes a flip there visible. sepa's writer does not record it yet."""
    from mcap.writer import Writer

    p = tmp_path / "crc.mcap"
    with open(p, "wb") as f:
        w = Writer(f, enable_data_crcs=True)
        w.start(profile="", library="test")
        w.add_metadata("sepa", {"rate_hz": "1000.0", "run_id": "x"})
        s = w.register_schema("sepa.Event", "jsonschema", b"{}")
        ch = w.register_channel("/sepa/events", "json", s)
        w.add_message(ch, log_time=0, data=b'{"t_s": 0.0, "kind": "mark"}', publish_time=0)
        w.finish()
    good = read_log(p)
    assert not good.damaged and good.metadata["sepa"]["rate_hz"] == "1000.0"
    data = bytearray(p.read_bytes())
    at = data.index(b"1000.0")
    data[at + 3] ^= 0x01  # "1000.0" -> "1001.0": still a valid metadata record
    p.write_bytes(bytes(data))
    bad = read_log(p)
    assert bad.metadata["sepa"]["rate_hz"] == "1001.0"
    assert bad.damaged and any("data section fails its CRC" in w for w in bad.warnings)


def test_a_damaged_rate_in_the_metadata_is_warned_about(tmp_path):
    p = write_log(
        tmp_path / "rate.mcap", blank_cycles(2000), metadata={"rate_hz": "1004.0"}
    )  # a 1-bit flip of "1000.0"
    log = read_log(p)
    assert any("rate_hz 1004.0 disagrees" in w for w in log.warnings)
    assert not any("rate_hz" in w for w in read_log(write_log(tmp_path / "ok.mcap", blank_cycles(2000))).warnings)


def test_losing_the_first_chunk_keeps_the_rest_readable_through_the_summarys_channels(run, tmp_path):
    """The schemas and channels are in the first chunk; the summary repeats them."""
    at = run.chunks[0].chunk_start_offset + 9 + 8 + 8 + 8 + 4 + 4
    bad = bytearray(run.data)
    bad[at + 2] ^= 0x10
    bad[0] ^= 0x01  # and the MCAP magic
    p = tmp_path / "first.mcap"
    p.write_bytes(bytes(bad))
    log = read_log(p)
    want = run.full.cycles[~np.isin(run.full.cycles["cycle"], run.chunk_cycles[0])]
    assert len(want) and log.cycles.tobytes() == want.tobytes()
    assert {d["offset"] for d in log.damage} == {0, run.chunks[0].chunk_start_offset}


def test_metadata_whose_form_is_broken_is_reported_as_damage(tmp_path):
    p = write_log(tmp_path / "meta.mcap", blank_cycles(200), config_json='{"loop": {"rate_hz": 1000.0}}')
    data = bytearray(p.read_bytes())
    at = data.index(b'{"loop"')
    data[at] ^= 0x01  # '{' -> 'z': the configuration JSON no longer parses
    wall = data.index(b"start_wall_time_ns") + len(b"start_wall_time_ns") + 4 + 1
    data[wall] ^= 0x40  # a digit becomes a letter
    p.write_bytes(bytes(data))
    log = read_log(p)
    assert log.damaged and {d["what"] for d in log.damage} == {
        "a damaged sepa.config metadata record",
        "a damaged sepa metadata record",
    }
    assert log.start_wall_time_ns is None  # no crash on the damaged value
    r = metrics.analyze(log)  # analysed without the configuration, the damage reported
    assert r["recorder"]["damaged"] and r["cycles"] == 200


def test_a_damaged_length_field_before_the_first_chunk_loses_no_cycle(tmp_path):
    """A bit flipped in the length of the header record (or of a record before the first chunk) made
    the walk jump 64 KiB into the chunks and lose every cycle before the landing point (found by
    `make faults`' 20 000-example log fuzz). The header's length now comes from its own content, so
    this case is exact; the check that any other non-chunk record's length leads to a record header
    depends on the bytes it lands on and is exercised by the log fuzz."""
    from sepa.config import load_config
    from sepa.run import run_task

    path = tmp_path / "run.mcap"
    loaded = load_config(None, ["sim.time_base=lockstep", "recorder.chunk_bytes=32768", "recorder.compression=none"])
    run_task(loaded, log_path=path, duration_s=1.0)
    intact = read_log(path)
    data = bytearray(path.read_bytes())
    data[11] ^= 1  # bit 16 of the header record's length field: the walk would jump 64 KiB
    bad = tmp_path / "flip.mcap"
    bad.write_bytes(bytes(data))
    log = read_log(bad)
    assert log.damaged and log.warnings
    assert len(log.cycles) == len(intact.cycles), log.warnings
