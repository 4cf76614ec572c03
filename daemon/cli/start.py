"""`sepa start [--config FILE] [--set KEY=VALUE ...] [--foreground]`: the control daemon as a service.

In the background (default) the daemon is ``python -m sepa.service.daemon_main`` in a session of
its own; this command returns once its loop runs (its READY line on a pipe), or with the reason
it could not start. Exit status: 0 started, 1 refused or failed, 2 bad usage or configuration.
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

from sepa.cli._args import add_config, add_set
from sepa.cli._service import EPILOG, FORMATTER
from sepa.errors import SepaError, UsageError

#: The verb this module adds, and its line in `sepa --help` (also shown before it is registered).
VERB = "start"
HELP = "run the control daemon as a service (in the background unless --foreground)"


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        VERB,
        help=HELP,
        description="Start the control daemon: it comes up disarmed and is driven through its control socket "
        "(sepa send ...). Without --foreground it runs in the background and this command returns once its "
        "loop is running, or with the reason it could not start. A second daemon on the same socket or "
        "hardware is refused.",
        epilog=EPILOG,
        formatter_class=FORMATTER,
    )
    add_config(p)
    add_set(p, help="override a config key by its dotted path (repeatable)")
    p.add_argument(
        "--live",
        action="store_true",
        help="serve live telemetry for Foxglove on ws://live.host:live.port (default 127.0.0.1:8765, read-only)",
    )
    p.add_argument(
        "--foreground",
        action="store_true",
        help="run in this process (systemd: Type=notify; SIGTERM is a controlled stop)",
    )
    p.set_defaults(func=cmd_start)


def cmd_start(args) -> int:
    if getattr(args, "live", False):
        from sepa.cli.run import LIVE_OVERRIDE

        args.overrides = [*args.overrides, LIVE_OVERRIDE]
    if args.foreground:  # this process runs the loop: its log's writer starts while it imports
        from sepa.recorder.spawn import prestart_writer

        os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")  # no idle BLAS threads in it (as in the background)
        prestart_writer()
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
        raise SepaError(
            f"a sepa daemon already runs on {paths.socket} (pid {holder.get('pid', '?')}, config "
            f"{holder.get('config', '?')}): stop it first (sepa stop --socket {paths.socket})"
        )
    ensure_directory(paths.state_directory, what="state directory")
    out_path = paths.output_file
    cmd = [sys.executable, "-m", "sepa.service.daemon_main"]
    if args.config:
        cmd += ["--config", args.config]
    for item in args.overrides:
        cmd += ["--set", item]
    env = dict(os.environ)
    env.setdefault("OPENBLAS_NUM_THREADS", "1")  # no idle BLAS worker threads in the control process
    pkg_root = str(Path(__file__).resolve().parents[2])  # the directory holding the package
    env["PYTHONPATH"] = pkg_root + (os.pathsep + env["PYTHONPATH"] if env.get("PYTHONPATH") else "")
    r, w = os.pipe2(os.O_CLOEXEC)
    with open(out_path, "ab") as out:
        out.write(f"--- sepa start {time.strftime('%Y-%m-%d %H:%M:%S')}: {' '.join(cmd[3:])}\n".encode())
        out.flush()
        proc = subprocess.Popen(
            cmd + ["--ready-fd", str(w)],
            pass_fds=(w,),
            stdin=subprocess.DEVNULL,
            stdout=out,
            stderr=out,
            start_new_session=True,
            close_fds=True,
            env=env,
        )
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
            raise SepaError(
                f"the daemon did not start its loop within service.start_timeout_s = "
                f"{svc.start_timeout_s:g} s: killed (its output: {out_path})"
            ) from None
        raise SepaError(f"the daemon exited with status {rc} before its loop ran; its output:\n" + _tail(out_path))
    if line.startswith("READY "):
        info = json.loads(line[6:])
        for w in info.get("warnings") or []:
            print(f"warning: {w}", file=sys.stderr)
        crash = info.get("crash")
        if crash:
            print(
                f"warning: the previous daemon (pid {crash.get('pid')}) did not stop cleanly: recorded as "
                f"crash_detected" + (f"; {crash['hint']}" if crash.get("hint") else ""),
                file=sys.stderr,
            )
        print(
            f"sepa daemon started: pid {info['pid']}, state {info['state']} (arm it with: sepa send "
            f"--socket {info['socket']} arm)\n  socket {info['socket']}\n  log {info['log']}\n  output {out_path}"
            + (f"\n  live {info['live']} (read-only, for Foxglove)" if info.get("live") else "")
        )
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
