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
        q1, q2, w1, w2, a1, a2, e1, e2, f1, f2 = self._parts(state, reference)
        integ = self._integral
        t1, t2 = self._terms.inverse_dynamics(q1, q2, w1, w2, a1 + integ.i1, a2 + integ.i2, f1, f2)
        integ.advance(e1, e2, dt_s, saturated, self._last1, self._last2)
        return self._remember(t1, t2)

    def diagnostics(self) -> dict[str, float]:
        d = super().diagnostics()
        d.update(integral_1_rad_s2=self._integral.i1, integral_2_rad_s2=self._integral.i2)
        return d
