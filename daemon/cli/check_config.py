"""`sepa check-config FILE`: validate a configuration and print it resolved, or every error by key."""

from __future__ import annotations

import argparse

from sepa.cli._args import add_set

#: The verb this module adds, and its line in `sepa --help` (also shown before it is registered).
VERB = "check-config"
HELP = "validate a configuration; print it resolved or every error with its key"


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(VERB, help=HELP)
    p.add_argument("file", metavar="FILE", nargs="?", help="TOML configuration (default: the embedded default)")
    add_set(p, help="override a key by its dotted path, as for `sepa run`")
    p.set_defaults(func=cmd_check_config)


def cmd_check_config(args: argparse.Namespace) -> int:
    from sepa.config import load_config, resolved_json

    loaded = load_config(args.file, args.overrides)
    print(resolved_json(loaded.config))
    return 0
