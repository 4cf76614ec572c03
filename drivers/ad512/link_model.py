"""Wire timing of the serial link: what a pseudo-terminal does not have, modelled.

A pty moves bytes instantly, so an emulator on one would flatter the host: rates a real link
could not carry would look sustainable. The emulator therefore delays every request and reply
by this model, and the driver parameters use it to refuse a rate the link cannot sustain.

``uart``: 8N1 framing, 10 bit times per byte at ``baud_rate``; each direction is a line that
carries one byte at a time (full duplex), so a frame ends ``10·n/baud`` after it starts or after
the previous frame on the same line ended, whichever is later. A 115200-baud line needs 86.8 µs
per byte: 2.60 ms for a 12-byte CYCLE request plus its 18-byte reply.

``usb`` (a native USB CDC device): the bytes themselves are negligible at 12 Mbit/s, but the
host controller fetches a device's IN data only in its (micro)frames, so a reply is delivered at
the first frame boundary (``usb_frame_s``: 1 ms full speed, 125 µs high speed) at or after the
moment the device has it ready. A request/reply round trip therefore takes the device turnaround
rounded up to the next frame boundary: up to one frame plus the turnaround.

Times are seconds on one clock (the emulator's ``time.monotonic()``).
"""

from __future__ import annotations

import math

#: Bit times per byte of 8N1 framing (start, 8 data, stop).
UART_BITS_PER_BYTE = 10
#: Bit rate of USB full speed, bit/s (bytes of a frame cost 8/12e6 s each, before protocol overhead).
USB_FULL_SPEED_BPS = 12e6


class LinkModel:
    """Timing of one link (from ``LinkParams``) and the occupancy state of its two lines."""

    def __init__(self, link) -> None:
        self.kind = link.kind
        self.turnaround_s = float(link.device_turnaround_s)
        if self.kind == "uart":
            self.byte_s = UART_BITS_PER_BYTE / float(link.baud_rate)
            self.frame_s = 0.0
        else:
            self.byte_s = 8.0 / USB_FULL_SPEED_BPS
            self.frame_s = float(link.usb_frame_s)
        self._rx_free_s = -math.inf  # host → device line free from
        self._tx_free_s = -math.inf  # device → host line free from

    def reset(self) -> None:
        self._rx_free_s = self._tx_free_s = -math.inf

    # --- emulator side: when does the device have the request, when does the host have the reply
    def request_received_s(self, t_sent_s: float, n_bytes: int) -> float:
        """Time the device has received the last byte of a request the host began to send at t_sent_s."""
        start = t_sent_s if t_sent_s > self._rx_free_s else self._rx_free_s
        end = start + n_bytes * self.byte_s
        self._rx_free_s = end
        return end

    def reply_delivered_s(self, t_ready_s: float, n_bytes: int) -> float:
        """Time the host has the whole reply the device has ready (first byte could leave) at t_ready_s."""
        if self.kind == "uart":
            start = t_ready_s if t_ready_s > self._tx_free_s else self._tx_free_s
            end = start + n_bytes * self.byte_s
            self._tx_free_s = end
            return end
        return next_frame_boundary_s(t_ready_s + n_bytes * self.byte_s, self.frame_s)

    # --- host side: what a round trip costs --------------------------------------------------
    def round_trip_s(self, request_bytes: int, reply_bytes: int, worst: bool = True) -> float:
        """Round trip of one request/reply on an idle link, s: the worst case (USB: a whole frame
        of waiting) or, with ``worst=False``, the mean (USB: half a frame)."""
        wire = (request_bytes + reply_bytes) * self.byte_s
        if self.kind == "uart":
            return wire + self.turnaround_s
        return wire + self.turnaround_s + (self.frame_s if worst else 0.5 * self.frame_s)


def next_frame_boundary_s(t_s: float, frame_s: float) -> float:
    """The first multiple of frame_s at or after t_s (USB start-of-frame grid), s."""
    k = math.ceil(t_s / frame_s)
    b = k * frame_s
    while b < t_s:  # guard against float rounding of k·frame_s
        k += 1
        b = k * frame_s
    return b
