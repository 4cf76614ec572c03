"""``Ad512Driver``: the AD512-class card behind its microcontroller, over a serial/USB link.

One control cycle is one round trip, done by ``read()``:

    read():  CYCLE request carrying the outputs set by the previous write()
             → the card latches both D/A codes and the digital outputs together (double
               buffering) and samples every selected input in the same instant
             ← reply: the input codes, the digital inputs, the card's sample counter, its status
    write(): converts and stores the outputs for the next read() — no I/O — except that a
             drive-enable high → low transition is sent at once (the safe state never waits).

Why this way round (and not "write() sends, read() returns the previous reply"): the inputs a
controller computes from are always sampled in the current cycle, a round trip before the
computation, never a cycle earlier; sampling and output updates both happen at the cycle's
deadline wake-up, so their timing is as regular as the loop's wake-ups and not jittered by the
compute time; and the actuation delay is a constant one period (the classic "compute in period
k, output at the start of k+1" scheme). The price — outputs take effect a period after they are
computed — is the same one-period delay the other order has (there it sits on the inputs).

Stale inputs are impossible to miss: the card's sample counter must advance on every reply
(an unchanged counter raises DriverError('device')), each reply belongs to exactly one request
(SEQ), and a retransmitted request is answered from the card's cache, never executed twice.

Failures are DriverError (never a serial exception): ``timeout``, ``link``, ``disconnected``,
``estop`` (the chain opened since arming), ``device`` (watchdog fired, NAK, stale counter,
card reset), ``config`` (identity or configuration checksum mismatch). An open e-stop chain is
reported as ``InputSample.estop_open`` so the loop's estop guard trips by name.

Units: card units −1…+1 (±10 V) out, volts in, seconds.
"""

from __future__ import annotations

import math
import time

import numpy as np

from sepa.drivers.ad512.codes import ADC_BITS, DAC_BITS, DAC_ZERO_CODE, RANGES, units_to_dac_code
from sepa.drivers.ad512.params import CARD_N_AI, CARD_N_AO, Ad512Params
from sepa.drivers.ad512.protocol import (
    ERR_ESTOP_OPEN,
    MSG_ARM,
    MSG_CONFIGURE,
    MSG_CYCLE,
    MSG_IDENTIFY,
    MSG_NAK,
    PROTOCOL_VERSION,
    ST_APPLIED,
    ST_ARMED,
    ST_ESTOP_LATCHED,
    ST_ESTOP_OPEN,
    ST_WDOG_LATCHED,
    CycleCodec,
    Frame,
    Identity,
    ProtocolError,
    config_checksum,
    decode_arm_reply,
    decode_configure_reply,
    decode_nak,
    describe_nak,
    encode_arm,
    encode_configure,
)
from sepa.drivers.ad512.transport import Ad512Link
from sepa.drivers.base import (
    DaqDriver,
    DriverConfigError,
    DriverDeviceFault,
    DriverDisconnected,
    DriverError,
    DriverEstop,
    DriverLinkError,
    InputSample,
    driver_error,
    link_budget,
    round_trip_figures,
)

#: Percentiles of the round-trip time are refreshed every this many cycles (and by refresh_stats()).
_PERCENTILE_EVERY = 128


class Ad512Driver(DaqDriver):
    """The ``ad512`` backend. ``port``: serial device path; ``rate_hz``: the control rate (checked
    against what the link sustains; None skips the check)."""

    name = "ad512"
    n_analog_inputs = CARD_N_AI

    def __init__(self, params: Ad512Params, port: str, rate_hz: float | None = None):
        super().__init__()
        if not isinstance(port, str) or not port:
            raise DriverConfigError(f"ad512: daq.port must name the serial device (e.g. /dev/ttyUSB0), got {port!r}")
        if rate_hz is not None:
            if not (isinstance(rate_hz, (int, float)) and math.isfinite(rate_hz) and rate_hz > 0):
                raise DriverConfigError(f"ad512: rate_hz must be a positive finite number, got {rate_hz!r}")
            try:
                params.check_rate(float(rate_hz))
            except ValueError as exc:
                raise DriverConfigError(f"ad512: loop.rate_hz {rate_hz:g} Hz: {exc}") from None
        self.params = params
        self.port = port
        self.rate_hz = rate_hz
        self.n_analog_outputs = len(params.ao_channels)
        self.warnings: list[str] = []
        #: after open(): the link self-check's figures (JSON-able), None before
        self.link_check: dict | None = None
        self.identity: Identity | None = None
        self.link = Ad512Link(port, params)
        self._codec = CycleCodec(CARD_N_AO, params.ai_channels)
        self._ao_channels = tuple(params.ao_channels)
        self._enable_mask = 1 << params.drive_enable_bit
        self._expected_checksum = config_checksum(params.range_codes)
        # per sampled channel: (index in volts, bipolar, volts per code)
        decode = []
        for ch in params.ai_channels:
            _, bipolar, fs = RANGES[params.input_ranges[ch]]
            decode.append((ch, bipolar, (fs / 2048.0) if bipolar else (fs / 4096.0)))
        self._decode = tuple(decode)
        self._nan_volts = np.full(CARD_N_AI, np.nan)  # channels not sampled read NaN
        self._budget_s = params.request_timeout_s * (1 + params.max_retries)
        self._open = False
        self._reset_cycle_state()
        # counters beyond DriverStats' own
        self.stale_samples = 0
        self.skipped_samples = 0
        self.naks = 0
        self.device_status = 0

    def _reset_cycle_state(self) -> None:
        self._ao_codes = [DAC_ZERO_CODE] * CARD_N_AO
        self._do = 0
        self._sent_enable = False
        self._last_raw_counter: int | None = None
        self._counter = 0

    # --- lifecycle -----------------------------------------------------------------------------------
    def open(self) -> None:
        """Open the port; IDENTIFY, CONFIGURE (checksum verified) and ARM the card's watchdog.

        Raises DriverError: disconnected/link (port), timeout, config (identity or checksum), estop
        (chain open: the card refuses to arm), device (NAK).
        """
        if self._open:
            return
        self.warnings = self.link.open()
        try:
            self.identity = self._identify()
            self._configure()
            self._reset_cycle_state()
            self._arm(self.params.watchdog_timeout_ms)
            self._link_self_check()
        except BaseException:
            self.link.close()
            raise
        self._open = True
        self._refresh_stats(percentiles=True)

    def _link_self_check(self) -> None:
        """A burst of ``link_check_cycles`` CYCLE round trips (outputs 0, drive enable low); refuse
        a link whose *fastest* round trip takes more than ``max_round_trip_share`` of the period
        (the fastest is the link's own time: a busy host only adds to it, and the loop's timing
        guards judge that).
        Sets ``link_check`` (JSON-able figures)."""
        p = self.params
        n = p.link_check_cycles
        req, rep = p.cycle_frame_bytes()
        check: dict = {
            "backend": "ad512",
            "cycles": n,
            "link": p.describe_link(),
            "request_bytes": req,
            "reply_bytes": rep,
            "expected_round_trip_s": p.round_trip_s(worst=False),
            "verdict": "not measured",
        }
        check.update(link_budget(self.rate_hz, p.max_round_trip_share))
        self.link_check = check
        if n == 0:
            return
        rtts = []
        try:
            for _ in range(n):
                values, _ = self._cycle(time.monotonic() + self._budget_s)
                self._check_counter(values)
                rtts.append(self.link.rtt_last_s)
        except DriverError as exc:
            raise DriverError(
                exc.kind, f"link self-check at open(): {exc.message} (the {n} cycles of daq.ad512.link_check_cycles)"
            ) from None
        self.stats.cycles = 0  # the check's cycles are not the loop's
        check.update(round_trip_figures(rtts), verdict="ok")
        fastest, median, slowest = check["round_trip_min_s"], check["round_trip_p50_s"], check["round_trip_max_s"]
        wire = max(fastest - p.link.device_turnaround_s, 1e-9)
        if p.link.kind == "uart":
            check["implied_baud_rate"] = 10.0 * (req + rep) / wire
            implies = (
                f"a UART at about {check['implied_baud_rate']:.0f} baud or slower (daq.ad512.link.baud_rate = "
                f"{p.link.baud_rate} expects {1e3 * p.round_trip_s(worst=False):.2f} ms)"
            )
        else:
            implies = (
                f"more than the {1e6 * p.link.usb_frame_s:g} µs USB frames of daq.ad512.link.usb_frame_s "
                f"(expected {1e3 * p.round_trip_s(worst=False):.2f} ms)"
            )
        if self.rate_hz and fastest > check["budget_s"]:
            check["verdict"] = "refused"
            raise DriverConfigError(
                (
                    f"ad512 {self.port}: link self-check: a CYCLE round trip ({req} + {rep} bytes) takes {1e3 * fastest:.2f} ms "
                    f"at best (fastest of {n}; median {1e3 * median:.2f} ms, slowest {1e3 * slowest:.2f} ms), "
                    f"more than {p.max_round_trip_share:.0%} of "
                    f"the {1e3 / self.rate_hz:.3g} ms period at {self.rate_hz:g} Hz ({1e3 * check['budget_s']:.2f} ms): the link "
                    f"behaves like {implies}. Make the card's link and daq.ad512.link agree (e.g. `sepa emulate ad512 "
                    f"--config` with the daemon's file), or lower loop.rate_hz, or raise daq.ad512.max_round_trip_share"
                )
            )

    def close(self) -> None:
        """Disarm the card (it then holds its outputs safe) and close the port. Never raises."""
        try:
            if self.link.is_open:
                self.link.transact(MSG_ARM, encode_arm(0), time.monotonic() + self._budget_s, retries=1)
        except Exception:  # noqa: BLE001 - best effort: the card's watchdog covers a failed disarm
            pass
        self.link.close()
        self._open = False
        self._refresh_stats(percentiles=True)

    def rearm(self) -> None:
        """Re-arm the watchdog: clears a latched watchdog or e-stop trip (the chain must be closed).

        Outputs stay safe until the next cycle applies new ones. Raises DriverError.
        """
        self._check_open()
        self._ao_codes = [DAC_ZERO_CODE] * CARD_N_AO
        self._do = 0
        self._arm(self.params.watchdog_timeout_ms)

    # --- the cycle -----------------------------------------------------------------------------------
    def read(self, timeout_s: float) -> InputSample:
        """One CYCLE round trip: latch the outputs of the previous write(), sample every input.

        ``timeout_s``: the whole budget including retransmissions, s. Raises DriverError.
        """
        self._check_open()
        reply, t_rx = self._cycle(time.monotonic() + timeout_s)
        return self._sample(reply, t_rx)

    def write(self, card_units: np.ndarray, drive_enable: bool, timeout_s: float) -> None:
        """Set the outputs the next read() latches (card units, clamped ±1, NaN → 0) and drive
        enable. A drive-enable drop is sent at once (one round trip within timeout_s)."""
        self._check_open()
        values = card_units.tolist() if isinstance(card_units, np.ndarray) else list(card_units)
        chans = self._ao_channels
        if len(values) != len(chans):
            raise DriverConfigError(
                f"ad512: write got {len(values)} analog outputs, daq.ad512.ao_channels maps {len(chans)}"
            )
        codes = self._ao_codes
        for ch, u in zip(chans, values):
            codes[ch] = units_to_dac_code(float(u))
        self._do = self._enable_mask if drive_enable else 0
        if self._sent_enable and not drive_enable:
            reply, _ = self._cycle(time.monotonic() + timeout_s)
            self._check_counter(reply)

    def safe(self) -> None:
        """0 V on every D/A and drive enable low, sent at once (at most two attempts within
        2 × request_timeout_s; the stored outputs stay safe for the next read). Never raises."""
        try:
            self._ao_codes = [DAC_ZERO_CODE] * CARD_N_AO
            self._do = 0
            if self.link.is_open:
                reply, _ = self._cycle(time.monotonic() + self.params.request_timeout_s * 2, retries=1)
                self._check_counter(reply)
        except Exception:  # noqa: BLE001 - the card's watchdog is the backstop
            pass

    # --- statistics -----------------------------------------------------------------------------------
    def refresh_stats(self) -> None:
        """Bring ``stats`` (and its round-trip percentiles) up to date."""
        self._refresh_stats(percentiles=True)

    def _refresh_stats(self, percentiles: bool = False) -> None:
        s, link, dec = self.stats, self.link, self.link.decoder
        s.round_trip_s_last = link.rtt_last_s
        s.retransmits = link.retransmits
        s.crc_errors = dec.crc_errors
        s.timeouts = link.timeouts
        x = s.extra
        x["resyncs"] = dec.resyncs
        x["discarded_bytes"] = dec.discarded_bytes
        x["flushed_bytes"] = link.flushed_bytes
        x["reply_timeouts"] = link.reply_timeouts
        x["link_failures"] = link.link_failures
        x["stale_replies"] = link.stale_frames
        x["stale_samples"] = self.stale_samples
        x["skipped_samples"] = self.skipped_samples
        x["naks"] = self.naks
        x["requests"] = link.requests
        x["device_status"] = self.device_status
        if percentiles:
            p50, p99, pmax = link.rtt_percentiles_s()
            x["round_trip_s_p50"] = p50
            x["round_trip_s_p99"] = p99
            x["round_trip_s_max"] = pmax
            x["warnings"] = list(self.warnings)

    # --- internals -------------------------------------------------------------------------------------
    def _check_open(self) -> None:
        if self._open and self.link.is_open:
            return
        self._open = False
        why = self.link.gone_reason or "the driver is not open (call open() first)"
        raise DriverDisconnected(f"ad512 {self.port}: {why}")

    def _request(self, mtype: int, payload: bytes, what: str) -> Frame:
        try:
            reply, _ = self.link.transact(mtype, payload, time.monotonic() + self._budget_s)
        finally:
            self._refresh_stats()
        if reply.mtype == MSG_NAK:
            self.naks += 1
            _, err, _ = decode_nak(reply.payload) if len(reply.payload) == 3 else (0, 0, 0)
            kind = "estop" if err == ERR_ESTOP_OPEN else "device"
            raise driver_error(kind, f"ad512 {self.port}: {what}: {describe_nak(reply.payload)}")
        return reply

    def _identify(self) -> Identity:
        reply = self._request(MSG_IDENTIFY, b"", "IDENTIFY")
        try:
            ident = Identity.decode(reply.payload)
        except ProtocolError as exc:
            raise DriverLinkError(f"ad512 {self.port}: {exc}") from None
        problems = []
        if ident.protocol_version != PROTOCOL_VERSION:
            problems.append(f"protocol version {ident.protocol_version} (this driver speaks {PROTOCOL_VERSION})")
        if ident.n_ai < CARD_N_AI or ident.n_ao < CARD_N_AO:
            problems.append(f"{ident.n_ai} inputs / {ident.n_ao} outputs (needs {CARD_N_AI} / {CARD_N_AO})")
        if ident.adc_bits != ADC_BITS or ident.dac_bits != DAC_BITS:
            problems.append(f"{ident.adc_bits}-bit A/D, {ident.dac_bits}-bit D/A (needs 12 / 12)")
        if problems:
            raise DriverConfigError(f"ad512 {self.port}: the card is not an AD512-class card: " + "; ".join(problems))
        return ident

    def _configure(self) -> None:
        reply = self._request(MSG_CONFIGURE, encode_configure(self.params.range_codes), "CONFIGURE")
        try:
            _, checksum = decode_configure_reply(reply.payload)
        except ProtocolError as exc:
            raise DriverLinkError(f"ad512 {self.port}: {exc}") from None
        if checksum != self._expected_checksum:
            raise DriverConfigError(
                f"ad512 {self.port}: configuration checksum 0x{checksum:04X} from the card, "
                f"0x{self._expected_checksum:04X} expected for input_ranges "
                f"{list(self.params.input_ranges)}"
            )

    def _arm(self, timeout_ms: int) -> None:
        reply = self._request(MSG_ARM, encode_arm(timeout_ms), "ARM")
        try:
            status, echoed = decode_arm_reply(reply.payload)
        except ProtocolError as exc:
            raise DriverLinkError(f"ad512 {self.port}: {exc}") from None
        if echoed != timeout_ms or not status & ST_ARMED:
            raise DriverDeviceFault(
                f"ad512 {self.port}: ARM {timeout_ms} ms answered with {echoed} ms, status 0x{status:02X}"
            )
        self.device_status = status

    def _cycle(self, deadline_s: float, retries: int | None = None) -> tuple[tuple, float]:
        """One CYCLE round trip with the stored outputs. → (decoded reply values, reception time)."""
        do = self._do
        self._sent_enable = bool(do & self._enable_mask)  # attempted: a failed drop is not retried by write()
        try:
            reply, t_rx = self.link.transact(
                MSG_CYCLE, self._codec.encode_request(self._ao_codes, do), deadline_s, retries
            )
            if reply.mtype == MSG_NAK:
                self.naks += 1
                raise DriverDeviceFault(f"ad512 {self.port}: {describe_nak(reply.payload)}")
            try:
                values = self._codec.decode_reply(reply.payload)
            except ProtocolError as exc:
                raise DriverLinkError(f"ad512 {self.port}: {exc}") from None
            self.stats.cycles += 1
            return values, t_rx
        finally:
            self._refresh_stats(percentiles=self.stats.cycles % _PERCENTILE_EVERY == 0)

    def _check_counter(self, values: tuple) -> None:
        """Advance the unwrapped sample counter; an unchanged counter is a stale sample."""
        raw = values[2]
        last = self._last_raw_counter
        self._last_raw_counter = raw
        self.device_status = values[0]
        if last is None:
            self._counter += 1
            return
        delta = (raw - last) & 0xFFFF
        if delta == 0:
            self.stale_samples += 1
            raise DriverDeviceFault(
                f"ad512 {self.port}: stale sample: the card's sample counter stayed at {raw} "
                "(the inputs were not sampled again)"
            )
        if delta > 1:
            self.skipped_samples += delta - 1
        self._counter += delta

    def _sample(self, values: tuple, t_rx: float) -> InputSample:
        self._check_counter(values)
        status = values[0]
        estop_open = bool(status & ST_ESTOP_OPEN)
        if not estop_open:  # an open chain is reported in the sample (the estop guard trips)
            if status & ST_WDOG_LATCHED:
                raise DriverDeviceFault(
                    f"ad512 {self.port}: the card's watchdog fired (no cycle request within "
                    f"{self.params.watchdog_timeout_ms} ms): outputs held at 0 V, drive "
                    "enable low, until re-armed"
                )
            if status & ST_ESTOP_LATCHED:
                raise DriverEstop(
                    f"ad512 {self.port}: the emergency-stop chain opened since arming: outputs held safe until re-armed"
                )
            if not status & ST_ARMED:
                raise DriverDeviceFault(f"ad512 {self.port}: the card is not armed (was it reset?): outputs held safe")
            if self._sent_enable and not status & ST_APPLIED:
                raise DriverDeviceFault(
                    f"ad512 {self.port}: the card did not apply the outputs (status 0x{status:02X})"
                )
        volts = self._nan_volts.copy()
        k = 3
        for ch, bipolar, scale in self._decode:
            field = values[k]
            k += 1
            if field > 0xFFF:
                raise DriverLinkError(f"ad512 {self.port}: A/D field 0x{field:04X} of AI{ch} has bits above 12")
            if bipolar and field & 0x800:
                field -= 0x1000
            volts[ch] = field * scale
        return InputSample(
            t_s=t_rx, volts=volts, digital_in=values[1], sample_counter=self._counter, estop_open=estop_open
        )


def create(daq, sim=None, plant=None, rate_hz: float | None = None, *, port: str | None = None) -> Ad512Driver:
    """Factory for ``sepa.drivers.registry``: ``create(cfg.daq, cfg.sim, plant, rate_hz)``.

    ``daq``: the ``[daq]`` section (its ``port`` and ``ad512`` fields; ``ad512`` may be missing,
    a dict or an Ad512Params), or an Ad512Params itself with ``port=`` given. ``sim`` and
    ``plant`` are not used by real hardware (accepted for the registry's uniform call).
    Raises DriverError('config') on a missing port, bad parameters or an unsustainable rate.
    """
    if isinstance(daq, Ad512Params):
        params = daq
    else:
        raw = daq.get("ad512") if isinstance(daq, dict) else getattr(daq, "ad512", None)
        if raw is None:
            params = Ad512Params()
        elif isinstance(raw, Ad512Params):
            params = raw
        else:
            from pydantic import ValidationError

            try:
                params = Ad512Params.model_validate(raw)
            except ValidationError as exc:
                first = exc.errors()[0]
                loc = ".".join(str(p) for p in first["loc"])
                raise DriverConfigError(f"daq.ad512.{loc}: {first['msg']}") from None
        if port is None:
            port = daq.get("port") if isinstance(daq, dict) else getattr(daq, "port", None)
    if not port:
        raise DriverConfigError("daq.port must name the serial device (e.g. /dev/ttyUSB0) for daq.backend = 'ad512'")
    return Ad512Driver(params, port, rate_hz)
