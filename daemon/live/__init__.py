"""Live telemetry: the Foxglove WebSocket protocol served from the recorder's writer process.

The control thread never sees it. The writer process (:mod:`sepa.recorder.writer`) already
drains every cycle record and every event/status message; when the run's configuration has
``[live] enabled = true`` (``sepa run --live``, ``sepa start --live``) it also hands them to a
:class:`sepa.live.server.LiveServer`, which decimates the cycles to ``live.rate_hz`` and publishes
them through the ``foxglove-sdk`` server (its own threads send; a slow or failing client changes
nothing for the log). The server is read-only: it advertises no capability, so a client can
subscribe but never publish, call a service or set a parameter.

Modules: :mod:`.params` (the ``[live]`` section), :mod:`.channels` (topics and typed JSON schemas),
:mod:`.decimate` (cycles to slots), :mod:`.arm` (the arm's links from the kinematics),
:mod:`.server` (the SDK server; imports ``foxglove`` and ``numpy``).

This module is standard library only: the writer process imports it whether live is on or not.
"""

from __future__ import annotations

import json
import socket

__all__ = ["LiveError", "check_port", "live_section", "start_for_writer", "url"]


class LiveError(Exception):
    """The live server cannot start (the message names the key to change, e.g. ``live.port``)."""


def live_section(writer_config: dict) -> tuple[dict | None, dict]:
    """The ``[live]`` section and the whole resolved configuration from a writer configuration.

    The writer's configuration carries the run's resolved configuration as the metadata record
    ``sepa.config`` (``{"json": text}``). Returns ``(None, config)`` when live is not enabled
    (or the record is absent: a recorder used on its own has no live view).
    """
    record = (writer_config.get("metadata") or {}).get("sepa.config") or {}
    text = record.get("json") if isinstance(record, dict) else None
    if not text:
        return None, {}
    config = json.loads(text)
    section = config.get("live") or {}
    if not section.get("enabled"):
        return None, config
    return section, config


def start_for_writer(writer_config: dict):
    """A started :class:`sepa.live.server.LiveServer` when the run asked for live telemetry, else None.

    Imports ``foxglove`` (and the robot model) only when live is on. Raises :class:`LiveError`
    when the server cannot serve (e.g. ``live.port`` in use).
    """
    section, config = live_section(writer_config)
    if section is None:
        return None
    try:
        from sepa.live.server import LiveServer  # foxglove, numpy: only when asked for
    except ImportError as exc:
        raise LiveError(
            f"live.enabled: live telemetry needs the foxglove-sdk package ({exc}); install sepa's dependencies"
        ) from None
    server = LiveServer.from_config(section, config, writer_config)
    server.start()
    return server


def url(host: str, port: int) -> str:
    """``ws://host:port`` (an IPv6 address in brackets): where a Foxglove client connects."""
    return f"ws://[{host}]:{port}" if ":" in host else f"ws://{host}:{port}"


def check_port(host: str, port: int) -> None:
    """Refuse early, in the process that was asked for ``--live``, when ``host:port`` cannot be bound
    (in use, or not an address of this machine). Raises LiveError naming ``live.port``/``live.host``.

    The writer process binds the real server a moment later; this check only makes the common
    failure (another server on the port) say so before the run builds anything.
    """
    family = socket.AF_INET6 if ":" in host else socket.AF_INET
    sock = socket.socket(family, socket.SOCK_STREAM)
    try:
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        sock.bind((host, port))
    except OSError as exc:
        raise LiveError(
            f"live.port {port} on live.host {host}: cannot serve live telemetry ({exc.strerror or exc}); "
            "choose another port (--set live.port=N) or stop what listens there"
        ) from None
    finally:
        sock.close()
