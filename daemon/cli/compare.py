"""`sepa compare LOG LOG...`: several runs side by side, a metrics table and overlaid plots."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from sepa.cli._logs import FORMATTER, add_window, check_window, load, out_path, to_json
from sepa.errors import UsageError

#: The verb this module adds, and its line in `sepa --help` (also shown before it is registered).
VERB = "compare"
HELP = "several runs side by side: metrics table and overlaid plots"


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        VERB,
        help=HELP,
        description="Analyse several runs over the same window and show their metrics side by side (a table, or "
        "JSON), with overlaid angle, error, torque, phase-plane and timing plots in the report — e.g. one "
        "controller at 100 Hz and at 1 kHz, or two gain sets.",
        epilog="Each LOG is one run (a first part brings its later parts in).\nexample:\n"
        "  sepa compare logs/ct-100hz.mcap logs/ct-1khz.mcap --report compare.html",
        formatter_class=FORMATTER,
    )
    p.add_argument("logs", nargs="+", metavar="LOG", help="two or more runs")
    add_window(p)
    p.add_argument("--json", action="store_true", help="print the comparison as JSON")
    p.add_argument("--report", metavar="FILE.html", help="write a self-contained HTML report")
    p.set_defaults(func=cmd_compare)


def cmd_compare(args) -> int:
    from sepa.analysis import compare

    check_window(args)
    if len(args.logs) < 2:
        raise UsageError("compare needs at least two LOG runs")
    rep = out_path(args.report, ".html", "--report")
    logs = [load([p]) for p in args.logs]
    labels = compare.run_labels([Path(p) for p in args.logs])
    result = compare.compare(logs, labels, args.t_from, args.t_to)
    if rep is not None:
        from sepa.analysis import report

        report.compare_report(
            rep, labels, result["runs"], compare.windows_of(logs, args.t_from, args.t_to), list(result["table"].items())
        )
        print(f"report: {rep}", file=sys.stderr)
    print(to_json(result) if args.json else compare.format_table(result))
    return 0
