"""Read sepa MCAP logs: cycles as one numpy structured array, plus events, status, metadata.

:func:`read_log` reads one file or the rotated parts of one run (ordered by their
``part_index`` metadata) and returns a :class:`Log`. A file cut short (a crash of the writer,
a full disk) is read up to its last complete record; ``Log.truncated`` is set and a warning says
how many bytes were lost. Reading never raises for a cut file; it raises :class:`LogReadError`
only for a file that is not MCAP at all or whose cycle schema is not this version's.

How it is fast: the file is walked record by record (the mcap library's record classes parse
headers, schemas, channels, metadata, attachments and chunks); inside each decompressed chunk,
runs of consecutive ``/sepa/cycle`` messages (all the same length) are recognised with numpy and
taken as one strided view of the records' payloads (no per-message Python work), and all views
are concatenated once into a ``CYCLE_DTYPE`` array. An hour at 1 kHz (3.6 M records) reads in
a few seconds (see daemon/recorder/benchmark.py).
"""

from __future__ import annotations

import io
import json
import mmap
import os
import struct
import zlib
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from mcap.data_stream import ReadDataStream
from mcap.exceptions import McapError
from mcap.opcode import Opcode
from mcap.reader import SeekingReader
from mcap.records import Attachment, Channel, Chunk, Header, Metadata, Schema

from sepa import LOG_SCHEMA_VERSION
from sepa.errors import SepaError
from sepa.record_layout import CYCLE_DTYPE, CYCLE_RECORD_SIZE, CYCLE_SCHEMA_NAME, CYCLE_SCHEMA_TEXT
from sepa.recorder.channels import CYCLE_TOPIC, EVENT_TOPIC, META_SEPA, STATUS_TOPIC

try:
    import zstandard
except ImportError:  # pragma: no cover - mcap depends on it
    zstandard = None
try:
    import lz4.frame as lz4_frame
except ImportError:  # pragma: no cover - mcap depends on it
    lz4_frame = None

MCAP_MAGIC = b"\x89MCAP0\r\n"
#: what a corrupt or cut record can raise while it is parsed or decompressed
_RECORD_ERRORS: tuple[type[BaseException], ...] = (
    McapError, struct.error, ValueError, UnicodeDecodeError, KeyError, IndexError, RuntimeError, EOFError,
) + ((zstandard.ZstdError,) if zstandard is not None else ())
_OPLEN = struct.Struct("<BQ")
_MSG_HDR = struct.Struct("<HIQQ")  # channel id, sequence, log time, publish time
_U16 = struct.Struct("<H")
#: one Message record of a /sepa/cycle message, as stored inside a chunk
CYCLE_MESSAGE_DTYPE = np.dtype([
    ("op", "u1"), ("len", "<u8"), ("ch", "<u2"), ("seq", "<u4"), ("log", "<u8"), ("pub", "<u8"),
    ("payload", CYCLE_DTYPE),
])
_CYCLE_MESSAGE_BYTES = CYCLE_MESSAGE_DTYPE.itemsize
_CYCLE_BODY_BYTES = _CYCLE_MESSAGE_BYTES - 9


class LogReadError(SepaError):
    """A file that cannot be read as a sepa log (message names the file and why)."""


@dataclass
class LogAttachment:
    """An attachment of the log (e.g. the configuration file). Times in ns."""

    name: str
    media_type: str
    data: bytes
    log_time_ns: int
    create_time_ns: int

    @property
    def text(self) -> str:
        return self.data.decode("utf-8", errors="replace")


@dataclass
class Log:
    """A log read back. ``cycles`` has dtype :data:`sepa.record_layout.CYCLE_DTYPE`."""

    cycles: np.ndarray
    events: list[dict]
    status: list[dict]
    metadata: dict[str, dict[str, str]]
    attachments: list[LogAttachment]
    truncated: bool
    warnings: list[str]
    paths: list[Path] = field(default_factory=list)  #: files read, in run order
    bytes_lost: int = 0  #: bytes after the last complete record, all files

    @property
    def rate_hz(self) -> float | None:
        value = self.metadata.get(META_SEPA, {}).get("rate_hz")
        return float(value) if value else None

    @property
    def start_wall_time_ns(self) -> int | None:
        value = self.metadata.get(META_SEPA, {}).get("start_wall_time_ns")
        return int(value) if value else None

    def events_of(self, kind: str) -> list[dict]:
        """Events of one kind, in log order."""
        return [e for e in self.events if e.get("kind") == kind]


@dataclass
class ChunkInfo:
    """Where a complete chunk is in the file and what it holds (for salvage's chunk index)."""

    offset: int
    length: int
    compression: str
    compressed_size: int
    uncompressed_size: int
    message_start_time: int
    message_end_time: int
    channels: set[int] = field(default_factory=set)
    index_offsets: dict[int, int] = field(default_factory=dict)
    index_length: int = 0


class _CycleSink:
    """Copies cycle payloads out of decompressed chunks into one growing byte matrix (one row per
    record), so each chunk can be freed at once; or, with keep=False, only counts them."""

    def __init__(self, keep: bool, expected: int = 0):
        self.keep = keep
        self.count = 0
        self.last_t_s: float | None = None
        self._rows = _alloc_rows(max(expected, 1024) if keep else 0)

    def _reserve(self, n: int) -> None:
        need = self.count + n
        if need > len(self._rows):
            grown = _alloc_rows(max(need, int(len(self._rows) * 1.5)))
            grown[: self.count] = self._rows[: self.count]
            self._rows = grown

    def add_rows(self, rows: np.ndarray) -> None:
        """rows: (k, CYCLE_RECORD_SIZE) uint8, possibly strided."""
        k = len(rows)
        self.last_t_s = struct.unpack_from("<d", rows[-1, 12:20].tobytes())[0]
        if self.keep:
            self._reserve(k)
            self._rows[self.count: self.count + k] = rows
        self.count += k

    def add_bytes(self, data: bytes) -> None:
        self.add_rows(np.frombuffer(data, dtype=np.uint8).reshape(1, CYCLE_RECORD_SIZE))

    def array(self) -> np.ndarray:
        rows = self._rows
        if len(rows) > self.count:
            if rows.flags.owndata:
                rows.resize((self.count, CYCLE_RECORD_SIZE), refcheck=False)  # in place, frees the rest
            else:
                rows = rows[: self.count]
        return rows.reshape(-1).view(CYCLE_DTYPE)


#: arrays at least this large are mapped with MAP_POPULATE: the kernel fills the pages in one go,
#: which on a VM is 2-3x faster than faulting them in one by one while copying
_POPULATE_BYTES = 64 << 20


def _alloc_rows(n: int) -> np.ndarray:
    """An uninitialised (n, CYCLE_RECORD_SIZE) uint8 matrix."""
    size = n * CYCLE_RECORD_SIZE
    populate = getattr(mmap, "MAP_POPULATE", 0)
    if size >= _POPULATE_BYTES and populate:
        try:
            m = mmap.mmap(-1, size, flags=mmap.MAP_PRIVATE | mmap.MAP_ANONYMOUS | populate)
            return np.frombuffer(m, dtype=np.uint8).reshape(n, CYCLE_RECORD_SIZE)
        except (OSError, ValueError):
            pass
    return np.empty((n, CYCLE_RECORD_SIZE), dtype=np.uint8)


class FileScan:
    """One pass over one MCAP file: everything complete in it, and where the cut is.

    ``decode=True`` keeps cycles, events and status; ``decode=False`` (salvage) only counts.
    """

    def __init__(self, path: Path, decode: bool = True, validate_crcs: bool = True,
                 sink: "_CycleSink | None" = None, peek: bool = False):
        self.path = Path(path)
        self.peek = peek  # stop at the first chunk: header, metadata, attachments only
        self.expected_cycles = 0  # from the summary's statistics, 0 when unknown
        self.validate_crcs = validate_crcs
        self.size = 0
        self.header: Header | None = None
        self.schemas: dict[int, Schema] = {}
        self.channels: dict[int, Channel] = {}
        self.metadata: list[tuple[str, dict[str, str], int, int]] = []
        self.attachments: list[tuple[Attachment, int, int]] = []
        self.chunks: list[ChunkInfo] = []
        self.msg_counts: dict[int, int] = {}
        self.time_min: int | None = None
        self.time_max: int | None = None
        self.decode = decode
        self.cycles = sink if sink is not None else _CycleSink(keep=False)
        self._cycles_before = self.cycles.count
        self.events: list[dict] = []
        self.status: list[dict] = []
        self.cycle_channel: int | None = None
        self.data_end: int | None = None  #: offset of the DataEnd record
        self.good_end = 0                  #: end of the last complete data-section record
        self.footer_ok = False
        self.truncated = False
        self.bytes_lost = 0
        self.warnings: list[str] = []
        self._warned: set[str] = set()

    # -- entry -----------------------------------------------------------------------------------

    def run(self) -> "FileScan":
        try:
            f = open(self.path, "rb")
        except OSError as exc:
            raise LogReadError(f"cannot read log {self.path}: {exc}") from exc
        with f:
            self.size = os.fstat(f.fileno()).st_size
            if self.peek or (self.decode and not self.cycles.keep):
                self.expected_cycles = _expected_cycles(f)
                f.seek(0)
                if not self.peek:
                    self.cycles = _CycleSink(keep=True, expected=self.expected_cycles)
            self._walk(f)
        return self

    @property
    def cycle_count(self) -> int:
        """Cycle records found in this file."""
        return self.cycles.count - self._cycles_before

    def _walk(self, f) -> None:
        magic = f.read(len(MCAP_MAGIC))
        if magic != MCAP_MAGIC:
            if len(magic) < len(MCAP_MAGIC) and MCAP_MAGIC.startswith(magic):
                self._cut(0, "the file ends inside the MCAP magic")
                return
            raise LogReadError(f"{self.path} is not an MCAP file (bad magic {magic[:8]!r})")
        pos = len(MCAP_MAGIC)
        self.good_end = pos
        in_summary = False
        while True:
            head = f.read(9)
            if len(head) < 9:
                if in_summary:
                    self._summary_cut(pos)
                else:
                    self._cut(pos, "no footer" if not head else "the file ends inside a record header")
                return
            op, length = _OPLEN.unpack(head)
            if op == 0 or length > self.size - pos - 9:
                why = ("zero bytes where a record should start" if op == 0
                       else f"a record (opcode {op:#04x}) longer than the rest of the file")
                if in_summary:
                    self._summary_cut(pos)
                else:
                    self._cut(pos, why)
                return
            body = f.read(length)
            start, pos = pos, pos + 9 + length
            if self.peek and op in (Opcode.CHUNK, Opcode.DATA_END, Opcode.MESSAGE):
                return
            if op == Opcode.FOOTER:
                tail = f.read(len(MCAP_MAGIC))
                if tail == MCAP_MAGIC:
                    self.footer_ok = True
                else:
                    self._summary_cut(start)
                return
            if in_summary:
                continue
            try:
                self._record(op, body, start, 9 + length)
            except _RECORD_ERRORS as exc:
                self._cut(start, f"unreadable record (opcode {op:#04x}): {exc}")
                return
            self.good_end = pos
            if op == Opcode.DATA_END:
                self.data_end = start
                in_summary = True

    def _cut(self, at: int, why: str) -> None:
        self.truncated = True
        self.bytes_lost = self.size - at
        if self.bytes_lost:
            self.warnings.append(
                f"{self.path}: truncated at byte {at} of {self.size} ({why}): the last "
                f"{self.bytes_lost} bytes hold no complete record and were not read; "
                f"{self.cycle_count} cycle records up to there were read")
        else:
            self.warnings.append(
                f"{self.path}: ends at byte {at} after a complete record but without a footer "
                f"(the writer did not finish): {self.cycle_count} cycle records were read; "
                "whatever the writer had not yet written is lost")

    def _summary_cut(self, at: int) -> None:
        self.truncated = True
        self.warnings.append(
            f"{self.path}: the data section is complete but the summary after byte {at} is cut "
            "(the writer was stopped while finishing): no records lost")

    def _warn_once(self, key: str, text: str) -> None:
        if key not in self._warned:
            self._warned.add(key)
            self.warnings.append(f"{self.path}: {text}")

    # -- records ---------------------------------------------------------------------------------

    def _record(self, op: int, body: bytes, start: int, total: int) -> None:
        if op == Opcode.CHUNK:
            self._chunk(body, start, total)
        elif op == Opcode.MESSAGE_INDEX:
            if self.chunks and len(body) >= 2:
                c = self.chunks[-1]
                c.index_offsets[_U16.unpack_from(body, 0)[0]] = start
                c.index_length += total
        elif op == Opcode.MESSAGE:
            ch, _seq, log_t, _pub = _MSG_HDR.unpack_from(body, 0)
            self._message(ch, log_t, body[_MSG_HDR.size:], None)
        elif op == Opcode.SCHEMA:
            self._schema(Schema.read(_stream(body)))
        elif op == Opcode.CHANNEL:
            self._channel(Channel.read(_stream(body)))
        elif op == Opcode.METADATA:
            m = Metadata.read(_stream(body))
            self.metadata.append((m.name, m.metadata, start, total))
        elif op == Opcode.ATTACHMENT:
            self.attachments.append((Attachment.read(_stream(body)), start, total))
        elif op == Opcode.HEADER:
            self.header = Header.read(_stream(body))
        # DataEnd handled by the caller; other records (indexes, statistics) are not needed

    def _schema(self, s: Schema) -> None:
        self.schemas[s.id] = s

    def _channel(self, c: Channel) -> None:
        self.channels[c.id] = c
        if c.topic != CYCLE_TOPIC:
            return
        schema = self.schemas.get(c.schema_id)
        ok = (schema is not None and schema.name == CYCLE_SCHEMA_NAME and schema.encoding == "ros2msg"
              and bytes(schema.data).decode("utf-8", "replace") == CYCLE_SCHEMA_TEXT
              and c.message_encoding == "cdr")
        if ok:
            self.cycle_channel = c.id
        elif self.decode:
            got = "no schema" if schema is None else f"schema {schema.name!r} ({schema.encoding})"
            raise LogReadError(
                f"{self.path}: {CYCLE_TOPIC} has {got} whose layout differs from this sepa's "
                f"record layout (log_schema_version {LOG_SCHEMA_VERSION}); read it with the sepa "
                "version that wrote it")

    def _chunk(self, body: bytes, start: int, total: int) -> None:
        chunk = _chunk_view(body)  # the Chunk record, its data a view of body (no copy)
        if chunk.compression == "zstd":
            if zstandard is None:
                raise LogReadError("zstd-compressed log but the zstandard package is missing")
            data = zstandard.ZstdDecompressor().decompress(chunk.data, max_output_size=chunk.uncompressed_size)
        elif chunk.compression == "lz4":
            if lz4_frame is None:
                raise LogReadError("lz4-compressed log but the lz4 package is missing")
            data = lz4_frame.decompress(chunk.data)
        elif chunk.compression == "":
            data = bytes(chunk.data)
        else:
            raise LogReadError(f"{self.path}: chunk at byte {start} uses unknown compression {chunk.compression!r}")
        if len(data) != chunk.uncompressed_size:
            self._warn_once(f"size{start}", f"chunk at byte {start} decompresses to {len(data)} bytes, "
                            f"expected {chunk.uncompressed_size}: skipped (corrupt)")
            return
        if self.validate_crcs and chunk.uncompressed_crc and zlib.crc32(data) != chunk.uncompressed_crc:
            self._warn_once(f"crc{start}", f"chunk at byte {start} fails its CRC: skipped (corrupt)")
            return
        info = ChunkInfo(offset=start, length=total, compression=chunk.compression,
                         compressed_size=len(chunk.data), uncompressed_size=chunk.uncompressed_size,
                         message_start_time=chunk.message_start_time, message_end_time=chunk.message_end_time)
        self._chunk_records(data, info)
        self.chunks.append(info)

    def _chunk_records(self, data: bytes, info: ChunkInfo) -> None:
        n = len(data)
        p = 0
        while p < n:
            if n - p < 9:
                raise ValueError("chunk ends inside a record header")
            op, length = _OPLEN.unpack_from(data, p)
            body = p + 9
            end = body + length
            if end > n:
                raise ValueError("a record runs past the end of its chunk")
            if op == Opcode.MESSAGE:
                ch = _U16.unpack_from(data, body)[0]
                info.channels.add(ch)
                if ch == self.cycle_channel and length == _CYCLE_BODY_BYTES:
                    p += self._cycle_run(data, p, n) * _CYCLE_MESSAGE_BYTES
                    continue
                ch, _seq, log_t, _pub = _MSG_HDR.unpack_from(data, body)
                self._message(ch, log_t, data[body + _MSG_HDR.size:end], info)
            elif op == Opcode.SCHEMA:
                self._schema(Schema.read(_stream(data[body:end])))
            elif op == Opcode.CHANNEL:
                self._channel(Channel.read(_stream(data[body:end])))
            p = end

    def _cycle_run(self, data: bytes, p: int, n: int) -> int:
        """Length of the run of cycle messages starting at p; its payloads go to the sink."""
        maxk = (n - p) // _CYCLE_MESSAGE_BYTES
        cid = self.cycle_channel
        k = 0
        window = 256
        while k < maxk:
            m = min(window, maxk - k)
            arr = np.frombuffer(data, dtype=CYCLE_MESSAGE_DTYPE, count=m, offset=p + k * _CYCLE_MESSAGE_BYTES)
            ok = (arr["op"] == Opcode.MESSAGE) & (arr["len"] == _CYCLE_BODY_BYTES) & (arr["ch"] == cid)
            if ok.all():
                k += m
                window *= 4
                continue
            k += int(np.argmin(ok))
            break
        run = np.frombuffer(data, dtype=CYCLE_MESSAGE_DTYPE, count=k, offset=p)
        rows = np.frombuffer(data, dtype=np.uint8, count=k * _CYCLE_MESSAGE_BYTES, offset=p)
        self.cycles.add_rows(rows.reshape(k, _CYCLE_MESSAGE_BYTES)[:, _CYCLE_MESSAGE_BYTES - CYCLE_RECORD_SIZE:])
        self.msg_counts[cid] = self.msg_counts.get(cid, 0) + k
        log = run["log"]
        lo, hi = int(log.min()), int(log.max())
        self.time_min = lo if self.time_min is None else min(self.time_min, lo)
        self.time_max = hi if self.time_max is None else max(self.time_max, hi)
        return k

    def _message(self, ch: int, log_t: int, data: bytes, info: ChunkInfo | None) -> None:
        self.msg_counts[ch] = self.msg_counts.get(ch, 0) + 1
        self.time_min = log_t if self.time_min is None else min(self.time_min, log_t)
        self.time_max = log_t if self.time_max is None else max(self.time_max, log_t)
        channel = self.channels.get(ch)
        if channel is None:
            self._warn_once(f"ch{ch}", f"messages on channel id {ch}, which has no channel record")
            return
        topic = channel.topic
        if topic == CYCLE_TOPIC:
            if ch == self.cycle_channel and len(data) == CYCLE_RECORD_SIZE:
                self.cycles.add_bytes(data)
            else:
                self._warn_once("cyclelen", f"{CYCLE_TOPIC} message of {len(data)} bytes (expected "
                                f"{CYCLE_RECORD_SIZE}): skipped")
            return
        if not self.decode or topic not in (EVENT_TOPIC, STATUS_TOPIC):
            return
        try:
            msg = json.loads(data)
        except ValueError:
            self._warn_once(f"json{topic}", f"{topic} message that is not JSON: skipped")
            return
        if not isinstance(msg, dict):
            msg = {"value": msg}
        msg.setdefault("t_s", log_t / 1e9)
        (self.events if topic == EVENT_TOPIC else self.status).append(msg)

    # -- results ---------------------------------------------------------------------------------

    @property
    def sepa_metadata(self) -> dict[str, str]:
        for name, data, _, _ in self.metadata:
            if name == META_SEPA:
                return data
        return {}

    @property
    def message_count(self) -> int:
        return sum(self.msg_counts.values())


def _expected_cycles(f) -> int:
    """Cycle count from the summary's statistics, when the file has an intact summary (a hint
    for preallocation only: 0 when unknown)."""
    try:
        summary = SeekingReader(f).get_summary()
        if summary is None or summary.statistics is None:
            return 0
        ids = [c.id for c in summary.channels.values() if c.topic == CYCLE_TOPIC]
        return sum(summary.statistics.channel_message_counts.get(i, 0) for i in ids)
    except Exception:  # noqa: BLE001 - a cut or odd footer: no hint, the walk will tell
        return 0


_CHUNK_HEAD = struct.Struct("<QQQII")  # start time, end time, uncompressed size, crc, compression length


def _chunk_view(body: bytes) -> Chunk:
    """Parse a Chunk record body (the layout mcap.records.Chunk.read reads) without copying its
    compressed data: ``data`` is a memoryview of ``body``."""
    start_t, end_t, size, crc, clen = _CHUNK_HEAD.unpack_from(body, 0)
    p = _CHUNK_HEAD.size
    compression = bytes(body[p:p + clen]).decode("utf-8")
    p += clen
    (dlen,) = struct.unpack_from("<Q", body, p)
    p += 8
    if p + dlen > len(body):
        raise ValueError("chunk data runs past the end of its record")
    return Chunk(compression=compression, data=memoryview(body)[p:p + dlen], message_end_time=end_t,
                 message_start_time=start_t, uncompressed_crc=crc, uncompressed_size=size)


def _stream(data) -> ReadDataStream:
    return ReadDataStream(io.BytesIO(data))


def scan_file(path: Path, decode: bool = True, validate_crcs: bool = True) -> FileScan:
    """Walk one MCAP file (see :class:`FileScan`)."""
    return FileScan(Path(path), decode=decode, validate_crcs=validate_crcs).run()


def find_parts(first: Path | str) -> list[Path]:
    """The parts of the run whose first part is ``first`` (``<stem>.mcap``) that exist, in order:
    ``<stem>.mcap`` (if not deleted), ``<stem>.001.mcap``, ``<stem>.002.mcap`` ..."""
    first = Path(first)
    if not first.name.endswith(".mcap"):
        raise LogReadError(f"{first}: a log file name ends in .mcap")
    stem = first.name[: -len(".mcap")]
    found: list[tuple[int, Path]] = [(0, first)] if first.exists() else []
    for p in first.parent.glob(f"{stem}.[0-9][0-9][0-9]*.mcap"):
        rest = p.name[len(stem) + 1: -len(".mcap")]
        if rest.isdigit():
            found.append((int(rest), p))
    return [p for _, p in sorted(found)]


def read_log(paths: list[Path] | Path | str, validate_crcs: bool = True) -> Log:
    """Read a log: one file, or the rotated parts of one run (any order; sorted by part index).

    A truncated part is read up to its last complete chunk (``truncated`` set, a warning says how
    many bytes were lost); missing parts (deleted by retention) and parts of different runs are
    warned about. Raises LogReadError for a missing file, a file that is not MCAP, or a cycle
    schema of another layout.
    """
    if isinstance(paths, (str, Path)):
        paths = [Path(paths)]
    paths = [Path(p) for p in paths]
    if not paths:
        raise LogReadError("read_log(): no log files given")
    warnings: list[str] = []
    if len(paths) > 1:  # order the parts first (their metadata is at the start of each file)
        peeks, warnings = _order_parts([FileScan(p, decode=False, peek=True).run() for p in paths])
        paths = [pk.path for pk in peeks]
        expected = sum(pk.expected_cycles for pk in peeks)
    else:
        expected = FileScan(paths[0], decode=False, peek=True).run().expected_cycles
    # one array for all parts, sized from the summaries when they are intact: no concatenation
    sink = _CycleSink(keep=True, expected=expected)
    scans = [FileScan(p, decode=True, validate_crcs=validate_crcs, sink=sink).run() for p in paths]
    for s in scans:
        warnings += s.warnings
    first_meta = next((s for s in scans if s.metadata), scans[0])
    metadata = {name: dict(data) for name, data, _, _ in first_meta.metadata}
    version = metadata.get(META_SEPA, {}).get("log_schema_version")
    if version is not None and version != str(LOG_SCHEMA_VERSION):
        warnings.append(f"log_schema_version {version} differs from this sepa's {LOG_SCHEMA_VERSION}")
    attachments: list[LogAttachment] = []
    seen: set[tuple[str, bytes]] = set()
    for s in scans:
        for a, _, _ in s.attachments:
            key = (a.name, a.data)
            if key not in seen:
                seen.add(key)
                attachments.append(LogAttachment(a.name, a.media_type, a.data, a.log_time, a.create_time))
    return Log(
        cycles=sink.array(),
        events=[e for s in scans for e in s.events],
        status=[m for s in scans for m in s.status],
        metadata=metadata,
        attachments=attachments,
        truncated=any(s.truncated for s in scans),
        warnings=warnings,
        paths=[s.path for s in scans],
        bytes_lost=sum(s.bytes_lost for s in scans),
    )


def _order_parts(scans: list[FileScan]) -> tuple[list[FileScan], list[str]]:
    warnings: list[str] = []
    keyed = []
    for i, s in enumerate(scans):
        meta = s.sepa_metadata
        idx = meta.get("part_index")
        keyed.append((meta.get("run_id", ""), int(idx) if idx and idx.isdigit() else None, i, s))
    if any(k[1] is None for k in keyed):
        warnings.append("some files carry no part_index metadata: read in the order given")
        return scans, warnings
    runs = {k[0] for k in keyed}
    if len(runs) > 1:
        warnings.append(f"the files belong to {len(runs)} different runs (run_id): read in run, part order")
    keyed.sort(key=lambda k: (k[0], k[1]))
    indexes = [k[1] for k in keyed]
    if len(runs) == 1:
        if len(set(indexes)) != len(indexes):
            warnings.append(f"the same part is given twice (part indexes {indexes})")
        expected = list(range(indexes[0], indexes[0] + len(indexes)))
        if indexes[0] != 0 or indexes != expected:
            missing = sorted(set(range(0, indexes[-1] + 1)) - set(indexes))
            warnings.append(f"parts {missing} of this run are not among the files read "
                            "(deleted by retention?): the cycles have gaps there")
    return [k[3] for k in keyed], warnings
