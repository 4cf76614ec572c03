"""The DAQ driver interface every backend implements (simulated, AD512-like serial, CAN bridge).

Modelled on python-can's ``can.Bus`` and moteus's transport ``cycle()``: open/close, one
``read()`` that returns every input of the cycle, one ``write()`` that sets every output of the
cycle, ``safe()`` that forces the safe state, explicit timeouts. Backends are chosen by name
(config ``daq.backend``) through :func:`sepa.drivers.registry.create_driver`.

Units at this interface: analog inputs in volts at the card's input (after its A/D), analog
outputs in card units (−1 … +1 ↦ −10 V … +10 V), time in seconds. A driver never imports the
loop, the controllers or the CLI.
"""

from __future__ import annotations

import abc
from dataclasses import dataclass, field

import numpy as np


class DriverError(RuntimeError):
    """A failure of the DAQ path. ``kind`` names it for the guards and the log; each kind has its
    own subclass (raise those): :class:`DriverTimeout` (no answer in time), :class:`DriverLinkError`
    (framing/CRC/bus errors beyond retry), :class:`DriverDisconnected`, :class:`DriverEstop`
    (external emergency-stop chain open), :class:`DriverDeviceFault` (the device reported a fault),
    :class:`DriverConfigError` (the device does not match the configuration).
    """

    def __init__(self, kind: str, message: str):
        super().__init__(f"{kind}: {message}")
        self.kind = kind
        self.message = message

    def __reduce__(self):  # pickles (across processes) as what it is
        return (_rebuild_driver_error, (type(self), self.kind, self.message))


def _rebuild_driver_error(cls, kind: str, message: str) -> "DriverError":
    err = DriverError.__new__(cls)
    DriverError.__init__(err, kind, message)
    return err


class _KindOfDriverError(DriverError):
    KIND = "driver"

    def __init__(self, message: str):
        super().__init__(self.KIND, message)


class DriverTimeout(_KindOfDriverError):
    """No answer within the timeout."""

    KIND = "timeout"


class DriverLinkError(_KindOfDriverError):
    """Framing, CRC or bus errors beyond what retries recover, or a lost heartbeat."""

    KIND = "link"


class DriverDisconnected(_KindOfDriverError):
    """The device or its port is gone (or was never opened)."""

    KIND = "disconnected"


class DriverEstop(_KindOfDriverError):
    """The external emergency-stop chain is open."""

    KIND = "estop"


class DriverDeviceFault(_KindOfDriverError):
    """The device reported a fault of its own."""

    KIND = "device"


class DriverConfigError(_KindOfDriverError):
    """The device does not match the configuration (or the configuration is impossible)."""

    KIND = "config"


_BY_KIND = {
    c.KIND: c
    for c in (DriverTimeout, DriverLinkError, DriverDisconnected, DriverEstop, DriverDeviceFault, DriverConfigError)
}


def driver_error(kind: str, message: str) -> DriverError:
    """The DriverError subclass of ``kind`` (a plain DriverError for a kind without one)."""
    cls = _BY_KIND.get(kind)
    return cls(message) if cls is not None else DriverError(kind, message)


def clamp_card_units(x: float) -> tuple[float, bool]:
    """One analog output in card units clamped to ±1, and whether the clamp acted; NaN → 0 (and
    clamped): no driver ever writes an undefined command. The drivers' last line of defence."""
    if x != x:
        return 0.0, True
    if x > 1.0:
        return 1.0, True
    if x < -1.0:
        return -1.0, True
    return x, False


def link_budget(rate_hz: float | None, max_round_trip_share: float) -> dict:
    """The link self-check's budget at the loop's rate (none without a rate): a round trip may take
    ``max_round_trip_share`` of the period. Keys rate_hz, period_s, budget_s (s), max_round_trip_share."""
    if not rate_hz:
        return {}
    return {
        "rate_hz": float(rate_hz),
        "period_s": 1.0 / rate_hz,
        "budget_s": max_round_trip_share / rate_hz,
        "max_round_trip_share": max_round_trip_share,
    }


def round_trip_figures(rtts: list[float]) -> dict:
    """Fastest, median and slowest of measured round trips, s (the fastest is the link's own time;
    what the others add is this host's scheduling)."""
    r = sorted(rtts)
    return {"round_trip_min_s": r[0], "round_trip_p50_s": r[len(r) // 2], "round_trip_max_s": r[-1]}


@dataclass
class InputSample:
    """Every input of one cycle, sampled together.

    t_s: the driver's timestamp of the sample (simulated time in lockstep), s.
    volts: analog input voltages, one per input channel, V.
    digital_in: the digital input port as an integer bit mask.
    sample_counter: the device's sample counter (monotonic; equal to the last one = stale).
    estop_open: True when the external emergency-stop chain is open (where the device has one).
    """

    t_s: float
    volts: np.ndarray
    digital_in: int = 0
    sample_counter: int = 0
    estop_open: bool = False


@dataclass
class DriverStats:
    """Link statistics a driver exports to the status and the log."""

    cycles: int = 0
    round_trip_s_last: float = 0.0
    retransmits: int = 0
    crc_errors: int = 0
    timeouts: int = 0
    extra: dict = field(default_factory=dict)


class DaqDriver(abc.ABC):
    """One DAQ backend. Lifecycle: ``open()`` → (``read()`` → ``write()``)* → ``close()``.

    ``write(units, drive_enable)`` sets every analog output (card units, clamped to ±1 by the
    driver as a last line of defence) and the drive-enable digital output together.
    ``safe()`` forces all outputs to 0 and drive enable low; it must never raise.
    """

    #: backend name as used in config ``daq.backend``
    name: str = "abstract"
    n_analog_inputs: int = 0
    n_analog_outputs: int = 0

    def __init__(self) -> None:
        self.stats = DriverStats()

    @abc.abstractmethod
    def open(self) -> None: ...

    @abc.abstractmethod
    def close(self) -> None: ...

    @abc.abstractmethod
    def read(self, timeout_s: float) -> InputSample:
        """Sample every input. Raises DriverError on timeout or link failure."""

    @abc.abstractmethod
    def write(self, card_units: np.ndarray, drive_enable: bool, timeout_s: float) -> None:
        """Set every analog output (card units) and drive enable. Raises DriverError."""

    @abc.abstractmethod
    def safe(self) -> None:
        """Force the safe state (outputs 0, drive enable low). Never raises."""

    def __enter__(self) -> "DaqDriver":
        self.open()
        return self

    def __exit__(self, *exc) -> None:
        try:
            self.safe()
        finally:
            self.close()
