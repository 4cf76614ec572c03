"""`sepa export LOG... [--csv FILE]`: the cycle channel as CSV."""

from __future__ import annotations

import argparse
import sys

from sepa.cli._logs import EPILOG_PARTS, FORMATTER, add_window, check_window, load

#: The verb this module adds, and its line in `sepa --help` (also shown before it is registered).
VERB = "export"
HELP = "the cycle channel as CSV"


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        VERB,
        help=HELP,
        description="Write the /sepa/cycle records as CSV (array fields flattened as name_0, name_1 …; floats "
        "exact) for other tools.",
        epilog=EPILOG_PARTS + "\nexamples:\n  sepa export logs/run.mcap --csv run.csv\n"
        "  sepa export logs/run.mcap --from 2 --to 3 --csv window.csv",
        formatter_class=FORMATTER,
    )
    p.add_argument("logs", nargs="+", metavar="LOG")
    p.add_argument("--csv", metavar="FILE", help="output file (default: standard output)")
    add_window(p)
    p.set_defaults(func=cmd_export)


def cmd_export(args) -> int:
    from sepa.analysis.export import export_csv
    from sepa.analysis.metrics import window

    check_window(args)
    log = load(args.logs)
    cyc = window(log.cycles, args.t_from, args.t_to)
    n = export_csv(cyc, args.csv)
    if args.csv:
        print(f"exported {n} cycles to {args.csv}", file=sys.stderr)
    return 0
