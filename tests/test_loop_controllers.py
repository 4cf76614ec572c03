"""The control laws through the whole loop on the simulator: signals, guards, output stage, the
simulated rig or SEPA robot in lockstep, the real recorder, errors computed from the MCAP log.

Bounds were measured on this code (lockstep, seed 1 on the rig, ideal SEPA plants) and carry
about a factor 2 of margin; the measured values are quoted next to each bound.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from _loop_helpers import SEPA_MODES, config_path, run_loop, sepa_config, tracking

from sepa.cli import main as sepa_main
from sepa.config import load_config
from sepa.controllers import CONTROLLER_NAMES
from sepa.controllers.robust_computed_torque import reaching_time_bound_s
from sepa.errors import UsageError
from sepa.states import STATE_CODES

EXACT_MODEL = 'controller.model={form="nominal"}'  # replaces the SEPA files' wrong-model table

#: law -> (RMS bound, max |error| bound) per joint, rad, on the default rig, medium sine, 2 s.
#: Measured RMS / max (joint 1, joint 2):
#:   pid 0.030/0.038, 0.042/0.051          feedforward 0.0026/0.0029, 0.0061/0.0067
#:   computed-torque 0.0030/0.0027, 0.0076/0.0074   sliding-mode 0.0029/0.0025, 0.0071/0.0060
#:   robust-computed-torque 0.0022/0.0020, 0.0057/0.0056
#:   nonlinear-pid 0.060/0.076, 0.082/0.097   modulated-pd 0.088/0.093, 0.116/0.124
#:   phase-plane-pd 0.169/0.209, 0.309/0.382 (a set-point law with the rig's low gains)
RIG_SINE_BOUNDS = {
    "pid": (0.06, 0.10),
    "feedforward": (0.006, 0.015),
    "computed-torque": (0.006, 0.015),
    "sliding-mode": (0.006, 0.015),
    "robust-computed-torque": (0.005, 0.012),
    "nonlinear-pid": (0.15, 0.20),
    "modulated-pd": (0.18, 0.25),
    "phase-plane-pd": (0.35, 0.60),
}


def test_every_law_has_a_bound():
    assert set(RIG_SINE_BOUNDS) == set(CONTROLLER_NAMES)


@pytest.mark.parametrize("law", CONTROLLER_NAMES)
def test_every_law_tracks_the_medium_sine_on_the_default_rig(tmp_path, law):
    # the phase-plane PD is a set-point law: it lags a moving reference by up to 0.45 rad, which the
    # default following-error band (0.2 rad + 0.1 s·|θ̇d|) trips on, so its band is widened here
    wide = ["limits.following_error_per_rad_s=1.0"] if law == "phase-plane-pd" else []
    run = run_loop(tmp_path, overrides=[f"controller.name={law}", *wide], duration_s=2.0)
    s = run.summary
    assert s["trips"] == [] and s["state"] == "completed"
    assert run.log.metadata["sepa"]["controller"] == law
    rms_bound, max_bound = RIG_SINE_BOUNDS[law]
    for j in range(2):
        assert s["joints"][j]["rms_error_rad"] < rms_bound, (law, s["joints"])
        assert s["joints"][j]["max_error_rad"] < max_bound, (law, s["joints"])
    # it really moved along the sine (θ1d goes from π/4 to π/2 in 2 s), within the error bound
    tr = tracking(run.cycles)
    ref_moved = tr["q_ref_rad"][-1] - tr["q_ref_rad"][0]
    assert ref_moved == pytest.approx([math.pi / 4, math.pi / 4], abs=1e-6)
    assert np.all(tr["q_raw_rad"][-1] - tr["q_raw_rad"][0] > ref_moved - max_bound)


@pytest.mark.parametrize("mode", SEPA_MODES)
def test_computed_torque_with_the_exact_model_decouples_on_the_ideal_plant(tmp_path, mode):
    # exact model on the ideal plant: only sampling is left (measured RMS ≈ 1.8e-5 rad on every
    # mode); the deliberately wrong model leaves 2e-4 … 1.6e-3 rad
    exact = run_loop(
        tmp_path / "exact", sepa_config(mode), ["controller.name=computed-torque", EXACT_MODEL], duration_s=2.0
    )
    wrong = run_loop(tmp_path / "wrong", sepa_config(mode), ["controller.name=computed-torque"], duration_s=2.0)
    for run in (exact, wrong):
        assert run.summary["trips"] == [] and run.summary["state"] == "completed"
    true_model = exact.rt.driver.true_model
    est = exact.rt.estimate
    assert (est.a11, est.a22, est.a12, est.b) == pytest.approx(
        (true_model.a11, true_model.a22, true_model.a12, true_model.b)
    )
    e_exact = max(j["rms_error_rad"] for j in exact.summary["joints"])
    e_wrong = max(j["rms_error_rad"] for j in wrong.summary["joints"])
    assert e_exact < 5e-5
    assert e_exact < 0.1 * e_wrong
    assert max(j["max_error_rad"] for j in exact.summary["joints"]) < 1e-4


@pytest.mark.parametrize("mode", SEPA_MODES)
def test_robust_law_tracks_the_slow_sine_against_the_wrong_model(tmp_path, mode):
    # measured max |error| 2.1e-4 (normal), 2.1e-4 (redundant), 6.8e-4 (serial) rad over 2 s
    run = run_loop(tmp_path, sepa_config(mode), duration_s=2.0)
    s = run.summary
    assert s["trips"] == [] and s["state"] == "completed"
    assert run.rt.cfg.controller.name == "robust-computed-torque"
    assert run.rt.cfg.controller.model.form == "coefficients"
    assert max(j["max_error_rad"] for j in s["joints"]) < 2e-3


@pytest.mark.parametrize("mode", SEPA_MODES)
def test_robust_law_reaches_the_sliding_surface_in_finite_time(tmp_path, mode):
    """From θ = (30°, 99°) against the wrong model: σ = Λe + ė (Λ = 5 1/s) starts at 1.31 and
    3.14 rad/s; |σ| < 0.01 rad/s is reached by 1.02 s on every joint and mode (the exact-model
    reaching-law bound is 0.45 / 0.57 s), stays below 0.05 after, and |e| < 3.1e-4 rad after 2 s."""
    q0 = (math.radians(30.0), math.radians(99.0))
    # a deliberately disturbed start: tracking begins with the error (no approach move first)
    run = run_loop(
        tmp_path,
        sepa_config(mode),
        [f"sim.initial_q_rad=[{q0[0]!r}, {q0[1]!r}]", "trajectory.start_tolerance_rad=1.0"],
        duration_s=2.5,
    )
    assert run.summary["trips"] == []
    p = run.rt.cfg.controller.robust_computed_torque
    tr = tracking(run.cycles)
    t = tr["t_s"]
    sigma = np.asarray(p.lam) * tr["error_rad"] + tr["error_rate_rad_s"]
    for j in range(2):
        sigma0 = sigma[0, j]
        assert abs(sigma0) > 1.0  # far off the surface at the start
        bound = reaching_time_bound_s(sigma0, p.k[j], p.q[j], p.alpha, band=0.01)
        assert 0.3 < bound < 0.7
        reached = np.nonzero(np.abs(sigma[:, j]) < 0.01)[0]
        assert len(reached), f"joint {j + 1} never reached the surface"
        k = int(reached[0])
        assert t[k] < 1.5, (mode, j, t[k], bound)
        assert np.max(np.abs(sigma[k:, j])) < 0.1
    late = t >= 2.0
    assert np.max(np.abs(tr["error_rad"][late])) < 1e-3


STEPS = [
    "trajectory.kind=steps",
    "trajectory.start_hold_s=0.2",
    "trajectory.targets_rad=[[1.2, 2.7]]",
    "trajectory.hold_s=4.0",
]
PLAIN_PD_SEPA = [
    "controller.name=pid",
    "controller.pid.kp=[9.0, 9.0]",
    "controller.pid.kd=[4.5, 4.5]",
    "controller.pid.ki=[0.0, 0.0]",
    "controller.pid.derivative_on=measurement",
]


@pytest.mark.parametrize("mode, tolerance_pct", [("normal", 0.5), ("redundant", 0.5), ("serial", 2.0)])
def test_phase_plane_pd_steps_do_not_overshoot_where_a_plain_pd_does(tmp_path, mode, tolerance_pct):
    """The source's simulation gains (Kp 9, Kv 4.5, λ 2, k 2) on a 0.41 / 0.34 rad step: measured
    overshoot 0 % (normal, redundant) and 1.2 % / 0 % (serial, where a22 is small and the coupling
    is strong); the plain PD with the same Kp and Kv overshoots 13 % / 9 % (normal), 13 % / 14 %
    (redundant), 24 % / 1 % (serial)."""
    ppd = run_loop(tmp_path / "ppd", sepa_config(mode), STEPS + ["controller.name=phase-plane-pd"], duration_s=3.0)
    pd = run_loop(tmp_path / "pd", sepa_config(mode), STEPS + PLAIN_PD_SEPA, duration_s=3.0)
    for run in (ppd, pd):
        assert run.summary["trips"] == []
        assert len(run.summary["steps"]) == 1
    gains = ppd.rt.cfg.controller.phase_plane_pd
    assert (gains.kp, gains.kv, gains.lam, gains.k) == ([9.0, 9.0], [4.5, 4.5], [2.0, 2.0], [2.0, 2.0])
    over_ppd = ppd.summary["steps"][0]["overshoot_pct"]
    over_pd = pd.summary["steps"][0]["overshoot_pct"]
    assert max(over_ppd) <= tolerance_pct, over_ppd
    assert max(over_pd) > 5.0, over_pd
    # the phase-plane law reaches the target (it is not overshoot-free by never arriving)
    final = ppd.cycles["q_raw_rad"][-1]
    assert np.all(np.abs(final - np.array([1.2, 2.7])) < 0.05 * np.array([0.41, 0.34]))


def test_phase_plane_pd_on_the_rig_steps_config_does_not_overshoot(tmp_path):
    # the rig set (Kp 4.65 / 2.79, Kv 0.517 N·m·s/rad, λ 0.630, k 5.35): measured 0 % / 0 %;
    # a plain PD with the same Kp and Kd = Kv overshoots 7.4 % on joint 1 (friction damps joint 2)
    cfg = config_path("rig-steps-phase-plane-pd")
    ppd = run_loop(tmp_path / "ppd", cfg, duration_s=2.5)
    g = ppd.rt.cfg.controller.phase_plane_pd
    pd = run_loop(
        tmp_path / "pd",
        cfg,
        [
            "controller.name=pid",
            f"controller.pid.kp={g.kp!r}",
            f"controller.pid.kd={g.kv!r}",
            "controller.pid.ki=[0.0, 0.0]",
            "controller.pid.derivative_on=measurement",
        ],
        duration_s=2.5,
    )
    first_ppd = ppd.summary["steps"][0]
    assert first_ppd["t_s"] == 1.0
    assert max(first_ppd["overshoot_pct"]) <= 0.5
    assert pd.summary["steps"][0]["overshoot_pct"][0] > 3.0
    assert ppd.summary["trips"] == [] and pd.summary["trips"] == []


def _pid_integral_from_log(run) -> np.ndarray:
    """I = τ − kp·e + kd·θ̇ per cycle and joint, N·m (PID with the derivative on the measurement)."""
    c, p = run.cycles, run.rt.cfg.controller.pid
    return c["tau_ctrl_nm"] - np.asarray(p.kp) * (c["q_ref_rad"] - c["q_rad"]) + np.asarray(p.kd) * c["qd_rad_s"]


def test_anti_windup_holds_the_integral_at_saturation(tmp_path):
    """A 0.81 / 0.74 rad step with PID (ki 3 N·m/(rad·s)) through amplifiers limited to 2.5 A
    (0.575 N·m): saturated ~0.2 s. Measured: with anti-windup the integral gains 0.017 / 0.039 N·m
    while saturated and the step overshoots 13 % / 14 %; without it gains 0.51 / 0.57 N·m and
    overshoots 25 % / 26 %."""
    amp = "{ actuator = \"amplifier\", ka_a_per_v = 1.2, kt_nm_per_a = 0.23, peak_current_a = 2.5 }"
    base = [
        "trajectory.start_hold_s=0.2",
        "trajectory.targets_rad=[[1.6, 3.1]]",
        "trajectory.hold_s=3.0",
        f"output.channels=[{amp}, {amp}]",
        "controller.name=pid",
        "controller.pid.ki=[3.0, 3.0]",
        "controller.pid.derivative_on=measurement",
        "loop.stop_ramp_s=0",
    ]  # no ramp: τ as the law gave it
    cfg = config_path("rig-steps-phase-plane-pd")
    runs = {
        aw: run_loop(tmp_path / aw, cfg, base + [f"controller.pid.anti_windup={aw}"], duration_s=2.5)
        for aw in ("true", "false")
    }
    gain = {}
    for aw, run in runs.items():
        assert run.summary["trips"] == []
        c = run.cycles
        integral = _pid_integral_from_log(run)
        gain[aw] = []
        for j in range(2):
            sat = np.nonzero(c["saturation_mask"].astype(np.int64) & (1 << j))[0]
            assert len(sat) > 100, f"joint {j + 1} saturated only {len(sat)} cycles"
            gain[aw].append(integral[sat[-1], j] - integral[sat[0], j])
    # the law's own integral agrees with the one recovered from the log at the end
    diag = runs["true"].rt.loop.p.controller.diagnostics()
    last = _pid_integral_from_log(runs["true"])[-2]  # the last cycle the law ran
    # (that is the one-cycle stop "ramp", which freezes the integral: no increment after it)
    assert runs["true"].cycles[-2]["state"] == STATE_CODES["stopping"]
    for j in range(2):
        assert diag[f"integral_{j + 1}_nm"] == pytest.approx(last[j], abs=1e-9)
    for j in range(2):
        assert gain["true"][j] < 0.1 * gain["false"][j], gain
        assert gain["false"][j] > 0.2
    over_on = runs["true"].summary["steps"][0]["overshoot_pct"]
    over_off = runs["false"].summary["steps"][0]["overshoot_pct"]
    for j in range(2):
        assert over_on[j] < over_off[j] - 5.0, (over_on, over_off)


def test_routh_hurwitz_refusal_through_the_configuration(capsys, tmp_path):
    with pytest.raises(UsageError) as exc:
        load_config(None, ["controller.computed_torque.ki=[3000.0, 3000.0]"])
    msg = str(exc.value)
    assert "controller.computed_torque" in msg and "Routh–Hurwitz" in msg and "kv·kp > ki" in msg
    assert "2000" in msg and "3000" in msg  # the values that fail it

    rc = sepa_main(
        [
            "run",
            "--lockstep",
            "--duration",
            "0.1",
            "--log",
            str(tmp_path / "x.mcap"),
            "--set",
            "controller.computed_torque.kv=[1.0, 1.0]",
            "--set",
            "controller.computed_torque.kp=[10.0, 10.0]",
        ]
    )
    err = capsys.readouterr().err
    assert rc == 2
    assert "controller.computed_torque" in err and "kv·kp > ki" in err
    assert not (tmp_path / "x.mcap").exists()  # refused before anything ran
