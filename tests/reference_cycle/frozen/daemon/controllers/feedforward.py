"""docs/domain/control-laws.md#feed-forward: feed-forward (inverse model outside the loop) plus independent-joint PID.

    τ = τ_model(θd, θ̇d, θ̈d) + Kp e + Kv ė + Ki ∫e dt
    τ_model = M̂(θd) θ̈d + V̂(θd, θ̇d) + Ĝ(θd) + F̂(θ̇d)

τ_model depends only on the reference.  :meth:`FeedforwardController.prepare` tabulates it at the
cycle times t0 + k/rate (k = 0 … n−1) before motion; ``update`` reads the table when the
reference time ``reference.t_s`` falls on a table cycle (within 1e-6 of a period) and otherwise
— off the grid, before t0 or beyond the table — computes τ_model online from ``reference``, with
the same function, so both paths give the same numbers.  τ_model is in N·m here (the source's was
in command volts): only the feedback gains ever need a volts conversion (units.py).

F̂ takes the reference speed θ̇d (noise-free) with the smooth sign of ``friction_sign_band_rad_s``.
"""

from __future__ import annotations

import math
from array import array

import numpy as np

from .base import ControllerError, Integral, IntegralTorqueLaw, ModelTerms
from .params import FeedforwardParams

#: A reference time within this fraction of a period of a table cycle uses the table.
TABLE_TIME_TOLERANCE_CYCLES = 1e-6


class FeedforwardController(IntegralTorqueLaw):
    name = "feedforward"
    params_type = FeedforwardParams
    requires_model = True

    def __init__(self, params, model, rate_hz):
        super().__init__(params, model, rate_hz)
        p: FeedforwardParams = self.params
        self._terms = ModelTerms(
            self.model, friction=p.include_friction, friction_band_rad_s=p.friction_sign_band_rad_s
        )
        self._kp1, self._kp2 = p.kp
        self._kv1, self._kv2 = p.kv
        self._integral = Integral(p.ki, p.integral_limit_nm, p.anti_windup)
        self._table = array("d")
        self._table_n = 0
        self._table_t0 = 0.0
        self._table_rate = 1.0
        self._table_hits = 0
        self._online = 0

    # --- τ_model --------------------------------------------------------------------------------
    def tau_model(self, q, qd, qdd) -> tuple[float, float]:
        """τ_model(θd, θ̇d, θ̈d), N·m, from pairs of floats (rad, rad/s, rad/s²)."""
        r1, r2 = q
        v1, v2 = qd
        a1, a2 = qdd
        return self._terms.inverse_dynamics(r1, r2, v1, v2, a1, a2, v1, v2)

    def prepare(self, trajectory_sample, t0_s, duration_s, rate_hz):
        """Tabulate τ_model at t0_s + k/rate_hz for k = 0 … floor(duration_s·rate_hz) (at most
        ``max_table_cycles`` entries; later cycles are computed online)."""
        for what, v in (("t0_s", t0_s), ("duration_s", duration_s), ("rate_hz", rate_hz)):
            if not (isinstance(v, (int, float)) and math.isfinite(v)):
                raise ControllerError(f"feedforward.prepare: {what} must be a finite number, got {v!r}")
        if duration_s < 0 or rate_hz <= 0:
            raise ControllerError(
                f"feedforward.prepare: needs duration_s ≥ 0 and rate_hz > 0, got {duration_s!r}, {rate_hz!r}"
            )
        n = min(int(math.floor(duration_s * rate_hz + 1e-9)) + 1, self.params.max_table_cycles)
        table = array("d", bytes(16 * n))
        for k in range(n):
            t = t0_s + k / rate_hz
            q, qd, qdd = trajectory_sample(t)
            q, qd, qdd = np.asarray(q, float), np.asarray(qd, float), np.asarray(qdd, float)
            if q.shape != (2,) or qd.shape != (2,) or qdd.shape != (2,):
                raise ControllerError(f"feedforward.prepare: the trajectory sample at t = {t:g} s is not 3 arrays of 2")
            t1, t2 = self.tau_model(q.tolist(), qd.tolist(), qdd.tolist())
            if not (math.isfinite(t1) and math.isfinite(t2)):
                raise ControllerError(f"feedforward.prepare: τ_model is not finite at t = {t:g} s")
            table[2 * k] = t1
            table[2 * k + 1] = t2
        self._table = table
        self._table_n = n
        self._table_t0 = float(t0_s)
        self._table_rate = float(rate_hz)

    def forget_reference(self) -> None:
        self._table_n = 0  # the model term is computed online from here on

    def _model_term(self, reference) -> tuple[float, float]:
        x = (reference.t_s - self._table_t0) * self._table_rate
        k = int(x + 0.5) if x > -0.5 else -1
        if 0 <= k < self._table_n and abs(x - k) <= TABLE_TIME_TOLERANCE_CYCLES:
            self._table_hits += 1
            tab = self._table
            return tab[2 * k], tab[2 * k + 1]
        self._online += 1
        return self.tau_model(reference.q.tolist(), reference.qd.tolist(), reference.qdd.tolist())

    # --- law --------------------------------------------------------------------------------------
    def _static(self, state, reference):
        q1, q2 = state.q.tolist()
        w1, w2 = state.qd.tolist()
        r1, r2 = reference.q.tolist()
        v1, v2 = reference.qd.tolist()
        e1 = r1 - q1
        e2 = r2 - q2
        m1, m2 = self._model_term(reference)
        u1 = m1 + self._kp1 * e1 + self._kv1 * (v1 - w1)
        u2 = m2 + self._kp2 * e2 + self._kv2 * (v2 - w2)
        return u1, u2, e1, e2

    def _diagnostics_extra(self) -> dict[str, float]:
        return dict(
            table_cycles=float(self._table_n), table_hits=float(self._table_hits), online_cycles=float(self._online)
        )
