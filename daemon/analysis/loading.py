"""Which files make a run, reading them, and the configuration the run was made with.

``LOG`` arguments of the analysis commands name one run: one file, or its rotated parts
(``run.mcap``, ``run.001.mcap`` …, any order). A single first part whose later parts lie next to
it brings them in (:func:`run_parts`). Parts of different runs are refused (compare them with
``sepa compare`` instead). Reading is :func:`sepa.recorder.reader.read_log`; a cut file is read
up to its last complete chunk, a damaged chunk is skipped, repeated and reordered chunks are
recognised by the records' cycle numbers, and all of it is reported in ``Log.warnings`` and
``Log.damage`` — every command prints those warnings, nothing is dropped silently.
"""

from __future__ import annotations

import json
import struct
from pathlib import Path
from typing import Sequence

from sepa.errors import SepaError, UsageError
from sepa.recorder.channels import META_CONFIG, META_SEPA
from sepa.recorder.mcap_format import MCAP_MAGIC as _MAGIC
from sepa.recorder.reader import Log, find_parts, read_log

from .progress import watch_reading

_OPLEN = struct.Struct("<BQ")

_OP_METADATA = 0x0C
_OP_CHUNK = 0x06
#: how far into a file the metadata is looked for (the recorder writes it before the first chunk)
_PEEK_BYTES = 1 << 20


def peek_sepa_metadata(path: Path) -> dict[str, str]:
    """The ``sepa`` metadata record of a part, read from the start of the file (cheap: the
    recorder writes it before any chunk). {} when the file has none there (or is not MCAP)."""
    import io

    from mcap.data_stream import ReadDataStream
    from mcap.records import Metadata

    try:
        with open(path, "rb") as f:
            if f.read(len(_MAGIC)) != _MAGIC:
                return {}
            pos = len(_MAGIC)
            while pos < _PEEK_BYTES:
                head = f.read(9)
                if len(head) < 9:
                    return {}
                op, length = _OPLEN.unpack(head)
                if op == _OP_CHUNK or op == 0:
                    return {}
                if op == _OP_METADATA:
                    body = f.read(length)
                    m = Metadata.read(ReadDataStream(io.BytesIO(body)))
                    if m.name == META_SEPA:
                        return dict(m.metadata)
                else:
                    f.seek(length, 1)
                pos += 9 + length
    except (OSError, ValueError, struct.error, UnicodeDecodeError):
        return {}
    return {}


def run_parts(paths: Sequence[Path | str]) -> tuple[list[Path], list[str]]:
    """The files of the one run named by ``paths``, and notes about how they were chosen.

    Raises UsageError for a missing file, or for files of different runs.
    """
    paths = [Path(p) for p in paths]
    if not paths:
        raise UsageError("no LOG given")
    for p in paths:
        if not p.is_file():
            raise UsageError(f"LOG {p}: no such file")
    notes: list[str] = []
    if len(paths) == 1 and paths[0].name.endswith(".mcap"):
        found = find_parts(paths[0])
        if len(found) > 1 and found[0] == paths[0]:
            notes.append(f"{paths[0]} is the first of {len(found)} parts of its run: reading them all")
            paths = found
    if len(paths) == 1:
        idx = peek_sepa_metadata(paths[0]).get("part_index", "0")
        if idx.isdigit() and int(idx) > 0:
            notes.append(
                f"{paths[0]} is part {int(idx)} of its run: the parts before it are not read "
                "(give the first part to read the whole run)"
            )
    if len(paths) > 1:
        ids = {}
        for p in paths:
            rid = peek_sepa_metadata(p).get("run_id", "")
            ids.setdefault(rid, []).append(p)
        if len(ids) > 1 and "" not in ids:
            listing = "; ".join(f"run {rid[:8]}: {', '.join(str(x) for x in ps)}" for rid, ps in ids.items())
            raise UsageError(
                f"the LOG files belong to {len(ids)} different runs ({listing}): give the parts of "
                "one run, or compare runs with `sepa compare`"
            )
    return paths, notes


def load_run(
    paths: Sequence[Path | str], progress: bool | None = None, columns: Sequence[str] = (), records: bool = True
) -> tuple[Log, list[str]]:
    """Read the run named by ``paths`` (see :func:`run_parts`). Returns the log and notes
    (which parts were read); the log's own warnings (truncation, gaps) are in ``log.warnings``.
    ``columns``: cycle fields also wanted as contiguous arrays (read_log's ``columns``);
    ``records=False``: only those (read_log's: ``log.cycles`` is then their CycleColumns)."""
    files, notes = run_parts(paths)
    with watch_reading(files, active=progress):
        log = read_log(files, columns=columns, records=records)
    return log, notes


def log_config_json(log: Log) -> str | None:
    """The resolved configuration JSON the run was made with (metadata ``sepa.config``), or None."""
    record = log.metadata.get(META_CONFIG) or {}
    return record.get("json")


def log_config(log: Log):
    """The run's configuration as a validated :class:`sepa.config.SepaConfig`.

    Raises SepaError when the log carries none or it does not validate with this sepa.
    """
    from pydantic import ValidationError

    from sepa.config import SepaConfig, format_validation_error

    text = log_config_json(log)
    name = str(log.paths[0]) if log.paths else "log"
    if text is None:
        raise SepaError(
            f"{name}: the log carries no resolved configuration (metadata {META_CONFIG!r}); "
            "it is needed to rebuild the controller and the model"
        )
    try:
        data = json.loads(text)
    except ValueError as exc:
        raise SepaError(f"{name}: metadata {META_CONFIG!r} is not JSON: {exc}") from None
    try:
        return SepaConfig.model_validate(data)
    except ValidationError as exc:
        raise SepaError(
            f"{name}: the logged configuration does not validate with this sepa:\n"
            + format_validation_error(exc, f"{name} [{META_CONFIG}]")
        ) from None


def rate_of(log: Log) -> float:
    """The nominal loop rate, Hz: the metadata's, else from the median cycle period, else 1 kHz."""
    rate = log.rate_hz
    if rate:
        return rate
    c = log.cycles
    if len(c) > 2:
        import numpy as np

        dt = np.diff(c["t_s"])
        dt = dt[dt > 0]
        if len(dt):
            return float(1.0 / np.median(dt))
    return 1000.0
