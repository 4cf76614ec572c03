"""Analysis benchmark: how long `sepa analyze` takes on a one-hour 1 kHz log, whole process.

    python bench/analysis_bench.py [--seconds 3600] [--rate 1000] [--log FILE] [--repeat 3]
                                   [--no-report] [--dir DIR] [--keep] [--json]

Synthesises a log of ``seconds × rate`` cycle records (3.6 M by default) with plausible signals —
a sine reference tracked with a small noisy error, a few step changes, motor commands that
saturate now and then, loop timing with a handful of late cycles — writes it as a real MCAP file
with the real schema (sepa.analysis.synth.write_log: numpy-built chunks, zstd, wall-clock log
times and the data-section CRC the recorder writes), or takes ``--log FILE`` (a recorded run).
Then it times, best of ``--repeat``:

* in this process: ``read_log(columns=metrics.FIELDS, records=False)`` as `sepa analyze --json`
  reads (parallel chunk decompression and CRCs, only the metrics' columns decoded from each chunk,
  no record array) and ``metrics.analyze``;
* whole processes, as a user runs them: ``sepa analyze LOG --json`` (goal ≤ 3 s for an hour) and
  ``sepa analyze LOG --report FILE.html`` (goal ≤ 5 s; its plotting is sepa.analysis.report's).

The processes get a bytecode cache of their own (PYTHONPYCACHEPREFIX, filled before the measured
runs), as an installed package has its bytecode, also where PYTHONDONTWRITEBYTECODE=1 is set.
Timing is measured here, never asserted by tests. The machine's load average and CPU count are
printed with the figures: wall-clock figures on a shared machine are only as good as its load.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

from sepa.analysis import metrics  # noqa: E402
from sepa.analysis.synth import blank_cycles, write_log  # noqa: E402
from sepa.recorder.reader import read_log  # noqa: E402

#: the goals of issue 13, whole process, s
GOAL_JSON_S = 3.0
GOAL_REPORT_S = 5.0


def synthesize(n: int, rate_hz: float, seed: int = 7) -> np.ndarray:
    """n plausible cycle records at rate_hz (vectorised)."""
    rng = np.random.default_rng(seed)
    c = blank_cycles(n, rate_hz)
    t = c["t_s"]
    w = np.pi / 4
    ref = np.stack([np.pi / 2 - np.pi / 4 * np.cos(w * t), np.pi - np.pi / 4 * np.cos(w * t)], axis=1)
    # a few set-point steps (zero reference speed) in the last tenth of the run
    hold = t > 0.9 * t[-1]
    if hold.any():
        k = int(np.argmax(hold))
        ref[hold] = ref[k] + 0.2 * (np.floor((t[hold] - t[k]) / 20.0) % 2)[:, None]
    qd_ref = np.stack([np.pi / 4 * w * np.sin(w * t)] * 2, axis=1)
    qd_ref[hold] = 0.0
    err = 0.003 * np.sin(2 * np.pi * 0.3 * t)[:, None] + 0.001 * rng.standard_normal((n, 2))
    c["q_ref_rad"] = ref
    c["qd_ref_rad_s"] = qd_ref
    c["q_raw_rad"] = ref - err
    c["q_rad"] = c["q_raw_rad"]
    c["error_rad"] = err
    c["qd_raw_rad_s"] = qd_ref + 0.2 * rng.standard_normal((n, 2))
    c["qd_rad_s"] = qd_ref + 0.02 * rng.standard_normal((n, 2))
    c["error_rate_rad_s"] = c["qd_ref_rad_s"] - c["qd_rad_s"]
    tau = 0.3 * np.sin(w * t)[:, None] + 0.05 * rng.standard_normal((n, 2))
    c["tau_ctrl_nm"] = tau
    c["tau_motor_nm"][:, :2] = tau
    c["command_v"][:, :2] = tau / 0.276
    sat = rng.random(n) < 0.001
    c["command_v"][sat, 0] = 5.0
    c["saturation_mask"][sat] = 1
    c["card_units"][:, :2] = np.clip(c["command_v"][:, :2], -4.67, 4.67) / 10.0
    c["volts_in"][:, 0:2] = (c["q_raw_rad"] - np.array([np.pi / 2, np.pi])) / 0.2967
    c["volts_in"][:, 2:4] = c["qd_raw_rad_s"] / 7.48
    c["compute_s"] = 60e-6 + 20e-6 * rng.random(n)
    c["driver_s"] = 30e-6 + 10e-6 * rng.random(n)
    c["latency_s"] = 10e-6 * rng.random(n)
    late = rng.choice(n, size=min(n, 25), replace=False)
    c["missed_deadlines"][late] = 1
    c["latency_s"][late] = 1.5 / rate_hz
    return c


def build_log(path: Path, seconds: float, rate_hz: float) -> dict:
    """Synthesise and write the benchmark log; returns the times it took."""
    n = int(round(seconds * rate_hz))
    t0 = time.perf_counter()
    cycles = synthesize(n, rate_hz)
    t1 = time.perf_counter()
    write_log(
        path,
        cycles,
        rate_hz=rate_hz,
        events=[{"t_s": 0.0, "kind": "state", "from": "starting", "to": "tracking", "reason": "bench"}],
        start_wall_time_ns=time.time_ns(),
        data_crc=True,
    )
    t2 = time.perf_counter()
    return {"synthesise_s": t1 - t0, "write_s": t2 - t1}


def _best(fn, repeat: int) -> tuple[float, object]:
    best, out = float("inf"), None
    for _ in range(max(1, repeat)):
        t0 = time.perf_counter()
        out = fn()
        best = min(best, time.perf_counter() - t0)
    return best, out


#: what fills the bytecode cache before the measured runs: the modules `sepa analyze` imports
_WARM = (
    "import sepa.cli, sepa.cli.analyze, sepa.cli._logs, sepa.analysis.metrics, sepa.analysis.loading, "
    "sepa.recorder.reader, sepa.summary, sepa.analysis.report, sepa.analysis.plots, sepa.config"
)


def _env(pycache: Path) -> dict[str, str]:
    """The processes' environment: a bytecode cache of their own (PYTHONPYCACHEPREFIX), as an
    installed package has its bytecode — this environment may set PYTHONDONTWRITEBYTECODE=1, under
    which every run would compile sepa's modules from source (as bench/startup_bench.py does)."""
    env = dict(os.environ)
    env.pop("PYTHONDONTWRITEBYTECODE", None)
    env["PYTHONPYCACHEPREFIX"] = str(pycache)
    return env


def whole_process(args: list[str], repeat: int, env: dict[str, str] | None = None) -> tuple[float, float]:
    """Best wall time of ``python -m sepa ARGS`` (stdout discarded) and the CPU time (user + system,
    all its threads) of that run, s; raises on failure. The CPU time depends far less on what
    else the machine runs than the wall time does. ``env``: the processes' environment (with a
    bytecode cache: one more, unmeasured run fills it first)."""
    import resource

    best = (float("inf"), 0.0)
    if env is not None and "PYTHONPYCACHEPREFIX" in env and not Path(env["PYTHONPYCACHEPREFIX"]).exists():
        subprocess.run([sys.executable, "-c", _WARM], env=env, check=True)
    for _ in range(max(1, repeat)):
        before = resource.getrusage(resource.RUSAGE_CHILDREN)
        t0 = time.perf_counter()
        r = subprocess.run(
            [sys.executable, "-m", "sepa", *args],
            stdout=subprocess.DEVNULL,
            stderr=subprocess.PIPE,
            text=True,
            env=env,
        )
        wall = time.perf_counter() - t0
        after = resource.getrusage(resource.RUSAGE_CHILDREN)
        if r.returncode != 0:
            raise SystemExit(f"sepa {' '.join(args)} failed ({r.returncode}): {r.stderr[-2000:]}")
        cpu = (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime)
        best = min(best, (wall, cpu))
    return best


def parse_args(argv: list[str] | None) -> argparse.Namespace:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=3600.0, help="log length, s of cycle time (default 3600)")
    ap.add_argument("--rate", type=float, default=1000.0, help="loop rate, Hz (default 1000)")
    ap.add_argument("--log", type=Path, help="analyse this log instead of synthesising one")
    ap.add_argument("--repeat", type=int, default=3, help="runs per figure, the best is kept (default 3)")
    ap.add_argument("--no-report", action="store_true", help="skip the --report figure")
    ap.add_argument("--dir", type=Path, help="where to write the log (default: a temporary directory)")
    ap.add_argument("--keep", action="store_true", help="keep the synthesised log")
    ap.add_argument("--json", action="store_true", help="print the figures as JSON")
    return ap.parse_args(argv)


def main(argv: list[str] | None = None) -> int:
    run(parse_args(argv))
    return 0


def bench_figures(quick: bool) -> dict:
    """What `python -m bench` records (docs/PERFORMANCE.md shows ``analyze_json_s`` and
    ``analyze_report_s``): the hour (``--quick``: ten minutes) synthesised, best of 2 (1)."""
    return run(parse_args(["--seconds", "600" if quick else "3600", "--repeat", "1" if quick else "2"]))


def run(args: argparse.Namespace) -> dict:
    """Measure as ``args`` say, print the figures and return them."""
    tmp = Path(tempfile.mkdtemp(prefix="sepa-analysis-bench-", dir=args.dir))
    try:
        figures: dict = {"cpus": os.cpu_count(), "load_average_1min": round(os.getloadavg()[0], 2)}
        if args.log is not None:
            path = args.log
        else:
            path = tmp / "hour.mcap"
            figures.update(build_log(path, args.seconds, args.rate))
        read_s, loaded = _best(lambda: read_log(path, columns=metrics.FIELDS, records=False), args.repeat)
        metrics_s, result = _best(lambda lg=loaded: metrics.analyze(lg, progress=False), args.repeat)
        n = len(loaded.cycles)
        del loaded  # the processes below need the memory
        env = _env(tmp / "pycache")
        json_s, json_cpu = whole_process(["analyze", str(path), "--json"], args.repeat, env)
        report_s = report_cpu = None
        if not args.no_report:
            report_s, report_cpu = whole_process(
                ["analyze", str(path), "--report", str(tmp / "report.html")], args.repeat, env
            )
        figures.update(
            {
                "records": n,
                "log_bytes": path.stat().st_size,
                "read_log_s": read_s,
                "metrics_s": metrics_s,
                "analyze_json_process_s": json_s,
                "analyze_json_s": json_s if n >= 3_600_000 else None,
                "analyze_json_process_cpu_s": json_cpu,
                "analyze_report_process_s": report_s,
                "analyze_report_s": report_s if n >= 3_600_000 else None,
                "analyze_report_process_cpu_s": report_cpu,
                "goal_json_s": GOAL_JSON_S,
                "goal_report_s": GOAL_REPORT_S,
                "steps_found": len(result["steps"]),
                "late_cycles": result["loop"]["late_cycles"],
            }
        )
        if args.json:
            print(json.dumps(figures))
        else:
            if "write_s" in figures:
                print(
                    f"log: {n} records ({n / args.rate:g} s at {args.rate:g} Hz), {figures['log_bytes'] / 1e6:.0f} MB "
                    f"(synthesised in {figures['synthesise_s']:.1f} s, written in {figures['write_s']:.1f} s)"
                )
            else:
                print(f"log: {path}, {n} records, {figures['log_bytes'] / 1e6:.0f} MB")
            print(
                f"in process: read_log {read_s:.2f} s, metrics {metrics_s:.2f} s "
                f"({figures['steps_found']} steps, {figures['late_cycles']} late cycles found)"
            )
            print(
                f"sepa analyze --json:   {json_s:.2f} s whole process (goal <= {GOAL_JSON_S:g} s), CPU {json_cpu:.2f} s"
            )
            if report_s is not None:
                print(
                    f"sepa analyze --report: {report_s:.2f} s whole process (goal <= {GOAL_REPORT_S:g} s), "
                    f"CPU {report_cpu:.2f} s"
                )
            print(
                f"(best of {args.repeat}; {figures['cpus']} CPUs, load average {figures['load_average_1min']} "
                "when the run began)"
            )
        if args.keep and args.log is None:
            print(f"kept: {path}")
    finally:
        if not args.keep:
            shutil.rmtree(tmp, ignore_errors=True)
    return figures


if __name__ == "__main__":
    sys.exit(main())
