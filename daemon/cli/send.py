"""`sepa send [--config FILE | --socket PATH] COMMAND ...`: one command to a running daemon.

    arm | disarm | estop [--reason TEXT] | reset | hold
    | goto (--q A,B | --tip X,Y) [--time S]
    | track [--set trajectory.KEY=VALUE ...] [--from-here]
    | switch --controller NAME [--set controller.KEY=VALUE ...]

Talks to the socket with the standard library only (:mod:`sepa.service.client`). Exit status:
0 done, 1 refused or failed (the reason printed), 2 bad usage (``malformed``, ``unknown_op``,
``invalid`` answers).
"""

from __future__ import annotations

import argparse
import json
import sys

from sepa.cli._args import add_set, number_pair
from sepa.cli._service import EPILOG, FORMATTER, address, address_parent, call
from sepa.errors import SepaError, UsageError

#: The verb this module adds, and its line in `sepa --help` (also shown before it is registered).
VERB = "send"
HELP = "send a command to a running daemon"


def register(sub: argparse._SubParsersAction) -> None:
    parent = address_parent()
    p = sub.add_parser(
        VERB,
        parents=[parent],
        help=HELP,
        description="Send one command to a running daemon. Commands that move the arm are "
        "validated like a configured trajectory before they are accepted.",
        epilog=EPILOG,
        formatter_class=FORMATTER,
    )
    p.set_defaults(func=lambda a: (p.print_help(sys.stderr), 2)[1])
    cmds = p.add_subparsers(dest="send_command", metavar="COMMAND")
    simple = {
        "arm": "enable the drives and hold the current position (only from disarmed)",
        "disarm": "hold, ramp the torque to zero, disable the drives",
        "reset": "clear a latched fault (the daemon stays disarmed)",
        "hold": "hold where the reference is now",
    }
    for name, text in simple.items():
        c = cmds.add_parser(name, parents=[parent], help=text, description=text)
        _add_json(c)
        c.set_defaults(func=cmd_send, request=lambda a, n=name: {"op": n})
    c = cmds.add_parser(
        "estop",
        parents=[parent],
        help="emergency stop: safe outputs at once, latched fault",
        description="Emergency stop from any state: outputs safe at once, fault latched (reset, then arm).",
    )
    c.add_argument("--reason", default="", help="recorded with the stop")
    _add_json(c)
    c.set_defaults(func=cmd_send, request=lambda a: {"op": "estop", "reason": a.reason})

    c = cmds.add_parser(
        "goto",
        parents=[parent],
        help="planned quintic move to joint angles or a tip position",
        description="Move on a quintic from the measured state (its speed too, while tracking) to rest: to joint angles --q (rad) "
        "or to the tip position --tip (m, inverse kinematics on service.ik_branch), in --time S or "
        "the shortest time within the limits.",
        epilog=EPILOG,
        formatter_class=FORMATTER,
    )
    target = c.add_mutually_exclusive_group(required=True)
    target.add_argument("--q", type=number_pair, metavar="A,B", help="joint angles, rad")
    target.add_argument("--tip", type=number_pair, metavar="X,Y", help="tip position, m")
    c.add_argument("--time", type=_positive, metavar="S", help="duration of the move, s")
    _add_json(c)
    c.set_defaults(func=cmd_send, request=_goto_request)

    c = cmds.add_parser(
        "track",
        parents=[parent],
        help="approach the reference's start, then track it",
        description="Track the configured reference (changed by --set trajectory.KEY=VALUE): a planned "
        "approach to its start first, or --from-here to start it at once from wherever the arm is.",
        epilog=EPILOG,
        formatter_class=FORMATTER,
    )
    add_set(c, metavar="trajectory.KEY=VALUE")
    c.add_argument("--from-here", action="store_true", help="start at once, no approach (disturbance rejection)")
    _add_json(c)
    c.set_defaults(func=cmd_send, request=lambda a: {"op": "track", "set": a.overrides, "from_here": a.from_here})

    c = cmds.add_parser(
        "switch",
        parents=[parent],
        help="switch the control law (bumpless)",
        description="Switch the control law at the next cycle boundary, bumpless (from the measured "
        "state and the last torque); gains changed by --set controller.KEY=VALUE.",
        epilog=EPILOG,
        formatter_class=FORMATTER,
    )
    c.add_argument("--controller", required=True, metavar="NAME", help="the law (e.g. pid, computed-torque)")
    add_set(c, metavar="controller.KEY=VALUE")
    _add_json(c)
    c.set_defaults(func=cmd_send, request=lambda a: {"op": "switch", "controller": a.controller, "set": a.overrides})


def _add_json(c: argparse.ArgumentParser) -> None:
    c.add_argument("--json", action="store_true", help="print the response as JSON")


def _goto_request(a: argparse.Namespace) -> dict:
    return {
        "op": "goto",
        **({"q_rad": list(a.q)} if a.q else {"tip_m": list(a.tip)}),
        **({"time_s": a.time} if a.time else {}),
    }


def _positive(text: str) -> float:
    """A positive, finite number of seconds."""
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a number") from None
    if not (0 < v < float("inf")):
        raise argparse.ArgumentTypeError(f"{text!r} must be a positive number of seconds")
    return v


def cmd_send(args) -> int:
    from sepa.service.client import USAGE_ERRORS

    req = args.request(args)
    resp = call(address(args).socket, req, timeout_s=30.0)
    if getattr(args, "json", False):
        print(json.dumps(resp))
    if resp.get("ok"):
        if not getattr(args, "json", False):
            print(resp.get("message") or "ok")
        return 0
    code = resp.get("error") or "failed"
    message = resp.get("message") or code
    if code in USAGE_ERRORS:
        raise UsageError(message)
    raise SepaError(f"{code}: {message}" if code not in ("refused",) else message)
