"""Payload capacity of the SEPA robot's three working modes (docs/domain/studies.md#payload-capacity-of-the-sepa-modes).

The SEPA robot (docs/domain/robots.md#sepa-robot) follows the quintic point-to-point motion of
docs/domain/trajectories.md#quintic-point-to-point by
inverse dynamics; the point payload at P is raised until the largest absolute motor torque
anywhere along the motion reaches the torque limit common to all motors.

- ``normal``: normal parallel mode with motor C removed (its mass does not ride on the arm);
  motors A, B give τ1, τ2 directly.
- ``redundant``: redundant parallel mode, motor C's mass on the arm, minimum-norm split of
  (τ1, τ2) over A, B, C.
- ``serial``: serial mode (coordinates θ1, θ3) with θ3 following the second joint's profile;
  A and B share equally, C drives the outer link.

Every motor torque is affine in the payload at each instant (the model coefficients are affine
in it and the splits are linear), so on a time grid the peak torque is a convex piecewise-linear
function of the payload and the payload at which it reaches the limit has a closed form: the
smallest, over samples and motors, of the payload at which that one torque reaches ±limit.
The grid is refined (doubled, onto fresh sample times so a coarse grid's best sample cannot
alias into the next) until the answer moves by less than 0.01 g. A grid can only under-sample a
peak, so its payload errs high, never low; the reported payload is rounded down to the gram.

Units: kg, m, s, rad, N·m.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from sepa.errors import SepaError
from sepa.robots import SEPA_HALF_LENGTH_M, SEPA_LINK_MASS_KG, SEPA_MOTOR_MASS_KG, RobotModel, sepa

Mode = Literal["normal", "redundant", "serial"]
#: The compared modes, in report order.
MODES: tuple[str, ...] = ("normal", "redundant", "serial")
#: Motor torque limit common to all three motors (docs/domain/robots.md#sepa-robot), N·m.
DEFAULT_TORQUE_LIMIT_NM = 6.5
#: Quintic of docs/domain/trajectories.md#quintic-point-to-point: start and end joint angles (rad) and duration (s).
QUINTIC_THETA0_RAD = (0.1745, 0.7854)
QUINTIC_THETAF_RAD = (1.5708, 2.8798)
QUINTIC_DURATION_S = 1.0
#: Grid refinement stops when the payload moves by less than this between refinements, kg.
REFINEMENT_TOLERANCE_KG = 1.0e-5
#: Resolution of the reported payload, kg (reported payloads are rounded *down* to it).
REPORT_RESOLUTION_KG = 0.001
_MAX_SAMPLES = 1_000_001


class PayloadStudyParams(BaseModel):
    """Parameters of the payload study (defaults: docs/domain/robots.md#sepa-robot design study,
    docs/domain/trajectories.md#quintic-point-to-point quintic)."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    torque_limit_nm: float = Field(
        DEFAULT_TORQUE_LIMIT_NM, gt=0, allow_inf_nan=False, description="torque limit common to all motors, N·m"
    )
    mass_kg: float = Field(SEPA_LINK_MASS_KG, gt=0, allow_inf_nan=False, description="link mass m, kg")
    half_length_m: float = Field(
        SEPA_HALF_LENGTH_M, gt=0, allow_inf_nan=False, description="link half-length L, m (links are 2L long)"
    )
    motor_mass_kg: float = Field(
        SEPA_MOTOR_MASS_KG,
        ge=0,
        allow_inf_nan=False,
        description="mass of motor C at joint C, kg (redundant and serial modes; the normal mode has motor C removed)",
    )
    theta0_rad: tuple[float, float] = Field(QUINTIC_THETA0_RAD, description="start joint angles (θ1, θ2), rad")
    thetaf_rad: tuple[float, float] = Field(QUINTIC_THETAF_RAD, description="end joint angles (θ1, θ2), rad")
    duration_s: float = Field(QUINTIC_DURATION_S, gt=0, allow_inf_nan=False, description="motion duration tf, s")
    samples: int = Field(
        2001,
        ge=11,
        le=_MAX_SAMPLES,
        description="initial number of time samples (the grid is refined until the payload is stable)",
    )


# --- the motion -------------------------------------------------------------------------------


def quintic_motion(
    t_s: np.ndarray, theta0_rad, thetaf_rad, duration_s: float
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Quintic point-to-point reference of docs/domain/trajectories.md#quintic-point-to-point, analytically differentiated.

    θ(t) = θ0 + (θf − θ0)(10τ³ − 15τ⁴ + 6τ⁵), τ = t/tf, zero speed and acceleration at both ends.
    Returns (θ rad, θ̇ rad/s, θ̈ rad/s²), each of shape (len(t), 2).
    """
    tau = np.clip(np.asarray(t_s, float) / duration_s, 0.0, 1.0)[:, None]
    d = np.asarray(thetaf_rad, float) - np.asarray(theta0_rad, float)
    q = np.asarray(theta0_rad, float) + d * (10 * tau**3 - 15 * tau**4 + 6 * tau**5)
    qd = d * (30 * tau**2 - 60 * tau**3 + 30 * tau**4) / duration_s
    qdd = d * (60 * tau - 180 * tau**2 + 120 * tau**3) / duration_s**2
    return q, qd, qdd


def time_grid(params: PayloadStudyParams, samples: int | None = None) -> np.ndarray:
    """Uniform time grid over the motion, both ends included, s."""
    return np.linspace(0.0, params.duration_s, samples or params.samples)


# --- models and torques -----------------------------------------------------------------------


def mode_model(mode: str, params: PayloadStudyParams, payload_kg: float = 0.0) -> RobotModel:
    """The SEPA model of one mode with a point payload at P (normal mode: motor C removed)."""
    if mode not in MODES:
        raise SepaError(f"unknown SEPA mode {mode!r}: expected one of {', '.join(MODES)}")
    motor_mass = 0.0 if mode == "normal" else params.motor_mass_kg
    return sepa(
        mode,
        mass_kg=params.mass_kg,
        half_length_m=params.half_length_m,  # type: ignore[arg-type]
        motor_mass_kg=motor_mass,
        payload_kg=payload_kg,
    )


def motor_torque_history(model: RobotModel, q: np.ndarray, qd: np.ndarray, qdd: np.ndarray) -> np.ndarray:
    """Motor torques along a motion by inverse dynamics and the model's split, N·m, shape (N, motors).

    For the serial model the second coordinate is θ3 (it follows the given second-joint profile).
    """
    out = np.empty((len(q), model.n_motors))
    for i in range(len(q)):
        out[i] = model.motor_torques(model.inverse_dynamics(q[i], qd[i], qdd[i]))
    return out


def peak_motor_torque_nm(mode: str, params: PayloadStudyParams, payload_kg: float, samples: int | None = None) -> float:
    """Largest absolute motor torque along the quintic with this payload, by direct evaluation, N·m."""
    q, qd, qdd = quintic_motion(time_grid(params, samples), params.theta0_rad, params.thetaf_rad, params.duration_s)
    return float(np.abs(motor_torque_history(mode_model(mode, params, payload_kg), q, qd, qdd)).max())


@dataclass(frozen=True)
class AffineTorques:
    """Motor torques along the motion as ``base + payload_kg * per_kg`` (N·m and N·m/kg, shape (N, motors))."""

    mode: str
    motors: tuple[str, ...]
    t_s: np.ndarray
    base_nm: np.ndarray
    per_kg_nm: np.ndarray

    def peak_nm(self, payload_kg: float) -> float:
        """Peak absolute motor torque at this payload on this grid, N·m."""
        return float(np.abs(self.base_nm + payload_kg * self.per_kg_nm).max())


def affine_torques(mode: str, params: PayloadStudyParams, samples: int | None = None) -> AffineTorques:
    """Motor torques along the quintic, split into the unloaded part and the part per kg of payload."""
    t = time_grid(params, samples)
    q, qd, qdd = quintic_motion(t, params.theta0_rad, params.thetaf_rad, params.duration_s)
    unloaded = mode_model(mode, params, 0.0)
    base = motor_torque_history(unloaded, q, qd, qdd)
    per_kg = motor_torque_history(mode_model(mode, params, 1.0), q, qd, qdd) - base
    return AffineTorques(mode, unloaded.motors, t, base, per_kg)


# --- capacity ---------------------------------------------------------------------------------


@dataclass(frozen=True)
class ModeCapacity:
    """Payload capacity of one mode.

    ``payload_kg`` is the heaviest whole-gram payload whose peak torque stays within the limit
    (None when even the unloaded motion exceeds it); ``payload_exact_kg`` the payload at which
    the peak reaches the limit on the final grid.
    """

    mode: str
    payload_kg: float | None
    payload_exact_kg: float
    unloaded_peak_nm: float
    limiting_motor: str | None
    limiting_time_s: float | None
    samples: int


def _first_crossing(aff: AffineTorques, limit_nm: float) -> tuple[float, int, int]:
    """Smallest payload ≥ 0 at which any |base + p·per_kg| reaches the limit, with its (sample, motor)."""
    a, b = aff.base_nm, aff.per_kg_nm
    with np.errstate(divide="ignore", invalid="ignore"):
        p = np.where(b > 0, (limit_nm - a) / b, np.where(b < 0, (limit_nm + a) / -b, np.inf))
    k = int(np.argmin(p))
    i, j = np.unravel_index(k, p.shape)
    return float(p[i, j]), int(i), int(j)


def payload_capacity(mode: str, params: PayloadStudyParams) -> ModeCapacity:
    """Payload at which the mode's peak motor torque reaches the limit (grid refined until stable)."""
    limit = params.torque_limit_nm
    samples = params.samples
    previous = math.inf
    while True:
        aff = affine_torques(mode, params, samples)
        unloaded_peak = float(np.abs(aff.base_nm).max())
        if unloaded_peak >= limit:
            return ModeCapacity(mode, None, 0.0, unloaded_peak, None, None, samples)
        p, i, j = _first_crossing(aff, limit)
        if not math.isfinite(p):
            raise SepaError(f"mode {mode}: no motor torque grows with the payload, capacity is unbounded")
        if abs(previous - p) < REFINEMENT_TOLERANCE_KG:
            break
        previous = p
        samples = 2 * samples  # a new grid that shares only its ends with the old one (no aliasing)
        if samples > _MAX_SAMPLES:
            raise SepaError(
                f"payload of mode {mode} did not settle to {REFINEMENT_TOLERANCE_KG * 1e3:g} g "
                f"within {_MAX_SAMPLES} time samples"
            )
    grams = math.floor(p / REPORT_RESOLUTION_KG + 1e-9)
    reported = round(grams * REPORT_RESOLUTION_KG, 3)
    return ModeCapacity(mode, reported, p, unloaded_peak, aff.motors[j], float(aff.t_s[i]), samples)


@dataclass(frozen=True)
class PayloadStudyResult:
    """Capacities of the three modes under one torque limit."""

    params: PayloadStudyParams
    modes: dict[str, ModeCapacity] = field(default_factory=dict)

    def to_json_dict(self) -> dict:
        """``{"torque_limit_nm": .., "modes": {"normal": kg, "redundant": kg, "serial": kg}}``."""
        return {
            "torque_limit_nm": self.params.torque_limit_nm,
            "modes": {m: c.payload_kg for m, c in self.modes.items()},
        }

    def gain_over_normal(self, mode: str) -> float | None:
        """Relative payload gain of a mode over the normal mode (0.035 = +3.5 %), from the exact payloads."""
        base = self.modes["normal"].payload_exact_kg
        if base <= 0.0 or self.modes[mode].payload_kg is None:
            return None
        return self.modes[mode].payload_exact_kg / base - 1.0


def run_payload_study(params: PayloadStudyParams | None = None) -> PayloadStudyResult:
    """Capacity of every mode."""
    params = params or PayloadStudyParams()
    return PayloadStudyResult(params, {mode: payload_capacity(mode, params) for mode in MODES})


def format_payload_table(result: PayloadStudyResult) -> str:
    """Plain-text table of the study."""
    p = result.params
    lines = [
        f"SEPA payload capacity: torque limit {p.torque_limit_nm:g} N·m, m = {p.mass_kg:g} kg, "
        f"L = {p.half_length_m:g} m, motor C {p.motor_mass_kg:g} kg, quintic {p.duration_s:g} s",
        f"{'mode':<10} {'payload kg':>10} {'vs normal':>10} {'unloaded pk':>11} {'limiting':>9} {'at t s':>7}",
    ]
    for mode, c in result.modes.items():
        gain = result.gain_over_normal(mode)
        gain_s = "" if mode == "normal" or gain is None else f"{gain * 100:+.1f} %"
        pay = "none" if c.payload_kg is None else f"{c.payload_kg:.3f}"
        motor = c.limiting_motor or "-"
        when = "-" if c.limiting_time_s is None else f"{c.limiting_time_s:.3f}"
        lines.append(f"{mode:<10} {pay:>10} {gain_s:>10} {c.unloaded_peak_nm:>11.4f} {motor:>9} {when:>7}")
    lines.append(
        "payloads are rounded down to the gram: the heaviest payload whose peak motor torque stays within the limit"
    )
    return "\n".join(lines)


def plot_payload_study(result: PayloadStudyResult, path: str | Path, curve_points: int = 121) -> Path:
    """Write a PNG: capacity bars per mode and peak motor torque vs payload per mode. Returns the path."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    params = result.params
    fig = Figure(figsize=(11, 4.5))
    FigureCanvasAgg(fig)
    bars, curves = fig.subplots(1, 2)
    names = list(result.modes)
    values = [c.payload_kg or 0.0 for c in result.modes.values()]
    rects = bars.bar(names, values, color=["tab:blue", "tab:orange", "tab:green"][: len(names)])
    for rect, v in zip(rects, values):
        bars.annotate(f"{v:.3f} kg", (rect.get_x() + rect.get_width() / 2, v), ha="center", va="bottom")
    bars.set_ylabel("payload capacity, kg")
    bars.set_title(f"capacity at {params.torque_limit_nm:g} N·m")
    top = 1.2 * max([c.payload_exact_kg for c in result.modes.values()] + [0.1])
    payloads = np.linspace(0.0, top, curve_points)
    for mode in names:
        aff = affine_torques(mode, params, result.modes[mode].samples)
        curves.plot(payloads, [aff.peak_nm(p) for p in payloads], label=mode)
    curves.axhline(params.torque_limit_nm, color="k", ls="--", lw=1, label="limit")
    curves.set_xlabel("payload, kg")
    curves.set_ylabel("peak |motor torque|, N·m")
    curves.set_title("peak motor torque along the quintic")
    curves.legend()
    curves.grid(True, alpha=0.3)
    fig.tight_layout()
    out = Path(path)
    fig.savefig(out, format="png", dpi=100)
    return out
