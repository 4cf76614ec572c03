"""Each replaced per-cycle function against its frozen pre-rewrite version, on seeded random inputs.

The frozen modules (tests/reference_cycle/frozen) are loaded next to the current ones; every
output must agree to 1e-12 (in practice they are bit-equal: the lean code performs the same
floating-point operations in the same order). The whole-loop comparison is
tests/test_lean_equivalence.py.
"""

from __future__ import annotations

import math
import random

import numpy as np
import pytest

from sepa.drivers.sim import card as card_now
from sepa.drivers.sim import plant as plant_now
from sepa.drivers.sim.faults import SensorEffects
from sepa.drivers.sim.params import SensorParams
from sepa.output_stage import ChannelParams, OutputParams, OutputStage
from sepa.robots import rig, sepa
from sepa.signals import SignalConditioner, SignalParams
from tests.reference_cycle.harness import load_frozen

TOL = 1e-12

plant_old = load_frozen("drivers/sim/plant.py")
card_old = load_frozen("drivers/sim/card.py")
signals_old = load_frozen("daemon/signals.py")
output_old = load_frozen("daemon/output_stage.py")
robots_old = load_frozen("daemon/robots.py")


def close(a, b) -> bool:
    return all(
        (x == y) or (math.isnan(x) and math.isnan(y)) or abs(x - y) <= TOL * max(1.0, abs(x)) for x, y in zip(a, b)
    )


# --- the plant ------------------------------------------------------------------------------------


def _plants(mod, seed: int, cls: str = "Plant", **kw):
    rng = random.Random(seed)
    model = rig().without_friction()
    q0 = (rng.uniform(0.2, 0.8), rng.uniform(1.2, 1.8))
    v0 = (rng.choice([0.0, rng.uniform(-2, 2)]), rng.choice([0.0, rng.uniform(-2, 2)]))
    args = (model, (1.3e-4, 0.0, 1.3e-4), (0.03, 0.025), (0.02, 0.02), (0.002, 0.001), q0, v0, 2.5e-4)
    return getattr(mod, cls)(*args, **kw)


@pytest.mark.parametrize("seed", range(6))
def test_plant_advance_equals_the_frozen_plant(seed):
    """Random held torques around breakaway (stick, slip, stops, reversals), 1 kHz periods."""
    old, new = _plants(plant_old, seed), _plants(plant_now, seed)
    rng = random.Random(100 + seed)
    events = 0
    for k in range(1500):
        if k % 7 == 0:
            t1, t2 = rng.uniform(-0.08, 0.08), rng.uniform(-0.06, 0.06)
            old.set_torque(t1, t2)
            new.set_torque(t1, t2)
        old.advance(1e-3)
        new.advance(1e-3)
        assert close((old.q1, old.q2, old.v1, old.v2), (new.q1, new.q2, new.v1, new.v2)), k
        assert old.stuck == new.stuck and old._k == pytest.approx(new._k, abs=TOL)
        events = old.events
    assert new.events == events > 0  # the runs went through stops and breakaways


def test_plant_with_passive_friction_and_drive_lag_equals_the_frozen_plant():
    from sepa.drivers.sim.params import PlantEffectsParams

    effects = PlantEffectsParams(current_time_constant_s=0.0005)
    kw = {"passive": (0.01, 0.008, 0.0005), "split": True, "effects": effects}
    old = _plants(plant_old, 7, "PassiveFrictionPlant", **kw)
    new = _plants(plant_now, 7, "PassiveFrictionPlant", **kw)
    rng = random.Random(7)
    for k in range(800):
        t1, t2 = rng.uniform(-0.1, 0.1), rng.uniform(-0.1, 0.1)
        old.set_torque(t1, t2)
        new.set_torque(t1, t2)
        old.advance(1e-3)
        new.advance(1e-3)
        assert close((old.q1, old.q2, old.v1, old.v2), (new.q1, new.q2, new.v1, new.v2)), k


def test_free_rk4_is_the_general_step_in_the_free_mode():
    """The closed form against the frozen _rk4 + _eval, state by state (both joints slipping)."""
    rng = random.Random(3)
    p = _plants(plant_old, 3)
    for _ in range(500):
        p._st1 = p._st2 = False
        p._d1, p._d2 = rng.choice([-1.0, 1.0]), rng.choice([-1.0, 1.0])
        p._c1, p._c2 = 0.02 * p._d1, 0.02 * p._d2
        p.tau1, p.tau2 = rng.uniform(-1, 1), rng.uniform(-1, 1)
        p._g = rng.choice([0.0, rng.uniform(-0.5, 0.5)])
        y0 = (rng.uniform(-3, 3), rng.uniform(-3, 3), rng.uniform(-9, 9), rng.uniform(-9, 9))
        k0 = p._eval(*y0)
        h = rng.uniform(1e-5, 1e-3)
        y1 = p._rk4(*y0, k0, h)
        k1 = p._eval(*y1)
        got = plant_now._free_rk4(
            *y0, k0[0], k0[1], h,
            p._a12, p._r12, p._bc, p._g, p._m11, p._m22, p.tau1, p.tau2, p._b1, p._b2, p._c1, p._c2,
        )  # fmt: skip
        assert close(got, (*y1, k1[0], k1[1]))


# --- the sensors ----------------------------------------------------------------------------------


def test_add_gauss_is_random_gauss_draw_for_draw():
    """The written-out Box–Muller against random.Random.gauss, from both parities of its cache."""
    for seed in range(5):
        a, b = random.Random(seed), random.Random(seed)
        if seed % 2:
            a.gauss(0.0, 1.0)
            b.gauss(0.0, 1.0)  # gauss_next now holds the pair's second value
        sigma = [0.001 * (i + 1) for i in range(8)]
        for _ in range(200):
            want = [0.5] * 8
            for ch in range(8):
                want[ch] += a.gauss(0.0, 1.0) * sigma[ch]
            got = [0.5] * 8
            card_now._add_gauss(b, got, sigma)
            assert got == want
        assert a.gauss_next == b.gauss_next  # type: ignore[attr-defined]


@pytest.mark.parametrize("faulty", [False, True])
def test_sensor_chain_sample_equals_the_frozen_chain(faulty):
    from sepa.drivers.sim.params import ChannelMap

    params = SensorParams()
    old = card_old.SensorChain(params, ChannelMap(), 11)
    new = card_now.SensorChain(params, ChannelMap(), 11)
    rng = random.Random(5)
    eff = SensorEffects()
    if faulty:
        eff.forced_v[2] = 0.0
        eff.forced_v[0] = 10.0
        eff.extra_rms_v[1] = 0.05
        eff.any_channel = True
    for _ in range(2000):
        x = (rng.uniform(-4, 4), rng.uniform(-4, 4), rng.uniform(-30, 30), rng.uniform(-30, 30))
        assert new.sample(*x, eff) == old.sample(*x, eff)


# --- signals --------------------------------------------------------------------------------------


@pytest.mark.parametrize("seed", range(3))
def test_signal_conditioner_equals_the_frozen_one(seed):
    """Noisy moving inputs with NaN, rail, out-of-range and repeated samples mixed in."""
    params = SignalParams(position_cutoff_hz=80.0) if seed == 2 else SignalParams()
    old = signals_old.SignalConditioner(params, 1000.0)
    new = SignalConditioner(params, 1000.0)
    rng = random.Random(seed)
    volts = np.zeros(8)
    counter = 0
    for k in range(3000):
        t = k * 1e-3
        volts = np.array(
            [
                3 * math.sin(t * 2) + rng.gauss(0, 0.005),
                2 * math.cos(t * 3) + rng.gauss(0, 0.005),
                1.5 * math.cos(t * 2) + rng.gauss(0, 0.01),
                -1.2 * math.sin(t * 3) + rng.gauss(0, 0.01),
                0.0,
                0.0,
                0.0,
                0.0,
            ]
        )
        r = rng.random()
        if r < 0.01:
            volts[rng.randrange(4)] = math.nan
        elif r < 0.02:
            volts[rng.randrange(4)] = 10.0
        elif r < 0.03:
            volts[rng.randrange(4)] = 12.5
        if rng.random() > 0.02:  # sometimes a repeated counter (stale)
            counter += 1
        a = old.process(t, volts, counter)
        b = new.process(t, volts, counter)
        for name in ("q_raw", "qd_raw", "q", "qd", "pot_speed"):
            assert close(getattr(a, name).tolist(), getattr(b, name).tolist()), (k, name)
        assert (a.fault_mask, [f.describe() for f in a.faults]) == (b.fault_mask, [f.describe() for f in b.faults])
        assert b.q_f == tuple(b.q.tolist()) and b.qd_f == tuple(b.qd.tolist())


# --- the output stage and the motor split -----------------------------------------------------------


@pytest.mark.parametrize("mode", ["rig", "redundant", "serial"])
def test_output_stage_equals_the_frozen_one(mode):
    if mode == "rig":
        model, params = rig(), OutputParams()
    else:
        model = sepa(mode, 1, 0.5, 0.5)
        params = OutputParams(channels=[ChannelParams(actuator="ideal", full_scale_nm=3.0)] * 3)
    old = output_old.OutputStage(output_old.OutputParams.model_validate(params.model_dump()), model)
    new = OutputStage(params, model)
    rng = random.Random(9)
    for _ in range(2000):
        tau = np.array([rng.uniform(-6, 6), rng.uniform(-6, 6)])
        if rng.random() < 0.01:
            tau[rng.randrange(2)] = rng.choice([math.nan, math.inf])
        ja, jb = old.compute(tau), new.compute(tau)
        assert ja.tolist() == jb.tolist() and old.saturation_mask == new.saturation_mask
        for name in ("motor_nm", "command_v", "units", "saturated"):
            a, b = getattr(old, name).tolist(), getattr(new, name).tolist()
            assert close([float(x) for x in a], [float(x) for x in b]), name


@pytest.mark.parametrize("mode", ["redundant", "serial"])
def test_motor_torques_scalar_is_the_array_split(mode):
    model = sepa(mode, 1, 0.5, 0.5)
    frozen = robots_old.RobotModel.motor_torques
    rng = random.Random(4)
    for _ in range(1000):
        t1, t2 = rng.uniform(-9, 9), rng.uniform(-9, 9)
        assert list(model.motor_torques_scalar(t1, t2)) == frozen(model, np.array([t1, t2])).tolist()
    assert rig().motor_torques_scalar(0.25, -0.5) == (0.25, -0.5)
