"""The safety envelope has no holes: every way the arm could be moved unsafely is refused or trips.

Each case of the safety issue, end to end through the real loop, the simulated rig (seeded,
lockstep, or real time on a simulated clock where a stall must happen) and the real recorder:

- a run starts from the measured arm (an approach move, or a refusal with ``approach = false``);
- a reversed or dead output trips the following-error guard;
- a motion too short for the loop is refused, and a reference that jumps trips the loop itself;
- a switch presets the new law with what the outputs can deliver, and is refused when it would bump;
- a stalled process trips ``timing``, and the card's output watchdog stops the arm meanwhile;
- the potentiometer speed uses the samples' own times, so jitter is not a sensor fault.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from _loop_helpers import (
    SnapshotTask,
    build_runtime,
    finish,
    first_set,
    guard_bit,
    run_loop,
    sim_driver_like,
    use_driver,
)

from sepa.config import load_config
from sepa.controllers import create_controller
from sepa.drivers.sim import SimDriver
from sepa.errors import SepaError
from sepa.loop import ActiveReference, RunTask, SwitchRefused
from sepa.recorder.reader import read_log
from sepa.run import Runtime, run_task
from sepa.states import STATE_CODES
from sepa.trajectories import Trajectory, TrajectoryRefused, quintic_between

TRACKING = STATE_CODES["tracking"]
FAULTED = STATE_CODES["faulted"]


def _faults(*specs: str) -> str:
    return "sim.faults=[" + ", ".join(specs) + "]"


def _trip(run, guard: str) -> int:
    """Index of the cycle the guard tripped in; asserts it was the first guard to trip."""
    c = run.cycles
    i = first_set(c["guard_mask"], guard_bit(guard))
    assert i is not None, f"{guard} never tripped: {run.summary['trips']}"
    assert int(np.nonzero(c["guard_mask"])[0][0]) == i, run.summary["trips"]
    assert c["drive_enable"][i] == 0 and np.all(c["card_units"][i] == 0.0)
    return i


# --- every motion starts where the arm is ---------------------------------------------------------
def test_a_run_from_elsewhere_approaches_the_start_first_and_reports_it_apart(tmp_path):
    # the arm rests 0.3 rad from the medium sine's start (π/4, 3π/4)
    run = run_loop(tmp_path, overrides=["sim.initial_q_rad=[1.05, 2.2]"], duration_s=1.0)
    s, c, ev = run.summary, run.cycles, run.log.events
    assert s["state"] == "completed" and s["trips"] == []
    (check,) = [e for e in ev if e["kind"] == "start_check"]
    assert check["error_rad"] == pytest.approx([math.pi / 4 - 1.05, 3 * math.pi / 4 - 2.2], abs=0.01)
    motions = [e for e in ev if e["kind"] == "motion"]
    assert [m["phase"] for m in motions] == ["approach", "reference"]
    approach, reference = motions
    assert approach["t0_s"] == 0.0 and approach["duration_s"] > 0.1
    # the trajectory's time starts when the approach has arrived
    t_ref0 = reference["t0_s"]
    assert t_ref0 == pytest.approx(approach["duration_s"], abs=1.5 / run.rt.rate_hz)
    k0 = int(np.searchsorted(c["t_s"], t_ref0 - 1e-9))
    assert c["ref_t_s"][k0] == pytest.approx(0.0, abs=1e-12)
    assert c["q_ref_rad"][k0] == pytest.approx([math.pi / 4, 3 * math.pi / 4], abs=1e-9)
    # the first cycle's reference is where the arm is: no step, no saturation
    assert c["q_ref_rad"][0] == pytest.approx([1.05, 2.2], abs=0.01)
    assert np.all(c["saturation_mask"] == 0)
    # the approach is reported beside the tracking figures, which cover the trajectory only
    ap = s["approach"]
    assert ap["cycles"] == k0 and ap["duration_s"] == approach["duration_s"]
    tracked = c[(c["state"] == TRACKING) & (c["t_s"] >= t_ref0 - 1e-9)]
    assert s["joints"][0]["max_error_rad"] == pytest.approx(float(np.max(np.abs(tracked["error_rad"][:, 0]))))
    assert len(tracked) == round(1.0 * run.rt.rate_hz) + 1


def test_a_run_at_the_start_has_no_approach(tmp_path):
    run = run_loop(tmp_path, duration_s=0.3)
    assert run.summary["approach"] is None
    assert [m["phase"] for m in run.log.events_of("motion")] == ["reference"]


def test_no_approach_refuses_naming_the_error_and_keeps_the_log(tmp_path):
    rt = build_runtime(tmp_path, overrides=["sim.initial_q_rad=[1.05, 2.2]", "trajectory.approach=false"])
    with pytest.raises(SepaError, match=r"0\.26\d\d rad from the reference's start .*--no-approach"):
        rt.start()
    log = read_log(rt.log_path)
    assert len(log.cycles) == 0 and log.events_of("start_check")[0]["approach"] is False
    assert rt.driver.actuator.drive_enable is False


def test_sepa_run_no_approach_flag_refuses_with_exit_status_1(tmp_path):
    loaded = load_config(
        None,
        [
            "sim.time_base=lockstep",
            "sim.initial_q_rad=[1.05, 2.2]",
            "trajectory.approach=false",
            f"recorder.directory={tmp_path}",
        ],
    )
    with pytest.raises(SepaError, match="refused before motion"):
        run_task(loaded, duration_s=0.2)


# --- following error ---------------------------------------------------------------------------
T_FAULT_S = 0.5


@pytest.mark.parametrize("kind", ["output_reversed", "output_dead"])
@pytest.mark.parametrize("channel", [0, 1])
def test_a_reversed_or_dead_output_trips_the_following_error_guard(tmp_path, kind, channel):
    run = run_loop(
        tmp_path,
        overrides=[_faults(f'{{kind="{kind}", t_start_s={T_FAULT_S}, channel={channel}}}')],
        duration_s=2.5,
        task=SnapshotTask(2.5),
    )
    i = _trip(run, "following_error")
    t_trip = float(run.cycles["t_s"][i])
    assert T_FAULT_S < t_trip < T_FAULT_S + 1.0, t_trip
    reason = run.summary["trips"][0]["reason"]
    assert "from its reference" in reason and "reversed or dead output" in reason
    assert run.summary["state"] == "faulted"


def test_the_following_error_guard_never_trips_on_the_shipped_default(tmp_path):
    run = run_loop(tmp_path, duration_s=4.0)
    assert run.summary["trips"] == [] and np.all(run.cycles["guard_mask"] == 0)


def test_a_step_reference_widens_the_band_by_its_step(tmp_path):
    from _loop_helpers import config_path

    run = run_loop(tmp_path, config_path("rig-steps-phase-plane-pd"), duration_s=3.0)
    assert run.summary["trips"] == []
    assert float(np.max(np.abs(run.cycles["error_rad"]))) > 0.2  # outside the constant band of 0.2 rad


def test_a_blocked_arm_during_a_step_trips(tmp_path):
    # a set-point law with a reversed motor drives away from its target: beyond step + band it trips
    from _loop_helpers import config_path

    run = run_loop(
        tmp_path,
        config_path("rig-steps-phase-plane-pd"),
        overrides=[_faults('{kind="output_reversed", t_start_s=0.9, channel=0}')],
        duration_s=3.0,
        task=SnapshotTask(3.0),
    )
    i = _trip(run, "following_error")
    assert run.cycles["t_s"][i] > 1.0


# --- motions the loop could not follow ---------------------------------------------------------
def test_a_goto_shorter_than_the_loop_can_follow_is_refused():
    from sepa.service.planner import Planner, PlanRefused

    cfg = load_config(None, []).config
    planner = Planner(cfg)
    with pytest.raises(PlanRefused, match=r"shorter than 10 loop periods"):
        planner.goto((0.7854, 2.3562), q_target=(2.9, 0.5), time_s=0.0005)
    # long enough to be followed, still far too fast: refused on its exact peak speed
    with pytest.raises(PlanRefused, match=r"peak speed .* exceeds qd_max_rad_s"):
        planner.goto((0.7854, 2.3562), q_target=(2.0, 3.0), time_s=0.02)


def test_a_track_with_a_too_short_quintic_is_refused():
    from sepa.service.planner import Planner, PlanRefused

    planner = Planner(load_config(None, []).config)
    with pytest.raises(PlanRefused, match=r"shorter than 10 loop periods"):
        planner.track((0.7854, 2.3562), ["trajectory.kind=quintic", "trajectory.duration_s=0.0005"], from_here=False)


def test_sepa_run_with_a_too_short_quintic_is_refused(tmp_path):
    loaded = load_config(
        None,
        [
            "sim.time_base=lockstep",
            "trajectory.kind=quintic",
            "trajectory.duration_s=0.0005",
            f"recorder.directory={tmp_path}",
        ],
    )
    with pytest.raises(SepaError, match=r"shorter than 10 loop periods"):
        Runtime(loaded, log_path=tmp_path / "x.mcap")


def test_short_motions_are_validated_between_the_loop_periods():
    from sepa.output_stage import OutputStage
    from sepa.run import trajectory_limits
    from sepa.trajectories import validate_trajectory

    cfg = load_config(None, []).config
    est = cfg.estimate()
    limits = trajectory_limits(cfg, OutputStage(cfg.output, est))
    # 12 periods long: the loop's own 1 ms grid sees 13 points; the singularity lies between them
    move = quintic_between((0.9, 2.2), (1.3, 1.1), 0.012)
    with pytest.raises(TrajectoryRefused) as info:
        validate_trajectory(move, est, limits, 0.0, 0.001)
    assert info.value.kind in ("speed", "acceleration", "singularity")


class JumpingReference(Trajectory):
    """A continuous reference that jumps 0.3 rad at ``t_jump_s`` — what no validated motion does."""

    kind = "jump"
    duration_s = math.inf

    def __init__(self, q0, t_jump_s: float):
        self.q0 = np.asarray(q0, dtype=float)
        self.t_jump_s = t_jump_s

    def sample(self, t_s):
        q = self.q0 + (np.array([0.3, 0.0]) if t_s >= self.t_jump_s else 0.0)
        return q, np.zeros(2), np.zeros(2)

    def describe(self):
        return "a jumping reference"


def test_a_reference_that_jumps_trips_the_loop_in_that_cycle(tmp_path):
    rt = build_runtime(tmp_path, duration_s=0.5)
    rt.start()
    rt.loop.reference = ActiveReference(JumpingReference(rt.trajectory.start(), 0.2), 0.0, "jump")
    try:
        rt.loop.run(SnapshotTask(0.5))
    finally:
        run = finish(rt)
    i = _trip(run, "reference")
    assert run.cycles["t_s"][i] == pytest.approx(0.2, abs=1e-9)
    assert "moved +0.3000 rad in 1 ms" in run.summary["trips"][0]["reason"]


# --- switching laws ----------------------------------------------------------------------------
def _holding_loop(tmp_path, overrides=()):
    rt = build_runtime(tmp_path, overrides=[*overrides], duration_s=10.0)
    rt.start()
    task = RunTask(10.0)
    task.begin(rt.loop, 0.0)
    rt.loop.hold(0.0)
    return rt


def _cycles(rt, n: int, t0_k: int = 0) -> int:
    loop = rt.loop
    for k in range(t0_k, t0_k + n):
        loop.cycle(k * loop.period_s, loop.period_s if k else 0.0, 0.0, 0)
        loop.counters.cycles += 1
    return t0_k + n


def test_a_switch_presets_the_new_law_with_what_the_outputs_can_deliver(tmp_path):
    rt = _holding_loop(tmp_path)
    try:
        k = _cycles(rt, 50)
        loop = rt.loop
        loop._tau = np.array([-8.6e9, 3.0e9])  # what an unbounded law left behind
        new = create_controller("pid", rt.cfg.controller, rt.estimate, rt.rate_hz)
        loop.switch_controller(k * loop.period_s, new)
        # the law was preset with the deliverable torque (each motor at most its 1.29 N·m peak), not −8.6e9 N·m
        d = new.diagnostics()
        assert abs(d["integral_1_nm"]) < 2.0 and abs(d["integral_2_nm"]) < 2.0, d
        _cycles(rt, 1, k)
        assert np.all(np.abs(loop.p.output.motor_nm) < 2.0)
    finally:
        rt.finish()


def test_a_bumpless_switch_is_accepted_and_a_bumping_one_refused(tmp_path):
    # a constant 0.5 N·m push the integral law holds against; a law without an integral would drop it
    rt = _holding_loop(tmp_path, [_faults('{kind="disturbance", t_start_s=0.0, torque_nm=[0.5, -0.5]}')])
    try:
        k = _cycles(rt, 2000)
        loop = rt.loop
        assert abs(loop._tau[0]) > 0.4
        t = k * loop.period_s
        static = create_controller("phase-plane-pd", rt.cfg.controller, rt.estimate, rt.rate_hz)
        with pytest.raises(SwitchRefused, match=r"switch_max_step_fraction"):
            loop.switch_controller(t, static)
        bumpless = create_controller("pid", rt.cfg.controller, rt.estimate, rt.rate_hz)
        loop.switch_controller(t, bumpless)
        assert loop.p.controller is bumpless
    finally:
        rt.finish()


# --- stalls -------------------------------------------------------------------------------------
class SimulatedMonotonic:
    """CLOCK_MONOTONIC for the real-time executive and the simulated card, in simulated time: a
    sleep ends at its deadline plus ``lateness_ns(k)`` for the k-th sleep (no wall-clock waiting)."""

    def __init__(self, lateness_ns):
        self.now_ns = 1_000_000_000
        self.k = 0
        self.lateness_ns = lateness_ns

    def monotonic_ns(self) -> int:
        return self.now_ns

    def sleep_until_ns(self, deadline_ns: int) -> None:
        self.now_ns = max(self.now_ns, deadline_ns) + int(self.lateness_ns(self.k))
        self.k += 1

    def seconds(self) -> float:
        return self.now_ns / 1e9


def _realtime_run(tmp_path, clock, overrides=(), duration_s=1.0) -> tuple:
    rt = build_runtime(
        tmp_path,
        overrides=[
            "sim.time_base=realtime",
            "loop.realtime.fifo_priority=0",
            "loop.realtime.lock_memory=false",
            *overrides,
        ],
        duration_s=duration_s,
    )
    driver = SimDriver(rt.cfg.sim, rt.cfg.plant_model(), rt.rate_hz, clock=clock.seconds)
    use_driver(rt, driver)
    rt.loop.clock = clock
    rt.start()
    task = SnapshotTask(duration_s)
    try:
        rt.loop.run(task)
    finally:
        run = finish(rt, task)
    return run, driver


STALL_AT, STALL_NS = 300, 1_500_000_000


def test_a_stalled_process_trips_timing_and_the_watchdog_stops_the_arm(tmp_path):
    clock = SimulatedMonotonic(lambda k: STALL_NS if k == STALL_AT else 0)
    run, driver = _realtime_run(tmp_path, clock)
    c = run.cycles
    i = _trip(run, "timing")
    assert c["missed_deadlines"][i] == 1500 and c["latency_s"][i] == pytest.approx(1.5, abs=1e-6)
    assert "the control process was stalled" in run.summary["trips"][0]["reason"]
    assert driver.watchdog_expiries == 1
    # the arm ran under its last command for 50 ms of the 1.5 s, then coasted against friction
    moved = np.abs(c["q_raw_rad"][i] - c["q_raw_rad"][i - 1])
    assert np.all(moved < 0.1), moved


def test_without_the_watchdog_the_same_stall_would_have_run_the_arm_on(tmp_path):
    # the card's watchdog at its longest: the plant runs on under the last command the whole stall
    clock = SimulatedMonotonic(lambda k: STALL_NS if k == STALL_AT else 0)
    run, driver = _realtime_run(tmp_path, clock, ["sim.output_watchdog_s=10.0"])
    c = run.cycles
    i = _trip(run, "timing")
    assert driver.watchdog_expiries == 0
    assert float(np.max(np.abs(c["q_raw_rad"][i] - c["q_raw_rad"][i - 1]))) > 0.1


def test_a_stall_within_its_budget_mid_motion_is_not_taken_for_a_reference_jump(tmp_path):
    # 200 ms late at the fast sine's peak speed (1.23 rad/s): the reference went on by ≈ 0.25 rad
    # meanwhile, more than one period's allowance (0.212 rad) but what 200 ms at the speed limit allow
    stall_at, stall_ns = 1000, 200_000_000
    clock = SimulatedMonotonic(lambda k: stall_ns if k == stall_at else 0)
    run, driver = _realtime_run(
        tmp_path, clock, ["guards.max_stall_s=0.5", "trajectory.omega_rad_s=1.5707963267948966"], duration_s=1.5
    )
    c = run.cycles
    i = int(np.flatnonzero(c["missed_deadlines"] > 0)[0])
    step = float(np.max(np.abs(c["q_ref_rad"][i] - c["q_ref_rad"][i - 1])))
    assert 0.22 < step < 0.3, step
    assert run.summary["trips"] == [], run.summary["trips"]


def test_the_simulated_cards_watchdog_acts_in_lockstep_too(tmp_path):
    rt = build_runtime(tmp_path)
    drv = sim_driver_like(rt, SimDriver)
    drv.open()
    drv.read()
    drv.write(np.array([0.2, -0.2]), True)
    assert drv.actuator.drive_enable and drv.actuator.motor_torques_nm[0] != 0.0
    for _ in range(49):  # 49 periods without a write: still within the 50 ms
        drv.read()
    assert drv.actuator.drive_enable
    drv.read()  # the 50th: expired
    assert drv.actuator.drive_enable is False and drv.actuator.motor_torques_nm == (0.0, 0.0)
    assert drv.watchdog_expiries == 1
    drv.write(np.array([0.2, -0.2]), True)  # a write re-arms it
    assert drv.actuator.drive_enable
    drv.close()


def test_an_output_fault_on_a_channel_the_card_lacks_is_refused(tmp_path):
    from sepa.drivers.base import DriverError

    rt = build_runtime(tmp_path)
    drv = sim_driver_like(rt, SimDriver)
    with pytest.raises(DriverError, match=r"analog-output channel 0 … 1"):
        drv.inject("output_dead", channel=2)


# --- plausibility from the samples' own times ----------------------------------------------------
_RNG_LATE = np.random.default_rng(7).uniform(0.0, 0.9e6, 4000)
LATENESS = {
    # a 3-period stall, then three cycles 0.9 ms late: differentiated over the deadlines' spacing
    # (the cycle's own time) the potentiometer reads 14 % fast and trips the tight cross-check
    "latency-jump": lambda k: 2.95e6 if k % 37 == 0 else (0.9e6 if k % 37 in (1, 2, 3) else 0),
    # wake-ups anywhere within the period: the median of three must be differenced over its own sample's time
    "uniform-jitter": lambda k: _RNG_LATE[k % len(_RNG_LATE)],
}


@pytest.mark.parametrize("pattern", sorted(LATENESS))
def test_late_cycles_are_not_a_tachometer_mismatch(tmp_path, pattern):
    clock = SimulatedMonotonic(LATENESS[pattern])
    tight = [
        "sim.sensors.pot_noise_v=0.0",
        "sim.sensors.tach_noise_v=0.0",
        "sim.sensors.adc_noise_v=0.0",
        "sim.sensors.quantise=false",
        "trajectory.omega_rad_s=1.5707963267948966",
        "signals.tach_check.max_disagreement_rad_s=0.05",
        "signals.tach_check.max_disagreement_ratio=0.05",
        "signals.tach_check.persist_cycles=3",
        "guards.max_consecutive_missed=1000",
    ]
    run, _ = _realtime_run(tmp_path, clock, tight, duration_s=2.0)
    assert run.summary["trips"] == [], run.summary["trips"]
    assert np.max(run.cycles["latency_s"]) > 0.8e-3


# --- the hardware path starts from where the arm is, too ------------------------------------------
def test_a_run_through_the_can_bridge_approaches_from_where_its_arm_is(tmp_path):
    # the CAN bridge emulated in-process (python-can's virtual bus) with its plant resting 0.26 rad
    # from the sine's start: the run plans an approach instead of a −26 V first command
    from _loop_helpers import config_path

    overrides = [
        "daq.emulate_bridge=true",
        "sim.initial_q_rad=[1.05, 2.2]",
        "guards.max_consecutive_missed=1000",
        "guards.max_stall_s=1.0",
        "loop.realtime.lock_memory=false",
        "daq.read_timeout_s=0.1",
        "daq.write_timeout_s=0.1",
        "daq.canbridge.daemon_heartbeat_timeout_ms=500",
        "daq.canbridge.bridge_heartbeat_timeout_ms=1000",
    ]
    loaded = load_config(config_path("rig-canbridge"), overrides)
    loaded.config.loop.realtime.fifo_priority = None
    rt = Runtime(loaded, log_path=tmp_path / "can.mcap", duration_s=0.5)
    rt.start()
    try:
        rt.loop.run(rt.task())
    finally:
        run = finish(rt)
    (check,) = run.log.events_of("start_check")
    assert max(abs(e) for e in check["error_rad"]) > 0.2
    assert [m["phase"] for m in run.log.events_of("motion")] == ["approach", "reference"]
    c = run.cycles
    assert np.max(np.abs(c["command_v"][:20])) < 2.0, c["command_v"][:20]
    assert run.summary["approach"] is not None and run.summary["trips"] == [], run.summary["trips"]


# --- a law that raises, a run whose logging stopped ------------------------------------------------
def test_an_exception_inside_the_controller_trips_software_and_the_run_goes_on(tmp_path):
    from sepa.controllers import CONTROLLER_CLASSES

    base = CONTROLLER_CLASSES["computed-torque"]

    class RaisesAt(base):
        def update(self, t_s, dt_s, state, reference, saturated):
            if t_s >= 0.3 - 1e-12:
                raise RuntimeError("injected: the law failed")
            return super().update(t_s, dt_s, state, reference, saturated)

    def setup(rt):
        rt.controller = RaisesAt(rt.cfg.controller, rt.estimate, rt.rate_hz)
        rt.loop.p.controller = rt.controller

    run = run_loop(tmp_path, duration_s=0.6, setup=setup, task=SnapshotTask(0.6))
    i = _trip(run, "software")
    assert run.cycles["t_s"][i] == pytest.approx(0.3, abs=1e-9)
    assert "raised RuntimeError: injected: the law failed" in run.summary["trips"][0]["reason"]
    assert run.summary["state"] == "faulted" and len(run.cycles) == 601  # recorded to the end


def test_a_run_held_because_logging_stopped_still_ends_at_its_duration(tmp_path):
    rt = build_runtime(tmp_path, duration_s=0.5)
    rt.start()
    task = rt.task()
    try:
        task.begin(rt.loop, 0.0)
        rt.loop.set_state(0.1, "idle", "test: logging stopped, holding")
        rt.loop.hold(0.1)
        k = 0
        while True:  # the lockstep executive, without begin() again
            t = k * rt.loop.period_s
            rt.loop.cycle(t, rt.loop.period_s if k else 0.0, 0.0, 0)
            rt.loop.counters.cycles += 1
            k += 1
            if not rt.loop._after_cycle(t, task) or k > 5000:
                break
    finally:
        run = finish(rt)
    assert k < 1000, "the held run never ended"
    assert run.summary["state"] == "stopped"
