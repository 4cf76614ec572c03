"""Output stage: generalised torques → motor torques → command volts → card units, clamped.

    motor torques   τm = split(τ)                      (docs/domain/robots.md#torque-distribution: direct, redundant, serial)
    command volts   u  = τm / (ka·kt)                   (amplifier channels, docs/domain/rig.md#amplifiers)
                    u  = 10 V · τm / full_scale         (ideal torque sources)
    limited volts   u  clipped to ±limit_v              (the amplifier's peak current: I_peak / ka)
    card units      c  = u / 10, clamped to ±1          (±10 V range ↦ ±1)

Saturation is reported per channel whenever either clip acted, and fed back to the controller
per joint for anti-windup. The conversion uses the *configured* (nominal) ka, kt — the plant's
true values live in the simulator. The driver clamps again to ±1 as a last line of defence.
"""

from __future__ import annotations

import math
from typing import Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, model_validator

from sepa.robots import RobotModel

CARD_FULL_SCALE_V = 10.0


class ChannelParams(BaseModel):
    """One output channel: an amplifier in torque mode, or an ideal torque source."""

    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)

    actuator: Literal["amplifier", "ideal"] = Field("amplifier", description="amplifier (ka·kt) or ideal torque source")
    ka_a_per_v: float = Field(1.2, ge=1e-3, le=100.0, description="amplifier transconductance, A/V, 0.001…100")
    kt_nm_per_a: float = Field(0.23, ge=1e-4, le=100.0, description="motor torque constant, N·m/A, 0.0001…100")
    peak_current_a: float = Field(
        5.6, ge=1e-3, le=1000.0, description="amplifier peak current limit, A, 0.001…1000 (commands beyond it saturate)"
    )
    full_scale_nm: float = Field(
        10.0, ge=1e-3, le=1e4, description="ideal source: torque at card unit 1 (10 V), N·m, 0.001…10000"
    )
    sign: Literal[1, -1] = Field(1, description="−1 if the motor/amplifier is wired reversed")

    @property
    def nm_per_v(self) -> float:
        """Torque per command volt, N·m/V."""
        if self.actuator == "ideal":
            return self.full_scale_nm / CARD_FULL_SCALE_V
        return self.ka_a_per_v * self.kt_nm_per_a

    @property
    def limit_v(self) -> float:
        """Largest useful command, V: the amplifier's peak current, or the card's full scale."""
        if self.actuator == "ideal":
            return CARD_FULL_SCALE_V
        return min(CARD_FULL_SCALE_V, self.peak_current_a / self.ka_a_per_v)

    @property
    def peak_torque_nm(self) -> float:
        """Largest torque this channel can deliver, N·m."""
        return self.limit_v * self.nm_per_v


class OutputParams(BaseModel):
    """Config section ``[output]``: one entry per motor channel (A, B[, C])."""

    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)

    channels: list[ChannelParams] = Field(
        default_factory=lambda: [ChannelParams(), ChannelParams()],
        description="per motor channel, in motor order A, B, C",
    )

    @model_validator(mode="after")
    def _at_least_two(self) -> "OutputParams":
        if not 2 <= len(self.channels) <= 3:
            raise ValueError(f"channels: 2 or 3 output channels expected, got {len(self.channels)}")
        return self


class OutputStage:
    """Converts one cycle's controller torques into card units; allocation-free per cycle.

    ``compute(tau)`` fills ``motor_nm``, ``command_v``, ``units`` and ``saturated`` (per channel)
    and returns the per-joint saturation flags for anti-windup.
    """

    def __init__(self, params: OutputParams, model: RobotModel):
        if len(params.channels) != model.n_motors:
            raise ValueError(
                f"output.channels: {len(params.channels)} channels configured but robot "
                f"{model.kind!r} has {model.n_motors} motors ({', '.join(model.motors)})"
            )
        self.model = model
        self.n = model.n_motors
        self._v_per_nm = [ch.sign / ch.nm_per_v for ch in params.channels]
        self._limit_v = [ch.limit_v for ch in params.channels]
        self.peak_torque_nm = [ch.peak_torque_nm for ch in params.channels]
        #: card units per channel, -1…1 (what the driver is given; written in place)
        self.units = np.zeros(self.n)
        #: per channel: either clip acted (follows saturation_mask: rewritten only when the mask changes)
        self.saturated = np.zeros(self.n, dtype=bool)
        #: per joint, for anti-windup (likewise)
        self.joint_saturated = np.zeros(2, dtype=bool)
        self.saturation_mask = 0
        self._direct = model.distribution == "direct" and self.n == 2
        #: the last compute's values as Python floats (see compute_f)
        self.motor_f: tuple[float, ...] = (0.0,) * self.n
        self.command_f = [0.0] * self.n
        self.units_f = [0.0] * self.n

    @property
    def motor_nm(self) -> np.ndarray:
        """Motor torques after the split, N·m (a new array of ``motor_f``)."""
        return np.array(self.motor_f, dtype=float)

    @property
    def command_v(self) -> np.ndarray:
        """Amplifier commands before the clamp, V (a new array of ``command_f``)."""
        return np.array(self.command_f, dtype=float)

    def compute(self, tau: np.ndarray) -> np.ndarray:
        """Torques (N·m, generalised) → card units. Returns per-joint saturation (bool, 2)."""
        if type(tau) is np.ndarray and tau.shape == (2,) and tau.dtype == np.float64:
            t1, t2 = tau.tolist()
        else:
            t1, t2 = float(tau[0]), float(tau[1])
        return self.compute_f(t1, t2)

    def compute_f(self, t1: float, t2: float) -> np.ndarray:
        """:meth:`compute` on two Python floats (N·m): the loop's per-cycle entry. Also leaves the
        channels' motor torques, command volts and card units as lists of floats in ``motor_f``,
        ``command_f``, ``units_f`` (``n`` entries each), for the record."""
        motor = (t1, t2) if self._direct else self.model.motor_torques_scalar(t1, t2)
        mask = 0
        units, command_f, units_f = self.units, self.command_f, self.units_f
        isfinite = math.isfinite
        i = 0
        for m, vpn, lim in zip(motor, self._v_per_nm, self._limit_v):
            v = m * vpn
            if not isfinite(v):
                c = 0.0  # never write a non-finite command; the post-guard trips on it
                mask |= 1 << i
            elif v > lim:
                c = lim / CARD_FULL_SCALE_V
                mask |= 1 << i
            elif v < -lim:
                c = -lim / CARD_FULL_SCALE_V
                mask |= 1 << i
            else:
                c = v / CARD_FULL_SCALE_V
            c = 1.0 if c > 1.0 else (-1.0 if c < -1.0 else c)
            units[i] = c
            command_f[i] = v
            units_f[i] = c
            i += 1
        self.motor_f = motor
        js = self.joint_saturated
        if mask != self.saturation_mask:  # the flag arrays follow the mask
            self.saturation_mask = mask
            sat = self.saturated
            for k in range(self.n):
                sat[k] = bool(mask & (1 << k))
            if self.n == 2:
                js[0] = mask & 1
                js[1] = mask & 2
            else:  # a saturated motor of a three-motor split limits both coordinates
                js[:] = mask != 0
        return js

    def deliverable(self, tau) -> np.ndarray:
        """``tau`` (N·m, generalised) scaled down, direction kept, until every motor's torque is within
        its channel's peak: the torque the outputs can actually deliver (zeros for a non-finite tau)."""
        t = np.asarray(tau, dtype=float)
        if not np.all(np.isfinite(t)):
            return np.zeros(2)
        motor = self.model.motor_torques(t)
        ratio = max(abs(float(m)) / pk for m, pk in zip(motor, self.peak_torque_nm))
        return t / ratio if ratio > 1.0 else t.copy()

    def motor_step_fraction(self, tau_a, tau_b) -> float:
        """Largest change of a motor's torque between two generalised torques, as a fraction of that
        channel's peak torque (inf when either is not finite)."""
        a, b = np.asarray(tau_a, dtype=float), np.asarray(tau_b, dtype=float)
        if not (np.all(np.isfinite(a)) and np.all(np.isfinite(b))):
            return math.inf
        d = self.model.motor_torques(b - a)
        return max(abs(float(m)) / pk for m, pk in zip(d, self.peak_torque_nm))

    def zero(self) -> None:
        """The safe state's outputs: every channel 0."""
        self.units[:] = 0.0
        self.motor_f = (0.0,) * self.n
        self.command_f[:] = self.motor_f
        self.units_f[:] = self.motor_f
        self.saturated[:] = False
        self.joint_saturated[:] = False
        self.saturation_mask = 0
