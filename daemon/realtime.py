"""Real-time plumbing for the control thread: absolute-deadline sleep, SCHED_FIFO, mlockall, pinning.

Everything here degrades to a warning where the machine does not permit it (no CAP_SYS_NICE, no
RLIMIT_MEMLOCK, a container): the loop still runs, and the warning says what it could not do.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import gc
import os
import time
from dataclasses import dataclass, field

CLOCK_MONOTONIC = 1
TIMER_ABSTIME = 1
MCL_CURRENT = 1
MCL_FUTURE = 2


class _Timespec(ctypes.Structure):
    _fields_ = [("tv_sec", ctypes.c_long), ("tv_nsec", ctypes.c_long)]


_libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6", use_errno=True)
_clock_nanosleep = getattr(_libc, "clock_nanosleep", None)
if _clock_nanosleep is not None:
    _clock_nanosleep.argtypes = [ctypes.c_int, ctypes.c_int, ctypes.POINTER(_Timespec), ctypes.c_void_p]
    _clock_nanosleep.restype = ctypes.c_int


def monotonic_ns() -> int:
    """CLOCK_MONOTONIC in ns (the clock the deadlines are on)."""
    return time.monotonic_ns()


class DeadlineSleeper:
    """Sleeps to absolute CLOCK_MONOTONIC deadlines with clock_nanosleep(TIMER_ABSTIME).

    ctypes releases the GIL for the call, so other threads run while the control thread sleeps.
    Falls back to time.sleep(deadline − now) where clock_nanosleep is missing (not Linux).
    """

    def __init__(self) -> None:
        self._ts = _Timespec()
        self._ref = ctypes.byref(self._ts)

    @staticmethod
    def monotonic_ns() -> int:
        """Now on the clock the deadlines are on (CLOCK_MONOTONIC), ns."""
        return time.monotonic_ns()

    def sleep_until_ns(self, deadline_ns: int) -> None:
        if _clock_nanosleep is None:
            delay = (deadline_ns - time.monotonic_ns()) / 1e9
            if delay > 0:
                time.sleep(delay)
            return
        self._ts.tv_sec, self._ts.tv_nsec = divmod(deadline_ns, 1_000_000_000)
        while True:
            rc = _clock_nanosleep(CLOCK_MONOTONIC, TIMER_ABSTIME, self._ref, None)
            if rc != 4:  # EINTR: a signal arrived; the deadline is absolute, so just sleep again
                return


@dataclass
class RealtimeReport:
    """What the real-time setup achieved; ``warnings`` says what it could not do and why."""

    fifo_priority: int | None = None
    memory_locked: bool = False
    cpus: list[int] | None = None
    gc_frozen: bool = False
    warnings: list[str] = field(default_factory=list)


def setup_control_thread(fifo_priority: int | None, lock_memory: bool, cpus: list[int] | None) -> RealtimeReport:
    """Make the *calling thread* real-time where permitted (SCHED_FIFO applies to this thread only).

    fifo_priority: 1..99, or None to stay SCHED_OTHER. lock_memory: mlockall(MCL_CURRENT|MCL_FUTURE)
    (process-wide: page faults stall every thread). cpus: pin this thread to these CPUs.
    """
    rep = RealtimeReport()
    if cpus:
        try:
            os.sched_setaffinity(0, cpus)
            rep.cpus = sorted(os.sched_getaffinity(0))
        except (OSError, ValueError) as exc:
            rep.warnings.append(f"could not pin the control thread to CPUs {cpus}: {exc}")
    if lock_memory:
        if _libc.mlockall(MCL_CURRENT | MCL_FUTURE) == 0:
            rep.memory_locked = True
        else:
            err = ctypes.get_errno()
            rep.warnings.append(
                f"mlockall failed ({os.strerror(err)}): page faults may stall the loop (raise LimitMEMLOCK)"
            )
    if fifo_priority:
        try:
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(fifo_priority))
            rep.fifo_priority = fifo_priority
        except (OSError, AttributeError) as exc:
            rep.warnings.append(
                f"SCHED_FIFO priority {fifo_priority} not permitted ({exc}): running SCHED_OTHER; "
                "expect larger wake-up latency (grant CAP_SYS_NICE or LimitRTPRIO)"
            )
    return rep


def release_control_thread(report: RealtimeReport) -> None:
    """Return the calling thread to SCHED_OTHER and unlock memory (after the loop has ended)."""
    if report.fifo_priority:
        try:
            os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
        except OSError:
            pass
    if report.memory_locked:
        _libc.munlockall()


class GcGuard:
    """Keeps the cyclic garbage collector out of the control cycle.

    On enter: collect once, freeze what survives (gc.freeze moves it out of future scans), and
    disable automatic collection. The loop calls :meth:`maybe_collect` in slack time if it wants.
    """

    def __enter__(self) -> "GcGuard":
        self._was_enabled = gc.isenabled()
        gc.collect()
        gc.freeze()
        gc.disable()
        return self

    def __exit__(self, *exc) -> None:
        gc.unfreeze()
        if self._was_enabled:
            gc.enable()
