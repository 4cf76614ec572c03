"""Several runs side by side: their metrics in one table (or JSON) and overlaid plots.

Each run is analysed with :func:`sepa.analysis.metrics.analyze` over the same window; the table
picks the figures that tell runs apart (tracking error, overshoot/settling, effort, saturation,
timing, recorder health). Typical uses: the same controller at 100 Hz and at 1 kHz, two gain sets.
"""

from __future__ import annotations

from pathlib import Path
from typing import Sequence

import numpy as np

from .metrics import analyze, window


def run_labels(paths: Sequence[Path]) -> list[str]:
    """Short unique labels: the file stems, numbered where two are the same."""
    stems = [Path(p).name.removesuffix(".mcap") for p in paths]
    out = []
    for i, s in enumerate(stems):
        out.append(s if stems.count(s) == 1 else f"{s} #{i + 1}")
    return out


def _step_stat(r: dict, key: str, fn) -> float | None:
    vals = [v for s in r["steps"] for v in s[key] if v is not None]
    return float(fn(vals)) if vals else None


def _controllers(r: dict) -> str | None:
    """The run's controller, or its segments when it was switched (``pid → sliding-mode at 12.40 s``)."""
    segs = r.get("controllers") or []
    if len(segs) <= 1:
        return r.get("controller") or (segs[0]["controller"] if segs else None)
    return " → ".join(
        s["controller"] + (f" at {s['switch_t_s']:.2f} s" if s["switch_t_s"] is not None else "") for s in segs
    )


def comparison_rows(results: Sequence[dict]) -> list[tuple[str, list]]:
    """(metric name with unit, value per run) rows of the comparison table."""
    rows: list[tuple[str, list]] = []

    def row(name, fn):
        rows.append((name, [fn(r) for r in results]))

    row("controller", _controllers)
    row("rate, Hz", lambda r: r["rate_hz"])
    row("cycles", lambda r: r["cycles"])
    row("final state", lambda r: r["state"])
    for j in range(2):
        row(f"joint {j + 1} RMS error, rad", lambda r, j=j: r["joints"][j]["rms_error_rad"])
        row(f"joint {j + 1} max |error|, rad", lambda r, j=j: r["joints"][j]["max_error_rad"])
        row(f"joint {j + 1} RMS torque, N·m", lambda r, j=j: r["joints"][j]["rms_torque_nm"])
    row("steps", lambda r: len(r["steps"]))
    row("max overshoot, %", lambda r: _step_stat(r, "overshoot_pct", max))
    row("max rise time, s", lambda r: _step_stat(r, "rise_time_s", max))
    row("max settling time, s", lambda r: _step_stat(r, "settling_time_s", max))
    row("saturated, % (worst motor)", lambda r: 100 * max((o["saturated_fraction"] for o in r["outputs"]), default=0.0))
    row("period p99, µs", lambda r: r["loop"]["period_p99_us"])
    row("compute p99, µs", lambda r: r["loop"]["compute_p99_us"])
    row("late cycles", lambda r: r["loop"]["late_cycles"])
    row("deadlines missed", lambda r: r["loop"]["missed_deadlines"])
    row("trips", lambda r: len(r["trips"]))
    row("records dropped", lambda r: r["recorder"]["dropped"])
    row("truncated", lambda r: r["recorder"]["truncated"])
    return rows


def compare(
    logs: Sequence,
    labels: Sequence[str],
    t_from: float | None = None,
    t_to: float | None = None,
    progress: bool | None = None,
) -> dict:
    """Analyse every log over the same window: {"labels", "runs" (the analyses), "table"}."""
    results = [analyze(log, t_from, t_to, progress=progress) for log in logs]
    rows = comparison_rows(results)
    return {"labels": list(labels), "runs": results, "table": {name: vals for name, vals in rows}}


def windows_of(logs: Sequence, t_from: float | None, t_to: float | None) -> list[np.ndarray]:
    return [window(log.cycles, t_from, t_to) for log in logs]


def format_table(result: dict) -> str:
    """The comparison as a fixed-width text table."""
    labels = result["labels"]

    def cell(v) -> str:
        if v is None:
            return "—"
        if isinstance(v, bool):
            return "yes" if v else "no"
        if isinstance(v, float):
            return f"{v:.4g}"
        return str(v)

    names = list(result["table"])
    width0 = max(len(n) for n in names)
    cols = [[cell(v) for v in result["table"][n]] for n in names]
    widths = [max(len(labels[k]), *(len(c[k]) for c in cols)) for k in range(len(labels))]
    lines = ["  ".join([" " * width0] + [lab.rjust(w) for lab, w in zip(labels, widths)])]
    for n, c in zip(names, cols):
        lines.append("  ".join([n.ljust(width0)] + [v.rjust(w) for v, w in zip(c, widths)]))
    return "\n".join(lines)
