"""Configuration bounds (issue 9, points 8 and 4): every value that must be finite is finite, every
timing, limit and gain value has a ceiling that keeps its meaning, unreadable files get a clear
error naming the file, and what `check-config` accepts `sepa run` can build.

The cases named in the issue are here verbatim. Each refusal is checked for the key (or file) it
must name; none may surface as a traceback. Units: s, rad, N·m, as in the field descriptions.
"""

from __future__ import annotations

import math
import re
import subprocess

import pytest
from _loop_helpers import REPO, sepa_command

from sepa.cli import main as sepa_main
from sepa.config import MAX_CONFIG_BYTES, MAX_NESTING, LoopParams, load_config
from sepa.controllers.params import CONTROLLER_NAMES, PARAMS_KEYS, ControllerParams
from sepa.errors import UsageError
from sepa.service.planner import PlanInvalid, Planner


def refusal(overrides: list[str], path=None) -> str:
    """The UsageError message load_config gives for ``overrides``; fails the test if it accepts."""
    with pytest.raises(UsageError) as exc:
        load_config(path, overrides)
    return str(exc.value)


def check_config(*args: str, capsys) -> tuple[int, str]:
    """`sepa check-config ARGS` in-process: (exit status, stderr)."""
    rc = sepa_main(["check-config", *args])
    return rc, capsys.readouterr().err


# --- the issue's cases ----------------------------------------------------------------------------
@pytest.mark.parametrize(
    "override, key",
    [
        ("loop.stop_ramp_s=inf", "loop.stop_ramp_s"),  # was an OverflowError at start
        ("loop.stop_ramp_s=1e9", "loop.stop_ramp_s"),  # was a stop that never ended
        ("loop.stop_ramp_s=nan", "loop.stop_ramp_s"),
        ("loop.duration_s=inf", "loop.duration_s"),
        ("loop.duration_s=1e12", "loop.duration_s"),
        ("limits.qd_max_rad_s=[0.0, 0.0]", "limits.qd_max_rad_s[0]"),  # was a raw pydantic traceback at start
        ("guards.max_input_age_s=inf", "guards.max_input_age_s"),  # disabled the stale-input guard
        ("controller.pid.kp=[1e308, 1e308]", "controller.pid.kp"),
        ("controller.computed_torque.kp=[1e308, 1e308]", "controller.computed_torque.kp"),
        ("controller.robust_computed_torque.q=[1e12, 1e12]", "controller.robust_computed_torque.q"),
        ("controller.sliding_mode.q=[1e300, 5.0]", "controller.sliding_mode.q"),
        ("controller.phase_plane_pd.max_exponent=700", "controller.phase_plane_pd.max_exponent"),
        ("daq.read_timeout_s=inf", "daq.read_timeout_s"),
        ("daq.write_timeout_s=1e6", "daq.write_timeout_s"),
        ("sim.actuation_delay_s=0.5", "sim.actuation_delay_s"),  # was a DriverError only at start
        ("signals.pot_speed_cutoff_hz=900", "signals.pot_speed_cutoff_hz"),  # above Nyquist at 1 kHz
        ("signals.max_abs_v=1e308", "signals.max_abs_v"),  # an out-of-range level that never trips
        ("signals.stale_cycles=100000", "signals.stale_cycles"),
        ("recorder.backpressure_timeout_s=inf", "recorder.backpressure_timeout_s"),
        ("recorder.start_timeout_s=1e9", "recorder.start_timeout_s"),
        ("output.channels=[{ka_a_per_v=1e300}, {}]", "output.channels.0.ka_a_per_v"),
        ("loop.realtime.cpus=[9223372036854775807]", "loop.realtime.cpus.0"),
        ("guards.max_consecutive_missed=99999999999999999999", "guards.max_consecutive_missed"),  # beyond 64 bits
    ],
)
def test_issue_cases_are_refused_naming_the_key(override, key):
    msg = refusal([override])
    assert msg.startswith(f"--set {override}: "), msg  # blamed on the option that gave the value
    assert key in msg, msg
    assert "Traceback" not in msg and "pydantic" not in msg, msg


#: Values that would disable a guard in [limits] and [guards]: finite, so only their ranges refuse them.
LEAD_EXPECTED_REFUSALS = [
    ("guards.max_consecutive_missed=9223372036854775807", "guards.max_consecutive_missed"),  # from the issue
    ("guards.max_input_age_s=1e300", "guards.max_input_age_s"),
    ("guards.saturation_hold_s=1e300", "guards.saturation_hold_s"),
    ("limits.qd_max_rad_s=[1e300, 1e300]", "limits.qd_max_rad_s"),
    ("limits.q_min_rad=[-1e300, -1e300]", "limits.q_min_rad"),
    ("limits.q_max_rad=[1e300, 1e300]", "limits.q_max_rad"),
    ("limits.qdd_max_rad_s2=[1e300, 1e300]", "limits.qdd_max_rad_s2"),
    ("limits.torque_limit_nm=[1e300, 1e300]", "limits.torque_limit_nm"),
]


# --- holes the generated-config test (test_config_fuzz.py) found: each was a crash at start or a traceback
@pytest.mark.parametrize(
    "path, overrides, expected",
    [
        (None, ["signals.tach_channels=[9223372036854775807, 3]"], "analog input 9223372036854775807 does not exist"),
        (
            None,
            ["recorder.start_timeout_s=1e-286"],
            "recorder.start_timeout_s: Input should be greater than or equal to 1",
        ),
        (
            None,
            ['sim.faults=[{kind = "disturbance", torque_nm = [3.4e16, -0.1], t_start_s = 0.0}]'],
            "sim: faults[0].torque_nm must be within ±1000 N·m",
        ),
        (
            "sepa-normal",
            [
                "controller.model.form=coefficients",
                "controller.model.coefficients={a11 = 1.0, a22 = 1.0, a12 = -1e308}",
            ],
            "controller.model.coefficients: a12: |-1e+308| exceeds 1e+06",
        ),
        (
            "sepa-normal",
            ["robot.mass_kg=1e300"],
            "robot.mass_kg: Input should be less than or equal to 1000",
        ),
        (
            None,
            ["sim.integrator_step_s=5e-324"],
            "sim.integrator_step_s: Input should be greater than or equal to 0.000001",
        ),
    ],
    ids=[
        "channel-beyond-inputs",
        "tiny-start-timeout",
        "huge-disturbance",
        "huge-coefficient",
        "huge-mass",
        "subnormal-step",
    ],
)
def test_found_holes_are_refusals_not_crashes(path, overrides, expected):
    msg = refusal(overrides, REPO / "config" / f"{path}.toml" if path else None)
    assert expected in msg, msg


@pytest.mark.parametrize("override, key", LEAD_EXPECTED_REFUSALS)
def test_values_that_disable_a_guard_are_refused(override, key):
    assert key in refusal([override])


def test_a_non_finite_value_in_a_file_names_the_file_and_key(tmp_path):
    text = (REPO / "config" / "rig-pid.toml").read_text().replace("duration_s = 10.0", "duration_s = inf")
    assert "duration_s = inf" in text
    path = tmp_path / "bad.toml"
    path.write_text(text)
    assert refusal([], path) == f"{path}: loop.duration_s: must be a finite number, got inf"


def test_bounds_at_their_ceiling_are_accepted():
    cfg = load_config(
        None,
        [
            "loop.stop_ramp_s=2.0",
            "loop.duration_s=86400",
            "daq.read_timeout_s=1.0",
            "controller.robust_computed_torque.q=[1e5, 1e5]",
        ],
    ).config
    assert cfg.loop.stop_ramp_s == 2.0 and cfg.loop.duration_s == 86400.0
    assert cfg.controller.robust_computed_torque.q == [1e5, 1e5]


# --- files that are not configurations ------------------------------------------------------------
def test_non_utf8_file_is_a_clear_error_naming_the_file(tmp_path, capsys):
    path = tmp_path / "latin1.toml"
    path.write_bytes('description = "Düsseldorf rig"\nschema_version = 1\n'.encode("latin-1"))
    rc, err = check_config(str(path), capsys=capsys)
    assert rc == 2
    assert err.strip() == (
        f"sepa check-config: error: {path}: not UTF-8 text (byte 0xfc at offset 16, line 1): TOML files are UTF-8"
    )


@pytest.mark.parametrize("depth", [MAX_NESTING + 1, 200, 100_000])
def test_deeply_nested_array_is_a_clear_error_naming_the_file(tmp_path, capsys, depth):
    # 200 levels parse (tomllib) but exceed the limit; 100000 exhaust tomllib's recursion
    path = tmp_path / "deep.toml"
    path.write_text("schema_version = 1\n[loop]\nrealtime = { cpus = " + "[" * depth + "]" * depth + " }\n")
    rc, err = check_config(str(path), capsys=capsys)
    assert rc == 2
    assert err.startswith(f"sepa check-config: error: {path}: "), err
    expected = "nested too deeply (at most 16 levels)" if depth == 100_000 else "nested deeper than 16 levels"
    assert expected in err, err
    assert "Traceback" not in err and "RecursionError" not in err


def test_deeply_nested_set_value_is_a_clear_error(capsys):
    rc, err = check_config("--set", "loop.realtime.cpus=" + "[" * 100_000 + "]" * 100_000, capsys=capsys)
    assert rc == 2
    assert "--set loop.realtime.cpus: value nested too deeply" in err


def test_huge_file_is_refused_without_reading_it_whole(capsys):
    rc, err = check_config("/dev/zero", capsys=capsys)
    assert rc == 2
    assert (
        err.strip()
        == f"sepa check-config: error: /dev/zero: larger than {MAX_CONFIG_BYTES} bytes: not a configuration file"
    )


def test_check_config_in_a_subprocess_prints_no_traceback(tmp_path):
    path = tmp_path / "bad.toml"
    path.write_bytes(b"schema_version = 1\n\xff\xfe = 3\n")
    p = subprocess.run(
        [*sepa_command(), "check-config", str(path)], cwd=REPO, capture_output=True, text=True, timeout=120
    )
    assert p.returncode == 2
    assert "Traceback" not in p.stderr
    assert f"{path}: not UTF-8 text (byte 0xff at offset 19, line 2)" in p.stderr


# --- controller parameters: one set of bounds for --set and for switch -----------------------------
def _law_fields():
    for name in CONTROLLER_NAMES:
        model = type(getattr(ControllerParams(), PARAMS_KEYS[name]))
        for field, info in model.model_fields.items():
            yield name, model, field, info


def test_every_numeric_controller_parameter_documents_units_and_range():
    undocumented = []
    for name, _model, field, info in _law_fields():
        text = info.description or ""
        kind = repr(info.annotation)
        if "float" not in kind:
            continue
        # a unit (or "dimensionless") and a range: "…" (lo…hi) or "≤ hi" or "< 1"
        has_range = "…" in text or "≤" in text or "< 1" in text
        has_unit = bool(re.search(r"N·m|1/s|rad|s/rad|dimensionless", text))
        if not (has_range and has_unit):
            undocumented.append(f"{PARAMS_KEYS[name]}.{field}: {text!r}")
    assert not undocumented, "\n".join(undocumented)


@pytest.mark.parametrize(
    "name, field", sorted({(PARAMS_KEYS[n], f) for n, m, f, i in _law_fields() if "list[" in repr(i.annotation)})
)
def test_every_gain_pair_refuses_inf_nan_and_1e12(name, field):
    for bad in ("inf", "nan", "1e12"):
        msg = refusal([f"controller.{name}.{field}=[{bad}, 1.0]"])
        assert f"controller.{name}.{field}.0" in msg, msg


def test_the_service_switch_validates_through_the_same_models():
    planner = Planner(load_config(None, ["loop.rate_hz=500"]).config)
    with pytest.raises(PlanInvalid, match=r"switch: controller: robust_computed_torque\.q\.0: .*less than or equal"):
        planner.controller("robust-computed-torque", ["controller.robust_computed_torque.q=[1e12,1e12]"])
    with pytest.raises(PlanInvalid, match=r"pid\.kp\.0: Input should be a finite number"):
        planner.controller("pid", ["controller.pid.kp=[inf, 1.0]"])
    assert planner.controller("robust-computed-torque", ["controller.robust_computed_torque.q=[9.0, 9.0]"])


def test_loop_params_models_refuse_non_finite_even_without_the_loader():
    for bad in (math.inf, math.nan):
        with pytest.raises(ValueError, match="finite"):
            LoopParams(stop_ramp_s=bad)


def test_the_documented_ceilings_are_the_code_s():
    import sepa.controllers.params as P
    from sepa.config import MAX_DURATION_S, MAX_STOP_RAMP_S

    doc = (REPO / "docs" / "control-loop.md").read_text()
    rows = dict(
        re.findall(r"^\| (N·m/rad|N·m·s/rad|N·m/\(rad·s\)|1/s²|1/s|1/s³|rad/s²|rad/s|N·m) \| ([0-9e.]+) \|", doc, re.M)
    )
    assert {unit: float(v) for unit, v in rows.items()} == {
        "N·m/rad": P.MAX_NM_PER_RAD,
        "N·m·s/rad": P.MAX_NMS_PER_RAD,
        "N·m/(rad·s)": P.MAX_NM_PER_RAD_S,
        "1/s²": P.MAX_PER_S2,
        "1/s": P.MAX_PER_S,
        "1/s³": P.MAX_PER_S3,
        "rad/s²": P.MAX_RAD_S2,
        "rad/s": P.MAX_BAND_RAD_S,
        "N·m": P.MAX_INTEGRAL_NM,
    }
    assert f"| `loop.stop_ramp_s` | 0 … {MAX_STOP_RAMP_S:g} s |" in doc
    assert f"| `loop.duration_s` | > 0, ≤ {MAX_DURATION_S:g} s |" in doc
