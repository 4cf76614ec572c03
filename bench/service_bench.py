"""Service bench: the control loop's wake-up latency with and without clients hammering the socket.

    python bench/service_bench.py [--quick] [--seconds S] [--rate HZ] [--clients N] [--json FILE]
    python -m bench --only service

A real daemon (``python -m sepa.service.daemon_main``, the simulated rig in real time, recorder
on) is started, armed and left holding; then for ``--seconds`` nothing talks to it ("quiet"); then
for as long the same client processes load the CPUs against a stand-in server that is not the
daemon ("cpu load": the control experiment); then for as long ``--clients`` client processes per
kind send requests back to back over the daemon's socket ("hammer"): ``status`` (answered by the server process from
shared memory), ``hold`` (a command
that goes through the loop, one per cycle at most, each one a logged event) and a malformed line
(refused by the server). The latency of every cycle (cycle start minus its absolute deadline) is
read back from the daemon's log and split at the phase boundaries.

Run twice: with the control thread SCHED_OTHER (CAP_SYS_NICE dropped, so it competes with the
clients and the server like any process) and, where permitted, SCHED_FIFO 80 as configured.
Timing is measured here, never asserted by tests. ``SEPA_BENCH_QUICK=1`` (or --quick) shortens it.
"""

from __future__ import annotations

import argparse
import ctypes
import os
import resource
import select
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent
if str(REPO) not in sys.path:
    sys.path.insert(0, str(REPO))

import numpy as np  # noqa: E402

from bench.common import emit, heading, machine_info, note, pct, table, write_json  # noqa: E402
from sepa.config import embedded_default_text  # noqa: E402
from sepa.recorder import read_log  # noqa: E402
from sepa.service.control_socket import request  # noqa: E402

HAMMER = r"""
import socket, sys, time
path, kind, seconds = sys.argv[1], sys.argv[2], float(sys.argv[3])
line = {"status": b'{"op":"status"}\n', "hold": b'{"op":"hold"}\n', "malformed": b'{"op": nonsense\n'}[kind]
n = errors = 0
end = time.monotonic() + seconds
s = None
while time.monotonic() < end:
    if s is None:
        s = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM); s.settimeout(5); s.connect(path); f = s.makefile("rb")
    s.sendall(line)
    reply = f.readline()
    if not reply:
        s.close(); s = None; errors += 1
        continue
    n += 1
print(n, errors)
"""

#: the control experiment: the same clients against a stand-in server that parses and answers each
#: line the same way but is not the daemon's, so the CPUs are as busy and nothing reaches the daemon
ECHO = r"""
import json, os, selectors, socket, sys
path = sys.argv[1]
os.nice(5)
ls = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM); ls.bind(path); ls.listen(16); ls.setblocking(False)
sel = selectors.DefaultSelector(); sel.register(ls, selectors.EVENT_READ, None)
bufs = {}
print("ready", flush=True)
while True:
    for key, _ in sel.select():
        if key.data is None:
            c, _ = ls.accept(); c.setblocking(False); sel.register(c, selectors.EVENT_READ, c); bufs[c] = b""
            continue
        c = key.data
        data = c.recv(65536)
        if not data:
            sel.unregister(c); c.close(); bufs.pop(c, None); continue
        bufs[c] += data
        while b"\n" in bufs[c]:
            line, bufs[c] = bufs[c].split(b"\n", 1)
            try:
                req = json.loads(line); ok = isinstance(req, dict)
            except ValueError:
                ok = False
            c.sendall(json.dumps({"ok": ok, "op": "status", "message": "stand-in", "data": {"state": "idle"}}).encode() + b"\n")
"""

_libc = ctypes.CDLL(None, use_errno=True)


def _no_fifo() -> None:
    resource.setrlimit(resource.RLIMIT_RTPRIO, (0, 0))
    if os.geteuid() == 0:
        _libc.prctl(24, 23, 0, 0, 0)  # PR_CAPBSET_DROP CAP_SYS_NICE


def fifo_permitted() -> bool:
    soft, _ = resource.getrlimit(resource.RLIMIT_RTPRIO)
    return os.geteuid() == 0 or soft == resource.RLIM_INFINITY or soft >= 80


def start_daemon(work: Path, rate_hz: float, fifo: bool, sets: tuple[str, ...] = ()) -> tuple[subprocess.Popen, Path]:
    """A daemon in ``work`` (its config, socket, state, logs) at ``rate_hz``, SCHED_FIFO if ``fifo``,
    with ``sets`` as further --set overrides; returns once it is READY."""
    sock = work / "s.sock"
    cfg = work / "sepa.toml"
    cfg.write_text(
        embedded_default_text() + f'\n[service]\nsocket_path = "{sock}"\n'
        f'state_directory = "{work}/state"\nmax_clients = 64\n'
    )
    r, w = os.pipe()
    cmd = [
        sys.executable,
        "-m",
        "sepa.service.daemon_main",
        "--config",
        str(cfg),
        "--ready-fd",
        str(w),
        "--set",
        f"loop.rate_hz={rate_hz}",
        "--set",
        f"recorder.directory={work}/logs",
        *(a for kv in sets for a in ("--set", kv)),
    ]
    with open(work / "daemon.out", "ab") as out:
        proc = subprocess.Popen(
            cmd,
            pass_fds=(w,),
            cwd=REPO,
            stdout=out,
            stderr=out,
            start_new_session=True,
            preexec_fn=None if fifo else _no_fifo,
        )
    os.close(w)
    buf = b""
    while b"\n" not in buf:
        if not select.select([r], [], [], 60)[0]:
            break
        chunk = os.read(r, 4096)
        if not chunk:
            break
        buf += chunk
    os.close(r)
    if not buf.startswith(b"READY "):
        proc.kill()
        raise RuntimeError(
            f"daemon did not start: {buf.decode(errors='replace')} "
            f"{(work / 'daemon.out').read_text(errors='replace')[-2000:]}"
        )
    return proc, sock


def stop_daemon(proc: subprocess.Popen, sock: Path, timeout_s: float) -> dict:
    """Stop a daemon of :func:`start_daemon` over its socket and wait for it to exit; its last status."""
    st = request(sock, {"op": "status"})["data"]
    request(sock, {"op": "stop"})
    proc.wait(timeout_s)
    return st


def kill_daemon(proc: subprocess.Popen) -> None:
    """SIGKILL a daemon of :func:`start_daemon` and its process group if it is still running."""
    if proc.poll() is None:
        os.killpg(proc.pid, signal.SIGKILL)
        proc.wait()


def run_variant(name: str, work: Path, rate_hz: float, fifo: bool, seconds: float, clients: int) -> dict:
    work.mkdir(parents=True)
    proc, sock = start_daemon(work, rate_hz, fifo)
    try:
        assert request(sock, {"op": "arm"})["ok"]
        time.sleep(0.5)
        t0 = request(sock, {"op": "status"})["data"]["t_s"]
        time.sleep(seconds)
        t1 = request(sock, {"op": "status"})["data"]["t_s"]
        kinds = ["status", "hold", "malformed"]
        echo_path = work / "echo.sock"
        echo = subprocess.Popen([sys.executable, "-c", ECHO, str(echo_path)], stdout=subprocess.PIPE, text=True)
        echo.stdout.readline()
        windows, served = {}, {}
        for phase, target in (("cpu load", echo_path), ("hammer", sock)):
            hammers = [
                subprocess.Popen(
                    [sys.executable, "-c", HAMMER, str(target), k, str(seconds)], stdout=subprocess.PIPE, text=True
                )
                for k in kinds
                for _ in range(clients)
            ]
            time.sleep(0.2)
            a = request(sock, {"op": "status"}, 30)["data"]["t_s"]
            counts = {}
            for k, h in zip([k for k in kinds for _ in range(clients)], hammers):
                counts[k] = counts.get(k, 0) + int(h.communicate(timeout=seconds + 60)[0].split()[0])
            windows[phase] = (a, request(sock, {"op": "status"}, 30)["data"]["t_s"] - 0.2)
            served[phase] = counts
        echo.kill()
        echo.wait()
        st = stop_daemon(proc, sock, 30.0)
    finally:
        kill_daemon(proc)
    log = read_log(Path(st["log"]))
    c = log.cycles
    warnings = [e.get("message", "") for e in log.events if e.get("kind") == "warning"]
    rows, result = (
        [],
        {
            "variant": name,
            "rate_hz": rate_hz,
            "seconds": seconds,
            "clients_per_kind": clients,
            "requests_served": served,
            "warnings": warnings,
            "phases": {},
        },
    )
    for phase, (a, b) in (("quiet", (t0, t1)), *windows.items()):
        sel = c[(c["t_s"] >= a) & (c["t_s"] < b)]
        lat = sel["latency_s"] * 1e6
        comp = sel["compute_s"] * 1e6
        figures = {
            "cycles": int(len(sel)),
            "latency_p50_us": pct(lat, 50),
            "latency_p99_us": pct(lat, 99),
            "latency_p99_9_us": pct(lat, 99.9),
            "latency_max_us": float(lat.max()) if len(lat) else np.nan,
            "compute_p50_us": pct(comp, 50),
            "compute_p99_us": pct(comp, 99),
            "late_cycles": int(np.count_nonzero(sel["missed_deadlines"])),
        }
        result["phases"][phase] = figures
        rows.append(
            [
                phase,
                figures["cycles"],
                figures["latency_p50_us"],
                figures["latency_p99_us"],
                figures["latency_p99_9_us"],
                figures["latency_max_us"],
                figures["compute_p99_us"],
                figures["late_cycles"],
            ]
        )
    emit(
        f"\n{name}: {rate_hz:g} Hz, {seconds:g} s per phase; {clients} client process(es) each sending status, "
        "hold, malformed requests back to back — 'cpu load': to a stand-in server (the CPUs as busy, nothing "
        "reaches the daemon); 'hammer': to the daemon's socket"
    )
    for phase, counts in served.items():
        total = sum(counts.values())
        emit(
            f"  {phase}: {total / seconds:.0f} requests/s answered ("
            + ", ".join(f"{k} {v / seconds:.0f}/s" for k, v in counts.items())
            + ")"
        )
    emit(
        table(
            ["phase", "cycles", "lat p50 µs", "lat p99 µs", "lat p99.9 µs", "lat max µs", "compute p99 µs", "late"],
            rows,
            [0, 0, 0, 0, 0, 0, 0, 0],
        )
    )
    trips = [e for e in log.events if e.get("kind") == "trip"]
    result["trips"] = trips
    emit(
        "  guard trips: "
        + ("; ".join(f"{e['guard']} at t = {e['t_s']:.2f} s ({e['reason']})" for e in trips) or "none")
    )
    if warnings:
        note("daemon warnings: " + "; ".join(warnings))
    return result


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(
        prog="bench/service_bench.py", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument("--quick", action="store_true", help="3 s phases (smoke test)")
    ap.add_argument("--seconds", type=float, help="length of each phase, s (default 15; quick 3)")
    ap.add_argument("--rate", type=float, default=1000.0, help="control rate, Hz (default 1000)")
    ap.add_argument("--clients", type=int, default=1, help="hammering client processes per request kind")
    ap.add_argument("--json", type=Path, help="write the figures to this file")
    args = ap.parse_args(argv if argv is not None else sys.argv[1:])
    quick = args.quick or os.environ.get("SEPA_BENCH_QUICK") == "1"
    seconds = args.seconds or (3.0 if quick else 15.0)
    heading("service: wake-up latency with and without clients hammering the control socket")
    m = machine_info()
    emit(f"  {m['cpu']}, {m['cpus']} CPUs, Linux {m['kernel']}, {m['implementation']} {m['python']}")
    emit(
        f"  command: python bench/service_bench.py --seconds {seconds:g} --rate {args.rate:g} --clients {args.clients}"
    )
    work = Path(tempfile.mkdtemp(prefix="sepa-svc-bench-"))
    results = []
    try:
        variants = [("SCHED_OTHER", False)] + ([("SCHED_FIFO 80", True)] if fifo_permitted() else [])
        for name, fifo in variants:
            results.append(run_variant(name, work / name.replace(" ", "_"), args.rate, fifo, seconds, args.clients))
        if not fifo_permitted():
            note("SCHED_FIFO is not permitted here (needs root, CAP_SYS_NICE or RLIMIT_RTPRIO >= 80): skipped")
    finally:
        shutil.rmtree(work, ignore_errors=True)
    if args.json:
        write_json(args.json, {"machine": m, "results": results})
    return 0


if __name__ == "__main__":
    sys.exit(main())
