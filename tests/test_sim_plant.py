"""The true plant: stick–slip friction, integration accuracy, energy conservation, model agreement."""

import math

import numpy as np
import pytest
from scipy.integrate import solve_ivp

from sepa.drivers.sim import SimDriver, SimParams
from sepa.drivers.sim.plant import Plant
from sepa.robots import CoefficientModelParams, rig, sepa

RATE_HZ = 1000.0
KA_KT = 1.2 * 0.23


def opened(params: SimParams, robot=None, rate_hz=RATE_HZ) -> SimDriver:
    drv = SimDriver(params, robot or rig(), rate_hz)
    drv.open()
    return drv


def run(drv: SimDriver, units, seconds: float, enable: bool = True) -> None:
    u = np.asarray(units, float)
    n = round(seconds * drv.rate_hz)
    for _ in range(n):
        drv.read(0.0)
        drv.write(u, enable, 0.0)


def quiet(**kw) -> SimParams:
    """Rig defaults with the sensor noise off (quantisation stays on unless given)."""
    sensors = {"pot_noise_v": 0.0, "tach_noise_v": 0.0, "adc_noise_v": 0.0, **kw.pop("sensors", {})}
    return SimParams(sensors=sensors, **kw)


# --- stiction ----------------------------------------------------------------------------------


def test_torque_below_breakaway_does_not_move_the_arm_above_it_does():
    drv = opened(quiet())
    q0 = drv.true_q.copy()
    run(drv, [0.08 / KA_KT / 10.0, 0.0], 1.0)
    tau = drv.actuator.motor_torques_nm[0]
    assert 0.07 < tau < 0.09  # below f1 = 0.09 N·m
    assert np.array_equal(drv.true_q, q0)  # bit-identical: no creep
    assert np.array_equal(drv.true_qd, [0.0, 0.0])
    assert drv.stuck == (True, True)
    run(drv, [0.12 / KA_KT / 10.0, 0.0], 0.2)
    assert drv.actuator.motor_torques_nm[0] > 0.09
    assert drv.true_q[0] - q0[0] > 1e-3 and drv.true_qd[0] > 0.0
    assert drv.stuck[0] is False


def test_joint_at_rest_under_small_torque_stays_exactly_still():
    drv = opened(quiet(initial_q_rad=(0.3, 1.4)))
    q0 = drv.true_q.copy()
    for k in range(5000):  # a small, varying torque on both joints, both below breakaway
        drv.read(0.0)
        drv.write(np.array([0.025 * math.sin(k * 0.01), 0.03 * math.cos(k * 0.013)]), True, 0.0)
    assert np.array_equal(drv.true_q, q0)
    assert drv.stuck == (True, True)


def test_moving_joint_stops_exactly_and_then_stays():
    drv = opened(quiet(initial_qd_rad_s=(1.5, 0.0)))
    run(drv, [0.0, 0.0], 1.0)
    assert drv.true_qd[0] == 0.0 and drv.stuck[0]
    q = drv.true_q.copy()
    run(drv, [0.0, 0.0], 1.0)
    assert np.array_equal(drv.true_q, q)


def test_stop_matches_closed_form_coulomb_plus_viscous():
    """A decoupled joint coasting to rest: m v̇ = −fk − b v, exact stop time and distance."""
    m, fk, b, v0 = 0.065, 0.09, 0.01, 2.0
    model = CoefficientModelParams(a11=m, a22=0.07, a12=0.0).build(rig())
    plant = Plant(model, (0.0, 0.0, 0.0), (fk, 0.1), (fk, 0.1), (b, 0.01), (0.3, 1.0), (v0, 0.0), 2.5e-4)
    t_stop = (m / b) * math.log(1.0 + b * v0 / fk)
    travel = (m / b) * (v0 + fk / b) * (1.0 - math.exp(-b * t_stop / m)) - (fk / b) * t_stop
    plant.advance(t_stop - 1e-3)
    assert plant.v1 > 0.0 and not plant.stuck[0]
    plant.advance(2e-3)
    assert plant.v1 == 0.0 and plant.stuck[0]
    assert plant.q1 - 0.3 == pytest.approx(travel, abs=1e-12)


def test_coupling_can_drag_the_other_joint_off_its_static_friction():
    # q2 − q1 = π/3: M12 = a12/2 couples the joints. The holding torque of joint 2 is −M21 q̈1.
    base = {"initial_q_rad": (0.5, 0.5 + math.pi / 3)}
    weak = opened(quiet(**base))
    run(weak, [0.3 / KA_KT / 10.0, 0.0], 0.02)
    assert weak.stuck == (False, True)  # |M21 q̈1| ≈ 0.09 < f2 = 0.10: held
    assert weak.true_qd[1] == 0.0
    strong = opened(quiet(**base))
    run(strong, [0.6 / KA_KT / 10.0, 0.0], 0.02)
    assert strong.stuck == (False, False)  # holding torque > 0.10 N·m: dragged
    assert strong.true_qd[0] > 0.0 and strong.true_qd[1] < 0.0  # M21 > 0: reaction is opposite


def test_kinetic_below_static_gives_breakaway_hysteresis():
    params = quiet(friction={"static_nm": (0.09, 0.10), "kinetic_nm": (0.05, 0.06)})
    drv = opened(params)
    mid = 0.07 / KA_KT / 10.0  # between kinetic 0.05 and static 0.09
    run(drv, [mid, 0.0], 0.5)
    assert drv.stuck[0] and drv.true_qd[0] == 0.0  # from rest: held by static friction
    run(drv, [0.15 / KA_KT / 10.0, 0.0], 0.1)
    run(drv, [mid, 0.0], 0.5)
    assert not drv.stuck[0] and drv.true_qd[0] > 0.0  # moving: only kinetic friction opposes it


def test_frictionless_joint_never_sticks():
    drv = opened(SimParams(ideal=True))
    run(drv, [0.01, -0.01], 0.01)
    assert drv.stuck == (False, False) and drv.true_qd[0] > 0.0 and drv.true_qd[1] < 0.0


# --- integration -------------------------------------------------------------------------------


def test_frictionless_unforced_kinetic_energy_is_conserved_over_60_s():
    drv = opened(SimParams(ideal=True, rotor_inertia_kgm2=1.3e-4, initial_qd_rad_s=(3.0, -2.0)))
    e0 = drv.kinetic_energy_j
    worst = 0.0
    for k in range(60_000):
        drv.read(0.0)
        drv.write(np.zeros(2), False, 0.0)
        if k % 100 == 99:
            worst = max(worst, abs(drv.kinetic_energy_j - e0) / e0)
    assert drv.t_s == pytest.approx(60.0)
    assert abs(drv.true_q[0] - math.pi / 4) > 10.0  # it really moved (many turns)
    assert worst < 1e-9


def sine_drive(step_s: float, amp_nm, qd0=(0.0, 0.0), seconds: float = 2.0) -> np.ndarray:
    """Rig with stick–slip under sine torques (ZOH at 1 kHz): (q, q̇, stuck) at each period."""
    drv = opened(
        quiet(integrator_step_s=step_s, initial_q_rad=(0.6, 2.0), initial_qd_rad_s=qd0, sensors={"quantise": False})
    )
    out = []
    for k in range(round(seconds * RATE_HZ)):
        t = k / RATE_HZ
        tau = (amp_nm[0] * math.sin(2 * math.pi * 1.0 * t), amp_nm[1] * math.cos(2 * math.pi * 0.7 * t))
        drv.read(0.0)
        drv.write(np.array(tau) / KA_KT / 10.0, True, 0.0)
        out.append((*drv.true_q, *drv.true_qd, *drv.stuck))
    return np.array(out, float)


def test_default_step_agrees_with_a_ten_times_finer_step_through_stick_slip():
    # torques swinging through breakaway: both joints stick and slip repeatedly (located events)
    coarse = sine_drive(2.5e-4, (0.16, 0.14))
    fine = sine_drive(2.5e-5, (0.16, 0.14))
    stuck = coarse[:, 4:]
    assert stuck.any(axis=0).all() and not stuck.all(axis=0).any()
    assert np.array_equal(stuck, fine[:, 4:])  # same stick/slip pattern
    assert np.max(np.abs(coarse[:, :2] - fine[:, :2])) < 1e-9  # rad (measured ~3e-12)
    assert np.max(np.abs(coarse[:, 2:4] - fine[:, 2:4])) < 1e-8  # rad/s


def test_default_step_agrees_with_a_ten_times_finer_step_in_fast_motion():
    # fast coupled motion (up to ~16 rad/s): the RK4 truncation error shows (measured ~4e-10 rad)
    coarse = sine_drive(2.5e-4, (0.9, 0.8), qd0=(6.0, -4.0))
    fine = sine_drive(2.5e-5, (0.9, 0.8), qd0=(6.0, -4.0))
    assert np.max(np.abs(fine[:, 2:4])) > 10.0
    assert np.max(np.abs(coarse[:, :2] - fine[:, :2])) < 5e-9  # rad
    assert np.max(np.abs(coarse[:, 2:4] - fine[:, 2:4])) < 5e-8  # rad/s


def reference(model, q0, qd0, tau, seconds):
    """Independent integration of the model's own forward_dynamics (scipy, tight tolerances)."""

    def f(_t, y):
        return [y[2], y[3], *model.forward_dynamics(y[:2], y[2:], tau)]

    sol = solve_ivp(f, (0.0, seconds), [*q0, *qd0], rtol=1e-11, atol=1e-12, method="DOP853")
    return sol.y[:, -1]


@pytest.mark.parametrize("case", ["rig", "sepa-redundant", "sepa-serial"])
def test_plant_matches_the_robot_models_forward_dynamics(case):
    q0, qd0, seconds = (0.7, 2.1), (1.0, -0.5), 0.5
    if case == "rig":
        robot = rig()
        params = SimParams(ideal=True, rotor_inertia_kgm2=1.3e-4, initial_q_rad=q0, initial_qd_rad_s=qd0)
        units = np.array([0.05, -0.03])
        truth = robot.without_friction().with_rotor_inertia(1.3e-4, 1.3e-4)
    else:
        robot = sepa(case.removeprefix("sepa-"))
        params = SimParams(
            ideal=True, actuators={"kind": "ideal_torque", "full_scale_nm": 6.5}, initial_q_rad=q0, initial_qd_rad_s=qd0
        )
        units = np.array([0.05, -0.03, 0.02])
        truth = robot
    drv = opened(params, robot)
    run(drv, units, seconds)
    tau = drv.actuator.generalized_torques_nm
    expect = reference(truth, q0, qd0, tau, seconds)
    assert np.max(np.abs(drv.true_q - expect[:2])) < 1e-9
    assert np.max(np.abs(drv.true_qd - expect[2:])) < 1e-9


def test_rotor_inertia_reflects_through_the_motor_map():
    j = (1e-4, 2e-4, 3e-4)
    drv = SimDriver(
        SimParams(rotor_inertia_kgm2=j, actuators={"kind": "ideal_torque", "full_scale_nm": 6.5}),
        sepa("redundant"),
        RATE_HZ,
    )
    ja, jb, jc = j  # motor C turns with θ1 − θ2
    assert np.allclose(drv.rotor_inertia_matrix_kgm2, [[ja + jc, -jc], [-jc, jb + jc]])
    drv = SimDriver(
        SimParams(rotor_inertia_kgm2=j, actuators={"kind": "ideal_torque", "full_scale_nm": 6.5}),
        sepa("serial"),
        RATE_HZ,
    )
    assert np.allclose(drv.rotor_inertia_matrix_kgm2, [[ja + jb + jc, -jc], [-jc, jc]])  # C turns with θ3 − θ1


def test_model_friction_is_not_added_twice():
    """The rig model's own F term is dropped: friction comes only from sim.friction."""
    params = quiet(
        friction={"static_nm": (0.0, 0.0), "viscous_nms": (0.0, 0.0)},
        rotor_inertia_kgm2=0.0,
        initial_qd_rad_s=(2.0, 1.0),
        sensors={"quantise": False},
    )
    drv = opened(params, rig())  # rig() carries f = (0.09, 0.10), b = 0.01
    e0 = drv.kinetic_energy_j
    run(drv, [0.0, 0.0], 1.0, enable=False)
    assert drv.kinetic_energy_j == pytest.approx(e0, rel=1e-9)


def test_plant_rejects_a_nonpositive_step():
    with pytest.raises(ValueError, match="max_step_s"):
        Plant(rig(), (0.0, 0.0, 0.0), (0.0, 0.0), (0.0, 0.0), (0.0, 0.0), (0.0, 1.0), (0.0, 0.0), 0.0)
