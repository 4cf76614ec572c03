"""Guards: each trips on its condition, latches with its reason, and clears only on reset."""

import math

import pytest
from pydantic import ValidationError

from sepa.guards import GUARD_BITS, GuardParams, Guards, LimitParams
from sepa.robots import rig, sepa


def make(rate=1000.0, **kw):
    return Guards(LimitParams(), GuardParams(**kw), rig().singularity_measure, rate)


def test_nominal_state_trips_nothing():
    g = make()
    g.check_state(0.0, (math.pi / 2, math.pi), (0.5, -0.5))
    g.check_timing(0.0, 0, 0.001)
    g.check_outputs(0.0, (0.1, 0.1), 0)
    assert not g.tripped and g.trips == []


def test_singularity_margin_trips_and_latches():
    g = make()
    g.check_state(1.25, (1.0, 1.05), (0.0, 0.0))  # θ2 − θ1 = 0.05 rad
    assert g.tripped and g.mask == 1 << GUARD_BITS["singularity"]
    assert g.trips[0].guard == "singularity" and g.trips[0].t_s == 1.25
    assert "below the margin" in g.trips[0].reason
    g.check_state(1.3, (math.pi / 2, math.pi), (0.0, 0.0))  # back to a good state: still latched
    assert g.tripped and len(g.trips) == 1
    cleared = g.reset()
    assert [t.guard for t in cleared] == ["singularity"] and not g.tripped


def test_serial_mode_guard_uses_its_own_coordinates():
    serial = sepa("serial")
    g = Guards(LimitParams(q_min_rad=(-3, -3), q_max_rad=(3, 3)), GuardParams(), serial.singularity_measure, 1000)
    g.check_state(0.0, (0.5, 0.5 + math.pi / 2), (0, 0))  # θ3 − θ1 = π/2: the serial arm is well-conditioned
    assert not g.tripped
    g.check_state(0.0, (0.5, 0.52), (0, 0))  # θ3 ≈ θ1: the serial arm's own singularity
    assert g.trips[0].guard == "singularity"


def test_joint_and_speed_limits():
    g = make()
    g.check_state(0.0, (3.5, math.pi), (0.0, 9.0))
    kinds = sorted(t.guard for t in g.trips)
    assert kinds == ["joint_limit", "speed_limit"]
    assert "joint 1" in g.trips[0].reason


def test_nonfinite_input_and_output():
    g = make()
    g.check_state(0.0, (math.nan, 1.0), (0.0, 0.0))
    assert g.trips[0].guard == "nonfinite"
    g2 = make()
    g2.check_outputs(0.0, (math.inf, 0.0), 0)
    assert g2.trips[0].guard == "nonfinite"


def test_one_late_cycle_is_counted_not_tripped():
    g = make(max_consecutive_missed=3)
    g.check_timing(0.0, 1, 0.0)
    g.check_timing(0.0, 2, 0.0)
    assert not g.tripped
    g.check_timing(0.0, 3, 0.0)
    assert g.trips[0].guard == "timing"


def test_input_age_budget():
    g = make(max_input_age_s=0.01)
    g.check_timing(0.0, 0, 0.011)
    assert g.trips[0].guard == "timing" and "old" in g.trips[0].reason


def test_saturation_held_too_long():
    g = make(rate=100.0, saturation_hold_s=0.05)  # 5 cycles
    for _ in range(4):
        g.check_outputs(0.0, (1.0, 1.0), 0b1)
    g.check_outputs(0.0, (1.0, 1.0), 0)  # a break resets the count
    for _ in range(4):
        g.check_outputs(0.0, (1.0, 1.0), 0b1)
    assert not g.tripped
    g.check_outputs(0.0, (1.0, 1.0), 0b1)
    assert g.trips[0].guard == "saturation"


def test_limits_are_validated():
    with pytest.raises(ValidationError, match="q_min_rad"):
        LimitParams(q_min_rad=(2.0, 0.0), q_max_rad=(1.0, 4.0))
    with pytest.raises(ValidationError, match="plan_singularity_margin"):
        LimitParams(singularity_margin=0.3, plan_singularity_margin=0.2)
