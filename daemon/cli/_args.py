"""Argument helpers shared by the verbs: ``--config``, ``--set KEY=VALUE``, numbers and pairs.

Standard library only: every verb's parser is built for every `sepa` invocation.
"""

from __future__ import annotations

import argparse
import math

#: ``--config`` help of the commands that run a configuration.
CONFIG_HELP = "TOML configuration (default: the embedded default)"


def add_config(parser: argparse.ArgumentParser, help: str = CONFIG_HELP, **kwargs) -> argparse.Action:
    """``--config FILE``: a sepa TOML configuration (``args.config``, None without it)."""
    return parser.add_argument("--config", metavar="FILE", help=help, **kwargs)


def add_set(parser: argparse.ArgumentParser, help: str | None = None, metavar: str = "KEY=VALUE") -> argparse.Action:
    """``--set KEY=VALUE`` (repeatable): overrides by dotted path, collected in ``args.overrides``."""
    return parser.add_argument("--set", metavar=metavar, action="append", default=[], dest="overrides", help=help)


def number(text: str) -> float:
    """A finite float, or an argparse error naming the text."""
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text.strip()!r} is not a number") from None
    if not math.isfinite(value):
        raise argparse.ArgumentTypeError(f"{text.strip()!r} is not a finite number")
    return value


def integer(text: str) -> int:
    """An int, or an argparse error naming the text."""
    try:
        return int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text.strip()!r} is not an integer") from None


def number_pair(text: str) -> tuple[float, float]:
    """'A,B' -> (A, B): exactly two comma-separated finite numbers (e.g. ``--q=-0.5,1.2``)."""
    values = tuple(number(p) for p in text.split(","))
    if len(values) != 2:
        raise argparse.ArgumentTypeError(f"needs 2 comma-separated values A,B, got {len(values)} in {text!r}")
    return values  # type: ignore[return-value]
