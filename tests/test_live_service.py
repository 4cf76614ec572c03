"""`sepa start --live`: the service daemon serves the live view; a taken port refuses the start.

A real daemon (the simulated rig in real time at 500 Hz, never SCHED_FIFO: started with
RLIMIT_RTPRIO 0, so its request for priority 80 is refused and logged) in the background, under
tmp_path, stopped by `sepa stop`. No wall-clock time is asserted.
"""

from __future__ import annotations

import resource
import socket
import subprocess
import sys

from test_live import LiveClient, free_port

from sepa.config import embedded_default_text
from sepa.live import channels
from sepa.recorder import read_log


def never_fifo() -> None:
    resource.setrlimit(resource.RLIMIT_RTPRIO, (0, 0))


def sepa(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", "sepa", *args],
        capture_output=True,
        text=True,
        timeout=120,
        preexec_fn=never_fifo,
    )


def daemon_config(tmp_path) -> list[str]:
    config = tmp_path / "sepa.toml"
    config.write_text(
        embedded_default_text()
        + f'\n[service]\nsocket_path = "{tmp_path}/s.sock"\nstate_directory = "{tmp_path}/state"\n'
    )
    return [
        "--config",
        str(config),
        "--set",
        "loop.rate_hz=500",
        "--set",
        "loop.realtime.lock_memory=false",
        "--set",
        f"recorder.directory={tmp_path}/logs",
        "--set",
        "guards.max_stall_s=1.0",
        "--set",
        "guards.max_consecutive_missed=250",  # late wake-ups on a loaded 2-core machine are not these tests' subject
    ]


def test_sepa_start_live_serves_the_disarmed_daemon(tmp_path):
    port = free_port()
    args = daemon_config(tmp_path)
    r = sepa("start", "--live", *args, "--set", f"live.port={port}")
    assert r.returncode == 0, (r.stdout, r.stderr)
    assert f"live ws://127.0.0.1:{port}" in r.stdout
    try:
        client = LiveClient(f"ws://127.0.0.1:{port}")
        client.subscribe([channels.STATE, channels.JOINTS, channels.INFO])
        client.wait_for(lambda: len(client.messages[channels.STATE]) >= 5, "5 state messages")
        states = client.json_messages(channels.STATE)
        assert {m["state"] for m in states} == {"disarmed"} and all(m["drive_enable"] == 0 for m in states)
        joints = client.json_messages(channels.JOINTS)
        assert all(m["cycles"] == 10 for m in joints[1:])  # 500 Hz decimated to 50 Hz
        client.wait_for(lambda: client.messages[channels.INFO], "the server's info")
        assert client.json_messages(channels.INFO)[0]["loop_rate_hz"] == 500.0
    finally:
        stop = sepa("stop", "--config", args[1])
    assert stop.returncode == 0, (stop.stdout, stop.stderr)
    client.wait_for(lambda: client.closed, "the server's close when the daemon stops")
    log = read_log(sorted((tmp_path / "logs").glob("*.mcap")))
    logged = {int(c["cycle"]): c for c in log.cycles}
    for m in joints:
        assert m["q_rad"] == logged[m["cycle"]]["q_rad"].tolist()


def test_sepa_start_live_on_a_taken_port_is_refused_naming_live_port(tmp_path):
    with socket.socket() as held:
        held.bind(("127.0.0.1", 0))
        held.listen(1)
        port = held.getsockname()[1]
        r = sepa("start", "--live", *daemon_config(tmp_path), "--set", f"live.port={port}")
    assert r.returncode == 1, (r.stdout, r.stderr)
    assert f"live.port {port} on live.host 127.0.0.1" in r.stderr and "in use" in r.stderr, r.stderr
    assert not (tmp_path / "s.sock").exists() and not list((tmp_path / "logs").glob("*.mcap"))
