"""docs/ad512-protocol.md stays true: its hex dumps and figures are recomputed from the code."""

from __future__ import annotations

import re
from pathlib import Path

import pytest

from sepa.drivers.ad512.codes import adc_field, dac_code
from sepa.drivers.ad512.params import Ad512Params, LinkParams
from sepa.drivers.ad512.protocol import (
    ERR_BAD_VALUE,
    MSG_ARM,
    MSG_CONFIGURE,
    MSG_CYCLE,
    MSG_IDENTIFY,
    MSG_NAK,
    REPLY,
    ST_APPLIED,
    ST_ARMED,
    ST_CONFIGURED,
    ST_WDOG_LATCHED,
    CycleCodec,
    Frame,
    Identity,
    config_checksum,
    crc16_ccitt_false,
    encode_arm,
    encode_arm_reply,
    encode_configure_reply,
    encode_cycle_reply,
    encode_frame,
    encode_nak,
)
from sepa.drivers.emulators.ad512_device import FIRMWARE_VERSION, SERIAL_NUMBER, Ad512Device

DOC = (Path(__file__).resolve().parents[1] / "docs" / "ad512-protocol.md").read_text(encoding="utf-8")


def documented(label: str) -> bytes:
    m = re.search(rf"^{re.escape(label)}:\s+((?:[0-9A-F]{{2}} ?)+)$", DOC, re.MULTILINE)
    assert m, f"no '{label}:' hex dump in the document"
    return bytes.fromhex(m.group(1))


def test_hex_dumps_match_the_code():
    cs = config_checksum(bytes(8))
    fields = [adc_field(-2.647, "bipolar_10v")] * 2 + [
        adc_field(0.0, "bipolar_10v"),
        adc_field(-20 / 4096, "bipolar_10v"),
    ]
    codec = CycleCodec(2, (0, 1, 2, 3))
    expect = {
        "identify request": encode_frame(1, MSG_IDENTIFY),
        "identify reply": encode_frame(
            1, MSG_IDENTIFY | REPLY, Identity(1, FIRMWARE_VERSION, 8, 2, 8, 8, 12, 12, cs, SERIAL_NUMBER).encode()
        ),
        "configure request": encode_frame(2, MSG_CONFIGURE, bytes(8)),
        "configure reply": encode_frame(2, MSG_CONFIGURE | REPLY, encode_configure_reply(ST_CONFIGURED, cs)),
        "arm request": encode_frame(3, MSG_ARM, encode_arm(50)),
        "arm reply": encode_frame(3, MSG_ARM | REPLY, encode_arm_reply(ST_ARMED | ST_CONFIGURED, 50)),
        "cycle request": encode_frame(4, MSG_CYCLE, codec.encode_request([dac_code(3.0), dac_code(-1.0)], 0x01)),
        "cycle reply": encode_frame(
            4, MSG_CYCLE | REPLY, encode_cycle_reply(ST_APPLIED | ST_ARMED | ST_CONFIGURED, 0x80, 1, fields)
        ),
        "latched cycle reply": encode_frame(
            9, MSG_CYCLE | REPLY, encode_cycle_reply(ST_ARMED | ST_WDOG_LATCHED | ST_CONFIGURED, 0x80, 6, fields)
        ),
        "nak": encode_frame(5, MSG_NAK, encode_nak(MSG_CYCLE, ERR_BAD_VALUE, 0)),
    }
    for label, frame in expect.items():
        assert documented(label) == frame, label
    assert f"0x{cs:04X}" in DOC and "0x29B1" in DOC and f"0x{crc16_ccitt_false(b'123456789'):04X}" == "0x29B1"


def test_the_documented_session_is_what_the_device_answers():
    class Wire:
        def apply_outputs(self, ao, do):
            pass

        def sample_volts(self):
            return [-2.647, -2.647, 0.0, -20 / 4096, 0, 0, 0, 0]

        def digital_inputs(self):
            return 0x80

    dev = Ad512Device(Wire())
    for req, rep in (
        ("identify request", "identify reply"),
        ("configure request", "configure reply"),
        ("arm request", "arm reply"),
        ("cycle request", "cycle reply"),
    ):
        raw = documented(req)
        assert dev.handle(Frame(raw[2], raw[3], raw[4:-2]), 1.0) == documented(rep), req


@pytest.mark.parametrize(
    "link, rate",
    [
        ({"baud_rate": 115200}, 283),
        ({"kind": "usb"}, 701),
        ({"baud_rate": 921600}, 1997),
        ({"kind": "usb", "usb_frame_s": 125e-6}, 3846),
    ],
)
def test_documented_rate_limits(link, rate):
    assert round(Ad512Params(link=LinkParams(**link)).max_rate_hz()) == rate
    assert f"{rate} Hz" in DOC
