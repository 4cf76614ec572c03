"""Section `lockstep`: the lean cycle's figures (issue 13 point 3) and lockstep speed.

(a) whole cycle, default configuration, lockstep, 1 kHz: every ``ControlLoop.cycle()`` call timed
with ``time.perf_counter_ns`` from its start to its return — driver read (the simulated card's
sampling), signals, reference, guards, controller, output stage, driver write (which integrates the
simulated plant over the period), record packing and ``Recorder.put_cycle`` — with the garbage
collector frozen as the loop has it. The log's own ``compute_s`` (cycle start to the end of the
write; record packing excluded) is reported beside it. Goals: whole cycle p50 ≤ 25 µs, p99 ≤ 40 µs.

(b) the 60 s default run as a whole process: ``sepa run --config config/default.toml --lockstep
--duration 60`` in a child process, wall time from spawn to exit (interpreter start, building,
approach, 60 000 cycles, the recorder's close, the summary); × real time = 60 s / that wall time.
Goal ≥ 30×.

(c) lockstep speed at 1 kHz and 5 kHz: simulated s per wall s of ``loop.run()`` alone (building,
the recorder's start and close excluded); simulated time is cycles / rate. In lockstep the recorder
applies back-pressure, so every record is written.

(d) where a lockstep cycle's time goes: :func:`tests.reference_cycle.stages.profile_stages` on
the default configuration (each stage timed by a wrapper whose own cost is taken off; nested rows
inside the row above), for docs/PERFORMANCE.md's stage table.

Figures in the section's JSON (names kept stable for docs/PERFORMANCE.md):
``whole_cycle`` {``cycles``, ``p50_us``, ``p99_us``, ``p10_us``, ``max_us``, ``mean_us``,
``cpu_us_per_cycle`` (the control thread's CPU time in loop.run per cycle: what a loaded machine
inflates least), ``compute_p50_us``,
``compute_p99_us``, ``driver_p50_us``, ``driver_p99_us``, ``command``}; ``process_60s``
{``duration_s``, ``wall_s``, ``speed_x_real_time``, ``exit_code``, ``command``}; ``rates`` {rate:
{``cycles``, ``simulated_s``, ``wall_s``, ``speed_x_real_time``, ``cycles_per_wall_s``,
``wall_us_per_cycle``, ``records``, ``dropped``, ``state``, ``command``}}; ``stages`` {``rows``
[[stage, µs per cycle]], ``seconds``, ``command``}; ``goals`` {figure:
[goal, met]}. Times in µs unless named _s.
"""

from __future__ import annotations

import subprocess
import sys
import time
from pathlib import Path

import numpy as np

from bench.common import (
    DEFAULT_CONFIG,
    REPO,
    BenchContext,
    config_arg,
    emit,
    heading,
    note,
    pct,
    run_loop,
    table,
)
from sepa.config import load_config
from sepa.realtime import GcGuard
from sepa.recorder import read_log
from sepa.run import Runtime

NAME = "lockstep"
TITLE = "4. lockstep: the whole cycle, the 60 s run as a process, simulated seconds per wall second"

#: the issue's goals: figure -> (limit, "le" | "ge")
GOALS = {"whole_cycle_p50_us": (25.0, "le"), "whole_cycle_p99_us": (40.0, "le"), "process_60s_x": (30.0, "ge")}


def timed_run(ctx: BenchContext, overrides: list[str], seconds: float, stem: str):
    """A lockstep run of the default config + ``overrides`` with every ``ControlLoop.cycle`` call
    timed (µs, gc frozen as the loop has it). Returns (figures, the log's cycles, the end state)."""
    loaded = load_config(DEFAULT_CONFIG, ["sim.time_base=lockstep", *overrides])
    rt = Runtime(loaded, ctx.log_path(stem), seconds)
    rt.start()
    loop = rt.loop
    inner = loop.cycle
    clock = time.perf_counter_ns
    per_call: list[int] = []
    append = per_call.append

    def timed_cycle(t_s, period_s, latency_s, missed):
        a = clock()
        inner(t_s, period_s, latency_s, missed)
        append(clock() - a)

    loop.cycle = timed_cycle  # type: ignore[method-assign]
    cpu0 = time.thread_time()
    try:
        with GcGuard():
            loop.run(rt.task())
        cpu_s = time.thread_time() - cpu0
    finally:
        loop.cycle = inner  # type: ignore[method-assign]
        result = rt.finish()
    state = str(loop.state)
    log = read_log(result.parts)
    for part in result.parts:
        part.unlink(missing_ok=True)
    us = np.array(per_call, dtype=float) / 1e3
    comp, drv = log.cycles["compute_s"] * 1e6, log.cycles["driver_s"] * 1e6
    sets = "".join(f" --set {o}" for o in overrides)
    figures = {
        "cycles": len(us),
        "p50_us": pct(us, 50),
        "p99_us": pct(us, 99),
        "p10_us": pct(us, 10),
        # the control thread's CPU time in loop.run per cycle (time it was descheduled not counted)
        "cpu_us_per_cycle": cpu_s / max(len(us), 1) * 1e6,
        "max_us": float(us.max()),
        "mean_us": float(us.mean()),
        "compute_p50_us": pct(comp, 50),
        "compute_p99_us": pct(comp, 99),
        "driver_p50_us": pct(drv, 50),
        "driver_p99_us": pct(drv, 99),
        "command": f"sepa run --config {config_arg(DEFAULT_CONFIG)} --lockstep{sets} --duration {seconds:g}",
    }
    return figures, log.cycles, state


def whole_cycle(ctx: BenchContext, seconds: float) -> dict:
    """Per-call wall time of ``ControlLoop.cycle`` over a lockstep run of the default config, µs."""
    return timed_run(ctx, [], seconds, "whole-cycle")[0]


def process_run(ctx: BenchContext, duration_s: float) -> dict:
    """``sepa run --lockstep`` of the default config as a child process: wall time spawn to exit."""
    log = ctx.log_path("process-60s")
    args = ["--config", str(DEFAULT_CONFIG), "--lockstep", "--duration", f"{duration_s:g}", "--log", str(log)]
    exe = Path(sys.executable).parent / "sepa"  # the console script, as a user runs it
    cmd = (
        [str(exe)]
        if exe.exists()
        else [sys.executable, "-c", "import sys; from sepa.cli import main; sys.exit(main())"]
    )
    t0 = time.perf_counter()
    proc = subprocess.run(
        [*cmd, "run", *args],
        cwd=REPO,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
        text=True,
    )
    wall = time.perf_counter() - t0
    for part in log.parent.glob(log.stem + "*"):
        part.unlink(missing_ok=True)
    return {
        "duration_s": duration_s,
        "wall_s": wall,
        "speed_x_real_time": duration_s / wall,
        "exit_code": proc.returncode,
        "stderr_tail": proc.stderr[-400:] if proc.returncode else "",
        "command": f"sepa run --config {config_arg(DEFAULT_CONFIG)} --lockstep --duration {duration_s:g}",
    }


def stage_profile(seconds: float) -> dict:
    """Part (d): the default configuration's lockstep cycle, stage by stage (tests/reference_cycle/stages.py)."""
    from tests.reference_cycle.stages import profile_stages

    rows = profile_stages(DEFAULT_CONFIG, seconds)
    return {
        "rows": [[label, us] for label, us in rows],
        "seconds": seconds,
        "command": f"python -m tests.reference_cycle.stages --seconds {seconds:g}",
    }


def _goal(value: float, goal: tuple[float, str]) -> list:
    limit, how = goal
    return [limit, bool(value <= limit if how == "le" else value >= limit)]


def run(ctx: BenchContext) -> dict:
    heading(TITLE)
    seconds = 2.0 if ctx.quick else 10.0
    process_s = 10.0 if ctx.quick else 60.0

    wc = whole_cycle(ctx, seconds)
    note(f"(a) whole cycle: {wc['command']} (ControlLoop.cycle timed per call, gc frozen)")
    emit(
        table(
            ["cycles", "cycle p50 µs", "cycle p99 µs", "cycle max µs", "compute_s p50", "compute_s p99", "driver p50"],
            [
                [
                    wc["cycles"],
                    wc["p50_us"],
                    wc["p99_us"],
                    wc["max_us"],
                    wc["compute_p50_us"],
                    wc["compute_p99_us"],
                    wc["driver_p50_us"],
                ]
            ],
            [0, 1, 1, 1, 1, 1, 1],
        )
    )

    proc = process_run(ctx, process_s)
    note(f"\n(b) the whole process: {proc['command']} (spawn to exit)")
    emit(
        table(
            ["simulated s", "wall s", "× real time", "exit"],
            [[proc["duration_s"], proc["wall_s"], proc["speed_x_real_time"], proc["exit_code"]]],
            [0, 2, 1, 0],
        )
    )
    if proc["exit_code"]:
        emit(f"  sepa run failed: {proc['stderr_tail']}")

    note(
        f"\n(c) config: {config_arg(DEFAULT_CONFIG)}; command: sepa run --config {config_arg(DEFAULT_CONFIG)} "
        f"--lockstep [--set loop.rate_hz=5000] --duration {seconds:g}"
    )
    rows, res = [], {}
    for rate in (1000.0, 5000.0):
        overrides = ["sim.time_base=lockstep"] + ([] if rate == 1000.0 else [f"loop.rate_hz={rate:g}"])
        out = run_loop(ctx, DEFAULT_CONFIG, overrides, seconds, f"lockstep-{rate:g}")
        n = len(out.cycles)
        sim_s = n / rate
        speed = sim_s / out.loop_wall_s
        r = {
            "cycles": n,
            "simulated_s": sim_s,
            "wall_s": out.loop_wall_s,
            "speed_x_real_time": speed,
            "cycles_per_wall_s": n / out.loop_wall_s,
            "wall_us_per_cycle": out.loop_wall_s / n * 1e6,
            "records": out.summary["recorder"]["records"],
            "dropped": out.summary["recorder"]["dropped"],
            "state": out.summary["state"],
            "command": out.command,
        }
        res[f"{rate:g}"] = r
        rows.append(
            [
                f"{rate:g}",
                n,
                sim_s,
                out.loop_wall_s,
                speed,
                r["cycles_per_wall_s"],
                r["wall_us_per_cycle"],
                r["dropped"],
            ]
        )
    emit(
        table(
            ["rate Hz", "cycles", "simulated s", "wall s", "× real time", "cycles/s", "wall µs/cycle", "rec dropped"],
            rows,
            [0, 0, 2, 2, 2, 0, 1, 0],
        )
    )
    stages = stage_profile(seconds)
    note(
        f"\n(d) where the cycle's time goes: {stages['command']} (µs per cycle; indented rows are inside the row above)"
    )
    emit(table(["stage", "µs per cycle"], [list(r) for r in stages["rows"]], [0, 2]))
    goals = {
        "whole_cycle_p50_us": [wc["p50_us"], *_goal(wc["p50_us"], GOALS["whole_cycle_p50_us"])],
        "whole_cycle_p99_us": [wc["p99_us"], *_goal(wc["p99_us"], GOALS["whole_cycle_p99_us"])],
        "process_60s_x": [proc["speed_x_real_time"], *_goal(proc["speed_x_real_time"], GOALS["process_60s_x"])],
    }
    emit(
        "\nissue 13 goals (figure, measured, goal, met): "
        + "; ".join(f"{k} {v[0]:.1f} (goal {v[1]:g}: {'met' if v[2] else 'not met'})" for k, v in goals.items())
    )
    return {
        "seconds": seconds,
        "whole_cycle": wc,
        "process_60s": proc,
        "rates": res,
        "stages": stages,
        "goals": goals,
    }
