"""Synthetic sepa logs: cycle records you choose, written as a real MCAP file with the real schema.

For tests with known answers and for the analysis benchmark. The file has what the recorder
writes (``sepa`` metadata with run id and part index, the resolved configuration under
``sepa.config``, the cycle/event/status channels with their schemas, chunks with message indexes,
a summary with statistics and chunk indexes) and is written with the mcap library's record
classes. Chunk bodies are built with numpy: one ``/sepa/cycle`` Message record per cycle is a
fixed-size row (:data:`sepa.recorder.reader.CYCLE_MESSAGE_DTYPE`), so an hour at 1 kHz
(3.6 M records) is written in a few seconds instead of the ~30 s a per-message writer takes.

    cycles = blank_cycles(2000, rate_hz=1000.0)         # t_s, cycle, tracking, drive enabled
    cycles["q_ref_rad"][:] = ...                          # fill what the test needs
    write_log(path, cycles, events=[{"t_s": 0.0, "kind": "state", ...}], config=cfg)
"""

from __future__ import annotations

import json
import struct
import uuid
import zlib
from pathlib import Path
from typing import Iterable, Mapping

import numpy as np
import zstandard
from mcap.data_stream import RecordBuilder
from mcap.opcode import Opcode
from mcap.records import (
    Attachment,
    AttachmentIndex,
    Channel,
    Chunk,
    ChunkIndex,
    DataEnd,
    Footer,
    Header,
    Message,
    MessageIndex,
    Metadata,
    MetadataIndex,
    Schema,
    Statistics,
    SummaryOffset,
)

from sepa import LOG_SCHEMA_VERSION, __version__
from sepa.record_layout import CDR_LE_HEADER, CYCLE_DTYPE, CYCLE_RECORD_SIZE, CYCLE_SCHEMA_NAME, CYCLE_SCHEMA_TEXT
from sepa.recorder.channels import (
    CYCLE_TOPIC,
    EVENT_JSON_SCHEMA,
    EVENT_SCHEMA_NAME,
    EVENT_TOPIC,
    META_CONFIG,
    META_SEPA,
    STATUS_JSON_SCHEMA,
    STATUS_SCHEMA_NAME,
    STATUS_TOPIC,
    log_time_base_ns,
)
from sepa.recorder.mcap_format import MCAP_MAGIC
from sepa.recorder.reader import CYCLE_MESSAGE_DTYPE
from sepa.states import STATE_CODES

_CYCLE_BODY_BYTES = CYCLE_MESSAGE_DTYPE.itemsize - 9
_INDEX_HEAD = struct.Struct("<BQHI")  # opcode, record length, channel id, entries byte length
_CH_CYCLE, _CH_EVENT, _CH_STATUS = 1, 2, 3


def blank_cycles(n: int, rate_hz: float = 1000.0, state: str = "tracking") -> np.ndarray:
    """n cycle records at ``rate_hz``: cycle index, t_s = ref_t_s = k/rate_hz, period_s (0 on the
    first), the given state, drive enabled, everything else 0. Returns a CYCLE_DTYPE array."""
    c = np.zeros(int(n), dtype=CYCLE_DTYPE)
    _set_headers(c)
    k = np.arange(int(n))
    c["cycle"] = k
    c["t_s"] = k / float(rate_hz)
    c["ref_t_s"] = c["t_s"]
    c["period_s"] = 1.0 / float(rate_hz)
    if n:
        c["period_s"][0] = 0.0
    c["state"] = STATE_CODES[state]
    c["drive_enable"] = 1
    return c


def _set_headers(c: np.ndarray) -> None:
    """Put the CDR encapsulation header in every record (a byte view: far faster than the void field)."""
    if len(c):
        c.view(np.uint8).reshape(len(c), CYCLE_RECORD_SIZE)[:, :4] = np.frombuffer(CDR_LE_HEADER, np.uint8)


#: the wall-clock start of a synthetic run unless told otherwise (2023-11-14T22:13:20Z), Unix ns
DEFAULT_START_WALL_TIME_NS = 1_700_000_000_000_000_000


def _t_ns(t_s: float) -> int:
    """Loop time s -> ns since the loop started (0 for negative or non-finite times)."""
    return int(t_s * 1e9 + 0.5) if 0.0 <= t_s < 1.8e10 else 0


def _json_message(channel: int, seq: int, msg: Mapping, base_ns: int) -> Message:
    t_ns = base_ns + _t_ns(float(msg.get("t_s", 0.0)))
    return Message(
        channel_id=channel, log_time=t_ns, data=json.dumps(dict(msg)).encode(), publish_time=t_ns, sequence=seq
    )


def _message_rows(cycles: np.ndarray, base_ns: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """The Message records of these cycles as CYCLE_MESSAGE_DTYPE rows, and their log times
    (``base_ns`` + loop time, ns)."""
    t = cycles["t_s"]
    log_ns = np.where((t >= 0.0) & (t < 1.8e10), np.floor(t * 1e9 + 0.5), 0.0).astype(np.uint64)
    log_ns += np.uint64(base_ns)
    rows = np.empty(len(cycles), dtype=CYCLE_MESSAGE_DTYPE)
    rows["op"] = int(Opcode.MESSAGE)
    rows["len"] = _CYCLE_BODY_BYTES
    rows["ch"] = _CH_CYCLE
    rows["seq"] = (cycles["cycle"] & np.uint64(0xFFFFFFFF)).astype(np.uint32)
    rows["log"] = log_ns
    rows["pub"] = log_ns
    rows["payload"] = cycles
    return rows, log_ns


def _index_record(channel: int, log_ns: np.ndarray, offsets: np.ndarray) -> bytes:
    entries = np.empty((len(log_ns), 2), dtype="<u8")
    entries[:, 0] = log_ns
    entries[:, 1] = offsets
    body = entries.tobytes()
    return _INDEX_HEAD.pack(int(Opcode.MESSAGE_INDEX), 2 + 4 + len(body), channel, len(body)) + body


def write_log(
    path: Path | str,
    cycles: np.ndarray,
    *,
    events: Iterable[Mapping] = (),
    status: Iterable[Mapping] = (),
    rate_hz: float = 1000.0,
    config_json: str | None = None,
    config_text: str | None = None,
    run_id: str | None = None,
    part_index: int = 0,
    first_part: str | None = None,
    lockstep: bool = True,
    metadata: Mapping[str, str] | None = None,
    chunk_records: int = 2600,
    compression: str = "zstd",
    start_wall_time_ns: int = DEFAULT_START_WALL_TIME_NS,
    log_schema_version: int = LOG_SCHEMA_VERSION,
    data_crc: bool = False,
) -> Path:
    """Write ``cycles`` (a CYCLE_DTYPE array) and the JSON ``events``/``status`` (dicts with ``t_s``)
    as one MCAP part. ``config_json``: the resolved configuration (``sepa.config.resolved_json``),
    stored as the ``sepa.config`` metadata record; ``config_text`` is attached as ``config.toml``.
    ``chunk_records`` cycle records per chunk (2600 ≈ the recorder's 1 MiB chunks).
    ``start_wall_time_ns``: the run's wall-clock start (Unix ns); message log times are it plus the
    loop time, as the recorder writes them (log_schema_version 2). ``log_schema_version`` 1 writes
    a log as older sepa versions did: log times are the loop time (tests of reading old logs).
    ``data_crc``: write the data-section CRC in the DataEnd, as the recorder does (the reader then
    checks it: the benchmark's log costs what a recorded one does). Returns the path. Existing files are overwritten (test data)."""
    path = Path(path)
    if cycles.dtype != CYCLE_DTYPE:
        raise TypeError(f"cycles must have dtype CYCLE_DTYPE, got {cycles.dtype}")
    if compression not in ("zstd", ""):
        raise ValueError(f"compression must be 'zstd' or '' (none), got {compression!r}")
    cycles = np.ascontiguousarray(cycles)
    if not cycles.flags.writeable:
        cycles = cycles.copy()
    _set_headers(cycles)
    events = sorted((dict(e) for e in events), key=lambda e: float(e.get("t_s", 0.0)))
    status = sorted((dict(s) for s in status), key=lambda s: float(s.get("t_s", 0.0)))
    sepa = {
        "log_schema_version": str(int(log_schema_version)),
        "sepa_version": __version__,
        "run_id": run_id or uuid.uuid4().hex,
        "part_index": str(part_index),
        "first_part": first_part or path.name,
        "start_wall_time_ns": str(int(start_wall_time_ns)),
        "lockstep": "true" if lockstep else "false",
        "cycle_schema": CYCLE_SCHEMA_NAME,
        "cycle_record_bytes": str(CYCLE_RECORD_SIZE),
        "recorder_compression": compression or "none",
        "rate_hz": repr(float(rate_hz)),
        "config_name": "config.toml" if config_text is not None else "",
    }
    sepa.update(metadata or {})
    base_ns = log_time_base_ns(sepa)

    out = bytearray(MCAP_MAGIC)
    rb = RecordBuilder()

    def flush() -> int:
        start = len(out)
        out.extend(rb.end())
        return start

    Header(profile="", library=f"sepa-synthetic/{__version__}").write(rb)
    flush()
    schemas = [
        Schema(id=1, name=CYCLE_SCHEMA_NAME, encoding="ros2msg", data=CYCLE_SCHEMA_TEXT.encode()),
        Schema(id=2, name=EVENT_SCHEMA_NAME, encoding="jsonschema", data=EVENT_JSON_SCHEMA.encode()),
        Schema(id=3, name=STATUS_SCHEMA_NAME, encoding="jsonschema", data=STATUS_JSON_SCHEMA.encode()),
    ]
    channels = [
        Channel(id=_CH_CYCLE, topic=CYCLE_TOPIC, message_encoding="cdr", schema_id=1, metadata={}),
        Channel(id=_CH_EVENT, topic=EVENT_TOPIC, message_encoding="json", schema_id=2, metadata={}),
        Channel(id=_CH_STATUS, topic=STATUS_TOPIC, message_encoding="json", schema_id=3, metadata={}),
    ]
    for s in schemas:
        s.write(rb)
    for c in channels:
        c.write(rb)
    flush()
    meta_records = [(META_SEPA, sepa)]
    if config_json is not None:
        meta_records.append((META_CONFIG, {"json": config_json}))
    metadata_indexes = []
    for name, data in meta_records:
        Metadata(name=name, metadata=data).write(rb)
        n = rb.count
        metadata_indexes.append(MetadataIndex(offset=flush(), length=n, name=name))
    attachment_indexes = []
    if config_text is not None:
        att = Attachment(
            create_time=int(start_wall_time_ns),
            log_time=base_ns,
            name="config.toml",
            media_type="application/toml",
            data=config_text.encode(),
        )
        att.write(rb)
        n = rb.count
        off = flush()
        attachment_indexes.append(
            AttachmentIndex(
                offset=off,
                length=n,
                log_time=att.log_time,
                create_time=att.create_time,
                data_size=len(att.data),
                name=att.name,
                media_type=att.media_type,
            )
        )

    counts = {_CH_CYCLE: 0, _CH_EVENT: 0, _CH_STATUS: 0}
    chunk_indexes = []
    t_min: int | None = None
    t_max = 0
    seq = 0
    ei = si = 0
    n = len(cycles)
    step = max(1, int(chunk_records))
    starts = list(range(0, n, step)) or [0]
    compressor = zstandard.ZstdCompressor()
    for k, k0 in enumerate(starts):
        k1 = min(n, k0 + step)
        last = k == len(starts) - 1
        rows, log_ns = _message_rows(cycles[k0:k1], base_ns)
        body = bytearray(rows.tobytes())
        offsets = {_CH_CYCLE: (log_ns, np.arange(k1 - k0, dtype=np.uint64) * CYCLE_MESSAGE_DTYPE.itemsize)}
        t_hi = float(cycles["t_s"][k1]) if not last else np.inf
        extra: dict[int, list[tuple[int, int]]] = {}
        for channel, items, idx_name in ((_CH_EVENT, events, "e"), (_CH_STATUS, status, "s")):
            i = ei if idx_name == "e" else si
            while i < len(items) and (last or float(items[i].get("t_s", 0.0)) < t_hi):
                seq += 1
                msg = _json_message(channel, seq, items[i], base_ns)
                mb = RecordBuilder()
                msg.write(mb)
                extra.setdefault(channel, []).append((msg.log_time, len(body)))
                body.extend(mb.end())
                i += 1
            if idx_name == "e":
                ei = i
            else:
                si = i
        if k1 == k0 and not extra:
            continue
        times = [int(log_ns.min()), int(log_ns.max())] if len(log_ns) else []
        for entries in extra.values():
            times += [t for t, _ in entries]
        lo, hi = min(times), max(times)
        t_min = lo if t_min is None else min(t_min, lo)
        t_max = max(t_max, hi)
        data = bytes(body)
        packed = compressor.compress(data) if compression == "zstd" else data
        chunk = Chunk(
            compression=compression,
            data=packed,
            message_start_time=lo,
            message_end_time=hi,
            uncompressed_crc=zlib.crc32(data),
            uncompressed_size=len(data),
        )
        chunk.write(rb)
        chunk_len = rb.count
        chunk_start = flush()
        index_start = len(out)
        index_offsets = {}
        if k1 > k0:
            index_offsets[_CH_CYCLE] = len(out)
            out.extend(_index_record(_CH_CYCLE, *offsets[_CH_CYCLE]))
            counts[_CH_CYCLE] += k1 - k0
        for channel, entries in extra.items():
            index_offsets[channel] = len(out)
            MessageIndex(channel_id=channel, records=entries).write(rb)
            flush()
            counts[channel] += len(entries)
        chunk_indexes.append(
            ChunkIndex(
                message_start_time=lo,
                message_end_time=hi,
                chunk_start_offset=chunk_start,
                chunk_length=chunk_len,
                message_index_offsets=index_offsets,
                message_index_length=len(out) - index_start,
                compression=compression,
                compressed_size=len(packed),
                uncompressed_size=len(data),
            )
        )

    DataEnd(data_section_crc=zlib.crc32(out) if data_crc else 0).write(rb)
    flush()
    summary_start = len(out)
    sb = RecordBuilder()
    groups = []

    def group(opcode, records) -> None:
        g0 = sb.count
        for r in records:
            r.write(sb)
        if sb.count > g0:
            groups.append(
                SummaryOffset(group_opcode=opcode, group_start=summary_start + g0, group_length=sb.count - g0)
            )

    group(Opcode.SCHEMA, schemas)
    group(Opcode.CHANNEL, channels)
    group(
        Opcode.STATISTICS,
        [
            Statistics(
                message_count=sum(counts.values()),
                schema_count=len(schemas),
                channel_count=len(channels),
                attachment_count=len(attachment_indexes),
                metadata_count=len(metadata_indexes),
                chunk_count=len(chunk_indexes),
                message_start_time=t_min or 0,
                message_end_time=t_max,
                channel_message_counts=counts,
            )
        ],
    )
    group(Opcode.CHUNK_INDEX, chunk_indexes)
    group(Opcode.ATTACHMENT_INDEX, attachment_indexes)
    group(Opcode.METADATA_INDEX, metadata_indexes)
    offsets_start = summary_start + sb.count
    for g in groups:
        g.write(sb)
    summary = sb.end()
    crc = zlib.crc32(summary)
    crc = zlib.crc32(struct.pack("<BQQQ", Opcode.FOOTER, 20, summary_start, offsets_start), crc)
    out.extend(summary)
    Footer(summary_start=summary_start, summary_offset_start=offsets_start, summary_crc=crc).write(rb)
    flush()
    out.extend(MCAP_MAGIC)
    path.write_bytes(bytes(out))
    return path


def chunk_ends(path: Path | str) -> list[tuple[int, int]]:
    """(end offset of each chunk record, cycles in that chunk and all before it),
    from the file's own summary: how many cycles a file cut at a byte offset still holds completely."""
    from mcap.reader import make_reader

    with open(path, "rb") as f:
        summary = make_reader(f).get_summary()
    out = []
    total = 0
    for ci in sorted(summary.chunk_indexes, key=lambda c: c.chunk_start_offset):
        with open(path, "rb") as f:
            f.seek(ci.chunk_start_offset)
            raw = f.read(ci.chunk_length)
        chunk = Chunk.read(_stream(raw[9:]))
        data = (
            zstandard.ZstdDecompressor().decompress(chunk.data, max_output_size=chunk.uncompressed_size)
            if chunk.compression == "zstd"
            else chunk.data
        )
        p = 0
        n = 0
        while p < len(data):
            op, length = struct.unpack_from("<BQ", data, p)
            if op == Opcode.MESSAGE and struct.unpack_from("<H", data, p + 9)[0] == _CH_CYCLE:
                n += 1
            p += 9 + length
        total += n
        out.append((ci.chunk_start_offset + ci.chunk_length, total))
    return out


def _stream(data: bytes):
    import io

    from mcap.data_stream import ReadDataStream

    return ReadDataStream(io.BytesIO(data))
