"""Reference motions θd(t), θ̇d(t), θ̈d(t), all analytic, and their validation before motion.

Every reference is a :class:`Trajectory` in the robot's two coordinates (``q2`` is θ3 in the
SEPA serial mode): ``sample(t_s) -> (q, qd, qdd)`` in rad, rad/s, rad/s². Derivatives are
exact derivatives of the position formula or of a smooth interpolant, never finite
differences. Before ``t = 0`` a reference gives its start with zero speed and acceleration;
after its end (``duration_s``) its final value with zero speed and acceleration.

Kinds (docs/domain/trajectories.md; config section ``[trajectory]``, :class:`TrajectoryParams`):

``sine``     θd = offset − amplitude·cos(ω t); starts at rest at offset − amplitude.
``quintic``  rest-to-rest θ0 + (θf − θ0)(10τ³ − 15τ⁴ + 6τ⁵), τ = t/tf (zero speed and
             acceleration at both ends).
``cubic``    θ0 + (θf − θ0)(3τ² − 2τ³) (zero speed at both ends; acceleration ±6Δ/tf² there).
``steps``    piecewise-constant set points: the start held for ``start_hold_s``, then each target
             for its hold (a short hold before the next step makes a double step); θ̇d = θ̈d = 0.
``table``    samples from a CSV file, interpolated by a C² piecewise polynomial (see
             :func:`load_table`).

:func:`validate_trajectory` refuses a reference that leaves the joint limits, comes inside the
singularity margin, or needs more speed, acceleration or motor torque than allowed
(:class:`TrajectoryLimits`: the source fixed none of these, docs/domain/control-laws.md#what-the-source-left-open; the defaults are the
daemon's own).
"""

from __future__ import annotations

import abc
import bisect
import csv
import math
import os
import stat
import time
from array import array
from pathlib import Path
from typing import Literal, Sequence

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, field_validator, model_validator

from sepa.errors import SepaError, UsageError

TAU = 2.0 * math.pi

#: Named sine speeds, rad/s (docs/domain/trajectories.md#sine: slow, medium, fast).
SINE_OMEGA_RAD_S = {"slow": math.pi / 8, "medium": math.pi / 4, "fast": math.pi / 2}
#: Spec defaults.
SINE_OFFSET_RAD = (math.pi / 2, math.pi)
SINE_AMPLITUDE_RAD = math.pi / 4
QUINTIC_Q0_RAD = (0.1745, 0.7854)
QUINTIC_QF_RAD = (1.5708, 2.8798)
QUINTIC_DURATION_S = 1.0
CUBIC_Q0_RAD = (math.pi / 18, math.pi / 4)
CUBIC_QF_RAD = (math.pi / 2, 2 * math.pi / 3)
CUBIC_DURATION_S = 2.0
STEPS_START_RAD = (math.pi / 4, 3 * math.pi / 4)
STEPS_START_HOLD_S = 1.0
STEPS_HOLD_S = 3.0

Pair = tuple[float, float]
Sample = tuple[np.ndarray, np.ndarray, np.ndarray]
#: one sample as floats: θd1, θd2 rad, θ̇d1, θ̇d2 rad/s, θ̈d1, θ̈d2 rad/s² (Trajectory.sample_f)
SampleF = tuple[float, float, float, float, float, float]


class TrajectoryError(UsageError):
    """A reference that cannot be built (bad parameters, bad table file): exit status 2."""


class TrajectoryRefused(SepaError):
    """A reference refused by :func:`validate_trajectory` before any motion (exit status 1).

    ``t_s``: the reference time of the first violation, s; ``reason``: what is violated; ``kind``:
    which check refused it (one of :data:`REFUSAL_KINDS`), for callers that react to it (a planner
    that lengthens a move the torque limit refused) without reading the text.
    """

    def __init__(self, t_s: float, reason: str, kind: str = "other"):
        super().__init__(f"refused at t={t_s:.3f} s: {reason}")
        self.t_s = float(t_s)
        self.reason = reason
        self.kind = kind


#: What :func:`validate_trajectory` can refuse a reference for.
REFUSAL_KINDS = (
    "nonfinite",
    "joint_limit",
    "singularity",
    "speed",
    "acceleration",
    "torque",
    "duration",
    "unbounded",
    "other",
)
#: A motion shorter than this many loop periods is refused: the loop could not follow it, and a
#: validation sampled at the loop's rate would see little more than its two ends.
MIN_MOTION_PERIODS = 10
#: A finite motion is validated at no fewer than this many points along it (finer than the loop's
#: period when the motion is short).
MIN_VALIDATION_POINTS = 200


def finite_pair(x: Sequence[float], what: str, error: type[Exception] | None = None) -> np.ndarray:
    """``x`` as an array of 2 finite floats, or ``error`` (default TrajectoryError) naming ``what``."""
    a = np.asarray(x, dtype=float).reshape(-1)
    if a.shape != (2,) or not np.all(np.isfinite(a)):
        raise (error or TrajectoryError)(f"{what} needs 2 finite values, got {list(np.asarray(x).reshape(-1))}")
    return a


_pair = finite_pair


def fmt_q(q: Sequence[float]) -> str:
    """A pair of joint values for messages: ``(0.7854, 2.3562)``."""
    return "(" + ", ".join(f"{float(v):.4f}" for v in q) + ")"


_fmt = fmt_q


# ================================================================================================
# Trajectory objects
# ================================================================================================
class Trajectory(abc.ABC):
    """A joint-space reference. ``sample(t)`` is cheap (plain floats, three small arrays).

    Attributes: ``kind`` (str), ``duration_s`` (end time, ``math.inf`` when unbounded),
    ``period_s`` (the period of a periodic reference, else None), ``periodic_from_s`` (the time
    from which it repeats with that period), ``piecewise_constant`` (True for set points).
    """

    kind: str = "abstract"
    duration_s: float = 0.0
    period_s: float | None = None
    periodic_from_s: float = 0.0
    piecewise_constant: bool = False

    @abc.abstractmethod
    def sample(self, t_s: float) -> Sample:
        """(θd, θ̇d, θ̈d) at reference time t_s: three arrays of 2, rad, rad/s, rad/s²."""

    def sample_f(self, t_s: float) -> SampleF:
        """:meth:`sample` as six Python floats (θd1, θd2, θ̇d1, θ̇d2, θ̈d1, θ̈d2): the loop's per-cycle
        form. This generic one converts sample()'s arrays; a kind may override it with float math
        that computes the same numbers (see :func:`float_sample` for when the loop uses it)."""
        q, qd, qdd = self.sample(t_s)
        return float(q[0]), float(q[1]), float(qd[0]), float(qd[1]), float(qdd[0]), float(qdd[1])

    def sample_many(self, t_s: np.ndarray) -> Sample:
        """Vectorised sample: arrays of shape (N, 2) for N times (validation, plots)."""
        t = np.asarray(t_s, dtype=float).reshape(-1)
        out = np.empty((3, t.size, 2))
        for i, ti in enumerate(t):
            q, qd, qdd = self.sample(float(ti))
            out[0, i], out[1, i], out[2, i] = q, qd, qdd
        return out[0], out[1], out[2]

    def start(self) -> np.ndarray:
        """θd at t = 0, rad (where an approach move must bring the robot first)."""
        return self.sample(0.0)[0]

    def steps(self) -> list[tuple[float, np.ndarray]]:
        """Set-point changes as (time s, target rad); empty for a continuous reference."""
        return []

    @abc.abstractmethod
    def describe(self) -> str:
        """One line for logs and the run summary."""

    def __repr__(self) -> str:
        return f"<{type(self).__name__}: {self.describe()}>"


class SineTrajectory(Trajectory):
    """θd = offset − amplitude·cos(ω t), θ̇d = amplitude·ω·sin(ω t), θ̈d = amplitude·ω²·cos(ω t).

    ``duration_s`` 0 or inf = unbounded (runs as long as the run); otherwise it stops (holds)
    at ``duration_s``. The reference starts at rest at ``offset − amplitude``.
    """

    kind = "sine"

    def __init__(
        self,
        omega_rad_s: float,
        offset_rad: Sequence[float] = SINE_OFFSET_RAD,
        amplitude_rad: float | Sequence[float] = SINE_AMPLITUDE_RAD,
        duration_s: float = 0.0,
    ):
        if not (omega_rad_s > 0 and math.isfinite(omega_rad_s)):
            raise TrajectoryError(f"trajectory.omega_rad_s must be a positive number of rad/s, got {omega_rad_s}")
        if not duration_s >= 0:
            raise TrajectoryError(f"trajectory.duration_s must be ≥ 0 s (0 = unbounded), got {duration_s}")
        amp = (
            np.broadcast_to(np.asarray(amplitude_rad, dtype=float), (2,))
            if np.ndim(amplitude_rad) == 0
            else np.asarray(amplitude_rad, dtype=float)
        )
        self.omega_rad_s = float(omega_rad_s)
        self.offset_rad = _pair(offset_rad, "trajectory.offset_rad")
        self.amplitude_rad = _pair(amp, "trajectory.amplitude_rad")
        self.duration_s = math.inf if duration_s == 0 else float(duration_s)
        self.period_s = TAU / self.omega_rad_s
        self._o = (float(self.offset_rad[0]), float(self.offset_rad[1]))
        self._a = (float(self.amplitude_rad[0]), float(self.amplitude_rad[1]))
        self._q_start = self._position(0.0)
        self._q_end = self._position(self.duration_s) if math.isfinite(self.duration_s) else None
        self._q_start_f = (*self._q_start.tolist(), 0.0, 0.0, 0.0, 0.0)
        self._q_end_f = None if self._q_end is None else (*self._q_end.tolist(), 0.0, 0.0, 0.0, 0.0)

    def _position(self, t: float) -> np.ndarray:
        c = math.cos(self.omega_rad_s * t)
        return np.array([self._o[0] - self._a[0] * c, self._o[1] - self._a[1] * c])

    def sample(self, t_s: float) -> Sample:
        if t_s < 0.0:
            return self._q_start.copy(), np.zeros(2), np.zeros(2)
        if t_s >= self.duration_s:
            return self._q_end.copy(), np.zeros(2), np.zeros(2)
        w = self.omega_rad_s
        c = math.cos(w * t_s)
        s = math.sin(w * t_s)
        (o1, o2), (a1, a2) = self._o, self._a
        return (
            np.array([o1 - a1 * c, o2 - a2 * c]),
            np.array([a1 * w * s, a2 * w * s]),
            np.array([a1 * w * w * c, a2 * w * w * c]),
        )

    def sample_f(self, t_s: float) -> SampleF:
        """:meth:`sample` in floats, the same operations (tests/test_loopcycle_units.py)."""
        if t_s < 0.0:
            return self._q_start_f
        if t_s >= self.duration_s:
            return self._q_end_f  # type: ignore[return-value]  # duration finite here
        w = self.omega_rad_s
        c = math.cos(w * t_s)
        s = math.sin(w * t_s)
        (o1, o2), (a1, a2) = self._o, self._a
        return o1 - a1 * c, o2 - a2 * c, a1 * w * s, a2 * w * s, a1 * w * w * c, a2 * w * w * c

    def sample_many(self, t_s: np.ndarray) -> Sample:
        t = np.asarray(t_s, dtype=float).reshape(-1)
        tc = np.clip(t, 0.0, None)
        w = self.omega_rad_s
        c = np.cos(w * tc)[:, None]
        s = np.sin(w * tc)[:, None]
        a, o = self.amplitude_rad[None, :], self.offset_rad[None, :]
        q, qd, qdd = o - a * c, a * w * s, a * w * w * c
        before = t < 0.0
        qdd[before] = 0.0
        after = t >= self.duration_s
        if after.any():
            q[after] = self._q_end
            qd[after] = 0.0
            qdd[after] = 0.0
        return q, qd, qdd

    def describe(self) -> str:
        name = next((k for k, v in SINE_OMEGA_RAD_S.items() if abs(v - self.omega_rad_s) < 1e-12), None)
        dur = "unbounded" if math.isinf(self.duration_s) else f"{self.duration_s:g} s"
        return (
            f"sine ω = {self.omega_rad_s:.4f} rad/s"
            + (f" ({name})" if name else "")
            + f", offset {_fmt(self.offset_rad)} rad, amplitude {_fmt(self.amplitude_rad)} rad, {dur}"
        )


class PointToPointTrajectory(Trajectory):
    """Rest-to-rest polynomial time scaling θ0 + (θf − θ0)·s(t/tf).

    ``profile`` "quintic": s = 10τ³ − 15τ⁴ + 6τ⁵ (zero speed and acceleration at both ends);
    "cubic": s = 3τ² − 2τ³ (zero speed at both ends). Peak speed 1.875·|Δ|/tf (quintic),
    1.5·|Δ|/tf (cubic); peak acceleration 5.7735·|Δ|/tf² (quintic), 6·|Δ|/tf² (cubic).
    """

    def __init__(
        self,
        q0_rad: Sequence[float],
        qf_rad: Sequence[float],
        duration_s: float,
        profile: Literal["quintic", "cubic"] = "quintic",
    ):
        if not (duration_s > 0 and math.isfinite(duration_s)):
            raise TrajectoryError(
                f"trajectory.duration_s of a {profile} must be a positive number of s, got {duration_s}"
            )
        if profile not in ("quintic", "cubic"):
            raise TrajectoryError(f"point-to-point profile must be 'quintic' or 'cubic', got {profile!r}")
        self.kind = profile
        self.profile = profile
        self.q0_rad = _pair(q0_rad, "trajectory.q0_rad")
        self.qf_rad = _pair(qf_rad, "trajectory.qf_rad")
        self.duration_s = float(duration_s)
        self._q0 = (float(self.q0_rad[0]), float(self.q0_rad[1]))
        self._d = (float(self.qf_rad[0] - self.q0_rad[0]), float(self.qf_rad[1] - self.q0_rad[1]))
        self._inv_tf = 1.0 / self.duration_s

    def _scaling(self, tau: float) -> tuple[float, float, float]:
        """(s, ds/dt, d²s/dt²) at τ ∈ [0, 1]."""
        k = self._inv_tf
        if self.profile == "quintic":
            t2 = tau * tau
            t3 = t2 * tau
            return (
                t3 * (10.0 - 15.0 * tau + 6.0 * t2),
                30.0 * t2 * (1.0 - 2.0 * tau + t2) * k,
                60.0 * tau * (1.0 - 3.0 * tau + 2.0 * t2) * k * k,
            )
        return (tau * tau * (3.0 - 2.0 * tau), 6.0 * tau * (1.0 - tau) * k, (6.0 - 12.0 * tau) * k * k)

    def sample(self, t_s: float) -> Sample:
        (q01, q02), (d1, d2) = self._q0, self._d
        if t_s < 0.0:
            return np.array([q01, q02]), np.zeros(2), np.zeros(2)
        if t_s >= self.duration_s:
            return np.array([q01 + d1, q02 + d2]), np.zeros(2), np.zeros(2)
        s, ds, dds = self._scaling(t_s * self._inv_tf)
        return (np.array([q01 + d1 * s, q02 + d2 * s]), np.array([d1 * ds, d2 * ds]), np.array([d1 * dds, d2 * dds]))

    def sample_many(self, t_s: np.ndarray) -> Sample:
        t = np.asarray(t_s, dtype=float).reshape(-1)
        tau = np.clip(t * self._inv_tf, 0.0, 1.0)
        k = self._inv_tf
        if self.profile == "quintic":
            s = tau**3 * (10 - 15 * tau + 6 * tau**2)
            ds = 30 * tau**2 * (1 - 2 * tau + tau**2) * k
            dds = 60 * tau * (1 - 3 * tau + 2 * tau**2) * k * k
        else:
            s = tau**2 * (3 - 2 * tau)
            ds = 6 * tau * (1 - tau) * k
            dds = (6 - 12 * tau) * k * k
        outside = (t < 0.0) | (t >= self.duration_s)
        ds = np.where(outside, 0.0, ds)
        dds = np.where(outside, 0.0, dds)
        d = (self.qf_rad - self.q0_rad)[None, :]
        return self.q0_rad[None, :] + d * s[:, None], d * ds[:, None], d * dds[:, None]

    def describe(self) -> str:
        return f"{self.profile} {_fmt(self.q0_rad)} → {_fmt(self.qf_rad)} rad in {self.duration_s:g} s"


#: peak |θ̈|·tf/|v0| of a moving-start quintic that comes back to rest where it started (Δ = 0):
#: max over τ of |−36τ + 96τ² − 60τ³|, at τ ≈ 0.243 — the least tf that brakes v0 within a is 3.94·|v0|/a
QUINTIC_BRAKING_FACTOR = 3.9402


class MovingStartQuintic(Trajectory):
    """Quintic from a moving start to rest: θ(0) = θ0, θ̇(0) = v0, θ̈(0) = 0; θ(tf) = θf, θ̇(tf) = θ̈(tf) = 0.

    Per joint θ(t) = θ0 + v0·t + c3·t³ + c4·t⁴ + c5·t⁵ with, for Δ = θf − θ0,
    c3 = (20Δ − 12·v0·tf)/(2tf³), c4 = (16·v0·tf − 30Δ)/(2tf⁴), c5 = (12Δ − 6·v0·tf)/(2tf⁵).
    With v0 = 0 it is the rest-to-rest quintic. The daemon's goto/approach from a moving arm.
    """

    kind = "quintic"

    def __init__(self, q0_rad: Sequence[float], v0_rad_s: Sequence[float], qf_rad: Sequence[float], duration_s: float):
        if not (duration_s > 0 and math.isfinite(duration_s)):
            raise TrajectoryError(f"a quintic's duration must be a positive number of s, got {duration_s}")
        self.q0_rad = _pair(q0_rad, "q0_rad")
        self.v0_rad_s = _pair(v0_rad_s, "v0_rad_s")
        self.qf_rad = _pair(qf_rad, "qf_rad")
        self.duration_s = tf = float(duration_s)
        d, v = self.qf_rad - self.q0_rad, self.v0_rad_s
        #: (4, 2): v0, c3, c4, c5 per joint
        self._c = np.array(
            [
                v,
                (20 * d - 12 * v * tf) / (2 * tf**3),
                (16 * v * tf - 30 * d) / (2 * tf**4),
                (12 * d - 6 * v * tf) / (2 * tf**5),
            ]
        )

    def sample(self, t_s: float) -> Sample:
        if t_s < 0.0:
            t_s = 0.0
        if t_s >= self.duration_s:
            return self.qf_rad.copy(), np.zeros(2), np.zeros(2)
        c1, c3, c4, c5 = self._c
        t, t2 = t_s, t_s * t_s
        q = self.q0_rad + c1 * t + t2 * t * (c3 + t * (c4 + t * c5))
        qd = c1 + t2 * (3 * c3 + t * (4 * c4 + 5 * t * c5))
        qdd = t * (6 * c3 + t * (12 * c4 + 20 * t * c5))
        return q, qd, qdd

    def describe(self) -> str:
        return (
            f"quintic {_fmt(self.q0_rad)} → {_fmt(self.qf_rad)} rad in {self.duration_s:.3g} s, "
            f"starting at {_fmt(self.v0_rad_s)} rad/s"
        )


def quintic_between(
    q0_rad: Sequence[float], qf_rad: Sequence[float], duration_s: float, v0_rad_s: Sequence[float] | None = None
) -> Trajectory:
    """Quintic from q0 to qf in duration_s, ending at rest (the daemon's goto/approach moves):
    rest-to-rest, or from the initial speed v0 (rad/s) when one is given and not zero."""
    if v0_rad_s is None or not np.any(np.asarray(v0_rad_s, dtype=float)):
        return PointToPointTrajectory(q0_rad, qf_rad, duration_s, "quintic")
    return MovingStartQuintic(q0_rad, v0_rad_s, qf_rad, duration_s)


def quintic_min_duration_s(
    q0_rad: Sequence[float],
    qf_rad: Sequence[float],
    qd_max_rad_s: Sequence[float],
    qdd_max_rad_s2: Sequence[float],
    min_duration_s: float = 0.0,
) -> float:
    """Shortest tf for which a rest-to-rest quintic q0 → qf keeps every joint within
    qd_max (peak 1.875·|Δ|/tf) and qdd_max (peak 5.7735·|Δ|/tf²), and at least min_duration_s, s."""
    d = np.abs(_pair(qf_rad, "qf_rad") - _pair(q0_rad, "q0_rad"))
    vmax = _pair(qd_max_rad_s, "qd_max_rad_s")
    amax = _pair(qdd_max_rad_s2, "qdd_max_rad_s2")
    if np.any(vmax <= 0) or np.any(amax <= 0):
        raise TrajectoryError("speed and acceleration limits must be positive")
    tf = max(float(np.max(1.875 * d / vmax)), float(np.max(np.sqrt(10.0 / math.sqrt(3.0) * d / amax))))
    return max(tf, float(min_duration_s))


class StepsTrajectory(Trajectory):
    """Piecewise-constant set points. θd = start for t < t₁, then targets[i] for t ∈ [tᵢ, tᵢ₊₁),
    with t₁ = start_hold_s and tᵢ₊₁ = tᵢ + hold_s[i]; θ̇d = θ̈d = 0 throughout.
    ``duration_s`` = t_last + hold_last (the last target is held after it as well)."""

    kind = "steps"
    piecewise_constant = True

    def __init__(
        self,
        start_rad: Sequence[float],
        targets_rad: Sequence[Sequence[float]],
        hold_s: float | Sequence[float],
        start_hold_s: float = STEPS_START_HOLD_S,
    ):
        if len(targets_rad) == 0:
            raise TrajectoryError("trajectory.targets_rad needs at least one set point [q1, q2]")
        holds = [float(hold_s)] * len(targets_rad) if np.ndim(hold_s) == 0 else [float(h) for h in hold_s]
        if len(holds) != len(targets_rad):
            raise TrajectoryError(
                f"trajectory.hold_s has {len(holds)} values for {len(targets_rad)} set points: give one value, or one per set point"
            )
        for i, h in enumerate(holds):
            if not (h > 0 and math.isfinite(h)):
                raise TrajectoryError(f"trajectory.hold_s[{i}] must be a positive number of s, got {h}")
        if not (start_hold_s >= 0 and math.isfinite(start_hold_s)):
            raise TrajectoryError(f"trajectory.start_hold_s must be ≥ 0 s, got {start_hold_s}")
        self.start_rad = _pair(start_rad, "trajectory.start_rad")
        self.targets_rad = [_pair(q, f"trajectory.targets_rad[{i}]") for i, q in enumerate(targets_rad)]
        self.hold_s = holds
        self.start_hold_s = float(start_hold_s)
        times = [self.start_hold_s]
        for h in holds[:-1]:
            times.append(times[-1] + h)
        self.step_times_s = times
        self.duration_s = times[-1] + holds[-1]
        self._values = [self.start_rad] + self.targets_rad

    def _index(self, t_s: float) -> int:
        return bisect.bisect_right(self.step_times_s, t_s)

    def sample(self, t_s: float) -> Sample:
        return self._values[self._index(t_s)].copy(), np.zeros(2), np.zeros(2)

    def sample_many(self, t_s: np.ndarray) -> Sample:
        t = np.asarray(t_s, dtype=float).reshape(-1)
        idx = np.searchsorted(np.asarray(self.step_times_s), t, side="right")
        q = np.asarray(self._values)[idx]
        return q, np.zeros_like(q), np.zeros_like(q)

    def start(self) -> np.ndarray:
        return self.start_rad.copy()

    def steps(self) -> list[tuple[float, np.ndarray]]:
        return [(t, q.copy()) for t, q in zip(self.step_times_s, self.targets_rad)]

    def describe(self) -> str:
        pts = ", ".join(f"{_fmt(q)} at {t:g} s" for t, q in zip(self.step_times_s, self.targets_rad))
        return f"steps from {_fmt(self.start_rad)} rad: {pts}; ends {self.duration_s:g} s"


class TableTrajectory(Trajectory):
    """A reference through tabulated samples, as a C² (or C¹) piecewise polynomial.

    Built by :func:`load_table` (or directly from arrays). Per joint:

    - positions only: a not-a-knot cubic spline through (t, q) — C², θ̈d piecewise linear;
    - positions and speeds: a quintic Hermite through (q, q̇, q̈*) with q̈* from a cubic spline
      through (t, q̇) — C²;
    - positions, speeds and accelerations: the quintic Hermite through the given values — C².

    θ̇d, θ̈d are the exact derivatives of the interpolant. Evaluation per call: a bisection and
    a Horner scheme in plain floats.

    The breakpoints and the coefficients are kept as flat ``array('d')`` buffers, and the scipy
    polynomials that :meth:`sample_many` uses are rebuilt from them on first use and never
    pickled. So a table handed to the running loop (``sepa send track``) unpickles as a few
    memory copies — no per-sample Python objects, no scipy import in the control thread — however
    long it is.
    """

    kind = "table"

    def __init__(
        self,
        t_s: np.ndarray,
        q_rad: np.ndarray,
        qd_rad_s: np.ndarray | None = None,
        qdd_rad_s2: np.ndarray | None = None,
        source: str = "table",
    ):
        from scipy.interpolate import BPoly, CubicSpline, PPoly

        t = np.asarray(t_s, dtype=float).reshape(-1)
        q = np.asarray(q_rad, dtype=float).reshape(t.size, 2)
        if t.size < 2:
            raise TrajectoryError(f"{source}: a table needs at least 2 samples, got {t.size}")
        if t[0] != 0.0 or np.any(np.diff(t) <= 0):
            raise TrajectoryError(f"{source}: times must start at 0 s and increase strictly")
        if qdd_rad_s2 is not None and qd_rad_s is None:
            raise TrajectoryError(f"{source}: accelerations need the speeds too")
        self.source = source
        self.has_speeds = qd_rad_s is not None
        self.has_accelerations = qdd_rad_s2 is not None
        polys = []
        for j in range(2):
            if qd_rad_s is None:
                pp = CubicSpline(t, q[:, j], bc_type="not-a-knot")
            else:
                qd = np.asarray(qd_rad_s, dtype=float).reshape(t.size, 2)[:, j]
                if qdd_rad_s2 is None:
                    qdd = CubicSpline(t, qd, bc_type="not-a-knot")(t, 1)
                else:
                    qdd = np.asarray(qdd_rad_s2, dtype=float).reshape(t.size, 2)[:, j]
                bp = BPoly.from_derivatives(t, np.column_stack([q[:, j], qd, qdd]))
                pp = PPoly.from_bernstein_basis(bp)
            polys.append(PPoly(pp.c, pp.x, extrapolate=False))
        self.duration_s = float(t[-1])
        self._breaks = array("d", t.tobytes())
        #: coefficients per interval i, joint j, highest power first: flat index (i·2 + j)·order + m
        self._order = int(polys[0].c.shape[0])
        coef = np.stack([np.asarray(p.c, dtype=float).T for p in polys], axis=1)  # (intervals, joint, order)
        self._coef = array("d", np.ascontiguousarray(coef).tobytes())
        self._q_start = np.array([float(q[0, 0]), float(q[0, 1])])
        self._q_end = np.array([float(q[-1, 0]), float(q[-1, 1])])
        self._polys: tuple[list, list, list] | None = (
            polys,
            [p.derivative(1) for p in polys],
            [p.derivative(2) for p in polys],
        )

    def __getstate__(self) -> dict:
        state = self.__dict__.copy()
        state["_polys"] = None  # rebuilt from _breaks and _coef where sample_many is used
        return state

    def _piecewise(self) -> tuple[list, list, list]:
        """The scipy polynomials of q, q̇, q̈ per joint (rebuilt from the buffers after unpickling)."""
        if self._polys is None:
            from scipy.interpolate import PPoly

            x = np.frombuffer(self._breaks, dtype=float)
            coef = np.frombuffer(self._coef, dtype=float).reshape(x.size - 1, 2, self._order)
            polys = [PPoly(np.ascontiguousarray(coef[:, j, :].T), x, extrapolate=False) for j in range(2)]
            self._polys = (polys, [p.derivative(1) for p in polys], [p.derivative(2) for p in polys])
        return self._polys

    def sample(self, t_s: float) -> Sample:
        if t_s <= 0.0:
            if t_s < 0.0:
                return self._q_start.copy(), np.zeros(2), np.zeros(2)
            i = 0
        elif t_s >= self.duration_s:
            return self._q_end.copy(), np.zeros(2), np.zeros(2)
        else:
            i = bisect.bisect_right(self._breaks, t_s) - 1
        x = t_s - self._breaks[i]
        k = self._order
        base = 2 * k * i
        c = self._coef[base : base + 2 * k]
        out = []
        for lo in (0, k):
            # Horner for p, p', p'' at once
            p = dp = ddp = 0.0
            for m in range(lo, lo + k):
                ddp = ddp * x + 2.0 * dp
                dp = dp * x + p
                p = p * x + c[m]
            out.append((p, dp, ddp))
        (p1, d1, dd1), (p2, d2, dd2) = out
        return np.array([p1, p2]), np.array([d1, d2]), np.array([dd1, dd2])

    def sample_many(self, t_s: np.ndarray) -> Sample:
        t = np.asarray(t_s, dtype=float).reshape(-1)
        tc = np.clip(t, 0.0, self.duration_s)
        pp, pp_d, pp_dd = self._piecewise()
        q = np.column_stack([p(tc) for p in pp])
        qd = np.column_stack([p(tc) for p in pp_d])
        qdd = np.column_stack([p(tc) for p in pp_dd])
        outside = (t < 0.0) | (t >= self.duration_s)
        qd[outside] = 0.0
        qdd[outside] = 0.0
        q[t >= self.duration_s] = self._q_end
        return q, qd, qdd

    def describe(self) -> str:
        cols = "q" + (", qd" if self.has_speeds else "") + (", qdd" if self.has_accelerations else "")
        return f"table {self.source} ({len(self._breaks)} samples of {cols}, {self.duration_s:g} s)"


class ShiftedTrajectory(Trajectory):
    """``inner`` started at loop time ``t0_s``: sample(t) = inner.sample(t − t0_s); before t0_s it
    holds inner's start at rest."""

    def __init__(self, inner: Trajectory, t0_s: float):
        if not math.isfinite(t0_s):
            raise TrajectoryError(f"shift must be a finite time, got {t0_s}")
        self.inner = inner
        self.t0_s = float(t0_s)
        self.kind = inner.kind
        self.duration_s = self.t0_s + inner.duration_s
        self.period_s = inner.period_s
        self.periodic_from_s = self.t0_s + inner.periodic_from_s
        self.piecewise_constant = inner.piecewise_constant
        self._inner_f = float_sample(inner)

    def sample(self, t_s: float) -> Sample:
        return self.inner.sample(t_s - self.t0_s)

    def sample_f(self, t_s: float) -> SampleF:
        return self._inner_f(t_s - self.t0_s)

    def sample_many(self, t_s: np.ndarray) -> Sample:
        return self.inner.sample_many(np.asarray(t_s, dtype=float) - self.t0_s)

    def start(self) -> np.ndarray:
        return self.inner.start()

    def steps(self) -> list[tuple[float, np.ndarray]]:
        return [(t + self.t0_s, q) for t, q in self.inner.steps()]

    def describe(self) -> str:
        return f"{self.inner.describe()}, started at t = {self.t0_s:g} s"


def float_sample(trajectory: Trajectory):
    """The trajectory's ``sample_f`` (bound) when it is the float form of its ``sample``, else the
    generic conversion of its ``sample`` (:meth:`Trajectory.sample_f`): a subclass that overrides
    ``sample`` alone (a test's jumping reference) is sampled through its own ``sample``."""
    mro = type(trajectory).__mro__
    owner_sample = next((k for k in mro if "sample" in vars(k)), None)
    owner_f = next((k for k in mro if "sample_f" in vars(k)), None)
    if "sample" in getattr(trajectory, "__dict__", {}) or owner_f not in (owner_sample, Trajectory):
        return Trajectory.sample_f.__get__(trajectory)
    return trajectory.sample_f


def shifted(trajectory: Trajectory, t0_s: float) -> Trajectory:
    """The same reference started at loop time t0_s (holding its start before that)."""
    if isinstance(trajectory, ShiftedTrajectory):
        return ShiftedTrajectory(trajectory.inner, trajectory.t0_s + t0_s)
    return ShiftedTrajectory(trajectory, t0_s)


# ================================================================================================
# Tables from CSV
# ================================================================================================
#: accepted header names per column (the unit-suffixed name first)
TABLE_COLUMNS: dict[str, tuple[str, ...]] = {
    "t_s": ("t_s", "t"),
    "q1_rad": ("q1_rad", "q1"),
    "q2_rad": ("q2_rad", "q2"),
    "qd1_rad_s": ("qd1_rad_s", "qd1"),
    "qd2_rad_s": ("qd2_rad_s", "qd2"),
    "qdd1_rad_s2": ("qdd1_rad_s2", "qdd1"),
    "qdd2_rad_s2": ("qdd2_rad_s2", "qdd2"),
}
_ALIAS = {alias: name for name, aliases in TABLE_COLUMNS.items() for alias in aliases}
_COLUMN_SETS = (
    ("t_s", "q1_rad", "q2_rad"),
    ("t_s", "q1_rad", "q2_rad", "qd1_rad_s", "qd2_rad_s"),
    ("t_s", "q1_rad", "q2_rad", "qd1_rad_s", "qd2_rad_s", "qdd1_rad_s2", "qdd2_rad_s2"),
)


#: the largest table trajectory read at all, bytes (``sepa run``; the service has its own, smaller
#: ``service.trajectory_max_bytes``)
TABLE_MAX_BYTES = 64 << 20
#: test hook: reading a table file first takes this many seconds (a table on a slow network disk), so
#: a service test can hold a table's plan in progress for as long as it needs, whatever the machine's load
TABLE_READ_DELAY_ENV = "SEPA_TRAJECTORY_FAULT_TABLE_READ_DELAY_S"


def read_table_file(
    path: str | Path, max_bytes: int = TABLE_MAX_BYTES, allowed_dirs: Sequence[str | Path] | None = None
) -> str:
    """The text of a table file, read only if it is a regular file of at most ``max_bytes`` bytes
    (and, with ``allowed_dirs``, only if its real path, symbolic links resolved, lies under one of
    them). Never blocks on a FIFO and never reads a device: the file is checked with ``stat``
    before it is opened, opened with ``O_NONBLOCK`` and checked again with ``fstat`` (so a file
    swapped in between is caught). Errors name the file and what is wrong, never its content."""
    p = Path(path)
    where = f"trajectory table {p}"
    try:
        st = os.stat(p)
    except OSError as exc:
        raise TrajectoryError(f"{where}: cannot be read ({exc.strerror or exc})") from None
    if not stat.S_ISREG(st.st_mode):
        raise TrajectoryError(f"{where}: not a regular file ({_file_kind(st.st_mode)}): refused")
    try:
        fd = os.open(p, os.O_RDONLY | os.O_NONBLOCK | os.O_CLOEXEC | getattr(os, "O_NOCTTY", 0))
    except OSError as exc:
        raise TrajectoryError(f"{where}: cannot be read ({exc.strerror or exc})") from None
    try:
        st = os.fstat(fd)
        if not stat.S_ISREG(st.st_mode):
            raise TrajectoryError(f"{where}: not a regular file ({_file_kind(st.st_mode)}): refused")
        if allowed_dirs is not None:
            real = (
                os.path.realpath(f"/proc/self/fd/{fd}")
                if os.path.exists(f"/proc/self/fd/{fd}")
                else os.path.realpath(p)
            )
            roots = [os.path.realpath(d) for d in allowed_dirs]
            if not any(os.path.commonpath([real, r]) == r for r in roots):
                shown = ", ".join(roots) if roots else "none configured"
                raise TrajectoryError(
                    f"{where}: outside the directories tables may be read from "
                    f"(service.trajectory_dirs: {shown}): refused"
                )
        if st.st_size > max_bytes:
            raise TrajectoryError(f"{where}: {st.st_size} bytes, more than the limit of {max_bytes} bytes: refused")
        delay_s = os.environ.get(TABLE_READ_DELAY_ENV)
        if delay_s:
            time.sleep(float(delay_s))
        chunks, total = [], 0
        while True:  # read at most max_bytes + 1: a file that grows while read is caught too
            chunk = os.read(fd, min(1 << 20, max_bytes + 1 - total))
            if not chunk:
                break
            chunks.append(chunk)
            total += len(chunk)
            if total > max_bytes:
                raise TrajectoryError(f"{where}: more than the limit of {max_bytes} bytes: refused")
    except BlockingIOError:
        raise TrajectoryError(f"{where}: would block: refused") from None
    except OSError as exc:
        raise TrajectoryError(f"{where}: cannot be read ({exc.strerror or exc})") from None
    finally:
        os.close(fd)
    try:
        return b"".join(chunks).decode("utf-8")
    except UnicodeDecodeError as exc:
        raise TrajectoryError(f"{where}: not UTF-8 text (byte {exc.start})") from None


def _file_kind(mode: int) -> str:
    for test, name in (
        (stat.S_ISDIR, "a directory"),
        (stat.S_ISFIFO, "a FIFO"),
        (stat.S_ISCHR, "a character device"),
        (stat.S_ISBLK, "a block device"),
        (stat.S_ISSOCK, "a socket"),
    ):
        if test(mode):
            return name
    return "not a plain file"


def load_table(
    path: str | Path,
    *,
    max_bytes: int = TABLE_MAX_BYTES,
    allowed_dirs: Sequence[str | Path] | None = None,
    quote_content: bool = True,
) -> TableTrajectory:
    """Read a reference table from CSV and build its :class:`TableTrajectory`.

    Format: a header line naming the columns (any order): ``t_s, q1_rad, q2_rad`` and optionally
    ``qd1_rad_s, qd2_rad_s`` (both) and then ``qdd1_rad_s2, qdd2_rad_s2`` (both); short names
    ``t, q1, q2, qd1, qd2, qdd1, qdd2`` are accepted. Then one row per sample, times in s from
    0, strictly increasing. Blank lines and lines starting with ``#`` are skipped.
    Errors name the file, the line and the column; the offending text too unless ``quote_content``
    is false (the service: a refusal must not show a client the content of a file it named).
    The file is read by :func:`read_table_file` (regular files only, ``max_bytes``, ``allowed_dirs``).
    """
    p = Path(path)
    text = read_table_file(p, max_bytes, allowed_dirs)
    q_ = (lambda t: f" {t.strip()!r}") if quote_content else (lambda t: "")
    rows: list[tuple[int, list[str]]] = []
    for lineno, line in enumerate(text.splitlines(), start=1):
        stripped = line.strip()
        if not stripped or stripped.startswith("#"):
            continue
        try:
            rows.append((lineno, next(csv.reader([line]))))
        except csv.Error as exc:
            raise TrajectoryError(f"trajectory table {p} line {lineno}: not CSV ({exc})") from None
    if not rows:
        raise TrajectoryError(f"trajectory table {p}: empty (no header line)")
    head_line, header = rows[0]
    names = []
    for col, h in enumerate(header, start=1):
        key = h.strip()
        if key not in _ALIAS:
            raise TrajectoryError(
                f"trajectory table {p} line {head_line}, column {col}: unknown column{q_(key)} "
                f"(expected {', '.join(TABLE_COLUMNS)})"
            )
        if _ALIAS[key] in names:
            raise TrajectoryError(
                f"trajectory table {p} line {head_line}, column {col}: column {_ALIAS[key]} given twice"
            )
        names.append(_ALIAS[key])
    if tuple(sorted(names, key=list(TABLE_COLUMNS).index)) not in _COLUMN_SETS:
        raise TrajectoryError(
            f"trajectory table {p} line {head_line}: columns {names} are not a valid set: give t_s, q1_rad, q2_rad, "
            "optionally with qd1_rad_s, qd2_rad_s, optionally then with qdd1_rad_s2, qdd2_rad_s2"
        )
    data = np.empty((len(rows) - 1, len(names)))
    prev_t = None
    for r, (lineno, fields) in enumerate(rows[1:]):
        if len(fields) != len(names):
            raise TrajectoryError(
                f"trajectory table {p} line {lineno}: {len(fields)} columns, the header has {len(names)}"
            )
        for col, (name, f) in enumerate(zip(names, fields), start=1):
            try:
                v = float(f)
            except ValueError:
                raise TrajectoryError(
                    f"trajectory table {p} line {lineno}, column {col} ({name}):{q_(f)} is not a number"
                ) from None
            if not math.isfinite(v):
                raise TrajectoryError(
                    f"trajectory table {p} line {lineno}, column {col} ({name}):{q_(f)} is not a finite number"
                )
            data[r, col - 1] = v
        t = data[r, names.index("t_s")]
        tcol = names.index("t_s") + 1
        if prev_t is None and t != 0.0:
            raise TrajectoryError(
                f"trajectory table {p} line {lineno}, column {tcol} (t_s): the first time must be 0 s, got {t:g} "
                "(shift the table)"
            )
        if prev_t is not None and not t > prev_t:
            raise TrajectoryError(
                f"trajectory table {p} line {lineno}, column {tcol} (t_s): time {t:g} s is not after the previous "
                f"{prev_t:g} s (times must increase strictly)"
            )
        prev_t = t
    if data.shape[0] < 2:
        raise TrajectoryError(f"trajectory table {p}: needs at least 2 samples, has {data.shape[0]}")

    def col(name: str) -> np.ndarray:
        return data[:, names.index(name)]

    q = np.column_stack([col("q1_rad"), col("q2_rad")])
    qd = np.column_stack([col("qd1_rad_s"), col("qd2_rad_s")]) if "qd1_rad_s" in names else None
    qdd = np.column_stack([col("qdd1_rad_s2"), col("qdd2_rad_s2")]) if "qdd1_rad_s2" in names else None
    return TableTrajectory(col("t_s"), q, qd, qdd, source=str(p))


# ================================================================================================
# Parameters
# ================================================================================================
#: the fields of TrajectoryParams that apply to each kind
TRAJECTORY_FIELDS: dict[str, frozenset[str]] = {
    "sine": frozenset({"speed", "omega_rad_s", "offset_rad", "amplitude_rad", "duration_s"}),
    "quintic": frozenset({"duration_s", "q0_rad", "qf_rad"}),
    "cubic": frozenset({"duration_s", "q0_rad", "qf_rad"}),
    "steps": frozenset({"start_rad", "start_hold_s", "targets_rad", "hold_s"}),
    "table": frozenset({"csv_path"}),
}


class TrajectoryParams(BaseModel):
    """The reference of a run (config section ``[trajectory]``). Only the fields of ``kind``
    may be set; unset fields take the defaults (docs/domain/trajectories.md)."""

    model_config = ConfigDict(extra="forbid")

    kind: Literal["sine", "quintic", "cubic", "steps", "table"] = Field("sine", description="reference kind")
    # sine
    speed: Literal["slow", "medium", "fast"] | None = Field(
        None, description="sine: named ω (π/8, π/4, π/2 rad/s); exclusive with omega_rad_s"
    )
    omega_rad_s: float | None = Field(None, gt=0, description="sine: angular frequency ω, rad/s; default π/4 (medium)")
    offset_rad: Pair | None = Field(None, description="sine: centre per joint, rad; default (π/2, π)")
    amplitude_rad: float | Pair | None = Field(
        None, description="sine: amplitude (one, or per joint), rad; default π/4"
    )
    # sine, quintic, cubic
    duration_s: float | None = Field(
        None, ge=0, description="sine: run length, 0 = unbounded (default); quintic/cubic: tf, s (default 1 / 2)"
    )
    # quintic, cubic
    q0_rad: Pair | None = Field(None, description="quintic/cubic: start, rad")
    qf_rad: Pair | None = Field(None, description="quintic/cubic: end, rad")
    # steps
    start_rad: Pair | None = Field(None, description="steps: starting configuration, rad; default (π/4, 3π/4)")
    start_hold_s: float | None = Field(
        None, ge=0, description="steps: time the start is held before the first step, s; default 1"
    )
    targets_rad: list[Pair] | None = Field(None, description="steps: set points [q1, q2], rad, in order")
    hold_s: float | list[float] | None = Field(
        None, description="steps: hold per set point (one value, or one per set point), s; default 3"
    )
    # table
    csv_path: str | None = Field(None, description="table: CSV file (relative to the configuration's folder)")
    # every kind: where the motion may start
    start_tolerance_rad: float = Field(
        0.005,
        gt=0,
        le=1.0,
        description="`sepa run`: the measured arm may differ from the reference's start by this much per joint, rad; "
        "beyond it an approach move is planned first (or the run is refused with approach = false). A "
        "deliberately disturbed start (a law's recovery from an initial error) raises it: the run then starts "
        "tracking with that error, and the following-error band widens by it",
    )
    approach: bool = Field(
        True,
        description="`sepa run`: plan an approach move when the arm is not at the reference's start "
        "(false: refuse to start, naming the error; `sepa run --no-approach`)",
    )

    @field_validator("hold_s")
    @classmethod
    def _holds_positive(cls, v):
        vals = [v] if isinstance(v, (int, float)) else (v or [])
        for h in vals:
            if not (h > 0 and math.isfinite(h)):
                raise ValueError(f"every hold must be a positive number of s, got {h}")
        return v

    @model_validator(mode="after")
    def _fields_apply_to_kind(self) -> "TrajectoryParams":
        allowed = TRAJECTORY_FIELDS[self.kind]
        for name in sorted(frozenset().union(*TRAJECTORY_FIELDS.values()) - allowed):
            if getattr(self, name) is not None:
                raise ValueError(f"trajectory.{name} does not apply to trajectory.kind = {self.kind!r}")
        if self.speed is not None and self.omega_rad_s is not None:
            raise ValueError("give trajectory.speed or trajectory.omega_rad_s, not both")
        if self.kind in ("quintic", "cubic") and self.duration_s == 0:
            raise ValueError(f"trajectory.duration_s of a {self.kind} must be > 0 s")
        if self.kind == "steps":
            if not self.targets_rad:
                raise ValueError("trajectory.targets_rad must list at least one set point for kind 'steps'")
            if isinstance(self.hold_s, list) and len(self.hold_s) != len(self.targets_rad):
                raise ValueError(
                    f"trajectory.hold_s has {len(self.hold_s)} values for {len(self.targets_rad)} set points: "
                    "give one value, or one per set point"
                )
        if self.kind == "table" and not self.csv_path:
            raise ValueError("trajectory.csv_path is required for kind 'table'")
        return self


def build_trajectory(params: TrajectoryParams, base_dir: str | Path | None = None) -> Trajectory:
    """A new :class:`Trajectory` from its parameters. ``base_dir`` resolves a relative csv_path."""
    p = params
    if p.kind == "sine":
        omega = p.omega_rad_s if p.omega_rad_s is not None else SINE_OMEGA_RAD_S[p.speed or "medium"]
        return SineTrajectory(
            omega,
            p.offset_rad or SINE_OFFSET_RAD,
            SINE_AMPLITUDE_RAD if p.amplitude_rad is None else p.amplitude_rad,
            p.duration_s or 0.0,
        )
    if p.kind == "quintic":
        return PointToPointTrajectory(
            p.q0_rad or QUINTIC_Q0_RAD, p.qf_rad or QUINTIC_QF_RAD, p.duration_s or QUINTIC_DURATION_S, "quintic"
        )
    if p.kind == "cubic":
        return PointToPointTrajectory(
            p.q0_rad or CUBIC_Q0_RAD, p.qf_rad or CUBIC_QF_RAD, p.duration_s or CUBIC_DURATION_S, "cubic"
        )
    if p.kind == "steps":
        return StepsTrajectory(
            p.start_rad or STEPS_START_RAD,
            p.targets_rad or [],
            STEPS_HOLD_S if p.hold_s is None else p.hold_s,
            STEPS_START_HOLD_S if p.start_hold_s is None else p.start_hold_s,
        )
    path = Path(p.csv_path or "")
    if base_dir is not None and not path.is_absolute():
        path = Path(base_dir) / path
    return load_table(path)


# ================================================================================================
# Validation
# ================================================================================================
class TrajectoryLimits(BaseModel):
    """Limits every reference is checked against before motion (config section ``[limits]``).

    The source fixed none of these (docs/domain/control-laws.md#what-the-source-left-open): every default here is the daemon's own,
    chosen to admit the source's reference motions on the two-cell rig — configure them per robot.
    """

    model_config = ConfigDict(extra="forbid")

    q_min_rad: Pair = Field((0.0, 0.5), description="lower joint limit per coordinate, rad (daemon default)")
    q_max_rad: Pair = Field(
        (math.pi, 1.5 * math.pi), description="upper joint limit per coordinate, rad (daemon default)"
    )
    qd_max_rad_s: Pair = Field((6.0, 6.0), description="reference speed limit per coordinate, rad/s (daemon default)")
    qdd_max_rad_s2: Pair = Field(
        (40.0, 40.0), description="reference acceleration limit per coordinate, rad/s² (daemon default)"
    )
    singularity_margin: float = Field(
        0.1, gt=0, lt=1, description="minimum |sin(q2 − q1)| allowed along a reference, 1 (daemon default)"
    )
    torque_limit_nm: float | list[float] = Field(
        1.29,
        description="peak torque per motor (one value for all, or one per motor A, B[, C]), N·m; "
        "default: the rig amplifiers' 5.6 A peak × 0.23 N·m/A",
    )

    @model_validator(mode="after")
    def _consistent(self) -> "TrajectoryLimits":
        for j in range(2):
            if not self.q_min_rad[j] < self.q_max_rad[j]:
                raise ValueError(
                    f"q_min_rad[{j}] ({self.q_min_rad[j]}) must be below q_max_rad[{j}] ({self.q_max_rad[j]})"
                )
            if not self.qd_max_rad_s[j] > 0:
                raise ValueError(f"qd_max_rad_s[{j}] must be > 0, got {self.qd_max_rad_s[j]}")
            if not self.qdd_max_rad_s2[j] > 0:
                raise ValueError(f"qdd_max_rad_s2[{j}] must be > 0, got {self.qdd_max_rad_s2[j]}")
        vals = [self.torque_limit_nm] if isinstance(self.torque_limit_nm, (int, float)) else self.torque_limit_nm
        if not vals or any(not (v > 0 and math.isfinite(v)) for v in vals):
            raise ValueError(f"torque_limit_nm must be positive, got {self.torque_limit_nm}")
        return self

    def torque_limits_for(self, model) -> tuple[float, ...]:
        """Per-motor torque limits for ``model``'s motors, N·m (refuses a wrong count)."""
        if isinstance(self.torque_limit_nm, (int, float)):
            return (float(self.torque_limit_nm),) * model.n_motors
        if len(self.torque_limit_nm) != model.n_motors:
            raise UsageError(
                f"torque_limit_nm has {len(self.torque_limit_nm)} values but {model.kind} has {model.n_motors} motors "
                f"{'/'.join(model.motors)}: give one value, or one per motor"
            )
        return tuple(float(v) for v in self.torque_limit_nm)


_COORD_LABEL = {"theta1": "θ1", "theta2": "θ2", "theta3": "θ3"}


def _labels(model) -> tuple[str, str]:
    c = getattr(model, "coordinates", ("theta1", "theta2"))
    return _COORD_LABEL.get(c[0], c[0]), _COORD_LABEL.get(c[1], c[1])


def validation_horizon_s(traj: Trajectory, run_duration_s: float = 0.0) -> float:
    """The reference time span :func:`validate_trajectory` checks, s.

    The trajectory up to its end, or up to the run's end when that comes first
    (``run_duration_s`` > 0; 0 = the run lasts as long as the reference); a periodic reference no
    further than one period after it starts repeating. An unbounded non-periodic reference needs a
    run duration.
    """
    end = traj.duration_s
    if run_duration_s and run_duration_s > 0:
        end = min(end, float(run_duration_s))
    if traj.period_s:
        end = min(end, traj.periodic_from_s + traj.period_s)
    if not math.isfinite(end):
        raise TrajectoryRefused(
            0.0, f"{traj.describe()} is unbounded and not periodic: give the run a duration", "unbounded"
        )
    return max(end, 0.0)


def _singularity_reason(model, q, margin: float, labels) -> str | None:
    m = model.singularity_measure(q)
    if m < margin:
        d = float(q[1] - q[0])
        return (
            f"{labels[1]} − {labels[0]} = {d:.4f} rad is inside the singularity margin {margin:g} "
            f"(|sin| {m:.4f} < {margin:g})"
        )
    return None


#: How close (relative and absolute, in the check's own unit) a point's screened value may come to a
#: limit and still be skipped: far above the last-bits difference of numpy's and math's cos/sin.
_SCREEN_TOLERANCE = 1e-9


def _model_check_candidates(model, Q, QD, QDD, n: int, margin: float, tlim) -> Sequence[int]:
    """The indices below ``n``, in order, at which the per-point singularity and torque checks of
    :func:`validate_trajectory` can fail: every point whose screened value (the model's ``*_many``
    forms on the whole array) comes within :data:`_SCREEN_TOLERANCE` of the margin or a torque limit,
    or is not a number. The others pass those checks for certain, so the per-point loop over these
    alone decides exactly what the loop over all would, at a fraction of the model calls. A model
    without the ``*_many`` forms: every index."""
    sing_many = getattr(model, "singularity_measure_many", None)
    torque_many = getattr(model, "motor_torques_many", None)
    if n <= 0 or sing_many is None or torque_many is None:
        return range(max(n, 0))
    tol = _SCREEN_TOLERANCE
    with np.errstate(all="ignore"):
        near_singular = ~(sing_many(Q[:n]) >= margin + tol * (1.0 + abs(margin)))
        tau = np.abs(torque_many(Q[:n], QD[:n], QDD[:n]))
        lim = np.asarray(tlim, float)
        near_limit = ~(tau <= lim - tol * (1.0 + np.abs(lim) + tau)).all(axis=1)
    return np.flatnonzero(near_singular | near_limit).tolist()


def validate_trajectory(
    traj: Trajectory, model, limits: TrajectoryLimits, run_duration_s: float = 0.0, dt_s: float = 0.001
) -> None:
    """Refuse a reference before any motion: raises :class:`TrajectoryRefused` naming the time
    of the earliest violation and what it violates; returns None when the reference is safe.

    Checked over :func:`validation_horizon_s` at every loop period ``dt_s`` (and at the end):

    - finite values; joint limits ``q_min_rad ≤ θd ≤ q_max_rad`` per coordinate;
    - the singularity margin, ``model.singularity_measure(θd) ≥ singularity_margin`` (the model's
      own coordinates: θ2 − θ1 in the parallel modes, θ3 − θ1 in the SEPA serial mode);
    - ``|θ̇d| ≤ qd_max_rad_s``, ``|θ̈d| ≤ qdd_max_rad_s2`` per coordinate;
    - peak motor torque of the *estimate* ``model``: ``model.motor_torques(inverse_dynamics(θd,
      θ̇d, θ̈d))`` within ``torque_limit_nm`` per motor.

    Set-point (steps) references: the start and every set point reached within the horizon are
    checked against the joint limits, the singularity margin and the holding torque
    (inverse dynamics at rest: gravity only); the straight joint-space segment between
    consecutive set points is checked against the singularity margin (the joint box is convex, so
    its end points suffice for the joint limits), the violation reported at the time of that step.
    The transient torque of a step depends on the controller and is bounded by the output stage's
    clamp, not here; speed and acceleration references are zero.
    """
    if not (dt_s > 0 and math.isfinite(dt_s)):
        raise UsageError(f"validation period dt_s must be a positive number of s, got {dt_s}")
    tlim = limits.torque_limits_for(model)
    horizon = validation_horizon_s(traj, run_duration_s)
    labels = _labels(model)
    qmin, qmax = np.asarray(limits.q_min_rad), np.asarray(limits.q_max_rad)
    vmax, amax = np.asarray(limits.qd_max_rad_s), np.asarray(limits.qdd_max_rad_s2)
    margin = float(limits.singularity_margin)

    def joint_reason(q) -> str | None:
        for j in range(2):
            if not math.isfinite(q[j]):
                return f"{labels[j]} reference is not a finite number ({q[j]})"
            if q[j] < qmin[j]:
                return f"{labels[j]} = {q[j]:.3f} rad is below its lower limit q_min_rad[{j}] = {qmin[j]:.3f} rad"
            if q[j] > qmax[j]:
                return f"{labels[j]} = {q[j]:.3f} rad is above its upper limit q_max_rad[{j}] = {qmax[j]:.3f} rad"
        return None

    def torque_reason(q, qd, qdd) -> str | None:
        tau = model.motor_torques(model.inverse_dynamics(q, qd, qdd))
        for k, name in enumerate(model.motors):
            if not abs(tau[k]) <= tlim[k]:
                return (
                    f"motor {name} needs {abs(tau[k]):.3f} N·m (estimate model), beyond its torque limit "
                    f"{tlim[k]:.3f} N·m"
                )
        return None

    if traj.piecewise_constant:
        _validate_set_points(traj, model, horizon, labels, margin, joint_reason, torque_reason)
        return
    if math.isfinite(traj.duration_s) and traj.duration_s < MIN_MOTION_PERIODS * dt_s:
        raise TrajectoryRefused(
            0.0,
            f"{traj.describe()} lasts {traj.duration_s:g} s, shorter than {MIN_MOTION_PERIODS} loop periods "
            f"({MIN_MOTION_PERIODS * dt_s:g} s): the loop cannot follow it",
            "duration",
        )
    _check_exact_peaks(traj, vmax, amax, labels)

    # at the loop's own period, and at least MIN_VALIDATION_POINTS points along a short finite motion
    step = dt_s
    if math.isfinite(traj.duration_s) and traj.duration_s > 0:
        step = min(dt_s, traj.duration_s / MIN_VALIDATION_POINTS)
    n = int(math.floor(horizon / step + 1e-9)) + 1
    times = np.arange(n) * step
    if times[-1] < horizon:
        times = np.append(times, horizon)
    Q, QD, QDD = traj.sample_many(times)

    # vectorised first-violation indices of the cheap checks
    def first(mask: np.ndarray) -> int:
        idx = np.flatnonzero(mask)
        return int(idx[0]) if idx.size else len(times)

    finite = np.isfinite(Q).all(1) & np.isfinite(QD).all(1) & np.isfinite(QDD).all(1)
    i_bad = first(~finite)
    i_joint = first(((Q < qmin) | (Q > qmax)).any(1) & finite)
    i_speed = first((np.abs(QD) > vmax).any(1))
    i_acc = first((np.abs(QDD) > amax).any(1))
    best = min(i_bad, i_joint, i_speed, i_acc)
    # the model calls, up to the earliest violation found so far
    i_sing = len(times)
    i_torque = len(times)
    for i in _model_check_candidates(model, Q, QD, QDD, best, margin, tlim):
        q = Q[i]
        if model.singularity_measure(q) < margin:
            i_sing = i
            break
        if torque_reason(q, QD[i], QDD[i]) is not None:
            i_torque = i
            break
    i = min(best, i_sing, i_torque)
    if i >= len(times):
        return
    t = float(times[i])
    q, qd, qdd = Q[i], QD[i], QDD[i]
    if i == i_bad:
        raise TrajectoryRefused(
            t, f"the reference is not finite: θd {_fmt(q)}, θ̇d {_fmt(qd)}, θ̈d {_fmt(qdd)}", "nonfinite"
        )
    if i == i_joint:
        raise TrajectoryRefused(t, joint_reason(q), "joint_limit")
    if i == i_sing:
        raise TrajectoryRefused(t, _singularity_reason(model, q, margin, labels), "singularity")
    if i == i_speed:
        j = int(np.argmax(np.abs(qd) / vmax))
        raise TrajectoryRefused(
            t, f"{labels[j]} speed {abs(qd[j]):.3f} rad/s exceeds qd_max_rad_s[{j}] = {vmax[j]:.3f} rad/s", "speed"
        )
    if i == i_acc:
        j = int(np.argmax(np.abs(qdd) / amax))
        raise TrajectoryRefused(
            t,
            f"{labels[j]} acceleration {abs(qdd[j]):.3f} rad/s² exceeds qdd_max_rad_s2[{j}] = {amax[j]:.3f} rad/s²",
            "acceleration",
        )
    raise TrajectoryRefused(t, torque_reason(q, qd, qdd), "torque")


def _check_exact_peaks(traj, vmax, amax, labels) -> None:
    """The exact peak speed and acceleration of a rest-to-rest polynomial (known in closed form), so
    no sampling can step over them."""
    if not isinstance(traj, PointToPointTrajectory):
        return
    d = np.abs(traj.qf_rad - traj.q0_rad)
    tf = traj.duration_s
    kv, ka = (1.875, 10.0 / math.sqrt(3.0)) if traj.profile == "quintic" else (1.5, 6.0)
    peak_v, peak_a = kv * d / tf, ka * d / (tf * tf)
    for j in range(2):
        if peak_v[j] > vmax[j]:
            raise TrajectoryRefused(
                tf / 2.0,
                f"{labels[j]} peak speed {peak_v[j]:.3f} rad/s exceeds qd_max_rad_s[{j}] = {vmax[j]:.3f} rad/s "
                f"(a {traj.profile} over {d[j]:.3f} rad needs at least {kv * d[j] / vmax[j]:.3g} s)",
                "speed",
            )
        if peak_a[j] > amax[j]:
            # the quintic's acceleration peaks at τ = 1/2 − √3/6, the cubic's at the ends
            t_peak = (0.5 - math.sqrt(3.0) / 6.0) * tf if traj.profile == "quintic" else 0.0
            raise TrajectoryRefused(
                t_peak,
                f"{labels[j]} peak acceleration {peak_a[j]:.3f} rad/s² exceeds qdd_max_rad_s2[{j}] = {amax[j]:.3f} "
                f"rad/s² (a {traj.profile} over {d[j]:.3f} rad needs at least {math.sqrt(ka * d[j] / amax[j]):.3g} s)",
                "acceleration",
            )


def _validate_set_points(traj, model, horizon, labels, margin, joint_reason, torque_reason) -> None:
    zero = np.zeros(2)
    points = [(0.0, traj.start())] + [(t, q) for t, q in traj.steps() if t <= horizon]
    prev = None
    for t, q in points:
        reason = joint_reason(q) or _singularity_reason(model, q, margin, labels)
        if reason is None and prev is not None:
            span = float(np.max(np.abs(q - prev)))
            n = max(2, int(math.ceil(span / 0.002)) + 1)
            for s in np.linspace(0.0, 1.0, n):
                r = _singularity_reason(model, prev + s * (q - prev), margin, labels)
                if r is not None:
                    reason = f"the straight joint-space path {_fmt(prev)} → {_fmt(q)} rad to this set point passes the singularity: {r}"
                    break
        kind = "joint_limit" if joint_reason(q) else "singularity"
        if reason is None:
            reason = torque_reason(q, zero, zero)
            kind = "torque"
            if reason is not None:
                reason = "holding the set point: " + reason
        if reason is not None:
            raise TrajectoryRefused(t, reason, kind)
        prev = q
