"""`sepa start | stop | status | send`: the daemon as a service (`sepa log salvage` is sepa.recorder.cli's).

    sepa start  [--config FILE] [--set KEY=VALUE ...] [--foreground]
    sepa stop   [--config FILE | --socket PATH] [--timeout S]
    sepa status [--config FILE | --socket PATH] [--json]
    sepa send   [--config FILE | --socket PATH] arm | disarm | estop [--reason TEXT] | reset | hold
                | goto (--q A,B | --tip X,Y) [--time S]
                | track [--set trajectory.KEY=VALUE ...] [--from-here]
                | switch --controller NAME [--set controller.KEY=VALUE ...]

stop, status and send find the daemon by its socket: --socket PATH, or the socket of --config FILE
(default: the embedded default configuration's). Exit status: 0 done, 1 refused or failed (the
reason printed), 2 bad usage or configuration.
"""

from __future__ import annotations

import argparse
import json
import os
import select
import signal
import subprocess
import sys
import time
from pathlib import Path

from sepa.errors import SepaError, UsageError

EPILOG = ("Negative numbers go after '=': --q=-0.5,1.2. The daemon starts disarmed; it never arms itself.\n"
          "docs/service.md: states, socket protocol, systemd installation.")


def register(sub: argparse._SubParsersAction) -> None:
    fmt = argparse.RawDescriptionHelpFormatter
    p = sub.add_parser(
        "start", help="run the control daemon as a service (in the background unless --foreground)",
        description="Start the control daemon: it comes up disarmed and is driven through its control socket "
        "(sepa send ...). Without --foreground it runs in the background and this command returns once its "
        "loop is running, or with the reason it could not start. A second daemon on the same socket or "
        "hardware is refused.", epilog=EPILOG, formatter_class=fmt)
    p.add_argument("--config", metavar="FILE", help="TOML configuration (default: the embedded default)")
    p.add_argument("--set", metavar="KEY=VALUE", action="append", default=[], dest="overrides",
                   help="override a config key by its dotted path (repeatable)")
    p.add_argument("--foreground", action="store_true",
                   help="run in this process (systemd: Type=notify; SIGTERM is a controlled stop)")
    p.set_defaults(func=cmd_start)

    address = argparse.ArgumentParser(add_help=False)
    address.add_argument("--config", metavar="FILE", default=argparse.SUPPRESS,
                         help="find the daemon by this configuration's socket (service.socket_path)")
    address.add_argument("--socket", metavar="PATH", default=argparse.SUPPRESS, help="the daemon's control socket")

    p = sub.add_parser("stop", parents=[address], help="controlled stop of a running daemon",
                       description="Controlled stop: hold, ramp the torque to zero, disable the drives, close the "
                       "log, exit. If the daemon has not exited within --timeout it is killed (SIGKILL).",
                       epilog=EPILOG, formatter_class=fmt)
    p.add_argument("--timeout", metavar="S", type=float, help="seconds to wait before SIGKILL "
                   "(default: service.stop_timeout_s, 15)")
    p.set_defaults(func=cmd_stop)

    p = sub.add_parser("status", parents=[address], help="state, controller, reference, timing of a running daemon",
                       description="Ask a running daemon for its status: state, pid, controller, trajectory, cycles, "
                       "trips, recent loop timing percentiles, log.", epilog=EPILOG, formatter_class=fmt)
    p.add_argument("--json", action="store_true", help="print the status as one JSON object")
    p.set_defaults(func=cmd_status)

    p = sub.add_parser("send", parents=[address], help="send a command to a running daemon",
                       description="Send one command to a running daemon. Commands that move the arm are "
                       "validated like a configured trajectory before they are accepted.", epilog=EPILOG,
                       formatter_class=fmt)
    p.set_defaults(func=lambda a: (p.print_help(sys.stderr), 2)[1])
    cmds = p.add_subparsers(dest="send_command", metavar="COMMAND")
    simple = {"arm": "enable the drives and hold the current position (only from disarmed)",
              "disarm": "hold, ramp the torque to zero, disable the drives",
              "reset": "clear a latched fault (the daemon stays disarmed)",
              "hold": "hold where the reference is now"}
    for name, text in simple.items():
        c = cmds.add_parser(name, parents=[address], help=text, description=text)
        c.add_argument("--json", action="store_true", help="print the response as JSON")
        c.set_defaults(func=cmd_send, request=lambda a, n=name: {"op": n})
    c = cmds.add_parser("estop", parents=[address], help="emergency stop: safe outputs at once, latched fault",
                        description="Emergency stop from any state: outputs safe at once, fault latched (reset, then arm).")
    c.add_argument("--reason", default="", help="recorded with the stop")
    c.add_argument("--json", action="store_true", help="print the response as JSON")
    c.set_defaults(func=cmd_send, request=lambda a: {"op": "estop", "reason": a.reason})

    c = cmds.add_parser("goto", parents=[address], help="planned quintic move to joint angles or a tip position",
                        description="Move on a quintic from the measured state (its speed too, while tracking) to rest: to joint angles --q (rad) "
                        "or to the tip position --tip (m, inverse kinematics on service.ik_branch), in --time S or "
                        "the shortest time within the limits.", epilog=EPILOG, formatter_class=fmt)
    target = c.add_mutually_exclusive_group(required=True)
    target.add_argument("--q", type=_pair, metavar="A,B", help="joint angles, rad")
    target.add_argument("--tip", type=_pair, metavar="X,Y", help="tip position, m")
    c.add_argument("--time", type=_positive, metavar="S", help="duration of the move, s")
    c.add_argument("--json", action="store_true", help="print the response as JSON")
    c.set_defaults(func=cmd_send, request=lambda a: {"op": "goto", **({"q_rad": a.q} if a.q else {"tip_m": a.tip}),
                                                     **({"time_s": a.time} if a.time else {})})

    c = cmds.add_parser("track", parents=[address], help="approach the reference's start, then track it",
                        description="Track the configured reference (changed by --set trajectory.KEY=VALUE): a planned "
                        "approach to its start first, or --from-here to start it at once from wherever the arm is.",
                        epilog=EPILOG, formatter_class=fmt)
    c.add_argument("--set", metavar="trajectory.KEY=VALUE", action="append", default=[], dest="overrides")
    c.add_argument("--from-here", action="store_true", help="start at once, no approach (disturbance rejection)")
    c.add_argument("--json", action="store_true", help="print the response as JSON")
    c.set_defaults(func=cmd_send, request=lambda a: {"op": "track", "set": a.overrides, "from_here": a.from_here})

    c = cmds.add_parser("switch", parents=[address], help="switch the control law (bumpless)",
                        description="Switch the control law at the next cycle boundary, bumpless (from the measured "
                        "state and the last torque); gains changed by --set controller.KEY=VALUE.",
                        epilog=EPILOG, formatter_class=fmt)
    c.add_argument("--controller", required=True, metavar="NAME", help="the law (e.g. pid, computed-torque)")
    c.add_argument("--set", metavar="controller.KEY=VALUE", action="append", default=[], dest="overrides")
    c.add_argument("--json", action="store_true", help="print the response as JSON")
    c.set_defaults(func=cmd_send, request=lambda a: {"op": "switch", "controller": a.controller, "set": a.overrides})


def _pair(text: str) -> list[float]:
    parts = text.split(",")
    try:
        values = [float(v) for v in parts]
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r}: expected two numbers A,B") from None
    if len(values) != 2 or not all(abs(v) < float("inf") for v in values):
        raise argparse.ArgumentTypeError(f"{text!r}: expected two finite numbers A,B")
    return values


def _positive(text: str) -> float:
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a number") from None
    if not (0 < v < float("inf")):
        raise argparse.ArgumentTypeError(f"{text!r} must be a positive number of seconds")
    return v


# --- addressing ----------------------------------------------------------------------------------
def _address(args):
    """(socket path, InstancePaths, ServiceParams) of the daemon the arguments name."""
    from sepa.config import load_config
    from sepa.service.instance import instance_paths, paths_for_socket
    from sepa.service.params import ServiceParams

    sock = getattr(args, "socket", None)
    config = getattr(args, "config", None)
    if sock and config:
        raise UsageError("give --config FILE or --socket PATH, not both")
    if sock:
        paths = paths_for_socket(sock)
        return paths.socket, paths, ServiceParams()
    loaded = load_config(config, [])
    paths = instance_paths(loaded.config)
    return paths.socket, paths, loaded.config.service


def _call(sock: Path, req: dict, timeout_s: float = 30.0) -> dict:
    from sepa.service.control_socket import request

    return request(sock, req, timeout_s)


# --- commands ------------------------------------------------------------------------------------
def cmd_start(args) -> int:
    from sepa.config import load_config

    loaded = load_config(args.config, args.overrides)
    if args.foreground:
        from sepa.service.daemon_main import run_daemon

        return run_daemon(loaded)
    return _start_background(args, loaded)


def _start_background(args, loaded) -> int:
    from sepa.service.instance import ensure_directory, instance_paths, running_daemon

    paths = instance_paths(loaded.config)
    svc = loaded.config.service
    holder = running_daemon(paths)
    if holder is not None:
        raise SepaError(f"a sepa daemon already runs on {paths.socket} (pid {holder.get('pid', '?')}, config "
                        f"{holder.get('config', '?')}): stop it first (sepa stop --socket {paths.socket})")
    ensure_directory(paths.state_directory, what="state directory")
    out_path = paths.output_file
    cmd = [sys.executable, "-m", "sepa.service.daemon_main"]
    if args.config:
        cmd += ["--config", args.config]
    for item in args.overrides:
        cmd += ["--set", item]
    env = dict(os.environ)
    env.setdefault("OPENBLAS_NUM_THREADS", "1")  # no idle BLAS worker threads in the control process
    pkg_root = str(Path(__file__).resolve().parents[1])
    env["PYTHONPATH"] = pkg_root + (os.pathsep + env["PYTHONPATH"] if env.get("PYTHONPATH") else "")
    r, w = os.pipe2(os.O_CLOEXEC)
    with open(out_path, "ab") as out:
        out.write(f"--- sepa start {time.strftime('%Y-%m-%d %H:%M:%S')}: {' '.join(cmd[3:])}\n".encode())
        out.flush()
        proc = subprocess.Popen(cmd + ["--ready-fd", str(w)], pass_fds=(w,), stdin=subprocess.DEVNULL, stdout=out,
                                stderr=out, start_new_session=True, close_fds=True, env=env)
    os.close(w)
    try:
        line = _read_line(r, svc.start_timeout_s)
    finally:
        os.close(r)
    if line is None:
        try:
            rc = proc.wait(timeout=0.5)
        except subprocess.TimeoutExpired:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()
            raise SepaError(f"the daemon did not start its loop within service.start_timeout_s = "
                            f"{svc.start_timeout_s:g} s: killed (its output: {out_path})") from None
        raise SepaError(f"the daemon exited with status {rc} before its loop ran; its output:\n"
                        + _tail(out_path))
    if line.startswith("READY "):
        info = json.loads(line[6:])
        for w in info.get("warnings") or []:
            print(f"warning: {w}", file=sys.stderr)
        crash = info.get("crash")
        if crash:
            print(f"warning: the previous daemon (pid {crash.get('pid')}) did not stop cleanly: recorded as "
                  f"crash_detected" + (f"; {crash['hint']}" if crash.get("hint") else ""), file=sys.stderr)
        print(f"sepa daemon started: pid {info['pid']}, state {info['state']} (arm it with: sepa send "
              f"--socket {info['socket']} arm)\n  socket {info['socket']}\n  log {info['log']}\n  output {out_path}")
        return 0
    _, _, rest = line.partition(" ")
    status, _, reason = rest.partition(" ")
    try:
        proc.wait(timeout=10)
    except subprocess.TimeoutExpired:
        proc.kill()
    if status == "2":
        raise UsageError(reason)
    raise SepaError(reason)


def _read_line(fd: int, timeout_s: float) -> str | None:
    buf = bytearray()
    deadline = time.monotonic() + timeout_s
    while b"\n" not in buf:
        left = deadline - time.monotonic()
        if left <= 0 or not select.select([fd], [], [], left)[0]:
            return None
        chunk = os.read(fd, 65536)
        if not chunk:
            return None
        buf += chunk
    return bytes(buf[: buf.index(b"\n")]).decode("utf-8", "replace")


def _tail(path: Path, n: int = 20) -> str:
    try:
        lines = path.read_text(errors="replace").splitlines()
    except OSError:
        return f"  (cannot read {path})"
    return "\n".join("  " + line for line in lines[-n:])


def cmd_stop(args) -> int:
    from sepa.service.control_socket import SocketUnavailable
    from sepa.service.instance import running_daemon, wait_for_exit

    sock, paths, svc = _address(args)
    timeout = args.timeout if args.timeout is not None else svc.stop_timeout_s
    if not timeout > 0:
        raise UsageError(f"--timeout: {timeout} must be positive")
    t0 = time.monotonic()
    pid = 0
    try:
        resp = _call(sock, {"op": "stop"}, timeout_s=min(timeout, 10.0))
    except SocketUnavailable as exc:
        problem = str(exc)
    else:
        pid = int((resp.get("data") or {}).get("pid") or 0) if resp.get("ok") else 0
        problem = f"stop: {resp.get('error')}: {resp.get('message')}" if not resp.get("ok") else ""
    if not pid:  # nobody answered, or the loop did not take the command: signal the lock's holder
        holder = running_daemon(paths)
        if not holder or not holder.get("pid"):
            raise SepaError(problem or f"no sepa daemon runs at {sock}")
        pid = int(holder["pid"])
        print(f"{problem}; sending SIGTERM to pid {pid} (from its lock)", file=sys.stderr)
        try:
            os.kill(pid, signal.SIGTERM)
        except ProcessLookupError:
            print(f"sepa daemon pid {pid} already exited")
            return 0
    left = max(0.0, timeout - (time.monotonic() - t0))
    if wait_for_exit(pid, left):
        print(f"sepa daemon pid {pid} stopped")
        return 0
    try:
        if os.getpgid(pid) == pid:
            os.killpg(pid, signal.SIGKILL)  # its writer and socket server are in its process group
        else:
            os.kill(pid, signal.SIGKILL)
    except ProcessLookupError:
        print(f"sepa daemon pid {pid} stopped")
        return 0
    wait_for_exit(pid, 5.0)
    print(f"sepa stop: the daemon (pid {pid}) did not stop within {timeout:g} s: killed (SIGKILL); its log may "
          "need `sepa log salvage`", file=sys.stderr)
    return 1


def cmd_status(args) -> int:
    sock, _, _ = _address(args)
    resp = _call(sock, {"op": "status"}, timeout_s=10.0)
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
    state = st["state"] + (" (disarming)" if st.get("disarming") else "") + (f" [{st['phase']}]" if st.get("phase") else "")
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


def cmd_send(args) -> int:
    from sepa.service.protocol import USAGE_ERRORS

    sock, _, _ = _address(args)
    req = args.request(args)
    resp = _call(sock, req, timeout_s=30.0)
    if getattr(args, "json", False):
        print(json.dumps(resp))
    if resp.get("ok"):
        if not getattr(args, "json", False):
            print(resp.get("message") or "ok")
        return 0
    code = resp.get("error") or "failed"
    message = resp.get("message") or code
    if code in USAGE_ERRORS:
        raise UsageError(message)
    raise SepaError(f"{code}: {message}" if code not in ("refused",) else message)
