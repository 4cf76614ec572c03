"""`sepa run`: build the loop from a configuration, run the task in the foreground, summarise the log."""

from __future__ import annotations

import json
import os
import signal
import time
from dataclasses import dataclass
from datetime import datetime
from pathlib import Path

import numpy as np

from sepa.config import LoadedConfig, SepaConfig, resolved_json
from sepa.controllers import create_controller
from sepa.controllers.base import JointState, Reference
from sepa.drivers.base import DriverError
from sepa.drivers.registry import BackendUnavailable, create_driver
from sepa.errors import SepaError, UsageError
from sepa.guards import Guards
from sepa.loop import ActiveReference, ControlLoop, LoopParts, RunTask
from sepa.motion import MotionContext, MotionRefused, shortest_move, validate_motion
from sepa.output_stage import OutputStage
from sepa.realtime import RealtimeReport, release_control_thread, setup_control_thread
from sepa.recorder import Recorder
from sepa.signals import SignalConditioner
from sepa.trajectories import TrajectoryLimits, build_trajectory, fmt_q

#: the event a started runtime records just before its first cycle (see Runtime.start)
STARTUP_EVENT = "startup"


def process_age_s() -> float | None:
    """Seconds since this process started (its fork), from ``/proc/self/stat``'s start time, which
    counts clock ticks (``SC_CLK_TCK``, 100 Hz here: a 10 ms resolution); None where that is unreadable."""
    try:
        with open("/proc/self/stat", "rb") as f:
            stat = f.read()
        start_ticks = int(stat[stat.rindex(b")") + 2 :].split()[19])  # field 22, after the command name
        return time.clock_gettime(time.CLOCK_BOOTTIME) - start_ticks / os.sysconf("SC_CLK_TCK")
    except (OSError, ValueError, IndexError):
        return None


#: above this measured speed (rad/s, any joint) an approach starts from the arm's motion, below it from
#: rest (the unpowered arm's tachometer noise is ≈ 0.2 rad/s RMS on the rig)
APPROACH_FROM_MOTION_RAD_S = 0.5


def trajectory_limits(cfg: SepaConfig, output: OutputStage) -> TrajectoryLimits:
    lim = cfg.limits
    torque = lim.torque_limit_nm if lim.torque_limit_nm is not None else list(output.peak_torque_nm)
    return TrajectoryLimits(
        q_min_rad=list(lim.q_min_rad),
        q_max_rad=list(lim.q_max_rad),
        qd_max_rad_s=list(lim.qd_max_rad_s),
        qdd_max_rad_s2=list(lim.qdd_max_rad_s2),
        singularity_margin=lim.plan_singularity_margin,
        torque_limit_nm=torque,
    )


def open_driver(cfg: SepaConfig):
    """The DAQ driver ``daq.backend`` names, built from the configuration (not opened yet: Runtime.start
    opens it). A configuration the device cannot take is a UsageError naming ``daq``; any other
    failure a SepaError naming the backend."""
    try:
        return create_driver(
            cfg.daq.backend, daq=cfg.daq, sim=cfg.sim, plant=cfg.plant_model(), rate_hz=cfg.loop.rate_hz
        )
    except BackendUnavailable as exc:
        raise UsageError(str(exc)) from None
    except DriverError as exc:
        if exc.kind == "config":
            raise UsageError(f"daq: {exc.message}") from None
        raise SepaError(f"daq.backend {cfg.daq.backend!r}: {exc}") from None


def build_runtime(
    loaded: LoadedConfig,
    *,
    log_path: Path | None = None,
    duration_s: float | None = None,
    driver=None,
    controller=None,
    reference=None,
) -> "Runtime":
    """The one way a runtime is built (`sepa run`, the service, calibration, the tests): from the
    configuration, with an already-open ``driver``, a ready ``controller`` or another ``reference``
    (a trajectory, validated like the configured one) where the caller has them."""
    return Runtime(loaded, log_path, duration_s, driver=driver, controller=controller, reference=reference)


def default_log_path(cfg: SepaConfig) -> Path:
    """``<recorder.directory>/run-<local time>.mcap``, with a suffix if that name is taken."""
    stamp = datetime.now().strftime("%Y%m%d-%H%M%S")
    directory = Path(cfg.recorder.directory)
    path, n = directory / f"run-{stamp}.mcap", 1
    while path.exists():
        path, n = directory / f"run-{stamp}-{n}.mcap", n + 1
    return path


@dataclass
class RunResult:
    summary: dict
    warnings: list[str]


class Runtime:
    """One configured loop with its driver and recorder: ``start()`` → ``loop.run(task)`` → ``finish()``.

    Used by `sepa run` (with a RunTask) and by the service (with its supervisor task). Building
    validates everything that can be checked before anything moves; ``start()`` opens the driver
    and the log; ``finish()`` always leaves the outputs safe, the driver closed and the log complete.
    """

    def __init__(
        self,
        loaded: LoadedConfig,
        log_path: Path | None = None,
        duration_s: float | None = None,
        *,
        driver=None,
        controller=None,
        reference=None,
    ):
        """``driver``, ``controller``, ``reference``: use these (an open driver whose session carries on,
        a ready law, a trajectory) instead of building them from the configuration; see build_runtime."""
        #: start-up phases for the ``startup`` event: (name, perf_counter s) marks
        self._marks: list[tuple[str, float]] = [("build", time.perf_counter())]
        self._age_at_build_s = process_age_s()
        cfg = self.cfg = loaded.config
        self.loaded = loaded
        self.duration_s = duration_s if duration_s is not None else cfg.loop.duration_s
        self.rate_hz = rate = cfg.loop.rate_hz
        self.lockstep = cfg.sim.time_base == "lockstep"
        if self.lockstep and cfg.daq.backend != "sim":
            raise UsageError(f"lockstep time needs daq.backend = 'sim' (got {cfg.daq.backend!r})")
        self.warnings: list[str] = []
        self.estimate = cfg.estimate()
        self.output = OutputStage(cfg.output, self.estimate)
        self.limits = trajectory_limits(cfg, self.output)
        self.motion = MotionContext(self.estimate, self.limits, rate)
        self.trajectory = reference if reference is not None else build_trajectory(cfg.trajectory)
        self.validate(self.trajectory, self.duration_s)
        self.controller = controller if controller is not None else self.make_controller(cfg.controller)
        self.signals = SignalConditioner(cfg.signals, rate)
        self.guards = Guards(cfg.limits, cfg.guards, self.estimate.singularity_measure, rate)
        self.driver = driver if driver is not None else open_driver(cfg)
        # absolute, so a relative --log is relative to the working directory, not recorder.directory
        self.log_path = (Path(log_path) if log_path else default_log_path(cfg)).absolute()
        metadata = {
            "config_source": loaded.source,
            "overrides": json.dumps(loaded.overrides),
            "controller": cfg.controller.name,
            "trajectory": self.trajectory.describe(),
            "robot": cfg.robot.kind,
            "daq_backend": cfg.daq.backend,
            "sepa.config": {"json": resolved_json(cfg)},
        }
        config_name = "default.toml" if loaded.source.startswith("<") else Path(loaded.source).name
        self.recorder = Recorder(
            cfg.recorder,
            self.log_path,
            lockstep=self.lockstep,
            metadata=metadata,
            config_text=loaded.text,
            config_name=config_name,
            rate_hz=rate,
        )
        parts = LoopParts(
            driver=self.driver,
            signals=self.signals,
            controller=self.controller,
            output=self.output,
            guards=self.guards,
            recorder=self.recorder,
            rate_hz=rate,
            lockstep=self.lockstep,
            read_timeout_s=cfg.daq.read_timeout_s,
            write_timeout_s=cfg.daq.write_timeout_s,
            stop_ramp_s=cfg.loop.stop_ramp_s,
        )
        self.loop = ControlLoop(parts, ActiveReference(self.trajectory, 0.0, self.trajectory.describe()))
        self._rt: RealtimeReport | None = None
        self._started = False
        #: the planned move to the reference's start (set by start() when the arm is elsewhere)
        self.approach = None
        self._marks.append(("built", time.perf_counter()))

    def validate(self, trajectory, duration_s: float) -> None:
        """Refuse (MotionRefused, a SepaError naming time and reason) a reference the arm must not follow."""
        validate_motion(self.motion, trajectory, duration_s)

    def make_controller(self, params):
        """A new controller from validated parameters, on the configured estimate."""
        return create_controller(params.name, params, self.estimate, self.rate_hz)

    def start(self, plan_start: bool = True) -> None:
        """Open the log and the driver, take a first sample, start the controller bumplessly.

        ``plan_start``: check the measured arm against the trajectory's start and plan an approach
        (or refuse) — what `sepa run` does; the service, which never runs the configured trajectory
        on its own, starts disarmed instead."""
        self.log_path.parent.mkdir(parents=True, exist_ok=True)
        self._marks.append(("start", time.perf_counter()))
        self.recorder.start()
        self._marks.append(("recorder", time.perf_counter()))
        self._started = True
        try:
            self.driver.open()
            for w in getattr(self.driver, "warnings", None) or ():
                self.warnings.append(w)
                self.recorder.put_event(0.0, "warning", message=w)
            link_check = getattr(self.driver, "link_check", None)
            if link_check:
                self.recorder.put_event(0.0, "link_check", **link_check)
            first = self.driver.read(self.cfg.daq.read_timeout_s)
            self._marks.append(("driver", time.perf_counter()))
            self.signals.reset(first.volts)
            q_meas, qd_meas = self.signals.current()
            self.loop.pending_sample = first  # cycle 0 conditions it: reading again would skip a sample
            self.approach = self._plan_start(q_meas, qd_meas) if plan_start else None
            first_motion = self.approach if self.approach is not None else self.trajectory
            q0, qd0, qdd0 = first_motion.sample(0.0)
            if self.approach is None and plan_start:  # the service follows no configured reference on its own
                self.controller.prepare(self.trajectory.sample, 0.0, self.duration_s, self.rate_hz)
            self.controller.reset(0.0, JointState(q_meas, qd_meas), Reference(q0, qd0, qdd0, 0.0), None)
            self._marks.append(("motion", time.perf_counter()))
            if not self.lockstep:
                rtp = self.cfg.loop.realtime
                self._rt = setup_control_thread(rtp.fifo_priority, rtp.lock_memory, rtp.cpus)
                self._marks.append(("realtime", time.perf_counter()))
                for w in self._rt.warnings:
                    self.warnings.append(w)
                    self.recorder.put_event(0.0, "warning", message=w)
            self._record_startup()
        except DriverError as exc:
            self.finish()
            raise SepaError(f"daq.backend {self.cfg.daq.backend!r} could not start: {exc}") from None
        except BaseException:
            self.finish()
            raise

    def _record_startup(self) -> None:
        """The ``startup`` event: the wall time (ns since the epoch) at which this runtime is ready, its
        first cycle next (lockstep: at once; real time: one period later); the process's age then and
        when this runtime began to be built (s, 10 ms resolution: before it, the interpreter's start,
        the imports and the configuration); and ``phases_s``, how long each step since took, s:
        ``build`` (the runtime built), ``between`` (built → ``start()``), ``recorder`` (ring and log
        open), ``driver`` (opened, first sample read), ``motion`` (start check, approach plan,
        controller reset), ``realtime`` (SCHED_FIFO, mlockall; real time only), ``event``.
        `make bench` measures `sepa run`'s start-up from it."""
        now = time.perf_counter()
        marks = self._marks + [("event", now)]
        names = {"built": "build", "start": "between"}
        phases = {names.get(name, name): t - marks[i - 1][1] for i, (name, t) in enumerate(marks) if i > 0}
        self.recorder.put_event(
            0.0,
            STARTUP_EVENT,
            wall_time_ns=time.time_ns(),
            process_age_s=process_age_s(),
            process_age_at_build_s=self._age_at_build_s,
            phases_s=phases,
            pid=os.getpid(),
        )

    def _plan_start(self, q_meas, qd_meas):
        """Every motion starts from the measured arm: compare it (drives off, the start-up sample) with
        the reference's start; beyond ``trajectory.start_tolerance_rad`` plan and validate an approach
        move to it (returned, and made the loop's first reference), or refuse when
        ``trajectory.approach`` is false. Returns None when the arm is at the start."""
        tp = self.cfg.trajectory
        start = np.asarray(self.trajectory.start(), dtype=float)
        q = np.asarray(q_meas, dtype=float)
        error = start - q
        offset = float(np.max(np.abs(error)))
        self.recorder.put_event(
            0.0,
            "start_check",
            measured_q_rad=q.tolist(),
            measured_qd_rad_s=list(map(float, qd_meas)),
            start_q_rad=start.tolist(),
            error_rad=error.tolist(),
            tolerance_rad=tp.start_tolerance_rad,
            approach=tp.approach,
        )
        if offset <= tp.start_tolerance_rad:
            return None
        where = (
            f"the arm is at {fmt_q(q)} rad, {offset:.4f} rad from the reference's start {fmt_q(start)} rad "
            f"(more than trajectory.start_tolerance_rad = {tp.start_tolerance_rad:g})"
        )
        if not tp.approach:
            raise SepaError(
                f"refused before motion: {where}; trajectory.approach is false (--no-approach): "
                "move the arm there, or run without --no-approach for a planned approach"
            )
        qd = np.asarray(qd_meas, dtype=float)
        v0 = qd if float(np.max(np.abs(qd))) > APPROACH_FROM_MOTION_RAD_S else None
        svc = self.cfg.service
        try:
            move = shortest_move(
                self.motion,
                q,
                start,
                svc.approach_speed_fraction,
                svc.approach_min_duration_s,
                v0,
            )
        except MotionRefused as exc:
            raise SepaError(f"refused before motion: {where}, and the approach to it is refused: {exc}") from None
        name = f"approach to {self.trajectory.describe()}"
        self.loop.reference = ActiveReference(move, 0.0, name)
        return move

    def task(self) -> RunTask:
        """The foreground task of `sepa run` for this runtime (after ``start()``: with its approach)."""
        if self.approach is None:
            return RunTask(self.duration_s)
        return RunTask(self.duration_s, self.approach, self.trajectory, self.trajectory.describe())

    def finish(self):
        """Safe outputs, driver closed, real-time released, log closed. Returns the RecorderResult."""
        if self._started:
            self.recorder.put_event(
                self.loop.counters.cycles * self.loop.period_s, "driver_stats", **self.loop.driver_stats()
            )
        try:
            self.driver.safe()
        finally:
            self.driver.close()
            if self._rt is not None:
                release_control_thread(self._rt)
                self._rt = None
        result = self.recorder.close() if self._started else None
        if result is not None:
            self.warnings.extend(f"recorder: {err}" for err in result.errors)
        return result

    def summary(self, result) -> dict:
        """The run summary computed from the log the recorder wrote."""
        from sepa.recorder.reader import read_log  # after the run: the reader (and mcap's) stay off the start-up
        from sepa.summary import SUMMARY_FIELDS, summarize

        log = read_log(result.parts, columns=SUMMARY_FIELDS, records=False)  # only what it reads
        self.warnings.extend(log.warnings)
        return summarize(
            log,
            [str(p) for p in result.parts],
            self.rate_hz,
            self.trajectory.steps(),
            self.trajectory.start(),
            result.dropped,
        )


def run_task(
    loaded: LoadedConfig, log_path: Path | None = None, duration_s: float | None = None, install_sigint: bool = False
) -> RunResult:
    """Run the configured task once, in the foreground; return the summary computed from the log."""
    rt = build_runtime(loaded, log_path=log_path, duration_s=duration_s)
    old_handler = None
    rt.start()
    try:
        if install_sigint:
            old_handler = signal.signal(signal.SIGINT, lambda *_: rt.loop.request_stop("interrupted (SIGINT)"))
        rt.loop.run(rt.task())
    finally:
        if old_handler is not None:
            signal.signal(signal.SIGINT, old_handler)
        result = rt.finish()
    return RunResult(summary=rt.summary(result), warnings=rt.warnings)
