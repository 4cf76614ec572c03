"""The run summary, computed from a recorded log (never from the loop's memory).

Keys (``sepa run --json``)::

    {"log", "log_parts", "state", "cycles", "rate_hz", "trips": [{"t_s", "guard", "reason"}],
     "controllers": [{"controller", "from_s", "to_s", "switch_t_s"}],
     "untracked": [{"state", "from_s", "to_s", "cycles"}],
     "joints": [{"rms_error_rad", "max_error_rad"}] * 2,
     "approach": null | {"duration_s", "start_error_rad": [,], "max_error_rad": [,], "cycles"},
     "steps": [{"t_s", "size_rad": [,], "overshoot_pct": [,], "settling_time_s": [,]}],
     "loop": {"period_p50_us", "period_p99_us", "latency_p50_us", "latency_p99_us",
              "latency_max_us", "compute_p50_us", "compute_p99_us", "late_cycles", "missed_deadlines"},
     "recorder": {"records", "dropped"}}

Errors are reference minus measured potentiometer angle over the tracking phase; an approach
move that brought the arm to the reference's start first is left out of them and reported beside. Steps: the
overshoot is the excursion past the target as a percentage of that joint's step (0 when there is
none, null for a joint whose step is zero); the settling time runs from the step to the last
entry into ±2 % of the step around the target (null if it never settles before the next step).

Controllers: the law of each segment of the run, loop time s, from the controller the run started
with and each ``controller`` event (a switch, ``sepa send switch``); ``switch_t_s`` is null for the
first. Untracked: the spans of consecutive cycles the error figures leave out (not tracking, or an
approach move), each with its state name ("approach" for an approach move) and the loop times of
its first and last cycle, s.

Loop timing: a *late cycle* is a cycle that started after one or more deadlines had passed
(``missed_deadlines`` > 0 in its record); *deadlines missed* counts those deadlines, periods
skipped in all — one late cycle can skip several, so deadlines missed ≥ late cycles.
"""

from __future__ import annotations

import math
from typing import Sequence

import numpy as np

from sepa.states import STATE_CODES, STATE_NAMES

SETTLING_BAND = 0.02
#: the cycle fields the summary reads: ``read_log(..., columns=SUMMARY_FIELDS, records=False)``
#: is all :func:`summarize` needs (no 396-byte record array built)
SUMMARY_FIELDS = (
    "t_s",
    "ref_t_s",
    "state",
    "missed_deadlines",
    "period_s",
    "latency_s",
    "compute_s",
    "error_rad",
    "q_raw_rad",
)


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
        "missed_deadlines": int(np.sum(cycles["missed_deadlines"], dtype=np.uint64)),
    }


#: how the two timing counts are worded wherever they are printed (one definition, one word each)
LATE_CYCLES_TEXT = "late cycles {late} (started after a missed deadline); deadlines missed {missed} (periods skipped)"


def late_text(loop: dict) -> str:
    """The late-cycle and missed-deadline counts of a ``loop`` dict, in the one wording."""
    return LATE_CYCLES_TEXT.format(late=loop["late_cycles"], missed=loop.get("missed_deadlines", "?"))


def approach_windows(events: list[dict], period_s: float = 0.0) -> list[tuple[float, float]]:
    """Loop-time windows [start, end) of the approach moves, s: from each ``motion`` event of phase
    ``approach`` to the next ``motion`` event (or the end of the log). The service logs no
    approach event, only the ``motion`` event noted ``approach complete`` when the reference takes
    over: its approach ran from the last change to ``tracking`` before it to one period
    (``period_s``) after it (the reference's first cycle)."""
    motions = [e for e in events if e.get("kind") == "motion" and "t0_s" in e]
    out = []
    for k, e in enumerate(motions):
        if e.get("phase") == "approach":
            end = float(motions[k + 1]["t0_s"]) if k + 1 < len(motions) else math.inf
            out.append((float(e["t0_s"]), end))
    last_tracking = None
    for e in sorted(events, key=lambda e: float(e.get("t_s", 0.0))):
        if e.get("kind") == "state" and e.get("to") == "tracking":
            last_tracking = float(e["t_s"])
        elif (
            e.get("kind") == "motion"
            and "t0_s" not in e
            and e.get("note") == "approach complete"
            and last_tracking is not None
        ):
            out.append((last_tracking, float(e["t_s"]) + period_s))
            last_tracking = None
    return sorted(out)


def _period_of(cycles: np.ndarray) -> float:
    """The cycles' period, s (median of the first steps; 0 for fewer than two cycles)."""
    t = cycles["t_s"]
    return float(np.median(np.diff(t[:200]))) if len(t) > 1 else 0.0


def in_windows(t: np.ndarray, windows: list[tuple[float, float]]) -> np.ndarray:
    mask = np.zeros(len(t), dtype=bool)
    for a, b in windows:
        mask |= (t >= a - 1e-9) & (t < b - 1e-9)
    return mask


def approach_report(cycles: np.ndarray, events: list[dict]) -> dict | None:
    """The approach that preceded the trajectory (None when there was none in ``cycles``): its duration (the
    first move's), the error it started from (the run's start check; None for the service's moves)
    and the largest error while any approach ran, rad per joint."""
    windows = approach_windows(events, _period_of(cycles))
    if not windows:
        return None
    start = next((e for e in events if e.get("kind") == "start_check"), None)
    sel = cycles[in_windows(cycles["t_s"], windows) & (cycles["state"] == STATE_CODES["tracking"])]
    if not len(sel):  # none in these cycles (a window elsewhere): no figures that read like a perfect approach
        return None
    e = np.abs(sel["error_rad"])
    first = next((ev for ev in events if ev.get("kind") == "motion" and ev.get("phase") == "approach"), None)
    return {
        "duration_s": float(first.get("duration_s", 0.0)) if first else windows[0][1] - windows[0][0],
        # the start check measures the run's start, not a service move's (it has no approach event)
        "start_error_rad": [float(x) for x in start["error_rad"]] if start and first else None,
        "max_error_rad": [float(e[:, 0].max()), float(e[:, 1].max())],
        "cycles": int(len(sel)),
    }


def tracked_mask(cycles: np.ndarray, events: list[dict] | None = None) -> np.ndarray:
    """The cycles the tracking figures cover: in the tracking state, the approach moves (``events``'
    motion segments) left out — they are reported beside (approach_report)."""
    mask = cycles["state"] == STATE_CODES["tracking"]
    if events:
        mask &= ~in_windows(cycles["t_s"], approach_windows(events, _period_of(cycles)))
    return mask


#: label of the tracking cycles of an approach move in :func:`untracked_spans`
APPROACH = "approach"
_APPROACH_CODE = 1 << 16  # outside every state code


def untracked_spans(cycles: np.ndarray, events: list[dict] | None = None) -> list[dict]:
    """The runs of consecutive cycles :func:`tracked_mask` leaves out, one per state:
    [{"state", "from_s", "to_s", "cycles"}] — the state's name (``"approach"`` for an approach
    move's tracking cycles) and the loop times of the run's first and last cycle, s."""
    if not len(cycles):
        return []
    state = cycles["state"].astype(np.int64)
    tracked = tracked_mask(cycles, events)
    label = np.where(state == STATE_CODES["tracking"], _APPROACH_CODE, state)
    label = np.where(tracked, -1, label)
    change = np.nonzero(label[1:] != label[:-1])[0] + 1
    starts = np.r_[0, change]
    ends = np.r_[change, len(label)]
    t = cycles["t_s"]
    out = []
    for a, b in zip(starts.tolist(), ends.tolist()):
        code = int(label[a])
        if code == -1:
            continue
        name = APPROACH if code == _APPROACH_CODE else STATE_NAMES.get(code, f"state {code}")
        out.append({"state": name, "from_s": float(t[a]), "to_s": float(t[b - 1]), "cycles": int(b - a)})
    return out


def span_mask(t: np.ndarray, spans: Sequence[dict]) -> np.ndarray:
    """True for the times ``t`` (s) inside one of ``spans`` (:func:`untracked_spans`: first and
    last cycle both in). ``~span_mask(cycles["t_s"], untracked_spans(cycles, events))`` is
    :func:`tracked_mask`."""
    mask = np.zeros(len(t), dtype=bool)
    if not spans:
        return mask
    lo = np.array([s["from_s"] for s in spans]) - 1e-9
    hi = np.array([s["to_s"] for s in spans]) + 1e-9
    order = np.argsort(lo)
    lo, hi = lo[order], hi[order]
    k = np.searchsorted(lo, t, side="right") - 1  # the last span starting at or before each t
    ok = k >= 0
    mask[ok] = t[ok] <= hi[k[ok]]
    return mask


def spans_text(spans: Sequence[dict], limit: int = 8) -> str:
    """``faulted 12.40–24.40 s, approach 30.00–32.00 s`` (the first ``limit``; then how many more)."""
    parts = [f"{s['state']} {s['from_s']:.2f}–{s['to_s']:.2f} s" for s in spans[:limit]]
    if len(spans) > limit:
        parts.append(f"… {len(spans) - limit} more")
    return ", ".join(parts)


def first_controller(log) -> str | None:
    """The controller the run started with: the logged configuration's, else the ``sepa``
    metadata's, else the first switch's ``from`` (None when nothing says)."""
    meta = getattr(log, "metadata", {}) or {}
    name = (meta.get("sepa") or {}).get("controller")
    if not name:
        raw = (meta.get("sepa.config") or {}).get("json")
        if raw:
            try:
                import json

                name = (json.loads(raw).get("controller") or {}).get("name")
            except (ValueError, AttributeError):
                name = None
    return name or None


def controller_segments(
    cycles: np.ndarray,
    events: Sequence[dict],
    first: str | None,
    t_from: float | None = None,
    t_to: float | None = None,
) -> list[dict]:
    """The controller of each segment of the cycles' time span (or [t_from, t_to], s):
    [{"controller", "from_s", "to_s", "switch_t_s"}]. ``first`` is the controller the run
    started with; each ``controller`` event (kind "controller", keys from/to) starts a segment
    (``switch_t_s`` its time; None for the first segment). A switch before the window sets the
    window's first controller. [] for a window with no cycles."""
    t = cycles["t_s"]
    if not len(t):
        return []
    lo = float(t[0]) if t_from is None else max(float(t_from), float(t[0]))
    hi = float(t[-1]) if t_to is None else min(float(t_to), float(t[-1]))
    switches = sorted((float(e.get("t_s", 0.0)), e) for e in events if e.get("kind") == "controller" and e.get("to"))
    name = first or (str(switches[0][1].get("from")) if switches and switches[0][1].get("from") else "?")
    segs = [{"controller": name, "from_s": lo, "to_s": hi, "switch_t_s": None}]
    for ts, e in switches:
        if ts <= lo:
            segs[0]["controller"] = str(e["to"])
        elif ts <= hi:
            segs[-1]["to_s"] = ts
            segs.append({"controller": str(e["to"]), "from_s": ts, "to_s": hi, "switch_t_s": ts})
    return segs


def segments_text(segments: Sequence[dict]) -> str:
    """``0.00–12.40 s computed-torque, 12.40–30.00 s sliding-mode (switch at 12.40 s)``."""
    body = ", ".join(f"{s['from_s']:.2f}–{s['to_s']:.2f} s {s['controller']}" for s in segments)
    sw = [f"{s['switch_t_s']:.2f} s" for s in segments if s["switch_t_s"] is not None]
    if sw:
        body += f" ({'switch' if len(sw) == 1 else 'switches'} at {', '.join(sw)})"
    return body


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


#: event text at most this long, characters (the full event stays in the log)
EVENT_TEXT_MAX = 160


def _value_text(v) -> str:
    if isinstance(v, float):
        return f"{v:.4g}"
    if isinstance(v, (list, tuple)):
        return "(" + ", ".join(_value_text(x) for x in v[:6]) + (", …" if len(v) > 6 else "") + ")"
    if isinstance(v, dict):
        return (
            "{"
            + ", ".join(f"{k} {_value_text(x)}" for k, x in list(v.items())[:4])
            + (", …" if len(v) > 4 else "")
            + "}"
        )
    return str(v)


def event_text(e: dict) -> str:
    """One readable line for an event (plain text, never escaped JSON; at most EVENT_TEXT_MAX
    characters): the state change, the trip, the command and its answer, the switch, the motion,
    a message; other events as ``key value`` pairs."""
    kind = e.get("kind", "")
    if kind == "state":
        reason = e.get("reason")
        text = f"{e.get('from', '?')} → {e.get('to', '?')}" + (f" ({reason})" if reason else "")
    elif kind == "trip":
        text = f"{e.get('guard', '?')}: {e.get('reason', '')}"
    elif kind == "controller":
        text = f"controller {e.get('from', '?')} → {e.get('to', '?')}" + (f" by {e['by']}" if e.get("by") else "")
    elif kind == "command":
        who = e.get("user") or (f"uid {e['uid']}" if "uid" in e else "")
        args = e.get("args") or {}
        text = (
            f"{e.get('op', '?')}"
            + (f" {_value_text(args)}" if args else "")
            + (f" by {who}" if who else "")
            + (f": {e['result']}" if e.get("result") else "")
            + (f" — {e['message']}" if e.get("message") else "")
        )
    elif kind == "motion":
        text = f"{e.get('phase', '?')}: {e.get('name', '')}" + (f" ({e['note']})" if e.get("note") else "")
    elif "message" in e:
        text = str(e["message"])
    else:
        rest = {k: v for k, v in e.items() if k not in ("t_s", "kind")}
        text = ", ".join(f"{k} {_value_text(v)}" for k, v in rest.items())
    return text if len(text) <= EVENT_TEXT_MAX else text[: EVENT_TEXT_MAX - 1] + "…"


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
        "controllers": controller_segments(cycles, log.events, first_controller(log)),
        "untracked": untracked_spans(cycles, log.events),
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
    if summary.get("controllers"):
        lines.append(f"control:  {segments_text(summary['controllers'])}")
    if summary.get("untracked"):
        lines.append(f"untracked: {spans_text(summary['untracked'])} (not in the tracking figures)")
    ap = summary.get("approach")
    if ap:
        se = ap["start_error_rad"]
        start = f" from an error of ({se[0]:+.4f}, {se[1]:+.4f}) rad" if se else ""
        lines.append(
            f"approach: {ap['duration_s']:.3g} s{start}; "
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
        f"compute p50 {lo['compute_p50_us']:.0f} µs p99 {lo['compute_p99_us']:.0f} µs"
    )
    lines.append(f"timing:   {late_text(lo)}")
    rec = summary["recorder"]
    lines.append(f"recorder: {rec['records']} records, {rec['dropped']} dropped")
    for t in summary["trips"]:
        lines.append(f"TRIP at {t['t_s']:.3f} s [{t['guard']}]: {t['reason']}")
    return "\n".join(lines)
