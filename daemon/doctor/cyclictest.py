"""rt-tests' ``cyclictest``: find it, run it bounded, parse its histogram (shared with bench/).

``cyclictest -m -p PRIO -i INTERVAL_US -l LOOPS -q -h 10000``: mlockall, one SCHED_FIFO thread
sleeping with clock_nanosleep to absolute times, a 1 µs-bin histogram up to 10 ms. Percentiles
are read from that histogram (nearest rank, whole µs); the maximum from its summary. cyclictest
also holds /dev/cpu_dma_latency at 0 while it runs (``--laptop`` leaves it alone).
"""

from __future__ import annotations

import math
import os
import re
import shutil
import signal
import subprocess
from dataclasses import dataclass

import numpy as np

#: histogram bins (1 µs each) cyclictest is asked for; later samples count as overflows
HISTOGRAM_US = 10000


def find_cyclictest() -> str | None:
    """Path of an installed cyclictest (Debian/Ubuntu: package rt-tests), or None."""
    return shutil.which("cyclictest") or next(
        (p for p in ("/usr/bin/cyclictest", "/usr/sbin/cyclictest") if os.access(p, os.X_OK)), None
    )


@dataclass
class CyclictestResult:
    """One thread's figures. ``samples`` counts every cycle: cyclictest's ``# Total`` (the
    histogram's sum) plus its overflows (wake-ups past the histogram's last bin)."""

    samples: int
    histogram: np.ndarray  # counts per whole µs, 0 … HISTOGRAM_US−1
    overflows: int
    min_us: float
    avg_us: float
    max_us: float

    def percentile_us(self, q: float) -> float:
        """Nearest-rank percentile from the histogram, µs; inf when it falls among the overflows."""
        total = self.samples
        if total <= 0:
            return math.nan
        rank = max(1, math.ceil(q / 100.0 * total))
        cum = np.cumsum(self.histogram)
        idx = int(np.searchsorted(cum, rank))
        return float(idx) if idx < len(cum) else math.inf

    def late(self, period_us: float) -> int:
        """Samples whose wake-up latency exceeded ``period_us`` (overflows included)."""
        first = min(int(math.floor(period_us)) + 1, HISTOGRAM_US)
        return int(self.histogram[first:].sum() + self.overflows)


def parse_cyclictest(text: str) -> CyclictestResult:
    """Parse ``cyclictest -q -h N`` output (one thread): histogram lines plus the '#' summary."""
    hist = np.zeros(HISTOGRAM_US, dtype=np.int64)
    summary: dict[str, int] = {}
    for line in text.splitlines():
        m = re.match(r"^(\d+)\s+(\d+)", line)
        if m:
            b = int(m.group(1))
            if b < HISTOGRAM_US:
                hist[b] = int(m.group(2))
            continue
        m = re.match(r"^# (Total|Min Latencies|Avg Latencies|Max Latencies|Histogram Overflows):\s*(\d+)", line)
        if m:
            summary[m.group(1)] = int(m.group(2))
    if "Total" not in summary:
        raise ValueError("cyclictest output has no '# Total:' line (was it run with -h?)")
    overflows = summary.get("Histogram Overflows", 0)
    return CyclictestResult(
        samples=summary["Total"] + overflows,
        histogram=hist,
        overflows=overflows,
        min_us=float(summary.get("Min Latencies", math.nan)),
        avg_us=float(summary.get("Avg Latencies", math.nan)),
        max_us=float(summary.get("Max Latencies", math.nan)),
    )


def cyclictest_command(
    path: str, loops: int, interval_us: int = 1000, priority: int = 80, extra: list[str] | None = None
) -> list[str]:
    return [
        path,
        "-m",
        "-p",
        str(priority),
        "-i",
        str(interval_us),
        "-l",
        str(loops),
        "-q",
        "-h",
        str(HISTOGRAM_US),
    ] + list(extra or [])


def run_cyclictest(
    path: str, loops: int, extra: list[str] | None = None, interval_us: int = 1000, priority: int = 80
) -> tuple[list[str], CyclictestResult]:
    """Run cyclictest (bounded: killed if it overruns its expected time by 60 s).

    Raises RuntimeError (non-zero exit, with its error output), ValueError (unparsable output),
    OSError. On any exception, including KeyboardInterrupt, cyclictest is stopped first.
    """
    cmd = cyclictest_command(path, loops, interval_us, priority, extra)
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, start_new_session=True)
    try:
        out, err = proc.communicate(timeout=loops * interval_us * 1e-6 * 1.5 + 60)
    except BaseException:
        try:
            os.killpg(proc.pid, signal.SIGTERM)
            proc.wait(timeout=5)
        except (ProcessLookupError, subprocess.TimeoutExpired):
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()
        raise
    if proc.returncode != 0:
        raise RuntimeError(f"{' '.join(cmd)} exited {proc.returncode}: {err.strip()[-300:]}")
    return cmd, parse_cyclictest(out)
