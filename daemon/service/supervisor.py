"""The service task: the daemon's state machine, run by the control loop between cycles.

    starting → disarmed ─arm→ idle (holding position) ─goto/track→ tracking ─(motion done)/hold→ idle …
    idle/tracking ─disarm→ (hold, torque ramped to zero) → disarmed
    any ─guard trip / estop→ faulted (latched, safe outputs at once) ─reset→ disarmed
    any ─stop / SIGTERM→ stopping (hold, torque ramped to zero, drives disabled) → stopped
    stopping ─guard trip / estop→ faulted → stopped (the stop completes with the drives off)

The daemon never arms itself: it starts disarmed, also after a restart by systemd or a crash.

Per cycle (``after_cycle``), cheap and bounded: publish the cycle into the shared status block,
take at most one command frame from the server (already parsed, authorised, planned and
validated there) and apply it (it takes effect at the next cycle boundary), advance the running
motion, send an info frame when the state/controller/reference/trips changed, and talk to systemd
(READY=1 once, WATCHDOG=1 every watchdog interval / 3, STATUS= about once a second,
STOPPING=1 when a stop begins), all from the control thread itself. During the stop ramp the
loop calls ``while_stopping`` instead: status, one command (only ``estop`` is accepted), watchdog.

Every transition is a ``state`` event (``ControlLoop.set_state``); every command (accepted or
refused, here or by the server) is a ``command`` event with the sender's uid, gid, pid and user.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass

import numpy as np

from sepa.controllers.base import JointState, Reference
from sepa.loop import ActiveReference, SwitchRefused
from sepa.service.protocol import why_not
from sepa.trajectories import fmt_q


def who_text(who: dict) -> str:
    user = who.get("user") or f"uid {who.get('uid')}"
    return f"{user} (uid {who.get('uid')}, pid {who.get('pid')})"


@dataclass
class Motion:
    """The motion being run: ``phase`` goto | approach | reference, ending at loop time ``end_t_s``."""

    phase: str
    end_t_s: float
    name: str
    then: tuple | None = None  # approach: (trajectory, name) of the reference that follows


class ServiceTask:
    """The loop task of the service (``begin`` / ``after_cycle``, as sepa.loop.RunTask).

    ``link``: the loop's end of the server link (None: no server, e.g. in-process tests of the
    notifications); ``notifier``: sd_notify; ``crash``: what is known about a crashed previous
    run (recorded as ``crash_detected``); ``on_ready(loop)``: called once the loop runs.
    """

    def __init__(
        self,
        link,
        notifier,
        *,
        status_period_s: float = 1.0,
        plan_tolerance_rad: float = 0.05,
        crash: dict | None = None,
        on_ready=None,
    ):
        self.link = link
        self.notifier = notifier
        self.crash = crash
        self.on_ready = on_ready
        self.status_period_s = float(status_period_s)
        self.plan_tolerance_rad = float(plan_tolerance_rad)
        self.link_lost = False
        self.ready = False
        self._motion: Motion | None = None
        #: a disarm is ramping the torque down (the loop's torque ramp); the drives go off when it ends
        self._disarming = False
        self.stopping = False
        self._first = True
        self._seen = (None, -1, None, None)
        ping = notifier.watchdog_ping_s if notifier is not None else None
        self._wd_period = ping
        self._next_wd = -math.inf if ping else math.inf
        self._next_status = -math.inf
        self._next_note = -math.inf

    # --- the task protocol ---------------------------------------------------------------------
    def begin(self, loop, t_s: float) -> None:
        loop.set_state(t_s, "disarmed", "service started: the drives stay disabled until an explicit arm command")
        if self.crash:
            loop.p.recorder.put_event(t_s, "crash_detected", **self.crash)

    def after_cycle(self, loop, t_s: float) -> bool:
        if self._first:
            self._first = False
            self._hold(loop, t_s, loop.measured_q, "none (disarmed)")
        if self.stopping and loop.state == "faulted":
            # a trip (a guard, an e-stop) ended the stop's ramp: the drives are off; finish the stop
            loop.begin_stop(t_s, "stop completed after the fault: drives disabled", "stopped")
            return True
        self._serve_link(loop, t_s)
        if self._disarming and not loop.ramping:
            self._ramp_done(loop, t_s)
        m = self._motion
        if m is not None and t_s >= m.end_t_s:
            self._motion_done(loop, t_s, m)
        seen = self._seen
        if (
            loop.state != seen[0]
            or len(loop.p.guards.trips) != seen[1]
            or loop.p.controller is not seen[2]
            or loop.reference is not seen[3]
        ):
            self._changed(loop, t_s)
        now = time.monotonic()
        if now >= self._next_note:
            self._notify(loop, now)
        if loop.stop_requested and not self.stopping:
            self._stop(loop, t_s, loop.stop_reason)
        return True

    def while_stopping(self, loop, t_s: float) -> None:
        """Between the cycles of the stop ramp: the status block stays fresh, an e-stop acts at once
        (anything else is refused: the daemon is stopping), and systemd's watchdog is kept fed."""
        self._serve_link(loop, t_s)
        now = time.monotonic()
        if now >= self._next_note:
            self._notify(loop, now)

    def _serve_link(self, loop, t_s: float) -> None:
        """Publish this cycle's status; take and handle at most one command."""
        link = self.link
        if link is None:
            return
        link.block.publish(loop.last_record, loop.counters)
        msg = link.take()
        if msg is not None:
            self._handle(loop, t_s, msg)
        elif link.lost and not self.link_lost:
            self._link_lost(loop, t_s)
        link.flush()

    # --- commands ------------------------------------------------------------------------------
    def _handle(self, loop, t_s: float, msg: dict) -> None:
        op = msg.get("op")
        if op == "record":  # a request the server refused: only logged (and acknowledged)
            loop.p.recorder.put_event(t_s, "command", **msg.get("event", {}))
            if self.link is not None and "seq" in msg:
                self.link.send({"op": "reply", "seq": msg["seq"], "ok": True})
            return
        who = msg.get("who", {})
        expires_ns = msg.get("expires_ns")
        error = "refused"
        if expires_ns is not None and time.monotonic_ns() > expires_ns:
            # its client has been (or is being) told 'timeout': executing it now would act behind its back
            late_ms = (time.monotonic_ns() - expires_ns) / 1e6
            ok, text, data, error = (
                False,
                f"{op} not applied: the loop took it {late_ms:.0f} ms after its deadline",
                None,
                "timeout",
            )
        else:
            try:
                handler = getattr(self, f"_op_{op}")
                ok, text, data = handler(loop, t_s, msg, who)
            except Exception as exc:  # noqa: BLE001 - a bug in one command must not take the loop down
                ok, text, data = False, f"{op}: internal error: {type(exc).__name__}: {exc}", None
        event = dict(op=op, **who, args=msg.get("args") or {}, result="accepted" if ok else "refused", message=text)
        loop.p.recorder.put_event(t_s, "command", **event)
        if self.link is not None and "seq" in msg:
            self.link.send(
                {
                    "op": "reply",
                    "seq": msg["seq"],
                    "ok": ok,
                    "message": text,
                    "state": loop.state,
                    "data": data,
                    "error": None if ok else error,
                }
            )
        self._changed(loop, t_s)

    def _refusal(self, loop, op: str) -> str | None:
        return why_not(op, loop.state, self._disarming)

    def _op_arm(self, loop, t_s, msg, who):
        reason = self._refusal(loop, "arm")
        if reason:
            return False, reason, None
        q = np.array(loop.measured_q, dtype=float)
        self._hold(loop, t_s, q, f"hold at {fmt_q(q)} rad")
        z = np.zeros(2)
        loop.p.controller.reset(
            t_s,
            JointState(q.copy(), np.array(loop.measured_qd, dtype=float)),
            Reference(q.copy(), z, z.copy(), 0.0),
            None,
        )
        loop.set_state(t_s, "idle", f"armed by {who_text(who)}: holding at {fmt_q(q)} rad")
        return True, f"armed: holding at {fmt_q(q)} rad", None

    def _op_disarm(self, loop, t_s, msg, who):
        reason = self._refusal(loop, "disarm")
        if reason:
            return False, reason, None
        self._motion = None
        q = self._hold_here(loop, t_s)
        n = int(round(loop.p.stop_ramp_s * loop.p.rate_hz))
        if n <= 0:
            loop.set_state(t_s, "disarmed", f"disarmed by {who_text(who)}: drives disabled")
            return True, "disarmed: drives disabled", None
        loop.start_torque_ramp()
        self._disarming = True
        loop.set_state(t_s, "idle", f"disarm by {who_text(who)}: holding at {fmt_q(q)} rad, torque ramping to zero")
        return (
            True,
            f"disarming: torque ramps to zero over {loop.p.stop_ramp_s:g} s, then the drives are disabled",
            None,
        )

    def _op_estop(self, loop, t_s, msg, who):
        reason = (msg.get("args") or {}).get("reason") or ""
        self._cancel(loop)
        text = f"emergency stop command from {who_text(who)}" + (f": {reason}" if reason else "")
        already = loop.state == "faulted"
        loop.trip(t_s, "estop", text)
        return True, ("already faulted; " if already else "") + "emergency stop: outputs safe, fault latched", None

    def _op_reset(self, loop, t_s, msg, who):
        reason = self._refusal(loop, "reset")
        if reason:
            return False, reason, None
        cleared = loop.p.guards.reset()
        loop.counters.consecutive_late = 0
        self._hold(loop, t_s, loop.measured_q, "none (disarmed)")
        names = ", ".join(t.guard for t in cleared) or "none"
        loop.set_state(t_s, "disarmed", f"reset by {who_text(who)}: cleared {names}; drives stay disabled")
        return True, f"fault reset (cleared: {names}); disarmed", {"cleared": [t.as_dict() for t in cleared]}

    def _op_hold(self, loop, t_s, msg, who):
        reason = self._refusal(loop, "hold")
        if reason:
            return False, reason, None
        self._motion = None
        q = self._hold_here(loop, t_s)
        loop.set_state(t_s, "idle", f"hold by {who_text(who)} at {fmt_q(q)} rad")
        return True, f"holding at {fmt_q(q)} rad", None

    def _op_goto(self, loop, t_s, msg, who):
        return self._start_plan(loop, t_s, msg["plan"], who, "goto")

    def _op_track(self, loop, t_s, msg, who):
        return self._start_plan(loop, t_s, msg["plan"], who, "track")

    def _start_plan(self, loop, t_s, plan, who, op):
        reason = self._refusal(loop, op)
        if reason:
            return False, reason, None
        if loop.p.recorder.hold_requested:
            return False, f"{op} refused: logging has stopped (disk full or writer lost); the arm holds", None
        if plan.t0_s is not None and loop.state != "tracking":
            return (
                False,
                (f"{op} refused: it was planned from the arm's motion, and the arm is {loop.state} now: send it again"),
                None,
            )
        from_ref = getattr(plan, "from_ref", None)
        if from_ref is not None and (
            loop.reference.name != from_ref[0] or abs(loop.reference.t0_s - from_ref[1]) > 1e-9
        ):
            # planned to take over from a reference the loop no longer follows (a hold, another motion)
            return (
                False,
                (
                    f"{op} refused: it was planned to take over from the reference {from_ref[0]!r}, and the "
                    f"loop follows {loop.reference.name!r} now: send it again"
                ),
                None,
            )
        # a move planned from a moving arm starts on the loop's time axis where its state was measured
        # (or, taking over from the reference, where it was predicted: until then it is that reference):
        # the arm should be where the move is by now
        # Taking over from the reference the loop follows, the reference stays continuous whatever the
        # arm's tracking error (which the following-error guard bounds): nothing to compare.
        expected = plan.q0_rad if plan.t0_s is None else plan.first.sample(t_s - plan.t0_s)[0]
        moved = float(np.max(np.abs(np.asarray(loop.measured_q) - np.asarray(expected))))
        if from_ref is None and moved > self.plan_tolerance_rad:
            return (
                False,
                (
                    f"{op} refused: the arm moved {moved:.3f} rad since the move was planned "
                    f"(more than service.plan_tolerance_rad = {self.plan_tolerance_rad:g}): send it again"
                ),
                None,
            )
        if plan.approach is not None:
            loop.start_reference(t_s, plan.approach, f"approach to {plan.name}", plan.t0_s)
            self._motion = Motion(
                "approach",
                loop.reference.t0_s + plan.approach.duration_s,
                loop.reference.name,
                (plan.trajectory, plan.name),
            )
        else:
            loop.start_reference(t_s, plan.trajectory, plan.name, plan.t0_s)
            self._motion = Motion(
                "goto" if op == "goto" else "reference", loop.reference.t0_s + plan.trajectory.duration_s, plan.name
            )
        loop.set_state(t_s, "tracking", f"{op} by {who_text(who)}: {plan.detail or plan.name}")
        return True, f"{op}: {plan.detail or plan.name}", {"phase": self._motion.phase}

    def _op_switch(self, loop, t_s, msg, who):
        reason = self._refusal(loop, "switch")
        if reason:
            return False, reason, None
        if self._disarming:
            return False, "switch refused: a disarm is ramping the torque down", None
        new = msg["controller"]
        old = loop.p.controller.name
        try:
            loop.switch_controller(t_s, new)
        except SwitchRefused as exc:
            return False, str(exc), None
        text = f"controller {old} → {new.name} (bumpless: from the measured state and the last torque)"
        loop.p.recorder.put_event(t_s, "controller", **{"from": old, "to": new.name, "by": who_text(who)})
        return True, text, {"controller": new.name}

    def _op_stop(self, loop, t_s, msg, who):
        loop.request_stop(f"stop command from {who_text(who)}")
        return True, "controlled stop: hold, torque ramped to zero, drives disabled, log closed", None

    # --- motions and holds ---------------------------------------------------------------------
    def _hold(self, loop, t_s: float, q, name: str) -> None:
        """Hold ``q`` from the next cycle on (a zero-speed reference)."""
        loop.reference = ActiveReference(None, t_s + loop.period_s, name, hold_q=np.array(q, dtype=float))

    def _hold_here(self, loop, t_s: float) -> np.ndarray:
        """Hold where the reference is at the next cycle; returns that position, rad."""
        q = np.array(loop.reference.sample(t_s + loop.period_s)[0], dtype=float)
        self._hold(loop, t_s, q, f"hold at {fmt_q(q)} rad")
        return q

    def _motion_done(self, loop, t_s: float, m: Motion) -> None:
        if m.phase == "approach" and m.then is not None:
            trajectory, name = m.then
            loop.start_reference(t_s, trajectory, name)
            self._motion = Motion("reference", loop.reference.t0_s + trajectory.duration_s, name)
            loop.p.recorder.put_event(t_s, "motion", phase="reference", name=name, note="approach complete")
            return
        self._motion = None
        q = self._hold_here(loop, t_s)
        loop.set_state(t_s, "idle", f"{m.name} complete: holding at {fmt_q(q)} rad")

    def _cancel(self, loop) -> None:
        """Forget the motion and any disarm ramp (fault, estop, a finished ramp)."""
        self._motion = None
        if self._disarming:
            loop.cancel_torque_ramp()
            self._disarming = False

    def _ramp_done(self, loop, t_s: float) -> None:
        self._cancel(loop)
        if loop.state in ("idle", "tracking"):
            loop.set_state(t_s, "disarmed", "torque ramped to zero, drives disabled")

    def _stop(self, loop, t_s: float, reason: str) -> None:
        self.stopping = True
        self._motion = None  # a disarm ramp in progress carries on as the stop's ramp
        if self.notifier is not None:
            self.notifier.stopping(f"stopping: {reason}")
        loop.begin_stop(t_s, reason or "stop requested", "stopped")
        self._changed(loop, t_s)
        if self.link is not None:
            self.link.flush()

    def _link_lost(self, loop, t_s: float) -> None:
        self.link_lost = True
        loop.p.recorder.put_event(
            t_s,
            "warning",
            message="the control-socket server process ended: no commands can reach the daemon; stopping (controlled)",
        )
        loop.request_stop("control-socket server lost")

    # --- change notices ------------------------------------------------------------------------
    def _changed(self, loop, t_s: float) -> None:
        if loop.state not in ("tracking",) and self._motion is not None:
            self._motion = None
        if loop.state == "faulted" and self._disarming:
            self._cancel(loop)  # drives are off (the loop ended its ramp); nothing is disarming now
        trips = loop.p.guards.trips
        self._seen = (loop.state, len(trips), loop.p.controller, loop.reference)
        if self.link is not None:
            self.link.send(
                {
                    "op": "info",
                    "t_s": t_s,
                    "state": loop.state,
                    "disarming": self._disarming,
                    "phase": self._motion.phase if self._motion else None,
                    "controller": loop.p.controller.name,
                    "trajectory": loop.reference.name,
                    "ref_t0_s": loop.reference.t0_s,
                    "trips": [t.as_dict() for t in trips],
                }
            )

    def _notify(self, loop, now: float) -> None:
        n = self.notifier
        if not self.ready:
            self.ready = True
            if n is not None:
                n.ready(self.status_text(loop))
            self._next_status = now + self.status_period_s
            if self.on_ready is not None:
                self.on_ready(loop)
        if now >= self._next_wd:
            if n is not None:
                n.watchdog()
            self._next_wd = now + self._wd_period
        if now >= self._next_status:
            if n is not None:
                n.status(self.status_text(loop))
            self._next_status = now + self.status_period_s
        self._next_note = min(self._next_wd, self._next_status)

    def status_text(self, loop) -> str:
        c = loop.counters
        state = loop.state + (" (disarming)" if self._disarming else "")
        phase = f" [{self._motion.phase}]" if self._motion is not None else ""
        return (
            f"{state}{phase}; {loop.p.controller.name}; {c.cycles} cycles, {c.late_cycles} late, "
            f"max latency {c.max_latency_s * 1e6:.0f} us"
        )
