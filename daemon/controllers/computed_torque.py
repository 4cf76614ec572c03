"""docs/domain/control-laws.md#computed-torque: computed torque (feedback linearisation) with optional integral action.

    τ = M̂(θ) (θ̈d + Kv ė + Kp e + Ki ∫e dt) + V̂(θ, θ̇) + Ĝ(θ) + F̂(w)

Gains are acceleration-domain: Kp 1/s², Kv 1/s, Ki 1/s³ (the integral term is stored in rad/s²).
With an exact model the error obeys ë + Kv ė + Kp e + Ki ∫e = 0, linear and decoupled.  The
parameters are refused unless Routh–Hurwitz stable (params.py); the constructor also refuses gains
whose sampled error dynamics are unstable at the configured rate (base.sampled_spectral_radius).

F̂: ``include_friction`` switches the estimate's friction on/off; ``friction_speed`` picks its
speed w: the measured θ̇ (the source's F̂(θ̇)) or the reference θ̇d.  Because sgn of a noisy measured
speed chatters the Coulomb term between ±f, the sign is smoothed, sgn(w) -> clip(w/band, −1, 1)
within ``friction_sign_band_rad_s`` (0 restores the exact sign).
"""

from __future__ import annotations

import math

import numpy as np

from .base import Controller, Integral, ModelTerms, refuse_unstable_sampling
from .params import ComputedTorqueParams


class ComputedTorqueController(Controller):
    name = "computed-torque"
    params_type = ComputedTorqueParams
    requires_model = True

    def __init__(self, params, model, rate_hz):
        super().__init__(params, model, rate_hz)
        p: ComputedTorqueParams = self.params
        refuse_unstable_sampling(self.name, p.kp, p.kv, p.ki, self.rate_hz)
        self._terms = ModelTerms(
            self.model, friction=p.include_friction, friction_band_rad_s=p.friction_sign_band_rad_s
        )
        self._measured_friction = p.friction_speed == "measured"
        self._kp1, self._kp2 = p.kp
        self._kv1, self._kv2 = p.kv
        self._integral = Integral(p.ki, p.integral_limit_rad_s2, p.anti_windup)

    def _parts(self, state, reference):
        """(q1, q2, w1, w2, a1, a2, e1, e2, f1, f2): a = θ̈d + Kv ė + Kp e (rad/s², no integral),
        f the friction speed."""
        q1, q2 = state.q.tolist()
        w1, w2 = state.qd.tolist()
        r1, r2 = reference.q.tolist()
        v1, v2 = reference.qd.tolist()
        c1, c2 = reference.qdd.tolist()
        e1 = r1 - q1
        e2 = r2 - q2
        a1 = c1 + self._kv1 * (v1 - w1) + self._kp1 * e1
        a2 = c2 + self._kv2 * (v2 - w2) + self._kp2 * e2
        if self._measured_friction:
            return q1, q2, w1, w2, a1, a2, e1, e2, w1, w2
        return q1, q2, w1, w2, a1, a2, e1, e2, v1, v2

    def reset(self, t_s, state, reference, tau_prev=None):
        integ = self._integral
        integ.clear()
        q1, q2, w1, w2, a1, a2, _, _, f1, f2 = self._parts(state, reference)
        t1, t2 = self._terms.inverse_dynamics(q1, q2, w1, w2, a1, a2, f1, f2)
        prev = self._start(tau_prev, t1, t2)
        if prev is not None and integ.active:
            # τ = M̂(a + z) + n  ->  z = M̂⁻¹(τ_prev − n) − a = M̂⁻¹(τ_prev − τ(a)).
            z1, z2 = self._terms.solve_mass(q1, q2, prev[0] - t1, prev[1] - t2)
            integ.preset(z1, z2)

    def update(self, t_s, dt_s, state, reference, saturated) -> np.ndarray:
        return np.array(
            self.update_f(
                t_s,
                dt_s,
                state.q.tolist(),
                state.qd.tolist(),
                reference.q.tolist(),
                reference.qd.tolist(),
                reference.qdd.tolist(),
                reference.t_s,
                saturated,
            )
        )

    def update_f(self, t_s, dt_s, q, qd, r, rd, rdd, ref_t, saturated) -> tuple[float, float]:  # type: ignore[override]
        """:meth:`update` on float pairs (Controller.update_f), one function: ``_parts``,
        ``ModelTerms.inverse_dynamics`` and ``Integral.advance`` inlined, the same operations in the
        same order (held to the frozen law by tests/test_loopcycle_units.py and
        tests/test_lean_equivalence.py)."""
        q1, q2 = q
        w1, w2 = qd
        r1, r2 = r
        v1, v2 = rd
        c1, c2 = rdd
        e1 = r1 - q1
        e2 = r2 - q2
        integ = self._integral
        a1 = c1 + self._kv1 * (v1 - w1) + self._kp1 * e1 + integ.i1
        a2 = c2 + self._kv2 * (v2 - w2) + self._kp2 * e2 + integ.i2
        # M̂(q) a + V̂(q, q̇) + Ĝ(q) + F̂(w): ModelTerms.inverse_dynamics
        m = self._terms
        d = q2 - q1
        m12 = m.a12 * math.cos(d)
        t1 = m.a11 * a1 + m12 * a2
        t2 = m12 * a1 + m.a22 * a2
        b = m.b
        if b != 0.0:
            bs = b * math.sin(d)
            t1 -= bs * w2 * w2
            t2 += bs * w1 * w1
        g = m.g
        if g != 0.0:
            t1 += g * math.cos(q1)
            t2 += g * math.cos(q2)
        if m.friction:
            f1, f2 = (w1, w2) if self._measured_friction else (v1, v2)
            band = m.band
            if band > 0.0:  # smooth_sign
                x = f1 / band
                s1 = 1.0 if x > 1.0 else (-1.0 if x < -1.0 else x)
                x = f2 / band
                s2 = 1.0 if x > 1.0 else (-1.0 if x < -1.0 else x)
            else:
                s1 = 1.0 if f1 > 0.0 else (-1.0 if f1 < 0.0 else 0.0)
                s2 = 1.0 if f2 > 0.0 else (-1.0 if f2 < 0.0 else 0.0)
            t1 += m.f1 * s1 + m.bv1 * f1
            t2 += m.f2 * s2 + m.bv2 * f2
        if dt_s > 0.0:  # Integral.advance(e1, e2, dt_s, saturated, last1, last2)
            lim = integ.limit
            aw = integ.anti_windup
            ki = integ.ki1
            if ki != 0.0 and not (aw and saturated[0] and e1 * self._last1 >= 0.0):
                i = integ.i1 + ki * e1 * dt_s
                integ.i1 = lim if i > lim else (-lim if i < -lim else i)
            ki = integ.ki2
            if ki != 0.0 and not (aw and saturated[1] and e2 * self._last2 >= 0.0):
                i = integ.i2 + ki * e2 * dt_s
                integ.i2 = lim if i > lim else (-lim if i < -lim else i)
        self._last1 = t1
        self._last2 = t2
        return t1, t2

    def diagnostics(self) -> dict[str, float]:
        d = super().diagnostics()
        d.update(integral_1_rad_s2=self._integral.i1, integral_2_rad_s2=self._integral.i2)
        return d
