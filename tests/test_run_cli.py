"""`sepa run` and `sepa check-config` as a user runs them: in a subprocess (``python -m sepa``),
lockstep, with the exit status, stdout and stderr checked. Exit status: 0 done, 1 refused or
faulted, 2 bad usage or configuration (the key named)."""

from __future__ import annotations

import json
import re
import subprocess

import pytest
from _loop_helpers import ALL_CONFIGS, REPO, sepa_command

from sepa.cli import main as sepa_main
from sepa.config import load_config, parse_override
from sepa.recorder.reader import read_log

SUMMARY_KEYS = {
    "log",
    "log_parts",
    "state",
    "cycles",
    "rate_hz",
    "trips",
    "controllers",
    "untracked",
    "joints",
    "steps",
    "approach",
    "loop",
    "recorder",
}
LOOP_KEYS = {
    "period_p50_us",
    "period_p99_us",
    "latency_p50_us",
    "latency_p99_us",
    "latency_max_us",
    "compute_p50_us",
    "compute_p99_us",
    "late_cycles",
    "missed_deadlines",
}
RECORDER_KEYS = {"records", "dropped"}


def sepa(*args: str, timeout_s: float = 120.0) -> subprocess.CompletedProcess:
    return subprocess.run([*sepa_command(), *args], cwd=REPO, capture_output=True, text=True, timeout=timeout_s)


def run_json(tmp_path, *args: str) -> tuple[subprocess.CompletedProcess, dict | None]:
    log = tmp_path / "run.mcap"
    p = sepa("run", "--lockstep", "--json", "--log", str(log), *args)
    lines = [ln for ln in p.stdout.splitlines() if ln.strip()]
    summary = json.loads(lines[0]) if len(lines) == 1 else None
    return p, summary


def test_run_json_prints_one_object_with_exactly_the_documented_keys(tmp_path):
    p, s = run_json(tmp_path, "--duration", "1")
    assert p.returncode == 0, p.stderr
    assert s is not None, f"expected one JSON line, got {p.stdout!r}"
    assert set(s) == SUMMARY_KEYS
    assert set(s["loop"]) == LOOP_KEYS
    assert set(s["recorder"]) == RECORDER_KEYS
    assert len(s["joints"]) == 2 and all(set(j) == {"rms_error_rad", "max_error_rad"} for j in s["joints"])
    log = str(tmp_path / "run.mcap")
    assert s["log"] == log and s["log_parts"] == [log]
    assert s["state"] == "completed" and s["trips"] == [] and s["steps"] == []
    assert s["rate_hz"] == 1000.0
    assert s["cycles"] == s["recorder"]["records"] == 1202 and s["recorder"]["dropped"] == 0  # 1 s, 0.2 s ramp, final
    assert s["loop"]["late_cycles"] == 0 and s["loop"]["latency_max_us"] == 0.0
    assert 0.0 < s["joints"][0]["rms_error_rad"] < 0.01
    assert len(read_log(log).cycles) == 1202


def test_set_takes_toml_values_and_plain_strings(tmp_path):
    p, s = run_json(
        tmp_path,
        "--duration",
        "0.4",
        "--set",
        "controller.name=pid",
        "--set",
        "loop.rate_hz=500",
        "--set",
        "sim.initial_q_rad=[0.8, 2.4]",
        "--set",
        "loop.stop_ramp_s=0.1",
    )
    assert p.returncode == 0, p.stderr
    assert s["rate_hz"] == 500.0
    # the arm starts 0.044 rad from the sine's start: an approach, then the task, the ramp, the final safe cycle
    assert s["approach"] is not None and s["approach"]["cycles"] > 0
    assert s["cycles"] == s["approach"]["cycles"] + 0.4 * 500 + 1 + 0.1 * 500 + 1
    log = read_log(s["log"])
    assert log.metadata["sepa"]["controller"] == "pid"
    assert log.cycles["q_raw_rad"][0] == pytest.approx([0.8, 2.4], abs=0.01)


@pytest.mark.parametrize(
    "item, key, value",
    [
        ("controller.name=pid", ["controller", "name"], "pid"),  # not TOML: a plain string
        ('controller.name="pid"', ["controller", "name"], "pid"),  # a TOML string
        ("loop.rate_hz=500", ["loop", "rate_hz"], 500),
        ("sim.initial_q_rad=[0.8, 2.4]", ["sim", "initial_q_rad"], [0.8, 2.4]),
        ("sim.ideal=true", ["sim", "ideal"], True),
        ('sim.faults=[{kind="stale", t_start_s=0.5}]', ["sim", "faults"], [{"kind": "stale", "t_start_s": 0.5}]),
    ],
)
def test_override_values_parse_as_toml_else_as_strings(item, key, value):
    assert parse_override(item) == (key, value)


@pytest.mark.parametrize(
    "overrides, names",
    [
        (["loop.bogus=1"], ["loop.bogus", "unknown key"]),
        (["controller.pid.kpp=[1.0, 1.0]"], ["controller.pid.kpp", "unknown key"]),
        (["loop.rate_hz=fast"], ["loop.rate_hz", "number"]),
        (["controller.name=pidd"], ["controller.name"]),
        (
            ["loop.rate_hz=100", "signals.tach_cutoff_hz=50"],
            ["signals.tach_cutoff_hz", "half the sample rate", "50 Hz"],
        ),
    ],
    ids=["unknown-key", "unknown-nested-key", "wrong-type", "bad-law-name", "cutoff-at-nyquist"],
)
def test_invalid_configuration_exits_2_naming_the_key(tmp_path, overrides, names):
    args = [a for o in overrides for a in ("--set", o)]
    p = sepa("run", "--lockstep", "--duration", "1", "--log", str(tmp_path / "x.mcap"), *args)
    assert p.returncode == 2, (p.stdout, p.stderr)
    for name in names:
        assert name in p.stderr
    assert p.stdout == ""
    assert not (tmp_path / "x.mcap").exists()


def test_trajectory_through_a_singularity_is_refused_before_motion(tmp_path):
    # a quintic from θ2 − θ1 = 1.6 rad to 0.1 rad: |sin| passes the planning margin 0.26 on the way
    p = sepa(
        "run",
        "--lockstep",
        "--duration",
        "1",
        "--log",
        str(tmp_path / "x.mcap"),
        "--set",
        "trajectory.kind=quintic",
        "--set",
        "trajectory.q0_rad=[0.8, 2.4]",
        "--set",
        "trajectory.qf_rad=[1.6, 1.7]",
    )
    assert p.returncode == 1, p.stderr
    assert "refused before motion" in p.stderr and "singularity" in p.stderr
    m = re.search(r"t=([0-9.]+) s", p.stderr)
    assert m is not None and 0.0 < float(m.group(1)) < 1.0
    assert not (tmp_path / "x.mcap").exists()


@pytest.mark.parametrize(
    "overrides",
    [
        ["limits.torque_limit_nm=[0.01, 0.01]"],
        # 0.8 rad in 0.3 s rest to rest: the quintic needs more than the amplifiers' 1.288 N·m
        [
            "trajectory.kind=quintic",
            "trajectory.q0_rad=[0.785, 2.356]",
            "trajectory.qf_rad=[1.6, 3.2]",
            "trajectory.duration_s=0.3",
        ],
    ],
    ids=["tiny-torque-limit", "fast-big-quintic"],
)
def test_trajectory_beyond_the_drives_is_refused(tmp_path, overrides):
    args = [a for o in overrides for a in ("--set", o)]
    p = sepa("run", "--lockstep", "--duration", "1", "--log", str(tmp_path / "x.mcap"), *args)
    assert p.returncode == 1, p.stderr
    assert "refused before motion" in p.stderr and "torque limit" in p.stderr
    assert re.search(r"t=[0-9.]+ s", p.stderr)
    assert not (tmp_path / "x.mcap").exists()


def test_faulted_run_exits_1_and_still_prints_its_summary(tmp_path):
    p, s = run_json(
        tmp_path, "--duration", "0.8", "--set", 'sim.faults=[{kind="open_wiper", t_start_s=0.5, channel=0}]'
    )
    assert p.returncode == 1, p.stderr
    assert s is not None and set(s) == SUMMARY_KEYS
    assert s["state"] == "faulted"
    assert s["cycles"] == 801  # recorded to the end of the task
    assert len(s["trips"]) == 1
    trip = s["trips"][0]
    assert trip["guard"] == "sensor" and "open_wiper_1" in trip["reason"]
    assert trip["t_s"] == pytest.approx(0.5, abs=0.0011)


def test_text_summary_of_a_faulted_run_shows_the_trip(tmp_path, capsys):
    rc = sepa_main(
        [
            "run",
            "--lockstep",
            "--duration",
            "0.3",
            "--log",
            str(tmp_path / "x.mcap"),
            "--set",
            'sim.faults=[{kind="read_timeout", t_start_s=0.2}]',
        ]
    )
    out = capsys.readouterr().out
    assert rc == 1
    assert "state:    faulted" in out
    assert re.search(r"TRIP at 0\.\d+ s \[driver\]: read failed", out)


@pytest.mark.parametrize("path", ALL_CONFIGS, ids=[p.name for p in ALL_CONFIGS])
def test_check_config_accepts_every_shipped_file(path, capsys):
    rc = sepa_main(["check-config", str(path)])
    out = capsys.readouterr().out
    assert rc == 0
    printed = json.loads(out)
    mode = printed["service"]["socket_mode"]  # a file mode is shown in octal, as TOML writes it
    assert mode.startswith("0o")
    printed["service"]["socket_mode"] = int(mode, 8)
    assert printed == load_config(path).config.model_dump(mode="json")


def test_check_config_subprocess_on_a_shipped_file():
    p = sepa("check-config", str(ALL_CONFIGS[0]))
    assert p.returncode == 0, p.stderr
    assert json.loads(p.stdout)["schema_version"] == 1


def test_check_config_on_a_bad_file_exits_2_naming_every_bad_key(tmp_path):
    text = (REPO / "config" / "default.toml").read_text()
    text = text.replace("[controller.pid]\n", "[controller.pid]\nkpp = 3.0\n", 1)
    text = text.replace("rate_hz = 1000.0", 'rate_hz = "fast"', 1)
    bad = tmp_path / "bad.toml"
    bad.write_text(text)
    p = sepa("check-config", str(bad))
    assert p.returncode == 2
    assert f"{bad}: controller.pid.kpp: unknown key" in p.stderr
    assert f"{bad}: loop.rate_hz:" in p.stderr
    assert p.stdout == ""


def test_check_config_on_a_file_that_is_not_toml_exits_2(tmp_path):
    bad = tmp_path / "broken.toml"
    bad.write_text("[loop\nrate_hz = 1\n")
    p = sepa("check-config", str(bad))
    assert p.returncode == 2
    assert str(bad) in p.stderr and "not valid TOML" in p.stderr
