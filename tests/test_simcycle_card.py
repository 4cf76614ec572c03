"""The simulated card's lean sampling and amplifier heating against the general code and the frozen card.

``SensorChain.sample_clean`` is ``sample(…, no effects)`` in one pass (noise and quantisation
fused per Box–Muller pair); ``Amplifier.heat`` keeps its decay factor while dt repeats. Both must
give the same values (``==``) as the general path and as the pre-rewrite card
(tests/reference_cycle/frozen/drivers/sim/card.py), on seeded inputs that reach the pot rails,
the A/D's clipping and code edges, and, for heat, the foldback's trip and release.
"""

from __future__ import annotations

import math
import random

import pytest

from sepa.drivers.sim import card as card_now
from sepa.drivers.sim.faults import _NO_EFFECTS, SensorEffects
from sepa.drivers.sim.params import AmplifierParams, AnalogFilterParams, ChannelMap, SensorParams
from tests.reference_cycle.harness import load_frozen

card_old = load_frozen("drivers/sim/card.py")


def _inputs(rng: random.Random):
    """(q1, q2, v1, v2): mostly in range, sometimes past the pot rails or the A/D's ±10 V."""
    r = rng.random()
    if r < 0.1:
        return (rng.uniform(-9, 9), rng.uniform(-9, 9), rng.uniform(-120, 120), rng.uniform(-120, 120))
    if r < 0.15:  # exactly on a code edge before the noise (noise-free channels show it)
        return (1.5707963267948966, 3.141592653589793, 7.48 * card_now.LSB_V * 3.5, 0.0)
    return (rng.uniform(-4, 4), rng.uniform(-4, 4), rng.uniform(-30, 30), rng.uniform(-30, 30))


CHAINS = {
    "default": (SensorParams(), ChannelMap(), None),
    "permuted-channels": (SensorParams(), ChannelMap(pot_ai=(5, 2), tach_ai=(7, 0)), None),
    "noise-free-pots": (SensorParams(pot_noise_v=0.0, adc_noise_v=0.0), ChannelMap(), None),
    "analog-filters": (
        SensorParams(),
        ChannelMap(),
        AnalogFilterParams(pot_cutoff_hz=(200.0, 150.0), tach_cutoff_hz=(50.0, 50.0)),
    ),
    # the fall-backs to sample(): no noise at all, no quantisation
    "noiseless": (SensorParams(pot_noise_v=0.0, tach_noise_v=0.0, adc_noise_v=0.0), ChannelMap(), None),
    "unquantised": (SensorParams(quantise=False), ChannelMap(), None),
}


def _chain(mod, name: str, seed: int):
    sensors, channels, analog = CHAINS[name]
    chain = mod.SensorChain(sensors, channels, seed, analog)
    if chain.pot_filters:
        for i, f in enumerate(chain.pot_filters + chain.tach_filters):
            f.reset(0.3 * i - 1.0)
    return chain


@pytest.mark.parametrize("name", list(CHAINS))
def test_sample_clean_is_sample_without_effects(name):
    rng = random.Random(list(CHAINS).index(name))
    general, lean = _chain(card_now, name, 7), _chain(card_now, name, 7)
    for _ in range(3000):
        x = _inputs(rng)
        assert lean.sample_clean(*x) == general.sample(*x, _NO_EFFECTS)
    assert lean._rng.getstate() == general._rng.getstate()  # the same draws, gauss_next included


@pytest.mark.parametrize("name", ["default", "permuted-channels", "unquantised"])
def test_sample_clean_is_the_frozen_cards_sample(name):
    rng = random.Random(3)
    old, lean = _chain(card_old, name, 21), _chain(card_now, name, 21)
    eff = card_old.SensorEffects()
    for _ in range(3000):
        x = _inputs(rng)
        assert lean.sample_clean(*x) == old.sample(*x, eff)


def test_sample_clean_from_the_odd_parity_of_the_noise_stream():
    """A stream left between the two values of a Box–Muller pair (gauss_next set) takes the
    general path, and stays equal; a fault sample (burst noise on) in between changes nothing."""
    general, lean = _chain(card_now, "default", 4), _chain(card_now, "default", 4)
    general._rng.gauss(0.0, 1.0)
    lean._rng.gauss(0.0, 1.0)
    assert lean._rng.gauss_next is not None
    rng = random.Random(8)
    burst = SensorEffects()
    burst.extra_rms_v[1] = 0.05
    burst.any_channel = True
    for k in range(500):
        x = _inputs(rng)
        if k % 50 == 25:
            assert lean.sample(*x, burst) == general.sample(*x, burst)
        else:
            assert lean.sample_clean(*x) == general.sample(*x, _NO_EFFECTS)
    assert lean._rng.getstate() == general._rng.getstate()


def test_amplifier_heat_is_the_frozen_heat_through_trip_and_release():
    """High current until the i²t foldback trips, then low until it releases, at varying dt."""
    p = AmplifierParams(thermal_time_constant_s=0.5)
    old, new = card_old.Amplifier(p), card_now.Amplifier(p)
    rng = random.Random(2)
    trips = releases = 0
    for k in range(6000):
        current = 5.0 if (k // 1500) % 2 == 0 else rng.uniform(-0.5, 0.5)
        dt = 1e-3 if rng.random() < 0.9 else rng.choice([2e-4, 5e-4, 1e-3, 3e-3])
        folded = new.folded
        changed = new.heat(current, dt)
        assert changed == old.heat(current, dt)
        assert (new.thermal_a2, new.folded, new.limit_a) == (old.thermal_a2, old.folded, old.limit_a)
        v = rng.uniform(-8.0, 8.0)
        assert new.output(v, True) == old.output(v, True)  # the limit in force: peak or folded back
        trips += changed and not folded
        releases += changed and folded
    assert trips >= 2 and releases >= 2


def test_amplifier_without_foldback_never_heats():
    p = AmplifierParams(continuous_limit="none")
    amp = card_now.Amplifier(p)
    assert not any(amp.heat(9.0, 1e-3) for _ in range(100)) and amp.thermal_a2 == 0.0
    assert not math.isnan(amp.limit_a)
