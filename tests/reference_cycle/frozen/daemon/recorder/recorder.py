"""The control-side recorder API: one fixed record per cycle into a shared-memory ring.

The control loop calls :meth:`Recorder.put_cycle` once per cycle (about a microsecond: one
``struct.pack_into`` into a preallocated slot and one counter store, no allocation besides the
argument tuple, no system call, no lock). A separate writer process (:mod:`sepa.recorder.writer`)
drains the ring, encodes MCAP, compresses, rotates and deletes parts, so the control process never
holds the interpreter for encoding work and never waits for the disk.

Real-time mode: a full ring drops the record and counts it (``put_cycle`` returns False); the
writer writes a ``recorder.dropped`` event into the log. Lockstep mode: a full ring makes
``put_cycle`` wait for space (back-pressure), so a lockstep run's log is complete and identical
run to run.

Single producer: call ``put_cycle`` from one thread (the control thread). ``put_event`` and
``put_status`` may come from any thread (they take a lock).
"""

from __future__ import annotations

import json
import math
import os
import select
import struct
import subprocess
import threading
import time
import uuid
from dataclasses import dataclass, field
from datetime import datetime, timezone
from multiprocessing import shared_memory
from pathlib import Path
from typing import Mapping

from sepa import LOG_SCHEMA_VERSION, __version__
from sepa.errors import SepaError
from sepa.record_layout import (
    CDR_LE_HEADER,
    CYCLE_N_VALUES,
    CYCLE_RECORD_SIZE,
    CYCLE_SCHEMA_NAME,
    CYCLE_SCHEMA_TEXT,
    CYCLE_STRUCT,
)
from sepa.recorder import ring
from sepa.recorder.channels import META_CONFIG, META_SEPA, part_path
from sepa.recorder.params import RecorderParams
from sepa.recorder.spawn import take_writer

#: keys of the "sepa" metadata record that the recorder owns
RESERVED_SEPA_KEYS = frozenset(
    {
        "log_schema_version",
        "sepa_version",
        "run_id",
        "part_index",
        "first_part",
        "start_wall_time_ns",
        "start_wall_time_utc",
        "lockstep",
        "cycle_schema",
        "cycle_record_bytes",
        "recorder_compression",
        "recorder_chunk_bytes",
        "config_name",
    }
)


class RecorderError(SepaError):
    """The recorder could not start or was used wrongly (message says why)."""


@dataclass
class RecorderStats:
    """Live counts (cheap: read from shared memory; call it about once a second, not per cycle)."""

    records: int  #: cycle records in complete chunks on disk
    dropped: int  #: cycle records not logged so far (ring full + discarded by a stopped writer)
    queued: int  #: cycle records waiting in the ring
    events: int  #: event messages on disk
    status: int  #: status messages on disk
    events_dropped: int  #: events/status not logged so far
    disk_full: bool
    writer_alive: bool
    bytes: int  #: bytes written so far, all parts


@dataclass
class RecorderResult:
    """What a closed recorder wrote. Counts are exact when ``errors`` is empty."""

    parts: list[Path]  #: parts on disk, in order (deleted ones not included)
    records: int  #: cycle records written
    dropped: int  #: cycle records given to put_cycle and not written (any reason)
    events: int  #: event messages written (the recorder's own included)
    disk_full: bool
    errors: list[str]
    status: int = 0  #: status messages written
    events_dropped: int = 0  #: put_event/put_status messages not written (any reason)
    ring_full_drops: int = 0  #: part of ``dropped``: the cycle ring was full (real-time mode)
    deleted_parts: list[Path] = field(default_factory=list)  #: parts removed by retention
    bytes: int = 0  #: bytes written, all parts (deleted ones included)


def _clean_json(obj):
    """Make obj JSON-safe: non-finite floats -> None, numpy scalars/arrays -> Python, other -> str."""
    if isinstance(obj, float):
        return obj if math.isfinite(obj) else None
    if obj is None or isinstance(obj, (str, bool, int)):
        return obj
    if isinstance(obj, Mapping):
        return {str(k): _clean_json(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple, set, frozenset)):
        return [_clean_json(v) for v in obj]
    if hasattr(obj, "tolist"):  # numpy scalar or array
        return _clean_json(obj.tolist())
    return str(obj)


def _dumps(obj: dict) -> bytes:
    try:
        return json.dumps(obj, separators=(",", ":"), allow_nan=False).encode()
    except (TypeError, ValueError):
        return json.dumps(_clean_json(obj), separators=(",", ":"), allow_nan=False).encode()


class Recorder:
    """Logs every control cycle to MCAP through a shared-memory ring and a writer process.

    Args:
        params: recorder parameters.
        path: log file of the first part, ``<stem>.mcap``; a relative path is resolved against
            ``params.directory``. Later parts are ``<stem>.001.mcap``, ``<stem>.002.mcap`` ...
            Existing files are never overwritten (start() refuses).
        lockstep: True for simulated time: back-pressure instead of drops.
        metadata: str values go into the ``sepa`` metadata record; dict values (str -> str) become
            metadata records of their own, named by their key. ``"sepa.config"`` given as a str
            (the resolved configuration as JSON) becomes the record ``sepa.config`` =
            ``{"json": text}``.
        config_text: the configuration file as read (TOML), stored as an attachment; None = none.
        config_name: name of that attachment (e.g. the file name).
        rate_hz: nominal loop rate, Hz, recorded in the ``sepa`` metadata.
    """

    def __init__(
        self,
        params: RecorderParams,
        path: Path | str,
        lockstep: bool,
        metadata: Mapping[str, str | Mapping[str, str]] | None = None,
        config_text: str | None = None,
        config_name: str = "config.toml",
        *,
        rate_hz: float | None = None,
    ):
        if not isinstance(params, RecorderParams):
            raise TypeError(f"params must be RecorderParams, got {type(params).__name__}")
        path = Path(path)
        if not path.is_absolute():
            path = Path(params.directory) / path
        if not path.name.endswith(".mcap") or path.name == ".mcap":
            raise RecorderError(f"log path {path}: the file name must end in .mcap")
        self.params = params
        self.path = path.absolute()
        self.lockstep = bool(lockstep)
        self._records = self._check_metadata(metadata or {}, rate_hz)
        if config_text is not None and not isinstance(config_text, str):
            raise RecorderError(f"config_text must be str or None, got {type(config_text).__name__}")
        if not isinstance(config_name, str) or not config_name:
            raise RecorderError("config_name must be a non-empty string")
        self._config_text = config_text
        self._config_name = config_name
        self.run_id = uuid.uuid4().hex
        self._layout = ring.RingLayout(
            cycle_capacity=params.ring_records,
            record_size=CYCLE_RECORD_SIZE,
            msg_slots=params.event_ring_slots,
            msg_slot_bytes=(ring.MSG_HEADER.size + params.event_max_bytes + 63) // 64 * 64,
        )
        self._state = "new"
        self._shm: shared_memory.SharedMemory | None = None
        self._buf = None
        self._proc: subprocess.Popen | None = None
        self._ctl_w = -1
        self._res_r = -1
        self._res_buf = bytearray()
        # producer state (Python ints, mirrored into shared memory)
        self._cap = params.ring_records
        self._base = self._layout.cycle_base
        self._size = CYCLE_RECORD_SIZE
        self._head = 0
        self._tail_seen = 0
        self._dropped = 0
        self._msg_head = 0
        self._msg_tail_seen = 0
        self._msg_dropped = 0
        self._msg_lock = threading.Lock()
        self._last_status_t = -math.inf
        self._writer_dead = False
        self._result: RecorderResult | None = None

    # -- set-up ----------------------------------------------------------------------------------

    @staticmethod
    def _check_metadata(metadata, rate_hz) -> dict[str, dict[str, str]]:
        if not isinstance(metadata, Mapping):
            raise RecorderError(f"metadata must be a mapping, got {type(metadata).__name__}")
        sepa: dict[str, str] = {}
        records: dict[str, dict[str, str]] = {}
        for key, value in metadata.items():
            if not isinstance(key, str) or not key:
                raise RecorderError(f"metadata key {key!r} must be a non-empty string")
            if isinstance(value, str) and key == META_CONFIG:
                records[key] = {"json": value}  # the resolved configuration, as JSON text
            elif isinstance(value, str):
                if key in RESERVED_SEPA_KEYS:
                    raise RecorderError(f"metadata key {key!r} is written by the recorder itself")
                sepa[key] = value
            elif isinstance(value, Mapping):
                if key == META_SEPA:
                    raise RecorderError(
                        "metadata record 'sepa' is the recorder's: pass its keys as plain str values instead"
                    )
                for k, v in value.items():
                    if not isinstance(k, str) or not isinstance(v, str):
                        raise RecorderError(
                            f"metadata[{key!r}][{k!r}]: keys and values must be str, "
                            f"got {type(k).__name__} -> {type(v).__name__}"
                        )
                records[key] = dict(value)
            else:
                raise RecorderError(
                    f"metadata[{key!r}]: must be str or a str -> str mapping, got {type(value).__name__}"
                )
        if rate_hz is not None:
            if not (isinstance(rate_hz, (int, float)) and math.isfinite(rate_hz) and rate_hz > 0):
                raise RecorderError(f"rate_hz must be a positive number, got {rate_hz!r}")
            sepa["rate_hz"] = repr(float(rate_hz))
        return {META_SEPA: sepa, **records}

    def start(self, wall_time_ns: int | None = None) -> None:
        """Create the ring, start the writer process and wait until the first part is open.

        ``wall_time_ns``: wall-clock time (ns since the Unix epoch) of the loop's t_s = 0,
        recorded in the metadata; default now. Raises RecorderError when the log cannot be
        written (existing file, unwritable directory, disk below ``min_free_bytes``, writer did
        not start within ``start_timeout_s``). Takes about 0.1-0.2 s: call it before the loop.
        """
        if self._state != "new":
            raise RecorderError(f"start(): recorder is {self._state}")
        self._state = "starting"
        try:
            self._start(time.time_ns() if wall_time_ns is None else int(wall_time_ns))
        except BaseException:
            self._teardown()
            self._state = "failed"
            raise
        self._state = "running"

    def _start(self, wall_ns: int) -> None:
        p = self.params
        directory = self.path.parent
        try:
            directory.mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            raise RecorderError(f"cannot create log directory {directory}: {exc}") from exc
        stem = self.path.name[: -len(".mcap")]
        existing = [self.path] if self.path.exists() else []
        existing += sorted(directory.glob(f"{stem}.[0-9][0-9][0-9]*.mcap"))
        if existing:
            raise RecorderError(f"log {self.path}: {existing[0]} already exists (logs are never overwritten)")
        total = self._layout.total_bytes
        try:
            st = os.statvfs("/dev/shm")
            if st.f_bavail * st.f_frsize < total:
                raise RecorderError(
                    f"/dev/shm has {st.f_bavail * st.f_frsize} bytes free, the recorder ring needs {total}: "
                    "lower recorder.ring_records / event_ring_slots"
                )
        except OSError:
            pass
        self._shm = shared_memory.SharedMemory(create=True, size=total)
        buf = self._shm.buf
        self._buf = buf
        self._layout.write_description(buf)
        # pre-fill the CDR header of every slot (also faults in every page of the ring now): byte k of
        # every header in one strided copy
        end = self._base + self._cap * self._size
        for k in range(len(CDR_LE_HEADER)):
            buf[self._base + k : end : self._size] = CDR_LE_HEADER[k : k + 1] * self._cap
        mb, ms = self._layout.msg_base, self._layout.msg_slot_bytes
        for i in range(self._layout.msg_slots):
            buf[mb + i * ms] = 0
        start_utc = datetime.fromtimestamp(wall_ns / 1e9, tz=timezone.utc).isoformat()
        sepa = {
            "log_schema_version": str(LOG_SCHEMA_VERSION),
            "sepa_version": __version__,
            "run_id": self.run_id,
            "start_wall_time_ns": str(wall_ns),
            "start_wall_time_utc": start_utc,
            "lockstep": "true" if self.lockstep else "false",
            "cycle_schema": CYCLE_SCHEMA_NAME,
            "cycle_record_bytes": str(CYCLE_RECORD_SIZE),
            "recorder_compression": p.compression,
            "recorder_chunk_bytes": str(p.chunk_bytes),
            "config_name": self._config_name if self._config_text is not None else "",
        }
        sepa.update(self._records[META_SEPA])
        metadata = {META_SEPA: sepa, **{k: v for k, v in self._records.items() if k != META_SEPA}}
        config = {
            "shm_path": f"/dev/shm/{self._shm.name.lstrip('/')}",
            "total_bytes": total,
            "first_path": str(self.path),
            "params": p.model_dump(),
            "metadata": metadata,
            "attachment": None
            if self._config_text is None
            else {"name": self._config_name, "media_type": "application/toml", "text": self._config_text},
            "cycle_schema": {"name": CYCLE_SCHEMA_NAME, "text": CYCLE_SCHEMA_TEXT},
            "library": f"sepa-recorder/{__version__}",
            "start_wall_time_ns": wall_ns,
        }
        writer = take_writer()  # prestarted by `sepa run` while it imported, or started now
        self._proc, self._ctl_w, self._res_r = writer.proc, writer.ctl_w, writer.res_r
        ctl_w = writer.ctl_w
        data = (json.dumps(config) + "\n").encode()
        try:
            while data:
                k = os.write(ctl_w, data)
                data = data[k:]
        except BrokenPipeError:
            pass  # the writer died: its error line (or none) is read below
        os.set_blocking(ctl_w, False)
        reply = self._read_reply(p.start_timeout_s)
        if reply is None:
            raise RecorderError(
                f"recorder writer did not start within {p.start_timeout_s} s (exit status {self._proc.poll()})"
            )
        if reply.get("type") != "ready":
            raise RecorderError(f"recorder cannot log to {self.path}: {reply.get('error', reply)}")

    def _read_reply(self, timeout_s: float) -> dict | None:
        deadline = time.monotonic() + timeout_s
        while b"\n" not in self._res_buf:
            left = deadline - time.monotonic()
            if left <= 0:
                return None
            if not select.select([self._res_r], [], [], left)[0]:
                return None
            chunk = os.read(self._res_r, 65536)
            if not chunk:
                return None
            self._res_buf += chunk
        i = self._res_buf.index(b"\n")
        line = bytes(self._res_buf[:i])
        del self._res_buf[: i + 1]
        return json.loads(line)

    # -- per cycle -------------------------------------------------------------------------------

    def put_cycle(self, values) -> bool:
        """Queue one cycle record: CYCLE_N_VALUES numbers in CYCLE_FIELDS order (uint64 fields as
        ints). Returns False when the record was dropped (real-time mode, ring full; counted).

        Raises ValueError for a wrong number or type of values, RecorderError when not running.
        """
        head = self._head
        if head - self._tail_seen >= self._cap:
            buf = self._buf
            if buf is None:
                raise RecorderError(f"put_cycle(): recorder is {self._state}")
            self._tail_seen = ring.U64.unpack_from(buf, ring.OFF_CYC_TAIL)[0]
            if head - self._tail_seen >= self._cap:
                if not self.lockstep or not self._wait_cycle_space():
                    self._dropped += 1
                    ring.U64.pack_into(buf, ring.OFF_CYC_DROPPED, self._dropped)
                    return False
        try:
            CYCLE_STRUCT.pack_into(self._buf, self._base + (head % self._cap) * self._size + 4, *values)
        except (struct.error, TypeError) as exc:
            if self._buf is None:
                raise RecorderError(f"put_cycle(): recorder is {self._state}") from None
            raise ValueError(self._explain_values(values, exc)) from None
        self._head = head + 1
        ring.U64.pack_into(self._buf, ring.OFF_CYC_HEAD, head + 1)
        return True

    @staticmethod
    def _explain_values(values, exc) -> str:
        try:
            n = len(values)
        except TypeError:
            return (
                f"put_cycle(values): values must be a sequence of {CYCLE_N_VALUES} numbers, got {type(values).__name__}"
            )
        if n != CYCLE_N_VALUES:
            return f"put_cycle(values): expected {CYCLE_N_VALUES} values (record_layout.CYCLE_FIELDS), got {n}"
        return f"put_cycle(values): a value has the wrong type for its field ({exc}); uint64 fields take ints"

    def _wait_cycle_space(self) -> bool:
        """Lockstep back-pressure: wait until the writer frees a slot. False if it never will."""
        if not self._writer_running():
            return False
        deadline = time.monotonic() + self.params.backpressure_timeout_s
        head = self._head
        self._wake_writer()
        spins = 0
        while True:
            time.sleep(0.0001)
            self._tail_seen = ring.U64.unpack_from(self._buf, ring.OFF_CYC_TAIL)[0]
            if head - self._tail_seen < self._cap:
                return True
            spins += 1
            if spins % 50 == 0:
                if not self._writer_running():
                    return False
                if time.monotonic() > deadline:
                    return False
                self._wake_writer()

    def _wake_writer(self) -> None:
        try:
            os.write(self._ctl_w, b"w")
        except OSError:
            pass  # pipe full (the writer has wake-ups pending) or writer gone

    def _writer_running(self) -> bool:
        if self._writer_dead or self._proc is None:
            return False
        if self._proc.poll() is not None:
            self._writer_dead = True
            return False
        return ring.read_u64(self._buf, ring.OFF_WRITER_STATE) != ring.WRITER_FINISHED

    # -- events and status -------------------------------------------------------------------------

    def put_event(self, t_s: float, kind: str, **fields) -> bool:
        """Log a rare event (state change, trip and reason, command and sender, warning) as JSON
        ``{"t_s": t_s, "kind": kind, **fields}``. t_s: cycle time, s. Returns False if dropped
        (message ring full in real-time mode; counted and reported in the log)."""
        if not isinstance(kind, str) or not kind:
            raise ValueError(f"put_event(): kind must be a non-empty string, got {kind!r}")
        t_s = self._check_t(t_s, "put_event")
        msg = {"t_s": t_s, "kind": kind}
        msg.update(fields)
        return self._put_message(ring.MSG_KIND_EVENT, t_s, msg)

    def put_status(self, t_s: float, status: Mapping) -> bool:
        """Log a periodic status message ``{"t_s": t_s, **status}`` (about every status_period_s).
        Returns False if dropped (counted)."""
        if not isinstance(status, Mapping):
            raise ValueError(f"put_status(): status must be a mapping, got {type(status).__name__}")
        t_s = self._check_t(t_s, "put_status")
        msg = {"t_s": t_s}
        msg.update(status)
        msg["t_s"] = t_s
        self._last_status_t = t_s
        return self._put_message(ring.MSG_KIND_STATUS, t_s, msg)

    def status_due(self, t_s: float) -> bool:
        """True when status_period_s of cycle time has passed since the last put_status."""
        return t_s - self._last_status_t >= self.params.status_period_s

    @staticmethod
    def _check_t(t_s, where: str) -> float:
        try:
            t = float(t_s)
        except (TypeError, ValueError):
            raise ValueError(f"{where}(): t_s must be a number of seconds, got {t_s!r}") from None
        if not math.isfinite(t):
            raise ValueError(f"{where}(): t_s must be finite, got {t_s!r}")
        return t

    def _put_message(self, kind: int, t_s: float, msg: dict) -> bool:
        payload = _dumps(msg)
        limit = self._layout.msg_max_payload
        if len(payload) > limit:
            payload = self._shorten(msg, payload, limit)
        with self._msg_lock:
            buf = self._buf
            if buf is None:
                raise RecorderError(f"recorder is {self._state}: cannot log {msg.get('kind', 'status')}")
            head = self._msg_head
            slots = self._layout.msg_slots
            if head - self._msg_tail_seen >= slots:
                self._msg_tail_seen = ring.read_u64(buf, ring.OFF_MSG_TAIL)
                if head - self._msg_tail_seen >= slots and not (self.lockstep and self._wait_msg_space()):
                    self._msg_dropped += 1
                    ring.write_u64(buf, ring.OFF_MSG_DROPPED, self._msg_dropped)
                    return False
            off = self._layout.msg_base + (head % slots) * self._layout.msg_slot_bytes
            ring.MSG_HEADER.pack_into(buf, off, len(payload), kind, t_s)
            start = off + ring.MSG_HEADER.size
            buf[start : start + len(payload)] = payload
            self._msg_head = head + 1
            ring.write_u64(buf, ring.OFF_MSG_HEAD, head + 1)
        return True

    @staticmethod
    def _shorten(msg: dict, payload: bytes, limit: int) -> bytes:
        """A message too large for a slot: keep t_s/kind, the start of the JSON text, a flag."""
        keep = max(0, limit - 200)
        while True:
            short = {k: msg[k] for k in ("t_s", "kind") if k in msg}
            short["truncated"] = True
            short["original_bytes"] = len(payload)
            short["excerpt"] = payload[:keep].decode("utf-8", errors="ignore")
            out = _dumps(short)
            if len(out) <= limit or keep == 0:
                return out[:limit]
            keep = max(0, keep - (len(out) - limit) - 16)

    def _wait_msg_space(self) -> bool:
        if not self._writer_running():
            return False
        deadline = time.monotonic() + self.params.backpressure_timeout_s
        self._wake_writer()
        spins = 0
        while True:
            time.sleep(0.0001)
            self._msg_tail_seen = ring.read_u64(self._buf, ring.OFF_MSG_TAIL)
            if self._msg_head - self._msg_tail_seen < self._layout.msg_slots:
                return True
            spins += 1
            if spins % 50 == 0:
                if not self._writer_running() or time.monotonic() > deadline:
                    return False
                self._wake_writer()

    # -- state -----------------------------------------------------------------------------------

    @property
    def disk_full(self) -> bool:
        """True once the writer found the disk full (it then writes nothing more). Cheap."""
        buf = self._buf
        return bool(buf is not None and ring.U64.unpack_from(buf, ring.OFF_DISK_FULL)[0])

    @property
    def logging_stopped(self) -> bool:
        """True when records are no longer being logged: disk full, write error or writer lost.
        Costs a waitpid system call: poll it about once a second, not every cycle."""
        buf = self._buf
        if buf is None:
            return self._state != "new"
        state = ring.read_u64(buf, ring.OFF_WRITER_STATE)
        return state == ring.WRITER_STOPPED or self.disk_full or not self._writer_running()

    @property
    def hold_requested(self) -> bool:
        """True when logging stopped and the policy (on_disk_full = 'hold') asks to hold the arm."""
        return self.params.on_disk_full == "hold" and self.logging_stopped

    @property
    def shm_name(self) -> str | None:
        """Name of the shared-memory ring (None before start): lets a restart remove a crashed run's ring."""
        return None if self._shm is None else self._shm.name

    @property
    def writer_pid(self) -> int | None:
        return None if self._proc is None else self._proc.pid

    def stats(self) -> RecorderStats:
        """Live counts read from shared memory (about a microsecond plus one waitpid)."""
        buf = self._buf
        if buf is None:
            r = self._result
            if r is None:
                return RecorderStats(0, 0, 0, 0, 0, 0, False, False, 0)
            return RecorderStats(
                r.records, r.dropped, 0, r.events, r.status, r.events_dropped, r.disk_full, False, r.bytes
            )
        tail = ring.read_u64(buf, ring.OFF_CYC_TAIL)
        return RecorderStats(
            records=ring.read_u64(buf, ring.OFF_RECORDS),
            dropped=self._dropped + ring.read_u64(buf, ring.OFF_DISCARDED),
            queued=self._head - tail,
            events=ring.read_u64(buf, ring.OFF_EVENTS),
            status=ring.read_u64(buf, ring.OFF_STATUS),
            events_dropped=self._msg_dropped + ring.read_u64(buf, ring.OFF_MSG_DISCARDED),
            disk_full=bool(ring.read_u64(buf, ring.OFF_DISK_FULL)),
            writer_alive=self._writer_running(),
            bytes=ring.read_u64(buf, ring.OFF_BYTES),
        )

    # -- end -------------------------------------------------------------------------------------

    def close(self, timeout_s: float = 30.0) -> RecorderResult:
        """Ask the writer to write everything queued and finish the file; wait up to timeout_s.

        A writer that does not finish in time is killed (the last part is then truncated:
        ``sepa log salvage``). Idempotent: later calls return the same result.
        """
        if self._result is not None:
            return self._result
        if self._state == "new":
            raise RecorderError("close(): recorder was never started")
        errors: list[str] = []
        reply = None
        put = self._head + self._dropped
        if self._buf is not None:
            ring.write_u64(self._buf, ring.OFF_CLOSING, 1)
        if self._ctl_w >= 0:
            os.close(self._ctl_w)
            self._ctl_w = -1
        if self._proc is not None:
            reply = self._read_reply(timeout_s) if self._res_r >= 0 else None
            try:  # a writer that reported exits at once; one that did not is given a moment
                self._proc.wait(timeout=5.0 if reply is not None else 0.2)
            except subprocess.TimeoutExpired:
                pass
            if self._proc.poll() is None:
                self._proc.kill()
                self._proc.wait()
                errors.append(
                    f"recorder writer did not finish within {timeout_s} s and was killed; "
                    f"the last part may be truncated (salvage it)"
                )
        buf = self._buf
        if reply is not None and reply.get("type") == "result":
            records = int(reply["records"])
            result = RecorderResult(
                parts=[Path(p) for p in reply["parts"]],
                records=records,
                dropped=put - records,
                events=int(reply["events"]),
                disk_full=bool(reply["disk_full"]),
                errors=errors + list(reply["errors"]),
                status=int(reply["status"]),
                events_dropped=self._msg_dropped + int(reply["msg_discarded"]),
                ring_full_drops=self._dropped,
                deleted_parts=[Path(p) for p in reply["deleted_parts"]],
                bytes=int(reply["bytes"]),
            )
        else:
            rc = None if self._proc is None else self._proc.returncode
            records = ring.read_u64(buf, ring.OFF_RECORDS) if buf is not None else 0
            parts_n = ring.read_u64(buf, ring.OFF_PARTS) if buf is not None else 0
            parts = [p for p in (part_path(self.path, i) for i in range(max(parts_n, 1))) if p.exists()]
            errors.append(
                f"recorder writer ended (exit status {rc}) without reporting; its last part "
                f"is probably truncated: salvage it (counts are the last ones it published)"
            )
            result = RecorderResult(
                parts=parts,
                records=records,
                dropped=put - records,
                events=ring.read_u64(buf, ring.OFF_EVENTS) if buf is not None else 0,
                disk_full=bool(buf is not None and ring.read_u64(buf, ring.OFF_DISK_FULL)),
                errors=errors,
                status=ring.read_u64(buf, ring.OFF_STATUS) if buf is not None else 0,
                events_dropped=self._msg_dropped,
                ring_full_drops=self._dropped,
                bytes=ring.read_u64(buf, ring.OFF_BYTES) if buf is not None else 0,
            )
        self._result = result
        self._teardown()
        self._state = "closed"
        return result

    def _teardown(self) -> None:
        if self._ctl_w >= 0:
            os.close(self._ctl_w)
            self._ctl_w = -1
        if self._proc is not None and self._proc.poll() is None and self._state in ("starting", "failed"):
            self._proc.kill()
            self._proc.wait()
        if self._res_r >= 0:
            os.close(self._res_r)
            self._res_r = -1
        self._buf = None
        if self._shm is not None:
            try:
                self._shm.close()
            except BufferError:
                pass
            try:
                self._shm.unlink()
            except FileNotFoundError:
                pass
            self._shm = None

    def __enter__(self) -> "Recorder":
        if self._state == "new":
            self.start()
        return self

    def __exit__(self, *exc) -> None:
        if self._state in ("running", "starting"):
            self.close()
