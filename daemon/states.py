"""The daemon's states and their codes (recorded per cycle as ``state``).

    starting → disarmed (drives disabled) → [arm] → idle (holding position) → tracking → idle …
    any state → faulted (latched; safe outputs) → [reset] → disarmed
    any state → stopping (hold, ramp torque to zero, disable drives) → stopped
    emergency stop from any state: an immediate latched fault

A foreground ``sepa run`` goes starting → tracking → stopping → stopped/completed, or → faulted.
"""

from __future__ import annotations

STATE_CODES: dict[str, int] = {
    "starting": 0,
    "disarmed": 1,
    "idle": 2,
    "tracking": 3,
    "faulted": 4,
    "stopping": 5,
    "stopped": 6,
    "completed": 7,
}
STATE_NAMES: dict[int, str] = {v: k for k, v in STATE_CODES.items()}

#: States in which the drives may be enabled and the controller's output is written.
DRIVING_STATES = frozenset({"idle", "tracking", "stopping"})
