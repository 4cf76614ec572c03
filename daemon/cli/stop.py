"""`sepa stop [--config FILE | --socket PATH] [--timeout S]`: controlled stop of a running daemon.

Talks to the socket with the standard library only (:mod:`sepa.service.client`); SIGTERM to the
lock's holder when the socket does not take the command, SIGKILL after ``--timeout``.
"""

from __future__ import annotations

import argparse
import os
import signal
import sys
import time

from sepa.cli._service import EPILOG, FORMATTER, address, address_parent, call
from sepa.errors import SepaError, UsageError

#: The verb this module adds, and its line in `sepa --help` (also shown before it is registered).
VERB = "stop"
HELP = "controlled stop of a running daemon"


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        VERB,
        parents=[address_parent()],
        help=HELP,
        description="Controlled stop: hold, ramp the torque to zero, disable the drives, close the "
        "log, exit. If the daemon has not exited within --timeout it is killed (SIGKILL).",
        epilog=EPILOG,
        formatter_class=FORMATTER,
    )
    p.add_argument(
        "--timeout",
        metavar="S",
        type=float,
        help="seconds to wait before SIGKILL (default: service.stop_timeout_s, 15)",
    )
    p.set_defaults(func=cmd_stop)


def cmd_stop(args) -> int:
    from sepa.service.client import SocketUnavailable
    from sepa.service.instance import running_daemon, wait_for_exit

    where = address(args)
    sock, paths = where.socket, where.paths
    timeout = args.timeout if args.timeout is not None else where.stop_timeout_s
    if not timeout > 0:
        raise UsageError(f"--timeout: {timeout} must be positive")
    t0 = time.monotonic()
    pid = 0
    try:
        resp = call(sock, {"op": "stop"}, timeout_s=min(timeout, 10.0))
    except SocketUnavailable as exc:
        problem = str(exc)
    else:
        pid = int((resp.get("data") or {}).get("pid") or 0) if resp.get("ok") else 0
        problem = f"stop: {resp.get('error')}: {resp.get('message')}" if not resp.get("ok") else ""
    if not pid:  # nobody answered, or the loop did not take the command: signal the lock's holder
        holder = running_daemon(paths)
        if not holder or not holder.get("pid"):
            raise SepaError(problem or f"no sepa daemon runs at {sock}")
        pid = int(holder["pid"])
        print(f"{problem}; sending SIGTERM to pid {pid} (from its lock)", file=sys.stderr)
        try:
            os.kill(pid, signal.SIGTERM)
        except ProcessLookupError:
            print(f"sepa daemon pid {pid} already exited")
            return 0
    left = max(0.0, timeout - (time.monotonic() - t0))
    if wait_for_exit(pid, left):
        print(f"sepa daemon pid {pid} stopped")
        return 0
    try:
        if os.getpgid(pid) == pid:
            os.killpg(pid, signal.SIGKILL)  # its writer and socket server are in its process group
        else:
            os.kill(pid, signal.SIGKILL)
    except ProcessLookupError:
        print(f"sepa daemon pid {pid} stopped")
        return 0
    wait_for_exit(pid, 5.0)
    print(
        f"sepa stop: the daemon (pid {pid}) did not stop within {timeout:g} s: killed (SIGKILL); its log may "
        "need `sepa log salvage`",
        file=sys.stderr,
    )
    return 1
