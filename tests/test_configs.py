"""The shipped configurations (config/*.toml): they validate, the default is the embedded one, the
rig files carry the source's gains converted exactly as the parameter defaults are, the SEPA
files are the controller study's set-up, and every file runs half a second without a trip."""

from __future__ import annotations

import math

import pytest
from _loop_helpers import ALL_CONFIGS, CONFIG_DIR, SEPA_MODES, run_loop, sepa_config

from sepa.config import embedded_default_text, load_config
from sepa.controllers import ControllerParams
from sepa.controllers.params import SlidingModeParams
from sepa.controllers.units import SOURCE_GAIN_SETS, params_to_source_gains, source_gains_to_params

RIG_CONFIGS = [p for p in ALL_CONFIGS if load_config(p).config.robot.kind == "rig"]
#: the speed signal each unstated rig gain set is read with (as daemon/controllers/params.py does)
RIG_SPEED_SIGNAL = {
    "pid": "pot",
    "feedforward": None,
    "computed-torque": None,
    "robust-computed-torque": None,
    "nonlinear-pid": "pot",
    "modulated-pd": "tach",
    "phase-plane-pd": "tach",
}
WRONG_MODEL = {"a11": 2.1587, "a22": 1.82, "a12": 0.7, "b": 0.7}
MOTORS = {"normal": 2, "redundant": 3, "serial": 3}


def test_the_shipped_files_are_all_there():
    names = {p.name for p in ALL_CONFIGS}
    assert {
        "default.toml",
        "sepa-normal.toml",
        "sepa-redundant.toml",
        "sepa-serial.toml",
        "rig-robust-100hz.toml",
    } <= names
    assert len(RIG_CONFIGS) >= 10


@pytest.mark.parametrize("path", ALL_CONFIGS, ids=[p.name for p in ALL_CONFIGS])
def test_every_shipped_file_validates(path):
    loaded = load_config(path)
    assert loaded.config.schema_version == 1
    assert loaded.config.description
    assert loaded.text == path.read_text()


def test_default_toml_is_the_embedded_default():
    assert (CONFIG_DIR / "default.toml").read_text() == embedded_default_text()
    assert load_config(CONFIG_DIR / "default.toml").config == load_config(None).config


@pytest.mark.parametrize("path", RIG_CONFIGS, ids=[p.name for p in RIG_CONFIGS])
def test_rig_gains_are_the_source_gains_converted(path):
    cfg = load_config(path).config
    defaults = ControllerParams()
    for law, speed in RIG_SPEED_SIGNAL.items():
        converted = source_gains_to_params(law, variant="rig", speed_signal=speed)
        section = cfg.controller.law(law)
        default_section = defaults.law(law)
        for key, value in converted.items():
            got = getattr(section, key)
            if isinstance(value, str):
                assert got == value, (path.name, law, key)
            else:
                assert got == pytest.approx(value, rel=1e-12), (path.name, law, key)
                # the parameter defaults are the same conversion
                assert getattr(default_section, key) == pytest.approx(value, rel=1e-12)
        # and the source's own numbers come back from the file (the original values reproduce)
        src = SOURCE_GAIN_SETS[(law, "rig")]
        if src.units != "rad":
            numeric = {k: getattr(section, k) for k, v in src.gains.items() if not isinstance(v, str)}
            back = params_to_source_gains(law, numeric, speed_signal=speed)
            for k, v in back.items():
                expected = src.gains[k]
                expected = [expected] * 2 if isinstance(expected, (int, float)) else list(expected)
                assert v == pytest.approx(expected, rel=1e-12), (path.name, law, k)
    # the sliding-mode law has no source gains: the documented choice (= the parameter defaults)
    assert cfg.controller.sliding_mode.model_dump() == SlidingModeParams().model_dump()


def test_rig_configs_use_the_rig_nominal_model_and_amplifiers():
    for path in RIG_CONFIGS:
        cfg = load_config(path).config
        assert cfg.controller.model.form == "nominal", path.name
        assert all(
            ch.actuator == "amplifier" and ch.ka_a_per_v == 1.2 and ch.kt_nm_per_a == 0.23 and ch.peak_current_a == 5.6
            for ch in cfg.output.channels
        ), path.name
        assert not cfg.sim.ideal


@pytest.mark.parametrize("mode", SEPA_MODES)
def test_sepa_configs_are_the_controller_study(mode):
    cfg = load_config(sepa_config(mode)).config
    assert cfg.robot.kind == f"sepa-{mode}"
    # the deliberately wrong model
    model = cfg.controller.model
    assert model.form == "coefficients"
    assert model.coefficients.model_dump(include=set(WRONG_MODEL)) == WRONG_MODEL
    est = cfg.estimate()
    assert (est.a11, est.a22, est.a12, est.b) == (2.1587, 1.82, 0.7, 0.7)
    true = cfg.plant_model()
    assert (true.a11, true.a22) != (est.a11, est.a22)  # it is wrong
    # an ideal plant with ideal torque channels, one per motor
    assert cfg.sim.ideal
    assert cfg.sim.rotor_inertia_kgm2 == 0.0
    assert cfg.sim.friction.static_nm == (0.0, 0.0) and cfg.sim.friction.viscous_nms == (0.0, 0.0)
    assert cfg.sim.sensors.pot_noise_v == cfg.sim.sensors.tach_noise_v == 0.0 and not cfg.sim.sensors.quantise
    assert len(cfg.output.channels) == MOTORS[mode] == true.n_motors
    assert all(ch.actuator == "ideal" for ch in cfg.output.channels)
    assert len(cfg.sim.actuator_list(true.n_motors)) == MOTORS[mode]
    assert all(a.kind == "ideal_torque" for a in cfg.sim.actuator_list(true.n_motors))
    # robust computed torque on the slow sine, with the source's simulation gains
    assert cfg.controller.name == "robust-computed-torque"
    assert cfg.trajectory.kind == "sine"
    assert cfg.trajectory.omega_rad_s == pytest.approx(math.pi / 8, rel=1e-15)
    rct = cfg.controller.robust_computed_torque
    sim_set = source_gains_to_params("robust-computed-torque", variant="simulation")
    assert (rct.k, rct.lam, rct.q, rct.alpha) == (sim_set["k"], sim_set["lam"], sim_set["q"], sim_set["alpha"])
    ppd = cfg.controller.phase_plane_pd
    ppd_set = source_gains_to_params("phase-plane-pd", variant="simulation")
    assert (ppd.kp, ppd.kv, ppd.lam, ppd.k) == (ppd_set["kp"], ppd_set["kv"], ppd_set["lam"], ppd_set["k"])


def test_the_100hz_replay_cutoff_is_below_nyquist():
    cfg = load_config(CONFIG_DIR / "rig-robust-100hz.toml").config
    assert cfg.loop.rate_hz == 100.0
    assert cfg.signals.tach_cutoff_hz < 50.0
    assert cfg.controller.name == "robust-computed-torque"
    assert cfg.trajectory.omega_rad_s == pytest.approx(math.pi / 2)


@pytest.mark.parametrize("path", ALL_CONFIGS, ids=[p.name for p in ALL_CONFIGS])
def test_every_shipped_file_runs_half_a_second_without_a_trip(tmp_path, path):
    # lockstep needs the sim backend: hardware configs run their robot, gains and task on it here
    # (tests/test_hardware_e2e.py runs them through their real drivers and emulators)
    backend = load_config(path).config.daq.backend
    run = run_loop(tmp_path, path, [] if backend == "sim" else ["daq.backend=sim"], duration_s=0.5)
    s = run.summary
    assert s["trips"] == [], (path.name, s["trips"])
    assert s["state"] == "completed"
    rate = run.rt.rate_hz
    ramp = run.rt.cfg.loop.stop_ramp_s
    assert s["cycles"] == int(round(0.5 * rate)) + 1 + int(round(ramp * rate)) + 1  # + the final safe cycle
    assert run.log.metadata["sepa"]["controller"] == run.rt.cfg.controller.name
    assert run.log.attachments[0].name == path.name
    assert max(j["max_error_rad"] for j in s["joints"]) < 0.1
