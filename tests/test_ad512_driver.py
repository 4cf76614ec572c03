"""The AD512 host driver against the card emulator on a real pseudo-terminal (emulator in a thread).

Timing tolerances are generous (a loaded 2-core VM): assertions are on order, counts and eventual
state; the only timing assertions are lower bounds the emulator guarantees by construction.
"""

from __future__ import annotations

import math
import os
import time

import numpy as np
import pytest
import serial

from sepa.drivers.ad512 import Ad512Driver, Ad512Params, LinkParams, codes, create
from sepa.drivers.ad512.protocol import (
    MSG_CYCLE,
    MSG_NAK,
    ST_APPLIED,
    ST_WDOG_LATCHED,
    CycleCodec,
    FrameDecoder,
    decode_nak,
    encode_frame,
)
from sepa.drivers.base import DriverError
from sepa.drivers.emulators.ad512 import Ad512Emulator, read_record, send_control
from sepa.drivers.sim import SimParams

#: Fast link, timeouts far above any scheduling hiccup (retransmits only when a fault asks for them).
FAST = Ad512Params(link=LinkParams(baud_rate=921600), request_timeout_s=0.25, max_retries=3, watchdog_timeout_ms=5000)
BUDGET_S = 3.0


def variant(**fields) -> Ad512Params:
    """FAST with some fields changed, validated like a configuration."""
    return Ad512Params.model_validate({**FAST.model_dump(), **fields})


def wait_until(predicate, timeout_s: float = 10.0, what: str = "condition"):
    t_end = time.monotonic() + timeout_s
    while time.monotonic() < t_end:
        value = predicate()
        if value:
            return value
        time.sleep(0.005)
    raise AssertionError(f"timed out waiting for {what}")


@pytest.fixture
def bench(tmp_path):
    """make(params, **emulator kwargs) → (emulator, driver opened); everything stopped afterwards."""
    made = []

    def make(params: Ad512Params = FAST, open_driver: bool = True, **kw):
        link = str(tmp_path / "ad512")
        emu = Ad512Emulator(link, params, record_path=str(tmp_path / "record.jsonl"), **kw).start()
        drv = Ad512Driver(params, link)
        made.append((emu, drv))
        if open_driver:
            drv.open()
        return emu, drv

    yield make
    for emu, drv in made:
        drv.close()
        emu.stop()


def drive(drv: Ad512Driver, units, enable: bool, n: int):
    sample = None
    for _ in range(n):
        drv.write(np.array(units, dtype=float), enable, BUDGET_S)
        sample = drv.read(BUDGET_S)
    return sample


# --- open: identify, configure, arm ----------------------------------------------------------------------


def test_open_identifies_configures_and_arms(bench, tmp_path):
    params = variant(
        **{"input_ranges": ("bipolar_10v",) * 4 + ("unipolar_5v", "bipolar_5v", "unipolar_10v", "bipolar_10v")}
    )
    emu, drv = bench(params)
    assert drv.identity.n_ai == 8 and drv.identity.n_ao == 2 and drv.identity.firmware_version == "1.0.0"
    st = emu.stats()
    assert st["configured"] and st["armed"] and st["watchdog_timeout_ms"] == 5000
    assert st["ranges"] == list(params.input_ranges)
    assert st["ao"] == [2048, 2048] and not st["drive_enable"]
    # a pty has no ASYNC_LOW_LATENCY: a warning, not a failure
    assert any("low-latency" in w for w in drv.warnings)
    events = [e["event"] for e in read_record(str(tmp_path / "record.jsonl"))]
    assert events.index("configured") < events.index("armed")


def test_a_card_that_keeps_other_ranges_is_refused_by_its_configuration_checksum(bench):
    ranges = ("bipolar_10v",) * 4 + ("unipolar_5v", "bipolar_5v", "unipolar_10v", "bipolar_10v")
    # a card that ignores CONFIGURE still agrees when the configured ranges are its power-on ones
    emu, drv = bench(FAST, open_driver=False)
    emu.device.fixed_ranges = True
    drv.open()
    assert emu.stats()["armed"]
    drv.close()
    # ... and is refused when they differ: the checksum it reports is of what it really uses
    other = Ad512Driver(variant(input_ranges=ranges), emu.link_path)
    try:
        with pytest.raises(DriverError) as exc:
            other.open()
    finally:
        other.close()
    assert exc.value.kind == "config"
    assert "configuration checksum" in exc.value.message and "unipolar_5v" in exc.value.message
    st = emu.stats()
    assert not st["armed"] and st["ao"] == [2048, 2048] and not st["drive_enable"]


def test_second_open_of_the_port_is_refused_and_missing_port_is_disconnected(bench, tmp_path):
    emu, drv = bench()
    other = Ad512Driver(FAST, emu.link_path)
    with pytest.raises(DriverError) as exc:
        other.open()
    assert exc.value.kind == "link" and "in use" in exc.value.message
    with pytest.raises(DriverError) as exc:
        Ad512Driver(FAST, str(tmp_path / "no-such-port")).open()
    assert exc.value.kind == "disconnected"
    drive(drv, [0.0, 0.0], False, 2)  # the first driver is unaffected


def test_factory_reads_daq_port_and_section_and_refuses_an_unsustainable_rate(tmp_path):
    daq = {"port": str(tmp_path / "p"), "ad512": {"link": {"baud_rate": 921600}}}
    drv = create(daq, None, None, 1000.0)
    assert isinstance(drv, Ad512Driver) and drv.port == daq["port"] and drv.params.link.baud_rate == 921600
    with pytest.raises(DriverError) as exc:
        create({"port": "/dev/ttyUSB0", "ad512": {"link": {"baud_rate": 115200}}}, None, None, 1000.0)
    assert exc.value.kind == "config" and "283 Hz" in exc.value.message
    with pytest.raises(DriverError) as exc:
        create({"ad512": {}}, None, None, 100.0)
    assert exc.value.kind == "config" and "daq.port" in exc.value.message
    with pytest.raises(DriverError, match="daq.ad512.max_retries"):
        create({"port": "/dev/x", "ad512": {"max_retries": -1}}, None, None, 100.0)


# --- the cycle -------------------------------------------------------------------------------------------------


def test_cycle_latches_codes_and_reads_the_simulated_arm(bench):
    emu, drv = bench()
    sim = emu.backplane.sim
    s0 = drv.read(BUDGET_S)
    # arm at rest at the initial angles: the pots read wrap(q − centre)/gain (rig defaults)
    sp = SimParams()
    for j, ch in enumerate((0, 1)):
        expect = (sim.true_q[j] - sp.sensors.pot_center_rad[j]) / sp.sensors.pot_rad_per_v[j]
        assert s0.volts[ch] == pytest.approx(expect, abs=0.03)
    assert all(math.isnan(v) for v in s0.volts[4:])  # not sampled
    assert s0.estop_open is False and s0.digital_in & 0x80

    # the volts are the exact decode of the codes the card sent
    fields = emu.device.last_fields
    assert [s0.volts[ch] for ch in range(4)] == [codes.adc_volts(f, "bipolar_10v") for f in fields]

    # outputs: written, then latched by the next read together with drive enable
    drv.write(np.array([0.3, -0.1]), True, BUDGET_S)
    assert emu.stats()["ao"] == [2048, 2048]  # write() alone does not send
    s1 = drv.read(BUDGET_S)
    assert s1.sample_counter == s0.sample_counter + 1
    st = emu.stats()
    assert st["ao"] == [codes.dac_code(3.0), codes.dac_code(-1.0)] == [2662, 1843] and st["drive_enable"]
    assert sim.actuator.dac_codes == (2662, 1843) and sim.actuator.drive_enable

    # keep driving motor 1 alone (+0.55 N·m, well above friction): link 1 turns positive. Stop once
    # pot 1 has moved 0.5 V (0.15 rad, far from the pot's wrap at ±π), whatever the machine's speed
    t_end = time.monotonic() + 5.0
    s = s1
    while s.volts[0] < s0.volts[0] + 0.5 and time.monotonic() < t_end:
        s = drive(drv, [0.2, 0.0], True, 1)
    assert s.volts[0] >= s0.volts[0] + 0.5  # pot 1 moved up
    assert s.volts[2] > 0.0 and sim.true_qd[0] > 0  # tach 1 (≈ 0.2 V, 7σ of its noise) positive, as the plant
    assert drv.stats.cycles >= 3


class FixedVolts:
    """A test bench wired to the card: fixed input voltages; records the outputs."""

    def __init__(self, volts):
        self.volts = list(volts)
        self.applied = []

    def apply_outputs(self, ao, do):
        self.applied.append((tuple(ao), do))

    def sample_volts(self):
        return list(self.volts)

    def digital_inputs(self):
        return 0x80

    def set_estop(self, open_):
        pass


def test_input_ranges_end_to_end_twos_complement_and_plain_binary(bench):
    ranges = (
        "bipolar_10v",
        "bipolar_10v",
        "bipolar_10v",
        "bipolar_5v",
        "unipolar_5v",
        "unipolar_10v",
        "bipolar_5v",
        "unipolar_5v",
    )
    volts = [3.3, -7.2, -10.7, -2.5, 2.5, 9.99, 6.0, -1.0]
    params = variant(**{"input_ranges": ranges, "ai_channels": tuple(range(8))})
    emu, drv = bench(params, backplane=FixedVolts(volts))
    s = drv.read(BUDGET_S)
    lsb10, lsb5 = 20 / 4096, 10 / 4096
    expect = [
        round(3.3 / lsb10) * lsb10,
        round(-7.2 / lsb10) * lsb10,
        -2048 * lsb10,  # clipped at −10 V
        -1024 * lsb5,
        2048 * (5 / 4096),
        round(9.99 / (10 / 4096)) * (10 / 4096),
        2047 * lsb5,  # clipped at +5 V
        0.0,
    ]  # unipolar floor
    assert s.volts.tolist() == pytest.approx(expect, abs=1e-12)


def test_write_clamps_and_refuses_a_wrong_output_count(bench):
    emu, drv = bench()
    drive(drv, [5.0, float("nan")], True, 1)
    assert emu.stats()["ao"] == [4095, 2048]
    drive(drv, [-float("inf"), 1.0], True, 1)
    assert emu.stats()["ao"] == [0, 4095]
    with pytest.raises(DriverError) as exc:
        drv.write(np.zeros(3), True, BUDGET_S)
    assert exc.value.kind == "config"


def test_drive_enable_drop_is_sent_at_once_and_safe_zeroes_everything(bench):
    emu, drv = bench()
    drive(drv, [0.2, 0.2], True, 2)
    assert emu.stats()["drive_enable"]
    drv.write(np.array([0.0, 0.0]), False, BUDGET_S)  # no read(): sent by write itself
    st = emu.stats()
    assert not st["drive_enable"] and st["ao"] == [2048, 2048]
    drive(drv, [-0.4, 0.1], True, 2)
    drv.safe()
    st = emu.stats()
    assert st["ao"] == [2048, 2048] and st["do"] == 0
    drv.close()
    st = emu.stats()
    assert not st["armed"] and st["ao"] == [2048, 2048]
    drv.safe()  # closed: still never raises


def test_round_trip_is_never_faster_than_the_modelled_wire(bench):
    params = Ad512Params(
        link=LinkParams(baud_rate=115200), request_timeout_s=0.25, max_retries=3, watchdog_timeout_ms=5000
    )
    emu, drv = bench(params)
    drive(drv, [0.0, 0.0], False, 20)
    drv.refresh_stats()
    wire = 30 * 10 / 115200  # 12-byte request + 18-byte reply, 8N1
    assert drv.stats.extra["round_trip_s_p50"] >= wire
    assert drv.stats.round_trip_s_last >= wire
    assert drv.stats.extra["round_trip_s_p99"] >= drv.stats.extra["round_trip_s_p50"] > 0


# --- link faults -----------------------------------------------------------------------------------------------


def test_dropped_reply_is_retransmitted_and_not_executed_twice(bench):
    emu, drv = bench()
    s0 = drive(drv, [0.1, 0.1], True, 1)
    cycles0 = emu.device.counts["cycles"]
    emu.inject("drop", direction="reply")
    s1 = drive(drv, [0.2, 0.2], True, 1)
    assert s1.sample_counter == s0.sample_counter + 1
    assert drv.stats.retransmits >= 1
    assert emu.device.counts["cycles"] == cycles0 + 1 and emu.stats()["duplicates"] >= 1
    assert emu.stats()["dropped_replies"] == 1


def test_dropped_request_is_retransmitted(bench):
    emu, drv = bench()
    s0 = drv.read(BUDGET_S)
    emu.inject("drop", direction="request")
    s1 = drv.read(BUDGET_S)
    assert s1.sample_counter == s0.sample_counter + 1
    assert drv.stats.retransmits >= 1 and drv.stats.extra["reply_timeouts"] >= 1
    assert emu.stats()["dropped_requests"] == 1


def test_corrupted_reply_counts_a_crc_error_and_is_retransmitted(bench):
    emu, drv = bench()
    s0 = drv.read(BUDGET_S)
    emu.inject("corrupt", direction="reply")
    s1 = drv.read(BUDGET_S)
    assert s1.sample_counter == s0.sample_counter + 1
    assert drv.stats.crc_errors >= 1 and drv.stats.retransmits >= 1
    assert emu.stats()["duplicates"] >= 1


def test_corrupted_request_is_dropped_by_the_card_and_retransmitted(bench):
    emu, drv = bench()
    drv.read(BUDGET_S)
    emu.inject("corrupt", direction="request")
    drv.read(BUDGET_S)
    assert emu.stats()["rx_crc_errors"] >= 1 and drv.stats.retransmits >= 1


def test_garbage_before_a_reply_is_skipped(bench):
    emu, drv = bench()
    s0 = drv.read(BUDGET_S)
    emu.inject("garbage", n_bytes=300)
    s1 = drv.read(BUDGET_S)
    assert s1.sample_counter > s0.sample_counter
    drv.refresh_stats()
    assert drv.stats.extra["resyncs"] >= 1 and drv.stats.extra["discarded_bytes"] >= 1


def test_delay_beyond_the_timeout_is_a_timeout_and_the_link_recovers(bench):
    params = variant(**{"request_timeout_s": 0.1, "max_retries": 2})
    emu, drv = bench(params)
    drv.read(BUDGET_S)
    emu.inject("delay", delay_s=6.0, count=0)
    t0 = time.monotonic()
    with pytest.raises(DriverError) as exc:
        drv.read(1.0)
    assert exc.value.kind == "timeout"
    assert time.monotonic() - t0 < 5.0  # bounded by the retries (0.3 s), not by the reply
    assert drv.stats.timeouts == 1 and drv.stats.retransmits == 2
    emu.inject("clear")
    s = drv.read(BUDGET_S)  # late replies of the old request are ignored
    assert s.sample_counter > 0


def test_stale_sample_counter_is_a_device_error(bench):
    emu, drv = bench()
    drv.read(BUDGET_S)
    emu.inject("stale")
    with pytest.raises(DriverError) as exc:
        drv.read(BUDGET_S)
    assert exc.value.kind == "device" and "stale" in exc.value.message
    drv.read(BUDGET_S)  # the next fresh sample is accepted


def test_disconnect_is_reported_and_the_card_can_be_reopened(bench):
    emu, drv = bench()
    drive(drv, [0.2, 0.0], True, 2)
    emu.inject("disconnect")
    with pytest.raises(DriverError) as exc:
        drive(drv, [0.2, 0.0], True, 1)
    assert exc.value.kind == "disconnected"
    with pytest.raises(DriverError) as exc:
        drv.read(BUDGET_S)
    assert exc.value.kind == "disconnected"
    drv.safe()
    drv.close()
    emu.inject("reconnect", reset_device=True)
    again = Ad512Driver(FAST, emu.link_path)
    again.open()
    try:
        drive(again, [0.1, 0.1], True, 2)
        assert emu.stats()["ao"] == [codes.dac_code(1.0)] * 2
    finally:
        again.close()


def test_estop_open_is_reported_in_the_sample_and_latches(bench):
    emu, drv = bench()
    drive(drv, [0.2, 0.2], True, 2)
    emu.inject("estop_open")
    st = emu.stats()
    assert st["estop_open"] and st["ao"] == [2048, 2048] and not st["drive_enable"]  # the card acted alone
    s = drive(drv, [0.2, 0.2], True, 1)
    assert s.estop_open is True and emu.stats()["ao"] == [2048, 2048]
    with pytest.raises(DriverError) as exc:
        drv.rearm()  # refused while the chain is open
    assert exc.value.kind == "estop"
    emu.inject("estop_close")
    with pytest.raises(DriverError) as exc:
        drive(drv, [0.2, 0.2], True, 1)  # closed again, but latched until re-armed
    assert exc.value.kind == "estop"
    assert emu.stats()["ao"] == [2048, 2048]
    drv.rearm()
    s = drive(drv, [0.2, 0.2], True, 2)
    assert s.estop_open is False and emu.stats()["drive_enable"]


# --- the card's watchdog -------------------------------------------------------------------------------------------


def test_watchdog_zeroes_outputs_when_cycles_stop_and_stays_latched(bench, tmp_path):
    params = variant(**{"request_timeout_s": 0.1, "max_retries": 2, "watchdog_timeout_ms": 400})
    emu, drv = bench(params)
    drive(drv, [0.25, -0.25], True, 5)
    assert emu.stats()["drive_enable"]
    wd = wait_until(lambda: emu.watchdog_events, what="the watchdog")[0]  # host stops cycling
    assert wd["t_real_s"] - wd["last_request_t_s"] >= 0.4 - 1e-6  # never early
    last_out = emu.outputs_history[-1]
    assert last_out[1] == (2048, 2048) and last_out[2] == 0 and last_out[3] == "watchdog"
    assert emu.backplane.sim.actuator.drive_enable is False
    with pytest.raises(DriverError) as exc:
        drive(drv, [0.25, -0.25], True, 1)
    assert exc.value.kind == "device" and "watchdog" in exc.value.message
    assert emu.stats()["wdog_latched"] and emu.stats()["ao"] == [2048, 2048]  # cycles do not un-latch it
    drv.rearm()
    drive(drv, [0.25, -0.25], True, 2)
    assert not emu.stats()["wdog_latched"] and emu.stats()["drive_enable"]
    rec = read_record(str(tmp_path / "record.jsonl"))
    i = next(k for k, e in enumerate(rec) if e["event"] == "watchdog")
    assert rec[i + 1]["event"] == "outputs" and rec[i + 1]["cause"] == "watchdog"
    assert rec[i + 1]["ao"] == [2048, 2048] and rec[i + 1]["drive_enable"] is False


def test_watchdog_does_not_trip_while_outputs_are_already_safe(bench):
    params = variant(**{"request_timeout_s": 0.1, "max_retries": 1, "watchdog_timeout_ms": 400})
    emu, drv = bench(params)
    drv.read(BUDGET_S)  # safe outputs only, then a long pause
    wait_until(lambda: emu.device.counts["watchdog_idle_expiries"] >= 1, what="an idle expiry")
    s = drive(drv, [0.1, 0.1], True, 2)
    assert s is not None and emu.stats()["drive_enable"] and not emu.stats()["wdog_latched"]


def test_retransmitted_cycle_bytes_are_not_applied_twice_and_latch_holds(bench):
    """Raw frames on the port: the exact duplicate gets the cached reply; a latched card ignores outputs."""
    params = variant(**{"request_timeout_s": 0.1, "max_retries": 2, "watchdog_timeout_ms": 300})
    emu, drv = bench(params)
    drive(drv, [0.3, 0.3], True, 2)
    drv.link.close()  # release the port; the host "dies"
    wait_until(lambda: emu.watchdog_events, what="the watchdog")
    port = serial.Serial(emu.link_path, timeout=0, exclusive=True)
    dec = FrameDecoder()

    def exchange(frame_bytes):
        os.write(port.fileno(), frame_bytes)
        return wait_until(lambda: dec.feed(port.read(256)), what="a reply")[0]

    codec = CycleCodec(2, (0,))
    live = encode_frame(200, MSG_CYCLE, codec.encode_request([3000, 1000], 1))
    r1 = exchange(live)
    status = codec.decode_reply(r1.payload)[0]
    assert status & ST_WDOG_LATCHED and not status & ST_APPLIED and emu.stats()["ao"] == [2048, 2048]
    cycles = emu.device.counts["cycles"]
    r2 = exchange(live)  # the same bytes again: a retransmission
    assert r2 == r1 and emu.device.counts["cycles"] == cycles and emu.device.counts["duplicates"] >= 1
    bad = exchange(encode_frame(201, MSG_CYCLE, codec.encode_request([5000, 1000], 1)))
    assert bad.mtype == MSG_NAK and decode_nak(bad.payload)[:2] == (MSG_CYCLE, 3)
    port.close()


# --- the control channel -------------------------------------------------------------------------------------------


def test_fault_socket_accepts_json_lines(bench, tmp_path):
    sock = str(tmp_path / "ctl.sock")
    emu, drv = bench(fault_socket=sock)
    drv.read(BUDGET_S)
    answer = send_control(sock, {"cmd": "inject", "kind": "drop", "direction": "reply"})
    assert answer["ok"] and answer["fault"]["kind"] == "drop"
    drv.read(BUDGET_S)
    assert drv.stats.retransmits >= 1
    stats = send_control(sock, {"cmd": "stats"})["stats"]
    assert stats["dropped_replies"] == 1 and stats["cycles"] >= 2
    bad = send_control(sock, {"cmd": "inject", "kind": "melt"})
    assert not bad["ok"] and "melt" in bad["error"]
    rec = read_record(str(tmp_path / "record.jsonl"))
    assert any(e["event"] == "fault" and e.get("kind") == "drop" for e in rec)


# --- the emulator's configuration ---------------------------------------------------------------------------------


def test_emulator_config_takes_its_sections_and_names_bad_keys(tmp_path):
    from sepa.cli.emulate import load_emulator_config
    from sepa.errors import UsageError

    cfg = tmp_path / "c.toml"
    cfg.write_text(
        'schema_version = 1\n[daq]\nbackend = "ad512"\nport = "/tmp/x"\n[daq.ad512.link]\nkind = "usb"\n'
        '[loop]\nrate_hz = 500.0\n[sim]\nseed = 7\n'
    )
    params, sim, robot = load_emulator_config(str(cfg), ["daq.ad512.watchdog_timeout_ms=80"])
    assert params.link.kind == "usb" and params.watchdog_timeout_ms == 80 and sim.seed == 7 and robot.kind == "rig"
    cfg.write_text('schema_version = 1\n[daq.ad512]\nwatchdog_ms = 80\n')
    with pytest.raises(UsageError, match=r"daq\.ad512\.watchdog_ms: unknown key"):
        load_emulator_config(str(cfg), [])
    with pytest.raises(UsageError, match=r"sim\.seed"):
        load_emulator_config(None, ["sim.seed=banana"])


def test_emulator_refuses_a_robot_with_more_motors_than_the_card_has_outputs(tmp_path):
    from sepa.robots import sepa

    with pytest.raises(ValueError, match="3 motors"):
        Ad512Emulator(str(tmp_path / "p"), FAST, robot=sepa("redundant"))
    assert not os.path.lexists(tmp_path / "p")
