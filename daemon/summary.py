"""The run summary, computed from a recorded log (never from the loop's memory).

Keys (``sepa run --json``)::

    {"log", "log_parts", "state", "cycles", "rate_hz", "trips": [{"t_s", "guard", "reason"}],
     "joints": [{"rms_error_rad", "max_error_rad"}] * 2,
     "approach": null | {"duration_s", "start_error_rad": [,], "max_error_rad": [,], "cycles"},
     "steps": [{"t_s", "size_rad": [,], "overshoot_pct": [,], "settling_time_s": [,]}],
     "loop": {"period_p50_us", "period_p99_us", "latency_p50_us", "latency_p99_us",
              "latency_max_us", "compute_p50_us", "compute_p99_us", "late_cycles"},
     "recorder": {"records", "dropped"}}

Errors are reference minus measured potentiometer angle over the tracking phase; an approach
move that brought the arm to the reference's start first is left out of them and reported beside. Steps: the
overshoot is the excursion past the target as a percentage of that joint's step (0 when there is
none, null for a joint whose step is zero); the settling time runs from the step to the last
entry into ±2 % of the step around the target (null if it never settles before the next step).
"""

from __future__ import annotations

import math
from typing import Sequence

import numpy as np

from sepa.states import STATE_CODES, STATE_NAMES

SETTLING_BAND = 0.02


def _pct(x: np.ndarray, q: float) -> float:
    return float(np.percentile(x, q)) if len(x) else 0.0


def loop_timing(cycles: np.ndarray) -> dict:
    """Period, latency and compute percentiles (µs) and the late-cycle count."""
    period = cycles["period_s"][1:] * 1e6 if len(cycles) > 1 else np.zeros(0)
    lat = cycles["latency_s"] * 1e6
    comp = cycles["compute_s"] * 1e6
    return {
        "period_p50_us": _pct(period, 50),
        "period_p99_us": _pct(period, 99),
        "latency_p50_us": _pct(lat, 50),
        "latency_p99_us": _pct(lat, 99),
        "latency_max_us": float(lat.max()) if len(lat) else 0.0,
        "compute_p50_us": _pct(comp, 50),
        "compute_p99_us": _pct(comp, 99),
        "late_cycles": int(np.count_nonzero(cycles["missed_deadlines"])),
    }


def approach_windows(events: list[dict]) -> list[tuple[float, float]]:
    """Loop-time windows [start, end) of the approach moves, s: from each ``motion`` event of phase
    ``approach`` to the next ``motion`` event (or the end of the log)."""
    motions = [e for e in events if e.get("kind") == "motion" and "t0_s" in e]
    out = []
    for k, e in enumerate(motions):
        if e.get("phase") == "approach":
            end = float(motions[k + 1]["t0_s"]) if k + 1 < len(motions) else math.inf
            out.append((float(e["t0_s"]), end))
    return out


def in_windows(t: np.ndarray, windows: list[tuple[float, float]]) -> np.ndarray:
    mask = np.zeros(len(t), dtype=bool)
    for a, b in windows:
        mask |= (t >= a - 1e-9) & (t < b - 1e-9)
    return mask


def approach_report(cycles: np.ndarray, events: list[dict]) -> dict | None:
    """The approach that preceded the trajectory (None when there was none): its duration, the
    error it started from and the largest error while it ran, rad per joint."""
    windows = approach_windows(events)
    if not windows:
        return None
    start = next((e for e in events if e.get("kind") == "start_check"), None)
    sel = cycles[in_windows(cycles["t_s"], windows) & (cycles["state"] == STATE_CODES["tracking"])]
    e = np.abs(sel["error_rad"]) if len(sel) else np.zeros((0, 2))
    first = next(ev for ev in events if ev.get("kind") == "motion" and ev.get("phase") == "approach")
    return {
        "duration_s": float(first.get("duration_s", 0.0)),
        "start_error_rad": [float(x) for x in start["error_rad"]] if start else None,
        "max_error_rad": [float(e[:, 0].max()), float(e[:, 1].max())] if len(e) else [0.0, 0.0],
        "cycles": int(len(sel)),
    }


def tracked_mask(cycles: np.ndarray, events: list[dict] | None = None) -> np.ndarray:
    """The cycles the tracking figures cover: in the tracking state, the approach moves (``events``'
    motion segments) left out — they are reported beside (approach_report)."""
    mask = cycles["state"] == STATE_CODES["tracking"]
    if events:
        mask &= ~in_windows(cycles["t_s"], approach_windows(events))
    return mask


def error_figures(error_rad: np.ndarray) -> list[dict]:
    """RMS and maximum |error| per joint of an (N, 2) array of errors, rad (0 for none)."""
    out = []
    for j in range(2):
        e = error_rad[:, j] if len(error_rad) else np.zeros(0)
        out.append(
            {
                "rms_error_rad": float(np.sqrt(np.mean(e * e))) if len(e) else 0.0,
                "max_error_rad": float(np.max(np.abs(e))) if len(e) else 0.0,
            }
        )
    return out


def joint_errors(cycles: np.ndarray, events: list[dict] | None = None) -> list[dict]:
    """RMS and maximum |error| per joint over the tracked cycles (:func:`tracked_mask`)."""
    return error_figures(cycles["error_rad"][tracked_mask(cycles, events)])


def step_metrics(
    cycles: np.ndarray, steps: Sequence[tuple[float, Sequence[float]]], q_start: Sequence[float]
) -> list[dict]:
    """Overshoot and 2 % settling time per step, from the measured potentiometer angles.

    steps: (time along the reference s, target rad) per step; q_start: the set point before the
    first step (rad). Each step's window ends at the next step or the end of the tracking phase.
    """
    track = cycles[cycles["state"] == STATE_CODES["tracking"]]
    t = track["ref_t_s"]
    q = track["q_raw_rad"]
    out = []
    prev = np.asarray(q_start, float)
    for k, (t_step, target) in enumerate(steps):
        target = np.asarray(target, float)
        t_end = steps[k + 1][0] if k + 1 < len(steps) else math.inf
        win = (t >= t_step) & (t < t_end)
        size = target - prev
        overshoot: list[float | None] = []
        settling: list[float | None] = []
        for j in range(2):
            if size[j] == 0.0:
                overshoot.append(None)
                settling.append(None)
                continue
            qj, tj = q[win, j], t[win]
            if len(qj) == 0:
                overshoot.append(None)
                settling.append(None)
                continue
            direction = math.copysign(1.0, size[j])
            excursion = float(np.max((qj - target[j]) * direction))
            overshoot.append(max(0.0, 100.0 * excursion / abs(size[j])))
            outside = np.abs(qj - target[j]) > SETTLING_BAND * abs(size[j])
            if outside[-1]:
                settling.append(None)
            else:
                idx = np.nonzero(outside)[0]
                settling.append(float(tj[idx[-1] + 1] - t_step) if len(idx) else float(tj[0] - t_step))
        out.append(
            {
                "t_s": float(t_step),
                "size_rad": [float(size[0]), float(size[1])],
                "overshoot_pct": overshoot,
                "settling_time_s": settling,
            }
        )
        prev = target
    return out


END_STATES = ("completed", "faulted", "stopped")


def final_state(cycles: np.ndarray, events: list[dict], truncated: bool = False) -> str:
    """How the log ends: completed | faulted | stopped (its last end-state event, else the last
    cycle's state when it is one of those), or, for a log without either, the state it was in
    when it ended: "truncated while tracking" for a cut log, "ended while tracking" for a log
    closed without an end state (the loop was killed), "stopped" for a log with no cycles."""
    for ev in reversed(events):
        if ev.get("kind") == "state" and ev.get("to") in END_STATES:
            return ev["to"]
    last = STATE_NAMES.get(int(cycles["state"][-1]), f"state {int(cycles['state'][-1])}") if len(cycles) else None
    if last == "faulted" or (last in END_STATES and not truncated):
        return last
    if truncated:
        return f"truncated while {last}" if last else "truncated before its first cycle"
    return f"ended while {last}" if last else "stopped"


def trips(events: list[dict]) -> list[dict]:
    return [
        {"t_s": float(e["t_s"]), "guard": e["guard"], "reason": e["reason"]} for e in events if e.get("kind") == "trip"
    ]


def summarize(log, parts: list[str], rate_hz: float, steps, q_start, dropped: int) -> dict:
    """The run summary dict from a read log (sepa.recorder.reader.Log)."""
    cycles = log.cycles
    return {
        "log": parts[0] if parts else None,
        "log_parts": parts,
        "state": final_state(cycles, log.events, truncated=bool(getattr(log, "truncated", False))),
        "cycles": int(len(cycles)),
        "rate_hz": float(rate_hz),
        "trips": trips(log.events),
        "joints": joint_errors(cycles, log.events),
        "approach": approach_report(cycles, log.events),
        "steps": step_metrics(cycles, steps, q_start) if steps else [],
        "loop": loop_timing(cycles),
        "recorder": {"records": int(len(cycles)), "dropped": int(dropped)},
    }


def format_text(summary: dict) -> str:
    """A short human-readable rendering of the summary."""
    lo = summary["loop"]
    lines = [
        f"log:      {summary['log']}"
        + (f"  (+{len(summary['log_parts']) - 1} parts)" if len(summary["log_parts"]) > 1 else ""),
        f"state:    {summary['state']}   cycles: {summary['cycles']} at {summary['rate_hz']:g} Hz",
    ]
    ap = summary.get("approach")
    if ap:
        se = ap["start_error_rad"] or [math.nan, math.nan]
        lines.append(
            f"approach: {ap['duration_s']:.3g} s from an error of ({se[0]:+.4f}, {se[1]:+.4f}) rad; "
            f"max error on the way ({ap['max_error_rad'][0]:.5f}, {ap['max_error_rad'][1]:.5f}) rad "
            "(not in the tracking figures below)"
        )
    if not summary["cycles"]:  # zeros would read like perfect tracking
        lines.append("joints:   no cycles recorded")
    for i, j in enumerate(summary["joints"] if summary["cycles"] else (), 1):
        lines.append(f"joint {i}:  rms error {j['rms_error_rad']:.5f} rad   max error {j['max_error_rad']:.5f} rad")
    for s in summary["steps"]:

        def fmt(x, unit):
            return "  —  " if x is None else f"{x:.3g}{unit}"

        lines.append(
            f"step at {s['t_s']:.3f} s: overshoot {fmt(s['overshoot_pct'][0], '%')} / {fmt(s['overshoot_pct'][1], '%')}, "
            f"settling {fmt(s['settling_time_s'][0], ' s')} / {fmt(s['settling_time_s'][1], ' s')}"
        )
    lines.append(
        f"loop:     period p50 {lo['period_p50_us']:.0f} µs p99 {lo['period_p99_us']:.0f} µs; latency p50 "
        f"{lo['latency_p50_us']:.0f} µs p99 {lo['latency_p99_us']:.0f} µs max {lo['latency_max_us']:.0f} µs; "
        f"compute p50 {lo['compute_p50_us']:.0f} µs p99 {lo['compute_p99_us']:.0f} µs; late cycles {lo['late_cycles']}"
    )
    rec = summary["recorder"]
    lines.append(f"recorder: {rec['records']} records, {rec['dropped']} dropped")
    for t in summary["trips"]:
        lines.append(f"TRIP at {t['t_s']:.3f} s [{t['guard']}]: {t['reason']}")
    return "\n".join(lines)
