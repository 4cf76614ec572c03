"""The recorder: every control cycle logged to MCAP without blocking the control loop.

* :class:`Recorder` (control side, :mod:`.recorder`): ``put_cycle`` into a shared-memory ring.
* :mod:`.writer`: the separate process that drains the ring and writes MCAP parts.
* :func:`read_log` (:mod:`.reader`): a log (one or several parts) as a numpy structured array
  of cycles plus events, status, metadata and attachments; truncated files read up to the cut.
* :func:`salvage` (:mod:`.salvage`): rewrite a truncated file as a valid one.

Names are imported lazily so the writer process (``python -m daemon.recorder.writer``) starts
without numpy or pydantic.
"""

from __future__ import annotations

import importlib

_EXPORTS = {
    "RecorderParams": "daemon.recorder.params",
    "Recorder": "daemon.recorder.recorder",
    "RecorderResult": "daemon.recorder.recorder",
    "RecorderStats": "daemon.recorder.recorder",
    "RecorderError": "daemon.recorder.recorder",
    "read_log": "daemon.recorder.reader",
    "find_parts": "daemon.recorder.reader",
    "Log": "daemon.recorder.reader",
    "LogAttachment": "daemon.recorder.reader",
    "LogReadError": "daemon.recorder.reader",
    "salvage": "daemon.recorder.salvage",
    "SalvageReport": "daemon.recorder.salvage",
    "SalvageError": "daemon.recorder.salvage",
}

__all__ = sorted(_EXPORTS)


def __getattr__(name: str):
    module = _EXPORTS.get(name)
    if module is None:
        raise AttributeError(f"module 'daemon.recorder' has no attribute {name!r}")
    return getattr(importlib.import_module(module), name)
