"""Decimation of the cycle stream into slots of ``1/rate_hz`` of cycle time (numpy).

A slot is the interval ``[k/rate_hz, (k+1)/rate_hz)`` of cycle time ``t_s``. For each slot the
live view gets the slot's *last* cycle record (what the arm did at the end of it) together with
the slot's peaks, so a spike shorter than a slot still shows: the largest ``|error_rad|`` per
joint, the largest ``latency_s`` and ``compute_s``, the sum of ``missed_deadlines``, the OR of
``saturation_mask`` and ``guard_mask``, and the number of cycles. A slot is emitted once a
record of a later slot arrives (or at :meth:`Decimator.flush`), so the live view lags the loop
by at most one slot plus the writer's poll period.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from sepa.record_layout import CYCLE_DTYPE

#: tolerance of the slot boundaries, in slots (1e-6 of a slot: 20 ns at 50 Hz)
SLOT_EPS = 1e-6


@dataclass
class Slot:
    """One decimated slot: the last record of the slot and the slot's peaks."""

    index: int  #: slot number k: the slot covers cycle time [k/rate_hz, (k+1)/rate_hz)
    last: np.void  #: the slot's last cycle record (CYCLE_DTYPE)
    raw: bytes  #: that record as encoded in the log (CDR, header included)
    cycles: int  #: cycle records in the slot
    error_abs_max_rad: tuple[float, float]  #: largest |error_rad| per joint in the slot, rad
    latency_max_s: float  #: largest latency_s in the slot, s
    compute_max_s: float  #: largest compute_s in the slot, s
    missed_deadlines: int  #: sum of missed_deadlines over the slot
    saturation_mask: int  #: OR of saturation_mask over the slot
    guard_mask: int  #: OR of guard_mask over the slot


class Decimator:
    """Feeds on batches of encoded cycle records; returns the slots they complete."""

    def __init__(self, rate_hz: float):
        if not (math.isfinite(rate_hz) and rate_hz > 0):
            raise ValueError(f"rate_hz must be a positive number, got {rate_hz!r}")
        self.rate_hz = float(rate_hz)
        self._open: Slot | None = None  # the slot being filled

    def feed(self, records: bytes | bytearray | memoryview) -> list[Slot]:
        """Take concatenated encoded records (a whole number of them) in cycle order; return the
        slots completed by them, oldest first."""
        arr = np.frombuffer(records, dtype=CYCLE_DTYPE)
        if len(arr) == 0:
            return []
        raw = memoryview(records).cast("B")
        size = CYCLE_DTYPE.itemsize
        t = arr["t_s"]
        # the loop's t_s is finite; a damaged one is placed in slot -1 rather than raising
        # SLOT_EPS: a cycle time on a slot boundary (k/rate_hz in exact arithmetic) opens slot k even when
        # its floating-point product falls a rounding error short of k
        slot_of = np.floor(np.nan_to_num(t, nan=-1.0, posinf=-1.0, neginf=-1.0) * self.rate_hz + SLOT_EPS)
        starts = np.flatnonzero(np.diff(slot_of)) + 1
        bounds = [0, *starts.tolist(), len(arr)]
        done: list[Slot] = []
        err = np.abs(arr["error_rad"])
        for lo, hi in zip(bounds[:-1], bounds[1:]):
            k = int(slot_of[lo])
            peak_err = np.fmax.reduce(err[lo:hi], axis=0)  # fmax: a NaN does not hide the other values
            part = Slot(
                index=k,
                last=arr[hi - 1],
                raw=bytes(raw[(hi - 1) * size : hi * size]),
                cycles=hi - lo,
                error_abs_max_rad=(float(peak_err[0]), float(peak_err[1])),
                latency_max_s=float(np.fmax.reduce(arr["latency_s"][lo:hi])),
                compute_max_s=float(np.fmax.reduce(arr["compute_s"][lo:hi])),
                missed_deadlines=int(arr["missed_deadlines"][lo:hi].sum()),
                saturation_mask=int(np.bitwise_or.reduce(arr["saturation_mask"][lo:hi])),
                guard_mask=int(np.bitwise_or.reduce(arr["guard_mask"][lo:hi])),
            )
            cur = self._open
            if cur is not None and cur.index == part.index:
                self._open = _merge(cur, part)
            else:
                if cur is not None:
                    done.append(cur)
                self._open = part
        return done

    def flush(self) -> list[Slot]:
        """The slot being filled, if any (at the end of the run)."""
        cur, self._open = self._open, None
        return [] if cur is None else [cur]


def _merge(a: Slot, b: Slot) -> Slot:
    """Slot ``a`` continued by the later records ``b`` of the same slot."""
    return Slot(
        index=a.index,
        last=b.last,
        raw=b.raw,
        cycles=a.cycles + b.cycles,
        error_abs_max_rad=(
            _max(a.error_abs_max_rad[0], b.error_abs_max_rad[0]),
            _max(a.error_abs_max_rad[1], b.error_abs_max_rad[1]),
        ),
        latency_max_s=_max(a.latency_max_s, b.latency_max_s),
        compute_max_s=_max(a.compute_max_s, b.compute_max_s),
        missed_deadlines=a.missed_deadlines + b.missed_deadlines,
        saturation_mask=a.saturation_mask | b.saturation_mask,
        guard_mask=a.guard_mask | b.guard_mask,
    )


def _max(a: float, b: float) -> float:
    """max that ignores a NaN on either side (NaN only when both are)."""
    if math.isnan(a):
        return b
    if math.isnan(b):
        return a
    return a if a >= b else b
