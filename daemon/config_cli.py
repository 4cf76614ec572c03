"""`sepa check-config FILE`: validate a configuration and print it resolved, or every error by key."""

from __future__ import annotations

import argparse

from sepa.config import load_config, resolved_json


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("check-config", help="validate a configuration; print it resolved or every error with its key")
    p.add_argument("file", metavar="FILE", nargs="?", help="TOML configuration (default: the embedded default)")
    p.add_argument("--set", metavar="KEY=VALUE", action="append", default=[], dest="overrides",
                   help="override a key by its dotted path, as for `sepa run`")
    p.set_defaults(func=cmd_check_config)


def cmd_check_config(args: argparse.Namespace) -> int:
    loaded = load_config(args.file, args.overrides)
    print(resolved_json(loaded.config))
    return 0
