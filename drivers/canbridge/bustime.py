"""How long a CAN 2.0 frame occupies the bus: bit counts with bit stuffing, and times at a bitrate.

A classical base frame (11-bit id) with ``n`` data bytes is, on the wire:

    SOF 1 · id 11 · RTR 1 · IDE 1 · r0 1 · DLC 4 · data 8n · CRC 15   (34 + 8n bits, stuffed)
    CRC delimiter 1 · ACK slot 1 · ACK delimiter 1 · EOF 7             (10 bits, never stuffed)
    intermission 3                                                     (counted: the next frame waits)

Bit stuffing inserts a complementary bit after five equal bits inside the stuffed part.
:func:`frame_bits` counts the stuff bits of the actual frame (CRC-15 included); the worst case
(Tindell/Davis) is ``floor((34 + 8n − 1)/4)`` more bits. At 1 Mbit/s one bit is 1 µs: a SYNC
(0 bytes) takes 47…55 µs, an 8-byte PDO 111…135 µs.
"""

from __future__ import annotations

import re
from typing import Literal

#: bits after the CRC that are never stuffed (CRC delimiter, ACK slot, ACK delimiter, EOF)
_TAIL_BITS = 10
#: intermission between frames
IFS_BITS = 3
#: an active error frame: error flag 6 + superposed flags up to 6 + delimiter 8, then intermission
ERROR_FRAME_BITS = 20 + IFS_BITS

_CRC15_POLY = 0x4599


def _stuffed_region(can_id: int, data: bytes | bytearray, extended: bool, remote: bool) -> tuple[int, int]:
    """The stuffed part of the frame before the CRC as (value, bit count), MSB first."""
    dlc = len(data)
    if extended:
        value, n = 0, 1  # SOF (dominant 0)
        value = (value << 11) | ((can_id >> 18) & 0x7FF)  # base id
        value = (value << 2) | 0b11  # SRR, IDE (recessive)
        value = (value << 18) | (can_id & 0x3FFFF)  # id extension
        value = (value << 3) | ((1 if remote else 0) << 2)  # RTR, r1, r0
        n += 11 + 2 + 18 + 3
    else:
        value = can_id & 0x7FF  # SOF 0 then id
        value = (value << 3) | ((1 if remote else 0) << 2)  # RTR, IDE 0, r0 0
        n = 1 + 11 + 3
    value = (value << 4) | (dlc & 0xF)
    n += 4
    if not remote:
        for byte in data:
            value = (value << 8) | byte
        n += 8 * dlc
    return value, n


def _crc15_table() -> tuple[int, ...]:
    table = []
    for i in range(256):
        crc = i << 7
        for _ in range(8):
            crc = ((crc << 1) ^ _CRC15_POLY) if crc & 0x4000 else (crc << 1)
            crc &= 0x7FFF
        table.append(crc)
    return tuple(table)


_CRC15_TABLE = _crc15_table()
_LONG_RUNS = re.compile(r"0{4,}|1{4,}")


def crc15(value: int, nbits: int) -> int:
    """CAN CRC-15 (polynomial 0x4599) of the ``nbits`` most significant bits of ``value``."""
    crc = 0
    lead = nbits % 8
    for i in range(nbits - 1, nbits - 1 - lead, -1):  # the bits before the first whole byte
        bit = (value >> i) & 1
        top = ((crc >> 14) & 1) ^ bit
        crc = (crc << 1) & 0x7FFF
        if top:
            crc ^= _CRC15_POLY
    table = _CRC15_TABLE
    for shift in range(nbits - lead - 8, -1, -8):
        crc = ((crc << 8) & 0x7FFF) ^ table[((crc >> 7) ^ (value >> shift)) & 0xFF]
    return crc


def stuff_bit_count(value: int, nbits: int) -> int:
    """Stuff bits inserted into the ``nbits``-bit sequence ``value`` (MSB first).

    Per run of equal bits (``L`` long, plus a stuff bit carried in from the run just before,
    which has this run's value): ``L // 5`` stuff bits; the last one carries into the next run
    when it ends the run exactly. Runs shorter than 4 can neither be stuffed nor pass a carry on,
    so only the runs of 4 or more are visited.
    """
    count = 0
    carry = 0
    prev_end = -1
    for m in _LONG_RUNS.finditer(format(value, f"0{nbits}b")):
        start, end = m.span()
        length = end - start + (carry if start == prev_end else 0)
        k = length // 5
        count += k
        carry = 1 if k and length % 5 == 0 else 0
        prev_end = end
    return count


def frame_bits(
    can_id: int,
    data: bytes | bytearray = b"",
    extended: bool = False,
    remote: bool = False,
    stuffing: Literal["exact", "worst", "none"] = "exact",
) -> int:
    """Bits the frame occupies on the bus, intermission included.

    ``stuffing``: ``exact`` counts this frame's stuff bits (CRC included), ``worst`` adds the
    worst case for its length, ``none`` counts none (the lower bound).
    """
    if len(data) > 8:
        raise ValueError(f"a classical CAN frame carries at most 8 bytes, got {len(data)}")
    value, n = _stuffed_region(can_id, data, extended, remote)
    if stuffing == "exact":
        crc = crc15(value, n)
        stuffed = (value << 15) | crc
        extra = stuff_bit_count(stuffed, n + 15)
    elif stuffing == "worst":
        extra = (n + 15 - 1) // 4
    elif stuffing == "none":
        extra = 0
    else:
        raise ValueError(f"stuffing {stuffing!r} is not one of exact, worst, none")
    return n + 15 + extra + _TAIL_BITS + IFS_BITS


def worst_case_frame_bits(n_bytes: int, extended: bool = False) -> int:
    """Worst-case bits of a data frame with ``n_bytes`` bytes (intermission included)."""
    return frame_bits(0, bytes(n_bytes), extended=extended, stuffing="worst")


def cycle_bus_time_s(
    n_tpdo_bytes: list[int], n_rpdo_bytes: list[int], bitrate_bit_s: float, heartbeats_per_cycle: float = 0.0
) -> float:
    """Worst-case bus time of one control cycle: a SYNC, the TPDOs, the RPDOs, and a share of
    heartbeat frames (``heartbeats_per_cycle``, 1 data byte each), s."""
    bits = worst_case_frame_bits(0)
    bits += sum(worst_case_frame_bits(n) for n in n_tpdo_bytes)
    bits += sum(worst_case_frame_bits(n) for n in n_rpdo_bytes)
    bits += heartbeats_per_cycle * worst_case_frame_bits(1)
    return bits / bitrate_bit_s
