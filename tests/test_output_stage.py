"""Output stage: torque → volts → card units, clamp, saturation flags, three-motor splits."""

import math

import numpy as np
import pytest

from sepa.output_stage import ChannelParams, OutputParams, OutputStage
from sepa.robots import rig, sepa

KAKT = 1.2 * 0.23  # N·m per command volt on the rig


def test_torque_to_card_units_below_the_amplifier_limit():
    out = OutputStage(OutputParams(), rig())
    sat = out.compute(np.array([0.276, -0.138]))
    assert out.command_v == pytest.approx([1.0, -0.5])
    assert out.units == pytest.approx([0.1, -0.05])
    assert not sat.any() and out.saturation_mask == 0


def test_amplifier_peak_current_saturates_before_the_card():
    out = OutputStage(OutputParams(), rig())
    peak_v = 5.6 / 1.2  # ≈ 4.67 V: the amplifier's peak current
    sat = out.compute(np.array([2.0, -0.5]))  # 2 N·m asks for 7.2 V
    assert out.command_v[0] == pytest.approx(2.0 / KAKT)
    assert out.units[0] == pytest.approx(peak_v / 10)
    assert sat.tolist() == [True, False]
    assert out.saturation_mask == 0b01
    assert out.peak_torque_nm[0] == pytest.approx(5.6 * 0.23)


def test_card_clamp_holds_for_huge_and_non_finite_commands():
    params = OutputParams(channels=[ChannelParams(actuator="ideal", full_scale_nm=5.0)] * 2)
    out = OutputStage(params, rig())
    out.compute(np.array([1e9, -1e9]))
    assert out.units.tolist() == [1.0, -1.0]
    out.compute(np.array([math.nan, math.inf]))
    assert out.units.tolist() == [0.0, 0.0]
    assert out.saturated.all()


def test_ideal_source_full_scale():
    params = OutputParams(channels=[ChannelParams(actuator="ideal", full_scale_nm=50.0)] * 3)
    out = OutputStage(params, sepa("redundant", 1, 0.5, 0.5))
    out.compute(np.array([3.0, 1.5]))
    # minimum-norm split: A = (2τ1+τ2)/3, B = (τ1+2τ2)/3, C = (τ1−τ2)/3
    assert out.motor_nm == pytest.approx([2.5, 2.0, 0.5])
    assert out.units == pytest.approx([0.05, 0.04, 0.01])


def test_three_motor_saturation_flags_both_joints():
    params = OutputParams(channels=[ChannelParams(actuator="ideal", full_scale_nm=1.0)] * 3)
    out = OutputStage(params, sepa("serial", 1, 0.5, 0.5))
    sat = out.compute(np.array([-1.5, 2.0]))  # A = B = (τ1+τ3)/2 = 0.25, C = τ3 = 2 N·m > full scale
    assert out.saturated.tolist() == [False, False, True]
    assert sat.tolist() == [True, True]


def test_reversed_channel_sign():
    params = OutputParams(channels=[ChannelParams(sign=-1), ChannelParams()])
    out = OutputStage(params, rig())
    out.compute(np.array([0.276, 0.276]))
    assert out.units == pytest.approx([-0.1, 0.1])


def test_channel_count_must_match_the_robot():
    with pytest.raises(ValueError, match="3 motors"):
        OutputStage(OutputParams(), sepa("redundant"))


def test_zero_is_the_safe_output():
    out = OutputStage(OutputParams(), rig())
    out.compute(np.array([5.0, 5.0]))
    out.zero()
    assert out.units.tolist() == [0.0, 0.0] and out.saturation_mask == 0


from hypothesis import given, settings  # noqa: E402
from hypothesis import strategies as st  # noqa: E402

_any_torque = st.one_of(st.floats(allow_nan=True, allow_infinity=True), st.floats(-1e6, 1e6))


@settings(max_examples=300, deadline=None, derandomize=True)
@given(
    tau=st.tuples(_any_torque, _any_torque),
    robot=st.sampled_from(["rig", "normal", "redundant", "serial"]),
    ideal=st.booleans(),
)
def test_no_torque_gets_past_the_clamps(tau, robot, ideal):
    """Whatever the law asks (huge, infinite, NaN), every written value is finite, within the card's
    ±1 and within the amplifier's (or ideal source's) limit, and saturation is flagged when clipped."""
    model = rig() if robot == "rig" else sepa(robot, 1, 0.5, 0.5)
    n = model.n_motors
    if ideal or robot != "rig":
        params = OutputParams(channels=[ChannelParams(actuator="ideal", full_scale_nm=5.0)] * n)
    else:
        params = OutputParams()
    out = OutputStage(params, model)
    out.compute(np.array(tau, dtype=float))
    units = np.asarray(out.units)
    assert np.all(np.isfinite(units)) and np.all(np.abs(units) <= 1.0)
    limit_units = np.array([ch.limit_v for ch in params.channels]) / 10.0  # the channel's limit, V → units
    assert np.all(np.abs(units) <= limit_units + 1e-12)
    clipped = ~np.isclose(units, np.where(np.isfinite(out.command_v), np.asarray(out.command_v) / 10.0, np.nan))
    assert np.all(np.asarray(out.saturated)[clipped])
