"""The service's state machine under random command sequences (hypothesis, derandomized: the same
examples every run), on the real loop in lockstep through the test harness of test_service_task.

Whatever is sent, and whenever, the log must show the invariants the daemon promises:

- the drives are enabled only in idle, tracking and stopping, and never before an accepted `arm`;
- with the drives disabled every output is 0; a faulted cycle never drives;
- a fault stays latched until an accepted `reset`;
- every command gets an answer;
- a stop always ends the loop within the stop ramp (plus the final safe cycle), in `stopped`.

(A stop interrupted by a trip used to leave the loop running: this is the test that generalises it.)
"""

from __future__ import annotations

import numpy as np
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from test_service_task import CODE, RATE, Harness, events, states

from sepa.service.planner import PlanRefused

RAMP_S = 0.1
END_S = 1.6
TARGETS = [(1.3, 2.6), (1.0, 2.3), (1.6, 3.0)]
DRIVING = {CODE["idle"], CODE["tracking"], CODE["stopping"]}


def _frame(h: Harness, op: str, arg: int):
    """The frame the server would send for ``op`` (planned now, from the measured state)."""

    def make(loop):
        try:
            if op == "goto":
                return {"op": "goto", "plan": h.planner.goto(loop.measured_q.copy(), TARGETS[arg % 3], None, 0.6)}
            if op == "track":
                return {"op": "track", "plan": h.planner.track(loop.measured_q.copy(), [], bool(arg % 2))}
            if op == "switch":
                return {"op": "switch", "controller": h.planner.controller(("pid", "computed-torque")[arg % 2], [])}
        except PlanRefused:
            return None  # the server answers that itself; nothing reaches the loop
        return {"op": op, "args": {}}

    return make


def _loop_must_have_ended(loop):
    raise AssertionError(f"the loop still runs after the stop, in state {loop.state}")


commands = st.lists(
    st.tuples(
        st.floats(0.02, END_S - 0.05),
        st.sampled_from(["arm", "arm", "disarm", "estop", "reset", "hold", "goto", "goto", "track", "switch", "stop"]),
        st.integers(0, 5),
    ),
    min_size=1,
    max_size=14,
)


@settings(
    max_examples=25,
    deadline=None,
    derandomize=True,
    suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow],
)
@given(script=commands, fault_at=st.one_of(st.none(), st.floats(0.1, END_S)))
def test_random_command_sequences_keep_the_state_machine_invariants(tmp_path_factory, script, fault_at):
    overrides = [f"loop.stop_ramp_s={RAMP_S}"]
    if fault_at is not None:
        overrides.append(
            f'sim.faults=[{{kind="open_wiper", t_start_s={fault_at:.4f}, channel=1, t_end_s={fault_at + 0.05:.4f}}}]'
        )
    h = Harness(tmp_path_factory.mktemp("sm"), *overrides)
    timed = sorted((round(t, 3), op, arg) for t, op, arg in script)
    log = h.run(
        [(t, _frame(h, op, arg)) for t, op, arg in timed],
        end_t_s=END_S,
        hooks=[(END_S + RAMP_S + 0.5, _loop_must_have_ended)],
    )
    c = log.cycles
    cmds = events(log, "command")
    accepted = [(e["op"], e["t_s"]) for e in cmds if e["result"] == "accepted"]
    # every frame that reached the loop was answered
    assert len(h.replies()) == len(cmds)

    enable = c["drive_enable"] == 1
    assert set(np.unique(c["state"][enable])) <= DRIVING
    assert np.all(c["card_units"][~enable] == 0.0)
    assert not enable[c["state"] == CODE["faulted"]].any()
    t_arms = [e["t_s"] for e in cmds if e["op"] == "arm" and e["result"] == "accepted"]
    if t_arms:
        assert not enable[c["t_s"] <= t_arms[0]].any()
    else:
        assert not enable.any()
    # a fault stays latched until a reset is accepted
    codes = c["state"]
    for k in np.nonzero((codes[1:] != CODE["faulted"]) & (codes[:-1] == CODE["faulted"]))[0]:
        left = c["t_s"][k + 1]
        resets = [e["t_s"] for e in cmds if e["op"] == "reset" and e["result"] == "accepted"]
        assert any(abs(t - c["t_s"][k]) < 1.5 / RATE for t in resets) or codes[k + 1] == CODE["stopped"], left
    # the stop ends the loop in time, in "stopped"
    t_stop = min([t for op, t in accepted if op == "stop"] + [END_S])
    assert c["t_s"][-1] <= t_stop + RAMP_S + 3.0 / RATE + 1e-9
    assert states(log)[-1][1] == "stopped" and codes[-1] == CODE["stopped"] and not enable[-1]
    assert h.final_outputs.drive_enable is False
