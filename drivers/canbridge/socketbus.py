"""``sepa-socket``: a python-can interface that joins processes on one software CAN segment.

python-can's ``virtual`` interface only connects buses inside one process, and a kernel without
SocketCAN has no ``vcan``. This interface does the same across processes over a Unix
``SOCK_SEQPACKET`` socket: a small **hub** listens on the socket path (the channel) and relays
every frame a participant sends to every *other* participant, like a bus segment. Delivery is
in order per sender; the hub keeps a backlog for a participant that reads slowly, and only one
that falls thousands of frames behind loses frames (counted by the hub), as a CAN controller overruns.

Use::

    hub = SocketBusHub("/run/sepa/can0.sock").start()      # in the process that outlives the others
    bus = can.Bus(interface="sepa-socket", channel="/run/sepa/can0.sock")   # python-can's entry point
    bus = SocketBus("/run/sepa/can0.sock")                  # or directly
    bus = SocketBus(path, hub="auto")                       # connect, or host the hub if none answers

The hub lives in whichever process started it (``sepa emulate canbridge`` hosts it), or in its own
process: ``python -m sepa.drivers.canbridge.socketbus HUB_PATH``. When the hub's process ends, every
participant's ``recv``/``send`` raises ``can.CanOperationError``.

Registration: the package's entry point ``[project.entry-points."can.interface"] sepa-socket =
"sepa.drivers.canbridge.socketbus:SocketBus"`` (pyproject.toml), which python-can ≥ 4.3 reads when
``can`` is imported, so ``can.Bus(interface="sepa-socket", ...)`` works in any process of an
installed sepa without importing this module first. On a kernel with SocketCAN use python-can's own
``socketcan`` interface on ``vcan0``/``can0`` instead.

Wire format of one packet (one CAN frame): ``<dIBB`` the sender's time.time() (the received
Message's timestamp, as python-can's ``virtual`` interface gives the send time), can_id with the
SocketCAN flags (EFF 1<<31, RTR 1<<30, ERR 1<<29), flags (FD 1, BRS 2, ESI 4), DLC; then the data.
"""

from __future__ import annotations

import errno
import os
import select
import socket
import struct
import sys
import threading
import time
from collections import deque
from typing import Any, Literal

from can import BusABC, CanInitializationError, CanOperationError, Message

INTERFACE_NAME = "sepa-socket"

_HEADER = struct.Struct("<dIBB")
_MAX_PACKET = _HEADER.size + 64
_EFF, _RTR, _ERR = 0x8000_0000, 0x4000_0000, 0x2000_0000
_FD, _BRS, _ESI = 0x01, 0x02, 0x04


def encode_frame(msg: Message) -> bytes:
    """One packet for ``msg``."""
    if msg.is_error_frame:  # the error class lives in the id bits
        can_id = (msg.arbitration_id & 0x1FFF_FFFF) | _ERR
    else:
        can_id = msg.arbitration_id & (0x1FFF_FFFF if msg.is_extended_id else 0x7FF)
        if msg.is_extended_id:
            can_id |= _EFF
        if msg.is_remote_frame:
            can_id |= _RTR
    flags = (_FD if msg.is_fd else 0) | (_BRS if msg.bitrate_switch else 0) | (_ESI if msg.error_state_indicator else 0)
    return _HEADER.pack(time.time(), can_id, flags, msg.dlc) + bytes(msg.data)


def decode_frame(packet: bytes, channel: Any = None) -> Message:
    """The Message in one packet (timestamp: when the sender sent it, time.time() of its host)."""
    if len(packet) < _HEADER.size:
        raise CanOperationError(f"sepa-socket: short packet of {len(packet)} bytes")
    timestamp, can_id, flags, dlc = _HEADER.unpack_from(packet)
    is_error = bool(can_id & _ERR)
    is_ext = bool(can_id & _EFF)
    arbitration_id = can_id & (0x1FFF_FFFF if (is_ext or is_error) else 0x7FF)
    return Message(
        timestamp=timestamp,
        arbitration_id=arbitration_id,
        is_extended_id=is_ext,
        is_remote_frame=bool(can_id & _RTR),
        is_error_frame=is_error,
        channel=channel,
        dlc=dlc,
        data=packet[_HEADER.size :],
        is_fd=bool(flags & _FD),
        is_rx=True,
        bitrate_switch=bool(flags & _BRS),
        error_state_indicator=bool(flags & _ESI),
    )


class SegmentClosed(CanOperationError):
    """The hub is gone (its process ended or it stopped): the segment no longer exists."""


class SocketBusHub:
    """Relays every packet from one participant to all others (a software bus segment).

    ``start()`` runs it on a daemon thread of this process; ``serve_forever()`` in the calling
    thread. The kernel queues only a few datagrams per socket (``net.unix.max_dgram_qlen``,
    often 10), so the hub keeps a backlog per participant, sent as its socket drains; a
    participant more than ``backlog_limit`` frames behind loses frames (``dropped``), as a CAN
    controller whose receive FIFO overruns.
    """

    def __init__(self, path: str, replace_stale: bool = True, backlog_limit: int = 8192):
        self.path = str(path)
        self.backlog_limit = int(backlog_limit)
        self.dropped = 0
        self.relayed = 0
        self._clients: dict[int, socket.socket] = {}
        self._backlog: dict[int, deque[bytes]] = {}
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._listener = socket.socket(socket.AF_UNIX, socket.SOCK_SEQPACKET)
        try:
            self._bind(replace_stale)
        except BaseException:
            self._listener.close()
            raise
        self._listener.listen(16)
        self._listener.setblocking(False)
        self._wake_r, self._wake_w = os.pipe()
        self._poller = select.poll()

    def _bind(self, replace_stale: bool) -> None:
        try:
            self._listener.bind(self.path)
            return
        except OSError as exc:
            if exc.errno != errno.EADDRINUSE or not replace_stale:
                raise CanInitializationError(f"sepa-socket hub: cannot bind {self.path}: {exc.strerror}") from None
        # the path exists: a live hub answers, a stale socket file refuses
        probe = socket.socket(socket.AF_UNIX, socket.SOCK_SEQPACKET)
        try:
            probe.connect(self.path)
        except (ConnectionRefusedError, FileNotFoundError):
            os.unlink(self.path)
            self._listener.bind(self.path)
            return
        finally:
            probe.close()
        raise CanInitializationError(f"sepa-socket hub: another hub already serves {self.path}")

    def start(self) -> "SocketBusHub":
        self._thread = threading.Thread(target=self.serve_forever, name=f"sepa-socket hub {self.path}", daemon=True)
        self._thread.start()
        return self

    def serve_forever(self) -> None:
        poller = self._poller
        listen_fd = self._listener.fileno()
        poller.register(listen_fd, select.POLLIN)
        poller.register(self._wake_r, select.POLLIN)
        try:
            while not self._stop.is_set():
                for fd, ev in poller.poll(1000):
                    if fd == self._wake_r:
                        continue
                    if fd == listen_fd:
                        self._accept()
                        continue
                    if fd not in self._clients:
                        continue
                    if ev & select.POLLOUT:
                        self._flush(fd)
                    if ev & select.POLLIN:
                        self._relay_from(fd)
                    elif ev & (select.POLLHUP | select.POLLERR | select.POLLNVAL):
                        self._drop(fd)
        finally:
            for sock in list(self._clients.values()):
                sock.close()
            self._clients.clear()
            self._backlog.clear()

    def _accept(self) -> None:
        while True:
            try:
                conn, _ = self._listener.accept()
            except (BlockingIOError, InterruptedError):
                return
            except OSError:
                return
            conn.setblocking(False)
            fd = conn.fileno()
            self._clients[fd] = conn
            self._backlog[fd] = deque()
            self._poller.register(fd, select.POLLIN)

    def _drop(self, fd: int) -> None:
        try:
            self._poller.unregister(fd)
        except (KeyError, ValueError):
            pass
        sock = self._clients.pop(fd, None)
        self._backlog.pop(fd, None)
        if sock is not None:
            sock.close()

    def _relay_from(self, fd: int) -> None:
        sock = self._clients[fd]
        for _ in range(64):  # drain a burst, then let others speak
            try:
                packet = sock.recv(_MAX_PACKET)
            except (BlockingIOError, InterruptedError):
                return
            except OSError:
                self._drop(fd)
                return
            if not packet:
                self._drop(fd)
                return
            for ofd in list(self._clients):
                if ofd != fd:
                    self._deliver(ofd, packet)

    def _deliver(self, fd: int, packet: bytes) -> None:
        backlog = self._backlog[fd]
        if not backlog:
            try:
                self._clients[fd].send(packet)
                self.relayed += 1
                return
            except (BlockingIOError, InterruptedError):
                self._poller.modify(fd, select.POLLIN | select.POLLOUT)
            except OSError:
                self._drop(fd)
                return
        if len(backlog) >= self.backlog_limit:
            self.dropped += 1
            return
        backlog.append(packet)

    def _flush(self, fd: int) -> None:
        backlog = self._backlog[fd]
        sock = self._clients[fd]
        while backlog:
            try:
                sock.send(backlog[0])
            except (BlockingIOError, InterruptedError):
                return
            except OSError:
                self._drop(fd)
                return
            backlog.popleft()
            self.relayed += 1
        self._poller.modify(fd, select.POLLIN)

    def stop(self) -> None:
        """Stop relaying, disconnect every participant and remove the socket file (idempotent)."""
        if self._stop.is_set():
            return
        self._stop.set()
        try:
            os.write(self._wake_w, b"x")
        except OSError:
            pass
        if self._thread is not None and self._thread is not threading.current_thread():
            self._thread.join(timeout=2.0)
        self._listener.close()
        for fd in (self._wake_r, self._wake_w):
            try:
                os.close(fd)
            except OSError:
                pass
        try:
            os.unlink(self.path)
        except OSError:
            pass


class SocketBus(BusABC):
    """A participant on a ``sepa-socket`` segment (``channel`` = the hub's socket path).

    hub: ``connect`` (a hub must be listening, retried up to ``connect_timeout_s``), ``create``
    (host a new hub in this process), ``auto`` (connect, else host it).
    """

    def __init__(
        self,
        channel: str,
        can_filters=None,
        receive_own_messages: bool = False,
        hub: Literal["connect", "create", "auto"] = "connect",
        connect_timeout_s: float = 2.0,
        **kwargs: Any,
    ) -> None:
        if not channel:
            raise CanInitializationError("sepa-socket: channel must be the hub's socket path")
        self.channel_id = str(channel)
        self.channel_info = f"sepa-socket {self.channel_id}"
        self.receive_own_messages = bool(receive_own_messages)
        self._own: deque[Message] = deque()
        self.hub: SocketBusHub | None = None
        if hub not in ("connect", "create", "auto"):
            raise CanInitializationError(f"sepa-socket: hub={hub!r} is not one of connect, create, auto")
        if hub == "create":
            self.hub = SocketBusHub(self.channel_id).start()
        self._sock = self._connect(
            connect_timeout_s if hub == "connect" else (0.0 if hub == "auto" else connect_timeout_s),
            allow_create=hub == "auto",
        )
        self._sock.setblocking(False)
        self._poll = select.poll()
        self._poll.register(self._sock.fileno(), select.POLLIN)
        super().__init__(channel=channel, can_filters=can_filters, **kwargs)

    def _connect(self, timeout_s: float, allow_create: bool) -> socket.socket:
        deadline = time.monotonic() + timeout_s
        while True:
            sock = socket.socket(socket.AF_UNIX, socket.SOCK_SEQPACKET)
            try:
                sock.connect(self.channel_id)
                return sock
            except (FileNotFoundError, ConnectionRefusedError) as exc:
                sock.close()
                if allow_create:
                    allow_create = False
                    try:
                        self.hub = SocketBusHub(self.channel_id).start()
                    except CanInitializationError:
                        pass  # someone else just became the hub: connect to theirs
                    deadline = time.monotonic() + 2.0
                    continue
                if time.monotonic() >= deadline:
                    raise CanInitializationError(
                        f"sepa-socket: no hub at {self.channel_id} ({exc.strerror}): start one "
                        f"(sepa emulate canbridge --socket {self.channel_id}, or hub='create')"
                    ) from None
                time.sleep(0.01)
            except OSError as exc:
                sock.close()
                raise CanInitializationError(
                    f"sepa-socket: cannot connect to {self.channel_id}: {exc.strerror}"
                ) from None

    def send(self, msg: Message, timeout: float | None = None) -> None:
        if self._is_shutdown:
            raise CanOperationError("sepa-socket: the bus is shut down")
        packet = encode_frame(msg)
        deadline = None if timeout is None else time.monotonic() + timeout
        while True:
            try:
                self._sock.send(packet)
                break
            except (BlockingIOError, InterruptedError):
                if deadline is not None and time.monotonic() >= deadline:
                    raise CanOperationError("sepa-socket: transmit buffer full (the hub does not keep up)") from None
                select.select([], [self._sock], [], 0.001)
            except OSError as exc:
                raise SegmentClosed(f"sepa-socket: the hub at {self.channel_id} is gone ({exc.strerror})") from None
        if self.receive_own_messages:
            own = decode_frame(packet, self.channel_id)
            own.is_rx = False
            self._own.append(own)

    def _recv_internal(self, timeout: float | None) -> tuple[Message | None, bool]:
        if self._is_shutdown:
            raise CanOperationError("sepa-socket: the bus is shut down")
        if self._own:
            return self._own.popleft(), False
        try:
            packet = self._sock.recv(_MAX_PACKET)
        except (BlockingIOError, InterruptedError):
            if timeout is not None and timeout <= 0.0:
                return None, False
            ms = -1 if timeout is None else max(1, int(timeout * 1000.0 + 0.999))
            if not self._poll.poll(ms):
                return None, False
            try:
                packet = self._sock.recv(_MAX_PACKET)
            except (BlockingIOError, InterruptedError):
                return None, False
            except OSError as exc:
                raise SegmentClosed(f"sepa-socket: the hub at {self.channel_id} is gone ({exc.strerror})") from None
        except OSError as exc:
            raise SegmentClosed(f"sepa-socket: the hub at {self.channel_id} is gone ({exc.strerror})") from None
        if not packet:
            raise SegmentClosed(f"sepa-socket: the hub at {self.channel_id} closed the segment")
        return decode_frame(packet, self.channel_id), False

    def fileno(self) -> int:
        return self._sock.fileno()

    def shutdown(self) -> None:
        if self._is_shutdown:
            return
        super().shutdown()
        try:
            self._sock.close()
        finally:
            if self.hub is not None:
                self.hub.stop()
                self.hub = None

    @staticmethod
    def _detect_available_configs() -> list:
        return []


def main(argv: list[str] | None = None) -> int:
    """``python -m sepa.drivers.canbridge.socketbus PATH``: run a hub until interrupted."""
    args = sys.argv[1:] if argv is None else argv
    if len(args) != 1:
        print("usage: python -m sepa.drivers.canbridge.socketbus HUB_SOCKET_PATH", file=sys.stderr)
        return 2
    hub = SocketBusHub(args[0])
    print(f"sepa-socket hub on {args[0]}", flush=True)
    try:
        hub.serve_forever()
    except KeyboardInterrupt:
        pass
    finally:
        hub.stop()
    return 0


if __name__ == "__main__":
    sys.exit(main())
