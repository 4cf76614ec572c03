"""The loop-cycle pass's float paths against their frozen versions, on seeded random inputs.

Computed torque's ``update_f`` (and ``update``, now its wrapper) against the frozen law
(tests/reference_cycle/frozen/daemon/controllers), the output stage's ``compute_f`` and its float
lists against the frozen stage, the signal conditioner's inlined filter sections (and the
multi-section path it keeps) against the frozen conditioner, and the rule that picks a law's
float update (``controllers.base.float_update``). Every output must agree to 1e-12; in practice
they are bit-equal (the same floating-point operations in the same order). The whole-loop
comparison is tests/test_lean_equivalence.py.
"""

from __future__ import annotations

import importlib.util
import math
import random
import sys

import numpy as np
import pytest

from sepa.controllers import CONTROLLER_CLASSES
from sepa.controllers.base import JointState, Reference, float_update
from sepa.controllers.computed_torque import ComputedTorqueController
from sepa.controllers.params import ComputedTorqueParams
from sepa.output_stage import ChannelParams, OutputParams, OutputStage
from sepa.robots import rig, sepa
from sepa.signals import SignalConditioner, SignalParams, TachCheckParams
from tests.reference_cycle.harness import FROZEN, load_frozen

TOL = 1e-12

signals_old = load_frozen("daemon/signals.py")
output_old = load_frozen("daemon/output_stage.py")


def _frozen_law():
    """The frozen computed_torque module, as a submodule of the current sepa.controllers (its
    relative imports of .base/.params resolve to the current package, whose ModelTerms and Integral
    the pass left as they were)."""
    name = "sepa.controllers._frozen_computed_torque"
    if name not in sys.modules:
        spec = importlib.util.spec_from_file_location(name, FROZEN / "daemon/controllers/computed_torque.py")
        assert spec is not None and spec.loader is not None
        mod = importlib.util.module_from_spec(spec)
        sys.modules[name] = mod
        spec.loader.exec_module(mod)
    return sys.modules[name].ComputedTorqueController


def close(a, b) -> bool:
    return all(
        (x == y) or (math.isnan(x) and math.isnan(y)) or abs(x - y) <= TOL * max(1.0, abs(x)) for x, y in zip(a, b)
    )


# --- computed torque ---------------------------------------------------------------------------------

LAW_VARIANTS = {
    "default": {},
    "exact-sign": {"friction_sign_band_rad_s": 0.0},
    "reference-friction": {"friction_speed": "reference"},
    "no-friction": {"include_friction": False},
    "clamped-integral": {"integral_limit_rad_s2": 0.5},
    "no-anti-windup": {"anti_windup": False},
    "no-integral": {"ki": [0.0, 0.0], "kp": [100.0, 100.0], "kv": [20.0, 20.0]},
}
MODELS = {
    "rig": rig,
    "serial": lambda: sepa("serial", 1, 0.5, 0.5),
    "redundant": lambda: sepa("redundant", 2, 0.5, 0.5),
}


@pytest.mark.parametrize("model_name", list(MODELS))
@pytest.mark.parametrize("variant", list(LAW_VARIANTS))
def test_computed_torque_update_f_equals_the_frozen_law(variant, model_name):
    """Random states around rest (speeds inside and beyond the friction band, exact zeros), random
    saturation flags (anti-windup), dt = 0 cycles (a torque ramp), NaN inputs (a law's NaN output)."""
    model = MODELS[model_name]()
    params = ComputedTorqueParams(**LAW_VARIANTS[variant])
    old = _frozen_law()(params, model, 1000.0)
    new = ComputedTorqueController(params, model, 1000.0)
    rng = random.Random(hash((variant, model_name)) & 0xFFFF)
    for k in range(1500):

        def speed():
            return rng.choice([0.0, rng.uniform(-0.08, 0.08), rng.uniform(-3, 3)])

        q = (rng.uniform(0.3, 1.2), rng.uniform(1.5, 2.6))
        qd = (speed(), speed())
        r = (q[0] + rng.gauss(0, 0.05), q[1] + rng.gauss(0, 0.05))
        rd = (speed(), speed())
        rdd = (rng.uniform(-20, 20), rng.uniform(-20, 20))
        if rng.random() < 0.01:
            q = (math.nan, q[1])
        sat = np.array([rng.random() < 0.2, rng.random() < 0.2])
        dt = 0.0 if rng.random() < 0.05 else 1e-3
        state = JointState(np.array(q), np.array(qd))
        ref = Reference(np.array(r), np.array(rd), np.array(rdd), k * 1e-3)
        a = old.update(k * 1e-3, dt, state, ref, sat).tolist()
        if k % 2:
            b = list(new.update_f(k * 1e-3, dt, q, qd, r, rd, rdd, k * 1e-3, sat))
        else:
            b = new.update(k * 1e-3, dt, state, ref, sat).tolist()
        assert close(a, b), (k, a, b)
        assert close((old._integral.i1, old._integral.i2), (new._integral.i1, new._integral.i2)), k
        assert close((old._last1, old._last2), (new._last1, new._last2)), k
        if math.isnan(q[0]):  # the frozen law's integral went NaN as well: start both again
            old.reset(0.0, JointState(np.zeros(2), np.zeros(2)), ref)
            new.reset(0.0, JointState(np.zeros(2), np.zeros(2)), ref)


def test_float_update_only_where_it_is_the_update_in_use():
    model = rig()
    params = ComputedTorqueParams()
    law = ComputedTorqueController(params, model, 1000.0)
    assert float_update(law) == law.update_f

    class OwnUpdate(ComputedTorqueController):  # e.g. a test's law that goes NaN
        def update(self, t_s, dt_s, state, reference, saturated):
            return super().update(t_s, dt_s, state, reference, saturated) * 2.0

    assert float_update(OwnUpdate(params, model, 1000.0)) is None

    class Both(OwnUpdate):
        def update_f(self, *args):
            return (0.0, 0.0)

        def update(self, t_s, dt_s, state, reference, saturated):
            return np.zeros(2)

    both = Both(params, model, 1000.0)
    assert float_update(both) == both.update_f
    patched = ComputedTorqueController(params, model, 1000.0)
    patched.update = lambda *a: np.zeros(2)  # type: ignore[method-assign]
    assert float_update(patched) is None
    pid = CONTROLLER_CLASSES["pid"](CONTROLLER_CLASSES["pid"].params_type(), model, 1000.0)
    assert float_update(pid) is None  # no float form: the loop calls update with arrays
    assert float_update(object()) is None


# --- the output stage ------------------------------------------------------------------------------


@pytest.mark.parametrize("mode", ["rig", "redundant", "serial"])
def test_output_stage_compute_f_and_its_float_lists_equal_the_frozen_stage(mode):
    if mode == "rig":
        model, params = rig(), OutputParams()
    else:
        model = sepa(mode, 1, 0.5, 0.5)
        params = OutputParams(channels=[ChannelParams(actuator="ideal", full_scale_nm=3.0)] * 3)
    old = output_old.OutputStage(output_old.OutputParams.model_validate(params.model_dump()), model)
    new = OutputStage(params, model)
    rng = random.Random(11)
    for k in range(3000):
        t1, t2 = rng.uniform(-6, 6), rng.uniform(-6, 6)
        if rng.random() < 0.01:
            t1 = rng.choice([math.nan, math.inf, -math.inf])
        ja = old.compute(np.array([t1, t2]))
        jb = new.compute_f(t1, t2)
        assert ja.tolist() == jb.tolist() and old.saturation_mask == new.saturation_mask, k
        for arr_name, list_name in (("motor_nm", "motor_f"), ("command_v", "command_f"), ("units", "units_f")):
            a = getattr(old, arr_name).tolist()
            assert close(a, getattr(new, arr_name).tolist()), (k, arr_name)
            assert close(a, list(getattr(new, list_name))) and len(getattr(new, list_name)) == new.n, (k, list_name)
        assert old.saturated.tolist() == new.saturated.tolist()
        if k % 100 == 0:
            old.zero()
            new.zero()
            assert list(new.motor_f) == new.command_f == new.units_f == [0.0] * new.n


# --- signals: inlined sections and the multi-section path --------------------------------------------

SIGNAL_VARIANTS = {
    "order-2-position-filter": dict(tach_filter_order=2, position_cutoff_hz=60.0, position_filter_order=2),
    "order-4-tach": dict(tach_filter_order=4),
    "order-3-everything": dict(
        tach_filter_order=3, pot_speed_filter_order=3, position_cutoff_hz=40.0, position_filter_order=3
    ),
    "tight-tach-check": dict(tach_check=TachCheckParams(persist_cycles=3, max_disagreement_rad_s=0.05)),
}


@pytest.mark.parametrize("variant", list(SIGNAL_VARIANTS))
def test_signal_conditioner_equals_the_frozen_one_for_every_filter_shape(variant):
    """Moving inputs with NaN, rail, out-of-range, repeated samples, an open tachometer stretch and
    a disagreeing one; single- and multi-section filters."""
    params = SignalParams(**SIGNAL_VARIANTS[variant])
    old = signals_old.SignalConditioner(signals_old.SignalParams.model_validate(params.model_dump()), 1000.0)
    new = SignalConditioner(params, 1000.0)
    one_section = all(o <= 2 for o in (params.tach_filter_order, params.pot_speed_filter_order)) and (
        params.position_cutoff_hz is None or params.position_filter_order <= 2
    )
    assert new._inline == one_section
    rng = random.Random(len(variant))
    counter = 0
    faults = 0
    for k in range(2500):
        t = k * 1e-3
        volts = np.array(
            [
                3 * math.sin(t * 4) + rng.gauss(0, 0.005),
                2 * math.cos(t * 5) + rng.gauss(0, 0.005),
                1.6 * math.cos(t * 4) + rng.gauss(0, 0.01),
                -1.3 * math.sin(t * 5) + rng.gauss(0, 0.01),
                0.0,
                0.0,
            ]
        )
        if 800 <= k < 900:
            volts[2] = 0.0  # joint 1's tachometer open while it moves
        if 1500 <= k < 1600:
            volts[3] *= 1.8  # joint 2's tachometer reads 80 % high
        r = rng.random()
        if r < 0.01:
            volts[rng.randrange(4)] = math.nan
        elif r < 0.02:
            volts[rng.randrange(4)] = 9.99
        elif r < 0.03:
            volts[rng.randrange(4)] = -12.0
        if rng.random() > 0.03:
            counter += 1
        a = old.process(t, volts, counter)
        b = new.process(t, volts, counter)
        for name in ("q_raw", "qd_raw", "q", "qd", "pot_speed"):
            assert close(getattr(a, name).tolist(), getattr(b, name).tolist()), (k, name)
        assert (a.fault_mask, [f.describe() for f in a.faults]) == (b.fault_mask, [f.describe() for f in b.faults])
        faults |= b.fault_mask
        if k == 1200:  # a restart from one sample: the inlined sections run on the filters' reset state
            old.reset(volts)
            new.reset(volts)
    assert faults & (1 << 5) or faults & (1 << 7)  # the cross-check fired (open tach or mismatch)


# --- the reference in floats ------------------------------------------------------------------------


def _trajectories():
    from sepa.trajectories import (
        MovingStartQuintic,
        PointToPointTrajectory,
        SineTrajectory,
        StepsTrajectory,
        shifted,
    )

    sine = SineTrajectory(0.9, offset_rad=(1.0, 2.0), amplitude_rad=(0.3, 0.2))
    bounded = SineTrajectory(2.1, offset_rad=(0.8, 2.2), amplitude_rad=(0.25, 0.35), duration_s=1.7)
    return {
        "sine": sine,
        "sine-bounded": bounded,
        "sine-shifted": shifted(bounded, 0.4),
        "sine-shifted-twice": shifted(shifted(sine, 0.3), -0.1),
        "point-to-point": PointToPointTrajectory((0.5, 2.0), (1.0, 1.6), 1.2),
        "moving-start": MovingStartQuintic((0.5, 2.0), (0.3, -0.2), (1.0, 1.6), 1.2),
        "steps": StepsTrajectory((0.5, 2.0), [(0.7, 1.8), (0.6, 2.1)], 0.5),
    }


@pytest.mark.parametrize("name", list(_trajectories()))
def test_trajectory_sample_f_equals_the_frozen_sample(name):
    """Before the start, along the motion, at and after the end: the floats are the frozen arrays' values."""
    trajectories_old = load_frozen("daemon/trajectories.py")
    from sepa.trajectories import float_sample

    now = _trajectories()[name]
    old = _frozen_trajectories(trajectories_old)[name]
    f = float_sample(now)
    rng = random.Random(name)
    times = [-0.5, -1e-9, 0.0, 1.2, 1.7, 2.1, 2.1 + 1e-9, 9.0] + [rng.uniform(-0.3, 3.0) for _ in range(2000)]
    for t in times:
        q, qd, qdd = old.sample(t)
        expect = [*q.tolist(), *qd.tolist(), *qdd.tolist()]
        assert close(expect, list(f(t))), (t, expect, f(t))
        assert close(expect, list(now.sample_f(t))), t


def _frozen_trajectories(mod):
    sine = mod.SineTrajectory(0.9, offset_rad=(1.0, 2.0), amplitude_rad=(0.3, 0.2))
    bounded = mod.SineTrajectory(2.1, offset_rad=(0.8, 2.2), amplitude_rad=(0.25, 0.35), duration_s=1.7)
    return {
        "sine": sine,
        "sine-bounded": bounded,
        "sine-shifted": mod.shifted(bounded, 0.4),
        "sine-shifted-twice": mod.shifted(mod.shifted(sine, 0.3), -0.1),
        "point-to-point": mod.PointToPointTrajectory((0.5, 2.0), (1.0, 1.6), 1.2),
        "moving-start": mod.MovingStartQuintic((0.5, 2.0), (0.3, -0.2), (1.0, 1.6), 1.2),
        "steps": mod.StepsTrajectory((0.5, 2.0), [(0.7, 1.8), (0.6, 2.1)], 0.5),
    }


def test_float_sample_uses_a_subclass_s_own_sample_and_the_active_reference_agrees():
    from sepa.loop import ActiveReference
    from sepa.trajectories import SineTrajectory, float_sample, shifted

    class Jumping(SineTrajectory):  # overrides sample alone, as a test's reference does
        def sample(self, t_s):
            q, qd, qdd = super().sample(t_s)
            return q + (1.0 if t_s > 0.5 else 0.0), qd, qdd

    jump = Jumping(0.9, offset_rad=(1.0, 2.0), amplitude_rad=(0.3, 0.2))
    for tr in (jump, shifted(jump, 0.2)):
        f = float_sample(tr)
        for t in (0.1, 0.9):
            q, qd, qdd = tr.sample(t)
            assert list(f(t)) == [*q.tolist(), *qd.tolist(), *qdd.tolist()], t
    ref = ActiveReference(jump, 0.25, "jump")
    for t in (0.0, 0.3, 1.0):
        q, qd, qdd, tr_ = ref.sample(t)
        assert list(ref.sample_f(t)) == [*q.tolist(), *qd.tolist(), *qdd.tolist(), tr_]
    ref.hold_q = np.array([0.7, 1.9])  # ControlLoop.hold: the same object, now a hold
    q, qd, qdd, tr_ = ref.sample(2.0)
    assert list(ref.sample_f(2.0)) == [*q.tolist(), *qd.tolist(), *qdd.tolist(), tr_] == [0.7, 1.9, 0, 0, 0, 0, 1.75]
