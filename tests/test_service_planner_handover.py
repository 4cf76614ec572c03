"""A new motion for a moving arm, planned as the server plans it: from the state the loop's
reference predicts for a cycle ahead, and handed over there (issue 15: `track --set
trajectory.omega_rad_s=1.5708` while tracking used to be refused 2 times out of 3 with "the arm
moved … since the move was planned"). Lockstep, through the real link pipes and ServiceTask."""

from __future__ import annotations

import numpy as np
import pytest
from test_service_task import RATE, Harness, events

from sepa.record_layout import CYCLE_OFFSETS
from sepa.service.planner import Handover, Planner

NEW = ["trajectory.omega_rad_s=1.5708"]
LEAD_S, ROUND_TRIP_S = 0.3, 0.2  # the server predicts 0.3 s ahead; the frame reaches the loop 0.2 s later


def loop_time(loop) -> float:
    return float(loop.last_record[CYCLE_OFFSETS["t_s"][0]])


def planned_while_tracking(h, predicted: bool):
    """(plan, send): plan the new track as the server does at the cycle ``plan`` runs in, hand it to
    the loop when ``send`` runs."""
    stash = {}

    def plan(loop):
        t = loop_time(loop)
        ref = loop.reference
        seg = ref.trajectory.after if isinstance(ref.trajectory, Handover) else ref.trajectory
        pred = Planner.predicted_start(seg, ref.t0_s, t, LEAD_S) if predicted else None
        if pred is None:  # as before: from the measured state of this cycle
            stash["plan"] = h.planner.track(loop.measured_q.copy(), NEW, False, (loop.measured_qd.copy(), t))
        else:
            p = h.planner.track(pred[0], NEW, False, (pred[1], pred[2]))
            stash["plan"] = Planner.hand_over(p, seg, ref.t0_s, ref.name)
        return None

    def send(loop):
        return {"op": "track", "plan": stash["plan"]}

    return plan, send


def run_change_at(tmp_path, t_plan: float, predicted: bool):
    h = Harness(tmp_path)
    plan, send = planned_while_tracking(h, predicted)
    log = h.run(
        [(0.1, h.op("arm")), (0.2, h.track()), (t_plan, plan), (t_plan + ROUND_TRIP_S, send)], end_t_s=t_plan + 2.0
    )
    return h, log


@pytest.mark.parametrize("t_plan", [1.5, 3.0, 4.5, 6.0])
def test_a_new_track_while_tracking_is_accepted_wherever_the_arm_is_on_its_path(tmp_path, t_plan):
    h, log = run_change_at(tmp_path, t_plan, predicted=True)
    arm, first, change = h.replies()
    assert arm["ok"] and first["ok"]
    assert change["ok"], change["message"]
    c = log.cycles
    tracking = c[(c["t_s"] > 0.3) & (c["t_s"] < t_plan + 2.0)]
    # the reference is continuous through the hand-over: no step bigger than the speed allows in a period
    step = np.abs(np.diff(tracking["q_ref_rad"], axis=0)).max()
    qd_max = np.abs(tracking["qd_ref_rad_s"]).max() if "qd_ref_rad_s" in c.dtype.names else 2.0
    assert step <= 1.5 * qd_max / RATE + 1e-6, (step, qd_max)
    cmds = [(e["op"], e["result"]) for e in events(log, "command")]
    assert cmds == [("arm", "accepted"), ("track", "accepted"), ("track", "accepted")]


def test_planned_from_the_measured_state_the_same_changes_are_refused(tmp_path):
    """What the prediction fixes: the old way, from the state measured at the snapshot, fails
    where the arm moves fast (the quintic brakes at once while the arm carries on along the sine)."""
    refused = 0
    for i, t_plan in enumerate([1.5, 3.0, 4.5, 6.0]):
        h, _ = run_change_at(tmp_path / str(i), t_plan, predicted=False)
        change = h.replies()[2]
        refused += (not change["ok"]) and "since the move was planned" in change["message"]
    assert refused >= 3  # lockstep: all four are, today
