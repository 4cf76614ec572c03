"""CANopen (CiA 301) and generic-I/O profile (CiA 401) vocabulary and frame codecs.

Pure functions and constants, no I/O: the host driver and the bridge emulator both use them, so a
frame one builds the other parses. Frames are the 0…8 data bytes of a CAN 2.0A (11-bit id) frame.

- **NMT** (COB-ID 0x000): ``[command, node_id]``, node_id 0 = every node.
- **SYNC** (COB-ID 0x080 by default, object 1005h): no data.
- **Heartbeat** (COB-ID 0x700 + node): ``[state]`` (0x00 boot-up, 0x04 stopped, 0x05 operational,
  0x7F pre-operational).
- **EMCY** (COB-ID 0x080 + node, object 1014h): error code (u16), error register (u8), 5 bytes
  manufacturer-specific.
- **SDO** expedited transfers (client → server 0x600 + node, server → client 0x580 + node):
  initiate download/upload, their responses and the abort transfer, for values of 1…4 bytes.
- **PDO** with INTEGER16 values (CiA 401 analog inputs 6401h and outputs 6411h), little endian.
- **Error frames** as SocketCAN reports them (linux/can/error.h): error class in the CAN id,
  details in the data bytes; python-can delivers them with ``is_error_frame = True``.

Units: analog values in volts or INTEGER16 counts (``counts_per_v`` counts per volt), times in ms
where the object dictionary holds ms (1016h, 1017h).
"""

from __future__ import annotations

import math
import struct
from dataclasses import dataclass
from typing import Literal

# --- NMT ---------------------------------------------------------------------------------------
NMT_COB_ID = 0x000
NMT_START = 0x01
NMT_STOP = 0x02
NMT_ENTER_PRE_OPERATIONAL = 0x80
NMT_RESET_NODE = 0x81
NMT_RESET_COMMUNICATION = 0x82
NMT_COMMANDS = {
    NMT_START: "start",
    NMT_STOP: "stop",
    NMT_ENTER_PRE_OPERATIONAL: "enter pre-operational",
    NMT_RESET_NODE: "reset node",
    NMT_RESET_COMMUNICATION: "reset communication",
}

# NMT states as a heartbeat reports them
STATE_BOOTUP = 0x00
STATE_STOPPED = 0x04
STATE_OPERATIONAL = 0x05
STATE_PRE_OPERATIONAL = 0x7F
STATE_NAMES = {
    STATE_BOOTUP: "boot-up",
    STATE_STOPPED: "stopped",
    STATE_OPERATIONAL: "operational",
    STATE_PRE_OPERATIONAL: "pre-operational",
}

# --- predefined connection set (CiA 301 §7.3.5): function code bases, COB-ID = base + node id ---
SYNC_COB_ID = 0x080
EMCY_BASE = 0x080
TPDO_BASE = (0x180, 0x280, 0x380, 0x480)  # TPDO1…4
RPDO_BASE = (0x200, 0x300, 0x400, 0x500)  # RPDO1…4
SDO_SERVER_TX_BASE = 0x580  # server → client (responses)
SDO_SERVER_RX_BASE = 0x600  # client → server (requests)
HEARTBEAT_BASE = 0x700

#: CAN ids CiA 301 reserves (no PDO or SYNC may use them), as inclusive ranges.
RESTRICTED_CAN_IDS = (
    (0x000, 0x000),
    (0x001, 0x07F),
    (0x101, 0x180),
    (0x581, 0x5FF),
    (0x601, 0x67F),
    (0x6E0, 0x6FF),
    (0x701, 0x77F),
    (0x780, 0x7FF),
)

# --- object dictionary indices ---------------------------------------------------------------
OD_DEVICE_TYPE = 0x1000
OD_ERROR_REGISTER = 0x1001
OD_COB_ID_SYNC = 0x1005
OD_GUARD_TIME = 0x100C  # node guarding: guard time, ms (UNSIGNED16)
OD_LIFE_TIME_FACTOR = 0x100D  # node guarding: life time factor (UNSIGNED8)
OD_COB_ID_EMCY = 0x1014
OD_CONSUMER_HEARTBEAT = 0x1016
OD_PRODUCER_HEARTBEAT = 0x1017
OD_IDENTITY = 0x1018
OD_ERROR_BEHAVIOR = 0x1029
OD_RPDO_COMM = 0x1400  # + n (RPDO n+1): sub1 COB-ID, sub2 transmission type
OD_RPDO_MAP = 0x1600  # + n: sub0 count, sub1… mapping entries
OD_TPDO_COMM = 0x1800  # + n: sub1 COB-ID, sub2 transmission type, sub3 inhibit time, sub5 event timer
OD_TPDO_MAP = 0x1A00  # + n
OD_DIGITAL_INPUT_8 = 0x6000
OD_DIGITAL_OUTPUT_8 = 0x6200
OD_DO_ERROR_MODE_8 = 0x6206
OD_DO_ERROR_VALUE_8 = 0x6207
OD_ANALOG_INPUT_16 = 0x6401
OD_ANALOG_OUTPUT_16 = 0x6411
OD_AI_GLOBAL_INTERRUPT = 0x6423
OD_AO_ERROR_MODE = 0x6443
OD_AO_ERROR_VALUE = 0x6444

#: PDO COB-ID entry flags (1400h/1800h sub 1)
PDO_COB_INVALID = 0x8000_0000  # bit 31: PDO does not exist / is not valid
PDO_COB_NO_RTR = 0x4000_0000  # bit 30: no RTR allowed on this PDO

#: PDO transmission types (1400h/1800h sub 2)
TT_SYNC_ACYCLIC = 0
TT_SYNC_EVERY = 1  # 1…240: every n-th SYNC
TT_SYNC_MAX = 240
TT_EVENT_MANUFACTURER = 254
TT_EVENT_PROFILE = 255  # CiA 401 default for analog inputs: event-driven

#: 1029h sub 1 values: what a communication error (heartbeat loss) does to the NMT state
ERROR_BEHAVIOR_PRE_OPERATIONAL = 0
ERROR_BEHAVIOR_NO_CHANGE = 1
ERROR_BEHAVIOR_STOPPED = 2

#: CiA 401 device type (1000h): profile number in the low 16 bits, I/O kinds in bits 16…19.
PROFILE_401 = 401
DEVICE_TYPE_DIGITAL_IN = 1 << 16
DEVICE_TYPE_DIGITAL_OUT = 1 << 17
DEVICE_TYPE_ANALOG_IN = 1 << 18
DEVICE_TYPE_ANALOG_OUT = 1 << 19

#: EMCY error codes used here (CiA 301 table 21)
EMCY_NO_ERROR = 0x0000
EMCY_HEARTBEAT = 0x8130  # life guard error or heartbeat error
EMCY_PDO_LENGTH = 0x8210  # PDO not processed due to length error
EMCY_CAN_OVERRUN = 0x8110
EMCY_BUS_OFF_RECOVERED = 0x8140
EMCY_DESCRIPTIONS = {
    EMCY_HEARTBEAT: "life guard or heartbeat error (a heartbeat it consumes was lost)",
    EMCY_PDO_LENGTH: "PDO not processed: length error",
    EMCY_CAN_OVERRUN: "CAN overrun (frames lost)",
    EMCY_BUS_OFF_RECOVERED: "recovered from bus-off",
}

#: 1001h error register bits
ERROR_REGISTER_GENERIC = 0x01
ERROR_REGISTER_COMMUNICATION = 0x10

#: SDO abort codes (CiA 301 table 22)
ABORT_TOGGLE = 0x0503_0000
ABORT_TIMEOUT = 0x0504_0000
ABORT_COMMAND = 0x0504_0001
ABORT_UNSUPPORTED_ACCESS = 0x0601_0000
ABORT_WRITE_ONLY = 0x0601_0001
ABORT_READ_ONLY = 0x0601_0002
ABORT_NO_OBJECT = 0x0602_0000
ABORT_NOT_MAPPABLE = 0x0604_0041
ABORT_PDO_LENGTH = 0x0604_0042
ABORT_INCOMPATIBLE = 0x0604_0043
ABORT_TYPE_LENGTH = 0x0607_0010
ABORT_NO_SUBINDEX = 0x0609_0011
ABORT_VALUE_RANGE = 0x0609_0030
ABORT_GENERAL = 0x0800_0000
ABORT_DEVICE_STATE = 0x0800_0022
ABORT_MESSAGES = {
    ABORT_TOGGLE: "toggle bit not alternated",
    ABORT_TIMEOUT: "SDO protocol timed out",
    ABORT_COMMAND: "client/server command specifier not valid or unknown",
    ABORT_UNSUPPORTED_ACCESS: "unsupported access to an object",
    ABORT_WRITE_ONLY: "attempt to read a write-only object",
    ABORT_READ_ONLY: "attempt to write a read-only object",
    ABORT_NO_OBJECT: "object does not exist in the object dictionary",
    ABORT_NOT_MAPPABLE: "object cannot be mapped to the PDO",
    ABORT_PDO_LENGTH: "number and length of the mapped objects would exceed the PDO length",
    ABORT_INCOMPATIBLE: "general parameter incompatibility",
    ABORT_TYPE_LENGTH: "data type does not match, length of service parameter does not match",
    ABORT_NO_SUBINDEX: "sub-index does not exist",
    ABORT_VALUE_RANGE: "invalid value for parameter",
    ABORT_GENERAL: "general error",
    ABORT_DEVICE_STATE: "data cannot be transferred or stored because of the present device state",
}


class FrameError(ValueError):
    """A frame that does not decode as the protocol says (wrong length, unknown specifier)."""


def abort_message(code: int) -> str:
    return ABORT_MESSAGES.get(code, "unknown abort code")


def state_name(state: int) -> str:
    return STATE_NAMES.get(state, f"unknown state 0x{state:02X}")


def is_restricted_can_id(can_id: int) -> bool:
    """True if CiA 301 reserves ``can_id`` (a PDO or SYNC must not use it)."""
    return any(lo <= can_id <= hi for lo, hi in RESTRICTED_CAN_IDS)


# --- NMT, heartbeat, EMCY ----------------------------------------------------------------------
def nmt_command(command: int, node_id: int) -> bytes:
    """NMT module-control frame data: ``[command, node_id]`` (node_id 0 = all nodes)."""
    if command not in NMT_COMMANDS:
        raise ValueError(f"NMT command 0x{command:02X} is not one of {sorted(NMT_COMMANDS)}")
    if not 0 <= node_id <= 127:
        raise ValueError(f"NMT node id {node_id} is outside 0…127")
    return bytes((command, node_id))


def parse_nmt(data: bytes | bytearray) -> tuple[int, int]:
    """``(command, node_id)`` of an NMT frame. Raises FrameError."""
    if len(data) != 2:
        raise FrameError(f"NMT frame has {len(data)} data bytes, expected 2")
    return data[0], data[1]


def heartbeat(state: int) -> bytes:
    """Heartbeat (or boot-up, state 0) frame data."""
    if state not in STATE_NAMES:
        raise ValueError(f"heartbeat state 0x{state:02X} is not an NMT state")
    return bytes((state,))


def parse_heartbeat(data: bytes | bytearray) -> int:
    """NMT state in a heartbeat frame (bit 7 is the toggle bit of node guarding: masked off)."""
    if len(data) != 1:
        raise FrameError(f"heartbeat frame has {len(data)} data bytes, expected 1")
    return data[0] & 0x7F


def emcy(code: int, error_register: int, manufacturer: bytes = b"") -> bytes:
    """EMCY frame data: error code (u16 LE), error register, 5 manufacturer bytes (zero padded)."""
    if len(manufacturer) > 5:
        raise ValueError("EMCY manufacturer-specific field is at most 5 bytes")
    return struct.pack("<HB", code, error_register) + manufacturer.ljust(5, b"\x00")


def parse_emcy(data: bytes | bytearray) -> tuple[int, int]:
    """``(error_code, error_register)`` of an EMCY frame."""
    if len(data) != 8:
        raise FrameError(f"EMCY frame has {len(data)} data bytes, expected 8")
    code, reg = struct.unpack_from("<HB", data)
    return code, reg


def emcy_description(code: int) -> str:
    return EMCY_DESCRIPTIONS.get(code, "see the bridge's manual")


# --- object dictionary value encodings -----------------------------------------------------------
def map_entry(index: int, sub: int, bits: int) -> int:
    """PDO mapping entry (1600h/1A00h subs): index << 16 | sub << 8 | length in bits."""
    return (index << 16) | (sub << 8) | bits


def parse_map_entry(value: int) -> tuple[int, int, int]:
    """``(index, sub, bits)`` of a mapping entry."""
    return (value >> 16) & 0xFFFF, (value >> 8) & 0xFF, value & 0xFF


def consumer_heartbeat_entry(node_id: int, timeout_ms: int) -> int:
    """1016h sub entry: node id in bits 16…23, consumer heartbeat time (ms) in bits 0…15."""
    if not 1 <= node_id <= 127:
        raise ValueError(f"heartbeat consumer node id {node_id} is outside 1…127")
    if not 0 <= timeout_ms <= 0xFFFF:
        raise ValueError(f"heartbeat consumer time {timeout_ms} ms is outside 0…65535")
    return (node_id << 16) | timeout_ms


def parse_consumer_heartbeat_entry(value: int) -> tuple[int, int]:
    """``(node_id, timeout_ms)`` of a 1016h entry."""
    return (value >> 16) & 0xFF, value & 0xFFFF


def device_type_401(digital_in: bool, digital_out: bool, analog_in: bool, analog_out: bool) -> int:
    """1000h value of a CiA 401 device with the given kinds of I/O."""
    return (
        PROFILE_401
        | (DEVICE_TYPE_DIGITAL_IN if digital_in else 0)
        | (DEVICE_TYPE_DIGITAL_OUT if digital_out else 0)
        | (DEVICE_TYPE_ANALOG_IN if analog_in else 0)
        | (DEVICE_TYPE_ANALOG_OUT if analog_out else 0)
    )


# --- SDO expedited transfer ----------------------------------------------------------------------
#: command specifiers (upper 3 bits of byte 0)
_CCS_DOWNLOAD = 1  # client: initiate download
_CCS_UPLOAD = 2  # client: initiate upload
_SCS_UPLOAD = 2  # server: initiate upload response
_SCS_DOWNLOAD = 3  # server: initiate download response
_CS_ABORT = 4


@dataclass(frozen=True)
class SdoRequest:
    """A client request the server received. ``data`` (1…4 bytes) for a download, else None."""

    kind: Literal["download", "upload", "abort"]
    index: int
    sub: int
    data: bytes | None = None
    abort_code: int = 0


@dataclass(frozen=True)
class SdoResponse:
    """A server response the client received.

    kind ``download``: the download was accepted; ``upload``: ``data`` holds the value (1…4
    bytes, or 4 when the server did not indicate the size); ``abort``: ``abort_code``;
    ``segmented``: the server wants a segmented transfer (``size`` bytes), not supported here.
    """

    kind: Literal["download", "upload", "abort", "segmented"]
    index: int
    sub: int
    data: bytes = b""
    abort_code: int = 0
    size: int | None = None


def _mux(data: bytes | bytearray) -> tuple[int, int]:
    return data[1] | (data[2] << 8), data[3]


def sdo_download_request(index: int, sub: int, value: bytes) -> bytes:
    """Initiate expedited download (client → server) of ``value`` (1…4 bytes, little endian)."""
    n = len(value)
    if not 1 <= n <= 4:
        raise ValueError(f"expedited SDO download carries 1…4 bytes, got {n}")
    cmd = (_CCS_DOWNLOAD << 5) | ((4 - n) << 2) | 0x02 | 0x01  # e = 1, s = 1
    return bytes((cmd, index & 0xFF, index >> 8, sub)) + bytes(value).ljust(4, b"\x00")


def sdo_upload_request(index: int, sub: int) -> bytes:
    """Initiate upload (client → server)."""
    return bytes((_CCS_UPLOAD << 5, index & 0xFF, index >> 8, sub, 0, 0, 0, 0))


def sdo_download_response(index: int, sub: int) -> bytes:
    """Initiate download response (server → client): the value was stored."""
    return bytes((_SCS_DOWNLOAD << 5, index & 0xFF, index >> 8, sub, 0, 0, 0, 0))


def sdo_upload_response(index: int, sub: int, value: bytes) -> bytes:
    """Expedited initiate upload response (server → client) with the value's size indicated."""
    n = len(value)
    if not 1 <= n <= 4:
        raise ValueError(f"expedited SDO upload carries 1…4 bytes, got {n}")
    cmd = (_SCS_UPLOAD << 5) | ((4 - n) << 2) | 0x02 | 0x01
    return bytes((cmd, index & 0xFF, index >> 8, sub)) + bytes(value).ljust(4, b"\x00")


def sdo_abort(index: int, sub: int, code: int) -> bytes:
    """Abort SDO transfer (either direction) with an abort code."""
    return bytes((_CS_ABORT << 5, index & 0xFF, index >> 8, sub)) + struct.pack("<I", code)


def parse_sdo_request(data: bytes | bytearray) -> SdoRequest:
    """Decode a client → server SDO frame. Raises FrameError on what this server cannot serve."""
    if len(data) != 8:
        raise FrameError(f"SDO frame has {len(data)} data bytes, expected 8")
    cs = data[0] >> 5
    index, sub = _mux(data)
    if cs == _CCS_DOWNLOAD:
        e, s, n = (data[0] >> 1) & 1, data[0] & 1, (data[0] >> 2) & 3
        if not e:
            raise FrameError("segmented SDO download is not supported (expedited only)")
        size = 4 - n if s else 4
        return SdoRequest("download", index, sub, bytes(data[4 : 4 + size]))
    if cs == _CCS_UPLOAD:
        return SdoRequest("upload", index, sub)
    if cs == _CS_ABORT:
        return SdoRequest("abort", index, sub, abort_code=struct.unpack_from("<I", data, 4)[0])
    raise FrameError(f"SDO client command specifier {cs} is not supported")


def parse_sdo_response(data: bytes | bytearray) -> SdoResponse:
    """Decode a server → client SDO frame. Raises FrameError on an unknown specifier."""
    if len(data) != 8:
        raise FrameError(f"SDO frame has {len(data)} data bytes, expected 8")
    cs = data[0] >> 5
    index, sub = _mux(data)
    if cs == _SCS_DOWNLOAD:
        return SdoResponse("download", index, sub)
    if cs == _SCS_UPLOAD:
        e, s, n = (data[0] >> 1) & 1, data[0] & 1, (data[0] >> 2) & 3
        if not e:
            size = struct.unpack_from("<I", data, 4)[0] if s else None
            return SdoResponse("segmented", index, sub, size=size)
        size = 4 - n if s else 4
        return SdoResponse("upload", index, sub, bytes(data[4 : 4 + size]))
    if cs == _CS_ABORT:
        return SdoResponse("abort", index, sub, abort_code=struct.unpack_from("<I", data, 4)[0])
    raise FrameError(f"SDO server command specifier {cs} is not known")


def encode_value(value: int, size: int, signed: bool = False) -> bytes:
    """An integer as ``size`` little-endian bytes. Raises ValueError when it does not fit."""
    try:
        return int(value).to_bytes(size, "little", signed=signed)
    except OverflowError:
        kind = "signed" if signed else "unsigned"
        raise ValueError(f"value {value} does not fit a {kind} {8 * size}-bit integer") from None


def decode_value(raw: bytes, signed: bool = False) -> int:
    return int.from_bytes(raw, "little", signed=signed)


# --- INTEGER16 PDOs and scaling ------------------------------------------------------------------
INT16_MAX = 32767
INT16_MIN = -32768
#: CiA 401 INTEGER16 full scale ±32767 ↔ ±10 V: counts per volt.
DEFAULT_COUNTS_PER_V = INT16_MAX / 10.0

_INT16_STRUCTS = {n: struct.Struct(f"<{n}h") for n in range(1, 5)}


def int16_struct(n: int) -> struct.Struct:
    """Precompiled little-endian ``n`` × INTEGER16 layout (1…4 values: one 8-byte PDO)."""
    try:
        return _INT16_STRUCTS[n]
    except KeyError:
        raise ValueError(f"a PDO carries 1…4 INTEGER16 values, not {n}") from None


def pack_int16(values) -> bytes:
    """INTEGER16 values (each within −32768…32767) as PDO data."""
    return int16_struct(len(values)).pack(*values)


def unpack_int16(data: bytes | bytearray, n: int) -> tuple[int, ...]:
    """The first ``n`` INTEGER16 values of PDO data. Raises FrameError when the frame is short."""
    if len(data) < 2 * n:
        raise FrameError(f"PDO has {len(data)} data bytes, {2 * n} needed for {n} INTEGER16 values")
    return int16_struct(n).unpack_from(data)


def volts_to_counts(volts: float, counts_per_v: float) -> int:
    """Volts → INTEGER16 counts, rounded half away from zero, saturated at ±32767 (NaN → 0)."""
    x = volts * counts_per_v
    if x != x:
        return 0
    if x >= INT16_MAX:
        return INT16_MAX
    if x <= -INT16_MAX:
        return -INT16_MAX
    return int(math.floor(x + 0.5)) if x >= 0.0 else -int(math.floor(-x + 0.5))


def counts_to_volts(counts: int, counts_per_v: float) -> float:
    return counts / counts_per_v


# --- error frames (SocketCAN linux/can/error.h) ------------------------------------------------
CAN_ERR_TX_TIMEOUT = 0x001
CAN_ERR_LOSTARB = 0x002
CAN_ERR_CRTL = 0x004
CAN_ERR_PROT = 0x008
CAN_ERR_TRX = 0x010
CAN_ERR_ACK = 0x020
CAN_ERR_BUSOFF = 0x040
CAN_ERR_BUSERROR = 0x080
CAN_ERR_RESTARTED = 0x100
CAN_ERR_CNT = 0x200
# data[1]: controller status (with CAN_ERR_CRTL)
CAN_ERR_CRTL_RX_OVERFLOW = 0x01
CAN_ERR_CRTL_TX_OVERFLOW = 0x02
CAN_ERR_CRTL_RX_WARNING = 0x04
CAN_ERR_CRTL_TX_WARNING = 0x08
CAN_ERR_CRTL_RX_PASSIVE = 0x10
CAN_ERR_CRTL_TX_PASSIVE = 0x20
CAN_ERR_CRTL_ACTIVE = 0x40
# data[2]: protocol error type (with CAN_ERR_PROT)
CAN_ERR_PROT_BIT = 0x01
CAN_ERR_PROT_FORM = 0x02
CAN_ERR_PROT_STUFF = 0x04

_ERROR_CLASS_NAMES = (
    (CAN_ERR_TX_TIMEOUT, "TX timeout"),
    (CAN_ERR_LOSTARB, "lost arbitration"),
    (CAN_ERR_CRTL, "controller problem"),
    (CAN_ERR_PROT, "protocol violation"),
    (CAN_ERR_TRX, "transceiver status"),
    (CAN_ERR_ACK, "no ACK on transmission"),
    (CAN_ERR_BUSOFF, "bus-off"),
    (CAN_ERR_BUSERROR, "bus error"),
    (CAN_ERR_RESTARTED, "controller restarted"),
)


def error_frame_protocol(tx_errors: int, rx_errors: int, kind: int = CAN_ERR_PROT_STUFF) -> tuple[int, bytes]:
    """``(error_class, data)`` of a protocol-violation error frame with the error counters."""
    return (
        CAN_ERR_PROT | CAN_ERR_BUSERROR | CAN_ERR_CNT,
        bytes((0, 0, kind, 0, 0, 0, min(tx_errors, 255), min(rx_errors, 255))),
    )


def error_frame_controller(status: int, tx_errors: int, rx_errors: int) -> tuple[int, bytes]:
    """``(error_class, data)`` of a controller-status error frame (warning, passive, …)."""
    return CAN_ERR_CRTL | CAN_ERR_CNT, bytes((0, status, 0, 0, 0, 0, min(tx_errors, 255), min(rx_errors, 255)))


def error_frame_bus_off() -> tuple[int, bytes]:
    """``(error_class, data)`` of the controller going bus-off."""
    return CAN_ERR_BUSOFF, bytes(8)


def describe_error_frame(error_class: int, data: bytes | bytearray) -> str:
    """Human-readable summary of an error frame (classes, controller status, counters)."""
    names = [name for bit, name in _ERROR_CLASS_NAMES if error_class & bit] or ["unspecified"]
    text = ", ".join(names)
    if error_class & CAN_ERR_CRTL and len(data) > 1:
        st = data[1]
        flags = [
            n
            for b, n in (
                (CAN_ERR_CRTL_RX_PASSIVE, "RX passive"),
                (CAN_ERR_CRTL_TX_PASSIVE, "TX passive"),
                (CAN_ERR_CRTL_RX_WARNING, "RX warning"),
                (CAN_ERR_CRTL_TX_WARNING, "TX warning"),
                (CAN_ERR_CRTL_RX_OVERFLOW, "RX overflow"),
                (CAN_ERR_CRTL_TX_OVERFLOW, "TX overflow"),
                (CAN_ERR_CRTL_ACTIVE, "back to error active"),
            )
            if st & b
        ]
        if flags:
            text += f" ({', '.join(flags)})"
    if error_class & CAN_ERR_CNT and len(data) >= 8:
        text += f", TEC {data[6]} REC {data[7]}"
    return text
