"""Guards: the checks that drive the latched safe state.

Pre-controller guards look at the cycle's inputs (singularity margin in the mode's own
coordinates, joint and speed limits, non-finite or implausible sensors, stale inputs, timing,
driver errors, emergency stop); post-controller guards look at what would be written
(non-finite outputs, saturation held too long). A trip latches with its reason (LinuxCNC's
estop latch, moteus's latched fault): the loop forces the safe state in the same cycle and the
guard stays tripped until :meth:`Guards.reset`.

The source fixed none of these limits (control.md §9b): every value here is the daemon's own,
configuration, documented in the field descriptions.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from pydantic import BaseModel, ConfigDict, Field, model_validator

#: Guard name → bit in the per-cycle ``guard_mask``.
GUARD_BITS: dict[str, int] = {
    "singularity": 0,
    "joint_limit": 1,
    "speed_limit": 2,
    "nonfinite": 3,
    "stale": 4,
    "sensor": 5,
    "timing": 6,
    "driver": 7,
    "estop": 8,
    "saturation": 9,
    "recorder": 10,
}


class LimitParams(BaseModel):
    """Config section ``[limits]``: the arm's safe envelope (trip levels and planning margins)."""

    model_config = ConfigDict(extra="forbid")

    q_min_rad: tuple[float, float] = Field((-0.5, 0.3), description="lowest joint angle per coordinate, rad (trip)")
    q_max_rad: tuple[float, float] = Field((3.0, 4.5), description="highest joint angle per coordinate, rad (trip)")
    qd_max_rad_s: tuple[float, float] = Field((8.0, 8.0), description="speed limit per coordinate, rad/s (trip)")
    qdd_max_rad_s2: tuple[float, float] = Field((200.0, 200.0), description="planning limit on reference acceleration, rad/s²")
    singularity_margin: float = Field(
        0.17, gt=0, lt=1,
        description="trip when |sin(q2 − q1)| falls below this (mode-aware: q2 is θ3 in serial mode); 0.17 ≈ 10°")
    plan_singularity_margin: float = Field(
        0.26, gt=0, lt=1, description="references must keep |sin(q2 − q1)| at or above this along their whole path (≈ 15°)")
    torque_limit_nm: list[float] | None = Field(
        None, description="peak torque per motor for planning, N·m; default: each output channel's peak (amplifier limit)")

    @model_validator(mode="after")
    def _consistent(self) -> "LimitParams":
        for i in range(2):
            if self.q_min_rad[i] >= self.q_max_rad[i]:
                raise ValueError(f"q_min_rad[{i}] = {self.q_min_rad[i]} must be below q_max_rad[{i}] = {self.q_max_rad[i]}")
        if self.plan_singularity_margin < self.singularity_margin:
            raise ValueError(
                f"plan_singularity_margin {self.plan_singularity_margin} must be at least the trip margin "
                f"singularity_margin {self.singularity_margin} (else a planned motion would trip the guard)")
        return self


class GuardParams(BaseModel):
    """Config section ``[guards]``: what trips, and after how long."""

    model_config = ConfigDict(extra="forbid")

    max_consecutive_missed: int = Field(
        5, ge=1, description="trip after this many consecutive cycles that each missed deadlines "
        "(a single late cycle on a shared VM is counted, not tripped on)")
    max_input_age_s: float = Field(0.05, gt=0, description="trip when the newest fresh input sample is older than this, s")
    saturation_hold_s: float = Field(
        2.0, gt=0, description="trip when any output channel stays saturated this long without a break, s")
    trip_on_sensor_fault: bool = Field(True, description="open wiper / open tachometer / out-of-range trip the arm")


@dataclass
class Trip:
    t_s: float
    guard: str
    reason: str

    def as_dict(self) -> dict:
        return {"t_s": self.t_s, "guard": self.guard, "reason": self.reason}


class Guards:
    """Latched guard state for one loop. ``mask`` has one bit per tripped guard (GUARD_BITS)."""

    def __init__(self, limits: LimitParams, params: GuardParams, singularity_measure, rate_hz: float):
        self.limits = limits
        self.params = params
        self._measure = singularity_measure
        self._sat_hold_cycles = max(1, int(math.ceil(params.saturation_hold_s * rate_hz)))
        self._age_slack_s = 0.5 / rate_hz  # ages are differences of cycle times: allow their rounding
        self._sat_cycles = 0
        self.trips: list[Trip] = []
        self.mask = 0

    @property
    def tripped(self) -> bool:
        return self.mask != 0

    def trip(self, t_s: float, guard: str, reason: str) -> bool:
        """Latch ``guard`` with ``reason``. Returns True if this is a new trip of that guard."""
        bit = 1 << GUARD_BITS[guard]
        if self.mask & bit:
            return False
        self.mask |= bit
        self.trips.append(Trip(t_s, guard, reason))
        return True

    def reset(self) -> list[Trip]:
        """Clear the latch (an explicit operator action). Returns the trips that were cleared."""
        cleared, self.trips, self.mask = self.trips, [], 0
        self._sat_cycles = 0
        return cleared

    # --- pre-controller ---------------------------------------------------------------------
    def check_state(self, t_s: float, q, qd) -> None:
        """Joint limits, speed limits and the singularity margin on the measured state."""
        lim = self.limits
        for i in range(2):
            qi, vi = q[i], qd[i]
            if not (math.isfinite(qi) and math.isfinite(vi)):
                self.trip(t_s, "nonfinite", f"joint {i + 1} input is not finite (q={qi}, qd={vi})")
                return
            if qi < lim.q_min_rad[i] or qi > lim.q_max_rad[i]:
                self.trip(t_s, "joint_limit", f"joint {i + 1} at {qi:.4f} rad is outside [{lim.q_min_rad[i]}, {lim.q_max_rad[i]}] rad")
            if abs(vi) > lim.qd_max_rad_s[i]:
                self.trip(t_s, "speed_limit", f"joint {i + 1} speed {vi:.3f} rad/s exceeds {lim.qd_max_rad_s[i]} rad/s")
        s = self._measure(q)
        if s < lim.singularity_margin:
            self.trip(t_s, "singularity", f"|sin(q2 − q1)| = {s:.4f} is below the margin {lim.singularity_margin} (q = {q[0]:.4f}, {q[1]:.4f} rad)")

    def check_timing(self, t_s: float, consecutive_missed: int, input_age_s: float) -> None:
        p = self.params
        if consecutive_missed >= p.max_consecutive_missed:
            self.trip(t_s, "timing", f"{consecutive_missed} consecutive late cycles (budget {p.max_consecutive_missed})")
        if input_age_s > p.max_input_age_s + self._age_slack_s:
            self.trip(t_s, "timing", f"newest input is {input_age_s * 1e3:.1f} ms old (budget {p.max_input_age_s * 1e3:.1f} ms)")

    # --- post-controller --------------------------------------------------------------------
    def check_outputs(self, t_s: float, tau, saturation_mask: int) -> None:
        if not (math.isfinite(tau[0]) and math.isfinite(tau[1])):
            self.trip(t_s, "nonfinite", f"controller output is not finite (tau = {tau[0]}, {tau[1]} N·m)")
        if saturation_mask:
            self._sat_cycles += 1
            if self._sat_cycles >= self._sat_hold_cycles:
                self.trip(t_s, "saturation", f"outputs saturated (mask {saturation_mask:#x}) for {self.params.saturation_hold_s} s without a break")
        else:
            self._sat_cycles = 0
