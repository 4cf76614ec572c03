"""The previous release's cycle, measured in the same run as this checkout's (`python -m bench --baseline REF`).

The baseline (default: the latest tag, else :data:`DEFAULT_BASELINE`, the commit before this
round) is checked out into a temporary ``git worktree`` and exposed as the package ``sepa``
through a tree of symlinks (``sepa`` → its ``daemon/``, ``sepa/drivers`` → its ``drivers/``, as the
Makefile's lint target does for mypy) on ``PYTHONPATH``; this checkout runs from the environment's
own install. Both run the same two measurements, interleaved (new, old, new, old …):

- the lockstep cycle: :data:`CYCLE_SCRIPT`, the embedded default configuration (simulated rig,
  computed torque, 1 kHz, medium sine, recorder on) with ``sim.time_base = lockstep`` through
  ``Runtime`` for a few seconds; per cycle its log's ``compute_s`` (cycle start to the end of the
  output write, the simulated driver's read and write, plant step included) and the loop's wall
  time per cycle (``loop.run()`` / cycles: everything, the recorder's ring included);
- the 60 s default run as a whole process: ``sepa run --lockstep --duration 60``, launch to exit
  (start-up, the run, the log closed and summarised), as a multiple of real time.

Both processes use one bytecode cache of their own (PYTHONPYCACHEPREFIX), filled by the cycle
runs before the whole-process runs are timed.
"""

from __future__ import annotations

import json
import os
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from contextlib import contextmanager
from pathlib import Path
from typing import Iterator

#: the commit before this round (when the repository has no tag)
DEFAULT_BASELINE = "648b8e7"
REPO = Path(__file__).resolve().parent.parent

#: argv: DURATION_S LOG_PATH; prints one JSON object. Uses only what every version since the
#: baseline has (load_config, Runtime, RunTask, read_log).
CYCLE_SCRIPT = r"""
import json, sys, time
import numpy as np
from sepa.config import load_config
from sepa.loop import RunTask
from sepa.recorder import read_log
from sepa.run import Runtime
duration, log = float(sys.argv[1]), sys.argv[2]
rt = Runtime(load_config(None, ["sim.time_base=lockstep"]), log, duration)
rt.start()
t0 = time.perf_counter()
try:
    rt.loop.run(RunTask(rt.duration_s))
finally:
    wall = time.perf_counter() - t0
    result = rt.finish()
c = read_log(result.parts).cycles
comp = c["compute_s"] * 1e6
drv = c["driver_s"] * 1e6
import sepa
print(json.dumps({
    "sepa_file": sepa.__file__,
    "cycles": int(len(c)),
    "compute_p50_us": float(np.percentile(comp, 50)),
    "compute_p99_us": float(np.percentile(comp, 99)),
    "driver_p50_us": float(np.percentile(drv, 50)),
    "wall_us_per_cycle": wall / len(c) * 1e6,
}))
"""


def git(*args: str, cwd: Path = REPO) -> str:
    return subprocess.run(["git", *args], cwd=cwd, capture_output=True, text=True, check=True).stdout.strip()


def default_ref() -> str:
    """The latest tag reachable from HEAD, else DEFAULT_BASELINE."""
    try:
        return git("describe", "--tags", "--abbrev=0")
    except subprocess.CalledProcessError:
        return DEFAULT_BASELINE


@contextmanager
def baseline_tree(ref: str, work: Path) -> Iterator[tuple[Path, dict]]:
    """A worktree of ``ref`` and the PYTHONPATH directory exposing it as ``sepa``; removed afterwards.
    Yields (pythonpath directory, {"ref", "commit", "subject"})."""
    commit = git("rev-parse", "--verify", f"{ref}^{{commit}}")
    tree = work / "tree"
    git("worktree", "add", "--detach", str(tree), commit)
    try:
        path = work / "path"
        pkg = path / "sepa"
        pkg.mkdir(parents=True)
        for entry in (tree / "daemon").iterdir():
            (pkg / entry.name).symlink_to(entry)
        (pkg / "drivers").symlink_to(tree / "drivers")
        yield path, {"ref": ref, "commit": commit, "subject": git("log", "-1", "--format=%s", commit)}
    finally:
        subprocess.run(["git", "worktree", "remove", "--force", str(tree)], cwd=REPO, capture_output=True)
        subprocess.run(["git", "worktree", "prune"], cwd=REPO, capture_output=True)


def _env(work: Path, pythonpath: Path | None) -> dict:
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "PYTHONDONTWRITEBYTECODE")}
    env["PYTHONPYCACHEPREFIX"] = str(work / "pycache")
    env["OPENBLAS_NUM_THREADS"] = "1"
    if pythonpath is not None:
        env["PYTHONPATH"] = str(pythonpath)
    return env


def _cycle(env: dict, duration_s: float, log: Path) -> dict:
    r = subprocess.run(
        [sys.executable, "-c", CYCLE_SCRIPT, f"{duration_s:g}", str(log)],
        capture_output=True,
        text=True,
        env=env,
        timeout=600,
    )
    if r.returncode != 0:
        raise RuntimeError(f"the cycle script failed (exit status {r.returncode}): {r.stderr.strip()[-2000:]}")
    return json.loads(r.stdout.strip().splitlines()[-1])


def _whole(env: dict, duration_s: float, log: Path) -> float:
    cmd = [sys.executable, "-m", "sepa", "run", "--lockstep", "--duration", f"{duration_s:g}", "--json"]
    t0 = time.perf_counter()
    r = subprocess.run([*cmd, "--log", str(log)], capture_output=True, text=True, env=env, timeout=900)
    wall = time.perf_counter() - t0
    if r.returncode != 0:
        raise RuntimeError(f"sepa run failed (exit status {r.returncode}): {r.stderr.strip()[-2000:]}")
    return wall


def measure(ref: str | None, quick: bool) -> dict:
    """The cycle and the whole 60 s run of this checkout ("new") and of ``ref`` ("old"), interleaved."""
    ref = ref or default_ref()
    cycle_s = 2.0 if quick else 10.0
    whole_s = 10.0 if quick else 60.0  # the goal's run is 60 s; --quick only smoke-tests the measurement
    repeats = 1 if quick else 3
    work = Path(tempfile.mkdtemp(prefix="sepa-baseline-"))
    logs = work / "logs"
    logs.mkdir()
    try:
        with baseline_tree(ref, work) as (path, info):
            envs = {"new": _env(work, None), "old": _env(work, path)}
            cycles: dict[str, list[dict]] = {"new": [], "old": []}
            wholes: dict[str, list[float]] = {"new": [], "old": []}
            for i in range(repeats):
                for side, env in envs.items():
                    cycles[side].append(_cycle(env, cycle_s, logs / f"cycle-{side}-{i}.mcap"))
            for i in range(repeats):
                for side, env in envs.items():
                    wholes[side].append(_whole(env, whole_s, logs / f"whole-{side}-{i}.mcap"))
    finally:
        shutil.rmtree(work, ignore_errors=True)
    out: dict = {
        **info,
        "cycle_command": f"embedded default, sim.time_base=lockstep, {cycle_s:g} s through Runtime (bench/baseline.py)",
        "whole_command": f"sepa run --lockstep --duration {whole_s:g} --json",
        "repeats": repeats,
    }
    for side in ("new", "old"):
        runs = cycles[side]
        fig = {k: statistics.median(r[k] for r in runs) for k in runs[0] if k not in ("sepa_file", "cycles")}
        fig["sepa_file"] = runs[0]["sepa_file"]
        fig["cycles"] = runs[0]["cycles"]
        fig["whole_run_wall_s"] = statistics.median(wholes[side])
        fig["whole_run_x_real_time"] = whole_s / fig["whole_run_wall_s"]
        out[side] = fig
    if not out["old"]["sepa_file"].startswith(str(work)):
        raise RuntimeError(f"the baseline run imported {out['old']['sepa_file']}, not the baseline tree")
    return out


def report(res: dict) -> None:
    print(f"previous release: {res['ref']} ({res['commit'][:10]}: {res['subject'][:70]})")
    rows = [
        ("lockstep cycle compute p50, µs", "compute_p50_us", "{:.1f}"),
        ("lockstep cycle compute p99, µs", "compute_p99_us", "{:.1f}"),
        ("lockstep loop wall per cycle, µs", "wall_us_per_cycle", "{:.1f}"),
        (f"{res['whole_command']}: wall, s", "whole_run_wall_s", "{:.2f}"),
        ("  … as a multiple of real time", "whole_run_x_real_time", "{:.1f}"),
    ]
    print(f"  {'':40s} {'this checkout':>14s} {'previous':>10s}")
    for label, key, f in rows:
        print(f"  {label:40s} {f.format(res['new'][key]):>14s} {f.format(res['old'][key]):>10s}")
