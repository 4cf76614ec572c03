"""Simulated card: the output chain (D/A → amplifier → torque) and the input chain (sensors → A/D)."""

import math

import numpy as np
import pytest

from sepa.drivers.base import DriverError
from sepa.drivers.sim import SimDriver, SimParams
from sepa.drivers.sim.card import LSB_V, adc_code, adc_volts, dac_code, dac_volts
from sepa.robots import rig, sepa

RATE_HZ = 1000.0


def opened(params: SimParams, robot=None) -> SimDriver:
    drv = SimDriver(params, robot or rig(), RATE_HZ)
    drv.open()
    return drv


def quiet(**kw) -> SimParams:
    """Rig defaults with the sensor noise off (quantisation stays on unless given)."""
    sensors = {"pot_noise_v": 0.0, "tach_noise_v": 0.0, "adc_noise_v": 0.0, **kw.pop("sensors", {})}
    return SimParams(sensors=sensors, **kw)


# --- converters --------------------------------------------------------------------------------


def test_dac_code_is_offset_binary_and_clipped():
    assert dac_code(0.0) == 2048
    assert dac_code(-10.0) == 0
    assert dac_code(10.0) == 4095  # 4096 clipped
    assert dac_code(-12.0) == 0 and dac_code(12.0) == 4095
    assert dac_code(1.0) == round(4096 * 11.0 / 20.0)
    assert dac_volts(2048) == 0.0
    assert dac_volts(4095) == pytest.approx(10.0 - LSB_V)


def test_adc_code_is_twos_complement_12_bit():
    assert LSB_V == 20.0 / 4096.0
    assert adc_code(0.0) == 0
    assert adc_code(LSB_V * 0.49) == 0 and adc_code(LSB_V * 0.51) == 1
    assert adc_code(10.0) == 2047 and adc_code(-10.0) == -2048
    assert adc_code(50.0) == 2047 and adc_code(-50.0) == -2048
    assert adc_volts(adc_code(-3.3)) == pytest.approx(-3.3, abs=LSB_V / 2)


# --- output chain ------------------------------------------------------------------------------


def test_known_command_gives_code_current_and_torque():
    drv = opened(quiet())
    drv.read(0.0)
    drv.write(np.array([0.1, -0.05]), True, 0.0)
    act = drv.actuator
    for i, u in enumerate((0.1, -0.05)):
        code = round(4096 * (10.0 * u + 10.0) / 20.0)
        v_out = code * 20.0 / 4096.0 - 10.0
        assert act.dac_codes[i] == code
        assert act.dac_volts[i] == pytest.approx(v_out, abs=1e-12)
        assert act.currents_a[i] == pytest.approx(1.2 * v_out, abs=1e-12)
        assert act.motor_torques_nm[i] == pytest.approx(0.23 * 1.2 * v_out, abs=1e-12)
        assert not act.saturated[i] and not act.clamped[i]
    assert act.generalized_torques_nm == pytest.approx(act.motor_torques_nm)
    assert act.drive_enable and drv.digital_out == 1


def test_amplifier_clips_at_peak_current_before_the_card_saturates():
    drv = opened(quiet())
    drv.read(0.0)
    drv.write(np.array([0.6, -1.0]), True, 0.0)  # 6 V → 7.2 A wanted; −10 V → −12 A wanted
    act = drv.actuator
    assert act.currents_a == pytest.approx((5.6, -5.6))
    assert act.motor_torques_nm == pytest.approx((5.6 * 0.23, -5.6 * 0.23))
    assert act.saturated == (True, True)
    assert act.clamped == (False, False)
    # 4.7 V is just below the peak: not saturated (docs/domain/rig.md#amplifiers: the limit is reached at about 4.7 V)
    drv.read(0.0)
    drv.write(np.array([0.46, 0.0]), True, 0.0)
    assert not drv.actuator.saturated[0]
    assert drv.actuator.currents_a[0] == pytest.approx(1.2 * drv.actuator.dac_volts[0])


def test_card_clamp_and_nan():
    drv = opened(quiet())
    drv.read(0.0)
    drv.write(np.array([1.7, np.nan]), True, 0.0)
    act = drv.actuator
    assert act.clamped == (True, True)
    assert act.dac_codes == (4095, 2048)
    assert act.dac_volts[1] == 0.0 and act.currents_a[1] == 0.0


def test_drive_enable_low_gives_zero_current_and_no_motion():
    params = SimParams(ideal=True, initial_qd_rad_s=(0.0, 0.0))  # frictionless: any torque would move it
    drv = opened(params)
    q0 = drv.true_q.copy()
    for _ in range(500):
        drv.read(0.0)
        drv.write(np.array([0.8, -0.8]), False, 0.0)
    act = drv.actuator
    assert act.currents_a == (0.0, 0.0) and act.motor_torques_nm == (0.0, 0.0)
    assert drv.digital_out == 0
    assert np.array_equal(drv.true_q, q0) and np.array_equal(drv.true_qd, [0.0, 0.0])


def test_safe_zeroes_outputs_and_never_raises():
    drv = opened(quiet())
    drv.read(0.0)
    drv.write(np.array([0.3, 0.3]), True, 0.0)
    drv.safe()
    act = drv.actuator
    assert act.motor_torques_nm == (0.0, 0.0) and not act.drive_enable and drv.digital_out == 0
    drv.close()
    drv.safe()  # closed: still fine
    with pytest.raises(DriverError) as err:
        drv.read(0.0)
    assert err.value.kind == "disconnected"


def test_write_with_wrong_channel_count_is_a_config_error():
    drv = opened(quiet())
    with pytest.raises(DriverError) as err:
        drv.write(np.array([0.1, 0.1, 0.1]), True, 0.0)
    assert err.value.kind == "config" and "3 analog outputs" in str(err.value)


def test_foldback_limits_to_continuous_current_then_releases():
    tau_s = 1.0
    params = quiet(actuators={"thermal_time_constant_s": tau_s})
    drv = opened(params)
    expected_trip_s = -tau_s * math.log(1.0 - (2.2 / 5.6) ** 2)
    trip_s = None
    while drv.t_s < 1.0:
        drv.read(0.0)
        drv.write(np.array([0.8, -0.8]), True, 0.0)
        if trip_s is None and drv.actuator.folded_back[0]:
            trip_s = drv.t_s
    assert trip_s == pytest.approx(expected_trip_s, abs=2e-3)
    act = drv.actuator
    assert act.current_limit_a == (2.2, 2.2)
    assert act.currents_a == pytest.approx((2.2, -2.2))
    assert act.saturated == (True, True)
    # command removed: the drive cools and the peak returns after τ·ln(1/0.9)
    t_off = drv.t_s
    released_s = None
    while drv.t_s < t_off + 1.0:
        drv.read(0.0)
        drv.write(np.array([0.0, 0.0]), True, 0.0)
        if released_s is None and not drv.actuator.folded_back[0]:
            released_s = drv.t_s - t_off
    assert released_s is not None and released_s < tau_s * math.log(1.0 / 0.9) + 0.05
    assert drv.actuator.current_limit_a == (5.6, 5.6)


def test_no_foldback_when_policy_is_none():
    drv = opened(quiet(actuators={"thermal_time_constant_s": 0.1, "continuous_limit": "none"}))
    for _ in range(500):
        drv.read(0.0)
        drv.write(np.array([0.8, -0.8]), True, 0.0)
    assert drv.actuator.currents_a == pytest.approx((5.6, -5.6))
    assert drv.actuator.folded_back == (False, False)


def test_ideal_torque_source_on_three_channels():
    params = SimParams(ideal=True, actuators={"kind": "ideal_torque", "full_scale_nm": 6.5})
    model = sepa("redundant")
    drv = opened(params, model)
    assert drv.n_analog_outputs == 3
    drv.read(0.0)
    units = np.array([0.5, -0.2, 0.1])
    drv.write(units, True, 0.0)
    act = drv.actuator
    assert act.motor_torques_nm == pytest.approx(tuple(6.5 * units))
    ta, tb, tc = 6.5 * units
    assert act.generalized_torques_nm == pytest.approx((ta + tc, tb - tc))  # τ1 = τA + τC, τ2 = τB − τC
    assert act.generalized_torques_nm == pytest.approx(tuple(model.generalized_torques(6.5 * units)))


# --- input chain -------------------------------------------------------------------------------


def test_sensor_volts_from_a_known_state():
    q, qd = (1.2, 2.5), (3.0, -7.0)
    drv = opened(quiet(initial_q_rad=q, initial_qd_rad_s=qd, sensors={"quantise": False}))
    v = drv.read(0.0).volts
    assert v[0] == pytest.approx((q[0] - math.pi / 2) / 0.2967, abs=1e-12)
    assert v[1] == pytest.approx((q[1] - math.pi) / 0.2967, abs=1e-12)
    assert v[2] == pytest.approx(qd[0] / 7.48, abs=1e-12)
    assert v[3] == pytest.approx(qd[1] / 7.48, abs=1e-12)
    assert np.all(v[4:] == 0.0)
    # quantised: within half an LSB, on the LSB grid
    vq = opened(quiet(initial_q_rad=q, initial_qd_rad_s=qd)).read(0.0).volts
    assert np.all(np.abs(vq - v) <= LSB_V / 2 + 1e-12)
    codes = vq / LSB_V
    assert np.allclose(codes, np.round(codes), atol=1e-9)
    assert not np.array_equal(vq, v)


def test_custom_calibration_and_channel_map():
    sensors = {
        "pot_rad_per_v": (-0.25, 0.3),
        "pot_center_rad": (1.0, 2.0),
        "tach_rad_s_per_v": (5.0, 10.0),
        "quantise": False,
    }
    channels = {"pot_ai": (5, 4), "tach_ai": (7, 6)}
    drv = opened(quiet(initial_q_rad=(1.5, 1.4), initial_qd_rad_s=(2.0, 4.0), sensors=sensors, channels=channels))
    v = drv.read(0.0).volts
    assert v[5] == pytest.approx(0.5 / -0.25) and v[4] == pytest.approx(-0.6 / 0.3)
    assert v[7] == pytest.approx(2.0 / 5.0) and v[6] == pytest.approx(4.0 / 10.0)
    assert np.all(v[:4] == 0.0)


def test_pot_rails_beyond_electrical_travel_and_wrap():
    travel = 10.0 * 0.2967
    cases = [
        ((math.pi / 2 + travel + 0.1, math.pi - travel - 0.1), (2047, -2048)),
        ((math.pi / 2 + 2 * math.pi + 0.5, math.pi - 2 * math.pi - 0.5), None),
    ]
    (q_rail, codes), (q_wrap, _) = cases
    v = opened(quiet(initial_q_rad=q_rail)).read(0.0).volts
    assert round(v[0] / LSB_V) == codes[0] and round(v[1] / LSB_V) == codes[1]
    v = opened(quiet(initial_q_rad=q_wrap, sensors={"quantise": False})).read(0.0).volts
    assert v[0] == pytest.approx(0.5 / 0.2967) and v[1] == pytest.approx(-0.5 / 0.2967)


def test_tach_clips_at_the_input_range():
    v = opened(quiet(initial_qd_rad_s=(80.0, -80.0))).read(0.0).volts
    assert round(v[2] / LSB_V) == 2047 and round(v[3] / LSB_V) == -2048
    v = opened(quiet(initial_qd_rad_s=(80.0, -80.0), sensors={"quantise": False})).read(0.0).volts
    assert (v[2], v[3]) == (10.0, -10.0)


def test_noise_levels_per_channel():
    params = SimParams(
        sensors={"pot_noise_v": 0.004, "tach_noise_v": 0.04, "adc_noise_v": 0.002, "quantise": False}, seed=7
    )
    drv = opened(params)
    samples = []
    for _ in range(4000):  # at rest, stuck by static friction, outputs disabled
        samples.append(drv.read(0.0).volts)
        drv.write(np.zeros(2), False, 0.0)
    s = np.array(samples)
    std = s.std(axis=0)
    assert std[0] == pytest.approx(0.004, rel=0.06) and std[1] == pytest.approx(0.004, rel=0.06)
    assert std[2] == pytest.approx(0.04, rel=0.06) and std[3] == pytest.approx(0.04, rel=0.06)
    assert np.allclose(std[4:], 0.002, rtol=0.06)
    assert abs(s[:, 2].mean()) < 4 * 0.04 / math.sqrt(4000)
