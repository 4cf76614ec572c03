"""`sepa analyze LOG...`: metrics, report and plots of a recorded run over any window."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from sepa.cli._logs import EPILOG_PARTS, FORMATTER, add_window, check_window, load, out_path, to_json

#: The verb this module adds, and its line in `sepa --help` (also shown before it is registered).
VERB = "analyze"
HELP = "metrics, report and plots of a recorded run over any window"


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        VERB,
        help=HELP,
        description="Compute a recorded run's metrics over a time window: every key of `sepa run --json` plus "
        "tracking-error statistics, step responses (overshoot, 10–90 % rise, 2 % settling, from the logged "
        "reference), control effort and time in saturation, loop timing histograms and late cycles, guard and "
        "other events, recorder drops and damage (docs/analysis.md). A truncated log is analysed up to its last "
        "complete chunk, with a warning saying how much was lost.",
        epilog=EPILOG_PARTS + "\nexamples:\n  sepa analyze logs/run.mcap --report run.html\n"
        "  sepa analyze logs/run.mcap --from 2 --to 4 --json",
        formatter_class=FORMATTER,
    )
    p.add_argument("logs", nargs="+", metavar="LOG", help="the log (or the parts of one run)")
    add_window(p)
    p.add_argument("--json", action="store_true", help="print the metrics as one JSON object")
    p.add_argument("--report", metavar="FILE.html", help="write a self-contained HTML report with every plot")
    p.add_argument("--plot", metavar="FILE.png", help="write the overview figure as PNG")
    p.set_defaults(func=cmd_analyze)


def _import_figure_modules() -> None:
    """The modules the figures need (~0.7 s of imports), imported by a thread while the log is read:
    the read's decompression runs in threads that release the GIL, so a CPU is free meanwhile."""
    import sepa.analysis.plots  # noqa: F401
    import sepa.analysis.report  # noqa: F401
    import sepa.config  # noqa: F401


def cmd_analyze(args) -> int:
    from sepa.analysis import metrics

    check_window(args)
    rep = out_path(args.report, ".html", "--report")
    png = out_path(args.plot, ".png", "--plot")
    figures = rep is not None or png is not None
    ahead = None
    if figures:  # matplotlib and the configuration model imported while the log is read
        import threading

        import sepa.analysis.loading  # noqa: F401 - what the read imports, before the thread starts

        ahead = threading.Thread(target=_import_figure_modules, name="sepa-import", daemon=True)
        ahead.start()
    # only the fields the metrics (and the figures) read, decoded straight from each chunk: one
    # extraction that both share; the full record array is never built
    log = load(args.logs, columns=metrics.REPORT_FIELDS if figures else metrics.FIELDS, records=False)
    if ahead is not None:
        ahead.join()
    config = None
    if rep is not None or png is not None:  # the plots need the validated configuration; --json does not
        from sepa.analysis.loading import log_config

        try:
            config = log_config(log)
        except Exception:  # noqa: BLE001 - analysed without it
            config = None
    renderer = None
    if rep is not None or png is not None:  # the window and the output limits the figures are drawn for
        cyc = metrics.window(log.cycles, args.t_from, args.t_to)
        limits = [ch.limit_v for ch in config.output.channels] if config is not None else []
    if rep is not None:  # the report's figures that need no metrics render while they are computed
        from sepa.analysis import report
        from sepa.analysis.loading import rate_of

        renderer = report.FigureRenderer(cyc, log.events, rate_of(log), limits)
    try:
        result = metrics.analyze(log, args.t_from, args.t_to, config=config)
    except BaseException:
        if renderer is not None:
            renderer.close()
        raise
    if rep is None and png is None:
        print(to_json(result) if args.json else metrics.format_text(result))
        return 0
    if rep is not None:
        from sepa.analysis import report

        report.run_report(rep, cyc, result, limits, renderer=renderer)
        print(f"report: {rep}", file=sys.stderr)
    if png is not None:
        from sepa.analysis import plots, report
        from sepa.summary import segments_text

        name = Path(result["log"]).name if result["log"] else "log"
        ctrl = segments_text(result["controllers"]) if result.get("controllers") else result.get("controller") or ""
        fig = plots.figure_main(
            plots.columns(cyc),  # each plotted field copied once
            result["events"],
            len(result["outputs"]),
            f"{name}: {ctrl}",
            spans=result.get("untracked"),
            final_state=report.end_state(result),
            joints=result["joints"],
        )
        png.write_bytes(plots.png_bytes(fig))
        print(f"plot: {png}", file=sys.stderr)
    print(to_json(result) if args.json else metrics.format_text(result))
    return 0
