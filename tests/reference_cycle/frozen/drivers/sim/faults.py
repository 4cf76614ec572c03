"""Scheduled fault injection for the simulated DAQ: validated fault specs and the runtime schedule.

Faults come from the configuration (``sim.faults = [{kind = ..., t_start_s = ..., ...}]``) or from
the Python API (``SimDriver.inject(kind, **fields)``). Each is active on the simulated-time window
``t_start_s <= t < t_end_s`` (``t_end_s`` omitted: until cleared). Sensor faults are evaluated at
each sample time, plant faults (disturbance, payload) at the start of each integration interval
(each control period in lockstep), write timeouts at each write.

Kinds (``channel`` is an analog-input channel number of the card, 0…7):

=============== ======================================================================
``stale``        inputs frozen: ``read()`` returns the last sample's volts and sample_counter
``open_wiper``   potentiometer channel reads a rail: ``rail = "high"`` (+10 V) or ``"low"`` (−10 V)
``open_tach``    tachometer channel reads 0 V (plus the A/D noise floor), like standstill
``noise_burst``  extra Gaussian noise of ``rms_v`` volts RMS on ``channel`` (omitted: every channel)
``read_timeout`` ``read()`` raises ``DriverError('timeout', ...)``
``write_timeout`` ``write()`` raises ``DriverError('timeout', ...)``; the command is not latched
``disturbance``  external generalised torque ``torque_nm = [τ1, τ2]`` N·m added to the plant
``payload``      the true tip payload becomes ``payload_kg`` kg (reverts at ``t_end_s``)
``output_reversed`` analog output ``channel`` drives its motor the wrong way (torque sign flipped:
                 a motor or amplifier wired reversed)
``output_dead``  analog output ``channel`` gives no torque (a dead amplifier, a broken motor lead)
=============== ======================================================================

Output faults act on the analog-output channel ``channel`` (0 … number of motors − 1) from the
first write inside their window.
"""

from __future__ import annotations

import math
from typing import Annotated, Literal, Union

from pydantic import BaseModel, ConfigDict, Field, TypeAdapter, model_validator

#: Number of analog-input channels of the simulated card.
N_ANALOG_INPUTS = 8

FAULT_KINDS = (
    "stale",
    "open_wiper",
    "open_tach",
    "noise_burst",
    "read_timeout",
    "write_timeout",
    "disturbance",
    "payload",
    "output_reversed",
    "output_dead",
)

#: Largest analog-output channel number of the simulated card (motors A, B, C).
MAX_ANALOG_OUTPUT = 2


class _FaultBase(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)

    t_start_s: float = Field(0.0, ge=0.0, description="simulated time the fault starts, s")
    t_end_s: float | None = Field(None, description="simulated time the fault ends, s (None: until cleared)")

    @model_validator(mode="after")
    def _window(self):
        if not math.isfinite(self.t_start_s):
            raise ValueError(f"t_start_s must be finite, got {self.t_start_s}")
        if self.t_end_s is not None and not self.t_end_s > self.t_start_s:
            raise ValueError(f"t_end_s ({self.t_end_s} s) must be after t_start_s ({self.t_start_s} s)")
        return self

    def active(self, t_s: float) -> bool:
        """True on the window t_start_s <= t < t_end_s (simulated seconds)."""
        return self.t_start_s <= t_s and (self.t_end_s is None or t_s < self.t_end_s)


class StaleFault(_FaultBase):
    """Inputs frozen: the same volts and the same sample_counter as the last fresh sample."""

    kind: Literal["stale"]


class OpenWiperFault(_FaultBase):
    """A potentiometer wiper open (or its wire broken): the channel reads a rail."""

    kind: Literal["open_wiper"]
    channel: int = Field(ge=0, le=N_ANALOG_INPUTS - 1, description="analog-input channel of a potentiometer")
    rail: Literal["high", "low"] = Field("high", description="rail the open input is pulled to: high +10 V, low −10 V")


class OpenTachFault(_FaultBase):
    """A tachometer open: the channel reads 0 V (the A/D noise floor only)."""

    kind: Literal["open_tach"]
    channel: int = Field(ge=0, le=N_ANALOG_INPUTS - 1, description="analog-input channel of a tachometer")


class NoiseBurstFault(_FaultBase):
    """Extra white Gaussian noise on one input channel (or all when channel is omitted)."""

    kind: Literal["noise_burst"]
    channel: int | None = Field(None, ge=0, le=N_ANALOG_INPUTS - 1, description="analog-input channel; None: all")
    rms_v: float = Field(gt=0.0, description="extra noise, V RMS")


class ReadTimeoutFault(_FaultBase):
    """``read()`` raises DriverError('timeout')."""

    kind: Literal["read_timeout"]


class WriteTimeoutFault(_FaultBase):
    """``write()`` raises DriverError('timeout'); the outputs keep their previous values."""

    kind: Literal["write_timeout"]


class DisturbanceFault(_FaultBase):
    """External generalised torque on the plant's two coordinates, N·m (added to the motors')."""

    kind: Literal["disturbance"]
    torque_nm: tuple[float, float] = Field(description="external generalised torque [τ1, τ2], N·m")


class PayloadFault(_FaultBase):
    """The true tip payload becomes payload_kg (replacing sim.payload_kg) during the window."""

    kind: Literal["payload"]
    payload_kg: float = Field(ge=0.0, description="true point payload at the tip, kg")


class OutputReversedFault(_FaultBase):
    """One analog output drives its motor the wrong way: the torque's sign is flipped."""

    kind: Literal["output_reversed"]
    channel: int = Field(ge=0, le=MAX_ANALOG_OUTPUT, description="analog-output channel (motor A = 0, B = 1, C = 2)")


class OutputDeadFault(_FaultBase):
    """One analog output gives no torque (dead amplifier, broken motor lead)."""

    kind: Literal["output_dead"]
    channel: int = Field(ge=0, le=MAX_ANALOG_OUTPUT, description="analog-output channel (motor A = 0, B = 1, C = 2)")


FaultSpec = Annotated[
    Union[
        StaleFault,
        OpenWiperFault,
        OpenTachFault,
        NoiseBurstFault,
        ReadTimeoutFault,
        WriteTimeoutFault,
        DisturbanceFault,
        PayloadFault,
        OutputReversedFault,
        OutputDeadFault,
    ],
    Field(discriminator="kind"),
]

_FAULT_ADAPTER: TypeAdapter = TypeAdapter(FaultSpec)


def parse_fault(data: dict) -> _FaultBase:
    """Validate one fault given as a dict (``kind`` plus its fields). Raises pydantic.ValidationError."""
    return _FAULT_ADAPTER.validate_python(data)


def check_fault_channels(fault: _FaultBase, pot_ai: tuple[int, int], tach_ai: tuple[int, int], where: str) -> None:
    """Refuse a sensor fault whose channel is not a channel of the right sensor. Raises ValueError."""
    if isinstance(fault, OpenWiperFault) and fault.channel not in pot_ai:
        raise ValueError(
            f"{where}.channel: open_wiper needs a potentiometer channel {list(pot_ai)}, got {fault.channel}"
        )
    if isinstance(fault, OpenTachFault) and fault.channel not in tach_ai:
        raise ValueError(f"{where}.channel: open_tach needs a tachometer channel {list(tach_ai)}, got {fault.channel}")


class SensorEffects:
    """What the active faults do to one sample (plain lists, one entry per analog input)."""

    __slots__ = ("stale", "read_timeout", "forced_v", "extra_rms_v", "any_channel")

    def __init__(self) -> None:
        self.stale = False
        self.read_timeout = False
        self.forced_v: list[float | None] = [None] * N_ANALOG_INPUTS  # open wiper rail / open tach 0 V
        self.extra_rms_v = [0.0] * N_ANALOG_INPUTS
        self.any_channel = False


_NO_EFFECTS = SensorEffects()


class FaultSchedule:
    """The faults of one simulated card, queried by simulated time. Cheap when empty."""

    def __init__(self, faults=()) -> None:
        self._faults: list = list(faults)

    @property
    def faults(self) -> tuple:
        return tuple(self._faults)

    def add(self, fault) -> None:
        self._faults.append(fault)

    def clear(self) -> None:
        self._faults.clear()

    def sensor_effects(self, t_s: float) -> SensorEffects:
        """Effects on the sample taken at t_s (a shared 'no effect' object when nothing is active)."""
        if not self._faults:
            return _NO_EFFECTS
        eff = None
        for f in self._faults:
            if not f.active(t_s):
                continue
            kind = f.kind
            if kind in ("write_timeout", "disturbance", "payload", "output_reversed", "output_dead"):
                continue
            if eff is None:
                eff = SensorEffects()
            if kind == "stale":
                eff.stale = True
            elif kind == "read_timeout":
                eff.read_timeout = True
            elif kind == "open_wiper":
                eff.forced_v[f.channel] = 10.0 if f.rail == "high" else -10.0
                eff.any_channel = True
            elif kind == "open_tach":
                eff.forced_v[f.channel] = 0.0
                eff.any_channel = True
            elif kind == "noise_burst":
                channels = range(N_ANALOG_INPUTS) if f.channel is None else (f.channel,)
                for ch in channels:  # independent bursts add in power
                    eff.extra_rms_v[ch] = math.hypot(eff.extra_rms_v[ch], f.rms_v)
                eff.any_channel = True
        return eff if eff is not None else _NO_EFFECTS

    def output_gain(self, channel: int, t_s: float) -> float:
        """What the output faults do to analog output ``channel`` at t_s: 1 (none), −1 (reversed), 0 (dead)."""
        gain = 1.0
        for f in self._faults:
            if f.kind == "output_dead" and f.channel == channel and f.active(t_s):
                return 0.0
            if f.kind == "output_reversed" and f.channel == channel and f.active(t_s):
                gain = -1.0
        return gain

    def write_timeout(self, t_s: float) -> bool:
        return any(f.kind == "write_timeout" and f.active(t_s) for f in self._faults) if self._faults else False

    def disturbance_nm(self, t_s: float) -> tuple[float, float]:
        """Sum of the active external generalised torques at t_s, N·m."""
        d1 = d2 = 0.0
        for f in self._faults:
            if f.kind == "disturbance" and f.active(t_s):
                d1 += f.torque_nm[0]
                d2 += f.torque_nm[1]
        return d1, d2

    def payload_kg(self, t_s: float, default_kg: float) -> float:
        """True payload at t_s: the active payload fault that started last, else default_kg."""
        best = None
        for f in self._faults:
            if f.kind == "payload" and f.active(t_s) and (best is None or f.t_start_s >= best.t_start_s):
                best = f
        return default_kg if best is None else best.payload_kg
