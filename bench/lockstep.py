"""Section `lockstep`: lockstep speed as a multiple of real time (simulated s per wall s).

The default configuration (simulated rig, computed torque, medium sine, recorder on: in lockstep
the recorder applies back-pressure, so every record is written) run with ``sim.time_base =
lockstep`` at 1 kHz and at 5 kHz. Wall time is that of ``loop.run()`` alone (building, the
recorder's start and close excluded); simulated time is cycles / rate.
"""

from __future__ import annotations

from bench.common import DEFAULT_CONFIG, BenchContext, config_arg, emit, heading, note, run_loop, table

NAME = "lockstep"
TITLE = "4. lockstep: simulated seconds per wall second (default config)"


def run(ctx: BenchContext) -> dict:
    heading(TITLE)
    seconds = 2.0 if ctx.quick else 10.0
    note(
        f"config: {config_arg(DEFAULT_CONFIG)}; command: sepa run --config {config_arg(DEFAULT_CONFIG)} --lockstep "
        f"[--set loop.rate_hz=5000] --duration {seconds:g}"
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
    emit("")
    emit(
        table(
            ["rate Hz", "cycles", "simulated s", "wall s", "× real time", "cycles/s", "wall µs/cycle", "rec dropped"],
            rows,
            [0, 0, 2, 2, 2, 0, 1, 0],
        )
    )
    return {"seconds": seconds, "rates": res}
