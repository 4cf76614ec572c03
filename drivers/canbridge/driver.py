"""``CanBridgeDriver``: the DAQ path through a CiA 401 analog I/O module on CAN (python-can).

open() (the daemon is the NMT master; docs/canbridge.md lists every frame and object):
  1. NMT *reset communication* to the bridge, wait for its boot-up (pre-operational, default
     communication objects, a latched heartbeat error cleared);
  2. check 1000h: a CiA 401 device with analog inputs and outputs;
  3. SDO configuration (``module_setup.configure_module``): read first, write only what differs.
     SYNC COB-ID (1005h); the analog-input TPDO(s) *synchronous* (1800h+n sub 2 = 1: CiA 401
     analog inputs are event-driven by default) and mapped to the configured 6401h entries;
     RPDO1 = 6200h sub 1 (digital outputs), RPDO2 = the 6411h entries, both asynchronous (255);
     a fixed mapping that matches is kept, one that differs refused naming found vs needed;
     unused PDOs invalidated; error behaviour (1029h) and output error values (6206h/6207h,
     6443h/6444h: every output 0, drive enable low) — refused when missing unless
     ``accept_module_fault_defaults`` (then each is a warning in ``driver.warnings``); outputs 0;
     the dead-man: heartbeat consumer of the daemon's heartbeat (1016h sub 1) with the bridge's
     producer (1017h), or node guarding (100Ch/100Dh) on a module without 1016h;
  4. verification: every value written is read back by SDO upload; any difference →
     ``DriverError('config')``;
  5. NMT *start*, and wait for the bridge's heartbeat (or guard answer) reporting operational;
  6. link self-check: ``link_check_syncs`` SYNC → TPDO round trips, refused when even the fastest
     takes more than ``max_round_trip_share`` of the control period; the figures are
     ``driver.link_check``.

With node guarding the guard request (an RTR on 0x700 + node) takes the place of the daemon's
heartbeat; requests are sent from NMT start on, but the life time factor (100Dh) stays 0 until the
first ``write()`` sends it (an SDO download acknowledged in the cycle), so the module's life
guarding arms when the loop starts, as the heartbeat consumer does. The module's answers are the
bridge's liveness (requests unanswered for ``bridge_heartbeat_timeout_ms`` → ``DriverError('link')``;
1017h is set to 0: CiA 301 runs one or the other).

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

from sepa.drivers.base import (
    DaqDriver,
    DriverConfigError,
    DriverDeviceFault,
    DriverDisconnected,
    DriverError,
    DriverLinkError,
    DriverTimeout,
    InputSample,
    clamp_card_units,
    driver_error,
    link_budget,
    round_trip_figures,
)
from sepa.drivers.canbridge import cia401 as c
from sepa.drivers.canbridge.bustime import worst_case_frame_bits
from sepa.drivers.canbridge.module_setup import DEAD_MAN_NODE_GUARDING, SdoAccess, configure_module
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
        raise DriverDisconnected(f"cannot open CAN interface {interface!r} channel {channel!r}: {exc}") from None


class CanBridgeDriver(DaqDriver):
    """Host side of the CAN I/O bridge (config ``daq.backend = "canbridge"``).

    params: ``[daq.canbridge]``; interface/channel: ``daq.interface``/``daq.channel``; emulator:
    an optional :class:`sepa.drivers.emulators.canbridge.BridgeEmulator` this driver starts at
    ``open()`` and stops at ``close()`` (``daq.emulate_bridge``).
    """

    name = "canbridge"

    def __init__(
        self,
        params: CanBridgeParams,
        interface: str = "virtual",
        channel: str = "sepa0",
        *,
        emulator=None,
        bus_kwargs: dict | None = None,
        rate_hz: float | None = None,
    ):
        super().__init__()
        self.params = params
        self.rate_hz = rate_hz
        #: after open(): the link self-check's figures (JSON-able), None before
        self.link_check: dict | None = None
        #: after open(): what was accepted but is not configured (logged as warning events)
        self.warnings: list[str] = []
        #: after open(): the module's dead-man on the daemon (module_setup.DEAD_MAN_*)
        self.dead_man: str | None = None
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
        self._hb_msg = can.Message(
            arbitration_id=ids["daemon_heartbeat"], is_extended_id=False, data=c.heartbeat(c.STATE_OPERATIONAL)
        )
        self._heartbeat_msg = self._hb_msg
        # node guarding (a module without 1016h): the guard request replaces the daemon's heartbeat
        self._guard_msg = can.Message(
            arbitration_id=ids["bridge_heartbeat"], is_extended_id=False, is_remote_frame=True, dlc=1
        )
        self._guarding = False
        self._ao_msg = can.Message(
            arbitration_id=ids["rpdo_ao"], is_extended_id=False, data=bytes(2 * params.n_analog_outputs)
        )
        self._do_msg = can.Message(arbitration_id=ids["rpdo_do"], is_extended_id=False, data=bytes(1))
        self._bus: can.BusABC | None = None
        self._reset_runtime()

    def _reset_runtime(self) -> None:
        self._latched: DriverError | None = None
        self._guarding = False
        self._hb_msg = self._heartbeat_msg
        self._guard_factor = 0  # node guarding: life time factor the first write() sets
        self._guard_arm_deadline: float | None = None  # its SDO download sent, not yet acknowledged
        self._guard_unanswered_since: float | None = None
        self._guard_factor_sent = 0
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
        self.stats.extra = {
            "rtt_p50_s": math.nan,
            "rtt_p99_s": math.nan,
            "rtt_max_s": math.nan,
            "error_frames": 0,
            "error_score": 0,
            "late_tpdo": 0,
            "emcy": 0,
            "heartbeats_sent": 0,
            "bridge_heartbeats": 0,
            "sdo_transfers": 0,
            "open_s": math.nan,
            "bridge_state": c.state_name(c.STATE_BOOTUP),
        }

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
            self._started = False  # the bridge's pre-operational answer is expected now
            try:
                self._bus.send(
                    can.Message(
                        arbitration_id=c.NMT_COB_ID,
                        is_extended_id=False,
                        data=c.nmt_command(c.NMT_ENTER_PRE_OPERATIONAL, self._node),
                    ),
                    timeout=_SAFE_SEND_TIMEOUT_S,
                )
                if self._guarding:
                    self._sdo_download(c.OD_GUARD_TIME, 0, 0, 2)  # life guarding off
                else:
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
            raise DriverDisconnected("canbridge driver is not open: call open() first")
        if self._latched is not None:
            raise DriverError(self._latched.kind, self._latched.message)
        now = time.monotonic()
        self._drain(now)
        if self._guarding:
            self._check_guarding(now)
        elif now - self._bridge_hb_t > self._bridge_timeout_s:
            self._latch(
                "link",
                f"bridge node {self._node} heartbeat lost: none for {1e3 * (now - self._bridge_hb_t):.0f} ms "
                f"(bridge_heartbeat_timeout_ms = {self.params.bridge_heartbeat_timeout_ms})",
            )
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
                raise DriverTimeout(
                    f"no analog-input TPDO {', '.join(missing)} from bridge node {self._node} "
                    f"within {1e3 * timeout_s:.1f} ms of SYNC"
                )
            try:
                msg = bus.recv(remaining)
            except can.CanError as exc:
                raise self._bus_failed(exc) from None
            if msg is None:
                continue
            slot = self._dispatch(msg, time.monotonic())
            if slot >= 0:
                if len(msg.data) < self._tpdo_structs[slot].size:
                    self._latch(
                        "device",
                        f"bridge node {self._node} TPDO 0x{msg.arbitration_id:03X} has {len(msg.data)} "
                        f"data bytes, {self._tpdo_structs[slot].size} mapped",
                    )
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
            raise DriverDisconnected("canbridge driver is not open: call open() first")
        if self._latched is not None:
            raise DriverError(self._latched.kind, self._latched.message)
        values = card_units.tolist() if isinstance(card_units, np.ndarray) else list(card_units)
        n = self.n_analog_outputs
        if len(values) != n:
            raise DriverConfigError(
                f"canbridge: write got {len(values)} analog outputs, the bridge is configured for {n}"
            )
        counts = [0] * n
        k = self._out_counts_per_v * 10.0
        for i, x in enumerate(values):
            counts[i] = c.volts_to_counts(clamp_card_units(float(x))[0], k)
        self._ao_struct.pack_into(self._ao_msg.data, 0, *counts)
        enable = bool(drive_enable)
        self._do_msg.data[0] = self._de_mask if enable else 0
        now = time.monotonic()
        if self._guard_factor:
            self._arm_life_guarding(now)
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
            err = DriverDisconnected(f"CAN bus {self.interface}:{self.channel} is gone: {exc}")
        else:
            err = DriverLinkError(f"CAN bus {self.interface}:{self.channel} failed: {exc}")
        self._latched = err
        return err

    def _heartbeat(self, now: float) -> None:
        if self._guarding and self._guard_unanswered_since is None:
            self._guard_unanswered_since = now
        self._send(self._hb_msg, 0.01)
        self.stats.extra["heartbeats_sent"] += 1
        self._hb_next += self._hb_period_s
        if self._hb_next <= now:
            self._hb_next = now + self._hb_period_s

    # --- node guarding (a module without 1016h) ---------------------------------------------------
    def _check_guarding(self, now: float) -> None:
        """The bridge's liveness under node guarding: guard requests unanswered for longer than
        ``bridge_heartbeat_timeout_ms`` → DriverError('link'); the life time factor's SDO
        download unacknowledged as long → DriverError('device')."""
        since = self._guard_unanswered_since
        if since is not None and now - since > self._bridge_timeout_s:
            self._latch(
                "link",
                f"bridge node {self._node} does not answer node guarding: no answer for "
                f"{1e3 * (now - since):.0f} ms (bridge_heartbeat_timeout_ms = {self.params.bridge_heartbeat_timeout_ms})",
            )
        if self._guard_arm_deadline is not None and now > self._guard_arm_deadline:
            self._latch(
                "device",
                f"bridge node {self._node} did not acknowledge 100Dh (life time factor "
                f"{self._guard_factor_sent}) within {self.params.bridge_heartbeat_timeout_ms} ms: its life "
                f"guarding, the dead-man on the daemon, is not armed",
            )

    def _arm_life_guarding(self, now: float) -> None:
        """First write(): the life time factor, by an expedited SDO download sent without waiting
        (acknowledged through :meth:`_dispatch`); the module arms at the next guard request."""
        factor, self._guard_factor = self._guard_factor, 0
        req = c.sdo_download_request(c.OD_LIFE_TIME_FACTOR, 0, c.encode_value(factor, 1))
        self._send(can.Message(arbitration_id=self._ids["sdo_request"], is_extended_id=False, data=req), 0.01)
        self._guard_arm_deadline = now + self._bridge_timeout_s
        self._guard_factor_sent = factor

    def _on_life_guarding_ack(self, msg: can.Message) -> None:
        try:
            rsp = c.parse_sdo_response(msg.data)
        except c.FrameError:
            return
        if (rsp.index, rsp.sub) != (c.OD_LIFE_TIME_FACTOR, 0):
            return
        self._guard_arm_deadline = None
        if rsp.kind == "abort":
            self._latch(
                "config",
                f"bridge node {self._node} refused the life time factor 100Dh = {self._guard_factor_sent}: "
                f"SDO abort 0x{rsp.abort_code:08X} ({c.abort_message(rsp.abort_code)})",
            )
        self.stats.extra["life_guarding"] = (
            f"armed: {self.params.daemon_heartbeat_period_ms} ms × {self._guard_factor_sent}"
        )

    def _latch(self, kind: str, message: str) -> None:
        self._latched = driver_error(kind, message)
        raise self._latched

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
        if aid == ids["sdo_response"] and self._guard_arm_deadline is not None:
            self._on_life_guarding_ack(msg)
            return -1
        if aid == ids["bridge_heartbeat"] and len(msg.data) == 1:
            self._bridge_hb_t = now
            self._guard_unanswered_since = None
            self._bridge_state = state = msg.data[0] & 0x7F
            self.stats.extra["bridge_heartbeats"] += 1
            if self._bus.state == can.BusState.ERROR:  # interfaces that report it (pcan, kvaser, …)
                self._latch(
                    "link", f"CAN bus-off on {self.interface}:{self.channel}: the interface reports BusState.ERROR"
                )
            if state != c.STATE_OPERATIONAL and self._started:
                self._latch(
                    "device",
                    f"bridge node {self._node} reports {c.state_name(state)}, not operational: "
                    f"it ignores the outputs (heartbeat consumer timeout, reset or NMT command)",
                )
        elif aid == ids["emcy"] and len(msg.data) == 8:
            code, reg = c.parse_emcy(msg.data)
            if code != c.EMCY_NO_ERROR:
                self.stats.extra["emcy"] += 1
                if self._started:
                    self._latch(
                        "device",
                        f"bridge node {self._node} EMCY 0x{code:04X} ({c.emcy_description(code)}), "
                        f"error register 0x{reg:02X}",
                    )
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
            self._latch(
                "link",
                f"{ex['error_frames']} CAN error frames on {self.interface}:{self.channel}: error score "
                f"{self._error_score} reached error_frame_limit {self.params.error_frame_limit} (last: {what})",
            )

    # --- configuration (open) ------------------------------------------------------------------------
    _started = False

    def _configure(self) -> None:
        p = self.params
        node = self._node
        self._started = False
        self._drain_quiet()
        self._nmt(c.NMT_RESET_COMMUNICATION)
        self._wait_heartbeat(
            c.STATE_BOOTUP,
            p.boot_timeout_s,
            f"bridge node {node} did not boot up within {p.boot_timeout_s:g} s of NMT reset communication "
            f"(is it on {self.interface}:{self.channel} with node id {node}, at the same bitrate?)",
        )
        dev = self._sdo_upload(c.OD_DEVICE_TYPE, 0)
        need = c.DEVICE_TYPE_ANALOG_IN | c.DEVICE_TYPE_ANALOG_OUT | c.DEVICE_TYPE_DIGITAL_OUT
        if dev & 0xFFFF != c.PROFILE_401 or dev & need != need:
            raise DriverConfigError(
                f"bridge node {node}: device type 1000h = 0x{dev:08X} is not a CiA 401 module with "
                f"analog inputs, analog outputs and digital outputs (expected profile 401, bits 17…19)"
            )
        self.warnings = []
        setup = configure_module(SdoAccess(self._sdo_read_or_none, self._sdo_try_download), p, node)
        self.warnings = list(setup.warnings)
        self.dead_man = setup.dead_man
        expected: dict[tuple[int, int], tuple[int, bool, str]] = {}
        for index, sub, value, _size, signed, what in setup.written:
            expected[(index, sub)] = (value, signed, what)
        for (index, sub), (value, signed, what) in expected.items():
            got = self._sdo_upload(index, sub, signed)
            if got != value:
                raise DriverConfigError(
                    f"bridge node {node}: {index:04X}h sub {sub} ({what}) reads back "
                    f"{_fmt(got)}, expected {_fmt(value)}: the bridge did not take the configuration"
                )
        self._nmt(c.NMT_START)
        self._started = True
        if setup.dead_man == DEAD_MAN_NODE_GUARDING:
            # guard requests from now on, their answers the bridge's liveness; the module's life
            # guarding stays off (100Dh = 0) until the first write() sends the factor
            self._guarding = True
            self._hb_msg = self._guard_msg
            self._hb_armed = True  # guard requests from now on; life guarding is still off
            self._hb_next = time.monotonic()
            self._guard_factor = setup.life_time_factor
        self._wait_heartbeat(
            c.STATE_OPERATIONAL,
            self._bridge_timeout_s,
            f"bridge node {node} did not report operational within {self._bridge_timeout_s * 1e3:.0f} ms of NMT start",
        )
        self._link_self_check()

    def _link_self_check(self) -> None:
        """SYNC → TPDO round trips, ``link_check_syncs`` of them; refuse a link whose *fastest*
        round trip takes more than ``max_round_trip_share`` of the control period (the fastest is
        the link's own time: a busy host only adds to it, and the loop's timing guards judge
        that). Sets ``link_check``."""
        p = self.params
        n = p.link_check_syncs
        tpdo_bytes = [2 * len(subs) for _, _, subs in self._groups]
        bits = worst_case_frame_bits(0) + sum(worst_case_frame_bits(b) for b in tpdo_bytes)
        wire_s = bits / p.bitrate_bit_s
        check: dict = {
            "backend": "canbridge",
            "syncs": n,
            "bitrate_bit_s": p.bitrate_bit_s,
            "expected_wire_s": wire_s,
            "dead_man": self.dead_man,
            "verdict": "not measured",
        }
        check.update(link_budget(self.rate_hz, p.max_round_trip_share))
        self.link_check = check
        if n == 0:
            return
        rtts = []
        try:
            for _ in range(n):
                self.read(p.sdo_timeout_s)
                rtts.append(self.stats.round_trip_s_last)
        except DriverError as exc:
            raise DriverError(
                exc.kind, f"link self-check at open(): {exc.message} (the {n} SYNCs of daq.canbridge.link_check_syncs)"
            ) from None
        check.update(round_trip_figures(rtts), verdict="ok")
        fastest, median, slowest = check["round_trip_min_s"], check["round_trip_p50_s"], check["round_trip_max_s"]
        implied = bits / fastest if fastest > 0 else None
        check["implied_bitrate_max_bit_s"] = implied
        # the check's cycles are not the loop's
        self.stats.cycles = 0
        self._rtt_n = self._rtt_i = 0
        self.stats.round_trip_s_last = 0.0
        if self.rate_hz and fastest > check["budget_s"]:
            check["verdict"] = "refused"
            raise DriverConfigError(
                (
                    f"link self-check: the SYNC → TPDO round trip to bridge node {self._node} takes {1e3 * fastest:.2f} ms "
                    f"at best (fastest of {n}; median {1e3 * median:.2f} ms, slowest {1e3 * slowest:.2f} ms), more than "
                    f"{p.max_round_trip_share:.0%} of the {1e3 / self.rate_hz:.3g} ms period at {self.rate_hz:g} Hz "
                    f"({1e3 * check['budget_s']:.2f} ms). SYNC + input TPDO(s) are {bits} bits, {1e3 * wire_s:.3f} ms at "
                    f"daq.canbridge.bitrate_bit_s = {p.bitrate_bit_s}; the measured time means a bus of at most "
                    f"{implied / 1e3:.0f} kbit/s, or a slow module or busy host. Check the bus bitrate (the adapter's and "
                    f"daq.canbridge.bitrate_bit_s), or lower loop.rate_hz, or raise daq.canbridge.max_round_trip_share"
                )
            )

    def _sdo_read_or_none(self, index: int, sub: int, signed: bool = False) -> int | None:
        rsp = self._sdo_transfer(c.sdo_upload_request(index, sub), index, sub, "reading")
        if rsp.kind == "abort" and rsp.abort_code in (c.ABORT_NO_OBJECT, c.ABORT_NO_SUBINDEX):
            return None
        if rsp.kind == "abort":
            raise DriverConfigError(
                f"bridge node {self._node} refused reading {index:04X}h sub {sub}: "
                f"SDO abort 0x{rsp.abort_code:08X} ({c.abort_message(rsp.abort_code)})"
            )
        if rsp.kind != "upload":
            raise DriverConfigError(
                f"bridge node {self._node}: {index:04X}h sub {sub} needs a {rsp.kind} SDO transfer "
                f"(only expedited transfers are supported)"
            )
        return c.decode_value(rsp.data, signed)

    def _sdo_try_download(self, index: int, sub: int, value: int, size: int, signed: bool = False) -> int:
        """An SDO download: 0, or the abort code that refused it. Raises DriverError otherwise."""
        rsp = self._sdo_transfer(
            c.sdo_download_request(index, sub, c.encode_value(value, size, signed)), index, sub, "writing"
        )
        if rsp.kind == "abort":
            return rsp.abort_code
        if rsp.kind != "download":
            raise DriverDeviceFault(
                f"bridge node {self._node}: unexpected SDO {rsp.kind} response writing {index:04X}h sub {sub}"
            )
        return 0

    def _nmt(self, command: int) -> None:
        self._send(
            can.Message(arbitration_id=c.NMT_COB_ID, is_extended_id=False, data=c.nmt_command(command, self._node)),
            self.params.sdo_timeout_s,
        )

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
                raise DriverTimeout(timeout_message)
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
            if self._guarding and time.monotonic() >= self._hb_next:
                self._heartbeat(time.monotonic())  # node guarding: the answer is the state
            wait_until = min(deadline, self._hb_next) if self._guarding else deadline
            try:
                msg = self._next_frame(wait_until, message)
            except DriverError as exc:
                if exc.kind == "timeout" and time.monotonic() < deadline:
                    continue
                raise
            if msg.arbitration_id == hb and len(msg.data) == 1 and msg.data[0] & 0x7F == state:
                self._bridge_hb_t = time.monotonic()
                self._guard_unanswered_since = None
                self._bridge_state = state
                return

    def _sdo_transfer(self, request: bytes, index: int, sub: int, what: str) -> c.SdoResponse:
        self.stats.extra["sdo_transfers"] += 1
        self._send(
            can.Message(arbitration_id=self._ids["sdo_request"], is_extended_id=False, data=request),
            self.params.sdo_timeout_s,
        )
        deadline = time.monotonic() + self.params.sdo_timeout_s
        rsp_id = self._ids["sdo_response"]
        no_reply = (
            f"bridge node {self._node}: no SDO response {what} {index:04X}h sub {sub} "
            f"within {self.params.sdo_timeout_s:g} s"
        )
        while True:
            msg = self._next_frame(deadline, no_reply)
            if msg.arbitration_id != rsp_id:
                self._dispatch(msg, time.monotonic())
                continue
            try:
                rsp = c.parse_sdo_response(msg.data)
            except c.FrameError as exc:
                raise DriverDeviceFault(
                    f"bridge node {self._node}: bad SDO response {what} {index:04X}h sub {sub}: {exc}"
                ) from None
            if (rsp.index, rsp.sub) != (index, sub):
                continue
            return rsp

    def _sdo_download(self, index: int, sub: int, value: int, size: int, signed: bool = False) -> None:
        try:
            raw = c.encode_value(value, size, signed)
        except ValueError as exc:
            raise DriverConfigError(f"{index:04X}h sub {sub}: {exc}") from None
        rsp = self._sdo_transfer(c.sdo_download_request(index, sub, raw), index, sub, "writing")
        if rsp.kind == "abort":
            raise DriverConfigError(
                f"bridge node {self._node} refused writing {_fmt(value)} to {index:04X}h sub {sub}: "
                f"SDO abort 0x{rsp.abort_code:08X} ({c.abort_message(rsp.abort_code)})"
            )
        if rsp.kind != "download":
            raise DriverDeviceFault(
                f"bridge node {self._node}: unexpected SDO {rsp.kind} response writing {index:04X}h sub {sub}"
            )

    def _sdo_upload(self, index: int, sub: int, signed: bool = False) -> int:
        rsp = self._sdo_transfer(c.sdo_upload_request(index, sub), index, sub, "reading")
        if rsp.kind == "abort":
            raise DriverConfigError(
                f"bridge node {self._node} refused reading {index:04X}h sub {sub}: "
                f"SDO abort 0x{rsp.abort_code:08X} ({c.abort_message(rsp.abort_code)})"
            )
        if rsp.kind != "upload":
            raise DriverConfigError(
                f"bridge node {self._node}: {index:04X}h sub {sub} needs a {rsp.kind} SDO transfer "
                f"(only expedited transfers are supported)"
            )
        return c.decode_value(rsp.data, signed)


def _fmt(value: int) -> str:
    return f"{value} (0x{value & 0xFFFF_FFFF:X})" if value > 9 or value < 0 else str(value)
