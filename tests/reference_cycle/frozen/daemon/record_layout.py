"""The fixed layout of one `/sepa/cycle` record: a ros2msg schema encoded as little-endian CDR.

One record per control cycle. Every field has a fixed size, so a record costs one
``struct.pack_into`` to write and a whole log decodes with one ``numpy.frombuffer`` of the
concatenated message payloads (:data:`CYCLE_DTYPE`). Foxglove plots it through the ros2msg
schema (:data:`CYCLE_SCHEMA_TEXT`). All fields are 8 bytes wide, so CDR needs no padding.

Changing this layout is a log-schema change: bump ``daemon.LOG_SCHEMA_VERSION``.
"""

from __future__ import annotations

import struct

import numpy as np

#: CDR encapsulation header: representation identifier CDR_LE (0x0001), options 0.
CDR_LE_HEADER = b"\x00\x01\x00\x00"

#: Number of motor/output channels recorded (A, B, C; C is 0 where the robot has two motors).
N_OUT = 3
#: Number of analog input channels recorded (an AD512-class card has 8).
N_AI = 8

#: (name, ros2msg type, count, unit/description). count 1 = scalar.
CYCLE_FIELDS: list[tuple[str, str, int, str]] = [
    ("cycle", "uint64", 1, "cycle index since the loop started"),
    ("t_s", "float64", 1, "cycle time since the loop started (simulated time in lockstep), s"),
    ("ref_t_s", "float64", 1, "time along the active reference, s"),
    ("volts_in", "float64", N_AI, "analog input voltages as read, V"),
    ("q_raw_rad", "float64", 2, "calibrated potentiometer angles, unfiltered, rad"),
    ("qd_raw_rad_s", "float64", 2, "calibrated tachometer speeds, unfiltered, rad/s"),
    ("q_rad", "float64", 2, "angles the controller used, rad"),
    ("qd_rad_s", "float64", 2, "speeds the controller used (Butterworth-filtered), rad/s"),
    ("q_ref_rad", "float64", 2, "reference angles, rad"),
    ("qd_ref_rad_s", "float64", 2, "reference speeds, rad/s"),
    ("qdd_ref_rad_s2", "float64", 2, "reference accelerations, rad/s^2"),
    ("error_rad", "float64", 2, "reference minus measured potentiometer angle, rad"),
    ("error_rate_rad_s", "float64", 2, "reference speed minus filtered speed, rad/s"),
    ("tau_ctrl_nm", "float64", 2, "controller output, generalised torques, N.m"),
    ("tau_motor_nm", "float64", N_OUT, "motor torques after the redundant/serial split, N.m"),
    ("command_v", "float64", N_OUT, "amplifier command before the clamp, V"),
    ("card_units", "float64", N_OUT, "card units written (0 in the safe state), -1..1"),
    ("saturation_mask", "uint64", 1, "bit i set: output channel i was clamped"),
    ("guard_mask", "uint64", 1, "bit per guard that is tripped (see sepa.guards.GUARD_BITS)"),
    ("state", "uint64", 1, "daemon state code (see sepa.states.STATE_CODES)"),
    ("drive_enable", "uint64", 1, "1 when the drive-enable output was high"),
    ("period_s", "float64", 1, "time since the previous cycle start, s"),
    ("latency_s", "float64", 1, "cycle start minus its deadline, s (0 in lockstep)"),
    ("compute_s", "float64", 1, "cycle start to end of output write, s"),
    ("driver_s", "float64", 1, "time spent in driver read+write, s"),
    ("missed_deadlines", "uint64", 1, "deadlines skipped before this cycle (late cycle when > 0)"),
]

_NP = {"uint64": "<u8", "float64": "<f8"}
_ST = {"uint64": "Q", "float64": "d"}

#: numpy dtype of one encoded record, CDR header included.
CYCLE_DTYPE = np.dtype(
    [("_cdr_header", "V4")]
    + [(name, _NP[typ], (count,)) if count > 1 else (name, _NP[typ]) for name, typ, count, _ in CYCLE_FIELDS]
)
#: struct format of the record body (after the CDR header).
CYCLE_STRUCT = struct.Struct("<" + "".join(_ST[typ] * count for _, typ, count, _ in CYCLE_FIELDS))
#: encoded record size, bytes.
CYCLE_RECORD_SIZE = 4 + CYCLE_STRUCT.size
#: number of scalar values in one record body (the length of the flat tuple to pack).
CYCLE_N_VALUES = sum(count for _, _, count, _ in CYCLE_FIELDS)
#: offset of each field in the flat value tuple: name -> (start, count).
CYCLE_OFFSETS: dict[str, tuple[int, int]] = {}
_i = 0
for _name, _typ, _count, _ in CYCLE_FIELDS:
    CYCLE_OFFSETS[_name] = (_i, _count)
    _i += _count
del _i, _name, _typ, _count

CYCLE_SCHEMA_NAME = "sepa_msgs/msg/Cycle"
CYCLE_SCHEMA_TEXT = (
    "\n".join(f"{typ}{f'[{count}]' if count > 1 else ''} {name}  # {doc}" for name, typ, count, doc in CYCLE_FIELDS)
    + "\n"
)

assert CYCLE_DTYPE.itemsize == CYCLE_RECORD_SIZE


def encode_cycle(values) -> bytes:
    """Encode a flat sequence of CYCLE_N_VALUES numbers (in CYCLE_FIELDS order) as CDR."""
    return CDR_LE_HEADER + CYCLE_STRUCT.pack(*values)


def decode_cycles(payloads: bytes | bytearray | memoryview) -> np.ndarray:
    """Decode concatenated record payloads into a structured array (one row per cycle)."""
    return np.frombuffer(payloads, dtype=CYCLE_DTYPE)
