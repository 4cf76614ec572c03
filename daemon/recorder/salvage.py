"""Rewrite a truncated MCAP log (writer killed, disk full, power cut) into a valid one.

The complete records before the cut are copied byte for byte (chunks stay compressed as they
were), then a new DataEnd, a full summary section (schemas, channels, statistics, chunk,
attachment and metadata indexes, summary offsets) and the footer are appended. So the result has
every complete message, schema, channel, metadata record and attachment of the source, and any
MCAP reader (the mcap library's indexed SeekingReader included) reads it completely.
"""

from __future__ import annotations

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
    MetadataIndex,
    Statistics,
    SummaryOffset,
)

from sepa.errors import SepaError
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
    last_t_s: float | None          #: t_s of the last recovered cycle, s (None: no cycles)
    events_recovered: int = 0
    status_recovered: int = 0
    chunks: int = 0
    source_truncated: bool = False  #: False when the source was already a complete file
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
            "warnings": self.warnings,
        }


def salvage(src: Path | str, dst: Path | str, overwrite: bool = False) -> SalvageReport:
    """Write a valid MCAP file ``dst`` with everything complete in ``src``.

    Raises SalvageError when ``src`` holds no complete MCAP header, when ``dst`` is ``src``, or
    when ``dst`` exists and ``overwrite`` is False; LogReadError when ``src`` is not MCAP.
    """
    src, dst = Path(src), Path(dst)
    if dst.exists() and dst.resolve() == src.resolve():
        raise SalvageError(f"salvage: the output {dst} is the input file; give another output path")
    if dst.exists() and not overwrite:
        raise SalvageError(f"salvage: {dst} already exists (not overwritten)")
    scan = scan_file(src, decode=False, validate_crcs=True)
    if scan.header is None:
        raise SalvageError(f"salvage: {src} ({scan.size} bytes) is cut before the end of its MCAP "
                           "header: nothing to recover")
    data_end = scan.data_end if scan.data_end is not None else scan.good_end
    tmp = dst.with_name(f".{dst.name}.salvage-{os.getpid()}")
    try:
        with open(src, "rb") as fin, open(tmp, "wb") as fout:
            left = data_end
            while left:
                block = fin.read(min(left, 1 << 22))
                if not block:
                    raise SalvageError(f"salvage: {src} shrank while being read")
                fout.write(block)
                left -= len(block)
            fout.write(_tail(scan, data_end))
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
        bytes_lost=scan.bytes_lost if scan.data_end is None else 0,
        last_t_s=scan.cycles.last_t_s,
        events_recovered=by_topic.get("/sepa/events", 0),
        status_recovered=by_topic.get("/sepa/status", 0),
        chunks=len(scan.chunks),
        source_truncated=scan.truncated,
        warnings=list(scan.warnings),
    )


def _tail(scan: FileScan, data_end: int) -> bytes:
    """DataEnd + summary section + footer + magic for a data section ending at data_end."""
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
            offsets.append(SummaryOffset(group_opcode=opcode, group_start=summary_start + start,
                                         group_length=sb.count - start))

    used_channels = {c for c in scan.channels}
    group(Opcode.SCHEMA, [scan.schemas[i] for i in sorted(scan.schemas)])
    group(Opcode.CHANNEL, [scan.channels[i] for i in sorted(used_channels)])
    group(Opcode.STATISTICS, [Statistics(
        message_count=scan.message_count,
        schema_count=len(scan.schemas),
        channel_count=len(scan.channels),
        attachment_count=len(scan.attachments),
        metadata_count=len(scan.metadata),
        chunk_count=len(scan.chunks),
        message_start_time=scan.time_min or 0,
        message_end_time=scan.time_max or 0,
        channel_message_counts=dict(scan.msg_counts),
    )])
    chunk_indexes = []
    for c in scan.chunks:
        complete = c.channels <= set(c.index_offsets)  # every channel of the chunk has its index
        chunk_indexes.append(ChunkIndex(
            message_start_time=c.message_start_time,
            message_end_time=c.message_end_time,
            chunk_start_offset=c.offset,
            chunk_length=c.length,
            message_index_offsets=dict(c.index_offsets) if complete else {},
            message_index_length=c.index_length if complete else 0,
            compression=c.compression,
            compressed_size=c.compressed_size,
            uncompressed_size=c.uncompressed_size,
        ))
    group(Opcode.CHUNK_INDEX, chunk_indexes)
    group(Opcode.ATTACHMENT_INDEX, [AttachmentIndex(
        offset=off, length=length, log_time=a.log_time, create_time=a.create_time,
        data_size=len(a.data), name=a.name, media_type=a.media_type) for a, off, length in scan.attachments])
    group(Opcode.METADATA_INDEX, [MetadataIndex(offset=off, length=length, name=name)
                                  for name, _, off, length in scan.metadata])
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
