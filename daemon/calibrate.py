"""`sepa calibrate`: potentiometer and tachometer calibration through the DaqDriver interface.

Works with every backend (``daq.backend`` sim, ad512, canbridge): the command only reads the
inputs and writes outputs through ``sepa.drivers.registry.create_driver``'s driver, and drives the
arm (tachometer ``drive`` mode) through the daemon's own loop (``sepa.run.Runtime``).

Potentiometers (two known positions per joint). The user places the arm at pose 1 (joint 1 at
``a1``, joint 2 at ``a2``) and at pose 2 (``b1``, ``b2``); at each, the potentiometer volts are
averaged over ``average_s`` once the arm is still. Per joint::

    pot_rad_per_v  = (b − a) / (V_b − V_a)          rad/V   (sign = direction)
    pot_center_rad = a − pot_rad_per_v · V_a          rad     (the angle read as 0 V)

Tachometers (a constant-speed move per joint): the joint moves at a steady speed — moved by the
user (``manual``), or by the daemon's controller on a trapezoidal-speed reference once the user
confirms (``drive``) — while the inputs are recorded. The potentiometer angle (with the new
calibration) is differentiated; the *steady part* is the longest stretch whose speed stays within
``tach_tolerance`` of the move's median speed. Over it the tachometer scale is the ratio of the
potentiometer speed to the tachometer volts, computed as the least-squares slope of the angle
against the time integral of the tachometer volts (the same ratio, without differentiating the
noisy angle)::

    k = Δq / ∫V_tach dt   (rad/s per V);   tach_rad_s_per_v = |k|,  tach_sign = sign(k)

The result is written into the configuration file's ``[signals]`` table (``pot_rad_per_v``,
``pot_center_rad``, ``tach_rad_s_per_v`` and, when it changes, ``tach_sign``) by a minimal text
edit that keeps every other line and comment, after a backup of the original; the edited file is
re-parsed and must differ from the original in those keys only.

While the command waits (for Enter, for the arm to be still) it keeps cycling the driver with
every output at 0 V and drive enable low, so a card watchdog or a CAN heartbeat consumer never
sees a silent host. Units: rad, rad/s, V, s.
"""

from __future__ import annotations

import copy
import math
import os
import re
import shutil
import time
import tomllib
from collections import deque
from dataclasses import dataclass, field
from datetime import datetime
from pathlib import Path
from typing import Any, Callable, Literal, Sequence

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, model_validator

from sepa.config import LoadedConfig, load_config
from sepa.drivers.base import DaqDriver, DriverError, InputSample
from sepa.errors import SepaError, UsageError
from sepa.trajectories import Trajectory

#: The [signals] keys `sepa calibrate` writes.
CALIBRATION_KEYS = ("pot_rad_per_v", "pot_center_rad", "tach_rad_s_per_v", "tach_sign")
#: Significant digits written to the file (far below the measurement's own resolution).
WRITTEN_DIGITS = 6
#: Comment line put above the calibrated keys (replaced on the next calibration).
NOTE_PREFIX = "# sepa calibrate "


class CalibrationError(SepaError):
    """The calibration could not be done or written (exit status 1); the message says why."""


# ================================================================================================
# Parameters
# ================================================================================================
class CalibrationParams(BaseModel):
    """How `sepa calibrate` measures (its command-line options). Units in the names."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    positions_rad: tuple[tuple[float, float], tuple[float, float]] | None = Field(
        None,
        description="known angles per joint ((joint 1 at pose 1, at pose 2), (joint 2 at pose 1, at pose 2)), rad; "
        "None: keep the configured potentiometer calibration",
    )
    tach: Literal["manual", "drive", "skip"] = Field("manual", description="tachometer calibration mode")
    prompt: bool = Field(True, description="wait for Enter before each measurement (False: wait for the arm instead)")
    confirm_motion: bool = Field(False, description="drive mode: the motion is confirmed in advance (--yes)")
    average_s: float = Field(0.5, gt=0.0, le=10.0, description="potentiometer averaging window, s")
    still_v: float = Field(0.005, gt=0.0, description="largest pot drift (|slope| × window) that counts as still, V")
    min_delta_v: float = Field(0.1, gt=0.0, description="smallest pot voltage change between the two poses, V")
    min_delta_rad: float = Field(0.05, gt=0.0, description="smallest angle change between the two known angles, rad")
    wait_s: float = Field(120.0, gt=0.0, description="longest wait for the arm (still, moved, a key press), s")
    tach_speed_rad_s: float = Field(1.0, gt=0.0, le=5.0, description="speed of the constant-speed move, rad/s")
    tach_distance_rad: float = Field(1.0, gt=0.0, le=3.0, description="drive mode: distance each joint moves, rad")
    tach_accel_rad_s2: float = Field(5.0, gt=0.0, le=100.0, description="drive mode: acceleration to the speed, rad/s²")
    tach_record_s: float = Field(3.0, gt=0.0, le=60.0, description="manual mode: recording time per joint, s")
    tach_tolerance: float = Field(
        0.15, gt=0.0, lt=1.0, description="steady part: speed within ± this fraction of the median, 1"
    )
    min_steady_s: float = Field(0.3, gt=0.0, description="shortest steady part accepted, s")
    speed_window_s: float = Field(
        0.1, gt=0.0, le=1.0, description="window of the pot differentiation (steady detection), s"
    )
    min_speed_rad_s: float = Field(0.2, gt=0.0, description="slowest speed that counts as moving, rad/s")

    @model_validator(mode="after")
    def _consistent(self) -> "CalibrationParams":
        if self.positions_rad is not None:
            for j, pair in enumerate(self.positions_rad):
                if not all(math.isfinite(a) for a in pair):
                    raise ValueError(f"positions of joint {j + 1} must be finite, got {list(pair)}")
                if abs(pair[1] - pair[0]) < self.min_delta_rad:
                    raise ValueError(
                        f"joint {j + 1}: the two known angles {pair[0]:g} and {pair[1]:g} rad must differ by at "
                        f"least {self.min_delta_rad:g} rad"
                    )
        if self.positions_rad is None and self.tach == "skip":
            raise ValueError(
                "nothing to calibrate: give known positions (--positions) and/or a tachometer mode (--tach)"
            )
        if self.min_steady_s >= self.tach_record_s:
            raise ValueError(
                f"min_steady_s {self.min_steady_s:g} s must be shorter than tach_record_s {self.tach_record_s:g} s"
            )
        return self


def parse_positions(text: str) -> tuple[tuple[float, float], tuple[float, float]]:
    """``"a1,b1;a2,b2"`` (rad: joint 1 at pose 1 and 2; joint 2 at pose 1 and 2) → ((a1, b1), (a2, b2)).

    Raises UsageError naming what is wrong."""
    joints = [p for p in text.split(";")]
    if len(joints) != 2:
        raise UsageError(f"--positions {text!r}: expected two joints separated by ';' (\"a1,b1;a2,b2\" in rad)")
    out = []
    for j, part in enumerate(joints):
        items = [x.strip() for x in part.split(",")]
        if len(items) != 2:
            raise UsageError(f"--positions {text!r}: joint {j + 1} needs two angles 'a,b' (rad), got {part.strip()!r}")
        try:
            a, b = float(items[0]), float(items[1])
        except ValueError:
            raise UsageError(f"--positions {text!r}: joint {j + 1}: {part.strip()!r} are not numbers (rad)") from None
        if not (math.isfinite(a) and math.isfinite(b)):
            raise UsageError(f"--positions {text!r}: joint {j + 1}: angles must be finite")
        out.append((a, b))
    return out[0], out[1]


# ================================================================================================
# The arithmetic
# ================================================================================================
@dataclass(frozen=True)
class PoseReading:
    """The potentiometers at one known pose: means over a still window."""

    angles_rad: tuple[float, float]  #: the known angles the arm was placed at, rad
    pot_v: tuple[float, float]  #: mean potentiometer volts per joint, V
    pot_std_v: tuple[float, float]  #: standard deviation of the samples, V
    drift_v: tuple[float, float]  #: |least-squares slope| × window: how much the pot moved, V
    n_samples: int
    window_s: float


@dataclass(frozen=True)
class PotCalibration:
    pot_rad_per_v: tuple[float, float]  #: rad/V
    pot_center_rad: tuple[float, float]  #: rad

    def angle(self, j: int, volts):
        """Joint j's angle from pot volts, rad."""
        return self.pot_center_rad[j] + self.pot_rad_per_v[j] * np.asarray(volts, dtype=float)


def pot_calibration(first: PoseReading, second: PoseReading, min_delta_v: float = 0.1) -> PotCalibration:
    """Gain and centre per joint from two poses. Raises CalibrationError naming the joint when
    the two readings are too close (the joint did not move, or the pot is not wired)."""
    gains, centres = [], []
    for j in range(2):
        dq = second.angles_rad[j] - first.angles_rad[j]
        dv = second.pot_v[j] - first.pot_v[j]
        if dq == 0.0:
            raise CalibrationError(
                f"joint {j + 1}: both known angles are {first.angles_rad[j]:g} rad: give two different angles"
            )
        if not abs(dv) >= min_delta_v:
            raise CalibrationError(
                f"joint {j + 1}: its potentiometer read {first.pot_v[j]:.4f} V and {second.pot_v[j]:.4f} V at the two poses "
                f"(Δ {dv * 1e3:.1f} mV, less than {min_delta_v * 1e3:g} mV for Δ {dq:g} rad): did the joint move between the "
                f"poses, and is its potentiometer on the configured input?"
            )
        g = dq / dv
        gains.append(g)
        centres.append(first.angles_rad[j] - g * first.pot_v[j])
    return PotCalibration((gains[0], gains[1]), (centres[0], centres[1]))


@dataclass(frozen=True)
class TachFit:
    """A tachometer scale from one constant-speed move."""

    joint: int  #: 0-based
    ratio_rad_s_per_v: float  #: signed pot speed / tach volts over the steady part, rad/s per V
    speed_rad_s: float  #: mean potentiometer speed over the steady part, rad/s
    tach_v: float  #: mean tachometer volts over the steady part, V
    t_start_s: float  #: steady part, in the samples' time base, s
    t_end_s: float
    n_samples: int
    residual_rad_s: float  #: RMS of pot speed − ratio × tach volts (both over speed_window_s), rad/s

    @property
    def steady_s(self) -> float:
        return self.t_end_s - self.t_start_s

    @property
    def tach_rad_s_per_v(self) -> float:
        return abs(self.ratio_rad_s_per_v)

    @property
    def tach_sign(self) -> int:
        return 1 if self.ratio_rad_s_per_v > 0 else -1


def central_speed(t_s: np.ndarray, x: np.ndarray, window_s: float) -> np.ndarray:
    """dx/dt by the central difference over ±window_s/2 (interpolated), NaN where the window
    leaves the data. Units of x per s."""
    t = np.asarray(t_s, dtype=float)
    x = np.asarray(x, dtype=float)
    h = 0.5 * window_s
    out = np.full(t.shape, np.nan)
    ok = (t - h >= t[0]) & (t + h <= t[-1])
    if ok.any():
        out[ok] = (np.interp(t[ok] + h, t, x) - np.interp(t[ok] - h, t, x)) / window_s
    return out


def steady_segment(
    t_s: np.ndarray, speed: np.ndarray, min_speed: float, tolerance: float, min_duration_s: float, what: str
) -> tuple[int, int]:
    """The longest run of samples whose speed stays within ±tolerance of the median moving speed
    (moving: |speed| ≥ min_speed, in the dominant direction). → (first, last + 1) indices.

    Raises CalibrationError (prefixed by ``what``) when there is no motion or no steady part
    lasting ``min_duration_s``."""
    speed = np.asarray(speed, dtype=float)
    moving = np.isfinite(speed) & (np.abs(speed) >= min_speed)
    if not moving.any():
        peak = float(np.nanmax(np.abs(speed))) if np.isfinite(speed).any() else 0.0
        raise CalibrationError(
            f"{what}: no motion recorded (fastest {peak:.3f} rad/s, moving means ≥ {min_speed:g} rad/s)"
        )
    pos, neg = moving & (speed > 0), moving & (speed < 0)
    sel = pos if pos.sum() >= neg.sum() else neg
    ref = float(np.median(speed[sel]))
    steady = sel & (np.abs(speed - ref) <= tolerance * abs(ref))
    best, best_len, start = (0, 0), 0, None
    for i, s in enumerate(np.append(steady, False)):
        if s and start is None:
            start = i
        elif not s and start is not None:
            if i - start > best_len:
                best, best_len = (start, i), i - start
            start = None
    i0, i1 = best
    duration = float(t_s[i1 - 1] - t_s[i0]) if best_len > 1 else 0.0
    if duration < min_duration_s:
        raise CalibrationError(
            f"{what}: the speed held steady (±{tolerance:.0%} of {ref:.3f} rad/s) for only {duration:.2f} s, "
            f"{min_duration_s:g} s needed: move it more evenly, or over a longer distance"
        )
    return i0, i1


def tach_fit(
    joint: int,
    t_s: Sequence[float],
    q_rad: Sequence[float],
    tach_v: Sequence[float],
    *,
    speed_window_s: float = 0.1,
    min_speed_rad_s: float = 0.2,
    tolerance: float = 0.15,
    min_steady_s: float = 0.3,
) -> TachFit:
    """Tachometer scale of joint ``joint`` (0-based) from a recorded move: sample times (s),
    calibrated potentiometer angles (rad) and raw tachometer volts (V). See the module doc."""
    t = np.asarray(t_s, dtype=float)
    q = np.asarray(q_rad, dtype=float)
    v = np.asarray(tach_v, dtype=float)
    what = f"tachometer {joint + 1}"
    if not (t.shape == q.shape == v.shape) or t.size < 10:
        raise CalibrationError(f"{what}: too few samples recorded ({t.size})")
    if not (np.all(np.isfinite(t)) and np.all(np.isfinite(q)) and np.all(np.isfinite(v))):
        raise CalibrationError(f"{what}: the recording holds non-finite samples (a sensor or driver fault)")
    if np.any(np.diff(t) <= 0):
        raise CalibrationError(f"{what}: sample times do not increase")
    speed = central_speed(t, q, speed_window_s)
    i0, i1 = steady_segment(t, speed, min_speed_rad_s, tolerance, min_steady_s, what)
    ts, qs, vs = t[i0:i1], q[i0:i1], v[i0:i1]
    phi = np.concatenate(([0.0], np.cumsum(0.5 * (vs[1:] + vs[:-1]) * np.diff(ts))))  # ∫V dt, V·s
    dphi = phi - phi.mean()
    den = float(np.dot(dphi, dphi))
    if not den > 0.0:
        raise CalibrationError(
            f"{what}: its tachometer read a constant {vs[0]:.4f} V while the joint moved "
            f"(open tachometer, or the wrong input?)"
        )
    k = float(np.dot(dphi, qs - qs.mean()) / den)
    duration = float(ts[-1] - ts[0])
    mean_v = float(phi[-1] / duration)
    if not (math.isfinite(k) and k != 0.0) or abs(mean_v) < 1e-4:
        raise CalibrationError(
            f"{what}: its tachometer averaged {mean_v * 1e3:.2f} mV while the joint moved at "
            f"{float(np.median(speed[i0:i1])):.3f} rad/s: open tachometer, or the wrong input?"
        )
    tq = np.polyfit(ts - ts[0], qs, 1)[0]
    tach_speed = central_speed(ts, k * phi, speed_window_s)
    diff = speed[i0:i1] - tach_speed
    diff = diff[np.isfinite(diff)]
    resid = float(np.sqrt(np.mean(diff * diff))) if diff.size else math.nan
    return TachFit(joint, k, float(tq), mean_v, float(ts[0]), float(ts[-1]), int(i1 - i0), resid)


# ================================================================================================
# Cycling the driver with the arm unpowered
# ================================================================================================
class SafeSampler:
    """Cycles a DaqDriver at ``rate_hz`` with every output at 0 and drive enable low.

    ``paced``: sleep to each cycle's deadline (real hardware, realtime sim); False for the
    lockstep simulator, whose time advances one period per write. A late cycle skips the
    deadlines it missed. Driver failures become CalibrationError.
    """

    def __init__(
        self, driver: DaqDriver, rate_hz: float, read_timeout_s: float, write_timeout_s: float, paced: bool = True
    ):
        self.driver = driver
        self.period_s = 1.0 / rate_hz
        self.read_timeout_s = read_timeout_s
        self.write_timeout_s = write_timeout_s
        self.paced = paced
        self._zeros = np.zeros(driver.n_analog_outputs)
        self._next = None
        self.cycles = 0
        self.last: InputSample | None = None

    def cycle(self) -> InputSample:
        if self.paced:
            now = time.monotonic()
            if self._next is None or now - self._next > self.period_s:
                self._next = now
            elif self._next > now:
                time.sleep(self._next - now)
            self._next += self.period_s
        try:
            sample = self.driver.read(self.read_timeout_s)
            self.driver.write(self._zeros, False, self.write_timeout_s)
        except DriverError as exc:
            raise CalibrationError(f"daq ({self.driver.name}): {exc}") from None
        self.cycles += 1
        self.last = sample
        return sample

    def collect(self, duration_s: float) -> list[InputSample]:
        """Samples over ``duration_s`` of the samples' own time base."""
        out = [self.cycle()]
        t0 = out[0].t_s
        while out[-1].t_s - t0 < duration_s:
            out.append(self.cycle())
        return out


class StillWindow:
    """The last ``window_s`` of potentiometer volts; still when neither pot drifted more than
    ``still_v`` over the window (least-squares slope × window)."""

    def __init__(self, pot_channels: Sequence[int], window_s: float, still_v: float):
        self.ch = tuple(pot_channels)
        self.window_s = window_s
        self.still_v = still_v
        self.samples: deque = deque()

    def clear(self) -> None:
        self.samples.clear()

    def add(self, s: InputSample) -> None:
        self.samples.append((s.t_s, float(s.volts[self.ch[0]]), float(s.volts[self.ch[1]])))
        while self.samples and s.t_s - self.samples[0][0] > self.window_s:
            self.samples.popleft()

    @property
    def full(self) -> bool:
        return len(self.samples) >= 5 and self.samples[-1][0] - self.samples[0][0] >= 0.95 * self.window_s

    def reading(self, angles_rad: tuple[float, float]) -> PoseReading:
        a = np.array(self.samples)
        t = a[:, 0] - a[0, 0]
        span = float(t[-1]) if len(t) > 1 else 0.0
        means, stds, drifts = [], [], []
        for k in (1, 2):
            v = a[:, k]
            means.append(float(v.mean()))
            stds.append(float(v.std()))
            slope = float(np.polyfit(t, v, 1)[0]) if span > 0 else 0.0
            drifts.append(abs(slope) * span)
        return PoseReading(tuple(angles_rad), tuple(means), tuple(stds), tuple(drifts), len(a), span)

    def still(self) -> bool:
        if not self.full:
            return False
        r = self.reading((0.0, 0.0))
        return max(r.drift_v) <= self.still_v


# ================================================================================================
# A constant-speed reference for the drive mode
# ================================================================================================
class ConstantSpeedMoves(Trajectory):
    """One joint after the other moves by its distance at a constant speed (trapezoidal speed:
    ``accel_rad_s2`` up to ``speed_rad_s``, cruise, ``accel_rad_s2`` down), the other joint held;
    ``hold_s`` at rest before, between and after the moves. ``cruise`` lists (joint, start s,
    end s) of the constant-speed parts in reference time."""

    kind = "calibration"

    def __init__(
        self,
        q0_rad: Sequence[float],
        moves: Sequence[tuple[int, float]],
        speed_rad_s: float,
        accel_rad_s2: float,
        hold_s: float = 0.5,
    ):
        self.q0 = np.array(q0_rad, dtype=float)
        self.v = float(speed_rad_s)
        self.a = float(accel_rad_s2)
        self.t_acc = self.v / self.a
        self.moves = []  # (joint, signed distance, t_start, t_end)
        self.cruise = []  # (joint, t_cruise_start, t_cruise_end)
        t = hold_s
        for joint, dist in moves:
            d = abs(float(dist))
            if d < self.v * self.t_acc:
                raise CalibrationError(
                    f"joint {joint + 1}: a {d:g} rad move cannot reach {self.v:g} rad/s at "
                    f"{self.a:g} rad/s² (needs ≥ {self.v * self.t_acc:.3f} rad)"
                )
            t_cruise = (d - self.v * self.t_acc) / self.v
            self.moves.append((int(joint), float(dist), t, t + 2 * self.t_acc + t_cruise))
            self.cruise.append((int(joint), t + self.t_acc, t + self.t_acc + t_cruise))
            t += 2 * self.t_acc + t_cruise + hold_s
        self.duration_s = t

    def _profile(self, tau: float, dist: float) -> tuple[float, float, float]:
        """(displacement, speed, acceleration) of one move at time tau since its start."""
        sgn = 1.0 if dist > 0 else -1.0
        d, v, a, ta = abs(dist), self.v, self.a, self.t_acc
        t_end = 2 * ta + (d - v * ta) / v
        if tau <= 0.0:
            return 0.0, 0.0, 0.0
        if tau >= t_end:
            return sgn * d, 0.0, 0.0
        if tau < ta:
            return sgn * 0.5 * a * tau * tau, sgn * a * tau, sgn * a
        if tau <= t_end - ta:
            return sgn * (0.5 * a * ta * ta + v * (tau - ta)), sgn * v, 0.0
        r = t_end - tau
        return sgn * (d - 0.5 * a * r * r), sgn * a * r, -sgn * a

    def sample(self, t_s: float):
        q = self.q0.copy()
        qd = np.zeros(2)
        qdd = np.zeros(2)
        for joint, dist, t0, _ in self.moves:
            x, xd, xdd = self._profile(t_s - t0, dist)
            q[joint] += x
            qd[joint] += xd
            qdd[joint] += xdd
        return q, qd, qdd

    def describe(self) -> str:
        parts = [f"joint {j + 1} {d:+.3f} rad" for j, d, _, _ in self.moves]
        return (
            f"calibration moves from ({self.q0[0]:.4f}, {self.q0[1]:.4f}) rad: {', then '.join(parts)} "
            f"at {self.v:g} rad/s ({self.a:g} rad/s²)"
        )


# ================================================================================================
# Writing the calibration into the TOML text
# ================================================================================================
def round_sig(x: float, digits: int = WRITTEN_DIGITS) -> float:
    return float(f"{x:.{digits}g}")


def format_toml_value(value: Any) -> str:
    """A TOML literal for a float, int, bool or a (nested) list of them."""
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, int):
        return str(value)
    if isinstance(value, float):
        if not math.isfinite(value):
            raise ValueError(f"cannot write a non-finite number ({value}) to the configuration")
        return repr(value)
    if isinstance(value, (list, tuple)):
        return "[" + ", ".join(format_toml_value(v) for v in value) + "]"
    raise TypeError(f"cannot write {value!r} as TOML")


def _trailing_comment(line: str) -> str:
    """The '# …' comment at the end of a line (with the spaces before it), or ''."""
    quote = None
    body = line.rstrip("\r\n")
    for i, ch in enumerate(body):
        if quote:
            if ch == quote:
                quote = None
        elif ch in "\"'":
            quote = ch
        elif ch == "#":
            j = i
            while j > 0 and body[j - 1] in " \t":
                j -= 1
            return body[j:]
    return ""


def _path_of(parsed: dict) -> tuple[str, ...]:
    path = []
    node: Any = parsed
    while isinstance(node, dict) and len(node) == 1:
        key = next(iter(node))
        path.append(key)
        node = node[key]
    return tuple(path)


@dataclass
class _Item:
    kind: str  # "header" | "kv"
    start: int  # first line index
    n: int  # lines
    path: tuple  # header: table path; kv: key path


def _scan(lines: list[str], source: str) -> list[_Item]:
    """Headers and key/value blocks (a multi-line value spans several lines) of a TOML text."""
    items = []
    i = 0
    while i < len(lines):
        s = lines[i].strip()
        if not s or s.startswith("#"):
            i += 1
            continue
        if s.startswith("["):
            array = s.startswith("[[")
            try:
                parsed = tomllib.loads(lines[i])
            except tomllib.TOMLDecodeError:
                raise CalibrationError(f"{source}: line {i + 1}: cannot read the table header {s!r}") from None
            path = _path_of(parsed) if not array else ("[[array]]",) + _path_of(parsed)
            items.append(_Item("header", i, 1, path))
            i += 1
            continue
        for n in range(1, len(lines) - i + 1):
            try:
                parsed = tomllib.loads("".join(lines[i : i + n]))
            except tomllib.TOMLDecodeError:
                continue
            items.append(_Item("kv", i, n, _path_of(parsed)))
            i += n
            break
        else:
            raise CalibrationError(f"{source}: line {i + 1}: cannot read {s[:60]!r} as a TOML key/value")
    return items


def set_toml_keys(
    text: str, section: str, values: dict[str, Any], note: str | None = None, source: str = "<config>"
) -> str:
    """``text`` with ``[section]``'s keys set to ``values`` (replaced where they are, added after
    the section's last key otherwise; the section is appended when missing), every other line and
    comment kept, a key's own trailing comment kept. ``note`` becomes a comment line above the
    first edited key (or replaces the section's earlier ``# sepa calibrate`` line).

    Raises CalibrationError when the text cannot be edited this way or the result would differ
    from the original in anything but these keys."""
    try:
        original = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise CalibrationError(f"{source}: not valid TOML: {exc}") from None
    newline = "\r\n" if "\r\n" in text else "\n"
    lines = text.splitlines(keepends=True)
    if lines and not lines[-1].endswith(("\n", "\r")):
        lines[-1] += newline
    items = _scan(lines, source)
    target = (section,)
    sec_start = sec_end = None  # line index of the header, first line after the section
    for k, it in enumerate(items):
        if it.kind == "header" and it.path == target:
            sec_start = it.start
            nxt = next((x for x in items[k + 1 :] if x.kind == "header"), None)
            sec_end = nxt.start if nxt is not None else len(lines)
            break
    note_line = f"{NOTE_PREFIX}{note}{newline}" if note else None
    if sec_start is None:
        block = [newline if lines and lines[-1].strip() else "", f"[{section}]{newline}"]
        if note_line:
            block.append(note_line)
        block += [f"{k} = {format_toml_value(v)}{newline}" for k, v in values.items()]
        new_lines = lines + [b for b in block if b]
    else:
        kvs = [it for it in items if it.kind == "kv" and sec_start < it.start < sec_end]
        edits: list[tuple[int, int, list[str]]] = []  # (start, n lines replaced, new lines)
        missing = []
        for key, value in values.items():
            it = next((x for x in kvs if x.path == (key,)), None)
            if it is None:
                missing.append(f"{key} = {format_toml_value(value)}{newline}")
                continue
            comment = _trailing_comment(lines[it.start + it.n - 1])
            indent = re.match(r"[ \t]*", lines[it.start]).group(0)
            edits.append((it.start, it.n, [f"{indent}{key} = {format_toml_value(value)}{comment}{newline}"]))
        if missing:
            at = (kvs[-1].start + kvs[-1].n) if kvs else sec_start + 1
            edits.append((at, 0, missing))
        edits.sort(key=lambda e: e[0])
        first = edits[0][0]
        if note_line:
            old_note = next(
                (i for i in range(sec_start + 1, sec_end) if lines[i].lstrip().startswith(NOTE_PREFIX)), None
            )
            if old_note is not None:
                edits.append((old_note, 1, [note_line]))
            else:
                edits.append((first, 0, [note_line]))
        new_lines = list(lines)
        # from the end, so earlier indices stay valid; at one index a replacement goes before an insertion,
        # and insertions keep their order (the note is queued last: it ends up above the keys)
        for start, n, repl in sorted(edits, key=lambda e: (e[0], e[1]), reverse=True):
            new_lines[start : start + n] = repl
    new_text = "".join(new_lines)
    expected = copy.deepcopy(original)
    node = expected.setdefault(section, {})
    if not isinstance(node, dict):
        raise CalibrationError(f"{source}: {section} is not a table")
    node.update({k: (list(v) if isinstance(v, tuple) else v) for k, v in values.items()})
    try:
        edited = tomllib.loads(new_text)
    except tomllib.TOMLDecodeError as exc:
        raise CalibrationError(
            f"{source}: editing [{section}] would not leave valid TOML ({exc}); "
            f"the file was not changed — set the keys by hand"
        ) from None
    if _normalise(edited) != _normalise(expected):
        raise CalibrationError(
            f"{source}: editing [{section}] as text would change more than "
            f"{', '.join(values)} (is [{section}] given with dotted keys or inline?); "
            f"the file was not changed — set the keys by hand"
        )
    return new_text


def _normalise(x):
    if isinstance(x, dict):
        return {k: _normalise(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_normalise(v) for v in x]
    return x


def backup_path(path: Path) -> Path:
    """``name.bak``, or ``name.bak.N`` with the first N not yet used."""
    candidate = path.with_name(path.name + ".bak")
    n = 1
    while candidate.exists():
        candidate = path.with_name(f"{path.name}.bak.{n}")
        n += 1
    return candidate


def write_config_text(path: Path, text: str, backup: bool = True) -> Path | None:
    """Replace ``path`` by ``text`` atomically, after copying the original to a backup. → the backup's path."""
    saved = None
    if backup and path.exists():
        saved = backup_path(path)
        shutil.copy2(path, saved)
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    tmp.write_text(text)
    if path.exists():
        shutil.copymode(path, tmp)
    os.replace(tmp, path)
    return saved


# ================================================================================================
# The procedure
# ================================================================================================
class Console:
    """What the procedure needs from the user: messages, and waiting for a key press or an
    answer while the driver keeps cycling. This one only prints (no prompts); the CLI's
    ``sepa.cli.calibrate.TerminalConsole`` has the same two methods and reads stdin."""

    def say(self, text: str) -> None:
        print(text, flush=True)

    def wait_enter(self, prompt: str, idle: Callable[[], None], timeout_s: float) -> str:
        """Show ``prompt``; call ``idle()`` repeatedly until the user answers with a line. → the line."""
        raise CalibrationError("this console cannot prompt: use --no-prompt")


@dataclass
class CalibrationResult:
    """What was measured, the values to write (rounded as written), and the ones they replace."""

    backend: str
    values: dict[str, list]  #: [signals] key → new value (only the calibrated keys)
    previous: dict[str, list]  #: the same keys as configured before
    poses: list[PoseReading] = field(default_factory=list)
    tach: list[TachFit] = field(default_factory=list)
    log: str | None = None  #: the drive mode's log

    def as_dict(self) -> dict:
        return {
            "backend": self.backend,
            "values": self.values,
            "previous": self.previous,
            "poses": [
                {
                    "angles_rad": list(p.angles_rad),
                    "pot_v": list(p.pot_v),
                    "pot_std_v": list(p.pot_std_v),
                    "drift_v": list(p.drift_v),
                    "n_samples": p.n_samples,
                    "window_s": p.window_s,
                }
                for p in self.poses
            ],
            "tach": [
                {
                    "joint": f.joint + 1,
                    "ratio_rad_s_per_v": f.ratio_rad_s_per_v,
                    "speed_rad_s": f.speed_rad_s,
                    "tach_v": f.tach_v,
                    "steady_s": f.steady_s,
                    "n_samples": f.n_samples,
                    "residual_rad_s": f.residual_rad_s,
                }
                for f in self.tach
            ],
            "log": self.log,
        }

    def note(self) -> str:
        what = []
        if self.poses:
            a = self.poses[0].angles_rad
            b = self.poses[1].angles_rad
            what.append(f"pots from poses ({a[0]:g}, {a[1]:g}) and ({b[0]:g}, {b[1]:g}) rad")
        if self.tach:
            what.append(
                "tachs from constant-speed moves at "
                + ", ".join(f"{abs(f.speed_rad_s):.2f}" for f in self.tach)
                + " rad/s"
            )
        return f"{datetime.now():%Y-%m-%d %H:%M} ({self.backend}): " + "; ".join(what)


class Calibrator:
    """Runs the procedure of the module doc on the configured backend.

    ``loaded``: the configuration (its file is what `sepa calibrate` writes); ``log_path``: the
    drive mode's log (default ``<recorder.directory>/calibrate-<time>.mcap``).
    """

    def __init__(
        self,
        loaded: LoadedConfig,
        params: CalibrationParams,
        console: Console | None = None,
        log_path: Path | None = None,
    ):
        from sepa.run import open_driver

        cfg = loaded.config
        self.loaded = loaded
        self.cfg = cfg
        self.params = params
        self.console = console or Console()
        self.log_path = log_path
        self.rate_hz = cfg.loop.rate_hz
        self.lockstep = cfg.sim.time_base == "lockstep"
        if self.lockstep and cfg.daq.backend != "sim":
            raise UsageError(f"lockstep time needs daq.backend = 'sim' (got {cfg.daq.backend!r})")
        if params.tach == "manual" and self.lockstep:
            raise UsageError(
                "--tach manual needs someone to move the arm in real time: the lockstep simulator "
                "cannot be moved by hand (use --tach drive, or sim.time_base = 'realtime')"
            )
        if params.tach == "drive" and not params.prompt and not params.confirm_motion:
            raise UsageError(
                "--tach drive moves the arm under closed-loop control: with --no-prompt, confirm it with --yes"
            )
        sig = cfg.signals
        self.pot_ch = tuple(sig.pot_channels)
        self.tach_ch = tuple(sig.tach_channels)
        self.driver = open_driver(cfg)
        self.sampler = SafeSampler(
            self.driver, self.rate_hz, cfg.daq.read_timeout_s, cfg.daq.write_timeout_s, paced=not self.lockstep
        )
        self.pots = PotCalibration(tuple(sig.pot_rad_per_v), tuple(sig.pot_center_rad))

    # --- top level ---------------------------------------------------------------------------------
    def run(self) -> CalibrationResult:
        """Open the driver, measure, close it. → the result (nothing is written here)."""
        sig = self.cfg.signals
        previous = {
            "pot_rad_per_v": list(sig.pot_rad_per_v),
            "pot_center_rad": list(sig.pot_center_rad),
            "tach_rad_s_per_v": list(sig.tach_rad_s_per_v),
            "tach_sign": list(sig.tach_sign),
        }
        result = CalibrationResult(self.cfg.daq.backend, {}, {})
        try:
            self.driver.open()
        except DriverError as exc:
            raise CalibrationError(f"daq ({self.cfg.daq.backend}): cannot open: {exc}") from None
        try:
            self._check_inputs(self.sampler.cycle())
            if self.params.positions_rad is not None:
                result.poses = self._measure_poses()
                self.pots = pot_calibration(result.poses[0], result.poses[1], self.params.min_delta_v)
                result.values["pot_rad_per_v"] = [round_sig(g) for g in self.pots.pot_rad_per_v]
                result.values["pot_center_rad"] = [round_sig(c) for c in self.pots.pot_center_rad]
                self.pots = PotCalibration(
                    tuple(result.values["pot_rad_per_v"]), tuple(result.values["pot_center_rad"])
                )
                self.console.say(
                    "potentiometers: "
                    + "; ".join(
                        f"joint {j + 1} gain {self.pots.pot_rad_per_v[j]:.6g} rad/V, centre {self.pots.pot_center_rad[j]:.6g} rad "
                        f"(was {previous['pot_rad_per_v'][j]:.6g}, {previous['pot_center_rad'][j]:.6g})"
                        for j in range(2)
                    )
                )
            if self.params.tach == "manual":
                result.tach = [self._tach_manual(j) for j in range(2)]
            elif self.params.tach == "drive":
                result.tach, result.log = self._tach_drive()
        finally:
            try:
                self.driver.safe()
            finally:
                self.driver.close()
        if result.tach:
            result.values["tach_rad_s_per_v"] = [round_sig(f.tach_rad_s_per_v) for f in result.tach]
            signs = [f.tach_sign for f in result.tach]
            if signs != previous["tach_sign"]:
                result.values["tach_sign"] = signs
        result.previous = {k: previous[k] for k in result.values}
        return result

    def _check_inputs(self, sample: InputSample) -> None:
        n = len(sample.volts)
        need = max(self.pot_ch + self.tach_ch)
        if n <= need:
            raise CalibrationError(
                f"daq ({self.cfg.daq.backend}) returns {n} analog inputs; signals.pot_channels "
                f"{list(self.pot_ch)} / tach_channels {list(self.tach_ch)} need input {need}"
            )

    # --- potentiometers -------------------------------------------------------------------------------
    def _measure_poses(self) -> list[PoseReading]:
        pos = self.params.positions_rad
        readings: list[PoseReading] = []
        for k in range(2):
            angles = (pos[0][k], pos[1][k])
            self.console.say(
                f"pose {k + 1} of 2: place joint 1 at {angles[0]:.4f} rad and joint 2 at {angles[1]:.4f} rad, "
                f"and hold the arm still"
            )
            reading = self._measure_pose(angles, readings[-1] if readings else None)
            readings.append(reading)
            self.console.say(
                f"pose {k + 1}: pots {reading.pot_v[0]:+.4f} V, {reading.pot_v[1]:+.4f} V "
                f"(σ {reading.pot_std_v[0] * 1e3:.1f}, {reading.pot_std_v[1] * 1e3:.1f} mV; {reading.n_samples} samples over "
                f"{reading.window_s:.2f} s)"
            )
        return readings

    def _measure_pose(self, angles: tuple[float, float], previous: PoseReading | None) -> PoseReading:
        p = self.params
        window = StillWindow(self.pot_ch, p.average_s, p.still_v)
        if p.prompt:
            self.console.wait_enter("press Enter to measure (Ctrl-C aborts)", self.sampler.cycle, p.wait_s)
        t_end = time.monotonic() + p.wait_s
        reported = False
        while True:
            s = self.sampler.cycle()
            self._check_rails(s)
            window.add(s)
            moved = True
            if not p.prompt and previous is not None:  # wait for the arm to leave the previous pose
                cur = window.samples[-1]
                moved = all(abs(cur[1 + j] - previous.pot_v[j]) >= p.min_delta_v for j in range(2))
                if not moved:
                    window.clear()
            if moved and window.still():
                return window.reading(angles)
            if time.monotonic() > t_end:
                what = (
                    "the arm to leave the previous pose"
                    if not moved
                    else f"the arm to be still (drift ≤ {p.still_v * 1e3:g} mV over {p.average_s:g} s)"
                )
                raise CalibrationError(f"waited {p.wait_s:g} s for {what}")
            if p.prompt and window.full and not reported:
                r = window.reading(angles)
                self.console.say(
                    f"  the arm is moving (pots drift {r.drift_v[0] * 1e3:.1f}, {r.drift_v[1] * 1e3:.1f} mV "
                    f"over {p.average_s:g} s): hold it still"
                )
                reported = True

    def _check_rails(self, s: InputSample) -> None:
        rail = self.cfg.signals.rail_v
        for j, ch in enumerate(self.pot_ch):
            v = float(s.volts[ch])
            if not math.isfinite(v) or abs(v) >= rail:
                raise CalibrationError(
                    f"joint {j + 1}: its potentiometer (input {ch}) reads {v:.3f} V, at the rail "
                    f"(±{rail:g} V): an open wiper, or the joint is beyond the pot's travel"
                )

    # --- tachometers ------------------------------------------------------------------------------------
    def _tach_manual(self, j: int) -> TachFit:
        p = self.params
        span_s = max(1.0, 2.0 * p.min_steady_s)
        self.console.say(
            f"tachometer {j + 1}: move joint {j + 1} steadily at about {p.tach_speed_rad_s:g} rad/s for at "
            f"least {span_s:g} s (about {p.tach_speed_rad_s * span_s:.2f} rad), the other joint still"
        )
        attempts = 3 if p.prompt else 1
        for attempt in range(attempts):
            if p.prompt:
                self.console.wait_enter(
                    f"press Enter, then start moving (recording {p.tach_record_s:g} s)", self.sampler.cycle, p.wait_s
                )
            self.console.say(f"recording joint {j + 1} for {p.tach_record_s:g} s")
            samples = self.sampler.collect(p.tach_record_s)
            t = np.array([s.t_s for s in samples])
            q = self.pots.angle(j, [s.volts[self.pot_ch[j]] for s in samples])
            v = np.array([s.volts[self.tach_ch[j]] for s in samples])
            try:
                fit = self._fit(j, t, q, v)
            except CalibrationError as exc:
                if attempt + 1 >= attempts:
                    raise
                self.console.say(f"  {exc}; again")
                continue
            return fit
        raise AssertionError("unreachable")

    def _fit(self, j: int, t, q, v) -> TachFit:
        p = self.params
        fit = tach_fit(
            j,
            t,
            q,
            v,
            speed_window_s=p.speed_window_s,
            min_speed_rad_s=p.min_speed_rad_s,
            tolerance=p.tach_tolerance,
            min_steady_s=p.min_steady_s,
        )
        old = self.cfg.signals.tach_rad_s_per_v[j] * self.cfg.signals.tach_sign[j]
        self.console.say(
            f"tachometer {j + 1}: steady {fit.steady_s:.2f} s at {fit.speed_rad_s:+.3f} rad/s, "
            f"{fit.tach_v * 1e3:+.1f} mV: {fit.ratio_rad_s_per_v:+.6g} rad/s per V (was {old:+.6g}; "
            f"residual {fit.residual_rad_s:.3f} rad/s)"
        )
        return fit

    def _tach_drive(self) -> tuple[list[TachFit], str]:
        from sepa.recorder.reader import read_log
        from sepa.states import STATE_CODES

        p = self.params
        last = self.sampler.cycle()
        q0 = [float(self.pots.angle(j, last.volts[self.pot_ch[j]])) for j in range(2)]
        overrides = list(self.loaded.overrides) + [
            f"signals.pot_rad_per_v={format_toml_value([float(x) for x in self.pots.pot_rad_per_v])}",
            f"signals.pot_center_rad={format_toml_value([float(x) for x in self.pots.pot_center_rad])}",
            "signals.tach_check.enabled=false",  # the tachometers are what is being calibrated
        ]
        source = None if self.loaded.source.startswith("<") else self.loaded.source
        loaded = load_config(source, overrides)
        loaded.config.loop.realtime = self.cfg.loop.realtime  # as configured (tests set it in code)
        candidates = [
            ConstantSpeedMoves(
                q0,
                [(0, s1 * p.tach_distance_rad), (1, s2 * p.tach_distance_rad)],
                p.tach_speed_rad_s,
                p.tach_accel_rad_s2,
            )
            for s1, s2 in ((1, 1), (1, -1), (-1, 1), (-1, -1))
        ]
        from sepa.motion import MotionContext, MotionRefused, validate_motion
        from sepa.output_stage import OutputStage
        from sepa.run import trajectory_limits

        cfg = loaded.config
        estimate = cfg.estimate()
        ctx = MotionContext(estimate, trajectory_limits(cfg, OutputStage(cfg.output, estimate)), cfg.loop.rate_hz)
        traj, refusal = None, None
        for cand in candidates:  # the first direction the limits allow
            try:
                validate_motion(ctx, cand, cand.duration_s)
            except MotionRefused as exc:
                refusal = refusal or exc
                continue
            traj = cand
            break
        if traj is None:
            raise CalibrationError(
                f"no constant-speed move of {p.tach_distance_rad:g} rad per joint from ({q0[0]:.3f}, "
                f"{q0[1]:.3f}) rad stays within the limits: {refusal}"
            )
        self.console.say(
            f"drive: {traj.describe()}, under closed-loop control ({loaded.config.controller.name}), "
            f"drives ENABLED, {traj.duration_s:.1f} s"
        )
        if not p.confirm_motion:
            answer = self.console.wait_enter(
                "keep clear of the arm; type 'yes' and Enter to move", self.sampler.cycle, p.wait_s
            )
            if answer.strip().lower() != "yes":
                raise CalibrationError("the calibration move was not confirmed: nothing moved")
        # the open driver: the arm's state (and a bridge's session) carries on
        rt = _runtime_for(loaded, self.log_path, traj.duration_s, driver=self.driver, reference=traj)
        try:
            rt.start()
        except DriverError as exc:
            raise CalibrationError(f"daq ({self.cfg.daq.backend}): cannot start the calibration move: {exc}") from None
        try:
            rt.recorder.put_event(0.0, "calibration", message=traj.describe())
            rt.loop.run(rt.task())
        finally:
            result = rt.finish()
        summary = rt.summary(result)
        log_name = summary.get("log") or str(rt.log_path)
        if summary["trips"]:
            trip = summary["trips"][0]
            raise CalibrationError(
                f"the calibration move tripped {trip['guard']} at {trip['t_s']:.3f} s: {trip['reason']} "
                f"(log {log_name})"
            )
        cycles = read_log(result.parts).cycles
        cycles = cycles[cycles["state"] == STATE_CODES["tracking"]]
        fits = []
        for joint, c0, c1 in traj.cruise:
            sel = (cycles["ref_t_s"] >= c0) & (cycles["ref_t_s"] <= c1)
            part = cycles[sel]
            if len(part) < 10:
                raise CalibrationError(
                    f"tachometer {joint + 1}: only {len(part)} cycles recorded during the move (log {log_name})"
                )
            t = part["t_s"]
            q = self.pots.angle(joint, part["volts_in"][:, self.pot_ch[joint]])
            v = part["volts_in"][:, self.tach_ch[joint]]
            fits.append(self._fit(joint, t, q, v))
        return fits, log_name


def _runtime_for(loaded: LoadedConfig, log_path: Path | None, duration_s: float, **parts):
    """A runtime of ``loaded`` logging to ``log_path`` (default: recorder.directory/calibrate-<time>.mcap);
    ``parts``: build_runtime's driver / controller / reference."""
    from sepa.run import build_runtime

    if log_path is None:
        log_path = Path(loaded.config.recorder.directory) / f"calibrate-{datetime.now():%Y%m%d-%H%M%S}.mcap"
    return build_runtime(loaded, log_path=log_path, duration_s=duration_s, **parts)


def write_calibration(result: CalibrationResult, path: Path, backup: bool = True) -> Path | None:
    """Write ``result.values`` into ``[signals]`` of the TOML file ``path`` (minimal edit, backup
    first). → the backup's path (None without one). Raises CalibrationError."""
    path = Path(path)
    try:
        text = path.read_text()
    except OSError as exc:
        raise CalibrationError(f"cannot read {path}: {exc.strerror}") from None
    new_text = set_toml_keys(text, "signals", result.values, note=result.note(), source=str(path))
    try:
        return write_config_text(path, new_text, backup=backup)
    except OSError as exc:
        raise CalibrationError(f"cannot write {path}: {exc}") from None
