"""Every guard, end to end: a fault in the simulated rig trips it and the outputs are safe IN THE
SAME CYCLE, the trip latches, the log says why, and the loop keeps recording to the end.

Runs are lockstep on the embedded default configuration (simulated rig, computed torque, medium
sine, 1 kHz, seeded noise); faults come from ``sim.faults`` overrides, ``SimDriver.inject`` or a
small SimDriver/controller subclass where the simulator has no such fault (NaN volts, the
external e-stop input, a non-finite controller output). Logs are the real recorder's MCAP.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from _loop_helpers import (
    Run,
    SnapshotTask,
    build_runtime,
    config_path,
    drive_cycles,
    finish,
    first_set,
    guard_bit,
    run_loop,
    sim_driver_like,
    use_controller,
    use_driver,
)

from sepa.controllers import CONTROLLER_CLASSES
from sepa.drivers.sim import SimDriver
from sepa.errors import SepaError
from sepa.guards import GUARD_BITS
from sepa.loop import RunTask
from sepa.recorder.reader import read_log
from sepa.states import STATE_CODES

FAULTED = STATE_CODES["faulted"]
T_FAULT_S = 0.3
RATE_HZ = 1000.0
PERIOD_S = 1.0 / RATE_HZ
#: the widest following-error band the configuration allows
WIDE_FOLLOWING = ["limits.following_error_rad=1.0", "limits.following_error_per_rad_s=1.0"]


# --- small subclasses for faults the simulator has no knob for -----------------------------------
class BadVoltsDriver(SimDriver):
    """The simulated card, but analog input ``channel`` reads ``value`` (NaN, ±inf) from ``t_start_s``."""

    def __init__(self, params, robot, rate_hz, channel: int, t_start_s: float, value: float):
        super().__init__(params, robot, rate_hz)
        self.bad_channel, self.bad_from_s, self.bad_value = channel, t_start_s, value

    def read(self, timeout_s: float = 0.0):
        sample = super().read(timeout_s)
        if sample.t_s >= self.bad_from_s - 1e-12:
            sample.volts = sample.volts.copy()
            sample.volts[self.bad_channel] = self.bad_value
        return sample


class EstopInputDriver(SimDriver):
    """The simulated card with an external emergency-stop chain that opens at ``open_at_s``."""

    def __init__(self, params, robot, rate_hz, open_at_s: float):
        super().__init__(params, robot, rate_hz)
        self.open_at_s = open_at_s

    def read(self, timeout_s: float = 0.0):
        sample = super().read(timeout_s)
        sample.estop_open = sample.t_s >= self.open_at_s - 1e-12
        return sample


def nan_after(law: str, t_start_s: float):
    """The configured law, except that its output is NaN from loop time ``t_start_s``."""
    base = CONTROLLER_CLASSES[law]

    class NanAfter(base):
        def update(self, t_s, dt_s, state, reference, saturated):
            tau = super().update(t_s, dt_s, state, reference, saturated)
            return tau * math.nan if t_s >= t_start_s - 1e-12 else tau

    return NanAfter


def _swap_driver(cls, **kw):
    def setup(rt):
        use_driver(rt, sim_driver_like(rt, cls, **kw))

    return setup


def _swap_controller_nan(t_start_s):
    def setup(rt):
        cls = nan_after(rt.cfg.controller.name, t_start_s)
        use_controller(rt, cls(rt.cfg.controller, rt.estimate, rt.rate_hz))

    return setup


def _faults(*specs: str) -> str:
    return "sim.faults=[" + ", ".join(specs) + "]"


# --- the checks every trip must pass --------------------------------------------------------------
def check_latched_safe_trip(run: Run, guard: str, duration_s: float, between_cycles: bool = False) -> int:
    """The first guard to trip is ``guard``; safe outputs in the trip cycle; latched; logged with a
    reason; recording continues to the end; the simulator's actuator is off. Returns the trip cycle
    (the first record with the guard's bit). ``between_cycles``: the trip was commanded after the
    previous cycle (ControlLoop.trip), so its event carries that cycle's time."""
    c = run.cycles
    bit = guard_bit(guard)
    i = first_set(c["guard_mask"], bit)
    assert i is not None, f"{guard} never tripped: trips {run.summary['trips']}"
    first_any = int(np.nonzero(c["guard_mask"])[0][0])
    assert first_any == i, (
        f"another guard tripped first: mask {int(c['guard_mask'][first_any]):#x} at cycle {first_any}"
    )
    assert run.summary["trips"][0]["guard"] == guard

    # safe in that same cycle: every channel 0, drive enable low, nothing commanded
    assert np.all(c["card_units"][i] == 0.0), c["card_units"][i]
    assert np.all(c["command_v"][i] == 0.0)
    assert np.all(c["tau_motor_nm"][i] == 0.0)
    assert c["drive_enable"][i] == 0
    assert c["state"][i] == FAULTED
    if i > 0:  # it was driving the cycle before
        assert c["drive_enable"][i - 1] == 1
        assert c["state"][i - 1] == STATE_CODES["tracking"]

    # latched for the rest of the log
    assert np.all(c["guard_mask"][i:] & np.uint64(bit)), "the trip did not latch"
    assert np.all(c["state"][i:] == FAULTED)
    assert np.all(c["drive_enable"][i:] == 0)
    assert np.all(c["card_units"][i:] == 0.0)

    # the event log: one trip event for this guard, with its reason, at the trip cycle's time
    trips = [e for e in run.trip_events() if e["guard"] == guard]
    assert len(trips) == 1
    assert isinstance(trips[0]["reason"], str) and len(trips[0]["reason"]) > 10
    t_event = float(c["t_s"][i - 1 if between_cycles else i])
    assert trips[0]["t_s"] == pytest.approx(t_event, abs=1e-12)
    to_faulted = [e for e in run.state_events() if e["to"] == "faulted"]
    assert len(to_faulted) == 1 and to_faulted[0]["reason"].startswith(f"{guard}:")
    assert run.summary["state"] == "faulted"

    # the loop kept recording every cycle to the end of the task
    n_expected = int(round(duration_s * RATE_HZ)) + 1
    assert len(c) == n_expected == run.summary["cycles"]
    assert c["t_s"][-1] == pytest.approx(duration_s, abs=1e-9)
    assert np.allclose(np.diff(c["t_s"]), PERIOD_S, atol=1e-12, rtol=0)

    # the simulator's actuator right after the trip cycle, and at the end
    task = run.task
    if isinstance(task, SnapshotTask):
        assert task.trip_cycle == i
        _assert_actuator_off(task.actuator)
        assert task.digital_out == 0
    _assert_actuator_off(run.rt.driver.actuator)
    return i


def _assert_actuator_off(act) -> None:
    assert act.drive_enable is False
    assert all(u == 0.0 for u in act.requested_units)
    assert all(v == 0.0 for v in act.dac_volts)
    assert all(i == 0.0 for i in act.currents_a)
    assert all(t == 0.0 for t in act.motor_torques_nm)
    assert act.generalized_torques_nm == (0.0, 0.0)


# --- faults whose trip time is known: (id, guard, overrides, setup, onset s, latest trip after onset s)
DURATION_S = 0.6
TIMED_CASES = [
    ("open-wiper-high", "sensor", [_faults(f'{{kind="open_wiper", t_start_s={T_FAULT_S}, channel=0}}')], None, 0.0),
    (
        "open-wiper-low",
        "sensor",
        [_faults(f'{{kind="open_wiper", t_start_s={T_FAULT_S}, channel=1, rail="low"}}')],
        None,
        0.0,
    ),
    ("stale", "stale", [_faults(f'{{kind="stale", t_start_s={T_FAULT_S}}}')], None, 3 * PERIOD_S),
    ("read-timeout", "driver", [_faults(f'{{kind="read_timeout", t_start_s={T_FAULT_S}}}')], None, 0.0),
    ("write-timeout", "driver", [_faults(f'{{kind="write_timeout", t_start_s={T_FAULT_S}}}')], None, 0.0),
    (
        "input-age",
        "timing",
        [
            "signals.stale_cycles=1000",
            "guards.max_input_age_s=0.01",
            _faults(f'{{kind="stale", t_start_s={T_FAULT_S}}}'),
        ],
        None,
        0.01 + 2 * PERIOD_S,
    ),
    ("nan-pot", "nonfinite", [], _swap_driver(BadVoltsDriver, channel=0, t_start_s=T_FAULT_S, value=math.nan), 0.0),
    ("inf-tach", "nonfinite", [], _swap_driver(BadVoltsDriver, channel=3, t_start_s=T_FAULT_S, value=math.inf), 0.0),
    ("nan-controller-output", "nonfinite", [], _swap_controller_nan(T_FAULT_S), 0.0),
    ("estop-input", "estop", [], _swap_driver(EstopInputDriver, open_at_s=T_FAULT_S), 0.0),
]


@pytest.mark.parametrize("case", TIMED_CASES, ids=[c[0] for c in TIMED_CASES])
def test_fault_trips_its_guard_safe_in_the_same_cycle(tmp_path, case):
    name, guard, overrides, setup, latest_after_s = case
    run = run_loop(tmp_path, overrides=overrides, duration_s=DURATION_S, setup=setup, task=SnapshotTask(DURATION_S))
    i = check_latched_safe_trip(run, guard, DURATION_S)
    t_trip = float(run.cycles["t_s"][i])
    # within one period of the onset (the log's time axis may lag the simulator's by one period:
    # see test_log_time_is_the_simulated_time_of_the_sample) and no later than the guard's budget
    assert T_FAULT_S - PERIOD_S - 1e-9 <= t_trip <= T_FAULT_S + latest_after_s + 1e-9, t_trip


def test_nan_controller_output_never_reaches_the_card(tmp_path):
    run = run_loop(tmp_path, duration_s=0.4, setup=_swap_controller_nan(T_FAULT_S), task=SnapshotTask(0.4))
    i = check_latched_safe_trip(run, "nonfinite", 0.4)
    c = run.cycles
    assert np.isnan(c["tau_ctrl_nm"][i]).all()  # the law's output, as recorded
    assert np.isfinite(c["card_units"]).all()  # never a NaN written
    assert "controller output is not finite" in run.trip_events()[0]["reason"]
    assert c["t_s"][i] == pytest.approx(T_FAULT_S, abs=1e-12)  # the very cycle the law went NaN


def test_open_tachometer_trips_while_moving(tmp_path):
    # the fast sine moves at ~1 rad/s at 0.6 s; the cross-check needs 20 disagreeing cycles
    t0 = 0.6
    run = run_loop(
        tmp_path,
        overrides=[
            "trajectory.omega_rad_s=1.5707963267948966",
            _faults(f'{{kind="open_tach", t_start_s={t0}, channel=2}}'),
        ],
        duration_s=0.8,
        task=SnapshotTask(0.8),
    )
    i = check_latched_safe_trip(run, "sensor", 0.8)
    assert t0 + 19 * PERIOD_S <= run.cycles["t_s"][i] <= t0 + 0.1
    assert run.trip_events()[0]["reason"].startswith("open_tach_1")


def test_open_tachometer_at_standstill_is_not_a_trip(tmp_path):
    # the steps configuration holds its start for 1 s: an open tach reads like standstill there
    run = run_loop(
        tmp_path,
        config_path("rig-steps-phase-plane-pd"),
        overrides=[_faults('{kind="open_tach", t_start_s=0.1, channel=2}')],
        duration_s=0.8,
    )
    assert run.summary["trips"] == []
    assert np.all(run.cycles["guard_mask"] == 0)


@pytest.mark.parametrize(
    "case",
    [
        # (guard, overrides): the arm is pushed by an external torque until the guard trips (the
        # following-error band opened to its widest, which would otherwise trip first)
        (
            "singularity",
            [
                "limits.qd_max_rad_s=[50.0, 50.0]",
                *WIDE_FOLLOWING,
                _faults(f'{{kind="disturbance", t_start_s={T_FAULT_S}, torque_nm=[-4.0, 4.0]}}'),
            ],
        ),
        (
            "joint_limit",
            [
                "limits.qd_max_rad_s=[50.0, 50.0]",
                "limits.q_max_rad=[1.5, 4.5]",
                *WIDE_FOLLOWING,
                _faults(f'{{kind="disturbance", t_start_s={T_FAULT_S}, torque_nm=[2.0, 2.0]}}'),
            ],
        ),
        (
            "speed_limit",
            [
                "limits.qd_max_rad_s=[2.0, 2.0]",
                *WIDE_FOLLOWING,
                _faults(f'{{kind="disturbance", t_start_s={T_FAULT_S}, torque_nm=[2.0, 2.0]}}'),
            ],
        ),
    ],
    ids=lambda c: c[0],
)
def test_state_guard_trips_at_the_first_violating_cycle(tmp_path, case):
    guard, overrides = case
    run = run_loop(tmp_path, overrides=overrides, duration_s=1.0, task=SnapshotTask(1.0))
    i = check_latched_safe_trip(run, guard, 1.0)
    c, lim = run.cycles, run.rt.cfg.limits
    q, qd = c["q_rad"], c["qd_rad_s"]  # what the guard saw

    def violated(k: int) -> bool:
        if guard == "singularity":
            return abs(math.sin(q[k, 1] - q[k, 0])) < lim.singularity_margin
        if guard == "joint_limit":
            return any(q[k, j] < lim.q_min_rad[j] or q[k, j] > lim.q_max_rad[j] for j in range(2))
        return any(abs(qd[k, j]) > lim.qd_max_rad_s[j] for j in range(2))

    assert violated(i) and not violated(i - 1)
    assert c["t_s"][i] > T_FAULT_S  # it took the disturbance to get there


@pytest.mark.parametrize(
    "case",
    [
        ("singularity", "sim.initial_q_rad=[1.0, 1.1]", "inside the singularity margin"),  # |sin(0.1)| < 0.17
        ("joint_limit", "sim.initial_q_rad=[-0.7, 2.0]", "below its lower limit q_min_rad[0]"),  # θ1 < −0.5
    ],
    ids=lambda c: c[0],
)
def test_initial_state_outside_the_envelope_is_refused_before_the_drives_are_enabled(tmp_path, case):
    # the arm is far from the reference's start, and the approach from where it is would leave the
    # envelope: the run is refused before any cycle, naming the limit, and the log is closed intact
    guard, override, words = case
    rt = build_runtime(tmp_path, overrides=[override], duration_s=0.3)
    with pytest.raises(SepaError, match="refused before motion") as info:
        rt.start()
    assert words in str(info.value) and "the approach to it is refused" in str(info.value)
    _assert_actuator_off(rt.driver.actuator)
    log = read_log(rt.log_path)
    assert len(log.cycles) == 0
    (check,) = log.events_of("start_check")
    assert check["error_rad"] and check["approach"] is True


def test_saturation_held_too_long_trips_after_exactly_the_hold_time(tmp_path):
    # amplifier peak 0.05 A → 0.0115 N·m per motor: friction alone saturates it; planning is told
    # the drives can do more so the reference is not refused before motion
    hold_s = 0.15
    run = run_loop(
        tmp_path,
        overrides=[
            "output.channels=[{peak_current_a=0.05}, {peak_current_a=0.05}]",
            "limits.torque_limit_nm=[5.0, 5.0]",
            f"guards.saturation_hold_s={hold_s}",
        ],
        duration_s=0.4,
        task=SnapshotTask(0.4),
    )
    i = check_latched_safe_trip(run, "saturation", 0.4)
    sat = run.cycles["saturation_mask"] != 0
    n_hold = int(math.ceil(hold_s * RATE_HZ))
    start = i - 1
    while start >= 0 and sat[start]:
        start -= 1
    # the unbroken saturated run before the trip cycle, plus the trip cycle itself
    assert i - start == n_hold
    assert "saturated" in run.trip_events()[0]["reason"]


def _saturated_runs(sat: np.ndarray) -> list[int]:
    runs, cur = [], 0
    for x in sat:
        if x:
            cur += 1
        elif cur:
            runs.append(cur)
            cur = 0
    return runs + ([cur] if cur else [])


def test_saturation_with_a_break_restarts_the_hold_time(tmp_path):
    # two big steps with PID through 2.5 A amplifiers: two saturated stretches of ~190 cycles
    # (measured 193 and 180), together longer than the 0.25 s hold, each one shorter: no trip
    amp = '{ actuator = "amplifier", ka_a_per_v = 1.2, kt_nm_per_a = 0.23, peak_current_a = 2.5 }'
    run = run_loop(
        tmp_path,
        config_path("rig-steps-phase-plane-pd"),
        [
            "trajectory.start_hold_s=0.2",
            "trajectory.targets_rad=[[1.6, 3.1], [0.9, 2.4]]",
            "trajectory.hold_s=[1.0, 1.0]",
            f"output.channels=[{amp}, {amp}]",
            "controller.name=pid",
            "controller.pid.ki=[3.0, 3.0]",
            "controller.pid.derivative_on=measurement",
            "guards.saturation_hold_s=0.25",
        ],
        duration_s=2.2,
    )
    runs = _saturated_runs(run.cycles["saturation_mask"] != 0)
    long_runs = [r for r in runs if r > 100]
    assert len(long_runs) == 2
    assert max(runs) < 250 < sum(runs)
    assert run.summary["trips"] == []
    assert np.all(run.cycles["guard_mask"] == 0)


class OperatorEstopTask(RunTask):
    """Presses the emergency stop (ControlLoop.trip) between cycles at ``at_s``."""

    def __init__(self, duration_s: float, at_s: float):
        super().__init__(duration_s)
        self.at_s = at_s
        self.pressed_after_cycle = None
        self.actuator = None

    def after_cycle(self, loop, t_s):
        if self.pressed_after_cycle is None and t_s >= self.at_s - 1e-12:
            loop.trip(t_s, "estop", "operator pressed the emergency stop")
            self.pressed_after_cycle = loop.counters.cycles - 1
            self.actuator = loop.p.driver.actuator  # at once, before any further cycle
        return super().after_cycle(loop, t_s)


def test_emergency_stop_request_between_cycles_is_safe_at_once_and_latched(tmp_path):
    task = OperatorEstopTask(0.5, at_s=T_FAULT_S)
    run = run_loop(tmp_path, duration_s=0.5, task=task)
    _assert_actuator_off(task.actuator)
    i = check_latched_safe_trip(run, "estop", 0.5, between_cycles=True)
    assert i == task.pressed_after_cycle + 1  # the first record after the request
    ev = run.trip_events()[0]
    assert ev["reason"] == "operator pressed the emergency stop"
    assert ev["t_s"] == pytest.approx(T_FAULT_S, abs=1e-12)


def test_injected_fault_through_the_driver_api(tmp_path):
    # SimDriver.inject while the loop runs: a write timeout from 0.2 s
    class InjectTask(SnapshotTask):
        def after_cycle(self, loop, t_s):
            if abs(t_s - 0.2) < 1e-9:
                loop.p.driver.inject("write_timeout")
            return super().after_cycle(loop, t_s)

    run = run_loop(tmp_path, duration_s=0.4, task=InjectTask(0.4))
    i = check_latched_safe_trip(run, "driver", 0.4)
    assert run.cycles["t_s"][i] == pytest.approx(0.2 + PERIOD_S, abs=1e-9)
    assert "write failed" in run.trip_events()[0]["reason"]


# --- timing: late cycles, driven by hand with the real-time executive's bookkeeping ------------------
def _timing_run(tmp_path, n: int, missed_at: dict[int, int], max_consecutive: int = 5) -> Run:
    rt = build_runtime(tmp_path, overrides=[f"guards.max_consecutive_missed={max_consecutive}"], duration_s=n / RATE_HZ)
    rt.start()
    try:
        drive_cycles(rt.loop, n, missed_at)
    finally:
        run = finish(rt)
    return run


def test_one_late_cycle_is_counted_not_tripped(tmp_path):
    late = {100: 1, 200: 3, 300: 1, 301: 1, 302: 1, 303: 1}  # the longest burst is 4 < 5
    run = _timing_run(tmp_path, 400, late)
    c = run.cycles
    assert run.summary["trips"] == []
    assert np.all(c["guard_mask"] == 0)
    assert np.all(c["drive_enable"] == 1)
    assert run.summary["loop"]["late_cycles"] == len(late)
    assert run.rt.loop.counters.late_cycles == len(late)
    assert run.rt.loop.counters.missed_deadlines == sum(late.values())
    for k in range(len(c)):
        assert c["missed_deadlines"][k] == late.get(k, 0)


def test_consecutive_late_cycles_beyond_the_budget_trip_timing(tmp_path):
    late = {k: 1 for k in range(200, 206)}  # the 5th consecutive late cycle is cycle 204
    n = 300
    run = _timing_run(tmp_path, n, late, max_consecutive=5)
    c = run.cycles
    i = first_set(c["guard_mask"], guard_bit("timing"))
    assert i == 204
    assert np.all(c["card_units"][i] == 0.0) and c["drive_enable"][i] == 0
    assert c["drive_enable"][i - 1] == 1
    assert np.all(c["guard_mask"][i:] & np.uint64(guard_bit("timing")))
    assert np.all(c["state"][i:] == FAULTED)
    assert len(c) == n
    ev = run.trip_events()
    assert [e["guard"] for e in ev] == ["timing"] and "5 consecutive late cycles" in ev[0]["reason"]
    _assert_actuator_off(run.rt.driver.actuator)


def test_every_guard_name_has_a_distinct_bit():
    bits = list(GUARD_BITS.values())
    assert len(set(bits)) == len(bits) and all(0 <= b < 64 for b in bits)


def test_log_time_is_the_simulated_time_of_the_sample(tmp_path):
    # a read timeout scheduled at 0.300 s of simulated time must trip the cycle stamped 0.300 s
    run = run_loop(tmp_path, overrides=[_faults(f'{{kind="read_timeout", t_start_s={T_FAULT_S}}}')], duration_s=0.4)
    i = first_set(run.cycles["guard_mask"], guard_bit("driver"))
    assert run.cycles["t_s"][i] == pytest.approx(T_FAULT_S, abs=1e-9)
