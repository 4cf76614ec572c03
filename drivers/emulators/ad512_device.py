"""The card's firmware, modelled: protocol state machine, output latch, watchdog, e-stop, sample counter.

No I/O and no clock of its own: the emulator feeds it decoded request frames and the (modelled)
time of each event, and it talks to what is wired to the card through a ``Backplane``:

- ``apply_outputs(ao_codes, do_port)``: the D/A codes and the digital-output port, latched together;
- ``sample_volts() -> list[float]``: the voltage at every analog input AI0…AI7, V;
- ``digital_inputs() -> int``: the digital-input port (bit ESTOP_DI_BIT = 1 while the e-stop chain is closed).

Rules (docs/ad512-protocol.md §4 is the normative text):

- Outputs follow CYCLE requests only while armed, not latched and with the e-stop chain closed;
  otherwise they are held in the safe state: every D/A at code 2048 (0 V), DO port 0x00
  (drive enable low). CONFIGURE, ARM and disarm (ARM 0) put the outputs in the safe state.
- Watchdog: restarted by every valid CYCLE request (a duplicate included) and by ARM. On expiry
  with live outputs (any D/A ≠ 2048 or DO ≠ 0) it forces the safe state and latches
  (ST_WDOG_LATCHED) until the next ARM; on expiry with the outputs already safe there is nothing
  to protect and it just stops until the next cycle (a host may pause between open and its first
  live cycle).
- E-stop chain open: safe state at once, ST_ESTOP_LATCHED until an ARM with the chain closed.
- Duplicate cache: the last executed request (SEQ, TYPE, payload) and its reply. A request equal
  to it is answered with the cached reply and not executed again. IDENTIFY is always executed
  and empties the cache (it starts a session).
- Each executed CYCLE samples the inputs, then latches the new outputs, then increments the
  16-bit sample counter reported in its reply.
"""

from __future__ import annotations

import math
import time
from typing import Callable, Protocol

from sepa.drivers.ad512.codes import ADC_BITS, DAC_BITS, DAC_CODE_MAX, DAC_ZERO_CODE, RANGE_NAMES, adc_field
from sepa.drivers.ad512.params import CARD_N_AI, CARD_N_AO
from sepa.drivers.ad512.protocol import (
    ERR_BAD_LENGTH,
    ERR_BAD_VALUE,
    ERR_ESTOP_OPEN,
    ERR_NOT_CONFIGURED,
    ERR_UNKNOWN_TYPE,
    ESTOP_DI_BIT,
    MSG_ARM,
    MSG_CONFIGURE,
    MSG_CYCLE,
    MSG_IDENTIFY,
    MSG_NAK,
    PROTOCOL_VERSION,
    REPLY,
    ST_APPLIED,
    ST_ARMED,
    ST_CONFIGURED,
    ST_ESTOP_LATCHED,
    ST_ESTOP_OPEN,
    ST_WDOG_LATCHED,
    Frame,
    Identity,
    config_checksum,
    cycle_request_len,
    encode_arm_reply,
    encode_configure_reply,
    encode_cycle_reply,
    encode_frame,
    encode_nak,
)

FIRMWARE_VERSION = (1, 0, 0)
SERIAL_NUMBER = 0x00512001


class Backplane(Protocol):
    def apply_outputs(self, ao_codes: list[int], do_port: int) -> None: ...
    def sample_volts(self) -> list[float]: ...
    def digital_inputs(self) -> int: ...


#: event callback: (event name, time s, fields)
EventSink = Callable[..., None]


class Ad512Device:
    """The card's firmware. ``events(name, t_s, **fields)`` receives: ``outputs`` (ao, do, cause),
    ``watchdog`` (deadline_s, last_request_t_s, timeout_ms), ``estop`` (open), ``armed``,
    ``configured``, ``duplicate``, ``nak``."""

    def __init__(
        self,
        backplane: Backplane,
        events: EventSink | None = None,
        firmware: tuple[int, int, int] = FIRMWARE_VERSION,
        serial_number: int = SERIAL_NUMBER,
    ):
        self.backplane = backplane
        self._events = events or (lambda *a, **k: None)
        self.firmware = firmware
        self.serial_number = serial_number
        self.counts = {
            "requests": 0,
            "cycles": 0,
            "duplicates": 0,
            "naks": 0,
            "watchdog_trips": 0,
            "watchdog_idle_expiries": 0,
            "estop_trips": 0,
            "backplane_errors": 0,
        }
        #: fault hook: the next N cycles repeat the previous sample and counter (firmware bug)
        self.stale_pending = 0
        #: fault hook: CONFIGURE is acknowledged but the power-on ranges stay (a card variant without
        #: programmable ranges); the reply's checksum then tells the host
        self.fixed_ranges = False
        self.reset(time.monotonic())

    # --- state ------------------------------------------------------------------------------
    def reset(self, t_s: float) -> None:
        """Power-on state: default ranges (±10 V), not configured, disarmed, outputs safe."""
        self.ranges = bytearray(CARD_N_AI)
        self.configured = False
        self.armed = False
        self.timeout_ms = 0
        self.deadline_s = math.inf
        self.wdog_latched = False
        self.estop_latched = False
        self.estop_open = False
        self.ao = [DAC_ZERO_CODE] * CARD_N_AO
        self.do = 0
        self.counter = 0
        self.last_fields: list[int] = []
        self.last_request_t_s: float | None = None
        self._cache_key: tuple | None = None
        self._cache_reply = b""
        self._push_outputs(t_s, "reset")

    @property
    def outputs_live(self) -> bool:
        return self.do != 0 or any(c != DAC_ZERO_CODE for c in self.ao)

    @property
    def checksum(self) -> int:
        return config_checksum(bytes(self.ranges))

    def status(self) -> int:
        s = 0
        if self.armed:
            s |= ST_ARMED
        if self.wdog_latched:
            s |= ST_WDOG_LATCHED
        if self.estop_open:
            s |= ST_ESTOP_OPEN
        if self.estop_latched:
            s |= ST_ESTOP_LATCHED
        if self.configured:
            s |= ST_CONFIGURED
        return s

    def identity(self) -> Identity:
        return Identity(
            PROTOCOL_VERSION,
            self.firmware,
            CARD_N_AI,
            CARD_N_AO,
            8,
            8,
            ADC_BITS,
            DAC_BITS,
            self.checksum,
            self.serial_number,
        )

    def next_deadline_s(self) -> float:
        """When poll() next has something to do (the watchdog), s; inf if nothing is pending."""
        return self.deadline_s if self.armed and not self.wdog_latched else math.inf

    # --- outputs ------------------------------------------------------------------------------
    def _push_outputs(self, t_s: float, cause: str) -> None:
        self.backplane.apply_outputs(list(self.ao), self.do)
        self._events("outputs", t_s, ao=list(self.ao), do=self.do, cause=cause)

    def _go_safe(self, t_s: float, cause: str) -> None:
        if self.outputs_live:
            self.ao = [DAC_ZERO_CODE] * CARD_N_AO
            self.do = 0
            self._push_outputs(t_s, cause)

    # --- time ---------------------------------------------------------------------------------
    def poll(self, t_s: float) -> None:
        """Advance to t_s: e-stop chain and watchdog."""
        open_now = not (self.backplane.digital_inputs() >> ESTOP_DI_BIT) & 1
        if open_now != self.estop_open:
            self.estop_open = open_now
            self._events("estop", t_s, open=open_now)
            if open_now:
                self.estop_latched = True
                self.counts["estop_trips"] += 1
                self._go_safe(t_s, "estop")
        if self.armed and not self.wdog_latched and t_s >= self.deadline_s:
            if self.outputs_live:
                self.wdog_latched = True
                self.counts["watchdog_trips"] += 1
                self._events(
                    "watchdog",
                    t_s,
                    deadline_s=self.deadline_s,
                    last_request_t_s=self.last_request_t_s,
                    timeout_ms=self.timeout_ms,
                )
                self._go_safe(t_s, "watchdog")
            else:
                self.counts["watchdog_idle_expiries"] += 1
                self.deadline_s = math.inf

    # --- requests -----------------------------------------------------------------------------
    def handle(self, frame: Frame, t_s: float) -> bytes:
        """Execute (or answer from the cache) one request received completely at t_s. → reply frame."""
        self.counts["requests"] += 1
        self.poll(t_s)
        key = (frame.seq, frame.mtype, frame.payload)
        if frame.mtype != MSG_IDENTIFY and key == self._cache_key:
            self.counts["duplicates"] += 1
            self._events("duplicate", t_s, seq=frame.seq, type=frame.mtype)
            if frame.mtype == MSG_CYCLE:
                self._restart_watchdog(t_s)
            return self._cache_reply
        mtype, payload = frame.mtype, frame.payload
        if mtype == MSG_IDENTIFY:
            self._cache_key = None
            return encode_frame(frame.seq, MSG_IDENTIFY | REPLY, self.identity().encode())
        if mtype == MSG_CYCLE:
            reply = self._cycle(frame.seq, payload, t_s)
        elif mtype == MSG_CONFIGURE:
            reply = self._configure(frame.seq, payload, t_s)
        elif mtype == MSG_ARM:
            reply = self._arm(frame.seq, payload, t_s)
        else:
            reply = self._nak(frame.seq, mtype, ERR_UNKNOWN_TYPE, 0, t_s)
        self._cache_key = key
        self._cache_reply = reply
        return reply

    def _nak(self, seq: int, mtype: int, error: int, detail: int, t_s: float) -> bytes:
        self.counts["naks"] += 1
        self._events("nak", t_s, type=mtype, error=error, detail=detail)
        return encode_frame(seq, MSG_NAK, encode_nak(mtype, error, detail))

    def _restart_watchdog(self, t_s: float) -> None:
        self.last_request_t_s = t_s
        if self.armed and not self.wdog_latched:
            self.deadline_s = t_s + self.timeout_ms * 1e-3

    def _cycle(self, seq: int, payload: bytes, t_s: float) -> bytes:
        if len(payload) != cycle_request_len(CARD_N_AO):
            return self._nak(seq, MSG_CYCLE, ERR_BAD_LENGTH, len(payload), t_s)
        codes = [payload[2 * i] | payload[2 * i + 1] << 8 for i in range(CARD_N_AO)]
        for i, c in enumerate(codes):
            if c > DAC_CODE_MAX:
                return self._nak(seq, MSG_CYCLE, ERR_BAD_VALUE, i, t_s)
        do_port, mask = payload[2 * CARD_N_AO], payload[2 * CARD_N_AO + 1]
        if not self.configured:
            return self._nak(seq, MSG_CYCLE, ERR_NOT_CONFIGURED, 0, t_s)
        # 1. sample
        if self.stale_pending > 0 and self.last_fields:
            self.stale_pending -= 1
            fields = self.last_fields
        else:
            volts = self.backplane.sample_volts()
            ranges = self.ranges
            fields = [adc_field(volts[ch], RANGE_NAMES[ranges[ch]]) for ch in range(CARD_N_AI) if mask >> ch & 1]
            self.counter = (self.counter + 1) & 0xFFFF
            self.last_fields = fields
        self.counts["cycles"] += 1
        # 2. latch the outputs (both D/A and DO together)
        status = self.status()
        if self.armed and not self.wdog_latched and not self.estop_latched and not self.estop_open:
            if codes != self.ao or do_port != self.do:
                self.ao = codes
                self.do = do_port
                self._push_outputs(t_s, "cycle")
            status |= ST_APPLIED
        self._restart_watchdog(t_s)
        return encode_frame(
            seq, MSG_CYCLE | REPLY, encode_cycle_reply(status, self.backplane.digital_inputs(), self.counter, fields)
        )

    def _configure(self, seq: int, payload: bytes, t_s: float) -> bytes:
        if len(payload) != CARD_N_AI:
            return self._nak(seq, MSG_CONFIGURE, ERR_BAD_LENGTH, len(payload), t_s)
        for ch, code in enumerate(payload):
            if code not in RANGE_NAMES:
                return self._nak(seq, MSG_CONFIGURE, ERR_BAD_VALUE, ch, t_s)
        self.armed = False
        self.deadline_s = math.inf
        self._go_safe(t_s, "configure")
        if not self.fixed_ranges:
            self.ranges = bytearray(payload)
        self.configured = True
        self._events("configured", t_s, ranges=[RANGE_NAMES[c] for c in self.ranges], checksum=self.checksum)
        return encode_frame(seq, MSG_CONFIGURE | REPLY, encode_configure_reply(self.status(), self.checksum))

    def _arm(self, seq: int, payload: bytes, t_s: float) -> bytes:
        if len(payload) != 2:
            return self._nak(seq, MSG_ARM, ERR_BAD_LENGTH, len(payload), t_s)
        timeout_ms = payload[0] | payload[1] << 8
        if timeout_ms == 0:
            self.armed = False
            self.timeout_ms = 0
            self.deadline_s = math.inf
            self._go_safe(t_s, "disarm")
            self._events("armed", t_s, timeout_ms=0)
            return encode_frame(seq, MSG_ARM | REPLY, encode_arm_reply(self.status(), 0))
        if not self.configured:
            return self._nak(seq, MSG_ARM, ERR_NOT_CONFIGURED, 0, t_s)
        if self.estop_open:
            return self._nak(seq, MSG_ARM, ERR_ESTOP_OPEN, 0, t_s)
        self._go_safe(t_s, "arm")
        self.armed = True
        self.timeout_ms = timeout_ms
        self.wdog_latched = False
        self.estop_latched = False
        self.deadline_s = t_s + timeout_ms * 1e-3
        self._events("armed", t_s, timeout_ms=timeout_ms)
        return encode_frame(seq, MSG_ARM | REPLY, encode_arm_reply(self.status(), timeout_ms))
