"""The bridge emulator as a module is met: after idle, inputs by SDO in any state, event-timer
TPDOs on a fixed grid; and the driver's link self-check at open().

Timing is never asserted as a duration of this machine: the idle test asserts the simulated-time
step the plant takes on the bus path (a design bound, with a wide margin for a loaded VM), the
event-timer test drives the emulator's timers with explicit times.
"""

from __future__ import annotations

import itertools
import json
import time

import can
import numpy as np
import pytest

from sepa.drivers.base import DriverError
from sepa.drivers.canbridge import BridgeEmulator, CanBridgeDriver, CanBridgeParams
from sepa.drivers.canbridge import cia401 as c
from sepa.drivers.canbridge.bustime import worst_case_frame_bits
from sepa.drivers.sim import SimDriver, SimParams
from sepa.robots import rig

_channels = itertools.count()


def channel() -> str:
    return f"test-canbridge-emu-{next(_channels)}-{time.monotonic_ns()}"


class StepSpy:
    """A SimDriver wrapper recording the simulated time each read/write advanced the plant by."""

    def __init__(self, sim: SimDriver):
        self._sim = sim
        self.steps: list[float] = []

    def __getattr__(self, name):
        return getattr(self._sim, name)

    def _timed(self, fn, *args):
        before = self._sim.t_s
        try:
            return fn(*args)
        finally:
            self.steps.append(self._sim.t_s - before)

    def read(self, timeout_s=0.0):
        return self._timed(self._sim.read, timeout_s)

    def write(self, units, enable, timeout_s=0.0):
        return self._timed(self._sim.write, units, enable, timeout_s)


def sdo_upload(bus: can.BusABC, node: int, index: int, sub: int, timeout_s: float = 2.0) -> int:
    bus.send(can.Message(arbitration_id=0x600 + node, is_extended_id=False, data=c.sdo_upload_request(index, sub)))
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        msg = bus.recv(0.05)
        if msg is not None and msg.arbitration_id == 0x580 + node:
            rsp = c.parse_sdo_response(msg.data)
            assert rsp.kind == "upload", rsp
            return c.decode_value(rsp.data, signed=index == c.OD_ANALOG_INPUT_16)
    pytest.fail(f"no SDO answer for {index:04X}h sub {sub}")


def test_after_idle_the_plant_never_integrates_the_whole_gap_on_the_bus_path():
    params = CanBridgeParams()
    spy = StepSpy(SimDriver(SimParams(time_base="realtime"), rig(), 500.0))
    ch = channel()
    with (
        BridgeEmulator(params, spy, interface="virtual", channel=ch) as emu,
        can.Bus(interface="virtual", channel=ch, ignore_config=True) as bus,
    ):
        time.sleep(1.5)  # the bus is silent
        spy.steps.clear()
        # what the driver's open() begins with: NMT reset communication (the outputs go to the
        # card behind the bridge), then SDO
        bus.send(can.Message(arbitration_id=0, is_extended_id=False, data=c.nmt_command(c.NMT_RESET_COMMUNICATION, 1)))
        assert sdo_upload(bus, 1, c.OD_DEVICE_TYPE, 0) == emu.od_value(c.OD_DEVICE_TYPE, 0)
        time.sleep(0.05)
        # bounded steps of ~plant_step_s (0.01 s): before, the first frame after the silence
        # integrated all 1.5 s at once (0.1–0.25 s of CPU per 8 s idle, the answers late)
        assert spy.steps and max(spy.steps) < 0.5, max(spy.steps)
        assert emu.counters["sdo"] == 1


def test_analog_inputs_are_readable_by_sdo_in_pre_operational_and_operational():
    params = CanBridgeParams()
    sim = SimDriver(SimParams(time_base="realtime"), rig(), 500.0)
    sim.open()
    expected = sim.read(0.0).volts[0] * params.input_counts_per_v  # pot 1 at the initial pose
    sim.close()
    tol = 0.1 * params.input_counts_per_v  # 0.1 V: the unpowered arm settles slowly
    ch = channel()
    with (
        BridgeEmulator(params, sim, interface="virtual", channel=ch) as emu,
        can.Bus(interface="virtual", channel=ch, ignore_config=True) as bus,
    ):
        assert emu.state == c.STATE_PRE_OPERATIONAL
        pot1 = sdo_upload(bus, 1, c.OD_ANALOG_INPUT_16, 1)
        assert abs(expected) > 1000 and abs(pot1 - expected) < tol  # not 0 before any SYNC
        bus.send(can.Message(arbitration_id=0, is_extended_id=False, data=c.nmt_command(c.NMT_START, 1)))
        deadline = time.monotonic() + 2.0
        while emu.state != c.STATE_OPERATIONAL and time.monotonic() < deadline:
            time.sleep(0.01)
        assert emu.state == c.STATE_OPERATIONAL
        assert abs(sdo_upload(bus, 1, c.OD_ANALOG_INPUT_16, 1) - expected) < tol


def test_lockstep_inputs_read_by_sdo_are_the_next_syncs_sample():
    """In lockstep an SDO read samples the current cycle; the SYNC that follows sends that same
    sample (simulated time advances with the cycle's write only)."""
    params = CanBridgeParams()
    sim = SimDriver(SimParams(), rig(), 500.0)  # lockstep
    emu = BridgeEmulator(params, sim)
    sim.open()
    emu.state = c.STATE_OPERATIONAL
    emu.od[(0x1801, 2)] = c.TT_SYNC_EVERY
    emu._sample_for_sdo()
    via_sdo = [emu.od[(c.OD_ANALOG_INPUT_16, s)] for s in range(1, 5)]
    t_sdo = sim.t_s
    assert any(via_sdo)
    emu._on_sync(0.0)  # no bus: the TPDO is packed only
    assert [emu.od[(c.OD_ANALOG_INPUT_16, s)] for s in range(1, 5)] == via_sdo
    assert sim.t_s == t_sdo
    emu._on_sync(0.0)  # a read after a read: next period
    assert sim.t_s > t_sdo


def test_event_timer_tpdos_run_on_a_fixed_grid():
    emu = BridgeEmulator(CanBridgeParams())  # bare module, not started: explicit times
    emu.state = c.STATE_OPERATIONAL
    emu.od[(0x1800, 5)] = 10  # TPDO1 (digital inputs, type 255) every 10 ms
    emu._restart_event_timers(0.0)
    assert emu._next_due(0.0) <= 0.010 + 1e-12  # the loop wakes for it
    sent = []
    emu._transmit_tpdo = lambda n, now: sent.append((n, now))
    for t in (0.0104, 0.0213, 0.0299, 0.0301, 0.0702):  # late wake-ups do not shift the grid
        emu._tpdo_event_timer(0, t)
    assert [round(t, 4) for _, t in sent] == [0.0104, 0.0213, 0.0301, 0.0702]
    assert emu._tpdo_event_next[0] == pytest.approx(0.0802)  # more than a period behind: restarted
    emu2 = BridgeEmulator(CanBridgeParams())
    emu2.state = c.STATE_OPERATIONAL
    emu2.od[(0x1800, 5)] = 10
    emu2._restart_event_timers(0.0)
    emu2._transmit_tpdo = lambda n, now: None
    for t in (0.0104, 0.0213, 0.0301):
        emu2._tpdo_event_timer(0, t)
    assert emu2._tpdo_event_next[0] == pytest.approx(0.040)  # k·10 ms, not 30.1 + 10


def _pair(driver_params: CanBridgeParams, emulator_params: CanBridgeParams, rate_hz: float):
    ch = channel()
    emu = BridgeEmulator(emulator_params, None, interface="virtual", channel=ch)
    return CanBridgeDriver(driver_params, "virtual", ch, emulator=emu, rate_hz=rate_hz)


def test_link_self_check_records_its_figures():
    drv = _pair(CanBridgeParams(), CanBridgeParams(), rate_hz=10.0)
    drv.open()
    try:
        check = drv.link_check
        json.dumps(check)
        assert check["verdict"] == "ok" and check["syncs"] == 16 and check["rate_hz"] == 10.0
        assert 0 < check["round_trip_min_s"] <= check["round_trip_p50_s"] <= check["round_trip_max_s"]
        # SYNC (0 bytes) + TPDO2 (8 bytes) at worst-case stuffing, 1 Mbit/s
        assert check["expected_wire_s"] == pytest.approx((worst_case_frame_bits(0) + worst_case_frame_bits(8)) / 1e6)
        assert check["implied_bitrate_max_bit_s"] == pytest.approx(
            (worst_case_frame_bits(0) + worst_case_frame_bits(8)) / check["round_trip_min_s"]
        )
        assert check["dead_man"] == "heartbeat consumer (1016h)"
        assert drv.stats.cycles == 0  # the check's SYNCs are not the loop's
    finally:
        drv.close()


def test_link_self_check_refuses_a_bus_slower_than_configured():
    """The module's bus runs at 20 kbit/s, the configuration believes 1 Mbit/s: SYNC + TPDO take
    ~10 ms of wire, which cannot fit 75 % of a 2 ms period."""
    drv = _pair(CanBridgeParams(), CanBridgeParams(bitrate_bit_s=20_000), rate_hz=500.0)
    with pytest.raises(DriverError) as err:
        drv.open()
    msg = err.value.message
    assert err.value.kind == "config"
    assert "500 Hz" in msg and "fastest of 16" in msg and "kbit/s" in msg
    assert "daq.canbridge.bitrate_bit_s" in msg and "loop.rate_hz" in msg and "max_round_trip_share" in msg
    assert drv.link_check["verdict"] == "refused" and drv.link_check["round_trip_min_s"] > 0.0015
    assert not drv.emulator.running


def test_link_self_check_can_be_turned_off():
    drv = _pair(CanBridgeParams(link_check_syncs=0), CanBridgeParams(bitrate_bit_s=20_000), rate_hz=500.0)
    drv.open()
    try:
        assert drv.link_check["verdict"] == "not measured"
    finally:
        drv.close()


def test_the_defaults_are_the_shipped_rig_config():
    """`sepa emulate canbridge` without --config runs these defaults: the link rig-canbridge.toml expects."""
    import tomllib
    from pathlib import Path

    shipped = tomllib.loads((Path(__file__).resolve().parents[1] / "config" / "rig-canbridge.toml").read_text())
    assert CanBridgeParams.model_validate(shipped["daq"]["canbridge"]) == CanBridgeParams()


# --- module variants of the emulator (daq.canbridge.emulator.omit_objects / fixed_mapping / node_guarding)
def _variant_pair(rate_hz=100.0, driver_fields=None, **emulator_fields):
    from sepa.drivers.canbridge.params import BridgeEmulatorParams

    timing = dict(
        bridge_heartbeat_period_ms=20,
        bridge_heartbeat_timeout_ms=400,
        daemon_heartbeat_period_ms=10,
        daemon_heartbeat_timeout_ms=100,
    )
    emu_params = CanBridgeParams(**timing, emulator=BridgeEmulatorParams(**emulator_fields))
    return _pair(CanBridgeParams(**timing, **(driver_fields or {})), emu_params, rate_hz)


def test_node_guarding_variant_zeroes_the_outputs_when_the_guard_requests_stop(tmp_path):
    drv = _variant_pair(omit_objects=(0x1016,), node_guarding=True)
    emu = drv.emulator
    drv.open()
    try:
        assert drv.dead_man == "node guarding (100Ch/100Dh)"
        assert emu.od_value(c.OD_GUARD_TIME, 0) == 10 and emu.od_value(c.OD_LIFE_TIME_FACTOR, 0) == 0
        time.sleep(0.3)  # a slow start (> the 100 ms life time) trips nothing
        assert emu.snapshot()["comm_error"] is False
        for _ in range(20):
            drv.read(0.5)
            drv.write(np.array([0.3, -0.3]), True, 0.5)
        assert emu.snapshot()["drive_enable"] is True and emu.od_value(c.OD_LIFE_TIME_FACTOR, 0) == 10
        deadline = time.monotonic() + 5.0  # the daemon stops cycling: no guard request
        while emu.snapshot()["drive_enable"] and time.monotonic() < deadline:
            time.sleep(0.01)
        snap = emu.snapshot()
        assert snap["drive_enable"] is False and snap["ao_counts"][:2] == [0, 0]
        assert snap["nmt_state"] == "pre-operational" and snap["comm_error"] is True
    finally:
        drv.close()


def test_fixed_mapping_variant_is_refused_unless_the_config_matches_it():
    drv = _variant_pair(fixed_mapping=True)  # RPDO2 maps 6411h 1…4, the config 1, 2
    with pytest.raises(DriverError, match=r"RPDO2 has a fixed mapping.*ao_subindices = \[1, 2, 3, 4\]"):
        drv.open()
    drv = _variant_pair(fixed_mapping=True, driver_fields={"ao_subindices": (1, 2, 3, 4)})
    drv.open()
    try:
        drv.read(0.5)
        drv.write(np.zeros(4), False, 0.5)
    finally:
        drv.close()


def test_a_variant_may_only_omit_optional_objects():
    from pydantic import ValidationError

    with pytest.raises(ValidationError, match=r"1017h cannot be omitted"):
        CanBridgeParams.model_validate({"emulator": {"omit_objects": [0x1017]}})


def test_node_guarding_variant_unanswered_requests_trip_the_driver():
    drv = _variant_pair(omit_objects=(0x1016,), node_guarding=True)
    drv.open()
    try:
        for _ in range(5):
            drv.read(0.5)
            drv.write(np.zeros(2), False, 0.5)
        drv.emulator.inject("stop_heartbeat")
        deadline = time.monotonic() + 5.0
        with pytest.raises(DriverError) as err:
            while time.monotonic() < deadline:
                drv.read(0.5)
                drv.write(np.zeros(2), False, 0.5)
        assert err.value.kind == "link" and "does not answer node guarding" in err.value.message
    finally:
        drv.close()
