"""The simulated driver's lean write/read against its general path, value for value.

``SimDriver.write`` takes ``_write_lean`` (and ``read`` the fault-free ``sample_clean``) in
lockstep with no actuation delay and no fault scheduled. Setting ``_lean = False`` on a second
driver built from the same parameters keeps its writes on the general path; both are driven by
the same seeded script — random commands (NaN, ±inf, beyond ±1), drive enable toggled, skipped
writes, ``safe()``, gaps that expire the card's output watchdog, faults injected and cleared
mid-run (output reversed and dead, disturbance, payload, noise burst, stale inputs, timeouts),
i²t foldback trips — and every sample and every piece of driver, actuator and plant state must be
equal after every step (compared by ``repr``: every float exactly). The whole-loop comparison against the frozen pre-rewrite driver
is tests/test_lean_equivalence.py.
"""

from __future__ import annotations

import math
import random

import numpy as np
import pytest

from sepa.drivers.base import DriverError
from sepa.drivers.sim import SimDriver, SimParams
from sepa.robots import rig, sepa


def _pair(params: SimParams, robot, rate_hz: float = 1000.0) -> tuple[SimDriver, SimDriver, list]:
    lean, general = SimDriver(params, robot, rate_hz), SimDriver(params, robot, rate_hz)
    general._lean = False
    calls: list = []
    inner = lean._write_lean

    def counted(values, enable):
        calls.append(1)
        return inner(values, enable)

    lean._write_lean = counted  # type: ignore[method-assign]
    lean.open()
    general.open()
    return lean, general, calls


def _state(d: SimDriver) -> tuple:
    p = d._plant
    acts = tuple((a.thermal_a2, a.folded, a.limit_a) for a in d._actuators)
    plant = (p.q1, p.q2, p.v1, p.v2, p.stuck, p._k, p.tau1, p.tau2, p.events, p.tach_rates())
    return (
        d._t, d._tp, d._k, d._last_write_tp, d._last_op, tuple(d._units), tuple(d._clamped),
        tuple(d._requested), d._enable, tuple(d._motor_out), d._dist, d._payload_kg,
        d._watchdog_expired, d.watchdog_expiries, d.stats.cycles, d.stats.timeouts, d._counter, acts, plant,
    )  # fmt: skip


def _command(rng: random.Random, n: int, scale: float) -> np.ndarray:
    units = [rng.uniform(-scale, scale) for _ in range(n)]
    r = rng.random()
    if r < 0.02:
        units[rng.randrange(n)] = math.nan
    elif r < 0.04:
        units[rng.randrange(n)] = rng.choice([math.inf, -math.inf, 1.0, -1.0, 1.5, -3.0])
    return np.array(units)


def _call(d: SimDriver, name: str, *args):
    try:
        s = getattr(d, name)(*args)
    except DriverError as exc:
        return ("error", exc.kind, str(exc))
    if s is None:
        return None
    return (s.t_s, s.volts.tolist(), s.sample_counter, s.digital_in, s.estop_open)


FAULTS = [
    {"kind": "output_reversed", "channel": 1},
    {"kind": "output_dead", "channel": 0},
    {"kind": "disturbance", "torque_nm": (0.3, -0.2)},
    {"kind": "payload", "payload_kg": 0.4},
    {"kind": "noise_burst", "rms_v": 0.05},
    {"kind": "stale"},
    {"kind": "read_timeout"},
    {"kind": "write_timeout"},
]


def _run(lean: SimDriver, general: SimDriver, seed: int, n: int, *, scale: float = 0.3, faults: bool = True):
    rng = random.Random(seed)
    n_out = lean.n_analog_outputs
    for k in range(n):
        r = rng.random()
        ops: list[tuple] = [("read",)]
        if r < 0.03:
            ops.append(("safe",))
        elif r < 0.05:
            pass  # the write skipped: the next read advances a period with the outputs held
        elif r < 0.055:
            ops = [("read",)] * rng.randint(40, 80)  # a gap: the card's watchdog expires inside it
        else:
            ops.append(("write", _command(rng, n_out, scale), rng.random() > 0.03))
        if faults and r > 0.99:
            spec = dict(rng.choice(FAULTS))
            t = lean.t_s
            spec["t_end_s"] = t + rng.uniform(0.005, 0.1)
            ops.append(("inject", spec))
        elif faults and lean.faults and rng.random() < 0.03:
            ops.append(("clear_faults",))  # the lean path again from the next write
        for op in ops:
            if op[0] == "write":
                a = _call(lean, "write", op[1], op[2], 0.0)
                b = _call(general, "write", op[1], op[2], 0.0)
            elif op[0] == "read":
                a, b = _call(lean, "read", 0.0), _call(general, "read", 0.0)
            elif op[0] == "inject":
                kind = op[1]["kind"]
                fields = {key: v for key, v in op[1].items() if key != "kind"}
                a = repr(lean.inject(kind, **fields))
                b = repr(general.inject(kind, **fields))
            else:
                a, b = _call(lean, op[0]), _call(general, op[0])
            # repr: every float exactly (a NaN equal to a NaN, -0.0 unequal to 0.0)
            assert repr(a) == repr(b), (seed, k, op[0])
            assert repr(_state(lean)) == repr(_state(general)), (seed, k, op[0])
            assert repr(lean.actuator) == repr(general.actuator)


@pytest.mark.parametrize("seed", range(4))
def test_lean_write_is_the_general_write_on_the_rig(seed):
    lean, general, calls = _pair(SimParams(seed=seed), rig())
    _run(lean, general, seed, 2500)
    assert len(calls) > 1500 and lean.watchdog_expiries > 0  # the lean path ran; the watchdog went off


def test_lean_write_through_foldback_trips_and_releases():
    """Saturating commands on a fast i²t model: the limit folds back and releases, re-latched."""
    params = SimParams(seed=3, actuators={"thermal_time_constant_s": 0.05})
    lean, general, calls = _pair(params, rig())
    _run(lean, general, 3, 1500, scale=1.2, faults=False)
    assert all(a.folded for a in lean._actuators)
    _run(lean, general, 4, 1500, scale=0.05, faults=False)
    assert not any(a.folded for a in lean._actuators)
    assert len(calls) > 2500


@pytest.mark.parametrize(
    "case",
    ["sepa-redundant-ideal", "compliance-and-lag", "analog-filters", "unquantised", "5khz", "gravity-payload"],
)
def test_lean_write_is_the_general_write_on_other_set_ups(case):
    robot, rate = rig(), 1000.0
    kw: dict = {"seed": 5}
    if case == "sepa-redundant-ideal":
        robot = sepa("redundant")
        kw["actuators"] = {"kind": "ideal_torque", "full_scale_nm": 6.5}
    elif case == "compliance-and-lag":
        kw["effects"] = {
            "current_time_constant_s": 0.0005,
            "compliance": {"stiffness_nm_per_rad": (40.0, 40.0), "damping_nms_per_rad": (0.01, 0.01)},
        }
    elif case == "analog-filters":
        kw["analog_filters"] = {"pot_cutoff_hz": (200.0, 200.0), "tach_cutoff_hz": (50.0, 50.0)}
    elif case == "unquantised":
        kw["sensors"] = {"quantise": False}
    elif case == "5khz":
        rate = 5000.0
    else:
        robot = sepa("serial", payload_kg=0.1)
        kw["actuators"] = {"kind": "ideal_torque", "full_scale_nm": 6.5}
        kw["payload_kg"] = 0.2
    lean, general, calls = _pair(SimParams(**kw), robot, rate)
    assert lean._tach_on_links == (case != "compliance-and-lag")
    _run(lean, general, 9, 1200)
    assert len(calls) > 600


def test_the_lean_path_is_not_taken_with_an_actuation_delay_or_in_realtime():
    assert not SimDriver(SimParams(actuation_delay_s=2e-4), rig(), 1000.0)._lean
    assert not SimDriver(SimParams(time_base="realtime"), rig(), 1000.0)._lean
    assert SimDriver(SimParams(), rig(), 1000.0)._lean


def test_a_scheduled_fault_keeps_writes_off_the_lean_path_until_cleared():
    params = SimParams(faults=[{"kind": "disturbance", "torque_nm": (0.2, 0.0), "t_start_s": 0.05, "t_end_s": 0.1}])
    lean, general, calls = _pair(params, rig())
    _run(lean, general, 2, 300, faults=False)
    assert calls == []  # a schedule that is not empty: every write on the general path
    lean.clear_faults()
    general.clear_faults()
    _run(lean, general, 3, 200, faults=False)
    assert len(calls) > 150
