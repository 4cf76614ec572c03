"""Guards: the checks that drive the latched safe state.

Pre-controller guards look at the cycle's inputs (singularity margin in the mode's own
coordinates, joint and speed limits, non-finite or implausible sensors, stale inputs, timing,
driver errors, emergency stop); post-controller guards look at what would be written
(non-finite outputs, saturation held too long). A trip latches with its reason (LinuxCNC's
estop latch, moteus's latched fault): the loop forces the safe state in the same cycle and the
guard stays tripped until :meth:`Guards.reset`.

The source fixed none of these limits (docs/domain/control-laws.md#what-the-source-left-open): every value here is the daemon's own,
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
    "following_error": 11,
    "reference": 12,
    "software": 13,
}

#: Ceilings that keep a limit meaningful (a larger value would disable its guard in practice).
MAX_JOINT_SPEED_RAD_S = 100.0
MAX_JOINT_ACCEL_RAD_S2 = 1.0e5
MAX_FOLLOWING_ERROR_RAD = 1.0
MAX_GUARD_TIME_S = 5.0
MAX_JOINT_ANGLE_RAD = 4.0 * math.pi
MAX_TORQUE_LIMIT_NM = 1.0e4


class LimitParams(BaseModel):
    """Config section ``[limits]``: the arm's safe envelope (trip levels and planning margins)."""

    model_config = ConfigDict(extra="forbid")

    q_min_rad: tuple[float, float] = Field((-0.5, 0.3), description="lowest joint angle per coordinate, rad (trip)")
    q_max_rad: tuple[float, float] = Field((3.0, 4.5), description="highest joint angle per coordinate, rad (trip)")
    qd_max_rad_s: tuple[float, float] = Field(
        (8.0, 8.0), description=f"speed limit per coordinate, rad/s (trip), in (0, {MAX_JOINT_SPEED_RAD_S:g}]"
    )
    qdd_max_rad_s2: tuple[float, float] = Field(
        (200.0, 200.0),
        description=f"planning limit on reference acceleration, rad/s², in (0, {MAX_JOINT_ACCEL_RAD_S2:g}]",
    )
    following_error_rad: float = Field(
        0.2,
        gt=0,
        le=MAX_FOLLOWING_ERROR_RAD,
        description="following-error guard, constant part: trip when |θd − θ| of a joint exceeds this plus "
        "following_error_per_rad_s·|θ̇d|, rad (a set-point reference adds the size of its last step)",
    )
    following_error_per_rad_s: float = Field(
        0.1,
        ge=0,
        le=1.0,
        description="following-error guard, part proportional to the reference speed |θ̇d|, s (rad per rad/s)",
    )
    singularity_margin: float = Field(
        0.17,
        gt=0,
        lt=1,
        description="trip when |sin(q2 − q1)| falls below this (mode-aware: q2 is θ3 in serial mode); 0.17 ≈ 10°",
    )
    plan_singularity_margin: float = Field(
        0.26,
        gt=0,
        lt=1,
        description="references must keep |sin(q2 − q1)| at or above this along their whole path (≈ 15°)",
    )
    switch_max_step_fraction: float = Field(
        0.25,
        gt=0,
        le=1.0,
        description="a controller switch is refused when the new law's first output would change a motor's torque "
        "by more than this fraction of its channel's peak torque, 1",
    )
    torque_limit_nm: list[float] | None = Field(
        None,
        description="peak torque per motor for planning, N·m; default: each output channel's peak (amplifier limit)",
    )

    @model_validator(mode="after")
    def _consistent(self) -> "LimitParams":
        for name in ("q_min_rad", "q_max_rad", "qd_max_rad_s", "qdd_max_rad_s2"):
            for i, v in enumerate(getattr(self, name)):
                if not math.isfinite(v):
                    raise ValueError(f"limits.{name}[{i}] must be a finite number, got {v}")
        for name in ("q_min_rad", "q_max_rad"):
            for i, v in enumerate(getattr(self, name)):
                if not abs(v) <= MAX_JOINT_ANGLE_RAD:
                    raise ValueError(
                        f"limits.{name}[{i}] = {v} rad must be within ±{MAX_JOINT_ANGLE_RAD:.4g} rad (±2 turns)"
                    )
        for i in range(2):
            if not 0.0 < self.qd_max_rad_s[i] <= MAX_JOINT_SPEED_RAD_S:
                raise ValueError(
                    f"limits.qd_max_rad_s[{i}] = {self.qd_max_rad_s[i]} rad/s must be in (0, {MAX_JOINT_SPEED_RAD_S:g}]"
                )
            if not 0.0 < self.qdd_max_rad_s2[i] <= MAX_JOINT_ACCEL_RAD_S2:
                raise ValueError(
                    f"limits.qdd_max_rad_s2[{i}] = {self.qdd_max_rad_s2[i]} rad/s² must be in (0, {MAX_JOINT_ACCEL_RAD_S2:g}]"
                )
        if self.torque_limit_nm is not None:
            for i, v in enumerate(self.torque_limit_nm):
                if not 0.0 < v <= MAX_TORQUE_LIMIT_NM:
                    raise ValueError(f"limits.torque_limit_nm[{i}] = {v} N·m must be in (0, {MAX_TORQUE_LIMIT_NM:g}]")
        for i in range(2):
            if self.q_min_rad[i] >= self.q_max_rad[i]:
                raise ValueError(
                    f"q_min_rad[{i}] = {self.q_min_rad[i]} must be below q_max_rad[{i}] = {self.q_max_rad[i]}"
                )
        if self.plan_singularity_margin < self.singularity_margin:
            raise ValueError(
                f"plan_singularity_margin {self.plan_singularity_margin} must be at least the trip margin "
                f"singularity_margin {self.singularity_margin} (else a planned motion would trip the guard)"
            )
        return self


class GuardParams(BaseModel):
    """Config section ``[guards]``: what trips, and after how long."""

    model_config = ConfigDict(extra="forbid")

    max_consecutive_missed: int = Field(
        5,
        ge=1,
        le=1000,
        description="trip after this many consecutive cycles that each missed deadlines "
        "(a single late cycle on a shared VM is counted, not tripped on)",
    )
    max_stall_s: float = Field(
        0.1,
        gt=0,
        le=1.0,
        description="trip when one cycle starts this long after its deadline, s: the process was stalled "
        "(SIGSTOP, a VM pause, swap) and the arm ran under its last command meanwhile",
    )
    max_input_age_s: float = Field(
        0.05, gt=0, le=MAX_GUARD_TIME_S, description="trip when the newest fresh input sample is older than this, s"
    )
    saturation_hold_s: float = Field(
        2.0, gt=0, le=60.0, description="trip when any output channel stays saturated this long without a break, s"
    )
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
        q_min, q_max, qd_max = lim.q_min_rad, lim.q_max_rad, lim.qd_max_rad_s
        q1, q2 = q[0], q[1]
        v1, v2 = qd[0], qd[1]
        # every value inside its (finite) limits, so finite: none of the per-joint checks below trips
        if (
            q_min[0] <= q1 <= q_max[0]
            and q_min[1] <= q2 <= q_max[1]
            and -qd_max[0] <= v1 <= qd_max[0]
            and -qd_max[1] <= v2 <= qd_max[1]
        ):
            s = self._measure(q)
            if s < lim.singularity_margin:
                self._singular(t_s, s, q)
            return
        isfinite = math.isfinite
        for i in (0, 1):
            qi, vi = q[i], qd[i]
            if not (isfinite(qi) and isfinite(vi)):
                self.trip(t_s, "nonfinite", f"joint {i + 1} input is not finite (q={qi}, qd={vi})")
                return
            if qi < q_min[i] or qi > q_max[i]:
                self.trip(
                    t_s,
                    "joint_limit",
                    f"joint {i + 1} at {qi:.4f} rad is outside [{lim.q_min_rad[i]}, {lim.q_max_rad[i]}] rad",
                )
            if abs(vi) > qd_max[i]:
                self.trip(t_s, "speed_limit", f"joint {i + 1} speed {vi:.3f} rad/s exceeds {lim.qd_max_rad_s[i]} rad/s")
        s = self._measure(q)
        if s < lim.singularity_margin:
            self._singular(t_s, s, q)

    def _singular(self, t_s: float, s: float, q) -> None:
        self.trip(
            t_s,
            "singularity",
            f"|sin(q2 − q1)| = {s:.4f} is below the margin {self.limits.singularity_margin} "
            f"(q = {q[0]:.4f}, {q[1]:.4f} rad)",
        )

    def check_following(self, t_s: float, q_ref, qd_ref, q, extra_rad) -> None:
        """Following error: |θd − θ| per joint within following_error_rad + following_error_per_rad_s·|θ̇d|
        + ``extra_rad`` (rad per joint: the last set-point step of a piecewise-constant reference)."""
        lim = self.limits
        band, per_speed = lim.following_error_rad, lim.following_error_per_rad_s
        # both joints within their bands (the comparison below, joint by joint): nothing to trip
        if (
            abs(q_ref[0] - q[0]) <= band + per_speed * abs(qd_ref[0]) + extra_rad[0]
            and abs(q_ref[1] - q[1]) <= band + per_speed * abs(qd_ref[1]) + extra_rad[1]
        ):
            return
        for i in (0, 1):
            err = q_ref[i] - q[i]
            allowed = band + per_speed * abs(qd_ref[i]) + extra_rad[i]
            if not abs(err) <= allowed:
                self.trip(
                    t_s,
                    "following_error",
                    f"joint {i + 1} is {err:+.4f} rad from its reference (allowed {allowed:.4f} rad = "
                    f"limits.following_error_rad {lim.following_error_rad:g} + following_error_per_rad_s "
                    f"{lim.following_error_per_rad_s:g} × |θ̇d| {abs(qd_ref[i]):.3f} rad/s"
                    + (f" + last step {extra_rad[i]:.3f} rad" if extra_rad[i] else "")
                    + "): a reversed or dead output, a wrong calibration sign, or an arm that is blocked",
                )
                return

    def check_reference_step(self, t_s: float, step_rad, elapsed_s: float) -> None:
        """The last line behind the planner: a continuous reference never moves further between two
        cycles than the speed limit allows over the reference time between them (plus the
        following-error band, for a new motion that starts at the measured arm rather than at the old
        reference). ``step_rad``: the reference's change per joint, rad; ``elapsed_s``: the reference
        time between the two samples, s — one period, or more when the loop skipped deadlines after a
        late wake-up (the stall itself is the timing guard's to judge, not this one's)."""
        lim = self.limits
        qd_max, band = lim.qd_max_rad_s, lim.following_error_rad
        if (
            abs(step_rad[0]) <= qd_max[0] * elapsed_s * 1.5 + band
            and abs(step_rad[1]) <= qd_max[1] * elapsed_s * 1.5 + band
        ):
            return  # both within what the speed limit allows (the comparison below, joint by joint)
        for i in (0, 1):
            allowed = qd_max[i] * elapsed_s * 1.5 + band
            if not abs(step_rad[i]) <= allowed:
                self.trip(
                    t_s,
                    "reference",
                    f"joint {i + 1} reference moved {step_rad[i]:+.4f} rad in {elapsed_s * 1e3:.3g} ms, "
                    f"more than the speed limit allows ({allowed:.4f} rad): the motion was not validated",
                )
                return

    def check_timing(self, t_s: float, consecutive_missed: int, input_age_s: float, latency_s: float = 0.0) -> None:
        p = self.params
        if latency_s > p.max_stall_s:
            self.trip(
                t_s,
                "timing",
                f"the cycle started {latency_s * 1e3:.1f} ms after its deadline "
                f"(stall budget guards.max_stall_s = {p.max_stall_s * 1e3:.0f} ms): the control process was stalled",
            )
        if consecutive_missed >= p.max_consecutive_missed:
            self.trip(
                t_s, "timing", f"{consecutive_missed} consecutive late cycles (budget {p.max_consecutive_missed})"
            )
        if input_age_s > p.max_input_age_s + self._age_slack_s:
            self.trip(
                t_s,
                "timing",
                f"newest input is {input_age_s * 1e3:.1f} ms old (budget {p.max_input_age_s * 1e3:.1f} ms)",
            )

    # --- post-controller --------------------------------------------------------------------
    def check_outputs(self, t_s: float, tau, saturation_mask: int) -> None:
        if not (math.isfinite(tau[0]) and math.isfinite(tau[1])):
            self.trip(t_s, "nonfinite", f"controller output is not finite (tau = {tau[0]}, {tau[1]} N·m)")
        if saturation_mask:
            self._sat_cycles += 1
            if self._sat_cycles >= self._sat_hold_cycles:
                self.trip(
                    t_s,
                    "saturation",
                    f"outputs saturated (mask {saturation_mask:#x}) for {self.params.saturation_hold_s} s without a break",
                )
        else:
            self._sat_cycles = 0
