"""Motions the daemon plans itself, and the one validation every motion goes through.

``validate_motion`` is the check every reference passes before the loop may follow it (the
configured trajectory of `sepa run`, the service's goto/track moves, an approach): joint limits,
singularity margin, speed, acceleration and the estimate's motor torque along the whole path at
the loop's rate (see :func:`sepa.trajectories.validate_trajectory`).

``shortest_move`` plans the daemon's own moves: a quintic from a measured state (angles, and the
speeds when the arm moves) to rest at a target, the shortest whose speed and acceleration stay
within a fraction of the limits and that validates — lengthened in steps of 25 % while only the
torque limit (or, from a moving start, the speed or acceleration limit) refuses it.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from sepa.errors import SepaError
from sepa.trajectories import (
    MIN_MOTION_PERIODS,
    QUINTIC_BRAKING_FACTOR,
    TrajectoryLimits,
    TrajectoryRefused,
    quintic_between,
    quintic_min_duration_s,
    validate_trajectory,
)

#: how many times a planned move is lengthened (×1.25) when only a limit that time relieves refuses it
LENGTHEN_RETRIES = 8


class MotionRefused(SepaError):
    """A motion that must not be run; ``kind`` is the validation's refusal kind (see
    :data:`sepa.trajectories.REFUSAL_KINDS`), ``t_s`` the reference time of the violation, s."""

    def __init__(self, message: str, kind: str = "other", t_s: float = 0.0):
        super().__init__(message)
        self.kind = kind
        self.t_s = t_s


@dataclass(frozen=True)
class MotionContext:
    """What validating and planning a motion needs: the controller's model *estimate*, the
    planning limits and the loop's rate (Hz)."""

    estimate: object
    limits: TrajectoryLimits
    rate_hz: float


def validate_motion(ctx: MotionContext, trajectory, duration_s: float = 0.0) -> None:
    """Refuse (MotionRefused, naming time and reason) a reference the arm must not follow;
    ``duration_s``: how long the run follows it (0: as long as the reference lasts), s."""
    try:
        validate_trajectory(trajectory, ctx.estimate, ctx.limits, duration_s, 1.0 / ctx.rate_hz)
    except TrajectoryRefused as exc:
        raise MotionRefused(f"trajectory refused before motion: {exc}", exc.kind, exc.t_s) from None


def shortest_move(ctx: MotionContext, q0, qf, speed_fraction: float, min_duration_s: float, v0=None):
    """The shortest quintic q0 → qf (rad; from speed v0 rad/s, or from rest) ending at rest, with
    speed and acceleration within ``speed_fraction`` of the limits, at least ``min_duration_s`` long
    (and never shorter than validation allows), that validates. Raises MotionRefused."""
    lim = ctx.limits
    vmax = [speed_fraction * v for v in lim.qd_max_rad_s]
    amax = [speed_fraction * a for a in lim.qdd_max_rad_s2]
    tf = quintic_min_duration_s(q0, qf, vmax, amax, max(min_duration_s, MIN_MOTION_PERIODS / ctx.rate_hz))
    moving = v0 is not None and bool(np.any(v0))
    if moving:
        tf = max(tf, max(QUINTIC_BRAKING_FACTOR * abs(v) / a for v, a in zip(v0, amax)))
    lengthen_on = ("torque", "speed", "acceleration") if moving else ("torque",)
    for attempt in range(LENGTHEN_RETRIES + 1):
        move = quintic_between(q0, qf, tf, v0)
        try:
            validate_motion(ctx, move)
            return move
        except MotionRefused as exc:
            if exc.kind not in lengthen_on or attempt == LENGTHEN_RETRIES:
                raise
            tf *= 1.25
    raise AssertionError("unreachable")
