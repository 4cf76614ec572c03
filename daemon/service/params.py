"""Validated parameters of the service (config section ``[service]``): socket, access, limits, motions.

Paths left unset are resolved at start (:mod:`sepa.service.instance`):

* ``socket_path``: ``$RUNTIME_DIRECTORY/sepa.sock`` under systemd (``RuntimeDirectory=sepa``),
  else ``/run/sepa/sepa.sock`` for root, else ``$XDG_RUNTIME_DIR/sepa/sepa.sock``, else
  ``/tmp/sepa-<uid>/sepa.sock``;
* ``lock_directory``: the socket's directory;
* ``state_directory``: ``$STATE_DIRECTORY`` under systemd (``StateDirectory=sepa``), else
  ``/var/lib/sepa`` for root, else ``$XDG_STATE_HOME/sepa`` or ``~/.local/state/sepa``.

A relative path is relative to the directory the daemon was started from (as ``recorder.directory``).
"""

from __future__ import annotations

import math
from typing import Literal

from pydantic import BaseModel, ConfigDict, Field, field_validator, model_validator

#: how long `sepa send` (and `sepa status`) wait for an answer, s: every answer must be sent before
#: that, so plan_timeout_s + loop_reply_timeout_s (+ the loop's one-second grace) must stay below it
CLIENT_WAIT_S = 30.0
#: the server waits this long past a command's deadline for the loop's own answer (applied, or
#: refused as expired) before it answers ``timeout`` itself, s
LOOP_GRACE_S = 1.0


class ServiceParams(BaseModel):
    """How the daemon runs as a service: its control socket, who may use it, and its motion planning."""

    model_config = ConfigDict(extra="forbid")

    # --- where ------------------------------------------------------------------------------
    socket_path: str | None = Field(
        None, description="control socket (Unix domain); unset = the default location (module docstring)"
    )
    socket_mode: int = Field(0o660, ge=0, le=0o777, description="file mode of the socket (TOML: 0o660)")
    socket_group: str | None = Field(
        None,
        description="group the socket file is given (chown; needs the daemon to be in it or root); "
        "unset = the daemon's own group",
    )
    lock_directory: str | None = Field(
        None, description="directory of the single-instance lock files; unset = the socket's directory"
    )
    state_directory: str | None = Field(
        None, description="directory of the state file used to detect a crashed previous run; unset = default"
    )

    # --- who --------------------------------------------------------------------------------
    allowed_users: list[str | int] = Field(
        default_factory=list, description="users (names or uids) allowed on the socket besides the daemon's own user"
    )
    allowed_groups: list[str | int] = Field(
        default_factory=list,
        description="groups (names or gids) whose members are allowed: primary or supplementary, per the user database",
    )
    allow_root: bool = Field(True, description="uid 0 may always use the socket")

    # --- how much ---------------------------------------------------------------------------
    request_max_bytes: int = Field(
        4096, ge=64, le=1 << 20, description="longest request line (JSON, newline excluded), bytes; longer is refused"
    )
    max_clients: int = Field(
        16,
        ge=1,
        le=1024,
        description="connections served at once; more go to the reserved slots (estop and status only)",
    )
    reserved_clients: int = Field(
        4,
        ge=1,
        le=64,
        description="connections accepted beyond max_clients on which only estop and status are "
        "served (one request each, sent within reserved_request_timeout_s); a newer one displaces the oldest",
    )
    reserved_request_timeout_s: float = Field(
        2.0, gt=0, le=30.0, description="a reserved connection must send its request line within this, s"
    )
    client_idle_timeout_s: float = Field(
        10.0,
        gt=0,
        le=3600.0,
        description="a connection is closed when this long has passed since it connected or "
        "was last answered without a whole request line from it (idle, or a partial line), s",
    )
    loop_reply_timeout_s: float = Field(
        2.0,
        gt=0,
        le=20.0,
        description="longest wait for the control loop to take a command, s (then 'timeout'; "
        "the loop refuses a command it takes later)",
    )
    max_queued_commands: int = Field(32, ge=1, le=4096, description="commands waiting for the loop; more are 'busy'")
    rejected_events_per_s: float = Field(
        10.0,
        gt=0,
        description="malformed/unauthorised requests recorded in the log at most this often, 1/s "
        "(the rest are counted)",
    )
    start_timeout_s: float = Field(60.0, gt=0, description="`sepa start` waits this long for the loop to run, s")
    stop_timeout_s: float = Field(15.0, gt=0, description="default `sepa stop --timeout`, s (then SIGKILL)")

    # --- status and systemd -----------------------------------------------------------------
    timing_ring_cycles: int = Field(
        4096, ge=16, le=1 << 20, description="recent cycles kept for the status percentiles, cycles"
    )
    notify_status_period_s: float = Field(1.0, gt=0, description="period of STATUS= to systemd, s")

    # --- the control-socket server process --------------------------------------------------
    server_nice: int = Field(5, ge=0, le=19, description="niceness added to the control-socket server process")
    server_cpus: list[int] = Field(default_factory=list, description="CPUs the server process may run on (empty = all)")

    # --- motions -----------------------------------------------------------------------------
    ik_branch: Literal["+", "-"] = Field(
        "+", description="assembly branch of `goto --tip` (inverse kinematics): + gives q2 − q1 > 0 (the rig's)"
    )
    approach_speed_fraction: float = Field(
        0.5,
        gt=0,
        le=1,
        description="planned moves (goto without --time, track's approach) use at most this "
        "fraction of limits.qd_max_rad_s and limits.qdd_max_rad_s2",
    )
    approach_min_duration_s: float = Field(0.5, gt=0, description="shortest planned move, s")
    plan_tolerance_rad: float = Field(
        0.05,
        gt=0,
        description="a move planned from the measured state is refused when the arm has moved more "
        "than this before the loop takes it, rad",
    )
    plan_timeout_s: float = Field(
        10.0,
        gt=0,
        le=20.0,
        description="longest planning and validation of a goto, track or switch, s: one that "
        "takes longer is answered 'timeout' and never executed",
    )
    trajectory_dirs: list[str] = Field(
        default_factory=list,
        description="directories `track` may read table trajectories (csv_path) from, "
        "symbolic links resolved; relative to the config file's directory; empty = the config file's directory",
    )
    trajectory_max_bytes: int = Field(
        1 << 20,
        ge=1024,
        le=8 << 20,
        description="largest table trajectory `track` reads, bytes (a planned "
        "table goes to the loop in one frame of at most 16 MiB, about three times the CSV's size)",
    )
    from_here_max_offset_rad: float = Field(
        0.5,
        gt=0,
        description="`track --from-here`: largest distance from the arm to the reference's start "
        "accepted without an approach, rad (per joint)",
    )

    @field_validator("allowed_users", "allowed_groups")
    @classmethod
    def _names_or_ids(cls, v):
        for item in v:
            if isinstance(item, int) and item < 0:
                raise ValueError(f"ids must be >= 0, got {item}")
            if isinstance(item, str) and not item:
                raise ValueError("names must be non-empty")
        return v

    @field_validator("server_cpus")
    @classmethod
    def _cpus(cls, v):
        if any(c < 0 for c in v):
            raise ValueError(f"CPU numbers must be >= 0, got {v}")
        return v

    @field_validator(
        "client_idle_timeout_s",
        "loop_reply_timeout_s",
        "start_timeout_s",
        "stop_timeout_s",
        "notify_status_period_s",
        "approach_min_duration_s",
        "plan_tolerance_rad",
        "from_here_max_offset_rad",
        "rejected_events_per_s",
        "plan_timeout_s",
        "reserved_request_timeout_s",
    )
    @classmethod
    def _finite(cls, v):
        if not math.isfinite(v):
            raise ValueError(f"must be a finite number, got {v}")
        return v

    @field_validator("trajectory_dirs")
    @classmethod
    def _dirs(cls, v):
        if any(not d or "\0" in d for d in v):
            raise ValueError("directory names must be non-empty (and without NUL)")
        return v

    @model_validator(mode="after")
    def _answers_in_time(self) -> "ServiceParams":
        total = self.plan_timeout_s + self.loop_reply_timeout_s + LOOP_GRACE_S
        if total >= CLIENT_WAIT_S:
            raise ValueError(
                f"plan_timeout_s ({self.plan_timeout_s:g} s) + loop_reply_timeout_s ({self.loop_reply_timeout_s:g} s) "
                f"+ {LOOP_GRACE_S:g} s of grace = {total:g} s: must stay below the {CLIENT_WAIT_S:g} s `sepa send` "
                "waits for an answer, so that every command is answered before its client gives up"
            )
        return self
