"""One line of a child process's standard output, within a time budget (benches and tests share it)."""

from __future__ import annotations

import os
import select
import subprocess
import time


def read_process_line(proc: subprocess.Popen, budget_s: float = 30.0) -> str:
    """The next line of ``proc``'s stdout, read from the descriptor byte by byte (a buffered readline
    could read the next line ahead, hiding it from the next select()).

    Raises TimeoutError naming the process, its exit status, the partial line and (if it has exited)
    its stderr when no whole line arrives within ``budget_s`` seconds or the stream ends first.
    """
    fd, line = proc.stdout.fileno(), b""
    end = time.monotonic() + budget_s
    while time.monotonic() < end:
        if select.select([fd], [], [], 0.1)[0]:
            ch = os.read(fd, 1)
            if not ch:
                break
            line += ch
            if ch == b"\n":
                return line.decode()
        elif proc.poll() is not None:
            break
    err = proc.stderr.read() if proc.poll() is not None and proc.stderr is not None else ""
    raise TimeoutError(f"no line from pid {proc.pid} within {budget_s} s (exit {proc.poll()}): {line!r} {err}")
