"""Parameters of the simulated rig (config section ``[sim]``): the plant's *truth*.

Everything the simulator needs beyond the rigid-body model (which the caller passes in as a
``sepa.robots.RobotModel`` built from ``[robot]``): initial state, integrator, rotor inertia,
friction, the actuator chain per output channel, the sensors and their calibration, the channel
map, scheduled faults and the true payload. Every default is the experimental rig's value
(docs/domain/rig.md). ``ideal = true`` changes the *defaults* (not explicitly given values) to
an ideal plant: no rotor inertia, no friction, no noise, no quantisation.
"""

from __future__ import annotations

import math
from typing import Annotated, Any, Literal, Union

from pydantic import BaseModel, ConfigDict, Discriminator, Field, Tag, field_validator, model_validator

from sepa.drivers.sim.faults import N_ANALOG_INPUTS, FaultSpec, check_fault_channels

#: Rig defaults (docs/domain/rig.md).
RIG_ROTOR_INERTIA_KGM2 = 1.3e-4
RIG_STATIC_FRICTION_NM = (0.09, 0.10)
RIG_VISCOUS_NMS = (0.01, 0.01)
RIG_KA_A_PER_V = 1.2
RIG_KT_NM_PER_A = 0.23
RIG_PEAK_CURRENT_A = 5.6
RIG_CONTINUOUS_CURRENT_A = 2.2
RIG_POT_RAD_PER_V = 0.2967
RIG_POT_CENTER_RAD = (math.pi / 2.0, math.pi)
RIG_TACH_RAD_S_PER_V = 7.48

#: Bounds on the simulated truth: far beyond any rig, small enough that the plant stays finite.
MAX_FRICTION = 1000.0  # N·m, N·m·s/rad
MAX_NOISE_V = 10.0  # V RMS: the whole ±10 V range
MAX_PAYLOAD_KG = 1000.0
MAX_ROTOR_INERTIA_KGM2 = 10.0
MAX_DISTURBANCE_NM = 1000.0  # external torque of a 'disturbance' fault, N·m


def _finite(values, what: str):
    for v in values if isinstance(values, (tuple, list)) else (values,):
        if not math.isfinite(v):
            raise ValueError(f"{what} must be finite, got {v}")
    return values


def _check_fault_magnitudes(fault, where: str) -> None:
    """A scheduled fault's sizes stay physical, so the simulated plant stays finite."""
    torque = getattr(fault, "torque_nm", None)
    if torque is not None and any(not math.isfinite(t) or abs(t) > MAX_DISTURBANCE_NM for t in torque):
        raise ValueError(f"{where}.torque_nm must be within ±{MAX_DISTURBANCE_NM:g} N·m per joint, got {list(torque)}")
    rms = getattr(fault, "rms_v", None)
    if rms is not None and not rms <= MAX_NOISE_V:
        raise ValueError(f"{where}.rms_v must be at most {MAX_NOISE_V:g} V RMS, got {rms}")
    payload = getattr(fault, "payload_kg", None)
    if payload is not None and not payload <= MAX_PAYLOAD_KG:
        raise ValueError(f"{where}.payload_kg must be at most {MAX_PAYLOAD_KG:g} kg, got {payload}")
    for name in ("t_start_s", "t_end_s"):
        t = getattr(fault, name, None)
        if t is not None and not math.isfinite(t):
            raise ValueError(f"{where}.{name} must be finite, got {t}")


class FrictionParams(BaseModel):
    """Joint friction per generalised coordinate (the rig's identified values, docs/domain/rig.md#friction).

    Stick–slip: a joint at rest stays stuck while the torque needed to hold it is at most
    ``static_nm``; slipping, it feels ``kinetic_nm·sgn(q̇) + viscous_nms·q̇``.
    """

    model_config = ConfigDict(extra="forbid", frozen=True, allow_inf_nan=False)

    static_nm: tuple[float, float] = Field(
        RIG_STATIC_FRICTION_NM, description="breakaway (static) friction per joint, N·m"
    )
    kinetic_nm: tuple[float, float] | None = Field(
        None, description="kinetic Coulomb friction per joint, N·m; default = static_nm"
    )
    viscous_nms: tuple[float, float] = Field(RIG_VISCOUS_NMS, description="viscous friction per joint, N·m·s/rad")

    @model_validator(mode="after")
    def _physical(self) -> "FrictionParams":
        for name in ("static_nm", "kinetic_nm", "viscous_nms"):
            vals = getattr(self, name)
            if vals is None:
                continue
            _finite(vals, name)
            if min(vals) < 0.0 or max(vals) > MAX_FRICTION:
                raise ValueError(f"{name} must be within 0…{MAX_FRICTION:g} per joint, got {list(vals)}")
        for j, (fk, fs) in enumerate(zip(self.kinetic, self.static_nm)):
            if fk > fs:
                raise ValueError(
                    f"kinetic_nm[{j}] = {fk} N·m exceeds static_nm[{j}] = {fs} N·m (kinetic friction cannot exceed breakaway)"
                )
        return self

    @property
    def kinetic(self) -> tuple[float, float]:
        """Kinetic Coulomb friction actually used, N·m."""
        return self.static_nm if self.kinetic_nm is None else self.kinetic_nm


class AmplifierParams(BaseModel):
    """A PWM amplifier in current mode driving a DC motor (docs/domain/rig.md#amplifiers: MAX 250 class, S642 motor).

    current = ka·V (V = D/A output volts), limited to ±peak_current_a; torque = kt·current.
    Continuous-current policy ``foldback`` (i²t): a thermal state x (A²) follows the squared
    current through a first-order lag, ``dx/dt = (I² − x)/thermal_time_constant_s``; when x reaches
    continuous_current_a² the limit folds back to continuous_current_a, and returns to the peak
    once x falls below foldback_release_fraction·continuous_current_a². With the defaults a cold
    drive delivers the peak for −τ·ln(1 − (2.2/5.6)²) ≈ 1.7 s before folding back; any mean
    current below the continuous limit never folds back. ``none``: the peak limit only.
    """

    model_config = ConfigDict(extra="forbid", frozen=True, allow_inf_nan=False)

    kind: Literal["amplifier"] = "amplifier"
    ka_a_per_v: float = Field(RIG_KA_A_PER_V, ge=1e-3, le=100.0, description="transconductance, A/V, 0.001…100")
    kt_nm_per_a: float = Field(
        RIG_KT_NM_PER_A, ge=1e-4, le=100.0, description="motor torque constant, N·m/A, 0.0001…100"
    )
    peak_current_a: float = Field(
        RIG_PEAK_CURRENT_A, ge=1e-3, le=1000.0, description="peak current limit, A, 0.001…1000"
    )
    continuous_current_a: float = Field(
        RIG_CONTINUOUS_CURRENT_A, ge=1e-3, le=1000.0, description="continuous (mean) current limit, A, 0.001…1000"
    )
    continuous_limit: Literal["foldback", "none"] = Field(
        "foldback", description="continuous-current policy (i²t foldback or none)"
    )
    thermal_time_constant_s: float = Field(
        10.0, ge=1e-3, le=1e5, description="i²t thermal time constant, s, 0.001…100000"
    )
    foldback_release_fraction: float = Field(
        0.9, gt=0, lt=1, description="foldback releases when x < this × continuous², 1"
    )

    @model_validator(mode="after")
    def _limits(self) -> "AmplifierParams":
        if self.continuous_current_a > self.peak_current_a:
            raise ValueError(
                f"continuous_current_a ({self.continuous_current_a} A) exceeds peak_current_a ({self.peak_current_a} A)"
            )
        return self


class IdealTorqueParams(BaseModel):
    """An ideal torque source (design studies): torque = card units × full_scale_nm, no limits."""

    model_config = ConfigDict(extra="forbid", frozen=True, allow_inf_nan=False)

    kind: Literal["ideal_torque"] = "ideal_torque"
    full_scale_nm: float = Field(ge=1e-3, le=1e4, description="motor torque at card units ±1 (±10 V), N·m, 0.001…10000")


def _actuator_kind(value: Any) -> str | None:
    if isinstance(value, dict):
        return value.get("kind", "amplifier")
    return getattr(value, "kind", None)


ActuatorParams = Annotated[
    Union[Annotated[AmplifierParams, Tag("amplifier")], Annotated[IdealTorqueParams, Tag("ideal_torque")]],
    Discriminator(_actuator_kind),
]


class SensorParams(BaseModel):
    """Potentiometers and tachometers as the card sees them, and the card's converters.

    Potentiometer: V = wrap(q − pot_center_rad)/pot_rad_per_v, pinned at ±10 V beyond the
    electrical travel (one-turn pot: the angle wraps at ±π about the centre). Tachometer:
    V = q̇/tach_rad_s_per_v. Each channel adds white Gaussian noise (seeded); the A/D clips to
    ±10 V and, with ``quantise``, rounds to 12-bit two's complement (LSB 20/4096 V). ``quantise``
    also applies the 12-bit offset-binary D/A quantisation to the outputs.
    """

    model_config = ConfigDict(extra="forbid", frozen=True, allow_inf_nan=False)

    pot_rad_per_v: tuple[float, float] = Field(
        (RIG_POT_RAD_PER_V,) * 2, description="potentiometer gain per channel, rad/V"
    )
    pot_center_rad: tuple[float, float] = Field(RIG_POT_CENTER_RAD, description="angle read as 0 V per channel, rad")
    tach_rad_s_per_v: tuple[float, float] = Field(
        (RIG_TACH_RAD_S_PER_V,) * 2, description="tachometer gain per channel, rad/s per V"
    )
    pot_noise_v: float = Field(
        0.002, ge=0, le=MAX_NOISE_V, description=f"potentiometer noise, V RMS, 0…{MAX_NOISE_V:g}"
    )
    tach_noise_v: float = Field(
        0.03, ge=0, le=MAX_NOISE_V, description=f"tachometer noise (amplifier PWM pickup), V RMS, 0…{MAX_NOISE_V:g}"
    )
    adc_noise_v: float = Field(
        0.001, ge=0, le=MAX_NOISE_V, description=f"A/D noise floor on unused and open inputs, V RMS, 0…{MAX_NOISE_V:g}"
    )
    quantise: bool = Field(True, description="12-bit quantisation of the A/D (±10 V) and D/A")

    @field_validator("pot_rad_per_v", "tach_rad_s_per_v")
    @classmethod
    def _gain(cls, v, info):
        _finite(v, info.field_name)
        if any(not 1e-4 <= abs(g) <= 1000.0 for g in v):
            raise ValueError(f"{info.field_name}: |gain| must be within 0.0001…1000 per channel, got {list(v)}")
        return v

    @field_validator("pot_center_rad")
    @classmethod
    def _center(cls, v, info):
        _finite(v, info.field_name)
        if any(abs(c) > 100.0 for c in v):
            raise ValueError(f"{info.field_name} must be within ±100 rad per channel, got {list(v)}")
        return v


class ChannelMap(BaseModel):
    """Which card channel carries which signal (docs/domain/rig.md#channel-map defaults)."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    pot_ai: tuple[int, int] = Field((0, 1), description="analog inputs of potentiometers 1, 2")
    tach_ai: tuple[int, int] = Field((2, 3), description="analog inputs of tachometers 1, 2")
    motor_ao: tuple[int, ...] | None = Field(
        None, description="analog output driving motor A, B[, C]; default 0, 1[, 2]"
    )
    drive_enable_bit: int = Field(0, ge=0, le=7, description="digital-output bit of the drive enable")

    @model_validator(mode="after")
    def _distinct(self) -> "ChannelMap":
        used = list(self.pot_ai) + list(self.tach_ai)
        for name in ("pot_ai", "tach_ai"):
            for ch in getattr(self, name):
                if not 0 <= ch < N_ANALOG_INPUTS:
                    raise ValueError(f"{name}: channel {ch} is not an analog input 0…{N_ANALOG_INPUTS - 1}")
        if len(set(used)) != len(used):
            raise ValueError(
                f"pot_ai {list(self.pot_ai)} and tach_ai {list(self.tach_ai)} must be four distinct channels"
            )
        if self.motor_ao is not None and sorted(self.motor_ao) != list(range(len(self.motor_ao))):
            raise ValueError(f"motor_ao {list(self.motor_ao)} must be a permutation of 0…{len(self.motor_ao) - 1}")
        return self


class AnalogFilterParams(BaseModel):
    """First-order analogue low-pass filters ahead of the A/D (sepa.drivers.sim.analog), per channel.

    ``None`` (the default, the daemon's recommended rig): no analogue filter on that signal. The
    source filtered its tachometers at 50 Hz this way in the robust-control work (100 Hz sampling),
    which a digital filter cannot do (50 Hz is the Nyquist frequency there). The sensor noise
    (``sensors.*_noise_v``) is added after the filter: its level is what the A/D sees, the only
    level a rig log can measure (``sepa identify``).
    """

    model_config = ConfigDict(extra="forbid", frozen=True)

    pot_cutoff_hz: tuple[float, float] | None = Field(
        None, description="cut-off per potentiometer channel, Hz (none: unfiltered)"
    )
    tach_cutoff_hz: tuple[float, float] | None = Field(
        None, description="cut-off per tachometer channel, Hz (none: unfiltered)"
    )

    @field_validator("pot_cutoff_hz", "tach_cutoff_hz")
    @classmethod
    def _positive(cls, v, info):
        if v is not None:
            _finite(v, info.field_name)
            if min(v) <= 0.0:
                raise ValueError(f"{info.field_name} must be > 0 Hz per channel, got {list(v)}")
        return v


class ComplianceParams(BaseModel):
    """Joint compliance: a spring–damper between each motor's rotor and its link (off by default).

    The source names link and joint flexibility as an error source without sizing it. With it on,
    each rotor (``sim.rotor_inertia_kgm2``) becomes its own body, coupled to its link coordinate by
    ``τ = k·(θ_m − q) + c·(θ̇_m − q̇)``; the tachometer (in the motor) reads the rotor's speed, the
    potentiometer the link's angle. Direct drive only (one motor per coordinate).
    """

    model_config = ConfigDict(extra="forbid", frozen=True)

    stiffness_nm_per_rad: tuple[float, float] = Field(description="spring stiffness per drive, N·m/rad")
    damping_nms_per_rad: tuple[float, float] = Field((0.0, 0.0), description="spring damping per drive, N·m·s/rad")

    @model_validator(mode="after")
    def _physical(self) -> "ComplianceParams":
        _finite(self.stiffness_nm_per_rad, "stiffness_nm_per_rad")
        _finite(self.damping_nms_per_rad, "damping_nms_per_rad")
        if min(self.stiffness_nm_per_rad) <= 0.0:
            raise ValueError(f"stiffness_nm_per_rad must be > 0 per drive, got {list(self.stiffness_nm_per_rad)}")
        if min(self.damping_nms_per_rad) < 0.0:
            raise ValueError(f"damping_nms_per_rad must be >= 0 per drive, got {list(self.damping_nms_per_rad)}")
        return self


class UnactuatedFrictionParams(BaseModel):
    """Friction of the unactuated (passive) joints, acting on the relative angle θ2 − θ1.

    The rig's identified dry friction (0.09, 0.10) N·m was measured one motor at a time with the
    other motor off (docs/domain/rig.md), i.e. with the other link held by its own friction, so every
    breakaway read the driven joint's friction *plus* this one. ``split = true`` (default) keeps
    those readings: the per-joint static and kinetic friction are reduced by this amount.
    """

    model_config = ConfigDict(extra="forbid", frozen=True)

    static_nm: float = Field(0.0, ge=0, description="breakaway friction on θ2 − θ1, N·m")
    kinetic_nm: float | None = Field(
        None, ge=0, description="kinetic Coulomb friction on θ2 − θ1, N·m; default = static_nm"
    )
    viscous_nms: float = Field(0.0, ge=0, description="viscous friction on θ2 − θ1, N·m·s/rad")
    split: bool = Field(
        True, description="take the static/kinetic part out of the per-joint friction (breakaway readings unchanged)"
    )

    @property
    def kinetic(self) -> float:
        return self.static_nm if self.kinetic_nm is None else self.kinetic_nm

    @model_validator(mode="after")
    def _order(self) -> "UnactuatedFrictionParams":
        if self.kinetic > self.static_nm:
            raise ValueError(f"kinetic_nm = {self.kinetic} N·m exceeds static_nm = {self.static_nm} N·m")
        return self


class PlantEffectsParams(BaseModel):
    """Plant effects the source named but never sized (issue 14). Every one is off by default.

    ``current_time_constant_s``: the amplifiers' current loop as a first-order lag from the
    commanded to the delivered current (0: instantaneous, the default). ``compliance``: a spring–
    damper per drive. ``unactuated_friction``: friction on θ2 − θ1. docs/domain/experiments.md
    gives the physical reading and a plausible range of each.
    """

    model_config = ConfigDict(extra="forbid", frozen=True)

    current_time_constant_s: float = Field(0.0, ge=0, le=0.01, description="amplifier current-loop lag, s (0: none)")
    compliance: ComplianceParams | None = Field(
        None, description="spring–damper between rotor and link per drive (none: rigid)"
    )
    unactuated_friction: UnactuatedFrictionParams = Field(default_factory=UnactuatedFrictionParams)


_IDEAL_DEFAULTS = {
    "rotor_inertia_kgm2": 0.0,
    "friction": {"static_nm": (0.0, 0.0), "viscous_nms": (0.0, 0.0)},
    "sensors": {"pot_noise_v": 0.0, "tach_noise_v": 0.0, "adc_noise_v": 0.0, "quantise": False},
}


class SimParams(BaseModel):
    """The simulated rig's truth (config ``[sim]``). Defaults are the experimental rig's values."""

    model_config = ConfigDict(extra="forbid", frozen=True, allow_inf_nan=False)

    ideal: bool = Field(
        False, description="defaults for an ideal plant: no rotor inertia, friction, noise, quantisation"
    )
    initial_q_rad: tuple[float, float] = Field(
        (math.pi / 4.0, 3.0 * math.pi / 4.0), description="initial joint angles, rad"
    )
    initial_qd_rad_s: tuple[float, float] = Field((0.0, 0.0), description="initial joint rates, rad/s")
    seed: int = Field(0, ge=0, le=(1 << 63) - 1, description="seed of the sensor-noise generators, 0…2⁶³−1")
    time_base: Literal["lockstep", "realtime"] = Field(
        "lockstep", description="lockstep: one period per write; realtime: follows time.monotonic()"
    )
    integrator_step_s: float = Field(
        2.5e-4, ge=1e-6, le=0.01, description="largest RK4 substep, s, 1e-6…0.01 (smaller only costs time)"
    )
    actuation_delay_s: float = Field(
        0.0,
        ge=0,
        le=1.0,
        description="lockstep: time from a cycle's sample to its outputs taking effect (the computer's "
        "compute and D/A latency), s; the previous outputs hold until then. Must be below one period",
    )
    rotor_inertia_kgm2: float | tuple[float, ...] = Field(
        RIG_ROTOR_INERTIA_KGM2, description="rotor inertia per motor (one value for all, or one per motor), kg·m²"
    )
    friction: FrictionParams = Field(default_factory=FrictionParams, description="joint friction (stick–slip)")
    actuators: ActuatorParams | tuple[ActuatorParams, ...] = Field(
        default_factory=AmplifierParams, description="actuator per output channel (one for all, or one per motor)"
    )
    sensors: SensorParams = Field(default_factory=SensorParams)
    channels: ChannelMap = Field(default_factory=ChannelMap)
    faults: tuple[FaultSpec, ...] = Field((), description="scheduled fault injections")
    payload_kg: float = Field(
        0.0,
        ge=0,
        le=MAX_PAYLOAD_KG,
        description=f"true point payload at the tip (added to the robot model's own), kg, 0…{MAX_PAYLOAD_KG:g}",
    )
    output_watchdog_s: float = Field(
        0.05,
        gt=0,
        le=10.0,
        description="the card's output watchdog, as the AD512's: when no write came for this long (simulated time), "
        "every output goes to 0 V and drive enable low until the next write, s",
    )
    # --- issue 14: the source's analogue filters and the plant effects it named (all off by default) ---
    analog_filters: AnalogFilterParams = Field(
        default_factory=AnalogFilterParams, description="first-order analogue low-pass filters ahead of the A/D"
    )
    effects: PlantEffectsParams = Field(
        default_factory=PlantEffectsParams, description="plant effects the source named but did not size (all off)"
    )

    @model_validator(mode="before")
    @classmethod
    def _ideal_defaults(cls, data: Any) -> Any:
        if isinstance(data, dict) and data.get("ideal"):
            data = dict(data)
            for key, default in _IDEAL_DEFAULTS.items():
                if key not in data:
                    data[key] = default
                elif isinstance(default, dict) and isinstance(data[key], dict):
                    data[key] = {**default, **data[key]}
        return data

    @model_validator(mode="after")
    def _consistent(self) -> "SimParams":
        _finite(self.initial_q_rad, "initial_q_rad")
        _finite(self.initial_qd_rad_s, "initial_qd_rad_s")
        rotor = self.rotor_inertia_kgm2 if isinstance(self.rotor_inertia_kgm2, tuple) else (self.rotor_inertia_kgm2,)
        if not rotor or any(not math.isfinite(j) or not 0.0 <= j <= MAX_ROTOR_INERTIA_KGM2 for j in rotor):
            raise ValueError(
                f"rotor_inertia_kgm2 must be within 0…{MAX_ROTOR_INERTIA_KGM2:g} kg·m² per motor, "
                f"got {self.rotor_inertia_kgm2}"
            )
        for name, values, bound in (
            ("initial_q_rad", self.initial_q_rad, 100.0),
            ("initial_qd_rad_s", self.initial_qd_rad_s, 1000.0),
        ):
            if any(abs(v) > bound for v in values):
                raise ValueError(f"{name} must be within ±{bound:g} per joint, got {list(values)}")
        for i, fault in enumerate(self.faults):
            check_fault_channels(fault, self.channels.pot_ai, self.channels.tach_ai, f"faults[{i}]")
            _check_fault_magnitudes(fault, f"faults[{i}]")
        return self

    # --- per-motor views (the motor count comes from the robot model) -----------------------
    def rotor_inertias(self, n_motors: int) -> tuple[float, ...]:
        """Rotor inertia of each motor, kg·m². Raises ValueError on a count mismatch."""
        if not isinstance(self.rotor_inertia_kgm2, tuple):
            return (float(self.rotor_inertia_kgm2),) * n_motors
        if len(self.rotor_inertia_kgm2) != n_motors:
            raise ValueError(
                f"sim.rotor_inertia_kgm2 has {len(self.rotor_inertia_kgm2)} values, the robot has {n_motors} motors"
            )
        return self.rotor_inertia_kgm2

    def actuator_list(self, n_motors: int) -> tuple:
        """Actuator parameters of each motor channel. Raises ValueError on a count mismatch."""
        if not isinstance(self.actuators, tuple):
            return (self.actuators,) * n_motors
        if len(self.actuators) != n_motors:
            raise ValueError(f"sim.actuators has {len(self.actuators)} entries, the robot has {n_motors} motors")
        return self.actuators

    def motor_outputs(self, n_motors: int) -> tuple[int, ...]:
        """Analog-output channel of each motor. Raises ValueError on a count mismatch."""
        ao = self.channels.motor_ao
        if ao is None:
            return tuple(range(n_motors))
        if len(ao) != n_motors:
            raise ValueError(f"sim.channels.motor_ao has {len(ao)} channels, the robot has {n_motors} motors")
        return ao
