"""The daemon's states, their codes (recorded per cycle as ``state``) and the one transition table.

    starting → disarmed (drives disabled) → [arm] → idle (holding position) → tracking → idle …
    any state → faulted (latched; safe outputs) → [reset] → disarmed
    any state → stopping (hold, ramp torque to zero, disable drives) → stopped
    emergency stop from any state: an immediate latched fault

A foreground ``sepa run`` goes starting → tracking → stopping → stopped/completed, or → faulted.

:class:`State` is a ``str`` enum: a state compares equal to its name (``State.IDLE == "idle"``),
so logs, the socket protocol and the status keep their plain names. The loop (``ControlLoop.
set_state``) refuses any change :data:`TRANSITIONS` does not list, so the service and `sepa run`
cannot drift apart in what they allow.
"""

from __future__ import annotations

from enum import StrEnum


class State(StrEnum):
    STARTING = "starting"
    DISARMED = "disarmed"
    IDLE = "idle"
    TRACKING = "tracking"
    FAULTED = "faulted"
    STOPPING = "stopping"
    STOPPED = "stopped"
    COMPLETED = "completed"


#: Every state change the daemon makes: from → the states it may go to.
TRANSITIONS: dict[State, frozenset[State]] = {
    State.STARTING: frozenset({State.DISARMED, State.TRACKING, State.FAULTED, State.STOPPED}),
    State.DISARMED: frozenset({State.IDLE, State.FAULTED, State.STOPPED}),
    State.IDLE: frozenset({State.TRACKING, State.DISARMED, State.FAULTED, State.STOPPING}),
    State.TRACKING: frozenset({State.IDLE, State.DISARMED, State.FAULTED, State.STOPPING}),
    State.STOPPING: frozenset({State.STOPPED, State.COMPLETED, State.FAULTED}),
    State.FAULTED: frozenset({State.DISARMED, State.STOPPED}),
    State.STOPPED: frozenset(),
    State.COMPLETED: frozenset(),
}


class StateError(RuntimeError):
    """A state change the transition table does not allow (a defect in the caller)."""


def check_transition(old: str, new: str) -> None:
    """Raise :class:`StateError` unless ``old → new`` is in :data:`TRANSITIONS`."""
    if State(new) not in TRANSITIONS[State(old)]:
        allowed = ", ".join(sorted(TRANSITIONS[State(old)])) or "none (final)"
        raise StateError(f"state {old} → {new} is not a transition the daemon makes (from {old}: {allowed})")


STATE_CODES: dict[str, int] = {
    State.STARTING: 0,
    State.DISARMED: 1,
    State.IDLE: 2,
    State.TRACKING: 3,
    State.FAULTED: 4,
    State.STOPPING: 5,
    State.STOPPED: 6,
    State.COMPLETED: 7,
}
STATE_NAMES: dict[int, str] = {v: str(k) for k, v in STATE_CODES.items()}

#: States in which the drives may be enabled and the controller's output is written.
DRIVING_STATES = frozenset({State.IDLE, State.TRACKING, State.STOPPING})
