"""docs/domain/control-laws.md#modulated-pd: PD with error-modulated gains.

    u = (k0 + k1 |e|) e − D(e) θ̇ (+ Ĝ(θ)),    D(e) = max(d_min, b0 − b1 |e|)

The P gain grows and the damping shrinks with the error (fast rise, braking near the goal).  The
spec's damping b0 − b1|e| turns negative once |e| > b0/b1, which would *pump* energy in; it is
clamped at ``min_damping`` d_min ≥ 0 (default 0), so D(e) ≥ 0 always.  No integral: ``reset``
ignores ``tau_prev``.  Units: k0 N·m/rad, k1 N·m/rad², b0 and d_min N·m·s/rad, b1 N·m·s/rad².
"""

from __future__ import annotations

from .base import ModelTerms, StaticLaw
from .params import ModulatedPdParams


class ModulatedPdController(StaticLaw):
    name = "modulated-pd"
    params_type = ModulatedPdParams

    def __init__(self, params, model, rate_hz):
        super().__init__(params, model, rate_hz)
        p: ModulatedPdParams = self.params
        self._k01, self._k02 = p.k0
        self._k11, self._k12 = p.k1
        self._b01, self._b02 = p.b0
        self._b11, self._b12 = p.b1
        self._dmin1, self._dmin2 = p.min_damping
        self._gravity = None
        if p.gravity_compensation:
            self._need_model_for_gravity()
            self._gravity = ModelTerms(self.model, coriolis=False, friction=False)
        self._d1, self._d2 = max(self._dmin1, self._b01), max(self._dmin2, self._b02)

    def damping(self, e: float, joint: int) -> float:
        """D(e) of joint 0 or 1, N·m·s/rad (never below min_damping ≥ 0)."""
        if joint == 0:
            return max(self._dmin1, self._b01 - self._b11 * abs(e))
        return max(self._dmin2, self._b02 - self._b12 * abs(e))

    def _torque(self, state, reference) -> tuple[float, float]:
        q1, q2 = state.q.tolist()
        w1, w2 = state.qd.tolist()
        r1, r2 = reference.q.tolist()
        e1 = r1 - q1
        e2 = r2 - q2
        a1 = abs(e1)
        a2 = abs(e2)
        d1 = self._b01 - self._b11 * a1
        if d1 < self._dmin1:
            d1 = self._dmin1
        d2 = self._b02 - self._b12 * a2
        if d2 < self._dmin2:
            d2 = self._dmin2
        self._d1, self._d2 = d1, d2
        u1 = (self._k01 + self._k11 * a1) * e1 - d1 * w1
        u2 = (self._k02 + self._k12 * a2) * e2 - d2 * w2
        if self._gravity is not None:
            g1, g2 = self._gravity.gravity(q1, q2)
            u1 += g1
            u2 += g2
        return u1, u2

    def _diagnostics_extra(self) -> dict[str, float]:
        return dict(damping_1_nms=self._d1, damping_2_nms=self._d2)
