"""The host driver against the bridge emulator in this process (python-can virtual bus).

Timing is never asserted: waits are bounded loops with generous budgets, assertions are about
states, values and ordering.
"""

from __future__ import annotations

import itertools
import math
import time

import can
import numpy as np
import pytest

from sepa.drivers.base import DriverError
from sepa.drivers.canbridge import BridgeEmulator, CanBridgeDriver, CanBridgeParams, create, read_record
from sepa.drivers.canbridge import cia401 as c
from sepa.drivers.canbridge.params import BridgeEmulatorParams
from sepa.drivers.sim import SimDriver, SimParams
from sepa.robots import rig

RATE_HZ = 1000.0
READ_TIMEOUT_S = 0.2  # generous: the emulator shares a loaded 2-core VM
_channels = itertools.count()


def channel() -> str:
    return f"test-canbridge-{next(_channels)}-{time.monotonic_ns()}"


def fast_params(**fields) -> CanBridgeParams:
    # heartbeat timeouts well above this VM's occasional stalls (tens of ms): a loss is only ever
    # what a test provokes by stopping a heartbeat, never a scheduling hiccup between cycles
    base = dict(
        bridge_heartbeat_period_ms=20,
        bridge_heartbeat_timeout_ms=400,
        daemon_heartbeat_period_ms=10,
        daemon_heartbeat_timeout_ms=300,
    )
    base.update(fields)
    return CanBridgeParams(**base)


def cycle(driver, units=(0.0, 0.0), enable=False):
    s = driver.read(READ_TIMEOUT_S)
    driver.write(np.asarray(units, dtype=float), enable, READ_TIMEOUT_S)
    return s


def cycle_until_error(driver, budget_s=10.0, units=(0.0, 0.0), enable=False) -> DriverError:
    deadline = time.monotonic() + budget_s
    while time.monotonic() < deadline:
        try:
            cycle(driver, units, enable)
        except DriverError as exc:
            return exc
    pytest.fail(f"no DriverError within {budget_s} s")


def wait_for(predicate, budget_s=10.0, step_s=0.005):
    deadline = time.monotonic() + budget_s
    while time.monotonic() < deadline:
        if predicate():
            return True
        time.sleep(step_s)
    return False


@pytest.fixture
def bare():
    """A driver and a bare emulated module (no sim behind it: inputs set by the test)."""
    made = []

    def make(params=None, **emu_kw):
        params = params or fast_params()
        ch = channel()
        emu = BridgeEmulator(params, None, channel=ch, **emu_kw)
        drv = CanBridgeDriver(params, "virtual", ch, emulator=emu)
        made.append(drv)
        return drv, emu

    yield make
    for drv in made:
        drv.close()


# --- start-up configuration -------------------------------------------------------------------------
def test_open_configures_a_synchronous_tpdo_and_the_heartbeat_consumer(bare, tmp_path):
    record = tmp_path / "bridge.jsonl"
    drv, emu = bare(record_path=record)
    assert emu.od_value(0x1801, 2) == c.TT_EVENT_PROFILE  # CiA 401 default: event-driven
    drv.open()
    od = emu.od_value
    assert od(0x1801, 2) == 1  # synchronous, every SYNC
    assert od(0x1801, 1) == 0x4000_0281  # TPDO2 valid on 0x281
    assert [od(0x1A01, s) for s in range(0, 5)] == [4, 0x64010110, 0x64010210, 0x64010310, 0x64010410]
    assert od(0x1800, 1) & c.PDO_COB_INVALID and od(0x1802, 1) & c.PDO_COB_INVALID  # unused TPDOs off
    assert [od(0x1601, s) for s in range(0, 3)] == [2, 0x64110110, 0x64110210]
    assert od(0x1600, 1) == 0x62000108
    assert od(0x1016, 1) == (127 << 16) | drv.params.daemon_heartbeat_timeout_ms  # consumer: node 127
    assert od(0x1017, 0) == 20
    assert od(0x1029, 1) == 0 and od(0x6206, 1) == 0xFF and od(0x6207, 1) == 0
    assert emu.snapshot()["nmt_state"] == "operational"
    assert drv.stats.extra["sdo_transfers"] > 30
    drv.close()
    assert od(0x1016, 1) == 0  # close() disarmed the consumer
    assert emu.state == c.STATE_PRE_OPERATIONAL
    events = read_record(record)
    names = [(e["event"], e.get("cause"), e.get("to")) for e in events]
    i_reset = names.index(("boot", "NMT reset communication", None))
    i_first_sdo = next(i for i, e in enumerate(events) if e["event"] == "sdo_download")
    i_start = names.index(("nmt", "NMT start", "operational"))
    assert i_reset < i_first_sdo < i_start
    # read first, write what differs: the CiA 401 default TPDO2 mapping (6401h 1…4 on 0x281) is
    # kept; only its transmission type (255, event-driven) is changed; RPDO1 is left alone; RPDO2
    # (four outputs by default, two configured) is remapped the CiA 301 way
    downloads = [(e["index"], e["sub"], e["value"]) for e in events if e["event"] == "sdo_download"]
    assert [d for d in downloads if d[0] == "1801h" or d[0] == "1A01h"] == [("1801h", 2, 1)]
    assert not [d for d in downloads if d[0] in ("1400h", "1600h")]
    assert [d for d in downloads if d[0] in ("1401h", "1601h")] == [
        ("1401h", 1, 0x8000_0301),
        ("1601h", 0, 0),
        ("1601h", 1, 0x64110110),
        ("1601h", 2, 0x64110210),
        ("1601h", 0, 2),
        ("1401h", 1, 0x301),
    ]


def test_a_bridge_that_does_not_take_the_configuration_is_refused(bare):
    class KeepsEventDriven(BridgeEmulator):
        """Firmware that acknowledges 1801h sub 2 but keeps the inputs event-driven."""

        def _after_write(self, index, sub, now):
            if (index, sub) == (0x1801, 2):
                self.od[(index, sub)] = c.TT_EVENT_PROFILE
            super()._after_write(index, sub, now)

    params = fast_params()
    ch = channel()
    drv = CanBridgeDriver(params, "virtual", ch, emulator=KeepsEventDriven(params, None, channel=ch))
    with pytest.raises(DriverError) as err:
        drv.open()
    assert err.value.kind == "config"
    assert "1801h sub 2" in err.value.message and "reads back 255" in err.value.message
    assert drv.emulator.running is False  # open() cleaned up


def test_not_a_cia401_module_is_refused(bare):
    drv, emu = bare()
    emu.od.entries[(0x1000, 0)].default = emu.od.entries[(0x1000, 0)].value = 0x0002_0192  # a CiA 402 drive
    with pytest.raises(DriverError, match="not a CiA 401 module") as err:
        drv.open()
    assert err.value.kind == "config"


def test_a_mapping_the_bridge_refuses_names_the_object(bare):
    params = fast_params(ao_subindices=(1, 2, 3), emulator=BridgeEmulatorParams(analog_outputs=2))
    drv, _ = bare(params)
    with pytest.raises(DriverError) as err:
        drv.open()
    assert err.value.kind == "config"
    assert "1601h sub 3" in err.value.message and "0x06040041" in err.value.message


def test_no_bridge_on_the_bus_times_out_at_boot():
    drv = CanBridgeDriver(fast_params(boot_timeout_s=0.2), "virtual", channel())
    with pytest.raises(DriverError) as err:
        drv.open()
    assert err.value.kind == "timeout" and "did not boot up" in err.value.message


def test_unknown_interface_is_disconnected():
    drv = CanBridgeDriver(fast_params(), "no-such-interface", "x")
    with pytest.raises(DriverError) as err:
        drv.open()
    assert err.value.kind == "disconnected" and "no-such-interface" in err.value.message


# --- the cycle ------------------------------------------------------------------------------------------
def test_inputs_are_scaled_and_ordered_by_the_channel_map(bare):
    params = fast_params(ai_subindices=(3, 1, 8, 2, 5, 4, 7, 6))  # eight inputs: TPDO2 and TPDO3
    drv, emu = bare(params)
    inputs = [1.0, -2.5, 3.3, 9.99, -10.0, 0.0, 0.123, -7.75]
    emu.set_analog_inputs(inputs)
    drv.open()
    s = cycle(drv)
    assert drv.n_analog_inputs == 8 and len(s.volts) == 8
    for i, sub in enumerate(params.ai_subindices):
        assert s.volts[i] == pytest.approx(inputs[sub - 1], abs=0.5 / c.DEFAULT_COUNTS_PER_V + 1e-9)
    assert emu.od_value(0x1802, 2) == 1 and emu.od_value(0x1A02, 0) == 4
    s2 = cycle(drv)
    assert s2.sample_counter == s.sample_counter + 1


def test_outputs_are_scaled_clamped_and_drive_enable_is_its_bit(bare):
    params = fast_params(drive_enable_bit=3, output_counts_per_v=3000.0)
    drv, emu = bare(params)
    drv.open()
    cycle(drv, (0.5, -0.25), True)
    assert wait_for(lambda: emu.snapshot()["ao_counts"][:2] == [15000, -7500])
    assert emu.snapshot()["digital_out"] == 0b1000 and emu.snapshot()["drive_enable"] is True
    cycle(drv, (2.0, math.nan), True)
    assert wait_for(lambda: emu.snapshot()["ao_counts"][:2] == [30000, 0])
    cycle(drv, (0.3, 0.3), False)
    assert wait_for(lambda: emu.snapshot()["digital_out"] == 0)
    with pytest.raises(DriverError) as err:
        drv.write(np.zeros(3), False, READ_TIMEOUT_S)
    assert err.value.kind == "config"
    drv.safe()
    assert wait_for(lambda: emu.snapshot()["ao_counts"][:2] == [0, 0] and not emu.snapshot()["drive_enable"])


def test_cycles_follow_the_simulated_arm(tmp_path):
    """Through CAN the inputs equal a directly driven SimDriver's (same seed) within a count."""
    params = fast_params()
    sim_params = SimParams()  # lockstep, seeded noise, quantised card
    drv = create(params, sim_params, rig(), RATE_HZ, interface="virtual", channel=channel(), emulate_bridge=True)
    ref = SimDriver(sim_params, rig(), RATE_HZ)
    ref.open()
    k = params.output_counts_per_v * 10.0
    drv.open()
    try:
        first = None
        for n in range(150):
            s = drv.read(READ_TIMEOUT_S)
            r = ref.read()
            first = first if first is not None else r.volts.copy()
            assert np.allclose(s.volts, r.volts[:4], atol=0.5 / params.input_counts_per_v + 1e-9), f"cycle {n}"
            units = np.array([0.25 * math.sin(n / 20.0), -0.2 * math.cos(n / 30.0)])
            drv.write(units, True, READ_TIMEOUT_S)
            # the bridge applies INTEGER16 counts: give the reference the same command
            ref.write(np.array([c.volts_to_counts(u, k) / k for u in units]), True)
        assert np.max(np.abs(r.volts[:2] - first[:2])) > 0.05  # the arm moved: the comparison means something
        assert drv.stats.cycles == 150 and drv.stats.timeouts == 0
        ex = drv.link_stats()
        assert 0.0 < ex["rtt_p50_s"] <= ex["rtt_p99_s"] <= ex["rtt_max_s"]
        assert drv.stats.round_trip_s_last > 0.0
        # bus-time accounting: at least the unstuffed bits of SYNC + TPDO + both RPDOs per cycle
        assert drv.emulator.counters["bus_bits"] >= 150 * (47 + 111 + 79 + 55)
    finally:
        drv.close()
        ref.close()


def test_realtime_emulated_bridge_reads_the_arm_at_rest():
    """The `sepa run` set-up (daq.emulate_bridge, realtime sim): the arm at rest reads its initial angles."""
    sim_params = SimParams(time_base="realtime", initial_q_rad=(1.2, 2.0))
    drv = create(CanBridgeParams(), sim_params, rig(), RATE_HZ, channel=channel(), emulate_bridge=True)
    drv.open()
    try:
        volts = np.mean([cycle(drv).volts for _ in range(50)], axis=0)
    finally:
        drv.close()
    gain, center = sim_params.sensors.pot_rad_per_v, sim_params.sensors.pot_center_rad
    q = [center[j] + gain[j] * volts[j] for j in range(2)]
    assert q == pytest.approx([1.2, 2.0], abs=0.01)
    assert np.abs(volts[2:4]).max() < 0.1  # tachometers: standstill


def test_factory_refuses_a_rate_the_bus_cannot_carry():
    with pytest.raises(DriverError, match="max_bus_load") as err:
        create(CanBridgeParams(), SimParams(), rig(), 5000.0)
    assert err.value.kind == "config"
    with pytest.raises(DriverError, match="emulate_bridge needs daq.interface = 'virtual'"):
        create(
            CanBridgeParams(),
            SimParams(),
            rig(),
            RATE_HZ,
            interface="sepa-socket",
            channel="/tmp/x",
            emulate_bridge=True,
        )
    ok = create(CanBridgeParams(bitrate_bit_s=1_000_000), SimParams(), rig(), 1000.0)
    assert ok.name == "canbridge" and ok.emulator is None and ok.n_analog_outputs == 2


# --- faults ------------------------------------------------------------------------------------------------
def test_lost_bridge_heartbeat_is_a_link_error_and_latches(bare):
    drv, emu = bare()
    drv.open()
    for _ in range(20):
        cycle(drv)
    emu.inject("stop_heartbeat")
    err = cycle_until_error(drv)
    assert err.kind == "link" and "heartbeat lost" in err.message
    emu.clear_faults()
    time.sleep(0.1)
    with pytest.raises(DriverError) as again:  # latched until open() again
        cycle(drv)
    assert again.value.kind == "link"
    drv.open()
    cycle(drv)


def test_dropped_tpdo_is_a_timeout_that_does_not_latch(bare):
    drv, emu = bare()
    drv.open()
    cycle(drv)
    emu.inject("drop_tpdo", count=1)
    time.sleep(0.02)  # the command reaches the emulator thread
    with pytest.raises(DriverError) as err:
        drv.read(0.05)
    assert err.value.kind == "timeout" and "0x281" in err.value.message
    assert drv.stats.timeouts == 1
    cycle(drv)  # the next SYNC is answered again
    assert emu.counters["tpdo_dropped"] == 1


def test_every_tpdo_dropped_times_out_each_cycle(bare):
    drv, emu = bare()
    drv.open()
    emu.inject("drop_tpdo")
    time.sleep(0.02)
    kinds = []
    for _ in range(3):
        try:
            drv.read(0.03)
        except DriverError as exc:
            kinds.append(exc.kind)
    assert kinds == ["timeout"] * 3


def test_error_frames_trip_the_error_score(bare):
    drv, emu = bare(fast_params(error_frame_limit=64))
    drv.open()
    cycle(drv)
    emu.inject("error_frames", count=40, interval_s=0.0002)
    err = cycle_until_error(drv)
    assert err.kind == "link" and "error_frame_limit 64" in err.message
    assert drv.stats.extra["error_frames"] >= 8


def test_error_passive_controller_is_a_link_error(bare):
    drv, emu = bare(fast_params(error_frame_limit=4096))
    drv.open()
    cycle(drv)
    emu.inject("error_frames", count=20, interval_s=0.0002)
    err = cycle_until_error(drv)
    assert err.kind == "link" and "error passive" in err.message and "RX passive" in err.message


def test_bus_off_is_a_link_error(bare):
    drv, emu = bare()
    drv.open()
    cycle(drv)
    emu.inject("bus_off")
    err = cycle_until_error(drv)
    assert err.kind == "link" and "bus-off" in err.message


def test_inject_refuses_unknown_faults(bare):
    _, emu = bare()
    with pytest.raises(ValueError, match="not one of"):
        emu.inject("smoke")
    with pytest.raises(ValueError, match="count must be an integer"):
        emu.inject("drop_tpdo", count=0)
    with pytest.raises(ValueError, match="not \\['rate'\\]"):
        emu.inject("bus_off", rate=3)


# --- the bridge's heartbeat consumer (in process) --------------------------------------------------------
def test_bridge_zeroes_outputs_when_the_daemon_stops_cycling(bare, tmp_path):
    record = tmp_path / "bridge.jsonl"
    drv, emu = bare(record_path=record)
    drv.open()
    for _ in range(30):
        cycle(drv, (0.4, -0.3), True)
    assert wait_for(lambda: emu.snapshot()["drive_enable"] and emu.snapshot()["ao_counts"][0] > 0)
    # the loop stops cycling: no more heartbeats from the daemon
    assert wait_for(lambda: emu.snapshot()["comm_error"])
    snap = emu.snapshot()
    assert snap["ao_counts"] == [0, 0, 0, 0] and snap["drive_enable"] is False
    assert snap["nmt_state"] == "pre-operational"
    # the daemon's next cycle learns it (EMCY or the bridge's state) and the latch holds
    with pytest.raises(DriverError) as err:
        cycle(drv, (0.4, -0.3), True)
    assert err.value.kind == "device"
    assert emu.snapshot()["drive_enable"] is False
    emu.record.flush()
    events = read_record(record)
    kinds = [e["event"] for e in events]
    i_on = next(i for i, e in enumerate(events) if e["event"] == "outputs" and e["drive_enable"])
    i_lost = kinds.index("heartbeat_lost")
    i_off = next(i for i, e in enumerate(events) if i > i_lost and e["event"] == "outputs")
    assert i_on < i_lost < i_off
    assert events[i_off]["drive_enable"] is False and events[i_off]["ao_counts"] == [0, 0, 0, 0]
    assert events[i_lost]["node"] == 127 and events[i_lost]["silent_s"] > events[i_lost]["timeout_s"]
    # open() again (NMT reset communication) clears the latch and re-arms the consumer
    drv.open()
    cycle(drv, (0.1, 0.1), True)
    assert wait_for(lambda: emu.snapshot()["drive_enable"] and not emu.snapshot()["comm_error"])


def _raw_sdo_download(raw, node, index, sub, value, size):
    raw.send(
        can.Message(
            arbitration_id=0x600 + node,
            is_extended_id=False,
            data=c.sdo_download_request(index, sub, c.encode_value(value, size)),
        )
    )
    deadline = time.monotonic() + 5.0
    while time.monotonic() < deadline:
        msg = raw.recv(0.1)
        if msg is not None and msg.arbitration_id == 0x580 + node:
            return c.parse_sdo_response(msg.data)
    pytest.fail("no SDO response")


def test_the_heartbeat_latch_ignores_rpdos_until_nmt_start(bare):
    """With 1029h = 1 (no state change) the node stays operational: the latch alone holds the outputs."""
    drv, emu = bare()
    drv.open()
    raw = can.Bus(interface="virtual", channel=emu.channel, ignore_config=True)
    try:
        assert _raw_sdo_download(raw, emu.node_id, 0x1029, 1, c.ERROR_BEHAVIOR_NO_CHANGE, 1).kind == "download"
        for _ in range(5):
            cycle(drv, (0.2, 0.2), True)
        assert wait_for(lambda: emu.snapshot()["comm_error"])  # the daemon stopped cycling
        snap = emu.snapshot()
        assert snap["nmt_state"] == "operational" and snap["drive_enable"] is False and snap["ao_counts"][0] == 0
        before = emu.counters["rpdo_ignored"]
        ao = c.pack_int16([5000, 5000])
        raw.send(can.Message(arbitration_id=0x301, is_extended_id=False, data=ao))
        raw.send(can.Message(arbitration_id=0x201, is_extended_id=False, data=b"\x01"))
        assert wait_for(lambda: emu.counters["rpdo_ignored"] >= before + 2)
        assert emu.snapshot()["drive_enable"] is False and emu.snapshot()["ao_counts"][0] == 0
        raw.send(can.Message(arbitration_id=0x000, is_extended_id=False, data=c.nmt_command(c.NMT_START, emu.node_id)))
        assert wait_for(lambda: not emu.snapshot()["comm_error"])
        raw.send(can.Message(arbitration_id=0x301, is_extended_id=False, data=ao))
        raw.send(can.Message(arbitration_id=0x201, is_extended_id=False, data=b"\x01"))
        assert wait_for(lambda: emu.snapshot()["drive_enable"] and emu.snapshot()["ao_counts"][:2] == [5000, 5000])
    finally:
        raw.shutdown()


def test_safe_and_close_never_raise():
    drv = CanBridgeDriver(fast_params(), "virtual", channel())
    drv.safe()
    drv.close()
    with pytest.raises(DriverError) as err:
        drv.read(0.01)
    assert err.value.kind == "disconnected"
