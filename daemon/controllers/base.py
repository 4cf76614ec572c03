"""The controller interface every control law implements, and the per-cycle helpers they share.

A controller is built from validated parameters, the controller's *estimate* of the robot model
(never the plant's truth) and the nominal rate.  It never touches a driver, a clock or a file:
``update`` is a pure function of its arguments and the controller's own internal state (integral,
previous output), so the same inputs give the same outputs.

Per-cycle code uses plain float math on the two joints (cheaper than tiny numpy operations in
CPython); each ``update`` returns a new numpy array of 2 joint torques, N·m.  Arrays in
``JointState`` and ``Reference`` must be numpy arrays of 2 floats.

Anti-windup policy (every law with an integral): conditional integration.  ``saturated[i]`` says
the previous cycle's output was clamped in joint i's direction, i.e. in the direction of the sign
of the previous output τ_i.  While it is set, the increment of joint i's integral is dropped when
it has the same sign as that output (it would push further into the clamp) and kept when it has
the opposite sign (it pulls the output out of the clamp, so the integral unwinds at once).  For
the model-based laws the integral is an acceleration that reaches τ through M̂; the sign test
uses the diagonal (M̂ii > 0), which is exact for a decoupled inertia and the natural choice
otherwise.  An optional clamp bounds the integral term in either case.

No law keeps a derivative or filter state: every speed term uses the measured, filtered speed in
``JointState.qd`` (ė = θ̇d − θ̇), so ``reset`` only clears the integral and the previous output.

Integration is forward Euler: the output of cycle k uses the integral up to cycle k−1, then the
error of cycle k is integrated with that cycle's dt.  Consequence: after ``reset(..., tau_prev)``
an ``update`` with the same state and reference returns exactly ``tau_prev`` (bumpless).
"""

from __future__ import annotations

import abc
import math
from dataclasses import dataclass
from typing import Callable, ClassVar

import numpy as np
from pydantic import BaseModel

from sepa.errors import UsageError
from sepa.robots import RobotModel

from .params import PARAMS_KEYS, ControllerParams

#: A trajectory as the loop samples it: t (s) -> (θd rad, θ̇d rad/s, θ̈d rad/s²), arrays of 2.
TrajectorySample = Callable[[float], "tuple[np.ndarray, np.ndarray, np.ndarray]"]


class ControllerError(UsageError):
    """A controller cannot be built as configured (bad combination, missing model, bad rate)."""


@dataclass
class JointState:
    """What the controller sees, measured and filtered.

    q: joint angles, rad (2,) (second entry θ3 in SEPA serial mode); qd: joint rates, rad/s (2,).
    """

    q: np.ndarray
    qd: np.ndarray


@dataclass
class Reference:
    """The reference at one cycle: θd rad, θ̇d rad/s, θ̈d rad/s² (2,) each; t_s time along it, s."""

    q: np.ndarray
    qd: np.ndarray
    qdd: np.ndarray
    t_s: float


def smooth_sign(v: float, band: float) -> float:
    """sgn(v) (sgn 0 = 0) when band = 0, else clip(v/band, −1, 1); v and band in the same unit."""
    if band > 0.0:
        x = v / band
        return 1.0 if x > 1.0 else (-1.0 if x < -1.0 else x)
    return 1.0 if v > 0.0 else (-1.0 if v < 0.0 else 0.0)


class ModelTerms:
    """Float-math evaluation of a model estimate's τ = M̂(q) a + V̂(q, q̇) + Ĝ(q) + F̂(w).

    The same form as :class:`sepa.robots.RobotModel` (its module docstring), read from the
    model's coefficients once, so a cycle costs a few float operations instead of several small
    numpy arrays.  ``coriolis`` / ``friction`` switch V̂ / F̂ off; F̂ uses :func:`smooth_sign` with
    ``friction_band_rad_s``; its speed argument w is chosen by the caller.
    """

    __slots__ = ("a11", "a22", "a12", "b", "g", "f1", "f2", "bv1", "bv2", "band", "coriolis", "friction")

    def __init__(
        self, model: RobotModel, *, coriolis: bool = True, friction: bool = True, friction_band_rad_s: float = 0.0
    ):
        self.a11, self.a22, self.a12 = float(model.a11), float(model.a22), float(model.a12)
        self.b = float(model.b) if coriolis else 0.0
        self.g = float(model.gravity_nm)
        f = model.coulomb_nm if friction else (0.0, 0.0)
        v = model.viscous_nms if friction else (0.0, 0.0)
        self.f1, self.f2 = float(f[0]), float(f[1])
        self.bv1, self.bv2 = float(v[0]), float(v[1])
        self.band = float(friction_band_rad_s)
        self.coriolis, self.friction = coriolis, friction

    def gravity(self, q1: float, q2: float) -> tuple[float, float]:
        """Ĝ(q), N·m."""
        g = self.g
        if g == 0.0:
            return 0.0, 0.0
        return g * math.cos(q1), g * math.cos(q2)

    def inverse_dynamics(
        self, q1: float, q2: float, qd1: float, qd2: float, a1: float, a2: float, w1: float, w2: float
    ) -> tuple[float, float]:
        """M̂(q) a + V̂(q, q̇) + Ĝ(q) + F̂(w), N·m (a in rad/s², w the friction speed in rad/s)."""
        d = q2 - q1
        m12 = self.a12 * math.cos(d)
        t1 = self.a11 * a1 + m12 * a2
        t2 = m12 * a1 + self.a22 * a2
        b = self.b
        if b != 0.0:
            bs = b * math.sin(d)
            t1 -= bs * qd2 * qd2
            t2 += bs * qd1 * qd1
        g = self.g
        if g != 0.0:
            t1 += g * math.cos(q1)
            t2 += g * math.cos(q2)
        if self.friction:
            band = self.band
            t1 += self.f1 * smooth_sign(w1, band) + self.bv1 * w1
            t2 += self.f2 * smooth_sign(w2, band) + self.bv2 * w2
        return t1, t2

    def solve_mass(self, q1: float, q2: float, r1: float, r2: float) -> tuple[float, float]:
        """M̂(q)⁻¹ r (Cramer's rule), rad/s² for r in N·m."""
        m12 = self.a12 * math.cos(q2 - q1)
        det = self.a11 * self.a22 - m12 * m12
        return (self.a22 * r1 - m12 * r2) / det, (self.a11 * r2 - m12 * r1) / det


class Integral:
    """Per-joint integral term I = Ki ∫x dt (stored in the term's own unit) with anti-windup.

    ``ki`` per joint (0 disables that joint's integral), ``limit`` clamps |I| (None = no clamp),
    ``anti_windup`` enables conditional integration (module docstring).
    """

    __slots__ = ("ki1", "ki2", "limit", "anti_windup", "i1", "i2")

    def __init__(self, ki: list[float], limit: float | None, anti_windup: bool):
        self.ki1, self.ki2 = float(ki[0]), float(ki[1])
        self.limit = math.inf if limit is None else float(limit)
        self.anti_windup = bool(anti_windup)
        self.i1 = self.i2 = 0.0

    @property
    def active(self) -> bool:
        return self.ki1 != 0.0 or self.ki2 != 0.0

    def clear(self) -> None:
        self.i1 = self.i2 = 0.0

    def preset(self, i1: float, i2: float) -> None:
        """Set the integral terms (joints with ki = 0 stay 0), clamped to the limit."""
        lim = self.limit
        self.i1 = max(-lim, min(lim, i1)) if self.ki1 != 0.0 else 0.0
        self.i2 = max(-lim, min(lim, i2)) if self.ki2 != 0.0 else 0.0

    def advance(self, x1: float, x2: float, dt: float, saturated, last1: float, last2: float) -> None:
        """I += Ki·x·dt per joint unless frozen by anti-windup; then clamp.  No-op unless dt > 0.

        saturated: bool (2,) for the previous output (last1, last2).
        """
        if not dt > 0.0:
            return
        lim = self.limit
        aw = self.anti_windup
        ki = self.ki1
        if ki != 0.0 and not (aw and saturated[0] and x1 * last1 >= 0.0):
            i = self.i1 + ki * x1 * dt
            self.i1 = lim if i > lim else (-lim if i < -lim else i)
        ki = self.ki2
        if ki != 0.0 and not (aw and saturated[1] and x2 * last2 >= 0.0):
            i = self.i2 + ki * x2 * dt
            self.i2 = lim if i > lim else (-lim if i < -lim else i)


class Controller(abc.ABC):
    """One control law.  Subclasses set the class attributes and implement the abstract methods.

    ``params``: the full :class:`ControllerParams` (the law picks its own sub-model) or the law's
    own sub-model.  ``model``: the controller's ESTIMATE of the robot (required by model-based
    laws and by gravity compensation).  ``rate_hz``: the nominal control rate, Hz.
    """

    name: ClassVar[str]
    params_type: ClassVar[type[BaseModel]]
    requires_model: ClassVar[bool] = False
    #: The loop's per-cycle entry on floats, for a law that has one (None: the loop calls ``update``
    #: with arrays).  ``update_f(t_s, dt_s, q, qd, r, rd, rdd, ref_t, saturated) -> (τ1, τ2)``: ``q``, ``qd``
    #: the measured angles (rad) and speeds (rad/s), ``r``, ``rd``, ``rdd`` the reference (rad, rad/s,
    #: rad/s²), each a pair of Python floats; ``ref_t`` s; ``saturated`` as for ``update``; returns the
    #: torques (N·m) as floats, the same numbers ``update`` returns, with the same side effects.
    update_f: ClassVar[Callable[..., tuple[float, float]] | None] = None

    def __init__(self, params: ControllerParams | BaseModel, model: RobotModel | None, rate_hz: float):
        if isinstance(params, ControllerParams):
            params = getattr(params, PARAMS_KEYS[self.name])
        if not isinstance(params, self.params_type):
            raise ControllerError(
                f"{self.name}: params must be ControllerParams or {self.params_type.__name__}, got {type(params).__name__}"
            )
        if not (isinstance(rate_hz, (int, float)) and math.isfinite(rate_hz) and rate_hz > 0):
            raise ControllerError(f"{self.name}: rate_hz must be a positive finite number, got {rate_hz!r}")
        if model is not None and not isinstance(model, RobotModel):
            raise ControllerError(f"{self.name}: model must be a sepa.robots.RobotModel, got {type(model).__name__}")
        if self.requires_model and model is None:
            raise ControllerError(
                f"{self.name} is model-based: it needs the controller's model estimate, got model=None"
            )
        self.params = params
        self.model = model
        self.rate_hz = float(rate_hz)
        self._last1 = self._last2 = 0.0

    def _need_model_for_gravity(self) -> None:
        if self.model is None:
            raise ControllerError(
                f"{self.name}: gravity_compensation needs the controller's model estimate (model=None given); "
                f"give a model or set gravity_compensation = false"
            )

    @abc.abstractmethod
    def reset(self, t_s: float, state: JointState, reference: Reference, tau_prev: np.ndarray | None = None) -> None:
        """Bumpless start at time t_s: clear internal state; with ``tau_prev`` (N·m, (2,)) preset the
        integral (where the law has one) so that an update with this state and reference returns
        ``tau_prev`` as closely as the law allows.  Laws without an integral ignore ``tau_prev``."""

    @abc.abstractmethod
    def update(
        self, t_s: float, dt_s: float, state: JointState, reference: Reference, saturated: np.ndarray
    ) -> np.ndarray:
        """Generalised joint torques, N·m (2,).  t_s: cycle time, s; dt_s: time since the previous
        cycle, s (integration step; no integration unless dt_s > 0); saturated: bool (2,), the
        previous output was clamped in that joint's direction (anti-windup)."""

    def prepare(  # noqa: B027 - an optional hook: most laws precompute nothing
        self, trajectory_sample: TrajectorySample, t0_s: float, duration_s: float, rate_hz: float
    ) -> None:
        """Optional precomputation along a reference before motion starts (default: nothing)."""

    def forget_reference(self) -> None:  # noqa: B027 - an optional hook, as prepare()
        """The reference changed (a new motion, a hold): drop what prepare() precomputed along the old one."""

    def diagnostics(self) -> dict[str, float]:
        """Cheap internal values for the status/log (default: the previous output)."""
        return {"tau_last_1_nm": self._last1, "tau_last_2_nm": self._last2}

    def _remember(self, t1: float, t2: float) -> np.ndarray:
        self._last1 = t1
        self._last2 = t2
        return np.array((t1, t2))

    def _start(self, tau_prev, t1: float, t2: float) -> tuple[float, float] | None:
        """Reset bookkeeping: the previous output becomes tau_prev if given, else (t1, t2).

        Returns tau_prev as floats (N·m) or None."""
        if tau_prev is None:
            self._last1, self._last2 = t1, t2
            return None
        p1, p2 = tau_prev_pair(self.name, tau_prev)
        self._last1, self._last2 = p1, p2
        return p1, p2


class StaticLaw(Controller):
    """A law without internal state: τ = _torque(state, reference), N·m.

    Subclasses implement ``_torque(state, reference) -> (t1, t2)``; ``_diagnostics_extra()`` adds
    law-specific values. Reset only records the output it would give (there is nothing to preset).
    """

    @abc.abstractmethod
    def _torque(self, state: JointState, reference: Reference) -> tuple[float, float]: ...

    def reset(self, t_s, state, reference, tau_prev=None):
        t1, t2 = self._torque(state, reference)
        self._start(tau_prev, t1, t2)

    def update(self, t_s, dt_s, state, reference, saturated) -> np.ndarray:
        t1, t2 = self._torque(state, reference)
        return self._remember(t1, t2)

    def _diagnostics_extra(self) -> dict[str, float]:
        return {}

    def diagnostics(self) -> dict[str, float]:
        d = super().diagnostics()
        d.update(self._diagnostics_extra())
        return d


class IntegralTorqueLaw(Controller):
    """A law of the form τ = (static part)(state, reference) + Ki ∫x dt, the integral in N·m.

    Subclasses build ``self._integral`` (an :class:`Integral`) and implement
    ``_static(state, reference) -> (u1, u2, x1, x2)``: the torque without the integral, N·m, and
    the signal the integral integrates. Bumpless reset presets the integral to the difference
    between ``tau_prev`` and the static part; ``_diagnostics_extra()`` adds law-specific values.
    """

    _integral: Integral

    @abc.abstractmethod
    def _static(self, state: JointState, reference: Reference) -> tuple[float, float, float, float]: ...

    def reset(self, t_s, state, reference, tau_prev=None):
        integ = self._integral
        integ.clear()
        u1, u2, _, _ = self._static(state, reference)
        prev = self._start(tau_prev, u1, u2)
        if prev is not None and integ.active:
            integ.preset(prev[0] - u1, prev[1] - u2)

    def update(self, t_s, dt_s, state, reference, saturated) -> np.ndarray:
        u1, u2, x1, x2 = self._static(state, reference)
        integ = self._integral
        u1 += integ.i1
        u2 += integ.i2
        integ.advance(x1, x2, dt_s, saturated, self._last1, self._last2)
        return self._remember(u1, u2)

    def _diagnostics_extra(self) -> dict[str, float]:
        return {}

    def diagnostics(self) -> dict[str, float]:
        d = super().diagnostics()
        d.update(self._diagnostics_extra(), integral_1_nm=self._integral.i1, integral_2_nm=self._integral.i2)
        return d


def float_update(controller) -> Callable[..., tuple[float, float]] | None:
    """``controller.update_f`` (bound) when it is the float form of the ``update`` the controller
    actually has, else None (the caller then calls ``update`` with arrays).

    It is when the class that defines the ``update_f`` in use also defines the ``update`` in use:
    a subclass (or an instance) that overrides ``update`` alone, e.g. a test's law that goes NaN,
    gets None, so its own ``update`` runs.  Any object without ``update_f`` gets None."""
    if "update" in getattr(controller, "__dict__", {}):  # an instance's own update (a profiler's wrapper, a test's)
        return None
    mro = type(controller).__mro__
    owner_update = next((k for k in mro if "update" in vars(k)), None)
    owner_fast = next((k for k in mro if vars(k).get("update_f") is not None), None)
    if owner_fast is None or owner_fast is not owner_update:
        return None
    return controller.update_f


def tau_prev_pair(name: str, tau_prev) -> tuple[float, float]:
    """tau_prev as 2 finite floats, N·m, or a ControllerError naming the law."""
    p = np.asarray(tau_prev, dtype=float)
    if p.shape != (2,) or not np.all(np.isfinite(p)):
        raise ControllerError(f"{name}: tau_prev must be 2 finite torques (N·m), got {tau_prev!r}")
    return float(p[0]), float(p[1])


def sampled_spectral_radius(kp: float, kv: float, ki: float, dt: float) -> float:
    """Spectral radius of the sampled error dynamics of a computed-torque-type loop (exact model).

    Per joint, with the acceleration held over each period (zero-order hold) and the integral
    z = ki ∫e advanced by forward Euler as this package does:
    ë = −(kp e + kv ė + z),  x = (e, ė, z) (z dropped when ki = 0),  x_{k+1} = A x_k.  < 1 means stable when sampled.
    Necessary, not sufficient, on a real robot (filter lag, model error are not in it).
    """
    h = dt
    a = np.array(
        [
            [1.0 - 0.5 * h * h * kp, h - 0.5 * h * h * kv, -0.5 * h * h],
            [-h * kp, 1.0 - h * kv, -h],
            [ki * h, 0.0, 1.0],
        ]
    )
    if ki == 0.0:
        a = a[:2, :2]  # no integral state (it would be a constant, eigenvalue 1)
    return float(np.max(np.abs(np.linalg.eigvals(a))))


def refuse_unstable_sampling(name: str, kp: list[float], kv: list[float], ki: list[float], rate_hz: float) -> None:
    """ControllerError if a joint's sampled error dynamics (see above) are unstable at rate_hz."""
    dt = 1.0 / rate_hz
    for j in range(2):
        rho = sampled_spectral_radius(kp[j], kv[j], ki[j], dt)
        if not rho < 1.0:
            raise ControllerError(
                f"{name} joint {j + 1}: gains kp = {kp[j]:g} 1/s², kv = {kv[j]:g} 1/s, ki = {ki[j]:g} 1/s³ are unstable "
                f"when sampled at {rate_hz:g} Hz (spectral radius {rho:.3f} ≥ 1): raise the rate or lower the gains"
            )
