"""`sepa check-config FILE`: validate a configuration and print it resolved, or every error by key.

Standard output: the resolved configuration as JSON (for scripts; file modes in octal). Standard
error: the active control law's gains as the configuration holds them, each with its unit (the
daemon's torque or acceleration units, from the parameter's own description), and what the source
said about the units of its gain set for that law (volts, rad, or unstated).
"""

from __future__ import annotations

import argparse
import re
import sys

from sepa.cli._args import add_set

#: The verb this module adds, and its line in `sepa --help` (also shown before it is registered).
VERB = "check-config"
HELP = "validate a configuration; print it resolved or every error with its key"

EPILOG = """\
The resolved configuration is printed as JSON on standard output; the active law's gains, each
with its unit, on standard error.

examples:
  sepa check-config config/rig-pid.toml
  sepa check-config --set controller.name=phase-plane-pd
  sepa check-config config/rig-robust.toml --set loop.rate_hz=500"""


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        VERB,
        help=HELP,
        description=HELP[0].upper() + HELP[1:] + ".",
        epilog=EPILOG,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("file", metavar="FILE", nargs="?", help="TOML configuration (default: the embedded default)")
    add_set(p, help="override a key by its dotted path, as for `sepa run`")
    p.set_defaults(func=cmd_check_config)


def cmd_check_config(args: argparse.Namespace) -> int:
    import json

    from sepa.config import load_config

    loaded = load_config(args.file, args.overrides)
    print(json.dumps(_for_people(loaded.config.model_dump(mode="json")), indent=2, sort_keys=False))
    print("\n".join(gain_lines(loaded.config)), file=sys.stderr)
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


# --- gains with their units ---------------------------------------------------------------------

#: The first word of a unit as the parameter descriptions write it ("N·m/rad", "1/s²", "rad/s",
#: "(rad/s²)/(rad/s)^α", "s/rad", "dimensionless", "cycles").
_UNIT = re.compile(r"^\(*(?:N·m|rad|1/|s/|kg|Hz|V\b|A/)\S*$|^dimensionless$|^cycles$")


def _segments(text: str) -> list[str]:
    """``text`` split at its commas outside parentheses."""
    parts: list[str] = []
    cur: list[str] = []
    depth = 0
    for ch in text:
        depth += ch == "("
        depth -= ch == ")"
        if ch == "," and depth == 0:
            parts.append("".join(cur).strip())
            cur = []
        else:
            cur.append(ch)
    parts.append("".join(cur).strip())
    return parts


def unit_of(description: str | None) -> str | None:
    """The unit a parameter's description states (``"proportional gain per joint, N·m/rad, > 0 ..."``
    -> ``"N·m/rad"``), or None when it states none."""
    if not description:
        return None
    for seg in _segments(description)[1:]:
        word = seg.split(" ", 1)[0]
        if _UNIT.match(word):
            return word
    if "dimensionless" in description:
        return "dimensionless"
    return None


def _is_number(v) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool)


def _show(v) -> str:
    if isinstance(v, list):
        return "[" + ", ".join(_show(x) for x in v) + "]"
    return repr(v)


def gain_lines(config) -> list[str]:
    """The active law's numeric parameters, ``controller.LAW.KEY = VALUE UNIT``, as the configuration
    holds them, and a note on the units of the source's gain set for that law."""
    from sepa.controllers.units import SOURCE_GAIN_SETS

    law = config.controller.name
    key = law.replace("-", "_")
    params = getattr(config.controller, key)
    rows = []
    for name, info in type(params).model_fields.items():
        value = getattr(params, name)
        numeric = _is_number(value) or (isinstance(value, list) and value and all(_is_number(x) for x in value))
        if not numeric and not (value is None and unit_of(info.description)):
            continue
        unit = unit_of(info.description) or "(unit not stated)"
        shown = "unset" if value is None else _show(value)
        rows.append((f"controller.{key}.{name}", shown, unit))
    width = max((len(a) + len(b) for a, b, _ in rows), default=0) + 3
    lines = [f"gains of the active law {law} (as the configuration holds them, with their units):"]
    lines += [f"  {a} = {b}{' ' * (width - len(a) - len(b) - 3)} {u}" for a, b, u in rows]
    source = SOURCE_GAIN_SETS.get((law, "rig"))
    if source is not None:
        lines.append(f"  note: {_SOURCE_UNITS[source.units].format(law=law)}")
    return lines


_SOURCE_UNITS = {
    "rad": "the source's {law} gains are in these units (rad domain), used as printed",
    "volts": "the source's {law} gains were in volts (sensor volts in, command volts out); the values here "
    "are in torque units, converted by sepa.controllers.units",
    "unstated": "the source left the units of its {law} gains unstated (most likely sensor volts in, command "
    "volts out); the values here are in torque units, converted by sepa.controllers.units on that assumption",
}
