"""The bridge emulator in its own process (``sepa emulate canbridge``), hosts on the socket bus.

The key test: a host *process* drives the outputs nonzero with drive enable high and is
SIGKILLed; the bridge's heartbeat consumer must then zero the outputs and drop drive enable,
which its record shows. Generous budgets, no timing assertions: eventual state and ordering.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import numpy as np
import pytest

from sepa.cli.emulate import main as emulate_main
from sepa.drivers.base import DriverError
from sepa.drivers.canbridge import CanBridgeDriver, CanBridgeParams, control_request, read_record

ROOT = Path(__file__).resolve().parents[1]

CONFIG = textwrap.dedent("""
    schema_version = 1
    [loop]
    rate_hz = 500.0
    [daq.canbridge]
    node_id = 3
    daemon_heartbeat_period_ms = 20
    daemon_heartbeat_timeout_ms = 150
    bridge_heartbeat_period_ms = 20
    bridge_heartbeat_timeout_ms = 200
    [sim]
    seed = 7
""")

HOST_CHILD = textwrap.dedent("""
    import sys, time
    import numpy as np
    from sepa.drivers.canbridge import CanBridgeDriver, CanBridgeParams
    params = CanBridgeParams.model_validate_json(sys.argv[2])
    drv = CanBridgeDriver(params, "sepa-socket", sys.argv[1])
    drv.open()
    n = 0
    deadline = time.monotonic() + 60.0          # never outlive a broken test
    while time.monotonic() < deadline:
        drv.read(0.5)
        drv.write(np.array([0.3, -0.2]), True, 0.5)
        n += 1
        if n == 100:
            print("running", flush=True)
        time.sleep(0.002)
""")


def params_of_config() -> CanBridgeParams:
    return CanBridgeParams(
        node_id=3,
        daemon_heartbeat_period_ms=20,
        daemon_heartbeat_timeout_ms=150,
        bridge_heartbeat_period_ms=20,
        bridge_heartbeat_timeout_ms=200,
    )


@pytest.fixture
def emulator_process(tmp_path):
    sock = f"/tmp/sepa-test-{os.getpid()}-{time.monotonic_ns() % 10**9}.sock"
    config = tmp_path / "rig.toml"
    config.write_text(CONFIG)
    record = tmp_path / "bridge.jsonl"
    proc = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "sepa.cli.emulate",
            "canbridge",
            "--socket",
            sock,
            "--config",
            str(config),
            "--record",
            str(record),
        ],
        cwd=ROOT,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    line = proc.stdout.readline()
    if not line.startswith("ready:"):
        proc.kill()
        pytest.fail(f"emulator did not start: {line!r} {proc.stderr.read()}")
    yield proc, sock, f"{sock}.ctl", record
    if proc.poll() is None:
        proc.send_signal(signal.SIGTERM)
        try:
            proc.wait(timeout=10)
        except subprocess.TimeoutExpired:
            proc.kill()
    for p in (sock, f"{sock}.ctl"):
        try:
            os.unlink(p)
        except FileNotFoundError:
            pass


def wait_for(predicate, budget_s=15.0, step_s=0.02):
    deadline = time.monotonic() + budget_s
    while time.monotonic() < deadline:
        value = predicate()
        if value:
            return value
        time.sleep(step_s)
    return None


def test_bridge_zeroes_outputs_after_the_host_process_is_killed(emulator_process):
    proc, sock, ctl, record = emulator_process
    params = params_of_config()
    host = subprocess.Popen(
        [sys.executable, "-c", HOST_CHILD, sock, params.model_dump_json()],
        cwd=ROOT,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    try:
        line = host.stdout.readline()
        assert line.strip() == "running", host.stderr.read()
        status = control_request(ctl, {"cmd": "status"})
        assert status["drive_enable"] is True and status["ao_counts"][0] > 0 and status["ao_counts"][1] < 0
        host.send_signal(signal.SIGKILL)
        host.wait(timeout=10)
    finally:
        if host.poll() is None:
            host.kill()

    def lost_then_zero():
        events = read_record(record)
        kinds = [e["event"] for e in events]
        if "heartbeat_lost" not in kinds:
            return None
        i_lost = kinds.index("heartbeat_lost")
        after = [e for e in events[i_lost:] if e["event"] == "outputs"]
        return (events, i_lost) if after else None

    found = wait_for(lost_then_zero)
    assert found, "the bridge never recorded the daemon's heartbeat loss"
    events, i_lost = found
    on = [i for i, e in enumerate(events) if e["event"] == "outputs" and e["drive_enable"] and e["ao_counts"][0] > 0]
    assert on and on[0] < i_lost  # driven first …
    lost = events[i_lost]
    assert lost["node"] == 127 and lost["timeout_s"] == pytest.approx(0.150)
    assert lost["silent_s"] > lost["timeout_s"]
    off = next(e for e in events[i_lost:] if e["event"] == "outputs")
    assert off["drive_enable"] is False and off["ao_counts"] == [0, 0, 0, 0]  # … then zeroed, enable low
    assert not any(e["event"] == "outputs" and e["drive_enable"] for e in events[i_lost:])
    status = control_request(ctl, {"cmd": "status"})
    assert status["comm_error"] is True and status["nmt_state"] == "pre-operational"
    assert status["drive_enable"] is False and status["ao_counts"] == [0, 0, 0, 0]


def test_faults_over_the_control_channel_reach_a_host_in_another_process(emulator_process):
    proc, sock, ctl, record = emulator_process
    drv = CanBridgeDriver(params_of_config(), "sepa-socket", sock)
    try:
        drv.open()
        assert control_request(ctl, {"cmd": "od", "index": 0x1801, "sub": 2}) == {"ok": True, "value": 1}
        for _ in range(20):
            s = drv.read(0.5)
            drv.write(np.array([0.05, 0.05]), True, 0.5)
        assert len(s.volts) == 4 and np.all(np.abs(s.volts) < 10.0)
        assert control_request(ctl, {"cmd": "inject", "kind": "drop_tpdo", "count": 1}) == {"ok": True}
        time.sleep(0.05)
        with pytest.raises(DriverError) as err:
            drv.read(0.1)
        assert err.value.kind == "timeout"
        drv.read(0.5)
        assert control_request(ctl, {"cmd": "inject", "kind": "stop_heartbeat"}) == {"ok": True}
        deadline = time.monotonic() + 15.0
        kind = None
        while time.monotonic() < deadline and kind is None:
            try:
                drv.read(0.5)
                drv.write(np.zeros(2), False, 0.5)
            except DriverError as exc:
                kind = exc.kind
        assert kind == "link"
        bad = control_request(ctl, {"cmd": "inject", "kind": "melt"})
        assert bad["ok"] is False and "not one of" in bad["error"]
        assert control_request(ctl, {"cmd": "nonsense"})["ok"] is False
    finally:
        drv.close()
    assert control_request(ctl, {"cmd": "shutdown"}) == {"ok": True}
    assert proc.wait(timeout=15) == 0
    assert read_record(record)[-1]["event"] == "stop"


def test_emulate_cli_names_a_bad_config_key(tmp_path, capsys):
    bad = tmp_path / "bad.toml"
    bad.write_text("[daq.canbridge]\nnodeid = 3\n[loop]\nrate_hz = 500.0\n")
    rc = emulate_main(["canbridge", "--socket", str(tmp_path / "s.sock"), "--config", str(bad)])
    assert rc == 2
    assert "daq.canbridge.nodeid: unknown key" in capsys.readouterr().err
    bad.write_text("[daq.canbridge]\ndaemon_heartbeat_timeout_ms = 10\n")
    assert emulate_main(["canbridge", "--socket", str(tmp_path / "s.sock"), "--config", str(bad)]) == 2
    assert "daemon_heartbeat_timeout_ms" in capsys.readouterr().err
