"""CiA 301/401 codecs, CAN bus-time accounting and the [daq.canbridge] parameters."""

from __future__ import annotations

import struct

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from pydantic import ValidationError

from sepa.drivers.canbridge import CanBridgeParams, bus_load
from sepa.drivers.canbridge import cia401 as c
from sepa.drivers.canbridge.bustime import crc15, frame_bits, stuff_bit_count, worst_case_frame_bits
from sepa.drivers.canbridge.socketbus import decode_frame, encode_frame


# --- NMT, heartbeat, EMCY -----------------------------------------------------------------------
def test_nmt_frames_are_command_then_node():
    assert c.nmt_command(c.NMT_START, 5) == b"\x01\x05"
    assert c.nmt_command(c.NMT_RESET_COMMUNICATION, 0) == b"\x82\x00"
    assert c.parse_nmt(b"\x80\x7f") == (c.NMT_ENTER_PRE_OPERATIONAL, 127)
    with pytest.raises(ValueError, match="node id 128"):
        c.nmt_command(c.NMT_START, 128)
    with pytest.raises(ValueError, match="0x03"):
        c.nmt_command(0x03, 1)
    with pytest.raises(c.FrameError, match="3 data bytes"):
        c.parse_nmt(b"\x01\x02\x03")


def test_heartbeat_carries_the_nmt_state_and_masks_the_toggle_bit():
    for state in (c.STATE_BOOTUP, c.STATE_STOPPED, c.STATE_OPERATIONAL, c.STATE_PRE_OPERATIONAL):
        assert c.parse_heartbeat(c.heartbeat(state)) == state
    assert c.parse_heartbeat(b"\x85") == c.STATE_OPERATIONAL  # node-guarding toggle bit set
    with pytest.raises(ValueError):
        c.heartbeat(0x06)
    with pytest.raises(c.FrameError):
        c.parse_heartbeat(b"")


def test_emcy_layout_is_code_register_and_five_bytes():
    data = c.emcy(c.EMCY_HEARTBEAT, 0x11, b"\x01")
    assert data == b"\x30\x81\x11\x01\x00\x00\x00\x00"
    assert c.parse_emcy(data) == (0x8130, 0x11)
    with pytest.raises(c.FrameError):
        c.parse_emcy(data[:7])


# --- SDO expedited ------------------------------------------------------------------------------
@pytest.mark.parametrize("size, cmd", [(1, 0x2F), (2, 0x2B), (3, 0x27), (4, 0x23)])
def test_sdo_download_request_command_byte_encodes_the_size(size, cmd):
    value = bytes(range(1, size + 1))
    frame = c.sdo_download_request(0x1801, 2, value)
    assert frame[0] == cmd
    assert frame[1:4] == b"\x01\x18\x02"
    assert frame[4 : 4 + size] == value and frame[4 + size :] == bytes(4 - size)
    req = c.parse_sdo_request(frame)
    assert (req.kind, req.index, req.sub, req.data) == ("download", 0x1801, 2, value)


@pytest.mark.parametrize("size, cmd", [(1, 0x4F), (2, 0x4B), (3, 0x47), (4, 0x43)])
def test_sdo_upload_response_command_byte_encodes_the_size(size, cmd):
    value = bytes(range(0xA0, 0xA0 + size))
    frame = c.sdo_upload_response(0x6401, 3, value)
    assert frame[0] == cmd
    rsp = c.parse_sdo_response(frame)
    assert (rsp.kind, rsp.index, rsp.sub, rsp.data) == ("upload", 0x6401, 3, value)


def test_sdo_upload_request_download_response_and_abort():
    assert c.sdo_upload_request(0x1000, 0) == b"\x40\x00\x10\x00\x00\x00\x00\x00"
    req = c.parse_sdo_request(c.sdo_upload_request(0x1A01, 4))
    assert (req.kind, req.index, req.sub) == ("upload", 0x1A01, 4)
    assert c.sdo_download_response(0x1017, 0) == b"\x60\x17\x10\x00\x00\x00\x00\x00"
    assert c.parse_sdo_response(c.sdo_download_response(0x1017, 0)).kind == "download"
    abort = c.sdo_abort(0x1A01, 1, c.ABORT_NOT_MAPPABLE)
    assert abort == b"\x80\x01\x1a\x01" + struct.pack("<I", 0x06040041)
    rsp = c.parse_sdo_response(abort)
    assert (rsp.kind, rsp.abort_code) == ("abort", 0x06040041)
    assert "cannot be mapped" in c.abort_message(rsp.abort_code)


def test_sdo_size_not_indicated_means_four_bytes_and_segmented_is_reported():
    rsp = c.parse_sdo_response(b"\x42\x00\x10\x00\x91\x01\x0f\x00")
    assert rsp.kind == "upload" and rsp.data == b"\x91\x01\x0f\x00"
    seg = c.parse_sdo_response(b"\x41\x08\x10\x00\x10\x00\x00\x00")
    assert seg.kind == "segmented" and seg.size == 16
    with pytest.raises(c.FrameError, match="segmented"):
        c.parse_sdo_request(b"\x21\x00\x20\x00\x10\x00\x00\x00")
    with pytest.raises(c.FrameError, match="7 data bytes"):
        c.parse_sdo_request(b"\x40\x00\x10\x00\x00\x00\x00")
    with pytest.raises(ValueError, match="1…4 bytes"):
        c.sdo_download_request(0x1000, 0, b"12345")


@given(st.integers(0, 0xFFFF), st.integers(0, 0xFF), st.integers(-(2**31), 2**31 - 1), st.sampled_from([1, 2, 4]))
@settings(max_examples=200, deadline=None)
def test_sdo_download_round_trips_signed_values(index, sub, value, size):
    lo, hi = -(2 ** (8 * size - 1)), 2 ** (8 * size - 1) - 1
    if not lo <= value <= hi:
        with pytest.raises(ValueError, match="does not fit"):
            c.encode_value(value, size, signed=True)
        return
    req = c.parse_sdo_request(c.sdo_download_request(index, sub, c.encode_value(value, size, signed=True)))
    assert (req.index, req.sub) == (index, sub)
    assert c.decode_value(req.data, signed=True) == value


# --- object encodings -----------------------------------------------------------------------------
def test_mapping_and_consumer_heartbeat_entries():
    assert c.map_entry(0x6401, 1, 16) == 0x64010110
    assert c.parse_map_entry(0x64110210) == (0x6411, 2, 16)
    assert c.consumer_heartbeat_entry(127, 100) == 0x007F0064
    assert c.parse_consumer_heartbeat_entry(0x007F0064) == (127, 100)
    with pytest.raises(ValueError, match="65535"):
        c.consumer_heartbeat_entry(1, 70000)
    dev = c.device_type_401(True, True, True, True)
    assert dev == 0x000F0191 and dev & 0xFFFF == 401


# --- INTEGER16 PDOs and scaling ---------------------------------------------------------------------
def test_int16_pdo_is_little_endian_signed():
    assert c.pack_int16([1, -1, 32767, -32768]) == b"\x01\x00\xff\xff\xff\x7f\x00\x80"
    assert c.unpack_int16(b"\x01\x00\xff\xff\xff\x7f\x00\x80", 4) == (1, -1, 32767, -32768)
    assert c.unpack_int16(b"\x10\x27\x00\x00", 1) == (10000,)
    with pytest.raises(c.FrameError, match="8 needed"):
        c.unpack_int16(b"\x00" * 6, 4)
    with pytest.raises(ValueError, match="1…4"):
        c.pack_int16([0] * 5)


def test_volts_to_counts_scales_rounds_and_saturates():
    k = c.DEFAULT_COUNTS_PER_V
    assert c.volts_to_counts(10.0, k) == 32767
    assert c.volts_to_counts(-10.0, k) == -32767
    assert c.volts_to_counts(25.0, k) == 32767 and c.volts_to_counts(-25.0, k) == -32767
    assert c.volts_to_counts(5.0, k) == 16384  # 16383.5 rounds away from zero
    assert c.volts_to_counts(-5.0, k) == -16384
    assert c.volts_to_counts(float("nan"), k) == 0
    assert c.volts_to_counts(1.0, 1000.0) == 1000


@given(st.floats(-10.0, 10.0))
def test_counts_to_volts_inverts_within_half_a_count(volts):
    k = c.DEFAULT_COUNTS_PER_V
    assert abs(c.counts_to_volts(c.volts_to_counts(volts, k), k) - volts) <= 0.5 / k + 1e-12


def test_error_frame_builders_and_description():
    ec, data = c.error_frame_bus_off()
    assert ec & c.CAN_ERR_BUSOFF and "bus-off" in c.describe_error_frame(ec, data)
    ec, data = c.error_frame_controller(c.CAN_ERR_CRTL_RX_PASSIVE, 3, 136)
    text = c.describe_error_frame(ec, data)
    assert "RX passive" in text and "REC 136" in text
    ec, data = c.error_frame_protocol(0, 300)
    assert data[7] == 255 and data[2] == c.CAN_ERR_PROT_STUFF


# --- bus time -----------------------------------------------------------------------------------------
def test_frame_bits_bounds_for_the_cycle_frames():
    # SYNC: 47 bits unstuffed (34 stuffed-region + 10 tail + 3 intermission), worst 55
    assert frame_bits(0x080, b"", stuffing="none") == 47
    assert worst_case_frame_bits(0) == 55
    # 8-byte PDO: 111 unstuffed, worst 135
    assert frame_bits(0x281, bytes(8), stuffing="none") == 111
    assert worst_case_frame_bits(8) == 135
    # a cycle (SYNC, 8-byte TPDO, 4-byte RPDO, 1-byte RPDO) is about 0.3 ms at 1 Mbit/s
    exact = sum(
        frame_bits(i, d)
        for i, d in ((0x080, b""), (0x281, bytes([0x12, 0xF3] * 4)), (0x301, b"\x11\x0c\xef\xf3"), (0x201, b"\x01"))
    )
    assert 292 <= exact <= 350


def test_stuffing_counts_runs_of_five():
    assert stuff_bit_count(0b11111, 5) == 1
    assert stuff_bit_count(0b1111, 4) == 0
    assert stuff_bit_count(0b0000000000, 10) == 2  # 00000[1]00000[1]
    assert stuff_bit_count(0b1010101010, 10) == 0
    # the stuff bit starts a new run: 00000 (1) 1111 → the stuffed 1 plus four 1s makes five
    assert stuff_bit_count(0b000001111, 9) == 2


def test_crc15_of_known_sequence():
    # CRC-15/CAN check value over the ASCII bytes "123456789" is 0x059E
    value = int.from_bytes(b"123456789", "big")
    assert crc15(value, 72) == 0x059E


@given(st.integers(0, 0x7FF), st.binary(min_size=0, max_size=8))
@settings(max_examples=300, deadline=None)
def test_exact_frame_bits_between_no_stuffing_and_worst_case(can_id, data):
    exact = frame_bits(can_id, data)
    assert frame_bits(can_id, data, stuffing="none") <= exact <= frame_bits(can_id, data, stuffing="worst")


def _stuff_bits_reference(value: int, nbits: int) -> int:
    """Bit by bit, as a CAN controller inserts them."""
    count = run = 0
    last = -1
    for i in range(nbits - 1, -1, -1):
        bit = (value >> i) & 1
        if bit == last:
            run += 1
        else:
            last, run = bit, 1
        if run == 5:
            count += 1
            last, run = 1 - bit, 1
    return count


def _crc15_reference(value: int, nbits: int) -> int:
    crc = 0
    for i in range(nbits - 1, -1, -1):
        nxt = ((value >> i) & 1) ^ ((crc >> 14) & 1)
        crc = (crc << 1) & 0x7FFF
        if nxt:
            crc ^= 0x4599
    return crc


@given(st.integers(1, 140).flatmap(lambda n: st.tuples(st.just(n), st.integers(0, 2**n - 1), st.integers(0, 3))))
@settings(max_examples=500, deadline=None)
def test_fast_stuffing_and_crc_match_the_bitwise_reference(case):
    n, value, sparsity = case
    for _ in range(sparsity):  # long runs of zeros (and, inverted, of ones)
        value &= value >> 3
    for v in (value, ~value & (2**n - 1)):
        assert stuff_bit_count(v, n) == _stuff_bits_reference(v, n)
        assert crc15(v, n) == _crc15_reference(v, n)


def test_all_zero_frame_needs_many_stuff_bits():
    zero = frame_bits(0x000, bytes(8))
    alternating = frame_bits(0x555, b"\x55" * 8)
    assert zero - frame_bits(0, bytes(8), stuffing="none") >= 16
    assert alternating < zero


# --- socket-bus packets ---------------------------------------------------------------------------
def test_socket_bus_packet_round_trips_every_frame_kind():
    import can

    for msg in (
        can.Message(arbitration_id=0x281, data=b"\x01\x02", is_extended_id=False),
        can.Message(arbitration_id=0x1ABCDE01, data=b"", is_extended_id=True),
        can.Message(arbitration_id=0x123, is_remote_frame=True, dlc=4, is_extended_id=False),
        can.Message(
            arbitration_id=c.CAN_ERR_BUSOFF | c.CAN_ERR_CNT, is_error_frame=True, data=bytes(8), is_extended_id=False
        ),
    ):
        back = decode_frame(encode_frame(msg))
        assert back.arbitration_id == msg.arbitration_id
        assert (back.is_extended_id, back.is_remote_frame, back.is_error_frame) == (
            msg.is_extended_id,
            msg.is_remote_frame,
            msg.is_error_frame,
        )
        assert back.dlc == msg.dlc and bytes(back.data) == bytes(msg.data)


# --- parameters -------------------------------------------------------------------------------------
def test_params_defaults_follow_the_predefined_connection_set():
    p = CanBridgeParams(node_id=5)
    ids = p.can_ids()
    assert ids["sync"] == 0x080 and ids["tpdo_ai"] == 0x285 and ids["rpdo_do"] == 0x205 and ids["rpdo_ao"] == 0x305
    assert ids["sdo_request"] == 0x605 and ids["sdo_response"] == 0x585 and ids["bridge_heartbeat"] == 0x705
    assert ids["daemon_heartbeat"] == 0x77F and ids["emcy"] == 0x085
    assert p.tpdo_groups() == [(1, 0x285, (1, 2, 3, 4))]
    p8 = CanBridgeParams(ai_subindices=(1, 2, 3, 4, 5, 6, 7, 8))
    assert [g[:2] for g in p8.tpdo_groups()] == [(1, 0x281), (2, 0x381)]


@pytest.mark.parametrize(
    "fields, match",
    [
        ({"nodeid": 3}, "Extra inputs"),
        ({"node_id": 0}, "greater than or equal to 1"),
        ({"node_id": 9, "host_node_id": 9}, "cannot share"),
        ({"ai_subindices": (1, 1, 2)}, "distinct"),
        ({"ao_subindices": (1, 2, 3, 4, 5)}, "at most 4"),
        ({"daemon_heartbeat_period_ms": 50, "daemon_heartbeat_timeout_ms": 80}, "daemon_heartbeat_timeout_ms"),
        ({"bridge_heartbeat_period_ms": 100, "bridge_heartbeat_timeout_ms": 150}, "bridge_heartbeat_timeout_ms"),
        ({"cob_ids": {"rpdo_ao": 0x281}}, "used twice"),
        ({"cob_ids": {"tpdo_ai": 0x601}}, "reserves"),
        ({"input_counts_per_v": 0.0}, "greater than 0"),
    ],
)
def test_params_refuse_what_would_not_work(fields, match):
    with pytest.raises(ValidationError, match=match):
        CanBridgeParams(**fields)


def test_bus_load_grows_with_rate_and_falls_with_bitrate():
    p = CanBridgeParams()
    assert 0.3 < bus_load(p, 1000.0) < 0.4  # about 0.35 ms of bus per 1 ms cycle
    assert bus_load(p, 2000.0) == pytest.approx(2 * bus_load(p, 1000.0), rel=0.05)
    assert bus_load(CanBridgeParams(bitrate_bit_s=500_000), 1000.0) == pytest.approx(2 * bus_load(p, 1000.0))
