"""`sepa status [--config FILE | --socket PATH] [--json] [--watch [SECONDS]] [--count N]`: state,
controller, reference, tracking error and its trend, timing of a running daemon, asked over its
socket with the standard library only.

``--watch`` asks again every SECONDS (default 1 s) and redraws the block in place on a terminal
(ANSI cursor-up and clear), prints one block after another otherwise (``--json``: one JSON object
a line); Ctrl-C ends it (exit 0), a daemon that goes away ends it with a message (exit 1).
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
import time

from sepa.cli._service import EPILOG, FORMATTER, address, address_parent, call
from sepa.errors import SepaError
from sepa.service.tracking import TREND_PERIOD_S, TREND_POINTS, WINDOW_S

#: The verb this module adds, and its line in `sepa --help` (also shown before it is registered).
VERB = "status"
HELP = "state, controller, reference, tracking error, timing of a running daemon"
#: ``--watch`` without a value: refresh period, s
DEFAULT_WATCH_S = 1.0
#: the sparkline's levels, lowest first
BLOCKS = "▁▂▃▄▅▆▇█"
#: a published cycle older than this (s) is flagged: its error is not the arm's now
STALE_S = 0.5
#: what a trend point without a tracking sample (or not finite) is drawn as
GAP = " "


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        VERB,
        parents=[address_parent()],
        help=HELP,
        description="Ask a running daemon for its status: state, pid, controller, trajectory, the tracking\n"
        f"error θd − θ per joint (now, RMS and max |e| over the last {WINDOW_S:g} s, a one-line trend of the last\n"
        f"{TREND_POINTS * TREND_PERIOD_S:g} s; none unless tracking), cycles, trips, recent loop timing percentiles, log.",
        epilog=EPILOG,
        formatter_class=FORMATTER,
    )
    p.add_argument("--json", action="store_true", help="print the status as one JSON object (with --watch: one a line)")
    p.add_argument(
        "--watch",
        nargs="?",
        type=_period,
        const=DEFAULT_WATCH_S,
        default=None,
        metavar="SECONDS",
        help=f"refresh every SECONDS (default {DEFAULT_WATCH_S:g}) until Ctrl-C",
    )
    p.add_argument(
        "--count", type=_count, default=None, metavar="N", help="with --watch (implied): stop after N refreshes"
    )
    p.set_defaults(func=cmd_status)


def _period(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text.strip()!r} is not a number of seconds") from None
    if not (math.isfinite(value) and 0.05 <= value <= 3600):
        raise argparse.ArgumentTypeError(f"{text.strip()!r}: the refresh period must be 0.05 to 3600 s")
    return value


def _count(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text.strip()!r} is not an integer") from None
    if value < 1:
        raise argparse.ArgumentTypeError(f"{value}: the number of refreshes must be at least 1")
    return value


def ask(sock) -> dict:
    """The daemon's status (the ``data`` of its answer); SepaError if it refuses."""
    resp = call(sock, {"op": "status"}, timeout_s=10.0)
    if not resp.get("ok"):
        raise SepaError(f"status: {resp.get('message')}")
    return resp["data"]


def cmd_status(args) -> int:
    sock = address(args).socket
    if args.watch is None and args.count is None:
        st = ask(sock)
        print(json.dumps(st) if args.json else format_status(st))
        return 0
    return watch(sock, args.watch or DEFAULT_WATCH_S, args.count, args.json)


def watch(sock, period_s: float, count: int | None, as_json: bool, out=None) -> int:
    """Print the status every ``period_s`` (s), ``count`` times (None: until Ctrl-C). Redrawn in place
    when ``out`` is a terminal. 0 after ``count`` refreshes or Ctrl-C; 1 when the daemon goes away."""
    from sepa.service.client import SocketUnavailable

    out = sys.stdout if out is None else out
    tty = not as_json and out.isatty()
    drawn_rows = 0
    n = 0
    next_t = time.monotonic()
    try:
        while True:
            try:
                st = ask(sock)
            except SocketUnavailable as exc:
                if n == 0:
                    raise  # no daemon to begin with: the usual error, as without --watch
                out.flush()
                print(f"sepa status: the daemon went away after {n} refreshes: {exc}", file=sys.stderr)
                return 1
            text = json.dumps(st) if as_json else format_status(st)
            if tty:
                if drawn_rows:
                    out.write(f"\x1b[{drawn_rows}F\x1b[J")  # back to the block's first line, clear to the end
                out.write(text + "\n")
                drawn_rows = _rows(text, out)
            else:
                out.write(text + "\n" + ("" if as_json else "\n"))
            out.flush()
            n += 1
            if count is not None and n >= count:
                return 0
            next_t += period_s
            time.sleep(max(0.0, next_t - time.monotonic()))
            next_t = max(next_t, time.monotonic() - period_s)  # after a stall: no burst of refreshes
    except KeyboardInterrupt:
        out.write("\n")
        out.flush()
        return 0


def _rows(text: str, out) -> int:
    """Terminal rows ``text`` takes on the terminal ``out`` (long lines wrap)."""
    try:
        cols = os.get_terminal_size(out.fileno()).columns or 80
    except (OSError, ValueError):
        cols = 80
    return sum(max(1, -(-len(line) // cols)) for line in text.split("\n"))


def sparkline(values, scale: float | None = None) -> str:
    """One character per value: the block ``BLOCKS[k]`` with k = floor(8·v/scale) (clipped to 0..7),
    ``GAP`` for a missing (None) or non-finite value. ``scale`` defaults to the largest finite value;
    with a scale of 0 (all zero) every finite value is the lowest block."""
    finite = [v for v in values if v is not None and math.isfinite(v)]
    if scale is None:
        scale = max(finite, default=0.0)
    top = len(BLOCKS) - 1
    chars = []
    for v in values:
        if v is None or not math.isfinite(v):
            chars.append(GAP)
        elif scale <= 0:
            chars.append(BLOCKS[0])
        else:
            chars.append(BLOCKS[max(0, min(top, math.floor(len(BLOCKS) * v / scale)))])
    return "".join(chars)


def _mrad(values) -> str:
    return "(" + ", ".join("NaN" if v is None else f"{1e3 * v:.2f}" for v in values) + ")"


def error_lines(st: dict) -> list[str]:
    """The tracking-error lines of the status text: the error now and over the window, and the trend;
    or, when the daemon is not tracking, a line saying so (and why) instead of any figure."""
    state = str(st.get("state"))
    if "error_rad" not in st:  # a daemon of a version without the tracking error
        return []
    if st["error_rad"] is None:
        trips = st.get("trips") or []
        why = {
            "idle": "idle, holding position",
            "disarmed": "disarmed, drives disabled",
            "tracking": "no tracking cycle published yet",
            "faulted": "faulted, latched" + (f" by {trips[0].get('guard')}: {trips[0].get('reason')}" if trips else ""),
        }.get(state, state)
        return [f"  error       none: not tracking ({why})"]
    win = st.get("error_window_s", 0)
    n = st.get("error_window_samples", 0)
    age = st.get("heartbeat_age_s") or 0.0
    stale = f" (of a cycle {age:.1f} s old: the loop has published nothing since)" if age > STALE_S else ""
    lines = [f"  error       θd − θ now {_mrad(st['error_rad'])} mrad{stale}"]
    if n and st.get("rms_error_rad") is not None:
        lines.append(
            f"              last {win:g} s ({n} samples): rms {_mrad(st['rms_error_rad'])}, "
            f"max |e| {_mrad(st['max_abs_error_rad'])} mrad"
        )
    trend = st.get("trend_max_abs_error_rad") or []
    finite = [v for v in trend if v is not None and math.isfinite(v)]
    if finite:
        top = max(finite)
        span = len(trend) * st.get("trend_period_s", 0)
        lines.append(f"  trend       |e| {span:g} s {sparkline(trend, top)} max {1e3 * top:.2f} mrad")
    else:
        lines.append("  trend       no tracking samples yet")
    return lines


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
        *error_lines(st),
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
