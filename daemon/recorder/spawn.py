"""Starting the writer process (``python -m sepa.recorder.writer CTL_FD RESULT_FD``), standard library only.

A fresh interpreter (nothing forked from a process that may hold threads; the caller's
``__main__`` not re-imported) that imports the standard library, ``mcap`` and three small
modules of the recorder, never the rest of the product. Its start (an interpreter, ``mcap``)
is the one part of :meth:`sepa.recorder.Recorder.start` that does not depend on the run, so
:func:`prestart_writer` can begin it before the caller imports and builds its loop; the next
recorder start takes that writer (:func:`take_writer`) instead of starting one and waiting for it.
"""

from __future__ import annotations

import atexit
import os
import subprocess
import sys
import threading
from dataclasses import dataclass
from pathlib import Path

#: how long a spare writer that is given up may take to exit (it exits at once: EOF before its configuration), s
DISCARD_WAIT_S = 5.0


@dataclass
class WriterProcess:
    """A started writer process, waiting for its configuration line on ``ctl_w``."""

    proc: subprocess.Popen
    ctl_w: int  #: write end of its control pipe (configuration, wake-ups; EOF = finish)
    res_r: int  #: read end of its result pipe (ready/error line, result line)
    environ: dict[str, str]  #: ``os.environ`` it was started from


def spawn_writer() -> WriterProcess:
    """Start a writer process now (it blocks until its configuration arrives)."""
    environ = dict(os.environ)
    env = dict(environ)
    pkg_root = str(Path(__file__).resolve().parents[2])
    env["PYTHONPATH"] = pkg_root + (os.pathsep + env["PYTHONPATH"] if env.get("PYTHONPATH") else "")
    ctl_r, ctl_w = os.pipe()
    res_r, res_w = os.pipe()
    try:
        proc = subprocess.Popen(
            [sys.executable, "-m", "sepa.recorder.writer", str(ctl_r), str(res_w)],
            pass_fds=(ctl_r, res_w),
            stdin=subprocess.DEVNULL,
            env=env,
            close_fds=True,
        )
    except BaseException:
        os.close(ctl_w)
        os.close(res_r)
        raise
    finally:
        os.close(ctl_r)
        os.close(res_w)
    return WriterProcess(proc, ctl_w, res_r, environ)


_spare: WriterProcess | None = None
_spare_lock = threading.Lock()


def prestart_writer() -> None:
    """Start a writer process for the next recorder of this process (replacing an unused one)."""
    global _spare
    writer = spawn_writer()
    with _spare_lock:
        old, _spare = _spare, writer
    if old is not None:
        discard(old)


def take_writer() -> WriterProcess:
    """The prestarted writer if it still waits and was started from the same environment (the
    writer reads test hooks from it), else a new one."""
    global _spare
    with _spare_lock:
        writer, _spare = _spare, None
    if writer is not None:
        if writer.proc.poll() is None and writer.environ == dict(os.environ):
            return writer
        discard(writer)
    return spawn_writer()


def discard(writer: WriterProcess) -> None:
    """End a writer that was never given a configuration: EOF on its control pipe, then reap it."""
    os.close(writer.ctl_w)
    try:
        writer.proc.wait(timeout=DISCARD_WAIT_S)
    except subprocess.TimeoutExpired:
        writer.proc.kill()
        writer.proc.wait()
    finally:
        os.close(writer.res_r)  # after its exit: its error line has somewhere to go


@atexit.register
def _discard_spare() -> None:
    global _spare
    with _spare_lock:
        writer, _spare = _spare, None
    if writer is not None:
        discard(writer)
