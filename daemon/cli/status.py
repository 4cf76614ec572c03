"""`sepa status [--config FILE | --socket PATH] [--json]`: state, controller, reference, timing of a
running daemon, asked over its socket with the standard library only."""

from __future__ import annotations

import argparse
import json

from sepa.cli._service import EPILOG, FORMATTER, address, address_parent, call
from sepa.errors import SepaError

#: The verb this module adds, and its line in `sepa --help` (also shown before it is registered).
VERB = "status"
HELP = "state, controller, reference, timing of a running daemon"


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        VERB,
        parents=[address_parent()],
        help=HELP,
        description="Ask a running daemon for its status: state, pid, controller, trajectory, cycles, "
        "trips, recent loop timing percentiles, log.",
        epilog=EPILOG,
        formatter_class=FORMATTER,
    )
    p.add_argument("--json", action="store_true", help="print the status as one JSON object")
    p.set_defaults(func=cmd_status)


def cmd_status(args) -> int:
    resp = call(address(args).socket, {"op": "status"}, timeout_s=10.0)
    if not resp.get("ok"):
        raise SepaError(f"status: {resp.get('message')}")
    st = resp["data"]
    if args.json:
        print(json.dumps(st))
        return 0
    print(format_status(st))
    return 0


def format_status(st: dict) -> str:
    lp = st.get("loop") or {}
    trips = st.get("trips") or []
    state = (
        st["state"] + (" (disarming)" if st.get("disarming") else "") + (f" [{st['phase']}]" if st.get("phase") else "")
    )
    lines = [
        f"sepa daemon pid {st.get('pid')}: {state}",
        f"  controller  {st.get('controller')}",
        f"  reference   {st.get('trajectory')}",
        f"  q           ({', '.join(f'{v:.4f}' for v in st.get('q_rad') or [])}) rad, drives "
        f"{'enabled' if st.get('drive_enable') else 'disabled'}",
        f"  cycles      {st.get('cycles')} at {st.get('rate_hz'):g} Hz (t = {st.get('t_s', 0):.1f} s), "
        f"{st.get('late_cycles_total', 0)} late",
        f"  loop        last {st.get('loop_window_cycles')} cycles: latency p50 {lp.get('latency_p50_us', 0):.0f} µs, "
        f"p99 {lp.get('latency_p99_us', 0):.0f} µs, max {lp.get('latency_max_us', 0):.0f} µs; compute p50 "
        f"{lp.get('compute_p50_us', 0):.0f} µs, p99 {lp.get('compute_p99_us', 0):.0f} µs",
        "  trips       " + ("; ".join(f"{t['guard']} at {t['t_s']:.3f} s: {t['reason']}" for t in trips) or "none"),
        f"  log         {st.get('log')}",
        f"  socket      {st.get('socket')}",
    ]
    if st.get("last_crash"):
        lines.append(f"  last crash  pid {st['last_crash'].get('pid')} (recorded as crash_detected)")
    return "\n".join(lines)
