"""The AD512 link protocol: framing, CRC-16/CCITT-FALSE, resynchronisation, message codecs.

The normative description (byte tables, state machines, timing, worked hex dumps) is
docs/ad512-protocol.md; this module is its executable form, shared by the host driver and the
device emulator. Summary::

    frame = SYNC(0xA5) LEN SEQ TYPE PAYLOAD[LEN] CRC_HI CRC_LO

``LEN`` counts payload bytes only (0…MAX_PAYLOAD); ``SEQ`` is the request's sequence number,
echoed by its reply; ``TYPE`` is the message type (a reply is ``request | 0x80``, a refusal is
``NAK = 0xFF``). The CRC is CRC-16/CCITT-FALSE (poly 0x1021, init 0xFFFF, no reflection, no final
XOR; check value 0x29B1 for b"123456789") over LEN…PAYLOAD, sent high byte first, so the CRC
run over LEN…CRC_LO of a good frame is 0. Multi-byte payload fields are little-endian.

Units: codes are card codes (codes.py), times in the messages are milliseconds (named ``_ms``).
"""

from __future__ import annotations

import binascii
import struct
from dataclasses import dataclass
from typing import Callable, NamedTuple

SYNC = 0xA5
#: SYNC + LEN + SEQ + TYPE.
HEADER_LEN = 4
CRC_LEN = 2
#: Bytes a frame adds to its payload.
FRAME_OVERHEAD = HEADER_LEN + CRC_LEN
#: Largest payload a receiver accepts (a longer LEN is a false sync).
MAX_PAYLOAD = 48
PROTOCOL_VERSION = 1
#: The device abandons a partial request after this much silence on the line (or 4 byte times, if longer), s.
FRAME_GAP_S = 0.002

# --- message types -------------------------------------------------------------------------
MSG_IDENTIFY = 0x01
MSG_CONFIGURE = 0x02
MSG_CYCLE = 0x03
MSG_ARM = 0x04
REPLY = 0x80
MSG_NAK = 0xFF
REQUEST_TYPES = (MSG_IDENTIFY, MSG_CONFIGURE, MSG_CYCLE, MSG_ARM)
REPLY_TYPES = tuple(t | REPLY for t in REQUEST_TYPES) + (MSG_NAK,)
TYPE_NAMES = {
    MSG_IDENTIFY: "IDENTIFY",
    MSG_CONFIGURE: "CONFIGURE",
    MSG_CYCLE: "CYCLE",
    MSG_ARM: "ARM",
    MSG_NAK: "NAK",
    **{
        t | REPLY: f"{n}_REPLY"
        for t, n in ((MSG_IDENTIFY, "IDENTIFY"), (MSG_CONFIGURE, "CONFIGURE"), (MSG_CYCLE, "CYCLE"), (MSG_ARM, "ARM"))
    },
}

# --- NAK error codes -------------------------------------------------------------------------
ERR_UNKNOWN_TYPE = 1
ERR_BAD_LENGTH = 2
ERR_BAD_VALUE = 3
ERR_NOT_CONFIGURED = 4
ERR_ESTOP_OPEN = 5
ERROR_NAMES = {
    ERR_UNKNOWN_TYPE: "unknown message type",
    ERR_BAD_LENGTH: "wrong payload length",
    ERR_BAD_VALUE: "value out of range",
    ERR_NOT_CONFIGURED: "not configured since reset",
    ERR_ESTOP_OPEN: "emergency-stop chain open",
}

# --- status byte (CONFIGURE, CYCLE and ARM replies) ----------------------------------------------
ST_APPLIED = 0x01  # this request's outputs were latched to the D/A and DO
ST_ARMED = 0x02  # watchdog armed
ST_WDOG_LATCHED = 0x04  # the watchdog fired since the last ARM: outputs held safe
ST_ESTOP_OPEN = 0x08  # the emergency-stop chain is open now
ST_ESTOP_LATCHED = 0x10  # the chain opened since the last ARM: outputs held safe
ST_CONFIGURED = 0x20  # a CONFIGURE was accepted since reset
#: Digital-input bit wired to the emergency-stop chain (1 = chain closed; open wire reads 0).
ESTOP_DI_BIT = 7


class ProtocolError(ValueError):
    """A frame or payload that does not follow the protocol (the message says what and where)."""


class Frame(NamedTuple):
    seq: int
    mtype: int
    payload: bytes


# --- CRC --------------------------------------------------------------------------------------
def crc16_ccitt_false(data: bytes, crc: int = 0xFFFF) -> int:
    """CRC-16/CCITT-FALSE of ``data`` (poly 0x1021, init 0xFFFF, not reflected, xorout 0).

    ``binascii.crc_hqx`` computes exactly this polynomial without reflection, in C.
    """
    return binascii.crc_hqx(data, crc)


def crc16_ccitt_false_bitwise(data: bytes, crc: int = 0xFFFF) -> int:
    """The same CRC bit by bit (the reference a firmware author can transcribe)."""
    for byte in data:
        crc ^= byte << 8
        for _ in range(8):
            crc = ((crc << 1) ^ 0x1021) & 0xFFFF if crc & 0x8000 else (crc << 1) & 0xFFFF
    return crc


# --- framing ----------------------------------------------------------------------------------
def encode_frame(seq: int, mtype: int, payload: bytes = b"") -> bytes:
    """One frame: SYNC LEN SEQ TYPE PAYLOAD CRC(hi, lo). Raises ProtocolError on a bad field."""
    n = len(payload)
    if n > MAX_PAYLOAD:
        raise ProtocolError(f"payload of {n} bytes exceeds MAX_PAYLOAD = {MAX_PAYLOAD}")
    if not 0 <= seq <= 0xFF or not 0 <= mtype <= 0xFF:
        raise ProtocolError(f"seq {seq} and type {mtype} must be bytes 0…255")
    body = bytes((n, seq, mtype)) + payload
    crc = binascii.crc_hqx(body, 0xFFFF)
    return b"\xa5" + body + bytes((crc >> 8, crc & 0xFF))


def frame_length(payload_len: int) -> int:
    """Bytes on the wire of a frame with ``payload_len`` payload bytes."""
    return payload_len + FRAME_OVERHEAD


class FrameDecoder:
    """Receiver state machine: bytes in, good frames out, with resynchronisation after garbage.

    HUNT: discard bytes up to the next SYNC. HEADER: with four bytes, LEN must be ≤ max_payload
    and (when ``plausible`` is given) ``plausible(type, len)`` true, else the SYNC was false: drop
    it and HUNT from the next byte. BODY: wait for LEN + 2 more bytes; a bad CRC counts a CRC
    error, drops only the SYNC byte and HUNTs again from the byte after it (the real frame may
    start inside the rejected one). A good frame is emitted and removed.

    Counters: ``frames`` good frames, ``crc_errors``, ``discarded_bytes`` (bytes that were not
    part of a good frame), ``resyncs`` (times alignment was lost: a run of discarded bytes).
    """

    __slots__ = ("buf", "max_payload", "plausible", "frames", "crc_errors", "discarded_bytes", "resyncs", "_aligned")

    def __init__(self, max_payload: int = MAX_PAYLOAD, plausible: Callable[[int, int], bool] | None = None):
        self.buf = bytearray()
        self.max_payload = max_payload
        self.plausible = plausible
        self.frames = 0
        self.crc_errors = 0
        self.discarded_bytes = 0
        self.resyncs = 0
        self._aligned = True

    def reset(self) -> int:
        """Drop any partial frame (e.g. before a new request). Returns the bytes dropped."""
        n = len(self.buf)
        if n:
            self._discard(n)
        return n

    @property
    def pending(self) -> int:
        """Bytes held waiting for the rest of a frame."""
        return len(self.buf)

    def _discard(self, n: int) -> None:
        del self.buf[:n]
        self.discarded_bytes += n
        if self._aligned:
            self._aligned = False
            self.resyncs += 1

    def feed(self, data: bytes) -> list[Frame]:
        """Add received bytes; return the good frames completed by them, in order."""
        buf = self.buf
        buf += data
        out: list[Frame] = []
        while buf:
            if buf[0] != SYNC:
                i = buf.find(SYNC)
                self._discard(len(buf) if i < 0 else i)
                continue
            if len(buf) < HEADER_LEN:
                break
            n = buf[1]
            if n > self.max_payload or (self.plausible is not None and not self.plausible(buf[3], n)):
                self._discard(1)
                continue
            total = n + FRAME_OVERHEAD
            if len(buf) < total:
                break
            if binascii.crc_hqx(bytes(buf[1:total]), 0xFFFF) != 0:
                self.crc_errors += 1
                self._discard(1)
                continue
            out.append(Frame(buf[2], buf[3], bytes(buf[HEADER_LEN : HEADER_LEN + n])))
            del buf[:total]
            self.frames += 1
            self._aligned = True
        return out


# --- message codecs -----------------------------------------------------------------------------
_IDENTITY = struct.Struct("<BBBBBBBBBBHI")
_CONFIG_REPLY = struct.Struct("<BH")
_ARM = struct.Struct("<H")
_ARM_REPLY = struct.Struct("<BH")
_NAK = struct.Struct("<BBB")


def _need(payload: bytes, n: int, what: str) -> None:
    if len(payload) != n:
        raise ProtocolError(f"{what}: payload is {len(payload)} bytes, expected {n}")


@dataclass(frozen=True)
class Identity:
    """IDENTIFY reply: what the card is and its active configuration's checksum."""

    protocol_version: int
    firmware: tuple[int, int, int]
    n_ai: int
    n_ao: int
    n_di_bits: int
    n_do_bits: int
    adc_bits: int
    dac_bits: int
    config_checksum: int
    serial_number: int

    def encode(self) -> bytes:
        return _IDENTITY.pack(
            self.protocol_version,
            *self.firmware,
            self.n_ai,
            self.n_ao,
            self.n_di_bits,
            self.n_do_bits,
            self.adc_bits,
            self.dac_bits,
            self.config_checksum,
            self.serial_number,
        )

    @classmethod
    def decode(cls, payload: bytes) -> "Identity":
        _need(payload, _IDENTITY.size, "IDENTIFY reply")
        v = _IDENTITY.unpack(payload)
        return cls(v[0], (v[1], v[2], v[3]), v[4], v[5], v[6], v[7], v[8], v[9], v[10], v[11])

    @property
    def firmware_version(self) -> str:
        return ".".join(str(x) for x in self.firmware)


def config_checksum(range_codes: bytes) -> int:
    """Checksum of a configuration: CRC-16/CCITT-FALSE over the range codes, AI0 first."""
    return crc16_ccitt_false(bytes(range_codes))


def encode_configure(range_codes: list[int] | bytes) -> bytes:
    """CONFIGURE payload: one range code (0…3) per analog input, AI0 first."""
    return bytes(range_codes)


def encode_configure_reply(status: int, checksum: int) -> bytes:
    return _CONFIG_REPLY.pack(status, checksum)


def decode_configure_reply(payload: bytes) -> tuple[int, int]:
    """→ (status, config_checksum)."""
    _need(payload, _CONFIG_REPLY.size, "CONFIGURE reply")
    return _CONFIG_REPLY.unpack(payload)


def encode_arm(timeout_ms: int) -> bytes:
    """ARM payload: watchdog timeout, ms (1…65535; 0 disarms)."""
    if not 0 <= timeout_ms <= 0xFFFF:
        raise ProtocolError(f"watchdog timeout {timeout_ms} ms is outside 0…65535")
    return _ARM.pack(timeout_ms)


def encode_arm_reply(status: int, timeout_ms: int) -> bytes:
    return _ARM_REPLY.pack(status, timeout_ms)


def decode_arm_reply(payload: bytes) -> tuple[int, int]:
    """→ (status, timeout_ms in force)."""
    _need(payload, _ARM_REPLY.size, "ARM reply")
    return _ARM_REPLY.unpack(payload)


def encode_nak(request_type: int, error: int, detail: int = 0) -> bytes:
    return _NAK.pack(request_type, error, detail)


def decode_nak(payload: bytes) -> tuple[int, int, int]:
    """→ (request type, error code, detail: offending field index or 0)."""
    _need(payload, _NAK.size, "NAK")
    return _NAK.unpack(payload)


def describe_nak(payload: bytes) -> str:
    try:
        rtype, err, detail = decode_nak(payload)
    except ProtocolError as exc:
        return f"malformed NAK ({exc})"
    return f"{TYPE_NAMES.get(rtype, hex(rtype))} refused: {ERROR_NAMES.get(err, f'error {err}')} (field {detail})"


class CycleCodec:
    """CYCLE request/reply codec for a fixed output count and input selection (cheap per cycle).

    Request payload: D/A code u16 × n_ao, DO port u8, AI mask u8 (bit i = return AI i).
    Reply payload:   status u8, DI port u8, sample counter u16, then one u16 per selected input
    in ascending channel order, each the 12-bit A/D field (codes.py) with the upper bits zero.
    """

    __slots__ = ("n_ao", "channels", "mask", "_req", "_reply", "request_len", "reply_len")

    def __init__(self, n_ao: int, channels: tuple[int, ...]):
        if sorted(set(channels)) != list(channels) or any(not 0 <= c <= 7 for c in channels):
            raise ProtocolError(f"AI channels {list(channels)} must be ascending, distinct, within 0…7")
        self.n_ao = n_ao
        self.channels = tuple(channels)
        self.mask = sum(1 << c for c in channels)
        self._req = struct.Struct("<" + "H" * n_ao + "BB")
        self._reply = struct.Struct("<BBH" + "H" * len(channels))
        self.request_len = self._req.size
        self.reply_len = self._reply.size

    # host side
    def encode_request(self, ao_codes: list[int], do_port: int) -> bytes:
        return self._req.pack(*ao_codes, do_port, self.mask)

    def decode_reply(self, payload: bytes) -> tuple:
        """→ (status, di, counter, field0, field1, …). Raises ProtocolError on a wrong length."""
        if len(payload) != self._reply.size:
            raise ProtocolError(f"CYCLE reply: payload is {len(payload)} bytes, expected {self._reply.size}")
        return self._reply.unpack(payload)


def cycle_request_len(n_ao: int) -> int:
    """CYCLE request payload length for a card with ``n_ao`` D/A outputs."""
    return 2 * n_ao + 2


def encode_cycle_reply(status: int, di: int, counter: int, fields: list[int]) -> bytes:
    """Device side: CYCLE reply payload."""
    return struct.pack("<BBH" + "H" * len(fields), status, di, counter & 0xFFFF, *fields)


def cycle_reply_len(n_inputs: int) -> int:
    return 4 + 2 * n_inputs


def reply_plausible(mtype: int, length: int) -> bool:
    """Host receiver's header check: a known reply type with a length it can have."""
    if mtype == MSG_CYCLE | REPLY:
        return 4 <= length <= 20 and length % 2 == 0
    if mtype == MSG_IDENTIFY | REPLY:
        return length == _IDENTITY.size
    if mtype == MSG_CONFIGURE | REPLY:
        return length == _CONFIG_REPLY.size
    if mtype == MSG_ARM | REPLY:
        return length == _ARM_REPLY.size
    if mtype == MSG_NAK:
        return length == _NAK.size
    return False


def request_plausible(mtype: int, length: int) -> bool:
    """Device receiver's header check: a request type (unknown types are NAKed, so any ≤ 0x7F)."""
    return mtype < REPLY


IDENTITY_LEN = _IDENTITY.size
