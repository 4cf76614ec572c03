"""Robot model library: geometry, kinematics and rigid-body dynamics of every robot variant.

A leaf module (numpy, pydantic and the standard library only): the simulated hardware in
`drivers/` and the controllers in `daemon/` both build their models here, each from its own
parameters, so a controller's *estimate* and the plant's *truth* are always separate objects.

Every variant reduces to one form in its two coordinates ``q = (q1, q2)`` (for the SEPA
serial mode ``q2`` is θ3), with ``c = cos(q2 - q1)``, ``s = sin(q2 - q1)``:

    τ = M(q) q̈ + V(q, q̇) + G(q) + F(q̇)
    M = [[a11, a12 c], [a12 c, a22]]                      kg·m²
    V = b s [-q̇2², q̇1²]                                   N·m
    G = g_nm [cos q1, cos q2]                              N·m   (vertical multi-cell only)
    F = f sgn(q̇) + b_v q̇   (sgn 0 = 0)                    N·m   (measured rig only)

Passivity (θ̇ᵀ(Ṁ − 2C)θ̇ = 0) holds exactly when ``a12 == b``; every physical constructor
below gives that, only a deliberately wrong coefficient-form estimate may break it.

Units: angles rad, rates rad/s, lengths m, masses kg, torques N·m. Formulas and parameter
names follow docs/domain/robots.md (its sections are cited in the docstrings).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace
from typing import Annotated, Literal, Sequence

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, model_validator
from pydantic_core import PydanticCustomError

#: Standard gravity, m/s².
GRAVITY_M_S2 = 9.81

#: Robot kinds accepted everywhere a robot is named (config `robot.kind`, `sepa model --robot`).
ROBOT_KINDS = ("multicell", "sepa-normal", "sepa-redundant", "sepa-serial", "rig")

# Spec defaults --------------------------------------------------------------------------------
#: Two-cell rig (docs/domain/robots.md#two-cell-rig): J in kg·m², refined inertia coefficients (dimensionless).
RIG_J_KGM2 = 4.0e-4
RIG_INERTIA_COEFF = 162.0
RIG_COUPLING_COEFF = 142.0
RIG_LINK_MASS_KG = 0.1467
#: L = sqrt(3 J / m): the source gives no half-length; this follows from its mass and inertia.
RIG_HALF_LENGTH_M = math.sqrt(3.0 * RIG_J_KGM2 / RIG_LINK_MASS_KG)
RIG_COULOMB_NM = (0.09, 0.10)
RIG_VISCOUS_NMS = (0.01, 0.01)
#: SEPA design-study parameters (docs/domain/robots.md#sepa-robot).
SEPA_LINK_MASS_KG = 0.25
SEPA_HALF_LENGTH_M = 0.125
SEPA_MOTOR_MASS_KG = 0.44
#: SEPA motor torque limit, N·m per motor (docs/domain/robots.md#sepa-robot).
SEPA_MOTOR_TORQUE_LIMIT_NM = 6.5
#: Relative slack on the workspace boundary in inverse_kinematics: a tip computed by
#: tip_position at the fully extended singularity may exceed the reach by rounding only.
_REACH_ROUNDING = 1e-12

Distribution = Literal["direct", "redundant", "serial"]


class ModelError(ValueError):
    """A model was asked something it cannot answer (e.g. a tip outside the workspace)."""


def _pair(x: Sequence[float], what: str) -> tuple[float, float]:
    if len(x) != 2:
        raise ModelError(f"{what} needs 2 values, got {len(x)}")
    return float(x[0]), float(x[1])


def _positive(value: float, what: str) -> float:
    value = float(value)
    if not (math.isfinite(value) and value > 0.0):
        raise ModelError(f"{what} must be a positive finite number, got {value!r}")
    return value


def _non_negative(value: float, what: str) -> float:
    value = float(value)
    if not (math.isfinite(value) and value >= 0.0):
        raise ModelError(f"{what} must be a non-negative finite number, got {value!r}")
    return value


def _unit_sign(value: float, what: str) -> float:
    if value not in (1, -1):
        raise ModelError(f"{what} must be +1 or -1, got {value!r}")
    return float(value)


def _sgn(x: float) -> float:
    return 1.0 if x > 0.0 else (-1.0 if x < 0.0 else 0.0)


@dataclass(frozen=True)
class RobotModel:
    """Dynamic and kinematic model of one robot in one working mode (immutable).

    Attributes are the coefficients of the common form in the module docstring; ``reach_m`` is
    the length of one "leg" of the tip formula, ``P = reach_m (cos q1 + cos q2, sin q1 + sin q2)``
    (2L(n+1) for a multi-cell robot, 2L for every SEPA mode).
    """

    kind: str
    a11: float
    a22: float
    a12: float
    b: float
    gravity_nm: float = 0.0
    vertical: bool = False
    coulomb_nm: tuple[float, float] = (0.0, 0.0)
    viscous_nms: tuple[float, float] = (0.0, 0.0)
    half_length_m: float = RIG_HALF_LENGTH_M
    reach_m: float = 4.0 * RIG_HALF_LENGTH_M
    distribution: Distribution = "direct"
    motor_c_sign: float = 1.0
    coordinates: tuple[str, str] = ("theta1", "theta2")
    description: str = ""

    # --- structure ---------------------------------------------------------------------------
    @property
    def motors(self) -> tuple[str, ...]:
        """Motor names: ('A', 'B') for direct drive, ('A', 'B', 'C') with the third motor."""
        return ("A", "B") if self.distribution == "direct" else ("A", "B", "C")

    @property
    def n_motors(self) -> int:
        return len(self.motors)

    # --- dynamics ----------------------------------------------------------------------------
    def mass_matrix(self, q: Sequence[float]) -> np.ndarray:
        """M(q), kg·m² (2×2, symmetric)."""
        c = math.cos(q[1] - q[0])
        m12 = self.a12 * c
        return np.array([[self.a11, m12], [m12, self.a22]])

    def mass_matrix_derivative(self, q: Sequence[float], qd: Sequence[float]) -> np.ndarray:
        """dM/dt along (q, q̇), kg·m²/s."""
        d = -self.a12 * math.sin(q[1] - q[0]) * (qd[1] - qd[0])
        return np.array([[0.0, d], [d, 0.0]])

    def coriolis(self, q: Sequence[float], qd: Sequence[float]) -> np.ndarray:
        """V(q, q̇), N·m: the centrifugal/Coriolis torque vector."""
        bs = self.b * math.sin(q[1] - q[0])
        return np.array([-bs * qd[1] * qd[1], bs * qd[0] * qd[0]])

    def coriolis_matrix(self, q: Sequence[float], qd: Sequence[float]) -> np.ndarray:
        """C(q, q̇) with V = C q̇ (the Christoffel factorisation), N·m·s/rad."""
        bs = self.b * math.sin(q[1] - q[0])
        return np.array([[0.0, -bs * qd[1]], [bs * qd[0], 0.0]])

    def gravity(self, q: Sequence[float]) -> np.ndarray:
        """G(q), N·m."""
        g = self.gravity_nm
        return np.array([g * math.cos(q[0]), g * math.cos(q[1])])

    def friction(self, qd: Sequence[float]) -> np.ndarray:
        """F(q̇) = f sgn(q̇) + b_v q̇, N·m (sgn 0 = 0)."""
        f, v = self.coulomb_nm, self.viscous_nms
        return np.array([f[0] * _sgn(qd[0]) + v[0] * qd[0], f[1] * _sgn(qd[1]) + v[1] * qd[1]])

    def inverse_dynamics(self, q: Sequence[float], qd: Sequence[float], qdd: Sequence[float]) -> np.ndarray:
        """τ = M q̈ + V + G + F for generalised coordinates, N·m."""
        return self.mass_matrix(q) @ np.asarray(qdd, float) + self.coriolis(q, qd) + self.gravity(q) + self.friction(qd)

    def forward_dynamics(self, q: Sequence[float], qd: Sequence[float], tau: Sequence[float]) -> np.ndarray:
        """q̈ = M⁻¹ (τ − V − G − F), rad/s²."""
        rhs = np.asarray(tau, float) - self.coriolis(q, qd) - self.gravity(q) - self.friction(qd)
        return solve2(self.mass_matrix(q), rhs)

    def kinetic_energy(self, q: Sequence[float], qd: Sequence[float]) -> float:
        """½ q̇ᵀ M q̇, J."""
        qd = np.asarray(qd, float)
        return 0.5 * float(qd @ self.mass_matrix(q) @ qd)

    def potential_energy(self, q: Sequence[float]) -> float:
        """U with G = ∂U/∂q (zero for a horizontal robot), J."""
        return self.gravity_nm * (math.sin(q[0]) + math.sin(q[1]))

    # --- torque distribution (docs/domain/robots.md#torque-distribution) -------------------------------------
    def motor_torques(self, tau: Sequence[float]) -> np.ndarray:
        """Split generalised torques (τ1, τ2) into motor torques (A, B[, C]), N·m.

        Redundant parallel: minimum-norm split of τ1 = τA + τC, τ2 = τB − τC.
        Serial: τA = τB = (τ1 + τ3)/2, τC = τ3.  Motor C's torque is multiplied by
        ``motor_c_sign`` (−1 for a motor wired the other way).
        """
        return np.array(self.motor_torques_scalar(float(tau[0]), float(tau[1])))

    def motor_torques_scalar(self, t1: float, t2: float) -> tuple[float, ...]:
        """:meth:`motor_torques` on two floats, as a tuple of 2 or 3 floats, N·m (the per-cycle form)."""
        if self.distribution == "direct":
            return t1, t2
        if self.distribution == "redundant":
            a, b_, c = (2 * t1 + t2) / 3.0, (t1 + 2 * t2) / 3.0, (t1 - t2) / 3.0
        else:
            a = b_ = 0.5 * (t1 + t2)
            c = t2
        return a, b_, self.motor_c_sign * c

    def generalized_torques(self, motor: Sequence[float]) -> np.ndarray:
        """Generalised torques produced by motor torques (A, B[, C]): the inverse map, N·m."""
        if self.distribution == "direct":
            return np.array([float(motor[0]), float(motor[1])])
        a, b_, c = float(motor[0]), float(motor[1]), self.motor_c_sign * float(motor[2])
        if self.distribution == "redundant":
            return np.array([a + c, b_ - c])
        return np.array([a + b_ - c, c])

    # --- kinematics (docs/domain/robots.md#geometry-and-kinematics, docs/domain/robots.md#singularities) -------------
    def tip_position(self, q: Sequence[float]) -> np.ndarray:
        """End-effector position P, m."""
        r = self.reach_m
        return np.array([r * (math.cos(q[0]) + math.cos(q[1])), r * (math.sin(q[0]) + math.sin(q[1]))])

    def jacobian(self, q: Sequence[float]) -> np.ndarray:
        """dP/dq, m/rad."""
        r = self.reach_m
        return np.array([[-r * math.sin(q[0]), -r * math.sin(q[1])], [r * math.cos(q[0]), r * math.cos(q[1])]])

    def singularity_measure(self, q: Sequence[float]) -> float:
        """|sin(q2 − q1)|: 1 farthest from, 0 at the singularity of this mode's coordinates.

        Parallel modes: the parallel singularity θ2 − θ1 = kπ.  Serial mode (q2 = θ3): the
        serial arm's own singularity θ3 − θ1 = kπ (the parallel one is where it lives).
        """
        return abs(math.sin(q[1] - q[0]))

    # --- many points at once (screening a whole reference before it runs) ----------------------
    def singularity_measure_many(self, q: np.ndarray) -> np.ndarray:
        """:meth:`singularity_measure` at N points: ``q`` (N, 2) rad, returns (N,). numpy's sine may
        differ from ``math.sin`` in the last bits: a screen, not the decision."""
        return np.abs(np.sin(q[:, 1] - q[:, 0]))

    def motor_torques_many(self, q: np.ndarray, qd: np.ndarray, qdd: np.ndarray) -> np.ndarray:
        """``motor_torques(inverse_dynamics(q, q̇, q̈))`` at N points: (N, 2) arrays in rad, rad/s,
        rad/s²; returns (N, n_motors) N·m, the same formula term by term (numpy's cos/sin may differ
        from ``math``'s in the last bits: a screen, not the decision)."""
        d = q[:, 1] - q[:, 0]
        m12 = self.a12 * np.cos(d)
        bs = self.b * np.sin(d)
        g, f, v = self.gravity_nm, self.coulomb_nm, self.viscous_nms
        t1 = self.a11 * qdd[:, 0] + m12 * qdd[:, 1] - bs * qd[:, 1] * qd[:, 1] + g * np.cos(q[:, 0])
        t2 = m12 * qdd[:, 0] + self.a22 * qdd[:, 1] + bs * qd[:, 0] * qd[:, 0] + g * np.cos(q[:, 1])
        t1 = t1 + f[0] * np.sign(qd[:, 0]) + v[0] * qd[:, 0]
        t2 = t2 + f[1] * np.sign(qd[:, 1]) + v[1] * qd[:, 1]
        # motor_torques_scalar's split is plain arithmetic: it works on arrays alike
        return np.stack(self.motor_torques_scalar(t1, t2), axis=1)  # type: ignore[arg-type]

    def max_reach_m(self) -> float:
        """Largest tip distance from the base, m (the fully extended singularity)."""
        return 2.0 * self.reach_m

    def inverse_kinematics(self, tip: Sequence[float], branch: Literal["+", "-"] = "+") -> np.ndarray:
        """Joint angles reaching tip (x, y) m on the assembly branch, rad (docs/domain/robots.md#geometry-and-kinematics).

        Branch '+' gives q2 − q1 ∈ [0, π), '−' gives q2 − q1 ∈ (−π, 0]; φ = atan2(y, x) ∈ (−π, π].
        Raises ModelError for a tip outside the workspace (|tip| > max_reach_m()) or at the
        base (the folded singularity, direction undefined).
        """
        if branch not in ("+", "-"):
            raise ModelError(f"branch must be '+' or '-', got {branch!r}")
        x, y = _pair(tip, "tip")
        if not (math.isfinite(x) and math.isfinite(y)):
            raise ModelError(f"tip ({x!r}, {y!r}) m is not a finite position")
        r = math.hypot(x, y)
        reach = self.max_reach_m()
        if r > reach * (1.0 + _REACH_ROUNDING):
            raise ModelError(f"tip ({x:g}, {y:g}) m is outside the workspace: |tip| = {r:g} m > reach {reach:g} m")
        if r == 0.0:
            raise ModelError("tip (0, 0) is the folded singularity: its direction is undefined")
        phi = math.atan2(y, x)
        delta = 2.0 * math.acos(min(1.0, r / reach))
        if branch == "-":
            delta = -delta
        return np.array([phi - delta / 2.0, phi + delta / 2.0])

    # --- derived models ----------------------------------------------------------------------
    def with_tip_payload(self, payload_kg: float) -> "RobotModel":
        """The model with a point mass added at the tip P (exact for every variant), new object."""
        _non_negative(payload_kg, "payload_kg")
        if payload_kg == 0.0:
            return self
        k = payload_kg * self.reach_m**2
        g = self.gravity_nm + (payload_kg * GRAVITY_M_S2 * self.reach_m if self.vertical else 0.0)
        return replace(self, a11=self.a11 + k, a22=self.a22 + k, a12=self.a12 + k, b=self.b + k, gravity_nm=g)

    def with_rotor_inertia(self, j1_kgm2: float, j2_kgm2: float) -> "RobotModel":
        """Add motor rotor inertias on the two coordinate axes (direct drive), new object."""
        return replace(self, a11=self.a11 + j1_kgm2, a22=self.a22 + j2_kgm2)

    def without_friction(self) -> "RobotModel":
        return replace(self, coulomb_nm=(0.0, 0.0), viscous_nms=(0.0, 0.0))


def solve2(m: np.ndarray, rhs: np.ndarray) -> np.ndarray:
    """Solve a 2×2 linear system by Cramer's rule (faster than numpy.linalg for 2×2)."""
    det = m[0, 0] * m[1, 1] - m[0, 1] * m[1, 0]
    return np.array([(m[1, 1] * rhs[0] - m[0, 1] * rhs[1]) / det, (m[0, 0] * rhs[1] - m[1, 0] * rhs[0]) / det])


# --- constructors ------------------------------------------------------------------------------


def multicell_coefficients(junctions: int, balanced: bool = False) -> tuple[float, float]:
    """(ξ, ψ) of docs/domain/robots.md#horizontal-plane for n junctions, or (ξ̃, ψ̃) for the statically balanced robot."""
    n = junctions
    if balanced:
        return 8 * n**3 + 36 * n**2 + 50 * n + 20, 16 * n**3 + 72 * n**2 + 92 * n + 24
    return 8 * n**3 + 24 * n**2 + 26 * n + 10, 16 * n**3 + 48 * n**2 + 44 * n + 12


def balancing_mass_kg(junctions: int, mass_kg: float) -> float:
    """Counter mass Mc = 2 m n (n + 2) that cancels gravity for every configuration, kg."""
    return 2.0 * mass_kg * junctions * (junctions + 2)


def multicell(
    cells: int = 2,
    mass_kg: float = RIG_LINK_MASS_KG,
    half_length_m: float = RIG_HALF_LENGTH_M,
    orientation: Literal["horizontal", "vertical"] | None = None,
    balanced: bool = False,
    payload_kg: float = 0.0,
) -> RobotModel:
    """Multi-cell manipulator of ``cells`` cells (n = cells − 1 junctions), docs/domain/robots.md#multi-cell-manipulator.

    ``mass_kg`` is the normal link mass m (cross-links 2m), ``half_length_m`` the half-length L
    of a normal link (cross-links are 4L long), ``payload_kg`` a point mass at the tip.
    ``orientation`` defaults to vertical for the statically balanced robot (it exists to move in
    the vertical plane), horizontal otherwise.  ``balanced`` adds the counter-cell and counter
    mass Mc = 2 m n (n + 2): no gravity term, (ξ̃, ψ̃) in place of (ξ, ψ); a tip payload is not
    balanced and keeps its own gravity term.
    """
    if isinstance(cells, bool) or int(cells) != cells or cells < 1:
        raise ModelError(f"cells must be an integer >= 1, got {cells!r}")
    if orientation is None:
        orientation = "vertical" if balanced else "horizontal"
    if orientation not in ("horizontal", "vertical"):
        raise ModelError(f"orientation must be 'horizontal' or 'vertical', got {orientation!r}")
    mass_kg = _positive(mass_kg, "mass_kg")
    half_length_m = _positive(half_length_m, "half_length_m")
    n = int(cells) - 1
    j = mass_kg * half_length_m**2 / 3.0
    xi, psi = multicell_coefficients(n, balanced)
    g = 0.0
    if orientation == "vertical" and not balanced:
        g = mass_kg * GRAVITY_M_S2 * half_length_m * 4.0 * (n + 1) ** 2
    desc = f"{cells}-cell multi-cell, {orientation}" + (", statically balanced" if balanced else "")
    model = RobotModel(
        kind="multicell",
        a11=2 * xi * j,
        a22=2 * xi * j,
        a12=psi * j,
        b=psi * j,
        gravity_nm=g,
        vertical=orientation == "vertical",
        half_length_m=half_length_m,
        reach_m=2.0 * half_length_m * (n + 1),
        description=desc,
    )
    return model.with_tip_payload(payload_kg)


def sepa(
    mode: Literal["normal", "redundant", "serial"],
    mass_kg: float = SEPA_LINK_MASS_KG,
    half_length_m: float = SEPA_HALF_LENGTH_M,
    motor_mass_kg: float = SEPA_MOTOR_MASS_KG,
    payload_kg: float = 0.0,
    motor_c_sign: float = 1.0,
) -> RobotModel:
    """SEPA robot in one of its three modes, docs/domain/robots.md#sepa-robot (motor C of mass m_m at joint C).

    ``mass_kg`` is the link mass m, ``half_length_m`` the half-length L (links 2L long),
    ``payload_kg`` a point mass at P.  In normal mode ``motor_mass_kg`` is motor C's mass riding
    on the arm (0 when removed); in serial mode joint C coincides with D, on the first link pair.
    ``motor_c_sign`` is +1 when a positive motor-C command drives θ1 − θ2 (serial: θ3 − θ1) up.
    """
    m, L = _positive(mass_kg, "mass_kg"), _positive(half_length_m, "half_length_m")
    mm, ml = _non_negative(motor_mass_kg, "motor_mass_kg"), _non_negative(payload_kg, "payload_kg")
    motor_c_sign = _unit_sign(motor_c_sign, "motor_c_sign")
    j = m * L * L / 3.0
    if mode in ("normal", "redundant"):
        xi1 = 10 * j + 2 * ml * L * L
        xi2 = xi1 + 2 * mm * L * L
        xi3 = 12 * j + 4 * ml * L * L
        return RobotModel(
            kind=f"sepa-{mode}",
            a11=2 * xi1,
            a22=2 * xi2,
            a12=xi3,
            b=xi3,
            half_length_m=L,
            reach_m=2 * L,
            distribution="direct" if mode == "normal" else "redundant",
            motor_c_sign=motor_c_sign,
            description=f"SEPA {mode} parallel mode",
        )
    if mode == "serial":
        lam1 = 16 * j + 2 * (ml + mm) * L * L
        lam2 = 4 * j + 2 * ml * L * L
        lam3 = 12 * j + 4 * ml * L * L
        return RobotModel(
            kind="sepa-serial",
            a11=2 * lam1,
            a22=2 * lam2,
            a12=lam3,
            b=lam3,
            half_length_m=L,
            reach_m=2 * L,
            distribution="serial",
            motor_c_sign=motor_c_sign,
            coordinates=("theta1", "theta3"),
            description="SEPA serial mode (second coordinate is theta3)",
        )
    raise ModelError(f"unknown SEPA mode {mode!r}: expected normal, redundant or serial")


def rig(
    j_kgm2: float = RIG_J_KGM2,
    inertia_coeff: float = RIG_INERTIA_COEFF,
    coupling_coeff: float = RIG_COUPLING_COEFF,
    coulomb_nm: Sequence[float] = RIG_COULOMB_NM,
    viscous_nms: Sequence[float] = RIG_VISCOUS_NMS,
    half_length_m: float = RIG_HALF_LENGTH_M,
) -> RobotModel:
    """The two-cell experimental rig's refined model with its identified friction, docs/domain/robots.md#two-cell-rig.

    ``j_kgm2`` is the J of the coefficient form (kg·m²), the coefficients dimensionless,
    ``coulomb_nm`` (N·m) and ``viscous_nms`` (N·m·s/rad) per joint, index 1 the "up" chain.
    """
    j_kgm2 = _positive(j_kgm2, "j_kgm2")
    half_length_m = _positive(half_length_m, "half_length_m")
    coulomb = _pair(coulomb_nm, "coulomb_nm")
    viscous = _pair(viscous_nms, "viscous_nms")
    for value, what in (
        (coulomb[0], "coulomb_nm[0]"),
        (coulomb[1], "coulomb_nm[1]"),
        (viscous[0], "viscous_nms[0]"),
        (viscous[1], "viscous_nms[1]"),
    ):
        _non_negative(value, what)
    return RobotModel(
        kind="rig",
        a11=inertia_coeff * j_kgm2,
        a22=inertia_coeff * j_kgm2,
        a12=coupling_coeff * j_kgm2,
        b=coupling_coeff * j_kgm2,
        coulomb_nm=coulomb,
        viscous_nms=viscous,
        half_length_m=half_length_m,
        reach_m=4.0 * half_length_m,
        description="two-cell experimental rig (refined model)",
    )


# --- validated parameters --------------------------------------------------------------------

_NonNegative = Annotated[float, Field(ge=0)]


#: The RobotParams fields that describe the physical robot, and the kinds each applies to.
PHYSICAL_FIELDS_BY_KIND: dict[str, frozenset[str]] = {
    "multicell": frozenset({"cells", "orientation", "balanced", "mass_kg", "half_length_m", "payload_kg"}),
    "sepa-normal": frozenset({"mass_kg", "half_length_m", "payload_kg", "motor_mass_kg", "motor_c_sign"}),
    "sepa-redundant": frozenset({"mass_kg", "half_length_m", "payload_kg", "motor_mass_kg", "motor_c_sign"}),
    "sepa-serial": frozenset({"mass_kg", "half_length_m", "payload_kg", "motor_mass_kg", "motor_c_sign"}),
    "rig": frozenset(),
}
_PHYSICAL_FIELDS = frozenset().union(*PHYSICAL_FIELDS_BY_KIND.values())


class RobotParams(BaseModel):
    """Physical description of a robot (config section ``[robot]``, or a physical-form estimate).

    Only the fields that apply to ``kind`` are used; the rest are refused when set (a value
    that would be silently ignored is a configuration error).  Such a refusal is a
    ``ValidationError`` whose error has type ``"not_applicable"`` and ``ctx["field"]`` naming the
    field, so a front end can name its own spelling of it.

    Defaults: multicell one cell with the rig's link mass 0.1467 kg and half-length
    sqrt(3J/m) ≈ 0.0904 m; SEPA the design study's m = 0.25 kg, L = 0.125 m, m_m = 0.44 kg,
    except sepa-normal whose motor C is removed (m_m = 0) as in the payload study; rig its fixed
    refined model (no physical field may be set).
    """

    model_config = ConfigDict(extra="forbid", frozen=True, allow_inf_nan=False)

    kind: Literal["multicell", "sepa-normal", "sepa-redundant", "sepa-serial", "rig"] = Field(
        "rig", description="robot variant; the same names as `sepa model torque --robot`"
    )
    cells: int | None = Field(
        None, ge=1, le=50, description="multicell: number of cells (junctions n = cells − 1); default 1"
    )
    orientation: Literal["horizontal", "vertical"] | None = Field(
        None, description="multicell: plane of motion; default horizontal (vertical when balanced)"
    )
    balanced: bool | None = Field(None, description="multicell: statically balanced (counter mass Mc = 2 m n (n+2))")
    # the ranges span every planar arm a desk or a lab floor holds; beyond them the models lose precision
    mass_kg: float | None = Field(None, ge=1e-3, le=1e3, description="link mass m, kg, 0.001…1000")
    half_length_m: float | None = Field(
        None, ge=1e-3, le=10.0, description="link half-length L, m (links are 2L long), 0.001…10"
    )
    payload_kg: float | None = Field(None, ge=0, le=1e3, description="point payload at the tip, kg, 0…1000")
    motor_mass_kg: float | None = Field(None, ge=0, le=1e3, description="SEPA: mass of motor C at joint C, kg, 0…1000")
    motor_c_sign: Literal[1, -1] = Field(
        1, description="SEPA: +1 if positive τC drives θ1 − θ2 up (docs/domain/robots.md#sign-of-motor-c)"
    )

    @model_validator(mode="after")
    def _fields_apply_to_kind(self) -> "RobotParams":
        allowed = PHYSICAL_FIELDS_BY_KIND[self.kind]
        for name in sorted(_PHYSICAL_FIELDS - allowed):
            # motor_c_sign always has a value; only the non-default one would be silently ignored
            is_set = self.motor_c_sign != 1 if name == "motor_c_sign" else getattr(self, name) is not None
            if is_set:
                why = "its model is fixed coefficients" if self.kind == "rig" else "it does not apply"
                raise PydanticCustomError(
                    "not_applicable",
                    "{field} cannot be set for robot kind '{kind}': {why}",
                    {"field": name, "kind": self.kind, "why": why},
                )
        return self

    def resolved(self) -> "RobotParams":
        """These parameters with every applicable unset field given its default (new object)."""
        if self.kind == "rig":
            return self
        if self.kind == "multicell":
            balanced = bool(self.balanced)
            values = dict(
                cells=self.cells if self.cells is not None else 1,
                orientation=self.orientation or ("vertical" if balanced else "horizontal"),
                balanced=balanced,
                mass_kg=self.mass_kg if self.mass_kg is not None else RIG_LINK_MASS_KG,
                half_length_m=self.half_length_m if self.half_length_m is not None else RIG_HALF_LENGTH_M,
                payload_kg=self.payload_kg if self.payload_kg is not None else 0.0,
            )
        else:
            default_mm = 0.0 if self.kind == "sepa-normal" else SEPA_MOTOR_MASS_KG  # normal: motor C removed
            values = dict(
                mass_kg=self.mass_kg if self.mass_kg is not None else SEPA_LINK_MASS_KG,
                half_length_m=self.half_length_m if self.half_length_m is not None else SEPA_HALF_LENGTH_M,
                payload_kg=self.payload_kg if self.payload_kg is not None else 0.0,
                motor_mass_kg=self.motor_mass_kg if self.motor_mass_kg is not None else default_mm,
                motor_c_sign=self.motor_c_sign,
            )
        return RobotParams(kind=self.kind, **values)

    def build(self) -> RobotModel:
        """A new model object from these parameters (each call gives a new, independent object)."""
        if self.kind == "rig":
            return rig()
        p = self.resolved()
        if p.kind == "multicell":
            return multicell(
                cells=p.cells,
                mass_kg=p.mass_kg,
                half_length_m=p.half_length_m,  # type: ignore[arg-type]
                orientation=p.orientation,
                balanced=bool(p.balanced),
                payload_kg=p.payload_kg,  # type: ignore[arg-type]
            )
        return sepa(
            p.kind.removeprefix("sepa-"),  # type: ignore[arg-type]
            mass_kg=p.mass_kg,
            half_length_m=p.half_length_m,  # type: ignore[arg-type]
            motor_mass_kg=p.motor_mass_kg,
            payload_kg=p.payload_kg,  # type: ignore[arg-type]
            motor_c_sign=float(p.motor_c_sign),
        )


class CoefficientModelParams(BaseModel):
    """A model estimate given directly in the coefficient form of docs/domain/robots.md#the-common-form-of-every-model.

    ``τ = [[a11, a12 c], [a12 c, a22]] q̈ + b s [−q̇2², q̇1²] + g_nm [cos q1, cos q2] + f sgn q̇ + b_v q̇``.
    """

    model_config = ConfigDict(extra="forbid", frozen=True, allow_inf_nan=False)

    a11: float = Field(gt=0, description="M11, kg·m²")
    a22: float = Field(gt=0, description="M22, kg·m²")
    a12: float = Field(description="coupling inertia (M12 = a12 cos(q2 − q1)), kg·m²")
    b: float | None = Field(None, description="Coriolis coefficient, kg·m²; default a12")
    gravity_nm: float = Field(0.0, description="gravity coefficient g_nm, N·m")
    coulomb_nm: tuple[_NonNegative, _NonNegative] = Field((0.0, 0.0), description="Coulomb friction per joint, N·m")
    viscous_nms: tuple[_NonNegative, _NonNegative] = Field(
        (0.0, 0.0), description="viscous friction per joint, N·m·s/rad"
    )

    @model_validator(mode="after")
    def _positive_definite(self) -> "CoefficientModelParams":
        if self.a11 * self.a22 - self.a12**2 <= 0:
            raise ValueError(
                f"a11·a22 must exceed a12² for a positive-definite inertia (a11={self.a11}, a22={self.a22}, a12={self.a12})"
            )
        return self

    def build(self, like: RobotModel) -> RobotModel:
        """The estimate as a model with ``like``'s kinematics and torque distribution, new object."""
        return replace(
            like,
            kind=f"{like.kind} (coefficient estimate)",
            a11=self.a11,
            a22=self.a22,
            a12=self.a12,
            b=self.a12 if self.b is None else self.b,
            gravity_nm=self.gravity_nm,
            coulomb_nm=self.coulomb_nm,
            viscous_nms=self.viscous_nms,
            description="coefficient-form estimate",
        )
