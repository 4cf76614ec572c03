"""Analysis benchmark: how long `sepa analyze` (metrics, no plots) takes on a one-hour 1 kHz log.

    python bench/analysis_bench.py [--seconds 3600] [--rate 1000] [--dir DIR] [--keep] [--json]

Synthesises a log of ``seconds × rate`` cycle records (3.6 M by default) with plausible signals —
a sine reference tracked with a small noisy error, a few step changes, motor commands that
saturate now and then, loop timing with a handful of late cycles — writes it as a real MCAP file
with the real schema (sepa.analysis.synth.write_log: numpy-built chunks, zstd), then times
reading it (read_log) and computing the metrics (sepa.analysis.metrics.analyze), separately and
together. Timing is measured here, never asserted by tests.
"""

from __future__ import annotations

import argparse
import json
import shutil
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

from sepa.analysis.metrics import analyze  # noqa: E402
from sepa.analysis.synth import blank_cycles, write_log  # noqa: E402
from sepa.recorder.reader import read_log  # noqa: E402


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


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=3600.0, help="log length, s of cycle time (default 3600)")
    ap.add_argument("--rate", type=float, default=1000.0, help="loop rate, Hz (default 1000)")
    ap.add_argument("--dir", type=Path, help="where to write the log (default: a temporary directory)")
    ap.add_argument("--keep", action="store_true", help="keep the synthesised log")
    ap.add_argument("--json", action="store_true", help="print the figures as JSON")
    args = ap.parse_args(argv)
    n = int(round(args.seconds * args.rate))
    tmp = Path(tempfile.mkdtemp(prefix="sepa-analysis-bench-", dir=args.dir))
    try:
        path = tmp / "hour.mcap"
        t0 = time.perf_counter()
        cycles = synthesize(n, args.rate)
        t1 = time.perf_counter()
        write_log(
            path,
            cycles,
            rate_hz=args.rate,
            events=[{"t_s": 0.0, "kind": "state", "from": "starting", "to": "tracking", "reason": "bench"}],
        )
        t2 = time.perf_counter()
        del cycles
        log = read_log(path)
        t3 = time.perf_counter()
        result = analyze(log, progress=False)
        t4 = time.perf_counter()
        figures = {
            "records": n,
            "log_bytes": path.stat().st_size,
            "synthesise_s": t1 - t0,
            "write_s": t2 - t1,
            "read_log_s": t3 - t2,
            "metrics_s": t4 - t3,
            "analyze_total_s": t4 - t2,
            "steps_found": len(result["steps"]),
            "late_cycles": result["loop"]["late_cycles"],
        }
        if args.json:
            print(json.dumps(figures))
        else:
            print(
                f"log: {n} records ({args.seconds:g} s at {args.rate:g} Hz), {figures['log_bytes'] / 1e6:.0f} MB "
                f"(synthesised in {figures['synthesise_s']:.1f} s, written in {figures['write_s']:.1f} s)"
            )
            print(
                f"read_log: {figures['read_log_s']:.2f} s; metrics: {figures['metrics_s']:.2f} s; "
                f"sepa analyze without plots: {figures['analyze_total_s']:.2f} s "
                f"({figures['steps_found']} steps, {figures['late_cycles']} late cycles found)"
            )
        if args.keep:
            print(f"kept: {path}")
    finally:
        if not args.keep:
            shutil.rmtree(tmp, ignore_errors=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
