"""``CanBridgeDriver``: the DAQ path through a CiA 401 analog I/O module on CAN (python-can).

open() (the daemon is the NMT master; docs/canbridge.md lists every frame and object):
  1. NMT *reset communication* to the bridge, wait for its boot-up (pre-operational, default
     communication objects, a latched heartbeat error cleared);
  2. check 1000h: a CiA 401 device with analog inputs and outputs;
  3. SDO configuration: SYNC COB-ID (1005h); the analog-input TPDO(s) made *synchronous*
     (1800h+n sub 2 = 1: CiA 401 analog inputs are event-driven by default) and mapped to the
     configured 6401h entries; RPDO1 = 6200h sub 1 (digital outputs), RPDO2 = the 6411h entries,
     both asynchronous (255: act on reception); unused PDOs invalidated; error behaviour (1029h:
     pre-operational on a communication error) and output error values (6206h/6207h, 6443h/6444h:
     every output 0, drive enable low); outputs 0; bridge heartbeat producer (1017h); heartbeat
     consumer of the daemon's heartbeat (1016h sub 1);
  4. verification: every value written is read back by SDO upload; any difference →
     ``DriverError('config')``;
  5. NMT *start*, and wait for the bridge's heartbeat reporting operational.

Each cycle: ``read()`` sends SYNC and waits (explicit timeout) for the TPDO(s) with the INTEGER16
analog inputs → volts; ``write()`` sends the analog-output RPDO and the digital-output RPDO (on
enabling analog first, on disabling the drive enable first).

Heartbeats. The daemon's heartbeat is produced *from the cycle*: ``read``/``write``/``safe`` send it
when its period is due, from the first ``write()`` on. There is no thread: a loop that stops
cycling (stuck, killed, crashed) stops the heartbeat, and the bridge's consumer — armed by the
first heartbeat it hears (CiA 301) — zeroes the outputs and drops drive enable after
``daemon_heartbeat_timeout_ms``. So a driver held open without cycling for longer than that
trips the bridge; ``open()`` again to re-arm. The bridge's heartbeat is consumed here: missing for
``bridge_heartbeat_timeout_ms`` → ``DriverError('link')``; reporting a state other than
operational → ``DriverError('device')``; an EMCY → ``DriverError('device')``.

Error frames (SocketCAN reporting, python-can ``is_error_frame``): bus-off or a controller in
error passive → ``DriverError('link')`` at once; otherwise an error score (+8 per error frame,
−1 per good frame, as CAN fault confinement counts) reaching ``error_frame_limit``. These link
faults latch in the driver until ``close()``/``open()``; a read timeout (one missing TPDO) does not.

``stats``: cycles, round_trip_s_last (SYNC sent → last input TPDO received), timeouts; extra:
rtt_p50_s, rtt_p99_s, rtt_max_s (over the last ``rtt_window`` cycles, refreshed every 256 cycles
and by :meth:`CanBridgeDriver.link_stats`), error_frames, error_score, late_tpdo, emcy,
heartbeats_sent, bridge_heartbeats, sdo_transfers, open_s.
"""

from __future__ import annotations

import math
import time

import can
import numpy as np

from sepa.drivers.base import DaqDriver, DriverError, InputSample
from sepa.drivers.canbridge import cia401 as c
from sepa.drivers.canbridge.params import CanBridgeParams
from sepa.drivers.canbridge.socketbus import INTERFACE_NAME, SegmentClosed, SocketBus

_RTT_REFRESH_CYCLES = 256
_SAFE_SEND_TIMEOUT_S = 0.005


def open_bus(interface: str, channel: str, **kwargs) -> can.BusABC:
    """A python-can bus; ``sepa-socket`` is constructed directly (no entry point needed).

    Raises DriverError('disconnected') when the interface cannot be opened.
    """
    try:
        if interface == INTERFACE_NAME:
            return SocketBus(channel, **kwargs)
        return can.Bus(interface=interface, channel=channel, ignore_config=True, **kwargs)
    except (can.CanError, NotImplementedError, ValueError, OSError, ImportError) as exc:
        raise DriverError("disconnected", f"cannot open CAN interface {interface!r} channel {channel!r}: {exc}") from None


class CanBridgeDriver(DaqDriver):
    """Host side of the CAN I/O bridge (config ``daq.backend = "canbridge"``).

    params: ``[daq.canbridge]``; interface/channel: ``daq.interface``/``daq.channel``; emulator:
    an optional :class:`sepa.drivers.canbridge.emulator.BridgeEmulator` this driver starts at
    ``open()`` and stops at ``close()`` (``daq.emulate_bridge``).
    """

    name = "canbridge"

    def __init__(self, params: CanBridgeParams, interface: str = "virtual", channel: str = "sepa0", *,
                 emulator=None, bus_kwargs: dict | None = None):
        super().__init__()
        self.params = params
        self.interface, self.channel = interface, channel
        self.emulator = emulator
        self._bus_kwargs = dict(bus_kwargs or {})
        self.n_analog_inputs = params.n_analog_inputs
        self.n_analog_outputs = params.n_analog_outputs
        ids = params.can_ids()
        self._ids = ids
        self._node = params.node_id
        self._groups = params.tpdo_groups()
        self._tpdo_slot = {cob: i for i, (_, cob, _) in enumerate(self._groups)}
        self._tpdo_all = (1 << len(self._groups)) - 1
        self._tpdo_structs = [c.int16_struct(len(subs)) for _, _, subs in self._groups]
        self._tpdo_offsets = []
        k = 0
        for _, _, subs in self._groups:
            self._tpdo_offsets.append(k)
            k += len(subs)
        self._in_per_count = 1.0 / params.input_counts_per_v
        self._out_counts_per_v = params.output_counts_per_v
        self._ao_struct = c.int16_struct(params.n_analog_outputs)
        self._de_mask = 1 << params.drive_enable_bit
        self._hb_period_s = params.daemon_heartbeat_period_ms / 1000.0
        self._bridge_timeout_s = params.bridge_heartbeat_timeout_ms / 1000.0
        # preallocated frames (python-can interfaces copy or pack the data on send)
        self._sync_msg = can.Message(arbitration_id=ids["sync"], is_extended_id=False, data=b"")
        self._hb_msg = can.Message(arbitration_id=ids["daemon_heartbeat"], is_extended_id=False,
                                   data=c.heartbeat(c.STATE_OPERATIONAL))
        self._ao_msg = can.Message(arbitration_id=ids["rpdo_ao"], is_extended_id=False,
                                   data=bytes(2 * params.n_analog_outputs))
        self._do_msg = can.Message(arbitration_id=ids["rpdo_do"], is_extended_id=False, data=bytes(1))
        self._bus: can.BusABC | None = None
        self._reset_runtime()

    def _reset_runtime(self) -> None:
        self._latched: DriverError | None = None
        self._hb_armed = False
        self._hb_next = 0.0
        self._bridge_hb_t = 0.0
        self._bridge_state = c.STATE_BOOTUP
        self._error_score = 0
        self._counter = 0
        self._volts = [0.0] * self.n_analog_inputs
        self._rtt = [0.0] * self.params.rtt_window
        self._rtt_i = 0
        self._rtt_n = 0
        self.stats.cycles = 0
        self.stats.timeouts = 0
        self.stats.round_trip_s_last = 0.0
        self.stats.extra = {"rtt_p50_s": math.nan, "rtt_p99_s": math.nan, "rtt_max_s": math.nan, "error_frames": 0,
                            "error_score": 0, "late_tpdo": 0, "emcy": 0, "heartbeats_sent": 0, "bridge_heartbeats": 0,
                            "sdo_transfers": 0, "open_s": math.nan, "bridge_state": c.state_name(c.STATE_BOOTUP)}

    # --- lifecycle -------------------------------------------------------------------------------
    def open(self) -> None:
        """Configure and start the bridge (see the module doc). Raises DriverError."""
        if self._bus is not None:
            self._close_link()
        self._reset_runtime()
        t0 = time.monotonic()
        if self.emulator is not None and not self.emulator.running:
            self.emulator.start()
        try:
            self._bus = open_bus(self.interface, self.channel, **self._bus_kwargs)
            self._configure()
        except BaseException:
            self._shutdown()
            raise
        self.stats.extra["open_s"] = time.monotonic() - t0

    def close(self) -> None:
        """Safe state, bridge to pre-operational with its heartbeat consumer disarmed, leave the bus
        (and stop the in-process emulator, if this driver owns one)."""
        self._close_link()
        self._shutdown()

    def _close_link(self) -> None:
        if self._bus is not None:
            self.safe()
            self._started = False           # the bridge's pre-operational answer is expected now
            try:
                self._bus.send(can.Message(arbitration_id=c.NMT_COB_ID, is_extended_id=False,
                                           data=c.nmt_command(c.NMT_ENTER_PRE_OPERATIONAL, self._node)),
                               timeout=_SAFE_SEND_TIMEOUT_S)
                self._sdo_download(c.OD_CONSUMER_HEARTBEAT, 1, 0, 4)
            except (DriverError, can.CanError):
                pass
            self._leave_bus()

    def _leave_bus(self) -> None:
        if self._bus is not None:
            try:
                self._bus.shutdown()
            except Exception:  # noqa: BLE001 - leaving the bus must not fail the caller
                pass
            self._bus = None

    def _shutdown(self) -> None:
        self._leave_bus()
        if self.emulator is not None:
            self.emulator.stop()

    # --- the cycle ---------------------------------------------------------------------------------
    def read(self, timeout_s: float) -> InputSample:
        """SYNC, then the analog-input TPDO(s) within ``timeout_s``. Raises DriverError."""
        bus = self._bus
        if bus is None:
            raise DriverError("disconnected", "canbridge driver is not open: call open() first")
        if self._latched is not None:
            raise DriverError(self._latched.kind, self._latched.message)
        now = time.monotonic()
        self._drain(now)
        if now - self._bridge_hb_t > self._bridge_timeout_s:
            self._latch("link", f"bridge node {self._node} heartbeat lost: none for {1e3 * (now - self._bridge_hb_t):.0f} ms "
                                f"(bridge_heartbeat_timeout_ms = {self.params.bridge_heartbeat_timeout_ms})")
        if self._hb_armed and now >= self._hb_next:
            self._heartbeat(now)
        self._send(self._sync_msg, timeout_s)
        t_sync = time.monotonic()
        deadline = t_sync + timeout_s
        got = 0
        volts = self._volts
        while got != self._tpdo_all:
            remaining = deadline - time.monotonic()
            if remaining <= 0.0:
                self.stats.timeouts += 1
                missing = [f"0x{cob:03X}" for i, (_, cob, _) in enumerate(self._groups) if not got >> i & 1]
                raise DriverError("timeout", f"no analog-input TPDO {', '.join(missing)} from bridge node {self._node} "
                                             f"within {1e3 * timeout_s:.1f} ms of SYNC")
            try:
                msg = bus.recv(remaining)
            except can.CanError as exc:
                raise self._bus_failed(exc) from None
            if msg is None:
                continue
            slot = self._dispatch(msg, time.monotonic())
            if slot >= 0:
                if len(msg.data) < self._tpdo_structs[slot].size:
                    self._latch("device", f"bridge node {self._node} TPDO 0x{msg.arbitration_id:03X} has {len(msg.data)} "
                                          f"data bytes, {self._tpdo_structs[slot].size} mapped")
                off = self._tpdo_offsets[slot]
                k = self._in_per_count
                for j, counts in enumerate(self._tpdo_structs[slot].unpack_from(msg.data)):
                    volts[off + j] = counts * k
                got |= 1 << slot
        t_rx = time.monotonic()
        rtt = t_rx - t_sync
        st = self.stats
        st.round_trip_s_last = rtt
        self._rtt[self._rtt_i] = rtt
        self._rtt_i = (self._rtt_i + 1) % len(self._rtt)
        self._rtt_n += 1
        st.cycles += 1
        if st.cycles % _RTT_REFRESH_CYCLES == 0:
            self.link_stats()
        self._counter += 1
        return InputSample(t_s=t_rx, volts=np.array(volts), sample_counter=self._counter)

    def write(self, card_units, drive_enable: bool, timeout_s: float) -> None:
        """Analog outputs (card units, ±1 ↦ ±10 V, clamped; NaN → 0) and drive enable. Raises DriverError."""
        if self._bus is None:
            raise DriverError("disconnected", "canbridge driver is not open: call open() first")
        if self._latched is not None:
            raise DriverError(self._latched.kind, self._latched.message)
        values = card_units.tolist() if isinstance(card_units, np.ndarray) else list(card_units)
        n = self.n_analog_outputs
        if len(values) != n:
            raise DriverError("config", f"canbridge: write got {len(values)} analog outputs, the bridge is configured for {n}")
        counts = [0] * n
        k = self._out_counts_per_v * 10.0
        for i, x in enumerate(values):
            x = float(x)
            if x != x:
                x = 0.0
            elif x > 1.0:
                x = 1.0
            elif x < -1.0:
                x = -1.0
            counts[i] = c.volts_to_counts(x, k)
        self._ao_struct.pack_into(self._ao_msg.data, 0, *counts)
        enable = bool(drive_enable)
        self._do_msg.data[0] = self._de_mask if enable else 0
        now = time.monotonic()
        if not self._hb_armed:
            self._hb_armed = True
            self._hb_next = now
        if now >= self._hb_next:
            self._heartbeat(now)
        if enable:
            self._send(self._ao_msg, timeout_s)
            self._send(self._do_msg, timeout_s)
        else:
            self._send(self._do_msg, timeout_s)
            self._send(self._ao_msg, timeout_s)

    def safe(self) -> None:
        """Drive enable low, then analog outputs 0. Never raises."""
        try:
            self._do_msg.data[0] = 0
            self._ao_msg.data[:] = bytes(len(self._ao_msg.data))
            bus = self._bus
            if bus is None:
                return
            now = time.monotonic()
            if self._hb_armed and now >= self._hb_next:
                try:
                    self._heartbeat(now)
                except DriverError:
                    pass
            for msg in (self._do_msg, self._ao_msg):
                try:
                    bus.send(msg, timeout=_SAFE_SEND_TIMEOUT_S)
                except Exception:  # noqa: BLE001 - the safe state is attempted whatever happened
                    pass
        except Exception:  # noqa: BLE001
            pass

    # --- statistics --------------------------------------------------------------------------------
    def link_stats(self) -> dict:
        """Refresh and return ``stats.extra`` (round-trip percentiles over the last rtt_window cycles)."""
        n = min(self._rtt_n, len(self._rtt))
        ex = self.stats.extra
        if n:
            a = np.asarray(self._rtt[:n] if n < len(self._rtt) else self._rtt)
            p50, p99 = np.percentile(a, [50.0, 99.0])
            ex["rtt_p50_s"], ex["rtt_p99_s"], ex["rtt_max_s"] = float(p50), float(p99), float(a.max())
        ex["error_score"] = self._error_score
        ex["bridge_state"] = c.state_name(self._bridge_state)
        return ex

    # --- frames ------------------------------------------------------------------------------------
    def _send(self, msg: can.Message, timeout_s: float) -> None:
        try:
            self._bus.send(msg, timeout=timeout_s)
        except can.CanError as exc:
            raise self._bus_failed(exc) from None

    def _bus_failed(self, exc: Exception) -> DriverError:
        if isinstance(exc, SegmentClosed):
            err = DriverError("disconnected", f"CAN bus {self.interface}:{self.channel} is gone: {exc}")
        else:
            err = DriverError("link", f"CAN bus {self.interface}:{self.channel} failed: {exc}")
        self._latched = err
        return err

    def _heartbeat(self, now: float) -> None:
        self._send(self._hb_msg, 0.01)
        self.stats.extra["heartbeats_sent"] += 1
        self._hb_next += self._hb_period_s
        if self._hb_next <= now:
            self._hb_next = now + self._hb_period_s

    def _latch(self, kind: str, message: str) -> None:
        self._latched = DriverError(kind, message)
        raise DriverError(kind, message)

    def _drain(self, now: float) -> None:
        """Handle every frame already received (heartbeats, EMCY, error frames, late TPDOs)."""
        bus = self._bus
        while True:
            try:
                msg = bus.recv(0.0)
            except can.CanError as exc:
                raise self._bus_failed(exc) from None
            if msg is None:
                return
            if self._dispatch(msg, now) >= 0:
                self.stats.extra["late_tpdo"] += 1

    def _dispatch(self, msg: can.Message, now: float) -> int:
        """Handle one received frame; the input slot of an analog-input TPDO, else −1."""
        if msg.is_error_frame:
            self._on_error_frame(msg)
            return -1
        if self._error_score:
            self._error_score -= 1
        aid = msg.arbitration_id
        slot = self._tpdo_slot.get(aid)
        if slot is not None:
            return slot
        ids = self._ids
        if aid == ids["bridge_heartbeat"] and len(msg.data) == 1:
            self._bridge_hb_t = now
            self._bridge_state = state = msg.data[0] & 0x7F
            self.stats.extra["bridge_heartbeats"] += 1
            if self._bus.state == can.BusState.ERROR:     # interfaces that report it (pcan, kvaser, …)
                self._latch("link", f"CAN bus-off on {self.interface}:{self.channel}: the interface reports BusState.ERROR")
            if state != c.STATE_OPERATIONAL and self._started:
                self._latch("device", f"bridge node {self._node} reports {c.state_name(state)}, not operational: "
                                      f"it ignores the outputs (heartbeat consumer timeout, reset or NMT command)")
        elif aid == ids["emcy"] and len(msg.data) == 8:
            code, reg = c.parse_emcy(msg.data)
            if code != c.EMCY_NO_ERROR:
                self.stats.extra["emcy"] += 1
                if self._started:
                    self._latch("device", f"bridge node {self._node} EMCY 0x{code:04X} ({c.emcy_description(code)}), "
                                          f"error register 0x{reg:02X}")
        return -1

    def _on_error_frame(self, msg: can.Message) -> None:
        ec = msg.arbitration_id
        data = bytes(msg.data)
        ex = self.stats.extra
        ex["error_frames"] += 1
        what = c.describe_error_frame(ec, data)
        if ec & c.CAN_ERR_BUSOFF or (self._bus is not None and self._bus.state == can.BusState.ERROR):
            self._latch("link", f"CAN bus-off on {self.interface}:{self.channel}: the controller stopped ({what})")
        if ec & c.CAN_ERR_CRTL and len(data) > 1 and data[1] & (c.CAN_ERR_CRTL_RX_PASSIVE | c.CAN_ERR_CRTL_TX_PASSIVE):
            self._latch("link", f"CAN controller error passive on {self.interface}:{self.channel} ({what})")
        if ec & c.CAN_ERR_RESTARTED:
            return
        self._error_score += 8
        ex["error_score"] = self._error_score
        if self._error_score >= self.params.error_frame_limit:
            self._latch("link", f"{ex['error_frames']} CAN error frames on {self.interface}:{self.channel}: error score "
                                f"{self._error_score} reached error_frame_limit {self.params.error_frame_limit} (last: {what})")

    # --- configuration (open) ------------------------------------------------------------------------
    _started = False

    def _configure(self) -> None:
        p = self.params
        node = self._node
        self._started = False
        self._drain_quiet()
        self._nmt(c.NMT_RESET_COMMUNICATION)
        self._wait_heartbeat(c.STATE_BOOTUP, p.boot_timeout_s,
                             f"bridge node {node} did not boot up within {p.boot_timeout_s:g} s of NMT reset communication "
                             f"(is it on {self.interface}:{self.channel} with node id {node}, at the same bitrate?)")
        dev = self._sdo_upload(c.OD_DEVICE_TYPE, 0)
        need = c.DEVICE_TYPE_ANALOG_IN | c.DEVICE_TYPE_ANALOG_OUT | c.DEVICE_TYPE_DIGITAL_OUT
        if dev & 0xFFFF != c.PROFILE_401 or dev & need != need:
            raise DriverError("config", f"bridge node {node}: device type 1000h = 0x{dev:08X} is not a CiA 401 module with "
                                        f"analog inputs, analog outputs and digital outputs (expected profile 401, bits 17…19)")
        writes = self._configuration()
        for index, sub, value, size, signed, _ in writes:
            self._sdo_download(index, sub, value, size, signed)
        expected: dict[tuple[int, int], tuple[int, bool, str]] = {}
        for index, sub, value, size, signed, what in writes:
            expected[(index, sub)] = (value, signed, what)
        for (index, sub), (value, signed, what) in expected.items():
            got = self._sdo_upload(index, sub, signed)
            if got != value:
                raise DriverError("config", f"bridge node {node}: {index:04X}h sub {sub} ({what}) reads back "
                                            f"{_fmt(got)}, expected {_fmt(value)}: the bridge did not take the configuration")
        self._nmt(c.NMT_START)
        self._started = True
        self._wait_heartbeat(c.STATE_OPERATIONAL, self._bridge_timeout_s,
                             f"bridge node {node} did not report operational within {self._bridge_timeout_s * 1e3:.0f} ms of NMT start")

    def _configuration(self) -> list[tuple[int, int, int, int, bool, str]]:
        """Every SDO download of open(), in order: (index, sub, value, size bytes, signed, meaning)."""
        p = self.params
        ids = self._ids
        out: list[tuple[int, int, int, int, bool, str]] = []

        def w(index, sub, value, size, what, signed=False):
            out.append((index, sub, value, size, signed, what))

        w(c.OD_COB_ID_SYNC, 0, ids["sync"], 4, "COB-ID SYNC (consumer)")
        used_tpdo = {n for n, _, _ in self._groups}
        for n in range(4):
            if n in used_tpdo:
                continue
            cob = self._sdo_upload_optional(c.OD_TPDO_COMM + n, 1)
            if cob is not None and not cob & c.PDO_COB_INVALID:
                w(c.OD_TPDO_COMM + n, 1, cob | c.PDO_COB_INVALID, 4, f"TPDO{n + 1} disabled (unused)")
        for n, cob, subs in self._groups:
            comm, mapping = c.OD_TPDO_COMM + n, c.OD_TPDO_MAP + n
            w(comm, 1, cob | c.PDO_COB_NO_RTR | c.PDO_COB_INVALID, 4, f"TPDO{n + 1} COB-ID, invalid while remapped")
            w(comm, 2, c.TT_SYNC_EVERY, 1, f"TPDO{n + 1} transmission type (1: synchronous, every SYNC)")
            w(mapping, 0, 0, 1, f"TPDO{n + 1} mapping disabled")
            for k, s in enumerate(subs, start=1):
                w(mapping, k, c.map_entry(c.OD_ANALOG_INPUT_16, s, 16), 4, f"TPDO{n + 1} entry {k}: 6401h sub {s}, 16 bits")
            w(mapping, 0, len(subs), 1, f"TPDO{n + 1} mapping count")
            w(comm, 1, cob | c.PDO_COB_NO_RTR, 4, f"TPDO{n + 1} COB-ID 0x{cob:03X}, valid")
        for n, cob, entries, what in ((0, ids["rpdo_do"], [c.map_entry(c.OD_DIGITAL_OUTPUT_8, 1, 8)], "digital outputs"),
                                      (1, ids["rpdo_ao"], [c.map_entry(c.OD_ANALOG_OUTPUT_16, s, 16) for s in p.ao_subindices],
                                       "analog outputs")):
            comm, mapping = c.OD_RPDO_COMM + n, c.OD_RPDO_MAP + n
            w(comm, 1, cob | c.PDO_COB_INVALID, 4, f"RPDO{n + 1} ({what}) COB-ID, invalid while remapped")
            w(comm, 2, c.TT_EVENT_PROFILE, 1, f"RPDO{n + 1} transmission type (255: act on reception)")
            w(mapping, 0, 0, 1, f"RPDO{n + 1} mapping disabled")
            for k, e in enumerate(entries, start=1):
                idx, s, bits = c.parse_map_entry(e)
                w(mapping, k, e, 4, f"RPDO{n + 1} entry {k}: {idx:04X}h sub {s}, {bits} bits")
            w(mapping, 0, len(entries), 1, f"RPDO{n + 1} mapping count")
            w(comm, 1, cob, 4, f"RPDO{n + 1} COB-ID 0x{cob:03X}, valid")
        for n in (2, 3):
            cob = self._sdo_upload_optional(c.OD_RPDO_COMM + n, 1)
            if cob is not None and not cob & c.PDO_COB_INVALID:
                w(c.OD_RPDO_COMM + n, 1, cob | c.PDO_COB_INVALID, 4, f"RPDO{n + 1} disabled (unused)")
        w(c.OD_ERROR_BEHAVIOR, 1, c.ERROR_BEHAVIOR_PRE_OPERATIONAL, 1, "error behaviour: pre-operational on a communication error")
        w(c.OD_DO_ERROR_MODE_8, 1, 0xFF, 1, "digital outputs take their error value on a device failure")
        w(c.OD_DO_ERROR_VALUE_8, 1, 0x00, 1, "digital-output error value: all low (drive enable low)")
        for s in p.ao_subindices:
            w(c.OD_AO_ERROR_MODE, s, 1, 1, f"analog output {s} takes its error value on a device failure")
            w(c.OD_AO_ERROR_VALUE, s, 0, 4, f"analog output {s} error value 0", signed=True)
        w(c.OD_DIGITAL_OUTPUT_8, 1, 0, 1, "digital outputs low")
        for s in p.ao_subindices:
            w(c.OD_ANALOG_OUTPUT_16, s, 0, 2, f"analog output {s} = 0", signed=True)
        w(c.OD_PRODUCER_HEARTBEAT, 0, p.bridge_heartbeat_period_ms, 2, "bridge heartbeat producer time, ms")
        w(c.OD_CONSUMER_HEARTBEAT, 1, c.consumer_heartbeat_entry(p.host_node_id, p.daemon_heartbeat_timeout_ms), 4,
          f"heartbeat consumer: node {p.host_node_id}, {p.daemon_heartbeat_timeout_ms} ms")
        return out

    def _nmt(self, command: int) -> None:
        self._send(can.Message(arbitration_id=c.NMT_COB_ID, is_extended_id=False, data=c.nmt_command(command, self._node)),
                   self.params.sdo_timeout_s)

    def _drain_quiet(self) -> None:
        while True:
            try:
                if self._bus.recv(0.0) is None:
                    return
            except can.CanError as exc:
                raise self._bus_failed(exc) from None

    def _next_frame(self, deadline: float, timeout_message: str) -> can.Message:
        """The next frame that is not an error frame (those are accounted for) before ``deadline``
        (time.monotonic(), s); DriverError('timeout', timeout_message) once it has passed."""
        while True:
            remaining = deadline - time.monotonic()
            if remaining <= 0.0:
                raise DriverError("timeout", timeout_message)
            try:
                msg = self._bus.recv(remaining)
            except can.CanError as exc:
                raise self._bus_failed(exc) from None
            if msg is None:
                continue
            if msg.is_error_frame:
                self._on_error_frame(msg)
                continue
            return msg

    def _wait_heartbeat(self, state: int, timeout_s: float, message: str) -> None:
        deadline = time.monotonic() + timeout_s
        hb = self._ids["bridge_heartbeat"]
        while True:
            msg = self._next_frame(deadline, message)
            if msg.arbitration_id == hb and len(msg.data) == 1 and msg.data[0] & 0x7F == state:
                self._bridge_hb_t = time.monotonic()
                self._bridge_state = state
                return

    def _sdo_transfer(self, request: bytes, index: int, sub: int, what: str) -> c.SdoResponse:
        self.stats.extra["sdo_transfers"] += 1
        self._send(can.Message(arbitration_id=self._ids["sdo_request"], is_extended_id=False, data=request),
                   self.params.sdo_timeout_s)
        deadline = time.monotonic() + self.params.sdo_timeout_s
        rsp_id = self._ids["sdo_response"]
        no_reply = (f"bridge node {self._node}: no SDO response {what} {index:04X}h sub {sub} "
                    f"within {self.params.sdo_timeout_s:g} s")
        while True:
            msg = self._next_frame(deadline, no_reply)
            if msg.arbitration_id != rsp_id:
                self._dispatch(msg, time.monotonic())
                continue
            try:
                rsp = c.parse_sdo_response(msg.data)
            except c.FrameError as exc:
                raise DriverError("device", f"bridge node {self._node}: bad SDO response {what} {index:04X}h sub {sub}: {exc}") from None
            if (rsp.index, rsp.sub) != (index, sub):
                continue
            return rsp

    def _sdo_download(self, index: int, sub: int, value: int, size: int, signed: bool = False) -> None:
        try:
            raw = c.encode_value(value, size, signed)
        except ValueError as exc:
            raise DriverError("config", f"{index:04X}h sub {sub}: {exc}") from None
        rsp = self._sdo_transfer(c.sdo_download_request(index, sub, raw), index, sub, "writing")
        if rsp.kind == "abort":
            raise DriverError("config", f"bridge node {self._node} refused writing {_fmt(value)} to {index:04X}h sub {sub}: "
                                        f"SDO abort 0x{rsp.abort_code:08X} ({c.abort_message(rsp.abort_code)})")
        if rsp.kind != "download":
            raise DriverError("device", f"bridge node {self._node}: unexpected SDO {rsp.kind} response writing {index:04X}h sub {sub}")

    def _sdo_upload(self, index: int, sub: int, signed: bool = False) -> int:
        rsp = self._sdo_transfer(c.sdo_upload_request(index, sub), index, sub, "reading")
        if rsp.kind == "abort":
            raise DriverError("config", f"bridge node {self._node} refused reading {index:04X}h sub {sub}: "
                                        f"SDO abort 0x{rsp.abort_code:08X} ({c.abort_message(rsp.abort_code)})")
        if rsp.kind != "upload":
            raise DriverError("config", f"bridge node {self._node}: {index:04X}h sub {sub} needs a {rsp.kind} SDO transfer "
                                        f"(only expedited transfers are supported)")
        return c.decode_value(rsp.data, signed)

    def _sdo_upload_optional(self, index: int, sub: int) -> int | None:
        """An upload, or None when the bridge has no such object (a smaller module)."""
        rsp = self._sdo_transfer(c.sdo_upload_request(index, sub), index, sub, "reading")
        if rsp.kind == "abort" and rsp.abort_code in (c.ABORT_NO_OBJECT, c.ABORT_NO_SUBINDEX):
            return None
        if rsp.kind != "upload":
            raise DriverError("config", f"bridge node {self._node} refused reading {index:04X}h sub {sub}: "
                                        f"SDO {rsp.kind} 0x{rsp.abort_code:08X} ({c.abort_message(rsp.abort_code)})")
        return c.decode_value(rsp.data)


def _fmt(value: int) -> str:
    return f"{value} (0x{value & 0xFFFF_FFFF:X})" if value > 9 or value < 0 else str(value)
