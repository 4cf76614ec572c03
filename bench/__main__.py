"""`python -m bench` (`make bench`): sepa's benchmarks, section by section.

    python -m bench [--quick] [--only SECTION ...] [--json FILE] [--performance FILE]
                    [--baseline REF | --no-baseline] [--keep-logs] [--list]

Sections, in order (one module each in bench/):
  controllers  compute time per cycle of each law: update() alone, and the whole lockstep cycle
  latency      wake-up latency at 1 kHz in real time (SCHED_FIFO), next to cyclictest
  rates        highest real-time rate whose late-cycle fraction stays under 1e-3
  lockstep     lockstep speed as a multiple of real time, 1 kHz and 5 kHz
  recorder     recorder drops in real time at 1 kHz and 5 kHz, put_cycle cost
  tracking     tracking error per law on the simulated rig, 100 Hz and 1 kHz

Then every ``bench/*_bench.py`` that defines ``bench_figures(quick)`` or ``main()`` (other
engineers' benches), in name order; one that fails to import, or has neither, is skipped with a
message. ``bench_figures(quick)`` measures, prints and returns its figures (recorded in the JSON
and shown in docs/PERFORMANCE.md, bench/performance.py); else ``main()`` is called with no
arguments (or with ``[]`` if it requires an argv list), with ``sys.argv`` set to just its path.
Either runs with the environment variable ``SEPA_BENCH_QUICK=1`` under ``--quick``.

Then ``baseline``: the previous release's lockstep cycle and 60 s run, measured beside this
checkout's (bench/baseline.py; ``--baseline REF``, default the latest tag, else the commit before
this round; ``--no-baseline`` leaves it out). ``--only`` takes section names, ``baseline``, and
the benches' names (``service_bench`` or ``service``).

``--performance FILE`` (``make bench``: docs/PERFORMANCE.md) writes the goals of issue 13 with
the figures of this run, the command behind each and its peer, and the machine.

``--quick`` shortens every run (a smoke test of a minute or so); the full run takes a few
minutes on a 2-core machine. ``--json FILE`` writes every figure, with the command that
produced it, to FILE. Exit status: 0, or 1 if a section failed (the others still run).
"""

from __future__ import annotations

import argparse
import importlib
import inspect
import os
import shutil
import signal
import sys
import tempfile
import time
import traceback
from pathlib import Path

from bench import baseline, common, performance

SECTION_MODULES = ("controllers", "latency", "rates", "lockstep", "recorder", "tracking")
BENCH_DIR = Path(__file__).resolve().parent


class BenchTerminated(BaseException):
    """SIGTERM: unwinds like Ctrl-C so every running loop and child process is cleaned up."""


def external_benches() -> list[tuple[str, Path]]:
    """(module stem, path) of every bench/*_bench.py, in name order."""
    return [(p.stem, p) for p in sorted(BENCH_DIR.glob("*_bench.py"))]


def parse_args(argv: list[str] | None) -> argparse.Namespace:
    ap = argparse.ArgumentParser(
        prog="python -m bench", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument("--quick", action="store_true", help="shorten every run (smoke test)")
    ap.add_argument(
        "--only",
        nargs="+",
        action="extend",
        metavar="SECTION",
        default=None,
        help="run only these sections / *_bench scripts",
    )
    ap.add_argument("--json", metavar="FILE", type=Path, help="write all results to FILE as JSON")
    ap.add_argument(
        "--performance", metavar="FILE", type=Path, help="write the goals' figures to FILE (docs/PERFORMANCE.md)"
    )
    group = ap.add_mutually_exclusive_group()
    group.add_argument(
        "--baseline",
        metavar="REF",
        help=f"the previous release to measure the cycle of (default: the latest tag, else {baseline.DEFAULT_BASELINE})",
    )
    group.add_argument("--no-baseline", action="store_true", help="do not measure the previous release")
    ap.add_argument("--keep-logs", action="store_true", help="keep the runs' MCAP logs (their directory is printed)")
    ap.add_argument("--list", action="store_true", help="list the sections and *_bench scripts, then exit")
    return ap.parse_args(argv)


def resolve_only(only: list[str] | None, benches: list[tuple[str, Path]]) -> tuple[set[str], set[str]]:
    """The sections (and ``baseline``) and external benches --only selects (all when it is absent)."""
    stems = [s for s, _ in benches]
    if not only:
        return {*SECTION_MODULES, "baseline"}, set(stems)
    sections, selected = set(), set()
    for item in only:
        if item in SECTION_MODULES or item == "baseline":
            sections.add(item)
        elif item in stems:
            selected.add(item)
        elif f"{item}_bench" in stems:
            selected.add(f"{item}_bench")
        else:
            print(
                f"python -m bench: --only {item!r}: no such section; expected one of "
                f"{', '.join(SECTION_MODULES + ('baseline',) + tuple(stems))}",
                file=sys.stderr,
            )
            raise SystemExit(2)
    return sections, selected


def run_external(stem: str, path: Path, quick: bool) -> dict:
    """Import bench.<stem> and call its main(); never raises for the bench's own failures."""
    common.heading(f"{stem} (bench/{path.name})")
    try:
        module = importlib.import_module(f"bench.{stem}")
    except Exception as exc:  # noqa: BLE001 - any import failure skips the bench
        common.emit(f"  skipped: bench/{path.name} failed to import: {type(exc).__name__}: {exc}")
        return {"status": "skipped", "reason": f"import failed: {type(exc).__name__}: {exc}"}
    figures_fn = getattr(module, "bench_figures", None)
    if callable(figures_fn):
        return _run_figures(figures_fn, path, quick)
    main = getattr(module, "main", None)
    if not callable(main):
        common.emit(f"  skipped: bench/{path.name} defines no bench_figures() or main()")
        return {"status": "skipped", "reason": "no bench_figures() or main()"}
    try:
        required = [
            p
            for p in inspect.signature(main).parameters.values()
            if p.default is inspect.Parameter.empty
            and p.kind in (inspect.Parameter.POSITIONAL_ONLY, inspect.Parameter.POSITIONAL_OR_KEYWORD)
        ]
    except (TypeError, ValueError):
        required = []
    saved_argv, saved_env = sys.argv, os.environ.get("SEPA_BENCH_QUICK")
    sys.argv = [str(path)]
    if quick:
        os.environ["SEPA_BENCH_QUICK"] = "1"
    t0 = time.perf_counter()
    try:
        rc = main([]) if required else main()
        status = "ok" if rc in (None, 0) else "failed"
    except SystemExit as exc:
        rc = exc.code
        status = "ok" if rc in (None, 0) else "failed"
    except Exception as exc:  # noqa: BLE001 - report and carry on with the other benches
        traceback.print_exc()
        rc, status = f"{type(exc).__name__}: {exc}", "failed"
    finally:
        sys.argv = saved_argv
        if saved_env is None:
            os.environ.pop("SEPA_BENCH_QUICK", None)
        else:
            os.environ["SEPA_BENCH_QUICK"] = saved_env
    wall = time.perf_counter() - t0
    if status != "ok":
        common.emit(f"  bench/{path.name}: main() ended with {rc!r}")
    return {"status": status, "return": rc, "wall_s": wall}


def _run_figures(figures_fn, path: Path, quick: bool) -> dict:
    """A bench's bench_figures(quick): its figures, or the reason it failed."""
    saved_env = os.environ.get("SEPA_BENCH_QUICK")
    if quick:
        os.environ["SEPA_BENCH_QUICK"] = "1"
    t0 = time.perf_counter()
    try:
        figures = figures_fn(quick)
        status, rc = "ok", None
    except Exception as exc:  # noqa: BLE001 - report and carry on with the other benches
        traceback.print_exc()
        figures, status, rc = None, "failed", f"{type(exc).__name__}: {exc}"
        common.emit(f"  bench/{path.name}: bench_figures() failed: {rc}")
    finally:
        if saved_env is None:
            os.environ.pop("SEPA_BENCH_QUICK", None)
        else:
            os.environ["SEPA_BENCH_QUICK"] = saved_env
    return {"status": status, "return": rc, "wall_s": time.perf_counter() - t0, "figures": figures}


def run_baseline(ref: str | None, quick: bool, out: dict) -> bool:
    """The previous release's cycle beside this checkout's (out["baseline"]); False if it failed."""
    common.heading("baseline: the previous release's lockstep cycle and 60 s run, beside this checkout's")
    t0 = time.perf_counter()
    try:
        out["baseline"] = res = baseline.measure(ref, quick)
        baseline.report(res)
        ok = True
    except Exception as exc:  # noqa: BLE001 - a missing ref or a failing old tree is reported, not fatal
        traceback.print_exc()
        out["baseline_error"] = f"{type(exc).__name__}: {exc}"
        out["errors"]["baseline"] = out["baseline_error"]
        common.emit(f"  baseline FAILED: {out['baseline_error']}")
        ok = False
    out["section_wall_s"]["baseline"] = time.perf_counter() - t0
    return ok


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    benches = external_benches()
    if args.list:
        print("sections: " + ", ".join(SECTION_MODULES) + ", baseline")
        print("*_bench scripts: " + (", ".join(s for s, _ in benches) or "none"))
        return 0
    sections, selected = resolve_only(args.only, benches)

    def on_term(signum, frame):
        raise BenchTerminated(f"signal {signum}")

    old_term = signal.signal(signal.SIGTERM, on_term)
    workdir = Path(tempfile.mkdtemp(prefix="sepa-bench-"))
    ctx = common.BenchContext(quick=args.quick, workdir=workdir)
    machine = common.machine_info()
    out: dict = {
        "machine": machine,
        "argv": sys.argv[1:] if argv is None else argv,
        "quick": args.quick,
        "sections": {},
        "section_wall_s": {},
        "external": {},
        "errors": {},
        "load_average_at_start": common.load_average(),
    }
    common.emit(
        f"sepa benchmarks — {'quick (smoke test) ' if args.quick else ''}"
        f"{machine['time_utc']}\n  {machine['cpu']}, {machine['cpus']} CPUs, Linux {machine['kernel']}, "
        f"{machine['implementation']} {machine['python']}, euid {machine['euid']}, RT throttling "
        f"{machine['sched_rt_runtime_us']}/{machine['sched_rt_period_us']} µs, load average "
        f"{common.load_average()}\n"
        f"  command: python -m bench {' '.join(out['argv'])}\n  logs in {workdir}"
    )
    t_all = time.perf_counter()
    failed = False
    try:
        for name in SECTION_MODULES:
            if name not in sections:
                continue
            t0 = time.perf_counter()
            try:
                module = importlib.import_module(f"bench.{name}")
                out["sections"][name] = module.run(ctx)
            except Exception as exc:  # noqa: BLE001 - report the section's failure, run the rest
                failed = True
                traceback.print_exc()
                common.emit(f"  section {name} FAILED: {type(exc).__name__}: {exc}")
                out["errors"][name] = f"{type(exc).__name__}: {exc}"
            out["section_wall_s"][name] = time.perf_counter() - t0
            common.emit(f"  [{name}: {out['section_wall_s'][name]:.1f} s wall]")
        for stem, path in benches:
            if stem in selected:
                out["external"][stem] = res = run_external(stem, path, args.quick)
                failed |= res["status"] == "failed"
        if "baseline" in sections and not args.no_baseline:
            failed |= not run_baseline(args.baseline, args.quick, out)
    except (KeyboardInterrupt, BenchTerminated) as exc:
        failed = True
        out["errors"]["interrupted"] = repr(exc)
        common.emit(f"\ninterrupted ({exc!r}): runs cleaned up, partial results follow")
    finally:
        signal.signal(signal.SIGTERM, old_term)
        total = time.perf_counter() - t_all
        out["total_wall_s"] = total
        children = common.child_processes()
        leftovers = [c for c in children if not c["resource_tracker"]]
        out["leftover_children"] = leftovers
        out["scheduling_policy_at_exit"] = policy = common.scheduling_policy()
        out["load_average_at_exit"] = common.load_average()
        common.heading("summary")
        rows = [[k, v] for k, v in out["section_wall_s"].items()]
        rows += [[f"{k} (bench script: {v['status']})", v.get("wall_s")] for k, v in out["external"].items()]
        common.emit(common.table(["section", "wall s"], rows + [["total", total]], [0, 1]))
        common.emit(
            "  child processes left running: "
            + (", ".join(f"{c['pid']} ({c['cmdline'][:80]})" for c in leftovers) if leftovers else "none")
            + (
                " (besides multiprocessing's resource tracker, which exits with this process)"
                if len(children) > len(leftovers)
                else ""
            )
        )
        common.emit(
            f"  this thread's scheduling policy at exit: {policy}; load average (1/5/15 min) "
            f"{out['load_average_at_exit']}"
        )
        if out["errors"]:
            common.emit("  failed: " + "; ".join(f"{k}: {v}" for k, v in out["errors"].items()))
        if args.json:
            common.write_json(args.json, out)
            common.emit(f"  results written to {args.json}")
        if args.performance:
            performance.write(common.to_jsonable(out), args.performance)
            common.emit(f"  {args.performance} written from this run's figures")
        if args.keep_logs:
            common.emit(f"  logs kept in {workdir}")
        else:
            shutil.rmtree(workdir, ignore_errors=True)
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
