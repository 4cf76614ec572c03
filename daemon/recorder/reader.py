"""Read sepa MCAP logs: cycles as one numpy structured array, plus events, status, metadata.

:func:`read_log` reads one file or the rotated parts of one run (ordered by their
``part_index`` metadata) and returns a :class:`Log`. A file cut short (a crash of the writer,
a full disk) is read up to its last complete record; ``Log.truncated`` is set and a warning says
how many bytes were lost. Reading never raises for a cut or damaged file; it raises
:class:`LogReadError` only for a file that is not MCAP at all or whose cycle schema is not this
version's.

Damage (bit flips, repeated, reordered or zeroed bytes) loses the damaged chunk only: a chunk that
does not decompress, fails its CRC or is inconsistent is skipped, and where the record framing is
lost the reader resynchronises on the next chunk that decompresses and passes its CRC. A chunk
repeated byte for byte is read once; cycle records are put back in cycle-number order and a cycle
number read twice is kept once (every record carries its cycle number). Each of these is listed
in ``Log.damage`` and in ``Log.warnings``; nothing is dropped or reordered silently.

How it is fast: the file is walked record by record (the mcap library's record classes parse
headers, schemas, channels, metadata, attachments and chunks); the chunks are decompressed and
CRC-checked by worker threads a few chunks ahead of the walk (:class:`_ChunkPrefetch`; zstd, lz4
and CRC-32 release the GIL); inside each decompressed chunk, runs of consecutive ``/sepa/cycle``
messages (all the same length) are recognised with numpy and copied as one strided block into
one pre-faulted ``CYCLE_DTYPE`` array (no per-message Python work), and, when asked
(``read_log(columns=...)``), the fields an analysis reads are copied out into contiguous columns.
The recognising and the copying out are done by the thread that decompressed the chunk, while it
is in that CPU's cache (:func:`_plan_chunk`); the walk replays the plan in file order with the
same calls it would make itself (:meth:`FileScan._replay`), so every check stays the walk's.
An hour at 1 kHz (3.6 M records) reads in a few seconds
(bench/analysis_bench.py).

Loop time is the records' own ``t_s`` field, never the MCAP log time (wall-clock Unix ns since
log_schema_version 2, the loop time before; both versions read the same).
"""

from __future__ import annotations

import io
import json
import mmap
import os
import struct
from concurrent.futures import Future
from dataclasses import dataclass, field
from pathlib import Path
from typing import Sequence, cast

import numpy as np
from mcap.data_stream import ReadDataStream
from mcap.exceptions import McapError
from mcap.opcode import Opcode
from mcap.records import Attachment, Channel, Chunk, Header, Metadata, Schema, Statistics

from sepa import LOG_SCHEMA_VERSION
from sepa.errors import SepaError
from sepa.record_layout import CYCLE_DTYPE, CYCLE_RECORD_SIZE, CYCLE_SCHEMA_NAME, CYCLE_SCHEMA_TEXT
from sepa.recorder.channels import (
    CYCLE_TOPIC,
    EVENT_TOPIC,
    META_CONFIG,
    META_SALVAGE,
    META_SEPA,
    STATUS_TOPIC,
    log_time_base_ns,
)
from sepa.recorder.mcap_format import MCAP_MAGIC

try:  # ISA-L's CRC-32 is ~6x zlib's (0.17 s instead of 1.07 s of CPU for an hour's two CRC passes)
    from isal.isal_zlib import crc32 as _crc32
    from isal.isal_zlib import crc32_combine as _crc32_combine
except ImportError:  # pragma: no cover - the same values, slower
    from zlib import crc32 as _crc32

    _crc32_combine = None
try:
    import zstandard
except ImportError:  # pragma: no cover - mcap depends on it
    zstandard = None
try:
    import lz4.frame as lz4_frame
except ImportError:  # pragma: no cover - mcap depends on it
    lz4_frame = None


#: what a corrupt or cut record can raise while it is parsed or decompressed
_RECORD_ERRORS: tuple[type[BaseException], ...] = (
    McapError,
    struct.error,
    ValueError,
    UnicodeDecodeError,
    KeyError,
    IndexError,
    RuntimeError,
    EOFError,
) + ((zstandard.ZstdError,) if zstandard is not None else ())
_OPLEN = struct.Struct("<BQ")
_MSG_HDR = struct.Struct("<HIQQ")  # channel id, sequence, log time, publish time
_U16 = struct.Struct("<H")
#: one Message record of a /sepa/cycle message, as stored inside a chunk
CYCLE_MESSAGE_DTYPE = np.dtype(
    [
        ("op", "u1"),
        ("len", "<u8"),
        ("ch", "<u2"),
        ("seq", "<u4"),
        ("log", "<u8"),
        ("pub", "<u8"),
        ("payload", CYCLE_DTYPE),
    ]
)
_CYCLE_MESSAGE_BYTES = CYCLE_MESSAGE_DTYPE.itemsize
_CYCLE_BODY_BYTES = _CYCLE_MESSAGE_BYTES - 9


#: log_schema_versions this reader reads without a warning: 1 (log times = loop time) and 2 (log
#: times = wall clock; the cycle layout is the same). Loop time always comes from the records' t_s.
READABLE_LOG_SCHEMA_VERSIONS = frozenset({"1", str(LOG_SCHEMA_VERSION)})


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
    """A log read back. ``cycles`` has dtype :data:`sepa.record_layout.CYCLE_DTYPE` (a
    :class:`CycleColumns` of the fields asked for with ``read_log(..., records=False)``)."""

    cycles: np.ndarray
    events: list[dict]
    status: list[dict]
    metadata: dict[str, dict[str, str]]
    attachments: list[LogAttachment]
    truncated: bool
    warnings: list[str]
    paths: list[Path] = field(default_factory=list)  #: files read, in run order
    bytes_lost: int = 0  #: bytes after the last complete record, all files (and before a salvage)
    #: byte ranges skipped as damaged or repeated: {"file", "offset", "length", "what"}
    damage: list[dict] = field(default_factory=list)
    #: cycle records missing where damaged ranges were skipped (the gap in cycle numbers there)
    records_lost_to_damage: int = 0
    duplicates_dropped: int = 0  #: cycle records whose cycle number was already read (dropped)
    reordered: int = 0  #: cycle records that were out of cycle-number order (put back)
    expected_cycles: int = 0  #: cycle records the intact summaries count (0: unknown)
    salvaged: dict | None = None  #: the ``sepa.salvage`` metadata when this file was salvaged
    #: the fields asked for with ``read_log(columns=...)`` as contiguous arrays, row for row the
    #: same as ``cycles``' (None: not asked for)
    columns: dict[str, np.ndarray] | None = None

    @property
    def damaged(self) -> bool:
        """True when anything was skipped, repeated or reordered (truncation aside)."""
        return bool(self.damage or self.duplicates_dropped or self.reordered)

    @property
    def bytes_damaged(self) -> int:
        return sum(int(d.get("length", 0)) for d in self.damage)

    @property
    def rate_hz(self) -> float | None:
        """The nominal loop rate from the metadata, Hz (None: absent or not a rate)."""
        try:
            value = float(self.metadata.get(META_SEPA, {}).get("rate_hz") or "nan")
        except ValueError:
            return None
        return value if value > 0.0 and np.isfinite(value) else None

    @property
    def start_wall_time_ns(self) -> int | None:
        value = self.metadata.get(META_SEPA, {}).get("start_wall_time_ns")
        return int(value) if value and value.isdigit() else None

    def events_of(self, kind: str) -> list[dict]:
        """Events of one kind, in log order."""
        return [e for e in self.events if e.get("kind") == kind]


class CycleColumns:
    """Some fields of the cycle records as contiguous arrays, indexed like the structured array.

    ``c["t_s"]`` is a contiguous array (a (n, k) one for a k-vector field); ``c[i:j]``, ``c[mask]``
    select rows of every column (views for slices); ``len(c)`` is the number of rows. What
    ``read_log(columns=..., records=False)`` gives as ``Log.cycles``: a field of a 396-byte
    record read from the structured array costs a cache line per record each time it is read;
    here each streams from its own array.
    """

    __slots__ = ("_cols", "_n")

    def __init__(self, cols: dict[str, np.ndarray], n: int):
        self._cols = cols
        self._n = n

    def __len__(self) -> int:
        return self._n

    def __getitem__(self, key):
        if isinstance(key, str):
            return self._cols[key]
        sub = {name: a[key] for name, a in self._cols.items()}
        n = len(next(iter(sub.values()))) if sub else 0
        return CycleColumns(sub, n)

    @property
    def fields(self) -> tuple[str, ...]:
        return tuple(self._cols)

    def only(self, fields: Sequence[str]) -> "CycleColumns":
        """The same rows, only ``fields`` (no copy)."""
        return CycleColumns({f: self._cols[f] for f in fields}, self._n)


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
    t_lo: int | None = None  #: the earliest and latest log time of its messages, ns
    t_hi: int | None = None


class _CycleSink:
    """Copies cycle payloads out of decompressed chunks into one growing byte matrix (one row per
    record), so each chunk can be freed at once; or, with keep=False, only counts them.

    ``fields``: also copied into contiguous columns while each chunk is in the CPU cache.
    ``rows=False``: the columns only, straight from the chunk (the record matrix, 396 bytes a
    record, is never built: what an analysis that reads a few fields needs)."""

    def __init__(self, keep: bool, expected: int = 0, fields: tuple[str, ...] = (), rows: bool = True):
        self.keep = keep
        self.count = 0
        self.last_t_s: float | None = None
        self.last_cycle: int | None = None  #: cycle number of the last record added
        self.lost_to_damage = 0  #: cycle numbers skipped across damaged ranges
        self._gap = False
        self.rows = rows or not keep
        self._cap = max(expected, 1024) if keep else 0
        self._rows = _alloc_rows(self._cap if self.rows else 0)
        self.fields = fields if keep else ()
        self._cols = _alloc_columns(self.fields, self._cap)

    def _reserve(self, n: int) -> None:
        need = self.count + n
        if need > self._cap:
            size = max(need, int(self._cap * 1.5))
            if self.rows:
                grown = _alloc_rows(size)
                grown[: self.count] = self._rows[: self.count]
                self._rows = grown
            bigger = _alloc_columns(self.fields, size)
            for f, col in self._cols.items():
                bigger[f][: self.count] = col[: self.count]
            self._cols = bigger
            self._cap = size

    def mark_gap(self) -> None:
        """Records were lost here (a damaged range was skipped): the gap in cycle numbers up to
        the next record added counts as lost to damage."""
        self._gap = True

    def add_rows(self, rows: np.ndarray, rec: np.ndarray | None = None, cols: dict | None = None) -> None:
        """rows: (k, CYCLE_RECORD_SIZE) uint8, possibly strided; rec: the same records as a
        (strided) CYCLE_DTYPE array (needed with rows=False); cols: the ``fields`` of these
        records already copied out (contiguous), else they are taken from the records here."""
        k = len(rows)
        self.last_t_s = struct.unpack_from("<d", rows[-1, 12:20].tobytes())[0]
        first = struct.unpack_from("<Q", rows[0, 4:12].tobytes())[0]
        if self._gap and self.last_cycle is not None:
            self.lost_to_damage += max(0, first - self.last_cycle - 1)
        self._gap = False
        self.last_cycle = struct.unpack_from("<Q", rows[-1, 4:12].tobytes())[0]
        if self.keep:
            self._reserve(k)
            c = self.count
            if self.rows:
                self._rows[c : c + k] = rows
                rec = self._rows[c : c + k].reshape(-1).view(CYCLE_DTYPE)
            if cols is not None:
                for f, col in self._cols.items():
                    col[c : c + k] = cols[f]
            else:
                assert rec is not None
                for f, col in self._cols.items():
                    col[c : c + k] = rec[f]
        self.count += k

    def add_bytes(self, data: bytes) -> None:
        self.add_rows(
            np.frombuffer(data, dtype=np.uint8).reshape(1, CYCLE_RECORD_SIZE), np.frombuffer(data, CYCLE_DTYPE)
        )

    def array(self) -> np.ndarray:
        rows = self._rows
        if len(rows) > self.count:
            if rows.flags.owndata:
                rows.resize((self.count, CYCLE_RECORD_SIZE), refcheck=False)  # in place, frees the rest
            else:
                rows = rows[: self.count]
        return rows.reshape(-1).view(CYCLE_DTYPE)

    def columns(self) -> dict[str, np.ndarray]:
        """The ``fields`` columns of the records added (views)."""
        return {f: col[: self.count] for f, col in self._cols.items()}


#: arrays at least this large are mapped with MAP_POPULATE: the kernel fills the pages in one go,
#: which on a VM is 2-3x faster than faulting them in one by one while copying
_POPULATE_BYTES = 64 << 20


def _alloc_bytes(size: int) -> np.ndarray:
    """An uninitialised uint8 array of ``size`` bytes (pre-faulted when large)."""
    populate = getattr(mmap, "MAP_POPULATE", 0)
    if size >= _POPULATE_BYTES and populate:
        try:
            m = mmap.mmap(-1, size, flags=mmap.MAP_PRIVATE | mmap.MAP_ANONYMOUS | populate)
            return np.frombuffer(m, dtype=np.uint8)
        except (OSError, ValueError):
            pass
    return np.empty(size, dtype=np.uint8)


def _alloc_rows(n: int) -> np.ndarray:
    """An uninitialised (n, CYCLE_RECORD_SIZE) uint8 matrix."""
    return _alloc_bytes(n * CYCLE_RECORD_SIZE).reshape(n, CYCLE_RECORD_SIZE)


def _alloc_columns(names: Sequence[str], n: int) -> dict[str, np.ndarray]:
    """Uninitialised contiguous columns of n values of the cycle fields ``names`` ((n, k) for a
    k-vector), carved out of one allocation (one pre-faulted mapping instead of many faulted ones)."""
    subs = [CYCLE_DTYPE.fields[name][0] for name in names]
    block = _alloc_bytes(sum(n * sub.itemsize for sub in subs))
    out, at = {}, 0
    for name, sub in zip(names, subs):
        size = n * sub.itemsize  # every field is a multiple of 8 bytes: each column stays aligned
        out[name] = block[at : at + size].view(sub.base).reshape((n,) + sub.shape)
        at += size
    return out


class _Damaged(Exception):
    """A record that is there but not what it claims to be (message says what is wrong)."""


class _Skipped(Exception):
    """A record whose framing is intact, already reported, that is not kept (a repeated or an
    unparseable chunk): reading goes on right after it."""


class _Duplicate(_Skipped):
    pass


class _Handled(_Skipped):
    pass


#: records the sepa writer puts in a data section (anything else there is damage)
_DATA_OPS = frozenset(
    {
        Opcode.HEADER,
        Opcode.SCHEMA,
        Opcode.CHANNEL,
        Opcode.MESSAGE,
        Opcode.CHUNK,
        Opcode.MESSAGE_INDEX,
        Opcode.ATTACHMENT,
        Opcode.METADATA,
        Opcode.DATA_END,
    }
)
_COMPRESSIONS = ("zstd", "lz4", "")
#: a chunk claiming to decompress to more than this is damaged (the recorder writes ~1 MiB chunks)
_MAX_CHUNK_BYTES = 1 << 30
#: bytes read at a time while looking for the next chunk after damage
_RESYNC_WINDOW = 1 << 22


class FileScan:
    """One pass over one MCAP file: everything complete in it, where the cut is, what is damaged.

    ``decode=True`` keeps cycles, events and status; ``decode=False`` (salvage) only counts.
    ``spans`` lists the byte ranges of the data-section records that were read intact (what
    salvage copies); ``damage`` the ranges that were skipped and why.
    """

    def __init__(
        self,
        path: Path,
        decode: bool = True,
        validate_crcs: bool = True,
        sink: "_CycleSink | None" = None,
        peek: bool = False,
    ):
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
        self.data_crc = 0  #: the DataEnd's data-section CRC (0: not written)
        self.good_end = 0  #: end of the last data-section record read
        self.footer_ok = False
        self.truncated = False
        self.bytes_lost = 0
        self.warnings: list[str] = []
        self.spans: list[tuple[int, int]] = []  #: (start, end) of each intact data-section record
        self.damage: list[dict] = []  #: {"file", "offset", "length", "what"} per skip
        self.duplicate_chunks = 0
        self._summary_start: int | None = None  #: from an intact footer
        self._summary_schemas: dict[int, Schema] = {}
        self._summary_channels: dict[int, Channel] = {}
        self._fallback_schemas: dict[int, Schema] = {}  # from a summary failing its CRC
        self._fallback_channels: dict[int, Channel] = {}
        self._seen_chunks: set[tuple[int, int, int, int]] = set()
        self._index_target: ChunkInfo | None = None  # the chunk the next message indexes belong to
        self._index_data: bytes | None = None  # and its decompressed records
        self._warned: set[str] = set()
        self._prefetch: _ChunkPrefetch | None = None

    # -- entry -----------------------------------------------------------------------------------

    def run(self) -> "FileScan":
        try:
            f = open(self.path, "rb")
        except OSError as exc:
            raise LogReadError(f"cannot read log {self.path}: {exc}") from exc
        with f:
            self.size = os.fstat(f.fileno()).st_size
            self._read_summary(f)
            f.seek(0)
            if self.decode and not self.cycles.keep and not self.peek:
                self.cycles = _CycleSink(keep=True, expected=self.expected_cycles)
            self._prefetch = None if self.peek else _ChunkPrefetch.start(self, f.fileno())
            try:
                self._walk(f)
                if not self.peek:
                    self._check_data_crc(f)
            finally:
                if self._prefetch is not None:
                    self._prefetch.close()
                    self._prefetch = None
        return self

    @property
    def cycle_count(self) -> int:
        """Cycle records found in this file."""
        return self.cycles.count - self._cycles_before

    @property
    def bytes_damaged(self) -> int:
        return sum(d["length"] for d in self.damage)

    @property
    def records_lost_to_damage(self) -> int:
        """Cycle records missing across the ranges this scan skipped (from the cycle numbers)."""
        return self.cycles.lost_to_damage

    def _read_summary(self, f) -> None:
        """From an intact summary: the cycle-count hint, where the data section ends, and the
        summary's copies of schemas and channels (used when the data section's are damaged or
        lost with the first chunk)."""
        try:
            f.seek(max(0, self.size - 8 - 29))
            tail = f.read(37)
            if len(tail) != 37 or tail[-8:] != MCAP_MAGIC or tail[0] != Opcode.FOOTER:
                return
            op, length, summary_start, _offsets, crc = struct.unpack_from("<BQQQI", tail, 0)
            footer_at = self.size - 37
            if length != 20 or not 0 < summary_start <= footer_at:
                return
            if crc:  # trust the summary only when it is the one the footer describes
                f.seek(summary_start)
                summary = f.read(footer_at - summary_start)
                if _crc32(tail[:25], _crc32(summary)) != crc:
                    self.damage.append(
                        {
                            "file": str(self.path),
                            "offset": summary_start,
                            "length": footer_at - summary_start,
                            "what": "a summary that fails its CRC",
                        }
                    )
                    self.warnings.append(
                        f"{self.path}: the summary section fails its CRC: not used (the "
                        "records are read from the data section)"
                    )
                    # its schema and channel records may still be whole: candidates, used only for
                    # sepa's own topics when the data section's are lost (see _adopt_summary_channels)
                    self._fallback_schemas, self._fallback_channels, _ = _summary_records(summary)
                    return
            self._summary_start = summary_start
            f.seek(summary_start)
            summary = f.read(footer_at - summary_start)
            schemas, channels, counts = _summary_records(summary)
            self._summary_schemas, self._summary_channels = schemas, channels
            if counts is not None:
                ids = [c.id for c in channels.values() if c.topic == CYCLE_TOPIC]
                self.expected_cycles = sum(counts.get(i, 0) for i in ids)
        except Exception:  # noqa: BLE001 - a cut or damaged summary: no hints, the walk will tell
            self._summary_schemas, self._summary_channels = {}, {}
            self.expected_cycles = 0

    def _walk(self, f) -> None:
        magic = f.read(len(MCAP_MAGIC) + 1)
        if magic[:8] != MCAP_MAGIC:
            if len(magic) < len(MCAP_MAGIC) and MCAP_MAGIC.startswith(magic):
                self._cut(0, "the file ends inside the MCAP magic")
                return
            wrong = sum(a != b for a, b in zip(magic, MCAP_MAGIC))
            if len(magic) == 9 and wrong <= 2 and magic[8] == Opcode.HEADER:  # a damaged magic
                self.damage.append(
                    {"file": str(self.path), "offset": 0, "length": 8, "what": f"a damaged MCAP magic {magic[:8]!r}"}
                )
                self.warnings.append(
                    f"{self.path}: the MCAP magic is damaged ({magic[:8]!r}) but an MCAP header follows it: read on"
                )
            else:
                raise LogReadError(f"{self.path} is not an MCAP file (bad magic {magic[:8]!r})")
        pos = len(MCAP_MAGIC)
        self.good_end = pos
        in_summary = False
        while True:
            f.seek(pos)
            head = f.read(9)
            if in_summary:
                if len(head) < 9:
                    self._summary_cut(pos)
                    return
                op, length = _OPLEN.unpack(head)
                if op == Opcode.FOOTER:
                    f.seek(pos + 9 + length)
                    if f.read(len(MCAP_MAGIC)) == MCAP_MAGIC:
                        self.footer_ok = True
                    else:
                        self._summary_cut(pos)
                    return
                if op == 0 or length > self.size - pos - 9:
                    self._summary_cut(pos)
                    return
                pos += 9 + length
                continue
            if len(head) < 9:
                self._cut(pos, "no footer" if not head else "the file ends inside a record header")
                return
            op, length = _OPLEN.unpack(head)
            if op == Opcode.HEADER and pos == len(MCAP_MAGIC):
                length = self._header_length(f, pos, length)
            why = None
            if op == 0:
                why = "zero bytes where a record should start"
            elif op not in _DATA_OPS or (op == Opcode.HEADER and pos != len(MCAP_MAGIC)):
                why = f"a record of opcode {op:#04x}, which does not belong there"
            elif length > self.size - pos - 9:
                why = f"a record (opcode {op:#04x}) longer than the rest of the file"
            elif op != Opcode.CHUNK and not self._record_starts_at(f, pos + 9 + length):
                # a chunk's length is checked by its CRC; any other record's only by what follows it
                why = f"a record (opcode {op:#04x}) whose length ({length} bytes) leads to no record: a damaged length"
            if why is None:
                # a chunk the prefetch threads are decompressing: not read again here
                ready = self._prefetch.take(pos, length) if self._prefetch is not None and op == Opcode.CHUNK else None
                body = f.read(length) if ready is None else b""
                if self.peek and op in (Opcode.CHUNK, Opcode.DATA_END, Opcode.MESSAGE):
                    return
                try:
                    if ready is not None:
                        self._chunk(body, pos, 9 + length, ready)
                    else:
                        self._record(op, body, pos, 9 + length)
                except _Skipped:
                    pos += 9 + length
                    continue
                except (_Damaged, *_RECORD_ERRORS) as exc:
                    why = f"an unreadable record (opcode {op:#04x}): {exc}"
            if why is not None:
                if self.peek:
                    return
                nxt = self._resync(f, pos + 1)
                if nxt is None:
                    self._cut(pos, why)
                    return
                self._skip(pos, nxt, why)
                pos = nxt
                continue
            self.spans.append((pos, pos + 9 + length))
            pos += 9 + length
            self.good_end = pos
            if op == Opcode.DATA_END:
                self.data_end = self.spans[-1][0]
                self.data_crc = struct.unpack_from("<I", body, 0)[0] if len(body) >= 4 else 0
                in_summary = True

    def _record_starts_at(self, f, at: int) -> bool:
        """Whether ``at`` is the end of the file or holds an MCAP opcode (0x01–0x10); ``f`` is left
        where it was."""
        if at >= self.size:
            return at == self.size
        here = f.tell()
        f.seek(at)
        b = f.read(1)
        f.seek(here)
        return bool(b) and 0x01 <= b[0] <= 0x10

    def _header_length(self, f, pos: int, length: int) -> int:
        """The header record's length, from its own content (two length-prefixed strings) when its
        length field disagrees and the content's length is followed by a record: a damaged length
        field would otherwise make the walk jump past the first chunks. ``f`` is left where the
        record's body starts."""
        body_at = pos + 9
        f.seek(body_at)
        own = 0
        for _ in range(2):  # profile, library
            n = f.read(4)
            if len(n) < 4:
                own = -1
                break
            k = struct.unpack("<I", n)[0]
            if k > 4096 or own + 4 + k > self.size - body_at:
                own = -1
                break
            own += 4 + k
            f.seek(body_at + own)
        if own >= 0 and own != length:
            f.seek(body_at + own)
            nxt = f.read(1)
            if nxt and nxt[0] in _DATA_OPS and nxt[0] != Opcode.HEADER:
                self.damage.append(
                    {
                        "file": str(self.path),
                        "offset": pos + 1,
                        "length": 8,
                        "what": f"the header's length field says {length} bytes, its content is {own}",
                    }
                )
                self.warnings.append(
                    f"{self.path}: damaged at byte {pos + 1}: the header record's length field says {length} "
                    f"bytes but its two strings take {own}: read on after them"
                )
                length = own
        f.seek(body_at)
        return length

    # -- damage ----------------------------------------------------------------------------------

    def _resync(self, f, start: int) -> int | None:
        """Offset of the next record the walk can continue from after damage at ``start - 1``:
        the next chunk that decompresses and passes its CRC, else the DataEnd an intact footer
        points to; None when there is neither (the rest of the file is lost)."""
        data_end = None
        if self._summary_start is not None and self._summary_start >= start + 13:
            data_end = self._summary_start - 13  # DataEnd is 9 + 4 bytes
            f.seek(data_end)
            if f.read(9) != _OPLEN.pack(Opcode.DATA_END, 4):
                data_end = None
        limit = data_end if data_end is not None else self.size
        q = start
        while q < limit:
            f.seek(q)
            window = f.read(min(_RESYNC_WINDOW + 64, limit - q))
            i = 0
            while True:
                i = window.find(b"\x06", i)
                if i < 0 or i >= _RESYNC_WINDOW:
                    break
                cand = q + i
                if self._chunk_at(f, cand, window, i, limit):
                    return cand
                i += 1
            q += _RESYNC_WINDOW
        return data_end

    def _chunk_at(self, f, at: int, window: bytes, i: int, limit: int) -> bool:
        """Whether a complete, valid chunk record starts at ``at`` (window[i] is its first byte)."""
        head = window[i : i + 9 + _CHUNK_HEAD.size]
        if len(head) < 9 + _CHUNK_HEAD.size:
            f.seek(at)
            head = f.read(9 + _CHUNK_HEAD.size + 16 + 8)
            if len(head) < 9 + _CHUNK_HEAD.size:
                return False
        _op, length = _OPLEN.unpack_from(head, 0)
        if length > limit - at - 9 or length < _CHUNK_HEAD.size + 8:
            return False
        clen = _CHUNK_HEAD.unpack_from(head, 9)[4]
        if clen > 4:
            return False
        f.seek(at + 9)
        body = f.read(length)
        try:
            self._decode_chunk(body, at)
        except (_Damaged, *_RECORD_ERRORS):
            return False
        return True

    def _skip(self, at: int, nxt: int, why: str) -> None:
        self.damage.append({"file": str(self.path), "offset": at, "length": nxt - at, "what": why})
        self.cycles.mark_gap()
        self.warnings.append(
            f"{self.path}: damaged at byte {at}: {why}; {nxt - at} bytes skipped, reading goes on at "
            f"byte {nxt} (the records in them are lost)"
        )
        self._index_target = None

    def _damaged_chunk(self, start: int, total: int, why: str) -> None:
        """A chunk whose framing is intact but whose content is not: that chunk is lost."""
        self.damage.append({"file": str(self.path), "offset": start, "length": total, "what": why})
        self.cycles.mark_gap()
        self.warnings.append(f"{self.path}: chunk at byte {start} ({total} bytes) {why}: skipped, its records are lost")
        self._index_target = None

    def _cut(self, at: int, why: str) -> None:
        self.truncated = True
        self.bytes_lost = self.size - at
        if self.bytes_lost:
            self.warnings.append(
                f"{self.path}: truncated at byte {at} of {self.size} ({why}): the last "
                f"{self.bytes_lost} bytes hold no complete record and were not read; "
                f"{self.cycle_count} cycle records up to there were read"
            )
        else:
            self.warnings.append(
                f"{self.path}: ends at byte {at} after a complete record but without a footer "
                f"(the writer did not finish): {self.cycle_count} cycle records were read; "
                "whatever the writer had not yet written is lost"
            )

    def _summary_cut(self, at: int) -> None:
        self.truncated = True
        self.warnings.append(
            f"{self.path}: the data section is complete but the summary after byte {at} is cut "
            "(the writer was stopped while finishing): no records lost"
        )

    def _check_data_crc(self, f) -> None:
        """Check the data-section CRC when the writer recorded one (it covers the records outside
        chunks too: metadata, attachments, the header)."""
        if not self.data_crc or self.data_end is None or not self.validate_crcs or self.damage:
            return
        crc = self._prefetch.data_crc(self.data_end) if self._prefetch is not None else None
        if crc is None:
            crc = _crc_of(f.fileno(), self.data_end)
            if crc is None:
                return
        if crc != self.data_crc:
            self.damage.append(
                {"file": str(self.path), "offset": 0, "length": self.data_end, "what": "data-section CRC mismatch"}
            )
            self.warnings.append(
                f"{self.path}: the data section fails its CRC although every chunk passes "
                "its own: a record outside the chunks (metadata, attachment) is damaged"
            )

    def _warn_once(self, key: str, text: str) -> None:
        if key not in self._warned:
            self._warned.add(key)
            self.warnings.append(f"{self.path}: {text}")

    # -- records ---------------------------------------------------------------------------------

    def _record(self, op: int, body: bytes, start: int, total: int) -> None:
        if op == Opcode.CHUNK:
            self._chunk(body, start, total)
            return
        if op == Opcode.MESSAGE_INDEX:
            if len(body) < 6 or 6 + struct.unpack_from("<I", body, 2)[0] != len(body) or (len(body) - 6) % 16:
                raise _Damaged("a message index whose lengths do not add up")
            c = self._index_target
            if c is not None:
                ch = _U16.unpack_from(body, 0)[0]
                # read_log does not use message indexes; salvage copies them, so it checks them
                if not self.decode and not self._index_matches(ch, body):
                    self.damage.append(
                        {
                            "file": str(self.path),
                            "offset": start,
                            "length": total,
                            "what": "a message index that does not match its chunk",
                        }
                    )
                    self.warnings.append(
                        f"{self.path}: message index at byte {start} (channel {ch}) does not "
                        "match its chunk (damaged): not used, the chunk is read whole"
                    )
                    raise _Handled()
                c.index_offsets[ch] = start
                c.index_length += total
            return
        self._index_target = None
        if op == Opcode.MESSAGE:
            ch, _seq, log_t, _pub = _MSG_HDR.unpack_from(body, 0)
            self._message(ch, log_t, body[_MSG_HDR.size :], None)
        elif op == Opcode.SCHEMA:
            self._schema(Schema.read(_stream(body)), start)
        elif op == Opcode.CHANNEL:
            self._channel(Channel.read(_stream(body)), start)
        elif op == Opcode.METADATA:
            m = Metadata.read(_stream(body))
            self.metadata.append((m.name, m.metadata, start, total))
        elif op == Opcode.ATTACHMENT:
            crc = struct.unpack_from("<I", body, len(body) - 4)[0] if len(body) >= 4 else 0
            if crc and self.validate_crcs and _crc32(memoryview(body)[:-4]) != crc:
                raise _Damaged("an attachment that fails its CRC")
            self.attachments.append((Attachment.read(_stream(body)), start, total))
        elif op == Opcode.HEADER:
            self.header = Header.read(_stream(body))
        # DataEnd handled by the caller

    def _index_matches(self, ch: int, body: bytes) -> bool:
        """Whether every entry (log time, offset) of a message index points at a message of
        channel ``ch`` with that log time in the chunk just read (indexes are outside its CRC)."""
        data = self._index_data
        if data is None:
            return True
        e = np.frombuffer(body, dtype="<u8", offset=6).reshape(-1, 2)
        if not len(e):
            return True
        off = e[:, 1]
        if int(off.max()) + 9 + _MSG_HDR.size > len(data):
            return False
        buf = np.frombuffer(data, dtype=np.uint8)
        off = off.astype(np.int64)
        ops = buf[off]
        fields = buf[off[:, None] + np.arange(9, 9 + 14)]  # channel u16, sequence u32, log time u64
        chs = fields[:, 0:2].copy().view("<u2")[:, 0]
        t = fields[:, 6:14].copy().view("<u8")[:, 0]
        return bool(np.all(ops == Opcode.MESSAGE) and np.all(chs == ch) and np.all(t == e[:, 0]))

    def _schema(self, s: Schema, start: int | None = None) -> None:
        copy = self._summary_schemas.get(s.id)
        if copy is not None and (copy.name, copy.encoding, bytes(copy.data)) != (s.name, s.encoding, bytes(s.data)):
            self._warn_once(
                f"schema{s.id}",
                f"schema record {s.id} at byte {start} differs from the summary's "
                "copy (damaged): the summary's is used",
            )
            s = copy
        self.schemas[s.id] = s

    def _channel(self, c: Channel, start: int | None = None) -> None:
        copy = self._summary_channels.get(c.id)
        if copy is not None and (copy.topic, copy.schema_id, copy.message_encoding) != (
            c.topic,
            c.schema_id,
            c.message_encoding,
        ):
            self._warn_once(
                f"channel{c.id}",
                f"channel record {c.id} at byte {start} differs from the "
                "summary's copy (damaged): the summary's is used",
            )
            c = copy
        self.channels[c.id] = c
        if c.topic != CYCLE_TOPIC:
            return
        schema = self.schemas.get(c.schema_id)
        ok = (
            schema is not None
            and schema.name == CYCLE_SCHEMA_NAME
            and schema.encoding == "ros2msg"
            and bytes(schema.data).decode("utf-8", "replace") == CYCLE_SCHEMA_TEXT
            and c.message_encoding == "cdr"
        )
        if ok:
            self.cycle_channel = c.id
        elif self.decode:
            got = "no schema" if schema is None else f"schema {schema.name!r} ({schema.encoding})"
            raise LogReadError(
                f"{self.path}: {CYCLE_TOPIC} has {got} whose layout differs from this sepa's "
                f"record layout (log_schema_version {LOG_SCHEMA_VERSION}); read it with the sepa "
                "version that wrote it"
            )

    def _adopt_summary_channels(self) -> None:
        """Before the first chunk's own records: the summary's schemas and channels, so a first
        chunk lost to damage does not make every later message unattributable."""
        trusted = bool(self._summary_channels)
        schemas = self._summary_schemas if trusted else self._fallback_schemas
        channels = (
            self._summary_channels
            if trusted
            else {
                i: c
                for i, c in self._fallback_channels.items()  # untrusted: sepa's own topics only
                if c.topic in (CYCLE_TOPIC, EVENT_TOPIC, STATUS_TOPIC)
            }
        )
        for sid, s in schemas.items():
            self.schemas.setdefault(sid, s)
        for cid, c in channels.items():
            if cid not in self.channels:
                try:
                    self._channel(c)  # the cycle channel only with this sepa's exact schema
                except LogReadError:
                    pass  # the data section's own channel record decides (and raises) if it comes

    def _decode_chunk(self, body: bytes, start: int) -> tuple[Chunk, bytes]:
        """The chunk record and its decompressed records; raises _Damaged (or a parse error) for
        a chunk that is not intact."""
        chunk = _chunk_view(body)  # the Chunk record, its data a view of body (no copy)
        if chunk.compression not in _COMPRESSIONS:
            raise _Damaged(f"uses unknown compression {chunk.compression!r}")
        if chunk.uncompressed_size > _MAX_CHUNK_BYTES:
            raise _Damaged(f"claims {chunk.uncompressed_size} uncompressed bytes")
        if chunk.compression == "zstd":
            if zstandard is None:
                raise LogReadError("zstd-compressed log but the zstandard package is missing")
            data = zstandard.ZstdDecompressor().decompress(chunk.data, max_output_size=max(1, chunk.uncompressed_size))
        elif chunk.compression == "lz4":
            if lz4_frame is None:
                raise LogReadError("lz4-compressed log but the lz4 package is missing")
            data = lz4_frame.decompress(chunk.data)
        else:
            data = bytes(chunk.data)
        if len(data) != chunk.uncompressed_size:
            raise _Damaged(f"decompresses to {len(data)} bytes, expected {chunk.uncompressed_size}")
        if self.validate_crcs and chunk.uncompressed_crc and _crc32(data) != chunk.uncompressed_crc:
            raise _Damaged("fails its CRC")
        return chunk, data

    def _chunk(self, body: bytes, start: int, total: int, ready: "Future | None" = None) -> None:
        # ready: the same _decode_chunk of this record, run ahead by a prefetch thread, with the
        # plan of its records (see _plan_chunk) made there too
        plan: _ChunkPlan | None = None
        if ready is not None:
            chunk, data, plan = ready.result()
        else:
            chunk, data = self._decode_chunk(body, start)
        crc = chunk.uncompressed_crc or _crc32(data)
        key = (crc, chunk.uncompressed_size, chunk.message_start_time, chunk.message_end_time)
        if key in self._seen_chunks:
            self.duplicate_chunks += 1
            self.damage.append(
                {"file": str(self.path), "offset": start, "length": total, "what": "a repeat of an earlier chunk"}
            )
            self.warnings.append(
                f"{self.path}: chunk at byte {start} repeats an earlier chunk byte for byte: read once"
            )
            self._index_target = None
            raise _Duplicate()
        if not self.chunks:
            self._adopt_summary_channels()
        info = ChunkInfo(
            offset=start,
            length=total,
            compression=chunk.compression,
            compressed_size=len(chunk.data),
            uncompressed_size=chunk.uncompressed_size,
            message_start_time=chunk.message_start_time,
            message_end_time=chunk.message_end_time,
        )
        if not (self.validate_crcs and chunk.uncompressed_crc):
            try:  # no CRC vouches for the content: check that it parses before taking any of it
                self._chunk_records(data, info, dry=True)
            except (_Damaged, *_RECORD_ERRORS) as exc:
                self._damaged_chunk(start, total, f"holds records that do not parse ({exc})")
                raise _Handled() from None
        self._seen_chunks.add(key)
        if plan is not None and plan.cid == self.cycle_channel:
            self._replay(data, info, plan)
        else:  # no plan, or one made for another cycle channel than the walk's now
            self._chunk_records(data, info)
        if info.t_lo is not None and (info.t_lo, info.t_hi) != (info.message_start_time, info.message_end_time):
            # the chunk's time range is outside its CRC: a flip there misleads indexed readers
            self.damage.append(
                {
                    "file": str(self.path),
                    "offset": start,
                    "length": 24,
                    "what": "a chunk header whose time range differs from its messages'",
                }
            )
            self.warnings.append(
                f"{self.path}: chunk at byte {start} claims messages from {info.message_start_time} to "
                f"{info.message_end_time} ns but holds {info.t_lo} to {info.t_hi} ns (damaged header; its "
                "records are intact and read; salvage writes the true range)"
            )
            info.message_start_time, info.message_end_time = info.t_lo, info.t_hi
        self.chunks.append(info)
        self._index_target = info
        self._index_data = data

    def _chunk_records(self, data: bytes, info: ChunkInfo, dry: bool = False) -> None:
        """The records of one decompressed chunk. ``dry``: only check that they parse."""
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
                if length < _MSG_HDR.size:
                    raise ValueError("a message record shorter than its header")
                if dry:
                    p = end
                    continue
                ch = _U16.unpack_from(data, body)[0]
                info.channels.add(ch)
                if ch == self.cycle_channel and length == _CYCLE_BODY_BYTES:
                    p += self._cycle_run(data, p, n, info) * _CYCLE_MESSAGE_BYTES
                    continue
                ch, _seq, log_t, _pub = _MSG_HDR.unpack_from(data, body)
                self._message(ch, log_t, data[body + _MSG_HDR.size : end], info)
            elif op == Opcode.SCHEMA:
                s = Schema.read(_stream(data[body:end]))
                if not dry:
                    self._schema(s, None)
            elif op == Opcode.CHANNEL:
                c = Channel.read(_stream(data[body:end]))
                if not dry:
                    self._channel(c, None)
            p = end

    def _cycle_run(self, data: bytes, p: int, n: int, info: ChunkInfo) -> int:
        """Length of the run of cycle messages starting at p; its payloads go to the sink."""
        cid = self.cycle_channel
        assert cid is not None
        k = _run_length(data, p, n, cid)
        run, rows = _run_views(data, p, k)
        log = run["log"]
        self._add_run(info, rows, run["payload"], None, int(log.min()), int(log.max()))
        return k

    def _add_run(self, info: ChunkInfo, rows: np.ndarray, rec: np.ndarray, cols: dict | None, lo: int, hi: int) -> None:
        """A run of cycle records to the sink (``rows``, ``rec``, ``cols``: see _CycleSink.add_rows)
        and to the counts; lo, hi: the run's earliest and latest log time, ns."""
        cid = self.cycle_channel
        assert cid is not None
        info.channels.add(cid)
        self.cycles.add_rows(rows, rec, cols)
        self.msg_counts[cid] = self.msg_counts.get(cid, 0) + len(rows)
        self.time_min = lo if self.time_min is None else min(self.time_min, lo)
        self.time_max = hi if self.time_max is None else max(self.time_max, hi)
        info.t_lo = lo if info.t_lo is None else min(info.t_lo, lo)
        info.t_hi = hi if info.t_hi is None else max(info.t_hi, hi)

    def _replay(self, data: bytes, info: ChunkInfo, plan: "_ChunkPlan") -> None:
        """What :meth:`_chunk_records` does for this chunk, from the plan a prefetch thread made of
        it (the runs' detection and column copies already done there, while the chunk was in that
        CPU's cache): the same calls, in the same order, with the same arguments."""
        for op in plan.ops:
            if len(op) == 4:  # a message outside the cycle runs
                ch, log_t, s, e = op
                info.channels.add(ch)
                self._message(ch, log_t, data[s:e], info)
            else:
                self._add_run(info, *op)

    def _message(self, ch: int, log_t: int, data: bytes, info: ChunkInfo | None) -> None:
        self.msg_counts[ch] = self.msg_counts.get(ch, 0) + 1
        self.time_min = log_t if self.time_min is None else min(self.time_min, log_t)
        self.time_max = log_t if self.time_max is None else max(self.time_max, log_t)
        if info is not None:
            info.t_lo = log_t if info.t_lo is None else min(info.t_lo, log_t)
            info.t_hi = log_t if info.t_hi is None else max(info.t_hi, log_t)
        channel = self.channels.get(ch)
        if channel is None:
            self._warn_once(f"ch{ch}", f"messages on channel id {ch}, which has no channel record")
            return
        topic = channel.topic
        if topic == CYCLE_TOPIC:
            if ch == self.cycle_channel and len(data) == CYCLE_RECORD_SIZE:
                self.cycles.add_bytes(data)
            else:
                self._warn_once(
                    "cyclelen", f"{CYCLE_TOPIC} message of {len(data)} bytes (expected {CYCLE_RECORD_SIZE}): skipped"
                )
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
        if "t_s" not in msg:  # the loop time is the message's own field; the log time is the wall clock
            msg["t_s"] = (log_t - log_time_base_ns(self.sepa_metadata)) / 1e9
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


def _crc_range(fd: int, start: int, end: int, crc: int) -> int | None:
    """``crc`` carried on over the file's bytes [start, end) (None: the file is shorter)."""
    pos = start
    while pos < end:
        block = os.pread(fd, min(end - pos, 1 << 22), pos)
        if not block:
            return None
        crc = _crc32(block, crc)  # releases the GIL
        pos += len(block)
    return crc


def _crc_of(fd: int, length: int) -> int | None:
    """CRC-32 of the first ``length`` bytes of the file (None: the file is shorter)."""
    return _crc_range(fd, 0, length, 0)


def _run_length(data: bytes, p: int, n: int, cid: int) -> int:
    """How many consecutive /sepa/cycle message records (channel ``cid``, the cycle message's
    length) start at byte p of a decompressed chunk of n bytes (≥ 1: the one at p is one)."""
    maxk = (n - p) // _CYCLE_MESSAGE_BYTES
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
    return k


def _run_views(data: bytes, p: int, k: int) -> tuple[np.ndarray, np.ndarray]:
    """The run of k cycle message records at byte p of a decompressed chunk, without copying: as
    CYCLE_MESSAGE_DTYPE records, and as their payloads' bytes ((k, CYCLE_RECORD_SIZE) uint8, strided)."""
    run = np.frombuffer(data, dtype=CYCLE_MESSAGE_DTYPE, count=k, offset=p)
    raw = np.frombuffer(data, dtype=np.uint8, count=k * _CYCLE_MESSAGE_BYTES, offset=p)
    return run, raw.reshape(k, _CYCLE_MESSAGE_BYTES)[:, _CYCLE_MESSAGE_BYTES - CYCLE_RECORD_SIZE :]


class _ChunkPlan:
    """What :meth:`FileScan._chunk_records` would do with one decompressed chunk, worked out by a
    prefetch thread for cycle channel ``cid``: ``ops`` in record order, each either a message
    outside the cycle runs ``(channel, log time, payload start, payload end)`` or a cycle run
    ``(rows, rec, cols, lo, hi)`` — the arguments of :meth:`FileScan._add_run` (``rows`` the
    records' bytes, aligned copies when the sink keeps rows; ``cols`` the sink's fields already
    copied out into contiguous arrays, None when it keeps none)."""

    __slots__ = ("cid", "ops")

    def __init__(self, cid: int | None, ops: list[tuple]):
        self.cid = cid
        self.ops = ops


def _plan_chunk(data: bytes, cid: int | None, fields: tuple[str, ...], rows: bool) -> _ChunkPlan | None:
    """The plan of a decompressed chunk's records (see :class:`_ChunkPlan`); None when the chunk
    holds a schema or channel record (they change what the walk knows, so the walk reads that
    chunk itself) or anything that does not parse (the walk then meets it and says so)."""
    try:
        ops: list[tuple] = []
        n = len(data)
        p = 0
        while p < n:
            if n - p < 9:
                return None
            op, length = _OPLEN.unpack_from(data, p)
            body = p + 9
            end = body + length
            if end > n:
                return None
            if op == Opcode.MESSAGE:
                if length < _MSG_HDR.size:
                    return None
                ch, _seq, log_t, _pub = _MSG_HDR.unpack_from(data, body)
                if ch == cid and length == _CYCLE_BODY_BYTES:
                    k = _run_length(data, p, n, ch)
                    run, raw = _run_views(data, p, k)
                    rec = run["payload"]
                    if rows:  # one aligned copy: the walk's copy into the sink is then a memcpy
                        raw = raw.copy()
                        rec = raw.reshape(-1).view(CYCLE_DTYPE)
                    cols = {f: np.ascontiguousarray(rec[f]) for f in fields} if fields else None
                    log = run["log"]
                    ops.append((raw, rec, cols, int(log.min()), int(log.max())))
                    p += k * _CYCLE_MESSAGE_BYTES
                    continue
                ops.append((ch, log_t, body + _MSG_HDR.size, end))
            elif op in (Opcode.SCHEMA, Opcode.CHANNEL):
                return None
            p = end
        return _ChunkPlan(cid, ops)
    except _RECORD_ERRORS:
        return None


#: bytes glibc's malloc keeps at the top of a heap when it grows or trims it (M_TOP_PAD, set once)
_HEAP_TOP_PAD = 64 << 20
_heap_pad_set = False


def _keep_heap_pages() -> None:
    """Have glibc's malloc keep :data:`_HEAP_TOP_PAD` bytes at the top of each heap instead of
    handing freed pages back to the kernel at once (mallopt M_TOP_PAD; process-wide, once).

    The prefetch threads allocate, and the walk frees, a ~1 MiB decompressed chunk at a time: with
    glibc's default each freed chunk's pages went back and the next one faulted them in again (an
    hour's read: ~250 000 page faults, ~0.4 s of system CPU). Only how much freed memory stays
    mapped changes; nothing at all elsewhere than glibc."""
    global _heap_pad_set
    if _heap_pad_set:
        return
    _heap_pad_set = True
    try:
        if not os.confstr("CS_GNU_LIBC_VERSION"):
            return
        import ctypes

        ctypes.CDLL(None).mallopt(ctypes.c_int(-2), ctypes.c_int(_HEAP_TOP_PAD))  # -2: M_TOP_PAD
    except (ValueError, OSError, AttributeError):  # not glibc, or no such call
        pass


class _ChunkPrefetch:
    """Chunks decompressed (and CRC-checked) by worker threads ahead of the walk.

    Before the walk, the record framing of the data section is followed from the start (9-byte
    headers only) as far as it is intact; every chunk found is a job for a thread pool:
    :meth:`FileScan._decode_chunk` of the record read with ``os.pread`` (zstd, lz4 and CRC-32
    release the GIL, so the chunks decompress in parallel while the walk copies the previous
    ones' records). The walk asks for the chunk at each offset it reaches (:meth:`take`); it gets
    the job's future only if the framing scan found a chunk of the same length there, else None
    and it decodes the record itself — so damage, resync and cut files behave exactly as without
    the prefetch. At most ``window`` chunks are in flight (bounded memory). The data-section CRC,
    when the DataEnd carries one, is combined from the CRC each job takes of its chunk record and
    the bytes between the chunks (``crc32_combine``: the section is not read twice); without
    ``crc32_combine`` (zlib fallback), one more job reads it.
    """

    #: below this many chunks the threads are not worth starting
    MIN_CHUNKS = 4

    def __init__(self, scan: "FileScan", fd: int, chunks: list[tuple[int, int]], data_end: int | None, workers: int):
        from concurrent.futures import ThreadPoolExecutor

        self.scan = scan
        self.fd = fd
        self.chunks = chunks
        self.at = {pos: i for i, (pos, _) in enumerate(chunks)}
        self.pool = ThreadPoolExecutor(max_workers=workers, thread_name_prefix="sepa-read")
        self.window = 2 * workers + 2
        self.futures: dict[int, Future] = {}
        self.submitted = 0
        self._crc: tuple[int, Future] | None = None
        #: CRC-32 of each chunk record (its 9-byte header and body), computed by the chunk's job from
        #: the bytes it read anyway: the data-section CRC is then combined from them and the bytes
        #: between the chunks (_crc32_combine), instead of reading the whole data section again
        self.record_crcs: dict[int, int] | None = {} if data_end is not None and _crc32_combine else None
        if data_end is not None and self.record_crcs is None:
            self._crc = (data_end, self.pool.submit(_crc_of, fd, data_end))
        self._crc_end = data_end
        ids = [c.id for c in scan._summary_channels.values() if c.topic == CYCLE_TOPIC]
        self.summary_cid: int | None = ids[0] if len(ids) == 1 else None

    @classmethod
    def start(cls, scan: "FileScan", fd: int) -> "_ChunkPrefetch | None":
        workers = min(4, os.cpu_count() or 1)
        if workers < 2:
            return None
        chunks, data_end = cls._framing(fd, scan.size)
        if len(chunks) < cls.MIN_CHUNKS:
            return None
        _keep_heap_pages()
        crc_end = None
        if data_end is not None and scan.validate_crcs:
            tail = os.pread(fd, 13, data_end)
            if len(tail) == 13 and struct.unpack_from("<I", tail, 9)[0]:
                crc_end = data_end
        return cls(scan, fd, chunks, crc_end, workers)

    @staticmethod
    def _framing(fd: int, size: int) -> tuple[list[tuple[int, int]], int | None]:
        """(offset, body length) of each chunk record while the framing is intact, and the DataEnd's
        offset if it was reached."""
        chunks: list[tuple[int, int]] = []
        pos = len(MCAP_MAGIC)
        while pos + 9 <= size:
            head = os.pread(fd, 9, pos)
            if len(head) < 9:
                break
            op, length = _OPLEN.unpack(head)
            if op == 0 or op not in _DATA_OPS or length > size - pos - 9:
                break
            if op == Opcode.CHUNK:
                chunks.append((pos, length))
            elif op == Opcode.DATA_END:
                return chunks, pos
            pos += 9 + length
        return chunks, None

    def _job(self, pos: int, length: int, cid: int | None):
        body = os.pread(self.fd, length, pos + 9)
        if len(body) != length:
            raise _Damaged(f"reads {len(body)} of its {length} bytes")
        if self.record_crcs is not None:
            self.record_crcs[pos] = _crc32(body, _crc32(_OPLEN.pack(Opcode.CHUNK, length)))
        chunk, data = self.scan._decode_chunk(body, pos)
        sink = self.scan.cycles
        return chunk, data, _plan_chunk(data, cid, sink.fields, sink.keep and sink.rows)

    def _cid(self) -> int | None:
        """The cycle channel the next job plans for: the walk's, else the summary's (a guess:
        a plan for another channel than the walk's when it is replayed is not used)."""
        cid = self.scan.cycle_channel
        return cid if cid is not None else self.summary_cid

    def take(self, pos: int, length: int) -> "Future | None":
        i = self.at.get(pos)
        if i is None or self.chunks[i][1] != length:
            return None
        while self.submitted < min(len(self.chunks), i + self.window):
            p, n = self.chunks[self.submitted]
            self.futures[p] = self.pool.submit(self._job, p, n, self._cid())
            self.submitted += 1
        return self.futures.pop(pos, None)

    def data_crc(self, data_end: int) -> int | None:
        """The data section's CRC-32 (None: not computed here; the caller reads the file)."""
        if self.record_crcs is not None and self._crc_end == data_end:
            return self._combined_crc(data_end)
        if self._crc is None or self._crc[0] != data_end:
            return None
        return self._crc[1].result()

    def _combined_crc(self, data_end: int) -> int | None:
        """The CRC of [0, data_end) from the chunk records' CRCs and the bytes between them (None
        when a chunk's job did not run, e.g. it was cancelled)."""
        assert self.record_crcs is not None and _crc32_combine is not None
        crcs = self.record_crcs
        if any(pos not in crcs for pos, _ in self.chunks):
            return None
        crc, at = 0, 0
        for pos, length in self.chunks:
            crc = _crc_range(self.fd, at, pos, crc)
            if crc is None:
                return None
            crc = _crc32_combine(crc, crcs[pos], 9 + length)
            at = pos + 9 + length
        return _crc_range(self.fd, at, data_end, crc)

    def close(self) -> None:
        self.pool.shutdown(wait=True, cancel_futures=True)
        self.futures.clear()


def _summary_records(summary: bytes) -> tuple[dict[int, Schema], dict[int, Channel], dict[int, int] | None]:
    """The schemas, channels and per-channel message counts in a summary section's bytes (what
    parses of them: a damaged record ends the walk)."""
    schemas: dict[int, Schema] = {}
    channels: dict[int, Channel] = {}
    counts = None
    p = 0
    try:
        while p + 9 <= len(summary):
            op, length = _OPLEN.unpack_from(summary, p)
            body = summary[p + 9 : p + 9 + length]
            if op == Opcode.SCHEMA:
                sc = Schema.read(_stream(body))
                schemas[sc.id] = sc
            elif op == Opcode.CHANNEL:
                c = Channel.read(_stream(body))
                channels[c.id] = c
            elif op == Opcode.STATISTICS:
                counts = Statistics.read(_stream(body)).channel_message_counts
            p += 9 + length
    except _RECORD_ERRORS:
        pass
    return schemas, channels, counts


_CHUNK_HEAD = struct.Struct("<QQQII")  # start time, end time, uncompressed size, crc, compression length


def _chunk_view(body: bytes) -> Chunk:
    """Parse a Chunk record body (the layout mcap.records.Chunk.read reads) without copying its
    compressed data: ``data`` is a memoryview of ``body``."""
    start_t, end_t, size, crc, clen = _CHUNK_HEAD.unpack_from(body, 0)
    p = _CHUNK_HEAD.size
    compression = bytes(body[p : p + clen]).decode("utf-8")
    p += clen
    (dlen,) = struct.unpack_from("<Q", body, p)
    p += 8
    if p + dlen != len(body):
        raise ValueError(f"chunk data of {dlen} bytes does not fill its record of {len(body)}")
    return Chunk(
        compression=compression,
        data=memoryview(body)[p : p + dlen],
        message_end_time=end_t,
        message_start_time=start_t,
        uncompressed_crc=crc,
        uncompressed_size=size,
    )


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
        rest = p.name[len(stem) + 1 : -len(".mcap")]
        if rest.isdigit():
            found.append((int(rest), p))
    return [p for _, p in sorted(found)]


def read_log(
    paths: list[Path] | Path | str, validate_crcs: bool = True, columns: Sequence[str] = (), records: bool = True
) -> Log:
    """Read a log: one file, or the rotated parts of one run (any order; sorted by part index).

    A truncated part is read up to its last complete chunk (``truncated`` set, a warning says how
    many bytes were lost); missing parts (deleted by retention) and parts of different runs are
    warned about. Raises LogReadError for a missing file, a file that is not MCAP, or a cycle
    schema of another layout.

    ``columns``: cycle fields also wanted as contiguous arrays (``Log.columns``), copied out of
    each chunk while it is in the CPU cache (what an analysis of a long log reads, far cheaper
    than from the 396-byte records afterwards).

    ``records=False`` (with ``columns``): the full record array is never built; ``Log.cycles`` is
    a :class:`CycleColumns` of ``columns`` plus ``cycle`` and ``t_s``, decoded straight from each
    chunk (an hour's 1.4 GB of records neither allocated nor copied). Every check and warning is
    the same. When the cycle numbers are not in order (moved or repeated chunks, where the repeats
    are compared record byte for byte) the log is read again the plain way, so the result is
    exactly that of ``records=True`` then.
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
    for name in columns:
        if name not in CYCLE_DTYPE.names or name.startswith("_"):
            raise ValueError(f"read_log(columns=...): {name!r} is not a cycle field")
    fields = tuple(columns)
    if not records:
        if not columns:
            raise ValueError("read_log(records=False) needs the columns to keep")
        fields = tuple(dict.fromkeys(("cycle", "t_s", *columns)))
    sink = _CycleSink(keep=True, expected=expected, fields=fields, rows=records)
    scans = [FileScan(p, decode=True, validate_crcs=validate_crcs, sink=sink).run() for p in paths]
    for s in scans:
        warnings += s.warnings
    first_meta = next((s for s in scans if s.metadata), scans[0])
    metadata = {name: dict(data) for name, data, _, _ in first_meta.metadata}
    version = metadata.get(META_SEPA, {}).get("log_schema_version")
    if version is not None and version not in READABLE_LOG_SCHEMA_VERSIONS:
        warnings.append(f"log_schema_version {version} differs from this sepa's {LOG_SCHEMA_VERSION}")
    attachments: list[LogAttachment] = []
    seen: set[tuple[str, bytes]] = set()
    for s in scans:
        for a, _, _ in s.attachments:
            key = (a.name, a.data)
            if key not in seen:
                seen.add(key)
                attachments.append(LogAttachment(a.name, a.media_type, a.data, a.log_time, a.create_time))
    damage = [d for s in scans for d in s.damage]
    truncated = any(s.truncated for s in scans)
    bytes_lost = sum(s.bytes_lost for s in scans)
    salvaged = None
    for s in scans:
        mark = next((dict(data) for name, data, _, _ in s.metadata if name == META_SALVAGE), None)
        if mark is None:
            continue
        salvaged = mark
        t, lost, notes = _salvage_notes(s.path, mark)
        truncated |= t
        bytes_lost += lost
        warnings += notes
        damage += _salvage_damage(mark)
    cycles: np.ndarray
    if records:
        cycles = sink.array()
        cols = sink.columns() if columns else None
    else:
        table = sink.columns()
        num = table["cycle"]
        if len(num) > 1 and not bool(np.all(num[1:] > num[:-1])):
            # moved or repeated chunks: put in order and compared from the whole records
            return read_log(paths, validate_crcs, columns)
        cols = {f: table[f] for f in columns}
        # typed as the array it stands in for: it is indexed the same way (fields, rows, len)
        cycles = cast(np.ndarray, CycleColumns(table, sink.count))
    lost_to_damage = sink.lost_to_damage
    events = [e for s in scans for e in s.events]
    status = [m for s in scans for m in s.status]
    runs = {s.sepa_metadata.get("run_id", "") for s in scans}
    reordered = dups = 0
    if len(runs) == 1:  # cycle numbers are unique within one run (not across runs)
        cycles, reordered, dups, note = _order_cycles(cycles)
        if note:
            warnings.append(note)
        if cols is not None and (reordered or dups):  # rows moved: the columns follow the array
            cols = {f: np.ascontiguousarray(cycles[f]) for f in cols}
        if reordered:  # the events and status of the displaced chunks are out of order too
            events.sort(key=lambda e: _t_of(e))
            status.sort(key=lambda e: _t_of(e))
    note = _check_rate(metadata.get(META_SEPA, {}), cycles)
    if note:
        warnings.append(note)
    for name, note in _check_metadata(metadata):
        warnings.append(f"{first_meta.path}: {note}")
        at = next(((off, n) for nm, _, off, n in first_meta.metadata if nm == name), (0, 0))
        damage.append(
            {
                "file": str(first_meta.path),
                "offset": at[0],
                "length": at[1],
                "what": f"a damaged {name} metadata record",
            }
        )
    expected = sum(s.expected_cycles for s in scans)
    if salvaged is not None:  # the salvaged file's own summary counts only what was recovered
        expected = int(salvaged.get("cycles_expected", "0") or 0)
    if (damage or truncated) and expected and expected != len(cycles) + dups:
        warnings.append(
            f"the summary counts {expected} cycle records; {len(cycles)} were read"
            + (f" ({expected - len(cycles)} lost)" if expected > len(cycles) else "")
        )
    return Log(
        cycles=cycles,
        events=events,
        status=status,
        metadata=metadata,
        attachments=attachments,
        truncated=truncated,
        warnings=warnings,
        paths=[s.path for s in scans],
        bytes_lost=bytes_lost,
        damage=damage,
        duplicates_dropped=dups,
        reordered=reordered,
        expected_cycles=expected,
        salvaged=salvaged,
        records_lost_to_damage=lost_to_damage
        + (int(salvaged.get("records_lost_to_damage", "0") or 0) if salvaged else 0),
        columns=cols,
    )


#: the metadata's loop rate and the cycles' median period may differ by this fraction (the median
#: period of a real-time loop that keeps absolute deadlines is within a few µs of nominal)
_RATE_TOLERANCE = 0.002
#: cycles the median period is taken over (the first of the log)
_RATE_SAMPLE = 20_000


def _check_rate(meta: dict[str, str], cycles: np.ndarray) -> str | None:
    """A warning when the ``rate_hz`` metadata is not a rate or disagrees with the cycles' median
    period (from ``t_s`` and the cycle numbers). Metadata records carry no CRC: this catches a
    damaged rate before it skews figures."""
    value = meta.get("rate_hz")
    if value is None:
        return None
    try:
        rate = float(value)
    except ValueError:
        rate = float("nan")
    if not (rate > 0.0 and np.isfinite(rate)):
        return f"metadata rate_hz {value!r} is not a loop rate (damaged metadata?)"
    if len(cycles) <= 10:
        return None
    block = cycles[:_RATE_SAMPLE]  # a long block is as good as the whole log, and far cheaper
    steps = np.diff(block["cycle"].astype(np.int64))
    ok = steps > 0
    period = np.diff(block["t_s"])[ok] / steps[ok]  # per cycle, across gaps too
    period = period[period > 0]
    if not len(period):
        return None
    median = float(np.median(period))
    if abs(median * rate - 1.0) > _RATE_TOLERANCE:
        return (
            f"metadata rate_hz {value} disagrees with the cycles' median period {median * 1e3:.4g} ms "
            f"({1.0 / median:.6g} Hz): damaged metadata, or a loop that mostly ran late"
        )
    return None


#: ``sepa`` metadata values that are decimal integers when intact
_INT_KEYS = ("log_schema_version", "part_index", "start_wall_time_ns", "cycle_record_bytes")


def _check_metadata(metadata: dict[str, dict[str, str]]) -> list[tuple[str, str]]:
    """(record name, warning) for metadata values that cannot be what the recorder wrote
    (metadata records carry no CRC; this catches the flips that break a value's form)."""
    notes = []
    sepa = metadata.get(META_SEPA, {})
    for key in _INT_KEYS:
        value = sepa.get(key)
        if value is not None and not value.isdigit():
            notes.append((META_SEPA, f"metadata {META_SEPA}.{key} = {value[:40]!r} is not an integer (damaged)"))
    config = metadata.get(META_CONFIG, {}).get("json")
    if config is not None:
        try:
            json.loads(config)
        except ValueError as exc:
            notes.append(
                (
                    META_CONFIG,
                    f"metadata {META_CONFIG} is not valid JSON ({exc}): damaged; the run's "
                    "configuration cannot be used",
                )
            )
    return notes


def _t_of(e: dict) -> float:
    try:
        return float(e.get("t_s", 0.0))
    except (TypeError, ValueError):
        return 0.0


def _order_cycles(cycles: np.ndarray) -> tuple[np.ndarray, int, int, str | None]:
    """Cycle records in cycle-number order with each cycle number once (the first copy read).

    Returns (cycles, records that were out of order, records dropped as repeats, a warning or
    None). Every record carries its cycle number, so a chunk that was moved or repeated is
    recognised from the records themselves.
    """
    if len(cycles) < 2:
        return cycles, 0, 0, None
    num = cycles["cycle"]
    step = np.diff(num.astype(np.int64))
    if bool(np.all(step > 0)):
        return cycles, 0, 0, None
    notes = []
    reordered = 0
    if bool(np.any(step < 0)):
        order = np.argsort(num, kind="stable")
        reordered = int(np.count_nonzero(order != np.arange(len(order))))
        cycles = cycles[order]
        num = cycles["cycle"]
        notes.append(f"{reordered} cycle records were out of cycle-number order (chunks moved): put back in order")
    keep = np.ones(len(cycles), dtype=bool)
    keep[1:] = num[1:] != num[:-1]
    dups = int(len(cycles) - np.count_nonzero(keep))
    if dups:
        first = np.nonzero(keep)[0]
        owner = first[np.searchsorted(first, np.nonzero(~keep)[0], side="right") - 1]
        raw = cycles.view(np.uint8).reshape(len(cycles), CYCLE_RECORD_SIZE)
        differ = int(np.count_nonzero(np.any(raw[~keep] != raw[owner], axis=1)))
        repeated = np.unique(num[~keep])
        notes.append(
            f"{dups} cycle records repeat a cycle number already read (cycles {int(repeated[0])}"
            f"…{int(repeated[-1])}; a repeated chunk?): the first copy is kept"
            + (f"; {differ} of the repeats differ from it" if differ else "")
        )
        cycles = cycles[keep]
    return cycles, reordered, dups, "; ".join(notes)


def _salvage_notes(path: Path, mark: dict[str, str]) -> tuple[bool, int, list[str]]:
    """What a ``sepa.salvage`` mark says about the log the file was salvaged from."""
    truncated = mark.get("truncated") == "true"
    try:
        lost = int(mark.get("bytes_lost", "0"))
    except ValueError:
        lost = 0
    notes = []
    src = mark.get("source", "?")
    if truncated:
        notes.append(
            f"{path}: salvaged from {src}, which was truncated ({lost} bytes after its last complete "
            "record lost): whatever the writer had not written is missing"
        )
    damaged = mark.get("bytes_damaged", "0")
    if damaged not in ("", "0"):
        notes.append(f"{path}: salvaged from {src}, in which {damaged} damaged or repeated bytes were skipped")
    return truncated, lost, notes


def _salvage_damage(mark: dict[str, str]) -> list[dict]:
    try:
        ranges = json.loads(mark.get("damage", "[]"))
        return [
            {
                "file": mark.get("source", "?"),
                "offset": int(d["offset"]),
                "length": int(d["length"]),
                "what": f"{d['what']} (before salvage)",
            }
            for d in ranges
        ]
    except (ValueError, TypeError, KeyError):
        return [{"file": mark.get("source", "?"), "offset": 0, "length": 0, "what": "unreadable salvage record"}]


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
            warnings.append(
                f"parts {missing} of this run are not among the files read "
                "(deleted by retention?): the cycles have gaps there"
            )
    return [k[3] for k in keyed], warnings
