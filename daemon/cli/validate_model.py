"""`sepa validate-model LOG...`: hold a robot model against a recorded run."""

from __future__ import annotations

import argparse
import sys

from sepa.cli._logs import EPILOG_PARTS, FORMATTER, add_window, check_window, load, out_path, to_json

#: The verb this module adds, and its line in `sepa --help` (also shown before it is registered).
VERB = "validate-model"
HELP = "hold a robot model against a recorded run"


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        VERB,
        help=HELP,
        description="Replay the logged reference through the logged controller (rebuilt from the configuration in "
        "the log) on the model, closed loop from the logged initial state, and compare angle and speed traces; "
        "and, since a closed loop hides model error, the model's one-step and short-horizon open-loop "
        "predictions under the logged commands. Default model: the run's controller estimate.",
        epilog=EPILOG_PARTS + "\nexamples:\n  sepa validate-model logs/run.mcap\n"
        "  sepa validate-model logs/run.mcap --robot rig --plot validation.png",
        formatter_class=FORMATTER,
    )
    p.add_argument("logs", nargs="+", metavar="LOG")
    add_window(p)
    p.add_argument(
        "--robot",
        metavar="KIND",
        help="validate the nominal model of this robot kind instead "
        "(multicell, sepa-normal, sepa-redundant, sepa-serial, rig)",
    )
    p.add_argument(
        "--horizon", type=float, default=None, metavar="S", help="open-loop prediction horizon, s (default 0.05)"
    )
    p.add_argument("--json", action="store_true", help="print the result as JSON")
    p.add_argument("--plot", metavar="FILE.png", help="write the overlay figure as PNG")
    p.set_defaults(func=cmd_validate)


def cmd_validate(args) -> int:
    from sepa.analysis import validate

    check_window(args)
    png = out_path(args.plot, ".png", "--plot")
    log = load(args.logs)
    horizon = validate.HORIZON_S if args.horizon is None else args.horizon
    result, replay = validate.validate_model(log, args.robot, horizon, t_from=args.t_from, t_to=args.t_to)
    if png is not None:
        from sepa.analysis import plots

        png.write_bytes(plots.png_bytes(validate.figure_validation(replay, result)))
        print(f"plot: {png}", file=sys.stderr)
    for w in result["warnings"][len(log.warnings) :]:
        print(f"warning: {w}", file=sys.stderr)
    print(to_json(validate.public(result)) if args.json else validate.format_text(result))
    return 0
