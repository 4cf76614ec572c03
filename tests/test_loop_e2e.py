"""The log of a run, end to end: valid MCAP read back with the mcap library itself, complete,
deterministic in lockstep, and the run summary recomputed independently from it. Rotation, and
the controlled stop as the log shows it.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest
from _loop_helpers import (
    TIMING_FIELDS,
    config_path,
    read_mcap,
    rms,
    run_loop,
    sepa_config,
    step_metrics_independent,
    tracking,
)

from sepa import LOG_SCHEMA_VERSION
from sepa.config import SepaConfig
from sepa.loop import RunTask
from sepa.record_layout import CYCLE_DTYPE, CYCLE_SCHEMA_NAME, CYCLE_SCHEMA_TEXT
from sepa.recorder.reader import find_parts, read_log
from sepa.states import STATE_CODES

CYCLE_FIELDS = [n for n in CYCLE_DTYPE.names if n != "_cdr_header"]


def test_log_is_valid_mcap_read_back_through_the_mcap_library(tmp_path):
    cfg_file = sepa_config("serial")
    run = run_loop(tmp_path, cfg_file, duration_s=1.0)
    assert len(run.result.parts) == 1
    m = read_mcap(run.result.parts)

    # channels, encodings, schemas
    assert m.channels["/sepa/cycle"][:3] == ("cdr", CYCLE_SCHEMA_NAME, "ros2msg")
    assert m.channels["/sepa/cycle"][3].decode() == CYCLE_SCHEMA_TEXT
    assert m.channels["/sepa/events"][0] == "json"
    assert m.channels["/sepa/status"][0] == "json"
    for topic in ("/sepa/events", "/sepa/status"):
        assert m.channels[topic][2] == "jsonschema"
        json.loads(m.channels[topic][3])  # a JSON Schema

    # metadata: the log schema version and the resolved configuration as JSON
    assert m.metadata["sepa"]["log_schema_version"] == str(LOG_SCHEMA_VERSION)
    assert m.metadata["sepa"]["lockstep"] == "true"
    assert m.metadata["sepa"]["cycle_record_bytes"] == str(CYCLE_DTYPE.itemsize)
    assert float(m.metadata["sepa"]["rate_hz"]) == 1000.0
    resolved = json.loads(m.metadata["sepa.config"]["json"])
    assert resolved == run.rt.cfg.model_dump(mode="json")
    assert SepaConfig.model_validate(resolved) == run.rt.cfg
    assert resolved["robot"]["kind"] == "sepa-serial"

    # the configuration file itself is an attachment
    atts = {name: (media, data) for name, media, data in m.attachments}
    assert atts["sepa-serial.toml"] == ("application/toml", cfg_file.read_bytes())

    # one record per cycle, all of them
    c = m.cycles
    s = run.summary
    assert len(c) == s["cycles"] == s["recorder"]["records"] == run.result.records == 1202  # 1 s, ramp, final
    assert s["recorder"]["dropped"] == 0
    assert c.tobytes() == run.log.cycles.tobytes()  # read_log and the mcap library agree byte for byte
    assert np.array_equal(c["cycle"], np.arange(len(c)))
    period = run.period_s
    assert np.all(np.diff(c["t_s"]) > 0)
    assert np.allclose(np.diff(c["t_s"]), period, rtol=0, atol=1e-12)
    wall0 = int(m.metadata["sepa"]["start_wall_time_ns"])  # log times: wall-clock start + loop time
    assert np.array_equal(m.cycle_log_times_ns, wall0 + np.round(c["t_s"] * 1e9).astype(np.int64))
    assert np.all(c["_cdr_header"] == np.void(b"\x00\x01\x00\x00"))
    assert m.statistics_message_count == len(c) + len(m.events) + len(m.status)

    # events and status as JSON, the same as read_log's
    assert m.events == run.log.events
    assert all("t_s" in e and "kind" in e for e in m.events)
    assert [(e["from"], e["to"]) for e in m.events if e["kind"] == "state"] == [
        ("starting", "tracking"),
        ("tracking", "stopping"),
        ("stopping", "completed"),
    ]
    assert len(m.status) >= 1 and m.status[0]["controller"] == "robust-computed-torque"


def test_two_identical_lockstep_runs_give_identical_records(tmp_path):
    runs = [run_loop(tmp_path / str(k), duration_s=1.0) for k in range(2)]
    a, b = (read_mcap(r.result.parts).cycles for r in runs)
    assert len(a) == len(b) == 1202
    for name in CYCLE_FIELDS:
        if name in TIMING_FIELDS:
            continue
        assert a[name].tobytes() == b[name].tobytes(), f"field {name} differs between identical runs"
    # the timing fields are real wall-clock measurements of every cycle
    for name in TIMING_FIELDS:
        assert np.all(a[name] > 0) and np.all(b[name] > 0)
    # the startup event is a wall-clock measurement (like the timing fields): its kind and place match
    events = [[{"kind": e["kind"]} if e["kind"] == "startup" else e for e in r.log.events] for r in runs]
    assert events[0] == events[1] and {"kind": "startup"} in events[0]
    # and the noise is seeded, not absent: another seed changes the inputs
    other = run_loop(tmp_path / "seed", overrides=["sim.seed=2"], duration_s=0.2)
    assert other.cycles["volts_in"][:100].tobytes() != a["volts_in"][:100].tobytes()


def test_summary_recomputed_independently_from_the_decoded_log(tmp_path):
    run = run_loop(tmp_path, overrides=["controller.name=pid"], duration_s=1.5)
    c = read_mcap(run.result.parts).cycles
    tr = c[c["state"] == STATE_CODES["tracking"]]
    assert len(tr) == 1501
    err = tr["q_ref_rad"] - tr["q_raw_rad"]
    for j in range(2):
        assert run.summary["joints"][j]["rms_error_rad"] == pytest.approx(rms(err[:, j]), rel=1e-12)
        assert run.summary["joints"][j]["max_error_rad"] == pytest.approx(float(np.max(np.abs(err[:, j]))), rel=1e-12)
    loop = run.summary["loop"]
    assert loop["period_p50_us"] == pytest.approx(1000.0) and loop["period_p99_us"] == pytest.approx(1000.0)
    assert loop["latency_p50_us"] == loop["latency_max_us"] == 0.0
    assert loop["late_cycles"] == 0
    assert loop["compute_p50_us"] == pytest.approx(float(np.percentile(c["compute_s"] * 1e6, 50)))
    assert loop["compute_p99_us"] == pytest.approx(float(np.percentile(c["compute_s"] * 1e6, 99)))
    assert run.summary["state"] == "completed"
    assert run.summary["trips"] == []


def test_steps_summary_recomputed_independently(tmp_path):
    # PID on the ideal SEPA normal plant: the first step overshoots (~11 %) and does not settle
    # within its 1.5 s hold, the second (smaller, opposite) settles without overshoot
    steps = [
        "trajectory.kind=steps",
        "trajectory.start_hold_s=0.2",
        "trajectory.targets_rad=[[1.2, 2.7], [1.0, 2.5]]",
        "trajectory.hold_s=[1.5, 1.5]",
        "controller.name=pid",
    ]
    run = run_loop(tmp_path, sepa_config("normal"), steps, duration_s=3.2)
    tr = tracking(read_mcap(run.result.parts).cycles)
    expected = step_metrics_independent(
        tr["ref_t_s"], tr["q_raw_rad"], [(0.2, (1.2, 2.7)), (1.7, (1.0, 2.5))], (math.pi / 4, 3 * math.pi / 4)
    )
    got = run.summary["steps"]
    assert len(got) == 2
    for g, e in zip(got, expected):
        assert g["t_s"] == pytest.approx(e["t_s"])
        for j in range(2):
            assert g["overshoot_pct"][j] == pytest.approx(e["overshoot_pct"][j], abs=1e-9)
            if e["settling_time_s"][j] is None:
                assert g["settling_time_s"][j] is None
            else:
                assert g["settling_time_s"][j] == pytest.approx(e["settling_time_s"][j], abs=1e-9)
    assert got[0]["size_rad"] == pytest.approx([1.2 - math.pi / 4, 2.7 - 3 * math.pi / 4])
    assert got[1]["size_rad"] == pytest.approx([-0.2, -0.2])
    # the comparison means something: an overshoot and a settling time were both found
    assert max(got[0]["overshoot_pct"]) > 5.0
    assert all(x is not None and 0.5 < x < 1.5 for x in got[1]["settling_time_s"])


def test_rotated_log_reads_back_as_one(tmp_path):
    run = run_loop(tmp_path, overrides=["recorder.rotate_bytes=60000", "recorder.chunk_bytes=8192"], duration_s=1.0)
    parts = [Path(p) for p in run.summary["log_parts"]]
    assert len(parts) >= 3
    assert parts == list(run.result.parts)
    assert run.summary["log"] == str(parts[0]) == str(tmp_path / "run.mcap")
    assert [p.name for p in parts[1:3]] == ["run.001.mcap", "run.002.mcap"]
    assert find_parts(parts[0]) == parts
    whole = read_log(parts)
    assert not whole.truncated and whole.warnings == []
    assert len(whole.cycles) == run.summary["cycles"] == 1202
    assert np.array_equal(whole.cycles["cycle"], np.arange(1202))
    assert np.allclose(np.diff(whole.cycles["t_s"]), 1e-3, rtol=0, atol=1e-12)
    # each part on its own through the mcap library; concatenated they are the run
    pieces = []
    for k, p in enumerate(parts):
        m = read_mcap([p])
        assert m.metadata["sepa"]["part_index"] == str(k)
        assert len(m.cycles) > 0
        pieces.append(m.cycles)
    assert np.concatenate(pieces).tobytes() == whole.cycles.tobytes()
    assert read_mcap(parts).events == whole.events


def _pd_unramped(run) -> np.ndarray:
    """τ the tracking PD (ki = 0, derivative on the error) gives before the stop ramp, N·m."""
    c, p = run.cycles, run.rt.cfg.controller.pid
    return np.asarray(p.kp) * (c["q_ref_rad"] - c["q_rad"]) + np.asarray(p.kd) * (c["qd_ref_rad_s"] - c["qd_rad_s"])


def test_controlled_stop_ramps_the_torque_to_zero_then_disables_the_drives(tmp_path):
    ramp_s, duration_s = 0.05, 0.4
    run = run_loop(
        tmp_path,
        overrides=["controller.name=pid", "controller.pid.ki=[0.0, 0.0]", f"loop.stop_ramp_s={ramp_s}"],
        duration_s=duration_s,
    )
    c = run.cycles
    n = int(round(ramp_s * 1000))
    stopping = np.nonzero(c["state"] == STATE_CODES["stopping"])[0]
    assert len(stopping) == n
    assert stopping[0] == 401 and stopping[-1] == len(c) - 2  # straight after the task, up to the final cycle
    # the reference holds where it was at the stop, at zero speed
    hold = c["q_ref_rad"][400]
    assert np.all(c["q_ref_rad"][stopping] == hold)
    assert np.all(c["qd_ref_rad_s"][stopping] == 0.0)
    # τ = ramp · (the law's τ), the ramp falling linearly from 1 by 1/n per cycle
    law = _pd_unramped(run)[stopping]
    ramp = 1.0 - np.arange(n) / n
    assert np.allclose(c["tau_ctrl_nm"][stopping], ramp[:, None] * law, rtol=1e-9, atol=1e-12)
    assert np.all(c["drive_enable"][stopping] == 1)
    # then one last cycle, recorded, in the end state: drives disabled, every output 0
    final = c[-1]
    assert final["state"] == STATE_CODES["completed"] and final["drive_enable"] == 0
    assert np.all(final["card_units"] == 0.0) and np.all(final["tau_ctrl_nm"] == 0.0)
    # and the drives are off and the log says so
    act = run.rt.driver.actuator
    assert act.drive_enable is False and all(t == 0.0 for t in act.motor_torques_nm)
    last = run.state_events()[-1]
    assert (last["from"], last["to"]) == ("stopping", "completed")
    assert last["t_s"] == pytest.approx(c["t_s"][-2])
    assert "drives disabled" in last["reason"]
    assert run.summary["state"] == "completed"


def test_the_stop_ramp_freezes_the_integral_so_the_torque_falls_from_the_holding_torque(tmp_path):
    ramp_s = 0.05
    run = run_loop(
        tmp_path,
        overrides=["controller.name=pid", "controller.pid.ki=[2.0, 2.0]", f"loop.stop_ramp_s={ramp_s}"],
        duration_s=0.4,
    )
    c = run.cycles
    n = int(round(ramp_s * 1000))
    stopping = np.nonzero(c["state"] == STATE_CODES["stopping"])[0]
    assert len(stopping) == n
    ramp = 1.0 - np.arange(n) / n
    # what the law gave before the ramp, minus its PD part, is the integral term: constant while stopping
    integral = c["tau_ctrl_nm"][stopping] / ramp[:, None] - _pd_unramped(run)[stopping]
    assert np.abs(integral[0]).max() > 1e-4  # there is an integral to freeze
    assert np.allclose(integral, integral[0], rtol=1e-9, atol=1e-12)
    # while tracking it was not constant (the check above could fail)
    tracking_rows = np.nonzero(c["state"] == STATE_CODES["tracking"])[0][-n:]
    moving = c["tau_ctrl_nm"][tracking_rows] - _pd_unramped(run)[tracking_rows]
    assert not np.allclose(moving, moving[0], rtol=1e-6, atol=1e-9)


class StopRequestTask(RunTask):
    def __init__(self, duration_s, at_s):
        super().__init__(duration_s)
        self.at_s = at_s

    def after_cycle(self, loop, t_s):
        if abs(t_s - self.at_s) < 1e-9:
            loop.request_stop("operator asked to stop")
        return super().after_cycle(loop, t_s)


def test_stop_request_mid_task_ends_stopped(tmp_path):
    run = run_loop(tmp_path, overrides=["loop.stop_ramp_s=0.02"], duration_s=1.0, task=StopRequestTask(1.0, 0.3))
    states = [(e["from"], e["to"], e["reason"]) for e in run.state_events()]
    assert states[1] == ("tracking", "stopping", "operator asked to stop")
    assert states[-1][:2] == ("stopping", "stopped")
    assert run.summary["state"] == "stopped"
    assert run.cycles["t_s"][-1] == pytest.approx(0.3 + 0.02 + 0.001)  # the ramp, then the final safe cycle
    assert run.cycles["state"][-1] == STATE_CODES["stopped"] and run.cycles["drive_enable"][-1] == 0
    assert np.count_nonzero(run.cycles["state"] == STATE_CODES["stopping"]) == 20


def test_stop_ramp_lasts_exactly_stop_ramp_s(tmp_path):
    run = run_loop(tmp_path, overrides=["loop.stop_ramp_s=0.01"], duration_s=0.1)
    assert np.count_nonzero(run.cycles["state"] == STATE_CODES["stopping"]) == 10


def test_a_config_file_run_and_the_embedded_default_name_their_source(tmp_path):
    file_run = run_loop(tmp_path / "file", config_path("rig-pid"), duration_s=0.1)
    default_run = run_loop(tmp_path / "default", duration_s=0.1)
    assert file_run.log.metadata["sepa"]["config_source"] == str(config_path("rig-pid"))
    assert file_run.log.attachments[0].name == "rig-pid.toml"
    assert default_run.log.metadata["sepa"]["config_source"] == "<embedded default>"
    assert default_run.log.attachments[0].name == "default.toml"
    assert json.loads(default_run.log.metadata["sepa"]["overrides"]) == ["sim.time_base=lockstep"]
