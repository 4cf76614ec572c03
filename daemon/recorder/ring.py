"""Layout of the shared-memory block between the control process and the writer process.

One block holds a header of counters, the cycle ring (fixed-size CDR records) and the message
ring (JSON events and status messages). Each ring has one producer (the control process) and
one consumer (the writer process): the producer alone writes the head counter, the consumer alone
writes the tail counter, so no lock is needed. A slot is written completely before the head
moves past it and read completely before the tail moves past it.

Counters are native 8-byte words at 8-byte aligned offsets, packed with the native struct
format (``@Q``, a plain aligned store/load). Store order is preserved on x86-64 (TSO). On weakly
ordered CPUs (ARM) CPython offers no fence; see the report/docs before relying on it there.

This module is stdlib-only: the writer process imports it without numpy or pydantic.
"""

from __future__ import annotations

import struct
from dataclasses import dataclass

#: one native 8-byte counter
U64 = struct.Struct("@Q")
#: cycle t_s and cycle index inside a record (after the 4-byte CDR header): <Q cycle, <d t_s
RECORD_CYCLE = struct.Struct("<Q")
RECORD_T_S = struct.Struct("<d")
RECORD_CYCLE_OFFSET = 4
RECORD_T_S_OFFSET = 12

#: message slot header: payload length (u32), kind (u32), t_s (f64)
MSG_HEADER = struct.Struct("@IId")
MSG_KIND_EVENT = 1
MSG_KIND_STATUS = 2

MAGIC = 0x5345504152494E47  # "SEPARING"
HEADER_BYTES = 256

# -- producer-owned words (control process writes) --------------------------------------------
OFF_CYC_HEAD = 0  # records put into the cycle ring
OFF_CYC_DROPPED = 8  # records dropped because the ring was full
OFF_MSG_HEAD = 16  # messages put into the message ring
OFF_MSG_DROPPED = 24  # messages dropped because the ring was full
OFF_CLOSING = 32  # 1 once the control side has asked the writer to finish
# -- consumer-owned words (writer process writes), own cache line -----------------------------
OFF_CYC_TAIL = 64  # records taken out of the cycle ring
OFF_MSG_TAIL = 72  # messages taken out of the message ring
OFF_RECORDS = 80  # cycle records written to disk (in complete chunks)
OFF_EVENTS = 88  # event messages written to disk
OFF_STATUS = 96  # status messages written to disk
OFF_DISK_FULL = 104  # 1 once the disk was found full (writing stopped)
OFF_WRITER_STATE = 112  # see WRITER_* below
OFF_DISCARDED = 120  # cycle records taken from the ring but not written (after a stop)
OFF_MSG_DISCARDED = 128  # messages taken from the ring but not written
OFF_PARTS = 136  # parts opened so far
OFF_BYTES = 144  # bytes written so far, all parts
# -- layout description (control process writes once, writer checks) ------------------------
OFF_MAGIC = 192
OFF_CYC_CAPACITY = 200
OFF_RECORD_SIZE = 208
OFF_MSG_SLOTS = 216
OFF_MSG_SLOT_BYTES = 224

WRITER_STARTING = 0
WRITER_RUNNING = 1
WRITER_STOPPED = 2  # writing stopped (disk full or write error); still draining the rings
WRITER_FINISHED = 3


@dataclass(frozen=True)
class RingLayout:
    """Sizes and offsets of the shared block. Sizes in bytes or slots as named."""

    cycle_capacity: int
    record_size: int
    msg_slots: int
    msg_slot_bytes: int

    @property
    def cycle_base(self) -> int:
        return HEADER_BYTES

    @property
    def msg_base(self) -> int:
        end = HEADER_BYTES + self.cycle_capacity * self.record_size
        return (end + 63) // 64 * 64

    @property
    def total_bytes(self) -> int:
        return self.msg_base + self.msg_slots * self.msg_slot_bytes

    @property
    def msg_max_payload(self) -> int:
        return self.msg_slot_bytes - MSG_HEADER.size

    def write_description(self, buf) -> None:
        U64.pack_into(buf, OFF_CYC_CAPACITY, self.cycle_capacity)
        U64.pack_into(buf, OFF_RECORD_SIZE, self.record_size)
        U64.pack_into(buf, OFF_MSG_SLOTS, self.msg_slots)
        U64.pack_into(buf, OFF_MSG_SLOT_BYTES, self.msg_slot_bytes)
        U64.pack_into(buf, OFF_MAGIC, MAGIC)

    @classmethod
    def read_description(cls, buf) -> "RingLayout":
        if U64.unpack_from(buf, OFF_MAGIC)[0] != MAGIC:
            raise ValueError("shared block has no recorder ring layout (bad magic)")
        return cls(
            cycle_capacity=U64.unpack_from(buf, OFF_CYC_CAPACITY)[0],
            record_size=U64.unpack_from(buf, OFF_RECORD_SIZE)[0],
            msg_slots=U64.unpack_from(buf, OFF_MSG_SLOTS)[0],
            msg_slot_bytes=U64.unpack_from(buf, OFF_MSG_SLOT_BYTES)[0],
        )


def read_u64(buf, offset: int) -> int:
    return U64.unpack_from(buf, offset)[0]


def write_u64(buf, offset: int, value: int) -> None:
    U64.pack_into(buf, offset, value)
