"""Shared helpers of the end-to-end loop tests (test_loop_*.py, test_run_cli.py, test_configs.py).

Everything runs through the real pieces: ``sepa.run.Runtime`` builds the loop from a
configuration, the simulated backend runs in lockstep (simulated time, seeded noise), the real
recorder writes real MCAP in its own process, and logs are read back with ``read_log`` and with
the mcap library's own reader. Nothing here waits on or asserts wall-clock time.

Units: times in s, angles in rad, torques in N·m, card units −1…1.
"""

from __future__ import annotations

import json
import math
import sys
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Sequence

import numpy as np
from mcap.reader import make_reader

from sepa.config import load_config
from sepa.drivers.sim import SimDriver
from sepa.guards import GUARD_BITS
from sepa.loop import ControlLoop, RunTask
from sepa.record_layout import CYCLE_DTYPE, CYCLE_RECORD_SIZE
from sepa.recorder.reader import Log, read_log
from sepa.run import Runtime
from sepa.states import STATE_CODES

REPO = Path(__file__).resolve().parents[1]
CONFIG_DIR = REPO / "config"
ALL_CONFIGS = sorted(CONFIG_DIR.glob("*.toml"))
SEPA_MODES = ("normal", "redundant", "serial")
LOCKSTEP = "sim.time_base=lockstep"
#: the fields of a cycle record that measure wall-clock time (differ between identical lockstep runs)
TIMING_FIELDS = ("compute_s", "driver_s")


def config_path(name: str) -> Path:
    """``config/<name>.toml`` of this checkout."""
    return CONFIG_DIR / f"{name}.toml"


def sepa_config(mode: str) -> Path:
    return config_path(f"sepa-{mode}")


def guard_bit(name: str) -> int:
    return 1 << GUARD_BITS[name]


@dataclass
class Run:
    """One finished run: the runtime (driver, loop, guards still inspectable), the recorder's
    result, the summary computed from the log, and the log read back."""

    rt: Runtime
    result: object
    summary: dict
    log: Log
    task: object = None

    @property
    def cycles(self) -> np.ndarray:
        return self.log.cycles

    @property
    def period_s(self) -> float:
        return 1.0 / self.rt.rate_hz

    def trip_events(self) -> list[dict]:
        return self.log.events_of("trip")

    def state_events(self) -> list[dict]:
        return self.log.events_of("state")


def build_runtime(
    tmp_path: Path,
    config: str | Path | None = None,
    overrides: Sequence[str] = (),
    duration_s: float = 1.0,
    log_name: str = "run.mcap",
) -> Runtime:
    """A lockstep Runtime of ``config`` (None: the embedded default) with ``--set``-style overrides."""
    loaded = load_config(config, [LOCKSTEP, *overrides])
    return Runtime(loaded, log_path=Path(tmp_path) / log_name, duration_s=duration_s)


def finish(rt: Runtime, task=None) -> Run:
    """Close the runtime; summarise and read back its log."""
    result = rt.finish()
    summary = rt.summary(result)
    return Run(rt=rt, result=result, summary=summary, log=read_log(result.parts), task=task)


def run_loop(
    tmp_path: Path,
    config: str | Path | None = None,
    overrides: Sequence[str] = (),
    duration_s: float = 1.0,
    task=None,
    setup: Callable[[Runtime], None] | None = None,
    log_name: str = "run.mcap",
) -> Run:
    """Build, start, run ``task`` (default: the runtime's own RunTask of ``duration_s``) to its end, finish.

    ``setup(rt)`` runs after building and before ``start()`` (swap the driver or the controller).
    """
    rt = build_runtime(tmp_path, config, overrides, duration_s, log_name)
    if setup is not None:
        setup(rt)
    rt.start()
    task = task if task is not None else rt.task()  # with the approach start() planned, if any
    try:
        rt.loop.run(task)
    finally:
        run = finish(rt, task)
    return run


def use_driver(rt: Runtime, driver) -> None:
    """Replace the runtime's driver (before ``start()``)."""
    rt.driver = driver
    rt.loop.p.driver = driver


def use_controller(rt: Runtime, controller) -> None:
    """Replace the runtime's controller (before ``start()``)."""
    rt.controller = controller
    rt.loop.p.controller = controller


def sim_driver_like(rt: Runtime, cls: type[SimDriver], **kwargs) -> SimDriver:
    """A SimDriver subclass built exactly as sepa.drivers.registry builds the runtime's own."""
    cfg = rt.cfg
    return cls(cfg.sim, cfg.plant_model(), rt.rate_hz, **kwargs)


class SnapshotTask(RunTask):
    """A RunTask that photographs the simulator's actuator right after the first cycle in which
    a guard is tripped (``after_cycle`` runs after that cycle's write, before the next read)."""

    def __init__(self, duration_s: float, driver_of: Callable[[ControlLoop], object] | None = None):
        super().__init__(duration_s)
        self.trip_cycle: int | None = None
        self.actuator = None
        self.digital_out = None
        self._driver_of = driver_of or (lambda loop: loop.p.driver)

    def after_cycle(self, loop: ControlLoop, t_s: float) -> bool:
        if self.trip_cycle is None and loop.p.guards.tripped:
            drv = self._driver_of(loop)
            self.trip_cycle = loop.counters.cycles - 1  # the cycle just run
            self.actuator = drv.actuator
            self.digital_out = drv.digital_out
        return super().after_cycle(loop, t_s)


def drive_cycles(loop: ControlLoop, n: int, missed_at: dict[int, int] | None = None) -> None:
    """Run ``n`` lockstep cycles by hand, tracking, with the deadline bookkeeping of the
    real-time executive (``ControlLoop._run_realtime``) for the cycles in ``missed_at``
    (cycle index -> deadlines missed before it). No stop ramp, no task progression."""
    missed_at = missed_at or {}
    RunTask(n * loop.period_s).begin(loop, 0.0)
    c = loop.counters
    for k in range(n):
        missed = int(missed_at.get(k, 0))
        if missed:
            c.late_cycles += 1
            c.missed_deadlines += missed
            c.consecutive_late += 1
        else:
            c.consecutive_late = 0
        t_s = k * loop.period_s
        loop.cycle(t_s, loop.period_s if k else 0.0, missed * loop.period_s, missed)
        c.cycles += 1


# --- reading logs with the mcap library directly ------------------------------------------------
@dataclass
class McapContent:
    """One or several MCAP parts read with ``mcap.reader.make_reader`` (no sepa code involved)."""

    cycles: np.ndarray
    cycle_log_times_ns: np.ndarray
    events: list[dict] = field(default_factory=list)
    status: list[dict] = field(default_factory=list)
    #: topic -> (message encoding, schema name, schema encoding, schema data)
    channels: dict[str, tuple[str, str, str, bytes]] = field(default_factory=dict)
    metadata: dict[str, dict[str, str]] = field(default_factory=dict)
    attachments: list[tuple[str, str, bytes]] = field(default_factory=list)
    statistics_message_count: int = 0


def read_mcap(paths: Sequence[str | Path]) -> McapContent:
    """Read parts in order with the mcap library; decode /sepa/cycle payloads with CYCLE_DTYPE."""
    payloads = []
    log_times = []
    out = McapContent(cycles=np.zeros(0, CYCLE_DTYPE), cycle_log_times_ns=np.zeros(0, np.int64))
    for path in paths:
        with open(path, "rb") as f:
            reader = make_reader(f)
            summary = reader.get_summary()
            if summary is not None and summary.statistics is not None:
                out.statistics_message_count += summary.statistics.message_count
            for schema, channel, message in reader.iter_messages(log_time_order=False):
                out.channels.setdefault(
                    channel.topic, (channel.message_encoding, schema.name, schema.encoding, bytes(schema.data))
                )
                if channel.topic == "/sepa/cycle":
                    assert len(message.data) == CYCLE_RECORD_SIZE
                    payloads.append(message.data)
                    log_times.append(message.log_time)
                elif channel.topic == "/sepa/events":
                    out.events.append(json.loads(message.data))
                elif channel.topic == "/sepa/status":
                    out.status.append(json.loads(message.data))
            for m in reader.iter_metadata():
                out.metadata.setdefault(m.name, dict(m.metadata))
            for a in reader.iter_attachments():
                out.attachments.append((a.name, a.media_type, bytes(a.data)))
    out.cycles = np.frombuffer(b"".join(payloads), dtype=CYCLE_DTYPE)
    out.cycle_log_times_ns = np.array(log_times, dtype=np.int64)
    return out


# --- log queries --------------------------------------------------------------------------------
def first_set(mask: np.ndarray, bit: int) -> int | None:
    """Index of the first record whose mask has ``bit`` set, or None."""
    idx = np.nonzero(mask.astype(np.uint64) & np.uint64(bit))[0]
    return int(idx[0]) if len(idx) else None


def tracking(cycles: np.ndarray) -> np.ndarray:
    return cycles[cycles["state"] == STATE_CODES["tracking"]]


def rms(x: np.ndarray) -> float:
    return float(np.sqrt(np.mean(np.asarray(x, float) ** 2)))


def step_metrics_independent(t_ref: np.ndarray, q: np.ndarray, steps, q_start, band: float = 0.02) -> list[dict]:
    """Overshoot (% of the step) and settling time (s, to the last entry into ±band·|step|) per
    step and joint from the measured angle, written from the definitions, not from sepa.summary."""
    out = []
    prev = [float(q_start[0]), float(q_start[1])]
    for k, (t_step, target) in enumerate(steps):
        t_end = steps[k + 1][0] if k + 1 < len(steps) else math.inf
        sel = [i for i in range(len(t_ref)) if t_step <= t_ref[i] < t_end]
        over, settle = [], []
        for j in range(2):
            size = float(target[j]) - prev[j]
            if size == 0.0 or not sel:
                over.append(None)
                settle.append(None)
                continue
            sgn = 1.0 if size > 0 else -1.0
            worst = max((q[i, j] - target[j]) * sgn for i in sel)
            over.append(max(0.0, 100.0 * worst / abs(size)))
            last_out = None
            for i in sel:
                if abs(q[i, j] - target[j]) > band * abs(size):
                    last_out = i
            if last_out == sel[-1]:
                settle.append(None)
            elif last_out is None:
                settle.append(float(t_ref[sel[0]] - t_step))
            else:
                settle.append(float(t_ref[sel[sel.index(last_out) + 1]] - t_step))
        out.append({"t_s": float(t_step), "overshoot_pct": over, "settling_time_s": settle})
        prev = [float(target[0]), float(target[1])]
    return out


def sepa_command() -> list[str]:
    """The `sepa` command of this interpreter (``python -m sepa``)."""
    return [sys.executable, "-m", "sepa"]
