"""Shared pieces of the benchmark sections: the run context, bounded runs of the loop, tables.

Every loop run here goes through :class:`sepa.run.Runtime` (the same object `sepa run` uses)
and every timing figure is read back from the recorded log, so the bench measures what the
daemon records. A run always ends in ``Runtime.finish()`` (outputs safe, driver closed,
SCHED_FIFO and mlockall released, recorder writer process joined), also on an exception or
Ctrl-C, and a real-time run is bounded by its task duration.

Units: times are printed in µs unless a column says otherwise; angles in rad.
"""

from __future__ import annotations

import json
import math
import os
import platform
import shlex
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterable, Sequence

import numpy as np

from sepa.config import load_config
from sepa.loop import RunTask
from sepa.recorder import read_log
from sepa.run import Runtime

#: the checkout's root (bench/ lives in it); configuration paths are relative to it
REPO = Path(__file__).resolve().parent.parent
CONFIG_DIR = REPO / "config"
DEFAULT_CONFIG = CONFIG_DIR / "default.toml"


@dataclass
class BenchContext:
    """What every section gets: the mode, a scratch directory for logs, and the results so far."""

    quick: bool
    workdir: Path
    results: dict[str, Any] = field(default_factory=dict)
    _log_counter: int = 0

    def log_path(self, stem: str) -> Path:
        """A new, unused log file path in the scratch directory (logs are never overwritten)."""
        self._log_counter += 1
        safe = "".join(ch if ch.isalnum() or ch in "-_." else "_" for ch in stem)
        return self.workdir / f"{self._log_counter:03d}-{safe}.mcap"


# --- running the loop ---------------------------------------------------------------------------


@dataclass
class RunOutcome:
    """One finished run: its log's cycles, the `sepa run` summary, the recorder's result."""

    cycles: np.ndarray
    summary: dict
    recorder: Any  # sepa.recorder.RecorderResult
    warnings: list[str]
    loop_wall_s: float  # wall time of loop.run() alone (start/finish excluded), s
    command: str  # the equivalent `sepa run` command line


def config_arg(config: Path | None) -> str:
    """How a configuration is named on a printed command line (relative to the checkout)."""
    if config is None:
        return ""
    try:
        return str(Path(config).absolute().relative_to(REPO))
    except ValueError:
        return str(config)


def sepa_command(config: Path | None, overrides: Sequence[str], duration_s: float) -> str:
    """The `sepa run` command that runs the same configuration (for the printed tables)."""
    parts = ["sepa", "run"]
    if config is not None:
        parts += ["--config", config_arg(config)]
    for item in overrides:
        parts += ["--set", item]
    parts += ["--duration", f"{duration_s:g}"]
    return " ".join(shlex.quote(p) for p in parts)


def run_loop(
    ctx: BenchContext,
    config: Path | None,
    overrides: Sequence[str],
    duration_s: float,
    stem: str,
    keep_log: bool = False,
) -> RunOutcome:
    """Build a Runtime from ``config`` + ``overrides``, run a RunTask for ``duration_s``, read the log.

    Raises what building raises (sepa.errors.SepaError / UsageError: a refused configuration,
    an unstable sampled law, a refused trajectory). The log file is deleted afterwards unless
    ``keep_log``.
    """
    loaded = load_config(config, list(overrides))
    rt = Runtime(loaded, ctx.log_path(stem), duration_s)
    rt.start()
    t0 = time.perf_counter()
    try:
        rt.loop.run(RunTask(rt.duration_s))
    finally:
        loop_wall = time.perf_counter() - t0
        result = rt.finish()
    summary = rt.summary(result)
    log = read_log(result.parts)
    if not keep_log:
        for part in result.parts:
            try:
                part.unlink()
            except OSError:
                pass
    return RunOutcome(
        cycles=log.cycles,
        summary=summary,
        recorder=result,
        warnings=list(rt.warnings),
        loop_wall_s=loop_wall,
        command=sepa_command(config, overrides, duration_s),
    )


# --- statistics ---------------------------------------------------------------------------------


def pct(values: np.ndarray, q: float) -> float:
    """The q-th percentile (linear interpolation), NaN for no values."""
    values = np.asarray(values, dtype=float)
    return float(np.percentile(values, q)) if len(values) else math.nan


def spread_us(values_s: np.ndarray, qs: Iterable[float] = (50, 99)) -> dict[str, float]:
    """Percentiles (and max) of a series of seconds, in µs: {"p50_us": ..., "p99_us": ..., "max_us"}."""
    us = np.asarray(values_s, dtype=float) * 1e6
    out = {f"p{q:g}_us".replace(".", "_"): pct(us, q) for q in qs}
    out["max_us"] = float(us.max()) if len(us) else math.nan
    return out


def longest_run(mask: np.ndarray) -> int:
    """Length of the longest run of consecutive True values."""
    mask = np.asarray(mask, dtype=bool)
    if not mask.any():
        return 0
    padded = np.concatenate(([0], mask.astype(np.int8), [0]))
    edges = np.flatnonzero(np.diff(padded))
    return int((edges[1::2] - edges[::2]).max())


# --- printing -----------------------------------------------------------------------------------


def fmt(value: Any, digits: int = 1) -> str:
    """A table cell: floats with ``digits`` decimals, NaN/None as '—', the rest as str."""
    if value is None:
        return "—"
    if isinstance(value, (bool, np.bool_)):
        return "yes" if value else "no"
    if isinstance(value, (int, np.integer)):
        return str(int(value))
    if isinstance(value, (float, np.floating)):
        if not math.isfinite(value):
            return "—"
        return f"{value:.{digits}f}"
    return str(value)


def table(headers: Sequence[str], rows: Sequence[Sequence[Any]], digits: Sequence[int] | int = 1) -> str:
    """A plain-text table: first column left-aligned, the others right-aligned."""
    n = len(headers)
    if isinstance(digits, int):
        digits = [digits] * n
    cells = [[fmt(v, digits[i] if i < len(digits) else 1) for i, v in enumerate(row)] for row in rows]
    widths = [max([len(headers[i])] + [len(r[i]) for r in cells]) for i in range(n)]

    def line(items: Sequence[str]) -> str:
        return "  ".join(s.ljust(widths[i]) if i == 0 else s.rjust(widths[i]) for i, s in enumerate(items)).rstrip()

    out = [line(headers), line(["-" * w for w in widths])]
    out += [line(r) for r in cells]
    return "\n".join(out)


def heading(title: str) -> None:
    bar = "=" * max(60, len(title) + 4)
    print(f"\n{bar}\n  {title}\n{bar}\n  (load average 1/5/15 min at start: {load_average()})", flush=True)


def note(text: str) -> None:
    """An indented explanatory line (what was run, with which parameters)."""
    for i, line in enumerate(text.splitlines()):
        print(("  " if i == 0 else "    ") + line)
    sys.stdout.flush()


def emit(text: str) -> None:
    print(text, flush=True)


# --- the machine --------------------------------------------------------------------------------


def machine_info() -> dict[str, Any]:
    """Where the figures were measured."""
    cpu = ""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass

    def read(path: str) -> str | None:
        try:
            return Path(path).read_text().strip()
        except OSError:
            return None

    return {
        "hostname": platform.node(),
        "kernel": platform.release(),
        "kernel_version": platform.version(),
        "cpu": cpu,
        "cpus": os.cpu_count(),
        "python": sys.version.split()[0],
        "implementation": platform.python_implementation(),
        "euid": os.geteuid(),
        "sched_rt_runtime_us": read("/proc/sys/kernel/sched_rt_runtime_us"),
        "sched_rt_period_us": read("/proc/sys/kernel/sched_rt_period_us"),
        "time_utc": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
    }


def child_processes() -> list[dict[str, Any]]:
    """This process's live children: pid, command line, and whether it is multiprocessing's
    resource tracker (started by shared_memory, it lives as long as this process and exits with it)."""
    pids: set[int] = set()
    try:
        for task in Path(f"/proc/{os.getpid()}/task").iterdir():
            try:
                pids.update(int(p) for p in (task / "children").read_text().split())
            except OSError:
                continue
    except OSError:
        return []
    out = []
    for pid in sorted(pids):
        try:
            cmd = Path(f"/proc/{pid}/cmdline").read_bytes().replace(b"\0", b" ").decode(errors="replace").strip()
        except OSError:
            continue  # already gone
        out.append({"pid": pid, "cmdline": cmd, "resource_tracker": "multiprocessing.resource_tracker" in cmd})
    return out


def scheduling_policy() -> str:
    """This thread's scheduling policy by name (SCHED_OTHER after every real-time run)."""
    names = {
        getattr(os, n): n
        for n in ("SCHED_OTHER", "SCHED_FIFO", "SCHED_RR", "SCHED_BATCH", "SCHED_IDLE")
        if hasattr(os, n)
    }
    try:
        return names.get(os.sched_getscheduler(0), str(os.sched_getscheduler(0)))
    except (OSError, AttributeError):
        return "unknown"


def load_average() -> str:
    """The 1/5/15-minute load averages (other work on the machine shows up in real-time figures)."""
    try:
        return "/".join(f"{x:.2f}" for x in os.getloadavg())
    except OSError:
        return "unknown"


def to_jsonable(obj: Any) -> Any:
    """Results → JSON-safe values (numpy scalars → Python, non-finite floats → None, Paths → str)."""
    if isinstance(obj, dict):
        return {str(k): to_jsonable(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [to_jsonable(v) for v in obj]
    if isinstance(obj, (np.integer,)):
        return int(obj)
    if isinstance(obj, (float, np.floating)):
        f = float(obj)
        return f if math.isfinite(f) else None
    if isinstance(obj, np.ndarray):
        return to_jsonable(obj.tolist())
    if isinstance(obj, Path):
        return str(obj)
    if obj is None or isinstance(obj, (str, int, bool)):
        return obj
    return str(obj)


def write_json(path: Path, data: dict) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(to_jsonable(data), indent=2) + "\n")
