"""docs/domain/control-laws.md#independent-joint-pid: independent-joint P, PI, PD, PID (the variant is chosen by zero gains).

    u = Kp e + Kd d + Ki ∫e dt (+ Ĝ(θ))      d = −θ̇ ('measurement', set-point variant)
                                               d = ė = θ̇d − θ̇ ('error', tracking variant)

Gains in torque units (N·m/rad, N·m·s/rad, N·m/(rad·s)).  The speed comes from the (filtered)
measurement, never from differencing the position.  Anti-windup and bumpless start: base.py.
"""

from __future__ import annotations

from .base import Integral, IntegralTorqueLaw, JointState, ModelTerms, Reference
from .params import PidParams


class PidController(IntegralTorqueLaw):
    name = "pid"
    params_type = PidParams

    def __init__(self, params, model, rate_hz):
        super().__init__(params, model, rate_hz)
        p: PidParams = self.params
        self._kp1, self._kp2 = p.kp
        self._kd1, self._kd2 = p.kd
        self._on_error = p.derivative_on == "error"
        self._gravity = None
        if p.gravity_compensation:
            self._need_model_for_gravity()
            self._gravity = ModelTerms(self.model, coriolis=False, friction=False)
        self._integral = Integral(p.ki, p.integral_limit_nm, p.anti_windup)

    def _static(self, state: JointState, reference: Reference) -> tuple[float, float, float, float]:
        """(u1, u2) without the integral, N·m, and the errors (e1, e2), rad."""
        q1, q2 = state.q.tolist()
        w1, w2 = state.qd.tolist()
        r1, r2 = reference.q.tolist()
        e1 = r1 - q1
        e2 = r2 - q2
        if self._on_error:
            v1, v2 = reference.qd.tolist()
            d1 = v1 - w1
            d2 = v2 - w2
        else:
            d1 = -w1
            d2 = -w2
        u1 = self._kp1 * e1 + self._kd1 * d1
        u2 = self._kp2 * e2 + self._kd2 * d2
        if self._gravity is not None:
            g1, g2 = self._gravity.gravity(q1, q2)
            u1 += g1
            u2 += g2
        return u1, u2, e1, e2
