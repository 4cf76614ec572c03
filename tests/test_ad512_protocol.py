"""AD512 link protocol without I/O: CRC, framing, resynchronisation, codecs, code formats, params, link timing."""

from __future__ import annotations

import math
import random

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from pydantic import ValidationError

from sepa.drivers.ad512 import codes
from sepa.drivers.ad512.link_model import LinkModel, next_frame_boundary_s
from sepa.drivers.ad512.params import Ad512Params, LinkParams
from sepa.drivers.ad512.protocol import (
    MAX_PAYLOAD,
    MSG_ARM,
    MSG_CONFIGURE,
    MSG_CYCLE,
    MSG_IDENTIFY,
    MSG_NAK,
    REPLY,
    ST_APPLIED,
    ST_ARMED,
    ST_WDOG_LATCHED,
    CycleCodec,
    Frame,
    FrameDecoder,
    Identity,
    ProtocolError,
    config_checksum,
    crc16_ccitt_false,
    crc16_ccitt_false_bitwise,
    decode_arm_reply,
    decode_configure_reply,
    decode_nak,
    encode_arm,
    encode_frame,
)
from sepa.drivers.emulators.ad512_device import Ad512Device

# --- CRC ------------------------------------------------------------------------------------------------


def test_crc16_ccitt_false_check_value():
    # the catalogue check value of CRC-16/CCITT-FALSE (poly 0x1021, init 0xFFFF, refin/refout false, xorout 0)
    assert crc16_ccitt_false(b"123456789") == 0x29B1
    assert crc16_ccitt_false_bitwise(b"123456789") == 0x29B1
    assert crc16_ccitt_false(b"") == 0xFFFF


@settings(derandomize=True, max_examples=200)
@given(st.binary(max_size=64))
def test_crc_table_and_bitwise_agree(data):
    assert crc16_ccitt_false(data) == crc16_ccitt_false_bitwise(data)


def test_good_frame_has_zero_crc_residue_and_single_bit_errors_are_caught():
    frame = encode_frame(7, MSG_CYCLE, bytes(range(6)))
    assert frame[0] == 0xA5 and frame[1] == 6 and frame[2] == 7 and frame[3] == MSG_CYCLE
    assert crc16_ccitt_false(frame[1:]) == 0  # CRC sent high byte first
    for i in range(1, len(frame)):
        for bit in range(8):
            bad = bytearray(frame)
            bad[i] ^= 1 << bit
            assert crc16_ccitt_false(bytes(bad[1:])) != 0


# --- framing and resynchronisation ------------------------------------------------------------------------

frames_st = st.lists(
    st.tuples(st.integers(0, 255), st.integers(0, 255), st.binary(max_size=MAX_PAYLOAD)), min_size=1, max_size=6
)


@settings(derandomize=True, max_examples=300)
@given(frames_st)
def test_framing_round_trip(frames):
    wire = b"".join(encode_frame(s, t, p) for s, t, p in frames)
    dec = FrameDecoder()
    assert dec.feed(wire) == [Frame(s, t, p) for s, t, p in frames]
    assert dec.crc_errors == 0 and dec.discarded_bytes == 0 and dec.pending == 0


@settings(derandomize=True, max_examples=300)
@given(frames_st, st.lists(st.binary(max_size=40), min_size=7, max_size=7), st.integers(1, 16))
def test_resync_after_random_garbage(frames, garbage, chunk):
    # garbage (which may contain SYNC bytes and false headers) before, between and after frames
    wire = bytearray(garbage[0])
    for i, (s, t, p) in enumerate(frames):
        wire += encode_frame(s, t, p) + garbage[i + 1]
    dec = FrameDecoder()
    out = []
    for i in range(0, len(wire), chunk):  # arbitrary read sizes
        out += dec.feed(bytes(wire[i : i + chunk]))
    # a false frame inside the trailing garbage can only be held pending, never emitted without a CRC match
    assert out[: len(frames)] == [Frame(s, t, p) for s, t, p in frames]
    if any(garbage[: len(frames) + 1]):
        assert dec.discarded_bytes + dec.pending > 0


def test_resync_counts_and_false_sync_inside_a_frame():
    good = encode_frame(1, MSG_CYCLE | REPLY, b"\x01\x80\x05\x00")
    dec = FrameDecoder()
    # a false SYNC whose LEN swallows the start of the real frame, then the real frame
    frames = dec.feed(b"\x00\x11\xa5\x03\x09" + good)
    assert frames == [Frame(1, MSG_CYCLE | REPLY, b"\x01\x80\x05\x00")]
    assert dec.resyncs == 1 and dec.discarded_bytes == 5 and dec.crc_errors == 1  # the false frame failed its CRC
    # a corrupted frame counts a CRC error and the next good one is still found
    bad = bytearray(good)
    bad[6] ^= 0x40
    assert dec.feed(bytes(bad) + good) == [Frame(1, MSG_CYCLE | REPLY, b"\x01\x80\x05\x00")]
    assert dec.crc_errors == 2 and dec.resyncs == 2


def test_oversized_length_is_a_false_sync():
    dec = FrameDecoder()
    good = encode_frame(9, MSG_IDENTIFY, b"")
    assert dec.feed(bytes([0xA5, MAX_PAYLOAD + 1]) + good) == [Frame(9, MSG_IDENTIFY, b"")]
    with pytest.raises(ProtocolError, match="MAX_PAYLOAD"):
        encode_frame(0, MSG_CYCLE, bytes(MAX_PAYLOAD + 1))


# --- code formats -------------------------------------------------------------------------------------------


def test_dac_offset_binary():
    assert codes.dac_code(0.0) == 2048
    assert codes.dac_code(-10.0) == 0
    assert codes.dac_code(10.0) == 4095  # 4096 clipped
    assert codes.dac_code(25.0) == 4095 and codes.dac_code(-25.0) == 0
    assert codes.dac_code(5.0) == 3072 and codes.dac_code(-5.0) == 1024
    assert codes.dac_code(float("nan")) == 2048
    assert codes.units_to_dac_code(0.3) == round(4096 * (3.0 + 10) / 20)
    assert codes.units_to_dac_code(float("inf")) == 4095 and codes.units_to_dac_code(float("-inf")) == 0
    lsb = 20 / 4096
    for code in (0, 1, 2047, 2048, 2049, 4095):
        assert codes.dac_volts(code) == pytest.approx(code * lsb - 10.0)
        assert codes.dac_code(codes.dac_volts(code)) == code
    with pytest.raises(ValueError, match="4096"):
        codes.dac_volts(4096)


def test_bipolar_inputs_are_twos_complement():
    lsb = 20 / 4096
    assert codes.adc_field(0.0, "bipolar_10v") == 0x000
    assert codes.adc_field(-lsb, "bipolar_10v") == 0xFFF  # −1
    assert codes.adc_field(-10.0, "bipolar_10v") == 0x800  # −2048
    assert codes.adc_field(10.0, "bipolar_10v") == 0x7FF  # +2047, clipped
    assert codes.adc_field(-30.0, "bipolar_10v") == 0x800
    assert codes.adc_volts(0xFFF, "bipolar_10v") == pytest.approx(-lsb)
    assert codes.adc_volts(0x800, "bipolar_10v") == pytest.approx(-10.0)
    assert codes.adc_volts(0x7FF, "bipolar_5v") == pytest.approx(2047 * 10 / 4096)
    assert codes.adc_field(-2.5, "bipolar_5v") == (-1024) & 0xFFF
    with pytest.raises(ValueError, match="12-bit"):
        codes.adc_volts(0x1000, "bipolar_10v")


def test_unipolar_inputs_are_plain_binary():
    assert codes.adc_field(5.0, "unipolar_10v") == 2048
    assert codes.adc_field(-1.0, "unipolar_10v") == 0
    assert codes.adc_field(11.0, "unipolar_10v") == 4095
    assert codes.adc_field(2.5, "unipolar_5v") == 2048
    assert codes.adc_volts(4095, "unipolar_5v") == pytest.approx(4095 * 5 / 4096)
    assert codes.adc_volts(0xFFF, "unipolar_10v") > 9.99  # 0xFFF is full scale here, not −1


@settings(derandomize=True, max_examples=300)
@given(st.floats(-12.0, 12.0), st.sampled_from(sorted(codes.RANGES)))
def test_adc_round_trip_within_half_an_lsb_inside_the_range(v, rng):
    _, bipolar, fs = codes.RANGES[rng]
    lo, hi = (-fs, fs) if bipolar else (0.0, fs)
    lsb = codes.range_lsb_v(rng)
    back = codes.adc_volts(codes.adc_field(v, rng), rng)
    if lo <= v <= hi - lsb:
        assert abs(back - v) <= lsb / 2 + 1e-12
    else:
        assert lo <= back <= hi  # clipped to the range, never wrapped around


# --- messages -------------------------------------------------------------------------------------------------


def test_identity_codec_round_trip():
    ident = Identity(1, (2, 3, 4), 8, 2, 8, 8, 12, 12, 0xBEEF, 0x01020304)
    assert Identity.decode(ident.encode()) == ident
    assert ident.firmware_version == "2.3.4"
    with pytest.raises(ProtocolError, match="IDENTIFY"):
        Identity.decode(ident.encode()[:-1])


def test_cycle_codec_layout():
    codec = CycleCodec(2, (0, 1, 2, 3))
    req = codec.encode_request([0x123, 0xABC], 0x01)
    assert req == bytes([0x23, 0x01, 0xBC, 0x0A, 0x01, 0x0F])  # little-endian codes, DO, AI mask
    assert codec.request_len == 6 and codec.reply_len == 12
    with pytest.raises(ProtocolError, match="ascending"):
        CycleCodec(2, (3, 1))


class _Bench:
    """A backplane with fixed input voltages and a record of what was applied."""

    def __init__(self, volts):
        self.volts = list(volts)
        self.applied = []
        self.estop = False

    def apply_outputs(self, ao, do):
        self.applied.append((tuple(ao), do))

    def sample_volts(self):
        return list(self.volts)

    def digital_inputs(self):
        return 0 if self.estop else 0x80


def _reply(dev, seq, mtype, payload, t):
    out = FrameDecoder().feed(dev.handle(Frame(seq, mtype, payload), t))
    assert len(out) == 1 and out[0].seq == seq
    return out[0]


def test_device_state_machine_and_duplicate_cache():
    bench = _Bench([1.0, -1.0, 0, 0, 0, 0, 0, 0])
    dev = Ad512Device(bench)
    codec = CycleCodec(2, (0, 1))
    live = codec.encode_request([3000, 1000], 0x01)
    # cycle before CONFIGURE: refused
    nak = _reply(dev, 1, MSG_CYCLE, live, 0.0)
    assert nak.mtype == MSG_NAK and decode_nak(nak.payload)[1] == 4
    ranges = bytes(8)
    r = _reply(dev, 2, MSG_CONFIGURE, ranges, 0.0)
    assert decode_configure_reply(r.payload)[1] == config_checksum(ranges)
    # configured but not armed: sampled, not applied
    r = _reply(dev, 3, MSG_CYCLE, live, 0.01)
    st0, di, counter, f0, f1 = codec.decode_reply(r.payload)
    assert not st0 & ST_APPLIED and dev.ao == [2048, 2048] and counter == 1 and di == 0x80
    assert (f0, f1) == (codes.adc_field(1.0, "bipolar_10v"), codes.adc_field(-1.0, "bipolar_10v"))
    r = _reply(dev, 4, MSG_ARM, encode_arm(100), 0.02)
    assert decode_arm_reply(r.payload) == (ST_ARMED | 0x20, 100)
    r = _reply(dev, 5, MSG_CYCLE, live, 0.03)
    assert codec.decode_reply(r.payload)[0] & ST_APPLIED and dev.ao == [3000, 1000] and dev.do == 1
    n_applied, n_cycles = len(bench.applied), dev.counts["cycles"]
    # the same request again (a retransmission): the cached reply, not executed twice
    again = dev.handle(Frame(5, MSG_CYCLE, live), 0.04)
    assert again == encode_frame(5, MSG_CYCLE | REPLY, r.payload)
    assert dev.counts["cycles"] == n_cycles and dev.counts["duplicates"] == 1 and len(bench.applied) == n_applied
    # the watchdog: live outputs and no request for 100 ms → safe state, latched
    dev.poll(0.04 + 0.0999)
    assert not dev.wdog_latched
    dev.poll(0.04 + 0.1001)
    assert dev.wdog_latched and dev.ao == [2048, 2048] and dev.do == 0 and bench.applied[-1] == ((2048, 2048), 0)
    r = _reply(dev, 6, MSG_CYCLE, live, 0.2)
    st1 = codec.decode_reply(r.payload)[0]
    assert st1 & ST_WDOG_LATCHED and not st1 & ST_APPLIED and dev.ao == [2048, 2048]
    _reply(dev, 7, MSG_ARM, encode_arm(100), 0.21)
    assert not dev.wdog_latched
    r = _reply(dev, 8, MSG_CYCLE, live, 0.22)
    assert codec.decode_reply(r.payload)[0] & ST_APPLIED and dev.ao == [3000, 1000]


def test_device_watchdog_idles_when_outputs_are_already_safe():
    dev = Ad512Device(_Bench([0.0] * 8))
    codec = CycleCodec(2, (0,))
    _reply(dev, 1, MSG_CONFIGURE, bytes(8), 0.0)
    _reply(dev, 2, MSG_ARM, encode_arm(50), 0.0)
    _reply(dev, 3, MSG_CYCLE, codec.encode_request([2048, 2048], 0), 0.01)
    dev.poll(1.0)
    assert not dev.wdog_latched and dev.counts["watchdog_idle_expiries"] == 1
    r = _reply(dev, 4, MSG_CYCLE, codec.encode_request([2500, 2048], 1), 1.1)
    assert codec.decode_reply(r.payload)[0] & ST_APPLIED
    dev.poll(1.1 + 0.051)
    assert dev.wdog_latched and dev.counts["watchdog_trips"] == 1


def test_device_refuses_bad_values_and_arming_with_estop_open():
    bench = _Bench([0.0] * 8)
    dev = Ad512Device(bench)
    r = _reply(dev, 1, MSG_CONFIGURE, bytes([0, 1, 2, 3, 4, 0, 0, 0]), 0.0)
    assert r.mtype == MSG_NAK and decode_nak(r.payload) == (MSG_CONFIGURE, 3, 4)  # range code 4 on AI4
    _reply(dev, 2, MSG_CONFIGURE, bytes(8), 0.0)
    r = _reply(dev, 3, MSG_CYCLE, CycleCodec(2, (0,)).encode_request([4096, 0], 0), 0.0)
    assert r.mtype == MSG_NAK and decode_nak(r.payload) == (MSG_CYCLE, 3, 0)
    r = _reply(dev, 4, 0x33, b"", 0.0)
    assert r.mtype == MSG_NAK and decode_nak(r.payload)[1] == 1
    bench.estop = True
    r = _reply(dev, 5, MSG_ARM, encode_arm(50), 0.0)
    assert r.mtype == MSG_NAK and decode_nak(r.payload)[1] == 5


# --- parameters and link timing -------------------------------------------------------------------------------


def test_params_defaults_and_one_range_for_all():
    p = Ad512Params()
    assert p.input_ranges == ("bipolar_10v",) * 8 and p.ai_channels == (0, 1, 2, 3)
    assert Ad512Params(input_ranges="unipolar_5v").range_codes == bytes([3] * 8)
    assert p.cycle_frame_bytes() == (12, 18)


@pytest.mark.parametrize(
    "fields, words",
    [
        ({"input_ranges": ["bipolar_10v"] * 7}, "one range per input"),
        ({"ai_channels": [3, 1]}, "ai_channels"),
        ({"ao_channels": [0, 2]}, "ao_channels"),
        ({"watchdog_timeout_ms": 10}, "retry budget"),
        ({"request_timeout_s": 0.0005}, "retransmitted"),
        ({"bogus": 1}, "bogus"),
        ({"link": {"kind": "usb", "baud": 9600}}, "baud"),
    ],
)
def test_params_refuse_bad_values_naming_them(fields, words):
    with pytest.raises(ValidationError, match=words):
        Ad512Params.model_validate(fields)


def test_rate_check_uses_the_link_model():
    uart = Ad512Params(link=LinkParams(baud_rate=115200))  # 30 bytes = 2.60 ms + turnaround
    assert uart.round_trip_s() == pytest.approx(30 * 10 / 115200 + 5e-5)
    uart.check_rate(250.0)
    with pytest.raises(ValueError, match="baud_rate"):
        uart.check_rate(1000.0)
    fast = Ad512Params(link=LinkParams(baud_rate=921600))
    fast.check_rate(1000.0)
    usb_fs = Ad512Params(link=LinkParams(kind="usb"))
    usb_fs.check_rate(500.0)
    with pytest.raises(ValueError, match="USB"):
        usb_fs.check_rate(1000.0)  # a reply may wait a whole 1 ms frame
    Ad512Params(link=LinkParams(kind="usb", usb_frame_s=125e-6)).check_rate(2000.0)


def test_uart_link_model_serialises_each_line():
    m = LinkModel(LinkParams(baud_rate=115200))
    byte = 10 / 115200
    assert m.request_received_s(1.0, 12) == pytest.approx(1.0 + 12 * byte)
    # a second request sent right behind the first waits for the line
    assert m.request_received_s(1.0, 12) == pytest.approx(1.0 + 24 * byte)
    assert m.reply_delivered_s(2.0, 18) == pytest.approx(2.0 + 18 * byte)
    assert m.reply_delivered_s(2.0, 18) == pytest.approx(2.0 + 36 * byte)


def test_usb_link_model_delivers_on_frame_boundaries():
    m = LinkModel(LinkParams(kind="usb", usb_frame_s=1e-3))
    rng = random.Random(1)
    for _ in range(200):
        t = rng.uniform(0.0, 100.0)
        d = m.reply_delivered_s(t, 18)
        k = d / 1e-3
        assert d >= t and d - t <= 1e-3 + 18 * 8 / 12e6 + 1e-9 and abs(k - round(k)) < 1e-6
    assert next_frame_boundary_s(0.0025, 1e-3) == pytest.approx(0.003)
    assert next_frame_boundary_s(0.003, 1e-3) == pytest.approx(0.003)
    assert math.isclose(m.round_trip_s(12, 18, worst=True) - m.round_trip_s(12, 18, worst=False), 0.5e-3)
