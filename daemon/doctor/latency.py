"""The latency test: the daemon's own loop at the configured rate, on the simulated backend, in real time.

The configuration is loaded with ``daq.backend = "sim"`` and ``sim.time_base = "realtime"``
forced, so no driver but the simulator is opened and no drive is ever touched; everything else
(rate, controller, trajectory, ``[loop.realtime]``: SCHED_FIFO priority, mlockall, pinning, the
recorder writing MCAP) is the configuration's. It runs through :class:`sepa.run.Runtime`, the
object `sepa run` and the service use, and the figures are read back from the MCAP log it wrote:

- wake-up latency = cycle start − its deadline (``latency_s``), µs;
- compute = cycle start → end of the output write (``compute_s``), µs;
- late cycle = a cycle that started more than a period after its deadline (``missed_deadlines`` > 0).

Margin (the verdict): period − (worst wake-up + worst compute), µs, the time left in the worst
case the two could meet in one cycle. The worst cycle actually seen (max of wake-up + compute in
one cycle) is reported beside it.

cyclictest (when installed) runs right after the loop, not during it (on a small machine the two
would disturb each other), for as many cycles, at the same interval and priority, on the same CPUs,
and with ``--laptop`` so that, like the loop, it leaves /dev/cpu_dma_latency alone.
"""

from __future__ import annotations

import math
import tempfile
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from sepa.config import LoadedConfig, load_config
from sepa.doctor.cyclictest import CyclictestResult, find_cyclictest, run_cyclictest
from sepa.errors import SepaError
from sepa.loop import RunTask
from sepa.recorder.reader import read_log
from sepa.run import Runtime
from sepa.summary import trips

PERCENTILES = (50.0, 90.0, 99.0, 99.9)
#: margin above this share of the period: ok; above 0 but below it: warning; ≤ 0 or late cycles: problem
MARGIN_OK_SHARE = 0.2
#: the overrides that make the test safe: the simulator, in real time
FORCED = ["daq.backend=sim", "sim.time_base=realtime"]


@dataclass
class Distribution:
    """Percentiles (linear interpolation) and maximum of a series, µs."""

    samples: int
    percentiles_us: dict[str, float]
    max_us: float
    mean_us: float

    @classmethod
    def of(cls, values_us: np.ndarray) -> "Distribution":
        v = np.asarray(values_us, dtype=float)
        if not len(v):
            return cls(0, {f"p{q:g}": math.nan for q in PERCENTILES}, math.nan, math.nan)
        return cls(
            len(v), {f"p{q:g}": float(np.percentile(v, q)) for q in PERCENTILES}, float(v.max()), float(v.mean())
        )

    def as_dict(self) -> dict:
        return {
            "samples": self.samples,
            **{f"{k}_us": v for k, v in self.percentiles_us.items()},
            "max_us": self.max_us,
            "mean_us": self.mean_us,
        }


def log2_histogram(values_us: np.ndarray, top_us: float | None = None) -> dict:
    """Counts in power-of-two bins [0, 1), [1, 2), [2, 4), … µs: a compact log-scale histogram."""
    v = np.asarray(values_us, dtype=float)
    top = max(float(v.max()) if len(v) else 1.0, top_us or 1.0, 1.0)
    edges = [0.0] + [2.0**k for k in range(0, int(math.ceil(math.log2(top))) + 2)]
    counts, _ = np.histogram(np.clip(v, 0.0, None), bins=edges)
    return {"edges_us": edges, "counts": [int(c) for c in counts]}


@dataclass
class LoopLatency:
    """The loop's figures from one run."""

    rate_hz: float
    period_us: float
    duration_s: float
    latency_us: np.ndarray = field(repr=False)
    compute_us: np.ndarray = field(repr=False)
    late_cycles: int
    missed_deadlines: int
    fifo_priority: int | None  #: as configured; ``warnings`` says when it was refused
    lock_memory: bool  #: as configured; ``warnings`` says when mlockall failed
    cpus: list[int] | None  #: as configured
    warnings: list[str]  #: what the real-time setup could not do, and the log reader's
    trips: list[dict]  #: guard trips during the test (t_s, guard, reason)
    log_dropped: int

    @property
    def wakeup(self) -> Distribution:
        return Distribution.of(self.latency_us)

    @property
    def compute(self) -> Distribution:
        return Distribution.of(self.compute_us)

    @property
    def margin_us(self) -> float:
        """period − (worst wake-up + worst compute), µs."""
        return self.period_us - (float(self.latency_us.max()) + float(self.compute_us.max()))

    @property
    def worst_cycle_us(self) -> float:
        """The latest any cycle finished after its deadline (wake-up + compute in one cycle), µs."""
        return float((self.latency_us + self.compute_us).max())


@dataclass
class CyclictestRun:
    """cyclictest beside the loop: its result, or why there is none."""

    command: list[str] | None
    result: CyclictestResult | None
    status: str  #: "ran", "not installed", or the error


@dataclass
class Verdict:
    status: str  #: ok / warning / problem (sepa.doctor.checks statuses)
    text: str  #: one line: what the margin means at this rate
    fix: str = ""  #: one line, empty when ok


def forced_config(loaded: LoadedConfig) -> LoadedConfig:
    """The same configuration (same file, same overrides) on the simulator in real time."""
    source = None if loaded.source.startswith("<") else loaded.source
    return load_config(source, list(loaded.overrides) + FORCED)


def run_loop_latency(loaded: LoadedConfig, duration_s: float, log_dir: Path | None = None) -> LoopLatency:
    """Run the configured loop for ``duration_s`` on the simulator in real time; figures from its log.

    ``loaded``: the user's configuration (backend and time base are forced here). The log is
    written into ``log_dir`` (a temporary directory, removed afterwards, when None). Raises what
    building the loop raises (SepaError / UsageError naming the key).
    """
    forced = forced_config(loaded)
    with tempfile.TemporaryDirectory(prefix="sepa-doctor-") as tmp:
        directory = Path(log_dir) if log_dir is not None else Path(tmp)
        rt = Runtime(forced, directory / "doctor-latency.mcap", duration_s)
        rt.start()
        try:
            rt.loop.run(RunTask(rt.duration_s))
        finally:
            result = rt.finish()
        log = read_log(result.parts)
    c = log.cycles
    if not len(c):
        raise SepaError(f"the latency test's log has no cycle ({'; '.join(log.warnings) or 'nothing recorded'})")
    rtp = forced.config.loop.realtime
    return LoopLatency(
        rate_hz=rt.rate_hz,
        period_us=1e6 / rt.rate_hz,
        duration_s=duration_s,
        latency_us=c["latency_s"] * 1e6,
        compute_us=c["compute_s"] * 1e6,
        late_cycles=int(np.count_nonzero(c["missed_deadlines"])),
        missed_deadlines=int(c["missed_deadlines"].sum()),
        fifo_priority=rtp.fifo_priority or None,
        lock_memory=rtp.lock_memory,
        cpus=rtp.cpus,
        warnings=list(rt.warnings) + list(log.warnings),
        trips=trips(log.events),
        log_dropped=int(result.dropped),
    )


def run_cyclictest_beside(loop: LoopLatency, priority: int | None, cpus: list[int] | None) -> CyclictestRun:
    """cyclictest for as many cycles as the loop ran, at its period and priority, on its CPUs."""
    path = find_cyclictest()
    if path is None:
        return CyclictestRun(None, None, "not installed (Debian/Ubuntu: apt install rt-tests)")
    # --laptop: leave /dev/cpu_dma_latency alone, as the loop does (else cyclictest holds it at 0)
    extra = ["--laptop"] + ([f"--affinity={','.join(str(c) for c in cpus)}"] if cpus else [])
    loops = max(1, len(loop.latency_us))
    try:
        cmd, res = run_cyclictest(path, loops, extra, interval_us=int(round(loop.period_us)), priority=priority or 80)
    except (OSError, RuntimeError, ValueError) as exc:
        return CyclictestRun(None, None, f"failed: {exc}")
    return CyclictestRun(cmd, res, "ran")


def verdict(loop: LoopLatency, cyclic: CyclictestRun | None = None) -> Verdict:
    """ok: margin above a fifth of the period and no late cycle; warning: a smaller positive margin;
    problem: no margin, or late cycles. Says whether the host's own wake-up (cyclictest) explains it."""
    period, margin = loop.period_us, loop.margin_us
    wake, comp = float(loop.latency_us.max()), float(loop.compute_us.max())
    text = (
        f"at {loop.rate_hz:g} Hz (period {period:.0f} µs): worst wake-up {wake:.0f} µs + worst compute "
        f"{comp:.0f} µs leaves a margin of {margin:.0f} µs ({margin / period:.0%} of the period)"
    )
    if loop.late_cycles:
        text += f"; {loop.late_cycles} late cycle(s) ({loop.missed_deadlines} deadlines skipped)"
    host = ""
    if cyclic is not None and cyclic.result is not None:
        ct = cyclic.result
        host_share = ct.max_us / wake if wake > 0 else math.nan
        host = f"; cyclictest's worst wake-up {ct.max_us:.0f} µs is {host_share:.0%} of the loop's: " + (
            "the host's scheduling causes it"
            if host_share >= 0.5
            else "the host wakes faster than the loop: look at the loop's process (the recorder, Python, memory)"
        )
    if margin > MARGIN_OK_SHARE * period and not loop.late_cycles:
        return Verdict("ok", text + host)
    fix = (
        "prepare the host (docs/realtime.md: PREEMPT_RT, isolated CPU pinned, performance governor), "
        f"or lower loop.rate_hz (the worst cycle, {loop.worst_cycle_us:.0f} µs, fits "
        f"{1e6 / max(loop.worst_cycle_us / (1 - MARGIN_OK_SHARE), 1.0):.0f} Hz with a fifth to spare)"
    )
    if margin > 0 and not loop.late_cycles:
        return Verdict("warning", text + host, fix)
    return Verdict("problem", text + host, fix)
