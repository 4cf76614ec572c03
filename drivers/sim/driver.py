"""``SimDriver``: the simulated rig behind the DaqDriver interface (config ``daq.backend = "sim"``).

The true plant (sepa.drivers.sim.plant) is driven through the card's output chain and observed through
its input chain (sepa.drivers.sim.card); faults (sepa.drivers.sim.faults) act on either side.

Time bases:

- ``lockstep`` (tests, benchmarks, offline runs): ``read()`` returns the inputs at the current
  simulated time t_k = k/rate_hz; ``write()`` latches the command and advances the plant exactly one
  period, so the next read is at t_{k+1}. A cycle whose write was skipped (a read following a read,
  e.g. after a guard trip and ``safe()``) advances one period at the next read with the outputs
  held, as the card would. Deterministic; runs as fast as the CPU allows.
- ``realtime``: simulated time is ``time.monotonic()`` since ``open()``; every read and write first
  advances the plant to now with the latched command held (ZOH).

Output watchdog (both time bases, the AD512's semantics): when no write came for
``sim.output_watchdog_s`` of simulated time, every output goes to 0 V and drive enable low until
the next write, so a stalled or killed control process leaves the arm unpowered, not running on.

``InputSample.t_s`` is simulated time (during a ``stale`` fault it keeps advancing while the volts
and the sample_counter stay frozen, so a loop clocked by t_s keeps a positive period).
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass

import numpy as np

from sepa.drivers.ad512.codes import DAC_CODE_MAX, DAC_LSB_V, DAC_ZERO_CODE
from sepa.drivers.base import (
    DaqDriver,
    DriverConfigError,
    DriverDisconnected,
    DriverTimeout,
    InputSample,
    clamp_card_units,
)
from sepa.drivers.sim.card import FULL_SCALE_V, N_ANALOG_INPUTS, SensorChain, dac_code, dac_volts, make_actuator
from sepa.drivers.sim.faults import FaultSchedule, check_fault_channels, parse_fault
from sepa.drivers.sim.params import SimParams
from sepa.drivers.sim.plant import make_plant
from sepa.robots import RobotModel

#: the float64 dtype object (an array of another dtype, or an equal one, takes np.asarray: the same values)
_FLOAT64 = np.dtype(np.float64)


@dataclass(frozen=True)
class ActuatorState:
    """The output side after the last write/safe (one entry per motor A, B[, C] unless noted).

    requested_units: card units as written (per motor, before the clamp); clamped: the driver's
    ±1 clamp (or a NaN) changed them; dac_codes: offset-binary codes; dac_volts: D/A output, V;
    currents_a: amplifier currents, A (0 for an ideal torque source); motor_torques_nm: N·m;
    saturated: the amplifier limited the current; current_limit_a: limit in force, A;
    folded_back: the i²t foldback is active; thermal_a2: i²t state, A²;
    generalized_torques_nm: the motors' torques on the two coordinates, N·m;
    disturbance_nm: external generalised torque applied, N·m; drive_enable: the enable output.
    """

    requested_units: tuple[float, ...]
    clamped: tuple[bool, ...]
    dac_codes: tuple[int, ...]
    dac_volts: tuple[float, ...]
    currents_a: tuple[float, ...]
    motor_torques_nm: tuple[float, ...]
    saturated: tuple[bool, ...]
    current_limit_a: tuple[float, ...]
    folded_back: tuple[bool, ...]
    thermal_a2: tuple[float, ...]
    generalized_torques_nm: tuple[float, float]
    disturbance_nm: tuple[float, float]
    drive_enable: bool


class SimDriver(DaqDriver):
    """Simulated DAQ card + rig. ``robot`` is the plant's *true* model (built from ``[robot]``).

    The model's own friction terms are dropped (``robot.without_friction()``): the simulator's
    stick–slip friction from ``params.friction`` is the only friction. Rotor inertia and the
    payload of ``params`` are added to it. 8 analog inputs; one analog output per motor.
    """

    name = "sim"
    n_analog_inputs = N_ANALOG_INPUTS

    def __init__(
        self, params: SimParams, robot: RobotModel, rate_hz: float, clock=time.monotonic, card_watchdog: bool = True
    ):
        """``clock``: the realtime time base, s (``time.monotonic``; a test may give a simulated one).
        ``card_watchdog``: this simulated card's own output watchdog (``sim.output_watchdog_s``); an
        emulated card (AD512, CAN bridge) that drives this simulator as its plant has its own, and
        turns this one off."""
        super().__init__()
        self._clock = clock
        if not (isinstance(rate_hz, (int, float)) and math.isfinite(rate_hz) and rate_hz > 0.0):
            raise DriverConfigError(f"sim: rate_hz must be a positive finite number, got {rate_hz!r}")
        self.params = params
        self.rate_hz = float(rate_hz)
        self.period_s = 1.0 / self.rate_hz
        self._realtime = params.time_base == "realtime"
        if params.actuation_delay_s >= self.period_s:
            raise DriverConfigError(
                f"sim.actuation_delay_s = {params.actuation_delay_s} s must be below one period "
                f"({self.period_s} s at {self.rate_hz:g} Hz)"
            )
        if card_watchdog and params.output_watchdog_s < 2.0 * self.period_s:
            raise DriverConfigError(
                f"sim.output_watchdog_s = {params.output_watchdog_s} s must be at least two "
                f"periods ({2.0 * self.period_s:g} s at {self.rate_hz:g} Hz), else it expires between writes"
            )
        n = robot.n_motors
        self.n_analog_outputs = n
        try:
            rotor = params.rotor_inertias(n)
            act_params = params.actuator_list(n)
            self._motor_ao = params.motor_outputs(n)
        except ValueError as exc:
            raise DriverConfigError(f"{exc} ({robot.kind}: motors {', '.join(robot.motors)})") from None
        # motor → generalised torque map B (2 × n), from the model's own distribution
        cols = [robot.generalized_torques([1.0 if i == m else 0.0 for i in range(n)]) for m in range(n)]
        self._b_map = tuple((float(c[0]), float(c[1])) for c in cols)
        r11 = sum(j * c[0] * c[0] for j, c in zip(rotor, self._b_map))
        r12 = sum(j * c[0] * c[1] for j, c in zip(rotor, self._b_map))
        r22 = sum(j * c[1] * c[1] for j, c in zip(rotor, self._b_map))
        self._rotor_matrix = (r11, r12, r22)
        self._actuators = [make_actuator(p) for p in act_params]
        self._base_model = robot.without_friction()
        self._payload_kg = params.payload_kg
        fr = params.friction
        try:
            self._plant = make_plant(
                self._base_model.with_tip_payload(self._payload_kg),
                self._rotor_matrix,
                fr.static_nm,
                fr.kinetic,
                fr.viscous_nms,
                params.initial_q_rad,
                params.initial_qd_rad_s,
                params.integrator_step_s,
                effects=params.effects,
            )
        except ValueError as exc:  # e.g. sim.effects that do not fit this robot
            raise DriverConfigError(f"sim: {exc}") from None
        self._sensors = SensorChain(params.sensors, params.channels, params.seed, params.analog_filters)
        self._sensors.attach(self._plant)  # analogue filters, advanced with the plant (issue 14)
        self._quantise = params.sensors.quantise
        self._faults = FaultSchedule(params.faults)
        self._fault_list = self._faults.entries  # empty: no fault can act (the lean path's per-cycle test)
        self._t = 0.0
        for i, fault in enumerate(params.faults):
            self._check_output_channel(fault, f"sim.faults[{i}]")
        self._enable_mask = 1 << params.channels.drive_enable_bit
        # outputs (per analog-output channel), latched
        self._units = [0.0] * n
        self._clamped = [False] * n
        self._requested = [0.0] * n
        self._enable = False
        self._dist = (0.0, 0.0)
        self._motor_out: list[tuple] = []
        self._latch_outputs()
        # time and sampling
        self._k = 0
        self._t = 0.0
        self._tp = 0.0  # simulated time the plant has been integrated to, s
        self._last_write_tp = 0.0  # plant time of the last write (the output watchdog's start), s
        self._watchdog_s = params.output_watchdog_s if card_watchdog else math.inf
        self._watchdog_expired = False
        #: times the output watchdog zeroed the outputs (no write for sim.output_watchdog_s)
        self.watchdog_expiries = 0
        self._t0_monotonic = 0.0
        self._last_op = ""
        self._counter = 0
        self._last_sample: InputSample | None = None
        self._open = False
        #: write() may take _write_lean (lockstep, no actuation delay; checked per cycle: no fault)
        self._lean = not self._realtime and params.actuation_delay_s == 0.0
        self._lean_motors = tuple(zip(self._actuators, self._motor_ao, self._b_map))
        self._tach_on_links = self._plant.tach_on_links

    # --- lifecycle ---------------------------------------------------------------------------
    def open(self) -> None:
        """Connect; in realtime the simulated clock continues from t_s."""
        if self._realtime:
            self._t0_monotonic = self._clock() - self._t
        self._last_write_tp = self._tp
        self._open = True

    def close(self) -> None:
        self.safe()
        self._open = False

    def _check_open(self) -> None:
        if not self._open:
            raise DriverDisconnected("sim driver is not open: call open() first")

    # --- the cycle ---------------------------------------------------------------------------
    def read(self, timeout_s: float = 0.0) -> InputSample:
        """Sample every input at the current simulated time. Raises DriverError on a timeout fault."""
        if not self._open:
            self._check_open()
        if self._realtime:
            self._advance_to_now()
        elif self._last_op == "read":
            self._advance_period()  # this cycle's write was skipped: outputs held
        self._last_op = "read"
        t = self._t
        p = self._plant
        if self._fault_list:
            eff = self._faults.sensor_effects(t)
            if eff.read_timeout:
                self.stats.timeouts += 1
                raise DriverTimeout(f"sim: no answer from the card at t = {t:.6f} s (read_timeout fault)")
            if eff.stale and self._last_sample is not None:
                last = self._last_sample
                return InputSample(t_s=t, volts=last.volts.copy(), sample_counter=last.sample_counter)
            volts = self._sensors.sample(p.q1, p.q2, *p.tach_rates(), eff)
        elif self._tach_on_links:  # no fault scheduled: sample(…, no effects), the tachs on the link rates
            volts = self._sensors.sample_clean(p.q1, p.q2, p.v1, p.v2)
        else:
            volts = self._sensors.sample_clean(p.q1, p.q2, *p.tach_rates())
        self._counter += 1
        sample = InputSample(t, np.array(volts), 0, self._counter)  # t_s, volts, digital_in, sample_counter
        self._last_sample = sample
        return sample

    def write(self, card_units: np.ndarray, drive_enable: bool, timeout_s: float = 0.0) -> None:
        """Latch every analog output (card units, clamped to ±1, NaN → 0) and drive enable.

        Lockstep: then advance the plant one period. Raises DriverError('config') on a wrong
        number of outputs, DriverError('timeout') on a write_timeout fault (nothing latched).
        """
        if not self._open:
            self._check_open()
        if type(card_units) is np.ndarray and card_units.dtype is _FLOAT64 and card_units.ndim == 1:
            values = card_units.tolist()
        else:
            values = np.asarray(card_units, dtype=float).ravel().tolist()
        if len(values) != self.n_analog_outputs:
            raise DriverConfigError(
                f"sim: write got {len(values)} analog outputs, the card has {self.n_analog_outputs}"
            )
        if self._lean and not self._fault_list:
            tp = self._tp  # and _integrate's watchdog test with the last write now:
            if not tp + self._watchdog_s - tp < self.period_s:
                self._write_lean(values, drive_enable)
                return
        if self._realtime:
            self._advance_to_now()
        if self._faults.write_timeout(self._t):
            self.stats.timeouts += 1
            raise DriverTimeout(
                f"sim: the card did not acknowledge the write at t = {self._t:.6f} s (write_timeout fault)"
            )
        delay = self.params.actuation_delay_s
        if delay > 0.0 and not self._realtime:
            self._integrate(delay)  # the previous outputs act until this cycle's are latched
        units, clamped, requested = self._units, self._clamped, self._requested
        for i, x in enumerate(values):
            requested[i] = x
            units[i], clamped[i] = clamp_card_units(x)
        self._enable = bool(drive_enable)
        self._watchdog_expired = False
        self._last_write_tp = self._tp
        self._latch_outputs()
        self.stats.cycles += 1
        if not self._realtime:
            self._advance_period(self.period_s - delay)
            self._last_op = "write"

    def _write_lean(self, values: list[float], drive_enable: bool) -> None:
        """``write()``'s general path for its common case, in one function and one pass over the
        motors: lockstep, no actuation delay, no fault scheduled (so no write timeout, no output
        fault, no disturbance, the configured payload), and a card watchdog that cannot expire
        inside the period (write() checks these).

        Per motor (``motor_ao`` is a permutation: each output channel once): clamp_card_units,
        _latch_outputs' D/A and amplifier (dac_code and dac_volts written out), the generalised
        torques summed as _generalized sums them, and the amplifier's i²t step (``heat``) — taken
        here rather than after the plant's step because it only changes the amplifier's own state
        for the next latch, not this period's latched torque. Then the period's integration
        without the _advance_period → _integrate → _integrate_held → _apply_plant_inputs chain.
        The same operations in the same order: tests/test_simcycle_driver.py runs it against the
        general path (``_lean = False``) value for value.
        """
        units, clamped, requested = self._units, self._clamped, self._requested
        enable = self._enable = bool(drive_enable)
        self._watchdog_expired = False
        self._last_write_tp = tp = self._tp
        quantise = self._quantise
        dt = self.period_s
        floor = math.floor
        out = []
        g1 = g2 = 0.0
        changed = False
        for act, ao, (b1, b2) in self._lean_motors:
            x = requested[ao] = values[ao]
            if x != x:  # clamp_card_units
                x, clamped[ao] = 0.0, True
            elif x > 1.0:
                x, clamped[ao] = 1.0, True
            elif x < -1.0:
                x, clamped[ao] = -1.0, True
            else:
                clamped[ao] = False
            units[ao] = x
            v = x * FULL_SCALE_V
            if v != v:  # dac_code
                code = DAC_ZERO_CODE
            elif v >= 10.0:
                code = DAC_CODE_MAX
            elif v <= -10.0:
                code = 0
            else:
                code = floor(4096.0 * (v + 10.0) / 20.0 + 0.5)
                if code > DAC_CODE_MAX:
                    code = DAC_CODE_MAX
            if quantise:
                v = code * DAC_LSB_V - 10.0  # dac_volts (the code is in range)
            current, torque, sat = act.output(v, enable)
            out.append((code, v, current, torque, sat))
            g1 += b1 * torque
            g2 += b2 * torque
            if act.heat(current, dt):
                changed = True
        self._motor_out = out
        self.stats.cycles += 1
        self._tp = tp + dt
        if self.params.payload_kg != self._payload_kg:  # a payload fault was cleared
            self._set_payload(self.params.payload_kg)
        self._dist = (0.0, 0.0)
        plant = self._plant
        plant.set_torque(g1 + 0.0, g2 + 0.0, (g1, g2))
        plant.advance(dt)
        if changed:  # the foldback limit changed: the next period's currents
            self._latch_outputs()
        self._k += 1
        self._t = self._k * self.period_s
        self._last_op = "write"

    def safe(self) -> None:
        """Outputs 0, drive enable low (amplifiers inhibited). Never raises; does not advance time."""
        try:
            if self._realtime and self._open:
                self._advance_to_now()
        except Exception:  # noqa: BLE001 - the safe state must be reached whatever happened
            pass
        try:
            n = self.n_analog_outputs
            self._units = [0.0] * n
            self._clamped = [False] * n
            self._requested = [0.0] * n
            self._enable = False
            self._latch_outputs()
        except Exception:  # noqa: BLE001
            self._enable = False

    # --- fault injection ---------------------------------------------------------------------
    def inject(self, kind: str, **fields):
        """Add a fault now (t_start_s defaults to the current simulated time). Returns the spec.

        Raises ValueError (a pydantic ValidationError naming the field) on a bad kind or field.
        """
        fields.setdefault("t_start_s", self._t)
        fault = parse_fault({"kind": kind, **fields})
        ch = self.params.channels
        check_fault_channels(fault, ch.pot_ai, ch.tach_ai, f"inject({kind!r})")
        self._check_output_channel(fault, f"inject({kind!r})")
        self._faults.add(fault)
        if kind in ("output_reversed", "output_dead"):
            self._latch_outputs()
        return fault

    def _check_output_channel(self, fault, where: str) -> None:
        if fault.kind in ("output_reversed", "output_dead") and fault.channel >= self.n_analog_outputs:
            raise DriverConfigError(
                f"{where}.channel: {fault.kind} needs an analog-output channel 0 … "
                f"{self.n_analog_outputs - 1} (one per motor), got {fault.channel}"
            )

    def clear_faults(self) -> None:
        """Remove every fault, scheduled or injected (the payload returns to sim.payload_kg)."""
        self._faults.clear()

    @property
    def faults(self) -> tuple:
        return self._faults.faults

    # --- views for tests and diagnostics ---------------------------------------------------
    @property
    def t_s(self) -> float:
        """Current simulated time, s."""
        return self._t

    @property
    def true_q(self) -> np.ndarray:
        """True joint angles, rad."""
        return np.array([self._plant.q1, self._plant.q2])

    @property
    def true_qd(self) -> np.ndarray:
        """True joint rates, rad/s."""
        return np.array([self._plant.v1, self._plant.v2])

    @property
    def stuck(self) -> tuple[bool, bool]:
        """Joints held by static friction now."""
        return self._plant.stuck

    @property
    def true_payload_kg(self) -> float:
        return self._payload_kg

    @property
    def true_model(self) -> RobotModel:
        """The rigid-body model in force (frictionless, payload included, rotor inertia excluded)."""
        return self._base_model.with_tip_payload(self._payload_kg)

    @property
    def rotor_inertia_matrix_kgm2(self) -> np.ndarray:
        """Rotor inertia reflected onto the coordinates, kg·m² (2×2)."""
        r11, r12, r22 = self._rotor_matrix
        return np.array([[r11, r12], [r12, r22]])

    @property
    def kinetic_energy_j(self) -> float:
        """Kinetic energy of the plant (links and rotors), J."""
        return self._plant.kinetic_energy()

    @property
    def digital_out(self) -> int:
        """The digital output port (drive-enable bit set when enabled)."""
        return self._enable_mask if self._enable else 0

    @property
    def actuator(self) -> ActuatorState:
        """Output-side state after the last write/safe."""
        out = self._motor_out
        g1, g2 = self._generalized()
        return ActuatorState(
            requested_units=tuple(self._requested[a] for a in self._motor_ao),
            clamped=tuple(self._clamped[a] for a in self._motor_ao),
            dac_codes=tuple(o[0] for o in out),
            dac_volts=tuple(o[1] for o in out),
            currents_a=tuple(o[2] for o in out),
            motor_torques_nm=tuple(o[3] for o in out),
            saturated=tuple(o[4] for o in out),
            current_limit_a=tuple(a.limit_a for a in self._actuators),
            folded_back=tuple(a.folded for a in self._actuators),
            thermal_a2=tuple(a.thermal_a2 for a in self._actuators),
            generalized_torques_nm=(g1, g2),
            disturbance_nm=self._dist,
            drive_enable=self._enable,
        )

    # --- internals ---------------------------------------------------------------------------
    def _latch_outputs(self) -> None:
        """Recompute D/A, amplifier currents and motor torques from the latched command."""
        out = []
        quantise = self._quantise
        faults = self._faults
        any_fault = bool(self._fault_list)
        units, motor_ao, enable = self._units, self._motor_ao, self._enable
        for m, act in enumerate(self._actuators):
            ao = motor_ao[m]
            v = units[ao] * FULL_SCALE_V
            if any_fault:  # a reversed or dead channel acts behind the D/A, on the wire to the amplifier
                v *= faults.output_gain(ao, self._t)
            code = dac_code(v)
            if quantise:
                v = dac_volts(code)
            current, torque, sat = act.output(v, enable)
            out.append((code, v, current, torque, sat))
        self._motor_out = out

    def _generalized(self) -> tuple[float, float]:
        g1 = g2 = 0.0
        for (b1, b2), o in zip(self._b_map, self._motor_out):
            g1 += b1 * o[3]
            g2 += b2 * o[3]
        return g1, g2

    def _apply_plant_inputs(self, t: float) -> None:
        if self._fault_list:
            faults = self._faults
            self._set_payload(faults.payload_kg(t, self.params.payload_kg))
            self._dist = dist = faults.disturbance_nm(t)
        else:
            self._set_payload(self.params.payload_kg)
            self._dist = dist = (0.0, 0.0)
        g1, g2 = self._generalized()
        self._plant.set_torque(g1 + dist[0], g2 + dist[1], motor_nm=(g1, g2))

    def _set_payload(self, payload_kg: float) -> None:
        """The plant's model with this tip payload (kg), rebuilt only when it changes."""
        if payload_kg != self._payload_kg:
            self._payload_kg = payload_kg
            self._plant.set_model(self._base_model.with_tip_payload(payload_kg))

    def _integrate(self, dt: float) -> None:
        if not self._watchdog_expired:
            left = self._last_write_tp + self._watchdog_s - self._tp
            if left < dt:  # the card's watchdog expires inside this interval: outputs off from then on
                if left > 0.0:
                    self._integrate_held(left)
                    dt -= left
                self._expire_watchdog()
        if dt > 0.0:
            self._integrate_held(dt)

    def _expire_watchdog(self) -> None:
        """No write for sim.output_watchdog_s: every output 0 V, drive enable low, until the next write."""
        self._watchdog_expired = True
        if self._enable or any(self._units):
            self.watchdog_expiries += 1
        self._units = [0.0] * self.n_analog_outputs
        self._enable = False
        self._latch_outputs()

    def _integrate_held(self, dt: float) -> None:
        """Integrate dt seconds with the latched outputs held."""
        self._tp += dt
        self._apply_plant_inputs(self._t)
        self._plant.advance(dt)
        changed = False
        for act, o in zip(self._actuators, self._motor_out):
            if act.heat(o[2], dt):
                changed = True
        if changed:
            self._latch_outputs()

    def _advance_period(self, dt: float | None = None) -> None:
        """Integrate to the next period boundary (``dt``: what remains of the period, s)."""
        self._integrate(self.period_s if dt is None else dt)
        self._k += 1
        self._t = self._k * self.period_s

    def _advance_to_now(self) -> None:
        now = self._clock() - self._t0_monotonic
        dt = now - self._t
        if dt > 0.0:
            self._integrate(dt)
            self._t = now
