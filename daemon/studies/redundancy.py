"""Where a redundant motor belongs: middle joint or tip joint (docs/domain/studies.md#where-a-redundant-motor-belongs).

General model of the one-cell robot, main motors at the base (τ1, τ2), a redundant motor either
at the middle joint D (τ3, mass ``m_n``) or at the tip joint P (τ4, mass ``m_m``), a point payload
``m_p`` at P and a force (f_x, f_y) acting on the robot at P. With

    k1 = 16 + 12 (m_m + m_p + m_n)/m,   k2 = 2 (m_m + m_p)/m + 1,   k3 = 3 (m_m + m_p)/m + 1

the two reduced equations, exactly as docs/domain/studies.md#where-a-redundant-motor-belongs writes them (note the argument θ1 − θ2 and
the θ̇1² of the second equation, which follows the derivation, not the source's script):

    u1 = τ1 + τ4 − τ3 = J(k1 + 4) θ̈1 + 6J(k2 + 1) cos(θ1 − θ2) θ̈2 + 6J(k2 + 1) sin(θ1 − θ2) θ̇2²
                        − 2ℓ (f_y cos θ1 − f_x sin θ1)
    u2 = τ2 + τ3 − τ4 = 6J(k2 + 1) cos(θ1 − θ2) θ̈1 + 4J(k3 + 4) θ̈2 − 6J(k2 + 1) sin(θ1 − θ2) θ̇1²
                        − 2ℓ (f_y cos θ2 − f_x sin θ2)

with J = m ℓ²/3 and ℓ the link half-length. The force term is −Jₚᵀ f with Jₚ the Jacobian of
P = 2ℓ(cos θ1 + cos θ2, sin θ1 + sin θ2): f is the force the environment exerts on the tip.

Minimum-norm splits: middle (τ4 = 0): τ1 = (2u1 + u2)/3, τ2 = (u1 + 2u2)/3, τ3 = (u2 − u1)/3;
tip (τ3 = 0): τ1, τ2 as before, τ4 = (u1 − u2)/3.

The study drives the cubic of docs/domain/trajectories.md#cubic-point-to-point and compares, for each of eight load tests, the
peak and the RMS over time of |τ1| + |τ2| + |τ_redundant| for the two placements.

Units: kg, m, s, rad, N, N·m.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from sepa.errors import SepaError

Placement = Literal["middle", "tip"]
#: The compared placements, in report order (also the tie-break order: the first wins a tie).
PLACEMENTS: tuple[str, ...] = ("middle", "tip")
#: Redundant motor mass per case of the source, kg.
CASE_MOTOR_MASS_KG = {"I": 0.44, "II": 0.88}
#: Source parameters: link mass (kg) and half-length ℓ (m); J = m ℓ²/3 ≈ 0.0004 kg·m².
REDUNDANT_CELL_MASS_KG = 0.31
REDUNDANT_CELL_HALF_LENGTH_M = 0.0625
#: Cubic of docs/domain/trajectories.md#cubic-point-to-point: start and end joint angles (rad) and duration (s).
CUBIC_THETA0_RAD = (math.pi / 18, math.pi / 4)
CUBIC_THETAF_RAD = (math.pi / 2, 2 * math.pi / 3)
CUBIC_DURATION_S = 2.0
#: Peaks (then RMS values) closer than this, relative, count as a tie.
TIE_RELATIVE_TOLERANCE = 1e-9


@dataclass(frozen=True)
class LoadTest:
    """One row of the docs/domain/studies.md#where-a-redundant-motor-belongs table: payload at P (kg) and tip force (N)."""

    number: int
    payload_kg: float
    fx_n: float
    fy_n: float


#: The eight tests of docs/domain/studies.md#where-a-redundant-motor-belongs.
LOAD_TESTS: tuple[LoadTest, ...] = (
    LoadTest(1, 0.0, 0.0, 0.0),
    LoadTest(2, 0.5, 0.0, 0.0),
    LoadTest(3, 1.0, 0.0, 0.0),
    LoadTest(4, 0.0, 5.0, 0.0),
    LoadTest(5, 0.0, 10.0, 0.0),
    LoadTest(6, 0.0, 0.0, 5.0),
    LoadTest(7, 0.0, 0.0, 10.0),
    LoadTest(8, 0.5, 5.0, 5.0),
)


class RedundantCellParams(BaseModel):
    """Physical parameters of the general one-cell model with an optional redundant motor."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    mass_kg: float = Field(REDUNDANT_CELL_MASS_KG, gt=0, allow_inf_nan=False, description="link mass m, kg")
    half_length_m: float = Field(
        REDUNDANT_CELL_HALF_LENGTH_M, gt=0, allow_inf_nan=False, description="link half-length ℓ, m (links are 2ℓ long)"
    )
    middle_motor_mass_kg: float = Field(
        0.0, ge=0, allow_inf_nan=False, description="m_n: redundant motor mass at the middle joint D, kg"
    )
    tip_motor_mass_kg: float = Field(
        0.0, ge=0, allow_inf_nan=False, description="m_m: redundant motor mass at the tip joint P, kg"
    )
    payload_kg: float = Field(0.0, ge=0, allow_inf_nan=False, description="m_p: point payload at P, kg")
    tip_force_n: tuple[float, float] = Field((0.0, 0.0), description="(f_x, f_y): force on the robot at P, N")

    @property
    def j_kgm2(self) -> float:
        """Centroidal link inertia J = m ℓ²/3, kg·m²."""
        return self.mass_kg * self.half_length_m**2 / 3.0

    @property
    def k(self) -> tuple[float, float, float]:
        """(k1, k2, k3) of docs/domain/studies.md#where-a-redundant-motor-belongs (dimensionless)."""
        m = self.mass_kg
        tip = self.tip_motor_mass_kg + self.payload_kg
        k1 = 16.0 + 12.0 * (tip + self.middle_motor_mass_kg) / m
        k2 = 2.0 * tip / m + 1.0
        k3 = 3.0 * tip / m + 1.0
        return k1, k2, k3


def reduced_equations(params: RedundantCellParams, q: np.ndarray, qd: np.ndarray, qdd: np.ndarray) -> np.ndarray:
    """Left-hand sides (u1, u2) of the reduced equations, N·m; q, q̇, q̈ of shape (2,) or (N, 2).

    u1 = τ1 + τ4 − τ3 and u2 = τ2 + τ3 − τ4 (generalised torques on θ1, θ2).
    """
    q, qd, qdd = (np.asarray(x, float) for x in (q, qd, qdd))
    t1, t2 = q[..., 0], q[..., 1]
    j = params.j_kgm2
    k1, k2, k3 = params.k
    fx, fy = params.tip_force_n
    ell2 = 2.0 * params.half_length_m
    c12 = np.cos(
        t1 - t2
    )  # θ1 − θ2, as docs/domain/studies.md#where-a-redundant-motor-belongs writes it (not the usual θ2 − θ1)
    s12 = np.sin(t1 - t2)
    coupling = 6.0 * j * (k2 + 1.0)
    u1 = (
        j * (k1 + 4.0) * qdd[..., 0]
        + coupling * c12 * qdd[..., 1]
        + coupling * s12 * qd[..., 1] ** 2
        - ell2 * (fy * np.cos(t1) - fx * np.sin(t1))
    )
    u2 = (
        coupling * c12 * qdd[..., 0]
        + 4.0 * j * (k3 + 4.0) * qdd[..., 1]
        - coupling * s12 * qd[..., 0] ** 2
        - ell2 * (fy * np.cos(t2) - fx * np.sin(t2))
    )
    return np.stack([u1, u2], axis=-1)


def split_torques(placement: str, u: np.ndarray) -> np.ndarray:
    """Minimum-norm motor torques (τ1, τ2, τ_redundant) for generalised torques u, N·m.

    middle: τ_redundant = τ3 = (u2 − u1)/3;  tip: τ_redundant = τ4 = (u1 − u2)/3.
    """
    u = np.asarray(u, float)
    u1, u2 = u[..., 0], u[..., 1]
    if placement == "middle":
        red = (u2 - u1) / 3.0
    elif placement == "tip":
        red = (u1 - u2) / 3.0
    else:
        raise SepaError(f"unknown placement {placement!r}: expected one of {', '.join(PLACEMENTS)}")
    return np.stack([(2.0 * u1 + u2) / 3.0, (u1 + 2.0 * u2) / 3.0, red], axis=-1)


def generalized_from_motors(placement: str, motor: np.ndarray) -> np.ndarray:
    """(u1, u2) produced by motor torques (τ1, τ2, τ_redundant): the map the split inverts, N·m."""
    motor = np.asarray(motor, float)
    t1, t2, red = motor[..., 0], motor[..., 1], motor[..., 2]
    if placement == "middle":  # u1 = τ1 − τ3, u2 = τ2 + τ3
        return np.stack([t1 - red, t2 + red], axis=-1)
    if placement == "tip":  # u1 = τ1 + τ4, u2 = τ2 − τ4
        return np.stack([t1 + red, t2 - red], axis=-1)
    raise SepaError(f"unknown placement {placement!r}: expected one of {', '.join(PLACEMENTS)}")


def cubic_motion(
    t_s: np.ndarray, theta0_rad, thetaf_rad, duration_s: float
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Cubic point-to-point reference of docs/domain/trajectories.md#cubic-point-to-point, analytically differentiated.

    θ(t) = θ0 + (θf − θ0)(3τ² − 2τ³), τ = t/tf.  Returns (θ rad, θ̇ rad/s, θ̈ rad/s²), shape (N, 2).
    """
    tau = np.clip(np.asarray(t_s, float) / duration_s, 0.0, 1.0)[:, None]
    d = np.asarray(thetaf_rad, float) - np.asarray(theta0_rad, float)
    q = np.asarray(theta0_rad, float) + d * (3 * tau**2 - 2 * tau**3)
    qd = d * (6 * tau - 6 * tau**2) / duration_s
    qdd = d * (6 - 12 * tau) / duration_s**2
    return q, qd, qdd


class RedundancyStudyParams(BaseModel):
    """Parameters of the placement study (defaults: docs/domain/studies.md#where-a-redundant-motor-belongs source parameters, case I)."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    case: Literal["I", "II"] = Field("I", description="source case: redundant motor 0.44 kg (I) or 0.88 kg (II)")
    mass_kg: float = Field(REDUNDANT_CELL_MASS_KG, gt=0, allow_inf_nan=False, description="link mass m, kg")
    half_length_m: float = Field(
        REDUNDANT_CELL_HALF_LENGTH_M, gt=0, allow_inf_nan=False, description="link half-length ℓ, m"
    )
    theta0_rad: tuple[float, float] = Field(CUBIC_THETA0_RAD, description="start joint angles, rad")
    thetaf_rad: tuple[float, float] = Field(CUBIC_THETAF_RAD, description="end joint angles, rad")
    duration_s: float = Field(CUBIC_DURATION_S, gt=0, allow_inf_nan=False, description="motion duration tf, s")
    samples: int = Field(4001, ge=11, le=1_000_001, description="time samples over the motion, both ends included")

    @property
    def motor_mass_kg(self) -> float:
        """Mass of the redundant motor of this case, kg."""
        return CASE_MOTOR_MASS_KG[self.case]


def placement_params(placement: str, study: RedundancyStudyParams, test: LoadTest) -> RedundantCellParams:
    """Cell parameters for one placement and test: the motor mass is m_n (middle) or m_m (tip)."""
    if placement not in PLACEMENTS:
        raise SepaError(f"unknown placement {placement!r}: expected one of {', '.join(PLACEMENTS)}")
    mass = study.motor_mass_kg
    return RedundantCellParams(
        mass_kg=study.mass_kg,
        half_length_m=study.half_length_m,
        middle_motor_mass_kg=mass if placement == "middle" else 0.0,
        tip_motor_mass_kg=mass if placement == "tip" else 0.0,
        payload_kg=test.payload_kg,
        tip_force_n=(test.fx_n, test.fy_n),
    )


def summed_torque_history(
    placement: str, study: RedundancyStudyParams, test: LoadTest
) -> tuple[np.ndarray, np.ndarray]:
    """(t s, |τ1| + |τ2| + |τ_redundant| N·m) along the cubic for one placement and test."""
    t = np.linspace(0.0, study.duration_s, study.samples)
    q, qd, qdd = cubic_motion(t, study.theta0_rad, study.thetaf_rad, study.duration_s)
    u = reduced_equations(placement_params(placement, study, test), q, qd, qdd)
    return t, np.abs(split_torques(placement, u)).sum(axis=-1)


@dataclass(frozen=True)
class PlacementSummary:
    """Peak and RMS over time of the summed absolute motor torque, N·m."""

    peak_nm: float
    rms_nm: float


@dataclass(frozen=True)
class LoadTestComparison:
    test: LoadTest
    placements: dict[str, PlacementSummary]
    better: str

    @property
    def peak_gap(self) -> float:
        """(tip peak − middle peak) / middle peak: > 0 when the middle joint is better."""
        mid, tip = self.placements["middle"].peak_nm, self.placements["tip"].peak_nm
        return (tip - mid) / mid if mid > 0 else 0.0


def _rms(t: np.ndarray, x: np.ndarray) -> float:
    """RMS over time (trapezoidal mean of x²)."""
    x2 = x * x
    integral = float(np.sum(0.5 * (x2[1:] + x2[:-1]) * np.diff(t)))  # np.trapezoid needs numpy >= 2
    return math.sqrt(integral / float(t[-1] - t[0]))


def _close(a: float, b: float) -> bool:
    return abs(a - b) <= TIE_RELATIVE_TOLERANCE * max(abs(a), abs(b), 1e-300)


def better_placement(summaries: dict[str, PlacementSummary]) -> str:
    """Lower peak wins; a tie on peak goes to the lower RMS; a tie on both to the middle joint."""
    mid, tip = summaries["middle"], summaries["tip"]
    if not _close(mid.peak_nm, tip.peak_nm):
        return "middle" if mid.peak_nm < tip.peak_nm else "tip"
    if not _close(mid.rms_nm, tip.rms_nm):
        return "middle" if mid.rms_nm < tip.rms_nm else "tip"
    return "middle"


@dataclass(frozen=True)
class RedundancyStudyResult:
    params: RedundancyStudyParams
    tests: tuple[LoadTestComparison, ...]

    def to_json_dict(self) -> dict:
        """The `sepa study redundancy --json` document (torques rounded to 1 µN·m)."""
        rows = []
        for cmp in self.tests:
            row: dict = {
                "test": cmp.test.number,
                "payload_kg": cmp.test.payload_kg,
                "fx_n": cmp.test.fx_n,
                "fy_n": cmp.test.fy_n,
            }
            for name, s in cmp.placements.items():
                row[name] = {"peak_nm": round(s.peak_nm, 6), "rms_nm": round(s.rms_nm, 6)}
            row["better"] = cmp.better
            rows.append(row)
        return {"case": self.params.case, "motor_mass_kg": self.params.motor_mass_kg, "tests": rows}


def run_redundancy_study(params: RedundancyStudyParams | None = None) -> RedundancyStudyResult:
    """Both placements for every test of the table."""
    params = params or RedundancyStudyParams()
    out = []
    for test in LOAD_TESTS:
        summaries = {}
        for placement in PLACEMENTS:
            t, total = summed_torque_history(placement, params, test)
            summaries[placement] = PlacementSummary(float(total.max()), _rms(t, total))
        out.append(LoadTestComparison(test, summaries, better_placement(summaries)))
    return RedundancyStudyResult(params, tuple(out))


def format_redundancy_table(result: RedundancyStudyResult) -> str:
    """Plain-text table of the study."""
    p = result.params
    lines = [
        f"Redundant motor placement, case {p.case} (motor {p.motor_mass_kg:g} kg), m = {p.mass_kg:g} kg, "
        f"ℓ = {p.half_length_m:g} m, cubic {p.duration_s:g} s",
        "summed torque |τ1|+|τ2|+|τ_redundant|, N·m; better = lower peak (tie: lower RMS, then middle)",
        f"{'test':>4} {'m_p kg':>6} {'fx N':>5} {'fy N':>5} {'middle peak':>11} {'rms':>8} "
        f"{'tip peak':>9} {'rms':>8} {'tip vs mid':>10} {'better':>7}",
    ]
    for cmp in result.tests:
        m, t = cmp.placements["middle"], cmp.placements["tip"]
        lines.append(
            f"{cmp.test.number:>4} {cmp.test.payload_kg:>6g} {cmp.test.fx_n:>5g} {cmp.test.fy_n:>5g} "
            f"{m.peak_nm:>11.5f} {m.rms_nm:>8.5f} {t.peak_nm:>9.5f} {t.rms_nm:>8.5f} "
            f"{cmp.peak_gap * 100:>+9.1f}% {cmp.better:>7}"
        )
    return "\n".join(lines)


def plot_redundancy_study(result: RedundancyStudyResult, path: str | Path) -> Path:
    """Write a PNG: summed motor torque vs time for both placements, one panel per test."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(14, 6.5))
    FigureCanvasAgg(fig)
    axes = fig.subplots(2, 4, sharex=True).ravel()
    for ax, cmp in zip(axes, result.tests):
        for placement in PLACEMENTS:
            t, total = summed_torque_history(placement, result.params, cmp.test)
            ax.plot(t, total, label=placement)
        tst = cmp.test
        ax.set_title(f"test {tst.number}: m_p={tst.payload_kg:g} kg, f=({tst.fx_n:g}, {tst.fy_n:g}) N", fontsize=9)
        ax.grid(True, alpha=0.3)
    for ax in axes[4:]:
        ax.set_xlabel("time, s")
    axes[0].set_ylabel("|τ1|+|τ2|+|τr|, N·m")
    axes[4].set_ylabel("|τ1|+|τ2|+|τr|, N·m")
    axes[0].legend()
    fig.suptitle(
        f"redundant motor at the middle joint vs the tip, case {result.params.case} "
        f"({result.params.motor_mass_kg:g} kg)"
    )
    fig.tight_layout()
    out = Path(path)
    fig.savefig(out, format="png", dpi=90)
    return out
