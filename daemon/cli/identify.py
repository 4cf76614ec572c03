"""`sepa identify LOG...`: least-squares friction and inertia-scale estimates from a run."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from sepa.cli._args import add_config
from sepa.cli._logs import EPILOG_PARTS, FORMATTER, add_window, check_window, load, to_json
from sepa.errors import UsageError

#: The verb this module adds, and its line in `sepa --help` (also shown before it is registered).
VERB = "identify"
HELP = "least-squares friction and inertia-scale estimates from a run"


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        VERB,
        help=HELP,
        description="Estimate per-joint Coulomb and viscous friction and an inertia scale factor, with 95 % "
        "confidence intervals, from a run with enough excitation (e.g. a fast sine): "
        "τ − (V̂ + Ĝ) = s·M̂(q) q̈ + f sgn(q̇) + b q̇ with the nominal model, both sides through one zero-phase "
        "low-pass. Refuses, with the reason, when the excitation is insufficient.",
        epilog=EPILOG_PARTS + "\nexamples:\n  sepa identify logs/fast-sine.mcap --write-config identified.toml\n"
        "  sepa identify logs/fast-sine.mcap --config config/default.toml --write-config rig-identified.toml",
        formatter_class=FORMATTER,
    )
    p.add_argument("logs", nargs="+", metavar="LOG")
    add_window(p)
    p.add_argument(
        "--cutoff", type=float, default=None, metavar="HZ", help="zero-phase low-pass cut-off, Hz (default 5)"
    )
    p.add_argument(
        "--min-speed", type=float, default=None, metavar="RAD_S", help="exclude speeds below this, rad/s (default 0.05)"
    )
    p.add_argument(
        "--speed-source",
        choices=("pot", "tach"),
        default="pot",
        help="derive q̇, q̈ from the potentiometer (default) or the tachometer",
    )
    p.add_argument("--json", action="store_true", help="print the result as JSON")
    p.add_argument(
        "--write-config",
        metavar="FILE",
        help="write a configuration with the identified [controller.model]: --config's file with that "
        "table replaced (every other line kept), else the run's own configuration, complete",
    )
    add_config(p, help="with --write-config: the configuration to merge the identified model into")
    p.set_defaults(func=cmd_identify)


def cmd_identify(args) -> int:
    from dataclasses import replace

    from sepa.analysis import identify as ident
    from sepa.analysis.metrics import window

    check_window(args)
    if args.config is not None and not args.write_config:
        raise UsageError("--config is the configuration --write-config merges into: give --write-config FILE")
    if args.config is not None and not Path(args.config).is_file():
        raise UsageError(f"--config {args.config}: no such file")
    log = load(args.logs)
    if args.t_from is not None or args.t_to is not None:
        log = replace(log, cycles=window(log.cycles, args.t_from, args.t_to))
    kw = {"speed_source": args.speed_source}
    if args.cutoff is not None:
        kw["cutoff_hz"] = args.cutoff
    if args.min_speed is not None:
        if not args.min_speed >= 0:
            raise UsageError(f"--min-speed {args.min_speed}: must be ≥ 0 rad/s")
        kw["min_speed_rad_s"] = args.min_speed
    try:
        result = ident.identify(log, **kw)
    except ident.IdentificationRefused as exc:
        if args.json:
            print(to_json(exc.result))
            for r in exc.reasons:
                print(f"refused: {r}", file=sys.stderr)
            return 1
        raise
    if args.write_config:
        built_from = ident.write_config(result, log, Path(args.write_config), args.config)
        print(f"configuration written: {args.write_config} ({built_from})", file=sys.stderr)
    print(to_json(result) if args.json else ident.format_text(result))
    return 0
