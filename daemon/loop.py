"""The fixed-rate control loop: one readable cycle function, one call per stage.

    driver.read → signals → reference → guards (pre) → controller → output stage
      → guards (post) → driver.write (or the safe state) → recorder.put_cycle

Time (definitions used everywhere):
  period   = time between successive cycle starts
  latency  = cycle start minus its deadline (0 in lockstep)
  compute  = cycle start to the end of the output write (driver time included; also recorded alone)
  late     = a cycle whose start missed its deadline by more than a period; the deadlines it
             missed are skipped (never caught up in a burst) and counted in ``missed_deadlines``.

Lockstep (simulated backend only): no waiting; simulated time advances one period per cycle;
latency is 0 and compute is the cycle's wall time.
"""

from __future__ import annotations

import copy
import time
from dataclasses import dataclass, field
from typing import Callable, Protocol, Sequence

import numpy as np

from sepa.controllers.base import Controller, JointState, Reference, float_update
from sepa.drivers.base import DaqDriver, DriverError
from sepa.errors import SepaError
from sepa.guards import Guards
from sepa.output_stage import OutputStage
from sepa.realtime import DeadlineSleeper, GcGuard
from sepa.record_layout import CYCLE_N_VALUES, CYCLE_OFFSETS, N_AI, N_OUT
from sepa.signals import SignalConditioner
from sepa.states import DRIVING_STATES, STATE_CODES, State, check_transition
from sepa.trajectories import Trajectory, float_sample

#: start of each field in the flat record (record_layout.CYCLE_FIELDS), bound once for the cycle
_O_CYCLE = CYCLE_OFFSETS["cycle"][0]
_O_T = CYCLE_OFFSETS["t_s"][0]
_O_REF_T = CYCLE_OFFSETS["ref_t_s"][0]
_O_VOLTS = CYCLE_OFFSETS["volts_in"][0]
_O_Q_RAW = CYCLE_OFFSETS["q_raw_rad"][0]
_O_QD_RAW = CYCLE_OFFSETS["qd_raw_rad_s"][0]
_O_Q = CYCLE_OFFSETS["q_rad"][0]
_O_QD = CYCLE_OFFSETS["qd_rad_s"][0]
_O_Q_REF = CYCLE_OFFSETS["q_ref_rad"][0]
_O_QD_REF = CYCLE_OFFSETS["qd_ref_rad_s"][0]
_O_QDD_REF = CYCLE_OFFSETS["qdd_ref_rad_s2"][0]
_O_ERR = CYCLE_OFFSETS["error_rad"][0]
_O_ERR_RATE = CYCLE_OFFSETS["error_rate_rad_s"][0]
_O_TAU = CYCLE_OFFSETS["tau_ctrl_nm"][0]
_O_MOTOR = CYCLE_OFFSETS["tau_motor_nm"][0]
_O_COMMAND = CYCLE_OFFSETS["command_v"][0]
_O_UNITS = CYCLE_OFFSETS["card_units"][0]
_O_SAT = CYCLE_OFFSETS["saturation_mask"][0]
_O_GUARD = CYCLE_OFFSETS["guard_mask"][0]
_O_STATE = CYCLE_OFFSETS["state"][0]
_O_ENABLE = CYCLE_OFFSETS["drive_enable"][0]
_O_PERIOD = CYCLE_OFFSETS["period_s"][0]
_O_LATENCY = CYCLE_OFFSETS["latency_s"][0]
_O_DRIVER = CYCLE_OFFSETS["driver_s"][0]
_O_MISSED = CYCLE_OFFSETS["missed_deadlines"][0]
_O_COMPUTE = CYCLE_OFFSETS["compute_s"][0]
#: the field order ControlLoop.cycle builds its record in (its list display and slices rely on it)
_RECORD_ORDER = (
    "cycle t_s ref_t_s volts_in q_raw_rad qd_raw_rad_s q_rad qd_rad_s q_ref_rad qd_ref_rad_s qdd_ref_rad_s2 "
    "error_rad error_rate_rad_s tau_ctrl_nm tau_motor_nm command_v card_units saturation_mask guard_mask state "
    "drive_enable period_s latency_s compute_s driver_s missed_deadlines"
).split()
if list(CYCLE_OFFSETS) != _RECORD_ORDER:  # pragma: no cover - a layout change must change the cycle too
    raise ImportError("record_layout.CYCLE_FIELDS changed order: update ControlLoop.cycle's record (loop.py)")


class SwitchRefused(SepaError):
    """A controller switch that would not be bumpless (the message says by how much)."""


def _fmt2(x) -> str:
    return f"({float(x[0]):+.3f}, {float(x[1]):+.3f})"


@dataclass
class LoopCounters:
    cycles: int = 0
    late_cycles: int = 0
    missed_deadlines: int = 0
    consecutive_late: int = 0
    max_latency_s: float = 0.0


@dataclass
class ActiveReference:
    """A trajectory placed on the loop's time axis: reference time = loop time − t0_s."""

    trajectory: Trajectory | None  #: None for a hold (hold_q set)
    t0_s: float
    name: str
    hold_q: np.ndarray | None = None  # when set, the reference is "hold here" (zero speed)
    _f_of: Trajectory | None = field(default=None, repr=False, compare=False)  # sample_f's cache
    _f: Callable | None = field(default=None, repr=False, compare=False)

    def sample_f(self, t_s: float) -> tuple[float, float, float, float, float, float, float]:
        """:meth:`sample` as floats: (θd1, θd2, θ̇d1, θ̇d2, θ̈d1, θ̈d2, reference time), rad, rad/s,
        rad/s², s; the trajectory's float form (trajectories.float_sample), found once per trajectory."""
        tr = t_s - self.t0_s
        h = self.hold_q
        if h is not None:
            return float(h[0]), float(h[1]), 0.0, 0.0, 0.0, 0.0, tr
        trajectory = self.trajectory
        assert trajectory is not None  # a reference without hold_q has a trajectory
        f = self._f
        if trajectory is not self._f_of or f is None:
            self._f_of, self._f = trajectory, (f := float_sample(trajectory))
        return (*f(tr), tr)

    def sample(self, t_s: float) -> tuple[np.ndarray, np.ndarray, np.ndarray, float]:
        if self.hold_q is not None:
            z = np.zeros(2)
            return self.hold_q, z, z, t_s - self.t0_s
        tr = t_s - self.t0_s
        assert self.trajectory is not None  # a reference without hold_q has a trajectory
        q, qd, qdd = self.trajectory.sample(tr)
        return q, qd, qdd, tr


class CycleRecorder(Protocol):
    """What the loop records through (sepa.recorder.Recorder): never blocking, never raising."""

    hold_requested: bool

    def put_cycle(self, values: list) -> None: ...

    def put_event(self, t_s: float, kind: str, **fields) -> None: ...

    def put_status(self, t_s: float, status: dict) -> None: ...

    def status_due(self, t_s: float) -> bool: ...


@dataclass
class LoopParts:
    """Everything one loop drives; built by sepa.run from a configuration."""

    driver: DaqDriver
    signals: SignalConditioner
    controller: Controller
    output: OutputStage
    guards: Guards
    recorder: CycleRecorder
    rate_hz: float
    lockstep: bool
    read_timeout_s: float
    write_timeout_s: float
    stop_ramp_s: float


class LoopTask(Protocol):
    """What drives the loop's state between cycles (`sepa run`'s RunTask, the service's supervisor).

    ``begin(loop, t_s)`` once before the first cycle; ``after_cycle(loop, t_s) -> bool`` after every
    cycle (False ends the loop); ``while_stopping(loop, t_s)`` instead of it during a controlled
    stop's torque ramp (what must not wait for the ramp, e.g. an e-stop command);
    ``stopping`` is True once the task has begun the stop it was asked for."""

    stopping: bool

    def begin(self, loop: "ControlLoop", t_s: float) -> None: ...

    def after_cycle(self, loop: "ControlLoop", t_s: float) -> bool: ...

    def while_stopping(self, loop: "ControlLoop", t_s: float) -> None: ...


class RunTask:
    """The foreground task of `sepa run`: track the reference for ``duration_s``, then stop.

    With ``approach`` (a planned move from the measured arm to the reference's start, already the
    loop's reference), the task runs it first and starts ``trajectory`` (named ``name``) when it
    arrives; ``duration_s`` counts from there. Each segment is announced by a ``motion`` event
    (``phase`` approach | reference, ``t0_s`` the loop time it starts at).

    A task is what drives the loop's state between cycles: ``begin(loop, t_s)`` once, then
    ``after_cycle(loop, t_s) -> bool`` after every cycle (False ends the loop). The service
    supervisor is another task.
    """

    def __init__(self, duration_s: float, approach=None, trajectory=None, name: str = ""):
        self.duration_s = duration_s
        self._approach = approach
        self._then = (trajectory, name) if approach is not None else None
        #: loop time the tracked trajectory starts at, s (after the approach, when there is one)
        self.t_track0_s = 0.0
        self.stopping = False

    def while_stopping(self, loop: "ControlLoop", t_s: float) -> None:
        """Nothing reaches `sepa run` during the stop ramp (SIGINT has asked for the stop already)."""

    def begin(self, loop: "ControlLoop", t_s: float) -> None:
        rec = loop.p.recorder
        if self._approach is not None:
            move = self._approach
            rec.put_event(
                t_s,
                "motion",
                phase="approach",
                name=loop.reference.name,
                t0_s=loop.reference.t0_s,
                duration_s=move.duration_s,
                detail=move.describe(),
            )
            loop.set_state(t_s, "tracking", f"task: {loop.reference.name}")
            return
        rec.put_event(t_s, "motion", phase="reference", name=loop.reference.name, t0_s=loop.reference.t0_s)
        loop.set_state(t_s, "tracking", f"task: {loop.reference.name}")

    def after_cycle(self, loop: "ControlLoop", t_s: float) -> bool:
        if self._then is not None and loop.state == "tracking" and not loop.stop_requested:
            ref = loop.reference
            if t_s + 1.5 * loop.period_s >= ref.t0_s + self._approach.duration_s:  # the next cycle arrives
                trajectory, name = self._then
                self._then = None
                loop.start_reference(t_s, trajectory, name)
                self.t_track0_s = loop.reference.t0_s
                loop.p.recorder.put_event(
                    t_s, "motion", phase="reference", name=name, t0_s=self.t_track0_s, note="approach complete"
                )
            return True
        # tracking covers reference time 0 … duration_s
        done = self._then is None and t_s - self.t_track0_s + 0.5 * loop.period_s >= self.duration_s
        # idle: logging stopped and the arm holds (recorder.on_disk_full = "hold"); the run still ends
        if loop.state in ("tracking", "idle") and (done or loop.stop_requested):
            self.stopping = True
            if loop.state == "idle":  # not completed: the trajectory was abandoned when logging stopped
                loop.begin_stop(t_s, loop.stop_reason or "run over; the arm was held since logging stopped", "stopped")
            else:
                loop.begin_stop(
                    t_s, loop.stop_reason or "task complete", "stopped" if loop.stop_requested else "completed"
                )
        elif loop.state == "faulted" and (
            t_s + 0.5 * loop.period_s >= self.t_track0_s + self.duration_s or loop.stop_requested
        ):
            return False  # the fault latched the safe state; the log keeps every cycle until here
        return True


class ControlLoop:
    """Runs cycles at a fixed rate and owns the daemon state (tracking, faulted, stopping, …)."""

    def __init__(self, parts: LoopParts, reference: ActiveReference, clock=None):
        """``clock``: the real-time executive's clock, with ``monotonic_ns()`` and
        ``sleep_until_ns(ns)`` (default :class:`DeadlineSleeper`; a test may give a simulated one)."""
        self.p = parts
        self.clock = clock if clock is not None else DeadlineSleeper()
        self.reference = reference
        self.period_s = 1.0 / parts.rate_hz
        self.period_ns = int(round(1e9 / parts.rate_hz))
        self.counters = LoopCounters()
        self.state = State.STARTING
        self.end_state = "completed"
        self.stop_requested = False
        self.stop_reason = ""
        self._finished = False
        self._last_q: tuple[float, float] = (0.0, 0.0)  # the last measured angles, rad (a pair of floats)
        self._last_qd: tuple[float, float] = (0.0, 0.0)  # and filtered speeds, rad/s
        self._ramping = False
        self._ramp_cycles = max(1, int(round(parts.stop_ramp_s * parts.rate_hz)))
        self._ramp_left = self._ramp_cycles
        #: an InputSample taken before the loop started; cycle 0 uses it instead of reading again
        self.pending_sample = None
        self._joint_sat = np.zeros(2, dtype=bool)
        self._vals = [0.0] * CYCLE_N_VALUES
        self._last_fresh_t = 0.0
        self._last_counter: int | None = None
        self._tau: tuple[float, float] = (0.0, 0.0)  # the last cycle's law output, N·m
        self._zero_units = np.zeros(parts.output.n)
        # reference continuity and the following-error band (see _check_reference)
        self._last_qr: tuple[float, float] | None = None
        self._last_qr_t = 0.0  # the loop time _last_qr was sampled at, s
        self._last_stepwise = False
        self._last_ref: ActiveReference | None = None
        self._fe_extra = [0.0, 0.0]
        #: the controller the loop last ran and its float update (controllers.base.float_update), or None
        self._ctrl: Controller | None = None
        self._ctrl_f: Callable[..., tuple[float, float]] | None = None

    # --- state and commands (call between cycles: they take effect at the next cycle) ---------
    def set_state(self, t_s: float, new: str, reason: str = "") -> None:
        """Change state (recorded as a ``state`` event); only what states.TRANSITIONS lists."""
        if new == self.state:
            return
        check_transition(self.state, new)
        self.p.recorder.put_event(t_s, "state", **{"from": str(self.state), "to": str(new), "reason": reason})
        self.state = State(new)

    def request_stop(self, reason: str = "stop requested") -> None:
        """Controlled stop at the next cycle boundary (safe to call from a signal handler)."""
        self.stop_requested = True
        self.stop_reason = reason

    def begin_stop(self, t_s: float, reason: str, end_state: str = "stopped") -> None:
        """Hold the current reference position and ramp the torque to zero, then disable drives."""
        self.end_state = end_state
        if self.state in DRIVING_STATES:
            self.hold(t_s)
            self.start_torque_ramp()
            self.set_state(t_s, "stopping", reason)
        else:  # drives already disabled (disarmed, faulted): nothing to ramp
            self.set_state(t_s, end_state, reason)
            self._finished = True

    def start_torque_ramp(self) -> None:
        """Scale the law's torque down to zero over ``stop_ramp_s`` (whole cycles: 1, 1 − 1/n, …, 1/n),
        its integral frozen meanwhile, from the next cycle on. A ramp already running carries on.
        ``ramping`` turns False once it is done (a controlled stop then ends; a disarm disables the drives)."""
        if not self._ramping:
            self._ramping = True
            self._ramp_left = self._ramp_cycles

    def cancel_torque_ramp(self) -> None:
        """Full torque again from the next cycle on (a fault ended the ramp: the drives are off)."""
        self._ramping = False
        self._ramp_left = self._ramp_cycles

    @property
    def ramping(self) -> bool:
        return self._ramping

    def hold(self, t_s: float, q: np.ndarray | None = None) -> None:
        """Hold position: at ``q``, or where the reference is now (zero speed reference)."""
        if q is None:
            q, _, _, _ = self.reference.sample(t_s)
        self.reference.hold_q = np.array(q, dtype=float)
        self.p.controller.forget_reference()

    def start_reference(self, t_s: float, trajectory, name: str, t0_s: float | None = None) -> None:
        """Follow ``trajectory`` from now: reference time 0 is this cycle boundary, or loop time
        ``t0_s`` (s, in the past) for a move planned from the state measured then."""
        self.reference = ActiveReference(trajectory, t_s + self.period_s if t0_s is None else t0_s, name)
        self.p.controller.forget_reference()

    def switch_controller(self, t_s: float, controller: Controller) -> None:
        """Bumpless switch: the new law starts from the last measured state and the last torque the
        outputs could deliver. Raises :class:`SwitchRefused` (nothing changed) when the new law's first
        output would still differ from the current one by more than ``limits.switch_max_step_fraction``
        of a channel's peak torque."""
        # this cycle's state with this cycle's reference: the new law's output there equals the old one's
        q, qd, qdd, ref_t = self.reference.sample(t_s)
        state = JointState(np.array(self._last_q), np.array(self._last_qd))
        reference = Reference(q, qd, qdd, ref_t)
        out = self.p.output
        tau_now = out.deliverable(self._tau)
        controller.reset(t_s, state, reference, tau_prev=tau_now)
        # what the new law would command first, computed on a copy (its update has side effects)
        first = copy.deepcopy(controller).update(t_s, 0.0, state, reference, np.zeros(2, dtype=bool))
        fraction = self.p.guards.limits.switch_max_step_fraction
        step = out.motor_step_fraction(tau_now, out.deliverable(first))
        if not step <= fraction:
            raise SwitchRefused(
                f"switch refused: {controller.name}'s first output {_fmt2(first)} N·m would differ from the current "
                f"{_fmt2(tau_now)} N·m by {step:.0%} of a channel's peak torque (limits.switch_max_step_fraction = "
                f"{fraction:g}); hold the arm still, or change the new law's gains"
            )
        self.p.controller = controller

    def trip(self, t_s: float, guard: str, reason: str) -> None:
        """Trip a guard from outside the cycle (e.g. an emergency-stop command): latched, safe at once."""
        n = len(self.p.guards.trips)
        if self.p.guards.trip(t_s, guard, reason):
            self._trip_events(t_s, n)
            self.p.output.zero()
            self.p.driver.safe()

    @property
    def measured_q(self) -> np.ndarray:
        """The last cycle's joint angles as the controller got them, rad (a new array; read between cycles)."""
        return np.array(self._last_q)

    @property
    def measured_qd(self) -> np.ndarray:
        """The last cycle's filtered joint speeds, rad/s (a new array; read between cycles)."""
        return np.array(self._last_qd)

    @property
    def last_record(self) -> list:
        """The last cycle's record values in record_layout.CYCLE_FIELDS order (read between cycles; do not modify)."""
        return self._vals

    def _trip_events(self, t_s: float, n_before: int) -> None:
        for trip in self.p.guards.trips[n_before:]:
            self.p.recorder.put_event(t_s, "trip", guard=trip.guard, reason=trip.reason)
        if self.state != "faulted":
            first = self.p.guards.trips[n_before]
            self.set_state(t_s, "faulted", f"{first.guard}: {first.reason}")
            self.end_state = "faulted"
            self.cancel_torque_ramp()

    # --- one cycle ---------------------------------------------------------------------------
    def cycle(self, t_s: float, period_s: float, latency_s: float, missed: int) -> None:
        """One cycle (the module docstring's stages), on Python floats from the signals to the record.

        The per-cycle path holds every vector as a pair of floats; numpy arrays only where an
        interface takes them (a law without ``update_f``, the driver's card units). What it computes
        is held to the frozen pre-rewrite cycle (tests/reference_cycle) by tests/test_lean_equivalence.py."""
        p, g = self.p, self.p.guards
        n_trips = len(g.trips)
        perf = time.perf_counter
        c0 = perf()
        driver_s = 0.0

        # 1. inputs (the start-up sample, taken before the loop, is cycle 0's)
        sample, self.pending_sample = self.pending_sample, None
        if sample is None:
            try:
                sample = p.driver.read(p.read_timeout_s)
            except DriverError as exc:
                g.trip(t_s, "driver", f"read failed: {exc}")
        driver_s += perf() - c0

        # 2. signals
        sig = None
        if sample is not None:
            # the sample's own time, not the cycle's deadline: a late cycle is not a fast joint
            counter = sample.sample_counter
            sig = p.signals.process(sample.t_s, sample.volts, counter)
            if counter != self._last_counter:
                self._last_counter = counter
                self._last_fresh_t = t_s
            if sample.estop_open:
                g.trip(t_s, "estop", "external emergency-stop chain is open")
            if sig.faults:
                self._sensor_trips(t_s, sig)

        # 3. reference
        ref = self.reference
        qr1, qr2, qdr1, qdr2, qdd1, qdd2, ref_t = ref.sample_f(t_s)

        # 4. guards (pre)
        q_meas = None
        if sig is not None:
            q_meas = sig.q_f
            qd_meas = sig.qd_f
            g.check_state(t_s, q_meas, qd_meas)
            self._last_q = q_meas
            self._last_qd = qd_meas
        g.check_timing(t_s, self.counters.consecutive_late, t_s - self._last_fresh_t, latency_s)
        driving = self.state in DRIVING_STATES and not g.mask
        self._check_reference(t_s, ref, qr1, qr2, qdr1, qdr2, q_meas, driving)

        # 5. controller
        driving = driving and not g.mask and sig is not None
        if driving and sig is not None:
            ramping = self._ramping
            # dt = 0 freezes the integral: the ramp takes authority away and it would wind up against it
            dt_s = 0.0 if ramping else (period_s if period_s > 0.0 else self.period_s)
            ctrl = p.controller
            if ctrl is not self._ctrl:  # a new law (switch, or a test's): is its update_f its update?
                self._ctrl, self._ctrl_f = ctrl, float_update(ctrl)
            fast = self._ctrl_f
            try:
                if fast is not None:
                    t1, t2 = fast(
                        t_s, dt_s, q_meas, qd_meas, (qr1, qr2), (qdr1, qdr2), (qdd1, qdd2), ref_t, self._joint_sat
                    )
                else:
                    measured = JointState(sig.q, sig.qd)
                    reference = Reference(np.array((qr1, qr2)), np.array((qdr1, qdr2)), np.array((qdd1, qdd2)), ref_t)
                    tau = ctrl.update(t_s, dt_s, measured, reference, self._joint_sat)
                    t1, t2 = float(tau[0]), float(tau[1])
            except Exception as exc:  # noqa: BLE001 - a law that fails drives the safe state, not a crash
                g.trip(t_s, "software", f"controller {ctrl.name} raised {type(exc).__name__}: {exc}")
                driving = False
                t1 = t2 = 0.0
            else:
                if ramping:
                    r = self._ramp_left / self._ramp_cycles
                    t1 *= r
                    t2 *= r
        else:
            t1 = t2 = 0.0
        self._tau = (t1, t2)

        # 6. output stage
        out = p.output
        self._joint_sat = out.compute_f(t1, t2)

        # 7. guards (post)
        if driving:
            g.check_outputs(t_s, (t1, t2), out.saturation_mask)
        if len(g.trips) > n_trips:
            self._trip_events(t_s, n_trips)

        # 8. write, or the safe state in this same cycle
        w0 = perf()
        state = self.state
        enable = state in DRIVING_STATES and not g.mask
        if not enable:
            out.zero()
        try:
            p.driver.write(out.units if enable else self._zero_units, enable, p.write_timeout_s)
        except DriverError as exc:
            p.driver.safe()
            out.zero()
            enable = False
            if g.trip(t_s, "driver", f"write failed: {exc}"):
                self._trip_events(t_s, len(g.trips) - 1)
                state = self.state
        w1 = perf()
        driver_s += w1 - w0

        # 9. record, in record_layout.CYCLE_FIELDS order (checked against CYCLE_OFFSETS at import: _RECORD_ORDER)
        motor: Sequence[float] = out.motor_f
        command: Sequence[float] = out.command_f
        units: Sequence[float] = out.units_f
        if out.n != N_OUT:
            pad = (0.0,) * (N_OUT - out.n)
            motor, command, units = (*motor, *pad), (*command, *pad), (*units, *pad)
        if sig is not None and sample is not None:
            volts = sample.volts.tolist() if isinstance(sample.volts, np.ndarray) else list(sample.volts)
            if len(volts) != N_AI:
                volts = volts[:N_AI] if len(volts) > N_AI else volts + [0.0] * (N_AI - len(volts))
            qw1, qw2 = sig.q_raw_f
            q1, q2 = sig.q_f
            qd1, qd2 = sig.qd_f
            v = [
                self.counters.cycles, t_s, ref_t, *volts, qw1, qw2, *sig.qd_raw_f, q1, q2, qd1, qd2,
                qr1, qr2, qdr1, qdr2, qdd1, qdd2, qr1 - qw1, qr2 - qw2, qdr1 - qd1, qdr2 - qd2, t1, t2,
                *motor, *command, *units, out.saturation_mask, g.mask, STATE_CODES[state], 1 if enable else 0,
                period_s, latency_s, w1 - c0, driver_s, missed,
            ]  # fmt: skip
            self._vals = v
        else:  # no sample: the measured fields keep the last cycle's values
            v = self._vals
            v[_O_CYCLE] = self.counters.cycles
            v[_O_T] = t_s
            v[_O_REF_T] = ref_t
            v[_O_Q_REF : _O_QDD_REF + 2] = qr1, qr2, qdr1, qdr2, qdd1, qdd2
            v[_O_TAU : _O_UNITS + N_OUT] = t1, t2, *motor, *command, *units
            v[_O_SAT : _O_MISSED + 1] = (
                out.saturation_mask, g.mask, STATE_CODES[state], 1 if enable else 0,
                period_s, latency_s, w1 - c0, driver_s, missed,
            )  # fmt: skip
        p.recorder.put_cycle(v)

    def _check_reference(
        self, t_s: float, ref: ActiveReference, qr1: float, qr2: float, qdr1: float, qdr2: float, q, driving: bool
    ) -> None:
        """Reference continuity and following error while the drives are on.

        ``qr1, qr2``, ``qdr1, qdr2``: this cycle's reference angles (rad) and speeds (rad/s); ``q``: the measured
        angles (rad), None without a sample. A continuous reference may move at most what the speed
        limit allows over the loop time since the last cycle — one period, or more after skipped
        deadlines (plus the following-error band: a new motion starts at the measured arm, not at
        the old reference); a set-point reference jumps by design, and the
        following-error band then grows by the step. Neither check runs during a torque ramp, which
        takes the law's authority away on purpose. ``ref``: the loop's reference (self.reference)."""
        stepwise = ref.hold_q is None and ref.trajectory is not None and ref.trajectory.piecewise_constant
        last_qr, last_stepwise, last_t = self._last_qr, self._last_stepwise, self._last_qr_t
        new_motion = ref is not self._last_ref
        self._last_qr, self._last_stepwise, self._last_ref, self._last_qr_t = (qr1, qr2), stepwise, ref, t_s
        extra = self._fe_extra
        if new_motion:
            extra[0] = extra[1] = 0.0
            if q is not None:  # the band starts from where the arm is when the motion begins
                extra[0], extra[1] = abs(qr1 - q[0]), abs(qr2 - q[1])
        elif stepwise and last_qr is not None and (qr1 != last_qr[0] or qr2 != last_qr[1]):
            extra[0], extra[1] = abs(qr1 - last_qr[0]), abs(qr2 - last_qr[1])
        if not driving or self._ramping:
            return
        g = self.p.guards
        if last_qr is not None and not stepwise and not last_stepwise:
            elapsed = t_s - last_t  # more than a period after skipped deadlines: the reference went on meanwhile
            g.check_reference_step(
                t_s, (qr1 - last_qr[0], qr2 - last_qr[1]), elapsed if elapsed > self.period_s else self.period_s
            )
        if q is not None:
            g.check_following(t_s, (qr1, qr2), (qdr1, qdr2), q, extra)

    def _sensor_trips(self, t_s: float, sig) -> None:
        g = self.p.guards
        for fault in sig.faults:
            if fault.kind == "stale":
                g.trip(t_s, "stale", fault.describe())
            elif fault.kind in ("nan_input",):
                g.trip(t_s, "nonfinite", fault.describe())
            elif g.params.trip_on_sensor_fault:
                g.trip(t_s, "sensor", fault.describe())

    # --- between cycles ---------------------------------------------------------------------
    def _after_cycle(self, t_s: float, task) -> bool:
        """Stop ramp, status, then the task's own progression. Returns False to end the loop."""
        rec = self.p.recorder
        if rec.status_due(t_s):
            rec.put_status(t_s, self.status())
            if rec.hold_requested and self.state == "tracking":
                self.hold(t_s)
                self.set_state(
                    t_s, "idle", "logging stopped (disk full): holding position (recorder.on_disk_full = 'hold')"
                )
        if self._finished:
            return False
        if self.state == "stopping":
            task.while_stopping(self, t_s)  # what must not wait for the ramp (an e-stop command)
        if self._ramping:
            self._ramp_left -= 1
            if self._ramp_left <= 0:
                self.cancel_torque_ramp()
                if self.state == "stopping":
                    self.set_state(t_s, self.end_state, "torque ramped to zero, drives disabled")
                    # one last cycle in the end state writes (and records) the safe outputs, drives disabled
                    self._finished = True
                    return True
        if self.state == "stopping":
            return True
        return task.after_cycle(self, t_s)

    def status(self) -> dict:
        """A small status snapshot (the ~1 Hz /sepa/status record), with the driver's link statistics."""
        c = self.counters
        return {
            "state": self.state,
            "cycles": c.cycles,
            "late_cycles": c.late_cycles,
            "missed_deadlines": c.missed_deadlines,
            "max_latency_us": c.max_latency_s * 1e6,
            "controller": self.p.controller.name,
            "trajectory": self.reference.name,
            "trips": [t.as_dict() for t in self.p.guards.trips],
            "driver": self.driver_stats(),
        }

    def driver_stats(self) -> dict:
        """The driver's link statistics (round trip, retransmits, CRC errors, timeouts, …)."""
        st = self.p.driver.stats
        out = {
            "backend": self.p.driver.name,
            "cycles": st.cycles,
            "round_trip_s_last": st.round_trip_s_last,
            "retransmits": st.retransmits,
            "crc_errors": st.crc_errors,
            "timeouts": st.timeouts,
        }
        out.update({k: v for k, v in st.extra.items() if isinstance(v, (int, float, str, bool))})
        return out

    # --- executive -----------------------------------------------------------------------------
    def run(self, task: LoopTask) -> None:
        """Run cycles until ``task.after_cycle`` (or a finished stop) ends the loop."""
        p = self.p
        task.begin(self, 0.0)
        with GcGuard():
            if p.lockstep:
                self._run_lockstep(task)
            else:
                self._run_realtime(task)
        p.driver.safe()

    def _run_lockstep(self, task) -> None:
        k = 0
        running = True
        while running:
            t_s = k * self.period_s
            self.cycle(t_s, self.period_s if k else 0.0, 0.0, 0)
            self.counters.cycles += 1
            running = self._after_cycle(t_s, task)
            k += 1

    def _run_realtime(self, task) -> None:
        clock = self.clock
        period_ns = self.period_ns
        t0_ns = clock.monotonic_ns() + period_ns
        deadline_ns = t0_ns
        prev_start_ns = None
        c = self.counters
        running = True
        while running:
            clock.sleep_until_ns(deadline_ns)
            start_ns = clock.monotonic_ns()
            latency_ns = start_ns - deadline_ns
            missed = 0
            if latency_ns > period_ns:
                missed = latency_ns // period_ns  # deadlines that passed while we were late: skipped
                c.late_cycles += 1
                c.missed_deadlines += missed
                c.consecutive_late += 1
            else:
                c.consecutive_late = 0
            if latency_ns > c.max_latency_s * 1e9:
                c.max_latency_s = latency_ns / 1e9
            period_s = (start_ns - prev_start_ns) / 1e9 if prev_start_ns is not None else 0.0
            prev_start_ns = start_ns
            t_s = (deadline_ns + missed * period_ns - t0_ns) / 1e9
            self.cycle(t_s, period_s, latency_ns / 1e9, int(missed))
            c.cycles += 1
            running = self._after_cycle(t_s, task)
            deadline_ns += (missed + 1) * period_ns
