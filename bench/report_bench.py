"""Report benchmark: how long `sepa analyze LOG --report` takes, whole process, on an hour at 1 kHz.

    python bench/report_bench.py [--seconds 3600] [--rate 1000] [--log FILE] [--dir DIR] [--keep] [--json]

The log (3.6 M cycle records by default) is analysis_bench's plausible run made to read like a
service log: a controller switch half way, a 60 s fault (the reference running on while the arm
is held), a few hundred command events. ``--log`` times an existing log instead (no synthesis).
Then, in subprocesses as a user runs them: `sepa analyze LOG` (reading and metrics) and
`sepa analyze LOG --report FILE.html` (the same plus the report) — wall-clock and CPU time (user +
system) of each; the difference is what the report adds. In this process, after reading and
analysing once, each figure's drawing and PNG rendering is timed on its own (CPU time).
Timing is measured here, never asserted by tests. A loaded machine stretches wall-clock times:
the CPU times are the steadier figure.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(Path(__file__).resolve().parent))

from analysis_bench import synthesize  # noqa: E402

from sepa.analysis import metrics, plots, report  # noqa: E402
from sepa.analysis.synth import write_log  # noqa: E402
from sepa.recorder.reader import read_log  # noqa: E402
from sepa.states import STATE_CODES  # noqa: E402


def service_like(n: int, rate_hz: float):
    """analysis_bench's cycles plus a switch, a fault span and command events (cycles, events)."""
    c = synthesize(n, rate_hz)
    t_end = n / rate_hz
    t_sw, t_f0, t_f1 = 0.5 * t_end, 0.66 * t_end, 0.66 * t_end + min(60.0, 0.05 * t_end)
    held = (c["t_s"] >= t_f0) & (c["t_s"] < t_f1)
    c["state"][held] = STATE_CODES["faulted"]
    c["error_rad"][held] = 0.5  # the reference ran on while the arm was held
    c["drive_enable"][held] = 0
    events = [
        {"t_s": 0.0, "kind": "state", "from": "starting", "to": "tracking", "reason": "bench"},
        {"t_s": t_sw, "kind": "controller", "from": "computed-torque", "to": "sliding-mode", "by": "bench"},
        {"t_s": t_f0, "kind": "trip", "guard": "estop", "reason": "bench fault"},
        {"t_s": t_f0, "kind": "state", "from": "tracking", "to": "faulted", "reason": "estop"},
        {"t_s": t_f1, "kind": "state", "from": "faulted", "to": "tracking", "reason": "bench reset"},
    ]
    events += [
        {"t_s": k * t_end / 300, "kind": "command", "op": "status", "user": "bench", "result": "accepted"}
        for k in range(300)
    ]
    events.sort(key=lambda e: e["t_s"])
    return c, events


def timed_process(args: list[str]) -> dict:
    """Run a command; its wall-clock and CPU (user + system) time, s."""
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    t0 = time.perf_counter()
    p = subprocess.run(args, capture_output=True, text=True)
    wall = time.perf_counter() - t0
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    if p.returncode != 0:
        raise SystemExit(f"{' '.join(args)} failed ({p.returncode}): {p.stderr[-2000:]}")
    cpu = (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime)
    return {"wall_s": wall, "cpu_s": cpu}


def figure_times(log_path: Path) -> dict:
    """Per figure of the run report: (make s, render s) of CPU time, the Columns step (none: the
    reader's columns are the figures' when read as `sepa analyze --report` reads,
    ``records=False``), and the wall time of all six rendered by report.render_run_figures (forked
    workers, one per CPU)."""
    log = read_log(log_path, columns=metrics.REPORT_FIELDS, records=False)
    result = metrics.analyze(log, progress=False)
    pt = time.process_time
    t0 = pt()
    cols = plots.columns(log.cycles)
    out: dict = {"columns_s": pt() - t0, "figures": {}}
    for fid, _ in report.RUN_FIGURES:
        a = pt()
        fig = report.run_figures_one(fid, cols, result, [])
        b = pt()
        plots.png_bytes(fig)
        out["figures"][fid] = {"make_s": b - a, "render_s": pt() - b}
    t0 = time.perf_counter()
    report.render_run_figures(cols, result, [])
    out["all_figures_parallel_wall_s"] = time.perf_counter() - t0
    out["render_workers"] = report._render_workers(len(report.RUN_FIGURES))
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=3600.0, help="log length, s of cycle time (default 3600)")
    ap.add_argument("--rate", type=float, default=1000.0, help="loop rate, Hz (default 1000)")
    ap.add_argument("--log", type=Path, help="time this log instead of synthesising one")
    ap.add_argument("--dir", type=Path, help="where to write the log and the report (default: a temporary directory)")
    ap.add_argument("--keep", action="store_true", help="keep the synthesised log and the report")
    ap.add_argument("--json", action="store_true", help="print the figures as JSON")
    args = ap.parse_args(argv)
    tmp = Path(tempfile.mkdtemp(prefix="sepa-report-bench-", dir=args.dir))
    try:
        if args.log is not None:
            path = args.log
        else:
            n = int(round(args.seconds * args.rate))
            cycles, events = service_like(n, args.rate)
            path = write_log(tmp / "hour.mcap", cycles, rate_hz=args.rate, events=events)
            del cycles
        sepa = [sys.executable, "-m", "sepa", "analyze", str(path)]
        plain = timed_process(sepa)
        with_report = timed_process([*sepa, "--report", str(tmp / "report.html")])
        figs = figure_times(path)
        records = len(read_log(path, columns=("t_s",), records=False).cycles)
        res = {
            "cpus": os.cpu_count(),
            "load_average_1min": round(os.getloadavg()[0], 2),
            "log": str(path),
            "records": records,
            "analyze": plain,
            "analyze_report": with_report,
            "report_adds_cpu_s": with_report["cpu_s"] - plain["cpu_s"],
            **figs,
        }
        if args.json:
            print(json.dumps(res))
        else:
            print(f"log: {path} ({records} records)")
            print(f"sepa analyze LOG:                 wall {plain['wall_s']:.2f} s, cpu {plain['cpu_s']:.2f} s")
            print(
                f"sepa analyze LOG --report F.html: wall {with_report['wall_s']:.2f} s, cpu {with_report['cpu_s']:.2f} s "
                f"(the report adds {res['report_adds_cpu_s']:.2f} s cpu)"
            )
            print(f"in process: each plotted field copied once {figs['columns_s']:.2f} s cpu; per figure (cpu):")
            for fid, f in figs["figures"].items():
                print(f"  {fid:14s} draw {f['make_s']:.2f} s, render PNG {f['render_s']:.2f} s")
            print(
                f"all six in {figs['render_workers']} forked workers: {figs['all_figures_parallel_wall_s']:.2f} s wall "
                f"({res['cpus']} CPUs, load average {res['load_average_1min']} at the end)"
            )
        if args.keep:
            print(f"kept: {tmp}", file=sys.stderr)
    finally:
        if not args.keep:
            shutil.rmtree(tmp, ignore_errors=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
