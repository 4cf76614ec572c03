"""The daemon: what `sepa start` runs in the background, and `sepa start --foreground` (systemd).

    run_daemon(loaded, ready_fd=None) -> exit status        the daemon in this process
    serve(loaded, ready_fd) -> exit status                  the same, a failure printed on stderr
    serve_forked(loaded, argv, ready_fd) -> exit status     in the child `sepa start` forked
    main(argv)                                              ``python -m sepa.service.daemon_main``

`sepa start` forks the daemon from itself (:mod:`sepa.service.forking`: the configuration it
validated, its imports) and runs :func:`serve_forked` in the child; when it cannot fork (a thread
of its own), it execs :func:`main` with the same arguments. Both write ``READY``/``ERROR`` on
``ready_fd``.

Start-up, in this order (any failure is reported, and to ``ready_fd`` for `sepa start`):
single-instance locks → crash check (state file) → control socket bound (mode, group) → shared
status block and link pipes → control-socket server process (forked from this one when it holds
no other thread: :func:`start_server`; long before the control thread turns real-time, so it
never inherits SCHED_FIFO) → ``Runtime`` (validates everything while the server starts) →
``Runtime.start()`` (log, driver, real-time) → the server's hello → state file ``running`` → the
loop runs the service task (READY=1 and ``READY`` on ``ready_fd`` at its first cycle boundary).

SIGTERM and SIGINT are a controlled stop (hold, torque ramped to zero, drives disabled, log
closed), exactly like ``sepa stop``. At the end: ``Runtime.finish()``, the server is told to end
(its pipes close), the socket is removed, the state file says ``stopped``, the locks go.

Exit status: 0 after a requested stop; 1 when the control-socket server was lost or start-up failed
(systemd's Restart=on-failure then restarts it, disarmed); 2 for a bad configuration.
"""

from __future__ import annotations

import argparse
import grp
import json
import os
import signal
import socket
import stat
import subprocess
import sys
from datetime import datetime
from pathlib import Path
from typing import TYPE_CHECKING

from sepa.errors import SepaError, UsageError

if TYPE_CHECKING:
    from sepa.service.forking import ForkedChild


class ReadyPipe:
    """The line `sepa start` waits for: ``READY {json}`` once the loop runs, or ``ERROR text``."""

    def __init__(self, fd: int | None):
        self.fd = fd

    def _write(self, line: str) -> None:
        if self.fd is None:
            return
        try:
            os.write(self.fd, (line.replace("\n", " ") + "\n").encode())
        except OSError:
            pass
        self.close()

    def ready(self, info: dict) -> None:
        self._write("READY " + json.dumps(info))

    def error(self, text: str, status: int = 1) -> None:
        """The reason start-up failed, with the exit status `sepa start` returns (2: bad config)."""
        self._write(f"ERROR {status} {text}")

    def close(self) -> None:
        if self.fd is not None:
            try:
                os.close(self.fd)
            except OSError:
                pass
            self.fd = None


def bind_socket(path: Path, params) -> socket.socket:
    """Bind and listen on the control socket with the configured mode and group.

    A leftover socket file is removed (the caller holds the instance lock, so nothing serves it);
    anything else at the path is refused."""
    from sepa.service.instance import ensure_directory

    ensure_directory(path.parent, 0o750, "socket directory")
    try:
        st = os.lstat(path)
    except FileNotFoundError:
        st = None
    if st is not None:
        if not stat.S_ISSOCK(st.st_mode):
            raise SepaError(f"{path} exists and is not a socket: refusing to remove it (service.socket_path)")
        os.unlink(path)
    gid = -1
    if params.socket_group:
        try:
            gid = grp.getgrnam(params.socket_group).gr_gid
        except KeyError:
            raise UsageError(f"service.socket_group: there is no group {params.socket_group!r}") from None
    sock = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM | socket.SOCK_CLOEXEC)
    old = os.umask(0o177)  # created 0600: never wider than asked, even for a moment
    try:
        sock.bind(str(path))
    except OSError as exc:
        sock.close()
        raise SepaError(f"cannot bind the control socket {path}: {exc.strerror}") from None
    finally:
        os.umask(old)
    try:
        if gid >= 0:
            os.chown(path, -1, gid)
        os.chmod(path, params.socket_mode)
    except OSError as exc:
        sock.close()
        os.unlink(path)
        raise SepaError(f"cannot set the mode/group of {path}: {exc.strerror}") from None
    sock.listen(64)
    return sock


def remove_stale_shm(names: list[str]) -> list[str]:
    """Unlink the POSIX shared-memory objects a crashed run left in /dev/shm. Returns those removed.

    Safe: the names are the crashed daemon's own (random, from its state file), and we hold the
    instance lock, so that daemon is gone; a process that still maps one keeps its mapping."""
    removed = []
    for name in names:
        if not isinstance(name, str) or "/" in name.strip("/") or not name.strip("/"):
            continue
        path = Path("/dev/shm") / name.strip("/")
        try:
            path.unlink()
            removed.append(name)
        except OSError:
            pass
    return removed


def _unlink_socket(path: Path, inode: int) -> None:
    """Remove our socket file (not one a later daemon bound at the same path)."""
    try:
        if os.lstat(path).st_ino == inode:
            os.unlink(path)
    except OSError:
        pass


def _stop_server(proc: subprocess.Popen | ForkedChild, link) -> None:
    link.close()  # EOF on its reply pipe: the server ends
    try:
        proc.wait(timeout=3.0)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.wait()


def run_daemon(loaded, ready_fd: int | None = None) -> int:
    """Run the service until it is stopped. Raises SepaError/UsageError when it cannot start."""
    ready = ReadyPipe(ready_fd)
    try:
        return _run(loaded, ready)
    except SepaError as exc:
        ready.error(str(exc), 2 if isinstance(exc, UsageError) else 1)
        raise
    except BaseException as exc:
        ready.error(f"{type(exc).__name__}: {exc}")
        raise
    finally:
        ready.close()


def _run(loaded, ready: ReadyPipe) -> int:
    from sepa.run import build_runtime
    from sepa.service.control_socket import AccessPolicy
    from sepa.service.instance import InstanceLock, StateFile, instance_paths, utc_now
    from sepa.service.link import LoopLink, StatusBlock, import_frame_classes
    from sepa.service.notify import Notifier
    from sepa.service.supervisor import ServiceTask

    cfg = loaded.config
    svc = cfg.service
    if cfg.sim.time_base == "lockstep" and cfg.daq.backend == "sim":
        raise UsageError(
            "the service runs in real time: set sim.time_base = 'realtime' (lockstep time is for `sepa run --lockstep`)"
        )
    if cfg.live.enabled:  # refused before anything starts when its port is taken
        from sepa.live import LiveError, check_port

        try:
            check_port(cfg.live.host, cfg.live.port)
        except LiveError as exc:
            raise SepaError(str(exc)) from None
    paths = instance_paths(cfg)
    AccessPolicy(svc)  # refuses unknown user/group names before anything starts
    notifier = Notifier.from_environment(unset=True)
    started = utc_now()
    lock = InstanceLock(paths)
    lock.acquire({"pid": os.getpid(), "socket": str(paths.socket), "config": loaded.source, "started_utc": started})
    cleanup: list = [lock.release]
    rt = None
    state = StateFile(paths.state_file)
    try:
        crash = state.crash_info()
        if crash and crash.get("shm"):  # the crashed run's shared memory (its rings): nobody maps it now
            crash["stale_shm_removed"] = remove_stale_shm(crash["shm"])
        stamp = datetime.now().strftime("%Y%m%d-%H%M%S")
        log_path = Path(cfg.recorder.directory).absolute() / f"sepa-{stamp}-{os.getpid()}.mcap"
        listener = bind_socket(paths.socket, svc)
        inode = os.lstat(paths.socket).st_ino
        cleanup.append(lambda: _unlink_socket(paths.socket, inode))
        block = StatusBlock(svc.timing_ring_cycles)
        cleanup.append(block.close)
        cmd_r, cmd_w = os.pipe2(os.O_CLOEXEC)
        reply_r, reply_w = os.pipe2(os.O_CLOEXEC)
        boot = {
            "config_json": cfg.model_dump_json(),
            "config_source": loaded.source,
            "shm_path": block.path,
            "daemon_pid": os.getpid(),
            "daemon_uid": os.geteuid(),
            "socket": str(paths.socket),
            "log": str(log_path),
            "state_file": str(paths.state_file),
            "started_utc": started,
            "crash": crash,
        }
        server = start_server(listener, cmd_w, reply_r, boot, svc)
        os.close(cmd_w)
        os.close(reply_r)
        listener.close()  # the server holds the listening socket now
        link = LoopLink(block, cmd_r, reply_w)
        cleanup.append(lambda: _stop_server(server, link))
        rt = build_runtime(loaded, log_path=log_path)  # validates everything while the server process imports

        loop = rt.loop
        old = {
            s: signal.signal(s, lambda signum, _f: loop.request_stop(f"{signal.Signals(signum).name} received"))
            for s in (signal.SIGTERM, signal.SIGINT)
        }
        cleanup.append(lambda: [signal.signal(s, h) for s, h in old.items()])
        signal.signal(signal.SIGHUP, signal.SIG_IGN)

        try:
            rt.start(plan_start=False)  # the service comes up disarmed: no motion is planned until a command
        except BaseException:
            rt = None  # start() finished it: a second finish() would hide why it failed
            raise
        import_frame_classes()  # while the server process imports: no command frame imports in the loop
        hello = link.wait_for("hello", 60.0)
        if hello is None:
            raise SepaError(f"the control-socket server did not start (exit status {server.poll()})")
        state.start(
            status="running",
            pid=os.getpid(),
            server_pid=server.pid,
            started_utc=started,
            config=loaded.source,
            socket=str(paths.socket),
            log=str(rt.log_path),
            state="starting",
            shm=[n for n in (block.name, rt.recorder.shm_name) if n],
        )
        if crash:
            print(
                f"sepa: the previous daemon (pid {crash.get('pid')}) did not stop cleanly: recorded as "
                f"crash_detected" + (f"; {crash['hint']}" if crash.get("hint") else ""),
                file=sys.stderr,
            )

        def on_ready(lp) -> None:
            ready.ready(
                {
                    "pid": os.getpid(),
                    "socket": str(paths.socket),
                    "log": str(rt.log_path),
                    "state": lp.state,
                    "warnings": list(rt.warnings),
                    "crash": crash,
                    "live": _live_url(cfg.live),  # where `sepa start` says to connect Foxglove
                }
            )

        task = ServiceTask(
            link,
            notifier,
            status_period_s=svc.notify_status_period_s,
            plan_tolerance_rad=svc.plan_tolerance_rad,
            crash=crash,
            on_ready=on_ready,
        )
        try:
            loop.run(task)
        except BaseException as exc:
            state.update(status="failed", error=f"{type(exc).__name__}: {exc}", ended_utc=utc_now())
            raise
        end = loop.state
        if not task.stopping and notifier.enabled:
            notifier.stopping()
        result = rt.finish()
        rt = None
        _stop_server(server, link)  # before the last state-file update: the server writes it too
        for w in result.errors if result is not None else []:
            print(f"sepa: recorder: {w}", file=sys.stderr)
        state.update(
            status="stopped",
            state=end,
            ended_utc=utc_now(),
            log_parts=[str(p) for p in (result.parts if result is not None else [])],
        )
        return 1 if task.link_lost else 0
    finally:
        if rt is not None:
            rt.finish()
        for fn in reversed(cleanup):
            try:
                fn()
            except Exception:  # noqa: BLE001 - clean up everything we can
                pass
        notifier.close()


def _live_url(live) -> str | None:
    """ws://host:port of the live telemetry server, None when live is off."""
    if not live.enabled:
        return None
    from sepa.live import url

    return url(live.host, live.port)


def serve(loaded, ready_fd: int | None = None) -> int:
    """:func:`run_daemon` as a process: a start-up failure printed on stderr (the daemon's output
    file), exit status 0, 1 or 2. What both launches of the background daemon run."""
    try:
        return run_daemon(loaded, ready_fd)
    except UsageError as exc:
        print(f"sepa start: error: {exc}", file=sys.stderr)
        return 2
    except SepaError as exc:
        print(f"sepa start: {exc}", file=sys.stderr)
        return 1


def daemon_argv(config: str | None, overrides: list[str]) -> list[str]:
    """The arguments of ``python -m sepa.service.daemon_main`` for a configuration (no ``--ready-fd``)."""
    argv = ["--config", config] if config else []
    for item in overrides:
        argv += ["--set", item]
    return argv


def serve_forked(loaded, argv: list[str], ready_fd: int) -> int:
    """The daemon in a child `sepa start` forked (:func:`sepa.service.forking.fork_child`, a session
    of its own, stdout/stderr on the instance's output file): what ``python -m
    sepa.service.daemon_main ARGV --ready-fd N`` would run, with the configuration it loaded."""
    sys.argv = [__file__, *argv, "--ready-fd", str(ready_fd)]
    from sepa.recorder.spawn import prestart_writer

    prestart_writer()  # the log's writer process (this one's child) starts while this one imports and builds
    return serve(loaded, ready_fd)


def start_server(listener: socket.socket, cmd_w: int, reply_r: int, boot: dict, params):
    """The control-socket server process: forked from this one, which has its configuration and
    modules already (:func:`sepa.service.control_socket.serve_boot`, only the listening socket and
    the link's two ends, stdin ``/dev/null``), or ``python -m sepa.service.control_socket`` when
    this process holds a thread. Before the loop turns real-time: it never inherits SCHED_FIFO.
    Returns its process (``poll``, ``wait``, ``kill``, ``pid``)."""
    from sepa.service.control_socket import start_server_process
    from sepa.service.forking import fork_blocker, fork_child

    if fork_blocker() is not None:
        return start_server_process(listener, cmd_w, reply_r, boot, params)

    def body(fds: list[int]) -> int:
        from sepa.service.control_socket import serve_boot

        serve_boot({**boot, "listen_fd": fds[0], "cmd_fd": fds[1], "reply_fd": fds[2]})
        return 0

    return fork_child(body, [listener.fileno(), cmd_w, reply_r])


def main(argv: list[str] | None = None) -> int:
    """``python -m sepa.service.daemon_main [--config FILE] [--set K=V ...] [--ready-fd N]``.

    What systemd-less callers exec (the benchmarks, the tests, `sepa start` when it cannot fork)."""
    from sepa.recorder.spawn import prestart_writer

    prestart_writer()  # the log's writer process starts while this one imports and builds the loop
    from sepa.config import load_config

    ap = argparse.ArgumentParser(prog="python -m sepa.service.daemon_main")
    ap.add_argument("--config")
    ap.add_argument("--set", action="append", default=[], dest="overrides")
    ap.add_argument("--ready-fd", type=int)
    args = ap.parse_args(argv)
    ready = ReadyPipe(args.ready_fd)
    try:
        loaded = load_config(args.config, args.overrides)
    except UsageError as exc:
        ready.error(str(exc), 2)
        print(f"sepa start: error: {exc}", file=sys.stderr)
        return 2
    ready.fd = None  # run_daemon reports from here on
    return serve(loaded, args.ready_fd)


if __name__ == "__main__":
    sys.exit(main())
