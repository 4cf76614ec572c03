"""The writer process: drains the shared-memory rings and writes MCAP parts.

Started for a :class:`sepa.recorder.recorder.Recorder` by :mod:`sepa.recorder.spawn` as
``python -m sepa.recorder.writer CTL_FD RESULT_FD`` (a fresh interpreter: nothing is forked from a
process that may hold threads, and the caller's ``__main__`` is not re-imported), possibly before
the recorder exists (it waits for its configuration line). Stdlib + ``mcap`` only, so it starts in
about 70 ms; a run with ``[live] enabled`` also serves live telemetry from here (:mod:`sepa.live`,
which imports ``foxglove`` and ``numpy`` only then).

Protocol
  * CTL_FD (read end of a pipe whose write end only the control process holds): first one JSON
    line, the writer configuration; afterwards any bytes are wake-ups (the control side waiting
    for ring space in lockstep). End of file means: finish. The control process closes it to ask
    for the end, and the kernel closes it when the control process dies, so a SIGKILLed control
    process still leaves a complete file (``os.getppid()`` is polled too, in case a forked sibling
    holds a copy of the pipe).
  * RESULT_FD: one JSON line ``{"type": "ready"}`` (or ``{"type": "error", ...}``) once the first
    part is open, and one ``{"type": "result", ...}`` line at the end.

The writer ignores SIGINT (a Ctrl-C reaches the whole process group; the control process decides
when logging ends) and on SIGTERM finishes after a grace period unless the control process has
asked first.

Disk full (ENOSPC/EDQUOT/EFBIG while writing, or free space below ``min_free_bytes``): writing
stops for the rest of the run, the file is cut back to its last complete record and closed as a
valid MCAP file, the ``disk_full`` word in shared memory is set and every later record is drained
and counted as discarded, so the control process never blocks and never crashes.
"""

from __future__ import annotations

import errno
import json
import os
import select
import signal
import sys
import time
from pathlib import Path

from mcap.data_stream import RecordBuilder
from mcap.opcode import Opcode
from mcap.records import Channel, DataEnd, Footer, Message, Schema
from mcap.writer import CompressionType, IndexType, Writer

from sepa.live import LiveError, start_for_writer
from sepa.recorder import ring
from sepa.recorder.channels import (
    CYCLE_TOPIC,
    EVENT_JSON_SCHEMA,
    EVENT_SCHEMA_NAME,
    EVENT_TOPIC,
    META_SEPA,
    STATUS_JSON_SCHEMA,
    STATUS_SCHEMA_NAME,
    STATUS_TOPIC,
    part_path,
)
from sepa.recorder.mcap_format import MCAP_MAGIC

#: records drained per pass before the tail is published
BATCH = 2048
#: sleep of the writer when both rings are empty, s
POLL_S = 0.005
#: how often the writer does its chores (free space, drop events, stats), s
CHORES_PERIOD_S = 0.1
#: how often free space is checked, s
FREE_CHECK_PERIOD_S = 0.5
#: at most one drop event per this period, s
DROP_EVENT_PERIOD_S = 1.0
#: after SIGTERM the writer waits this long for the control process to close it, s
TERM_GRACE_S = 5.0
DISK_FULL_ERRNOS = {errno.ENOSPC, errno.EDQUOT, errno.EFBIG}
#: test hook: a write that would take the total written past this many bytes fails with ENOSPC
FAULT_ENV = "SEPA_RECORDER_FAULT_ENOSPC_AFTER_BYTES"
#: test hook: once this many bytes are written, free space reads as 0 (the min_free_bytes path)
FAULT_LOW_FREE_ENV = "SEPA_RECORDER_FAULT_LOW_FREE_AFTER_BYTES"

_COMPRESSION = {"zstd": CompressionType.ZSTD, "lz4": CompressionType.LZ4, "none": CompressionType.NONE}


class StartError(Exception):
    """The first part could not be opened (message says why)."""


class _PartStream:
    """The byte sink of one part: unbuffered writes, exact position, last complete-record offset.

    The mcap Writer hands over whole records per ``write`` call, so after a successful call the
    file ends on a record boundary (``good``). A failed write leaves ``pos > good``; the file is
    cut back to ``good`` before it is closed.
    """

    def __init__(self, path: Path, session: "WriterSession"):
        self.path = path
        self.fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL | os.O_CLOEXEC, 0o644)
        self.pos = 0
        self.good = 0
        self._session = session

    def write(self, data) -> int:
        n = len(data)
        if n == 0:
            return 0
        mv = memoryview(data)
        budget = self._session.fault_budget
        if budget is not None:
            if n > budget:
                if budget > 0:
                    self._write_all(mv[:budget])
                self._session.fault_budget = None  # one shot: the cut afterwards frees space again
                raise OSError(errno.ENOSPC, f"No space left on device (injected by {FAULT_ENV})")
            self._session.fault_budget = budget - n
        self._write_all(mv)
        self.good = self.pos
        if mv[0] == Opcode.CHUNK:
            self._session.on_chunk_written()
        return n

    def _write_all(self, mv: memoryview) -> None:
        while mv:
            k = os.write(self.fd, mv)
            self.pos += k
            self._session.bytes_written += k
            mv = mv[k:]

    def tell(self) -> int:
        return self.pos

    def flush(self) -> None:
        pass

    def close(self, sync: bool = True) -> None:
        if self.fd < 0:
            return
        try:
            if sync:
                os.fsync(self.fd)
        except OSError:
            pass
        finally:
            os.close(self.fd)
            self.fd = -1

    def cut_to_good(self) -> None:
        """Drop a partly written record at the end (ftruncate needs no free space)."""
        if self.pos != self.good:
            os.ftruncate(self.fd, self.good)
            os.lseek(self.fd, self.good, os.SEEK_SET)
            self.pos = self.good


def _minimal_end() -> bytes:
    """DataEnd + Footer without summary + magic: closes a cut file as a valid MCAP file."""
    rb = RecordBuilder()
    DataEnd(0).write(rb)
    Footer(summary_start=0, summary_offset_start=0, summary_crc=0).write(rb)
    return rb.end() + MCAP_MAGIC


def _json_bytes(obj: dict) -> bytes:
    return json.dumps(obj, separators=(",", ":"), allow_nan=False, default=str).encode()


def _t_ns(t_s: float) -> int:
    """Cycle time in s -> ns since the loop started (0 for negative or non-finite times)."""
    if 0.0 <= t_s < 1.8e10:
        return int(t_s * 1e9 + 0.5)
    return 0


class WriterSession:
    """Everything the writer process does, given its configuration and the mapped shared block."""

    def __init__(self, config: dict, mm, ppid: int):
        self.cfg = config
        self.params = config["params"]
        self.mm = mm
        self.ppid = ppid
        self.layout = ring.RingLayout.read_description(mm)
        self.first = Path(config["first_path"])
        self.directory = self.first.parent
        fault = os.environ.get(FAULT_ENV)
        self.fault_budget: int | None = int(fault) if fault else None
        low_free = os.environ.get(FAULT_LOW_FREE_ENV)
        self.fault_low_free_after: int | None = int(low_free) if low_free else None
        #: MCAP log/publish times are this wall-clock start (Unix ns, the loop's t_s = 0) plus the
        #: loop time (log_schema_version 2); the loop time itself stays in every record (t / t_s)
        self.wall0_ns = int(config.get("start_wall_time_ns") or 0)
        self.bytes_written = 0
        self.part_index = -1
        self.parts: list[Path] = []
        self.part_sizes: dict[Path, int] = {}
        self.deleted: list[Path] = []
        self.stream: _PartStream | None = None
        self.mcap: Writer | None = None
        self.ch_cycle = self.ch_event = self.ch_status = 0
        self.event_schema_id = 0
        self.chunk_written = False
        # counts: pending = in the chunk being built, committed = in a chunk on disk
        self.pending = [0, 0, 0]
        self.committed = [0, 0, 0]
        self.lost_unwritten = [0, 0, 0]  # were pending when writing failed
        self.pending_since = 0.0
        self.discarded = 0
        self.msg_discarded = 0
        self.stopped = False
        self.disk_full = False
        self.errors: list[str] = []
        self.cyc_tail = 0
        self.msg_tail = 0
        self.last_t_s = 0.0
        self.part_has_cycles = False
        self.next_rotate_t = float(self.params["rotate_s"]) if self.params["rotate_s"] > 0 else float("inf")
        self.reported_dropped = 0
        self.reported_msg_dropped = 0
        self.last_drop_event = -1e9
        self.last_free_check = -1e9
        self.event_seq = 0
        self.end_reason = ""
        #: the live telemetry server (sepa.live) when the run has [live] enabled, else None
        self.live = None

    def _log_ns(self, t_s: float) -> int:
        """MCAP log time of loop time ``t_s`` (s): the run's wall-clock start + t_s, Unix ns."""
        return self.wall0_ns + _t_ns(t_s)

    # -- parts ---------------------------------------------------------------------------------

    def open_first_part(self) -> None:
        try:
            self.live = start_for_writer(self.cfg)  # before any file exists: a refused port leaves nothing
        except LiveError as exc:
            raise StartError(str(exc)) from None
        free = self._free_bytes()
        if free is not None and free < self.params["min_free_bytes"]:
            raise StartError(
                f"disk full: {free} bytes free in {self.directory}, below recorder.min_free_bytes="
                f"{self.params['min_free_bytes']}"
            )
        try:
            self._open_part()
        except OSError as exc:
            if self.stream is not None:
                self.stream.close(sync=False)
                try:
                    os.unlink(self.stream.path)
                except OSError:
                    pass
            raise StartError(f"cannot write {self.first}: {exc}") from exc
        ring.write_u64(self.mm, ring.OFF_WRITER_STATE, ring.WRITER_RUNNING)

    def _open_part(self) -> None:
        self.part_index += 1
        path = part_path(self.first, self.part_index)
        self.stream = None
        self.mcap = None
        self.stream = _PartStream(path, self)
        self.parts.append(path)
        ring.write_u64(self.mm, ring.OFF_PARTS, len(self.parts) + len(self.deleted))
        w = Writer(
            self.stream,
            chunk_size=int(self.params["chunk_bytes"]),
            compression=_COMPRESSION[self.params["compression"]],
            index_types=IndexType.ALL,
            # the data-section CRC covers what lies outside the chunks (metadata, attachments): the
            # reader checks it, so a bit flip there is reported instead of read as the truth
            enable_data_crcs=True,
        )
        self.mcap = w
        self.part_has_cycles = False
        w.start(profile="", library=self.cfg["library"])
        sc = self.cfg["cycle_schema"]
        s_cycle = w.register_schema(sc["name"], "ros2msg", sc["text"].encode())
        s_event = w.register_schema(EVENT_SCHEMA_NAME, "jsonschema", EVENT_JSON_SCHEMA.encode())
        s_status = w.register_schema(STATUS_SCHEMA_NAME, "jsonschema", STATUS_JSON_SCHEMA.encode())
        self.event_schema_id = s_event
        self.ch_cycle = w.register_channel(CYCLE_TOPIC, "cdr", s_cycle)
        self.ch_event = w.register_channel(EVENT_TOPIC, "json", s_event)
        self.ch_status = w.register_channel(STATUS_TOPIC, "json", s_status)
        for name, record in self.cfg["metadata"].items():
            data = dict(record)
            if name == META_SEPA:
                data["part_index"] = str(self.part_index)
                data["first_part"] = self.first.name
            w.add_metadata(name, data)
        att = self.cfg.get("attachment")
        if att:
            start_ns = int(self.cfg["start_wall_time_ns"])
            w.add_attachment(
                create_time=start_ns,
                log_time=self._log_ns(self.last_t_s),
                name=att["name"],
                media_type=att["media_type"],
                data=att["text"].encode(),
            )

    def _finish_part(self) -> bool:
        """Finish the current part (summary, footer), close it. False if that failed."""
        if self.mcap is None or self.stream is None:
            return True
        try:
            self.mcap.finish()
        except OSError as exc:
            self._write_failed(exc, "finishing part")
            return False
        self.part_sizes[self.stream.path] = self.stream.pos
        self.stream.close()
        self.stream = None
        self.mcap = None
        return True

    def _rotate(self) -> None:
        free = self._free_bytes()
        if free is not None and free < self.params["min_free_bytes"]:
            self._stop_disk_full(free)  # the event goes into the part being finished
            return
        if not self._finish_part():
            return
        try:
            self._open_part()
        except OSError as exc:
            self._write_failed(exc, "opening part")
            return
        self._apply_retention()

    def _apply_retention(self) -> None:
        keep = int(self.params["keep_parts"])
        max_total = int(self.params["max_total_bytes"])
        while len(self.parts) > 1:
            total = sum(self.part_sizes.get(p, 0) for p in self.parts[:-1])
            total += self.stream.pos if self.stream is not None else 0
            if keep and len(self.parts) > keep:
                reason = f"keep_parts={keep}"
            elif max_total and total > max_total:
                reason = f"max_total_bytes={max_total} (run total {total} bytes)"
            else:
                break
            oldest = self.parts[0]
            try:
                os.unlink(oldest)
            except FileNotFoundError:
                pass
            except OSError as exc:
                self.errors.append(f"retention: cannot delete {oldest}: {exc}")
                break
            self.parts.pop(0)
            size = self.part_sizes.pop(oldest, 0)
            self.deleted.append(oldest)
            self._own_event("recorder.part_deleted", path=str(oldest), bytes=size, reason=reason)

    # -- failures --------------------------------------------------------------------------------

    def _write_failed(self, exc: OSError, during: str) -> None:
        path = self.stream.path if self.stream is not None else self.first
        full = exc.errno in DISK_FULL_ERRNOS
        self.errors.append(
            f"{'disk full' if full else 'write error'} while {during} {path}: {exc}; "
            "writing stopped, later records are discarded"
        )
        for i in range(3):
            self.lost_unwritten[i] += self.pending[i]
            self.pending[i] = 0
        event = {
            "t_s": self.last_t_s,
            "kind": "recorder.disk_full" if full else "recorder.write_error",
            "errno": exc.errno,
            "error": str(exc),
            "during": during,
            "path": str(path),
            "policy": self.params["on_disk_full"],
        }
        self._abort_part(event)
        self.stopped = True
        ring.write_u64(self.mm, ring.OFF_WRITER_STATE, ring.WRITER_STOPPED)
        if full:
            self.disk_full = True
            ring.write_u64(self.mm, ring.OFF_DISK_FULL, 1)

    def _abort_part(self, event: dict | None = None) -> None:
        """Cut the current part back to its last complete record and close it as valid MCAP.

        With ``event``, first try to append it (schema, channel and message records outside any
        chunk): after the cut freed the partial write there is often room for a few bytes.
        """
        s = self.stream
        self.mcap = None
        self.stream = None
        if s is None:
            return
        try:
            s.cut_to_good()
            if s.good < len(MCAP_MAGIC) + 9:  # not even a header: nothing worth keeping
                s.close(sync=False)
                os.unlink(s.path)
                self.parts.remove(s.path)
                return
            endings = [_minimal_end()]
            if event is not None:
                endings.insert(0, self._event_records(event) + endings[0])
            for i, end in enumerate(endings):
                try:
                    s.write(end)
                    if event is not None and i == 0:
                        self.committed[1] += 1
                    break
                except OSError:
                    s.cut_to_good()
            self.part_sizes[s.path] = s.pos
        except OSError as exc:
            self.errors.append(f"could not close {s.path} cleanly: {exc}; salvage it")
        finally:
            s.close()

    def _event_records(self, event: dict) -> bytes:
        """Schema + channel + message records of one event, for writing outside a chunk."""
        rb = RecordBuilder()
        Schema(
            id=self.event_schema_id, name=EVENT_SCHEMA_NAME, encoding="jsonschema", data=EVENT_JSON_SCHEMA.encode()
        ).write(rb)
        Channel(
            id=self.ch_event, topic=EVENT_TOPIC, message_encoding="json", metadata={}, schema_id=self.event_schema_id
        ).write(rb)
        t_ns = self._log_ns(self.last_t_s)
        self.event_seq += 1
        Message(
            channel_id=self.ch_event,
            log_time=t_ns,
            data=_json_bytes(event),
            publish_time=t_ns,
            sequence=self.event_seq & 0xFFFFFFFF,
        ).write(rb)
        return rb.end()

    def _stop_disk_full(self, free: int) -> None:
        self.disk_full = True
        self.errors.append(
            f"disk full: {free} bytes free in {self.directory}, below min_free_bytes="
            f"{self.params['min_free_bytes']}; writing stopped, later records are discarded"
        )
        if self.mcap is not None:
            self._own_event(
                "recorder.disk_full",
                free_bytes=free,
                min_free_bytes=self.params["min_free_bytes"],
                policy=self.params["on_disk_full"],
            )
        ok = self._finish_part()
        if ok:
            for i in range(3):
                self.committed[i] += self.pending[i]
                self.pending[i] = 0
        self.stopped = True
        self.disk_full = True
        ring.write_u64(self.mm, ring.OFF_DISK_FULL, 1)
        ring.write_u64(self.mm, ring.OFF_WRITER_STATE, ring.WRITER_STOPPED)

    def _free_bytes(self) -> int | None:
        if self.fault_low_free_after is not None and self.bytes_written >= self.fault_low_free_after:
            return 0
        try:
            st = os.statvfs(self.directory)
        except OSError:
            return None
        return st.f_bavail * st.f_frsize

    # -- writing ---------------------------------------------------------------------------------

    def on_chunk_written(self) -> None:
        for i in range(3):
            self.committed[i] += self.pending[i]
            self.pending[i] = 0
        self.chunk_written = True

    def _after_chunk(self) -> None:
        """After each chunk written (about once per chunk_bytes): is there still room?"""
        self.chunk_written = False
        if self.disk_full:
            return
        free = self._free_bytes()
        self.last_free_check = time.monotonic()
        if free is not None and free < self.params["min_free_bytes"]:
            self._stop_disk_full(free)

    def _write_cycle(self, data: bytes, t_s: float, cycle: int) -> None:
        if self.stopped:
            self.discarded += 1
            return
        if t_s >= self.next_rotate_t:
            rotate_s = float(self.params["rotate_s"])
            self.next_rotate_t = (int(t_s // rotate_s) + 1) * rotate_s
            if self.part_has_cycles:
                self._rotate()
                if self.stopped:
                    self.discarded += 1
                    return
        self.last_t_s = t_s
        t_ns = self.wall0_ns + _t_ns(t_s)
        if self.pending[0] + self.pending[1] + self.pending[2] == 0:
            self.pending_since = time.monotonic()
        self.pending[0] += 1
        try:
            self.mcap.add_message(self.ch_cycle, t_ns, data, t_ns, cycle & 0xFFFFFFFF)
        except OSError as exc:
            self._write_failed(exc, "writing")
            return
        self.part_has_cycles = True
        if self.chunk_written:
            self._after_chunk()
            if self.stopped:
                return
        rb = self.params["rotate_bytes"]
        if rb and self.stream.pos >= rb:
            self._rotate()

    def _write_message(self, kind: int, t_s: float, payload: bytes) -> None:
        if self.live is not None:  # every event and status, the recorder's own included
            self.live.publish_message(kind, t_s, payload)
        if self.stopped:
            self.msg_discarded += 1
            return
        if kind == ring.MSG_KIND_EVENT:
            channel, slot = self.ch_event, 1
        else:
            channel, slot = self.ch_status, 2
        t_ns = self._log_ns(t_s)
        if self.pending[0] + self.pending[1] + self.pending[2] == 0:
            self.pending_since = time.monotonic()
        self.pending[slot] += 1
        self.event_seq += 1
        try:
            self.mcap.add_message(channel, t_ns, payload, t_ns, self.event_seq & 0xFFFFFFFF)
        except OSError as exc:
            self._write_failed(exc, "writing")
            return
        if self.chunk_written:
            self._after_chunk()

    def _own_event(self, kind: str, **fields) -> None:
        """An event written by the recorder itself, at the latest cycle time seen."""
        if self.stopped:
            return  # nowhere to write it; the result and the control side report the cause
        msg = {"t_s": self.last_t_s, "kind": kind}
        msg.update(fields)
        self._write_message(ring.MSG_KIND_EVENT, self.last_t_s, _json_bytes(msg))

    # -- draining --------------------------------------------------------------------------------

    def drain_cycles(self) -> int:
        mm = self.mm
        tail = self.cyc_tail
        n = ring.U64.unpack_from(mm, ring.OFF_CYC_HEAD)[0] - tail
        if n <= 0:
            return 0
        if n > BATCH:
            n = BATCH
        cap = self.layout.cycle_capacity
        size = self.layout.record_size
        base = self.layout.cycle_base
        t_s_of = ring.RECORD_T_S.unpack_from
        cycle_of = ring.RECORD_CYCLE.unpack_from
        write = self._write_cycle
        for seq in range(tail, tail + n):
            off = base + (seq % cap) * size
            data = mm[off : off + size]
            write(data, t_s_of(data, ring.RECORD_T_S_OFFSET)[0], cycle_of(data, ring.RECORD_CYCLE_OFFSET)[0])
        if self.live is not None:  # before the tail moves: the slots are still ours
            self.live.publish_ring(mm, self.layout, tail, n)
        self.cyc_tail = tail + n
        ring.U64.pack_into(mm, ring.OFF_CYC_TAIL, self.cyc_tail)
        return n

    def drain_messages(self) -> int:
        mm = self.mm
        tail = self.msg_tail
        n = ring.U64.unpack_from(mm, ring.OFF_MSG_HEAD)[0] - tail
        if n <= 0:
            return 0
        slots = self.layout.msg_slots
        slot_bytes = self.layout.msg_slot_bytes
        base = self.layout.msg_base
        hdr = ring.MSG_HEADER
        for seq in range(tail, tail + n):
            off = base + (seq % slots) * slot_bytes
            length, kind, t_s = hdr.unpack_from(mm, off)
            payload = mm[off + hdr.size : off + hdr.size + length]
            self._write_message(kind, t_s, payload)
        self.msg_tail = tail + n
        ring.U64.pack_into(mm, ring.OFF_MSG_TAIL, self.msg_tail)
        return n

    # -- chores ----------------------------------------------------------------------------------

    def chores(self, now: float, final: bool = False) -> None:
        mm = self.mm
        if not self.stopped and self.mcap is not None:
            if sum(self.pending) and now - self.pending_since >= self.params["flush_period_s"]:
                try:
                    self.mcap.flush()  # finishes the chunk in progress
                except OSError as exc:
                    self._write_failed(exc, "writing")
            if now - self.last_free_check >= FREE_CHECK_PERIOD_S:
                self.last_free_check = now
                free = self._free_bytes()
                if free is not None and free < self.params["min_free_bytes"]:
                    self._stop_disk_full(free)
            if self.params["max_total_bytes"] and len(self.parts) > 1:
                self._apply_retention()
        dropped = ring.read_u64(mm, ring.OFF_CYC_DROPPED)
        if dropped > self.reported_dropped and (final or now - self.last_drop_event >= DROP_EVENT_PERIOD_S):
            self._own_event(
                "recorder.dropped",
                dropped_total=dropped,
                dropped_new=dropped - self.reported_dropped,
                reason="cycle ring full",
            )
            self.reported_dropped = dropped
            self.last_drop_event = now
        mdropped = ring.read_u64(mm, ring.OFF_MSG_DROPPED)
        if mdropped > self.reported_msg_dropped and (final or now - self.last_drop_event >= DROP_EVENT_PERIOD_S):
            self._own_event(
                "recorder.events_dropped",
                dropped_total=mdropped,
                dropped_new=mdropped - self.reported_msg_dropped,
                reason="event ring full",
            )
            self.reported_msg_dropped = mdropped
            self.last_drop_event = now
        if self.live is not None:
            self.live.tick(now)
        self.publish_stats()

    def publish_stats(self) -> None:
        mm = self.mm
        ring.write_u64(mm, ring.OFF_RECORDS, self.committed[0])
        ring.write_u64(mm, ring.OFF_EVENTS, self.committed[1])
        ring.write_u64(mm, ring.OFF_STATUS, self.committed[2])
        ring.write_u64(mm, ring.OFF_DISCARDED, self.discarded + self.lost_unwritten[0])
        ring.write_u64(mm, ring.OFF_MSG_DISCARDED, self.msg_discarded + self.lost_unwritten[1] + self.lost_unwritten[2])
        ring.write_u64(mm, ring.OFF_BYTES, self.bytes_written)

    # -- main loop -------------------------------------------------------------------------------

    def run(self, ctl_fd: int, term_flag: list) -> None:
        next_chores = 0.0
        finishing = False
        while True:
            n = self.drain_cycles()
            m = self.drain_messages()
            now = time.monotonic()
            if now >= next_chores:
                self.chores(now)
                next_chores = now + CHORES_PERIOD_S
            if finishing:
                if n == 0 and m == 0:
                    break
                continue
            if n >= BATCH:
                continue
            readable = select.select([ctl_fd], [], [], POLL_S)[0]
            if readable:
                try:
                    data = os.read(ctl_fd, 4096)
                except OSError:
                    data = b""
                if not data:
                    finishing = True
                    self.end_reason = "closed" if ring.read_u64(self.mm, ring.OFF_CLOSING) else "parent_died"
            if not finishing and os.getppid() != self.ppid:
                finishing = True
                self.end_reason = "parent_died"
            if not finishing and term_flag and time.monotonic() - term_flag[0] > TERM_GRACE_S:
                finishing = True
                self.end_reason = "sigterm"
        if self.end_reason == "parent_died":
            self._own_event(
                "recorder.parent_died", ppid=self.ppid, note="control process ended without closing the recorder"
            )
        elif self.end_reason == "sigterm":
            self._own_event("recorder.sigterm", note="writer got SIGTERM and the control process did not close it")
        self.chores(time.monotonic(), final=True)
        if not self.stopped:
            if self._finish_part():
                self.on_chunk_written()  # finish() wrote the last chunk
        self.close_live()
        self.publish_stats()
        ring.write_u64(self.mm, ring.OFF_WRITER_STATE, ring.WRITER_FINISHED)

    def close_live(self) -> None:
        """Stop the live server (after the log is complete); its errors join the result's."""
        if self.live is not None:
            live, self.live = self.live, None
            self.errors.extend(live.close())

    def result(self) -> dict:
        return {
            "type": "result",
            "parts": [str(p) for p in self.parts],
            "deleted_parts": [str(p) for p in self.deleted],
            "records": self.committed[0],
            "events": self.committed[1],
            "status": self.committed[2],
            "discarded": self.discarded + self.lost_unwritten[0],
            "msg_discarded": self.msg_discarded + self.lost_unwritten[1] + self.lost_unwritten[2],
            "disk_full": self.disk_full,
            "errors": self.errors,
            "bytes": self.bytes_written,
            "end_reason": self.end_reason,
        }


def _read_config(fd: int) -> dict:
    buf = bytearray()
    while b"\n" not in buf:
        chunk = os.read(fd, 65536)
        if not chunk:
            raise StartError("control process closed the pipe before sending the configuration")
        buf += chunk
    return json.loads(bytes(buf[: buf.index(b"\n")]))


def _send(fd: int, obj: dict) -> None:
    data = (json.dumps(obj) + "\n").encode()
    try:
        while data:
            k = os.write(fd, data)
            data = data[k:]
    except OSError:
        pass  # control process gone: nobody to tell


def _reset_scheduling(cpus: list[int]) -> None:
    """Do not inherit the control thread's real-time policy or CPU pinning."""
    try:
        if os.sched_getscheduler(0) != os.SCHED_OTHER:
            os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
    except (OSError, AttributeError):
        pass
    try:
        os.sched_setaffinity(0, set(cpus) if cpus else set(range(os.cpu_count() or 1)))
    except (OSError, AttributeError, ValueError):
        pass


def _attach(config: dict):
    import mmap

    fd = os.open(config["shm_path"], os.O_RDWR)
    try:
        return mmap.mmap(fd, int(config["total_bytes"]))
    finally:
        os.close(fd)


def main(argv: list[str]) -> int:
    ctl_fd, res_fd = int(argv[1]), int(argv[2])
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    term_flag: list = []
    signal.signal(signal.SIGTERM, lambda *_: term_flag.append(time.monotonic()) if not term_flag else None)
    ppid = os.getppid()
    try:
        config = _read_config(ctl_fd)
        _reset_scheduling(config["params"].get("writer_cpus") or [])
        mm = _attach(config)
        session = WriterSession(config, mm, ppid)
        session.open_first_part()
    except Exception as exc:  # noqa: BLE001 - reported to the control process, which raises
        _send(res_fd, {"type": "error", "error": f"{type(exc).__name__}: {exc}"})
        return 1
    _send(res_fd, {"type": "ready", "pid": os.getpid(), "path": str(session.first)})
    try:
        session.run(ctl_fd, term_flag)
    except Exception as exc:  # noqa: BLE001 - never die silently: report and close what we can
        import traceback

        session.errors.append(f"writer failed: {type(exc).__name__}: {exc}\n{traceback.format_exc()}")
        session._abort_part()
        session.close_live()
    _send(res_fd, session.result())
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv))
