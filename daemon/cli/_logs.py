"""Helpers shared by the log-analysis verbs (analyze, compare, validate-model, identify, export).

Warnings about a log (truncation with the bytes lost, missing parts, gaps) go to stderr as
``warning: …`` lines.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path

from sepa.errors import UsageError

EPILOG_PARTS = (
    "LOG: a .mcap log; the rotated parts of one run (run.mcap run.001.mcap …) may be given "
    "together, and a first part alone brings its later parts in."
)
FORMATTER = argparse.RawDescriptionHelpFormatter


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


def add_window(p: argparse.ArgumentParser) -> None:
    """``--from S`` / ``--to S``: a window of loop time (``args.t_from``, ``args.t_to``)."""
    p.add_argument("--from", dest="t_from", type=float, metavar="S", help="start of the window, loop time t_s (s)")
    p.add_argument("--to", dest="t_to", type=float, metavar="S", help="end of the window, loop time t_s (s)")


def check_window(args) -> None:
    for name in ("t_from", "t_to"):
        v = getattr(args, name, None)
        if v is not None and not math.isfinite(v):
            raise UsageError(f"--{name[2:]} {v}: must be a finite time in s")
    if args.t_from is not None and args.t_to is not None and args.t_from > args.t_to:
        raise UsageError(f"--from {args.t_from:g} s is after --to {args.t_to:g} s")


def out_path(value: str | None, suffix: str, flag: str) -> Path | None:
    """The output file of ``flag``, checked before any work: its suffix and its directory."""
    if value is None:
        return None
    p = Path(value)
    if not p.name.lower().endswith(suffix):
        raise UsageError(f"{flag} {value}: the file name must end in {suffix}")
    if not p.parent.exists():
        raise UsageError(f"{flag} {value}: directory {p.parent} does not exist")
    return p


def load(paths, columns=(), records=True):
    """The run of the log parts ``paths``, its notes and warnings printed to stderr (``columns``,
    ``records``: see sepa.analysis.loading.load_run)."""
    from sepa.analysis.loading import load_run

    log, notes = load_run(paths, columns=columns, records=records)
    for n in notes:
        print(f"note: {n}", file=sys.stderr)
    for w in log.warnings:
        print(f"warning: {w}", file=sys.stderr)
    return log
