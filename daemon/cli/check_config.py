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
    import json

    from sepa.config import load_config

    loaded = load_config(args.file, args.overrides)
    print(json.dumps(_for_people(loaded.config.model_dump(mode="json")), indent=2, sort_keys=False))
    return 0


def _for_people(data):
    """The resolved configuration as a person reads it: file modes (``*_mode``) in octal, as they are
    written in TOML (``0o660``), not as the decimal integers JSON would show (432)."""
    if isinstance(data, dict):
        return {
            k: (f"0o{v:o}" if k.endswith("_mode") and isinstance(v, int) else _for_people(v)) for k, v in data.items()
        }
    if isinstance(data, list):
        return [_for_people(v) for v in data]
    return data
