"""Parameters of the AD512 serial backend (config ``[daq.ad512]``; the port is ``daq.port``).

Example (the serial device path stays the top-level ``daq.port``)::

    [daq]
    backend = "ad512"
    port = "/dev/ttyUSB0"

    [daq.ad512]
    request_timeout_s = 0.01
    max_retries = 2
    watchdog_timeout_ms = 100
    input_ranges = "bipolar_10v"          # or one name per input AI0…AI7
    ai_channels = [0, 1, 2, 3]            # inputs sampled every cycle (rig: pots, tachs)
    ao_channels = [0, 1]                  # D/A channel of driver output 0, 1
    drive_enable_bit = 0

    [daq.ad512.link]
    kind = "uart"                         # or "usb"
    baud_rate = 921600

The defaults are those of the shipped config/rig-ad512.toml, so ``sepa emulate ad512`` without
``--config`` runs the link that file's daemon expects.
"""

from __future__ import annotations

from typing import Any, Literal

from pydantic import BaseModel, ConfigDict, Field, field_validator, model_validator

from sepa.drivers.ad512.codes import RANGES
from sepa.drivers.ad512.link_model import LinkModel
from sepa.drivers.ad512.protocol import cycle_reply_len, cycle_request_len, frame_length

#: Analog inputs and outputs of the AD512 card.
CARD_N_AI = 8
CARD_N_AO = 2
#: Share of the control period the link's worst-case round trip may take (the rest is compute).
MAX_LINK_SHARE_OF_PERIOD = 0.75

InputRange = Literal["bipolar_10v", "bipolar_5v", "unipolar_10v", "unipolar_5v"]


class LinkParams(BaseModel):
    """The physical link to the card's microcontroller and its timing (link_model.py)."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    kind: Literal["uart", "usb"] = Field("uart", description="uart: 8N1 serial line; usb: native USB CDC device")
    baud_rate: int = Field(921600, ge=1200, le=12_000_000, description="uart: line rate, bit/s (8N1: 10 bits per byte)")
    usb_frame_s: float = Field(
        1e-3,
        gt=0,
        le=0.01,
        description="usb: (micro)frame period replies wait for, s (1 ms full speed, 125 µs high speed)",
    )
    device_turnaround_s: float = Field(
        5e-5,
        ge=0,
        le=0.01,
        description="card firmware time from a request's last byte to its reply being ready (A/D included), s",
    )


class Ad512Params(BaseModel):
    """Config ``[daq.ad512]``: the AD512 backend's link, timing and channel settings."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    link: LinkParams = Field(default_factory=LinkParams)
    request_timeout_s: float = Field(0.01, gt=0, le=5.0, description="wait for one reply before retransmitting, s")
    max_retries: int = Field(2, ge=0, le=10, description="retransmissions of a request before DriverError('timeout')")
    watchdog_timeout_ms: int = Field(
        100,
        ge=1,
        le=65535,
        description="card watchdog: outputs to 0 V and drive enable low if no cycle request arrives for this long, ms",
    )
    input_ranges: tuple[InputRange, ...] = Field(
        ("bipolar_10v",) * CARD_N_AI, description="A/D range per input AI0…AI7 (one name for all, or eight)"
    )
    ai_channels: tuple[int, ...] = Field((0, 1, 2, 3), description="inputs sampled and returned every cycle, ascending")
    ao_channels: tuple[int, ...] = Field(
        (0, 1), description="D/A channel of each driver output (write's card_units[i])"
    )
    drive_enable_bit: int = Field(0, ge=0, le=7, description="digital-output bit of the amplifiers' drive enable")
    link_check_cycles: int = Field(
        16, ge=0, le=1000, description="CYCLE round trips measured at open() (0: no link self-check), cycles"
    )
    max_round_trip_share: float = Field(
        MAX_LINK_SHARE_OF_PERIOD,
        gt=0.0,
        le=1.0,
        description="largest share of the control period a cycle round trip may take "
        "(the link model's worst case, and the fastest measured at open()), 1",
    )
    low_latency: bool = Field(
        True, description="ask the serial driver for ASYNC_LOW_LATENCY (a warning where unsupported)"
    )

    @field_validator("input_ranges", mode="before")
    @classmethod
    def _one_for_all(cls, v: Any) -> Any:
        return (v,) * CARD_N_AI if isinstance(v, str) else v

    @field_validator("input_ranges")
    @classmethod
    def _eight(cls, v: tuple) -> tuple:
        if len(v) != CARD_N_AI:
            raise ValueError(f"needs one range per input AI0…AI{CARD_N_AI - 1} ({CARD_N_AI}), got {len(v)}")
        return v

    @model_validator(mode="after")
    def _consistent(self) -> "Ad512Params":
        ai = list(self.ai_channels)
        if not ai or any(not 0 <= c < CARD_N_AI for c in ai) or sorted(set(ai)) != ai:
            raise ValueError(
                f"ai_channels {ai} must be distinct inputs within 0…{CARD_N_AI - 1}, ascending, at least one"
            )
        ao = list(self.ao_channels)
        if not ao or any(not 0 <= c < CARD_N_AO for c in ao) or len(set(ao)) != len(ao):
            raise ValueError(f"ao_channels {ao} must be distinct D/A channels within 0…{CARD_N_AO - 1}")
        rtt = self.round_trip_s(worst=True)
        if self.request_timeout_s < 1.5 * rtt:
            raise ValueError(
                f"request_timeout_s {self.request_timeout_s:g} s is shorter than 1.5 × the link's cycle round trip "
                f"({rtt * 1e3:.2f} ms on {self.describe_link()}): every request would be retransmitted"
            )
        budget_s = self.request_timeout_s * (1 + self.max_retries)
        if self.watchdog_timeout_ms * 1e-3 < budget_s - 1e-9:
            raise ValueError(
                f"watchdog_timeout_ms {self.watchdog_timeout_ms} ms is shorter than one request's retry budget "
                f"request_timeout_s × (1 + max_retries) = {budget_s * 1e3:g} ms: a recoverable lost frame would trip it"
            )
        return self

    # --- derived figures ---------------------------------------------------------------------
    @property
    def range_codes(self) -> bytes:
        """CONFIGURE payload: the range code of each input, AI0 first."""
        return bytes(RANGES[name][0] for name in self.input_ranges)

    def cycle_frame_bytes(self) -> tuple[int, int]:
        """(request, reply) frame sizes of one CYCLE, bytes on the wire."""
        return frame_length(cycle_request_len(CARD_N_AO)), frame_length(cycle_reply_len(len(self.ai_channels)))

    def round_trip_s(self, worst: bool = True) -> float:
        """Cycle round trip of the link model on an idle link (worst case or mean), s."""
        req, rep = self.cycle_frame_bytes()
        return LinkModel(self.link).round_trip_s(req, rep, worst=worst)

    def max_rate_hz(self) -> float:
        """Highest control rate this link is accepted for: the worst-case round trip may take at
        most ``max_round_trip_share`` of the period, Hz."""
        return self.max_round_trip_share / self.round_trip_s(worst=True)

    def describe_link(self) -> str:
        if self.link.kind == "uart":
            return f"UART {self.link.baud_rate} baud"
        return f"USB, {self.link.usb_frame_s * 1e6:g} µs frames"

    def check_rate(self, rate_hz: float) -> None:
        """Refuse a control rate the link cannot sustain. Raises ValueError naming the figures."""
        if rate_hz > self.max_rate_hz():
            rtt = self.round_trip_s(worst=True)
            raise ValueError(
                f"a cycle round trip over {self.describe_link()} takes up to {rtt * 1e3:.2f} ms "
                f"({self.cycle_frame_bytes()[0]} + {self.cycle_frame_bytes()[1]} bytes), more than "
                f"{self.max_round_trip_share:.0%} of the {1e3 / rate_hz:.3g} ms period at {rate_hz:g} Hz: "
                f"the highest rate it sustains is {self.max_rate_hz():.0f} Hz (raise daq.ad512.link.baud_rate, "
                f"sample fewer ai_channels, or lower loop.rate_hz)"
            )
