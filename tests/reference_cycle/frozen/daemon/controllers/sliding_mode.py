"""docs/domain/control-laws.md#sliding-mode: sliding-mode control (reaching-law design), sign or boundary-layer switching.

    σ = Λ e + ė                                         rad/s
    τ = M̂(θ) (θ̈d + Λ ė + Q̃ sw(σ)) + V̂(θ, θ̇) + Ĝ(θ) + F̂(w),   Q̃ = Q + f   (rad/s²)
    sw(σ) = sgn(σ)            ('sign': the reaching law σ̇ = −Q̃ sgn σ; chatters when sampled)
    sw(σ) = sat(σ/φ)          ('boundary-layer', width φ in rad/s)

Inside the layer (|σi| ≤ φi) the law is exactly computed torque with Kv = Λ + Q̃/φ and
Kp = Q̃Λ/φ; the constructor refuses a layer whose equivalent gains are unstable when sampled at
the configured rate.  No integral: ``reset`` ignores ``tau_prev`` (the output is a static
function of state and reference).  F̂ as in computed_torque.py.
"""

from __future__ import annotations

from .base import ModelTerms, StaticLaw, refuse_unstable_sampling, smooth_sign
from .params import SlidingModeParams


class SlidingModeController(StaticLaw):
    name = "sliding-mode"
    params_type = SlidingModeParams
    requires_model = True

    def __init__(self, params, model, rate_hz):
        super().__init__(params, model, rate_hz)
        p: SlidingModeParams = self.params
        self._terms = ModelTerms(
            self.model, friction=p.include_friction, friction_band_rad_s=p.friction_sign_band_rad_s
        )
        self._measured_friction = p.friction_speed == "measured"
        self._lam1, self._lam2 = p.lam
        self._qt1, self._qt2 = p.effective_gain()
        self._boundary = p.switching == "boundary-layer"
        self._phi1, self._phi2 = p.boundary_layer
        if self._boundary:
            kv, kp = self.equivalent_gains()
            refuse_unstable_sampling(f"{self.name} (boundary layer)", kp, kv, [0.0, 0.0], self.rate_hz)
        self._s1 = self._s2 = 0.0

    def equivalent_gains(self) -> tuple[list[float], list[float]]:
        """(Kv 1/s, Kp 1/s²) of the computed-torque law this one equals inside the boundary layer."""
        lam, qt, phi = (self._lam1, self._lam2), (self._qt1, self._qt2), (self._phi1, self._phi2)
        return [lam[j] + qt[j] / phi[j] for j in range(2)], [qt[j] * lam[j] / phi[j] for j in range(2)]

    def _switch(self, s: float, phi: float) -> float:
        """sw(σ): sat(σ/φ) in the boundary layer, else sgn σ."""
        return smooth_sign(s, phi if self._boundary else 0.0)

    def _torque(self, state, reference) -> tuple[float, float]:
        q1, q2 = state.q.tolist()
        w1, w2 = state.qd.tolist()
        r1, r2 = reference.q.tolist()
        v1, v2 = reference.qd.tolist()
        c1, c2 = reference.qdd.tolist()
        d1 = v1 - w1
        d2 = v2 - w2
        s1 = self._lam1 * (r1 - q1) + d1
        s2 = self._lam2 * (r2 - q2) + d2
        self._s1, self._s2 = s1, s2
        a1 = c1 + self._lam1 * d1 + self._qt1 * self._switch(s1, self._phi1)
        a2 = c2 + self._lam2 * d2 + self._qt2 * self._switch(s2, self._phi2)
        if self._measured_friction:
            return self._terms.inverse_dynamics(q1, q2, w1, w2, a1, a2, w1, w2)
        return self._terms.inverse_dynamics(q1, q2, w1, w2, a1, a2, v1, v2)

    def _diagnostics_extra(self) -> dict[str, float]:
        return dict(sigma_1_rad_s=self._s1, sigma_2_rad_s=self._s2)
