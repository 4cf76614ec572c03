"""Validated parameters of the live telemetry server (the ``[live]`` section of a configuration)."""

from __future__ import annotations

import ipaddress

from pydantic import BaseModel, ConfigDict, Field, model_validator

#: Highest decimated publishing rate, Hz (a Foxglove plot gains nothing above a few hundred Hz).
MAX_RATE_HZ = 1000.0
#: Lowest one, Hz.
MIN_RATE_HZ = 0.1


def is_loopback(host: str) -> bool:
    """True for ``localhost`` and loopback addresses (127.0.0.0/8, ::1)."""
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


class LiveParams(BaseModel):
    """Live telemetry over the Foxglove WebSocket protocol (read-only), served from the recorder's
    writer process. Off by default; ``sepa run --live`` / ``sepa start --live`` switch it on.

    The server is bound to the loopback interface unless ``allow_remote`` is set: it is read-only
    (no client can command the arm through it), but it shows the arm's state to anyone who can
    reach the port.
    """

    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)

    enabled: bool = Field(False, description="serve live telemetry (ws://host:port) while the loop runs")
    host: str = Field(
        "127.0.0.1",
        min_length=1,
        description="address to bind: an IP address or 'localhost'; a non-loopback one needs allow_remote = true",
    )
    port: int = Field(8765, ge=1, le=65535, description="TCP port of the WebSocket server, 1…65535")
    rate_hz: float = Field(
        50.0,
        ge=MIN_RATE_HZ,
        le=MAX_RATE_HZ,
        description=f"decimated publishing rate, Hz ({MIN_RATE_HZ:g}…{MAX_RATE_HZ:g}): one message per topic "
        "per slot of 1/rate_hz of cycle time, the slot's last cycle with its peaks (|error|, latency, compute); "
        "at or above loop.rate_hz every cycle is sent",
    )
    allow_remote: bool = Field(
        False, description="allow a non-loopback host (the stream is read-only but visible to the network)"
    )

    @model_validator(mode="after")
    def _host_is_an_address(self) -> "LiveParams":
        if self.host != "localhost":
            try:
                ipaddress.ip_address(self.host)
            except ValueError:
                raise ValueError(
                    f"live.host: {self.host!r} is not an IP address or 'localhost' (e.g. 127.0.0.1, ::1, 0.0.0.0)"
                ) from None
        if not is_loopback(self.host) and not self.allow_remote:
            raise ValueError(
                f"live.host: {self.host!r} is not a loopback address: the live view would be visible to the "
                "network; set live.allow_remote = true to mean it (the stream stays read-only)"
            )
        return self
