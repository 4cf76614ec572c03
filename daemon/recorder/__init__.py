"""The recorder: every control cycle logged to MCAP without blocking the control loop.

* :class:`Recorder` (control side, :mod:`.recorder`): ``put_cycle`` into a shared-memory ring.
* :mod:`.writer`: the separate process that drains the ring and writes MCAP parts.
* :func:`read_log` (:mod:`.reader`): a log (one or several parts) as a numpy structured array
  of cycles plus events, status, metadata and attachments; truncated files read up to the cut.
* :func:`salvage` (:mod:`.salvage`): rewrite a truncated file as a valid one.

Names are imported lazily so the writer process (``python -m sepa.recorder.writer``) starts
without numpy or pydantic.
"""

from __future__ import annotations

import importlib

_EXPORTS = {
    "RecorderParams": "sepa.recorder.params",
    "Recorder": "sepa.recorder.recorder",
    "RecorderResult": "sepa.recorder.recorder",
    "RecorderStats": "sepa.recorder.recorder",
    "RecorderError": "sepa.recorder.recorder",
    "read_log": "sepa.recorder.reader",
    "find_parts": "sepa.recorder.reader",
    "Log": "sepa.recorder.reader",
    "LogAttachment": "sepa.recorder.reader",
    "LogReadError": "sepa.recorder.reader",
    "salvage": "sepa.recorder.salvage",
    "SalvageReport": "sepa.recorder.salvage",
    "SalvageError": "sepa.recorder.salvage",
}

__all__ = sorted(_EXPORTS)


def __getattr__(name: str):
    module = _EXPORTS.get(name)
    if module is None:
        raise AttributeError(f"module 'sepa.recorder' has no attribute {name!r}")
    return getattr(importlib.import_module(module), name)
