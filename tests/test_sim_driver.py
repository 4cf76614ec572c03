"""SimDriver: time bases, determinism, fault injection, parameter validation."""

import math
import time

import numpy as np
import pytest
from pydantic import ValidationError

from sepa.drivers.base import DaqDriver, DriverError
from sepa.drivers.sim import FAULT_KINDS, SimDriver, SimParams
from sepa.drivers.sim.card import LSB_V
from sepa.robots import RIG_COULOMB_NM, rig, sepa

RATE_HZ = 1000.0
KA_KT = 1.2 * 0.23


def opened(params: SimParams | None = None, robot=None, rate_hz=RATE_HZ) -> SimDriver:
    drv = SimDriver(params or SimParams(), robot or rig(), rate_hz)
    drv.open()
    return drv


def cycle(drv: SimDriver, units=(0.0, 0.0), enable=True):
    sample = drv.read(0.0)
    drv.write(np.asarray(units, float), enable, 0.0)
    return sample


def collect(drv: SimDriver, n: int, units=(0.0, 0.0), enable=True):
    return [cycle(drv, units, enable) for _ in range(n)]


# --- interface and time bases ----------------------------------------------------------------


def test_is_a_daq_driver_with_the_cards_channel_counts():
    drv = SimDriver(SimParams(), rig(), RATE_HZ)
    assert isinstance(drv, DaqDriver) and drv.name == "sim"
    assert drv.n_analog_inputs == 8 and drv.n_analog_outputs == 2
    three = SimDriver(SimParams(actuators={"kind": "ideal_torque", "full_scale_nm": 6.5}), sepa("redundant"), RATE_HZ)
    assert three.n_analog_outputs == 3


def test_lockstep_time_and_sample_counter():
    drv = opened(SimParams(), rate_hz=500.0)
    samples = collect(drv, 5)
    assert [s.t_s for s in samples] == pytest.approx([k / 500.0 for k in range(5)])
    assert [s.sample_counter for s in samples] == [1, 2, 3, 4, 5]
    assert drv.t_s == pytest.approx(5 / 500.0)
    # a read after a read: the skipped write's period elapses with the outputs held
    a = drv.read(0.0)
    b = drv.read(0.0)
    assert b.t_s - a.t_s == pytest.approx(1 / 500.0)
    assert b.sample_counter == a.sample_counter + 1
    # safe() between reads does not advance time by itself
    drv.safe()
    c = drv.read(0.0)
    assert c.t_s - b.t_s == pytest.approx(1 / 500.0)


def test_realtime_time_base_follows_the_monotonic_clock():
    params = SimParams(ideal=True, time_base="realtime")
    drv = opened(params)
    first = drv.read(0.0)
    drv.write(np.array([0.01, 0.0]), True, 0.0)  # latched at some t_w in [first.t_s, after.t_s]
    after = drv.read(0.0)
    time.sleep(0.03)
    last = drv.read(0.0)
    assert first.t_s < after.t_s < last.t_s
    assert last.sample_counter == first.sample_counter + 2
    # the plant was advanced to each sample's own time with the command held (from rest: ½ q̈ t²)
    tau = drv.actuator.generalized_torques_nm
    qdd = drv.true_model.forward_dynamics(params.initial_q_rad, (0.0, 0.0), tau)[0]
    moved = drv.true_q[0] - params.initial_q_rad[0]
    assert (
        0.5 * qdd * (last.t_s - after.t_s) ** 2 * (1 - 1e-6)
        <= moved
        <= 0.5 * qdd * (last.t_s - first.t_s) ** 2 * (1 + 1e-6)
    )


def test_lockstep_is_deterministic_per_seed():
    def trace(seed):
        drv = opened(SimParams(seed=seed))
        vs, qs = [], []
        for k in range(400):
            vs.append(cycle(drv, (0.05 * math.sin(k / 50), 0.04)).volts)
            qs.append(drv.true_q)
        return np.array(vs), np.array(qs)

    v1, q1 = trace(3)
    v2, q2 = trace(3)
    v3, q3 = trace(4)
    assert np.array_equal(v1, v2) and np.array_equal(q1, q2)
    assert not np.array_equal(v1, v3)
    assert np.array_equal(q1, q3)  # noise is in the sensors only: same open-loop truth


def test_read_before_open_is_refused():
    drv = SimDriver(SimParams(), rig(), RATE_HZ)
    with pytest.raises(DriverError) as err:
        drv.read(0.0)
    assert err.value.kind == "disconnected"


def test_rejects_a_bad_rate_and_motor_count_mismatches():
    with pytest.raises(DriverError, match="rate_hz"):
        SimDriver(SimParams(), rig(), 0.0)
    two_actuators = SimParams(actuators=[{"kind": "ideal_torque", "full_scale_nm": 6.5}] * 2)
    with pytest.raises(DriverError) as err:
        SimDriver(two_actuators, sepa("redundant"), RATE_HZ)
    assert err.value.kind == "config" and "sim.actuators" in str(err.value) and "3 motors" in str(err.value)
    with pytest.raises(DriverError, match="rotor_inertia_kgm2"):
        SimDriver(SimParams(rotor_inertia_kgm2=(1e-4, 1e-4, 1e-4)), rig(), RATE_HZ)
    with pytest.raises(DriverError, match="motor_ao"):
        SimDriver(SimParams(channels={"motor_ao": (1, 0)}), sepa("serial"), RATE_HZ)


def test_motor_ao_map_routes_outputs():
    drv = opened(SimParams(channels={"motor_ao": (1, 0)}))
    cycle(drv, (0.1, -0.2))
    act = drv.actuator  # motor A is on AO1
    assert act.requested_units == (-0.2, 0.1)
    assert act.motor_torques_nm[0] < 0.0 < act.motor_torques_nm[1]


def test_rig_and_sepa_serial_through_the_same_driver():
    # the rig: 2 amplifiers; SEPA serial: 3 ideal torque sources, τ1 = τA + τB − τC, τ3 = τC
    rig_drv = opened(SimParams())
    cycle(rig_drv, (0.2, 0.1))
    assert rig_drv.actuator.generalized_torques_nm == pytest.approx(rig_drv.actuator.motor_torques_nm)
    params = SimParams(ideal=True, actuators={"kind": "ideal_torque", "full_scale_nm": 6.5})
    ser = opened(params, sepa("serial"))
    cycle(ser, (0.2, 0.2, 0.1))
    ta, tb, tc = ser.actuator.motor_torques_nm
    assert ser.actuator.generalized_torques_nm == pytest.approx((ta + tb - tc, tc))
    assert ser.true_qd[0] > 0.0


# --- faults ------------------------------------------------------------------------------------


def twins(**params):
    """Two identical drivers (same seed); the first gets the faults."""
    p = SimParams(**params)
    return opened(p), opened(p)


def test_every_fault_kind_is_known():
    assert set(FAULT_KINDS) == {
        "stale",
        "open_wiper",
        "open_tach",
        "noise_burst",
        "read_timeout",
        "write_timeout",
        "disturbance",
        "payload",
        "output_reversed",
        "output_dead",
    }


def test_stale_freezes_volts_and_counter():
    drv = opened(SimParams(initial_qd_rad_s=(2.0, 0.0)))
    collect(drv, 10)
    last = cycle(drv)
    drv.inject("stale", t_end_s=drv.t_s + 0.0045)  # samples t .. t + 4 ms
    frozen = collect(drv, 5)
    for s in frozen:
        assert s.sample_counter == last.sample_counter
        assert np.array_equal(s.volts, last.volts)
    assert [s.t_s for s in frozen] == sorted({s.t_s for s in frozen})  # time keeps advancing
    after = collect(drv, 2)
    assert after[-1].sample_counter == last.sample_counter + 2
    assert not np.array_equal(after[-1].volts, last.volts)


@pytest.mark.parametrize("rail, code", [("high", 2047), ("low", -2048)])
def test_open_wiper_reads_a_rail_and_touches_nothing_else(rail, code):
    faulty, clean = twins(seed=5)
    faulty.inject("open_wiper", channel=1, rail=rail)
    for _ in range(20):
        a, b = cycle(faulty, (0.2, 0.2)).volts, cycle(clean, (0.2, 0.2)).volts
        assert round(a[1] / LSB_V) == code
        assert np.array_equal(np.delete(a, 1), np.delete(b, 1))


def test_open_tach_reads_zero_while_moving():
    faulty, clean = twins(initial_qd_rad_s=(5.0, 3.0))
    faulty.inject("open_tach", channel=3, t_start_s=0.0)
    a, b = cycle(faulty).volts, cycle(clean).volts
    assert abs(b[3]) > 0.3 and abs(a[3]) < 4 * LSB_V
    assert a[2] == b[2] and a[0] == b[0]


def test_noise_burst_adds_noise_on_its_channel_only():
    params = {"sensors": {"quantise": False}, "seed": 11}
    faulty, clean = twins(**params)
    faulty.inject("noise_burst", channel=0, rms_v=0.05, t_start_s=0.0, t_end_s=2.0)
    a = np.array([s.volts for s in collect(faulty, 1500)])
    b = np.array([s.volts for s in collect(clean, 1500)])
    assert np.std(a[:, 0] - b[:, 0]) == pytest.approx(0.05, rel=0.08)
    assert np.array_equal(a[:, 1:], b[:, 1:])
    all_ch, clean2 = twins(**params)
    all_ch.inject("noise_burst", rms_v=0.05)  # no channel: every channel
    diff = np.array([cycle(all_ch).volts - cycle(clean2).volts for _ in range(800)])
    assert np.all(diff.std(axis=0) > 0.04)


def test_read_timeout_raises_then_recovers():
    drv = opened(SimParams(faults=[{"kind": "read_timeout", "t_start_s": 0.005, "t_end_s": 0.008}]))
    collect(drv, 5)
    times = []
    for _ in range(3):
        with pytest.raises(DriverError) as err:
            drv.read(0.0)
        assert err.value.kind == "timeout"
        times.append(drv.t_s)
        drv.safe()
    assert times == pytest.approx([0.005, 0.006, 0.007])  # each failed cycle still takes a period
    assert drv.stats.timeouts == 3
    assert drv.read(0.0).t_s == pytest.approx(0.008)


def test_write_timeout_raises_and_latches_nothing():
    drv = opened(SimParams())
    cycle(drv, (0.1, 0.1))
    before = drv.actuator
    drv.inject("write_timeout", t_end_s=drv.t_s + 0.0015)
    drv.read(0.0)
    with pytest.raises(DriverError) as err:
        drv.write(np.array([0.4, -0.4]), True, 0.0)
    assert err.value.kind == "timeout" and drv.stats.timeouts == 1
    assert drv.actuator == before
    drv.read(0.0)  # the failed cycle's period elapses here
    drv.read(0.0)
    drv.write(np.array([0.4, -0.4]), True, 0.0)
    assert drv.actuator.requested_units == (0.4, -0.4)


def test_disturbance_torque_drives_the_plant():
    params = {"ideal": True, "faults": [{"kind": "disturbance", "t_start_s": 0.1, "torque_nm": (0.02, -0.01)}]}
    drv, clean = twins(**params)
    clean.clear_faults()
    q0 = drv.true_q.copy()
    collect(drv, 100, enable=False)
    assert np.array_equal(drv.true_q, q0)  # nothing before t_start
    assert drv.actuator.disturbance_nm == (0.0, 0.0)
    collect(drv, 50, enable=False)
    collect(clean, 150, enable=False)
    assert drv.actuator.disturbance_nm == (0.02, -0.01)
    assert np.array_equal(clean.true_q, q0)
    qdd = drv.true_model.forward_dynamics(q0, (0.0, 0.0), (0.02, -0.01))
    assert drv.true_q - q0 == pytest.approx(0.5 * qdd * 0.05**2, rel=2e-2)


def test_disturbance_breaks_static_friction_only_above_breakaway():
    small = opened(SimParams())
    small.inject("disturbance", torque_nm=(0.5 * RIG_COULOMB_NM[0], 0.0))
    q0 = small.true_q.copy()
    collect(small, 200, enable=False)
    assert np.array_equal(small.true_q, q0)
    big = opened(SimParams())
    big.inject("disturbance", torque_nm=(2.0 * RIG_COULOMB_NM[0], 0.0))
    collect(big, 200, enable=False)
    assert big.true_q[0] > q0[0]


def test_payload_change_mid_run():
    model = sepa("redundant")
    params = SimParams(
        ideal=True,
        actuators={"kind": "ideal_torque", "full_scale_nm": 6.5},
        faults=[{"kind": "payload", "t_start_s": 0.05, "t_end_s": 0.1, "payload_kg": 1.0}],
    )
    drv = opened(params, model)
    units = (0.05, 0.05, 0.0)
    collect(drv, 50, units)
    assert drv.true_payload_kg == 0.0
    collect(drv, 1, units)
    assert drv.true_payload_kg == 1.0
    heavy = drv.true_model
    assert heavy.a11 == pytest.approx(model.with_tip_payload(1.0).a11)
    # the acceleration under the held torque is the heavy model's
    cycle(drv, units)
    q, qd = drv.true_q, drv.true_qd
    tau = drv.actuator.generalized_torques_nm
    a_heavy = heavy.forward_dynamics(q, qd, tau)
    q_next_expect = q + qd * 1e-3 + 0.5 * a_heavy * 1e-6
    cycle(drv, units)
    assert drv.true_q == pytest.approx(q_next_expect, abs=1e-9)
    collect(drv, 60, units)
    assert drv.true_payload_kg == 0.0  # reverted at t_end_s


def test_payload_in_params_is_the_truth():
    model = sepa("normal")
    drv = SimDriver(SimParams(payload_kg=0.5, actuators={"kind": "ideal_torque", "full_scale_nm": 6.5}), model, RATE_HZ)
    assert drv.true_model.a11 == pytest.approx(model.with_tip_payload(0.5).a11)
    assert drv.true_model.coulomb_nm == (0.0, 0.0)


def test_clear_faults_removes_scheduled_and_injected():
    drv = opened(SimParams(faults=[{"kind": "read_timeout", "t_start_s": 0.0}]))
    drv.inject("open_tach", channel=2)
    assert len(drv.faults) == 2
    drv.clear_faults()
    assert drv.faults == ()
    assert drv.read(0.0).sample_counter == 1


# --- validation --------------------------------------------------------------------------------


def test_unknown_fault_kind_is_refused_with_the_allowed_kinds():
    drv = opened()
    with pytest.raises(ValueError) as err:
        drv.inject("gremlin")
    assert "gremlin" in str(err.value) and "open_wiper" in str(err.value)
    with pytest.raises(ValidationError) as err:
        SimParams(faults=[{"kind": "gremlin"}])
    assert "faults.0" in str(err.value)


def test_bad_fault_channel_names_the_field():
    with pytest.raises(ValidationError) as err:
        SimParams(faults=[{"kind": "open_wiper", "channel": 2}])  # 2 is a tachometer
    assert "faults[0].channel" in str(err.value) and "potentiometer" in str(err.value)
    with pytest.raises(ValidationError) as err:
        SimParams(faults=[{"kind": "noise_burst", "channel": 9, "rms_v": 0.1}])
    assert "channel" in str(err.value)
    drv = opened()
    with pytest.raises(ValueError, match="channel"):
        drv.inject("open_tach", channel=0)  # 0 is a potentiometer
    with pytest.raises(ValidationError, match="channel"):
        drv.inject("stale", channel=1)  # stale has no channel


def test_fault_field_errors():
    with pytest.raises(ValidationError, match="t_end_s"):
        SimParams(faults=[{"kind": "stale", "t_start_s": 2.0, "t_end_s": 1.0}])
    with pytest.raises(ValidationError, match="payload_kg"):
        SimParams(faults=[{"kind": "payload", "payload_kg": -1.0}])
    with pytest.raises(ValidationError, match="rms_v"):
        SimParams(faults=[{"kind": "noise_burst", "channel": 0}])
    with pytest.raises(ValidationError, match="torque_nm"):
        SimParams(faults=[{"kind": "disturbance", "torque_nm": (1.0, 2.0, 3.0)}])


def test_params_defaults_are_the_rigs():
    p = SimParams()
    assert p.initial_q_rad == pytest.approx((math.pi / 4, 3 * math.pi / 4))
    assert p.friction.static_nm == RIG_COULOMB_NM and p.friction.kinetic == RIG_COULOMB_NM
    assert p.friction.viscous_nms == (0.01, 0.01) and p.rotor_inertia_kgm2 == 1.3e-4
    amp = p.actuator_list(2)[0]
    assert (amp.ka_a_per_v, amp.kt_nm_per_a, amp.peak_current_a, amp.continuous_current_a) == (1.2, 0.23, 5.6, 2.2)
    assert p.sensors.pot_rad_per_v == (0.2967, 0.2967) and p.sensors.tach_rad_s_per_v == (7.48, 7.48)
    assert p.sensors.pot_center_rad == pytest.approx((math.pi / 2, math.pi)) and p.sensors.quantise
    assert (p.channels.pot_ai, p.channels.tach_ai, p.channels.drive_enable_bit) == ((0, 1), (2, 3), 0)


def test_ideal_preset_changes_defaults_but_keeps_given_values():
    p = SimParams(ideal=True)
    assert p.rotor_inertia_kgm2 == 0.0 and p.friction.static_nm == (0.0, 0.0) and p.friction.viscous_nms == (0.0, 0.0)
    assert p.sensors.pot_noise_v == p.sensors.tach_noise_v == p.sensors.adc_noise_v == 0.0 and not p.sensors.quantise
    q = SimParams(ideal=True, friction={"static_nm": (0.05, 0.05)}, sensors={"quantise": True})
    assert q.friction.static_nm == (0.05, 0.05) and q.friction.viscous_nms == (0.0, 0.0)
    assert q.sensors.quantise and q.sensors.tach_noise_v == 0.0


def test_params_refuse_unphysical_values():
    with pytest.raises(ValidationError, match="kinetic_nm"):
        SimParams(friction={"static_nm": (0.09, 0.1), "kinetic_nm": (0.2, 0.1)})
    with pytest.raises(ValidationError, match="continuous_current_a"):
        SimParams(actuators={"peak_current_a": 2.0, "continuous_current_a": 3.0})
    with pytest.raises(ValidationError, match="full_scale_nm"):
        SimParams(actuators={"kind": "ideal_torque"})
    with pytest.raises(ValidationError, match="distinct"):
        SimParams(channels={"pot_ai": (0, 1), "tach_ai": (1, 2)})
    with pytest.raises(ValidationError, match="pot_rad_per_v"):
        SimParams(sensors={"pot_rad_per_v": (0.0, 0.3)})
    with pytest.raises(ValidationError, match="bogus"):
        SimParams(bogus=1)
    with pytest.raises(ValidationError, match="integrator_step_s"):
        SimParams(integrator_step_s=0.0)


def test_params_from_a_toml_document():
    import tomllib

    doc = tomllib.loads("""
seed = 9
time_base = "lockstep"
rotor_inertia_kgm2 = [1e-4, 1e-4, 2e-4]
[[actuators]]
kind = "ideal_torque"
full_scale_nm = 6.5
[[actuators]]
kind = "ideal_torque"
full_scale_nm = 6.5
[[actuators]]
kind = "ideal_torque"
full_scale_nm = 3.0
[[faults]]
kind = "open_wiper"
channel = 0
t_start_s = 1.0
t_end_s = 2.0
rail = "low"
[[faults]]
kind = "disturbance"
torque_nm = [0.1, 0.0]
""")
    p = SimParams(**doc)
    drv = SimDriver(p, sepa("redundant"), RATE_HZ)
    assert drv.n_analog_outputs == 3 and p.actuator_list(3)[2].full_scale_nm == 3.0
    assert [f.kind for f in drv.faults] == ["open_wiper", "disturbance"]


def test_actuation_delay_holds_the_previous_outputs_for_part_of_the_period():
    """With a delay d, a new command acts for (period − d) of its cycle: less motion in the first period."""
    from sepa.drivers.base import DriverError
    from sepa.drivers.sim import SimDriver, SimParams
    from sepa.robots import rig

    def first_period_speed(delay):
        d = SimDriver(SimParams(ideal=True, actuation_delay_s=delay), rig(), 100.0)
        d.open()
        d.read(0.0)
        d.write(np.array([0.2, 0.0]), True, 0.0)
        return d.true_qd[0]

    v0, v_half = first_period_speed(0.0), first_period_speed(0.005)
    assert v0 > 0 and v_half == pytest.approx(v0 / 2, rel=1e-6)
    with pytest.raises(DriverError, match="actuation_delay_s"):
        SimDriver(SimParams(actuation_delay_s=0.01), rig(), 100.0)
