"""A progress bar on stderr for the analysis commands: shown only on a terminal, and only for work
that lasts longer than a moment (:data:`SHOW_AFTER_S`).

    with Progress("metrics", total=5) as bar:
        ...; bar.advance()

Reading a log is one library call (``read_log``) with no callback; :func:`watch_reading` follows
it from outside, in a thread, by the file position the kernel reports for the log's open file
(``/proc/self/fdinfo``), so the bar shows bytes read of the total. Where /proc is not available
it shows the elapsed time only.
"""

from __future__ import annotations

import os
import sys
import threading
import time
from contextlib import contextmanager
from pathlib import Path
from typing import Iterator, Sequence, TextIO

#: a bar appears once the work has taken this long, s
SHOW_AFTER_S = 0.5
_WIDTH = 28


def enabled(stream: TextIO | None = None) -> bool:
    """True when progress should be drawn: the stream (default stderr) is a terminal."""
    stream = stream or sys.stderr
    try:
        return stream.isatty()
    except (AttributeError, ValueError):
        return False


class Progress:
    """One labelled bar (``total`` units, or an elapsed-time spinner when total is None).

    ``active=None`` decides by :func:`enabled`; False makes every method a no-op. Thread-safe
    enough for one updating thread plus the drawing caller.
    """

    def __init__(
        self,
        label: str,
        total: float | None = None,
        active: bool | None = None,
        stream: TextIO | None = None,
        unit: str = "",
    ):
        self.label = label
        self.total = total
        self.done = 0.0
        self.unit = unit
        self.stream = stream or sys.stderr
        self.active = enabled(self.stream) if active is None else bool(active)
        self._t0 = time.monotonic()
        self._shown = False
        self._last_draw = 0.0

    def __enter__(self) -> "Progress":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def set(self, done: float, total: float | None = None) -> None:
        if total is not None:
            self.total = total
        self.done = done
        self.draw()

    def advance(self, n: float = 1.0) -> None:
        self.set(self.done + n)

    def draw(self, force: bool = False) -> None:
        if not self.active:
            return
        now = time.monotonic()
        elapsed = now - self._t0
        if elapsed < SHOW_AFTER_S and not self._shown:
            return
        if not force and now - self._last_draw < 0.1:
            return
        self._last_draw = now
        self._shown = True
        if self.total:
            frac = min(1.0, max(0.0, self.done / self.total))
            bar = "#" * int(frac * _WIDTH)
            text = f"\r{self.label:<12} [{bar:<{_WIDTH}}] {100 * frac:5.1f} %  {elapsed:5.1f} s"
        else:
            spin = "|/-\\"[int(elapsed * 8) % 4]
            text = f"\r{self.label:<12} {spin} {elapsed:5.1f} s"
        try:
            self.stream.write(text)
            self.stream.flush()
        except (OSError, ValueError):
            self.active = False

    def close(self) -> None:
        if self.active and self._shown:
            self.set(self.total or self.done)
            self.draw(force=True)
            try:
                self.stream.write("\n")
                self.stream.flush()
            except (OSError, ValueError):
                pass
        self.active = False


def _read_position(paths: set[str]) -> int | None:
    """Sum of the file positions of this process's open descriptors on ``paths`` (None: no /proc)."""
    try:
        fds = os.listdir("/proc/self/fd")
    except OSError:
        return None
    pos = 0
    for fd in fds:
        try:
            target = os.readlink(f"/proc/self/fd/{fd}")
            if target not in paths:
                continue
            with open(f"/proc/self/fdinfo/{fd}") as f:
                for line in f:
                    if line.startswith("pos:"):
                        pos += int(line.split()[1])
                        break
        except (OSError, ValueError):
            continue
    return pos


@contextmanager
def watch_reading(paths: Sequence[Path], active: bool | None = None) -> Iterator[Progress]:
    """A bar for reading ``paths`` (in order, as read_log does), drawn from a thread while the body runs."""
    resolved = [str(Path(p).resolve()) for p in paths]
    sizes = []
    for p in resolved:
        try:
            sizes.append(os.path.getsize(p))
        except OSError:
            sizes.append(0)
    total = sum(sizes) or None
    bar = Progress("reading", total=total, active=active)
    if not bar.active:
        yield bar
        return
    stop = threading.Event()

    def poll() -> None:
        opened = [False] * len(resolved)
        while not stop.wait(0.1):
            done = 0
            for i, path in enumerate(resolved):
                pos = _read_position({path})
                if pos:
                    opened[i] = True
                    done += pos
                elif opened[i]:  # opened before and closed now: read completely
                    done += sizes[i]
            bar.set(done)

    thread = threading.Thread(target=poll, daemon=True)
    thread.start()
    try:
        yield bar
    finally:
        stop.set()
        thread.join(timeout=1.0)
        bar.close()
