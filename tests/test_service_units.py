"""Unit tests of the service's parts, each against the real thing: the request schema, the state
table, the access policy on the machine's user database, sd_notify over real AF_UNIX datagram
sockets (path and abstract), the shared status block and frame pipes, the instance locks (held by
another process), the state file, and the planner's validation."""

from __future__ import annotations

import json
import math
import os
import socket
import subprocess
import sys
import textwrap

import numpy as np
import pytest

from sepa.config import load_config
from sepa.errors import SepaError
from sepa.loop import LoopCounters
from sepa.record_layout import CYCLE_N_VALUES, CYCLE_OFFSETS
from sepa.service.control_socket import AccessPolicy
from sepa.service.instance import (
    InstanceLock,
    InstanceRunning,
    StateFile,
    instance_paths,
    lock_is_held,
    log_is_complete,
    resolve_socket_path,
)
from sepa.service.link import FrameReader, FrameWriter, StatusBlock, StatusReader
from sepa.service.notify import Notifier, socket_address, watchdog_interval_s
from sepa.service.params import ServiceParams
from sepa.service.planner import PlanInvalid, Planner, PlanRefused
from sepa.service.protocol import RequestError, Response, parse_request, why_not

LIMIT = 4096


# --- protocol ------------------------------------------------------------------------------------
@pytest.mark.parametrize(
    "line, op",
    [
        (b'{"op":"status"}', "status"),
        (b'{"op":"goto","q_rad":[1.0,2.5],"time_s":2}', "goto"),
        (b'{"op":"goto","tip_m":[0.1,0.2]}', "goto"),
        (b'{"op":"track","set":["trajectory.kind=steps"],"from_here":true,"id":"a1"}', "track"),
        (b'{"op":"switch","controller":"pid","set":["controller.pid.kp=[1.0,1.0]"]}', "switch"),
        (b'{"op":"estop","reason":"operator"}', "estop"),
    ],
)
def test_valid_requests_parse_to_their_model(line, op):
    req = parse_request(line, LIMIT)
    assert req.op == op


@pytest.mark.parametrize(
    "line, code, words",
    [
        (b"\xff\xfe", "malformed", "UTF-8"),
        (b"not json", "malformed", "not JSON"),
        (b"[1, 2]", "malformed", "JSON object"),
        (b'{"id": 3}', "malformed", "no \"op\""),
        (b'{"op": "launch"}', "unknown_op", "launch"),
        (b'{"op": 7}', "unknown_op", "int"),
        (b'{"op":"goto"}', "invalid", "exactly one of q_rad or tip_m"),
        (b'{"op":"goto","q_rad":[1.0,2.0],"tip_m":[0.1,0.1]}', "invalid", "exactly one"),
        (b'{"op":"goto","q_rad":[NaN,2.0]}', "invalid", "finite"),
        (b'{"op":"goto","q_rad":[1e999,2.0]}', "invalid", "finite"),
        (b'{"op":"goto","q_rad":["1",2.0]}', "invalid", "valid number"),
        (b'{"op":"goto","q_rad":[1.0,2.0,3.0]}', "invalid", "q_rad"),
        (b'{"op":"goto","q_rad":[1.0,2.0],"time_s":-1}', "invalid", "time_s"),
        (b'{"op":"arm","force":true}', "invalid", "force: unknown key"),
        (b'{"op":"switch"}', "invalid", "controller"),
        (b'[' * 3000, "malformed", "not JSON"),
    ],
)
def test_bad_requests_are_refused_with_a_code_and_the_reason(line, code, words):
    with pytest.raises(RequestError) as info:
        parse_request(line, LIMIT)
    assert info.value.code == code
    assert words in info.value.message


def test_oversized_request_is_refused_before_parsing():
    with pytest.raises(RequestError) as info:
        parse_request(b'{"op":"status","id":"' + b"x" * LIMIT + b'"}', LIMIT)
    assert info.value.code == "too_large" and str(LIMIT) in info.value.message


def test_request_id_is_kept_for_the_error_response():
    with pytest.raises(RequestError) as info:
        parse_request(b'{"op":"goto","id":42}', LIMIT)
    assert info.value.request_id == 42 and info.value.op == "goto"


def test_response_line_is_one_json_object_per_line():
    line = Response(ok=False, op="arm", error="refused", message="why\nnot").line()
    assert line.endswith(b"\n") and line.count(b"\n") == 1
    assert json.loads(line) == {"ok": False, "op": "arm", "error": "refused", "message": "why\nnot"}


@pytest.mark.parametrize(
    "op, state, allowed",
    [
        ("arm", "disarmed", True),
        ("arm", "idle", False),
        ("arm", "faulted", False),
        ("disarm", "idle", True),
        ("disarm", "disarmed", False),
        ("goto", "idle", True),
        ("goto", "tracking", True),
        ("goto", "disarmed", False),
        ("goto", "faulted", False),
        ("track", "disarmed", False),
        ("hold", "tracking", True),
        ("reset", "faulted", True),
        ("reset", "idle", False),
        ("switch", "disarmed", True),
        ("switch", "faulted", False),
        ("estop", "disarmed", True),
        ("estop", "tracking", True),
        ("estop", "faulted", True),
        ("stop", "faulted", True),
        ("goto", "stopping", False),
        ("estop", "stopping", True),
    ],
)
def test_state_table(op, state, allowed):
    reason = why_not(op, state)
    assert (reason is None) == allowed
    if reason is not None:
        assert op in reason and state in reason


def test_arm_from_faulted_says_reset_first_and_disarm_ramp_blocks_motion():
    assert "reset the fault first" in why_not("arm", "faulted")
    assert "ramping" in why_not("goto", "idle", disarming=True)
    assert why_not("estop", "idle", disarming=True) is None


# --- access policy (the machine's user database) ------------------------------------------------
def test_access_policy_own_user_root_and_listed_users():
    policy = AccessPolicy(ServiceParams(allowed_users=[65534]), daemon_uid=1234)
    assert policy.check(1234, 1234)[0]  # the daemon's own user
    assert policy.check(0, 0)[0]  # root (allow_root)
    assert policy.check(65534, 65534)[0]  # listed uid
    allowed, why = policy.check(4321, 4321)
    assert not allowed and "uid 4321" in why and "not allowed" in why


def test_access_policy_groups_count_by_the_user_database():
    import grp
    import pwd

    nobody = pwd.getpwnam("nobody")
    group = grp.getgrgid(nobody.pw_gid).gr_name
    policy = AccessPolicy(ServiceParams(allowed_groups=[group]), daemon_uid=1234)
    assert policy.check(nobody.pw_uid, nobody.pw_gid)[0]
    # the same uid connecting with another primary gid still counts: its groups come from the database
    assert policy.check(nobody.pw_uid, 4242)[0]
    assert not policy.check(4321, 4321)[0]
    assert not AccessPolicy(ServiceParams(allow_root=False), daemon_uid=1234).check(0, 0)[0]


def test_access_policy_refuses_unknown_names():
    with pytest.raises(SepaError, match="no user 'no-such-user-xyz'"):
        AccessPolicy(ServiceParams(allowed_users=["no-such-user-xyz"]))
    with pytest.raises(SepaError, match="no group 'no-such-group-xyz'"):
        AccessPolicy(ServiceParams(allowed_groups=["no-such-group-xyz"]))


# --- sd_notify -----------------------------------------------------------------------------------
def _datagram_server(address):
    s = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    s.bind(address)
    s.settimeout(2.0)
    return s


def test_notify_to_a_path_socket(tmp_path):
    path = str(tmp_path / "notify.sock")
    srv = _datagram_server(path)
    n = Notifier(path, watchdog_s=3.0)
    assert n.ready("disarmed; 0 cycles")
    assert n.watchdog() and n.status("idle\nsecond line") and n.stopping()
    got = [srv.recv(4096).decode() for _ in range(4)]
    assert got == ["READY=1\nSTATUS=disarmed; 0 cycles", "WATCHDOG=1", "STATUS=idle second line", "STOPPING=1"]
    assert n.watchdog_ping_s == pytest.approx(1.0)
    srv.close()
    n.close()


def test_notify_to_an_abstract_socket():
    name = f"@sepa-test-notify-{os.getpid()}"
    srv = _datagram_server(socket_address(name))
    n = Notifier(name)
    assert n.ready()
    assert srv.recv(4096) == b"READY=1"
    assert n.watchdog_ping_s is None  # no WATCHDOG_USEC: no pings asked for
    srv.close()
    n.close()


def test_notify_never_raises_when_nobody_listens(tmp_path):
    n = Notifier(str(tmp_path / "absent.sock"))
    assert not n.ready()
    assert n.errors == 1 and n.last_error
    assert not Notifier(None).ready()


def test_watchdog_interval_from_environment():
    assert watchdog_interval_s({"WATCHDOG_USEC": "2000000"}) == 2.0
    assert watchdog_interval_s({"WATCHDOG_USEC": "2000000", "WATCHDOG_PID": str(os.getpid())}) == 2.0
    assert watchdog_interval_s({"WATCHDOG_USEC": "2000000", "WATCHDOG_PID": "1"}, pid=os.getpid()) is None
    assert watchdog_interval_s({"WATCHDOG_USEC": "junk"}) is None
    assert watchdog_interval_s({}) is None


def test_from_environment_unsets_the_variables(monkeypatch, tmp_path):
    monkeypatch.setenv("NOTIFY_SOCKET", str(tmp_path / "n.sock"))
    monkeypatch.setenv("WATCHDOG_USEC", "900000")
    n = Notifier.from_environment()
    assert n.address == str(tmp_path / "n.sock") and n.watchdog_s == 0.9
    assert "NOTIFY_SOCKET" not in os.environ and "WATCHDOG_USEC" not in os.environ
    n.close()


# --- link ----------------------------------------------------------------------------------------
def _record(cycle: int, t_s: float, q, state: int) -> list:
    v = [0.0] * CYCLE_N_VALUES
    for name in ("cycle", "state", "drive_enable", "guard_mask", "missed_deadlines", "saturation_mask"):
        v[CYCLE_OFFSETS[name][0]] = 0
    v[CYCLE_OFFSETS["cycle"][0]] = cycle
    v[CYCLE_OFFSETS["t_s"][0]] = t_s
    v[CYCLE_OFFSETS["state"][0]] = state
    v[CYCLE_OFFSETS["q_rad"][0]], v[CYCLE_OFFSETS["q_rad"][0] + 1] = q
    v[CYCLE_OFFSETS["period_s"][0]] = 0.002 + 1e-6 * cycle
    v[CYCLE_OFFSETS["latency_s"][0]] = 1e-5 * (cycle % 7)
    v[CYCLE_OFFSETS["compute_s"][0]] = 1e-4
    v[CYCLE_OFFSETS["missed_deadlines"][0]] = 1 if cycle == 5 else 0
    return v


def test_status_block_round_trip_and_ring():
    block = StatusBlock(16)
    try:
        reader = StatusReader(block.path)
        c = LoopCounters()
        for k in range(40):
            c.cycles = k + 1
            c.late_cycles = 1 if k >= 5 else 0
            block.publish(_record(k, 0.002 * k, (0.1 * k, -0.2 * k), 2), c)
        snap = reader.snapshot()
        assert snap.cycles == 40 and snap.t_s == pytest.approx(0.078)
        assert snap.q_rad == pytest.approx((3.9, -7.8)) and snap.state_code == 2 and snap.late_cycles == 1
        rows = reader.timings(snap.cycles)
        assert rows.shape == (16, 4)
        # the ring holds cycles 24..39 (slot = cycle % 16)
        assert sorted(np.round((rows[:, 0] - 0.002) * 1e6).astype(int)) == list(range(24, 40))
        reader.close()
    finally:
        block.close()
    assert not os.path.exists(block.path)


def test_frames_through_a_pipe_arrive_whole_even_when_large():
    r, w = os.pipe()
    os.set_blocking(r, False)
    os.set_blocking(w, False)
    writer, reader = FrameWriter(w), FrameReader(r)
    big = {"op": "x", "blob": b"\x01" * 300_000}
    assert writer.send({"op": "a"}) and writer.send(big)
    got = []
    while len(got) < 2:
        reader.fill()
        writer.flush()
        while (obj := reader.next()) is not None:
            got.append(obj)
    assert got[0] == {"op": "a"} and got[1] == big
    os.close(w)
    reader.fill()
    assert reader.eof
    os.close(r)


# --- instance ------------------------------------------------------------------------------------
def _cfg(tmp_path, *extra):
    return load_config(
        None, [f"service.socket_path={tmp_path}/s.sock", f"service.state_directory={tmp_path}/state", *extra]
    ).config


def test_socket_path_resolution(tmp_path, monkeypatch):
    monkeypatch.setenv("RUNTIME_DIRECTORY", str(tmp_path / "run"))
    assert resolve_socket_path(ServiceParams()) == tmp_path / "run" / "sepa.sock"
    monkeypatch.delenv("RUNTIME_DIRECTORY")
    assert resolve_socket_path(ServiceParams(socket_path=str(tmp_path / "x.sock"))) == tmp_path / "x.sock"
    with pytest.raises(SepaError, match="longer than"):
        resolve_socket_path(ServiceParams(socket_path="/tmp/" + "d" * 120 + "/s.sock"))


def test_hardware_keys_lock_the_serial_port_not_just_the_socket(tmp_path):
    paths = instance_paths(_cfg(tmp_path, "daq.backend=ad512", "daq.port=/dev/ttyUSB7", "loop.rate_hz=200"))
    assert paths.keys == [f"socket:{tmp_path}/s.sock", "ad512:/dev/ttyUSB7"]
    assert instance_paths(_cfg(tmp_path)).keys == [f"socket:{tmp_path}/s.sock"]  # sim: private hardware


def test_second_lock_on_the_same_key_is_refused_naming_the_holder(tmp_path):
    paths = instance_paths(_cfg(tmp_path))
    holder = subprocess.Popen(
        [
            sys.executable,
            "-c",
            textwrap.dedent(f"""
        import sys, time
        from sepa.config import load_config
        from sepa.service.instance import InstanceLock, instance_paths
        cfg = load_config(None, ["service.socket_path={tmp_path}/s.sock"]).config
        lock = InstanceLock(instance_paths(cfg)); lock.acquire({{"pid": 4242, "socket": "S", "config": "C"}})
        print("locked", flush=True); sys.stdin.read()
        """),
        ],
        stdin=subprocess.PIPE,
        stdout=subprocess.PIPE,
        text=True,
    )
    try:
        assert holder.stdout.readline().strip() == "locked"
        assert lock_is_held(paths.lock_file(paths.keys[0]))
        with pytest.raises(InstanceRunning, match="pid 4242") as info:
            InstanceLock(paths).acquire({"pid": os.getpid()})
        assert "already runs" in str(info.value)
    finally:
        holder.stdin.close()
        holder.wait(10)
    lock = InstanceLock(paths)
    lock.acquire({"pid": os.getpid()})  # released by the kernel when the holder exited
    lock.release()


def test_state_file_reports_a_crash_only_when_left_running(tmp_path):
    log = tmp_path / "run.mcap"
    log.write_bytes(b"\x89MCAP0\r\n" + b"x" * 100)  # cut short: no closing magic
    sf = StateFile(tmp_path / "state" / "i.json")
    assert sf.crash_info() is None
    sf.start(status="running", pid=999, state="idle", log=str(log), started_utc="t0")
    info = sf.crash_info()
    assert info["pid"] == 999 and info["state"] == "idle" and info["log_complete"] is False
    assert f"sepa log salvage {log}" in info["hint"]
    sf.update(status="stopped")
    assert sf.crash_info() is None and sf.read()["pid"] == 999
    log.write_bytes(log.read_bytes() + b"\x89MCAP0\r\n")
    assert log_is_complete(log) is True and log_is_complete(tmp_path / "none.mcap") is None


# --- planner -------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def planner():
    return Planner(load_config(None, ["loop.rate_hz=500"]).config)


def test_goto_shortest_move_respects_the_planning_fraction_of_the_limits(planner):
    q0, qf = (0.8, 2.3), (1.4, 2.9)
    plan = planner.goto(q0, qf)
    move = plan.trajectory
    t = np.linspace(0, move.duration_s, 2001)
    _, qd, qdd = move.sample_many(t)
    frac = planner.service.approach_speed_fraction
    assert np.all(np.abs(qd).max(0) <= frac * np.asarray(planner.limits.qd_max_rad_s) + 1e-9)
    assert np.all(np.abs(qdd).max(0) <= frac * np.asarray(planner.limits.qdd_max_rad_s2) + 1e-6)
    assert move.duration_s >= planner.service.approach_min_duration_s
    assert np.allclose(move.sample(move.duration_s)[0], qf) and np.allclose(move.sample(0.0)[0], q0)


def test_goto_from_a_moving_arm_starts_at_its_speed_and_brakes_within_the_limits(planner):
    q0, v0, qf = (0.8, 2.3), (1.2, -0.9), (1.4, 2.9)
    plan = planner.goto(q0, qf, moving=(v0, 12.5))
    move = plan.trajectory
    assert plan.t0_s == 12.5 and plan.first is move
    q, qd, qdd = move.sample(0.0)
    assert np.allclose(q, q0) and np.allclose(qd, v0) and np.allclose(qdd, 0.0)
    t = np.linspace(0, move.duration_s, 2001)
    _, QD, QDD = move.sample_many(t)
    lim = planner.limits
    assert np.all(np.abs(QD) <= np.asarray(lim.qd_max_rad_s) + 1e-9)
    assert np.all(np.abs(QDD) <= np.asarray(lim.qdd_max_rad_s2) + 1e-9)
    planner.validate(move)
    # at rest it is the rest-to-rest move, started at the next cycle
    still = planner.goto(q0, qf)
    assert still.t0_s is None and np.allclose(still.trajectory.sample(0.0)[1], 0.0)
    # a track's approach starts from the moving state the same way
    tr = planner.track(q0, [], False, moving=(v0, 3.0))
    assert tr.t0_s == 3.0 and tr.first is tr.approach and np.allclose(tr.approach.sample(0.0)[1], v0)


def test_goto_with_a_time_is_validated_like_a_trajectory(planner):
    with pytest.raises(PlanRefused, match="trajectory refused before motion: .*(speed|acceleration)"):
        planner.goto((0.8, 2.3), (2.0, 3.2), time_s=0.05)
    with pytest.raises(PlanRefused, match="singularity margin"):
        planner.goto((0.8, 2.3), (1.5, 1.6), time_s=5.0)
    with pytest.raises(PlanRefused, match="above its upper limit"):
        planner.goto((0.8, 2.3), (3.5, 4.0), time_s=5.0)


def test_goto_tip_goes_through_the_inverse_kinematics_on_the_configured_branch(planner):
    tip = (0.05, 0.25)
    plan = planner.goto((0.8, 2.3), tip_m=tip)
    qf = plan.trajectory.sample(math.inf)[0]
    assert np.allclose(planner.estimate.tip_position(qf), tip, atol=1e-9)
    assert qf[1] - qf[0] > 0  # branch '+'
    with pytest.raises(PlanRefused, match="outside the workspace"):
        planner.goto((0.8, 2.3), tip_m=(5.0, 5.0))


def test_track_plans_an_approach_and_applies_trajectory_overrides(planner):
    plan = planner.track((1.0, 2.5), ["trajectory.kind=steps", "trajectory.targets_rad=[[0.8, 2.2]]"], False)
    assert plan.trajectory.kind == "steps" and plan.approach is not None
    assert np.allclose(plan.approach.sample(0.0)[0], (1.0, 2.5))
    assert np.allclose(plan.approach.sample(math.inf)[0], plan.trajectory.start())
    with pytest.raises(PlanInvalid, match="only trajectory.KEY=VALUE"):
        planner.track((1.0, 2.5), ["controller.name=pid"], False)
    with pytest.raises(PlanInvalid, match="bogus: unknown key"):
        planner.track((1.0, 2.5), ["trajectory.bogus=1"], False)


def test_track_from_here_refuses_a_large_initial_offset(planner):
    start = planner.track((1.0, 2.5), [], False).trajectory.start()
    near = (start[0] + 0.1, start[1] - 0.1)
    plan = planner.track(near, [], True)
    assert plan.approach is None and "initial error" in plan.detail
    with pytest.raises(PlanRefused, match="from_here_max_offset_rad"):
        planner.track((start[0] + 1.0, start[1]), [], True)


def test_switch_builds_the_law_with_overridden_gains(planner):
    ctrl = planner.controller("pid", ["controller.pid.kp=[5.0, 6.0]"])
    assert ctrl.name == "pid" and tuple(ctrl.params.kp) == (5.0, 6.0)
    with pytest.raises(PlanInvalid, match="unknown controller|Input should be"):
        planner.controller("no-such-law", [])
    with pytest.raises(PlanInvalid, match="--controller NAME"):
        planner.controller("pid", ["controller.name=pid"])
