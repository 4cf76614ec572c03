"""CSV of the ``/sepa/cycle`` channel for other tools (``sepa export``).

One header row, then one row per cycle. Array fields are flattened as ``name_0, name_1, …``
(``q_raw_rad_0, q_raw_rad_1``; ``volts_in_0 … volts_in_7``), in the record's field order
(sepa.record_layout.CYCLE_FIELDS). Integers are written as integers; floats in their shortest
form that reads back to the same double (Python ``repr``), so a round trip is exact.
"""

from __future__ import annotations

import sys
from pathlib import Path
from typing import TextIO

import numpy as np

from sepa.record_layout import CYCLE_FIELDS

from .progress import Progress

#: rows formatted per block
BLOCK = 20000


def csv_columns() -> list[str]:
    """The CSV header: every cycle field, arrays flattened as name_i."""
    cols = []
    for name, _, count, _ in CYCLE_FIELDS:
        cols += [name] if count == 1 else [f"{name}_{i}" for i in range(count)]
    return cols


def _column_arrays(block: np.ndarray) -> list[list]:
    out = []
    for name, _, count, _ in CYCLE_FIELDS:
        a = block[name]
        if count == 1:
            out.append(a.tolist())
        else:
            out += [a[:, i].tolist() for i in range(count)]
    return out


def write_csv(cycles: np.ndarray, out: TextIO, progress: bool | None = None) -> int:
    """Write ``cycles`` as CSV to ``out``. Returns the number of rows."""
    fmt = ",".join("%d" if typ == "uint64" else "%r" for _, typ, count, _ in CYCLE_FIELDS for _ in range(count)) + "\n"
    out.write(",".join(csv_columns()) + "\n")
    n = len(cycles)
    with Progress("exporting", total=n, active=progress) as bar:
        for k0 in range(0, n, BLOCK):
            cols = _column_arrays(cycles[k0 : k0 + BLOCK])
            out.write("".join(fmt % row for row in zip(*cols)))
            bar.set(min(n, k0 + BLOCK))
    return n


def export_csv(cycles: np.ndarray, path: Path | str | None, progress: bool | None = None) -> int:
    """Write the CSV to ``path`` (None or "-": standard output). Returns the number of rows."""
    if path is None or str(path) == "-":
        return write_csv(cycles, sys.stdout, progress)
    with open(path, "w", newline="") as f:
        return write_csv(cycles, f, progress)


def read_csv(path: Path | str) -> dict[str, np.ndarray]:
    """Read an exported CSV back: column name → values (float64; integer columns exact below 2⁵³)."""
    with open(path) as f:
        header = f.readline().strip().split(",")
    data = np.loadtxt(path, delimiter=",", skiprows=1, ndmin=2)
    return {name: data[:, i] for i, name in enumerate(header)}
