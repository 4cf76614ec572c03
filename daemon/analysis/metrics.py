"""Metrics of a recorded run over any time window: the run summary and what a control engineer adds.

:func:`analyze` returns a dict whose keys are a superset of the run summary's
(:mod:`sepa.summary`, ``sepa run --json``). The shared keys are computed by
:mod:`sepa.summary`'s own functions, so both always agree; the added keys are documented in
docs/analysis.md. Everything is vectorised over the cycle array (an hour at 1 kHz, 3.6 M
records, takes a second or two after reading).

Windows: ``t_from``/``t_to`` select cycles by loop time ``t_s`` (inclusive), s.

Steps are found in the logged reference, not in the configuration: a step is a change of
``q_ref_rad`` between consecutive tracking cycles of one reference while ``qd_ref_rad_s`` is 0 on
both (steps have θ̇d = 0, docs/domain/trajectories.md#steps; a moving reference has θ̇d ≠ 0 and is never a step).
Its time is the reference time (``ref_t_s``) of the first cycle with the new set point, its target
that set point, the set point before it the previous one. Overshoot and 2 % settling come from
:func:`sepa.summary.step_metrics`; the rise time (10–90 %) is added here.
"""

from __future__ import annotations

import json
import math
from typing import Sequence

import numpy as np

from sepa import summary as run_summary
from sepa.errors import UsageError
from sepa.recorder.reader import CycleColumns
from sepa.states import STATE_CODES, STATE_NAMES

from .progress import Progress

TRACKING = STATE_CODES["tracking"]
#: a set-point change smaller than this is not a step, rad
STEP_MIN_RAD = 1e-12
#: rise-time levels, fraction of the step
RISE_LOW, RISE_HIGH = 0.1, 0.9
#: bins of the loop-timing histograms
HIST_BINS = 60
#: late-cycle times listed at most
MAX_LISTED = 1000
MOTOR_NAMES = ("A", "B", "C")


# --- selection ----------------------------------------------------------------------------------


def window(cycles: np.ndarray, t_from: float | None = None, t_to: float | None = None) -> np.ndarray:
    """The cycles with t_from ≤ t_s ≤ t_to (a view when t_s is sorted, as in every run's log)."""
    if t_from is not None and t_to is not None and t_from > t_to:
        raise UsageError(f"--from {t_from:g} s is after --to {t_to:g} s")
    if t_from is None and t_to is None:
        return cycles
    t = cycles["t_s"]
    lo = -math.inf if t_from is None else float(t_from)
    hi = math.inf if t_to is None else float(t_to)
    if len(t) < 2 or bool(np.all(t[1:] >= t[:-1])):
        i0 = int(np.searchsorted(t, lo, side="left"))
        i1 = int(np.searchsorted(t, hi, side="right"))
        return cycles[i0:i1]
    return cycles[(t >= lo) & (t <= hi)]


#: the cycle fields the metrics read: :func:`columns` copies them out of the records once
FIELDS = (
    "cycle",
    "t_s",
    "ref_t_s",
    "state",
    "drive_enable",
    "saturation_mask",
    "guard_mask",
    "missed_deadlines",
    "period_s",
    "latency_s",
    "compute_s",
    "driver_s",
    "q_ref_rad",
    "qd_ref_rad_s",
    "q_raw_rad",
    "error_rad",
    "error_rate_rad_s",
    "tau_ctrl_nm",
    "tau_motor_nm",
    "command_v",
)
#: the cycle fields the figures read (sepa.analysis.plots.PLOT_FIELDS)
PLOT_FIELDS = (
    "t_s",
    "state",
    "q_ref_rad",
    "q_raw_rad",
    "error_rad",
    "error_rate_rad_s",
    "tau_ctrl_nm",
    "command_v",
    "saturation_mask",
    "guard_mask",
    "period_s",
    "latency_s",
    "compute_s",
)
#: what `sepa analyze --report/--plot` reads: the metrics' and the figures' fields, read once
REPORT_FIELDS = tuple(dict.fromkeys(FIELDS + PLOT_FIELDS))
#: records per block of the copy: a block's records stay in the CPU cache while each field is taken
_BLOCK = 8192


#: Some fields of a cycle array as contiguous arrays, indexed like the structured array (the
#: reader's class: ``read_log(columns=..., records=False)`` gives one as ``Log.cycles``). The
#: metrics and sepa.summary's functions use nothing else of the array they are given, so they take
#: either.
Columns = CycleColumns


def columns(cycles, fields: Sequence[str] = FIELDS) -> Columns:
    """``fields`` of a CYCLE_DTYPE array as :class:`Columns`, in one pass over the records."""
    if isinstance(cycles, Columns):
        return cycles.only(fields)
    n = len(cycles)
    dt = cycles.dtype
    cols = {f: np.empty((n,) + dt.fields[f][0].shape, dtype=dt.fields[f][0].base) for f in fields}
    for i in range(0, n, _BLOCK):
        block = cycles[i : i + _BLOCK]
        for f in fields:
            cols[f][i : i + _BLOCK] = block[f]
    return Columns(cols, n)


def log_columns(log) -> Columns:
    """The :data:`FIELDS` of a read log as Columns: the reader's (``read_log(columns=FIELDS)``,
    copied while each chunk was in cache) when it has them, else copied from ``log.cycles`` now."""
    cols = getattr(log, "columns", None)
    n = len(log.cycles)
    if cols and all(f in cols and len(cols[f]) == n for f in FIELDS):
        return Columns({f: cols[f] for f in FIELDS}, n)
    return columns(log.cycles)


def compact(cycles, fields: Sequence[str]):
    """A small structured array with only ``fields`` (sepa.summary's functions select rows of the
    array they are given; on a 396-byte record that would copy every field). Columns: those
    columns, no copy."""
    if isinstance(cycles, Columns):
        return cycles.only(fields)
    dtype = np.dtype([(f, cycles.dtype.fields[f][0]) for f in fields])
    out = np.empty(len(cycles), dtype=dtype)
    for f in fields:
        out[f] = cycles[f]
    return out


def tracking_segments(cycles: np.ndarray) -> list[tuple[int, int]]:
    """[start, end) index ranges of consecutive tracking cycles that follow one reference
    (a new segment where the state leaves tracking or the reference time goes back)."""
    if len(cycles) == 0:
        return []
    trk = cycles["state"] == TRACKING
    ref_t = cycles["ref_t_s"]
    brk = np.ones(len(cycles), dtype=bool)
    brk[1:] = (~trk[1:]) | (~trk[:-1]) | (ref_t[1:] < ref_t[:-1])
    starts = np.nonzero(trk & brk)[0]
    ends = np.empty_like(starts)
    not_trk = np.nonzero(~trk)[0]
    back = np.nonzero(np.r_[False, ref_t[1:] < ref_t[:-1]])[0]
    bounds = np.union1d(not_trk, back)
    for i, s in enumerate(starts):
        j = np.searchsorted(bounds, s, side="right")
        ends[i] = bounds[j] if j < len(bounds) else len(cycles)
    return [(int(s), int(e)) for s, e in zip(starts, ends)]


# --- steps --------------------------------------------------------------------------------------


def detect_steps(cycles: np.ndarray) -> list[dict]:
    """Steps of the logged reference in one tracking segment: [{"index", "t_s", "target", "before"}]
    (index into ``cycles``, reference time s, set point after and before, rad)."""
    if len(cycles) < 2:
        return []
    q = cycles["q_ref_rad"]
    qd = cycles["qd_ref_rad_s"]
    zero = (qd[:, 0] == 0.0) & (qd[:, 1] == 0.0)
    # cycles i (≥ 1) with a zero reference speed on both i - 1 and i, and a set-point change
    # from i - 1 to i larger than STEP_MIN_RAD on either joint (looked at only where still)
    i = np.flatnonzero(zero[1:] & zero[:-1]) + 1
    idx = i[(np.abs(q[i, 0] - q[i - 1, 0]) > STEP_MIN_RAD) | (np.abs(q[i, 1] - q[i - 1, 1]) > STEP_MIN_RAD)]
    return [
        {
            "index": int(i),
            "t_s": float(cycles["ref_t_s"][i]),
            "target": q[i].astype(float).copy(),
            "before": q[i - 1].astype(float).copy(),
        }
        for i in idx
    ]


def _crossing_time(t: np.ndarray, p: np.ndarray, level: float) -> float | None:
    """First time the normalised response p reaches ``level`` (linear interpolation), s."""
    hit = np.nonzero(p >= level)[0]
    if not len(hit):
        return None
    i = int(hit[0])
    if i == 0 or p[i] == p[i - 1]:
        return float(t[i])
    return float(t[i - 1] + (level - p[i - 1]) / (p[i] - p[i - 1]) * (t[i] - t[i - 1]))


def rise_times(t: np.ndarray, q: np.ndarray, before: np.ndarray, target: np.ndarray) -> list[float | None]:
    """10–90 % rise time per joint of one step's window (t s, q rad (n, 2)); None for a zero step or
    a response that never reaches 90 %."""
    out: list[float | None] = []
    for j in range(2):
        size = float(target[j] - before[j])
        if size == 0.0 or len(t) == 0:
            out.append(None)
            continue
        p = (q[:, j] - before[j]) / size
        t10 = _crossing_time(t, p, RISE_LOW)
        if t10 is None:
            out.append(None)
            continue
        after = t >= t10
        t90 = _crossing_time(t[after], p[after], RISE_HIGH)
        out.append(None if t90 is None else t90 - t10)
    return out


def step_responses(cycles: np.ndarray) -> list[dict]:
    """Every step of the window: the run summary's keys (t_s, size_rad, overshoot_pct,
    settling_time_s, from sepa.summary.step_metrics) plus loop_t_s (the step's loop time),
    rise_time_s and final_error_rad."""
    out: list[dict] = []
    for s0, s1 in tracking_segments(cycles):
        seg = cycles[s0:s1]
        steps = detect_steps(seg)
        if not steps:
            continue
        first = steps[0]["index"]  # the step windows start here: hand sepa.summary only that part
        small = compact(seg[first:], ("state", "ref_t_s", "q_raw_rad"))
        metrics = run_summary.step_metrics(small, [(s["t_s"], s["target"]) for s in steps], steps[0]["before"])
        t = seg["ref_t_s"]
        q = seg["q_raw_rad"]
        for k, (s, m) in enumerate(zip(steps, metrics)):
            end = steps[k + 1]["index"] if k + 1 < len(steps) else len(seg)
            tw = t[s["index"] : end]
            qw = q[s["index"] : end]
            m["loop_t_s"] = float(seg["t_s"][s["index"]])
            m["rise_time_s"] = rise_times(tw, qw, s["before"], s["target"])
            m["final_error_rad"] = [float(s["target"][j] - qw[-1, j]) if len(qw) else None for j in range(2)]
            out.append(m)
    return out


# --- joints, outputs, timing --------------------------------------------------------------------


def _hold_durations(cycles: np.ndarray, rate_hz: float) -> np.ndarray:
    """How long each cycle's output was held: to the next cycle's t_s (the last: one period), s."""
    t = cycles["t_s"]
    d = np.empty(len(t))
    if len(t):
        d[:-1] = np.diff(t)
        d[-1] = 1.0 / rate_hz
    return d


def _rms(x: np.ndarray) -> float:
    return float(np.sqrt(np.mean(x * x))) if len(x) else 0.0


def _maxabs(x: np.ndarray) -> float:
    return float(np.max(np.abs(x))) if len(x) else 0.0


def joint_metrics(cycles: np.ndarray, events: list[dict] | None = None) -> list[dict]:
    """Per joint: the summary's RMS/max tracking error (tracking cycles, approach moves left out)
    plus the mean error, the time of the largest error, the RMS error rate, and the control effort
    over driving cycles."""
    trk = run_summary.tracked_mask(cycles, events)
    every = bool(trk.all())  # the usual hour of tracking: no selection to copy, the same numbers
    err = cycles["error_rad"]
    # error_figures reads the errors only through e * e and |e|, the same from a view
    base = run_summary.error_figures(err if every else err[trk])
    drive = cycles["drive_enable"] != 0
    t = cycles["t_s"]
    rows = None if every else np.flatnonzero(trk)
    tau_all = _selector(drive)
    for j, m in enumerate(base):
        # a reduction is fed what the selection gave before, a contiguous copy (its sum's rounding
        # may depend on the layout); e * e and |x| make one themselves
        e = np.ascontiguousarray(err[:, j]) if rows is None else err[:, j][rows]
        er = cycles["error_rate_rad_s"][:, j]
        er = er if rows is None else er[rows]
        tau = tau_all(cycles["tau_ctrl_nm"][:, j])
        m["mean_error_rad"] = float(np.mean(e)) if len(e) else 0.0
        if len(e):
            k = int(np.argmax(np.abs(e)))
            m["max_error_t_s"] = float(t[k if rows is None else rows[k]])
        else:
            m["max_error_t_s"] = None
        m["rms_error_rate_rad_s"] = _rms(er)
        m["rms_torque_nm"] = _rms(tau)
        m["max_abs_torque_nm"] = _maxabs(tau)
    return base


def _selector(mask: np.ndarray):
    """x -> x[mask] for the arrays _rms and _maxabs reduce (they read x only through x * x and
    |x|, which are the same from the unselected view): no copy when the mask is all True."""
    if bool(mask.all()):
        return lambda x: x
    return lambda x: x[mask]


def _longest_run_s(flag: np.ndarray, elapsed) -> float:
    """Longest time of consecutive True cycles, s. ``elapsed()``: the hold durations' running
    sums with a 0 before them (:func:`_elapsed`), asked for only when some flag is True."""
    if not flag.any():
        return 0.0
    # each run [start, end): the flag's changes, with the ends of the array where it is True
    edges = np.flatnonzero(flag[1:] != flag[:-1]) + 1
    bounds = np.concatenate(([0] if flag[0] else [], edges, [len(flag)] if flag[-1] else [])).astype(np.intp)
    csum = elapsed()
    return float(np.max(csum[bounds[1::2]] - csum[bounds[0::2]]))


def _elapsed(hold: np.ndarray):
    """A function giving ``[0, cumsum(hold)...]`` (n + 1 values), computed once on first call."""
    memo: list[np.ndarray] = []

    def get() -> np.ndarray:
        if not memo:
            csum = np.empty(len(hold) + 1)
            csum[0] = 0.0
            np.cumsum(hold, out=csum[1:])
            memo.append(csum)
        return memo[0]

    return get


def output_metrics(cycles: np.ndarray, rate_hz: float, n_outputs: int) -> list[dict]:
    """Per motor channel (A, B[, C]) over driving cycles: effort and time in saturation."""
    drive = cycles["drive_enable"] != 0
    hold = _hold_durations(cycles, rate_hz)
    mask = cycles["saturation_mask"]
    n_drive = int(np.count_nonzero(drive))
    driving = _selector(drive)
    elapsed = _elapsed(hold)
    out = []
    for i in range(n_outputs):
        sat = ((mask & np.uint64(1 << i)) != 0) & drive
        tau = driving(cycles["tau_motor_nm"][:, i])
        cmd = driving(cycles["command_v"][:, i])
        out.append(
            {
                "channel": MOTOR_NAMES[i],
                "rms_torque_nm": _rms(tau),
                "max_abs_torque_nm": _maxabs(tau),
                "rms_command_v": _rms(cmd),
                "max_abs_command_v": _maxabs(cmd),
                "saturated_cycles": int(np.count_nonzero(sat)),
                "saturated_s": float(np.sum(hold[sat])),
                "saturated_fraction": float(np.count_nonzero(sat) / n_drive) if n_drive else 0.0,
                "longest_saturation_s": _longest_run_s(sat, elapsed),
            }
        )
    return out


def histogram(x: np.ndarray, bins: int = HIST_BINS, p999: float | None = None) -> dict:
    """Counts of x (µs) in ``bins`` equal bins from its minimum to its 99.9th percentile, plus
    the counts above (the long tail, e.g. stalls) — so one outlier does not flatten the rest.
    ``p999``: that percentile when already known."""
    if len(x) == 0:
        return {"edges_us": [], "counts": [], "above": 0}
    lo = float(np.min(x))
    hi = float(np.percentile(x, 99.9)) if p999 is None else float(p999)
    if hi <= lo:
        hi = lo + 1.0
    counts, edges = np.histogram(x, bins=bins, range=(lo, hi))
    return {"edges_us": edges.tolist(), "counts": counts.tolist(), "above": int(np.count_nonzero(x > hi))}


def _percentiles(x: np.ndarray, qs: Sequence[float]) -> list[float]:
    """np.percentile of x at every q of qs in one partition (the same values as one call per q)."""
    if not len(x):
        return [0.0] * len(qs)
    return [float(v) for v in np.percentile(x, list(qs))]


def loop_metrics(cycles) -> dict:
    """The summary's loop timing plus extremes, driver time, missed deadlines, the late cycles'
    times and the histograms of period, latency and compute time.

    The summary's keys are sepa.summary.loop_timing's (same percentiles, computed here with the
    99.9th the histograms need in one partition per signal; tests hold the two equal)."""
    period = cycles["period_s"][1:] * 1e6 if len(cycles) > 1 else np.zeros(0)
    lat = cycles["latency_s"] * 1e6
    comp = cycles["compute_s"] * 1e6
    drv = cycles["driver_s"] * 1e6
    missed = cycles["missed_deadlines"]
    late = np.flatnonzero(missed)
    p_period = _percentiles(period, (50, 99, 99.9))
    p_lat = _percentiles(lat, (50, 99, 99.9))
    p_comp = _percentiles(comp, (50, 99, 99.9))
    p_drv = _percentiles(drv, (50, 99))
    return {
        "period_p50_us": p_period[0],
        "period_p99_us": p_period[1],
        "latency_p50_us": p_lat[0],
        "latency_p99_us": p_lat[1],
        "latency_max_us": float(lat.max()) if len(lat) else 0.0,
        "compute_p50_us": p_comp[0],
        "compute_p99_us": p_comp[1],
        "late_cycles": int(len(late)),
        "period_min_us": float(period.min()) if len(period) else 0.0,
        "period_max_us": float(period.max()) if len(period) else 0.0,
        "compute_max_us": float(comp.max()) if len(comp) else 0.0,
        "driver_p50_us": p_drv[0],
        "driver_p99_us": p_drv[1],
        "missed_deadlines": int(np.sum(missed, dtype=np.uint64)),
        "late_cycle_t_s": cycles["t_s"][late[:MAX_LISTED]].tolist(),
        "histograms": {
            "period_us": histogram(period, p999=p_period[2] if len(period) else None),
            "latency_us": histogram(lat, p999=p_lat[2] if len(lat) else None),
            "compute_us": histogram(comp, p999=p_comp[2] if len(comp) else None),
        },
    }


# --- events, guards, recorder -------------------------------------------------------------------


def _event_text(e: dict) -> str:
    kind = e.get("kind", "")
    if kind == "state":
        reason = e.get("reason")
        return f"{e.get('from', '?')} → {e.get('to', '?')}" + (f" ({reason})" if reason else "")
    if kind == "trip":
        return f"{e.get('guard', '?')}: {e.get('reason', '')}"
    return run_summary.event_text(e)


def timeline(events: list[dict], t_from: float | None = None, t_to: float | None = None) -> list[dict]:
    """Events (state changes, trips, warnings, commands, recorder notices) in the window, in time order."""
    lo = -math.inf if t_from is None else t_from
    hi = math.inf if t_to is None else t_to
    sel = [e for e in events if lo <= float(e.get("t_s", 0.0)) <= hi]
    sel.sort(key=lambda e: float(e.get("t_s", 0.0)))
    return [{"t_s": float(e.get("t_s", 0.0)), "kind": str(e.get("kind", "")), "text": _event_text(e)} for e in sel]


def guard_names(mask: int) -> list[str]:
    if not mask:
        return []
    from sepa.guards import GUARD_BITS  # pydantic: imported only for a log with a trip

    return [name for name, bit in GUARD_BITS.items() if mask & (1 << bit)]


def guard_metrics(cycles: np.ndarray) -> dict:
    """When the per-cycle guard mask changed and what was tripped."""
    mask = cycles["guard_mask"]
    if len(mask) == 0:
        return {"changes": [], "tripped_at_end": [], "tripped_cycles": 0}
    ch = np.nonzero(np.r_[mask[0] != 0, mask[1:] != mask[:-1]])[0]
    changes = [
        {"t_s": float(cycles["t_s"][i]), "mask": int(mask[i]), "tripped": guard_names(int(mask[i]))}
        for i in ch[:MAX_LISTED]
    ]
    return {
        "changes": changes,
        "tripped_at_end": guard_names(int(mask[-1])),
        "tripped_cycles": int(np.count_nonzero(mask)),
    }


def recorder_metrics(log, cycles, log_cycles=None) -> dict:
    """Records in the window; dropped = the larger of what the recorder reported (its last
    ``recorder.dropped`` event) and the cycle indexes missing between consecutive records of the
    whole log, less those missing where damaged ranges were skipped; the window's own gaps; damage (truncation,
    bytes lost, chunks skipped as damaged
    or repeated, records dropped as repeats or put back in order, salvage)."""

    def last_total(kind: str) -> int:
        vals = [int(e.get("dropped_total", 0)) for e in log.events if e.get("kind") == kind]
        return max(vals) if vals else 0

    def gaps(c: np.ndarray) -> tuple[int, int]:
        if len(c) < 2:
            return 0, 0
        d = np.diff(c["cycle"].astype(np.int64))
        g = d[d > 1]
        return int(len(g)), int(np.sum(g - 1))

    n_gaps, missing = gaps(cycles)
    _, missing_all = gaps(log.cycles if log_cycles is None else log_cycles)
    # records missing where damaged ranges were skipped were lost to damage, not dropped
    missing_all = max(0, missing_all - int(getattr(log, "records_lost_to_damage", 0)))
    return {
        "records": int(len(cycles)),
        "dropped": max(last_total("recorder.dropped"), missing_all),
        "cycle_gaps": n_gaps,
        "missing_records": missing,
        "events_dropped": last_total("recorder.events_dropped"),
        "truncated": bool(log.truncated),
        "bytes_lost": int(log.bytes_lost),
        "parts": len(log.paths),
        **damage_metrics(log),
    }


def damage_metrics(log) -> dict:
    """What was damaged in the log as a whole (sepa.recorder.reader.Log's damage fields)."""
    damage = list(getattr(log, "damage", []))
    expected = int(getattr(log, "expected_cycles", 0))
    return {
        "damaged": bool(damage or getattr(log, "duplicates_dropped", 0) or getattr(log, "reordered", 0)),
        "damaged_ranges": len(damage),
        "bytes_damaged": int(sum(int(d.get("length", 0)) for d in damage)),
        "damage": [{k: d.get(k) for k in ("file", "offset", "length", "what")} for d in damage[:MAX_LISTED]],
        "duplicates_dropped": int(getattr(log, "duplicates_dropped", 0)),
        "reordered_records": int(getattr(log, "reordered", 0)),
        "records_expected": expected or None,
        "records_lost": max(0, expected - len(log.cycles)) if expected else None,
        "records_lost_to_damage": int(getattr(log, "records_lost_to_damage", 0)),
        "salvaged": getattr(log, "salvaged", None) is not None,
    }


def n_outputs_of(log, config=None, cycles=None) -> int:
    """Motor channels used: from the configuration, else 3 if channel C ever carried a command
    (in ``cycles``, the whole log's, as an array or Columns; default log.cycles)."""
    if config is not None:
        return len(config.output.channels)
    c = log.cycles if cycles is None else cycles
    if len(c) and (np.any(c["command_v"][:, 2] != 0.0) or np.any(c["tau_motor_nm"][:, 2] != 0.0)):
        return 3
    return 2


class _RunFacts:
    """What the metrics need of the run's configuration: the number of motor channels and the
    controller's name. From a validated SepaConfig when the caller has one; else straight from the
    logged resolved configuration (metadata ``sepa.config``), without validating it — so
    ``sepa analyze --json`` needs neither pydantic nor the configuration model (the log says what
    the run used). None for what the log does not say."""

    __slots__ = ("n_outputs", "controller")

    def __init__(self, n_outputs: int | None, controller: str | None):
        self.n_outputs = n_outputs
        self.controller = controller

    @classmethod
    def of(cls, log, config=None) -> "_RunFacts":
        if config is not None:
            return cls(len(config.output.channels), config.controller.name)
        from .loading import log_config_json

        try:
            data = json.loads(log_config_json(log) or "null")
        except ValueError:
            data = None
        if not isinstance(data, dict):
            return cls(None, None)
        channels = (data.get("output") or {}).get("channels") if isinstance(data.get("output"), dict) else None
        name = (data.get("controller") or {}).get("name") if isinstance(data.get("controller"), dict) else None
        n = len(channels) if isinstance(channels, list) and 1 <= len(channels) <= len(MOTOR_NAMES) else None
        return cls(n, name if isinstance(name, str) else None)


def _value_counts(x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """np.unique(x, return_counts=True) for small non-negative codes without sorting."""
    top = int(x.max())
    if top < 4096:
        counts = np.bincount(x.astype(np.intp, copy=False), minlength=top + 1)
        codes = np.flatnonzero(counts)
        return codes, counts[codes]
    return np.unique(x, return_counts=True)


# --- the whole analysis -------------------------------------------------------------------------


def analyze(
    log, t_from: float | None = None, t_to: float | None = None, config=None, progress: bool | None = None
) -> dict:
    """The metrics of ``log`` (a read :class:`sepa.recorder.reader.Log`) over [t_from, t_to] s.

    Keys: every key of the run summary (sepa.summary.summarize) plus window, outputs, events,
    guards, states, warnings (docs/analysis.md). ``config``: the run's SepaConfig, if known (for
    the number of motor channels); taken from the log's metadata otherwise.
    """
    from concurrent.futures import ThreadPoolExecutor

    from .loading import rate_of

    facts = _RunFacts.of(log, config)
    rate = rate_of(log)
    with Progress("metrics", total=6, active=progress) as bar, ThreadPoolExecutor(2, "sepa-metrics") as pool:
        whole = t_from is None and t_to is None
        cyc = window(log_columns(log), t_from, t_to)
        # the tracking errors and the loop timing (numpy reductions, percentiles, histograms: work
        # that releases the GIL) computed by two threads while the step responses, the control effort
        # and the rest are computed here; the same numbers either way, in the same key order
        joints = pool.submit(joint_metrics, cyc, log.events)
        loop = pool.submit(loop_metrics, cyc)
        parts = [str(p) for p in log.paths]
        events = timeline(log.events, t_from, t_to)
        trips = [
            t
            for t in run_summary.trips(log.events)
            if (t_from is None or t["t_s"] >= t_from) and (t_to is None or t["t_s"] <= t_to)
        ]
        out = {
            "log": parts[0] if parts else None,
            "log_parts": parts,
            "state": run_summary.final_state(log.cycles, log.events, truncated=bool(log.truncated)),
            "cycles": int(len(cyc)),
            "rate_hz": float(rate),
            "trips": trips,
        }
        bar.advance()
        approach = run_summary.approach_report(cyc, log.events)
        steps = step_responses(cyc)
        bar.advance()
        recorder = recorder_metrics(log, cyc, cyc if whole else None)
        outputs = output_metrics(cyc, rate, facts.n_outputs or n_outputs_of(log, None, cyc if whole else None))
        bar.advance()
        out["joints"] = joints.result()
        out["approach"] = approach
        out["steps"] = steps
        bar.advance()
        out["loop"] = loop.result()
        out["recorder"] = recorder
        out["outputs"] = outputs
        bar.advance()
        t = cyc["t_s"]
        states = {}
        if len(cyc):
            codes, counts = _value_counts(cyc["state"])
            states = {STATE_NAMES.get(int(c), str(int(c))): int(n) for c, n in zip(codes, counts)}
        out["window"] = {
            "from_s": t_from,
            "to_s": t_to,
            "t_first_s": float(t[0]) if len(t) else None,
            "t_last_s": float(t[-1]) if len(t) else None,
            "duration_s": float(t[-1] - t[0]) if len(t) else 0.0,
            "log_cycles": int(len(log.cycles)),
        }
        out["states"] = states
        out["events"] = events
        out["guards"] = guard_metrics(cyc)
        out["controller"] = facts.controller or log.metadata.get("sepa", {}).get("controller")
        out["controllers"] = run_summary.controller_segments(cyc, log.events, out["controller"], t_from, t_to)
        out["untracked"] = run_summary.untracked_spans(cyc, log.events)
        out["warnings"] = list(log.warnings)
        bar.advance()
    return out


def format_text(result: dict) -> str:
    """The run summary's text (sepa.summary.format_text) plus the added metrics."""
    lines = [run_summary.format_text(result)]
    w = result["window"]
    if w["t_first_s"] is not None:
        lines.append(
            f"window:   {w['t_first_s']:.3f} … {w['t_last_s']:.3f} s ({result['cycles']} of {w['log_cycles']} cycles)"
        )
    for i, j in enumerate(result["joints"], 1):
        lines.append(
            f"joint {i}:  mean error {j['mean_error_rad']:+.5f} rad, rms error rate {j['rms_error_rate_rad_s']:.4f} "
            f"rad/s, effort rms {j['rms_torque_nm']:.4f} N·m max {j['max_abs_torque_nm']:.4f} N·m"
        )
    for o in result["outputs"]:
        lines.append(
            f"motor {o['channel']}:  command rms {o['rms_command_v']:.3f} V max {o['max_abs_command_v']:.3f} V; "
            f"saturated {o['saturated_s']:.3f} s ({100 * o['saturated_fraction']:.2f} %), longest "
            f"{o['longest_saturation_s']:.3f} s"
        )
    for s in result["steps"]:
        rt = ", ".join("—" if x is None else f"{x:.3g} s" for x in s["rise_time_s"])
        lines.append(f"step at {s['t_s']:.3f} s: rise time (10–90 %) {rt}")
    lo = result["loop"]
    lines.append(
        f"timing:   period {lo['period_min_us']:.0f} … {lo['period_max_us']:.0f} µs, compute max "
        f"{lo['compute_max_us']:.0f} µs, driver p50 {lo['driver_p50_us']:.0f} µs"
    )
    rec = result["recorder"]
    if rec.get("damaged"):
        lost = (
            ""
            if rec.get("records_lost") is None
            else f", {rec['records_lost']} of {rec['records_expected']} records lost"
        )
        lines.append(
            f"DAMAGED:  {rec['damaged_ranges']} damaged or repeated ranges ({rec['bytes_damaged']} bytes) "
            f"skipped ({rec['records_lost_to_damage']} cycle records lost there), "
            f"{rec['duplicates_dropped']} repeated records dropped, {rec['reordered_records']} "
            f"records put back in order{lost} (see the warnings)"
        )
    if rec["cycle_gaps"] or rec["truncated"] or rec["events_dropped"]:
        lines.append(
            f"recorder: {rec['cycle_gaps']} gaps ({rec['missing_records']} records missing) in the window, "
            f"{rec['events_dropped']} events dropped"
            + (f"; TRUNCATED, {rec['bytes_lost']} bytes lost" if rec["truncated"] else "")
        )
    for e in result["events"]:
        if e["kind"] != "trip":
            lines.append(f"event at {e['t_s']:.3f} s [{e['kind']}]: {e['text']}")
    return "\n".join(lines)
