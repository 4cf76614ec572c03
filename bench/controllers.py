"""Section `controllers`: compute time per cycle of each of the eight control laws.

(b) first: a short lockstep run of the default configuration (simulated rig, 1 kHz, medium sine)
per law, every ``ControlLoop.cycle`` call timed from its start to its return (the whole cycle:
the simulated driver's read and write with the plant's integration, signals, reference, guards,
the law, the output stage, record packing and put_cycle; figures ``cycle_p50_us``,
``cycle_p99_us``, see bench/lockstep.py), and its log's ``compute_s`` (cycle start to end of the output write: driver read, signals,
reference, guards, controller, output stage, driver write — the simulator's plant step is inside
the driver time) and ``driver_s`` (driver read + write) are reported, and compute − driver per
cycle (the daemon's own work).

(a) then: ``controller.update`` alone, timed call by call with ``time.perf_counter_ns`` on the
inputs that run recorded (measured filtered state and reference of every tracking cycle, replayed
in order through a freshly built and reset controller), with the garbage collector frozen as the
loop has it.
"""

from __future__ import annotations

import time

import numpy as np

from bench.common import DEFAULT_CONFIG, BenchContext, config_arg, emit, heading, note, pct, table
from bench.lockstep import timed_run
from sepa.config import load_config
from sepa.controllers import CONTROLLER_NAMES, JointState, Reference, create_controller
from sepa.realtime import GcGuard
from sepa.states import STATE_CODES
from sepa.trajectories import build_trajectory

NAME = "controllers"
TITLE = "1. controllers: compute time per cycle, each law"


def _replay_inputs(cycles: np.ndarray) -> list[tuple[float, float, JointState, Reference]]:
    """(t_s, dt_s, state, reference) of every tracking cycle of a log, as the loop passed them."""
    track = cycles[cycles["state"] == STATE_CODES["tracking"]]
    out = []
    for rec in track:
        dt = float(rec["period_s"]) or 1e-3
        state = JointState(np.array(rec["q_rad"], dtype=float), np.array(rec["qd_rad_s"], dtype=float))
        ref = Reference(
            np.array(rec["q_ref_rad"], dtype=float),
            np.array(rec["qd_ref_rad_s"], dtype=float),
            np.array(rec["qdd_ref_rad_s2"], dtype=float),
            float(rec["ref_t_s"]),
        )
        out.append((float(rec["t_s"]), dt, state, ref))
    return out


def time_update(name: str, overrides: list[str], inputs, min_calls: int, duration_s: float) -> dict:
    """Per-call cost of ``update`` over ``inputs`` (replayed in passes until ``min_calls``), µs."""
    cfg = load_config(DEFAULT_CONFIG, overrides).config
    rate = cfg.loop.rate_hz
    trajectory = build_trajectory(cfg.trajectory)
    estimate = cfg.estimate()
    sat = np.zeros(2, dtype=bool)
    clock = time.perf_counter_ns
    per_call: list[int] = []
    batch_ns = 0
    batch_calls = 0
    passes = max(1, -(-min_calls // max(1, len(inputs))))
    with GcGuard():
        for _ in range(passes):
            ctrl = create_controller(name, cfg.controller, estimate, rate)
            ctrl.prepare(trajectory.sample, 0.0, duration_s, rate)
            t0, _, s0, r0 = inputs[0]
            ctrl.reset(t0, s0, r0, None)
            update = ctrl.update
            for t, dt, state, ref in inputs:  # call by call: the distribution
                a = clock()
                update(t, dt, state, ref, sat)
                per_call.append(clock() - a)
            ctrl.reset(t0, s0, r0, None)
            a = clock()
            for t, dt, state, ref in inputs:  # back to back: the mean without the timer calls
                update(t, dt, state, ref, sat)
            batch_ns += clock() - a
            batch_calls += len(inputs)
        overhead = []
        for _ in range(20000):
            a = clock()
            overhead.append(clock() - a)
    us = np.array(per_call, dtype=float) / 1e3
    return {
        "calls": len(us),
        "update_p50_us": pct(us, 50),
        "update_p99_us": pct(us, 99),
        "update_max_us": float(us.max()),
        "update_mean_us": batch_ns / batch_calls / 1e3,
        "timer_overhead_p50_us": float(np.median(overhead)) / 1e3,
    }


def run(ctx: BenchContext) -> dict:
    heading(TITLE)
    duration = 1.0 if ctx.quick else 5.0
    min_calls = 2000 if ctx.quick else 20000
    base = ["sim.time_base=lockstep"]
    note(
        f"config: {config_arg(DEFAULT_CONFIG)} (simulated rig, 1 kHz, medium sine, recorder on), "
        f"lockstep, {duration:g} s per law\n"
        f"command per law: sepa run --config {config_arg(DEFAULT_CONFIG)} --lockstep "
        f"--set controller.name=NAME --duration {duration:g}"
    )
    results: dict = {"duration_s": duration, "config": config_arg(DEFAULT_CONFIG), "laws": {}}
    rows_cycle, rows_update = [], []
    for name in CONTROLLER_NAMES:
        overrides = base + [f"controller.name={name}"]
        whole, c, state = timed_run(ctx, [f"controller.name={name}"], duration, f"ctrl-{name}")
        comp, drv = c["compute_s"] * 1e6, c["driver_s"] * 1e6
        own = comp - drv
        cyc = {
            "cycles": len(c),
            "state": state,
            "cycle_p50_us": whole["p50_us"],
            "cycle_p99_us": whole["p99_us"],
            "compute_p50_us": pct(comp, 50),
            "compute_p99_us": pct(comp, 99),
            "driver_p50_us": pct(drv, 50),
            "driver_p99_us": pct(drv, 99),
            "compute_minus_driver_p50_us": pct(own, 50),
            "compute_minus_driver_p99_us": pct(own, 99),
            "command": whole["command"],
        }
        upd = time_update(name, overrides, _replay_inputs(c), min_calls, duration)
        results["laws"][name] = {"cycle": cyc, "update": upd}
        rows_cycle.append(
            [
                name,
                len(c),
                cyc["cycle_p50_us"],
                cyc["cycle_p99_us"],
                cyc["compute_p50_us"],
                cyc["compute_p99_us"],
                cyc["driver_p50_us"],
                cyc["driver_p99_us"],
                cyc["compute_minus_driver_p50_us"],
                cyc["compute_minus_driver_p99_us"],
                state,
            ]
        )
        rows_update.append([name, upd["calls"], upd["update_p50_us"], upd["update_p99_us"], upd["update_mean_us"]])
    emit(
        "\n(a) controller.update alone, µs per call (inputs replayed from each law's lockstep log; "
        f"timer overhead ≈ {upd['timer_overhead_p50_us']:.2f} µs is inside p50/p99, not inside the mean)"
    )
    emit(table(["law", "calls", "p50 µs", "p99 µs", "mean µs"], rows_update, [0, 0, 2, 2, 2]))
    emit(
        "\n(b) whole cycle in lockstep, µs (cycle = ControlLoop.cycle start to return, record packing included; "
        "log fields compute_s, driver_s; driver = sim read + write, which includes the plant integration)"
    )
    emit(
        table(
            [
                "law",
                "cycles",
                "cycle p50",
                "cycle p99",
                "compute p50",
                "compute p99",
                "driver p50",
                "driver p99",
                "compute−driver p50",
                "compute−driver p99",
                "end state",
            ],
            rows_cycle,
            [0, 0, 1, 1, 1, 1, 1, 1, 1, 1, 0],
        )
    )
    return results
