"""systemd's notify protocol (sd_notify(3)): one datagram of ``KEY=VALUE`` lines to ``$NOTIFY_SOCKET``.

``$NOTIFY_SOCKET`` is a filesystem path, or a Linux abstract-namespace name when it starts with
``@`` (the ``@`` stands for the leading NUL byte). ``$WATCHDOG_USEC`` (with ``$WATCHDOG_PID``
naming this process, when set) asks for ``WATCHDOG=1`` more often than that many microseconds.

Sends never block (``MSG_DONTWAIT``) and never raise: a notification that cannot be sent is
counted in :attr:`Notifier.errors` and the daemon carries on. :meth:`Notifier.from_environment`
removes the variables from ``os.environ`` so that child processes (the recorder's writer, the
control-socket server) neither inherit nor answer for them.

Who calls what (sepa.service.supervisor): the control loop's own ``after_cycle`` sends
``READY=1`` once the loop runs, ``WATCHDOG=1`` every watchdog interval / 3 and ``STATUS=`` about
once a second, and ``STOPPING=1`` when a stop begins. Because the pings come from the control
thread itself between cycles, a stuck loop sends none, and systemd's watchdog fires.
"""

from __future__ import annotations

import os
import socket

NOTIFY_ENV = ("NOTIFY_SOCKET", "WATCHDOG_USEC", "WATCHDOG_PID")


def socket_address(value: str) -> str | bytes:
    """The AF_UNIX address for a ``$NOTIFY_SOCKET`` value: ``@name`` → abstract ``b"\\0name"``."""
    if value.startswith("@"):
        return b"\0" + value[1:].encode()
    return value


def watchdog_interval_s(environ=None, pid: int | None = None) -> float | None:
    """The watchdog timeout systemd asks for, s, or None (unset, malformed, or meant for another pid)."""
    env = os.environ if environ is None else environ
    usec = env.get("WATCHDOG_USEC")
    if not usec:
        return None
    wpid = env.get("WATCHDOG_PID")
    if wpid:
        try:
            if int(wpid) != (os.getpid() if pid is None else pid):
                return None
        except ValueError:
            return None
    try:
        value = int(usec)
    except ValueError:
        return None
    return value / 1e6 if value > 0 else None


class Notifier:
    """Sends sd_notify messages to one address (a no-op when ``address`` is None).

    ``watchdog_s``: the watchdog timeout systemd set (None: no watchdog pings are asked for).
    """

    def __init__(self, address: str | None, watchdog_s: float | None = None):
        self.address = address
        self.watchdog_s = watchdog_s
        self.sent = 0
        self.errors = 0
        self.last_error = ""
        self._addr = socket_address(address) if address else None
        self._sock = None
        if self._addr is not None:
            self._sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM | socket.SOCK_CLOEXEC)
            self._sock.setblocking(False)

    @classmethod
    def from_environment(cls, unset: bool = True) -> "Notifier":
        """A notifier for ``$NOTIFY_SOCKET`` / ``$WATCHDOG_USEC``; ``unset`` removes them from os.environ."""
        address = os.environ.get("NOTIFY_SOCKET") or None
        watchdog = watchdog_interval_s()
        if unset:
            for key in NOTIFY_ENV:
                os.environ.pop(key, None)
        return cls(address, watchdog)

    @property
    def enabled(self) -> bool:
        return self._sock is not None

    @property
    def watchdog_ping_s(self) -> float | None:
        """How often to send WATCHDOG=1: a third of the timeout (None: not asked for)."""
        return None if not (self.enabled and self.watchdog_s) else self.watchdog_s / 3.0

    def send(self, text: str) -> bool:
        """Send one notification (lines of KEY=VALUE). True if it was handed to the socket."""
        if self._sock is None:
            return False
        try:
            self._sock.sendto(text.encode("utf-8", "replace"), socket.MSG_DONTWAIT, self._addr)
        except OSError as exc:
            self.errors += 1
            self.last_error = str(exc)
            return False
        self.sent += 1
        return True

    def ready(self, status: str | None = None) -> bool:
        return self.send("READY=1" + (f"\nSTATUS={_one_line(status)}" if status else ""))

    def watchdog(self) -> bool:
        return self.send("WATCHDOG=1")

    def status(self, text: str) -> bool:
        return self.send(f"STATUS={_one_line(text)}")

    def stopping(self, status: str | None = None) -> bool:
        return self.send("STOPPING=1" + (f"\nSTATUS={_one_line(status)}" if status else ""))

    def close(self) -> None:
        if self._sock is not None:
            self._sock.close()
            self._sock = None


def _one_line(text: str) -> str:
    return " ".join(str(text).split())
