"""Section `rates`: the highest real-time loop rate whose late-cycle fraction stays under 1e-3.

Each rate runs the default configuration (simulated rig, SCHED_FIFO 80, recorder on) in real time
for a few seconds with ``loop.rate_hz`` overridden. A cycle is late when its ``missed_deadlines``
is > 0 (it started more than one period after its deadline; the deadlines it missed are skipped).
The timing guard (``guards.max_consecutive_missed``, 5 by default) is raised for these runs so a
burst of late cycles does not fault the arm and change the work per cycle; the table says whether
the default guard would have tripped (longest run of consecutive late cycles ≥ 5).

Runs are bounded: a rate the CPU cannot sustain keeps overrunning (no sleep, SCHED_FIFO) only
until the task's duration has passed on the loop's clock, then the Runtime releases SCHED_FIFO.
"""

from __future__ import annotations

import numpy as np

from bench.common import (
    DEFAULT_CONFIG,
    BenchContext,
    config_arg,
    emit,
    heading,
    longest_run,
    note,
    pct,
    run_loop,
    table,
)

NAME = "rates"
TITLE = "3. rates: highest real-time rate with late-cycle fraction < 1e-3 (sim backend, recorder on)"

LATE_FRACTION_LIMIT = 1e-3
DEFAULT_GUARD_BUDGET = 5


def run(ctx: BenchContext) -> dict:
    heading(TITLE)
    rates = [1000.0, 5000.0] if ctx.quick else [500.0, 1000.0, 2000.0, 5000.0, 10000.0]
    seconds = 1.0 if ctx.quick else 8.0
    note(
        f"config: {config_arg(DEFAULT_CONFIG)}, real time, {seconds:g} s per rate; command per rate:\n"
        f"sepa run --config {config_arg(DEFAULT_CONFIG)} --set loop.rate_hz=R "
        f"--set guards.max_consecutive_missed=1000 --duration {seconds:g}"
    )
    rows, per_rate = [], {}
    for rate in rates:
        overrides = [f"loop.rate_hz={rate:g}", "guards.max_consecutive_missed=1000"]
        out = run_loop(ctx, DEFAULT_CONFIG, overrides, seconds, f"rate-{rate:g}")
        c = out.cycles
        late = c["missed_deadlines"] > 0
        n = len(c)
        frac = float(np.count_nonzero(late)) / n if n else float("nan")
        run_len = longest_run(late)
        r = {
            "cycles": n,
            "late_cycles": int(np.count_nonzero(late)),
            "late_fraction": frac,
            "missed_deadlines": int(c["missed_deadlines"].sum()),
            "longest_late_run": run_len,
            "default_guard_would_trip": run_len >= DEFAULT_GUARD_BUDGET,
            "latency_p99_us": pct(c["latency_s"] * 1e6, 99),
            "compute_p50_us": pct(c["compute_s"] * 1e6, 50),
            "compute_p99_us": pct(c["compute_s"] * 1e6, 99),
            "period_us": 1e6 / rate,
            "dropped": out.summary["recorder"]["dropped"],
            "state": out.summary["state"],
            "late_per_s": int(np.count_nonzero(late)) / (n / rate) if n else float("nan"),
            "passed": frac < LATE_FRACTION_LIMIT,
            "warnings": out.warnings,
            "command": out.command,
        }
        per_rate[f"{rate:g}"] = r
        rows.append(
            [
                f"{rate:g}",
                r["period_us"],
                n,
                r["late_cycles"],
                r["late_per_s"],
                f"{frac:.2e}",
                r["missed_deadlines"],
                run_len,
                r["latency_p99_us"],
                r["compute_p50_us"],
                r["compute_p99_us"],
                r["dropped"],
                "pass" if r["passed"] else "FAIL",
            ]
        )
    emit("")
    emit(
        table(
            [
                "rate Hz",
                "period µs",
                "cycles",
                "late",
                "late/s",
                "late fraction",
                "missed",
                "longest late run",
                "latency p99 µs",
                "compute p50 µs",
                "compute p99 µs",
                "rec dropped",
                "< 1e-3",
            ],
            rows,
            [0, 0, 0, 0, 1, 0, 0, 0, 1, 1, 1, 0, 0],
        )
    )
    passing = [float(k) for k, v in per_rate.items() if v["passed"]]
    highest = max(passing) if passing else None
    contiguous = None
    for rate in rates:
        if per_rate[f"{rate:g}"]["passed"]:
            contiguous = rate
        else:
            break
    trips = [k for k, v in per_rate.items() if v["default_guard_would_trip"]]
    emit(
        f"  highest passing rate: {f'{highest:g} Hz' if highest else 'none of the rates tried'}"
        + (f" (every rate up to {contiguous:g} Hz passed)" if contiguous and contiguous != highest else "")
    )
    lower_failed = [f"{r:g}" for r in rates if highest and r < highest and not per_rate[f"{r:g}"]["passed"]]
    if lower_failed:
        emit(
            f"  lower rates that failed: {', '.join(lower_failed)} Hz — a stall of the machine (a multi-ms wake-up, "
            "see 'latency') makes about one late cycle at any rate, and a slower loop has fewer cycles to share "
            "them: compare late/s across rates"
        )
    if trips:
        emit(f"  the default timing guard (5 consecutive late cycles) would have tripped at: {', '.join(trips)} Hz")
    return {
        "seconds": seconds,
        "late_fraction_limit": LATE_FRACTION_LIMIT,
        "rates": per_rate,
        "highest_passing_hz": highest,
        "highest_contiguous_passing_hz": contiguous,
    }
