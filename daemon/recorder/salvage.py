"""Rewrite a truncated or damaged MCAP log (writer killed, disk full, power cut, bad sectors)
into a valid one.

Every intact data-section record of the source is copied byte for byte, in file order (chunks
stay compressed as they were); damaged byte ranges and chunks repeated byte for byte are left out
(:class:`sepa.recorder.reader.FileScan` finds them). Then a ``sepa.salvage`` metadata record
saying what the source had lost (truncation, bytes lost, damaged ranges), a new DataEnd, a full
summary section (schemas, channels, statistics, chunk, attachment and metadata indexes, summary
offsets) and the footer are appended. So the result has every intact message, schema, channel,
metadata record and attachment of the source, any MCAP reader (the mcap library's indexed
SeekingReader included) reads it completely, and ``read_log`` of it still reports the source's
truncation and damage (``Log.truncated``, ``Log.salvaged``).
"""

from __future__ import annotations

import bisect
import json
import os
import struct
import zlib
from dataclasses import dataclass, field
from pathlib import Path

from mcap.data_stream import RecordBuilder
from mcap.opcode import Opcode
from mcap.records import (
    AttachmentIndex,
    ChunkIndex,
    DataEnd,
    Footer,
    Header,
    Metadata,
    MetadataIndex,
    Statistics,
    SummaryOffset,
)

from sepa.errors import SepaError
from sepa.recorder.channels import META_SALVAGE
from sepa.recorder.reader import MCAP_MAGIC, FileScan, LogReadError, scan_file


class SalvageError(SepaError):
    """Nothing could be salvaged, or the destination is unusable (message says why)."""


@dataclass
class SalvageReport:
    """What a salvage recovered. ``bytes_lost``: bytes of the source after its last complete
    data record (0 when only the summary was missing)."""

    messages_recovered: int
    cycles_recovered: int
    bytes_lost: int
    last_t_s: float | None  #: t_s of the last recovered cycle, s (None: no cycles)
    events_recovered: int = 0
    status_recovered: int = 0
    chunks: int = 0
    source_truncated: bool = False  #: False when the source was already a complete file
    bytes_damaged: int = 0  #: bytes of damaged or repeated records left out
    damage: list[dict] = field(default_factory=list)  #: {"offset", "length", "what"} left out
    warnings: list[str] = field(default_factory=list)

    def as_dict(self) -> dict:
        return {
            "messages_recovered": self.messages_recovered,
            "cycles_recovered": self.cycles_recovered,
            "events_recovered": self.events_recovered,
            "status_recovered": self.status_recovered,
            "bytes_lost": self.bytes_lost,
            "last_t_s": self.last_t_s,
            "chunks": self.chunks,
            "source_truncated": self.source_truncated,
            "bytes_damaged": self.bytes_damaged,
            "damage": self.damage,
            "warnings": self.warnings,
        }


@dataclass
class Intact:
    """A log with nothing to salvage: complete, footer and summary in place, no damage."""

    cycles: int
    salvaged_copy: bool  #: the file is itself the output of an earlier salvage


def intact(src: Path | str) -> Intact | None:
    """``Intact`` when ``src`` is a complete MCAP log with nothing to salvage (ends in its footer,
    every record read whole, CRCs good, no damage or repeats), else None. LogReadError when
    ``src`` is not MCAP."""
    scan = scan_file(Path(src), decode=False, validate_crcs=True)
    if not scan.footer_ok or scan.truncated or scan.data_end is None or scan.header is None:
        return None
    if scan.damage or scan.warnings or scan.duplicate_chunks or scan.bytes_damaged:
        return None
    return Intact(cycles=scan.cycle_count, salvaged_copy=any(name == META_SALVAGE for name, *_ in scan.metadata))


def salvage(src: Path | str, dst: Path | str, overwrite: bool = False) -> SalvageReport:
    """Write a valid MCAP file ``dst`` with everything complete and intact in ``src``.

    Raises SalvageError when ``src`` holds neither a complete MCAP header nor an intact chunk,
    when ``dst`` is ``src``, or
    when ``dst`` exists and ``overwrite`` is False; LogReadError when ``src`` is not MCAP.
    """
    src, dst = Path(src), Path(dst)
    if dst.exists() and dst.resolve() == src.resolve():
        raise SalvageError(f"salvage: the output {dst} is the input file; give another output path")
    if dst.exists() and not overwrite:
        raise SalvageError(f"salvage: {dst} already exists (not overwritten)")
    scan = scan_file(src, decode=False, validate_crcs=True)
    if scan.header is None and not scan.chunks:
        raise SalvageError(
            f"salvage: {src} ({scan.size} bytes) is cut before the end of its MCAP header: nothing to recover"
        )
    old_marks = {off for name, _, off, _ in scan.metadata if name == META_SALVAGE}
    end = scan.data_end if scan.data_end is not None else scan.good_end
    spans = _merge([sp for sp in scan.spans if sp[0] < end and sp[0] not in old_marks])
    prior = _prior_mark(scan)
    bytes_lost = (scan.bytes_lost if scan.data_end is None else 0) + int(prior.get("bytes_lost", "0") or 0)
    damage = [{"offset": d["offset"], "length": d["length"], "what": d["what"]} for d in scan.damage]
    try:
        damage = json.loads(prior.get("damage", "[]")) + damage
    except ValueError:
        pass
    mark = {
        "source": str(src),
        "source_bytes": str(scan.size),
        "truncated": "true" if scan.truncated or prior.get("truncated") == "true" else "false",
        "bytes_lost": str(bytes_lost),
        "bytes_damaged": str(scan.bytes_damaged + int(prior.get("bytes_damaged", "0") or 0)),
        "damage": json.dumps(damage),
        "cycles_recovered": str(scan.cycle_count),
        # what the source's summary counted (0: unknown) and the records its damage cost
        "cycles_expected": prior.get("cycles_expected") or str(scan.expected_cycles),
        "records_lost_to_damage": str(int(prior.get("records_lost_to_damage", "0") or 0) + scan.records_lost_to_damage),
    }
    tmp = dst.with_name(f".{dst.name}.salvage-{os.getpid()}")
    try:
        with open(src, "rb") as fin, open(tmp, "wb") as fout:
            fout.write(MCAP_MAGIC)
            at = len(MCAP_MAGIC)
            if scan.header is None:  # the header itself was damaged: a new one
                hb = RecordBuilder()
                Header(profile="", library="sepa log salvage").write(hb)
                head = hb.end()
                fout.write(head)
                at += len(head)
            new_starts = []
            for a, b in spans:
                new_starts.append(at)
                fin.seek(a)
                left = b - a
                while left:
                    block = fin.read(min(left, 1 << 22))
                    if not block:
                        raise SalvageError(f"salvage: {src} shrank while being read")
                    fout.write(block)
                    left -= len(block)
                at += b - a
            moved = _Mover(spans, new_starts)
            rb = RecordBuilder()
            Metadata(name=META_SALVAGE, metadata=mark).write(rb)
            mark_record = rb.end()
            fout.write(mark_record)
            fout.write(_tail(scan, at + len(mark_record), moved, (at, len(mark_record))))
            fout.flush()
            os.fsync(fout.fileno())
        os.replace(tmp, dst)
    finally:
        if tmp.exists():
            tmp.unlink()
    counts = scan.msg_counts
    by_topic: dict[str, int] = {}
    for ch, n in counts.items():
        topic = scan.channels[ch].topic if ch in scan.channels else f"#{ch}"
        by_topic[topic] = by_topic.get(topic, 0) + n
    return SalvageReport(
        messages_recovered=scan.message_count,
        cycles_recovered=scan.cycle_count,
        bytes_lost=bytes_lost,
        last_t_s=scan.cycles.last_t_s,
        events_recovered=by_topic.get("/sepa/events", 0),
        status_recovered=by_topic.get("/sepa/status", 0),
        chunks=len(scan.chunks),
        source_truncated=scan.truncated,
        bytes_damaged=scan.bytes_damaged,
        damage=damage,
        warnings=list(scan.warnings),
    )


def _merge(spans: list[tuple[int, int]]) -> list[tuple[int, int]]:
    """Adjacent (start, end) ranges joined (so the copy is a few large reads)."""
    out: list[tuple[int, int]] = []
    for a, b in spans:
        if out and out[-1][1] == a:
            out[-1] = (out[-1][0], b)
        else:
            out.append((a, b))
    return out


class _Mover:
    """Maps an offset of a kept record in the source to its offset in the salvaged file."""

    def __init__(self, spans: list[tuple[int, int]], new_starts: list[int]):
        self.starts = [a for a, _ in spans]
        self.spans = spans
        self.new_starts = new_starts

    def __call__(self, offset: int) -> int:
        i = bisect.bisect_right(self.starts, offset) - 1
        a, b = self.spans[i]
        assert a <= offset < b, offset
        return self.new_starts[i] + offset - a


def _prior_mark(scan: FileScan) -> dict[str, str]:
    """The ``sepa.salvage`` mark of a source that was itself salvaged (its losses carry over)."""
    return next((dict(d) for name, d, _, _ in scan.metadata if name == META_SALVAGE), {})


def _tail(scan: FileScan, data_end: int, moved: "_Mover", mark: tuple[int, int]) -> bytes:
    """DataEnd + summary section + footer + magic for a data section ending at data_end, whose
    records were moved by ``moved`` and which ends with the salvage mark (offset, length)."""
    rb = RecordBuilder()
    DataEnd(data_section_crc=0).write(rb)
    head = rb.end()
    summary_start = data_end + len(head)

    sb = RecordBuilder()
    offsets: list[SummaryOffset] = []

    def group(opcode: Opcode, records) -> None:
        start = sb.count
        for r in records:
            r.write(sb)
        if sb.count > start:
            offsets.append(
                SummaryOffset(group_opcode=opcode, group_start=summary_start + start, group_length=sb.count - start)
            )

    used_channels = {c for c in scan.channels}
    kept_meta = [(name, moved(off), length) for name, _, off, length in scan.metadata if name != META_SALVAGE]
    group(Opcode.SCHEMA, [scan.schemas[i] for i in sorted(scan.schemas)])
    group(Opcode.CHANNEL, [scan.channels[i] for i in sorted(used_channels)])
    group(
        Opcode.STATISTICS,
        [
            Statistics(
                message_count=scan.message_count,
                schema_count=len(scan.schemas),
                channel_count=len(scan.channels),
                attachment_count=len(scan.attachments),
                metadata_count=len(kept_meta) + 1,
                chunk_count=len(scan.chunks),
                message_start_time=scan.time_min or 0,
                message_end_time=scan.time_max or 0,
                channel_message_counts=dict(scan.msg_counts),
            )
        ],
    )
    chunk_indexes = []
    for c in scan.chunks:
        complete = c.channels <= set(c.index_offsets)  # every channel of the chunk has its index
        chunk_indexes.append(
            ChunkIndex(
                message_start_time=c.message_start_time,
                message_end_time=c.message_end_time,
                chunk_start_offset=moved(c.offset),
                chunk_length=c.length,
                message_index_offsets={ch: moved(o) for ch, o in c.index_offsets.items()} if complete else {},
                message_index_length=c.index_length if complete else 0,
                compression=c.compression,
                compressed_size=c.compressed_size,
                uncompressed_size=c.uncompressed_size,
            )
        )
    group(Opcode.CHUNK_INDEX, chunk_indexes)
    group(
        Opcode.ATTACHMENT_INDEX,
        [
            AttachmentIndex(
                offset=moved(off),
                length=length,
                log_time=a.log_time,
                create_time=a.create_time,
                data_size=len(a.data),
                name=a.name,
                media_type=a.media_type,
            )
            for a, off, length in scan.attachments
        ],
    )
    group(
        Opcode.METADATA_INDEX,
        [MetadataIndex(offset=off, length=length, name=name) for name, off, length in kept_meta]
        + [MetadataIndex(offset=mark[0], length=mark[1], name=META_SALVAGE)],
    )
    summary_offset_start = summary_start + sb.count
    for o in offsets:
        o.write(sb)
    summary = sb.end()
    crc = zlib.crc32(summary)
    crc = zlib.crc32(struct.pack("<BQQQ", Opcode.FOOTER, 8 + 8 + 4, summary_start, summary_offset_start), crc)
    fb = RecordBuilder()
    Footer(summary_start=summary_start, summary_offset_start=summary_offset_start, summary_crc=crc).write(fb)
    return head + summary + fb.end() + MCAP_MAGIC


__all__ = ["salvage", "SalvageReport", "SalvageError", "LogReadError"]
