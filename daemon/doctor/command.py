"""`sepa doctor [--config FILE] [--duration S] [--json] [--plot FILE.png]`: the command line.

Exactly two entry points, so any CLI can mount the verb: :func:`add_arguments` fills a parser,
:func:`run` runs it. Exit status: 0 ready (warnings allowed), 1 a problem found or the latency
test failed, 2 bad usage or a bad configuration.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

DESCRIPTION = (
    "Check this host for the real-time loop: kernel, governor, SMT, CPU isolation, IRQ affinity, "
    "cpu_dma_latency, RT throttling, RLIMIT_RTPRIO/MEMLOCK of the service, swap, the serial latency timer "
    "and the CAN link the configuration uses, each ok / warning / problem with its fix. Then run the "
    "configured loop on the simulated backend in real time (drives never touched) and, when installed, "
    "cyclictest after it; report wake-up latency percentiles, maximum, late cycles and the margin at the "
    "configured rate. docs/realtime.md: preparing a rig PC."
)
EPILOG = (
    "examples:\n  sepa doctor\n  sepa doctor --config config/rig-pid.toml --duration 5 --plot latency.png   "
    "# on the rig: --config /etc/sepa/sepa.toml\n"
    "  sepa doctor --duration 0 --json      # the checks only\n"
    "exit status: 0 ready (warnings allowed), 1 problems found or the test failed, 2 bad usage"
)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """The doctor's options on ``parser``."""
    parser.description = DESCRIPTION
    parser.epilog = EPILOG
    parser.formatter_class = argparse.RawDescriptionHelpFormatter
    parser.add_argument(
        "--config",
        metavar="FILE",
        help="TOML configuration whose rate, [loop.realtime] and "
        "[daq] link are checked (default: the embedded default)",
    )
    parser.add_argument(
        "--duration",
        metavar="S",
        type=float,
        default=10.0,
        help="length of the latency test, s (default 10; 0 = the checks only)",
    )
    parser.add_argument("--json", action="store_true", help="print the report as one JSON object")
    parser.add_argument("--plot", metavar="FILE.png", help="write the latency histogram (log scale) to this PNG")


def run(args: argparse.Namespace) -> int:
    """Run the checks and the latency test; print the report. Returns the exit status."""
    from sepa.config import load_config
    from sepa.doctor import latency as lat
    from sepa.doctor import report
    from sepa.doctor.checks import LoopNeeds, host_checks
    from sepa.errors import SepaError, UsageError

    def usage(msg: str) -> int:
        print(f"sepa doctor: error: {msg}", file=sys.stderr)
        return 2

    duration = args.duration
    if duration is None or not duration >= 0 or duration == float("inf"):
        return usage(f"--duration: {duration} must be 0 (checks only) or a positive number of seconds")
    if args.plot and duration == 0:
        return usage("--plot needs a latency test (--duration > 0)")
    if args.plot and Path(args.plot).suffix.lower() != ".png":
        return usage(f"--plot {args.plot}: the file name must end in .png")
    if args.plot and not Path(args.plot).absolute().parent.is_dir():
        return usage(f"--plot {args.plot}: no directory {Path(args.plot).absolute().parent}")
    try:
        loaded = load_config(args.config, [])
    except UsageError as exc:
        return usage(str(exc))
    cfg = loaded.config
    needs = LoopNeeds.from_config(cfg)
    findings = host_checks(needs)
    config = {
        "source": loaded.source,
        "rate_hz": cfg.loop.rate_hz,
        "period_us": needs.period_us,
        "backend": cfg.daq.backend,
        "fifo_priority": needs.fifo_priority,
        "lock_memory": needs.lock_memory,
        "cpus": list(needs.cpus) if needs.cpus else None,
    }

    latency = error = plot = None
    verdict = None
    if duration > 0:
        if not args.json:
            print(
                f"sepa doctor: running the loop for {duration:g} s at {cfg.loop.rate_hz:g} Hz (simulated backend)...",
                file=sys.stderr,
                flush=True,
            )
        try:
            loop = lat.run_loop_latency(loaded, duration)
        except UsageError as exc:
            return usage(str(exc))
        except SepaError as exc:
            error = f"latency test failed: {exc}"
        else:
            cyclic = lat.run_cyclictest_beside(loop, needs.fifo_priority, list(needs.cpus) if needs.cpus else None)
            verdict = lat.verdict(loop, cyclic)
            latency = report.latency_dict(loop, cyclic, verdict)
            if args.plot:
                title = (
                    f"sepa doctor: wake-up latency at {loop.rate_hz:g} Hz, {loop.duration_s:g} s, "
                    f"kernel {report.host_dict()['kernel']}"
                )
                try:
                    report.plot_histogram(Path(args.plot), loop, cyclic, title)
                    plot = str(args.plot)
                except OSError as exc:
                    error = f"--plot {args.plot}: {exc.strerror or exc}"
    status = report.overall(findings, verdict, latency_failed=error is not None)
    doc = report.document(config, findings, latency, error, plot, status)
    if args.json:
        print(json.dumps(doc))
    else:
        print(report.format_text(doc))
    return 1 if status == "problem" else 0
