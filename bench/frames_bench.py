"""Frames bench: what a command frame costs the control loop, a table track above all.

    python bench/frames_bench.py [--quick] [--json FILE]
    python -m bench --only frames

The loop unpickles every command the control-socket server sends it, in its own thread between
two cycles (sepa.service.link). Two figures:

* **Unpickling a table track's plan** in a fresh interpreter that has imported what the daemon
  imports before its loop runs (``sepa.service.link.import_frame_classes`` included): the pickle's
  size and the time to load it, for tables of 10, 50 and 150 s at 1 kHz, and the modules the load
  imported (none is the goal). The peer is the same table in the previous form of
  ``TableTrajectory`` (the frozen copy in tests/reference_cycle/frozen: its coefficients as Python
  lists, its scipy polynomials pickled with it).
* **A real daemon** (``python -m sepa.service.daemon_main``, the simulated rig in real time, 1 kHz,
  armed and holding) is sent ``track`` of a 50 s table over its socket: the worst cycle latency
  from the request to its answer, beside the worst of an equally long quiet stretch before it
  (the host's own noise), read back from the daemon's log.

Timing is measured here, never asserted by tests. ``SEPA_BENCH_QUICK=1`` (or --quick) shortens it.
"""

from __future__ import annotations

import argparse
import json
import os
import pickle
import subprocess
import sys
import tempfile
import textwrap
import threading
import time
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent
if str(REPO) not in sys.path:
    sys.path.insert(0, str(REPO))

import numpy as np  # noqa: E402

from bench.common import write_json  # noqa: E402
from bench.service_bench import kill_daemon, start_daemon, stop_daemon  # noqa: E402
from sepa.recorder import read_log  # noqa: E402
from sepa.service.control_socket import PLANNER_WORKERS as PLANNER_THREADS  # noqa: E402
from sepa.service.control_socket import request  # noqa: E402

#: what the daemon process has imported when its loop starts (daemon_main._run's imports)
DAEMON_IMPORTS = """
import sepa.service.daemon_main
from sepa.run import build_runtime
from sepa.service.control_socket import AccessPolicy
from sepa.service.supervisor import ServiceTask
from sepa.service.link import import_frame_classes
import_frame_classes()
"""

LOAD = r"""
import json, pickle, sys, time
sys.path.insert(0, {repo!r})
{setup}
data = open({path!r}, "rb").read()
before = set(sys.modules)
t = time.perf_counter()
pickle.loads(data)
dt = time.perf_counter() - t
print(json.dumps({{"load_ms": dt * 1e3, "imported": sorted(set(sys.modules) - before)}}))
"""

#: the service's table size limit for this bench: its largest (the default, 1 MiB, refuses a 50 s table)
MAX_BYTES = 8 << 20

FROZEN_SETUP = """
from tests.reference_cycle.harness import load_frozen
load_frozen("daemon/trajectories.py")
"""


def write_table(path: Path, duration_s: float) -> None:
    """A gentle 1 kHz table of ``duration_s`` around the rig's start (π/2, π) rad."""
    t = np.arange(0.0, duration_s, 1e-3)
    q = np.column_stack([np.pi / 2 + 0.05 * np.sin(0.5 * t), np.pi + 0.05 * np.sin(0.5 * t)])
    np.savetxt(path, np.column_stack([t, q]), fmt="%.6f", delimiter=",", header="t_s,q1_rad,q2_rad", comments="")


def _load_in_fresh_interpreter(blob: Path, setup: str, runs: int) -> dict:
    """Median load time over ``runs`` fresh interpreters (each load is a first load, as in the loop)."""
    results = []
    for _ in range(runs):
        code = LOAD.format(repo=str(REPO), setup=setup, path=str(blob))
        r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=REPO, timeout=300)
        if r.returncode != 0:
            raise RuntimeError(r.stderr[-2000:])
        results.append(json.loads(r.stdout))
    return {
        "load_ms": float(np.median([x["load_ms"] for x in results])),
        "imported": results[0]["imported"],
        "bytes": blob.stat().st_size,
    }


def unpickle_figures(work: Path, durations: list[float], runs: int) -> list[dict]:
    from sepa.config import load_config
    from sepa.service.planner import Planner
    from tests.reference_cycle.harness import load_frozen

    frozen = load_frozen("daemon/trajectories.py")
    rows = []
    for duration in durations:
        csv = work / f"table-{duration:g}.csv"
        write_table(csv, duration)
        loaded = load_config(
            None, [f"service.trajectory_dirs=[{json.dumps(str(work))}]", f"service.trajectory_max_bytes={MAX_BYTES}"]
        )
        plan = Planner(loaded.config, loaded.source).track(
            (np.pi / 2, np.pi), ["trajectory.kind=table", f"trajectory.csv_path={csv}"], False
        )
        now = work / f"plan-{duration:g}.pkl"
        now.write_bytes(pickle.dumps({"op": "track", "plan": plan}, protocol=pickle.HIGHEST_PROTOCOL))
        data = np.loadtxt(csv, delimiter=",", skiprows=1)
        old = work / f"old-{duration:g}.pkl"
        old.write_bytes(
            pickle.dumps(frozen.TableTrajectory(data[:, 0], data[:, 1:3]), protocol=pickle.HIGHEST_PROTOCOL)
        )
        rows.append(
            {
                "duration_s": duration,
                "now": _load_in_fresh_interpreter(now, DAEMON_IMPORTS, runs),
                "previous": _load_in_fresh_interpreter(old, DAEMON_IMPORTS + FROZEN_SETUP, runs),
            }
        )
    return rows


def daemon_figures(work: Path, quiet_s: float) -> dict:
    home = work / "daemon"
    home.mkdir()
    csv = home / "table-50.csv"  # the config's directory: where the service reads tables from by default
    write_table(csv, 50.0)
    proc, sock = start_daemon(home, 1000.0, fifo=True, sets=(f"service.trajectory_max_bytes={MAX_BYTES}",))
    try:
        assert request(sock, {"op": "arm"})["ok"]
        time.sleep(0.5)
        q0 = request(sock, {"op": "status"})["data"]["t_s"]
        time.sleep(quiet_s)
        t0 = request(sock, {"op": "status"})["data"]["t_s"]
        wall = time.monotonic()
        answer = request(
            sock,
            {"op": "track", "set": ["trajectory.kind=table", f"trajectory.csv_path={csv}"], "from_here": False},
            60.0,
        )
        took_s = time.monotonic() - wall
        t1 = request(sock, {"op": "status"})["data"]["t_s"]
        time.sleep(0.5)
        assert request(sock, {"op": "hold"})["ok"]
        contention = {n: status_while_planning(sock, csv, n) for n in (1, PLANNER_THREADS)}
        st = stop_daemon(proc, sock, 60.0)
    finally:
        kill_daemon(proc)
    c = read_log(Path(st["log"])).cycles
    t, lat = c["t_s"], c["latency_s"]

    def worst_ms(a: float, b: float) -> float:
        sel = (t >= a) & (t <= b)
        return float(np.max(lat[sel]) * 1e3) if np.any(sel) else float("nan")

    span = max(t1 - t0, 0.5)
    return {
        "accepted": bool(answer.get("ok")),
        "message": answer.get("message", "")[:200],
        "answered_after_s": took_s,
        "window_s": span,
        "worst_latency_ms_track": worst_ms(t0, t1 + 0.1),
        "worst_latency_ms_quiet": worst_ms(max(q0, t0 - span), t0),
        "trips": st.get("trips", []),
        "status_while_planning": contention,
    }


def status_while_planning(sock: Path, csv: Path, plans: int) -> dict:
    """Status round trips (ms) while ``plans`` table tracks are planned at once: the socket's
    serving thread shares the server's GIL with the planner threads (an e-stop waits the same)."""
    req = {"op": "track", "set": ["trajectory.kind=table", f"trajectory.csv_path={csv}"], "from_here": True}
    clients = [threading.Thread(target=request, args=(sock, req, 60.0)) for _ in range(plans)]
    for c in clients:
        c.start()
    rtt = []
    while any(c.is_alive() for c in clients):
        a = time.monotonic()
        planning = request(sock, {"op": "status"}, 30.0)["data"]["server"]["planning"]
        if planning:
            rtt.append((time.monotonic() - a) * 1e3)
        time.sleep(0.02)
    for c in clients:
        c.join()
    request(sock, {"op": "hold"})
    time.sleep(0.5)
    return {
        "n": len(rtt),
        "max_ms": max(rtt, default=float("nan")),
        "median_ms": float(np.median(rtt)) if rtt else float("nan"),
    }


def measure(quick: bool) -> dict:
    with tempfile.TemporaryDirectory(prefix="sepa-frames-") as tmp:
        work = Path(tmp)
        durations = [10.0, 50.0] if quick else [10.0, 50.0, 150.0]
        return {
            "unpickle": unpickle_figures(work, durations, 1 if quick else 3),
            "daemon": daemon_figures(work, 2.0),
        }


def goals(res: dict) -> list[dict]:
    rows = []
    for r in res["unpickle"]:
        now, prev = r["now"], r["previous"]
        imported = ", ".join(now["imported"]) or "none"
        rows.append(
            {
                "figure": f"a {r['duration_s']:g} s table track's plan, unpickled in the loop process",
                "goal": "no module imported; a few ms",
                "measured": f"{now['load_ms']:.1f} ms, {now['bytes'] / 2**20:.1f} MiB; imported: {imported}",
                "met": "yes" if not now["imported"] else "no",
                "command": "python bench/frames_bench.py",
                "peer": (
                    f"previous TableTrajectory: {prev['load_ms']:.1f} ms, {prev['bytes'] / 2**20:.1f} MiB; "
                    f"imported {len(prev['imported'])} modules"
                ),
            }
        )
    d = res["daemon"]
    rows.append(
        {
            "figure": "worst cycle latency while a 50 s table track is handed to a running 1 kHz daemon",
            "goal": "well under guards.max_stall_s (100 ms)",
            "measured": (
                f"{d['worst_latency_ms_track']:.1f} ms over {d['window_s']:.2f} s"
                + ("" if d["accepted"] else f" (track refused: {d['message']})")
            ),
            "met": "yes" if d["accepted"] and d["worst_latency_ms_track"] < 50.0 and not d["trips"] else "no",
            "command": "python bench/frames_bench.py",
            "peer": f"quiet stretch just before: {d['worst_latency_ms_quiet']:.1f} ms",
        }
    )
    sw = d["status_while_planning"]
    one, many = sw[1], sw[PLANNER_THREADS]
    rows.append(
        {
            "figure": f"status round trip while {PLANNER_THREADS} table tracks (50 s) are planned at once, worst",
            "goal": "(no goal: an e-stop over the socket waits as long; the planner shares the server's GIL)",
            "measured": f"{many['max_ms']:.0f} ms (median {many['median_ms']:.0f} ms, {many['n']} answers)",
            "met": "—",
            "command": "python bench/frames_bench.py",
            "peer": f"one plan at a time: worst {one['max_ms']:.0f} ms (median {one['median_ms']:.0f} ms)",
        }
    )
    return rows


def report(res: dict) -> None:
    print("frames: what a command frame costs the control loop")
    for g in res["goals"]:
        print(f"  {g['figure']}: {g['measured']}  (peer: {g['peer']})")


def bench_figures(quick: bool) -> dict:
    """What `python -m bench` records (and docs/PERFORMANCE.md shows): the figures, printed as well."""
    res = measure(quick)
    res["goals"] = goals(res)
    report(res)
    return res


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(
        prog="bench/frames_bench.py",
        description=textwrap.dedent(__doc__ or ""),
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    ap.add_argument("--quick", action="store_true", default=bool(os.environ.get("SEPA_BENCH_QUICK")))
    ap.add_argument("--json", type=Path, help="write the figures to this file")
    args = ap.parse_args(argv)
    res = bench_figures(args.quick)
    if args.json:
        write_json(args.json, res)
    return 0


if __name__ == "__main__":
    sys.exit(main())
