"""The control socket under siege, against a real daemon (`sepa start`, the real CLI, real sockets):
the e-stop gets through however many clients hold the socket, idle and partial connections are
closed, an oversized line ends its connection, a slow plan is answered 'timeout' and never executed
(and never holds up hold or status), and a table trajectory is never read from a FIFO, a device or
outside the configured directories.

No timing is asserted: every wait is generous and the assertions are about what was answered and
what the daemon did (its status, its log).
"""

from __future__ import annotations

import json
import os
import socket
import threading
import time
from pathlib import Path

import numpy as np
import pytest
from test_service_daemon import Daemon, sepa, subreaper, wait_until  # noqa: F401 - subreaper: fixture

from sepa.recorder import read_log
from sepa.service.control_socket import request
from sepa.trajectories import TABLE_READ_DELAY_ENV

PARTIAL = b'{"op":'
SLOW_READ_S = 4.0  # the 'patient' daemon's table reads (see its fixture)


def connect(sock: Path, payload: bytes = b"") -> socket.socket:
    s = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    s.settimeout(30.0)
    s.connect(str(sock))
    if payload:
        s.sendall(payload)
    return s


def events(log, kind):
    return [e for e in log.events if e.get("kind") == kind]


@pytest.fixture
def held(tmp_path):
    """A daemon with the default max_clients (16) and a long idle timeout: only the reserved slots
    can let a client through while 16 partial requests hold the socket."""
    d = Daemon(tmp_path, service="client_idle_timeout_s = 600.0")
    d.start()
    yield d
    d.kill()


def test_estop_gets_through_sixteen_partial_clients_and_is_applied(held):
    d = held
    d.send("arm")
    d.wait_state("idle")
    hogs = [connect(d.sock, PARTIAL) for _ in range(16)]
    # the reserved slots fill too: each newer connection displaces the oldest idle one
    extra = [connect(d.sock, PARTIAL) for _ in range(6)]
    try:
        wait_until(lambda: d.status()["server"].get("reserved", 0) >= 6, 30.0)
        r = d.send("estop", "--reason", "siege test")
        assert "emergency stop" in r.stdout
        st = d.status()  # status too is answered on a reserved slot
        assert st["state"] == "faulted" and not st["drive_enable"]
        assert [t["guard"] for t in st["trips"]] == ["estop"]
        # a command other than estop/status on a reserved slot is told why, not served
        resp = request(d.sock, {"op": "reset"}, 30.0)
        assert resp["error"] == "busy" and "only estop and status" in resp["message"]
        assert d.status()["state"] == "faulted"
        # the 16 hogs are still connected and unanswered (the long idle timeout has not passed)
        for s in hogs:
            s.setblocking(False)
            with pytest.raises(BlockingIOError):
                s.recv(1)
    finally:
        for s in hogs + extra:
            s.close()


def test_a_partial_request_trickled_byte_by_byte_is_closed_after_the_idle_timeout(tmp_path):
    d = Daemon(tmp_path, service="client_idle_timeout_s = 1.0")
    d.start()
    try:
        s = connect(d.sock, b"{")
        closed = threading.Event()

        def trickle():  # one byte every 0.2 s, never a newline: must not keep the connection alive
            try:
                for _ in range(300):
                    if closed.is_set():
                        return
                    s.sendall(b" ")
                    time.sleep(0.2)
            except OSError:
                return

        t = threading.Thread(target=trickle, daemon=True)
        t.start()
        try:
            s.settimeout(40.0)
            try:
                data = s.recv(100)
            except ConnectionResetError:
                data = b""
            assert data == b"", data  # closed by the server, unanswered, long before 300 bytes trickled
            assert t.is_alive()  # ... while the client was still trickling
        finally:
            closed.set()
            t.join(5.0)
            s.close()
        assert d.status()["server"].get("idle_closed", 0) >= 1
    finally:
        d.kill()


def test_a_request_line_over_the_limit_gets_too_large_and_its_connection_is_closed(tmp_path):
    d = Daemon(tmp_path)
    d.start()
    try:
        s = connect(d.sock)
        body = b'{"op":"status","id":"' + b"x" * (4097 - len(b'{"op":"status","id":""}')) + b'"}'
        assert len(body) == 4097
        s.sendall(body + b"\n")  # the client keeps its side open and would send more
        s.settimeout(30.0)
        buf = bytearray()
        while chunk := s.recv(65536):
            buf += chunk
        lines = bytes(buf).split(b"\n")
        resp = json.loads(lines[0])
        assert resp["error"] == "too_large" and "connection closed" in resp["message"]
        assert lines[1:] == [b""]  # nothing more, then EOF: the server closed it
        s.close()
    finally:
        d.kill()


def gentle_table(path: Path, duration_s: float = 10.0, rate_hz: float = 1000.0) -> None:
    """A valid, gentle table around the rig's start (π/2, π) rad (these tests' daemons read it slowly:
    TABLE_READ_DELAY_ENV, SLOW_READ_S)."""
    t = np.arange(0.0, duration_s, 1.0 / rate_hz)
    q1 = np.pi / 2 + 0.05 * np.sin(0.5 * t)
    q2 = np.pi + 0.05 * np.sin(0.5 * t)
    np.savetxt(path, np.column_stack([t, q1, q2]), fmt="%.6f", delimiter=",", header="t_s,q1_rad,q2_rad", comments="")


@pytest.fixture
def tables(tmp_path):
    tdir = tmp_path / "tables"
    tdir.mkdir()
    gentle_table(tdir / "slow.csv")
    d = Daemon(
        tmp_path,
        service=f'plan_timeout_s = 0.2\ntrajectory_dirs = ["{tdir}"]',
        env={TABLE_READ_DELAY_ENV: str(SLOW_READ_S)},  # the plan takes 20× its 0.2 s
    )
    d.tdir = tdir
    d.start()
    yield d
    d.kill()


def test_a_slow_plan_is_answered_timeout_never_executed_and_never_blocks_hold_or_status(tables):
    d = tables
    d.send("arm")
    d.wait_state("idle")
    log_path = Path(d.status()["log"])
    answer = {}
    t = threading.Thread(
        target=lambda: answer.update(
            request(
                d.sock,
                {"op": "track", "set": ["trajectory.kind=table", f"trajectory.csv_path={d.tdir / 'slow.csv'}"]},
                30.0,
            )
        )
    )
    t.start()
    # while it plans, status and hold are answered
    st = d.status()
    assert st["state"] == "idle"
    assert request(d.sock, {"op": "hold"}, 30.0)["ok"] is True
    t.join(40.0)
    assert answer["ok"] is False and answer["error"] in ("timeout", "cancelled"), answer
    assert "not executed" in answer["message"]
    # the plan's thread may run on for seconds: wait for it, then make sure nothing was executed
    wait_until(lambda: d.status()["server"].get("plan_timeout", 0) + d.status()["server"].get("cancelled", 0) >= 1)
    wait_plans_ended(d)
    st = d.status()
    assert st["state"] == "idle" and st["phase"] is None, st["trips"]
    assert sepa("stop", "--config", d.config).returncode == 0
    wait_until(lambda: not d.alive(), 30.0)
    log = read_log(log_path)
    assert not any(e["op"] == "track" and e["result"] == "accepted" for e in events(log, "command"))
    assert not any(s.get("to") == "tracking" for s in events(log, "state"))


def test_a_fifo_csv_path_is_refused_at_once_and_the_service_carries_on(tables):
    d = tables
    fifo = d.tdir / "fifo.csv"
    os.mkfifo(fifo)
    d.send("arm")
    d.wait_state("idle")
    r = d.send("track", "--set", "trajectory.kind=table", "--set", f"trajectory.csv_path={fifo}", expect_rc=2)
    assert "not a regular file (a FIFO)" in r.stderr + r.stdout
    r = d.send("track", "--set", "trajectory.kind=table", "--set", "trajectory.csv_path=/etc/passwd", expect_rc=2)
    out = r.stderr + r.stdout
    assert "outside the directories" in out and "root:" not in out
    assert request(d.sock, {"op": "hold"}, 30.0)["ok"] is True
    assert d.status()["state"] == "idle"


def test_changing_the_sine_of_a_tracking_arm_is_accepted_every_time(tmp_path):
    """Issue 15: `track --set trajectory.omega_rad_s=1.5708` while tracking, three times in a row, at
    wherever the arm happens to be on its path: each is accepted (planned from the state the
    reference predicts for the cycle it starts in)."""
    d = Daemon(tmp_path)
    d.start()
    try:
        d.send("arm")
        d.wait_state("idle")
        d.send("track")
        d.wait_state("tracking", "reference", limit_s=30.0)
        for i in range(3):
            time.sleep(0.7 + 0.4 * i)
            r = d.send("track", "--set", "trajectory.omega_rad_s=1.5708")
            assert "from the reference's state" in r.stdout, r.stdout
            d.wait_state("tracking", "reference", limit_s=30.0)
        st = d.status()
        assert st["state"] == "tracking" and not st["trips"]
    finally:
        d.kill()


@pytest.fixture(scope="module")
def patient(tmp_path_factory):
    """A daemon that gives plans 15 s, and a table whose plan takes 4 s: its file reads as from a slow
    disk (a goto's plan takes a fraction of a second)."""
    root = tmp_path_factory.mktemp("patient")
    tdir = root / "tables"
    tdir.mkdir()
    gentle_table(tdir / "slow.csv")
    d = Daemon(
        root,
        service=f'plan_timeout_s = 15.0\ntrajectory_dirs = ["{tdir}"]',
        env={TABLE_READ_DELAY_ENV: str(SLOW_READ_S)},
    )
    d.slow = {"op": "track", "set": ["trajectory.kind=table", f"trajectory.csv_path={tdir / 'slow.csv'}"]}
    d.start()
    d.send("arm")
    d.wait_state("idle")
    yield d
    d.kill()


def in_background(d, req) -> tuple[threading.Thread, dict]:
    answer = {}
    t = threading.Thread(target=lambda: answer.update(request(d.sock, req, 40.0)))
    t.start()
    return t, answer


def wait_planning(d) -> None:
    """Until the server says a plan is being made (the slow table's takes SLOW_READ_S from then)."""
    wait_until(lambda: d.status()["server"].get("planning", 0) >= 1, 30.0, show=d.status)


def wait_plans_ended(d) -> None:
    """Until no cancelled or timed-out plan is still running, and a second more for anything that
    might come of one (nothing should)."""
    wait_until(lambda: d.status()["server"]["plans_overrunning"] == 0, 60.0, show=d.status)
    time.sleep(1.0)


def test_a_motion_whose_client_hung_up_while_it_was_planned_is_never_executed(patient):
    d = patient
    st = d.status()
    before, q_before = st["server"].get("client_gone", 0), st["q_ref_rad"]
    s = connect(d.sock, json.dumps(d.slow).encode() + b"\n")
    wait_planning(d)
    s.close()  # the client gives up while the plan runs
    wait_until(lambda: d.status()["server"].get("client_gone", 0) > before, 60.0, show=d.status)
    time.sleep(1.0)
    st = d.status()
    assert st["state"] == "idle" and st["phase"] is None and st["q_ref_rad"] == q_before, st


def test_a_hold_cancels_a_motion_still_being_planned(patient):
    d = patient
    t, answer = in_background(d, d.slow)
    wait_planning(d)
    assert request(d.sock, {"op": "hold"}, 30.0)["ok"] is True
    t.join(40.0)
    assert answer.get("error") == "cancelled", answer
    assert "a hold was received while it was being planned" in answer["message"]
    wait_plans_ended(d)
    st = d.status()
    assert st["state"] == "idle" and st["phase"] is None, st


def test_a_later_motion_voids_an_older_one_still_planning(patient):
    d = patient
    t, answer = in_background(d, d.slow)
    wait_planning(d)
    r = request(d.sock, {"op": "goto", "q_rad": [0.9, 2.45]}, 30.0)
    assert r["ok"] is True, (r.get("message"), d.status()["trips"])
    t.join(40.0)
    assert answer.get("error") == "cancelled", answer
    assert "a later goto was planned first" in answer["message"]
    d.wait_state("idle", limit_s=30.0)  # the goto ends and holds; the slow track never starts
    wait_plans_ended(d)
    st = d.status()
    assert st["state"] == "idle" and abs(st["q_ref_rad"][0] - 0.9) < 1e-6, st
