"""Where a lockstep cycle's microseconds go: each stage's wall time per cycle.

    python -m tests.reference_cycle.stages [--seconds 5] [--config FILE] [--before | --against REF [--rounds 3]]

:func:`profile_stages` wraps the stage methods of one lockstep run (driver read and write, the sim
card's sampling, the plant's advance, the D/A latch, signals, the reference, the controller's
update, the output stage, the guards, the reference checks, put_cycle, the work between cycles)
with ``time.perf_counter`` and returns µs per cycle for each, the cost of the wrapper itself
(measured on an empty function, per call) taken off. Nested rows (indented) are inside the row
above them. ``cycle: its own code`` is the cycle total less its top-level stages: what
``ControlLoop.cycle`` does inline (the float conversions, the state checks, the record's list) and
what the wrappers cost beyond their hot-loop figure (cold caches); :func:`inline_code_us`, the last
row, measures the inline code alone with every stage stubbed.
``--before`` runs the frozen pre-rewrite cycle (tests/reference_cycle/harness.py overlay) in a
child interpreter instead; ``--against REF`` runs git revision REF's daemon/drivers trees and this
checkout alternately (medians of ``--rounds`` pairs) and prints both columns. A profiling tool, not
a test; bench/lockstep.py puts its table into docs/PERFORMANCE.md.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from tests.reference_cycle.harness import REPO, build_overlay

DEFAULT_CONFIG = REPO / "config" / "default.toml"
#: the row of the whole cycle, and of what it does inline
TOTAL = "cycle (total)"
OWN = "cycle: its own code"


def _wrapper_costs_s(clock) -> tuple[float, float]:
    """What one timing wrapper adds, s per call: (to its own row, to the row it is called from),
    measured on an empty function (best of 5)."""

    def f(*args, **kw):
        return None

    def timed(*args, **kw):
        t = clock()
        r = f(*args, **kw)
        a[0] += clock() - t
        a[1] += 1
        return r

    n = 20000
    own = outer = float("inf")
    for _ in range(5):
        a = [0.0, 0]
        t0 = clock()
        for _ in range(n):
            timed(1, 2)
        wrapped = clock() - t0
        t0 = clock()
        for _ in range(n):
            f(1, 2)
        plain = clock() - t0
        own = min(own, a[0] / n)
        outer = min(outer, (wrapped - plain) / n)
    return max(own, 0.0), max(outer, 0.0)


def inline_code_us(config: str | Path = DEFAULT_CONFIG, overrides: list[str] | tuple[str, ...] = ()) -> float:
    """µs per cycle of ``ControlLoop.cycle``'s own code alone: a tracking loop whose every stage
    (driver, signals, reference, law, output stage, guards, reference checks, recorder) is replaced
    by a stub returning that stage's last real result, fastest of 7 blocks of 5000 cycles, less the
    stubs' call cost. Hot caches: a floor, not what a cycle in the run pays."""
    from sepa.config import load_config
    from sepa.run import Runtime

    loaded = load_config(Path(config), ["sim.time_base=lockstep", *overrides])
    rt = Runtime(loaded, Path(tempfile.mkdtemp()) / "stages-inline.mcap", 1.0)
    rt.start()
    loop, p = rt.loop, rt.loop.p
    try:
        task = rt.task()
        task.begin(loop, 0.0)
        for k in range(300):
            loop.cycle(k * loop.period_s, loop.period_s, 0.0, 0)
            loop.counters.cycles += 1
            loop._after_cycle(k * loop.period_s, task)
        if not hasattr(loop.reference, "sample_f") or not hasattr(p.output, "compute_f"):
            return math.nan  # a cycle from before the float path (--before): not stubbed the same way
        sample = p.driver.read(p.read_timeout_s)
        sig = p.signals.process(sample.t_s, sample.volts, sample.sample_counter)
        ref_f = loop.reference.sample_f(0.3)
        js = p.output.joint_saturated

        def noop(*a, **kw):
            return None

        stubs = [
            (p.driver, "read", lambda *a: sample),
            (p.signals, "process", lambda *a: sig),
            (loop.reference, "sample_f", lambda t: ref_f),
            (p.output, "compute_f", lambda a, b: js),
            (loop, "_check_reference", noop),
            (p.driver, "write", noop),
            (p.recorder, "put_cycle", noop),
        ] + [(p.guards, name, noop) for name in ("check_state", "check_timing", "check_outputs")]
        for obj, name, f in stubs:
            setattr(obj, name, f)
        loop._ctrl, loop._ctrl_f = p.controller, lambda *a: (0.1, -0.1)
        n, best = 5000, math.inf
        for _ in range(7):
            t0 = time.perf_counter()
            for _ in range(n):
                loop.cycle(0.3, loop.period_s, 0.0, 0)
            best = min(best, (time.perf_counter() - t0) / n)
        t0 = time.perf_counter()
        for _ in range(n):  # one call per stub, as the cycle makes them
            noop(1, 2), noop(1, 2), noop(1, 2), noop(1, 2), noop(1, 2), noop(1, 2)
            noop(1, 2), noop(1, 2), noop(1, 2), noop(1, 2), noop(1, 2)
        calls = (time.perf_counter() - t0) / n
        for obj, name, _ in stubs:
            if name in vars(obj):
                delattr(obj, name)
        return max(best - calls, 0.0) * 1e6
    finally:
        rt.finish()


def profile_stages(
    config: str | Path = DEFAULT_CONFIG, seconds: float = 5.0, overrides: list[str] | tuple[str, ...] = ()
) -> list[tuple[str, float]]:
    """One lockstep ``sepa run`` of ``config`` for ``seconds`` simulated s with every stage timed.

    Returns (stage, µs per cycle) rows, the whole cycle first and ``loop.run per cycle`` last;
    a stage's name starts with two spaces when it is inside the row above it."""
    from sepa.config import load_config
    from sepa.loop import ActiveReference
    from sepa.run import Runtime

    try:
        from sepa.controllers.base import float_update
    except ImportError:  # the frozen cycle (--before): every law through update

        def float_update(controller):
            return None

    loaded = load_config(Path(config), ["sim.time_base=lockstep", *overrides])
    rt = Runtime(loaded, Path(tempfile.mkdtemp()) / "stages.mcap", seconds)
    rt.start()
    loop, p = rt.loop, rt.loop.p
    acc: dict[str, list] = {}
    clock = time.perf_counter
    restore: list = []

    def wrap(obj, name: str, label: str) -> None:
        f = getattr(obj, name, None)
        if f is None:
            return
        a = acc[label] = [0.0, 0]

        def timed(*args, **kw):
            t = clock()
            r = f(*args, **kw)
            a[0] += clock() - t
            a[1] += 1
            return r

        if isinstance(obj, type):  # a class attribute: the instances' self comes first
            restore.append((obj, name, f))
        setattr(obj, name, timed)

    ctrl = p.controller
    wrap(loop, "cycle", TOTAL)
    wrap(p.driver, "read", "driver.read")
    sensors = getattr(p.driver, "_sensors", None)  # a fault-free read samples through sample_clean where it exists
    wrap(sensors, "sample_clean" if hasattr(sensors, "sample_clean") else "sample", "  sim card: sample")
    wrap(p.driver, "write", "driver.write")
    wrap(getattr(p.driver, "_plant", None), "advance", "  sim plant: advance")
    if not hasattr(p.driver, "_write_lean"):  # the lean write latches in its own body
        wrap(p.driver, "_latch_outputs", "  sim card: D/A latch")
    wrap(p.signals, "process", "signals.process")
    wrap(
        ActiveReference,
        "sample_f" if hasattr(ActiveReference, "sample_f") else "sample",
        "reference sample (trajectory)",
    )
    fast = float_update(ctrl)
    wrap(ctrl, "update_f" if fast is not None else "update", f"controller.update ({ctrl.name})")
    wrap(p.output, "compute_f" if hasattr(p.output, "compute_f") else "compute", "output.compute")
    wrap(p.guards, "check_state", "guards.check_state")
    wrap(p.guards, "check_timing", "guards.check_timing")
    wrap(p.guards, "check_outputs", "guards.check_outputs")
    wrap(loop, "_check_reference", "reference checks")
    wrap(p.recorder, "put_cycle", "recorder.put_cycle")
    wrap(loop, "_after_cycle", "between cycles (task, status)")
    own_cost, outer_cost = _wrapper_costs_s(clock)
    t0 = clock()
    try:
        loop.run(rt.task())
    finally:
        wall = clock() - t0
        for obj, name, f in restore:
            setattr(obj, name, f)
        rt.finish()
    n = loop.counters.cycles
    # a row's time includes its own wrapper's share once per call, and the whole wrapper of every
    # wrapped call made inside it
    per = {label: max(s - k * own_cost, 0.0) for label, (s, k) in acc.items()}
    calls = {label: k for label, (_, k) in acc.items()}
    inner = {"  sim card: sample": "driver.read", "  sim plant: advance": "driver.write"}
    inner["  sim card: D/A latch"] = "driver.write"
    for label, parent in inner.items():
        if label in per and parent in per:
            per[parent] = max(per[parent] - calls[label] * outer_cost, 0.0)
    top = [k for k in per if not k.startswith(" ") and k not in (TOTAL, "between cycles (task, status)")]
    inside = sum(calls[k] for k in top) + sum(calls[k] for k in inner if k in calls)
    per[TOTAL] = max(per[TOTAL] - inside * outer_cost, 0.0)
    per = {label: s / n * 1e6 for label, s in per.items()}
    rows = [(label, per[label]) for label in acc]
    rows.insert(1, (OWN, max(per[TOTAL] - sum(per[k] for k in top), 0.0)))
    rows.append(("loop.run per cycle (wrappers included)", wall / n * 1e6))
    rows.append(("cycle's inline code alone, stages stubbed (hot)", inline_code_us(config, overrides)))
    return rows


def print_rows(rows: list[tuple[str, float]]) -> None:
    for label, us in rows:
        print(f"  {label:40s} {us:7.2f} µs")


def overlay_of_ref(ref: str, dest: Path) -> Path:
    """A ``sepa`` package under ``dest`` holding git revision ``ref``'s daemon/ and drivers/ trees."""
    import io
    import tarfile

    blob = subprocess.run(["git", "archive", ref, "daemon", "drivers"], cwd=REPO, capture_output=True, check=True)
    with tarfile.open(fileobj=io.BytesIO(blob.stdout)) as tar:
        tar.extractall(dest / "src", filter="data")
    (dest / "src" / "daemon").rename(dest / "sepa")
    (dest / "src" / "drivers").rename(dest / "sepa" / "drivers")
    return dest


def _child_rows(overlay: Path | None, config: Path, seconds: float) -> list[tuple[str, float]]:
    env = dict(os.environ)
    if overlay is not None:
        env["PYTHONPATH"] = os.pathsep.join([str(overlay), str(REPO)])
    args = ["--seconds", str(seconds), "--config", str(config), "--json"]
    code = f"import sys; from tests.reference_cycle.stages import main; sys.exit(main({args!r}))"
    out = subprocess.run([sys.executable, "-c", code], env=env, cwd=REPO, capture_output=True, text=True, check=True)
    return [tuple(r) for r in json.loads(out.stdout.strip().splitlines()[-1])]


def compare(ref: str, rounds: int, config: Path, seconds: float) -> list[tuple[str, float, float]]:
    """(stage, µs at ``ref``, µs in this checkout), medians over ``rounds`` interleaved pairs of runs
    (each in its own interpreter, so both sides share the machine's load)."""
    import statistics

    with tempfile.TemporaryDirectory() as tmp:
        overlay = overlay_of_ref(ref, Path(tmp))
        sides: dict[str, list[dict[str, float]]] = {"ref": [], "now": []}
        for _ in range(rounds):
            sides["ref"].append(dict(_child_rows(overlay, config, seconds)))
            sides["now"].append(dict(_child_rows(None, config, seconds)))
    labels = list(sides["now"][0]) + [k for k in sides["ref"][0] if k not in sides["now"][0]]
    med = {
        side: {k: statistics.median(r.get(k, float("nan")) for r in runs) for k in labels}
        for side, runs in sides.items()
    }
    return [(k, med["ref"][k], med["now"][k]) for k in labels]


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m tests.reference_cycle.stages", description=__doc__.split("\n\n")[0])
    ap.add_argument("--seconds", type=float, default=5.0)
    ap.add_argument("--config", type=Path, default=DEFAULT_CONFIG)
    ap.add_argument("--before", action="store_true", help="the frozen pre-rewrite cycle")
    ap.add_argument("--json", action="store_true", help="print the rows as JSON")
    ap.add_argument("--against", metavar="REF", help="a git revision: its stages beside this checkout's, interleaved")
    ap.add_argument("--rounds", type=int, default=3, help="with --against: pairs of runs (medians)")
    a = ap.parse_args(argv)
    if a.against:
        rows3 = compare(a.against, a.rounds, a.config, a.seconds)
        print(
            f"  {'stage (µs per cycle, medians of ' + str(a.rounds) + ')':40s} {a.against[:10]:>10s} {'now':>8s} {'ratio':>6s}"
        )
        for label, before, after in rows3:
            ratio = after / before if before > 0 else float("nan")
            print(f"  {label:40s} {before:10.2f} {after:8.2f} {ratio:6.2f}")
        return 0
    if not a.before:
        rows = profile_stages(a.config, a.seconds)
        print(json.dumps(rows)) if a.json else print_rows(rows)
        return 0
    with tempfile.TemporaryDirectory() as tmp:
        overlay = build_overlay(Path(tmp) / "overlay")
        env = dict(os.environ, PYTHONPATH=os.pathsep.join([str(overlay), str(REPO)]))
        args = ["--seconds", str(a.seconds), "--config", str(a.config)] + (["--json"] if a.json else [])
        code = f"import sys; from tests.reference_cycle.stages import main; sys.exit(main({args!r}))"
        return subprocess.run([sys.executable, "-c", code], env=env, cwd=REPO).returncode


if __name__ == "__main__":
    raise SystemExit(main())
