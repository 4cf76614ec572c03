"""docs/PERFORMANCE.md from the figures of one `python -m bench` run (`make bench` writes it).

:func:`render` turns the run's results (what ``python -m bench --json`` writes) into the
document: a table per goal of issue 13 — figure, goal, measured, met?, the command that produced
it, and the peer measured in the same run (a bare interpreter start for the CLI and the start-up,
cyclictest for the wake-up latency, the previous release's cycle for the lean cycle) —, where the
start-up goes, and the machine. A figure the run did not measure (a section left out with
``--only``, a bench that failed or reports nothing) is shown as not measured, never made up.

A bench script (bench/*_bench.py) gives its figures to this document by defining
``bench_figures(quick) -> dict``; a ``"goals"`` list in that dict (rows with the keys of
:data:`COLUMNS`) is shown as a table of its own.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any, Callable

#: the columns of every goal table (and the keys of a bench's "goals" rows)
COLUMNS = ("figure", "goal", "measured", "met", "command", "peer")
HEADERS = ("figure", "goal", "measured", "met?", "command", "peer, same run")
NOT_MEASURED = "not measured in this run"


def dig(data: Any, *keys: Any) -> Any:
    """data[k1][k2]… or None where any level is missing."""
    for k in keys:
        if isinstance(data, dict) and k in data:
            data = data[k]
        else:
            return None
    return data


def _num(v: Any) -> float | None:
    return float(v) if isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v) else None


def met(value: float | None, limit: float, below: bool = True) -> str:
    if value is None:
        return "—"
    return "yes" if (value <= limit if below else value >= limit) else "**no**"


def ms(v: float | None) -> str:
    return f"{v * 1e3:.0f} ms" if v is not None else NOT_MEASURED


def us(v: float | None) -> str:
    return f"{v:.1f} µs" if v is not None else NOT_MEASURED


def _cell(v: Any) -> str:
    return str(v).replace("|", "\\|").replace("\n", " ") if v is not None else "—"


def table(rows: list[dict]) -> str:
    out = ["| " + " | ".join(HEADERS) + " |", "|" + "---|" * len(HEADERS)]
    for r in rows:
        out.append("| " + " | ".join(_cell(r.get(c)) for c in COLUMNS) + " |")
    return "\n".join(out)


def _ext(res: dict, stem: str) -> dict | None:
    """The figures a bench script gave to this run (its bench_figures' dict), or None."""
    return dig(res, "external", stem, "figures")


def _why_missing(res: dict, stem: str | None = None, section: str | None = None) -> str:
    if section is not None:
        if section in (res.get("errors") or {}):
            return f"section {section} failed: {res['errors'][section]}"
        if section not in (res.get("sections") or {}):
            return f"section {section} was not run"
    if stem is not None:
        ext = dig(res, "external", stem)
        if ext is None:
            return f"bench/{stem}.py was not run"
        if ext.get("status") != "ok":
            return f"bench/{stem}.py: {ext.get('status')} ({ext.get('reason') or ext.get('return')})"
        if ext.get("figures") is None:
            return f"bench/{stem}.py reports no figures (no bench_figures())"
    return "no such figure in this run"


# --- the goals ----------------------------------------------------------------------------------


def cli_rows(res: dict) -> list[dict]:
    f = _ext(res, "cli_bench")
    status, bare = dig(f, "status_daemon"), dig(f, "bare")
    x = _num(dig(status, "x_bare"))
    return [
        {
            "figure": "`sepa status --json` against a running daemon, median wall",
            "goal": "≤ 5× a bare interpreter start",
            "measured": f"{ms(_num(dig(status, 'median_s')))} = {x:.1f}× bare"
            if x is not None
            else _why_missing(res, "cli_bench"),
            "met": met(x, 5.0),
            "command": "bench/cli_bench.py (`sepa status --json`, `sepa start` with the embedded default)",
            "peer": f"`python -c pass`: {ms(_num(dig(bare, 'median_s')))}" if bare else "—",
        }
    ]


def startup_rows(res: dict) -> list[dict]:
    f = dig(_ext(res, "startup_bench"), "figures")
    bare = _num(dig(f, "bare_first_statement", "median_s"))
    peer = f"bare interpreter, launch to first statement: {ms(bare)}" if bare is not None else "—"
    rows = []
    for key, goal in (
        ("run_first_cycle", True),
        ("lockstep_first_cycle", True),
        ("start_ready", True),
        ("lockstep_first_cycle_cold", False),
    ):
        fig = dig(f, key)
        v = _num(dig(fig, "median_s"))
        if fig is None and not goal:
            continue
        label = {
            "run_first_cycle": "`sepa run` (embedded default, real time): launch to first cycle, median",
            "lockstep_first_cycle": "`sepa run --lockstep`: launch to first cycle, median",
            "start_ready": "`sepa start`: launch to return (its daemon's loop runs), median",
            "lockstep_first_cycle_cold": "`sepa run --lockstep` without a bytecode cache (PYTHONDONTWRITEBYTECODE=1)",
        }[key]
        x = _num(dig(fig, "x_bare"))
        rows.append(
            {
                "figure": label,
                "goal": "≤ 0.5 s" if goal else "(no goal: shown for what it costs)",
                "measured": (f"{ms(v)} ({x:.0f}× bare)" if x is not None else ms(v))
                if v is not None
                else _why_missing(res, "startup_bench"),
                "met": met(v, 0.5) if goal else "—",
                "command": f"bench/startup_bench.py: `{dig(fig, 'command') or 'sepa start'}`, "
                f"median of {dig(_ext(res, 'startup_bench'), 'n') or '?'}",
                "peer": peer if key != "start_ready" else "the same (one interpreter: `sepa start` forks its daemon)",
            }
        )
    return rows


def cycle_rows(res: dict) -> list[dict]:
    ctl = dig(res, "sections", "controllers", "laws", "computed-torque", "cycle")
    base = res.get("baseline") or {}
    new, old = base.get("new"), base.get("old")
    ref = f"{base.get('ref')} ({str(base.get('commit', ''))[:10]})" if base.get("commit") else None
    base_why = res.get("baseline_error") or ("no baseline measured (--no-baseline)" if not base else None)

    def peer(key: str, unit: Callable[[float | None], str]) -> str:
        if old is None:
            return base_why or "—"
        return f"previous release {ref}: {unit(_num(old.get(key)))}; this checkout, same script: {unit(_num(new.get(key)))}"

    whole = dig(res, "sections", "lockstep", "whole_cycle")
    rows = []
    for q, limit in (("50", 25.0), ("99", 40.0)):
        v = _num(dig(whole, f"p{q}_us"))
        comp = _num(dig(whole, f"compute_p{q}_us"))
        if v is None:  # no lockstep section in this run: the controllers section's compute_s
            v = _num(dig(ctl, f"compute_p{q}_us"))
        rows.append(
            {
                "figure": f"lockstep whole cycle incl. simulated driver and record packing, p{q}",
                "goal": f"≤ {limit:g} µs",
                "measured": (us(v) + (f" (the log's compute_s: {us(comp)})" if comp is not None else ""))
                if v is not None
                else _why_missing(res, section="lockstep"),
                "met": met(v, limit),
                "command": dig(whole, "command") or dig(ctl, "command") or "section lockstep",
                "peer": peer(f"compute_p{q}_us", us) + " (compute_s)",
            }
        )
    x = _num(dig(new, "whole_run_x_real_time"))
    rows.append(
        {
            "figure": "the 60 s default run as a whole process (launch to exit), × real time"
            + (" (--quick: a 10 s run)" if res.get("quick") else ""),
            "goal": "≥ 30×",
            "measured": f"{x:.1f}× ({new['whole_run_wall_s']:.2f} s)" if x is not None and new else (base_why or "—"),
            "met": met(x, 30.0, below=False),
            "command": base.get("whole_command") or "sepa run --lockstep --duration 60",
            "peer": f"previous release {ref}: {old['whole_run_x_real_time']:.1f}× ({old['whole_run_wall_s']:.2f} s)"
            if old
            else (base_why or "—"),
        }
    )
    lat = dig(res, "sections", "latency", "sepa")
    v = _num(dig(lat, "compute_p99_us"))
    rows.append(
        {
            "figure": "real-time cycle compute (compute_s) at 1 kHz, p99",
            "goal": "≤ 100 µs",
            "measured": us(v) if v is not None else _why_missing(res, section="latency"),
            "met": met(v, 100.0),
            "command": dig(lat, "command") or "section latency",
            "peer": f"p50 {us(_num(dig(lat, 'compute_p50_us')))} in the same run" if lat else "—",
        }
    )
    return rows


def latency_rows(res: dict) -> list[dict]:
    sec = dig(res, "sections", "latency")
    lat = dig(sec, "sepa")
    cts = dig(sec, "cyclictest")
    if isinstance(cts, dict) and cts:
        label, ct = next(iter(cts.items()))
        peer = (
            f"{label} (`{ct.get('command')}`): p50 {ct.get('p50_us')} µs, p99 {ct.get('p99_us')} µs, max "
            f"{ct.get('max_us')} µs"
            if "error" not in ct
            else f"cyclictest failed: {ct['error']}"
        )
    elif sec is not None:
        peer = f"cyclictest not available in this run: {dig(sec, 'cyclictest_status') or 'unknown why'}"
    else:
        peer = "—"
    rows = []
    for q in ("50", "99"):
        v = _num(dig(lat, f"p{q}_us"))
        rows.append(
            {
                "figure": f"wake-up latency of the 1 kHz loop (SCHED_FIFO 80, mlockall), p{q}",
                "goal": "(no goal: next to cyclictest)",
                "measured": us(v) if v is not None else _why_missing(res, section="latency"),
                "met": "—",
                "command": dig(lat, "command") or "section latency",
                "peer": peer,
            }
        )
    return rows


def analysis_rows(res: dict) -> list[dict]:
    f = _ext(res, "analysis_bench")
    rows = []
    for what, key, limit in (
        ("`sepa analyze --json` of an hour of 1 kHz log (3.6 M cycles), whole process, best wall", "json", 3.0),
        ("`sepa analyze --report` of an hour of 1 kHz log (3.6 M cycles), whole process, best wall", "report", 5.0),
    ):
        v = _num(f.get(f"analyze_{key}_s")) if isinstance(f, dict) else None
        cpu = _num(f.get(f"analyze_{key}_process_cpu_s")) if isinstance(f, dict) else None
        if v is not None:
            measured = f"{v:.2f} s (CPU {cpu:.2f} s, {f.get('log_bytes', 0) / 1e6:.0f} MB log)"
        elif isinstance(f, dict) and _num(f.get(f"analyze_{key}_process_s")) is not None:
            measured = (
                f"not an hour in this run (--quick): {f.get('records')} cycles in {f[f'analyze_{key}_process_s']:.2f} s"
            )
        else:
            measured = _why_missing(res, "analysis_bench")
        rows.append(
            {
                "figure": what,
                "goal": f"≤ {limit:g} s",
                "measured": measured,
                "met": met(v, limit),
                "command": f"bench/analysis_bench.py: `sepa analyze LOG --{key}{' FILE.html' if key == 'report' else ''}`",
                "peer": f"read_log {f['read_log_s']:.2f} s + metrics {f['metrics_s']:.2f} s in process"
                if isinstance(f, dict) and _num(f.get("read_log_s")) is not None
                else "—",
            }
        )
    return rows


def bench_goal_tables(res: dict, shown: set[str]) -> list[str]:
    """Tables of the "goals" rows the other bench scripts gave."""
    out = []
    for stem, ext in sorted((res.get("external") or {}).items()):
        goals = dig(ext, "figures", "goals")
        if stem in shown or not isinstance(goals, list) or not goals:
            continue
        out += [f"### bench/{stem}.py", "", table([g for g in goals if isinstance(g, dict)]), ""]
    return out


def stage_table(res: dict) -> list[str]:
    """Where a lockstep cycle's time goes: the lockstep section's stage profile (part d), or nothing."""
    st = dig(res, "sections", "lockstep", "stages")
    if not st or not st.get("rows"):
        return []
    lines = [
        "## Where a lockstep cycle's time goes",
        "",
        f"Default configuration, {st['seconds']:g} simulated s, by `{st['command']}`: each stage timed by a "
        "wrapper whose own cost is taken off, µs per cycle; indented rows are inside the row above; "
        "`cycle: its own code` is the cycle less its top-level stages (float conversions, state checks, the "
        "record's list). The wrappers' cost is an estimate, so the rows are approximate; §3's whole-cycle figure "
        "(no wrappers) is the one of record.",
        "",
        "| stage | µs per cycle |",
        "|---|---|",
    ]
    for label, us_ in st["rows"]:
        name = label.strip()
        lines.append(f"| {'&nbsp;&nbsp;' + name if label.startswith(' ') else name} | {us_:.2f} |")
    lines.append("")
    return lines


def import_profile(res: dict) -> list[str]:
    """Where the start-up goes: the steps of the start-up event, and the import time per package."""
    fig = _ext(res, "startup_bench")
    prof = dig(fig, "import_profile")
    phases = dig(fig, "phases_s") or {}
    if not prof and not phases:
        return []
    lines = ["## Where `sepa run`'s start-up goes", ""]
    if phases:
        names: list[str] = []
        for ph in phases.values():
            names += [k for k in ph if k not in names]
        lines += [
            "Launch to first cycle, step by step (medians, ms; from each run's `startup` event: `before the "
            "runtime` is launch to the runtime's build — the interpreter, the imports, the configuration "
            "read and validated —; `recorder`: its ring and log opened; `driver`: opened and first sample "
            "read; `motion`: the start check and the controller's reset; `realtime`: SCHED_FIFO and mlockall):",
            "",
            "| run | " + " | ".join(names) + " |",
            "|---|" + "---|" * len(names),
        ]
        for mode, ph in phases.items():
            label = "`sepa run --lockstep`" if mode == "lockstep" else "`sepa run` (real time)"
            lines.append(f"| {label} | " + " | ".join(f"{ph[k] * 1e3:.0f}" if k in ph else "—" for k in names) + " |")
        lines.append("")
    if prof:
        lines += [
            f"Import time of `{prof['command']}` per package (self times, so nothing is counted twice; "
            f"`-X importtime` slows the imports a little): {prof['total_s'] * 1e3:.0f} ms in all, for the whole "
            "process (the log reader and the summary, imported after the run, included). Those before the "
            "first cycle are most of `before the runtime` above; the rest of it is the interpreter's own "
            "start (the peer above) and the configuration's validation.",
            "",
            "| package | import time |",
            "|---|---|",
        ]
        for name, sec in list(prof["self_s"].items())[:15]:
            lines.append(f"| {name} | {sec * 1e3:.0f} ms |")
        lines.append("")
    return lines


#: a run that starts with a 1-min load average above this many per CPU is marked as measured on a loaded machine
LOADED_PER_CPU = 0.5


def loaded_warning(res: dict) -> list[str]:
    """A warning line (and a blank) when other work loaded the machine at the run's start."""
    try:
        load = float(str(res.get("load_average_at_start")).split("/")[0])
        cpus = int((res.get("machine") or {}).get("cpus") or 1)
    except ValueError:
        return []
    if load <= LOADED_PER_CPU * cpus:
        return []
    return [
        f"**Measured on a loaded machine** (1-min load average {load:.2f} on {cpus} CPUs at the start): "
        "other work slowed these figures; rerun `make bench` on a quiet machine for figures of record.",
        "",
    ]


def render(res: dict, command: str | None = None, note: str | None = None) -> str:
    m = res.get("machine") or {}
    quick = " (**--quick: a smoke test, not the figures of record**)" if res.get("quick") else ""
    command = command or " ".join(["python -m bench", *(res.get("argv") or [])])
    made_by = " (what `make bench` runs)" if "--performance" in command and not res.get("quick") else ""
    base = res.get("baseline") or {}
    lines = [
        "# Performance",
        "",
        f"Written by `{command}`{made_by}{quick}; do not edit: rerun it. "
        "Every figure below was measured in that one run, each beside its peer measured in the same run.",
        "",
        *loaded_warning(res),
        f"- date: {m.get('time_utc', '?')}",
        f"- machine: {m.get('cpu') or '?'}, {m.get('cpus', '?')} CPUs, Linux {m.get('kernel', '?')}, "
        f"{m.get('implementation', 'Python')} {m.get('python', '?')}, euid {m.get('euid', '?')}",
        f"- load average (1/5/15 min) at start: {res.get('load_average_at_start', '?')}, at the end: "
        f"{res.get('load_average_at_exit', '?')} (other work on a shared machine slows every figure; the "
        "ratios to the peers hold better)",
        f"- previous release (the lean cycle's peer): {base.get('ref')} = {str(base.get('commit', ''))[:10]} "
        f"({_short(base.get('subject', ''))})"
        if base.get("commit")
        else f"- previous release: not measured ({res.get('baseline_error') or 'no baseline in this run'})",
        f"- whole run: {res.get('total_wall_s', 0):.0f} s wall",
        "",
        "## 1. CLI: `sepa status --json` against a running daemon",
        "",
        table(cli_rows(res)),
        "",
        "## 2. Start-up of `sepa run` and `sepa start`",
        "",
        table(startup_rows(res)),
        "",
        "## 3. The lean cycle",
        "",
        table(cycle_rows(res)),
        "",
        "Wake-up latency, beside cyclictest:",
        "",
        table(latency_rows(res)),
        "",
        *stage_table(res),
        "## 4. `sepa analyze` of an hour of 1 kHz log",
        "",
        table(analysis_rows(res)),
        "",
    ]
    extra = bench_goal_tables(res, shown={"cli_bench", "startup_bench", "analysis_bench"})
    if extra:
        lines += ["## Other benches' goals", "", *extra]
    lines += import_profile(res)
    errors = res.get("errors") or {}
    if errors:
        lines += ["## Failures in this run", ""] + [f"- {k}: {v}" for k, v in errors.items()] + [""]
    if note:
        lines += [note, ""]
    return "\n".join(lines).rstrip() + "\n"


def _short(text: str, n: int = 90) -> str:
    return text if len(text) <= n else text[: n - 1] + "…"


def write(res: dict, path: Path, command: str | None = None, note: str | None = None) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(render(res, command, note))


def main(argv: list[str] | None = None) -> int:
    """``python -m bench.performance RESULTS.json [OUT.md]``: the document again from a run's results
    (``python -m bench --json``), e.g. after a change to this generator; the figures stay that run's."""
    import argparse
    import json

    ap = argparse.ArgumentParser(prog="python -m bench.performance", description=main.__doc__)
    ap.add_argument("results", type=Path, help="the JSON a `python -m bench --json FILE` run wrote")
    ap.add_argument(
        "out", type=Path, nargs="?", default=Path("docs/PERFORMANCE.md"), help="default docs/PERFORMANCE.md"
    )
    args = ap.parse_args(argv)
    note = f"_Rendered again from {args.results} by `python -m bench.performance`; the figures are that run's._"
    write(json.loads(args.results.read_text()), args.out, note=note)
    print(f"{args.out} written from {args.results}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
