"""The log-analysis commands: ``sepa analyze``, ``compare``, ``validate-model``, ``identify``, ``export``.

``register(subparsers)`` adds the five parsers; each sets ``func``. Warnings about the log
(truncation with the bytes lost, missing parts, gaps) go to stderr as ``warning: …`` lines; a
progress bar appears on stderr when it is a terminal and the work takes more than a moment.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path

from sepa.errors import UsageError

EPILOG_PARTS = ("LOG: a .mcap log; the rotated parts of one run (run.mcap run.001.mcap …) may be given "
                "together, and a first part alone brings its later parts in.")


def to_json(obj) -> str:
    """JSON with non-finite floats as null (a NaN sensor reading must not make invalid JSON)."""
    def clean(x):
        if isinstance(x, float):
            return x if math.isfinite(x) else None
        if isinstance(x, dict):
            return {str(k): clean(v) for k, v in x.items()}
        if isinstance(x, (list, tuple)):
            return [clean(v) for v in x]
        if hasattr(x, "tolist"):
            return clean(x.tolist())
        return x
    return json.dumps(clean(obj), allow_nan=False)


def _window_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--from", dest="t_from", type=float, metavar="S", help="start of the window, loop time t_s (s)")
    p.add_argument("--to", dest="t_to", type=float, metavar="S", help="end of the window, loop time t_s (s)")


def _check_window(args) -> None:
    for name in ("t_from", "t_to"):
        v = getattr(args, name, None)
        if v is not None and not math.isfinite(v):
            raise UsageError(f"--{name[2:]} {v}: must be a finite time in s")
    if args.t_from is not None and args.t_to is not None and args.t_from > args.t_to:
        raise UsageError(f"--from {args.t_from:g} s is after --to {args.t_to:g} s")


def _out_path(value: str | None, suffix: str, flag: str) -> Path | None:
    if value is None:
        return None
    p = Path(value)
    if not p.name.lower().endswith(suffix):
        raise UsageError(f"{flag} {value}: the file name must end in {suffix}")
    if not p.parent.exists():
        raise UsageError(f"{flag} {value}: directory {p.parent} does not exist")
    return p


def _load(paths):
    from .loading import load_run

    log, notes = load_run(paths)
    for n in notes:
        print(f"note: {n}", file=sys.stderr)
    for w in log.warnings:
        print(f"warning: {w}", file=sys.stderr)
    return log


def register(sub: argparse._SubParsersAction) -> None:
    fmt = argparse.RawDescriptionHelpFormatter

    p = sub.add_parser(
        "analyze", help="metrics, report and plots of a recorded run over any window",
        description="Compute a recorded run's metrics over a time window: every key of `sepa run --json` plus "
        "tracking-error statistics, step responses (overshoot, 10–90 % rise, 2 % settling, from the logged "
        "reference), control effort and time in saturation, loop timing histograms and late cycles, guard and "
        "other events, recorder drops and damage (docs/analysis.md). A truncated log is analysed up to its last "
        "complete chunk, with a warning saying how much was lost.",
        epilog=EPILOG_PARTS + "\nexamples:\n  sepa analyze logs/run.mcap --report run.html\n"
        "  sepa analyze logs/run.mcap --from 2 --to 4 --json", formatter_class=fmt)
    p.add_argument("logs", nargs="+", metavar="LOG", help="the log (or the parts of one run)")
    _window_args(p)
    p.add_argument("--json", action="store_true", help="print the metrics as one JSON object")
    p.add_argument("--report", metavar="FILE.html", help="write a self-contained HTML report with every plot")
    p.add_argument("--plot", metavar="FILE.png", help="write the overview figure as PNG")
    p.set_defaults(func=cmd_analyze)

    p = sub.add_parser(
        "compare", help="several runs side by side: metrics table and overlaid plots",
        description="Analyse several runs over the same window and show their metrics side by side (a table, or "
        "JSON), with overlaid angle, error, torque, phase-plane and timing plots in the report — e.g. one "
        "controller at 100 Hz and at 1 kHz, or two gain sets.",
        epilog="Each LOG is one run (a first part brings its later parts in).\nexample:\n"
        "  sepa compare logs/ct-100hz.mcap logs/ct-1khz.mcap --report compare.html", formatter_class=fmt)
    p.add_argument("logs", nargs="+", metavar="LOG", help="two or more runs")
    _window_args(p)
    p.add_argument("--json", action="store_true", help="print the comparison as JSON")
    p.add_argument("--report", metavar="FILE.html", help="write a self-contained HTML report")
    p.set_defaults(func=cmd_compare)

    p = sub.add_parser(
        "validate-model", help="hold a robot model against a recorded run",
        description="Replay the logged reference through the logged controller (rebuilt from the configuration in "
        "the log) on the model, closed loop from the logged initial state, and compare angle and speed traces; "
        "and, since a closed loop hides model error, the model's one-step and short-horizon open-loop "
        "predictions under the logged commands. Default model: the run's controller estimate.",
        epilog=EPILOG_PARTS + "\nexamples:\n  sepa validate-model logs/run.mcap\n"
        "  sepa validate-model logs/run.mcap --robot rig --plot validation.png", formatter_class=fmt)
    p.add_argument("logs", nargs="+", metavar="LOG")
    _window_args(p)
    p.add_argument("--robot", metavar="KIND", help="validate the nominal model of this robot kind instead "
                   "(multicell, sepa-normal, sepa-redundant, sepa-serial, rig)")
    p.add_argument("--horizon", type=float, default=None, metavar="S", help="open-loop prediction horizon, s (default 0.05)")
    p.add_argument("--json", action="store_true", help="print the result as JSON")
    p.add_argument("--plot", metavar="FILE.png", help="write the overlay figure as PNG")
    p.set_defaults(func=cmd_validate)

    p = sub.add_parser(
        "identify", help="least-squares friction and inertia-scale estimates from a run",
        description="Estimate per-joint Coulomb and viscous friction and an inertia scale factor, with 95 % "
        "confidence intervals, from a run with enough excitation (e.g. a fast sine): "
        "τ − (V̂ + Ĝ) = s·M̂(q) q̈ + f sgn(q̇) + b q̇ with the nominal model, both sides through one zero-phase "
        "low-pass. Refuses, with the reason, when the excitation is insufficient.",
        epilog=EPILOG_PARTS + "\nexample:\n  sepa identify logs/fast-sine.mcap --write-config identified.toml",
        formatter_class=fmt)
    p.add_argument("logs", nargs="+", metavar="LOG")
    _window_args(p)
    p.add_argument("--cutoff", type=float, default=None, metavar="HZ", help="zero-phase low-pass cut-off, Hz (default 5)")
    p.add_argument("--min-speed", type=float, default=None, metavar="RAD_S",
                   help="exclude speeds below this, rad/s (default 0.05)")
    p.add_argument("--speed-source", choices=("pot", "tach"), default="pot",
                   help="derive q̇, q̈ from the potentiometer (default) or the tachometer")
    p.add_argument("--json", action="store_true", help="print the result as JSON")
    p.add_argument("--write-config", metavar="FILE", help="write a TOML [controller.model] table with the identified values")
    p.set_defaults(func=cmd_identify)

    p = sub.add_parser(
        "export", help="the cycle channel as CSV",
        description="Write the /sepa/cycle records as CSV (array fields flattened as name_0, name_1 …; floats "
        "exact) for other tools.", epilog=EPILOG_PARTS, formatter_class=fmt)
    p.add_argument("logs", nargs="+", metavar="LOG")
    p.add_argument("--csv", metavar="FILE", help="output file (default: standard output)")
    _window_args(p)
    p.set_defaults(func=cmd_export)


# --- commands ---------------------------------------------------------------------------------------

def cmd_analyze(args) -> int:
    from . import metrics, plots, report
    from .loading import log_config

    _check_window(args)
    rep = _out_path(args.report, ".html", "--report")
    png = _out_path(args.plot, ".png", "--plot")
    log = _load(args.logs)
    try:
        config = log_config(log)
    except Exception:  # noqa: BLE001 - analysed without it
        config = None
    result = metrics.analyze(log, args.t_from, args.t_to, config=config)
    cyc = metrics.window(log.cycles, args.t_from, args.t_to)
    limits = [ch.limit_v for ch in config.output.channels] if config is not None else []
    if rep is not None:
        report.run_report(rep, cyc, result, limits)
        print(f"report: {rep}", file=sys.stderr)
    if png is not None:
        fig = plots.figure_main(cyc, result["events"], len(result["outputs"]),
                                f"{Path(result['log']).name if result['log'] else 'log'}: {result.get('controller') or ''}")
        png.write_bytes(plots.png_bytes(fig))
        print(f"plot: {png}", file=sys.stderr)
    print(to_json(result) if args.json else metrics.format_text(result))
    return 0


def cmd_compare(args) -> int:
    from . import compare, report

    _check_window(args)
    if len(args.logs) < 2:
        raise UsageError("compare needs at least two LOG runs")
    rep = _out_path(args.report, ".html", "--report")
    logs = [_load([p]) for p in args.logs]
    labels = compare.run_labels([Path(p) for p in args.logs])
    result = compare.compare(logs, labels, args.t_from, args.t_to)
    if rep is not None:
        report.compare_report(rep, labels, result["runs"], compare.windows_of(logs, args.t_from, args.t_to),
                              list(result["table"].items()))
        print(f"report: {rep}", file=sys.stderr)
    print(to_json(result) if args.json else compare.format_table(result))
    return 0


def cmd_validate(args) -> int:
    from . import plots, validate

    _check_window(args)
    png = _out_path(args.plot, ".png", "--plot")
    log = _load(args.logs)
    horizon = validate.HORIZON_S if args.horizon is None else args.horizon
    result, replay = validate.validate_model(log, args.robot, horizon, t_from=args.t_from, t_to=args.t_to)
    if png is not None:
        png.write_bytes(plots.png_bytes(validate.figure_validation(replay, result)))
        print(f"plot: {png}", file=sys.stderr)
    for w in result["warnings"][len(log.warnings):]:
        print(f"warning: {w}", file=sys.stderr)
    print(to_json(validate.public(result)) if args.json else validate.format_text(result))
    return 0


def cmd_identify(args) -> int:
    from dataclasses import replace

    from . import identify as ident
    from .metrics import window

    _check_window(args)
    log = _load(args.logs)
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
        Path(args.write_config).write_text(ident.config_fragment(result, ", ".join(str(p) for p in log.paths)))
        print(f"config fragment: {args.write_config}", file=sys.stderr)
    print(to_json(result) if args.json else ident.format_text(result))
    return 0


def cmd_export(args) -> int:
    from .export import export_csv
    from .metrics import window

    _check_window(args)
    log = _load(args.logs)
    cyc = window(log.cycles, args.t_from, args.t_to)
    n = export_csv(cyc, args.csv)
    if args.csv:
        print(f"exported {n} cycles to {args.csv}", file=sys.stderr)
    return 0
