"""The link between the control loop and the control-socket server process.

* A **status block** in shared memory, written by the loop after every cycle and read by the
  server whenever it answers: a seqlocked snapshot of the last cycle (count, time, state, measured
  and reference angles, torques, drive enable, guard mask, counters, a monotonic heartbeat) and a
  ring of the last ``ring_cycles`` cycles' timings (period, latency, compute, missed deadlines),
  from which the server computes the status percentiles. Writing costs the loop two small
  ``struct.pack_into`` calls a cycle; the loop never reads it.
* Two **pipes** of frames (4-byte little-endian length + a pickle): server → loop carries
  commands that are already parsed, authorised, planned and validated (trajectory and controller
  objects ready to use); loop → server carries replies and "info" updates (state, controller,
  trajectory, trips) when they change. Both ends are non-blocking. The loop takes at most one frame
  per cycle and reads at most ``read_budget`` bytes per cycle.

Only the daemon and its own child exchange pickles here; nothing from the socket is unpickled.
"""

from __future__ import annotations

import mmap
import os
import pickle
import select
import struct
import time
from dataclasses import dataclass
from multiprocessing import shared_memory

import numpy as np

from sepa.record_layout import CYCLE_OFFSETS

MAGIC = b"SEPASVC1"
VERSION = 1
_HEADER = struct.Struct("<8sII")  # magic, version, ring slots
_U64 = struct.Struct("<Q")
OFF_SEQ = 16
OFF_SNAP = 24
#: cycles, t_s, ref_t_s, state code, q(2), qd(2), q_ref(2), tau(2), drive_enable, guard_mask,
#: late_cycles, missed_deadlines, max_latency_s, heartbeat monotonic ns
_SNAP = struct.Struct("<QddQddddddddQQQQdQ")
RING_BASE = 256
_SLOT = struct.Struct("<dddd")  # period_s, latency_s, compute_s, missed_deadlines
FRAME = struct.Struct("<I")
MAX_FRAME_BYTES = 16 << 20

_I = {
    name: CYCLE_OFFSETS[name][0]
    for name in (
        "cycle",
        "t_s",
        "ref_t_s",
        "state",
        "q_rad",
        "qd_rad_s",
        "q_ref_rad",
        "tau_ctrl_nm",
        "drive_enable",
        "guard_mask",
        "period_s",
        "latency_s",
        "compute_s",
        "missed_deadlines",
    )
}


def block_bytes(ring_cycles: int) -> int:
    return RING_BASE + ring_cycles * _SLOT.size


@dataclass(frozen=True)
class Snapshot:
    """The last cycle as the loop published it (units in the names)."""

    cycles: int
    t_s: float
    ref_t_s: float
    state_code: int
    q_rad: tuple[float, float]
    qd_rad_s: tuple[float, float]
    q_ref_rad: tuple[float, float]
    tau_nm: tuple[float, float]
    drive_enable: bool
    guard_mask: int
    late_cycles: int
    missed_deadlines: int
    max_latency_s: float
    heartbeat_ns: int


class StatusBlock:
    """The loop's side of the shared status block (creates and owns the shared memory)."""

    def __init__(self, ring_cycles: int):
        self.ring_cycles = int(ring_cycles)
        self._shm = shared_memory.SharedMemory(create=True, size=block_bytes(self.ring_cycles))
        self._buf = self._shm.buf
        self._buf[:RING_BASE] = bytes(RING_BASE)
        _HEADER.pack_into(self._buf, 0, MAGIC, VERSION, self.ring_cycles)
        self._seq = 0
        self.name = self._shm.name

    @property
    def path(self) -> str:
        return f"/dev/shm/{self.name.lstrip('/')}"

    def publish(self, v, counters) -> None:
        """Publish the cycle whose record values are ``v`` (ControlLoop.last_record). Per cycle."""
        buf = self._buf
        seq = self._seq + 1
        i = _I
        _U64.pack_into(buf, OFF_SEQ, seq)
        q, qd, qr, tau = i["q_rad"], i["qd_rad_s"], i["q_ref_rad"], i["tau_ctrl_nm"]
        _SNAP.pack_into(
            buf,
            OFF_SNAP,
            counters.cycles,
            v[i["t_s"]],
            v[i["ref_t_s"]],
            v[i["state"]],
            v[q],
            v[q + 1],
            v[qd],
            v[qd + 1],
            v[qr],
            v[qr + 1],
            v[tau],
            v[tau + 1],
            v[i["drive_enable"]],
            v[i["guard_mask"]],
            counters.late_cycles,
            counters.missed_deadlines,
            counters.max_latency_s,
            time.monotonic_ns(),
        )
        _U64.pack_into(buf, OFF_SEQ, seq + 1)
        self._seq = seq + 1
        _SLOT.pack_into(
            buf,
            RING_BASE + (v[i["cycle"]] % self.ring_cycles) * _SLOT.size,
            v[i["period_s"]],
            v[i["latency_s"]],
            v[i["compute_s"]],
            float(v[i["missed_deadlines"]]),
        )

    def close(self) -> None:
        self._buf = None
        try:
            self._shm.close()
        except BufferError:
            pass
        try:
            self._shm.unlink()
        except FileNotFoundError:
            pass


class StatusReader:
    """The server's side of the status block: maps ``/dev/shm/NAME`` read-only (no resource tracker)."""

    def __init__(self, path: str):
        fd = os.open(path, os.O_RDONLY)
        try:
            size = os.fstat(fd).st_size
            self._mm = mmap.mmap(fd, size, prot=mmap.PROT_READ)
        finally:
            os.close(fd)
        magic, version, ring = _HEADER.unpack_from(self._mm, 0)
        if magic != MAGIC or version != VERSION or size < block_bytes(ring):
            raise RuntimeError(f"{path} is not a sepa status block of version {VERSION}")
        self.ring_cycles = ring
        self._ring = np.ndarray((ring, 4), dtype="<f8", buffer=self._mm, offset=RING_BASE)

    def snapshot(self, retries: int = 1000) -> Snapshot:
        """A consistent snapshot (seqlock: retried while the loop is writing)."""
        mm = self._mm
        for _ in range(retries):
            s1 = _U64.unpack_from(mm, OFF_SEQ)[0]
            if s1 & 1:
                continue
            vals = _SNAP.unpack_from(mm, OFF_SNAP)
            if _U64.unpack_from(mm, OFF_SEQ)[0] == s1:
                break
        else:  # the writer is stuck half-way (or dead): report what is there
            vals = _SNAP.unpack_from(mm, OFF_SNAP)
        (cycles, t, rt, state, q1, q2, w1, w2, r1, r2, t1, t2, en, mask, late, missed, maxlat, hb) = vals
        return Snapshot(
            cycles, t, rt, state, (q1, q2), (w1, w2), (r1, r2), (t1, t2), bool(en), mask, late, missed, maxlat, hb
        )

    def timings(self, cycles: int) -> np.ndarray:
        """The last min(cycles, ring) cycles' (period_s, latency_s, compute_s, missed) rows, unordered."""
        n = min(int(cycles), self.ring_cycles)
        return np.array(self._ring[:n], copy=True)

    def close(self) -> None:
        self._ring = None
        self._mm.close()


def import_frame_classes() -> None:
    """Import every module whose classes a command frame can carry: the planner's ``Plan`` and
    ``Handover``, the trajectories, and every control law (a ``switch`` carries a built
    controller). The daemon calls this before its loop runs, so that unpickling a frame in the
    control thread never imports a module — an import there costs the loop milliseconds (tens of
    them without a bytecode cache) while the arm may be moving. tests/test_service_frames.py checks
    that no frame the server builds imports anything after this."""
    import sepa.service.planner  # noqa: F401 - Plan, Handover
    import sepa.trajectories  # noqa: F401
    from sepa.controllers import CONTROLLER_CLASSES

    for name in CONTROLLER_CLASSES:
        CONTROLLER_CLASSES[name]  # imports the law's module


def encode_frame(obj) -> bytes:
    payload = pickle.dumps(obj, protocol=pickle.HIGHEST_PROTOCOL)
    if len(payload) > MAX_FRAME_BYTES:
        raise ValueError(f"frame of {len(payload)} bytes exceeds {MAX_FRAME_BYTES}")
    return FRAME.pack(len(payload)) + payload


class FrameReader:
    """Accumulates bytes from a non-blocking fd and yields complete frames."""

    def __init__(self, fd: int):
        self.fd = fd
        self.buf = bytearray()
        self.eof = False
        self.error = ""

    def fill(self, max_bytes: int = 1 << 20) -> None:
        try:
            data = os.read(self.fd, max_bytes)
        except BlockingIOError:
            return
        except OSError as exc:
            self.eof, self.error = True, str(exc)
            return
        if not data:
            self.eof = True
            return
        self.buf += data

    def next(self):
        """The next complete frame's object, or None."""
        buf = self.buf
        if len(buf) < 4:
            return None
        n = FRAME.unpack_from(buf)[0]
        if n > MAX_FRAME_BYTES:
            self.eof, self.error = True, f"frame length {n} exceeds {MAX_FRAME_BYTES}: link corrupted"
            buf.clear()
            return None
        if len(buf) < 4 + n:
            return None
        with memoryview(buf) as view:  # no copy of a big frame (a table's plan is megabytes) before it loads
            obj = pickle.loads(view[4 : 4 + n])
        del buf[: 4 + n]
        return obj


class FrameWriter:
    """Non-blocking frame output with a buffer for what the pipe does not take at once."""

    def __init__(self, fd: int):
        self.fd = fd
        self.out = bytearray()
        self.broken = False

    def send(self, obj) -> bool:
        if self.broken:
            return False
        self.out += encode_frame(obj)
        self.flush()
        return not self.broken

    def flush(self) -> None:
        while self.out and not self.broken:
            try:
                k = os.write(self.fd, self.out)
            except BlockingIOError:
                return
            except OSError:
                self.broken = True
                self.out.clear()
                return
            del self.out[:k]


class LoopLink:
    """The loop's end of the link: publish, take at most one command a cycle, send replies.

    ``read_budget``: most bytes read from the command pipe in one cycle.
    """

    def __init__(self, block: StatusBlock, cmd_fd: int, reply_fd: int, read_budget: int = 65536):
        os.set_blocking(cmd_fd, False)
        os.set_blocking(reply_fd, False)
        self.block = block
        self._reader = FrameReader(cmd_fd)
        self._writer = FrameWriter(reply_fd)
        self._poll = select.poll()
        self._poll.register(cmd_fd, select.POLLIN)
        self._budget = read_budget
        self.cmd_fd, self.reply_fd = cmd_fd, reply_fd

    @property
    def lost(self) -> bool:
        """The server closed its end (exited) or the link is corrupted."""
        return self._reader.eof or self._writer.broken

    def take(self):
        """At most one command frame, or None. One poll(0) when nothing is buffered. A frame that
        cannot be decoded marks the link lost (the server is broken) instead of raising."""
        r = self._reader
        try:
            obj = r.next()
            if obj is not None or r.eof:
                return obj
            if not self._poll.poll(0):
                return None
            r.fill(self._budget)
            return r.next()
        except Exception as exc:  # noqa: BLE001 - never into the control loop
            r.eof, r.error = True, f"undecodable frame: {type(exc).__name__}: {exc}"
            return None

    def send(self, obj) -> bool:
        return self._writer.send(obj)

    def flush(self) -> None:
        if self._writer.out:
            self._writer.flush()

    def wait_for(self, kind: str, timeout_s: float):
        """Block (before the loop runs) until a frame with ``op == kind`` arrives; None on timeout/EOF."""
        deadline = time.monotonic() + timeout_s
        r = self._reader
        while True:
            obj = r.next()
            if obj is not None:
                if obj.get("op") == kind:
                    return obj
                continue
            if r.eof:
                return None
            left = deadline - time.monotonic()
            if left <= 0:
                return None
            if select.select([r.fd], [], [], left)[0]:
                r.fill()

    def close(self) -> None:
        """Close both pipe ends (idempotent): the server sees end of file and exits."""
        for fd in (self.cmd_fd, self.reply_fd):
            if fd >= 0:
                try:
                    os.close(fd)
                except OSError:
                    pass
        self.cmd_fd = self.reply_fd = -1
        self._reader.eof = True
        self._writer.broken = True
