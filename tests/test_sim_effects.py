"""The simulator's analogue filters and the plant effects of issue 14 (all off by default)."""

from __future__ import annotations

import math

import numpy as np
import pytest
from pydantic import ValidationError

from sepa.drivers.base import DriverError
from sepa.drivers.sim import SimDriver, SimParams
from sepa.drivers.sim.analog import AnalogLowPass
from sepa.drivers.sim.plant import PassiveFrictionPlant, Plant
from sepa.robots import rig

KA_KT = 1.2 * 0.23


def opened(params: SimParams, rate_hz: float = 1000.0) -> SimDriver:
    drv = SimDriver(params, rig(), rate_hz)
    drv.open()
    return drv


def run(drv: SimDriver, n: int, units=(0.0, 0.0), enable=True):
    out = []
    for _ in range(n):
        out.append(drv.read(0.0))
        drv.write(np.asarray(units, float), enable, 0.0)
    return out


# --- analogue low-pass ------------------------------------------------------------------------


def test_analog_lowpass_step_response_is_the_rc_exponential():
    f = AnalogLowPass(50.0)
    f.reset(0.0)
    tau = 1.0 / (2 * math.pi * 50.0)
    y = [f.advance(1e-4, 1.0) for _ in range(100)]  # a step held from the start of each substep on
    # first-order hold from 0 to 1 over the first 0.1 ms, then 1: exact within the ramp's half-step
    t = 1e-2
    assert y[-1] == pytest.approx(1.0 - math.exp(-(t - 0.5e-4) / tau), abs=2e-4)


def test_analog_lowpass_follows_a_ramp_exactly_with_lag_tau():
    f = AnalogLowPass(20.0)
    tau = f.tau_s
    f.reset(0.0)
    s = 3.0  # V/s
    for k in range(1, 2001):
        f.advance(2.5e-4, s * k * 2.5e-4)
    t = 2000 * 2.5e-4
    exact = s * (t - tau) + s * tau * math.exp(-t / tau)
    assert f.y == pytest.approx(exact, rel=1e-12)


def test_analog_lowpass_refuses_a_nonpositive_cutoff():
    with pytest.raises(ValueError, match="cut-off"):
        AnalogLowPass(0.0)
    with pytest.raises(ValidationError, match="tach_cutoff_hz"):
        SimParams(analog_filters={"tach_cutoff_hz": (50.0, -1.0)})


def test_analog_filter_lags_the_tachometer_and_passes_dc():
    """A 50 Hz analogue filter at 100 Hz sampling (legal: no Nyquist limit in continuous time)."""
    quiet = {"tach_noise_v": 0.0, "pot_noise_v": 0.0, "adc_noise_v": 0.0, "quantise": False}
    plain = opened(SimParams(sensors=quiet, friction={"static_nm": (0, 0), "viscous_nms": (0, 0)}), 100.0)
    filt = opened(
        SimParams(
            sensors=quiet,
            friction={"static_nm": (0, 0), "viscous_nms": (0, 0)},
            analog_filters={"tach_cutoff_hz": (50.0, 50.0)},
        ),
        100.0,
    )
    u = (0.05, 0.0)
    a = run(plain, 30, u)
    b = run(filt, 30, u)
    # the arm accelerates: the filtered tachometer lags, by about τ·acceleration
    va, vb = a[-1].volts[2], b[-1].volts[2]
    assert 0.0 < vb < va
    tau = 1.0 / (2 * math.pi * 50.0)
    accel_v = (a[-1].volts[2] - a[-2].volts[2]) / 0.01
    assert va - vb == pytest.approx(tau * accel_v, rel=0.05)
    # the potentiometers are not filtered (none configured)
    assert b[-1].volts[0] == pytest.approx(a[-1].volts[0], abs=1e-12)


def test_analog_filter_settles_on_the_initial_state():
    quiet = {"tach_noise_v": 0.0, "pot_noise_v": 0.0, "adc_noise_v": 0.0, "quantise": False}
    drv = opened(
        SimParams(
            sensors=quiet,
            initial_qd_rad_s=(0.5, 0.0),
            ideal=True,
            analog_filters={"tach_cutoff_hz": (50.0, 50.0), "pot_cutoff_hz": (100.0, 100.0)},
        )
    )
    s = drv.read(0.0)
    assert s.volts[2] == pytest.approx(0.5 / 7.48, rel=1e-12)


# --- amplifier current lag -----------------------------------------------------------------------


def test_current_lag_delays_the_torque_by_its_time_constant():
    free = {"static_nm": (0, 0), "viscous_nms": (0, 0)}
    base = opened(SimParams(friction=free, sensors={"quantise": False}))
    lag = opened(SimParams(friction=free, sensors={"quantise": False}, effects={"current_time_constant_s": 0.002}))
    run(base, 50, (0.02, 0.0))
    run(lag, 50, (0.02, 0.0))
    # under a constant command the lagged drive has delivered ∫(1 − e^(−t/τ)) = t − τ(1 − e^(−t/τ)) of it
    t, tau = 0.05, 0.002
    ratio = (t - tau * (1 - math.exp(-t / tau))) / t
    assert lag.true_qd[0] / base.true_qd[0] == pytest.approx(ratio, rel=2e-3)


def test_current_lag_off_by_default_and_bounded():
    assert SimParams().effects.current_time_constant_s == 0.0
    with pytest.raises(ValidationError, match="current_time_constant_s"):
        SimParams(effects={"current_time_constant_s": -1e-3})


def test_external_torque_bypasses_the_current_lag():
    free = {"static_nm": (0, 0), "viscous_nms": (0, 0)}
    a = opened(SimParams(friction=free))
    b = opened(SimParams(friction=free, effects={"current_time_constant_s": 0.005}))
    for d in (a, b):
        d.inject("disturbance", torque_nm=(0.05, 0.0))
        run(d, 20, enable=False)
    assert b.true_qd[0] == pytest.approx(a.true_qd[0], rel=1e-9)


# --- compliance ---------------------------------------------------------------------------------


def test_stiff_compliance_tends_to_the_rigid_plant():
    free = {"static_nm": (0, 0), "viscous_nms": (0.01, 0.01)}
    rigid = opened(SimParams(friction=free))
    errs = []
    for k in (300.0, 3000.0):
        soft = opened(
            SimParams(
                friction=free,
                effects={"compliance": {"stiffness_nm_per_rad": (k, k), "damping_nms_per_rad": (0.02, 0.02)}},
            )
        )
        for i in range(400):
            u = (0.05 * math.sin(0.02 * i), 0.03 * math.cos(0.015 * i))
            run(soft, 1, u)
            if k == 300.0:
                run(rigid, 1, u)
        errs.append(float(np.max(np.abs(soft.true_q - rigid.true_q))))
    assert errs[1] < errs[0] / 5.0
    assert errs[1] < 1e-4


def test_compliance_static_deflection_is_torque_over_stiffness():
    """Held against static friction, the spring winds up by τ/k; the tachometer (on the rotor) reads 0 again."""
    k = 200.0
    drv = opened(
        SimParams(
            sensors={"tach_noise_v": 0.0, "quantise": False},
            effects={"compliance": {"stiffness_nm_per_rad": (k, k), "damping_nms_per_rad": (0.05, 0.05)}},
        )
    )
    u = 0.05 / KA_KT / 10.0  # 0.05 N·m, below the 0.09 N·m breakaway
    run(drv, 500, (u, 0.0))
    dyn = drv._plant._drive
    assert dyn.thm1 - drv.true_q[0] == pytest.approx(0.05 / k, rel=1e-3)
    assert drv.stuck[0]


def test_compliance_refuses_bad_parameters():
    with pytest.raises(ValidationError, match="stiffness"):
        SimParams(effects={"compliance": {"stiffness_nm_per_rad": (0.0, 100.0)}})
    with pytest.raises(DriverError, match="rotor inertia"):
        opened(SimParams(rotor_inertia_kgm2=0.0, effects={"compliance": {"stiffness_nm_per_rad": (100.0, 100.0)}}))


# --- unactuated-joint friction --------------------------------------------------------------------


@pytest.mark.parametrize("joint,fs", [(0, 0.09), (1, 0.10)])
def test_passive_friction_split_keeps_the_one_motor_off_breakaway(joint, fs):
    """The rig's identification: raise one motor's torque, the other motor off, until the arm moves."""
    params = SimParams(effects={"unactuated_friction": {"static_nm": 0.03, "viscous_nms": 0.003}})
    for torque, moves in ((0.98 * fs, False), (1.02 * fs, True)):
        drv = opened(params)
        assert isinstance(drv._plant, PassiveFrictionPlant)
        tau = [0.0, 0.0]
        tau[joint] = torque
        drv.inject("disturbance", torque_nm=tuple(tau))
        q0 = drv.true_q.copy()
        run(drv, 200, enable=False)
        moved = abs(drv.true_q[joint] - q0[joint]) > 1e-9
        assert bool(moved) == moves, (torque, drv.true_q - q0)
        # the other link stays held by its own friction
        assert drv.true_q[1 - joint] == q0[1 - joint]


def test_passive_friction_couples_the_links_when_both_are_pushed():
    """Both links pushed the same way, φ = θ2 − θ1 held by the passive joints: they turn together."""
    params = SimParams(effects={"unactuated_friction": {"static_nm": 0.03, "split": False}})
    drv = opened(params)
    drv.inject("disturbance", torque_nm=(0.2, 0.2))
    run(drv, 100, enable=False)
    plant = drv._plant
    dq = drv.true_q - np.array(params.initial_q_rad)
    assert dq[0] > 0.0 and dq[1] > 0.0
    assert plant.phi_stuck and dq[0] == pytest.approx(dq[1], abs=1e-12)


def test_passive_friction_off_is_the_plain_plant():
    assert type(opened(SimParams())._plant) is Plant
    with pytest.raises(DriverError, match="exceeds joint"):
        opened(SimParams(effects={"unactuated_friction": {"static_nm": 0.095}}))


def test_passive_friction_slipping_dissipates_energy():
    """Unpowered, coasting from a spread of speeds: kinetic energy only falls, and the arm comes to rest."""
    params = SimParams(
        initial_qd_rad_s=(2.0, -1.0), effects={"unactuated_friction": {"static_nm": 0.03, "viscous_nms": 0.003}}
    )
    drv = opened(params)
    energy = [drv.kinetic_energy_j]
    for _ in range(300):
        run(drv, 10, enable=False)
        energy.append(drv.kinetic_energy_j)
    assert all(b <= a + 1e-12 for a, b in zip(energy, energy[1:]))
    assert energy[-1] == 0.0
