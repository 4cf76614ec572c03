"""The tracking-error figures of `sepa status`, computed in the control-socket server process.

The error is e = θd − θ per joint, rad: ``q_ref_rad − q_rad`` of one published cycle, θ being the
angle the controller used (the potentiometer angle, position-filtered if ``signals.
position_cutoff_hz`` is set): what the following-error guard checks. (The logged ``error_rad`` is
against the unfiltered angle: the same unless a position filter is on.)

The loop does no extra work for this: the server samples the status block the loop already
publishes every cycle (:mod:`sepa.service.link`), every :data:`SAMPLE_PERIOD_S` of loop time, into

* a window of the last :data:`WINDOW_S` s of samples taken while tracking, for the RMS and the
  max |e| per joint (figures over the samples, each one cycle's error exactly: a peak that lasts
  less than a sample period can fall between two samples);
* a trend of :data:`TREND_POINTS` buckets of :data:`TREND_PERIOD_S` s each, the max over joints
  and samples of |e| in that bucket; ``None`` for a bucket with no tracking sample (another state,
  or the loop or the server stalled).

Everything is keyed on the loop's time ``t_s`` of the samples, so the figures do not depend on when
the server wakes (and a test can feed samples deterministically).
"""

from __future__ import annotations

import math
from collections import deque

from sepa.states import STATE_CODES

#: loop time between two samples, s (the server wakes at least this often)
SAMPLE_PERIOD_S = 0.05
#: the RMS and max |e| cover the samples of the last this many seconds of loop time, s
WINDOW_S = 5.0
#: one trend point covers this much loop time, s
TREND_PERIOD_S = 0.25
#: trend points kept (TREND_POINTS × TREND_PERIOD_S = 10 s)
TREND_POINTS = 40

_TRACKING = STATE_CODES["tracking"]


def joint_error(snap) -> tuple[float, float]:
    """e = θd − θ per joint of a status-block snapshot, rad."""
    return (snap.q_ref_rad[0] - snap.q_rad[0], snap.q_ref_rad[1] - snap.q_rad[1])


def _index(t_s: float, period_s: float) -> int:
    """The period ``t_s`` falls in on the grid of ``period_s`` (0.15 s is in period 3 of 0.05 s,
    although 0.15 / 0.05 < 3 in binary floating point)."""
    return math.floor(t_s / period_s + 1e-9)


def _max_abs(values: list[float]) -> float:
    """max |v|, NaN if any v is NaN (Python's max() would depend on where the NaN is)."""
    mags = [abs(v) for v in values]
    return math.nan if any(v != v for v in mags) else max(mags, default=0.0)


class TrackingMonitor:
    """The window and trend of the tracking error, fed with status-block snapshots (:meth:`add`)."""

    def __init__(
        self,
        window_s: float = WINDOW_S,
        sample_period_s: float = SAMPLE_PERIOD_S,
        trend_period_s: float = TREND_PERIOD_S,
        trend_points: int = TREND_POINTS,
    ):
        self.window_s = float(window_s)
        self.sample_period_s = float(sample_period_s)
        self.trend_period_s = float(trend_period_s)
        self.trend_points = int(trend_points)
        self._window: deque[tuple[float, float, float]] = deque()  # (t_s, e0, e1) while tracking
        self._trend: deque[list] = deque(maxlen=self.trend_points)  # [bucket index, max |e| or None]
        self._last_cycles = -1
        self._last_t = -math.inf
        self._last_slot: int | None = None  # the sample period (t_s // sample_period_s) last sampled

    def add(self, snap) -> bool:
        """Take the snapshot ``snap`` (a :class:`sepa.service.link.Snapshot`) as a sample if it is the
        first offered in its sample period of loop time (periods on a grid: t_s // sample_period_s),
        so however often it is called, one sample per period at most. True if taken."""
        t = snap.t_s
        if snap.cycles == self._last_cycles or not math.isfinite(t):
            return False
        if t < self._last_t:  # a new time axis (cannot happen in one daemon): start afresh
            self._window.clear()
            self._trend.clear()
            self._last_slot = None
        slot = _index(t, self.sample_period_s)
        if self._last_slot is not None and slot <= self._last_slot:
            return False
        self._last_cycles = snap.cycles
        self._last_t = t
        self._last_slot = slot
        tracking = snap.state_code == _TRACKING
        e0, e1 = joint_error(snap)
        if tracking:
            self._window.append((t, e0, e1))
        w = self._window
        while w and w[0][0] <= t - self.window_s:
            w.popleft()
        worst = max(abs(e0), abs(e1)) if tracking else None
        if worst is not None and not math.isfinite(worst):
            worst = math.inf  # a NaN angle: the worst there is (it reads as a gap in JSON)
        bucket = _index(t, self.trend_period_s)
        tr = self._trend
        if tr and tr[-1][0] == bucket:
            if worst is not None:
                tr[-1][1] = worst if tr[-1][1] is None else max(tr[-1][1], worst)
        else:
            tr.append([bucket, worst])
        return True

    def figures(self, now_t_s: float | None = None) -> dict:
        """The window's figures and the trend (fields of the status answer; units in the names).

        ``now_t_s``: the loop time of the status being answered, s (default: the last sample's); the
        window and the trend end there, so samples older than the window no longer count even when
        no sample was taken since (a stalled loop)."""
        t = self._last_t if now_t_s is None else float(now_t_s)
        rows = [r for r in self._window if r[0] > t - self.window_s]
        n = len(rows)
        rms: list[float] | None
        peak: list[float] | None
        if n:
            cols = [[r[j] for r in rows] for j in (1, 2)]
            rms = [math.sqrt(math.fsum(v * v for v in col) / n) for col in cols]
            peak = [_max_abs(col) for col in cols]
        else:
            rms = peak = None
        return {
            "error_window_s": self.window_s,
            "error_window_samples": n,
            "error_sample_period_s": self.sample_period_s,
            "rms_error_rad": rms,
            "max_abs_error_rad": peak,
            "trend_period_s": self.trend_period_s,
            "trend_max_abs_error_rad": self.trend(t),
        }

    def trend(self, now_t_s: float) -> list[float | None]:
        """The last :attr:`trend_points` buckets' max |e|, rad, oldest first, ending with the bucket of
        ``now_t_s``; None where no tracking sample fell. Empty before the first sample."""
        if not self._trend or not math.isfinite(now_t_s):
            return []
        end = max(_index(now_t_s, self.trend_period_s), self._trend[-1][0])
        start = end - self.trend_points + 1
        by_bucket = {b: v for b, v in self._trend if b >= start}
        first = max(start, self._trend[0][0])  # nothing known before the first sample: not a gap
        return [by_bucket.get(b) for b in range(first, end + 1)]
