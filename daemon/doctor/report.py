"""What `sepa doctor` prints: the JSON document, the text report, the log-scale histogram plot.

Times in µs. The JSON's non-finite numbers (an empty series, a percentile among cyclictest's
overflows) are null.
"""

from __future__ import annotations

import math
import os
import platform
import time
from pathlib import Path

import numpy as np

from sepa import __version__
from sepa.doctor.checks import NA, OK, PROBLEM, STATUSES, WARNING, Finding
from sepa.doctor.cyclictest import HISTOGRAM_US
from sepa.doctor.latency import FORCED, CyclictestRun, LoopLatency, Verdict, log2_histogram

_RANK = {OK: 0, NA: 0, WARNING: 1, PROBLEM: 2}


def overall(findings: list[Finding], verdict: Verdict | None, latency_failed: bool = False) -> str:
    """The worst status of the checks and the latency verdict (a failed test is a problem)."""
    statuses = (
        [f.status for f in findings] + ([verdict.status] if verdict else []) + ([PROBLEM] if latency_failed else [])
    )
    worst = max((_RANK[s] for s in statuses), default=0)
    return {0: OK, 1: WARNING, 2: PROBLEM}[worst]


def _finite(x):
    if isinstance(x, (float, np.floating)):
        return float(x) if math.isfinite(x) else None
    if isinstance(x, dict):
        return {k: _finite(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_finite(v) for v in x]
    if isinstance(x, np.integer):
        return int(x)
    return x


def cyclictest_dict(run: CyclictestRun, period_us: float) -> dict:
    out: dict = {"status": run.status, "command": " ".join(run.command) if run.command else None}
    ct = run.result
    if ct is not None:
        out.update(
            {
                "samples": ct.samples,
                **{f"p{q:g}_us": ct.percentile_us(q) for q in (50, 90, 99, 99.9)},
                "min_us": ct.min_us,
                "avg_us": ct.avg_us,
                "max_us": ct.max_us,
                "overflows_over_10ms": ct.overflows,
                "late_cycles": ct.late(period_us),
            }
        )
    return out


def latency_dict(loop: LoopLatency, cyclic: CyclictestRun | None, verdict: Verdict) -> dict:
    return {
        "duration_s": loop.duration_s,
        "rate_hz": loop.rate_hz,
        "period_us": loop.period_us,
        "forced": FORCED,
        "realtime": {"fifo_priority": loop.fifo_priority, "lock_memory": loop.lock_memory, "cpus": loop.cpus},
        "loop": {
            "wakeup": loop.wakeup.as_dict(),
            "compute": loop.compute.as_dict(),
            "late_cycles": loop.late_cycles,
            "missed_deadlines": loop.missed_deadlines,
            "worst_cycle_us": loop.worst_cycle_us,
            "margin_us": loop.margin_us,
            "histogram": log2_histogram(loop.latency_us),
            "warnings": loop.warnings,
            "trips": loop.trips,
            "log_dropped": loop.log_dropped,
        },
        "cyclictest": cyclictest_dict(cyclic, loop.period_us) if cyclic is not None else None,
        "verdict": {"status": verdict.status, "text": verdict.text, "fix": verdict.fix},
    }


def host_dict() -> dict:
    try:
        load = list(os.getloadavg())
    except OSError:
        load = None
    return {
        "hostname": platform.node(),
        "kernel": platform.release(),
        "cpus": os.cpu_count(),
        "python": platform.python_version(),
        "load_average": load,
        "time_utc": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
    }


def document(
    config: dict,
    findings: list[Finding],
    latency: dict | None,
    latency_error: str | None,
    plot: str | None,
    status: str,
) -> dict:
    """The whole `sepa doctor --json` object."""
    counts = {s: sum(f.status == s for f in findings) for s in STATUSES}
    return _finite(
        {
            "sepa_version": __version__,
            "host": host_dict(),
            "config": config,
            "checks": [f.as_dict() for f in findings],
            "check_counts": counts,
            "latency": latency,
            "latency_error": latency_error,
            "plot": plot,
            "status": status,
        }
    )


# --- text ---------------------------------------------------------------------------------------


def _us(x: float | None) -> str:
    return "—" if x is None or not math.isfinite(x) else f"{x:.0f}" if x >= 100 else f"{x:.1f}"


def format_text(doc: dict) -> str:
    cfg = doc["config"]
    lines = [
        f"sepa doctor: this host for the real-time loop (config {cfg['source']}, {cfg['rate_hz']:g} Hz, "
        f"backend {cfg['backend']})",
        "",
    ]
    width = max(len(c["item"]) for c in doc["checks"]) if doc["checks"] else 10
    for c in doc["checks"]:
        lines.append(f"  {c['status']:<8} {c['item']:<{width}}  {c['value']}")
        if c["fix"]:
            lines.append(f"  {'':<8} {'':<{width}}  fix: {c['fix']}")
    lat = doc["latency"]
    if lat is not None:
        rtp = lat["realtime"]
        sched = f"SCHED_FIFO {rtp['fifo_priority']}" if rtp["fifo_priority"] else "SCHED_OTHER"
        lines += [
            "",
            f"Latency test: {lat['duration_s']:g} s of the configured loop at {lat['rate_hz']:g} Hz "
            f"({', '.join(lat['forced'])}; {sched}, lock_memory {str(rtp['lock_memory']).lower()}, "
            f"cpus {rtp['cpus'] or 'not pinned'}), read back from its MCAP log",
            "",
        ]
        head = ["", "samples", "p50", "p90", "p99", "p99.9", "max", "late"]
        rows = []
        loop = lat["loop"]
        for label, d, late in (
            ("loop wake-up µs", loop["wakeup"], loop["late_cycles"]),
            ("loop compute µs", loop["compute"], ""),
        ):
            rows.append(
                [
                    label,
                    str(d["samples"]),
                    *(_us(d[f"p{q}_us"]) for q in ("50", "90", "99", "99.9")),
                    _us(d["max_us"]),
                    str(late),
                ]
            )
        ct = lat["cyclictest"]
        if ct and ct.get("samples") is not None:
            rows.append(
                [
                    "cyclictest µs",
                    str(ct["samples"]),
                    *(_us(ct[f"p{q}_us"]) for q in ("50", "90", "99", "99.9")),
                    _us(ct["max_us"]),
                    str(ct["late_cycles"]),
                ]
            )
        widths = [max(len(r[i]) for r in rows + [head]) for i in range(len(head))]
        for r in [head] + rows:
            lines.append(
                "  " + "  ".join(s.ljust(widths[i]) if i == 0 else s.rjust(widths[i]) for i, s in enumerate(r))
            )
        if ct:
            lines.append(
                f"  cyclictest: {ct['command'] or ct['status']}"
                + (" (run after the loop, same cycles)" if ct["command"] else "")
            )
        for w in loop["warnings"]:
            lines.append(f"  warning from the loop: {w}")
        for t in loop["trips"]:
            lines.append(f"  guard trip at {t['t_s']:.3f} s: {t['guard']}: {t['reason']}")
        v = lat["verdict"]
        lines += ["", f"  {v['status']:<8} verdict: {v['text']}"]
        if v["fix"]:
            lines.append(f"  {'':<8} fix: {v['fix']}")
    if doc["latency_error"]:
        lines += ["", f"  problem  {doc['latency_error']}"]
    if doc["plot"]:
        lines.append(f"  histogram: {doc['plot']}")
    n = doc["check_counts"]
    lines += [
        "",
        f"Overall: {doc['status']} ({n[OK]} ok, {n[WARNING]} warning, {n[PROBLEM]} problem, "
        f"{n[NA]} n/a among the checks)",
    ]
    return "\n".join(lines)


# --- plot ---------------------------------------------------------------------------------------


def plot_histogram(path: Path, loop: LoopLatency, cyclic: CyclictestRun | None, title: str) -> None:
    """Wake-up latency histogram, counts on a log scale (as LinuxCNC's latency-histogram): the
    loop's wake-up, its wake-up + compute, cyclictest's wake-up, and the period as a line."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    series = [("loop wake-up", loop.latency_us), ("loop wake-up + compute", loop.latency_us + loop.compute_us)]
    top = max(float(s.max()) for _, s in series if len(s))
    ct = cyclic.result if cyclic is not None else None
    if ct is not None and math.isfinite(ct.max_us):
        top = max(top, min(ct.max_us, HISTOGRAM_US))
    top = max(top, loop.period_us) * 1.05
    width = max(1.0, math.ceil(top / 400.0))  # µs per bin: at most ~400 bins
    edges = np.arange(0.0, top + width, width)
    FLOOR = 0.5
    fig, ax = plt.subplots(figsize=(9, 5), dpi=100)
    centres = 0.5 * (edges[:-1] + edges[1:])
    for label, values in series:
        counts, _ = np.histogram(values, bins=edges)
        ax.step(centres, np.maximum(counts, FLOOR), where="mid", label=f"{label} (n={len(values)})")
    if ct is not None:
        us = np.arange(HISTOGRAM_US)
        counts, _ = np.histogram(us, bins=edges, weights=ct.histogram)
        ax.step(
            centres,
            np.maximum(counts, FLOOR),
            where="mid",
            label=f"cyclictest wake-up (n={ct.samples}, {ct.overflows} over 10 ms)",
        )
    ax.axvline(loop.period_us, color="red", linestyle="--", label=f"period {loop.period_us:.0f} µs")
    ax.set_yscale("log")
    ax.set_ylim(bottom=0.8)  # empty bins drawn at FLOOR, below the axis: single cycles stay visible
    ax.set_xlabel(f"latency after the deadline, µs (bins of {width:g} µs)")
    ax.set_ylabel("cycles")
    ax.set_title(title, fontsize=10)
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)
