"""Section `recorder`: recorder drops in real time at 1 kHz and 5 kHz, and the cost of put_cycle.

Drops: the default configuration run in real time (SCHED_FIFO 80, recorder on) at 1 kHz and at
5 kHz; the `sepa run` summary's ``recorder.records`` (records in the log) and
``recorder.dropped`` (records given to put_cycle and not written), plus the ring-full part of
the drops, the events the recorder itself dropped and the log size.

put_cycle: ``sepa.recorder.benchmark.put_cost`` — bursts of records that fit the ring, each
put timed with ``time.perf_counter_ns`` (the timer pair's own cost is reported beside it).
"""

from __future__ import annotations

import tempfile
from pathlib import Path

from bench.common import DEFAULT_CONFIG, BenchContext, config_arg, emit, heading, note, run_loop, table
from sepa.recorder.benchmark import put_cost

NAME = "recorder"
TITLE = "5. recorder: drops in real time, put_cycle cost"


def run(ctx: BenchContext) -> dict:
    heading(TITLE)
    seconds = 1.0 if ctx.quick else 10.0
    note(
        f"config: {config_arg(DEFAULT_CONFIG)}, real time; command: sepa run --config {config_arg(DEFAULT_CONFIG)} "
        f"[--set loop.rate_hz=5000] --duration {seconds:g}"
    )
    rows, res = [], {}
    for rate in (1000.0, 5000.0):
        overrides = [] if rate == 1000.0 else [f"loop.rate_hz={rate:g}"]
        out = run_loop(ctx, DEFAULT_CONFIG, overrides, seconds, f"recorder-{rate:g}")
        rec = out.recorder
        summ = out.summary["recorder"]
        r = {
            "cycles_run": int(out.cycles["cycle"][-1]) + 1 if len(out.cycles) else 0,
            "records": summ["records"],
            "dropped": summ["dropped"],
            "ring_full_drops": rec.ring_full_drops,
            "events_dropped": rec.events_dropped,
            "log_bytes": rec.bytes,
            "errors": rec.errors,
            "state": out.summary["state"],
            "command": out.command,
        }
        res[f"{rate:g}"] = r
        rows.append(
            [
                f"{rate:g}",
                r["records"],
                r["dropped"],
                r["ring_full_drops"],
                r["events_dropped"],
                r["log_bytes"] / 1e6,
                r["log_bytes"] / max(1, r["records"]),
                "; ".join(rec.errors) or "—",
            ]
        )
    emit("")
    emit(
        table(
            ["rate Hz", "records", "dropped", "ring-full drops", "events dropped", "log MB", "bytes/record", "errors"],
            rows,
            [0, 0, 0, 0, 0, 2, 1, 0],
        )
    )

    bursts, burst = (2, 5000) if ctx.quick else (10, 20000)
    with tempfile.TemporaryDirectory(prefix="putcost-", dir=ctx.workdir) as tmp:
        cost = put_cost(Path(tmp), bursts=bursts, burst=burst)
    put = {**cost, "bursts": bursts, "burst": burst}
    emit(
        f"\n  put_cycle ({bursts} bursts of {burst} records, real-time mode, writer draining between bursts; "
        "sepa.recorder.benchmark.put_cost):"
    )
    emit(
        table(
            ["", "p50 µs", "p99 µs", "max µs", "timer pair µs", "samples", "dropped"],
            [
                [
                    "put_cycle",
                    cost["put_cycle_us_p50"],
                    cost["put_cycle_us_p99"],
                    cost["put_cycle_us_max"],
                    cost["timer_overhead_us_p50"],
                    cost["samples"],
                    cost["dropped"],
                ]
            ],
            [0, 2, 2, 1, 2, 0, 0],
        )
    )
    return {"seconds": seconds, "rates": res, "put_cycle": put}
