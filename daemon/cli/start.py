"""`sepa start [--config FILE] [--set KEY=VALUE ...] [--foreground]`: the control daemon as a service.

In the background (default) this command loads and validates the configuration, checks that no
daemon holds its socket, then forks the daemon (:func:`sepa.service.daemon_main.forked_main`: a
session of its own, the imports and configuration of this process, no second interpreter), or,
when this process holds a thread it must not fork with, execs ``python -m
sepa.service.daemon_main`` in a session of its own. It returns once the loop runs (the daemon's
READY line on a pipe), or with the reason it could not start. Exit status: 0 started, 1 refused
or failed, 2 bad usage or configuration.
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
    # no idle BLAS worker threads in the control process; and without them this one can fork it
    os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
    if args.foreground:  # this process runs the loop: its log's writer starts while it imports
        from sepa.recorder.spawn import prestart_writer

        prestart_writer()
    from sepa.config import load_config

    loaded = load_config(args.config, args.overrides)
    if args.foreground:
        from sepa.service.daemon_main import run_daemon

        return run_daemon(loaded)
    rc = _start_background(args, loaded)
    if _is_the_program():
        # The daemon runs and nothing here needs finalising: tearing this interpreter down (every
        # module, and each page written copy-on-write while the daemon shares it) would take longer
        # than the rest of the command.
        from sepa.service.forking import flush_stdio

        flush_stdio()
        os._exit(rc)
    return rc


def _is_the_program() -> bool:
    """True when this process is the `sepa` command, which exits when this verb returns: its
    ``__main__`` is the ``sepa`` entry-point script or ``python -m sepa``, and calls
    ``sepa.cli.main``. False for a caller in-process (a test, a script of the user's)."""
    from sepa.cli import main

    top = sys.modules.get("__main__")
    name = Path(getattr(top, "__file__", None) or "").name
    return getattr(top, "main", None) is main and name in ("sepa", "__main__.py")


def _start_background(args, loaded) -> int:
    from sepa.service.daemon_main import daemon_argv
    from sepa.service.forking import fork_blocker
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
    argv = daemon_argv(args.config, args.overrides)
    blocker = fork_blocker()
    r, w = (_above_stdio(fd) for fd in os.pipe2(os.O_CLOEXEC))
    try:
        with open(out_path, "ab") as out:
            how = "" if blocker is None else f" (python -m sepa.service.daemon_main: {blocker})"
            out.write(f"--- sepa start {time.strftime('%Y-%m-%d %H:%M:%S')}: {' '.join(argv)}{how}\n".encode())
            out.flush()
            daemon = _fork(loaded, argv, w, out.fileno()) if blocker is None else _exec(argv, w, out)
    finally:
        os.close(w)
    try:
        line = _read_line(r, svc.start_timeout_s)
    finally:
        os.close(r)
    if line is None:
        try:
            rc = daemon.wait(0.5)
        except subprocess.TimeoutExpired:
            _kill_group(daemon)
            raise SepaError(
                f"the daemon (pid {daemon.pid}) did not start its loop within service.start_timeout_s = "
                f"{svc.start_timeout_s:g} s: killed (its output: {out_path})"
            ) from None
        raise SepaError(f"the daemon exited with status {rc} before its loop ran; its output:\n" + _tail(out_path))
    if line.startswith("READY "):
        info = json.loads(line[6:])
        for warning in info.get("warnings") or []:
            print(f"warning: {warning}", file=sys.stderr)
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
        daemon.wait(10.0)
    except subprocess.TimeoutExpired:
        _kill_group(daemon)
    if status == "2":
        raise UsageError(reason)
    raise SepaError(reason)


def _fork(loaded, argv: list[str], ready_w: int, out_fd: int):
    """Fork the daemon from this process (its imports and configuration are the daemon's)."""
    from sepa.service.daemon_main import serve_forked
    from sepa.service.forking import fork_child

    return fork_child(lambda fds: serve_forked(loaded, argv, fds[0]), [ready_w], stdout_fd=out_fd, new_session=True)


def _exec(argv: list[str], ready_w: int, out) -> subprocess.Popen:
    """Start ``python -m sepa.service.daemon_main`` in a session of its own (when this process cannot fork)."""
    env = dict(os.environ)
    pkg_root = str(Path(__file__).resolve().parents[2])  # the directory holding the package
    env["PYTHONPATH"] = pkg_root + (os.pathsep + env["PYTHONPATH"] if env.get("PYTHONPATH") else "")
    proc = subprocess.Popen(
        [sys.executable, "-m", "sepa.service.daemon_main", *argv, "--ready-fd", str(ready_w)],
        pass_fds=(ready_w,),
        stdin=subprocess.DEVNULL,
        stdout=out,
        stderr=out,
        start_new_session=True,
        close_fds=True,
        env=env,
    )
    return proc


def _above_stdio(fd: int) -> int:
    """``fd``, moved above 2 if it is there (this process was started with stdin, stdout or stderr
    closed): an exec'd daemon's stdio would otherwise replace its READY pipe."""
    if fd > 2:
        return fd
    import fcntl

    moved = fcntl.fcntl(fd, fcntl.F_DUPFD_CLOEXEC, 3)
    os.close(fd)
    return moved


def _kill_group(daemon) -> None:
    """SIGKILL to the daemon's process group (its writer and socket server with it), then reap it."""
    try:
        os.killpg(daemon.pid, signal.SIGKILL)
    except ProcessLookupError:  # not yet its own group (a forked child before its setsid)
        daemon.kill()
    daemon.wait()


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
