"""Before/after, side by side: the frozen pre-rewrite cycle against the current one, same load.

    python -m tests.reference_cycle.ab [--rounds 3] [--seconds 10] [--process-seconds 60]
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
print(json.dumps({"p50_us": fig["p50_us"], "p99_us": fig["p99_us"], "compute_p50_us": fig["compute_p50_us"],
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
    a = ap.parse_args(argv)
    if a.pinning:
        return pinning(a.rounds, a.seconds)
    with tempfile.TemporaryDirectory() as tmp:
        overlay = build_overlay(Path(tmp) / "overlay")
        rows: dict[str, list[dict]] = {"before": [], "after": []}
        print(f"{'side':7s} {'cycle p50':>9s} {'cycle p99':>9s} {'compute p50':>11s} {'driver p50':>10s} "
              f"{'process wall s':>14s} {'× real time':>11s}")  # fmt: skip
        for _ in range(a.rounds):
            for side, ov in (("before", overlay), ("after", None)):
                fig = cycle_figures(ov, a.seconds)
                wall = process_wall(ov, a.process_seconds, Path(tmp))
                fig.update(process_wall_s=wall, x_real_time=a.process_seconds / wall)
                rows[side].append(fig)
                print(f"{side:7s} {fig['p50_us']:9.1f} {fig['p99_us']:9.1f} {fig['compute_p50_us']:11.1f} "
                      f"{fig['driver_p50_us']:10.1f} {wall:14.2f} {fig['x_real_time']:11.1f}", flush=True)  # fmt: skip
        print("medians over the rounds:")
        for side, figs in rows.items():
            med = {
                k: statistics.median(f[k] for f in figs) for k in ("p50_us", "p99_us", "compute_p50_us", "x_real_time")
            }
            print(f"  {side:7s} cycle p50 {med['p50_us']:.1f} µs, p99 {med['p99_us']:.1f} µs, compute_s p50 "
                  f"{med['compute_p50_us']:.1f} µs, {a.process_seconds:g} s run × {med['x_real_time']:.1f} real time")  # fmt: skip
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
