"""Analogue stages of the simulated rig that act in continuous time, ahead of the card's A/D.

``AnalogLowPass``: a first-order RC low-pass, ``τ·dy/dt = u − y`` with ``τ = 1/(2π·f_c)``, the
kind of filter the source put on its tachometers (50 Hz in the robust-control work) *before*
sampling. Because it is analogue it has no Nyquist limit: at 100 Hz sampling a 50 Hz cut-off is
a valid filter, unlike a digital one (the daemon refuses a digital cut-off at or above rate/2).

It is advanced with the plant's integrator substeps (``Plant.observers``), the input taken as
varying linearly over each substep (first-order hold), which the exact solution handles:

    y(h) = u1 − s·τ + (y0 − u0 + s·τ)·e^(−h/τ),   s = (u1 − u0)/h

so the filter's own discretisation adds no error beyond the substep's linear interpolation of the
sensor signal (the plant's substep is ≤ 0.25 ms, against τ = 3.2 ms at 50 Hz).

Units: volts in and out, hertz, seconds.
"""

from __future__ import annotations

import math


class AnalogLowPass:
    """One first-order analogue low-pass channel (unity DC gain). ``cutoff_hz`` > 0."""

    def __init__(self, cutoff_hz: float):
        if not (math.isfinite(cutoff_hz) and cutoff_hz > 0.0):
            raise ValueError(f"analogue filter cut-off must be a positive finite frequency, got {cutoff_hz!r} Hz")
        self.cutoff_hz = float(cutoff_hz)
        self.tau_s = 1.0 / (2.0 * math.pi * self.cutoff_hz)
        self.y = 0.0  # output, V
        self._u = 0.0  # input at the end of the last step, V
        self._h = -1.0  # step of the cached decay factor, s
        self._a = 0.0

    def reset(self, u_volts: float) -> None:
        """Settle at a constant input (the steady state: output = input)."""
        self.y = self._u = float(u_volts)

    def advance(self, h_s: float, u_volts: float) -> float:
        """Advance h_s seconds with the input moving linearly to ``u_volts``; returns the output, V."""
        if h_s <= 0.0:
            self._u = u_volts
            return self.y
        if h_s != self._h:
            self._h = h_s
            self._a = math.exp(-h_s / self.tau_s)
        s_tau = (u_volts - self._u) / h_s * self.tau_s
        self.y = u_volts - s_tau + (self.y - self._u + s_tau) * self._a
        self._u = u_volts
        return self.y
