"""The `sepa` command line: one module per verb, each registering its own parser.

Each verb module (listed in :data:`COMMAND_MODULES`) names its verb (``VERB``, ``HELP``) and provides
``register(subparsers)``, which builds the verb's parser and sets ``func`` on it. A verb module
imports only the standard library at import time; its machinery (numpy, pydantic, the loop, ...)
is imported inside its ``func``. `sepa VERB ...` builds only that verb's parser; every other verb
is a name and its help line, so ``sepa status`` pays neither for ``sepa analyze``'s imports nor
for its options.

Exit status everywhere: 0 done, 1 refused or failed (the reason printed), 2 bad usage or
bad configuration (the offending argument or key named).
"""

from __future__ import annotations

import argparse
import importlib
import sys

from sepa import __version__
from sepa.errors import SepaError, UsageError

#: Modules that provide ``register(subparsers)``, in the order `sepa --help` lists their verbs.
COMMAND_MODULES = [
    "sepa.cli.model",
    "sepa.cli.study",
    "sepa.cli.run",
    "sepa.cli.check_config",
    "sepa.cli.analyze",
    "sepa.cli.compare",
    "sepa.cli.validate_model",
    "sepa.cli.identify",
    "sepa.cli.export",
    "sepa.cli.log",
    "sepa.cli.emulate",
    "sepa.cli.calibrate",
    "sepa.cli.start",
    "sepa.cli.stop",
    "sepa.cli.status",
    "sepa.cli.send",
    "sepa.cli.doctor",
]


def build_parser(verb: str | None = None) -> argparse.ArgumentParser:
    """The `sepa` parser. ``verb`` None: every verb's full parser; else that verb's full parser and,
    for the others, their name and help line only (what `sepa --help` and argparse's errors show)."""
    parser = argparse.ArgumentParser(
        prog="sepa",
        description="Real-time control daemon for planar 2-DoF parallel robots "
        "(multi-cell, SEPA, two-cell rig). Negative numbers go after '=': --q=-0.5,1.2",
    )
    parser.add_argument("--version", action="version", version=f"sepa {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name in COMMAND_MODULES:
        module = importlib.import_module(name)
        name_of = getattr(module, "VERB", None)  # a module without VERB/HELP is always built in full
        if verb is None or name_of is None or verb == name_of:
            module.register(sub)
        else:
            sub.add_parser(name_of, help=module.HELP)
    return parser


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    # the verb is the first word that is not an option (the top-level options take no value)
    parser = build_parser(next((a for a in argv if not a.startswith("-")), ""))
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
