"""Start-up of `sepa run` and `sepa start`: launch to the first cycle, beside a bare interpreter start.

    .venv/bin/python bench/startup_bench.py [-n N] [--json] [--no-bytecode-cache]     (also run by `python -m bench`)

Every figure is the median of N runs (wall clock), the commands interleaved so that the machine's
load hits them alike; the ratio to the bare interpreter's start is what holds on a loaded machine.

- peer: ``python -c "import time; print(time.time_ns())"``: launch to the interpreter's first
  statement (the wall time it prints), and its whole process;
- ``sepa run --duration 0.01`` (the embedded default: simulated rig, 1 kHz, real time) and
  ``sepa run --lockstep --duration 0.01``: launch to the first cycle, read from the run's log:
  ``Runtime.start`` records a ``startup`` event with the wall time at which the loop is ready, its
  first cycle next (lockstep: at once; real time: one 1 ms period later, not counted); and the
  whole process (the run, the log closed and summarised);
- ``sepa start`` (the embedded default, sockets and state in a temporary directory): launch to the
  command's return, which waits for the daemon's READY, sent at its first cycle boundary; then
  ``sepa stop``. The daemon is forked from the command (one interpreter); its log's ``startup``
  event splits the time as for `sepa run`, plus ``ready → return``.

"Launch" is the wall time just before ``subprocess.Popen`` forks. The `sepa` entry point of this
interpreter's environment is used (else ``python -m sepa``).

Bytecode: this environment may set PYTHONDONTWRITEBYTECODE=1, under which every start compiles
sepa's modules from source (an installed package has its bytecode). The runs use a bytecode cache
of their own (PYTHONPYCACHEPREFIX in a temporary directory, filled by one unmeasured run of each
command), and the cold start without one is measured too (``--no-bytecode-cache``: only that).

Where the time goes: one more ``sepa run --lockstep`` under ``python -X importtime``, its import
time summed per package (self times, so nothing is counted twice; importtime itself slows the
imports by a few per cent).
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
SEPA = [str(BIN / "sepa")] if (BIN / "sepa").exists() else [sys.executable, "-m", "sepa"]
BARE = [sys.executable, "-c", "import time; print(time.time_ns())"]
#: the run whose start-up is measured: short, so the whole process is mostly start-up and exit
RUN_ARGS = ["run", "--duration", "0.01", "--json"]
#: the goal (issue 13, point 2): launch to the first cycle, s
GOAL_S = 0.5


def _env(work: Path, bytecode_cache: bool) -> dict[str, str]:
    env = {k: v for k, v in os.environ.items() if k not in ("RUNTIME_DIRECTORY", "STATE_DIRECTORY", "PYTHONPATH")}
    env["OPENBLAS_NUM_THREADS"] = "1"
    if bytecode_cache:
        env.pop("PYTHONDONTWRITEBYTECODE", None)
        env["PYTHONPYCACHEPREFIX"] = str(work / "pycache")
    else:
        env["PYTHONDONTWRITEBYTECODE"] = "1"
        env.pop("PYTHONPYCACHEPREFIX", None)
    env["RUNTIME_DIRECTORY"] = str(work / "run")
    env["STATE_DIRECTORY"] = str(work / "state")
    return env


def _spawn(cmd: list[str], env: dict) -> tuple[int, float, subprocess.CompletedProcess]:
    """(launch wall time ns, whole-process wall s, result)."""
    launch = time.time_ns()
    t0 = time.perf_counter()
    r = subprocess.run(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env, timeout=300)
    return launch, time.perf_counter() - t0, r


def startup_event(log: Path) -> dict:
    """The run's ``startup`` event (sepa.run.Runtime._record_startup)."""
    from sepa.recorder import read_log
    from sepa.run import STARTUP_EVENT

    events = read_log(log).events_of(STARTUP_EVENT)
    if not events:
        raise RuntimeError(f"{log}: no {STARTUP_EVENT!r} event (a sepa older than the event?)")
    return events[0]


def _run_once(env: dict, work: Path, tag: str, lockstep: bool, phases: list | None = None) -> tuple[float, float]:
    """(launch → first cycle s, whole process s) of one `sepa run`; its start-up phases (s) appended to
    ``phases``: ``before the runtime`` (launch → the runtime's build: the interpreter, the imports,
    the configuration read and validated) and the event's ``phases_s``."""
    log = work / "logs" / f"{tag}.mcap"
    cmd = [*SEPA, *RUN_ARGS, *(["--lockstep"] if lockstep else []), "--log", str(log)]
    launch, whole, r = _spawn(cmd, env)
    if r.returncode != 0:
        raise RuntimeError(f"{' '.join(cmd[len(SEPA) :])}: exit status {r.returncode}: {r.stderr.strip()}")
    event = startup_event(log)
    first = (int(event["wall_time_ns"]) - launch) / 1e9
    if phases is not None:
        steps = {k: float(v) for k, v in (event.get("phases_s") or {}).items()}
        phases.append({"before the runtime": first - sum(steps.values()), **steps})
    for part in log.parent.glob(f"{tag}*.mcap"):
        part.unlink()
    return first, whole


def _start_once(env: dict, work: Path, phases: list | None = None) -> float:
    """launch → `sepa start` returned (the daemon's loop runs), s; the daemon is stopped afterwards.
    Its start-up phases (s) appended to ``phases``, from the ``startup`` event of the daemon's log:
    ``before the runtime`` (launch → the runtime's build: the command's interpreter, imports and
    configuration, the fork, the daemon's own imports, locks, socket and server), the event's
    ``phases_s``, and ``ready → return`` (the server's hello, the first cycle, READY, the exit)."""
    cmd = [*SEPA, "start", "--set", f"recorder.directory={work}/daemon-logs"]
    launch, whole, r = _spawn(cmd, env)
    stop = subprocess.run([*SEPA, "stop"], env=env, capture_output=True, text=True, timeout=120)
    if r.returncode != 0:
        raise RuntimeError(f"sepa start: exit status {r.returncode}: {r.stderr.strip()}")
    if stop.returncode != 0:
        raise RuntimeError(f"sepa stop: exit status {stop.returncode}: {stop.stderr.strip()}")
    if phases is not None:
        log = Path(next(line.split("log ", 1)[1] for line in r.stdout.splitlines() if line.startswith("  log ")))
        event = startup_event(log)
        ready = (int(event["wall_time_ns"]) - launch) / 1e9
        steps = {k: float(v) for k, v in (event.get("phases_s") or {}).items()}
        phases.append({"before the runtime": ready - sum(steps.values()), **steps, "ready → return": whole - ready})
        for part in log.parent.glob(f"{log.stem}*.mcap"):
            part.unlink()
    return whole


def _bare_once(env: dict) -> tuple[float, float]:
    launch, whole, r = _spawn(BARE, env)
    return (int(r.stdout.strip()) - launch) / 1e9, whole


def _stats(values: list[float], bare: float | None = None) -> dict:
    med = statistics.median(values)
    out = {"median_s": med, "min_s": min(values), "max_s": max(values), "n": len(values)}
    if bare:
        out["x_bare"] = med / bare
    return out


def import_profile(env: dict, work: Path) -> dict:
    """``sepa run --lockstep`` under ``-X importtime``: import time (self, s) per package, largest first."""
    log = work / "logs" / "importtime.mcap"
    cmd = [sys.executable, "-X", "importtime", "-m", "sepa", *RUN_ARGS, "--lockstep", "--log", str(log)]
    r = subprocess.run(cmd, capture_output=True, text=True, env=env, timeout=300)
    groups: dict[str, float] = {}
    total = 0.0
    for line in r.stderr.splitlines():
        parts = line.split("|")
        if not line.startswith("import time:") or len(parts) != 3:
            continue
        try:
            self_us = int(parts[0].replace("import time:", "").strip())
        except ValueError:  # the header line
            continue
        name = parts[2].strip()
        top = name.split(".")[0]
        if top == "sepa":
            pieces = name.split(".")
            deep = len(pieces) > 2 and pieces[1] in ("drivers", "controllers", "recorder", "service")
            key = ".".join(pieces[:3] if deep else pieces[:2])
        elif top in sys.stdlib_module_names or top.startswith("_"):
            key = "(standard library)"
        else:
            key = top
        groups[key] = groups.get(key, 0.0) + self_us / 1e6
        total += self_us / 1e6
    for part in log.parent.glob("importtime*.mcap"):
        part.unlink()
    ranked = dict(sorted(groups.items(), key=lambda kv: -kv[1]))
    return {
        "command": " ".join(["python -X importtime -m sepa", *RUN_ARGS, "--lockstep"]),
        "total_s": total,
        "self_s": ranked,
    }


def measure(n: int, bytecode_cache: bool = True, cold_too: bool = True) -> dict:
    work = Path(tempfile.mkdtemp(prefix="sepa-startup-bench-"))
    for d in ("run", "state", "logs"):
        (work / d).mkdir()
    env = _env(work, bytecode_cache)
    samples: dict[str, list[float]] = {
        k: []
        for k in ("bare_first", "bare_whole", "run_first", "run_whole", "lockstep_first", "lockstep_whole", "start")
    }
    phases: dict[str, list[dict]] = {"run": [], "lockstep": []}
    start_phases: list[dict] = []
    try:
        # unmeasured: fills the bytecode cache (and the page cache) for every command
        _bare_once(env)
        _run_once(env, work, "warm-rt", lockstep=False)
        _run_once(env, work, "warm-ls", lockstep=True)
        _start_once(env, work)
        for i in range(n):
            first, whole = _bare_once(env)
            samples["bare_first"].append(first)
            samples["bare_whole"].append(whole)
            first, whole = _run_once(env, work, f"rt-{i}", lockstep=False, phases=phases["run"])
            samples["run_first"].append(first)
            samples["run_whole"].append(whole)
            first, whole = _run_once(env, work, f"ls-{i}", lockstep=True, phases=phases["lockstep"])
            samples["lockstep_first"].append(first)
            samples["lockstep_whole"].append(whole)
            samples["start"].append(_start_once(env, work, start_phases))
        cold: list[float] = []
        if cold_too and bytecode_cache:
            cold_env = _env(work, bytecode_cache=False)
            for i in range(n):
                cold.append(_run_once(cold_env, work, f"cold-{i}", lockstep=True)[0])
        profile = import_profile(env, work)
    finally:
        subprocess.run([*SEPA, "stop"], env=env, capture_output=True, timeout=120)  # in case a start was left
        shutil.rmtree(work, ignore_errors=True)
    bare = statistics.median(samples["bare_first"])
    bare_whole = statistics.median(samples["bare_whole"])
    sepa = " ".join(["sepa", *RUN_ARGS])
    figures = {
        "bare_first_statement": {
            "label": "python -c 'import time; print(time.time_ns())': launch to first statement",
            **_stats(samples["bare_first"]),
        },
        "bare_whole": {"label": "python -c ...: whole process", **_stats(samples["bare_whole"])},
        "run_first_cycle": {
            "label": f"{sepa}: launch to first cycle",
            "command": sepa,
            **_stats(samples["run_first"], bare),
        },
        "run_whole": {"label": f"{sepa}: whole process", "command": sepa, **_stats(samples["run_whole"], bare_whole)},
        "lockstep_first_cycle": {
            "label": f"{sepa} --lockstep: launch to first cycle",
            "command": f"{sepa} --lockstep",
            **_stats(samples["lockstep_first"], bare),
        },
        "lockstep_whole": {
            "label": f"{sepa} --lockstep: whole process",
            "command": f"{sepa} --lockstep",
            **_stats(samples["lockstep_whole"], bare_whole),
        },
        "start_ready": {
            "label": "sepa start: launch to return (the daemon's loop runs)",
            "command": "sepa start",
            **_stats(samples["start"], bare_whole),
        },
    }
    if cold:
        figures["lockstep_first_cycle_cold"] = {
            "label": f"{sepa} --lockstep, no bytecode cache: launch to first cycle",
            "command": f"PYTHONDONTWRITEBYTECODE=1 {sepa} --lockstep",
            **_stats(cold, bare),
        }
    phase_medians = {
        mode: {k: statistics.median(p[k] for p in runs if k in p) for k in runs[0]} if runs else {}
        for mode, runs in phases.items()
    }
    return {
        "n": n,
        "phases_s": phase_medians,
        "start_phases_s": {k: statistics.median(p[k] for p in start_phases) for k in start_phases[0]}
        if start_phases
        else {},
        "bytecode_cache": bytecode_cache,
        "goal_s": GOAL_S,
        "load_average": os.getloadavg(),
        "figures": figures,
        "import_profile": profile,
    }


def report(res: dict) -> None:
    cache = (
        "a bytecode cache of their own" if res["bytecode_cache"] else "no bytecode cache (PYTHONDONTWRITEBYTECODE=1)"
    )
    print(
        f"start-up, median of {res['n']} interleaved runs, with {cache} (load average at start: "
        f"{res['load_average'][0]:.1f})"
    )
    for f in res["figures"].values():
        ratio = f"{f['x_bare']:5.1f}x bare" if "x_bare" in f else " " * 11
        print(
            f"  {f['label']:70s} {f['median_s'] * 1e3:7.0f} ms  {ratio}  (min {f['min_s'] * 1e3:.0f}, max {f['max_s'] * 1e3:.0f})"
        )
    for mode, ph in res.get("phases_s", {}).items():
        steps = ", ".join(f"{k} {v * 1e3:.0f}" for k, v in ph.items())
        print(f"  phases of `sepa run{' --lockstep' if mode == 'lockstep' else ''}`, median ms: {steps}")
    if res.get("start_phases_s"):
        steps = ", ".join(f"{k} {v * 1e3:.0f}" for k, v in res["start_phases_s"].items())
        print(f"  phases of `sepa start` (its daemon's startup event), median ms: {steps}")
    prof = res["import_profile"]
    print(f"  imports of {prof['command']}: {prof['total_s'] * 1e3:.0f} ms in all (self times per package):")
    for name, s in list(prof["self_s"].items())[:12]:
        print(f"    {name:40s} {s * 1e3:6.0f} ms")


def bench_figures(quick: bool) -> dict:
    """What `python -m bench` records (and docs/PERFORMANCE.md shows): the figures, printed as well."""
    res = measure(3 if quick else 9, cold_too=not quick)
    report(res)
    return res


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(
        prog="bench/startup_bench.py", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument("-n", type=int, default=3 if os.environ.get("SEPA_BENCH_QUICK") else 9, help="runs per figure")
    ap.add_argument("--json", action="store_true", help="print the figures as one JSON object")
    ap.add_argument("--no-bytecode-cache", action="store_true", help="measure without a bytecode cache only")
    args = ap.parse_args(argv)
    res = measure(args.n, bytecode_cache=not args.no_bytecode_cache)
    if args.json:
        print(json.dumps(res))
    else:
        report(res)
    return 0


if __name__ == "__main__":
    sys.exit(main())
