"""Section `latency`: wake-up latency of the real-time loop at 1 kHz, beside cyclictest's.

sepa: the default configuration (simulated rig, 1 kHz, SCHED_FIFO priority 80 and mlockall as
configured in ``[loop.realtime]``, recorder on) run in real time through ``Runtime``; latency is
the log's ``latency_s`` (cycle start minus its absolute deadline, measured in Python right after
``clock_nanosleep`` returns, so it includes the return path through ctypes).

cyclictest (Debian's rt-tests; installed with apt-get when missing and permitted), run right
after on the same machine: ``cyclictest -m -p 80 -i 1000 -l N -q -h 10000`` (mlockall, SCHED_FIFO
80, 1000 µs interval, one thread, clock_nanosleep to absolute times, a 1 µs-bin histogram up to
10 ms). Its percentiles are read from that histogram (nearest rank, whole µs); its max from its
summary. Note: cyclictest also holds /dev/cpu_dma_latency at 0 while it runs; sepa does not.
"""

from __future__ import annotations

import os
import shutil
import subprocess

import numpy as np

from bench.common import DEFAULT_CONFIG, BenchContext, config_arg, emit, heading, note, pct, run_loop, table
from sepa.doctor.cyclictest import find_cyclictest, run_cyclictest

NAME = "latency"
TITLE = "2. latency: wake-up latency at 1 kHz, real time, SCHED_FIFO 80 (sepa loop vs cyclictest)"

PERCENTILES = (50.0, 99.0, 99.9)


def find_or_install_cyclictest() -> tuple[str | None, str]:
    """Path of cyclictest, installing Debian's rt-tests when it is missing. (path or None, how/why)."""
    path = find_cyclictest()
    if path:
        return path, "found"
    apt = shutil.which("apt-get")
    if apt is None:
        return None, "cyclictest is not installed and there is no apt-get to install rt-tests"
    if os.geteuid() != 0:
        return None, "cyclictest is not installed and installing rt-tests needs root"
    env = dict(os.environ, DEBIAN_FRONTEND="noninteractive")

    def apt_get(*args: str) -> str | None:
        """None on success, else the reason (last line of apt-get's error output)."""
        try:
            proc = subprocess.run([apt, *args], env=env, capture_output=True, text=True, timeout=300)
        except (OSError, subprocess.TimeoutExpired) as exc:
            return f"apt-get {' '.join(args)}: {exc}"
        if proc.returncode == 0:
            return None
        tail = (proc.stderr or proc.stdout).strip().splitlines()
        return f"apt-get {' '.join(args)}: {tail[-1] if tail else f'exit status {proc.returncode}'}"

    emit("  cyclictest missing: apt-get install -y rt-tests ...")
    why = apt_get("install", "-y", "rt-tests")
    if why is not None:
        emit(f"  ... {why}; apt-get update, then again")
        why = apt_get("update") or apt_get("install", "-y", "rt-tests")
    path = find_cyclictest()
    if why is None and path:
        return path, "installed rt-tests with apt-get"
    return None, f"could not install rt-tests ({why or 'no cyclictest after installing'})"


def run(ctx: BenchContext) -> dict:
    heading(TITLE)
    seconds = 3.0 if ctx.quick else 30.0
    loops = int(seconds * 1000)
    results: dict = {"seconds": seconds}

    out = run_loop(ctx, DEFAULT_CONFIG, [], seconds, "latency-1khz")
    c = out.cycles
    lat = c["latency_s"] * 1e6
    sepa = {
        "samples": len(lat),
        **{f"p{q:g}_us": pct(lat, q) for q in PERCENTILES},
        "max_us": float(lat.max()),
        "late_cycles": int(np.count_nonzero(c["missed_deadlines"])),
        "compute_p50_us": pct(c["compute_s"] * 1e6, 50),
        "compute_p99_us": pct(c["compute_s"] * 1e6, 99),
        "dropped": out.summary["recorder"]["dropped"],
        "warnings": out.warnings,
        "command": out.command,
    }
    results["sepa"] = sepa
    note(
        f"sepa: {out.command}\n(config {config_arg(DEFAULT_CONFIG)}: 1 kHz, loop.realtime.fifo_priority = 80, "
        "lock_memory = true, not pinned; recorder writing MCAP in its own process)"
    )
    for w in out.warnings:
        note(f"warning from the run: {w}")

    rows = [
        [
            "sepa loop (CPython, sim driver, recorder on)",
            sepa["samples"],
            sepa["p50_us"],
            sepa["p99_us"],
            sepa["p99.9_us"],
            sepa["max_us"],
            sepa["late_cycles"],
        ]
    ]
    path, how = find_or_install_cyclictest()
    results["cyclictest_status"] = how
    if path is None:
        note(f"cyclictest: unavailable — {how}")
        results["cyclictest"] = None
    else:
        variants = [("cyclictest", [])]
        if not ctx.quick:
            variants.append(("cyclictest --laptop (cpu_dma_latency untouched, as sepa)", ["--laptop"]))
        results["cyclictest"] = {}
        for label, extra in variants:
            try:
                cmd, ct = run_cyclictest(path, loops, extra)
            except (OSError, RuntimeError, ValueError, subprocess.SubprocessError) as exc:
                note(f"{label}: failed — {exc}")
                results["cyclictest"][label] = {"error": str(exc)}
                continue
            res = {
                "command": " ".join(cmd),
                "samples": ct.samples,
                **{f"p{q:g}_us": ct.percentile_us(q) for q in PERCENTILES},
                "min_us": ct.min_us,
                "avg_us": ct.avg_us,
                "max_us": ct.max_us,
                "overflows_over_10ms": ct.overflows,
                "late_over_1ms": int(ct.histogram[1000:].sum() + ct.overflows),
            }
            results["cyclictest"][label] = res
            note(f"{label}: {res['command']}  ({how})")
            rows.append(
                [label, ct.samples, res["p50_us"], res["p99_us"], res["p99.9_us"], res["max_us"], res["late_over_1ms"]]
            )
    emit("")
    emit(table(["", "samples", "p50 µs", "p99 µs", "p99.9 µs", "max µs", "> 1 period"], rows, [0, 0, 1, 1, 1, 0, 0]))
    emit(
        f"  sepa cycle compute at the same time: p50 {sepa['compute_p50_us']:.1f} µs, p99 {sepa['compute_p99_us']:.1f} µs; "
        f"recorder dropped {sepa['dropped']} records. cyclictest percentiles are whole µs (histogram bins)."
    )
    return results
