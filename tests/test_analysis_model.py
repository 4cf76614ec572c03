"""Tests of `sepa validate-model` and `sepa identify` on simulated runs whose truth is known.

validate-model: the SEPA normal-mode study configuration in lockstep on its ideal plant, once with
the controller holding the true nominal model (form = nominal) and once with the study's
deliberately wrong coefficient model; the replay and the predictions must agree with the log
to near rounding in the first case and disagree clearly in the second.

identify: the simulated rig tracking a fast sine (ω = 5 rad/s, 0.25 rad, 12 s, 1 kHz) with known
kinetic friction (0.09, 0.10) N·m, viscous friction (0.01, 0.02) N·m·s/rad, a higher breakaway
(0.12, 0.13) N·m that identification must not report, the sim's noisy 12-bit sensors and its
rotor inertia 1.3e-4 kg·m² per motor, which the inertia scale must reflect.
"""

from __future__ import annotations

import json
import math
import tomllib
from pathlib import Path

import numpy as np
import pytest

from sepa.analysis import identify as ident
from sepa.analysis import validate as validate_mod
from sepa.analysis.synth import blank_cycles, write_log
from sepa.analysis.validate import validate_model
from sepa.cli import main as sepa_main
from sepa.config import SepaConfig, load_config, resolved_json
from sepa.errors import SepaError
from sepa.recorder.reader import read_log
from sepa.robots import rig
from sepa.run import run_task

SEPA_CONFIG = Path("config/sepa-normal.toml")
DURATION_S = 3.0


@pytest.fixture(scope="module")
def sepa_runs(tmp_path_factory):
    d = tmp_path_factory.mktemp("sepa")
    base = ["sim.time_base=lockstep"]
    run_task(load_config(SEPA_CONFIG, base + ['controller.model={form="nominal"}']), d / "true.mcap", DURATION_S)
    run_task(load_config(SEPA_CONFIG, base), d / "wrong.mcap", DURATION_S)
    return d


def test_validate_model_with_the_true_model_reports_near_zero_disagreement(sepa_runs):
    r, replay = validate_model(read_log(sepa_runs / "true.mcap"), progress=False)
    assert "form = 'nominal'" in r["model"]["described"] and r["model"]["a11"] == pytest.approx(5.0 / 3.0)
    assert r["tracking"]["cycles"] == int(DURATION_S * 1000) + 1 and len(replay.q) == r["tracking"]["cycles"]
    for j in range(2):
        cl, one, hor = r["closed_loop"]["joints"][j], r["one_step"]["joints"][j], r["horizon"]["joints"][j]
        assert cl["max_angle_rad"] < 1e-6 and cl["max_speed_rad_s"] < 1e-4 and cl["max_torque_nm"] < 1e-3
        assert one["relative_speed"] < 0.01 and hor["relative_speed"] < 0.01 and hor["relative_angle"] < 0.01
        assert hor["max_angle_rad"] < 1e-6
    assert r["horizon"]["horizon_cycles"] == 50 and r["one_step"]["starts"] > 1000
    # a window starts the replay inside the tracking phase, from the logged state there
    w, _ = validate_model(read_log(sepa_runs / "true.mcap"), t_from=1.0, t_to=2.0, progress=False)
    assert w["tracking"] == {"t_first_s": 1.0, "t_last_s": 2.0, "cycles": 1001}
    assert all(m["max_angle_rad"] < 1e-6 for m in w["closed_loop"]["joints"])


def test_validate_model_with_the_wrong_coefficients_disagrees_clearly(sepa_runs, tmp_path, capsys):
    good, _ = validate_model(read_log(sepa_runs / "true.mcap"), progress=False)
    png = tmp_path / "v.png"
    assert sepa_main(["validate-model", str(sepa_runs / "wrong.mcap"), "--json", "--plot", str(png)]) == 0
    r = json.loads(capsys.readouterr().out)
    assert "form = 'coefficients'" in r["model"]["described"] and r["model"]["a11"] == pytest.approx(2.1587)
    for j in range(2):
        bad_cl, good_cl = r["closed_loop"]["joints"][j], good["closed_loop"]["joints"][j]
        assert bad_cl["rms_angle_rad"] > 100 * good_cl["rms_angle_rad"]
        # the open-loop prediction shows the model error the closed loop hides: ≥ 5 % of the motion wrong
        assert r["one_step"]["joints"][j]["relative_speed"] > 0.05
        assert r["horizon"]["joints"][j]["relative_speed"] > 0.05
        assert r["horizon"]["joints"][j]["rms_speed_rad_s"] > 100 * good["horizon"]["joints"][j]["rms_speed_rad_s"]
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and png.stat().st_size > 20000
    # the same log held against the true nominal model of its robot kind agrees again
    near, _ = validate_model(read_log(sepa_runs / "wrong.mcap"), robot_kind="sepa-normal", progress=False)
    assert all(m["max_angle_rad"] < 1e-6 for m in near["closed_loop"]["joints"])
    assert all(m["relative_speed"] < 0.01 for m in near["horizon"]["joints"])


def test_validate_model_refuses_what_it_cannot_do(sepa_runs, tmp_path, capsys):
    assert sepa_main(["validate-model", str(sepa_runs / "wrong.mcap"), "--robot", "sepa-redundant"]) == 2
    assert "3 motors" in capsys.readouterr().err
    assert sepa_main(["validate-model", str(sepa_runs / "wrong.mcap"), "--robot", "nosuch"]) == 2
    no_config = write_log(tmp_path / "n.mcap", blank_cycles(100))
    with pytest.raises(SepaError, match="no resolved configuration"):
        validate_model(read_log(no_config), progress=False)


# --- identification --------------------------------------------------------------------------------

KINETIC = (0.09, 0.10)
VISCOUS = (0.01, 0.02)
ROTOR = 1.3e-4
OMEGA, AMPLITUDE = 5.0, 0.25


@pytest.fixture(scope="module")
def fast_sine(tmp_path_factory):
    d = tmp_path_factory.mktemp("ident")
    q0 = [math.pi / 2 - AMPLITUDE, math.pi - AMPLITUDE]  # start on the reference
    loaded = load_config(
        None,
        [
            "sim.time_base=lockstep",
            f"trajectory.omega_rad_s={OMEGA}",
            f"trajectory.amplitude_rad={AMPLITUDE}",
            f"sim.initial_q_rad={q0}",
            f"sim.rotor_inertia_kgm2={ROTOR}",
            "sim.friction={static_nm=[0.12, 0.13], kinetic_nm=[%r, %r], viscous_nms=[%r, %r]}" % (*KINETIC, *VISCOUS),
        ],
    )
    res = run_task(loaded, d / "fast.mcap", 12.0)
    assert res.summary["state"] == "completed"
    return d / "fast.mcap", loaded


def test_identify_recovers_the_simulators_friction_and_rotor_inertia_within_its_confidence(fast_sine, tmp_path, capsys):
    path, loaded = fast_sine
    out = tmp_path / "identified.toml"
    assert sepa_main(["identify", str(path), "--json", "--write-config", str(out)]) == 0
    r = json.loads(capsys.readouterr().out)
    p = r["parameters"]
    # the in-phase sine keeps θ2 − θ1 = π/2, so M̂ is diagonal and the plant's M̂ + R is exactly s·M̂ with
    # s = 1 + R/a11 (rig a11 = a22)
    s_true = 1.0 + ROTOR / rig().a11
    truths = (
        [(p["inertia_scale"], s_true, 0.004)]
        + [(p["coulomb_nm"][j], KINETIC[j], 0.01) for j in range(2)]
        + [(p["viscous_nms"][j], VISCOUS[j], 0.01) for j in range(2)]
    )
    for est, truth, max_half_width in truths:
        lo, hi = est["ci95"]
        assert lo <= truth <= hi, (est, truth)
        assert hi - lo < 2 * max_half_width, est  # and the interval is tight enough to mean something
    assert p["inertia_scale"]["ci95"][0] > 1.0  # the rotor inertia shows: s is above 1
    assert r["fit"]["condition_number"] < 100 and r["samples"]["excluded"]["disabled_or_saturated"] == 0
    # the fragment is a valid [controller.model] for this configuration, with the identified values
    frag = tomllib.loads(out.read_text())
    data = loaded.config.model_dump(mode="json")
    data["controller"]["model"] = frag["controller"]["model"]
    cfg = SepaConfig.model_validate(data)
    est = cfg.estimate()
    assert est.a11 == pytest.approx(p["inertia_scale"]["value"] * rig().a11)
    assert est.coulomb_nm == pytest.approx([x["value"] for x in p["coulomb_nm"]])
    assert est.viscous_nms == pytest.approx([x["value"] for x in p["viscous_nms"]])


def test_the_errors_in_variables_correction_removes_the_bias_of_a_noisy_regressor(fast_sine):
    # the tachometer route differentiates the noisy tachometer: its q̈ carries enough noise to bias plain
    # least squares far towards zero; the correction (noise variance subtracted from the normal equations)
    # must bring s back near the truth
    log = read_log(fast_sine[0])
    s_true = 1.0 + ROTOR / rig().a11
    kw = {"speed_source": "tach", "cutoff_hz": 10.0}
    corrected = ident.identify(log, **kw)["parameters"]["inertia_scale"]
    plain = ident.identify(log, eiv_correction=False, **kw)["parameters"]["inertia_scale"]
    assert plain["ci95"][1] < s_true  # plain least squares: biased low, truth outside
    assert abs(corrected["value"] - s_true) < 0.25 * abs(plain["value"] - s_true)
    assert corrected["ci95"][0] <= s_true <= corrected["ci95"][1]


def _config_json() -> str:
    return resolved_json(load_config(None).config)


def test_identify_refuses_a_log_without_excitation_and_says_why(tmp_path, capsys):
    still = blank_cycles(5000)
    still["q_raw_rad"] = [0.8, 2.3]
    p = write_log(tmp_path / "still.mcap", still, config_json=_config_json())
    assert sepa_main(["identify", str(p)]) == 1
    err = capsys.readouterr().err
    assert "identification refused" in err and "usable moving samples" in err
    # one direction only: a constant-speed ramp
    ramp = blank_cycles(8000)
    t = ramp["t_s"]
    ramp["q_raw_rad"] = np.stack([0.5 + 0.2 * t + 0.05 * np.sin(3 * t), 2.0 + 0.2 * t + 0.05 * np.sin(3 * t)], axis=1)
    ramp["tau_motor_nm"][:, :2] = 0.1
    p = write_log(tmp_path / "ramp.mcap", ramp, config_json=_config_json())
    assert sepa_main(["identify", str(p), "--json"]) == 1
    captured = capsys.readouterr()
    r = json.loads(captured.out)
    assert r["refused"] is True and any("one direction only" in x for x in r["reasons"])
    assert "refused:" in captured.err
    with pytest.raises(ident.IdentificationRefused) as info:
        ident.identify(read_log(p))
    assert info.value.result["excitation"]["joints"][0]["negative"] == 0
    # constant speed both ways (a triangle wave): Coulomb and viscous friction cannot be told apart
    tri = blank_cycles(12000)
    t = tri["t_s"]
    phase = (t % 4.0) / 4.0
    wave = np.where(phase < 0.5, phase, 1.0 - phase) * 2.0  # 0 → 1 → 0 over 4 s: speed ±0.5 rad/s
    tri["q_raw_rad"] = np.stack([0.5 + wave, 2.0 + wave], axis=1)
    tri["tau_motor_nm"][:, :2] = 0.1 * np.sign(np.gradient(wave))[:, None]
    p = write_log(tmp_path / "tri.mcap", tri, config_json=_config_json())
    with pytest.raises(ident.IdentificationRefused) as info:
        ident.identify(read_log(p))
    assert any("speed range too narrow" in x for x in info.value.reasons)


# --- sensor-noise floors of the open-loop figures ---------------------------------------------------


def test_white_noise_rms_recovers_the_noise_of_a_smooth_signal():
    rng = np.random.default_rng(7)
    t = np.arange(20000) / 1000.0
    smooth = np.column_stack([0.6 * np.sin(0.8 * t), 0.3 * np.cos(2.0 * t)])
    sigma = np.array([0.05, 0.002])
    est = validate_mod.white_noise_rms(smooth + rng.normal(0.0, 1.0, smooth.shape) * sigma)
    assert est == pytest.approx(sigma, rel=0.03)
    assert np.all(validate_mod.white_noise_rms(smooth) < 1e-6)  # the motion itself is not noise


def test_the_speed_noise_floor_is_what_smoothing_leaves_of_white_noise_over_the_horizon():
    """Monte Carlo: the smoothed noisy speed's change over H cycles minus the true change has the RMS
    the floor predicts, for one cycle (strongly correlated ends) and for 50 (independent ends)."""
    rng = np.random.default_rng(11)
    n, rate = 40000, 1000.0
    t = np.arange(n) / rate
    cyc = blank_cycles(n)
    true_v = np.column_stack([0.6 * np.cos(0.8 * t), 0.4 * np.sin(1.3 * t)])
    cyc["qd_raw_rad_s"] = true_v + rng.normal(0.0, 0.2, (n, 2))
    cyc["q_raw_rad"] = np.column_stack([0.75 * np.sin(0.8 * t), 0.3 - 0.3 * np.cos(1.3 * t)]) + rng.normal(
        0.0, 5e-4, (n, 2)
    )
    smoothed = validate_mod.smoothed_speed(cyc, rate)
    for h in (1, 50):
        floor = validate_mod.noise_floors(cyc, rate, h)
        err = (smoothed[h:] - smoothed[:-h]) - (true_v[h:] - true_v[:-h])
        empirical = np.sqrt(np.mean(err[200:-200] ** 2, axis=0))
        assert floor["speed"] == pytest.approx(empirical, rel=0.05), h
        assert floor["angle"][0] > math.sqrt(2) * 5e-4 * 0.99  # at least both ends' angle noise


def test_validate_model_reports_the_noise_floors_and_the_default_rig_sits_on_them(sepa_runs, tmp_path, capsys):
    ideal, _ = validate_model(read_log(sepa_runs / "true.mcap"), progress=False)
    for key in ("one_step", "horizon"):
        for m in ideal[key]["joints"]:  # noise-free sensors: no floor
            assert m["noise_floor_speed_rad_s"] < 1e-5 and m["noise_floor_angle_rad"] < 1e-6
    log = tmp_path / "rig.mcap"
    run_task(load_config(None, ["sim.time_base=lockstep"]), log, 4.0)
    assert sepa_main(["validate-model", str(log), "--json"]) == 0
    r = json.loads(capsys.readouterr().out)
    for key in ("one_step", "horizon"):
        for m in r[key]["joints"]:
            # the simulated rig's 30 mV tachometer noise bounds the figures: the estimate does no worse
            assert 0.8 < m["rms_speed_rad_s"] / m["noise_floor_speed_rad_s"] < 1.25, (key, m)
            assert 0.8 < m["rms_angle_rad"] / m["noise_floor_angle_rad"] < 1.25, (key, m)
    text_rc = sepa_main(["validate-model", str(log)])
    assert text_rc == 0 and "sensor-noise floor" in capsys.readouterr().out
