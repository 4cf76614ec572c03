"""The card's watchdog when the host process dies: emulator and host in separate processes, host SIGKILLed.

``sepa emulate ad512`` (run as ``python -m sepa emulate ad512``) serves the pty; a small host child
opens the driver and cycles with nonzero outputs and drive enable high until it is killed. The
emulator's record must show the outputs at code 2048 and drive enable low after the watchdog
timeout (never before it, and within a generous tolerance after it), latched until re-armed.
"""

from __future__ import annotations

import os
import select
import signal
import subprocess
import sys
import time
import tomllib

import numpy as np
import pytest
import serial

from sepa.drivers.ad512 import Ad512Driver, Ad512Params
from sepa.drivers.ad512.codes import dac_code
from sepa.drivers.ad512.protocol import MSG_CYCLE, ST_APPLIED, ST_WDOG_LATCHED, CycleCodec, FrameDecoder, encode_frame
from sepa.drivers.emulators.ad512 import read_record

WATCHDOG_MS = 250
TOLERANCE_S = 2.5  # 10× the timeout: a loaded 2-core VM may be slow to schedule the emulator
CONFIG = f"""
schema_version = 1

[daq.ad512]
watchdog_timeout_ms = {WATCHDOG_MS}
request_timeout_s = 0.05
max_retries = 2

[daq.ad512.link]
kind = "uart"
baud_rate = 460800
"""

HOST = r"""
import sys, tomllib, numpy as np
from sepa.drivers.ad512 import Ad512Driver, Ad512Params
params = Ad512Params.model_validate(tomllib.loads(open(sys.argv[2]).read())["daq"]["ad512"])
drv = Ad512Driver(params, sys.argv[1], rate_hz=200.0)
drv.open()
n = 0
while True:
    drv.write(np.array([0.3, -0.2]), True, 1.0)
    drv.read(1.0)
    n += 1
    if n == 40:
        print("RUNNING", flush=True)
"""


def _readline(proc: subprocess.Popen, timeout_s: float) -> str:
    t_end = time.monotonic() + timeout_s
    while time.monotonic() < t_end:
        if select.select([proc.stdout], [], [], 0.1)[0]:
            return proc.stdout.readline()
        if proc.poll() is not None:
            break
    err = proc.stderr.read() if proc.poll() is not None else ""
    raise AssertionError(f"no line from pid {proc.pid} within {timeout_s} s (exit {proc.poll()}): {err}")


def _wait_for(path: str, event: str, timeout_s: float) -> list[dict]:
    t_end = time.monotonic() + timeout_s
    while time.monotonic() < t_end:
        rec = read_record(path)
        if any(e["event"] == event for e in rec):
            return rec
        time.sleep(0.02)
    raise AssertionError(f"no {event!r} event in {path} within {timeout_s} s")


@pytest.fixture
def emulator_process(tmp_path):
    cfg = tmp_path / "emu.toml"
    cfg.write_text(CONFIG)
    link, record = str(tmp_path / "ad512"), str(tmp_path / "record.jsonl")
    proc = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "sepa",
            "emulate",
            "ad512",
            "--pty-link",
            link,
            "--config",
            str(cfg),
            "--record",
            record,
        ],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    try:
        line = _readline(proc, 30.0)
        assert "ad512 emulator" in line and link in line
        yield link, record, str(cfg)
    finally:
        proc.send_signal(signal.SIGTERM)
        try:
            proc.wait(10.0)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()
    assert proc.returncode == 0, proc.stderr.read()
    assert not os.path.lexists(link)  # the emulator removed its symlink


def test_watchdog_zeroes_outputs_after_the_host_is_killed(emulator_process):
    link, record, cfg = emulator_process
    host = subprocess.Popen(
        [sys.executable, "-c", HOST, link, cfg], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True
    )
    try:
        assert _readline(host, 30.0).strip() == "RUNNING"
    finally:
        host.send_signal(signal.SIGKILL)
        host.wait(10.0)
    assert host.returncode == -signal.SIGKILL

    rec = _wait_for(record, "watchdog", 10.0 + TOLERANCE_S)
    i_wd = next(i for i, e in enumerate(rec) if e["event"] == "watchdog")
    wd = rec[i_wd]
    before = [e for e in rec[:i_wd] if e["event"] == "outputs"]
    # the host was driving: its codes and drive enable were latched
    assert before[-1]["ao"] == [dac_code(3.0), dac_code(-2.0)] and before[-1]["drive_enable"] is True
    # then: safe state, by the watchdog, not before the timeout and not long after it
    after = [e for e in rec[i_wd:] if e["event"] == "outputs"]
    assert after[0]["cause"] == "watchdog" and after[0]["ao"] == [2048, 2048] and after[0]["drive_enable"] is False
    elapsed = after[0]["t_real_s"] - wd["last_request_t_s"]
    assert WATCHDOG_MS / 1e3 - 1e-6 <= elapsed <= WATCHDOG_MS / 1e3 + TOLERANCE_S
    assert wd["timeout_ms"] == WATCHDOG_MS

    # still latched: a cycle with live outputs is answered but not applied ...
    port = serial.Serial(link, timeout=0, exclusive=True)
    dec = FrameDecoder()
    codec = CycleCodec(2, (0, 1, 2, 3))
    os.write(port.fileno(), encode_frame(17, MSG_CYCLE, codec.encode_request([3000, 1000], 1)))
    t_end = time.monotonic() + 5.0
    frames = []
    while not frames and time.monotonic() < t_end:
        select.select([port.fileno()], [], [], 0.1)
        frames = dec.feed(port.read(256))
    port.close()
    status = codec.decode_reply(frames[0].payload)[0]
    assert status & ST_WDOG_LATCHED and not status & ST_APPLIED
    # ... until re-armed (open() arms), after which outputs follow cycles again
    params = Ad512Params.model_validate(tomllib.loads(open(cfg).read())["daq"]["ad512"])
    drv = Ad512Driver(params, link)
    drv.open()
    try:
        for _ in range(3):
            drv.write(np.array([0.1, 0.1]), True, 1.0)
            drv.read(1.0)
    finally:
        drv.close()
    rec = read_record(record)
    i_wd = next(i for i, e in enumerate(rec) if e["event"] == "watchdog")
    later = [e for e in rec[i_wd:] if e["event"] == "outputs"]
    causes = [e["cause"] for e in later]
    assert "cycle" in causes
    first_cycle = causes.index("cycle")
    assert later[first_cycle]["ao"] == [dac_code(1.0)] * 2  # the re-armed host's outputs, not 3000/1000
    assert all(e["ao"] != [3000, 1000] for e in later)
    armed = [e for e in rec[i_wd:] if e["event"] == "armed" and e["timeout_ms"] == WATCHDOG_MS]
    assert armed and armed[0]["t_s"] < later[first_cycle]["t_s"]
