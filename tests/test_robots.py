"""Tests of sepa.robots against docs/domain/robots.md and against physics.

Two kinds of check:

* the source's equations written out again here, independently of the library, and compared at
  random states (seeded);
* physics that must hold whatever the formulas say: the kinetic and potential energy of the
  mechanism built link by link from the geometry of docs/domain/robots.md#geometry-and-kinematics (every link a uniform rod
  between two pins), passivity, energy conservation of an unforced frictionless simulation,
  and the algebra of the torque splits and kinematics.
"""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest
from pydantic import ValidationError

from sepa import robots
from sepa.robots import CoefficientModelParams, ModelError, RobotParams

G = 9.81  # m/s², the source's gravity
RNG_SEED = 20240611


def rng():
    return np.random.default_rng(RNG_SEED)


def random_states(count, rate_scale=3.0, acc_scale=10.0, seed=RNG_SEED):
    """(q, q̇, q̈) triples: angles anywhere on the circle, rates and accelerations of both signs."""
    g = np.random.default_rng(seed)
    for _ in range(count):
        yield (
            g.uniform(-math.pi, math.pi, 2),
            g.uniform(-rate_scale, rate_scale, 2),
            g.uniform(-acc_scale, acc_scale, 2),
        )


# ================================================================================================
# The source's equations, written out independently (docs/domain/robots.md)
# ================================================================================================


def spec_xi_psi(n):
    return 8 * n**3 + 24 * n**2 + 26 * n + 10, 16 * n**3 + 48 * n**2 + 44 * n + 12


def spec_xi_psi_balanced(n):
    return 8 * n**3 + 36 * n**2 + 50 * n + 20, 16 * n**3 + 72 * n**2 + 92 * n + 24


def spec_multicell_tau(n, m, L, q, qd, qdd, vertical=False, balanced=False):
    """docs/domain/robots.md#horizontal-plane: τ1 = J (2ξ θ̈1 + ψ c θ̈2 − ψ s θ̇2²) (+ m g L φg cos θ1 when vertical)."""
    J = m * L * L / 3.0
    xi, psi = spec_xi_psi_balanced(n) if balanced else spec_xi_psi(n)
    c, s = math.cos(q[1] - q[0]), math.sin(q[1] - q[0])
    t1 = J * (2 * xi * qdd[0] + psi * c * qdd[1] - psi * s * qd[1] ** 2)
    t2 = J * (2 * xi * qdd[1] + psi * c * qdd[0] + psi * s * qd[0] ** 2)
    if vertical and not balanced:
        phig = 4 * n**2 + 8 * n + 4
        t1 += m * G * L * phig * math.cos(q[0])
        t2 += m * G * L * phig * math.cos(q[1])
    return np.array([t1, t2])


def spec_sepa_parallel_tau(m, L, mm, ml, q, qd, qdd):
    """docs/domain/robots.md#normal-parallel-mode normal/redundant parallel: generalised (τ1, τ2) = (τA[+τC], τB[−τC])."""
    J = m * L * L / 3.0
    xi1 = 10 * J + 2 * ml * L**2
    xi2 = xi1 + 2 * mm * L**2
    xi3 = 12 * J + 4 * ml * L**2
    c, s = math.cos(q[1] - q[0]), math.sin(q[1] - q[0])
    tA = 2 * xi1 * qdd[0] + xi3 * c * qdd[1] - xi3 * s * qd[1] ** 2
    tB = 2 * xi2 * qdd[1] + xi3 * c * qdd[0] + xi3 * s * qd[0] ** 2
    return np.array([tA, tB])


def spec_sepa_serial_tau(m, L, mm, ml, q, qd, qdd):
    """docs/domain/robots.md#serial-mode, q = (θ1, θ3)."""
    J = m * L * L / 3.0
    l1 = 16 * J + 2 * (ml + mm) * L**2
    l2 = 4 * J + 2 * ml * L**2
    l3 = 12 * J + 4 * ml * L**2
    c, s = math.cos(q[1] - q[0]), math.sin(q[1] - q[0])
    t1 = 2 * l1 * qdd[0] + l3 * c * qdd[1] - l3 * s * qd[1] ** 2
    t3 = l3 * c * qdd[0] + 2 * l2 * qdd[1] + l3 * s * qd[0] ** 2
    return np.array([t1, t3])


def spec_rig_tau(q, qd, qdd, f=(0.09, 0.10), b=(0.01, 0.01)):
    """docs/domain/robots.md#two-cell-rig refined rig model with friction (docs/domain/rig.md#friction values)."""
    J = 4e-4
    c, s = math.cos(q[1] - q[0]), math.sin(q[1] - q[0])
    sg = lambda x: math.copysign(1.0, x) if x != 0 else 0.0  # noqa: E731
    t1 = J * (162 * qdd[0] + 142 * c * qdd[1] - 142 * s * qd[1] ** 2) + f[0] * sg(qd[0]) + b[0] * qd[0]
    t2 = J * (162 * qdd[1] + 142 * c * qdd[0] + 142 * s * qd[0] ** 2) + f[1] * sg(qd[1]) + b[1] * qd[1]
    return np.array([t1, t2])


# ================================================================================================
# An independent link-by-link mechanism (docs/domain/robots.md#geometry-and-kinematics geometry)
# ================================================================================================
# A pin's position is L (k1 u(q1) + k2 u(q2)) with integer (k1, k2) and u(θ) = (cos θ, sin θ):
# every link is parallel to an input link, so every pin is such a combination.  A link is a
# uniform rod between two pins (mass, centroidal inertia mass·length²/12); a point mass sits
# on a pin.  Velocities are the time derivatives of those positions; a rod's angular velocity
# is (d × ḋ)/|d|² for its pin-to-pin vector d -- nothing here uses the library's coefficients.


def _u(t):
    return np.array([math.cos(t), math.sin(t)])


def _u_perp(t):
    return np.array([-math.sin(t), math.cos(t)])


class Mechanism:
    def __init__(self, L):
        self.L = L
        self.rods = []  # (pin_a, pin_b, mass, nominal length)
        self.points = []  # (pin, mass)

    def rod(self, a, b, mass, length):
        self.rods.append((a, b, mass, length))

    def point(self, pin, mass):
        self.points.append((pin, mass))

    def pos(self, pin, q):
        return self.L * (pin[0] * _u(q[0]) + pin[1] * _u(q[1]))

    def vel(self, pin, q, qd):
        return self.L * (pin[0] * qd[0] * _u_perp(q[0]) + pin[1] * qd[1] * _u_perp(q[1]))

    def kinetic_energy(self, q, qd):
        T = 0.0
        for a, b, mass, length in self.rods:
            vc = 0.5 * (self.vel(a, q, qd) + self.vel(b, q, qd))
            d = self.pos(b, q) - self.pos(a, q)
            dd = self.vel(b, q, qd) - self.vel(a, q, qd)
            omega = (d[0] * dd[1] - d[1] * dd[0]) / (d @ d)
            inertia = mass * length**2 / 12.0
            T += 0.5 * mass * (vc @ vc) + 0.5 * inertia * omega**2
        for pin, mass in self.points:
            v = self.vel(pin, q, qd)
            T += 0.5 * mass * (v @ v)
        return T

    def potential_energy(self, q):
        """Σ m g z of every centre of mass, with z the second plane coordinate (vertical plane)."""
        U = 0.0
        for a, b, mass, _ in self.rods:
            U += mass * G * 0.5 * (self.pos(a, q)[1] + self.pos(b, q)[1])
        for pin, mass in self.points:
            U += mass * G * self.pos(pin, q)[1]
        return U


def multicell_mechanism(n, m, L, payload=0.0, counter_mass=None):
    """n junctions: 4 normal links (m, 2L) and 2n cross-links (2m, 4L) pinned at their centres.

    ``counter_mass`` adds the balancing counter-cell (four links m, 2L, the main cell mirrored
    through the base) and the point mass Mc at its far corner Q = −2L(u1 + u2).
    """
    mech = Mechanism(L)
    mech.rod((0, 0), (2, 0), m, 2 * L)  # AD: input link at θ1
    mech.rod((0, 0), (0, 2), m, 2 * L)  # BC: input link at θ2
    for k in range(1, n + 1):  # junction k at 2Lk (u1 + u2)
        mech.rod((2 * k - 2, 2 * k), (2 * k + 2, 2 * k), 2 * m, 4 * L)  # cross-link ∥ θ1
        mech.rod((2 * k, 2 * k - 2), (2 * k, 2 * k + 2), 2 * m, 4 * L)  # cross-link ∥ θ2
    tip = (2 * n + 2, 2 * n + 2)
    mech.rod((2 * n + 2, 2 * n), tip, m, 2 * L)  # end link ∥ θ2
    mech.rod((2 * n, 2 * n + 2), tip, m, 2 * L)  # end link ∥ θ1
    if payload:
        mech.point(tip, payload)
    if counter_mass is not None:
        mech.rod((0, 0), (-2, 0), m, 2 * L)  # OA: AD continued backwards through the base
        mech.rod((0, 0), (0, -2), m, 2 * L)  # OB
        mech.rod((-2, 0), (-2, -2), m, 2 * L)  # AQ
        mech.rod((0, -2), (-2, -2), m, 2 * L)  # BQ
        mech.point((-2, -2), counter_mass)  # Mc at Q
    return mech


def sepa_parallel_mechanism(m, L, motor_mass, payload):
    """One cell, motor C a point mass at joint C (tip of BC), payload at P."""
    mech = Mechanism(L)
    mech.rod((0, 0), (2, 0), m, 2 * L)  # AD
    mech.rod((0, 0), (0, 2), m, 2 * L)  # BC
    mech.rod((2, 0), (2, 2), m, 2 * L)  # DP ∥ BC
    mech.rod((0, 2), (2, 2), m, 2 * L)  # CP ∥ AD
    mech.point((0, 2), motor_mass)
    mech.point((2, 2), payload)
    return mech


def sepa_serial_mechanism(m, L, motor_mass, payload):
    """Serial mode, coordinates (θ1, θ3): AD and BC together at θ1, DP and CP together at θ3
    about C = D; motor C a point mass at that joint, payload at P."""
    mech = Mechanism(L)
    for _ in range(2):
        mech.rod((0, 0), (2, 0), m, 2 * L)  # AD, BC
        mech.rod((2, 0), (2, 2), m, 2 * L)  # DP, CP
    mech.point((2, 0), motor_mass)
    mech.point((2, 2), payload)
    return mech


# ================================================================================================
# Models under test
# ================================================================================================


def all_models():
    """(label, model) for every variant, with and without payload / motor mass."""
    out = [("rig", robots.rig()), ("rig frictionless", robots.rig().without_friction())]
    for cells in (1, 2, 3, 5):
        out.append((f"multicell {cells} horizontal", robots.multicell(cells=cells, mass_kg=0.3, half_length_m=0.2)))
        out.append(
            (f"multicell {cells} vertical", robots.multicell(cells=cells, orientation="vertical", payload_kg=0.4))
        )
        out.append((f"multicell {cells} balanced", robots.multicell(cells=cells, balanced=True)))
    for mode in ("normal", "redundant", "serial"):
        out.append((f"sepa {mode}", robots.sepa(mode)))
        out.append((f"sepa {mode} loaded", robots.sepa(mode, payload_kg=0.7, motor_mass_kg=0.3)))
        out.append((f"sepa {mode} motor -1", robots.sepa(mode, motor_c_sign=-1)))
    return out


MODELS = all_models()
MODEL_IDS = [label for label, _ in MODELS]
MODEL_LIST = [model for _, model in MODELS]


# ================================================================================================
# 1. The models reproduce the source's equations
# ================================================================================================


@pytest.mark.parametrize("n", [0, 1, 2, 4])
@pytest.mark.parametrize("orientation", ["horizontal", "vertical"])
def test_multicell_matches_spec_equations(n, orientation):
    m, L = 0.37, 0.21
    model = robots.multicell(cells=n + 1, mass_kg=m, half_length_m=L, orientation=orientation)
    for q, qd, qdd in random_states(25, seed=n):
        expected = spec_multicell_tau(n, m, L, q, qd, qdd, vertical=orientation == "vertical")
        np.testing.assert_allclose(model.inverse_dynamics(q, qd, qdd), expected, rtol=1e-12, atol=1e-12)


@pytest.mark.parametrize("n", [0, 1, 3])
def test_balanced_multicell_matches_spec_equations(n):
    m, L = 0.37, 0.21
    model = robots.multicell(cells=n + 1, mass_kg=m, half_length_m=L, balanced=True)
    assert model.vertical and model.gravity_nm == 0.0
    for q, qd, qdd in random_states(25, seed=10 + n):
        expected = spec_multicell_tau(n, m, L, q, qd, qdd, vertical=True, balanced=True)
        np.testing.assert_allclose(model.inverse_dynamics(q, qd, qdd), expected, rtol=1e-12, atol=1e-12)


@pytest.mark.parametrize("mode", ["normal", "redundant"])
@pytest.mark.parametrize("mm, ml", [(0.0, 0.0), (0.44, 0.0), (0.44, 0.8), (0.0, 1.5)])
def test_sepa_parallel_matches_spec_equations(mode, mm, ml):
    m, L = 0.25, 0.125
    model = robots.sepa(mode, mass_kg=m, half_length_m=L, motor_mass_kg=mm, payload_kg=ml)
    for q, qd, qdd in random_states(25, seed=int(100 * (mm + ml))):
        expected = spec_sepa_parallel_tau(m, L, mm, ml, q, qd, qdd)
        np.testing.assert_allclose(model.inverse_dynamics(q, qd, qdd), expected, rtol=1e-12, atol=1e-14)


@pytest.mark.parametrize("mm, ml", [(0.0, 0.0), (0.44, 0.0), (0.44, 0.8)])
def test_sepa_serial_matches_spec_equations(mm, ml):
    m, L = 0.25, 0.125
    model = robots.sepa("serial", mass_kg=m, half_length_m=L, motor_mass_kg=mm, payload_kg=ml)
    assert model.coordinates == ("theta1", "theta3")
    for q, qd, qdd in random_states(25, seed=7):
        expected = spec_sepa_serial_tau(m, L, mm, ml, q, qd, qdd)
        np.testing.assert_allclose(model.inverse_dynamics(q, qd, qdd), expected, rtol=1e-12, atol=1e-14)


def test_rig_matches_refined_model_with_friction():
    model = robots.rig()
    for q, qd, qdd in random_states(40, seed=3):
        np.testing.assert_allclose(model.inverse_dynamics(q, qd, qdd), spec_rig_tau(q, qd, qdd), rtol=1e-12, atol=1e-15)
    # standstill on one joint: no Coulomb term on that joint
    q, qdd = (0.4, 1.9), (1.0, -2.0)
    np.testing.assert_allclose(model.inverse_dynamics(q, (0.0, 0.5), qdd), spec_rig_tau(q, (0.0, 0.5), qdd), rtol=1e-12)


def test_rig_friction_values_and_zero_at_standstill():
    model = robots.rig()
    np.testing.assert_array_equal(model.friction((0.0, 0.0)), [0.0, 0.0])
    np.testing.assert_allclose(model.friction((2.0, -3.0)), [0.09 + 0.02, -0.10 - 0.03], rtol=1e-12)
    np.testing.assert_allclose(model.friction((-1e-9, 1e-9)), [-0.09, 0.10], atol=1e-10)
    for _, m in MODELS:
        np.testing.assert_array_equal(m.friction((0.0, 0.0)), [0.0, 0.0])


def test_table_of_robot_md_section_4():
    """m = 1 kg, L = 0.5 m, m_m = 0.5 kg, no payload: the derivation values 1.667 … 1.000."""

    def coeffs(model):
        a = model.mass_matrix((0.3, 0.3))  # c = 1
        b = model.coriolis((0.0, math.pi / 2), (1.0, 0.0))[1]  # s = 1, V2 = b q̇1²
        return a[0, 0], a[1, 1], a[0, 1], b

    normal = robots.sepa("normal", mass_kg=1.0, half_length_m=0.5, motor_mass_kg=0.0)
    redundant = robots.sepa("redundant", mass_kg=1.0, half_length_m=0.5, motor_mass_kg=0.5)
    serial = robots.sepa("serial", mass_kg=1.0, half_length_m=0.5, motor_mass_kg=0.5)
    tol = dict(abs=5e-4)
    a11, a22, a12, b = coeffs(normal)
    assert (a11, a22, a12, b) == (
        pytest.approx(1.667, **tol),
        pytest.approx(1.667, **tol),
        pytest.approx(1.000, **tol),
        pytest.approx(1.000, **tol),
    )
    a11, a22, a12, b = coeffs(redundant)
    assert (a11, a22, a12, b) == (
        pytest.approx(1.667, **tol),
        pytest.approx(2.167, **tol),
        pytest.approx(1.000, **tol),
        pytest.approx(1.000, **tol),
    )
    a11, a22, a12, b = coeffs(serial)
    assert (a11, a22, a12, b) == (
        pytest.approx(3.167, **tol),
        pytest.approx(0.667, **tol),
        pytest.approx(1.000, **tol),
        pytest.approx(1.000, **tol),
    )
    # exactly: 20J, 20J + 4 m_m L², 32J + 4 m_m L², 8J, 12J with J = 1/12
    assert serial.a22 == pytest.approx(8 / 12, rel=1e-12)
    assert redundant.a22 == pytest.approx(20 / 12 + 0.5, rel=1e-12)


def test_coefficients_n0_and_ideal_rig():
    assert robots.multicell_coefficients(0) == (10, 12)  # 2ξ = 20, ψ = 12
    xi, psi = robots.multicell_coefficients(1)
    assert (2 * xi, psi) == (136, 120)  # docs/domain/robots.md#two-cell-rig: ideal rig 2ξ = 136, ψ = 120
    for n in range(0, 8):
        assert robots.multicell_coefficients(n) == spec_xi_psi(n)
        assert robots.multicell_coefficients(n, balanced=True) == spec_xi_psi_balanced(n)
    m, L = 0.5, 0.3
    J = m * L * L / 3
    one_cell = robots.multicell(cells=1, mass_kg=m, half_length_m=L)
    assert one_cell.a11 / J == pytest.approx(20) and one_cell.a12 / J == pytest.approx(12)


def test_balancing_mass():
    for n in range(0, 6):
        assert robots.balancing_mass_kg(n, 0.3) == pytest.approx(2 * 0.3 * n * (n + 2))


def test_rig_half_length_follows_from_mass_and_inertia():
    L = robots.RIG_HALF_LENGTH_M
    assert robots.RIG_LINK_MASS_KG * L * L / 3 == pytest.approx(4e-4, rel=1e-12)
    assert L == pytest.approx(0.090, abs=5e-4)
    assert robots.rig().reach_m == pytest.approx(4 * L)  # n = 1: 2L(n+1)


# ================================================================================================
# 2. Physics: energy from the mechanism built link by link
# ================================================================================================


@pytest.mark.parametrize("n", [0, 1, 2])
def test_multicell_geometry_is_a_consistent_lazy_tongs(n):
    """The independent mechanism is rigid and its tip and junctions are where docs/domain/robots.md#geometry-and-kinematics says."""
    L = 0.17
    mech = multicell_mechanism(n, 1.0, L)
    model = robots.multicell(cells=n + 1, half_length_m=L)
    for q, _, _ in random_states(10, seed=n):
        for a, b, _, length in mech.rods:
            assert np.linalg.norm(mech.pos(b, q) - mech.pos(a, q)) == pytest.approx(length, rel=1e-12)
        np.testing.assert_allclose(mech.pos((2 * n + 2, 2 * n + 2), q), model.tip_position(q), rtol=1e-12, atol=1e-15)
        s = _u(q[0]) + _u(q[1])
        for k in range(1, n + 1):  # cross-links pinned at their centres, at k 2L (u1 + u2)
            for a, b, _, _ in mech.rods[2 * k : 2 * k + 2]:
                centre = 0.5 * (mech.pos(a, q) + mech.pos(b, q))
                np.testing.assert_allclose(centre, 2 * L * k * s, atol=1e-14)


@pytest.mark.parametrize("n", [0, 1, 2])
@pytest.mark.parametrize("payload", [0.0, 0.6])
def test_multicell_kinetic_energy_from_links(n, payload):
    m, L = 0.41, 0.23
    mech = multicell_mechanism(n, m, L, payload=payload)
    model = robots.multicell(cells=n + 1, mass_kg=m, half_length_m=L, payload_kg=payload)
    for q, qd, _ in random_states(30, seed=n):
        T = mech.kinetic_energy(q, qd)
        assert model.kinetic_energy(q, qd) == pytest.approx(T, rel=1e-12)
        assert 0.5 * qd @ model.mass_matrix(q) @ qd == pytest.approx(T, rel=1e-12)


@pytest.mark.parametrize("n", [0, 1, 2])
def test_balanced_multicell_kinetic_energy_from_links(n):
    """ξ̃, ψ̃ are the counter-cell's links plus Mc = 2 m n (n+2) at Q added to the robot."""
    m, L = 0.41, 0.23
    mech = multicell_mechanism(n, m, L, counter_mass=2 * m * n * (n + 2))
    model = robots.multicell(cells=n + 1, mass_kg=m, half_length_m=L, balanced=True)
    for q, qd, _ in random_states(30, seed=20 + n):
        assert model.kinetic_energy(q, qd) == pytest.approx(mech.kinetic_energy(q, qd), rel=1e-12)


@pytest.mark.parametrize("mode", ["normal", "redundant"])
@pytest.mark.parametrize("mm, ml", [(0.0, 0.0), (0.44, 0.0), (0.44, 0.9), (0.0, 0.9)])
def test_sepa_parallel_kinetic_energy_from_links(mode, mm, ml):
    m, L = 0.25, 0.125
    mech = sepa_parallel_mechanism(m, L, mm, ml)
    model = robots.sepa(mode, mass_kg=m, half_length_m=L, motor_mass_kg=mm, payload_kg=ml)
    for q, qd, _ in random_states(30, seed=5):
        assert model.kinetic_energy(q, qd) == pytest.approx(mech.kinetic_energy(q, qd), rel=1e-12)


@pytest.mark.parametrize("mm, ml", [(0.0, 0.0), (0.44, 0.0), (0.44, 0.9)])
def test_sepa_serial_kinetic_energy_from_links(mm, ml):
    m, L = 0.25, 0.125
    mech = sepa_serial_mechanism(m, L, mm, ml)
    model = robots.sepa("serial", mass_kg=m, half_length_m=L, motor_mass_kg=mm, payload_kg=ml)
    for q, qd, _ in random_states(30, seed=6):
        assert model.kinetic_energy(q, qd) == pytest.approx(mech.kinetic_energy(q, qd), rel=1e-12)
    # the tip of the independent serial arm is the model's tip
    q = (0.3, -1.1)
    np.testing.assert_allclose(mech.pos((2, 2), q), model.tip_position(q), atol=1e-15)


def test_with_tip_payload_is_a_point_mass_at_the_tip():
    m, L = 0.3, 0.2
    for n in (0, 2):
        loaded = robots.multicell(cells=n + 1, mass_kg=m, half_length_m=L).with_tip_payload(0.5)
        mech = multicell_mechanism(n, m, L, payload=0.5)
        for q, qd, _ in random_states(10, seed=n):
            assert loaded.kinetic_energy(q, qd) == pytest.approx(mech.kinetic_energy(q, qd), rel=1e-12)
    for mode in ("normal", "redundant", "serial"):
        a = robots.sepa(mode, payload_kg=0.8)
        b = robots.sepa(mode).with_tip_payload(0.8)
        for name in ("a11", "a22", "a12", "b"):
            assert getattr(a, name) == pytest.approx(getattr(b, name), rel=1e-12)
    with pytest.raises(ModelError, match="payload_kg"):
        robots.sepa("normal").with_tip_payload(-0.1)


@pytest.mark.parametrize("n", [0, 1, 2, 3])
def test_vertical_gravity_is_gradient_of_link_potential(n):
    m, L, payload = 0.3, 0.2, 0.25
    mech = multicell_mechanism(n, m, L, payload=payload)
    model = robots.multicell(cells=n + 1, mass_kg=m, half_length_m=L, orientation="vertical", payload_kg=payload)
    h = 1e-6
    for q, _, _ in random_states(15, seed=n):
        grad = np.array(
            [(mech.potential_energy(q + h * e) - mech.potential_energy(q - h * e)) / (2 * h) for e in np.eye(2)]
        )
        np.testing.assert_allclose(model.gravity(q), grad, rtol=1e-7, atol=1e-8)
        # and the model's own U differs from the links' by a constant (here: none, base at z = 0)
        assert model.potential_energy(q) == pytest.approx(mech.potential_energy(q), rel=1e-12, abs=1e-12)


@pytest.mark.parametrize("label", MODEL_IDS)
def test_gravity_is_gradient_of_potential_energy(label):
    model = dict(MODELS)[label]
    h = 1e-6
    for q, _, _ in random_states(10):
        grad = [(model.potential_energy(q + h * e) - model.potential_energy(q - h * e)) / (2 * h) for e in np.eye(2)]
        np.testing.assert_allclose(model.gravity(q), grad, rtol=1e-7, atol=1e-8)


@pytest.mark.parametrize("n", [0, 1, 2, 3, 5])
def test_balancing_mass_makes_potential_energy_constant(n):
    """Links of the vertical robot + counter-cell + Mc = 2 m n (n+2) at Q: U is the same everywhere."""
    m, L = 0.3, 0.2
    mc = 2 * m * n * (n + 2)
    balanced = multicell_mechanism(n, m, L, counter_mass=mc)
    U = [balanced.potential_energy(q) for q, _, _ in random_states(40, seed=n)]
    scale = m * G * L * 4 * (n + 1) ** 2  # the size of the unbalanced robot's potential
    assert max(U) - min(U) < 1e-12 * scale
    # the check can fail: a different counter mass leaves gravity in
    if n > 0:
        off = multicell_mechanism(n, m, L, counter_mass=1.1 * mc)
        U_off = [off.potential_energy(q) for q, _, _ in random_states(40, seed=n)]
        assert max(U_off) - min(U_off) > 0.01 * scale
    # and the model agrees: no gravity term for any configuration
    model = robots.multicell(cells=n + 1, mass_kg=m, half_length_m=L, balanced=True)
    for q, _, _ in random_states(10, seed=n):
        np.testing.assert_array_equal(model.gravity(q), [0.0, 0.0])


def test_balanced_robot_keeps_payload_gravity():
    m, L, n, ml = 0.3, 0.2, 1, 0.5
    model = robots.multicell(cells=2, mass_kg=m, half_length_m=L, balanced=True, payload_kg=ml)
    mech = multicell_mechanism(n, m, L, payload=ml, counter_mass=2 * m * n * (n + 2))
    h = 1e-6
    for q, _, _ in random_states(10):
        grad = [(mech.potential_energy(q + h * e) - mech.potential_energy(q - h * e)) / (2 * h) for e in np.eye(2)]
        np.testing.assert_allclose(model.gravity(q), grad, rtol=1e-7, atol=1e-8)


# ================================================================================================
# 3. Physics: structure of M, C, V
# ================================================================================================


@pytest.mark.parametrize("model", MODEL_LIST, ids=MODEL_IDS)
def test_mass_matrix_symmetric_positive_definite(model):
    for q, _, _ in random_states(200):
        M = model.mass_matrix(q)
        assert M[0, 1] == M[1, 0]
        assert np.all(np.linalg.eigvalsh(M) > 0)


@pytest.mark.parametrize("model", MODEL_LIST, ids=MODEL_IDS)
def test_passivity_and_coriolis_factorisation(model):
    h = 1e-6
    for q, qd, _ in random_states(50):
        Md = model.mass_matrix_derivative(q, qd)
        C = model.coriolis_matrix(q, qd)
        # θ̇ᵀ(Ṁ − 2C)θ̇ = 0
        scale = abs(qd @ Md @ qd) + abs(qd @ C @ qd) + 1e-12
        assert abs(qd @ (Md - 2 * C) @ qd) < 1e-12 * max(scale, model.a11 * (qd @ qd))
        # V = C q̇
        np.testing.assert_allclose(model.coriolis(q, qd), C @ qd, rtol=1e-12, atol=1e-15)
        # Ṁ by finite difference along the motion q(t) = q + q̇ t
        Md_fd = (model.mass_matrix(q + h * qd) - model.mass_matrix(q - h * qd)) / (2 * h)
        np.testing.assert_allclose(Md, Md_fd, rtol=1e-6, atol=1e-9 * model.a11)


@pytest.mark.parametrize("model", MODEL_LIST, ids=MODEL_IDS)
def test_coriolis_from_lagrange_equation(model):
    """V = d/dt(∂T/∂q̇) − M q̈ − ∂T/∂q, by finite differences of the model's own T."""
    h = 1e-6
    for q, qd, _ in random_states(20):
        dT_dq = np.array(
            [(model.kinetic_energy(q + h * e, qd) - model.kinetic_energy(q - h * e, qd)) / (2 * h) for e in np.eye(2)]
        )
        # d/dt (M q̇) at zero acceleration = Ṁ q̇
        V = model.mass_matrix_derivative(q, qd) @ qd - dT_dq
        np.testing.assert_allclose(model.coriolis(q, qd), V, rtol=1e-6, atol=1e-9 * model.a11)


@pytest.mark.parametrize("model", MODEL_LIST, ids=MODEL_IDS)
def test_inverse_then_forward_dynamics_round_trip(model):
    for q, qd, qdd in random_states(50):
        tau = model.inverse_dynamics(q, qd, qdd)
        np.testing.assert_allclose(model.forward_dynamics(q, qd, tau), qdd, rtol=1e-9, atol=1e-9)


def test_solve2_matches_numpy():
    g = rng()
    for _ in range(20):
        A = g.normal(size=(2, 2)) + 3 * np.eye(2)
        b = g.normal(size=2)
        np.testing.assert_allclose(robots.solve2(A, b), np.linalg.solve(A, b), rtol=1e-12)


# ================================================================================================
# 4. Energy conservation of an unforced, frictionless simulation (fixed-step RK4)
# ================================================================================================


def rk4_kinetic_energy_drift(model, q0, qd0, step_s, duration_s):
    """Integrate q̈ = forward_dynamics(q, q̇, 0); return max |T(t) − T(0)| / T(0) (sampled 10 ms)."""
    q, qd, zero = np.array(q0, float), np.array(qd0, float), np.zeros(2)
    f = model.forward_dynamics
    T0 = model.kinetic_energy(q, qd)
    worst = 0.0
    steps = int(round(duration_s / step_s))
    h = step_s
    for i in range(steps):
        k1v = f(q, qd, zero)
        k2q = qd + 0.5 * h * k1v
        k2v = f(q + 0.5 * h * qd, k2q, zero)
        k3q = qd + 0.5 * h * k2v
        k3v = f(q + 0.5 * h * k2q, k3q, zero)
        k4q = qd + h * k3v
        k4v = f(q + h * k3q, k4q, zero)
        q = q + (h / 6.0) * (qd + 2 * k2q + 2 * k3q + k4q)
        qd = qd + (h / 6.0) * (k1v + 2 * k2v + 2 * k3v + k4v)
        if i % 10 == 9:
            worst = max(worst, abs(model.kinetic_energy(q, qd) - T0) / T0)
    return worst


#: Measured (60 s, 1 ms RK4): rig 2.7e-9, SEPA serial 3.2e-11.  The bound leaves margin for
#: platform rounding; a model whose Coriolis term breaks passivity drifts ~1e-1 in 10 s.
ENERGY_DRIFT_BOUND = 1e-7


@pytest.mark.parametrize(
    "label, model, q0, qd0",
    [
        ("rig without friction", robots.rig().without_friction(), (0.3, 1.9), (2.0, -1.5)),
        ("sepa serial", robots.sepa("serial"), (0.2, 1.0), (3.0, -4.0)),
    ],
)
def test_unforced_frictionless_motion_conserves_energy(label, model, q0, qd0):
    drift = rk4_kinetic_energy_drift(model, q0, qd0, step_s=1e-3, duration_s=60.0)
    assert drift < ENERGY_DRIFT_BOUND, f"{label}: kinetic-energy drift {drift:.3g}"


def test_energy_check_detects_a_non_passive_model():
    model = robots.rig().without_friction()
    broken = replace(model, b=0.9 * model.a12)
    assert rk4_kinetic_energy_drift(broken, (0.3, 1.9), (2.0, -1.5), 1e-3, 5.0) > 100 * ENERGY_DRIFT_BOUND


def test_friction_dissipates_energy():
    model = robots.rig()
    q, qd = np.array([0.3, 1.9]), np.array([2.0, -1.5])
    h = 1e-3
    T = [model.kinetic_energy(q, qd)]
    for _ in range(200):  # semi-implicit Euler is enough to see the sign
        qd = qd + h * model.forward_dynamics(q, qd, (0.0, 0.0))
        q = q + h * qd
        T.append(model.kinetic_energy(q, qd))
    assert T[-1] < 0.9 * T[0]


# ================================================================================================
# 5. Torque distribution (docs/domain/robots.md#torque-distribution)
# ================================================================================================


@pytest.mark.parametrize("mode", ["normal", "redundant", "serial"])
@pytest.mark.parametrize("sign", [1.0, -1.0])
def test_generalized_torques_invert_motor_torques(mode, sign):
    model = robots.sepa(mode, motor_c_sign=sign)
    for _, _, tau in random_states(30):
        motor = model.motor_torques(tau)
        assert len(motor) == model.n_motors == (2 if mode == "normal" else 3)
        np.testing.assert_allclose(model.generalized_torques(motor), tau, rtol=1e-12, atol=1e-12)


def test_redundant_split_is_the_spec_formula_and_minimum_norm():
    model = robots.sepa("redundant")
    null = np.array([-1.0, 1.0, 1.0])  # motor torques producing no generalised torque
    np.testing.assert_allclose(model.generalized_torques(null), [0.0, 0.0], atol=1e-15)
    g = rng()
    for _, _, tau in random_states(30):
        t1, t2 = tau
        motor = model.motor_torques(tau)
        np.testing.assert_allclose(motor, [(2 * t1 + t2) / 3, (t1 + 2 * t2) / 3, (t1 - t2) / 3], rtol=1e-12, atol=1e-14)
        assert abs(motor @ null) < 1e-12 * (1 + np.abs(motor).sum())  # orthogonal to the null space
        for k in g.normal(size=5):
            other = motor + k * null  # the same generalised torques …
            np.testing.assert_allclose(model.generalized_torques(other), tau, atol=1e-12)
            assert np.linalg.norm(other) > np.linalg.norm(motor)  # … with more effort


def test_serial_split_is_the_spec_formula():
    model = robots.sepa("serial")
    for _, _, tau in random_states(20):
        t1, t3 = tau
        a, b, c = model.motor_torques(tau)
        assert a == pytest.approx((t1 + t3) / 2) and b == pytest.approx((t1 + t3) / 2) and c == pytest.approx(t3)
        assert a + b - c == pytest.approx(t1)  # τ1 = τA + τB − τC


def test_motor_c_sign_convention():
    """Positive τC alone drives θ1 − θ2 up (parallel modes), θ3 − θ1 up (serial mode)."""
    for mode, rel in (("redundant", lambda a: a[0] - a[1]), ("serial", lambda a: a[1] - a[0])):
        model = robots.sepa(mode)
        for q, _, _ in random_states(10):
            qdd = model.forward_dynamics(q, (0.0, 0.0), model.generalized_torques((0.0, 0.0, 1.0)))
            assert rel(qdd) > 0
    redundant = robots.sepa("redundant")
    np.testing.assert_allclose(redundant.generalized_torques((0, 0, 1.0)), [1.0, -1.0])
    np.testing.assert_allclose(robots.sepa("serial").generalized_torques((0, 0, 1.0)), [-1.0, 1.0])
    # a motor wired the other way gets the opposite command for the same physics
    flipped = robots.sepa("redundant", motor_c_sign=-1)
    tau = (0.9, -0.3)
    np.testing.assert_allclose(flipped.motor_torques(tau), redundant.motor_torques(tau) * [1, 1, -1])
    with pytest.raises(ModelError, match="motor_c_sign"):
        robots.sepa("serial", motor_c_sign=0.5)


def test_direct_drive_split_is_identity():
    for model in (robots.rig(), robots.multicell(), robots.sepa("normal")):
        assert model.motors == ("A", "B")
        np.testing.assert_array_equal(model.motor_torques((0.4, -0.2)), [0.4, -0.2])
        np.testing.assert_array_equal(model.generalized_torques((0.4, -0.2)), [0.4, -0.2])


# ================================================================================================
# 6. Kinematics (docs/domain/robots.md#geometry-and-kinematics, docs/domain/robots.md#singularities)
# ================================================================================================

KINEMATIC_MODELS = [
    robots.rig(),
    robots.multicell(cells=1),
    robots.multicell(cells=4, half_length_m=0.1),
    robots.sepa("redundant"),
    robots.sepa("serial"),
]


@pytest.mark.parametrize("model", KINEMATIC_MODELS, ids=lambda m: m.description)
def test_tip_position_is_the_spec_formula(model):
    for q, _, _ in random_states(20):
        x = model.reach_m * (math.cos(q[0]) + math.cos(q[1]))
        y = model.reach_m * (math.sin(q[0]) + math.sin(q[1]))
        np.testing.assert_allclose(model.tip_position(q), [x, y], atol=1e-15)
        delta, phi = q[1] - q[0], 0.5 * (q[0] + q[1])
        r = np.linalg.norm(model.tip_position(q))
        assert r == pytest.approx(2 * model.reach_m * abs(math.cos(delta / 2)), abs=1e-12)
        if r > 1e-6:  # direction φ (or φ + π when cos(δ/2) < 0)
            tip = model.tip_position(q)
            assert abs(tip[0] * math.sin(phi) - tip[1] * math.cos(phi)) < 1e-12


@pytest.mark.parametrize("model", KINEMATIC_MODELS, ids=lambda m: m.description)
def test_inverse_then_forward_kinematics_both_branches(model):
    g = rng()
    reach = model.max_reach_m()
    assert reach == pytest.approx(2 * model.reach_m)
    for _ in range(50):
        r = g.uniform(0.02, 0.999) * reach
        a = g.uniform(-math.pi, math.pi)
        tip = (r * math.cos(a), r * math.sin(a))
        for branch, sign in (("+", 1), ("-", -1)):
            q = model.inverse_kinematics(tip, branch)
            np.testing.assert_allclose(model.tip_position(q), tip, atol=1e-12 * reach)
            delta = q[1] - q[0]
            assert sign * delta > 0 and abs(delta) < math.pi
            # the source's formula: δ = ±2 acos(r / (4L(n+1)))
            assert abs(delta) == pytest.approx(2 * math.acos(r / reach), abs=1e-12)
            assert 0.5 * (q[0] + q[1]) == pytest.approx(a, abs=1e-12)


def test_inverse_kinematics_refuses_unreachable_tips():
    model = robots.sepa("normal")  # reach 4L = 0.5 m
    with pytest.raises(ModelError, match=r"outside the workspace.*reach 0\.5 m"):
        model.inverse_kinematics((0.4, 0.31))
    with pytest.raises(ModelError, match="singularity"):
        model.inverse_kinematics((0.0, 0.0))
    with pytest.raises(ModelError, match="branch"):
        model.inverse_kinematics((0.1, 0.1), "x")
    with pytest.raises(ModelError, match="2 values"):
        model.inverse_kinematics((0.1, 0.1, 0.0))
    with pytest.raises(ModelError, match="finite"):
        model.inverse_kinematics((float("nan"), 0.1))
    # the fully extended configuration's own tip (rounding may put it a hair past the reach)
    for angle in np.linspace(-3, 3, 13):
        q = model.inverse_kinematics(model.tip_position((angle, angle)))
        assert q[1] - q[0] == pytest.approx(0.0, abs=1e-6)


@pytest.mark.parametrize("model", KINEMATIC_MODELS, ids=lambda m: m.description)
def test_jacobian_matches_finite_differences_and_spec_velocity(model):
    h = 1e-7
    for q, qd, _ in random_states(20):
        Jfd = np.column_stack(
            [(model.tip_position(q + h * e) - model.tip_position(q - h * e)) / (2 * h) for e in np.eye(2)]
        )
        np.testing.assert_allclose(model.jacobian(q), Jfd, rtol=1e-6, atol=1e-9)
        r = model.reach_m  # ė = 2L(n+1) [[−sin θ1, −sin θ2], [cos θ1, cos θ2]] θ̇
        e_dot = r * np.array([[-math.sin(q[0]), -math.sin(q[1])], [math.cos(q[0]), math.cos(q[1])]]) @ qd
        np.testing.assert_allclose(model.jacobian(q) @ qd, e_dot, atol=1e-14)


@pytest.mark.parametrize("model", KINEMATIC_MODELS, ids=lambda m: m.description)
def test_singularity_measure(model):
    for k in range(-3, 4):
        for base in (-1.0, 0.0, 0.7):
            q = (base, base + k * math.pi)
            assert model.singularity_measure(q) == pytest.approx(0.0, abs=1e-12)
            assert abs(np.linalg.det(model.jacobian(q))) < 1e-12  # det A vanishes there too
    assert model.singularity_measure((0.2, 0.2 + math.pi / 2)) == pytest.approx(1.0)
    for q, _, _ in random_states(20):
        s = model.singularity_measure(q)
        assert 0.0 <= s <= 1.0
        assert s == pytest.approx(abs(math.sin(q[1] - q[0])))
        # |det(dP/dq)| = r² |sin(θ2 − θ1)|: the measure is the Jacobian's, scale removed
        assert abs(np.linalg.det(model.jacobian(q))) == pytest.approx(model.reach_m**2 * s, abs=1e-14)


# ================================================================================================
# 7. Constructors and validated parameters
# ================================================================================================


def test_robot_params_defaults():
    mc = RobotParams(kind="multicell").build()
    assert mc.reach_m == pytest.approx(2 * robots.RIG_HALF_LENGTH_M)  # one cell
    assert mc.a11 == pytest.approx(20 * 4e-4, rel=1e-12)  # J = m L²/3 = 4e-4 by construction
    normal = RobotParams(kind="sepa-normal").build()
    assert normal.a22 == pytest.approx(normal.a11)  # motor C removed: m_m = 0
    red = RobotParams(kind="sepa-redundant").build()
    assert red.a22 - red.a11 == pytest.approx(4 * 0.44 * 0.125**2)  # m_m = 0.44 kg
    ser = RobotParams(kind="sepa-serial").build()
    assert ser.a11 == pytest.approx(2 * (16 * 0.25 * 0.125**2 / 3 + 2 * 0.44 * 0.125**2))
    rig = RobotParams(kind="rig").build()
    assert rig == robots.rig()
    assert RobotParams(kind="multicell", balanced=True).build().vertical
    assert RobotParams(kind="multicell", balanced=True).resolved().orientation == "vertical"


def test_robot_params_builds_new_objects_and_matches_constructors():
    p = RobotParams(kind="sepa-serial", mass_kg=0.3, payload_kg=0.2, motor_c_sign=-1)
    a, b = p.build(), p.build()
    assert a == b and a is not b
    assert a == robots.sepa("serial", mass_kg=0.3, payload_kg=0.2, motor_c_sign=-1)
    p = RobotParams(kind="multicell", cells=3, orientation="vertical", mass_kg=0.2, half_length_m=0.1, payload_kg=0.1)
    assert p.build() == robots.multicell(
        cells=3, orientation="vertical", mass_kg=0.2, half_length_m=0.1, payload_kg=0.1
    )


@pytest.mark.parametrize(
    "kwargs, field",
    [
        (dict(kind="rig", mass_kg=0.2), "mass_kg"),
        (dict(kind="rig", cells=2), "cells"),
        (dict(kind="rig", motor_c_sign=-1), "motor_c_sign"),
        (dict(kind="multicell", motor_c_sign=-1), "motor_c_sign"),
        (dict(kind="sepa-normal", balanced=True), "balanced"),
        (dict(kind="sepa-serial", cells=2), "cells"),
        (dict(kind="multicell", motor_mass_kg=0.3), "motor_mass_kg"),
    ],
)
def test_robot_params_refuse_fields_that_do_not_apply(kwargs, field):
    with pytest.raises(ValidationError) as info:
        RobotParams(**kwargs)
    err = info.value.errors()[0]
    assert err["type"] == "not_applicable" and err["ctx"]["field"] == field
    assert field in str(info.value)


def test_robot_params_accept_the_default_motor_c_sign_for_every_kind():
    # config.py passes the robot's motor_c_sign through to every physical estimate
    for kind in robots.ROBOT_KINDS:
        assert RobotParams(kind=kind, motor_c_sign=1).build() == RobotParams(kind=kind).build()


@pytest.mark.parametrize(
    "kwargs, field",
    [
        (dict(kind="sepa-normal", mass_kg=-0.2), "mass_kg"),
        (dict(kind="sepa-normal", mass_kg=float("inf")), "mass_kg"),
        (dict(kind="sepa-normal", half_length_m=0.0), "half_length_m"),
        (dict(kind="sepa-normal", payload_kg=-1.0), "payload_kg"),
        (dict(kind="multicell", cells=0), "cells"),
        (dict(kind="sepa-redundant", motor_mass_kg=float("nan")), "motor_mass_kg"),
        (dict(kind="robot-x"), "kind"),
        (dict(kind="rig", colour="red"), "colour"),
    ],
)
def test_robot_params_refuse_bad_values(kwargs, field):
    with pytest.raises(ValidationError) as info:
        RobotParams(**kwargs)
    assert info.value.errors()[0]["loc"] == (field,)


def test_constructors_refuse_bad_values():
    with pytest.raises(ModelError, match="cells"):
        robots.multicell(cells=0)
    with pytest.raises(ModelError, match="mass_kg"):
        robots.multicell(mass_kg=-1.0)
    with pytest.raises(ModelError, match="orientation"):
        robots.multicell(orientation="sideways")  # type: ignore[arg-type]
    with pytest.raises(ModelError, match="half_length_m"):
        robots.sepa("normal", half_length_m=0.0)
    with pytest.raises(ModelError, match="motor_mass_kg"):
        robots.sepa("redundant", motor_mass_kg=-0.1)
    with pytest.raises(ModelError, match="unknown SEPA mode"):
        robots.sepa("sideways")  # type: ignore[arg-type]
    with pytest.raises(ModelError, match="coulomb_nm"):
        robots.rig(coulomb_nm=(-0.1, 0.1))


def test_coefficient_model_params():
    like = robots.sepa("serial")
    est = CoefficientModelParams(a11=2.1587, a22=1.82, a12=0.7).build(like)
    assert (est.a11, est.a22, est.a12, est.b) == (2.1587, 1.82, 0.7, 0.7)
    assert est.distribution == "serial" and est.reach_m == like.reach_m
    assert like.a11 != est.a11  # the original is untouched
    with pytest.raises(ValidationError, match="positive-definite"):
        CoefficientModelParams(a11=1.0, a22=1.0, a12=1.0)
    with pytest.raises(ValidationError):
        CoefficientModelParams(a11=1.0, a22=1.0, a12=0.1, coulomb_nm=(-0.1, 0.0))


def test_with_rotor_inertia_adds_on_the_diagonal():
    base = robots.rig()
    m = base.with_rotor_inertia(1.3e-4, 1.3e-4)
    q = (0.2, 1.4)
    np.testing.assert_allclose(m.mass_matrix(q) - base.mass_matrix(q), np.diag([1.3e-4, 1.3e-4]), atol=1e-18)
