"""AD512-class DAQ card behind a small microcontroller on a serial/USB link (``daq.backend = "ad512"``).

Public API:

- ``Ad512Params`` / ``LinkParams`` (config ``[daq.ad512]``, ``[daq.ad512.link]``; the port is ``daq.port``)
- ``Ad512Driver(params, port, rate_hz)`` — the DaqDriver; ``create(daq, sim, plant, rate_hz)`` its factory
- ``sepa.drivers.emulators.ad512.Ad512Emulator`` — the card emulator on a pty (imported on demand: it
  pulls in the simulator)
- ``sepa.drivers.ad512.protocol`` — framing, CRC-16/CCITT-FALSE, codecs; ``sepa.drivers.ad512.codes`` — code formats;
  ``transport`` — the host's port and retransmission; ``device`` — the card firmware model;
  ``link_model`` — UART/USB wire timing

The names are imported on first use (PEP 562), so the configuration, which needs only
``sepa.drivers.ad512.params``, does not import the driver (nor, on its open, pyserial).

The protocol specification is docs/ad512-protocol.md.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from sepa.drivers.ad512.driver import Ad512Driver, create
    from sepa.drivers.ad512.params import Ad512Params, LinkParams

_EXPORTS = {
    "Ad512Driver": "sepa.drivers.ad512.driver",
    "create": "sepa.drivers.ad512.driver",
    "Ad512Params": "sepa.drivers.ad512.params",
    "LinkParams": "sepa.drivers.ad512.params",
}

__all__ = ["Ad512Driver", "Ad512Params", "LinkParams", "create"]


def __getattr__(name: str):
    module = _EXPORTS.get(name)
    if module is None:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    return getattr(__import__(module, fromlist=[name]), name)  # __import__: seen by -X importtime
