"""Sensor signals: volts → rad and rad/s, Butterworth filtering, sensor plausibility.

One :class:`SignalConditioner` per loop turns each cycle's analog input voltages
(:class:`sepa.drivers.base.InputSample.volts`) into the joint state the controller uses
(:class:`Signals`), and reports implausible sensor readings as a fault bit mask.

Calibration (docs/domain/rig.md#sensors; per joint j, defaults until a rig is calibrated)::

    q_raw[j]  = pot_center_rad[j] + pot_rad_per_v[j] · V_pot[j]                  rad
    qd_raw[j] = tach_sign[j] · tach_rad_s_per_v[j] · V_tach[j]                   rad/s

Filtering: every filter is a digital Butterworth low-pass designed by :func:`sepa.filter_design.butter`
(scipy.signal.butter's algorithm, ``output="sos"``, without importing scipy) for the loop's real sample
rate, run per cycle as a transposed direct-form-II recursion in plain floats (the same recursion
``scipy.signal.sosfilt`` uses, so the two agree sample for sample), and started at the steady
state of its first sample (no start transient). A cut-off at or above half the sample rate is
refused: no discrete low-pass exists there.

- ``qd``        = tachometer speed through ``tach_filter_order`` / ``tach_cutoff_hz``.
- ``q``         = potentiometer angle through the optional position filter, else ``q_raw``.
- ``pot_speed`` = backward difference of the 3-sample median of ``q_raw`` (over the measured
  sample interval) through ``pot_speed_filter_order`` / ``pot_speed_cutoff_hz``.

Faults (a cycle's ``Signals.faults``, a tuple of :class:`SensorFault` with ``kind``, ``joint``
and ``describe()``, and ``Signals.fault_mask``, the same as :data:`FAULT_BITS`) are the
condition *of that cycle*, not latched — latching, the safe state and the reset belong to the
guards. Kinds:

``nan_input``
    a used channel (pot or tach) is NaN or ±inf. Immediate (one cycle).
``out_of_range``
    a used channel reads beyond ``max_abs_v`` (impossible for the card: wrong scaling or a
    driver fault), or a tachometer reads at the rail (``|V| ≥ rail_v``: beyond its ±74.8 rad/s
    measuring range, the reading is clipped and not a speed). Immediate.
``open_wiper_1`` / ``open_wiper_2``
    that joint's potentiometer reads at the rail, ``|V| ≥ rail_v`` (beyond the electrical
    travel: an open wiper or a broken wire, never a position). Immediate.
``stale``
    the sample repeats its predecessor for ``stale_cycles`` consecutive cycles. A repeat is the
    same ``sample_counter`` once the driver is seen to supply one (the counter advanced at least
    once); before that (a driver that always passes 0), the same volts on every used channel.
    ``stale_source`` forces one rule ("counter" or "volts"). Set while the repeats last.
``open_tach_1`` / ``open_tach_2``
    the differentiated potentiometer says the joint moves (``|pot_speed| >
    tach_check.min_pot_speed_rad_s``) while the tachometer reads ≈ 0
    (``|tach| ≤ tach_check.open_tach_max_rad_s``), for ``tach_check.persist_cycles``
    consecutive cycles. At standstill (pot still) a 0 V tach is never a fault: an open
    tachometer and standstill read the same, only the moving pot tells them apart.
``tach_mismatch_1`` / ``tach_mismatch_2``
    either speed is above ``min_pot_speed_rad_s`` and they disagree by more than
    ``max_disagreement_rad_s + max_disagreement_ratio · |pot_speed|`` (and it is not the open-tach
    case), for ``persist_cycles`` consecutive cycles.

Single-sample glitches: the pot angle is passed through a 3-sample median before it is
differentiated, and so is the tachometer before the cross-check, so one wild sample on either
sensor never reaches ``pot_speed`` or the check (it costs one sample of delay in ``pot_speed``).
For the cross-check the (median) tachometer is averaged over consecutive samples — which puts it
at the backward difference's half-sample delay — and passed through a copy of the pot-speed
filter, so the two compared signals have the same lag and only disagree when the sensors do. A cycle on which a
joint's pot or tach is invalid (NaN, out of range, rail) or the sample is
stale leaves that joint's persistence counters as they are (neither counts nor clears).

Invalid channels: the raw outputs show what was read (NaN stays NaN), but an invalid reading is
never fed into a filter (one NaN would poison its state for ever): the filter holds its last
output and resumes from there when valid readings return.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, model_validator

from sepa.errors import UsageError

# --- fault bits ---------------------------------------------------------------------------------
FAULT_NAN_INPUT = 1 << 0
FAULT_OUT_OF_RANGE = 1 << 1
FAULT_STALE = 1 << 2
#: per joint (index 0 = joint 1)
FAULT_OPEN_WIPER = (1 << 3, 1 << 4)
FAULT_OPEN_TACH = (1 << 5, 1 << 6)
FAULT_TACH_MISMATCH = (1 << 7, 1 << 8)

#: fault name -> bit. Joint-specific faults carry the joint number (1 or 2).
FAULT_BITS: dict[str, int] = {
    "nan_input": FAULT_NAN_INPUT,
    "out_of_range": FAULT_OUT_OF_RANGE,
    "stale": FAULT_STALE,
    "open_wiper_1": FAULT_OPEN_WIPER[0],
    "open_wiper_2": FAULT_OPEN_WIPER[1],
    "open_tach_1": FAULT_OPEN_TACH[0],
    "open_tach_2": FAULT_OPEN_TACH[1],
    "tach_mismatch_1": FAULT_TACH_MISMATCH[0],
    "tach_mismatch_2": FAULT_TACH_MISMATCH[1],
}


def fault_names(mask: int) -> list[str]:
    """Names of the faults set in ``mask``, in :data:`FAULT_BITS` order."""
    return [name for name, bit in FAULT_BITS.items() if mask & bit]


# --- parameters ---------------------------------------------------------------------------------
Pair = tuple[float, float]

#: Bounds of the [signals] values (each keeps its check meaningful; see the field descriptions).
CARD_RANGE_V = 10.0  # the cards' input range is ±10 V
MAX_CHECK_SPEED_RAD_S = 50.0  # tach cross-check thresholds, rad/s
MAX_DISAGREEMENT_RATIO = 1.0  # a 100 % calibration error is a wrong sensor, not a tolerance
MAX_PERSIST_CYCLES = 20000  # one second at the fastest loop rate (the per-rate check is in sepa.config)
MIN_SENSOR_GAIN = 1e-4  # |rad/V| or rad/s per V
MAX_POT_RAD_PER_V = 10.0  # rad/V: a 30-turn potentiometer over ±10 V
MAX_TACH_RAD_S_PER_V = 1000.0  # rad/s per V
MAX_POT_CENTER_RAD = 100.0  # rad
MIN_CUTOFF_HZ = 0.1  # Hz: a slower "filter" holds a stale speed for seconds


class TachCheckParams(BaseModel):
    """Tachometer-versus-potentiometer cross-check (config ``[signals.tach_check]``)."""

    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)

    enabled: bool = Field(True, description="run the cross-check (open_tach, tach_mismatch faults)")
    min_pot_speed_rad_s: float = Field(
        0.5,
        gt=0,
        le=MAX_CHECK_SPEED_RAD_S,
        description=f"speed (differentiated pot, or tach) above which the two must agree, rad/s, ≤ {MAX_CHECK_SPEED_RAD_S:g} "
        "(a threshold above every speed limit would never check)",
    )
    open_tach_max_rad_s: float = Field(
        0.15,
        ge=0,
        le=MAX_CHECK_SPEED_RAD_S,
        description="a tach reading at or below this while the pot moves counts as open, rad/s (< min_pot_speed_rad_s)",
    )
    max_disagreement_rad_s: float = Field(
        0.5,
        gt=0,
        le=MAX_CHECK_SPEED_RAD_S,
        description=f"allowed |pot_speed − tach|, absolute part, rad/s, ≤ {MAX_CHECK_SPEED_RAD_S:g}",
    )
    max_disagreement_ratio: float = Field(
        0.2,
        ge=0,
        le=MAX_DISAGREEMENT_RATIO,
        description=f"allowed |pot_speed − tach|, part proportional to |pot_speed| (calibration error), 1, "
        f"0…{MAX_DISAGREEMENT_RATIO:g}",
    )
    persist_cycles: int = Field(
        20,
        ge=1,
        le=MAX_PERSIST_CYCLES,
        description="consecutive disagreeing cycles before it is a fault (at most one second of cycles, "
        "checked against loop.rate_hz)",
    )

    @model_validator(mode="after")
    def _open_below_min(self) -> "TachCheckParams":
        if self.open_tach_max_rad_s >= self.min_pot_speed_rad_s:
            raise ValueError(
                f"signals.tach_check.open_tach_max_rad_s ({self.open_tach_max_rad_s}) must be below "
                f"min_pot_speed_rad_s ({self.min_pot_speed_rad_s})"
            )
        return self


class SignalParams(BaseModel):
    """Sensor calibration, channel map, filters and plausibility limits (config ``[signals]``).

    Defaults are the source's uncalibrated rig values (docs/domain/rig.md#sensors, docs/domain/rig.md#daq-card).
    """

    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)

    pot_rad_per_v: Pair = Field((0.2967, 0.2967), description="potentiometer gain per joint, rad/V (sign = direction)")
    pot_center_rad: Pair = Field((math.pi / 2, math.pi), description="joint angle at 0 V per joint, rad")
    tach_rad_s_per_v: Pair = Field((7.48, 7.48), description="tachometer gain per joint, rad/s per V (> 0)")
    tach_sign: tuple[Literal[1, -1], Literal[1, -1]] = Field(
        (1, 1), description="tachometer polarity per joint: −1 for a tach wired the other way"
    )
    pot_channels: tuple[int, int] = Field(
        (0, 1), description="analog input index of potentiometer 1, 2 (an input of the backend, checked by sepa.config)"
    )
    tach_channels: tuple[int, int] = Field((2, 3), description="analog input index of tachometer 1, 2 (likewise)")

    tach_filter_order: int = Field(1, ge=1, le=8, description="Butterworth order of the tachometer low-pass")
    tach_cutoff_hz: float = Field(
        50.0, ge=MIN_CUTOFF_HZ, description=f"tachometer low-pass cut-off (−3 dB), Hz; {MIN_CUTOFF_HZ:g} Hz … < rate/2"
    )
    position_filter_order: int = Field(1, ge=1, le=8, description="Butterworth order of the optional position low-pass")
    position_cutoff_hz: float | None = Field(
        None,
        ge=MIN_CUTOFF_HZ,
        description=f"position low-pass cut-off, Hz, {MIN_CUTOFF_HZ:g} Hz … < rate/2; None = no position filter",
    )
    pot_speed_filter_order: int = Field(
        1, ge=1, le=8, description="Butterworth order of the differentiated-pot low-pass"
    )
    pot_speed_cutoff_hz: float = Field(
        10.0,
        ge=MIN_CUTOFF_HZ,
        description="cut-off of the differentiated-pot speed (and of the tach copy it is checked "
        f"against), Hz, {MIN_CUTOFF_HZ:g} Hz … < rate/2",
    )

    rail_v: float = Field(
        9.95,
        gt=0,
        le=CARD_RANGE_V,
        description=f"|V| at or above this is the rail: open wiper (pot) or clipped tach, V (≤ {CARD_RANGE_V:g})",
    )
    max_abs_v: float = Field(
        10.0,
        gt=0,
        le=CARD_RANGE_V,
        description=f"|V| above this is out of the card's range (driver/scaling fault), V (≤ the ±{CARD_RANGE_V:g} V "
        "range: a larger value could never trip)",
    )
    stale_cycles: int = Field(
        3,
        ge=1,
        le=MAX_PERSIST_CYCLES,
        description="consecutive repeated samples that make the input stale (at most one second of cycles, "
        "checked against loop.rate_hz)",
    )
    stale_source: Literal["auto", "counter", "volts"] = Field(
        "auto", description="repeat detection: sample counter, identical volts, or auto (counter once seen advancing)"
    )
    tach_check: TachCheckParams = Field(default_factory=TachCheckParams)

    @model_validator(mode="after")
    def _consistent(self) -> "SignalParams":
        for j in range(2):
            if not MIN_SENSOR_GAIN <= abs(self.pot_rad_per_v[j]) <= MAX_POT_RAD_PER_V:
                raise ValueError(
                    f"signals.pot_rad_per_v[{j}] = {self.pot_rad_per_v[j]} rad/V: |gain| must be within "
                    f"{MIN_SENSOR_GAIN:g}…{MAX_POT_RAD_PER_V:g} rad/V (sign = direction)"
                )
            if not MIN_SENSOR_GAIN <= self.tach_rad_s_per_v[j] <= MAX_TACH_RAD_S_PER_V:
                raise ValueError(
                    f"signals.tach_rad_s_per_v[{j}] = {self.tach_rad_s_per_v[j]} rad/s per V must be within "
                    f"{MIN_SENSOR_GAIN:g}…{MAX_TACH_RAD_S_PER_V:g} (polarity goes in tach_sign)"
                )
            if not abs(self.pot_center_rad[j]) <= MAX_POT_CENTER_RAD:
                raise ValueError(
                    f"signals.pot_center_rad[{j}] = {self.pot_center_rad[j]} rad is beyond ±{MAX_POT_CENTER_RAD:g} rad"
                )
            if self.pot_rad_per_v[j] == 0.0 or not math.isfinite(self.pot_rad_per_v[j]):
                raise ValueError(
                    f"signals.pot_rad_per_v[{j}] must be a finite non-zero gain, got {self.pot_rad_per_v[j]}"
                )
            if not self.tach_rad_s_per_v[j] > 0.0 or not math.isfinite(self.tach_rad_s_per_v[j]):
                raise ValueError(
                    f"signals.tach_rad_s_per_v[{j}] must be a finite positive gain (polarity goes in tach_sign), "
                    f"got {self.tach_rad_s_per_v[j]}"
                )
        chans = list(self.pot_channels) + list(self.tach_channels)
        if min(chans) < 0:
            raise ValueError(f"signals.pot_channels/tach_channels must be input indices ≥ 0, got {chans}")
        if len(set(chans)) != 4:
            raise ValueError(
                f"signals.pot_channels {list(self.pot_channels)} and tach_channels {list(self.tach_channels)} "
                "must name four different inputs"
            )
        if self.rail_v > self.max_abs_v:
            raise ValueError(f"signals.rail_v ({self.rail_v} V) must not exceed signals.max_abs_v ({self.max_abs_v} V)")
        return self


class ButterworthLowpass:
    """One channel of a digital Butterworth low-pass, stepped one sample at a time.

    Designed with :func:`sepa.filter_design.butter` (what ``scipy.signal.butter(order, cutoff_hz,
    fs=rate_hz, output="sos")`` gives, to 1e-12);
    :meth:`step` runs the second-order sections in transposed direct form II with plain floats
    (identical to ``scipy.signal.sosfilt``). :meth:`reset` puts the state at the steady state
    for a constant input (``sosfilt_zi(sos) · x0``), so a constant input passes unchanged from
    the first sample. ``key`` names the configuration key in error messages.
    """

    __slots__ = ("order", "cutoff_hz", "rate_hz", "sos", "_coef", "_zi_unit", "_state")

    def __init__(self, order: int, cutoff_hz: float, rate_hz: float, key: str = "cutoff_hz"):
        from sepa.filter_design import butter, sosfilt_zi  # scipy.signal.butter's algorithm, without scipy

        if not rate_hz > 0 or not math.isfinite(rate_hz):
            raise UsageError(f"sample rate must be a positive number of Hz, got {rate_hz}")
        if not cutoff_hz > 0 or not math.isfinite(cutoff_hz):
            raise UsageError(f"{key} must be a positive number of Hz, got {cutoff_hz}")
        nyquist = rate_hz / 2.0
        if cutoff_hz >= nyquist:
            raise UsageError(
                f"{key} = {cutoff_hz:g} Hz is at or above half the sample rate ({rate_hz:g} Hz / 2 = "
                f"{nyquist:g} Hz): no discrete low-pass exists there; choose a cut-off below {nyquist:g} Hz "
                "or run the loop faster"
            )
        if int(order) != order or not 1 <= order <= 8:
            raise UsageError(f"filter order for {key} must be an integer 1…8, got {order}")
        self.order = int(order)
        self.cutoff_hz = float(cutoff_hz)
        self.rate_hz = float(rate_hz)
        self.sos = butter(self.order, self.cutoff_hz, btype="low", output="sos", fs=self.rate_hz)
        # (b0, b1, b2, a1, a2) per section; scipy normalises a0 to 1.
        self._coef = [tuple(float(v) for v in (s[0], s[1], s[2], s[4], s[5])) for s in self.sos]
        self._zi_unit = [float(v) for v in sosfilt_zi(self.sos).ravel()]
        self._state = [0.0] * (2 * len(self._coef))

    def reset(self, x0: float) -> None:
        """Set the state to the steady state of a constant input ``x0``."""
        zi = self._zi_unit
        s = self._state
        for i in range(len(s)):
            s[i] = zi[i] * x0

    def step(self, x: float) -> float:
        """Filter one sample; returns the output sample."""
        s = self._state
        coef = self._coef
        if len(coef) == 1:  # order 1 or 2: one section, no loop
            b0, b1, b2, a1, a2 = coef[0]
            y = b0 * x + s[0]
            s[0] = b1 * x - a1 * y + s[1]
            s[1] = b2 * x - a2 * y
            return y
        i = 0
        for b0, b1, b2, a1, a2 in coef:
            y = b0 * x + s[i]
            s[i] = b1 * x - a1 * y + s[i + 1]
            s[i + 1] = b2 * x - a2 * y
            x = y
            i += 2
        return x

    def state(self) -> np.ndarray:
        """The filter state in ``sosfilt``'s ``zi`` layout, shape (n_sections, 2)."""
        return np.array(self._state).reshape(-1, 2)


# --- one cycle's result -------------------------------------------------------------------------
@dataclass(frozen=True, slots=True)
class SensorFault:
    """One implausible reading of one cycle.

    kind: "nan_input", "out_of_range", "stale", "open_wiper", "open_tach" or "tach_mismatch";
    joint: 1 or 2 for the joint-specific kinds, else None; detail: what was read.
    """

    kind: str
    joint: int | None
    detail: str

    @property
    def name(self) -> str:
        """The :data:`FAULT_BITS` name ("open_wiper_1", "stale", ...)."""
        return self.kind if self.joint is None else f"{self.kind}_{self.joint}"

    def describe(self) -> str:
        return f"{self.name}: {self.detail}"


class Signals:
    """The conditioned sensor signals of one cycle (a new object every cycle).

    t_s: the sample's timestamp, s.  q_raw: calibrated pot angles, unfiltered, rad.  qd_raw:
    calibrated tach speeds, unfiltered, rad/s.  q: angles for the controller (position-filtered, or
    q_raw), rad.  qd: Butterworth-filtered tach speeds, rad/s.  pot_speed: differentiated, filtered
    pot angle, rad/s.  faults: this cycle's :class:`SensorFault` objects (the empty tuple when every
    reading is plausible).  fault_mask: the same as a bit mask (:data:`FAULT_BITS`), 0 when
    plausible.

    ``q``, ``qd``, ``q_raw``, ``qd_raw`` and ``pot_speed`` are numpy arrays of 2 built when read (a
    new array each time: the per-cycle path reads none of them); the ``*_f`` attributes hold every
    vector as a tuple of 2 floats, for the per-cycle path.
    """

    __slots__ = ("t_s", "q_raw_f", "qd_raw_f", "q_f", "qd_f", "pot_speed_f", "faults", "fault_mask")

    def __init__(
        self,
        t_s: float,
        q_raw_f: tuple[float, float],
        qd_raw_f: tuple[float, float],
        q_f: tuple[float, float],
        qd_f: tuple[float, float],
        pot_speed_f: tuple[float, float],
        faults: tuple[SensorFault, ...],
        fault_mask: int,
    ):
        self.t_s = t_s
        self.q_raw_f = q_raw_f
        self.qd_raw_f = qd_raw_f
        self.q_f = q_f
        self.qd_f = qd_f
        self.pot_speed_f = pot_speed_f
        self.faults = faults
        self.fault_mask = fault_mask

    @property
    def q(self) -> np.ndarray:
        return np.array(self.q_f)

    @property
    def qd(self) -> np.ndarray:
        return np.array(self.qd_f)

    @property
    def q_raw(self) -> np.ndarray:
        return np.array(self.q_raw_f)

    @property
    def qd_raw(self) -> np.ndarray:
        return np.array(self.qd_raw_f)

    @property
    def pot_speed(self) -> np.ndarray:
        return np.array(self.pot_speed_f)

    @property
    def fault_names(self) -> list[str]:
        return fault_names(self.fault_mask)

    @property
    def ok(self) -> bool:
        return self.fault_mask == 0

    def __repr__(self) -> str:
        return (
            f"Signals(t_s={self.t_s!r}, q_raw={self.q_raw_f!r}, qd_raw={self.qd_raw_f!r}, q={self.q_f!r}, "
            f"qd={self.qd_f!r}, pot_speed={self.pot_speed_f!r}, faults={self.faults!r}, fault_mask={self.fault_mask!r})"
        )


# --- the conditioner ----------------------------------------------------------------------------
class SignalConditioner:
    """Per-cycle sensor conditioning for one loop at ``rate_hz`` (see the module docstring).

    ``process(t_s, volts, sample_counter)`` once per cycle; ``reset(volts)`` to restart the
    filters from a sample (the first ``process`` does so by itself). Raises
    :class:`~sepa.errors.UsageError` at construction for a cut-off at or above rate/2.
    """

    def __init__(self, params: SignalParams, rate_hz: float):
        if not rate_hz > 0 or not math.isfinite(rate_hz):
            raise UsageError(f"loop rate must be a positive number of Hz, got {rate_hz}")
        self.params = params
        self.rate_hz = float(rate_hz)
        self.dt_s = 1.0 / self.rate_hz
        p = params
        self._tach_f = [
            ButterworthLowpass(p.tach_filter_order, p.tach_cutoff_hz, rate_hz, "signals.tach_cutoff_hz")
            for _ in range(2)
        ]
        self._pos_f = None
        if p.position_cutoff_hz is not None:
            self._pos_f = [
                ButterworthLowpass(p.position_filter_order, p.position_cutoff_hz, rate_hz, "signals.position_cutoff_hz")
                for _ in range(2)
            ]
        self._ps_f = [
            ButterworthLowpass(p.pot_speed_filter_order, p.pot_speed_cutoff_hz, rate_hz, "signals.pot_speed_cutoff_hz")
            for _ in range(4)
        ]
        # Every filter a single second-order section (order 1 or 2, the configured defaults): process()
        # runs the section's recursion inline on these (state list, coefficients) pairs instead of
        # calling ButterworthLowpass.step; the state lists are the filters' own (reset() writes them).
        filters = self._tach_f + self._ps_f + (self._pos_f or [])
        self._inline = all(len(f._coef) == 1 for f in filters)
        self._tach_sc = [(f._state, f._coef[0]) for f in self._tach_f]
        self._ps_sc = [(f._state, f._coef[0]) for f in self._ps_f]
        self._pos_sc = None if self._pos_f is None else [(f._state, f._coef[0]) for f in self._pos_f]
        # calibration constants as plain floats
        self._pc = p.pot_channels
        self._tc = p.tach_channels
        self._n_needed = max(p.pot_channels + p.tach_channels) + 1
        self._pg = tuple(float(g) for g in p.pot_rad_per_v)
        self._p0 = tuple(float(c) for c in p.pot_center_rad)
        self._tg = tuple(float(s) * float(g) for s, g in zip(p.tach_sign, p.tach_rad_s_per_v))
        self._rail = float(p.rail_v)
        self._vmax = float(p.max_abs_v)
        tc = p.tach_check
        self._check = bool(tc.enabled)
        self._min_speed = float(tc.min_pot_speed_rad_s)
        self._open_max = float(tc.open_tach_max_rad_s)
        self._dis_abs = float(tc.max_disagreement_rad_s)
        self._dis_ratio = float(tc.max_disagreement_ratio)
        self._persist = int(tc.persist_cycles)
        self._stale_k = int(p.stale_cycles)
        self._stale_source = p.stale_source
        self._clear_state()

    # --- state ----------------------------------------------------------------------------------
    def _clear_state(self) -> None:
        self._primed_pot = [False, False]
        self._primed_tach = [False, False]
        self._last_q = [0.0, 0.0]  # last valid q_raw per joint, rad
        self._last_q_t = [0.0, 0.0]  # its timestamp, s
        self._last_tach = [0.0, 0.0]  # last median-filtered tach per joint, rad/s
        self._hist_q = [[0.0, 0.0], [0.0, 0.0]]  # two previous valid q_raw per joint (median of 3)
        self._hist_qt = [[0.0, 0.0], [0.0, 0.0]]  # their timestamps, s
        self._hist_w = [[0.0, 0.0], [0.0, 0.0]]  # two previous valid qd_raw per joint
        self._out_q = [0.0, 0.0]
        self._out_qd = [0.0, 0.0]
        self._out_ps = [0.0, 0.0]
        self._out_ps_in = [0.0, 0.0]  # the last unfiltered pot speed, rad/s
        self._out_tc = [0.0, 0.0]  # tach through the pot-speed filter (cross-check)
        self._open_run = [0, 0]
        self._mism_run = [0, 0]
        self._have_last = False
        self._last_counter = 0
        self._counter_seen = False
        self._last_v = (math.nan,) * 4
        self._repeat_run = 0

    def check_inputs(self, n_analog_inputs: int) -> None:
        """Refuse a channel map that needs more analog inputs than the driver has (startup check)."""
        if n_analog_inputs < self._n_needed:
            p = self.params
            raise UsageError(
                f"signals.pot_channels {list(p.pot_channels)} / signals.tach_channels {list(p.tach_channels)} "
                f"need analog input {self._n_needed - 1}, but the driver has only {n_analog_inputs} inputs"
            )

    def reset(self, volts: np.ndarray) -> None:
        """Re-initialise every filter from one sample (its steady state) and clear all counters.

        Channels that are invalid in this sample (NaN, out of range, at the rail) are
        initialised from their first valid sample instead.
        """
        self._clear_state()
        v = np.asarray(volts, dtype=float)
        self._need(len(v))
        for j in range(2):
            vp = float(v[self._pc[j]])
            if math.isfinite(vp) and abs(vp) < self._rail:
                self._prime_pot(j, self._p0[j] + self._pg[j] * vp, math.nan)
            vt = float(v[self._tc[j]])
            if math.isfinite(vt) and abs(vt) < self._rail:
                self._prime_tach(j, self._tg[j] * vt)

    def current(self) -> tuple[np.ndarray, np.ndarray]:
        """Conditioned angles (rad) and speeds (rad/s) as of the last reset() or process()."""
        return np.array(self._out_q, dtype=float), np.array(self._out_qd, dtype=float)

    def _need(self, n: int) -> None:
        if n < self._n_needed:
            self.check_inputs(n)

    def _prime_pot(self, j: int, q: float, t_s: float) -> None:
        if self._pos_f is not None:
            self._pos_f[j].reset(q)
        self._out_q[j] = q
        self._last_q[j] = q
        self._hist_q[j][0] = self._hist_q[j][1] = q
        self._hist_qt[j][0] = self._hist_qt[j][1] = t_s
        self._last_q_t[j] = t_s
        # the pot-speed filter starts at the best speed estimate there is: the tach, if valid
        ps = self._last_tach[j] if self._primed_tach[j] else 0.0
        self._ps_f[j].reset(ps)
        self._out_ps[j] = ps
        self._out_ps_in[j] = ps
        self._primed_pot[j] = True

    def _prime_tach(self, j: int, w: float) -> None:
        self._tach_f[j].reset(w)
        self._ps_f[2 + j].reset(w)
        self._out_qd[j] = w
        self._out_tc[j] = w
        self._last_tach[j] = w
        self._hist_w[j][0] = self._hist_w[j][1] = w
        self._primed_tach[j] = True
        if self._primed_pot[j] and not self._have_last:  # pot primed first in this reset: align its speed
            self._ps_f[j].reset(w)
            self._out_ps[j] = w

    # --- per cycle --------------------------------------------------------------------------------
    def process(self, t_s: float, volts: np.ndarray, sample_counter: int = 0) -> Signals:
        """Condition one cycle's sample. ``volts``: analog inputs, V; ``sample_counter``: the
        driver's sample counter (0 when it supplies none). Returns a new :class:`Signals`."""
        vl = volts.tolist() if isinstance(volts, np.ndarray) else list(volts)
        if len(vl) < self._n_needed:
            self.check_inputs(len(vl))
        pc, tc = self._pc, self._tc
        vp0, vp1, vt0, vt1 = vl[pc[0]], vl[pc[1]], vl[tc[0]], vl[tc[1]]
        t_s = float(t_s)
        faults = 0
        rail, vmax = self._rail, self._vmax

        # --- stale: repeated sample -----------------------------------------------------------
        repeated = False
        if self._have_last:
            if self._stale_source == "counter" or (self._stale_source == "auto" and self._counter_seen):
                repeated = sample_counter == self._last_counter
            else:
                lv = self._last_v
                repeated = vp0 == lv[0] and vp1 == lv[1] and vt0 == lv[2] and vt1 == lv[3]
            if sample_counter != self._last_counter:
                self._counter_seen = True
        self._last_counter = sample_counter
        self._last_v = (vp0, vp1, vt0, vt1)
        self._repeat_run = self._repeat_run + 1 if repeated else 0
        stale = self._repeat_run >= self._stale_k
        if stale:
            faults |= FAULT_STALE

        q_raw = [0.0, 0.0]
        qd_raw = [0.0, 0.0]
        pot_ok = [False, False]
        tach_ok = [False, False]
        isfinite = math.isfinite
        p0, pg, tg = self._p0, self._pg, self._tg
        primed_pot, primed_tach = self._primed_pot, self._primed_tach
        out_q, out_qd, out_ps, out_ps_in, out_tc = (
            self._out_q,
            self._out_qd,
            self._out_ps,
            self._out_ps_in,
            self._out_tc,
        )
        last_q, last_q_t, last_tach = self._last_q, self._last_q_t, self._last_tach
        hist_q, hist_qt, hist_w = self._hist_q, self._hist_qt, self._hist_w
        pos_f, ps_f, tach_f = self._pos_f, self._ps_f, self._tach_f
        inline, pos_sc, ps_sc, tach_sc = self._inline, self._pos_sc, self._ps_sc, self._tach_sc
        dt_nom = self.dt_s
        for j in (0, 1):
            vp, vt = (vp0, vt0) if j == 0 else (vp1, vt1)
            # potentiometer
            q = p0[j] + pg[j] * vp
            q_raw[j] = q
            if not isfinite(vp):
                faults |= FAULT_NAN_INPUT
            elif abs(vp) > vmax:
                faults |= FAULT_OUT_OF_RANGE
            elif abs(vp) >= rail:
                faults |= FAULT_OPEN_WIPER[j]
            else:
                pot_ok[j] = True
                if not primed_pot[j]:
                    self._prime_pot(j, q, t_s)
                else:
                    if pos_sc is None:
                        out_q[j] = q
                    elif inline:  # ButterworthLowpass.step, one section
                        st, (b0, b1, b2, a1, a2) = pos_sc[j]
                        y = b0 * q + st[0]
                        st[0] = b1 * q - a1 * y + st[1]
                        st[1] = b2 * q - a2 * y
                        out_q[j] = y
                    else:
                        out_q[j] = pos_f[j].step(q)  # type: ignore[index]
                    h, ht = hist_q[j], hist_qt[j]
                    # the median, and the time of the sample it is: the speed is the change between two
                    # samples over the time between *those* samples (a late cycle is not a fast joint)
                    ha, hb = h  # the median of (ha, hb, q) and its sample's time; the middle one on ties
                    if (ha <= hb <= q) or (q <= hb <= ha):
                        m, mt = hb, ht[1]
                    elif (hb <= ha <= q) or (q <= ha <= hb):
                        m, mt = ha, ht[0]
                    else:
                        m, mt = q, t_s
                    h[0], ht[0] = hb, ht[1]
                    h[1], ht[1] = q, t_s
                    dt = mt - last_q_t[j]
                    if dt != dt:  # NaN: the first difference after a reset without a time
                        dt = dt_nom
                    if dt >= 0.25 * dt_nom:
                        x = out_ps_in[j] = (m - last_q[j]) / dt
                        last_q[j] = m
                        last_q_t[j] = mt
                    else:  # two samples too close to difference: hold the speed, span the next interval
                        x = out_ps_in[j]
                    if inline:
                        st, (b0, b1, b2, a1, a2) = ps_sc[j]
                        y = b0 * x + st[0]
                        st[0] = b1 * x - a1 * y + st[1]
                        st[1] = b2 * x - a2 * y
                        out_ps[j] = y
                    else:
                        out_ps[j] = ps_f[j].step(x)
            # tachometer
            w = tg[j] * vt
            qd_raw[j] = w
            if not isfinite(vt):
                faults |= FAULT_NAN_INPUT
            elif abs(vt) > vmax or abs(vt) >= rail:
                faults |= FAULT_OUT_OF_RANGE
            else:
                tach_ok[j] = True
                if not primed_tach[j]:
                    self._prime_tach(j, w)
                else:
                    h = hist_w[j]
                    a, b = h  # m: the median of (a, b, w), a single-sample glitch filter
                    h[0] = b
                    h[1] = w
                    if a > b:
                        a, b = b, a
                    m = a if w <= a else (b if w >= b else w)
                    x = 0.5 * (m + last_tach[j])
                    last_tach[j] = m
                    if inline:
                        st, (b0, b1, b2, a1, a2) = tach_sc[j]
                        y = b0 * w + st[0]
                        st[0] = b1 * w - a1 * y + st[1]
                        st[1] = b2 * w - a2 * y
                        out_qd[j] = y
                        st, (b0, b1, b2, a1, a2) = ps_sc[2 + j]
                        y = b0 * x + st[0]
                        st[0] = b1 * x - a1 * y + st[1]
                        st[1] = b2 * x - a2 * y
                        out_tc[j] = y
                    else:
                        out_qd[j] = tach_f[j].step(w)
                        out_tc[j] = ps_f[2 + j].step(x)

        # --- tach cross-check -------------------------------------------------------------------
        if self._check and not stale:
            min_speed, open_max, persist = self._min_speed, self._open_max, self._persist
            dis_abs, dis_ratio = self._dis_abs, self._dis_ratio
            open_run, mism_run = self._open_run, self._mism_run
            for j in (0, 1):
                if not (pot_ok[j] and tach_ok[j]):
                    continue  # counters held
                ps = out_ps[j]
                tw = out_tc[j]
                aps = abs(ps)
                if aps > min_speed and abs(tw) <= open_max:
                    open_run[j] += 1
                    mism_run[j] = 0
                elif (aps > min_speed or abs(tw) > min_speed) and abs(ps - tw) > dis_abs + dis_ratio * aps:
                    mism_run[j] += 1
                    open_run[j] = 0
                else:
                    open_run[j] = 0
                    mism_run[j] = 0
                if open_run[j] >= persist:
                    faults |= FAULT_OPEN_TACH[j]
                if mism_run[j] >= persist:
                    faults |= FAULT_TACH_MISMATCH[j]
        self._have_last = True

        return Signals(
            t_s,
            (q_raw[0], q_raw[1]),
            (qd_raw[0], qd_raw[1]),
            (out_q[0], out_q[1]),
            (out_qd[0], out_qd[1]),
            (out_ps[0], out_ps[1]),
            self._describe(faults, (vp0, vp1), (vt0, vt1)) if faults else (),
            faults,
        )

    def _describe(self, mask: int, vp: tuple, vt: tuple) -> tuple[SensorFault, ...]:
        """The fault objects of a faulty cycle (only built when something is wrong)."""
        p = self.params
        out = []
        chans = [("potentiometer", j, p.pot_channels[j], vp[j]) for j in range(2)] + [
            ("tachometer", j, p.tach_channels[j], vt[j]) for j in range(2)
        ]
        if mask & FAULT_NAN_INPUT:
            bad = [f"{what} {j + 1} (AI{ch}) = {v}" for what, j, ch, v in chans if not math.isfinite(v)]
            out.append(SensorFault("nan_input", None, "non-finite reading: " + ", ".join(bad)))
        if mask & FAULT_OUT_OF_RANGE:
            bad = [
                f"{what} {j + 1} (AI{ch}) = {v:.3f} V"
                for what, j, ch, v in chans
                if math.isfinite(v) and (abs(v) > self._vmax or (what == "tachometer" and abs(v) >= self._rail))
            ]
            out.append(
                SensorFault(
                    "out_of_range",
                    None,
                    ", ".join(bad)
                    + f" (card range ±{self._vmax:g} V; a tachometer at the ±{self._rail:g} V rail is clipped)",
                )
            )
        if mask & FAULT_STALE:
            how = (
                "sample counter"
                if (self._stale_source == "counter" or (self._stale_source == "auto" and self._counter_seen))
                else "identical volts"
            )
            out.append(
                SensorFault(
                    "stale",
                    None,
                    f"the input repeated for {self._repeat_run} cycles ({how}; signals.stale_cycles = {self._stale_k})",
                )
            )
        for j in range(2):
            if mask & FAULT_OPEN_WIPER[j]:
                out.append(
                    SensorFault(
                        "open_wiper",
                        j + 1,
                        f"potentiometer {j + 1} (AI{p.pot_channels[j]}) reads "
                        f"{vp[j]:.3f} V, at the rail (|V| ≥ {self._rail:g} V): "
                        "open wiper or broken wire",
                    )
                )
            if mask & FAULT_OPEN_TACH[j]:
                out.append(
                    SensorFault(
                        "open_tach",
                        j + 1,
                        f"tachometer {j + 1} (AI{p.tach_channels[j]}) reads "
                        f"{self._out_tc[j]:.3f} rad/s while the potentiometer says "
                        f"{self._out_ps[j]:.3f} rad/s, for {self._open_run[j]} cycles",
                    )
                )
            if mask & FAULT_TACH_MISMATCH[j]:
                out.append(
                    SensorFault(
                        "tach_mismatch",
                        j + 1,
                        f"tachometer {j + 1} says {self._out_tc[j]:.3f} rad/s, "
                        f"the potentiometer {self._out_ps[j]:.3f} rad/s, for "
                        f"{self._mism_run[j]} cycles",
                    )
                )
        return tuple(out)
