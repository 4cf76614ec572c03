"""`make soak DURATION=S` (`python -m bench.soak --duration S`): the daemon for a long while, under use.

What runs: `sepa start` (the service, in the background, real time, 1 kHz, the simulated rig,
logging to MCAP) with this process as its only user:

- status polled every ``--poll`` s over the control socket (and the daemon's processes' RSS and
  open file descriptors read from /proc at each poll);
- every ``--command-period`` s the next command of a fixed round: track (with its approach),
  switch to pid, goto, hold, switch back to computed-torque, track from here, hold;
- every ``--fault-period`` s a recoverable fault, alternately a scheduled sensor fault of the
  simulated card (an open potentiometer wiper for 20 ms, from ``sim.faults`` in the soak's config:
  the sensor guard trips) and an `estop` command; whenever a poll finds the daemon faulted it
  sends `reset` and `arm` and counts the recovery.

At the end: `sepa stop`, then the log is read back: cycle numbers without a gap, as many cycles
as the daemon last reported, the recorder's dropped records, late cycles, latency percentiles;
RSS growth per hour is the least-squares slope over the polls after the first 10 % (start-up
excluded); file descriptors at the first and last poll. The report goes to docs/SOAK.md (written
by this command only) and the figures to --json if given.

Units: s, µs where a column says so, MiB for memory.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from bench import common

DOC = common.REPO / "docs" / "SOAK.md"

#: the round of commands, one every --command-period s: (label, request)
COMMANDS = [
    ("track", {"op": "track"}),
    ("switch pid", {"op": "switch", "controller": "pid"}),
    ("goto 1.0,2.5", {"op": "goto", "q_rad": [1.0, 2.5]}),
    ("hold", {"op": "hold"}),
    ("switch computed-torque", {"op": "switch", "controller": "computed-torque"}),
    ("goto 0.7854,2.3562", {"op": "goto", "q_rad": [0.7853981633974483, 2.356194490192345]}),
    ("track --from-here", {"op": "track", "from_here": True}),
    ("hold", {"op": "hold"}),
]

#: the simulated card's potentiometer channel the scheduled wiper faults open (rig default channel map)
WIPER_CHANNEL = 0
WIPER_FAULT_S = 0.02


def sepa_cmd() -> list[str]:
    return [sys.executable, "-m", "sepa"]


def soak_config(root: Path, duration_s: float, fault_period_s: float) -> tuple[Path, Path, list[float], str]:
    """Write the soak's configuration (embedded default + [service] + scheduled wiper faults).
    → (config path, socket path, the scheduled fault times in s of daemon time, the sim.faults override)."""
    from sepa.config import embedded_default_text

    sock = root / "s.sock"
    # every other fault slot is a wiper fault (simulated time ≈ time since the daemon started)
    times = [fault_period_s * k for k in range(1, int(duration_s // fault_period_s) + 1) if k % 2 == 1]
    faults = ", ".join(
        f'{{kind = "open_wiper", channel = {WIPER_CHANNEL}, t_start_s = {t:.3f}, t_end_s = {t + WIPER_FAULT_S:.3f}}}'
        for t in times
    )
    text = embedded_default_text()
    # the soak's own keys: in the sections the default already has, by --set (see start()), except
    # the fault schedule and the service section, which the default lacks
    text += f'\n[service]\nsocket_path = "{sock}"\nstate_directory = "{root}/state"\n'
    cfg = root / "soak.toml"
    cfg.write_text(text)
    return cfg, sock, times, f"sim.faults=[{faults}]"


def proc_tree(pid: int) -> list[int]:
    """``pid`` and its descendants (the recorder's writer, the control-socket server)."""
    out, todo = [], [pid]
    while todo:
        p = todo.pop()
        out.append(p)
        try:
            for task in Path(f"/proc/{p}/task").iterdir():
                try:
                    todo.extend(int(c) for c in (task / "children").read_text().split())
                except OSError:
                    pass
        except OSError:
            pass
    return out


def rss_mib(pid: int) -> float:
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024.0
    except OSError:
        pass
    return math.nan


def fd_count(pid: int) -> int:
    try:
        return len(os.listdir(f"/proc/{pid}/fd"))
    except OSError:
        return -1


def process_name(pid: int) -> str:
    try:
        cmd = Path(f"/proc/{pid}/cmdline").read_bytes().split(b"\0")
        joined = b" ".join(cmd).decode(errors="replace")
    except OSError:
        return "?"
    if "sepa.service.control_socket" in joined:
        return "control-socket server"
    if "sepa.recorder.writer" in joined:
        return "recorder writer"
    if "resource_tracker" in joined:
        return "multiprocessing resource tracker"
    return joined[:40] or "?"


def slope_per_hour(t_s: np.ndarray, y: np.ndarray) -> float:
    """Least-squares slope of y over t, per hour (NaN for fewer than 3 points)."""
    ok = np.isfinite(y)
    t_s, y = t_s[ok], y[ok]
    if len(t_s) < 3 or np.ptp(t_s) <= 0:
        return math.nan
    return float(np.polyfit(t_s, y, 1)[0] * 3600.0)


def unexpected_trips(events: list[dict]) -> list[dict]:
    """Trips that no injected fault explains (not the wiper's sensor trip, not an estop), each with
    the last accepted command and the state before it: what the daemon was doing when it tripped."""
    out, last_cmd, state = [], None, None
    for e in events:
        kind = e.get("kind")
        if kind == "command" and e.get("result") == "accepted":
            last_cmd = e
        elif kind == "state":
            state = e.get("to")
        elif kind == "trip" and e.get("guard") not in ("sensor", "estop"):
            out.append(
                {
                    "t_s": e.get("t_s"),
                    "guard": e.get("guard"),
                    "reason": e.get("reason"),
                    "state": state,
                    "after_command": None
                    if last_cmd is None
                    else f"{last_cmd.get('op')} {json.dumps(last_cmd.get('args') or {})} at t = {common.fmt(last_cmd.get('t_s'))} s",
                }
            )
    return out


def run(
    duration_s: float, poll_s: float, command_period_s: float, fault_period_s: float, rate_hz: float, keep: bool
) -> dict:
    from sepa.recorder import read_log
    from sepa.service.control_socket import request

    root = Path(tempfile.mkdtemp(prefix="sepa-soak-", dir="/tmp"))
    cfg, sock, wiper_times, faults_set = soak_config(root, duration_s, fault_period_s)
    sets = [f"loop.rate_hz={rate_hz:g}", f"recorder.directory={root}/logs", faults_set]
    start_cmd = [*sepa_cmd(), "start", "--config", str(cfg), *(x for s in sets for x in ("--set", s))]
    common.emit(
        f"  soak: {duration_s:g} s, {rate_hz:g} Hz, status every {poll_s:g} s, a command every "
        f"{command_period_s:g} s, a fault every {fault_period_s:g} s; work dir {root}"
    )
    r = subprocess.run(start_cmd, capture_output=True, text=True, timeout=120, cwd=common.REPO)
    if r.returncode != 0:
        raise RuntimeError(f"sepa start failed ({r.returncode}): {r.stdout} {r.stderr}")
    pid = int(r.stdout.split("pid ")[1].split(",")[0])
    start_warnings = [ln for ln in r.stderr.splitlines() if ln.strip()]

    def ask(req: dict, timeout_s: float = 10.0) -> dict:
        try:
            return request(sock, req, timeout_s)
        except Exception as exc:  # noqa: BLE001 - counted as a failed request, the soak goes on
            return {"ok": False, "error": "client", "message": f"{type(exc).__name__}: {exc}"}

    names: dict[int, str] = {}  # pid → what it is (read while it runs)
    samples = []  # (t since start, rss per process, fds per process, cycles, late, state)
    outcomes: dict[str, dict[str, int]] = {}
    refusals: dict[str, str] = {}
    recoveries = []  # seconds from the poll that saw 'faulted' to idle after reset + arm
    status_failures = 0
    faults_sent = {"estop": 0, "open_wiper": len([t for t in wiper_times if t < duration_s])}
    t0 = time.monotonic()
    next_cmd, next_fault, k_cmd, k_fault = command_period_s, fault_period_s, 0, 0
    last = None
    arm = ask({"op": "arm"})
    if not arm.get("ok"):
        raise RuntimeError(f"arm refused: {arm}")
    try:
        while (now := time.monotonic() - t0) < duration_s:
            st = ask({"op": "status"})
            if not st.get("ok"):
                status_failures += 1
            else:
                last = d = st["data"]
                tree = proc_tree(pid)
                for p in tree:
                    if p not in names:
                        names[p] = "daemon (control loop)" if p == pid else process_name(p)
                samples.append(
                    {
                        "t_s": now,
                        "rss": {p: rss_mib(p) for p in tree},
                        "fds": {p: fd_count(p) for p in tree},
                        "cycles": d["cycles"],
                        "late": d["late_cycles_total"],
                        "state": d["state"],
                    }
                )
                if d["state"] == "faulted":
                    t_f = time.monotonic()
                    ask({"op": "reset"})
                    a = ask({"op": "arm"})
                    outcomes.setdefault("reset+arm", {"ok": 0, "refused": 0})["ok" if a.get("ok") else "refused"] += 1
                    for _ in range(100):
                        s2 = ask({"op": "status"})
                        if s2.get("ok") and s2["data"]["state"] == "idle":
                            recoveries.append(time.monotonic() - t_f)
                            break
                        time.sleep(0.05)
            if now >= next_fault:
                next_fault += fault_period_s
                k_fault += 1
                if k_fault % 2 == 0:  # odd slots are the scheduled wiper faults
                    ask({"op": "estop", "reason": "soak: injected"})
                    faults_sent["estop"] += 1
            if now >= next_cmd:
                next_cmd += command_period_s
                label, req = COMMANDS[k_cmd % len(COMMANDS)]
                k_cmd += 1
                resp = ask(req, 40.0)
                o = outcomes.setdefault(label, {"ok": 0, "refused": 0})
                o["ok" if resp.get("ok") else "refused"] += 1
                if not resp.get("ok"):
                    refusals.setdefault(label, f"{resp.get('error')}: {resp.get('message', '')}"[:200])
            time.sleep(poll_s)
    finally:
        stop = subprocess.run(
            [*sepa_cmd(), "stop", "--socket", str(sock), "--timeout", "30"],
            capture_output=True,
            text=True,
            timeout=120,
            cwd=common.REPO,
        )
        if stop.returncode != 0:
            try:
                os.killpg(pid, signal.SIGKILL)
            except (ProcessLookupError, PermissionError):
                pass
    wall = time.monotonic() - t0
    log_path = Path(last["log"]) if last and last.get("log") else None
    parts = sorted(log_path.parent.glob(log_path.stem + "*.mcap")) if log_path else []
    log = read_log(parts if len(parts) > 1 else log_path)
    c = log.cycles
    gaps = int(np.count_nonzero(np.diff(c["cycle"].astype(np.int64)) != 1)) if len(c) > 1 else 0
    dropped_ev = [e for e in log.events if e.get("kind") == "recorder.dropped"]
    dropped = max((int(e.get("dropped_total", 0)) for e in dropped_ev), default=0)
    lat = c["latency_s"][1:] if len(c) > 1 else np.zeros(0)
    late = int(np.count_nonzero(c["missed_deadlines"] > 0))
    t = np.array([s["t_s"] for s in samples])
    warm = t >= 0.1 * duration_s
    by_proc: dict[str, dict] = {}
    pids = sorted({p for s in samples for p in s["rss"]})
    for p in pids:
        name = names.get(p, "?")
        rs = np.array([s["rss"].get(p, math.nan) for s in samples])
        fs = np.array([s["fds"].get(p, -1) for s in samples], dtype=float)
        fs[fs < 0] = np.nan
        by_proc[f"{name} [{p}]"] = {
            "rss_first_mib": float(rs[np.isfinite(rs)][0]) if np.isfinite(rs).any() else math.nan,
            "rss_last_mib": float(rs[np.isfinite(rs)][-1]) if np.isfinite(rs).any() else math.nan,
            "rss_growth_mib_per_h": slope_per_hour(t[warm], rs[warm]),
            "fds_first": float(fs[np.isfinite(fs)][0]) if np.isfinite(fs).any() else math.nan,
            "fds_last": float(fs[np.isfinite(fs)][-1]) if np.isfinite(fs).any() else math.nan,
            "fds_max": float(np.nanmax(fs)) if np.isfinite(fs).any() else math.nan,
        }
    total_rss = np.array([sum(v for v in s["rss"].values() if math.isfinite(v)) for s in samples])
    out = {
        "duration_s": duration_s,
        "wall_s": wall,
        "rate_hz": rate_hz,
        "pid": pid,
        "workdir": str(root),
        "start_command": " ".join(start_cmd[2:]),
        "start_warnings": start_warnings,
        "stop": {"rc": stop.returncode, "stdout": stop.stdout.strip(), "stderr": stop.stderr.strip()},
        "polls": len(samples),
        "status_failures": status_failures,
        "commands": outcomes,
        "refusals": refusals,
        "faults": faults_sent,
        "recoveries": len(recoveries),
        "recovery_s": common.spread_us(np.array(recoveries), (50, 99)) if recoveries else None,
        "log": {
            "parts": [str(p) for p in parts],
            "cycles": int(len(c)),
            "gaps": gaps,
            "first_cycle": int(c["cycle"][0]) if len(c) else None,
            "last_cycle": int(c["cycle"][-1]) if len(c) else None,
            "last_status_cycles": last["cycles"] if last else None,
            "truncated": bool(log.truncated),
            "warnings": list(log.warnings),
            "dropped": dropped,
            "trips": [e.get("guard") for e in log.events if e.get("kind") == "trip"],
            "trip_reasons": {e.get("guard"): e.get("reason") for e in reversed(log.events) if e.get("kind") == "trip"},
            "unexpected_trips": unexpected_trips(log.events),
        },
        "late_cycles": late,
        "late_fraction": late / max(1, len(c)),
        "missed_deadlines": int(c["missed_deadlines"].sum()) if len(c) else 0,
        "latency_us": common.spread_us(lat, (50, 99, 99.9, 99.99)),
        "period_us": common.spread_us(c["period_s"][1:] if len(c) > 1 else np.zeros(0), (50, 99)),
        "compute_us": common.spread_us(c["compute_s"], (50, 99, 99.9)),
        "rss_total_first_mib": float(total_rss[0]) if len(total_rss) else math.nan,
        "rss_total_last_mib": float(total_rss[-1]) if len(total_rss) else math.nan,
        "rss_total_growth_mib_per_h": slope_per_hour(t[warm], total_rss[warm]) if len(total_rss) else math.nan,
        "processes": by_proc,
    }
    out["log_holds_every_cycle"] = bool(
        len(c)
        and gaps == 0
        and out["log"]["first_cycle"] == 0
        and last
        and len(c) >= last["cycles"]
        and not log.truncated
    )
    if not keep:
        shutil.rmtree(root, ignore_errors=True)
    return out


def report(res: dict, machine: dict, command: str) -> str:
    f = common.fmt
    lg = res["log"]
    lines = [
        "# Soak: the daemon for a long while, under use",
        "",
        f"Written by `{command}` (bench/soak.py) — never edited by hand. Measured {machine['time_utc']} on "
        f"{machine['hostname']}: {machine['cpu']}, {machine['cpus']} CPUs, Linux {machine['kernel']}, "
        f"{machine['implementation']} {machine['python']}, euid {machine['euid']}, load average at the end "
        f"{common.load_average()} (a shared machine: other work shows in the latency figures).",
        "",
        f"`sepa start` on the embedded default (the simulated rig in real time at {res['rate_hz']:g} Hz, logging), "
        f"{res['duration_s']:g} s ({res['wall_s']:.0f} s wall). Status polled {res['polls']} times "
        f"({res['status_failures']} failed); a command every few seconds; recoverable faults: "
        f"{res['faults']['open_wiper']} scheduled open-wiper faults of {WIPER_FAULT_S * 1000:g} ms and "
        f"{res['faults']['estop']} `estop` commands, each followed by `reset` and `arm` "
        f"({res['recoveries']} recoveries).",
        "",
        "## Verdict",
        "",
        f"- log holds every cycle: **{f(res['log_holds_every_cycle'])}** — {lg['cycles']} cycles, numbers "
        f"{lg['first_cycle']}…{lg['last_cycle']}, {lg['gaps']} gaps, daemon's last status {lg['last_status_cycles']} "
        f"cycles, truncated {f(lg['truncated'])}, {len(lg['parts'])} part(s)",
        f"- records dropped by the recorder: **{lg['dropped']}**",
        f"- late cycles: **{res['late_cycles']}** ({res['late_fraction'] * 100:.4f} %), "
        f"{res['missed_deadlines']} missed deadlines",
        f"- RSS growth of the daemon's processes together: **{f(res['rss_total_growth_mib_per_h'], 2)} MiB/h** "
        f"({f(res['rss_total_first_mib'])} → {f(res['rss_total_last_mib'])} MiB)",
        f"- trips during the soak: {len(lg['trips'])} for {res['faults']['open_wiper'] + res['faults']['estop']} "
        f"injected faults ({', '.join(sorted(set(lg['trips']))) or 'none'}); a trip beyond the injected ones "
        "(e.g. `timing` on a loaded machine) is listed below",
        f"- stop: exit {res['stop']['rc']} {res['stop']['stdout'][:120]}",
        "",
        "Trips by guard (first reason of each):",
        "",
        *[f"- {g} ×{lg['trips'].count(g)}: {r}" for g, r in lg["trip_reasons"].items()],
        "",
        *(
            ["Trips no injected fault explains, with the last accepted command before each:", ""]
            + [
                f"- t = {common.fmt(u['t_s'])} s, {u['guard']} (state {u['state']}, after {u['after_command']}): "
                f"{(u['reason'] or '')[:160]}"
                for u in lg["unexpected_trips"]
            ]
            + [""]
            if lg["unexpected_trips"]
            else []
        ),
        "## Loop timing (from the log, every cycle)",
        "",
        "```",
        common.table(
            ["figure", "p50 µs", "p99 µs", "p99.9 µs", "p99.99 µs", "max µs"],
            [
                [
                    "wake-up latency",
                    res["latency_us"]["p50_us"],
                    res["latency_us"]["p99_us"],
                    res["latency_us"]["p99_9_us"],
                    res["latency_us"]["p99_99_us"],
                    res["latency_us"]["max_us"],
                ],
                [
                    "period",
                    res["period_us"]["p50_us"],
                    res["period_us"]["p99_us"],
                    None,
                    None,
                    res["period_us"]["max_us"],
                ],
                [
                    "compute",
                    res["compute_us"]["p50_us"],
                    res["compute_us"]["p99_us"],
                    res["compute_us"]["p99_9_us"],
                    None,
                    res["compute_us"]["max_us"],
                ],
            ],
            0,
        ),
        "```",
        "",
        "## Memory and file descriptors per process",
        "",
        "```",
        common.table(
            ["process", "RSS first MiB", "RSS last MiB", "growth MiB/h", "fds first", "fds last", "fds max"],
            [
                [
                    k,
                    v["rss_first_mib"],
                    v["rss_last_mib"],
                    v["rss_growth_mib_per_h"],
                    v["fds_first"],
                    v["fds_last"],
                    v["fds_max"],
                ]
                for k, v in res["processes"].items()
            ],
            [0, 1, 1, 2, 0, 0, 0],
        ),
        "```",
        "",
        "Growth is the least-squares slope of RSS over the polls after the first 10 % of the soak.",
        "",
        "## Commands",
        "",
        "```",
        common.table(
            ["command", "accepted", "refused"], [[k, v["ok"], v["refused"]] for k, v in res["commands"].items()]
        ),
        "```",
        "",
    ]
    if res["refusals"]:
        lines += [
            "First refusal of each command (a command can be refused by the state it meets, e.g. `goto` "
            "while faulted):",
            "",
        ]
        lines += [f"- {k}: {v}" for k, v in res["refusals"].items()] + [""]
    if res["recovery_s"]:
        lines += [
            f"Recovery (poll that saw `faulted` → `idle` after `reset` + `arm`): p50 "
            f"{res['recovery_s']['p50_us'] / 1e6:.3f} s, max {res['recovery_s']['max_us'] / 1e6:.3f} s.",
            "",
        ]
    if res["start_warnings"]:
        lines += ["`sepa start` said:", "", "```", *res["start_warnings"], "```", ""]
    if lg["warnings"]:
        lines += ["The log reader said:", "", *[f"- {w}" for w in lg["warnings"]], ""]
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(
        prog="python -m bench.soak", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument("--duration", type=float, default=300.0, help="soak length, s (default 300)")
    ap.add_argument("--rate", type=float, default=1000.0, help="loop rate, Hz (default 1000)")
    ap.add_argument("--poll", type=float, default=0.5, help="status poll period, s")
    ap.add_argument("--command-period", type=float, default=5.0, help="seconds between commands")
    ap.add_argument("--fault-period", type=float, default=30.0, help="seconds between injected faults")
    ap.add_argument("--out", type=Path, default=DOC, help="the report (default docs/SOAK.md)")
    ap.add_argument("--json", type=Path, help="also write the figures to this file")
    ap.add_argument("--keep", action="store_true", help="keep the work directory (config, log)")
    args = ap.parse_args(argv)
    if not args.duration > 0 or not args.fault_period > 0 or not args.command_period > 0:
        ap.error("--duration, --fault-period and --command-period must be positive")
    machine = common.machine_info()
    command = f"make soak DURATION={args.duration:g}"
    common.heading(f"soak, {args.duration:g} s")
    res = run(args.duration, args.poll, args.command_period, args.fault_period, args.rate, args.keep)
    text = report(res, machine, command)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(text)
    common.emit(text)
    common.emit(f"  written: {args.out}")
    if args.json:
        common.write_json(args.json, {"machine": machine, **res})
    ok = res["log_holds_every_cycle"] and res["log"]["dropped"] == 0
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
