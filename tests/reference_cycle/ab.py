"""Before/after, side by side: the frozen pre-rewrite cycle against the current one, same load.

    python -m tests.reference_cycle.ab [--rounds 3] [--seconds 10] [--process-seconds 60] [--against REF]
    python -m tests.reference_cycle.ab --pinning [--rounds 3] [--seconds 10]

Each round runs, alternately for the frozen overlay (tests/reference_cycle/harness.py) and the
current package, each in its own interpreter: (a) a lockstep run of the default configuration with
every ``ControlLoop.cycle`` call timed (bench/lockstep.py ``timed_run``: the whole cycle incl. the
simulated driver and record packing), and (b) ``sepa run --config config/default.toml --lockstep
--duration N`` as a whole process, spawn to exit. Prints one row per run and the medians over the
rounds; interleaving keeps the two sides under the same machine load. A measuring tool for the
lean-cycle work, not a test (nothing here asserts time). ``--pinning`` instead compares real-time
runs of the current package unpinned and with the control thread and the recorder's writer pinned
to different CPUs (the summary's compute_s and wake-up latency), interleaved likewise.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from tests.reference_cycle.harness import REPO, build_overlay

_CHILD = """
import json, sys, tempfile
from pathlib import Path
from bench.common import BenchContext
from bench.lockstep import timed_run
ctx = BenchContext(quick=False, workdir=Path(tempfile.mkdtemp()))
fig, _, state = timed_run(ctx, [], float(sys.argv[1]), "ab")
print(json.dumps({"p50_us": fig["p50_us"], "p99_us": fig["p99_us"], "p10_us": fig["p10_us"],
                  "cpu_us_per_cycle": fig["cpu_us_per_cycle"], "compute_p50_us": fig["compute_p50_us"],
                  "compute_p99_us": fig["compute_p99_us"], "driver_p50_us": fig["driver_p50_us"], "state": state}))
"""


def _env(overlay: Path | None) -> dict:
    env = dict(os.environ)
    # the overlay's sepa first (before: the frozen cycle), then the checkout for bench/
    paths = ([str(overlay)] if overlay is not None else []) + [str(REPO)]
    env["PYTHONPATH"] = os.pathsep.join(paths + [env.get("PYTHONPATH", "")])
    return env


def cycle_figures(overlay: Path | None, seconds: float) -> dict:
    out = subprocess.run(
        [sys.executable, "-c", _CHILD, f"{seconds:g}"],
        env=_env(overlay),
        cwd=REPO,
        capture_output=True,
        text=True,
        check=True,
    )
    return json.loads(out.stdout.strip().splitlines()[-1])


def process_wall(overlay: Path | None, seconds: float, log_dir: Path) -> float:
    log = log_dir / f"ab-{time.monotonic_ns()}.mcap"
    cmd = [sys.executable, "-c", "import sys; from sepa.cli import main; sys.exit(main())", "run"]
    args = ["--config", str(REPO / "config" / "default.toml"), "--lockstep", "--duration", f"{seconds:g}"]
    t0 = time.perf_counter()
    subprocess.run([*cmd, *args, "--log", str(log)], env=_env(overlay), cwd=REPO, capture_output=True, check=True)
    wall = time.perf_counter() - t0
    for part in log_dir.glob(log.stem + "*"):
        part.unlink()
    return wall


def realtime_figures(overrides: list[str], seconds: float, log_dir: Path) -> dict:
    """One real-time ``sepa run`` of the default configuration with ``overrides``: its summary's loop
    timing (compute_s and wake-up latency p50/p99, µs)."""
    log = log_dir / f"rt-{time.monotonic_ns()}.mcap"
    sets = [a for o in overrides for a in ("--set", o)]
    cmd = [sys.executable, "-c", "import sys; from sepa.cli import main; sys.exit(main())", "run", "--json"]
    args = ["--config", str(REPO / "config" / "default.toml"), "--duration", f"{seconds:g}", *sets, "--log", str(log)]
    out = subprocess.run([*cmd, *args], env=_env(None), cwd=REPO, capture_output=True, text=True, check=True)
    for part in log_dir.glob(log.stem + "*"):
        part.unlink()
    loop = json.loads(out.stdout)["loop"]
    return {k: loop[k] for k in ("compute_p50_us", "compute_p99_us", "latency_p50_us", "latency_p99_us")}


def pinning(rounds: int, seconds: float) -> int:
    """Real time, default configuration: unpinned against the control thread on the last CPU and the
    recorder's writer on the others (loop.realtime.cpus, recorder.writer_cpus), interleaved."""
    n = os.cpu_count() or 1
    if n < 2:
        print("one CPU: nothing to pin apart")
        return 0
    last = n - 1
    sides = {
        "unpinned": [],
        f"control on CPU {last}, writer on {'0' if last == 1 else f'0-{last - 1}'}": [
            f"loop.realtime.cpus=[{last}]",
            f"recorder.writer_cpus=[{', '.join(str(i) for i in range(last))}]",
        ],
    }
    rows: dict[str, list[dict]] = {k: [] for k in sides}
    with tempfile.TemporaryDirectory() as tmp:
        for _ in range(rounds):
            for side, overrides in sides.items():
                fig = realtime_figures(overrides, seconds, Path(tmp))
                rows[side].append(fig)
                print(f"{side:34s} " + ", ".join(f"{k} {v:.1f}" for k, v in fig.items()), flush=True)
    print(f"medians over {rounds} rounds of {seconds:g} s (os.cpu_count() = {n}):")
    for side, figs in rows.items():
        med = {k: statistics.median(f[k] for f in figs) for k in figs[0]}
        print(f"  {side:34s} " + ", ".join(f"{k} {v:.1f}" for k, v in med.items()))
    return 0


def units(blocks: int = 15, n: int = 2000) -> list[tuple[str, float, float]]:
    """The loop-cycle pass's replaced pieces, frozen against current, in one interpreter: each piece
    run ``n`` times per block, the two sides alternating block by block, the fastest block of
    ``blocks`` kept (ns per call) — a loaded machine inflates the fastest block least. Returns
    (piece, frozen ns, current ns). Inputs: a moving arm read by consistent sensors (no faults)."""
    import math

    import numpy as np

    from sepa.controllers.base import JointState, Reference
    from sepa.controllers.computed_torque import ComputedTorqueController
    from sepa.controllers.params import ComputedTorqueParams
    from sepa.output_stage import OutputParams, OutputStage
    from sepa.robots import rig
    from tests.reference_cycle.harness import load_frozen
    from tests.test_loopcycle_units import _frozen_law

    sig_old, out_old = load_frozen("daemon/signals.py"), load_frozen("daemon/output_stage.py")
    guards_old, traj_old = load_frozen("daemon/guards.py"), load_frozen("daemon/trajectories.py")
    model = rig()
    # a sine on both joints, read by consistent pot and tach (signals defaults: gains, centres)
    ts = [k * 1e-3 for k in range(n)]
    qs = [(math.pi / 2 + 0.3 * math.sin(t), math.pi + 0.2 * math.cos(t)) for t in ts]
    ws = [(0.3 * math.cos(t), -0.2 * math.sin(t)) for t in ts]
    volts = [
        np.array([(q1 - math.pi / 2) / 0.2967, (q2 - math.pi) / 0.2967, w1 / 7.48, w2 / 7.48, 0, 0, 0, 0])
        for (q1, q2), (w1, w2) in zip(qs, ws)
    ]
    refs = [(q1 + 0.01, q2 - 0.01, w1, w2, 0.1, -0.1) for (q1, q2), (w1, w2) in zip(qs, ws)]
    sat = np.zeros(2, dtype=bool)

    def signals(mod):
        sc = mod.SignalConditioner(mod.SignalParams(), 1000.0)
        process = sc.process

        def run():
            sc.reset(volts[0])  # each block from the start (its times run forward)
            for k, (t, v) in enumerate(zip(ts, volts)):
                process(t, v, k)

        return run

    def law_old():
        law = _frozen_law()(ComputedTorqueParams(), model, 1000.0)

        def run():  # the old loop: Signals' two arrays, the trajectory's three, JointState, Reference, tolist
            for t, (q1, q2), (w1, w2), (r1, r2, v1, v2, c1, c2) in zip(ts, qs, ws, refs):
                state = JointState(np.array((q1, q2)), np.array((w1, w2)))
                ref = Reference(np.array((r1, r2)), np.array((v1, v2)), np.array((c1, c2)), t)
                law.update(t, 1e-3, state, ref, sat).tolist()

        return run

    def law_now():
        law = ComputedTorqueController(ComputedTorqueParams(), model, 1000.0)
        f = law.update_f
        return lambda: [
            f(t, 1e-3, q, w, (r[0], r[1]), (r[2], r[3]), (r[4], r[5]), t, sat) for t, q, w, r in zip(ts, qs, ws, refs)
        ]

    def output(mod, fast: bool):
        stage = (mod.OutputStage(mod.OutputParams(), model)) if mod else OutputStage(OutputParams(), model)
        taus = [(0.2 * math.sin(t), -0.3 * math.cos(t)) for t in ts]
        if fast:
            f = stage.compute_f
            return lambda: [f(t1, t2) for t1, t2 in taus]
        arrays = [np.array(x) for x in taus]
        g = stage.compute
        return lambda: [g(x).tolist() for x in arrays]  # the old loop also read the torque as floats

    def guards(mod):
        gd = mod.Guards(mod.LimitParams(), mod.GuardParams(), model.singularity_measure, 1000.0)
        extra = [0.0, 0.0]

        def run():
            for t, q, w, r in zip(ts, qs, ws, refs):
                gd.check_state(t, q, w)
                gd.check_reference_step(t, (0.0003, -0.0002), 1e-3)
                gd.check_following(t, (r[0], r[1]), (r[2], r[3]), q, extra)

        return run

    def reference(mod, fast: bool):
        sine = mod.SineTrajectory(math.pi / 4)
        if fast:
            f = sine.sample_f
            return lambda: [f(t) for t in ts]

        def run():
            for t in ts:
                q, qd, qdd = sine.sample(t)
                q.tolist(), qd.tolist(), qdd.tolist()

        return run

    import sepa.guards as guards_now
    import sepa.signals as sig_now
    import sepa.trajectories as traj_now

    pieces = {
        "signals.process": (signals(sig_old), signals(sig_now)),
        "controller (inputs, update, torque as floats)": (law_old(), law_now()),
        "output stage": (output(out_old, False), output(None, True)),
        "guards: state, reference step, following": (guards(guards_old), guards(guards_now)),
        "reference sample (sine) as floats": (reference(traj_old, False), reference(traj_now, True)),
    }
    rows = []
    for name, (before, after) in pieces.items():
        best = [math.inf, math.inf]
        for _ in range(blocks):
            for i, f in enumerate((before, after)):
                t0 = time.perf_counter()
                f()
                best[i] = min(best[i], (time.perf_counter() - t0) / n * 1e9)
        rows.append((name, best[0], best[1]))
    return rows


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m tests.reference_cycle.ab", description=__doc__.split("\n\n")[0])
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--seconds", type=float, default=10.0, help="simulated s of the timed lockstep run")
    ap.add_argument("--process-seconds", type=float, default=60.0, help="--duration of the whole-process run")
    ap.add_argument(
        "--pinning",
        action="store_true",
        help="instead: real-time runs unpinned against control thread and writer pinned apart (--rounds, --seconds)",
    )
    ap.add_argument("--against", metavar="REF", help="'before' is git revision REF's tree instead of the frozen cycle")
    ap.add_argument("--units", action="store_true", help="instead: the replaced pieces, frozen against current")
    a = ap.parse_args(argv)
    if a.pinning:
        return pinning(a.rounds, a.seconds)
    if a.units:
        print(f"{'piece (fastest block, ns per call)':48s} {'frozen':>8s} {'now':>8s} {'ratio':>6s}")
        for name, before, after in units():
            print(f"{name:48s} {before:8.0f} {after:8.0f} {after / before:6.2f}")
        return 0
    with tempfile.TemporaryDirectory() as tmp:
        if a.against:
            from tests.reference_cycle.stages import overlay_of_ref

            overlay = overlay_of_ref(a.against, Path(tmp) / "ref")
        else:
            overlay = build_overlay(Path(tmp) / "overlay")
        rows: dict[str, list[dict]] = {"before": [], "after": []}
        print(f"{'side':7s} {'cycle p10':>9s} {'cycle p50':>9s} {'cycle p99':>9s} {'CPU µs/cycle':>12s} "
              f"{'compute p50':>11s} {'driver p50':>10s} {'process wall s':>14s} {'× real time':>11s}")  # fmt: skip
        for _ in range(a.rounds):
            for side, ov in (("before", overlay), ("after", None)):
                fig = cycle_figures(ov, a.seconds)
                wall = process_wall(ov, a.process_seconds, Path(tmp))
                fig.update(process_wall_s=wall, x_real_time=a.process_seconds / wall)
                rows[side].append(fig)
                print(f"{side:7s} {fig['p10_us']:9.1f} {fig['p50_us']:9.1f} {fig['p99_us']:9.1f} "
                      f"{fig['cpu_us_per_cycle']:12.1f} {fig['compute_p50_us']:11.1f} {fig['driver_p50_us']:10.1f} "
                      f"{wall:14.2f} {fig['x_real_time']:11.1f}", flush=True)  # fmt: skip
        print("medians over the rounds:")
        keys = ("p10_us", "p50_us", "p99_us", "cpu_us_per_cycle", "compute_p50_us", "x_real_time")
        med = {side: {k: statistics.median(f[k] for f in figs) for k in keys} for side, figs in rows.items()}
        for side, m in med.items():
            print(f"  {side:7s} cycle p10 {m['p10_us']:.1f} µs, p50 {m['p50_us']:.1f} µs, p99 {m['p99_us']:.1f} µs, "
                  f"CPU {m['cpu_us_per_cycle']:.1f} µs/cycle, compute_s p50 {m['compute_p50_us']:.1f} µs, "
                  f"{a.process_seconds:g} s run × {m['x_real_time']:.1f} real time")  # fmt: skip
        print("  after/before: " + ", ".join(f"{k} {med['after'][k] / med['before'][k]:.2f}" for k in keys))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
