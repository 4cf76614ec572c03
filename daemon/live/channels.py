"""Topics and typed JSON schemas of the live stream, and the messages built from one slot.

Topics (every JSON schema lists every field with its type and unit; nothing else is sent):

* ``/sepa/cycle`` — the slot's last cycle record exactly as the log stores it (ros2msg
  ``sepa_msgs/msg/Cycle``, CDR): the Foxglove layouts written for recorded logs plot it live.
* ``/sepa/events``, ``/sepa/status`` — every event and status message, as in the log.
* ``/sepa/live/joints`` — angles, references, speeds, errors (+ the slot's peak |error|).
* ``/sepa/live/drive`` — controller torques, motor torques, amplifier commands, card units.
* ``/sepa/live/state`` — daemon state and tripped guards by name.
* ``/sepa/live/timing`` — loop timing (+ the slot's peak latency and compute time).
* ``/sepa/live/arm`` — ``foxglove.SceneUpdate`` (JSON): the arm's links, measured and reference.
* ``/sepa/live/info`` — about the server itself, once a second and to every new subscriber.

The messages are built from a :class:`sepa.live.decimate.Slot`; names of states and guards come from
:mod:`sepa.states` and :mod:`sepa.guards`.
"""

from __future__ import annotations

import json

from sepa.guards import GUARD_BITS
from sepa.live.decimate import Slot
from sepa.record_layout import N_OUT
from sepa.states import STATE_NAMES

CYCLE = "/sepa/cycle"
EVENTS = "/sepa/events"
STATUS = "/sepa/status"
JOINTS = "/sepa/live/joints"
DRIVE = "/sepa/live/drive"
STATE = "/sepa/live/state"
TIMING = "/sepa/live/timing"
ARM = "/sepa/live/arm"
INFO = "/sepa/live/info"

#: topics that only the live stream has (views computed from the cycles); the others are in every log too
LIVE_ONLY_TOPICS = (JOINTS, DRIVE, STATE, TIMING, ARM, INFO)

_DRAFT = "https://json-schema.org/draft/2020-12/schema"


def _num(desc: str) -> dict:
    return {"type": ["number", "null"], "description": desc + " (null when not finite)"}


def _int(desc: str) -> dict:
    return {"type": "integer", "minimum": 0, "description": desc}


def _vec(n: int, desc: str) -> dict:
    items = {"type": ["number", "null"]}
    return {"type": "array", "items": items, "minItems": n, "maxItems": n, "description": desc + " (null: not finite)"}


def _object(title: str, description: str, properties: dict) -> dict:
    return {
        "$schema": _DRAFT,
        "title": title,
        "description": description,
        "type": "object",
        "properties": properties,
        "required": list(properties),
        "additionalProperties": False,
    }


_SLOT = {
    "cycle": _int("cycle index of the slot's last cycle (the log's /sepa/cycle.cycle)"),
    "t_s": _num("cycle time of that cycle since the loop started, s"),
}

JOINTS_SCHEMA = _object(
    "sepa.live.Joints",
    "Joint angles against their references at the end of one slot of 1/live.rate_hz of cycle time.",
    {
        **_SLOT,
        "ref_t_s": _num("time along the active reference, s"),
        "q_rad": _vec(2, "angles the controller used, rad"),
        "q_raw_rad": _vec(2, "calibrated potentiometer angles, unfiltered, rad"),
        "q_ref_rad": _vec(2, "reference angles, rad"),
        "qd_rad_s": _vec(2, "speeds the controller used (filtered), rad/s"),
        "qd_ref_rad_s": _vec(2, "reference speeds, rad/s"),
        "error_rad": _vec(2, "reference minus measured angle, rad"),
        "error_rate_rad_s": _vec(2, "reference speed minus filtered speed, rad/s"),
        "error_abs_max_rad": _vec(2, "largest |error_rad| over the slot, rad"),
        "cycles": _int("cycle records in the slot"),
    },
)

DRIVE_SCHEMA = _object(
    "sepa.live.Drive",
    "Torques and amplifier commands at the end of one slot.",
    {
        **_SLOT,
        "tau_ctrl_nm": _vec(2, "controller output, generalised torques, N.m"),
        "tau_motor_nm": _vec(N_OUT, "motor torques A, B, C after the torque distribution, N.m"),
        "command_v": _vec(N_OUT, "amplifier commands before the clamp, V"),
        "card_units": _vec(N_OUT, "card units written (0 in the safe state), -1..1"),
        "saturation_mask": _int("OR over the slot: bit i set when output channel i was clamped"),
        "drive_enable": _int("1 when the drive-enable output was high"),
    },
)

STATE_SCHEMA = _object(
    "sepa.live.State",
    "Daemon state and latched guards at the end of one slot.",
    {
        **_SLOT,
        "state": {"type": "string", "description": "daemon state (sepa.states), e.g. 'tracking', 'faulted'"},
        "state_code": _int("the state's code as logged in /sepa/cycle.state"),
        "guard_mask": _int("OR over the slot of the tripped-guard bits (sepa.guards.GUARD_BITS)"),
        "guards_tripped": {
            "type": "array",
            "items": {"type": "string"},
            "description": "names of the guards whose bit is in guard_mask",
        },
        "drive_enable": _int("1 when the drive-enable output was high"),
    },
)

TIMING_SCHEMA = _object(
    "sepa.live.Timing",
    "Loop timing at the end of one slot, with the slot's peaks.",
    {
        **_SLOT,
        "period_s": _num("time since the previous cycle start, s"),
        "latency_s": _num("cycle start minus its deadline, s (0 in lockstep)"),
        "compute_s": _num("cycle start to end of output write, s"),
        "driver_s": _num("time in driver read + write, s"),
        "latency_max_s": _num("largest latency_s over the slot, s"),
        "compute_max_s": _num("largest compute_s over the slot, s"),
        "missed_deadlines": _int("deadlines missed over the slot"),
        "cycles": _int("cycle records in the slot"),
    },
)

INFO_SCHEMA = _object(
    "sepa.live.Info",
    "The live server itself: what it serves and how much it has sent (wall-clock, about 1 Hz).",
    {
        "run_id": {"type": "string", "description": "the run's id (metadata sepa.run_id of its log)"},
        "log": {"type": "string", "description": "path of the run's first log part"},
        "robot": {"type": "string", "description": "robot kind ([robot] kind)"},
        "rate_hz": _num("decimated publishing rate, Hz (live.rate_hz)"),
        "loop_rate_hz": _num("control rate, Hz (loop.rate_hz)"),
        "cycles_seen": _int("cycle records the writer has handed to the live server"),
        "slots_published": _int("slots published so far"),
        "last_cycle": _int("cycle index of the last slot published (0 before the first)"),
        "clients": _int("WebSocket clients subscribed to at least one topic now"),
    },
)

_XYZ = {
    "type": "object",
    "properties": {"x": {"type": "number"}, "y": {"type": "number"}, "z": {"type": "number"}},
    "required": ["x", "y", "z"],
}
_QUAT = {
    "type": "object",
    "properties": {k: {"type": "number"} for k in ("x", "y", "z", "w")},
    "required": ["x", "y", "z", "w"],
}
_POSE = {
    "type": "object",
    "properties": {"position": _XYZ, "orientation": _QUAT},
    "required": ["position", "orientation"],
}
_COLOR = {
    "type": "object",
    "properties": {k: {"type": "number", "minimum": 0, "maximum": 1} for k in ("r", "g", "b", "a")},
    "required": ["r", "g", "b", "a"],
}
_TIME = {
    "type": "object",
    "properties": {"sec": {"type": "integer", "minimum": 0}, "nsec": {"type": "integer", "minimum": 0}},
    "required": ["sec", "nsec"],
}
_ARRAY_ANY = {"type": "array", "maxItems": 0, "description": "unused"}

#: The subset of foxglove.SceneUpdate the arm view sends (lines, spheres, texts), JSON-encoded.
SCENE_SCHEMA = {
    "$schema": _DRAFT,
    "title": "foxglove.SceneUpdate",
    "description": "An update to the entities of a 3D scene (Foxglove schema, JSON encoding): the arm's links "
    "in the plane z = 0 of the frame 'sepa_base', m",
    "type": "object",
    "properties": {
        "deletions": _ARRAY_ANY,
        "entities": {
            "type": "array",
            "items": {
                "type": "object",
                "properties": {
                    "timestamp": _TIME,
                    "frame_id": {"type": "string"},
                    "id": {"type": "string", "description": "'arm' (measured) or 'reference'"},
                    "lifetime": _TIME,
                    "frame_locked": {"type": "boolean"},
                    "metadata": _ARRAY_ANY,
                    "arrows": _ARRAY_ANY,
                    "cubes": _ARRAY_ANY,
                    "spheres": {
                        "type": "array",
                        "items": {
                            "type": "object",
                            "properties": {"pose": _POSE, "size": _XYZ, "color": _COLOR},
                            "required": ["pose", "size", "color"],
                        },
                        "description": "the pins, m",
                    },
                    "cylinders": _ARRAY_ANY,
                    "lines": {
                        "type": "array",
                        "items": {
                            "type": "object",
                            "properties": {
                                "type": {"type": "integer", "enum": [0, 1, 2], "description": "2 = LINE_LIST"},
                                "pose": _POSE,
                                "thickness": {"type": "number", "description": "line width, m"},
                                "scale_invariant": {"type": "boolean"},
                                "points": {"type": "array", "items": _XYZ, "description": "segment ends, m"},
                                "color": _COLOR,
                                "colors": _ARRAY_ANY,
                                "indices": _ARRAY_ANY,
                            },
                            "required": ["type", "pose", "thickness", "scale_invariant", "points", "color"],
                        },
                    },
                    "triangles": _ARRAY_ANY,
                    "texts": {
                        "type": "array",
                        "items": {
                            "type": "object",
                            "properties": {
                                "pose": _POSE,
                                "billboard": {"type": "boolean"},
                                "font_size": {"type": "number"},
                                "scale_invariant": {"type": "boolean"},
                                "color": _COLOR,
                                "text": {"type": "string"},
                            },
                            "required": ["pose", "billboard", "font_size", "scale_invariant", "color", "text"],
                        },
                    },
                    "models": _ARRAY_ANY,
                },
                "required": ["timestamp", "frame_id", "id", "lifetime", "lines"],
            },
        },
    },
    "required": ["deletions", "entities"],
}

#: JSON topic -> its schema
JSON_SCHEMAS = {
    JOINTS: JOINTS_SCHEMA,
    DRIVE: DRIVE_SCHEMA,
    STATE: STATE_SCHEMA,
    TIMING: TIMING_SCHEMA,
    ARM: SCENE_SCHEMA,
    INFO: INFO_SCHEMA,
}

_GUARD_NAMES = sorted(GUARD_BITS, key=GUARD_BITS.__getitem__)


def _floats(values) -> list[float]:
    return [float(v) for v in values]


def guard_names(mask: int) -> list[str]:
    """Names of the guards whose bits are set in ``mask`` (GUARD_BITS order)."""
    return [name for name in _GUARD_NAMES if mask >> GUARD_BITS[name] & 1]


def joints_message(s: Slot) -> dict:
    r = s.last
    return {
        "cycle": int(r["cycle"]),
        "t_s": float(r["t_s"]),
        "ref_t_s": float(r["ref_t_s"]),
        "q_rad": _floats(r["q_rad"]),
        "q_raw_rad": _floats(r["q_raw_rad"]),
        "q_ref_rad": _floats(r["q_ref_rad"]),
        "qd_rad_s": _floats(r["qd_rad_s"]),
        "qd_ref_rad_s": _floats(r["qd_ref_rad_s"]),
        "error_rad": _floats(r["error_rad"]),
        "error_rate_rad_s": _floats(r["error_rate_rad_s"]),
        "error_abs_max_rad": list(s.error_abs_max_rad),
        "cycles": s.cycles,
    }


def drive_message(s: Slot) -> dict:
    r = s.last
    return {
        "cycle": int(r["cycle"]),
        "t_s": float(r["t_s"]),
        "tau_ctrl_nm": _floats(r["tau_ctrl_nm"]),
        "tau_motor_nm": _floats(r["tau_motor_nm"]),
        "command_v": _floats(r["command_v"]),
        "card_units": _floats(r["card_units"]),
        "saturation_mask": s.saturation_mask,
        "drive_enable": int(r["drive_enable"]),
    }


def state_message(s: Slot) -> dict:
    r = s.last
    code = int(r["state"])
    return {
        "cycle": int(r["cycle"]),
        "t_s": float(r["t_s"]),
        "state": STATE_NAMES.get(code, f"unknown({code})"),
        "state_code": code,
        "guard_mask": s.guard_mask,
        "guards_tripped": guard_names(s.guard_mask),
        "drive_enable": int(r["drive_enable"]),
    }


def timing_message(s: Slot) -> dict:
    r = s.last
    return {
        "cycle": int(r["cycle"]),
        "t_s": float(r["t_s"]),
        "period_s": float(r["period_s"]),
        "latency_s": float(r["latency_s"]),
        "compute_s": float(r["compute_s"]),
        "driver_s": float(r["driver_s"]),
        "latency_max_s": s.latency_max_s,
        "compute_max_s": s.compute_max_s,
        "missed_deadlines": s.missed_deadlines,
        "cycles": s.cycles,
    }


def dumps(msg: dict) -> bytes:
    """Compact JSON; a non-finite number (a damaged sensor) becomes null rather than invalid JSON."""
    try:
        return json.dumps(msg, separators=(",", ":"), allow_nan=False).encode()
    except ValueError:
        return json.dumps(_finite(msg), separators=(",", ":"), allow_nan=False).encode()


def _finite(obj):
    if isinstance(obj, float):
        return obj if obj == obj and obj not in (float("inf"), float("-inf")) else None
    if isinstance(obj, dict):
        return {k: _finite(v) for k, v in obj.items()}
    if isinstance(obj, list):
        return [_finite(v) for v in obj]
    return obj
