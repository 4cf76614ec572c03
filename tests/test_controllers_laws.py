"""Per-law behaviour of the controllers, cycle by cycle (no simulation): formulas, options,
anti-windup, bumpless reset, determinism, bounded nonlinearities, the feed-forward table."""

from __future__ import annotations

import math

import numpy as np
import pytest

from sepa.controllers import (
    CONTROLLER_NAMES,
    MODEL_BASED,
    ComputedTorqueController,
    ComputedTorqueParams,
    ControllerError,
    ControllerParams,
    FeedforwardController,
    FeedforwardParams,
    JointState,
    ModulatedPdController,
    ModulatedPdParams,
    NonlinearPidController,
    NonlinearPidParams,
    PhasePlanePdController,
    PhasePlanePdParams,
    PidController,
    PidParams,
    Reference,
    RobustComputedTorqueController,
    RobustComputedTorqueParams,
    SlidingModeController,
    SlidingModeParams,
    create_controller,
)
from sepa.controllers.base import ModelTerms
from sepa.controllers.nonlinear_pid import hyperbolic_gain, sigmoidal_gain
from sepa.robots import multicell, rig, sepa

NO_SAT = np.zeros(2, bool)
ALL_SAT = np.ones(2, bool)


def vertical():
    """A robot with gravity, so Ĝ terms are exercised."""
    return multicell(cells=2, orientation="vertical")


def random_inputs(rng, n):
    """n (state, reference) pairs away from the singularity."""
    out = []
    for k in range(n):
        q = np.array([rng.uniform(0.2, 1.2), rng.uniform(1.8, 2.8)])
        state = JointState(q=q, qd=rng.uniform(-2.0, 2.0, 2))
        ref = Reference(
            q=q + rng.uniform(-0.5, 0.5, 2), qd=rng.uniform(-1.5, 1.5, 2), qdd=rng.uniform(-3, 3, 2), t_s=0.01 * k
        )
        out.append((state, ref))
    return out


def _errors(state, ref):
    return ref.q - state.q, ref.qd - state.qd


# --- shared pieces --------------------------------------------------------------------------------


@pytest.mark.parametrize("model", [rig(), sepa("serial"), vertical()], ids=["rig", "sepa-serial", "vertical"])
def test_model_terms_equal_the_robot_models_inverse_dynamics(model):
    terms = ModelTerms(model, friction_band_rad_s=0.0)
    rng = np.random.default_rng(1)
    for state, ref in random_inputs(rng, 30):
        want = model.inverse_dynamics(state.q, state.qd, ref.qdd)
        got = terms.inverse_dynamics(*state.q, *state.qd, *ref.qdd, *state.qd)
        assert got == pytest.approx(want, rel=1e-12, abs=1e-14)
        assert terms.solve_mass(*state.q, *want) == pytest.approx(
            np.linalg.solve(model.mass_matrix(state.q), want), rel=1e-10
        )


def test_every_law_is_built_by_name_and_returns_a_fresh_array_of_two():
    params = ControllerParams()
    state, ref = random_inputs(np.random.default_rng(2), 1)[0]
    for name in CONTROLLER_NAMES:
        ctrl = create_controller(name, params, rig(), 200.0)
        assert ctrl.name == name
        ctrl.reset(0.0, state, ref)
        a = ctrl.update(0.0, 0.005, state, ref, NO_SAT)
        b = ctrl.update(0.0, 0.005, state, ref, NO_SAT)
        assert isinstance(a, np.ndarray) and a.shape == (2,) and a.dtype == float and a is not b
        assert np.all(np.isfinite(a))
        assert all(isinstance(v, float) for v in ctrl.diagnostics().values())


def test_construction_refuses_missing_model_bad_rate_and_unknown_names():
    params = ControllerParams()
    for name in MODEL_BASED:
        with pytest.raises(ControllerError, match="model-based.*model=None"):
            create_controller(name, params, None, 100.0)
    assert set(MODEL_BASED) == {"feedforward", "computed-torque", "sliding-mode", "robust-computed-torque"}
    with pytest.raises(ControllerError, match="gravity_compensation"):
        create_controller("phase-plane-pd", params, None, 200.0)  # its law has Ĝ by default
    create_controller("phase-plane-pd", ControllerParams(phase_plane_pd={"gravity_compensation": False}), None, 200.0)
    with pytest.raises(ControllerError, match="gravity_compensation"):
        PidController(PidParams(gravity_compensation=True), None, 200.0)
    for rate in (0.0, -5.0, math.inf, math.nan):
        with pytest.raises(ControllerError, match="rate_hz"):
            create_controller("pid", params, None, rate)
    with pytest.raises(ControllerError, match="unknown controller 'lqr'.*pid"):
        create_controller("lqr", params, None, 100.0)
    with pytest.raises(ControllerError, match="PidParams"):
        PidController(FeedforwardParams(), None, 100.0)


def test_gains_unstable_when_sampled_are_refused_at_construction():
    params = ControllerParams()  # computed torque kp 100, kv 20, ki 80
    create_controller("computed-torque", params, rig(), 100.0)
    with pytest.raises(ControllerError, match="joint 1.*unstable when sampled at 10 Hz"):
        create_controller("computed-torque", params, rig(), 10.0)
    with pytest.raises(ControllerError, match="boundary layer"):
        create_controller("sliding-mode", ControllerParams(sliding_mode={"boundary_layer": [0.01, 0.01]}), rig(), 100.0)
    create_controller(
        "sliding-mode",
        ControllerParams(sliding_mode={"boundary_layer": [0.01, 0.01], "switching": "sign"}),
        rig(),
        100.0,
    )
    create_controller("robust-computed-torque", params, rig(), 100.0)
    with pytest.raises(ControllerError, match="linear part"):
        create_controller("robust-computed-torque", params, rig(), 5.0)


# --- docs/domain/control-laws.md#independent-joint-pid PID -----------------------------------------------------------


@pytest.mark.parametrize("variant,kd,ki", [("P", 0.0, 0.0), ("PD", 0.7, 0.0), ("PI", 0.0, 1.5), ("PID", 0.7, 1.5)])
@pytest.mark.parametrize("derivative_on", ["measurement", "error"])
def test_pid_variants_follow_from_zero_gains(variant, kd, ki, derivative_on):
    kp, dt = 3.0, 0.005
    ctrl = PidController(
        PidParams(kp=[kp, 2 * kp], kd=[kd, 2 * kd], ki=[ki, 2 * ki], derivative_on=derivative_on), None, 200.0
    )
    inputs = random_inputs(np.random.default_rng(3), 5)
    ctrl.reset(0.0, *inputs[0])
    integral = np.zeros(2)
    gains = np.array([1.0, 2.0])
    for state, ref in inputs:
        e, ed = _errors(state, ref)
        d = ed if derivative_on == "error" else -state.qd
        want = gains * (kp * e + kd * d) + integral
        assert ctrl.update(ref.t_s, dt, state, ref, NO_SAT) == pytest.approx(want, rel=1e-12, abs=1e-15)
        integral += gains * ki * e * dt


def test_pid_derivative_on_error_differs_from_measurement_by_kd_times_the_reference_speed():
    state, ref = random_inputs(np.random.default_rng(4), 1)[0]
    on_err = PidController(PidParams(kd=[0.8, 0.6], derivative_on="error"), None, 200.0)
    on_meas = PidController(PidParams(kd=[0.8, 0.6], derivative_on="measurement"), None, 200.0)
    diff = on_err.update(0.0, 0.005, state, ref, NO_SAT) - on_meas.update(0.0, 0.005, state, ref, NO_SAT)
    assert diff == pytest.approx(np.array([0.8, 0.6]) * ref.qd, rel=1e-12)
    assert np.all(np.abs(diff) > 0)


def test_pid_gravity_compensation_adds_the_estimates_gravity():
    model = vertical()
    state, ref = random_inputs(np.random.default_rng(5), 1)[0]
    plain = PidController(PidParams(), None, 200.0).update(0.0, 0.005, state, ref, NO_SAT)
    comp = PidController(PidParams(gravity_compensation=True), model, 200.0).update(0.0, 0.005, state, ref, NO_SAT)
    assert comp - plain == pytest.approx(model.gravity(state.q), rel=1e-12)
    assert np.all(np.abs(model.gravity(state.q)) > 0.01)


# --- docs/domain/control-laws.md#feed-forward feed-forward --------------------------------------------------------------------------------


def quintic(t: float):
    """docs/domain/trajectories.md#quintic-point-to-point, 1 s, extended flat beyond its end."""
    q0, qf = np.array([0.1745, 0.7854]), np.array([1.5708, 2.8798])
    s = min(max(t, 0.0), 1.0)
    p = 10 * s**3 - 15 * s**4 + 6 * s**5
    pd = (30 * s**2 - 60 * s**3 + 30 * s**4) if 0.0 <= t <= 1.0 else 0.0
    pdd = (60 * s - 180 * s**2 + 120 * s**3) if 0.0 <= t <= 1.0 else 0.0
    return q0 + (qf - q0) * p, (qf - q0) * pd, (qf - q0) * pdd


def test_feedforward_table_equals_the_online_model_term():
    model = vertical().with_tip_payload(0.0)
    params = FeedforwardParams(friction_sign_band_rad_s=0.0)
    rate = 500.0
    tabled = FeedforwardController(params, model, rate)
    online = FeedforwardController(params, model, rate)
    tabled.prepare(quintic, 0.0, 0.6, rate)
    assert tabled.diagnostics()["table_cycles"] == 301
    rng = np.random.default_rng(6)
    n = 400  # runs past the 0.6 s table: the rest is computed online
    for k in range(n):
        t = k / rate
        q, qd, qdd = quintic(t)
        state = JointState(q=q + rng.normal(0, 0.01, 2), qd=qd + rng.normal(0, 0.05, 2))
        ref = Reference(q=q, qd=qd, qdd=qdd, t_s=t)
        a = tabled.update(t, 1 / rate, state, ref, NO_SAT)
        b = online.update(t, 1 / rate, state, ref, NO_SAT)
        assert a == pytest.approx(b, rel=1e-12, abs=1e-13)
    d = tabled.diagnostics()
    assert d["table_hits"] == 301 and d["online_cycles"] == n - 301
    # with zero error the output is τ_model itself: the estimate's inverse dynamics at the reference
    q, qd, qdd = quintic(0.3)
    ref = Reference(q=q, qd=qd, qdd=qdd, t_s=0.3)
    ff = FeedforwardController(params, model, rate)
    ff.prepare(quintic, 0.0, 0.6, rate)
    assert ff.update(0.3, 0.0, JointState(q.copy(), qd.copy()), ref, NO_SAT) == pytest.approx(
        model.inverse_dynamics(q, qd, qdd), rel=1e-12
    )
    # off the table's grid the reference is used online (still exact)
    t = 0.3 + 0.4 / rate
    q, qd, qdd = quintic(t)
    assert ff.update(t, 0.0, JointState(q.copy(), qd.copy()), Reference(q, qd, qdd, t), NO_SAT) == pytest.approx(
        model.inverse_dynamics(q, qd, qdd), rel=1e-12
    )
    assert ff.diagnostics()["online_cycles"] == 1


def test_feedforward_prepare_refuses_bad_arguments():
    ff = FeedforwardController(FeedforwardParams(), rig(), 100.0)
    with pytest.raises(ControllerError, match="rate_hz"):
        ff.prepare(quintic, 0.0, 1.0, 0.0)
    with pytest.raises(ControllerError, match="3 arrays of 2"):
        ff.prepare(lambda t: (np.zeros(3), np.zeros(2), np.zeros(2)), 0.0, 1.0, 100.0)
    capped = FeedforwardController(FeedforwardParams(max_table_cycles=10), rig(), 100.0)
    capped.prepare(quintic, 0.0, 1.0, 100.0)
    assert capped.diagnostics()["table_cycles"] == 10


# --- docs/domain/control-laws.md#computed-torque computed torque -----------------------------------------------------


def test_computed_torque_is_the_estimates_inverse_dynamics_of_the_outer_loop_acceleration():
    model = vertical()
    kp, kv = np.array([100.0, 64.0]), np.array([20.0, 16.0])
    ctrl = ComputedTorqueController(
        ComputedTorqueParams(kp=list(kp), kv=list(kv), ki=[0.0, 0.0], friction_sign_band_rad_s=0.0), model, 1000.0
    )
    for state, ref in random_inputs(np.random.default_rng(7), 20):
        e, ed = _errors(state, ref)
        a = ref.qdd + kv * ed + kp * e
        assert ctrl.update(0.0, 0.001, state, ref, NO_SAT) == pytest.approx(
            model.inverse_dynamics(state.q, state.qd, a), rel=1e-12
        )


def test_computed_torque_friction_options():
    model = rig()
    state, ref = random_inputs(np.random.default_rng(8), 1)[0]
    base = dict(ki=[0.0, 0.0], friction_sign_band_rad_s=0.0)
    with_f = ComputedTorqueController(ComputedTorqueParams(**base), model, 1000.0).update(0, 0.001, state, ref, NO_SAT)
    without = ComputedTorqueController(ComputedTorqueParams(**base, include_friction=False), model, 1000.0).update(
        0, 0.001, state, ref, NO_SAT
    )
    by_ref = ComputedTorqueController(ComputedTorqueParams(**base, friction_speed="reference"), model, 1000.0).update(
        0, 0.001, state, ref, NO_SAT
    )
    assert with_f - without == pytest.approx(model.friction(state.qd), rel=1e-12)
    assert by_ref - without == pytest.approx(model.friction(ref.qd), rel=1e-12)
    # the smooth sign: inside the band the Coulomb term is linear in the speed, never a jump
    smooth = ComputedTorqueController(ComputedTorqueParams(ki=[0.0, 0.0], friction_sign_band_rad_s=0.05), model, 1000.0)
    slow = JointState(q=state.q, qd=np.array([0.01, -0.02]))
    zero_speed = JointState(q=state.q, qd=np.zeros(2))
    nofric = ComputedTorqueController(ComputedTorqueParams(**base, include_friction=False), model, 1000.0)
    f = smooth.update(0, 0.001, slow, ref, NO_SAT) - nofric.update(0, 0.001, slow, ref, NO_SAT)
    assert f == pytest.approx(np.array([0.09 * 0.01 / 0.05 + 0.01 * 0.01, -0.10 * 0.02 / 0.05 - 0.01 * 0.02]), rel=1e-9)
    f0 = smooth.update(0, 0.001, zero_speed, ref, NO_SAT) - nofric.update(0, 0.001, zero_speed, ref, NO_SAT)
    assert f0 == pytest.approx([0.0, 0.0], abs=1e-15)


# --- docs/domain/control-laws.md#sliding-mode sliding mode -----------------------------------------------------------


def test_sliding_mode_inside_the_boundary_layer_equals_computed_torque_with_the_equivalent_gains():
    model = vertical()
    lam, q, f, phi = np.array([5.0, 4.0]), np.array([3.0, 6.0]), np.array([2.0, 1.0]), np.array([0.4, 0.7])
    smc = SlidingModeController(
        SlidingModeParams(lam=list(lam), q=list(q), disturbance_bound=list(f), boundary_layer=list(phi)), model, 1000.0
    )
    qt = q + f
    kv, kp = lam + qt / phi, qt * lam / phi
    assert smc.equivalent_gains() == (pytest.approx(list(kv)), pytest.approx(list(kp)))
    ct = ComputedTorqueController(ComputedTorqueParams(kp=list(kp), kv=list(kv), ki=[0.0, 0.0]), model, 1000.0)
    rng = np.random.default_rng(9)
    inside = outside = 0
    for state, ref in random_inputs(rng, 200):
        e, ed = _errors(state, ref)
        sigma = lam * e + ed
        t_smc = smc.update(0.0, 0.001, state, ref, NO_SAT)
        assert smc.diagnostics()["sigma_1_rad_s"] == pytest.approx(sigma[0])
        if np.all(np.abs(sigma) <= phi):
            inside += 1
            assert t_smc == pytest.approx(ct.update(0.0, 0.001, state, ref, NO_SAT), rel=1e-10, abs=1e-12)
        else:
            outside += 1
            a = ref.qdd + lam * ed + qt * np.clip(sigma / phi, -1.0, 1.0)
            assert t_smc == pytest.approx(model.inverse_dynamics(state.q, state.qd, a), rel=1e-10)
    assert inside > 5 and outside > 5


def test_sliding_mode_sign_switching_uses_the_full_gain_off_the_surface():
    model = sepa("normal")
    lam, qt = 5.0, 7.0
    smc = SlidingModeController(
        SlidingModeParams(lam=[lam, lam], q=[4.0, 4.0], disturbance_bound=[3.0, 3.0], switching="sign"), model, 1000.0
    )
    for state, ref in random_inputs(np.random.default_rng(10), 20):
        e, ed = _errors(state, ref)
        a = ref.qdd + lam * ed + qt * np.sign(lam * e + ed)
        assert smc.update(0.0, 0.001, state, ref, NO_SAT) == pytest.approx(
            model.inverse_dynamics(state.q, state.qd, a), rel=1e-12
        )


# --- docs/domain/control-laws.md#robust-computed-torque robust computed torque ---------------------------------------


@pytest.mark.parametrize("include_coriolis", [True, False])
def test_robust_computed_torque_formula_and_the_variant_without_coriolis(include_coriolis):
    model = sepa("redundant")
    k, lam, q, alpha = np.array([9.0, 8.0]), np.array([10.0, 10.0]), np.array([5.0, 8.0]), 0.7
    ctrl = RobustComputedTorqueController(
        RobustComputedTorqueParams(k=list(k), lam=list(lam), q=list(q), alpha=alpha, include_coriolis=include_coriolis),
        model,
        100.0,
    )
    for state, ref in random_inputs(np.random.default_rng(11), 20):
        e, ed = _errors(state, ref)
        sigma = lam * e + ed
        a = ref.qdd + (k + lam) * ed + k * lam * e + q * np.abs(sigma) ** alpha * np.sign(sigma)
        want = model.inverse_dynamics(state.q, state.qd, a)
        if not include_coriolis:
            want = want - model.coriolis(state.q, state.qd)
        assert ctrl.update(0.0, 0.01, state, ref, NO_SAT) == pytest.approx(want, rel=1e-12)


# --- docs/domain/control-laws.md#nonlinear-pid nonlinear PID -----------------------------------------------------------------------------


@pytest.mark.parametrize("shape", [hyperbolic_gain, sigmoidal_gain], ids=["hyperbolic", "sigmoidal"])
def test_nonlinear_pid_gain_shapes_are_even_start_at_k0_and_saturate_at_k0_plus_k1(shape):
    k0, k1, k2 = 0.5, 0.7, 1.3
    assert shape(0.0, k0, k1, k2)[0] == pytest.approx(k0, abs=1e-15)
    for big in (50.0, 1e3, 1e6, 1e300, math.inf):
        g, slope = shape(big, k0, k1, k2)
        assert g == pytest.approx(k0 + k1, rel=1e-12) and math.isfinite(slope)
        assert shape(-big, k0, k1, k2) == (g, slope)
    es = np.linspace(0.0, 5.0, 200)
    gains = [shape(e, k0, k1, k2)[0] for e in es]
    assert np.all(np.diff(gains) >= 0)  # monotone in |e| between K0 and K0 + K1
    for e in np.linspace(-3.0, 3.0, 41):
        assert shape(e, k0, k1, k2) == shape(-e, k0, k1, k2)  # even
        h = 1e-6  # d(K(e)·e)/de against a central difference
        num = ((e + h) * shape(e + h, k0, k1, k2)[0] - (e - h) * shape(e - h, k0, k1, k2)[0]) / (2 * h)
        assert shape(e, k0, k1, k2)[1] == pytest.approx(num, rel=1e-6, abs=1e-8)


def test_the_printed_sigmoid_would_be_odd_the_implemented_one_is_even():
    k0, k1, k2 = 0.3, 0.8, 2.0  # a gain growing from 0.3 to 1.1
    printed = lambda e: k0 + k1 * (2 / (1 + math.exp(-k2 * e)) - 1)  # noqa: E731 - the source's typo
    assert printed(-2.0) < 0.0 < sigmoidal_gain(-2.0, k0, k1, k2)[0]
    assert sigmoidal_gain(-2.0, k0, k1, k2)[0] == pytest.approx(printed(2.0))


@pytest.mark.parametrize("shape", ["hyperbolic", "sigmoidal"])
def test_nonlinear_pid_output_uses_the_chain_rule_derivative(shape):
    p = NonlinearPidParams(
        shape=shape, k0=[0.5, 0.4], k1=[0.5, 0.9], k2=[1.7, 3.0], kp=[3.0, 2.0], kv=[1.0, 0.5], ki=[0.3, 0.2]
    )
    ctrl = NonlinearPidController(p, None, 200.0)
    fn = hyperbolic_gain if shape == "hyperbolic" else sigmoidal_gain
    inputs = random_inputs(np.random.default_rng(12), 10)
    ctrl.reset(0.0, *inputs[0])
    integral = np.zeros(2)
    for state, ref in inputs:
        e, ed = _errors(state, ref)
        ks = [fn(e[j], p.k0[j], p.k1[j], p.k2[j]) for j in range(2)]
        et = np.array([ks[j][0] * e[j] for j in range(2)])
        det = np.array([ks[j][1] * ed[j] for j in range(2)])
        want = np.array(p.kp) * et + np.array(p.kv) * det + integral
        assert ctrl.update(0.0, 0.005, state, ref, NO_SAT) == pytest.approx(want, rel=1e-12)
        integral += np.array(p.ki) * et * 0.005
    big = JointState(q=np.zeros(2), qd=np.zeros(2))
    huge_ref = Reference(q=np.array([1e6, -1e300]), qd=np.array([1.0, 1.0]), qdd=np.zeros(2), t_s=0.0)
    assert np.all(np.isfinite(ctrl.update(0.0, 0.005, big, huge_ref, NO_SAT)))


# --- docs/domain/control-laws.md#modulated-pd modulated PD ------------------------------------------------------------------------------


def test_modulated_pd_damping_is_never_negative_for_large_errors():
    p = ModulatedPdParams(k0=[3.0, 3.0], k1=[4.0, 4.0], b0=[20.0, 20.0], b1=[5.0, 5.0])
    ctrl = ModulatedPdController(p, None, 200.0)
    q = np.array([0.5, 2.0])
    speed = np.array([1.5, -2.5])
    for err in np.concatenate([np.linspace(-100.0, 100.0, 401), [1e6, -1e9]]):
        ref = Reference(q=q + err, qd=np.zeros(2), qdd=np.zeros(2), t_s=0.0)
        moving = ctrl.update(0.0, 0.005, JointState(q, speed), ref, NO_SAT)
        damping = np.array([ctrl.diagnostics()["damping_1_nms"], ctrl.diagnostics()["damping_2_nms"]])
        want = max(0.0, 20.0 - 5.0 * abs(err))  # the source's b0 − b1|e|, floored at 0
        assert damping == pytest.approx([want, want], abs=1e-12)
        assert ctrl.damping(err, 0) == damping[0]
        assert moving == pytest.approx((3.0 + 4.0 * abs(err)) * err - damping * speed, rel=1e-12)
        if abs(err) > 4.0:  # beyond b0/b1 the unclamped damping would push along the motion
            still = ctrl.update(0.0, 0.005, JointState(q, np.zeros(2)), ref, NO_SAT)
            assert np.array_equal(moving, still)
    floor = ModulatedPdController(p.model_copy(update={"min_damping": [0.5, 1.0]}), None, 200.0)
    assert floor.damping(10.0, 0) == 0.5 and floor.damping(-10.0, 1) == 1.0 and floor.damping(0.0, 0) == 20.0


# --- docs/domain/control-laws.md#phase-plane-pd phase-plane PD ----------------------------------------------------------------------------


def test_phase_plane_pd_omega_doubles_on_the_line_and_stays_bounded_for_huge_speeds():
    p = PhasePlanePdParams(
        kp=[9.0, 9.0], kv=[4.5, 4.5], lam=[2.0, 2.0], k=[2.0, 2.0], max_exponent=6.0, gravity_compensation=False
    )
    ctrl = PhasePlanePdController(p, None, 1000.0)
    assert ctrl.omega(0.5, 1.0, 0) == pytest.approx(2.0)  # λ|e| = |θ̇|
    assert ctrl.omega(3.0, 0.0, 0) == pytest.approx(1.0 + math.exp(-12.0))  # far: least damping
    q = np.array([0.5, 2.0])
    for speed in (1e3, 1e6, 1e12, 1e100, 1e300):
        ref = Reference(q=q + 0.1, qd=np.zeros(2), qdd=np.zeros(2), t_s=0.0)
        tau = ctrl.update(0.0, 0.001, JointState(q, np.array([speed, -speed])), ref, NO_SAT)
        assert np.all(np.isfinite(tau))
        omega = ctrl.diagnostics()["omega_1"]
        assert omega == pytest.approx(1.0 + math.exp(6.0))
        assert tau[0] == pytest.approx(9.0 * 0.1 - omega * 4.5 * speed, rel=1e-12)
        assert np.sign(tau) @ np.array([speed, -speed]) < 0  # braking
    for e, w in ((0.0, 1e308), (1e308, 0.0), (-1e308, -1e308)):
        assert math.isfinite(ctrl.omega(e, w, 1)) and ctrl.omega(e, w, 1) >= 1.0


def test_phase_plane_pd_law_with_gravity():
    model = vertical()
    p = PhasePlanePdParams(kp=[9.0, 7.0], kv=[4.5, 3.0], lam=[2.0, 1.5], k=[2.0, 3.0])
    ctrl = PhasePlanePdController(p, model, 1000.0)
    for state, ref in random_inputs(np.random.default_rng(13), 20):
        e = ref.q - state.q
        psi = np.array(p.lam) * np.abs(e) - np.abs(state.qd)
        omega = 1.0 + np.exp(np.minimum(-np.array(p.k) * psi, 4.0))
        want = np.array(p.kp) * e - omega * np.array(p.kv) * state.qd + model.gravity(state.q)
        assert ctrl.update(0.0, 0.001, state, ref, NO_SAT) == pytest.approx(want, rel=1e-12)


# --- integrals: anti-windup, clamp, bumpless start -------------------------------------------------


def integral_laws(model):
    """(law, controller factory taking anti_windup, diagnostics key of joint 1's integral)."""
    return [
        (
            "pid",
            lambda aw, lim=None: PidController(
                PidParams(ki=[2.0, 2.0], anti_windup=aw, integral_limit_nm=lim), None, 200.0
            ),
            "integral_1_nm",
        ),
        (
            "feedforward",
            lambda aw, lim=None: FeedforwardController(
                FeedforwardParams(anti_windup=aw, integral_limit_nm=lim), model, 200.0
            ),
            "integral_1_nm",
        ),
        (
            "computed-torque",
            lambda aw, lim=None: ComputedTorqueController(
                ComputedTorqueParams(anti_windup=aw, integral_limit_rad_s2=lim), model, 200.0
            ),
            "integral_1_rad_s2",
        ),
        (
            "nonlinear-pid",
            lambda aw, lim=None: NonlinearPidController(
                NonlinearPidParams(anti_windup=aw, integral_limit_nm=lim), None, 200.0
            ),
            "integral_1_nm",
        ),
        (
            "phase-plane-pd",
            lambda aw, lim=None: PhasePlanePdController(
                PhasePlanePdParams(ki=[1.0, 1.0], anti_windup=aw, integral_limit_nm=lim), model, 200.0
            ),
            "integral_1_nm",
        ),
    ]


def _constant_error_inputs(err):
    q = np.array([0.8, 2.4])
    return JointState(q=q, qd=np.zeros(2)), Reference(
        q=q + np.asarray(err, float), qd=np.zeros(2), qdd=np.zeros(2), t_s=0.0
    )


@pytest.mark.parametrize("law", [x[0] for x in integral_laws(rig())])
def test_anti_windup_holds_the_integral_while_saturated_and_winds_up_when_disabled(law):
    make, key = {n: (f, k) for n, f, k in integral_laws(rig())}[law]
    state, ref = _constant_error_inputs([0.3, 0.3])  # positive error -> positive output
    held, wound = make(True), make(False)
    for ctrl in (held, wound):
        ctrl.reset(0.0, state, ref)
        for _ in range(3):  # unsaturated: integrates
            ctrl.update(0.0, 0.005, state, ref, NO_SAT)
    start = held.diagnostics()[key]
    assert start > 0.0 and wound.diagnostics()[key] == pytest.approx(start)
    for _ in range(200):
        out = held.update(0.0, 0.005, state, ref, ALL_SAT)
        wound.update(0.0, 0.005, state, ref, ALL_SAT)
    assert out[0] > 0.0
    assert held.diagnostics()[key] == start  # frozen exactly
    assert wound.diagnostics()[key] > 20.0 * start  # wound up against the clamp
    # saturated, but the error reverses: integrating now pulls the output out of the clamp
    state_b, ref_b = _constant_error_inputs([-0.3, -0.3])
    held.update(0.0, 0.005, state_b, ref_b, ALL_SAT)
    held.update(0.0, 0.005, state_b, ref_b, ALL_SAT)
    assert held.diagnostics()[key] < start


@pytest.mark.parametrize("law", [x[0] for x in integral_laws(rig())])
def test_integral_limit_clamps_the_integral_term(law):
    make, key = {n: (f, k) for n, f, k in integral_laws(rig())}[law]
    ctrl = make(True, 0.05)
    state, ref = _constant_error_inputs([0.5, -0.5])
    ctrl.reset(0.0, state, ref)
    for _ in range(2000):
        ctrl.update(0.0, 0.005, state, ref, NO_SAT)
    d = ctrl.diagnostics()
    assert d[key] == pytest.approx(0.05) and d[key.replace("_1_", "_2_")] == pytest.approx(-0.05)


def _all_laws(model):
    p = ControllerParams(phase_plane_pd={"ki": [0.5, 0.5]})
    return {name: (lambda name=name: create_controller(name, p, model, 200.0)) for name in CONTROLLER_NAMES}


@pytest.mark.parametrize("name", CONTROLLER_NAMES)
def test_bumpless_reset_gives_tau_prev_on_the_first_update_for_laws_with_an_integral(name):
    model = vertical()
    make = _all_laws(model)[name]
    rng = np.random.default_rng(14)
    has_integral = name in ("pid", "feedforward", "computed-torque", "nonlinear-pid", "phase-plane-pd")
    for state, ref in random_inputs(rng, 10):
        tau_prev = rng.uniform(-2.0, 2.0, 2)
        ctrl = make()
        ctrl.reset(ref.t_s, state, ref, tau_prev=tau_prev)
        first = ctrl.update(ref.t_s, 0.005, state, ref, NO_SAT)
        plain = make()
        plain.reset(ref.t_s, state, ref)
        without = plain.update(ref.t_s, 0.005, state, ref, NO_SAT)
        if has_integral:
            assert first == pytest.approx(tau_prev, rel=1e-9, abs=1e-12)
            assert not np.allclose(without, tau_prev)
        else:
            assert first == pytest.approx(without, rel=1e-12)  # no integral: tau_prev cannot be matched
    with pytest.raises(ControllerError, match="tau_prev"):
        make().reset(0.0, state, ref, tau_prev=np.array([1.0, math.nan]))


@pytest.mark.parametrize("name", CONTROLLER_NAMES)
def test_same_inputs_give_the_same_outputs(name):
    model = rig()
    make = _all_laws(model)[name]
    rng = np.random.default_rng(15)
    inputs = random_inputs(rng, 60)
    sats = rng.random((60, 2)) < 0.3

    def run(ctrl):
        ctrl.reset(0.0, *inputs[0], tau_prev=np.array([0.1, -0.1]))
        return np.array([ctrl.update(r.t_s, 0.005, s, r, sat) for (s, r), sat in zip(inputs, sats)])

    a = make()
    first, again, other = run(a), run(a), run(make())
    assert np.array_equal(first, again) and np.array_equal(first, other)
    assert np.all(np.isfinite(first)) and np.ptp(first[:, 0]) > 0
    # the inputs are not modified
    inputs2 = random_inputs(np.random.default_rng(15), 60)
    assert all(np.array_equal(s.q, s2.q) and np.array_equal(r.q, r2.q) for (s, r), (s2, r2) in zip(inputs, inputs2))


def test_feedforward_forgets_its_table_when_the_reference_changes():
    """After forget_reference the model term is computed online for the reference it is given."""
    import numpy as np

    from sepa.controllers import create_controller
    from sepa.controllers.base import JointState, Reference
    from sepa.controllers.params import ControllerParams
    from sepa.robots import rig

    ff = create_controller("feedforward", ControllerParams(name="feedforward"), rig(), 100.0)

    def moving(t):
        return (np.array([1.0 + t, 2.0 + t]), np.array([1.0, 1.0]), np.array([5.0, -5.0]))

    ff.prepare(moving, 0.0, 1.0, 100.0)
    state = JointState(np.array([1.5, 2.5]), np.zeros(2))
    hold = Reference(np.array([1.5, 2.5]), np.zeros(2), np.zeros(2), 0.5)  # a hold at t = 0.5 s
    stale = ff.update(0.5, 0.01, state, hold, np.zeros(2, bool))
    ff.forget_reference()
    fresh = ff.update(0.5, 0.01, state, hold, np.zeros(2, bool))
    expected = rig().friction(np.zeros(2))  # at rest, on the reference: only F̂(0) = 0 remains
    assert np.allclose(fresh, expected, atol=1e-9)
    assert not np.allclose(stale, fresh)
