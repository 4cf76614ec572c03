"""What `sepa start | stop | status | send` share: the epilog, the daemon's address, one request.

stop, status and send find the daemon by its socket: ``--socket PATH``, or the socket of
``--config FILE`` (default: the embedded default configuration's). Without ``--config`` the
address follows from the embedded default without validating it (standard library only);
with ``--config FILE`` the file is loaded and validated as ``sepa run`` would, so a bad file is
refused with its key named.
"""

from __future__ import annotations

import argparse
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

from sepa.cli._args import add_config
from sepa.errors import UsageError

if TYPE_CHECKING:
    from sepa.service.instance import InstancePaths

EPILOG = (
    "Negative numbers go after '=': --q=-0.5,1.2. The daemon starts disarmed; it never arms itself.\n"
    "docs/service.md: states, socket protocol, systemd installation.\n"
    "\n"
    "examples (one session, in this order):\n"
    "  sepa start --set loop.rate_hz=200\n"
    "  sepa status\n"
    "  sepa send arm\n"
    "  sepa send goto --q=1.0,2.5 --time 0.5\n"
    "  sepa send switch --controller pid\n"
    "  sepa send disarm\n"
    "  sepa stop"
)
FORMATTER = argparse.RawDescriptionHelpFormatter
#: ``ServiceParams().stop_timeout_s``, s (tests/test_cli_imports.py holds the two equal).
DEFAULT_STOP_TIMEOUT_S = 15.0


def address_parent() -> argparse.ArgumentParser:
    """The ``--config FILE | --socket PATH`` options of stop, status and send (a parent parser)."""
    address = argparse.ArgumentParser(add_help=False)
    add_config(
        address, help="find the daemon by this configuration's socket (service.socket_path)", default=argparse.SUPPRESS
    )
    address.add_argument("--socket", metavar="PATH", default=argparse.SUPPRESS, help="the daemon's control socket")
    return address


@dataclass
class Address:
    """A daemon as the client finds it."""

    socket: Path  #: its control socket
    paths: InstancePaths  #: its lock and state files
    stop_timeout_s: float  #: service.stop_timeout_s of its configuration, s


def address(args) -> Address:
    """The daemon the ``--config`` / ``--socket`` arguments name."""
    from sepa.service import instance

    sock = getattr(args, "socket", None)
    config = getattr(args, "config", None)
    if sock and config:
        raise UsageError("give --config FILE or --socket PATH, not both")
    if sock:
        paths = instance.paths_for_socket(sock)
        return Address(paths.socket, paths, DEFAULT_STOP_TIMEOUT_S)
    if config is None:
        found = default_address()
        if found is not None:
            return found
    from sepa.config import load_config

    loaded = load_config(config, [])
    paths = instance.instance_paths(loaded.config)
    return Address(paths.socket, paths, loaded.config.service.stop_timeout_s)


def default_address() -> Address | None:
    """The embedded default configuration's daemon, read with ``tomllib`` alone; None when that
    configuration says more than its socket follows from (a ``[service]`` table, hardware)."""
    import tomllib
    from types import SimpleNamespace

    from sepa.service import instance

    data = tomllib.loads(embedded_default_path().read_text())
    if "service" in data or data.get("daq", {}).get("backend") != "sim":
        return None
    sock = instance.resolve_socket_path(SimpleNamespace(socket_path=None))
    return Address(sock, instance.paths_for_socket(sock), DEFAULT_STOP_TIMEOUT_S)


def embedded_default_path() -> Path:
    """The file of the embedded default configuration (``sepa.config.embedded_default_text``'s, found
    without ``importlib.resources``, which imports ``tempfile`` and ``shutil``)."""
    import sepa

    return Path(sepa.__file__).parent / "data" / "default.toml"


def call(sock: Path, req: dict, timeout_s: float = 30.0) -> dict:
    """One request to the daemon at ``sock``; its response."""
    from sepa.service.client import request

    return request(sock, req, timeout_s)
