"""`sepa doctor`: registers the verb; the machinery and its options are sepa.doctor.command's."""

from __future__ import annotations

import argparse


def register(sub: argparse._SubParsersAction) -> None:
    from sepa.doctor.command import add_arguments, run

    p = sub.add_parser("doctor", help="check this host for real-time work and measure the loop's latency")
    add_arguments(p)
    p.set_defaults(func=run)
