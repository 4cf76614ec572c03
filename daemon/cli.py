"""The `sepa` command line: one sub-command per module, each registering its own parser.

Exit status everywhere: 0 done, 1 refused or failed (the reason printed), 2 bad usage or
bad configuration (the offending argument or key named).
"""

from __future__ import annotations

import argparse
import importlib
import importlib.util
import sys

from sepa import __version__
from sepa.errors import SepaError, UsageError

#: Modules that provide ``register(subparsers)``; each sets ``func`` on its parser(s).
COMMAND_MODULES = [
    "sepa.model_cli",
    "sepa.studies.cli",
    "sepa.run_cli",
    "sepa.config_cli",
    "sepa.analysis.cli",
    "sepa.recorder.cli",
    "sepa.emulate_can_cli",
    "sepa.emulate_cli",
    "sepa.calibrate_cli",
    "sepa.service_cli",
    "sepa.doctor_cli",
]


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="sepa",
        description="Real-time control daemon for planar 2-DoF parallel robots "
        "(multi-cell, SEPA, two-cell rig). Negative numbers go after '=': --q=-0.5,1.2",
    )
    parser.add_argument("--version", action="version", version=f"sepa {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name in COMMAND_MODULES:
        if importlib.util.find_spec(name) is None:  # module not written yet
            continue
        importlib.import_module(name).register(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if not getattr(args, "func", None):
        parser.print_help(sys.stderr)
        return 2
    try:
        rc = args.func(args)
    except UsageError as exc:
        print(f"sepa {args.command}: error: {exc}", file=sys.stderr)
        return 2
    except SepaError as exc:
        print(f"sepa {args.command}: {exc}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        return 130
    except BrokenPipeError:  # output piped into e.g. `head`: not an error of ours
        import os

        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return 0
    return int(rc or 0)


if __name__ == "__main__":
    sys.exit(main())
