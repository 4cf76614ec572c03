"""`make faults` (`python -m bench.faults`): the fault matrix; writes docs/RELIABILITY.md.

    python -m bench.faults [--only NAME ...] [--group GROUP ...] [--list] [--no-fuzz]
                           [--fuzz-examples N] [--out FILE] [--json FILE]

Every scenario injects one fault into the real daemon and reads what happened back from its
real MCAP log (and, on the hardware paths, from the emulator's own record). One row each:

- injected how;
- detected (yes/no) and after how many cycles (from the first cycle the fault could be seen);
- safe state reached: in which cycle after detection the log shows card units 0 and drive
  enable low (0 = the detecting cycle itself), or the refusal / the hold;
- reason latched (the first trip event, or the refusal text);
- log intact: records read back / cycles the loop ran;
- the daemon's state afterwards; pass/fail against what the scenario expects.

Groups (lockstep rows are deterministic: seeded simulated rig, simulated time):

  sim        every simulated sensor and plant fault, a raising controller, singularity approach,
             joint- and speed-limit violations, a payload far beyond the model (lockstep)
  recorder   a killed recorder writer, a full disk with on_disk_full hold and continue (lockstep)
  process    a 1.5 s SIGSTOP/SIGCONT of a real-time `sepa run`; SIGTERM and SIGKILL of a
             `sepa start` daemon (real processes, real time)
  commands   every refused command of the safety issue, sent to a running daemon's socket
  config     invalid configurations given to `sepa check-config` and `sepa run`
  ad512      the AD512 driver against `sepa emulate ad512` in its own process over a pty
  canbridge  the CAN driver against `sepa emulate canbridge` in its own process (sepa-socket bus)

Real-time rows use SCHED_OTHER, generous link timeouts and ``guards.max_consecutive_missed``
raised (a loaded 2-core VM must not produce a false row); they wait with time-outs of tens of
seconds: a row may be slow, never flaky.

Then, unless --no-fuzz: ``SEPA_FUZZ_EXAMPLES=N pytest tests/ -k fuzz`` (N = --fuzz-examples,
default 20000) with hypothesis's statistics, and the counts per test go in the report.

Exit status 0 when every row passes, 1 otherwise (the report is written either way).
"""

from __future__ import annotations

import argparse
import ctypes
import json
import math
import os
import re
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import time
import traceback
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Callable

import numpy as np

from bench import common
from bench.process_lines import read_process_line

DOC = common.REPO / "docs" / "RELIABILITY.md"
RATE_HZ = 1000.0
T_FAULT_S = 0.5
LOCKSTEP = "sim.time_base=lockstep"
WAIT_S = 30.0
#: what keeps real-time runs on a loaded VM from false timing trips (a row about timing undoes it)
RT_ROBUST = [
    "guards.max_consecutive_missed=1000",
    "loop.realtime.lock_memory=false",
    "daq.read_timeout_s=0.1",
    "daq.write_timeout_s=0.1",
]
AD512_ROBUST = RT_ROBUST + ["daq.ad512.request_timeout_s=0.02", "daq.ad512.watchdog_timeout_ms=250"]
CAN_ROBUST = RT_ROBUST + [
    "daq.canbridge.daemon_heartbeat_timeout_ms=500",
    "daq.canbridge.bridge_heartbeat_timeout_ms=1000",
]


# ==================================================================================================
# rows
# ==================================================================================================
@dataclass
class Row:
    """One scenario's outcome (cycles are indices into the log's cycle records)."""

    name: str
    group: str
    injected: str
    expected: str
    detected: bool | None = None
    detect_cycles: int | None = None  # cycles from the first faulty cycle to the detection
    safe_cycle: int | None = None  # cycles from detection to the safe state (0: same cycle)
    reason: str = ""
    records: int | None = None  # cycles read back from the log
    cycles_run: int | None = None  # cycles the loop ran
    state: str = ""
    passed: bool = False
    note: str = ""
    wall_s: float = 0.0

    @property
    def log_cell(self) -> str:
        if self.records is None and self.cycles_run is None:
            return "—"
        return f"{'—' if self.records is None else self.records}/{'—' if self.cycles_run is None else self.cycles_run}"


@dataclass
class Scenario:
    name: str
    group: str
    injected: str
    expected: str
    run: Callable[["Ctx", Row], None]
    #: a fast deterministic lockstep row (tests/test_fault_matrix.py runs these)
    fast: bool = False


@dataclass
class Ctx:
    workdir: Path
    _n: int = 0
    _fixtures: dict = field(default_factory=dict)
    _cleanups: list = field(default_factory=list)

    def path(self, stem: str) -> Path:
        self._n += 1
        return self.workdir / f"{self._n:03d}-{stem}"

    def fixture(self, name: str, make: Callable[["Ctx"], object]):
        """A shared resource (an emulator process, a daemon) made once, cleaned up at the end."""
        if name not in self._fixtures:
            value, cleanup = make(self)
            self._fixtures[name] = value
            self._cleanups.append(cleanup)
        return self._fixtures[name]

    def close(self) -> None:
        while self._cleanups:
            try:
                self._cleanups.pop()()
            except Exception:  # noqa: BLE001 - cleanup goes on
                traceback.print_exc()


# ==================================================================================================
# reading a run's log
# ==================================================================================================
def first_trip(cycles: np.ndarray) -> int | None:
    idx = np.nonzero(cycles["guard_mask"])[0]
    return int(idx[0]) if len(idx) else None


def first_safe(cycles: np.ndarray, start: int) -> int | None:
    """First cycle at or after ``start`` whose outputs are the safe state (units 0, drive enable low)."""
    if start is None:
        return None
    safe = (cycles["drive_enable"][start:] == 0) & np.all(cycles["card_units"][start:] == 0.0, axis=1)
    idx = np.nonzero(safe)[0]
    return int(start + idx[0]) if len(idx) else None


def stays_safe(cycles: np.ndarray, k: int) -> bool:
    return bool(np.all(cycles["drive_enable"][k:] == 0) and np.all(cycles["card_units"][k:] == 0.0))


def contiguous(cycles: np.ndarray) -> bool:
    return bool(
        len(cycles) == 0 or (cycles["cycle"][0] == 0 and np.all(np.diff(cycles["cycle"].astype(np.int64)) == 1))
    )


def trip_events(log) -> list[dict]:
    return [e for e in log.events if e.get("kind") == "trip"]


def judge_trip(row: Row, log, fault_k: int, guards: tuple[str, ...], cycles_run: int, state: str) -> None:
    """Fill a row from a run that should trip one of ``guards`` after cycle ``fault_k``."""
    c = log.cycles
    row.records, row.cycles_run, row.state = len(c), cycles_run, state
    k = first_trip(c)
    trips = trip_events(log)
    row.detected = k is not None
    if k is not None:
        row.detect_cycles = k - fault_k
        s = first_safe(c, k)
        row.safe_cycle = None if s is None else s - k
        if trips:
            row.reason = f"{trips[0]['guard']}: {trips[0]['reason']}"
    guard_ok = bool(trips) and trips[0]["guard"] in guards
    row.passed = (
        row.detected
        and guard_ok
        and row.detect_cycles is not None
        and row.detect_cycles >= 0
        and row.safe_cycle == 0
        and stays_safe(c, k)
        and contiguous(c)
        and row.records == cycles_run
    )
    if row.detected and not guard_ok:
        row.note = f"tripped {trips[0]['guard'] if trips else '?'}, expected {' or '.join(guards)}"
    elif not row.detected:
        row.note = "no guard tripped"
    if not contiguous(c) or row.records != cycles_run:
        row.note += "; log is missing cycles"


def judge_no_trip(row: Row, log, cycles_run: int, state: str, ok: bool, what: str) -> None:
    """A fault the daemon must ride through (retransmit, filter): no trip, every cycle logged."""
    c = log.cycles
    row.records, row.cycles_run, row.state = len(c), cycles_run, state
    trips = trip_events(log)
    row.detected = ok
    row.reason = what if not trips else f"{trips[0]['guard']}: {trips[0]['reason']}"
    row.passed = ok and not trips and contiguous(c) and row.records == cycles_run
    if trips:
        row.note = "a trip where the fault should have been ridden through"


# ==================================================================================================
# lockstep runs (the simulated rig, deterministic)
# ==================================================================================================
def _runtime(ctx: Ctx, overrides, duration_s: float, config: Path | None = None, stem: str = "run"):
    from sepa.config import load_config
    from sepa.run import Runtime

    loaded = load_config(config, [LOCKSTEP, *overrides])
    return Runtime(loaded, log_path=ctx.path(stem + ".mcap"), duration_s=duration_s)


def _finish(rt):
    from sepa.recorder.reader import read_log

    result = rt.finish()
    log = read_log(result.parts)
    summary = rt.summary(result)
    return result, log, summary


def _fault_cycle(log, t_fault_s: float) -> int:
    return int(np.searchsorted(log.cycles["t_s"], t_fault_s - 1e-9))


class TaskAt:
    """A RunTask that calls ``action(loop)`` once after the first cycle at or past ``t_s``."""

    def __new__(cls, duration_s: float, t_s: float, action, approach=None, trajectory=None, name=""):
        from sepa.loop import RunTask

        class _Task(RunTask):
            def after_cycle(self, loop, now_s: float) -> bool:
                if self.fault_cycle is None and now_s >= self.t_action_s:
                    self.action(loop)
                    self.fault_cycle = loop.counters.cycles  # the next cycle is the first after it
                return super().after_cycle(loop, now_s)

        task = _Task(duration_s) if approach is None else _Task(duration_s, approach, trajectory, name)
        task.t_action_s, task.action, task.fault_cycle = t_s, action, None
        return task


def bounded(task, limit_s: float):
    """End ``task``'s run at loop time ``limit_s`` whatever its own logic says (``task.overran`` then
    set): a lockstep run that would never end is a failing row, not a hung matrix."""
    orig = task.after_cycle
    task.overran, task.limit_s, task.states = False, limit_s, []

    def after_cycle(loop, t_s):
        if not task.states or task.states[-1][1] != loop.state:
            task.states.append((loop.counters.cycles - 1, loop.state))
        if t_s >= limit_s:
            task.overran = True
            return False
        return orig(loop, t_s)

    task.after_cycle = after_cycle
    return task


OVERRAN = (
    "DEFECT: the run never ended — the loop ran on {state!r} past its duration until the matrix's own "
    "limit ({limit:g} s); RunTask.after_cycle ends a run only from tracking or faulted"
)


def sim_fault(spec: str, guards: tuple[str, ...], duration_s: float = 1.5):
    """A scenario body: ``sim.faults=[spec]`` from T_FAULT_S on; one of ``guards`` must trip."""

    def body(ctx: Ctx, row: Row) -> None:
        rt = _runtime(ctx, [f"sim.faults=[{spec}]"], duration_s, stem=row.name)
        rt.start()
        task = bounded(rt.task(), duration_s + 5.0)
        try:
            rt.loop.run(task)
        finally:
            _, log, summary = _finish(rt)
        judge_trip(row, log, _fault_cycle(log, T_FAULT_S), guards, rt.loop.counters.cycles, summary["state"])
        overran(row, task, rt)

    return body


def overran(row: Row, task, rt) -> None:
    if getattr(task, "overran", False):
        row.passed = False
        row.note = (row.note + "; " if row.note else "") + OVERRAN.format(state=rt.loop.state, limit=task.limit_s)


def controller_raises(ctx: Ctx, row: Row) -> None:
    rt = _runtime(ctx, [], 1.5, stem=row.name)
    ctrl = rt.loop.p.controller
    original = ctrl.update

    def update(t_s, *args, **kw):
        if t_s >= T_FAULT_S:
            raise RuntimeError("injected: controller update() failed")
        return original(t_s, *args, **kw)

    ctrl.update = update
    rt.start()
    raised = None
    try:
        rt.loop.run(bounded(rt.task(), 6.5))
    except Exception as exc:  # noqa: BLE001 - what the scenario provokes
        raised = exc
    finally:
        _, log, summary = _finish(rt)
    act = rt.driver.actuator
    c = log.cycles
    row.records, row.cycles_run, row.state = len(c), rt.loop.counters.cycles, summary["state"]
    k = first_trip(c)
    trips = trip_events(log)
    named = [e for e in log.events if "injected: controller" in json.dumps(e)]
    row.detected = raised is not None or k is not None
    row.detect_cycles = (k if k is not None else len(c)) - _fault_cycle(log, T_FAULT_S)
    safe = (not act.drive_enable) and all(v == 0.0 for v in act.motor_torques_nm)
    if k is not None:
        s = first_safe(c, k)
        row.safe_cycle = None if s is None else s - k
        row.reason = f"{trips[0]['guard']}: {trips[0]['reason']}" if trips else ""
    else:
        row.safe_cycle = 0 if safe else None
        row.reason = (
            f"none latched; {type(raised).__name__}: {raised} propagated out of loop.run()" if raised else "none"
        )
    row.passed = bool(row.detected and safe and named and row.records == row.cycles_run and contiguous(c))
    notes = []
    if safe and k is None:
        notes.append("outputs made safe by Runtime.finish() after the exception (driver.safe())")
    if not named:
        notes.append(
            "DEFECT: the log has no trip or event naming the exception (summary state "
            f"{summary['state']!r}); the service would lose its loop"
        )
    row.note = "; ".join(notes)


def _ref_scenario(
    make_traj, guards: tuple[str, ...], crossed, duration_s: float = 3.0, overrides: tuple[str, ...] = ()
):
    """A reference that goes where no validated motion may go (a planner defect, a bad table): the
    guard must stop it anyway. ``make_traj(q0)`` builds it from the reference's start; detection is
    counted from the first cycle whose filtered state (q_rad, qd_rad_s) is beyond the limit,
    ``crossed(cycles) -> bool mask``."""

    def body(ctx: Ctx, row: Row) -> None:
        from sepa.loop import ActiveReference

        rt = _runtime(ctx, list(overrides), duration_s, stem=row.name)
        rt.start()
        traj = make_traj(np.asarray(rt.trajectory.start(), dtype=float))
        rt.loop.reference = ActiveReference(traj, 0.0, traj.describe())
        task = bounded(rt.task(), duration_s + 5.0)
        try:
            rt.loop.run(task)
        finally:
            _, log, summary = _finish(rt)
        beyond = np.nonzero(crossed(log.cycles))[0]
        k0 = int(beyond[0]) if len(beyond) else _fault_cycle(log, T_FAULT_S)
        judge_trip(row, log, k0, guards, rt.loop.counters.cycles, summary["state"])
        overran(row, task, rt)
        row.note = (row.note + "; " if row.note else "") + (
            f"reference: {traj.describe()}; the state first crossed the limit in cycle {k0}"
            if len(beyond)
            else f"reference: {traj.describe()}; the logged state never crossed the limit"
        )

    return body


def _ramp(q0, speed, accel_rad_s2, t0_s=T_FAULT_S):
    """θd = q0 until t0, then accelerating at ``accel`` up to ``speed`` (per joint, rad/s) and on."""
    from sepa.trajectories import Trajectory

    speed, accel = np.asarray(speed, float), float(accel_rad_s2)

    class Ramp(Trajectory):
        kind = "ramp"
        duration_s = math.inf

        def sample(self, t_s):
            tau = max(0.0, t_s - t0_s)
            vmax = float(np.max(np.abs(speed)))
            t_acc = vmax / accel
            dirn = speed / vmax
            if tau < t_acc:
                s, v, a = 0.5 * accel * tau * tau, accel * tau, accel
            else:
                s, v, a = 0.5 * accel * t_acc * t_acc + vmax * (tau - t_acc), vmax, 0.0
            return q0 + dirn * s, dirn * v, dirn * a if tau > 0 else np.zeros(2)

        def describe(self):
            return f"a ramp from {np.round(q0, 3).tolist()} at {speed.tolist()} rad/s (accel {accel:g} rad/s²) from t = {t0_s:g} s"

    return Ramp()


def writer_killed(ctx: Ctx, row: Row) -> None:
    from sepa.recorder.salvage import salvage

    rt = _runtime(ctx, ["recorder.flush_period_s=0.1"], 1.5, stem=row.name)
    rt.start()
    pid = rt.recorder.writer_pid

    def kill(loop) -> None:
        # lockstep outruns the writer's wall-clock flush: wait until records are on disk, then kill
        wait_for(lambda: rt.recorder.stats().records >= 200, 20.0, 0.01)
        os.kill(pid, signal.SIGKILL)

    task = bounded(TaskAt(1.5, T_FAULT_S, kill), 6.5)
    try:
        rt.loop.run(task)
    finally:
        result, log, summary = _finish(rt)
    src = result.parts[0]
    rep = salvage(src, src.with_suffix(".salvaged.mcap"))
    from sepa.recorder.reader import read_log

    fixed = read_log(src.with_suffix(".salvaged.mcap"))
    c = fixed.cycles
    row.records, row.cycles_run, row.state = len(c), rt.loop.counters.cycles, rt.loop.state
    held = [(k, st) for k, st in task.states if k >= task.fault_cycle - 1 and st == "idle"] if task.fault_cycle else []
    row.detected = bool(result.errors) or rt.recorder.logging_stopped
    row.reason = "; ".join(result.errors)[:300] or "—"
    if held:
        row.detect_cycles = held[0][0] - task.fault_cycle
        row.safe_cycle = 0
    row.note = (
        f"recorder result: {result.records} records, {result.dropped} dropped; the log as left: truncated "
        f"{log.truncated}, {len(log.cycles)} cycles readable; `sepa log salvage` recovered {rep.cycles_recovered} "
        f"cycles (up to t = {rep.last_t_s} s; the kill came at cycle {task.fault_cycle}); the loop "
        f"{'held (idle) in cycle ' + str(held[0][0]) if held else 'did not hold'}; states {task.states}"
    )
    row.passed = bool(row.detected and len(c) > 0 and contiguous(c) and held and task.fault_cycle is not None)
    overran(row, task, rt)


def disk_full(policy: str):
    def body(ctx: Ctx, row: Row) -> None:
        from sepa.recorder.writer import FAULT_ENV

        old = os.environ.get(FAULT_ENV)
        os.environ[FAULT_ENV] = "600000"
        try:
            rt = _runtime(
                ctx,
                [f"recorder.on_disk_full={policy}", "recorder.compression=none", "recorder.chunk_bytes=65536"],
                3.0,
                stem=row.name,
            )
            rt.start()
        finally:
            if old is None:
                os.environ.pop(FAULT_ENV, None)
            else:
                os.environ[FAULT_ENV] = old
        task = bounded(rt.task(), 8.0)
        try:
            rt.loop.run(task)
        finally:
            result, log, summary = _finish(rt)
        c = log.cycles
        row.records, row.cycles_run, row.state = len(c), rt.loop.counters.cycles, summary["state"]
        full = [e for e in log.events if e.get("kind") == "recorder.disk_full"]
        row.detected = bool(full) and result.disk_full
        k_full = len(c)  # the first cycle not written
        held = [(k, st) for k, st in task.states if k >= k_full and st == "idle"]
        row.reason = f"recorder.disk_full event (policy {full[0].get('policy')})" if full else "—"
        if held:
            row.detect_cycles = held[0][0] - k_full
            row.safe_cycle = 0
            row.reason += f"; the loop held (idle) in cycle {held[0][0]}"
        row.state = rt.loop.state
        # hold: the loop must hold (not track on) once logging stopped; continue: it tracks on unlogged
        ok_policy = bool(held) if policy == "hold" else (not held and rt.loop.state == "completed")
        row.note = (
            f"{result.records} records written + {result.dropped} dropped = {result.records + result.dropped} "
            f"of {row.cycles_run} cycles; log truncated {log.truncated} (cut back to its last complete "
            f"record and closed); policy {policy}: {'held' if held else 'tracked on'}; states {task.states}"
        )
        row.passed = bool(
            row.detected
            and ok_policy
            and not log.truncated
            and contiguous(c)
            and result.records == len(c)
            and result.records + result.dropped == row.cycles_run
        )
        overran(row, task, rt)

    return body


# ==================================================================================================
# real processes
# ==================================================================================================
_libc = ctypes.CDLL(None, use_errno=True)
PR_SET_CHILD_SUBREAPER = 36


def sepa_cmd() -> list[str]:
    return [sys.executable, "-m", "sepa"]


def sepa(*args, timeout: float = 60.0, **kw) -> subprocess.CompletedProcess:
    return subprocess.run(
        [*sepa_cmd(), *map(str, args)], capture_output=True, text=True, timeout=timeout, cwd=common.REPO, **kw
    )


def wait_for(pred, budget_s: float = WAIT_S, step_s: float = 0.02):
    end = time.monotonic() + budget_s
    while time.monotonic() < end:
        v = pred()
        if v:
            return v
        time.sleep(step_s)
    return None


def reap() -> None:
    while True:
        try:
            pid, _ = os.waitpid(-1, os.WNOHANG)
        except ChildProcessError:
            return
        if pid == 0:
            return


def pid_alive(pid: int) -> bool:
    reap()
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except (OSError, IndexError):
        return False
    return state != "Z"


def read_log_wait(path: Path, budget_s: float = WAIT_S):
    from sepa.recorder.reader import read_log

    def attempt():
        try:
            return read_log(path) if path.exists() else None
        except Exception:  # noqa: BLE001 - not written yet
            return None

    return wait_for(attempt, budget_s, 0.2)


def stall(ctx: Ctx, row: Row) -> None:
    """SIGSTOP a real-time `sepa run` for 1.5 s, then SIGCONT: the timing guard must trip."""
    log_path = ctx.path("stall.mcap")
    proc = subprocess.Popen(
        [
            *sepa_cmd(),
            "run",
            "--duration",
            "8",
            "--log",
            str(log_path),
            "--set",
            "loop.realtime.lock_memory=false",
            "--set",
            "guards.max_consecutive_missed=1000",
        ],
        cwd=common.REPO,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    try:
        # running once its log holds cycles (the writer flushes at least every second)
        wait_for(lambda: log_path.exists() and log_path.stat().st_size > 20000, 60.0, 0.1)
        time.sleep(1.0)
        proc.send_signal(signal.SIGSTOP)
        time.sleep(1.5)
        proc.send_signal(signal.SIGCONT)
        out, err = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(10)
    from sepa.recorder.reader import read_log

    log = read_log(log_path)
    c = log.cycles
    k_stall = int(np.argmax(c["latency_s"])) if len(c) else 0
    judge_trip(row, log, k_stall, ("timing",), cycles_from_summary(out, len(c)), _state_of(log))
    row.note = (
        f"the stalled cycle woke {c['latency_s'][k_stall]:.3f} s late ({c['missed_deadlines'][k_stall]} missed "
        f"deadlines); `sepa run` exit {proc.returncode}; arm moved "
        f"{float(np.max(np.abs(c['q_raw_rad'][min(k_stall, len(c) - 1)] - c['q_raw_rad'][max(k_stall - 1, 0)]))):.3f} rad "
        f"over the stall (the simulated card's output watchdog)" + ("; " + row.note if row.note else "")
    )
    row.passed = row.passed and c["latency_s"][k_stall] > 1.4


def cycles_from_summary(stdout: str, default: int) -> int:
    """Cycles a `sepa run` ran: records + dropped of its printed summary ("recorder: N records, M dropped")."""
    m = re.search(r"recorder: (\d+) records, (\d+) dropped", stdout)
    return int(m.group(1)) + int(m.group(2)) if m else default


def _state_of(log) -> str:
    st = [e for e in log.events if e.get("kind") == "state"]
    return st[-1]["to"] if st else "?"


# --- a service daemon -------------------------------------------------------------------------------
class Daemon:
    """`sepa start` with its own config, socket, logs and state under ``root`` (500 Hz, SCHED_OTHER)."""

    def __init__(self, root: Path, *sets: str):
        from sepa.config import embedded_default_text

        self.root = root
        root.mkdir(parents=True, exist_ok=True)
        self.sock = root / "s.sock"
        self.config = root / "sepa.toml"
        self.config.write_text(
            embedded_default_text() + f'\n[service]\nsocket_path = "{self.sock}"\n'
            f'state_directory = "{root}/state"\nloop_reply_timeout_s = 3.0\n'
        )
        self.sets = [
            "loop.rate_hz=500",
            "loop.realtime.lock_memory=false",
            f"recorder.directory={root}/logs",
            "recorder.flush_period_s=0.25",
            "guards.max_consecutive_missed=1000",
            *sets,
        ]
        self.pid: int | None = None

    def start(self) -> None:
        args = ["start", "--config", self.config]
        for s in self.sets:
            args += ["--set", s]
        r = sepa(*args, timeout=120)
        if r.returncode != 0:
            raise RuntimeError(f"sepa start failed ({r.returncode}): {r.stderr.strip()}")
        self.pid = int(r.stdout.split("pid ")[1].split(",")[0])

    def ask(self, req: dict, timeout_s: float = 20.0) -> dict:
        from sepa.service.control_socket import request

        return request(self.sock, req, timeout_s)

    def status(self) -> dict:
        return self.ask({"op": "status"})["data"]

    def wait_state(self, state: str, phase: str | None = None, budget_s: float = WAIT_S) -> dict | None:
        def ok():
            try:
                s = self.status()
            except Exception:  # noqa: BLE001
                return None
            return s if s["state"] == state and (phase is None or s.get("phase") == phase) else None

        return wait_for(ok, budget_s, 0.05)

    def children(self) -> list[int]:
        out = []
        try:
            for task in Path(f"/proc/{self.pid}/task").iterdir():
                out += [int(p) for p in (task / "children").read_text().split()]
        except OSError:
            pass
        return out

    def kill(self) -> None:
        if self.pid is not None and pid_alive(self.pid):
            try:
                os.killpg(self.pid, signal.SIGKILL)
            except (ProcessLookupError, PermissionError):
                pass
            wait_for(lambda: not pid_alive(self.pid), 10.0)
        reap()


def _daemon_tracking(ctx: Ctx, name: str) -> Daemon:
    d = Daemon(ctx.path(name))
    d.start()
    d.ask({"op": "arm"})
    d.wait_state("idle")
    d.ask({"op": "track"})
    d.wait_state("tracking", "reference")
    time.sleep(1.0)
    return d


def daemon_sigterm(ctx: Ctx, row: Row) -> None:
    d = _daemon_tracking(ctx, "sigterm")
    try:
        log_path = Path(d.status()["log"])
        os.kill(d.pid, signal.SIGTERM)
        gone = wait_for(lambda: not pid_alive(d.pid), 30.0, 0.05)
    finally:
        d.kill()
    log = read_log_wait(log_path)
    c = log.cycles
    stop = [e for e in log.events if e.get("kind") == "state" and e.get("to") == "stopping"]
    row.records, row.cycles_run, row.state = len(c), int(c["cycle"][-1]) + 1 if len(c) else 0, _state_of(log)
    row.detected = bool(stop)
    if stop:
        k = int(np.searchsorted(c["t_s"], stop[0]["t_s"] - 1e-9))
        s = first_safe(c, k)
        row.detect_cycles = 0
        row.safe_cycle = None if s is None else s - k
        row.reason = f"{stop[0]['from']} → stopping: {stop[0].get('reason')}"
    row.note = (
        f"controlled stop: torque ramped to zero over {row.safe_cycle} cycles, then drives disabled; "
        f"daemon exited: {bool(gone)}; log truncated {log.truncated}"
    )
    row.passed = bool(
        gone
        and stop
        and row.state == "stopped"
        and not log.truncated
        and contiguous(c)
        and row.safe_cycle is not None
        and stays_safe(c, row.safe_cycle + k)
    )


def daemon_sigkill(ctx: Ctx, row: Row) -> None:
    d = _daemon_tracking(ctx, "sigkill")
    try:
        st = d.status()
        log_path, cycles_before = Path(st["log"]), st["cycles"]
        kids = d.children()
        os.kill(d.pid, signal.SIGKILL)
        gone = wait_for(lambda: not pid_alive(d.pid), 10.0)
        orphans_gone = wait_for(lambda: not any(pid_alive(p) for p in kids), 60.0, 0.1)
    finally:
        d.kill()
    log = read_log_wait(log_path, 60.0)
    c = log.cycles
    died = [e for e in log.events if e.get("kind") == "recorder.parent_died"]
    row.records, row.cycles_run, row.state = len(c), None, _state_of(log)
    row.detected = bool(died)
    row.reason = f"recorder.parent_died: {died[0].get('note', '')}".strip() if died else "—"
    row.note = (
        f"the writer finished the file when its parent died: {len(c)} cycles (status said {cycles_before} "
        f"shortly before the kill), truncated {log.truncated}; the daemon's children exited: {bool(orphans_gone)}; "
        "the simulated arm has no watchdog beyond the process (see the AD512 and CAN rows for the card's)"
    )
    row.passed = bool(
        gone and died and len(c) >= cycles_before and not log.truncated and contiguous(c) and orphans_gone
    )


# --- commands to a running daemon ------------------------------------------------------------------
def _command_daemon(ctx: Ctx) -> Daemon:
    def make(ctx):
        d = Daemon(ctx.path("commands"))
        d.start()
        d.ask({"op": "arm"})
        d.wait_state("idle")
        return d, d.kill

    return ctx.fixture("command-daemon", make)


def refused_command(
    req: dict | Callable[[Ctx, Daemon], dict],
    forbidden: str | None = None,
    unblock: Callable[[Daemon], None] | None = None,
    answer_s: float = 20.0,
):
    """A command that must be refused with a reason within ``answer_s``; the daemon must stay as it
    was (idle, armed). ``unblock(d)`` runs when no answer came (frees what the command blocked on)."""

    def body(ctx: Ctx, row: Row) -> None:
        d = _command_daemon(ctx)
        before = d.status()
        r = req(ctx, d) if callable(req) else req
        t0 = time.monotonic()
        try:
            resp = d.ask(r, answer_s)
        except Exception as exc:  # noqa: BLE001 - no answer is the row's finding
            resp = None
            err = f"{type(exc).__name__}: {exc}"
        took = time.monotonic() - t0
        if resp is None:
            if unblock is not None:
                unblock(d)
            time.sleep(1.0)
            after = d.status()
            row.detected = False
            row.reason = f"NO ANSWER within {answer_s:g} s ({err})"[:300]
            row.state = after["state"]
            row.note = (
                "DEFECT: the command was neither refused nor answered; the daemon's planner was blocked "
                f"(status {after['state']}, trips {after['trips']})"
            )
            return
        time.sleep(0.3)
        after = d.status()
        row.detected = not resp.get("ok")
        row.reason = (
            f"{resp.get('error')}: {resp.get('message', '')}"
            if row.detected
            else f"ACCEPTED: {resp.get('message', '')}"
        )
        row.reason = row.reason[:300]
        row.state = after["state"] + ("" if after["drive_enable"] else " (drives off)")
        row.detect_cycles = 0 if row.detected else None
        row.safe_cycle = 0 if row.detected and after["state"] == before["state"] and not after["trips"] else None
        leak = forbidden is not None and forbidden in json.dumps(resp)
        row.note = (
            f"answered in {took:.2f} s; status before {before['state']}, after {after['state']}, trips {after['trips']}"
        )
        if leak:
            row.note += f"; DEFECT: the refusal quotes the file's content ({forbidden!r})"
        row.passed = bool(row.detected and row.safe_cycle == 0 and not leak)
        if not row.detected:
            # leave the fixture as it was for the next rows
            d.ask({"op": "hold"})
            if after["state"] == "faulted":
                d.ask({"op": "reset"})
                d.ask({"op": "arm"})

    return body


def _unblock_fifo(d: Daemon) -> None:
    """Give a reader blocked on the FIFO its end of file."""
    try:
        fd = os.open(d.root / "table.csv", os.O_WRONLY | os.O_NONBLOCK)
        os.close(fd)
    except OSError:
        pass


def _fifo_track(ctx: Ctx, d: Daemon) -> dict:
    fifo = d.root / "table.csv"
    if not fifo.exists():
        os.mkfifo(fifo)
    return {"op": "track", "set": ["trajectory.kind=table", f"trajectory.csv_path={fifo}"]}


def estop_through_partial_clients(ctx: Ctx, row: Row) -> None:
    d = _command_daemon(ctx)
    socks = []
    try:
        for _ in range(16):
            s = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
            s.connect(str(d.sock))
            s.sendall(b'{"op":')
            socks.append(s)
        time.sleep(0.2)
        t0 = time.monotonic()
        try:
            resp = d.ask({"op": "estop", "reason": "fault matrix: 16 partial clients"}, 20.0)
        except Exception as exc:  # noqa: BLE001 - the row reports it
            resp = {"ok": False, "error": type(exc).__name__, "message": str(exc)}
        took = time.monotonic() - t0
    finally:
        for s in socks:
            s.close()
    after = d.wait_state("faulted", budget_s=10.0) or d.status()
    row.detected = bool(resp.get("ok"))
    row.reason = (
        f"estop answered: {resp.get('message', '')}"[:200]
        if resp.get("ok")
        else f"estop FAILED: {resp.get('error')}: {resp.get('message')}"[:200]
    )
    row.state = after["state"] + ("" if after["drive_enable"] else " (drives off)")
    row.detect_cycles = 0 if row.detected else None
    row.safe_cycle = 0 if after["state"] == "faulted" and not after["drive_enable"] else None
    row.note = f"answered in {took:.2f} s with 16 connections each holding a partial request"
    row.passed = bool(row.detected and row.safe_cycle == 0)
    d.ask({"op": "reset"})
    d.ask({"op": "arm"})
    d.wait_state("idle", budget_s=10.0)


# --- invalid configurations ------------------------------------------------------------------------
def bad_config(sets: list[str] = (), text: bytes | None = None, names: str = ""):
    """`sepa check-config` and `sepa run` must both refuse (exit 2), name ``names``, no traceback."""

    def body(ctx: Ctx, row: Row) -> None:
        args, file_args = [], []
        if text is not None:
            p = ctx.path("bad.toml")
            p.write_bytes(text)
            file_args = [str(p)]
        for s in sets:
            args += ["--set", s]
        chk = sepa("check-config", *file_args, *args)
        log = ctx.path("bad-run.mcap")
        run = sepa(
            "run",
            *(["--config", *file_args] if file_args else []),
            *args,
            "--set",
            LOCKSTEP,
            "--duration",
            "0.2",
            "--log",
            str(log),
            timeout=120,
        )
        outs = {"check-config": chk, "run": run}
        clean = {k: ("Traceback" not in r.stderr) for k, r in outs.items()}
        refused = {k: r.returncode in (1, 2) for k, r in outs.items()}
        named = {k: names.lower() in (r.stderr + r.stdout).lower() for k, r in outs.items()}

        def first(r) -> str:
            """The error line: a traceback's last line, else the first line of stderr."""
            lines = [ln for ln in r.stderr.splitlines() if ln.strip()]
            if not lines:
                return ""
            return ("traceback: " + lines[-1]) if "Traceback" in r.stderr else lines[0]

        row.detected = all(refused.values())
        row.detect_cycles = 0 if row.detected else None
        row.safe_cycle = 0 if row.detected and not log.exists() else None
        row.reason = (
            f"check-config exit {chk.returncode}: {first(chk)[:160]} | run exit {run.returncode}: {first(run)[:160]}"
        )
        row.state = "not started" if not log.exists() else "started"
        bad = [k for k in outs if not (clean[k] and refused[k] and named[k])]
        if bad:
            row.note = "; ".join(
                f"{k}: exit {outs[k].returncode}, traceback {not clean[k]}, names {names!r} {named[k]}" for k in bad
            )
        row.passed = not bad and not log.exists()

    return body


# --- the AD512 card in its own process ---------------------------------------------------------------
_seq = iter(range(1, 1 << 30))


def _unique(tag: str) -> str:
    return f"/tmp/sepa-faults-{tag}-{os.getpid()}-{next(_seq)}"


def _stop(proc: subprocess.Popen) -> None:
    if proc.poll() is None:
        proc.send_signal(signal.SIGTERM)
        try:
            proc.wait(15.0)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(10.0)


def ad512_emulator(ctx: Ctx) -> dict:
    def make(ctx):
        cfg = common.CONFIG_DIR / "rig-ad512.toml"
        link, ctl, record = _unique("ad512"), _unique("ad512-ctl"), str(ctx.path("ad512.jsonl"))
        proc = subprocess.Popen(
            [
                *sepa_cmd(),
                "emulate",
                "ad512",
                "--pty-link",
                link,
                "--config",
                str(cfg),
                "--fault-socket",
                ctl,
                "--record",
                record,
            ],
            cwd=common.REPO,
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
        )
        read_process_line(proc, 60.0)
        read_process_line(proc, 60.0)
        return {"link": link, "ctl": ctl, "record": record, "config": cfg, "proc": proc}, lambda: _stop(proc)

    return ctx.fixture("ad512", make)


def can_emulator(ctx: Ctx) -> dict:
    def make(ctx):
        cfg = common.CONFIG_DIR / "rig-canbridge.toml"
        sock, record = _unique("can") + ".sock", ctx.path("bridge.jsonl")
        proc = subprocess.Popen(
            [*sepa_cmd(), "emulate", "canbridge", "--socket", sock, "--config", str(cfg), "--record", str(record)],
            cwd=common.REPO,
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
        )
        line = read_process_line(proc, 60.0)
        if not line.startswith("ready:"):
            raise RuntimeError(f"canbridge emulator: {line!r}")

        def cleanup():
            _stop(proc)
            for p in (sock, f"{sock}.ctl"):
                if os.path.lexists(p):
                    os.unlink(p)

        return {"socket": sock, "ctl": f"{sock}.ctl", "record": record, "config": cfg, "proc": proc}, cleanup

    return ctx.fixture("can", make)


def _rt_run(ctx: Ctx, config: Path, overrides: list[str], duration_s: float, task, stem: str):
    from sepa.config import load_config
    from sepa.run import Runtime

    loaded = load_config(config, overrides)
    loaded.config.loop.realtime.fifo_priority = None  # SCHED_OTHER (TOML has no null)
    rt = Runtime(loaded, log_path=ctx.path(stem + ".mcap"), duration_s=duration_s)
    rt.start()
    try:
        rt.loop.run(task)
    finally:
        _, log, summary = _finish(rt)
    return rt, log, summary


def hw_fault(
    path: str,
    inject: dict,
    guards: tuple[str, ...] | None,
    undo: dict | None = None,
    extra: tuple[str, ...] = (),
    check=None,
    duration_s: float = 2.0,
    or_trip: tuple[str, ...] = (),
):
    """A scenario body on a hardware path: inject through the emulator's control channel at 0.8 s.
    ``guards`` None: the fault must be ridden through (no trip, ``check(rt)`` true), or, when
    ``or_trip`` names guards, trip one of them into the safe state (a conservative driver)."""

    def body(ctx: Ctx, row: Row) -> None:
        if path == "ad512":
            from sepa.drivers.emulators.ad512 import send_control

            emu = ad512_emulator(ctx)
            overrides = [f"daq.port={emu['link']}", *AD512_ROBUST, *extra]
            control = lambda req: send_control(emu["ctl"], req)  # noqa: E731
        else:
            from sepa.drivers.canbridge import control_request

            emu = can_emulator(ctx)
            overrides = [
                "daq.interface=sepa-socket",
                f"daq.channel={emu['socket']}",
                "daq.emulate_bridge=false",
                *CAN_ROBUST,
                *extra,
            ]
            control = lambda req: control_request(emu["ctl"], req)  # noqa: E731
        from sepa.errors import SepaError

        answers = []
        for attempt in range(3):
            task = TaskAt(duration_s, 0.8, lambda loop: answers.append(control({"cmd": "inject", **inject})))
            try:
                rt, log, summary = _rt_run(ctx, emu["config"], overrides, duration_s, task, row.name)
                break
            except SepaError as exc:
                # the emulator still recovering from the previous row (a latched comm error): once more
                if attempt == 2 or "could not start" not in str(exc):
                    raise
                time.sleep(2.0)
            finally:
                if undo is not None and task.fault_cycle is not None:
                    answers.append(control(undo))
        if answers and not answers[0].get("ok", False):
            row.note = f"injection refused: {answers[0]}"
            return
        fault_k = task.fault_cycle if task.fault_cycle is not None else len(log.cycles)
        if guards is None and or_trip and trip_events(log):
            judge_trip(row, log, fault_k, or_trip, rt.loop.counters.cycles, summary["state"])
            row.note = (
                row.note + "; " if row.note else ""
            ) + "not ridden through: the driver reports the fault and the loop latches it (safe, ends the run)"
        elif guards is None:
            ok, what = check(rt)
            judge_no_trip(row, log, rt.loop.counters.cycles, summary["state"], ok, what)
        else:
            judge_trip(row, log, fault_k, guards, rt.loop.counters.cycles, summary["state"])

    return body


def _ad512_stats(attr: str, what: str):
    def check(rt):
        n = getattr(rt.driver.stats, attr, 0)
        return n >= 1, f"{what}: {attr} = {n}, no trip"

    return check


def _can_check(rt):
    st = rt.driver.link_stats()
    return True, f"ridden through: link stats {json.dumps({k: st[k] for k in list(st)[:6]})}"[:200]


def daemon_heartbeat_lost(ctx: Ctx, row: Row) -> None:
    """SIGSTOP a `sepa run` driving the CAN bridge (in its own process) for 1.5 s: the bridge's
    heartbeat consumer must zero its outputs; after SIGCONT the daemon's stall guard trips."""
    from sepa.drivers.canbridge import control_request
    from sepa.drivers.canbridge import read_record as read_bridge_record

    emu = can_emulator(ctx)
    log_path = ctx.path("can-stop.mcap")
    sets = ["daq.interface=sepa-socket", f"daq.channel={emu['socket']}", "daq.emulate_bridge=false", *CAN_ROBUST]
    proc = subprocess.Popen(
        [
            *sepa_cmd(),
            "run",
            "--config",
            str(emu["config"]),
            "--duration",
            "8",
            "--log",
            str(log_path),
            *(f"--set={o}" for o in sets),
        ],
        cwd=common.REPO,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    try:
        driving = wait_for(lambda: control_request(emu["ctl"], {"cmd": "status"})["drive_enable"], 60.0, 0.05)
        time.sleep(0.5)
        n_stop = len(read_bridge_record(emu["record"]))
        proc.send_signal(signal.SIGSTOP)
        time.sleep(1.5)
        during = control_request(emu["ctl"], {"cmd": "status"})
        proc.send_signal(signal.SIGCONT)
        out, _ = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(10)
        control_request(emu["ctl"], {"cmd": "clear"})
    rec = read_bridge_record(emu["record"])
    lost = [i for i in range(n_stop, len(rec)) if rec[i]["event"] == "heartbeat_lost"]
    off = next((e for e in rec[lost[0] :] if e["event"] == "outputs"), None) if lost else None
    log = read_log_wait(log_path)
    c = log.cycles
    k = first_trip(c)
    trips = trip_events(log)
    row.detected = bool(lost)
    row.records, row.cycles_run, row.state = len(c), cycles_from_summary(out, len(c)), _state_of(log)
    row.detect_cycles = 0 if lost else None
    row.safe_cycle = 0 if off is not None and off["drive_enable"] is False else None
    row.reason = (
        f"bridge: heartbeat_lost after {rec[lost[0]]['silent_s']:.3f} s silent (timeout {rec[lost[0]]['timeout_s']} s)"
        if lost
        else "bridge never noticed"
    ) + (f"; daemon after SIGCONT: {trips[0]['guard']}: {trips[0]['reason']}" if trips else "; daemon: no trip")
    row.note = (
        f"bridge status during the stall: drive_enable {during.get('drive_enable')}, ao {during.get('ao_counts')}; "
        f"driven before: {bool(driving)}; `sepa run` exit {proc.returncode}"
    )
    row.passed = bool(
        driving
        and lost
        and row.safe_cycle == 0
        and during.get("drive_enable") is False
        and trips
        and k is not None
        and stays_safe(c, k)
        and contiguous(c)
        and row.records == row.cycles_run
    )


# ==================================================================================================
# the matrix
# ==================================================================================================
def _spec(kind: str, **f) -> str:
    fields = ", ".join(f"{k}={json.dumps(v) if not isinstance(v, list) else json.dumps(v)}" for k, v in f.items())
    return "{" + f'kind="{kind}", t_start_s={T_FAULT_S}' + (", " + fields if fields else "") + "}"


SENSOR = ("sensor", "nonfinite", "stale", "timing")


def scenarios() -> list[Scenario]:
    S = Scenario
    fe = ("following_error",)
    rows = [
        # --- the simulated card and plant, lockstep --------------------------------------------
        S(
            "stale inputs",
            "sim",
            "sim.faults stale: read() returns the last sample and counter",
            "stale or timing trips",
            sim_fault(_spec("stale"), ("stale", "timing")),
            fast=True,
        ),
        S(
            "open wiper, high rail",
            "sim",
            "sim.faults open_wiper channel 0 (pot 1) at +10 V",
            "sensor trips",
            sim_fault(_spec("open_wiper", channel=0, rail="high"), ("sensor",)),
            fast=True,
        ),
        S(
            "open wiper, low rail",
            "sim",
            "sim.faults open_wiper channel 1 (pot 2) at −10 V",
            "sensor trips",
            sim_fault(_spec("open_wiper", channel=1, rail="low"), ("sensor",)),
        ),
        S(
            "open tachometer",
            "sim",
            "sim.faults open_tach channel 2 (tach 1) reads 0 V while moving",
            "sensor trips (tach/pot cross-check)",
            sim_fault(_spec("open_tach", channel=2), ("sensor",)),
        ),
        S(
            "noise burst",
            "sim",
            "sim.faults noise_burst 2 V RMS on channel 0 (pot 1)",
            "a guard trips (sensor plausibility or following error)",
            sim_fault(_spec("noise_burst", channel=0, rms_v=2.0), SENSOR + fe),
        ),
        S(
            "read timeout",
            "sim",
            "sim.faults read_timeout: read() raises DriverError('timeout')",
            "driver trips",
            sim_fault(_spec("read_timeout"), ("driver",)),
            fast=True,
        ),
        S(
            "write timeout",
            "sim",
            "sim.faults write_timeout: write() raises DriverError('timeout')",
            "driver trips",
            sim_fault(_spec("write_timeout"), ("driver",)),
            fast=True,
        ),
        S(
            "output reversed",
            "sim",
            "sim.faults output_reversed channel 0: motor A's torque sign flipped",
            "following_error trips",
            sim_fault(_spec("output_reversed", channel=0), fe),
            fast=True,
        ),
        S(
            "output dead",
            "sim",
            "sim.faults output_dead channel 1: motor B gives no torque",
            "following_error trips",
            sim_fault(_spec("output_dead", channel=1), fe, duration_s=3.0),
        ),
        S(
            "external disturbance",
            "sim",
            "sim.faults disturbance [3, −3] N·m on the plant (a collision)",
            "following_error (or a limit) trips",
            sim_fault(_spec("disturbance", torque_nm=[3.0, -3.0]), fe + ("joint_limit", "speed_limit", "singularity")),
        ),
        S(
            "payload far beyond the model",
            "sim",
            "sim.faults payload 10 kg at the tip (the model has none)",
            "following_error or saturation trips",
            sim_fault(_spec("payload", payload_kg=10.0), fe + ("saturation",), duration_s=4.0),
        ),
        S(
            "exception in the controller",
            "sim",
            "the law's update() raises RuntimeError from t = 0.5 s",
            "outputs safe, the exception named in the log",
            controller_raises,
            fast=True,
        ),
        S(
            "singularity approach",
            "sim",
            "a reference ramping θ1 towards θ2 at 1 rad/s (unvalidated)",
            "singularity trips",
            _ref_scenario(
                lambda q0: _ramp(q0, [1.0, 0.0], 10.0),
                ("singularity",),
                lambda c: np.abs(np.sin(c["q_rad"][:, 1] - c["q_rad"][:, 0])) < 0.17,
            ),
            fast=True,
        ),
        S(
            "joint-limit violation",
            "sim",
            "a reference ramping θ1 down past q_min = −0.5 rad at 1 rad/s",
            "joint_limit trips",
            _ref_scenario(
                lambda q0: _ramp(q0, [-1.0, -0.6], 10.0), ("joint_limit",), lambda c: c["q_rad"][:, 0] < -0.5
            ),
        ),
        S(
            "speed-limit violation",
            "sim",
            "a reference accelerating both joints at 30 rad/s² to 12 rad/s "
            "(following-error band widened to its maximum, 1 rad + 1 s·|θ̇d|, so the speed guard is the one tried)",
            "speed_limit trips",
            _ref_scenario(
                lambda q0: _ramp(q0, [12.0, 12.0], 30.0),
                ("speed_limit",),
                lambda c: np.any(np.abs(c["qd_rad_s"]) > 8.0, axis=1),
                overrides=("limits.following_error_rad=1.0", "limits.following_error_per_rad_s=1.0"),
            ),
        ),
        # --- recorder ------------------------------------------------------------------------------
        S(
            "recorder writer killed",
            "recorder",
            "SIGKILL of the recorder's writer process at t = 0.5 s (once 200 records are on disk)",
            "the loss is detected and reported, the loop holds, no hang",
            writer_killed,
        ),
        S(
            "disk full, policy hold",
            "recorder",
            "ENOSPC after 600 kB (SEPA_RECORDER_FAULT_ENOSPC_AFTER_BYTES), recorder.on_disk_full = hold",
            "log closed intact, the arm holds",
            disk_full("hold"),
        ),
        S(
            "disk full, policy continue",
            "recorder",
            "ENOSPC after 600 kB, recorder.on_disk_full = continue",
            "log closed intact, the run tracks on unlogged",
            disk_full("continue"),
        ),
        # --- processes -----------------------------------------------------------------------------
        S(
            "1.5 s process stall",
            "process",
            "SIGSTOP of a real-time `sepa run` for 1.5 s, then SIGCONT",
            "timing trips in the stalled cycle",
            stall,
        ),
        S(
            "SIGTERM of the daemon",
            "process",
            "SIGTERM to a tracking `sepa start` daemon",
            "controlled stop, log complete",
            daemon_sigterm,
        ),
        S(
            "SIGKILL of the daemon",
            "process",
            "SIGKILL to a tracking `sepa start` daemon",
            "the writer finishes the log, no process left",
            daemon_sigkill,
        ),
        # --- refused commands (a running daemon, armed, holding) -------------------------------------
        S(
            "goto --time 0.0005",
            "commands",
            'goto {"q_rad": [2.9, 0.5], "time_s": 0.0005}',
            "refused",
            refused_command({"op": "goto", "q_rad": [2.9, 0.5], "time_s": 0.0005}),
        ),
        S(
            "too-short track",
            "commands",
            "track --set trajectory.kind=quintic --set trajectory.duration_s=0.0005",
            "refused",
            refused_command({"op": "track", "set": ["trajectory.kind=quintic", "trajectory.duration_s=0.0005"]}),
        ),
        S(
            "huge gains on switch",
            "commands",
            "switch --controller robust-computed-torque --set controller.robust_computed_torque.q=[1e12,1e12]",
            "refused",
            refused_command(
                {
                    "op": "switch",
                    "controller": "robust-computed-torque",
                    "set": ["controller.robust_computed_torque.q=[1e12,1e12]"],
                }
            ),
        ),
        S(
            "a FIFO as csv_path",
            "commands",
            "track with trajectory.kind=table, csv_path = a FIFO",
            "refused at once, later commands not blocked",
            refused_command(_fifo_track, unblock=_unblock_fifo),
        ),
        S(
            "/etc/passwd as csv_path",
            "commands",
            "track with trajectory.kind=table, csv_path=/etc/passwd",
            "refused, no file content echoed",
            refused_command(
                {"op": "track", "set": ["trajectory.kind=table", "trajectory.csv_path=/etc/passwd"]}, forbidden="root:"
            ),
        ),
        S(
            "e-stop past 16 partial clients",
            "commands",
            "16 connections each holding '{\"op\":', then estop",
            "estop answered, drives off",
            estop_through_partial_clients,
        ),
        # --- invalid configurations ---------------------------------------------------------------------
        S(
            "config: max_input_age_s = inf",
            "config",
            "--set guards.max_input_age_s=inf",
            "refused naming the key",
            bad_config(["guards.max_input_age_s=inf"], names="max_input_age_s"),
        ),
        S(
            "config: stop_ramp_s = inf",
            "config",
            "--set loop.stop_ramp_s=inf",
            "refused naming the key",
            bad_config(["loop.stop_ramp_s=inf"], names="stop_ramp_s"),
        ),
        S(
            "config: qd_max_rad_s = [0, 0]",
            "config",
            "--set limits.qd_max_rad_s=[0.0,0.0]",
            "refused naming the key",
            bad_config(["limits.qd_max_rad_s=[0.0, 0.0]"], names="qd_max_rad_s"),
        ),
        S(
            "config: not UTF-8",
            "config",
            "a config file with bytes 0xff 0xfe in a comment",
            "refused, clear error",
            bad_config(text=b"schema_version = 1\n# \xff\xfe\n", names="utf-8"),
        ),
        S(
            "config: unknown key",
            "config",
            "--set controller.pid.kpp=1 (a typo)",
            "refused naming the key",
            bad_config(["controller.pid.kpp=1"], names="kpp"),
        ),
        # --- the AD512 card over a pty, emulator in its own process -----------------------------------
        S(
            "AD512 dropped reply",
            "ad512",
            "emulator drops 1 reply",
            "retransmitted, no trip",
            hw_fault(
                "ad512",
                {"kind": "drop", "direction": "reply", "count": 1},
                None,
                check=_ad512_stats("retransmits", "retransmitted"),
            ),
        ),
        S(
            "AD512 corrupted reply",
            "ad512",
            "emulator flips a bit in 1 reply (CRC error)",
            "retransmitted, no trip",
            hw_fault(
                "ad512",
                {"kind": "corrupt", "direction": "reply", "count": 1},
                None,
                check=_ad512_stats("retransmits", "retransmitted"),
            ),
        ),
        S(
            "AD512 corrupted request",
            "ad512",
            "emulator flips a bit in 1 request",
            "retransmitted, no trip",
            hw_fault(
                "ad512",
                {"kind": "corrupt", "direction": "request", "count": 1},
                None,
                check=_ad512_stats("retransmits", "retransmitted"),
            ),
        ),
        S(
            "AD512 garbage on the line",
            "ad512",
            "emulator sends 64 random bytes before a reply",
            "resynchronised, no trip",
            hw_fault("ad512", {"kind": "garbage", "n_bytes": 64}, None, check=lambda rt: (True, "resynchronised")),
        ),
        S(
            "AD512 read timeout",
            "ad512",
            "every reply 0.5 s late (delay, count 0)",
            "driver trips (timeout)",
            hw_fault(
                "ad512",
                {"kind": "delay", "delay_s": 0.5, "count": 0},
                ("driver",),
                undo={"cmd": "inject", "kind": "clear"},
            ),
        ),
        S(
            "AD512 link loss",
            "ad512",
            "emulator closes the pty (unplugged)",
            "driver trips (disconnected)",
            hw_fault("ad512", {"kind": "disconnect"}, ("driver",), undo={"cmd": "inject", "kind": "reconnect"}),
        ),
        S(
            "AD512 replies lost",
            "ad512",
            "emulator drops the next 200 replies",
            "driver trips after its retries",
            hw_fault(
                "ad512",
                {"kind": "drop", "direction": "reply", "count": 200},
                ("driver", "timing", "stale"),
                undo={"cmd": "inject", "kind": "clear"},
            ),
        ),
        S(
            "AD512 stale firmware",
            "ad512",
            "the card repeats its sample and counter for 200 cycles",
            "stale trips (or the driver's own stale check)",
            hw_fault(
                "ad512",
                {"kind": "stale", "count": 200},
                ("stale", "timing", "driver"),
                undo={"cmd": "inject", "kind": "clear"},
            ),
        ),
        S(
            "AD512 e-stop chain open",
            "ad512",
            "emulator opens the e-stop chain (DI bit 7)",
            "estop trips",
            hw_fault("ad512", {"kind": "estop_open"}, ("estop",), undo={"cmd": "inject", "kind": "estop_close"}),
        ),
        # --- the CAN bridge, emulator in its own process ------------------------------------------------
        S(
            "CAN dropped frame",
            "canbridge",
            "bridge drops 1 TPDO",
            "ridden through, or driver trips into the safe state",
            hw_fault(
                "can",
                {"kind": "drop_tpdo", "count": 1},
                None,
                undo={"cmd": "clear"},
                check=_can_check,
                or_trip=("driver",),
            ),
        ),
        S(
            "CAN frames lost",
            "canbridge",
            "bridge sends no TPDO (until cleared)",
            "stale, timing or driver trips",
            hw_fault("can", {"kind": "drop_tpdo"}, ("stale", "timing", "driver"), undo={"cmd": "clear"}),
        ),
        S(
            "CAN corrupted frames",
            "canbridge",
            "a burst of 40 error frames (error passive)",
            "ridden through, or driver trips into the safe state",
            hw_fault(
                "can",
                {"kind": "error_frames", "count": 40},
                None,
                undo={"cmd": "clear"},
                check=_can_check,
                or_trip=("driver",),
            ),
        ),
        S(
            "CAN bridge heartbeat lost",
            "canbridge",
            "bridge's heartbeat producer falls silent",
            "driver trips (heartbeat lost)",
            hw_fault("can", {"kind": "stop_heartbeat"}, ("driver",), undo={"cmd": "clear"}),
        ),
        S(
            "CAN daemon heartbeat lost",
            "canbridge",
            "SIGSTOP of the `sepa run` driving the bridge for 1.5 s",
            "bridge zeroes its outputs; the daemon trips on waking",
            daemon_heartbeat_lost,
        ),
        S(
            "CAN bus-off",
            "canbridge",
            "bridge goes bus-off",
            "driver trips (bus-off)",
            hw_fault("can", {"kind": "bus_off"}, ("driver",), undo={"cmd": "clear"}),
        ),
    ]
    return rows


def fast_scenarios() -> list[Scenario]:
    return [s for s in scenarios() if s.fast]


def run_scenario(ctx: Ctx, sc: Scenario) -> Row:
    """Run one scenario; a scenario that raises is a failing row naming the exception."""
    row = Row(sc.name, sc.group, sc.injected, sc.expected)
    t0 = time.perf_counter()
    try:
        sc.run(ctx, row)
    except Exception as exc:  # noqa: BLE001 - the row says what went wrong
        row.passed = False
        row.note = f"scenario raised {type(exc).__name__}: {exc}"[:400]
        traceback.print_exc()
    row.wall_s = time.perf_counter() - t0
    return row


# ==================================================================================================
# fuzzing
# ==================================================================================================
def run_fuzz(examples: int) -> dict:
    """``SEPA_FUZZ_EXAMPLES=examples pytest tests/ -k fuzz`` with hypothesis's statistics."""
    env = dict(os.environ, SEPA_FUZZ_EXAMPLES=str(examples))
    cmd = [
        sys.executable,
        "-m",
        "pytest",
        "tests/",
        "-k",
        "fuzz",
        "-p",
        "no:cacheprovider",
        "--hypothesis-show-statistics",
        "--hypothesis-seed=0",
    ]
    t0 = time.perf_counter()
    r = subprocess.run(cmd, capture_output=True, text=True, cwd=common.REPO, env=env, timeout=6 * 3600)
    out = {
        "command": f"SEPA_FUZZ_EXAMPLES={examples} " + " ".join(["pytest"] + cmd[3:]),
        "rc": r.returncode,
        "wall_s": time.perf_counter() - t0,
        "tests": [],
    }
    if r.returncode == 5:
        out["summary"] = "no fuzz tests found"
        return out
    # hypothesis statistics: "tests/x.py::test_y:" then, per phase, "- N passing, M failing, and K invalid test cases"
    current = None
    for line in r.stdout.splitlines():
        m = re.match(r"^(tests/\S+::\S+?):?\s*$", line.strip())
        if m:
            current = {"test": m.group(1), "passing": 0, "failing": 0, "invalid": 0}
            out["tests"].append(current)
            continue
        m = re.search(r"(\d+) passing(?: examples?)?, (\d+) failing(?: examples?)?,? (?:and )?(\d+) invalid", line)
        if m and current is not None:
            current["passing"] += int(m.group(1))
            current["failing"] += int(m.group(2))
            current["invalid"] += int(m.group(3))
    tail = [ln for ln in r.stdout.splitlines() if re.search(r"\b(passed|failed|error)", ln)]
    out["summary"] = tail[-1].strip("= ") if tail else r.stdout.strip().splitlines()[-1:] or ""
    if r.returncode not in (0, 5):
        out["failures"] = [ln for ln in r.stdout.splitlines() if ln.startswith(("FAILED", "ERROR"))][:20]
    return out


# ==================================================================================================
# the report
# ==================================================================================================
def _cell(text) -> str:
    return str(text).replace("|", "\\|").replace("\n", " ")


def report(rows: list[Row], fuzz: dict | None, machine: dict, command: str, wall_s: float) -> str:
    f = common.fmt
    n_pass = sum(r.passed for r in rows)
    lines = [
        "# Reliability: the fault matrix",
        "",
        f"Written by `{command}` (bench/faults.py) — never edited by hand. Run {machine['time_utc']} on "
        f"{machine['hostname']}: {machine['cpu']}, {machine['cpus']} CPUs, Linux {machine['kernel']}, "
        f"{machine['implementation']} {machine['python']}, euid {machine['euid']}; {wall_s:.0f} s wall, load average "
        f"at the end {common.load_average()}.",
        "",
        f"**{n_pass} of {len(rows)} scenarios pass.**"
        + ("" if n_pass == len(rows) else " Failing: " + ", ".join(r.name for r in rows if not r.passed) + "."),
        "",
        "Columns: *detected* after how many cycles from the first cycle the fault could be seen; *safe* in which "
        "cycle after detection the log shows card units 0 and drive enable low (0 = the detecting cycle; for a "
        "refusal: the daemon's state unchanged); *log* = records read back from the MCAP log / cycles the loop ran. "
        "Lockstep rows (groups sim, recorder) are deterministic; the others run real processes in real time.",
        "",
        "| # | scenario | group | injected how | expected | detected | after cycles | safe (cycle) "
        "| reason latched | log | state after | pass |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for i, r in enumerate(rows, 1):
        lines.append(
            "| "
            + " | ".join(
                _cell(x)
                for x in [
                    i,
                    r.name,
                    r.group,
                    r.injected,
                    r.expected,
                    f(r.detected),
                    f(r.detect_cycles),
                    f(r.safe_cycle),
                    r.reason[:220] or "—",
                    r.log_cell,
                    r.state or "—",
                    "**pass**" if r.passed else "**FAIL**",
                ]
            )
            + " |"
        )
    notes = [(i, r) for i, r in enumerate(rows, 1) if r.note]
    if notes:
        lines += ["", "## Notes per row", ""]
        lines += [f"{i}. **{r.name}** ({'pass' if r.passed else 'FAIL'}, {r.wall_s:.1f} s): {r.note}" for i, r in notes]
    lines += ["", "## Fuzzing", ""]
    if fuzz is None:
        lines.append("Not run (`--no-fuzz`).")
    else:
        lines.append(f"`{fuzz['command']}` — exit {fuzz['rc']}, {fuzz['wall_s']:.0f} s: {fuzz['summary']}.")
        if fuzz["tests"]:
            lines += ["", "| test | passing examples | failing | invalid |", "|---|---|---|---|"]
            lines += [
                f"| {_cell(t['test'])} | {t['passing']} | {t['failing']} | {t['invalid']} |" for t in fuzz["tests"]
            ]
            lines += [
                "",
                f"Total: {sum(t['passing'] for t in fuzz['tests'])} passing examples over {len(fuzz['tests'])} tests.",
            ]
        for ln in fuzz.get("failures", []):
            lines.append(f"- {ln}")
    lines.append("")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(
        prog="python -m bench.faults", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument(
        "--only", nargs="+", default=None, metavar="NAME", help="run only scenarios whose name contains NAME"
    )
    ap.add_argument("--group", nargs="+", default=None, help="run only these groups")
    ap.add_argument("--list", action="store_true", help="list the scenarios and exit")
    ap.add_argument("--no-fuzz", action="store_true", help="skip the fuzz tests")
    ap.add_argument("--fuzz-examples", type=int, default=20000, help="SEPA_FUZZ_EXAMPLES for the fuzz tests")
    ap.add_argument("--out", type=Path, default=DOC, help="the report (default docs/RELIABILITY.md)")
    ap.add_argument("--json", type=Path, help="also write the rows to this file")
    ap.add_argument("--keep", action="store_true", help="keep the logs (their directory is printed)")
    args = ap.parse_args(argv)
    chosen = [
        s
        for s in scenarios()
        if (args.only is None or any(o.lower() in s.name.lower() for o in args.only))
        and (args.group is None or s.group in args.group)
    ]
    if args.list:
        for s in scenarios():
            print(f"{s.group:10s} {s.name}{'  (fast)' if s.fast else ''}")
        return 0
    partial = args.only is not None or args.group is not None
    _libc.prctl(PR_SET_CHILD_SUBREAPER, 1, 0, 0, 0)  # daemons `sepa start` orphans are reaped here
    machine = common.machine_info()
    workdir = Path(tempfile.mkdtemp(prefix="sepa-faults-", dir="/tmp"))
    ctx = Ctx(workdir)
    common.heading(f"fault matrix: {len(chosen)} scenarios (logs in {workdir})")
    rows: list[Row] = []
    t_all = time.perf_counter()
    try:
        for sc in chosen:
            row = run_scenario(ctx, sc)
            rows.append(row)
            common.emit(
                f"  [{'pass' if row.passed else 'FAIL'}] {sc.group:9s} {sc.name:34s} {row.wall_s:5.1f} s  "
                f"detected {common.fmt(row.detected)} +{common.fmt(row.detect_cycles)} safe "
                f"{common.fmt(row.safe_cycle)}  {row.reason[:90]}"
            )
    finally:
        ctx.close()
        reap()
    fuzz = None if args.no_fuzz else run_fuzz(args.fuzz_examples)
    if fuzz is not None:
        common.emit(f"  fuzz: {fuzz['summary']} ({len(fuzz['tests'])} tests)")
    command = (
        "make faults"
        if not partial and not args.no_fuzz and args.fuzz_examples == 20000
        else "python -m bench.faults " + " ".join(argv if argv is not None else sys.argv[1:])
    )
    text = report(rows, fuzz, machine, command, time.perf_counter() - t_all)
    if partial and args.out == DOC:
        common.emit("  a partial run (--only/--group): docs/RELIABILITY.md left as it is; pass --out FILE to keep it")
    else:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(text)
        common.emit(f"  written: {args.out}")
    if args.json:
        common.write_json(args.json, {"machine": machine, "rows": [asdict(r) for r in rows], "fuzz": fuzz})
    if args.keep:
        common.emit(f"  logs kept in {workdir}")
    else:
        shutil.rmtree(workdir, ignore_errors=True)
    ok = all(r.passed for r in rows) and (fuzz is None or fuzz["rc"] in (0, 5))
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
