"""`sepa log salvage FILE [-o OUT] [--json]`: rewrite a truncated log into a valid MCAP file.

An intact log (complete, no damage) is not copied: the command says there is nothing to salvage
and exits 0.

``register(subparsers)`` adds the ``log`` command with its ``salvage`` sub-command; a later
``sepa log`` sub-command joins ``register_log_commands``.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from sepa.errors import SepaError, UsageError

#: The verb this module adds, and its line in `sepa --help` (also shown before it is registered).
VERB = "log"
HELP = "work with recorded MCAP logs"


def register(subparsers) -> argparse.ArgumentParser:
    log = subparsers.add_parser(VERB, help=HELP, description="Work with recorded MCAP logs.")
    log_sub = log.add_subparsers(dest="log_command", metavar="LOG_COMMAND")
    register_log_commands(log_sub)
    log.set_defaults(func=lambda args: (log.print_help(), 2)[1])
    return log


def register_log_commands(log_subparsers) -> None:
    p = log_subparsers.add_parser(
        "salvage",
        help="rewrite a truncated log (writer killed, disk full) into a valid one",
        description="Copy every complete record of a truncated MCAP log and append a new summary "
        "and footer, so any MCAP reader reads it completely. An intact log is not copied.",
        epilog="examples:\n  sepa log salvage logs/cut.mcap\n  sepa log salvage logs/cut.mcap -o /tmp/fixed.mcap --json\n"
        "  sepa log salvage logs/run.mcap      # intact: nothing to salvage, no copy",
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("file", type=Path, metavar="FILE", help="the truncated .mcap file")
    p.add_argument(
        "-o",
        "--output",
        type=Path,
        metavar="OUT",
        help="output file (default: FILE with .salvaged.mcap); never overwritten",
    )
    p.add_argument("--json", action="store_true", help="print the report as JSON")
    p.set_defaults(func=run_salvage)


def default_output(src: Path) -> Path:
    name = src.name[: -len(".mcap")] if src.name.endswith(".mcap") else src.name
    return src.with_name(f"{name}.salvaged.mcap")


def run_salvage(args) -> int:
    from sepa.recorder.reader import LogReadError
    from sepa.recorder.salvage import intact, salvage

    src: Path = args.file
    if not src.is_file():
        raise UsageError(f"FILE {src}: no such file")
    try:
        whole = intact(src)
    except LogReadError as exc:
        raise SepaError(f"salvage: {exc}") from None
    if whole is not None:  # no copy written: an identical file helps nobody
        if args.json:
            print(json.dumps({"source": str(src), "output": None, "intact": True, "cycles": whole.cycles}, indent=2))
        else:
            also = "; it is itself a salvaged copy" if whole.salvaged_copy else ""
            print(f"nothing to salvage: {src} is intact ({whole.cycles} cycles{also}); no copy written")
        return 0
    dst: Path = args.output or default_output(src)
    report = salvage(src, dst)
    if args.json:
        print(json.dumps({"source": str(src), "output": str(dst), "intact": False, **report.as_dict()}, indent=2))
    else:
        last = "no cycles" if report.last_t_s is None else f"last cycle at t = {report.last_t_s:.6f} s"
        print(
            f"salvaged {src} -> {dst}: {report.messages_recovered} messages "
            f"({report.cycles_recovered} cycles, {report.events_recovered} events, "
            f"{report.status_recovered} status) in {report.chunks} chunks; "
            f"{report.bytes_lost} bytes lost; {last}"
        )
        for w in report.warnings:
            print(f"  note: {w}")
    return 0
