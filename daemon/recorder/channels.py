"""Topics, schemas and part names of a sepa MCAP log (stdlib only: the writer process imports it)."""

from __future__ import annotations

import json
from pathlib import Path

CYCLE_TOPIC = "/sepa/cycle"
EVENT_TOPIC = "/sepa/events"
STATUS_TOPIC = "/sepa/status"

#: metadata record names
META_SEPA = "sepa"
META_CONFIG = "sepa.config"
#: written by `sepa log salvage` into the file it writes: what the source had lost or damaged
META_SALVAGE = "sepa.salvage"

EVENT_SCHEMA_NAME = "sepa.Event"
STATUS_SCHEMA_NAME = "sepa.Status"

#: ``sepa`` metadata: first log_schema_version whose MCAP log times are wall-clock Unix ns
#: (``start_wall_time_ns`` + loop time); before it they were the loop time itself
WALL_CLOCK_LOG_TIMES_SINCE = 2


def log_time_base_ns(sepa_metadata: dict[str, str]) -> int:
    """What to subtract from a message's MCAP log time (ns) to get its loop time: the run's
    ``start_wall_time_ns`` for logs of log_schema_version >= 2, 0 for older logs (log time = loop
    time). Readers take the loop time from the records' own ``t_s`` field; this is the fallback
    for a JSON message that lacks one."""
    version = sepa_metadata.get("log_schema_version", "")
    wall = sepa_metadata.get("start_wall_time_ns", "")
    if version.isdigit() and int(version) >= WALL_CLOCK_LOG_TIMES_SINCE and wall.isdigit():
        return int(wall)
    return 0


# --- JSON Schemas of the JSON channels ---------------------------------------------------------
# Every field a message can carry is typed, so Foxglove can plot it and a test can check that no
# field is left untyped (tests/test_log_schemas.py). additionalProperties stays allowed: a newer
# sepa may add fields, and an older reader must still accept its messages.


def _t(typ, doc: str, **extra) -> dict:
    return {"type": typ, "description": doc, **extra}


_NUM = "number"
_INT = "integer"
_STR = "string"
_BOOL = "boolean"
_SCALAR = [_NUM, _STR, _BOOL, "null"]
_NUMS = {"type": "array", "items": {"type": _NUM}}

_TRIP = {
    "type": "object",
    "description": "a latched guard trip",
    "properties": {
        "t_s": _t(_NUM, "loop time of the trip, s"),
        "guard": _t(_STR, "the guard that tripped (sepa.guards.GUARD_BITS)"),
        "reason": _t(_STR, "why it tripped, with the figures"),
    },
    "required": ["t_s", "guard", "reason"],
    "additionalProperties": True,
}

#: fields of every event, whatever its kind
EVENT_COMMON_FIELDS: dict[str, dict] = {
    "t_s": _t(_NUM, "loop time of the event since the loop started, s (the MCAP log time is the wall clock)"),
    "kind": _t(_STR, "what happened: one of the kinds below, or a newer sepa's"),
    "truncated": _t(_BOOL, "true when the message was too large and was shortened to fit"),
    "original_bytes": _t(_INT, "size of the message before it was shortened, bytes"),
    "excerpt": _t(_STR, "the start of the shortened message's JSON text, or of a refused request"),
}

#: kind -> the fields (beyond the common ones) an event of that kind carries. A kind whose
#: figures are open-ended (a driver's) types the unnamed ones with ``"*"``.
EVENT_KIND_FIELDS: dict[str, dict[str, dict]] = {
    "state": {
        "from": _t(_STR, "state before (sepa.states)"),
        "to": _t(_STR, "state after"),
        "reason": _t(_STR, "why the state changed"),
    },
    "trip": {
        "guard": _t(_STR, "the guard that tripped (sepa.guards.GUARD_BITS)"),
        "reason": _t(_STR, "why it tripped, with the figures"),
    },
    "motion": {
        "phase": _t(_STR, "goto | approach | reference", enum=["goto", "approach", "reference"]),
        "name": _t(_STR, "the motion's name"),
        "t0_s": _t(_NUM, "loop time the motion starts at, s"),
        "duration_s": _t(_NUM, "planned duration of the move, s"),
        "detail": _t(_STR, "the planned move, described"),
        "note": _t(_STR, "a remark, e.g. 'approach complete'"),
    },
    "command": {
        "op": _t([_STR, "null"], "the command (hold, goto, track, switch, arm, ...; null: unparseable)"),
        "uid": _t(_INT, "sender's user id"),
        "gid": _t(_INT, "sender's group id"),
        "pid": _t(_INT, "sender's process id"),
        "user": _t([_STR, "null"], "sender's user name"),
        "args": _t("object", "the command's arguments as sent", additionalProperties=True),
        "result": _t(_STR, "accepted | refused"),
        "message": _t(_STR, "what was done, or why not"),
        "error": _t(_STR, "why it was refused: an error code (unauthorized, too_large, timeout, ...)"),
        "suppressed_before": _t(_INT, "refused requests not logged before this one (rate limit)"),
    },
    "controller": {
        "from": _t(_STR, "controller before"),
        "to": _t(_STR, "controller after"),
        "by": _t(_STR, "who switched it"),
    },
    "warning": {"message": _t(_STR, "the warning")},
    "calibration": {"message": _t(_STR, "the calibration trajectory, described")},
    "start_check": {
        "measured_q_rad": _t("array", "measured joint angles before motion, rad", items={"type": _NUM}),
        "measured_qd_rad_s": _t("array", "measured joint speeds before motion, rad/s", items={"type": _NUM}),
        "start_q_rad": _t("array", "the reference's start, rad", items={"type": _NUM}),
        "error_rad": _t("array", "start minus measured, rad", items={"type": _NUM}),
        "tolerance_rad": _t(_NUM, "trajectory.start_tolerance_rad, rad"),
        "approach": _t(_BOOL, "whether an approach move may be planned"),
        "note": _t(_STR, "a remark"),
    },
    "link_check": {
        "backend": _t(_STR, "DAQ backend"),
        "verdict": _t(_STR, "ok | slow | refused | not measured"),
        "*": _t(_SCALAR, "the link self-check's figures (times in s, sizes in bytes)"),
    },
    "driver_stats": {
        "backend": _t(_STR, "DAQ backend"),
        "cycles": _t(_INT, "cycles the driver served"),
        "round_trip_s_last": _t(_NUM, "last request-reply round trip, s"),
        "retransmits": _t(_INT, "retransmitted requests"),
        "crc_errors": _t(_INT, "replies that failed their CRC"),
        "timeouts": _t(_INT, "reads that timed out"),
        "*": _t(_SCALAR, "the driver's own link figures"),
    },
    "crash_detected": {
        "pid": _t(_INT, "process id of the daemon that did not stop cleanly"),
        "hint": _t(_STR, "what to look at"),
        "*": _t(_SCALAR, "what else is known about the crashed run"),
    },
    "startup": {
        "wall_time_ns": _t(
            _INT, "wall clock when the runtime was ready, its first cycle next, ns since the Unix epoch"
        ),
        "process_age_s": _t(_NUM, "the process's age then, s (10 ms resolution)"),
        "process_age_at_build_s": _t(_NUM, "the process's age when the runtime began to be built, s"),
        "phases_s": _t(
            "object",
            "how long each start-up step took (build, between, recorder, driver, motion, realtime, event), s",
            additionalProperties={"type": _NUM},
        ),
        "pid": _t(_INT, "the process id"),
    },
    "recorder.dropped": {
        "dropped_total": _t(_INT, "cycle records dropped so far (ring full)"),
        "dropped_new": _t(_INT, "dropped since the last such event"),
        "reason": _t(_STR, "why"),
    },
    "recorder.events_dropped": {
        "dropped_total": _t(_INT, "event/status messages dropped so far (ring full)"),
        "dropped_new": _t(_INT, "dropped since the last such event"),
        "reason": _t(_STR, "why"),
    },
    "recorder.disk_full": {
        "free_bytes": _t(_INT, "free space when writing stopped, bytes"),
        "min_free_bytes": _t(_INT, "recorder.min_free_bytes, bytes"),
        "policy": _t(_STR, "recorder.on_disk_full (hold | continue)"),
    },
    "recorder.part_deleted": {
        "path": _t(_STR, "the part deleted by retention"),
        "bytes": _t(_INT, "its size, bytes"),
        "reason": _t(_STR, "which retention limit"),
    },
    "recorder.parent_died": {
        "ppid": _t(_INT, "the control process's pid"),
        "note": _t(_STR, "what happened"),
    },
    "recorder.sigterm": {"note": _t(_STR, "what happened")},
}

#: fields of a /sepa/status message (sepa.loop.ControlLoop.status)
STATUS_FIELDS: dict[str, dict] = {
    "t_s": _t(_NUM, "loop time of the status since the loop started, s (the MCAP log time is the wall clock)"),
    "state": _t(_STR, "daemon state (sepa.states)"),
    "cycles": _t(_INT, "cycles run so far"),
    "late_cycles": _t(_INT, "cycles that started after their deadline"),
    "missed_deadlines": _t(_INT, "deadlines skipped"),
    "max_latency_us": _t(_NUM, "largest cycle start latency so far, µs"),
    "controller": _t(_STR, "active controller"),
    "trajectory": _t(_STR, "active reference's name"),
    "trips": {"type": "array", "description": "latched guard trips", "items": _TRIP},
    "driver": {
        "type": "object",
        "description": "the DAQ driver's link statistics",
        "properties": {k: v for k, v in EVENT_KIND_FIELDS["driver_stats"].items() if k != "*"},
        "additionalProperties": EVENT_KIND_FIELDS["driver_stats"]["*"],
    },
    "truncated": _t(_BOOL, "true when the message was too large and was shortened to fit"),
    "original_bytes": _t(_INT, "size of the message before it was shortened, bytes"),
    "excerpt": _t(_STR, "the start of the shortened message's JSON text"),
}


def _kind_branch(kind: str, fields: dict[str, dict]) -> dict:
    # the fields' types are the top-level properties' (one type per name across kinds); the branch
    # names which fields this kind carries (``true``: as typed above) and types its open-ended ones
    named = {k: True for k in fields if k != "*"}
    then: dict = {"properties": named}
    if "*" in fields:
        then["additionalProperties"] = fields["*"]
    return {"if": {"properties": {"kind": {"const": kind}}, "required": ["kind"]}, "then": then}


def _event_schema() -> dict:
    # every field of every kind at the top level too (Foxglove types its message paths from the
    # top-level properties only); the per-kind branches say which kind carries which field
    union: dict[str, dict] = dict(EVENT_COMMON_FIELDS)
    for fields in EVENT_KIND_FIELDS.values():
        for name, spec in fields.items():
            if name != "*":
                union.setdefault(name, spec)
    return {
        "$schema": "https://json-schema.org/draft/2020-12/schema",
        "title": EVENT_SCHEMA_NAME,
        "description": "A rare occurrence: state change, guard trip with its reason, command with its sender, "
        "warning. Kinds starting with 'recorder.' are written by the recorder itself. Known kinds: "
        + ", ".join(EVENT_KIND_FIELDS)
        + ".",
        "type": "object",
        "properties": union,
        "required": ["t_s", "kind"],
        "additionalProperties": True,
        "allOf": [_kind_branch(k, f) for k, f in EVENT_KIND_FIELDS.items()],
    }


def _status_schema() -> dict:
    return {
        "$schema": "https://json-schema.org/draft/2020-12/schema",
        "title": STATUS_SCHEMA_NAME,
        "description": "Periodic (about 1 Hz) summary of the daemon's state.",
        "type": "object",
        "properties": STATUS_FIELDS,
        "required": ["t_s"],
        "additionalProperties": True,
    }


def _terse(schema):
    """The schema without the fields' descriptions (each part carries its schemas twice, so they
    are kept small; the descriptions live here and in docs/control-loop.md, units in the names)."""
    if isinstance(schema, dict):
        return {k: _terse(v) for k, v in schema.items() if not (k == "description" and "type" in schema)}
    if isinstance(schema, list):
        return [_terse(v) for v in schema]
    return schema


def _dumps(schema: dict) -> str:
    out = _terse(schema)
    out["description"] = schema["description"]
    return json.dumps(out, separators=(",", ":"), ensure_ascii=False)


#: JSON Schema of one `/sepa/events` message.
EVENT_JSON_SCHEMA = _dumps(_event_schema())

#: JSON Schema of one `/sepa/status` message.
STATUS_JSON_SCHEMA = _dumps(_status_schema())


def part_path(first: Path, index: int) -> Path:
    """Path of part ``index`` of the run whose first part is ``first`` (``<stem>.mcap``).

    Part 0 is ``<stem>.mcap``, then ``<stem>.001.mcap``, ``<stem>.002.mcap`` ...
    """
    if index == 0:
        return first
    return first.with_name(f"{first.name[: -len('.mcap')]}.{index:03d}.mcap")
