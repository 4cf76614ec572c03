"""The service task on a real control loop (simulated rig, lockstep: deterministic), with the test
playing the control-socket server: it plans with the real Planner and sends frames through the
real link pipes at chosen cycle times; every result is read back from the recorded log.

Also: sd_notify from a real-time loop to a real abstract datagram socket, and WATCHDOG=1 stopping
while the control thread is blocked (a driver whose read() is held) and resuming after.
"""

from __future__ import annotations

import itertools
import os
import socket
import threading
import time

import numpy as np
import pytest

from sepa.config import load_config
from sepa.controllers.base import JointState, Reference
from sepa.record_layout import CYCLE_OFFSETS
from sepa.recorder import read_log
from sepa.run import Runtime
from sepa.service.link import FrameReader, FrameWriter, LoopLink, StatusBlock
from sepa.service.notify import Notifier, socket_address
from sepa.service.planner import Planner
from sepa.service.supervisor import ServiceTask
from sepa.states import STATE_CODES

RATE = 500.0
WHO = {"uid": 1000, "gid": 1000, "pid": 4242, "user": "tester"}
CODE = STATE_CODES


class Scripted:
    """Wraps the ServiceTask: sends the script's frames at their times, collects replies, stops at the end."""

    def __init__(self, task, writer: FrameWriter, reader: FrameReader, script, end_t_s: float):
        self.task, self.writer, self.reader = task, writer, reader
        self.script = sorted(script, key=lambda item: item[0])
        self.end_t_s = end_t_s
        self.replies: list[tuple[float, dict]] = []
        self.seq = itertools.count(1)
        self.hooks: list = []

    def begin(self, loop, t_s):
        self.task.begin(loop, t_s)

    def _send_due(self, loop, t_s):
        while self.script and t_s >= self.script[0][0] - 1e-9:
            _, make = self.script.pop(0)
            frame = make(loop)
            if frame is None:
                continue
            frame.setdefault("who", WHO)
            frame["seq"] = next(self.seq)
            assert self.writer.send(frame)

    def _collect(self, loop, t_s):
        while self.hooks and t_s >= self.hooks[0][0] - 1e-9:
            self.hooks.pop(0)[1](loop)  # observers that run after the task
        self.reader.fill()
        while (msg := self.reader.next()) is not None:
            if msg.get("op") == "reply":
                self.replies.append((t_s, msg))

    def after_cycle(self, loop, t_s):
        self._send_due(loop, t_s)
        keep = self.task.after_cycle(loop, t_s)
        self._collect(loop, t_s)
        if t_s >= self.end_t_s and not loop.stop_requested:
            loop.request_stop("test complete")
        return keep

    def while_stopping(self, loop, t_s):
        self._send_due(loop, t_s)
        self.task.while_stopping(loop, t_s)
        self._collect(loop, t_s)


class Harness:
    def __init__(self, tmp_path, *overrides):
        loaded = load_config(
            None, ["sim.time_base=lockstep", f"loop.rate_hz={RATE}", f"recorder.directory={tmp_path}", *overrides]
        )
        self.cfg = loaded.config
        self.rt = Runtime(loaded, tmp_path / "service.mcap")
        self.planner = Planner(self.cfg)
        self.block = StatusBlock(64)
        cmd_r, cmd_w = os.pipe()
        reply_r, reply_w = os.pipe()
        os.set_blocking(cmd_w, False)
        os.set_blocking(reply_r, False)
        self.link = LoopLink(self.block, cmd_r, reply_w)
        self.writer, self.reader = FrameWriter(cmd_w), FrameReader(reply_r)
        self.task = ServiceTask(self.link, None, plan_tolerance_rad=self.cfg.service.plan_tolerance_rad)

    def run(self, script, end_t_s, hooks=()):
        self.scripted = Scripted(self.task, self.writer, self.reader, script, end_t_s)
        self.scripted.hooks = sorted(hooks, key=lambda item: item[0])
        rt = self.rt
        rt.start()
        try:
            rt.loop.p.controller = rt.make_controller(self.cfg.controller)
            rt.loop.run(self.scripted)
            self.final_outputs = rt.driver.actuator  # what the simulated card holds after the loop
        finally:
            result = rt.finish()
            self.link.close()
            os.close(self.writer.fd)
            os.close(self.reader.fd)
            self.block.close()
        self.log = read_log(result.parts)
        return self.log

    # frames the server would send
    def op(self, name, **args):
        return lambda loop: {"op": name, "args": args}

    def goto(self, q, time_s=None):
        return lambda loop: {"op": "goto", "plan": self.planner.goto(loop.measured_q.copy(), q, None, time_s)}

    def goto_planned_while_moving(self, q, moving: bool = True):
        """A goto planned as the server plans it while tracking — from this cycle's measured angles,
        speeds and loop time (``moving``), or from the angles alone as at rest — to be sent later
        (the server's round trip). Returns the script functions (plan, send) and the stash they share."""
        stash = {}

        def plan(loop):
            t_s = float(loop.last_record[CYCLE_OFFSETS["t_s"][0]])
            stash["plan"] = self.planner.goto(
                loop.measured_q.copy(), q, None, None, (loop.measured_qd.copy(), t_s) if moving else None
            )
            stash["t_s"] = t_s
            return None

        def send(loop):
            return {"op": "goto", "plan": stash["plan"]}

        return plan, send, stash

    def track(self, overrides=(), from_here=False):
        return lambda loop: {
            "op": "track",
            "plan": self.planner.track(loop.measured_q.copy(), list(overrides), from_here),
        }

    def switch(self, name, overrides=()):
        return lambda loop: {"op": "switch", "controller": self.planner.controller(name, list(overrides))}

    def replies(self, op=None):
        return [m for _, m in self.scripted.replies]


def events(log, kind):
    return [e for e in log.events if e.get("kind") == kind]


def states(log):
    return [(e["from"], e["to"]) for e in events(log, "state")]


def first_after(cycles, t_s):
    return int(np.searchsorted(cycles["t_s"], t_s, side="right"))


# --------------------------------------------------------------------------------------------------
def test_the_daemon_never_arms_itself(tmp_path):
    h = Harness(tmp_path)
    log = h.run([], end_t_s=1.0)
    c = log.cycles
    assert len(c) >= int(RATE)
    assert not c["drive_enable"].any()
    assert set(np.unique(c["state"])) <= {CODE["disarmed"], CODE["stopped"]}
    assert states(log)[0] == ("starting", "disarmed")
    assert np.all(c["card_units"] == 0.0)


def test_arm_goto_completes_and_holds_the_target(tmp_path):
    h = Harness(tmp_path)
    target = (1.1, 2.6)
    log = h.run([(0.1, h.op("arm")), (0.2, h.goto(target))], end_t_s=2.5)
    c = log.cycles
    assert [r["ok"] for r in h.replies()] == [True, True]
    assert ("disarmed", "idle") in states(log) and ("idle", "tracking") in states(log)
    assert ("tracking", "idle") in states(log)  # the move completed
    done = next(e for e in events(log, "state") if e["from"] == "tracking" and e["to"] == "idle")
    assert "complete" in done["reason"]
    # the drives were disabled until the arm command, enabled after
    k_arm = first_after(c, 0.1)
    assert not c["drive_enable"][:k_arm].any() and c["drive_enable"][k_arm : k_arm + 10].all()
    # holding the target afterwards, and the arm is there
    k = first_after(c, 2.3)
    assert np.allclose(c["q_ref_rad"][k], target, atol=1e-9)
    assert np.max(np.abs(c["q_rad"][k] - np.asarray(target))) < 0.03


@pytest.mark.parametrize("sim", ["noisy", "ideal"])
def test_switch_is_bumpless_at_a_cycle_boundary(tmp_path, sim):
    h = Harness(tmp_path, *(["sim.ideal=true"] if sim == "ideal" else []))
    log = h.run([(0.1, h.op("arm")), (0.2, h.track()), (2.2, h.switch("pid"))], end_t_s=2.6)
    c = log.cycles
    ev = events(log, "controller")
    assert len(ev) == 1 and ev[0]["from"] == "computed-torque" and ev[0]["to"] == "pid"
    k = first_after(c, ev[0]["t_s"])  # the first cycle of the new law
    assert c["state"][k] == CODE["tracking"]
    tau = c["tau_ctrl_nm"]
    dtau = np.abs(np.diff(tau, axis=0)).max(1)
    normal = np.percentile(dtau[k - 201 : k - 1], 99)
    step = float(np.abs(tau[k] - tau[k - 1]).max())
    if sim == "noisy":  # the rig as simulated: the switch is lost in the normal cycle-to-cycle changes
        assert step <= 3.0 * normal, (step, normal)
    # what a naive (not bumpless) start of the same law would have done at that cycle
    naive = h.planner.controller("pid", [])
    ref = Reference(c["q_ref_rad"][k], c["qd_ref_rad_s"][k], c["qdd_ref_rad_s2"][k], float(c["ref_t_s"][k]))
    state = JointState(c["q_rad"][k], c["qd_rad_s"][k])
    naive.reset(float(c["t_s"][k]), state, ref, None)
    naive_tau = naive.update(float(c["t_s"][k]), 1.0 / RATE, state, ref, np.zeros(2, dtype=bool))
    naive_step = float(np.abs(naive_tau - tau[k - 1]).max())
    print(f"{sim}: switch step {step:.5f} N·m, normal p99 {normal:.5f} N·m, naive step {naive_step:.5f} N·m")
    if sim == "ideal":  # without sensor noise a naive start stands out: the test can tell them apart
        assert naive_step > 10.0 * step
        # what is left is one cycle of motion: switch_controller pairs this cycle's state with the
        # next cycle's reference, so the first error differs by about q̇·dt (kp·|q̇|·dt ≈ 3e-3 N·m here)
        qd = np.abs(c["qd_rad_s"][k - 1]).max()
        assert step <= 2.0 * max(h.cfg.controller.pid.kp) * qd / RATE + 2.0 * normal


def test_goto_while_tracking_starts_from_the_moving_state_without_a_step_in_the_reference(tmp_path):
    """A goto sent while the arm tracks the sine: planned from the measured angles and speeds, placed
    on the loop's time axis at the cycle they were measured in, so the reference goes on from the
    arm's motion; planned from rest (the old way) its speed would drop to zero at once."""
    target = (1.2, 2.4)
    runs = {}
    for moving in (True, False):
        h = Harness(tmp_path / str(moving))
        plan, send, stash = h.goto_planned_while_moving(target, moving=moving)
        log = h.run([(0.1, h.op("arm")), (0.2, h.track()), (2.2, plan), (2.2 + 5 / RATE, send)], end_t_s=5.0)
        assert [r["ok"] for r in h.replies()] == [True, True, True], h.replies()
        runs[moving] = (log.cycles, stash, log)
    c, stash, log = runs[True]
    k = first_after(c, 2.2 + 5 / RATE)  # the first cycle of the goto
    qd_arm = np.abs(c["qd_rad_s"][k - 1]).max()
    assert qd_arm > 0.3  # the arm was moving
    # the reference speed goes on from the arm's: the change is a few cycles of braking, not a drop to 0
    jump = np.abs(c["qd_ref_rad_s"][k] - c["qd_rad_s"][k - 1]).max()
    c0 = runs[False][0]
    jump_at_rest = np.abs(c0["qd_ref_rad_s"][k] - c0["qd_rad_s"][k - 1]).max()
    print(f"arm speed {qd_arm:.3f} rad/s; reference speed change {jump:.4f} (from rest: {jump_at_rest:.3f}) rad/s")
    assert jump < 0.2 * qd_arm and jump_at_rest > 0.8 * qd_arm, (jump, jump_at_rest, qd_arm)
    # the reference at that cycle is the plan at (loop time − measured time): the loop placed it there
    q_plan, qd_plan, _ = stash["plan"].trajectory.sample(float(c["t_s"][k]) - stash["t_s"])
    assert np.allclose(c["q_ref_rad"][k], q_plan, atol=1e-12) and np.allclose(c["qd_ref_rad_s"][k], qd_plan, atol=1e-12)
    assert np.allclose(stash["plan"].trajectory.sample(0.0)[1], c["qd_rad_s"][first_after(c, 2.2) - 1])
    # and the torque changes no more than in normal tracking, where the plan from rest kicks it
    dtau = np.abs(np.diff(c["tau_ctrl_nm"], axis=0)).max(1)
    dtau0 = np.abs(np.diff(c0["tau_ctrl_nm"], axis=0)).max(1)
    normal = np.percentile(dtau[k - 201 : k - 1], 99)
    print(
        f"torque change at the goto {dtau[k - 1 : k + 2].max():.4f}, from rest {dtau0[k - 1 : k + 2].max():.4f}, "
        f"normal p99 {normal:.4f} N·m"
    )
    assert dtau[k - 1 : k + 2].max() <= 3.0 * normal < dtau0[k - 1 : k + 2].max(), (
        dtau[k - 1 : k + 2],
        normal,
        dtau0[k - 1 : k + 2],
    )
    # it gets there and holds
    k_end = first_after(c, 4.8)
    assert ("tracking", "idle") in states(log)
    assert np.allclose(c["q_ref_rad"][k_end], target, atol=1e-9) and np.abs(c["q_rad"][k_end] - target).max() < 0.03


def test_a_move_planned_from_the_arms_motion_is_refused_once_the_arm_holds(tmp_path):
    h = Harness(tmp_path)
    plan, send, _ = h.goto_planned_while_moving((1.2, 2.4))
    log = h.run([(0.1, h.op("arm")), (0.2, h.track()), (1.5, plan), (1.51, h.op("hold")), (1.52, send)], end_t_s=2.0)
    reply = h.replies()[-1]
    assert not reply["ok"] and "planned from the arm's motion" in reply["message"] and "idle" in reply["message"]
    assert states(log).count(("idle", "tracking")) == 1  # only the track ever moved it


def test_track_runs_the_approach_then_the_reference(tmp_path):
    h = Harness(tmp_path)
    log = h.run([(0.1, h.op("arm")), (0.2, h.track())], end_t_s=2.0)
    motion = events(log, "motion")
    assert len(motion) == 1 and motion[0]["phase"] == "reference"
    c = log.cycles
    k = first_after(c, motion[0]["t_s"])
    sine0 = h.planner.track((0.8, 2.3), [], False).trajectory.start()
    # the reference starts where the approach ended, at rest: no jump in the reference
    assert np.allclose(c["q_ref_rad"][k], sine0, atol=1e-6)
    assert np.abs(np.diff(c["q_ref_rad"][k - 5 : k + 5], axis=0)).max() < 0.01
    assert c["state"][k + 50] == CODE["tracking"]


def test_track_from_here_starts_the_reference_at_once(tmp_path):
    start = Planner(load_config(None).config).track((0.8, 2.3), [], False).trajectory.start()
    h = Harness(tmp_path, f"sim.initial_q_rad=[{start[0] + 0.2}, {start[1] - 0.1}]")
    log = h.run([(0.1, h.op("arm")), (0.2, h.track(from_here=True))], end_t_s=1.0)
    assert not events(log, "motion")  # no approach phase
    c = log.cycles
    k = first_after(c, 0.2)
    assert np.allclose(c["q_ref_rad"][k], start, atol=1e-6)
    assert abs(c["error_rad"][k][0] + 0.2) < 0.02  # the initial error the controller must reject


def test_estop_is_an_immediate_latched_fault_and_reset_disarms(tmp_path):
    h = Harness(tmp_path)
    script = [
        (0.1, h.op("arm")),
        (0.2, h.goto((1.2, 2.7))),
        (0.4, h.op("estop", reason="test")),
        (0.5, h.goto((1.0, 2.5))),
        (0.52, h.op("arm")),
        (0.6, h.op("reset")),
        (0.7, h.op("arm")),
    ]
    log = h.run(script, end_t_s=1.0)
    ok = [r["ok"] for r in h.replies()]
    msgs = [r["message"] for r in h.replies()]
    assert ok == [True, True, True, False, False, True, True], msgs
    assert "faulted" in msgs[3] and "reset" in msgs[4]
    c = log.cycles
    trip = events(log, "trip")[0]
    assert trip["guard"] == "estop" and "tester" in trip["reason"] and "test" in trip["reason"]
    k = first_after(c, trip["t_s"])  # the very next cycle
    assert c["drive_enable"][k] == 0 and c["state"][k] == CODE["faulted"] and not c["card_units"][k].any()
    assert c["drive_enable"][k - 1] == 1
    assert ("faulted", "disarmed") in states(log) and states(log).count(("disarmed", "idle")) == 2


def test_disarm_holds_and_ramps_the_torque_to_zero(tmp_path):
    h = Harness(tmp_path, "sim.initial_q_rad=[0.9, 2.2]", "loop.stop_ramp_s=0.2")
    log = h.run([(0.1, h.op("arm")), (0.2, h.goto((1.3, 2.0), 0.6)), (0.4, h.op("disarm"))], end_t_s=1.2)
    c = log.cycles
    k0 = first_after(c, 0.4)
    n = int(0.2 * RATE)
    ramp = c[k0 : k0 + n]
    assert ramp["drive_enable"].all() and (ramp["state"] == CODE["idle"]).all()
    assert np.allclose(ramp["q_ref_rad"], ramp["q_ref_rad"][0])  # holding
    # |τ| is bounded by the ramp factor times what the law asks: it reaches zero
    assert np.abs(ramp["tau_ctrl_nm"][-1]).max() < 0.05 * np.abs(c["tau_ctrl_nm"][k0 - 20 : k0]).max() + 1e-9
    after = c[k0 + n + 1 :]
    assert not after["drive_enable"][:-1].any() and (after["state"][:-1] == CODE["disarmed"]).all()
    assert ("idle", "disarmed") in states(log)


def test_the_disarm_ramp_freezes_the_integral_and_a_stop_during_it_carries_it_on(tmp_path):
    # PID with integral, derivative on the error: its integral term is τ/ramp − kp·e − kd·ė
    h = Harness(
        tmp_path,
        "sim.initial_q_rad=[0.9, 2.2]",
        "loop.stop_ramp_s=0.2",
        "controller.name=pid",
        "controller.pid.ki=[2.0, 2.0]",
        "controller.pid.derivative_on=error",
    )
    log = h.run(
        [(0.1, h.op("arm")), (0.2, h.goto((1.3, 2.0), 0.6)), (0.4, h.op("disarm")), (0.5, h.op("stop"))], end_t_s=2.0
    )
    c = log.cycles
    k0 = first_after(c, 0.4)
    n = int(0.2 * RATE)
    ramp = c[k0 : k0 + n]
    # one ramp of n cycles: the disarm's (idle), carried on by the stop (stopping), not restarted
    assert set(np.unique(ramp["state"])) == {CODE["idle"], CODE["stopping"]} and ramp["drive_enable"].all()
    assert len(c) == k0 + n + 1  # then the final safe cycle, and the end
    assert c[-1]["state"] == CODE["stopped"] and c[-1]["drive_enable"] == 0 and np.all(c[-1]["card_units"] == 0)
    p = h.cfg.controller.pid
    pd = np.asarray(p.kp) * ramp["error_rad"] + np.asarray(p.kd) * ramp["error_rate_rad_s"]
    factor = 1.0 - np.arange(n) / n
    integral = ramp["tau_ctrl_nm"] / factor[:, None] - pd
    assert np.abs(integral[0]).max() > 1e-4
    assert np.allclose(integral, integral[0], rtol=1e-9, atol=1e-12)
    assert ("idle", "stopping") in states(log) and states(log)[-1] == ("stopping", "stopped")


def _the_loop_must_have_ended(loop):
    raise AssertionError(f"the loop still runs, in state {loop.state}")


def test_an_estop_during_the_stop_ramp_acts_at_once_and_the_stop_still_completes(tmp_path):
    h = Harness(tmp_path, "loop.stop_ramp_s=0.2")
    t_stop, t_estop = 0.5, 0.56
    log = h.run(
        [
            (0.1, h.op("arm")),
            (0.2, h.goto((1.3, 2.6), 3.0)),
            (t_stop, h.op("stop")),
            (t_estop, h.op("estop", reason="operator")),
        ],
        end_t_s=5.0,
        hooks=[(2.0, _the_loop_must_have_ended)],
    )
    c = log.cycles
    estop_reply = next(m for _, m in h.scripted.replies if "emergency stop" in (m.get("message") or ""))
    assert estop_reply["ok"]
    k = first_after(c, t_estop)  # the first cycle after the e-stop
    assert c["state"][k - 1] == CODE["stopping"] and c["drive_enable"][k - 1] == 1
    assert c["drive_enable"][k:].sum() == 0 and np.all(c["card_units"][k:] == 0.0)
    assert np.count_nonzero(c["state"] == CODE["stopping"]) < int(0.2 * RATE)  # it did not wait for the ramp
    assert ("stopping", "faulted") in states(log) and states(log)[-1] == ("faulted", "stopped")
    assert [e["guard"] for e in events(log, "trip")] == ["estop"]


def test_a_guard_tripping_during_the_stop_ramp_still_ends_the_stop(tmp_path):
    h = Harness(tmp_path, "loop.stop_ramp_s=0.2", 'sim.faults=[{kind="open_wiper", t_start_s=0.56, channel=0}]')
    log = h.run(
        [(0.1, h.op("arm")), (0.2, h.goto((1.3, 2.6), 3.0)), (0.5, h.op("stop"))],
        end_t_s=5.0,
        hooks=[(2.0, _the_loop_must_have_ended)],
    )
    c = log.cycles
    assert [e["guard"] for e in events(log, "trip")] == ["sensor"]
    assert ("stopping", "faulted") in states(log) and states(log)[-1] == ("faulted", "stopped")
    assert c["t_s"][-1] < 0.7 and c["drive_enable"][-1] == 0


def test_a_move_planned_from_a_stale_state_is_refused(tmp_path):
    h = Harness(tmp_path)

    def far(loop):
        return {"op": "goto", "plan": h.planner.goto(loop.measured_q + np.array([0.3, 0.0]), (1.0, 2.5))}

    log = h.run([(0.1, h.op("arm")), (0.2, far)], end_t_s=0.5)
    reply = h.replies()[1]
    assert not reply["ok"] and "moved" in reply["message"] and "plan_tolerance_rad" in reply["message"]
    assert not any(s == ("idle", "tracking") for s in states(log))


def test_every_command_is_recorded_with_its_sender(tmp_path):
    h = Harness(tmp_path)
    log = h.run([(0.1, h.op("arm")), (0.2, h.op("arm")), (0.3, h.op("hold"))], end_t_s=0.5)
    cmds = events(log, "command")
    assert [(e["op"], e["result"]) for e in cmds] == [("arm", "accepted"), ("arm", "refused"), ("hold", "accepted")]
    for e in cmds:
        assert (e["uid"], e["gid"], e["pid"], e["user"]) == (1000, 1000, 4242, "tester")
    assert "already armed" in cmds[1]["message"]


def test_stop_holds_ramps_and_ends_with_drives_disabled(tmp_path):
    h = Harness(tmp_path)
    log = h.run([(0.1, h.op("arm")), (0.2, h.goto((1.2, 2.7), 1.0)), (0.5, h.op("stop"))], end_t_s=5.0)
    c = log.cycles
    assert states(log)[-2:] == [("tracking", "stopping"), ("stopping", "stopped")]
    assert c["t_s"][-1] < 1.0  # the stop ended the loop
    stopping = c[c["state"] == CODE["stopping"]]
    n = int(round(h.cfg.loop.stop_ramp_s * RATE))
    assert len(stopping) == n and np.allclose(stopping["q_ref_rad"], stopping["q_ref_rad"][0])  # holding
    # the torque is ramped down to its last 1/n step, then the drives are disabled
    before = np.abs(c["tau_ctrl_nm"][c["state"] == CODE["tracking"]][-20:]).max()
    assert np.abs(stopping["tau_ctrl_nm"][-1]).max() <= 2.0 * before / n + 1e-6
    assert not h.final_outputs.drive_enable and not any(h.final_outputs.requested_units)


def test_losing_the_server_is_a_controlled_stop(tmp_path):
    h = Harness(tmp_path)

    def close_server_end(loop):
        os.close(h.writer.fd)
        h.writer.fd = os.open(os.devnull, os.O_WRONLY)  # keep the harness's close() harmless
        return None

    log = h.run([(0.1, h.op("arm")), (0.3, close_server_end)], end_t_s=5.0)
    assert h.task.link_lost
    assert any("control-socket server" in e.get("message", "") for e in events(log, "warning"))
    assert states(log)[-1] == ("stopping", "stopped") and log.cycles["t_s"][-1] < 1.0


def test_status_block_follows_the_loop(tmp_path):
    h = Harness(tmp_path)
    from sepa.service.link import StatusReader

    seen = {}

    def peek(loop):
        r = StatusReader(h.block.path)
        seen["snap"] = r.snapshot()
        seen["cycles"] = loop.counters.cycles
        seen["q"] = loop.measured_q.copy()
        r.close()

    h.run([(0.1, h.op("arm"))], end_t_s=0.4, hooks=[(0.3, peek)])
    snap = seen["snap"]
    assert snap.cycles == seen["cycles"] and snap.state_code == CODE["idle"] and snap.drive_enable
    assert np.allclose(snap.q_rad, seen["q"])


# --- sd_notify from a real-time loop, and a stuck control thread ---------------------------------
class HoldableDriver:
    """The real simulated driver, whose read() blocks while ``free`` is clear (a stuck control thread)."""

    def __init__(self, inner):
        self.inner = inner
        self.free = threading.Event()
        self.free.set()

    def read(self, timeout_s):
        self.free.wait()
        return self.inner.read(timeout_s)

    def __getattr__(self, name):
        return getattr(self.inner, name)


def test_watchdog_pings_only_while_the_loop_runs(tmp_path):
    name = f"@sepa-test-wd-{os.getpid()}"
    srv = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    srv.bind(socket_address(name))
    srv.settimeout(0.05)
    loaded = load_config(
        None,
        [
            "sim.time_base=realtime",
            "loop.rate_hz=200",
            f"recorder.directory={tmp_path}",
            "loop.realtime.lock_memory=false",
            "loop.realtime.fifo_priority=1",
        ],
    )
    loaded.config.loop.realtime.fifo_priority = None  # never SCHED_FIFO in a test (TOML has no null)
    rt = Runtime(loaded, tmp_path / "wd.mcap")
    driver = HoldableDriver(rt.driver)
    rt.driver = rt.loop.p.driver = driver
    notifier = Notifier(name, watchdog_s=0.3)  # pings every 0.1 s
    task = ServiceTask(None, notifier, status_period_s=0.2)
    got: list[tuple[float, str]] = []

    def drain(seconds):
        end = time.monotonic() + seconds
        while time.monotonic() < end:
            try:
                got.append((time.monotonic(), srv.recv(4096).decode()))
            except socket.timeout:
                pass

    def wait_for(pred, limit_s=10.0):
        end = time.monotonic() + limit_s
        while time.monotonic() < end and not pred():
            drain(0.05)
        assert pred()

    rt.start()
    thread = threading.Thread(target=rt.loop.run, args=(task,), daemon=True)
    thread.start()
    try:
        wait_for(lambda: any(m.startswith("READY=1") for _, m in got))
        assert "disarmed" in next(m for _, m in got if m.startswith("READY=1"))
        wait_for(lambda: sum(m == "WATCHDOG=1" for _, m in got) >= 3)
        wait_for(lambda: any(m.startswith("STATUS=") for _, m in got))
        driver.free.clear()  # the control thread blocks in read()
        drain(0.3)  # a ping already under way may still land
        t_stuck = time.monotonic()
        drain(1.2)
        assert not [m for t, m in got if t > t_stuck and m == "WATCHDOG=1"]
        driver.free.set()
        wait_for(lambda: any(t > t_stuck and m == "WATCHDOG=1" for t, m in got))
        rt.loop.request_stop("test complete")
        thread.join(10)
        assert not thread.is_alive()
        drain(0.1)
        assert any(m.startswith("STOPPING=1") for _, m in got)
    finally:
        driver.free.set()
        rt.loop.request_stop("test cleanup")
        thread.join(10)
        rt.finish()
        srv.close()
        notifier.close()
