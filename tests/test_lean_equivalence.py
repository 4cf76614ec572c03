"""The lean cycle computes what the cycle before it computed (issue 13 point 3), to 1e-12.

Every case runs twice in lockstep, through the frozen pre-rewrite per-cycle code
(tests/reference_cycle/frozen, laid over the current tree) and through the current package, each
in its own interpreter; every cycle's record values (q, qd, filtered signals, references, torques,
commands, card units, guard mask, state, …; wall-clock fields excepted) and every event (trips,
state changes, motions) must agree. Cases: the default configuration, each of the eight control
laws on it, every shipped configuration with the simulated backend, and the default with sim
faults injected (disturbance, noise burst, payload, stale inputs that trip, an output reversed),
the drive effects, 5 kHz, and the A/D unquantised (so the plant's own numbers show in the volts).
"""

from __future__ import annotations

import math
import tomllib
from pathlib import Path

import numpy as np
import pytest

from sepa.controllers import CONTROLLER_NAMES
from sepa.record_layout import CYCLE_FIELDS, CYCLE_OFFSETS
from tests.reference_cycle.harness import REPO, run_both

#: record fields that measure wall-clock time: they differ between any two runs
WALL_FIELDS = ("compute_s", "driver_s")
TOL = 1e-12

CONFIG = REPO / "config"
DEFAULT = str(CONFIG / "default.toml")


def _sim_configs() -> list[Path]:
    return [
        p for p in sorted(CONFIG.glob("*.toml")) if tomllib.loads(p.read_text()).get("daq", {}).get("backend") == "sim"
    ]


def _cases() -> list[dict]:
    cases = [{"name": "default", "config": DEFAULT, "overrides": [], "duration_s": 3.0}]
    for law in CONTROLLER_NAMES:
        cases.append(
            {"name": f"law-{law}", "config": DEFAULT, "overrides": [f"controller.name={law}"], "duration_s": 1.5}
        )
    for path in _sim_configs():
        if path.name != "default.toml":
            cases.append({"name": f"config-{path.stem}", "config": str(path), "overrides": [], "duration_s": 1.5})
    faults = (
        'sim.faults=[{kind = "disturbance", torque_nm = [0.4, -0.3], t_start_s = 0.3, t_end_s = 0.8}, '
        '{kind = "noise_burst", rms_v = 0.05, t_start_s = 0.5, t_end_s = 0.9}, '
        '{kind = "payload", payload_kg = 0.3, t_start_s = 1.0}]'
    )
    cases.append({"name": "faults-plant", "config": DEFAULT, "overrides": [faults], "duration_s": 1.5})
    cases.append(
        {
            "name": "faults-stale-trip",
            "config": DEFAULT,
            "overrides": ['sim.faults=[{kind = "stale", t_start_s = 0.6}]'],
            "duration_s": 1.0,
        }
    )
    cases.append(
        {
            "name": "faults-output-reversed",
            "config": DEFAULT,
            "overrides": ['sim.faults=[{kind = "output_reversed", channel = 1, t_start_s = 0.4}]'],
            "duration_s": 1.0,
        }
    )
    effects = [
        "sim.effects.current_time_constant_s=0.0005",
        "sim.effects.unactuated_friction.static_nm=0.02",
        "sim.effects.unactuated_friction.viscous_nms=0.001",
    ]
    cases.append({"name": "sim-effects", "config": DEFAULT, "overrides": effects, "duration_s": 1.0})
    compliance = ["sim.effects.compliance={stiffness_nm_per_rad = [40.0, 40.0], damping_nms_per_rad = [0.01, 0.01]}"]
    cases.append({"name": "sim-compliance", "config": DEFAULT, "overrides": compliance, "duration_s": 1.0})
    # without the A/D's 12-bit quantisation a difference in the plant reaches the volts at once
    cases.append(
        {
            "name": "default-unquantised",
            "config": DEFAULT,
            "overrides": ["sim.sensors.quantise=false"],
            "duration_s": 2.0,
        }
    )
    cases.append({"name": "default-5khz", "config": DEFAULT, "overrides": ["loop.rate_hz=5000"], "duration_s": 0.5})
    return cases


CASES = _cases()


@pytest.fixture(scope="module")
def both(tmp_path_factory):
    return run_both(CASES, tmp_path_factory.mktemp("lean-equivalence"))


def _field_slices():
    for name, _typ, _count, _doc in CYCLE_FIELDS:
        if name not in WALL_FIELDS:
            start, count = CYCLE_OFFSETS[name]
            yield name, slice(start, start + count)


@pytest.mark.parametrize("case", [c["name"] for c in CASES])
def test_every_cycle_field_equal(both, case):
    old, new = both[0][case]["values"], both[1][case]["values"]
    assert old.shape == new.shape, f"{case}: {old.shape[0]} cycles before, {new.shape[0]} now"
    assert old.shape[0] > 100
    for name, sl in _field_slices():
        a, b = old[:, sl], new[:, sl]
        bad = ~(np.isclose(a, b, rtol=TOL, atol=TOL) | (np.isnan(a) & np.isnan(b)))
        if bad.any():
            row = int(np.argwhere(bad)[0][0])
            raise AssertionError(
                f"{case}: field {name} differs first at cycle {row}: {a[row].tolist()} before, {b[row].tolist()} now"
            )


@pytest.mark.parametrize("case", [c["name"] for c in CASES])
def test_same_events(both, case):
    old, new = both[0][case]["events"], both[1][case]["events"]
    assert [(t, k) for t, k, _ in old] == [(t, k) for t, k, _ in new]
    for (t, kind, fo), (_, _, fn) in zip(old, new):
        assert fo == fn, f"{case}: {kind} event at t = {t} s differs"


def test_cases_exercise_the_guards(both):
    """The fault cases trip (the comparison covers a tripped cycle and the safe state after it)."""
    old = both[0]
    tripped = [c for c in old if any(k == "trip" for _, k, _ in old[c]["events"])]
    assert "faults-stale-trip" in tripped, tripped
    gm = CYCLE_OFFSETS["guard_mask"][0]
    assert old["faults-stale-trip"]["values"][-1, gm] != 0
    assert math.isfinite(float(old["default"]["values"][-1, CYCLE_OFFSETS["q_rad"][0]]))
