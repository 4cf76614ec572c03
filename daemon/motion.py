"""Motions the daemon plans itself, and the one validation every motion goes through.

``validate_motion`` is the check every reference passes before the loop may follow it (the
configured trajectory of `sepa run`, the service's goto/track moves, an approach): joint limits,
singularity margin, speed, acceleration and the estimate's motor torque along the whole path at
the loop's rate (see :func:`sepa.trajectories.validate_trajectory`).

A refused point-to-point move says the shortest duration of it that passes, or that none does
(:class:`MotionRefused`).

``shortest_move`` plans the daemon's own moves: a quintic from a measured state (angles, and the
speeds when the arm moves) to rest at a target, the shortest whose speed and acceleration stay
within a fraction of the limits and that validates — lengthened in steps of 25 % while only the
torque limit (or, from a moving start, the speed or acceleration limit) refuses it.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, Callable

import numpy as np

from sepa.errors import SepaError
from sepa.trajectories import (
    MIN_MOTION_PERIODS,
    QUINTIC_BRAKING_FACTOR,
    MovingStartQuintic,
    PointToPointTrajectory,
    TrajectoryLimits,
    TrajectoryRefused,
    quintic_between,
    quintic_min_duration_s,
    validate_trajectory,
)

#: how many times a planned move is lengthened (×1.25) when only a limit that time relieves refuses it
LENGTHEN_RETRIES = 8


#: Refusal kinds a longer duration can relieve (a slower move needs less speed, acceleration and
#: inertial torque); the others (joint limits, singularity margin, non-finite) are the path's own.
TIME_RELIEVED = ("speed", "acceleration", "torque", "duration")
#: The longest duration the search for the shortest feasible one tries, as a multiple of the first.
LONGEST_FACTOR = 100.0
#: The search stops when the feasible and the refused duration are this close (relative).
DURATION_TOLERANCE = 2e-3


class MotionRefused(SepaError):
    """A motion that must not be run; ``kind`` is the validation's refusal kind (see
    :data:`sepa.trajectories.REFUSAL_KINDS`), ``t_s`` the reference time of the violation, s.

    ``shortest_s``: the shortest duration, s, of the same move that passes (None when not known
    or when none does); ``no_time_helps``: True when the path itself is refused, so no duration
    passes (the joint limits, the singularity margin, or the torque of holding still)."""

    def __init__(
        self,
        message: str,
        kind: str = "other",
        t_s: float = 0.0,
        shortest_s: float | None = None,
        no_time_helps: bool = False,
    ):
        super().__init__(message)
        self.kind = kind
        self.t_s = t_s
        self.shortest_s = shortest_s
        self.no_time_helps = no_time_helps

    def suggested_s(self) -> float | None:
        """``shortest_s`` rounded up to two significant digits (0.496 -> 0.5), s: a value to type."""
        return None if self.shortest_s is None else round_up_2(self.shortest_s)


def round_up_2(x: float) -> float:
    """``x`` > 0 rounded up to two significant digits, never below ``x`` (0.496 -> 0.5, 1.234 -> 1.3)."""
    step = 10.0 ** (math.floor(math.log10(x)) - 1)
    value = float(f"{math.ceil(x / step - 1e-9) * step:.2g}")
    return value if value >= x else float(f"{(math.ceil(x / step - 1e-9) + 1) * step:.2g}")


@dataclass(frozen=True)
class MotionContext:
    """What validating and planning a motion needs: the controller's model *estimate*, the
    planning limits and the loop's rate (Hz)."""

    estimate: object
    limits: TrajectoryLimits
    rate_hz: float


def validate_motion(ctx: MotionContext, trajectory, duration_s: float = 0.0, suggest: bool = True) -> None:
    """Refuse (MotionRefused, naming time and reason) a reference the arm must not follow;
    ``duration_s``: how long the run follows it (0: as long as the reference lasts), s.

    A point-to-point move (rest-to-rest quintic or cubic, or a quintic from a moving start) refused
    for speed, acceleration or torque says the shortest duration of the same move that passes
    (``MotionRefused.shortest_s``); one refused for its path (joint limits, singularity margin)
    says that no duration helps. ``suggest`` False: neither (no search; a planner that lengthens
    the move itself)."""
    try:
        _validate(ctx, trajectory, duration_s)
    except TrajectoryRefused as exc:
        message = f"trajectory refused before motion: {exc}"
        retime = _retimer(trajectory) if suggest else None
        if retime is None:
            raise MotionRefused(message, exc.kind, exc.t_s) from None
        if exc.kind not in TIME_RELIEVED:
            raise MotionRefused(
                f"{message}; no duration helps: the path itself is refused, not its speed",
                exc.kind,
                exc.t_s,
                no_time_helps=True,
            ) from None
        shortest, path_refusal = shortest_duration_s(ctx, trajectory, retime, duration_s)
        if shortest is None:
            why = f": slower, it is still refused: {path_refusal.reason}" if path_refusal else ""
            raise MotionRefused(
                f"{message}; no duration of this move passes{why}",
                exc.kind,
                exc.t_s,
                no_time_helps=True,
            ) from None
        raise MotionRefused(
            f"{message}; this move needs at least {shortest:.3f} s", exc.kind, exc.t_s, shortest_s=shortest
        ) from None


def _validate(ctx: MotionContext, trajectory, duration_s: float) -> None:
    validate_trajectory(trajectory, ctx.estimate, ctx.limits, duration_s, 1.0 / ctx.rate_hz)


def _retimer(trajectory) -> Callable[[float], object] | None:
    """The same move with another duration (s), for the moves whose duration is a free choice."""
    if isinstance(trajectory, PointToPointTrajectory):
        q0, qf = tuple(trajectory.q0_rad), tuple(trajectory.qf_rad)
        return lambda tf: PointToPointTrajectory(q0, qf, tf, trajectory.profile)
    if isinstance(trajectory, MovingStartQuintic):
        q0, v0, qf = tuple(trajectory.q0_rad), tuple(trajectory.v0_rad_s), tuple(trajectory.qf_rad)
        return lambda tf: MovingStartQuintic(q0, v0, qf, tf)
    return None


def shortest_duration_s(
    ctx: MotionContext, trajectory, retime: Callable[[float], object], duration_s: float = 0.0
) -> tuple[float | None, TrajectoryRefused | None]:
    """(the shortest duration, s, for which ``retime(duration)`` validates, None), or (None, the
    refusal of its path) when a slower move is refused for a reason no duration relieves, or
    (None, None) when none up to LONGEST_FACTOR times the first candidate passes.

    The first candidate is the closed form of a rest-to-rest move (peak speed kv·Δ/T, peak
    acceleration ka·Δ/T², kv = 15/8 and ka = 10/√3 for the quintic, 1.5 and 6 for the cubic, and at
    least MIN_MOTION_PERIODS loop periods); the torque limit (and a moving start) need a search:
    lengthened ×1.25 until the move passes, then bisected to DURATION_TOLERANCE."""
    lim = ctx.limits
    t_min = MIN_MOTION_PERIODS / ctx.rate_hz
    if isinstance(trajectory, PointToPointTrajectory):
        kv, ka = (1.875, 10.0 / math.sqrt(3.0)) if trajectory.profile == "quintic" else (1.5, 6.0)
        d = np.abs(np.asarray(trajectory.qf_rad) - np.asarray(trajectory.q0_rad))
        t_min = max(
            t_min,
            float(np.max(kv * d / np.asarray(lim.qd_max_rad_s))),
            float(np.max(np.sqrt(ka * d / np.asarray(lim.qdd_max_rad_s2)))),
        )
    t_min *= 1.0 + 1e-9  # the limits themselves are allowed: do not let rounding refuse them

    holding = _holding_refusal(ctx, trajectory)
    if holding is not None:  # the torque left as the move slows down (gravity) is already too much
        return None, holding
    path_refusal: list[TrajectoryRefused] = []

    def passes(tf: float) -> bool | None:
        """True: passes; False: refused for a time-relieved reason; None: refused for its path."""
        try:
            _validate(ctx, retime(tf), duration_s)
        except TrajectoryRefused as exc:
            if exc.kind in TIME_RELIEVED:
                return False
            path_refusal.append(exc)
            return None
        return True

    first = passes(t_min)
    if first:
        return t_min, None
    if first is None:
        return None, path_refusal[0]
    lo, hi = t_min, t_min * 1.25
    while True:
        ok = passes(hi)
        if ok:
            break
        if ok is None:
            return None, path_refusal[0]
        if hi > LONGEST_FACTOR * t_min:
            return None, None
        lo, hi = hi, hi * 1.25
    while hi - lo > DURATION_TOLERANCE * hi:
        mid = 0.5 * (lo + hi)
        if passes(mid):
            hi = mid
        else:  # refused (for whatever reason): the shortest passing duration is above mid
            lo = mid
    return hi, None


#: Points along a rest-to-rest path at which the holding torque is checked before any search.
HOLDING_POINTS = 200


def _holding_refusal(ctx: MotionContext, trajectory) -> TrajectoryRefused | None:
    """For a rest-to-rest move (whose path does not depend on its duration): the refusal of the
    torque of holding still somewhere on the path (gravity, what remains of τ as T grows), if any."""
    if not isinstance(trajectory, PointToPointTrajectory):
        return None
    model: Any = ctx.estimate  # a RobotModel (MotionContext keeps it untyped)
    limit = ctx.limits.torque_limits_for(model)
    q0, d = np.asarray(trajectory.q0_rad), np.asarray(trajectory.qf_rad) - np.asarray(trajectory.q0_rad)
    zero = np.zeros(2)
    for s in np.linspace(0.0, 1.0, HOLDING_POINTS):
        q = q0 + s * d
        tau = model.motor_torques(model.inverse_dynamics(q, zero, zero))
        for k, name in enumerate(model.motors):
            if not abs(tau[k]) <= limit[k]:
                return TrajectoryRefused(
                    0.0,
                    f"holding still at ({q[0]:.3f}, {q[1]:.3f}) rad, motor {name} needs {abs(tau[k]):.3f} N·m "
                    f"(estimate model), beyond its torque limit {limit[k]:.3f} N·m",
                    "torque",
                )
    return None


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
            validate_motion(ctx, move, suggest=False)
            return move
        except MotionRefused as exc:
            if exc.kind not in lengthen_on or attempt == LENGTHEN_RETRIES:
                raise
            tf *= 1.25
    raise AssertionError("unreachable")
