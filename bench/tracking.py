"""Section `tracking`: tracking error per control law on the simulated rig, 100 Hz and 1 kHz.

Lockstep (simulated time, seeded noise: deterministic), each law from its own rig configuration
in config/ (the steps configurations are switched to the sine with ``trajectory.kind=sine``), the
sine θd = (π/2, π) − π/4·cos ωt with ω = π/8 (slow), π/4 (medium), π/2 (fast) rad/s, started on
the reference. Error = reference minus measured potentiometer angle over the tracking phase
(the `sepa run` summary's joints: RMS and max |e| per joint, rad).

At 100 Hz a tachometer cut-off at or above Nyquist (the robust law's 50 Hz) is lowered to 40 Hz,
as config/rig-robust-100hz.toml does. A law whose sampled error dynamics are unstable at the
rate (or a reference the planner refuses) is reported as "refused: reason", not as a failure.

Beside the robust law: what the source reports for the real rig at 100 Hz (docs/domain/experiments.md#robust-computed-torque-on-the-rig):
about 0.05 rad on the slow and medium sines and 0.2 rad on the fast one — with no friction
model, so the robust law also runs with ``controller.model.friction=false`` ("no F̂").
"""

from __future__ import annotations

import math

from bench.common import CONFIG_DIR, BenchContext, emit, heading, note, run_loop, table
from sepa.config import load_config
from sepa.errors import SepaError

NAME = "tracking"
TITLE = "6. tracking: error per law on the simulated rig, lockstep, 100 Hz and 1 kHz"

SINES = {"slow": math.pi / 8, "medium": math.pi / 4, "fast": math.pi / 2}
#: the source's real-rig figures for the robust law at 100 Hz, rad (docs/domain/experiments.md#robust-computed-torque-on-the-rig)
REAL_RIG_100HZ_RAD = {"slow": 0.05, "medium": 0.05, "fast": 0.2}
#: each law's own rig configuration
LAW_CONFIGS = {
    "pid": "rig-pid.toml",
    "feedforward": "rig-feedforward.toml",
    "computed-torque": "rig-computed-torque.toml",
    "sliding-mode": "rig-sliding-mode.toml",
    "robust-computed-torque": "rig-robust.toml",
    "nonlinear-pid": "rig-steps-nonlinear-pid.toml",
    "modulated-pd": "rig-steps-modulated-pd.toml",
    "phase-plane-pd": "rig-steps-phase-plane-pd.toml",
}
LOW_RATE_CUTOFF_HZ = 40.0


def cases() -> list[tuple[str, str, str, list[str]]]:
    """(row label, law, sine, extra overrides): the robust law on every sine (with and without F̂),
    every law on the medium sine."""
    out = []
    for sine in SINES:
        out.append(("robust-computed-torque", "robust-computed-torque", sine, []))
        out.append(
            ("robust-computed-torque, no F̂", "robust-computed-torque", sine, ["controller.model.friction=false"])
        )
    for law in LAW_CONFIGS:
        if law != "robust-computed-torque":
            out.append((law, law, "medium", []))
    return out


def overrides_for(config, sine: str, rate: float, extra: list[str]) -> list[str]:
    """The --set list of one run: lockstep, rate, sine, and a cut-off below Nyquist if needed."""
    base = load_config(config).config
    ov = ["sim.time_base=lockstep", f"loop.rate_hz={rate:g}"]
    if base.trajectory.kind != "sine":
        ov.append("trajectory.kind=sine")
    ov.append(f"trajectory.omega_rad_s={SINES[sine]!r}")
    if base.signals.tach_cutoff_hz >= rate / 2.0:
        ov.append(f"signals.tach_cutoff_hz={LOW_RATE_CUTOFF_HZ:g}")
    return ov + list(extra)


def run(ctx: BenchContext) -> dict:
    heading(TITLE)
    seconds = 4.0 if ctx.quick else 16.0
    note(
        f"lockstep, {seconds:g} s per run (one slow-sine period = 16 s); command per row:\n"
        "sepa run --config config/<law's rig config> --lockstep --set loop.rate_hz=R "
        "--set trajectory.omega_rad_s=ω [--set trajectory.kind=sine] [--set signals.tach_cutoff_hz=40] "
        f"--duration {seconds:g}\nthe exact command of every row is in the --json output"
    )
    rows, results = [], []
    for rate in (100.0, 1000.0):
        for label, law, sine, extra in cases():
            config = CONFIG_DIR / LAW_CONFIGS[law]
            ov = overrides_for(config, sine, rate, extra)
            ref = REAL_RIG_100HZ_RAD[sine] if law == "robust-computed-torque" else None
            entry = {
                "label": label,
                "law": law,
                "sine": sine,
                "omega_rad_s": SINES[sine],
                "rate_hz": rate,
                "config": f"config/{LAW_CONFIGS[law]}",
                "overrides": ov,
                "real_rig_100hz_rad": ref,
            }
            try:
                out = run_loop(ctx, config, ov, seconds, f"track-{law}-{sine}-{rate:g}")
            except SepaError as exc:
                reason = str(exc).strip().splitlines()[0]
                entry["refused"] = reason
                results.append(entry)
                rows.append([label, sine, f"{rate:g}", None, None, None, None, ref, f"refused: {reason}"])
                continue
            j = out.summary["joints"]
            entry.update(
                {"joints": j, "state": out.summary["state"], "trips": out.summary["trips"], "command": out.command}
            )
            results.append(entry)
            state = out.summary["state"]
            if out.summary["trips"]:
                t = out.summary["trips"][0]
                state += f" ({t['guard']} at {t['t_s']:.2f} s: {t['reason']})"
            rows.append(
                [
                    label,
                    sine,
                    f"{rate:g}",
                    j[0]["rms_error_rad"],
                    j[0]["max_error_rad"],
                    j[1]["rms_error_rad"],
                    j[1]["max_error_rad"],
                    ref,
                    state,
                ]
            )
        if rate == 100.0:
            rows.append(["", "", "", "", "", "", "", "", ""])
    emit("")
    emit(
        table(
            [
                "law",
                "sine",
                "rate Hz",
                "j1 RMS rad",
                "j1 max rad",
                "j2 RMS rad",
                "j2 max rad",
                "real rig @100 Hz rad (source)",
                "end state",
            ],
            rows,
            [0, 0, 0, 4, 4, 4, 4, 2, 0],
        )
    )
    emit(
        "  real rig column: the source's approximate error for the robust law at 100 Hz "
        "(docs/domain/experiments.md#robust-computed-torque-on-the-rig), no "
        "friction model; '—' where the source gives no figure."
    )
    return {"seconds": seconds, "runs": results}
