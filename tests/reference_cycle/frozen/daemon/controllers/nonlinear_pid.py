"""docs/domain/control-laws.md#nonlinear-pid: nonlinear PID with an error-dependent gain (Seraji type).

    ẽ = K(e)·e,   u = kp ẽ + kv dẽ/dt + ki ∫ẽ dt (+ Ĝ(θ))
    hyperbolic:  K(e) = K0 + K1 (1 − 2/(exp(K2 e) + exp(−K2 e))) = K0 + K1 (1 − sech(K2 e))
    sigmoidal:   K(e) = K0 + K1 (2/(1 + exp(−K2 |e|)) − 1)       (even, sector-bounded form)

Both shapes are even, K(0) = K0 and K(±∞) = K0 + K1 (monotone in |e| between).  They are
evaluated through exp(−K2|e|) only, which never overflows (it underflows to 0 for large errors).

dẽ/dt: the chain rule, dẽ/dt = (K(e) + e K'(e)) · ė with ė = θ̇d − θ̇ from the measured, filtered
speed — not a raw difference of ẽ, which would amplify the position quantisation by the rate.
Units: K0, K1 dimensionless, K2 1/rad, kp N·m/rad, kv N·m·s/rad, ki N·m/(rad·s).
"""

from __future__ import annotations

import math

from .base import Integral, IntegralTorqueLaw, ModelTerms
from .params import NonlinearPidParams


def hyperbolic_gain(e: float, k0: float, k1: float, k2: float) -> tuple[float, float]:
    """(K(e), d(K(e)·e)/de) of the hyperbolic shape (dimensionless; e in rad, k2 in 1/rad)."""
    x = k2 * abs(e)
    ex = math.exp(-x)
    ex2 = ex * ex
    sech = 2.0 * ex / (1.0 + ex2)
    gain = k0 + k1 * (1.0 - sech)
    if ex == 0.0:
        return gain, gain
    tanh = (1.0 - ex2) / (1.0 + ex2)
    return gain, gain + k1 * sech * tanh * x


def sigmoidal_gain(e: float, k0: float, k1: float, k2: float) -> tuple[float, float]:
    """(K(e), d(K(e)·e)/de) of the even sigmoidal shape (dimensionless; e in rad, k2 in 1/rad)."""
    x = k2 * abs(e)
    ex = math.exp(-x)
    gain = k0 + k1 * (2.0 / (1.0 + ex) - 1.0)
    if ex == 0.0:
        return gain, gain
    return gain, gain + k1 * 2.0 * ex / ((1.0 + ex) * (1.0 + ex)) * x


class NonlinearPidController(IntegralTorqueLaw):
    name = "nonlinear-pid"
    params_type = NonlinearPidParams

    def __init__(self, params, model, rate_hz):
        super().__init__(params, model, rate_hz)
        p: NonlinearPidParams = self.params
        self._shape = hyperbolic_gain if p.shape == "hyperbolic" else sigmoidal_gain
        self._k01, self._k02 = p.k0
        self._k11, self._k12 = p.k1
        self._k21, self._k22 = p.k2
        self._kp1, self._kp2 = p.kp
        self._kv1, self._kv2 = p.kv
        self._gravity = None
        if p.gravity_compensation:
            self._need_model_for_gravity()
            self._gravity = ModelTerms(self.model, coriolis=False, friction=False)
        self._integral = Integral(p.ki, p.integral_limit_nm, p.anti_windup)
        self._g1 = self._k01
        self._g2 = self._k02

    def gain(self, e: float, joint: int) -> float:
        """K(e) of joint 0 or 1 (dimensionless), e in rad."""
        if joint == 0:
            return self._shape(e, self._k01, self._k11, self._k21)[0]
        return self._shape(e, self._k02, self._k12, self._k22)[0]

    def _static(self, state, reference):
        q1, q2 = state.q.tolist()
        w1, w2 = state.qd.tolist()
        r1, r2 = reference.q.tolist()
        v1, v2 = reference.qd.tolist()
        e1 = r1 - q1
        e2 = r2 - q2
        shape = self._shape
        g1, s1 = shape(e1, self._k01, self._k11, self._k21)
        g2, s2 = shape(e2, self._k02, self._k12, self._k22)
        self._g1, self._g2 = g1, g2
        x1 = g1 * e1
        x2 = g2 * e2
        u1 = self._kp1 * x1 + self._kv1 * s1 * (v1 - w1)
        u2 = self._kp2 * x2 + self._kv2 * s2 * (v2 - w2)
        if self._gravity is not None:
            gr1, gr2 = self._gravity.gravity(q1, q2)
            u1 += gr1
            u2 += gr2
        return u1, u2, x1, x2

    def _diagnostics_extra(self) -> dict[str, float]:
        return dict(gain_1=self._g1, gain_2=self._g2)
