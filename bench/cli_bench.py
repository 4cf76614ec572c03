"""CLI start-up benchmark: `sepa` commands side by side with a bare interpreter start (wall clock).

    .venv/bin/python bench/cli_bench.py [-n N] [--json] [--pythonpath DIR]     (also run by `python -m bench`)

Each figure is the median of N runs, the commands interleaved so that the machine's load hits
them alike (on a shared machine the ratios to the bare start are what hold):

- ``python -c pass`` (the peer), ``sepa --help``;
- ``sepa status --json`` with no daemon and against a running one (``sepa start`` with the
  embedded default configuration; ``RUNTIME_DIRECTORY`` / ``STATE_DIRECTORY`` in a temporary
  directory so that the default address is a private socket);
- ``sepa run --lockstep --duration 0.01``: the whole process, and launch to the first cycle (the
  moment ``ControlLoop.run`` is entered, written by a wrapper that patches it when ``sepa.loop``
  is first imported, so that nothing is imported earlier than `sepa` itself would).

``--pythonpath DIR`` runs every `sepa` command with ``PYTHONPATH=DIR`` (e.g. a directory holding a
``sepa`` symlink to another tree's ``daemon/``): the same figures for another version.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

BIN = Path(sys.executable).parent
SEPA = str(BIN / "sepa") if (BIN / "sepa").exists() else None
#: `sepa ARGS` that writes time.time_ns() to argv[1] when ControlLoop.run is entered
FIRST_CYCLE = r"""
import importlib.util, sys, time
out = sys.argv.pop(1)
class Hook:
    def find_spec(self, name, path, target=None):
        if name != "sepa.loop":
            return None
        sys.meta_path.remove(self)
        spec = importlib.util.find_spec(name)
        loader_exec = spec.loader.exec_module
        def exec_module(module):
            loader_exec(module)
            run = module.ControlLoop.run
            def wrapped(self, *a, **k):
                with open(out, "w") as f:
                    f.write(str(time.time_ns()))
                return run(self, *a, **k)
            module.ControlLoop.run = wrapped
        spec.loader.exec_module = exec_module
        return spec
sys.meta_path.insert(0, Hook())
from sepa.cli import main
sys.exit(main(sys.argv[1:]))
"""


def _timed(cmd: list[str], env: dict) -> tuple[float, subprocess.CompletedProcess]:
    t0 = time.perf_counter()
    r = subprocess.run(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env)
    return time.perf_counter() - t0, r


def measure(n: int, pythonpath: str | None) -> dict:
    sepa = [SEPA] if SEPA else [sys.executable, "-m", "sepa"]
    work = Path(tempfile.mkdtemp(prefix="sepa-cli-bench-"))
    base = {k: v for k, v in os.environ.items() if k not in ("RUNTIME_DIRECTORY", "STATE_DIRECTORY", "PYTHONPATH")}
    base["OPENBLAS_NUM_THREADS"] = "1"
    ours = dict(base, **({"PYTHONPATH": pythonpath} if pythonpath else {}))
    no_daemon = dict(ours, RUNTIME_DIRECTORY=str(work / "none"))
    with_daemon = dict(base, RUNTIME_DIRECTORY=str(work / "run"), STATE_DIRECTORY=str(work / "state"))
    (work / "none").mkdir()
    (work / "run").mkdir()
    cases = {
        "bare": ("python -c pass", [sys.executable, "-c", "pass"], base),
        "help": ("sepa --help", [*sepa, "--help"], ours),
        "status_no_daemon": ("sepa status --json (no daemon)", [*sepa, "status", "--json"], no_daemon),
        "status_daemon": (
            "sepa status --json (running daemon)",
            [*sepa, "status", "--json"],
            dict(with_daemon, **({"PYTHONPATH": pythonpath} if pythonpath else {})),
        ),
    }
    start = subprocess.run(
        [*sepa, "start", "--set", f"recorder.directory={work}/daemon-logs"],
        env=with_daemon,
        capture_output=True,
        text=True,
        timeout=120,
    )
    if start.returncode != 0:
        raise RuntimeError(f"sepa start failed: {start.stderr}")
    samples: dict[str, list[float]] = {k: [] for k in [*cases, "run_whole", "run_first_cycle"]}
    try:
        for i in range(n):
            for key, (_, cmd, env) in cases.items():
                dt, r = _timed(cmd, env)
                if key == "status_daemon" and r.returncode != 0:
                    raise RuntimeError(f"status against the daemon failed: {r.stderr}")
                samples[key].append(dt)
            run = ["run", "--lockstep", "--duration", "0.01", "--json", "--log"]
            dt, r = _timed([*sepa, *run, str(work / f"whole-{i}.mcap")], ours)
            if r.returncode != 0:
                raise RuntimeError(f"sepa run failed: {r.stderr}")
            samples["run_whole"].append(dt)
            stamp = work / f"first-cycle-{i}"
            t0 = time.time_ns()
            subprocess.run(
                [sys.executable, "-c", FIRST_CYCLE, str(stamp), *run, str(work / f"first-{i}.mcap")],
                stdout=subprocess.DEVNULL,
                env=ours,
                check=True,
            )
            samples["run_first_cycle"].append((int(stamp.read_text()) - t0) / 1e9)
    finally:
        subprocess.run([*sepa, "stop"], env=with_daemon, capture_output=True, timeout=60)
        shutil.rmtree(work, ignore_errors=True)
    labels = {k: v[0] for k, v in cases.items()}
    labels["run_whole"] = "sepa run --lockstep --duration 0.01 (whole process)"
    labels["run_first_cycle"] = "sepa run --lockstep --duration 0.01: launch to first cycle"
    bare = statistics.median(samples["bare"])
    return {
        k: {
            "label": labels[k],
            "median_s": statistics.median(v),
            "min_s": min(v),
            "n": len(v),
            "x_bare": statistics.median(v) / bare,
        }
        for k, v in samples.items()
    }


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(
        prog="bench/cli_bench.py", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument("-n", type=int, default=3 if os.environ.get("SEPA_BENCH_QUICK") else 9, help="runs per figure")
    ap.add_argument("--json", action="store_true", help="print the figures as one JSON object")
    ap.add_argument("--pythonpath", metavar="DIR", help="PYTHONPATH of every sepa command (another tree)")
    args = ap.parse_args(argv)
    res = measure(args.n, args.pythonpath)
    if args.json:
        print(json.dumps(res))
        return 0
    report(res)
    return 0


def report(res: dict) -> None:
    n = next(iter(res.values()))["n"]
    print(f"CLI start-up, median of {n} interleaved runs (machine load: {os.getloadavg()[0]:.1f})")
    for r in res.values():
        print(
            f"  {r['label']:58s} {r['median_s'] * 1e3:7.0f} ms  {r['x_bare']:5.1f}x bare  (min {r['min_s'] * 1e3:.0f})"
        )


def bench_figures(quick: bool) -> dict:
    """What `python -m bench` records (and docs/PERFORMANCE.md shows): the figures, printed as well."""
    res = measure(3 if quick else 9, None)
    report(res)
    return res


if __name__ == "__main__":
    sys.exit(main())
