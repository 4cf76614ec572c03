"""`sepa doctor`: check this host for real-time work and measure the loop's latency.

The checks, the latency test and their options are :mod:`sepa.doctor.command`'s; this module only
mounts them as a verb.
"""

from __future__ import annotations

import argparse

#: The verb this module adds, and its line in `sepa --help` (also shown before it is registered).
VERB = "doctor"
HELP = "check this host for real-time work and measure the loop's latency"


def register(sub: argparse._SubParsersAction) -> None:
    from sepa.doctor.command import add_arguments, run

    p = sub.add_parser(VERB, help=HELP, description=HELP[0].upper() + HELP[1:] + ".")
    add_arguments(p)
    p.set_defaults(func=run)
