"""Host end of the AD512 link: a pyserial port, framing, and request/reply with bounded retransmission.

pyserial opens the device (``exclusive=True``: an flock, so a second process cannot talk to the
card at the same time), configures 8N1 raw mode and, where the serial driver supports it,
ASYNC_LOW_LATENCY. The per-cycle I/O then uses the port's file descriptor directly with
``select``/``os.read``/``os.write``: pyserial's ``timeout`` setter re-applies the termios settings
(a ``tcsetattr`` per change), and a cycle needs a different, exact deadline every time.

One transaction (``transact``): drain stale input, send the request frame, wait for the reply
with the same SEQ (or a NAK of that request) until ``request_timeout_s``; a reply lost, late or
corrupted (CRC error with nothing left pending) is retransmitted — the same bytes, the same SEQ,
so the card answers a duplicate from its cache instead of executing it twice — at most
``max_retries`` times and never past the caller's deadline. Failures are DriverError:
``timeout`` (no valid reply), ``link`` (only corrupted replies, or a serial error),
``disconnected`` (the device went away: EOF/EIO/ENXIO on the port).
"""

from __future__ import annotations

import errno
import os
import select
import time
from array import array

import numpy as np

from sepa.drivers.ad512.params import Ad512Params
from sepa.drivers.ad512.protocol import MSG_NAK, REPLY, TYPE_NAMES, Frame, FrameDecoder, encode_frame, reply_plausible
from sepa.drivers.base import DriverDisconnected, DriverError, DriverLinkError, DriverTimeout

#: Round trips kept for the percentiles.
RTT_WINDOW = 1024
_GONE_ERRNOS = {errno.EIO, errno.ENXIO, errno.ENODEV, errno.EBADF, errno.EPIPE, errno.ENOENT}


class Ad512Link:
    """The serial port to one card and its request/reply discipline. Times in seconds."""

    def __init__(self, port: str, params: Ad512Params):
        self.port = port
        self.params = params
        self.request_timeout_s = params.request_timeout_s
        self.max_retries = params.max_retries
        self._serial = None
        self._fd = -1
        self._rlist: list[int] = []
        self._seq = 0
        self._gone = ""
        self.decoder = FrameDecoder(plausible=reply_plausible)
        # counters
        self.requests = 0
        self.retransmits = 0
        self.reply_timeouts = 0
        self.timeouts = 0
        self.link_failures = 0
        self.stale_frames = 0
        self.flushed_bytes = 0
        self.rtt_last_s = 0.0
        self._rtt = array("d", bytes(8 * RTT_WINDOW))
        self._rtt_n = 0

    # --- lifecycle -------------------------------------------------------------------------------
    @property
    def is_open(self) -> bool:
        return self._fd >= 0

    @property
    def gone_reason(self) -> str:
        """Why the port was lost ('' while it was not lost)."""
        return self._gone

    def open(self) -> list[str]:
        """Open the port exclusively. Returns warnings (e.g. no low-latency mode). Raises DriverError."""
        import serial  # pyserial

        ser = serial.Serial()
        ser.port = self.port
        ser.baudrate = self.params.link.baud_rate
        ser.bytesize = serial.EIGHTBITS
        ser.parity = serial.PARITY_NONE
        ser.stopbits = serial.STOPBITS_ONE
        ser.xonxoff = False
        ser.rtscts = False
        ser.timeout = 0
        ser.exclusive = True
        try:
            ser.open()
        except serial.SerialException as exc:
            raise self._open_error(exc) from None
        except (OSError, ValueError) as exc:
            raise DriverLinkError(f"{self.port}: cannot open: {exc}") from None
        warnings = []
        if self.params.low_latency:
            try:
                ser.set_low_latency_mode(True)
            except (ValueError, NotImplementedError, OSError, AttributeError) as exc:
                warnings.append(
                    f"{self.port}: low-latency mode (ASYNC_LOW_LATENCY) not available, "
                    f"the serial driver may batch bytes: {exc}"
                )
        self._serial = ser
        self._fd = ser.fileno()
        self._rlist = [self._fd]
        self._gone = ""
        self.decoder.reset()
        return warnings

    def _open_error(self, exc) -> DriverError:
        code = getattr(exc, "errno", None)
        if code in (errno.ENOENT, errno.ENODEV, errno.ENXIO):
            return DriverDisconnected(f"{self.port}: no such serial device ({exc})")
        if code in (errno.EAGAIN, errno.EBUSY, errno.EWOULDBLOCK):
            return DriverLinkError(f"{self.port}: in use by another process (exclusive lock held): {exc}")
        if code == errno.EACCES:
            return DriverLinkError(f"{self.port}: permission denied (is the user in group 'dialout'?): {exc}")
        return DriverLinkError(f"{self.port}: cannot open: {exc}")

    def close(self) -> None:
        """Close the port. Never raises."""
        ser, self._serial = self._serial, None
        self._fd = -1
        self._rlist = []
        if ser is not None:
            try:
                ser.close()
            except Exception:  # noqa: BLE001 - closing a vanished device may fail; nothing to do
                pass

    def _lost(self, why: str) -> DriverError:
        self._gone = why
        self.close()
        return DriverDisconnected(f"{self.port}: {why}")

    def _check_fd(self) -> int:
        if self._fd < 0:
            if self._gone:
                raise DriverDisconnected(f"{self.port}: {self._gone}")
            raise DriverDisconnected(f"{self.port}: the port is not open (call open() first)")
        return self._fd

    # --- raw I/O -----------------------------------------------------------------------------------
    def _read(self, fd: int) -> bytes:
        try:
            data = os.read(fd, 512)
        except BlockingIOError:
            return b""
        except InterruptedError:
            return b""
        except OSError as exc:
            if exc.errno in _GONE_ERRNOS:
                raise self._lost(f"device disconnected (read: {exc.strerror})") from None
            raise DriverLinkError(f"{self.port}: read failed: {exc}") from None
        if not data:
            raise self._lost("device disconnected (end of file on the port)")
        return data

    def _drain(self, fd: int) -> None:
        """Discard input left over from earlier requests (late replies, garbage)."""
        rlist = self._rlist
        while True:
            try:
                if not select.select(rlist, [], [], 0.0)[0]:
                    break
            except (OSError, ValueError) as exc:
                raise self._lost(f"device disconnected (select: {exc})") from None
            # VMIN = VTIME = 0: an empty read only means end of file when select said readable
            self.flushed_bytes += len(self._read(fd))
        self.flushed_bytes += self.decoder.reset()

    def _send(self, fd: int, frame: bytes, deadline_s: float) -> None:
        view = memoryview(frame)
        while view:
            try:
                n = os.write(fd, view)
                view = view[n:]
                continue
            except (BlockingIOError, InterruptedError):
                pass
            except OSError as exc:
                if exc.errno in _GONE_ERRNOS:
                    raise self._lost(f"device disconnected (write: {exc.strerror})") from None
                raise DriverLinkError(f"{self.port}: write failed: {exc}") from None
            remaining = deadline_s - time.monotonic()
            if remaining <= 0 or not select.select([], [fd], [], remaining)[1]:
                self.timeouts += 1
                raise DriverTimeout(f"{self.port}: the port did not accept the request in time (output buffer full)")

    # --- one request/reply ---------------------------------------------------------------------------
    def transact(
        self, mtype: int, payload: bytes, deadline_s: float, retries: int | None = None
    ) -> tuple[Frame, float]:
        """Send one request and return (its reply frame — possibly a NAK —, reception time in
        time.monotonic() seconds). Retransmits up to ``retries`` (default max_retries) times
        within ``deadline_s`` (time.monotonic()). Raises DriverError."""
        fd = self._check_fd()
        if retries is None:
            retries = self.max_retries
        self._drain(fd)
        self._seq = seq = (self._seq + 1) & 0xFF
        frame = encode_frame(seq, mtype, payload)
        want = mtype | REPLY
        attempt = 0
        self.requests += 1
        t_first = time.monotonic()
        while True:
            t_sent = time.monotonic()
            self._send(fd, frame, deadline_s)
            reply, why = self._await(fd, seq, mtype, want, min(deadline_s, t_sent + self.request_timeout_s))
            if reply is not None:
                t_rx = time.monotonic()
                rtt = t_rx - t_sent
                self.rtt_last_s = rtt
                self._rtt[self._rtt_n % RTT_WINDOW] = rtt
                self._rtt_n += 1
                return reply, t_rx
            if why == "timeout":
                self.reply_timeouts += 1
            if attempt >= retries or time.monotonic() >= deadline_s:
                name = TYPE_NAMES.get(mtype, hex(mtype))
                spent = (time.monotonic() - t_first) * 1e3
                if why == "crc":
                    self.link_failures += 1
                    raise DriverLinkError(
                        f"{self.port}: {name} seq {seq}: only corrupted replies "
                        f"(CRC errors) in {attempt + 1} attempt(s), {spent:.1f} ms"
                    )
                self.timeouts += 1
                raise DriverTimeout(
                    f"{self.port}: {name} seq {seq}: no reply in {attempt + 1} "
                    f"attempt(s), {spent:.1f} ms (request timeout "
                    f"{self.request_timeout_s * 1e3:g} ms)"
                )
            attempt += 1
            self.retransmits += 1

    def _await(self, fd: int, seq: int, mtype: int, want: int, until_s: float) -> tuple[Frame | None, str]:
        dec = self.decoder
        crc0 = dec.crc_errors
        rlist = self._rlist
        while True:
            remaining = until_s - time.monotonic()
            if remaining <= 0.0:
                return None, "timeout"
            try:
                ready = select.select(rlist, [], [], remaining)[0]
            except (OSError, ValueError) as exc:
                raise self._lost(f"device disconnected (select: {exc})") from None
            if not ready:
                return None, "timeout"
            for f in dec.feed(self._read(fd)):
                if f.seq == seq and (f.mtype == want or (f.mtype == MSG_NAK and f.payload[:1] == bytes((mtype,)))):
                    return f, ""
                self.stale_frames += 1
            if dec.crc_errors != crc0 and dec.pending == 0:
                return None, "crc"  # the reply was corrupted: retransmit at once

    # --- statistics --------------------------------------------------------------------------------
    def rtt_percentiles_s(self) -> tuple[float, float, float]:
        """(p50, p99, max) of the last RTT_WINDOW round trips, s (zeros before the first)."""
        n = min(self._rtt_n, RTT_WINDOW)
        if n == 0:
            return 0.0, 0.0, 0.0
        a = np.frombuffer(self._rtt, dtype=float, count=n)
        p50, p99 = np.percentile(a, [50.0, 99.0])
        return float(p50), float(p99), float(a.max())
