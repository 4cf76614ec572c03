"""Controller parameters (validation, units in descriptions) and the volts <-> torque gain conversions."""

from __future__ import annotations

import math

import numpy as np
import pytest
from pydantic import BaseModel, ValidationError

from sepa.controllers import (
    CONTROLLER_NAMES,
    ComputedTorqueParams,
    ControllerParams,
    JointState,
    ModulatedPdController,
    ModulatedPdParams,
    NonlinearPidController,
    NonlinearPidParams,
    PhasePlanePdController,
    PhasePlanePdParams,
    PidController,
    PidParams,
    Reference,
    RobustComputedTorqueParams,
    SlidingModeParams,
    units,
)
from sepa.controllers.params import PARAMS_KEYS

RNG = np.random.default_rng(20240611)


# --- parameters ------------------------------------------------------------------------------------


def test_defaults_build_every_sub_model_and_name_alone_switches_law():
    p = ControllerParams()
    for name in CONTROLLER_NAMES:
        sub = getattr(p, PARAMS_KEYS[name])
        assert isinstance(sub, BaseModel)
        switched = ControllerParams(name=name)
        assert switched.law() == sub
    assert ControllerParams.model_validate({"name": "computed-torque"}).law() is not None


def test_unknown_keys_are_refused_at_every_level():
    with pytest.raises(ValidationError, match="gain"):
        ControllerParams.model_validate({"gain": 1})
    with pytest.raises(ValidationError, match="kpp"):
        ControllerParams.model_validate({"pid": {"kpp": [1, 1]}})
    with pytest.raises(ValidationError):
        ControllerParams(name="lqr")


def test_every_field_has_a_description_and_gains_name_their_unit():
    unit_tokens = ("N·m", "1/s", "rad", "dimensionless", "s/rad")
    gain_like = {
        "kp",
        "kd",
        "kv",
        "ki",
        "k",
        "k0",
        "k1",
        "k2",
        "b0",
        "b1",
        "lam",
        "q",
        "disturbance_bound",
        "boundary_layer",
        "min_damping",
        "alpha",
        "integral_limit_nm",
        "integral_limit_rad_s2",
    }
    for key in PARAMS_KEYS.values():
        model = type(getattr(ControllerParams(), key))
        for name, field in model.model_fields.items():
            assert field.description, f"{key}.{name} has no description"
            if name in gain_like:
                assert any(t in field.description for t in unit_tokens), (
                    f"{key}.{name}: no unit in {field.description!r}"
                )


def test_gains_are_two_element_finite_non_negative_lists():
    with pytest.raises(ValidationError, match="at least 2"):
        PidParams(kp=[1.0])
    with pytest.raises(ValidationError, match="at most 2"):
        PidParams(kp=[1.0, 2.0, 3.0])
    with pytest.raises(ValidationError, match="greater than or equal to 0"):
        PidParams(kd=[1.0, -0.1])
    with pytest.raises(ValidationError, match="finite"):
        PidParams(ki=[math.nan, 0.0])
    assert PidParams(kp=[1, 2]).kp == [1.0, 2.0]


def test_routh_hurwitz_refuses_kv_kp_not_above_ki_naming_the_joint_and_condition():
    with pytest.raises(ValidationError) as err:
        ComputedTorqueParams(kp=[100.0, 4.0], kv=[20.0, 20.0], ki=[80.0, 80.0])
    msg = str(err.value)
    assert "joint 2" in msg and "kv·kp > ki" in msg and "Routh" in msg
    with pytest.raises(ValidationError, match="joint 1.*kv·kp > ki"):
        ComputedTorqueParams(kp=[4.0, 100.0], kv=[20.0, 20.0], ki=[80.0, 80.0])  # equality: 80 ≤ 80
    with pytest.raises(ValidationError, match="joint 1.*kv > 0"):
        ComputedTorqueParams(kp=[100.0, 100.0], kv=[0.0, 20.0], ki=[80.0, 80.0])
    with pytest.raises(ValidationError, match="joint 2.*kp > 0 and kv > 0"):
        ComputedTorqueParams(kp=[100.0, 0.0], kv=[20.0, 20.0], ki=[0.0, 0.0])
    # just inside the stable region is accepted, with and without integral
    ComputedTorqueParams(kp=[100.0, 4.01], kv=[20.0, 20.0], ki=[80.0, 80.0])
    ComputedTorqueParams(kp=[100.0, 1.0], kv=[20.0, 0.5], ki=[0.0, 0.0])


def test_model_based_law_parameters_refuse_unusable_values():
    for bad in (0.0, 1.0, -0.2, 1.5):
        with pytest.raises(ValidationError, match="alpha"):
            RobustComputedTorqueParams(alpha=bad)
    RobustComputedTorqueParams(alpha=0.5)
    with pytest.raises(ValidationError, match="greater than 0"):
        RobustComputedTorqueParams(q=[0.0, 3.0])
    with pytest.raises(ValidationError, match="joint 2.*Q̃"):
        SlidingModeParams(q=[1.0, 0.0], disturbance_bound=[0.0, 0.0])
    with pytest.raises(ValidationError, match="greater than 0"):
        SlidingModeParams(boundary_layer=[0.0, 1.0])
    with pytest.raises(ValidationError, match="joint 1.*k0 \\+ k1 > 0"):
        NonlinearPidParams(k0=[0.5, 0.5], k1=[-0.5, 0.5])
    with pytest.raises(ValidationError, match="max_exponent"):
        PhasePlanePdParams(max_exponent=800.0)


def test_params_are_immutable():
    p = ControllerParams()
    with pytest.raises(ValidationError):
        p.name = "feedforward"  # type: ignore[misc]


# --- units ------------------------------------------------------------------------------------------


def test_numeric_example_kp_5_volts_is_4_651_nm_per_rad():
    assert units.volts_gain_to_torque(5.0, "position") == pytest.approx(5 * 0.276 / 0.2967, rel=1e-12)
    assert units.volts_gain_to_torque(5.0, "position") == pytest.approx(4.651, abs=5e-4)
    assert units.volts_gain_to_torque(1.0, "tach_speed") == pytest.approx(0.276 / 7.48, rel=1e-12)
    assert units.volts_gain_to_torque(1.0, "pot_speed") == pytest.approx(0.276 / 0.2967, rel=1e-12)
    assert units.volts_gain_to_torque(2.5, "integral") == pytest.approx(2.5 * 0.276 / 0.2967, rel=1e-12)
    assert units.volts_gain_to_torque([5.0, 3.0], "position", pot_gain=0.3) == pytest.approx([4.6, 2.76])


@pytest.mark.parametrize("kind", ["position", "tach_speed", "pot_speed", "integral"])
def test_gain_conversions_round_trip(kind):
    for _ in range(20):
        v = float(RNG.uniform(0.0, 100.0))
        calib = dict(
            ka=float(RNG.uniform(0.5, 2)),
            kt=float(RNG.uniform(0.1, 0.5)),
            pot_gain=float(RNG.uniform(0.1, 0.5)),
            tach_gain=float(RNG.uniform(2, 10)),
        )
        there = units.volts_gain_to_torque(v, kind, **calib)
        assert units.torque_gain_to_volts(there, kind, **calib) == pytest.approx(v, rel=1e-13)
    with pytest.raises(ValueError, match="unknown gain kind"):
        units.volts_gain_to_torque(1.0, "speed")  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="pot_gain"):
        units.volts_gain_to_torque(1.0, kind, pot_gain=0.0)


def test_source_sets_convert_by_their_unit_status():
    ff = units.source_gains_to_params("feedforward")
    assert ff["kp"] == pytest.approx([5 * 0.276 / 0.2967] * 2)
    assert ff["kv"] == pytest.approx([0.08 * 0.276 / 0.2967, 0.05 * 0.276 / 0.2967])  # V/s: the pot signal
    ct = units.source_gains_to_params("computed-torque")
    assert ct == {"kp": [100.0, 100.0], "kv": [20.0, 20.0], "ki": [80.0, 80.0]}  # rad-domain: unchanged
    sim = units.source_gains_to_params("phase-plane-pd", variant="simulation")
    assert sim == {"kp": [9.0, 9.0], "kv": [4.5, 4.5], "lam": [2.0, 2.0], "k": [2.0, 2.0]}
    with pytest.raises(ValueError, match="speed_signal"):
        units.source_gains_to_params("pid")  # unstated: the caller must say which speed signal
    with pytest.raises(ValueError, match="no source gain set"):
        units.source_gains_to_params("pid", variant="nope")
    tach = units.source_gains_to_params("pid", speed_signal="tach")
    pot = units.source_gains_to_params("pid", speed_signal="pot")
    assert pot["kd"][0] / tach["kd"][0] == pytest.approx(7.48 / 0.2967)
    assert tach["kp"] == pot["kp"]


@pytest.mark.parametrize("speed", ["tach", "pot"])
def test_every_volts_set_is_reproducible_from_its_torque_form(speed):
    for (law, variant), src in units.SOURCE_GAIN_SETS.items():
        if src.units == "rad":
            continue
        torque = units.source_gains_to_params(law, variant=variant, speed_signal=speed)
        back = units.params_to_source_gains(law, torque, speed_signal=speed)
        for name, value in src.gains.items():
            if isinstance(value, str):
                assert back[name] == value
            else:
                want = [float(value)] * 2 if isinstance(value, float) else list(value)
                assert back[name] == pytest.approx(want, rel=1e-13), f"{law}.{name}"


def _volts_state(rng):
    e_v = rng.uniform(-3.0, 3.0, 2)  # position error, sensor volts
    w_v = rng.uniform(-2.0, 2.0, 2)  # speed, tachometer volts
    return e_v, w_v


def _rad_inputs(e_v, w_v):
    q = np.array([1.0, 2.5])
    state = JointState(q=q.copy(), qd=w_v * units.TACH_GAIN_RAD_S_PER_V)
    ref = Reference(q=q + e_v * units.POT_GAIN_RAD_PER_V, qd=np.zeros(2), qdd=np.zeros(2), t_s=0.0)
    return state, ref


def test_converted_nonlinear_sets_give_the_source_volts_law_times_ka_kt():
    """The converted torque law equals ka·kt × the source's law written in sensor/command volts."""
    kakt = units.KA_A_PER_V * units.KT_NM_PER_A
    sat = np.zeros(2, bool)
    mpd = ModulatedPdController(
        ModulatedPdParams(**units.source_gains_to_params("modulated-pd", speed_signal="tach")), None, 200.0
    )
    ppd = PhasePlanePdController(
        PhasePlanePdParams(
            **units.source_gains_to_params("phase-plane-pd", speed_signal="tach"), gravity_compensation=False
        ),
        None,
        200.0,
    )
    for _ in range(50):
        e_v, w_v = _volts_state(RNG)
        state, ref = _rad_inputs(e_v, w_v)
        # modulated PD in volts: u = (3 + 4|e|) e − max(0, 20 − 5|e|) w
        u_v = (3.0 + 4.0 * np.abs(e_v)) * e_v - np.maximum(0.0, 20.0 - 5.0 * np.abs(e_v)) * w_v
        assert mpd.update(0.0, 0.005, state, ref, sat) == pytest.approx(kakt * u_v, rel=1e-9, abs=1e-12)
        # phase-plane PD in volts: u = Kp e − Ω Kv w, Ω = 1 + exp(−k(λ|e| − |w|)) (clip not reached here)
        arg = np.minimum(-40.0 * (0.025 * np.abs(e_v) - np.abs(w_v)), 4.0)
        u_v = np.array([5.0, 3.0]) * e_v - (1.0 + np.exp(arg)) * 14.0 * w_v
        assert ppd.update(0.0, 0.005, state, ref, sat) == pytest.approx(kakt * u_v, rel=1e-9, abs=1e-12)


def test_converted_pid_and_nonlinear_pid_sets_give_the_source_volts_law_times_ka_kt():
    kakt = units.KA_A_PER_V * units.KT_NM_PER_A
    sat = np.zeros(2, bool)
    pid = PidController(
        PidParams(**units.source_gains_to_params("pid", speed_signal="pot"), derivative_on="error"), None, 200.0
    )
    npid = NonlinearPidController(
        NonlinearPidParams(**units.source_gains_to_params("nonlinear-pid", speed_signal="pot")), None, 200.0
    )
    for _ in range(50):
        e_v = RNG.uniform(-3.0, 3.0, 2)
        ed_v = RNG.uniform(-2.0, 2.0, 2)  # de_V/dt, V/s of the potentiometer signal
        q = np.array([1.0, 2.5])
        state = JointState(q=q.copy(), qd=np.zeros(2))
        ref = Reference(
            q=q + e_v * units.POT_GAIN_RAD_PER_V, qd=ed_v * units.POT_GAIN_RAD_PER_V, qdd=np.zeros(2), t_s=0.0
        )
        pid.reset(0.0, state, ref)
        npid.reset(0.0, state, ref)
        assert pid.update(0.0, 0.005, state, ref, sat) == pytest.approx(kakt * (3.0 * e_v + 1.0 * ed_v), rel=1e-9)
        # u = kp K(e) e + kv (K + e K') ė, hyperbolic K0 = K1 = K2 = 0.5 in volts
        k = 0.5 + 0.5 * (1.0 - 1.0 / np.cosh(0.5 * e_v))
        slope = k + 0.5 * e_v * (np.sinh(0.5 * e_v) / np.cosh(0.5 * e_v) ** 2) * 0.5
        assert npid.update(0.0, 0.005, state, ref, sat) == pytest.approx(
            kakt * (3.0 * k * e_v + 1.0 * slope * ed_v), rel=1e-9
        )
