"""Interoperability with a CANopen stack no one here wrote: the ``canopen`` library.

1. Its ``LocalNode`` as a CiA 401 slave (SDO server, NMT states, heartbeat producer from its own
   stack) against ``CanBridgeDriver``, in the module variants a real rig meets: writable or fixed
   (read-only) PDO mapping, matching or not, with or without the optional objects (1016h,
   1029h, 6206h/6207h, 6443h/6444h), node guarding instead of a heartbeat consumer. What the
   library does not do for a slave — boot-up after an NMT reset, TPDOs on SYNC, answering a
   node-guarding request — is the module's application, written here in a few lines
   (:class:`Cia401Slave`).
2. Its master (``RemoteNode``: NMT, SDO client, SYNC producer, heartbeat consumer) against the
   bridge emulator.

All on python-can's ``virtual`` bus; seconds in all. No wall-clock timing is asserted (waits are
bounded polls, counts are lower bounds far below what any schedule gives).
"""

from __future__ import annotations

import itertools
import struct
import time

import can
import canopen
import numpy as np
import pytest
from canopen import objectdictionary as cod
from canopen.objectdictionary import datatypes as dt

from sepa.drivers.base import DriverError
from sepa.drivers.canbridge import BridgeEmulator, CanBridgeDriver, CanBridgeParams
from sepa.drivers.canbridge import cia401 as c
from sepa.drivers.sim import SimDriver, SimParams
from sepa.robots import rig

NODE = 1
RATE_HZ = 100.0
TIMEOUT_S = 0.5
_channels = itertools.count()
#: every optional object the driver has a policy for
FAULT_OBJECTS = (0x1029, 0x6206, 0x6207, 0x6443, 0x6444)


def channel() -> str:
    return f"test-canopen-{next(_channels)}-{time.monotonic_ns()}"


def params(**fields) -> CanBridgeParams:
    # timeouts far above a loaded VM's stalls; the SDO timeout covers canopen's Python SDO server
    base = dict(
        bridge_heartbeat_period_ms=20,
        bridge_heartbeat_timeout_ms=400,
        daemon_heartbeat_period_ms=10,
        daemon_heartbeat_timeout_ms=300,
        sdo_timeout_s=1.0,
    )
    base.update(fields)
    return CanBridgeParams(**base)


# --- a CiA 401 object dictionary for canopen's LocalNode ------------------------------------------------
def _var(index, sub, name, dtype, access, default):
    v = cod.ODVariable(name, index, sub)
    v.data_type, v.access_type, v.default = dtype, access, default
    return v


def _record(od, index, name, members):
    r = cod.ODRecord(name, index)
    for sub, dtype, access, default in members:
        r.add_member(_var(index, sub, f"{name} {sub}", dtype, access, default))
    od.add_object(r)


def cia401_od(
    *,
    mapping_access="rw",
    tpdo_map=(1, 2, 3, 4),
    rpdo_ao_map=(1, 2),
    omit=(),
    guarding=False,
    fixed_tpdo_type=None,
    fixed_error_behaviour=None,
) -> cod.ObjectDictionary:
    """A small CiA 401 module: 4 analog inputs, 2 analog outputs, 8 digital outputs.

    mapping_access: "rw" or "ro" (a fixed mapping: 1600h/1601h/1A01h); tpdo_map: the 6401h subs
    TPDO2 maps from the factory; rpdo_ao_map: the 6411h subs RPDO2 maps; omit: indices left out;
    guarding: offer node guarding (100Ch/100Dh); fixed_tpdo_type: TPDO2's transmission type
    read-only at this value; fixed_error_behaviour: 1029h sub 1 read-only at this value.
    """
    od = cod.ObjectDictionary()
    U8, U16, U32, I16, I32 = dt.UNSIGNED8, dt.UNSIGNED16, dt.UNSIGNED32, dt.INTEGER16, dt.INTEGER32
    od.add_object(_var(0x1000, 0, "device type", U32, "const", c.device_type_401(False, True, True, True)))
    od.add_object(_var(0x1001, 0, "error register", U8, "ro", 0))
    od.add_object(_var(0x1005, 0, "COB-ID SYNC", U32, "rw", 0x80))
    if guarding:
        od.add_object(_var(0x100C, 0, "guard time", U16, "rw", 0))
        od.add_object(_var(0x100D, 0, "life time factor", U8, "rw", 0))
    _record(od, 0x1016, "consumer heartbeat", [(0, U8, "const", 1), (1, U32, "rw", 0)])
    od.add_object(_var(0x1017, 0, "producer heartbeat", U16, "rw", 0))
    _record(
        od,
        0x1018,
        "identity",
        [(0, U8, "const", 4), (1, U32, "ro", 0x0000_ABCD), (2, U32, "ro", 401), (3, U32, "ro", 1), (4, U32, "ro", 1)],
    )
    _record(
        od,
        0x1029,
        "error behaviour",
        [
            (0, U8, "const", 1),
            (
                1,
                U8,
                "rw" if fixed_error_behaviour is None else "ro",
                1 if fixed_error_behaviour is None else fixed_error_behaviour,
            ),
        ],
    )
    rpdos = {
        0: (0x200 + NODE, [c.map_entry(0x6200, 1, 8)]),
        1: (0x300 + NODE, [c.map_entry(0x6411, s, 16) for s in rpdo_ao_map]),
    }
    for n, (cob, entries) in rpdos.items():
        _record(od, 0x1400 + n, f"RPDO{n + 1} comm", [(0, U8, "const", 2), (1, U32, "rw", cob), (2, U8, "rw", 255)])
        _record(
            od,
            0x1600 + n,
            f"RPDO{n + 1} map",
            [(0, U8, mapping_access, len(entries))]
            + [(k, U32, mapping_access, entries[k - 1] if k <= len(entries) else 0) for k in range(1, 5)],
        )
    tpdos = {
        0: (0x180 + NODE | c.PDO_COB_NO_RTR, [c.map_entry(0x6000, 1, 8)]),
        1: (0x280 + NODE | c.PDO_COB_NO_RTR, [c.map_entry(0x6401, s, 16) for s in tpdo_map]),
    }
    for n, (cob, entries) in tpdos.items():
        tt_access, tt = ("ro", fixed_tpdo_type) if n == 1 and fixed_tpdo_type is not None else ("rw", 255)
        _record(
            od,
            0x1800 + n,
            f"TPDO{n + 1} comm",
            [(0, U8, "const", 5), (1, U32, "rw", cob), (2, U8, tt_access, tt), (3, U16, "rw", 0), (5, U16, "rw", 0)],
        )
        _record(
            od,
            0x1A00 + n,
            f"TPDO{n + 1} map",
            [(0, U8, mapping_access, len(entries))]
            + [(k, U32, mapping_access, entries[k - 1] if k <= len(entries) else 0) for k in range(1, 5)],
        )
    _record(od, 0x6000, "digital inputs", [(0, U8, "const", 1), (1, U8, "ro", 0)])
    _record(od, 0x6200, "digital outputs", [(0, U8, "const", 1), (1, U8, "rw", 0)])
    _record(od, 0x6206, "DO error mode", [(0, U8, "const", 1), (1, U8, "rw", 0xFF)])
    _record(od, 0x6207, "DO error value", [(0, U8, "const", 1), (1, U8, "rw", 0)])
    _record(od, 0x6401, "analog inputs", [(0, U8, "const", 4)] + [(s, I16, "ro", 0) for s in range(1, 5)])
    _record(od, 0x6411, "analog outputs", [(0, U8, "const", 2)] + [(s, I16, "rw", 0) for s in range(1, 3)])
    _record(od, 0x6443, "AO error mode", [(0, U8, "const", 2)] + [(s, U8, "rw", 1) for s in range(1, 3)])
    _record(od, 0x6444, "AO error value", [(0, U8, "const", 2)] + [(s, I32, "rw", 0) for s in range(1, 3)])
    for index in omit:
        del od.indices[index]
        od.names.pop(next(k for k, v in od.names.items() if v.index == index), None)
    return od


class Cia401Slave:
    """canopen's LocalNode plus the module application the library leaves to the firmware:
    boot-up and pre-operational after an NMT reset, synchronous TPDOs on SYNC (from the mapping
    in the OD, whatever it is now), node-guarding answers, and a record of the RPDOs received."""

    def __init__(self, ch: str, od: cod.ObjectDictionary, inputs=(1000, -2000, 3000, -4000)):
        self.network = canopen.Network()
        self.network.NOTIFIER_CYCLE = 0.05  # a quick disconnect
        self.network.connect(interface="virtual", channel=ch, receive_own_messages=False)
        self.node = canopen.LocalNode(NODE, od)
        self.network.add_node(self.node)
        self.writes: list[tuple[int, int]] = []
        self.node.add_write_callback(lambda index, subindex, od, data: self.writes.append((index, subindex)))
        for s, v in enumerate(inputs, start=1):
            self.node.set_data(0x6401, s, struct.pack("<h", v))
        self.rpdos: list[tuple[int, bytes]] = []
        self.guard_requests = 0
        self._toggle = 0
        self.network.subscribe(0, self._on_nmt)
        self.network.subscribe(0x80, self._on_sync)
        for cob in (0x200 + NODE, 0x300 + NODE):
            self.network.subscribe(cob, lambda can_id, data, ts: self.rpdos.append((can_id, bytes(data))))
        self.network.notifier.add_listener(_RtrListener(self))
        self._power_on()

    def value(self, index: int, sub: int) -> int:
        obj = self.node.object_dictionary[index]
        obj = obj[sub] if not isinstance(obj, cod.ODVariable) else obj
        return obj.decode_raw(self.node.get_data(index, sub))

    def _power_on(self) -> None:
        self.network.send_message(0x700 + NODE, [0])  # boot-up
        self.node.nmt._state = 127  # pre-operational
        if 0x1017 in self.node.object_dictionary and self.value(0x1017, 0):
            self.node.nmt.start_heartbeat(self.value(0x1017, 0))

    def _on_nmt(self, can_id, data, ts) -> None:
        cmd, node = data[0], data[1]
        if node in (0, NODE) and cmd in (c.NMT_RESET_NODE, c.NMT_RESET_COMMUNICATION):
            self._power_on()  # the stack set state 0 and stops there

    def _on_sync(self, can_id, data, ts) -> None:
        if self.node.nmt.state != "OPERATIONAL":
            return
        for n in range(4):
            if 0x1800 + n not in self.node.object_dictionary:
                continue
            cob, tt = self.value(0x1800 + n, 1), self.value(0x1800 + n, 2)
            if cob & c.PDO_COB_INVALID or not 1 <= tt <= 240:
                continue
            payload = b""
            for k in range(1, self.value(0x1A00 + n, 0) + 1):
                index, sub, bits = c.parse_map_entry(self.value(0x1A00 + n, k))
                payload += self.node.get_data(index, sub)[: bits // 8]
            self.network.send_message(cob & 0x7FF, payload)

    def on_guard_request(self) -> None:
        self.guard_requests += 1
        self.network.send_message(0x700 + NODE, [self._toggle << 7 | self.node.nmt._state])
        self._toggle ^= 1

    def close(self) -> None:
        self.node.nmt.stop_heartbeat()
        self.network.disconnect()


class _RtrListener(can.Listener):
    """canopen's own listener drops remote frames: node guarding requests are taken here."""

    def __init__(self, slave: Cia401Slave):
        self.slave = slave

    def on_message_received(self, msg: can.Message) -> None:
        if msg.is_remote_frame and msg.arbitration_id == 0x700 + NODE:
            self.slave.on_guard_request()


@pytest.fixture
def module():
    """module(**cia401_od options) → (Cia401Slave, CanBridgeDriver factory); all closed after."""
    made = []

    def make(**od_options):
        ch = channel()
        slave = Cia401Slave(ch, cia401_od(**od_options))
        made.append(slave)

        def driver(**fields):
            drv = CanBridgeDriver(params(**fields), "virtual", ch, rate_hz=RATE_HZ)
            made.append(drv)
            return drv

        return slave, driver

    yield make
    for thing in reversed(made):
        thing.close()


def run_cycles(drv: CanBridgeDriver, n: int, units=(0.25, -0.5), enable=True):
    sample = None
    for _ in range(n):
        sample = drv.read(TIMEOUT_S)
        drv.write(np.asarray(units), enable, TIMEOUT_S)
        time.sleep(0.002)
    return sample


# --- LocalNode as the slave, the driver as the master ----------------------------------------------------
def test_writable_mapping_is_remapped_and_the_cycle_runs(module):
    slave, driver = module(tpdo_map=(1, 2))  # the factory maps two inputs only
    drv = driver()
    drv.open()
    assert [slave.value(0x1A01, k) for k in range(5)] == [4] + [c.map_entry(0x6401, s, 16) for s in (1, 2, 3, 4)]
    assert slave.value(0x1801, 2) == 1 and slave.value(0x1016, 1) == (127 << 16) | 300 and slave.value(0x1017, 0) == 20
    assert (0x1601, 0) not in slave.writes and (0x1600, 0) not in slave.writes  # RPDOs matched: untouched
    assert drv.warnings == [] and drv.dead_man == "heartbeat consumer (1016h)"
    assert drv.link_check["verdict"] == "ok" and slave.node.nmt.state == "OPERATIONAL"
    s = run_cycles(drv, 20)
    assert np.allclose(s.volts, np.array([1000, -2000, 3000, -4000]) / drv.params.input_counts_per_v)
    ao = [d for cob, d in slave.rpdos if cob == 0x301][-1]
    assert struct.unpack("<2h", ao) == (c.volts_to_counts(2.5, 3276.7), c.volts_to_counts(-5.0, 3276.7))
    assert [d for cob, d in slave.rpdos if cob == 0x201][-1] == b"\x01"


def test_a_fixed_mapping_that_matches_is_accepted_untouched(module):
    slave, driver = module(mapping_access="ro")
    drv = driver()
    drv.open()
    assert not [w for w in slave.writes if w[0] in (0x1600, 0x1601, 0x1A00, 0x1A01)]
    assert {w[0] for w in slave.writes} >= {0x1801, 0x1016, 0x1017}  # the rest is configured
    run_cycles(drv, 5)


def test_a_fixed_mapping_that_differs_is_refused_naming_found_and_needed(module):
    slave, driver = module(mapping_access="ro", tpdo_map=(3, 4, 1, 2))
    drv = driver()
    with pytest.raises(DriverError) as err:
        drv.open()
    msg = err.value.message
    assert err.value.kind == "config" and "TPDO2 has a fixed mapping" in msg
    assert "it maps 6401h sub 3 (16 bits), 6401h sub 4 (16 bits), 6401h sub 1 (16 bits), 6401h sub 2 (16 bits)" in msg
    assert "needs 6401h sub 1 (16 bits), 6401h sub 2 (16 bits), 6401h sub 3 (16 bits), 6401h sub 4 (16 bits)" in msg
    assert "ai_subindices" in msg and "[3, 4, 1, 2]" in msg
    # the configuration the module offers is accepted
    drv = driver(ai_subindices=(3, 4, 1, 2))
    drv.open()
    s = run_cycles(drv, 3)
    assert np.allclose(s.volts, np.array([3000, -4000, 1000, -2000]) / drv.params.input_counts_per_v)


def test_a_fixed_output_mapping_that_differs_names_the_key(module):
    slave, driver = module(mapping_access="ro", rpdo_ao_map=(2, 1))
    with pytest.raises(DriverError, match=r"RPDO2 has a fixed mapping.*ao_subindices = \[2, 1\]"):
        driver().open()


def test_a_fixed_synchronous_transmission_type_is_used_and_an_event_driven_one_refused(module):
    slave, driver = module(fixed_tpdo_type=1)
    drv = driver()
    drv.open()
    assert (0x1801, 2) not in slave.writes
    run_cycles(drv, 3)
    slave, driver = module(fixed_tpdo_type=255)
    with pytest.raises(DriverError, match=r"TPDO2 transmission type 1801h sub 2 is fixed at 255, the driver needs 1"):
        driver().open()


def test_a_module_that_changes_a_pdo_only_while_it_is_invalid_is_configured(module):
    slave, driver = module()

    def only_while_invalid(index, subindex, od, data):
        if index == 0x1801 and subindex == 2 and not slave.value(0x1801, 1) & c.PDO_COB_INVALID:
            raise canopen.SdoAbortedError(c.ABORT_DEVICE_STATE)

    slave.node.add_write_callback(only_while_invalid)
    drv = driver()
    drv.open()
    assert slave.writes.count((0x1801, 2)) == 2  # refused while valid, then taken
    assert slave.value(0x1801, 2) == 1 and not slave.value(0x1801, 1) & c.PDO_COB_INVALID
    run_cycles(drv, 3)


def test_a_read_only_fault_object_with_another_value_is_a_fault_default(module):
    slave, driver = module(fixed_error_behaviour=1)  # "no change of state" on an error
    with pytest.raises(DriverError, match=r"1029h sub 1 \(error behaviour.*\) is read-only with another value"):
        driver().open()
    drv = driver(accept_module_fault_defaults=True)
    drv.open()
    assert len(drv.warnings) == 1 and "1029h sub 1 is read-only with another value: not configured" in drv.warnings[0]


@pytest.mark.parametrize("missing", [(index,) for index in FAULT_OBJECTS] + [FAULT_OBJECTS])
def test_missing_fault_objects_are_refused_by_default_naming_them(module, missing):
    slave, driver = module(omit=missing)
    with pytest.raises(DriverError) as err:
        driver().open()
    msg = err.value.message
    for index in missing:
        assert f"{index:04X}h" in msg
    assert "accept_module_fault_defaults = true" in msg and "is missing" in msg


def test_missing_fault_objects_are_accepted_knowingly_with_a_warning_each(module):
    slave, driver = module(omit=FAULT_OBJECTS)
    drv = driver(accept_module_fault_defaults=True)
    drv.open()
    named = sorted(w.split(": ")[1].split(" ")[0] for w in drv.warnings)
    assert named == ["1029h", "6206h", "6207h", "6443h", "6443h", "6444h", "6444h"]
    assert all("not configured" in w and "accept_module_fault_defaults" in w for w in drv.warnings)
    assert drv.dead_man == "heartbeat consumer (1016h)"  # safety is not optional
    run_cycles(drv, 5)


def test_without_1016h_node_guarding_is_the_dead_man(module):
    slave, driver = module(omit=(0x1016,), guarding=True)
    drv = driver()
    drv.open()
    assert drv.dead_man == "node guarding (100Ch/100Dh)" and drv.link_check["dead_man"] == drv.dead_man
    assert slave.value(0x100C, 0) == 10 and slave.value(0x1017, 0) == 0  # heartbeat off: CiA 301, not both
    assert slave.value(0x100D, 0) == 0  # life guarding off until the loop runs
    time.sleep(0.6)  # a slow start: nothing trips
    before = slave.guard_requests
    # longer than bridge_heartbeat_timeout_ms (400 ms) without any heartbeat: the guard answers
    # are the bridge's liveness
    t_end = time.monotonic() + 0.6
    while time.monotonic() < t_end:
        run_cycles(drv, 1)
    assert slave.guard_requests - before >= 10
    assert slave.value(0x100D, 0) == 30  # 10 ms × 30 = the 300 ms timeout
    assert drv.stats.extra["life_guarding"] == "armed: 10 ms × 30"
    drv.close()
    assert slave.value(0x100C, 0) == 0  # life guarding disarmed


def test_node_guarding_alone_without_a_heartbeat_producer_runs(module):
    slave, driver = module(omit=(0x1016, 0x1017), guarding=True)
    drv = driver()
    drv.open()
    t_end = time.monotonic() + 0.6  # > bridge_heartbeat_timeout_ms
    while time.monotonic() < t_end:
        run_cycles(drv, 1)
    assert drv.dead_man == "node guarding (100Ch/100Dh)"


def test_a_heartbeat_consumer_without_a_producer_is_refused(module):
    slave, driver = module(omit=(0x1017,))
    with pytest.raises(DriverError, match=r"heartbeat consumer \(1016h\) but no heartbeat producer \(1017h\)"):
        driver().open()


def test_without_1016h_and_without_node_guarding_the_module_is_refused(module):
    slave, driver = module(omit=(0x1016,))
    with pytest.raises(DriverError, match=r"neither a heartbeat consumer \(1016h\) nor node guarding"):
        driver(accept_module_fault_defaults=True).open()  # not a fault default


# --- canopen's master against the emulator -----------------------------------------------------------------
@pytest.fixture
def master_and_emulator():
    ch = channel()
    sim = SimDriver(SimParams(time_base="realtime"), rig(), 500.0)
    emu = BridgeEmulator(CanBridgeParams(), sim, interface="virtual", channel=ch).start()
    network = canopen.Network()
    network.NOTIFIER_CYCLE = 0.05
    network.connect(interface="virtual", channel=ch)
    node = canopen.RemoteNode(NODE, cod.ObjectDictionary())
    network.add_node(node)
    node.sdo.RESPONSE_TIMEOUT = 1.0
    yield network, node, emu
    network.disconnect()
    emu.stop()


def u(node, index, sub, fmt="<I"):
    return struct.unpack(fmt, node.sdo.upload(index, sub))[0]


def test_canopen_master_drives_the_emulator(master_and_emulator):
    network, node, emu = master_and_emulator
    time.sleep(1.0)  # the bus idle, then NMT + SDO at once
    node.nmt.send_command(0x82)  # reset communication
    node.nmt.wait_for_bootup(2.0)
    assert u(node, 0x1000, 0) == emu.od_value(0x1000, 0) and u(node, 0x1000, 0) & 0xFFFF == 401
    assert u(node, 0x1018, 1) == 0x5E9A
    pot1 = u(node, 0x6401, 1, "<h")
    assert pot1 != 0  # pre-operational, before any SYNC
    with pytest.raises(canopen.SdoAbortedError) as err:
        node.sdo.download(0x1000, 0, struct.pack("<I", 0))
    assert err.value.code == c.ABORT_READ_ONLY
    with pytest.raises(canopen.SdoAbortedError) as err:
        node.sdo.upload(0x1234, 0)
    assert err.value.code == c.ABORT_NO_OBJECT
    node.sdo.download(0x1017, 0, struct.pack("<H", 20))
    assert node.nmt.wait_for_heartbeat(2.0) == "PRE-OPERATIONAL"
    node.sdo.download(0x1801, 2, bytes([1]))  # TPDO2 synchronous
    node.sdo.download(0x1800, 5, struct.pack("<H", 10))  # TPDO1 (digital inputs, type 255) every 10 ms
    tpdo2, tpdo1 = [], []
    network.subscribe(0x281, lambda can_id, data, ts: tpdo2.append(bytes(data)))
    network.subscribe(0x181, lambda can_id, data, ts: tpdo1.append(bytes(data)))
    node.nmt.state = "OPERATIONAL"
    deadline = time.monotonic() + 2.0
    while node.nmt.wait_for_heartbeat(2.0) != "OPERATIONAL" and time.monotonic() < deadline:
        pass
    assert emu.state == c.STATE_OPERATIONAL
    assert abs(u(node, 0x6401, 1, "<h") - pot1) < 330  # readable by SDO in operational too
    for _ in range(5):
        network.sync.transmit()
        time.sleep(0.01)
    deadline = time.monotonic() + 2.0
    while len(tpdo2) < 5 and time.monotonic() < deadline:
        time.sleep(0.01)
    assert len(tpdo2) == 5 and all(len(d) == 8 for d in tpdo2)
    assert abs(struct.unpack("<4h", tpdo2[-1])[0] - pot1) < 330
    t_end = time.monotonic() + 0.3
    while time.monotonic() < t_end:
        time.sleep(0.01)
    assert len(tpdo1) >= 5  # 0.3 s of a 10 ms event timer: ~30
    node.nmt.state = "PRE-OPERATIONAL"


def test_canopen_master_node_guards_the_emulator_variant():
    """canopen's node-guarding producer against the emulator's node_guarding variant: answers with
    the state and a toggling bit 7; life guarding, once armed, zeroes the outputs when it stops."""
    from sepa.drivers.canbridge.params import BridgeEmulatorParams

    ch = channel()
    emu = BridgeEmulator(
        CanBridgeParams(emulator=BridgeEmulatorParams(omit_objects=(0x1016,), node_guarding=True)),
        None,
        interface="virtual",
        channel=ch,
    ).start()
    network = canopen.Network()
    network.NOTIFIER_CYCLE = 0.05
    network.connect(interface="virtual", channel=ch)
    node = canopen.RemoteNode(NODE, cod.ObjectDictionary())
    network.add_node(node)
    node.sdo.RESPONSE_TIMEOUT = 1.0
    answers = []
    network.subscribe(0x700 + NODE, lambda can_id, data, ts: answers.append(bytes(data)))
    try:
        with pytest.raises(canopen.SdoAbortedError):
            node.sdo.upload(0x1016, 1)  # the variant has no heartbeat consumer
        node.sdo.download(0x100C, 0, struct.pack("<H", 20))
        node.sdo.download(0x100D, 0, bytes([5]))  # life time 100 ms
        node.nmt.start_node_guarding(0.02)
        assert node.nmt.wait_for_heartbeat(2.0) == "PRE-OPERATIONAL"
        node.nmt.state = "OPERATIONAL"
        deadline = time.monotonic() + 2.0
        while emu.state != c.STATE_OPERATIONAL and time.monotonic() < deadline:
            time.sleep(0.01)
        time.sleep(0.2)
        toggles = [a[0] >> 7 for a in answers if len(a) == 1]
        assert len(toggles) >= 5 and all(x != y for x, y in zip(toggles, toggles[1:]))
        assert answers[-1][0] & 0x7F == c.STATE_OPERATIONAL
        node.nmt.stop_node_guarding()  # the master falls silent
        deadline = time.monotonic() + 3.0
        while emu.state == c.STATE_OPERATIONAL and time.monotonic() < deadline:
            time.sleep(0.01)
        snap = emu.snapshot()
        assert snap["nmt_state"] == "pre-operational" and snap["comm_error"] and not snap["drive_enable"]
    finally:
        network.disconnect()
        emu.stop()
