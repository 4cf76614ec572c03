"""docs/domain/control-laws.md#robust-computed-torque: robust computed torque (power-rate reaching law; the study's new law).

    σ = Λ e + ė                                                        rad/s
    τ = M̂(θ) {θ̈d + (K + Λ) ė + KΛ e + Ψ(σ)} + V̂(θ, θ̇) + Ĝ(θ) + F̂(w)
    Ψi(σ) = qi |σi|^α sgn(σi),   0 < α < 1

With an exact model σ̇i = −ki σi − qi |σi|^α sgn σi: σ reaches 0 in finite time, at most
T = ln(1 + ki |σi(0)|^(1−α) / qi) / (ki (1 − α)), and the power-rate term's gain vanishes on the
surface (little chattering).  ``include_coriolis = false`` is the variant that drops V̂.  The
constructor refuses a linear part (Kv = K + Λ, Kp = KΛ) that is unstable when sampled at the
configured rate.  No integral: ``reset`` ignores ``tau_prev``.  F̂ as in computed_torque.py.
"""

from __future__ import annotations

import math

from .base import ModelTerms, StaticLaw, refuse_unstable_sampling
from .params import RobustComputedTorqueParams


def reaching_time_bound_s(sigma0: float, k: float, q: float, alpha: float, band: float = 0.0) -> float:
    """Time for σ̇ = −kσ − q|σ|^α sgn σ to bring |σ| from |sigma0| down to ``band`` (0: to 0), s.

    With y = |σ|^(1−α): ẏ = −(1−α)(k y + q), so t = ln((y0 + q/k)/(y_band + q/k)) / ((1−α) k).
    """
    y0 = abs(sigma0) ** (1.0 - alpha)
    yb = abs(band) ** (1.0 - alpha)
    if yb >= y0:
        return 0.0
    return math.log((y0 + q / k) / (yb + q / k)) / ((1.0 - alpha) * k)


class RobustComputedTorqueController(StaticLaw):
    name = "robust-computed-torque"
    params_type = RobustComputedTorqueParams
    requires_model = True

    def __init__(self, params, model, rate_hz):
        super().__init__(params, model, rate_hz)
        p: RobustComputedTorqueParams = self.params
        self._terms = ModelTerms(
            self.model,
            coriolis=p.include_coriolis,
            friction=p.include_friction,
            friction_band_rad_s=p.friction_sign_band_rad_s,
        )
        self._measured_friction = p.friction_speed == "measured"
        k1, k2 = p.k
        self._lam1, self._lam2 = p.lam
        self._kv1, self._kv2 = k1 + self._lam1, k2 + self._lam2
        self._kp1, self._kp2 = k1 * self._lam1, k2 * self._lam2
        self._q1, self._q2 = p.q
        self._alpha = float(p.alpha)
        refuse_unstable_sampling(
            f"{self.name} (linear part)", [self._kp1, self._kp2], [self._kv1, self._kv2], [0.0, 0.0], self.rate_hz
        )
        self._s1 = self._s2 = 0.0

    def _torque(self, state, reference) -> tuple[float, float]:
        q1, q2 = state.q.tolist()
        w1, w2 = state.qd.tolist()
        r1, r2 = reference.q.tolist()
        v1, v2 = reference.qd.tolist()
        c1, c2 = reference.qdd.tolist()
        e1 = r1 - q1
        e2 = r2 - q2
        d1 = v1 - w1
        d2 = v2 - w2
        s1 = self._lam1 * e1 + d1
        s2 = self._lam2 * e2 + d2
        self._s1, self._s2 = s1, s2
        alpha = self._alpha
        p1 = self._q1 * abs(s1) ** alpha
        p2 = self._q2 * abs(s2) ** alpha
        a1 = c1 + self._kv1 * d1 + self._kp1 * e1 + (p1 if s1 > 0.0 else -p1)
        a2 = c2 + self._kv2 * d2 + self._kp2 * e2 + (p2 if s2 > 0.0 else -p2)
        if self._measured_friction:
            return self._terms.inverse_dynamics(q1, q2, w1, w2, a1, a2, w1, w2)
        return self._terms.inverse_dynamics(q1, q2, w1, w2, a1, a2, v1, v2)

    def _diagnostics_extra(self) -> dict[str, float]:
        return dict(sigma_1_rad_s=self._s1, sigma_2_rad_s=self._s2)
