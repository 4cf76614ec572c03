"""The simulated robot's true dynamics: rigid body + rotor inertia + stick–slip friction, integrated.

Model (generalised coordinates q = (q1, q2), docs/domain/robots.md#the-common-form-of-every-model):

    (M(q) + R) q̈ + V(q, q̇) + G(q) + F = τ_motors + τ_ext

``M, V, G`` come from a frictionless ``sepa.robots.RobotModel`` (the caller passes
``model.without_friction()``: friction is modelled here, once). ``R`` is the constant rotor
inertia reflected onto the coordinates, ``R = B diag(J_rotor) Bᵀ`` with ``B`` the motor-to-
generalised torque map (for direct drive ``R = diag(J_A, J_B)``; a motor C between two links
adds ``J_C`` along their relative angle). A constant R adds no Coriolis terms.

Friction, per coordinate j (static ``fs``, kinetic ``fk ≤ fs``, viscous ``b``):

- slipping (q̇_j ≠ 0, or leaving rest): ``F_j = fk_j·d_j + b_j q̇_j`` with d_j the slip direction;
- stuck: q̇_j = q̈_j = 0 exactly and ``F_j`` is whatever holds it, found from the constrained
  coupled dynamics (the other joint's acceleration solved with this one locked); the joint stays
  stuck while ``|F_j| ≤ fs_j`` (no creep: its angle does not change at all).

At rest (q̇_j = 0) the mode of each such joint is decided as a small complementarity problem:
the first consistent assignment among "all stuck", then one joint released (the one most over
its breakaway first), then both released, where "stuck" needs |F_j| ≤ fs_j and "released in
direction d" needs d·q̈_j > 0 under kinetic friction. With ``M`` positive definite a consistent
assignment exists; preferring sticking is Karnopp's rule. A joint with zero static friction is
frictionless (viscous only) and never sticks.

Integration: classical fixed-step RK4 on (q, q̇), substeps of at most ``max_step_s`` splitting
each interval evenly, the input torque held constant over the interval (ZOH). The friction mode
is held fixed within a step, so the right-hand side is smooth over every RK4 step; mode changes
are events located inside the step by Illinois regula falsi on the event function (slip: d·q̇_j
crosses 0; stuck: fs_j − |F_j| crosses 0) to 1e-10 rad/s or N·m, the step split there, the
velocity set to exactly 0 at a stop, the mode re-decided, and the rest of the step integrated.
So there is no chatter at zero speed and no O(h) error from a discontinuity (and no velocity
band is needed: a stop is found to within the tolerance and the speed then set to exactly 0).

Measured error (tests/test_sim_plant.py; rig model, 1 kHz ZOH sine torques, 2 s), default
2.5e-4 s step against a 10× finer one: fast coupled motion up to 16 rad/s, 3.6e-10 rad and
5.3e-9 rad/s (halving the step divides it by ~27: RK4's O(h⁴)); slow motion through repeated
stick–slip, 3e-12 rad (event-location floor; identical stick/slip pattern). A decoupled joint
coasting to rest under Coulomb + viscous friction stops within 4e-15 rad of the closed form.
Frictionless unforced motion (ideal plant plus rotor inertia, 3 and −2 rad/s): kinetic-energy
drift 2.5e-11 relative over 60 s.

Plain float arithmetic throughout (no numpy per substep): one 1 kHz period at the default step
is 4 RK4 steps = 16 right-hand-side evaluations. The common case — both joints slipping, no
event inside the step — runs in closed form (:func:`_free_rk4`, ``_eval``'s free branch inlined
operation for operation, so it computes the same numbers bit for bit); with nothing observing
the substeps a whole period of such steps runs in :meth:`Plant._advance_plain` (the same
arithmetic written out once more, the state in locals: no call per substep). Every other case
takes the general path with event location (tests/test_simcycle_plant.py holds the lean period
against the general loop bit for bit, tests/test_lean_units.py both against the pre-rewrite
plant). What a period then costs is that arithmetic: about 600 float operations and 32 sin/cos
calls (the right-hand side at the start under the new torque, 4 × 3 RK4 stages, 3 end points).

Effects the source named (``sim.effects``, issue 14; all off by default, and then the code paths
above are untouched): the amplifiers' current lag and a rotor–link compliance per drive
(:class:`DriveDynamics`, stepped once per substep ahead of the link), and stick–slip friction of
the unactuated joints on θ2 − θ1 (:class:`PassiveFrictionPlant`, a third friction contact;
:func:`make_plant` picks it). ``Plant.observers`` are called after every substep (the analogue
sensor filters of sepa.drivers.sim.analog ride on them).
"""

from __future__ import annotations

import math

#: Event location tolerance on the event function: rad/s for a stop, N·m for a breakaway.
EVENT_TOLERANCE = 1e-10
#: Mode events handled per substep before the step is accepted as is (a safety bound).
MAX_EVENTS_PER_STEP = 16
_MAX_LOCATE_ITERATIONS = 30


def _free_rk4(q1, q2, v1, v2, a1, a2, h, a12, r12, bc, g, m11, m22, tau1, tau2, b1, b2, c1, c2):
    """One classical RK4 step with neither joint stuck, in closed form (the arithmetic of
    ``Plant._eval``'s free branch, operation for operation, inlined at the three stages and the end).

    (a1, a2): q̈ at the start, rad/s². The other arguments are the plant's coefficients (see
    ``Plant.set_model``), the held torques and the friction terms of the current mode.
    Returns (q1, q2, v1, v2, q̈1, q̈2) at the end of the step: rad, rad/s, rad/s².
    """
    cos, sin = _cos, _sin
    m1122 = m11 * m22
    hh = 0.5 * h
    # stage b: q̈ at y + h/2·k1
    q1b = q1 + hh * v1
    q2b = q2 + hh * v2
    v1b = v1 + hh * a1
    v2b = v2 + hh * a2
    d = q2b - q1b
    m12 = a12 * cos(d) + r12
    bs = bc * sin(d)
    r1 = tau1 + bs * v2b * v2b - b1 * v1b - c1
    r2 = tau2 - bs * v1b * v1b - b2 * v2b - c2
    if g != 0.0:
        r1 -= g * cos(q1b)
        r2 -= g * cos(q2b)
    det = m1122 - m12 * m12
    kb1 = (m22 * r1 - m12 * r2) / det
    kb2 = (m11 * r2 - m12 * r1) / det
    # stage c: at y + h/2·k2
    q1c = q1 + hh * v1b
    q2c = q2 + hh * v2b
    v1c = v1 + hh * kb1
    v2c = v2 + hh * kb2
    d = q2c - q1c
    m12 = a12 * cos(d) + r12
    bs = bc * sin(d)
    r1 = tau1 + bs * v2c * v2c - b1 * v1c - c1
    r2 = tau2 - bs * v1c * v1c - b2 * v2c - c2
    if g != 0.0:
        r1 -= g * cos(q1c)
        r2 -= g * cos(q2c)
    det = m1122 - m12 * m12
    kc1 = (m22 * r1 - m12 * r2) / det
    kc2 = (m11 * r2 - m12 * r1) / det
    # stage d: at y + h·k3
    q1d = q1 + h * v1c
    q2d = q2 + h * v2c
    v1d = v1 + h * kc1
    v2d = v2 + h * kc2
    d = q2d - q1d
    m12 = a12 * cos(d) + r12
    bs = bc * sin(d)
    r1 = tau1 + bs * v2d * v2d - b1 * v1d - c1
    r2 = tau2 - bs * v1d * v1d - b2 * v2d - c2
    if g != 0.0:
        r1 -= g * cos(q1d)
        r2 -= g * cos(q2d)
    det = m1122 - m12 * m12
    kd1 = (m22 * r1 - m12 * r2) / det
    kd2 = (m11 * r2 - m12 * r1) / det
    h6 = h / 6.0
    q1e = q1 + h6 * (v1 + 2.0 * (v1b + v1c) + v1d)
    q2e = q2 + h6 * (v2 + 2.0 * (v2b + v2c) + v2d)
    v1e = v1 + h6 * (a1 + 2.0 * (kb1 + kc1) + kd1)
    v2e = v2 + h6 * (a2 + 2.0 * (kb2 + kc2) + kd2)
    # the end: q̈ there (the next step's first stage)
    d = q2e - q1e
    m12 = a12 * cos(d) + r12
    bs = bc * sin(d)
    r1 = tau1 + bs * v2e * v2e - b1 * v1e - c1
    r2 = tau2 - bs * v1e * v1e - b2 * v2e - c2
    if g != 0.0:
        r1 -= g * cos(q1e)
        r2 -= g * cos(q2e)
    det = m1122 - m12 * m12
    return q1e, q2e, v1e, v2e, (m22 * r1 - m12 * r2) / det, (m11 * r2 - m12 * r1) / det


_cos, _sin = math.cos, math.sin


class Plant:
    """State (q, q̇) of the true plant and its integrator. Units: rad, rad/s, N·m, kg·m², s.

    ``model`` is a frictionless RobotModel (its coulomb/viscous terms are ignored here);
    ``rotor_kgm2`` the reflected rotor inertia (R11, R12, R22); friction tuples per coordinate.
    """

    #: the free mode's closed-form step applies (a subclass with other contacts sets False)
    _free_closed_form = True

    def __init__(
        self,
        model,
        rotor_kgm2: tuple[float, float, float],
        static_nm: tuple[float, float],
        kinetic_nm: tuple[float, float],
        viscous_nms: tuple[float, float],
        q_rad: tuple[float, float],
        qd_rad_s: tuple[float, float],
        max_step_s: float,
        effects=None,
    ):
        """``effects``: a ``sepa.drivers.sim.params.PlantEffectsParams`` (None: none; see ``_setup_effects``)."""
        if not max_step_s > 0.0:
            raise ValueError(f"max_step_s must be > 0, got {max_step_s}")
        self._r11, self._r12, self._r22 = (float(x) for x in rotor_kgm2)
        #: called after every integrator substep as ``f(h_s, q1, q2, tach_rate1, tach_rate2)`` (analogue filters)
        self.observers: list = []
        self._drive = None
        if effects is not None:
            self._drive = DriveDynamics.build(effects, (self._r11, self._r12, self._r22), q_rad, qd_rad_s)
            if self._drive is not None and self._drive.compliant:
                self._r11 = self._r12 = self._r22 = 0.0  # the rotors are their own bodies, behind the springs
        #: the tachometers turn at the link rates (v1, v2): what :meth:`tach_rates` returns, without a compliance
        self.tach_on_links = self._drive is None or not self._drive.compliant
        self._fs = (float(static_nm[0]), float(static_nm[1]))
        self._fk = (float(kinetic_nm[0]), float(kinetic_nm[1]))
        self._b1, self._b2 = float(viscous_nms[0]), float(viscous_nms[1])
        self._has_friction = (self._fs[0] > 0.0, self._fs[1] > 0.0)
        self.max_step_s = float(max_step_s)
        self.q1, self.q2 = float(q_rad[0]), float(q_rad[1])
        self.v1, self.v2 = float(qd_rad_s[0]), float(qd_rad_s[1])
        self.tau1 = self.tau2 = 0.0
        # friction mode per joint: stuck flag, slip direction (±1, 0 = none), applied Coulomb term
        self._st1 = self._st2 = False
        self._d1 = self._d2 = 0.0
        self._c1 = self._c2 = 0.0
        self._kv: tuple | None = (0.0, 0.0, 0.0, 0.0)  # self._k (None: not yet evaluated)
        self._needs_resolve = True
        self.events = 0  # mode events handled so far (diagnostics)
        self._split_dt = self._split_step = -1.0  # advance(): the last interval's substep split (n, h)
        self._split = (1, 0.0)
        self.set_model(model)

    # --- inputs ------------------------------------------------------------------------------
    def set_model(self, model) -> None:
        """Replace the rigid-body coefficients (e.g. a payload change); velocities are kept."""
        self._m11 = model.a11 + self._r11
        self._m22 = model.a22 + self._r22
        self._a12 = model.a12
        self._bc = model.b
        self._g = model.gravity_nm
        if self._m11 * self._m22 - (abs(self._a12) + abs(self._r12)) ** 2 <= 0.0:
            raise ValueError("the plant's inertia matrix is not positive definite for every configuration")
        self._needs_resolve = True

    def set_torque(self, tau1_nm: float, tau2_nm: float, motor_nm: tuple[float, float] | None = None) -> None:
        """Generalised torque applied (motors + external), held until changed, N·m.

        ``motor_nm``: the motors' share of it (the rest is external). With drive dynamics on
        (current lag, compliance) that share passes through them; without, it is ignored.
        """
        if self._drive is not None:
            m = (tau1_nm, tau2_nm) if motor_nm is None else motor_nm
            self._drive.set_command(float(m[0]), float(m[1]), float(tau1_nm - m[0]), float(tau2_nm - m[1]))
            return
        if tau1_nm != self.tau1 or tau2_nm != self.tau2:
            self.tau1 = float(tau1_nm)
            self.tau2 = float(tau2_nm)
            self._needs_resolve = True

    # --- state views -------------------------------------------------------------------------
    @property
    def stuck(self) -> tuple[bool, bool]:
        """Which joints are held by static friction."""
        return self._st1, self._st2

    def tach_rates(self) -> tuple[float, float]:
        """What the motor-mounted tachometers turn at: the link rates, or the rotors' behind a compliance, rad/s."""
        if self._drive is not None and self._drive.compliant:
            return self._drive.wm1, self._drive.wm2
        return self.v1, self.v2

    def kinetic_energy(self) -> float:
        """½ q̇ᵀ (M + R) q̇, J."""
        m12 = self._a12 * math.cos(self.q2 - self.q1) + self._r12
        v1, v2 = self.v1, self.v2
        return 0.5 * (self._m11 * v1 * v1 + 2.0 * m12 * v1 * v2 + self._m22 * v2 * v2)

    def accelerations(self) -> tuple[float, float]:
        """q̈ at the current state, mode and torque, rad/s²."""
        self._prepare()
        return self._k[0], self._k[1]

    def holding_torque_nm(self) -> tuple[float, float]:
        """Friction torque holding each stuck joint (0 for a slipping one), N·m."""
        self._prepare()
        return self._k[2], self._k[3]

    # --- integration -------------------------------------------------------------------------
    def advance(self, dt_s: float) -> None:
        """Integrate over dt_s with the torque held (ZOH), in even substeps <= max_step_s."""
        if dt_s <= 0.0:
            return
        if dt_s == self._split_dt and self.max_step_s == self._split_step:
            n, h = self._split  # the same interval as last time (every lockstep period): the same split
        else:
            n = max(1, math.ceil(dt_s / self.max_step_s - 1e-9))
            h = dt_s / n
            self._split_dt, self._split_step, self._split = dt_s, self.max_step_s, (n, h)
        drive, observers = self._drive, self.observers
        if drive is None:
            if not observers and self._free_closed_form:
                self._advance_plain(n, h)
                return
            self._prepare()
        for _ in range(n):
            if drive is not None:  # the drives' torque over this substep, then the link under it
                t1, t2 = drive.step(h, self.q1, self.q2, self.v1, self.v2)
                if t1 != self.tau1 or t2 != self.tau2:
                    self.tau1, self.tau2 = t1, t2
                    self._needs_resolve = True
                self._prepare()
            self._substep(h)
            if observers:
                r1, r2 = self.tach_rates()
                for ob in observers:
                    ob(h, self.q1, self.q2, r1, r2)

    def _advance_plain(self, n: int, h: float) -> None:
        """``n`` substeps of length h with the torque held and nothing observing: ``_prepare()``
        then ``n`` × :meth:`_substep`, in one function.

        Equal to that general loop bit for bit (tests/test_simcycle_plant.py; against the frozen
        pre-rewrite plant: tests/test_lean_units.py): the free mode's RK4 step is
        :func:`_free_rk4`'s arithmetic written out here (operation for operation, so no per-step
        call or tuple), with the state in locals between steps; a step in which a joint stops, or
        any step while a joint is stuck, goes through :meth:`_substep_events` from the same state,
        and the mode's terms are re-read after it. The mode decision that a new torque requires is
        skipped when both joints slip and keep slipping their way (see below), and a period that
        ends on a free step leaves q̈ at its end pending (:attr:`_k`): the next period's new
        torque replaces it, so it is evaluated only when the torque is held or something reads it.
        """
        a12, r12, bc, g, m11, m22 = self._a12, self._r12, self._bc, self._g, self._m11, self._m22
        tau1, tau2, b1, b2 = self.tau1, self.tau2, self._b1, self._b2
        cos, sin = _cos, _sin
        q1, q2, v1, v2 = self.q1, self.q2, self.v1, self.v2
        if self._needs_resolve:
            self._needs_resolve = False
            hf1, hf2 = self._has_friction
            d1, d2 = self._d1, self._d2
            if (
                v1 != 0.0
                and v2 != 0.0
                and not (self._st1 or self._st2)
                and d1 == ((1.0 if v1 > 0.0 else -1.0) if hf1 else 0.0)
                and d2 == ((1.0 if v2 > 0.0 else -1.0) if hf2 else 0.0)
            ):
                # _resolve_modes' both-moving branch would set the modes they already are (slip
                # directions d1, d2 and, as every _set_mode leaves them, c_j = fk_j·d_j) and then
                # take _eval's free branch here: that branch, written out
                d = q2 - q1
                m12 = a12 * cos(d) + r12
                bs = bc * sin(d)
                r1 = tau1 + bs * v2 * v2 - b1 * v1 - self._c1
                r2 = tau2 - bs * v1 * v1 - b2 * v2 - self._c2
                if g != 0.0:
                    r1 -= g * cos(q1)
                    r2 -= g * cos(q2)
                det = m11 * m22 - m12 * m12
                self._kv = ((m22 * r1 - m12 * r2) / det, (m11 * r2 - m12 * r1) / det, 0.0, 0.0)
            else:
                self._resolve_modes()
        k = self._kv
        if k is None:  # the torque held since the last period: its pending end-point evaluation
            k = self._k
        a1, a2 = k[0], k[1]
        d1, d2, c1, c2 = self._d1, self._d2, self._c1, self._c2
        stuck = self._st1 or self._st2
        grav = g != 0.0
        m1122 = m11 * m22
        hh = 0.5 * h
        h6 = h / 6.0
        dirty = False  # the locals are ahead of self (q, v, k)
        for left in range(n - 1, -1, -1):  # left: substeps after this one
            if not stuck:
                # --- _free_rk4, written out: stage b, q̈ at y + h/2·k1
                q1b = q1 + hh * v1
                q2b = q2 + hh * v2
                v1b = v1 + hh * a1
                v2b = v2 + hh * a2
                d = q2b - q1b
                m12 = a12 * cos(d) + r12
                bs = bc * sin(d)
                r1 = tau1 + bs * v2b * v2b - b1 * v1b - c1
                r2 = tau2 - bs * v1b * v1b - b2 * v2b - c2
                if grav:
                    r1 -= g * cos(q1b)
                    r2 -= g * cos(q2b)
                det = m1122 - m12 * m12
                kb1 = (m22 * r1 - m12 * r2) / det
                kb2 = (m11 * r2 - m12 * r1) / det
                # stage c: at y + h/2·k2
                q1c = q1 + hh * v1b
                q2c = q2 + hh * v2b
                v1c = v1 + hh * kb1
                v2c = v2 + hh * kb2
                d = q2c - q1c
                m12 = a12 * cos(d) + r12
                bs = bc * sin(d)
                r1 = tau1 + bs * v2c * v2c - b1 * v1c - c1
                r2 = tau2 - bs * v1c * v1c - b2 * v2c - c2
                if grav:
                    r1 -= g * cos(q1c)
                    r2 -= g * cos(q2c)
                det = m1122 - m12 * m12
                kc1 = (m22 * r1 - m12 * r2) / det
                kc2 = (m11 * r2 - m12 * r1) / det
                # stage d: at y + h·k3
                q1d = q1 + h * v1c
                q2d = q2 + h * v2c
                v1d = v1 + h * kc1
                v2d = v2 + h * kc2
                d = q2d - q1d
                m12 = a12 * cos(d) + r12
                bs = bc * sin(d)
                r1 = tau1 + bs * v2d * v2d - b1 * v1d - c1
                r2 = tau2 - bs * v1d * v1d - b2 * v2d - c2
                if grav:
                    r1 -= g * cos(q1d)
                    r2 -= g * cos(q2d)
                det = m1122 - m12 * m12
                kd1 = (m22 * r1 - m12 * r2) / det
                kd2 = (m11 * r2 - m12 * r1) / det
                v1e = v1 + h6 * (a1 + 2.0 * (kb1 + kc1) + kd1)
                v2e = v2 + h6 * (a2 + 2.0 * (kb2 + kc2) + kd2)
                if not ((d1 != 0.0 and d1 * v1e < 0.0) or (d2 != 0.0 and d2 * v2e < 0.0)):
                    q1 = q1 + h6 * (v1 + 2.0 * (v1b + v1c) + v1d)
                    q2 = q2 + h6 * (v2 + 2.0 * (v2b + v2c) + v2d)
                    v1, v2 = v1e, v2e
                    dirty = True
                    if not left:  # the period's end: q̈ there is left pending (see _k)
                        break
                    # the end: q̈ there (the next step's first stage)
                    d = q2 - q1
                    m12 = a12 * cos(d) + r12
                    bs = bc * sin(d)
                    r1 = tau1 + bs * v2 * v2 - b1 * v1 - c1
                    r2 = tau2 - bs * v1 * v1 - b2 * v2 - c2
                    if grav:
                        r1 -= g * cos(q1)
                        r2 -= g * cos(q2)
                    det = m1122 - m12 * m12
                    a1 = (m22 * r1 - m12 * r2) / det
                    a2 = (m11 * r2 - m12 * r1) / det
                    continue
                # a joint stops inside this step: located by the event path (recomputes the same step)
            if dirty:
                self.q1, self.q2, self.v1, self.v2 = q1, q2, v1, v2
                self._kv = (a1, a2, 0.0, 0.0)
                dirty = False
            self._substep_events(h)
            q1, q2, v1, v2 = self.q1, self.q2, self.v1, self.v2
            k = self._kv
            a1, a2 = k[0], k[1]  # type: ignore[index] # the event path leaves it evaluated
            d1, d2, c1, c2 = self._d1, self._d2, self._c1, self._c2
            stuck = self._st1 or self._st2
        if dirty:  # the last substep was a free step
            self.q1, self.q2, self.v1, self.v2 = q1, q2, v1, v2
            self._kv = None

    def _prepare(self) -> None:
        if self._needs_resolve:
            self._resolve_modes()
            self._needs_resolve = False

    @property
    def _k(self) -> tuple:
        """The right-hand side (q̈1, q̈2, F1, F2[, …]) at the current state and mode (after ``_prepare()``).

        Evaluated when first read after a lean period left it pending: ``_advance_plain`` skips
        its last step's end-point evaluation, which the next period's new torque replaces anyway;
        read, it is that evaluation (``_eval``'s free branch is the same arithmetic).
        """
        k = self._kv
        if k is None:
            k = self._kv = self._eval(self.q1, self.q2, self.v1, self.v2)
        return k

    @_k.setter
    def _k(self, value: tuple) -> None:
        self._kv = value

    def _eval(self, q1: float, q2: float, v1: float, v2: float) -> tuple[float, float, float, float]:
        """(q̈1, q̈2, F1, F2) under the current mode; F_j is the holding friction of a stuck joint."""
        d = q2 - q1
        m12 = self._a12 * math.cos(d) + self._r12
        bs = self._bc * math.sin(d)
        r1 = self.tau1 + bs * v2 * v2 - self._b1 * v1 - self._c1
        r2 = self.tau2 - bs * v1 * v1 - self._b2 * v2 - self._c2
        g = self._g
        if g != 0.0:
            r1 -= g * math.cos(q1)
            r2 -= g * math.cos(q2)
        if self._st1:
            if self._st2:
                return 0.0, 0.0, r1, r2
            a2 = r2 / self._m22
            return 0.0, a2, r1 - m12 * a2, 0.0
        if self._st2:
            a1 = r1 / self._m11
            return a1, 0.0, 0.0, r2 - m12 * a1
        m11, m22 = self._m11, self._m22
        det = m11 * m22 - m12 * m12
        return (m22 * r1 - m12 * r2) / det, (m11 * r2 - m12 * r1) / det, 0.0, 0.0

    def _rk4(self, q1, q2, v1, v2, k, h):
        a1, a2 = k[0], k[1]
        hh = 0.5 * h
        q1b, q2b, v1b, v2b = q1 + hh * v1, q2 + hh * v2, v1 + hh * a1, v2 + hh * a2
        kb = self._eval(q1b, q2b, v1b, v2b)
        b1, b2 = kb[0], kb[1]
        q1c, q2c, v1c, v2c = q1 + hh * v1b, q2 + hh * v2b, v1 + hh * b1, v2 + hh * b2
        kc = self._eval(q1c, q2c, v1c, v2c)
        c1, c2 = kc[0], kc[1]
        q1d, q2d, v1d, v2d = q1 + h * v1c, q2 + h * v2c, v1 + h * c1, v2 + h * c2
        kd = self._eval(q1d, q2d, v1d, v2d)
        d1, d2 = kd[0], kd[1]
        h6 = h / 6.0
        return (
            q1 + h6 * (v1 + 2.0 * (v1b + v1c) + v1d),
            q2 + h6 * (v2 + 2.0 * (v2b + v2c) + v2d),
            v1 + h6 * (a1 + 2.0 * (b1 + c1) + d1),
            v2 + h6 * (a2 + 2.0 * (b2 + c2) + d2),
        )

    def _g_event(self, j: int, y, k) -> float | None:
        """Event function of joint j (>= 0 while its mode holds), or None if it has no events."""
        if j == 0:
            if self._st1:
                return self._fs[0] - abs(k[2])
            return self._d1 * y[2] if self._d1 != 0.0 else None
        if self._st2:
            return self._fs[1] - abs(k[3])
        return self._d2 * y[3] if self._d2 != 0.0 else None

    def _substep(self, h: float) -> None:
        """One RK4 substep of length h: the free-mode closed form when both joints slip and no
        event fires in it (the common case), else the general path with event location."""
        if self._st1 or self._st2:
            self._substep_events(h)
            return
        q1, q2, v1, v2 = self.q1, self.q2, self.v1, self.v2
        k = self._k
        y = _free_rk4(
            q1, q2, v1, v2, k[0], k[1], h,
            self._a12, self._r12, self._bc, self._g, self._m11, self._m22,
            self.tau1, self.tau2, self._b1, self._b2, self._c1, self._c2,
        )  # fmt: skip
        d1, d2 = self._d1, self._d2
        if (d1 != 0.0 and d1 * y[2] < 0.0) or (d2 != 0.0 and d2 * y[3] < 0.0):
            self._substep_events(h)  # a joint stops inside this step: locate it (recomputes the same step)
            return
        self.q1, self.q2, self.v1, self.v2 = y[0], y[1], y[2], y[3]
        self._k = (y[4], y[5], 0.0, 0.0)

    def _substep_events(self, h: float) -> None:
        """One substep under any mode, mode-change events located inside it (see the module docstring)."""
        remaining = h
        handled = 0
        while True:
            y0 = (self.q1, self.q2, self.v1, self.v2)
            k0 = self._k
            y1 = self._rk4(*y0, k0, remaining)
            k1 = self._eval(*y1)
            g1a = self._g_event(0, y1, k1)
            g1b = self._g_event(1, y1, k1)
            fired = [j for j, g in ((0, g1a), (1, g1b)) if g is not None and g < 0.0]
            if not fired or handled >= MAX_EVENTS_PER_STEP:
                self.q1, self.q2, self.v1, self.v2 = y1
                self._k = k1
                if fired:  # safety bound reached: accept the step, then fix the modes
                    self._on_event()
                return
            if len(fired) == 2:  # the earlier of the two by linear estimate
                est = []
                for j, g1 in ((0, g1a), (1, g1b)):
                    g0 = self._g_event(j, y0, k0) or 0.0
                    est.append(g0 / (g0 - g1) if g0 > g1 else 0.0)
                fired.sort(key=lambda j: est[j])
            frac, ye, ke = self._locate(fired[0], y0, k0, remaining, y1, k1)
            self.q1, self.q2, self.v1, self.v2 = ye
            self._k = ke
            self._on_event()
            handled += 1
            self.events += 1
            remaining *= 1.0 - frac
            if remaining <= 1e-15:
                return

    def _locate(self, j, y0, k0, h, y1, k1):
        """Earliest mode event in (0, h]: (fraction of h, state, rhs) just past it.

        Locates joint j's event; if the other joint's event has already fired at that point it
        came first, and is located inside the shorter interval instead.
        """
        frac, ye, ke = self._locate_joint(j, y0, k0, h, y1, k1)
        for _ in range(2):
            other = 1 - j
            go = self._g_event(other, ye, ke)
            if go is None or go >= 0.0 or frac == 0.0:
                break
            j = other
            sub, ye, ke = self._locate_joint(j, y0, k0, h * frac, ye, ke)
            frac *= sub
        return frac, ye, ke

    def _locate_joint(self, j, y0, k0, h, y1, k1):
        """Illinois regula falsi on joint j's event function over a step h from y0 (fired at y1)."""
        lo, glo = 0.0, self._g_event(j, y0, k0)
        if glo is None or glo < 0.0:
            return 0.0, y0, k0
        hi, ghi, yhi, khi = 1.0, self._g_event(j, y1, k1), y1, k1
        side = 0
        for _ in range(_MAX_LOCATE_ITERATIONS):
            a = hi - ghi * (hi - lo) / (ghi - glo)
            if not lo < a < hi:
                a = 0.5 * (lo + hi)
            ya = self._rk4(*y0, k0, a * h)
            ka = self._eval(*ya)
            ga = self._g_event(j, ya, ka)
            if ga < 0.0:
                hi, ghi, yhi, khi = a, ga, ya, ka
                if side == -1:
                    glo *= 0.5
                side = -1
                if ga > -EVENT_TOLERANCE:
                    break
            else:
                lo, glo = a, ga
                if side == 1:
                    ghi *= 0.5
                side = 1
            if (hi - lo) * h < 1e-15:
                break
        return hi, yhi, khi

    def _on_event(self) -> None:
        """At a located event: a slipping joint that reached zero speed stops exactly; re-decide."""
        if not self._st1 and self._d1 != 0.0 and self._d1 * self.v1 <= 0.0:
            self.v1 = 0.0
        if not self._st2 and self._d2 != 0.0 and self._d2 * self.v2 <= 0.0:
            self.v2 = 0.0
        self._resolve_modes()

    # --- stick–slip decision -----------------------------------------------------------------
    def _set_mode(self, j: int, stuck: bool, d: float) -> None:
        c = 0.0 if stuck else self._fk[j] * d
        if j == 0:
            self._st1, self._d1, self._c1 = stuck, (0.0 if stuck else d), c
        else:
            self._st2, self._d2, self._c2 = stuck, (0.0 if stuck else d), c

    def _resolve_modes(self) -> None:
        """Decide every joint's friction mode at the current state and torque; refresh the rhs."""
        v1, v2 = self.v1, self.v2
        if v1 != 0.0 and v2 != 0.0 and not (self._st1 or self._st2):  # both moving: each slips its way
            hf1, hf2 = self._has_friction
            self._set_mode(0, False, (1.0 if v1 > 0.0 else -1.0) if hf1 else 0.0)
            self._set_mode(1, False, (1.0 if v2 > 0.0 else -1.0) if hf2 else 0.0)
            self._k = self._eval(self.q1, self.q2, v1, v2)
            return
        vel = (self.v1, self.v2)
        stuck_now = (self._st1, self._st2)
        at_rest = []
        for j in (0, 1):
            if not self._has_friction[j]:
                self._set_mode(j, False, 0.0)
            elif stuck_now[j] or vel[j] == 0.0:
                at_rest.append(j)
            else:
                self._set_mode(j, False, 1.0 if vel[j] > 0.0 else -1.0)
        if not at_rest:
            self._k = self._eval(self.q1, self.q2, self.v1, self.v2)
            return
        for j in at_rest:
            self._set_mode(j, True, 0.0)
        y = (self.q1, self.q2, self.v1, self.v2)
        k = self._eval(*y)
        hold = (k[2], k[3])
        if all(abs(hold[j]) <= self._fs[j] for j in at_rest):
            self._k = k
            return
        candidates = []
        order = sorted(at_rest, key=lambda j: -abs(hold[j]) / self._fs[j])
        dirs = {j: ((1.0, -1.0) if hold[j] >= 0.0 else (-1.0, 1.0)) for j in at_rest}
        if len(at_rest) == 2:
            for j in order:
                for d in dirs[j]:
                    candidates.append(((j, False, d), (1 - j, True, 0.0)))
            for d0 in dirs[0]:
                for d1 in dirs[1]:
                    candidates.append(((0, False, d0), (1, False, d1)))
        else:
            for d in dirs[at_rest[0]]:
                candidates.append(((at_rest[0], False, d),))
        for cand in candidates:
            for j, st, d in cand:
                self._set_mode(j, st, d)
            k = self._eval(*y)
            if self._consistent(at_rest, k):
                self._k = k
                return
        # Fallback (not expected with a positive-definite inertia): release what exceeds breakaway.
        for j in at_rest:
            over = abs(hold[j]) > self._fs[j]
            self._set_mode(j, not over, 1.0 if hold[j] >= 0.0 else -1.0)
        self._k = self._eval(*y)

    def _consistent(self, at_rest, k) -> bool:
        for j in at_rest:
            stuck = self._st1 if j == 0 else self._st2
            if stuck:
                if abs(k[2 + j]) > self._fs[j]:
                    return False
            else:
                d = self._d1 if j == 0 else self._d2
                if d * k[j] <= 0.0:
                    return False
        return True


class DriveDynamics:
    """The drives between the card's commanded torque and the links (issue 14 effects, off by default).

    - Current lag: each amplifier delivers its commanded current through a first-order lag of time
      constant τ_i (the current loop's bandwidth); over a substep of length h the delivered
      torque's exact mean, ``T* + (T0 − T*)·(τ_i/h)(1 − e^(−h/τ_i))``, is applied.
    - Compliance: rotor j (inertia J_j) is joined to link coordinate j by a spring–damper,
      ``J_j ω̇_j = T_j − k_j(θ_j − q_j) − c_j(ω_j − q̇_j)``; the link feels the spring torque.
      Each substep integrates the rotors (RK4, inner steps ≤ 0.2/ω_n) against the link moving at
      its start-of-substep speed, and applies the spring torque's mean (trapezoid over the inner
      steps) to the link for that substep: a staggered coupling, first order in h, whose error
      vanishes as the spring stiffens (tests/test_sim_effects.py).

    External (fault) torques bypass both. Units: N·m, rad, rad/s, kg·m², s.
    """

    def __init__(self, lag_s: float, rotor: tuple[float, float], stiffness, damping, q_rad, qd_rad_s):
        self.lag_s = float(lag_s)
        self.compliant = stiffness is not None
        self.cmd = (0.0, 0.0)  # commanded motor torque (generalised), N·m
        self.ext = (0.0, 0.0)  # external torque, N·m
        self.delivered = [0.0, 0.0]  # motor torque after the current lag, N·m
        if self.compliant:
            self.J = (float(rotor[0]), float(rotor[1]))
            if min(self.J) <= 0.0:
                raise ValueError("sim.effects.compliance needs a rotor inertia > 0 per motor (sim.rotor_inertia_kgm2)")
            self.k = (float(stiffness[0]), float(stiffness[1]))
            self.c = (float(damping[0]), float(damping[1]))
            self.wn = max(math.sqrt(k / j) for k, j in zip(self.k, self.J))
            self.thm1, self.thm2 = float(q_rad[0]), float(q_rad[1])
            self.wm1, self.wm2 = float(qd_rad_s[0]), float(qd_rad_s[1])

    @classmethod
    def build(cls, effects, rotor_matrix, q_rad, qd_rad_s):
        """From PlantEffectsParams; None when no drive effect is on. ValueError on an unsupported robot."""
        comp = effects.compliance
        if effects.current_time_constant_s <= 0.0 and comp is None:
            return None
        if comp is not None and rotor_matrix[1] != 0.0:
            raise ValueError(
                "sim.effects.compliance is for one motor per coordinate (direct drive, the rig); "
                "this robot has a motor acting on both coordinates"
            )
        return cls(
            effects.current_time_constant_s,
            (rotor_matrix[0], rotor_matrix[2]),
            comp.stiffness_nm_per_rad if comp else None,
            comp.damping_nms_per_rad if comp else (0.0, 0.0),
            q_rad,
            qd_rad_s,
        )

    def set_command(self, m1: float, m2: float, e1: float, e2: float) -> None:
        self.cmd = (m1, m2)
        self.ext = (e1, e2)

    def step(self, h: float, q1: float, q2: float, v1: float, v2: float) -> tuple[float, float]:
        """Advance the drives over a substep h; the generalised torque on the links for it, N·m."""
        if self.lag_s > 0.0:
            a = math.exp(-h / self.lag_s)
            mean_f = self.lag_s / h * (1.0 - a)
            t = []
            for j in (0, 1):
                target, t0 = self.cmd[j], self.delivered[j]
                t.append(target + (t0 - target) * mean_f)
                self.delivered[j] = target + (t0 - target) * a
        else:
            t = list(self.cmd)
            self.delivered = list(self.cmd)
        if self.compliant:
            s1 = self._rotor(0, h, t[0], q1, v1)
            s2 = self._rotor(1, h, t[1], q2, v2)
            t = [s1, s2]
        return t[0] + self.ext[0], t[1] + self.ext[1]

    def _rotor(self, j: int, h: float, torque: float, q0: float, v: float) -> float:
        """Integrate rotor j over h (link at q0 + v·t); mean spring torque on the link, N·m."""
        k, c, J = self.k[j], self.c[j], self.J[j]
        th, w = (self.thm1, self.wm1) if j == 0 else (self.thm2, self.wm2)
        n = max(1, math.ceil(h * self.wn / 0.2))
        dt = h / n

        def acc(t_in, th_, w_):
            return (torque - k * (th_ - (q0 + v * t_in)) - c * (w_ - v)) / J

        spring = lambda t_in, th_, w_: k * (th_ - (q0 + v * t_in)) + c * (w_ - v)  # noqa: E731
        total = 0.5 * spring(0.0, th, w)
        tt = 0.0
        for i in range(n):
            a1 = acc(tt, th, w)
            a2 = acc(tt + 0.5 * dt, th + 0.5 * dt * w, w + 0.5 * dt * a1)
            w2 = w + 0.5 * dt * a1
            a3 = acc(tt + 0.5 * dt, th + 0.5 * dt * w2, w + 0.5 * dt * a2)
            w3 = w + 0.5 * dt * a2
            a4 = acc(tt + dt, th + dt * w3, w + dt * a3)
            w4 = w + dt * a3
            th = th + dt / 6.0 * (w + 2.0 * w2 + 2.0 * w3 + w4)
            w = w + dt / 6.0 * (a1 + 2.0 * a2 + 2.0 * a3 + a4)
            tt += dt
            total += spring(tt, th, w) * (0.5 if i == n - 1 else 1.0)
        if j == 0:
            self.thm1, self.wm1 = th, w
        else:
            self.thm2, self.wm2 = th, w
        return total / n


class PassiveFrictionPlant(Plant):
    """A Plant with stick–slip friction also on the passive joints' relative angle φ = q2 − q1.

    A third friction contact: static ``fs_r``, kinetic ``fk_r``, viscous ``b_r`` on φ̇ = q̇2 − q̇1.
    Its torque F_r on φ enters the coordinates as (−F_r, +F_r). Modes (Karnopp, sticking preferred):
    none stuck; joint 1 or joint 2 stuck; φ stuck (the links turn together, q̈1 = q̈2 =
    (r1 + r2)/(m11 + 2m12 + m22), holding F_r = (m11 + m12)q̈ − r1); or all held (q̇ = 0) — statically
    indeterminate, held while some F_r fits all three capacities: F_r ∈ [−fs_r, fs_r] ∩
    [−fs1 − r1, fs1 − r1] ∩ [r2 − fs2, r2 + fs2] (its width is the event function). With the one-motor-
    off breakaway test (τ = (T, 0), the other link free) the arm moves at T = fs1 + min(fs_r, fs2):
    with ``split`` the per-joint friction is reduced by fs_r, so the reading stays fs1 as identified.
    Events, location and integration are the base class's, over three contacts.
    """

    _free_closed_form = False  # a third contact: every substep goes through _substep below

    def __init__(self, *args, passive=None, split: bool = True, **kwargs):
        super().__init__(*args, **kwargs)
        fs_r, fk_r, b_r = (float(x) for x in passive)
        if split:
            for j in (0, 1):
                if fs_r > self._fs[j] or fk_r > self._fk[j]:
                    raise ValueError(
                        f"sim.effects.unactuated_friction ({fs_r:g} N·m static, {fk_r:g} kinetic) exceeds joint "
                        f"{j + 1}'s friction ({self._fs[j]:g}, {self._fk[j]:g} N·m) it is split from"
                    )
            self._fs = (self._fs[0] - fs_r, self._fs[1] - fs_r)
            self._fk = (self._fk[0] - fk_r, self._fk[1] - fk_r)
            self._has_friction = (self._fs[0] > 0.0, self._fs[1] > 0.0)
        self._fsr, self._fkr, self._br = fs_r, fk_r, b_r
        self._str = False
        self._dr = 0.0
        self._cr = 0.0
        self._needs_resolve = True

    @property
    def phi_stuck(self) -> bool:
        """θ2 − θ1 held by the passive joints' static friction."""
        return self._str or (self._st1 and self._st2)

    def _eval(self, q1, q2, v1, v2):
        """(q̈1, q̈2, F1, F2, F_r, slack): holding torques of stuck contacts; slack of the all-held mode."""
        d = q2 - q1
        m12 = self._a12 * math.cos(d) + self._r12
        bs = self._bc * math.sin(d)
        rel = self._cr + self._br * (v2 - v1)
        r1 = self.tau1 + bs * v2 * v2 - self._b1 * v1 - self._c1 + rel
        r2 = self.tau2 - bs * v1 * v1 - self._b2 * v2 - self._c2 - rel
        g = self._g
        if g != 0.0:
            r1 -= g * math.cos(q1)
            r2 -= g * math.cos(q2)
        m11, m22 = self._m11, self._m22
        if self._st1 and self._st2:
            lo = max(-self._fsr, -self._fs[0] - r1, r2 - self._fs[1])
            hi = min(self._fsr, self._fs[0] - r1, r2 + self._fs[1])
            lam = min(max(0.0, lo), hi)
            return 0.0, 0.0, r1 + lam, r2 - lam, lam, hi - lo
        if self._st1:
            a2 = r2 / m22
            return 0.0, a2, r1 - m12 * a2, 0.0, 0.0, 0.0
        if self._st2:
            a1 = r1 / m11
            return a1, 0.0, 0.0, r2 - m12 * a1, 0.0, 0.0
        if self._str:
            a = (r1 + r2) / (m11 + 2.0 * m12 + m22)
            return a, a, 0.0, 0.0, (m11 + m12) * a - r1, 0.0
        det = m11 * m22 - m12 * m12
        return (m22 * r1 - m12 * r2) / det, (m11 * r2 - m12 * r1) / det, 0.0, 0.0, 0.0, 0.0

    def _g_event(self, j, y, k):
        if self._st1 and self._st2:
            return k[5] if j == 0 else None
        if j == 2:
            if self._str:
                return self._fsr - abs(k[4])
            return self._dr * (y[3] - y[2]) if self._dr != 0.0 else None
        return super()._g_event(j, y, k)

    def _substep(self, h: float) -> None:
        remaining = h
        handled = 0
        while True:
            y0 = (self.q1, self.q2, self.v1, self.v2)
            k0 = self._k
            y1 = self._rk4(*y0, k0, remaining)
            k1 = self._eval(*y1)
            g1 = [self._g_event(j, y1, k1) for j in (0, 1, 2)]
            fired = [j for j in (0, 1, 2) if g1[j] is not None and g1[j] < 0.0]
            if not fired or handled >= MAX_EVENTS_PER_STEP:
                self.q1, self.q2, self.v1, self.v2 = y1
                self._k = k1
                if fired:
                    self._on_event()
                return
            if len(fired) > 1:  # the earliest by linear estimate

                def est(j, y0=y0, k0=k0, g1=g1):  # bound now: sorted at once, in this iteration
                    g0 = self._g_event(j, y0, k0) or 0.0
                    return g0 / (g0 - g1[j]) if g0 > g1[j] else 0.0

                fired.sort(key=est)
            frac, ye, ke = self._locate3(fired[0], y0, k0, remaining, y1, k1)
            self.q1, self.q2, self.v1, self.v2 = ye
            self._k = ke
            self._on_event()
            handled += 1
            self.events += 1
            remaining *= 1.0 - frac
            if remaining <= 1e-15:
                return

    def _locate3(self, j, y0, k0, h, y1, k1):
        frac, ye, ke = self._locate_joint(j, y0, k0, h, y1, k1)
        for _ in range(3):
            earlier = [o for o in (0, 1, 2) if o != j and (g := self._g_event(o, ye, ke)) is not None and g < 0.0]
            if not earlier or frac == 0.0:
                break
            j = earlier[0]
            sub, ye, ke = self._locate_joint(j, y0, k0, h * frac, ye, ke)
            frac *= sub
        return frac, ye, ke

    def _on_event(self) -> None:
        stop0 = not self._st1 and self._d1 != 0.0 and self._d1 * self.v1 <= 0.0
        stop1 = not self._st2 and self._d2 != 0.0 and self._d2 * self.v2 <= 0.0
        stopr = not self._str and self._dr != 0.0 and self._dr * (self.v2 - self.v1) <= 0.0
        if stop0:
            self.v1 = 0.0
        if stop1:
            self.v2 = 0.0
        if stopr:
            if self._st1 or stop0 or self._st2 or stop1:
                self.v1 = self.v2 = 0.0
            else:
                self.v1 = self.v2 = 0.5 * (self.v1 + self.v2)
        self._resolve_modes()

    def _set_rel(self, stuck: bool, d: float) -> None:
        self._str, self._dr = stuck, (0.0 if stuck else d)
        self._cr = 0.0 if stuck else self._fkr * d

    def _resolve_modes(self) -> None:
        v1, v2 = self.v1, self.v2
        sgn = lambda x: 1.0 if x > 0.0 else (-1.0 if x < 0.0 else 0.0)  # noqa: E731
        rest = [j for j in (0, 1) if self._has_friction[j] and ((self._st1, self._st2)[j] or (v1, v2)[j] == 0.0)]
        rel_rest = self._fsr > 0.0 and (self._str or (self._st1 and self._st2) or v1 == v2)
        # moving contacts slip with their speed's sign
        for j in (0, 1):
            if j not in rest:
                self._set_mode(j, False, sgn((v1, v2)[j]) if self._has_friction[j] else 0.0)
        if not rel_rest:
            self._set_rel(False, sgn(v2 - v1) if self._fsr > 0.0 or self._fkr > 0.0 else 0.0)
        contacts = rest + ([2] if rel_rest else [])
        y = (self.q1, self.q2, v1, v2)
        if not contacts:
            self._k = self._eval(*y)
            return

        def assign(stuck: set, dirs: dict) -> None:
            for c in contacts:
                st, d = c in stuck, dirs.get(c, 0.0)
                if c == 2:
                    self._set_rel(st, d)
                else:
                    self._set_mode(c, st, d)

        def consistent(stuck: set, dirs: dict, k) -> bool:
            if len(stuck) >= 2:
                return k[5] >= 0.0
            for c in contacts:
                if c in stuck:
                    cap = self._fsr if c == 2 else self._fs[c]
                    if abs(k[4] if c == 2 else k[2 + c]) > cap:
                        return False
                else:
                    acc = (k[1] - k[0]) if c == 2 else k[c]
                    if dirs[c] * acc <= 0.0:
                        return False
            return True

        cands: list[tuple[set, dict]] = []
        if v1 == 0.0 and v2 == 0.0 and len(contacts) >= 2:
            cands.append((set(contacts), {}))  # all held
        for s in [set([c]) for c in contacts] + [set()]:
            free = [c for c in contacts if c not in s]
            for bits in range(1 << len(free)):
                dirs = {c: (1.0 if bits >> i & 1 else -1.0) for i, c in enumerate(free)}
                cands.append((s, dirs))
        for stuck, dirs in cands:
            if len(stuck) >= 2:
                self._set_mode(0, True, 0.0)
                self._set_mode(1, True, 0.0)
                self._set_rel(True, 0.0)
            else:
                assign(stuck, dirs)
            k = self._eval(*y)
            if consistent(stuck, dirs, k):
                self._k = k
                return
        # Fallback (not expected): release everything at rest in the direction of its free acceleration
        assign(set(), {c: 0.0 for c in contacts})
        k = self._eval(*y)
        assign(set(), {c: (sgn(k[1] - k[0]) if c == 2 else sgn(k[c])) for c in contacts})
        self._k = self._eval(*y)


def make_plant(
    model, rotor_kgm2, static_nm, kinetic_nm, viscous_nms, q_rad, qd_rad_s, max_step_s, effects=None
) -> Plant:
    """The plant for the simulator's parameters: a PassiveFrictionPlant when the unactuated-joint friction is on."""
    uf = getattr(effects, "unactuated_friction", None)
    if uf is not None and (uf.static_nm > 0.0 or uf.viscous_nms > 0.0):
        return PassiveFrictionPlant(
            model,
            rotor_kgm2,
            static_nm,
            kinetic_nm,
            viscous_nms,
            q_rad,
            qd_rad_s,
            max_step_s,
            effects=effects,
            passive=(uf.static_nm, uf.kinetic, uf.viscous_nms),
            split=uf.split,
        )
    return Plant(model, rotor_kgm2, static_nm, kinetic_nm, viscous_nms, q_rad, qd_rad_s, max_step_s, effects=effects)
