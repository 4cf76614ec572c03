"""`sepa run`: the configured task in the foreground, summarised from its log."""

from __future__ import annotations

import argparse
import json
import os
import sys

from sepa.cli._args import add_config, add_set

#: The verb this module adds, and its line in `sepa --help` (also shown before it is registered).
VERB = "run"
HELP = "run the configured task in the foreground and summarise its log"


#: The override ``--no-approach`` stands for.
NO_APPROACH_OVERRIDE = "trajectory.approach=false"
#: The override ``--live`` stands for (`sepa start --live` too).
LIVE_OVERRIDE = "live.enabled=true"


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        VERB,
        help=HELP,
        description="Run the configured task in the foreground (Ctrl-C is a controlled stop) and print a "
        "summary computed from the recorded log. Without --config the embedded default runs: the simulated "
        "two-cell rig, computed torque with integral action on the medium sine, 1 kHz, 10 s.",
        epilog="examples:\n  sepa run --lockstep --duration 2 --json\n  sepa run --duration 3 --set controller.name=pid "
        "--set 'sim.initial_q_rad=[0.436, 1.833]'\n  sepa run --config config/rig-robust.toml --set loop.rate_hz=200 "
        "--duration 3\n(at 100 Hz the 50 Hz tachometer filter of rig-robust.toml is at Nyquist: config/rig-robust-100hz.toml "
        "uses 40 Hz)",
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    add_config(p)
    add_set(p, help="override a config key by its dotted path; VALUE is TOML, else a plain string (repeatable)")
    p.add_argument("--duration", metavar="S", type=float, help="task length, s (default: loop.duration_s)")
    p.add_argument("--lockstep", action="store_true", help="simulated time, as fast as the CPU allows (sim backend)")
    p.add_argument(
        "--no-approach",
        action="store_true",
        help="refuse to start when the arm is not at the trajectory's start (no approach move)",
    )
    p.add_argument("--log", metavar="PATH", help="log file (default: <recorder.directory>/run-<time>.mcap)")
    p.add_argument(
        "--live",
        action="store_true",
        help="serve live telemetry for Foxglove on ws://live.host:live.port (default 127.0.0.1:8765, read-only)",
    )
    p.add_argument("--json", action="store_true", help="print the summary as one JSON object")
    p.set_defaults(func=cmd_run)


def run_overrides(args: argparse.Namespace) -> list[str]:
    """The ``--set`` overrides of the parsed options, with those the flags stand for appended."""
    overrides = list(args.overrides)
    if args.lockstep:
        overrides.append("sim.time_base=lockstep")
    if args.no_approach:
        overrides.append(NO_APPROACH_OVERRIDE)
    if getattr(args, "live", False):
        overrides.append(LIVE_OVERRIDE)
    return overrides


def cmd_run(args: argparse.Namespace) -> int:
    from sepa.errors import UsageError
    from sepa.recorder.spawn import prestart_writer

    overrides = run_overrides(args)
    if args.duration is not None and not args.duration > 0:
        raise UsageError(f"--duration: {args.duration} must be positive")
    # this process runs the loop: no idle BLAS worker threads in it (numpy is not imported yet), nor
    # their buffers for mlockall to fault in (≈ 40 MB); set before the writer starts with this environment
    os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
    prestart_writer()  # the log's writer process starts while this one imports and builds the loop
    from sepa.config import load_config
    from sepa.run import run_task
    from sepa.summary import format_text

    loaded = load_config(args.config, overrides)
    announce_live(loaded.config.live)
    result = run_task(loaded, log_path=args.log, duration_s=args.duration, install_sigint=True)
    for w in result.warnings:
        print(f"warning: {w}", file=sys.stderr)
    if args.json:
        print(json.dumps(result.summary))
    else:
        print(format_text(result.summary))
    return 1 if result.summary["state"] == "faulted" else 0


def announce_live(live) -> None:
    """With ``[live] enabled``: refuse now if its port cannot be bound, else say where to connect."""
    if not live.enabled:
        return
    from sepa.errors import SepaError
    from sepa.live import LiveError, check_port, url

    try:
        check_port(live.host, live.port)
    except LiveError as exc:
        raise SepaError(str(exc)) from None
    print(
        f"live telemetry (read-only, {live.rate_hz:g} Hz): connect Foxglove to {url(live.host, live.port)}",
        file=sys.stderr,
    )
