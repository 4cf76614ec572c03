"""Planning and validating what a command asks the arm to do (runs in the control-socket server).

Every motion is validated exactly as a configured trajectory is, by ``sepa.motion.validate_motion`` (joint
limits, singularity margin, speed, acceleration and motor torque of the controller's estimate),
before it is handed to the loop. A planned move is a quintic from the measured state to rest
(``quintic_between``): from the measured angles and, while the arm tracks, its measured speed (so
the reference does not step to zero speed under a moving arm; the loop then places the move on its
time axis at the cycle that state was measured in). Without a given duration it is the shortest
whose speed and acceleration stay within ``service.approach_speed_fraction`` of the limits
(``quintic_min_duration_s``; from a moving start at least the 3.94·|v0|/a time a quintic needs to
brake) and that passes validation (lengthened in steps of 25 % while only the torque limit, or
from a moving start the speed or acceleration limit, refuses it).

Table trajectories (``trajectory.kind = "table"``) are read only from regular files, at most
``service.trajectory_max_bytes``, whose real path lies under ``service.trajectory_dirs`` (default:
the config file's directory; relative ``csv_path`` and directories are relative to it), without
blocking on a FIFO; a refusal names the file and the reason, never a line of it.

A move asked for while the arm tracks is planned from the state *predicted* for the cycle it
will start in (:meth:`Planner.predicted_start`): the server knows the reference the loop follows
(the segment of the last motion it planned, placed on the loop's time axis where the loop said),
so it samples that reference at ``now + lead`` — ``lead`` longer than planning and the way to the
loop take — and plans from there; the loop keeps the old reference until then
(:class:`Handover`), so the reference is continuous and the arm is where the plan starts,
wherever it is on its path. A reference the server cannot predict (a table, or a motion that ends
before ``now + lead``) falls back to the measured state at the snapshot's cycle.

New controllers are built here too (``Runtime.make_controller``'s recipe with this config's
estimate), so the loop receives a ready, validated object.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from pydantic import ValidationError

from sepa.config import ControllerSection, SepaConfig, apply_override, format_validation_error, parse_override
from sepa.controllers import create_controller
from sepa.errors import SepaError, UsageError
from sepa.motion import MotionContext, MotionRefused, shortest_move, validate_motion
from sepa.output_stage import OutputStage
from sepa.robots import ModelError
from sepa.run import trajectory_limits
from sepa.trajectories import (
    TableTrajectory,
    Trajectory,
    TrajectoryParams,
    build_trajectory,
    finite_pair,
    load_table,
    quintic_between,
)
from sepa.trajectories import fmt_q as _fmt


class PlanRefused(SepaError):
    """A command whose motion or controller cannot be accepted (message says why)."""


class PlanInvalid(UsageError):
    """A command whose arguments are wrong (a bad --set key or value)."""


@dataclass
class Plan:
    """What the loop is to run: an optional approach, then the main trajectory."""

    op: str
    q0_rad: tuple[float, float]  #: the measured angles the plan starts from, rad
    trajectory: object  #: the main trajectory (goto: the move; track: the reference)
    name: str
    approach: object | None = None  #: track: the planned move to the reference's start
    detail: str = ""
    #: loop time of the moving state the first motion starts from, s: the loop starts it there on its
    #: time axis; None: a start at rest, at the next cycle
    t0_s: float | None = None
    #: (name, t0_s) of the loop's reference a predicted start was sampled from: the loop refuses the
    #: plan if it no longer follows that reference; None: planned from the measured state
    from_ref: tuple[str, float] | None = None

    @property
    def first(self):
        """The motion the loop runs first (the approach, or the trajectory itself)."""
        return self.approach if self.approach is not None else self.trajectory


class Planner:
    """Plans and validates from one configuration (the daemon's): ``estimate``, ``limits`` and
    ``rate_hz`` as the runtime's, and their ``motion`` context for sepa.motion."""

    def __init__(self, cfg: SepaConfig, config_source: str | None = None):
        """``config_source``: the config file's path (``LoadedConfig.source``; None or
        ``<embedded default>`` when there is none), the base of relative table paths."""
        self.cfg = cfg
        self.service = cfg.service
        src = config_source if config_source and not config_source.startswith("<") else None
        self.config_dir = Path(os.path.abspath(Path(src).parent)) if src else None
        base = self.config_dir or Path(os.getcwd())
        dirs = self.service.trajectory_dirs
        self.trajectory_dirs = (
            [base / d for d in dirs] if dirs else [self.config_dir] if self.config_dir is not None else []
        )
        self.estimate = cfg.estimate()
        self.output = OutputStage(cfg.output, self.estimate)
        self.limits = trajectory_limits(cfg, self.output)
        self.rate_hz = cfg.loop.rate_hz
        self.motion = MotionContext(self.estimate, self.limits, self.rate_hz)

    def validate(self, trajectory, duration_s: float = 0.0) -> None:
        """:func:`sepa.motion.validate_motion`: raises MotionRefused('trajectory refused before motion: ...')."""
        validate_motion(self.motion, trajectory, duration_s)

    # --- a moving start, predicted ---------------------------------------------------------------
    @staticmethod
    def predicted_start(segment, segment_t0_s: float, t_now_s: float, lead_s: float):
        """(θ rad, θ̇ rad/s, loop time s) of the reference ``segment`` (placed at loop time
        ``segment_t0_s``) at ``t_now_s + lead_s``, or None when it cannot be predicted there (a
        table, which the server does not keep; the segment ends before then; not finite)."""
        if segment is None or isinstance(segment, (TableTrajectory, Handover)) or not lead_s > 0:
            return None
        t_start = float(t_now_s) + float(lead_s)
        tr = t_start - float(segment_t0_s)
        if not (0.0 <= tr < segment.duration_s):
            return None
        q, qd, _ = segment.sample(tr)
        q, qd = np.asarray(q, dtype=float), np.asarray(qd, dtype=float)
        if not (np.all(np.isfinite(q)) and np.all(np.isfinite(qd))):
            return None
        return q, qd, t_start

    @staticmethod
    def hand_over(plan: Plan, segment, segment_t0_s: float, name: str) -> Plan:
        """``plan`` (made from a predicted start at ``plan.t0_s``) with its first motion preceded by
        the old reference ``segment`` until then, tied to that reference (``from_ref``)."""
        wrapped = Handover(segment, segment_t0_s, plan.first, plan.t0_s)
        if plan.approach is not None:
            plan.approach = wrapped
        else:
            plan.trajectory = wrapped
        plan.from_ref = (name, float(segment_t0_s))
        plan.detail += f" (from the reference's state at t = {plan.t0_s:.3f} s)"
        return plan

    # --- moves ---------------------------------------------------------------------------------
    def shortest_move(self, q0, qf, what: str, v0=None):
        """The shortest quintic q0 → qf (from speed v0, rad/s, or from rest) ending at rest, within
        the planning limits, that validates (:func:`sepa.motion.shortest_move`)."""
        try:
            return shortest_move(
                self.motion, q0, qf, self.service.approach_speed_fraction, self.service.approach_min_duration_s, v0
            )
        except MotionRefused as exc:
            raise PlanRefused(f"{what}: {exc}") from None

    def goto(self, q_now, q_target=None, tip_m=None, time_s: float | None = None, moving=None) -> Plan:
        """A move to ``q_target`` (rad) or ``tip_m`` (m) from the measured angles ``q_now``; ``moving``
        = (speeds rad/s, loop time s) of that state when the arm tracks, None at rest."""
        q0 = _pair(q_now)
        v0, t0 = _moving(moving)
        if tip_m is not None:
            try:
                q_target = self.estimate.inverse_kinematics(tip_m, self.service.ik_branch)
            except ModelError as exc:
                raise PlanRefused(f"goto refused: tip {_fmt(tip_m)} m: {exc}") from None
        qf = _pair(q_target)
        if time_s is None:
            move = self.shortest_move(q0, qf, "goto refused", v0)
        else:
            move = quintic_between(q0, qf, float(time_s), v0)
            try:
                self.validate(move)
            except SepaError as exc:
                hint = ""  # the refusal says the shortest duration that passes, or that none does
                if isinstance(exc, MotionRefused) and exc.suggested_s() is not None:
                    hint = f": try --time {exc.suggested_s():g}"
                raise PlanRefused(f"goto refused: {exc}{hint}") from None
        via = f" (tip {_fmt(tip_m)} m, branch {self.service.ik_branch})" if tip_m is not None else ""
        return Plan(
            "goto",
            tuple(q0),
            move,
            f"goto {_fmt(qf)} rad{via} in {move.duration_s:.3g} s",
            detail=move.describe(),
            t0_s=t0,
        )

    def track(self, q_now, overrides: list[str], from_here: bool, moving=None) -> Plan:
        """The configured reference changed by ``overrides``, after a planned approach from ``q_now``
        (``moving`` as for ``goto``), or at once from here."""
        params = self.trajectory_params(overrides)
        try:
            reference = self.table(params.csv_path) if params.kind == "table" else build_trajectory(params)
        except UsageError as exc:
            raise PlanInvalid(f"track: {exc}") from None
        try:
            self.validate(reference)
        except SepaError as exc:
            raise PlanRefused(f"track refused: the reference: {exc}") from None
        q0 = _pair(q_now)
        start = np.asarray(reference.start(), dtype=float)
        name = reference.describe()
        if from_here:
            offset = float(np.max(np.abs(start - q0)))
            if offset > self.service.from_here_max_offset_rad:
                raise PlanRefused(
                    f"track --from-here refused: the arm is {offset:.3f} rad from the reference's start "
                    f"{_fmt(start)} rad, more than service.from_here_max_offset_rad = "
                    f"{self.service.from_here_max_offset_rad:g} rad: track without --from-here for a planned approach"
                )
            return Plan("track", tuple(q0), reference, name, None, f"from here: initial error {_fmt(start - q0)} rad")
        v0, t0 = _moving(moving)
        approach = self.shortest_move(q0, start, "track refused: the approach to the reference's start", v0)
        return Plan(
            "track", tuple(q0), reference, name, approach, f"approach {approach.describe()}, then {name}", t0_s=t0
        )

    def table(self, csv_path: str):
        """The table trajectory ``csv_path`` under the rules of the module docstring."""
        if not self.trajectory_dirs:
            raise PlanRefused(
                "track refused: no directory may hold table trajectories: set service.trajectory_dirs (the "
                "default, the config file's directory, does not exist: the daemon runs on the embedded default)"
            )
        path = Path(csv_path)
        if not path.is_absolute():
            path = (self.config_dir or self.trajectory_dirs[0]) / path
        return load_table(
            path, max_bytes=self.service.trajectory_max_bytes, allowed_dirs=self.trajectory_dirs, quote_content=False
        )

    def trajectory_params(self, overrides: list[str]) -> TrajectoryParams:
        """The configured [trajectory] changed by ``trajectory.KEY=VALUE`` items (a new kind starts afresh)."""
        data = self.cfg.trajectory.model_dump(mode="json", exclude_none=True)
        parsed = self._section_overrides(overrides, "trajectory", "track")
        kinds = [v for k, v in parsed if k == ["kind"]]
        if kinds and kinds[-1] != data.get("kind"):
            data = {}
        for key, value in parsed:
            apply_override(data, key, value)
        try:
            return TrajectoryParams.model_validate(data)
        except Exception as exc:  # pydantic ValidationError or a validator's ValueError
            raise PlanInvalid(f"track: trajectory: {_short_validation(exc)}") from None

    # --- controllers -----------------------------------------------------------------------------
    def controller(self, name: str, overrides: list[str]):
        """A new controller ``name`` from the configured [controller] changed by ``controller.KEY=VALUE``."""
        data = self.cfg.controller.model_dump(mode="json")
        for key, value in self._section_overrides(overrides, "controller", "switch"):
            if key == ["name"]:
                raise PlanInvalid("switch: give the law with --controller NAME, not controller.name")
            apply_override(data, key, value)
        data["name"] = name
        try:
            section = ControllerSection.model_validate(data)
        except Exception as exc:
            raise PlanInvalid(f"switch: controller: {_short_validation(exc)}") from None
        try:
            estimate = section.model.build(self.cfg.robot)
            return create_controller(section.name, section, estimate, self.rate_hz)
        except UsageError as exc:
            raise PlanInvalid(f"switch: {exc}") from None
        except (ValueError, ModelError) as exc:
            raise PlanRefused(f"switch refused: {exc}") from None

    @staticmethod
    def _section_overrides(items: list[str], section: str, op: str) -> list[tuple[list[str], object]]:
        out = []
        for item in items:
            try:
                path, value = parse_override(item)
            except UsageError as exc:
                raise PlanInvalid(f"{op}: {exc}") from None
            if path[0] != section or len(path) < 2:
                raise PlanInvalid(f"{op}: --set {item!r}: only {section}.KEY=VALUE keys apply to {op}")
            out.append((path[1:], value))
        return out


class Handover(Trajectory):
    """Reference time < 0: the reference the loop followed (``before``, a trajectory placed at loop
    time ``before_t0_s``), up to the hand-over at loop time ``t0_s``; from 0 on: ``after``. The
    loop places it at ``t0_s`` (``Plan.t0_s``), so it keeps following the old reference until then."""

    def __init__(self, before: Trajectory, before_t0_s: float, after: Trajectory, t0_s: float):
        self.before, self.after = before, after
        self.offset_s = float(t0_s) - float(before_t0_s)  # reference time of ``before`` at the hand-over
        self.kind = after.kind
        self.duration_s = after.duration_s
        self.period_s = after.period_s
        self.periodic_from_s = after.periodic_from_s
        self.piecewise_constant = after.piecewise_constant

    def sample(self, t_s: float):
        if t_s < 0.0:
            return self.before.sample(t_s + self.offset_s)
        return self.after.sample(t_s)

    def start(self) -> np.ndarray:
        return self.after.start()

    def steps(self):
        return self.after.steps()

    def describe(self) -> str:
        return self.after.describe()


def _moving(moving) -> tuple[np.ndarray | None, float | None]:
    """(v0 rad/s, t0 s) of a moving start, or (None, None) for a start at rest."""
    if moving is None:
        return None, None
    speeds, t0_s = moving
    return _pair(speeds), float(t0_s)


def _pair(q) -> np.ndarray:
    return finite_pair(q, "a plan", PlanRefused)


def _short_validation(exc: Exception) -> str:
    """A pydantic error as the config loader words it ("trajectory: bogus: unknown key"), on one line."""
    if isinstance(exc, ValidationError):
        return format_validation_error(exc, "").replace("\n", "; ").lstrip(": ").replace("; : ", "; ")
    return str(exc)
