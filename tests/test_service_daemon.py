"""End to end: real daemons started with `sepa start`, driven through the real control socket by the
real CLI, stopped by `sepa stop`, SIGTERM and SIGKILL; their logs read back afterwards.

Test daemons: the simulated rig in real time at 500 Hz, everything under tmp_path, and never
SCHED_FIFO: they are started with CAP_SYS_NICE dropped from the bounding set and RLIMIT_RTPRIO 0
(TOML has no null for ``loop.realtime.fifo_priority``), so the request for priority 80 is refused
and logged as a warning. This module makes the test process a child subreaper so that daemons
orphaned by `sepa start` are reaped here; every fixture kills what it started.
"""

from __future__ import annotations

import ctypes
import json
import os
import resource
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from sepa.config import embedded_default_text
from sepa.recorder import read_log
from sepa.service.control_socket import request
from sepa.service.instance import log_is_complete, wait_for_exit
from sepa.service.notify import socket_address
from sepa.states import STATE_CODES

REPO = Path(__file__).resolve().parents[1]
# `sepa` with the service commands registered (sepa.cli lists its command modules)
SEPA = [
    sys.executable,
    "-c",
    "import sys, sepa.cli as c\n"
    "'sepa.cli.start' in c.COMMAND_MODULES or c.COMMAND_MODULES.append('sepa.cli.start')\n"
    "sys.exit(c.main())",
]
_libc = ctypes.CDLL(None, use_errno=True)
PR_SET_CHILD_SUBREAPER, PR_CAPBSET_DROP, CAP_SYS_NICE = 36, 24, 23


def never_fifo() -> None:
    """preexec: this process and its children can never take SCHED_FIFO."""
    resource.setrlimit(resource.RLIMIT_RTPRIO, (0, 0))
    if os.geteuid() == 0:
        _libc.prctl(PR_CAPBSET_DROP, CAP_SYS_NICE, 0, 0, 0)


@pytest.fixture(scope="module", autouse=True)
def subreaper():
    _libc.prctl(PR_SET_CHILD_SUBREAPER, 1, 0, 0, 0)
    yield
    _libc.prctl(PR_SET_CHILD_SUBREAPER, 0, 0, 0, 0)
    reap()


def reap() -> None:
    while True:
        try:
            pid, _ = os.waitpid(-1, os.WNOHANG)
        except ChildProcessError:
            return
        if pid == 0:
            return


def sepa(*args, timeout=60, env=None) -> subprocess.CompletedProcess:
    return subprocess.run(
        SEPA + [str(a) for a in args],
        capture_output=True,
        text=True,
        timeout=timeout,
        preexec_fn=never_fifo,
        cwd=REPO,
        env=env,
    )


def wait_until(pred, limit_s=15.0, every_s=0.05, show=None):
    end = time.monotonic() + limit_s
    while time.monotonic() < end:
        value = pred()
        if value:
            return value
        time.sleep(every_s)
    raise AssertionError(f"condition not met within {limit_s} s" + (f": {show()}" if show else ""))


class Daemon:
    """One test daemon: its config file, socket, logs and state under ``root``."""

    def __init__(
        self, root: Path, *sets: str, socket_dir: Path | None = None, service: str = "", env: dict | None = None
    ):
        self.root = root
        self.sock = (socket_dir or root) / "s.sock"
        assert len(str(self.sock)) < 100
        self.config = root / "sepa.toml"
        self.config.write_text(embedded_default_text() + textwrap_service(self.sock, root, service))
        # a VM stall of a few hundred ms, or a few late wake-ups in a row while other processes start
        # on a 2-core machine, is not what these tests are about (tests/test_safety_envelope.py and
        # tests/test_loop_guards.py are): the timing guard gets room, every other guard stays as configured
        self.sets = [
            "loop.rate_hz=500",
            "loop.realtime.lock_memory=false",
            f"recorder.directory={root}/logs",
            "guards.max_stall_s=1.0",
            "guards.max_consecutive_missed=250",
            "recorder.flush_period_s=0.25",
            *sets,
        ]
        self.env = None if env is None else {**os.environ, **env}  # the daemon's environment: the CLI's, plus these
        self.pid = None

    def start(self, expect_rc=0) -> subprocess.CompletedProcess:
        args = ["start", "--config", self.config]
        for s in self.sets:
            args += ["--set", s]
        r = sepa(*args, env=self.env)
        assert r.returncode == expect_rc, (r.stdout, r.stderr)
        if expect_rc == 0:
            self.pid = int(r.stdout.split("pid ")[1].split(",")[0])
        return r

    def status(self) -> dict:
        return request(self.sock, {"op": "status"}, 10.0)["data"]

    def send(self, *args, expect_rc=0) -> subprocess.CompletedProcess:
        r = sepa("send", "--config", self.config, *args)
        assert r.returncode == expect_rc, (args, r.stdout, r.stderr)
        return r

    def wait_state(self, state, phase=None, limit_s=15.0):
        return wait_until(
            lambda: (lambda s: s if s["state"] == state and (phase is None or s["phase"] == phase) else None)(
                self.status()
            ),
            limit_s,
            show=self.status,
        )

    def alive(self) -> bool:
        return self.pid is not None and not wait_for_exit(self.pid, 0.0)

    def kill(self) -> None:
        if self.pid is not None and self.alive():
            try:
                os.killpg(self.pid, signal.SIGKILL)
            except ProcessLookupError:
                pass
            wait_for_exit(self.pid, 10.0)
        reap()
        self.remove_leftovers()

    def remove_leftovers(self) -> None:
        """Shared memory a SIGKILLed daemon leaves behind (named in its state file, if it still says running)."""
        for f in (self.root / "state").glob("*.json"):
            data = json.loads(f.read_text())
            if data.get("status") == "running":
                for name in data.get("shm") or []:
                    Path("/dev/shm", name).unlink(missing_ok=True)


def textwrap_service(sock: Path, root: Path, extra: str) -> str:
    return (
        f'\n[service]\nsocket_path = "{sock}"\nstate_directory = "{root}/state"\nloop_reply_timeout_s = 3.0\n{extra}\n'
    )


@pytest.fixture
def daemon(tmp_path):
    d = Daemon(tmp_path)
    yield d
    d.kill()


def events(log, kind):
    return [e for e in log.events if e.get("kind") == kind]


def transitions(log):
    return [(e["from"], e["to"]) for e in events(log, "state")]


def in_order(seq, wanted) -> bool:
    it = iter(seq)
    return all(any(item == w for item in it) for w in wanted)


# ==================================================================================================
def test_end_to_end_start_status_track_switch_goto_stop(daemon):
    r = daemon.start()
    assert "started" in r.stdout and str(daemon.sock) in r.stdout
    assert "SCHED_FIFO priority 80 not permitted" in r.stderr  # the test daemon runs SCHED_OTHER

    st = json.loads(sepa("status", "--config", daemon.config, "--json").stdout)
    assert st["state"] == "disarmed" and st["pid"] == daemon.pid and not st["drive_enable"]
    for key in ("controller", "trajectory", "cycles", "trips", "loop", "log"):
        assert key in st
    assert set(st["loop"]) == {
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
    assert st["cycles"] > 0 and 1500 < st["loop"]["period_p50_us"] < 2500  # 500 Hz

    second = daemon.start(expect_rc=1)
    assert "already runs" in second.stderr and str(daemon.pid) in second.stderr

    daemon.send("goto", "--q=1.0,2.5", expect_rc=1)  # refused: not armed
    assert "arm it first" in sepa("send", "--config", daemon.config, "goto", "--q=1.0,2.5").stderr
    assert "armed" in daemon.send("arm").stdout
    daemon.wait_state("idle")
    assert "approach" in daemon.send("track").stdout
    daemon.wait_state("tracking", phase="reference")
    time.sleep(0.5)
    assert "bumpless" in daemon.send("switch", "--controller", "pid").stdout
    assert daemon.status()["controller"] == "pid"
    time.sleep(0.5)
    r = daemon.send("goto", "--q=3.5,4.0", expect_rc=1)  # beyond the joint limits: refused, with why
    assert "above its upper limit" in r.stderr
    daemon.send("track", "--set", "trajectory.bogus=1", expect_rc=2)
    assert "goto" in daemon.send("goto", "--q=1.0,2.5").stdout
    st = daemon.wait_state("idle")
    # holding the target; the rig's weak PID lags behind it by its friction until the integral catches up
    assert np.allclose(st["q_ref_rad"], (1.0, 2.5)) and np.max(np.abs(np.subtract(st["q_rad"], (1.0, 2.5)))) < 0.2
    log_path = Path(st["log"])

    r = sepa("stop", "--config", daemon.config)
    assert r.returncode == 0 and "stopped" in r.stdout, r.stderr
    assert not daemon.alive() and not daemon.sock.exists()
    assert sepa("status", "--socket", daemon.sock).returncode == 1

    log = read_log(log_path)
    assert not log.truncated
    assert in_order(
        transitions(log),
        [
            ("starting", "disarmed"),
            ("disarmed", "idle"),
            ("idle", "tracking"),
            ("tracking", "idle"),
            ("idle", "stopping"),
            ("stopping", "stopped"),
        ],
    )
    cmds = events(log, "command")
    assert [e["op"] for e in cmds if e["result"] == "accepted"] == ["arm", "track", "switch", "goto", "stop"]
    assert all(e["uid"] == os.getuid() and e["pid"] > 0 for e in cmds)
    assert {"goto", "track"} <= {e["op"] for e in cmds if e["result"] == "refused"}
    c = log.cycles
    k_arm = int(np.searchsorted(c["t_s"], next(e["t_s"] for e in cmds if e["op"] == "arm"), side="right"))
    assert not c["drive_enable"][:k_arm].any()  # never armed before the command
    # the switch: no step beyond the normal cycle-to-cycle changes of the torque
    t_sw = events(log, "controller")[0]["t_s"]
    k = int(np.searchsorted(c["t_s"], t_sw, side="right"))
    # (as a rate, per second of the cycle's period: a VM stall lets the reference run on and the torque
    # change with it, which is not a bump; a bump is a step whatever the period)
    dtau_rate = np.abs(np.diff(c["tau_ctrl_nm"], axis=0)).max(1) / c["period_s"][1:]
    assert dtau_rate[k - 1] <= 3.0 * np.percentile(dtau_rate[k - 201 : k - 1], 99)
    # the controlled stop: holding, torque ramped down to its last step
    stopping = c[c["state"] == STATE_CODES["stopping"]]
    assert len(stopping) == 100 and np.allclose(stopping["q_ref_rad"], stopping["q_ref_rad"][0])
    # (the integral is frozen during the ramp; a real-time arm still moves a little, so: against the peak)
    assert np.abs(stopping["tau_ctrl_nm"][-1]).max() <= 0.05 * np.abs(stopping["tau_ctrl_nm"]).max() + 1e-3


def test_sigterm_is_a_controlled_stop(daemon):
    daemon.start()
    daemon.send("arm")
    daemon.send("goto", "--q=1.3,2.8", "--time", "4")
    st = daemon.wait_state("tracking")
    time.sleep(0.5)
    os.kill(daemon.pid, signal.SIGTERM)
    assert wait_for_exit(daemon.pid, 15.0)
    reap()
    log = read_log(Path(st["log"]))
    assert not log.truncated
    assert transitions(log)[-2:] == [("tracking", "stopping"), ("stopping", "stopped")]
    assert "SIGTERM" in events(log, "state")[-2]["reason"]
    c = log.cycles
    stopping = c[c["state"] == STATE_CODES["stopping"]]
    assert len(stopping) == 100 and np.allclose(stopping["q_ref_rad"], stopping["q_ref_rad"][0])
    assert np.abs(stopping["card_units"][-1]).max() <= 0.05 * np.abs(stopping["card_units"]).max() + 1e-3
    state = json.loads(next((daemon.root / "state").glob("*.json")).read_text())
    assert state["status"] == "stopped" and state["state"] == "stopped"
    assert not daemon.sock.exists()


def test_sigkill_leaves_a_salvageable_log_and_the_restart_records_the_crash(daemon, tmp_path):
    daemon.start()
    daemon.send("arm")
    daemon.send("track")
    st = daemon.wait_state("tracking", phase="reference")
    time.sleep(1.0)
    old_pid = daemon.pid
    os.killpg(old_pid, signal.SIGKILL)  # the daemon, its writer and its server
    assert wait_for_exit(old_pid, 10.0)
    reap()
    log_path = Path(st["log"])
    assert log_is_complete(log_path) is False
    cut = read_log(log_path)  # readable up to the last complete chunk
    assert cut.truncated and len(cut.cycles) > 500
    out = tmp_path / "salvaged.mcap"
    r = sepa("log", "salvage", log_path, "-o", out)
    assert r.returncode == 0 and "salvaged" in r.stdout, r.stderr
    fixed = read_log(out)
    assert fixed.truncated and len(fixed.cycles) == len(cut.cycles)  # salvaged, still marked cut
    assert (fixed.cycles["state"][-50:] == STATE_CODES["tracking"]).all()

    r = daemon.start()  # a restart after the crash
    assert "did not stop cleanly" in r.stderr and str(old_pid) in r.stderr
    assert daemon.pid != old_pid
    st = daemon.status()
    assert st["state"] == "disarmed" and not st["drive_enable"] and st["last_crash"]["pid"] == old_pid
    time.sleep(0.5)
    assert sepa("stop", "--socket", daemon.sock).returncode == 0
    log = read_log(Path(st["log"]))
    crash = events(log, "crash_detected")
    assert len(crash) == 1 and crash[0]["pid"] == old_pid and crash[0]["log"] == str(log_path)
    assert crash[0]["state"] == "tracking" and crash[0]["log_complete"] is False
    # the crashed run's shared memory (status block, recorder ring) was removed, not leaked
    assert len(crash[0]["stale_shm_removed"]) == 2 and crash[0]["stale_shm_removed"] == crash[0]["shm"]
    assert not any(Path("/dev/shm", n).exists() for n in crash[0]["shm"])
    assert not log.cycles["drive_enable"].any()  # it came up disarmed and stayed so


def test_stop_escalates_to_sigkill_when_the_daemon_does_not_stop(daemon):
    daemon.start()
    os.kill(daemon.pid, signal.SIGSTOP)  # a daemon that cannot stop by itself
    try:
        r = sepa("stop", "--config", daemon.config, "--timeout", "4")
    finally:
        if daemon.alive():
            os.kill(daemon.pid, signal.SIGCONT)
    assert r.returncode == 1 and "SIGKILL" in r.stderr
    assert not daemon.alive()
    daemon.remove_leftovers()


def test_bad_configuration_is_refused_with_the_key_named(tmp_path):
    d = Daemon(tmp_path)
    r = sepa("start", "--config", d.config, "--set", "service.request_max_bytes=1")
    assert r.returncode == 2 and "service.request_max_bytes" in r.stderr
    r = sepa(
        "start",
        "--config",
        d.config,
        "--set",
        "service.allowed_users=['no-such-user-xyz']",
        "--set",
        "loop.realtime.lock_memory=false",
    )
    assert r.returncode == 2 and "no user 'no-such-user-xyz'" in r.stderr
    assert not d.sock.exists()


def test_sd_notify_ready_watchdog_status_stopping(tmp_path):
    name = f"@sepa-test-daemon-notify-{os.getpid()}"
    srv = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    srv.bind(socket_address(name))
    srv.settimeout(0.1)
    d = Daemon(tmp_path, "service.notify_status_period_s=0.3")
    env = dict(os.environ, NOTIFY_SOCKET=name, WATCHDOG_USEC="600000")
    args = ["start", "--foreground", "--config", d.config]
    for s in d.sets:
        args += ["--set", s]
    proc = subprocess.Popen(
        SEPA + [str(a) for a in args],
        env=env,
        cwd=REPO,
        preexec_fn=never_fifo,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
    )
    got: list[str] = []
    try:

        def received(pred):
            try:
                got.append(srv.recv(4096).decode())
            except socket.timeout:
                pass
            return pred()

        wait_until(lambda: received(lambda: any(m.startswith("READY=1") for m in got)), 30.0, 0.0)
        assert request(d.sock, {"op": "status"})["data"]["state"] == "disarmed"  # READY means it answers
        wait_until(lambda: received(lambda: got.count("WATCHDOG=1") >= 3), 10.0, 0.0)
        wait_until(lambda: received(lambda: sum(m.startswith("STATUS=") for m in got) >= 2), 10.0, 0.0)
        proc.send_signal(signal.SIGTERM)
        wait_until(lambda: received(lambda: any(m.startswith("STOPPING=1") for m in got)), 10.0, 0.0)
        assert proc.wait(15) == 0
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
        srv.close()
    status = [m for m in got if m.startswith("STATUS=")]
    assert "disarmed" in status[0] and "cycles" in status[0]
    assert got.index(next(m for m in got if m.startswith("READY=1"))) < got.index("WATCHDOG=1")


def test_systemd_unit_verifies_cleanly():
    tool = shutil.which("systemd-analyze")
    if tool is None:
        pytest.skip("systemd-analyze is not installed")
    r = subprocess.run(
        [tool, "verify", str(REPO / "systemd" / "sepa.service")], capture_output=True, text=True, timeout=60
    )
    assert r.returncode == 0 and r.stdout == "" and r.stderr == "", (r.stdout, r.stderr)


# --- one daemon for the access and hostile-request tests ------------------------------------------
@pytest.fixture(scope="module")
def shared(tmp_path_factory):
    root = tmp_path_factory.mktemp("shared")
    # the socket must be reachable by an unprivileged client: pytest's own tmp tree is 0700
    sock_dir = Path(tempfile.mkdtemp(prefix="sepa-test-", dir="/tmp"))
    os.chmod(sock_dir, 0o755)
    d = Daemon(
        root, socket_dir=sock_dir, service='socket_group = "nogroup"\nmax_clients = 8\nclient_idle_timeout_s = 2.0'
    )
    d.start()
    yield d
    d.kill()
    shutil.rmtree(sock_dir, ignore_errors=True)


def unprivileged_request(sock: Path, payload: bytes) -> str:
    code = (
        "import socket, sys\n"
        "s = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM); s.settimeout(10)\n"
        f"s.connect({str(sock)!r}); s.sendall({payload!r})\n"
        "buf = b''\n"
        "while not buf.endswith(b'\\n'):\n"
        "    chunk = s.recv(4096)\n"
        "    if not chunk: break\n"
        "    buf += chunk\n"
        "sys.stdout.write(buf.decode())\n"
    )

    def drop():
        os.setgroups([])
        os.setgid(65534)
        os.setuid(65534)

    # an interpreter the unprivileged user may run (the test's own may live under /root)
    python = next((p for p in (sys.executable, "/usr/bin/python3") if _runnable_by_nobody(p)), None)
    if python is None:
        pytest.skip("no Python interpreter that uid 65534 may execute")
    r = subprocess.run([python, "-c", code], capture_output=True, text=True, timeout=30, preexec_fn=drop)
    assert r.returncode == 0, r.stderr
    return r.stdout


def _runnable_by_nobody(path: str) -> bool:
    real = Path(os.path.realpath(path))
    for d in [*reversed(real.parents)]:
        if not d.stat().st_mode & 0o001:
            return False
    return bool(real.stat().st_mode & 0o001)


def test_a_client_that_is_not_allowed_is_refused(shared):
    assert oct(shared.sock.stat().st_mode & 0o777) == "0o660" and shared.sock.stat().st_gid == 65534
    resp = json.loads(unprivileged_request(shared.sock, b'{"op":"arm"}\n'))
    assert resp["ok"] is False and resp["error"] == "unauthorized"
    assert "uid 65534" in resp["message"] and "not allowed" in resp["message"]
    st = shared.status()  # root is allowed, and nothing was armed
    assert st["state"] == "disarmed" and st["server"]["unauthorized"] >= 1


def raw_exchange(sock: Path, payload: bytes, timeout_s: float = 10.0) -> list[bytes]:
    """Send ``payload``, close our sending side, return every response line until the server closes."""
    s = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    s.settimeout(timeout_s)
    s.connect(str(sock))
    try:
        s.sendall(payload)
        s.shutdown(socket.SHUT_WR)
        buf = bytearray()
        while chunk := s.recv(65536):
            buf += chunk
    finally:
        s.close()
    return [line for line in bytes(buf).split(b"\n") if line]


json_values = st.recursive(
    st.none() | st.booleans() | st.integers() | st.floats(allow_nan=False) | st.text(max_size=20),
    lambda kids: st.lists(kids, max_size=4) | st.dictionaries(st.text(max_size=8), kids, max_size=4),
    max_leaves=12,
)
ops = st.sampled_from(["status", "disarm", "reset", "hold", "goto", "track", "switch", "estop", "launch", "", "ARM"])
near_valid = st.fixed_dictionaries(
    {"op": ops},
    optional={
        "id": json_values,
        "q_rad": json_values,
        "tip_m": json_values,
        "time_s": json_values,
        "set": json_values,
        "controller": st.text(max_size=30),
        "from_here": json_values,
        "reason": json_values,
        "extra": json_values,
    },
)
hostile = st.one_of(
    st.binary(max_size=400).map(lambda b: b + b"\n"),
    json_values.map(lambda v: json.dumps(v).encode() + b"\n"),
    near_valid.map(lambda v: json.dumps(v).encode() + b"\n"),
    st.lists(near_valid.map(json.dumps), min_size=2, max_size=6).map(lambda ls: ("\n".join(ls) + "\n").encode()),
)


@settings(
    max_examples=120, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow]
)
@given(payload=hostile)
def test_hostile_requests_get_error_responses_and_the_daemon_carries_on(shared, payload):
    lines = raw_exchange(shared.sock, payload)
    n_requests = sum(1 for line in payload.split(b"\n") if line.strip() and len(line) <= 4096)
    assert len(lines) == n_requests
    for line in lines:
        resp = json.loads(line)
        assert isinstance(resp["ok"], bool) and isinstance(resp.get("message", ""), str)
        if not resp["ok"]:
            assert resp["error"] in {"malformed", "too_large", "unknown_op", "invalid", "refused", "busy", "timeout"}
    st_ = shared.status()
    assert st_["state"] in ("disarmed", "faulted") and not st_["drive_enable"]


def test_oversized_slow_and_excess_clients_do_not_stop_the_service(shared):
    # an oversized line: one error, connection closed
    lines = raw_exchange(shared.sock, b'{"op":"status","id":"' + b"x" * 100_000 + b'"}\n')
    assert len(lines) == 1 and json.loads(lines[0])["error"] == "too_large"
    # many requests in one write are answered in order
    lines = raw_exchange(shared.sock, b"".join(b'{"op":"status","id":%d}\n' % i for i in range(200)))
    assert [json.loads(x)["id"] for x in lines] == list(range(200))
    # clients that connect and never finish a request, up to the limit: the next one is told it is busy
    idle = []
    try:
        for _ in range(8):
            s = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
            s.connect(str(shared.sock))
            s.sendall(b'{"op":"sta')
            idle.append(s)
        # the next one gets a reserved slot: status (and estop) are served there, nothing else
        assert json.loads(raw_exchange(shared.sock, b'{"op":"status"}\n')[0])["ok"] is True
        busy = raw_exchange(shared.sock, b'{"op":"hold"}\n')
        assert json.loads(busy[0])["error"] == "busy" and "max_clients" in json.loads(busy[0])["message"]
        # idle connections are closed by the server after client_idle_timeout_s, unanswered
        for s in idle:
            s.settimeout(20.0)
            assert s.recv(100) == b""
    finally:
        for s in idle:
            s.close()
    assert shared.status()["pid"] == shared.pid and shared.alive()
