"""Write configurations: one table replaced in a TOML text, or a whole configuration as TOML.

``replace_table`` puts a new ``[controller.model]`` (or any table) into a configuration file's text,
keeping every other line, comment included, as it was. ``dumps`` writes a resolved configuration
(``SepaConfig.model_dump(mode="json")``) as a complete TOML file. Both are checked by the caller by
reading the result back (``sepa.config.load_config``), never trusted blind.

Standard library only (tomllib reads; nothing here needs a TOML writer package for the small subset
a configuration uses: tables, arrays of tables, strings, numbers, booleans, arrays).
"""

from __future__ import annotations

import json
import re
import tomllib
from typing import Any

from sepa.errors import SepaError

#: A table or array-of-tables header line: ``[a.b]``, ``[[a.b]]``, ``[ "a" . b ]  # comment``.
_HEADER = re.compile(r"^\s*\[\[?\s*([A-Za-z0-9_\-\"' .]+?)\s*\]\]?\s*(#.*)?$")
_BARE_KEY = re.compile(r"^[A-Za-z0-9_-]+$")


def _header_path(line: str) -> tuple[str, ...] | None:
    m = _HEADER.match(line)
    if m is None:
        return None
    try:  # the header's key path, as tomllib reads it (quoted keys, spaces around dots)
        data = tomllib.loads(f"[{m.group(1)}]\n")
    except tomllib.TOMLDecodeError:
        return None
    path: list[str] = []
    while isinstance(data, dict) and len(data) == 1:
        ((key, data),) = data.items()
        path.append(key)
    return tuple(path)


def replace_table(text: str, table: tuple[str, ...], new_table_text: str) -> str:
    """``text`` with the table ``table`` and its sub-tables (header lines ``[table]``,
    ``[table.sub]`` up to the next other header) replaced by ``new_table_text``, put where the
    first of them was (at the end when there was none). Comment and blank lines that end a removed
    block stay: they introduce the next table. Raises SepaError when the table is also written as
    dotted keys or an inline table elsewhere (a text edit cannot replace that safely)."""
    lines = text.splitlines(keepends=True)
    out: list[str] = []
    insert_at: int | None = None
    removing = False
    pending: list[str] = []  # comment/blank lines inside a removed block, kept if a header follows
    for line in lines:
        path = _header_path(line)
        if path is not None:
            inside = path[: len(table)] == table
            if removing and not inside:
                out.extend(pending)
            pending = []
            removing = inside
            if inside:
                if insert_at is None:
                    insert_at = len(out)
                continue
        if removing:
            stripped = line.strip()
            if not stripped or stripped.startswith("#"):
                pending.append(line)
            else:
                pending = []  # a comment between the table's own keys goes with them
            continue
        out.append(line)
    if out and not out[-1].endswith("\n"):
        out[-1] += "\n"
    if _holds(_loads("".join(out)), table):
        raise SepaError(
            f"[{'.'.join(table)}] is written in a form this merge cannot replace (dotted keys or an inline "
            "table): edit the file by hand, or write a complete file without --config"
        )
    block = new_table_text if new_table_text.endswith("\n") else new_table_text + "\n"
    if insert_at is None:
        out.extend(["\n", block])
    else:
        out.insert(insert_at, block + ("\n" if insert_at < len(out) else ""))
    result = "".join(out)
    _check_rest_unchanged(text, result, table)
    return result


def _loads(text: str) -> dict:
    try:
        return tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise SepaError(f"the merged configuration is not valid TOML ({exc}): not written") from None


def _holds(data: dict, table: tuple[str, ...]) -> bool:
    node: Any = data
    for part in table:
        if not isinstance(node, dict) or part not in node:
            return False
        node = node[part]
    return True


def _check_rest_unchanged(before: str, after: str, table: tuple[str, ...]) -> None:
    """Everything but ``table`` reads the same in ``after`` as in ``before``; ``table`` was replaced."""
    old, new = _loads(before), _loads(after)
    for data in (old, new):
        node = data
        for part in table[:-1]:
            node = node.get(part, {}) if isinstance(node, dict) else {}
        if isinstance(node, dict):
            node.pop(table[-1], None)
    if old != new:
        raise SepaError(f"merging [{'.'.join(table)}] would change other keys of the file: not written")


def _key(k: str) -> str:
    return k if _BARE_KEY.match(k) else json.dumps(k)


def _value(v: Any) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, (int, float)):
        return repr(v)
    if isinstance(v, str):
        return json.dumps(v, ensure_ascii=False)  # a JSON string is a TOML basic string
    if isinstance(v, list):
        return "[" + ", ".join(_value(x) for x in v if x is not None) + "]"
    if isinstance(v, dict):
        return "{" + ", ".join(f"{_key(k)} = {_value(x)}" for k, x in v.items() if x is not None) + "}"
    raise SepaError(f"cannot write {v!r} ({type(v).__name__}) as TOML")


def _is_table_array(v: Any) -> bool:
    return isinstance(v, list) and bool(v) and all(isinstance(x, dict) for x in v)


def dumps(data: dict, header: str = "") -> str:
    """``data`` (nested dicts of JSON values) as TOML; None values are left out (unset)."""
    out: list[str] = [header] if header else []

    def table(node: dict, path: tuple[str, ...]) -> None:
        scalars = [
            (k, v) for k, v in node.items() if v is not None and not isinstance(v, dict) and not _is_table_array(v)
        ]
        subs = [(k, v) for k, v in node.items() if isinstance(v, dict)]
        arrays = [(k, v) for k, v in node.items() if _is_table_array(v)]
        if path and (scalars or not (subs or arrays)):
            out.append(f"\n[{'.'.join(_key(p) for p in path)}]")
        out.extend(f"{_key(k)} = {_value(v)}" for k, v in scalars)
        for k, v in subs:
            table(v, (*path, k))
        for k, items in arrays:
            for item in items:
                out.append(f"\n[[{'.'.join(_key(p) for p in (*path, k))}]]")
                flat = {a: b for a, b in item.items() if not isinstance(b, dict) and not _is_table_array(b)}
                out.extend(f"{_key(a)} = {_value(b)}" for a, b in flat.items() if b is not None)
                nested = {a: b for a, b in item.items() if a not in flat}
                for a, b in nested.items():  # tables inside an array-of-tables item: inline
                    out.append(f"{_key(a)} = {_value(b)}")

    table(data, ())
    return "\n".join(out).lstrip("\n") + "\n"
