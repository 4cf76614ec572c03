"""`sepa run`: build the loop from a configuration, run the task in the foreground, summarise the log."""

from __future__ import annotations

import json
import signal
from dataclasses import dataclass
from datetime import datetime
from pathlib import Path


from daemon.config import LoadedConfig, SepaConfig, resolved_json
from daemon.controllers import create_controller
from daemon.controllers.base import JointState, Reference
from daemon.errors import SepaError, UsageError
from daemon.guards import Guards
from daemon.loop import ActiveReference, ControlLoop, LoopParts, RunTask
from daemon.output_stage import OutputStage
from daemon.realtime import release_control_thread, setup_control_thread
from daemon.recorder import Recorder
from daemon.recorder.reader import read_log
from daemon.signals import SignalConditioner
from daemon.summary import summarize
from daemon.trajectories import TrajectoryLimits, TrajectoryRefused, build_trajectory, validate_trajectory
from drivers.registry import BackendUnavailable, create_driver


def trajectory_limits(cfg: SepaConfig, output: OutputStage) -> TrajectoryLimits:
    lim = cfg.limits
    torque = lim.torque_limit_nm if lim.torque_limit_nm is not None else list(output.peak_torque_nm)
    return TrajectoryLimits(
        q_min_rad=list(lim.q_min_rad), q_max_rad=list(lim.q_max_rad), qd_max_rad_s=list(lim.qd_max_rad_s),
        qdd_max_rad_s2=list(lim.qdd_max_rad_s2), singularity_margin=lim.plan_singularity_margin,
        torque_limit_nm=torque,
    )


def default_log_path(cfg: SepaConfig) -> Path:
    stamp = datetime.now().strftime("%Y%m%d-%H%M%S")
    return Path(cfg.recorder.directory) / f"run-{stamp}.mcap"


@dataclass
class RunResult:
    summary: dict
    warnings: list[str]


def run_task(loaded: LoadedConfig, log_path: Path | None = None, duration_s: float | None = None,
             install_sigint: bool = False) -> RunResult:
    """Run the configured task once, in the foreground; return the summary computed from the log."""
    cfg = loaded.config
    duration = duration_s if duration_s is not None else cfg.loop.duration_s
    rate = cfg.loop.rate_hz
    lockstep = cfg.sim.time_base == "lockstep"
    if lockstep and cfg.daq.backend != "sim":
        raise UsageError(f"lockstep time needs daq.backend = 'sim' (got {cfg.daq.backend!r})")
    warnings: list[str] = []

    plant = cfg.plant_model()
    estimate = cfg.estimate()
    output = OutputStage(cfg.output, estimate)
    trajectory = build_trajectory(cfg.trajectory)
    try:
        validate_trajectory(trajectory, estimate, trajectory_limits(cfg, output), duration, 1.0 / rate)
    except TrajectoryRefused as exc:
        raise SepaError(f"trajectory refused before motion: {exc}") from None
    controller = create_controller(cfg.controller.name, cfg.controller, estimate, rate)
    signals = SignalConditioner(cfg.signals, rate)
    guards = Guards(cfg.limits, cfg.guards, estimate.singularity_measure, rate)
    try:
        driver = create_driver(cfg.daq.backend, daq=cfg.daq, sim=cfg.sim, plant=plant, rate_hz=rate)
    except BackendUnavailable as exc:
        raise UsageError(str(exc)) from None

    log_path = Path(log_path) if log_path else default_log_path(cfg)
    log_path.parent.mkdir(parents=True, exist_ok=True)
    metadata = {
        "config_source": loaded.source, "overrides": json.dumps(loaded.overrides),
        "controller": cfg.controller.name, "trajectory": trajectory.describe(), "robot": cfg.robot.kind,
        "daq_backend": cfg.daq.backend,
        "sepa.config": {"json": resolved_json(cfg)},
    }
    config_name = "default.toml" if loaded.source.startswith("<") else Path(loaded.source).name
    recorder = Recorder(cfg.recorder, log_path, lockstep=lockstep, metadata=metadata,
                        config_text=loaded.text, config_name=config_name, rate_hz=rate)
    recorder.start()
    parts = LoopParts(driver=driver, signals=signals, controller=controller, output=output, guards=guards,
                      recorder=recorder, rate_hz=rate, lockstep=lockstep, read_timeout_s=cfg.daq.read_timeout_s,
                      write_timeout_s=cfg.daq.write_timeout_s, stop_ramp_s=cfg.loop.stop_ramp_s)
    loop = ControlLoop(parts, ActiveReference(trajectory, 0.0, trajectory.describe()))

    rt = None
    old_handler = None
    try:
        driver.open()
        first = driver.read(cfg.daq.read_timeout_s)
        signals.reset(first.volts)
        sig = signals.process(0.0, first.volts, first.sample_counter)
        q0, qd0, qdd0 = trajectory.sample(0.0)
        controller.prepare(trajectory.sample, 0.0, duration, rate)
        controller.reset(0.0, JointState(sig.q, sig.qd), Reference(q0, qd0, qdd0, 0.0), None)
        if not lockstep:
            rtp = cfg.loop.realtime
            rt = setup_control_thread(rtp.fifo_priority, rtp.lock_memory, rtp.cpus)
            for w in rt.warnings:
                warnings.append(w)
                recorder.put_event(0.0, "warning", message=w)
        if install_sigint:
            old_handler = signal.signal(signal.SIGINT, lambda *_: loop.request_stop("interrupted (SIGINT)"))
        loop.run(RunTask(duration))
    except BaseException:
        driver.safe()
        raise
    finally:
        if old_handler is not None:
            signal.signal(signal.SIGINT, old_handler)
        if rt is not None:
            release_control_thread(rt)
        try:
            driver.safe()
        finally:
            driver.close()
        result = recorder.close()
    for err in result.errors:
        warnings.append(f"recorder: {err}")
    log = read_log(result.parts)
    warnings.extend(log.warnings)
    steps = trajectory.steps()
    summary = summarize(log, [str(p) for p in result.parts], rate, steps, trajectory.start(), result.dropped)
    return RunResult(summary=summary, warnings=warnings)
