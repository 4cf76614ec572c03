"""Closed-loop behaviour of the control laws on simulated robots (sepa.robots models).

The plant is integrated with RK4 at 1 ms in lockstep with the controller (zero-order hold of the
torque over each control period); the controller sees the exact state.  No drivers, no clocks.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
import scipy.linalg

from sepa.controllers import (
    ComputedTorqueController,
    ComputedTorqueParams,
    JointState,
    PhasePlanePdController,
    PhasePlanePdParams,
    PidController,
    PidParams,
    Reference,
    RobustComputedTorqueController,
    RobustComputedTorqueParams,
    SlidingModeController,
    SlidingModeParams,
)
from sepa.controllers.robust_computed_torque import reaching_time_bound_s
from sepa.controllers.units import source_gains_to_params
from sepa.robots import CoefficientModelParams, rig, sepa

SIM_DT_S = 1e-3
WRONG_MODEL = CoefficientModelParams(a11=2.1587, a22=1.82, a12=0.7, b=0.7)


def sepa_sim(mode: str):
    """The controller-simulation robots of docs/domain/robots.md#controller-study-coefficients: m = 1 kg, L = 0.5 m, m_m = 0.5 kg."""
    return sepa(mode, 1.0, 0.5, 0.0 if mode == "normal" else 0.5)


def sine_reference(omega: float):
    def sample(t: float):
        c, s = math.cos(omega * t), math.sin(omega * t)
        q = np.array([math.pi / 2 - math.pi / 4 * c, math.pi - math.pi / 4 * c])
        qd = np.array([math.pi / 4 * omega * s] * 2)
        qdd = np.array([math.pi / 4 * omega * omega * c] * 2)
        return q, qd, qdd

    return sample


def constant_reference(q):
    q = np.asarray(q, float)
    zero = np.zeros(2)
    return lambda t: (q.copy(), zero.copy(), zero.copy())


def rk4_step(plant, q, qd, tau, h):
    def f(q_, qd_):
        return qd_, plant.forward_dynamics(q_, qd_, tau)

    k1q, k1v = f(q, qd)
    k2q, k2v = f(q + 0.5 * h * k1q, qd + 0.5 * h * k1v)
    k3q, k3v = f(q + 0.5 * h * k2q, qd + 0.5 * h * k2v)
    k4q, k4v = f(q + h * k3q, qd + h * k3v)
    return (q + h / 6.0 * (k1q + 2 * k2q + 2 * k3q + k4q), qd + h / 6.0 * (k1v + 2 * k2v + 2 * k3v + k4v))


def simulate(plant, ctrl, reference, q0, qd0, t_end_s, control_period_s=SIM_DT_S, clamp_nm=None):
    """Run the loop; returns dict of arrays sampled at every control cycle (t, q, qd, e, tau, diag)."""
    substeps = int(round(control_period_s / SIM_DT_S))
    q, qd = np.array(q0, float), np.array(qd0, float)
    n = int(round(t_end_s / control_period_s))
    sat = np.zeros(2, bool)
    rq, rqd, rqdd = reference(0.0)
    ctrl.reset(0.0, JointState(q.copy(), qd.copy()), Reference(rq, rqd, rqdd, 0.0))
    out = {k: np.zeros((n, 2)) for k in ("q", "qd", "e", "ed", "tau")}
    out["t"] = np.zeros(n)
    diags = []
    for k in range(n):
        t = k * control_period_s
        rq, rqd, rqdd = reference(t)
        tau = ctrl.update(t, control_period_s, JointState(q.copy(), qd.copy()), Reference(rq, rqd, rqdd, t), sat)
        if clamp_nm is not None:
            applied = np.clip(tau, -clamp_nm, clamp_nm)
            sat = applied != tau
        else:
            applied = tau
        out["t"][k] = t
        out["q"][k], out["qd"][k] = q, qd
        out["e"][k], out["ed"][k] = rq - q, rqd - qd
        out["tau"][k] = tau
        diags.append(ctrl.diagnostics())
        for _ in range(substeps):
            q, qd = rk4_step(plant, q, qd, applied, SIM_DT_S)
    out["diag"] = diags
    return out


# --- computed torque ------------------------------------------------------------------------------


def test_computed_torque_with_exact_model_gives_the_analytic_second_order_error():
    plant, estimate = sepa_sim("serial"), sepa_sim("serial")
    params = ComputedTorqueParams(kp=[100.0, 100.0], kv=[20.0, 20.0], ki=[0.0, 0.0])
    ctrl = ComputedTorqueController(params, estimate, 1000.0)
    ref = sine_reference(math.pi / 4)
    rq, rqd, _ = ref(0.0)
    e0 = 0.2  # joint 1 starts 0.2 rad off; joint 2 starts on the reference
    run = simulate(plant, ctrl, ref, rq - np.array([e0, 0.0]), rqd, 1.5)
    wn = 10.0  # kv² = 4 kp: critically damped, ë + 20 ė + 100 e = 0
    t = run["t"]
    analytic = (e0 + wn * e0 * t) * np.exp(-wn * t)
    assert np.max(np.abs(run["e"][:, 0] - analytic)) < 2e-3 * e0
    # decoupled: joint 2 is not disturbed by joint 1's transient
    assert np.max(np.abs(run["e"][:, 1])) < 1e-4
    assert run["e"][100, 0] > 0.1  # not trivially: e(0.1 s) ≈ 0.147 rad, still far from 0


def test_computed_torque_with_integral_follows_the_third_order_error_dynamics():
    plant, estimate = sepa_sim("redundant"), sepa_sim("redundant")
    kp, kv, ki = 100.0, 20.0, 80.0
    ctrl = ComputedTorqueController(ComputedTorqueParams(kp=[kp, kp], kv=[kv, kv], ki=[ki, ki]), estimate, 1000.0)
    ref = sine_reference(math.pi / 2)
    rq, rqd, _ = ref(0.0)
    e0 = np.array([0.15, -0.1])
    run = simulate(plant, ctrl, ref, rq - e0, rqd, 1.0)
    # x = (∫e, e, ė): x' = A x, companion of s³ + kv s² + kp s + ki
    a = np.array([[0.0, 1.0, 0.0], [0.0, 0.0, 1.0], [-ki, -kp, -kv]])
    for j in range(2):
        x0 = np.array([0.0, e0[j], 0.0])
        analytic = np.array([(scipy.linalg.expm(a * t) @ x0)[1] for t in run["t"][::10]])
        assert np.max(np.abs(run["e"][::10, j] - analytic)) < 3e-3 * abs(e0[j])


@pytest.mark.parametrize("mode", ["normal", "redundant", "serial"])
def test_computed_torque_with_the_wrong_model_tracks_worse_but_bounded(mode):
    plant = sepa_sim(mode)
    params = ComputedTorqueParams()  # the rig gains 100, 20, 80
    ref = sine_reference(math.pi / 4)
    on_ref = ref(0.0)[0]  # the no-initial-error variant: start on the reference
    exact = simulate(plant, ComputedTorqueController(params, sepa_sim(mode), 1000.0), ref, on_ref, [0, 0], 8.0)
    wrong = simulate(
        plant, ComputedTorqueController(params, WRONG_MODEL.build(plant), 1000.0), ref, on_ref, [0, 0], 8.0
    )
    err_exact = np.max(np.abs(exact["e"]))
    err_wrong = np.max(np.abs(wrong["e"]))
    assert err_exact < 1e-5  # rad: only the sampling
    assert err_wrong > 100.0 * err_exact
    assert err_wrong < 0.01  # bounded, rad
    # disturbance-rejection variant: pulled in from (30°, 99°) and held, never worse than the start
    q0 = np.radians([30.0, 99.0])
    dist = simulate(plant, ComputedTorqueController(params, WRONG_MODEL.build(plant), 1000.0), ref, q0, [0, 0], 8.0)
    e0 = np.abs(on_ref - q0)
    assert np.all(np.max(np.abs(dist["e"]), axis=0) <= e0 * 1.001)
    assert np.max(np.abs(dist["e"][dist["t"] > 6.0])) < 0.01
    assert np.all(np.isfinite(dist["tau"]))


# --- sliding mode -----------------------------------------------------------------------------------


def test_sliding_mode_boundary_layer_is_invariant_under_the_wrong_model():
    plant = sepa_sim("normal")
    params = SlidingModeParams(
        lam=[5.0, 5.0], q=[10.0, 10.0], disturbance_bound=[10.0, 10.0], boundary_layer=[0.2, 0.2]
    )
    ctrl = SlidingModeController(params, WRONG_MODEL.build(plant), 1000.0)
    run = simulate(plant, ctrl, sine_reference(math.pi / 4), np.radians([30.0, 99.0]), [0, 0], 6.0)
    sigma = np.array([[d["sigma_1_rad_s"], d["sigma_2_rad_s"]] for d in run["diag"]])
    inside = run["t"] > 1.5
    assert np.max(np.abs(sigma[inside])) < 0.2  # reached the layer and stayed in it
    assert np.max(np.abs(run["e"][inside])) < 0.2 / 5.0  # |e| ≤ φ/Λ once inside


# --- robust computed torque ---------------------------------------------------------------------------


def _first_time_below(t, x, band):
    idx = np.nonzero(np.abs(x) < band)[0]
    assert idx.size, "never reached the band"
    return t[idx[0]]


def test_robust_computed_torque_reaches_the_surface_in_the_power_rate_time_faster_than_linear():
    plant, estimate = sepa_sim("normal"), sepa_sim("normal")
    k, lam, q, alpha = 5.0, 5.0, 3.0, 0.7
    rct = RobustComputedTorqueController(
        RobustComputedTorqueParams(k=[k, k], lam=[lam, lam], q=[q, q], alpha=alpha), estimate, 1000.0
    )
    # the plain linear reaching law σ̇ = −Kσ from the same gains: computed torque Kv = K + Λ, Kp = KΛ
    ct = ComputedTorqueController(
        ComputedTorqueParams(kp=[k * lam] * 2, kv=[k + lam] * 2, ki=[0.0, 0.0]), sepa_sim("normal"), 1000.0
    )
    target = np.array([math.pi / 4, 3 * math.pi / 4])
    e0 = np.array([0.3, -0.2])
    ref = constant_reference(target)
    band = 1e-3
    r = simulate(plant, rct, ref, target - e0, [0, 0], 2.5)
    c = simulate(plant, ct, ref, target - e0, [0, 0], 2.5)
    for j in range(2):
        sigma0 = lam * e0[j]
        sig_r = lam * r["e"][:, j] + r["ed"][:, j]
        sig_c = lam * c["e"][:, j] + c["ed"][:, j]
        t_r = _first_time_below(r["t"], sig_r, band)
        t_c = _first_time_below(c["t"], sig_c, band)
        bound = reaching_time_bound_s(sigma0, k, q, alpha, band)
        assert 0.9 * bound <= t_r <= 1.05 * bound + 2e-3
        assert t_r < reaching_time_bound_s(sigma0, k, q, alpha)  # finite time to σ = 0 bounds the band time
        assert abs(t_c - math.log(abs(sigma0) / band) / k) < 0.05 * t_c
        assert t_c > 1.8 * t_r
        # once on the surface it stays there (little chattering)
        assert np.max(np.abs(sig_r[r["t"] > t_r + 0.05])) < band


# --- phase-plane PD -------------------------------------------------------------------------------


def _overshoot(run, step):
    """Largest excursion past the target along the step direction, as a fraction of |step|."""
    over = []
    for j in range(2):
        if step[j] == 0.0:
            continue
        past = -run["e"][:, j] * math.copysign(1.0, step[j])
        over.append(max(0.0, float(np.max(past))) / abs(step[j]))
    return max(over)


@pytest.mark.parametrize("size", [0.1, 0.4, 1.0])
def test_phase_plane_pd_steps_have_no_overshoot_while_plain_pd_overshoots(size):
    plant, estimate = sepa_sim("normal"), sepa_sim("normal")
    start = np.array([math.pi / 4, 3 * math.pi / 4])
    step = np.array([size, size])
    ppd = PhasePlanePdController(
        PhasePlanePdParams(kp=[9.0, 9.0], kv=[4.5, 4.5], lam=[2.0, 2.0], k=[2.0, 2.0]), estimate, 1000.0
    )
    pd = PidController(PidParams(kp=[9.0, 9.0], kd=[4.5, 4.5], ki=[0.0, 0.0]), None, 1000.0)
    ref = constant_reference(start + step)
    run_ppd = simulate(plant, ppd, ref, start, [0, 0], 6.0)
    run_pd = simulate(plant, pd, ref, start, [0, 0], 6.0)
    assert _overshoot(run_ppd, step) < 0.005
    assert _overshoot(run_pd, step) > 0.03
    assert np.max(np.abs(run_ppd["e"][-1])) < 0.02 * size  # and it does get there
    omega = np.array([[d["omega_1"], d["omega_2"]] for d in run_ppd["diag"]])
    assert np.all(omega >= 1.0) and np.all(omega <= 1.0 + math.exp(4.0) + 1e-9)


@pytest.mark.parametrize("size", [0.2, 0.6])
def test_phase_plane_pd_rig_gains_converted_from_volts_do_not_overshoot_on_the_rig(size):
    plant, estimate = rig(), rig()
    gains = source_gains_to_params("phase-plane-pd", speed_signal="tach")
    ppd = PhasePlanePdController(PhasePlanePdParams(**gains), estimate, 200.0)
    pd = PidController(PidParams(kp=gains["kp"], kd=gains["kv"], ki=[0.0, 0.0]), None, 200.0)
    start = np.array([math.pi / 2, math.pi])
    step = np.array([size, -size / 2])
    ref = constant_reference(start + step)
    run_ppd = simulate(plant, ppd, ref, start, [0, 0], 8.0, control_period_s=0.005)
    run_pd = simulate(plant, pd, ref, start, [0, 0], 8.0, control_period_s=0.005)
    assert _overshoot(run_ppd, step) < 0.01
    assert _overshoot(run_pd, step) > 0.03
    # dry friction leaves a small offset, at most f / Kp per joint
    assert np.all(np.abs(run_ppd["e"][-1]) <= np.array([0.09, 0.10]) / np.array(gains["kp"]) + 1e-3)


# --- anti-windup in the loop ----------------------------------------------------------------------


def test_anti_windup_reduces_the_overshoot_after_saturation():
    plant = rig()
    start = np.array([math.pi / 2, math.pi])
    ref = constant_reference(start + np.array([1.0, 0.5]))
    runs = {}
    for aw in (True, False):
        params = PidParams(kp=[3.0, 3.0], kd=[0.5, 0.5], ki=[3.0, 3.0], anti_windup=aw)
        runs[aw] = simulate(
            plant, PidController(params, None, 200.0), ref, start, [0, 0], 6.0, control_period_s=0.005, clamp_nm=0.4
        )
    step = np.array([1.0, 0.5])
    assert _overshoot(runs[False], step) > 2.0 * _overshoot(runs[True], step)
    integral = np.array([[d["integral_1_nm"], d["integral_2_nm"]] for d in runs[True]["diag"]])
    wound = np.array([[d["integral_1_nm"], d["integral_2_nm"]] for d in runs[False]["diag"]])
    assert np.max(np.abs(integral)) < 0.5 * np.max(np.abs(wound))
