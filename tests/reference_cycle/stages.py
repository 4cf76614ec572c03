"""Where a lockstep cycle's microseconds go: each stage's wall time per cycle, default config.

    python -m tests.reference_cycle.stages [--seconds 5] [--before]

Wraps the stage methods of one lockstep run (driver read and write, the sim card's sampling,
the plant's advance, the D/A latch, signals, the controller's update, the output stage, the
guards, the reference checks, put_cycle) with ``time.perf_counter`` and prints µs per cycle
(each wrapper adds ~0.2 µs to its stage and to the cycle total; nested rows are inside the
row above them). ``--before`` runs the frozen pre-rewrite cycle (tests/reference_cycle/harness.py
overlay) in a child interpreter instead. A profiling tool, not a test.
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from tests.reference_cycle.harness import REPO, build_overlay


def measure(seconds: float) -> None:
    from sepa.config import load_config
    from sepa.run import Runtime

    loaded = load_config(REPO / "config" / "default.toml", ["sim.time_base=lockstep"])
    rt = Runtime(loaded, Path(tempfile.mkdtemp()) / "stages.mcap", seconds)
    rt.start()
    loop, p = rt.loop, rt.loop.p
    acc: dict[str, list] = {}
    clock = time.perf_counter

    def wrap(obj, name: str, label: str) -> None:
        f = getattr(obj, name)
        a = acc[label] = [0.0, 0]

        def timed(*args, **kw):
            t = clock()
            r = f(*args, **kw)
            a[0] += clock() - t
            a[1] += 1
            return r

        setattr(obj, name, timed)

    wrap(loop, "cycle", "cycle (total)")
    wrap(p.driver, "read", "driver.read")
    sensors = p.driver._sensors  # a fault-free read samples through sample_clean where it exists
    wrap(sensors, "sample_clean" if hasattr(sensors, "sample_clean") else "sample", "  sim card: sample")
    wrap(p.driver, "write", "driver.write")
    wrap(p.driver._plant, "advance", "  sim plant: advance")
    if not hasattr(p.driver, "_write_lean"):  # the lean write latches in its own body
        wrap(p.driver, "_latch_outputs", "  sim card: D/A latch")
    wrap(p.signals, "process", "signals.process")
    wrap(p.controller, "update", f"controller.update ({p.controller.name})")
    wrap(p.output, "compute", "output.compute")
    wrap(p.guards, "check_state", "guards.check_state")
    wrap(p.guards, "check_timing", "guards.check_timing")
    wrap(p.guards, "check_outputs", "guards.check_outputs")
    wrap(loop, "_check_reference", "reference checks")
    wrap(p.recorder, "put_cycle", "recorder.put_cycle")
    wrap(loop, "_after_cycle", "between cycles (task, status)")
    t0 = clock()
    try:
        loop.run(rt.task())
    finally:
        wall = clock() - t0
        rt.finish()
    n = loop.counters.cycles
    print(f"{n} cycles, loop.run {wall / n * 1e6:.1f} µs per cycle")
    for label, (s, _) in acc.items():
        print(f"  {label:34s} {s / n * 1e6:7.2f} µs")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m tests.reference_cycle.stages", description=__doc__.split("\n\n")[0])
    ap.add_argument("--seconds", type=float, default=5.0)
    ap.add_argument("--before", action="store_true", help="the frozen pre-rewrite cycle")
    a = ap.parse_args(argv)
    if not a.before:
        measure(a.seconds)
        return 0
    with tempfile.TemporaryDirectory() as tmp:
        overlay = build_overlay(Path(tmp) / "overlay")
        env = dict(os.environ, PYTHONPATH=os.pathsep.join([str(overlay), str(REPO)]))
        code = f"from tests.reference_cycle.stages import measure; measure({a.seconds!r})"
        return subprocess.run([sys.executable, "-c", code], env=env, cwd=REPO).returncode


if __name__ == "__main__":
    raise SystemExit(main())
