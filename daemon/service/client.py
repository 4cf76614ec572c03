"""The control socket's client side, standard library only: one request, one response.

`sepa status`, `send` and `stop` use this, so an operator's command costs an interpreter start
and a round trip, not an import of the product (numpy, pydantic). The protocol (one JSON object
per line each way) is described in :mod:`sepa.service.protocol`.
"""

from __future__ import annotations

import json
import socket
from pathlib import Path

from sepa.errors import SepaError

#: error codes the CLI maps to exit status 2 (bad usage); every other error is exit status 1.
#: The same set as ``sepa.service.protocol.USAGE_ERRORS`` (tests/test_cli_imports.py holds them equal).
USAGE_ERRORS = frozenset({"malformed", "unknown_op", "invalid"})


class SocketUnavailable(SepaError):
    """No daemon answers at the socket (message says why)."""


def request(socket_path: str | Path, req: dict, timeout_s: float = 10.0) -> dict:
    """Send one request ``req``, return its response (a dict); wait at most ``timeout_s`` (s) for
    the connection and again for the answer. SocketUnavailable when nobody answers."""
    path = str(socket_path)
    line = (json.dumps(req, separators=(",", ":"), allow_nan=False, default=str) + "\n").encode()
    sock = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM | socket.SOCK_CLOEXEC)
    sock.settimeout(timeout_s)
    try:
        try:
            sock.connect(path)
        except FileNotFoundError:
            raise SocketUnavailable(f"no sepa daemon at {path}: the socket does not exist") from None
        except ConnectionRefusedError:
            raise SocketUnavailable(f"no sepa daemon at {path}: connection refused (stale socket)") from None
        except PermissionError:
            raise SocketUnavailable(
                f"cannot connect to {path}: permission denied (are you in the service's group?)"
            ) from None
        except OSError as exc:
            raise SocketUnavailable(f"cannot connect to {path}: {exc.strerror or exc}") from None
        try:
            sock.sendall(line)
            buf = bytearray()
            while b"\n" not in buf:
                chunk = sock.recv(65536)
                if not chunk:
                    raise SocketUnavailable(f"the daemon at {path} closed the connection without answering")
                buf += chunk
        except socket.timeout:
            raise SocketUnavailable(f"the daemon at {path} did not answer within {timeout_s:g} s") from None
        except OSError as exc:
            raise SocketUnavailable(f"talking to {path}: {exc.strerror or exc}") from None
        return json.loads(bytes(buf[: buf.index(b"\n")]))
    finally:
        sock.close()
