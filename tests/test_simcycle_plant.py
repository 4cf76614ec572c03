"""The plant's lean period (``Plant._advance_plain``) against its general substep loop, bit for bit.

``Plant.advance`` takes ``_advance_plain`` when nothing observes the substeps (no analogue filters)
and no drive dynamics are on; with an observer it runs ``_prepare()`` then ``_substep(h)`` per
substep, the general path. A no-op observer therefore selects the general path on an otherwise
identical plant, and every state after every interval must be equal (``==``, not close): the
lean code performs the same float operations in the same order. The frozen pre-rewrite plant is
compared in tests/test_lean_units.py and, through the whole loop, tests/test_lean_equivalence.py.

Inputs (seeded): torques around breakaway (stuck joints, breakaway, stops, reversals inside a
step), torques held over several intervals (no mode decision due) and changed every interval
(the slip-on shortcut), a frictionless joint, gravity, a payload change mid-run, intervals of
varying length and a changed max_step_s (the cached substep split).
"""

from __future__ import annotations

import dataclasses
import random

import pytest

from sepa.drivers.sim import plant as plant_now
from sepa.robots import rig
from tests.reference_cycle.harness import load_frozen

plant_old = load_frozen("drivers/sim/plant.py")


def _noop(h, q1, q2, r1, r2) -> None:
    """An observer that observes nothing: it makes advance() take the general substep loop."""


def _model(gravity: float = 0.0):
    return dataclasses.replace(rig().without_friction(), gravity_nm=gravity)


def _pair(seed: int, *, gravity: float = 0.0, static=(0.03, 0.025), module=plant_now):
    """(lean plant, general plant): the same state and parameters; the second one observed."""
    rng = random.Random(seed)
    q0 = (rng.uniform(0.2, 0.8), rng.uniform(1.2, 1.8))
    v0 = (rng.choice([0.0, rng.uniform(-2, 2)]), rng.choice([0.0, rng.uniform(-2, 2)]))
    args = (_model(gravity), (1.3e-4, 0.0, 1.3e-4), static, (0.02, 0.02), (0.002, 0.001), q0, v0, 2.5e-4)
    lean, general = plant_now.Plant(*args), module.Plant(*args)
    general.observers.append(_noop)
    return lean, general


def _state(p) -> tuple:
    return (p.q1, p.q2, p.v1, p.v2, p.stuck, p._d1, p._d2, p._c1, p._c2, p._k, p.tau1, p.tau2)


def _drive(lean, general, seed: int, n: int, *, scale=(0.08, 0.06), hold=7, dts=(1e-3,), payload_at=None):
    rng = random.Random(1000 + seed)
    for k in range(n):
        if k % hold == 0:
            t1, t2 = rng.uniform(-scale[0], scale[0]), rng.uniform(-scale[1], scale[1])
            lean.set_torque(t1, t2)
            general.set_torque(t1, t2)
        if payload_at is not None and k == payload_at:
            heavier = rig().without_friction().with_tip_payload(0.3)
            lean.set_model(heavier)
            general.set_model(heavier)
        dt = rng.choice(dts)
        lean.advance(dt)
        general.advance(dt)
        assert _state(lean) == _state(general), (seed, k)
    return lean.events


@pytest.mark.parametrize("seed", range(8))
def test_lean_period_is_the_general_loop_around_breakaway(seed):
    """Torques held for 7 intervals around the breakaway torques: stick, slip, stops, reversals."""
    lean, general = _pair(seed)
    events = _drive(lean, general, seed, 1500)
    assert general.events == events > 0  # the runs went through stops and breakaways


@pytest.mark.parametrize("seed", range(4))
def test_lean_period_is_the_general_loop_with_a_new_torque_every_interval(seed):
    """Large torques changed every interval: both joints slip nearly always (the shortcut past
    the mode decision), with reversals through zero speed."""
    lean, general = _pair(seed)
    _drive(lean, general, seed, 2000, scale=(0.6, 0.5), hold=1)


def test_lean_period_with_gravity_a_frictionless_joint_and_a_payload_change():
    lean, general = _pair(11, gravity=0.35, static=(0.03, 0.0))
    _drive(lean, general, 11, 1500, scale=(0.4, 0.3), hold=3, payload_at=700)
    assert lean._has_friction == (True, False)


def test_lean_period_over_intervals_of_varying_length_and_a_changed_substep():
    """The substep split is cached per interval: a new interval or max_step_s recomputes it."""
    lean, general = _pair(5)
    _drive(lean, general, 5, 600, scale=(0.3, 0.3), hold=2, dts=(1e-3, 2e-4, 3.3e-3, 1e-3, 1e-3))
    lean.max_step_s = general.max_step_s = 1e-4
    _drive(lean, general, 6, 300, scale=(0.3, 0.3), hold=2, dts=(1e-3, 7e-4))
    n, h = lean._split
    assert lean._split_step == 1e-4 and n * h == pytest.approx(lean._split_dt)


@pytest.mark.parametrize("seed", range(3))
def test_lean_period_is_the_frozen_plant_with_gravity_and_a_new_torque_every_interval(seed):
    """Against the pre-rewrite plant (tests/reference_cycle/frozen), where these cases are not
    covered by tests/test_lean_units.py: gravity on, the torque changed every interval."""
    lean, frozen = _pair(seed, gravity=0.2, module=plant_old)
    frozen.observers.clear()  # the frozen plant's own plain path
    _drive(lean, frozen, seed, 1500, scale=(0.5, 0.4), hold=1)


@pytest.mark.parametrize("hold", [1, 5])
def test_the_pending_end_point_evaluation_is_the_one_the_general_loop_makes(hold):
    """A lean period leaves q̈ at its end unevaluated (``_k`` evaluates it when read); here it is
    read only every 50 intervals, so most periods start from a pending one (torque held) or
    replace it (new torque) — the states must still be the general loop's, bit for bit."""
    lean, general = _pair(13)
    rng = random.Random(13)
    pending = 0
    for k in range(1500):
        if k % hold == 0:
            t1, t2 = rng.uniform(-0.3, 0.3), rng.uniform(-0.3, 0.3)
            lean.set_torque(t1, t2)
            general.set_torque(t1, t2)
        lean.advance(1e-3)
        general.advance(1e-3)
        pending += lean._kv is None
        assert (lean.q1, lean.q2, lean.v1, lean.v2, lean.stuck) == (
            general.q1,
            general.q2,
            general.v1,
            general.v2,
            general.stuck,
        )
        if k % 50 == 49:
            assert lean._k == general._k and lean.accelerations() == general.accelerations()
            assert lean.holding_torque_nm() == general.holding_torque_nm()
    assert pending > 1000
