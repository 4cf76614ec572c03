"""Forking a service process from a Python process that has imported and configured it already.

    fork_blocker() -> why this process must not fork, or None
    fork_child(body, fds, stdout_fd=None, new_session=False) -> ForkedChild

`sepa start` forks its daemon, and the daemon its control-socket server, instead of starting a
fresh interpreter that imports the product and loads the configuration again. A forked child is
made to look like an exec'd one: only the file descriptors it is given (moved to 3, 4, ...),
stdin ``/dev/null``, stdout/stderr its parent's or ``stdout_fd``, none of the parent's atexit
handlers, and it ends with ``os._exit`` (the parent's frames below it never unwind, so nothing
the parent owns is closed or flushed a second time in it; threads the child started are not
waited for: the socket server's idle planner threads would never end by themselves).
"""

from __future__ import annotations

import atexit
import fcntl
import gc
import os
import signal
import subprocess
import sys
import threading
import traceback
from collections.abc import Callable, Sequence

#: descriptors are moved out of stdio's way (above this) before they are put in place
_SCRATCH_FD = 10


def fork_blocker() -> str | None:
    """Why this process must not fork, None when it may: a forked child has only the forking
    thread, so a lock another thread held (numpy's BLAS pool, a reader's prefetch, a logging
    handler) would stay locked in it for ever."""
    try:
        threads = len(os.listdir("/proc/self/task"))  # native threads too (BLAS), not only Python's
    except OSError:
        threads = 0
    threads = max(threads, threading.active_count())
    return None if threads == 1 else f"{threads} threads in process {os.getpid()}"


class ForkedChild:
    """A child process forked by :func:`fork_child`: the part of ``subprocess.Popen`` used here."""

    def __init__(self, pid: int):
        self.pid = pid
        self.returncode: int | None = None

    def poll(self) -> int | None:
        """Its exit status if it has exited (negative: the signal that ended it), else None."""
        if self.returncode is None:
            try:
                pid, status = os.waitpid(self.pid, os.WNOHANG)
            except ChildProcessError:  # reaped already (SIGCHLD ignored): as subprocess.Popen, 0
                self.returncode = 0
            else:
                if pid:
                    self.returncode = os.waitstatus_to_exitcode(status)
        return self.returncode

    def wait(self, timeout: float | None = None) -> int:
        """Its exit status; ``subprocess.TimeoutExpired`` if it still runs after ``timeout`` s."""
        if self.returncode is None:
            from sepa.service.instance import wait_for_exit

            if timeout is not None and not wait_for_exit(self.pid, timeout):
                raise subprocess.TimeoutExpired(f"pid {self.pid}", timeout)
            try:
                _, status = os.waitpid(self.pid, 0)
            except ChildProcessError:
                self.returncode = 0
            else:
                self.returncode = os.waitstatus_to_exitcode(status)
        return self.returncode

    def kill(self) -> None:
        if self.returncode is None:
            try:
                os.kill(self.pid, signal.SIGKILL)
            except ProcessLookupError:
                pass


def fork_child(
    body: Callable[[list[int]], int],
    fds: Sequence[int],
    *,
    stdout_fd: int | None = None,
    new_session: bool = False,
) -> ForkedChild:
    """Fork; the child runs ``body(its fds)`` and exits with the status it returns (1 and the
    traceback on stderr if it raises). The parent must hold no other thread (:func:`fork_blocker`).

    In the child: a session of its own if ``new_session`` (setsid: its own process group), ``fds``
    moved to the lowest numbers from 3 (in order; close-on-exec), stdin ``/dev/null``, stdout and
    stderr on ``stdout_fd`` if given (else the parent's), every other descriptor closed except the
    multiprocessing resource tracker's (shared with it, as multiprocessing's own fork children do),
    the objects it inherits frozen (gc.freeze: no finaliser of the parent's garbage closes a
    descriptor number it reuses), and the parent's atexit handlers dropped (its own run at exit)."""
    flush_stdio()  # or the child would write what is buffered here a second time
    gc.freeze()
    try:
        pid = os.fork()
    except BaseException:
        gc.unfreeze()
        raise
    if pid:
        gc.unfreeze()
        return ForkedChild(pid)
    rc = 1
    atexit._clear()  # first: the parent's handlers are the parent's, whatever fails below
    try:
        if new_session:
            os.setsid()
        mine = _arrange_fds(list(fds), stdout_fd)
        if stdout_fd is not None:  # a parent started with fd 1 or 2 closed has no sys.stdout/stderr
            if sys.stdout is None:
                sys.stdout = open(1, "w", closefd=False)  # noqa: SIM115 - lives as long as the process
            if sys.stderr is None:
                sys.stderr = open(2, "w", buffering=1, errors="backslashreplace", closefd=False)  # noqa: SIM115
        rc = body(mine)
    except SystemExit as exc:
        rc = exc.code if isinstance(exc.code, int) else (0 if exc.code is None else 1)
    except BaseException:  # noqa: BLE001 - as an interpreter would: the traceback, status 1
        traceback.print_exc()
        rc = 1
    finally:
        try:
            atexit._run_exitfuncs()
            flush_stdio()
        finally:
            os._exit(rc)


def flush_stdio() -> None:
    """Flush sys.stdout and sys.stderr (either may be None: started with that descriptor closed)."""
    for stream in (sys.stdout, sys.stderr):
        if stream is not None:
            stream.flush()


def _arrange_fds(fds: list[int], stdout_fd: int | None) -> list[int]:
    """In the child: the descriptors in place and everything else closed. Returns their numbers."""
    scratch = [fcntl.fcntl(fd, fcntl.F_DUPFD_CLOEXEC, _SCRATCH_FD) for fd in fds]
    out = None if stdout_fd is None else fcntl.fcntl(stdout_fd, fcntl.F_DUPFD_CLOEXEC, _SCRATCH_FD)
    null = os.open(os.devnull, os.O_RDONLY)
    os.dup2(null, 0)
    if out is not None:
        os.dup2(out, 1)
        os.dup2(out, 2)
    tracker = _resource_tracker_fd()
    targets: list[int] = []
    n = 3
    while len(targets) < len(scratch):
        if n != tracker:
            targets.append(n)
        n += 1
    for src, dst in zip(scratch, targets):
        os.dup2(src, dst, inheritable=False)  # src >= _SCRATCH_FD > dst: never the same
    keep = sorted({0, 1, 2, *targets, *([tracker] if tracker is not None else [])})
    for lo, hi in zip(keep, keep[1:]):
        if hi > lo + 1:
            os.closerange(lo + 1, hi)
    os.closerange(keep[-1] + 1, _max_fd())
    return targets


def _resource_tracker_fd() -> int | None:
    """The descriptor of this process's pipe to multiprocessing's resource tracker, if it started one."""
    tracker = sys.modules.get("multiprocessing.resource_tracker")
    if tracker is None:
        return None
    fd = tracker.getfd()
    return fd if isinstance(fd, int) and fd >= 0 else None


def _max_fd() -> int:
    try:
        return max(os.sysconf("SC_OPEN_MAX"), 256)
    except (OSError, ValueError):
        return 65536
