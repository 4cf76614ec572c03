"""docs/domain/control-laws.md#phase-plane-pd: PD with phase-plane-modulated damping (the study's new PD law).

    τ = Kp e − Ω(e, θ̇) Kv θ̇ + Ĝ(θ) (+ Ki ∫e dt, optional, off by default)
    Ωi = 1 + exp(−ki ψi),   ψi = λi |ei| − |θ̇i|

Far from the phase-plane line λ|e| = |θ̇| (ψ ≫ 0) the damping is near its minimum Kv (fast
approach); on the line Ω = 2; past it (moving faster than λ|e|) Ω grows, braking the motion.
exp(−kψ) overflows for large speeds, so the exponent is clipped: −kψ ≤ max_exponent, hence
1 ≤ Ω ≤ 1 + e^max_exponent and the output stays finite for any finite state.  A set-point law:
the damping acts on the measured speed θ̇.  Units: Kp N·m/rad, Kv N·m·s/rad, λ 1/s, k s/rad,
Ki N·m/(rad·s).  Anti-windup and bumpless start of the optional integral: base.py.
"""

from __future__ import annotations

import math

from .base import Integral, IntegralTorqueLaw, ModelTerms
from .params import PhasePlanePdParams


class PhasePlanePdController(IntegralTorqueLaw):
    name = "phase-plane-pd"
    params_type = PhasePlanePdParams

    def __init__(self, params, model, rate_hz):
        super().__init__(params, model, rate_hz)
        p: PhasePlanePdParams = self.params
        self._kp1, self._kp2 = p.kp
        self._kv1, self._kv2 = p.kv
        self._lam1, self._lam2 = p.lam
        self._k1, self._k2 = p.k
        self._max_exp = float(p.max_exponent)
        self._gravity = None
        if p.gravity_compensation:
            self._need_model_for_gravity()
            self._gravity = ModelTerms(self.model, coriolis=False, friction=False)
        self._integral = Integral(p.ki, p.integral_limit_nm, p.anti_windup)
        self._o1 = self._o2 = 2.0

    def omega(self, e: float, qd: float, joint: int) -> float:
        """Ω of joint 0 or 1 for error e (rad) and speed qd (rad/s), dimensionless."""
        lam, k = (self._lam1, self._k1) if joint == 0 else (self._lam2, self._k2)
        x = -k * (lam * abs(e) - abs(qd))
        return 1.0 + math.exp(x if x < self._max_exp else self._max_exp)

    def _static(self, state, reference):
        q1, q2 = state.q.tolist()
        w1, w2 = state.qd.tolist()
        r1, r2 = reference.q.tolist()
        e1 = r1 - q1
        e2 = r2 - q2
        m = self._max_exp
        x1 = -self._k1 * (self._lam1 * abs(e1) - abs(w1))
        x2 = -self._k2 * (self._lam2 * abs(e2) - abs(w2))
        o1 = 1.0 + math.exp(x1 if x1 < m else m)
        o2 = 1.0 + math.exp(x2 if x2 < m else m)
        self._o1, self._o2 = o1, o2
        u1 = self._kp1 * e1 - o1 * self._kv1 * w1
        u2 = self._kp2 * e2 - o2 * self._kv2 * w2
        if self._gravity is not None:
            g1, g2 = self._gravity.gravity(q1, q2)
            u1 += g1
            u2 += g2
        return u1, u2, e1, e2

    def _diagnostics_extra(self) -> dict[str, float]:
        return dict(omega_1=self._o1, omega_2=self._o2)
